"""Calibrate, measure and discriminate one predictor, over arrays of aligned complete instances.

Pure functions: the pipeline loads the arrays (from the aligned tables) and passes them in.

* Split: within one log, by agent (every prediction of one agent on one side); across logs, by log. The
  calibration part is split again into D1 and D2. The split is seeded and recorded (as group keys).
* Calibration per scenario class plus the pooled ``all`` (Mondrian), with the fallback to ``all`` for
  classes with too little data.
* Metrics on held-out instances: joint coverage, mean box area, union area, and AV2 point metrics.
* Reliability per class and alpha on the calibration data: MAE x_t against half-width q_t.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from replay import metrics
from replay.conformal import CalibrationSet, CalibrationStatus, Interval, Method, SplitKeys, calibrate_scenarios
from replay.errors import CalibrationError
from replay.model import POOLED_LABEL, SCENARIO_LABELS
from replay.reliability import DEFAULT_FAMILIES, Family, Reliability, RiskConfig, discriminate, family_for
from replay.splits import Split, split_groups
from replay.typing import NDArrayBool, NDArrayFloat, NDArrayInt

ALL_LABELS = (*SCENARIO_LABELS, POOLED_LABEL)


@dataclass(frozen=True)
class CalibrationConfig:
    """How intervals are calibrated."""

    alphas: tuple[float, ...] = (0.2, 0.1, 0.05)
    method: Method = Method.COPULA
    cal_fraction: float = 0.5
    d1_fraction: float = 0.5
    seed: int = 0


@dataclass(frozen=True)
class Instances:
    """Complete instances of one predictor, as arrays.

    Attributes:
        err_sd_m: (N, K, T, 2) signed Frenet errors.
        pred_sd_m: (N, K, T, 2) predicted modes in Frenet coordinates.
        mode_mask: (N, K) True where the mode exists.
        mode_prob: (N, K) mode probabilities.
        pred_xy_m: (N, K, T, 2) predicted modes, map frame.
        gt_xy_m: (N, T, 2) observed future, map frame.
        scenario: (N,) int ScenarioClass codes.
        group: (N,) str split unit of each instance (agent id, or log id across logs).
        t0_ns: (N,) prediction times.
    """

    err_sd_m: NDArrayFloat
    pred_sd_m: NDArrayFloat
    mode_mask: NDArrayBool
    mode_prob: NDArrayFloat
    pred_xy_m: NDArrayFloat
    gt_xy_m: NDArrayFloat
    scenario: NDArrayInt
    group: np.ndarray
    t0_ns: NDArrayInt

    @property
    def n(self) -> int:
        """Number of instances."""
        return int(self.scenario.shape[0])

    def take(self, idx: NDArrayInt) -> Instances:
        """The instances at ``idx``."""
        return Instances(*(getattr(self, f)[idx] for f in self.__dataclass_fields__))


@dataclass(frozen=True)
class IntervalMetrics:
    """Held-out metrics of one (scenario, alpha)."""

    n_test: int
    joint_coverage: float
    mean_box_area_m2: float
    union_area_m2: float
    status: str
    fallback: bool


@dataclass(frozen=True)
class PointMetrics:
    """AV2 point-accuracy metrics of one scenario on held-out instances."""

    n: int
    min_ade_m: float
    min_fde_m: float
    miss_rate: float
    brier_min_fde: float


@dataclass(frozen=True)
class Evaluation:
    """Everything computed for one predictor."""

    predictor: str
    step_s: float
    calibration: CalibrationSet
    applied: bool  # True when a saved calibration was applied (every instance is a test instance)
    split: Split
    test_scenario: NDArrayInt
    intervals: Mapping[tuple[str, float], IntervalMetrics]
    points: Mapping[str, PointMetrics]
    mae_sd_m: Mapping[str, NDArrayFloat]  # (T, 2) per scenario, on calibration data
    reliability: Mapping[tuple[str, float], Reliability]
    reliability_raw: Mapping[tuple[str, float], Reliability] = field(default_factory=dict)


def _mean(x: np.ndarray) -> float:
    return float(np.mean(x)) if x.size else float("nan")


def _select(sc: NDArrayInt, label: str) -> NDArrayBool:
    return np.ones(sc.shape, bool) if label == POOLED_LABEL else sc == SCENARIO_LABELS.index(label)


def measure(test: Instances, calibration: CalibrationSet) -> dict[tuple[str, float], IntervalMetrics]:
    """Joint coverage and areas per (scenario, alpha) on held-out instances."""
    out = {}
    for label in ALL_LABELS:
        sel = _select(test.scenario, label)
        err, mask, pred = test.err_sd_m[sel], test.mode_mask[sel], test.pred_sd_m[sel]
        for alpha in calibration.alphas:
            iv = calibration.interval(label, alpha)
            covered = metrics.joint_covered(err, mask, iv.q_s_m, iv.q_d_m) if sel.any() else np.zeros(0, bool)
            finite = iv.is_finite
            union = metrics.union_area_m2(pred, mask, iv.q_s_m, iv.q_d_m) if (sel.any() and finite) else np.full(int(sel.sum()), np.inf)
            out[(label, alpha)] = IntervalMetrics(
                n_test=int(sel.sum()),
                joint_coverage=_mean(covered.astype(float)),
                mean_box_area_m2=metrics.mean_box_area_m2(iv.q_s_m, iv.q_d_m),
                union_area_m2=_mean(union) if finite else float("inf"),
                status=iv.status.value,
                fallback=iv.fallback,
            )
    return out


def point_metrics(test: Instances) -> dict[str, PointMetrics]:
    """minADE, minFDE, miss rate and brier-minFDE per scenario, on held-out instances (map frame)."""
    out = {}
    for label in ALL_LABELS:
        sel = _select(test.scenario, label)
        p, g, m, pr = test.pred_xy_m[sel], test.gt_xy_m[sel], test.mode_mask[sel], test.mode_prob[sel]
        n = int(sel.sum())
        if n == 0:
            out[label] = PointMetrics(0, *(float("nan"),) * 4)
            continue
        out[label] = PointMetrics(
            n=n,
            min_ade_m=_mean(metrics.min_ade_m(p, g, m)),
            min_fde_m=_mean(metrics.min_fde_m(p, g, m)),
            miss_rate=_mean(metrics.miss_rate(p, g, m).astype(float)),
            brier_min_fde=_mean(metrics.brier_min_fde(p, g, pr, m)),
        )
    return out


def reliability_by_scenario(
    cal: Instances,
    calibration: CalibrationSet,
    risk_cfg: RiskConfig,
    families: Mapping[str, Family] = DEFAULT_FAMILIES,
) -> tuple[dict[str, NDArrayFloat], dict[tuple[str, float], Reliability], dict[tuple[str, float], Reliability]]:
    """Per scenario, the best-mode MAE on calibration data, and the discriminator per alpha (fitted and raw)."""
    mae: dict[str, NDArrayFloat] = {}
    fitted: dict[tuple[str, float], Reliability] = {}
    raw: dict[tuple[str, float], Reliability] = {}
    for label in ALL_LABELS:
        sel = _select(cal.scenario, label)
        t = cal.err_sd_m.shape[2]
        mae[label] = metrics.best_mode_mae(cal.err_sd_m[sel], cal.mode_mask[sel]) if sel.any() else np.full((t, 2), np.nan)
        for alpha in calibration.alphas:
            iv = calibration.interval(label, alpha)
            q = np.stack([iv.q_s_m, iv.q_d_m], axis=1)
            fam = family_for(label, families)
            fitted[(label, alpha)] = discriminate(mae[label], q, calibration.step_s, fam, risk_cfg, use_fit=True)
            raw[(label, alpha)] = discriminate(mae[label], q, calibration.step_s, fam, risk_cfg, use_fit=False)
    return mae, fitted, raw


def evaluate(
    predictor: str,
    step_s: float,
    inst: Instances,
    cfg: CalibrationConfig,
    risk_cfg: RiskConfig,
    families: Mapping[str, Family] = DEFAULT_FAMILIES,
    saved: CalibrationSet | None = None,
    provenance: Mapping[str, object] | None = None,
) -> Evaluation:
    """Calibrate (or apply ``saved``), measure on held-out instances, and run the discriminator.

    Args:
        predictor: the predictor key (``name@version``).
        step_s: the prediction step.
        inst: the complete instances.
        cfg: alphas, method, fractions and seed.
        risk_cfg: the discriminator's risk parameters.
        families: reliability-model family per scenario.
        saved: a saved calibration to apply instead: no split, every instance is a test instance.
        provenance: recorded in the calibration's config (inputs, split unit).

    Raises:
        CalibrationError: when ``saved`` does not fit the predictor's T or step_s, or no instance is complete.
    """
    if inst.n == 0:
        raise CalibrationError(
            f"{predictor}: no complete prediction instance (every instance lacks part of its observed future); "
            "check that tracks cover the prediction horizon, or raise --max-gap-s"
        )
    t = inst.err_sd_m.shape[2]
    if saved is not None:
        saved.check_compatible(t, step_s)
        split = Split(np.zeros(0, np.int64), np.zeros(0, np.int64), np.arange(inst.n))
        calibration = saved
    else:
        rng = np.random.default_rng(cfg.seed)
        split = split_groups(inst.group, cfg.cal_fraction, cfg.d1_fraction, rng=rng)
        intervals = calibrate_scenarios(
            inst.err_sd_m, inst.mode_mask, inst.scenario.astype(np.int64), list(SCENARIO_LABELS),
            split.d1_idx, split.d2_idx, cfg.alphas, cfg.method, units=inst.group,
        )
        groups = lambda idx: tuple(sorted({str(g) for g in inst.group[idx]}))  # noqa: E731
        calibration = CalibrationSet(
            predictor=predictor,
            step_s=step_s,
            n_steps=t,
            method=cfg.method,
            alphas=tuple(cfg.alphas),
            intervals=intervals,
            config={
                "seed": cfg.seed,
                "cal_fraction": cfg.cal_fraction,
                "d1_fraction": cfg.d1_fraction,
                **dict(provenance or {}),
            },
            split=SplitKeys(groups(split.d1_idx), groups(split.d2_idx), groups(split.test_idx)),
        )
    test = inst.take(split.test_idx)
    cal = inst.take(split.cal_idx) if split.cal_idx.size else inst
    mae, fitted, raw = reliability_by_scenario(cal, calibration, risk_cfg, families)
    return Evaluation(
        predictor=predictor,
        step_s=step_s,
        calibration=calibration,
        applied=saved is not None,
        split=split,
        test_scenario=test.scenario,
        intervals=measure(test, calibration),
        points=point_metrics(test),
        mae_sd_m=mae,
        reliability=fitted,
        reliability_raw=raw,
    )


def interval_status(iv: Interval) -> str:
    """``ok``, ``insufficient_data``, or ``insufficient_data (pooled fallback)``."""
    if iv.status is CalibrationStatus.OK:
        return "ok"
    return iv.status.value + (" (pooled fallback)" if iv.fallback else "")
