"""The blueprint embedded in ``<stem>.rrd``: which views the Rerun viewer opens, and what each one shows.

Layout (left to right)::

    ┌──────────────────────────────┬─────────────────────────────┐
    │                              │ running joint coverage      │
    │  bird's-eye view             │ mean half-widths s, d       │
    │  map, agents, ego, modes     │ scenario (state timeline)   │
    │  green → red, bands,         ├─────────────────────────────┤
    │  critical points, truth;     │ tabs: risk vs horizon and   │
    │  uncalibrated: grey dashed,  │ reliability figures per     │
    │  labelled with the reason    │ predictor (open on the      │
    │                              │ first), calibration tables, │
    │                              │ then the horizon time series│
    └──────────────────────────────┴─────────────────────────────┘

The time panel opens on the ``mcap_time`` timeline. The horizon tabs open on the first predictor's risk
figure: the static figures of :mod:`replay.export.rerun.figures` show the horizon curves on any timeline. The
time-series tabs after the calibration tables plot the same curves against the ``horizon`` timeline, for
reading exact values: Rerun's time-series views plot against the time panel's timeline only, so they fill in
when ``horizon`` is selected there, and their titles say so.
"""

from __future__ import annotations

import inspect
from collections.abc import Sequence

import rerun.blueprint as rrb

from replay.export.rerun.figures import reliability_bounds, risk_bounds
from replay.export.rerun.paths import Bounds2D, entity

__all__ = ["Bounds2D", "build_blueprint", "entity", "figure_view", "time_panel"]



def time_panel(timeline: str) -> rrb.TimePanel:
    """The collapsed time panel on ``timeline``, paused where the SDK still has a play state (rerun-sdk 0.47
    removed ``play_state`` from the blueprint's time panel; the viewer then decides)."""
    kw = {"play_state": "paused"} if "play_state" in inspect.signature(rrb.TimePanel.__init__).parameters else {}
    return rrb.TimePanel(timeline=timeline, state="collapsed", **kw)


def figure_view(name: str, origin: str, bounds: Bounds2D) -> rrb.Spatial2DView:
    """A 2D view of one static figure (:mod:`replay.export.rerun.figures`), framed on its extent."""
    x0, x1, y0, y1 = bounds
    return rrb.Spatial2DView(name=name, origin=origin, background=[18, 20, 24, 255],
                             visual_bounds=rrb.VisualBounds2D(x_range=(x0, x1), y_range=(y0, y1)))


def build_blueprint(
    predictors: Sequence[str],
    scenario_labels: Sequence[str],
    bounds_m: Bounds2D | None,
    mcap_timeline: str = "mcap_time",
    extra_tabs: Sequence[rrb.Container | rrb.View] = (),
) -> rrb.Blueprint:
    """The default blueprint for a recording of ``predictors``.

    Args:
        predictors: predictor keys (``name@version``), in the order their tabs appear.
        scenario_labels: scenario labels with horizon analysis (the four classes and ``all``).
        bounds_m: initial extent of the bird's-eye view (the lane map's bounding box), or None to let the
            viewer fit the data.
        mcap_timeline: the name of the log-time timeline that the time panel opens on.
        extra_tabs: more tabs after the horizon analysis (the online calibrator's, ``replay.export.rerun.online``).

    Returns:
        The blueprint; send it with ``RecordingStream.send_blueprint``.
    """
    # Time-series views show the whole drive (Rerun's default is a window around the time cursor).
    whole = rrb.TimeAxis(view_range=rrb.TimeRange(start=rrb.TimeRangeBoundary.infinite(), end=rrb.TimeRangeBoundary.infinite()))
    bev_kwargs = {}
    if bounds_m is not None:
        x0, x1, y0, y1 = bounds_m
        bev_kwargs["visual_bounds"] = rrb.VisualBounds2D(x_range=(x0, x1), y_range=(y0, y1))
    bev = rrb.Spatial2DView(
        name="Bird's-eye view",
        origin="/",
        contents=["+ /map/**", "+ /agents/**", "+ /predictions/**"],
        background=[18, 20, 24, 255],
        **bev_kwargs,
    )
    coverage = rrb.TimeSeriesView(
        name="Running joint coverage (held-out)",
        origin="/metrics",
        contents=[f"+ {entity('metrics', p, 'running_coverage')}" for p in predictors]
        + [f"+ {entity('metrics', p, 'target_coverage')}" for p in predictors],
        axis_x=whole,
        axis_y=rrb.ScalarAxis(range=(0.0, 1.05)),
        plot_legend=rrb.PlotLegend(corner=rrb.Corner2D.RightBottom),
    )
    widths = rrb.TimeSeriesView(
        name="Mean half-widths q (m)",
        origin="/metrics",
        contents=[f"+ {entity('metrics', p, w)}" for p in predictors for w in ("mean_width_s", "mean_width_d")],
        axis_x=whole,
        plot_legend=rrb.PlotLegend(corner=rrb.Corner2D.LeftTop),
    )
    scenario = rrb.StateTimelineView(name="Scenario classes present", origin="/scenario", time_view=whole)
    tabs: list[rrb.View] = [figure_view(f"Risk vs horizon · {p}", entity("figures", p, "risk"), risk_bounds()) for p in predictors]
    tabs += [figure_view(f"Reliability vs horizon · {p}", entity("figures", p, "reliability"), reliability_bounds())
             for p in predictors]
    tabs += [rrb.TextDocumentView(name=f"Calibration · {p}", origin=entity("calibration", p)) for p in predictors]
    for p in predictors:
        tabs.append(
            rrb.TimeSeriesView(
                name=f"Risk vs horizon · {p} (timeline: horizon)",
                origin=entity("analysis", p),
                contents=[f"+ {entity('analysis', p, s, 'risk')}" for s in scenario_labels]
                + [f"+ {entity('analysis', p, 'risk_threshold')}"],
                axis_x=whole,
                axis_y=rrb.ScalarAxis(range=(0.0, 1.05)),
            )
        )
        for s in scenario_labels:
            tabs.append(
                rrb.TimeSeriesView(
                    name=f"{s} · {p}: MAE, q, fit (timeline: horizon)",
                    origin=entity("analysis", p, s),
                    contents=[f"+ {entity('analysis', p, s, n)}" for n in ("mae_s", "mae_d", "q_s", "q_d", "fit_s", "fit_d")],
                    axis_x=whole,
                )
            )
    tabs.extend(extra_tabs)
    right = rrb.Vertical(
        rrb.Vertical(coverage, widths, scenario, row_shares=[1.0, 1.0, 1.1]),
        rrb.Tabs(*tabs, name="Horizon analysis", active_tab=0) if tabs else rrb.TextDocumentView(name="no predictor"),
        row_shares=[2.2, 1.0],
    )
    return rrb.Blueprint(
        rrb.Horizontal(bev, right, column_shares=[3.0, 2.0]),
        time_panel(mcap_timeline),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
    )
