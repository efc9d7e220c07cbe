"""Validation of the online calibrator under distribution shift, in replay (issue 24; docs/online.md).

For every seed: an unshifted *calibration drive* (seed 10000 + s) is aligned and calibrated offline as
``uqreplay calibrate`` does (copula, the default 25/25/50 split by agent); that calibration is what a team would
ship. Then one *test drive* per shift kind (seed s: ``none``, and ``predictor``, ``traffic``, ``mix`` from
``--shift-at-s`` on, ``replay.sim`` with the kind's default factor) is aligned, and on its complete instances, in
log time:

* **offline**: the shipped calibration applied to every instance (as ``uqreplay LOG --calibration FILE``);
* **aci**, **agaci**, **pid**: the online calibrator warm-started from the same calibration (``--calibrator online
  --calibration FILE``), defaults otherwise (``--warm-up`` instead starts each from the drive's own first outcomes).

Per predictor (both releases of each drive), class and alpha it records the long-run coverage (instance-weighted,
every scored prediction), the coverage of the predictions made after the shift, the worst 30 s window of outcome
time, the mean box area of the radii in force (finite ones; the count of infinite ones), and the recovery time:
from the first 30 s window after the shift whose coverage falls below target - 0.05 until the rolling coverage is
back to at least that (0 when none falls below, "never" when it does not come back before the end).

Printed per shift kind x method x class x alpha: the mean over drives and releases of each figure, the 5-95 %
range of the long-run coverage, and the checks the issue asks for:

* without shift: every online method's mean long-run coverage within 0.02 of target in every class;
* with a shift: the offline coverage after the shift below target (by how much), and every online method's mean
  long-run coverage within 0.03 of target in every class.

Then a real-log row: the Autoware recording of an AV2 scenario in ``../shared/data`` with a ``uqreplay predict
--model lane`` baseline (11 s, a few agents), through the main job's ``--calibrator online`` (warm-up) for each
method.

    .venv/bin/python benchmarks/online.py                                 # the full run (docs/online.md)
    .venv/bin/python benchmarks/online.py --seeds 2 --duration-s 200       # a look
    .venv/bin/python benchmarks/online.py --json out/online.json          # also every record
    .venv/bin/python benchmarks/online.py --methods offline,agaci          # one rule (with offline, for its checks)
    .venv/bin/python benchmarks/online.py --seed-list 98,99 --no-real      # the development drives (docs/online.md)

One process (the machine is shared); each drive is simulated, written, aligned and dropped.
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from replay import metrics  # noqa: E402
from replay.calibration.online import (  # noqa: E402
    OnlineConfig, OnlineMethod, arrival_times_ns, box_areas, calibrate_online, coverage_series, worst_window,
)
from replay.config import ReadConfig  # noqa: E402
from replay.model import POOLED_LABEL, SCENARIO_LABELS  # noqa: E402

ALPHAS = (0.2, 0.1, 0.05)
LABELS = (*SCENARIO_LABELS, POOLED_LABEL)
KINDS = ("none", "predictor", "traffic", "mix")
METHODS = ("offline", "aci", "agaci", "pid")
SHARED = ROOT.parent / "shared" / "data"
RECOVERY_MARGIN = 0.05


def _commit() -> str:
    try:
        return subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def align_drive(cfg: Any, work: Path, workers: int) -> dict[str, dict[str, Any]]:
    """Simulate, write and align one drive; per predictor its complete instances as arrays (the log is deleted)."""
    from replay.io.native.writer import write_native_log
    from replay.io.store.aligned import read_meta
    from replay.pipeline import load_instances, run_alignment
    from replay.sim import simulate

    work.mkdir(parents=True, exist_ok=True)
    log = work / "drive.mcap"
    write_native_log(log, simulate(cfg))
    try:
        res = run_alignment(log, ReadConfig(workers=workers), work_dir=work / "aligned")
        out = {}
        for key, store in res.stores.items():
            meta = read_meta(store)
            inst = load_instances(store)
            out[key] = {"inst": inst, "step_s": meta.step_s, "n_steps": meta.num_steps,
                        "arrival": arrival_times_ns(inst.t0_ns, meta.num_steps, meta.step_s, meta.first_step)}
        return out
    finally:
        log.unlink(missing_ok=True)


def offline_calibration(key: str, d: dict[str, Any]) -> Any:
    """The calibration ``uqreplay calibrate`` makes of one log (copula, the default split by agent)."""
    from replay.pipeline.evaluate import CalibrationConfig, evaluate
    from replay.reliability import RiskConfig

    ev = evaluate(key, d["step_s"], d["inst"], CalibrationConfig(alphas=ALPHAS), RiskConfig.from_widths(4.5, 1.75, 0.8))
    return ev.calibration


def _select(inst: Any, label: str) -> np.ndarray:
    return np.arange(inst.n) if label == POOLED_LABEL else np.flatnonzero(inst.scenario == SCENARIO_LABELS.index(label))


def recovery_s(arrival_ns: np.ndarray, covered: np.ndarray, target: float, shift_ns: int, window_ns: int) -> float:
    """Seconds from the shift until the rolling coverage is back to ``target - 0.05`` after first falling below it
    (0 when it never falls below; inf when it does not come back)."""
    times, _, rolling = coverage_series(arrival_ns, covered, window_ns)
    after = times >= shift_ns + window_ns  # windows wholly after the shift's first outcomes
    low = np.flatnonzero(after & (rolling < target - RECOVERY_MARGIN))
    if low.size == 0:
        return 0.0
    back = np.flatnonzero((np.arange(times.size) > low[0]) & (rolling >= target - RECOVERY_MARGIN))
    return float((times[back[0]] - shift_ns) / 1e9) if back.size else math.inf


def drive_records(seed: int, kind: str, key: str, d: dict[str, Any], saved: Any, shift_s: float | None,
                  methods: tuple[str, ...], warm_start: bool) -> list[dict[str, Any]]:
    """One record per method x class x alpha of one predictor of one test drive."""
    inst, arrival = d["inst"], d["arrival"]
    t_start = int(inst.t0_ns.min())
    shift_ns = t_start + int(round((shift_s or 0.0) * 1e9))
    window_ns = 30_000_000_000
    cfg_common = OnlineConfig()
    out = []
    tracks: dict[str, Any] = {}
    for m in methods:
        if m != "offline":
            oc = calibrate_online(inst.err_sd_m, inst.mode_mask, inst.scenario, inst.group, inst.t0_ns, arrival, ALPHAS,
                                  OnlineConfig(method=OnlineMethod(m)), saved=saved if warm_start else None)
            tracks[m] = oc.tracks
    for label in LABELS:
        rows = _select(inst, label)
        for a, alpha in enumerate(ALPHAS):
            target = 1.0 - alpha
            for m in methods:
                if m == "offline":
                    iv = saved.interval(label, alpha)
                    t0, arr = inst.t0_ns[rows], arrival[rows]
                    cov = (metrics.joint_covered(inst.err_sd_m[rows], inst.mode_mask[rows], iv.q_s_m, iv.q_d_m)
                           if iv.is_finite else np.ones(rows.size, bool))
                    area = metrics.mean_box_area_m2(iv.q_s_m, iv.q_d_m)
                    area, n_inf = (float(area), 0) if np.isfinite(area) else (None, rows.size)
                else:
                    tr = tracks[m][label]
                    t0, arr, cov = tr.t0_ns, tr.arrival_ns, tr.covered[a]
                    area, n_inf = box_areas(tr.radii(a)) if tr.n else (None, 0)
                after = t0 >= shift_ns if shift_s is not None else np.zeros(t0.size, bool)
                ww = worst_window(arr, cov, window_ns, cfg_common.min_window_instances)
                out.append({
                    "seed": seed, "kind": kind, "predictor": key, "method": m, "label": label, "alpha": alpha,
                    "n": int(cov.size), "coverage": float(cov.mean()) if cov.size else None,
                    "coverage_after": float(cov[after].mean()) if after.any() else None,
                    "n_after": int(after.sum()), "worst_window": ww.worst, "area": area, "n_infinite": int(n_inf),
                    "recovery_s": (recovery_s(arr, cov, target, shift_ns, window_ns)
                                   if shift_s is not None and cov.size else None),
                })
    return out


def run_simulated(seeds: list[int], kinds: tuple[str, ...], methods: tuple[str, ...], duration_s: float,
                  shift_at_s: float, work: Path, workers: int, warm_start: bool,
                  checkpoint: Path | None = None) -> list[dict[str, Any]]:
    from replay.sim import SimConfig

    records: list[dict[str, Any]] = []
    for seed in seeds:
        t = time.perf_counter()
        cal = align_drive(SimConfig(seed=10000 + seed, duration_s=duration_s), work / f"cal{seed}", workers)
        saved = {key: offline_calibration(key, d) for key, d in cal.items()}
        del cal
        for kind in kinds:
            shift = {} if kind == "none" else {"shift": kind, "shift_at_s": shift_at_s}
            test = align_drive(SimConfig(seed=seed, duration_s=duration_s, **shift), work / f"{kind}{seed}", workers)
            for key, d in test.items():
                records += drive_records(seed, kind, key, d, saved[key], None if kind == "none" else shift_at_s, methods,
                                         warm_start)
            del test
        print(f"  seed {seed}: {time.perf_counter() - t:.0f} s", file=sys.stderr, flush=True)
        if checkpoint is not None:  # the records so far, so a long run that stops later loses nothing
            checkpoint.write_text(json.dumps({"simulated": {"records": records}}, default=float))
    return records


def _mean(v: list[float]) -> float | None:
    v = [x for x in v if x is not None and math.isfinite(x)]
    return float(np.mean(v)) if v else None


def summarise(records: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per kind x method x class x alpha: means over drives and releases, ranges and checks."""
    cells: dict[tuple, list[dict[str, Any]]] = defaultdict(list)
    for r in records:
        cells[(r["kind"], r["method"], r["label"], r["alpha"])].append(r)
    rows = []
    for (kind, method, label, alpha), rs in cells.items():
        target = 1.0 - alpha
        cov = np.array([r["coverage"] for r in rs if r["coverage"] is not None])
        rec = [r["recovery_s"] for r in rs if r["recovery_s"] is not None]
        row = {
            "kind": kind, "method": method, "label": label, "alpha": alpha, "target": target, "runs": len(rs),
            "n": _mean([r["n"] for r in rs]), "coverage": _mean(list(cov)),
            "q05": float(np.quantile(cov, 0.05)) if cov.size else None,
            "q95": float(np.quantile(cov, 0.95)) if cov.size else None,
            "within_02": float(np.mean(np.abs(cov - target) <= 0.02)) if cov.size else None,
            "coverage_after": _mean([r["coverage_after"] for r in rs]),
            "worst_window": _mean([r["worst_window"] for r in rs]),
            "area": _mean([r["area"] for r in rs]), "n_infinite": _mean([r["n_infinite"] for r in rs]),
            "infinite_runs": int(sum(1 for r in rs if r["area"] is None and r["n"])),
            "recovery_median_s": float(np.median(rec)) if rec else None,
            "never_recovered": int(sum(1 for x in rec if math.isinf(x))),
        }
        if method != "offline" and row["coverage"] is not None:
            tol = 0.02 if kind == "none" else 0.03
            row["check"] = abs(row["coverage"] - target) <= tol
        if method == "offline" and kind != "none" and row["coverage_after"] is not None:
            row["shortfall_after"] = target - row["coverage_after"]
        rows.append(row)
    order = {m: i for i, m in enumerate(METHODS)}
    rows.sort(key=lambda r: (KINDS.index(r["kind"]), LABELS.index(r["label"]), -r["alpha"], order[r["method"]]))
    return rows


def _f(x: float | None, spec: str = ".3f") -> str:
    if x is None:
        return "-"
    if isinstance(x, float) and math.isinf(x):
        return "never"
    return format(x, spec)


def print_tables(rows: list[dict[str, Any]]) -> None:
    for kind in KINDS:
        sub = [r for r in rows if r["kind"] == kind]
        if not sub:
            continue
        print(f"\n### shift: {kind}\n")
        print("| class | alpha | method | long-run cov (5-95 %) | after shift | worst 30 s | area m2 | inf | recovery (median s, never) | check |")
        print("|---|---|---|---|---|---|---|---|---|---|")
        for r in sub:
            check = "" if "check" not in r else ("PASS" if r["check"] else "FAIL")
            if "shortfall_after" in r:
                check = f"short by {r['shortfall_after']:.3f}" if r["shortfall_after"] > 0 else f"not short ({-r['shortfall_after']:.3f} over)"
            rec = "-" if r["recovery_median_s"] is None else f"{_f(r['recovery_median_s'], '.0f')}, {r['never_recovered']}"
            print(f"| {r['label']} | {r['alpha']:g} | {r['method']} | {_f(r['coverage'])} ({_f(r['q05'], '.2f')}-{_f(r['q95'], '.2f')}) "
                  f"| {_f(r['coverage_after'])} | {_f(r['worst_window'])} | {_f(r['area'], '.1f')} | {_f(r['n_infinite'], '.1f')} "
                  f"| {rec} | {check} |")
    fails = [r for r in rows if r.get("check") is False]
    print(f"\nchecks: {sum(1 for r in rows if r.get('check'))} pass, {len(fails)} fail")
    for r in fails:
        print(f"  FAIL {r['kind']} {r['method']} {r['label']} alpha={r['alpha']}: {r['coverage']:.3f} vs {r['target']:.2f}")


def compact_tables(rows: list[dict[str, Any]]) -> None:
    """Per shift kind one line per class and alpha, the methods side by side (the tables of docs/online.md)."""
    by = {(r["kind"], r["label"], r["alpha"], r["method"]): r for r in rows}
    for kind in KINDS:
        if not any(r["kind"] == kind for r in rows):
            continue
        after = kind != "none"
        print(f"\n#### {kind}\n")
        print("| class | target | offline" + (" (after shift)" if after else "") + " | aci | agaci | pid | worst 30 s: off / aci / agaci / pid "
              "| area m2: off / aci / agaci / pid | infinite: aci / agaci / pid |" + (" recovery s (never): off / aci / agaci / pid |" if after else ""))
        print("|---|---|---|---|---|---|---|---|---|" + ("---|" if after else ""))
        for label in LABELS:
            for alpha in ALPHAS:
                cells = [by.get((kind, label, alpha, m)) for m in METHODS]
                if any(c is None for c in cells):
                    continue
                off, aci, agaci, pid = cells
                o = f"{_f(off['coverage'])}" + (f" ({_f(off['coverage_after'])})" if after else "")
                if off["infinite_runs"]:
                    o += f" [inf {off['infinite_runs']}/{off['runs']}]"  # replays whose shipped radii are infinite
                mark = lambda c: _f(c["coverage"]) + ("" if c.get("check", True) else " **x**")  # noqa: E731
                ww = " / ".join(_f(c["worst_window"], ".2f") for c in cells)
                area = " / ".join(_f(c["area"], ".0f") for c in cells)
                inf = " / ".join(_f(c["n_infinite"], ".0f") for c in cells[1:])
                line = f"| {label} | {1 - alpha:.2f} | {o} | {mark(aci)} | {mark(agaci)} | {mark(pid)} | {ww} | {area} | {inf} |"
                if after:
                    line += " " + " / ".join(f"{_f(c['recovery_median_s'], '.0f')} ({c['never_recovered']})" for c in cells) + " |"
                print(line)


def run_real(shared: Path, work: Path, methods: tuple[str, ...]) -> list[dict[str, Any]] | None:
    """The Autoware recording with a lane baseline: the main job's offline split, then each online rule, from a
    warm-up (which an 11 s log cannot finish) and warm-started from that split's calibration; the figures on the
    split's held-out predictions (the online rule still learns from every outcome, as deployed)."""
    rec = shared / "autoware" / "av2_0a1e6f0a_autoware.mcap"
    if not rec.exists():
        print(f"\nreal log: {rec} not found; skipped")
        return None
    from replay.baselines import BaselineConfig, BaselineModel, predict_log
    from replay.io.store.aligned import read_meta
    from replay.pipeline import run
    from replay.pipeline.evaluate import CalibrationConfig
    from replay.pipeline.instances import load_instances
    from replay.pipeline.online import evaluate_online
    from replay.reliability import RiskConfig

    log = work / "autoware_lane.mcap"
    predict_log(rec, log, BaselineConfig(model=BaselineModel.LANE))
    result = run(log, ReadConfig(workers=1), CalibrationConfig(alphas=ALPHAS), RiskConfig.from_widths(4.5, 1.75, 0.8),
                 work_dir=work / "real")
    out = []
    for key, store in result.alignment.stores.items():
        meta, inst, ev = read_meta(store), load_instances(store), result.evaluations[key]
        arrival = arrival_times_ns(inst.t0_ns, meta.num_steps, meta.step_s, meta.first_step)
        print(f"\nreal log, {key}: {inst.n} complete predictions, the last made at {(inst.t0_ns.max() - inst.t0_ns.min()) / 1e9:.1f} s, "
              f"the first outcome complete at {(arrival.min() - inst.t0_ns.min()) / 1e9:.1f} s")
        for m in (x for x in methods if x != "offline"):
            for start, saved in (("warm-up", None), ("warm start", ev.calibration)):
                oe = evaluate_online(inst, ev, OnlineConfig(method=OnlineMethod(m)), meta.num_steps, meta.first_step,
                                     saved=saved)
                for (label, alpha), c in oe.cells.items():
                    out.append({"method": m, "start": start, "predictor": key, "label": label, "alpha": alpha,
                                "n_online": c.n_online, "n_unscored": c.n_unscored, "offline": c.offline})
    print(f"\n### real log: {rec.name} + predict --model lane (11 s; figures on the offline split's held-out predictions)\n")
    print("| predictor | method | start | class | alpha | scored / unscored | held out | online cov | offline cov | offline area |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in out:
        if r["label"] not in (POOLED_LABEL, "normal_driving", "intersection"):
            continue
        off = r["offline"]
        print(f"| {r['predictor']} | {r['method']} | {r['start']} | {r['label']} | {r['alpha']:g} | {r['n_online']} / "
              f"{r['n_unscored']} | {off['n_instances']} | {_f(off['online_coverage'])} | {_f(off['coverage'])} "
              f"| {_f(off['mean_box_area_m2'], '.1f')} |")
    return out


def run_real_from_sim(shared: Path, work: Path, methods: tuple[str, ...], sim_seed: int = 7001,
                      horizon_s: float = 2.0) -> list[dict[str, Any]] | None:
    """The Autoware recording again, as a user would run it when the drive is too short to calibrate on: the same
    lane baseline (``uqreplay predict --model lane --horizon-s 2``) on a simulated drive (seed ``sim_seed``, 300 s,
    outside the simulated rows' seeds) is calibrated and saved, and the real drive is replayed with that calibration
    applied (offline) and as each online rule's warm start (``--calibrator online --calibration FILE``). A 2 s
    horizon leaves outcomes to learn from within the 11 s drive (at 6 s, none arrives before the last complete
    prediction is made). Everything goes through the CLI; the figures are read from the runs' summary.json."""
    rec = shared / "autoware" / "av2_0a1e6f0a_autoware.mcap"
    if not rec.exists():
        print(f"\nreal log from a simulated calibration: {rec} not found; skipped")
        return None

    def cli(*args: str) -> None:
        subprocess.run([sys.executable, "-m", "replay.cli", *args], check=True, cwd=ROOT,
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)

    sim, sim_lane, real_lane, cal = (work / n for n in ("sim.mcap", "sim_lane.mcap", "real_lane.mcap", "sim_cal.json"))
    topic = ("--topic", "predictions=/prediction/baseline_lane")
    cli("simulate", "--seed", str(sim_seed), "--duration-s", "300", "-o", str(sim))
    cli("predict", str(sim), "--out", str(sim_lane), "--model", "lane", "--rate-hz", "2", "--horizon-s", str(horizon_s))
    cli("predict", str(rec), "--out", str(real_lane), "--model", "lane", "--horizon-s", str(horizon_s))
    cli(str(sim_lane), "--out-dir", str(work / "sim_out"), "--no-mcap", "--no-rrd", "--save-calibration", str(cal), *topic)
    out = []
    for m in (x for x in methods if x != "offline"):
        d = work / f"real_{m}"
        cli(str(real_lane), "--out-dir", str(d), "--no-mcap", "--no-rrd", "--calibrator", "online", "--online-method", m,
            "--calibration", str(cal), *topic)
        summary = json.loads((d / "real_lane.summary.json").read_text())
        for key, pred in summary["predictors"].items():
            for label, sc in pred["scenarios"].items():
                for alpha, c in sc["alphas"].items():
                    if c.get("n_online"):
                        out.append({"method": m, "predictor": key, "label": label, "alpha": float(alpha), "online": c})
    print(f"\n### real log from a simulated calibration: {rec.name} + predict --model lane --horizon-s {horizon_s:g}, "
          f"warm-started from the same baseline's calibration on simulated drive {sim_seed}\n")
    print("| class | alpha | method | scored | online coverage | whole plane | online area m2 | offline coverage | offline area m2 |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in sorted(out, key=lambda r: (r["label"], -r["alpha"], r["method"])):
        c, off = r["online"], r["online"]["offline"]
        print(f"| {r['label']} | {r['alpha']:g} | {r['method']} | {c['n_online']} | {_f(c['coverage'])} | {c['n_infinite']} "
              f"| {_f(c['mean_box_area_m2'], '.1f')} | {_f(off['coverage'])} | {_f(off['mean_box_area_m2'], '.1f')} |")
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=20, help="drives per shift kind (seeds 1..N)")
    ap.add_argument("--seed-list", help="these seeds instead of 1..N, comma-separated (the development drives: 98,99)")
    ap.add_argument("--duration-s", type=float, default=300.0)
    ap.add_argument("--shift-at-s", type=float, default=150.0)
    ap.add_argument("--kinds", default=",".join(KINDS))
    ap.add_argument("--methods", default=",".join(METHODS))
    ap.add_argument("--warm-up", action="store_true", help="start the online methods from each drive's first outcomes")
    ap.add_argument("--workers", type=int, default=1, help="processes of each drive's streaming pass")
    ap.add_argument("--shared", type=Path, default=SHARED)
    ap.add_argument("--no-real", action="store_true")
    ap.add_argument("--real-only", action="store_true", help="only the real-log row")
    ap.add_argument("--from-json", type=Path, help="print the tables of a saved run (--json) instead of running")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    kinds, methods = tuple(args.kinds.split(",")), tuple(args.methods.split(","))
    if args.from_json:
        saved = json.loads(args.from_json.read_text())
        rows = summarise(saved["simulated"]["records"])
        print_tables(rows)
        compact_tables(rows)
        return 0
    start = time.perf_counter()
    print(f"# online calibrator benchmark, {datetime.date.today().isoformat()}, commit {_commit()}")
    print(f"command: {' '.join(['python', 'benchmarks/online.py', *(argv if argv is not None else sys.argv[1:])])}")
    print(f"{'seeds ' + args.seed_list if args.seed_list else f'{args.seeds} seeds'} x kinds {kinds}, SimConfig(duration_s={args.duration_s:g}), shift at {args.shift_at_s:g} s "
          f"(default factors), alphas {ALPHAS}; online {'warm-up' if args.warm_up else 'warm-started from the calibration drive'}; "
          f"defaults {OnlineConfig()}")
    out: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="online-bench-") as tmp:
        work = Path(tmp)
        if not args.real_only:
            checkpoint = args.json.with_suffix(".partial.json") if args.json else None
            if checkpoint is not None:
                checkpoint.parent.mkdir(parents=True, exist_ok=True)
            seeds = [int(x) for x in args.seed_list.split(",")] if args.seed_list else list(range(1, args.seeds + 1))
            records = run_simulated(seeds, kinds, methods, args.duration_s, args.shift_at_s,
                                    work, args.workers, not args.warm_up, checkpoint)
            rows = summarise(records)
            print_tables(rows)
            compact_tables(rows)
            out["simulated"] = {"records": records, "rows": rows}
        if not args.no_real:
            out["real"] = run_real(args.shared, work, methods)
            out["real_from_sim"] = run_real_from_sim(args.shared, work, methods)
    print(f"\nwall time {time.perf_counter() - start:.0f} s")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=1, default=lambda x: None if x is None else float(x)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
