"""What a fleet gives: every predictor x class x alpha cell of a fleet calibration, against each log's own.

    python benchmarks/fleet_cells.py                                  # 80 drives of 60 s, logs as units
    python benchmarks/fleet_cells.py --logs 8 --unit agent            # 8 drives, agents (namespaced by log) as units

The drives are ``uqreplay simulate --seed N --duration-s 60`` for N = 1..LOGS, cached in benchmarks/data/fleet/
(git-ignored, shared with bench_fleet.py). The fleet runs on a local cluster (``--workers``) into a cached output
folder, so a rerun reuses every partition. Then, per cell:

- the fleet's status and guarantee (``ok`` under the marginal guarantee needs 1/alpha - 1 units in D2), its D2
  units, held-out coverage and its 95 % interval over the held-out units (``coverage_ci_95``: the cluster
  bootstrap hulled with an exact interval, docs/method.md);
- each log calibrated alone from the same dataset (split by agent within the log, as ``uqreplay LOG`` does): how
  many logs draw a band in the cell at all, and the narrowest interval among them;
- whether the fleet's interval is narrower than every single log's.

- with ``--split-seeds N``: the realized held-out coverage of the fleet's cell over the split seeds 0..N-1 (its
  mean and range, and how often it fell below 1 - alpha): the guarantee is marginal, on average over
  calibration draws, and one split with 20 logs in D2 spreads widely around it.

It prints a Markdown table (and ``--json`` writes the figures). Nothing here is tuned: the split seed is 0.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
sys.path.insert(0, str(HERE))

from bench_fleet import DATA, _logs  # noqa: E402


def _cells(ev) -> dict[tuple[str, float], dict]:  # noqa: ANN001 - an Evaluation
    from replay.calibration import CalibrationStatus

    out = {}
    for (label, alpha), im in ev.intervals.items():
        iv = ev.calibration.interval(label, alpha)
        ci = im.coverage_ci_95
        out[(label, alpha)] = {
            "status": iv.status.value, "guarantee": iv.guarantee.value, "n_units_cal": int(iv.n_units),
            "n1": int(iv.n1), "n2": int(iv.n2), "detail": iv.detail,
            "n_needed": None if iv.status is CalibrationStatus.OK else int(iv.n_needed),
            "n_units_test": int(im.n_units_test), "coverage": im.coverage,
            "ci": None if ci is None else [float(ci[0]), float(ci[1])],
            "width": None if ci is None else float(ci[1] - ci[0]),
        }
    return out


def _seed_figures(values: list[float] | None, alpha: float) -> dict | None:
    """Mean, range and the share below 1 - alpha of a cell's realized coverage over the split seeds."""
    if not values:
        return None
    return {"n": len(values), "mean": sum(values) / len(values), "min": min(values), "max": max(values),
            "below_target": sum(v < 1 - alpha for v in values) / len(values)}


def _over_seeds(fs, root, logs, unit: str | None, seeds: int) -> dict[str, dict[tuple[str, float], list[float]]]:  # noqa: ANN001
    """Per predictor and cell, the realized held-out coverage of the split seeds 0..seeds-1 (the errors read once)."""
    import numpy as np

    from replay.calibration import CalibrationSet
    from replay.fleet.calibrate import load_fleet_instances
    from replay.pipeline.evaluate import CalibrationConfig, Instances, _split_and_calibrate, measure

    cfg = CalibrationConfig(unit=unit)
    out: dict[str, dict[tuple[str, float], list[float]]] = {}
    keys = sorted({k for lg in logs for k, p in lg.record["predictors"].items() if p["partition"]})
    for key in keys:
        fi = load_fleet_instances(fs, root, key, logs, unit)
        inst = fi.instances
        err = inst.err_sd_m[np.arange(inst.n)]
        # measure(union=False) reads no path but the errors: the others stand in for them
        inst = Instances(err, err, inst.mode_mask, inst.mode_prob, err, err[:, 0], inst.scenario, inst.group, inst.t0_ns)
        cells: dict[tuple[str, float], list[float]] = {}
        for seed in range(seeds):
            split, ivs = _split_and_calibrate(inst, cfg, seed)
            cs = CalibrationSet(key, fi.step_s, err.shape[2], cfg.method, tuple(cfg.alphas), ivs, {"seed": seed})
            for cell, im in measure(inst, cs, rows=split.test_idx, coverage=cfg.coverage, seed=seed, union=False).items():
                if im.coverage is not None:
                    cells.setdefault(cell, []).append(float(im.coverage))
        out[key] = cells
        del fi, inst, err
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--logs", type=int, default=80)
    ap.add_argument("--duration-s", type=float, default=60.0)
    ap.add_argument("--unit", default="log", choices=["log", "agent"])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--split-seeds", type=int, default=0, help="also the realized coverage over split seeds 0..N-1")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()

    from replay.config import ReadConfig
    from replay.fleet import ClusterOptions, FleetLog, FleetOptions, calibrate_fleet, run_fleet
    from replay.fleet.runner import _out_root
    from replay.pipeline.evaluate import CalibrationConfig
    from replay.reliability import RiskConfig

    logs = _logs(args.logs, args.duration_s)
    out = DATA / f"cells_d{int(args.duration_s)}_n{args.logs}"
    risk = RiskConfig.from_widths(4.5, 1.75, 0.8)
    t = time.perf_counter()
    result = run_fleet(FleetOptions(
        logs=tuple(str(p) for p in logs), out_dir=str(out), read=ReadConfig(), calibration=CalibrationConfig(unit=args.unit),
        risk=risk, cluster=ClusterOptions(workers=args.workers), html=False,
    ), say=lambda s: None)
    fleet_s = time.perf_counter() - t
    fleet = {key: _cells(ev) for key, ev in result.evaluations.items()}
    fs, root, _, _ = _out_root(str(out), {})
    single: dict[str, dict[tuple[str, float], list[dict]]] = {key: {} for key in fleet}
    for rec in result.records:
        _, evs, _, _ = calibrate_fleet(fs, root, [FleetLog(rec["log"], rec["name"], rec)], CalibrationConfig(), risk)
        for key, ev in evs.items():
            for cell, fig in _cells(ev).items():
                single[key].setdefault(cell, []).append({"log": rec["log"], **fig})
    spread = _over_seeds(fs, root, [FleetLog(r["log"], r["name"], r) for r in result.records],
                         args.unit if args.logs > 1 else None, args.split_seeds) if args.split_seeds else {}
    rows = []
    for key, cells in fleet.items():
        for (label, alpha), fig in cells.items():
            alone = sorted((s for s in single[key].get((label, alpha), []) if s["width"] is not None),
                           key=lambda s: s["width"])
            widths = [s["width"] for s in alone]
            narrowest = widths[0] if widths else None
            rows.append({
                "predictor": key, "scenario": label, "alpha": alpha, **fig,
                "single_logs_with_ci": len(widths), "single_narrowest_width": narrowest,
                "single_median_width": widths[len(widths) // 2] if widths else None,
                "narrower_than_every_log": fig["width"] is not None and (narrowest is None or fig["width"] < narrowest),
                "seeds": _seed_figures(spread.get(key, {}).get((label, alpha)), alpha),
                "single_narrower_than_fleet": [
                    {k: s[k] for k in ("log", "coverage", "ci", "n_units_test")} for s in alone
                    if fig["width"] is not None and s["width"] <= fig["width"]],
            })
    ok = sum(r["status"] == "ok" and r["guarantee"] == "marginal" for r in rows)
    narrower = sum(r["narrower_than_every_log"] for r in rows)
    num = lambda x, d=3: "–" if x is None else f"{x:.{d}f}"  # noqa: E731
    print(f"{args.logs} drives of {args.duration_s:g} s, units: {result.summary['guarantee']['unit']}; "
          f"fleet run {fleet_s:.0f} s; {ok}/{len(rows)} cells ok (marginal); fleet CI narrower than every single "
          f"log's in {narrower}/{len(rows)}\n")
    seeds = f" | coverage over {args.split_seeds} split seeds: mean [min, max], share below 1 − α" if spread else ""
    print("| predictor | class | α | status | D2 units (needed) | coverage | 95 % CI | width | logs with a CI alone "
          f"| narrowest alone | median alone | narrower{seeds} |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|" + ("---|" if spread else ""))
    for r in rows:
        need = "" if r["n_needed"] is None else f" ({r['n_needed']})"
        ci = "–" if r["ci"] is None else f"[{r['ci'][0]:.3f}, {r['ci'][1]:.3f}]"
        print(f"| {r['predictor']} | {r['scenario']} | {r['alpha']:g} | {r['status']} | {r['n_units_cal']}{need} | "
              f"{num(r['coverage'])} | {ci} | {num(r['width'])} | {r['single_logs_with_ci']}/{args.logs} | "
              f"{num(r['single_narrowest_width'])} | {num(r['single_median_width'])} | "
              f"{'yes' if r['narrower_than_every_log'] else 'no'} |" + (
                  "" if not spread else " – |" if r["seeds"] is None else
                  f" {r['seeds']['mean']:.3f} [{r['seeds']['min']:.3f}, {r['seeds']['max']:.3f}], "
                  f"{r['seeds']['below_target']:.2f} |"))
    for r in rows:
        if r["status"] != "ok":
            print(f"\n{r['predictor']} {r['scenario']} alpha {r['alpha']:g}: n1 {r['n1']}, n2 {r['n2']}: {r['detail']}")
        if r["single_narrower_than_fleet"]:
            print(f"\n{r['predictor']} {r['scenario']} alpha {r['alpha']:g}: logs alone with an interval no wider "
                  f"than the fleet's: {r['single_narrower_than_fleet']}")
    if args.json:
        args.json.write_text(json.dumps({"logs": args.logs, "duration_s": args.duration_s, "unit": args.unit,
                                         "fleet_s": round(fleet_s, 1), "ok": ok, "narrower": narrower, "cells": rows},
                                        indent=2) + "\n")


if __name__ == "__main__":
    main()
