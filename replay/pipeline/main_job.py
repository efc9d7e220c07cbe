"""The main job, ``uqreplay LOG.mcap``: run the pipeline, print the tables, write the three outputs.

Outputs go to ``OUT/<stem>.uq.mcap``, ``OUT/<stem>.rrd`` and ``OUT/<stem>.summary.json``, each written to a
temporary file and renamed when complete, so an interrupted run leaves no partial output. The aligned
tables live in a temporary folder that is removed at the end.

Before the long work, the input is opened and every output folder is checked (created, and a file written
there and removed), so an unwritable ``--out-dir`` is told at once, not after the pipeline. A fault in a
stage (a full disk, a file size limit, memory) and a signal are told in one line naming the stage or the path
(:mod:`replay.pipeline.stages`); after a signal the line says which outputs were written and which not.
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path

import click

from replay import __version__
from replay.config import ReadConfig, to_jsonable
from replay.errors import InputError, OutputError
from replay.calibration import CalibrationFile
from replay.calibration.online import OnlineConfig
from replay.io.calibration_file import load_calibration, save_calibration
from replay.pipeline.evaluate import CalibrationConfig
from replay.io.mcap.source import ReadReport
from replay.runtime.memory import release_free_memory
from replay.export.frames import display_alpha
from replay.runtime.parallel import default_workers
from replay.pipeline import RunResult, run
from replay.pipeline.stages import JobStages
from replay.runtime.stage_clock import StageClock
from replay.runtime.tempfiles import make_temp_dir, make_temp_file, remove_stale, temp_root
from replay.reliability import RiskConfig


@dataclass(frozen=True)
class MainJobOptions:
    """Everything the main job needs, built by the CLI."""

    log: Path
    out_dir: Path
    read: ReadConfig
    calibration: CalibrationConfig
    risk: RiskConfig
    calibration_file: Path | None = None
    save_calibration: Path | None = None
    write_mcap: bool = True
    write_rrd: bool = True
    display_alpha: float | None = None
    frame_stride: int | None = None
    agents: tuple[str, ...] | None = None
    scene_tolerance_m: float = 0.05
    band_modes: int | None = 1
    profile: bool = False  # print each stage's wall time and peak RSS on stderr at the end
    online: OnlineConfig | None = None  # --calibrator online: the rule (None: the offline calibration alone)


def output_paths(log: Path, out_dir: Path) -> dict[str, Path]:
    """The three output paths for ``log``."""
    stem = log.name[: -len(".mcap")] if log.name.endswith(".mcap") else log.stem
    return {
        "mcap": out_dir / f"{stem}.uq.mcap",
        "rrd": out_dir / f"{stem}.rrd",
        "summary": out_dir / f"{stem}.summary.json",
    }


def job_config(opts: MainJobOptions) -> dict:
    """The config recorded in every output."""
    return {
        "read": to_jsonable(opts.read),
        "calibration": to_jsonable(opts.calibration),
        "risk": to_jsonable(opts.risk),
        "calibration_file": str(opts.calibration_file) if opts.calibration_file else None,
        "display_alpha": opts.display_alpha,
        "frame_stride": opts.frame_stride,
        "scene_tolerance_m": opts.scene_tolerance_m,
        "band_modes": opts.band_modes,
        "online": to_jsonable(opts.online) if opts.online is not None else None,
        "tool_version": __version__,
    }


def _wanted_outputs(opts: MainJobOptions) -> list[Path]:
    paths = output_paths(opts.log, opts.out_dir)
    wanted = [paths["mcap"]] if opts.write_mcap else []
    wanted += [paths["rrd"]] if opts.write_rrd else []
    wanted.append(paths["summary"])
    if opts.save_calibration is not None:
        wanted.insert(0, Path(opts.save_calibration))
    return wanted


def check_before_work(log: Path, outputs: list[Path]) -> list[str]:
    """Fail now, not after the pipeline: the input must open, every output folder must take a file, and no
    output path may be a folder. Returns warnings (an output folder with less free space than the log).

    Raises:
        InputError: the log cannot be opened.
        OutputError: an output folder cannot be created or written, or an output path is a folder.
    """
    try:
        with Path(log).open("rb"):
            pass
    except FileNotFoundError:
        pass  # the reader says so, with its own advice
    except IsADirectoryError:
        pass
    except OSError as exc:
        raise InputError(f"{log}: cannot be read ({exc.strerror}); check its permissions") from None
    warnings: list[str] = []
    for folder in dict.fromkeys(p.parent for p in outputs):
        try:
            folder.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise OutputError(f"{folder}: the output folder cannot be created ({exc.strerror}); choose another --out-dir") from None
        try:
            make_temp_file(folder, "write-check").unlink()
        except OSError as exc:
            raise OutputError(
                f"{folder}: the output folder is not writable ({exc.strerror}); choose another --out-dir, or fix its permissions"
            ) from None
        remove_stale(folder, siblings_only=True)  # what a killed run left here
        try:
            free = shutil.disk_usage(folder).free
            size = Path(log).stat().st_size
        except OSError:
            continue
        if free < size:
            warnings.append(
                f"{folder}: {free / 1e6:.0f} MB free, less than the log's {size / 1e6:.0f} MB; the annotated MCAP "
                "alone is larger than the log (free space, or choose another --out-dir)"
            )
    for p in outputs:
        if p.is_dir():
            raise OutputError(f"{p}: a folder is in the way of this output; remove it, or choose another --out-dir")
    return warnings


def main_job(opts: MainJobOptions) -> RunResult:
    """Run everything and write the outputs; returns the results (for tests and tools).

    Raises:
        StoppedBySignal: SIGINT, SIGTERM or SIGHUP stopped it (the message says what was written).
        OutputError, ResourceError: a fault in a stage (see :mod:`replay.pipeline.stages`).
    """
    wanted = _wanted_outputs(opts)
    job = JobStages(wanted)
    clock = StageClock()
    try:
        result = _main_job(opts, job, clock)
    except KeyboardInterrupt as exc:
        raise job.stopped(exc) from None
    if opts.profile:
        for line in clock.report():
            click.echo(f"uqreplay: profile: {line}", err=True)
    return result


def _main_job(opts: MainJobOptions, job: JobStages, clock: StageClock) -> RunResult:
    from replay.export.summary import build_summary, write_summary
    from replay.export.tables import print_alignment, print_calibration_tables, print_critical_tables

    def warn(w: str) -> None:
        click.echo(f"uqreplay: warning: {w}", err=True)

    with job.stage_of("the check of the outputs"):
        for w in check_before_work(opts.log, job.outputs):
            warn(w)
    with job.stage_of("reading the calibration file"):
        saved: CalibrationFile | None = load_calibration(opts.calibration_file) if opts.calibration_file else None
    paths = output_paths(opts.log, opts.out_dir)
    job.temp_dir = temp_root()
    with job.stage_of("the start"):
        work = make_temp_dir()  # the aligned tables (removed at the end, however the job ends)
    try:
        job.temp_dir = work

        def aligned(alignment) -> None:  # noqa: ANN001
            for w in alignment.warnings:
                warn(w)
            job.stage = "the calibration"

        with job.stage_of("the streaming pass (align + frenet)"):
            result = run(opts.log, opts.read, opts.calibration, opts.risk, saved=saved, work_dir=work,
                         on_aligned=aligned, clock=clock)
        if opts.online is not None:
            with job.stage_of("the online calibration"), clock.stage("online calibration", total=1, unit="run") as advance:
                from replay.pipeline.online import run_online

                run_online(result, opts.online, saved)
                advance(1)
        with job.stage_of("the tables"):
            print_alignment(result.alignment)
            print_calibration_tables(result.evaluations, delta=opts.calibration.delta)
            print_critical_tables(result.evaluations)
            if opts.online is not None:
                from replay.export.online import print_online_tables

                print_online_tables({k: e.online for k, e in result.evaluations.items()})
        alpha = opts.display_alpha if opts.display_alpha is not None else display_alpha(opts.calibration.alphas if saved is None else next(iter(result.evaluations.values())).calibration.alphas)
        config = job_config(opts)
        protect = (opts.log,)
        if opts.save_calibration is not None:
            with job.stage_of("saving the calibration", writes=Path(opts.save_calibration)):
                save_calibration(opts.save_calibration, CalibrationFile({k: e.calibration for k, e in result.evaluations.items()}))
        if opts.write_mcap:
            report = ReadReport(opts.log)
            with job.stage_of("the annotated MCAP", writes=paths["mcap"]), clock.stage("annotated MCAP", unit="msg") as advance:
                from replay.export.mcap import SceneStyle, write_annotated_mcap
                from replay.export.simplify import Tolerance

                style = SceneStyle(tolerance=Tolerance(opts.scene_tolerance_m), band_modes=opts.band_modes)
                write_annotated_mcap(opts.log, result, paths["mcap"], alpha=alpha, report=report, progress=advance,
                                     workers=opts.read.workers or default_workers(), style=style,
                                     frame_stride=opts.frame_stride or 1)
            for w in report.warnings:
                if w not in result.alignment.warnings:
                    warn(w)
            release_free_memory()  # the merge's buffers, before the recording builds its own
        if opts.write_rrd:
            with job.stage_of("the Rerun recording", writes=paths["rrd"]), clock.stage("recording", unit="inst") as advance:
                from replay.export.rerun import RrdConfig, write_rrd

                rrd_cfg = RrdConfig(alpha=alpha)
                changes = {k: v for k, v in {"frame_stride": opts.frame_stride, "agents": opts.agents}.items() if v is not None}
                changes["band_modes"] = opts.band_modes
                if changes:
                    import dataclasses

                    rrd_cfg = dataclasses.replace(rrd_cfg, **changes)
                write_rrd(opts.log, result, paths["rrd"], rrd_cfg, progress=advance)
        with job.stage_of("the summary", writes=paths["summary"]), clock.stage("summary", total=1, unit="file") as advance:
            write_summary(paths["summary"], build_summary(result, opts.log, config), protect=protect)
            advance(1)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    written = [p for p in job.written if p != opts.save_calibration]
    click.echo("wrote " + ", ".join(str(p) for p in written))
    return result
