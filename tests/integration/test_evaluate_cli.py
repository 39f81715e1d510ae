"""`dtcp-bench evaluate`: help, a real small run, resume, and bad input as exit code 2 without a traceback."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from dtcp_bench.cli import app

REPO = Path(__file__).resolve().parents[2]
SCRIPTED = REPO / "agents" / "scripted.py"

SUITE = """
name = "cli_tiny"
[defaults]
vehicles = 0
cyclists = 0
pedestrians = 0
[[routes]]
id = "straight"
town = "town01_grid"
start = ["A1.W.out", "T_W.E.in"]
weather = "ClearNoon"
[[routes]]
id = "junction"
town = "town01_grid"
start = ["A2.W.out", "A1.E.in"]
turns = ["straight"]
weather = "CloudySunset"
"""


@pytest.fixture
def files(tmp_path: Path) -> tuple[Path, Path]:
    suite = tmp_path / "cli_tiny.toml"
    suite.write_text(SUITE)
    agent = tmp_path / "follower.toml"
    agent.write_text(f'name = "follower"\nentry_point = "{SCRIPTED}:RouteFollower"\nprivileged = true\n')
    return agent, suite


def run(*args: str | Path):
    return CliRunner().invoke(app, ["evaluate", *[str(a) for a in args]])


def test_help_lists_the_options():
    result = run("--help")
    assert result.exit_code == 0
    for option in ("--agent", "--suite", "--seeds", "--out", "--workers", "--resume", "--overwrite"):
        assert option in result.output
    assert "--record-worst" in result.output and "--max-routes" in result.output


def test_a_small_run_prints_tables_and_writes_the_summary_then_resumes(tmp_path, files):
    agent, suite = files
    out = tmp_path / "run"
    result = run("--agent", agent, "--suite", suite, "--seeds", "0,3", "--out", out, "--no-progress")
    assert result.exit_code == 0, result.output
    assert "Infractions per km" in result.output and "all records" in result.output
    summary = json.loads((out / "summary.json").read_text())
    assert summary["_checkpoint"]["progress"] == [4, 4]
    assert {r["seed"] for r in summary["_checkpoint"]["records"]} == {0, 3}
    assert (out / "manifest.json").exists() and (out / "tables.txt").exists()

    n_lines = len((out / "records.jsonl").read_text().splitlines())
    again = run(
        "--agent", agent, "--suite", suite, "--seeds", "0-3", "--out", out, "--resume", "--no-progress"
    )
    assert again.exit_code == 0, again.output
    assert len((out / "records.jsonl").read_text().splitlines()) == n_lines + 2 * 2 * 2  # seeds 1 and 2 only

    occupied = run("--agent", agent, "--suite", suite, "--seeds", "0", "--out", out)
    assert occupied.exit_code == 2 and "--resume" in occupied.output and "Traceback" not in occupied.output


def test_max_routes_limits_the_grid(tmp_path, files):
    agent, suite = files
    out = tmp_path / "one"
    result = run("--agent", agent, "--suite", suite, "--seeds", "0", "--out", out, "--max-routes", "1")
    assert result.exit_code == 0, result.output
    summary = json.loads((out / "summary.json").read_text())
    assert [r["route_id"] for r in summary["_checkpoint"]["records"]] == ["straight"]


@pytest.mark.parametrize(
    ("change", "needle"),
    [
        ({"--seeds": "4-1"}, "--seeds"),
        ({"--seeds": "x"}, "--seeds"),
        ({"--agent": "missing.toml"}, "agent spec"),
        ({"--suite": "no_such_suite"}, "no_such_suite"),
        ({"--workers": "0"}, "workers"),
    ],
)
def test_bad_input_is_exit_code_2_without_traceback(tmp_path, files, change, needle):
    agent, suite = files
    opts = {"--agent": str(agent), "--suite": str(suite), "--seeds": "0", "--out": str(tmp_path / "o")}
    opts.update(change)
    result = run(*[x for kv in opts.items() for x in kv])
    assert result.exit_code == 2, result.output
    assert "error:" in result.output and needle in result.output
    assert "Traceback" not in result.output
