"""The zstd level and chunk size of the annotated MCAP's own chunks: time and size of compressing its annotations.

Runs the pass and the evaluations on a log, writes its annotated MCAP once (default workers) keeping the
uncompressed records of every annotation chunk, then compresses those bytes, cut into chunks of each size, at each
level (one thread, as the writer does), best of ``--repeats``. The writer's choice is ``ZSTD_LEVEL`` in
``replay.io.mcap.chunk_writer`` and ``chunk_size`` of ``write_annotated_mcap`` (4 MB).

    python benchmarks/bench_mcap_zstd.py benchmarks/data/sim_100MB_seed1.mcap
    python benchmarks/bench_mcap_zstd.py sample_logs/demo.mcap --levels 1,3 --chunk-mb 4
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import zstandard

import replay.io.mcap.chunk_writer as CW
from replay.config import ReadConfig
from replay.export.mcap import write_annotated_mcap
from replay.pipeline import run
from replay.pipeline.evaluate import CalibrationConfig
from replay.reliability import RiskConfig


def annotation_records(log: Path) -> bytes:
    """The uncompressed records of every annotation chunk of ``log``'s annotated MCAP, one after the other."""
    kept: list[bytes] = []
    real = CW.zstandard.ZstdCompressor

    class Keeping:
        def __init__(self, **kw) -> None:  # noqa: ANN003
            self._z = real(**kw)

        def compress(self, data: bytes) -> bytes:
            kept.append(data)
            return self._z.compress(data)

    with tempfile.TemporaryDirectory() as d:
        result = run(log, ReadConfig(), CalibrationConfig(), RiskConfig(), work_dir=Path(d))
        CW.zstandard.ZstdCompressor = Keeping
        try:
            write_annotated_mcap(log, result, Path(d) / "out.uq.mcap", workers=2)
        finally:
            CW.zstandard.ZstdCompressor = real
    return b"".join(kept)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("log", type=Path)
    ap.add_argument("--levels", default="1,-1,-3,-5,2,3")
    ap.add_argument("--chunk-mb", default="4,1,16", help="comma-separated chunk sizes, MB")
    ap.add_argument("--repeats", type=int, default=2)
    args = ap.parse_args()
    blob = annotation_records(args.log)
    print(f"{args.log.name}: {len(blob) / 1e6:.0f} MB of annotation records")
    print("| level | chunk | compress (s, best) | compressed | MB/s |")
    print("|---|---|---|---|---|")
    for level in (int(x) for x in args.levels.split(",")):
        for mb in (float(x) for x in args.chunk_mb.split(",")):
            size = int(mb * (1 << 20))
            parts = [blob[i : i + size] for i in range(0, len(blob), size)]
            z = zstandard.ZstdCompressor(level=level)
            best, out = float("inf"), 0
            for _ in range(args.repeats):
                t = time.perf_counter()
                out = sum(len(z.compress(p)) for p in parts)
                best = min(best, time.perf_counter() - t)
            print(f"| {level} | {mb:g} MB | {best:.2f} | {out / 1e6:.1f} MB | {len(blob) / best / 1e6:.0f} |")


if __name__ == "__main__":
    main()
