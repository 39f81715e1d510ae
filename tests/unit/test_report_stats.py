"""Report statistics on small hand-built score matrices (train seeds x eval seeds x routes), exact answers."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats as sps

from dtcp_bench.report.stats import (
    bootstrap_ci,
    design_too_small,
    mde_from_matrices,
    mean_std,
    minimum_detectable_difference,
    paired_difference,
    plan_design,
    prob_improvement,
    probability_of_improvement,
    variance_split,
    verdict,
)

Z_975 = 1.959963984540054  # standard normal quantiles, by table
Z_80 = 0.8416212335729143

# 2 training seeds x 2 evaluation seeds x 3 routes.
# seed 0: (60 + 80 + 100 + 40 + 60 + 80) / 6 = 70; seed 1: (70 + 90 + 50 + 50 + 70 + 30) / 6 = 60.
# eval seed 0: (60 + 80 + 100 + 70 + 90 + 50) / 6 = 75; eval seed 1: (40 + 60 + 80 + 50 + 70 + 30) / 6 = 55.
MATRIX = np.array(
    [
        [[60.0, 80.0, 100.0], [40.0, 60.0, 80.0]],
        [[70.0, 90.0, 50.0], [50.0, 70.0, 30.0]],
    ]
)


# ------------------------------------------------------------------------------------------------------------
# mean ± std
# ------------------------------------------------------------------------------------------------------------


def test_mean_std_is_over_per_training_seed_means() -> None:
    m = mean_std(MATRIX)
    assert m.mean == 65.0
    assert m.std == pytest.approx(math.sqrt(((70 - 65) ** 2 + (60 - 65) ** 2) / 1))  # ddof=1
    assert (m.n, m.over, m.note) == (2, "training seeds", "")


def test_mean_std_over_evaluation_seeds_for_experts() -> None:
    m = mean_std(MATRIX, over="eval")
    assert m.mean == 65.0
    assert m.std == pytest.approx(math.sqrt((10**2 + 10**2) / 1))
    assert m.over == "evaluation seeds"


def test_mean_std_degenerate_inputs_give_nan_with_a_reason() -> None:
    one = mean_std(MATRIX[:1])
    assert one.mean == 70.0 and math.isnan(one.std) and "no spread" in one.note
    missing = mean_std(None)
    assert math.isnan(missing.mean) and missing.note == "no results"
    with pytest.raises(ValueError, match="shape"):
        mean_std(np.zeros((2, 3)))


# ------------------------------------------------------------------------------------------------------------
# Hierarchical bootstrap CI
# ------------------------------------------------------------------------------------------------------------


def test_bootstrap_ci_is_deterministic_given_the_seed_and_contains_the_mean() -> None:
    a = bootstrap_ci(MATRIX, n_boot=2000, seed=7)
    b = bootstrap_ci(MATRIX, n_boot=2000, seed=7)
    assert a == b
    varied = np.random.default_rng(0).uniform(0, 100, size=(5, 3, 10))  # many distinct replicate means
    assert bootstrap_ci(varied, 500, seed=1) == bootstrap_ci(varied, 500, seed=1)
    assert bootstrap_ci(varied, 500, seed=1).low != bootstrap_ci(varied, 500, seed=2).low
    assert a.point == 65.0
    assert a.low < a.point < a.high
    assert a.low >= 30.0 and a.high <= 100.0  # a resampled mean stays inside the data's range


def test_bootstrap_ci_collapses_to_a_point_for_constant_data() -> None:
    ci = bootstrap_ci(np.full((3, 2, 4), 42.5), n_boot=500, seed=0)
    assert (ci.point, ci.low, ci.high) == (42.5, 42.5, 42.5)


def test_bootstrap_ci_of_two_routes_has_the_exact_percentile_ends() -> None:
    """One seed, routes [0, 10]: the resampled mean is 0, 5 or 10 with probability 1/4, 1/2, 1/4."""
    ci = bootstrap_ci(np.array([[[0.0, 10.0]]]), n_boot=4000, seed=0)
    assert (ci.point, ci.low, ci.high) == (5.0, 0.0, 10.0)
    assert "route sampling only" in ci.note


def test_bootstrap_ci_averages_evaluation_seeds_within_routes() -> None:
    """Eval-seed noise that cancels within each route leaves nothing to resample: a point interval."""
    # (2 train, 2 eval, 2 routes); seed 1 scores route 0 as 40 then 60 over eval seeds, route 1 as 60 then 40.
    x = np.array([[[50.0, 50.0], [50.0, 50.0]], [[40.0, 60.0], [60.0, 40.0]]])
    ci = bootstrap_ci(x, n_boot=200, seed=0)
    assert (ci.low, ci.high) == (50.0, 50.0)


def test_bootstrap_ci_with_nothing_to_resample_is_nan() -> None:
    ci = bootstrap_ci(np.array([[[70.0], [80.0]]]), n_boot=100, seed=0)
    assert ci.point == 75.0 and math.isnan(ci.low) and math.isnan(ci.high)
    assert "nothing to resample" in ci.note
    assert math.isnan(bootstrap_ci(None).point)


# ------------------------------------------------------------------------------------------------------------
# Paired difference
# ------------------------------------------------------------------------------------------------------------


def _with_route_means(route_means: list[float], noise: list[list[float]]) -> np.ndarray:
    """A (T, E, R) matrix whose mean over (T, E) on route r is route_means[r]: noise sums to 0 over (T, E)."""
    n = np.asarray(noise, dtype=float)
    assert n.sum() == 0
    return np.asarray(route_means)[None, None, :] + n[:, :, None]


def test_paired_difference_per_route_mean_and_tests() -> None:
    d = [1.0, 2.0, 3.0, 4.0, 5.0]
    a = _with_route_means([10 + v for v in d], [[1.0, -1.0], [-2.0, 2.0]])
    b = _with_route_means([10.0] * 5, [[3.0, -3.0, 0.0]])  # one training seed, three eval seeds
    pd_ = paired_difference(a, b, n_boot=1000, seed=0)
    assert pd_.per_route == pytest.approx(tuple(d))
    assert pd_.mean == pytest.approx(3.0)
    assert pd_.sd_route == pytest.approx(math.sqrt(2.5))
    assert (pd_.n_routes, pd_.n_train_a, pd_.n_train_b) == (5, 2, 1)
    # Wilcoxon signed-rank, n=5, all differences positive: exact two-sided p = 2 / 2^5.
    assert pd_.wilcoxon_p == pytest.approx(2 / 32)
    assert pd_.wilcoxon_stat == 0.0
    t = 3.0 / (math.sqrt(2.5) / math.sqrt(5))
    assert pd_.t_stat == pytest.approx(t)
    assert pd_.t_p == pytest.approx(2 * sps.t.sf(t, df=4))
    assert pd_.ci.low <= pd_.mean <= pd_.ci.high


def test_paired_difference_ci_is_deterministic_and_resolves_a_clear_gap() -> None:
    a = MATRIX + 30.0
    first = paired_difference(a, MATRIX, n_boot=1000, seed=3)
    assert first == paired_difference(a, MATRIX, n_boot=1000, seed=3)
    assert first.mean == pytest.approx(30.0)
    assert first.ci.low > 0


def test_paired_difference_degenerate_inputs() -> None:
    missing = paired_difference(None, MATRIX)
    assert math.isnan(missing.mean) and "no results" in missing.note
    same = paired_difference(np.full((2, 2, 3), 50.0), np.full((2, 2, 3), 50.0), n_boot=100)
    assert (same.mean, same.ci.low, same.ci.high) == (0.0, 0.0, 0.0)
    assert math.isnan(same.wilcoxon_p) and math.isnan(same.t_p) and "0" in same.note
    one_route = paired_difference(MATRIX[:, :, :1], MATRIX[:, :, 1:2], n_boot=100)
    assert one_route.mean == pytest.approx(60.0 - 80.0)
    assert math.isnan(one_route.sd_route) and math.isnan(one_route.wilcoxon_p)
    assert "one route" in one_route.note
    single = paired_difference(np.array([[[70.0]]]), np.array([[[60.0]]]))
    assert single.mean == 10.0 and math.isnan(single.ci.low) and "nothing to resample" in single.ci.note


# ------------------------------------------------------------------------------------------------------------
# Probability of improvement
# ------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("x", "y", "expected"),
    [
        ([3.0, 4.0], [1.0, 2.0], 1.0),  # every pair won
        ([1.0, 2.0], [3.0, 4.0], 0.0),  # every pair lost
        ([1.0, 3.0], [2.0, 2.0], 0.5),  # half won, half lost
        ([5.0, 5.0], [5.0, 5.0], 0.5),  # all ties count one half
        ([2.0, 1.0], [1.0], 0.75),  # one win, one tie
    ],
)
def test_prob_improvement_of_known_orderings(x: list[float], y: list[float], expected: float) -> None:
    assert prob_improvement(x, y) == expected


def test_probability_of_improvement_on_matrices() -> None:
    better = probability_of_improvement(MATRIX + 50.0, MATRIX, n_boot=500, seed=0)
    assert (better.value, better.ci.low, better.ci.high) == (1.0, 1.0, 1.0)
    worse = probability_of_improvement(MATRIX, MATRIX + 50.0, n_boot=500, seed=0)
    assert (worse.value, worse.ci.low, worse.ci.high) == (0.0, 0.0, 0.0)
    # Run means: MATRIX (70, 60) vs MATRIX[::-1] + 5 (65, 75): 70 > 65, 70 < 75, 60 < 65, 60 < 75.
    mixed = probability_of_improvement(MATRIX, MATRIX[::-1] + 5.0, n_boot=500, seed=0)
    assert mixed.value == 0.25 and (mixed.n_a, mixed.n_b) == (2, 2)
    assert mixed == probability_of_improvement(MATRIX, MATRIX[::-1] + 5.0, n_boot=500, seed=0)
    assert math.isnan(probability_of_improvement(MATRIX, None).value)


# ------------------------------------------------------------------------------------------------------------
# Variance split
# ------------------------------------------------------------------------------------------------------------


def test_variance_split_with_no_evaluation_variance_is_all_training() -> None:
    # per-(train, eval) means: seed 0 -> 20, 20; seed 1 -> 40, 40 (routes differ, but average out).
    x = np.array([[[10.0, 20.0, 30.0]] * 2, [[30.0, 40.0, 50.0]] * 2])
    v = variance_split(x)
    assert (v.share_train, v.share_eval_total, v.var_eval, v.var_residual) == (1.0, 0.0, 0.0, 0.0)
    assert v.var_train == 200.0  # sample variance of (20, 40)


def test_variance_split_with_no_training_variance_is_all_evaluation() -> None:
    x = np.array([[[20.0], [40.0], [60.0]]] * 3)  # every training seed: 20, 40, 60 over eval seeds
    v = variance_split(x)
    assert (v.share_train, v.share_eval, v.share_eval_total) == (0.0, 1.0, 1.0)
    assert v.var_eval == 400.0


def test_variance_split_two_by_two_by_hand() -> None:
    """M = [[1, 3], [5, 11]]: grand 5, rows 2, 8, columns 3, 7, residuals [[1, -1], [-1, 1]].

    MS_T = 2 (9 + 9) = 36, MS_E = 2 (4 + 4) = 16, MS_R = 4; var_train = (36 - 4) / 2 = 16,
    var_eval = (16 - 4) / 2 = 6, var_residual = 4; total 26.
    """
    v = variance_split(np.array([[1.0, 3.0], [5.0, 11.0]])[:, :, None])
    assert (v.var_train, v.var_eval, v.var_residual, v.var_eval_total) == (16.0, 6.0, 4.0, 10.0)
    assert v.share_train == pytest.approx(16 / 26)
    assert v.share_eval_total == pytest.approx(10 / 26)


def test_variance_split_clips_negative_components_at_zero() -> None:
    v = variance_split(np.array([[0.0, 10.0], [10.0, 0.0]])[:, :, None])  # pure interaction
    assert (v.var_train, v.var_eval, v.var_residual, v.share_residual) == (0.0, 0.0, 100.0, 1.0)


def test_variance_split_degenerate_inputs() -> None:
    assert math.isnan(variance_split(MATRIX[:1]).var_train)
    assert "one training seed" in variance_split(MATRIX[:1]).note
    assert "one evaluation seed" in variance_split(MATRIX[:, :1]).note
    flat = variance_split(np.full((2, 2, 3), 7.0))
    assert flat.var_train == 0.0 and math.isnan(flat.share_train) and flat.note == "no variance"


# ------------------------------------------------------------------------------------------------------------
# Minimum detectable difference and verdict
# ------------------------------------------------------------------------------------------------------------


def test_mde_formula_on_known_sds() -> None:
    # SE = sqrt(2^2 / 4 + 2^2 / 4 + 2^2 / 2) = sqrt(1 + 1 + 2) = 2
    m = minimum_detectable_difference(2.0, 4, 2.0, 4, 2.0, 2)
    assert m.se == 2.0
    assert m.value == pytest.approx((Z_975 + Z_80) * 2.0, rel=1e-12)
    assert m.note == ""
    # route spread only: SE = 4 / sqrt(4) = 2
    assert minimum_detectable_difference(4.0, 4, 0.0, 5, 0.0, 5).value == pytest.approx(2 * (Z_975 + Z_80))


def test_mde_degenerate_inputs_are_nan_with_a_reason() -> None:
    assert "two training seeds" in minimum_detectable_difference(2.0, 4, math.nan, 1, 2.0, 4).note
    zero = minimum_detectable_difference(0.0, 4, 0.0, 4, 0.0, 4)
    assert math.isnan(zero.value) and zero.note == "no variability in the scores"
    assert math.isnan(mde_from_matrices(None, MATRIX).value)


def test_mde_from_matrices_uses_the_observed_sds() -> None:
    b = MATRIX
    a = MATRIX + np.array([0.0, 10.0, 20.0])  # paired differences 0, 10, 20 on the three routes
    m = mde_from_matrices(a, b)
    assert m.sd_route == pytest.approx(10.0)
    assert m.sd_train_a == pytest.approx(math.sqrt(50.0)) and m.sd_train_b == pytest.approx(math.sqrt(50.0))
    se = math.sqrt(100.0 / 3 + 50.0 / 2 + 50.0 / 2)
    assert m.se == pytest.approx(se)
    assert m.value == pytest.approx((Z_975 + Z_80) * se)


# A: 2 training seeds x 1 evaluation seed x 2 routes. Grand mean 30, seed means 15 / 45, route means 20 / 40;
# residuals +5, -5, -5, +5 -> residual mean square 100 / 1; var(seed means) = 450 -> var_tau = 450 - 100 / 2.
PLAN_A = np.array([[[10.0, 20.0]], [[30.0, 60.0]]])
# B: seed means 0 / 10, no residual: var_eps = 0, var_tau = 50. d_r = (20 - 5, 40 - 5) = (15, 35): var 200,
# so var_delta = 200 - 100 / 2 - 0 / 2 = 150.
PLAN_B = np.array([[[0.0, 0.0]], [[10.0, 10.0]]])


def test_plan_design_components_by_hand() -> None:
    plan = plan_design(PLAN_A, PLAN_B, target=40.0, train_grid=(2, 4), route_factors=(1, 2))
    assert (plan.var_eps_a, plan.var_tau_a) == pytest.approx((100.0, 400.0))
    assert (plan.var_eps_b, plan.var_tau_b) == pytest.approx((0.0, 50.0))
    assert plan.var_delta == pytest.approx(150.0)
    z = Z_975 + Z_80
    # at the observed design T = 2, R = 2: 150 / 2 + 450 / 2 + 100 / 4 = 325
    assert plan.mde_observed == pytest.approx(z * math.sqrt(325.0))
    # the conservative MDE counts var_eps_a / (T R) = 25 twice: 325 + 25
    assert mde_from_matrices(PLAN_A, PLAN_B).se ** 2 == pytest.approx(350.0)
    mdes = {(t, r): m for t, r, m in plan.grid}
    assert mdes[(2, 4)] == pytest.approx(z * math.sqrt(150 / 4 + 450 / 2 + 100 / 8))  # 46.5
    assert mdes[(4, 2)] == pytest.approx(z * math.sqrt(150 / 2 + 450 / 4 + 100 / 8))  # 39.6
    assert mdes[(4, 4)] == pytest.approx(z * 12.5)
    assert plan.smallest == (4, 2, pytest.approx(mdes[(4, 2)]))  # 8 route runs, fewer than (4, 4)'s 16
    # T = 2: 450 / 2 alone exceeds (40 / z)^2 = 203.9, no R reaches 40; T = 4: R >= (150 + 100/4) / 91.4
    assert plan.routes_needed == ((2, None), (4, 2))
    assert plan.mde(4, 4) == pytest.approx(z * 12.5)
    assert plan_design(PLAN_A, PLAN_B, target=1.0, train_grid=(2,), route_factors=(1,)).smallest is None
    assert plan.clipped == ()


def test_plan_design_names_the_components_it_sets_to_zero() -> None:
    # seed means 20 and 20 but residuals -10, +10, +10, -10 (mean square 400): var_tau = 0 - 400 / 2 < 0
    crossed = np.array([[[10.0, 30.0]], [[30.0, 10.0]]])
    plan = plan_design(crossed, PLAN_B)
    assert plan.var_tau_a == 0.0 and plan.var_eps_a == pytest.approx(400.0)
    # route differences (20 - 5, 20 - 5) do not vary: var_delta = 0 - 400 / 2 - 0 < 0 as well
    assert plan.clipped == ("delta", "tau_a") and plan.var_delta == 0.0


def test_plan_design_averages_evaluation_seeds_and_refuses_small_grids() -> None:
    repeated = np.concatenate([PLAN_A - 1.0, PLAN_A + 1.0], axis=1)  # two eval seeds averaging to PLAN_A
    assert plan_design(repeated, PLAN_B).var_delta == pytest.approx(150.0)
    small = plan_design(PLAN_A[:1], PLAN_B)
    assert math.isnan(small.mde_observed) and "two training seeds" in small.note and small.grid == ()
    assert plan_design(None, PLAN_B).note == "no results for one method"


def test_verdict_in_both_directions_and_unresolved() -> None:
    better = verdict(5.0, 1.0, 9.0, 4.0)
    assert (better.status, better.direction) == ("resolved", "DTCP better")
    assert better.sentence == "Resolved: DTCP better than TCP (DTCP − TCP = +5.00 DS, 95% CI [+1.00, +9.00])."
    worse = verdict(-5.0, -9.0, -1.0, 4.0)
    assert (worse.status, worse.direction) == ("resolved", "TCP better")
    assert worse.sentence == "Resolved: TCP better than DTCP (DTCP − TCP = -5.00 DS, 95% CI [-9.00, -1.00])."
    open_ = verdict(1.0, -2.0, 4.0, 5.6)
    assert (open_.status, open_.direction) == ("not resolved", None)
    assert open_.sentence == (
        "Not resolved at this budget (smallest detectable difference ≈ 5.6 DS): "
        "DTCP − TCP = +1.00 DS, 95% CI [-2.00, +4.00] includes 0."
    )


def test_verdict_without_numbers_never_invents_one() -> None:
    no_ci = verdict(math.nan, math.nan, math.nan, math.nan, ci_note="no results for 'tcp'")
    assert no_ci.status == "undetermined"
    assert no_ci.sentence == "Undetermined: no interval for DTCP − TCP: no results for 'tcp'."
    no_mde = verdict(1.0, -2.0, 4.0, math.nan, mde_note="an SD is unknown")
    assert "smallest detectable difference not estimable: an SD is unknown" in no_mde.sentence
    assert "≈" not in no_mde.sentence


def test_verdict_is_withheld_on_a_grid_too_small_to_hold_both_sources_of_variation() -> None:
    assert design_too_small(16, 5, 5) == ""
    why = design_too_small(1, 2, 2)
    assert why == (
        "a verdict needs at least two routes and two training seeds per method "
        "(this grid: 1 route, 2 and 2 training seeds)"
    )
    v = verdict(20.0, 10.0, 30.0, math.nan, design_note=design_too_small(16, 1, 1))
    assert (v.status, v.direction) == ("undetermined", None)
    assert v.sentence == (
        "Undetermined: a verdict needs at least two routes and two training seeds per method "
        "(this grid: 16 routes, 1 and 1 training seeds); DTCP − TCP = +20.00 DS on this data."
    )
