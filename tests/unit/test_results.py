"""Results files without simulating: the leaderboard summary's status rules, LB's means over the planned
total, the three per-km tables, and the records file's torn lines."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import pytest

from dtcp_bench.errors import ResultsError
from dtcp_bench.evaluate.results import build_summary, read_records, simulation_crashed
from dtcp_bench.evaluate.tables import per_km_frame, render_tables
from dtcp_bench.scoring import INFRACTION_KEYS
from dtcp_bench.scoring.records_file import (
    TORN_SUFFIX,
    parse_records,
    read_record_lines,
    set_torn_tail_aside,
)

MANIFEST = {"seeds": [0], "suite": {"name": "hand", "hash": "h", "n_routes": 4}, "agent": {"name": "a"}}


def record(
    route_id: str,
    *,
    seed: int = 0,
    rc: float = 100.0,
    ip: float = 1.0,
    length: float = 1000.0,
    status: str = "Completed",
    **counts: int,
) -> dict[str, Any]:
    """A finished route record as the evaluator writes it (only the keys the summary reads)."""
    return {
        "route_id": route_id,
        "index": int(route_id[-1]),
        "seed": seed,
        "status": status,
        "scores": {"score_route": rc, "score_penalty": ip, "score_composed": rc * ip},
        "counts": {key: counts.get(key, 0) for key in INFRACTION_KEYS},
        "infractions": {key: ["x"] * counts.get(key, 0) for key in INFRACTION_KEYS},
        "off_pct": 0.0,
        "meta": {"route_length": length, "km_driven": rc / 100 * length / 1000, "odometer_km": 0.0},
    }


# ------------------------------------------------------------------------------------------------------------
# entry_status, eligible, means
# ------------------------------------------------------------------------------------------------------------


def test_sixteen_one_km_routes_with_one_collision_give_lb_16_tcp_0_16_and_1_per_km() -> None:
    manifest = {**MANIFEST, "suite": {**MANIFEST["suite"], "n_routes": 16}}
    recs = [record(f"r{i}", ip=0.6, collisions_vehicle=1) for i in range(16)]
    summary = build_summary(recs, total=16, manifest=manifest)
    g = summary["_checkpoint"]["global_record"]
    assert g["infractions_per_km"]["lb1"]["collisions_vehicle"] == pytest.approx(16.0)
    assert g["infractions_per_km"]["tcp_leaderboard"]["collisions_vehicle"] == pytest.approx(0.16)
    assert g["infractions_per_km"]["per_km"]["collisions_vehicle"] == pytest.approx(1.0)
    assert g["infractions"]["collisions_vehicle"] == pytest.approx(16.0)  # LB's layout holds LB's table
    assert summary["values"][4] == "16.000" and summary["values_variant"] == "lb1"
    assert summary["values_by_variant"]["tcp_leaderboard"][4] == "0.160"
    assert summary["values_by_variant"]["per_km"][4] == "1.000"
    assert summary["per_km_sources"]["lb1"] == "CARLA LB 1.0"
    frame = per_km_frame(summary)
    assert frame.loc["Collisions with vehicles", "CARLA LB 1.0 [lb1]"] == pytest.approx(16.0)
    assert frame.loc["Collisions with vehicles", "TCP's LB copy [tcp_leaderboard]"] == pytest.approx(0.16)
    assert "CARLA LB 1.0 [lb1]" in render_tables(summary)


@pytest.mark.parametrize(
    ("statuses", "entry", "eligible"),
    [
        (["Completed"] * 4, "Finished", True),
        (["Completed", "Completed", "Completed", "Failed"], "Finished", True),  # a plain failure
        (["Completed"] * 3 + ["Failed - Agent got blocked"], "Finished with agent errors", True),
        (["Completed"] * 3 + ["Failed - Agent deviated from the route"], "Finished with agent errors", True),
        (["Completed"] * 3 + ["Failed - Agent timed out"], "Finished with agent errors", True),
        (["Completed"] * 3 + ["Failed - Agent crashed"], "Finished with agent errors", True),
        (["Completed"] * 3, "Finished with missing data", False),
        (["Completed"] * 3 + ["Failed - Simulation crashed"], "Crashed", False),
    ],
)
def test_entry_status_and_eligible_follow_lb(statuses: list[str], entry: str, eligible: bool) -> None:
    recs = [record(f"r{i}", rc=100.0 if s == "Completed" else 40.0, status=s) for i, s in enumerate(statuses)]
    summary = build_summary(recs, total=4, manifest=MANIFEST)
    assert (summary["entry_status"], summary["eligible"]) == (entry, eligible)


def test_a_simulation_crash_is_not_a_result_and_missing_runs_count_as_zero() -> None:
    recs = [
        record("r0", rc=100.0, ip=0.6, collisions_vehicle=1),
        record("r1", rc=50.0, ip=1.0),
        record("r2", rc=0.0, ip=1.0, length=0.0, status="Failed - Simulation crashed"),
    ]
    summary = build_summary(recs, total=4, manifest=MANIFEST)
    assert simulation_crashed(recs[2]) and not simulation_crashed(recs[0])
    assert summary["entry_status"] == "Crashed" and summary["eligible"] is False
    assert [c["route_id"] for c in summary["crashed"]] == ["r2"]
    assert [r["route_id"] for r in summary["_checkpoint"]["records"]] == ["r0", "r1"]
    assert summary["_checkpoint"]["progress"] == [2, 4]
    g = summary["_checkpoint"]["global_record"]
    # LB: sums over the records there are, divided by the 4 planned runs
    assert g["scores"]["score_composed"] == pytest.approx((60.0 + 50.0) / 4)
    assert g["scores"]["score_route"] == pytest.approx(150.0 / 4)
    assert g["scores"]["score_penalty"] == pytest.approx(1.6 / 4)
    mean = 110.0 / 4
    std = math.sqrt(((60.0 - mean) ** 2 + (50.0 - mean) ** 2) / 3)
    assert g["scores_std_dev"]["score_composed"] == pytest.approx(std)
    assert g["n_routes"] == 4 and g["n_records"] == 2
    assert summary["per_seed"]["0"]["scores"]["score_composed"] == pytest.approx(110.0 / 4)
    assert "simulation crash" in render_tables(summary)


def test_per_seed_means_divide_by_the_suite_size() -> None:
    manifest = {**MANIFEST, "seeds": [0, 1], "suite": {**MANIFEST["suite"], "n_routes": 2}}
    recs = [record("r0", seed=0), record("r1", seed=0), record("r0", seed=1, rc=80.0)]
    summary = build_summary(recs, total=4, manifest=manifest)
    assert summary["per_seed"]["0"]["scores"]["score_route"] == pytest.approx(100.0)
    assert summary["per_seed"]["1"]["scores"]["score_route"] == pytest.approx(40.0)  # 80 / 2 routes
    assert summary["entry_status"] == "Finished with missing data"


def test_an_old_summary_without_the_lb1_table_gets_it_from_its_records() -> None:
    summary = build_summary([record("r0", ip=0.6, collisions_vehicle=1)], total=1, manifest=MANIFEST)
    del summary["_checkpoint"]["global_record"]["infractions_per_km"]["lb1"]
    assert per_km_frame(summary).loc["Collisions with vehicles", "CARLA LB 1.0 [lb1]"] == pytest.approx(1.0)


# ------------------------------------------------------------------------------------------------------------
# records.jsonl: strict lines, torn last lines
# ------------------------------------------------------------------------------------------------------------


def _lines(*recs: dict[str, Any]) -> bytes:
    return b"".join(json.dumps(r, sort_keys=True).encode() + b"\n" for r in recs)


def test_a_torn_last_line_is_skipped_and_others_are_refused_by_line(tmp_path: Path) -> None:
    a, b = record("r0"), record("r1")
    whole = _lines(a, b)
    torn = whole + _lines(record("r2"))[:30]
    lines = parse_records(torn, "records.jsonl")
    assert [rec["route_id"] for _, rec in lines.records] == ["r0", "r1"] and lines.torn == 3
    with pytest.raises(
        ResultsError, match=r"records\.jsonl: key 'line 2': expected one JSON object per line"
    ):
        parse_records(_lines(a) + b"garbage\n" + _lines(b), "records.jsonl")
    with pytest.raises(
        ResultsError, match=r"key 'line 2': expected a record: a JSON object.*got 'list \[1, 2\]'"
    ):
        parse_records(_lines(a) + b"[1, 2]\n", "records.jsonl")
    bad_seed = {**b, "seed": "one"}
    with pytest.raises(ResultsError, match=r"key 'line 2: seed': expected an evaluation seed.*got 'one'"):
        parse_records(_lines(a, bad_seed), "records.jsonl")
    with pytest.raises(ResultsError, match=r"key 'line 1: route_id'.*got 'missing'"):
        parse_records(_lines({"seed": 0, "status": "Started"}), "records.jsonl")
    assert parse_records(_lines(a) + b"\xff\xfe torn", "r").torn == 2  # undecodable bytes: torn too


def test_a_record_appended_onto_a_torn_line_is_read_back(tmp_path: Path) -> None:
    a, b, c = record("r0"), record("r1"), record("r2")
    damaged = _lines(a) + _lines(b)[:-25] + _lines(c)  # a resume of the old code wrote c onto the torn b
    lines = parse_records(damaged, "records.jsonl")
    assert [rec["route_id"] for _, rec in lines.records] == ["r0", "r2"] and lines.recovered == [2]


def test_setting_a_torn_tail_aside_keeps_every_whole_line(tmp_path: Path) -> None:
    path = tmp_path / "records.jsonl"
    whole = _lines(record("r0"), record("r1"))
    path.write_bytes(whole + b'{"route_id": "r2", "se')
    assert set_torn_tail_aside(path) == '{"route_id": "r2", "se'
    assert path.read_bytes() == whole
    assert (tmp_path / f"records.jsonl{TORN_SUFFIX}").read_bytes() == b'{"route_id": "r2", "se\n'
    assert set_torn_tail_aside(path) is None and path.read_bytes() == whole  # nothing torn now
    path.write_bytes(whole.rstrip(b"\n"))  # a whole line that lost only its newline is completed
    assert set_torn_tail_aside(path) is None and path.read_bytes() == whole
    assert [k for k in read_records(path)] == [("r0", 0), ("r1", 0)]
    assert read_record_lines(tmp_path / "absent.jsonl").records == []


def test_setting_aside_a_torn_head_keeps_the_record_written_after_it(tmp_path: Path) -> None:
    path = tmp_path / "records.jsonl"
    head = _lines(record("r1"))[:40]
    path.write_bytes(_lines(record("r0")) + head + _lines(record("r2")))
    assert set_torn_tail_aside(path) == head.decode()
    assert path.read_bytes() == _lines(record("r0"), record("r2"))
    assert (tmp_path / f"records.jsonl{TORN_SUFFIX}").read_bytes() == head + b"\n"
