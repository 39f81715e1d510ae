"""The study's expert qualification: when a stored verdict is reused, and how it is judged."""

from __future__ import annotations

import json
from pathlib import Path

import pytest


def _stored_verdict(out: Path, ds: float, heldout: dict | None) -> None:
    from dtcp_bench.rollout.agent_spec import load_agent_spec
    from dtcp_bench.study import STUDY_VERDICT, get_profile

    spec = load_agent_spec(get_profile("quick").expert)
    verdict = {
        "ready": False,  # what the run that wrote it decided: not what a reuse must go by
        "global_ds": ds,
        "threshold_ds": 95.0,
        "suite": "train",
        "max_routes": None,
        "agent": spec.identity(),
        "heldout": heldout,
        "message": "refused",
    }
    (out / "qualify").mkdir(parents=True)
    (out / "qualify" / STUDY_VERDICT).write_text(json.dumps(verdict))


@pytest.mark.parametrize(
    ("overrides", "heldout", "ready"),
    [
        ({"qualify_heldout_suite": None}, {"suite": "select", "threshold_ds": 80.0, "global_ds": 50.0}, True),
        ({}, {"suite": "select", "threshold_ds": 90.0, "global_ds": 85.0}, True),  # refused at 90, fine at 80
        ({}, {"suite": "select", "threshold_ds": 80.0, "global_ds": 50.0}, False),
    ],
)
def test_a_stored_verdict_is_judged_by_its_scores_against_this_profile(
    tmp_path: Path, overrides: dict, heldout: dict, ready: bool
) -> None:
    """A reused verdict counts its measured DS against today's thresholds, not the flag it was written
    with."""
    from dtcp_bench.study import StudyError, get_profile, qualify_expert
    from dtcp_bench.world.suite import load_suite, suite_hash

    select_hash = suite_hash(load_suite("select"))
    _stored_verdict(tmp_path, 90.0, {**heldout, "suite_hash": select_hash})
    profile = get_profile("quick", overrides)
    if ready:
        assert qualify_expert(profile, tmp_path) == {
            "ready": True,
            "global_ds": 90.0,
            "source": str(tmp_path / "qualify" / "qualification.json"),
            "reused": True,
        }
    else:
        with pytest.raises(StudyError, match=r"50\.0 on select \(needs 80\)"):
            qualify_expert(profile, tmp_path)


def test_a_stored_held_out_verdict_on_another_version_of_the_suite_is_not_reused() -> None:
    from dtcp_bench.study import _judge_stored_verdict, get_profile
    from dtcp_bench.world.suite import load_suite, suite_hash

    profile = get_profile("quick")
    verdict = {
        "global_ds": 90.0,
        "suite": "train",
        "max_routes": None,
        "agent": {"spec_hash": "h"},
        "heldout": {"suite": "select", "global_ds": 85.0},  # measured before the hash was recorded
    }
    assert _judge_stored_verdict(verdict, "h", profile) is None
    verdict["heldout"]["suite_hash"] = "0" * 64  # select.toml since changed (its routes reordered)
    assert _judge_stored_verdict(verdict, "h", profile) is None
    verdict["heldout"]["suite_hash"] = suite_hash(load_suite("select"))
    assert _judge_stored_verdict(verdict, "h", profile) == (
        True,
        90.0,
        "global DS 90.0 on train (needs 80), 85.0 on select (needs 80)",
    )
    verdict["suite_hash"] = "0" * 64  # the main suite's hash, when recorded, must match too
    assert _judge_stored_verdict(verdict, "h", profile) is None


def test_a_ledger_from_before_the_held_out_gate_is_a_study_without_it() -> None:
    from dtcp_bench.study import _identity_hash, get_profile

    without = get_profile("quick", {"qualify_heldout_suite": None}).to_dict()
    old = {k: v for k, v in without.items() if k != "qualify_heldout_suite"}
    assert _identity_hash(old) == _identity_hash(without)
    assert _identity_hash(old) != _identity_hash(get_profile("quick").to_dict())
