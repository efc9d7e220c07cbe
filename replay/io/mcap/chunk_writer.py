"""An MCAP writer that takes another file's chunk records as they are, beside chunks of its own.

``mcap``'s ``Writer`` has no way to add a chunk that is already compressed: every message goes through its chunk
builder and is compressed again. :class:`ChunkFileWriter` writes the records itself with ``mcap``'s record
classes: a copied chunk keeps its compressed bytes (only its header's message times are restated from its
records), and gets message indexes built from its records; the writer's own messages are gathered into chunks
compressed with zstd at mcap's level (3). The summary is rebuilt from what was written: every schema and channel
registered, statistics, chunk, attachment and metadata indexes, summary offsets, and a footer whose CRC covers
the summary, as mcap's writer does (the data section's CRC is 0: not computed, as mcap's writer leaves it).
"""

from __future__ import annotations

import struct
from collections import defaultdict
from dataclasses import dataclass
from typing import BinaryIO

import numpy as np
import zstandard
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Attachment, AttachmentIndex, Channel, ChunkIndex, DataEnd, Footer, Header, Metadata, MetadataIndex, Schema,
    Statistics, SummaryOffset,
)

from replay.io.mcap.crc import crc32
from replay.io.mcap.records import MCAP_MAGIC

_RECORD = struct.Struct("<BQ")
_MESSAGE = struct.Struct("<BQHIQQ")  # opcode, length, channel id, sequence, log time, publish time
_CHUNK_HEAD = struct.Struct("<QQQII")  # start, end, uncompressed size, uncompressed crc, compression length
_INDEX_ENTRY = np.dtype([("log_time", "<u8"), ("offset", "<u8")])
ZSTD_LEVEL = 1


@dataclass(frozen=True)
class ChunkMessages:
    """Where the messages of one chunk's records are: (n,) channel ids, log times and byte offsets in the
    decompressed records, in record order."""

    channel_id: np.ndarray
    log_time: np.ndarray
    offset: np.ndarray

    @property
    def n(self) -> int:
        """Number of messages."""
        return int(self.channel_id.shape[0])


def message_indexes(msgs: ChunkMessages, at: int) -> tuple[bytes, dict[int, int]]:
    """The Message Index records of one chunk, one per channel (in channel id order, entries in record order),
    and the file offset of each when they start at byte ``at``."""
    if not msgs.n:
        return b"", {}
    order = np.argsort(msgs.channel_id, kind="stable")
    cids = msgs.channel_id[order]
    entries = np.empty(msgs.n, _INDEX_ENTRY)
    entries["log_time"] = msgs.log_time[order]
    entries["offset"] = msgs.offset[order]
    starts = np.flatnonzero(np.r_[True, cids[1:] != cids[:-1]])
    ends = np.r_[starts[1:], msgs.n]
    parts: list[bytes] = []
    offsets: dict[int, int] = {}
    for s, e in zip(starts.tolist(), ends.tolist()):  # one record per channel of the chunk
        cid = int(cids[s])
        offsets[cid] = at
        body = entries[s:e].tobytes()
        head = _RECORD.pack(Opcode.MESSAGE_INDEX, 6 + len(body)) + struct.pack("<HI", cid, len(body))
        parts += [head, body]
        at += len(head) + len(body)
    return b"".join(parts), offsets


class ChunkFileWriter:
    """Writes an MCAP file from copied chunk records and messages of its own.

    Args:
        f: the output, open for binary writing at its start.
        chunk_size: the writer's own chunks are closed once their records reach this many bytes.
        level: the zstd level of the writer's own chunks.
    """

    def __init__(self, f: BinaryIO, chunk_size: int = 4 * 1024 * 1024, level: int = ZSTD_LEVEL) -> None:
        self._f = f
        self._pos = 0
        self._chunk_size = chunk_size
        self._zstd = zstandard.ZstdCompressor(level=level)
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self._chunk_indexes: list[ChunkIndex] = []
        self._attachment_indexes: list[AttachmentIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._counts: dict[int, int] = defaultdict(int)
        self.message_count = 0
        self._start: int | None = None
        self._end = 0
        self._pending: list[tuple[int, int, int, int, bytes]] = []  # (log time, channel, sequence, publish, data)
        self._pending_bytes = 0

    def _write(self, *parts: bytes | memoryview) -> None:
        for p in parts:
            self._f.write(p)
            self._pos += len(p)

    def _record(self, rec: object) -> int:
        """Write one of mcap's records; returns its offset."""
        b = RecordBuilder()
        rec.write(b)  # type: ignore[attr-defined]
        at = self._pos
        self._write(b.end())
        return at

    def start(self, profile: str, library: str) -> None:
        """The magic and the Header record."""
        self._write(MCAP_MAGIC)
        self._record(Header(profile=profile, library=library))

    def add_schema(self, schema: Schema, raw: bytes | None = None) -> None:
        """Write a Schema record in the data section (``raw``: its bytes as they are, else built) and repeat it in
        the summary."""
        self.schemas.setdefault(schema.id, schema)
        if raw is None:
            self._record(schema)
        else:
            self._write(raw)

    def add_channel(self, channel: Channel, raw: bytes | None = None) -> None:
        """Write a Channel record in the data section (as :meth:`add_schema`) and repeat it in the summary."""
        self.channels.setdefault(channel.id, channel)
        if raw is None:
            self._record(channel)
        else:
            self._write(raw)

    def note_schema(self, schema: Schema) -> None:
        """Repeat in the summary a schema that a copied chunk defines."""
        self.schemas.setdefault(schema.id, schema)

    def note_channel(self, channel: Channel) -> None:
        """Repeat in the summary a channel that a copied chunk defines."""
        self.channels.setdefault(channel.id, channel)

    def _count(self, msgs: ChunkMessages) -> None:
        if not msgs.n:
            return
        ids, n = np.unique(msgs.channel_id, return_counts=True)
        for cid, c in zip(ids.tolist(), n.tolist()):
            self._counts[cid] += c
        self.message_count += msgs.n
        lo, hi = int(msgs.log_time.min()), int(msgs.log_time.max())
        self._start = lo if self._start is None else min(self._start, lo)
        self._end = max(self._end, hi)

    def add_chunk(self, head: bytes, payload: bytes | memoryview, compression: str, size: int, msgs: ChunkMessages) -> None:
        """Write a Chunk record from its fields up to the records' length (``head``), its records as stored
        (``payload``, of ``size`` bytes uncompressed) and where its messages are; then its message indexes."""
        at = self._pos
        length = len(head) + 8 + len(payload)
        self._write(_RECORD.pack(Opcode.CHUNK, length), head, struct.pack("<Q", len(payload)), payload)
        index, offsets = message_indexes(msgs, self._pos)
        self._write(index)
        start, end = _CHUNK_HEAD.unpack_from(head)[:2]
        self._chunk_indexes.append(ChunkIndex(
            message_start_time=start, message_end_time=end, chunk_start_offset=at, chunk_length=9 + length,
            message_index_offsets=offsets, message_index_length=len(index), compression=compression,
            compressed_size=len(payload), uncompressed_size=size,
        ))
        self._count(msgs)

    def copy_chunk(self, body: bytes, msgs: ChunkMessages) -> None:
        """Write a Chunk record of another file as it is: its compressed records untouched, its message times
        restated from ``msgs`` (the messages of its records, checked by the caller)."""
        _, _, size, crc, name_len = _CHUNK_HEAD.unpack_from(body)
        compression = bytes(body[_CHUNK_HEAD.size : _CHUNK_HEAD.size + name_len]).decode()
        at = _CHUNK_HEAD.size + name_len
        (n,) = struct.unpack_from("<Q", body, at)
        start, end = (int(msgs.log_time.min()), int(msgs.log_time.max())) if msgs.n else (0, 0)
        head = _CHUNK_HEAD.pack(start, end, size, crc, name_len) + body[_CHUNK_HEAD.size : at]
        self.add_chunk(head, memoryview(body)[at + 8 : at + 8 + n], compression, size, msgs)

    def add_message(self, channel_id: int, log_time: int, publish_time: int, sequence: int, data: bytes,
                    flush: bool = True) -> None:
        """A message for the writer's own chunks: written by :meth:`flush_chunk`, or (``flush``) once they reach the
        chunk size."""
        self._pending.append((log_time, channel_id, sequence, publish_time, data))
        self._pending_bytes += 31 + len(data)
        if flush and self._pending_bytes >= self._chunk_size:
            self.flush_chunk()

    def flush_chunk(self) -> None:
        """Write the pending messages in log-time order (stable), cut into chunks of about the chunk size: one
        after another, their log-time ranges do not overlap."""
        if not self._pending:
            return
        pending = sorted(self._pending, key=lambda m: m[0])
        self._pending, self._pending_bytes = [], 0
        start = held = 0
        for i, m in enumerate(pending):
            held += 31 + len(m[4])
            if held >= self._chunk_size:
                self._own_chunk(pending[start : i + 1])
                start, held = i + 1, 0
        if start < len(pending):
            self._own_chunk(pending[start:])

    def _own_chunk(self, pending: list[tuple[int, int, int, int, bytes]]) -> None:
        """One chunk of the writer's own messages, in the order given."""
        parts: list[bytes] = []
        n = len(pending)
        cids = np.empty(n, np.uint16)
        times = np.empty(n, np.uint64)
        offsets = np.empty(n, np.uint64)
        at = 0
        for i, (lt, cid, seq, pt, data) in enumerate(pending):  # per message of the writer's own (few, large)
            parts.append(_MESSAGE.pack(Opcode.MESSAGE, 22 + len(data), cid, seq, lt, pt))
            parts.append(data)
            cids[i], times[i], offsets[i] = cid, lt, at
            at += 31 + len(data)
        records = b"".join(parts)
        payload = self._zstd.compress(records)
        msgs = ChunkMessages(cids, times, offsets)
        head = _CHUNK_HEAD.pack(int(times.min()), int(times.max()), len(records), crc32(records), 4) + b"zstd"
        self.add_chunk(head, payload, "zstd", len(records), msgs)

    def add_attachment(self, create_time: int, log_time: int, name: str, media_type: str, data: bytes) -> None:
        """An Attachment record, indexed in the summary."""
        self.flush_chunk()
        at = self._record(Attachment(create_time=create_time, log_time=log_time, name=name, media_type=media_type, data=data))
        self._attachment_indexes.append(AttachmentIndex(
            offset=at, length=self._pos - at, create_time=create_time, log_time=log_time, data_size=len(data),
            name=name, media_type=media_type,
        ))

    def add_metadata(self, name: str, metadata: dict[str, str]) -> None:
        """A Metadata record, indexed in the summary."""
        self.flush_chunk()
        at = self._record(Metadata(name=name, metadata=metadata))
        self._metadata_indexes.append(MetadataIndex(offset=at, length=self._pos - at, name=name))

    def finish(self) -> None:
        """The pending chunk, DataEnd, the summary section, the summary offsets, the footer and the magic."""
        self.flush_chunk()
        self._record(DataEnd(data_section_crc=0))
        summary_start = self._pos
        groups: list[tuple[int, list]] = [
            (Opcode.SCHEMA, [self.schemas[k] for k in sorted(self.schemas)]),
            (Opcode.CHANNEL, [self.channels[k] for k in sorted(self.channels)]),
            (Opcode.STATISTICS, [self._statistics()]),
            (Opcode.CHUNK_INDEX, self._chunk_indexes),
            (Opcode.ATTACHMENT_INDEX, self._attachment_indexes),
            (Opcode.METADATA_INDEX, self._metadata_indexes),
        ]
        b = RecordBuilder()
        offsets = []
        for op, recs in groups:
            if not recs:
                continue
            start = b.count
            for r in recs:
                r.write(b)
            offsets.append(SummaryOffset(group_opcode=op, group_start=summary_start + start, group_length=b.count - start))
        offset_start = summary_start + b.count
        for o in offsets:
            o.write(b)
        summary = b.end()
        crc = crc32(struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_start, offset_start), crc32(summary))
        self._write(summary)
        self._record(Footer(summary_start=summary_start, summary_offset_start=offset_start, summary_crc=crc))
        self._write(MCAP_MAGIC)

    def _statistics(self) -> Statistics:
        return Statistics(
            message_count=self.message_count, schema_count=len(self.schemas), channel_count=len(self.channels),
            attachment_count=len(self._attachment_indexes), metadata_count=len(self._metadata_indexes),
            chunk_count=len(self._chunk_indexes), message_start_time=self._start or 0, message_end_time=self._end,
            channel_message_counts={k: self._counts[k] for k in sorted(self._counts)},
        )
