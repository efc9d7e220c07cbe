"""The main job's online calibration (``--calibrator online``): per predictor, the online calibrator over its
complete instances in log time, and per class and alpha the figures the outputs report, beside the offline
split's on the same instances.

The offline evaluation runs as always (its split, radii, held-out figures and reliability fits). The online
calibrator then scores every complete instance made once its class has a basis (``docs/online.md``), and the
offline radii are measured on the instances both scored: the online ones that are held out by the offline split
(all of them when a saved calibration was applied). Both coverages there are instance-weighted, the quantity
the online bounds are about.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

import numpy as np

from replay import metrics
from replay.calibration import CalibrationSet
from replay.calibration.online import (
    ClassTrack, OnlineCalibration, OnlineConfig, OnlineMethod, aci_bound, arrival_times_ns, box_areas, calibrate_online,
    pid_bound, worst_window,
)
from replay.pipeline.evaluate import BLOCK_ELEMENTS, Evaluation, Instances
from replay.runtime.memory import release_free_memory
from replay.typing import NDArrayBool, NDArrayInt

if TYPE_CHECKING:
    from replay.calibration import CalibrationFile
    from replay.pipeline.runner import RunResult


@dataclass(frozen=True)
class OnlineCell:
    """What is reported of one (class, alpha) of the online calibration.

    Attributes:
        calibrator: ``online-aci``, ``online-agaci`` or ``online-pid``.
        n_online: predictions scored online (made once the class had a basis); n_unscored: made before.
        coverage: long-run coverage, the fraction of the scored predictions covered (None without any).
        worst_window_coverage: the worst coverage over windows of ``window_s`` of outcome time holding at least
            ``min_window_instances`` predictions (None without such a window).
        mean_box_area_m2: mean over scored predictions with finite radii of the box area in force; n_infinite:
            predictions whose radii in force were infinite.
        max_pending: the most predictions awaiting their outcome at once (P).
        long_run_bound: the rule's bound on |long-run miscoverage - alpha| for these n and P (None for AgACI).
        guarantee, guarantee_text: ``long_run`` or ``none``, and the statement.
        offline: the offline calibration's figures on the same predictions (see the module docstring).
    """

    calibrator: str
    alpha: float
    n_online: int
    n_unscored: int
    coverage: float | None
    worst_window_coverage: float | None
    window_s: float
    mean_box_area_m2: float | None
    n_infinite: int
    max_pending: int
    long_run_bound: float | None
    guarantee: str
    guarantee_text: str
    offline: dict[str, Any]


@dataclass(frozen=True, eq=False)
class OnlineEvaluation:
    """The online calibration of one predictor and its cells ``{(label, alpha): OnlineCell}``."""

    predictor: str
    calibration: OnlineCalibration
    cells: dict[tuple[str, float], OnlineCell]
    first_step: int

    @property
    def config(self) -> OnlineConfig:
        """The rule and its parameters."""
        return self.calibration.config


def _bound(cfg: OnlineConfig, alpha: float, pending: int, n: int) -> tuple[float | None, str, str]:
    if n == 0:
        return None, "none", "no guarantee: no prediction of this class was scored online"
    if cfg.method is OnlineMethod.AGACI:
        return None, "none", ("no guarantee: AgACI's aggregate has no long-run coverage bound (Zaffran et al. 2022); "
                              "each of its ACI experts has one")
    if cfg.method is OnlineMethod.ACI:
        b = aci_bound(alpha, cfg.gamma, pending, n)
        rule = f"ACI, gamma {cfg.gamma:g}"
    else:
        b = pid_bound(alpha, cfg.pid_eta, pending, n)
        rule = f"PID, eta {cfg.pid_eta:g}"
    return b, "long_run", (f"|long-run miscoverage - {alpha:g}| <= {b:.3g} for any sequence of outcomes ({rule}; "
                           f"{n} predictions, at most {pending} awaiting their outcome at once)")


def _covered_offline(inst: Instances, rows: NDArrayInt, q_s: np.ndarray, q_d: np.ndarray) -> NDArrayBool:
    """Joint coverage of the instances ``rows`` (sorted) by fixed radii, block by block."""
    out = np.zeros(rows.size, bool)
    size = max(1, BLOCK_ELEMENTS // max(1, int(np.prod(inst.err_sd_m.shape[1:]))))
    for start in range(0, rows.size, size):
        r = rows[start:start + size]
        out[start:start + size] = metrics.joint_covered(inst.err_sd_m[r], inst.mode_mask[r], q_s, q_d)
    return out


def _offline_same(inst: Instances, ev: Evaluation, tr: ClassTrack, alpha: float, a: int, test: NDArrayBool,
                  cfg: OnlineConfig) -> dict[str, Any]:
    """The offline calibration's figures on the scored predictions it holds out."""
    iv = ev.calibration.interval(tr.label, alpha)
    keep = np.flatnonzero(test[tr.rows])
    out: dict[str, Any] = {"calibrator": f"offline-{ev.calibration.method.value}", "n_instances": int(keep.size),
                           "status": iv.status.value, "guarantee": iv.guarantee.value}
    area = metrics.mean_box_area_m2(iv.q_s_m, iv.q_d_m)
    out["mean_box_area_m2"] = float(area) if np.isfinite(area) else None
    if keep.size == 0 or not iv.is_finite:
        out.update(coverage=None, worst_window_coverage=None, online_coverage=_mean(tr.covered[a, keep]))
        return out
    order = np.argsort(tr.rows[keep], kind="stable")
    cov = np.empty(keep.size, bool)
    cov[order] = _covered_offline(inst, tr.rows[keep][order], iv.q_s_m, iv.q_d_m)
    ww = worst_window(tr.arrival_ns[keep], cov, int(round(cfg.window_s * 1e9)), cfg.min_window_instances)
    out.update(coverage=float(cov.mean()), worst_window_coverage=ww.worst, online_coverage=_mean(tr.covered[a, keep]))
    return out


def _mean(x: np.ndarray) -> float | None:
    return float(np.mean(x)) if x.size else None


def evaluate_online(
    inst: Instances, ev: Evaluation, cfg: OnlineConfig, n_steps: int, first_step: int = 1,
    saved: CalibrationSet | None = None, probe_t0_ns: NDArrayInt | None = None, probe_scenario: NDArrayInt | None = None,
) -> OnlineEvaluation:
    """The online calibration of one predictor and its figures beside the offline evaluation ``ev``.

    Args:
        inst: the predictor's complete instances (the evaluation's, in its order).
        ev: its offline evaluation (split and radii).
        cfg: the online rule.
        n_steps, first_step: the horizon and its convention (outcome times).
        saved: the saved calibration applied, if any: the online calibrator starts from it.
        probe_t0_ns, probe_scenario: the incomplete predictions (t0 and class, in store order): the regions in
            force at their t0 are recorded for the outputs; nothing is scored there.
    """
    arrival = arrival_times_ns(inst.t0_ns, n_steps, ev.step_s, first_step)
    oc = calibrate_online(inst.err_sd_m, inst.mode_mask, inst.scenario, inst.group, inst.t0_ns, arrival,
                          ev.calibration.alphas, cfg, saved=saved, probe_t0_ns=probe_t0_ns, probe_scenario=probe_scenario)
    test = np.zeros(inst.n, bool)
    test[ev.split.test_idx] = True
    window_ns = int(round(cfg.window_s * 1e9))
    cells = {}
    for label, tr in oc.tracks.items():
        for a, alpha in enumerate(oc.alphas):
            area, n_inf = box_areas(tr.radii(a)) if tr.n else (None, 0)
            ww = worst_window(tr.arrival_ns, tr.covered[a], window_ns, cfg.min_window_instances)
            bound, guarantee, text = _bound(cfg, alpha, tr.max_pending, tr.n)
            cells[(label, alpha)] = OnlineCell(
                calibrator=cfg.label, alpha=alpha, n_online=tr.n, n_unscored=tr.n_unscored,
                coverage=_mean(tr.covered[a]), worst_window_coverage=ww.worst, window_s=cfg.window_s,
                mean_box_area_m2=area, n_infinite=n_inf, max_pending=tr.max_pending, long_run_bound=bound,
                guarantee=guarantee, guarantee_text=text, offline=_offline_same(inst, ev, tr, alpha, a, test, cfg),
            )
    return OnlineEvaluation(ev.predictor, oc, cells, int(first_step))


def run_online(result: RunResult, cfg: OnlineConfig, saved: CalibrationFile | None = None) -> dict[str, OnlineEvaluation]:
    """The online calibration of every predictor of a run (its aligned tables must still exist), one at a time;
    each predictor's evaluation in ``result`` then carries it (``Evaluation.online``), for the outputs."""
    from replay.io.store.aligned import read_columns, read_meta
    from replay.pipeline.instances import load_instances

    out = {}
    for key, store in result.alignment.stores.items():
        meta = read_meta(store)
        inst = load_instances(store, lazy=True)
        rows = read_columns(store, ["t0_ns", "scenario"], filter_complete=False)
        incomplete = rows["completeness"] != 0
        out[key] = evaluate_online(inst, result.evaluations[key], cfg, meta.num_steps, meta.first_step,
                                   saved=saved.get(key) if saved is not None else None,
                                   probe_t0_ns=rows["t0_ns"][incomplete].astype(np.int64),
                                   probe_scenario=rows["scenario"][incomplete].astype(np.int64))
        result.evaluations[key] = replace(result.evaluations[key], online=out[key])
        del inst
        release_free_memory()
    return out
