"""Command line: ``gear-vibration node | rig | demo | replay | simulate | sweep | report | modes | stiffness``."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .config import ConfigError, load_config
from .units import RPM


def _add_common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", type=Path, default=None, help="gear pair YAML (default: config/gear_pair.yaml)")
    p.add_argument("--relief", default="none", help="relief design defined in the config (default: none)")


def _pair(args):
    from .model.gear_pair import GearPair

    return GearPair.from_config(load_config(args.config), args.relief)


def cmd_simulate(args) -> int:
    from .simulation.steady_state import simulate

    pair = _pair(args)
    result = simulate(pair, args.speed * RPM, args.torque, dt=args.dt * 1e-6 if args.dt else None)
    print(result.format_summary())
    if args.output:
        args.output.parent.mkdir(parents=True, exist_ok=True)
        result.save_csv(args.output)
        print(f"time histories: {args.output} ({result.time.size} samples)")
    return 0 if result.success else 3


def cmd_modes(args) -> int:
    from .model.modal import modal_analysis

    pair = _pair(args)
    modes = modal_analysis(pair, args.speed * RPM)
    print(f"linearized at mean mesh stiffness {modes.mesh_stiffness:.4g} N/m, {args.speed:.0f} r/min")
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
    angles, k_mesh = pair.mesh_stiffness_curve(samples=args.samples, periods=2.0, load=args.load)
    print(f"single pair stiffness over the path of contact: {pair.table.values[inside].min():.4g} .. "
          f"{pair.table.values[inside].max():.4g} N/m")
    print(f"mesh stiffness over two mesh periods ({'load ' + str(args.load) + ' N' if args.load else 'unloaded'}): "
          f"mean {np.mean(k_mesh):.4g} N/m, min {k_mesh.min():.4g}, max {k_mesh.max():.4g}")
    if args.plot:
        from .study.plots import plot_stiffness

        plot_stiffness(pair, args.plot, load=args.load)
        print(f"figure: {args.plot}")
    return 0


def cmd_sweep(args) -> int:
    from .study.sweep import run_sweep, speed_points, torque_points

    cfg = load_config(args.config)
    reliefs = args.reliefs or list(cfg.reliefs)
    for r in reliefs:
        cfg.relief(r)  # a clear error for an unknown design
    if args.kind == "speed":
        points = speed_points(reliefs, args.start, args.stop if args.stop is not None else 5000.0,
                              args.step or 50.0, args.torque if args.torque is not None else 2500.0)
        x, label = "speed_rpm", "gear 1 speed (r/min)"
    else:
        points = torque_points(reliefs, args.start, args.stop if args.stop is not None else 5000.0,
                               args.step or 100.0, args.speed if args.speed is not None else 2500.0)
        x, label = "torque_nm", "input torque (N m)"
    table = run_sweep(cfg, points, scheduler=args.scheduler, cache_dir=args.cache, workers=args.workers)
    out = args.output or Path(f"results/sweep_{args.kind}.csv")
    out.parent.mkdir(parents=True, exist_ok=True)
    if out.suffix == ".parquet":
        table.to_parquet(out, index=False)
    else:
        table.to_csv(out, index=False)
    print(f"{len(table)} points -> {out}; not settled: {int((~table['steady'].astype(bool)).sum())}")
    if args.plot:
        from .study.plots import plot_sweep

        plot_sweep(table, x, args.plot, f"Peak-to-peak mesh force ({args.kind} sweep)", label)
        print(f"figure: {args.plot}")
    return 0


def cmd_report(args) -> int:
    from .study.report import run_report

    cfg = load_config(args.config)
    findings = run_report(cfg, args.output, speed_step=args.speed_step, torque_step=args.torque_step,
                          scheduler=args.scheduler, workers=args.workers)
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
    from .io.bag import BagError
    from .ros.replay import Source, replay

    try:
        report = replay(args.input, args.output, speed=Source.parse(args.speed), torque=Source.parse(args.torque),
                        speed_unit=args.speed_unit, torque_unit=args.torque_unit, rrd_path=args.rrd,
                        config_path=args.config, relief=args.relief, block_rate=args.block_rate,
                        output_rate=args.output_rate, max_gap=args.max_gap, gap=args.gap,
                        max_speed_rpm=args.max_speed, max_torque=args.max_torque, progress=not args.quiet)
    except (BagError, ValueError, FileNotFoundError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(report.format())
    return 0


REPLAY_HELP = """Recorded timeline: the messages' log (receive) time. Out-of-order samples are put in
time order; a second sample on a topic at the same log time replaces the first; a gap of
more than --max-gap seconds without input is held over (--gap hold, like the live node) or
restarts the twin at the next input (--gap restart). All are counted in the summary.
Values are taken through the node's input gate (NaN, inf, negative, out of range: rejected)."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="gear-vibration", description="Spur gear pair vibration: model, studies, online twin.")
    sub = parser.add_subparsers(dest="command", required=True)

    sub.add_parser("node", help="the ROS 2 digital twin node (takes --ros-args)", add_help=False)
    sub.add_parser("rig", help="a simulated test rig publishing speed and torque", add_help=False)
    sub.add_parser("demo", help="the main job: node against the simulated rig, MCAP and Rerun files", add_help=False)

    p = sub.add_parser("simulate", help="one operating point to steady state; prints the summary")
    _add_common(p)
    p.add_argument("--speed", type=float, required=True, help="gear 1 (input) speed, r/min")
    p.add_argument("--torque", type=float, required=True, help="input torque T1, N m")
    p.add_argument("--dt", type=float, default=None, help="RK4 step in microseconds (default: from the config)")
    p.add_argument("-o", "--output", type=Path, default=None, help="CSV file for the time histories")
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser("sweep", help="speed or torque sweep over relief designs (Dask; cached)")
    p.add_argument("kind", choices=["speed", "torque"])
    p.add_argument("--config", type=Path, default=None)
    p.add_argument("--reliefs", nargs="+", default=None, help="designs (default: all in the config)")
    p.add_argument("--start", type=float, default=0.0, help="first speed (r/min) or torque (N m)")
    p.add_argument("--stop", type=float, default=None, help="last speed (default 5000 r/min) or torque (5000 N m)")
    p.add_argument("--step", type=float, default=None, help="step (default 50 r/min or 100 N m)")
    p.add_argument("--torque", type=float, default=None, help="torque of a speed sweep, N m (default 2500)")
    p.add_argument("--speed", type=float, default=None, help="speed of a torque sweep, r/min (default 2500)")
    p.add_argument("--scheduler", default=None, help="Dask scheduler address, e.g. tcp://host:8786 (default: local cores)")
    p.add_argument("--workers", type=int, default=None, help="local worker processes (default: one per core)")
    p.add_argument("--cache", type=Path, default=Path("results/cache"), help="per-point cache folder (resume)")
    p.add_argument("-o", "--output", type=Path, default=None, help="table, .csv or .parquet")
    p.add_argument("--plot", type=Path, default=None, help="PNG of peak-to-peak force")
    p.set_defaults(func=cmd_sweep)

    p = sub.add_parser("report", help="the whole study of MODEL.md §6 into a folder with an index page")
    p.add_argument("--config", type=Path, default=None)
    p.add_argument("-o", "--output", type=Path, default=Path("results/report"))
    p.add_argument("--speed-step", type=float, default=50.0, help="r/min")
    p.add_argument("--torque-step", type=float, default=100.0, help="N m")
    p.add_argument("--scheduler", default=None, help="Dask scheduler address (default: local cores)")
    p.add_argument("--workers", type=int, default=None)
    p.set_defaults(func=cmd_report)

    p = sub.add_parser("replay", help="the node's predictions from a recorded rosbag2 MCAP, offline",
                       description=REPLAY_HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("input", type=Path, help="rosbag2 .mcap with speed and torque")
    p.add_argument("-o", "--output", type=Path, required=True, help="output .mcap (rosbag2 structure)")
    p.add_argument("--rrd", type=Path, default=None, help="also a Rerun recording")
    p.add_argument("--speed", default="/rig/speed",
                   help="TOPIC[:FIELD] of gear 1 speed, e.g. /rig/speed (field data) or /joint_states:velocity[0]")
    p.add_argument("--torque", default="/rig/torque", help="TOPIC[:FIELD] of input torque, e.g. /joint_states:effort[0]")
    p.add_argument("--speed-unit", default="rpm", choices=["rpm", "rad/s"])
    p.add_argument("--torque-unit", default="N*m", choices=["N*m", "kN*m"])
    p.add_argument("--config", type=Path, default=None)
    p.add_argument("--relief", default="short")
    p.add_argument("--block-rate", type=float, default=40.0, help="blocks per second, Hz (as the node)")
    p.add_argument("--output-rate", type=float, default=10000.0, help="samples per second, Hz (as the node)")
    p.add_argument("--max-speed", type=float, default=6000.0, help="r/min; above: rejected")
    p.add_argument("--max-torque", type=float, default=10000.0, help="N m; above: rejected")
    p.add_argument("--max-gap", type=float, default=0.5, help="s without input that counts as a gap")
    p.add_argument("--gap", choices=["hold", "restart"], default="hold")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_replay)

    p = sub.add_parser("modes", help="natural frequencies of the linearized system")
    _add_common(p)
    p.add_argument("--speed", type=float, default=0.0, help="gear 1 speed for the gyroscopic terms, r/min")
    p.set_defaults(func=cmd_modes)

    p = sub.add_parser("stiffness", help="single pair and mesh stiffness; optional figure")
    _add_common(p)
    p.add_argument("--load", type=float, default=None, help="mesh force for the load sharing with relief, N")
    p.add_argument("--samples", type=int, default=2000)
    p.add_argument("--plot", type=Path, default=None, help="PNG file")
    p.set_defaults(func=cmd_stiffness)
    from .study.calibrate import add_parser as add_calibrate
    add_calibrate(sub)
    return parser


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    # ROS programs parse their own arguments (--ros-args ...)
    if argv and argv[0] == "node":
        from .ros.node import main as node_main

        return node_main(["gear-vibration-node"] + argv[1:])
    if argv and argv[0] == "rig":
        from .ros.rig import main as rig_main

        return rig_main(argv[1:])
    if argv and argv[0] == "demo":
        from .ros.demo import main as demo_main

        return demo_main(argv[1:])
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
