"""The report's figures as PNG: DS/RC/IP per method with bootstrap CIs, DS per town, the paired difference.

Figures are drawn on the Agg canvas directly (no pyplot, no global backend switch), so importing this module
changes nothing for a caller that uses matplotlib interactively.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from dtcp_bench.report.analysis import METRIC_LABELS, METRICS, Analysis, display_name

DPI = 120
_PNG_METADATA = {"Software": None}  # no matplotlib version in the file: same bytes on every machine


def _save(fig: Figure, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=DPI, metadata=_PNG_METADATA)
    return path


def _err(point: float, low: float, high: float) -> tuple[float, float]:
    """Asymmetric error bar lengths; 0 where the interval is missing (the caption says so)."""
    if not all(math.isfinite(v) for v in (point, low, high)):
        return 0.0, 0.0
    return max(point - low, 0.0), max(high - point, 0.0)


def plot_scores(analysis: Analysis, path: Path) -> Path:
    """Bars of mean DS, RC and IP per method, error bars the hierarchical bootstrap CI."""
    fig = Figure(figsize=(3.2 * len(METRICS), 3.6))
    labels = [m.label for m in analysis.methods]
    x = np.arange(len(labels))
    for i, metric in enumerate(METRICS):
        ax = fig.add_subplot(1, len(METRICS), i + 1)
        cis = [m.ci[metric] for m in analysis.methods]
        points = [c.point for c in cis]
        errs = np.array([_err(c.point, c.low, c.high) for c in cis]).T.reshape(2, len(cis))
        ax.bar(x, points, yerr=errs, capsize=4, color="#4C72B0")
        ax.set_xticks(x, labels, rotation=30, ha="right", fontsize=8)
        ax.set_title(METRIC_LABELS[metric])
        ax.set_ylim(0, 1.05 if metric == "ip" else 105)
    fig.suptitle(f"Mean per method, {100 * analysis.confidence:g}% bootstrap CI", fontsize=10)
    fig.tight_layout()
    return _save(fig, path)


def plot_breakdown(table: pd.DataFrame, by: str, path: Path) -> Path:
    """Grouped bars: mean DS per method for each value of ``by``, error bars the std over runs."""
    groups = list(dict.fromkeys(sorted(table[by]))) if not table.empty else []
    labels = list(dict.fromkeys(table["label"])) if not table.empty else []
    fig = Figure(figsize=(max(4.0, 1.4 * len(groups) + 2.0), 3.6))
    ax = fig.add_subplot(1, 1, 1)
    width = 0.8 / max(len(labels), 1)
    x = np.arange(len(groups))
    for i, label in enumerate(labels):
        part = table[table["label"] == label].set_index(by)
        means = [float(part.loc[g, "mean"]) if g in part.index else math.nan for g in groups]
        stds = [float(part.loc[g, "std"]) if g in part.index else math.nan for g in groups]
        stds = [s if math.isfinite(s) else 0.0 for s in stds]
        ax.bar(x + (i - (len(labels) - 1) / 2) * width, means, width, yerr=stds, capsize=3, label=label)
    ax.set_xticks(x, groups, rotation=20, ha="right", fontsize=8)
    ax.set_ylim(0, 105)
    ax.set_ylabel("DS")
    ax.set_title(f"DS per {by}\nerror bars: std over training seeds (experts: evaluation seeds)", fontsize=9)
    if labels:
        ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    return _save(fig, path)


def plot_paired_difference(analysis: Analysis, path: Path) -> Path:
    """Per-route DS difference A − B (bars), its mean (line) and the bootstrap CI of the mean (band)."""
    c = analysis.comparison
    d = c.paired["ds"]
    fig = Figure(figsize=(max(4.5, 0.35 * len(c.routes) + 2.0), 3.8))
    ax = fig.add_subplot(1, 1, 1)
    x = np.arange(len(d.per_route))
    colours = ["#55A868" if v > 0 else "#C44E52" for v in d.per_route]
    ax.bar(x, d.per_route, color=colours)
    ax.axhline(0.0, color="black", linewidth=0.8)
    if math.isfinite(d.mean):
        ax.axhline(d.mean, color="#4C72B0", linewidth=1.5, label=f"mean {d.mean:+.2f}")
    if math.isfinite(d.ci.low) and math.isfinite(d.ci.high):
        ax.axhspan(
            d.ci.low, d.ci.high, color="#4C72B0", alpha=0.2, label=f"{100 * analysis.confidence:g}% CI"
        )
    ax.set_xticks(x, list(c.routes), rotation=60, ha="right", fontsize=6)
    ax.set_ylabel(f"DS: {display_name(c.a)} − {display_name(c.b)}")
    ax.set_title(
        "Paired per-route difference\n(each method averaged over its training and evaluation seeds)",
        fontsize=9,
    )
    ax.legend(fontsize=8)
    fig.tight_layout()
    return _save(fig, path)
