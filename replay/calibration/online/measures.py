"""What is reported of an online calibration: long-run coverage, the worst rolling window, coverage series,
box areas, and the long-run bounds the rules carry.

Long-run coverage is instance-weighted over the sequence (every scored prediction once, in time order): that is
what the rules' guarantees are about. Windows are taken on outcome time (when coverage becomes known).

**The bounds, with delayed feedback.** Let ``P`` be the most predictions waiting for their outcome at once
(``schedule.max_pending``; 1 without delay) and ``n`` the scored predictions, all arrived at the end.

* ACI (Gibbs & Candes 2021, Prop. 4.1: ``|mean err - alpha| <= (max(alpha_1, 1 - alpha_1) + gamma) /
  (gamma n)``). ``alpha_t`` rises only on a covered outcome, which needs ``alpha < 1`` at its creation, and
  falls only on a miss, which needs ``alpha > 0``; so at most ``P`` such outcomes can arrive once it has crossed
  1 (or 0), and ``alpha_t`` stays in ``[-gamma (1 - alpha) P, 1 + gamma alpha P]``. With ``alpha_1 = alpha``
  and ``sum (alpha - err) = (alpha_{n+1} - alpha_1) / gamma``::

      |mean err - alpha| <= max(1 - alpha + gamma alpha P, alpha + gamma (1 - alpha) P) / (gamma n)

  which for ``P = 1`` is within the paper's bound.
* PID (Angelopoulos et al. 2023, Prop. 1: scores in ``[0, B]``, ``q_1`` in ``[0, B]``: ``|mean err - alpha| <=
  (B + eta) / (eta n)``). Here ``B = 1`` and the level is ``q_1 + eta S + r(S)`` with ``S`` the running
  miscoverage and ``r`` the integrator, which has the sign of ``S``: a miss needs ``S < (1 - q_1) / eta`` at
  its creation and a cover ``S > -q_1 / eta``, so ``S`` stays within ``P`` steps of those, and with ``q_1 = 1 -
  alpha``::

      |mean err - alpha| <= max(alpha, 1 - alpha) (1 + eta P) / (eta n)

  which for ``P = 1`` is within the paper's ``(1 + eta) / (eta n)``, integrator or not.
* AgACI has no long-run guarantee in its paper (nor in Susmann et al. 2024); each of its experts carries
  ACI's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from replay.typing import NDArrayBool, NDArrayFloat, NDArrayInt


def aci_bound(alpha: float, gamma: float, pending: int, n: int) -> float:
    """ACI's bound on ``|mean err - alpha|`` after ``n`` outcomes with at most ``pending`` in flight.

    Examples:
        >>> round(aci_bound(0.1, 0.01, 1, 1000), 4)  # the paper's (0.9 + 0.01) / 10 is 0.091
        0.0901
    """
    if n <= 0:
        return math.inf
    return max(1 - alpha + gamma * alpha * pending, alpha + gamma * (1 - alpha) * pending) / (gamma * n)


def pid_bound(alpha: float, eta: float, pending: int, n: int) -> float:
    """PID's bound on ``|mean err - alpha|`` (scores in [0, 1], ``q_1 = 1 - alpha``).

    Examples:
        >>> round(pid_bound(0.1, 0.01, 1, 1000), 4)  # the paper's (1 + 0.01) / 10 is 0.101
        0.0909
    """
    if n <= 0:
        return math.inf
    return max(alpha, 1 - alpha) * (1 + eta * pending) / (eta * n)


@dataclass(frozen=True)
class WindowCoverage:
    """The worst coverage over rolling windows of outcome time.

    Attributes:
        worst: the smallest coverage of a window holding at least ``min_instances`` (None: no such window).
        start_ns: where that window starts (None with ``worst``).
        n_windows: the windows counted.
    """

    worst: float | None
    start_ns: int | None
    n_windows: int


def worst_window(arrival_ns: NDArrayInt, covered: NDArrayBool, window_ns: int, min_instances: int) -> WindowCoverage:
    """The worst coverage of the windows ``[t_i, t_i + window)`` anchored at every outcome time ``t_i``.

    Examples:
        >>> t = np.arange(10) * 1_000_000_000
        >>> worst_window(t, np.array([1, 1, 1, 0, 0, 1, 1, 1, 1, 1], bool), 3_000_000_000, 3).worst  # 3..5: 1/3
        0.3333333333333333
    """
    order = np.argsort(arrival_ns, kind="stable")
    t = np.asarray(arrival_ns, np.int64)[order]
    c = np.concatenate([[0], np.cumsum(np.asarray(covered, bool)[order])])
    end = np.searchsorted(t, t + int(window_ns), side="left")
    count = end - np.arange(t.size)
    ok = count >= int(min_instances)
    if not ok.any():
        return WindowCoverage(None, None, 0)
    frac = (c[end] - c[np.arange(t.size)]) / np.maximum(count, 1)
    frac = np.where(ok, frac, np.inf)
    i = int(np.argmin(frac))
    return WindowCoverage(float(frac[i]), int(t[i]), int(ok.sum()))


def coverage_series(arrival_ns: NDArrayInt, covered: NDArrayBool, window_ns: int) -> tuple[NDArrayInt, NDArrayFloat, NDArrayFloat]:
    """At every outcome time: the cumulative coverage so far and the coverage over the trailing window.

    Returns:
        (m,) distinct outcome times, (m,) cumulative coverage, (m,) coverage of the outcomes in ``(t - window, t]``.
    """
    order = np.argsort(arrival_ns, kind="stable")
    t = np.asarray(arrival_ns, np.int64)[order]
    c = np.cumsum(np.asarray(covered, bool)[order])
    last = np.flatnonzero(np.r_[t[1:] != t[:-1], True]) if t.size else np.zeros(0, np.int64)
    times = t[last]
    cum = c[last] / (last + 1)
    start = np.searchsorted(t, times - int(window_ns), side="right")
    before = np.where(start > 0, c[np.maximum(start - 1, 0)], 0)
    rolling = (c[last] - before) / (last + 1 - start)
    return times, cum, rolling


def box_areas(radii: NDArrayFloat) -> tuple[float | None, int]:
    """The mean over predictions of the paper's box area (mean over steps of ``4 q_s q_d``) among those with
    finite radii, and how many had infinite radii.

    Args:
        radii: (n, T, 2) the radii in force for each prediction.
    """
    r = np.asarray(radii, np.float64)
    if r.size == 0:
        return None, 0
    finite = np.isfinite(r).all(axis=(1, 2))
    if not finite.any():
        return None, int((~finite).sum())
    area = (4.0 * r[finite, :, 0] * r[finite, :, 1]).mean(axis=1)
    return float(area.mean()), int((~finite).sum())
