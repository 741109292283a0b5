"""The design studies against another revision, side by side: the speed sweep and the report.

Run: ``tools/run python benchmarks/bench_studies.py --baseline REV [--rounds 2] [--only sweep|report]``.

Times, from an empty cache each time, ``gear-vibration sweep speed`` with its defaults
(0-5000 r/min in 50 r/min steps, three relief designs: 303 steady-state points) and the study
report at bench_report.py's resolution (``gear-vibration report --speed-step 50 --torque-step
100``: 456 sweep points plus the operating-point runs), each once with the code of git revision
REV (its ``gear_vibration``, ``config``, ``package.xml`` and ``setup.py`` exported into a
temporary folder and run from there) and once with this checkout, alternating, because this
machine's speed drifts by tens of per cent from minute to minute: only ratios measured side by
side mean anything. Every run is a child process with its own local Dask cluster (one worker
process per core). Prints the wall time of each run and the median ratio REV / now.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from revision import at_least_one, checked_revision, export

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
COMMANDS = {
    # a few points first, so that each tree's kernels are compiled into its numba cache untimed
    "warm-up": lambda out: ["sweep", "speed", "--start", "1000", "--stop", "1100", "--cache", str(out / "cache"),
                            "-o", str(out / "sweep.csv")],
    # and one operating point on the single-pair kernel, which the report's operating-point runs use
    "warm-up-point": lambda out: ["simulate", "--speed", "3000", "--torque", "2500"],
    "sweep": lambda out: ["sweep", "speed", "--cache", str(out / "cache"), "-o", str(out / "sweep.csv")],
    "report": lambda out: ["report", "--speed-step", "50", "--torque-step", "100", "-o", str(out / "report")],
}


def timed_run(tree: Path, study: str) -> float:
    """Wall seconds of one study run with the code in ``tree`` (from an empty output folder)."""
    env = dict(os.environ, PYTHONPATH=str(tree) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    code = ("import sys, gear_vibration; assert gear_vibration.__file__.startswith(sys.argv[1]), gear_vibration.__file__; "
            "from gear_vibration.cli import main; sys.exit(main(sys.argv[2:]))")
    with tempfile.TemporaryDirectory(prefix=f"bench-{study}-") as out:
        t0 = time.perf_counter()
        run = subprocess.run([sys.executable, "-c", code, str(tree), *COMMANDS[study](Path(out))], cwd=tree, env=env,
                             capture_output=True, text=True)
        elapsed = time.perf_counter() - t0
    if run.returncode:
        raise SystemExit(f"{study} with {tree} failed (exit {run.returncode}):\n{run.stderr[-2000:]}")
    return elapsed


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline", required=True, metavar="REV", help="git revision to compare with")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--only", choices=["sweep", "report"], default=None)
    args = ap.parse_args()
    checked_revision(args.baseline)
    at_least_one("--rounds", args.rounds)
    studies = [args.only] if args.only else ["sweep", "report"]
    with tempfile.TemporaryDirectory(prefix="bench-studies-baseline-") as tmp:
        baseline = export(args.baseline, Path(tmp))
        for tree in (baseline, ROOT):
            timed_run(tree, "warm-up")
            timed_run(tree, "warm-up-point")
        print(f"{args.baseline} against this checkout, {args.rounds} alternating rounds, {os.cpu_count()} cores, "
              f"load average {os.getloadavg()[0]:.1f} at the start")
        for study in studies:
            old, new = [], []
            for k in range(args.rounds):
                old.append(timed_run(baseline, study))
                new.append(timed_run(ROOT, study))
                print(f"  {study} round {k + 1}: {args.baseline} {old[-1]:6.1f} s   now {new[-1]:6.1f} s   "
                      f"ratio {old[-1] / new[-1]:.2f}", flush=True)
            ratios = [o / n for o, n in zip(old, new)]
            print(f"  {study}: median {args.baseline} {np.median(old):.1f} s, now {np.median(new):.1f} s, "
                  f"{args.baseline} / now = {np.median(ratios):.2f} (range {min(ratios):.2f}-{max(ratios):.2f})")
        print(f"load average {os.getloadavg()[0]:.1f} at the end")


if __name__ == "__main__":
    main()
