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

from dtcp_bench.data import DatasetRoot, EpisodeMetadata, EpisodeWriter
from dtcp_bench.data.dataset import FrameItem
from dtcp_bench.errors import ConfigError, UnknownNameError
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
    DatasetRoot(root, {"kind": "test"}).update_manifest()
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


def _train_killed_after_first_checkpoint(
    config: TrainConfig, out: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Train ``config`` into ``out`` as a process killed right after epoch 1's checkpoint."""
    original_save = loop._Run.save

    def save_then_die(self: Any, val_loss: float) -> None:
        original_save(self, val_loss)
        raise KeyboardInterrupt

    monkeypatch.setattr(loop._Run, "save", save_then_die)
    with pytest.raises(KeyboardInterrupt):
        train(config, out)
    monkeypatch.setattr(loop._Run, "save", original_save)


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
    assert {"torch", "dtcp_bench", "cpu"} <= set(payload["versions"])
    assert (tmp_path / "a" / "tensorboard").is_dir()


def test_resume_after_kill_equals_uninterrupted(
    data_root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    config = _config(data_root, epochs=2)
    train(config, tmp_path / "full")

    _train_killed_after_first_checkpoint(config, tmp_path / "killed", monkeypatch)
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
    assert seen["config"].batch_size == 32 and seen["config"].schedule == "step"  # TCP's recipe by default
    result = CliRunner().invoke(
        app, [*args, "--recipe", "study", "--set", "restart_weight=6", "--set", 'network={"base_width": 8}']
    )
    assert result.exit_code == 0, result.output
    config = seen["config"]
    assert config.batch_size == 64 and config.schedule == "cosine" and config.semantic_weight == 0.5
    assert (
        config.restart_weight == 6
        and config.network.semantic_classes == 14
        and config.network.base_width == 8
    )
    result = CliRunner().invoke(app, [*args, "--set", "restart_wieght=6"])
    assert result.exit_code == 2 and "restart_weight" in result.output  # the nearest field is suggested
    result = CliRunner().invoke(app, ["train", "--model", "dtpc", "--data", "d", "--out", str(tmp_path)])
    assert result.exit_code == 2 and "key '--model'" in result.output
    assert 'Did you mean "dtcp"' in result.output


def test_diversity_weight_overrides_the_dtcp_preset(data_root: Path) -> None:
    from dtcp_bench.errors import ConfigError

    run = loop._Run(_config(data_root, diversity_weight=5e-3), data_root / "unused")
    assert run.weights.diversity == 5e-3
    assert loop._Run(_config(data_root), data_root / "unused").weights.diversity == 5e-5
    with pytest.raises(ConfigError, match="diversity_weight"):
        _config(data_root, model="tcp", diversity_weight=5e-3)
    with pytest.raises(ConfigError, match="diversity_weight"):
        _config(data_root, diversity_weight=-1.0)


def test_lr_schedule_warmup_then_cosine(data_root: Path) -> None:
    config = _config(data_root, epochs=2, schedule="cosine", warmup_steps=2, min_lr_factor=0.1)
    run = loop._Run(config, Path("unused"))
    assert run.steps_per_epoch == 3 and run.total_steps == 6  # 10 frames (ep_a or ep_b) / batch 4
    factors = [run.lr_factor(step) for step in range(7)]
    # warm-up 1/2, 2/2; then the cosine from step 2 (= warmup_steps) over the 4 steps left, down to 0.1
    cosine = [0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * k / 4)) for k in range(4)]
    expected = [0.5, 1.0, *cosine, 0.1]
    assert factors == pytest.approx(expected)
    step = loop._Run(_config(data_root, epochs=4, lr_step_epochs=2, lr_gamma=0.5), Path("unused"))
    assert [step.lr_factor(k * step.steps_per_epoch) for k in range(4)] == [
        1.0,
        1.0,
        0.5,
        0.5,
    ]  # TCP's StepLR


def test_standstill_frames_are_weighted_and_sampled(tmp_path: Path) -> None:
    root = tmp_path / "still"
    writer = EpisodeWriter(root, "ep")
    for i, frame in enumerate(_frames(0)):
        if i < 10:  # ten standstill frames: 0-5 holding the brake, 6-9 moving off
            frame["speed"] = np.array([0.0], dtype=np.float32)
            frame["action"] = np.array([0.0, 1.0, 0.0] if i < 6 else [0.6, 0.0, 0.0], dtype=np.float32)
        writer.add(frame)
    writer.close(EpisodeMetadata(route_id="r", town="t", weather="ClearNoon", seeds={}, outcome="completed"))
    DatasetRoot(root, {"kind": "test"}).update_manifest()
    config = _config(root, val_fraction=0.0, standstill_weight=0.25, restart_weight=3.0)
    run = loop._Run(config, Path("unused"))
    assert run.sample_weights.tolist() == [0.25] * 6 + [3.0] * 4  # only the first 10 have full futures
    assert run.resample and run.samples_per_epoch == round(6 * 0.25 + 4 * 3.0)
    strided = loop._Run(replace(config, frame_stride=3), Path("unused"))
    assert strided.train_rows.tolist() == [0, 3, 6, 9]


def test_tcp_val_loss_and_open_loop_metrics_on_hand_values() -> None:
    from dtcp_bench.data.schema import EXPERT_REASONS
    from dtcp_bench.models.losses import decode_beta_actions, tcp_val_loss
    from dtcp_bench.policy.controllers import decode_beta

    alpha = torch.tensor([[3.0, 2.0], [0.5, 0.5], [0.8, 3.0], [4.0, 0.9]])
    beta = torch.tensor([[1.5, 2.0], [1.5, 0.5], [5.5, 3.0], [2.0, 0.9]])
    np.testing.assert_allclose(
        decode_beta_actions(alpha, beta).numpy(), decode_beta(alpha.numpy(), beta.numpy()), atol=1e-6
    )
    # frame 0: acc = 2·(2/2.5) − 1 = 0.6, steer 0: control (0.6, 0, 0) against the expert's (0.5, 0.2, 0.1)
    outputs = loop.TCPOutputs(*([None] * len(loop.TCPOutputs._fields)))._replace(
        alpha=alpha[:1], beta=beta[:1], waypoints=torch.zeros(1, 4, 2)
    )
    batch = FrameItem(
        image=torch.zeros(1),
        speed=torch.zeros(1),
        command=torch.zeros(1, 6),
        target_point=torch.zeros(1, 2),
        action=torch.tensor([[0.5, 0.2, 0.1]]),
        future_waypoints=torch.ones(1, 4, 2),
        future_action=torch.zeros(1, 4, 3),
    )
    assert float(tcp_val_loss(outputs, batch)[0]) == pytest.approx(1.0 + 0.1 + 5 * 0.1 + 0.2)

    red, ped = EXPERT_REASONS.index("red"), EXPERT_REASONS.index("pedestrian")
    frames = {
        "waypoint_l1": np.array([1.0, 2.0, 3.0, 0.0]),
        # student control (throttle, brake, steer) and the expert's
        "control": np.array([[0, 0.5, 0], [0.4, 0, 0], [0, 0.9, 0], [0.3, 0, 0.1]]),
        "expert": np.array([[0, 1.0, 0], [0, 0.6, 0], [0, 0.0, 0], [0.5, 0, 0.0]]),
        "speed": np.array([3.0, 4.0, 0.0, 0.0]),
        "reason": np.array([red, ped, red, 0]),
    }
    m = loop.open_loop_metrics(frames)
    assert m["waypoint_l1"] == 1.5 and m["expert_brake_frames"] == 2
    assert m["brake_recall"] == 0.5 and m["brake_precision"] == 0.5  # frame 0 hit, 1 missed, 2 false alarm
    assert m["brake_recall_red"] == 1.0 and m["brake_recall_pedestrian"] == 0.0
    assert m["go_recall"] == 1.0  # frame 3: standstill, expert throttles, student throttles
    assert m["steer_l1"] == pytest.approx(0.025)


def test_metrics_file_and_learning_curve_checkpoints(data_root: Path, tmp_path: Path) -> None:
    out = tmp_path / "curve"
    train(_config(data_root, epochs=3, keep_every_epochs=2, keep_top_k=1), out)
    rows = loop.read_metrics(out)
    assert [r["epoch"] for r in rows] == [1, 2, 3]
    assert rows[-1]["step"] == 9 and rows[-1]["samples_seen"] == 36
    assert {"waypoint_l1", "brake_recall", "steer_l1"} <= set(rows[0]["open_loop"])
    index = json.loads((out / "checkpoints" / "index.json").read_text())
    assert index["every"] == ["epoch_002.pt"] and (out / "checkpoints" / "every" / "epoch_002.pt").is_file()
    # a resume from epoch 2 rewrites epoch 3's line instead of appending a second one
    loop._append_metrics(out, {**rows[1], "epoch": 2})
    assert [r["epoch"] for r in loop.read_metrics(out)] == [1, 2]


def test_semantic_head_loss_and_reason_weights(tmp_path: Path) -> None:
    from dtcp_bench.data.schema import EXPERT_REASONS

    root = tmp_path / "sem"
    writer = EpisodeWriter(root, "ep")
    passing = EXPERT_REASONS.index("passing")
    for i, frame in enumerate(_frames(0)):
        frame["semantic"] = np.full((SIZE, SIZE), i % 14, dtype=np.uint8)
        frame["expert_reason"] = np.int8(passing if i == 25 else 0)
        writer.add(frame)
    writer.close(EpisodeMetadata(route_id="r", town="t", weather="ClearNoon", seeds={}, outcome="completed"))
    DatasetRoot(root, {"kind": "test"}).update_manifest()
    network = TCPConfig(image_size=(SIZE, SIZE), base_width=8, semantic_classes=14, semantic_size=(16, 16))
    config = _config(
        root, val_fraction=0.0, network=network, semantic_weight=0.5, reason_weights={"passing": 4}
    )
    run = loop._Run(config, Path("unused"))
    # frame 25 passes an obstacle: frames 5..25 (whose next 2 s reach it) weigh 4, the rest 1
    assert run.sample_weights.tolist() == [1.0] * 5 + [4.0] * 5  # only frames 0-9 have full futures
    batch = run.dataset.__getitems__([0, 3])
    assert batch.semantic is not None and batch.semantic.shape == (2, 16, 16)
    assert batch.semantic[1].unique().tolist() == [3]  # frame 3's map is all class 3
    outputs = run._outputs(batch, training=True)
    assert outputs.semantic is not None and outputs.semantic.shape == (2, 14, 16, 16)
    terms = run._losses(outputs, batch, "test")
    assert 0.5 * math.log(14) * 0.5 < float(terms["semantic"].detach()) < 0.5 * math.log(14) * 2  # ~uniform
    with pytest.raises(ConfigError, match="semantic_weight"):
        loop._Run(replace(config, network=replace(network, semantic_classes=0)), Path("unused"))
    with pytest.raises(UnknownNameError, match="passin"):
        replace(config, reason_weights={"passin": 2.0})


def test_a_checkpoint_is_written_in_one_atomic_write_with_torch_saves_bytes(tmp_path: Path) -> None:
    from dtcp_bench.models.checkpoint import save_atomic

    payload = {"model": {"w": torch.arange(6.0).reshape(2, 3)}, "train_config": {"lr": 1, "size": (64, 64)}}
    save_atomic(payload, tmp_path / "run" / "last.pt")
    with open(tmp_path / "handle.pt", "wb") as handle:  # how it was saved before: into an open file
        torch.save(payload, handle)
    assert (tmp_path / "run" / "last.pt").read_bytes() == (tmp_path / "handle.pt").read_bytes()
    assert [p.name for p in (tmp_path / "run").iterdir()] == ["last.pt"]  # no temporary file left


def _augment(prob: float, brightness: float = 0.0, contrast: float = 0.0, noise: float = 0.0) -> Any:
    from dtcp_bench.data.dataset import Normalisation
    from dtcp_bench.train.loop import PhotometricAugment

    config = replace(
        TrainConfig(data=Path("unused")),
        augment_prob=prob,
        augment_brightness=brightness,
        augment_contrast=contrast,
        augment_noise=noise,
    )
    return PhotometricAugment(config, Normalisation())


def test_photometric_augment_transforms() -> None:
    """Each transform on its own, on mid-grey frames with a 0.1 ramp (pixel scale): a brightness shift moves
    every pixel by the same amount in [−0.15, 0.15], a contrast change keeps each channel's mean and scales
    the ramp by a factor in [0.75, 1.25], noise has std 0.03; prob 0 leaves the batch untouched, and the
    result stays inside the valid pixel range."""
    from dtcp_bench.data.dataset import Normalisation

    norm = Normalisation()
    ramp = np.linspace(0.45, 0.55, 64, dtype=np.float32)
    pixels = np.broadcast_to(ramp[None, :, None], (64, 64, 3))
    images = norm.batch(np.round(np.broadcast_to(pixels, (8, 64, 64, 3)) * 255).astype(np.uint8))
    std = torch.tensor(norm.std).view(1, 3, 1, 1)
    torch.manual_seed(0)
    assert torch.equal(_augment(0.0, 0.15, 0.25, 0.03)(images.clone()), images)

    shifted = (_augment(1.0, brightness=0.15)(images.clone()) - images) * std  # pixel scale
    per_frame = shifted.flatten(1)
    assert torch.allclose(per_frame, per_frame[:, :1].expand_as(per_frame), atol=1e-5)
    assert float(per_frame.abs().max()) <= 0.15 + 1e-5 and float(per_frame[:, 0].std()) > 0.01

    contrasted = _augment(1.0, contrast=0.25)(images.clone())
    assert torch.allclose(contrasted.mean(dim=(2, 3)), images.mean(dim=(2, 3)), atol=1e-5)
    ramp_ends = (images[..., -1] - images[..., 0]).flatten(1)
    spread = (contrasted[..., -1] - contrasted[..., 0]).flatten(1) / ramp_ends
    factors = spread[:, 0]
    assert torch.allclose(spread, factors[:, None].expand_as(spread), atol=1e-4)
    assert float(factors.min()) >= 0.75 - 1e-5 and float(factors.max()) <= 1.25 + 1e-5

    noisy = ((_augment(1.0, noise=0.03)(images.clone()) - images) * std).flatten()
    assert abs(float(noisy.std()) - 0.03) < 0.002 and abs(float(noisy.mean())) < 0.002

    white = norm.batch(np.full((2, 8, 8, 3), 255, np.uint8))
    brightened = _augment(1.0, brightness=0.15)(white.clone())
    assert float((brightened * std + torch.tensor(norm.mean).view(1, 3, 1, 1)).max()) <= 1.0 + 1e-6


def test_photometric_augment_touches_only_the_frames_it_fires_on() -> None:
    """At prob 0.2 per transform about half the frames are touched (1 − 0.8³ = 0.49), the others keep their
    values bit for bit, and the same torch seed gives the same batch."""
    from dtcp_bench.data.dataset import Normalisation

    images = Normalisation().batch(np.random.default_rng(0).integers(0, 256, (400, 8, 8, 3), dtype=np.uint8))
    augment = _augment(0.2, 0.15, 0.25, 0.03)
    torch.manual_seed(3)
    first = augment(images.clone())
    torch.manual_seed(3)
    assert torch.equal(augment(images.clone()), first)
    touched = (first != images).flatten(1).any(dim=1)
    assert 0.40 < float(touched.float().mean()) < 0.58


def test_bf16_auto_follows_the_device_and_a_resumed_run_keeps_its_precision(
    data_root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    cpu = torch.device("cpu")
    assert loop.resolve_bf16(True, cpu) is True and loop.resolve_bf16(False, cpu) is False

    def native(on: bool) -> None:  # what the CPU reports: AMX / AVX512-BF16
        monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: False)
        monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: on)

    native(False)
    assert loop.resolve_bf16("auto", cpu) is False
    native(True)
    assert loop.resolve_bf16("auto", cpu) is True
    with pytest.raises(CheckpointError, match=r"bf16"):  # neither a bool nor "auto"
        TrainConfig.from_dict({**_config(data_root).to_dict(), "bf16": "yes"})

    native(False)  # trained on a CPU without bfloat16: float32, recorded per epoch and in the checkpoint
    config = _config(data_root, epochs=2, bf16="auto")
    train(_config(data_root, epochs=2, bf16=False), tmp_path / "float32")
    _train_killed_after_first_checkpoint(config, tmp_path / "auto", monkeypatch)
    _, payload = load_checkpoint(tmp_path / "auto" / "checkpoints" / "last.pt")
    assert payload["state"]["bf16"] is False and payload["train_config"]["bf16"] == "auto"

    native(True)  # resumed where "auto" would choose bfloat16: the run goes on in float32, and says so
    with caplog.at_level("WARNING"):
        train(config, tmp_path / "auto")
    assert "trained in float32 and goes on in it" in caplog.text
    assert [r["precision"] for r in loop.read_metrics(tmp_path / "auto")] == ["float32", "float32"]
    _assert_same(_weights(tmp_path / "float32"), _weights(tmp_path / "auto"))
