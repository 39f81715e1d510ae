"""Reports of evaluation results: the tidy frame, statistics, paper-style tables, plots, ``build_report``.

Reads results folders only; imports neither torch nor gymnasium. ``build_report`` (which pulls in
matplotlib) is imported on first use.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from dtcp_bench.report.load import ReportError, RunInfo, load_results, load_runs
from dtcp_bench.report.stats import (
    bootstrap_ci,
    mde_from_matrices,
    mean_std,
    minimum_detectable_difference,
    paired_difference,
    prob_improvement,
    probability_of_improvement,
    variance_split,
    verdict,
)

if TYPE_CHECKING:
    from dtcp_bench.report.build import build_report

__all__ = [
    "ReportError",
    "RunInfo",
    "bootstrap_ci",
    "build_report",
    "load_results",
    "load_runs",
    "mde_from_matrices",
    "mean_std",
    "minimum_detectable_difference",
    "paired_difference",
    "prob_improvement",
    "probability_of_improvement",
    "variance_split",
    "verdict",
]


def __getattr__(name: str) -> Any:
    if name == "build_report":
        from dtcp_bench.report.build import build_report

        return build_report
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
