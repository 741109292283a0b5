"""The main job: the twin node against a simulated rig run-up, writing MCAP and Rerun files.

A launcher that talks no ROS itself: starts ``gear-vibration node`` and ``gear-vibration rig``
as separate processes on a private DDS domain (loopback only), lets the rig ramp from 0 to
5000 r/min at 2500 N m, stops the node with SIGINT so it closes its files, then reads the MCAP
back (decoded from its own schemas) and prints a summary.

With ``--measured`` the rig also publishes a truth sensor (its DTE, 2 % noise by default),
optionally with a seeded soft tooth (``--fault-tooth 0:0.6 --fault-from 4 --fault-until 8``),
speed and torque come stamped (sensor_msgs/JointState), and the node compares the measured
signal with its prediction: the residual of every window is printed, and ``--figure`` draws
measured vs predicted order amplitudes (docs/residuals.md).
"""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import time
from datetime import datetime
from pathlib import Path

import numpy as np

from .arguments import Parser, figure_path, number
from .config import load_config
from .errors import UserError
from .io.paths import check_distinct, check_writable, write_whole
from .twin.ensemble import member_configs
from .twin.settings import SETTINGS, node_parameters
from .units import RPM

# s the node may lag with --measured (two real-time kernels on one host) before it skips ahead;
# the demo waits as long after the rig stops
LATE_NODE_LAG = 10.0


def _spawn(args, env, log):
    """A node or rig process in a session of its own (a Ctrl-C in the terminal reaches the demo,
    which stops it in order), stopped like a Ctrl-C when the demo dies, even by SIGKILL."""
    return subprocess.Popen([sys.executable, "-m", "gear_vibration", *args], env=env, stdout=open(log, "w"),
                            stderr=subprocess.STDOUT, start_new_session=True, preexec_fn=_die_with_parent(os.getpid()))


def _die_with_parent(parent: int):
    """The child's side of :func:`_spawn`: Linux's parent-death signal, SIGINT, so that a node
    whose demo is killed finalizes its files and stops instead of recording on for ever."""
    def arm() -> None:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGINT)  # 1: PR_SET_PDEATHSIG
        if os.getppid() != parent:  # the demo died before the signal was armed
            os.kill(os.getpid(), signal.SIGINT)
    return arm


def wait_for_log(path: Path, text: str, timeout: float, process=None) -> bool:
    """Wait until a process's log holds ``text`` (e.g. the node's start-up line); False at the
    timeout, or at once when ``process`` (a Popen) has ended without writing it."""
    end = time.time() + timeout
    while time.time() < end:
        if path.exists() and text in path.read_text():
            return True
        if process is not None and process.poll() is not None:
            return path.exists() and text in path.read_text()
        time.sleep(0.1)
    return False


def summarize_mcap(path: Path, bins_rpm: float = 500.0) -> str:
    """Peak-to-peak mesh force per speed band, read back from the twin's MCAP."""
    from .io.bag import iter_decoded, recorded_topics

    counts = {t.name: t.count for t in recorded_topics(path).values()}
    speed, p2p, mean = [], [], []
    for _, _, msg, _ in iter_decoded(path, ["/gear_vibration/prediction"]):
        speed.append(msg.input_speed / RPM)
        p2p.append(np.ptp(msg.mesh_force))
        mean.append(np.mean(msg.mesh_force))
    speed, p2p, mean = map(np.asarray, (speed, p2p, mean))
    lines = ["messages: " + ", ".join(f"{t} {c}" for t, c in sorted(counts.items()))]
    lines.append(f"{'speed band (r/min)':>20}  {'mean force (kN)':>15}  {'max p2p in a block (kN)':>24}")
    for lo in np.arange(0, max(speed.max(), 1) + bins_rpm, bins_rpm):
        sel = (speed >= lo) & (speed < lo + bins_rpm)
        if sel.any():
            lines.append(f"{lo:>9.0f} - {lo + bins_rpm:<8.0f}  {mean[sel].mean() / 1e3:>15.2f}  {p2p[sel].max() / 1e3:>24.2f}")
    return "\n".join(lines)


def build_parser() -> Parser:
    params = node_parameters()
    p = Parser(prog="gear-vibration demo", description=__doc__.splitlines()[0])
    p.add_argument("--speed", type=number(0.0, params["max_speed"], low_open=True, unit="r/min"), default=5000.0,
                   help="final rig speed, r/min (at most the node's max_speed)")
    p.add_argument("--torque", type=number(0.0, params["max_torque"], unit="N m"), default=2500.0,
                   help="rig torque, N m (at most the node's max_torque)")
    p.add_argument("--ramp", type=number(0.0, 3600.0, unit="s"), default=30.0, help="run-up time, s")
    p.add_argument("--hold", type=number(0.0, 3600.0, unit="s"), default=5.0, help="time at the final speed, s")
    p.add_argument("--relief", default=params["relief"], help="relief design (default from config/node.yaml)")
    p.add_argument("--out", type=Path, default=None, help="output folder (default results/demo-<time>)")
    p.add_argument("--start", type=number(0.0, params["max_speed"], unit="r/min"), default=0.0,
                   help="rig speed at the start, r/min")
    p.add_argument("--overwrite", action="store_true",
                   help="replace the twin.mcap and twin.rrd of an earlier demo in --out (default: refused)")
    p.add_argument("--config", type=Path, default=None, help="gear pair YAML of the twin and the truth")
    p.add_argument("--ensemble", type=number(1, SETTINGS["ensemble"].high, integer=True), default=1,
                   help="members of the node's ensemble twin (1: the nominal alone); more need an uncertainty: "
                        "section in --config (docs/ensemble.md)")
    m = p.add_argument_group("measured signal")
    m.add_argument("--measured", action="store_true", help="the rig publishes a truth sensor; the node compares")
    m.add_argument("--fault-tooth", action="append", default=[], metavar="TOOTH:FACTOR", help="e.g. 0:0.6")
    m.add_argument("--fault-from", type=float, default=0.0, help="s")
    m.add_argument("--fault-until", type=float, default=float("inf"), help="s")
    # the truth sensor's range (twin/truth.py): the rig would refuse anything else, in its log only
    m.add_argument("--measured-noise", type=number(0.0, 1.0), default=None,
                   help="relative sensor noise, 0 .. 1 (default 0.02)")
    m.add_argument("--figure", type=figure_path, default=None,
                   help="figure of measured vs predicted order amplitudes (.png, .pdf, .svg)")
    return p


def main(argv=None) -> int:
    p = build_parser()
    args = p.parse_args(argv)
    # Everything the node or the rig would refuse is refused here, before two processes are started.
    cfg = load_config(args.config)
    cfg.relief(args.relief)  # the twin's and the truth's configuration
    if args.ensemble > 1 and cfg.uncertainty is None:
        raise UserError(f"--ensemble {args.ensemble}: {args.config or 'the default configuration'} has no "
                        "uncertainty: section to draw members from; allowed --ensemble 1, or a --config with one "
                        "(docs/ensemble.md)")
    if args.ensemble > 1:  # what the node would refuse of the section, refused before it starts
        member_configs(cfg, 2)
    _refuse_measured_options_without_measured(args)
    if args.ramp + args.hold <= 0.0:  # the rig would refuse a run of no duration, after the node started
        raise UserError(f"--ramp {args.ramp:g} --hold {args.hold:g}: the rig runs --ramp + --hold s; allowed a total "
                        "> 0 s")
    # results/ of the working directory (the checkout for README's command; never the package)
    out = (args.out or Path("results") / f"demo-{datetime.now():%Y%m%d-%H%M%S}").resolve()
    check_writable(out, "--out", folder=True)  # a file, a read-only folder: one line, before any process
    mcap, rrd = out / "twin.mcap", out / "twin.rrd"
    if args.figure:
        check_distinct({"--config": args.config}, {"--figure": args.figure, "the demo's MCAP": mcap,
                                                   "the demo's Rerun recording": rrd})
        check_writable(args.figure, "--figure")
    for earlier in (mcap, rrd):
        if earlier.exists() and not args.overwrite:
            raise UserError(f"--out {out}: holds {earlier.name} of an earlier demo; allowed a new folder, or "
                            "--overwrite to replace it")
    out.mkdir(exist_ok=True)
    env = dict(os.environ, ROS_DOMAIN_ID=str(random.randint(100, 200)), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
               ROS_LOCALHOST_ONLY="1", PYTHONUNBUFFERED="1")
    print(f"starting the twin node (relief {args.relief}) ...", flush=True)
    interrupted = False
    node_args = ["node", "--ros-args", "-p", f"mcap_path:={mcap}", "-p", f"rrd_path:={rrd}",
                 "-p", f"relief:={args.relief}", "-p", f"overwrite:={str(args.overwrite).lower()}"]
    rig_extra = []
    if args.config:
        node_args += ["-p", f"config_file:={args.config.resolve()}"]
    if args.ensemble > 1:
        node_args += ["-p", f"ensemble:={args.ensemble}"]
    if args.measured:
        node_args += ["-p", "measured_topic:=/rig/measured", "-p", "input_type:=joint_state", "-p", "speed_unit:=rad/s",
                      "-p", f"max_lag:={LATE_NODE_LAG}"]
        noise = args.measured_noise if args.measured_noise is not None else 0.02
        rig_extra = ["--joint-state", "--measured", "--measured-noise", str(noise),
                     "--fault-from", str(args.fault_from), "--fault-until", str(args.fault_until)]
        rig_extra += [a for f in args.fault_tooth for a in ("--fault-tooth", f)]
        if args.config:
            rig_extra += ["--truth-config", str(args.config.resolve())]
    node = _spawn(node_args, env, out / "node.log")
    try:
        if not wait_for_log(out / "node.log", "twin of", 120, node):
            print((out / "node.log").read_text(), file=sys.stderr)
            return 2 if node.poll() == 2 else 1  # the node refused its parameters
        time.sleep(1.0)
        total = args.ramp + args.hold
        print(f"rig: run-up {args.start:.0f} -> {args.speed:.0f} r/min in {args.ramp:.0f} s at {args.torque:.0f} N m, "
              f"then {args.hold:.0f} s hold", flush=True)
        rig = _spawn(["rig", "--profile", "runup", "--start", str(args.start), "--speed", str(args.speed),
                      "--torque", str(args.torque), "--ramp", str(args.ramp), "--duration", str(total), *rig_extra],
                     env, out / "rig.log")
        t0 = time.time()
        while rig.poll() is None:
            time.sleep(1.0)
            print(f"\r  {time.time() - t0:5.1f} / {total:.0f} s", end="", flush=True)
        print()
        if rig.returncode != 0:  # it refused or failed: its reason, not an empty recording's
            raise UserError(f"the rig stopped (exit {rig.returncode}): {_last_line(out / 'rig.log')}")
        time.sleep(0.5)
        if args.measured:  # a busy machine makes the node late: it catches up within max_lag
            time.sleep(LATE_NODE_LAG)
    except KeyboardInterrupt:
        interrupted = True  # stop the node (it finalizes its files), then exit 130
    finally:
        if node.poll() is None:
            node.send_signal(signal.SIGINT)
        rc = node.wait(timeout=30)
        if "rig" in locals() and rig.poll() is None:
            rig.send_signal(signal.SIGTERM)
            rig.wait(timeout=30)
    if interrupted:
        raise KeyboardInterrupt(f"the node was stopped and its files finalized in {out}")
    closing = [line for line in (out / "node.log").read_text().splitlines() if "closed:" in line]
    print(closing[-1] if closing else "the node did not report its close")
    print(f"node exit code {rc}")
    print(f"MCAP (ros2 bag info / Foxglove): {mcap}")
    print(f"Rerun recording (rerun {rrd}): {rrd}")
    print(summarize_mcap(mcap))
    if args.measured:
        t0 = float((out / "rig.log").read_text().split("first sample at ")[1].split()[0])
        windows = read_residuals(mcap, t0)
        print(format_residuals(windows))
        if args.figure and windows:
            _plot_residuals(windows, args)
    return 0 if rc == 0 else 1


def _refuse_measured_options_without_measured(args) -> None:
    """The measured signal's options mean nothing without --measured: refused, not ignored."""
    given = [(name, value) for name, value in (("--measured-noise", args.measured_noise),
                                                ("--figure", args.figure))
             if value is not None] + [("--fault-tooth", f) for f in args.fault_tooth]
    if given and not args.measured:
        name, value = given[0]
        raise UserError(f"{name} {value}: an option of the measured signal; allowed only with --measured")


def _last_line(log: Path) -> str:
    lines = [line for line in log.read_text(errors="replace").splitlines() if line.strip()] if log.exists() else []
    return lines[-1].strip() if lines else "no output"


def _plot_residuals(windows: list[dict], args) -> None:
    """Measured vs predicted order amplitudes of the valid windows, the last healthy one and
    (with a seeded fault) one in the middle of the fault marked."""
    from .study.plots import plot_residual_orders

    params = node_parameters()
    valid = [i for i, w in enumerate(windows) if w["valid"]]
    healthy = [i for i in valid if windows[i]["time"] < args.fault_from] or valid[:1]
    faulty = [i for i in valid if args.fault_from + 1.0 < windows[i]["time"] < args.fault_until]
    marks = [healthy[-1]] + ([faulty[len(faulty) // 2]] if faulty and args.fault_tooth else [])
    shown = [windows[i] for i in valid]
    index = {i: k for k, i in enumerate(valid)}
    write_whole(args.figure, lambda path: plot_residual_orders(shown, path, params["residual_warn"],
                                                               params["residual_error"], marks=[index[i] for i in marks]))
    print(f"figure: {args.figure}")


def read_residuals(mcap: Path, t0: float = 0.0) -> list[dict]:
    """The node's residual windows from its MCAP (time from ``t0`` s, epoch), in time order."""
    from .io.bag import iter_decoded

    out = []
    for _, _, m, _ in iter_decoded(mcap, ["/gear_vibration/residual"]):
        out.append({"time": m.header.stamp.sec + m.header.stamp.nanosec * 1e-9 - t0, "valid": m.valid,
                    "speed": m.speed, "orders": list(m.orders), "measured": list(m.measured_amplitude),
                    "predicted": list(m.predicted_amplitude), "residual": m.residual,
                    "mesh_residual": m.mesh_residual, "sideband_residual": m.sideband_residual,
                    "coherence": m.coherence_mean, "level": int(m.level), "unit": m.unit})
    return sorted(out, key=lambda w: w["time"])


def format_residuals(windows: list[dict]) -> str:
    lines = [f"{'t (s)':>7} {'r/min':>7} {'residual':>9} {'mesh':>7} {'sidebands':>9} {'coherence':>9}  level"]
    for w in windows:
        if w["valid"]:
            lines.append(f"{w['time']:7.2f} {w['speed'] / RPM:7.0f} {w['residual']:9.4f} {w['mesh_residual']:7.4f} "
                         f"{w['sideband_residual']:9.4f} {w['coherence']:9.3f}  {('OK', 'WARN', 'ERROR')[w['level']]}")
    valid = [w for w in windows if w["valid"]]
    if valid:
        lines.append(f"residual windows: {len(valid)}, max residual {max(w['residual'] for w in valid):.4f}, "
                     f"WARN or above in {sum(w['level'] > 0 for w in valid)}")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
