"""What every output says about one calibration cell (predictor, scenario class, alpha): :class:`Cell`.

The summary, the terminal tables, the annotated MCAP's metadata and frames, and the Rerun recording all
describe a cell through :func:`cell_facts`, so that they agree on three rules:

* A number is reported only where it exists: no coverage where no band is drawn (an ``insufficient_data``
  class without ``--fallback pooled``) or there is no held-out instance, no critical time where the class has
  no instance or no band. Those are None (``null`` in JSON, ``-`` in tables), never 0.
* A cell has a guarantee only when its own units calibrated it: ``guarantee`` is ``marginal`` or ``pac`` for
  an ``ok`` cell of the copula or bonferroni method, ``none`` otherwise (insufficient, pooled fallback, the
  paper's scheme).
* A cell without a band is *uncalibrated* and says why (:attr:`Cell.reason`); a fallback cell is labelled
  ``fallback, no guarantee``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from fractions import Fraction
from typing import Any

from replay.calibration import CalibrationStatus, Guarantee, Interval, Method
from replay.calibration.ranks import n_needed_pac
from replay.pipeline.evaluate import Evaluation, IntervalMetrics, RepeatSummary

DEFAULT_DELTA = 0.1
"""The PAC level the units needed for PAC are counted at when the run asked for the marginal guarantee."""

FALLBACK_LABEL = "fallback, no guarantee"
"""How the viewers label a band drawn from the pooled radii (``--fallback pooled``)."""


@dataclass(frozen=True)
class Cell:
    """The facts of one (scenario, alpha) calibration cell of one predictor, as the outputs report them.

    Attributes:
        scenario, alpha: the cell.
        status: ``ok`` or ``insufficient_data`` (of the class's own units).
        fallback: the pooled radii stand in (``--fallback pooled``); no guarantee.
        drawn: a band is drawn: the radii are finite (``ok``, or a fallback).
        guarantee: ``marginal``, ``pac`` or ``none``.
        guarantee_text: the guarantee (or why there is none) in one sentence.
        coverage_target: ``instance`` or ``agent``: what the rank was taken for.
        delta: the PAC level asked for (``--guarantee pac``), else None.
        n_units_cal: units whose scores set the rank.
        n_units_test: held-out units of the class.
        n_test: held-out instances of the class.
        n_needed, n_needed_pac: for an ``insufficient_data`` cell, the units the rank needs for the marginal
            guarantee and for the PAC guarantee (at ``delta``, or :data:`DEFAULT_DELTA` in a marginal run);
            None for an ``ok`` cell (nothing is missing).
        coverage: the held-out quantity the guarantee is about (None where no band or no test instance).
        instance_coverage, agent_coverage: instance-weighted and per-unit ("all predictions covered").
        coverage_ci_95: (lo, hi) 95 % interval of ``coverage`` over the test units (the cluster bootstrap's hulled with
            an exact one, :func:`replay.calibration.units.estimate_coverage`), or None.
        repeats: over ``--repeats`` splits, what one split can do (None without repeats).
    """

    scenario: str
    alpha: float
    status: str
    fallback: bool
    drawn: bool
    guarantee: str
    guarantee_text: str
    coverage_target: str
    delta: float | None
    n_units_cal: int
    n_units_test: int
    n_test: int
    n_needed: int | None
    n_needed_pac: int | None
    coverage: float | None
    instance_coverage: float | None
    agent_coverage: float | None
    coverage_ci_95: tuple[float, float] | None
    repeats: RepeatSummary | None = None

    @property
    def uncalibrated(self) -> bool:
        """No band is drawn: an insufficient class without a fallback."""
        return not self.drawn

    @property
    def shortfall(self) -> str:
        """``insufficient_data: 12 units < 19 needed (45 for pac)``, or "" for an ok cell."""
        if self.status == CalibrationStatus.OK.value:
            return ""
        asked = self.n_needed_pac if self.delta is not None else self.n_needed
        if asked is not None and self.n_units_cal >= asked:
            # enough units: D1 is what is short (the rank's score lies beyond D1's values in a cell without a tail)
            return (f"insufficient_data: D1 cannot resolve the level, its top values tie in a cell "
                    f"({self.n_units_cal} units are enough); add calibration instances")
        need = f"{self.n_needed} needed" if self.n_needed is not None else "more needed"
        pac = f" ({self.n_needed_pac} for pac)" if self.n_needed_pac is not None else ""
        return f"insufficient_data: {self.n_units_cal} units < {need}{pac}"

    @property
    def reason(self) -> str:
        """Why no band is drawn (``uncalibrated: ...``), the fallback label, or "" for a calibrated cell."""
        if self.uncalibrated:
            return f"uncalibrated, no guarantee ({self.scenario} {self.shortfall})"
        if self.fallback:
            return f"{FALLBACK_LABEL} ({self.scenario} {self.shortfall}; pooled radii)"
        return ""

    @property
    def label(self) -> str:
        """A short label for the viewers: the guarantee of a calibrated cell, else :attr:`reason`."""
        if self.reason:
            return self.reason
        if self.guarantee == Guarantee.NONE.value:
            return f"{self.scenario}: no guarantee"
        delta = f", delta {self.delta:g}" if self.guarantee == Guarantee.PAC.value and self.delta is not None else ""
        return f"{self.scenario}: {self.guarantee}{delta}, {self.coverage_target} coverage >= {1 - self.alpha:g}"

    def to_json(self) -> dict[str, Any]:
        """The cell's calibration fields as the summary writes them (None for what does not exist)."""
        return {
            "coverage": _num(self.coverage),
            "instance_coverage": _num(self.instance_coverage),
            "agent_coverage": _num(self.agent_coverage),
            "coverage_ci_95": None if self.coverage_ci_95 is None else [_num(v) for v in self.coverage_ci_95],
            "n_units_cal": int(self.n_units_cal),
            "n_units_test": int(self.n_units_test),
            "guarantee": self.guarantee,
            "delta": self.delta,
            "guarantee_text": self.guarantee_text,
            "coverage_target": self.coverage_target,
            "status": self.status,
            "fallback": bool(self.fallback),
            "n_needed": self.n_needed,
            "n_needed_pac": self.n_needed_pac,
            "repeats": None if self.repeats is None else repeats_json(self.repeats),
        }


def _num(x: float | None) -> float | None:
    """A finite number rounded for JSON, else None."""
    if x is None or not math.isfinite(float(x)):
        return None
    return round(float(x), 6)


def repeats_json(r: RepeatSummary) -> dict[str, Any]:
    """``--repeats``: the mean and 5-95 % range of the realized coverage and the box area over the splits where the
    cell was ``ok``, and how many splits fell back to the pooled radii (not counted in those figures)."""
    return {
        "n": int(r.n),
        "coverage_mean": _num(r.coverage_mean),
        "coverage_p05": _num(r.coverage_p05),
        "coverage_p95": _num(r.coverage_p95),
        "area_mean_m2": _num(r.area_mean_m2),
        "area_p05_m2": _num(r.area_p05_m2),
        "area_p95_m2": _num(r.area_p95_m2),
        "fraction_ok": _num(r.fraction_ok),
        "n_fallback": int(r.n_fallback),
    }


def _cells_in_union(iv: Interval) -> int:
    """How many (t, direction) cells the method's union bound splits alpha over (1: the copula's joint rank)."""
    if iv.method is Method.BONFERRONI:
        return 2 * iv.n_steps
    if iv.method is Method.PAPER:
        return 2
    return 1


def units_needed(iv: Interval, delta: float) -> tuple[int | None, int | None]:
    """(marginal, pac) units the rank of an ``insufficient_data`` cell needs; (None, None) for an ok cell.

    The marginal count is the interval's ``n_needed``; the PAC count is its ``n_needed_pac`` when the run asked
    for PAC, otherwise the PAC requirement at ``delta`` (per cell of the method's union bound, as the
    calibration ranks it).
    """
    if iv.status is CalibrationStatus.OK:
        return None, None
    if iv.n_needed_pac:
        return int(iv.n_needed), int(iv.n_needed_pac)
    cells = _cells_in_union(iv)
    alpha = Fraction(repr(float(iv.alpha))) / cells
    return int(iv.n_needed), int(n_needed_pac(float(alpha), float(delta) / cells))


def run_delta(ev: Evaluation, delta: float | None = None) -> float:
    """The PAC level of a run: ``delta`` if given, else the calibration's recorded one, else the default."""
    if delta is not None:
        return float(delta)
    recorded = dict(ev.calibration.config or {}).get("delta")
    return float(recorded) if recorded is not None else DEFAULT_DELTA


def cell_facts(ev: Evaluation, scenario: str, alpha: float, delta: float | None = None) -> Cell:
    """The facts of one cell of ``ev`` (see :class:`Cell`); ``delta`` counts the PAC units of a marginal run."""
    iv = ev.calibration.interval(scenario, alpha)
    im: IntervalMetrics = ev.intervals[(scenario, alpha)]
    n_marg, n_pac = units_needed(iv, run_delta(ev, delta))
    drawn = iv.is_finite
    shown = drawn and im.coverage is not None
    return Cell(
        scenario=scenario,
        alpha=float(alpha),
        status=iv.status.value,
        fallback=bool(iv.fallback),
        drawn=drawn,
        guarantee=iv.guarantee.value,
        guarantee_text=iv.guarantee_text(),
        coverage_target=iv.coverage.value,
        delta=iv.delta,
        n_units_cal=int(iv.n_units),
        n_units_test=int(im.n_units_test),
        n_test=int(im.n_test),
        n_needed=n_marg,
        n_needed_pac=n_pac,
        coverage=im.coverage if shown else None,
        instance_coverage=im.instance_coverage if shown else None,
        agent_coverage=im.agent_coverage if shown else None,
        coverage_ci_95=tuple(im.coverage_ci_95) if shown and im.coverage_ci_95 is not None else None,
        repeats=ev.repeats.get((scenario, alpha)),
    )
