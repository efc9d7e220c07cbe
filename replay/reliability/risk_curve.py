"""The per-step risk of a prediction's half-widths and its critical point.

With ``w_t`` the half-width at step t (metres) in each Frenet direction, the risk per step is
``risk_t = max(1/(1 + c_s·exp(-w_s,t)), 1/(1 + c_d·exp(-w_d,t)))``. The critical step is the number of
steps before risk first exceeds ``r``; the prediction is reliable up to it and unreliable after it.
DESIGN.md defines it as "the first t with risk_t > r" with critical time 0 when step 1 fails; counting
reliable steps (``t_first - 1``, or T if none) satisfies both, and the critical time is that count times
``step_s``.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from replay.reliability.logistic import expit

from replay.errors import CalibrationError, ConfigError
from replay.typing import NDArrayFloat


def risk_direction(w_m: NDArrayFloat, c: float) -> NDArrayFloat:
    """Risk of one direction, ``1/(1 + c·exp(-w))``, per step.

    Computed as ``expit(w - ln c)``, which does not overflow. A NaN width (unknown) counts as risk 1.

    Args:
        w_m: (T,) half-widths in metres; +inf gives risk 1.
        c: risk parameter, > 0 (see :class:`RiskConfig`).

    Returns:
        (T,) risk in [0, 1].
    """
    if not (math.isfinite(c) and c > 0.0):
        raise ConfigError(f"risk: c = {c!r} must be a finite number > 0.")
    w = np.asarray(w_m, dtype=np.float64)
    out = expit(w - math.log(c))
    return np.where(np.isnan(w), 1.0, out)


def risk(w_s_m: NDArrayFloat, w_d_m: NDArrayFloat, c_s: float, c_d: float) -> NDArrayFloat:
    """Combined risk ``max(1/(1 + c_s·e^{-w_s}), 1/(1 + c_d·e^{-w_d}))`` per step.

    Args:
        w_s_m: (T,) longitudinal half-widths, metres.
        w_d_m: (T,) lateral half-widths, metres.
        c_s: longitudinal risk parameter, > 0.
        c_d: lateral risk parameter, > 0.

    Returns:
        (T,) combined risk.

    Examples:
        >>> float(risk(np.array([0.0]), np.array([np.log(4.0)]), 1.0, 1.0)[0])
        0.8
    """
    ws = np.asarray(w_s_m, dtype=np.float64)
    wd = np.asarray(w_d_m, dtype=np.float64)
    if ws.shape != wd.shape or ws.ndim != 1:
        raise CalibrationError(f"risk: w_s_m {ws.shape} and w_d_m {wd.shape} must both be (T,).")
    return np.maximum(risk_direction(ws, c_s), risk_direction(wd, c_d))


def critical_step(risk_t: NDArrayFloat, r: float) -> int:
    """Number of reliable steps: steps before the first one (1-based t) whose risk exceeds r.

    DESIGN.md calls "critical step" the first t with risk_t > r and sets the critical time to 0 when step 1
    already fails; both agree with returning the count of reliable steps, ``t_first - 1``. A NaN risk
    counts as a crossing.

    Args:
        risk_t: (T,) risk per step.
        r: threshold in (0, 1); the comparison is strict.

    Returns:
        An int in [0, T]: 0 if step 1 already fails, T if the risk never exceeds r.

    Examples:
        >>> critical_step(np.array([0.1, 0.5, 0.9, 0.2]), 0.8)
        2
    """
    rt = np.asarray(risk_t, dtype=np.float64)
    if rt.ndim != 1 or rt.size == 0:
        raise CalibrationError(f"critical_step: risk {rt.shape} must be (T,) with T >= 1.")
    exceed = (rt > r) | np.isnan(rt)
    return int(np.argmax(exceed)) if bool(exceed.any()) else int(rt.size)


@dataclasses.dataclass(frozen=True)
class CriticalPoint:
    """Where a prediction stops being reliable.

    Attributes:
        step: number of reliable steps, in [0, T]; steps 1..step are reliable.
        time_s: ``step · step_s``; 0 when step 1 already fails, ``T · step_s`` when no step does.
    """

    step: int
    time_s: float


def critical_point(risk_t: NDArrayFloat, r: float, step_s: float) -> CriticalPoint:
    """Critical step and time of a risk sequence.

    Args:
        risk_t: (T,) risk per step.
        r: threshold in (0, 1).
        step_s: prediction step, seconds.

    Returns:
        The critical point.
    """
    k = critical_step(risk_t, r)
    return CriticalPoint(step=k, time_s=k * float(step_s))
