"""Frames per second of the dataset loader against a small CNN's training step, measured in the same run.

Run: ``python benchmarks/bench_loader.py [--frames 2000] [--size 128] [--workers 2] [--json PATH]``. A
synthetic dataset (random images and labels, written with :class:`EpisodeWriter` into a temporary folder) is
read through :class:`FrameDataset` and a torch ``DataLoader`` (decode, normalise, collate) with nothing
downstream; the model figure is a 4-layer CNN trained on already-collated batches of the same size on the same
machine. The loader should be far above the model (the ratio), so training is never input-bound.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.utils.data import DataLoader

from dtcp_bench.data.dataset import FrameDataset, FrameItem, collate_frames
from dtcp_bench.data.schema import EpisodeMetadata
from dtcp_bench.data.writer import EpisodeWriter

FRAMES_PER_EPISODE = 200  # 20 s at 10 Hz


def write_synthetic(root: Path, frames: int, size: int, seed: int = 0) -> None:
    rng = np.random.default_rng(seed)
    for e in range(0, frames, FRAMES_PER_EPISODE):
        writer = EpisodeWriter(root, f"synthetic-{e // FRAMES_PER_EPISODE:04d}")
        for i in range(min(FRAMES_PER_EPISODE, frames - e)):
            writer.add(
                {
                    "image": rng.integers(0, 256, (size, size, 3), dtype=np.uint8),
                    "speed": np.float32(rng.uniform(0, 10)),
                    "command": 4,
                    "target_point": rng.normal(size=2).astype(np.float32),
                    "ego_pose": np.array([i * 0.5, 0.0, 0.0], dtype=np.float32),
                    "action": rng.uniform(0, 1, 3).astype(np.float32),
                }
            )
        writer.close(EpisodeMetadata("synthetic", "none", "ClearNoon", {"env": e}, "completed"))


def loader_fps(dataset: FrameDataset, batch: int, workers: int, epochs: int) -> float:
    loader = DataLoader(
        dataset,
        batch_size=batch,
        shuffle=True,
        num_workers=workers,
        collate_fn=collate_frames,
        persistent_workers=workers > 0,
    )
    for _ in loader:  # warm-up epoch: worker start-up and page cache
        pass
    n, t0 = 0, time.perf_counter()
    for _ in range(epochs):
        for item in loader:
            n += item.image.shape[0]
    return n / (time.perf_counter() - t0)


class SmallCnn(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.features = nn.Sequential(
            nn.Conv2d(3, 32, 5, stride=2, padding=2),
            nn.ReLU(),
            nn.Conv2d(32, 64, 3, stride=2, padding=1),
            nn.ReLU(),
            nn.Conv2d(64, 128, 3, stride=2, padding=1),
            nn.ReLU(),
            nn.Conv2d(128, 128, 3, stride=2, padding=1),
            nn.ReLU(),
            nn.AdaptiveAvgPool2d(1),
            nn.Flatten(),
        )
        self.head = nn.Linear(128 + 1 + 2, 3)

    def forward(self, item: FrameItem) -> torch.Tensor:
        z = self.features(item.image)
        out: torch.Tensor = self.head(torch.cat([z, item.speed[:, None], item.target_point], dim=1))
        return out


def model_fps(dataset: FrameDataset, batch: int, steps: int) -> float:
    model = SmallCnn()
    optimiser = torch.optim.Adam(model.parameters(), lr=1e-3)
    item = collate_frames([dataset[i] for i in range(batch)])

    def step() -> None:
        loss = nn.functional.l1_loss(model(item), item.action)
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()

    for _ in range(2):  # warm-up
        step()
    t0 = time.perf_counter()
    for _ in range(steps):
        step()
    return steps * batch / (time.perf_counter() - t0)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=2000)
    parser.add_argument("--size", type=int, default=128, help="image height and width [px]")
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--workers", type=int, default=2, help="DataLoader worker processes")
    parser.add_argument("--epochs", type=int, default=2, help="timed loader epochs")
    parser.add_argument("--steps", type=int, default=10, help="timed training steps")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        t0 = time.perf_counter()
        write_synthetic(root, args.frames, args.size)
        write_s = time.perf_counter() - t0
        dataset = FrameDataset(root, full_future_only=False)
        loader = loader_fps(dataset, args.batch, args.workers, args.epochs)
        model = model_fps(dataset, args.batch, args.steps)
    ratio = loader / model
    print(f"synthetic dataset: {args.frames} frames {args.size}x{args.size}, written in {write_s:.1f} s")
    print(f"DataLoader ({args.workers} workers, batch {args.batch}): {loader:9.0f} frames/s")
    print(f"small CNN training (torch {torch.get_num_threads()} threads):  {model:9.0f} frames/s")
    print(f"loader / model: {ratio:.1f}x")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(
            json.dumps(
                {"loader_fps": loader, "model_fps": model, "ratio": ratio, "args": vars(args)},
                default=str,
                indent=2,
            )
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
