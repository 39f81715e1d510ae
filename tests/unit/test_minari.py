"""Minari export / import: every field of every episode round-trips bit-exactly; absent fields stay absent."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("minari")
pytest.importorskip("h5py")

from dtcp_bench.data import DatasetRoot, EpisodeMetadata
from dtcp_bench.data.minari_io import export_minari, import_minari
from dtcp_bench.data.schema import DatasetError
from dtcp_bench.data.writer import finished_episodes
from dtcp_bench.types import RoadOption

H, W = 40, 48  # >= 32: Minari would treat it as an image space (JPEG) were encoding on
PROVENANCE = {"expert_sha256": "abc", "suite_sha256": "def", "seeds": [0, 1], "git_sha": "0123"}


def frames(n: int, seed: int, expert: bool) -> list[dict[str, Any]]:
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        frame: dict[str, Any] = {
            "image": rng.integers(0, 256, (H, W, 3), dtype=np.uint8),
            "speed": np.float32(rng.normal()),
            "command": [int(RoadOption.LANEFOLLOW), int(RoadOption.VOID), int(RoadOption.LEFT)][i % 3],
            "target_point": rng.normal(size=2).astype(np.float32),
            "ego_pose": np.array([0.3 * i, 0.01 * i, 0.02 * i], np.float32) + rng.normal(size=3) * 1e-3,
            "action": rng.random(3).astype(np.float32),
        }
        if expert:
            frame["alpha"] = rng.random(2).astype(np.float32) + 1
            frame["beta"] = rng.random(2).astype(np.float32) + 1
            frame["value"] = np.float32(rng.normal())
            frame["latent"] = rng.normal(size=256).astype(np.float32)
            frame["semantic"] = rng.integers(0, 14, (H, W), dtype=np.uint8)
        out.append(frame)
    return out


def write_source(root: Path) -> DatasetRoot:
    dataset = DatasetRoot(root, provenance=PROVENANCE)
    for episode_id, n, expert, outcome in (
        ("ep-roach", 23, True, "completed"),
        ("ep-rule", 9, False, "timeout"),
    ):
        writer = dataset.writer(episode_id)
        for frame in frames(n, seed=n, expert=expert):
            writer.add(frame)
        writer.close(
            EpisodeMetadata(
                route_id=f"r{n}",
                town="tiny_town",
                weather="ClearNoon",
                seeds={"env": n, "agent": 0},
                outcome=outcome,
                driving_score=50.0 if expert else None,
                agent="roach" if expert else "rule_based",
                extra={"note": episode_id},
            )
        )
    dataset.update_manifest()
    return dataset


def test_round_trip_is_bit_exact(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    minari_home = tmp_path / "minari"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(minari_home))
    write_source(tmp_path / "src")

    out = export_minari(tmp_path / "src", "dtcp/test-v0", minari_home)
    assert out == minari_home / "dtcp/test-v0"

    import minari

    loaded = minari.load_dataset("dtcp/test-v0")
    assert loaded.total_episodes == 2 and loaded.total_steps == 23 + 9
    meta = json.loads((out / "data" / "metadata.json").read_text())
    assert meta["jpeg_encoding"] is False
    assert meta["dtcp_bench"]["provenance"] == json.loads(json.dumps(PROVENANCE))
    first = next(loaded.iterate_episodes([0]))
    assert first.observations["image"].shape == (24, H, W, 3) and first.actions.shape == (23, 3)

    with pytest.raises(DatasetError, match="already exists"):
        export_minari(tmp_path / "src", "dtcp/test-v0", minari_home)

    for source in ("dtcp/test-v0", out):  # by id (MINARI_DATASETS_PATH) and by folder
        dest = tmp_path / f"back-{len(str(source))}"
        import_minari(source, dest)
        back = {ep.episode_id: ep for ep in finished_episodes(dest)}
        orig = {ep.episode_id: ep for ep in finished_episodes(tmp_path / "src")}
        assert set(back) == set(orig) == {"ep-roach", "ep-rule"}
        for episode_id, ep in orig.items():
            got = back[episode_id]
            assert got.fields == ep.fields
            assert got.record["metadata"] == ep.record["metadata"]
            for name in ep.fields:  # images, logged and derived fields: same dtype, shape and bytes
                a, b = ep.array(name), got.array(name)
                assert a.dtype == b.dtype and a.shape == b.shape, name
                assert a.tobytes() == b.tobytes(), name
                assert got.record["fields"][name]["sha256"] == ep.record["fields"][name]["sha256"], name
        assert "value" not in back["ep-rule"].fields and "latent" not in back["ep-rule"].fields
        assert "semantic" not in back["ep-rule"].fields and "semantic" in back["ep-roach"].fields
        assert DatasetRoot(dest).provenance == json.loads(json.dumps(PROVENANCE))

        from dtcp_bench.data.verify import verify

        assert verify(dest) == []


def test_import_rejects_foreign_dataset(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match="not a Minari dataset"):
        import_minari(tmp_path / "nothing", tmp_path / "out")


def test_cli_data_commands(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from dtcp_bench.cli import app

    write_source(tmp_path / "src")
    runner = CliRunner()
    args = ["data", "export-minari", "--root", str(tmp_path / "src"), "--dataset-id", "dtcp/cli-v0"]
    result = runner.invoke(app, [*args, "--out", str(tmp_path / "m")])
    assert result.exit_code == 0, result.output
    result = runner.invoke(app, [*args, "--out", str(tmp_path / "m")])
    assert result.exit_code == 2 and "already exists" in result.output
    back = tmp_path / "back"
    result = runner.invoke(
        app, ["data", "import-minari", "--source", str(tmp_path / "m" / "dtcp/cli-v0"), "--out", str(back)]
    )
    assert result.exit_code == 0, result.output
    result = runner.invoke(app, ["data", "verify", "--root", str(back)])
    assert result.exit_code == 0 and "ok" in result.output
    (back / "manifest.json").unlink()
    result = runner.invoke(app, ["data", "verify", "--root", str(back)])
    assert result.exit_code == 1 and "missing" in result.output
