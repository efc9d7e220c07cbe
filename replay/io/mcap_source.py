"""Open MCAP files: the seeking reader, the non-seeking fallback, CRC checks and salvage of truncated files.

This is the only module that opens input logs. It never writes to them.

* The seeking reader is used when the summary is complete (it lists every channel and schema that the
  chunk indexes refer to). It raises ``KeyError`` on valid files whose summary does not repeat channels,
  so those, and files without a summary, are read with the non-seeking reader instead.
* CRCs are validated: without it a flipped bit reads back as silently wrong data.
* A truncated file (a recording cut by power loss) yields every complete chunk and then raises, sometimes
  ``struct.error`` rather than an mcap error. What was read is kept, and the damage is reported through
  :class:`ReadReport` so that the caller can warn with the count.
"""

from __future__ import annotations

import heapq
import struct
import zlib
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO

import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader, SeekingReader
from mcap.records import Channel, Chunk, Message, Schema
from mcap.stream_reader import get_chunk_data_stream
from mcap.summary import Summary

from replay.errors import InputError, LogFormatError

MCAP_MAGIC = b"\x89MCAP0\r\n"

# Everything a damaged file can raise while its records are parsed or decompressed (used by every reader):
# zstandard's ZstdError derives from Exception alone (a corrupted zstd chunk); lz4 raises RuntimeError.
DAMAGE_ERRORS = (McapError, struct.error, EOFError, ValueError, zlib.error, RuntimeError, OSError, KeyError, zstandard.ZstdError)


@dataclass
class ReadReport:
    """What a read found wrong with the file; filled in while messages are yielded."""

    path: Path
    reader: str = "seeking"
    fallback_reason: str = ""
    truncated: bool = False
    damage: str = ""
    messages_read: int = 0
    warnings: list[str] = field(default_factory=list)

    def warn(self, text: str) -> None:
        """Record a warning (the CLI prints these to stderr)."""
        if text not in self.warnings:
            self.warnings.append(text)


def check_mcap_file(path: Path) -> None:
    """Raise a clear :class:`InputError` unless ``path`` is an existing file that starts with MCAP magic."""
    if not path.exists():
        raise InputError(f"{path}: no such file; check the path")
    if not path.is_file():
        raise InputError(f"{path}: not a file; give the path of an .mcap log")
    with path.open("rb") as f:
        head = f.read(len(MCAP_MAGIC))
    if head != MCAP_MAGIC:
        what = "empty" if not head else f"starts with {head[:8]!r}"
        raise LogFormatError(f"{path}: not an MCAP file ({what}); uqreplay reads MCAP logs (.mcap)")


def _complete_summary(summary: Summary | None) -> str:
    """Return '' if the summary can drive the seeking reader, else the reason it cannot."""
    if summary is None:
        return "the file has no summary section"
    if not summary.chunk_indexes:
        return "the summary has no chunk indexes"
    for ci in summary.chunk_indexes:
        for channel_id in ci.message_index_offsets:
            channel = summary.channels.get(channel_id)
            if channel is None:
                return f"the summary does not repeat channel {channel_id}"
            if channel.schema_id and channel.schema_id not in summary.schemas:
                return f"the summary does not repeat schema {channel.schema_id}"
    return ""


def read_summary(path: Path) -> tuple[Summary | None, str]:
    """The file's summary if complete, else None and the reason."""
    check_mcap_file(path)
    with path.open("rb") as f:
        try:
            summary = SeekingReader(f, validate_crcs=True).get_summary()
        except DAMAGE_ERRORS as exc:
            return None, f"the summary cannot be read ({type(exc).__name__}: {exc})"
    reason = _complete_summary(summary)
    return (summary, "") if not reason else (None, reason)


_MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_RECORD_HEAD = struct.Struct("<BQ")  # opcode, length
_OP_MESSAGE = 0x05


def _chunk_records(f: BinaryIO, offset: int) -> bytes:
    """The decompressed records of the chunk at ``offset``, its CRC checked (by ``mcap``'s own code)."""
    f.seek(offset + 1 + 8)
    stream, size = get_chunk_data_stream(Chunk.read(ReadDataStream(f)), validate_crc=True)
    return stream.read(size)


def _indexed_messages(
    f: BinaryIO, summary: Summary, topics: set[str] | None, start: int | None, end: int | None
) -> Iterator[tuple[Schema | None, Channel, Message]]:
    """What ``mcap``'s ``SeekingReader.iter_messages(topics, log_time_order=True, starting_at=start,
    ending_before=end)`` yields, in the same order, CRCs checked: (log time, chunk offset, place in the chunk).

    The library parses every record of a chunk into an object through a byte stream and orders messages by a
    Python comparison; here a chunk's records are sliced out of its bytes and ordered by tuples. Same chunks
    (those the chunk index says meet the range and the topics), same filter, same errors (a damaged chunk
    raises when it is reached, after every message ordered before it)."""
    wanted = None if topics is None else {cid for cid, ch in summary.channels.items() if ch.topic in topics}
    heap: list[tuple] = []
    for i, ci in enumerate(summary.chunk_indexes):
        if start is not None and ci.message_end_time < start:
            continue
        if end is not None and ci.message_start_time >= end:
            continue
        if wanted is not None and ci.message_index_offsets and wanted.isdisjoint(ci.message_index_offsets):
            continue
        heap.append((ci.message_start_time, ci.chunk_start_offset, -1, i, None))
    heapq.heapify(heap)
    chunk_indexes = summary.chunk_indexes
    lo = -1 if start is None else start
    hi = 1 << 64 if end is None else end
    unpack_record, unpack_message = _RECORD_HEAD.unpack_from, _MESSAGE_HEAD.unpack_from
    while heap:
        item = heapq.heappop(heap)
        if item[2] >= 0:
            yield item[4]
            continue
        offset = chunk_indexes[item[3]].chunk_start_offset
        data = _chunk_records(f, offset)
        pos, size, index = 0, len(data), 0
        while pos < size:
            op, length = unpack_record(data, pos)
            if op == _OP_MESSAGE:
                cid, seq, log_time, publish_time = unpack_message(data, pos + 9)
                if (wanted is None or cid in wanted) and lo <= log_time < hi:
                    channel = summary.channels[cid]
                    schema = summary.schemas[channel.schema_id] if channel.schema_id else None
                    msg = Message(channel_id=cid, sequence=seq, log_time=log_time, publish_time=publish_time,
                                  data=data[pos + 31 : pos + 9 + length])
                    heapq.heappush(heap, (log_time, offset, index, 0, (schema, channel, msg)))
            pos += 9 + length
            index += 1
        if pos != size:
            raise McapError(f"the chunk at byte {offset} ends inside a record")


def iter_messages(
    path: Path,
    topics: Iterable[str] | None,
    report: ReadReport,
    *,
    log_time_order: bool = True,
    time_range: tuple[int | None, int | None] | None = None,
    warn_topics: Iterable[str] | None = None,
) -> Iterator[tuple[Schema | None, Channel, Message]]:
    """Yield (schema, channel, message) for ``topics`` (None = all), salvaging damaged files.

    Args:
        path: the MCAP file; checked with :func:`check_mcap_file` first.
        topics: topics to read, or None for all.
        report: filled in with the reader used, truncation and the number of messages read.
        log_time_order: order by log time. With the non-seeking fallback, file order is used instead
            (sorting would hold the whole log in memory); the pipeline does not depend on the order.
        time_range: only messages with ``start <= log_time < end`` (None: open), read in log-time order by the
            seeking reader through the chunk index (only the chunks that meet the range are read). Needs a
            complete summary: raises ValueError without one.
        warn_topics: the topics a salvage warning names and counts (default: ``topics``), for a reader that
            reads more topics than it reports on.
    """
    check_mcap_file(path)
    wanted = None if topics is None else set(topics)
    named = wanted if warn_topics is None else set(warn_topics)
    summary, reason = read_summary(path)
    if time_range is not None and summary is None:
        raise ValueError(f"{path}: a time range needs the summary's chunk index ({reason})")
    with path.open("rb") as f:
        if time_range is not None:
            report.reader = "seeking (time range)"
            it: Iterator = _indexed_messages(f, summary, wanted, *time_range)
        elif summary is not None and log_time_order:
            report.reader = "seeking"
            it = _indexed_messages(f, summary, wanted, None, None)
        elif summary is not None:
            # File order: the non-seeking reader yields chunk by chunk. (The seeking reader in file order
            # queues every chunk before the first message, holding the whole log in memory.)
            report.reader = "non-seeking (file order)"
            it = NonSeekingReader(f, validate_crcs=True).iter_messages(topics=wanted, log_time_order=False)
        else:
            report.reader = "non-seeking"
            report.fallback_reason = reason
            it = NonSeekingReader(f, validate_crcs=True).iter_messages(topics=wanted, log_time_order=False)
        read_here = 0  # messages of the named topics
        while True:
            try:
                item = next(it)
            except StopIteration:
                return
            except DAMAGE_ERRORS as exc:
                offset = f.tell()
                report.truncated = True
                report.damage = f"{type(exc).__name__}: {exc}".strip().rstrip(":")
                which = "of every topic" if named is None else "of " + ", ".join(sorted(named))
                report.warn(
                    f"{path}: damaged or truncated near byte {offset} ({report.damage}); salvaged "
                    f"{read_here} messages {which} from the complete chunks before it"
                )
                return
            if named is None or item[1].topic in named:
                read_here += 1
            report.messages_read += 1
            yield item


def iter_all_records_for_copy(path: Path) -> Iterator[object]:
    """Every record of a file in file order (for the byte-for-byte copy of the annotated MCAP)."""
    from mcap.stream_reader import StreamReader

    check_mcap_file(path)
    with path.open("rb") as f:
        yield from StreamReader(f, validate_crcs=True, skip_magic=False).records
