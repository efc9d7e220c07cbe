"""How the online calibration (``--calibrator online``) is reported: its ``summary.json`` cells and its terminal
table, beside the offline split's figures on the same predictions."""

from __future__ import annotations

import math
from typing import Any

import click

from replay.export.tables import _table
from replay.model import POOLED_LABEL, SCENARIO_LABELS
from replay.pipeline.online import OnlineCell, OnlineEvaluation


def _num(x: float | None) -> float | None:
    if x is None or not math.isfinite(float(x)):
        return None
    return round(float(x), 6)


def online_cell_json(cell: OnlineCell, offline: dict[str, Any]) -> dict[str, Any]:
    """The alpha cell of ``summary.json`` under the online calibrator; ``offline`` is the offline cell (as an
    offline run writes it), kept whole under ``offline`` with its figures on the same predictions."""
    same = {k: (_num(v) if isinstance(v, float) else v) for k, v in cell.offline.items()}
    return {
        "calibrator": cell.calibrator,
        "coverage": _num(cell.coverage),
        "target_coverage": round(1.0 - cell.alpha, 6),
        "worst_window_coverage": _num(cell.worst_window_coverage),
        "window_s": cell.window_s,
        "mean_box_area_m2": _num(cell.mean_box_area_m2),
        "n_infinite": int(cell.n_infinite),
        "n_online": int(cell.n_online),
        "n_unscored": int(cell.n_unscored),
        "max_pending": int(cell.max_pending),
        "long_run_bound": _num(cell.long_run_bound),
        "guarantee": cell.guarantee,
        "guarantee_text": cell.guarantee_text,
        "offline": {**offline, "same_instances": same},
    }


def _f(x: float | None, digits: int = 3) -> str:
    return "-" if x is None or not math.isfinite(float(x)) else f"{x:.{digits}f}"


def _area(x: float | None) -> str:
    return "-" if x is None or not math.isfinite(float(x)) else f"{x:.1f}"


def print_online_tables(online: dict[str, OnlineEvaluation]) -> None:
    """Per predictor, class and alpha: the online long-run and worst-window coverage and area, beside the offline
    calibration's on the same predictions."""
    for key, oe in online.items():
        cfg = oe.config
        click.echo(f"\n{key}: {cfg.label} (per class and alpha, in log time; worst window {cfg.window_s:g} s of outcome "
                   "time; offline: the split's radii on the same predictions)")
        rows = []
        for label in (*SCENARIO_LABELS, POOLED_LABEL):
            for alpha in oe.calibration.alphas:
                c = oe.cells[(label, alpha)]
                off = c.offline
                rows.append([label, f"{alpha:g}", str(c.n_online), str(c.n_unscored), _f(c.coverage), _f(c.worst_window_coverage),
                             _area(c.mean_box_area_m2), str(c.n_infinite), _f(c.long_run_bound),
                             str(off["n_instances"]), _f(off["coverage"]), _f(off["worst_window_coverage"]),
                             _area(off["mean_box_area_m2"])])
        click.echo(_table(["scenario", "alpha", "n", "unscored", "coverage", "worst win", "area m2", "inf", "bound",
                           "off n", "off cov", "off worst", "off area"], rows))
