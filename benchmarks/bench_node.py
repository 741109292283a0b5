"""Node benchmark over real DDS: sustained real-time factor, input-to-prediction latency, CPU.

Run: ``tools/run python benchmarks/bench_node.py [--seconds 60]``. Starts the node as its own
process (MCAP and Rerun logging on, as in the main job), publishes 5000 r/min and 2500 N m
from this process at 200 Hz, each torque sample carrying a unique marker (2500 + k * 1e-6 N m),
and measures, from one run:

* the node's real-time factor (simulated s per s of kernel work) and its overrun count, against
  the same twin stand-alone: the same pair, blocks and output rate stepped by an
  :class:`~gear_vibration.twin.twin.OnlineTwin` in a child process with nothing else to do,
  timed just before the node starts and again just after it stops (the machine's speed
  drifts; the two stand-alone figures bracket the node's);
* latency from publishing an input to receiving the first prediction block whose
  ``input_torque`` is that input's marker (median and 99th percentile);
* the same twin stand-alone but paced as the node's is, one block due every block duration of
  wall time and asleep in between: a core that idles between blocks runs the kernel slower
  (measured here: some 9 % more CPU per block than back to back), so this separates what
  real-time pacing costs from what the node costs;
* the node process's CPU use (share of one core), from psutil;
* where the node's twin thread spends a block (its /diagnostics): the kernel's wall and CPU
  time, the Python around the kernel call, the recording (messages, MCAP, Rerun).

``--profile OUT.txt`` also samples the node's threads with py-spy (native frames, idle too)
while it is measured, as collapsed stacks; sampling pauses the process, so that run's
figures are not the node's own.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import psutil

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "test"))
from rosgraph import listener, new_domain, start, wait_for_log  # noqa: E402


SPEED_RPM, TORQUE, RELIEF = 5000.0, 2500.0, "long"


def _standalone_child(seconds: float, paced: bool) -> None:
    """In the child: step the node's twin (its default settings) at the benchmark's speed and
    torque for ``seconds`` of wall time, back to back or ``paced`` as the node is (one block due
    every block duration of wall time, the thread asleep in between); print its figures."""
    import time as clock

    from gear_vibration.model.gear_pair import GearPair
    from gear_vibration.twin.settings import TwinSettings
    from gear_vibration.twin.twin import build_twin
    from gear_vibration.units import RPM

    twin, _ = build_twin(GearPair.from_config(relief=RELIEF), TwinSettings.defaults(relief=RELIEF))
    twin.start(SPEED_RPM * RPM, TORQUE)
    twin.advance(twin.speed, twin.torque)
    twin.simulated = twin.compute_time = twin.compute_cpu = 0.0
    t0, blocks = clock.perf_counter(), 0
    while clock.perf_counter() - t0 < seconds:
        twin.advance(twin.speed, twin.torque)
        blocks += 1
        if paced:
            clock.sleep(max(0.0, t0 + blocks * twin.block_duration - clock.perf_counter()))
    print(json.dumps({"rtf": twin.real_time_factor, "kernel_ms": twin.compute_time / blocks * 1e3,
                      "kernel_cpu_ms": twin.compute_cpu / blocks * 1e3}))


def standalone_twin(seconds: float, paced: bool = False) -> dict:
    """The node's twin stepped alone in a child process (back to back, or ``paced`` at the
    node's block rate): its real-time factor ``rtf`` (simulated s per s of kernel work, counted
    as the node counts it: OnlineTwin.real_time_factor) and the kernel's wall and CPU time per
    block (ms)."""
    run = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--standalone-child", str(seconds),
                          str(int(paced))], capture_output=True, text=True, env=dict(os.environ),
                         cwd=Path(__file__).resolve().parents[1])
    if run.returncode:
        raise SystemExit(f"stand-alone twin failed:\n{run.stderr[-2000:]}")
    return json.loads(run.stdout.strip().splitlines()[-1])


def profiler(pid: int, seconds: float, out: str) -> subprocess.Popen:
    """py-spy sampling the node's threads (native frames too, idle ones counted) for ``seconds``."""
    spy = shutil.which("py-spy") or str(Path(sys.executable).with_name("py-spy"))
    if not Path(spy).exists():
        raise SystemExit("--profile needs py-spy: pip install py-spy")
    return subprocess.Popen([spy, "record", "--pid", str(pid), "--native", "--threads", "--idle", "--rate", "200",
                             "--duration", str(int(seconds)), "--format", "raw", "--output", out],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


# py-spy names a thread by its Python name; the unnamed ones are native (DDS, Rerun's SDK)
ROLES = {"gear_vibration_twin": "twin thread", "MainThread": "main (executor)", "rerun_sender": "Rerun sender",
         "rerun_file": "Rerun file copy"}
IDLE = ("clock_nanosleep", "epoll_wait", "splice", "WaitSet", "Condition.wait", "Queue.get")


def _activity(frames: list[str]) -> str:
    """What one sample of a thread was doing, from its frames (outermost first; Python ones
    are ``name (file.py:line)``, native ones ``symbol (library)`` or an address)."""
    if any(f.startswith("PyThread_acquire_lock_timed") for f in frames):  # a Python lock's own wait
        return "idle" if any(f.startswith(("Condition.wait", "Queue.get")) for f in frames) else "lock wait"
    waits = [i for i, f in enumerate(frames) if f.startswith(("pthread_cond", "sem_"))]
    if waits and waits[0] > 0:
        before = frames[waits[0] - 1]
        # CPython's take_gil waits on a condition variable, called straight from Python code,
        # from a compiled function returning (numba: an address under Stepper.step), or from
        # native code that needs Python objects (pyarrow freeing a NumPy buffer, rclpy's
        # message conversion)
        if (".py:" in before or before.startswith(("lock_PyThread_acquire_lock", "arrow::py"))
                or any(k in before for k in ("NumPyBuffer", "convert_to_py", "convert_from_py"))
                or (before.startswith("0x") and waits[0] > 1 and frames[waits[0] - 2].startswith("Stepper.step"))):
            return "GIL wait"
        return "idle"
    if any(k in f for f in frames[-3:] for k in IDLE):
        return "idle"
    if any(f.startswith("Stepper.step") for f in frames) and frames[-1].startswith("0x"):
        return "kernel"
    return "Python and native"


def profile_breakdown(path: str) -> dict:
    """Shares of py-spy's samples (collapsed stacks, one line each: the thread, its frames and
    a count) per thread, by what it was doing (:func:`_activity`): in the kernel, waiting for
    the GIL, waiting for a lock, idle (asleep, waiting for DDS, a queue or the disk), or
    running Python and native code."""
    table: dict = {}
    for line in Path(path).read_text().splitlines():
        stack, count = line.rsplit(" ", 1)
        thread, *frames = stack.split(";")
        row = table.setdefault(ROLES.get(thread.partition(": ")[2], "native threads"), {})
        what = _activity(frames)
        row[what] = row.get(what, 0) + int(count)
    return table


def print_profile(path: str) -> None:
    for role, row in profile_breakdown(path).items():
        total = sum(row.values())
        shares = ", ".join(f"{k} {v / total:.0%}" for k, v in sorted(row.items(), key=lambda kv: -kv[1]))
        print(f"  profile, {role:15s}: {shares} ({total} samples)")


def main() -> None:
    if sys.argv[1:2] == ["--standalone-child"]:
        _standalone_child(float(sys.argv[2]), sys.argv[3] == "1")
        return
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--rate", type=float, default=200.0)
    ap.add_argument("--profile", metavar="OUT.txt",
                    help="record the node's threads with py-spy (native frames, idle too) while it is measured, "
                         "as collapsed stacks (pip install py-spy)")
    args = ap.parse_args()
    from std_msgs.msg import Float64

    alone_before = standalone_twin(10.0)
    paced_before = standalone_twin(10.0, paced=True)
    tmp = Path(tempfile.mkdtemp(prefix="bench_node_"))
    domain = new_domain()
    with listener(domain) as ls:
        node = start(["node", "--ros-args", "-p", f"mcap_path:={tmp / 'b.mcap'}", "-p", f"rrd_path:={tmp / 'b.rrd'}",
                      "-p", f"relief:={RELIEF}"], domain, tmp / "node.log")
        assert wait_for_log(tmp / "node.log", "twin of", 120), (tmp / "node.log").read_text()
        proc = psutil.Process(node.pid)
        speed_pub, torque_pub = ls.publisher(Float64, "/rig/speed"), ls.publisher(Float64, "/rig/torque")
        sent = {}
        # warm-up: discovery and the twin's start
        t_end = time.time() + 3.0
        while time.time() < t_end:
            speed_pub.publish(Float64(data=SPEED_RPM))
            torque_pub.publish(Float64(data=TORQUE))
            time.sleep(1 / args.rate)
        spy = profiler(node.pid, args.seconds, args.profile) if args.profile else None
        cpu0, wall0 = proc.cpu_times(), time.time()
        n_blocks0 = len(ls.blocks)
        k = 0
        t0 = time.time()
        while time.time() - t0 < args.seconds:
            k += 1
            marker = TORQUE + k * 1e-6
            speed_pub.publish(Float64(data=SPEED_RPM))
            sent[round(marker, 9)] = time.time()
            torque_pub.publish(Float64(data=marker))
            time.sleep(max(0.0, t0 + k / args.rate - time.time()))
        cpu1, wall1 = proc.cpu_times(), time.time()
        if spy is not None:
            spy.wait(timeout=60)
        time.sleep(1.0)
        diag = ls.last_diagnostic()
        summaries = list(ls.summaries)
        blocks = list(ls.blocks[n_blocks0:])
        received = list(ls.received_at[n_blocks0:])
        node.send_signal(signal.SIGINT)
        node.wait(timeout=30)
    paced_after = standalone_twin(10.0, paced=True)
    alone_after = standalone_twin(10.0)
    report(args, blocks, received, sent, summaries, diag, alone_before, alone_after, (cpu0, cpu1, wall0, wall1),
           (paced_before, paced_after))
    if args.profile:
        print_profile(args.profile)


def report(args, blocks, received, sent, summaries, diag, before, after, usage, paced) -> None:
    """Print the figures of one run (see the module's docstring)."""
    cpu0, cpu1, wall0, wall1 = usage
    alone_before, alone_after = before["rtf"], after["rtf"]

    first_use = {}
    for b, t in zip(blocks, received):
        key = round(b.input_torque, 9)
        if key in sent and key not in first_use:
            first_use[key] = t - sent[key]
    lat = np.array(list(first_use.values()))
    cpu = ((cpu1.user + cpu1.system) - (cpu0.user + cpu0.system)) / (wall1 - wall0)
    sim = sum(len(b.mesh_force) * b.sample_period for b in blocks)
    print(f"node at {SPEED_RPM:.0f} r/min, {TORQUE:.0f} N m, relief {RELIEF}, {args.seconds:.0f} s, MCAP + Rerun on, this 2-core machine")
    print(f"  blocks received        : {len(blocks)} ({sim:.1f} s simulated in {wall1 - wall0 + 1:.1f} s wall)")
    node_rtf = summaries[-1].real_time_factor
    alone = 0.5 * (alone_before + alone_after)
    print(f"  real-time factor       : {node_rtf:.2f} (simulated s per s of kernel work)")
    print(f"  stand-alone twin       : {alone_before:.2f} before, {alone_after:.2f} after the node (same blocks, "
          f"nothing else running in its process)")
    print(f"  node / stand-alone     : {node_rtf / alone:.3f} (range {node_rtf / max(alone_before, alone_after):.3f}"
          f"-{node_rtf / min(alone_before, alone_after):.3f})")
    print(f"  overruns               : {diag.get('overruns')} (skipped {diag.get('skipped_s')} s)")
    print(f"  inputs used / sent     : {len(first_use)} / {len(sent)} (held inputs: one block uses the latest)")
    print(f"  latency input -> block : median {np.median(lat) * 1e3:.1f} ms, p99 {np.percentile(lat, 99) * 1e3:.1f} ms")
    print(f"  node CPU               : {cpu * 100:.0f} % of one core")
    print("  twin thread, per block : kernel {} ms wall ({} ms CPU), Python around it {} ms, recording {} ms".format(
        *(diag.get(k, "?") for k in ("kernel_ms_per_block", "kernel_cpu_ms_per_block", "python_ms_per_block",
                                     "record_ms_per_block"))))
    for name, (a, b) in (("stand-alone", (before, after)), ("paced alone", paced)):
        print(f"  {name}, per block : kernel {0.5 * (a['kernel_ms'] + b['kernel_ms']):.3f} ms wall "
              f"({0.5 * (a['kernel_cpu_ms'] + b['kernel_cpu_ms']):.3f} ms CPU)")
    paced_rtf = 0.5 * (paced[0]["rtf"] + paced[1]["rtf"])
    print(f"  node / paced alone     : {node_rtf / paced_rtf:.3f} (the same twin asleep between blocks as the "
          f"node's is: {paced_rtf:.2f} simulated s per s of kernel work)")


if __name__ == "__main__":
    main()
