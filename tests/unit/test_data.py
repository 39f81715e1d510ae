"""The dataset: schema, atomic episode writer, manifest merge, verifier and the torch Dataset."""

from __future__ import annotations

import json
import math
import multiprocessing
import os
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from dtcp_bench.data import (
    DatasetError,
    DatasetRoot,
    EpisodeMetadata,
    EpisodeWriter,
    MissingFieldError,
    load_episode,
    verify,
)
from dtcp_bench.data.schema import EPISODES_DIR, TEMP_PREFIX, derive_future, ego_frame
from dtcp_bench.errors import ConfigError, UnknownNameError
from dtcp_bench.types import RoadOption

H, W = 32, 32
PROVENANCE = {"expert_sha256": "abc", "suite_sha256": "def", "seeds": [0, 1], "git_sha": "0123"}


def metadata(route_id: str = "r0", agent: str = "roach") -> EpisodeMetadata:
    return EpisodeMetadata(
        route_id=route_id,
        town="tiny_town",
        weather="ClearNoon",
        seeds={"env": 3, "agent": 0},
        outcome="completed",
        driving_score=87.5,
        agent=agent,
    )


def make_frames(
    n: int = 20, seed: int = 0, expert: bool = True, speed: float = 2.0, heading: float = 0.0
) -> list[dict[str, Any]]:
    """Frames at 10 Hz of an ego driving straight along ``heading`` at ``speed`` [m/s], random pixels."""
    rng = np.random.default_rng(seed)
    frames = []
    for i in range(n):
        t = i / 10.0
        frame: dict[str, Any] = {
            "image": rng.integers(0, 256, (H, W, 3), dtype=np.uint8),
            "semantic": rng.integers(0, 14, (H, W), dtype=np.uint8),
            "speed": np.array([speed], dtype=np.float32),
            "command": [int(RoadOption.LANEFOLLOW), int(RoadOption.VOID), int(RoadOption.CHANGELANELEFT)][
                i % 3
            ],
            "target_point": np.array([20.0, 1.0], dtype=np.float32),
            "ego_pose": np.array(
                [5.0 + speed * t * math.cos(heading), -3.0 + speed * t * math.sin(heading), heading]
            ),
            "action": np.array([0.5, 0.0, 0.01 * i], dtype=np.float32),
        }
        if expert:
            frame |= {
                "alpha": np.array([2.0 + i, 3.0], dtype=np.float32),
                "beta": np.array([4.0, 5.0 + i], dtype=np.float32),
                "value": float(i),
                "latent": np.full(256, i, dtype=np.float32),
            }
        frames.append(frame)
    return frames


def write_episode(root: Path, episode_id: str, frames: list[dict[str, Any]], agent: str = "roach") -> Path:
    writer = EpisodeWriter(root, episode_id)
    for frame in frames:
        writer.add(frame)
    return writer.close(metadata(episode_id, agent))


@pytest.fixture
def dataset(tmp_path: Path) -> tuple[Path, dict[str, list[dict[str, Any]]]]:
    """Two episodes: a Roach-like expert (all fields) and a rule-based one (no alpha/beta/value/latent)."""
    root = tmp_path / "ds"
    data_root = DatasetRoot(root, PROVENANCE)
    frames = {"ep_roach": make_frames(20, 0, True), "ep_rule": make_frames(20, 1, False)}
    write_episode(root, "ep_roach", frames["ep_roach"])
    write_episode(root, "ep_rule", frames["ep_rule"], agent="rule_based")
    data_root.update_manifest()
    return root, frames


def test_round_trip_is_exact(dataset: tuple[Path, dict[str, list[dict[str, Any]]]]) -> None:
    root, frames = dataset
    episode = load_episode(root / EPISODES_DIR / "ep_roach")
    assert episode.num_frames == 20
    assert episode.metadata == metadata("ep_roach")
    image = episode.array("image")
    assert isinstance(image, np.memmap) and image.dtype == np.uint8 and image.shape == (20, H, W, 3)
    np.testing.assert_array_equal(image, np.stack([f["image"] for f in frames["ep_roach"]]))
    np.testing.assert_array_equal(
        episode.array("semantic"), np.stack([f["semantic"] for f in frames["ep_roach"]])
    )
    assert episode.array("speed").shape == (20,) and episode.array("command").dtype == np.int8
    np.testing.assert_array_equal(episode.array("command")[:3], [4, -1, 5])
    np.testing.assert_array_equal(episode.array("latent")[7], np.full(256, 7.0))
    assert verify(root) == []


def test_absent_fields_stay_absent(dataset: tuple[Path, dict[str, list[dict[str, Any]]]]) -> None:
    root, _ = dataset
    rule = load_episode(root / EPISODES_DIR / "ep_rule")
    for name in (
        "alpha",
        "beta",
        "value",
        "latent",
        "future_alpha",
        "future_beta",
        "future_latent",
        "instance",
    ):
        assert name not in rule.fields
        assert not (rule.path / f"{name}.npy").exists()
    with pytest.raises(MissingFieldError, match=r"ep_rule.*episode\.json.*'latent'"):
        rule.array("latent")
    roach = load_episode(root / EPISODES_DIR / "ep_roach")
    assert {"alpha", "beta", "value", "latent", "future_alpha", "future_latent"} <= roach.fields
    manifest = json.loads((root / "manifest.json").read_text())
    assert manifest["field_counts"]["latent"] == 1 and manifest["field_counts"]["image"] == 2


def test_future_waypoints_straight_line() -> None:
    """+x at 2 m/s, 10 Hz: waypoints every 5 frames are 1, 2, 3, 4 m ahead."""
    poses = np.array([[2.0 * i / 10, 0.0, 0.0] for i in range(30)])
    out = derive_future({"ego_pose": poses, "action": np.zeros((30, 3))}, frame_rate=10.0)
    np.testing.assert_allclose(out["future_waypoints"][0], [[1, 0], [2, 0], [3, 0], [4, 0]], atol=1e-6)
    np.testing.assert_allclose(out["future_waypoints"][9], [[1, 0], [2, 0], [3, 0], [4, 0]], atol=1e-6)
    assert out["future_valid"][:10].all() and not out["future_valid"][10:].any()  # frame 9 + 20 = 29 is last
    np.testing.assert_allclose(out["future_waypoints"][29], 0.0, atol=1e-6)  # padded with the last pose


def test_future_waypoints_rotated_and_future_labels() -> None:
    """Heading +90° (highway-env: +y): driving along +y is straight ahead; a point at +x is to the left."""
    poses = np.array([[5.0, -3.0 + 2.0 * i / 10, math.pi / 2] for i in range(25)])
    actions = np.arange(75, dtype=np.float32).reshape(25, 3)
    out = derive_future({"ego_pose": poses, "action": actions}, frame_rate=10.0)
    np.testing.assert_allclose(out["future_waypoints"][0], [[1, 0], [2, 0], [3, 0], [4, 0]], atol=1e-6)
    np.testing.assert_allclose(ego_frame(np.array([6.0, -3.0]), poses[0]), [0.0, -1.0], atol=1e-9)
    np.testing.assert_array_equal(out["future_action"][2], actions[[7, 12, 17, 22]])
    # a 45° heading, diagonal motion and a lateral offset
    pose = np.array([0.0, 0.0, math.pi / 4])
    np.testing.assert_allclose(ego_frame(np.array([1.0, 1.0]), pose), [math.sqrt(2), 0.0], atol=1e-9)
    np.testing.assert_allclose(ego_frame(np.array([-1.0, 1.0]), pose), [0.0, math.sqrt(2)], atol=1e-9)


def test_rotated_episode_written(tmp_path: Path) -> None:
    path = write_episode(tmp_path, "turned", make_frames(25, heading=math.pi / 2, expert=False))
    waypoints = load_episode(path).array("future_waypoints")
    np.testing.assert_allclose(waypoints[3], [[1, 0], [2, 0], [3, 0], [4, 0]], atol=1e-5)


def test_writer_rejects_bad_frames(tmp_path: Path) -> None:
    writer = EpisodeWriter(tmp_path, "bad")
    frame = make_frames(1)[0]
    with pytest.raises(UnknownNameError, match="Did you mean"):
        writer.add({**frame, "latnet": np.zeros(256)})
    with pytest.raises(DatasetError, match="derived"):
        writer.add({**frame, "future_waypoints": np.zeros((4, 2))})
    with pytest.raises(DatasetError, match=r"'latent': expected shape \(256,\)"):
        writer.add({**frame, "latent": np.zeros(128)})
    writer.add(frame)
    with pytest.raises(DatasetError, match="same fields"):
        writer.add({k: v for k, v in frame.items() if k != "latent"})
    with pytest.raises(DatasetError, match="RoadOption"):
        writer.add({**frame, "command": 9})
    write_episode(tmp_path, "ok", make_frames(3))
    with pytest.raises(DatasetError, match="already finished"):
        EpisodeWriter(tmp_path, "ok")
    with pytest.raises(DatasetError, match="episode_id"):
        EpisodeWriter(tmp_path, "../escape")


def test_killed_write_is_cleaned_up(dataset: tuple[Path, dict[str, list[dict[str, Any]]]]) -> None:
    root, _ = dataset
    before = {p: p.read_bytes() for p in (root / EPISODES_DIR / "ep_roach").iterdir()}
    # a crash between writing the temp folder and the rename leaves exactly this behind
    temp = root / EPISODES_DIR / f"{TEMP_PREFIX}ep_new.1234.abcd"
    temp.mkdir()
    np.save(temp / "image.npy", np.zeros((3, H, W, 3), dtype=np.uint8))
    data_root = DatasetRoot(root, PROVENANCE)
    assert data_root.finished_episode_ids() == ["ep_roach", "ep_rule"]
    assert any(p.kind == "unfinished" for p in verify(root))
    assert data_root.cleanup() == [temp]
    assert not temp.exists()
    assert {p: p.read_bytes() for p in (root / EPISODES_DIR / "ep_roach").iterdir()} == before
    assert verify(root) == []
    write_episode(root, "ep_new", make_frames(6))  # the resumed collection writes it again
    assert "ep_new" in data_root.finished_episode_ids()


def test_crash_during_close_leaves_only_a_temp_dir(
    dataset: tuple[Path, dict[str, list[dict[str, Any]]]], monkeypatch: pytest.MonkeyPatch
) -> None:
    root, _ = dataset
    real_replace = os.replace

    def crash_on_rename(src: Any, dst: Any) -> None:
        if Path(src).is_dir():
            raise KeyboardInterrupt("killed before the rename")
        real_replace(src, dst)

    monkeypatch.setattr("dtcp_bench.data.writer.os.replace", crash_on_rename)
    with pytest.raises(KeyboardInterrupt):
        write_episode(root, "ep_crash", make_frames(6))
    monkeypatch.undo()
    data_root = DatasetRoot(root)
    assert data_root.finished_episode_ids() == ["ep_roach", "ep_rule"]
    (temp,) = data_root.temp_dirs()
    assert temp.name.startswith(f"{TEMP_PREFIX}ep_crash") and (temp / "image.npy").exists()
    data_root.cleanup()
    assert data_root.temp_dirs() == [] and verify(root) == []


def test_verify_finds_a_corrupted_byte(dataset: tuple[Path, dict[str, list[dict[str, Any]]]]) -> None:
    root, _ = dataset
    image = root / EPISODES_DIR / "ep_roach" / "image.npy"
    data = bytearray(image.read_bytes())
    data[-100] ^= 0xFF
    image.write_bytes(bytes(data))
    problems = verify(root)
    assert [(p.path, p.kind) for p in problems] == [(image, "checksum")]
    assert verify(root, checksums=False) == []


def test_verify_finds_truncated_and_missing_files(
    dataset: tuple[Path, dict[str, list[dict[str, Any]]]],
) -> None:
    root, _ = dataset
    latent = root / EPISODES_DIR / "ep_roach" / "latent.npy"
    latent.write_bytes(latent.read_bytes()[:-1000])
    speed = root / EPISODES_DIR / "ep_rule" / "speed.npy"
    speed.unlink()
    kinds = {(p.path, p.kind) for p in verify(root)}
    assert (latent, "truncated") in kinds
    assert (speed, "missing") in kinds
    assert all(p.path in (latent, speed) for p in verify(root))


def test_dataset_items(dataset: tuple[Path, dict[str, list[dict[str, Any]]]]) -> None:
    import torch

    from dtcp_bench.data.dataset import FrameDataset, FrameItem, Normalisation

    root, frames = dataset
    ds = FrameDataset(root)
    assert len(ds) == 0  # 20 frames at 10 Hz: frame 0 + 2 s = frame 20, past the end
    ds = FrameDataset(root, full_future_only=False)
    assert len(ds) == 40
    item = ds[21]  # ep_rule (second in id order), frame 1
    assert isinstance(item, FrameItem)
    assert item.image.shape == (3, H, W) and item.image.dtype == torch.float32
    np.testing.assert_array_equal(Normalisation().invert(item.image), frames["ep_rule"][1]["image"])
    assert item.command.tolist() == [0, 0, 0, 1, 0, 0]  # VOID -> LANEFOLLOW
    assert ds[22].command.tolist() == [0, 0, 0, 0, 1, 0]  # CHANGELANELEFT
    assert item.speed.shape == () and float(item.speed) == 2.0
    assert item.target_point.shape == (2,) and item.action.shape == (3,)
    assert item.future_waypoints.shape == (4, 2) and item.future_action.shape == (4, 3)
    assert item.latent is None and item.alpha is None
    with pytest.raises(MissingFieldError, match=r"ep_rule.*episode\.json.*'alpha'"):
        FrameDataset(root, optional=("alpha", "beta"))
    with pytest.raises(UnknownNameError):
        FrameDataset(root, optional=("alfa",))


def test_dataset_expert_targets_and_batches(tmp_path: Path) -> None:
    import torch

    from dtcp_bench.data.dataset import EXPERT_TARGETS, FrameDataset, collate_frames

    root = tmp_path / "ds"
    DatasetRoot(root, PROVENANCE)
    write_episode(root, "a", make_frames(30, 0))
    write_episode(root, "b", make_frames(25, 1))
    flipped: list[int] = []

    def augment(image: np.ndarray) -> np.ndarray:
        flipped.append(1)
        return image[:, ::-1]

    ds = FrameDataset(root, optional=EXPERT_TARGETS, augment=augment)
    assert len(ds) == 10 + 5  # frames with all 4 future labels inside the episode
    item = ds[3]
    assert item.latent is not None and item.latent.shape == (256,)
    assert item.future_latent is not None and item.future_latent.shape == (4, 256)
    assert item.future_latent[:, 0].tolist() == [8.0, 13.0, 18.0, 23.0]
    assert item.alpha is not None and item.alpha.tolist() == [5.0, 3.0]
    assert item.value is not None and float(item.value) == 3.0
    np.testing.assert_allclose(item.future_waypoints.numpy(), [[1, 0], [2, 0], [3, 0], [4, 0]], atol=1e-5)
    assert flipped
    loader = torch.utils.data.DataLoader(ds, batch_size=4, shuffle=True, collate_fn=collate_frames)
    batch = next(iter(loader))
    assert batch.image.shape == (4, 3, H, W) and batch.command.shape == (4, 6)
    assert batch.future_beta is not None and batch.future_beta.shape == (4, 4, 2)
    with pytest.raises(IndexError):
        ds[len(ds)]


def test_normalisation_batch_is_the_arithmetic_bit_for_bit() -> None:
    """The loader's table lookup gives, for every byte in every channel, exactly ``(v / 255 - mean) / std``
    in float32 (ImageNet statistics: byte 0 of the red channel is -0.485 / 0.229 = -2.1179...)."""
    import torch

    from dtcp_bench.data.dataset import Normalisation

    norm = Normalisation()
    # byte i % 256 in channel i % 3: every (byte, channel) pair occurs, as 3 and 256 are coprime
    images = (np.arange(4 * 16 * 16 * 3) % 256).astype(np.uint8).reshape(4, 16, 16, 3)
    got = norm.batch(images)
    assert got.shape == (4, 3, 16, 16) and got.dtype == torch.float32
    hwc = torch.from_numpy(np.ascontiguousarray(images)).to(torch.float32)
    expected = (hwc / 255.0 - torch.tensor(norm.mean)) / torch.tensor(norm.std)
    assert torch.equal(got, expected.permute(0, 3, 1, 2))
    assert got[0, 0, 0, 0].item() == pytest.approx(-0.485 / 0.229, rel=1e-6)
    assert torch.equal(got[3], norm(images[3]))  # the per-image path
    strided = np.repeat(images, 2, axis=2)[:, :, ::2]  # not C-contiguous
    assert torch.equal(norm.batch(strided), got)
    with pytest.raises(ValueError, match=r"\(B, H, W, 3\) uint8 images, got shape \(2, 8, 8\)"):
        norm.batch(np.zeros((2, 8, 8), np.uint8))


def test_batched_read_equals_stacked_items(tmp_path: Path) -> None:
    """``__getitems__`` (one gather per episode and field) gives exactly the stacked ``__getitem__`` items,
    across episodes, in the asked order, with repeats, and its image is channels-last in memory."""
    import torch

    from dtcp_bench.data.dataset import EXPERT_TARGETS, FrameDataset, collate_frames

    root = tmp_path / "ds"
    DatasetRoot(root, PROVENANCE)
    write_episode(root, "a", make_frames(30, 0))
    write_episode(root, "b", make_frames(25, 1))
    for optional in ((), EXPERT_TARGETS, ("semantic",)):
        ds = FrameDataset(root, optional=optional, full_future_only=False, semantic_size=(4, 2))
        order = [54, 3, 31, 3, 0, 40, 29, -1]
        batched = ds.__getitems__(order)
        stacked = collate_frames([ds[i] for i in order])
        for name in batched._fields:
            a, b = getattr(batched, name), getattr(stacked, name)
            assert (a is None) == (b is None), name
            if a is not None:
                assert a.dtype == b.dtype and torch.equal(a, b), name
        assert batched.image.is_contiguous(memory_format=torch.channels_last)
        if "semantic" in optional:  # the centre pixel of each 8 x 16 cell of the 32 x 32 class map
            stored = ds.episodes[0].array("semantic")[3]
            assert batched.semantic is not None and batched.semantic.shape == (8, 4, 2)
            assert batched.semantic[1].tolist() == stored[4::8, 8::16].tolist()
        assert collate_frames(batched) is batched
        loader = torch.utils.data.DataLoader(ds, batch_size=8, shuffle=False, collate_fn=collate_frames)
        first = next(iter(loader))
        assert torch.equal(first.image, collate_frames([ds[i] for i in range(8)]).image)
    with pytest.raises(IndexError):
        ds.__getitems__([len(ds)])


def _write_in_process(root: str, episode_id: str) -> None:
    data_root = DatasetRoot(root, PROVENANCE)
    write_episode(Path(root), episode_id, make_frames(8, seed=len(episode_id)))
    data_root.update_manifest()


def test_two_processes_merge_into_one_manifest(tmp_path: Path) -> None:
    root = tmp_path / "ds"
    ctx = multiprocessing.get_context("spawn")
    procs = [ctx.Process(target=_write_in_process, args=(str(root), eid)) for eid in ("w0_ep", "w1_episode")]
    for p in procs:
        p.start()
    for p in procs:
        p.join(60)
        assert p.exitcode == 0
    manifest = DatasetRoot(root, PROVENANCE).update_manifest()
    assert set(manifest["episodes"]) == {"w0_ep", "w1_episode"}
    assert manifest["num_frames"] == 16 and manifest["num_episodes"] == 2
    assert manifest["provenance"] == PROVENANCE
    assert manifest["total_bytes"] == sum(p.stat().st_size for p in (root / EPISODES_DIR).rglob("*.npy"))
    assert verify(root) == []


def test_sequential_writers_and_provenance_guard(tmp_path: Path) -> None:
    root = tmp_path / "ds"
    first = DatasetRoot(root, PROVENANCE)
    write_episode(root, "one", make_frames(5))
    first.update_manifest()
    second = DatasetRoot(root, PROVENANCE)  # a resumed collection
    assert second.finished_episode_ids() == ["one"]
    write_episode(root, "two", make_frames(5))
    assert set(second.update_manifest()["episodes"]) == {"one", "two"}
    with pytest.raises(DatasetError, match="provenance"):
        DatasetRoot(root, {**PROVENANCE, "expert_sha256": "other"})
    assert DatasetRoot(root).provenance == PROVENANCE  # a reader need not restate it


def test_resume_after_a_new_commit_keeps_episodes_and_records_the_sha(tmp_path: Path) -> None:
    root = tmp_path / "ds"
    DatasetRoot(root, PROVENANCE)
    write_episode(root, "one", make_frames(5))
    resumed = DatasetRoot(root, {**PROVENANCE, "git_sha": "4567"})  # only the code moved on
    assert resumed.finished_episode_ids() == ["one"]
    manifest = resumed.update_manifest()
    assert manifest["provenance"] == PROVENANCE  # what the first episodes were made with
    assert manifest["resumed_with"] == [{"git_sha": "4567"}]
    assert DatasetRoot(root).resumed_with == [{"git_sha": "4567"}]


def test_perturber_offsets_steer_for_a_while_and_is_seeded() -> None:
    from dtcp_bench.data.collect import PerturbConfig, Perturber

    config = PerturbConfig(rate=2.0, min_duration=0.3, max_duration=0.3, min_steer=0.2, max_steer=0.2)
    runs = []
    for _ in range(2):
        perturber = Perturber(config, seed=5, dt=0.1)
        runs.append([perturber(np.array([0.3, 0.0, 0.9]), speed=5.0) for _ in range(200)])
    assert [on for _, on in runs[0]] == [on for _, on in runs[1]]  # same seed, same offsets
    flags = np.array([on for _, on in runs[0]])
    steers = np.array([a[2] for a, _ in runs[0]])
    assert flags.any() and not flags.all()
    assert set(np.round(steers[flags], 6)) <= {0.7, 1.0}  # 0.9 ± 0.2, clipped to 1
    assert np.all(steers[~flags] == 0.9)
    starts = np.flatnonzero(flags & ~np.r_[False, flags[:-1]])
    ends = np.flatnonzero(flags & ~np.r_[flags[1:], False])
    assert np.all((ends - starts + 1) % 3 == 0)  # 0.3 s at 10 Hz = 3 steps (back-to-back ones merge)
    slow = Perturber(config, seed=5, dt=0.1)
    assert not any(slow(np.zeros(3), speed=1.0)[1] for _ in range(200))  # never below min_speed


def test_recovery_frames_whose_future_runs_through_an_offset_are_dropped(tmp_path: Path) -> None:
    from dtcp_bench.data.dataset import FrameDataset, clean_label_frames

    root = tmp_path / "ds"
    DatasetRoot(root, PROVENANCE)
    frames = make_frames(60, 0)
    for i, frame in enumerate(frames):
        frame["perturbed"] = np.uint8(30 <= i < 33)
    write_episode(root, "p", frames)
    episode = load_episode(root / EPISODES_DIR / "p")
    clean = clean_label_frames(episode)
    # the 2 s of future labels at 10 Hz reach 20 frames ahead: frames 10..32 see the offset
    assert np.flatnonzero(~clean).tolist() == list(range(10, 33))
    ds = FrameDataset(root)
    kept = [int(f) for _, f in ds.frame_index]
    assert kept == list(range(0, 10)) + list(range(33, 40))  # and future_valid ends at frame 39


def test_intervener_hands_over_after_patience_for_the_takeover_and_back() -> None:
    from dtcp_bench.data.collect import Intervener, InterventionConfig

    config = InterventionConfig(driver="unused.toml", patience=0.3, takeover=0.5)  # 3 and 5 ticks at 10 Hz
    gate = Intervener(config, dt=0.1)
    expert = np.array([0.5, 0.0, 0.0])
    agree, veer = np.array([0.4, 0.0, 0.15]), np.array([0.4, 0.0, 0.3])  # |Δsteer| 0.15 / 0.3, gap 0.2
    students = [agree, agree, veer, veer, veer, veer, veer, veer, veer, veer, agree, veer]
    driven = [gate(expert, s, speed=5.0) for s in students]
    # ticks 0-3 the student drives (the 3rd disagreement, tick 4, hands over); 4-8 the expert; 9 the
    # student again (its disagreements count afresh), 10 agrees, 11 disagrees once
    assert [on for _, on in driven] == [True] * 4 + [False] * 5 + [True] * 3
    assert all(a is expert for a, on in driven if not on) and driven[0][0] is agree
    assert (gate.takeovers, gate.student_ticks) == (1, 7)

    still = Intervener(config, dt=0.1)  # steer does not count at a standstill; braking does
    assert all(still(expert, veer, speed=0.5)[1] for _ in range(10))
    braking = np.array([0.0, 1.0, 0.0])
    assert [still(braking, agree, speed=0.5)[1] for _ in range(3)] == [True, True, False]
    with pytest.raises(ConfigError, match="takeover"):
        InterventionConfig(driver="x.toml", takeover=0.0)


def test_merge_links_every_episode_keeps_each_provenance_and_resumes(tmp_path: Path) -> None:
    from dtcp_bench.data.dataset import FrameDataset
    from dtcp_bench.data.merge import merge_datasets

    expert, dagger = tmp_path / "expert", tmp_path / "dagger"
    DatasetRoot(expert, PROVENANCE)
    DatasetRoot(dagger, {**PROVENANCE, "intervene": {"driver": "s.toml"}})
    write_episode(expert, "a", make_frames(40, 0))
    write_episode(expert, "b", make_frames(30, 1))
    flagged = make_frames(50, 2)
    for i, frame in enumerate(flagged):
        frame["perturbed"] = np.uint8(i >= 25)  # the student drove from frame 25 on
    write_episode(dagger, "c", flagged)
    out = tmp_path / "merged"
    summary = merge_datasets([expert, dagger], out)
    assert (summary["linked"], summary["skipped"], summary["episodes"]) == (3, 0, 3)
    assert summary["frames"] == 120
    source = expert / EPISODES_DIR / "a" / "image.npy"
    assert os.stat(out / EPISODES_DIR / "a" / "image.npy").st_ino == os.stat(source).st_ino  # a hard link
    manifest = json.loads((out / "manifest.json").read_text())
    assert [s["provenance"] for s in manifest["provenance"]["sources"]] == [
        PROVENANCE,
        {**PROVENANCE, "intervene": {"driver": "s.toml"}},
    ]
    assert verify(out) == []
    # the merged root trains on the clean frames of both: 40 + 30 with full futures, and c's frames 0..4
    # (frame 5's 2 s of future reach frame 25, the student's first)
    counts = {"a": 20, "b": 10, "c": 5}  # future_valid: the last 20 frames of each lack a full future
    ds = FrameDataset(out)
    assert len(ds) == sum(counts.values())
    assert merge_datasets([expert, dagger], out)["skipped"] == 3  # a re-run links nothing new
    with pytest.raises(DatasetError, match="also in"):
        merge_datasets([expert, out], tmp_path / "twice")
    with pytest.raises(DatasetError, match="must not be one of its sources"):
        merge_datasets([expert, out], out)
    bad = tmp_path / "bad"
    DatasetRoot(bad, PROVENANCE)
    write_episode(bad, "d", make_frames(10, 3))
    manifest_path = bad / "manifest.json"
    stored = json.loads(manifest_path.read_text())
    manifest_path.write_text(json.dumps({**stored, "provenance": ["not", "a", "table"]}))
    with pytest.raises(DatasetError, match=r"bad/manifest.json.*'provenance'.*a table"):
        merge_datasets([expert, bad], tmp_path / "refused")
