"""Kernel benchmark: ns per RK4 step, real-time factor at 5000 r/min, speed-up over NumPy.

Run: ``.venv/bin/python benchmarks/bench_kernel.py``. One core (numba's kernel is serial).
The NumPy baseline is the same source run with NUMBA_DISABLE_JIT=1, i.e. the identical
right-hand side and RK4 executed by the interpreter over NumPy arrays and floats; it runs
in a child process on far fewer steps, and its time per step is extrapolated.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import numpy as np

SPEED_RPM = 5000.0
TORQUE = 2500.0


def time_steps(n_steps: int, repeats: int, relief: str = "long") -> dict:
    from gear_vibration.core import layout as lay
    from gear_vibration.core.kernel import WORK_SIZE, run_block
    from gear_vibration.model.gear_pair import GearPair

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


def main() -> None:
    if "--child" in sys.argv:
        print(json.dumps(time_steps(int(sys.argv[-1]), 1)))
        return
    compiled = time_steps(2_000_000, 3)
    env = dict(os.environ, NUMBA_DISABLE_JIT="1")
    child = subprocess.run([sys.executable, __file__, "--child", "2000"], env=env, capture_output=True, text=True, check=True)
    plain = json.loads(child.stdout.strip().splitlines()[-1])
    rtf = compiled["dt"] / (compiled["ns_per_step"] * 1e-9)
    print(f"RK4 step (dt = {compiled['dt'] * 1e6:.3f} us, {SPEED_RPM:.0f} r/min, {TORQUE:.0f} N m, relief long)")
    print(f"  numba kernel : {compiled['ns_per_step']:8.1f} ns/step  (best of 3 x {compiled['n_steps']:,} steps)")
    print(f"  plain NumPy  : {plain['ns_per_step']:8.1f} ns/step  ({plain['n_steps']:,} steps, same source, NUMBA_DISABLE_JIT=1)")
    print(f"  speed-up     : {plain['ns_per_step'] / compiled['ns_per_step']:8.0f} x")
    print(f"  real-time factor at {SPEED_RPM:.0f} r/min on one core: {rtf:.1f} (simulated s per wall s)")


if __name__ == "__main__":
    main()
