"""The calibration table of each predictor in the recording: a static Markdown document per predictor with,
per scenario and alpha, the status, the guarantee, the held-out coverage with its 95 % interval, instance
and agent coverage, the units, and why a cell has no band or draws the pooled radii (the summary's cells)."""

from __future__ import annotations

import rerun as rr

from replay.export.cells import Cell, cell_facts
from replay.export.rerun.paths import entity
from replay.pipeline.evaluate import ALL_LABELS, Evaluation


def _f(x: float | None, digits: int = 2) -> str:
    return "-" if x is None else f"{x:.{digits}f}"


def _coverage(c: Cell) -> str:
    if c.coverage is None:
        return "-"
    if c.coverage_ci_95 is None:
        return _f(c.coverage)
    return f"{_f(c.coverage)} [{_f(c.coverage_ci_95[0])}, {_f(c.coverage_ci_95[1])}]"


def _note(c: Cell) -> str:
    if c.uncalibrated:
        return f"**uncalibrated, no band**: {c.shortfall}"
    if c.fallback:
        return f"**fallback, no guarantee**: {c.shortfall}; pooled radii drawn"
    return "no held-out instance" if c.n_test == 0 else ""


def calibration_markdown(key: str, evaluation: Evaluation, display_alpha: float, delta: float | None = None) -> str:
    """The Markdown table of every cell of one predictor, and the guarantee sentences at ``display_alpha``."""
    cal = evaluation.calibration
    lines = [
        f"# {key}: calibration ({cal.method.value}, {evaluation.coverage_target.value} coverage)",
        "",
        "Coverage is held-out, the quantity the guarantee is about, with its 95 % interval over the test units "
        "(the hull of the cluster bootstrap and an exact interval, valid for few units). `-`: none (no band, or no "
        "held-out instance). Uncalibrated cells are drawn as grey dashed modes without a band; fallback bands are "
        "violet.",
        "",
        "| scenario | target | status | guarantee | coverage [95 % CI] | instance | agent | units cal/test | note |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for label in ALL_LABELS:
        for alpha in cal.alphas:
            c = cell_facts(evaluation, label, alpha, delta)
            g = f"pac (delta {c.delta:g})" if c.guarantee == "pac" and c.delta is not None else c.guarantee
            lines.append(
                f"| {label} | {1 - alpha:.2f} | {c.status} | {g} | {_coverage(c)} | {_f(c.instance_coverage)} | "
                f"{_f(c.agent_coverage)} | {c.n_units_cal}/{c.n_units_test} | {_note(c)} |"
            )
    lines += ["", f"## Guarantees at alpha {display_alpha:g} (drawn in the bird's-eye view)", ""]
    for label in ALL_LABELS:
        c = cell_facts(evaluation, label, display_alpha, delta)
        lines.append(f"- **{label}**: {c.guarantee_text}")
    return "\n".join(lines) + "\n"


def _log_calibration(stream: rr.RecordingStream, key: str, evaluation: Evaluation, alpha: float, delta: float | None) -> None:
    """The static calibration document of one predictor, at ``/calibration/<p>``."""
    stream.log(entity("calibration", key), rr.TextDocument(calibration_markdown(key, evaluation, alpha, delta),
                                                           media_type=rr.MediaType.MARKDOWN), static=True)
