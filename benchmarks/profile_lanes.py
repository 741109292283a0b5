"""Where a lockstep step of the lane kernel goes: a perf profile by compiled function.

Run: ``tools/run python benchmarks/profile_lanes.py [--seconds 15] [--rate 4000]``.

Steps the drawn members of an ensemble of 9 (the 8 lanes of bench_ensemble.py's uncertain
pair, relief short, 5000 r/min, 2500 N m, blocks of 25 ms) under ``perf record`` and prints
the share of the samples in each numba-compiled function (the kernels inlined into a caller
count as the caller's). Timing a piece of the kernel in a loop of its own misleads (LLVM hoists
what does not change out of such loops); a profile of the real step does not.

numba writes no perf map, so perf cannot name its code. This process compiles the kernels
into an empty numba cache (code loaded from the cache cannot be located), then takes each
compiled function's address from its library: the symbols and sizes of the library's object
code (``nm``), their addresses from ``get_pointer_to_function``. Needs ``perf`` (Debian's
linux-perf) and permission to profile this process (kernel.perf_event_paranoid <= 2 or root).
"""

from __future__ import annotations

import argparse
import bisect
import collections
import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))


def _ensemble_lanes():
    """A LaneStepper with the 8 drawn members of bench_ensemble's uncertain pair, and a
    function that steps each lane through one 25 ms block at 5000 r/min and 2500 N m."""
    import numpy as np

    from bench_ensemble import SPEED, TORQUE, _uncertain_config
    from gear_vibration.model.gear_pair import GearPair
    from gear_vibration.simulation.lanes import LANES, LaneStepper
    from gear_vibration.twin.ensemble import member_pairs

    pairs = member_pairs(GearPair.from_config(_uncertain_config(), "short"), LANES + 1, seed=1)[1:]
    steps = int(round(0.025 / pairs[0].dt))
    lanes = LaneStepper(pairs, resync=steps)
    for lane, pair in enumerate(pairs):
        lanes.load(lane, pair, pair.static_state(TORQUE), 0.0, pair.dt)

    def block() -> int:
        for lane in range(LANES):
            lanes.start_block(lane, steps, np.array([SPEED, SPEED]), np.array([TORQUE, TORQUE]), 19, steps // 19)
        taken = 0
        while any(lanes.active(lane) for lane in range(LANES)):
            taken += lanes.run()
        return taken

    return block


def _function_ranges(folder: str) -> list[tuple[int, int, str]]:
    """(start, end, name) of the machine code of every compiled function of the core modules."""
    from numba.core.registry import CPUDispatcher

    from bench_kernel import _demangle
    from gear_vibration.core import kernel, lanes, mesh

    ranges = set()
    obj = os.path.join(folder, "library.o")
    for module in (lanes, kernel, mesh):
        for value in vars(module).values():
            if not isinstance(value, CPUDispatcher):
                continue
            for compiled in value.overloads.values():
                library = compiled.library
                with open(obj, "wb") as f:
                    f.write(library._get_compiled_object())
                symbols = subprocess.run(["nm", "--defined-only", "-S", obj], capture_output=True, text=True).stdout
                for line in symbols.splitlines():
                    parts = line.split()
                    if len(parts) != 4 or parts[2] not in "tT" or not parts[3].startswith("_ZN"):
                        continue
                    address = library.get_pointer_to_function(parts[3])
                    if address:
                        ranges.add((address, address + max(int(parts[1], 16), 1), _demangle(parts[3])))
    return sorted(ranges)


def _shares(perf_data: str, ranges) -> tuple[int, collections.Counter]:
    """Samples in all and per function name (``other``: outside the compiled functions)."""
    ips = subprocess.run(["perf", "script", "-i", perf_data, "-F", "ip"], capture_output=True, text=True).stdout.split()
    starts = [r[0] for r in ranges]
    counts = collections.Counter()
    for ip in ips:
        address = int(ip, 16)
        i = bisect.bisect_right(starts, address) - 1
        counts[ranges[i][2] if i >= 0 and address < ranges[i][1] else "other"] += 1
    return len(ips), counts


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=15.0, help="s of wall time profiled")
    ap.add_argument("--rate", type=int, default=4000, help="perf samples per second")
    args = ap.parse_args()
    if not (args.seconds > 0 and math.isfinite(args.seconds)) or args.rate < 1:
        print(f"profile_lanes: --seconds {args.seconds}, --rate {args.rate}: allowed > 0", file=sys.stderr)
        return 2
    for tool in ("perf", "nm"):
        if shutil.which(tool) is None:
            print(f"profile_lanes: {tool} not found: allowed a machine with {tool} "
                  f"(Debian: {'linux-perf' if tool == 'perf' else 'binutils'})", file=sys.stderr)
            return 2
    with tempfile.TemporaryDirectory(prefix="profile-lanes-") as folder:
        os.environ["NUMBA_CACHE_DIR"] = os.path.join(folder, "numba")  # before numba is imported
        block = _ensemble_lanes()
        for _ in range(3):  # compiled, in this process, and warm
            block()
        ranges = _function_ranges(folder)
        perf_data = os.path.join(folder, "perf.data")
        perf = subprocess.Popen(["perf", "record", "-q", "-F", str(args.rate), "-p", str(os.getpid()), "-o", perf_data],
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        time.sleep(1.0)  # perf attached
        if perf.poll() is not None:
            print(f"profile_lanes: perf record failed: {perf.stderr.read().strip().splitlines()[-1:]}", file=sys.stderr)
            return 2
        t0, steps = time.perf_counter(), 0
        while time.perf_counter() - t0 < args.seconds:
            steps += block()
        wall = time.perf_counter() - t0
        perf.send_signal(signal.SIGINT)
        perf.wait()
        total, counts = _shares(perf_data, ranges)
    print(f"the ensemble's drawn members, 5000 r/min, 2500 N m: {steps:,} lockstep steps in {wall:.1f} s "
          f"({wall / steps * 1e9:.0f} ns a lockstep step under perf), {total:,} samples")
    for name, n in counts.most_common(16):
        print(f"  {100 * n / max(total, 1):6.2f} %  {name}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
