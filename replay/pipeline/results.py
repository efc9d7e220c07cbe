"""The evaluation's configuration and results: the instances it takes, the metrics of each cell, everything computed
for one predictor (:mod:`replay.pipeline.evaluate` computes them and re-exports these names)."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from replay.calibration import CalibrationSet, Coverage, Guarantee, Method
from replay.calibration.splits import Split
from replay.typing import NDArrayBool, NDArrayFloat, NDArrayInt

if TYPE_CHECKING:  # the discriminator (and scipy) is imported where it runs, not with the options
    from replay.reliability import Reliability


@dataclass(frozen=True)
class CalibrationConfig:
    """How intervals are calibrated."""

    alphas: tuple[float, ...] = (0.2, 0.1, 0.05)
    method: Method = Method.COPULA
    cal_fraction: float = 0.5
    d1_fraction: float = 0.5
    seed: int = 0
    coverage: Coverage = Coverage.INSTANCE
    guarantee: Guarantee = Guarantee.MARGINAL
    delta: float = 0.1
    fallback: bool = False  # True: insufficient classes get the pooled radii (labelled, without a guarantee)
    repeats: int = 1  # splits with seeds seed .. seed + repeats - 1; the outputs keep seed
    unit: str | None = None  # "agent" or "log"; None: agent for one log, log for several


@dataclass(frozen=True)
class Instances:
    """Complete instances of one predictor, as arrays.

    The float arrays are float32 as :func:`replay.pipeline.load_instances` reads them from the aligned
    tables (float64 is accepted too); the functions here upcast the blocks they compute on.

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
    """Held-out metrics of one (scenario, alpha).

    ``coverage`` is the quantity the guarantee is about: under ``Coverage.INSTANCE`` the mean over test units of
    the fraction of each unit's predictions covered, under ``Coverage.AGENT`` the fraction of test units all of
    whose predictions are covered. ``instance_coverage`` weighs every prediction once; ``agent_coverage`` is the
    fraction of fully covered units. ``coverage_ci_95`` is a 95 % interval of ``coverage`` over the test units (the
    cluster bootstrap's hulled with an exact one: ``replay.calibration.units.estimate_coverage``). All are None
    where no band is drawn (an insufficient class without ``fallback``) or there is no test instance.
    """

    n_test: int
    coverage: float | None
    instance_coverage: float | None
    agent_coverage: float | None
    coverage_ci_95: tuple[float, float] | None
    n_units_test: int
    mean_box_area_m2: float
    union_area_m2: float
    status: str
    fallback: bool

    @property
    def joint_coverage(self) -> float:
        """Instance-weighted joint coverage (NaN where none is reported)."""
        return float("nan") if self.instance_coverage is None else self.instance_coverage


@dataclass(frozen=True)
class RepeatSummary:
    """What one split can do: over ``n`` splits (seeds seed .. seed + n - 1), the mean and the 5 and 95 %
    quantiles of the realized coverage and of the mean box area (m^2), and the fraction of splits whose cell was
    ``ok``. Only the splits where the cell was calibrated on its own data (``ok``) count toward the coverage and
    area figures: a split where the class fell back to the pooled radii (``--fallback pooled``) is not the
    class's realized coverage, and is counted in ``n_fallback`` instead."""

    n: int
    coverage_mean: float | None
    coverage_p05: float | None
    coverage_p95: float | None
    area_mean_m2: float | None
    area_p05_m2: float | None
    area_p95_m2: float | None
    fraction_ok: float
    n_fallback: int = 0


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
    repeats: Mapping[tuple[str, float], RepeatSummary] = field(default_factory=dict)
    coverage_target: Coverage = Coverage.INSTANCE
    online: Any = None  # --calibrator online: the predictor's replay.pipeline.online.OnlineEvaluation
