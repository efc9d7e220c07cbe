"""``fleet.html``: the fleet summary as one self-contained static page (no script, no external fetch).

Rendered from the fleet summary document (``fleet.summary.json``, :mod:`replay.fleet.summary`), in this order:

- a header: the logs processed, reused and failed, and the unit of the guarantee in a sentence;
- per predictor, one table per alpha: per scenario class the coverage the guarantee is about with its
  95 % interval over the test units (cluster bootstrap and exact) (logs, with logs as units) against the target, the status,
  the mean box and union areas, the critical times (both, longitudinal, lateral), the held-out instances and units;
- the logs: per log its status, complete instances and held-out pooled coverage per predictor, warnings, time
  and worker;
- the logs that failed, each with its one-line reason.

Every text from the summary is HTML-escaped; a missing or non-finite number shows as "—" (or "∞").
"""

from __future__ import annotations

import html
import math
from collections.abc import Mapping
from typing import Any

_CSS = """
body{font-family:system-ui,sans-serif;margin:1.5em;color:#222}h1{font-size:1.4em}h2{font-size:1.15em;margin-top:1.6em}
table{border-collapse:collapse;margin:.5em 0 1em}th,td{border:1px solid #ccc;padding:.25em .5em;text-align:right}
th{background:#f3f3f3}td.l,th.l{text-align:left}tr.ok td.s{background:#e3f4e3}tr.short td.s{background:#fbe3e3}
tr.none td.s{background:#f1f1f1}p.note{color:#555;max-width:60em}
"""


def _e(x: Any) -> str:
    return html.escape(str(x), quote=True)


def _num(x: Any, digits: int = 3) -> str:
    if x is None:
        return "—"
    if isinstance(x, str):
        return "∞" if x == "inf" else "—" if x in ("nan", "-inf") else _e(x)
    x = float(x)
    if math.isnan(x):
        return "—"
    if math.isinf(x):
        return "∞"
    return f"{x:.{digits}f}"


def _ci(ci: Any) -> str:
    if not ci:
        return "—"
    return f"[{_num(ci[0])}, {_num(ci[1])}]"


def _alpha_table(scenarios: Mapping[str, Any], alpha: str) -> str:
    rows = []
    for label, block in scenarios.items():
        cell = block["alphas"].get(alpha)
        if cell is None:
            continue
        cov = cell.get("coverage")
        kind = "none" if cov is None else ("ok" if cell["status"] == "ok" and cov >= cell["target_coverage"] else "short")
        rows.append(
            f'<tr class="{kind}"><td class="l">{_e(label)}</td><td class="s">{_num(cov)}</td>'
            f"<td>{_ci(cell.get('coverage_ci_95'))}</td><td>{_num(cell['target_coverage'], 2)}</td>"
            f'<td class="l">{_e(cell["status"])}{" (fallback)" if cell.get("fallback") else ""}</td>'
            f"<td>{_num(cell['mean_box_area_m2'], 1)}</td><td>{_num(cell['union_area_m2'], 1)}</td>"
            f"<td>{_num(cell['critical_time_s'], 1)}</td><td>{_num(cell['critical_time_s_s'], 1)}</td>"
            f"<td>{_num(cell['critical_time_d_s'], 1)}</td><td>{int(cell['n_test'])}</td>"
            f"<td>{_e(cell.get('n_units_test', '—'))}</td><td>{_e('—' if cell.get('n_needed') is None else int(cell['n_needed']))}</td></tr>"
        )
    head = ("<tr><th class=l>scenario</th><th>coverage</th><th>95 % interval</th><th>target</th><th class=l>status</th>"
            "<th>box area m²</th><th>union area m²</th><th>critical s</th><th>critical s (s)</th><th>critical s (d)</th>"
            "<th>test instances</th><th>test units</th><th>units needed</th></tr>")
    return f"<table>{head}{''.join(rows)}</table>"


def _logs_table(summary: Mapping[str, Any]) -> str:
    keys = list(summary.get("predictors", {}))
    head = "<tr><th class=l>log</th><th class=l>status</th>" + "".join(
        f"<th>{_e(k)} instances</th><th>{_e(k)} coverage</th>" for k in keys) + (
        "<th class=l>warnings</th><th>seconds</th><th class=l>worker</th></tr>")
    rows = []
    for e in summary.get("per_log", []):
        cells = []
        for k in keys:
            cov = (e.get("coverage") or {}).get(k) or {}
            shown = ", ".join(f"{_num(v)}@{_e(a)}" for a, v in sorted(cov.items(), reverse=True)) or "—"
            cells.append(f"<td>{_e((e.get('instances') or {}).get(k, '—'))}</td><td>{shown}</td>")
        warn = "; ".join(e.get("warnings") or []) or e.get("reason") or ""
        rows.append(f'<tr><td class="l">{_e(e["log"])}</td><td class="l">{_e(e["status"])}</td>{"".join(cells)}'
                    f'<td class="l">{_e(warn)}</td><td>{_num(e.get("seconds"), 1)}</td>'
                    f'<td class="l">{_e(e.get("worker") or "—")}</td></tr>')
    return f"<table>{head}{''.join(rows)}</table>"


def render_fleet_html(summary: Mapping[str, Any]) -> str:
    """The page for a fleet summary document."""
    n = summary["logs"]
    parts = [
        "<!DOCTYPE html><html lang=en><head><meta charset=utf-8><title>uqreplay fleet</title>",
        f"<style>{_CSS}</style></head><body>",
        f"<h1>uqreplay fleet: {n['total']} logs</h1>",
        f"<p>{n['processed']} processed, {n['reused']} reused, {n['failed']} failed · uqreplay {_e(summary['version'])}</p>",
        f"<p class=note>{_e(summary['guarantee']['sentence'])}</p>",
    ]
    for key, block in summary.get("predictors", {}).items():
        parts.append(f"<h2>{_e(key)}</h2>")
        alphas = sorted({a for sc in block["scenarios"].values() for a in sc["alphas"]}, key=float, reverse=True)
        for alpha in alphas:
            text = (block.get("guarantee") or {}).get(alpha, "")
            parts.append(f"<h3>α = {_e(alpha)}</h3><p class=note>{_e(text)}</p>")
            parts.append(_alpha_table(block["scenarios"], alpha))
    parts.append("<h2>Logs</h2>" + _logs_table(summary))
    failures = summary.get("failures", [])
    parts.append(f"<h2>Failed logs ({len(failures)})</h2>")
    if failures:
        parts.append("<table><tr><th class=l>log</th><th class=l>url</th><th class=l>phase</th><th class=l>reason</th></tr>"
                     + "".join(f'<tr><td class="l">{_e(f["log"])}</td><td class="l">{_e(f["url"])}</td>'
                               f'<td class="l">{_e(f.get("phase", "pass"))}</td><td class="l">{_e(f["reason"])}</td></tr>'
                               for f in failures) + "</table>")
    else:
        parts.append("<p>none</p>")
    parts.append("</body></html>\n")
    return "".join(parts)
