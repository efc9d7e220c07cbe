"""Tests for replay.calibration: exact hand cases, a loop reference, statistical coverage, serialisation."""

from __future__ import annotations

import json
import math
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
    SplitKeys,
    best_mode_index,
    calibrate,
    calibrate_scenarios,
    conformal_rank,
    n_needed_for_rank,
    pac_rank,
)
from replay.calibration.ranks import tail_fit
from replay.errors import CalibrationError, InputError
from replay.io.calibration_file import load_calibration, save_calibration
from replay.metrics import joint_covered, mean_box_area_m2

SCHEMA_PATH = Path(__file__).resolve().parents[1] / "schemas" / "uqreplay.Calibration.json"
INF = math.inf

# ----------------------------------------------------------------------------------------------------------
# Synthetic data (hermetic, seeded)
# ----------------------------------------------------------------------------------------------------------


def synthetic_errors(rng: np.random.Generator, n: int, n_modes: int = 6, n_steps: int = 10):
    """Exchangeable multimodal errors whose best mode varies per instance.

    One random "true" mode per instance has random-walk noise (correlated along the horizon,
    heteroscedastic across instances); the others drift away linearly from a common start, as real modes
    diverge from the agent's current position. Between 3 and K modes are valid; the true one always is.

    Returns:
        err: (n, K, T, 2) signed errors, NaN for absent modes.
        mask: (n, K) valid modes.
    """
    t = np.arange(1, n_steps + 1) / n_steps
    rows = np.arange(n)
    true = rng.integers(n_modes, size=n)
    scale = rng.lognormal(0.0, 0.3, size=(n, 1, 1, 1))
    noise = np.cumsum(rng.normal(size=(n, n_modes, n_steps, 2)) * np.array([0.3, 0.1]), axis=2) * scale
    bias = rng.uniform(1.5, 5.0, size=(n, n_modes, 1, 2)) * rng.choice([-1.0, 1.0], size=(n, n_modes, 1, 2))
    err = noise + bias * np.array([1.0, 0.5]) * t[None, None, :, None]
    err[rows, true] = noise[rows, true]
    mask = _random_mask(rng, n, n_modes, keep=[true])
    err[~mask] = np.nan
    return err, mask


def switching_errors(rng: np.random.Generator, n: int, n_modes: int = 6, n_steps: int = 10, p_switch: float = 0.4):
    """Multimodal errors where, for a fraction ``p_switch`` of instances, the closest mode changes mid-horizon.

    Non-switching instances: one mode with noise only, the others offset by >= 2 m in s at every step.
    Switching instances: mode A is close in the first half and 4-10 m off in the second; mode B the
    reverse. The paper's per-step minimum over modes sees a close mode at every step and so under-covers
    the joint event "one mode close all along".
    """
    rows = np.arange(n)
    first_half = (np.arange(n_steps) < n_steps // 2)[None, :, None]
    a = rng.integers(n_modes, size=n)
    b = (a + 1 + rng.integers(n_modes - 1, size=n)) % n_modes
    noise = np.cumsum(rng.normal(size=(n, n_modes, n_steps, 2)) * np.array([0.2, 0.07]), axis=2)
    offset = rng.uniform(2.0, 5.0, size=(n, n_modes, 1, 2)) * rng.choice([-1.0, 1.0], size=(n, n_modes, 1, 2))
    err = noise + offset * np.array([1.0, 0.3])
    err[rows, a] = noise[rows, a]
    switch = rng.random(n) < p_switch
    jump = 2.0 * offset[rows, a] * np.array([1.0, 0.3])  # (n, 1, 2)
    err[rows[switch], a[switch]] += np.where(first_half, 0.0, jump[switch])
    err[rows[switch], b[switch]] = noise[rows[switch], b[switch]] + np.where(first_half, jump[switch], 0.0)
    mask = _random_mask(rng, n, n_modes, keep=[a, b])
    err[~mask] = np.nan
    return err, mask, switch


def _random_mask(rng: np.random.Generator, n: int, n_modes: int, keep: list[np.ndarray]) -> np.ndarray:
    priority = rng.random((n, n_modes))
    for i, k in enumerate(keep):
        priority[np.arange(n), k] = -1.0 - i  # always among the valid ones
    n_valid = rng.integers(3, n_modes + 1, size=n)
    return np.argsort(np.argsort(priority, axis=1), axis=1) < n_valid[:, None]


def _split3(arrs, n1: int, n2: int):
    err, mask = arrs[0], arrs[1]
    a, b = n1, n1 + n2
    return (err[:a], mask[:a]), (err[a:b], mask[a:b]), (err[b:], mask[b:])


# ----------------------------------------------------------------------------------------------------------
# Hand example of DESIGN.md
# ----------------------------------------------------------------------------------------------------------

HAND_D1 = np.array([[i, 10.0 * i] for i in range(1, 10)])[:, None, None, :]  # (9, 1, 1, 2)
HAND_D2 = np.array([[2.5, 15.0], [4.5, 45.0], [8.5, 25.0], [1.5, 95.0]])[:, None, None, :]
HAND_M1 = np.ones((9, 1), dtype=bool)
HAND_M2 = np.ones((4, 1), dtype=bool)

# D1's interpolated CDFs (knots (0, 0), (i, i) for s and (0, 0), (10 i, i) for d) are G_s(e) = e and
# G_d(e) = e / 10 up to 9 and 90. D2 joint scores r = max(G_s(e_s), G_d(e_d)) = max(2.5, 1.5), max(4.5, 4.5),
# max(8.5, 2.5), max(1.5, 9 + z) = 2.5, 4.5, 8.5, 9.25: the d error 95 of the last row is above D1's largest, 90,
# by z = 5 / 20 tail scales (the top ceil(sqrt 9) = 3 values 70, 80, 90 exceed 60 by 10, 20, 30: beta_d = 20;
# beta_s = 2). The radius of a level m is G's inverse, (m, 10 m) in D1's range.
# alpha 0.6: rank ceil(0.4*5) = 2 -> m = 4.5 -> q = (4.5, 45) (DESIGN.md's step CDF gives (5, 50), docs/method.md).
# alpha 0.4: rank 3 -> m = 8.5 -> (8.5, 85). alpha 0.2: rank 4 -> m = 9.25, in the tail: q = x_max + beta z* =
# (9 + 2 * 0.25, 90 + 20 * 0.25) = (9.5, 95), up to the last bit (the largest float whose score is <= m).
# alpha 0.1: rank 5 > 4 units -> infinite.
# bonferroni / paper (T=1, K=1 so identical): 13 pooled scores, rank ceil((1 - alpha/2)(14)).
HAND_CASES = [
    pytest.param(Method.COPULA, 0.6, 4.5, 45.0, CalibrationStatus.OK, 0, id="copula-0.6"),
    pytest.param(Method.COPULA, 0.4, 8.5, 85.0, CalibrationStatus.OK, 0, id="copula-0.4"),
    pytest.param(Method.COPULA, 0.2, 9.5, 95.0, CalibrationStatus.OK, 0, id="copula-0.2-tail"),
    pytest.param(Method.COPULA, 0.1, INF, INF, CalibrationStatus.INSUFFICIENT_DATA, 9, id="copula-0.1-inf"),
    pytest.param(Method.BONFERRONI, 0.6, 7.0, 70.0, CalibrationStatus.OK, 0, id="bonferroni-0.6-rank10"),
    pytest.param(Method.BONFERRONI, 0.4, 8.5, 90.0, CalibrationStatus.OK, 0, id="bonferroni-0.4-rank12"),
    pytest.param(Method.BONFERRONI, 0.2, 9.0, 95.0, CalibrationStatus.OK, 0, id="bonferroni-0.2-rank13"),
    pytest.param(Method.BONFERRONI, 0.1, INF, INF, CalibrationStatus.INSUFFICIENT_DATA, 19, id="bonferroni-0.1-inf"),
    pytest.param(Method.PAPER, 0.6, 7.0, 70.0, CalibrationStatus.OK, 0, id="paper-0.6"),
    pytest.param(Method.PAPER, 0.1, INF, INF, CalibrationStatus.INSUFFICIENT_DATA, 19, id="paper-0.1-inf"),
]


@pytest.mark.parametrize(("method", "alpha", "q_s", "q_d", "status", "n_needed"), HAND_CASES)
def test_hand_example(method, alpha, q_s, q_d, status, n_needed):
    iv = calibrate(HAND_D1, HAND_M1, HAND_D2, HAND_M2, alpha, method)
    assert iv.q_s_m.tolist() == pytest.approx([q_s], rel=1e-15)
    assert iv.q_d_m.tolist() == pytest.approx([q_d], rel=1e-15)
    assert iv.status is status
    assert iv.n_needed == n_needed
    assert (iv.n1, iv.n2, iv.method, iv.alpha, iv.fallback) == (9, 4, method, alpha, False)
    assert (iv.detail == "") == (status is CalibrationStatus.OK)


def test_hand_example_covers_exactly_the_d2_points_with_small_joint_score():
    # At alpha 0.6 the region must contain the D2 points with r <= m = 4.5 (rows 0 and 1), and not the others.
    iv = calibrate(HAND_D1, HAND_M1, HAND_D2, HAND_M2, 0.6, Method.COPULA)
    assert joint_covered(HAND_D2, HAND_M2, iv.q_s_m, iv.q_d_m).tolist() == [True, True, False, False]


@pytest.mark.parametrize(
    ("n", "alpha", "rank"),
    [
        pytest.param(9, 0.1, 9, id="float-0.9*10-is-9"),
        pytest.param(19, 0.05, 19, id="0.95*20"),
        pytest.param(4, 0.6, 2, id="hand-0.6"),
        pytest.param(4, 0.4, 3, id="hand-0.4"),
        pytest.param(4, 0.2, 4, id="hand-0.2"),
        pytest.param(8, 0.1, 9, id="too-few"),
        pytest.param(0, 0.5, 1, id="empty"),
    ],
)
def test_conformal_rank_exact(n, alpha, rank):
    assert conformal_rank(n, alpha) == rank


@pytest.mark.parametrize(
    ("alpha", "needed"),
    [(0.1, 9), (0.05, 19), (0.2, 4), (0.3, 3), (0.01, 99), (0.9, 1), (0.6, 1)],
    ids=lambda v: str(v),
)
def test_n_needed_is_smallest_n_with_rank_at_most_n(alpha, needed):
    assert n_needed_for_rank(alpha) == needed
    assert conformal_rank(needed, alpha) <= needed
    assert conformal_rank(needed - 1, alpha) > needed - 1


# ----------------------------------------------------------------------------------------------------------
# Reference implementation with plain loops (ties included)
# ----------------------------------------------------------------------------------------------------------


def _reference_copula(e1, m1, e2, m2, alpha):
    """Literal loop transcription of DESIGN.md steps 1-4 with the interpolated CDF and the tail of
    docs/method.md, independent of the vectorised code."""
    n1, _, n_steps, _ = e1.shape
    best = []
    for i in range(n1):
        costs = [np.mean(np.abs(e1[i, k])) if m1[i, k] else np.inf for k in range(e1.shape[1])]
        best.append(np.abs(e1[i, int(np.argmin(costs))]))
    best = np.array(best)  # (n1, T, 2)
    k_top = math.ceil(math.sqrt(n1))
    x_max, beta = np.empty((n_steps, 2)), np.empty((n_steps, 2))
    for t in range(n_steps):
        for c in range(2):
            col = sorted(best[:, t, c])
            thr = col[n1 - k_top - 1] if n1 > k_top else 0.0
            x_max[t, c], beta[t, c] = col[-1], sum(x - thr for x in col[n1 - k_top:]) / k_top

    def knots(t, c):
        # (0, 0), then each distinct D1 value with the count of D1 values <= it; G is linear between them
        col = sorted(best[:, t, c])
        return [(0.0, 0)] + [(v, sum(1 for y in col if y <= v)) for v in sorted(set(col))]

    def cell_score(x, t, c):
        if x > x_max[t, c]:
            return n1 + (x - x_max[t, c]) / beta[t, c] if beta[t, c] > 0 else math.inf
        for (va, ca), (vb, cb) in zip(knots(t, c), knots(t, c)[1:]):
            if va <= x < vb:
                return ca + (cb - ca) * (x - va) / (vb - va)
        return float(n1)  # x == x_max

    r = []
    for i in range(e2.shape[0]):
        per_mode = []
        for k in range(e2.shape[1]):
            if not m2[i, k]:
                continue
            per_mode.append(max(cell_score(abs(e2[i, k, t, c]), t, c) for t in range(n_steps) for c in range(2)))
        r.append(min(per_mode))
    n2 = len(r)
    rank = math.ceil((1 - alpha) * (n2 + 1) - 1e-12)
    if rank > n2:
        return np.full((n_steps, 2), np.inf)
    m = sorted(r)[rank - 1]
    q = np.empty((n_steps, 2))
    for t in range(n_steps):
        for c in range(2):
            # max{x : G(x) <= m}: G's inverse on the segment holding m, or in the tail x_max + beta (m - n1)
            if not math.isfinite(m):
                q[t, c] = math.inf
            elif m >= n1:
                q[t, c] = x_max[t, c] + beta[t, c] * (m - n1)
            else:
                va, ca, vb, cb = next((va, ca, vb, cb) for (va, ca), (vb, cb) in zip(knots(t, c), knots(t, c)[1:])
                                      if ca <= m < cb)
                q[t, c] = va + (m - ca) / (cb - ca) * (vb - va)
    return q


@pytest.mark.parametrize("seed", range(5))
@pytest.mark.parametrize("alpha", [0.1, 0.25, 0.5])
def test_copula_matches_loop_reference_with_ties(seed, alpha):
    rng = np.random.default_rng(seed)
    n1, n2, n_modes, n_steps = 23, 17, 3, 3
    # Rounded errors produce many ties between D1 values and between D1 and D2.
    e1 = np.round(rng.normal(size=(n1, n_modes, n_steps, 2)), 1)
    e2 = np.round(rng.normal(size=(n2, n_modes, n_steps, 2)), 1)
    m1 = rng.random((n1, n_modes)) < 0.7
    m2 = rng.random((n2, n_modes)) < 0.7
    m1[:, 0] = m2[:, 0] = True
    e1[~m1] = np.nan
    e2[~m2] = np.nan
    iv = calibrate(e1, m1, e2, m2, alpha, Method.COPULA)
    expected = _reference_copula(e1, m1, e2, m2, alpha)
    # the same radii up to rounding (the product's are the largest float whose score is <= the level)
    np.testing.assert_allclose(iv.q_s_m, expected[:, 0], rtol=1e-12)
    np.testing.assert_allclose(iv.q_d_m, expected[:, 1], rtol=1e-12)


def test_copula_blocks_do_not_change_the_result(monkeypatch):
    import replay.calibration.ranks as ranks

    err, mask = synthetic_errors(np.random.default_rng(11), 700, n_steps=5)
    args = (err[:400], mask[:400], err[400:], mask[400:], 0.1, Method.COPULA)
    whole = calibrate(*args)
    monkeypatch.setattr(ranks, "_RANK_BLOCK_ELEMENTS", 7 * 6 * 10)  # blocks of 7 instances
    assert calibrate(*args) == whole


def test_copula_uses_min_over_valid_modes_on_d2():
    # D2 instance: mode 0 far, mode 1 close (valid), mode 2 closest but absent (NaN).
    d2 = np.array([[[[8.5, 85.0]], [[2.5, 25.0]], [[np.nan, np.nan]]]])
    m2 = np.array([[True, True, False]])
    d1 = np.concatenate([HAND_D1, np.full((9, 2, 1, 2), np.nan)], axis=1)
    m1 = np.zeros((9, 3), bool)
    m1[:, 0] = True
    # n2 = 1: alpha 0.5 -> rank ceil(0.5 * 2) = 1 -> m = r = mode 1's max(2.5, 2.5) = 2.5 -> q = (2.5, 25).
    iv = calibrate(d1, m1, d2, m2, 0.5, Method.COPULA)
    assert (iv.q_s_m.tolist(), iv.q_d_m.tolist()) == ([2.5], [25.0])


@pytest.mark.parametrize(
    ("err", "mask", "expected"),
    [
        pytest.param([[[[3.0, 0.0]], [[1.0, 1.0]]]], [[True, True]], [1], id="smaller-mean"),
        pytest.param([[[[1.0, 1.0]], [[2.0, 0.0]]]], [[True, True]], [0], id="tie-lowest-index"),
        pytest.param([[[[3.0, 0.0]], [[np.nan, np.nan]]]], [[True, False]], [0], id="absent-mode-skipped"),
        pytest.param([[[[-5.0, 0.0]], [[4.0, 0.0]]]], [[True, True]], [1], id="absolute-value"),
    ],
)
def test_best_mode_index(err, mask, expected):
    assert best_mode_index(np.array(err), np.array(mask)).tolist() == expected


# ----------------------------------------------------------------------------------------------------------
# Input validation and small samples
# ----------------------------------------------------------------------------------------------------------

_E = np.zeros((5, 2, 3, 2))
_M = np.ones((5, 2), bool)


@pytest.mark.parametrize(
    ("args", "match"),
    [
        pytest.param((_E[..., 0], _M, _E, _M, 0.1), r"err_d1: expected shape \(N, K, T, 2\)", id="err-3d"),
        pytest.param((_E, _M[:, :1], _E, _M, 0.1), r"err_d1: mode mask shape \(5, 1\)", id="mask-shape"),
        pytest.param((_E, _M, _E[:, :, :2], _M, 0.1), r"T=3 steps but err_d2 has T=2", id="t-mismatch"),
        pytest.param((_E, np.zeros((5, 2), bool), _E, _M, 0.1), r"5 instance\(s\) have no valid mode", id="no-mode"),
        pytest.param(
            (np.where(np.arange(5)[:, None, None, None] == 3, np.nan, _E), _M, _E, _M, 0.1),
            r"1 instance\(s\) have non-finite errors in a valid mode \(first index 3\)",
            id="nan-in-valid-mode",
        ),
        pytest.param((_E, _M, _E, _M, 0.0), r"alpha must be in \(0, 1\), got 0.0", id="alpha-0"),
        pytest.param((_E, _M, _E, _M, 1.5), r"alpha must be in \(0, 1\), got 1.5", id="alpha-1.5"),
    ],
)
def test_calibrate_rejects_bad_input(args, match):
    with pytest.raises(CalibrationError, match=match):
        calibrate(*args, Method.COPULA)


@pytest.mark.parametrize(
    ("method", "alpha", "n1", "n2", "status", "n_needed"),
    [
        pytest.param(Method.COPULA, 0.1, 50, 8, CalibrationStatus.INSUFFICIENT_DATA, 9, id="copula-n2-8"),
        pytest.param(Method.COPULA, 0.1, 50, 9, CalibrationStatus.OK, 0, id="copula-n2-9"),
        pytest.param(Method.COPULA, 0.1, 0, 20, CalibrationStatus.INSUFFICIENT_DATA, 9, id="copula-n1-0"),
        pytest.param(Method.COPULA, 0.1, 0, 0, CalibrationStatus.INSUFFICIENT_DATA, 9, id="copula-empty"),
        # T = 3: bonferroni splits alpha over 6 cells -> n1 + n2 >= ceil(6/0.1 - 1) = 59
        pytest.param(Method.BONFERRONI, 0.1, 29, 29, CalibrationStatus.INSUFFICIENT_DATA, 59, id="bonf-58"),
        pytest.param(Method.BONFERRONI, 0.1, 30, 29, CalibrationStatus.OK, 0, id="bonf-59"),
        # paper splits over s and d only -> n1 + n2 >= 19
        pytest.param(Method.PAPER, 0.1, 9, 9, CalibrationStatus.INSUFFICIENT_DATA, 19, id="paper-18"),
        pytest.param(Method.PAPER, 0.1, 10, 9, CalibrationStatus.OK, 0, id="paper-19"),
    ],
)
def test_small_sample_status(method, alpha, n1, n2, status, n_needed):
    rng = np.random.default_rng(0)
    e1, e2 = rng.normal(size=(n1, 2, 3, 2)), rng.normal(size=(n2, 2, 3, 2))
    iv = calibrate(e1, np.ones((n1, 2), bool), e2, np.ones((n2, 2), bool), alpha, method)
    assert iv.status is status
    assert iv.n_needed == n_needed
    assert iv.is_finite == (status is CalibrationStatus.OK)
    if status is CalibrationStatus.INSUFFICIENT_DATA:
        assert np.isinf(iv.q_s_m).all() and np.isinf(iv.q_d_m).all()  # never clipped


# ----------------------------------------------------------------------------------------------------------
# The tail above D1's largest value
# ----------------------------------------------------------------------------------------------------------

# n1 = 4, one step: D1 s = 1, 2, 3, 5 (tail: the top ceil(sqrt 4) = 2 values exceed x_(2) = 2 by 1 and 3, so
# beta_s = 2 above x_max = 5) and d = 1, 1, 1, 1 (beta_d = 0: no tail; one knot (1, 4), so G_d(e) = 4 e below
# 1). Five D2 units, one instance each: s = 0.5 -> G_s = 0.5; 2.5 -> 2.5; 4 -> 3 + (4 - 3) / 2 = 3.5;
# 6 -> 4 + (6 - 5) / 2 = 4.5; 9 -> 4 + (9 - 5) / 2 = 6, and G_d = 4 d = 0, 2, 2, 0.8, 0.4 below them.
TAIL_D1 = np.array([[1.0, 1.0], [2.0, 1.0], [3.0, 1.0], [5.0, 1.0]])[:, None, None, :]
TAIL_D2 = np.array([[0.5, 0.0], [2.5, 0.5], [4.0, 0.5], [6.0, 0.2], [9.0, 0.1]])[:, None, None, :]


def test_tail_fit_is_the_mean_excess_of_the_top_sqrt_n_values():
    x_max, beta = tail_fit(TAIL_D1[:, 0, 0, :])
    assert x_max.tolist() == [[5.0, 1.0]] and beta.tolist() == [[2.0, 0.0]]
    # n = 1: the single value is its own exceedance over 0; n = 10: k = 4 values over x_(6)
    assert tail_fit(np.array([[3.0]]))[1].tolist() == [[3.0]]
    x = np.arange(1.0, 11.0)[:, None] ** 2
    assert tail_fit(x)[1][0, 0] == pytest.approx(np.mean([49, 64, 81, 100]) - 36)
    # multiplicities: the multiset {2, 2, 3, 5} (k = 2 over 2: excesses 1, 3)
    assert tail_fit(TAIL_D1[:, 0, 0, :1], np.array([[[0], [2], [1], [1]]]))[1].tolist() == [[2.0]]
    # unit multiplicities (the audit's bootstrap) give the unweighted fit to the bit, whatever n
    rng = np.random.default_rng(1)
    for n in (1, 2, 3, 9, 10, 57, 1000):
        x = np.sort(rng.exponential(size=(n, 5)) * rng.random(5), axis=0)
        plain, ones = tail_fit(x), tail_fit(x, np.ones((2, n, 5), np.int64))
        assert np.array_equal(plain[0], ones[0][:1]) and np.array_equal(plain[1], ones[1][1:]), n


@pytest.mark.parametrize(
    ("alpha", "q_s", "q_d"),
    [
        # rank ceil(0.5 * 6) = 3: m = 3.5 -> s: 3 + 0.5 (5 - 3) = 4, d: 3.5 / 4 = 0.875 (below the tied D1 values)
        pytest.param(0.5, 4.0, 0.875, id="rank3-in-range"),
        pytest.param(0.4, 5.0 + 2.0 * 0.5, 1.0, id="rank4-tail"),  # rank ceil(0.6 * 6) = 4: m = 4.5 -> 5 + 2 * 0.5
        pytest.param(0.3, 5.0 + 2.0 * 2.0, 1.0, id="rank5-tail"),  # rank ceil(0.7 * 6) = 5: m = 6 -> 5 + 2 * 2
    ],
)
def test_copula_radius_in_the_tail_is_x_max_plus_beta_times_the_excess(alpha, q_s, q_d):
    m = np.ones((5, 1), bool)
    iv = calibrate(TAIL_D1, np.ones((4, 1), bool), TAIL_D2, m, alpha, Method.COPULA)
    assert iv.status is CalibrationStatus.OK and iv.guarantee is Guarantee.MARGINAL
    # in the tail the tail-less cell keeps x_max
    assert iv.q_s_m.tolist() == pytest.approx([q_s], rel=1e-15) and iv.q_d_m.tolist() == [q_d]
    # the coverage event is the score's: exactly the D2 points whose score is at most the level are covered
    rank = math.ceil((1 - alpha) * 6)
    assert joint_covered(TAIL_D2, m, iv.q_s_m, iv.q_d_m).tolist() == [i < rank for i in range(5)]
    assert calibrate(TAIL_D1, np.ones((4, 1), bool), TAIL_D2, m, 0.1, Method.COPULA).n_needed == 9  # rank 6 > 5


def test_copula_without_a_tail_scale_is_insufficient_beyond_the_largest_d1_value():
    # Every D1 error is 1.0: beta = 0 in every cell, so a D2 error above 1.0 has an infinite score.
    e1 = np.full((30, 1, 2, 2), 1.0)
    e2 = np.full((30, 1, 2, 2), 2.0)
    m = np.ones((30, 1), bool)
    iv = calibrate(e1, m, e2, m, 0.1, Method.COPULA)
    assert iv.status is CalibrationStatus.INSUFFICIENT_DATA and iv.guarantee is Guarantee.NONE
    assert np.isinf(iv.q_s_m).all() and iv.n_needed == 9
    assert "n1=30 D1 instances cannot resolve alpha=0.1" in iv.detail and "no tail scale" in iv.detail
    # D2 errors equal to D1's tied maximum score n1 exactly: the radius is that maximum
    iv = calibrate(e1, m, np.full((30, 1, 2, 2), 1.0), m, 0.1, Method.COPULA)
    assert iv.status is CalibrationStatus.OK and iv.q_s_m.tolist() == [1.0, 1.0]


def test_copula_tail_under_pac_and_agent_coverage():
    """The PAC rank and the agent target read the same score: the largest of a unit's instances' scores, then
    the binomial-tail rank."""
    # units 0..4, the first four one instance each as above; unit 4 also holds s = 6 (4.5) besides s = 9 (6)
    e2 = np.concatenate([TAIL_D2, TAIL_D2[3:4]])
    err = np.concatenate([TAIL_D1, e2])
    mask = np.ones((err.shape[0], 1), bool)
    units = np.array([0, 1, 2, 3, 10, 11, 12, 13, 14, 14])
    scen = np.zeros(err.shape[0], np.int64)
    out = calibrate_scenarios(err, mask, scen, ["normal_driving"], np.arange(4), np.arange(4, 10), [0.3], Method.COPULA,
                              units=units, coverage=Coverage.AGENT)
    iv = out[(POOLED_SCENARIO, 0.3)]
    # agent scores 0.5, 2.5, 3.5, 4.5, max(6, 4.5) = 6: rank 5 of 5 -> 6 -> s radius 5 + 2 * 2 = 9
    assert (iv.n_units, iv.q_s_m.tolist(), iv.q_d_m.tolist()) == (5, [9.0], [1.0])
    # PAC at delta 0.6: the smallest k with P(Bin(5, 0.7) >= k) <= 0.6 is 4 (0.528; k = 3: 0.837) -> 4.5 -> 5 + 2 * 0.5
    out = calibrate_scenarios(err, mask, scen, ["normal_driving"], np.arange(4), np.arange(4, 10), [0.3], Method.COPULA,
                              units=units, coverage=Coverage.AGENT, guarantee=Guarantee.PAC, delta=0.6)
    iv = out[(POOLED_SCENARIO, 0.3)]
    assert pac_rank(5, 0.3, 0.6) == 4
    assert (iv.guarantee, iv.q_d_m.tolist()) == (Guarantee.PAC, [1.0]) and iv.q_s_m[0] == pytest.approx(6.0, rel=1e-15)


# ----------------------------------------------------------------------------------------------------------
# Per-scenario calibration with fallback
# ----------------------------------------------------------------------------------------------------------


def test_calibrate_scenarios_insufficient_without_and_with_fallback_and_empty():
    # Every instance its own unit (units=None): the independent case, so counts of units are counts of instances.
    rng = np.random.default_rng(3)
    err, mask = synthetic_errors(rng, 1200, n_steps=4)
    # normal_driving: 1050 instances, lane_change: 150, roundabout: none. D1 = 2/3, D2 = 1/3.
    scenario = np.where(np.arange(1200) < 1050, 0, 1)
    names = ["normal_driving", "lane_change", "roundabout"]
    d1 = np.flatnonzero(np.arange(1200) % 3 != 0)
    d2 = np.flatnonzero(np.arange(1200) % 3 == 0)
    out = calibrate_scenarios(err, mask, scenario, names, d1, d2, [0.1, 0.01], Method.COPULA)
    pooled_radii = calibrate_scenarios(
        err, mask, scenario, names, d1, d2, [0.1, 0.01], Method.COPULA, fallback=True
    )

    assert list(out) == [(s, a) for s in [POOLED_SCENARIO, *names] for a in (0.1, 0.01)]
    pooled = out[(POOLED_SCENARIO, 0.1)]
    assert pooled.status is CalibrationStatus.OK and (pooled.n1, pooled.n2) == (800, 400)
    assert pooled == calibrate(err[d1], mask[d1], err[d2], mask[d2], 0.1, Method.COPULA)
    assert out[(POOLED_SCENARIO, 0.01)].status is CalibrationStatus.OK

    own = out[("normal_driving", 0.1)]
    assert (own.status, own.fallback, own.n1, own.n2) == (CalibrationStatus.OK, False, 700, 350)
    assert (own.guarantee, own.n_units) == (Guarantee.MARGINAL, 350)
    assert not np.array_equal(own.q_s_m, pooled.q_s_m)

    # lane_change: 50 D2 units are enough at 0.1 but not at 0.01 (needs 99)
    lane = out[("lane_change", 0.1)]
    assert (lane.status, lane.fallback, lane.n1, lane.n2) == (CalibrationStatus.OK, False, 100, 50)
    small = out[("lane_change", 0.01)]
    assert small.status is CalibrationStatus.INSUFFICIENT_DATA
    # No fallback by default: the class keeps its infinite radii and has no guarantee.
    assert (small.n_needed, small.fallback, small.n2, small.n_units) == (99, False, 50, 50)
    assert small.guarantee is Guarantee.NONE
    assert "50 D2 units (agents or logs) < 99 needed" in small.detail
    assert np.isinf(small.q_s_m).all() and np.isinf(small.q_d_m).all()

    empty = out[("roundabout", 0.1)]
    assert (empty.n1, empty.n2, empty.n_units, empty.status, empty.fallback) == (
        0, 0, 0, CalibrationStatus.INSUFFICIENT_DATA, False
    )
    assert empty.guarantee is Guarantee.NONE and np.isinf(empty.q_s_m).all()

    # --fallback pooled: the same cells get the pooled radii, labelled fallback and still without a guarantee;
    # every other cell is unchanged.
    for key in ((POOLED_SCENARIO, 0.1), (POOLED_SCENARIO, 0.01), ("normal_driving", 0.1), ("lane_change", 0.1)):
        assert pooled_radii[key] == out[key], key
    fb = pooled_radii[("lane_change", 0.01)]
    assert (fb.status, fb.n_needed, fb.fallback, fb.guarantee) == (
        CalibrationStatus.INSUFFICIENT_DATA, 99, True, Guarantee.NONE
    )
    assert fb.detail == small.detail
    assert np.array_equal(fb.q_s_m, out[(POOLED_SCENARIO, 0.01)].q_s_m)
    assert np.array_equal(fb.q_d_m, out[(POOLED_SCENARIO, 0.01)].q_d_m)
    empty_fb = pooled_radii[("roundabout", 0.1)]
    assert (empty_fb.status, empty_fb.fallback, empty_fb.guarantee) == (
        CalibrationStatus.INSUFFICIENT_DATA, True, Guarantee.NONE
    )
    assert np.array_equal(empty_fb.q_s_m, pooled.q_s_m)


@pytest.mark.parametrize(
    "method, n_units, alpha, status",
    [
        (Method.COPULA, 3, 0.2, CalibrationStatus.INSUFFICIENT_DATA),  # 3 agents < 4 needed at 0.2
        (Method.COPULA, 4, 0.2, CalibrationStatus.OK),
        (Method.COPULA, 8, 0.1, CalibrationStatus.INSUFFICIENT_DATA),  # 8 < 9 needed at 0.1
        (Method.COPULA, 9, 0.1, CalibrationStatus.OK),
        (Method.BONFERRONI, 4, 0.2, CalibrationStatus.OK),
    ],
    ids=["copula-3-units", "copula-4-units", "copula-8-units", "copula-9-units", "bonferroni-4-units"],
)
def test_calibration_needs_as_many_independent_units_as_the_rank(method, n_units, alpha, status):
    # 300 D2 instances: plenty as instances, but D2 holds only n_units agents (units spread round-robin). D1 is
    # large (2000 instances of 50 agents), so that at n_units = n_needed, where the rank is the largest of the
    # units' scores, D1 still resolves the level and only the number of units decides the status.
    rng = np.random.default_rng(5)
    n1 = 2000
    err, mask = synthetic_errors(rng, n1 + 300, n_steps=4)
    d1, d2 = np.arange(n1), np.arange(n1, n1 + 300)
    units = np.concatenate([np.arange(n1) % 50, 100 + np.arange(300) % n_units])
    scenario = np.zeros(n1 + 300, dtype=np.int64)
    out = calibrate_scenarios(err, mask, scenario, ["normal_driving"], d1, d2, [alpha], method, units=units)
    without = calibrate_scenarios(err, mask, scenario, ["normal_driving"], d1, d2, [alpha], method)
    assert without[(POOLED_SCENARIO, alpha)].status is CalibrationStatus.OK  # as instances there are plenty
    for key in ((POOLED_SCENARIO, alpha), ("normal_driving", alpha)):
        iv = out[key]
        if method is Method.BONFERRONI:  # its rank is set by D1 and D2 units together: 50 + 4 >= 39 needed
            assert (iv.status, iv.n_units, iv.guarantee) == (CalibrationStatus.OK, 54, Guarantee.MARGINAL)
            continue
        assert iv.status is status, key
        assert (iv.n_units, iv.n1, iv.n2) == (n_units, n1, 300)
        if status is CalibrationStatus.INSUFFICIENT_DATA:
            assert iv.n_needed == n_needed_for_rank(alpha) and iv.guarantee is Guarantee.NONE
            assert f"{n_units} D2 units (agents or logs) < {n_needed_for_rank(alpha)} needed" in iv.detail
            assert np.isinf(iv.q_s_m).all()
        else:
            assert iv.guarantee is Guarantee.MARGINAL and iv.is_finite
            # The rank is over units: at n_units = n_needed it is the largest of the n_units unit scores. With
            # coverage agent a unit's score is its largest, so the radii are those of the largest of all 300 D2
            # instance scores: the instance-level rank 300 of 300, ceil((1 - 0.005) * 301) = 300.
            agent = calibrate_scenarios(
                err, mask, scenario, ["normal_driving"], d1, d2, [alpha], method, units=units, coverage=Coverage.AGENT
            )[key]
            top = calibrate_scenarios(err, mask, scenario, ["normal_driving"], d1, d2, [0.005], method)[(key[0], 0.005)]
            assert conformal_rank(300, 0.005) == 300 and top.is_finite
            assert np.array_equal(agent.q_s_m, top.q_s_m) and np.array_equal(agent.q_d_m, top.q_d_m)
            # a drawn instance's score is at most its unit's largest, so the instance radii are at most these
            assert (iv.q_s_m <= agent.q_s_m).all() and (iv.q_d_m <= agent.q_d_m).all()


def test_pooled_name_matches_model():
    from replay.model import POOLED_LABEL

    assert POOLED_SCENARIO == POOLED_LABEL


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        pytest.param({"scenario_names": ["all"]}, "must not contain 'all'", id="name-all"),
        pytest.param({"scenario_names": ["a", "a"]}, "must be unique", id="dup-names"),
        pytest.param({"scenario": np.full(10, 3)}, r"codes must be in 0..0", id="code-range"),
        pytest.param({"d2_idx": np.arange(4, 8)}, "overlap", id="overlap"),
        pytest.param({"d1_idx": np.arange(5, 11)}, r"d1_idx: expected 1-D indices in 0..9", id="idx-range"),
        pytest.param({"alphas": []}, "alphas is empty", id="no-alpha"),
    ],
)
def test_calibrate_scenarios_rejects_bad_input(kwargs, match):
    args = {
        "err_sd_m": np.zeros((10, 1, 2, 2)),
        "mode_mask": np.ones((10, 1), bool),
        "scenario": np.zeros(10, np.int64),
        "scenario_names": ["a"],
        "d1_idx": np.arange(5),
        "d2_idx": np.arange(5, 10),
        "alphas": [0.5],
        "method": Method.COPULA,
    }
    args.update(kwargs)
    with pytest.raises(CalibrationError, match=match):
        calibrate_scenarios(**args)


# ----------------------------------------------------------------------------------------------------------
# Statistical guarantees
# ----------------------------------------------------------------------------------------------------------


def _coverage_runs(n_runs: int, n1: int, n2: int, n_test: int, alpha: float, data: str, seed0: int):
    """Joint coverage and mean box area per seeded run, for each method: fresh exchangeable data each run."""
    cov = {m: np.empty(n_runs) for m in Method}
    area = {m: np.empty(n_runs) for m in Method}
    for r in range(n_runs):
        rng = np.random.default_rng(seed0 + r)
        if data == "exchangeable":
            err, mask = synthetic_errors(rng, n1 + n2 + n_test)
        else:
            err, mask, _ = switching_errors(rng, n1 + n2 + n_test)
        (e1, m1), (e2, m2), (et, mt) = _split3((err, mask), n1, n2)
        for method in Method:
            iv = calibrate(e1, m1, e2, m2, alpha, method)
            cov[method][r] = joint_covered(et, mt, iv.q_s_m, iv.q_d_m).mean()
            area[method][r] = mean_box_area_m2(iv.q_s_m, iv.q_d_m)
    return cov, area


def _mean_se(x: np.ndarray) -> tuple[float, float]:
    return float(x.mean()), float(x.std(ddof=1) / np.sqrt(x.size))


def _assert_valid(cov, alpha: float, n2: int, label: str) -> None:
    for method in (Method.COPULA, Method.BONFERRONI):
        mean, se = _mean_se(cov[method])
        print(f"{label} {method.value}: mean joint coverage {mean:.4f} (SE {se:.4f}), target {1 - alpha}")
        assert mean >= 1 - alpha - 3 * se, (method, mean, se)
    # Upper bound 1 - alpha + 1/(n2+1) assumes untied joint scores. r is an integer count in 0..n1, so
    # n1 >> n2 keeps ties rare.
    mean, se = _mean_se(cov[Method.COPULA])
    assert mean <= 1 - alpha + 1 / (n2 + 1) + 3 * se, (mean, se)


def test_joint_coverage_valid_quick():
    alpha, n2 = 0.1, 200
    cov, _ = _coverage_runs(n_runs=100, n1=1000, n2=n2, n_test=300, alpha=alpha, data="exchangeable", seed0=10_000)
    _assert_valid(cov, alpha, n2, "quick")


@pytest.mark.slow
@pytest.mark.parametrize("alpha", [0.05, 0.1, 0.2])
def test_joint_coverage_valid_slow(alpha):
    n2 = 500
    cov, _ = _coverage_runs(n_runs=500, n1=2500, n2=n2, n_test=500, alpha=alpha, data="exchangeable", seed0=20_000)
    _assert_valid(cov, alpha, n2, f"slow alpha={alpha}")


def test_paper_under_covers_when_closest_mode_switches_and_copula_holds():
    alpha, n2 = 0.1, 200
    cov, area = _coverage_runs(n_runs=100, n1=1000, n2=n2, n_test=300, alpha=alpha, data="switching", seed0=30_000)
    paper, paper_se = _mean_se(cov[Method.PAPER])
    print(f"switching data: paper joint coverage {paper:.4f} (SE {paper_se:.4f})")
    assert paper < 1 - alpha - 0.1  # clearly below the target, not a sampling fluke
    _assert_valid(cov, alpha, n2, "switching")

    ratio = float(np.mean(area[Method.COPULA]) / np.mean(area[Method.BONFERRONI]))
    print(f"switching data: copula / bonferroni mean box area = {ratio:.3f}")
    assert ratio < 1.0


def test_paper_misses_exactly_the_switching_instances():
    # The cause of the under-coverage: where the closest mode switches, the per-step minimum sees a close
    # mode at every step, so the paper's boxes are too small for any single mode.
    err, mask, switch = switching_errors(np.random.default_rng(5), 1200 + 3000)
    (e1, m1), (e2, m2), (et, mt) = _split3((err, mask), 1000, 200)
    switch_test = switch[1200:]
    paper = calibrate(e1, m1, e2, m2, 0.1, Method.PAPER)
    copula = calibrate(e1, m1, e2, m2, 0.1, Method.COPULA)
    paper_cov = joint_covered(et, mt, paper.q_s_m, paper.q_d_m)
    copula_cov = joint_covered(et, mt, copula.q_s_m, copula.q_d_m)
    assert paper_cov[switch_test].mean() < 0.02
    assert copula_cov[switch_test].mean() > 0.5


def test_switching_data_has_switches():
    # Guard the generator: the defect test is only meaningful if no single mode is close all along.
    _, _, switch = switching_errors(np.random.default_rng(0), 2000)
    assert 0.35 < switch.mean() < 0.45


def test_efficiency_copula_narrower_than_bonferroni_exchangeable():
    cov, area = _coverage_runs(n_runs=20, n1=1000, n2=200, n_test=10, alpha=0.1, data="exchangeable", seed0=40_000)
    ratio = float(np.mean(area[Method.COPULA]) / np.mean(area[Method.BONFERRONI]))
    print(f"exchangeable data: copula / bonferroni mean box area = {ratio:.3f}")
    assert ratio < 1.0


# ----------------------------------------------------------------------------------------------------------
# Interval and serialisation
# ----------------------------------------------------------------------------------------------------------


def _iv(**kw) -> Interval:
    base = dict(
        method=Method.COPULA, alpha=0.1, q_s_m=[1.0, 2.0], q_d_m=[0.5, 0.7], n1=10, n2=10,
        status=CalibrationStatus.OK, n_needed=0,
    )
    base.update(kw)
    return Interval(**base)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        pytest.param({"q_s_m": [[1.0, 2.0]]}, r"q_s_m: expected shape \(T,\), got \(1, 2\)", id="2d"),
        pytest.param({"q_d_m": [1.0]}, r"q_s_m shape \(2,\) differs from q_d_m shape \(1,\)", id="len"),
        pytest.param({"q_s_m": [1.0, -1.0]}, "radii must be >= 0", id="negative"),
        pytest.param({"q_d_m": [1.0, np.nan]}, "radii must be >= 0", id="nan"),
        pytest.param({"alpha": 1.0}, r"alpha: must be a number in \(0, 1\)", id="alpha"),
        pytest.param({"alpha": "0.1"}, r"alpha: must be a number in \(0, 1\), got '0.1'", id="alpha-str"),
        pytest.param({"n1": -1}, "n1: must be a non-negative integer", id="n1"),
        pytest.param({"n_needed": 2.5}, "n_needed: must be a non-negative integer", id="n_needed"),
        pytest.param({"n2": "7"}, "n2: must be a non-negative integer, got '7'", id="n2-str"),
        pytest.param({"q_s_m": ["a", "b"]}, "q_s_m: expected numbers", id="q-str"),
        pytest.param(
            {"method": "magic"}, r"method: 'magic' is not one of \['copula', 'bonferroni', 'paper'\]", id="method"
        ),
        pytest.param({"n_needed": 5}, "status ok requires n_needed=0 and fallback=false", id="ok-with-needed"),
        pytest.param({"fallback": True}, "status ok requires n_needed=0 and fallback=false", id="ok-with-fallback"),
    ],
)
def test_interval_checks_itself(kwargs, match):
    with pytest.raises(CalibrationError, match=match):
        _iv(**kwargs)


def test_interval_arrays_are_read_only_copies():
    q = np.array([1.0, 2.0])
    iv = _iv(q_s_m=q)
    q[0] = 99.0
    assert iv.q_s_m.tolist() == [1.0, 2.0]
    with pytest.raises(ValueError):
        iv.q_s_m[0] = 5.0


def _calibration_file() -> CalibrationFile:
    rng = np.random.default_rng(7)
    err, mask = synthetic_errors(rng, 200, n_steps=3)
    scenario = (np.arange(200) % 3 == 0).astype(np.int64)
    ivs = calibrate_scenarios(
        err, mask, scenario, ["normal_driving", "lane_change"], np.arange(0, 200, 2), np.arange(1, 200, 2),
        [0.1, 0.005], Method.COPULA,
    )
    cs = CalibrationSet(
        predictor="planner-net v2.1",
        step_s=0.1,
        n_steps=3,
        method=Method.COPULA,
        alphas=(0.1, 0.005),
        intervals=ivs,
        config={"split_seed": 0, "cal_fraction": 0.5, "d1_fraction": 0.5, "split_unit": "agent"},
        split=SplitKeys(d1=["log/1/100"], d2=["log/2/100", 7], test=[]),
    )
    other = CalibrationSet(
        predictor="baseline",
        step_s=0.5,
        n_steps=3,
        method=Method.COPULA,
        alphas=(0.1,),
        intervals={("all", 0.1): ivs[("all", 0.1)]},
    )
    return CalibrationFile({"planner-net v2.1": cs, "baseline": other})


def test_round_trip_validates_against_schema():
    cf = _calibration_file()
    d = cf.to_json_dict()
    schema = json.loads(SCHEMA_PATH.read_text())
    jsonschema.Draft202012Validator.check_schema(schema)
    jsonschema.Draft202012Validator(schema).validate(d)
    # infinite radii are written as "inf": alpha 0.005 needs n2 >= 199, the pooled set has 100
    intervals = d["predictors"]["planner-net v2.1"]["intervals"]
    lane = next(i for i in intervals if i["scenario"] == "lane_change" and i["alpha"] == 0.005)
    assert lane["status"] == "insufficient_data" and lane["fallback"] is False  # no fallback by default
    assert (lane["guarantee"], lane["q_s_m"], lane["n_needed"]) == ("none", ["inf", "inf", "inf"], 199)
    pooled = intervals[0]
    assert (pooled["scenario"], pooled["alpha"], pooled["q_s_m"]) == ("all", 0.005, ["inf", "inf", "inf"])
    assert intervals[1]["alpha"] == 0.1 and all(isinstance(x, float) for x in intervals[1]["q_s_m"])
    back = CalibrationFile.from_json_dict(json.loads(json.dumps(d)))
    assert back == cf
    assert back.to_json_dict() == d


def test_schema_rejects_a_nan_like_radius():
    d = _calibration_file().to_json_dict()
    d["predictors"]["baseline"]["intervals"][0]["q_s_m"][0] = "nan"
    schema = json.loads(SCHEMA_PATH.read_text())
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.Draft202012Validator(schema).validate(d)


def _mutate(path: list, value):
    def apply(d):
        target = d
        for key in path[:-1]:
            target = target[key]
        if value is KeyError:
            del target[path[-1]]
        else:
            target[path[-1]] = value
        return d

    return apply


@pytest.mark.parametrize(
    ("mutate", "match"),
    [
        pytest.param(
            _mutate(["format_version"], 1),
            "version 1 is not 'uqreplay.Calibration' version 2; recalibrate with this uqreplay",
            id="version",
        ),
        pytest.param(_mutate(["schema"], "other"), "schema 'other'", id="schema-name"),
        pytest.param(
            _mutate(["predictors", "baseline", "n_steps"], KeyError),
            r"predictors\['baseline'\]: missing field 'n_steps'",
            id="missing",
        ),
        pytest.param(
            _mutate(["predictors", "baseline", "method"], "magic"), r"\.method: 'magic' is not one of", id="method"
        ),
        pytest.param(
            _mutate(["predictors", "baseline", "intervals", 0, "q_d_m"], [1.0, "wide", 2.0]),
            r"intervals\[0\]\.q_d_m\[1\]: expected a number or 'inf', got 'wide'",
            id="radius",
        ),
        pytest.param(_mutate(["predictors", "baseline", "n_steps"], 4), r"has T=3 radii, expected n_steps=4", id="T"),
        pytest.param(_mutate(["predictors", "baseline", "alphas"], [0.2]), r"not in alphas \[0.2\]", id="alpha"),
    ],
)
def test_from_json_dict_rejects_corrupted(mutate, match):
    d = mutate(_calibration_file().to_json_dict())
    with pytest.raises(CalibrationError, match=match):
        CalibrationFile.from_json_dict(d)


@pytest.mark.parametrize(
    ("n_steps", "step_s", "ok"),
    [(3, 0.1, True), (3, 0.1 + 1e-12, True), (4, 0.1, False), (3, 0.2, False)],
    ids=["same", "float-noise", "T", "step"],
)
def test_check_compatible(n_steps, step_s, ok):
    cs = _calibration_file().get("planner-net v2.1")
    if ok:
        cs.check_compatible(n_steps, step_s)
    else:
        with pytest.raises(CalibrationError) as exc:
            cs.check_compatible(n_steps, step_s)
        msg = str(exc.value)
        assert "'planner-net v2.1'" in msg and "expects T=3 steps of step_s=0.1 s" in msg
        assert f"found T={n_steps} steps of step_s={step_s} s" in msg


def test_lookups_name_what_is_available():
    cf = _calibration_file()
    with pytest.raises(CalibrationError, match=r"no predictor 'nope'; it holds \['baseline', 'planner-net v2.1'\]"):
        cf.get("nope")
    cs = cf.get("planner-net v2.1")
    assert cs.scenarios == ("all", "lane_change", "normal_driving")
    assert cs.interval("lane_change", 0.1).n2 == 33
    with pytest.raises(CalibrationError, match=r"no interval for scenario 'intersection' at alpha=0.1"):
        cs.interval("intersection", 0.1)


def test_save_load_round_trip_is_atomic_and_deterministic(tmp_path):
    cf = _calibration_file()
    path = tmp_path / "cal.json"
    save_calibration(path, cf)
    first = path.read_bytes()
    assert load_calibration(path) == cf
    save_calibration(path, load_calibration(path))
    assert path.read_bytes() == first  # canonical: sorted keys, exact floats
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cal.json"]  # no temp file left behind


def test_save_failure_keeps_previous_file(tmp_path):
    cf = _calibration_file()
    path = tmp_path / "cal.json"
    save_calibration(path, cf)
    before = path.read_bytes()
    bad = CalibrationFile({"x": CalibrationSet("x", 0.1, 3, Method.COPULA, (0.1,), {}, config={"obj": object()})})
    with pytest.raises(TypeError):
        save_calibration(path, bad)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cal.json"]


@pytest.mark.parametrize(
    ("content", "error", "match"),
    [
        pytest.param(None, InputError, "cannot read calibration file", id="missing"),
        pytest.param(b"{not json", CalibrationError, "is not valid JSON", id="garbage"),
        pytest.param(
            b'{"schema": "uqreplay.Calibration"}', CalibrationError, "missing field 'format_version'", id="partial"
        ),
    ],
)
def test_load_rejects_bad_files(tmp_path, content, error, match):
    path = tmp_path / "cal.json"
    if content is not None:
        path.write_bytes(content)
    with pytest.raises(error, match=match):
        load_calibration(path)


# ----------------------------------------------------------------------------------------------------------
# float32 errors and row indices (the evaluation passes the stored float32 and D1 / D2 as indices)
# ----------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("method", list(Method))
def test_calibrate_scenarios_on_float32_equals_float64_in_any_block_size(method, monkeypatch):
    import replay.calibration.ranks as ranks
    import replay.calibration.scores as scores

    err, mask = synthetic_errors(np.random.default_rng(21), 600, n_modes=4, n_steps=6)
    err32 = err.astype(np.float32)
    scenario = np.random.default_rng(22).integers(0, 3, 600)
    scenario[:590][scenario[:590] == 2] = 0  # ten held-out instances of class 2: insufficient, falls back
    # 250 units of two or three instances each, every unit on one side (i and i + 250 have the same parity):
    # 125 D1 and 125 D2 units, enough for bonferroni's 2T = 12 cells at 0.1 (119 units).
    units = np.arange(600) % 250
    d1, d2 = np.arange(0, 500, 2), np.arange(1, 500, 2)
    args = (mask, scenario, ["a", "b", "c"], d1, d2, [0.2, 0.1], method)
    kw = {"units": units, "fallback": True}
    ref = calibrate_scenarios(err32.astype(np.float64), *args, **kw)
    assert calibrate_scenarios(err32, *args, **kw) == ref
    monkeypatch.setattr(scores, "_SCORE_BLOCK_ELEMENTS", 5 * 4 * 6 * 2)  # blocks of 5 instances
    monkeypatch.setattr(ranks, "_RANK_BLOCK_ELEMENTS", 3 * 4 * 6 * 2)  # ranks in blocks of 3
    assert calibrate_scenarios(err32, *args, **kw) == ref
    assert ref[("all", 0.1)].status is CalibrationStatus.OK and ref[("c", 0.1)].fallback
    for coverage in Coverage:  # the unit draw (instance) and the unit maximum (agent) see the same values too
        kw = {"units": units, "coverage": coverage, "guarantee": Guarantee.PAC, "seed": 4}
        assert calibrate_scenarios(err32, *args, **kw) == calibrate_scenarios(err32.astype(np.float64), *args, **kw)


def test_count_leq_sorted_equals_the_stacked_count():
    from replay.calibration.ranks import _count_leq, _count_leq_sorted

    rng = np.random.default_rng(5)
    ref = np.sort(np.round(rng.random((40, 6)), 1), axis=0)  # ties within columns
    queries = np.round(rng.random((30, 6)) * 1.2 - 0.1, 1)  # ties with the references, below and above them
    queries[3, 2] = np.nan
    got = _count_leq_sorted(np.ascontiguousarray(ref.T), queries)
    np.testing.assert_array_equal(got, _count_leq(ref, queries))
    assert got[3, 2] == 40 and got.min() == 0 and got.max() == 40


def test_copula_joint_scores_of_rows_equal_those_of_the_gathered_rows():
    from replay.calibration import best_mode_abs_err, copula_joint_scores

    err, mask = synthetic_errors(np.random.default_rng(8), 300, n_steps=4)
    sorted_d1 = np.sort(best_mode_abs_err(err[:100], mask[:100]), axis=0)
    rows = np.arange(100, 300, 3)
    e32 = err.astype(np.float32)
    got = copula_joint_scores(sorted_d1, e32, mask, rows=rows)
    np.testing.assert_array_equal(got, copula_joint_scores(sorted_d1, e32[rows].astype(np.float64), mask[rows]))
    # the interpolated CDF is continuous: every D2 instance has its own score (the step CDF tied them on counts)
    assert got.min() >= 0 and np.unique(got).size == got.size
    in_range = got < 100  # above D1's largest value, 100 + the excess in tail scales
    assert in_range.any() and (~in_range).any()


def test_bad_rows_are_named_by_their_position_in_d1_or_d2():
    err = np.zeros((10, 1, 2, 2), dtype=np.float32)
    err[7, 0, 1, 0] = np.nan  # the third D2 instance
    args = (np.ones((10, 1), bool), np.zeros(10, np.int64), ["a"], np.arange(5), np.arange(5, 10), [0.5], Method.COPULA)
    with pytest.raises(CalibrationError, match=r"err_d2: 1 instance\(s\) have non-finite errors in a valid mode \(first index 2\)"):
        calibrate_scenarios(err, *args)
    mask = np.ones((10, 1), bool)
    mask[[1, 3]] = False
    with pytest.raises(CalibrationError, match=r"err_d1: 2 instance\(s\) have no valid mode \(first index 1\)"):
        calibrate_scenarios(np.zeros((10, 1, 2, 2)), mask, *args[1:])
