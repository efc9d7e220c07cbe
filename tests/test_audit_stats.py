"""Hand-checkable tests of the audit's bootstrap: weights, ratio means, intervals, weighted copula, verdicts."""

from __future__ import annotations

import math

import numpy as np
import pytest

from replay.audit.intervals import Multiplicity, _jointly_bounded, percentile_intervals, symmetric_intervals
from replay.audit.recalibration import critical_time_from_radii, prepare_copula, weighted_copula_radii
from replay.audit.resampling import ratio_means, ratio_means_se, stratified_unit_weights, unit_sums
from replay.audit.verdicts import Verdict, coverage_shortfall, verdict
from replay.calibration import Method, calibrate
from scipy.stats import norm


def _paired_ci(x_a, x_b, unit, resamples=2000, seed=0, mode=Multiplicity.PER_COMPARISON):
    """CI on mean(x_b) - mean(x_a) by the audit's unit bootstrap (one stratum)."""
    n_units = int(unit.max()) + 1
    w = stratified_unit_weights(np.zeros(n_units, np.int64), resamples, np.random.default_rng(seed))
    counts = unit_sums(unit, n_units, np.ones((unit.size, 1)))
    sa, sb = unit_sums(unit, n_units, x_a[:, None]), unit_sums(unit, n_units, x_b[:, None])
    ones = np.ones((1, n_units))
    d = ratio_means(ones, sb, counts)[0] - ratio_means(ones, sa, counts)[0]
    ds = ratio_means(w, sb, counts) - ratio_means(w, sa, counts)
    return symmetric_intervals(d, ds, 0.95, mode)


def test_weights_are_counts_within_strata():
    strata = np.array([0, 0, 0, 1, 1, 2])
    w = stratified_unit_weights(strata, 500, np.random.default_rng(3))
    assert w.shape == (500, 6)
    assert np.all(w[:, :3].sum(axis=1) == 3) and np.all(w[:, 3:5].sum(axis=1) == 2) and np.all(w[:, 5] == 1)
    assert np.all(w == np.round(w)) and w.min() >= 0
    # each unit of a stratum of 3 is drawn 1 time per resample on average
    assert abs(w[:, 0].mean() - 1.0) < 0.1


def test_seeded_determinism():
    strata = np.array([0, 1, 1, 2, 2, 2])
    a = stratified_unit_weights(strata, 50, np.random.default_rng(11))
    b = stratified_unit_weights(strata, 50, np.random.default_rng(11))
    c = stratified_unit_weights(strata, 50, np.random.default_rng(12))
    assert np.array_equal(a, b) and not np.array_equal(a, c)


def test_known_difference_of_means_recovered():
    rng = np.random.default_rng(0)
    unit = np.repeat(np.arange(200), 5)
    x_a = rng.normal(1.0, 1.0, unit.size)
    x_b = x_a + 0.5 + rng.normal(0, 0.2, unit.size)
    iv = _paired_ci(x_a, x_b, unit)
    assert iv.lo[0] < 0.5 < iv.hi[0]
    assert abs(iv.diff[0] - 0.5) < 0.05
    assert verdict(iv.lo[0], iv.hi[0], lower_is_better=True) is Verdict.WORSE


def test_ci_width_shrinks_like_one_over_sqrt_n():
    rng = np.random.default_rng(1)
    widths = []
    for n_units in (50, 200, 800):
        unit = np.repeat(np.arange(n_units), 4)
        x_a = rng.normal(0, 1, unit.size)
        x_b = rng.normal(0, 1, unit.size)
        iv = _paired_ci(x_a, x_b, unit)
        widths.append(iv.hi[0] - iv.lo[0])
        # the normal-theory width of a mean of n_units independent unit differences
        unit_diff = (x_b - x_a).reshape(n_units, 4).mean(axis=1)
        assert widths[-1] == pytest.approx(2 * 1.96 * unit_diff.std() / np.sqrt(n_units), rel=0.1)
    assert widths[0] > widths[1] > widths[2]
    assert widths[0] / widths[2] == pytest.approx(4.0, rel=0.35)


def test_paired_narrower_than_unpaired():
    """Shared per-unit effects cancel in the paired difference; resampling the releases apart keeps them."""
    rng = np.random.default_rng(2)
    unit = np.repeat(np.arange(100), 6)
    shared = rng.normal(0, 3.0, 100)[unit]  # a hard agent is hard for both releases
    x_a = shared + rng.normal(0, 0.3, unit.size)
    x_b = shared + 0.2 + rng.normal(0, 0.3, unit.size)
    paired = _paired_ci(x_a, x_b, unit)
    n_units = 100
    counts = unit_sums(unit, n_units, np.ones((unit.size, 1)))
    rng_w = np.random.default_rng(5)
    w_a = stratified_unit_weights(np.zeros(n_units, np.int64), 2000, rng_w)
    w_b = stratified_unit_weights(np.zeros(n_units, np.int64), 2000, rng_w)
    ds = ratio_means(w_b, unit_sums(unit, n_units, x_b[:, None]), counts) - ratio_means(w_a, unit_sums(unit, n_units, x_a[:, None]), counts)
    unpaired = symmetric_intervals(paired.diff, ds, 0.95, Multiplicity.PER_COMPARISON)
    assert paired.lo[0] > 0  # detected
    assert unpaired.lo[0] < 0  # lost in the agents' spread
    assert (paired.hi[0] - paired.lo[0]) * 5 < unpaired.hi[0] - unpaired.lo[0]


def test_cluster_bootstrap_is_wider_than_instance_bootstrap():
    rng = np.random.default_rng(4)
    unit = np.repeat(np.arange(60), 20)
    x_a = np.zeros(unit.size)
    x_b = rng.normal(0, 1, 60)[unit] + rng.normal(0, 0.1, unit.size)  # strongly clustered
    by_unit = _paired_ci(x_a, x_b, unit)
    by_instance = _paired_ci(x_a, x_b, np.arange(unit.size))
    assert (by_unit.hi[0] - by_unit.lo[0]) > 3 * (by_instance.hi[0] - by_instance.lo[0])


def test_simultaneous_intervals_are_wider_and_hold_familywise():
    rng = np.random.default_rng(6)
    ds = rng.normal(size=(4000, 20))
    per = symmetric_intervals(np.zeros(20), ds, 0.95, Multiplicity.PER_COMPARISON)
    sim = symmetric_intervals(np.zeros(20), ds, 0.95, Multiplicity.SIMULTANEOUS)
    assert np.all(sim.hi > per.hi)
    # independent comparisons: the adjusted level is Sidak's 0.95 ** (1 / 20)
    assert sim.per_comparison_level == pytest.approx(0.95 ** (1 / 20), abs=0.002)
    inside = np.all(np.abs(ds) <= sim.hi[None, :], axis=1)
    assert inside.mean() == pytest.approx(0.95, abs=0.01)


@pytest.mark.parametrize(
    ("lo", "hi", "lower", "expected"),
    [
        (0.1, 0.2, True, Verdict.WORSE),
        (-0.2, -0.1, True, Verdict.BETTER),
        (0.1, 0.2, False, Verdict.BETTER),
        (-0.2, 0.1, True, Verdict.NO_CHANGE),
        (float("nan"), 0.1, True, Verdict.INSUFFICIENT_DATA),
        (-np.inf, -0.1, True, Verdict.BETTER),
        (0.1, np.inf, True, Verdict.WORSE),
        (-np.inf, 0.1, True, Verdict.NO_CHANGE),
        (-np.inf, np.inf, True, Verdict.INSUFFICIENT_DATA),
    ],
    ids=["worse", "better", "longer-is-better", "straddles", "nan", "one-sided-better", "one-sided-worse",
         "one-sided-straddles", "unbounded"],
)
def test_verdict_table(lo, hi, lower, expected):
    assert verdict(lo, hi, lower) is expected


def test_identical_releases_have_zero_width_intervals():
    ds = np.zeros((300, 3))
    iv = symmetric_intervals(np.zeros(3), ds, 0.95, Multiplicity.SIMULTANEOUS)
    assert iv.lo.tolist() == [0.0, 0.0, 0.0] and iv.hi.tolist() == [0.0, 0.0, 0.0]


def test_many_infinite_resamples_give_an_unbounded_interval():
    ds = np.where(np.arange(100)[:, None] < 10, np.inf, np.random.default_rng(0).normal(size=(100, 1)))
    iv = symmetric_intervals(np.zeros(1), ds, 0.95, Multiplicity.PER_COMPARISON)
    assert not iv.valid[0] and np.isnan(iv.hi[0])


def test_coverage_shortfall_accounts_for_the_finite_sample_spread():
    # n2 = 20 at alpha 0.1: a valid calibration lands at 0.8 quite often (Beta(19, 2) sd ~ 0.064)
    fail, _ = coverage_shortfall(np.array([0.80]), np.array([0.0]), np.array([0.1]), np.array([20]), 0.95)
    assert not fail[0]
    fail, _ = coverage_shortfall(np.array([0.80]), np.array([0.0]), np.array([0.1]), np.array([5000]), 0.95)
    assert fail[0]


@pytest.mark.parametrize("shape", [(9, 4, 1, 1), (40, 30, 3, 4), (200, 150, 6, 20)], ids=["design-example-size", "small", "demo-like"])
def test_weighted_copula_matches_calibrate(shape):
    n1, n2, k, t = shape
    rng = np.random.default_rng(n1)
    e1, e2 = rng.normal(size=(n1, k, t, 2)), rng.normal(size=(n2, k, t, 2))
    m1 = np.ones((n1, k), bool)
    m2 = rng.random((n2, k)) < 0.8
    m2[:, 0] = True
    e2 = np.where(m2[:, :, None, None], e2, np.nan)
    prep = prepare_copula(e1, m1, e2, m2)
    alphas = (0.6, 0.2, 0.1, 0.05)
    w1 = np.vstack([np.ones(n1), rng.integers(0, 3, n1)])
    w2 = np.vstack([np.ones(n2), rng.integers(0, 3, n2)])
    q = weighted_copula_radii(prep, w1, w2, alphas)
    i1, i2 = np.repeat(np.arange(n1), w1[1].astype(int)), np.repeat(np.arange(n2), w2[1].astype(int))
    for a_i, alpha in enumerate(alphas):
        unit = calibrate(e1, m1, e2, m2, alpha, Method.COPULA)
        assert np.array_equal(q[0, a_i, :, 0], unit.q_s_m) and np.array_equal(q[0, a_i, :, 1], unit.q_d_m)
        rep = calibrate(e1[i1], m1[i1], e2[i2], m2[i2], alpha, Method.COPULA)  # weights = repeated data
        assert np.array_equal(q[1, a_i, :, 0], rep.q_s_m) and np.array_equal(q[1, a_i, :, 1], rep.q_d_m)


def test_weighted_copula_design_example():
    """DESIGN.md's hand example with the interpolated CDF (G_s(e) = e, G_d(e) = e / 10 inside D1's range; scores
    2.5, 4.5, 8.5, 9.25): radii (4.5, 45) at alpha 0.6, (8.5, 85) at 0.4, (9.5, 95) at 0.2 (in the tail: scales
    2 and 20, the rank-4 score 9 + 0.25), infinite at 0.1 (rank 5 of 4 units)."""
    d1 = np.array([[i, 10.0 * i] for i in range(1, 10)])[:, None, None, :]
    d2 = np.array([[2.5, 15], [4.5, 45], [8.5, 25], [1.5, 95]])[:, None, None, :]
    prep = prepare_copula(d1, np.ones((9, 1), bool), d2, np.ones((4, 1), bool))
    q = weighted_copula_radii(prep, np.ones((1, 9)), np.ones((1, 4)), (0.6, 0.4, 0.2, 0.1))
    assert q[0, 0, 0].tolist() == [4.5, 45.0] and q[0, 1, 0].tolist() == [8.5, 85.0]
    assert np.allclose(q[0, 2, 0], [9.5, 95.0], rtol=1e-15) and np.isinf(q[0, 3]).all()
    # A resample without the D1 row (4, 40) and with (5, 50) twice: the knots (3, 3), (5, 5), so G_s(4) = 3 + 2 / 2
    # = 4 and the rank-2 score of (4.5, 45) is 3 + 2 * 1.5 / 2 = 4.5 again: radii (4.5, 45), as on the repeated data
    w1 = np.array([[1, 1, 1, 0, 2, 1, 1, 1, 1]])
    q = weighted_copula_radii(prep, w1, np.ones((1, 4)), (0.6,))
    rows = np.repeat(np.arange(9), w1[0])
    rep = calibrate(d1[rows], np.ones((9, 1), bool), d2, np.ones((4, 1), bool), 0.6, Method.COPULA)
    assert q[0, 0, 0].tolist() == [4.5, 45.0] == [rep.q_s_m[0], rep.q_d_m[0]]
    # A resample without the D1 row (9, 90) and with (8, 80) twice: W1 = 9, k = 3, the top values 7, 8, 8 over 6
    # (70, 80, 80 over 60) give scales 5/3 and 50/3 above the maxima 8 and 80. The D2 scores are 2.5, 4.5,
    # 9 + 0.5 / (5/3) = 9.3 (s of (8.5, 25) in the tail) and 9 + 15 / (50/3) = 9.9; the rank 3 at alpha 0.4 is
    # 9.3, so z* = 0.3: radii (8 + 0.5, 80 + 5).
    w1 = np.array([[1, 1, 1, 1, 1, 1, 1, 2, 0]])
    q = weighted_copula_radii(prep, w1, np.ones((1, 4)), (0.4, 0.2))
    assert np.allclose(q[0, 0, 0], [8.5, 85.0], rtol=1e-12) and np.allclose(q[0, 1, 0], [9.5, 95.0], rtol=1e-12)
    rows = np.repeat(np.arange(9), w1[0])
    rep = calibrate(d1[rows], np.ones((9, 1), bool), d2, np.ones((4, 1), bool), 0.4, Method.COPULA)
    assert np.array_equal(q[0, 0, 0], [rep.q_s_m[0], rep.q_d_m[0]])


def test_critical_time_from_radii():
    q = np.array([[0.5, 1.0, 2.0, 3.0], [0.1, 0.1, 0.1, 0.1], [np.inf] * 4])
    # c = e^2, r = 0.5: a step is unreliable once w > 2 (w = 2 gives exactly 0.5); inf is unreliable at once
    assert critical_time_from_radii(q, np.exp(2.0), 0.5, 0.5).tolist() == [1.5, 2.0, 0.0]


def test_ratio_means_se_is_the_linearised_cluster_se():
    rng = np.random.default_rng(8)
    sums, counts = rng.normal(size=(7, 2)), rng.integers(1, 5, size=(7, 2)).astype(float)
    w = np.vstack([np.ones(7), rng.integers(0, 3, 7)])
    m, se = ratio_means_se(w, sums, counts)
    for r in range(2):  # by hand: r = sum(w s) / sum(w c), var = sum(w (s - r c)^2) / sum(w c)^2
        ratio = (w[r] @ sums) / (w[r] @ counts)
        var = (w[r] @ (sums - ratio * counts) ** 2) / (w[r] @ counts) ** 2
        assert np.allclose(m[r], ratio) and np.allclose(se[r], np.sqrt(var))
    # a difference with no spread at all (every unit exactly at the ratio) has se exactly 0
    _, se0 = ratio_means_se(np.ones((1, 3)), np.array([[2.0], [4.0], [6.0]]), np.array([[1.0], [2.0], [3.0]]))
    assert se0[0, 0] == 0.0


def _aa_false_rate(n_units: int, studentised: bool, replicates: int = 1000, seed: int = 0) -> float:
    """Per-comparison false rate on ``replicates`` synthetic A/A data sets at once (one per column).

    Each data set: ``n_units`` clusters of 1-15 instances, a shared per-cluster effect and instance noise,
    no difference between the releases; the audit's cluster bootstrap of the paired ratio mean, 95 %.
    """
    rng = np.random.default_rng(seed)
    counts = rng.integers(1, 16, size=(n_units, replicates)).astype(float)
    sums = rng.normal(size=(n_units, replicates)) * counts * 0.8 + rng.normal(size=(n_units, replicates)) * np.sqrt(counts)
    w = stratified_unit_weights(np.zeros(n_units, np.int64), 1000, rng)
    d, se = ratio_means_se(np.ones((1, n_units)), sums, counts)
    d_star, se_star = ratio_means_se(w, sums, counts)
    args = (se[0], se_star) if studentised else ()
    iv = symmetric_intervals(d[0], d_star, 0.95, Multiplicity.PER_COMPARISON, *args)
    assert iv.valid.all()
    return float(((iv.lo > 0) | (iv.hi < 0)).mean())


@pytest.mark.parametrize("n_units", [12, 25, 60])
def test_studentised_interval_false_rate_is_nominal(n_units):
    """1000 replicates: the false rate is inside the 99 % binomial band around 5 % (0.033-0.068)."""
    rate = _aa_false_rate(n_units, studentised=True)
    assert 0.033 <= rate <= 0.068, rate


def test_plain_bootstrap_interval_under_covers_with_few_clusters():
    """Why the point metrics are studentised: with 12 clusters the plain interval is false ~9 % of the time."""
    assert _aa_false_rate(12, studentised=False) > 0.075


def test_simultaneous_family_keeps_the_finite_comparisons():
    rng = np.random.default_rng(9)
    ds = rng.normal(size=(2000, 4))
    ds[:300, 3] = np.inf  # 15 % infinite: cannot be bounded within the family's budget
    ds[:20, 2] = np.inf  # 1 %: fits the budget (2.5 % for confidence 0.95)
    sim = symmetric_intervals(np.zeros(4), ds, 0.95, Multiplicity.SIMULTANEOUS)
    assert sim.valid.tolist() == [True, True, True, False]
    inside = np.all(np.abs(ds[:, :3]) <= sim.hi[None, :3], axis=1)
    assert inside.mean() >= 0.95
    inf = np.isinf(ds)
    assert _jointly_bounded(inf, np.ones(4, bool), 0.025).tolist() == [True, True, True, False]


@pytest.mark.parametrize(
    ("n", "alpha", "guarantee", "level"),
    [(20, 0.05, "marginal", 0.99), (20, 0.1, "marginal", 0.999), (150, 0.1, "marginal", 0.975),
     (50, 0.05, "pac", 0.99), (150, 0.1, "pac", 0.975)],
    ids=["n20-a0.05-marginal", "n20-a0.1-marginal-simultaneous", "n150-a0.1-marginal", "n50-a0.05-pac", "n150-a0.1-pac"],
)
def test_coverage_shortfall_has_its_nominal_false_rate_under_the_conformal_law(n, alpha, guarantee, level):
    """A valid calibration's coverage is Beta(k, n + 1 - k) at the rank it used, plus the test units' noise: the
    test flags it at its nominal rate (within a 99.9 % binomial band), for the marginal and the PAC rank alike,
    also where the law is skewed (small n, high rank) and a normal approximation would flag too often."""
    from replay.calibration import conformal_rank, pac_rank

    rng = np.random.default_rng(n + int(1000 * alpha))
    k = pac_rank(n, alpha, 0.1) if guarantee == "pac" else conformal_rank(n, alpha)
    draws, se = 200_000, 0.02
    cov = rng.beta(k, n + 1 - k, draws) + rng.normal(0.0, se, draws)
    m = np.full(draws, 1)
    fail, z = coverage_shortfall(cov, se * m, alpha * m, n * m, level, k * m)
    nominal = 1.0 - level
    band = 3.3 * math.sqrt(nominal * (1 - nominal) / draws)
    assert abs(fail.mean() - nominal) <= band, (fail.mean(), nominal)
    assert np.array_equal(fail, norm.cdf(z) < nominal)


def test_coverage_shortfall_under_pac_tests_the_pac_rank():
    """150 units at alpha 0.1, delta 0.1: the PAC rank is 141, whose coverage is Beta(141, 10) (mean 0.934, below
    0.9 with probability < 0.1). A band measured at 0.88 +- 0.01 is far below that law: a shortfall. Judged against
    the marginal rank (136: mean 0.901), it is not."""
    from replay.calibration import pac_rank

    k = pac_rank(150, 0.1, 0.1)
    assert k == 141
    args = (np.array([0.88]), np.array([0.01]), np.array([0.1]), np.array([150]), 0.975)
    assert coverage_shortfall(*args, np.array([k]))[0][0]
    assert not coverage_shortfall(*args)[0][0]
    # nothing to test: a rank beyond the units, or no measured coverage
    fail, z = coverage_shortfall(np.array([0.5, np.nan]), np.array([0.01, 0.01]), np.array([0.1, 0.1]),
                                 np.array([5, 150]), 0.975)
    assert not fail.any() and np.isnan(z).all()


# ----------------------------------------------------------------------------------------------------------
# Percentile intervals with infinite resamples (box area, critical times)
# ----------------------------------------------------------------------------------------------------------


def test_percentile_interval_orders_infinite_resamples():
    """+-inf resamples are ordered; NaN (inf - inf) counts against both decisions."""
    ds = np.concatenate([np.full(5, -np.inf), np.linspace(-10.0, -1.0, 195)])[:, None]  # 2.5 % baseline-infinite
    iv = percentile_intervals(np.array([-5.0]), ds, 0.95, Multiplicity.PER_COMPARISON)
    # at most floor(0.025 * 200) = 5 resamples beyond each bound: lo is the 6th smallest, hi the 6th largest
    assert iv.lo[0] == ds[5, 0] and iv.hi[0] == ds[-6, 0] and iv.valid[0]
    assert verdict(iv.lo[0], iv.hi[0], True) is Verdict.BETTER
    more = ds.copy()
    more[:6] = -np.inf  # 6 infinite resamples: the lower bound is unbounded, "better" still holds
    iv = percentile_intervals(np.array([-5.0]), more, 0.95, Multiplicity.PER_COMPARISON)
    assert iv.lo[0] == -np.inf and iv.hi[0] == ds[-6, 0] and verdict(iv.lo[0], iv.hi[0], True) is Verdict.BETTER
    undefined = ds.copy()
    undefined[-6:] = np.nan  # 6 undefined resamples count as >= 0 for "better": no upper bound
    iv = percentile_intervals(np.array([-5.0]), undefined, 0.95, Multiplicity.PER_COMPARISON)
    assert iv.hi[0] == np.inf or not iv.valid[0]
    assert verdict(iv.lo[0], iv.hi[0], True) is not Verdict.BETTER
    zero_ties = ds.copy()
    zero_ties[-6:] = 0.0  # ties at 0 also count against
    iv = percentile_intervals(np.array([-5.0]), zero_ties, 0.95, Multiplicity.PER_COMPARISON)
    assert iv.hi[0] == 0.0 and verdict(iv.lo[0], iv.hi[0], True) is Verdict.NO_CHANGE


def test_percentile_simultaneous_holds_familywise_with_infinite_resamples():
    rng = np.random.default_rng(12)
    ds = rng.normal(size=(4000, 20))
    ds[:400, 3] = np.inf  # 10 % infinite: ordered, so still part of the family
    ds[400:800, 4] = -np.inf
    ds[:300, 5] = np.nan  # 7.5 % undefined: beyond the family's budget, left out
    ds[1000:1004, 6] = np.nan  # 0.1 %: kept, and fewer than the 5 resamples allowed beyond each bound
    sim = percentile_intervals(np.zeros(20), ds, 0.95, Multiplicity.SIMULTANEOUS)
    per = percentile_intervals(np.zeros(20), ds, 0.95, Multiplicity.PER_COMPARISON)
    assert not sim.valid[5] and sim.valid[[0, 1, 2, 3, 4, 6]].all()
    assert sim.hi[3] == np.inf and np.isfinite(sim.lo[3]) and sim.lo[4] == -np.inf and np.isfinite(sim.hi[4])
    assert 0.995 < sim.per_comparison_level < 0.999 and np.all(sim.hi[[0, 1, 2]] > per.hi[[0, 1, 2]])
    keep = sim.valid
    x = ds[:, keep]
    inside = (x >= sim.lo[None, keep]) & (x <= sim.hi[None, keep])  # a NaN is never inside a finite bound
    assert inside.all(axis=1).mean() >= 0.95


def _synthetic_area_resamples(rng, n_units: int, alpha: float, effect: float, resamples: int = 200):
    """One synthetic paired calibration: observed and resampled box-area differences of two releases.

    ``n_units`` agents of 1-6 instances, half in D1 and half in D2; one mode, one step; heavy-tailed (t4)
    errors with a per-agent scale and a component shared by both releases (the same drive); the candidate's
    errors are ``effect`` times the baseline-like ones. Both are recalibrated per resample by the audit's
    weighted copula, as in ``replay.audit``.
    """
    sizes = rng.integers(1, 7, n_units)
    unit = np.repeat(np.arange(n_units), sizes)
    side = rng.permutation(np.arange(n_units) % 2)
    scale = np.exp(rng.normal(0, 0.5, n_units))[unit][:, None, None, None]
    shared = rng.standard_t(4, size=(unit.size, 1, 1, 2))
    e_a = scale * (0.5 * shared + 0.866 * rng.standard_t(4, size=shared.shape))
    e_b = effect * scale * (0.5 * shared + 0.866 * rng.standard_t(4, size=shared.shape))
    w = np.vstack([np.ones(n_units), stratified_unit_weights(side, resamples, rng)])
    d1, d2, mask = side[unit] == 0, side[unit] == 1, np.ones((unit.size, 1), bool)
    area = []
    for e in (e_a, e_b):
        q = weighted_copula_radii(prepare_copula(e[d1], mask[d1], e[d2], mask[d2]), w[:, unit[d1]], w[:, unit[d2]], (alpha,))
        with np.errstate(invalid="ignore"):
            area.append(4.0 * q[:, 0, 0, 0] * q[:, 0, 0, 1])
    with np.errstate(invalid="ignore"):
        diff = area[1] - area[0]
    return diff[0], diff[1:]


def _percentile_rates(n_units: int, alpha: float, effect: float, replicates: int, seed: int):
    rng = np.random.default_rng(seed)
    reps = [_synthetic_area_resamples(rng, n_units, alpha, effect) for _ in range(replicates)]  # one data set each
    d = np.array([r[0] for r in reps])
    ds = np.stack([r[1] for r in reps], axis=1)
    iv = percentile_intervals(d, ds, 0.95, Multiplicity.PER_COMPARISON)
    return iv, ds


def test_percentile_area_false_rate_is_at_most_nominal():
    """1000 synthetic A/A calibrations of 80 agents at alpha 0.1. The false rate of the 95 % percentile rule is at
    most the top of the 99 % binomial band around 5 % (0.068; measured ~1 %: conservative), and every comparison
    is decidable. No resampled radius is infinite: a resample whose level lies above D1's largest value reads it
    from the fitted tail (the rule's handling of infinite resamples is pinned by the tests above on constructed
    resamples)."""
    iv, ds = _percentile_rates(80, 0.1, 1.0, 1000, seed=20)
    assert np.isfinite(ds).all()
    false = float(((iv.lo > 0) | (iv.hi < 0)).mean())
    assert false <= 0.068, false
    assert iv.valid.all()


def test_percentile_area_decides_a_real_difference():
    """Candidate errors 1.5 times larger (area ~2.25 times): ``worse`` in a good share of 300 replicates (the
    symmetric interval, which reflects the skewed lower tail of the area difference into the upper bound: far
    fewer), ``better`` never."""
    iv, ds = _percentile_rates(80, 0.1, 1.5, 300, seed=21)
    sym = symmetric_intervals(iv.diff, ds, 0.95, Multiplicity.PER_COMPARISON)
    worse, worse_sym = (iv.lo > 0).mean(), (sym.lo > 0).mean()
    assert worse > 0.2 and worse > 2 * worse_sym and not (iv.hi < 0).any(), (worse, worse_sym)


@pytest.mark.parametrize(("coverage", "guarantee"), [("instance", "marginal"), ("agent", "marginal"), ("instance", "pac")])
def test_unit_level_weighted_copula_matches_the_runs_calibration(coverage, guarantee):
    """The audit's bootstrap ranks units as the run does: with unit weights the unit-level weighted copula
    (one score per D2 unit, the same drawn instance, marginal or PAC rank) gives calibrate_scenarios' radii
    exactly, per class and pooled; with bootstrap weights a unit's instances move together."""
    from replay.audit.compare import _unit_prep
    from replay.calibration import Coverage, Guarantee, calibrate_scenarios
    from replay.calibration.splits import split_groups
    from replay.model import SCENARIO_LABELS
    from replay.pipeline.evaluate import ALL_LABELS, CalibrationConfig

    rng = np.random.default_rng(5)
    n_units, k, t = 160, 3, 4
    sizes = rng.integers(1, 6, n_units)
    group = np.repeat(np.array([f"agent{i}" for i in range(n_units)]), sizes)
    n = group.size
    scale = np.exp(rng.normal(0, 0.4, n_units))[np.repeat(np.arange(n_units), sizes)]
    err = rng.standard_t(5, size=(n, k, t, 2)) * scale[:, None, None, None] * np.arange(1, t + 1)[None, None, :, None]
    mask = np.ones((n, k), bool)
    scenario = np.repeat(rng.integers(0, 2, n_units), sizes).astype(np.int64)
    cfg = CalibrationConfig(seed=3, coverage=Coverage(coverage), guarantee=Guarantee(guarantee), delta=0.2)
    split = split_groups(group, cfg.cal_fraction, cfg.d1_fraction, rng=np.random.default_rng(cfg.seed))
    alphas = (0.2, 0.1)
    ivs = calibrate_scenarios(err, mask, scenario, list(SCENARIO_LABELS), split.d1_idx, split.d2_idx, alphas, cfg.method,
                              units=group, coverage=cfg.coverage, guarantee=cfg.guarantee, delta=cfg.delta, seed=cfg.seed)

    class _Ev:  # what _unit_prep reads of an Evaluation
        pass

    ev, inst = _Ev(), _Ev()
    ev.split = split
    inst.err_sd_m, inst.mode_mask, inst.scenario, inst.group = err, mask, scenario, group
    finite = 0
    for lbl in ALL_LABELS[:2] + ("all",):
        s1, s2, prep = _unit_prep(inst, ev, lbl, cfg)
        q = weighted_copula_radii(prep, np.ones((1, s1.size)), np.ones((1, s2.size)), alphas, cfg.guarantee, cfg.delta)
        for a_i, alpha in enumerate(alphas):
            iv = ivs[(lbl, alpha)]
            assert np.array_equal(q[0, a_i, :, 0], iv.q_s_m) and np.array_equal(q[0, a_i, :, 1], iv.q_d_m), (lbl, alpha)
            finite += iv.is_finite
    assert finite >= 2  # the comparison is not only between infinite radii
