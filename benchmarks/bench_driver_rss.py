"""The peak RSS of the drivers that hold instances whole: ``uqreplay audit LOGS...`` and ``uqreplay calibrate LOGS...``
on 16 and 32 logs, each in a fresh process.

    python benchmarks/bench_driver_rss.py                  # 16 and 32 of the 60 s drives of fleet_cells.py
    python benchmarks/bench_driver_rss.py --counts 8 16 32

The drives are ``uqreplay simulate --seed N --duration-s 60`` (cached in benchmarks/data/fleet/d60/, shared with
fleet_cells.py and bench_fleet.py). The audit runs on the fleet's engine (more than one drive) with a local cluster
of one worker and reuses the partitions of the dataset ``--dataset`` (by default fleet_cells.py's 80-drive output
folder, made first if absent), so what is timed and measured is the driver: pairing, calibrating and bootstrapping
both releases on the instances it holds. ``calibrate`` runs the streaming pass of each log in the driver process
(``--workers 1``) and then calibrates on every log's arrays at once. Peaks are ``VmHWM`` of the driver process (the
Dask workers are other processes). It prints a Markdown table with the ratios 32 / 16 within the run.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(HERE))

from bench_fleet import DATA, _logs  # noqa: E402


def _one(args: list[str]) -> dict:
    """Run ``uqreplay ARGS`` in this process; its exit code, wall time and peak RSS."""
    from replay.cli import main
    from replay.fleet.runner import _peak_rss_mb

    t = time.perf_counter()
    code = main(args)
    return {"code": code, "wall_s": time.perf_counter() - t, "peak_rss_mb": _peak_rss_mb()}


def _run(args: list[str]) -> dict:
    """``uqreplay ARGS`` in a fresh driver process."""
    done = subprocess.run([sys.executable, __file__, "--one", json.dumps(args)], cwd=ROOT, capture_output=True,
                          text=True, check=False)
    if done.returncode != 0:
        raise SystemExit(f"uqreplay {' '.join(args[:3])} ... failed: {done.stderr.strip().splitlines()[-1:]}")
    out = json.loads(done.stdout.strip().splitlines()[-1])
    if out["code"] != 0:
        raise SystemExit(f"uqreplay {' '.join(args[:3])} ... exited {out['code']}: {done.stderr.strip()[-400:]}")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--counts", type=int, nargs="+", default=[16, 32])
    ap.add_argument("--dataset", type=Path, default=DATA / "cells_d60_n80")
    ap.add_argument("--one", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.one:
        print(json.dumps(_one(json.loads(args.one))))
        return
    logs = _logs(max(args.counts), 60.0)
    if not (args.dataset / "aligned").is_dir():
        _run(["fleet", *map(str, logs), "--out-dir", str(args.dataset), "--workers", "1"])
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in args.counts:
            some = [str(p) for p in logs[:n]]
            audit = _run(["audit", "--baseline", "simnet@v1", "--candidate", "simnet@v2", *some, "--out-dir",
                          f"{tmp}/audit{n}", "--dataset", str(args.dataset), "--workers", "1", "--no-rrd",
                          "--no-html"])
            cal = _run(["calibrate", *some, "-o", f"{tmp}/cal{n}.json", "--workers", "1"])
            rows.append({"logs": n, "audit": audit, "calibrate": cal})
            print(json.dumps(rows[-1]), file=sys.stderr)
    base = rows[0]
    print("| logs | audit: wall | audit: driver peak RSS | calibrate: wall | calibrate: peak RSS |")
    print("|---|---|---|---|---|")
    for r in rows:
        ratio = lambda k, f: f" (x{r[k][f] / base[k][f]:.2f})" if r is not base else ""  # noqa: E731
        print(f"| {r['logs']} | {r['audit']['wall_s']:.0f} s{ratio('audit', 'wall_s')} | "
              f"{r['audit']['peak_rss_mb']:.0f} MB{ratio('audit', 'peak_rss_mb')} | "
              f"{r['calibrate']['wall_s']:.0f} s{ratio('calibrate', 'wall_s')} | "
              f"{r['calibrate']['peak_rss_mb']:.0f} MB{ratio('calibrate', 'peak_rss_mb')} |")


if __name__ == "__main__":
    main()
