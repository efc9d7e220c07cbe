"""``audit.rrd``: the two releases of an audit side by side, on the same ``mcap_time`` timeline.

Built from the pieces of the drive's recording (``lane_map``, ``tracks``, ``predictions``, ``metrics``,
``analysis``), logged once per release under its own entity prefix (``predictions/<release>``,
``metrics/<release>``, ``analysis/<release>``), with a blueprint of two bird's-eye views next to each
other (each shows the map, the agents and one release; their time cursor is shared), the running
coverage and mean half-widths of both releases in one plot each, the horizon analysis per release, and
the audit's Markdown table as a text view.

The recording shows the first drive of the audit (the first log, or the first pair of logs); the
calibration drawn is the audit's (one split for both releases), at the display alpha (0.1 when audited).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from replay.calibration.splits import Split
from replay.export.audit_md import render_markdown
from replay.export.frames import display_alpha
from replay.export.rerun.analysis import _log_analysis, horizon_series
from replay.export.rerun.blueprint import figure_view, time_panel
from replay.export.rerun.figures import _log_figures, risk_bounds
from replay.export.rerun.config import APPLICATION_ID, MCAP_TIMELINE, RrdConfig
from replay.export.rerun.lane_map import _log_map, map_bounds
from replay.export.rerun.paths import entity
from replay.export.rerun.metrics import _log_metrics
from replay.export.rerun.predictions import _log_predictions
from replay.export.rerun.tracks import _log_tracks
from replay.io.atomic import atomic_path
from replay.io.store.aligned import read_meta
from replay.pipeline.evaluate import ALL_LABELS, Evaluation

__all__ = ["audit_blueprint", "write_audit_rrd"]


def audit_blueprint(labels: tuple[str, str], bounds_m: tuple[float, float, float, float] | None) -> rrb.Blueprint:
    """Two bird's-eye views side by side (baseline left, candidate right) over shared plots.

    Args:
        labels: the baseline's and the candidate's labels (entity names).
        bounds_m: initial extent of both views (the lane map's box in view coordinates), or None.
    """
    whole = rrb.TimeAxis(view_range=rrb.TimeRange(start=rrb.TimeRangeBoundary.infinite(), end=rrb.TimeRangeBoundary.infinite()))
    kw = {}
    if bounds_m is not None:
        x0, x1, y0, y1 = bounds_m
        kw["visual_bounds"] = rrb.VisualBounds2D(x_range=(x0, x1), y_range=(y0, y1))
    views = [
        rrb.Spatial2DView(name=f"{role}: {lbl}", origin="/", background=[18, 20, 24, 255],
                          contents=["+ /map/**", "+ /agents/**", f"+ {entity('predictions', lbl)}/**"], **kw)
        for role, lbl in zip(("baseline", "candidate"), labels, strict=True)
    ]
    coverage = rrb.TimeSeriesView(
        name="Running joint coverage (held-out), both releases", origin="/metrics",
        contents=[f"+ {entity('metrics', p, n)}" for p in labels for n in ("running_coverage", "target_coverage")],
        axis_x=whole, axis_y=rrb.ScalarAxis(range=(0.0, 1.05)),
    )
    widths = rrb.TimeSeriesView(
        name="Mean half-widths q (m), both releases", origin="/metrics",
        contents=[f"+ {entity('metrics', p, w)}" for p in labels for w in ("mean_width_s", "mean_width_d")], axis_x=whole,
    )
    tabs: list[rrb.View] = [figure_view(f"Risk vs horizon · {p}", entity("figures", p, "risk"), risk_bounds()) for p in labels]
    tabs += [
        rrb.TimeSeriesView(name=f"Risk vs horizon · {p} (timeline: horizon)", origin=entity("analysis", p),
                           contents=[f"+ {entity('analysis', p, s, 'risk')}" for s in ALL_LABELS] + [f"+ {entity('analysis', p, 'risk_threshold')}"],
                           axis_x=whole, axis_y=rrb.ScalarAxis(range=(0.0, 1.05)))
        for p in labels
    ]
    table = rrb.TextDocumentView(name="Audit verdicts", origin="/audit/table")
    return rrb.Blueprint(
        rrb.Vertical(
            rrb.Horizontal(*views),
            rrb.Horizontal(rrb.Vertical(coverage, widths), rrb.Tabs(*tabs, table, name="Horizon analysis and verdicts", active_tab=0)),
            row_shares=[3.0, 2.0],
        ),
        time_panel(MCAP_TIMELINE),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
    )


def _store_split(ev: Evaluation, rows: np.ndarray) -> Split:
    """The audit's split in the positions of the first log's complete rows of one release's table."""
    n0 = rows.size

    def remap(idx: np.ndarray) -> np.ndarray:
        return np.sort(rows[idx[idx < n0]]).astype(np.int64)

    return Split(remap(ev.split.d1_idx), remap(ev.split.d2_idx), remap(ev.split.test_idx))


def _recording_id(result: dict[str, Any]) -> str:
    key = {k: result.get(k) for k in ("baseline", "candidate", "logs", "method", "alphas", "split_seed", "boot_seed", "resamples")}
    key.update({k: result[k] for k in ("coverage_target", "guarantee", "delta", "fallback") if k in result})
    digest = hashlib.sha256(json.dumps(key, sort_keys=True, default=str).encode()).digest()
    import uuid

    return str(uuid.UUID(bytes=digest[:16], version=4))


def write_audit_rrd(path: Path, loaded: Any, audit: Any, cfg: RrdConfig | None = None) -> dict[str, Any]:
    """Write ``audit.rrd`` atomically.

    Args:
        path: output path.
        loaded: the audit's inputs (``replay.audit.load_audit_inputs``: alignments, pairing rows).
        audit: the ``replay.audit.AuditResult``.
        cfg: what to draw (the main job's :class:`RrdConfig`; its alpha defaults to the display alpha).

    Returns:
        Counts per release, as :func:`replay.export.rerun.recording.write_rrd` returns them.
    """
    result = audit.result
    labels = (result["baseline"], result["candidate"])
    alphas = tuple(result["alphas"])
    cfg = cfg or RrdConfig()
    alpha = float(cfg.alpha) if cfg.alpha is not None else display_alpha(alphas)
    al_a, al_b = loaded.alignments[0]
    stores = (al_a.stores[loaded.baseline_key], al_b.stores[loaded.candidate_key])
    evs = (
        dataclasses.replace(audit.baseline, split=_store_split(audit.baseline, loaded.paired.rows_baseline[0])),
        dataclasses.replace(audit.candidate, split=_store_split(audit.candidate, loaded.paired.rows_candidate[0])),
    )
    contents = al_a.contents
    stats: dict[str, Any] = {"alpha": alpha, "releases": {}}
    with atomic_path(path, protect=tuple(p for pair in loaded.log_paths for p in pair)) as tmp:
        stream = rr.RecordingStream(APPLICATION_ID, recording_id=_recording_id(result))
        try:
            stream.save(tmp)
            stream.set_log_time_enabled(False)
            stream.set_log_tick_enabled(False)
            stream.send_recording_name(f"audit {labels[1]} vs {labels[0]}")
            stream.send_blueprint(audit_blueprint(labels, map_bounds(contents.lane_map, contents.track_source.overview(), cfg.y_up)),
                                  make_active=True, make_default=True)
            _log_map(stream, contents.lane_map, cfg.y_up)
            _log_tracks(stream, contents.track_source, cfg)
            for palette, (label, store, ev) in enumerate(zip(labels, stores, evs, strict=True)):
                pstats, sums = _log_predictions(stream, label, store, ev, alpha, cfg, None)
                pstats.update(_log_metrics(stream, label, sums, alpha, palette, ev))
                series = horizon_series(ev, alpha, read_meta(store).first_step)
                pstats["analysis_points"] = _log_analysis(stream, label, series)
                pstats["figure_curves"] = _log_figures(stream, label, series)
                stats["releases"][label] = pstats
            stream.log("audit/table", rr.TextDocument(render_markdown(result), media_type=rr.MediaType.MARKDOWN), static=True)
            stream.flush()
        finally:
            stream.disconnect()
    stats["bytes"] = Path(path).stat().st_size
    return stats
