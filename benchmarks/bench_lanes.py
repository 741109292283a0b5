"""Lane-batched kernel benchmark: steady-state points per core-second, lanes against single pairs.

Run: ``tools/run python benchmarks/bench_lanes.py [--rounds 9] [--points 16] [--asm]``.

The same operating points (three reliefs, 3000-5000 r/min, 2500 N m) run to steady state by
``simulation.steady_state.simulate`` one after the other (the single-pair kernel,
core.kernel.run_block) and by ``simulate_many`` (core.lanes, LANES points in lockstep, a lane
refilled as its point is done), alternating in this one run, because this machine's speed
drifts by tens of per cent from minute to minute: only ratios measured side by side mean
anything. Core-seconds are the process's CPU time (time.process_time), wall time beside it.

It then times the two right-hand sides alone (ns per lane of core.lanes.rhs_lanes against
ns of core.kernel.derivatives), the part of a step that dominates both, and with ``--asm``
counts the packed instructions in the lane loop's machine code (a child process compiles
it into an empty numba cache, since numba gives no machine code of a cached function).
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
import time

import numpy as np

ASM_PATTERNS = {
    "packed FMA, ymm (4 doubles)": r"vf[n]?m(?:add|sub)\d+pd\s+[^\n]*%ymm",
    "packed FMA, zmm (8 doubles)": r"vf[n]?m(?:add|sub)\d+pd\s+[^\n]*%zmm",
    "scalar FMA (sd)": r"vf[n]?m(?:add|sub)\d+sd",
    "packed multiply (vmulpd)": r"vmulpd",
    "gathers (vgatherqpd)": r"vgather\w+pd",
    "packed divide (vdivpd)": r"vdivpd",
    "packed sqrt (vsqrtpd)": r"vsqrtpd",
}


def points(n: int):
    from gear_vibration.model.gear_pair import GearPair
    from gear_vibration.units import RPM

    pairs = {r: GearPair.from_config(relief=r) for r in ("none", "short", "long")}
    speeds = np.linspace(3000, 5000, max(n // 3, 1) + 1)
    out = [(pairs[r], float(s) * RPM, 2500.0) for s in speeds for r in ("none", "short", "long")]
    return out[:n]


def _timed(fn):
    c0, w0 = time.process_time(), time.perf_counter()
    result = fn()
    return result, time.process_time() - c0, time.perf_counter() - w0


def compare(n_points: int, rounds: int) -> None:
    from gear_vibration.simulation.lanes import LANES
    from gear_vibration.simulation.steady_state import simulate, simulate_many

    pts = points(n_points)
    simulate_many(pts[:1])  # load both kernels (numba's cache) before timing
    simulate(*pts[0])
    single, lanes = [], []
    for _ in range(rounds):  # alternate, so that drift hits both alike
        ones, cpu1, wall1 = _timed(lambda: [simulate(*p) for p in pts])
        many, cpu8, wall8 = _timed(lambda: simulate_many(pts))
        single.append((cpu1, wall1))
        lanes.append((cpu8, wall8))
    steps = sum(r.settle_time / r.dt + len(r.force) for r in ones)
    worst = max(float(np.max(np.abs(a.force - b.force)) / np.max(np.abs(b.force))) for a, b in zip(many, ones))
    print(f"{len(pts)} steady-state points (3 reliefs, 3000-5000 r/min, 2500 N m), {steps:,.0f} RK4 steps, "
          f"{rounds} alternating rounds, LANES = {LANES}:")
    for k, ((c1, w1), (c8, w8)) in enumerate(zip(single, lanes)):
        print(f"  round {k + 1}: single {len(pts) / c1:6.2f} points/core-s ({w1:5.1f} s wall)   "
              f"lanes {len(pts) / c8:6.2f} points/core-s ({w8:5.1f} s wall)   ratio {c1 / c8:.2f} (wall {w1 / w8:.2f})")
    ratios = [c1 / c8 for (c1, _), (c8, _) in zip(single, lanes)]
    print(f"  median ratio (core-seconds) {np.median(ratios):.2f} (range {min(ratios):.2f}-{max(ratios):.2f}); "
          f"ns per RK4 step and point: single {np.median([c for c, _ in single]) / steps * 1e9:.0f}, "
          f"lanes {np.median([c for c, _ in lanes]) / steps * 1e9:.0f}")
    print(f"  largest force difference, lanes against single: {worst:.1e} of the point's largest force")


def right_hand_sides(repeats: int = 200_000) -> None:
    """ns per lane of rhs_lanes against ns of the single-pair derivatives, side by side."""
    from numba import njit

    from gear_vibration.core import lanes as kl
    from gear_vibration.core import layout as lay
    from gear_vibration.core.kernel import derivatives
    from gear_vibration.model.gear_pair import GearPair
    from gear_vibration.simulation.lanes import LaneStepper
    from gear_vibration.units import RPM

    pair = GearPair.from_config(relief="long")
    lanes = LaneStepper([pair])
    for lane in range(kl.LANES):  # a running pair: a few steps from equilibrium at different speeds
        lanes.load(lane, pair, pair.static_state(2500.0), 0.0, pair.dt)
        lanes.start_block(lane, 500, (3000 + 250 * lane) * RPM, 2500.0, 1, 500)
    while any(lanes.active(lane) for lane in range(kl.LANES)):
        lanes.run()
    w = kl.LANES
    work = lanes.work.reshape(-1)

    @njit
    def lane_loop(n, Y, inputs, rot, PL, teeth, TL, tn, dY, M, flags, S):
        for _ in range(n):
            kl.rhs_lanes(Y, inputs, rot, PL, teeth, TL, tn, dY, M, flags, S, True)  # with every mesh output

    @njit
    def single_loop(n, y, rot, P, table, k, r, z, dydt, mesh):
        for _ in range(n):
            derivatives(y, 0.1, rot, 400.0, 0.0, 2500.0, P, table, k, r, z, dydt, mesh)

    lane_args = (lanes.Y.reshape(-1), work[kl.W_INPUTS * w:kl.W_STEP * w], work[kl.W_ROT * w:kl.W_ROT_END * w],
                 lanes.PL.reshape(-1), lanes.teeth.reshape(-1), lanes.TL.reshape(-1), lanes.tn,
                 np.zeros(lay.NSTATE * w), np.zeros(lay.NMESH * w), lanes.flags, np.zeros(kl.N_SCRATCH * w))
    rot = np.array([np.cos(0.1), np.sin(0.1), 1.0, 0.0])
    single_args = (lanes.Y[:, 0].copy(), rot, pair.params, pair.table.values, np.empty(4), np.empty(4),
                   np.empty(4), np.empty(lay.NSTATE), np.empty(lay.NMESH))
    lane_loop(10, *lane_args)
    single_loop(10, *single_args)
    lane_ns, single_ns = [], []
    for _ in range(5):
        _, c, _ = _timed(lambda: lane_loop(repeats, *lane_args))
        lane_ns.append(c / repeats / w * 1e9)
        _, c, _ = _timed(lambda: single_loop(repeats, *single_args))
        single_ns.append(c / repeats * 1e9)
    print(f"right-hand side alone, 5 alternating rounds of {repeats:,}: lanes {np.median(lane_ns):.0f} ns per lane, "
          f"single {np.median(single_ns):.0f} ns; ratio {np.median(single_ns) / np.median(lane_ns):.2f}")


def machine_code() -> None:
    """Counts of packed instructions in rhs_lanes (compiled afresh in a child, empty cache)."""
    code = ("import numpy as np, json; from gear_vibration.core import lanes as kl; from gear_vibration.core import layout as lay; "
            "w = kl.LANES; z = lambda n: np.zeros(n * w); "
            "kl.rhs_lanes(z(lay.NSTATE), z(kl.N_INPUTS), z(4), z(lay.NPARAM + 8), np.tile([4.0, 0.25, 0.0], (w, 1)).T.reshape(-1), z(11), "
            "np.full(w, 10), z(lay.NSTATE), z(lay.NMESH), np.zeros(w, dtype=np.int64), z(kl.N_SCRATCH), True); "
            "print(kl.rhs_lanes.inspect_asm(kl.rhs_lanes.signatures[0]))")
    with tempfile.TemporaryDirectory(prefix="bench-lanes-asm-") as cache:
        run = subprocess.run([sys.executable, "-c", code], env=dict(os.environ, NUMBA_CACHE_DIR=cache),
                             capture_output=True, text=True)
    if run.returncode:
        raise SystemExit(f"compiling the lane kernel failed:\n{run.stderr[-2000:]}")
    asm = run.stdout
    print("machine code of core.lanes.rhs_lanes (its lane loop and the scalar exact pass):")
    for name, pattern in ASM_PATTERNS.items():
        print(f"  {name:30s} {len(re.findall(pattern, asm))}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    # a round takes about 1.5 s: with 3, the median did not resolve 5 % in this machine's noisy minutes
    ap.add_argument("--rounds", type=int, default=9, help="alternating rounds")
    ap.add_argument("--points", type=int, default=16, help="operating points per round")
    ap.add_argument("--asm", action="store_true", help="also count packed instructions in the machine code")
    args = ap.parse_args()
    compare(args.points, args.rounds)
    right_hand_sides()
    if args.asm:
        machine_code()


if __name__ == "__main__":
    main()
