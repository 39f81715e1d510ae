"""The study: profiles and overrides, the resume ledger, and the smoke study end to end."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from dtcp_bench.errors import ConfigError, UnknownNameError
from dtcp_bench.study import Ledger, StudyError, _step, get_profile, parse_overrides, run_study


def test_profiles_and_overrides() -> None:
    quick = get_profile("quick")
    assert quick.train_seeds == (0, 1, 2, 3, 4) and quick.methods == ("tcp", "dtcp")
    assert len(quick.runs()) == 10
    changed = get_profile("quick", parse_overrides(["epochs=5", "train_seeds=[0,1]", "eval_suite=lav"]))
    assert changed.epochs == 5 and changed.train_seeds == (0, 1) and changed.eval_suite == "lav"
    sweep = get_profile("smoke", {"diversity_weights": [5e-1, 5e-6]})
    names = [r[0] for r in sweep.runs()]
    assert "dtcp_l0.5_s0" in names and "dtcp_l5e-06_s1" in names
    assert dict((r[0], r[3]) for r in sweep.runs())["dtcp_l0.5_s0"] == 0.5
    with pytest.raises(UnknownNameError):
        get_profile("huge")
    with pytest.raises(ConfigError, match="epoch"):
        get_profile("quick", {"epoch": 3})
    with pytest.raises(ConfigError, match="methods"):
        get_profile("quick", {"methods": ["tcp", "lav"]})
    with pytest.raises(ConfigError, match="--set"):
        parse_overrides(["epochs"])
    # the same parser reads `evaluate --tag`: numbers stay numbers, names stay strings
    assert parse_overrides(["method=dtcp", "train_seed=3"], "--tag") == {"method": "dtcp", "train_seed": 3}
    with pytest.raises(ConfigError, match="--tag"):
        parse_overrides(["=3"], "--tag")


def test_ledger_skips_done_steps_and_refuses_another_profile(tmp_path: Path) -> None:
    profile = get_profile("smoke")
    ledger = Ledger(tmp_path, profile)
    calls: list[int] = []

    def work() -> dict[str, int]:
        calls.append(1)
        return {"n": len(calls)}

    assert _step(ledger, "collect", ["a"], work, echo=lambda _: None) == {"n": 1}
    assert _step(ledger, "collect", ["a"], work, echo=lambda _: None) == {"n": 1}  # skipped
    assert _step(Ledger(tmp_path, profile), "collect", ["a"], work, echo=lambda _: None) == {"n": 1}
    assert _step(ledger, "collect", ["b"], work, echo=lambda _: None) == {"n": 2}  # inputs changed: rerun
    assert len(calls) == 2
    with pytest.raises(StudyError, match="another profile"):
        Ledger(tmp_path, get_profile("smoke", {"epochs": 9}))
    # its text and worker count do not change results: the same study resumes, its steps still done
    same = Ledger(tmp_path, get_profile("smoke", {"workers": 1, "description": "edited"}))
    assert same.done("collect", ["b"]) is not None and same.data["profile"]["workers"] == 1
    # a ledger written before a profile field existed: that field counts as its default
    stored = json.loads((tmp_path / "study.json").read_text())
    del stored["profile"]["select_every_epochs"]
    (tmp_path / "study.json").write_text(json.dumps(stored))
    assert Ledger(tmp_path, profile).done("collect", ["b"]) is not None
    with pytest.raises(StudyError, match="another profile"):  # unless the profile now sets another value
        Ledger(tmp_path, get_profile("smoke", {"select_every_epochs": 1}))
    # a study from before interpret_all_seeds resumes with either value (only the interpretation uses it)
    del stored["profile"]["interpret_all_seeds"]
    (tmp_path / "study.json").write_text(json.dumps(stored))
    for value in (False, True):
        assert Ledger(tmp_path, get_profile("smoke", {"interpret_all_seeds": value})).done("collect", ["b"])


@pytest.mark.slow
def test_smoke_study_end_to_end_and_resume(tmp_path: Path) -> None:
    out = tmp_path / "study"
    ledger = run_study(get_profile("smoke"), out, progress=False, echo=lambda _: None)
    steps = ledger["steps"]
    assert set(steps) == {
        "qualify",
        "collect",
        "train",
        "select",
        "evaluate",
        "curve",
        "interpret",
        "report",
    }
    assert all(s["status"] == "done" for s in steps.values())
    assert all(s["machine"]["cpu"] and s["machine"]["cores"] >= 1 for s in steps.values())  # beside wall_s
    # separate seeds, recorded
    assert ledger["seeds"] == {"collect": 0, "train": [0, 1], "select": [0], "eval": [0]}
    runs = ["tcp_s0", "tcp_s1", "dtcp_s0", "dtcp_s1"]
    for run in runs:
        selection = json.loads((out / "train" / run / "selection.json").read_text())
        assert len(selection["candidates"]) == 2 and selection["selected"].startswith("epoch_")
        assert (out / "agents" / f"{run}.toml").exists()
        manifest = json.loads((out / "eval" / run / "manifest.json").read_text())
        assert manifest["tags"]["method"] == run.split("_")[0]
        assert manifest["tags"]["train_seed"] == int(run[-1])
    # the blind ablation of seed 0 of each method, and the learning curve of tcp_s0 (one point per epoch)
    for method in ("tcp", "dtcp"):
        manifest = json.loads((out / "eval" / f"{method}_s0_blind" / "manifest.json").read_text())
        assert manifest["tags"]["method"] == f"{method}_blind" and manifest["tags"]["train_seed"] == 0
    points = steps["curve"]["outputs"]["points"]
    assert sorted(points) == ["epoch_001", "epoch_002"]
    # the point of the selected checkpoint is evaluate's drive of it, not a second one
    selected = json.loads((out / "train" / "tcp_s0" / "selection.json").read_text())["selected"]
    reused = points[selected.removesuffix(".pt")]
    assert reused["reused"] and reused["results"] == str(out / "eval" / "tcp_s0")
    assert reused["global_ds"] == steps["evaluate"]["outputs"]["tcp_s0"]["global_ds"]
    other = next(p for name, p in points.items() if name != selected.removesuffix(".pt"))
    assert "reused" not in other and (out / "curve" / other["results"].rsplit("/", 1)[-1]).is_dir()
    assert not (out / "curve" / selected.removesuffix(".pt")).exists()
    assert json.loads((out / "data" / "manifest.json").read_text())["provenance"]["perturb"]["rate"] == 0.2
    report = out / "report" / "report.md"
    text = report.read_text()
    assert "TCP" in text and "DTCP" in text and "erdict" in text
    for section in (
        "Camera ablation",
        "Open-loop metrics",
        "Learning curve (tcp_s0)",
        "differs from the paper",
    ):
        assert section in text, section
    assert (out / "report" / "figures" / "learning_curve.png").exists()
    interpreted = json.loads((out / "interpret" / "interpret.json").read_text())
    # every training seed's student is interpreted, and the methods are compared with the seeds as units
    assert [a["name"] for a in interpreted["agents"]] == ["tcp_s0", "tcp_s1", "dtcp_s0", "dtcp_s1"]
    assert {"mean tcp", "mean dtcp", "dtcp − tcp"} <= set(interpreted["methods"][0])
    assert "Over training seeds" in text
    # a second run finds everything done and redoes nothing
    again = run_study(get_profile("smoke"), out, progress=False, echo=lambda _: None)
    assert {k: v["wall_s"] for k, v in again["steps"].items()} == {k: v["wall_s"] for k, v in steps.items()}


@pytest.mark.slow
def test_smoke_study_distils_roach_with_every_tcp_loss(tmp_path: Path) -> None:
    """The paper's recipe end to end at the smoke budget: Roach's latent, value and Beta distribution are
    collected, every TCP loss trains, and the report has both expert rows and says whom students copied."""
    overrides = {
        "expert": "agents/roach.toml",
        "expert_rows": ["agents/rule_based.toml", "agents/roach.toml"],
        "train_seeds": [0],
        "blind_seeds": 0,
        "curve_every_epochs": 0,
        "interpret": False,
    }
    out = tmp_path / "roach"
    ledger = run_study(get_profile("smoke", overrides), out, progress=False, echo=lambda _: None)
    assert all(s["status"] == "done" for s in ledger["steps"].values())
    for run in ("tcp_s0", "dtcp_s0"):
        first = json.loads((out / "train" / run / "metrics.jsonl").read_text().splitlines()[0])
        terms = set(first["train"])
        every = {"action", "future_action", "feature", "future_feature", "value", "speed", "waypoints"}
        assert every <= terms
        assert ("diversity" in terms) == (run == "dtcp_s0")
        manifest = json.loads((out / "eval" / run / "manifest.json").read_text())
        assert manifest["tags"]["demonstrator"] == "roach"
    table1 = (out / "report" / "report.md").read_text().split("## Table 1")[1].split("## Table 2")[0]
    assert "| Rule-based expert |" in table1 and "| Roach expert |" in table1
    assert "Learned from" in table1 and "| roach |" in table1
