"""What an audit is asked (:class:`AuditOptions`), and the confidence level each family of comparisons gets."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

from replay.audit.gate import FailOn
from replay.audit.intervals import Multiplicity
from replay.audit.recalibration import DEFAULT_CAL_RESAMPLES
from replay.calibration.online import OnlineConfig
from replay.config import ReadConfig
from replay.errors import ConfigError
from replay.pipeline.evaluate import CalibrationConfig
from replay.reliability import DEFAULT_FAMILIES, Family, RiskConfig

__all__ = ["AuditOptions"]


N_FAMILIES = 3  # point metrics, calibration metrics (area, critical times), coverage


@dataclass(frozen=True)
class AuditOptions:
    """Everything the audit needs, built by the CLI.

    Attributes:
        logs: logs holding both releases (with ``baseline`` / ``candidate``).
        baseline, candidate: predictor keys (``name@version``); optional with paired logs holding one
            predictor each.
        baseline_logs, candidate_logs: paired logs of the same drives, one release each.
        out_dir: output folder.
        read, calibration, risk: as for the main job (one split seed, alphas and method for both).
        resamples: bootstrap resamples for point metrics and coverage.
        cal_resamples: resamples for box area and critical times (at most ``resamples``).
        boot_seed: seed of the bootstrap.
        confidence: level of the intervals (of the whole audit when ``multiplicity`` is simultaneous).
        multiplicity: simultaneous (a family-wise level, the default) or per comparison.
        fail_on: the exit-code gate.
        write_html, write_rrd: optional outputs.
        families: reliability-model family per scenario.
        calibration_intervals: ``"percentile"`` (the default: box area by
            :func:`~replay.audit.intervals.percentile_intervals`, one-sided bounds past infinite resamples, critical
            times symmetric, each half of the family's budget) or ``"symmetric"`` (the symmetric rule for both in
            one family, which leaves an area interval with any infinite deviation unbounded; for measuring the
            difference).
        online: ``--calibrator online``: the online rule; the releases are then also compared under it
            (:mod:`replay.audit.online`). None: the offline comparisons alone.
    """

    logs: tuple[Path, ...] = ()
    baseline: str | None = None
    candidate: str | None = None
    baseline_logs: tuple[Path, ...] = ()
    candidate_logs: tuple[Path, ...] = ()
    out_dir: Path = Path("audit")
    read: ReadConfig = field(default_factory=ReadConfig)
    calibration: CalibrationConfig = field(default_factory=CalibrationConfig)
    risk: RiskConfig = field(default_factory=lambda: RiskConfig.from_widths(4.5, 1.75, 0.8))
    resamples: int = 2000
    cal_resamples: int = DEFAULT_CAL_RESAMPLES
    boot_seed: int = 0
    confidence: float = 0.95
    multiplicity: Multiplicity = Multiplicity.SIMULTANEOUS
    fail_on: FailOn = FailOn.NEVER
    write_html: bool = True
    write_rrd: bool = True
    families: Mapping[str, Family] = field(default_factory=lambda: DEFAULT_FAMILIES)
    calibration_intervals: str = "percentile"
    online: OnlineConfig | None = None

    def __post_init__(self) -> None:
        """Coerce enums given as strings, paths, and check the numbers."""
        object.__setattr__(self, "fail_on", FailOn(self.fail_on))
        object.__setattr__(self, "multiplicity", Multiplicity(self.multiplicity))
        for name in ("logs", "baseline_logs", "candidate_logs"):
            object.__setattr__(self, name, tuple(Path(p) for p in getattr(self, name)))
        object.__setattr__(self, "out_dir", Path(self.out_dir))
        if not 0.5 < self.confidence < 1.0:
            raise ConfigError(f"audit: --confidence {self.confidence} must be in (0.5, 1)")
        if self.calibration_intervals not in ("percentile", "symmetric"):
            raise ConfigError(f"audit: calibration_intervals {self.calibration_intervals!r} must be 'percentile' or 'symmetric'")
        if self.resamples < 100 or self.cal_resamples < 50:
            raise ConfigError(f"audit: --resamples {self.resamples} must be >= 100 (and cal_resamples >= 50)")


def _family_confidence(opts: AuditOptions) -> float:
    if opts.multiplicity is Multiplicity.SIMULTANEOUS:
        return 1.0 - (1.0 - opts.confidence) / N_FAMILIES
    return opts.confidence
