"""Kernel benchmark: ns per RK4 step, real-time factor at 5000 r/min, speed-up over NumPy.

Run: ``tools/run python benchmarks/bench_kernel.py [--baseline REV] [--calls]``. One core
(numba's kernel is serial). The NumPy baseline is the same source run with NUMBA_DISABLE_JIT=1,
i.e. the identical right-hand side and RK4 executed by the interpreter over NumPy arrays and
floats; it runs in a child process on far fewer steps, and its time per step is extrapolated.

``--baseline REV`` also times the kernel of git revision REV (its ``gear_vibration``,
``config``, ``package.xml`` and ``setup.py`` exported into a temporary folder and imported
from there). This machine's speed drifts by tens of per cent from minute to minute, and
within a minute from one second to the next, so the two kernels take turns: two persistent
child processes, each with its kernel loaded, run ``--steps`` steps in turn, in random order,
``--rounds`` times; what counts is the median of the paired ratios (each pair of turns a
fraction of a second apart), with its quartiles. perf cannot count instructions on this VM.

``--calls`` compiles ``run_block`` into an empty numba cache (about a minute) and lists the
functions its machine code calls: in the step loop only libm's exact branches, which a
running pair does not take (core/jit.py says why a call there is slow).
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import random
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from revision import at_least_one, checked_revision, export

import numpy as np

SPEED_RPM = 5000.0
TORQUE = 2500.0
ROOT = Path(__file__).resolve().parents[1]


def _loaded_kernel(relief: str = "long"):
    """(step time (s), run(n): seconds of n RK4 steps): the kernel loaded, at 5000 r/min and
    2500 N m from the static equilibrium, a sample every 20 steps (~9 kHz, what the node
    publishes)."""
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
    stride = 20
    work = np.empty(WORK_SIZE)
    outputs = {}

    def run(n_steps: int) -> float:
        out = outputs.setdefault(n_steps, np.empty((n_steps // stride + 1, lay.NOUT)))
        t0 = time.perf_counter()
        run_block(y, 0.0, speed, torque, pair.dt, n_steps, stride, pair.params, pair.table.values, out, work, 512)
        return time.perf_counter() - t0

    run(10)  # load the compiled kernel
    return pair.dt, run


def time_steps(n_steps: int, repeats: int) -> dict:
    dt, run = _loaded_kernel()
    best = min(run(n_steps) for _ in range(repeats))
    return {"dt": dt, "n_steps": n_steps, "seconds": best, "ns_per_step": best / n_steps * 1e9}


def _child(tree: Path | None, n_steps: int, repeats: int, env: dict | None = None) -> dict:
    """time_steps in a child process, importing gear_vibration from ``tree`` (None: this checkout)."""
    env = dict(env or os.environ)
    if tree is not None:
        env["PYTHONPATH"] = str(tree) + os.pathsep + env.get("PYTHONPATH", "")
    run = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--child", str(n_steps), str(repeats)],
                         cwd=tree or ROOT, env=env, capture_output=True, text=True)
    if run.returncode:
        raise SystemExit(f"benchmark child failed:\n{run.stderr[-2000:]}")
    out = json.loads(run.stdout.strip().splitlines()[-1])
    if tree is not None and not out["module"].startswith(str(tree)):
        raise SystemExit(f"the baseline child imported {out['module']}, not the exported tree")
    return out


def _serve(n_steps: int) -> None:
    """A child that takes turns: after "ready" (and its module), ns per step of n_steps steps
    for every line read."""
    import gear_vibration

    _, run = _loaded_kernel()
    print(json.dumps({"ready": str(Path(gear_vibration.__file__).resolve())}), flush=True)
    for _ in sys.stdin:
        print(run(n_steps) / n_steps * 1e9, flush=True)


class _Turns:
    """A persistent child process running the kernel of ``tree`` (None: this checkout) on demand."""

    def __init__(self, tree: Path | None, n_steps: int):
        env = dict(os.environ)
        if tree is not None:
            env["PYTHONPATH"] = str(tree) + os.pathsep + env.get("PYTHONPATH", "")
        self.process = subprocess.Popen([sys.executable, str(Path(__file__).resolve()), "--serve", str(n_steps)],
                                        cwd=tree or ROOT, env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                        text=True)
        line = self.process.stdout.readline()
        if not line:
            raise SystemExit(f"the benchmark child for {tree or 'this checkout'} failed to start")
        module = json.loads(line)["ready"]
        if tree is not None and not module.startswith(str(tree)):
            raise SystemExit(f"the baseline child imported {module}, not the exported tree")

    def turn(self) -> float:
        self.process.stdin.write("go\n")
        self.process.stdin.flush()
        return float(self.process.stdout.readline())

    def close(self) -> None:
        self.process.stdin.close()
        self.process.wait()


def compare_with(rev: str, rounds: int, n_steps: int) -> None:
    with tempfile.TemporaryDirectory(prefix="bench-baseline-") as tmp:
        tree = export(rev, Path(tmp))
        _child(tree, 1000, 1)  # compile both kernels into numba's cache before timing
        _child(None, 1000, 1)
        kernels = {"baseline": _Turns(tree, n_steps), "now": _Turns(None, n_steps)}
        times = {name: [] for name in kernels}
        for _ in range(rounds):
            for name in random.sample(list(kernels), len(kernels)):
                times[name].append(kernels[name].turn())
        for kernel in kernels.values():
            kernel.close()
    ratios = np.array(times["baseline"]) / np.array(times["now"])
    low, mid, high = np.percentile(ratios, [25, 50, 75])
    print(f"kernel at {rev} vs this checkout: {rounds} rounds of {n_steps:,} steps each, the two taking turns")
    for name, label in (("baseline", rev), ("now", "this checkout")):
        x = np.array(times[name])
        print(f"  {label:>14}: median {np.median(x):7.1f} ns/step, fastest turn {x.min():7.1f}")
    print(f"  baseline/now, median of the paired turns: {mid:.3f} (quartiles {low:.3f}-{high:.3f})")


def kernel_calls() -> None:
    """The functions run_block's machine code calls, compiled afresh in a child (empty cache)."""
    code = ("import sys; sys.path.insert(0, 'benchmarks'); from bench_kernel import _loaded_kernel; _loaded_kernel(); "
            "from gear_vibration.core.kernel import run_block; "
            "print(run_block.inspect_asm(run_block.signatures[0]))")
    with tempfile.TemporaryDirectory(prefix="bench-kernel-asm-") as cache:
        run = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=dict(os.environ, NUMBA_CACHE_DIR=cache),
                             capture_output=True, text=True)
    if run.returncode:
        raise SystemExit(f"compiling the kernel failed:\n{run.stderr[-2000:]}")
    lines = run.stdout.splitlines()
    called = collections.Counter()
    for i, line in enumerate(lines):  # numba calls through a register: movabsq $symbol, %reg; callq *%reg
        call = re.search(r"\tcallq?\s+\*%(\w+)", line)
        if call:
            loads = (re.search(rf"movabsq\s+\$([^,]+),\s*%{call.group(1)}\b", lines[j]) for j in range(i - 1, max(i - 60, 0), -1))
            symbol = next((m.group(1) for m in loads if m), "?")
            called[_demangle(symbol) if symbol.startswith("_ZN") else symbol] += 1
    wrapper = sorted(name for name in called if name.startswith(("Py", "_Py", "numba_")))
    print("functions called in the machine code of core.kernel.run_block (call sites):")
    for name, count in called.most_common():
        if name not in wrapper:
            print(f"  {count:3d}  {name}")
    print(f"  and {sum(called[name] for name in wrapper)} calls of the Python C API in numba's wrapper, "
          f"which converts the arguments once a call")


def _demangle(symbol: str) -> str:
    """gear_vibration.core.kernel.name of numba's mangled _ZN14gear_vibration4core6kernel4nameB..."""
    parts, rest = [], symbol[3:]
    while rest[:1].isdigit():
        size = re.match(r"\d+", rest).group(0)
        rest = rest[len(size):]
        parts.append(rest[:int(size)])
        rest = rest[int(size):]
    return ".".join(parts)


def main() -> None:
    if "--child" in sys.argv:
        import gear_vibration

        result = time_steps(int(sys.argv[-2]), int(sys.argv[-1]))
        print(json.dumps({**result, "module": str(Path(gear_vibration.__file__).resolve())}))
        return
    if "--serve" in sys.argv:
        _serve(int(sys.argv[-1]))
        return
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline", metavar="REV", help="also time the kernel of this git revision, taking turns")
    ap.add_argument("--rounds", type=int, default=400, help="turns of each kernel with --baseline")
    ap.add_argument("--steps", type=int, default=100_000, help="steps per turn (per timing without --baseline)")
    ap.add_argument("--calls", action="store_true", help="list the functions the compiled run_block calls")
    args = ap.parse_args()
    at_least_one("--rounds", args.rounds)
    at_least_one("--steps", args.steps)
    if args.baseline:
        checked_revision(args.baseline)
    if args.calls:
        kernel_calls()
        return
    if args.baseline:
        compare_with(args.baseline, args.rounds, args.steps)
        return
    compiled = time_steps(max(args.steps, 1_000_000), 3)
    plain = _child(None, 2000, 1, env=dict(os.environ, NUMBA_DISABLE_JIT="1"))
    rtf = compiled["dt"] / (compiled["ns_per_step"] * 1e-9)
    print(f"RK4 step (dt = {compiled['dt'] * 1e6:.3f} us, {SPEED_RPM:.0f} r/min, {TORQUE:.0f} N m, relief long)")
    print(f"  numba kernel : {compiled['ns_per_step']:8.1f} ns/step  (best of 3 x {compiled['n_steps']:,} steps)")
    print(f"  plain NumPy  : {plain['ns_per_step']:8.1f} ns/step  ({plain['n_steps']:,} steps, same source, NUMBA_DISABLE_JIT=1)")
    print(f"  speed-up     : {plain['ns_per_step'] / compiled['ns_per_step']:8.0f} x")
    print(f"  real-time factor at {SPEED_RPM:.0f} r/min on one core: {rtf:.1f} (simulated s per wall s)")


if __name__ == "__main__":
    main()
