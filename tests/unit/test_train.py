"""The training loop: seeded determinism, resume after a kill, NaN stop, strict checkpoint loading, top-k."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from dtcp_bench.data import EpisodeMetadata, EpisodeWriter
from dtcp_bench.data.dataset import FrameItem
from dtcp_bench.models import TCPConfig
from dtcp_bench.train import (
    CheckpointError,
    NonFiniteLossError,
    TrainConfig,
    load_checkpoint,
    loop,
    split_episodes,
    train,
)
from dtcp_bench.types import RoadOption

SIZE = 64  # [px] image height and width
FRAMES = 30  # per episode, at 10 Hz: the first 10 have the full 2 s of future labels


def _frames(seed: int) -> list[dict[str, Any]]:
    rng = np.random.default_rng(seed)
    frames = []
    for i in range(FRAMES):
        t, speed = i / 10.0, 3.0
        frames.append(
            {
                "image": rng.integers(0, 256, (SIZE, SIZE, 3), dtype=np.uint8),
                "semantic": rng.integers(0, 14, (SIZE, SIZE), dtype=np.uint8),
                "speed": np.array([speed], dtype=np.float32),
                "command": int(RoadOption.LANEFOLLOW),
                "target_point": np.array([15.0, 1.0], dtype=np.float32),
                "ego_pose": np.array([speed * t, 0.0, 0.0]),
                "action": np.array([0.5, 0.0, 0.0], dtype=np.float32),
                "alpha": rng.uniform(1.0, 5.0, 2).astype(np.float32),
                "beta": rng.uniform(1.0, 5.0, 2).astype(np.float32),
                "value": float(rng.normal()),
                "latent": rng.uniform(0.0, 1.0, 256).astype(np.float32),
            }
        )
    return frames


@pytest.fixture(scope="module")
def data_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("train_data")
    for k, episode_id in enumerate(("ep_a", "ep_b")):
        writer = EpisodeWriter(root, episode_id)
        for frame in _frames(k):
            writer.add(frame)
        writer.close(
            EpisodeMetadata(
                route_id=f"r{k}",
                town="tiny_town",
                weather="ClearNoon",
                seeds={"env": k, "agent": 0},
                outcome="completed",
                driving_score=90.0,
                agent="roach",
            )
        )
    return root


def _config(data: Path, **changes: Any) -> TrainConfig:
    base = TrainConfig(
        data=data,
        model="dtcp",
        seed=3,
        epochs=1,
        batch_size=4,
        device="cpu",
        network=TCPConfig(image_size=(SIZE, SIZE), base_width=8),
    )
    return replace(base, **changes)


def _weights(run: Path) -> dict[str, torch.Tensor]:
    model, _ = load_checkpoint(run / "checkpoints" / "last.pt")
    return model.state_dict()


def _assert_same(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> None:
    assert a.keys() == b.keys()
    for name in a:
        assert torch.equal(a[name], b[name]), name


def test_split_is_seeded_and_disjoint() -> None:
    ids = [f"ep{i}" for i in range(10)]
    train_ids, val_ids = split_episodes(ids, 0.2, seed=1)
    assert (train_ids, val_ids) == split_episodes(list(reversed(ids)), 0.2, seed=1)
    assert len(val_ids) == 2 and not set(train_ids) & set(val_ids)
    assert sorted(train_ids + val_ids) == ids


def test_same_seed_gives_identical_weights(data_root: Path, tmp_path: Path) -> None:
    best = train(_config(data_root), tmp_path / "a")
    train(_config(data_root), tmp_path / "b")
    _assert_same(_weights(tmp_path / "a"), _weights(tmp_path / "b"))
    _, payload = load_checkpoint(best)
    assert payload["epoch"] == 1 and payload["train_config"]["model"] == "dtcp"
    assert {"torch", "dtcp_bench"} <= set(payload["versions"])
    assert (tmp_path / "a" / "tensorboard").is_dir()


def test_resume_after_kill_equals_uninterrupted(
    data_root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    config = _config(data_root, epochs=2)
    train(config, tmp_path / "full")

    original_save = loop._Run.save

    def save_then_die(self: Any, val_loss: float) -> None:
        original_save(self, val_loss)
        raise KeyboardInterrupt  # the process is killed right after epoch 1's checkpoint

    monkeypatch.setattr(loop._Run, "save", save_then_die)
    with pytest.raises(KeyboardInterrupt):
        train(config, tmp_path / "killed")
    monkeypatch.setattr(loop._Run, "save", original_save)
    _, payload = load_checkpoint(tmp_path / "killed" / "checkpoints" / "last.pt")
    assert payload["epoch"] == 1

    train(config, tmp_path / "killed")
    _assert_same(_weights(tmp_path / "full"), _weights(tmp_path / "killed"))

    with pytest.raises(CheckpointError, match=r"last\.pt"):  # other settings are not resumed silently
        train(replace(config, lr=1e-3), tmp_path / "killed")


def test_nan_loss_stops_and_keeps_last_good_checkpoint(
    data_root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    poisoned = {"on": False}
    original_save, original_to_device = loop._Run.save, loop._to_device

    def save_and_poison(self: Any, val_loss: float) -> None:
        original_save(self, val_loss)
        poisoned["on"] = True  # every batch after epoch 1 carries a NaN speed

    def to_device(batch: FrameItem, device: torch.device) -> FrameItem:
        batch = original_to_device(batch, device)
        return batch._replace(speed=torch.full_like(batch.speed, math.nan)) if poisoned["on"] else batch

    monkeypatch.setattr(loop._Run, "save", save_and_poison)
    monkeypatch.setattr(loop, "_to_device", to_device)
    out = tmp_path / "nan"
    with pytest.raises(NonFiniteLossError, match=r"non-finite loss at epoch 2.*last\.pt"):
        train(_config(data_root, epochs=3), out)
    _, payload = load_checkpoint(out / "checkpoints" / "last.pt")
    assert payload["epoch"] == 1
    assert all(torch.isfinite(v).all() for v in _weights(out).values())


def test_bad_checkpoint_is_refused_naming_the_file(data_root: Path, tmp_path: Path) -> None:
    best = train(_config(data_root), tmp_path / "run")
    payload = torch.load(best, weights_only=True)
    weights = payload["model"]
    first = next(iter(weights))
    weights["renamed." + first] = weights.pop(first)
    bad = tmp_path / "wrong_key.pt"
    torch.save(payload, bad)
    with pytest.raises(CheckpointError, match=r"wrong_key\.pt"):
        load_checkpoint(bad)
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match=r"garbage\.pt"):
        load_checkpoint(garbage)


def test_top3_checkpoints_kept_with_index(data_root: Path, tmp_path: Path) -> None:
    out = tmp_path / "top"
    best = train(_config(data_root, epochs=5, lr=1e-3), out)
    index = json.loads((out / "checkpoints" / "index.json").read_text())
    losses = [entry["val_loss"] for entry in index["top"]]
    assert len(index["top"]) == 3 and losses == sorted(losses)
    kept = sorted(p.name for p in (out / "checkpoints").glob("epoch_*.pt"))
    assert kept == sorted(entry["file"] for entry in index["top"])
    assert best.name == index["best"] == index["top"][0]["file"]
    assert (out / "checkpoints" / "last.pt").is_file() and index["epochs_done"] == 5
    for entry in index["top"]:
        _, payload = load_checkpoint(out / "checkpoints" / entry["file"])
        assert payload["epoch"] == entry["epoch"]


def test_cli_builds_the_config(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from typer.testing import CliRunner

    import dtcp_bench.train
    from dtcp_bench.cli import app

    seen: dict[str, Any] = {}

    def fake_train(config: TrainConfig, out: Path) -> Path:
        seen.update(config=config, out=out)
        return out / "checkpoints" / "epoch_001.pt"

    monkeypatch.setattr(dtcp_bench.train, "train", fake_train)
    args = [
        "train",
        "--model",
        "tcp",
        "--data",
        "data/x",
        "--seed",
        "7",
        "--out",
        str(tmp_path),
        "--epochs",
        "2",
    ]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    assert seen["config"].model == "tcp" and seen["config"].seed == 7 and seen["config"].epochs == 2
    assert seen["out"] == tmp_path
    result = CliRunner().invoke(app, ["train", "--model", "dtpc", "--data", "d", "--out", str(tmp_path)])
    assert result.exit_code == 2 and "Did you mean" in result.output


def test_diversity_weight_overrides_the_dtcp_preset(data_root: Path) -> None:
    from dtcp_bench.errors import ConfigError

    run = loop._Run(_config(data_root, diversity_weight=5e-3), data_root / "unused")
    assert run.weights.diversity == 5e-3
    assert loop._Run(_config(data_root), data_root / "unused").weights.diversity == 5e-5
    with pytest.raises(ConfigError, match="diversity_weight"):
        _config(data_root, model="tcp", diversity_weight=5e-3)
    with pytest.raises(ConfigError, match="diversity_weight"):
        _config(data_root, diversity_weight=-1.0)
