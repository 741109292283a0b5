"""Times the full study report from scratch (no cache) on this machine.

Run: ``tools/run python benchmarks/bench_report.py`` — 0-5000 r/min in 50 r/min steps and
0-5000 N m in 100 N m steps, three relief designs (456 steady-state points), plus time
histories and spectra at six operating points; one Dask worker process per core.
"""

import os
import tempfile
import time
from pathlib import Path

from gear_vibration.config import load_config
from gear_vibration.study.report import run_report


def main() -> None:
    out = Path(tempfile.mkdtemp(prefix="bench_report_"))
    t0 = time.perf_counter()
    findings = run_report(load_config(), out, speed_step=50.0, torque_step=100.0, progress=False)
    elapsed = time.perf_counter() - t0
    print(f"full report (456 sweep points + 18 operating-point runs) on {os.cpu_count()} cores: {elapsed:.1f} s")
    print(f"target under 300 s: {'met' if elapsed < 300 else 'NOT met'} ({elapsed / 300:.2f} of the budget)")
    print(f"points not settled: {findings['unsettled_points']}")
    print(f"output: {out}/index.html")


if __name__ == "__main__":
    main()
