"""Per-resample recalibration: a weighted CopulaCPTS over many resamples, and critical times from its radii.

Pure numpy; no I/O. Box area and critical times depend only on the calibration. They are recomputed per
resample by a *weighted* CopulaCPTS (:func:`weighted_copula_radii`): D1 and D2 units get the resample's
weights, the marginal CDFs and the conformal rank become weighted, and the radii are read off again, all
vectorised over resamples. The rank runs over units as ``replay.calibration.calibrate_scenarios`` ranks them
(:func:`prepare_copula` with ``units_d2``: one score per D2 unit, the same randomly drawn instance's for
``--coverage instance``, the largest for ``--coverage agent``; marginal or PAC rank), so with unit weights
it reproduces the run's calibration exactly (tested); without ``units_d2`` every D2 instance is its own unit,
as ``replay.calibration.calibrate`` ranks them.
Refitting the reliability models per resample (seconds each) is not affordable, so the critical time of a
resample is read from its raw radii (:func:`critical_time_from_radii`: the risk of ``q_t`` instead of the fitted
``RM(MAE_t)``; an infinite radius has risk 1), and the compared statistic is that raw critical time itself,
observed and resampled alike (the fitted times are reported beside it). Centring the raw spread on the fitted
difference instead would ignore how unstable the two-segment fits are: on the demo it makes an undesigned 4 s
lane-change difference significant (fitted 5.6 -> 1.5 s, raw 3.6 -> 3.0 s). Only the first ``R_cal`` rows of
the weights are used for these (:data:`DEFAULT_CAL_RESAMPLES`).
"""

from __future__ import annotations

from dataclasses import dataclass
from fractions import Fraction

import numpy as np

from replay.calibration import Coverage, Guarantee, best_mode_abs_err
from replay.calibration.ranks import (
    _bracket_cdf, _count_leq, _float_bisect, _segment_cdf, pac_rank, tail_excess, tail_fit, tie_ends,
)
from replay.calibration.units import unit_index, unit_scores
from replay.typing import NDArrayBool, NDArrayFloat, NDArrayInt

__all__ = ["DEFAULT_CAL_RESAMPLES", "CopulaPrep", "critical_time_from_radii", "prepare_copula", "weighted_copula_radii"]


DEFAULT_CAL_RESAMPLES = 400
"""Resamples used for the calibration-dependent metrics (the weighted copula is ~40 ms per resample on the demo)."""

_CHUNK_ELEMENTS = 1 << 23  # gathered CDF values per block in weighted_copula_radii (~32 MB of int32)


@dataclass(frozen=True)
class CopulaPrep:
    """The weight-independent part of one scenario's copula calibration.

    Attributes:
        sorted_d1: (n1, C) D1 best-mode |err| sorted per cell, C = 2T cells ordered (t, s/d).
        order_d1: (n1, C) D1 instance (row of the D1 set) at each sorted position.
        counts_d2: (m, K, C) int32, per kept D2 instance, mode and cell, how many D1 values are <= its |err|.
        mask_d2: (m, K) valid modes of the kept D2 instances.
        abs_d2: (m, K, C) float64 |err| of the kept D2 instances (0 for absent modes): the tail scores read it.
        weight_rows: (U,) for each D2 unit (in sorted order of the unit keys), the D2 instance whose weight is
            the unit's; None: every D2 instance is its own unit (m = n2).
        unit_of: (m,) dense unit code of each kept D2 instance when a unit's score is the largest of several
            (``Coverage.AGENT``); None when every kept instance is one unit's score.
    """

    sorted_d1: NDArrayFloat
    order_d1: NDArrayInt
    counts_d2: np.ndarray
    mask_d2: NDArrayBool
    abs_d2: NDArrayFloat
    weight_rows: NDArrayInt | None = None
    unit_of: NDArrayInt | None = None

    @property
    def n_steps(self) -> int:
        """T."""
        return self.sorted_d1.shape[1] // 2


def prepare_copula(
    err_d1: NDArrayFloat,
    mask_d1: NDArrayBool,
    err_d2: NDArrayFloat,
    mask_d2: NDArrayBool,
    units_d2: np.ndarray | None = None,
    coverage: Coverage = Coverage.INSTANCE,
    rng: np.random.Generator | None = None,
) -> CopulaPrep:
    """Sort D1 and count, for every D2 score, the D1 values below it (the unweighted CDF ranks).

    Args:
        err_d1: (n1, K, T, 2) signed errors of D1; mask_d1: (n1, K).
        err_d2: (n2, K, T, 2) signed errors of D2; mask_d2: (n2, K).
        units_d2: (n2,) the unit of each D2 instance: the rank then runs over units, one score each, as
            ``replay.calibration.calibrate_scenarios`` ranks them. None: every D2 instance is its own unit.
        coverage: which score a unit contributes: the score of one of its instances drawn with ``rng``
            (``INSTANCE``; the same draw as the calibration's when ``rng`` is seeded as it was), or its largest
            (``AGENT``).
        rng: the draw of one instance per unit (``INSTANCE`` with ``units_d2``).

    Returns:
        The preparation, reused by every resample and alpha.
    """
    n1, _, t, _ = err_d1.shape
    d1 = best_mode_abs_err(err_d1, mask_d1).reshape(n1, 2 * t) if n1 else np.zeros((0, 2 * t))
    order = np.argsort(d1, axis=0, kind="stable")
    sorted_d1 = np.take_along_axis(d1, order, axis=0)
    weight_rows = unit_of = None
    mask_d2 = np.asarray(mask_d2, bool)
    if units_d2 is not None:
        code, n_units = unit_index(units_d2)
        if Coverage(coverage) is Coverage.INSTANCE:
            if rng is None:
                raise ValueError("prepare_copula: units_d2 with Coverage.INSTANCE needs the rng of the draw")
            # unit_scores of the instance indices is the instance it draws for each unit (the calibration's draw)
            weight_rows = unit_scores(np.arange(code.size), units_d2, Coverage.INSTANCE, rng).astype(np.int64)
            err_d2, mask_d2 = err_d2[weight_rows], mask_d2[weight_rows]
        else:
            order2 = np.argsort(code, kind="stable")
            starts = np.flatnonzero(np.r_[True, code[order2][1:] != code[order2][:-1]]) if code.size else np.zeros(0, np.int64)
            weight_rows = order2[starts].astype(np.int64)
            unit_of = code
        assert weight_rows.size == n_units
    n2, k = mask_d2.shape
    e2 = np.abs(np.where(mask_d2[:, :, None, None], err_d2, 0.0)).reshape(n2 * k, 2 * t)
    counts = _count_leq(sorted_d1, e2).reshape(n2, k, 2 * t).astype(np.int32) if n2 else np.zeros((0, k, 2 * t), np.int32)
    return CopulaPrep(sorted_d1, order.astype(np.int64), counts, mask_d2, e2.reshape(n2, k, 2 * t), weight_rows, unit_of)


def _conformal_need(total: NDArrayInt, alpha: float) -> NDArrayInt:
    """``ceil((1 - alpha)(total + 1))`` in exact integer arithmetic (alpha as the decimal the user wrote)."""
    f = 1 - Fraction(repr(float(alpha)))
    return -(-(f.numerator * (np.asarray(total, np.int64) + 1)) // f.denominator)


def _needed(total: NDArrayInt, alpha: float, guarantee: Guarantee, delta: float) -> NDArrayInt:
    """The rank per resample: the marginal ``ceil((1 - alpha)(W + 1))`` or the PAC rank among W units."""
    if guarantee is not Guarantee.PAC:
        return _conformal_need(total, alpha)
    uniq, inv = np.unique(np.asarray(total, np.int64), return_inverse=True)
    return np.array([pac_rank(int(n), float(alpha), float(delta)) for n in uniq], np.int64)[inv.reshape(-1)]


def weighted_copula_radii(
    prep: CopulaPrep,
    w1: NDArrayFloat,
    w2: NDArrayFloat,
    alphas: tuple[float, ...],
    guarantee: Guarantee = Guarantee.MARGINAL,
    delta: float = 0.1,
) -> NDArrayFloat:
    """CopulaCPTS radii under instance weights, for many resamples at once.

    With integer weights (bootstrap counts) the weighted calibration is the unweighted one on the multiset:
    ``F_tc(x)`` is the multiset's interpolated CDF (``replay.calibration.ranks.interp_cdf``: the weight of the D1
    values ``<= x`` at each value present, linear between consecutive values present and from (0, 0)) up to the
    multiset's largest value, and ``W1 + z`` beyond it, ``z`` the excess in scales of the tail fitted to the
    multiset (``replay.calibration.ranks.tail_fit``); the joint score of a D2 instance is
    ``min_k max_tc F_tc(e_iktc)``; the level ``m`` is the weighted ``ceil((1 - alpha)(W2 + 1))``-th smallest score
    (W2 the total D2 weight); and ``q_tc = max{x : F_tc(x) <= m}``, F's inverse on the segment holding ``m`` (or
    ``x_max + beta (m - W1)`` in the tail), refined to the last float as ``replay.calibration.ranks.copula_radii``
    does.
    Infinite when the rank exceeds W2 or ``m`` lies beyond a cell without a tail, as in ``replay.calibration``. With all weights 1 this is exactly ``replay.calibration.calibrate`` (every D2
    instance its own unit) or, with a unit-level ``prep``, the cell of ``calibrate_scenarios``. With a
    unit-level ``prep`` the D2 scores are the units' (see :func:`prepare_copula`), each weighted by its unit's
    weight (the instances of one unit share it in a cluster bootstrap), and W2 counts units.

    Args:
        prep: from :func:`prepare_copula`.
        w1: (R, n1) integer-valued weights of the D1 instances.
        w2: (R, n2) integer-valued weights of the D2 instances.
        alphas: miscoverage levels.
        guarantee: ``marginal`` (rank ``ceil((1 - alpha)(W2 + 1))``) or ``pac`` (the binomial-tail rank among
            W2 units at ``delta``).
        delta: the PAC level.

    Returns:
        (R, A, T, 2) radii q (columns s, d), +inf where the calibration has too little data.
    """
    r_total = w1.shape[0]
    n1, c = prep.sorted_d1.shape
    n2, k, _ = prep.counts_d2.shape
    t = c // 2
    guarantee = Guarantee(guarantee)
    out = np.full((r_total, len(alphas), t, 2), np.inf)
    if n1 == 0 or n2 == 0:
        return out
    w1i = np.rint(w1).astype(np.int32)
    w2i = np.rint(np.asarray(w2) if prep.weight_rows is None else np.asarray(w2)[:, prep.weight_rows]).astype(np.int64)
    if prep.unit_of is not None:  # AGENT: a unit's score is the largest of its instances'
        order_u = np.argsort(prep.unit_of, kind="stable")
        starts_u = np.flatnonzero(np.r_[True, prep.unit_of[order_u][1:] != prep.unit_of[order_u][:-1]])
    cells = np.arange(c)
    ends = tie_ends(np.ascontiguousarray(prep.sorted_d1.T)).T  # (n1, C) count <= each sorted value, unweighted
    # the first sorted position of each value's tie group
    starts = np.where(np.r_[np.ones((1, c), bool), prep.sorted_d1[1:] != prep.sorted_d1[:-1]], np.arange(n1)[:, None], 0)
    starts = np.maximum.accumulate(starts, axis=0)
    # int32 CDF values and about eight float64 temporaries per D2 score; the D1 weights, their sums, the
    # present-value tables and the tail fit's temporaries per D1 value
    block = max(1, min(_CHUNK_ELEMENTS // max(1, 8 * n2 * k * c), _CHUNK_ELEMENTS // max(1, 8 * n1 * c)))
    for start in range(0, r_total, block):  # blocks of resamples bound memory; each block is vectorised
        sl = slice(start, start + block)
        rb = w1i[sl].shape[0]
        w_sorted = w1i[sl][:, prep.order_d1]  # (rb, n1, C) weight of each sorted value
        cum = np.zeros((rb, n1 + 1, c), dtype=np.int32)
        np.cumsum(w_sorted, axis=1, out=cum[:, 1:])  # (rb, n1, C) weight up to each sorted value
        total1 = cum[:, -1, 0].astype(np.int64)
        x_max, beta = tail_fit(prep.sorted_d1, w_sorted)  # (rb, C) each
        tabs = _present_tables(w_sorted > 0, cum, prep.sorted_d1, ends)
        cell = _weighted_cdf(tabs, cum, prep.abs_d2, prep.counts_d2, total1, x_max, beta)  # (rb, n2, K, C)
        per_mode = np.where(prep.mask_d2[None], cell.max(axis=3), np.inf)
        del cell
        score = per_mode.min(axis=2)  # (rb, n2)
        if prep.unit_of is not None:
            score = np.maximum.reduceat(score[:, order_u], starts_u, axis=1)  # (rb, U)
        order = np.argsort(score, axis=1, kind="stable")
        s_sorted = np.take_along_axis(score, order, axis=1)
        cw = np.cumsum(np.take_along_axis(w2i[sl], order, axis=1), axis=1)
        total2 = cw[:, -1]
        for a_i, alpha in enumerate(alphas):
            need = _needed(total2, alpha, guarantee, delta)
            ok = (need <= total2) & (total1 > 0)
            pos = np.argmax(cw >= need[:, None], axis=1)
            m = s_sorted[np.arange(rb), pos]
            ok &= np.isfinite(m)
            m = np.where(ok, m, 0.0)
            lo, hi, c_a, n_b = _weighted_bracket(tabs, cum, starts, prep.sorted_d1, m, total1, x_max, beta)
            lo, hi = np.where(ok[:, None], lo, 0.0), np.where(ok[:, None], hi, 0.0)
            g = _bracket_cdf(lo, hi, c_a, n_b, total1[:, None], x_max, beta)
            q = _float_bisect(g, lo, hi, m[:, None])
            out[sl, a_i] = np.where(ok[:, None], q, np.inf).reshape(rb, t, 2)
    return out


def _present_tables(present: NDArrayBool, cum: np.ndarray, x: NDArrayFloat, ends: NDArrayInt) -> tuple[np.ndarray, ...]:
    """Per resample and cell, the knots of the multiset's interpolated CDF as lookups by sorted position p.

    Args:
        present: (rb, n1, C) True where the sorted value has weight > 0.
        cum: (rb, n1 + 1, C) weight of the sorted positions < p.
        x: (n1, C) the sorted values; ends: (n1, C) their unweighted tie ends (``tie_ends``).

    Returns:
        ``(prev, v_a, v_b, n_b, ends)``, the first four (rb, n1 + 1, C) for a query whose unweighted count is p:
        ``prev`` the largest present position < p (-1: none); ``v_a`` its value (0 when none), the lower knot;
        ``v_b`` the smallest present value at a position >= p, the upper knot, and ``n_b`` the weight <= it (both
        those of the largest value when none is present there: the query is then in the tail).
    """
    rb, n1, c = present.shape
    pos = np.arange(n1)[None, :, None]
    cells = np.arange(c)[None, None, :]
    prev = np.full((rb, n1 + 1, c), -1, np.int64)
    prev[:, 1:] = np.maximum.accumulate(np.where(present, pos, -1), axis=1)
    nxt = np.full((rb, n1 + 1, c), n1 - 1, np.int64)
    nxt[:, :-1] = np.minimum.accumulate(np.where(present, pos, n1 - 1)[:, ::-1], axis=1)[:, ::-1]
    v_a = np.where(prev >= 0, x[np.maximum(prev, 0), cells], 0.0)
    v_b = x[nxt, cells]
    n_b = np.take_along_axis(cum, ends[nxt, cells], axis=1).astype(np.float64)  # exact
    return prev, v_a, v_b, n_b, ends


def _weighted_cdf(tabs: tuple[np.ndarray, ...], cum: np.ndarray, e: NDArrayFloat, counts: NDArrayInt,
                  total1: NDArrayInt, x_max: NDArrayFloat, beta: NDArrayFloat) -> NDArrayFloat:
    """The multiset's interpolated CDF at the D2 errors ``e`` (m, K, C) (``counts``: the unweighted count <= e per
    cell; ``cum`` as in :func:`_present_tables`), for every resample: (rb, m, K, C); the same float expression as ``replay.calibration.ranks.interp_cdf``
    on the same knots, so unit weights give its scores to the bit."""
    _, v_a, v_b, n_b, _ = tabs
    rb, n_pos, c = v_a.shape
    flat = (counts * c + np.arange(c))[None] + (np.arange(rb) * (n_pos * c))[:, None, None, None]
    c_w = cum.reshape(-1).take(flat)  # weight <= e
    in_tail = np.nonzero(c_w >= total1[:, None, None, None])  # no present value above e: the fitted tail
    c_w = c_w.astype(np.float64)  # exact: the same floats in _segment_cdf
    g = _segment_cdf(e[None], c_w, v_a.reshape(-1).take(flat), v_b.reshape(-1).take(flat), n_b.reshape(-1).take(flat))
    if in_tail[0].size:
        r, cc = in_tail[0], in_tail[3]
        g[in_tail] = total1[r] + tail_excess(e[in_tail[1:]], x_max[r, cc], beta[r, cc])
    return g


def _weighted_bracket(tabs: tuple[np.ndarray, ...], cum: np.ndarray, starts: NDArrayInt, x: NDArrayFloat,
                      m: NDArrayFloat, total1: NDArrayInt, x_max: NDArrayFloat, beta: NDArrayFloat
                      ) -> tuple[NDArrayFloat, NDArrayFloat, NDArrayInt, NDArrayInt]:
    """Per resample and cell, the knots (v_a, c_a), (v_b, n_b) of the segment holding the level ``m`` (rb,), or in
    the tail ``x_max`` (``c_a = W1``) and one tail scale beyond the analytic inverse, as
    ``replay.calibration.ranks._radius_bracket`` brackets it."""
    prev, ends = tabs[0], tabs[4]
    rb, _, c = cum.shape
    cells = np.arange(c)[None, :]
    r2 = np.arange(rb)[:, None]
    j = np.argmax(cum[:, 1:, :] > m[:, None, None], axis=1)  # (rb, C) the first value whose cumulative weight > m
    v_b = x[j, cells]
    below = prev[r2, starts[j, cells], cells]  # the largest value present below v_b's tie group
    v_a = np.where(below >= 0, x[np.maximum(below, 0), cells], np.minimum(0.0, v_b))
    in_tail = (m >= total1)[:, None]
    with np.errstate(invalid="ignore", over="ignore"):
        hi_tail = np.where(beta > 0, x_max + beta * (m - total1 + 1.0)[:, None], x_max)
    c_a = cum[r2, starts[j, cells], cells].astype(np.int64)  # the weight below v_b's tie group: G on [v_a, v_b)
    n_b = cum[r2, ends[j, cells], cells].astype(np.int64)  # the weight <= v_b
    w1 = np.broadcast_to(total1[:, None], c_a.shape)
    return (np.where(in_tail, x_max, v_a), np.where(in_tail, hi_tail, v_b), np.where(in_tail, w1, c_a),
            np.where(in_tail, w1, n_b))


def critical_time_from_radii(q_sd_m: NDArrayFloat, c: float, r: float, step_s: float) -> NDArrayFloat:
    """Critical time of one direction from half-widths: reliable steps before ``1/(1 + c e^{-q}) > r``.

    Args:
        q_sd_m: (..., T) half-widths of one direction (may be inf).
        c: the direction's risk constant; r: the risk threshold; step_s: the step.

    Returns:
        (...) critical times in seconds (T step_s when no step exceeds r, 0 when step 1 does).

    Examples:
        >>> critical_time_from_radii(np.array([[1.0, 2.0, 5.0, 6.0]]), 20.0, 0.8, 0.5).tolist()
        [1.0]
    """
    q = np.asarray(q_sd_m, dtype=np.float64)
    with np.errstate(over="ignore"):
        risk = 1.0 / (1.0 + c * np.exp(-q))
    exceed = (risk > r) | np.isnan(risk)
    steps = np.where(exceed.any(axis=-1), np.argmax(exceed, axis=-1), q.shape[-1])
    return steps * float(step_s)
