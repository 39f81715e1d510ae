"""The results records file (``records.jsonl``) read strictly, and its torn last line set aside.

The evaluator appends one JSON object per line (a "Started" marker before a route runs, the full record after
it). A process killed in the middle of a write leaves a *torn* last line: it is not a record and is skipped
with a warning. Every other line must be a record, or the file is refused with the line named, so a damaged
file is never scored silently. A torn line that a later append continued on the same line (what a resume did
before it set torn lines aside) is read back as the whole record that follows the torn part.

Pure Python: the evaluator and the report both read records through here.
"""

from __future__ import annotations

import json
import logging
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from dtcp_bench.errors import ResultsError

log = logging.getLogger(__name__)

RECORD_KEYS: tuple[str, ...] = ("route_id", "seed", "status")
RECORD_EXPECTED = "a record: a JSON object with route_id (text), seed (an integer >= 0) and status (text)"
TORN_SUFFIX = ".torn"  # records.jsonl.torn: torn lines set aside by a resume, one per line


@dataclass(frozen=True)
class RecordLines:
    """The records of a file in order, with their line numbers, and what was not a record."""

    records: list[tuple[int, dict[str, Any]]]
    torn: int | None = None  # line number of a torn last line that was skipped
    recovered: list[int] = field(default_factory=list)  # lines whose torn head was dropped


def _describe(value: Any) -> str:
    text = json.dumps(value) if not isinstance(value, str) else repr(value)
    return f"{type(value).__name__} {text[:80]}{'...' if len(text) > 80 else ''}"


def check_record(value: Any, path: str | Path | None, lineno: int) -> dict[str, Any]:
    """``value`` when it is a record (:data:`RECORD_EXPECTED`), else a ResultsError naming line and key."""
    where = f"line {lineno}"
    if not isinstance(value, dict):
        raise ResultsError(path, where, RECORD_EXPECTED, _describe(value))
    for key in RECORD_KEYS:
        if key not in value:
            raise ResultsError(path, f"{where}: {key}", RECORD_EXPECTED, "missing")
    if not isinstance(value["route_id"], str) or not value["route_id"]:
        raise ResultsError(path, f"{where}: route_id", "a route id (non-empty text)", value["route_id"])
    seed = value["seed"]
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ResultsError(path, f"{where}: seed", "an evaluation seed (an integer >= 0)", seed)
    if not isinstance(value["status"], str):
        raise ResultsError(path, f"{where}: status", "a status string", value["status"])
    return value


def _recover(line: str) -> tuple[int, dict[str, Any]] | None:
    """(offset, record) of a whole record appended onto a torn line (``{"ag...{"agent": ...}``), or None."""
    start = line.find("{", 1)
    while start != -1:
        try:
            value = json.loads(line[start:])
        except json.JSONDecodeError:
            start = line.find("{", start + 1)
            continue
        if isinstance(value, dict) and all(key in value for key in RECORD_KEYS):
            return start, value
        return None
    return None


def _decode(raw: bytes) -> Any:
    """The JSON value of one line, or raise ValueError (not UTF-8 or not JSON)."""
    return json.loads(raw.decode("utf-8"))


def parse_records(data: bytes, path: str | Path | None = None) -> RecordLines:
    """Every record of a records file's bytes; see the module docstring for what is skipped or refused."""
    lines = [(i + 1, raw) for i, raw in enumerate(data.split(b"\n")) if raw.strip()]
    records: list[tuple[int, dict[str, Any]]] = []
    torn: int | None = None
    recovered: list[int] = []
    for pos, (lineno, raw) in enumerate(lines):
        try:
            value = _decode(raw)
        except ValueError as exc:  # JSONDecodeError and UnicodeDecodeError
            found = _recover(raw.decode("utf-8", errors="replace"))
            if found is not None:
                log.warning("%s: line %d starts with a torn write; read the record after it", path, lineno)
                recovered.append(lineno)
                value = found[1]
            elif pos == len(lines) - 1:
                log.warning(
                    "%s: line %d is not whole JSON (a torn last line: a crash mid-write); skipped",
                    path,
                    lineno,
                )
                torn = lineno
                continue
            else:
                raise ResultsError(
                    path,
                    f"line {lineno}",
                    f"one JSON object per line, {RECORD_EXPECTED}",
                    f"not JSON ({exc})",
                ) from None
        records.append((lineno, check_record(value, path, lineno)))
    return RecordLines(records, torn, recovered)


def read_record_lines(path: str | Path) -> RecordLines:
    """:func:`parse_records` of a file (an absent file has no records)."""
    path = Path(path)
    if not path.exists():
        return RecordLines([])
    return parse_records(path.read_bytes(), path)


def latest_records(lines: RecordLines) -> dict[tuple[str, int], dict[str, Any]]:
    """The last record of each (route_id, seed): a run's final record replaces its "Started" marker."""
    return {(str(rec["route_id"]), int(rec["seed"])): rec for _, rec in lines.records}


def set_torn_tail_aside(path: str | Path) -> str | None:
    """Before appending to ``path``: move a torn last line into ``path.torn`` and cut it from ``path``.

    Without this, the next append would continue the torn line and leave a broken line in the middle of the
    file. Only the torn bytes move: every whole line stays where it is. Returns the torn text, or None.
    """
    path = Path(path)
    if not path.is_file():
        return None
    data = path.read_bytes()
    body = data.rstrip(b"\n")
    if not body:
        return None
    cut = body.rfind(b"\n") + 1  # start of the last line
    tail = body[cut:]
    try:
        _decode(tail)
    except ValueError:
        pass  # not whole JSON: torn
    else:
        if not data.endswith(b"\n"):  # a whole line cut just before its newline: complete it
            with open(path, "ab") as handle:
                handle.write(b"\n")
        return None
    found = _recover(tail.decode("utf-8", errors="replace"))
    keep = b""
    if found is not None:  # a torn head with a whole record after it: only the head goes
        keep = tail.decode("utf-8", errors="replace")[found[0] :].encode() + b"\n"
        tail = tail[: len(tail) - len(keep) + 1]
    side = path.with_name(path.name + TORN_SUFFIX)
    with open(side, "ab") as handle:
        handle.write(tail + b"\n")
        handle.flush()
        os.fsync(handle.fileno())
    with open(path, "r+b") as handle:
        handle.truncate(cut)
        handle.seek(cut)
        handle.write(keep)
        handle.flush()
        os.fsync(handle.fileno())
    log.warning("%s: a torn last line (%d bytes) was moved to %s", path, len(tail), side)
    return tail.decode("utf-8", errors="replace")
