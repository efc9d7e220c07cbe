"""The prediction messages met by the first pass, kept on disk for the second (so every chunk is read once).

The small channels are read in a first pass over the log, and the predictions in a second (see
``docs/performance.md``, "Every chunk is decompressed once"). Both passes would decompress every chunk, since a
chunk holds messages of every channel. Instead, the first pass writes each prediction message it meets, as it
is, to a spool file: one per log-time range, in the order the second pass would read them. The second pass
reads the spool, which costs a copy instead of a decompression, a CRC and the record parsing.

A record is ``<channel id: u16> <log time: i64> <length: u32> <data>``, little-endian. The spool holds the
messages' bytes uncompressed, about twice the log's size for the native format, so it is written only where
the disk has room for it (:func:`has_room`), and it is deleted when the pass returns.
"""

from __future__ import annotations

import shutil
import struct
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

_HEADER = struct.Struct("<HqI")
_BUFFER = 1 << 16


class SpooledMessage(NamedTuple):
    """What the second pass needs of an MCAP message."""

    log_time: int
    data: bytes


class SpoolWriter:
    """Appends the prediction messages of one log-time range to a spool file.

    A spool only saves time: if the file cannot be written (the disk fills up), the writer deletes it, sets
    :attr:`failed` and ignores the rest, and the second pass reads the log instead.
    """

    def __init__(self, path: Path) -> None:
        self.path = path
        self.messages = 0
        self.failed = False
        try:
            self._f = path.open("wb", buffering=_BUFFER)
        except OSError:
            self._fail()

    def append(self, channel_id: int, log_time: int, data: bytes) -> None:
        if self.failed:
            return
        try:
            self._f.write(_HEADER.pack(channel_id, log_time, len(data)))
            self._f.write(data)
        except OSError:
            self._fail()
            return
        self.messages += 1

    def close(self) -> None:
        if self.failed:
            return
        try:
            self._f.close()
        except OSError:
            self._fail()

    def _fail(self) -> None:
        self.failed = True
        f = getattr(self, "_f", None)
        if f is not None:
            try:
                f.close()
            except OSError:
                pass
        self.path.unlink(missing_ok=True)


def read_spool(path: Path) -> Iterator[tuple[int, SpooledMessage]]:
    """Yield (channel id, message) from a spool file, in the order they were written.

    Raises:
        ValueError: the file ends inside a record (it was not written to the end).
    """
    with path.open("rb", buffering=_BUFFER) as f:
        while True:
            head = f.read(_HEADER.size)
            if not head:
                return
            if len(head) < _HEADER.size:
                raise ValueError(f"{path}: spool file ends inside a record header")
            channel_id, log_time, n = _HEADER.unpack(head)
            data = f.read(n)
            if len(data) < n:
                raise ValueError(f"{path}: spool file ends inside a message of channel {channel_id}")
            yield channel_id, SpooledMessage(log_time, data)


def has_room(folder: Path, expected_bytes: int, reserve_bytes: int = 1 << 30) -> bool:
    """Whether ``folder``'s disk can take a spool of ``expected_bytes`` and, beside it, the aligned tables the
    second pass writes there (about twice the spool for the native format), and still keep ``reserve_bytes``
    free: the spool must never be what makes the tables run out of room."""
    try:
        free = shutil.disk_usage(folder).free
    except OSError:
        return False
    return free >= 3 * expected_bytes + reserve_bytes


@dataclass
class Spool:
    """The first pass's spool files: one per log-time range, with the channels their records name."""

    ranges: list[tuple[int | None, int | None]]
    paths: list[Path]
    channels: dict[int, tuple[object, object]] = field(default_factory=dict)  # id -> (mcap Schema | None, Channel)

    def path_for(self, time_range: tuple[int | None, int | None] | None) -> Path | None:
        """The spool of ``time_range`` (None: the whole log), or None if the first pass did not write one."""
        key = (None, None) if time_range is None else tuple(time_range)
        for r, p in zip(self.ranges, self.paths):
            if r == key:
                return p
        return None
