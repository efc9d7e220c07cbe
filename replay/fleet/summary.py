"""``D/fleet.summary.json``: the fleet's cells, the logs' counts, a per-log list and the guarantee in words.

The ``predictors → scenarios → alphas`` cells are those of a log's ``summary.json``
(:func:`replay.export.summary.predictor_summary`), computed on the fleet's held-out units with the instance counts
of every log added up, and with three more keys: ``coverage`` (the quantity the guarantee is about: mean over test
units of each unit's covered fraction, or the fraction of fully covered units with ``--coverage agent``),
``coverage_ci_95`` (its 95 % interval over the test units, logs with logs as units: the cluster bootstrap's
hulled with an exact one) and
``n_units_test``. Beside them: ``logs`` (``processed``, ``reused``, ``failed``, ``total``), ``per_log`` (one
entry per log, in the order of the ids: status, reason of a failure, content hash, complete instances and held-out
pooled coverage per predictor, warnings, seconds and worker), ``failures`` and ``guarantee`` (the unit of the split
and of the conformal rank, in a sentence). Schema ``uqreplay.FleetSummary``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import orjson

from replay import __version__
from replay.config import to_jsonable
from replay.fleet.task import FAILED, PROCESSED, REUSED
from replay.model import POOLED_LABEL
from replay.pipeline.stream import Counts


def merged_counts(records: Sequence[Mapping[str, Any]], key: str) -> Counts:
    """The instance counts of predictor ``key`` over the logs' records, added up."""
    total = Counts()
    for rec in records:
        p = rec.get("predictors", {}).get(key)
        if p is None:
            continue
        c = p["counts"]
        total.merge(Counts(**{kind: dict(c[kind]) for kind in Counts.KINDS}, messages=int(c.get("messages", 0))))
    return total


def guarantee_sentence(n_logs: int, split_unit: str) -> str:
    """What the units are, in one sentence."""
    if n_logs == 1:
        return ("Units are the agents of the one log: the split and the conformal rank treat each agent as one "
                "independent unit; the guarantee is for a new agent of a drive like this one.")
    if split_unit == "agent":
        return (f"Units are agents, namespaced by log (--unit agent): the agents of all {n_logs} logs are treated "
                "as exchangeable units, although agents of one log share its road, weather and traffic; a weaker "
                "assumption than logs as units, for fleets too small for it.")
    return (f"Units are logs: the split (seeded) and the conformal rank treat each of the {n_logs} logs as one "
            "independent unit; the guarantee is for a new log, if logs are exchangeable.")


def build_fleet_summary(
    records: Sequence[Mapping[str, Any]],
    used: Sequence[str],
    evaluations: Mapping[str, Any],
    coverage: Mapping[str, Mapping[int, Mapping[str, float | None]]],
    split_unit: str,
    config: Mapping[str, Any],
    risk: Any,
    outputs: Mapping[str, Mapping[str, Any]] | None = None,
) -> dict[str, Any]:
    """The fleet summary document.

    Args:
        records: every log's record as its task returned it, in the order of the ids.
        used: the ids of the logs the calibration used (the ones that did not fail), in their unit order.
        evaluations: the evaluation per predictor.
        coverage: per predictor and log index (into ``used``), the held-out pooled coverage per alpha.
        split_unit: ``log`` or ``agent``.
        config: the run's configuration (reading, calibration, cluster).
        risk: the discriminator's risk parameters.
        outputs: per log id, the record of its outputs task (``--outputs mcap,rrd``), if any.
    """
    from replay.export.summary import predictor_summary

    outputs = outputs or {}
    index = {log_id: i for i, log_id in enumerate(used)}
    ok = [r for r in records if r["status"] != FAILED]
    predictors: dict[str, Any] = {}
    for key, ev in evaluations.items():
        block = predictor_summary(ev, merged_counts(ok, key))
        for (label, alpha), im in ev.intervals.items():  # the coverage the guarantee is about, with its interval
            cell = block["scenarios"][label]["alphas"][repr(float(alpha))]
            cell["coverage"] = im.coverage
            cell["coverage_ci_95"] = list(im.coverage_ci_95) if im.coverage_ci_95 is not None else None
            cell["n_units_test"] = int(im.n_units_test)
        block["guarantee"] = {
            repr(float(a)): ev.calibration.interval(POOLED_LABEL, a).guarantee_text() for a in ev.calibration.alphas
        }
        predictors[key] = block
    per_log = []
    for rec in records:
        entry: dict[str, Any] = {k: rec.get(k) for k in ("log", "name", "url", "status", "sha256", "size", "seconds",
                                                         "worker")}
        if rec["status"] == FAILED:
            entry["reason"] = rec.get("reason")
        else:
            i = index.get(rec["log"])
            entry["instances"] = {k: int(p.get("complete", 0)) for k, p in rec.get("predictors", {}).items()}
            entry["coverage"] = {k: dict(coverage.get(k, {}).get(i, {})) or None for k in evaluations}
            entry["warnings"] = list(rec.get("warnings", []))
            out = outputs.get(rec["log"])
            if out is not None:
                entry["outputs"] = out.get("outputs", [])
                if out["status"] == FAILED:
                    entry["outputs_reason"] = out.get("reason")
        per_log.append(entry)
    statuses = [r["status"] for r in records]
    return {
        "tool": "uqreplay",
        "version": __version__,
        "logs": {
            "total": len(records),
            PROCESSED: statuses.count(PROCESSED),
            REUSED: statuses.count(REUSED),
            FAILED: statuses.count(FAILED),
        },
        "guarantee": {"unit": split_unit, "n_logs": len(used), "sentence": guarantee_sentence(len(used), split_unit)},
        "config": dict(config),
        "risk": to_jsonable(risk),
        "predictors": predictors,
        "per_log": per_log,
        "failures": [{"log": r["log"], "url": r["url"], "reason": r.get("reason"), "phase": "pass"} for r in records
                     if r["status"] == FAILED] + [
            {"log": r["log"], "url": r["url"], "reason": outputs[r["log"]].get("reason"), "phase": "outputs"}
            for r in records if outputs.get(r["log"], {}).get("status") == FAILED],
    }


def dumps(doc: Mapping[str, Any]) -> bytes:
    """JSON bytes as every uqreplay output writes them: indented, keys sorted, a final newline."""
    return orjson.dumps(doc, option=orjson.OPT_INDENT_2 | orjson.OPT_SORT_KEYS) + b"\n"
