"""``audit.md``: the audit result (``uqreplay.Audit`` JSON) as Markdown tables, one per metric.

Each row is one comparison: scenario, alpha, baseline, candidate, the difference candidate - baseline with
its interval, and the verdict. The same text, restricted to the rows that changed, is printed by the CLI.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from replay.io.atomic import atomic_path

__all__ = ["render_markdown", "write_markdown"]

METRIC_TITLES = {
    "min_ade_m": "minADE (m)",
    "min_fde_m": "minFDE (m)",
    "miss_rate": "miss rate (final error > 2 m)",
    "coverage": "coverage (held-out, per test unit; target 1 - alpha; guarantee baseline / candidate)",
    "box_area_m2": "mean box area (m², calibrated; compared where both coverages are valid)",
    "critical_time_s_s": "critical time, longitudinal (s; longer is better)",
    "critical_time_d_s": "critical time, lateral (s; longer is better)",
    "online_box_area_m2": "mean box area under the online calibrator (m², radii in force; compared where both cover)",
}
VERDICT_MARKS = {"better": "**better**", "worse": "**WORSE**", "fail": "**FAIL**", "no_change": "no change",
                 "insufficient_data": "insufficient data"}


def _fmt(x: Any, digits: int = 3) -> str:
    if x is None:
        return "–"
    return f"{x:.{digits}g}" if abs(x) >= 1e-3 or x == 0 else f"{x:.2e}"


def _ci(ci: list[float] | None) -> str:
    if ci is None:
        return "–"
    return f"[{'-inf' if ci[0] is None else _fmt(ci[0])}, {'inf' if ci[1] is None else _fmt(ci[1])}]"


def render_markdown(result: Mapping[str, Any], only_changes: bool = False) -> str:
    """The audit as Markdown.

    Args:
        result: the audit JSON document.
        only_changes: keep only rows whose verdict is better, worse or fail (the CLI's short form).

    Returns:
        The text, ending with a newline.

    Examples:
        >>> doc = {"baseline": "a@1", "candidate": "a@2", "logs": ["x.mcap"], "unit": "agent", "n_units": 9,
        ...        "resamples": 100, "boot_seed": 0, "confidence": 0.95, "method": "copula",
        ...        "summary": {"worse": 0, "better": 1, "fail": 0, "no_change": 0, "verdict": "better"},
        ...        "comparisons": [{"metric": "min_fde_m", "scenario": "all", "alpha": None, "baseline": 2.0,
        ...                         "candidate": 1.5, "diff": -0.5, "ci": [-0.7, -0.3], "verdict": "better",
        ...                         "n_units": 9, "note": ""}]}
        >>> print(render_markdown(doc).splitlines()[-1])
        | all | – | 2 | 1.5 | -0.5 | [-0.7, -0.3] | **better** | 9 |  |
    """
    s = result["summary"]
    lines = [
        f"# Release audit: {result['candidate']} against {result['baseline']}",
        "",
        f"Logs: {', '.join(result['logs'])}. Paired bootstrap over {result['n_units']} {result['unit']}s, "
        f"{result['resamples']} resamples (seed {result['boot_seed']}), method {result['method']}"
        + (f", {result['guarantee']} guarantee" + (f" (delta {result['delta']:g})" if result.get("delta") is not None else "")
           + f", {result.get('coverage_target', 'instance')} coverage, fallback {result.get('fallback', 'none')}"
           if result.get("guarantee") else "") + ".",
        f"Confidence {result['confidence']:g} ({result.get('multiplicity', 'per-comparison')}"
        + (f"; each comparison at about {result['per_comparison_level']:.4g}" if "per_comparison_level" in result else "")
        + "). Differences are candidate - baseline.",
        "",
        f"**Verdict: {s['verdict']}** — {s['better']} better, {s['worse']} worse, {s['fail']} fail, "
        f"{s['no_change']} no change.",
    ]
    by_metric: dict[str, list[Mapping[str, Any]]] = {}
    for c in result["comparisons"]:
        if only_changes and c["verdict"] not in ("better", "worse", "fail"):
            continue
        by_metric.setdefault(c["metric"], []).append(c)
    for metric, rows in by_metric.items():
        lines += ["", f"## {METRIC_TITLES.get(metric, metric)}", "",
                  "| scenario | alpha | baseline | candidate | diff | CI | verdict | units | note |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for c in rows:
            alpha = "–" if c["alpha"] is None else f"{c['alpha']:g}"
            g = c.get("guarantee") or {}
            guar = " / ".join(str((g.get(k) or {}).get("guarantee", "?")) for k in ("baseline", "candidate")) if g else ""
            note = "; ".join(x for x in (f"guarantee {guar}" if guar else "", c["note"]) if x)
            lines.append(
                f"| {c['scenario']} | {alpha} | {_fmt(c['baseline'])} | {_fmt(c['candidate'])} | {_fmt(c['diff'])} | "
                f"{_ci(c['ci'])} | {VERDICT_MARKS.get(c['verdict'], c['verdict'])} | {c['n_units']} | {note} |"
            )
    if "online" in result and not only_changes:
        lines += _online_lines(result)
    return "\n".join(lines) + "\n"


def _online_lines(result: Mapping[str, Any]) -> list[str]:
    """Each release's long-run coverage, bound and worst window under the online calibrator."""
    block = result["online"]
    lines = ["", f"## online calibrator ({block['calibrator']}; logs in sequence): long-run coverage", "",
             "| scenario | alpha | baseline (bound) | worst window | candidate (bound) | worst window |", "|---|---|---|---|---|---|"]
    a, b = block["releases"][result["baseline"]], block["releases"][result["candidate"]]
    for label in a:
        for key in a[label]:
            ca, cb = a[label][key], b[label][key]
            lines.append(f"| {label} | {key} | {_fmt(ca['coverage'])} ({_fmt(ca['long_run_bound'])}) | "
                         f"{_fmt(ca['worst_window_coverage'])} | {_fmt(cb['coverage'])} ({_fmt(cb['long_run_bound'])}) | "
                         f"{_fmt(cb['worst_window_coverage'])} |")
    return lines


def write_markdown(path: Path, result: Mapping[str, Any]) -> None:
    """Write ``audit.md`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(render_markdown(result), encoding="utf-8")
