"""Read a log into core types: small channels into memory, prediction channels streamed in batches.

Small channels (map, tracks, the ego, scenario tags) are read first, in one pass. The bulk (predictions) is
read in a second pass that yields :class:`PredictionBatch` of at most ``batch_messages`` messages per
predictor, so memory is bounded by the batch and not by the log.

Both input conventions are read here: native ``uqreplay.*`` JSON (:mod:`replay.io.native`) and ROS 2
Autoware (:mod:`replay.io.ros2.autoware`). A prediction channel whose messages change configuration (number of
steps T, step, first step) yields one predictor key per configuration: the first configuration keeps the
channel's predictor name, later ones get ``[T=..,step=..s]`` appended, and a warning says so.

The map: a native LaneMap message, else the Autoware binary lanelet2 map (``LaneletMapBin.data``) through
:func:`replay.io.lanelet2.map.lane_map_from_bin`, else ``--map FILE.osm``. A binary map that fails to load
without ``--map`` gives a warning, and the run goes on without a map.
"""

from __future__ import annotations

import shutil
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from replay.config import ReadConfig, Role, TimeSource
from replay.errors import InputError, LogFormatError, MissingChannelError
from replay.io.ros2 import autoware
from replay.io import native
from replay.io.channels import ChannelInfo, channels_with, found_text, missing_channel_message, scan_channels, undecodable
from replay.io.mcap.source import ReadReport, iter_messages, read_summary
from replay.io.message_checks import MessageChecks
from replay.io.store.spool import Spool, SpoolWriter, has_room, read_spool
from replay.model import LaneMap, PredictionBatch, PredictorId, ScenarioTags, Tracks
from replay.runtime.parallel import can_fork, default_workers, run_jobs
from replay.runtime.tempfiles import make_temp_dir
from replay.io.track_source import TrackSource

TRACK_SCHEMAS = f"{native.SCHEMA_TRACKS} or autoware_perception_msgs/msg/TrackedObjects"
PREDICTION_SCHEMAS = f"{native.SCHEMA_PREDICTIONS} or autoware_perception_msgs/msg/PredictedObjects"


@dataclass
class LogContents:
    """The small channels of a log, and what is needed to stream its predictions."""

    path: Path
    channels: list[ChannelInfo]
    lane_map: LaneMap | None
    track_source: TrackSource
    tags: ScenarioTags
    report: ReadReport
    warnings: list[str] = field(default_factory=list)
    spool: Spool | None = None  # the prediction messages met by the first pass (see replay.io.store.spool)

    @property
    def tracks(self) -> Tracks:
        """Every agent's whole track (built on first use)."""
        return self.track_source.full()

    @property
    def num_agents(self) -> int:
        """Number of agents with a track (without building the tracks)."""
        return self.track_source.overview().num_agents

    @property
    def prediction_channels(self) -> list[ChannelInfo]:
        """Channels with the predictions role, one per predictor."""
        return channels_with(self.channels, Role.PREDICTIONS)


class _Decoders:
    """One Autoware decoder per channel, built from its schema on first use."""

    def __init__(self) -> None:
        self._by_channel: dict[int, autoware.ChannelDecoder] = {}

    def get(self, schema, channel) -> autoware.ChannelDecoder:
        dec = self._by_channel.get(channel.id)
        if dec is None:
            if schema is None:
                raise LogFormatError(f"topic {channel.topic}: the channel has no schema; uqreplay decodes ROS 2 messages from the schema in the file")
            dec = self._by_channel[channel.id] = autoware.decoder_for(channel.topic, schema)
        return dec


def read_log(
    path: Path,
    cfg: ReadConfig,
    require_predictions: bool = True,
    spool_dir: Path | None = None,
    meanwhile: Callable[[], object] | None = None,
) -> LogContents:
    """Read the channel list and the small channels of ``path``.

    With ``cfg.workers`` > 1, a complete summary and native small channels only, the log is read as
    consecutive log-time ranges on worker processes (:func:`plan_time_shards`, :mod:`replay.runtime.parallel`):
    each spills its tracks to a file of its own, adopted here in order. The result equals a one-process read
    for a log written in time order (the usual case); rows of a log written out of order arrive in another
    order, which only changes which of two rows with the same agent and stamp is kept.

    With ``spool_dir``, the prediction messages met on the way are written there, one spool per range
    (:mod:`replay.io.store.spool`), for :func:`iter_prediction_batches` to read instead of the log: unless the disk
    lacks room, the log is damaged (the second pass then reads the file and reports what it salvaged), or
    the predictions would be read on more processes than the small channels.

    ``meanwhile`` is work for this process while worker processes read every range (see
    :func:`replay.runtime.parallel.run_jobs`); it is not called when the log is read here, in one process.

    Raises:
        MissingChannelError: no track or no prediction channel; lists the channels found and ``--topic``.
        LogFormatError: a malformed message, naming topic, log time and field.
    """
    report = ReadReport(path)
    channels = scan_channels(path, cfg.topics, full_scan=False, report=report)
    tracks_ch = channels_with(channels, Role.TRACKS)
    for role in (Role.TRACKS, Role.PREDICTIONS):
        for c in undecodable(channels, role):
            report.warn(f"{path}: channel {c.topic} ({c.schema_name}) is not read: {c.reason}")
    if not tracks_ch:
        raise MissingChannelError(missing_channel_message(path, channels, Role.TRACKS, TRACK_SCHEMAS, "tracks"))
    if require_predictions and not channels_with(channels, Role.PREDICTIONS):
        raise MissingChannelError(missing_channel_message(path, channels, Role.PREDICTIONS, PREDICTION_SCHEMAS, "predictions"))
    present = {c.topic for c in channels}
    for role, topic in cfg.topics.overrides:
        if topic not in present:
            report.warn(f"{path}: --topic {role.value}={topic}: the log has no channel {topic}; {found_text(channels)}", "missing-topic")
    small = {c.topic: c for c in channels if c.role in (Role.MAP, Role.TRACKS, Role.SCENARIO, Role.EGO)}
    use_log_time = cfg.time_source is TimeSource.LOG
    native_only = all(c.convention != autoware.CONVENTION for c in small.values())
    workers = cfg.workers or default_workers()
    ranges = plan_time_shards(path, list(small), workers) if workers > 1 and native_only and can_fork() else [(None, None)]
    spool_topics = _spool_topics(path, channels, ranges, workers, spool_dir)
    spool_paths = [spool_dir / f"predictions{i:03d}.spool" for i in range(len(ranges))] if spool_topics else []
    spool_channels: dict[int, tuple] = {}
    spool_failed = False
    spool_segments: list[int] = []  # per range, as each writer left it
    if len(ranges) > 1:
        # Consecutive stretches of the log on worker processes: each spills its tracks to a file of its own,
        # adopted here. (Autoware tracks are held in memory: read in one process.)
        spill_dir = make_temp_dir("tracks-")
        try:
            parts = run_jobs(
                lambda i, _: _read_small(
                    path, small, ranges[i], use_log_time, spill_dir / f"tracks{i:03d}.bin",
                    spool_topics, spool_paths[i] if spool_topics else None,
                ),
                len(ranges),
                meanwhile=meanwhile,
            )
            acc = native.TracksAccumulator.merged([p.tracks for p in parts], use_log_time=use_log_time)
        finally:
            shutil.rmtree(spill_dir, ignore_errors=True)
        aw_tracks = autoware.AutowareTracks(use_log_time=use_log_time)
        map_msgs = [m for p in parts for m in p.map_msgs]
        tag_msgs = [m for p in parts for m in p.tag_msgs]
        aw_map = None
        report.reader = f"seeking, {len(ranges)} log-time ranges on as many processes"
        for p in parts:
            for w in p.warnings:
                report.warn(w)
            report.messages_read += p.messages_read
            report.truncated |= p.truncated
            spool_channels.update(p.spool_channels)
            spool_failed |= p.spool_failed
        spool_segments = [p.spool_segments for p in parts] if spool_topics else []
    else:
        acc = native.TracksAccumulator(use_log_time=use_log_time, spill=True)
        aw_tracks = autoware.AutowareTracks(use_log_time=use_log_time)
        writer = SpoolWriter(spool_paths[0]) if spool_topics else None
        try:
            map_msgs, aw_map, tag_msgs = _read_into(path, small, None, report, acc, aw_tracks, writer, spool_topics, spool_channels)
        finally:
            if writer is not None:
                writer.close()
                spool_failed = writer.failed
                spool_segments = [writer.segments]
    spool = Spool(ranges, spool_paths, spool_channels, spool_segments) if spool_topics else None
    if spool is not None and (report.truncated or spool_failed):
        # A damaged log: the second pass reads the file itself, and reports what it salvaged. (Or a spool
        # could not be written: the second pass reads the log.)
        spool.remove()
        spool = None
    lane_map = _load_map(path, map_msgs, aw_map, cfg, report)
    if aw_tracks.num_rows:  # Autoware tracks are held in memory: no windows
        source = TrackSource(lambda: _merge_tracks(acc.build(), aw_tracks.build()))
    else:
        source = TrackSource(acc.build, acc.windows(), acc.overview, acc.at_times())
    if acc.rows + aw_tracks.num_rows == 0:
        raise MissingChannelError(
            f"{path}: track channel {tracks_ch[0].topic} has no readable messages; "
            "check the recording or name another with --topic tracks=NAME"
        )
    if acc.nonfinite_rows:
        report.warn(
            f"{path}: {acc.nonfinite_rows} track rows have NaN or infinite positions (the first at {acc.nonfinite_first} "
            "ns); they count as missing observations (instances around them are partial, or dropped without a start)"
        )
    odd = sorted(f for f in aw_tracks.frames if f not in ("map", ""))
    if odd:
        report.warn(f"{path}: tracks or ego are stamped in frame(s) {', '.join(odd)}, not 'map'; positions are used as given", "frame")
    return LogContents(
        path=path,
        channels=channels,
        lane_map=lane_map,
        track_source=source,
        tags=native.decode_scenario_tags(tag_msgs),
        report=report,
        warnings=list(report.warnings),
        spool=spool,
    )


def _spool_topics(
    path: Path, channels: list[ChannelInfo], ranges: list[tuple[int | None, int | None]], workers: int, spool_dir: Path | None
) -> frozenset[str]:
    """The prediction topics the first pass should spool (none: the second pass reads the log)."""
    topics = frozenset(c.topic for c in channels_with(channels, Role.PREDICTIONS))
    if spool_dir is None or not topics:
        return frozenset()
    spool_dir.mkdir(parents=True, exist_ok=True)
    if len(ranges) == 1 and workers > 1 and can_fork() and len(plan_time_shards(path, sorted(topics), workers)) > 1:
        return frozenset()  # the predictions alone are split over processes: reading them there is faster
    summary, _ = read_summary(path)
    expected = sum(ci.uncompressed_size for ci in summary.chunk_indexes) if summary is not None else 4 * path.stat().st_size
    return topics if has_room(spool_dir, expected) else frozenset()


@dataclass
class _SmallPart:
    """The small channels of one stretch of a log, read on a worker process (picklable)."""

    tracks: native.TracksPart
    map_msgs: list[native.RawMessage]
    tag_msgs: list[native.RawMessage]
    warnings: list[str]
    messages_read: int
    truncated: bool
    spool_channels: dict[int, tuple]
    spool_failed: bool
    spool_segments: int = 0


def _read_small(
    path: Path,
    small: dict[str, ChannelInfo],
    time_range: tuple[int | None, int | None],
    use_log_time: bool,
    spill: Path,
    spool_topics: frozenset[str] = frozenset(),
    spool_path: Path | None = None,
) -> _SmallPart:
    """Read the native small channels of one log-time range (in a worker process), spooling the predictions
    of ``spool_topics`` to ``spool_path``."""
    report = ReadReport(path)
    acc = native.TracksAccumulator(use_log_time=use_log_time, spill_path=spill)
    writer = SpoolWriter(spool_path) if spool_path is not None and spool_topics else None
    channels: dict[int, tuple] = {}
    try:
        map_msgs, _, tag_msgs = _read_into(path, small, time_range, report, acc, None, writer, spool_topics, channels)
    finally:
        if writer is not None:
            writer.close()
    failed = writer is not None and writer.failed
    segments = writer.segments if writer is not None else 0
    return _SmallPart(
        acc.finish(), map_msgs, tag_msgs, report.warnings, report.messages_read, report.truncated, channels, failed, segments
    )


def _read_into(
    path: Path,
    small: dict[str, ChannelInfo],
    time_range: tuple[int | None, int | None] | None,
    report: ReadReport,
    acc: native.TracksAccumulator,
    aw_tracks: autoware.AutowareTracks | None,
    spool: SpoolWriter | None = None,
    spool_topics: frozenset[str] = frozenset(),
    spool_channels: dict[int, tuple] | None = None,
) -> tuple[list[native.RawMessage], tuple[str, bytes] | None, list[native.RawMessage]]:
    """Read the small channels (of ``time_range``; None: the whole file, in file order) into ``acc`` and
    ``aw_tracks``; returns the native map messages, the latest Autoware map and the tag messages.

    With ``spool``, the messages of ``spool_topics`` met on the way are appended to it as they are, and their
    (schema, channel) noted in ``spool_channels``: the order of a topic's messages is the one a read of that
    topic alone gives (file order; or log time, then position in the file).
    """
    decoders = _Decoders()
    map_msgs: list[native.RawMessage] = []
    aw_map: tuple[str, bytes] | None = None
    tag_msgs: list[native.RawMessage] = []
    # File order: bounded memory and no log-time merge of chunks; tracks are sorted when built, and the map
    # kept is the one with the latest log time.
    aw_map_time = -1
    topics = list(small) + (sorted(spool_topics) if spool is not None else [])
    # A salvage warning names and counts the small channels, as without the spool (the second pass reports the
    # predictions it salvaged).
    messages = iter_messages(path, topics, report, log_time_order=False, time_range=time_range, warn_topics=list(small))
    for schema, ch, msg in messages:
        if spool is not None and ch.topic in spool_topics:
            spool.append(ch.id, msg.log_time, msg.data)
            if ch.id not in spool_channels:
                spool_channels[ch.id] = (schema, ch)
            continue
        info = small[ch.topic]
        if info.convention == autoware.CONVENTION:
            dec = decoders.get(schema, ch)
            if dec.kind == autoware.KIND_TRACKED:
                aw_tracks.add_objects(dec.objects(msg.data, msg.log_time), dec.labels, msg.log_time)
            elif dec.kind == autoware.KIND_ODOMETRY:
                aw_tracks.add_ego(dec.odometry(msg.data, msg.log_time), msg.log_time)
            elif dec.kind == autoware.KIND_MAP and msg.log_time >= aw_map_time:
                aw_map_time = msg.log_time
                aw_map = (ch.topic, dec.map_bytes(msg.data, msg.log_time)[1])
            continue
        raw = native.RawMessage(ch.topic, msg.log_time, msg.data)
        role = info.role
        if role is Role.TRACKS:
            acc.add(raw)
        elif role is Role.MAP:
            map_msgs.append(raw)
        elif role is Role.SCENARIO:
            tag_msgs.append(raw)
    return map_msgs, aw_map, tag_msgs


def _load_map(
    path: Path, map_msgs: list[native.RawMessage], aw_map: tuple[str, bytes] | None, cfg: ReadConfig, report: ReadReport
) -> LaneMap | None:
    """The log's map (native, else the lanelet2 binary), else ``--map FILE.osm``; None without either."""
    if map_msgs:
        return native.decode_lane_map(max(map_msgs, key=lambda m: m.log_time_ns))
    failure = ""
    if aw_map is not None:
        topic, data = aw_map
        try:
            from replay.io.lanelet2.map import load_bin_map
        except ImportError as exc:
            failure = f"lanelet2 map support is not available ({exc})"
        else:
            try:
                lane_map, notes = load_bin_map(data, source=f"{topic} in {path}")
            except Exception as exc:  # noqa: BLE001 - any failure of the binary map falls back to --map or no map
                failure = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            else:
                _warn_notes(report, f"{path}: map on {topic}", notes)
                return lane_map
    if cfg.map_file is not None:
        try:
            from replay.io.lanelet2.map import load_osm_map
        except ImportError as exc:
            raise InputError(f"--map {cfg.map_file}: lanelet2 map support is not available ({exc})") from None
        lane_map, notes = load_osm_map(cfg.map_file)
        _warn_notes(report, f"--map {cfg.map_file}", notes)
        return lane_map
    if failure:
        report.warn(
            f"{path}: the map on topic {aw_map[0]} was not loaded ({failure}); going on without a map; "
            "give the map with --map FILE.osm", "map",
        )
    return None


def _warn_notes(report: ReadReport, where: str, notes: list[str], shown: int = 3) -> None:
    """The map loader's notes as warnings naming the map; a long list is cut to its first lines and a count."""
    for note in notes[:shown]:
        report.warn(f"{where}: {note}", "map")
    if len(notes) > shown:
        report.warn(f"{where}: {len(notes) - shown} more such notes", "map")


def _merge_tracks(a: Tracks, b: Tracks | None) -> Tracks:
    """Tracks of both conventions in one :class:`Tracks` (native and Autoware channels in the same log)."""
    if b is None or b.t_ns.size == 0:
        return a
    if a.t_ns.size == 0:
        return b

    def rows(tr: Tracks) -> tuple[np.ndarray, ...]:
        ai = tr.agent_index
        return tr.agent_ids[ai], tr.t_ns, tr.xy_m, tr.heading_rad, tr.velocity_m_per_s, tr.size_m[ai], tr.category[ai]

    ra, rb = rows(a), rows(b)
    cols = [np.concatenate([x.astype(str) if x.dtype.kind == "U" else x, y.astype(str) if y.dtype.kind == "U" else y]) for x, y in zip(ra, rb)]
    ego = frozenset(a.agent_ids[a.is_ego]) | frozenset(b.agent_ids[b.is_ego])
    return Tracks.from_rows(*cols, ego_ids=frozenset(str(e) for e in ego))


def _config_key(base: str, config: tuple) -> str:
    t_steps, step_s, first_step = config
    extra = f",first_step={first_step}" if first_step != 1 else ""
    return f"{base}[T={t_steps},step={step_s:g}s{extra}]"


SHARD_MIN_BYTES = 32 << 20  # compressed prediction chunks per worker process, at least


def plan_time_shards(
    path: Path, topics: list[str], n: int, min_bytes: int | None = None
) -> list[tuple[int | None, int | None]]:
    """Split the channels ``topics`` into up to ``n`` log-time ranges of about equal compressed size.

    From the summary's chunk index: the chunks holding messages of ``topics``, in order of their first log time,
    cut where the running compressed size crosses each n-th. Every range holds at least ``min_bytes`` of
    chunks (a small log is one range). Without a complete summary there is one range, ``(None, None)``: the
    whole log, in file order.

    Returns:
        ``[(start, end), ...]`` in time order: ``start <= log_time < end``, None meaning open; together they
        cover every log time exactly once.
    """
    summary, _ = read_summary(path)
    if summary is None or n <= 1:
        return [(None, None)]
    wanted = set(topics)
    ids = {cid for cid, ch in summary.channels.items() if ch.topic in wanted}
    chunks = sorted(
        (ci for ci in summary.chunk_indexes if ids.intersection(ci.message_index_offsets)),
        key=lambda ci: (ci.message_start_time, ci.chunk_start_offset),
    )
    total = sum(ci.compressed_size for ci in chunks)
    n = max(1, min(n, total // max(SHARD_MIN_BYTES if min_bytes is None else min_bytes, 1)))
    if n <= 1:
        return [(None, None)]
    cuts: list[int] = []
    acc = 0
    for ci in chunks:
        if acc >= total * (len(cuts) + 1) / n and (not cuts or ci.message_start_time > cuts[-1]):
            cuts.append(ci.message_start_time)
        acc += ci.compressed_size
    bounds: list[int | None] = [None, *cuts, None]
    return list(zip(bounds[:-1], bounds[1:]))


def iter_prediction_batches(
    contents: LogContents,
    cfg: ReadConfig,
    report: ReadReport | None = None,
    time_range: tuple[int | None, int | None] | None = None,
    duplicates: list | None = None,
) -> Iterator[tuple[ChannelInfo, PredictionBatch]]:
    """Stream every prediction channel in one pass, yielding per-predictor batches.

    A batch holds at most ``cfg.batch_messages`` messages of one channel and one configuration (T, step_s,
    first_step); ``batch.predictor.key`` is the predictor key (see the module docstring). With ``time_range``
    (see :func:`plan_time_shards`) only the messages of that log-time range are read, in log-time order.

    A message with the same channel, log time and bytes as an earlier one (a recorder that wrote it twice) is
    not yielded again: with ``duplicates``, such messages are decoded and appended to it as
    ``(channel, batch, messages)`` (the caller counts them), else a warning counts them. (Bytes are compared
    by a 64-bit hash, and only between messages of the same channel and log time.) With ``--time-source log``,
    messages whose log time goes back on their channel are counted in a warning: the log time is then t0.
    """
    pred = {c.topic: c for c in contents.prediction_channels}
    report = report or ReadReport(contents.path)
    use_log_time = cfg.time_source is TimeSource.LOG
    decoders = _Decoders()
    buffers: dict[tuple[str, tuple], list[native.DecodedPredictions]] = {}
    keys: dict[tuple[str, tuple], str] = {}
    first_config: dict[str, tuple] = {}

    def flush(bk: tuple[str, tuple]) -> PredictionBatch:
        batch = native.stack_predictions(buffers[bk], bk[0])
        buffers[bk] = []
        return batch

    def key_of(topic: str, config: tuple, log_time_ns: int) -> str:
        bk = (topic, config)
        if bk not in keys:
            base = pred[topic].predictor
            if topic not in first_config:
                first_config[topic] = config
                keys[bk] = base
            else:
                keys[bk] = _config_key(base, config)
                report.warn(
                    f"topic {topic} at log time {log_time_ns}: predictions with T={config[0]}, step={config[1]:g} s "
                    f"after T={first_config[topic][0]}, step={first_config[topic][1]:g} s earlier; they are "
                    f"calibrated separately as predictor {keys[bk]}", "predictor-config",
                )
        return keys[bk]

    checks = MessageChecks(log_time_order=use_log_time)
    dup_buffers: dict[tuple[str, tuple], list[native.DecodedPredictions]] = {}

    def flush_duplicates(bk: tuple[str, tuple]) -> None:
        parts, dup_buffers[bk] = dup_buffers[bk], []
        duplicates.append((pred[bk[0]], native.stack_predictions(parts, bk[0]), len(parts)))

    whole = time_range is None or time_range == (None, None)
    spooled = contents.spool.path_for(time_range) if contents.spool is not None else None
    if spooled is not None:
        report.reader = "spool of the first pass"
        messages = _spooled_messages(*spooled, contents.spool, set(pred), report)
    else:
        messages = iter_messages(contents.path, list(pred), report, log_time_order=False, time_range=None if whole else time_range)
    for schema, ch, msg in messages:
        info = pred[ch.topic]
        duplicate = checks.see(ch.topic, ch.id, msg.log_time, msg.data)
        if duplicate and duplicates is None:
            continue
        if info.convention == autoware.CONVENTION:
            dec = decoders.get(schema, ch)
            cols = dec.objects(msg.data, msg.log_time)
            parts = [
                ((c.num_steps, c.step_s, c.first_step), d)
                for c, d in autoware.predictions_from_columns(cols, PredictorId.parse(info.predictor), msg.log_time, use_log_time, ch.topic)
            ]
        else:
            raw = native.RawMessage(ch.topic, msg.log_time, msg.data)
            decoded = native.decode_prediction_message(raw, use_log_time, fallback=PredictorId.parse(info.predictor))
            if not decoded.ids:
                continue
            parts = [((int(decoded.xy_m.shape[1]), decoded.step_s, decoded.first_step), decoded)]
        for config, decoded in parts:
            decoded.predictor = PredictorId.parse(key_of(ch.topic, config, msg.log_time))
            bk = (ch.topic, config)
            if duplicate:
                dup_buffers.setdefault(bk, []).append(decoded)
                if len(dup_buffers[bk]) >= cfg.batch_messages:
                    flush_duplicates(bk)
                continue
            buffers.setdefault(bk, []).append(decoded)
            if len(buffers[bk]) >= cfg.batch_messages:
                yield info, flush(bk)
    for bk, buf in dup_buffers.items():
        if buf:
            flush_duplicates(bk)
    for bk, buf in buffers.items():
        if buf:
            yield pred[bk[0]], flush(bk)
    for w in checks.warnings(duplicates=duplicates is None):
        report.warn(w)


def _spooled_messages(path: Path, segments: int, spool: Spool, topics: set[str], report: ReadReport) -> Iterator[tuple]:
    """(schema, channel, message) of ``topics`` from a spool, as :func:`iter_messages` yields them. The spool
    is read once: each segment is deleted when it has been read (see :mod:`replay.io.store.spool`)."""
    for channel_id, msg in read_spool(path, segments, consume=True):
        schema, ch = spool.channels[channel_id]
        if ch.topic in topics:
            report.messages_read += 1
            yield schema, ch, msg


def require_nonempty(channel: ChannelInfo, n_instances: int) -> None:
    """Raise a clear error when a prediction channel yielded no instance."""
    if n_instances == 0:
        raise LogFormatError(
            f"prediction channel {channel.topic} ({channel.predictor}) holds no prediction instance "
            f"({channel.message_count} messages); record predictions or name another channel with "
            "--topic predictions=NAME"
        )
