"""``<stem>.summary.json``: per predictor, scenario and alpha, the counts, coverage, areas, point metrics and
critical times, with the config and tool version (schema ``uqreplay.Summary``).

Key forms: ``predictors.<name@version>.scenarios.<class>.alphas.<alpha>`` with ``<alpha>`` written like
``"0.1"``. Every alpha cell carries the calibration fields of :class:`replay.export.cells.Cell` (coverage with
its 95 % interval, instance and agent coverage, units, guarantee, status, fallback, units needed, repeats).
What does not exist is ``null``, never 0 or a number: the coverage and areas of a cell without a band (an
insufficient class without ``--fallback pooled``), the coverage of a class without held-out instances, the
critical times of a class without instances or without a band. Point metrics of a class without held-out
instances are the string ``"nan"``.

Every cell names its ``calibrator``: ``offline-<method>``, or under ``--calibrator online`` ``online-<rule>``,
whose long-run figures then head the cell, with the offline cell kept whole under ``offline``
(:func:`replay.export.online.online_cell_json`).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import orjson

from replay import __version__
from replay.config import to_jsonable
from replay.export.cells import cell_facts
from replay.export.online import online_cell_json
from replay.pipeline.evaluate import ALL_LABELS, Evaluation
from replay.io.atomic import atomic_path


def alpha_key(alpha: float) -> str:
    """``0.1`` → ``"0.1"`` (shortest round-trip form)."""
    return repr(float(alpha))


def _num(x: float) -> float | str:
    x = float(x)
    if math.isnan(x):
        return "nan"
    if math.isinf(x):
        return "inf" if x > 0 else "-inf"
    return round(x, 6)


def _opt(x: float | None) -> float | None:
    """A finite number rounded, or None (what does not exist, or is infinite)."""
    if x is None or not math.isfinite(float(x)):
        return None
    return round(float(x), 6)


def predictor_summary(ev: Evaluation, counts: Any, delta: float | None = None, online: Any = None) -> dict[str, Any]:
    """The summary block of one predictor (``delta``: the run's PAC level, for the PAC units needed; ``online``:
    its :class:`~replay.pipeline.online.OnlineEvaluation` under ``--calibrator online``, whose figures then head
    every alpha cell, the offline ones kept under ``offline``)."""
    scenarios: dict[str, Any] = {}
    for label in ALL_LABELS:
        pm = ev.points[label]
        c = {
            k: (getattr(counts, k)[label] if label != "all" else counts.total(k))
            for k in counts.KINDS
        }
        alphas = {}
        for alpha in ev.calibration.alphas:
            im = ev.intervals[(label, alpha)]
            iv = ev.calibration.interval(label, alpha)
            rel = ev.reliability[(label, alpha)]
            raw = ev.reliability_raw[(label, alpha)]
            cell = cell_facts(ev, label, alpha, delta)
            band = cell.drawn
            offline = {
                "calibrator": f"offline-{ev.calibration.method.value}",
                **cell.to_json(),
                "joint_coverage": _opt(cell.instance_coverage),
                "target_coverage": round(1 - alpha, 6),
                "mean_box_area_m2": _opt(im.mean_box_area_m2) if band else None,
                "union_area_m2": _opt(im.union_area_m2) if band and im.n_test else None,
                "critical_time_s": _opt(rel.critical_time_s("both")),
                "critical_time_s_s": _opt(rel.critical_time_s("s")),
                "critical_time_d_s": _opt(rel.critical_time_s("d")),
                "critical_step": rel.critical_step("both"),
                "critical_time_raw_s": _opt(raw.critical_time_s("both")),
                "reliability_status": rel.status.value,
                "fit_s": _fit(rel.fit_s),
                "fit_d": _fit(rel.fit_d),
                "n1": int(iv.n1),
                "n2": int(iv.n2),
                "n_test": int(im.n_test),
            }
            alphas[alpha_key(alpha)] = offline if online is None else online_cell_json(online.cells[(label, alpha)], offline)
        scenarios[label] = {
            "n_test": int(pm.n),
            "counts": c,
            "minADE_m": _num(pm.min_ade_m),
            "minFDE_m": _num(pm.min_fde_m),
            "miss_rate": _num(pm.miss_rate),
            "brier_minFDE_m": _num(pm.brier_min_fde),
            "alphas": alphas,
        }
    return {
        "step_s": ev.step_s,
        "horizon_steps": ev.calibration.n_steps,
        "method": ev.calibration.method.value,
        "calibrator": f"offline-{ev.calibration.method.value}" if online is None else online.config.label,
        "coverage_target": ev.coverage_target.value,
        "calibration_applied": ev.applied,
        "split": {"n_d1": int(ev.split.d1_idx.size), "n_d2": int(ev.split.d2_idx.size), "n_test": int(ev.split.test_idx.size)},
        "scenarios": scenarios,
    }


def _fit(fit: Any) -> dict[str, Any] | None:
    if fit is None:
        return None
    return {
        "family_requested": fit.family_requested.value,
        "family_used": fit.family_used.value if fit.family_used is not None else None,
        "r2": _num(fit.r2) if fit.r2 is not None else None,
        "fallback": bool(fit.fallback),
        "fallback_reason": fit.fallback_reason,
        "status": fit.status.value,
    }


def build_summary(result: Any, input_path: Path, config: dict[str, Any]) -> dict[str, Any]:
    """The whole summary document for a :class:`~replay.pipeline.RunResult`."""
    al = result.alignment
    return {
        "tool": "uqreplay",
        "version": __version__,
        "input": {
            "path": str(input_path),
            "name": input_path.name,
            "size_bytes": input_path.stat().st_size,
            "reader": al.contents.report.reader,
            "warnings": al.warnings,
            "agents": al.contents.num_agents,
            "lanes": al.contents.lane_map.num_lanes if al.contents.lane_map is not None else 0,
            "scenario_tags": len(al.contents.tags),
            "scenario_source": al.scenario_source,
        },
        "config": config,
        "risk": to_jsonable(result.risk_cfg),
        "predictors": {
            key: predictor_summary(ev, al.counts[key], result.calibration_cfg.delta, online=ev.online)
            for key, ev in result.evaluations.items()
        },
    }


def write_summary(path: Path, summary: dict[str, Any], protect: tuple[Path, ...] = ()) -> None:
    """Write atomically, keys sorted so that equal runs give equal bytes."""
    with atomic_path(path, protect=protect) as tmp:
        tmp.write_bytes(orjson.dumps(summary, option=orjson.OPT_INDENT_2 | orjson.OPT_SORT_KEYS) + b"\n")
