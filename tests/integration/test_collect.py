"""`dtcp-bench collect`: record episodes, read them back, resume without rewriting, recover from a crash."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from dtcp_bench.cli import app
from dtcp_bench.data import collect as collect_module
from dtcp_bench.data import verify
from dtcp_bench.data.collect import PerturbConfig, collect, collect_episode_seed, episode_id
from dtcp_bench.data.dataset import EXPERT_TARGETS, FrameDataset
from dtcp_bench.data.schema import TEMP_PREFIX
from dtcp_bench.data.writer import DatasetRoot, finished_episodes
from dtcp_bench.errors import ConfigError

REPO = Path(__file__).resolve().parents[2]
SMOKE = REPO / "routes" / "smoke.toml"
RULE_BASED = REPO / "agents" / "rule_based.toml"
SCRIPTED = REPO / "agents" / "scripted.py"

EXPOSING_AGENT = f"""
import importlib.util
import numpy as np
_spec = importlib.util.spec_from_file_location("scripted_for_collect", {str(SCRIPTED)!r})
_mod = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_mod)


class Outputs:
    def __init__(self, speed):
        self.alpha = np.array([1.0 + speed, 2.0])
        self.beta = np.array([3.0, 4.0])
        self.value = 0.5 * speed
        self.feature = np.full(256, speed)


class Exposing(_mod.RouteFollower):
    def reset(self, seed=None):
        self.last_outputs = None

    def act(self, obs):
        self.last_outputs = Outputs(float(obs["speed"][0]))
        return super().act(obs)
"""


@pytest.fixture(autouse=True)
def fixed_git_sha(monkeypatch: pytest.MonkeyPatch) -> None:
    """A commit landing between two runs of one test must not change the provenance."""
    monkeypatch.setattr(collect_module, "git_sha", lambda: "test-sha")


def _mtimes(root: Path) -> dict[str, float]:
    return {
        str(p.relative_to(root)): p.stat().st_mtime for p in (root / "episodes").rglob("*") if p.is_file()
    }


def test_collect_read_back_resume_and_crash_recovery(tmp_path: Path) -> None:
    out = tmp_path / "data"
    summary = collect(RULE_BASED, SMOKE, 2, 3, out, progress=False)
    assert summary["written"] == 2 and summary["skipped"] == 0
    ids = [row["episode_id"] for row in summary["episodes"]]
    assert ids == [
        episode_id("smoke_town01_right", collect_episode_seed(3, 0)),
        episode_id("smoke_town02_right", collect_episode_seed(3, 1)),
    ]
    assert verify(out) == []

    manifest = json.loads((out / "manifest.json").read_text())
    prov = manifest["provenance"]
    assert prov["agent"]["name"] == "rule_based" and len(prov["agent"]["spec_hash"]) == 64
    assert len(prov["suite"]["hash"]) == 64 and prov["seed"] == 3 and prov["git_sha"] == "test-sha"
    assert "numpy" in prov["versions"] and manifest["num_episodes"] == 2

    episodes = finished_episodes(out)
    for episode in episodes:
        meta = episode.metadata
        assert meta.agent == "rule_based" and meta.town.startswith("town0") and meta.weather
        assert meta.seeds["env"] == meta.seeds["agent"] and meta.seeds["collect"] == 3
        assert meta.outcome and meta.driving_score is not None
        # the rule-based expert exposes no distillation targets: the fields are absent, not zeros
        assert not episode.fields & {"alpha", "beta", "value", "latent", "future_latent", "semantic"}
        pose = np.asarray(episode.array("ego_pose"))
        assert np.linalg.norm(pose[-1, :2] - pose[0, :2]) > 50.0  # it drove the route
    dataset = FrameDataset(out)
    assert len(dataset) == sum(int(e.array("future_valid").sum()) for e in episodes) > 100
    item = dataset[0]
    assert item.image.shape == (3, 128, 128) and item.action.shape == (3,) and item.alpha is None

    # the same command again writes nothing
    before = _mtimes(out)
    again = collect(RULE_BASED, SMOKE, 2, 3, out, progress=False)
    assert again["written"] == 0 and again["skipped"] == 2
    assert _mtimes(out) == before
    assert [r["driving_score"] for r in again["episodes"]] == [
        r["driving_score"] for r in summary["episodes"]
    ]

    # a kill -9 during the second episode's write: its half-written temp folder stays, the episode is missing
    second = out / "episodes" / ids[1]
    partial = out / "episodes" / f"{TEMP_PREFIX}{ids[1]}.999.deadbeef"
    second.rename(partial)
    (partial / "image.npy").write_bytes(b"truncated")
    (partial / "episode.json").unlink()
    resumed = collect(RULE_BASED, SMOKE, 2, 3, out, progress=False)
    assert resumed["removed_partial"] == 1 and resumed["written"] == 1 and resumed["skipped"] == 1
    assert DatasetRoot(out).temp_dirs() == []
    assert sorted(DatasetRoot(out).finished_episode_ids()) == sorted(ids)
    assert verify(out) == []
    # the re-recorded episode is the same episode (same seeds, same expert)
    assert resumed["episodes"][1]["num_frames"] == summary["episodes"][1]["num_frames"]


def test_collect_records_exposed_expert_outputs_and_semantic(tmp_path: Path) -> None:
    (tmp_path / "exposing.py").write_text(EXPOSING_AGENT)
    spec = tmp_path / "exposing.toml"
    spec.write_text('name = "exposing"\nentry_point = "exposing.py:Exposing"\nprivileged = true\n')
    out = tmp_path / "data"
    summary = collect(spec, SMOKE, 1, 0, out, semantic="instance", progress=False)
    assert summary["written"] == 1
    (episode,) = finished_episodes(out)
    assert {"alpha", "beta", "value", "latent", "future_alpha", "semantic", "instance"} <= episode.fields
    classes_only = collect(spec, SMOKE, 1, 0, tmp_path / "classes", semantic=True, progress=False)
    (plain,) = finished_episodes(classes_only["root"])
    assert "semantic" in plain.fields and "instance" not in plain.fields  # 4 bytes a pixel spared
    speed = np.asarray(episode.array("speed"))
    np.testing.assert_allclose(np.asarray(episode.array("value")), 0.5 * speed, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(episode.array("latent"))[:, 0], speed, rtol=1e-6)
    assert episode.array("semantic").shape == (episode.num_frames, 128, 128)
    item = FrameDataset(out, optional=EXPERT_TARGETS)[0]
    assert item.latent is not None and item.latent.shape == (256,)
    assert item.future_alpha is not None and item.future_alpha.shape == (4, 2)
    assert verify(out) == []


def test_cli_collect_help_run_and_errors(tmp_path: Path) -> None:
    runner = CliRunner()
    result = runner.invoke(app, ["collect", "--help"])
    assert result.exit_code == 0
    for option in (
        "--agent",
        "--suite",
        "--episodes",
        "--seed",
        "--out",
        "--workers",
        "--semantic",
        "--instance",
    ):
        assert option in result.output

    spec = tmp_path / "follower.toml"
    spec.write_text(f'name = "follower"\nentry_point = "{SCRIPTED}:RouteFollower"\nprivileged = true\n')
    out = tmp_path / "data"
    args = ["collect", "--agent", str(spec), "--suite", str(SMOKE), "--episodes", "1", "--out", str(out)]
    result = runner.invoke(app, [*args, "--no-progress"])
    assert result.exit_code == 0, result.output
    assert "1 episodes written" in result.output
    assert len(finished_episodes(out)) == 1

    result = runner.invoke(app, [*args, "--no-progress", "--seed", "1"])  # another seed, same root
    assert result.exit_code == 2 and "provenance" in result.output
    missing = ["collect", "--agent", str(tmp_path / "nope.toml"), "--suite", str(SMOKE), "--episodes", "1"]
    result = runner.invoke(app, [*missing, "--out", str(tmp_path / "other")])
    assert result.exit_code == 2 and "error:" in result.output and "Traceback" not in result.output
    result = runner.invoke(app, [*args[:-1], str(tmp_path / "zero"), "--episodes", "0"])
    assert result.exit_code == 2 and "episodes" in result.output


def test_collect_two_workers_merge_into_one_manifest(tmp_path: Path) -> None:
    out = tmp_path / "data"
    summary = collect(RULE_BASED, SMOKE, 4, 0, out, workers=2, progress=False)
    assert summary["written"] == 4
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["num_episodes"] == 4 and sorted(manifest["episodes"]) == sorted(
        r["episode_id"] for r in summary["episodes"]
    )
    assert verify(out) == []
    single = collect(RULE_BASED, SMOKE, 4, 0, tmp_path / "single", progress=False)
    for a, b in zip(summary["episodes"], single["episodes"], strict=True):
        assert (a["episode_id"], a["num_frames"], a["driving_score"]) == (
            b["episode_id"],
            b["num_frames"],
            b["driving_score"],
        )


def test_recovery_data_records_the_clean_expert_action_and_flags_the_offsets(tmp_path: Path) -> None:
    from dtcp_bench.data.collect import PerturbConfig
    from dtcp_bench.data.schema import EXPERT_REASONS

    out = tmp_path / "dart"
    perturb = PerturbConfig(rate=0.5, min_duration=0.5, max_duration=0.5, min_steer=0.3, max_steer=0.3)
    summary = collect(RULE_BASED, SMOKE, 1, seed=0, out=out, workers=1, progress=False, perturb=perturb)
    episode = finished_episodes(out)[0]
    flags = np.asarray(episode.array("perturbed"))
    assert 0 < flags.sum() < len(flags)
    # the stored action is the expert's own: its steer never carries the 0.3 offset beyond full lock
    steer = np.asarray(episode.array("action"))[:, 2]
    assert np.all(np.abs(steer) <= 1.0)
    poses = np.asarray(episode.array("ego_pose"))
    assert poses.shape[0] == len(flags) == summary["frames"]
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["provenance"]["perturb"]["rate"] == 0.5
    reasons = np.asarray(episode.array("expert_reason"))
    assert set(reasons.tolist()) <= set(range(len(EXPERT_REASONS)))
    # frames under an offset, and frames whose 2 s of future run through one, are not trained on
    dataset = FrameDataset(out)
    kept = {int(f) for _, f in dataset.frame_index}
    assert not kept & set(np.flatnonzero(flags).tolist())


def test_a_driver_collects_the_experts_takeovers_from_its_own_states(tmp_path: Path) -> None:
    """DAgger-style recovery data: the blind route follower drives, the rule-based expert takes over where
    it would not (lights, walkers, the obstacle), and only the takeovers' clean frames are trained on."""
    from dtcp_bench.data.collect import InterventionConfig

    driver = tmp_path / "follower.toml"
    driver.write_text(f'name = "follower"\nentry_point = "{SCRIPTED}:RouteFollower"\nprivileged = true\n')
    out = tmp_path / "dagger"
    gate = InterventionConfig(driver=str(driver), patience=0.3, takeover=3.0)
    summary = collect(RULE_BASED, SMOKE, 1, seed=1, out=out, progress=False, intervene=gate)
    (episode,) = finished_episodes(out)
    flags = np.asarray(episode.array("perturbed")).astype(bool)
    record = episode.record["metadata"]["extra"]["intervention"]
    assert record["driver_ticks"] == int(flags.sum()) and record["takeovers"] >= 1
    assert 0 < flags.sum() < len(flags) == summary["frames"]
    # every takeover is 3 s = 30 ticks (the last may be cut by the episode's end), the student drove
    # at least 2 ticks before each (the third tick of a disagreement is the expert's)
    edges = np.flatnonzero(np.diff(np.r_[1, flags.astype(int), 1]))
    expert_runs = [int(b - a) for a, b in zip(edges[::2], edges[1::2], strict=True)]
    assert len(expert_runs) == record["takeovers"]
    assert all(n == 30 for n in expert_runs[:-1]) and 0 < expert_runs[-1] <= 30
    manifest = json.loads((out / "manifest.json").read_text())
    provenance = manifest["provenance"]["intervene"]
    assert provenance["takeover"] == 3.0 and provenance["driver_agent"]["name"] == "follower"
    assert len(provenance["driver_agent"]["spec_hash"]) == 64
    kept = {int(f) for _, f in FrameDataset(out).frame_index}
    assert kept and not kept & set(np.flatnonzero(flags).tolist())  # the expert's driving only
    with pytest.raises(ConfigError, match="one kind of recovery data"):
        collect(
            RULE_BASED, SMOKE, 1, 1, tmp_path / "b", progress=False, intervene=gate, perturb=PerturbConfig()
        )


def test_cli_driver_options_and_data_merge(tmp_path: Path) -> None:
    runner = CliRunner()
    help_text = runner.invoke(app, ["collect", "--help"]).output
    assert "--driver" in help_text and "--intervene" in help_text
    base = ["collect", "--agent", str(RULE_BASED), "--suite", str(SMOKE), "--episodes", "1", "--no-progress"]
    result = runner.invoke(app, [*base, "--out", str(tmp_path / "x"), "--intervene", '{"takeover": 2}'])
    assert result.exit_code == 2 and "--driver" in result.output  # gate settings without a student
    missing = ["--driver", str(tmp_path / "nope.toml"), "--out", str(tmp_path / "y")]
    result = runner.invoke(app, [*base, *missing])
    assert result.exit_code == 2 and "nope.toml" in result.output and "Traceback" not in result.output
    driver = tmp_path / "follower.toml"
    driver.write_text(f'name = "follower"\nentry_point = "{SCRIPTED}:RouteFollower"\nprivileged = true\n')
    bad = ["--driver", str(driver), "--intervene", '{"patience": -1}', "--out", str(tmp_path / "z")]
    result = runner.invoke(app, [*base, *bad])
    assert result.exit_code == 2 and "patience" in result.output

    clean, dagger = tmp_path / "clean", tmp_path / "dagger"
    assert runner.invoke(app, [*base, "--out", str(clean)]).exit_code == 0
    result = runner.invoke(app, [*base, "--seed", "1", "--driver", str(driver), "--out", str(dagger)])
    assert result.exit_code == 0, result.output
    merged = tmp_path / "merged"
    result = runner.invoke(app, ["data", "merge", str(clean), str(dagger), "--out", str(merged)])
    assert result.exit_code == 0, result.output
    assert "2 episodes linked" in result.output and len(finished_episodes(merged)) == 2
    assert verify(merged) == []
    result = runner.invoke(app, ["data", "merge", str(clean), str(clean), "--out", str(tmp_path / "w")])
    assert result.exit_code == 2 and "also in" in result.output
