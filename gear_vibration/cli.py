"""Command line: ``gear-vibration COMMAND``: node, rig, demo, replay, bag, simulate, sweep, report, modes,
stiffness, calibrate, optimize-relief (one small function builds each command's parser).

Every command keeps the error contract (docs/replay.md, "Errors and exit codes"): a user error is one
line and exit 2; an interrupted run exits 130 after finalizing its files; a run that produced
nothing it was asked for exits 3 with the reasons counted; a failed output exits 1; internal
errors keep their traceback.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import sys
from pathlib import Path

from .arguments import Parser, figure_path, number, setting_option, unit_of
from .cluster import add_cluster_options, cluster_options
from .config import load_config
from .errors import (EXIT_BROKEN_PIPE, EXIT_INTERRUPTED, EXIT_NOTHING, EXIT_OUTPUT, EXIT_USER, NothingProduced,
                     OutputError, UserError)
from .twin.settings import SETTINGS
from .units import RPM, SPEED_UNITS

# the node's max_speed and max_torque limits: no option asks for a faster pinion or a larger torque
MAX_SPEED_RPM = SETTINGS["max_speed"].high
MAX_TORQUE_NM = SETTINGS["max_torque"].high
# the node's settings the replay takes as options of the same names (block_rate: --block-rate)
REPLAY_SETTINGS = [name for name, setting in SETTINGS.items() if setting.replay_option]


def _add_common(p: argparse.ArgumentParser, defaults: dict) -> None:
    p.add_argument("--config", type=Path, default=None, help="gear pair YAML (default: config/gear_pair.yaml)")
    p.add_argument("--relief", default=defaults["relief"],
                   help=f"relief design defined in the config (default, from config/node.yaml: {defaults['relief']})")


def _pair(args):
    from .model.gear_pair import GearPair

    return GearPair.from_config(_with_fault_options(load_config(args.config), args), args.relief)


FAULT_HELP = ("seeded fault TYPE:key=value,... (repeatable; docs/faults.md), e.g. crack:gear=1,tooth=0,level=0.25 | "
              "spall:tooth=2,radii=104 mm/106 mm,width_loss=0.4 | broken:gear=2,tooth=5,lost_height=2 mm | "
              "eccentricity:gear=1,eccentricity=0.15 mm")


def _with_fault_options(cfg, args):
    """``cfg`` with the --fault options added to its faults (checked now, in one line each)."""
    texts = getattr(args, "fault", None) or []
    if not texts:
        return cfg
    from .model.faults import parse_fault
    from .model.gear_pair import with_changes

    added = [parse_fault(t).model_dump() for t in texts]
    return with_changes(cfg, {"faults": [f.model_dump() for f in cfg.faults] + added})


def _checked_config(path):
    """The configuration at ``path`` with its design rules checked (model.design), so that a
    sweep refuses an impossible pair here, not in its first worker."""
    from .model.design import check_design

    return check_design(load_config(path))


def _outputs(args, **outputs):
    """The command's output files (cli option -> path) for the whole run: checked now, before
    any work, against the config file and each other; written whole or not at all
    (io.paths.output_files). Yields {option: the path to write}."""
    from .io.paths import output_files

    return output_files({f"--{name}" if len(name) > 1 else f"-{name}": path for name, path in outputs.items()},
                        inputs={"--config": getattr(args, "config", None)})


def _output_folder(path: Path, what: str, create: bool = True, config: Path | None = None) -> Path:
    """``path`` as an output folder: refused if it is a file, cannot be written or holds the
    ``config`` file (--config: the command's files would go over it); created unless
    ``create`` is False (a fleet replay creates it, and removes it again if it fails before
    writing)."""
    from .io.paths import check_distinct, check_writable

    check_distinct({"--config": config}, {what: path})
    check_writable(path, what, folder=True)
    if not create:
        return path
    try:
        path.mkdir(exist_ok=True)
    except OSError as exc:
        raise UserError(f"{what} {path}: cannot create the folder ({exc.strerror})") from None
    return path


def cmd_simulate(args) -> int:
    from .simulation.steady_state import simulate

    pair = _pair(args)
    with _outputs(args, o=args.output) as files:
        result = simulate(pair, args.speed * RPM, args.torque, dt=args.dt * 1e-6 if args.dt else None)
        if args.dt and not math.isclose(result.dt, args.dt * 1e-6, rel_tol=1e-9):
            print(f"note: --dt {args.dt:g} us taken as {result.dt * 1e6:.4g} us, a whole number of steps per mesh "
                  "period")
        print(result.format_summary())
        if pair.config.faults:
            from .model.faults import describe

            print("seeded faults: " + "; ".join(describe(pair, f) for f in pair.config.faults))
        if args.output:
            result.save_csv(files["-o"])
    if args.output:
        print(f"time histories: {args.output} ({result.time.size} samples)")
    return 0 if result.success else 3


def cmd_modes(args) -> int:
    from .model.modal import modal_analysis

    pair = _pair(args)
    modes = modal_analysis(pair, args.speed * RPM, torque=args.torque)
    print(modes.header())
    print(modes.table())
    print(f"lowest torsional mode: {modes.lowest_torsional():.1f} Hz")
    print(f"default time step: {pair.dt * 1e6:.3f} us")
    return 0


def cmd_stiffness(args) -> int:
    import numpy as np

    pair = _pair(args)
    geo = pair.geometry
    rolls = pair.table.rolls
    inside = (rolls >= geo.roll_start) & (rolls <= geo.roll_end)
    with _outputs(args, plot=args.plot) as files:
        angles, k_mesh = pair.mesh_stiffness_curve(samples=args.samples, periods=2.0, load=args.load)
        print(f"single pair stiffness over the path of contact: {pair.table.values[inside].min():.4g} .. "
              f"{pair.table.values[inside].max():.4g} N/m")
        print(f"mesh stiffness over two mesh periods ({'load ' + str(args.load) + ' N' if args.load else 'unloaded'}): "
              f"mean {np.mean(k_mesh):.4g} N/m, min {k_mesh.min():.4g}, max {k_mesh.max():.4g}")
        if args.plot:
            from .study.plots import plot_stiffness

            plot_stiffness(pair, files["--plot"], load=args.load)
    if args.plot:
        print(f"figure: {args.plot}")
    return 0


def cmd_sweep(args) -> int:
    from .study.sweep import run_sweep, speed_points, torque_points

    cfg = _with_fault_options(_checked_config(args.config), args)
    reliefs = args.reliefs or list(cfg.reliefs)
    for r in reliefs:  # the option named, beside the designs the config defines
        if r not in cfg.reliefs:
            raise UserError(f"--reliefs {r}: relief design {r!r} is not defined in the config; allowed: "
                            f"{', '.join(cfg.reliefs)}")
    if cfg.faults:  # a fault no gear can have is refused here, in one line, not in every worker
        from .model.gear_pair import GearPair

        GearPair.from_config(cfg, reliefs[0])
    limit, unit = (MAX_SPEED_RPM, "r/min") if args.kind == "speed" else (MAX_TORQUE_NM, "N m")
    stop = args.stop if args.stop is not None else 5000.0
    step = args.step or (50.0 if args.kind == "speed" else 100.0)
    for name, value in (("--start", args.start), ("--stop", stop)):
        if value > limit:
            raise UserError(f"{name} {value:g} is out of range for a {args.kind} sweep: allowed 0 .. {limit:g} {unit}")
    if stop < args.start:
        raise UserError(f"--stop {stop:g} is below --start {args.start:g}: allowed --stop >= --start")
    if (stop - args.start) / step > 100000:
        raise UserError(f"--step {step:g} from {args.start:g} to {stop:g} makes {(stop - args.start) / step:.6g} "
                        "points: allowed at most 100000")
    out = args.output or Path(f"results/sweep_{args.kind}.csv")
    from .io.paths import check_distinct

    check_distinct({"--config": args.config}, {"--cache": args.cache})
    _output_folder(args.cache, "--cache")
    with _outputs(args, o=out, plot=args.plot) as files:
        if args.kind == "speed":
            points = speed_points(reliefs, args.start, stop, step, args.torque if args.torque is not None else 2500.0)
            x, label = "speed_rpm", "gear 1 speed (r/min)"
        else:
            points = torque_points(reliefs, args.start, stop, step, args.speed if args.speed is not None else 2500.0)
            x, label = "torque_nm", "input torque (N m)"
        table = run_sweep(cfg, points, cache_dir=args.cache, cluster=cluster_options(args))
        if out.suffix == ".parquet":
            table.to_parquet(files["-o"], index=False)
        else:
            table.to_csv(files["-o"], index=False)
        if args.plot:
            from .study.plots import plot_sweep

            plot_sweep(table, x, files["--plot"], f"Peak-to-peak mesh force ({args.kind} sweep)", label)
    print(f"{len(table)} points -> {out}; not settled: {int((~table['steady'].astype(bool)).sum())}")
    if args.plot:
        print(f"figure: {args.plot}")
    return 0


def cmd_report(args) -> int:
    from .study.report import run_report

    cfg = _checked_config(args.config)
    _output_folder(args.output, "-o", config=args.config)
    findings = run_report(cfg, args.output, speed_step=args.speed_step, torque_step=args.torque_step,
                          cluster=cluster_options(args))
    print(f"report: {args.output / 'index.html'} ({findings['elapsed_s']} s)")
    for c in findings["speed_crossings"]:
        print(f"  speed {c['at']:.0f} r/min: {c['worse_beyond']} becomes worse than {c['better_beyond']}")
    for c in findings["torque_crossings"]:
        print(f"  torque {c['at']:.0f} N m: {c['worse_beyond']} becomes worse than {c['better_beyond']}")
    for r, v in findings["optimal_torque"].items():
        if v:
            print(f"  optimal torque of {r}: {v['torque_nm']:.0f} N m (p2p/mean {v['p2p_over_mean']:.3f}, "
                  f"p2p {v['p2p_force_n'] / 1e3:.1f} kN)")
        else:
            print(f"  optimal torque of {r}: none in the range (dynamic factor flat or lowest at an end)")
    return 0


def cmd_replay(args) -> int:
    from .replay.recording import Source
    from .replay.replay import replay

    if args.warmup is not None and not args.segments:
        raise UserError(f"--warmup {args.warmup:g}: the kernel's start before a time segment; allowed only with "
                        "--segments (a whole replay starts where the recording starts)")
    _measured_options(args)
    sources = dict(speed=Source.parse(args.speed), torque=Source.parse(args.torque),
                   measured=Source.parse(args.measured) if args.measured else None)
    _refuse_shared_sources(sources)
    kwargs = dict(**sources, speed_unit=args.speed_unit, torque_unit=args.torque_unit, config_path=args.config,
                  relief=args.relief)
    kwargs.update({name: SETTINGS[name].to_si(getattr(args, name)) for name in REPLAY_SETTINGS})  # max_speed: rad/s
    if args.segments or len(args.input) > 1 or any(_is_collection(p) for p in args.input):
        _refuse_earlier_outputs(args, {"-o": args.output})
        return _replay_at_scale(args, kwargs)
    _refuse_earlier_outputs(args, {"-o": args.output, "--rrd": args.rrd})
    report = replay(args.input[0], args.output, rrd_path=args.rrd, progress=not args.quiet, **kwargs)
    print(report.format())
    if report.blocks == 0:
        raise NothingProduced(report.why_nothing())
    return 0


def _refuse_earlier_outputs(args, outputs: dict) -> None:
    """An earlier recording under an output's name is replaced only with --overwrite (an
    output that is an input is refused as such, by the command's own check)."""
    from .io.paths import refuse_existing_recording, same_file

    inputs = (args.input if isinstance(args.input, list) else [args.input]) + [getattr(args, "config", None)]
    for name, path in outputs.items():
        if path is not None and not args.overwrite and not any(same_file(path, i) for i in inputs if i):
            refuse_existing_recording(path, name, "--overwrite")


def _refuse_earlier_table(args, table: Path) -> None:
    """A fleet's or a segmented replay's summary table already in the -o folder (an earlier
    run's, or the user's own) is replaced only with --overwrite, as the recordings beside it."""
    from .io.paths import refuse_replacing_recording

    if table.is_dir():  # found now, not by the table's write after every recording was replayed
        raise UserError(f"-o {args.output} holds a folder named {table.name}: allowed a folder without one (the "
                        "summary table is written under that name)")
    refuse_replacing_recording(table, f"-o {args.output}'s {table.name}")  # not even with --overwrite
    if table.exists() and not args.overwrite:
        raise UserError(f"-o {args.output} holds {table.name} already: allowed a new folder, or --overwrite to "
                        "replace it")


def _refuse_shared_sources(sources: dict) -> None:
    """Speed, torque and the measured signal each from a field of its own: ``--torque
    /rig/speed`` would take the speed for the torque (the node refuses the same topics)."""
    named = [(name, src) for name, src in sources.items() if src is not None]
    for i, (name, src) in enumerate(named):
        for other, earlier in named[:i]:
            if src == earlier:
                raise UserError(f"--{name} {src.topic}:{src.field}: the same topic and field as --{other}; allowed "
                                f"a signal of its own (each of --speed, --torque and --measured names another)")


def _measured_options(args) -> None:
    """The measured signal's options (--measured-gain, ...): refused without --measured, where
    they would mean nothing; the others default from config/node.yaml, as the node's do."""
    from .twin.settings import node_parameters

    given = [name for name in REPLAY_SETTINGS if name.startswith("measured_") and getattr(args, name) is not None]
    if given and not args.measured:
        option = "--" + given[0].replace("_", "-")
        raise UserError(f"{option} {getattr(args, given[0])}: an option of the measured signal; allowed only with "
                        "--measured TOPIC[:FIELD]")
    if args.residual_alarm == "band" and not args.measured:  # else no alarm at all, and nothing said
        raise UserError("--residual-alarm band: compares a measured signal's order amplitudes with the ensemble's "
                        "band; allowed only with --measured TOPIC[:FIELD]")
    defaults = node_parameters()
    for name in REPLAY_SETTINGS:
        if getattr(args, name) is None:
            setattr(args, name, defaults[name])


def _is_collection(path: Path) -> bool:
    """A glob pattern or a folder of recordings (a rosbag2 bag folder is one recording)."""
    import glob

    from .io.bag import is_bag_folder

    return glob.has_magic(str(path)) or (path.is_dir() and not is_bag_folder(path))


def _refuse_mcap_output(output: Path, what: str) -> None:
    if output.suffix == ".mcap":
        raise UserError(f"-o {output}: {what} write a folder of MCAP files and a table; allowed a folder path "
                        "(not ending in .mcap)")


def _replay_at_scale(args, kwargs) -> int:
    from .replay.fleet import expand_inputs, replay_many, replay_segments

    if args.rrd:
        raise UserError("--rrd: one Rerun recording per replay; allowed only with one input and no --segments")
    if args.segments:
        if len(args.input) != 1:
            raise UserError(f"--segments {args.segments}: splits one recording; got {len(args.input)} inputs "
                            f"({', '.join(map(str, args.input[:3]))}{', ...' if len(args.input) > 3 else ''})")
        if _is_collection(args.input[0]):
            found = expand_inputs(args.input)  # refuses a glob that matches nothing, in its own words
            plural = "s" if len(found) != 1 else ""
            raise UserError(f"--segments {args.segments}: splits one recording; {args.input[0]} names "
                            f"{len(found)} recording{plural} (a folder or a glob): allowed one .mcap file, "
                            "bag folder or .db3")
        _refuse_mcap_output(args.output, "--segments")
        out = _output_folder(args.output, "-o", create=False)
        _refuse_earlier_table(args, args.output / "segments.csv")
        table = replay_segments(args.input[0], out, args.segments, warmup=args.warmup, cluster=cluster_options(args),
                                progress=not args.quiet, **kwargs)
        summary = args.output / "segments.csv"
    else:
        expand_inputs(args.input)  # the inputs' faults first
        _refuse_mcap_output(args.output, "several recordings")
        out = _output_folder(args.output, "-o", create=False)
        _refuse_earlier_table(args, args.output / "fleet.csv")
        table = replay_many(args.input, out, cluster=cluster_options(args), progress=not args.quiet, **kwargs)
        summary = args.output / "fleet.csv"
    rate = table["simulated_s"].sum() / max(table["wall_s"].max(), 1e-9)
    print(f"replayed {len(table)} {'segments' if args.segments else 'recordings'}: {table['simulated_s'].sum():.1f} s "
          f"of telemetry, {table['blocks'].sum()} blocks ({rate:.1f} simulated s per wall s of the slowest task) "
          f"-> {summary}")
    for ensemble in sorted(set(table["ensemble"]) - {""}):  # what the ensemble ran on, as a serial replay says
        print(ensemble)
    what = "segments" if args.segments else "recordings"
    if table["blocks"].sum() == 0:
        raise NothingProduced(f"no {what[:-1]} gave a prediction block; see the rejected counts in {summary}")
    # a fleet or a segmented replay with parts that gave nothing: the others are written, but it did not all work
    empty = table.loc[table["blocks"] == 0, "segment" if args.segments else "input"].tolist()
    if empty:
        names = ", ".join(f"segment {p}" if args.segments else Path(p).name for p in empty[:5])
        raise NothingProduced(f"{len(empty)} of {len(table)} {what} gave no prediction block ({names}"
                              f"{', ...' if len(empty) > 5 else ''}): their inputs were all rejected or missing; "
                              f"see the rejected counts in {summary}")
    return 0


def cmd_bag_recover(args) -> int:
    from .io.bag import recover_mcap
    from .io.paths import output_files

    # checked before anything is opened; a device (/dev/stdout) gets one MCAP stream
    _refuse_earlier_outputs(args, {"-o": args.output})
    with output_files({"-o": args.output}, inputs={"IN": args.input}, stream_suffix=".mcap", recordings=("-o",)) as files:
        reader = recover_mcap(args.input, files["-o"])
        state = f"cut or damaged: {reader.damage}" if reader.damage else "read whole"
        if reader.recovered == 0:  # nothing to write: an old output stays as it was
            raise NothingProduced(f"{args.input}: {state}; no message could be recovered, nothing written to "
                                  f"{args.output}")
    print(f"{args.input}: {state}; {reader.recovered} messages -> {args.output} (with summary and index)")
    return 0


REPLAY_HELP = """Recorded timeline: the messages' log (receive) time. Out-of-order samples are put in
time order; a second sample on a topic at the same log time replaces the first; a gap of
more than --max-gap seconds without input is held over (--gap hold, like the live node) or
restarts the twin at the next input (--gap restart); a hold never lasts more than
--max-hold seconds (then the twin restarts at the next input). All are counted in the
summary. Values are taken through the node's input gate (NaN, inf, negative, out of range:
rejected). The input may be an MCAP file (a damaged one is read as far as its bytes and
its chunk index allow, with a warning), a rosbag2 bag folder (MCAP or sqlite3 storage) or
a .db3 file. Exit codes: 0 done, 1 an output could not be written, 2 bad input, 3 no
prediction blocks (an earlier output is left as it was), 130 interrupted or terminated
(the output is finalized)."""


CALIBRATE_HELP = """Fit configuration parameters to rig measurements (bounded least squares on Dask).

MEASUREMENTS is a CSV or Parquet table, one row per steady operating point: speed_rpm,
torque_nm, optionally relief, and measured columns named as the sweep table's (e.g.
p2p_force_n, dte_rms_m, order1_n), each with an optional <column>_sigma. With --bag, the
table is first extracted from a recording's steady windows and written to MEASUREMENTS.

--fit PATH=LO:HI: a numeric config field by dotted path, bounds in the unit the config file
writes it in (or quantities, 20mm:40mm). A pair is fitted as one (PATH) or per gear
(PATH[0], PATH[1])."""

SPEED = number(0.0, MAX_SPEED_RPM, unit="r/min")
TORQUE = number(-MAX_TORQUE_NM, MAX_TORQUE_NM, unit="N m")
POSITIVE_TORQUE = number(0.0, MAX_TORQUE_NM, unit="N m")
TORQUE_UNIT = unit_of("N*m", "torque")


def _add_recorded_inputs(p) -> None:
    """Where a recording holds gear 1's speed and the input torque, and in which units."""
    p.add_argument("--speed", default="/rig/speed",
                   help="TOPIC[:FIELD] of gear 1 speed, e.g. /rig/speed (field data) or /joint_states:velocity[0]")
    p.add_argument("--torque", default="/rig/torque", help="TOPIC[:FIELD] of input torque, e.g. /joint_states:effort[0]")
    p.add_argument("--speed-unit", default="rpm", choices=SPEED_UNITS)
    p.add_argument("--torque-unit", default="N*m", type=TORQUE_UNIT, help="e.g. N*m, kN*m, N m (default N*m)")


def _add_simulate(sub, defaults: dict) -> None:
    p = sub.add_parser("simulate", help="one operating point to steady state; prints the summary")
    _add_common(p, defaults)
    p.add_argument("--speed", type=SPEED, required=True, help="gear 1 (input) speed, r/min")
    p.add_argument("--torque", type=TORQUE, required=True, help="input torque T1, N m")
    p.add_argument("--dt", type=number(0.01, 100.0, unit="us"), default=None,
                   help="RK4 step in microseconds (default: from the config)")
    p.add_argument("-o", "--output", type=Path, default=None, help="CSV file for the time histories")
    p.add_argument("--fault", action="append", default=None, metavar="TYPE:KEY=VALUE,...", help=FAULT_HELP)
    p.set_defaults(func=cmd_simulate)


def _add_sweep(sub) -> None:
    p = sub.add_parser("sweep", help="speed or torque sweep over relief designs (Dask; cached)")
    p.add_argument("kind", choices=["speed", "torque"])
    p.add_argument("--config", type=Path, default=None)
    p.add_argument("--reliefs", nargs="+", default=None, help="designs (default: all in the config)")
    p.add_argument("--start", type=number(0.0, MAX_TORQUE_NM), default=0.0, help="first speed (r/min) or torque (N m)")
    p.add_argument("--stop", type=number(0.0, MAX_TORQUE_NM), default=None,
                   help="last speed (default 5000 r/min) or torque (5000 N m)")
    p.add_argument("--step", type=number(0.0, MAX_TORQUE_NM, low_open=True), default=None,
                   help="step (default 50 r/min or 100 N m)")
    p.add_argument("--torque", type=POSITIVE_TORQUE, default=None, help="torque of a speed sweep, N m (default 2500)")
    p.add_argument("--speed", type=SPEED, default=None, help="speed of a torque sweep, r/min (default 2500)")
    p.add_argument("--fault", action="append", default=None, metavar="TYPE:KEY=VALUE,...", help=FAULT_HELP)
    add_cluster_options(p)
    p.add_argument("--cache", type=Path, default=Path("results/cache"), help="per-point cache folder (resume)")
    p.add_argument("-o", "--output", type=Path, default=None, help="table, .csv or .parquet")
    p.add_argument("--plot", type=figure_path, default=None, help="figure of peak-to-peak force (.png, .pdf, .svg)")
    p.set_defaults(func=cmd_sweep)


def cmd_detection_study(args) -> int:
    from .study.detection import FAULT_GRID, StudySettings, cases, run_study, scores, write_report

    cfg = _checked_config(args.config)
    cfg.relief(args.relief)  # an unknown relief is refused here, not on every worker
    unknown = sorted(set(args.faults or ()) - set(FAULT_GRID))
    if unknown:
        raise UserError(f"--faults {' '.join(unknown)}: allowed {', '.join(FAULT_GRID)}")
    settings = StudySettings(relief=args.relief, noise=args.noise, window_revolutions=args.window_revolutions,
                             healthy_windows=args.healthy_windows, faulty_windows=args.faulty_windows,
                             output=args.output_channel, sample_rate=args.sample_rate)
    grid = {k: v for k, v in FAULT_GRID.items() if not args.faults or k in args.faults}
    todo = cases(args.speeds, args.torques, args.seeds, grid, healthy_runs=args.healthy_runs)
    folder = _output_folder(args.output, "-o/--output", config=args.config)
    print(f"{len(todo)} runs on Dask ({len(args.speeds)} speeds x {len(args.torques)} torques)")
    windows = run_study(cfg, settings, todo, cluster=cluster_options(args),
                        progress=lambda i, n: print(f"\r{i}/{n} runs", end="", file=sys.stderr, flush=True))
    print(file=sys.stderr)
    if windows.empty:
        raise NothingProduced("no windows: every run failed")
    table = scores(windows, settings)
    for path in write_report(folder, windows, table, settings):
        print(f"written: {path}")
    return 0


def _add_detection_study(sub) -> None:
    from .twin.residual import OUTPUTS

    p = sub.add_parser("detection-study", help="seeded faults vs the twin's residual and the classical indicators: "
                       "ROC, AUC, delay (Dask; docs/monitoring.md)")
    p.add_argument("--config", type=Path, default=None)
    p.add_argument("--relief", default="short", help="relief design of the twin and the truth (default short)")
    p.add_argument("--speeds", type=SPEED, nargs="+", default=[1200.0, 3000.0], help="gear 1 speeds, r/min")
    p.add_argument("--torques", type=POSITIVE_TORQUE, nargs="+", default=[1000.0, 2500.0], help="input torques, N m")
    p.add_argument("--faults", nargs="+", default=None, help="fault types of the study's grid (default: all)")
    p.add_argument("--noise", type=number(0.0, 1.0), default=0.02, help="relative sensor noise (default 0.02)")
    p.add_argument("--output-channel", default="bearing_force_y1", choices=tuple(OUTPUTS),
                   help="what the sensor measures (default bearing_force_y1: an accelerometer through the bearing)")
    p.add_argument("--sample-rate", type=number(1000.0, 200000.0, unit="Hz"), default=10000.0,
                   help="sensor sample rate, Hz (default 10000)")
    p.add_argument("--window-revolutions", type=number(1, 1000, integer=True), default=18,
                   help="gear 1 revolutions per window (default 18: two hunting periods)")
    p.add_argument("--healthy-windows", type=number(1, 1000, integer=True), default=4)
    p.add_argument("--faulty-windows", type=number(1, 1000, integer=True), default=4)
    p.add_argument("--seeds", type=number(1, 1000, integer=True), default=1,
                   help="runs of each fault size per operating point, each with its own noise")
    p.add_argument("--healthy-runs", type=number(1, 1000, integer=True), default=4,
                   help="healthy runs per operating point besides the faulty runs' healthy windows")
    add_cluster_options(p)
    p.add_argument("-o", "--output", type=Path, default=Path("results/detection"), help="report folder")
    p.set_defaults(func=cmd_detection_study)


def _add_report(sub) -> None:
    p = sub.add_parser("report", help="the whole study of docs/model.md §6 into a folder with an index page")
    p.add_argument("--config", type=Path, default=None)
    p.add_argument("-o", "--output", type=Path, default=Path("results/report"))
    p.add_argument("--speed-step", type=number(1.0, 5000.0, unit="r/min"), default=50.0, help="r/min")
    p.add_argument("--torque-step", type=number(1.0, 5000.0, unit="N m"), default=100.0, help="N m")
    add_cluster_options(p)
    p.set_defaults(func=cmd_report)


def _add_replay(sub, defaults: dict) -> None:
    p = sub.add_parser("replay", help="the node's predictions from a recorded rosbag2 bag, offline",
                       description=REPLAY_HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("input", type=Path, nargs="+",
                   help="rosbag2 recording(s) with speed and torque: .mcap files, bag folders or .db3 files, "
                        "folders of them, globs")
    p.add_argument("-o", "--output", type=Path, required=True,
                   help="one input: PATH.mcap writes one MCAP file, any other path a new rosbag2 bag folder "
                        "(metadata.yaml beside <name>_0.mcap, as ros2 bag record -s mcap); several inputs or "
                        "--segments: a folder for the outputs and their summary table")
    p.add_argument("--segments", type=number(1, 1024, integer=True), default=None,
                   help="split one long recording into this many time segments replayed in parallel (Dask)")
    p.add_argument("--warmup", type=number(0.0, 60.0, unit="s"), default=None,
                   help="s of simulation before each segment (default: from the slowest damped mode, docs/replay.md)")
    add_cluster_options(p)
    p.add_argument("--rrd", type=Path, default=None, help="also a Rerun recording")
    p.add_argument("--overwrite", action="store_true",
                   help="replace existing recordings at -o and --rrd (a folder's MCAP files with several inputs "
                        "or --segments); without it they are refused")
    _add_recorded_inputs(p)
    _add_common(p, defaults)
    p.add_argument("--measured", default=None, metavar="TOPIC[:FIELD]",
                   help="measured vibration signal to compare with the twin, e.g. /rig/measured (field data: "
                        "a number or an array); residuals go to /gear_vibration/residual")
    for name in REPLAY_SETTINGS:  # the node's settings, with the node's ranges and defaults
        setting_option(p, name, defaults[name])
    # the measured signal's: None when not given (refused without --measured, see _measured_options)
    p.set_defaults(**{name: None for name in REPLAY_SETTINGS if name.startswith("measured_")})
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_replay)


def _add_bag(sub) -> None:
    p = sub.add_parser("bag", help="recordings: bag recover IN -o OUT rewrites a killed or damaged MCAP whole")
    bag = p.add_subparsers(dest="bag_command", required=True, parser_class=Parser)
    p = bag.add_parser("recover", help="rewrite a killed node's (or a damaged) MCAP with its summary and index, "
                                       "so that every standard reader reads all of it")
    p.add_argument("input", type=Path, help="the MCAP file to recover (not changed)")
    p.add_argument("-o", "--output", type=Path, required=True, help="the recovered MCAP")
    p.add_argument("--overwrite", action="store_true", help="replace an existing recording at -o")
    p.set_defaults(func=cmd_bag_recover)


def _add_modes_and_stiffness(sub, defaults: dict) -> None:
    p = sub.add_parser("modes", help="natural frequencies of the linearized system")
    _add_common(p, defaults)
    p.add_argument("--speed", type=SPEED, default=0.0, help="gear 1 speed for the gyroscopic terms, r/min")
    p.add_argument("--torque", type=TORQUE, default=0.0,
                   help="input torque T1 of the static equilibrium linearised at (its mean loaded mesh stiffness), "
                        "N m (default: 0, the unloaded mesh)")
    p.set_defaults(func=cmd_modes)

    p = sub.add_parser("stiffness", help="single pair and mesh stiffness; optional figure")
    _add_common(p, defaults)
    p.add_argument("--load", type=number(0.0, 1e8, unit="N", low_open=True), default=None,
                   help="mesh force for the load sharing with relief, N")
    p.add_argument("--samples", type=number(16, 1_000_000, integer=True), default=2000)
    p.add_argument("--plot", type=figure_path, default=None, help="figure file (.png, .pdf, .svg)")
    p.set_defaults(func=cmd_stiffness)


def _folds(text: str) -> int:
    """argparse type of ``--validate``: 0 (no cross-validation) or a number of folds >= 2."""
    folds = number(0, None, integer=True)(text)
    if folds == 1:
        raise argparse.ArgumentTypeError("1 is out of range: allowed 0 (none) or an integer >= 2 (folds)")
    return folds


def _add_calibrate(sub) -> None:
    p = sub.add_parser("calibrate", help="fit config parameters to rig measurements; calibrated YAML and report",
                       description=CALIBRATE_HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("measurements", type=Path, help="table (.csv or .parquet); with --bag: the table written")
    p.add_argument("--fit", action="append", default=[], metavar="PATH=LO:HI", help="a parameter and its bounds")
    p.add_argument("--config", type=Path, default=None, help="gear pair YAML to start from (default: config/gear_pair.yaml)")
    p.add_argument("--relief", default="none", help="relief design of rows without a relief column (default: none)")
    # default None: --extract-only refuses an -o given (calibrate fills in results/calibrated.yaml)
    p.add_argument("-o", "--output", type=Path, default=None, help="calibrated config YAML (default: "
                   "results/calibrated.yaml)")
    p.add_argument("--report", type=Path, default=None, help="report folder (default: <output>_report)")
    add_cluster_options(p)
    p.add_argument("--cache", type=Path, default=Path("results/cache"), help="per-point cache folder (resume)")
    p.add_argument("--max-iterations", type=number(1, None, integer=True), default=40,
                   help="residual evaluations of least_squares (max_nfev)")
    p.add_argument("--diff-step", type=number(0.0, 1.0, low_open=True, high_open=True), default=0.01,
                   help="finite-difference step in scaled coordinates")
    p.add_argument("--starts", type=number(0, None, integer=True), default=32,
                   help="Sobol points of the bounds screened for the start (0: none)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    from .study.calibrate import RESIDUALS

    p.add_argument("--residual", choices=RESIDUALS, default="log",
                   help="log: log(predicted/measured) (default; /(sigma/|measured|) with a <column>_sigma); "
                        "relative: (predicted-measured)/|measured|; absolute: /sigma or the column's rms")
    p.add_argument("--validate", type=_folds, default=0, metavar="K",
                   help="K-fold cross-validation after the fit (K >= the points: leave-one-out; default 0: none)")
    g = p.add_argument_group("from a recording (rosbag2 MCAP)")
    g.add_argument("--bag", type=Path, default=None, help="recording to extract the steady windows from")
    _add_recorded_inputs(g)
    g.add_argument("--measure", action="append", default=[], metavar="COLUMN=TOPIC[:FIELD][@STAT]",
                   help="measured signal -> sweep column; STAT mean|p2p|rms|order<k> (default from the column name "
                        "for arrays, mean for numbers)")
    g.add_argument("--sample-period", default=None, help="of array signals: seconds, or the message field holding it")
    # a band of half the value or more would take a whole run-up as one steady window
    g.add_argument("--steady-tolerance", type=number(0.0, 0.5, low_open=True, high_open=True), default=0.01,
                   help="relative speed/torque band of a window (0 < band < 0.5)")
    g.add_argument("--settle", type=number(0.0, unit="s"), default=0.5, help="s dropped at the start of each window")
    g.add_argument("--min-window", type=number(0.0, unit="s"), default=0.5, help="s of window left after --settle")
    g.add_argument("--extract-only", action="store_true", help="write the table from --bag and stop")
    _add_identify_options(p)
    p.set_defaults(func=cmd_calibrate)


def _add_identify_options(p) -> None:
    """``calibrate``'s options for identification from a slow roll and a run-up (study/identify.py)."""
    g = p.add_argument_group(
        "from a slow roll and a run-up (rosbag2 MCAP; MEASUREMENTS is then the folder the windows, "
        "order track and estimates are written to)")
    g.add_argument("--static-bag", type=Path, default=None, help="slow roll at a few steady torques")
    g.add_argument("--runup-bag", type=Path, default=None, help="run-up at one torque through the mesh resonance")
    g.add_argument("--measured-topic", default="/rig/measured", help="SampledSignal topic of the encoder TE")
    g.add_argument("--measured-gain", type=number(-1e12, 1e12), default=1.0,
                   help="signal x gain = TE in m (e.g. a housing accelerometer's calibrated transfer)")
    g.add_argument("--rounds", type=number(1, 20, integer=True), default=1,
                   help="times each stage is fitted in turn, the other's fields held")


def cmd_calibrate(args) -> int:
    from .study.calibrate import cmd_calibrate as calibrate

    return calibrate(args)


def _add_optimize_relief(sub) -> None:
    from .study.optimize_relief import add_parser

    add_parser(sub, MAX_SPEED_RPM, MAX_TORQUE_NM)


def build_parser() -> argparse.ArgumentParser:
    from .twin.settings import node_parameters

    defaults = node_parameters()
    parser = Parser(prog="gear-vibration", description="Spur gear pair vibration: model, studies, online twin.")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=Parser)
    # the ROS programs parse their own arguments (_dispatch)
    sub.add_parser("node", help="the ROS 2 digital twin node (takes --ros-args)", add_help=False)
    sub.add_parser("rig", help="a simulated test rig publishing speed and torque", add_help=False)
    sub.add_parser("demo", help="the main job: node against the simulated rig, MCAP and Rerun files", add_help=False)
    _add_simulate(sub, defaults)
    _add_sweep(sub)
    _add_report(sub)
    _add_detection_study(sub)
    _add_replay(sub, defaults)
    _add_bag(sub)
    _add_modes_and_stiffness(sub, defaults)
    _add_calibrate(sub)
    _add_optimize_relief(sub)
    return parser


def _dispatch(argv: list[str]) -> int:
    # ROS programs parse their own arguments (--ros-args ...)
    if argv and argv[0] == "node":
        from .ros.node import main as node_main

        return node_main(["gear-vibration-node"] + argv[1:])
    if argv and argv[0] == "rig":
        from .ros.rig import main as rig_main

        return rig_main(argv[1:])
    if argv and argv[0] == "demo":
        from .demo import main as demo_main

        return demo_main(argv[1:])
    parser = build_parser()
    args, extra = parser.parse_known_args(argv)
    if extra:  # said by the command's own parser ("gear-vibration sweep: ..."), not the top level's
        _command_parser(parser, args).error(f"unrecognized arguments: {' '.join(extra)}")
    return args.func(args)


def _command_parser(parser: argparse.ArgumentParser, args) -> argparse.ArgumentParser:
    """The (sub)parser of the command ``args`` ran (``bag recover``: the innermost)."""
    for name in ("command", "bag_command"):
        sub = next((a for a in parser._actions if isinstance(a, argparse._SubParsersAction)), None)
        if sub is None or getattr(args, name, None) not in sub.choices:
            break
        parser = sub.choices[getattr(args, name)]
    return parser


@contextlib.contextmanager
def _terminated_as_interrupted():
    """SIGTERM (a service manager, ``kill``, a parent stopping us) and SIGHUP (the terminal
    closed) raised as a Ctrl-C is: the run finalizes or removes its files and stops its
    children, then exits 130. Only in the main thread (where Python delivers signals); the ROS
    node installs its own handlers."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def terminated(signum, frame):
        raise KeyboardInterrupt(f"terminated ({signal.Signals(signum).name})")

    previous = {sig: signal.signal(sig, terminated) for sig in (signal.SIGTERM, signal.SIGHUP)}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def main(argv=None) -> int:
    """Run a command under the error contract; returns the exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    prog = "gear-vibration" + (f" {argv[0]}" if argv and not argv[0].startswith("-") else "")
    try:
        with _terminated_as_interrupted():
            code = _dispatch(argv)
        sys.stdout.flush()
        return code
    except SystemExit as exc:  # argparse: --help (0) or a refused argument (2, already said)
        return exc.code if isinstance(exc.code, int) else EXIT_USER
    except (UserError, NothingProduced, OutputError) as exc:
        print(f"{prog}: error: {' '.join(str(exc).strip().splitlines())}", file=sys.stderr)
        return EXIT_USER if isinstance(exc, UserError) else EXIT_NOTHING if isinstance(exc, NothingProduced) \
            else EXIT_OUTPUT
    except KeyboardInterrupt as exc:
        print(f"{prog}: interrupted{': ' + str(exc) if str(exc) else ''}", file=sys.stderr)
        return EXIT_INTERRUPTED
    except BrokenPipeError:
        # the reader went away (| head): no traceback; stdout must not be flushed again at exit
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return EXIT_BROKEN_PIPE


if __name__ == "__main__":
    sys.exit(main())
