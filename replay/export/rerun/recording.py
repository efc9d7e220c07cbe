"""Write ``<stem>.rrd``: one explicit recording stream, saved to a temporary file and renamed, with a
recording id derived from the input and every config that shapes the output."""

from __future__ import annotations

import hashlib
import json
import time
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

import rerun as rr

from replay.config import to_jsonable
from replay.errors import ConfigError
from replay.export.frames import display_alpha
from replay.export.rerun.analysis import _log_analysis, horizon_series
from replay.export.rerun.blueprint import build_blueprint
from replay.export.rerun.calibration import _log_calibration
from replay.export.rerun.config import APPLICATION_ID, MCAP_TIMELINE, RrdConfig
from replay.export.rerun.figures import _log_figures
from replay.export.rerun.lane_map import _log_map, map_bounds
from replay.export.rerun.metrics import _log_metrics
from replay.export.rerun.online import _log_online, online_tabs
from replay.export.rerun.predictions import _log_predictions
from replay.export.rerun.tracks import _log_tracks
from replay.io.atomic import atomic_path
from replay.io.store.aligned import read_meta
from replay.pipeline import RunResult
from replay.pipeline.evaluate import ALL_LABELS


def recording_id(input_path: Path, result: RunResult, cfg: RrdConfig, alpha: float | None = None) -> str:
    """Deterministic recording id: a UUID from the input's name and size and every config that shapes it.

    Args:
        input_path: the MCAP log.
        result: its run (its calibration and risk configs and predictor keys enter the id).
        cfg: the recording's config.
        alpha: the resolved display alpha (defaults to ``cfg.alpha``).

    Returns:
        A UUID string; the same input and config always give the same one.
    """
    p = Path(input_path)
    key = {
        "input": p.name,
        "size": p.stat().st_size if p.exists() else None,
        "rrd": to_jsonable(cfg),
        "alpha": alpha if alpha is not None else cfg.alpha,
        "calibration": to_jsonable(result.calibration_cfg),
        "risk": to_jsonable(result.risk_cfg),
        "predictors": sorted(result.evaluations),
        "online": {k: to_jsonable(e.online.config) for k, e in sorted(result.evaluations.items()) if e.online is not None},
    }
    digest = hashlib.sha256(json.dumps(key, sort_keys=True, default=str).encode()).digest()
    return str(uuid.UUID(bytes=digest[:16], version=4))


def _resolve_alpha(result: RunResult, cfg: RrdConfig) -> float:
    alphas = sorted({a for e in result.evaluations.values() for a in e.calibration.alphas})
    alpha = float(cfg.alpha) if cfg.alpha is not None else display_alpha(tuple(alphas)) if alphas else 0.1
    for key, e in result.evaluations.items():
        if alpha not in e.calibration.alphas:
            raise ConfigError(
                f"rerun recording: display alpha {alpha:g} is not calibrated for predictor {key} "
                f"(alphas {list(e.calibration.alphas)}); pass one of those with --display-alpha"
            )
    return alpha


def write_rrd(
    input_path: Path,
    result: RunResult,
    out_path: Path,
    cfg: RrdConfig,
    progress: Callable[[int], None] | None = None,
) -> dict[str, Any]:
    """Write the Rerun recording of one run, atomically (temporary file, then rename).

    Args:
        input_path: the MCAP log (never overwritten; it names the recording and seeds its id).
        result: the run of ``input_path`` (its aligned tables must still exist).
        out_path: the ``.rrd`` to write.
        cfg: what to draw, and how much of it (see :class:`RrdConfig`).
        progress: called with the number of instances processed, for a progress bar.

    Returns:
        Statistics: ``path``, ``recording_id``, ``alpha``, ``bytes``, ``seconds``, ``lanes``, track counts,
        and per predictor the frames and instances in the log and logged, and the strips and points sent.

    Raises:
        ConfigError: the display alpha is not calibrated.
        InputError: ``out_path`` is the input.

    Examples:
        >>> from replay.export.rerun import RrdConfig, write_rrd  # doctest: +SKIP
        >>> stats = write_rrd(log, result, out / "drive.rrd", RrdConfig(frame_stride=2))  # doctest: +SKIP
    """
    start = time.perf_counter()
    input_path, out_path = Path(input_path), Path(out_path)
    alpha = _resolve_alpha(result, cfg)
    rec_id = recording_id(input_path, result, cfg, alpha)
    contents = result.alignment.contents
    predictors = sorted(result.alignment.stores)
    stats: dict[str, Any] = {"path": str(out_path), "recording_id": rec_id, "alpha": alpha, "predictors": {}}
    with atomic_path(out_path, protect=(input_path,)) as tmp:
        stream = rr.RecordingStream(APPLICATION_ID, recording_id=rec_id)
        try:
            stream.save(tmp)
            stream.set_log_time_enabled(False)
            stream.set_log_tick_enabled(False)
            stream.send_recording_name(input_path.name)
            online = {k: e.online.config.label for k, e in result.evaluations.items() if e.online is not None}
            stream.send_blueprint(
                build_blueprint(predictors, ALL_LABELS, map_bounds(contents.lane_map, contents.track_source.overview(), cfg.y_up), MCAP_TIMELINE,
                                extra_tabs=online_tabs(predictors, online)),
                make_active=True,
                make_default=True,
            )
            stats["lanes"] = _log_map(stream, contents.lane_map, cfg.y_up)
            stats.update(_log_tracks(stream, contents.track_source, cfg))
            for palette, key in enumerate(predictors):
                store = result.alignment.stores[key]
                evaluation = result.evaluations[key]
                pstats, sums = _log_predictions(stream, key, store, evaluation, alpha, cfg, progress)
                pstats.update(_log_metrics(stream, key, sums, alpha, palette, evaluation))
                _log_calibration(stream, key, evaluation, alpha, result.calibration_cfg.delta)
                series = horizon_series(evaluation, alpha, read_meta(store).first_step)
                pstats["analysis_points"] = _log_analysis(stream, key, series)
                pstats["figure_curves"] = _log_figures(stream, key, series)
                if evaluation.online is not None:
                    pstats.update(_log_online(stream, key, evaluation.online, alpha, evaluation.step_s))
                stats["predictors"][key] = pstats
            stream.flush()
        finally:
            stream.disconnect()
    stats["bytes"] = out_path.stat().st_size
    stats["seconds"] = round(time.perf_counter() - start, 3)
    return stats
