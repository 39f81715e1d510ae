"""Student training speed on this machine: samples/s of the default TCP/DTCP network and the share of each
step spent waiting for data, for the training step before issue 14 and today's, measured in the same run.

Run: ``python benchmarks/bench_train.py [--data DIR] [--model dtcp] [--steps N] [--rounds 3] [--threads 2]``.

- *before*: frames read one at a time (``__getitem__``) and collated, the network in the default memory
  layout, batch 32 (TCP's), float32;
- *today*: the whole batch read at once (``FrameDataset.__getitems__``), channels-last, ``--batch``
  (default 64, the study's), float32; and the same with bfloat16 autocast (``TrainConfig.bf16 = true``;
  fast only on a CPU with AMX or AVX512-BF16: 1.4x float32 with AMX, 12x slower than float32 on an AVX2-only
  AMD EPYC, where the recipe's ``bf16 = "auto"`` trains in float32);
- *recipe*: the product's own training step, ``dtcp-bench train --recipe study`` (``_Run.train_epoch``:
  weighted sampling, speed noise, photometric augmentation, the semantic head and loss, ``bf16 = "auto"``, the
  finite checks, Adam, TensorBoard scalars), the figure a study's training runs at; *recipe_first_head*: the
  same with the semantic head as it was first (``semantic_refine_size = None``: its refine conv at the 32x32
  output, 5.6 GFLOP per batch of 64 against ~1 at the layer-4 map's 8x8); *recipe_torch_diversity*: the
  recipe with DTCP's diversity loss in torch operations (``feature_diversity_loss_torch``) instead of its
  compiled CPU path (``--model dtcp``, the default; TCP has no diversity loss).

The variants run in ``--rounds`` alternating rounds; each figure is the median of its rounds and each ratio
the median of the rounds' ratios (variants of one round run next to each other in time): this machine's
speed swings 2x within a minute, so a variant measured once, after the others, could read a slow spell as
its own cost. ``--processes 2`` runs that many independent copies at once, one torch thread each,
as the study trains (two runs at a time on two cores), and sums their samples/s. Without ``--data`` it
writes a small synthetic dataset
(128x128 frames with every expert field) to a temp folder.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from machine import describe, line  # the benchmarks folder is not a package: scripts run from it
from torch.utils.data import DataLoader, Dataset

from dtcp_bench.data.dataset import EXPERT_TARGETS, FrameDataset, FrameItem, collate_frames
from dtcp_bench.data.schema import EpisodeMetadata, MissingFieldError
from dtcp_bench.data.writer import DatasetRoot
from dtcp_bench.models import TCP, LossWeights, TCPConfig, compute_losses


def synthetic(root: Path, episodes: int = 4, frames: int = 120) -> Path:
    rng = np.random.default_rng(0)
    data = DatasetRoot(root, provenance={"synthetic": True})
    for e in range(episodes):
        writer = data.writer(f"synthetic{e}")
        for k in range(frames):
            writer.add(
                {
                    "image": rng.integers(0, 255, (128, 128, 3), dtype=np.uint8),
                    "speed": np.float32(5.0),
                    "command": np.int8(4),
                    "target_point": np.array([20.0, 0.0], np.float32),
                    "ego_pose": np.array([0.5 * k, 0.0, 0.0], np.float32),
                    "action": np.array([0.5, 0.0, 0.0], np.float32),
                    "alpha": np.array([2.0, 2.0], np.float32),
                    "beta": np.array([2.0, 2.0], np.float32),
                    "value": np.float32(1.0),
                    "latent": rng.standard_normal(256).astype(np.float32),
                    "semantic": rng.integers(0, 14, (128, 128), dtype=np.uint8),
                    "expert_reason": np.int8(k % 3),
                }
            )
        writer.close(
            EpisodeMetadata(route_id=f"r{e}", town="synthetic", weather="ClearNoon", seeds={}, outcome="")
        )
    data.update_manifest()
    return root


class OneByOne(Dataset[FrameItem]):
    """The dataset as the loader read it before: frame by frame (no ``__getitems__``)."""

    def __init__(self, dataset: FrameDataset) -> None:
        self.dataset = dataset

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, index: int) -> FrameItem:
        return self.dataset[index]


def measure(
    root: str, model_kind: str, variant: str, batch: int, steps: int, threads: int
) -> dict[str, float]:
    """samples/s and the loader's share of the step for one variant ("before", "today", "today_bf16")."""
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    try:
        dataset = FrameDataset(root, optional=EXPERT_TARGETS)
    except MissingFieldError:  # e.g. a rule-based dataset: no Beta parameters, value or latent
        dataset = FrameDataset(root)
    before = variant == "before"
    source: Any = OneByOne(dataset) if before else dataset
    generator = torch.Generator().manual_seed(0)
    loader = DataLoader(
        source, batch_size=batch, shuffle=True, collate_fn=collate_frames, generator=generator
    )
    model = TCP(TCPConfig())
    if not before:
        model.to(memory_format=torch.channels_last)  # type: ignore[call-overload]
    weights = LossWeights.for_model(model_kind)
    optimiser = torch.optim.Adam(model.parameters(), lr=1e-4)
    bf16 = variant == "today_bf16"
    wait = compute = 0.0
    samples = 0
    batches = iter(loader)
    import warnings

    warnings.filterwarnings("ignore", message="loss term")
    for step in range(steps + 2):  # the first two steps warm up and are not timed
        t0 = time.perf_counter()
        try:
            item = next(batches)
        except StopIteration:
            batches = iter(loader)
            item = next(batches)
        t1 = time.perf_counter()
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            out = model(item.image, item.speed, item.target_point, item.command)
        out = type(out)(*(None if v is None else v.float() for v in out))
        loss = compute_losses(out, item, weights)["total"]
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        t2 = time.perf_counter()
        if step >= 2:
            wait, compute, samples = wait + (t1 - t0), compute + (t2 - t1), samples + len(item.speed)
    return {"samples_per_s": samples / (wait + compute), "loader_share": wait / (wait + compute)}


def measure_recipe(
    root: str,
    model_kind: str,
    batch: int,
    steps: int,
    threads: int,
    first_head: bool = False,
    torch_diversity: bool = False,
) -> dict[str, float]:
    """samples/s and the loader's share of ``steps`` optimiser steps of the study recipe's training epoch;
    ``first_head``: with the semantic head as it was first (its refine conv at the 32x32 output);
    ``torch_diversity``: with the diversity loss in torch operations."""
    from dtcp_bench.models import losses

    compiled = losses.feature_diversity_loss
    if torch_diversity:
        losses.feature_diversity_loss = losses.feature_diversity_loss_torch  # compute_losses looks it up here
    try:
        return _measure_recipe(root, model_kind, batch, steps, threads, first_head)
    finally:
        losses.feature_diversity_loss = compiled


def _measure_recipe(
    root: str, model_kind: str, batch: int, steps: int, threads: int, first_head: bool
) -> dict[str, float]:
    from torch.utils.tensorboard import SummaryWriter

    from dtcp_bench.train import TrainConfig
    from dtcp_bench.train.loop import _Run
    from dtcp_bench.train.recipes import recipe

    torch.set_num_threads(threads)
    fields, network = recipe("study")
    if first_head:
        network = {**network, "semantic_refine_size": None}
    wait = [0.0]
    with tempfile.TemporaryDirectory() as out:
        config = TrainConfig(
            data=Path(root),
            model=model_kind,
            epochs=1,
            network=TCPConfig(**network),
            **{**fields, "batch_size": batch, "samples_per_epoch": batch * 2},
        )
        run = _Run(config, Path(out))
        read = run.dataset.__getitems__

        def timed_read(indices: Any) -> FrameItem:
            start = time.perf_counter()
            try:
                return read(indices)
            finally:
                wait[0] += time.perf_counter() - start

        run.dataset.__getitems__ = timed_read  # type: ignore[method-assign]  # the loader's only read
        with SummaryWriter(out) as writer:
            run.train_epoch(writer)  # two warm-up steps, not timed
            run.samples_per_epoch = batch * steps
            wait[0] = 0.0
            start = time.perf_counter()
            run.train_epoch(writer)
            total = time.perf_counter() - start
    return {"samples_per_s": batch * steps / total, "loader_share": wait[0] / total}


def _measure(args: tuple[str, str, str, int, int, int]) -> dict[str, float]:
    root, model_kind, variant, batch, steps, threads = args
    if variant.startswith("recipe"):
        first_head, torch_diversity = variant == "recipe_first_head", variant == "recipe_torch_diversity"
        return measure_recipe(root, model_kind, batch, steps, threads, first_head, torch_diversity)
    return measure(*args)


VARIANTS = ("before", "today", "today_bf16", "recipe", "recipe_first_head", "recipe_torch_diversity")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=None)
    parser.add_argument("--model", default="dtcp", choices=["tcp", "dtcp"])
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--batch", type=int, default=64, help="today's batch size (before: TCP's 32)")
    parser.add_argument("--threads", type=int, default=2, help="torch threads per process")
    parser.add_argument("--processes", type=int, default=1, help="independent copies at once, summed")
    parser.add_argument("--variants", default=",".join(VARIANTS), help="comma-separated")
    parser.add_argument("--rounds", type=int, default=3, help="alternating rounds of every variant (median)")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    print(line(), flush=True)
    figures: dict[str, Any] = {}
    with tempfile.TemporaryDirectory() as tmp:
        root = str(args.data or synthetic(Path(tmp)))
        wanted = args.variants.split(",")
        unknown = sorted(set(wanted) - set(VARIANTS))
        if unknown:
            parser.error(f"--variants: unknown {unknown}; choose from {', '.join(VARIANTS)}")
        rounds: dict[str, list[dict[str, float]]] = {v: [] for v in wanted}
        for round_ in range(args.rounds):  # alternating: a slow spell of the machine hits every variant
            for variant in wanted:
                batch = 32 if variant == "before" else args.batch
                job = (root, args.model, variant, batch, args.steps, args.threads)
                if args.processes == 1:
                    results = [_measure(job)]
                else:
                    with mp.get_context("spawn").Pool(args.processes) as pool:
                        results = pool.map(_measure, [job] * args.processes)
                rounds[variant].append(
                    {
                        "samples_per_s": sum(r["samples_per_s"] for r in results),
                        "loader_share": float(np.mean([r["loader_share"] for r in results])),
                    }
                )
                f = rounds[variant][-1]
                print(
                    f"round {round_ + 1} {variant:>10} (batch {batch}, {args.processes} process(es) x "
                    f"{args.threads} thread(s)): {f['samples_per_s']:.0f} samples/s, data loading "
                    f"{100 * f['loader_share']:.1f}% of a step",
                    flush=True,
                )
        for variant, values in rounds.items():
            figures[variant] = {
                "samples_per_s": float(np.median([r["samples_per_s"] for r in values])),
                "loader_share": float(np.median([r["loader_share"] for r in values])),
                "batch": 32 if variant == "before" else args.batch,
                "rounds": values,
            }
            f = figures[variant]
            print(
                f"median of {args.rounds} {variant:>10}: {f['samples_per_s']:.0f} samples/s, data loading "
                f"{100 * f['loader_share']:.1f}% of a step",
                flush=True,
            )

    def paired(a: str, b: str) -> float:
        """The median over rounds of a's samples/s over b's in the same round (adjacent in time)."""
        pairs = zip(rounds[a], rounds[b], strict=True)
        return float(np.median([x["samples_per_s"] / y["samples_per_s"] for x, y in pairs]))

    ratios = {}
    for variant in (v for v in VARIANTS[1:] if v in figures and "before" in figures):
        ratios[f"{variant}/before"] = paired(variant, "before")
        print(
            f"{variant} / before: {ratios[f'{variant}/before']:.2f}x, median of the rounds' ratios "
            "(target: >= 500 samples/s on 2 cores, loader < 5%)"
        )
    if {"recipe", "recipe_first_head"} <= figures.keys():
        ratios["recipe/recipe_first_head"] = paired("recipe", "recipe_first_head")
        print(
            f"recipe / recipe_first_head: {ratios['recipe/recipe_first_head']:.2f}x, median of the rounds' "
            "ratios (the semantic head's refine conv at 8x8)"
        )
    if {"recipe", "recipe_torch_diversity"} <= figures.keys():
        ratios["recipe/recipe_torch_diversity"] = paired("recipe", "recipe_torch_diversity")
        print(
            f"recipe / recipe_torch_diversity: {ratios['recipe/recipe_torch_diversity']:.2f}x, median of the "
            f"rounds' ratios (the diversity loss compiled; --model {args.model})"
        )
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        record = {**figures, "ratios": ratios, "machine": describe()}
        args.json.write_text(json.dumps(record, indent=2) + "\n")


if __name__ == "__main__":
    main()
