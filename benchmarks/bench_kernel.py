"""Kernel benchmark: ns per RK4 step, real-time factor at 5000 r/min, speed-up over NumPy.

Run: ``tools/run python benchmarks/bench_kernel.py [--baseline REV]``. One core (numba's
kernel is serial). The NumPy baseline is the same source run with NUMBA_DISABLE_JIT=1, i.e.
the identical right-hand side and RK4 executed by the interpreter over NumPy arrays and
floats; it runs in a child process on far fewer steps, and its time per step is extrapolated.

``--baseline REV`` also times the kernel of git revision REV (its ``gear_vibration``,
``config``, ``package.xml`` and ``setup.py`` exported into a temporary folder and imported
from there by a child process),
alternating the two several times in this one run, because this machine's speed drifts by
tens of per cent from minute to minute: only ratios measured side by side mean anything.
It then also counts the instructions per step of both (``perf stat``, where available),
which the drift does not move.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

SPEED_RPM = 5000.0
TORQUE = 2500.0


def time_steps(n_steps: int, repeats: int, relief: str = "long") -> dict:
    from gear_vibration.core import layout as lay
    from gear_vibration.core.kernel import WORK_SIZE, run_block

    try:
        from gear_vibration.model.gear_pair import GearPair
    except ImportError:  # a revision before the model/ room
        from gear_vibration.model import GearPair

    pair = GearPair.from_config(relief=relief)
    y = pair.static_state(TORQUE)
    speed = np.array([SPEED_RPM * np.pi / 30])
    torque = np.array([TORQUE])
    stride = 20  # ~9 kHz output at the default step: what the node publishes
    out = np.empty((n_steps // stride + 1, lay.NOUT))
    work = np.empty(WORK_SIZE)
    run_block(y, 0.0, speed, torque, pair.dt, 10, stride, pair.params, pair.table.values, out, work, 512)  # load
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        run_block(y, 0.0, speed, torque, pair.dt, n_steps, stride, pair.params, pair.table.values, out, work, 512)
        best = min(best, time.perf_counter() - t0)
    return {"dt": pair.dt, "n_steps": n_steps, "seconds": best, "ns_per_step": best / n_steps * 1e9}


def _child(tree: Path | None, n_steps: int, repeats: int, env: dict | None = None) -> dict:
    """time_steps in a child process, importing gear_vibration from ``tree`` (None: this checkout)."""
    env = dict(env or os.environ)
    if tree is not None:
        env["PYTHONPATH"] = str(tree) + os.pathsep + env.get("PYTHONPATH", "")
    run = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--child", str(n_steps), str(repeats)],
                         cwd=tree or Path(__file__).resolve().parents[1], env=env, capture_output=True, text=True)
    if run.returncode:
        raise SystemExit(f"benchmark child failed:\n{run.stderr[-2000:]}")
    out = json.loads(run.stdout.strip().splitlines()[-1])
    if tree is not None and not out["module"].startswith(str(tree)):
        raise SystemExit(f"the baseline child imported {out['module']}, not the exported tree")
    return out


def _instructions(tree: Path | None, n_steps: int) -> float | None:
    """User-space instructions of a child timing n_steps once (``perf stat``), None without perf."""
    env = dict(os.environ)
    if tree is not None:
        env["PYTHONPATH"] = str(tree) + os.pathsep + env.get("PYTHONPATH", "")
    try:
        run = subprocess.run(["perf", "stat", "-x", ",", "-e", "instructions:u", sys.executable,
                              str(Path(__file__).resolve()), "--child", str(n_steps), "1"],
                             cwd=tree or Path(__file__).resolve().parents[1], env=env, capture_output=True, text=True)
    except FileNotFoundError:
        return None
    for line in run.stderr.splitlines():
        fields = line.split(",")
        if len(fields) > 2 and fields[2].startswith("instructions") and fields[0].strip().isdigit():
            return float(fields[0])
    return None


def instructions_per_step(tree: Path | None, n_steps: int) -> float | None:
    """Instructions per RK4 step: the difference of two runs of different length, so that
    start-up (imports, loading the compiled kernel) cancels. Instruction counts hardly move
    with the machine's speed drift, unlike times."""
    short, long = _instructions(tree, 1000), _instructions(tree, n_steps + 1000)
    if short is None or long is None:
        return None
    return (long - short) / n_steps


def compare_with(rev: str, rounds: int, n_steps: int) -> None:
    root = Path(__file__).resolve().parents[1]
    with tempfile.TemporaryDirectory(prefix="bench-baseline-") as tmp:
        archive = subprocess.run(["git", "-C", str(root), "archive", rev, "gear_vibration", "config", "package.xml", "setup.py"],
                                 capture_output=True, check=True).stdout
        subprocess.run(["tar", "-x", "-C", tmp], input=archive, check=True)
        tree = Path(tmp)
        _child(tree, 1000, 1)  # compile both kernels (numba's cache) before timing
        _child(None, 1000, 1)
        old, new = [], []
        for _ in range(rounds):  # alternate, so that drift hits both alike
            old.append(_child(tree, n_steps, 3)["ns_per_step"])
            new.append(_child(None, n_steps, 3)["ns_per_step"])
        counts = instructions_per_step(tree, n_steps // 4), instructions_per_step(None, n_steps // 4)
    ratios = [o / n for o, n in zip(old, new)]
    print(f"kernel at {rev} vs this checkout, {rounds} alternating rounds of best-of-3 x {n_steps:,} steps:")
    for k, (o, n, r) in enumerate(zip(old, new, ratios)):
        print(f"  round {k + 1}: {o:7.1f} ns/step (baseline)  {n:7.1f} ns/step (now)  ratio {r:.3f}")
    print(f"  median: baseline {np.median(old):.1f} ns/step, now {np.median(new):.1f} ns/step, "
          f"baseline/now = {np.median(ratios):.3f} (range {min(ratios):.3f}-{max(ratios):.3f})")
    if None in counts:
        print("  instructions per step: perf stat not available")
    else:
        print(f"  instructions per step (perf stat, user space): baseline {counts[0]:.0f}, now {counts[1]:.0f}, "
              f"baseline/now = {counts[0] / counts[1]:.3f}")


def main() -> None:
    if "--child" in sys.argv:
        import gear_vibration

        result = time_steps(int(sys.argv[-2]), int(sys.argv[-1]))
        print(json.dumps({**result, "module": str(Path(gear_vibration.__file__).resolve())}))
        return
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline", metavar="REV", help="also time the kernel of this git revision, side by side")
    ap.add_argument("--rounds", type=int, default=5, help="alternating rounds with --baseline")
    ap.add_argument("--steps", type=int, default=2_000_000, help="steps per timing")
    args = ap.parse_args()
    if args.baseline:
        compare_with(args.baseline, args.rounds, args.steps)
        return
    compiled = time_steps(args.steps, 3)
    plain = _child(None, 2000, 1, env=dict(os.environ, NUMBA_DISABLE_JIT="1"))
    rtf = compiled["dt"] / (compiled["ns_per_step"] * 1e-9)
    print(f"RK4 step (dt = {compiled['dt'] * 1e6:.3f} us, {SPEED_RPM:.0f} r/min, {TORQUE:.0f} N m, relief long)")
    print(f"  numba kernel : {compiled['ns_per_step']:8.1f} ns/step  (best of 3 x {compiled['n_steps']:,} steps)")
    print(f"  plain NumPy  : {plain['ns_per_step']:8.1f} ns/step  ({plain['n_steps']:,} steps, same source, NUMBA_DISABLE_JIT=1)")
    print(f"  speed-up     : {plain['ns_per_step'] / compiled['ns_per_step']:8.0f} x")
    print(f"  real-time factor at {SPEED_RPM:.0f} r/min on one core: {rtf:.1f} (simulated s per wall s)")


if __name__ == "__main__":
    main()
