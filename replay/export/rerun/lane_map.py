"""The lane map: static centerlines drawn as wide as the lane, coloured by flag, their borders, and the
bounds of the bird's-eye view."""

from __future__ import annotations

import numpy as np
import rerun as rr

from replay.export.rerun.paths import Bounds2D
from replay.export.rerun.columns import _strips
from replay.export.rerun.style import (
    LANE_EDGE,
    LANE_INTERSECTION,
    LANE_NORMAL,
    LANE_ROUNDABOUT,
    R_EDGE,
    Z_EDGE,
    Z_LANE,
    _rgba,
)
from replay.model import LaneMap, TrackOverview
from replay.typing import NDArrayFloat, NDArrayInt


def map_bounds(lane_map: LaneMap | None, tracks: TrackOverview, y_up: bool, margin_m: float = 10.0) -> Bounds2D | None:
    """Bounding box of the lane map (or of the tracks' extent without a map), with a margin, in view coordinates."""
    if lane_map is not None and lane_map.num_lanes:
        xy = lane_map.centerline_xy_m[np.all(np.isfinite(lane_map.centerline_xy_m), axis=1)]
        lo, hi = (xy.min(axis=0), xy.max(axis=0)) if xy.size else (None, None)
    else:
        lo, hi = tracks.xy_lo, tracks.xy_hi
    if lo is None:
        return None
    lo, hi = np.asarray(lo, np.float64) - margin_m, np.asarray(hi, np.float64) + margin_m
    if y_up:
        lo[1], hi[1] = -hi[1], -lo[1]
    return float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1])


def _lane_edges(lane_map: LaneMap) -> tuple[NDArrayFloat, NDArrayInt]:
    """Left and right lane borders, offset by half the lane width along each centerline's normal."""
    off = lane_map.centerline_offsets
    xy = lane_map.centerline_xy_m
    lane_of = np.repeat(np.arange(lane_map.num_lanes), np.diff(off))
    i = np.arange(xy.shape[0])
    prev = np.maximum(i - 1, off[lane_of])
    nxt = np.minimum(i + 1, off[lane_of + 1] - 1)
    tangent = xy[nxt] - xy[prev]
    norm = np.linalg.norm(tangent, axis=1, keepdims=True)
    tangent = np.where(norm > 1e-9, tangent / np.where(norm > 1e-9, norm, 1.0), [1.0, 0.0])
    normal = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1) * (lane_map.width_m[lane_of] / 2.0)[:, None]
    lengths = np.diff(off)
    return np.concatenate([xy + normal, xy - normal]), np.concatenate([lengths, lengths])


def _log_map(stream: rr.RecordingStream, lane_map: LaneMap | None, y_up: bool) -> int:
    """Static lane centerlines coloured by flag, and lane borders; returns the number of lanes."""
    if lane_map is None or lane_map.num_lanes == 0:
        return 0
    n = lane_map.num_lanes
    colors = _rgba(LANE_NORMAL, n)
    colors[lane_map.is_intersection] = LANE_INTERSECTION
    colors[lane_map.is_roundabout] = LANE_ROUNDABOUT
    lengths = np.diff(lane_map.centerline_offsets)
    stream.log(
        "map/lanes",
        rr.LineStrips2D(_strips(lane_map.centerline_xy_m, lengths, y_up), colors=colors, radii=lane_map.width_m / 2.0, draw_order=Z_LANE,
                        labels=[str(i) for i in lane_map.lane_id], show_labels=False),
        static=True,
    )
    edges, edge_len = _lane_edges(lane_map)
    stream.log("map/lane_edges", rr.LineStrips2D(_strips(edges, edge_len, y_up), colors=LANE_EDGE, radii=R_EDGE, draw_order=Z_EDGE), static=True)
    return n
