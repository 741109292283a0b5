"""Ensemble benchmark: simulated seconds per wall second of an ensemble twin.

Run: ``tools/run python benchmarks/bench_ensemble.py [--members 8] [--seconds 2]``. Steps an
:class:`~gear_vibration.twin.ensemble.EnsembleTwin` of N members (the default pair with 30 %
damping and 20 % bearing-stiffness spreads, relief long) at 5000 r/min and 2500 N m in blocks
of 25 ms, as the node does, after one block that loads the kernel, and prints the simulated
seconds per wall second of the whole ensemble as the node builds it (every member, the nominal
in lane 0, on the lane kernel, twin.twin.ensemble_twin, on the ensemble's thread), of the
same with the process held to one core (os.sched_setaffinity: what issue 23's "4 simulated s
per wall s on one core" counts), of the same members each on its own single-pair kernel (one
core), and of the nominal twin alone, in the same run (alternating, best of three each,
because this machine's speed drifts).
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import time

SPEED = 5000 * math.pi / 30  # rad/s
TORQUE = 2500.0              # N m


def _uncertain_config():
    from gear_vibration.config import load_config, parse_config

    data = load_config().model_dump()
    zeta, kb = data["mesh"]["zeta_m"], data["supports"]["bearing_stiffness"][0]
    data["uncertainty"] = {"parameters": [
        {"name": "mesh.zeta_m", "estimate": zeta, "lower": zeta / 5, "upper": min(5 * zeta, 0.5)},
        {"name": "supports.bearing_stiffness", "estimate": kb, "lower": kb / 10, "upper": kb * 10}],
        "spread": [0.3, 0.2]}
    return parse_config(data)


def simulated_per_wall(twin, seconds: float) -> float:
    twin.start(SPEED, TORQUE)
    twin.advance(SPEED, TORQUE)  # the kernel loaded
    blocks = max(1, int(round(seconds / twin.block_duration)))
    t0 = time.perf_counter()
    for _ in range(blocks):
        twin.advance(SPEED, TORQUE)
    return blocks * twin.block_duration / (time.perf_counter() - t0)


@contextlib.contextmanager
def one_core():
    """This thread, and the threads it starts meanwhile (an ensemble's starts at its first
    block), on one of the cores it may use (Linux sets the affinity a thread at a time)."""
    cores = os.sched_getaffinity(0)
    os.sched_setaffinity(0, {min(cores)})
    try:
        yield
    finally:
        os.sched_setaffinity(0, cores)


def main() -> None:
    from gear_vibration.model.gear_pair import GearPair
    from gear_vibration.twin.ensemble import EnsembleTwin, member_pairs
    from gear_vibration.twin.twin import OnlineTwin, ensemble_twin

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--members", type=int, default=8)
    ap.add_argument("--seconds", type=float, default=2.0, help="simulated s per timing")
    args = ap.parse_args()
    pair = GearPair.from_config(_uncertain_config(), "long")
    pairs = member_pairs(pair, args.members, seed=1)
    lanes, pinned, serial, alone = [], [], [], []
    for _ in range(3):
        lanes.append(simulated_per_wall(ensemble_twin(pairs, {}), args.seconds))
        with one_core():
            pinned.append(simulated_per_wall(ensemble_twin(pairs, {}), args.seconds))
            serial.append(simulated_per_wall(EnsembleTwin([OnlineTwin(p) for p in pairs], threaded=False),
                                             args.seconds))
        alone.append(simulated_per_wall(OnlineTwin(pair), args.seconds))
    cores = len(os.sched_getaffinity(0))
    print(f"5000 r/min, 2500 N m, relief long, dt = {pair.dt * 1e6:.3f} us, blocks of 25 ms")
    rows = [(f"ensemble of {args.members} on the lane kernel, on the ensemble's thread ({cores} cores)", max(lanes)),
            ("the same on one core", max(pinned)),
            (f"ensemble of {args.members}, every member on its own kernel, one core", max(serial)),
            ("nominal twin alone", max(alone))]
    for label, value in rows:
        print(f"  {label + ':':72s}{value:6.2f} simulated s per wall s (best of 3)")
    print(f"  one core: lanes / own kernels = {max(pinned) / max(serial):.2f}; "
          f"ensemble on lanes / (alone / {args.members}) = {max(pinned) * args.members / max(alone):.3f}")


if __name__ == "__main__":
    main()
