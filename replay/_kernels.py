"""Optional compiled kernels (numba) for the Frenet projection and the union box area; pure numpy is the
default and the reference.

numba is an optional extra (``pip install uqreplay[fast]``). When it is importable, :mod:`replay.frenet` sends
its nearest-segment searches here instead of through its vectorised numpy machinery; both give the same
(s, d), which ``tests/test_kernels.py`` checks point by point (in practice bitwise). Set ``UQREPLAY_NUMBA=0``
to force the numpy path (the tests toggle :func:`set_enabled`).

What the kernel does differently: the numpy fast path proves, with precomputed per-segment certificates, that
no other segment of a point's window is nearer than the one its walk found, because a dense search over the
window would cost (points x segments) memory traffic. A compiled loop can search the window itself: the hint's
segment and its neighbours, then outwards in runs of segments, skipping a run whose bounding capsule is farther
than the best so far (capsules computed once per segment table), or, where the best segment's clearance from
the rest of its route is more than twice the best distance, only its near neighbours. The skip keeps a margin
far above float64 rounding, so a skipped segment is provably farther and the result is exactly the dense
float64 search's (lowest index on exact ties). No certificates are needed.

Measured on the 20 MB benchmark log (2.9M points, one thread): about 80 ns per point (170 ns with the earlier
triangle-inequality walk), against ~400 ns per point for the numpy fast path with its certificates; session 9,
on 5.2M points captured from the pass: 44 ns. Costs:
importing numba takes ~0.25 s and ~100 MB of resident memory (LLVM), and loading the cached kernels ~0.45 s,
once per process; so numba is imported only when a kernel first runs. The kernels compile on first use and are cached on disk (numba's
``cache=True``): only the first run in a fresh environment pays the compilation (a few seconds).
"""

from __future__ import annotations

import importlib.util
import os

import numpy as np

from replay.typing import NDArrayFloat, NDArrayInt

# numba is imported only when a kernel first runs: importing it costs ~0.25 s and ~100 MB of resident LLVM,
# which a run on the numpy path (numba absent or disabled) should not pay.
HAVE_NUMBA = importlib.util.find_spec("numba") is not None
"""Whether numba is importable in this environment."""

_enabled = HAVE_NUMBA and os.environ.get("UQREPLAY_NUMBA", "1").strip().lower() not in ("0", "false", "no", "off")

# Pruning margin, metres: absolute plus relative to the distances and arc lengths compared. Float64 rounding
# of those quantities is ~1e-12 of their size; segments dropped as shorter than 1e-9 m leave gaps that the
# arc lengths do not count. A skipped segment must be farther than the best by more than this.
_PRUNE_ABS_M = 1e-6
_PRUNE_REL = 1e-9
# Segments per run bounded by one circle (see _run_circles): the search skips a run whose circle is farther than
# the best segment so far.
_RUN = 8
# Segments per run bounded by one capsule (see _run_capsules), the projection's two levels: it tries to skip the
# next _CAP_FAR segments at once, then the next _CAP_NEAR, before it evaluates them one by one.
_CAP_NEAR = 4
_CAP_FAR = 16
# Largest step of the hint, metres, between consecutive points that the projection takes for the same path (it
# then starts its search at the previous foot moved on by that step); any value gives the same results.
_PATH_STEP_M = 5.0


def enabled() -> bool:
    """True when the compiled kernels are used (numba present and not disabled)."""
    return _enabled


def set_enabled(on: bool) -> bool:
    """Turn the compiled kernels on or off (for tests and benchmarks); returns the previous state.

    Raises:
        RuntimeError: when asked to turn them on without numba installed.
    """
    global _enabled
    if on and not HAVE_NUMBA:
        raise RuntimeError("numba is not installed; install the 'fast' extra (pip install numba) to use the kernels")
    prev = _enabled
    _enabled = bool(on)
    return prev


class _Lazy:
    """A kernel compiled with numba on its first call (from numba's on-disk cache after the first run)."""

    def __init__(self, fn) -> None:  # noqa: ANN001
        self.py_func = fn
        self._compiled = None

    def __call__(self, *args):  # noqa: ANN002, ANN204
        if self._compiled is None:
            import numba  # noqa: PLC0415 - deliberately lazy, see above

            # Helpers the kernels call become numba functions in this module's namespace first.
            for name, fn in _HELPERS.items():
                if not isinstance(globals()[name], numba.core.registry.CPUDispatcher):
                    globals()[name] = numba.njit(cache=True, inline="always", error_model="numpy")(fn)
            self._compiled = numba.njit(cache=True, nogil=True, fastmath=False, error_model="numpy")(self.py_func)
            try:
                return self._compiled(*args)
            except (ImportError, EOFError, OSError) as exc:
                # numba's on-disk cache can be unreadable (written concurrently by another process, or from
                # another build: seen as "No module named '<dynamic>'"). Compile afresh, without the cache.
                import warnings  # noqa: PLC0415

                warnings.warn(f"uqreplay: numba cache unusable ({type(exc).__name__}: {exc}); compiling without it",
                              RuntimeWarning, stacklevel=2)
                self._compiled = numba.njit(cache=False, nogil=True, fastmath=False, error_model="numpy")(self.py_func)
        return self._compiled(*args)


_HELPERS: dict = {}


def _jit(fn):  # noqa: ANN001, ANN202 - decorator: a kernel
    return _Lazy(fn)


def _jit_inline(fn):  # noqa: ANN001, ANN202 - decorator: a helper of kernels (plain Python until compiled)
    _HELPERS[fn.__name__] = fn
    return fn


@_jit_inline
def _search(a, lo, hi, v, right):  # noqa: ANN001, ANN202
    """np.searchsorted(a[lo:hi], v, side) + lo (a sorted; 'left' if not right)."""
    while lo < hi:
        mid = (lo + hi) >> 1
        if a[mid] < v or (right and a[mid] == v):
            lo = mid + 1
        else:
            hi = mid
    return lo


@_jit_inline
def _before(a, i, v, right):  # noqa: ANN001, ANN202
    """Whether ``a[i]`` lies before the insertion point of ``v`` (np.searchsorted's side)."""
    return a[i] < v or (right and a[i] == v)


@_jit_inline
def _search_from(a, lo, hi, v, right, g):  # noqa: ANN001, ANN202
    """:func:`_search` by galloping from the guess ``g``: steps 1, 2, 4, ... towards the answer, then a binary
    search within the last step (consecutive points of a path move little; a new path jumps back)."""
    g = min(max(g, lo), hi)
    if g < hi and _before(a, g, v, right):  # the answer is in (g, hi]
        b_lo = g + 1
        step = 1
        while True:
            nxt = g + step
            if nxt >= hi or not _before(a, nxt, v, right):
                return _search(a, b_lo, min(nxt, hi), v, right)
            b_lo = nxt + 1
            g = nxt
            step *= 2
    b_hi = g  # the answer is in [lo, g]
    step = 1
    while True:
        nxt = g - step
        if nxt < lo or _before(a, nxt, v, right):
            return _search(a, max(nxt + 1, lo), b_hi, v, right)
        b_hi = nxt
        g = nxt
        step *= 2


@_jit_inline
def _dist2(x, y, k, table):  # noqa: ANN001, ANN202
    """Squared distance from (x, y) to segment k of a :func:`segment_table`: ``frenet._segment_geometry``'s
    float64 arithmetic."""
    wx = x - table[k, 0]
    wy = y - table[k, 1]
    t = wx * table[k, 2] + wy * table[k, 3]
    tc = min(max(t, table[k, 4]), table[k, 5])
    cr = table[k, 2] * wy - table[k, 3] * wx
    e = t - tc
    return cr * cr + e * e


@_jit_inline
def _skip_up(x, y, caps, k, reach):  # noqa: ANN001, ANN202
    """How many segments from k on are all farther than ``reach`` from (x, y), by the capsules of their runs
    (``caps``' row k: the :data:`_CAP_NEAR` run, then the :data:`_CAP_FAR` one): _CAP_FAR, _CAP_NEAR or 0."""
    if _beyond(x, y, caps, 6, k, reach):
        return _CAP_FAR
    if _beyond(x, y, caps, 0, k, reach):
        return _CAP_NEAR
    return 0


@_jit_inline
def _skip_down(x, y, caps, k, reach):  # noqa: ANN001, ANN202
    """:func:`_skip_up` for the segments from k down: the run c .. c + n - 1 holds c .. k (c cut at 0)."""
    if _beyond(x, y, caps, 6, max(k - _CAP_FAR + 1, 0), reach):
        return _CAP_FAR
    if _beyond(x, y, caps, 0, max(k - _CAP_NEAR + 1, 0), reach):
        return _CAP_NEAR
    return 0


@_jit_inline
def _nearer(x, y, k, table, best, best_j, best_r):  # noqa: ANN001, ANN202
    """The best (squared distance, segment, distance) after evaluating segment k (a tie keeps the lower index)."""
    d2 = _dist2(x, y, k, table)
    if d2 < best or (d2 == best and k < best_j):
        return d2, k, np.sqrt(d2)
    return best, best_j, best_r


@_jit
def _run_circles(ax, ay, ux, uy, length, out_cx, out_cy, out_r):  # noqa: ANN001
    """Bounding circle of each run of :data:`_RUN` segments ``k .. k + _RUN - 1`` (cut at the table's end).

    The circle is centred on the box of the runs' end points and reaches the farthest of them, so it holds the
    finite part of every segment of the run (a segment is the hull of its ends; an extrapolated route end is
    only held up to its end vertex, and the kernel evaluates those two segments on their own). The radius is
    rounded up by far more than the rounding of the end points."""
    n = ax.shape[0]
    for k in range(n):
        e = min(k + _RUN, n)
        x_mn = np.inf
        x_mx = -np.inf
        y_mn = np.inf
        y_mx = -np.inf
        for i in range(k, e):
            x0 = ax[i]
            y0 = ay[i]
            x1 = x0 + length[i] * ux[i]
            y1 = y0 + length[i] * uy[i]
            x_mn = min(x_mn, x0, x1)
            x_mx = max(x_mx, x0, x1)
            y_mn = min(y_mn, y0, y1)
            y_mx = max(y_mx, y0, y1)
        cx = 0.5 * (x_mn + x_mx)
        cy = 0.5 * (y_mn + y_mx)
        r2 = 0.0
        for i in range(k, e):
            x0 = ax[i] - cx
            y0 = ay[i] - cy
            x1 = x0 + length[i] * ux[i]
            y1 = y0 + length[i] * uy[i]
            r2 = max(r2, x0 * x0 + y0 * y0, x1 * x1 + y1 * y1)
        out_cx[k] = cx
        out_cy[k] = cy
        out_r[k] = np.sqrt(r2) * (1.0 + 1e-9) + 1e-9 * (1.0 + abs(cx) + abs(cy))


def run_circles(
    ax: NDArrayFloat, ay: NDArrayFloat, ux: NDArrayFloat, uy: NDArrayFloat, length: NDArrayFloat
) -> tuple[NDArrayFloat, NDArrayFloat, NDArrayFloat]:
    """Bounding circles of the runs of :data:`_RUN` consecutive segments starting at each segment (compiled).

    Args:
        ax, ay, ux, uy, length: (S,) segment starts, unit tangents and lengths.

    Returns:
        (S,) centre x, (S,) centre y and (S,) radius of the circle holding segments ``k .. k + _RUN - 1``.
    """
    n = ax.shape[0]
    cx, cy, r = np.empty(n), np.empty(n), np.empty(n)
    f64 = np.float64
    _run_circles(
        np.ascontiguousarray(ax, f64), np.ascontiguousarray(ay, f64), np.ascontiguousarray(ux, f64),
        np.ascontiguousarray(uy, f64), np.ascontiguousarray(length, f64), cx, cy, r,
    )
    return cx, cy, r


@_jit_inline
def _run_chord(ax, ay, ux, uy, length, k, e):  # noqa: ANN001, ANN202
    """The chord of segments k .. e: from k's start to e's end, as (x0, y0, unit x, unit y, length); a chord
    shorter than 1e-9 m is the point at its start (unit x, length 0)."""
    x0 = ax[k]
    y0 = ay[k]
    dx = ax[e] + length[e] * ux[e] - x0
    dy = ay[e] + length[e] * uy[e] - y0
    chord = np.sqrt(dx * dx + dy * dy)
    if chord > 1e-9:
        return x0, y0, dx / chord, dy / chord, chord
    return x0, y0, 1.0, 0.0, 0.0


@_jit_inline
def _chord_dist2(px, py, x0, y0, cux, cuy, chord):  # noqa: ANN001, ANN202
    """Squared distance from (px, py) to the chord from (x0, y0) along (cux, cuy) for ``chord``."""
    wx = px - x0
    wy = py - y0
    t = wx * cux + wy * cuy
    f = t - min(max(t, 0.0), chord)
    cr = cux * wy - cuy * wx
    return cr * cr + f * f


@_jit_inline
def _put_capsule(out, k, x0, y0, cux, cuy, chord, r):  # noqa: ANN001, ANN202
    """Row k of a capsule table, the radius ``r`` rounded up by far more than the rounding of its points."""
    out[k, 0] = x0
    out[k, 1] = y0
    out[k, 2] = cux
    out[k, 3] = cuy
    out[k, 4] = chord
    out[k, 5] = r * (1.0 + 1e-9) + 1e-9 * (1.0 + abs(x0) + abs(y0) + chord)


@_jit
def _run_capsules(ax, ay, ux, uy, length, run, out):  # noqa: ANN001
    """Capsule of each run of ``run`` segments ``k .. k + run - 1`` (cut at the table's end): ``out[k]`` is the
    chord from the run's first start to its last end (x0, y0, unit x, unit y, length) and a radius holding every
    segment of the run.

    The radius is the largest distance of the run's end points from the chord: a segment is the hull of its ends
    and the capsule is convex, so it holds the finite part of every segment of the run (an extrapolated route
    end only up to its end vertex: the kernel evaluates those two segments on their own). A nearly straight run
    has a thin capsule, so a point beside it is bounded by nearly its true distance, where a circle around the
    run would reach half the run's length towards it. A chord shorter than 1e-9 m is the point at its start (a
    disc). The radius is rounded up by far more than the rounding of the end points."""
    n = ax.shape[0]
    for k in range(n):
        e = min(k + run, n) - 1
        x0, y0, cux, cuy, chord = _run_chord(ax, ay, ux, uy, length, k, e)
        r2 = 0.0
        for i in range(k, e + 1):
            for end in range(2):
                r2 = max(r2, _chord_dist2(ax[i] + end * length[i] * ux[i], ay[i] + end * length[i] * uy[i], x0, y0, cux,
                                          cuy, chord))
        _put_capsule(out, k, x0, y0, cux, cuy, chord, np.sqrt(r2))


@_jit
def _merged_capsules(ax, ay, ux, uy, length, small, step, run, out):  # noqa: ANN001
    """:func:`_run_capsules` of runs of ``run`` segments from those of ``step`` (``small``; ``run`` a multiple of
    ``step``): the chord as there, the radius the largest of the small runs' chord end points' distances from it
    plus their radii. A small capsule is its chord widened by its radius, and the distance from the big chord is
    convex along a small chord, so the small capsule (which holds its segments) lies within that radius. Looser
    than from the segments' own ends, by a small capsule's radius at most: a bound all the same, at a quarter of
    the cost (the radius rounded up as there)."""
    n = ax.shape[0]
    for k in range(n):
        e = min(k + run, n) - 1
        x0, y0, cux, cuy, chord = _run_chord(ax, ay, ux, uy, length, k, e)
        r = 0.0
        for j in range(k, e + 1, step):
            for end in range(2):
                d2 = _chord_dist2(small[j, 0] + end * small[j, 4] * small[j, 2], small[j, 1] + end * small[j, 4] * small[j, 3],
                                  x0, y0, cux, cuy, chord)
                r = max(r, np.sqrt(d2) + small[j, 5])
        _put_capsule(out, k, x0, y0, cux, cuy, chord, r)


def near_far_capsules(
    ax: NDArrayFloat, ay: NDArrayFloat, ux: NDArrayFloat, uy: NDArrayFloat, length: NDArrayFloat
) -> tuple[NDArrayFloat, NDArrayFloat]:
    """The capsules of the runs of :data:`_CAP_NEAR` segments (:func:`run_capsules`) and of :data:`_CAP_FAR`
    (merged from those: :func:`_merged_capsules`), (S, 6) each."""
    f64 = np.float64
    ax, ay, ux, uy, length = (np.ascontiguousarray(a, f64) for a in (ax, ay, ux, uy, length))
    near = run_capsules(ax, ay, ux, uy, length, _CAP_NEAR)
    far = np.empty_like(near)
    _merged_capsules(ax, ay, ux, uy, length, near, _CAP_NEAR, _CAP_FAR, far)
    return near, far


def run_capsules(
    ax: NDArrayFloat, ay: NDArrayFloat, ux: NDArrayFloat, uy: NDArrayFloat, length: NDArrayFloat, run: int
) -> NDArrayFloat:
    """Capsules holding the runs of ``run`` consecutive segments starting at each segment (compiled).

    Args:
        ax, ay, ux, uy, length: (S,) segment starts, unit tangents and lengths.
        run: segments per run.

    Returns:
        (S, 6): chord start x, y, unit direction x, y, chord length and radius of the capsule of segments
        ``k .. k + run - 1``.
    """
    out = np.empty((ax.shape[0], 6))
    f64 = np.float64
    _run_capsules(
        np.ascontiguousarray(ax, f64), np.ascontiguousarray(ay, f64), np.ascontiguousarray(ux, f64),
        np.ascontiguousarray(uy, f64), np.ascontiguousarray(length, f64), int(run), out,
    )
    return out


@_jit_inline
def _beyond(x, y, caps, o, k, reach):  # noqa: ANN001, ANN202
    """Whether (x, y) is farther than ``reach`` from every segment of run k: its capsule ``caps[k, o:o + 6]``."""
    wx = x - caps[k, o]
    wy = y - caps[k, o + 1]
    t = wx * caps[k, o + 2] + wy * caps[k, o + 3]
    tc = min(max(t, 0.0), caps[k, o + 4])
    cr = caps[k, o + 2] * wy - caps[k, o + 3] * wx
    e = t - tc
    r = reach + caps[k, o + 5]
    return cr * cr + e * e > r * r


@_jit
def _project_in_window(  # noqa: PLR0913
    table, caps, s_start, by_value, g_lo, g_hi, first, stop, route_len, band, route, q, w_lo, w_hi, hint, out, clear,
):  # noqa: ANN001
    """For each point p, (s, d) on the nearest segment of its window, searched outwards from its hint's segment.

    The window is ``frenet._window_segments``' (the same float64 bounds on the global s axis); distances are
    ``_segment_geometry``'s float64 squared distances; ties go to the lower index. The search:

    1. A start segment j and its two neighbours, densely. j is the last segment starting at or before the hint,
       or, for the next point of the same path (the same route, a hint at most :data:`_PATH_STEP_M` ahead of the
       previous point's), at or before the previous foot moved on by the hint's step: the hint is the travelled
       arc, and a foot that lags it (lateral motion) lags it alike at the next step, so the block starts on the
       foot and the walks below have nothing to evaluate near it (62 to 55 ns per point on the simulated
       drives). The start changes how much is searched, never the result.
    2. The route's extrapolated first and last segments, if in the window (they are rays: no circle holds them).
    3. Outwards from the block: the next :data:`_CAP_FAR` segments are skipped at once when their capsule
       (``caps[:, 6:]``, see :func:`_run_capsules`) is farther than the best so far by more than a margin far
       above rounding; else the next :data:`_CAP_NEAR` (``caps[:, :6]``); else those are evaluated one by one.
       But first, the clearance: ``clear[k]`` bounds from below the distance from segment k to every segment of
       its route more than :data:`_CAP_NEAR` away (:func:`polyline_clearance`; -inf where unknown). Where the best
       segment's clearance exceeds twice the best distance by more than the margin, no segment beyond those
       :data:`_CAP_NEAR` can be nearer (the triangle inequality through the best foot), so only the
       :data:`_CAP_NEAR` segments on each side of the block are searched, one capsule each: 55 to 45 ns per point
       on the simulated drives, where most points lie within a metre or two of their route.

    So a skipped segment is provably farther than the best, and the result is the dense float64 search's.
    Window membership: with ``by_value`` (the table's g_lo and g_hi are non-decreasing, as they are unless a
    segment is shorter than the rounding of the global axis), segment k is in the window iff g_hi[k] reaches the
    window's start and g_lo[k] its end, which is what the binary searches of the window's first and last
    segment give, without them; a point whose hint's segment is not in its window, whose hint is not finite, or
    all points without ``by_value``, get the window's first and last segment by those searches. Points that are
    not finite or whose route has no segment get NaN.

    ``table`` and ``caps`` are :func:`segment_table`'s: a segment's starts, tangents, clip bounds and global s range
    in one row of 8 (a cache line), its two capsules in one row of 12, instead of one array each. ``g_lo`` and ``g_hi`` are
    also passed as arrays, for the binary searches of a window's ends.
    """
    n = q.shape[0]
    n_routes = first.shape[0]
    margin = band / 8
    prev_r = -1
    prev_j = 0
    prev_h = np.inf  # the previous point's hint, foot s and nearest segment (same route: maybe the same path)
    prev_s = 0.0
    prev_k = 0
    for p in range(n):
        x = q[p, 0]
        y = q[p, 1]
        r = route[p]
        if not (np.isfinite(x) and np.isfinite(y)) or r < 0 or r >= n_routes or stop[r] <= first[r]:
            out[p, 0] = np.nan
            out[p, 1] = np.nan
            continue
        f = first[r]
        last = stop[r] - 1
        length = route_len[r]
        lo_r = w_lo[p]
        hi_r = w_hi[p]
        if np.isnan(lo_r):
            lo_r = -np.inf
        if np.isnan(hi_r):
            hi_r = np.inf
        lo_r = min(max(lo_r, -margin), length + margin)
        hi_r = max(min(max(hi_r, -margin), length + margin), lo_r)
        base = r * band
        x_lo = base + lo_r  # segment k is in the window iff g_hi[k] >= x_lo and g_lo[k] <= x_hi (by value)
        x_hi = base + hi_r
        k_lo = f  # ... and k_lo <= k <= k_hi
        k_hi = last
        h = hint[p]
        fast = by_value and np.isfinite(h)
        if fast:
            v = h
            g = (f + last + 1) >> 1
            if r == prev_r:
                g = prev_j + 1
                if h >= prev_h and h - prev_h <= _PATH_STEP_M:  # the next point of a path, most likely
                    v = prev_s + (h - prev_h)
                    g = prev_k
            j = min(max(_search_from(s_start, f, last + 1, v, True, g) - 1, f), last)
            fast = table[j, 7] >= x_lo and table[j, 6] <= x_hi
        if not fast:  # the window's first and last segment by search, as frenet._window_segments finds them
            lo = _search(g_hi, f, last + 1, x_lo, False)
            hi = _search(g_lo, f, last + 1, x_hi, True) - 1
            lo = min(max(lo, f), last)
            hi = min(max(hi, lo), last)
            if np.isfinite(h):
                j = min(max(_search(s_start, lo, hi + 1, h, True) - 1, lo), hi)
            else:
                j = lo
            k_lo = lo
            k_hi = hi
            x_lo = -np.inf
            x_hi = np.inf
        prev_r = r
        prev_j = j
        # 1. The hint's segment and its neighbours, branch-free (the foot is nearly always among them).
        a = max(k_lo, j - 1)
        b = min(k_hi, j + 1)
        best = np.inf
        best_j = a
        for k in range(a, b + 1):
            d2 = _dist2(x, y, k, table)
            better = d2 < best and table[k, 7] >= x_lo and table[k, 6] <= x_hi  # ascending k: a tie keeps the lower index
            best = d2 if better else best
            best_j = k if better else best_j
        # 2. The extrapolated ends.
        if k_lo == f and f < a and table[f, 7] >= x_lo:
            d2 = _dist2(x, y, f, table)
            if d2 <= best:  # f < best_j
                best = d2
                best_j = f
        if k_hi == last and last > b and table[last, 6] <= x_hi:
            d2 = _dist2(x, y, last, table)
            if d2 < best:  # last > best_j
                best = d2
                best_j = last
        # 3. Runs outwards, skipped whole when their capsule is farther than the best by more than tol.
        best_r = np.sqrt(best)
        tol = _PRUNE_ABS_M + _PRUNE_REL * (abs(x) + abs(y))
        bj = best_j
        if bj != f and bj != last and bj < clear.shape[0] and clear[bj] > 2.0 * (best_r + tol):
            # Only segments within _CAP_NEAR of bj can be nearer: bj + 1 .. bj + _CAP_NEAR past the block (one
            # capsule from b + 1 holds them, as bj <= b), and bj - _CAP_NEAR .. a - 1 (one capsule ending at a - 1).
            k = b + 1
            e = min(bj + _CAP_NEAR, k_hi)
            if k <= e and table[k, 6] <= x_hi and not _beyond(x, y, caps, 0, k, best_r + tol):
                while k <= e and table[k, 6] <= x_hi:
                    best, best_j, best_r = _nearer(x, y, k, table, best, best_j, best_r)
                    k += 1
            k = a - 1
            e = max(bj - _CAP_NEAR, k_lo)
            if k >= e and table[k, 7] >= x_lo and not _beyond(x, y, caps, 0, max(k - _CAP_NEAR + 1, 0), best_r + tol):
                while k >= e and table[k, 7] >= x_lo:
                    best, best_j, best_r = _nearer(x, y, k, table, best, best_j, best_r)
                    k -= 1
        else:
            k = b + 1
            while k <= k_hi and table[k, 6] <= x_hi:
                n = _skip_up(x, y, caps, k, best_r + tol)
                if n:
                    k += n
                    continue
                e = min(k + _CAP_NEAR - 1, k_hi)
                while k <= e and table[k, 6] <= x_hi:
                    best, best_j, best_r = _nearer(x, y, k, table, best, best_j, best_r)
                    k += 1
            k = a - 1
            while k >= k_lo and table[k, 7] >= x_lo:
                n = _skip_down(x, y, caps, k, best_r + tol)
                if n:
                    k -= n
                    continue
                e = max(k - _CAP_NEAR + 1, k_lo)
                while k >= e and table[k, 7] >= x_lo:
                    best, best_j, best_r = _nearer(x, y, k, table, best, best_j, best_r)
                    k -= 1
        # (s, d) exactly as frenet._project_brute computes them, from the chosen segment (the same operations).
        k = best_j
        wx = x - table[k, 0]
        wy = y - table[k, 1]
        t = wx * table[k, 2] + wy * table[k, 3]
        tc = min(max(t, table[k, 4]), table[k, 5])
        cr = table[k, 2] * wy - table[k, 3] * wx
        e = t - tc
        d2 = cr * cr + e * e
        out[p, 0] = s_start[k] + tc
        # sqrt(d2) is best_r, kept in step with the best (a square root less per point: 46 to 44 ns).
        out[p, 1] = np.copysign(best_r if d2 == best else np.sqrt(d2), cr) if tc != t else cr
        prev_h = h
        prev_s = s_start[k] + tc
        prev_k = k


def project_points_in_window(
    ax: NDArrayFloat,
    ay: NDArrayFloat,
    ux: NDArrayFloat,
    uy: NDArrayFloat,
    clip_lo: NDArrayFloat,
    clip_hi: NDArrayFloat,
    s_start: NDArrayFloat,
    g_lo: NDArrayFloat,
    g_hi: NDArrayFloat,
    first: NDArrayInt,
    stop: NDArrayInt,
    route_len: NDArrayFloat,
    band: float,
    route: NDArrayInt,
    q: NDArrayFloat,
    w_lo: NDArrayFloat,
    w_hi: NDArrayFloat,
    hint: NDArrayFloat,
    runs: tuple[NDArrayFloat, NDArrayFloat, bool] | None = None,
    out: NDArrayFloat | None = None,
    packed: tuple[NDArrayFloat, NDArrayFloat] | None = None,
    clearance: NDArrayFloat | None = None,
) -> NDArrayFloat:
    """Frenet (s, d) of each point on the nearest segment of its window, searched from the hint (compiled).

    Args:
        ax, ay, ux, uy, clip_lo, clip_hi: (S,) segment starts, unit tangents and along-segment clip bounds
            (-inf / +inf on the extrapolated ends of a route).
        s_start: (S,) route s at each segment's start vertex (continuous along each route).
        g_lo, g_hi: (S,) the global s axis of ``frenet._Segments`` (window candidates).
        first, stop: (R,) each route's segments are ``first[r]:stop[r]``.
        route_len: (R,) route lengths.
        band: width of a route's band on the global axis.
        route: (P,) route of each point.
        q: (P, 2) points (non-finite: NaN out).
        w_lo, w_hi: (P,) window in route s (NaN: unbounded).
        hint: (P,) where to start the search (NaN: at the window's first segment); it does not change the result.
        runs: :func:`segment_runs` of the table (computed here if None; callers cache it per table).
        out: (P, 2) writable C-contiguous float64 array for the results (a row slice of a larger one, say), or
            None for a new one: the kernel reads the points and writes in place, no per-coordinate copy.
        packed: :func:`segment_table` of the table and ``runs`` (made here if None; callers cache it per table).
        clearance: (S,) each segment's :func:`polyline_clearance` within its route, -inf where unknown (None, or
            shorter than the table: unknown past its end). It saves searching; a too large value would give a
            wrong result.

    Returns:
        ``out``: (P, 2) s and d, the route s of the foot and the signed distance (left positive; at a vertex foot
        the signed distance to the vertex) on the nearest segment (float64 squared distance; lowest index on ties).
    """
    f64 = np.float64
    q = np.ascontiguousarray(q, f64)
    if out is None:
        out = np.empty((q.shape[0], 2), dtype=f64)
    elif out.shape != (q.shape[0], 2) or out.dtype != f64 or not out.flags.c_contiguous or not out.flags.writeable:
        raise ValueError(f"out: expected a writable C-contiguous float64 array of shape ({q.shape[0]}, 2)")
    if runs is None:
        # The segment lengths are the finite upper clip bounds; a route's last segment is a ray, evaluated on its
        # own, so its length in a capsule does not matter.
        clip = np.asarray(clip_hi, f64)
        runs = segment_runs(ax, ay, ux, uy, np.where(np.isfinite(clip), clip, 0.0), g_lo, g_hi)
    if packed is None:
        packed = segment_table(ax, ay, ux, uy, clip_lo, clip_hi, g_lo, g_hi, runs)
    table, caps = packed
    _project_in_window(
        table, caps, np.ascontiguousarray(s_start, f64), bool(runs[2]), np.ascontiguousarray(g_lo, f64),
        np.ascontiguousarray(g_hi, f64), np.ascontiguousarray(first, np.int64), np.ascontiguousarray(stop, np.int64),
        np.ascontiguousarray(route_len, f64), float(band), np.ascontiguousarray(route, np.int64), q, np.ascontiguousarray(w_lo, f64),
        np.ascontiguousarray(w_hi, f64), np.ascontiguousarray(hint, f64), out,
        _NO_CLEARANCE if clearance is None else np.ascontiguousarray(clearance, f64),
    )
    return out


_NO_CLEARANCE = np.full(0, -np.inf)


@_jit_inline
def _point_segment(px, py, ax, ay, bx, by):  # noqa: ANN001, ANN202
    """Distance from (px, py) to the segment from (ax, ay) to (bx, by)."""
    dx = bx - ax
    dy = by - ay
    l2 = dx * dx + dy * dy
    t = 0.0 if l2 == 0.0 else ((px - ax) * dx + (py - ay) * dy) / l2
    t = min(max(t, 0.0), 1.0)
    ex = ax + t * dx - px
    ey = ay + t * dy - py
    return np.sqrt(ex * ex + ey * ey)


@_jit
def _polyline_clearance(xy, near, cap, out):  # noqa: ANN001
    """``out[i]``: the distance from segment i of the polyline to its nearest segment j with ``|i - j| > near``,
    at most ``cap``, rounded down by far more than float64 rounding (0 where two such segments cross). Segments
    that do not cross are as far apart as the nearest of their four end points is from the other segment; a
    crossing missed by rounding has an end point within rounding of the other segment, so that minimum is about
    0 too."""
    n = xy.shape[0] - 1
    for i in range(n):
        ax = xy[i, 0]
        ay = xy[i, 1]
        bx = xy[i + 1, 0]
        by = xy[i + 1, 1]
        lo_x = min(ax, bx)
        hi_x = max(ax, bx)
        lo_y = min(ay, by)
        hi_y = max(ay, by)
        c = cap
        for j in range(n):
            if abs(i - j) <= near:
                continue
            cx = xy[j, 0]
            cy = xy[j, 1]
            dx = xy[j + 1, 0]
            dy = xy[j + 1, 1]
            # The boxes' gap bounds the distance from below: most segments are dismissed by it.
            gx = max(lo_x - max(cx, dx), min(cx, dx) - hi_x, 0.0)
            gy = max(lo_y - max(cy, dy), min(cy, dy) - hi_y, 0.0)
            if gx * gx + gy * gy >= c * c:
                continue
            o1 = (bx - ax) * (cy - ay) - (by - ay) * (cx - ax)
            o2 = (bx - ax) * (dy - ay) - (by - ay) * (dx - ax)
            o3 = (dx - cx) * (ay - cy) - (dy - cy) * (ax - cx)
            o4 = (dx - cx) * (by - cy) - (dy - cy) * (bx - cx)
            if o1 * o2 < 0.0 and o3 * o4 < 0.0:  # they cross (touching and collinear ends: the distances below)
                c = 0.0
                break
            c = min(c, _point_segment(ax, ay, cx, cy, dx, dy), _point_segment(bx, by, cx, cy, dx, dy),
                    _point_segment(cx, cy, ax, ay, bx, by), _point_segment(dx, dy, ax, ay, bx, by))
        out[i] = max(c * (1.0 - 1e-9) - 1e-9 * (1.0 + abs(ax) + abs(ay)), 0.0)


def polyline_clearance(xy_m: NDArrayFloat, cap_m: float = 256.0) -> NDArrayFloat:
    """How far each segment of a polyline is from the rest of it: the projection's clearance (compiled).

    Args:
        xy_m: (M, 2) finite vertices; no segment shorter than ``frenet``'s 1e-9 m.
        cap_m: the largest value returned (a segment farther from the rest gets this).

    Returns:
        (M - 1,) for each segment i, a lower bound on its distance to every segment j with ``|i - j| >``
        :data:`_CAP_NEAR` (at most ``cap_m``). A route cut from the polyline (its first vertex on a segment, the
        vertices from there on) keeps it: its segments are the same or, the first, part of one.
    """
    xy = np.ascontiguousarray(xy_m, np.float64)
    out = np.empty(max(xy.shape[0] - 1, 0))
    _polyline_clearance(xy, _CAP_NEAR, float(cap_m), out)
    return out


def segment_table(
    ax: NDArrayFloat,
    ay: NDArrayFloat,
    ux: NDArrayFloat,
    uy: NDArrayFloat,
    clip_lo: NDArrayFloat,
    clip_hi: NDArrayFloat,
    g_lo: NDArrayFloat,
    g_hi: NDArrayFloat,
    runs: tuple[NDArrayFloat, NDArrayFloat, bool],
) -> tuple[NDArrayFloat, NDArrayFloat]:
    """A segment table and its :func:`segment_runs` capsules in the projection kernel's layout (compute once
    per table).

    The kernel reads most of a segment's fields for every segment it evaluates, and both capsules of a run it
    tries to skip: one row each keeps those reads in one or two cache lines instead of one line per array
    (about 10 % of the kernel's time on the simulated drives).

    Returns:
        (S, 8) float64 rows ``ax, ay, ux, uy, clip_lo, clip_hi, g_lo, g_hi``, and (S, 12) float64 rows of the
        :data:`_CAP_NEAR` capsule then the :data:`_CAP_FAR` capsule (see :func:`run_capsules`).
    """
    table = np.ascontiguousarray(np.stack([ax, ay, ux, uy, clip_lo, clip_hi, g_lo, g_hi], axis=1), np.float64)
    caps = np.ascontiguousarray(np.concatenate([runs[0], runs[1]], axis=1), np.float64)
    return table, caps


def segment_runs(
    ax: NDArrayFloat,
    ay: NDArrayFloat,
    ux: NDArrayFloat,
    uy: NDArrayFloat,
    length: NDArrayFloat,
    g_lo: NDArrayFloat,
    g_hi: NDArrayFloat,
) -> tuple[NDArrayFloat, NDArrayFloat, bool]:
    """What :func:`project_points_in_window` needs of a segment table beyond the table itself (compute once per table).

    Args:
        ax, ay, ux, uy, length: (S,) segment starts, unit tangents and lengths.
        g_lo, g_hi: (S,) the global s-ranges of the segments.

    Returns:
        :func:`run_capsules` (S, 6) of the runs of :data:`_CAP_NEAR` and of :data:`_CAP_FAR` segments, and
        whether g_lo and g_hi are both non-decreasing (then window membership is decided by value, see
        :func:`_project_in_window`).
    """
    near, far = near_far_capsules(ax, ay, ux, uy, length)
    g_lo = np.asarray(g_lo, np.float64)
    g_hi = np.asarray(g_hi, np.float64)
    by_value = bool(np.all(g_lo[1:] >= g_lo[:-1]) and np.all(g_hi[1:] >= g_hi[:-1]))
    return near, far, by_value


@_jit_inline
def _nearest_segment(x, y, ax, ay, ux, uy, length, s0, s1):  # noqa: ANN001, ANN202
    """Dense search of segments ``s0:s1`` for the one nearest (x, y), clipped at both ends; the first among
    equals. Returns (segment, squared distance, clipped arc position along it)."""
    best = np.inf
    bj = s0
    btc = np.nan
    for k in range(s0, s1):
        d2, tc = _clipped_dist2(x, y, k, ax, ay, ux, uy, length)
        if d2 < best:
            best = d2
            bj = k
            btc = tc
    return bj, best, btc


@_jit_inline
def _clipped_dist2(x, y, k, ax, ay, ux, uy, length):  # noqa: ANN001, ANN202
    """Squared distance from (x, y) to segment k clipped at both ends, and the clipped arc position on it."""
    wx = x - ax[k]
    wy = y - ay[k]
    t = wx * ux[k] + wy * uy[k]
    tc = min(max(t, 0.0), length[k])
    a = wx - tc * ux[k]
    b = wy - tc * uy[k]
    return a * a + b * b, tc


@_jit
def _nearest_on_polyline(ax, ay, ux, uy, hi, qx, qy, out_j, out_d2, out_tc):  # noqa: ANN001
    """Dense nearest segment of one lane (``_MapGeometry.nearest_on_lane``'s arithmetic, first among equals)."""
    n = qx.shape[0]
    m = ax.shape[0]
    for p in range(n):
        x = qx[p]
        y = qy[p]
        bj, best, btc = _nearest_segment(x, y, ax, ay, ux, uy, hi, 0, m)
        out_j[p] = bj
        out_d2[p] = best
        out_tc[p] = btc


def nearest_on_polyline(
    ax: NDArrayFloat, ay: NDArrayFloat, ux: NDArrayFloat, uy: NDArrayFloat, hi: NDArrayFloat, qx: NDArrayFloat, qy: NDArrayFloat
) -> tuple[NDArrayInt, NDArrayFloat, NDArrayFloat]:
    """Nearest of M segments to each of P finite points, densely, first among equals.

    Args:
        ax, ay, ux, uy: (M,) segment starts and unit tangents.
        hi: (M,) segment lengths (the along-segment coordinate is clipped to [0, hi]; inf extends a segment).
        qx, qy: (P,) finite points.

    Returns:
        (P,) segment index, (P,) squared distance and (P,) clipped along-segment coordinate of the foot.
    """
    out_j = np.empty(qx.shape[0], dtype=np.int64)
    out_d2 = np.empty(qx.shape[0], dtype=np.float64)
    out_tc = np.empty(qx.shape[0], dtype=np.float64)
    _nearest_on_polyline(
        np.ascontiguousarray(ax), np.ascontiguousarray(ay), np.ascontiguousarray(ux), np.ascontiguousarray(uy),
        np.ascontiguousarray(hi), np.ascontiguousarray(qx, np.float64), np.ascontiguousarray(qy, np.float64),
        out_j, out_d2, out_tc,
    )
    return out_j, out_d2, out_tc


@_jit_inline
def _lane_dist2(x, y, k, ax, ay, ux, uy, length, ray):  # noqa: ANN001, ANN202
    """Squared distance from (x, y) to lane segment k, clipped at its start, and at its end unless ``ray``."""
    wx = x - ax[k]
    wy = y - ay[k]
    t = wx * ux[k] + wy * uy[k]
    tc = min(max(t, 0.0), np.inf if ray else length[k])
    a = wx - tc * ux[k]
    b = wy - tc * uy[k]
    return a * a + b * b


@_jit_inline
def _lane_nearer(x, y, k, ax, ay, ux, uy, length, ray, best, best_k, best_r):  # noqa: ANN001, ANN202
    """The best (squared distance, segment, distance) after evaluating lane segment k."""
    d2 = _lane_dist2(x, y, k, ax, ay, ux, uy, length, ray)
    if d2 < best:
        return d2, k, np.sqrt(d2)
    return best, best_k, best_r


@_jit_inline
def _lane_distances(ax, ay, ux, uy, length, caps, clear, seg_off, lane, qx, qy, extend_end, out):  # noqa: ANN001
    """Distance from each point to its lane's centerline (``_MapGeometry.nearest_on_lane``'s compiled dense
    search: clipped at the lane's start, and at its end unless ``extend_end``; NaN for a non-finite point).

    The minimum squared distance is the dense search's, found as :func:`_project_in_window` finds it: the
    previous point's nearest segment (a path's points move along the lane) and its neighbours, and the lane's
    last segment (a ray when extended: no capsule holds it); then, where the best segment's clearance within
    its lane (``clear``, -inf where unknown) exceeds twice the best distance, only the :data:`_CAP_NEAR`
    segments on each side; else outwards in runs of :data:`_CAP_FAR`, then :data:`_CAP_NEAR` segments, a run
    being skipped when its capsule (``caps``: :func:`run_capsules` of the map's segments, the two runs of a
    segment in one row) is farther than the best by more than a margin far above rounding."""
    prev_i = -1
    prev_k = 0
    for p in range(qx.shape[0]):
        x = qx[p]
        y = qy[p]
        i = lane[p]
        s0 = seg_off[i]
        s1 = seg_off[i + 1]
        if not (np.isfinite(x) and np.isfinite(y)) or s1 == s0:
            out[p] = np.nan
            continue
        last = s1 - 1
        j = min(max(prev_k, s0), last) if i == prev_i else s0
        a = max(s0, j - 1)
        b = min(last, j + 1)
        best = np.inf
        best_k = j
        for k in range(a, b + 1):
            d2 = _lane_dist2(x, y, k, ax, ay, ux, uy, length, extend_end and k == last)
            if d2 < best:
                best = d2
                best_k = k
        if last > b:
            d2 = _lane_dist2(x, y, last, ax, ay, ux, uy, length, extend_end)
            if d2 < best:
                best = d2
                best_k = last
        best_r = np.sqrt(best)
        tol = _PRUNE_ABS_M + _PRUNE_REL * (abs(x) + abs(y))
        bj = best_k
        if bj != last and bj < clear.shape[0] and clear[bj] > 2.0 * (best_r + tol):
            k = b + 1  # bj + 1 .. bj + _CAP_NEAR past the block: one capsule from b + 1 holds them
            e = min(bj + _CAP_NEAR, last)
            if k <= e and not _beyond(x, y, caps, 0, k, best_r + tol):
                while k <= e:
                    best, best_k, best_r = _lane_nearer(x, y, k, ax, ay, ux, uy, length, extend_end and k == last, best, best_k, best_r)
                    k += 1
            k = a - 1  # bj - _CAP_NEAR .. a - 1: one capsule ending at a - 1
            e = max(bj - _CAP_NEAR, s0)
            if k >= e and not _beyond(x, y, caps, 0, max(k - _CAP_NEAR + 1, 0), best_r + tol):
                while k >= e:
                    best, best_k, best_r = _lane_nearer(x, y, k, ax, ay, ux, uy, length, False, best, best_k, best_r)
                    k -= 1
        else:
            k = b + 1
            while k <= last:
                n = _skip_up(x, y, caps, k, best_r + tol)
                if n:
                    k += n
                    continue
                e = min(k + _CAP_NEAR - 1, last)
                while k <= e:
                    best, best_k, best_r = _lane_nearer(x, y, k, ax, ay, ux, uy, length, extend_end and k == last, best, best_k, best_r)
                    k += 1
            k = a - 1
            while k >= s0:
                n = _skip_down(x, y, caps, k, best_r + tol)
                if n:
                    k -= n
                    continue
                e = max(k - _CAP_NEAR + 1, s0)
                while k >= e:
                    best, best_k, best_r = _lane_nearer(x, y, k, ax, ay, ux, uy, length, False, best, best_k, best_r)
                    k -= 1
        prev_i = i
        prev_k = best_k
        out[p] = np.sqrt(best)


@_jit
def _distance_to_lanes(ax, ay, ux, uy, length, caps, clear, seg_off, lane, qx, qy, extend_end, out):  # noqa: ANN001
    """:func:`_lane_distances` as a kernel."""
    _lane_distances(ax, ay, ux, uy, length, caps, clear, seg_off, lane, qx, qy, extend_end, out)


def lane_search(seg_a: NDArrayFloat, seg_u: NDArrayFloat, seg_len: NDArrayFloat, seg_off: NDArrayInt) -> tuple:
    """What :func:`distance_to_lanes` needs of a map beyond its segments (compute once per map): the capsules of
    every segment's runs of :data:`_CAP_NEAR` and :data:`_CAP_FAR` segments, (S, 12), every segment's
    :func:`polyline_clearance` within its lane, (S,), and the segments' coordinates as the kernel takes them."""
    f64 = np.float64
    ax, ay = np.ascontiguousarray(seg_a[:, 0], f64), np.ascontiguousarray(seg_a[:, 1], f64)
    ux, uy = np.ascontiguousarray(seg_u[:, 0], f64), np.ascontiguousarray(seg_u[:, 1], f64)
    length = np.ascontiguousarray(seg_len, f64)
    caps = np.ascontiguousarray(
        np.concatenate(near_far_capsules(ax, ay, ux, uy, length), axis=1)
    )
    clear = np.full(ax.shape[0], -np.inf)
    off = np.asarray(seg_off, np.int64)
    for i in range(off.shape[0] - 1):  # a loop over lanes
        s0, s1 = int(off[i]), int(off[i + 1])
        if s1 > s0:  # the lane's vertices: its segments' starts, then its last segment's end
            end = [[ax[s1 - 1] + length[s1 - 1] * ux[s1 - 1], ay[s1 - 1] + length[s1 - 1] * uy[s1 - 1]]]
            clear[s0:s1] = polyline_clearance(np.concatenate([np.stack([ax[s0:s1], ay[s0:s1]], axis=1), end]))
    return caps, clear, (ax, ay, ux, uy, length)


def distance_to_lanes(
    seg_a: NDArrayFloat,
    seg_u: NDArrayFloat,
    seg_len: NDArrayFloat,
    seg_off: NDArrayInt,
    lane: NDArrayInt,
    pts: NDArrayFloat,
    extend_end: bool,
    search: tuple | None = None,
) -> NDArrayFloat:
    """Distance from each of P points to the centerline of its own lane, in one compiled pass.

    The arithmetic of :func:`nearest_on_polyline` (float64) on the lane's segments, as
    ``_MapGeometry.nearest_on_lane`` calls it, pruned exactly: the same distances as the dense search, bitwise.

    Args:
        seg_a, seg_u, seg_len: (S, 2), (S, 2), (S,) segment starts, unit tangents and lengths of the map.
        seg_off: (L+1,) lane i's segments are ``seg_off[i]:seg_off[i+1]``.
        lane: (P,) lane index of each point.
        pts: (P, 2) points.
        extend_end: extend each lane's last segment along its tangent.
        search: :func:`lane_search` of the map (computed here if None; callers cache it per map).

    Returns:
        (P,) distance; NaN for a non-finite point or a lane without segments.
    """
    f64 = np.float64
    out = np.empty(pts.shape[0])
    caps, clear, (ax, ay, ux, uy, length) = lane_search(seg_a, seg_u, seg_len, seg_off) if search is None else search
    _distance_to_lanes(
        ax, ay, ux, uy, length, caps, clear,
        np.ascontiguousarray(seg_off, np.int64), np.ascontiguousarray(lane, np.int64),
        np.ascontiguousarray(pts[:, 0], f64), np.ascontiguousarray(pts[:, 1], f64), bool(extend_end), out,
    )
    return out


@_jit_inline
def _pairwise_sum(a, lo, n):  # noqa: ANN001, ANN202
    """numpy's sum of ``a[lo:lo + n]`` (float64, contiguous), bit for bit: its pairwise summation, blocks of at
    most 128 numbers (:func:`_pairwise_block`) from halving (at multiples of eight) the range, their sums added
    as numpy's recursion adds them (here by an explicit stack: numba's cache does not keep recursive helpers)."""
    if n <= 128:
        return _pairwise_block(a, lo, n)
    f_lo = np.empty(64, np.int64)  # a frame: a range, where it is (0: new, 1: left half summed, 2: both)
    f_n = np.empty(64, np.int64)
    f_state = np.empty(64, np.int64)
    f_left = np.empty(64)
    f_lo[0] = lo
    f_n[0] = n
    f_state[0] = 0
    sp = 1
    total = 0.0  # the sum of the range last finished
    while sp > 0:
        k = sp - 1
        m = f_n[k]
        half = m // 2
        half -= half % 8
        if m <= 128:
            total = _pairwise_block(a, f_lo[k], m)
            sp -= 1
        elif f_state[k] == 0:
            f_state[k] = 1
            f_lo[sp] = f_lo[k]
            f_n[sp] = half
            f_state[sp] = 0
            sp += 1
        elif f_state[k] == 1:
            f_left[k] = total
            f_state[k] = 2
            f_lo[sp] = f_lo[k] + half
            f_n[sp] = m - half
            f_state[sp] = 0
            sp += 1
        else:
            total = f_left[k] + total
            sp -= 1
    return total


@_jit_inline
def _pairwise_block(a, lo, n):  # noqa: ANN001, ANN202
    """numpy's pairwise sum of ``a[lo:lo + n]`` for n <= 128: eight partial sums, then the rest in order."""
    if n < 8:
        total = 0.0
        for i in range(n):
            total += a[lo + i]
        return total
    r0, r1, r2, r3 = a[lo], a[lo + 1], a[lo + 2], a[lo + 3]
    r4, r5, r6, r7 = a[lo + 4], a[lo + 5], a[lo + 6], a[lo + 7]
    i = 8
    while i < n - (n % 8):
        r0 += a[lo + i]
        r1 += a[lo + i + 1]
        r2 += a[lo + i + 2]
        r3 += a[lo + i + 3]
        r4 += a[lo + i + 4]
        r5 += a[lo + i + 5]
        r6 += a[lo + i + 6]
        r7 += a[lo + i + 7]
        i += 8
    total = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        total += a[lo + i]
        i += 1
    return total


@_jit_inline
def _wrap_angle(angle):  # noqa: ANN001, ANN202
    """``frenet._wrap``: the angle in [-pi, pi), by numpy's float remainder (the sign of the divisor)."""
    return (angle + np.pi) % (2 * np.pi) - np.pi


@_jit
def _follow_lanes(  # noqa: PLR0913
    succ_off, succ, lane_len, start_heading, end_heading, ax, ay, ux, uy, length, caps, clear, seg_off,
    covered, need, arc, gx, gy, max_lanes, seq,
):  # noqa: ANN001
    """``frenet.select_routes``' walk along successors, instance by instance (see :func:`follow_lanes`)."""
    b, t = arc.shape
    n_max = 1
    for c in range(succ_off.shape[0] - 1):
        n_max = max(n_max, succ_off[c + 1] - succ_off[c])
    use = np.empty(t, np.bool_)
    lanes = np.empty(n_max * t, np.int64)
    qx = np.empty(n_max * t)
    qy = np.empty(n_max * t)
    dist = np.empty(n_max * t)
    row = np.zeros(t)
    score = np.empty(n_max)
    turn = np.empty(n_max)
    for i in range(b):
        c = seq[i, 0]
        cov = covered[i]
        if c < 0 or not cov < need[i]:
            continue
        for step in range(max_lanes):
            o = succ_off[c]
            n = succ_off[c + 1] - o
            if n == 0:
                break
            pick = 0
            if n > 1:
                # frenet._choose_successor for one instance: the guide points past the fork, scored per branch by
                # their mean distance to it (extended along its end tangent), ties by the smaller turn.
                nonempty = True
                for k in range(n):
                    nonempty = nonempty and seg_off[succ[o + k] + 1] > seg_off[succ[o + k]]
                m = 0
                for j in range(t):
                    x = gx[i, j]
                    y = gy[i, j]
                    use[j] = arc[i, j] - cov >= 0.0 and np.isfinite(x) and np.isfinite(y) and nonempty
                    m += use[j]
                by_turn = 0
                for k in range(n):
                    tk = abs(_wrap_angle(start_heading[succ[o + k]] - end_heading[c]))
                    turn[k] = tk if np.isfinite(tk) else np.pi
                    if turn[k] < turn[by_turn]:
                        by_turn = k
                if m == 0:
                    pick = by_turn
                else:
                    for k in range(n):
                        q = 0
                        for j in range(t):
                            if use[j]:
                                lanes[k * m + q] = succ[o + k]
                                qx[k * m + q] = gx[i, j]
                                qy[k * m + q] = gy[i, j]
                                q += 1
                    _lane_distances(ax, ay, ux, uy, length, caps, clear, seg_off, lanes[: n * m], qx[: n * m],
                                    qy[: n * m], True, dist[: n * m])
                    for k in range(n):
                        q = 0
                        for j in range(t):
                            if use[j]:
                                row[j] = dist[k * m + q]
                                q += 1
                            else:
                                row[j] = 0.0
                        score[k] = _pairwise_sum(row, 0, t) / m
                    # np.argmin's choice (the first NaN, else the first minimum); then exact ties by the turn.
                    pick = 0
                    for k in range(1, n):
                        if np.isnan(score[pick]):
                            break
                        if np.isnan(score[k]) or score[k] < score[pick]:
                            pick = k
                    ties = 0
                    for k in range(n):
                        if abs(score[k] - score[pick]) <= 1e-9:
                            ties += 1
                    if ties > 1:
                        best = np.inf
                        first = pick
                        for k in range(n):
                            if abs(score[k] - score[first]) <= 1e-9 and turn[k] < best:
                                best = turn[k]
                                pick = k
            c = succ[o + pick]
            seq[i, step + 1] = c
            cov += lane_len[c]
            if not cov < need[i]:
                break


def follow_lanes(
    succ_off: NDArrayInt,
    succ: NDArrayInt,
    lane_len: NDArrayFloat,
    start_heading: NDArrayFloat,
    end_heading: NDArrayFloat,
    seg_off: NDArrayInt,
    search: tuple,
    start_lane: NDArrayInt,
    covered: NDArrayFloat,
    need: NDArrayFloat,
    arc: NDArrayFloat,
    guide: NDArrayFloat,
    max_lanes: int,
) -> NDArrayInt:
    """Each instance's lane sequence from its start lane, in one compiled pass: ``frenet.select_routes``' loop.

    From the start lane, successors are followed while the route length ``covered`` (from the start foot) is
    below ``need``: the only successor, or at a fork the branch whose distance to the guide points past the fork
    (travelled ``arc`` beyond ``covered``) is smallest on average (``frenet._choose_successor``: the same float64
    distances, the same sums as numpy's, the same ties), at most ``max_lanes`` lanes on.

    Args:
        succ_off, succ: the map's successor CSR (lane indices).
        lane_len, start_heading, end_heading: (L,) per lane.
        seg_off: (L+1,) lane i's segments are ``seg_off[i]:seg_off[i+1]``.
        search: :func:`lane_search` of the map.
        start_lane: (B,) start lane, -1 for none.
        covered: (B,) route length past the start foot at the end of the start lane.
        need: (B,) route length wanted.
        arc: (B, T) travelled arc of each guide point (NaN: none).
        guide: (B, T, 2) guide points.
        max_lanes: most lanes followed past the start lane.

    Returns:
        (B, 1 + n) lane sequences, -1 past their end (n: the most lanes any instance followed).
    """
    f64, i64 = np.float64, np.int64
    b = start_lane.shape[0]
    seq = np.full((b, 1 + max_lanes), -1, dtype=i64)
    seq[:, 0] = start_lane
    caps, clear, (ax, ay, ux, uy, length) = search
    guide = np.asarray(guide, f64)
    _follow_lanes(
        np.ascontiguousarray(succ_off, i64), np.ascontiguousarray(succ, i64), np.ascontiguousarray(lane_len, f64),
        np.ascontiguousarray(start_heading, f64), np.ascontiguousarray(end_heading, f64), ax, ay, ux, uy, length,
        caps, clear, np.ascontiguousarray(seg_off, i64), np.ascontiguousarray(covered, f64),
        np.ascontiguousarray(need, f64), np.ascontiguousarray(arc, f64), np.ascontiguousarray(guide[..., 0]),
        np.ascontiguousarray(guide[..., 1]), int(max_lanes), seq,
    )
    used = int(np.max(np.count_nonzero(seq >= 0, axis=1), initial=1))
    return seq[:, : max(used, 1)]


@_jit
def _path_arc_windows(  # noqa: PLR0913
    path, start, s0, window, max_lag, with_windows, with_arc, out_arc, out_lo, out_hi, out_hint, whole  # noqa: ANN001
):
    """Travelled arc (and windows) of (N, T) paths whose points and start are all finite; ``whole`` marks them.

    ``frenet._arc_from_start``'s fast path (sqrt(dx*dx + dy*dy) per step, a running sum from the start) and
    ``frenet._path_windows``' arithmetic, in the same order: bitwise the same numbers, in one pass over each
    path (the arc is written only ``with_arc``). Rows with a NaN point or start are left for the numpy code
    (``whole`` False)."""
    n, t = path.shape[0], path.shape[1]
    for i in range(n):
        ok = np.isfinite(start[i, 0]) and np.isfinite(start[i, 1])
        j = 0
        while ok and j < t:
            ok = np.isfinite(path[i, j, 0]) and np.isfinite(path[i, j, 1])
            j += 1
        whole[i] = ok
        if not ok:
            continue
        px = start[i, 0]
        py = start[i, 1]
        acc = 0.0
        for j in range(t):
            dx = path[i, j, 0] - px
            dy = path[i, j, 1] - py
            acc = np.sqrt(dx * dx + dy * dy) if j == 0 else acc + np.sqrt(dx * dx + dy * dy)
            px = path[i, j, 0]
            py = path[i, j, 1]
            if with_arc:
                out_arc[i, j] = acc
            if with_windows:
                h = s0[i] + acc
                lag = max_lag if (acc > max_lag or max_lag != max_lag) else acc  # np.minimum: NaN propagates
                out_hint[i, j] = h
                out_lo[i, j] = h - lag - window
                out_hi[i, j] = h + window


def path_arc_windows(
    path_xy_m: NDArrayFloat,
    start_xy_m: NDArrayFloat,
    s0_m: NDArrayFloat | None = None,
    window_m: float = 0.0,
    max_lag_m: float = 0.0,
    with_arc: bool = True,
) -> tuple[NDArrayFloat | None, NDArrayFloat | None, NDArrayFloat | None, NDArrayFloat | None, np.ndarray]:
    """Arc length from the start along (N, T, 2) paths, and with ``s0_m`` the windows of a windowed search.

    Only rows whose start and points are all finite are computed (``whole``); the others are garbage, for the
    caller to fill by the numpy code.

    Args:
        path_xy_m: (N, T, 2) paths.
        start_xy_m: (N, 2) start positions.
        s0_m: (N,) route s of the starts (None: no windows).
        window_m: search slack.
        max_lag_m: largest lag of the foot behind the travelled arc.
        with_arc: also return the arc (else None: a fourth less to write when only the windows are used).

    Returns:
        (N, T) arc (None without ``with_arc``); (N, T) lo, hi and hint (``s0 + arc``), None without ``s0_m``;
        (N,) bool whole.
    """
    path = np.ascontiguousarray(path_xy_m, np.float64)
    n, t = path.shape[:2]
    start = np.ascontiguousarray(np.asarray(start_xy_m, np.float64).reshape(n, 2))
    with_windows = s0_m is not None
    with_arc = bool(with_arc) or not with_windows
    arc = np.empty((n, t) if with_arc else (0, 0))
    shape = (n, t) if with_windows else (0, 0)
    lo, hi, hint = np.empty(shape), np.empty(shape), np.empty(shape)
    whole = np.empty(n, dtype=np.bool_)
    s0 = np.ascontiguousarray(s0_m, np.float64) if with_windows else np.zeros(n)
    _path_arc_windows(
        path, start, s0,
        float(window_m), float(max_lag_m), with_windows, with_arc, arc, lo, hi, hint, whole,
    )
    if not with_windows:
        return arc, None, None, None, whole
    return (arc if with_arc else None), lo, hi, hint, whole


@_jit
def _lane_candidates(
    bbox, seg_off, ax, ay, ux, uy, length, run_cx, run_cy, run_r, i0, i1, order, qx, qy, cap,
    out_pt, out_lane, out_seg, out_d2, out_tc,
):  # noqa: ANN001, PLR0913
    """Nearest segment of every lane to the t0 points near its box (``frenet._match_start_lanes``' loop).

    Lane by lane, the points ``order[i0[i]:i1[i]]`` (x within the box ± cap) whose y is within the box ± cap.
    Each pair's nearest segment is the dense search's (:func:`_nearest_segment`'s arithmetic, clipped at both
    ends, first among equals) wherever it is within ``cap``, found by runs of :data:`_RUN` segments: the run
    whose circle (:func:`_run_circles` of the map's segments) is nearest is searched first, then the lane in
    ascending order, skipping every run whose circle is farther than min(best, cap) by more than a margin far
    above rounding. A skipped segment is farther than the best or than ``cap``, so a pair within ``cap`` gets
    the dense result; a pair beyond it (dropped by the caller) may get another segment. Returns the number of
    (point, lane) rows written, in lane-major order."""
    n = 0
    for i in range(bbox.shape[0]):
        s0 = seg_off[i]
        s1 = seg_off[i + 1]
        if s1 == s0 or i1[i] <= i0[i]:
            continue
        ylo = bbox[i, 1] - cap
        yhi = bbox[i, 3] + cap
        for r in range(i0[i], i1[i]):
            p = order[r]
            x = qx[p]
            y = qy[p]
            if not (y >= ylo and y <= yhi):
                continue
            # The run nearest by its circle first: its best bounds the rest.
            c_best = np.inf
            c0 = s0
            for c in range(s0, s1, _RUN):
                dx = x - run_cx[c]
                dy = y - run_cy[c]
                e2 = dx * dx + dy * dy
                if e2 < c_best:
                    c_best = e2
                    c0 = c
            bj, best, btc = _nearest_segment(x, y, ax, ay, ux, uy, length, c0, min(c0 + _RUN, s1))
            tol = _PRUNE_ABS_M + _PRUNE_REL * (abs(x) + abs(y))
            for c in range(s0, s1, _RUN):
                if c == c0:
                    continue
                reach = min(np.sqrt(best), cap) + run_r[c] + tol
                dx = x - run_cx[c]
                dy = y - run_cy[c]
                if dx * dx + dy * dy > reach * reach:
                    continue
                for k in range(c, min(c + _RUN, s1)):
                    d2, tc = _clipped_dist2(x, y, k, ax, ay, ux, uy, length)
                    if d2 < best or (d2 == best and k < bj):
                        best = d2
                        bj = k
                        btc = tc
            out_pt[n] = p
            out_lane[n] = i
            out_seg[n] = bj
            out_d2[n] = best
            out_tc[n] = btc
            n += 1
    return n


def lane_candidates(
    bbox: NDArrayFloat,
    seg_off: NDArrayInt,
    seg_a: NDArrayFloat,
    seg_u: NDArrayFloat,
    seg_len: NDArrayFloat,
    xs: NDArrayFloat,
    order: NDArrayInt,
    start_xy: NDArrayFloat,
    cap: float,
    runs: tuple[NDArrayFloat, NDArrayFloat, NDArrayFloat] | None = None,
) -> tuple[NDArrayInt, NDArrayInt, NDArrayInt, NDArrayFloat, NDArrayFloat]:
    """Every (point, lane) pair of the start-lane search, with the lane's nearest segment to the point.

    Args:
        bbox: (L, 4) lane boxes xmin, ymin, xmax, ymax.
        seg_off: (L+1,) lane i's segments are ``seg_off[i]:seg_off[i+1]``.
        seg_a, seg_u, seg_len: (S, 2), (S, 2), (S,) segment starts, unit tangents and lengths.
        xs: (C,) sorted x of the candidate points ``order``.
        order: (C,) indices into ``start_xy`` of the finite points, by x.
        start_xy: (B, 2) points.
        cap: largest distance of interest (the boxes are widened by it).
        runs: :func:`run_circles` of the segments (computed here if None; callers cache it per map).

    Returns:
        point index, lane index, global segment index, squared distance and clipped along-segment coordinate
        of each pair, lane by lane (points by x within a lane). The segment, distance and coordinate are the
        dense search's for every pair within ``cap``; pairs beyond it are for the caller to drop.
    """
    f64 = np.float64
    ax, ay = np.ascontiguousarray(seg_a[:, 0], f64), np.ascontiguousarray(seg_a[:, 1], f64)
    ux, uy = np.ascontiguousarray(seg_u[:, 0], f64), np.ascontiguousarray(seg_u[:, 1], f64)
    length = np.ascontiguousarray(seg_len, f64)
    run_cx, run_cy, run_r = run_circles(ax, ay, ux, uy, length) if runs is None else runs
    i0 = np.searchsorted(xs, bbox[:, 0] - cap, side="left").astype(np.int64)
    i1 = np.searchsorted(xs, bbox[:, 2] + cap, side="left").astype(np.int64)
    cap_rows = int(np.maximum(i1 - i0, 0).sum())
    out_pt = np.empty(cap_rows, np.int64)
    out_lane = np.empty(cap_rows, np.int64)
    out_seg = np.empty(cap_rows, np.int64)
    out_d2 = np.empty(cap_rows, f64)
    out_tc = np.empty(cap_rows, f64)
    n = _lane_candidates(
        np.ascontiguousarray(bbox, f64), np.ascontiguousarray(seg_off, np.int64), ax, ay, ux, uy, length,
        run_cx, run_cy, run_r, i0, i1, np.ascontiguousarray(order, np.int64),
        np.ascontiguousarray(start_xy[:, 0], f64), np.ascontiguousarray(start_xy[:, 1], f64), float(cap),
        out_pt, out_lane, out_seg, out_d2, out_tc,
    )
    return out_pt[:n], out_lane[:n], out_seg[:n], out_d2[:n], out_tc[:n]


# ----------------------------------------------------------------------------------------------------------
# Alignment: linear interpolation on the tracks (replay.align._interpolate)
# ----------------------------------------------------------------------------------------------------------


@_jit
def _interpolate_tracks(t_ns, off, x_m, y_m, agent, q_ns, max_gap_ns, out_x, out_y, out_valid, out_lo):  # noqa: ANN001
    """``replay.align._interpolate``'s numpy arithmetic, query by query.

    Each query is searched inside its agent's rows (``np.searchsorted(..., side="right")``), galloping from
    the previous query's answer when it has the same agent (an instance's steps are consecutive and in time
    order). The weight is the same int64 difference over the int64 gap, divided in float64, and the position
    the same ``x0 * (1 - w) + x1 * w``, so the results are the numpy path's bit for bit."""
    n_rows = t_ns.shape[0]
    prev_a = -1
    prev_hi = 0
    for i in range(agent.shape[0]):
        a = agent[i]
        out_x[i] = np.nan
        out_y[i] = np.nan
        out_valid[i] = False
        out_lo[i] = -1
        if a < 0 or n_rows == 0:
            continue
        start = off[a]
        end = off[a + 1]
        t = q_ns[i]
        g = prev_hi if a == prev_a else (start + end) >> 1
        hi = _search_from(t_ns, start, end, t, True, g)
        prev_a = a
        prev_hi = hi
        lo = hi - 1
        has_lo = lo >= start
        lo_c = min(max(lo, 0), n_rows - 1)
        hi_c = min(max(hi, 0), n_rows - 1)
        exact = has_lo and t_ns[lo_c] == t
        gap = t_ns[hi_c] - t_ns[lo_c]
        inside = has_lo and hi < end and gap <= max_gap_ns and not exact
        w = (t - t_ns[lo_c]) / (gap if gap > 0 else 1) if inside else 0.0
        px = x_m[lo_c] * (1.0 - w) + x_m[hi_c] * w
        py = y_m[lo_c] * (1.0 - w) + y_m[hi_c] * w
        if (inside or exact) and np.isfinite(px) and np.isfinite(py):
            out_x[i] = px
            out_y[i] = py
            out_valid[i] = True
        if has_lo:
            out_lo[i] = lo


def interpolate_tracks(
    t_ns: NDArrayInt, offsets: NDArrayInt, xy_m: NDArrayFloat, agent: NDArrayInt, q_ns: NDArrayInt, max_gap_ns: int
) -> tuple[NDArrayFloat, np.ndarray, NDArrayInt]:
    """Positions of agents at query times by linear interpolation on their tracks (compiled).

    Args:
        t_ns: (N,) observation times, increasing within each agent's rows.
        offsets: (A+1,) agent a's rows are ``offsets[a]:offsets[a+1]``.
        xy_m: (N, 2) observed positions.
        agent: (Q,) agent of each query (-1: unknown).
        q_ns: (Q,) query times.
        max_gap_ns: largest gap between the bracketing observations.

    Returns:
        (Q, 2) positions (NaN where invalid), (Q,) validity and (Q,) the row at or before each query (-1 if
        none): exactly ``replay.align._interpolate``'s.
    """
    q = agent.shape[0]
    xy = np.empty((q, 2))
    valid = np.empty(q, dtype=np.bool_)
    lo = np.empty(q, dtype=np.int64)
    out_x, out_y = np.empty(q), np.empty(q)
    xy_m = np.asarray(xy_m, np.float64)
    _interpolate_tracks(
        np.ascontiguousarray(t_ns, np.int64), np.ascontiguousarray(offsets, np.int64),
        np.ascontiguousarray(xy_m[:, 0]), np.ascontiguousarray(xy_m[:, 1]),
        np.ascontiguousarray(agent, np.int64), np.ascontiguousarray(q_ns, np.int64), int(max_gap_ns),
        out_x, out_y, valid, lo,
    )
    xy[:, 0] = out_x
    xy[:, 1] = out_y
    return xy, valid, lo


# ----------------------------------------------------------------------------------------------------------
# Union area of the K interval boxes (replay.metrics.union_area_m2)
# ----------------------------------------------------------------------------------------------------------

UNION_MAX_MODES = 32
"""Largest K the union-area kernel takes: a row of 2K - 1 grid cells is one 64-bit mask."""


@_jit_inline
def _insertion_sort(a):  # noqa: ANN001, ANN202
    """Sort a short array in place (2K edges: faster than a general sort at this size)."""
    for i in range(1, a.shape[0]):
        v = a[i]
        j = i - 1
        while j >= 0 and a[j] > v:
            a[j + 1] = a[j]
            j -= 1
        a[j + 1] = v


@_jit
def _union_area(pred, mask, qs, qd, out):  # noqa: ANN001
    """Union area of each (instance, step)'s K boxes, by ``metrics.union_area_m2``'s coordinate compression.

    The same float64 arithmetic in the same order: box edges ``c -/+ q`` (absent modes take the first valid
    mode's box, as zero-width strips; they cover nothing), sorted edges, widths as differences of consecutive
    edges, a cell covered iff a valid box covers its strip and its row, and the area summed row by row (cells in
    ascending order), then strip by strip. Covered rows are kept as one bit mask per box and strip, so a step
    costs O(K^2), not the O(K^3) of testing every box in every cell. Inputs have no NaN where it matters: absent
    modes are replaced by the first valid one, and the caller checks the valid modes are finite.
    """
    n = pred.shape[0]
    k = pred.shape[1]
    n_steps = pred.shape[2]
    m = 2 * k
    es = np.empty(m)
    ed = np.empty(m)
    lo_s = np.empty(k)
    hi_s = np.empty(k)
    lo_d = np.empty(k)
    hi_d = np.empty(k)
    rows_of = np.empty(k, np.uint64)
    one = np.uint64(1)
    for b in range(n):
        f = 0
        while f < k - 1 and not mask[b, f]:
            f += 1
        for t in range(n_steps):
            hs = qs[t]
            hd = qd[t]
            for j in range(k):
                src = j if mask[b, j] else f
                cs = np.float64(pred[b, src, t, 0])
                cd = np.float64(pred[b, src, t, 1])
                lo_s[j] = cs - hs
                hi_s[j] = cs + hs
                lo_d[j] = cd - hd
                hi_d[j] = cd + hd
                es[j] = lo_s[j]
                es[k + j] = hi_s[j]
                ed[j] = lo_d[j]
                ed[k + j] = hi_d[j]
            _insertion_sort(es)
            _insertion_sort(ed)
            for j in range(k):
                bits = np.uint64(0)
                lo = lo_d[j]
                hi = hi_d[j]
                for c in range(m - 1):  # branch-free: these comparisons are data-dependent coin flips
                    bits |= np.uint64((lo <= ed[c]) & (ed[c + 1] <= hi)) << np.uint64(c)
                rows_of[j] = bits if mask[b, j] else np.uint64(0)
            area = 0.0
            for i in range(m - 1):
                rows = np.uint64(0)
                a = es[i]
                z = es[i + 1]
                for j in range(k):
                    rows |= rows_of[j] * np.uint64((lo_s[j] <= a) & (z <= hi_s[j]))
                length = 0.0
                for c in range(m - 1):  # adds 0.0 for an uncovered cell, as the numpy path does
                    length += (ed[c + 1] - ed[c]) * np.float64((rows >> np.uint64(c)) & one)
                area += (es[i + 1] - es[i]) * length
            out[b, t] = area


def union_area(pred: NDArrayFloat, mask: np.ndarray, qs: NDArrayFloat, qd: NDArrayFloat) -> NDArrayFloat:
    """(N, T) union area of the K boxes ``[s_k -/+ qs[t]] x [d_k -/+ qd[t]]`` of each instance and step (compiled).

    Args:
        pred: (N, K, T, 2) float32 or float64 box centres (s, d); finite where ``mask``; K <= UNION_MAX_MODES.
        mask: (N, K) bool, at least one True per instance.
        qs, qd: (T,) finite half-widths.

    Returns:
        (N, T) float64 areas, equal to :func:`replay.metrics.union_area_m2`'s numpy rows to the last bit.
    """
    if pred.dtype not in (np.float32, np.float64):
        pred = np.asarray(pred, np.float64)
    if pred.shape[1] > UNION_MAX_MODES:
        raise ValueError(f"union_area: K = {pred.shape[1]} modes exceeds {UNION_MAX_MODES}")
    out = np.empty(pred.shape[:1] + pred.shape[2:3])
    _union_area(
        np.ascontiguousarray(pred), np.ascontiguousarray(mask, np.bool_), np.ascontiguousarray(qs, np.float64),
        np.ascontiguousarray(qd, np.float64), out,
    )
    return out


def warm() -> list[str]:
    """Load the kernels of the streaming pass now: numba's start-up (~0.8 s) and its cached code, once.

    Processes forked afterwards inherit them, so a pass on several processes pays the start-up once instead of
    once per process. Each kernel is called on a tiny input with the types the pass gives it (the wrappers fix
    dtypes and layout), which loads the compiled code from numba's cache (or compiles it on a first run).
    A no-op on the numpy path.

    Returns:
        The names of the kernels loaded (empty on the numpy path).
    """
    if not enabled():
        return []
    z, i, one = np.zeros(2), np.zeros(1, np.int64), np.ones(1, np.int64)

    def ro(a: np.ndarray) -> np.ndarray:  # read-only arrays are another signature (the pass passes some)
        v = a.view()
        v.flags.writeable = False
        return v

    interpolate_tracks(i, np.array([0, 1]), np.zeros((1, 2)), i, i, 1)
    interpolate_tracks(ro(i), ro(np.array([0, 1])), np.zeros((1, 2)), i, i, 1)  # tracks from the spilled rows
    segment_runs(z, z, z + 1, z, z + 1, z, z)
    for hint in (z[:1], ro(z[:1])):  # the paths' hints come read-only (broadcast), the start points' not
        project_points_in_window(*[z] * 9, i, one, z[:1], 8.0, i, np.zeros((1, 2)), z[:1], z[:1], hint)
        project_points_in_window(*[z] * 9, i, one, z[:1], 8.0, i, np.zeros((1, 2)), z[:1], z[:1], hint,
                                 clearance=ro(z))  # the routes' clearances come read-only
    polyline_clearance(np.zeros((2, 2)))
    nearest_on_polyline(z, z, z + 1, z, z + 1, z, z)
    path_arc_windows(np.zeros((1, 2, 2)), np.zeros((1, 2)), np.zeros(1), 1.0, 1.0)
    path_arc_windows(np.zeros((1, 2, 2)), np.zeros((1, 2)))
    lane_candidates(np.zeros((1, 4)), np.array([0, 1]), np.zeros((1, 2)), np.ones((1, 2)), np.ones(1),
                    np.zeros(1), i, np.zeros((1, 2)), 1.0)
    distance_to_lanes(np.zeros((1, 2)), np.ones((1, 2)), np.ones(1), np.array([0, 1]), i, np.zeros((1, 2)), True)
    search = lane_search(np.zeros((1, 2)), np.ones((1, 2)), np.ones(1), np.array([0, 1]))
    follow_lanes(ro(np.array([0, 0])), ro(i[:0]), np.ones(1), z[:1], z[:1], np.array([0, 1]), search, i, z[:1],
                 z[:1] + 1, np.zeros((1, 1)), np.zeros((1, 1, 2)), 1)  # the map's successor arrays come read-only
    return [name for name, obj in globals().items() if isinstance(obj, _Lazy) and obj._compiled is not None]
