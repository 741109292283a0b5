"""The main job: the twin node against a simulated rig run-up, writing MCAP and Rerun files.

Starts ``gear-vibration node`` and ``gear-vibration rig`` as separate processes on a private
DDS domain (loopback only), lets the rig ramp from 0 to 5000 r/min at 2500 N m, stops the
node with SIGINT so it closes its files, then reads the MCAP back and prints a summary.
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

from ..arguments import Parser, number
from ..config import load_config
from ..twin.settings import node_parameters
from ..units import RPM

ROOT = Path(__file__).resolve().parents[2]


def _spawn(args, env, log):
    return subprocess.Popen([sys.executable, "-m", "gear_vibration", *args], env=env, cwd=ROOT,
                            stdout=open(log, "w"), stderr=subprocess.STDOUT, start_new_session=True)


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
    from rclpy.serialization import deserialize_message

    from gear_vibration_msgs.msg import MeshPredictionBlock

    from ..io.bag import iter_raw, recorded_topics

    counts = {t.name: t.count for t in recorded_topics(path).values()}
    speed, p2p, mean = [], [], []
    for _, _, data in iter_raw(path, ["/gear_vibration/prediction"]):
        msg = deserialize_message(data, MeshPredictionBlock)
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


def main(argv=None) -> int:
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
    args = p.parse_args(argv)
    # Everything the node would refuse is refused here, before two processes are started.
    load_config().relief(args.relief)
    if args.out is not None and args.out.exists() and not args.out.is_dir():
        p.error(f"argument --out: {args.out} is a file: allowed a folder")

    out = args.out or ROOT / "results" / f"demo-{datetime.now():%Y%m%d-%H%M%S}"
    out.mkdir(parents=True, exist_ok=True)
    mcap, rrd = out / "twin.mcap", out / "twin.rrd"
    env = dict(os.environ, ROS_DOMAIN_ID=str(random.randint(100, 200)), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
               ROS_LOCALHOST_ONLY="1", PYTHONUNBUFFERED="1")
    print(f"starting the twin node (relief {args.relief}) ...", flush=True)
    interrupted = False
    node = _spawn(["node", "--ros-args", "-p", f"mcap_path:={mcap}", "-p", f"rrd_path:={rrd}",
                   "-p", f"relief:={args.relief}"], env, out / "node.log")
    try:
        if not wait_for_log(out / "node.log", "twin of", 120, node):
            print((out / "node.log").read_text(), file=sys.stderr)
            return 2 if node.poll() == 2 else 1  # the node refused its parameters
        time.sleep(1.0)
        total = args.ramp + args.hold
        print(f"rig: run-up 0 -> {args.speed:.0f} r/min in {args.ramp:.0f} s at {args.torque:.0f} N m, "
              f"then {args.hold:.0f} s hold", flush=True)
        rig = _spawn(["rig", "--profile", "runup", "--speed", str(args.speed), "--torque", str(args.torque),
                      "--ramp", str(args.ramp), "--duration", str(total)], env, out / "rig.log")
        t0 = time.time()
        while rig.poll() is None:
            time.sleep(1.0)
            print(f"\r  {time.time() - t0:5.1f} / {total:.0f} s", end="", flush=True)
        print()
        time.sleep(0.5)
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
    return 0 if rc == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
