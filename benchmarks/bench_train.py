"""Student training speed on this machine: samples/s of the default TCP/DTCP network and the share of each
step spent waiting for data, measured over the same batches in one run.

Run: ``python benchmarks/bench_train.py [--data DIR] [--model dtcp] [--steps N] [--batch 32]``. Without
``--data`` it writes a small synthetic dataset (128x128 frames with every expert field) to a temp folder.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader

from dtcp_bench.data.dataset import EXPERT_TARGETS, FrameDataset, collate_frames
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
                }
            )
        writer.close(
            EpisodeMetadata(route_id=f"r{e}", town="synthetic", weather="ClearNoon", seeds={}, outcome="")
        )
    data.update_manifest()
    return root


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=None)
    parser.add_argument("--model", default="dtcp", choices=["tcp", "dtcp"])
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--workers", type=int, default=1)
    args = parser.parse_args()
    torch.manual_seed(0)
    with tempfile.TemporaryDirectory() as tmp:
        root = args.data or synthetic(Path(tmp))
        try:
            dataset = FrameDataset(root, optional=EXPERT_TARGETS)
        except MissingFieldError:  # e.g. a rule-based dataset: no Beta parameters, value or latent
            dataset = FrameDataset(root)
        loader = DataLoader(
            dataset, batch_size=args.batch, shuffle=True, num_workers=args.workers, collate_fn=collate_frames
        )
        model = TCP(TCPConfig())
        weights = LossWeights.for_model(args.model)
        optimiser = torch.optim.Adam(model.parameters(), lr=1e-4)
        wait = compute = 0.0
        samples = 0
        batches = iter(loader)
        for step in range(args.steps + 2):  # the first two steps warm up and are not timed
            t0 = time.perf_counter()
            try:
                batch = next(batches)
            except StopIteration:
                batches = iter(loader)
                batch = next(batches)
            t1 = time.perf_counter()
            out = model(batch.image, batch.speed, batch.target_point, batch.command)
            loss = compute_losses(out, batch, weights)["total"]
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
            t2 = time.perf_counter()
            if step >= 2:
                wait, compute, samples = wait + (t1 - t0), compute + (t2 - t1), samples + len(batch.speed)
    params = sum(p.numel() for p in model.parameters())
    print(
        f"{args.model} ({params / 1e6:.2f} M parameters, 128x128, batch {args.batch}, torch threads "
        f"{torch.get_num_threads()}): {samples / (wait + compute):.1f} samples/s; data loading "
        f"{100 * wait / (wait + compute):.1f}% of step time (target < 5%)"
    )


if __name__ == "__main__":
    main()
