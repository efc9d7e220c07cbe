"""Unit-level conformal, by hand: the PAC rank against the binomial tail, one score per unit, coverage per unit,
the copula ranked over units, no silent fallback, PAC's larger sample, and the calibration file's new fields."""

from __future__ import annotations

import json
import math
from fractions import Fraction
from pathlib import Path

import jsonschema
import numpy as np
import pytest

from replay.calibration import (
    POOLED_SCENARIO,
    CalibrationFile,
    CalibrationSet,
    CalibrationStatus,
    Coverage,
    Guarantee,
    Interval,
    Method,
    calibrate,
    calibrate_scenarios,
    conformal_rank,
    n_needed_for_rank,
    n_needed_pac,
    pac_rank,
)
from replay.calibration.units import estimate_coverage, unit_coverage, unit_scores
from replay.errors import CalibrationError
from replay.io.calibration_file import load_calibration, save_calibration

SCHEMA_PATH = Path(__file__).resolve().parents[1] / "schemas" / "uqreplay.Calibration.json"

# ----------------------------------------------------------------------------------------------------------
# PAC rank: the smallest k with P(Bin(n, 1 - alpha) >= k) <= delta
# ----------------------------------------------------------------------------------------------------------


def _tail(n: int, k: int, p: Fraction) -> Fraction:
    """P(Bin(n, p) >= k), exactly."""
    return sum((math.comb(n, j) * p**j * (1 - p) ** (n - j) for j in range(k, n + 1)), Fraction(0))


def _pac_rank_by_hand(n: int, alpha: Fraction, delta: Fraction) -> int:
    return next((k for k in range(1, n + 1) if _tail(n, k, 1 - alpha) <= delta), n + 1)


@pytest.mark.parametrize(
    ("n", "alpha", "delta", "rank"),
    [
        # P(Bin(5, 1/2) >= 4) = (5 + 1) / 32 = 0.1875 <= 0.2, P(>= 3) = 16 / 32 = 0.5 > 0.2
        pytest.param(5, 0.5, 0.2, 4, id="n5-a0.5-d0.2"),
        # P(Bin(5, 1/2) >= 5) = 1/32 <= 0.1 < P(>= 4) = 0.1875
        pytest.param(5, 0.5, 0.1, 5, id="n5-a0.5-d0.1"),
        # (1/2)^4 = 0.0625 > 0.05: not even k = n, no finite quantile
        pytest.param(4, 0.5, 0.05, 5, id="n4-none"),
        # 0.8^10 = 0.107 > 0.1: insufficient; 0.8^11 = 0.0859 <= 0.1 < 0.0859 + 11 * 0.2 * 0.8^10 = 0.322
        pytest.param(10, 0.2, 0.1, 11, id="n10-a0.2-none"),
        pytest.param(11, 0.2, 0.1, 11, id="n11-a0.2"),
        # 0.9^21 = 0.109 > 0.1; 0.9^22 = 0.0985 <= 0.1 < 0.0985 + 22 * 0.1 * 0.9^21 = 0.339
        pytest.param(21, 0.1, 0.1, 22, id="n21-a0.1-none"),
        pytest.param(22, 0.1, 0.1, 22, id="n22-a0.1"),
        # 0.95^44 = 0.105 > 0.1; 0.95^45 = 0.0994 <= 0.1
        pytest.param(44, 0.05, 0.1, 45, id="n44-a0.05-none"),
        pytest.param(45, 0.05, 0.1, 45, id="n45-a0.05"),
        # a larger n: P(Bin(100, 0.9) >= 95) = 0.0576 <= 0.1 < P(>= 94) = 0.1280
        pytest.param(100, 0.1, 0.1, 95, id="n100-a0.1"),
        pytest.param(0, 0.1, 0.1, 1, id="empty"),
    ],
)
def test_pac_rank_by_hand(n, alpha, delta, rank):
    assert pac_rank(n, alpha, delta) == rank
    if n:
        assert pac_rank(n, alpha, delta) == _pac_rank_by_hand(n, Fraction(str(alpha)), Fraction(str(delta)))


@pytest.mark.parametrize("alpha", [0.05, 0.1, 0.2, 0.3, 0.5])
@pytest.mark.parametrize("delta", [0.05, 0.1, 0.2])
def test_pac_rank_equals_the_exact_binomial_tail_for_small_n(alpha, delta):
    a, d = Fraction(str(alpha)), Fraction(str(delta))
    for n in range(1, 41):
        rank = pac_rank(n, alpha, delta)
        assert rank == _pac_rank_by_hand(n, a, d), n
        # never below the marginal rank at these deltas: PAC asks more of the same scores
        assert rank >= min(conformal_rank(n, alpha), n + 1), n


@pytest.mark.parametrize(
    ("alpha", "delta", "needed"),
    [(0.2, 0.1, 11), (0.1, 0.1, 22), (0.05, 0.1, 45), (0.5, 0.2, 3), (0.1, 0.05, 29), (0.5, 0.5, 1)],
)
def test_n_needed_pac_is_the_smallest_n_with_a_finite_pac_rank(alpha, delta, needed):
    a, d = Fraction(str(alpha)), Fraction(str(delta))
    assert n_needed_pac(alpha, delta) == needed
    assert (1 - a) ** needed <= d and (needed == 1 or (1 - a) ** (needed - 1) > d)  # by hand
    assert pac_rank(needed, alpha, delta) <= needed
    assert pac_rank(needed - 1, alpha, delta) == needed  # one fewer unit: no finite quantile
    assert needed >= n_needed_for_rank(alpha)


def test_pac_rank_rejects_levels_outside_the_unit_interval():
    for args in ((10, 0.0, 0.1), (10, 0.1, 1.0), (10, 1.2, 0.1)):
        with pytest.raises(ValueError, match="alpha and delta must be in"):
            pac_rank(*args)
    with pytest.raises(ValueError, match="alpha and delta must be in"):
        n_needed_pac(0.1, 0.0)


# ----------------------------------------------------------------------------------------------------------
# One score per unit
# ----------------------------------------------------------------------------------------------------------

UNITS = np.array(["b", "a", "b", "c", "a", "b", "b"])  # a: rows 1, 4; b: 0, 2, 5, 6; c: 3
SCORES = np.array([10.0, 3.0, 12.0, 7.0, 5.0, 11.0, 13.0])


def test_unit_scores_agent_is_the_largest_in_sorted_unit_order():
    got = unit_scores(SCORES, UNITS, Coverage.AGENT, None)
    assert got.tolist() == [5.0, 13.0, 7.0]  # units a, b, c


def test_unit_scores_agent_with_cell_axes_takes_the_largest_per_cell():
    rng = np.random.default_rng(0)
    cells = rng.normal(size=(7, 3, 2))
    got = unit_scores(cells, UNITS, Coverage.AGENT, None)
    assert got.shape == (3, 3, 2)
    for u, key in enumerate(["a", "b", "c"]):
        np.testing.assert_array_equal(got[u], cells[UNITS == key].max(axis=0))
    # per cell: the maxima may come from different instances of the unit
    b = cells[UNITS == "b"].reshape(4, -1)
    assert np.unique(b.argmax(axis=0)).size > 1


def test_unit_scores_instance_draws_one_instance_of_each_unit_seeded():
    draws = np.array([unit_scores(SCORES, UNITS, Coverage.INSTANCE, np.random.default_rng(s)) for s in range(4000)])
    assert draws.shape == (4000, 3)
    members = {u: set(SCORES[UNITS == key]) for u, key in enumerate(["a", "b", "c"])}
    for u, allowed in members.items():
        assert set(draws[:, u]) == allowed  # every draw is one of the unit's own instances, and each one appears
    # uniform within a unit: unit b's four instances each about 1/4 of the draws (SE 0.007)
    freq = np.array([(draws[:, 1] == v).mean() for v in (10.0, 12.0, 11.0, 13.0)])
    np.testing.assert_allclose(freq, 0.25, atol=0.03)
    np.testing.assert_allclose((draws[:, 0] == 3.0).mean(), 0.5, atol=0.03)
    # reproducible: the same seed draws the same instances
    again = unit_scores(SCORES, UNITS, Coverage.INSTANCE, np.random.default_rng(17))
    np.testing.assert_array_equal(again, draws[17])


def test_unit_scores_instance_with_cell_axes_draws_one_whole_instance():
    rng = np.random.default_rng(1)
    cells = rng.normal(size=(7, 3, 2))
    for seed in range(50):
        got = unit_scores(cells, UNITS, Coverage.INSTANCE, np.random.default_rng(seed))
        assert got.shape == (3, 3, 2)
        for u, key in enumerate(["a", "b", "c"]):
            # every cell of the unit's score comes from one and the same instance
            assert any(np.array_equal(got[u], row) for row in cells[UNITS == key]), (seed, key)


def test_unit_scores_integer_scores_and_edge_cases():
    counts = np.array([4, 9, 2, 2], dtype=np.int64)  # integer scores keep their dtype
    units = np.array([1, 1, 5, 5])
    assert unit_scores(counts, units, Coverage.AGENT, None).tolist() == [9, 2]
    assert unit_scores(counts, units, Coverage.INSTANCE, np.random.default_rng(0)).dtype == np.int64
    assert unit_scores(counts[:0], units[:0], Coverage.AGENT, None).shape == (0,)
    with pytest.raises(ValueError, match="differ in shape"):
        unit_scores(counts, units[:3], Coverage.AGENT, None)


# ----------------------------------------------------------------------------------------------------------
# Coverage per unit, with its cluster bootstrap
# ----------------------------------------------------------------------------------------------------------

# unit a: 3 of 4 covered; b: 1 of 1; c: 0 of 2; d: 4 of 4
COVERED = np.array([1, 1, 0, 1, 1, 0, 0, 1, 1, 1, 1], dtype=bool)
TEST_UNITS = np.array(list("aaaabccdddd"))


def test_unit_coverage_by_hand():
    frac, whole = unit_coverage(COVERED, TEST_UNITS)
    assert frac.tolist() == [0.75, 1.0, 0.0, 1.0]
    assert whole.tolist() == [False, True, False, True]


@pytest.mark.parametrize(
    ("coverage", "expected"),
    [
        (Coverage.INSTANCE, (0.75 + 1.0 + 0.0 + 1.0) / 4),  # the mean of the per-unit fractions: 0.6875
        (Coverage.AGENT, 2 / 4),  # the fraction of units all of whose predictions are covered
    ],
)
def test_estimate_coverage_by_hand(coverage, expected):
    est = estimate_coverage(COVERED, TEST_UNITS, coverage, np.random.default_rng(0), n_boot=500)
    assert est.coverage == pytest.approx(expected, abs=1e-15)
    assert est.instance_coverage == pytest.approx(8 / 11, abs=1e-15)  # every prediction once
    assert est.agent_coverage == 0.5
    assert est.unit_mean_coverage == pytest.approx(0.6875, abs=1e-15)
    assert (est.n_units, est.n_instances) == (4, 11)
    lo, hi = est.ci_95
    per_unit = [0.75, 1.0, 0.0, 1.0] if coverage is Coverage.INSTANCE else [0.0, 1.0, 0.0, 1.0]
    assert min(per_unit) <= lo <= est.coverage <= hi <= max(per_unit)
    again = estimate_coverage(COVERED, TEST_UNITS, coverage, np.random.default_rng(0), n_boot=500)
    assert again == est  # seeded


@pytest.mark.parametrize("coverage", list(Coverage))
def test_coverage_interval_shrinks_with_more_units(coverage):
    small = estimate_coverage(COVERED, TEST_UNITS, coverage, np.random.default_rng(1), n_boot=2000)
    # the same table 25 times over, each copy with its own units: the same point, 1/5 the width
    covered = np.tile(COVERED, 25)
    units = np.char.add(np.repeat(np.arange(25).astype(str), COVERED.size), np.tile(TEST_UNITS, 25))
    big = estimate_coverage(covered, units, coverage, np.random.default_rng(1), n_boot=2000)
    assert big.n_units == 100 and big.coverage == pytest.approx(small.coverage, abs=1e-12)
    assert big.ci_95[0] <= big.coverage <= big.ci_95[1]
    width_small, width_big = small.ci_95[1] - small.ci_95[0], big.ci_95[1] - big.ci_95[0]
    assert width_big < width_small / 3
    # the bootstrap interval is about +-1.96 standard errors of the mean over units
    per_unit = np.tile(
        [0.75, 1.0, 0.0, 1.0] if coverage is Coverage.INSTANCE else [0.0, 1.0, 0.0, 1.0], 25
    )
    se = per_unit.std() / math.sqrt(per_unit.size)
    # at least the bootstrap's +-1.96 standard errors of the mean over units (the hull holds it); Clopper-Pearson
    # on 0/1 values is about as wide, the betting interval of fractions (valid for any law on [0, 1]) wider
    assert 0.85 * 2 * 1.96 * se <= width_big <= (1.15 if coverage is Coverage.AGENT else 1.5) * 2 * 1.96 * se


def test_estimate_coverage_of_no_unit_is_nan():
    est = estimate_coverage(np.zeros(0, bool), np.zeros(0, str), Coverage.INSTANCE, np.random.default_rng(0))
    assert est.n_units == 0 and math.isnan(est.coverage) and all(math.isnan(x) for x in est.ci_95)


# ----------------------------------------------------------------------------------------------------------
# The copula ranked over units, by hand
# ----------------------------------------------------------------------------------------------------------

# D1: the nine values (i, 10 i), i = 1..9 (one mode, T = 1). D1's interpolated CDFs (knots (0, 0), (i, i) and
# (0, 0), (10 i, i)) are G_s(e) = e and G_d(e) = e / 10 up to 9 and 90, so the joint score of a D2 instance is
# r = max(e_s, e_d / 10), and the radius for a level m is (m, 10 m).
# D2 unit A: 50 identical instances (2.5, 15) -> r = max(2.5, 1.5) = 2.5   (the parked car: many, near-zero)
# D2 unit B: (4.5, 45) -> 4.5, (4.5, 45) -> 4.5, (3.5, 65) -> max(3.5, 6.5) = 6.5   (the mover: few, large)
_D1 = np.array([[i, 10.0 * i] for i in range(1, 10)])
_A = np.tile([2.5, 15.0], (50, 1))
_B = np.array([[4.5, 45.0], [4.5, 45.0], [3.5, 65.0]])
UNIT_ERR = np.concatenate([_D1, _A, _B])[:, None, None, :]  # (62, 1, 1, 2)
UNIT_MASK = np.ones((62, 1), bool)
UNIT_KEYS = np.array(["d1"] * 9 + ["A"] * 50 + ["B"] * 3)
D1_IDX, D2_IDX = np.arange(9), np.arange(9, 62)


def _units_cal(alphas, **kw):
    return calibrate_scenarios(
        UNIT_ERR, UNIT_MASK, np.zeros(62, np.int64), ["x"], D1_IDX, D2_IDX, alphas, Method.COPULA, **kw
    )


def test_copula_ranks_units_not_instances_by_hand():
    # Two D2 units: at alpha 0.5 the rank is ceil(0.5 * 3) = 2 of 2, at alpha 0.7 ceil(0.3 * 3) = 1 of 2.
    assert (conformal_rank(2, 0.5), conformal_rank(2, 0.7)) == (2, 1)
    agent = _units_cal([0.5, 0.7], units=UNIT_KEYS, coverage=Coverage.AGENT)
    # agent: unit scores max(2.5) = 2.5 and max(4.5, 4.5, 6.5) = 6.5 -> rank 2 is 6.5 -> radius (6.5, 65); rank 1
    # is 2.5 -> (2.5, 25)
    iv = agent[(POOLED_SCENARIO, 0.5)]
    assert (iv.q_s_m.tolist(), iv.q_d_m.tolist(), iv.n_units, iv.n2) == ([6.5], [65.0], 2, 53)
    assert (iv.status, iv.guarantee, iv.coverage) == (CalibrationStatus.OK, Guarantee.MARGINAL, Coverage.AGENT)
    assert agent[(POOLED_SCENARIO, 0.7)].q_s_m.tolist() == [2.5]
    assert agent[("x", 0.5)] == iv  # the one class is the pooled cell
    # Ranked over the 53 instances (every instance its own unit), the parked car's 50 scores of 2.5 decide:
    # rank ceil(0.5 * 54) = 27 is 2.5 -> radius (2.5, 25), which covers none of the mover's predictions.
    instances = _units_cal([0.5])[(POOLED_SCENARIO, 0.5)]
    assert (instances.q_s_m.tolist(), instances.q_d_m.tolist(), instances.n_units) == ([2.5], [25.0], 53)


def test_copula_instance_coverage_draws_one_instance_per_unit_by_hand():
    # instance: unit A always gives 2.5; unit B gives 4.5 (two of its three instances) or 6.5. The rank-2 score
    # is then 4.5 or 6.5, so the radius is (4.5, 45) with probability 2/3 and (6.5, 65) with probability 1/3.
    radii = []
    for seed in range(300):
        iv = _units_cal([0.5, 0.7], units=UNIT_KEYS, seed=seed)
        assert iv[(POOLED_SCENARIO, 0.7)].q_s_m.tolist() == [2.5]  # rank 1 is unit A's 2.5 whatever B draws
        q = iv[(POOLED_SCENARIO, 0.5)]
        assert q.coverage is Coverage.INSTANCE and q.n_units == 2
        radii.append((q.q_s_m[0], q.q_d_m[0]))
    assert set(radii) == {(4.5, 45.0), (6.5, 65.0)}
    share = np.mean([r == (4.5, 45.0) for r in radii])
    assert abs(share - 2 / 3) < 0.1  # SE 0.027
    assert _units_cal([0.5], units=UNIT_KEYS, seed=3) == _units_cal([0.5], units=UNIT_KEYS, seed=3)


def test_bonferroni_ranks_d1_and_d2_units_together():
    # bonferroni pools D1 and D2: 3 units (d1, A, B), per cell at alpha / 2 (T = 1). With coverage agent the
    # unit scores are the per-cell maxima: s: 9, 2.5, 4.5 ; d: 90, 15, 65. alpha 0.9: per cell 0.45, rank
    # ceil(0.55 * 4) = 3 of 3 -> the largest: (9, 90).
    out = calibrate_scenarios(
        UNIT_ERR, UNIT_MASK, np.zeros(62, np.int64), ["x"], D1_IDX, D2_IDX, [0.9], Method.BONFERRONI,
        units=UNIT_KEYS, coverage=Coverage.AGENT,
    )[(POOLED_SCENARIO, 0.9)]
    assert (out.q_s_m.tolist(), out.q_d_m.tolist(), out.n_units) == ([9.0], [90.0], 3)
    # alpha 0.4: per cell 0.2, rank ceil(0.8 * 4) = 4 > 3 units
    small = calibrate_scenarios(
        UNIT_ERR, UNIT_MASK, np.zeros(62, np.int64), ["x"], D1_IDX, D2_IDX, [0.4], Method.BONFERRONI,
        units=UNIT_KEYS, coverage=Coverage.AGENT,
    )[(POOLED_SCENARIO, 0.4)]
    assert small.status is CalibrationStatus.INSUFFICIENT_DATA and small.n_needed == n_needed_for_rank(0.2) == 4


# ----------------------------------------------------------------------------------------------------------
# No silent fallback
# ----------------------------------------------------------------------------------------------------------


def _two_classes(n_small_units: int = 5):
    """A class of 200 agents (4 instances each) and a class of ``n_small_units`` agents (6 instances each)."""
    rng = np.random.default_rng(2)
    n_big = 200 * 4
    n = n_big + n_small_units * 6
    err = rng.normal(size=(n, 2, 3, 2))
    mask = np.ones((n, 2), bool)
    units = np.concatenate([np.repeat(np.arange(200), 4), 1000 + np.repeat(np.arange(n_small_units), 6)])
    scenario = (units >= 1000).astype(np.int64)
    # units alternate between D1 and D2
    d1 = np.flatnonzero(units % 2 == 0)
    d2 = np.flatnonzero(units % 2 == 1)
    return err, mask, scenario, units, d1, d2


@pytest.mark.parametrize("guarantee", [Guarantee.MARGINAL, Guarantee.PAC])
def test_fallback_none_by_default_pooled_on_request(guarantee):
    err, mask, scenario, units, d1, d2 = _two_classes()
    args = (err, mask, scenario, ["normal_driving", "lane_change"], d1, d2, [0.2, 0.1], Method.COPULA)
    none = calibrate_scenarios(*args, units=units, guarantee=guarantee)
    pooled = calibrate_scenarios(*args, units=units, guarantee=guarantee, fallback=True)
    for alpha in (0.2, 0.1):
        cell, all_ = none[("lane_change", alpha)], none[(POOLED_SCENARIO, alpha)]
        # lane_change has 2 D2 units (1001, 1003): not enough for either guarantee at 0.2 or 0.1
        assert cell.n_units == 2 and all_.n_units == 102
        assert (cell.status, cell.guarantee, cell.fallback) == (
            CalibrationStatus.INSUFFICIENT_DATA, Guarantee.NONE, False
        )
        assert np.isinf(cell.q_s_m).all() and np.isinf(cell.q_d_m).all()  # no band
        assert cell.n_needed == n_needed_for_rank(alpha)  # units for the marginal guarantee
        if guarantee is Guarantee.PAC:
            assert cell.n_needed_pac == n_needed_pac(alpha, 0.1) and cell.delta == 0.1
            assert f"< {n_needed_pac(alpha, 0.1)} needed for alpha={alpha} at delta=0.1 (pac)" in cell.detail
        else:
            assert f"2 D2 units (agents or logs) < {n_needed_for_rank(alpha)} needed" in cell.detail
        assert cell.guarantee_text().startswith("no guarantee: ")
        assert all_.guarantee is guarantee and all_.is_finite
        # --fallback pooled: the pooled radii, labelled, still no guarantee; the class's own counts stay
        fb = pooled[("lane_change", alpha)]
        assert (fb.status, fb.guarantee, fb.fallback) == (CalibrationStatus.INSUFFICIENT_DATA, Guarantee.NONE, True)
        assert np.array_equal(fb.q_s_m, all_.q_s_m) and np.array_equal(fb.q_d_m, all_.q_d_m)
        assert (fb.n1, fb.n2, fb.n_units, fb.n_needed, fb.detail) == (
            cell.n1, cell.n2, cell.n_units, cell.n_needed, cell.detail
        )
        assert "pooled" in fb.guarantee_text() and fb.guarantee_text().startswith("no guarantee")
        # cells with enough units are the same either way
        for name in (POOLED_SCENARIO, "normal_driving"):
            assert pooled[(name, alpha)] == none[(name, alpha)]


def test_a_guarantee_needs_an_ok_cell_of_its_own():
    base = dict(
        method=Method.COPULA, alpha=0.1, q_s_m=[np.inf], q_d_m=[np.inf], n1=3, n2=3,
        status=CalibrationStatus.INSUFFICIENT_DATA, n_needed=9,
    )
    with pytest.raises(CalibrationError, match="an insufficient or fallback calibration has guarantee none"):
        Interval(**base, guarantee=Guarantee.MARGINAL)
    ok = dict(base, q_s_m=[1.0], q_d_m=[1.0], status=CalibrationStatus.OK, n_needed=0)
    with pytest.raises(CalibrationError, match="a pac guarantee needs delta"):
        Interval(**ok, guarantee=Guarantee.PAC)
    with pytest.raises(CalibrationError, match=r"delta: must be a number in \(0, 1\)"):
        Interval(**ok, guarantee=Guarantee.PAC, delta=1.5)
    iv = Interval(**ok, guarantee=Guarantee.PAC, delta=0.1, n_units=30)
    pooled = Interval(**dict(ok, q_s_m=[2.0], q_d_m=[3.0]))
    fb = Interval(**base, guarantee=Guarantee.NONE).with_fallback(pooled)
    assert (fb.fallback, fb.guarantee, fb.q_s_m.tolist()) == (True, Guarantee.NONE, [2.0])
    assert "with probability >= 0.9" in iv.guarantee_text() and "30 units" in iv.guarantee_text()
    assert "on average over calibration draws" in pooled.guarantee_text()


def test_paper_method_has_no_guarantee():
    err, mask, scenario, units, d1, d2 = _two_classes()
    out = calibrate_scenarios(err, mask, scenario, ["a", "b"], d1, d2, [0.2], Method.PAPER, units=units)
    iv = out[(POOLED_SCENARIO, 0.2)]
    assert iv.status is CalibrationStatus.OK and iv.guarantee is Guarantee.NONE
    assert iv.guarantee_text() == "no guarantee: the paper method does not calibrate joint coverage"


# ----------------------------------------------------------------------------------------------------------
# PAC needs more units
# ----------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("coverage", list(Coverage))
@pytest.mark.parametrize(("n_d2_units", "ok"), [(21, False), (22, True)])
def test_pac_needs_22_units_at_alpha_0_1(n_d2_units, ok, coverage):
    # D2: n_d2_units agents of 5 instances; D1 large (2000 instances of 100 agents) so it resolves the rank.
    rng = np.random.default_rng(9)
    n1, n2 = 2000, 5 * n_d2_units
    err = rng.normal(size=(n1 + n2, 1, 2, 2))
    mask = np.ones((n1 + n2, 1), bool)
    units = np.concatenate([np.arange(n1) % 100, 1000 + np.arange(n2) // 5])
    args = (err, mask, np.zeros(n1 + n2, np.int64), ["x"], np.arange(n1), np.arange(n1, n1 + n2), [0.1], Method.COPULA)
    pac = calibrate_scenarios(*args, units=units, coverage=coverage, guarantee=Guarantee.PAC, delta=0.1)
    marginal = calibrate_scenarios(*args, units=units, coverage=coverage)
    iv, m = pac[(POOLED_SCENARIO, 0.1)], marginal[(POOLED_SCENARIO, 0.1)]
    assert (iv.n_units, iv.n2, iv.n_needed_pac, iv.delta) == (n_d2_units, n2, 22, 0.1)
    assert m.status is CalibrationStatus.OK and m.guarantee is Guarantee.MARGINAL  # 9 units suffice there
    assert (m.n_needed_pac, m.delta) == (0, None)
    if ok:
        assert (iv.status, iv.guarantee, iv.n_needed) == (CalibrationStatus.OK, Guarantee.PAC, 0)
        # rank 22 of 22 (the largest unit score) against the marginal ceil(0.9 * 23) = 21: wider
        assert (pac_rank(22, 0.1, 0.1), conformal_rank(22, 0.1)) == (22, 21)
        assert (iv.q_s_m >= m.q_s_m).all() and (iv.q_d_m >= m.q_d_m).all()
        assert "with probability >= 0.9 over the calibration draw" in iv.guarantee_text()
    else:
        assert (iv.status, iv.guarantee, iv.n_needed) == (CalibrationStatus.INSUFFICIENT_DATA, Guarantee.NONE, 9)
        assert np.isinf(iv.q_s_m).all()
        assert "21 D2 units (agents or logs) < 22 needed for alpha=0.1 at delta=0.1 (pac)" in iv.detail


def test_pac_on_calibrate_with_every_instance_its_own_unit():
    rng = np.random.default_rng(4)
    e1, e2 = rng.normal(size=(500, 1, 2, 2)), rng.normal(size=(21, 1, 2, 2))
    m1, m2 = np.ones((500, 1), bool), np.ones((21, 1), bool)
    assert calibrate(e1, m1, e2, m2, 0.1, Method.COPULA, Guarantee.PAC).status is CalibrationStatus.INSUFFICIENT_DATA
    e2 = rng.normal(size=(22, 1, 2, 2))
    iv = calibrate(e1, m1, e2, np.ones((22, 1), bool), 0.1, Method.COPULA, Guarantee.PAC, delta=0.1)
    assert (iv.status, iv.guarantee, iv.n_units) == (CalibrationStatus.OK, Guarantee.PAC, 22)


def test_bonferroni_pac_splits_alpha_and_delta_over_the_cells():
    # T = 1: two cells, each at alpha / 2 and delta / 2 (the union bound keeps the joint statement at delta)
    err, mask, scenario, units, d1, d2 = _two_classes()
    iv = calibrate_scenarios(
        err, mask, scenario, ["a", "b"], d1, d2, [0.2], Method.BONFERRONI, units=units, guarantee=Guarantee.PAC
    )[("b", 0.2)]
    cells = 2 * 3
    assert iv.n_needed_pac == n_needed_pac(0.2 / cells, 0.1 / cells)
    assert iv.n_needed == n_needed_for_rank(Fraction(1, 5) / cells) and iv.n_units == 5


# ----------------------------------------------------------------------------------------------------------
# The calibration file: format 2 with the guarantee fields
# ----------------------------------------------------------------------------------------------------------


def _file() -> CalibrationFile:
    err, mask, scenario, units, d1, d2 = _two_classes()
    names = ["normal_driving", "lane_change"]
    pac = calibrate_scenarios(
        err, mask, scenario, names, d1, d2, [0.2, 0.1], Method.COPULA, units=units,
        coverage=Coverage.AGENT, guarantee=Guarantee.PAC, delta=0.05,
    )
    marginal = calibrate_scenarios(
        err, mask, scenario, names, d1, d2, [0.1], Method.COPULA, units=units, fallback=True,
    )
    return CalibrationFile({
        "p@pac": CalibrationSet("p@pac", 0.1, 3, Method.COPULA, (0.2, 0.1), pac, config={"guarantee": "pac"}),
        "p@fb": CalibrationSet("p@fb", 0.1, 3, Method.COPULA, (0.1,), marginal, config={"fallback": "pooled"}),
    })


def test_file_round_trip_with_the_guarantee_fields_validates_against_the_schema(tmp_path):
    cf = _file()
    d = cf.to_json_dict()
    schema = json.loads(SCHEMA_PATH.read_text())
    jsonschema.Draft202012Validator.check_schema(schema)
    jsonschema.Draft202012Validator(schema).validate(d)
    assert d["format_version"] == 2
    by = {(p, i["scenario"], i["alpha"]): i for p, s in d["predictors"].items() for i in s["intervals"]}
    all_pac = by[("p@pac", "all", 0.1)]
    assert (all_pac["guarantee"], all_pac["coverage"], all_pac["delta"], all_pac["n_units"]) == (
        "pac", "agent", 0.05, 102
    )
    assert all_pac["n_needed_pac"] == n_needed_pac(0.1, 0.05) == 29 and all_pac["status"] == "ok"
    lane_pac = by[("p@pac", "lane_change", 0.2)]
    assert (lane_pac["guarantee"], lane_pac["fallback"], lane_pac["q_s_m"]) == ("none", False, ["inf"] * 3)
    assert (lane_pac["n_needed"], lane_pac["n_needed_pac"], lane_pac["n_units"]) == (4, 14, 2)
    lane_fb = by[("p@fb", "lane_change", 0.1)]
    assert (lane_fb["guarantee"], lane_fb["fallback"], lane_fb["delta"], lane_fb["coverage"]) == (
        "none", True, None, "instance"
    )
    assert lane_fb["q_s_m"] == by[("p@fb", "all", 0.1)]["q_s_m"]
    back = CalibrationFile.from_json_dict(json.loads(json.dumps(d)))
    assert back == cf and back.to_json_dict() == d
    path = tmp_path / "cal.json"
    save_calibration(path, cf)
    assert load_calibration(path) == cf
    iv = load_calibration(path).get("p@pac").interval("all", 0.1)
    assert (iv.guarantee, iv.coverage, iv.delta, iv.n_units) == (Guarantee.PAC, Coverage.AGENT, 0.05, 102)


@pytest.mark.parametrize(
    ("field", "value", "match"),
    [
        ("guarantee", "always", r"\.guarantee: 'always' is not one of"),
        ("coverage", "some", r"\.coverage: 'some' is not one of"),
        ("n_units", -1, r"n_units: must be a non-negative integer"),
        ("delta", 2.0, r"delta: must be a number in \(0, 1\)"),
    ],
)
def test_file_rejects_bad_guarantee_fields(field, value, match):
    d = _file().to_json_dict()
    d["predictors"]["p@pac"]["intervals"][0][field] = value
    with pytest.raises(CalibrationError, match=match):
        CalibrationFile.from_json_dict(d)
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.Draft202012Validator(json.loads(SCHEMA_PATH.read_text())).validate(d)


def test_file_without_a_guarantee_field_is_rejected():
    d = _file().to_json_dict()
    del d["predictors"]["p@pac"]["intervals"][0]["guarantee"]
    with pytest.raises(CalibrationError, match=r"intervals\[0\]: missing field 'guarantee'"):
        CalibrationFile.from_json_dict(d)


def test_a_version_1_file_is_rejected_with_one_line_asking_to_recalibrate(tmp_path):
    d = _file().to_json_dict()
    d["format_version"] = 1  # the layout before units: no guarantee, coverage, delta, n_units, n_needed_pac
    for s in d["predictors"].values():
        for iv in s["intervals"]:
            for name in ("guarantee", "coverage", "delta", "n_units", "n_needed_pac"):
                del iv[name]
    path = tmp_path / "old.json"
    path.write_text(json.dumps(d))
    with pytest.raises(CalibrationError) as exc:
        load_calibration(path)
    msg = str(exc.value)
    assert "\n" not in msg
    assert msg == (
        f"{path}: calibration file: schema 'uqreplay.Calibration' version 1 is not 'uqreplay.Calibration' "
        "version 2; recalibrate with this uqreplay"
    )
