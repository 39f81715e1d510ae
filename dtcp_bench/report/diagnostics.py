"""What a researcher needs to trust a study's numbers, beside its tables: how many DS points the camera is
worth (each student against itself driving blind), the students' open-loop metrics on held-out frames, and a
learning curve (closed-loop DS and open-loop error against optimiser steps and frames seen).

Reads files only: results folders (through the tidy frame of :mod:`.load`), training runs' ``metrics.jsonl``
and ``selection.json`` (written by :mod:`dtcp_bench.train` and the study), and curve folders' summaries.
Imports neither torch nor gymnasium.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from dtcp_bench.report import stats
from dtcp_bench.report.matrix import route_order, score_matrix

BLIND_SUFFIX = "_blind"  # the study tags a student's camera ablation "<method>_blind"
METRICS_FILE = "metrics.jsonl"  # as dtcp_bench.train.loop.METRICS_FILE
SELECTION_FILE = "selection.json"  # as the study writes beside each run
# open-loop columns of the report, in order, with their headers
OPEN_LOOP_COLUMNS: tuple[tuple[str, str], ...] = (
    ("waypoint_l1", "waypoint L1 [m]"),
    ("steer_l1", "steer L1"),
    ("brake_recall", "brake recall"),
    ("brake_precision", "brake precision"),
    ("brake_recall_red", "recall: red light"),
    ("brake_recall_stop_sign", "recall: stop sign"),
    ("brake_recall_pedestrian", "recall: pedestrian"),
    ("brake_recall_vehicle", "recall: vehicle"),
    ("brake_recall_obstacle", "recall: obstacle"),
    ("go_recall", "go recall at standstill"),
)


def camera_ablation(
    frame: pd.DataFrame, n_boot: int = 2000, seed: int = 0, confidence: float = 0.95
) -> pd.DataFrame | None:
    """Per method with blind rows: DS with the camera, DS blind (the same students, the same routes and
    evaluation seeds), their paired difference with a bootstrap interval (:func:`stats.paired_difference`).
    None when the frame has no blind rows."""
    rows = []
    for method in sorted(m for m in frame["method"].unique() if not str(m).endswith(BLIND_SUFFIX)):
        blind = f"{method}{BLIND_SUFFIX}"
        if blind not in set(frame["method"]):
            continue
        seeds = set(frame.loc[frame["method"] == blind, "train_seed"].dropna())
        both = frame[frame["train_seed"].isin(seeds) & frame["method"].isin([method, blind])]
        routes = route_order(both)
        seeing, blinded = score_matrix(both, method, routes=routes), score_matrix(both, blind, routes=routes)
        if seeing is None or blinded is None:
            continue
        diff = stats.paired_difference(seeing.values, blinded.values, n_boot=n_boot, seed=seed)
        rows.append(
            {
                "method": method,
                "training seeds": len(seeds),
                "route runs": int(seeing.values.shape[1] * seeing.values.shape[2]),
                "DS": float(seeing.values.mean()),
                "DS blind": float(blinded.values.mean()),
                "camera worth [DS]": diff.mean,
                "low": diff.ci.low,
                "high": diff.ci.high,
            }
        )
    return pd.DataFrame(rows) if rows else None


def read_metrics(run_dir: str | Path) -> list[dict[str, Any]]:
    """A training run's ``metrics.jsonl`` rows (empty when it has none)."""
    path = Path(run_dir) / METRICS_FILE
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def selected_epoch(run_dir: str | Path) -> int | None:
    """The epoch of the run's selected checkpoint (``selection.json``), else None."""
    path = Path(run_dir) / SELECTION_FILE
    if not path.exists():
        return None
    selected = str(json.loads(path.read_text()).get("selected", ""))
    digits = "".join(ch for ch in Path(selected).stem if ch.isdigit())
    return int(digits) if digits else None


def open_loop_table(runs: dict[str, Sequence[str | Path]]) -> pd.DataFrame | None:
    """Per method (``runs``: method → training run folders): mean ± std over its runs of the open-loop
    metrics of each run's selected epoch on its held-out episodes (its last epoch when none was selected)."""
    rows = []
    for method, folders in runs.items():
        values: dict[str, list[float]] = {key: [] for key, _ in OPEN_LOOP_COLUMNS}
        used = 0
        for folder in folders:
            metrics = read_metrics(folder)
            if not metrics:
                continue
            epoch = selected_epoch(folder)
            row = next((m for m in metrics if m.get("epoch") == epoch), metrics[-1])
            used += 1
            for key, _ in OPEN_LOOP_COLUMNS:
                value = row.get("open_loop", {}).get(key)
                if value is not None and math.isfinite(float(value)):
                    values[key].append(float(value))
        if not used:
            continue
        out: dict[str, Any] = {"method": method, "runs": used}
        for key, header in OPEN_LOOP_COLUMNS:
            v = values[key]
            out[header] = _mean_std(v)
        rows.append(out)
    return pd.DataFrame(rows) if rows else None


def _mean_std(values: Sequence[float]) -> str:
    if not values:
        return "–"
    if len(values) == 1:
        return f"{values[0]:.3f}"
    return f"{np.mean(values):.3f} ± {np.std(values, ddof=1):.3f}"


def learning_curve(run_dir: str | Path, points: dict[str, dict[str, Any]]) -> pd.DataFrame | None:
    """The learning curve of one run: per kept checkpoint (``points``: name → {"epoch", "global_ds"}), its
    closed-loop DS beside the optimiser steps, frames seen and open-loop metrics of that epoch; plus every
    other epoch's open-loop metrics (DS left empty)."""
    metrics = {int(m["epoch"]): m for m in read_metrics(run_dir)}
    if not metrics:
        return None
    ds_at = {int(p["epoch"]): p.get("global_ds") for p in points.values()}
    rows = []
    for epoch in sorted(metrics):
        m = metrics[epoch]
        o = m.get("open_loop", {})
        rows.append(
            {
                "epoch": epoch,
                "optimiser steps": int(m.get("step", 0)),
                "frames seen": int(m.get("samples_seen", 0)),
                "DS": ds_at.get(epoch),
                "waypoint L1 [m]": o.get("waypoint_l1"),
                "brake recall": o.get("brake_recall"),
                "go recall at standstill": o.get("go_recall"),
                "val metric": m.get("val_metric"),
            }
        )
    return pd.DataFrame(rows)


def plot_learning_curve(curve: pd.DataFrame, path: Path, title: str) -> Path:
    """DS (closed loop) and waypoint L1 / brake recall (open loop) against frames seen, in one figure."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, left = plt.subplots(figsize=(6.4, 3.6))
    frames = curve["frames seen"] / 1000.0
    driven = curve.dropna(subset=["DS"])
    left.plot(driven["frames seen"] / 1000.0, driven["DS"], "o-", color="tab:blue", label="DS (closed loop)")
    left.set_xlabel("frames seen [thousands]")
    left.set_ylabel("driving score", color="tab:blue")
    left.set_ylim(0, 100)
    right = left.twinx()
    right.plot(frames, curve["waypoint L1 [m]"], "--", color="tab:orange", label="waypoint L1 [m]")
    right.plot(frames, curve["brake recall"], ":", color="tab:green", label="brake recall")
    right.set_ylabel("open loop (held-out frames)")
    lines = left.get_lines() + right.get_lines()
    left.legend(lines, [str(line.get_label()) for line in lines], loc="center right", fontsize=8)
    left.set_title(title, fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
