"""Core types: frozen dataclasses of columnar numpy arrays that check their own shapes.

Times are int64 nanoseconds everywhere; positions are float64 metres in the map frame. Every stage of the
pipeline takes and returns these types, so a shape error is caught where the value is built, with the field
and the shape named, and not three stages later.
"""

from __future__ import annotations

import dataclasses
import enum
import functools
from dataclasses import dataclass, field

import numpy as np

from replay.typing import NDArrayBool, NDArrayFloat, NDArrayInt


class ScenarioClass(enum.IntEnum):
    """The four scenario classes of the paper; ``ALL`` is the pooled class and never an instance's own."""

    NORMAL_DRIVING = 0
    LANE_CHANGE = 1
    INTERSECTION = 2
    ROUNDABOUT = 3

    @property
    def label(self) -> str:
        """The snake_case name used in every output (``lane_change``)."""
        return self.name.lower()


SCENARIO_LABELS: tuple[str, ...] = tuple(c.label for c in ScenarioClass)
POOLED_LABEL = "all"


def _check(name: str, array: np.ndarray, shape: tuple[int | None, ...], dtype: type | None = None) -> None:
    """Raise ValueError naming ``name`` if ``array`` does not have ``shape`` (None = any size)."""
    if array.ndim != len(shape) or any(want is not None and got != want for got, want in zip(array.shape, shape)):
        want_txt = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"{name}: expected shape {want_txt}, got {array.shape}")
    if dtype is not None and not np.issubdtype(array.dtype, dtype):
        raise ValueError(f"{name}: expected dtype {np.dtype(dtype).name}, got {array.dtype}")


def _freeze(*arrays: np.ndarray) -> None:
    for a in arrays:
        a.flags.writeable = False


@dataclass(frozen=True)
class PredictorId:
    """A predictor release as ``inspect`` names it: ``name@version`` (``simnet@v1``)."""

    name: str
    version: str = ""

    @property
    def key(self) -> str:
        """The key used in summaries, calibrations and on the command line."""
        return f"{self.name}@{self.version}" if self.version else self.name

    @classmethod
    def parse(cls, key: str) -> PredictorId:
        """Inverse of :attr:`key`."""
        name, _, version = key.partition("@")
        return cls(name, version)


@dataclass(frozen=True)
class LaneMap:
    """Lanes of a road network, columnar.

    Attributes:
        lane_id: (L,) int64 lane ids as in the source map.
        centerline_offsets: (L+1,) int64; lane i's centerline is ``centerline_xy_m[off[i]:off[i+1]]``.
        centerline_xy_m: (P, 2) float64 centerline points in driving direction, map frame.
        successor_offsets: (L+1,) int64 CSR offsets into ``successor_index``.
        successor_index: (E,) int64 lane *indices* (not ids) of successors.
        predecessor_offsets: (L+1,) int64 CSR offsets into ``predecessor_index``.
        predecessor_index: (E2,) int64 lane indices of predecessors.
        left_index: (L,) int64 lane index of the left neighbour (same direction), -1 if none.
        right_index: (L,) int64 lane index of the right neighbour, -1 if none.
        is_intersection: (L,) bool.
        is_roundabout: (L,) bool.
        width_m: (L,) float64 lane width (3.5 where the source has none).
    """

    lane_id: NDArrayInt
    centerline_offsets: NDArrayInt
    centerline_xy_m: NDArrayFloat
    successor_offsets: NDArrayInt
    successor_index: NDArrayInt
    predecessor_offsets: NDArrayInt
    predecessor_index: NDArrayInt
    left_index: NDArrayInt
    right_index: NDArrayInt
    is_intersection: NDArrayBool
    is_roundabout: NDArrayBool
    width_m: NDArrayFloat

    def __post_init__(self) -> None:
        n = self.lane_id.shape[0]
        _check("LaneMap.lane_id", self.lane_id, (n,), np.integer)
        _check("LaneMap.centerline_offsets", self.centerline_offsets, (n + 1,), np.integer)
        _check("LaneMap.centerline_xy_m", self.centerline_xy_m, (int(self.centerline_offsets[-1]), 2), np.floating)
        _check("LaneMap.successor_offsets", self.successor_offsets, (n + 1,), np.integer)
        _check("LaneMap.successor_index", self.successor_index, (int(self.successor_offsets[-1]),), np.integer)
        _check("LaneMap.predecessor_offsets", self.predecessor_offsets, (n + 1,), np.integer)
        _check("LaneMap.predecessor_index", self.predecessor_index, (int(self.predecessor_offsets[-1]),), np.integer)
        for name in ("left_index", "right_index", "width_m"):
            _check(f"LaneMap.{name}", getattr(self, name), (n,))
        for name in ("is_intersection", "is_roundabout"):
            _check(f"LaneMap.{name}", getattr(self, name), (n,), np.bool_)
        if n and np.any(np.diff(self.centerline_offsets) < 2):
            bad = int(self.lane_id[np.argmax(np.diff(self.centerline_offsets) < 2)])
            raise ValueError(f"LaneMap: lane {bad} has fewer than 2 centerline points")
        _freeze(*(getattr(self, f.name) for f in dataclasses.fields(self)))

    @property
    def num_lanes(self) -> int:
        """Number of lanes L."""
        return int(self.lane_id.shape[0])

    def centerline(self, i: int) -> NDArrayFloat:
        """(n, 2) centerline of lane index ``i``."""
        return self.centerline_xy_m[self.centerline_offsets[i] : self.centerline_offsets[i + 1]]

    def successors(self, i: int) -> NDArrayInt:
        """Lane indices that follow lane index ``i``."""
        return self.successor_index[self.successor_offsets[i] : self.successor_offsets[i + 1]]

    def predecessors(self, i: int) -> NDArrayInt:
        """Lane indices that precede lane index ``i``."""
        return self.predecessor_index[self.predecessor_offsets[i] : self.predecessor_offsets[i + 1]]

    @classmethod
    def from_lanes(
        cls,
        lane_id: list[int] | NDArrayInt,
        centerlines: list[NDArrayFloat],
        successors: list[list[int]],
        left: list[int | None] | None = None,
        right: list[int | None] | None = None,
        is_intersection: list[bool] | None = None,
        is_roundabout: list[bool] | None = None,
        width_m: list[float] | None = None,
    ) -> LaneMap:
        """Build from per-lane lists keyed by lane *id* (successors and neighbours are ids).

        Unknown successor or neighbour ids are dropped: maps often reference lanes outside their crop.
        """
        ids = np.asarray(lane_id, dtype=np.int64)
        n = ids.shape[0]
        index_of = {int(v): i for i, v in enumerate(ids)}
        lens = np.array([len(c) for c in centerlines], dtype=np.int64)
        c_off = np.concatenate([[0], np.cumsum(lens)]).astype(np.int64)
        c_xy = (
            np.concatenate([np.asarray(c, dtype=np.float64).reshape(-1, 2) for c in centerlines])
            if n
            else np.zeros((0, 2))
        )
        succ = [[index_of[int(s)] for s in ss if int(s) in index_of] for ss in successors]
        s_off = np.concatenate([[0], np.cumsum([len(s) for s in succ])]).astype(np.int64)
        s_idx = np.array([x for s in succ for x in s], dtype=np.int64)
        pred: list[list[int]] = [[] for _ in range(n)]
        for i, ss in enumerate(succ):
            for j in ss:
                pred[j].append(i)
        p_off = np.concatenate([[0], np.cumsum([len(p) for p in pred])]).astype(np.int64)
        p_idx = np.array([x for p in pred for x in p], dtype=np.int64)

        def neighbours(v: list[int | None] | None) -> NDArrayInt:
            if v is None:
                return np.full(n, -1, dtype=np.int64)
            return np.array([index_of.get(int(x), -1) if x is not None else -1 for x in v], dtype=np.int64)

        def flags(v: list[bool] | None) -> NDArrayBool:
            return np.zeros(n, dtype=bool) if v is None else np.asarray(v, dtype=bool).reshape(n)

        return cls(
            lane_id=ids,
            centerline_offsets=c_off,
            centerline_xy_m=c_xy,
            successor_offsets=s_off,
            successor_index=s_idx,
            predecessor_offsets=p_off,
            predecessor_index=p_idx,
            left_index=neighbours(left),
            right_index=neighbours(right),
            is_intersection=flags(is_intersection),
            is_roundabout=flags(is_roundabout),
            width_m=np.full(n, 3.5) if width_m is None else np.asarray(width_m, dtype=np.float64).reshape(n),
        )


@dataclass(frozen=True)
class Tracks:
    """Observed states of every agent, sorted by (agent, t).

    Attributes:
        agent_ids: (A,) str agent ids as in the log.
        category: (A,) str object category per agent (``vehicle``, ``pedestrian``, ``cyclist``, ...).
        is_ego: (A,) bool, True for the ego vehicle.
        size_m: (A, 2) float64 length and width.
        offsets: (A+1,) int64; agent a's rows are ``offsets[a]:offsets[a+1]``.
        agent_index: (N,) int64 agent of each observation.
        t_ns: (N,) int64 observation time, strictly increasing within an agent.
        xy_m: (N, 2) float64 position, map frame.
        heading_rad: (N,) float64 yaw in the map frame.
        velocity_m_per_s: (N, 2) float64 velocity in the map frame.
    """

    agent_ids: np.ndarray
    category: np.ndarray
    is_ego: NDArrayBool
    size_m: NDArrayFloat
    offsets: NDArrayInt
    agent_index: NDArrayInt
    t_ns: NDArrayInt
    xy_m: NDArrayFloat
    heading_rad: NDArrayFloat
    velocity_m_per_s: NDArrayFloat

    def __post_init__(self) -> None:
        a = self.agent_ids.shape[0]
        n = self.t_ns.shape[0]
        _check("Tracks.agent_ids", self.agent_ids, (a,))
        _check("Tracks.category", self.category, (a,))
        _check("Tracks.is_ego", self.is_ego, (a,), np.bool_)
        _check("Tracks.size_m", self.size_m, (a, 2), np.floating)
        _check("Tracks.offsets", self.offsets, (a + 1,), np.integer)
        _check("Tracks.agent_index", self.agent_index, (n,), np.integer)
        _check("Tracks.t_ns", self.t_ns, (n,), np.int64)
        _check("Tracks.xy_m", self.xy_m, (n, 2), np.floating)
        _check("Tracks.heading_rad", self.heading_rad, (n,), np.floating)
        _check("Tracks.velocity_m_per_s", self.velocity_m_per_s, (n, 2), np.floating)
        if int(self.offsets[-1]) != n:
            raise ValueError(f"Tracks.offsets: last offset {int(self.offsets[-1])} != number of rows {n}")
        _freeze(*(getattr(self, f.name) for f in dataclasses.fields(self)))

    @property
    def num_agents(self) -> int:
        """Number of agents A."""
        return int(self.agent_ids.shape[0])

    @classmethod
    def from_rows(
        cls,
        agent_id: np.ndarray,
        t_ns: NDArrayInt,
        xy_m: NDArrayFloat,
        heading_rad: NDArrayFloat,
        velocity_m_per_s: NDArrayFloat,
        size_m: NDArrayFloat,
        category: np.ndarray,
        ego_ids: set[str] | frozenset[str] = frozenset(),
    ) -> Tracks:
        """Build from unsorted observation rows; duplicates of (agent, t) keep the last row.

        Args:
            agent_id: (N,) str agent id per row.
            t_ns: (N,) int64 time per row.
            xy_m: (N, 2) position.
            heading_rad: (N,) yaw.
            velocity_m_per_s: (N, 2) velocity.
            size_m: (N, 2) length and width per row; the agent's last row wins.
            category: (N,) str category per row; the agent's last row wins.
            ego_ids: ids of the ego vehicle.
        """
        agent_id = np.asarray(agent_id).astype(str)
        uniq, inverse = np.unique(agent_id, return_inverse=True)
        return cls.from_coded_rows(uniq, inverse, t_ns, xy_m, heading_rad, velocity_m_per_s, size_m, category, ego_ids)

    @classmethod
    def from_coded_rows(
        cls,
        names: np.ndarray,
        code: NDArrayInt,
        t_ns: NDArrayInt,
        xy_m: NDArrayFloat,
        heading_rad: NDArrayFloat,
        velocity_m_per_s: NDArrayFloat,
        size_m: NDArrayFloat,
        category: np.ndarray,
        ego_ids: set[str] | frozenset[str] = frozenset(),
    ) -> Tracks:
        """Like :meth:`from_rows`, with agents given as codes into ``names`` (sorted, unique ids).

        Decoders use it to avoid holding a string per observation.
        """
        uniq = np.asarray(names).astype(str)
        inverse = np.asarray(code, dtype=np.int64)
        t_ns = np.asarray(t_ns, dtype=np.int64)
        order = np.lexsort((t_ns, inverse))
        inv, t = inverse[order], t_ns[order]
        # Keep the last of duplicated (agent, t) rows: a row is kept unless the next one has the same key.
        keep = np.ones(order.shape[0], dtype=bool)
        if order.shape[0] > 1:
            keep[:-1] = (inv[1:] != inv[:-1]) | (t[1:] != t[:-1])
        order = order[keep]
        inv = inverse[order]
        counts = np.bincount(inv, minlength=uniq.shape[0])
        offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        last_row = order[offsets[1:] - 1] if order.shape[0] else np.zeros(0, dtype=np.int64)
        return cls(
            agent_ids=uniq,
            category=np.asarray(category).astype(str)[last_row],
            is_ego=np.isin(uniq, np.array(sorted(ego_ids), dtype=str)),
            size_m=np.asarray(size_m, dtype=np.float64).reshape(-1, 2)[last_row],
            offsets=offsets,
            agent_index=inv.astype(np.int64),
            t_ns=t_ns[order],
            xy_m=np.asarray(xy_m, dtype=np.float64).reshape(-1, 2)[order],
            heading_rad=np.asarray(heading_rad, dtype=np.float64)[order],
            velocity_m_per_s=np.asarray(velocity_m_per_s, dtype=np.float64).reshape(-1, 2)[order],
        )

    def index_of(self, ids: np.ndarray) -> NDArrayInt:
        """Agent index of each id in ``ids`` (any shape); -1 where the id has no track."""
        ids = np.asarray(ids).astype(str)
        pos = np.searchsorted(self.agent_ids, ids)
        pos_c = np.clip(pos, 0, max(self.num_agents - 1, 0))
        found = (self.num_agents > 0) & (self.agent_ids[pos_c] == ids) if self.num_agents else np.zeros(ids.shape, bool)
        return np.where(found, pos_c, -1).astype(np.int64)


@dataclass(frozen=True)
class TrackOverview:
    """What the exporters need of the whole tracks without their rows: the agents, the times, the extent.

    Attributes:
        agent_ids: (A,) str sorted agent ids, as :class:`Tracks` lists them.
        category: (A,) str category per agent (its last observation's, as :class:`Tracks` keeps it).
        is_ego: (A,) bool.
        size_m: (A, 2) float64 length and width (the last observation's).
        times_ns: (M,) int64 sorted unique observation times.
        xy_lo, xy_hi: (2,) float64 the finite positions' minimum and maximum; None without a finite position.
    """

    agent_ids: np.ndarray
    category: np.ndarray
    is_ego: NDArrayBool
    size_m: NDArrayFloat
    times_ns: NDArrayInt
    xy_lo: NDArrayFloat | None
    xy_hi: NDArrayFloat | None

    @property
    def num_agents(self) -> int:
        """Number of agents A."""
        return int(self.agent_ids.shape[0])

    @classmethod
    def of(cls, tracks: Tracks) -> TrackOverview:
        """The overview of tracks in memory."""
        xy = tracks.xy_m[np.all(np.isfinite(tracks.xy_m), axis=1)]
        lo, hi = (xy.min(axis=0), xy.max(axis=0)) if xy.size else (None, None)
        return cls(tracks.agent_ids, tracks.category, tracks.is_ego, tracks.size_m, np.unique(tracks.t_ns), lo, hi)


@dataclass(frozen=True)
class ScenarioTags:
    """Scenario tags as logged: a nuPlan-style type name over a time span, for some agents or the whole scene.

    Attributes:
        type_name: (G,) str tag type (``changing_lane_to_left``).
        start_ns: (G,) int64 span start, inclusive.
        end_ns: (G,) int64 span end, inclusive.
        agent_ids: G tuples of agent ids; an empty tuple means the tag applies to every agent.
    """

    type_name: np.ndarray
    start_ns: NDArrayInt
    end_ns: NDArrayInt
    agent_ids: tuple[tuple[str, ...], ...]

    def __post_init__(self) -> None:
        g = self.type_name.shape[0]
        _check("ScenarioTags.type_name", self.type_name, (g,))
        _check("ScenarioTags.start_ns", self.start_ns, (g,), np.int64)
        _check("ScenarioTags.end_ns", self.end_ns, (g,), np.int64)
        if len(self.agent_ids) != g:
            raise ValueError(f"ScenarioTags.agent_ids: expected {g} entries, got {len(self.agent_ids)}")

    @classmethod
    def empty(cls) -> ScenarioTags:
        """No tags: classes are then inferred from the map."""
        return cls(np.zeros(0, dtype=str), np.zeros(0, np.int64), np.zeros(0, np.int64), ())

    def __len__(self) -> int:
        return int(self.type_name.shape[0])


@dataclass(frozen=True)
class PredictionBatch:
    """Prediction instances of one predictor: one row per (prediction frame, agent).

    Step j = 1..T of a prediction made at t0 is at ``t0 + (j - 1 + first_step) * step_s``; the native
    convention is ``first_step = 1`` (the first step one step after t0). Modes that an agent lacks are NaN
    and masked out.

    Attributes:
        predictor: the release that made the predictions.
        step_s: time between steps.
        first_step: index of the first step (1 = one step after t0; 0 = at t0, Autoware's convention).
        t0_ns: (B,) int64 prediction time (the message's own stamp).
        log_time_ns: (B,) int64 MCAP log time of the message that carried the prediction.
        agent_id: (B,) str agent id.
        xy_m: (B, K, T, 2) float64 predicted positions, map frame.
        mode_prob: (B, K) float64 mode probabilities (0 for masked modes).
        mode_mask: (B, K) bool, True where the mode exists.
    """

    predictor: PredictorId
    step_s: float
    first_step: int
    t0_ns: NDArrayInt
    log_time_ns: NDArrayInt
    agent_id: np.ndarray
    xy_m: NDArrayFloat
    mode_prob: NDArrayFloat
    mode_mask: NDArrayBool

    def __post_init__(self) -> None:
        b = self.t0_ns.shape[0]
        _check("PredictionBatch.t0_ns", self.t0_ns, (b,), np.int64)
        _check("PredictionBatch.log_time_ns", self.log_time_ns, (b,), np.int64)
        _check("PredictionBatch.agent_id", self.agent_id, (b,))
        _check("PredictionBatch.xy_m", self.xy_m, (b, None, None, 2), np.floating)
        k = self.xy_m.shape[1]
        _check("PredictionBatch.mode_prob", self.mode_prob, (b, k), np.floating)
        _check("PredictionBatch.mode_mask", self.mode_mask, (b, k), np.bool_)
        if not self.step_s > 0:
            raise ValueError(f"PredictionBatch.step_s: must be > 0, got {self.step_s} ({self.predictor.key})")

    @property
    def num_instances(self) -> int:
        """Number of instances B."""
        return int(self.t0_ns.shape[0])

    @property
    def num_modes(self) -> int:
        """Padded mode count K."""
        return int(self.xy_m.shape[1])

    @property
    def num_steps(self) -> int:
        """Horizon length T in steps."""
        return int(self.xy_m.shape[2])

    def step_times_ns(self) -> NDArrayInt:
        """(B, T) int64 time of every step."""
        j = np.arange(self.num_steps, dtype=np.int64) + self.first_step
        step_ns = int(round(self.step_s * 1e9))
        return self.t0_ns[:, None] + j[None, :] * step_ns

    def take(self, index: NDArrayInt | NDArrayBool) -> PredictionBatch:
        """The instances selected by ``index``."""
        return dataclasses.replace(
            self,
            t0_ns=self.t0_ns[index],
            log_time_ns=self.log_time_ns[index],
            agent_id=self.agent_id[index],
            xy_m=self.xy_m[index],
            mode_prob=self.mode_prob[index],
            mode_mask=self.mode_mask[index],
        )


class Completeness(enum.IntEnum):
    """How much of an instance's future was observed."""

    COMPLETE = 0  # all T steps valid: used for calibration and metrics
    PARTIAL = 1  # some steps valid
    NO_FUTURE = 2  # no step valid (agent unknown, or the log ends)


@dataclass(frozen=True)
class Aligned:
    """Prediction instances aligned with their observed futures, in Frenet coordinates.

    The hinge of the system: conformal calibration, metrics and exporters all consume this.

    Attributes:
        predictions: the instances (B rows).
        agent_index: (B,) int64 index into the log's ``Tracks``; -1 if the agent has no track.
        gt_xy_m: (B, T, 2) observed positions at the step times (NaN where invalid).
        gt_valid: (B, T) bool, True where both bracketing observations exist within ``max_gap_s``.
        completeness: (B,) ``Completeness`` codes.
        scenario: (B,) int8 ``ScenarioClass`` codes.
        pred_sd_m: (B, K, T, 2) predicted modes in Frenet (s, d) along each instance's reference route.
        gt_sd_m: (B, T, 2) observed future in Frenet coordinates.
        err_sd_m: (B, K, T, 2) signed errors ``pred_sd_m - gt_sd_m`` (a property, computed on first use: the
            streaming pass stores the two and derives the errors where it reads them back).
        route_id: (B,) int64 id of the reference route used (-1 for the mode or observed path).
    """

    predictions: PredictionBatch
    agent_index: NDArrayInt
    gt_xy_m: NDArrayFloat
    gt_valid: NDArrayBool
    completeness: NDArrayInt
    scenario: np.ndarray
    pred_sd_m: NDArrayFloat
    gt_sd_m: NDArrayFloat
    route_id: NDArrayInt = field(default_factory=lambda: np.zeros(0, dtype=np.int64))

    def __post_init__(self) -> None:
        p = self.predictions
        b, k, t = p.num_instances, p.num_modes, p.num_steps
        _check("Aligned.agent_index", self.agent_index, (b,), np.integer)
        _check("Aligned.gt_xy_m", self.gt_xy_m, (b, t, 2), np.floating)
        _check("Aligned.gt_valid", self.gt_valid, (b, t), np.bool_)
        _check("Aligned.completeness", self.completeness, (b,), np.integer)
        _check("Aligned.scenario", self.scenario, (b,), np.integer)
        _check("Aligned.pred_sd_m", self.pred_sd_m, (b, k, t, 2), np.floating)
        _check("Aligned.gt_sd_m", self.gt_sd_m, (b, t, 2), np.floating)

    @functools.cached_property
    def err_sd_m(self) -> NDArrayFloat:
        """(B, K, T, 2) signed errors ``pred_sd_m - gt_sd_m``, computed on first use."""
        return self.pred_sd_m - self.gt_sd_m[:, None]

    @property
    def num_instances(self) -> int:
        """Number of instances B."""
        return self.predictions.num_instances
