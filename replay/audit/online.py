"""``uqreplay audit --calibrator online``: the two releases under the online calibrator, on the same drives.

Both releases run the online calibrator with the same rule over their paired instances in log time, the logs
one after another (each log's times shifted to start after the previous one's last outcome, so the state is
carried from drive to drive as a deployed calibrator's would be). Per class and alpha the audit reports each
release's long-run coverage with its bound, its worst 30 s window and its mean box area in force, and compares
the areas: the paired difference (candidate - baseline) over the predictions both scored with finite radii,
with a studentised cluster-bootstrap interval over the independent units (agents, or logs) at the audit's
``--confidence`` per comparison, as a family of its own (``online``; not part of the offline families'
simultaneous statement). Lower is better. Where a release's long-run coverage misses its target by more than its
bound (or by more than 0.03 without one: AgACI), or where more than 10 % of a release's predictions had infinite
radii, the areas are not compared (``insufficient_data``, and the note says so): a smaller region that does not
cover is not better, and a mean over the finite ones would compare different predictions.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from replay.audit.intervals import Multiplicity, symmetric_intervals
from replay.audit.pairing import PairedInstances
from replay.audit.resampling import ratio_means_se, stratified_unit_weights, unit_sums
from replay.audit.verdicts import Verdict, verdict
from replay.calibration.online import OnlineConfig, arrival_times_ns, calibrate_online, worst_window
from replay.pipeline.evaluate import ALL_LABELS
from replay.pipeline.online import _bound

__all__ = ["ONLINE_TOLERANCE", "online_comparisons", "sequential_times"]

ONLINE_TOLERANCE = 0.03
"""Without a long-run bound (AgACI), a release within this of its target counts as covering."""
MAX_INFINITE = 0.1
"""Areas are compared only where at most this share of a release's predictions had infinite radii: the paired
mean over the finite ones would otherwise compare the easy predictions of the release with more infinite ones."""


def sequential_times(paired: PairedInstances, n_steps: int, step_s: float, first_step: int) -> tuple[np.ndarray, np.ndarray]:
    """(t0, arrival) of the paired instances with each log's times shifted to start after the previous log's last
    outcome (one log: unchanged)."""
    t0 = paired.baseline.t0_ns.astype(np.int64).copy()
    sizes = [r.size for r in paired.rows_baseline] or [t0.size]
    arrival = arrival_times_ns(t0, n_steps, step_s, first_step)
    start, offset = 0, 0
    for size in sizes:
        sl = slice(start, start + size)
        if size:
            shift = offset - int(t0[sl].min())
            t0[sl] += shift
            arrival[sl] += shift
            offset = int(arrival[sl].max()) + 1
        start += size
    return t0, arrival


def _areas(radii: np.ndarray) -> np.ndarray:
    """(n,) per prediction the box area in force (mean over steps of 4 q_s q_d); inf where a radius is."""
    with np.errstate(invalid="ignore"):
        a = (4.0 * radii[:, :, 0] * radii[:, :, 1]).mean(axis=1)
    return np.where(np.isfinite(radii).all(axis=(1, 2)), a, np.inf)


def online_comparisons(baseline: str, candidate: str, paired: PairedInstances, step_s: float, first_step: int,
                       cfg: OnlineConfig, alphas: tuple[float, ...], resamples: int, boot_seed: int, confidence: float,
                       min_units: int) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """The online family of comparisons (``online_box_area_m2``) and each release's online figures.

    Returns:
        The comparisons (the audit's comparison dicts, family ``online``) and the ``online`` block of the result:
        the config and per release, class and alpha the long-run coverage, bound, worst window, area, counts.
    """
    a, b = paired.baseline, paired.candidate
    n_steps = a.err_sd_m.shape[2]
    t0, arrival = sequential_times(paired, n_steps, step_s, first_step)
    runs = {}
    for name, inst in ((baseline, a), (candidate, b)):
        runs[name] = calibrate_online(inst.err_sd_m, inst.mode_mask, a.scenario, a.group, t0, arrival, alphas, cfg)
    units, unit = np.unique(a.group.astype(str), return_inverse=True)
    unit = unit.reshape(-1)
    w = stratified_unit_weights(np.zeros(units.size, np.int64), resamples, np.random.default_rng([boot_seed, 24]))
    ones = np.ones((1, units.size))
    window_ns = int(round(cfg.window_s * 1e9))
    releases: dict[str, Any] = {baseline: {}, candidate: {}}
    rows, diffs, diff_star, se, se_star = [], [], [], [], []
    for label in ALL_LABELS:
        ta, tb = runs[baseline].tracks[label], runs[candidate].tracks[label]
        common, ia, ib = np.intersect1d(ta.rows, tb.rows, return_indices=True)
        for k, alpha in enumerate(alphas):
            cells = {}
            for name, tr, idx in ((baseline, ta, ia), (candidate, tb, ib)):
                area = _areas(tr.radii(k, idx)) if idx.size else np.zeros(0)
                cov = tr.covered[k, idx]
                bound, guarantee, _ = _bound(cfg, alpha, tr.max_pending, tr.n)
                ww = worst_window(tr.arrival_ns[idx], cov, window_ns, cfg.min_window_instances)
                long_run = float(cov.mean()) if cov.size else None
                tol = bound if bound is not None else ONLINE_TOLERANCE
                cells[name] = {
                    "coverage": long_run, "long_run_bound": bound, "guarantee": guarantee,
                    "worst_window_coverage": ww.worst, "n_online": int(idx.size),
                    "n_infinite": int(np.isinf(area).sum()),
                    "mean_box_area_m2": float(area[np.isfinite(area)].mean()) if np.isfinite(area).any() else None,
                    "covers": long_run is not None and abs(long_run - (1.0 - alpha)) <= tol,
                    "_area": area,
                }
            for name in (baseline, candidate):
                releases[name].setdefault(label, {})[repr(float(alpha))] = {k2: v for k2, v in cells[name].items() if k2 != "_area"}
            both = np.isfinite(cells[baseline]["_area"]) & np.isfinite(cells[candidate]["_area"])
            u = unit[common[both]] if both.any() else np.zeros(0, np.int64)
            n_units = int(np.unique(u).size)
            d = cells[candidate]["_area"][both] - cells[baseline]["_area"][both]
            sums = unit_sums(u, units.size, d)[:, None] if d.size else np.zeros((units.size, 1))
            counts = unit_sums(u, units.size, np.ones(d.size))[:, None] if d.size else np.zeros((units.size, 1))
            m_star, s_star = ratio_means_se(w, sums, counts)
            m_obs, s_obs = ratio_means_se(ones, sums, counts)
            notes = []
            if n_units < min_units:
                notes.append(f"{n_units} units < {min_units}")
            short = [n for n in (baseline, candidate) if not cells[n]["covers"]]
            if short:
                notes.append("not compared: long-run coverage of " + ", ".join(short) + " off target by more than "
                             + ("its bound" if cfg.method.value != "agaci" else f"{ONLINE_TOLERANCE:g}"))
            n_inf = cells[baseline]["n_infinite"] + cells[candidate]["n_infinite"]
            too_many = [n for n in (baseline, candidate)
                        if cells[n]["n_infinite"] > MAX_INFINITE * max(cells[n]["n_online"], 1)]
            if too_many:
                notes.append("not compared: more than " + f"{MAX_INFINITE:.0%}" + " of the predictions of "
                             + ", ".join(too_many) + " had infinite radii")
            elif n_inf:
                notes.append(f"{n_inf} predictions with infinite radii left out of the paired means")
            rows.append({"metric": "online_box_area_m2", "scenario": label, "alpha": float(alpha),
                         "baseline": cells[baseline]["mean_box_area_m2"], "candidate": cells[candidate]["mean_box_area_m2"],
                         "lower_is_better": True, "n_units": n_units, "note": "; ".join(notes), "family": "online",
                         "_sufficient": n_units >= min_units and not short and not too_many and d.size > 0})
            diffs.append(float(m_obs[0, 0]))
            diff_star.append(m_star[:, 0])
            se.append(float(s_obs[0, 0]))
            se_star.append(s_star[:, 0])
    iv = symmetric_intervals(np.array(diffs), np.stack(diff_star, axis=1), confidence, Multiplicity.PER_COMPARISON,
                             np.array(se), np.stack(se_star, axis=1))
    out = []
    for j, r in enumerate(rows):
        ok = r.pop("_sufficient") and bool(iv.valid[j])
        lo, hi = float(iv.lo[j]), float(iv.hi[j])
        v = verdict(lo, hi, True, ok)
        r.update(diff=_num(diffs[j]), ci=[_num(lo), _num(hi)] if ok else None, verdict=v.value,
                 baseline=_num(r["baseline"]), candidate=_num(r["candidate"]))
        if v is Verdict.INSUFFICIENT_DATA and not r["note"]:
            r["note"] = "no finite interval"
        out.append(r)
    block = {"calibrator": cfg.label, "config": _config(cfg), "releases": releases,
             "logs_in_sequence": list(paired.logs), "confidence": float(confidence)}
    return out, block


def _num(x: Any) -> float | None:
    if x is None:
        return None
    f = float(x)
    return round(f, 6) if math.isfinite(f) else None


def _config(cfg: OnlineConfig) -> dict[str, Any]:
    from replay.config import to_jsonable

    return to_jsonable(cfg)


def attach(result: dict[str, Any], comparisons: list[dict[str, Any]], block: dict[str, Any]) -> None:
    """Add the online family to an audit result: its comparisons (and their counts in the summary), its block."""
    from replay.audit.result import summarise

    result["comparisons"] = list(result["comparisons"]) + comparisons
    result["summary"] = summarise(result["comparisons"])
    result["online"] = block


def run_online_family(audit: Any, paired: PairedInstances, step_s: float, first_step: int, opts: Any) -> None:
    """Compare the releases under ``opts.online`` and add the family to ``audit.result`` (in place)."""
    from replay.audit.compare import MIN_UNITS

    comps, block = online_comparisons(
        audit.result["baseline"], audit.result["candidate"], paired, step_s, first_step, opts.online,
        tuple(opts.calibration.alphas), opts.resamples, opts.boot_seed, opts.confidence, MIN_UNITS,
    )
    attach(audit.result, comps, block)
