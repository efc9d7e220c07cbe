"""The ``uqreplay.TrackedObjects`` message: collect a channel's messages into :class:`~replay.model.Tracks`, and
encode one frame.

:class:`TracksAccumulator` keeps the rows compactly as they arrive (in :class:`~replay.io.store.row_blocks.RowBlocks`)
and builds :class:`~replay.model.Tracks` once, for the whole log or for windows of it.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import orjson

from replay.errors import LogFormatError
from replay.io.native.message import RawMessage, _array, _field, _load, _short, _stamp, _strict_float32, _where
from replay.io.native.packed import pack
from replay.io.store.row_blocks import RowBlocks, SpilledRows
from replay.model import TrackOverview, Tracks
from replay.typing import NDArrayInt


class TracksAccumulator:
    """Collects ``uqreplay.TrackedObjects`` messages, then builds :class:`Tracks` once.

    Rows are kept compactly while they arrive: float32 as logged (packed arrays are float32, so nothing is lost
    before :class:`Tracks` widens them to float64), agent ids and categories as small integer codes, in
    preallocated blocks. About 40 bytes per observation, against 56 in the built :class:`Tracks`.
    """

    def __init__(self, use_log_time: bool = False, spill: bool = False, spill_path: Path | None = None) -> None:
        self._use_log_time = use_log_time
        f32 = np.float32
        self._rows = RowBlocks(
            {"id": ((), np.int32), "t": ((), np.int64), "xy": ((2,), f32), "yaw": ((), f32), "v": ((2,), f32),
             "size": ((2,), f32), "cat": ((), np.int16)},
            time_column="t", spill=spill, spill_path=spill_path,
        )
        # Agent ids and categories become small integer codes as they arrive: one string per agent, not
        # one per observation, keeps a long log's tracks compact while they are collected.
        self._id_code: dict[str, int] = {}
        self._cat_code: dict[str, int] = {}
        # Consecutive frames mostly list the same agents: the last id and category lists and their codes.
        self._last_ids: list | None = None
        self._last_id_codes = np.zeros(0, np.int32)
        self._last_cats: list | None = None
        self._last_cat_codes = np.zeros(0, np.int16)
        self._ego: set[str] = set()
        self.messages = 0
        self.nonfinite_rows = 0  # rows whose position is NaN or infinite (they count as missing observations)
        self.nonfinite_first: int | None = None  # the time of the first such row
        # Decoded messages wait here and go into the blocks :data:`STAGE_MESSAGES` at a time: one concatenation
        # per column for all of them, instead of seven small copies per message.
        self._staged: list[tuple] = []
        self._staged_rows = 0

    STAGE_MESSAGES = 256
    """Messages decoded before their rows are copied into the blocks together."""

    def _id_codes(self, ids: list) -> np.ndarray:
        if ids != self._last_ids:
            codes = self._id_code
            self._last_id_codes = np.fromiter((codes.setdefault(str(i), len(codes)) for i in ids), np.int32, len(ids))
            self._last_ids = ids
        return self._last_id_codes

    def _cat_codes(self, cat: list) -> np.ndarray:
        if cat != self._last_cats:
            cats = self._cat_code
            self._last_cat_codes = np.fromiter((cats.setdefault(str(x), len(cats)) for x in cat), np.int16, len(cat))
            self._last_cats = cat
        return self._last_cat_codes

    def add(self, msg: RawMessage) -> None:
        """Decode one message and keep its rows."""
        obj = _load(msg)
        ids = _field(obj, "ids", msg)
        if not isinstance(ids, list):
            raise LogFormatError(f"{_where(msg)}: field 'ids' must be a list of strings")
        n = len(ids)
        t = _stamp(obj, msg, self._use_log_time)
        # Decode and check every field before any row is kept: a bad message leaves the accumulator as it was.
        # The writer's form (float32 packed arrays of the expected shape, every field present) is kept as the
        # decoded bytes, turned into arrays once per flush; anything else goes through unpack().
        fast = _float32_bytes(obj, n)
        if fast is not None:
            xy, yaw, v, size = fast
        else:
            xy = _array(obj, "xy_m", msg, (n, 2), keep_float32=True)
            yaw = _array(obj, "heading_rad", msg, (n,), keep_float32=True) if "heading_rad" in obj else np.nan
            v = _array(obj, "velocity_m_per_s", msg, (n, 2), keep_float32=True) if "velocity_m_per_s" in obj else np.nan
            size = _array(obj, "size_m", msg, (n, 2), keep_float32=True) if "size_m" in obj else np.nan
            for name, a in (("xy", xy), ("yaw", yaw), ("v", v), ("size", size)):
                if isinstance(a, np.ndarray) and a.dtype == np.float64:
                    self._rows.widen(name, a)
        cat = obj.get("category") or ["unknown"] * n
        if type(cat) is not list:
            raise LogFormatError(f"{_where(msg)}: field 'category' must be a list of {n} categories, got {_short(cat)}")
        if len(cat) != n:
            raise LogFormatError(f"{_where(msg)}: field 'category' has {len(cat)} entries for {n} ids")
        self._staged.append((n, t, self._id_codes(ids), xy, yaw, v, size, self._cat_codes(cat)))
        self._staged_rows += n
        if obj.get("ego_id"):
            self._ego.add(str(obj["ego_id"]))
        self.messages += 1
        if len(self._staged) >= self.STAGE_MESSAGES:
            self._flush()

    def _flush(self) -> None:
        """Copy the staged messages' rows into the blocks, in arrival order."""
        staged = self._staged
        if not staged:
            return
        counts = [m[0] for m in staged]
        r = self._rows.append(self._staged_rows)
        r["id"][:] = np.concatenate([m[2] for m in staged])
        r["t"][:] = np.repeat(np.array([m[1] for m in staged], dtype=np.int64), counts)
        for col, i in (("xy", 3), ("yaw", 4), ("v", 5), ("size", 6)):
            parts = [m[i] for m in staged]
            if all(type(a) is bytes for a in parts):  # the usual case: one array from every message's bytes
                r[col][:] = np.frombuffer(b"".join(parts), np.float32).reshape(r[col].shape)
            elif all(isinstance(a, (np.ndarray, bytes)) for a in parts):
                r[col][:] = np.concatenate([_f32_rows(a, r[col].shape[1:]) for a in parts])
            else:  # a field absent from some message: NaN rows there
                at = 0
                for n, a in zip(counts, parts):
                    r[col][at : at + n] = _f32_rows(a, r[col].shape[1:])
                    at += n
        r["cat"][:] = np.concatenate([m[7] for m in staged])
        bad = ~np.isfinite(r["xy"]).all(axis=1)
        if bad.any():
            self._note_nonfinite(int(bad.sum()), int(r["t"][bad].min()))
        self._staged = []
        self._staged_rows = 0

    def _note_nonfinite(self, n: int, first: int | None) -> None:
        self.nonfinite_rows += n
        if first is not None and (self.nonfinite_first is None or first < self.nonfinite_first):
            self.nonfinite_first = first

    @property
    def rows(self) -> int:
        """Observation rows collected so far."""
        return self._rows.rows + self._staged_rows

    def _names(self) -> tuple[np.ndarray, NDArrayInt]:
        """Agent ids in sorted order (as Tracks keeps them), and the rank of each arrival code in it."""
        names = np.array(list(self._id_code), dtype=str)
        order = np.argsort(names, kind="stable")
        rank = np.empty(order.size, dtype=np.int64)
        rank[order] = np.arange(order.size)
        return names[order], rank

    def _tracks(self, names: np.ndarray, rank: NDArrayInt, cols: dict[str, np.ndarray]) -> Tracks:
        cat_names = np.array(list(self._cat_code) or ["unknown"], dtype=str)
        if cols["t"].size == 0:  # no row: every agent with an empty track
            a = names.shape[0]
            return Tracks(
                agent_ids=names, category=np.full(a, "unknown"), is_ego=np.isin(names, np.array(sorted(self._ego), dtype=str)),
                size_m=np.full((a, 2), np.nan), offsets=np.zeros(a + 1, np.int64), agent_index=np.zeros(0, np.int64),
                t_ns=np.zeros(0, np.int64), xy_m=np.zeros((0, 2)), heading_rad=np.zeros(0), velocity_m_per_s=np.zeros((0, 2)),
            )
        return Tracks.from_coded_rows(
            names, rank[cols["id"]], cols["t"], cols["xy"], cols["yaw"], cols["v"], cols["size"],
            cat_names[cols["cat"]], ego_ids=frozenset(self._ego),
        )

    def build(self) -> Tracks:
        """All rows as :class:`Tracks`, sorted by (agent, t)."""
        self._flush()
        if self._rows.rows == 0:
            return Tracks.from_rows(
                np.zeros(0, str), np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros(0), np.zeros((0, 2)),
                np.zeros((0, 2)), np.zeros(0, str),
            )
        names, rank = self._names()
        return self._tracks(names, rank, {n: self._rows.column(n) for n in ("id", "t", "xy", "yaw", "v", "size", "cat")})

    def windows(self) -> Callable[[int, int], Tracks]:
        """A function of (t_lo, t_hi) giving the :class:`Tracks` of the rows observed in [t_lo, t_hi].

        Every window lists every agent collected so far, in the order :meth:`build` gives them (so an agent's
        index is the same in every window and in the whole log); agents not observed in the window have
        empty tracks. Call it once every message is added.
        """
        self._flush()
        names, rank = self._names()
        return lambda t_lo, t_hi: self._tracks(names, rank, self._rows.select(t_lo, t_hi))

    def overview(self) -> TrackOverview:
        """The agents, times and extent of every row, read one block at a time (the rows are never built whole).

        An agent's category and size are those of its row :meth:`build` keeps last: the latest time, and of rows
        at the same time the last to arrive.
        """
        self._flush()
        names, rank = self._names()
        a = names.shape[0]
        best_t = np.full(a, np.iinfo(np.int64).min, np.int64)
        cat = np.zeros(a, np.int64)
        size = np.full((a, 2), np.nan)
        seen = np.zeros(a, bool)
        times: list[np.ndarray] = []
        lo, hi = np.full(2, np.inf), np.full(2, -np.inf)
        for b in self._rows.blocks(("id", "t", "xy", "size", "cat")):
            agent, t = rank[b["id"]], b["t"]
            times.append(np.unique(t))
            order = np.lexsort((np.arange(t.size), t, agent))  # the last of each agent: its latest, last arrived
            last = order[np.r_[agent[order][1:] != agent[order][:-1], True]]
            ag = agent[last]
            newer = t[last] >= best_t[ag]  # a later block arrived later
            ag, last = ag[newer], last[newer]
            best_t[ag], cat[ag], seen[ag] = t[last], b["cat"][last], True
            size[ag] = b["size"][last]
            xy = b["xy"][np.all(np.isfinite(b["xy"]), axis=1)]
            if xy.size:
                lo, hi = np.minimum(lo, xy.min(axis=0)), np.maximum(hi, xy.max(axis=0))
        cat_names = np.array(list(self._cat_code) or ["unknown"], dtype=str)
        category = np.where(seen, cat_names[cat], "unknown")
        found = bool(np.isfinite(lo).all())
        return TrackOverview(
            names, category, np.isin(names, np.array(sorted(self._ego), dtype=str)), size,
            np.unique(np.concatenate(times)) if times else np.zeros(0, np.int64),
            lo if found else None, hi if found else None,
        )

    def at_times(self) -> Callable[[np.ndarray], Tracks]:
        """A function of sorted times giving the :class:`Tracks` of the rows observed at exactly those times
        (every agent listed, as in :meth:`windows`). Call it once every message is added."""
        self._flush()
        names, rank = self._names()
        cols = ("id", "t", "xy", "yaw", "v", "size", "cat")
        return lambda times: self._tracks(names, rank, self._rows.select_times(times, cols))

    def close(self) -> None:
        """Delete the spilled rows."""
        self._staged = []
        self._staged_rows = 0
        self._rows.close()

    def finish(self) -> TracksPart:
        """Everything collected, on disk, for :meth:`merged` in another process (made with ``spill_path``)."""
        self._flush()
        return TracksPart(
            self._rows.finish(), list(self._id_code), list(self._cat_code), frozenset(self._ego), self.messages,
            self.nonfinite_rows, self.nonfinite_first,
        )

    @classmethod
    def merged(cls, parts: Sequence[TracksPart], use_log_time: bool = False) -> TracksAccumulator:
        """One accumulator over ``parts`` (read from consecutive stretches of a log), in order.

        Agent ids and categories get this accumulator's codes; the parts' rows are translated as they are read.
        """
        acc = cls(use_log_time=use_log_time)
        translate = []
        for part in parts:
            ids = np.fromiter((acc._id_code.setdefault(i, len(acc._id_code)) for i in part.ids), np.int64, len(part.ids))
            cats = np.fromiter((acc._cat_code.setdefault(c, len(acc._cat_code)) for c in part.categories), np.int64, len(part.categories))
            translate.append({"id": ids, "cat": cats})
            acc._ego |= part.ego
            acc.messages += part.messages
            acc._note_nonfinite(part.nonfinite_rows, part.nonfinite_first)
        acc._rows = RowBlocks.adopt([p.rows for p in parts], translate, time_column="t")
        return acc


_TRACK_ARRAYS = (("xy_m", 2), ("heading_rad", 1), ("velocity_m_per_s", 2), ("size_m", 2))


def _float32_bytes(obj: dict[str, Any], n: int) -> tuple[bytes, bytes, bytes, bytes] | None:
    """The decoded bytes of a track message's four arrays when each is in the writer's form
    (:func:`_strict_float32`) with the shape its ``n`` ids imply; else None."""
    out = []
    for name, width in _TRACK_ARRAYS:
        raw = _strict_float32(obj.get(name), [n, 2] if width == 2 else [n])
        if raw is None:
            return None
        out.append(raw)
    return out[0], out[1], out[2], out[3]


def _f32_rows(a: np.ndarray | bytes | float, row_shape: tuple[int, ...]) -> np.ndarray | float:
    """A staged field as rows: decoded float32 bytes become an array of ``row_shape`` rows; others as given."""
    if type(a) is bytes:
        return np.frombuffer(a, np.float32).reshape((-1, *row_shape))
    return a


@dataclass(frozen=True)
class TracksPart:
    """What a :class:`TracksAccumulator` collected in a worker process: its rows on disk and its code tables."""

    rows: SpilledRows
    ids: list[str]  # agent id of each code
    categories: list[str]  # category of each code
    ego: frozenset[str]
    messages: int
    nonfinite_rows: int = 0
    nonfinite_first: int | None = None


def encode_tracks_frame(
    stamp_ns: int,
    ids: Sequence[str],
    category: Sequence[str],
    xy_m: np.ndarray,
    heading_rad: np.ndarray,
    velocity_m_per_s: np.ndarray,
    size_m: np.ndarray,
    ego_id: str | None,
) -> bytes:
    """A ``uqreplay.TrackedObjects`` message: (n,) ids with (n, 2) positions and so on."""
    return orjson.dumps(
        {
            "stamp_ns": int(stamp_ns),
            "frame_id": "map",
            "ego_id": ego_id,
            "ids": list(ids),
            "category": list(category),
            "xy_m": pack(xy_m),
            "heading_rad": pack(heading_rad),
            "velocity_m_per_s": pack(velocity_m_per_s),
            "size_m": pack(size_m),
        }
    )
