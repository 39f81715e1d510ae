"""Reporting statistics as small pure functions over score matrices (numpy + scipy only).

A **score matrix** of one method holds one metric (DS, RC or IP) with shape
``(n_train_seeds, n_eval_seeds, n_routes)``: training seeds are independent training runs, evaluation seeds
replay the same episodes for every agent (episode seed = eval seed x 10 007 + route index), routes are the
suite's routes. The design is crossed: every training run drives every (evaluation seed, route).

Every random quantity takes a ``seed`` and is a deterministic function of it. A degenerate input (one
training seed, one route, no variation, a missing method) gives NaN and a ``note`` saying why, never a number
the data cannot support.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from dataclasses import asdict, dataclass, replace
from typing import Any

import numpy as np
from scipy import stats as sps

SeedLike = int | Sequence[int] | np.random.Generator
NAN = math.nan
DEFAULT_N_BOOT = 10_000
DEFAULT_CONFIDENCE = 0.95
DEFAULT_ALPHA = 0.05  # two-sided significance level of the minimum detectable difference
DEFAULT_POWER = 0.8
_DUST = 1e-12  # relative size below which a variance component is floating-point rounding, i.e. 0


def _rng(seed: SeedLike) -> np.random.Generator:
    return seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)


def _matrix(x: Any) -> np.ndarray | None:
    """``x`` as a float (T, E, R) array, or None when there is no data; ValueError on a wrong shape/NaN."""
    if x is None:
        return None
    arr = np.asarray(x, dtype=float)
    if arr.ndim != 3:
        raise ValueError(f"a score matrix has shape (train seeds, eval seeds, routes), got shape {arr.shape}")
    if arr.size == 0:
        return None
    if not np.all(np.isfinite(arr)):
        raise ValueError("a score matrix must be complete and finite (drop incomplete routes first)")
    return arr


def _to_dict(obj: Any) -> dict[str, Any]:
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(obj).items()}


def _resample_counts(rng: np.random.Generator, n: int, n_boot: int) -> np.ndarray:
    """(n_boot, n) multinomial counts: how often each of n units is drawn when drawing n with replacement."""
    return rng.multinomial(n, np.full(n, 1.0 / n), size=n_boot).astype(float)


def _percentile(boots: np.ndarray, confidence: float) -> tuple[float, float]:
    lo, hi = np.quantile(boots, [(1.0 - confidence) / 2.0, (1.0 + confidence) / 2.0])
    return float(lo), float(hi)


# ------------------------------------------------------------------------------------------------------------
# Mean ± std
# ------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class MeanStd:
    """Mean and sample std (ddof=1) of per-run means; ``over`` names the runs the std is taken over."""

    mean: float
    std: float
    n: int  # number of runs the std is over
    over: str  # "training seeds" or "evaluation seeds"
    note: str = ""

    def to_dict(self) -> dict[str, Any]:
        return _to_dict(self)


def mean_std(matrix: Any, over: str = "train") -> MeanStd:
    """The paper's "mean ± std": the std (ddof=1) over the per-training-seed means.

    ``over="train"``: each training seed's mean over all its (evaluation seed, route) runs, then the mean and
    sample std (N - 1) of those T means. ``over="eval"``: the same over evaluation seeds (each evaluation
    seed's mean over training seeds and routes); used for experts, which have one training run. The mean is
    the same either way (the grand mean of the matrix). Fewer than two runs: std is NaN.
    """
    label = "training seeds" if over == "train" else "evaluation seeds"
    if over not in ("train", "eval"):
        raise ValueError(f"over must be 'train' or 'eval', got {over!r}")
    x = _matrix(matrix)
    if x is None:
        return MeanStd(NAN, NAN, 0, label, "no results")
    per_run = x.mean(axis=(1, 2)) if over == "train" else x.mean(axis=(0, 2))
    n = int(per_run.size)
    if n < 2:
        return MeanStd(float(per_run.mean()), NAN, n, label, f"one run over {label}: no spread")
    return MeanStd(float(per_run.mean()), float(per_run.std(ddof=1)), n, label)


# ------------------------------------------------------------------------------------------------------------
# Hierarchical bootstrap CI of the mean
# ------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Interval:
    """A point estimate and its percentile bootstrap interval."""

    point: float
    low: float
    high: float
    confidence: float
    n_boot: int
    note: str = ""

    def excludes(self, value: float = 0.0) -> bool:
        return bool(self.low > value or self.high < value)

    def to_dict(self) -> dict[str, Any]:
        return _to_dict(self)


def bootstrap_ci(
    matrix: Any,
    n_boot: int = DEFAULT_N_BOOT,
    seed: SeedLike = 0,
    confidence: float = DEFAULT_CONFIDENCE,
) -> Interval:
    """Hierarchical (two-way) bootstrap percentile CI of the grand mean of a (T, E, R) score matrix.

    Evaluation seeds are first averaged within each (training seed, route), giving Y of shape (T, R). Each
    replicate draws T training seeds and, independently, R routes with replacement and takes the mean of Y
    over the drawn rows and columns (a crossed design: routes are shared by all training runs). Vectorised
    with multinomial draw counts: mean_b = sum_t sum_r c_bt Y_tr k_br / (T R). The interval is the
    ``(1 - confidence) / 2`` and ``(1 + confidence) / 2`` quantiles of the replicates.

    One training seed: only routes vary (noted); one route: only training seeds vary (noted); one of each:
    no interval (NaN). Constant data gives a zero-width interval at the mean.
    """
    x = _matrix(matrix)
    if x is None:
        return Interval(NAN, NAN, NAN, confidence, n_boot, "no results")
    y = x.mean(axis=1)
    t, r = y.shape
    point = float(y.mean())
    if t == 1 and r == 1:
        return Interval(
            point, NAN, NAN, confidence, n_boot, "one training seed and one route: nothing to resample"
        )
    rng = _rng(seed)
    ct = _resample_counts(rng, t, n_boot)
    cr = _resample_counts(rng, r, n_boot)
    boots = ((ct @ y) * cr).sum(axis=1) / (t * r)
    boots = np.clip(boots, y.min(), y.max())  # a bootstrap mean lies in [min, max]: removes rounding dust
    low, high = _percentile(boots, confidence)
    notes = []
    if t == 1:
        notes.append("one training seed: the interval reflects route sampling only")
    if r == 1:
        notes.append("one route: the interval reflects training-seed sampling only")
    return Interval(point, low, high, confidence, n_boot, "; ".join(notes))


# ------------------------------------------------------------------------------------------------------------
# Paired per-route difference
# ------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PairedDifference:
    """A − B per route (each method averaged over its training and evaluation seeds), with CI and tests.

    ``wilcoxon_p`` and ``t_p`` treat the routes as the paired units (two-sided); they ignore the spread
    between training seeds, which only the bootstrap interval ``ci`` includes.
    """

    per_route: tuple[float, ...]  # A − B of each route, in the matrices' route order
    mean: float
    ci: Interval
    sd_route: float  # sample std (ddof=1) of the per-route differences
    n_routes: int
    n_train_a: int
    n_train_b: int
    wilcoxon_stat: float
    wilcoxon_p: float
    t_stat: float
    t_p: float
    note: str = ""  # everything below and the interval's note
    test_note: str = ""  # why a paired test is missing

    def to_dict(self) -> dict[str, Any]:
        d = _to_dict(self)
        d["ci"] = self.ci.to_dict()
        return d


def _nan_difference(
    note: str, n_boot: int, confidence: float, shape: tuple[int, int, int]
) -> PairedDifference:
    empty = Interval(NAN, NAN, NAN, confidence, n_boot, note)
    return PairedDifference((), NAN, empty, NAN, *shape, NAN, NAN, NAN, NAN, note, note)


def _paired_interval(
    xa: np.ndarray,
    xb: np.ndarray,
    ya: np.ndarray,
    yb: np.ndarray,
    d: np.ndarray,
    mean: float,
    n_boot: int,
    seed: SeedLike,
    confidence: float,
) -> tuple[Interval, list[str]]:
    """The bootstrap interval of :func:`paired_difference` (routes shared, training seeds of each method
    drawn independently) and its notes; degenerate cases (nothing varies, nothing to resample) named."""
    (ta, r), tb = ya.shape, yb.shape[0]
    if bool(np.ptp(np.concatenate([xa.ravel(), xb.ravel()])) == 0):
        ci = Interval(mean, mean, mean, confidence, n_boot, "every score of both methods is the same")
        return ci, [ci.note]
    if r == 1 and ta == 1 and tb == 1:
        ci = Interval(
            mean, NAN, NAN, confidence, n_boot, "one route and one training seed each: nothing to resample"
        )
        return ci, [ci.note]
    rng = _rng(seed)
    cr = _resample_counts(rng, r, n_boot)
    ca = _resample_counts(rng, ta, n_boot)
    cb = _resample_counts(rng, tb, n_boot)
    boots = ((ca @ ya) * cr).sum(axis=1) / (ta * r) - ((cb @ yb) * cr).sum(axis=1) / (tb * r)
    low, high = _percentile(boots, confidence)
    sub = []
    if r == 1:
        sub.append("one route: the interval reflects training-seed sampling only")
    if ta == 1 and tb == 1:
        sub.append("one training seed each: the interval reflects route sampling only")
    return Interval(mean, low, high, confidence, n_boot, "; ".join(sub)), sub


def _paired_tests(d: np.ndarray, sd_route: float) -> tuple[float, float, float, float, list[str]]:
    """(Wilcoxon statistic, its p, t statistic, its p, notes) of the per-route differences against 0;
    NaN where a test cannot run (fewer than two routes, no nonzero difference, no spread for the t-test)."""
    w_stat = w_p = t_stat = t_p = NAN
    test_notes: list[str] = []
    if len(d) < 2:
        test_notes.append("one route: no paired test")
    elif not np.any(d != 0):
        test_notes.append("every per-route difference is 0: no paired test")
    else:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            w = sps.wilcoxon(d)
            w_stat, w_p = float(w.statistic), float(w.pvalue)
            if sd_route > 0:
                t = sps.ttest_1samp(d, 0.0)
                t_stat, t_p = float(t.statistic), float(t.pvalue)
            else:
                test_notes.append("per-route differences all equal: no t-test")
    return w_stat, w_p, t_stat, t_p, test_notes


def paired_difference(
    a: Any,
    b: Any,
    n_boot: int = DEFAULT_N_BOOT,
    seed: SeedLike = 0,
    confidence: float = DEFAULT_CONFIDENCE,
) -> PairedDifference:
    """Paired per-route difference A − B of two (T_a, E_a, R) and (T_b, E_b, R) matrices on the same routes.

    d_r = mean of A over its training and evaluation seeds on route r, minus the same for B; the estimate is
    mean_r d_r. Bootstrap: each replicate draws the R routes (shared by both methods, which keeps the
    pairing) and, independently, T_a training seeds of A and T_b of B, all with replacement. The Wilcoxon
    signed-rank test (``scipy.stats.wilcoxon``, zero differences dropped) and the one-sample t-test of the
    d_r against 0 are two-sided; with fewer than two routes, or no nonzero difference, they are NaN.
    """
    xa, xb = _matrix(a), _matrix(b)
    if xa is None or xb is None:
        which = "A" if xa is None else "B"
        return _nan_difference(f"no results for method {which}", n_boot, confidence, (0, 0, 0))
    if xa.shape[2] != xb.shape[2]:
        raise ValueError(f"paired matrices need the same routes, got {xa.shape[2]} and {xb.shape[2]}")
    ya, yb = xa.mean(axis=1), xb.mean(axis=1)  # (T, R): evaluation seeds averaged within route
    ta, r = ya.shape
    tb = yb.shape[0]
    d = ya.mean(axis=0) - yb.mean(axis=0)
    mean = float(d.mean())
    ci, notes = _paired_interval(xa, xb, ya, yb, d, mean, n_boot, seed, confidence)
    sd_route = float(d.std(ddof=1)) if r >= 2 else NAN
    w_stat, w_p, t_stat, t_p, test_notes = _paired_tests(d, sd_route)
    return PairedDifference(
        per_route=tuple(float(v) for v in d),
        mean=mean,
        ci=ci,
        sd_route=sd_route,
        n_routes=r,
        n_train_a=ta,
        n_train_b=tb,
        wilcoxon_stat=w_stat,
        wilcoxon_p=w_p,
        t_stat=t_stat,
        t_p=t_p,
        note="; ".join(notes + test_notes),
        test_note="; ".join(test_notes),
    )


# ------------------------------------------------------------------------------------------------------------
# Probability of improvement
# ------------------------------------------------------------------------------------------------------------


def prob_improvement(x: Any, y: Any) -> float:
    """P(X > Y) over all pairs of runs: mean_ij ([x_i > y_j] + 0.5 [x_i == y_j]) (Agarwal et al. 2021).

    ``x`` and ``y`` are one score per training run (any lengths >= 1); NaN when either is empty.
    """
    xs, ys = np.asarray(x, dtype=float).ravel(), np.asarray(y, dtype=float).ravel()
    if xs.size == 0 or ys.size == 0:
        return NAN
    gt = xs[:, None] > ys[None, :]
    eq = xs[:, None] == ys[None, :]
    return float((gt + 0.5 * eq).mean())


@dataclass(frozen=True)
class ProbabilityOfImprovement:
    """P(A > B) over pairs of training runs (each run's mean score), with its bootstrap interval."""

    value: float
    ci: Interval
    n_a: int
    n_b: int
    note: str = ""

    def to_dict(self) -> dict[str, Any]:
        d = _to_dict(self)
        d["ci"] = self.ci.to_dict()
        return d


def probability_of_improvement(
    a: Any,
    b: Any,
    n_boot: int = DEFAULT_N_BOOT,
    seed: SeedLike = 0,
    confidence: float = DEFAULT_CONFIDENCE,
) -> ProbabilityOfImprovement:
    """P(A > B): :func:`prob_improvement` of the per-training-run mean scores of two matrices (same routes).

    Bootstrap: each replicate draws the R routes (shared, so both methods' run scores are recomputed on the
    same resampled suite) and, independently, the training runs of each method, all with replacement;
    P_b = sum_ij c_bi K_bij k_bj / (T_a T_b) with K the pairwise win (1) / tie (0.5) matrix.
    """
    xa, xb = _matrix(a), _matrix(b)
    if xa is None or xb is None:
        which = "A" if xa is None else "B"
        empty = Interval(NAN, NAN, NAN, confidence, n_boot, f"no results for method {which}")
        return ProbabilityOfImprovement(NAN, empty, 0, 0, empty.note)
    if xa.shape[2] != xb.shape[2]:
        raise ValueError(f"matrices need the same routes, got {xa.shape[2]} and {xb.shape[2]}")
    ya, yb = xa.mean(axis=1), xb.mean(axis=1)
    ta, r = ya.shape
    tb = yb.shape[0]
    value = prob_improvement(ya.mean(axis=1), yb.mean(axis=1))
    notes = []
    if ta == 1 and tb == 1:
        notes.append("one training run each: P is 0, 0.5 or 1")
    if ta == 1 and tb == 1 and r == 1:
        ci = Interval(value, NAN, NAN, confidence, n_boot, "one route and one run each: nothing to resample")
        return ProbabilityOfImprovement(value, ci, ta, tb, "; ".join([*notes, ci.note]))
    rng = _rng(seed)
    cr = _resample_counts(rng, r, n_boot)
    ca = _resample_counts(rng, ta, n_boot)
    cb = _resample_counts(rng, tb, n_boot)
    sa = cr @ ya.T / r  # (B, T_a): each run's mean over the resampled routes
    sb = cr @ yb.T / r
    k = (sa[:, :, None] > sb[:, None, :]) + 0.5 * (sa[:, :, None] == sb[:, None, :])
    boots = np.einsum("bi,bij,bj->b", ca, k, cb) / (ta * tb)
    low, high = _percentile(boots, confidence)
    ci = Interval(value, low, high, confidence, n_boot, "; ".join(notes))
    return ProbabilityOfImprovement(value, ci, ta, tb, "; ".join(notes))


# ------------------------------------------------------------------------------------------------------------
# Variance split: training seed vs evaluation seed
# ------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class VarianceSplit:
    """Variance components of the per-(training seed, evaluation seed) mean score [score units²].

    ``var_eval_total = var_eval + var_residual`` is everything not due to the training seed; shares are
    fractions of ``var_train + var_eval + var_residual``.
    """

    var_train: float
    var_eval: float
    var_residual: float
    var_eval_total: float
    share_train: float
    share_eval: float
    share_residual: float
    share_eval_total: float
    n_train: int
    n_eval: int
    note: str = ""

    def to_dict(self) -> dict[str, Any]:
        return _to_dict(self)


def variance_split(matrix: Any) -> VarianceSplit:
    """Two-way random-effects (crossed, one value per cell) ANOVA estimates, method of moments, clipped at 0.

    M[t, e] = the mean over routes of training seed t under evaluation seed e, modelled as
    mu + a_t + b_e + eps_te. With row means M_t., column means M_.e and grand mean M..:
    MS_T = E sum_t (M_t. - M..)² / (T - 1), MS_E = T sum_e (M_.e - M..)² / (E - 1),
    MS_R = sum_te (M_te - M_t. - M_.e + M..)² / ((T - 1)(E - 1));
    var_train = max((MS_T - MS_R) / E, 0), var_eval = max((MS_E - MS_R) / T, 0), var_residual = MS_R.
    Needs T >= 2 and E >= 2 (else NaN); all-equal cells give NaN shares ("no variance").
    """
    x = _matrix(matrix)
    if x is None:
        return VarianceSplit(NAN, NAN, NAN, NAN, NAN, NAN, NAN, NAN, 0, 0, "no results")
    m = x.mean(axis=2)
    t, e = m.shape
    if t < 2 or e < 2:
        why = "one training seed" if t < 2 else "one evaluation seed"
        return VarianceSplit(NAN, NAN, NAN, NAN, NAN, NAN, NAN, NAN, t, e, f"{why}: components not separable")
    grand = m.mean()
    rows, cols = m.mean(axis=1), m.mean(axis=0)
    ms_t = e * float(((rows - grand) ** 2).sum()) / (t - 1)
    ms_e = t * float(((cols - grand) ** 2).sum()) / (e - 1)
    ms_r = float(((m - rows[:, None] - cols[None, :] + grand) ** 2).sum()) / ((t - 1) * (e - 1))
    dust = _DUST * max(float(np.abs(m).max()) ** 2, 1.0)
    var_t, var_e, var_r = ((v if v > dust else 0.0) for v in ((ms_t - ms_r) / e, (ms_e - ms_r) / t, ms_r))
    total = var_t + var_e + var_r
    if total == 0:
        return VarianceSplit(var_t, var_e, var_r, var_e + var_r, NAN, NAN, NAN, NAN, t, e, "no variance")
    return VarianceSplit(
        var_t,
        var_e,
        var_r,
        var_e + var_r,
        var_t / total,
        var_e / total,
        var_r / total,
        (var_e + var_r) / total,
        t,
        e,
    )


# ------------------------------------------------------------------------------------------------------------
# Minimum detectable difference and verdict
# ------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class MinimumDetectable:
    """The smallest true mean difference detected with probability ``power`` at two-sided level ``alpha``."""

    value: float
    se: float
    sd_route: float
    sd_train_a: float
    sd_train_b: float
    n_routes: int
    n_train_a: int
    n_train_b: int
    alpha: float
    power: float
    note: str = ""

    def to_dict(self) -> dict[str, Any]:
        return _to_dict(self)


MDE_FORMULA = (
    "MDE = (z_{1-alpha/2} + z_{power}) * SE, "
    "SE = sqrt(sd_route^2 / R + sd_train_a^2 / T_a + sd_train_b^2 / T_b): sd_route = std (ddof=1) of the "
    "per-route paired differences over R routes; sd_train_x = std (ddof=1) of method x's per-training-seed "
    "mean scores over its T_x seeds (route x seed interaction enters both terms, so the SE errs on the "
    "large side)"
)


def minimum_detectable_difference(
    sd_route: float,
    n_routes: int,
    sd_train_a: float,
    n_train_a: int,
    sd_train_b: float,
    n_train_b: int,
    alpha: float = DEFAULT_ALPHA,
    power: float = DEFAULT_POWER,
) -> MinimumDetectable:
    """See :data:`MDE_FORMULA`. NaN (with a note) when an SD is unknown or every SD is 0."""
    z = float(sps.norm.ppf(1.0 - alpha / 2.0) + sps.norm.ppf(power))

    def result(value: float, se: float, note: str = "") -> MinimumDetectable:
        return MinimumDetectable(
            value=value,
            se=se,
            sd_route=float(sd_route),
            sd_train_a=float(sd_train_a),
            sd_train_b=float(sd_train_b),
            n_routes=int(n_routes),
            n_train_a=int(n_train_a),
            n_train_b=int(n_train_b),
            alpha=alpha,
            power=power,
            note=note,
        )

    if min(n_routes, n_train_a, n_train_b) < 2:
        return result(NAN, NAN, "needs at least two routes and two training seeds per method")
    if not all(math.isfinite(v) for v in (sd_route, sd_train_a, sd_train_b)):
        return result(NAN, NAN, "an SD is unknown")
    se = math.sqrt(sd_route**2 / n_routes + sd_train_a**2 / n_train_a + sd_train_b**2 / n_train_b)
    if se == 0:
        return result(NAN, se, "no variability in the scores")
    return result(z * se, se)


def mde_from_matrices(
    a: Any, b: Any, alpha: float = DEFAULT_ALPHA, power: float = DEFAULT_POWER
) -> MinimumDetectable:
    """:func:`minimum_detectable_difference` with the SDs observed in two (T, E, R) matrices (same routes)."""
    xa, xb = _matrix(a), _matrix(b)
    if xa is None or xb is None:
        return MinimumDetectable(NAN, NAN, NAN, NAN, NAN, 0, 0, 0, alpha, power, "no results for one method")
    d = xa.mean(axis=(0, 1)) - xb.mean(axis=(0, 1))
    runs_a, runs_b = xa.mean(axis=(1, 2)), xb.mean(axis=(1, 2))

    def sd(v: np.ndarray) -> float:
        return float(v.std(ddof=1)) if v.size >= 2 else NAN

    return minimum_detectable_difference(
        sd(d), int(d.size), sd(runs_a), int(runs_a.size), sd(runs_b), int(runs_b.size), alpha, power
    )


# ------------------------------------------------------------------------------------------------------------
# Planning: the design a target difference needs
# ------------------------------------------------------------------------------------------------------------

PLAN_FORMULA = (
    "per method, the (T, R) matrix of per-route means over the evaluation seeds, Y_trm = mu_m + rho_rm + "
    "tau_tm + eps_trm, by method of moments clipped at 0: var_eps = the two-way residual mean square, "
    "var_tau = var(row means) - var_eps / R; the paired route term var_delta = var(d_r) - var_eps_a / T_a - "
    "var_eps_b / T_b, d_r = A's route mean - B's; MDE(T, R) = (z_{1-alpha/2} + z_{power}) * sqrt(var_delta "
    "/ R + (var_tau_a + var_tau_b) / T + (var_eps_a + var_eps_b) / (T R)) for T training seeds per method "
    "and R routes (new routes and seeds from the same populations)"
)


@dataclass(frozen=True)
class DesignPlan:
    """Variance components of a paired comparison (see :data:`PLAN_FORMULA`) [score units²], the MDE they
    give at the observed design and on a grid of larger ones, and the smallest grid design reaching
    ``target`` (None when none on the grid does)."""

    var_delta: float
    var_tau_a: float
    var_tau_b: float
    var_eps_a: float
    var_eps_b: float
    n_routes: int
    n_train_a: int
    n_train_b: int
    mde_observed: float
    target: float
    grid: tuple[tuple[int, int, float], ...]  # (T, R, MDE)
    smallest: tuple[int, int, float] | None  # (T, R, MDE) of routes_needed with the fewest route runs T x R
    alpha: float
    power: float
    note: str = ""
    # components whose estimate came out negative and were set to 0 ("delta", "tau_a", "tau_b")
    clipped: tuple[str, ...] = ()
    routes_needed: tuple[
        tuple[int, int | None], ...
    ] = ()  # (T, the fewest routes reaching target; None: none)

    def mde(self, n_train: int, n_routes: int) -> float:
        return _plan_mde(self, n_train, n_routes)

    def to_dict(self) -> dict[str, Any]:
        out = _to_dict(self)
        out["grid"] = [list(g) for g in self.grid]
        out["smallest"] = list(self.smallest) if self.smallest is not None else None
        out["routes_needed"] = [list(n) for n in self.routes_needed]
        return out


def _plan_mde(plan: DesignPlan, n_train: int, n_routes: int) -> float:
    z = float(sps.norm.ppf(1.0 - plan.alpha / 2.0) + sps.norm.ppf(plan.power))
    var = (
        plan.var_delta / n_routes
        + (plan.var_tau_a + plan.var_tau_b) / n_train
        + (plan.var_eps_a + plan.var_eps_b) / (n_train * n_routes)
    )
    return z * math.sqrt(var)


def _components(y: np.ndarray) -> tuple[float, float]:
    """(var_tau, var_eps) of one method's (T, R) matrix by two-way ANOVA, one value per cell; var_tau
    unclipped (negative when the seed means vary less than the residual implies)."""
    t, r = y.shape
    grand, rows, cols = y.mean(), y.mean(axis=1), y.mean(axis=0)
    ms_res = float(((y - rows[:, None] - cols[None, :] + grand) ** 2).sum()) / ((t - 1) * (r - 1))
    var_tau = float(rows.var(ddof=1)) - ms_res / r
    return var_tau, ms_res


def plan_design(
    a: Any,
    b: Any,
    target: float = 5.0,
    train_grid: Sequence[int] = (5, 10, 20, 40),
    route_factors: Sequence[int] = (1, 2, 4, 8, 16),
    alpha: float = DEFAULT_ALPHA,
    power: float = DEFAULT_POWER,
) -> DesignPlan:
    """How large a study of this comparison must be to detect ``target`` (see :data:`PLAN_FORMULA`): the
    components from two (T, E, R) matrices on the same routes, the MDE at T in ``train_grid`` (per method)
    and R = the observed routes x ``route_factors``. Needs T >= 2 per method and R >= 2 (else NaN, a note).
    """
    xa, xb = _matrix(a), _matrix(b)
    empty = DesignPlan(NAN, NAN, NAN, NAN, NAN, 0, 0, 0, NAN, target, (), None, alpha, power)
    if xa is None or xb is None:
        return replace(empty, note="no results for one method")
    ya, yb = xa.mean(axis=1), xb.mean(axis=1)  # (T, R): the evaluation seeds averaged
    (ta, r), tb = ya.shape, yb.shape[0]
    if min(ta, tb, r) < 2:
        note = "needs at least two routes and two training seeds per method"
        return replace(empty, n_routes=r, n_train_a=ta, n_train_b=tb, note=note)
    tau_a, eps_a = _components(ya)
    tau_b, eps_b = _components(yb)
    d = ya.mean(axis=0) - yb.mean(axis=0)
    raw = {"delta": float(d.var(ddof=1)) - eps_a / ta - eps_b / tb, "tau_a": tau_a, "tau_b": tau_b}
    clipped = tuple(name for name, value in raw.items() if value < 0)  # method of moments: set to 0
    delta, tau_a, tau_b = (max(raw[k], 0.0) for k in ("delta", "tau_a", "tau_b"))
    plan = DesignPlan(delta, tau_a, tau_b, eps_a, eps_b, r, ta, tb, NAN, target, (), None, alpha, power)
    z = float(sps.norm.ppf(1.0 - alpha / 2.0) + sps.norm.ppf(power))
    observed = z * math.sqrt(delta / r + tau_a / ta + tau_b / tb + eps_a / (ta * r) + eps_b / (tb * r))
    grid = tuple((t, r * f, _plan_mde(plan, t, r * f)) for t in train_grid for f in route_factors)
    # per T, the fewest routes R with MDE(T, R) <= target: delta / R + tau / T + eps / (T R) <= (target / z)^2
    budget = (target / z) ** 2
    needed: list[tuple[int, int | None]] = []
    for t in train_grid:
        room = budget - (tau_a + tau_b) / t
        need = (delta + (eps_a + eps_b) / t) / room if room > 0 else math.inf
        routes = max(2, math.ceil(need - 1e-9)) if math.isfinite(need) else None
        while routes is not None and _plan_mde(plan, t, routes) > target:  # the ceiling's rounding
            routes += 1
        needed.append((t, routes))
    reaching = [(t, rr, _plan_mde(plan, t, rr)) for t, rr in needed if rr is not None]
    smallest = min(reaching, key=lambda g: (g[0] * g[1], g[0])) if reaching else None
    note = "" if delta + tau_a + tau_b + eps_a + eps_b > 0 else "no variability in the scores"
    return DesignPlan(
        delta,
        tau_a,
        tau_b,
        eps_a,
        eps_b,
        r,
        ta,
        tb,
        observed,
        target,
        grid,
        smallest,
        alpha,
        power,
        note,
        clipped,
        tuple(needed),
    )


@dataclass(frozen=True)
class Verdict:
    """``status``: "resolved", "not resolved" or "undetermined"; ``direction`` e.g. "DTCP better"."""

    status: str
    direction: str | None
    sentence: str

    def to_dict(self) -> dict[str, Any]:
        return _to_dict(self)


def verdict(
    mean: float,
    low: float,
    high: float,
    mde: float,
    a_name: str = "DTCP",
    b_name: str = "TCP",
    unit: str = "DS",
    confidence: float = DEFAULT_CONFIDENCE,
    ci_note: str = "",
    mde_note: str = "",
    design_note: str = "",
) -> Verdict:
    """The plain sentence: resolved (the CI of A − B excludes 0, and which way) or not at this budget.

    ``mean``, ``low``, ``high``: the paired difference A − B and its interval; ``mde``: the minimum
    detectable difference (NaN when not estimable, ``mde_note`` says why); ``ci_note`` explains a missing
    interval. A non-empty ``design_note`` (see :func:`design_too_small`) withholds the verdict: a bootstrap
    over one route, or over a single training seed, ignores a source of variation, so no claim is made.
    """
    pct = f"{100 * confidence:g}%"
    if design_note and math.isfinite(mean):
        return Verdict(
            "undetermined",
            None,
            f"Undetermined: {design_note}; {a_name} − {b_name} = {mean:+.2f} {unit} on this data.",
        )
    if not all(math.isfinite(v) for v in (mean, low, high)):
        why = f": {ci_note}" if ci_note else ""
        return Verdict("undetermined", None, f"Undetermined: no interval for {a_name} − {b_name}{why}.")
    ci = f"{a_name} − {b_name} = {mean:+.2f} {unit}, {pct} CI [{low:+.2f}, {high:+.2f}]"
    if low > 0:
        return Verdict("resolved", f"{a_name} better", f"Resolved: {a_name} better than {b_name} ({ci}).")
    if high < 0:
        return Verdict("resolved", f"{b_name} better", f"Resolved: {b_name} better than {a_name} ({ci}).")
    if math.isfinite(mde):
        budget = f"smallest detectable difference ≈ {mde:.1f} {unit}"
    else:
        budget = "smallest detectable difference not estimable" + (f": {mde_note}" if mde_note else "")
    return Verdict("not resolved", None, f"Not resolved at this budget ({budget}): {ci} includes 0.")


def design_too_small(n_routes: int, n_train_a: int, n_train_b: int) -> str:
    """Why a verdict cannot be given on this grid ('' when it can): it needs at least two routes and two
    training seeds per method, the smallest grid whose interval includes both sources of variation."""
    if n_routes >= 2 and n_train_a >= 2 and n_train_b >= 2:
        return ""
    routes = f"{n_routes} route" + ("" if n_routes == 1 else "s")
    return (
        "a verdict needs at least two routes and two training seeds per method "
        f"(this grid: {routes}, {n_train_a} and {n_train_b} training seeds)"
    )
