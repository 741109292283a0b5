"""Replay throughput: simulated seconds per wall second at 5000 r/min.

Run: ``tools/run python benchmarks/bench_replay.py [--seconds 60]``. Writes a synthetic
rig bag (Float64 speed and torque at 200 Hz, plus unrelated topics), replays it with the
node's settings (40 blocks/s, 10 kHz output, relief short) into MCAP, and prints the
throughput of the whole command and of its stepping loop alone (without start-up: config,
stiffness table, kernel load, reading the inputs).
"""

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "test"))  # the test-only bag writer

from gear_vibration.ros.replay import Source, replay  # noqa: E402
from support.telemetry import write_rig_bag  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=60.0)
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench_replay_"))
    bag = write_rig_bag(tmp / "rig.mcap", lambda t: 5000.0, lambda t: 2500.0, args.seconds)
    short = write_rig_bag(tmp / "short.mcap", lambda t: 5000.0, lambda t: 2500.0, 0.2)
    src = dict(speed=Source.parse("/rig/speed"), torque=Source.parse("/rig/torque"), progress=False)
    t0 = time.perf_counter()
    replay(short, tmp / "short_out.mcap", **src)  # start-up alone (and numba's cache loaded)
    startup = time.perf_counter() - t0
    t0 = time.perf_counter()
    report = replay(bag, tmp / "out.mcap", **src)
    wall = time.perf_counter() - t0
    # the twin alone (no MCAP, no decoding), the same blocks, in the same run: the ceiling
    import numpy as np

    from gear_vibration.model.gear_pair import GearPair
    from gear_vibration.twin.twin import OnlineTwin

    twin = OnlineTwin(GearPair.from_config(relief="short"), 1 / 40, 10000.0)
    t0 = time.perf_counter()
    for _ in range(report.blocks):
        twin.advance(5000 * np.pi / 30, 2500.0)
    alone = twin.time / (time.perf_counter() - t0)
    print(f"replay of {report.simulated:.1f} s at 5000 r/min, 2500 N m (relief short), {report.blocks} blocks -> MCAP")
    print(f"  whole command : {wall:.2f} s wall, {report.simulated / wall:.1f} simulated s per wall s")
    print(f"  stepping loop : {report.simulated / max(wall - startup, 1e-9):.1f} simulated s per wall s "
          f"(start-up {startup:.2f} s)")
    print(f"  twin alone    : {alone:.1f} simulated s per wall s (same blocks, no files): the loop runs at "
          f"{report.simulated / max(wall - startup, 1e-9) / alone:.2f} of it")


if __name__ == "__main__":
    main()
