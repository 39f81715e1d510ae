"""Qualification: is an expert (a trained Roach) good enough to collect TCP's data? Evaluate it on the
training suite and refuse it below a driving-score threshold; the verdict is written next to its checkpoint.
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
) -> tuple[bool, dict[str, Any]]:
    """Evaluate the agent of ``agent_spec_path`` on ``suite`` × ``seeds``; ready when global DS ≥ threshold.

    Returns ``(ready, verdict)``; the verdict (with the evaluator's summary) is also written to
    ``<checkpoint>.qualification.json`` (a spec without a checkpoint: ``qualification.json`` in the results
    folder, so that qualifying a rule-based expert writes nothing into ``agents/``).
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
    ready = ds >= threshold_ds
    message = (
        f"qualified: global DS {ds:.1f} >= {threshold_ds:.1f} on {suite} seeds {list(seeds)}"
        if ready
        else f"refused: global DS {ds:.1f} < {threshold_ds:.1f} on {suite} seeds {list(seeds)}; "
        "train longer (or warm-start with behaviour cloning) before collecting data with this expert"
    )
    (log.info if ready else log.warning)("%s: %s", spec.name, message)
    verdict = {
        "ready": ready,
        "message": message,
        "global_ds": ds,
        "threshold_ds": threshold_ds,
        "suite": str(suite),
        "seeds": list(seeds),
        "max_routes": max_routes,
        "agent": spec.identity(),
        "results_dir": str(out),
        "written_at": datetime.now(UTC).isoformat(timespec="seconds"),
        "summary_values": summary.get("values"),
    }
    path = verdict_path(spec, out)
    atomic_write_text(path, json.dumps(verdict, indent=2) + "\n")
    return ready, verdict
