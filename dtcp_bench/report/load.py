"""Read evaluation results folders (``manifest.json`` + ``records.jsonl``) into one tidy frame.

One row per (method, train seed, evaluation seed, suite, route). Only results files are read: nothing is
simulated or re-scored. Reads the files directly rather than through :mod:`dtcp_bench.evaluate`, whose package
imports the runner; the record layout is the one :mod:`dtcp_bench.evaluate.results` documents.
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import pandas as pd

from dtcp_bench.errors import ResultsError
from dtcp_bench.scoring import INFRACTION_KEYS
from dtcp_bench.scoring.records_file import parse_records
from dtcp_bench.scoring.scores import FAILURE_SIMULATION_CRASHED

log = logging.getLogger(__name__)

MANIFEST_FILE = "manifest.json"  # as dtcp_bench.evaluate.results
RECORDS_FILE = "records.jsonl"
STATUS_STARTED = "Started"  # the marker line written before a route runs

# Column order of the tidy frame (the nine infraction count columns follow).
KEY_COLUMNS: tuple[str, ...] = ("method", "train_seed", "eval_seed", "suite", "route_id")
COLUMNS: tuple[str, ...] = (
    *KEY_COLUMNS,
    "route_index",
    "agent",
    "role",
    "demonstrator",  # the expert a student learned from (its manifest's tags), "" when not recorded
    "town",
    "weather",
    "ds",  # driving score [0, 100]
    "rc",  # route completion [%]
    "ip",  # infraction penalty [0, 1]
    "km",  # route-progress km (meta.km_driven), the per-km denominator
    "off_pct",  # [%] of the completed route driven outside route lanes
    "status",
    "failed",  # the agent or the simulation raised (record["failure"] is set)
    "folder",
    *INFRACTION_KEYS,
)


class ReportError(ResultsError):
    """A results folder cannot be reported: a file is missing or malformed, or two folders overlap."""


@dataclass(frozen=True)
class RunInfo:
    """One results folder: who drove (method, training seed), on what (suite, seeds) and how much finished."""

    folder: str
    method: str
    agent: str
    role: str  # "student" or "expert"
    train_seed: int | None
    suite: str
    suite_hash: str | None
    eval_seeds: tuple[int, ...]
    n_routes: int  # routes in the evaluated suite (manifest), or those seen when the manifest lacks it
    n_finished: int
    demonstrator: str = ""  # the expert a student learned from (tags.demonstrator); "" when not recorded

    @property
    def n_expected(self) -> int:
        return self.n_routes * len(self.eval_seeds)

    @property
    def complete(self) -> bool:
        return self.n_finished >= self.n_expected

    def to_dict(self) -> dict[str, Any]:
        return {
            "folder": self.folder,
            "method": self.method,
            "agent": self.agent,
            "role": self.role,
            "train_seed": self.train_seed,
            "suite": self.suite,
            "suite_hash": self.suite_hash,
            "eval_seeds": list(self.eval_seeds),
            "n_routes": self.n_routes,
            "n_finished": self.n_finished,
            "n_expected": self.n_expected,
            "demonstrator": self.demonstrator,
            "complete": self.complete,
        }


class Results(NamedTuple):
    """The tidy frame (see :data:`COLUMNS`) and what each folder held."""

    frame: pd.DataFrame
    runs: tuple[RunInfo, ...]


# ------------------------------------------------------------------------------------------------------------
# Reading one folder
# ------------------------------------------------------------------------------------------------------------


def _get(obj: Mapping[str, Any], dotted: str, file: Path, expected: str, where: str = "") -> Any:
    """``obj["a"]["b"]`` for ``dotted="a.b"``, or a ReportError naming the file and key."""
    cur: Any = obj
    for part in dotted.split("."):
        if not isinstance(cur, Mapping) or part not in cur:
            raise ReportError(file, f"{where}{dotted}", expected, "missing")
        cur = cur[part]
    return cur


def _number(value: Any, file: Path, key: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(float(value)):
        raise ReportError(file, key, "a finite number", value)
    return float(value)


def _integer(value: Any, file: Path, key: str, expected: str = "an integer") -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ReportError(file, key, expected, value)
    return int(value)


def _read_manifest(folder: Path) -> dict[str, Any]:
    path = folder / MANIFEST_FILE
    if not path.is_file():
        raise ReportError(
            path, MANIFEST_FILE, "a results folder written by `dtcp-bench evaluate`", "no such file"
        )
    try:
        manifest = json.loads(path.read_bytes().decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ReportError(path, MANIFEST_FILE, "valid JSON (UTF-8)", f"parse error: {exc}") from None
    if not isinstance(manifest, dict):
        raise ReportError(path, MANIFEST_FILE, "a JSON object", type(manifest).__name__)
    return manifest


def _read_lines(path: Path) -> list[tuple[int, dict[str, Any]]]:
    """Every record line with its line number; a torn *last* line (a crash mid-write) is skipped with a
    warning, and a line a resume continued after a torn write is read as the record after it; any other line
    that is not a record is refused (:mod:`dtcp_bench.scoring.records_file`)."""
    if not path.is_file():
        raise ReportError(
            path, RECORDS_FILE, "the JSON-lines records of `dtcp-bench evaluate`", "no such file"
        )
    try:
        return parse_records(path.read_bytes(), path).records
    except ResultsError as exc:
        raise ReportError(exc.file, exc.key, exc.expected, exc.got, exc.hint) from None


def _train_seed(tags: Mapping[str, Any], path: Path) -> int | None:
    value = tags.get("train_seed")
    if value is None:
        return None
    try:
        return int(value)
    except (TypeError, ValueError):
        raise ReportError(path, "tags.train_seed", "an integer", value) from None


def _row(
    rec: dict[str, Any],
    lineno: int,
    rpath: Path,
    folder: Path,
    method: str,
    train_seed: int | None,
    suite: str,
    agent: str,
    role: str,
    demonstrator: str = "",
) -> dict[str, Any]:
    """One tidy row of a finished record, every field checked: a malformed one names its line and key."""
    route_id, seed = str(rec["route_id"]), int(rec["seed"])
    where = f"record {lineno} ({route_id}, seed {seed}): "

    def field(key: str, expected: str) -> Any:
        return _get(rec, key, rpath, expected, where=where)

    counts = field("counts", "the infraction counts")
    if not isinstance(counts, dict):
        raise ReportError(rpath, where + "counts", "a JSON object of infraction key -> count", counts)
    route = rec.get("route") or {}
    if not isinstance(route, dict):
        raise ReportError(rpath, where + "route", "a JSON object (town, weather)", route)
    index = rec.get("index", -1)
    off_pct = rec.get("off_pct", 0.0)
    row: dict[str, Any] = {
        "method": method,
        "train_seed": train_seed,
        "eval_seed": seed,
        "suite": suite,
        "route_id": route_id,
        "route_index": _integer(index, rpath, where + "index"),
        "agent": agent,
        "role": role,
        "demonstrator": demonstrator,
        "town": str(route.get("town", "")),
        "weather": str(route.get("weather", "")),
        "ds": _number(field("scores.score_composed", "DS"), rpath, where + "scores.score_composed"),
        "rc": _number(field("scores.score_route", "RC"), rpath, where + "scores.score_route"),
        "ip": _number(field("scores.score_penalty", "IP"), rpath, where + "scores.score_penalty"),
        "km": _number(field("meta.km_driven", "km driven"), rpath, where + "meta.km_driven"),
        "off_pct": 0.0 if off_pct is None else _number(off_pct, rpath, where + "off_pct"),
        "status": str(rec["status"]),
        "failed": rec.get("failure") is not None,
        "folder": str(folder),
    }
    for key in INFRACTION_KEYS:
        row[key] = _integer(counts.get(key, 0), rpath, f"{where}counts.{key}", "an integer count >= 0")
        if row[key] < 0:
            raise ReportError(rpath, f"{where}counts.{key}", "an integer count >= 0", row[key])
    return row


def read_run(folder: str | Path) -> tuple[RunInfo, list[dict[str, Any]]]:
    """One results folder: its :class:`RunInfo` and one tidy row (a dict of :data:`COLUMNS`) per finished run.

    The last line of a (route_id, seed) wins, as in :func:`dtcp_bench.evaluate.results.read_records`; a
    route whose last line is the "Started" marker did not finish and is left out (and counted missing).
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise ReportError(
            folder, "RESULTS", "a results folder (manifest.json + records.jsonl)", "no such folder"
        )
    manifest = _read_manifest(folder)
    mpath = folder / MANIFEST_FILE
    agent = str(_get(manifest, "agent.name", mpath, "the agent's name"))
    suite = str(_get(manifest, "suite.name", mpath, "the suite's name"))
    seeds_raw = _get(manifest, "seeds", mpath, "the list of evaluation seeds")
    if not isinstance(seeds_raw, list) or not all(
        isinstance(s, int) and not isinstance(s, bool) for s in seeds_raw
    ):
        raise ReportError(mpath, "seeds", "a list of integers", seeds_raw)
    tags = manifest.get("tags") or {}
    if not isinstance(tags, dict):
        raise ReportError(mpath, "tags", "a JSON object (method, train_seed, role)", tags)
    method = str(tags.get("method") or agent)
    train_seed = _train_seed(tags, mpath)
    role = str(tags.get("role") or ("expert" if train_seed is None else "student"))
    demonstrator = str(tags.get("demonstrator") or "")

    rpath = folder / RECORDS_FILE
    latest: dict[tuple[str, int], tuple[int, dict[str, Any]]] = {}
    for lineno, rec in _read_lines(rpath):
        latest[(str(rec["route_id"]), int(rec["seed"]))] = (lineno, rec)
    rows: list[dict[str, Any]] = []
    for (route_id, seed), (lineno, rec) in latest.items():
        if rec["status"] == STATUS_STARTED:
            continue
        if FAILURE_SIMULATION_CRASHED in rec["status"]:  # LB: not a result; `evaluate --resume` re-runs it
            log.warning("%s: %s seed %d ended in a simulation crash; counted missing", folder, route_id, seed)
            continue
        rows.append(_row(rec, lineno, rpath, folder, method, train_seed, suite, agent, role, demonstrator))

    suite_info = manifest.get("suite")
    if not isinstance(suite_info, dict):
        raise ReportError(mpath, "suite", "a JSON object (name, hash, n_routes)", suite_info)
    n_routes_raw = suite_info.get("n_routes")
    if n_routes_raw is not None:
        _integer(n_routes_raw, mpath, "suite.n_routes", "an integer >= 1")
    n_routes = int(n_routes_raw) if isinstance(n_routes_raw, int) else len({r["route_id"] for r in rows})
    info = RunInfo(
        folder=str(folder),
        method=method,
        agent=agent,
        role=role,
        train_seed=train_seed,
        suite=suite,
        suite_hash=suite_info.get("hash"),
        eval_seeds=tuple(int(s) for s in seeds_raw),
        n_routes=n_routes,
        n_finished=len(rows),
        demonstrator=demonstrator,
    )
    if not info.complete:
        log.warning(
            "%s: incomplete: %d of %d route runs finished (%d routes x %d seeds)",
            folder,
            info.n_finished,
            info.n_expected,
            info.n_routes,
            len(info.eval_seeds),
        )
    return info, rows


# ------------------------------------------------------------------------------------------------------------
# Several folders
# ------------------------------------------------------------------------------------------------------------


def load_runs(folders: Iterable[str | Path]) -> Results:
    """Read every folder into one tidy frame; refuse two folders that hold the same run twice.

    Folders of the same (method, train seed, suite) may split the evaluation seeds or routes between them,
    but a (evaluation seed, route) present in both is an error.
    """
    folders = [Path(f) for f in folders]
    if not folders:
        raise ReportError(None, "RESULTS", "at least one results folder", "none")
    runs: list[RunInfo] = []
    rows: list[dict[str, Any]] = []
    owner: dict[tuple[Any, ...], str] = {}
    suite_hashes: dict[str, set[str]] = {}
    for folder in folders:
        info, folder_rows = read_run(folder)
        for row in folder_rows:
            key = tuple(row[c] for c in KEY_COLUMNS)
            if key in owner:
                raise ReportError(
                    folder,
                    "records",
                    f"runs not already loaded from {owner[key]} "
                    f"(same method {info.method!r}, train seed {info.train_seed}, suite {info.suite!r})",
                    f"route {row['route_id']!r} under evaluation seed {row['eval_seed']} again",
                    hint="Pass each results folder once.",
                )
            owner[key] = str(folder)
        if info.suite_hash:
            suite_hashes.setdefault(info.suite, set()).add(str(info.suite_hash))
        runs.append(info)
        rows.extend(folder_rows)
    for suite, hashes in suite_hashes.items():
        if len(hashes) > 1:
            log.warning(
                "suite %r has %d different hashes across folders: the routes differ", suite, len(hashes)
            )
    frame = pd.DataFrame(rows, columns=list(COLUMNS))
    frame["train_seed"] = frame["train_seed"].astype("Int64")
    frame["failed"] = frame["failed"].astype(bool)
    frame = frame.sort_values(["method", "train_seed", "suite", "route_index", "route_id", "eval_seed"])
    return Results(frame.reset_index(drop=True), tuple(runs))


def load_results(folders: Iterable[str | Path]) -> pd.DataFrame:
    """The tidy frame of :func:`load_runs`: one row per (method, train_seed, eval_seed, suite, route_id).

    Columns: see :data:`COLUMNS` (ds, rc, ip, km, town, weather, suite, the nine infraction counts, failed).
    ``train_seed`` is a nullable integer, missing (``<NA>``) for experts.
    """
    return load_runs(folders).frame


def incomplete_runs(runs: Sequence[RunInfo]) -> list[RunInfo]:
    """The folders with fewer finished route runs than routes x evaluation seeds."""
    return [r for r in runs if not r.complete]
