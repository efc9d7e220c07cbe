"""Benchmark the streaming pass (read + decode + align + Frenet + spill), and the whole main job, against a bare MCAP read.

Figures are ratios against a baseline measured in the same run on the same file, because the machines are
shared and noisy. Each measurement runs in its own subprocess so that its peak RSS is its own.

    python benchmarks/bench_pipeline.py                  # 100 MB and 500 MB simulated logs
    python benchmarks/bench_pipeline.py --sizes-mb 20    # a quick run
    python benchmarks/bench_pipeline.py --kernels numpy  # only the pure-numpy path (default: numba and numpy)
    python benchmarks/bench_pipeline.py --stages         # also the wall time per stage
    python benchmarks/bench_pipeline.py --workers 1,2,4  # the pass on 1, 2 and 4 processes (default: 1 and auto)
    git worktree add /tmp/base HEAD~3 && python benchmarks/bench_pipeline.py --compare-tree /tmp/base
                                                         # the same measurements of another commit, same rounds
    python benchmarks/bench_pipeline.py --whole-job --sizes-mb 100,500 --logs sample_logs/demo.mcap --kernels numba
                                                         # the whole main job per stage, against a bare read

Logs are simulated once and cached in benchmarks/data/ (git-ignored).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
DATA = HERE / "data"

CHILD = r'''
import functools, json, os, resource, sys, time
from collections import defaultdict
from pathlib import Path
mode, path = sys.argv[1], Path(sys.argv[2])
workers = int(sys.argv[3]) if len(sys.argv) > 3 else 1
# The tree measured, first on sys.path whatever the working directory, PYTHONPATH or an editable install say
sys.path.insert(0, sys.argv[4])
stages = defaultdict(float)

def timed(mod, name, key):
    # Wall time per stage, by wrapping the stage functions where the pass looks them up.
    f = getattr(mod, name, None)
    if f is None:
        return
    @functools.wraps(f)
    def w(*a, **k):
        t0 = time.perf_counter()
        try:
            return f(*a, **k)
        finally:
            stages[key] += time.perf_counter() - t0
    setattr(mod, name, w)

t = time.perf_counter()
if mode == "bare":
    from mcap.reader import NonSeekingReader
    n = nbytes = 0
    with path.open("rb") as f:
        # The fastest bounded-memory bare read: file order, chunk by chunk, CRCs checked.
        for _, _, msg in NonSeekingReader(f, validate_crcs=True).iter_messages(log_time_order=False):
            n += 1
            nbytes += len(msg.data)
    extra = {"messages": n, "payload_mb": nbytes / 1e6}
elif mode == "warm":
    # Compile (or load from numba's cache) the kernels once, outside the measurements.
    import numpy as np
    try:
        from replay.pipeline import warm_kernels
    except ImportError:  # older trees: one module of kernels
        from replay import _kernels as K
        warm_kernels = getattr(K, "warm", None)
    if warm_kernels is not None:
        warm_kernels()
    else:  # older trees: the kernels one by one
        z, i = np.zeros(2), np.zeros(1, np.int64)
        K.project_in_window(*[z] * 12, np.zeros(1, np.int64), np.ones(1, np.int64), z[:1], 8.0, i, z[:1], z[:1], z[:1], z[:1], z[:1])
        K.nearest_on_polyline(z, z, z + 1, z, z + 1, z, z)
        if hasattr(K, "path_arc_windows"):  # the glue and start-lane kernels (absent in older trees)
            K.path_arc_windows(np.zeros((1, 2, 2)), np.zeros((1, 2)), np.zeros(1), 1.0, 1.0)
            K.lane_candidates(np.zeros((1, 4)), np.array([0, 1]), np.zeros((1, 2)), np.ones((1, 2)), np.ones(1),
                              np.zeros(1), np.zeros(1, np.int64), np.zeros((1, 2)), 1.0)
        if hasattr(K, "interpolate_tracks"):  # the alignment kernel (absent in older trees)
            K.interpolate_tracks(np.zeros(1, np.int64), np.array([0, 1]), np.zeros((1, 2)), np.zeros(1, np.int64), np.zeros(1, np.int64), 1)
    import replay.cli  # noqa: F401 - and every module a measurement imports: their bytecode is written now
    extra = {}
elif mode == "pipeline":
    import tempfile
    try:  # the modules where frenet_errors and the path projection look route selection and the projection up
        import replay.frenet.errors as F
        import replay.frenet.projection as FP
    except ImportError:  # older trees: one module
        import replay.frenet as F
        FP = None
    import replay.io.store.aligned as S
    import replay.io.log as L
    import replay.io.native as N
    import replay.pipeline as P
    try:
        import replay.pipeline.stream as PS  # the module of the streaming pass, which calls the stages
    except ImportError:  # older trees: the pass is replay.pipeline itself
        PS = P
    try:
        from replay import jit
    except ImportError:  # older trees
        from replay import _kernels as jit
    from replay.config import ReadConfig
    timed(PS, "read_log", "read small channels")
    timed(N, "decode_prediction_message", "decode predictions")
    timed(N, "stack_predictions", "stack predictions")
    timed(PS, "align", "align")
    timed(F, "select_routes", "route selection")
    timed(F, "_project_core", "projection")
    timed(FP, "_project_core", "projection")
    timed(PS.frenet, "frenet_errors", "frenet total")
    timed(S.AlignedWriter, "write", "table spill")
    # The file write alone (on the writing thread), inside the spill (the rest of it: float32 casts, padding,
    # Arrow arrays). Older trees wrote Parquet through pyarrow.parquet.ParquetWriter.write_table.
    if hasattr(S, "_write_table"):
        timed(S, "_write_table", "table write")
    else:
        timed(S.pq.ParquetWriter, "write_table", "table write")
    if os.environ.get("UQREPLAY_BENCH_NO_SPILL") == "1":
        # The issue's definition, read + decode + align + Frenet (+ classification): no table is written.
        S.AlignedWriter.write = lambda self, aligned, keep=None: None
    with tempfile.TemporaryDirectory() as d:
        res = P.run_alignment(path, ReadConfig(workers=workers), work_dir=Path(d))
        extra = {k: c.total("complete") + c.total("partial") + c.total("no_future") for k, c in res.counts.items()}
        extra["parts"] = max((len(S.store_parts(p)) for p in res.stores.values()), default=0)
    extra["kernels"] = "numba" if jit.enabled() else "numpy"
    extra["stages"] = dict(stages)
elif mode == "main":
    # The whole main job (`uqreplay run LOG`): the pass, calibration and the three outputs, timed by phase.
    import tempfile
    import replay.pipeline.evaluate as E
    import replay.export.mcap as MA
    import replay.export.rerun as RR
    import replay.export.summary as SU
    import replay.pipeline as P
    try:
        import replay.pipeline.runner as PR  # the module of run, which calls the pass
    except ImportError:  # older trees: run is in replay.pipeline itself
        PR = P
    from replay.cli import cli
    try:  # the job's stage clock resets the high-water mark at each stage: keep the largest before each reset
        import replay.runtime.stage_clock as SC
        _reset, _peaks = SC.reset_peak_rss, [0]

        def _keep_then_reset():
            _peaks[0] = max(_peaks[0], int([l for l in open("/proc/self/status") if l.startswith("VmHWM")][0].split()[1]))
            return _reset()
        SC.reset_peak_rss = _keep_then_reset
    except (ImportError, AttributeError, OSError, IndexError):  # older trees: no stage clock
        _peaks = [0]
    # The stages where the main job looks them up (the same names in older trees): the evaluation's own parts are
    # module functions that evaluate() calls by name.
    timed(PR, "run_alignment", "read pass")
    timed(E, "_split_and_calibrate", "calibration")
    timed(E, "_calibrate_split", "calibration")  # what evaluate() calls (with the best-mode pass) in newer trees
    timed(E, "measure", "measurement")
    timed(E, "point_metrics", "measurement")
    timed(E, "reliability_by_scenario", "discrimination")
    timed(E, "repeat_splits", "repeated splits")
    timed(MA, "write_annotated_mcap", "annotated MCAP")
    timed(RR, "write_rrd", "recording")
    timed(SU, "build_summary", "summary")
    timed(SU, "write_summary", "summary")
    with tempfile.TemporaryDirectory() as d:
        cli.main(["run", str(path), "--out-dir", d, "--workers", str(workers)], standalone_mode=False)
        sizes = {f.name.split(".", 1)[1]: f.stat().st_size for f in Path(d).iterdir()}
        extra = {"stages": dict(stages), "parts": 1, "sizes": {k: v for k, v in sizes.items() if not k.endswith(".tmp")},
                 "package": str(Path(E.__file__).parents[2])}
else:
    raise SystemExit(mode)
dt = time.perf_counter() - t
rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
try:  # the high-water mark of this process alone (ru_maxrss can carry a spawning parent's into a child)
    rss = int([l for l in open("/proc/self/status") if l.startswith("VmHWM")][0].split()[1]) / 1024
    if mode == "main":  # and the marks before the stage clock's resets
        rss = max(rss, _peaks[0] / 1024)
except (OSError, IndexError):
    pass
child = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024  # the largest worker process
replay = sys.modules.get("replay")
extra["replay_file"] = getattr(replay, "__file__", None)  # the package measured (None: the bare read imports none)
print(json.dumps({"seconds": dt, "peak_rss_mb": rss, "worker_rss_mb": child, **extra}))
'''


WHOLE_JOB_STAGES = ("read pass", "calibration", "measurement", "discrimination", "annotated MCAP", "recording", "summary")


def whole_job(logs: list[Path], trees: dict[str, Path | None], repeats: int, numba: bool) -> list[tuple]:
    """Rounds of a bare read then ``uqreplay run LOG`` (default workers) with each tree, per log; the best of each.

    Returns rows (log, label, bare, job, paired ratios) where ``job`` has the child's stage times (s), the sizes of
    the outputs, its peak RSS and its largest worker's, and ``wall_s``: the subprocess's wall time as the parent saw
    it (the interpreter's start and the imports included).
    """
    rows = []
    for path in logs:
        for label, tree in trees.items():
            if numba:
                measure("warm", path, tree=tree)
        bares: list[dict] = []
        jobs: dict[str, list[dict]] = {label: [] for label in trees}
        for _ in range(repeats):
            bares.append(measure("bare", path))
            for label, tree in trees.items():
                t = time.perf_counter()
                job = measure("main", path, numba, 0, tree=tree)
                job["wall_s"] = time.perf_counter() - t
                jobs[label].append(job)
        bare = min(bares, key=lambda r: r["seconds"])
        for label in trees:
            best = min(jobs[label], key=lambda r: r["wall_s"])
            paired = [j["wall_s"] / b["seconds"] for j, b in zip(jobs[label], bares)]
            rows.append((path, label, bare, best, paired))
    return rows


def print_whole_job(rows: list[tuple]) -> None:
    """The whole job's table: ratio to the bare read, the stages, the outputs' sizes, peak RSS."""
    head = " | ".join(["log", "tree", "bare s", "job s", "job / bare", *WHOLE_JOB_STAGES, "MCAP / in", "rrd / in",
                       "peak RSS MB (largest worker)"])
    print("| " + head + " |")
    print("|" + "---|" * (len(head.split(" | "))))
    for path, label, bare, job, paired in rows:
        size = path.stat().st_size
        st = job["stages"]
        mcap = job["sizes"].get("uq.mcap", 0) / size
        rrd = job["sizes"].get("rrd", 0) / size
        cells = [path.name, label, f"{bare['seconds']:.2f}", f"{job['wall_s']:.1f}", f"{job['wall_s'] / bare['seconds']:.1f}",
                 *(f"{st.get(k, 0.0):.2f}" for k in WHOLE_JOB_STAGES), f"{mcap:.2f}", f"{rrd:.2f}",
                 f"{job['peak_rss_mb']:.0f} ({job['worker_rss_mb']:.0f})"]
        print("| " + " | ".join(cells) + " |")
    for label in dict.fromkeys(r[1] for r in rows):
        print(f"[{label}] the children imported " + ", ".join(sorted({r[3]['replay_file'] for r in rows if r[1] == label})))
    for path, label, bare, job, paired in rows:
        if len(paired) > 1:
            print(f"rounds, {path.name} [{label}]: job / bare of the same round: " + "  ".join(f"{r:.1f}" for r in paired)
                  + f" (median {statistics.median(paired):.1f})")
    sims = {}
    for path, label, bare, job, paired in rows:
        sims.setdefault(label, []).append((path.stat().st_size, max(job["peak_rss_mb"], job["worker_rss_mb"]), path.name))
    for label, pts in sims.items():
        pts = sorted(p for p in pts if p[2].startswith("sim_"))
        if len(pts) > 1:
            (s0, r0, n0), (s1, r1, n1) = pts[0], pts[-1]
            print(f"[{label}] peak RSS {n1} / {n0}: {r1 / r0:.2f}x while the log grows {s1 / s0:.2f}x")


def measure(mode: str, path: Path, numba: bool = True, workers: int = 1, spill: bool = True, tree: Path | None = None) -> dict:
    """Run one measurement in a fresh interpreter and return its JSON line.

    ``numba`` False sets UQREPLAY_NUMBA=0 in the child: the pure-numpy path. ``workers``: processes of the
    pass (0: the default, the machine's cores up to 4). ``spill`` False writes no aligned table. ``tree``: a
    checkout whose ``replay`` package the child imports instead of the installed one (``--compare-tree``).
    """
    env = {**os.environ, "UQREPLAY_NUMBA": "1" if numba else "0", "UQREPLAY_BENCH_NO_SPILL": "0" if spill else "1"}
    # As on a user's machine after the first run: the package's bytecode is cached (installed libraries have
    # theirs). Some sandboxes set PYTHONDONTWRITEBYTECODE, and every child would then compile uqreplay's
    # modules from source, about 0.1 s that the bare read does not pay. The warm-up child writes them.
    env.pop("PYTHONDONTWRITEBYTECODE", None)
    # The child imports ``tree`` (default: this checkout) and nothing else: ``python -c`` puts the working directory
    # first on sys.path, before PYTHONPATH, so the child runs in the tree, is given it as PYTHONPATH, and puts it first
    # on sys.path itself; the package it imported is checked below.
    tree = (tree or HERE.parent).resolve()
    env["PYTHONPATH"] = str(tree)
    out = subprocess.run([sys.executable, "-c", CHILD, mode, str(path.resolve()), str(workers), str(tree)],
                         capture_output=True, text=True, env=env, cwd=str(tree))
    if out.returncode:
        raise SystemExit(f"benchmark child {mode} failed:\n{out.stderr}")
    res = json.loads(out.stdout.strip().splitlines()[-1])
    imported = res.get("replay_file")
    if imported is not None and not Path(imported).resolve().is_relative_to(tree):
        raise SystemExit(f"benchmark child {mode} imported {imported}, not the tree {tree}")
    return res


def simulated_log(size_mb: float, seed: int) -> Path:
    """A simulated log of about ``size_mb`` MB, made once and cached."""
    from replay.io.native.writer import write_native_log
    from replay.sim.drive import SimConfig, simulate

    DATA.mkdir(exist_ok=True)
    path = DATA / f"sim_{int(size_mb)}MB_seed{seed}.mcap"
    if path.exists():
        return path
    # Calibrate bytes per simulated second on a short drive, then scale the duration.
    probe = DATA / "probe.mcap"
    cfg = SimConfig(seed=seed, duration_s=120.0)
    write_native_log(probe, simulate(cfg))
    rate = probe.stat().st_size / cfg.duration_s
    probe.unlink()
    duration = size_mb * 1e6 / rate
    t = time.perf_counter()
    print(f"simulating {duration:.0f} s of driving for a {size_mb:.0f} MB log ...", file=sys.stderr, flush=True)
    write_native_log(path, simulate(SimConfig(seed=seed, duration_s=duration)))
    print(f"  done in {time.perf_counter() - t:.0f} s: {path.stat().st_size / 1e6:.0f} MB", file=sys.stderr)
    return path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes-mb", default="100,500", help="comma-separated log sizes to simulate")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument(
        "--repeats", type=int, default=1,
        help="rounds of measurements (a bare read, then every configuration), interleaved; the fastest of each is kept",
    )
    ap.add_argument(
        "--kernels", choices=("both", "numba", "numpy"), default="both",
        help="which projection path to measure (numba: the compiled kernels of the 'fast' extra)",
    )
    ap.add_argument(
        "--workers", default="1,0",
        help="comma-separated process counts of the pass to measure (0: the default, the machine's cores up to 4)",
    )
    ap.add_argument("--stages", action="store_true", help="also print wall time per stage of each one-process pass")
    ap.add_argument(
        "--compare-tree", type=Path, metavar="DIR",
        help="also measure every configuration with the replay package of another checkout (e.g. a git worktree of "
             "an earlier commit), in the same rounds, after the same bare read: labelled kernels@DIRNAME",
    )
    ap.add_argument(
        "--main-job", action="store_true",
        help="also time the whole main job (uqreplay run: pass, calibration, outputs) and its peak RSS, by phase",
    )
    ap.add_argument(
        "--whole-job", action="store_true",
        help="measure only the whole main job against a bare read, per stage (read pass, calibration, measurement, "
             "discrimination, annotated MCAP, recording, summary), with the outputs' sizes and peak RSS",
    )
    ap.add_argument("--logs", default="", help="comma-separated extra logs for --whole-job (e.g. sample_logs/demo.mcap)")
    ap.add_argument(
        "--without-spill", action="store_true",
        help="also time each pass without writing the aligned tables (read + decode + align + Frenet + classify)",
    )
    args = ap.parse_args()
    try:
        from replay import jit
    except ImportError:  # older trees
        from replay import _kernels as jit
    try:
        from replay.runtime.parallel import default_workers
    except ImportError:  # older trees
        from replay.pipeline import default_workers

    paths = ["numba", "numpy"] if args.kernels == "both" else [args.kernels]
    if "numba" in paths and not jit.HAVE_NUMBA:
        print("numba is not installed: measuring the numpy path only (pip install numba)", file=sys.stderr)
        paths = [p for p in paths if p != "numba"] or ["numpy"]
    worker_counts = [int(w) for w in args.workers.split(",")]
    trees: dict[str, Path | None] = {k: None for k in paths}
    if args.compare_tree is not None:
        trees.update({f"{k}@{args.compare_tree.resolve().name}": args.compare_tree.resolve() for k in paths})
    labels = list(trees)
    if args.whole_job:
        logs = [Path(p) for p in args.logs.split(",") if p] + [simulated_log(float(x), args.seed) for x in args.sizes_mb.split(",") if x]
        print_whole_job(whole_job(logs, {k: v for k, v in trees.items() if k.startswith(paths[0])}, args.repeats, "numba" in paths))
        print("job s: `uqreplay run LOG --out-dir TMP` (default workers) as a subprocess, interpreter start included; stages: "
              "wall s of the functions the job calls (calibration: the split and the conformal radii; measurement: "
              "coverage, areas, point metrics; discrimination: the MAE and the reliability fits); bare: mcap's "
              "NonSeekingReader over every message, CRCs checked, same round; peak RSS: VmHWM of the job's process, and "
              "the largest of its workers")
        return
    rows = []
    mains = []
    for size in [float(s) for s in args.sizes_mb.split(",")]:
        path = simulated_log(size, args.seed)
        for label in labels:
            if label.startswith("numba"):
                measure("warm", path, tree=trees[label])  # compile once (numba's on-disk cache); runs then pay only its loading
        # Rounds: a bare read, then every configuration, repeated; the best of each is kept. Interleaving keeps a
        # slow spell of the shared host from landing on the baseline only (or on the passes only).
        bares: list[dict] = []
        pipes: dict[tuple[str, int], list[dict]] = {(k, w): [] for k in labels for w in worker_counts}
        no_spill: dict[tuple[str, int], list[float]] = {(k, w): [] for k in labels for w in worker_counts}
        for _ in range(args.repeats):
            bares.append(measure("bare", path))
            for kind in labels:
                numba, tree = kind.startswith("numba"), trees[kind]
                for w in worker_counts:
                    pipes[kind, w].append(measure("pipeline", path, numba, w, tree=tree))
                    if args.without_spill:
                        no_spill[kind, w].append(measure("pipeline", path, numba, w, spill=False, tree=tree)["seconds"])
        bare = min(bares, key=lambda r: r["seconds"])
        bare["spread"] = (min(b["seconds"] for b in bares), max(b["seconds"] for b in bares))
        for kind in labels:
            for w in worker_counts:
                pipe = min(pipes[kind, w], key=lambda r: r["seconds"])
                # The ratio of each round's pass to that round's bare read: the spread of the paired figures.
                pipe["paired"] = [p["seconds"] / b["seconds"] for p, b in zip(pipes[kind, w], bares)]
                if args.without_spill:
                    pipe["no_spill_s"] = min(no_spill[kind, w])
                    pipe["paired_no_spill"] = [t / b["seconds"] for t, b in zip(no_spill[kind, w], bares)]
                rows.append((path, kind, w or default_workers(), bare, pipe))
        if args.main_job:
            for label in [k for k in labels if k.startswith(paths[0])]:
                job = measure("main", path, "numba" in paths, 0, tree=trees[label])
                mains.append((path, label, bare, job))
    print(
        f"{'log':24s} {'MB':>5s} {'msgs':>7s} {'kernels':>7s} {'procs':>5s} {'bare s':>7s} {'pass s':>7s} {'ratio':>6s} "
        f"{'RSS bare':>9s} {'RSS pass':>9s} {'RSS worker':>10s}" + (f" {'no-spill s':>10s} {'ratio':>6s}" if args.without_spill else "")
    )
    for path, kind, w, bare, pipe in rows:
        # procs: processes the pass ran on (a log under 32 MB of predictions per worker uses fewer).
        worker = f"{pipe['worker_rss_mb']:9.0f}M" if pipe["parts"] > 1 else f"{'-':>10s}"
        print(
            f"{path.name:24s} {path.stat().st_size / 1e6:5.0f} {bare['messages']:7d} {kind:>7s} "
            f"{pipe['parts']:5d} {bare['seconds']:7.2f} {pipe['seconds']:7.2f} {pipe['seconds'] / bare['seconds']:6.2f} "
            f"{bare['peak_rss_mb']:8.0f}M {pipe['peak_rss_mb']:8.0f}M {worker}"
            + (f" {pipe['no_spill_s']:10.2f} {pipe['no_spill_s'] / bare['seconds']:6.2f}" if args.without_spill else "")
        )
    if args.repeats > 1:
        for path, kind, w, bare, pipe in rows:
            lo, hi = bare["spread"]
            paired = "  ".join(f"{r:.2f}" for r in pipe["paired"]) + f" (median {statistics.median(pipe['paired']):.2f})"
            extra = (
                "; without the tables " + "  ".join(f"{r:.2f}" for r in pipe["paired_no_spill"])
                + f" (median {statistics.median(pipe['paired_no_spill']):.2f})"
                if args.without_spill else ""
            )
            print(f"rounds, {path.name} [{kind}, {w} procs]: bare {lo:.2f} to {hi:.2f} s; pass / bare of the same round: {paired}{extra}")
    if args.stages:
        for path, kind, w, _, pipe in rows:
            if pipe["parts"] == 1:
                st = "  ".join(f"{k} {v:.2f}" for k, v in pipe["stages"].items())
                print(f"stages, {path.name} [{kind}, 1 process] (s, overlapping: reading runs a thread ahead): {st}")
    for kind in labels:
        for w in sorted({r[2] for r in rows}):
            sub = [r for r in rows if r[1] == kind and r[2] == w]
            if len(sub) > 1:
                (p0, _, _, _, a), (p1, _, _, _, b) = sub[0], sub[-1]
                peak_a = max(a["peak_rss_mb"], a["worker_rss_mb"])
                peak_b = max(b["peak_rss_mb"], b["worker_rss_mb"])
                grow = (peak_b - peak_a) / ((p1.stat().st_size - p0.stat().st_size) / 1e8)
                print(
                    f"[{kind}, {w} procs] peak RSS per process grows {peak_b / peak_a:.2f}x while the log grows "
                    f"{p1.stat().st_size / p0.stat().st_size:.2f}x ({grow:+.0f} MB per 100 MB of log)"
                )
    for path, label, bare, job in mains:
        st = "  ".join(f"{k} {v:.1f}" for k, v in job["stages"].items())
        peak = max(job["peak_rss_mb"], job["worker_rss_mb"])
        print(
            f"main job [{label}], {path.name} ({path.stat().st_size / 1e6:.0f} MB, default workers): {job['seconds']:.1f} s "
            f"= {job['seconds'] / bare['seconds']:.1f}x the bare read, peak RSS {peak:.0f} MB (largest process); by phase (s): {st}"
        )
    if args.without_spill:
        print("no-spill = the same pass writing no aligned table: read + decode + align + Frenet + classify")
    print(
        "ratio = (read + decode + align + Frenet + classify + spill) / bare mcap read (NonSeekingReader, "
        "validate_crcs=True), same file, same run; the numba pass includes loading its cached kernels (~0.6 s)"
    )


if __name__ == "__main__":
    main()
