"""MCAP records framed by their lengths: the data section in file order, a chunk's records, the summary.

Every record is ``<opcode><uint64 length><body>``. Reading by the frame (rather than field by field from a
stream, as ``mcap``'s ``StreamReader`` does) is what lets a damaged file be read honestly:

* a record whose length runs past the end of the file is where reading stops, at its own byte offset: the file
  is truncated (it does not end with the MCAP magic) or the length is wrong (it does);
* a record whose frame is intact but whose fields are wrong (a chunk that fails its CRC or does not decompress,
  a channel record whose strings overrun it) is skipped whole, and the records after it are read;
* extra bytes after a record's fields (the specification lets records grow) are skipped without a word.

The fields are parsed by ``mcap``'s own record classes, from the record's bytes alone, except for messages and
chunks, which are sliced here (the bulk of a log). Files are opened by :mod:`replay.io.mcap.source`: everything
here reads an open file or bytes.
"""

from __future__ import annotations

import io
import struct
from collections.abc import Iterator
from dataclasses import dataclass
from typing import BinaryIO

import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError, UnsupportedCompressionError
from mcap.records import (
    AttachmentIndex, Channel, ChunkIndex, Message, MetadataIndex, Schema, Statistics,
)
from mcap.summary import Summary

from replay.io.mcap.crc import crc32

MCAP_MAGIC = b"\x89MCAP0\r\n"

OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06
OP_CHUNK_INDEX, OP_ATTACHMENT, OP_ATTACHMENT_INDEX, OP_STATISTICS = 0x08, 0x09, 0x0A, 0x0B
OP_METADATA, OP_METADATA_INDEX, OP_DATA_END = 0x0C, 0x0D, 0x0F
RECORD_NAMES = {
    0x01: "Header", 0x02: "Footer", 0x03: "Schema", 0x04: "Channel", 0x05: "Message", 0x06: "Chunk",
    0x07: "MessageIndex", 0x08: "ChunkIndex", 0x09: "Attachment", 0x0A: "AttachmentIndex", 0x0B: "Statistics",
    0x0C: "Metadata", 0x0D: "MetadataIndex", 0x0E: "SummaryOffset", 0x0F: "DataEnd",
}

RECORD_HEAD = struct.Struct("<BQ")  # opcode, length
MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_CHUNK_HEAD = struct.Struct("<QQQII")  # start, end, uncompressed size, uncompressed crc, compression length
_FOOTER = struct.Struct("<BQQQI")  # opcode, length, summary start, summary offset start, summary crc
FOOTER_SIZE = _FOOTER.size  # 29


class RecordError(McapError):
    """A record whose length or fields are wrong."""


class FrameError(RecordError):
    """A chunk record that is not where, or not the size, its chunk index says."""


class SkippedRecord(RecordError):
    """A record outside the chunks whose frame is intact but whose fields are wrong, left out of a copy."""

    def __init__(self, record: str, cause: BaseException) -> None:
        super().__init__(f"{type(cause).__name__}: {cause}")
        self.record = record


class ChunkCRCError(McapError):
    """A chunk's records do not match its CRC."""


class DataCRCError(McapError):
    """The data section does not match the CRC of its DataEnd record."""


class _Body(ReadDataStream):
    """One record's bytes, read by ``mcap``'s record classes; reading past them raises instead of returning less."""

    def __init__(self, body: bytes, name: str) -> None:
        super().__init__(io.BytesIO(body))
        self._name, self._size = name, len(body)

    def read(self, length: int) -> bytes:
        if length > self._size - self._count:  # (before reading: a length past 2**63 cannot even be asked for)
            raise RecordError(f"the {self._name} record's fields run past its {self._size} bytes")
        data = self._stream.read(length)
        self._count += len(data)
        return data


def parse(cls, body: bytes):  # noqa: ANN001, ANN201 - an mcap record class and its record
    """``cls.read`` (an ``mcap`` record class) of one record's bytes; extra bytes after its fields are ignored."""
    return cls.read(_Body(body, cls.__name__))


def parse_message(body: bytes | memoryview, at: int = 0, length: int | None = None) -> Message:
    """The Message record whose bytes are ``body[at : at + length]``."""
    n = len(body) - at if length is None else length
    if n < MESSAGE_HEAD.size:
        raise RecordError(f"a Message record of {n} bytes is shorter than its {MESSAGE_HEAD.size} bytes of fields")
    cid, seq, log_time, publish_time = MESSAGE_HEAD.unpack_from(body, at)
    return Message(channel_id=cid, sequence=seq, log_time=log_time, publish_time=publish_time,
                   data=bytes(body[at + MESSAGE_HEAD.size : at + n]))


def chunk_span(body: bytes) -> tuple[int, int] | None:
    """The (first, last) message log time a Chunk record's bytes state, if they are long enough to hold them."""
    return struct.unpack_from("<QQ", body) if len(body) >= 16 else None


def chunk_data(body: bytes) -> bytes:
    """The records of a Chunk record's bytes, decompressed and checked against its size and CRC.

    Raises:
        RecordError: the fields do not fit the record, or the records are not the size the chunk states.
        UnsupportedCompressionError: a compression uqreplay cannot decompress (not damage).
        ChunkCRCError: the records do not match the chunk's CRC.
        zstandard.ZstdError, RuntimeError (lz4): compressed data that does not decompress.
    """
    if len(body) < _CHUNK_HEAD.size:
        raise RecordError(f"a Chunk record of {len(body)} bytes is shorter than its fields")
    _, _, size, crc, name_len = _CHUNK_HEAD.unpack_from(body)
    at = _CHUNK_HEAD.size + name_len
    if at + 8 > len(body):
        raise RecordError("the chunk's compression name runs past the record")
    compression = body[_CHUNK_HEAD.size : at].decode()
    (n,) = struct.unpack_from("<Q", body, at)
    at += 8
    if n > len(body) - at:
        raise RecordError(f"the chunk's records ({n} bytes) run past the record ({len(body) - at} bytes left)")
    if compression == "":
        records = body[at : at + n]
    elif compression == "zstd":
        records = _zstd_records(memoryview(body)[at : at + n], size)
    elif compression == "lz4":
        records = _lz4_records(memoryview(body)[at : at + n], size)
    else:
        raise UnsupportedCompressionError(repr(compression))
    if len(records) != size:
        got = f"more than {size}" if len(records) > size else str(len(records))
        raise RecordError(f"the chunk's records are {got} bytes once decompressed, not the {size} it states")
    if crc:
        actual = crc32(records)
        if actual != crc:
            raise ChunkCRCError(f"the chunk's CRC does not match: {crc:#010x} in the file, {actual:#010x} computed")
    return records


# A chunk is decompressed in one call, into a buffer of the size it states, only when its compressed frame states
# the same size and the ratio is plausible; else in blocks of this size, never more than the chunk states (plus one
# byte, to see that there is more). Both decompressors size their one-call output by the frame's own header.
_BLOCK_OUT = 1 << 20
_PLAUSIBLE_RATIO = 256


def _one_call(framed: int, size: int, n: int) -> bool:
    """Whether a frame of ``n`` bytes stating ``framed`` bytes (-1: it does not say) may be decompressed in one
    call into a buffer of the chunk's ``size``; raises when the two sizes disagree (one of them is wrong)."""
    if framed >= 0 and framed != size:
        raise RecordError(f"the chunk states {size} bytes of records, its compressed frame {framed}")
    return framed == size and size <= _PLAUSIBLE_RATIO * n + _BLOCK_OUT


def _in_blocks(more, size: int) -> bytes:  # noqa: ANN001 - more(n): up to n more bytes, b"" at the end
    """What ``more`` gives, in blocks, up to ``size`` + 1 bytes: memory grows with what comes out, never with
    what a damaged size field says."""
    parts: list[bytes] = []
    total = 0
    while total <= size:
        block = more(min(_BLOCK_OUT, size + 1 - total))
        if not block:
            break
        parts.append(block)
        total += len(block)
    return b"".join(parts)  # (joined once: a bytearray grown block by block was 2.7x slower)


def _zstd_records(frame: memoryview, size: int) -> bytes:
    """A zstd chunk's records (``zstandard.decompress`` allocates by the frame header's content size, whatever
    limit it is given, and by the limit when the header has none)."""
    if _one_call(zstandard.frame_content_size(frame), size, len(frame)):
        return zstandard.decompress(frame, max_output_size=size)
    return _in_blocks(zstandard.ZstdDecompressor().stream_reader(frame).read, size)


def _lz4_records(frame: memoryview, size: int) -> bytes:
    """An lz4 chunk's records (``lz4.frame.decompress`` allocates by the frame header's content size, and
    ``max_length`` by itself)."""
    try:
        import lz4.frame
    except ImportError:
        raise UnsupportedCompressionError("lz4 (install the lz4 package)") from None
    framed = lz4.frame.get_frame_info(frame)["content_size"] or -1  # 0: the header does not say
    if _one_call(framed, size, len(frame)):
        return lz4.frame.decompress(frame)
    d = lz4.frame.LZ4FrameDecompressor()
    first = [bytes(frame)]

    def more(k: int) -> bytes:
        return b"" if d.eof else d.decompress(first.pop() if first else b"", max_length=k)

    return _in_blocks(more, size)


def ends_with_footer(f: BinaryIO, size: int) -> bool:
    """Whether the file ends with a Footer record and the MCAP magic (else it is cut short, or its end is wrong)."""
    if size < len(MCAP_MAGIC) * 2 + FOOTER_SIZE:
        return False
    f.seek(size - len(MCAP_MAGIC) - FOOTER_SIZE)
    tail = f.read(FOOTER_SIZE + len(MCAP_MAGIC))
    return tail[FOOTER_SIZE:] == MCAP_MAGIC and tail[0] == OP_FOOTER and RECORD_HEAD.unpack_from(tail)[1] == FOOTER_SIZE - 9


@dataclass
class Stop:
    """Where and why a read of the records stopped before the end of the data section."""

    code: str  # "truncated" or "bad-record"
    offset: int  # the byte where the record that could not be read starts
    detail: str


READ_OPS = frozenset({OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK})  # what a read of messages needs
_BLOCK = 1 << 20


class RecordStream:
    """The data section's records of the opcodes ``ops`` in file order, as (opcode, byte offset, its bytes).

    The other records are passed over in blocks (their bytes still count in the data section's CRC, but are not
    held in memory: an attachment, or a length that a flipped bit made huge, costs no memory). Iteration ends at
    the DataEnd record (or a Footer, in a file without one), or where a record cannot be framed: then
    :attr:`stop` says where and why. The data section's CRC is computed on the way and compared with DataEnd's:
    :attr:`data_crc` holds the mismatch (expected, computed), or None.
    """

    def __init__(self, f: BinaryIO, size: int, ops: frozenset[int] = READ_OPS) -> None:
        self._f = f
        self.size = size
        self._ops = ops
        self.stop: Stop | None = None
        self.data_crc: tuple[int, int] | None = None
        self.reached_end = False  # the DataEnd (or Footer) record was read

    def __iter__(self) -> Iterator[tuple[int, int, bytes]]:
        f, size = self._f, self.size
        f.seek(0)
        head = f.read(len(MCAP_MAGIC))
        crc = crc32(head)
        pos = len(head)
        unpack = RECORD_HEAD.unpack
        while True:
            head = f.read(9)
            if len(head) < 9:
                self._stopped(pos, f"the file ends at byte {size}, " + (
                    f"inside the opcode and length of the record at byte {pos}" if head else "before the end of its data section"))
                return
            op, length = unpack(head)
            left = size - pos - 9
            if op == 0:
                self._stopped(pos, f"byte {pos} holds opcode 0x00, which no record has")
                return
            if length > left:
                name = RECORD_NAMES.get(op, f"opcode {op:#04x}")
                self._stopped(pos, f"the {name} record at byte {pos} states {length} bytes, but " + (
                    f"{left} are left before the end of the file" if left >= 0 else "the file ends inside its length"))
                return
            if op not in self._ops and op not in (OP_DATA_END, OP_FOOTER):
                crc = crc32(head, crc)
                for _ in range(0, length, _BLOCK):
                    crc = crc32(f.read(min(_BLOCK, pos + 9 + length - f.tell())), crc)
                pos += 9 + length
                continue
            body = f.read(length)
            if op in (OP_DATA_END, OP_FOOTER):
                if op == OP_DATA_END and len(body) >= 4:
                    (expected,) = struct.unpack_from("<I", body)
                    if expected and expected != crc:
                        self.data_crc = (expected, crc)
                self.reached_end = True
                return
            crc = crc32(body, crc32(head, crc))
            yield op, pos, body
            pos += 9 + length

    def complete_tail(self) -> bool:
        """Whether the file ends with its footer and the MCAP magic."""
        return ends_with_footer(self._f, self.size)

    def _stopped(self, offset: int, detail: str) -> None:
        """Reading stops at ``offset``: a truncated file, unless its end (footer and magic) is intact; then a
        record's length before it, or the bytes there, are wrong."""
        if self.complete_tail():
            self.stop = Stop("bad-record", offset, detail + ": a record length before it, or these bytes, are wrong")
        else:
            self.stop = Stop("truncated", offset, detail)


@dataclass(frozen=True)
class SummaryRead:
    """A file's summary section as read: the records, or None and why (``damaged`` when bytes are wrong)."""

    summary: Summary | None
    reason: str = ""
    damaged: bool = False


def read_summary_section(f: BinaryIO, size: int) -> SummaryRead:
    """The summary section of the file ``f`` (of ``size`` bytes), its CRC checked, or why there is none."""
    if not ends_with_footer(f, size):
        return SummaryRead(None, "the file does not end with an MCAP footer")
    footer_at = size - len(MCAP_MAGIC) - FOOTER_SIZE
    f.seek(footer_at)
    footer = f.read(FOOTER_SIZE)
    _, _, start, _, crc = _FOOTER.unpack(footer)
    if start == 0:
        return SummaryRead(None, "the file has no summary section")
    if not len(MCAP_MAGIC) < start <= footer_at:
        return SummaryRead(None, f"the footer's summary start, byte {start}, is outside the file", True)
    f.seek(start)
    section = f.read(footer_at - start)
    if crc:
        actual = crc32(footer[: FOOTER_SIZE - 4], crc32(section))  # up to the CRC field itself
        if actual != crc:
            return SummaryRead(None, f"its CRC does not match: {crc:#010x} in the footer, {actual:#010x} computed", True)
    try:
        summary = _parse_summary(section, start)
    except (McapError, struct.error, ValueError) as exc:
        return SummaryRead(None, f"{type(exc).__name__}: {exc}", True)
    return SummaryRead(summary)


_SUMMARY_CLASSES = {
    OP_SCHEMA: Schema, OP_CHANNEL: Channel, OP_CHUNK_INDEX: ChunkIndex, OP_ATTACHMENT_INDEX: AttachmentIndex,
    OP_STATISTICS: Statistics, OP_METADATA_INDEX: MetadataIndex,
}


def _parse_summary(section: bytes, start: int) -> Summary:
    """The records of a summary section (the summary offset records are skipped); raises on a bad record."""
    summary = Summary()
    pos, n = 0, len(section)
    while pos < n:
        if pos + 9 > n:
            raise RecordError(f"the summary ends inside a record at byte {start + pos}")
        op, length = RECORD_HEAD.unpack_from(section, pos)
        if length > n - pos - 9:
            raise RecordError(f"the summary's record at byte {start + pos} runs past the summary")
        cls = _SUMMARY_CLASSES.get(op)
        if cls is not None:
            rec = parse(cls, section[pos + 9 : pos + 9 + length])
            if op == OP_SCHEMA:
                summary.schemas[rec.id] = rec
            elif op == OP_CHANNEL:
                summary.channels[rec.id] = rec
            elif op == OP_CHUNK_INDEX:
                if rec.chunk_length < 9 or rec.chunk_start_offset < len(MCAP_MAGIC) or rec.chunk_start_offset + rec.chunk_length > start:
                    raise RecordError(f"a chunk index points at bytes {rec.chunk_start_offset} to "
                                      f"{rec.chunk_start_offset + rec.chunk_length}, outside the data section")
                summary.chunk_indexes.append(rec)
            elif op == OP_ATTACHMENT_INDEX:
                summary.attachment_indexes.append(rec)
            elif op == OP_METADATA_INDEX:
                summary.metadata_indexes.append(rec)
            else:
                summary.statistics = rec
        pos += 9 + length
    return summary
