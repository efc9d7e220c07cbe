"""The online calibrator in the recording (``--calibrator online``): per predictor and class, on ``mcap_time``,
the adaptive alpha_t, the radii in force at a few horizons, and the rolling and cumulative coverage against the
target, with a blueprint tab per predictor and class.

Entities (``<p>`` the predictor, ``<c>`` the class or ``all``):

=============================================  ===============================================================
``online/<p>/<c>/alpha_t``                      Scalars at each prediction frame: ``1 - level`` in force (ACI's
                                                alpha_t; for AgACI and PID the alpha whose calibration the level
                                                is), with ``alpha_target`` the display alpha
``online/<p>/<c>/q_s/<h>s``, ``q_d/<h>s``       Scalars at each frame: the radius in force at horizon h seconds
                                                (1 s, 3 s and the last step), metres
``online/<p>/<c>/coverage/cumulative``,         Scalars at each outcome time: the coverage of the outcomes
``rolling``, ``target``                         arrived so far, over the trailing window, and 1 - alpha
=============================================  ===============================================================

Colours: alpha_t and the cumulative coverage in the class's colour (the rolling coverage fainter), the radii in
blues (longitudinal) and oranges (lateral), lighter the nearer the horizon; the targets grey.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from replay.calibration.online import coverage_series
from replay.export.rerun.blueprint import entity
from replay.export.rerun.columns import _Index, _send_scalars, _series_style
from replay.export.rerun.config import MCAP_TIMELINE
from replay.export.rerun.style import SCENARIO_COLORS
from replay.model import POOLED_LABEL, SCENARIO_LABELS

LABELS = (*SCENARIO_LABELS, POOLED_LABEL)
HORIZONS_S = (1.0, 3.0)  # plus the last step
_POOLED_COLOR = (235, 235, 235, 255)
_TARGET = (200, 200, 200, 255)
# radii: longitudinal in blues, lateral in oranges, lighter the nearer the horizon
_RADIUS_COLORS = {"q_s": ((170, 205, 255, 255), (90, 150, 255, 255), (40, 90, 200, 255)),
                  "q_d": ((255, 210, 150, 255), (255, 160, 60, 255), (200, 100, 20, 255))}


def horizon_steps(n_steps: int, step_s: float, first_step: int) -> list[tuple[str, int]]:
    """(name, step index) of the plotted horizons: 1 s, 3 s (where within the horizon) and the last step.

    Examples:
        >>> horizon_steps(80, 0.1, 1)
        [('1s', 9), ('3s', 29), ('8s', 79)]
    """
    out = []
    for h in HORIZONS_S:
        j = int(round(h / step_s)) - first_step  # step j (1-based) is at (j - 1 + first_step) step_s
        if 0 <= j < n_steps - 1:
            out.append((f"{h:g}s", j))
    out.append((f"{(n_steps - 1 + first_step) * step_s:g}s", n_steps - 1))
    return out


def _log_online(stream: rr.RecordingStream, key: str, online, alpha: float, step_s: float) -> dict[str, int]:  # noqa: ANN001
    """Log one predictor's online series; returns the scalar counts sent."""
    cal = online.calibration
    a = cal.alphas.index(float(alpha))
    window_ns = int(round(online.config.window_s * 1e9))
    sent = 0
    for label in LABELS:
        tr = cal.tracks[label]
        if tr.n == 0:
            continue
        color = SCENARIO_COLORS.get(label, _POOLED_COLOR)
        base = ("online", key, label)
        times, first = np.unique(tr.t0_ns, return_index=True)
        idx = _Index(MCAP_TIMELINE, times)
        _series_style(stream, entity(*base, "alpha_t"), f"{label} alpha_t ({online.config.label})", color, 2.0)
        sent += _send_scalars(stream, entity(*base, "alpha_t"), idx, 1.0 - tr.level[a, first])
        _series_style(stream, entity(*base, "alpha_target"), f"alpha = {alpha:g}", _TARGET, 1.0)
        sent += _send_scalars(stream, entity(*base, "alpha_target"), idx, np.full(times.size, float(alpha)))
        q = tr.radii(a, first)
        for h, (name, j) in enumerate(horizon_steps(q.shape[1], step_s, online.first_step)):
            for c, d in enumerate(("q_s", "q_d")):
                path = entity(*base, d, name)
                shade = _RADIUS_COLORS[d][min(h, 2)]
                _series_style(stream, path, f"{label} {d} at {name} (m)", shade, 2.0)
                sent += _send_scalars(stream, path, idx, q[:, j, c])
        t_out, cum, rolling = coverage_series(tr.arrival_ns, tr.covered[a], window_ns)
        out_idx = _Index(MCAP_TIMELINE, t_out)
        faint = (*(int(0.55 * v + 0.45 * 128) for v in color[:3]), 255)
        for name, values, width, col in (("cumulative", cum, 2.5, color), ("rolling", rolling, 1.2, faint)):
            path = entity(*base, "coverage", name)
            win = f" ({online.config.window_s:g} s)" if name == "rolling" else ""
            _series_style(stream, path, f"{label} {name} coverage{win}", col, width)
            sent += _send_scalars(stream, path, out_idx, values)
        _series_style(stream, entity(*base, "coverage", "target"), f"target {1 - alpha:g}", _TARGET, 1.0)
        sent += _send_scalars(stream, entity(*base, "coverage", "target"), out_idx, np.full(t_out.size, 1.0 - alpha))
    return {"online_points": sent}


def online_tabs(predictors: Sequence[str], online_label: dict[str, str]) -> list[rrb.View]:
    """One tab per predictor run online and class: alpha_t, coverage against the target, the radii in force."""
    whole = rrb.TimeAxis(view_range=rrb.TimeRange(start=rrb.TimeRangeBoundary.infinite(), end=rrb.TimeRangeBoundary.infinite()))
    tabs: list[rrb.View] = []
    for p in predictors:
        if p not in online_label:
            continue
        for label in LABELS:
            base = entity("online", p, label)
            tabs.append(rrb.Vertical(
                rrb.TimeSeriesView(name=f"{label} · {p}: adaptive alpha_t ({online_label[p]})", origin=base,
                                   contents=[f"+ {base}/alpha_t", f"+ {base}/alpha_target"], axis_x=whole),
                rrb.TimeSeriesView(name=f"{label} · {p}: coverage, cumulative and rolling", origin=f"{base}/coverage",
                                   contents=[f"+ {base}/coverage/**"], axis_x=whole, axis_y=rrb.ScalarAxis(range=(0.0, 1.05))),
                rrb.TimeSeriesView(name=f"{label} · {p}: radii in force (m)", origin=base,
                                   contents=[f"+ {base}/q_s/**", f"+ {base}/q_d/**"], axis_x=whole),
                name=f"Online · {label} · {p}",
            ))
    return tabs
