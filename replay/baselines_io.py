"""Copy a log record for record and add one channel: how ``uqreplay predict`` writes its output.

The input's schemas, channels, messages (log_time, publish_time, sequence, data), attachments and metadata
records are copied unchanged in file order (read with :func:`replay.io.mcap_source.iter_all_records_for_copy`,
as the annotator does); only the numeric ids are new. The added messages are merged in by log time with
``heapq.merge``: the input is streamed, never loaded whole.
"""

from __future__ import annotations

import heapq
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

from mcap.records import Attachment, Channel, DataEnd, Footer, Header, Message, Metadata, Schema
from mcap.writer import CompressionType, Writer

from replay import __version__
from replay.errors import InputError, LogFormatError
from replay.io.atomic import atomic_path
from replay.io.mcap_source import DAMAGE_ERRORS, check_mcap_file, iter_all_records_for_copy
from replay.io.native_writer import INDEXES
from replay.io.schemas import schema_bytes


@dataclass(frozen=True)
class NewChannel:
    """The channel added to the copy (a native JSON channel)."""

    topic: str
    schema: str
    metadata: dict[str, str]


@dataclass
class CopyReport:
    """What the copy wrote."""

    original_messages: int = 0
    new_messages: int = 0
    truncated: str = ""


# Merge items: (log_time, source, seq, channel id or -1 for the new channel, publish_time, sequence, data).
_Item = tuple[int, int, int, int, int, int, bytes]


def _originals(path: Path, w: Writer, topic: str, report: CopyReport) -> Iterator[_Item]:
    records = iter_all_records_for_copy(path)
    schemas: dict[int, int] = {}
    channels: dict[int, int] = {}
    seq = 0
    try:
        first = next(records)
    except DAMAGE_ERRORS as exc:
        raise LogFormatError(f"{path}: cannot read the MCAP header ({type(exc).__name__}: {exc})") from None
    if not isinstance(first, Header):
        raise LogFormatError(f"{path}: the first record is {type(first).__name__}, not an MCAP header")
    while True:
        try:
            rec = next(records)
        except StopIteration:
            return
        except DAMAGE_ERRORS as exc:
            report.truncated = f"{type(exc).__name__}: {exc}"
            return
        if isinstance(rec, (DataEnd, Footer)):
            return  # the summary section only repeats what the data section defined
        if isinstance(rec, Message):
            cid = channels.get(rec.channel_id)
            if cid is None:
                raise LogFormatError(
                    f"{path}: message at log time {rec.log_time} on undefined channel {rec.channel_id}"
                )
            report.original_messages += 1
            yield (rec.log_time, 0, seq, cid, rec.publish_time, rec.sequence, rec.data)
            seq += 1
        elif isinstance(rec, Schema):
            if rec.id not in schemas:
                schemas[rec.id] = w.register_schema(rec.name, rec.encoding, rec.data)
        elif isinstance(rec, Channel):
            if rec.topic == topic:
                raise InputError(f"{path}: already has a channel {topic}; run predict on a log without it")
            if rec.id not in channels:
                if rec.schema_id and rec.schema_id not in schemas:
                    raise LogFormatError(f"{path}: channel {rec.topic} refers to undefined schema {rec.schema_id}")
                sid = schemas.get(rec.schema_id, 0)
                channels[rec.id] = w.register_channel(rec.topic, rec.message_encoding, sid, dict(rec.metadata))
        elif isinstance(rec, Attachment):
            w.add_attachment(rec.create_time, rec.log_time, rec.name, rec.media_type, rec.data)
        elif isinstance(rec, Metadata):
            w.add_metadata(rec.name, dict(rec.metadata))


def copy_with_channel(
    src: Path,
    out: Path,
    channel: NewChannel,
    messages: Iterable[tuple[int, bytes]],
    metadata: tuple[str, dict[str, str]] | None = None,
) -> CopyReport:
    """Write ``out``: every record of ``src`` plus ``messages`` on ``channel``, merged by log time.

    Args:
        src: the input log (only read).
        out: the output (temporary file beside it, renamed when complete; never the input).
        channel: the added channel.
        messages: (log_time_ns, data) in nondecreasing log time.
        metadata: an extra metadata record (name, key/value) for the output.

    Raises:
        InputError: ``src`` is not MCAP, already has ``channel.topic``, or ``out`` is ``src``.
    """
    src, out = Path(src), Path(out)
    check_mcap_file(src)
    report = CopyReport()
    with atomic_path(out, protect=(src,)) as tmp, tmp.open("wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD, index_types=INDEXES)
        w.start(profile=_profile(src), library=f"uqreplay {__version__}")
        new_id: int | None = None

        def register() -> int:
            sid = w.register_schema(channel.schema, "jsonschema", schema_bytes(channel.schema))
            return w.register_channel(channel.topic, "json", sid, dict(channel.metadata))

        added = ((lt, 1, i, -1, lt, i & 0xFFFFFFFF, data) for i, (lt, data) in enumerate(messages))
        for lt, _, _, cid, publish, sequence, data in heapq.merge(_originals(src, w, channel.topic, report), added):
            if cid < 0:
                new_id = register() if new_id is None else new_id  # after the originals' first channels
                cid = new_id
                report.new_messages += 1
            w.add_message(cid, lt, data, publish, sequence)
        if new_id is None:
            register()  # present even when nothing was predicted
        if metadata is not None:
            w.add_metadata(metadata[0], metadata[1])
        w.finish()
    return report


def _profile(path: Path) -> str:
    """The input's MCAP profile (kept in the copy)."""
    records = iter_all_records_for_copy(path)
    try:
        first = next(records, None)
    except DAMAGE_ERRORS:
        return ""
    finally:
        records.close()
    return first.profile if isinstance(first, Header) else ""
