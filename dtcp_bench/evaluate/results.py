"""Result files of an evaluation run: the JSON-lines records, the run manifest and the leaderboard summary.

``out_dir/records.jsonl``: one line with ``"status": "Started"`` before each (route, seed) run and one full
record after it, so a crash still leaves a trace; the last line of a (route_id, seed) wins.
``out_dir/manifest.json``: what the run is (agent and suite hashes, resolved env config and its hash,
criteria table, versions); ``--resume`` only continues a run whose hashes all match.
``out_dir/summary.json``: the leaderboard 1.0 checkpoint layout (protocol.md §1.12) plus our provenance.

Everything nondeterministic (wall-clock durations, timestamps) lives under the ``"wallclock"`` key of a record
or the summary, so two runs can be compared with :func:`strip_nondeterministic`.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from dtcp_bench.fileio import atomic_write_text
from dtcp_bench.provenance import dumps
from dtcp_bench.scoring import (
    GLOBAL_LABELS,
    INFRACTION_KEYS,
    PER_KM_SOURCES,
    PER_KM_VARIANTS,
    aggregate,
    criteria_table_dict,
)
from dtcp_bench.scoring.criteria import DEFAULT_CRITERIA, Criteria
from dtcp_bench.scoring.records_file import latest_records, read_record_lines
from dtcp_bench.scoring.scores import FAILURE_SIMULATION_CRASHED, STATUS_COMPLETED

RECORDS_FILE = "records.jsonl"
MANIFEST_FILE = "manifest.json"
SUMMARY_FILE = "summary.json"
TABLES_FILE = "tables.txt"
VIDEOS_DIR = "videos"
STATUS_STARTED = "Started"
NONDETERMINISTIC_KEYS: tuple[str, ...] = ("wallclock",)
VALUES_VARIANT = "lb1"  # the per-km variant behind the leaderboard-style ``values`` list: LB 1.0's own
RESULTS_FORMAT = "dtcp-eval-v1"

# Episode seeds: a documented function of (route index, evaluation seed), so any record can be re-run alone.
EPISODE_SEED_STRIDE = 10_007  # a prime above any suite's route count


def episode_seed(route_index: int, seed: int) -> int:
    """The env seed of route ``route_index`` (0-based position in the suite) under evaluation ``seed``.

    ``seed * 10_007 + route_index``: distinct for every (route, seed) of suites with fewer than 10 007 routes,
    and the same route under the same evaluation seed always replays the same episode.
    """
    if not 0 <= route_index < EPISODE_SEED_STRIDE:
        raise ValueError(f"route index {route_index} outside [0, {EPISODE_SEED_STRIDE})")
    if seed < 0:
        raise ValueError(f"evaluation seeds are non-negative, got {seed}")
    return int(seed) * EPISODE_SEED_STRIDE + int(route_index)


EPISODE_SEED_RULE = (
    f"episode_seed = eval_seed * {EPISODE_SEED_STRIDE} + route_index (0-based position in suite)"
)


def append_jsonl(path: Path, obj: Mapping[str, Any]) -> None:
    """Append one JSON line with a single O_APPEND write, so parallel workers never interleave lines."""
    data = (dumps(dict(obj)) + "\n").encode()
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    try:
        os.write(fd, data)
    finally:
        os.close(fd)


def record_key(record: Mapping[str, Any]) -> tuple[str, int]:
    return (str(record["route_id"]), int(record["seed"]))


def read_records(path: Path) -> dict[tuple[str, int], dict[str, Any]]:
    """Latest line per (route_id, seed) in a records file; a torn last line (a crash mid-write) is skipped.

    Any other line that is not a record is refused (:class:`~dtcp_bench.errors.ResultsError` naming the
    line), so a damaged file is never resumed or scored silently.
    """
    return latest_records(read_record_lines(path))


def finished_records(path: Path) -> dict[tuple[str, int], dict[str, Any]]:
    """Records whose run finished (the latest line is not the "Started" marker)."""
    return {k: r for k, r in read_records(path).items() if r.get("status") != STATUS_STARTED}


def strip_nondeterministic(record: Mapping[str, Any]) -> dict[str, Any]:
    """A copy without the wall-clock fields, for comparing two runs."""
    return {k: v for k, v in record.items() if k not in NONDETERMINISTIC_KEYS}


def write_json(path: Path, obj: Any) -> None:
    atomic_write_text(path, dumps(obj, indent=2) + "\n")


# ------------------------------------------------------------------------------------------------------------
# Summary (leaderboard checkpoint layout)
# ------------------------------------------------------------------------------------------------------------


def _fmt(value: float) -> str:
    return "NaN" if not math.isfinite(value) else f"{value:.3f}"


def _values(global_dict: Mapping[str, Any], variant: str) -> list[str]:
    scores = global_dict["scores"]
    per_km = global_dict["infractions_per_km"][variant]
    head = [scores["score_composed"], scores["score_route"], scores["score_penalty"]]
    return [_fmt(float(v)) for v in head] + [_fmt(float(per_km[k])) for k in INFRACTION_KEYS]


# entry_status values, as LB 1.0's evaluator writes them
ENTRY_FINISHED = "Finished"
ENTRY_AGENT_ERRORS = "Finished with agent errors"
ENTRY_MISSING_DATA = "Finished with missing data"
ENTRY_CRASHED = "Crashed"


def simulation_crashed(record: Mapping[str, Any]) -> bool:
    """The run ended because the simulation failed: LB stops there and re-runs the route on resume, so the
    record is not a result (it is kept in ``records.jsonl`` as a trace and listed in the summary)."""
    return FAILURE_SIMULATION_CRASHED in str(record.get("status", ""))


def entry_status(records: Sequence[Mapping[str, Any]], total: int, crashed: int = 0) -> tuple[str, bool]:
    """LB 1.0's ``entry_status`` and ``eligible`` for ``records`` (results) out of ``total`` planned runs.

    ``crashed`` route runs ended in a simulation crash: LB's evaluator then writes "Crashed" and stops, so the
    entry is not eligible until a resume re-runs them. Otherwise, as ``save_global_record``: missing runs give
    "Finished with missing data" (not eligible); any route status naming the agent ("Agent crashed", "Agent
    got blocked", "Agent deviated from the route", "Agent timed out", "Agent couldn't be set up") gives
    "Finished with agent errors", which LB still counts as eligible.
    """
    if crashed:
        return ENTRY_CRASHED, False
    if len(records) < total:
        return ENTRY_MISSING_DATA, False
    if any("Agent" in str(r["status"]) for r in records):
        return ENTRY_AGENT_ERRORS, True
    return ENTRY_FINISHED, True


def _per_seed(records: Sequence[Mapping[str, Any]], seeds: Sequence[int], n_routes: int) -> dict[str, Any]:
    """The global scores of each evaluation seed's pass over the suite (the paper's 'runs'), each mean over
    the suite's ``n_routes`` (LB: missing runs count as 0)."""
    by_seed: dict[int, list[Mapping[str, Any]]] = {int(s): [] for s in seeds}
    for r in records:
        by_seed.setdefault(int(r["seed"]), []).append(r)
    out = {}
    for seed in sorted(by_seed):
        if not by_seed[seed]:
            continue
        g = aggregate(by_seed[seed], total_routes=max(n_routes, len(by_seed[seed])))
        out[str(seed)] = {
            "n_routes": g.n_routes,
            "n_records": g.n_records,
            "scores": {"score_composed": g.ds, "score_route": g.rc, "score_penalty": g.ip},
            "infractions_per_km": g.infractions_per_km,
            "km_driven": g.km_driven,
        }
    return out


def build_summary(
    records: Sequence[Mapping[str, Any]],
    *,
    total: int,
    manifest: Mapping[str, Any],
    criteria: Criteria = DEFAULT_CRITERIA,
) -> dict[str, Any]:
    """The leaderboard-style summary of finished records (in grid order) out of ``total`` planned runs.

    As LB 1.0: the means divide by ``total`` (a missing run counts as 0), ``values`` hold LB's own per-km
    table, and records ended by a simulation crash are not results: they are listed under ``crashed`` and
    make the entry "Crashed" (``evaluate --resume`` re-runs them).
    """
    crashed = [r for r in records if simulation_crashed(r)]
    recs = [r for r in records if not simulation_crashed(r)]
    summary: dict[str, Any] = {"format": RESULTS_FORMAT}
    if recs:
        g = aggregate(recs, total_routes=max(total, len(recs))).to_dict()
        g["infractions"] = dict(g["infractions_per_km"][VALUES_VARIANT])  # LB: per-km floats per key
        g["meta"]["duration_game"] = sum(float(r["meta"].get("duration_game", 0.0)) for r in recs)
        g["meta"]["total_steps"] = sum(int(r["meta"].get("total_steps", 0)) for r in recs)
        values = _values(g, VALUES_VARIANT)
        values_by_variant = {v: _values(g, v) for v in PER_KM_VARIANTS}
    else:
        g, values, values_by_variant = {}, [], {}
    seeds = [int(s) for s in manifest.get("seeds", [])] or sorted({int(r["seed"]) for r in recs})
    n_routes = int((manifest.get("suite") or {}).get("n_routes") or (total // max(len(seeds), 1)))
    summary["_checkpoint"] = {"progress": [len(recs), total], "records": list(recs), "global_record": g}
    summary["entry_status"], summary["eligible"] = entry_status(recs, total, len(crashed))
    summary["crashed"] = [
        {"route_id": r["route_id"], "seed": r["seed"], "index": r.get("index"), "failure": r.get("failure")}
        for r in crashed
    ]
    summary["sensors"] = ["camera_rgb", "speed", "command", "target_point"]
    summary["labels"] = list(GLOBAL_LABELS)
    summary["values"] = values
    summary["values_variant"] = VALUES_VARIANT
    summary["values_by_variant"] = values_by_variant
    summary["per_km_variants"] = dict(PER_KM_VARIANTS)
    summary["per_km_sources"] = dict(PER_KM_SOURCES)
    summary["per_seed"] = _per_seed(recs, seeds, n_routes) if recs else {}
    summary["n_completed"] = sum(1 for r in recs if r["status"] == STATUS_COMPLETED)
    summary["criteria"] = criteria_table_dict(criteria)
    summary["criteria_version"] = criteria.version
    for key in (
        "agent",
        "suite",
        "env_config_hash",
        "seeds",
        "episode_seed_rule",
        "versions",
        "machine",
        "tags",
    ):
        if key in manifest:
            summary[key] = manifest[key]
    return summary


def global_means(records: Iterable[Mapping[str, Any]]) -> dict[str, float]:
    """DS, RC, IP means over records (a convenience for tests and tables)."""
    g = aggregate(list(records))
    return {"ds": g.ds, "rc": g.rc, "ip": g.ip}
