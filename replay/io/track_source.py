"""A log's tracks, whole, by time window, or at given times, with an overview that needs none of their rows."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from replay.model import TrackOverview, Tracks


class TrackSource:
    """A log's tracks, whole or by time window.

    Native tracks are spilled to an anonymous temporary file while they are read (see
    :mod:`replay.io.store.row_blocks`): the streaming pass aligns each batch against the window of its own seconds,
    so its memory does not grow with the log. The whole :class:`Tracks` is built on first use of
    :meth:`full` and kept. Without windows (Autoware tracks, which are held in
    memory) a window is the whole tracks.

    :meth:`overview` (the agents, times and extent) and :meth:`at_times` (the rows at some times) serve the
    exporters without the whole tracks: the recording draws its boxes a batch of times at a time.
    """

    def __init__(
        self,
        build: Callable[[], Tracks],
        window: Callable[[int, int], Tracks] | None = None,
        overview: Callable[[], TrackOverview] | None = None,
        at_times: Callable[[np.ndarray], Tracks] | None = None,
    ) -> None:
        self._build = build
        self._window = window
        self._overview_of = overview
        self._overview: TrackOverview | None = None
        self._at_times = at_times
        self._full: Tracks | None = None
        self._last: tuple[int, int, Tracks] | None = None  # the last window built: (t_lo, t_hi, its tracks)

    def full(self) -> Tracks:
        """Every agent's whole track."""
        if self._full is None:
            self._full = self._build()
            self._last = None
        return self._full

    def window(self, t_lo_ns: int, t_hi_ns: int) -> Tracks:
        """At least the observations in [t_lo_ns, t_hi_ns], every agent listed with its index in :meth:`full`.

        A window is built a quarter of its span wider before and a whole span wider after, and kept; a later
        request inside it gets it again: the streaming pass asks for nearly the same seconds once per predictor,
        and its batches move forward in time, so one window serves the next batch too (on the 103 MB log, 0.084
        to 0.06 s of building windows, against a quarter after). Alignment gives the same results on any window
        that holds the one asked for (an observation outside it is farther than ``max_gap_s`` from every time
        that batch interpolates).
        """
        if self._window is None or self._full is not None:
            return self.full()
        last = self._last
        if last is not None and last[0] <= t_lo_ns and t_hi_ns <= last[1]:
            return last[2]
        span = max(0, t_hi_ns - t_lo_ns)
        lo, hi = t_lo_ns - span // 4, t_hi_ns + span
        tracks = self._window(lo, hi)
        self._last = (lo, hi, tracks)
        return tracks

    def overview(self) -> TrackOverview:
        """The agents, the observation times and the extent of the whole tracks (built once, kept; small)."""
        if self._overview is None:
            if self._overview_of is None or self._full is not None:
                self._overview = TrackOverview.of(self.full())
            else:
                self._overview = self._overview_of()
        return self._overview

    def at_times(self, times_ns: np.ndarray) -> Tracks:
        """At least the observations at the sorted times ``times_ns``, every agent listed with its index in
        :meth:`full` (the whole tracks where there are no windows, or where they are built already).
        Per-agent fields (category, size) are those of the rows returned: take them from :meth:`overview`."""
        if self._at_times is None or self._full is not None:
            return self.full()
        return self._at_times(np.asarray(times_ns, dtype=np.int64))
