"""The delayed-feedback schedule: every instance is created at its t0 and its outcome arrives when its last
step is observed; the rules see the events in time order, never an outcome before its arrival.

An instance made at t0 with T steps of ``step_s`` (step j at ``t0 + (j - 1 + first_step) step_s``) is complete
when its last step is observed, at ``t0 + (T - 1 + first_step) step_s``: its outcome (covered or not) is known
then and not before. Events are sorted once, by (time, kind, index): at one instant the outcomes that arrive
are processed before the predictions made then, so a prediction made at t uses every outcome known at t and
none after (an outcome whose last step is at t is observed at t).
"""

from __future__ import annotations

import numpy as np

from replay.typing import NDArrayInt

ARRIVAL = 0
"""Event kind: an outcome arrives (the rule updates)."""
CREATION = 1
"""Event kind: a prediction is made (the rule's current level is recorded for it)."""


def arrival_times_ns(t0_ns: NDArrayInt, n_steps: int, step_s: float, first_step: int = 1) -> NDArrayInt:
    """(N,) int64 time at which each instance's outcome is complete: its last step's time.

    Examples:
        >>> arrival_times_ns(np.array([0, 500_000_000]), 80, 0.1).tolist()
        [8000000000, 8500000000]
    """
    last = int(round((n_steps - 1 + first_step) * step_s * 1e9))
    return np.asarray(t0_ns, dtype=np.int64) + last


def event_order(t0_ns: NDArrayInt, arrival_ns: NDArrayInt) -> tuple[np.ndarray, NDArrayInt]:
    """Every creation and arrival of ``n`` instances, in time order: (kind (2n,) int8, instance (2n,) int64).

    Ties: arrivals before creations at one time; then by instance index.

    Raises:
        ValueError: an arrival before its own creation.

    Examples:
        >>> kind, idx = event_order(np.array([0, 10]), np.array([10, 20]))
        >>> kind.tolist(), idx.tolist()  # instance 0 arrives at 10, before instance 1 is made at 10
        ([1, 0, 1, 0], [0, 0, 1, 1])
    """
    t0 = np.asarray(t0_ns, dtype=np.int64)
    arr = np.asarray(arrival_ns, dtype=np.int64)
    if t0.shape != arr.shape or t0.ndim != 1:
        raise ValueError(f"t0 {t0.shape} and arrival {arr.shape} must be equal 1-D shapes")
    if (arr <= t0).any():
        raise ValueError("an outcome arrives at or before its prediction is made")
    n = t0.size
    times = np.concatenate([t0, arr])
    kind = np.concatenate([np.full(n, CREATION, np.int8), np.full(n, ARRIVAL, np.int8)])
    index = np.concatenate([np.arange(n), np.arange(n)])
    order = np.lexsort((index, kind, times))
    return kind[order], index[order].astype(np.int64)


def max_pending(kind: np.ndarray) -> int:
    """The largest number of instances made and not yet arrived at any moment (at least 1 with one event):
    the delay's term ``P`` in the long-run bounds (``replay.calibration.online.measures``).

    Examples:
        >>> max_pending(np.array([1, 1, 0, 1, 0, 0]))
        2
    """
    k = np.asarray(kind)
    if k.size == 0:
        return 0
    running = np.cumsum(np.where(k == CREATION, 1, -1))
    return int(running.max())
