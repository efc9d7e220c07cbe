"""The agent boxes and the ego at the selected track times, labelled with the agent ids."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import rerun as rr

from replay.export.rerun.columns import _static_style, _time_column, _view_xy
from replay.export.rerun.config import RrdConfig
from replay.export.rerun.selection import select_frames
from replay.export.rerun.style import CATEGORY_COLORS, EGO, OTHER_AGENT, R_BOX, Z_AGENT, packed
from replay.io.track_source import TrackSource
from replay.typing import NDArrayFloat

TRACK_TIMES_PER_SEND = 2048
"""Selected track times whose boxes go to the recording in one ``send_columns`` (memory: one such set)."""


def _short_labels(ids: np.ndarray, width: int = 8) -> np.ndarray:
    """Box labels: ids longer than ``width + 4`` (32-hex UUIDs of ROS logs) cut to their first ``width`` characters
    and an ellipsis, unless that would make two agents' labels equal."""
    ids = ids.astype(str)
    short = np.array([i if len(i) <= width + 4 else i[:width] + "…" for i in ids.tolist()], dtype=object).astype(str)
    return short if np.unique(short).size == np.unique(ids).size else ids


def _aabb_half_sizes(size_m: NDArrayFloat, heading_rad: NDArrayFloat) -> NDArrayFloat:
    """Half sizes of the axis-aligned box that contains each rotated footprint (Boxes2D cannot rotate)."""
    c, s = np.abs(np.cos(heading_rad)), np.abs(np.sin(heading_rad))
    length, width = size_m[:, 0], size_m[:, 1]
    return np.stack([length * c + width * s, length * s + width * c], axis=1) / 2.0


def _log_tracks(stream: rr.RecordingStream, source: TrackSource, cfg: RrdConfig) -> dict[str, int]:
    """Agent boxes (labels = ids) and the ego, at the selected track times, one row per time.

    The rows are read from ``source`` :data:`TRACK_TIMES_PER_SEND` selected times at a time (:meth:`TrackSource.at_times`),
    so neither the whole tracks nor a long drive's box columns are ever built.
    """
    ov = source.overview()
    times = select_frames(ov.times_ns, cfg.track_stride, cfg.max_track_frames)
    stats = {"track_times_total": int(ov.times_ns.size), "track_times_logged": int(times.size), "boxes": 0}
    if times.size == 0:
        return stats
    shown = np.ones(ov.num_agents, dtype=bool) if cfg.agents is None else np.isin(ov.agent_ids, np.array(cfg.agents, dtype=str))
    size = np.where(np.isfinite(ov.size_m) & (ov.size_m > 0), ov.size_m, [4.5, 1.8])
    category_color = packed(np.array([CATEGORY_COLORS.get(str(c).lower(), OTHER_AGENT) for c in ov.category], dtype=np.uint8).reshape(-1, 4))
    # One Arrow string per agent, taken per box (no per-box string conversion).
    labels = pa.array(_short_labels(ov.agent_ids).tolist(), type=pa.utf8())
    paths = (("agents", False), ("agents/ego", True))
    # A path gets a row at every selected time once it has a box anywhere (a box must not linger after its agent
    # left); the batches before its first box are sent when that box comes, and a path without boxes gets none.
    waiting: dict[str, list[tuple[int, int]]] = {p: [] for p, _ in paths}
    drawn = dict.fromkeys(waiting, False)
    empty = {ego: _box_columns(np.zeros((0, 2)), np.zeros(0), np.zeros(0, np.int64), size, labels, category_color, ego, cfg)
             for _, ego in paths}
    for c0 in range(0, times.size, TRACK_TIMES_PER_SEND):
        c1 = min(c0 + TRACK_TIMES_PER_SEND, times.size)
        part_times = times[c0:c1]
        tracks = source.at_times(part_times)
        pos = np.searchsorted(part_times, tracks.t_ns)
        on_time = (pos < part_times.size) & (part_times[np.minimum(pos, part_times.size - 1)] == tracks.t_ns)
        ego_row = ov.is_ego[tracks.agent_index]
        for (path, ego), rows_mask in zip(paths, (on_time & ~ego_row & shown[tracks.agent_index], on_time & ego_row)):
            rows = np.flatnonzero(rows_mask)
            if rows.size == 0 and not drawn[path]:
                waiting[path].append((c0, c1))
                continue
            if not drawn[path]:
                drawn[path] = True
                for w0, w1 in waiting.pop(path):
                    stream.send_columns(path, indexes=[_time_column(times[w0:w1])], columns=empty[ego].partition(np.zeros(w1 - w0, np.int64)))
                _static_style(stream, path, rr.Boxes2D.from_fields(radii=[R_BOX], draw_order=[Z_AGENT]))
            rows = rows[np.lexsort((tracks.agent_index[rows], tracks.t_ns[rows]))]
            per_time = np.bincount(pos[rows], minlength=part_times.size)
            cols = _box_columns(tracks.xy_m[rows], tracks.heading_rad[rows], tracks.agent_index[rows], size, labels, category_color, ego, cfg)
            stream.send_columns(path, indexes=[_time_column(part_times)], columns=cols.partition(per_time))
            stats["boxes"] += int(rows.size)
    return stats


def _box_columns(xy: NDArrayFloat, heading: NDArrayFloat, a: np.ndarray, size: NDArrayFloat, labels: pa.Array,
                 category_color: np.ndarray, ego: bool, cfg: RrdConfig):  # noqa: ANN202
    """The Boxes2D columns of boxes of agents ``a`` at ``xy`` with ``heading``."""
    return rr.Boxes2D.columns(
        centers=_view_xy(xy, cfg.y_up),
        half_sizes=_aabb_half_sizes(size[a], heading).astype(np.float32),
        labels=labels.take(pa.array(a, type=pa.int64())),
        colors=np.full(a.size, packed(EGO)[0]) if ego else category_color[a],
    )
