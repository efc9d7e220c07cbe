"""The ``uqreplay`` command line: a thin click group; each command builds a config and calls one function.

Exit codes: 0 success, 1 a data error (bad or unexpected input, one line on stderr), 2 a usage error, 128 + n
a run stopped by signal n (130 for SIGINT, 143 for SIGTERM).

Importing this module first bounds the native thread pools (:func:`bound_native_threads`), before numpy loads.
"""

from __future__ import annotations

import importlib.util
import os
import sys
import traceback
from pathlib import Path

# The native libraries' thread pools, before numpy (and so OpenBLAS) is first imported: a user's setting wins.
# OpenBLAS starts a thread per core, each with its own buffers, for BLAS calls on this job's small matrices,
# where they buy nothing; under a memory cap (ulimit -v) those threads failed to allocate and spun for ever.
# numba's own thread pool is not used (the projection's threads are replay.frenet.threads). mimalloc (Arrow's
# and Rerun's allocator) reserves 1 GiB of address space per arena by default: 64 MiB arenas use the same
# memory and fit a capped address space.
_NATIVE_DEFAULTS = {
    "OPENBLAS_NUM_THREADS": "1",
    "NUMBA_NUM_THREADS": "1",
    "MIMALLOC_ARENA_RESERVE": "64MiB",
}


def bound_native_threads(environ: dict | None = None) -> dict[str, str]:
    """Set the defaults above where the environment does not; returns what was set. Has an effect only before
    the libraries load (so at the entry point), and on processes started from this one."""
    env = os.environ if environ is None else environ
    changed = {k: v for k, v in _NATIVE_DEFAULTS.items() if k not in env}
    env.update(changed)
    return changed


bound_native_threads()

import click  # noqa: E402 - after the thread bounds

from replay import __version__  # noqa: E402
from replay.config import ReadConfig, Reference, TimeSource, TopicMap  # noqa: E402
from replay.calibration import Coverage, Guarantee, Method  # noqa: E402
from replay.errors import ConfigError, StoppedBySignal, UqReplayError  # noqa: E402
from replay.cli_types import _BandModes, _json_object  # noqa: E402
from replay.runtime.interrupt import handled_signals, signal_name, signal_of  # noqa: E402
from replay.cli_online import ONLINE_KEYS, _online_config, _online_options  # noqa: E402

COMMANDS_TAKING_A_LOG_FIRST = "run"
# replay.sim.shift.ShiftKind's values, spelled out so that the CLI does not load the simulator to build its options
# (tests/test_sim_shift.py checks that they agree).
SIMULATE_SHIFT_KINDS = ("predictor", "traffic", "mix")


class _DefaultGroup(click.Group):
    """A group where ``uqreplay LOG.mcap ...`` means ``uqreplay run LOG.mcap ...``."""

    def invoke(self, ctx: click.Context):  # noqa: ANN201
        """Run the command; a signal that stops it (a command without its own account of its outputs) ends
        with a line naming the signal, before click turns it into a bare "Aborted!"."""
        try:
            return super().invoke(ctx)
        except KeyboardInterrupt as exc:
            signum = signal_of(exc)
            raise StoppedBySignal(f"interrupted by {signal_name(signum)} (no partial file is left)", signum) from None

    def parse_args(self, ctx: click.Context, args: list[str]) -> list[str]:
        first = next((a for a in args if not a.startswith("-")), None)
        if first is not None and first not in self.commands and not ({"--help", "-h", "--version"} & set(args[: args.index(first)])):
            i = args.index(first)
            args = args[:i] + [COMMANDS_TAKING_A_LOG_FIRST] + args[i:]
        return super().parse_args(ctx, args)


def _read_option_list() -> list:
    """The options of every command that reads a log (``--workers`` last)."""
    return [
        click.option("--topic", "topics", multiple=True, metavar="ROLE=NAME",
                     help="Use channel NAME for ROLE (map, tracks, ego, predictions, scenario). Repeatable."),
        click.option("--time-source", type=click.Choice([t.value for t in TimeSource]), default="stamp", show_default=True,
                     help="Align on each message's own stamp, or on MCAP log_time."),
        click.option("--max-gap-s", type=click.FloatRange(min=0.0, min_open=True), default=0.3, show_default=True,
                     help="Largest gap between two observations that interpolation may bridge."),
        click.option("--reference", type=click.Choice([r.value for r in Reference]), default="map", show_default=True,
                     help="Frenet reference route: the map's lanes, the most probable mode, or the observed path "
                          "(analysis only: not a valid prediction set)."),
        click.option("--scenario-map", type=click.Path(exists=True, dir_okay=False, path_type=Path),
                     help="JSON or TOML table of tag-name patterns to classes, applied before the defaults."),
        click.option("--batch-messages", type=click.IntRange(min=1), default=128, show_default=True,
                     help="Prediction messages per streamed batch (bounds memory)."),
        click.option("--map", "map_file", type=click.Path(exists=True, dir_okay=False, path_type=Path),
                     help="lanelet2 .osm map, used when the log has no map or its map fails to load."),
        click.option("--workers", type=click.IntRange(min=0), default=0, show_default=True,
                     help="Processes of the streaming pass; 0: the machine's cores, at most 4. A log under 32 MB "
                          "of predictions per worker uses fewer. Results are the same but for float32 rounding in a few instances. "
                          "Above 1, the annotated MCAP's frames are also encoded on one process per predictor (same file)."),
    ]


def _read_options(f):
    """Options shared by every command that reads a log."""
    for o in reversed(_read_option_list()):
        f = o(f)
    return f


def _fleet_read_options(f):
    """The reading options of ``fleet``: those of every command but ``--workers`` (there, the Dask workers)."""
    for o in reversed(_read_option_list()[:-1]):
        f = o(f)
    return f


READ_KEYS = ("topics", "time_source", "max_gap_s", "reference", "scenario_map", "batch_messages", "map_file", "workers")


def _read_config(topics, time_source, max_gap_s, reference, scenario_map, batch_messages, map_file=None, workers=0) -> ReadConfig:
    try:
        topic_map = TopicMap.parse(list(topics))
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    return ReadConfig(
        topics=topic_map,
        time_source=TimeSource(time_source),
        batch_messages=batch_messages,
        max_gap_s=max_gap_s,
        reference=Reference(reference),
        scenario_map=scenario_map,
        map_file=map_file,
        workers=workers,
    )


@click.group(cls=_DefaultGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="uqreplay")
@click.option("--debug", is_flag=True, help="Show tracebacks on errors.")
@click.pass_context
def cli(ctx: click.Context, debug: bool) -> None:
    """Replay drives from MCAP, calibrate prediction intervals per scenario, and find critical points.

    \b
    uqreplay LOG.mcap            the main job (same as `uqreplay run LOG.mcap`)
    uqreplay inspect LOG.mcap    channels, counts, time spans and the role of each
    uqreplay simulate -o F.mcap  write a synthetic drive with two predictor releases
    uqreplay import av2 ...      convert an Argoverse 2 scenario into a native log
    uqreplay predict LOG -o F    add a physics baseline's predictions (cv, ctrv, lane)
    uqreplay audit --baseline A --candidate B LOG...   compare two releases
    uqreplay fleet LOGS... --out-dir D   calibrate across many logs on Dask
    uqreplay schemas             list or export the JSON Schemas
    """
    ctx.obj = {"debug": debug}


def _calibration_options(f):
    """Options of every command that calibrates."""
    opts = [
        click.option("--alpha", "alphas", type=click.FloatRange(0.0, 1.0, min_open=True, max_open=True), multiple=True,
                     help="Miscoverage level; repeatable.  [default: 0.2, 0.1, 0.05]"),
        click.option("--method", type=click.Choice([m.value for m in Method]), default="copula", show_default=True,
                     help="copula: exact multimodal CopulaCPTS; bonferroni: per-step quantiles at alpha/(2T); "
                          "paper: the source paper's per-step min over modes (under-covers, kept for comparison)."),
        click.option("--seed", type=int, default=0, show_default=True, help="Seed of the agent (or log) split."),
        click.option("--cal-fraction", type=click.FloatRange(0.0, 1.0, min_open=True, max_open=True), default=0.5,
                     show_default=True, help="Fraction of agents used for calibration; the rest are held out."),
        click.option("--d1-fraction", type=click.FloatRange(0.0, 1.0, min_open=True, max_open=True), default=0.5,
                     show_default=True, help="Fraction of the calibration part used as D1 (the copula's CDFs)."),
        click.option("--unit", type=click.Choice(["agent", "log"]), default=None,
                     help="Independent unit of the split and the conformal rank: agents (namespaced by log across "
                          "logs) or logs.  [default: agent for one log, log for several]"),
        click.option("--coverage", "coverage", type=click.Choice([c.value for c in Coverage]), default="instance",
                     show_default=True,
                     help="instance: a random prediction of a new unit is covered with probability >= 1 - alpha; "
                          "agent: every prediction of a new unit is."),
        click.option("--guarantee", type=click.Choice(["marginal", "pac"]), default="marginal", show_default=True,
                     help="marginal: on average over calibration draws; pac: with probability >= 1 - delta over "
                          "the calibration draw (needs more units)."),
        click.option("--delta", type=click.FloatRange(0.0, 1.0, min_open=True, max_open=True), default=0.1,
                     show_default=True, help="The PAC level (with --guarantee pac)."),
        click.option("--fallback", type=click.Choice(["none", "pooled"]), default="none", show_default=True,
                     help="A class with too few units: none = no band, drawn as uncalibrated; pooled = the pooled "
                          "class's radii, labelled fallback and without a guarantee."),
        click.option("--repeats", type=click.IntRange(min=1), default=1, show_default=True,
                     help="Rerun the split with seeds SEED .. SEED+R-1 and report the mean and 5-95 %% range of the "
                          "realized coverage and area over the splits where the cell is ok, and how many fell back "
                          "to the pooled radii (the outputs keep SEED)."),
        click.option("--risk-threshold", type=click.FloatRange(0.0, 1.0, min_open=True, max_open=True), default=0.8,
                     show_default=True, help="Risk r above which a step is unreliable."),
        click.option("--c-s", type=click.FloatRange(min=0.0, min_open=True), default=None,
                     help="Longitudinal risk constant: risk 0.5 at width ln(c_s) m.  [default: risk r at 4.5 m]"),
        click.option("--c-d", type=click.FloatRange(min=0.0, min_open=True), default=None,
                     help="Lateral risk constant: risk 0.5 at width ln(c_d) m.  [default: risk r at 1.75 m]"),
    ]
    for o in reversed(opts):
        f = o(f)
    return f


def _calibration_config(alphas, method, seed, cal_fraction, d1_fraction, risk_threshold, c_s, c_d,
                        unit=None, coverage="instance", guarantee="marginal", delta=0.1, fallback="none", repeats=1):
    from replay.pipeline.evaluate import CalibrationConfig
    from replay.reliability import RiskConfig

    cal = CalibrationConfig(
        alphas=tuple(sorted(set(alphas), reverse=True)) or (0.2, 0.1, 0.05),
        method=Method(method), cal_fraction=cal_fraction, d1_fraction=d1_fraction, seed=seed, unit=unit,
        coverage=Coverage(coverage), guarantee=Guarantee(guarantee), delta=delta, fallback=fallback == "pooled",
        repeats=repeats,
    )
    risk = RiskConfig.from_widths(4.5, 1.75, risk_threshold)
    if c_s is not None or c_d is not None:
        risk = RiskConfig(c_s=c_s if c_s is not None else risk.c_s, c_d=c_d if c_d is not None else risk.c_d, r=risk_threshold)
    return cal, risk


@cli.command("run")
@click.argument("log", type=click.Path(path_type=Path))
@click.option("--out-dir", type=click.Path(file_okay=False, path_type=Path), help="Output folder.  [default: beside LOG]")
@_read_options
@_calibration_options
@_online_options
@click.option("--calibration", "calibration_file", type=click.Path(exists=True, dir_okay=False, path_type=Path),
              help="Apply a saved calibration: no split, every instance is a test instance.")
@click.option("--save-calibration", type=click.Path(dir_okay=False, path_type=Path), help="Write this run's calibration.")
@click.option("--mcap/--no-mcap", "write_mcap", default=True, show_default=True, help="Write <stem>.uq.mcap.")
@click.option("--rrd/--no-rrd", "write_rrd", default=True, show_default=True, help="Write <stem>.rrd.")
@click.option("--display-alpha", type=float, default=None, help="Alpha drawn in the outputs.  [default: 0.1]")
@click.option("--frame-stride", type=click.IntRange(min=1), default=None,
              help="Draw every n-th prediction frame in the recording and in the MCAP's /uq/scene (bounds both on long "
                   "logs; /uq/intervals and /uq/critical_points keep every frame).  [default: 1]")
@click.option("--scene-tolerance-m", type=click.FloatRange(min=1e-6), default=0.05, show_default=True,
              help="How far the MCAP's drawn modes and band outlines may be from the exact ones, metres (Douglas-Peucker, "
                   "coordinates rounded to what that leaves room for).")
@click.option("--band-modes", type=_BandModes(), default="1", show_default=True,
              help="Draw the interval bands of each agent's N most probable modes, or 'all' (MCAP and recording).")
@click.option("--agent", "agents", multiple=True, help="Rerun: only these agent ids (repeatable).")
@click.option("--profile", is_flag=True, help="At the end, print each stage's wall time and peak RSS on stderr.")
def run_cmd(log: Path, out_dir, calibration_file, save_calibration, write_mcap, write_rrd, display_alpha, frame_stride,
            scene_tolerance_m, band_modes, agents, profile, **opts) -> None:
    """The main job on LOG: read, align, calibrate per scenario, find critical points, and write
    <stem>.uq.mcap, <stem>.rrd and <stem>.summary.json."""
    from replay.pipeline.main_job import MainJobOptions, main_job

    read_cfg = _read_config(**{k: opts.pop(k) for k in READ_KEYS})
    online = _online_config(**{k: opts.pop(k) for k in ONLINE_KEYS})
    cal_cfg, risk_cfg = _calibration_config(**opts)
    main_job(MainJobOptions(
        log=log, out_dir=out_dir or log.parent, read=read_cfg, calibration=cal_cfg, risk=risk_cfg,
        calibration_file=calibration_file, save_calibration=save_calibration, write_mcap=write_mcap,
        write_rrd=write_rrd, display_alpha=display_alpha, frame_stride=frame_stride, agents=tuple(agents) or None,
        scene_tolerance_m=scene_tolerance_m, band_modes=band_modes,
        profile=profile, online=online,
    ))


@cli.command("calibrate")
@click.argument("logs", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("-o", "--out", "out", type=click.Path(dir_okay=False, path_type=Path), required=True, help="Calibration JSON.")
@_read_options
@_calibration_options
def calibrate_cmd(logs: tuple[Path, ...], out: Path, **opts) -> None:
    """Calibrate on several LOGS (split by log; one log: by agent) and write a calibration file."""
    from replay.io.calibration_file import save_calibration
    from replay.pipeline import calibrate_logs
    from replay.export.tables import print_calibration_tables

    read_cfg = _read_config(**{k: opts.pop(k) for k in READ_KEYS})
    cal_cfg, risk_cfg = _calibration_config(**opts)
    from replay.runtime.tempfiles import temp_dir

    with temp_dir() as d:
        cf, evaluations = calibrate_logs(list(logs), read_cfg, cal_cfg, risk_cfg, d)
    save_calibration(out, cf)
    print_calibration_tables(evaluations, delta=cal_cfg.delta)
    click.echo(f"wrote {out}: {len(cf.predictors)} predictor(s)")


@cli.command("fleet")
@click.argument("logs", nargs=-1, required=True)
@click.option("--out-dir", required=True, help="Output folder (a path, or an fsspec URL such as s3://bucket/fleet): "
              "the dataset aligned/, calibration.json, fleet.summary.json.")
@click.option("--workers", "n_workers", type=click.IntRange(min=1), default=1, show_default=True,
              help="Worker processes of the local Dask cluster.")
@click.option("--threads-per-worker", type=click.IntRange(min=1), default=1, show_default=True,
              help="Threads of each local worker (a task per thread).")
@click.option("--memory-limit", default=None, help="Memory limit per local worker, as Dask takes it (4GiB, auto).  [default: auto]")
@click.option("--listen", "host", default="127.0.0.1", show_default=True,
              help="Address the local cluster's scheduler, workers and dashboard listen on.")
@click.option("--in-process", is_flag=True, help="Run the local workers as threads of this process (memory:// URLs, debugging).")
@click.option("--scheduler", default=None, help="Run on an existing Dask scheduler: tcp://HOST:PORT or tls://HOST:PORT.")
@click.option("--security", type=click.Path(exists=True, dir_okay=False, path_type=Path), default=None,
              help="YAML or JSON file of Dask TLS settings (for tls:// schedulers and a TLS local cluster).")
@click.option("--storage-options", default=None, metavar="JSON",
              help='fsspec options of the logs\' (and a URL output folder\'s) filesystem, e.g. \'{"endpoint_url": "http://127.0.0.1:9000"}\'.')
@click.option("--force", is_flag=True, help="Recompute every log's partitions, even those whose log and config are unchanged.")
@click.option("--allow-failures", type=click.IntRange(min=0), default=0, show_default=True,
              help="Exit 0 when at most this many logs failed (they are listed either way).")
@click.option("--outputs", "outputs", default="summary", show_default=True, metavar="LIST",
              help="summary: the fleet's outputs only; with mcap and/or rrd (summary,mcap,rrd): also each log's "
                   "<id>.summary.json, <id>.uq.mcap, <id>.rrd with the fleet calibration, written by the workers to OUT/outputs/.")
@click.option("--html/--no-html", "write_html", default=True, show_default=True,
              help="Write OUT/fleet.html (coverage with its interval over logs, areas, critical times, the logs).")
@_fleet_read_options
@_calibration_options
def fleet_cmd(logs, out_dir, n_workers, threads_per_worker, memory_limit, host, in_process, scheduler, security,
              storage_options, force, allow_failures, outputs, write_html, **opts) -> None:
    """Calibrate across a fleet of LOGS on Dask: paths, globs, @manifest.txt (one path or URL a line) or fsspec
    URLs (s3://bucket/prefix/*.mcap). One task per log writes its aligned instances to the Parquet dataset
    OUT/aligned/predictor=…/log=…/; the calibration across logs (logs as units unless --unit agent) goes to
    OUT/calibration.json, the cells and a per-log list to OUT/fleet.summary.json. A rerun reuses the partitions of
    unchanged logs. Exit 1 when more logs failed than --allow-failures."""
    from replay.export.tables import print_calibration_tables
    from replay.fleet import ClusterOptions, FleetOptions, check_failures, parse_outputs, run_fleet

    options = _json_object("--storage-options", storage_options)
    read_cfg = _read_config(**{k: opts.pop(k) for k in READ_KEYS if k in opts}, workers=1)
    cal_cfg, risk_cfg = _calibration_config(**opts)
    cluster = ClusterOptions(workers=n_workers, threads=threads_per_worker, memory_limit=memory_limit, host=host,
                             scheduler=scheduler, security=security, in_process=in_process)
    result = run_fleet(FleetOptions(
        logs=tuple(logs), out_dir=out_dir, read=read_cfg, calibration=cal_cfg, risk=risk_cfg, cluster=cluster,
        force=force, allow_failures=allow_failures, storage_options=options, outputs=parse_outputs(outputs),
        html=write_html,
    ))
    print_calibration_tables(result.evaluations)
    click.echo(f"\nunits: {result.summary['guarantee']['sentence']}")
    if result.calibration is not None:
        names = ["calibration.json", "fleet.summary.json"] + (["fleet.html"] if write_html else [])
        click.echo("wrote " + ", ".join(f"{result.out_dir}/{n}" for n in names))
    check_failures(result, allow_failures)


@cli.command("inspect")
@click.argument("log", type=click.Path(path_type=Path))
@click.option("--topic", "topics", multiple=True, metavar="ROLE=NAME", help="Role overrides, as for the main job.")
@click.option("--json", "as_json", is_flag=True,
              help="Print the same as JSON on stdout (schemas/uqreplay.Inspection.json): the reader, every channel, "
                   "and the warnings as {code, message}.")
def inspect_cmd(log: Path, topics: tuple[str, ...], as_json: bool) -> None:
    """List LOG's channels: topic, schema, encoding, count, time span, and the role uqreplay gives each."""
    from replay.io.mcap.inspect import inspect_log, inspection_json
    from replay.export.tables import print_inspection

    try:
        topic_map = TopicMap.parse(list(topics))
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    inspection = inspect_log(log, topic_map)
    for w in inspection.report.warnings:
        click.echo(f"uqreplay: warning: {w}", err=True)
    if as_json:
        import json

        click.echo(json.dumps(inspection_json(inspection), indent=2))
    else:
        print_inspection(inspection)


@cli.command("schemas")
@click.option("--out", "out_dir", type=click.Path(file_okay=False, path_type=Path), help="Export the schemas into DIR.")
def schemas_cmd(out_dir: Path | None) -> None:
    """List the JSON Schemas of every channel uqreplay reads or writes, or export them with --out."""
    from replay.io.schemas import schema_dir, schema_json, schema_names

    for name in schema_names():
        desc = schema_json(name).get("description", "")
        click.echo(f"{name:32s} {desc.split('. ')[0].rstrip('.')}")
        if out_dir is not None:
            out_dir.mkdir(parents=True, exist_ok=True)
            (out_dir / f"{name}.json").write_bytes((schema_dir() / f"{name}.json").read_bytes())
    if out_dir is not None:
        click.echo(f"exported {len(schema_names())} schemas to {out_dir}")


@cli.command("simulate")
@click.option("-o", "--out", "out", type=click.Path(dir_okay=False, path_type=Path), required=True, help="Output MCAP file.")
@click.option("--seed", type=int, default=0, show_default=True, help="Random seed; the output is deterministic for it.")
@click.option("--duration-s", type=click.FloatRange(min=10.0), default=None, help="Length of the drive in seconds.")
@click.option("--num-agents", type=click.IntRange(min=1), default=None, help="Agents alive at once (approximately).")
@click.option("--prediction-rate-hz", type=click.FloatRange(min=0.0, min_open=True), default=None,
              help="Prediction frames per second, each agent predicted on every frame (a divisor of the 10 Hz tracks: 10, 5, 2, 1, 0.5, ...).")
@click.option("--predictor-seed", type=int, default=None,
              help="Seed of the predictors' noise alone: the same drive with identically distributed predictions (an A/A copy).")
@click.option("--degrade-noise-m", type=click.FloatRange(min=0.0), default=0.0, show_default=True,
              help="Add Gaussian noise of this standard deviation (m) to every predicted point (a deliberately worse copy).")
@click.option("--shift", "shift", type=click.Choice(SIMULATE_SHIFT_KINDS), default=None,
              help="A distribution shift from --shift-at-s on: predictor (errors x factor), traffic (faster, more "
                   "aggressive) or mix (more agents through the intersection and the roundabout).")
@click.option("--shift-at-s", type=float, default=None, help="Time of the shift in seconds after the start of the log.")
@click.option("--shift-factor", type=float, default=None,
              help="Strength of the shift; default per kind: predictor 2, traffic 1.3, mix 3 (docs/simulator.md).")
def simulate_cmd(out: Path, seed: int, duration_s: float | None, num_agents: int | None,
                 prediction_rate_hz: float | None, predictor_seed: int | None, degrade_noise_m: float,
                 shift: str | None, shift_at_s: float | None, shift_factor: float | None) -> None:
    """Write a synthetic native-format drive: a road network with all four scenario kinds, tags, and two
    deliberately imperfect predictor releases on /prediction/v1 and /prediction/v2."""
    import dataclasses

    from replay.io.native.writer import write_native_log
    from replay.sim.drive import SimConfig, simulate

    cfg = SimConfig(seed=seed)
    changes = {k: v for k, v in {"duration_s": duration_s, "num_agents": num_agents, "prediction_rate_hz": prediction_rate_hz,
                                 "predictor_seed": predictor_seed, "shift": shift, "shift_at_s": shift_at_s,
                                 "shift_factor": shift_factor}.items() if v is not None}
    if degrade_noise_m:
        changes["degrade_noise_m"] = degrade_noise_m
    cfg = dataclasses.replace(cfg, **changes)
    drive = simulate(cfg)
    counts = write_native_log(out, drive)
    total = sum(counts.values())
    click.echo(f"wrote {out}: {total} messages ({', '.join(f'{t} {n}' for t, n in sorted(counts.items()))}), "
               f"{out.stat().st_size / 1e6:.1f} MB")
    if cfg.shift is not None:
        click.echo(f"shift: {cfg.shift.value} x {cfg.shift_factor:g} from {cfg.shift_at_s:g} s "
                   f"(log time {cfg.shift_at_ns}; metadata record uqreplay.sim.shift)")


@cli.group("import")
def import_group() -> None:
    """Convert a dataset into a native-format uqreplay log."""


@import_group.command("av2")
@click.argument("scenario", type=click.Path(exists=True, dir_okay=False, path_type=Path))
@click.argument("map_json", type=click.Path(exists=True, dir_okay=False, path_type=Path))
@click.option("-o", "--out", "out", type=click.Path(dir_okay=False, path_type=Path), required=True, help="Output MCAP file.")
def import_av2_cmd(scenario: Path, map_json: Path, out: Path) -> None:
    """Import an Argoverse 2 motion-forecasting SCENARIO (.parquet) and its MAP_JSON (log_map_archive_*.json):
    tracks, lane map and, where it can be inferred, the scenario class."""
    from replay.io.av2.convert import import_av2

    click.echo(import_av2(scenario, map_json, out))


@cli.command("predict")
@click.argument("log", type=click.Path(path_type=Path))
@click.option("-o", "--out", "out", type=click.Path(dir_okay=False, path_type=Path), required=True,
              help="Output MCAP: a copy of LOG with the baseline's prediction channel added.")
@click.option("--model", type=click.Choice(["cv", "ctrv", "lane"]), required=True,
              help="cv: constant velocity; ctrv: yaw-rate and speed modes; lane: lane routes from the map with speed modes.")
@click.option("--modes", type=click.IntRange(min=1), default=6, show_default=True, help="Modes K per prediction.")
@click.option("--horizon-s", type=click.FloatRange(min=0.0, min_open=True), default=6.0, show_default=True, help="Prediction horizon.")
@click.option("--step-s", type=click.FloatRange(min=0.0, min_open=True), default=0.1, show_default=True, help="Time between steps.")
@click.option("--rate-hz", type=click.FloatRange(min=0.0, min_open=True), default=None,
              help="Prediction frames per second.  [default: every tracks message]")
@_read_options
def predict_cmd(log: Path, out: Path, model: str, modes: int, horizon_s: float, step_s: float, rate_hz, **opts) -> None:
    """Add a physics-based multimodal baseline's predictions to a copy of LOG (any log with tracks)."""
    from replay.baselines import BaselineConfig, BaselineModel, predict_log

    read_cfg = _read_config(**{k: opts.pop(k) for k in READ_KEYS})
    cfg = BaselineConfig(model=BaselineModel(model), modes=modes, horizon_s=horizon_s, step_s=step_s, rate_hz=rate_hz)
    click.echo(predict_log(log, out, cfg, read_cfg, warn=lambda w: click.echo(f"uqreplay: warning: {w}", err=True)))


@cli.command("audit")
@click.argument("logs", nargs=-1, type=click.Path(path_type=Path))
@click.option("--baseline", help="Baseline predictor, as `inspect` names it (name@version).")
@click.option("--candidate", help="Candidate predictor, as `inspect` names it (name@version).")
@click.option("--baseline-logs", multiple=True, type=click.Path(path_type=Path), help="Logs of the baseline release (repeatable).")
@click.option("--candidate-logs", multiple=True, type=click.Path(path_type=Path), help="Logs of the candidate release, same drives (repeatable).")
@click.option("--out-dir", type=click.Path(file_okay=False, path_type=Path), default=Path("audit"), show_default=True, help="Output folder.")
@click.option("--resamples", type=click.IntRange(min=100), default=2000, show_default=True, help="Paired bootstrap resamples.")
@click.option("--boot-seed", type=int, default=0, show_default=True, help="Seed of the bootstrap.")
@click.option("--confidence", type=click.FloatRange(0.5, 1.0, min_open=True, max_open=True), default=0.95, show_default=True,
              help="Confidence level of the intervals on the differences.")
@click.option("--cal-resamples", type=click.IntRange(min=50), default=400, show_default=True,
              help="Resamples for box area and critical times (a weighted recalibration each; at most --resamples).")
@click.option("--multiplicity", type=click.Choice(["simultaneous", "per-comparison"]), default="simultaneous", show_default=True,
              help="simultaneous: --confidence holds for all verdicts together (family-wise); per-comparison: for each one.")
@click.option("--fail-on", type=click.Choice(["never", "worse", "any-change"]), default="never", show_default=True,
              help="Exit with status 3 when a verdict is worse or fail (or, with any-change, when anything changed).")
@click.option("--html/--no-html", "write_html", default=True, show_default=True, help="Write the HTML report (needs the report extra).")
@click.option("--rrd/--no-rrd", "write_rrd", default=True, show_default=True, help="Write the side-by-side Rerun recording.")
@click.option("--engine", type=click.Choice(["auto", "serial", "dask"]), default="auto", show_default=True,
              help="serial: the logs one after another in this process; dask: one Dask task per log writing the aligned "
                   "dataset (the fleet's engine; --workers is then the local cluster's workers); auto: dask with "
                   "--scheduler or more than one drive.")
@click.option("--dataset", default=None, help="The aligned dataset's folder with the dask engine (a path or URL; a "
              "fleet's --out-dir reuses its partitions).  [default: OUT-DIR/dataset]")
@click.option("--scheduler", default=None, help="Run the passes on an existing Dask scheduler: tcp:// or tls://HOST:PORT.")
@click.option("--security", type=click.Path(exists=True, dir_okay=False, path_type=Path), default=None,
              help="YAML or JSON file of Dask TLS settings (tls:// schedulers).")
@click.option("--memory-limit", default=None, help="Memory limit per local Dask worker (4GiB, auto).")
@click.option("--storage-options", default=None, metavar="JSON", help="fsspec options of a URL --dataset.")
@click.option("--force", is_flag=True, help="Recompute the dataset's partitions of every log (dask engine).")
@_read_options
@_calibration_options
@_online_options
def audit_cmd(logs, baseline, candidate, baseline_logs, candidate_logs, out_dir, resamples, boot_seed, confidence,
              cal_resamples, multiplicity, fail_on, write_html, write_rrd, engine, dataset, scheduler, security,
              memory_limit, storage_options, force, **opts) -> None:
    """Compare two predictor releases on the same drives: paired bootstrap intervals and a verdict per metric,
    scenario and alpha; writes audit.json, audit.md, audit.html and audit.rrd.

    Exit status: 3 when --fail-on trips (worse: any verdict worse or fail; any-change: any better, worse or
    fail), 0 otherwise; 1 a data error, 2 a usage error."""
    from replay.audit import AuditOptions, in_process, run_audit

    read_cfg = _read_config(**{k: opts.pop(k) for k in READ_KEYS})
    online = _online_config(**{k: opts.pop(k) for k in ONLINE_KEYS})
    cal_cfg, risk_cfg = _calibration_config(**opts)
    inputs = in_process
    dask = engine == "dask" or (engine == "auto" and (scheduler is not None or max(len(logs), len(baseline_logs)) > 1))
    if dask and importlib.util.find_spec("distributed") is None:
        if engine == "dask" or scheduler is not None:
            raise ConfigError("the dask engine (--engine dask, --scheduler) needs the fleet extra: pip install 'uqreplay[fleet]'")
        dask = False
        click.echo("uqreplay: the logs run one after another in this process (the fleet extra is not installed)", err=True)
    if dask:
        from replay.fleet.audit import AuditEngine, fleet_audit_inputs
        from replay.fleet.cluster import ClusterOptions, local_workers

        cluster = ClusterOptions(workers=local_workers(read_cfg.workers, max(len(logs), len(baseline_logs) * 2)),
                                 memory_limit=memory_limit, scheduler=scheduler, security=security)
        inputs = fleet_audit_inputs(AuditEngine(dataset or str(out_dir / "dataset"), cluster, force,
                                                _json_object("--storage-options", storage_options)))
    code = run_audit(AuditOptions(
        logs=tuple(logs), baseline=baseline, candidate=candidate, baseline_logs=tuple(baseline_logs),
        candidate_logs=tuple(candidate_logs), out_dir=out_dir, read=read_cfg, calibration=cal_cfg, risk=risk_cfg,
        resamples=resamples, cal_resamples=cal_resamples, boot_seed=boot_seed, confidence=confidence,
        multiplicity=multiplicity, fail_on=fail_on, write_html=write_html, write_rrd=write_rrd, online=online,
    ), inputs)
    if code:
        raise click.exceptions.Exit(code)


def main(argv: list[str] | None = None) -> int:
    """Entry point: map uqreplay errors to one line and exit code 1, usage errors to 2, signals to 128 + n."""
    args = sys.argv[1:] if argv is None else argv
    debug = "--debug" in args
    from replay.runtime.memory import bound_malloc_arenas  # noqa: PLC0415

    bound_malloc_arenas()
    # SIGTERM and SIGHUP unwind like Ctrl-C, so temporary outputs are removed and no partial file is left.
    with handled_signals():
        try:
            return _main(args, debug)
        except KeyboardInterrupt as exc:  # outside a command (before it started, or as it ended)
            return _stopped(signal_of(exc))


def _stopped(signum: int) -> int:
    click.echo(f"uqreplay: interrupted by {signal_name(signum)} (no partial file is left)", err=True)
    return 128 + signum


def _main(args: list[str], debug: bool) -> int:
    try:
        # Non-standalone click returns (not raises) the code of a command that raised click Exit (audit --fail-on).
        rv = cli.main(args=args, prog_name="uqreplay", standalone_mode=False)
    except click.exceptions.Exit as exc:
        return exc.exit_code
    except click.ClickException as exc:
        exc.show()
        return exc.exit_code
    except click.Abort as exc:
        return _stopped(signal_of(exc.__cause__)) if isinstance(exc.__cause__, KeyboardInterrupt) else _stopped(2)
    except StoppedBySignal as exc:
        if debug:
            traceback.print_exc()
        click.echo(f"uqreplay: {exc}", err=True)
        return exc.exit_code
    except UqReplayError as exc:
        if debug:
            traceback.print_exc()
        click.echo(f"uqreplay: error: {exc}", err=True)
        return exc.exit_code
    except Exception as exc:  # noqa: BLE001 - a bug, not bad input: still one line, the traceback on request
        if debug:
            traceback.print_exc()
        from replay.pipeline.stages import fault_error  # noqa: PLC0415

        fault = fault_error(exc, "the run")
        if fault is not None:  # out of memory, a full disk: not a bug
            click.echo(f"uqreplay: error: {fault}", err=True)
            return 1
        click.echo(f"uqreplay: internal error: {type(exc).__name__}: {exc} (run with --debug for the traceback)", err=True)
        return 1
    return rv if isinstance(rv, int) and not isinstance(rv, bool) else 0


if __name__ == "__main__":
    sys.exit(main())
