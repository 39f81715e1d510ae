"""The evaluator: agent specs, failure isolation, records before/after, resume, determinism, summary maths."""

from __future__ import annotations

import ast
import itertools
import json
import math
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from dtcp_bench.errors import ConfigError
from dtcp_bench.evaluate import (
    EvaluationError,
    check_action,
    episode_seed,
    evaluate,
    load_agent,
    load_agent_spec,
    parse_seeds,
    read_records,
    strip_nondeterministic,
)
from dtcp_bench.evaluate.results import RECORDS_FILE, STATUS_STARTED
from dtcp_bench.scoring import GLOBAL_LABELS, INFRACTION_KEYS

THIS_FILE = Path(__file__).resolve()
REPO = THIS_FILE.parents[2]
SCRIPTED = REPO / "agents" / "scripted.py"
FAST_ENV = {"preset": "lite", "render_camera": False}

# Two short routes in town01_grid, both ending at a terminal (the town's edge): 83 m straight and ~240 m
# through one junction. No background traffic unless a test asks for it.
SUITE_TOML = """
name = "tiny"
[defaults]
vehicles = {vehicles}
cyclists = 0
pedestrians = {pedestrians}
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
weather = "HardRainNight"
"""


# ------------------------------------------------------------------------------------------------------------
# Scripted agents, loaded by the evaluator through "<this file>.py:Class" entry points
# ------------------------------------------------------------------------------------------------------------


class ScriptedFault:
    """Drives straight at a fixed throttle; on the listed episode seeds it misbehaves at step ``after``.

    mode: "raise" (act raises), "nan", "inf", "range" (throttle 2), "shape" (two numbers), "text" (a string).
    """

    def __init__(self, mode: str = "raise", after: int = 5, episode_seeds: list[int] | None = None) -> None:
        self.mode, self.after = mode, after
        self.episode_seeds = None if episode_seeds is None else set(episode_seeds)
        self.steps = 0
        self.armed = False

    def reset(self, seed: int | None = None) -> None:
        self.steps = 0
        self.armed = self.episode_seeds is None or seed in self.episode_seeds

    def act(self, obs: dict[str, Any]) -> Any:
        self.steps += 1
        if self.armed and self.steps > self.after:
            if self.mode == "raise":
                raise RuntimeError("scripted failure")
            return {
                "nan": np.array([np.nan, 0.0, 0.0]),
                "inf": np.array([0.5, 0.0, np.inf]),
                "range": np.array([2.0, 0.0, 0.0]),
                "shape": np.array([0.5, 0.0]),
                "text": "full throttle",
            }[self.mode]
        return np.array([0.6, 0.0, 0.0])


class ProbeStarted:
    """Raises unless the records file already ends with this run's "Started" line when it first acts."""

    def __init__(self, records: str) -> None:
        self.records = Path(records)
        self.checked = False
        self.seed: int | None = None

    def reset(self, seed: int | None = None) -> None:
        self.checked, self.seed = False, seed

    def act(self, obs: dict[str, Any]) -> np.ndarray:
        if not self.checked:
            last = json.loads(self.records.read_text().splitlines()[-1])
            if last["status"] != STATUS_STARTED or last["episode_seed"] != self.seed:
                raise AssertionError(f"no Started line before the run: {last}")
            self.checked = True
        return np.array([0.6, 0.0, 0.0])


class NotAnAgent:
    def drive(self) -> None: ...


# ------------------------------------------------------------------------------------------------------------
# Helpers
# ------------------------------------------------------------------------------------------------------------


def write_spec(folder: Path, name: str, entry_point: str, extra: str = "") -> Path:
    path = folder / f"{name}.toml"
    path.write_text(f'name = "{name}"\nentry_point = "{entry_point}"\n{extra}')
    return path


@pytest.fixture
def suite(tmp_path: Path) -> Path:
    path = tmp_path / "tiny.toml"
    path.write_text(SUITE_TOML.format(vehicles=0, pedestrians=0))
    return path


@pytest.fixture
def busy_suite(tmp_path: Path) -> Path:
    path = tmp_path / "busy.toml"
    path.write_text(SUITE_TOML.format(vehicles=4, pedestrians=4).replace('name = "tiny"', 'name = "busy"'))
    return path


def fault_spec(tmp_path: Path, mode: str, episode_seeds: list[int] | None = None, after: int = 5) -> Path:
    seeds = "" if episode_seeds is None else f"episode_seeds = {episode_seeds}\n"
    return write_spec(
        tmp_path,
        f"fault_{mode}",
        f"{THIS_FILE}:ScriptedFault",
        f'[kwargs]\nmode = "{mode}"\nafter = {after}\n{seeds}',
    )


def records_by_key(summary: dict[str, Any]) -> dict[tuple[str, int], dict[str, Any]]:
    return {(r["route_id"], r["seed"]): r for r in summary["_checkpoint"]["records"]}


# ------------------------------------------------------------------------------------------------------------
# Agent specs
# ------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("body", "key", "needle"),
    [
        ('entry_point = "x.py:A"\n', "name", "missing"),
        ('name = "a"\nentrypoint = "x.py:A"\n', "entrypoint", 'Did you mean "entry_point"'),
        ('name = "a"\nentry_point = "no_colon"\n', "entry_point", "package.module:Class"),
        ('name = "a"\nentry_point = "x.py:A"\nprivileged = "yes please"\n', "privileged", "bool"),
        ('name = "a"\nentry_point = "x.py:A"\ncheckpoint = "missing.pt"\n', "checkpoint", "missing.pt"),
        ('name = "a"\nentry_point = "x.py:A"\nkwargs = 3\n', "kwargs", "dict"),
        ('name = "a"\nentry_point = = "x"\n', "<toml>", "valid TOML"),
    ],
)
def test_spec_errors_name_file_key_expected_and_got(tmp_path, body, key, needle):
    path = tmp_path / "bad.toml"
    path.write_text(body)
    with pytest.raises(ConfigError) as info:
        load_agent_spec(path)
    assert info.value.key == key
    assert str(path) in str(info.value) and needle in str(info.value)


def test_missing_spec_file_suggests_a_neighbour(tmp_path):
    write_spec(tmp_path, "rule_based", "x.py:A")
    with pytest.raises(ConfigError, match=re.escape('Did you mean "rule_based.toml"')):
        load_agent_spec(tmp_path / "rule_base.toml")


def test_unknown_class_suggests_the_nearest_name(tmp_path):
    spec = write_spec(tmp_path, "a", f"{SCRIPTED}:RouteFolower")
    with pytest.raises(ConfigError, match='Did you mean "RouteFollower"'):
        load_agent(spec)


def test_object_without_the_agent_protocol_is_refused(tmp_path):
    spec = write_spec(tmp_path, "a", f"{THIS_FILE}:NotAnAgent")
    with pytest.raises(ConfigError, match="reset") as info:
        load_agent(spec)
    assert info.value.key == "entry_point"


def test_bad_kwargs_are_a_config_error(tmp_path):
    spec = write_spec(tmp_path, "a", f"{SCRIPTED}:ConstantThrottle", "[kwargs]\nthrotle = 0.3\n")
    with pytest.raises(ConfigError, match="throtle") as info:
        load_agent(spec)
    assert info.value.key == "kwargs.throtle"


def test_user_agent_file_outside_the_package_loads_with_kwargs_and_checkpoint(tmp_path):
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "my_agent.py").write_text(
        "import numpy as np\n"
        "class MyAgent:\n"
        "    def __init__(self, gain, checkpoint=None):\n"
        "        self.gain, self.checkpoint = gain, checkpoint\n"
        "    def reset(self, seed=None):\n"
        "        pass\n"
        "    def act(self, obs):\n"
        "        return np.array([self.gain, 0.0, 0.0])\n"
    )
    (tmp_path / "weights.bin").write_bytes(b"\x00\x01")
    spec_path = write_spec(
        tmp_path, "mine", "mine/my_agent.py:MyAgent", 'checkpoint = "weights.bin"\n[kwargs]\ngain = 0.4\n'
    )
    spec, agent = load_agent(spec_path)
    assert spec.name == "mine" and not spec.privileged
    assert agent.gain == 0.4  # type: ignore[attr-defined]
    assert agent.checkpoint == str((tmp_path / "weights.bin").resolve())  # type: ignore[attr-defined]
    first = spec.spec_hash
    (tmp_path / "weights.bin").write_bytes(b"\x00\x02")
    assert load_agent_spec(spec_path).spec_hash != first  # the checkpoint bytes are part of the hash


def test_module_entry_point_loads_from_an_importable_package(tmp_path, monkeypatch):
    pkg = tmp_path / "pkg_agents_x"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "drivers.py").write_text(
        "class Still:\n"
        "    def reset(self, seed=None):\n"
        "        pass\n"
        "    def act(self, obs):\n"
        "        return [0, 1, 0]\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    _, agent = load_agent(write_spec(tmp_path, "still", "pkg_agents_x.drivers:Still"))
    assert list(agent.act({})) == [0, 1, 0]


# ------------------------------------------------------------------------------------------------------------
# Small pure helpers
# ------------------------------------------------------------------------------------------------------------


def test_parse_seeds_forms():
    assert parse_seeds("0-4") == [0, 1, 2, 3, 4]
    assert parse_seeds("0,2,5") == [0, 2, 5]
    assert parse_seeds("3") == [3]
    assert parse_seeds("5,0-1") == [0, 1, 5]
    for bad in ("", "a", "4-2", "-1", "1-x"):
        with pytest.raises(ConfigError):
            parse_seeds(bad)


def test_episode_seed_is_the_documented_function():
    assert episode_seed(0, 0) == 0
    assert episode_seed(3, 2) == 2 * 10_007 + 3
    seeds = {episode_seed(r, s) for r in range(50) for s in range(10)}
    assert len(seeds) == 500


@pytest.mark.parametrize(
    ("action", "needle"),
    [
        ([np.nan, 0, 0], "non-finite"),
        ([0, 0, np.inf], "non-finite"),
        ([1.5, 0, 0], "out of range"),
        ([0, -0.1, 0], "out of range"),
        ([0, 0, -1.2], "out of range"),
        ([0.5, 0], "shape"),
        ("go", "not numeric"),
        (None, "shape"),
    ],
)
def test_check_action_says_what_is_wrong(action, needle):
    problem = check_action(action)
    assert problem is not None and needle in problem


def test_check_action_accepts_valid_actions():
    assert check_action([1.0, 0.0, -1.0]) is None
    assert check_action(np.array([0.3, 0.2, 0.1], dtype=np.float32)) is None


def test_evaluator_never_imports_models_train_or_experts():
    for path in (REPO / "dtcp_bench" / "evaluate").glob("*.py"):
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module:
                names = [node.module]
            for name in names:
                assert not name.startswith(("dtcp_bench.models", "dtcp_bench.train", "dtcp_bench.experts")), (
                    path,
                    name,
                )


# ------------------------------------------------------------------------------------------------------------
# The route scorer on a real env
# ------------------------------------------------------------------------------------------------------------


def test_scorer_records_collisions_with_time_and_place_and_ends_on_blocked():
    from dtcp_bench.rollout.scorer import RouteScorer
    from dtcp_bench.world.env import RouteDriveEnv
    from dtcp_bench.world.route import RouteRequest

    env = RouteDriveEnv(config={**FAST_ENV, "vehicles": 0, "cyclists": 0, "pedestrians": 0})
    request = RouteRequest(town="town01_grid", start=("A1.W.out", "T_W.E.in"), weather="ClearNoon")
    env.reset(seed=0, options={"route": request})
    scorer = RouteScorer(env.unwrapped)
    hit = {"kind": "collision", "time": 0.1, "other_kind": "vehicle", "other_id": 7, "position": [1.0, 2.0]}
    env.step([0.0, 1.0, 0.0])
    found = scorer.update([hit])
    assert [f.kind.value for f in found] == ["collisions_vehicle"]
    assert found[0].time == 0.1 and found[0].position == (1.0, 2.0)
    while not scorer.done:
        env.step([0.0, 1.0, 0.0])
        scorer.update([])
    assert scorer.ended_by is not None and scorer.ended_by.kind.value == "vehicle_blocked"
    score = scorer.finish("r", 0)
    assert score.status == "Failed - Agent got blocked"
    assert score.ip == pytest.approx(0.6) and score.rc == 0.0
    assert score.counts["collisions_vehicle"] == 1 and score.counts["vehicle_blocked"] == 1
    env.close()


# ------------------------------------------------------------------------------------------------------------
# The grid: failures, records, resume, determinism, summary
# ------------------------------------------------------------------------------------------------------------


def test_agent_that_raises_fails_its_route_and_the_next_route_still_runs(tmp_path, suite):
    spec = fault_spec(tmp_path, "raise", episode_seeds=[episode_seed(0, 0)])
    summary = evaluate(spec, suite, [0], tmp_path / "out", env_config=FAST_ENV, progress=False)
    recs = records_by_key(summary)
    crashed = recs[("straight", 0)]
    assert crashed["status"] == "Failed - Agent crashed"
    assert crashed["failure"]["exception"] == "RuntimeError"
    assert crashed["failure"]["message"] == "scripted failure"
    assert "scripted failure" in crashed["failure"]["traceback"] and crashed["failure"]["where"] == "act"
    assert crashed["meta"]["total_steps"] == 5
    other = recs[("junction", 0)]
    assert other["failure"] is None and other["meta"]["total_steps"] > 5
    assert summary["entry_status"] == "Finished with agent errors"


@pytest.mark.parametrize(
    ("mode", "needle"),
    [
        ("nan", "non-finite"),
        ("inf", "non-finite"),
        ("range", "out of range"),
        ("shape", "shape"),
        ("text", "numeric"),
    ],
)
def test_malformed_actions_fail_the_route_with_the_reason(tmp_path, suite, mode, needle):
    spec = fault_spec(tmp_path, mode, after=3)
    summary = evaluate(spec, suite, [0], tmp_path / "out", env_config=FAST_ENV, progress=False, max_routes=1)
    (rec,) = summary["_checkpoint"]["records"]
    assert rec["status"] == "Failed - Agent crashed"
    assert rec["failure"]["where"] == "action" and needle in rec["failure"]["message"]
    assert rec["meta"]["total_steps"] == 3


def test_records_are_written_before_and_after_each_run(tmp_path, suite):
    out = tmp_path / "out"
    out.mkdir()
    records = out / RECORDS_FILE
    spec = write_spec(tmp_path, "probe", f"{THIS_FILE}:ProbeStarted", f'[kwargs]\nrecords = "{records}"\n')
    summary = evaluate(spec, suite, [0, 1], out, env_config=FAST_ENV, progress=False)
    assert all(r["failure"] is None for r in summary["_checkpoint"]["records"]), "a run began before its line"
    lines = [json.loads(x) for x in records.read_text().splitlines()]
    assert len(lines) == 8  # 2 routes x 2 seeds, a Started line and a full record each
    for started, final in zip(lines[::2], lines[1::2], strict=True):
        assert started["status"] == STATUS_STARTED and final["status"] != STATUS_STARTED
        assert (started["route_id"], started["seed"]) == (final["route_id"], final["seed"])
        for key in ("agent", "suite", "episode_seed", "versions", "criteria_version"):
            assert started[key] == final[key]
    final = lines[1]
    assert set(final["versions"]) == {"dtcp-bench", "highway-env", "gymnasium", "numpy", "python"}
    assert {"duration_game", "route_length", "km_driven", "odometer_km"} <= set(final["meta"])
    assert {"duration_system", "started_at", "finished_at"} == set(final["wallclock"])
    assert final["agent"]["spec_hash"] == load_agent_spec(spec).spec_hash
    # where the run was made, recorded (never compared: a resume on another machine is allowed)
    from dtcp_bench.provenance import cpu_model

    assert summary["machine"]["cpu"] == cpu_model() and summary["machine"]["cores"] >= 1


def test_resume_skips_finished_runs_and_refuses_a_different_run(tmp_path, suite):
    out = tmp_path / "out"
    spec = write_spec(tmp_path, "const", f"{SCRIPTED}:ConstantThrottle", "[kwargs]\nthrottle = 0.6\n")
    evaluate(spec, suite, [0], out, env_config=FAST_ENV, progress=False)
    records = out / RECORDS_FILE
    n_lines = len(records.read_text().splitlines())
    summary = evaluate(spec, suite, [0, 1], out, env_config=FAST_ENV, progress=False, resume=True)
    lines = [json.loads(x) for x in records.read_text().splitlines()]
    assert len(lines) == n_lines + 4  # only seed 1 ran
    assert all(line["seed"] == 1 for line in lines[n_lines:])
    assert summary["_checkpoint"]["progress"] == [4, 4]

    with pytest.raises(EvaluationError, match="--resume"):  # an occupied folder needs --resume/--overwrite
        evaluate(spec, suite, [0], out, env_config=FAST_ENV, progress=False)
    with pytest.raises(EvaluationError, match="env-config hash"):
        evaluate(spec, suite, [0], out, env_config={**FAST_ENV, "vehicles": 3}, progress=False, resume=True)
    spec.write_text(spec.read_text().replace("0.6", "0.7"))
    with pytest.raises(EvaluationError, match="agent spec hash"):
        evaluate(spec, suite, [0], out, env_config=FAST_ENV, progress=False, resume=True)
    suite.write_text(suite.read_text().replace("HardRainNight", "ClearNoon"))
    with pytest.raises(EvaluationError, match="suite hash"):
        evaluate(spec, suite, [0], out, env_config=FAST_ENV, progress=False, resume=True)
    fresh = evaluate(spec, suite, [0], out, env_config=FAST_ENV, progress=False, overwrite=True)
    assert fresh["_checkpoint"]["progress"] == [2, 2]
    assert len(records.read_text().splitlines()) == 4


def test_resume_reruns_a_run_that_only_started(tmp_path, suite):
    out = tmp_path / "out"
    spec = write_spec(tmp_path, "const", f"{SCRIPTED}:ConstantThrottle", "[kwargs]\nthrottle = 0.6\n")
    evaluate(spec, suite, [0], out, env_config=FAST_ENV, progress=False)
    records = out / RECORDS_FILE
    lines = records.read_text().splitlines()
    records.write_text("\n".join(lines[:-1]) + "\n")  # the last run "crashed" after its Started line
    evaluate(spec, suite, [0], out, env_config=FAST_ENV, progress=False, resume=True)
    latest = read_records(records)
    assert all(r["status"] != STATUS_STARTED for r in latest.values()) and len(latest) == 2


def _run_records(
    spec: Path, suite: Path, out: Path, workers: int = 1
) -> dict[tuple[str, int], dict[str, Any]]:
    summary = evaluate(spec, suite, [0, 1], out, env_config=FAST_ENV, progress=False, workers=workers)
    return {k: strip_nondeterministic(r) for k, r in records_by_key(summary).items()}


def follower_spec(tmp_path: Path) -> Path:
    return write_spec(
        tmp_path, "follower", f"{SCRIPTED}:RouteFollower", "privileged = true\n[kwargs]\ntarget_speed = 8.0\n"
    )


def test_two_identical_runs_give_identical_records(tmp_path, busy_suite):
    spec = follower_spec(tmp_path)
    first = _run_records(spec, busy_suite, tmp_path / "a")
    second = _run_records(spec, busy_suite, tmp_path / "b")
    assert first == second
    assert any(r["meta"]["km_driven"] > 0 for r in first.values())  # the follower actually drove


@pytest.mark.slow
def test_two_workers_give_the_same_records_as_one(tmp_path, busy_suite):
    spec = follower_spec(tmp_path)
    assert _run_records(spec, busy_suite, tmp_path / "w1") == _run_records(
        spec, busy_suite, tmp_path / "w2", 2
    )


def test_summary_means_match_the_records_by_hand(tmp_path, suite):
    spec = follower_spec(tmp_path)
    summary = evaluate(spec, suite, [0, 1], tmp_path / "out", env_config=FAST_ENV, progress=False)
    saved = json.loads((tmp_path / "out" / "summary.json").read_text())
    recs = saved["_checkpoint"]["records"]
    g = saved["_checkpoint"]["global_record"]
    n = len(recs)
    for key in ("score_composed", "score_route", "score_penalty"):
        values = [r["scores"][key] for r in recs]
        mean = sum(values) / n
        std = math.sqrt(sum((v - mean) ** 2 for v in values) / (n - 1))
        assert g["scores"][key] == pytest.approx(mean)
        assert (g["scores_std_dev"][key] or 0.0) == pytest.approx(std)
    total_km = sum(r["scores"]["score_route"] / 100 * r["meta"]["route_length"] / 1000 for r in recs)
    for key in INFRACTION_KEYS:
        count = sum(r["counts"][key] for r in recs)
        assert g["infractions_per_km"]["per_km"][key] == pytest.approx(count / total_km)
        tcp = sum(
            r["counts"][key] / max(r["scores"]["score_route"] * r["meta"]["route_length"] / 1000, 0.001)
            for r in recs
        )
        assert g["infractions_per_km"]["tcp_leaderboard"][key] == pytest.approx(tcp)
        lb1 = sum(
            r["counts"][key] / max(r["scores"]["score_route"] / 100 * r["meta"]["route_length"] / 1000, 0.001)
            for r in recs
        )
        assert g["infractions_per_km"]["lb1"][key] == pytest.approx(lb1)
        assert g["infractions"][key] == pytest.approx(lb1)  # LB's own table in the LB layout
    assert saved["labels"] == list(GLOBAL_LABELS) and len(saved["values"]) == 12
    assert saved["values"][0] == f"{g['scores']['score_composed']:.3f}"
    assert saved["values_variant"] == "lb1" and saved["values"] == saved["values_by_variant"]["lb1"]
    assert set(saved["values_by_variant"]) == {"lb1", "tcp_leaderboard", "per_km"}
    assert saved["criteria"]["version"] == saved["criteria_version"]
    assert saved["_checkpoint"]["progress"] == [4, 4] and summary["entry_status"] == "Finished"
    assert set(saved["per_seed"]) == {"0", "1"}


def test_record_worst_writes_a_gif_of_the_lowest_ds_run(tmp_path, suite):
    from PIL import Image

    spec = fault_spec(tmp_path, "raise", episode_seeds=[episode_seed(1, 0)], after=8)
    summary = evaluate(
        spec, suite, [0], tmp_path / "out", env_config=FAST_ENV, progress=False, record_worst=1
    )
    (video,) = summary["videos"]
    assert video["route_id"] == "junction" and video["rerun_matches"]
    path = Path(video["path"])
    assert path == tmp_path / "out" / "videos" / "junction_seed0.gif"
    with Image.open(path) as gif:
        # the start frame and every second of the 8 steps before the crash (VIDEO_STRIDE = 2)
        assert gif.n_frames == video["frames"] == 5
        assert gif.size[0] > gif.size[1]  # camera beside the top-down view


# ------------------------------------------------------------------------------------------------------------
# LB's crash rule, torn records, malformed run folders, the lb1 criteria's 20 Hz ticks
# ------------------------------------------------------------------------------------------------------------


def const_spec(tmp_path: Path) -> Path:
    return write_spec(tmp_path, "const", f"{SCRIPTED}:ConstantThrottle", "[kwargs]\nthrottle = 0.6\n")


def test_a_simulation_crash_makes_the_entry_crashed_and_resume_runs_that_route_again(
    tmp_path, suite, monkeypatch
):
    from dtcp_bench.world.env import RouteDriveEnv

    real_step = RouteDriveEnv.step
    crashes = {"left": 1}

    def flaky_step(self: Any, action: Any) -> Any:
        if self.episode_seed == episode_seed(1, 0) and self.steps >= 3 and crashes["left"]:
            crashes["left"] -= 1
            raise RuntimeError("the world broke")
        return real_step(self, action)

    monkeypatch.setattr(RouteDriveEnv, "step", flaky_step)
    out = tmp_path / "out"
    spec = const_spec(tmp_path)
    summary = evaluate(spec, suite, [0], out, env_config=FAST_ENV, progress=False)
    assert summary["entry_status"] == "Crashed" and summary["eligible"] is False
    assert [c["route_id"] for c in summary["crashed"]] == ["junction"]
    assert summary["crashed"][0]["failure"]["message"] == "the world broke"
    assert summary["_checkpoint"]["progress"] == [1, 2]  # the crashed run is not a result
    ds_straight = records_by_key(summary)[("straight", 0)]["scores"]["score_composed"]
    assert summary["_checkpoint"]["global_record"]["scores"]["score_composed"] == pytest.approx(
        ds_straight / 2
    )
    n_lines = len((out / RECORDS_FILE).read_text().splitlines())
    again = evaluate(spec, suite, [0], out, env_config=FAST_ENV, progress=False, resume=True)
    new_lines = [json.loads(x) for x in (out / RECORDS_FILE).read_text().splitlines()[n_lines:]]
    assert (new_lines[0]["route_id"], new_lines[0]["status"]) == ("junction", STATUS_STARTED)
    assert len(new_lines) == 2  # only the crashed route ran again
    assert again["entry_status"] != "Crashed" and again["crashed"] == []
    assert again["_checkpoint"]["progress"] == [2, 2]


def test_a_torn_records_file_survives_a_resume_and_still_reports(tmp_path, suite, caplog):
    from dtcp_bench.report.load import load_runs
    from dtcp_bench.scoring.records_file import TORN_SUFFIX

    out = tmp_path / "out"
    spec = const_spec(tmp_path)
    evaluate(spec, suite, [0], out, env_config=FAST_ENV, progress=False)
    records = out / RECORDS_FILE
    text = records.read_text()
    finished = [json.loads(x) for x in text.splitlines()][:3]  # straight: Started + final; junction: Started
    torn = text.splitlines()[-1][:200]
    records.write_text(
        "\n".join(text.splitlines()[:-1]) + "\n" + torn
    )  # killed while writing the last record
    summary = evaluate(spec, suite, [0], out, env_config=FAST_ENV, progress=False, resume=True)
    assert summary["_checkpoint"]["progress"] == [2, 2] and summary["entry_status"] == "Finished"
    lines = [json.loads(x) for x in records.read_text().splitlines()]  # every line whole again
    assert lines[:3] == finished  # nothing already finished was lost or changed
    assert (out / (RECORDS_FILE + TORN_SUFFIX)).read_text() == torn + "\n"
    results = load_runs([out])
    assert len(results.frame) == 2 and results.runs[0].complete


def test_resume_refuses_a_garbage_manifest_or_a_last_line_that_is_not_a_record(tmp_path, suite):
    from dtcp_bench.errors import ResultsError

    out = tmp_path / "out"
    spec = const_spec(tmp_path)
    evaluate(spec, suite, [0], out, env_config=FAST_ENV, progress=False, max_routes=1)
    manifest = (out / "manifest.json").read_text()
    for garbage, got in (
        ("{not json", "Expecting property name"),
        ("[1, 2]", "list"),
        (b"\xff\xfe", "utf-8"),
    ):
        if isinstance(garbage, bytes):
            (out / "manifest.json").write_bytes(garbage)
        else:
            (out / "manifest.json").write_text(garbage)
        with pytest.raises(ResultsError, match=rf"manifest\.json: key 'manifest\.json': expected .*{got}"):
            evaluate(spec, suite, [0], out, env_config=FAST_ENV, progress=False, resume=True)
    (out / "manifest.json").write_text(manifest)
    with (out / RECORDS_FILE).open("a") as handle:
        handle.write("[1, 2, 3]\n")
    with pytest.raises(ResultsError, match=r"records\.jsonl: key 'line 3': expected a record.*got 'list"):
        evaluate(spec, suite, [0], out, env_config=FAST_ENV, progress=False, resume=True)


class TimeProbe:
    """Privileged; appends the world time of every act() to a file, so a test can check the agent's rate."""

    def __init__(self, log: str) -> None:
        self.log = Path(log)

    def reset(self, seed: int | None = None) -> None:
        pass

    def act(self, obs: dict[str, Any]) -> np.ndarray:
        with self.log.open("a") as handle:
            handle.write(f"{obs['privileged']['time']:.3f}\n")
        return np.array([0.6, 0.0, 0.0])


def test_lb1_criteria_tick_the_world_at_20_hz_and_the_agent_still_acts_at_10_hz(tmp_path, suite):
    from dtcp_bench.scoring import LB1_CRITERIA

    log = tmp_path / "times.txt"
    spec = write_spec(
        tmp_path, "probe", f"{THIS_FILE}:TimeProbe", f'privileged = true\n[kwargs]\nlog = "{log}"\n'
    )
    out = tmp_path / "out"
    summary = evaluate(
        spec, suite, [0], out, env_config=FAST_ENV, progress=False, max_routes=1, criteria=LB1_CRITERIA
    )
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["env_config"]["policy_frequency"] == 20
    assert manifest["env_config"]["simulation_frequency"] == 20
    assert manifest["agent_period"] == 2 and manifest["criteria_version"] == LB1_CRITERIA.version
    assert summary["criteria"]["thresholds"]["blocked_time"]["value"] == 180.0
    times = [float(x) for x in log.read_text().split()]
    assert times[:3] == [0.0, 0.1, 0.2]  # every second 20 Hz tick
    assert all(b - a == pytest.approx(0.1) for a, b in itertools.pairwise(times))
    (rec,) = summary["_checkpoint"]["records"]
    assert rec["meta"]["total_steps"] in (2 * len(times) - 1, 2 * len(times))
    assert rec["status"] == "Completed"


def test_a_student_in_lockstep_drives_each_route_as_it_does_alone(tmp_path, busy_suite):
    """A batch_width agent: one worker in lockstep, two workers, and each cell driven on its own (act,
    padded) give the same records: a route's drive does not depend on the routes sharing its batch."""
    from conftest import tiny_student_checkpoint

    from dtcp_bench.evaluate.runner import RouteRunner, RouteTask
    from dtcp_bench.rollout.agent_spec import instantiate, load_agent_spec
    from dtcp_bench.world.env import resolve_config
    from dtcp_bench.world.suite import load_suite

    ckpt = tiny_student_checkpoint(tmp_path / "student.pt", 64)
    spec = write_spec(
        tmp_path,
        "student3",
        "dtcp_bench.policy.agent:TCPAgent",
        f'checkpoint = "{ckpt}"\n[kwargs]\nbatch_width = 3\n[kwargs.controller]\ncreep_after = 2.0\n',
    )
    env = {"preset": "lite"}  # 64x64 camera, as the tiny checkpoint
    seeds = [0, 1, 2, 3]  # on the first (83 m) route: lanes of 3, then 1; two workers: 3 + 1 cells
    one = evaluate(spec, busy_suite, seeds, tmp_path / "w1", env_config=env, progress=False, max_routes=1)
    two = evaluate(
        spec, busy_suite, seeds, tmp_path / "w2", env_config=env, progress=False, max_routes=1, workers=2
    )
    lockstep = {k: strip_nondeterministic(r) for k, r in records_by_key(one).items()}
    assert lockstep == {k: strip_nondeterministic(r) for k, r in records_by_key(two).items()}
    assert len(lockstep) == 4 and any(r["meta"]["km_driven"] > 0 for r in lockstep.values())

    loaded = load_agent_spec(spec)
    runner = RouteRunner(loaded, instantiate(loaded), resolve_config(env), {}, None)
    route_id, request = load_suite(busy_suite).routes[0]
    for seed in (1, 3):  # one that shared a batch of three, one that drove alone in the batch
        alone = runner.run(RouteTask(0, route_id, request, seed))
        same = lockstep[(route_id, seed)]
        for key in ("scores", "counts", "infraction_events", "status"):
            assert alone[key] == same[key], (seed, key)
    runner.close()
