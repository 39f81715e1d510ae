"""Every statistic of a report, computed once from the tidy frame: per-method intervals and the A − B study.

Each random quantity gets its own seed derived from the report seed and the statistic's name, so adding a
statistic never changes another's numbers.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass
from typing import Any

import pandas as pd

from dtcp_bench.report import stats
from dtcp_bench.report.matrix import ScoreMatrix, score_matrix

METRICS: tuple[str, ...] = ("ds", "rc", "ip")
METRIC_LABELS: dict[str, str] = {"ds": "DS", "rc": "RC", "ip": "IP"}
KNOWN_EXPERTS: tuple[str, ...] = ("rule_based", "roach")  # expert rows first, in this order
STUDENT_ORDER: tuple[str, ...] = ("tcp", "dtcp")
DISPLAY_NAMES: dict[str, str] = {
    "rule_based": "Rule-based expert",
    "roach": "Roach expert",
    "tcp": "TCP",
    "dtcp": "DTCP",
}
DEFAULT_TREATMENT = "dtcp"  # A in "A − B"
DEFAULT_BASELINE = "tcp"
PLAN_TARGET_DS = 5.0  # [DS] the difference the report's planning section sizes a study for


def display_name(method: str) -> str:
    return DISPLAY_NAMES.get(method, method)


def is_expert(frame: pd.DataFrame, method: str) -> bool:
    """An expert: tagged ``role = "expert"``, or without any training seed."""
    sub = frame[frame["method"] == method]
    return bool((sub["role"] == "expert").all() or sub["train_seed"].isna().all())


def method_order(frame: pd.DataFrame) -> list[str]:
    """Experts first (rule_based, roach, then others by name), then TCP, DTCP, then other students by name."""
    methods = sorted(set(frame["method"]))
    experts = [m for m in methods if is_expert(frame, m)]
    students = [m for m in methods if m not in experts]

    def rank(order: tuple[str, ...]) -> Any:
        return lambda m: (order.index(m) if m in order else len(order), m)

    return sorted(experts, key=rank(KNOWN_EXPERTS)) + sorted(students, key=rank(STUDENT_ORDER))


def child_seed(seed: int, *names: str) -> list[int]:
    """The seed of one named statistic: ``[seed, crc32(name), ...]`` for ``numpy.random.default_rng``."""
    return [int(seed), *(zlib.crc32(n.encode()) for n in names)]


@dataclass(frozen=True)
class MethodStats:
    """One method's score matrices' statistics (on its complete grid)."""

    method: str
    label: str
    expert: bool
    n_train: int
    n_eval: int
    n_routes: int
    mean_std: dict[str, stats.MeanStd]  # metric -> mean ± std (over training seeds; experts: eval seeds)
    ci: dict[str, stats.Interval]  # metric -> hierarchical bootstrap CI of the mean
    variance: stats.VarianceSplit  # of DS
    dropped: tuple[str, ...]

    def to_dict(self) -> dict[str, Any]:
        return {
            "method": self.method,
            "label": self.label,
            "expert": self.expert,
            "grid": {"train_seeds": self.n_train, "eval_seeds": self.n_eval, "routes": self.n_routes},
            "mean_std": {m: v.to_dict() for m, v in self.mean_std.items()},
            "ci": {m: v.to_dict() for m, v in self.ci.items()},
            "variance_split_ds": self.variance.to_dict(),
            "dropped": list(self.dropped),
        }


@dataclass(frozen=True)
class Comparison:
    """A − B on the routes both finished: paired differences, P(A > B), the MDE and the verdict (on DS)."""

    a: str
    b: str
    routes: tuple[str, ...]
    paired: dict[str, stats.PairedDifference]  # metric -> A − B
    improvement: stats.ProbabilityOfImprovement  # P(A > B) of DS over pairs of training runs
    mde: stats.MinimumDetectable  # of DS
    verdict: stats.Verdict
    plan: stats.DesignPlan  # how large a study must be to detect a target DS difference
    note: str = ""

    @property
    def available(self) -> bool:
        return not self.note

    def to_dict(self) -> dict[str, Any]:
        return {
            "a": self.a,
            "b": self.b,
            "routes": list(self.routes),
            "paired_difference": {m: v.to_dict() for m, v in self.paired.items()},
            "probability_of_improvement_ds": self.improvement.to_dict(),
            "mde_ds": self.mde.to_dict(),
            "mde_formula": stats.MDE_FORMULA,
            "verdict": self.verdict.to_dict(),
            "design_plan_ds": self.plan.to_dict(),
            "design_plan_formula": stats.PLAN_FORMULA,
            "note": self.note,
        }


@dataclass(frozen=True)
class Analysis:
    methods: tuple[MethodStats, ...]
    comparison: Comparison
    n_boot: int
    seed: int
    confidence: float

    def method(self, name: str) -> MethodStats | None:
        return next((m for m in self.methods if m.method == name), None)

    def to_dict(self) -> dict[str, Any]:
        return {
            "n_boot": self.n_boot,
            "seed": self.seed,
            "confidence": self.confidence,
            "methods": {m.method: m.to_dict() for m in self.methods},
            "comparison": self.comparison.to_dict(),
        }


def _method_stats(frame: pd.DataFrame, method: str, n_boot: int, seed: int, confidence: float) -> MethodStats:
    expert = is_expert(frame, method)
    matrices: dict[str, ScoreMatrix] = {}
    for metric in METRICS:
        m = score_matrix(frame, method, metric)
        assert m is not None  # the method is in the frame
        matrices[metric] = m
    ds = matrices["ds"]
    n_train = len(ds.train_seeds)
    over = "eval" if n_train < 2 else "train"  # experts have one training run: spread over eval seeds
    return MethodStats(
        method=method,
        label=display_name(method),
        expert=expert,
        n_train=n_train,
        n_eval=len(ds.eval_seeds),
        n_routes=len(ds.routes),
        mean_std={k: stats.mean_std(v.values, over=over) for k, v in matrices.items()},
        ci={
            k: stats.bootstrap_ci(v.values, n_boot, child_seed(seed, "ci", method, k), confidence)
            for k, v in matrices.items()
        },
        variance=stats.variance_split(ds.values),
        dropped=ds.dropped,
    )


def _comparison(frame: pd.DataFrame, a: str, b: str, n_boot: int, seed: int, confidence: float) -> Comparison:
    la, lb = display_name(a), display_name(b)
    ma, mb = score_matrix(frame, a, "ds"), score_matrix(frame, b, "ds")
    missing = [name for name, m in ((a, ma), (b, mb)) if m is None]
    routes: tuple[str, ...] = ()
    note = ""
    if missing:
        note = f"no results for {', '.join(repr(x) for x in missing)}"
    else:
        assert ma is not None and mb is not None
        routes = tuple(r for r in ma.routes if r in set(mb.routes))
        if not routes:
            note = f"{la} and {lb} share no finished route: no comparison"
    paired: dict[str, stats.PairedDifference] = {}
    mats: dict[str, tuple[Any, Any]] = {}
    for metric in METRICS:
        if note:
            xa = xb = None
        else:
            sa, sb = score_matrix(frame, a, metric, routes), score_matrix(frame, b, metric, routes)
            xa = sa.values if sa is not None else None
            xb = sb.values if sb is not None else None
        mats[metric] = (xa, xb)
        paired[metric] = stats.paired_difference(
            xa, xb, n_boot, child_seed(seed, "paired", a, b, metric), confidence
        )
    xa, xb = mats["ds"]
    improvement = stats.probability_of_improvement(xa, xb, n_boot, child_seed(seed, "poi", a, b), confidence)
    mde = stats.mde_from_matrices(xa, xb)
    ds = paired["ds"]
    decision = stats.verdict(
        ds.mean,
        ds.ci.low,
        ds.ci.high,
        mde.value,
        la,
        lb,
        "DS",
        confidence,
        ci_note=note or ds.ci.note,
        mde_note=mde.note,
        design_note="" if note else stats.design_too_small(ds.n_routes, ds.n_train_a, ds.n_train_b),
    )
    plan = stats.plan_design(xa, xb, target=PLAN_TARGET_DS)
    return Comparison(a, b, routes, paired, improvement, mde, decision, plan, note)


def analyse(
    frame: pd.DataFrame,
    a: str = DEFAULT_TREATMENT,
    b: str = DEFAULT_BASELINE,
    n_boot: int = stats.DEFAULT_N_BOOT,
    seed: int = 0,
    confidence: float = stats.DEFAULT_CONFIDENCE,
) -> Analysis:
    """Per-method statistics of every method in ``frame`` and the paired ``a`` − ``b`` comparison."""
    methods = tuple(_method_stats(frame, m, n_boot, seed, confidence) for m in method_order(frame))
    return Analysis(methods, _comparison(frame, a, b, n_boot, seed, confidence), n_boot, seed, confidence)
