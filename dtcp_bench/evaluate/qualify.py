"""Qualification: is an expert (a trained Roach) good enough to collect TCP's data? Evaluate it on the
training suite and, by default, on a held-out gate (``select``: towns it never trained in), and refuse it
below either driving-score threshold, so an expert that only memorised its training routes is refused. The
verdict is written next to its checkpoint.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from dtcp_bench.fileio import atomic_write_text

log = logging.getLogger(__name__)

DEFAULT_THRESHOLD_DS = 80.0  # [DS points] global driving score needed to qualify
# the held-out gate: towns the expert never trained in (val, in the training towns, passed the BC clone
# shipped before PPO at 81.0 DS; select refuses it at 37.1, near its lav 35.9)
DEFAULT_HELDOUT_SUITE = "select"
HELDOUT_DIR = "heldout"  # its evaluation results, inside the qualification's results folder
QUALIFICATION_SUFFIX = ".qualification.json"


def global_driving_score(summary: dict[str, Any]) -> float:
    """The global DS of an evaluator summary (its ``_checkpoint.global_record.scores.score_composed``)."""
    record = summary.get("_checkpoint", {}).get("global_record", {}) or {}
    scores = record.get("scores", {})
    return float(scores.get("score_composed", 0.0))


def verdict_path(spec: Any, results_dir: Path) -> Path:
    """Where a qualification verdict is kept: beside the checkpoint, else in the results folder."""
    if spec.checkpoint is not None:
        return Path(spec.checkpoint).with_name(Path(spec.checkpoint).name + QUALIFICATION_SUFFIX)
    return Path(results_dir) / "qualification.json"


def qualify(
    agent_spec_path: str | Path,
    suite: str | Path = "routes/train.toml",
    seeds: Sequence[int] = (0,),
    threshold_ds: float = DEFAULT_THRESHOLD_DS,
    out_dir: str | Path | None = None,
    workers: int = 1,
    max_routes: int | None = None,
    *,
    heldout_suite: str | Path | None = DEFAULT_HELDOUT_SUITE,
    heldout_threshold_ds: float = DEFAULT_THRESHOLD_DS,
    verdict_file: str | Path | None = None,
) -> tuple[bool, dict[str, Any]]:
    """Evaluate the agent of ``agent_spec_path`` on ``suite`` × ``seeds`` and on ``heldout_suite`` × ``seeds``
    (None: no held-out gate); ready when both global DS reach their thresholds.

    Returns ``(ready, verdict)``; the verdict (with the evaluator's summary) is also written to
    ``<checkpoint>.qualification.json`` (a spec without a checkpoint: ``qualification.json`` in the results
    folder, so that qualifying a rule-based expert writes nothing into ``agents/``), or to ``verdict_file``
    when given (a study keeps its own and never overwrites a shipped one).
    """
    from dtcp_bench.evaluate.runner import evaluate
    from dtcp_bench.rollout.agent_spec import load_agent_spec

    spec = load_agent_spec(agent_spec_path)
    anchor = spec.checkpoint if spec.checkpoint is not None else spec.path
    out = Path(out_dir) if out_dir is not None else anchor.parent / f"{anchor.stem}_qualification"
    summary = evaluate(
        spec.path,
        suite,
        list(seeds),
        out,
        workers=workers,
        max_routes=max_routes,
        overwrite=True,
        progress=False,
    )
    ds = global_driving_score(summary)
    gates = [(str(suite), ds, threshold_ds)]
    heldout: dict[str, Any] | None = None
    if heldout_suite is not None:
        held = evaluate(
            spec.path,
            heldout_suite,
            list(seeds),
            out / HELDOUT_DIR,
            workers=workers,
            overwrite=True,
            progress=False,
        )
        held_ds = global_driving_score(held)
        gates.append((str(heldout_suite), held_ds, heldout_threshold_ds))
        heldout = {
            "suite": str(heldout_suite),
            "threshold_ds": heldout_threshold_ds,
            "global_ds": held_ds,
            "ready": held_ds >= heldout_threshold_ds,
            "suite_hash": (held.get("suite") or {}).get("hash"),
            "results_dir": str(out / HELDOUT_DIR),
            "summary_values": held.get("values"),
        }
    ready = all(got >= need for _, got, need in gates)
    shown = "; ".join(
        f"global DS {got:.1f} {'>=' if got >= need else '<'} {need:.1f} on {name}"
        for name, got, need in gates
    )
    message = (
        f"qualified: {shown} (seeds {list(seeds)})"
        if ready
        else f"refused: {shown} (seeds {list(seeds)}); train longer, on more varied routes (or warm-start "
        "with behaviour cloning) before collecting data with this expert"
    )
    (log.info if ready else log.warning)("%s: %s", spec.name, message)
    verdict = {
        "ready": ready,
        "message": message,
        "global_ds": ds,
        "threshold_ds": threshold_ds,
        "suite": str(suite),
        "suite_hash": (summary.get("suite") or {}).get("hash"),  # a stored verdict is reused only on it
        "seeds": list(seeds),
        "max_routes": max_routes,
        "agent": spec.identity(),
        "results_dir": str(out),
        "written_at": datetime.now(UTC).isoformat(timespec="seconds"),
        "summary_values": summary.get("values"),
        "heldout": heldout,
    }
    path = verdict_path(spec, out) if verdict_file is None else Path(verdict_file)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json.dumps(verdict, indent=2) + "\n")
    return ready, verdict
