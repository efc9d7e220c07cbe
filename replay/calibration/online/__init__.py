"""The online calibrator: adaptive conformal prediction per scenario class and alpha, in log time, with delayed
feedback and no look-ahead (issue 24; ``docs/online.md``).

The offline split calibration holds while the test data look like the calibration data. Online, the radii are
updated as outcomes arrive: a prediction made at t0 is scored only when its last step is observed, and the
radii in force at any time depend on no outcome after it.

Modules:
    ``config``: :class:`OnlineConfig` and :class:`OnlineMethod` (``aci``, ``agaci``, ``pid``).
    ``schedule``: outcome times and the time order of creations and arrivals.
    ``basis``: the score bases (per-step copula CDFs and the joint score's calibration; a saved calibration's
        knots), which map levels to radii and instances to the levels that cover them.
    ``rules``: the update rules in plain Python, as the papers state them (the reference).
    ``_kernels``: the same rules compiled (numba), and :func:`run_rule`.
    ``calibrator``: :func:`calibrate_online`, the refresh rule and one :class:`ClassTrack` per class.
    ``measures``: long-run and worst-window coverage, series, areas, and the long-run bounds.
"""

from replay.calibration.online._kernels import run_rule
from replay.calibration.online.basis import CopulaBasis, KnotBasis, covered_at
from replay.calibration.online.calibrator import LABELS, ClassTrack, OnlineCalibration, calibrate_online
from replay.calibration.online.config import AGACI_GAMMAS, OnlineConfig, OnlineMethod
from replay.calibration.online.measures import (
    WindowCoverage, aci_bound, box_areas, coverage_series, pid_bound, worst_window,
)
from replay.calibration.online.schedule import arrival_times_ns, event_order, max_pending

__all__ = [
    "AGACI_GAMMAS",
    "LABELS",
    "ClassTrack",
    "CopulaBasis",
    "KnotBasis",
    "OnlineCalibration",
    "OnlineConfig",
    "OnlineMethod",
    "WindowCoverage",
    "aci_bound",
    "arrival_times_ns",
    "box_areas",
    "calibrate_online",
    "covered_at",
    "coverage_series",
    "event_order",
    "max_pending",
    "pid_bound",
    "run_rule",
    "worst_window",
]
