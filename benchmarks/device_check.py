"""The GPU path, checked (issue 18): does the default student train on this device, give the CPU's loss,
and keep the device fed? One script, a few minutes; prints a table and writes JSON.

    python benchmarks/device_check.py --device cuda --steps 300 --json runs/bench/device.json
    python benchmarks/device_check.py --device cpu --steps 5        # the same checks on the CPU (a dry run)

1. **Loss agreement**: the default TCP (seed 0) and one fixed batch, in eval mode (no dropout, BatchNorm's
   running statistics): every loss term on the device in float32 and under AMP against the CPU's float32.
   Tolerances: float32 ``--tol-fp32`` relative (default 1e-3: CUDA convolutions may use TF32), AMP
   ``--tol-amp`` (default 3e-2: float16 autocast on CUDA, bfloat16 on the CPU).
2. **Training speed**: ``--steps`` optimiser steps of the default student on a synthetic dataset written to
   a temp folder (128x128 frames with every expert field, as ``bench_train.py``), through the project's
   ``FrameDataset`` and a DataLoader with ``--workers`` processes and pinned memory; samples/s, and the
   loader's share of the step (time blocked on the next batch over the whole step, the device synchronised
   at every step's end). Target on a GPU: loader share < 10 %.

Exit status 1 when a loss differs by more than its tolerance.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
import warnings
from pathlib import Path
from typing import Any

import torch
from torch.utils.data import DataLoader

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_train import synthetic  # the benchmarks folder is not a package

from dtcp_bench.data.dataset import EXPERT_TARGETS, FrameDataset, FrameItem, collate_frames
from dtcp_bench.models import TCP, LossWeights, TCPConfig, compute_losses
from dtcp_bench.train.loop import resolve_device

warnings.filterwarnings("ignore", message="loss term")


def _to(batch: FrameItem, device: torch.device) -> FrameItem:
    return type(batch)(
        *(v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v for v in batch)
    )


def _autocast(device: torch.device, amp: bool) -> Any:
    dtype = torch.float16 if device.type == "cuda" else torch.bfloat16
    return torch.autocast(device.type, dtype=dtype, enabled=amp)


def _losses(model: TCP, batch: FrameItem, device: torch.device, amp: bool) -> dict[str, float]:
    weights = LossWeights.for_model("dtcp")
    with torch.no_grad(), _autocast(device, amp):
        out = model(batch.image, batch.speed, batch.target_point, batch.command)
    out = type(out)(*(None if v is None else v.float() for v in out))
    return {k: float(v) for k, v in compute_losses(out, batch, weights).items()}


def loss_agreement(dataset: FrameDataset, device: torch.device, batch_size: int) -> dict[str, Any]:
    """Every loss term of one fixed batch: the CPU in float32, the device in float32 and under AMP."""
    torch.manual_seed(0)
    cpu_model = TCP(TCPConfig()).eval()
    batch = collate_frames([dataset[i] for i in range(batch_size)])
    reference = _losses(cpu_model, batch, torch.device("cpu"), amp=False)
    model = TCP(TCPConfig())
    model.load_state_dict(cpu_model.state_dict())
    model = model.to(device).eval()
    on_device = _to(batch, device)
    out: dict[str, Any] = {"cpu_fp32": reference}
    for name, amp in (("device_fp32", False), ("device_amp", True)):
        got = _losses(model, on_device, device, amp)
        rel = {k: abs(got[k] - reference[k]) / max(abs(reference[k]), 1e-12) for k in reference}
        out[name] = got
        out[f"{name}_max_rel_diff"] = max(rel.values())
        out[f"{name}_worst_term"] = max(rel, key=lambda k: rel[k])
    return out


def train_speed(
    dataset: FrameDataset, device: torch.device, amp: bool, steps: int, batch_size: int, workers: int
) -> dict[str, float]:
    """samples/s and the loader's share of ``steps`` training steps (two warm-up steps not timed)."""
    torch.manual_seed(0)
    model = TCP(TCPConfig()).to(device).to(memory_format=torch.channels_last)  # type: ignore[call-overload]
    optimiser = torch.optim.Adam(model.parameters(), lr=1e-4)
    scaler = torch.amp.GradScaler(device.type, enabled=amp and device.type == "cuda")
    weights = LossWeights.for_model("dtcp")
    loader = DataLoader(
        dataset,
        batch_size=batch_size,
        shuffle=True,
        num_workers=workers,
        collate_fn=collate_frames,
        pin_memory=device.type == "cuda",
        persistent_workers=workers > 0,
        generator=torch.Generator().manual_seed(0),
    )
    batches = iter(loader)
    wait = total = 0.0
    samples = 0
    for step in range(steps + 2):
        t0 = time.perf_counter()
        try:
            item = next(batches)
        except StopIteration:
            batches = iter(loader)
            item = next(batches)
        item = _to(item, device)
        t1 = time.perf_counter()
        with _autocast(device, amp):
            out = model(item.image, item.speed, item.target_point, item.command)
        out = type(out)(*(None if v is None else v.float() for v in out))
        loss = compute_losses(out, item, weights)["total"]
        optimiser.zero_grad(set_to_none=True)
        scaler.scale(loss).backward()
        scaler.step(optimiser)
        scaler.update()
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        t2 = time.perf_counter()
        if step >= 2:
            wait, total, samples = wait + (t1 - t0), total + (t2 - t0), samples + len(item.speed)
    return {"samples_per_s": samples / total, "loader_share": wait / total, "steps": steps}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="auto", help="auto (CUDA when present), cuda, cuda:N or cpu")
    parser.add_argument("--steps", type=int, default=300, help="timed training steps per precision")
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--workers", type=int, default=4, help="DataLoader worker processes")
    parser.add_argument("--episodes", type=int, default=8, help="synthetic episodes of 120 frames")
    parser.add_argument("--tol-fp32", type=float, default=1e-3)
    parser.add_argument("--tol-amp", type=float, default=3e-2)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    device = resolve_device(args.device)
    card = torch.cuda.get_device_name(device) if device.type == "cuda" else "CPU"
    print(f"device: {device} ({card}); torch {torch.__version__}", flush=True)
    with tempfile.TemporaryDirectory() as tmp:
        root = synthetic(Path(tmp), episodes=args.episodes)
        dataset = FrameDataset(root, optional=EXPERT_TARGETS)
        agreement = loss_agreement(dataset, device, args.batch)
        speed = {
            name: train_speed(dataset, device, amp, args.steps, args.batch, args.workers)
            for name, amp in (("fp32", False), ("amp", True))
        }
    ok = {
        "fp32": agreement["device_fp32_max_rel_diff"] <= args.tol_fp32,
        "amp": agreement["device_amp_max_rel_diff"] <= args.tol_amp,
    }
    for name, tol in (("fp32", args.tol_fp32), ("amp", args.tol_amp)):
        key = f"device_{name}"
        verdict = "ok" if ok[name] else "FAILED"
        print(
            f"loss vs CPU float32, {name:>4}: max relative difference {agreement[f'{key}_max_rel_diff']:.2e} "
            f"({agreement[f'{key}_worst_term']}), tolerance {tol:g}: {verdict}"
        )
    for name, figures in speed.items():
        print(
            f"training, {name:>4} (batch {args.batch}, {args.workers} loader workers): "
            f"{figures['samples_per_s']:.0f} samples/s, "
            f"loader {100 * figures['loader_share']:.1f} % of a step"
        )
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        report = {
            "device": str(device),
            "card": card,
            "torch": torch.__version__,
            "batch": args.batch,
            "workers": args.workers,
            "tolerances": {"fp32": args.tol_fp32, "amp": args.tol_amp},
            "loss": agreement,
            "speed": speed,
            "ok": ok,
        }
        args.json.write_text(json.dumps(report, indent=2) + "\n")
    return 0 if all(ok.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
