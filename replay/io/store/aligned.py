"""Spill aligned instances to Arrow IPC files, one per predictor, and read them back in batches.

The aligned table (one row per instance, fixed-size float32 list columns) is the hinge between the
streaming pass and the stages after it: calibration reads only the columns it needs, exporters stream it
back batch by batch, and several logs' tables can be calibrated together. Memory stays bounded by a batch.

The files are Arrow IPC (the Feather v2 format: ``pyarrow.ipc.open_file``, ``pandas.read_feather``,
``polars.read_ipc``), uncompressed. DESIGN.md names Parquet for this table, with the schema used here. The
tables are the run's temporary files, and IPC writes them about 3x faster than Parquet (1.5 against 0.45 GB/s
for the pass's batches) and reads them back with no decoding (see docs/performance.md).
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.ipc as ipc

from replay.errors import LogFormatError
from replay.model import Aligned

# name: (per-instance shape as a function of (K, T), dtype)
_ARRAY_COLUMNS = {
    "mode_prob": (lambda k, t: (k,), np.float32),
    "mode_mask": (lambda k, t: (k,), np.bool_),
    "pred_xy_m": (lambda k, t: (k, t, 2), np.float32),
    "gt_xy_m": (lambda k, t: (t, 2), np.float32),
    "gt_valid": (lambda k, t: (t,), np.bool_),
    "pred_sd_m": (lambda k, t: (k, t, 2), np.float32),
    "gt_sd_m": (lambda k, t: (t, 2), np.float32),
}
# Derived on read, not stored: err = pred - gt (a third less to write and compress).
_DERIVED = {"err_sd_m": ("pred_sd_m", "gt_sd_m")}
_DENSE = 4  # a gather reads the whole span of a record batch's rows when it wants at least 1 in _DENSE of them
_SCALAR_COLUMNS = ("t0_ns", "log_time_ns", "agent_id", "agent_index", "scenario", "completeness", "route_id")


def _fixed_list(values: np.ndarray, n: int) -> pa.FixedSizeListArray:
    # Non-nullable items and lists (NaN is a value, not a null): no validity bitmaps to write or check.
    flat = np.ascontiguousarray(values).reshape(-1)
    item = pa.from_numpy_dtype(flat.dtype)
    return pa.FixedSizeListArray.from_arrays(pa.array(flat, type=item), type=pa.list_(pa.field("item", item, nullable=False), n))


_POOL: list[ThreadPoolExecutor] = []


def _write_pool() -> ThreadPoolExecutor:
    """The one background thread that writes every table, in submission order."""
    if not _POOL:
        _POOL.append(ThreadPoolExecutor(max_workers=1, thread_name_prefix="tables"))
    return _POOL[0]


# A forked worker process has none of its parent's threads: it starts its own pool.
os.register_at_fork(after_in_child=_POOL.clear)


@dataclass(frozen=True)
class StoreMeta:
    """Shape facts shared by every row of one predictor's table."""

    predictor: str
    num_modes: int
    num_steps: int
    step_s: float
    first_step: int


def _write_table(writer: ipc.RecordBatchFileWriter, table: pa.Table) -> None:
    """Append ``table`` to an open table file (on the writing thread)."""
    writer.write_table(table)


class AlignedWriter:
    """Appends :class:`Aligned` batches of one predictor to an Arrow IPC file."""

    def __init__(self, path: Path, meta: StoreMeta) -> None:
        self.path = path
        self.meta = meta
        self.rows = 0
        self._sink: pa.OSFile | None = None
        self._writer: ipc.RecordBatchFileWriter | None = None
        self._pending: Future | None = None

    def write(self, aligned: Aligned, keep: np.ndarray | None = None) -> None:
        """Append the rows of ``aligned`` selected by the boolean mask ``keep`` (all if None)."""
        p = aligned.predictions
        k, t = self.meta.num_modes, self.meta.num_steps
        if (p.num_modes, p.num_steps) != (k, t):
            # K may vary per batch (padding); pad to the store's K.
            if p.num_steps != t or p.num_modes > k:
                raise LogFormatError(
                    f"predictor {self.meta.predictor} at log time {int(p.log_time_ns[0])}: K={p.num_modes}, "
                    f"T={p.num_steps} after K={k}, T={t} earlier in the channel; T must be constant and K may "
                    "not exceed the first cycle's"
                )
        every = keep is None or bool(np.all(keep))
        sel = np.arange(p.num_instances) if keep is None else np.flatnonzero(keep)
        if sel.size == 0:
            return
        pad = k - p.num_modes

        def rows(a: np.ndarray) -> np.ndarray:
            return a if every else a[sel]  # no copy of the (B, K, T, 2) arrays when every row is kept

        def padk(a: np.ndarray, fill: float | bool) -> np.ndarray:
            if pad == 0:
                return rows(a)
            widths = [(0, 0)] * a.ndim
            widths[1] = (0, pad)
            return np.pad(rows(a), widths, constant_values=fill)

        arrays = {
            "mode_prob": padk(p.mode_prob, 0.0),
            "mode_mask": padk(p.mode_mask, False),
            "pred_xy_m": padk(p.xy_m, np.nan),
            "gt_xy_m": rows(aligned.gt_xy_m),
            "gt_valid": rows(aligned.gt_valid),
            "pred_sd_m": padk(aligned.pred_sd_m, np.nan),
            "gt_sd_m": rows(aligned.gt_sd_m),
        }
        cols = {
            "t0_ns": pa.array(p.t0_ns[sel]),
            "log_time_ns": pa.array(p.log_time_ns[sel]),
            "agent_id": pa.array(p.agent_id[sel].astype(str)),
            "agent_index": pa.array(aligned.agent_index[sel].astype(np.int32)),
            "scenario": pa.array(aligned.scenario[sel].astype(np.int8)),
            "completeness": pa.array(aligned.completeness[sel].astype(np.int8)),
            "route_id": pa.array(
                aligned.route_id[sel] if aligned.route_id.size else np.full(sel.size, -1), type=pa.int64()
            ),
        }
        for name, (shape, dtype) in _ARRAY_COLUMNS.items():
            n = int(np.prod(shape(k, t)))
            cols[name] = _fixed_list(arrays[name].astype(dtype, copy=False), n)
        names = list(cols)
        arrs = [cols[c] for c in names]
        table = pa.Table.from_arrays(arrs, schema=pa.schema([pa.field(c, a.type, nullable=False) for c, a in zip(names, arrs)]))
        if self._writer is None:
            meta = {
                b"uqreplay.predictor": self.meta.predictor.encode(),
                b"uqreplay.num_modes": str(k).encode(),
                b"uqreplay.num_steps": str(t).encode(),
                b"uqreplay.step_s": repr(self.meta.step_s).encode(),
                b"uqreplay.first_step": str(self.meta.first_step).encode(),
            }
            # No compression: float32 coordinates are noise to lz4 (it saved 10 % of the size for ~15 % more
            # write and read time).
            self._schema = table.schema.with_metadata(meta)
            self._sink = pa.OSFile(str(self.path), "wb")
            self._writer = ipc.new_file(self._sink, self._schema)
        # Writing runs on a background thread (pyarrow releases the GIL) while the pass aligns the next
        # batch; one table per writer is in flight, so memory stays bounded by a batch.
        self._wait()
        self._pending = _write_pool().submit(_write_table, self._writer, table.replace_schema_metadata(self._schema.metadata))
        self.rows += sel.size

    def _wait(self) -> None:
        """Finish the write in flight (its error, if any, is raised here)."""
        if self._pending is not None:
            pending, self._pending = self._pending, None
            pending.result()

    def close(self) -> None:
        """Finish the file."""
        try:
            self._wait()
        finally:
            try:
                if self._writer is not None:
                    self._writer.close()
            finally:
                self._writer = None
                if self._sink is not None:
                    self._sink.close()
                    self._sink = None


PART_GLOB = "part-*.arrow"


def store_parts(path: Path) -> list[Path]:
    """The files of a stored table: the file itself, or a directory's ``part-*.arrow`` in order.

    A pass run on several processes writes one part per process and time range (see
    :func:`replay.pipeline.run_alignment`); readers see the parts as one table, in order.
    """
    if path.is_dir():
        parts = sorted(path.glob(PART_GLOB))
        if not parts:
            raise LogFormatError(f"{path}: an aligned table directory without {PART_GLOB} files")
        return parts
    return [path]


def assemble_parts(files: Sequence[Path], dest: Path) -> Path:
    """Make ``files`` (parts of one table, in order) the table ``dest``: the file itself if there is one, else
    a directory of ``part-NNN.arrow`` (moved, not copied). Returns ``dest``."""
    if len(files) == 1:
        files[0].replace(dest)
        return dest
    dest.mkdir()
    for i, f in enumerate(files):
        f.replace(dest / f"part-{i:03d}.arrow")
    return dest


def _read_part_meta(path: Path) -> StoreMeta:
    with pa.OSFile(str(path)) as f:
        md = ipc.open_file(f).schema.metadata
    return StoreMeta(
        predictor=md[b"uqreplay.predictor"].decode(),
        num_modes=int(md[b"uqreplay.num_modes"]),
        num_steps=int(md[b"uqreplay.num_steps"]),
        step_s=float(md[b"uqreplay.step_s"]),
        first_step=int(md[b"uqreplay.first_step"]),
    )


def read_meta(path: Path) -> StoreMeta:
    """The shape facts of a stored table (of its parts: the largest K; T and the step are shared)."""
    metas = [_read_part_meta(p) for p in store_parts(path)]
    return dataclasses.replace(metas[0], num_modes=max(m.num_modes for m in metas))


def _pad_modes(out: dict[str, np.ndarray], k: int) -> dict[str, np.ndarray]:
    """Pad a part's per-mode columns to ``k`` modes as the writer pads (NaN paths, zero probability, no mode)."""
    fills = {"mode_prob": 0.0, "mode_mask": False, "pred_xy_m": np.nan, "pred_sd_m": np.nan}
    for name, fill in fills.items():
        a = out.get(name)
        if a is not None and a.shape[1] < k:
            widths = [(0, 0)] * a.ndim
            widths[1] = (0, k - a.shape[1])
            out[name] = np.pad(a, widths, constant_values=fill)
    return out


def _to_numpy(batch: pa.RecordBatch, meta: StoreMeta) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}
    n = batch.num_rows
    for name in batch.schema.names:
        col = batch.column(name)
        if name in _ARRAY_COLUMNS:
            shape, dtype = _ARRAY_COLUMNS[name]
            flat = col.flatten().to_numpy(zero_copy_only=False)  # flatten: a sliced list's own values
            out[name] = flat.reshape((n, *shape(meta.num_modes, meta.num_steps))).astype(dtype, copy=False)
        elif name == "agent_id":
            out[name] = np.asarray(col.to_pylist(), dtype=str)
        else:
            out[name] = col.to_numpy(zero_copy_only=False)
    return out


def iter_rows(path: Path, columns: Sequence[str] | None = None, batch_size: int = 4096) -> Iterator[dict[str, np.ndarray]]:
    """Stream a stored table back as dicts of (n, ...) numpy arrays; ``err_sd_m`` is derived on the fly.

    Memory is bounded by a batch: each file is read record batch by record batch, only the selected columns.
    """
    k = read_meta(path).num_modes
    wanted = None if columns is None else list(columns)
    stored = None
    if wanted is not None:
        stored = list(dict.fromkeys(c for w in wanted for c in _DERIVED.get(w, (w,))))
    for part in store_parts(path):
        meta = _read_part_meta(part)
        for batch in _part_batches(part, stored, batch_size):
            out = _to_numpy(batch, meta)
            if meta.num_modes < k:
                out = _pad_modes(out, k)
            if wanted is None or "err_sd_m" in wanted:
                out["err_sd_m"] = out["pred_sd_m"] - out["gt_sd_m"][:, None]
            if wanted is not None:
                out = {c: out[c] for c in wanted}
            yield out


def iter_stored_batches(path: Path, columns: Sequence[str], max_rows: int = 4096) -> Iterator[dict[str, np.ndarray]]:
    """Stream a stored table as :func:`iter_rows` does, but in its own record batches (cut at ``max_rows``).

    Nothing is joined or copied to make batches of an exact size: each float column is a view of the record
    batch read (its values as stored, float32), so a reader that keeps a few rows of each batch (an exporter
    drawing some frames) copies only those. ``err_sd_m`` is not derived here (ask for ``pred_sd_m`` and
    ``gt_sd_m``, and subtract where needed). Memory: one record batch of the selected columns.

    Args:
        path: a stored table.
        columns: the stored columns to read.
        max_rows: at most this many rows per yielded batch (a larger record batch is sliced, without a copy).

    Yields:
        ``{column: (n, ...) array}`` with K padded across parts, in table order.
    """
    if "err_sd_m" in columns:
        raise ValueError("iter_stored_batches reads stored columns only; err_sd_m is pred_sd_m - gt_sd_m")
    k = read_meta(path).num_modes
    wanted = list(dict.fromkeys(columns))
    for part in store_parts(path):
        meta = _read_part_meta(part)
        with pa.OSFile(str(part)) as source:
            names = ipc.open_file(source).schema.names
            missing = [c for c in wanted if c not in names]
            if missing:
                raise LogFormatError(f"{part}: the aligned table has no column {', '.join(missing)}")
            opts = ipc.IpcReadOptions(included_fields=[names.index(c) for c in wanted])
            reader = ipc.open_file(source, options=opts)
            for i in range(reader.num_record_batches):
                batch = reader.get_batch(i)
                for start in range(0, batch.num_rows, max_rows):
                    out = _to_numpy(batch.slice(start, max_rows), meta)
                    yield _pad_modes(out, k) if meta.num_modes < k else out


def _part_batches(part: Path, columns: list[str] | None, batch_size: int) -> Iterator[pa.RecordBatch]:
    """The rows of one table file in batches of ``batch_size`` (the last one shorter), of ``columns`` only: its
    record batches (one per written batch of the pass), read one at a time, cut and joined to ``batch_size`` rows."""
    with pa.OSFile(str(part)) as source:
        reader = ipc.open_file(source)
        names = reader.schema.names
        if columns is not None:
            fields = [names.index(c) for c in columns if c in names]
            missing = [c for c in columns if c not in names]
            if missing:
                raise LogFormatError(f"{part}: the aligned table has no column {', '.join(missing)}")
            reader = ipc.open_file(source, options=ipc.IpcReadOptions(included_fields=fields))
        pending: list[pa.RecordBatch] = []
        rows = 0
        for i in range(reader.num_record_batches):
            b = reader.get_batch(i)
            if b.num_rows == 0:
                continue
            if columns is not None:
                # The reader reads a batch's whole body whatever the fields; held as views until batch_size rows
                # are joined, every column's bodies would stay (246 MB for t0_ns on the 514 MB log): copy out.
                b = pa.RecordBatch.from_arrays([pa.concat_arrays([c]) for c in b.columns], schema=b.schema)
            pending.append(b)
            rows += b.num_rows
            while rows >= batch_size:
                joined = pa.Table.from_batches(pending)
                yield joined.slice(0, batch_size).combine_chunks().to_batches()[0]
                rest = joined.slice(batch_size)
                pending = rest.to_batches() if rest.num_rows else []
                rows -= batch_size
        if rows:
            yield pa.Table.from_batches(pending).combine_chunks().to_batches()[0]


def read_arrow(path: Path, columns: Sequence[str] | None = None) -> pa.Table:
    """A stored table (every part, in order) as one Arrow table, as written (no padding of K, no ``err_sd_m``)."""
    tables = []
    for part in store_parts(path):
        with pa.OSFile(str(part)) as src:
            t = ipc.open_file(src).read_all()
        tables.append(t if columns is None else t.select(list(columns)))
    return pa.concat_tables(tables) if len(tables) > 1 else tables[0]


def read_columns(path: Path, columns: Sequence[str], filter_complete: bool = True) -> dict[str, np.ndarray]:
    """Read whole columns (as numpy), optionally only complete instances."""
    wanted = list(dict.fromkeys([*columns, "completeness"]))
    parts = list(iter_rows(path, wanted, batch_size=65536))
    if not parts:
        meta = read_meta(path)
        shapes = {**_ARRAY_COLUMNS, "err_sd_m": _ARRAY_COLUMNS["pred_sd_m"]}
        return {c: np.zeros((0, *shapes[c][0](meta.num_modes, meta.num_steps))) if c in shapes else np.zeros(0) for c in wanted}
    out = {c: np.concatenate([p[c] for p in parts]) for c in wanted}
    if filter_complete:
        keep = out["completeness"] == 0
        out = {c: v[keep] for c, v in out.items()}
    return out


def read_complete(path: Path, columns: Sequence[str], batch_size: int = 1024) -> dict[str, np.ndarray]:
    """Whole columns of the complete instances, in the stored dtypes (float32 coordinates, ``err_sd_m`` derived).

    Same values as ``read_columns(path, columns)``, but each column is filled batch by batch into one array
    allocated up front (the complete rows are counted first, from the small ``completeness`` column): no
    list of batches, no concatenation and no filtered copy, and a record batch at a time (:func:`iter_rows`),
    so the peak is the result plus one batch.
    String columns (``agent_id``, whose width varies per batch) are joined at the end.

    Args:
        path: a stored table.
        columns: the columns to read (``err_sd_m`` included).
        batch_size: rows per batch read.

    Returns:
        ``{column: (n_complete, ...) array}``.
    """
    wanted = list(dict.fromkeys(columns))
    # Counted in batches of batch_size too: a batch of the reader holds the record batches it joins, and a record
    # batch read from the file holds its whole body, not only the columns asked for (batches of 65536 rows took
    # about 250 MB on the 514 MB log's tables for a column of bytes).
    n = sum(int((b["completeness"] == 0).sum()) for b in iter_rows(path, ["completeness"], batch_size=batch_size))
    out: dict[str, np.ndarray] = {}
    strings: dict[str, list[np.ndarray]] = {}
    pos = 0
    for rows in iter_rows(path, list(dict.fromkeys([*wanted, "completeness"])), batch_size=batch_size):
        keep = rows["completeness"] == 0
        m = int(keep.sum())
        for c in wanted:
            v = rows[c][keep]
            if v.dtype.kind == "U":
                strings.setdefault(c, []).append(v)
                continue
            if c not in out:
                out[c] = np.empty((n, *v.shape[1:]), dtype=v.dtype)
            np.copyto(out[c][pos : pos + m], v, casting="safe")
        pos += m
    meta = read_meta(path)
    shapes = {**_ARRAY_COLUMNS, "err_sd_m": _ARRAY_COLUMNS["pred_sd_m"]}
    for c in wanted:
        if c in strings:
            out[c] = np.concatenate(strings[c])
        elif c not in out:  # a table without rows
            shape, dtype = shapes.get(c, (lambda k, t: (), np.int64))
            out[c] = np.zeros((0, *shape(meta.num_modes, meta.num_steps)), dtype=str if c == "agent_id" else dtype)
    return {c: out[c] for c in wanted}


class CompleteRows:
    """The complete instances of a stored table, whose array columns are read from the files on demand.

    :meth:`column` gives an array-like of one column over the complete rows: ``shape``, ``dtype``, ``ndim``,
    and indexing by an integer array or a slice, which returns a numpy array with the values :func:`read_complete`
    gives (``err_sd_m`` derived as ``pred_sd_m - gt_sd_m`` in float32, K padded across parts). So the stages after
    the pass can hold the small columns in memory and gather the (K, T, 2) arrays block by block.

    A gather reads just the rows it is asked for: the IPC files are uncompressed, so a row's values are at a fixed
    offset of its record batch's column (found once per batch and column from the file's metadata), and each run of
    consecutive rows is one ``pread`` into the result. Reading a row costs its own bytes, whatever the order of the
    rows and however they are spread over the record batches: decoding whole record batches to take a few rows of
    each, as the scattered rows of a split by agent need, read the 514 MB log's tables many times over. Nothing is
    mapped into the process, so its resident memory holds the rows read, not the table (a memory map's pages,
    64 kB around each row touched, counted in it). ``pread`` at explicit offsets is safe in forked processes too.
    """

    def __init__(self, path: Path) -> None:
        self.path = path
        self.meta = read_meta(path)
        self._parts = store_parts(path)
        self._part_meta = [_read_part_meta(p) for p in self._parts]
        self._names: list[list[str]] = []  # each part's column names (the field indices to read)
        starts: list[int] = []  # global table row of each record batch's first row, over every part in order
        where: list[tuple[int, int]] = []  # (part, batch) of each record batch
        complete: list[np.ndarray] = []
        row = 0
        for pi, part in enumerate(self._parts):
            with pa.OSFile(str(part)) as f:
                self._names.append(ipc.open_file(f).schema.names)
                fields = [self._names[pi].index("completeness")]
                reader = ipc.open_file(f, options=ipc.IpcReadOptions(included_fields=fields))
                for bi in range(reader.num_record_batches):
                    b = reader.get_batch(bi)
                    starts.append(row)
                    where.append((pi, bi))
                    complete.append(row + np.flatnonzero(b.column("completeness").to_numpy(zero_copy_only=False) == 0))
                    row += b.num_rows
        self._starts = np.asarray(starts, dtype=np.int64)
        self._where = where
        self.rows = np.concatenate(complete) if complete else np.zeros(0, np.int64)  # table row of each instance
        self._fds: dict[int, int] = {}  # an open file per part, read with pread at explicit offsets
        self._readers: dict[int, tuple[ipc.RecordBatchFileReader, int]] = {}  # the metadata, memory-mapped
        self._offsets: dict[tuple[str, int], int] = {}

    @property
    def n(self) -> int:
        """Number of complete instances."""
        return int(self.rows.size)

    def column(self, name: str) -> _LazyColumn:
        """One array column (``err_sd_m`` included) of the complete rows, read on demand."""
        shape, dtype = self._layout(name)
        return _LazyColumn(self, name, (self.n, *shape), dtype)

    def _layout(self, name: str) -> tuple[tuple[int, ...], np.dtype]:
        """Per-instance shape and dtype of an array column (``err_sd_m``: ``pred_sd_m``'s)."""
        stored = _DERIVED.get(name, (name,))[0]
        if stored not in _ARRAY_COLUMNS:
            raise KeyError(f"{name}: not an array column of an aligned table")
        shape, dtype = _ARRAY_COLUMNS[stored]
        return shape(self.meta.num_modes, self.meta.num_steps), np.dtype(dtype)

    def _where_in_file(self, name: str, gb: int) -> int:
        """File offset of stored column ``name``'s values in record batch ``gb`` (cached): the IPC files are
        uncompressed, so row r's values are ``row_bytes`` at ``offset + r * row_bytes``."""
        key = (name, gb)
        off = self._offsets.get(key)
        if off is None:
            pi, bi = self._where[gb]
            if pi not in self._readers:  # metadata only: the data pages are read with pread
                source = pa.memory_map(str(self._parts[pi]))
                source.seek(0)
                base = source.read_buffer(1).address  # where the mapping starts (a zero-copy buffer of its first byte)
                self._readers[pi] = (ipc.open_file(source), base)
            reader, base = self._readers[pi]
            values = reader.get_batch(bi).column(name).flatten()
            off = self._offsets[key] = values.buffers()[1].address - base + values.offset * values.type.byte_width
        return off

    def _rows_of(self, name: str, gb: int, local: np.ndarray) -> np.ndarray:
        """Rows ``local`` (sorted, distinct) of stored column ``name`` of record batch ``gb``, read from the file, K
        padded. Consecutive rows are one read."""
        pi = self._where[gb][0]
        meta = self._part_meta[pi]
        shape, dtype = _ARRAY_COLUMNS[name]
        out = np.empty((local.size, *shape(meta.num_modes, meta.num_steps)), dtype=dtype)
        row_bytes = out[0].nbytes if local.size else 0
        fd = self._fds.get(pi)
        if fd is None:
            fd = self._fds[pi] = os.open(self._parts[pi], os.O_RDONLY)
        start = self._where_in_file(name, gb)
        if local.size and local.size * _DENSE >= int(local[-1] - local[0]) + 1:
            # dense rows: one read of the span they cover (a copy at memory speed beats a read per row)
            span = np.empty((int(local[-1] - local[0]) + 1, *out.shape[1:]), dtype=dtype)
            if os.preadv(fd, [memoryview(span.reshape(-1).view(np.uint8))], start + int(local[0]) * row_bytes) != span.nbytes:
                raise LogFormatError(f"{self._parts[pi]}: the aligned table ends inside record batch {gb}")
            out = span[local - local[0]]
        elif local.size:
            flat = memoryview(out.reshape(-1).view(np.uint8))
            runs = np.flatnonzero(np.diff(local) != 1) + 1  # where a run of consecutive rows starts
            first, last = np.r_[0, runs], np.r_[runs, local.size]
            offsets = (start + local[first] * row_bytes).tolist()
            preadv = os.preadv
            for lo, hi, at in zip((first * row_bytes).tolist(), (last * row_bytes).tolist(), offsets):
                if preadv(fd, [flat[lo:hi]], at) != hi - lo:  # one read per run of consecutive rows
                    raise LogFormatError(f"{self._parts[pi]}: the aligned table ends inside record batch {gb}")
        if meta.num_modes < self.meta.num_modes:
            out = _pad_modes({name: out}, self.meta.num_modes)[name]
        return out

    def gather(self, name: str, idx: np.ndarray) -> np.ndarray:
        """Column ``name`` at the complete instances ``idx`` (in that order)."""
        return self.gather_columns([name], idx)[0]

    def gather_columns(self, names: list[str], idx: np.ndarray) -> list[np.ndarray]:
        """Columns ``names`` at the complete instances ``idx`` (in that order), each stored column read once
        (``err_sd_m`` and ``pred_sd_m`` together read ``pred_sd_m`` once)."""
        rows = self.rows[idx]
        wanted, inverse = np.unique(rows, return_inverse=True)  # sorted, distinct: runs of rows are one read
        g = np.searchsorted(self._starts, wanted, side="right") - 1
        batches, first = np.unique(g, return_index=True)
        bounds = np.r_[first, wanted.size]
        got = [np.empty((wanted.size, *shape), dtype=dtype) for shape, dtype in map(self._layout, names)]
        stored = list(dict.fromkeys(s for name in names for s in _DERIVED.get(name, (name,))))
        for gb, lo, hi in zip(batches, bounds[:-1], bounds[1:]):
            local = wanted[lo:hi] - self._starts[gb]
            read = {s: self._rows_of(s, gb, local) for s in stored}
            for name, out in zip(names, got):
                out[lo:hi] = read["pred_sd_m"] - read["gt_sd_m"][:, None] if name in _DERIVED else read[name]
        return [values[inverse.reshape(-1)] for values in got]

    def __del__(self) -> None:
        for fd in getattr(self, "_fds", {}).values():
            try:
                os.close(fd)
            except OSError:
                pass


class _LazyColumn:
    """An array column of :class:`CompleteRows`, indexable like a numpy array by rows (see there)."""

    def __init__(self, rows: CompleteRows, name: str, shape: tuple[int, ...], dtype: np.dtype) -> None:
        self._rows, self.name, self.shape, self.dtype = rows, name, shape, dtype

    @property
    def ndim(self) -> int:
        return len(self.shape)

    def __len__(self) -> int:
        return self.shape[0]

    table = property(lambda self: self._rows, doc="The table the column is read from.")

    def take_together(self, idx: np.ndarray, *others: _LazyColumn) -> list[np.ndarray]:
        """This column and ``others`` (columns of the same table) at the rows ``idx``, each stored column read once
        (a table without ``gather_columns``, such as the fleet's dataset rows, reads them one by one)."""
        idx, cols = np.asarray(idx).astype(np.int64, copy=False), (self, *others)
        if not hasattr(self._rows, "gather_columns"):
            return [self._rows.gather(c.name, idx) for c in cols]
        return self._rows.gather_columns([c.name for c in cols], idx)

    def __getitem__(self, key: object) -> np.ndarray:
        if isinstance(key, slice):
            idx = np.arange(self.shape[0])[key]
        else:
            idx = np.asarray(key)
            if idx.dtype == bool:
                idx = np.flatnonzero(idx)
            elif idx.ndim != 1 or idx.dtype.kind not in "iu":
                raise TypeError(f"{self.name}: rows are read by a 1-D integer or boolean array, or a slice")
        return self._rows.gather(self.name, idx.astype(np.int64, copy=False))
