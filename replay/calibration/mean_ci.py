"""Exact confidence intervals for the mean of n values in [0, 1]: the held-out coverage over few test units.

A cell's held-out ``coverage`` is the mean over its test units of one value per unit in [0, 1]: 0 or 1 under
``Coverage.AGENT`` (is every prediction of the unit covered), a fraction under ``Coverage.INSTANCE``. With units
exchangeable (drawn independently from the fleet's or the log's units), these values are i.i.d. given the
calibration, with the mean the interval is about. A percentile bootstrap of few units is not a 95 % interval
(every one of 3 test units covered gives [1, 1]); the intervals here hold at their level for every n >= 1 and
every distribution of the values, with no asymptotics:

- :func:`clopper_pearson`: for 0/1 values (``AGENT``), the exact binomial interval (Clopper & Pearson 1934).
- :func:`betting_interval`: for values in [0, 1] (``INSTANCE``), the hedged-capital betting interval of
  Waudby-Smith & Ramdas (JRSS-B 2024, "Estimating means of bounded random variables by betting", Section 4,
  the predictable plug-in bets for a fixed n). For every candidate mean m it bets on the values in their order,
  up and down; under the true m the capital is a nonnegative martingale that starts at 1, so by Ville's
  inequality it reaches 1/alpha with probability at most alpha, and the interval is the m whose capital never
  does. It adapts to the values' spread (narrow when they agree), which a Bernoulli-worst-case bound does not.

Both are conservative (coverage at least the level); the betting one is computed on a grid of m refined to
1 / 128^4 (6e-9) and widened to the grid point outside, so the grid only ever widens it.
"""

from __future__ import annotations

import math

import numpy as np

from replay.typing import NDArrayFloat

#: truncation of the bets, c in Waudby-Smith & Ramdas (they suggest 1/2 or 3/4; 1/2 is their default)
BET_TRUNCATION = 0.5
#: grid points of each stage of the betting interval: a grid over [0, 1], then STAGES refinements of each edge
GRID = 129
STAGES = 3
#: elements of one (n, grid) block of capitals
_BLOCK_ELEMENTS = 1 << 22


def clopper_pearson(k: int, n: int, level: float = 0.95) -> tuple[float, float]:
    """The exact (Clopper-Pearson) interval for a binomial proportion: ``k`` successes in ``n`` trials.

    Examples:
        >>> lo, hi = clopper_pearson(3, 3)
        >>> round(lo, 4), hi  # 0.025 ** (1 / 3): the p at which 3 of 3 has probability 2.5 %
        (0.2924, 1.0)
    """
    if n < 1 or not 0 <= k <= n:
        raise ValueError(f"clopper_pearson needs 0 <= k <= n and n >= 1, got k={k}, n={n}")
    a = (1.0 - level) / 2
    from scipy import stats  # here: the main job starts without scipy (tests/test_layout.py)

    lo = 0.0 if k == 0 else float(stats.beta.ppf(a, k, n - k + 1))
    hi = 1.0 if k == n else float(stats.beta.ppf(1 - a, k + 1, n - k))
    return lo, hi


def _bets(x: NDArrayFloat, level: float) -> NDArrayFloat:
    """(n,) the predictable plug-in bets lambda_t = sqrt(2 log(2 / alpha) / (n sigma^2_{t-1})), before truncation.

    mu_t = (1/2 + sum_{i<=t} x_i) / (t + 1) and sigma^2_t = (1/4 + sum_{i<=t} (x_i - mu_i)^2) / (t + 1), with
    mu_0 = 1/2 and sigma^2_0 = 1/4 (their priors), so the t-th bet uses only x_1 .. x_{t-1}.
    """
    n = x.size
    t = np.arange(1, n + 1)
    mu = (0.5 + np.cumsum(x)) / (t + 1)
    var = (0.25 + np.cumsum((x - mu) ** 2)) / (t + 1)
    var_prev = np.r_[0.25, var[:-1]]
    return np.sqrt(2.0 * math.log(2.0 / (1.0 - level)) / (n * var_prev))


def _rejected(x: NDArrayFloat, lam: NDArrayFloat, m: NDArrayFloat, level: float) -> np.ndarray:
    """(G,) whether each candidate mean ``m`` is rejected: the hedged capital reaches 1/alpha at some t <= n."""
    out = np.empty(m.size, dtype=bool)
    threshold = math.log(1.0 / (1.0 - level))
    step = max(1, _BLOCK_ELEMENTS // max(1, x.size))
    dev = x[:, None]
    for lo in range(0, m.size, step):
        mm = m[None, lo : lo + step]
        with np.errstate(divide="ignore"):
            up = np.minimum(lam[:, None], BET_TRUNCATION / mm)  # c / m keeps 1 + up (x - m) >= 1 - c > 0
            down = np.minimum(lam[:, None], BET_TRUNCATION / (1.0 - mm))
        log_up = np.cumsum(np.log1p(up * (dev - mm)), axis=0)
        log_down = np.cumsum(np.log1p(-down * (dev - mm)), axis=0)
        # theta = 1/2: max(theta K+, (1 - theta) K-) <= the martingale theta K+ + (1 - theta) K-
        hedged = np.maximum(log_up, log_down) + math.log(0.5)
        out[lo : lo + step] = (hedged >= threshold).any(axis=0)
    return out


def betting_interval(values: NDArrayFloat, level: float = 0.95) -> tuple[float, float]:
    """The hedged-capital betting interval (Waudby-Smith & Ramdas) for the mean of ``values`` in [0, 1].

    Args:
        values: (n,) i.i.d. values in [0, 1], in the order they are bet on (any order fixed before seeing them).
        level: the confidence level.

    Returns:
        (lo, hi) with P(lo <= mean <= hi) >= level for every distribution on [0, 1] and every n >= 1.

    Examples:
        >>> lo, hi = betting_interval(np.ones(3))
        >>> round(lo, 4), hi  # all 1: every bet is c / m, and 1/2 (1 + c (1 - m) / m)^3 = 20 at m = 1 / (2 40^(1/3) - 1)
        (0.1712, 1.0)
    """
    x = np.asarray(values, dtype=np.float64).reshape(-1)
    if x.size == 0 or not np.all((x >= 0) & (x <= 1)):
        raise ValueError(f"betting_interval needs at least one value, all in [0, 1], got {x.size} values")
    lam = _bets(x, level)
    coarse = np.linspace(0.0, 1.0, GRID)
    keep = np.flatnonzero(~_rejected(x, lam, coarse, level))
    if keep.size == 0:  # every m rejected (probability <= 1 - level): the interval degenerates to the mean
        mean = float(x.mean())
        return mean, mean
    lo = 0.0 if keep[0] == 0 else _edge(x, lam, coarse[keep[0] - 1], coarse[keep[0]], level)
    hi = 1.0 if keep[-1] == GRID - 1 else _edge(x, lam, coarse[keep[-1] + 1], coarse[keep[-1]], level)
    return lo, hi


def _edge(x: NDArrayFloat, lam: NDArrayFloat, out: float, inside: float, level: float) -> float:
    """The edge of the interval between a rejected ``out`` and an accepted ``inside``, refined ``STAGES`` times
    on grids of ``GRID`` points; the last rejected point on the outside (so the grid only widens the interval)."""
    for _ in range(STAGES):
        fine = np.linspace(out, inside, GRID)
        first = int(np.flatnonzero(~_rejected(x, lam, fine, level))[0])  # fine[-1] = inside is accepted
        out, inside = float(fine[first - 1]), float(fine[first])
    return out
