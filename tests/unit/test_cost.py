"""The study cost model (`study --dry-run`): work counts, the wall-time arithmetic, and calibration that
inverts the estimate exactly."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import pytest
from typer.testing import CliRunner

from dtcp_bench import cost
from dtcp_bench.cli import app
from dtcp_bench.errors import ConfigError
from dtcp_bench.study import get_profile
from dtcp_bench.world.suite import load_suite


def test_wall_time_of_jobs_over_cores() -> None:
    # 3 equal jobs of 100/3 core-s on 2 cores: two rounds; on 3 or more cores one round
    assert cost._wall(100.0, 3, 2) == pytest.approx(200.0 / 3)
    assert cost._wall(100.0, 3, 3) == pytest.approx(100.0 / 3) == cost._wall(100.0, 3, 32)
    assert cost._wall(100.0, 1, 2) == 100.0 and cost._wall(0.0, 5, 2) == 0.0


def test_work_counts_follow_the_profile_and_the_suites() -> None:
    smoke = get_profile("smoke")  # 2 methods x 2 seeds, 2 epochs, top-2, 1 select route, blind seed 0
    lengths = load_suite("smoke").lengths  # 2 routes; evaluation drives both
    first = lengths[load_suite("smoke").ids[0]] / 1000.0
    both = sum(lengths.values()) / 1000.0
    got = {w.step: w for w in cost.work(smoke, frames=1000.0)}
    assert got["qualify"].units == pytest.approx(first) and got["qualify"].jobs == 1
    # collection goes round the suite's 2 routes: 2 episodes = each once
    assert got["collect"].units == pytest.approx(both)
    # samples: the smoke recipe sets no samples_per_epoch, so 2 epochs x frames x 0.9 (val) / stride 1
    assert got["train"].units == pytest.approx(4 * 2 * 1000.0 * 0.9) and got["train"].jobs == 4
    assert got["select"].units == pytest.approx(4 * 2 * first) and got["select"].local_jobs == 8
    # 4 students + 2 blind (seed 0 of each method), both routes, one seed
    assert got["evaluate"].units == pytest.approx(6 * both) and got["evaluate"].jobs == 6  # 1 chunk each
    assert got["evaluate"].local_jobs == 6 and got["evaluate experts"].units == pytest.approx(both)
    assert got["curve"].units == pytest.approx(2 * both)  # a point every epoch of 2
    periodic = replace(smoke, epochs=20, select_every_epochs=10)
    assert {w.step: w for w in cost.work(periodic, frames=1000.0)}["select"].local_jobs == 4 * (2 + 2)


@pytest.mark.parametrize("workers", [2, 4])
def test_calibration_inverts_the_estimate(tmp_path: Path, workers: int) -> None:
    profile = replace(get_profile("quick"), workers=workers)
    truth = cost.UnitCosts(9.0, 11.0, 40.0, 0.005, 1500.0, "made up")
    rows = {r.step: r for r in cost.estimate(profile, truth)}
    collect_km = {w.step: w for w in cost.work(profile, costs=truth)}["collect"].units
    frames = collect_km * truth.frames_per_km
    steps = {
        name: {"status": "done", "wall_s": rows[name].here_s, "outputs": {}}
        for name in ("qualify", "collect", "train", "select", "curve")
    }
    # the evaluate step's wall time holds its students and its expert rows, run at once on the pool
    steps["evaluate"] = {
        "status": "done",
        "wall_s": rows["evaluate"].here_s + rows["evaluate experts"].here_s,
        "outputs": {},
    }
    steps["collect"]["outputs"] = {"frames": frames}
    steps["qualify"]["outputs"] = {"reused": False}
    ledger = {"profile": profile.to_dict(), "steps": steps}
    (tmp_path / "study.json").write_text(json.dumps(ledger))
    got = cost.calibrate(tmp_path)
    assert got.expert_s_per_km == pytest.approx(9.0)
    assert got.collect_s_per_km == pytest.approx(11.0)
    assert got.train_s_per_sample == pytest.approx(0.005)
    assert got.frames_per_km == pytest.approx(1500.0)
    # pooled over select, evaluate (less its expert row, priced at the expert rate) and the curve
    assert got.student_s_per_km == pytest.approx(40.0)
    # a curve point that reused evaluate's drive cost nothing; the one that drove was alone, so its four
    # route runs were split over the workers (at most four)
    km = {w.step: w for w in cost.work(profile, costs=truth)}["curve"].units / 2  # one point's km
    steps["curve"]["wall_s"] = km * 40.0 / min(4, workers)
    steps["curve"]["outputs"] = {"points": {"epoch_002": {}, "epoch_004": {"reused": True}}}
    (tmp_path / "study.json").write_text(json.dumps(ledger))
    assert cost.calibrate(tmp_path).student_s_per_km == pytest.approx(40.0)


def test_calibration_refuses_an_unfinished_or_reused_study(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"study\.json"):
        cost.calibrate(tmp_path)
    profile = get_profile("smoke")
    steps = {s: {"status": "done", "wall_s": 1.0, "outputs": {}} for s in ("qualify", "collect", "train")}
    (tmp_path / "study.json").write_text(json.dumps({"profile": profile.to_dict(), "steps": steps}))
    with pytest.raises(ConfigError, match="select"):
        cost.calibrate(tmp_path)
    steps["select"] = {"status": "done", "wall_s": 1.0, "outputs": {}}
    steps["qualify"]["outputs"] = {"reused": True}
    (tmp_path / "study.json").write_text(json.dumps({"profile": profile.to_dict(), "steps": steps}))
    with pytest.raises(ConfigError, match="reused"):
        cost.calibrate(tmp_path)


def test_dry_run_prints_the_cost_table_and_runs_nothing() -> None:
    folder = Path("runs/study/paper")
    existed = folder.exists()
    result = CliRunner().invoke(app, ["study", "--profile", "paper", "--dry-run", "--ray-workers", "8"])
    assert result.exit_code == 0, result.output
    for needle in ("| train |", "8 workers", "one GPU", "dominates", "not a measurement", "**total**"):
        assert needle in result.output, needle
    assert folder.exists() == existed
    bad = CliRunner().invoke(app, ["study", "--profile", "paper", "--dry-run", "--ray-workers", "0"])
    assert bad.exit_code == 2 and "ray_workers" in bad.output and "Traceback" not in bad.output
