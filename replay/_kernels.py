"""Optional compiled kernels (numba) for the Frenet projection; pure numpy is the default and the reference.

numba is an optional extra (``pip install uqreplay[fast]``). When it is importable, :mod:`replay.frenet` sends
its nearest-segment searches here instead of through its vectorised numpy machinery; both give the same
(s, d), which ``tests/test_kernels.py`` checks point by point (in practice bitwise). Set ``UQREPLAY_NUMBA=0``
to force the numpy path (the tests toggle :func:`set_enabled`).

What the kernel does differently: the numpy fast path proves, with precomputed per-segment certificates, that
no other segment of a point's window is nearer than the one its walk found, because a dense search over the
window would cost (points x segments) memory traffic. A compiled loop can search the window itself: a dense
block of segments around the hint, then outwards, pruning with the triangle inequality along the polyline (a
segment within arc length D - best of a vertex at distance D from the point cannot be nearer than the best so
far). The pruning keeps a margin far above float64 rounding, so a skipped segment is provably farther and the
result is exactly the dense float64 search's (lowest index on exact ties). No certificates are needed.

Measured on the 20 MB benchmark log (2.9M points): about 160 ns per point (window search ~50 ns), against
~400 ns per point for the numpy fast path with its certificates. Costs: importing numba takes ~0.25 s and
~100 MB of resident memory (LLVM), and loading the cached kernels ~0.45 s, once per process; so numba is
imported only when a kernel first runs. The kernels compile on first use and are cached on disk (numba's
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
# The dense block searched first around the hint's segment (segments before and after it).
_BLOCK_BEFORE = 3
_BLOCK_AFTER = 4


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
def _search_from(a, lo, hi, v, right, g):  # noqa: ANN001, ANN202
    """:func:`_search` by a linear walk from the guess ``g`` (consecutive points of a path move little)."""
    g = min(max(g, lo), hi)
    if g < hi and (a[g] < v or (right and a[g] == v)):
        g += 1
        while g < hi and (a[g] < v or (right and a[g] == v)):
            g += 1
        return g
    while g > lo and not (a[g - 1] < v or (right and a[g - 1] == v)):
        g -= 1
    return g


@_jit
def _project_in_window(  # noqa: PLR0913
    ax, ay, ux, uy, clip_lo, clip_hi, s_start, s_begin, s_end, g_start, g_lo, g_hi, first, stop, route_len, band,
    route, qx, qy, w_lo, w_hi, hint, out_s, out_d,
):  # noqa: ANN001
    """For each point p, (s, d) on the nearest segment of its window, searched outwards from its hint's segment.

    The window's segments are found as ``frenet._window_segments`` finds them (the same float64 operations and
    searches, so the same candidates); distances are ``_segment_geometry``'s float64 squared distances; ties go
    to the lower index. ``s_begin`` / ``s_end`` are each segment's s-range for pruning (-inf / +inf on the
    extrapolated route ends, which are therefore never pruned). Points that are not finite or whose route has
    no segment get NaN.
    """
    n = qx.shape[0]
    n_routes = first.shape[0]
    margin = band / 8
    prev_r = -1
    prev_lo = prev_hi = prev_j = 0
    for p in range(n):
        x = qx[p]
        y = qy[p]
        r = route[p]
        if not (np.isfinite(x) and np.isfinite(y)) or r < 0 or r >= n_routes or stop[r] <= first[r]:
            out_s[p] = np.nan
            out_d[p] = np.nan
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
        if r == prev_r:  # the previous point's window is a good guess: walk from it
            lo = _search_from(g_hi, f, last + 1, base + lo_r, False, prev_lo)
            hi = _search_from(g_lo, f, last + 1, base + hi_r, True, prev_hi + 1) - 1
        else:
            lo = _search(g_hi, f, last + 1, base + lo_r, False)
            hi = _search(g_lo, f, last + 1, base + hi_r, True) - 1
        lo = min(max(lo, f), last)
        hi = min(max(hi, lo), last)
        h = hint[p]
        if np.isfinite(h):
            if r == prev_r:
                j = _search_from(s_start, lo, hi + 1, h, True, prev_j + 1) - 1
            else:
                j = _search(s_start, lo, hi + 1, h, True) - 1
            j = min(max(j, lo), hi)
        else:
            j = lo
        prev_r = r
        prev_lo = lo
        prev_hi = hi
        prev_j = j
        # 1. A dense block around the hint's segment, branch-free (the foot is nearly always in it).
        a = max(lo, j - _BLOCK_BEFORE)
        b = min(hi, j + _BLOCK_AFTER)
        best = np.inf
        best_j = a
        for k in range(a, b + 1):
            wx = x - ax[k]
            wy = y - ay[k]
            t = wx * ux[k] + wy * uy[k]
            tc = min(max(t, clip_lo[k]), clip_hi[k])
            cr = ux[k] * wy - uy[k] * wx
            e = t - tc
            d2 = cr * cr + e * e
            better = d2 < best  # ascending k: a tie keeps the lower index
            best = d2 if better else best
            best_j = k if better else best_j
        best_r = np.sqrt(best)
        # 2. Outwards from the block, pruned: each evaluated segment gives the distance D from the point to its
        # start vertex; the segments within arc length D - best - margin of that vertex cannot be nearer.
        k = b + 1
        while k <= hi:
            wx = x - ax[k]
            wy = y - ay[k]
            t = wx * ux[k] + wy * uy[k]
            tc = min(max(t, clip_lo[k]), clip_hi[k])
            cr = ux[k] * wy - uy[k] * wx
            e = t - tc
            d2 = cr * cr + e * e
            if d2 < best:  # k > best_j: a tie keeps the lower index
                best = d2
                best_j = k
                best_r = np.sqrt(d2)
            dv2 = wx * wx + wy * wy
            k += 1
            if dv2 > best * 1.0000001 + 1e-12:  # the vertex is farther than the best: maybe skip
                dv = np.sqrt(dv2)
                slack = dv - best_r - (_PRUNE_ABS_M + _PRUNE_REL * (dv + abs(s_start[k - 1])))
                # Later segments lie within arc s_end - s_start[k - 1] of this start vertex.
                reach = s_start[k - 1] + slack
                while k <= hi and s_end[k] < reach:
                    k += 1
        k = a - 1
        while k >= lo:
            wx = x - ax[k]
            wy = y - ay[k]
            t = wx * ux[k] + wy * uy[k]
            tc = min(max(t, clip_lo[k]), clip_hi[k])
            cr = ux[k] * wy - uy[k] * wx
            e = t - tc
            d2 = cr * cr + e * e
            if d2 <= best:  # k < best_j: a tie goes to the lower index
                best = d2
                best_j = k
                best_r = np.sqrt(d2)
            dv2 = wx * wx + wy * wy
            k -= 1
            if dv2 > best * 1.0000001 + 1e-12:
                dv = np.sqrt(dv2)
                slack = dv - best_r - (_PRUNE_ABS_M + _PRUNE_REL * (dv + abs(s_start[k + 1])))
                # Earlier segments lie within arc s_start[k + 1] - s_begin of this start vertex.
                reach = s_start[k + 1] - slack
                while k >= lo and s_begin[k] > reach:
                    k -= 1
        # (s, d) exactly as frenet._project_brute computes them, from the chosen segment (the same operations).
        k = best_j
        wx = x - ax[k]
        wy = y - ay[k]
        t = wx * ux[k] + wy * uy[k]
        tc = min(max(t, clip_lo[k]), clip_hi[k])
        cr = ux[k] * wy - uy[k] * wx
        e = t - tc
        d2 = cr * cr + e * e
        out_s[p] = s_start[k] + tc
        out_d[p] = np.copysign(np.sqrt(d2), cr) if tc != t else cr


def project_in_window(
    ax: NDArrayFloat,
    ay: NDArrayFloat,
    ux: NDArrayFloat,
    uy: NDArrayFloat,
    clip_lo: NDArrayFloat,
    clip_hi: NDArrayFloat,
    s_start: NDArrayFloat,
    s_begin: NDArrayFloat,
    s_end: NDArrayFloat,
    g_start: NDArrayFloat,
    g_lo: NDArrayFloat,
    g_hi: NDArrayFloat,
    first: NDArrayInt,
    stop: NDArrayInt,
    route_len: NDArrayFloat,
    band: float,
    route: NDArrayInt,
    qx: NDArrayFloat,
    qy: NDArrayFloat,
    w_lo: NDArrayFloat,
    w_hi: NDArrayFloat,
    hint: NDArrayFloat,
) -> tuple[NDArrayFloat, NDArrayFloat]:
    """Frenet (s, d) of each point on the nearest segment of its window, searched from the hint (compiled).

    Args:
        ax, ay, ux, uy, clip_lo, clip_hi: (S,) segment starts, unit tangents and along-segment clip bounds
            (-inf / +inf on the extrapolated ends of a route).
        s_start: (S,) route s at each segment's start vertex (continuous along each route).
        s_begin, s_end: (S,) each segment's route s-range, -inf / +inf on a route's extrapolated ends (pruning).
        g_start, g_lo, g_hi: (S,) the global s axis of ``frenet._Segments`` (window candidates).
        first, stop: (R,) each route's segments are ``first[r]:stop[r]``.
        route_len: (R,) route lengths.
        band: width of a route's band on the global axis.
        route: (P,) route of each point.
        qx, qy: (P,) points (non-finite: NaN out).
        w_lo, w_hi: (P,) window in route s (NaN: unbounded).
        hint: (P,) where to start the search (NaN: at the window's first segment); it does not change the result.

    Returns:
        (P,) s and (P,) d: the route s of the foot and the signed distance (left positive; at a vertex foot the
        signed distance to the vertex) on the nearest segment (float64 squared distance; lowest index on ties).
    """
    n = qx.shape[0]
    out_s = np.empty(n, dtype=np.float64)
    out_d = np.empty(n, dtype=np.float64)
    f64 = np.float64
    _project_in_window(
        ax, ay, ux, uy, clip_lo, clip_hi, s_start, s_begin, s_end, g_start, g_lo, g_hi,
        np.ascontiguousarray(first, np.int64), np.ascontiguousarray(stop, np.int64), np.ascontiguousarray(route_len, f64),
        float(band), np.ascontiguousarray(route, np.int64),
        np.ascontiguousarray(qx, f64), np.ascontiguousarray(qy, f64), np.ascontiguousarray(w_lo, f64),
        np.ascontiguousarray(w_hi, f64), np.ascontiguousarray(hint, f64), out_s, out_d,
    )
    return out_s, out_d


@_jit_inline
def _nearest_segment(x, y, ax, ay, ux, uy, length, s0, s1):  # noqa: ANN001, ANN202
    """Dense search of segments ``s0:s1`` for the one nearest (x, y), clipped at both ends; the first among
    equals. Returns (segment, squared distance, clipped arc position along it)."""
    best = np.inf
    bj = s0
    btc = np.nan
    for k in range(s0, s1):
        wx = x - ax[k]
        wy = y - ay[k]
        t = wx * ux[k] + wy * uy[k]
        tc = min(max(t, 0.0), length[k])
        a = wx - tc * ux[k]
        b = wy - tc * uy[k]
        d2 = a * a + b * b
        if d2 < best:
            best = d2
            bj = k
            btc = tc
    return bj, best, btc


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


@_jit
def _path_arc_windows(  # noqa: PLR0913
    path, start, s0, window, max_lag, with_windows, out_arc, out_lo, out_hi, out_hint, whole  # noqa: ANN001
):
    """Travelled arc (and windows) of (N, T) paths whose points and start are all finite; ``whole`` marks them.

    ``frenet._arc_from_start``'s fast path (sqrt(dx*dx + dy*dy) per step, a running sum from the start) and
    ``frenet._path_windows``' arithmetic, in the same order: bitwise the same numbers. Rows with a NaN
    point or start are left for the numpy code (``whole`` False)."""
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
        dx = path[i, 0, 0] - start[i, 0]
        dy = path[i, 0, 1] - start[i, 1]
        acc = np.sqrt(dx * dx + dy * dy)
        out_arc[i, 0] = acc
        for j in range(1, t):
            dx = path[i, j, 0] - path[i, j - 1, 0]
            dy = path[i, j, 1] - path[i, j - 1, 1]
            acc = acc + np.sqrt(dx * dx + dy * dy)
            out_arc[i, j] = acc
        if with_windows:
            for j in range(t):
                a = out_arc[i, j]
                h = s0[i] + a
                lag = max_lag if (a > max_lag or max_lag != max_lag) else a  # np.minimum: NaN propagates
                out_hint[i, j] = h
                out_lo[i, j] = h - lag - window
                out_hi[i, j] = h + window


def path_arc_windows(
    path_xy_m: NDArrayFloat,
    start_xy_m: NDArrayFloat,
    s0_m: NDArrayFloat | None = None,
    window_m: float = 0.0,
    max_lag_m: float = 0.0,
) -> tuple[NDArrayFloat, NDArrayFloat | None, NDArrayFloat | None, NDArrayFloat | None, np.ndarray]:
    """Arc length from the start along (N, T, 2) paths, and with ``s0_m`` the windows of a windowed search.

    Only rows whose start and points are all finite are computed (``whole``); the others are garbage, for the
    caller to fill by the numpy code.

    Args:
        path_xy_m: (N, T, 2) paths.
        start_xy_m: (N, 2) start positions.
        s0_m: (N,) route s of the starts (None: no windows).
        window_m: search slack.
        max_lag_m: largest lag of the foot behind the travelled arc.

    Returns:
        (N, T) arc; (N, T) lo, hi and hint (``s0 + arc``), None without ``s0_m``; (N,) bool whole.
    """
    path = np.ascontiguousarray(path_xy_m, np.float64)
    n, t = path.shape[:2]
    start = np.ascontiguousarray(np.asarray(start_xy_m, np.float64).reshape(n, 2))
    arc = np.empty((n, t))
    with_windows = s0_m is not None
    shape = (n, t) if with_windows else (0, 0)
    lo, hi, hint = np.empty(shape), np.empty(shape), np.empty(shape)
    whole = np.empty(n, dtype=np.bool_)
    s0 = np.ascontiguousarray(s0_m, np.float64) if with_windows else np.zeros(n)
    _path_arc_windows(
        path, start, s0,
        float(window_m), float(max_lag_m), with_windows, arc, lo, hi, hint, whole,
    )
    if not with_windows:
        return arc, None, None, None, whole
    return arc, lo, hi, hint, whole


@_jit
def _lane_candidates(
    bbox, seg_off, ax, ay, ux, uy, length, i0, i1, order, qx, qy, cap, out_pt, out_lane, out_seg, out_d2, out_tc
):  # noqa: ANN001, PLR0913
    """Nearest segment of every lane to the t0 points near its box (``frenet._match_start_lanes``' loop).

    Lane by lane, the points ``order[i0[i]:i1[i]]`` (x within the box ± cap) whose y is within the box ± cap,
    each searched densely over the lane's segments with :func:`_nearest_on_polyline`'s arithmetic (clipped at
    both ends, first among equals). Returns the number of (point, lane) rows written, in lane-major order."""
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
            bj, best, btc = _nearest_segment(x, y, ax, ay, ux, uy, length, s0, s1)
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

    Returns:
        point index, lane index, global segment index, squared distance and clipped along-segment coordinate
        of each pair, lane by lane (points by x within a lane).
    """
    f64 = np.float64
    i0 = np.searchsorted(xs, bbox[:, 0] - cap, side="left").astype(np.int64)
    i1 = np.searchsorted(xs, bbox[:, 2] + cap, side="left").astype(np.int64)
    cap_rows = int(np.maximum(i1 - i0, 0).sum())
    out_pt = np.empty(cap_rows, np.int64)
    out_lane = np.empty(cap_rows, np.int64)
    out_seg = np.empty(cap_rows, np.int64)
    out_d2 = np.empty(cap_rows, f64)
    out_tc = np.empty(cap_rows, f64)
    n = _lane_candidates(
        np.ascontiguousarray(bbox, f64), np.ascontiguousarray(seg_off, np.int64),
        np.ascontiguousarray(seg_a[:, 0]), np.ascontiguousarray(seg_a[:, 1]),
        np.ascontiguousarray(seg_u[:, 0]), np.ascontiguousarray(seg_u[:, 1]), np.ascontiguousarray(seg_len, f64),
        i0, i1, np.ascontiguousarray(order, np.int64),
        np.ascontiguousarray(start_xy[:, 0], f64), np.ascontiguousarray(start_xy[:, 1], f64), float(cap),
        out_pt, out_lane, out_seg, out_d2, out_tc,
    )
    return out_pt[:n], out_lane[:n], out_seg[:n], out_d2[:n], out_tc[:n]
