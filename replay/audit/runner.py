"""``uqreplay audit``: load, compare, and write ``audit.json``, ``audit.md``, ``audit.html`` and ``audit.rrd``.

Outputs in ``--out-dir``, each written atomically: ``audit.json`` (schema ``uqreplay.Audit``), ``audit.md``,
``audit.html`` (``replay.export.html``, needs the ``report`` extra) and ``audit.rrd``.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator, Mapping
from contextlib import AbstractContextManager
from pathlib import Path
from typing import Any

from replay.audit.compare import compare_releases
from replay.audit.gate import exit_code
from replay.audit.inputs import AuditInputs, load_audit_inputs
from replay.audit.options import AuditOptions
from replay.errors import ConfigError

__all__ = ["InputsProvider", "in_process", "run_audit", "write_audit_json"]


def _check_html_available() -> Any:
    """The HTML writer, imported lazily; a one-line ConfigError naming the extra when it cannot be."""
    try:
        from replay.export.html import write_html_report
    except ModuleNotFoundError as exc:
        if exc.name and exc.name.split(".")[0] == "matplotlib":
            raise ConfigError("audit.html needs matplotlib: pip install 'uqreplay[report]', or pass --no-html") from None
        raise ConfigError(f"audit.html: cannot import the HTML renderer ({exc}); pass --no-html") from None
    return write_html_report


def _labels(a: str, b: str) -> tuple[str, str]:
    """Distinct labels for the result (an A/A audit compares a key with itself)."""
    return (a, b) if a != b else (f"{a} (baseline)", f"{b} (candidate)")


def write_audit_json(path: Path, result: Mapping[str, Any]) -> None:
    """Write ``audit.json`` atomically (keys sorted, NaN/inf already None)."""
    import orjson

    from replay.io.atomic import atomic_path

    with atomic_path(path) as tmp:
        tmp.write_bytes(orjson.dumps(result, option=orjson.OPT_INDENT_2 | orjson.OPT_SORT_KEYS | orjson.OPT_SERIALIZE_NUMPY) + b"\n")


InputsProvider = Callable[[AuditOptions, Path], AbstractContextManager[AuditInputs]]
"""Where the logs are read and aligned: given the options and a work folder, a context holding the inputs (open
while the outputs are written: the recording may be drawn where the logs are)."""


@contextlib.contextmanager
def in_process(opts: AuditOptions, work: Path) -> Iterator[AuditInputs]:
    """The logs read and aligned one after another in this process (:func:`load_audit_inputs`)."""
    yield load_audit_inputs(opts, work)


def run_audit(opts: AuditOptions, inputs: InputsProvider = in_process) -> int:
    """Run the audit and write its outputs; returns the exit code (see :class:`~replay.audit.gate.FailOn`).

    ``inputs`` says where the streaming passes run: in this process (the default), or on the fleet's Dask
    cluster with the aligned dataset (``replay.fleet.fleet_audit_inputs``); the comparison and the outputs are the
    same either way.

    Examples:
        >>> from replay.audit import AuditOptions, run_audit  # doctest: +SKIP
        >>> run_audit(AuditOptions(logs=(Path("sample_logs/demo.mcap"),), baseline="simnet@v1",
        ...                        candidate="simnet@v2", out_dir=Path("audit"), fail_on="worse"))  # doctest: +SKIP
        3
    """
    import click

    from replay.export.audit_md import render_markdown, write_markdown

    write_html = _check_html_available() if opts.write_html else None
    from replay.runtime.tempfiles import temp_dir

    with temp_dir("audit-") as work, inputs(opts, work) as loaded:
        for wmsg in loaded.warnings:
            click.echo(f"uqreplay: warning: {wmsg}", err=True)
        label_a, label_b = _labels(loaded.baseline_key, loaded.candidate_key)
        audit = compare_releases(label_a, label_b, loaded.step_s, loaded.paired, opts)
        if opts.online is not None:
            from replay.audit.online import run_online_family

            first_step = loaded.alignments[0][0].metas[loaded.baseline_key].first_step
            run_online_family(audit, loaded.paired, loaded.step_s, first_step, opts)
        audit.result["baseline_predictor"], audit.result["candidate_predictor"] = loaded.baseline_key, loaded.candidate_key
        out = opts.out_dir
        out.mkdir(parents=True, exist_ok=True)
        write_audit_json(out / "audit.json", audit.result)
        write_markdown(out / "audit.md", audit.result)
        written = [out / "audit.json", out / "audit.md"]
        if write_html is not None:
            write_html(out / "audit.html", audit.result)
            written.append(out / "audit.html")
        if opts.write_rrd:
            if loaded.rrd_writer is not None:
                loaded.rrd_writer(out / "audit.rrd", audit)
            else:
                from replay.export.rerun import write_audit_rrd

                write_audit_rrd(out / "audit.rrd", loaded, audit)
            written.append(out / "audit.rrd")
    click.echo(render_markdown(audit.result, only_changes=True))
    click.echo(f"audit took {audit.seconds:.1f} s (statistics); wrote " + ", ".join(str(p) for p in written))
    return exit_code(audit.result["summary"], opts.fail_on)
