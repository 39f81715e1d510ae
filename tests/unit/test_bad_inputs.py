"""Malformed inputs, one test per class: refused with the file, the key, what was expected and what came, and
on the command line as exit code 2 with one ``error:`` line and no traceback."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from typer.testing import CliRunner

from dtcp_bench.cli import app
from dtcp_bench.data import DatasetError, DatasetRoot, EpisodeMetadata, load_episode, verify
from dtcp_bench.data.verify import check_for_training
from dtcp_bench.errors import ConfigError, RouteError, TownError
from dtcp_bench.evaluate import load_agent
from dtcp_bench.report.load import ReportError, load_results
from dtcp_bench.types import RoadOption
from dtcp_bench.world.suite import load_suite
from dtcp_bench.world.town import parse_town

REPO = Path(__file__).resolve().parents[2]
SCRIPTED = REPO / "agents" / "scripted.py"
FIXTURES = REPO / "tests" / "fixtures" / "report"


def cli(*args: str | Path) -> Any:
    return CliRunner().invoke(app, [str(a) for a in args])


def refused(result: Any, *needles: str) -> None:
    """Exit code 2 through the harness's own error path (SystemExit), every needle in the message."""
    assert result.exit_code == 2, result.output
    assert isinstance(result.exception, SystemExit), repr(result.exception)
    assert "error:" in result.output and "Traceback" not in result.output
    for needle in needles:
        assert needle in result.output, (needle, result.output)


# ------------------------------------------------------------------------------------------------------------
# Towns and route suites
# ------------------------------------------------------------------------------------------------------------


def test_non_utf8_town_and_suite_files_are_refused_by_file(tmp_path: Path) -> None:
    town = tmp_path / "bad_town.toml"
    town.write_bytes(b'name = "bad_town"\nsplit = "\xff\xfe"\n')
    with pytest.raises(TownError, match=r"bad_town\.toml: key '<file>': expected a UTF-8 text file") as info:
        parse_town(town)
    assert "undecodable bytes" in str(info.value)
    suite = tmp_path / "bad.toml"
    suite.write_bytes(b'name = "bad"\n# caf\xe9\n')
    with pytest.raises(RouteError, match=r"bad\.toml: key '<file>': expected a UTF-8 text file"):
        load_suite(suite)


def test_a_zero_length_road_is_not_called_diagonal(write_town, tiny_town_spec) -> None:
    tiny_town_spec["junctions"][5] = {"id": "T_N", "kind": "terminal", "x": 150.0, "y": 0.0}  # on B
    with pytest.raises(TownError, match=r"key 'roads\.4': expected a road of non-zero length") as info:
        parse_town(write_town(tiny_town_spec))
    assert "'T_N' and 'B' both at (150.0, 0.0)" in str(info.value)
    assert "axis-aligned" not in str(info.value)


def test_a_missing_required_town_key_says_missing_not_the_whole_town(write_town, tiny_town_spec) -> None:
    del tiny_town_spec["split"]
    with pytest.raises(
        TownError, match=r"key 'split': expected a value for the required key 'split'"
    ) as info:
        parse_town(write_town(tiny_town_spec))
    assert info.value.got == "<missing>" and "junctions" not in str(info.value)


# ------------------------------------------------------------------------------------------------------------
# Agent specs
# ------------------------------------------------------------------------------------------------------------


def _spec(tmp_path: Path, body: str, name: str = "a") -> Path:
    path = tmp_path / f"{name}.toml"
    path.write_text(f'name = "{name}"\n{body}')
    return path


def test_a_wrong_kwarg_is_named_under_kwargs_not_entry_point(tmp_path: Path) -> None:
    spec = _spec(tmp_path, f'entry_point = "{SCRIPTED}:RouteFollower"\n[kwargs]\ntarget_sped = 8.0\n')
    with pytest.raises(ConfigError, match=r'Did you mean "target_speed"') as info:
        load_agent(spec)
    assert info.value.key == "kwargs.target_sped" and info.value.file == str(spec)
    bad_value = _spec(tmp_path, f'entry_point = "{SCRIPTED}:ConstantThrottle"\n[kwargs]\nthrottle = "lots"\n')
    with pytest.raises(ConfigError, match="could not convert string to float") as info:
        load_agent(bad_value)
    assert info.value.key == "kwargs"


def test_an_agent_config_error_keeps_its_key_and_names_the_spec(tmp_path: Path) -> None:
    from conftest import tiny_student_checkpoint

    ckpt = tiny_student_checkpoint(tmp_path / "s.pt")
    spec = _spec(
        tmp_path,
        f'entry_point = "dtcp_bench.policy.agent:TCPAgent"\ncheckpoint = "{ckpt}"\n[kwargs]\nmode = "fast"\n',
    )
    with pytest.raises(ConfigError, match="one of") as info:
        load_agent(spec)
    assert info.value.key == "kwargs.mode" and info.value.file == str(spec)


def test_a_bad_checkpoint_is_named_under_checkpoint(tmp_path: Path) -> None:
    (tmp_path / "broken.pt").write_bytes(b"not a torch file")
    spec = _spec(tmp_path, 'entry_point = "dtcp_bench.policy.agent:TCPAgent"\ncheckpoint = "broken.pt"\n')
    with pytest.raises(
        ConfigError, match=r"expected a checkpoint .* can load, got .*refused checkpoint"
    ) as info:
        load_agent(spec)
    assert info.value.key == "checkpoint"
    no_ckpt = _spec(tmp_path, 'entry_point = "dtcp_bench.policy.agent:TCPAgent"\n', name="b")
    with pytest.raises(ConfigError, match="requires 'checkpoint'") as info:
        load_agent(no_ckpt)
    assert info.value.key == "checkpoint"


# ------------------------------------------------------------------------------------------------------------
# Datasets
# ------------------------------------------------------------------------------------------------------------


def _frames(n: int, seed: int) -> list[dict[str, Any]]:
    """``n`` frames of a rule-based expert driving straight at 2 m/s (the required fields only)."""
    rng = np.random.default_rng(seed)
    return [
        {
            "image": rng.integers(0, 256, (16, 16, 3), dtype=np.uint8),
            "speed": np.array([2.0], dtype=np.float32),
            "command": int(RoadOption.LANEFOLLOW),
            "target_point": np.array([20.0, 0.0], dtype=np.float32),
            "ego_pose": np.array([0.2 * i, 0.0, 0.0]),
            "action": np.array([0.5, 0.0, 0.0], dtype=np.float32),
        }
        for i in range(n)
    ]


@pytest.fixture
def dataset(tmp_path: Path) -> Path:
    """A sound two-episode dataset to damage."""
    root = tmp_path / "ds"
    data_root = DatasetRoot(root, {"expert_sha256": "abc", "seeds": [0]})
    for k, episode_id in enumerate(("ep_a", "ep_b")):
        writer = data_root.writer(episode_id)
        for frame in _frames(20, k):
            writer.add(frame)
        writer.close(
            EpisodeMetadata(
                route_id="r0",
                town="town01_grid",
                weather="ClearNoon",
                seeds={"env": k},
                outcome="completed",
                driving_score=100.0,
                agent="rule_based",
            )
        )
    data_root.update_manifest()
    assert verify(root) == [] and check_for_training(root) == []
    return root


def _kinds(root: Path) -> set[tuple[str, str]]:
    return {(p.path.name, p.kind) for p in verify(root)}


def test_a_manifest_that_is_a_json_array_is_refused_everywhere(dataset: Path) -> None:
    (dataset / "manifest.json").write_text("[1, 2]")
    assert ("manifest.json", "corrupt") in _kinds(dataset)
    with pytest.raises(
        DatasetError, match=r"manifest\.json: key '<file>': expected a dataset manifest.*list"
    ):
        DatasetRoot(dataset)
    with pytest.raises(DatasetError, match=r"(?s)1 problem\(s\).*manifest\.json: corrupt"):
        check_for_training(dataset)


def test_a_garbage_manifest_stops_training_before_it_starts(dataset: Path) -> None:
    (dataset / "manifest.json").write_bytes(b"\x00\xffgarbage")
    with pytest.raises(DatasetError, match=r"expected a sound dataset to train on"):
        check_for_training(dataset)


def test_num_frames_that_is_not_an_integer_is_refused_by_key(dataset: Path) -> None:
    episode = dataset / "episodes" / "ep_a" / "episode.json"
    record = json.loads(episode.read_text())
    record["num_frames"] = "twenty"
    episode.write_text(json.dumps(record))
    with pytest.raises(DatasetError, match=r"episode\.json: key 'num_frames': expected an integer >= 0"):
        load_episode(episode.parent)
    problems = [str(p) for p in verify(dataset, checksums=False)]
    assert any("key 'num_frames'" in p and "schema" in p for p in problems), problems
    manifest = json.loads((dataset / "manifest.json").read_text())
    manifest["episodes"]["ep_b"]["num_frames"] = 20.5
    (dataset / "manifest.json").write_text(json.dumps(manifest))
    assert any("episodes.ep_b.num_frames" in str(p) for p in verify(dataset, checksums=False))


def test_wrong_per_field_checksums_in_the_manifest_are_reported(dataset: Path) -> None:
    manifest = json.loads((dataset / "manifest.json").read_text())
    manifest["episodes"]["ep_a"]["sha256"]["image"] = "0" * 64
    (dataset / "manifest.json").write_text(json.dumps(manifest))
    problems = verify(dataset)
    assert [(p.path.name, p.kind) for p in problems] == [("manifest.json", "checksum")]
    assert "episodes.ep_a.sha256.image" in problems[0].detail
    result = cli("data", "verify", "--root", dataset)
    assert result.exit_code == 1 and "ok" not in result.output


def test_truncated_and_deleted_field_files_are_refused_before_training(dataset: Path) -> None:
    speed = dataset / "episodes" / "ep_a" / "speed.npy"
    speed.write_bytes(speed.read_bytes()[:-8])
    (dataset / "episodes" / "ep_b" / "action.npy").unlink()
    with pytest.raises(DatasetError, match=r"2 problem\(s\)") as info:
        check_for_training(dataset)
    assert "speed.npy: truncated" in str(info.value) and "action.npy: missing" in str(info.value)
    with pytest.raises(DatasetError, match=r"action\.npy: key 'fields\.action'.*no such file"):
        load_episode(dataset / "episodes" / "ep_b").array("action")
    with pytest.raises(DatasetError, match=r"speed\.npy: key 'fields\.speed': expected a whole \.npy file"):
        load_episode(dataset / "episodes" / "ep_a").array("speed")
    result = cli("train", "--data", dataset, "--out", dataset.parent / "run", "--epochs", "1")
    refused(result, "expected a sound dataset to train on", "data verify")
    assert not (dataset.parent / "run").exists()


def test_killed_write_leftovers_only_warn_before_training(dataset: Path) -> None:
    (dataset / "episodes" / ".tmp-ep_c.1.abc").mkdir()
    assert [p.kind for p in check_for_training(dataset)] == ["unfinished"]


# ------------------------------------------------------------------------------------------------------------
# Results folders (report)
# ------------------------------------------------------------------------------------------------------------


def _results(tmp_path: Path) -> Path:
    folder = tmp_path / "tcp_s1"
    shutil.copytree(FIXTURES / "tcp_s1", folder)
    return folder


@pytest.mark.parametrize(
    ("key", "value", "needle"),
    [
        ("seed", "0", r"key 'line 1: seed': expected an evaluation seed \(an integer >= 0\), got '0'"),
        ("seed", 1.5, r"key 'line 1: seed': expected an evaluation seed"),
        ("counts", [1, 2], r"counts': expected a JSON object of infraction key -> count, got \[1, 2\]"),
        ("route", ["town"], r"route': expected a JSON object \(town, weather\)"),
        ("index", "first", r"index': expected an integer, got 'first'"),
    ],
)
def test_malformed_record_fields_are_refused_by_report(
    tmp_path: Path, key: str, value: Any, needle: str
) -> None:
    folder = _results(tmp_path)
    lines = (folder / "records.jsonl").read_text().splitlines()
    first = json.loads(lines[0])
    first[key] = value
    lines[0] = json.dumps(first)
    (folder / "records.jsonl").write_text("\n".join(lines) + "\n")
    with pytest.raises(ReportError, match=needle):
        load_results([folder])
    refused(cli("report", folder, "--out", tmp_path / "rep"), "records.jsonl")


def test_a_count_that_is_not_an_integer_is_refused(tmp_path: Path) -> None:
    folder = _results(tmp_path)
    lines = (folder / "records.jsonl").read_text().splitlines()
    rec = json.loads(lines[0])
    rec["counts"]["collisions_vehicle"] = "two"
    lines[0] = json.dumps(rec)
    (folder / "records.jsonl").write_text("\n".join(lines) + "\n")
    with pytest.raises(ReportError, match=r"counts\.collisions_vehicle': expected an integer count >= 0"):
        load_results([folder])


# ------------------------------------------------------------------------------------------------------------
# --out under a file, CLI values
# ------------------------------------------------------------------------------------------------------------


def test_out_under_a_file_is_refused_by_every_stage(tmp_path: Path, dataset: Path) -> None:
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    out = blocker / "sub"
    agent = _spec(tmp_path, f'entry_point = "{SCRIPTED}:ConstantThrottle"\n', name="const")
    commands = {
        "evaluate": ["evaluate", "--agent", agent, "--suite", "smoke", "--seeds", "0", "--out", out],
        "collect": ["collect", "--agent", agent, "--suite", "smoke", "--episodes", "1", "--out", out],
        "train": ["train", "--data", dataset, "--out", out],
        "render": ["render", "--town", "town01_grid", "--out", out],
        "study": ["study", "--profile", "smoke", "--out", out, "--no-progress"],
        "report": ["report", FIXTURES / "tcp_s0", "--out", out],
    }
    for name, args in commands.items():
        result = cli(*args)
        refused(result, "--out", "is a file")
        assert not out.exists(), name
    refused(cli("evaluate", "--agent", agent, "--suite", "smoke", "--out", blocker), "--out", "a file")


@pytest.mark.parametrize(
    ("args", "needles"),
    [
        (["train", "--device", "gpu0"], ["--device", "auto, cpu, cuda, cuda:N or mps", "gpu0"]),
        (["train", "--seed", "-1"], ["--seed", ">= 0"]),
        (["render", "--town", "town01_grid", "--size", "0"], ["--size", "[16, 4096]", "got 0"]),
        (["render", "--town", "town01_grid", "--steps", "-3"], ["--steps"]),
        (["study", "--profile", "smoke", "--set", 'epochs="many"'], ["--set epochs", "an integer", "'many'"]),
        (["study", "--profile", "smoke", "--set", "epochs=many"], ["--set epochs", "'many'"]),
        (["study", "--profile", "smoke", "--set", "lr=-1"], ["lr': expected", "got -1"]),
        (["study", "--profile", "smoke", "--set", "methods=5"], ["--set methods", "a list of strings"]),
        (
            ["study", "--profile", "smoke", "--set", "train_seeds=3"],
            ["--set train_seeds", "a list of integers"],
        ),
        (["study", "--profile", "smoke", "--set", "eval_seeds=[0,0]"], ["--set eval_seeds", "distinct"]),
        (["study", "--profile", "smoke", "--set", "train_seeds=[0,1.5]"], ["--set train_seeds", "integers"]),
        (["study", "--profile", "smoke", "--set", "eval_suite=lavv"], ["--set eval_suite", "lavv"]),
        (["study", "--profile", "smoke", "--set", 'network={"widht":8}'], ["network.widht"]),
        (["study", "--profile", "smoke", "--set", "expert=agents/nope.toml"], ["--set expert", "nope.toml"]),
        (["study", "--profile", "smoke", "--set", "qualify_max_routes=0"], ["qualify_max_routes", ">= 1"]),
        (["evaluate", "--agent", "agents/rule_based.toml", "--suite", "smoke", "--criteria", "lb"], ["lb1"]),
    ],
)
def test_cli_values_are_checked_before_any_work(
    tmp_path: Path, dataset: Path, args: list[str], needles: list[str]
) -> None:
    extra = {
        "train": ["--data", str(dataset)],
        "render": [],
        "study": ["--no-progress"],
        "evaluate": ["--seeds", "0"],
    }[args[0]]
    out = tmp_path / "out"
    result = cli(*args, *extra, "--out", out)
    refused(result, *needles)
    assert not out.exists()  # refused before anything was written


def test_a_valid_profile_override_passes_the_check() -> None:
    from dtcp_bench.cli import check_overrides, check_profile
    from dtcp_bench.study import StudyProfile, get_profile

    check_profile(get_profile("smoke", {"epochs": 3, "eval_seeds": [0, 1], "lr": 1}))
    # a profile of the wrong type is not built at all (StudyProfile checks its own types) ...
    with pytest.raises(ConfigError, match=r"key 'interpret_stride': expected an integer, got 2\.5"):
        get_profile("smoke", {"interpret_stride": 2.5})
    # ... and the CLI, which checks its --set values first, names its option
    with pytest.raises(ConfigError, match=r"--set interpret_stride': expected an integer, got 2\.5"):
        check_overrides(StudyProfile, {"interpret_stride": 2.5})


def test_data_verify_on_a_missing_folder_is_a_problem_not_a_traceback(tmp_path: Path) -> None:
    result = cli("data", "verify", "--root", tmp_path / "nothing")
    assert result.exit_code == 1 and "no such dataset folder" in result.output
