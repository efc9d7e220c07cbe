"""Plain-text tables for the terminal (stdout)."""

from __future__ import annotations

import datetime as dt

import click

from replay.config import Role
from replay.io.mcap.inspect import Inspection
from replay.model import SCENARIO_LABELS


def _time(ns: int | None) -> str:
    if ns is None:
        return "-"
    return dt.datetime.fromtimestamp(ns / 1e9, tz=dt.timezone.utc).strftime("%H:%M:%S.%f")[:-3]


def _table(headers: list[str], rows: list[list[str]]) -> str:
    widths = [max(len(h), *(len(r[i]) for r in rows)) if rows else len(h) for i, h in enumerate(headers)]
    line = lambda cells: "  ".join(c.ljust(w) for c, w in zip(cells, widths)).rstrip()  # noqa: E731
    return "\n".join([line(headers), line(["-" * w for w in widths]), *(line(r) for r in rows)])


def print_inspection(ins: Inspection) -> None:
    """Print one row per channel, then the reader used."""
    rows = []
    for c in ins.channels:
        span = "-" if c.start_ns is None else f"{_time(c.start_ns)}..{_time(c.end_ns)} ({(c.end_ns - c.start_ns) / 1e9:.1f} s)"
        role = c.role.value
        if c.role is Role.PREDICTIONS:
            shape = ins.shapes.get(c.topic)
            role += f" [{c.predictor}" + (f", K={shape.num_modes} T={shape.num_steps} step={shape.step_s:g}s" if shape else "") + "]"
        if c.role is Role.IGNORED:
            role += f": {c.reason}"
        elif c.reason:
            role += f" ({c.reason})"
        rows.append([c.topic, c.schema_name or "-", c.message_encoding or "-", str(c.message_count), span, role])
    click.echo(f"{ins.path}  ({ins.report.reader} reader{': ' + ins.report.fallback_reason if ins.report.fallback_reason else ''})")
    click.echo(_table(["topic", "schema", "encoding", "messages", "log time span (UTC)", "role"], rows))
    ignored = [c for c in ins.channels if c.role is Role.IGNORED]
    if ignored:
        click.echo(f"ignored: {len(ignored)} channel(s): " + ", ".join(c.topic for c in ignored))


def print_alignment(result) -> None:
    """Print instance counts per predictor and scenario class."""
    from replay.pipeline import Counts  # noqa: PLC0415 - the pass's module, loaded when its result is printed

    c0 = result.contents
    lanes = c0.lane_map.num_lanes if c0.lane_map is not None else 0
    click.echo(
        f"{c0.path}: {c0.num_agents} agents, {lanes} lanes, {len(c0.tags)} scenario tags "
        f"(classes from {result.scenario_source})"
    )
    rows = []
    for key in sorted(result.counts):
        c = result.counts[key]
        for label in (*SCENARIO_LABELS, "all"):
            vals = [c.total(k) if label == "all" else getattr(c, k)[label] for k in Counts.KINDS]
            rows.append([key, label, *(str(v) for v in vals)])
    click.echo(_table(["predictor", "scenario", *Counts.KINDS], rows))


def _fmt(x: float | None, digits: int = 3) -> str:
    """A number for a table cell: ``-`` for None or NaN (nothing to report), ``inf`` for +inf."""
    if x is None or x != x:  # None or NaN
        return "-"
    if x == float("inf"):
        return "inf"
    return f"{x:.{digits}f}"


def _ci(value: float | None, ci: tuple[float, float] | None, digits: int = 2) -> str:
    """``0.81 [0.74,0.88]``; ``-`` when there is no value."""
    if value is None:
        return "-"
    if ci is None:
        return _fmt(value, digits)
    return f"{_fmt(value, digits)} [{_fmt(ci[0], digits)},{_fmt(ci[1], digits)}]"


def _note(cell) -> str:  # noqa: ANN001 - a replay.export.cells.Cell
    parts = []
    if cell.shortfall:
        parts.append(cell.shortfall)
    if cell.fallback:
        parts.append("fallback: pooled radii drawn, no guarantee" if cell.drawn else "fallback: pooled radii infinite too")
    elif cell.uncalibrated:
        parts.append("no band (uncalibrated)")
    elif cell.n_test == 0:
        parts.append("no held-out instance")
    return "; ".join(parts)


def _guarantee(cell) -> str:  # noqa: ANN001
    if cell.guarantee == "pac" and cell.delta is not None:
        return f"pac d={cell.delta:g}"
    return cell.guarantee


def print_calibration_tables(evaluations, delta: float | None = None) -> None:
    """Per predictor, one row per scenario and alpha: the held-out coverage the guarantee is about with its
    95 % interval over the test units (cluster bootstrap and exact), instance- and agent-weighted coverage, mean box area, the calibration and
    test units, the guarantee, and a note for cells short of units (with the units needed for the marginal and
    the PAC guarantee) or drawn from the pooled radii. ``-`` marks what does not exist (no band, no held-out
    instance). With ``--repeats`` a column gives the mean and 5-95 % range of the coverage over the splits where
    the cell was ``ok``, and the next the share of such splits (and how many fell back to the pooled radii).

    Args:
        evaluations: ``{predictor: Evaluation}``.
        delta: the run's PAC level (counts the PAC units needed in a marginal run; default 0.1).
    """
    from replay.export.cells import cell_facts
    from replay.pipeline.evaluate import ALL_LABELS

    for key, ev in evaluations.items():
        alphas = ev.calibration.alphas
        repeats = bool(ev.repeats)
        headers = ["scenario", "target", "coverage [95% CI]", "instance", "agent", "area m2", "units cal/test",
                   "guarantee"]
        if repeats:
            n = next(iter(ev.repeats.values())).n
            headers += [f"{n} splits: mean [5%,95%]", "ok"]
        headers.append("note")
        rows = []
        for label in ALL_LABELS:
            for a in alphas:
                c = cell_facts(ev, label, a, delta)
                im = ev.intervals[(label, a)]
                row = [
                    label, f"{1 - a:.2f}", _ci(c.coverage, c.coverage_ci_95), _fmt(c.instance_coverage, 2),
                    _fmt(c.agent_coverage, 2), _fmt(im.mean_box_area_m2, 1) if c.drawn else "-",
                    f"{c.n_units_cal}/{c.n_units_test}", _guarantee(c),
                ]
                if repeats:
                    r = c.repeats
                    row += ["-", "-"] if r is None else [
                        _ci(r.coverage_mean, None if r.coverage_p05 is None else (r.coverage_p05, r.coverage_p95)),
                        f"{100 * r.fraction_ok:.0f}%" + (f" ({r.n_fallback} pooled)" if r.n_fallback else ""),
                    ]
                row.append(_note(c))
                rows.append(row)
        if ev.applied:
            mode = "applied saved calibration"
        else:
            unit = dict(ev.calibration.config).get("split_unit", "agent")
            mode = f"{ev.calibration.method.value}, {ev.coverage_target.value} coverage, ranked over {unit}s"
        click.echo(f"\n{key}: held-out coverage and mean box area ({mode}; - = none: no band or no held-out instance)")
        click.echo(_table(headers, rows))


def print_critical_tables(evaluations) -> None:
    """Per predictor, a table laid out like the paper's Table II: critical point in s, in d and combined,
    in seconds, per scenario and alpha; ``-`` where a class has no instance or no band (no critical time)."""
    from replay.pipeline.evaluate import ALL_LABELS

    for key, ev in evaluations.items():
        alphas = ev.calibration.alphas
        headers = ["scenario"] + [h for a in alphas for h in (f"s@{a:g}", f"d@{a:g}", f"both@{a:g}")] + ["fit (s / d)"]
        rows = []
        for label in ALL_LABELS:
            cells = []
            for a in alphas:
                rel = ev.reliability[(label, a)]
                cells += [_fmt(rel.critical_time_s(w), 1) for w in ("s", "d", "both")]
            rel = ev.reliability[(label, alphas[len(alphas) // 2])]
            fits = "/".join(
                "-" if not rel.defined or f is None or f.family_used is None else f.family_used.value + ("*" if f.fallback else "")
                for f in (rel.fit_s, rel.fit_d)
            )
            rows.append([label, *cells, fits])
        horizon = ev.calibration.n_steps * ev.step_s
        click.echo(f"\n{key}: critical time in seconds (horizon {horizon:g} s; * = fell back to P; "
                   "- = none: no instance or no band)")
        click.echo(_table(headers, rows))
