"""The exact intervals of the held-out coverage's mean over units, by hand and by simulation: Clopper-Pearson for
0/1 values, the hedged-capital betting interval for values in [0, 1], and the hull ``estimate_coverage`` reports
(which few units, all covered, no longer collapse to [1, 1])."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from replay.calibration import Coverage
from replay.calibration.mean_ci import _bets, _rejected, betting_interval, clopper_pearson
from replay.calibration.units import estimate_coverage

# three values all 1: every bet is truncated to c / m = 1 / (2 m), the capital is (1 + (1 - m) / (2 m))^3, and
# half of it reaches 1 / 0.05 = 20 where (1 + 1 / m) / 2 = 40^(1/3)
ALL_ONE_3 = 1 / (2 * 40 ** (1 / 3) - 1)  # 0.171236


@pytest.mark.parametrize(
    ("k", "n", "expected"),
    [
        (3, 3, (0.025 ** (1 / 3), 1.0)),  # P(3 of 3 | p) = p^3 = 2.5 %
        (0, 3, (0.0, 1 - 0.025 ** (1 / 3))),
        (0, 1, (0.0, 0.975)),
        (1, 1, (0.025, 1.0)),
        (10, 10, (0.025 ** (1 / 10), 1.0)),
    ],
    ids=["3of3", "0of3", "0of1", "1of1", "10of10"],
)
def test_clopper_pearson_by_hand(k, n, expected):
    assert clopper_pearson(k, n) == pytest.approx(expected, abs=1e-12)


@pytest.mark.parametrize(("k", "n"), [(1, 2), (7, 19), (33, 40), (12, 100)])
def test_clopper_pearson_is_scipys_exact_interval(k, n):
    ci = stats.binomtest(k, n).proportion_ci(0.95, method="exact")
    assert clopper_pearson(k, n) == pytest.approx((ci.low, ci.high), abs=1e-12)


@pytest.mark.parametrize(
    ("values", "expected"),
    [
        ([1.0, 1.0, 1.0], (ALL_ONE_3, 1.0)),
        ([0.0, 0.0, 0.0], (0.0, 1 - ALL_ONE_3)),  # the mirror image
        # one value: the first bet is sqrt(2 ln 40 / (1 * 1/4)) = 5.43 (the priors), so 1 + 5.43 (1 - m) < 40
        # for every m >= 0: nothing is rejected
        ([1.0], (0.0, 1.0)),
    ],
    ids=["three-ones", "three-zeros", "one-value"],
)
def test_betting_interval_by_hand(values, expected):
    assert betting_interval(np.array(values)) == pytest.approx(expected, abs=1e-6)


def test_betting_bets_by_hand():
    # mu_0 = 1/2, var_0 = 1/4; after a 1: mu_1 = 3/4, var_1 = (1/4 + 1/16) / 2 = 5/32
    lam = _bets(np.array([1.0, 1.0, 1.0]), 0.95)
    assert lam[:2] == pytest.approx([np.sqrt(2 * np.log(40) / (3 / 4)), np.sqrt(2 * np.log(40) / (3 * 5 / 32))])


def test_betting_interval_edges_are_rejected_just_outside():
    x = np.random.default_rng(3).beta(8, 2, 25)
    lo, hi = betting_interval(x)
    assert 0 < lo < x.mean() < hi < 1
    rej = _rejected(x, _bets(x, 0.95), np.array([lo, lo + 1e-6, hi - 1e-6, hi]), 0.95)
    assert rej.tolist() == [True, False, False, True]


def test_betting_interval_rejects_values_outside_the_unit_interval():
    with pytest.raises(ValueError, match=r"in \[0, 1\]"):
        betting_interval(np.array([0.5, 1.2]))
    with pytest.raises(ValueError, match="k <= n"):
        clopper_pearson(4, 3)


@pytest.mark.parametrize(
    ("law", "mean"),
    [
        (lambda rng, n: rng.beta(9, 1, n), 0.9),
        (lambda rng, n: (rng.random(n) < 0.9).astype(float), 0.9),  # 0/1: the extreme case of [0, 1]
        (lambda rng, n: np.where(rng.random(n) < 0.1, 0.0, 0.98), 0.9 * 0.98),  # a rare unit with nothing covered
    ],
    ids=["beta", "bernoulli", "two-point"],
)
@pytest.mark.parametrize("n", [4, 20])
def test_betting_interval_covers_at_least_95_percent(law, mean, n):
    rng = np.random.default_rng([7, n])
    reps = 400
    miss = sum(not (lo <= mean <= hi) for lo, hi in (betting_interval(law(rng, n)) for _ in range(reps)))
    # at most 5 % missed: one-sided binomial test at 0.1 %
    assert stats.binom.sf(miss - 1, reps, 0.05) > 1e-3, miss


@pytest.mark.parametrize(
    ("coverage", "exact"),
    [(Coverage.AGENT, (0.025 ** (1 / 3), 1.0)), (Coverage.INSTANCE, (ALL_ONE_3, 1.0))],
    ids=["agent", "instance"],
)
def test_few_units_all_covered_are_not_a_point(coverage, exact):
    # three test units, every prediction covered: the bootstrap alone says [1, 1]
    covered, units = np.ones(9, bool), np.repeat(["a", "b", "c"], 3)
    est = estimate_coverage(covered, units, coverage, np.random.default_rng(0), n_boot=500)
    assert est.coverage == 1.0 and est.ci_95 == pytest.approx(exact, abs=1e-6)


def test_many_units_keep_the_bootstrap_where_it_is_wider():
    # 0/1 values of 200 units: Clopper-Pearson and the percentile bootstrap nearly agree; the hull holds both
    rng = np.random.default_rng(5)
    covered = rng.random(200) < 0.8
    units = np.arange(200)
    est = estimate_coverage(covered, units, Coverage.AGENT, np.random.default_rng(0))
    cp = clopper_pearson(int(covered.sum()), 200)
    assert est.ci_95[0] <= cp[0] and est.ci_95[1] >= cp[1]
    assert est.ci_95[1] - est.ci_95[0] == pytest.approx(cp[1] - cp[0], rel=0.1)
