"""The vectorised evaluation against the implementations it replaced, on small inputs: the same values (to the
last bit where the arithmetic is the same; to the optimiser's tolerance for the reliability fits).

The previous implementations are written out here, as they were, in their plain form: one set of radii at a time
(coverage, union area), a count per (mode, cell) then the min-max (the floor of the copula ranks), a
pseudo-inverse per grid point (the fits' start screen), ``scipy.optimize.curve_fit`` (the refinement), one cell at a time (the discriminator).
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import curve_fit

from replay import jit, metrics
from replay.calibration.ranks import _count_leq_sorted, copula_joint_scores, interp_cdf, tail_fit, tie_ends
from replay.reliability import Family, RiskConfig, discriminate, discriminate_many, fit_reliability, fit_reliability_many
from replay.reliability.scaled_models import _KERNELS
from replay.reliability.varpro import grid_sse, refine, solve_linear


def _boxes(seed: int, n: int = 40, k: int = 4, t: int = 6, integer: bool = False):
    rng = np.random.default_rng(seed)
    pred = rng.normal(0.0, 2.0, (n, k, t, 2))
    err = rng.normal(0.0, 1.0, (n, k, t, 2))
    q = np.abs(rng.normal(1.0, 0.5, (n, 3, t, 2)))
    if integer:  # touching and coinciding boxes: ties between edges
        pred, q, err = np.round(pred), np.round(q * 2.0) / 2.0, np.round(err * 2.0) / 2.0
    mask = rng.random((n, k)) < 0.7
    mask[np.arange(n), rng.integers(0, k, n)] = True
    pred[~mask] = np.nan
    return pred, err, mask, q


# ---------------------------------------------------------------------------------------------------------------
# Measurement: every set of radii at once = one set at a time
# ---------------------------------------------------------------------------------------------------------------


def test_joint_covered_sets_hand_case() -> None:
    # one instance, two modes, two steps: mode 1 is inside the first radii at both steps, neither mode the second's
    err = np.array([[[[0.5, 0.1], [2.0, 0.1]], [[0.5, 0.1], [0.5, 0.1]]]])
    q = np.array([[[[1.0, 1.0], [1.0, 1.0]], [[1.0, 1.0], [0.4, 1.0]], [[np.inf, 0.1], [np.inf, 0.1]]]])
    assert metrics.joint_covered_sets(err, np.array([[True, True]]), q).tolist() == [[True, False, True]]
    assert metrics.joint_covered_sets(err, np.array([[True, False]]), q).tolist() == [[False, False, True]]


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("integer", [False, True], ids=["real", "ties"])
def test_joint_covered_sets_equals_one_set_at_a_time(seed: int, integer: bool) -> None:
    _, err, mask, q = _boxes(seed, integer=integer)
    got = metrics.joint_covered_sets(err.astype(np.float32), mask, q)
    for a in range(q.shape[1]):
        for i in range(err.shape[0]):  # the previous call: shared radii, so one instance at a time here
            want = metrics.joint_covered(err[i : i + 1].astype(np.float32), mask[i : i + 1], q[i, a, :, 0], q[i, a, :, 1])
            assert got[i, a] == want[0]


@pytest.mark.parametrize("compiled", [False, True], ids=["numpy", "numba"])
@pytest.mark.parametrize("integer", [False, True], ids=["real", "ties"])
def test_union_areas_equal_one_set_at_a_time_bitwise(compiled: bool, integer: bool) -> None:
    if compiled and not jit.HAVE_NUMBA:
        pytest.skip("numba is not installed")
    pred, _, mask, q = _boxes(7, integer=integer)
    q[3, 1, 2, 0] = np.inf  # an infinite radius at one step: that instance's mean is +inf for that set only
    prev = jit.set_enabled(compiled)
    try:
        got = metrics.union_areas_m2(pred, mask, q[..., 0], q[..., 1])
        for a in range(q.shape[1]):
            for i in range(pred.shape[0]):
                want = metrics.union_area_m2(pred[i : i + 1], mask[i : i + 1], q[i, a, :, 0], q[i, a, :, 1])
                assert got[i, a] == want[0] or (np.isinf(got[i, a]) and np.isinf(want[0]))
    finally:
        jit.set_enabled(prev)
    assert np.isinf(got[3, 1]) and np.isfinite(got[3, 0]) and np.isfinite(got[3, 2])


def test_union_areas_hand_case() -> None:
    # two 2 x 1 boxes overlapping by half in s: 3 m^2; with half-widths (1, 1) they are 2 x 2 and overlap by 2: 6
    pred = np.array([[[[0.0, 0.0]], [[1.0, 0.0]]]])
    q_s, q_d = np.array([[[1.0], [1.0]]]), np.array([[[0.5], [1.0]]])
    for compiled in ([False, True] if jit.HAVE_NUMBA else [False]):
        prev = jit.set_enabled(compiled)
        try:
            assert metrics.union_areas_m2(pred, np.ones((1, 2), bool), q_s, q_d).tolist() == [[3.0, 6.0]]
        finally:
            jit.set_enabled(prev)


# ---------------------------------------------------------------------------------------------------------------
# Calibration: the copula score's interpolated CDF against np.interp, and its floor against the counts' min-max
# ---------------------------------------------------------------------------------------------------------------


def _counted(sorted_d1: np.ndarray, e: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """The step CDF's score: every (mode, cell) count, the max over cells, the min over the valid modes."""
    n1, cells = sorted_d1.shape[0], sorted_d1.shape[1] * sorted_d1.shape[2]
    counts = _count_leq_sorted(sorted_d1.reshape(n1, cells).T.copy(), e.reshape(-1, cells)).reshape(e.shape[0], -1, cells)
    return np.where(mask, counts.max(axis=2), n1 + 1).min(axis=1)


def test_copula_ranks_hand_case() -> None:
    # DESIGN.md's example: D1 rows (i, 10 i), so G_s(e) = e and G_d(e) = e / 10 inside D1's range; D2 rows' scores
    # 2.5, 4.5, 8.5 and 9.25 (the d error 95 is above every D1 value: 9 + (95 - 90) / 20, docs/method.md)
    d1 = np.sort(np.array([[i, 10.0 * i] for i in range(1, 10)]), axis=0)[:, None, :]
    d2 = np.array([[2.5, 15], [4.5, 45], [8.5, 25], [1.5, 95]])[:, None, None, :]
    got = copula_joint_scores(d1, d2, np.ones((4, 1), bool))
    assert got.tolist() == [2.5, 4.5, 8.5, 9.25]


@pytest.mark.parametrize("seed", range(5))
def test_interp_cdf_is_np_interp_through_the_knots(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n1, n2, cells = int(rng.integers(1, 60)), 200, 6
    ref = np.sort(np.round(np.abs(rng.normal(size=(n1, cells))), 1), axis=0)  # ties, and zeros
    e = np.round(np.abs(rng.normal(size=(n2, cells))) * 1.2, 2)  # ties with the D1 values, below and above them
    x_max, beta = (a[0] for a in tail_fit(ref))
    got = interp_cdf(np.ascontiguousarray(ref.T), tie_ends(np.ascontiguousarray(ref.T)), e, x_max, beta)
    for c in range(cells):  # the knots (0, 0) and (v, #{x <= v}) for each distinct v (v = 0 replaces (0, 0))
        v = np.unique(ref[:, c])
        xp = np.r_[0.0, v] if v[0] > 0 else v
        fp = np.r_[0.0, np.searchsorted(ref[:, c], v, side="right")] if v[0] > 0 else np.searchsorted(ref[:, c], v, side="right")
        inside = e[:, c] <= x_max[c]
        np.testing.assert_allclose(got[inside, c], np.interp(e[inside, c], xp, fp), rtol=1e-13, atol=1e-13)
        with np.errstate(divide="ignore", invalid="ignore"):
            tail = np.where(beta[c] > 0, n1 + (e[~inside, c] - x_max[c]) / beta[c], np.inf)
        np.testing.assert_array_equal(got[~inside, c], tail)


@pytest.mark.parametrize("seed", range(5))
def test_interpolated_score_floor_is_the_counts_min_max(seed: int) -> None:
    # Without ties in D1, G lies in [count, count + 1) inside D1's range, and floor commutes with min and max.
    rng = np.random.default_rng(seed)
    n1, n2, k, t = int(rng.integers(2, 60)), 50, 3, 4
    sorted_d1 = np.sort(np.abs(rng.normal(size=(n1, t, 2))), axis=0)
    e = np.abs(rng.normal(size=(n2, k, t, 2))) * 0.8
    mask = rng.random((n2, k)) < 0.7
    mask[np.arange(n2), rng.integers(0, k, n2)] = True
    got = copula_joint_scores(sorted_d1, e, mask)
    counted = _counted(sorted_d1, e, mask)
    in_range = counted < n1
    assert in_range.sum() > 10
    np.testing.assert_array_equal(np.floor(got[in_range]), counted[in_range])
    assert (got[~in_range] >= n1).all()


# ---------------------------------------------------------------------------------------------------------------
# Reliability: the batched least squares against a pseudo-inverse per grid point and curve_fit
# ---------------------------------------------------------------------------------------------------------------


def _curve(u: np.ndarray) -> np.ndarray:
    return 0.2 + 0.5 * u + 0.1 * np.exp(2.0 * u) + 0.05 * np.sin(9.0 * u)


@pytest.mark.parametrize("name", ["PE", "PSD", "PSDE"])
def test_grid_screen_equals_a_pseudo_inverse_per_grid_point(name: str) -> None:
    kernel = _KERNELS[name]
    u = np.linspace(0.05, 1.0, 30)
    v = np.stack([_curve(u), _curve(u) ** 1.5])
    masks = np.stack([np.arange(30) < 18, np.ones(30, bool)])
    grid = kernel.grid()
    got = grid_sse(kernel, u, masks, v, grid)  # (masks, grid, right-hand sides)
    for c, m in enumerate(masks):
        design = kernel.design(u[m], grid)  # the previous screen: pinv of each grid point's design
        for a in range(2):
            lin = np.einsum("gpn,n->gp", np.linalg.pinv(design), v[a, m])
            want = ((np.einsum("gnp,gp->gn", design, lin) - v[a, m]) ** 2).sum(axis=1)
            best = np.argsort(want, kind="stable")[:3]
            np.testing.assert_allclose(got[c, best, a], want[best], rtol=1e-8, atol=1e-14)
            assert np.argmin(got[c, :, a]) == np.argmin(want)


def test_refinement_reaches_curve_fits_optimum() -> None:
    """A PE fit from one start: the batched Newton method and the previous refinement (curve_fit over the nonlinear
    parameter, the linear ones solved by least squares inside the model) agree on the optimum, and the batched
    one's squared error is not larger."""
    kernel = _KERNELS["PE"]
    u = np.linspace(0.05, 1.0, 25)
    v = 0.3 + 0.2 * u - 0.1 * u**2 + 0.4 * np.exp(6.0 * (u - 1.0)) + 0.003 * np.sin(17.0 * u)  # g = 6, well posed
    res = refine(np.array([[False, True]]), u[None], np.ones((1, 25), bool), v[None], np.array([[0.0, 0.0, 3.0]]),
                 1e-6, 100)
    assert res.ok[0]
    _, sse = solve_linear(kernel, u[None], np.ones((1, 25)), v[None], res.theta[:, [2]])

    def reduced(uu: np.ndarray, g: float) -> np.ndarray:
        design = kernel.design(uu, np.array([[g]]))[0]
        return design @ np.linalg.lstsq(design, v, rcond=None)[0]

    (g_cf,), _ = curve_fit(reduced, u, v, p0=[3.0], bounds=([-10.0], [10.0]), ftol=1e-12, xtol=1e-12)
    sse_cf = float(np.sum((reduced(u, g_cf) - v) ** 2))
    assert sse[0] <= sse_cf * (1 + 1e-9)
    np.testing.assert_allclose(res.theta[0, 2], g_cf, rtol=1e-4)


def _noisy(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    x = np.linspace(0.1, 5.0, n)
    rng = np.random.default_rng(seed)
    return x, 0.4 + 0.6 * x + 0.03 * np.exp(1.2 * x) + 0.05 * np.exp(-((x - 2.5) ** 2)) + rng.normal(0, 0.02, n)


def test_fits_in_one_batch_equal_the_fits_one_at_a_time() -> None:
    cases = [(*_noisy(40, s), fam) for s, fam in enumerate([Family.PE, Family.PSD, Family.PSDE_PSD, Family.P])]
    cases.append(cases[0])  # an exact repeat is fitted once, with the same result
    x = np.linspace(0.1, 4.0, 16)
    cases.append((x, np.where(np.arange(16) >= 12, np.inf, 1.0 + x), Family.PSD))  # no fit
    batch = fit_reliability_many([c[0] for c in cases], [c[1] for c in cases], [c[2] for c in cases])
    for (xs, ys, fam), got in zip(cases, batch):
        one = fit_reliability(xs, ys, fam)
        assert got.family_used is one.family_used and got.status is one.status
        assert got.breakpoint_step == one.breakpoint_step
        np.testing.assert_allclose(got.r2, one.r2, rtol=1e-12, equal_nan=True)
        np.testing.assert_allclose(got.predict(xs), one.predict(xs), rtol=1e-9)
    assert batch[4] is batch[0]


def test_discriminate_many_equals_one_cell_at_a_time() -> None:
    t = np.arange(1, 21, dtype=float)
    mae = np.stack([0.2 * t, 0.05 * t], axis=1)
    cells = [np.stack([0.6 * t * f, 0.15 * t * f + 0.01 * np.sin(t)], axis=1) for f in (1.0, 1.3, 0.8)]
    cells.append(np.stack([0.6 * t, np.full(20, np.inf)], axis=1))
    fams = [Family.PSD, Family.PE, Family.P, Family.PSD]
    many = discriminate_many([mae] * 4, cells, 0.5, fams, RiskConfig())
    for q, fam, got in zip(cells, fams, many):
        one = discriminate(mae, q, 0.5, fam, RiskConfig())
        assert got.status is one.status and got.critical == one.critical
        np.testing.assert_allclose(got.widths_sd_m, one.widths_sd_m, rtol=1e-9)
