"""Times a calibration from scratch (no cache): three parameters on twelve operating points,
or (``--issue23``) four parameters on eighteen points over the three relief designs.

Run: ``tools/run python benchmarks/bench_calibrate.py [--workers N] [--issue23]`` — measurements
of the default pair with face width x 1.4, bearing stiffness x 3 and mesh damping ratio x 0.6
(and with ``--issue23`` support damping ratio x 1.5; not the mesh stiffness scale, which
these points cannot tell from the face width: a slow roll does) at twelve operating points (a speed line
at 2500 N m, a torque line at 2500 r/min, relief none; with ``--issue23`` six points, four
speeds at 2500 N m and two torques at 2500 r/min, for each of the three reliefs; p2p force,
DTE rms and mesh orders 1-3; 2 % noise, seeded), calibrated from the defaults with the
CLI's defaults (32 screening points, then least squares, log-ratio residuals), one Dask
worker process per core. Prints the wall time, the model evaluations (steady-state points),
the estimates with their intervals and warnings; with ``--validate K`` also the K-fold
cross-validated error per column (its points and time are included in the wall time).
"""

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd
import yaml

from gear_vibration.config import DEFAULT_CONFIG, load_config
from gear_vibration.model.gear_pair import with_changes
from gear_vibration.study import calibrate as cal
from gear_vibration.study.measurements import measurements_from_table
from gear_vibration.study.sweep import Point, PointRunner, config_json

TARGET_S = 600.0
POINTS = [(s, 2500.0) for s in (800.0, 1300.0, 1800.0, 2300.0, 2800.0, 3300.0, 3800.0, 4500.0)] + \
         [(2500.0, t) for t in (500.0, 1200.0, 3500.0, 5000.0)]
COLUMNS = ["p2p_force_n", "dte_rms_m", "order1_n", "order2_n", "order3_n"]
FITS = ["gear_pair.face_width=18:40", "supports.bearing_stiffness=3e8:1e10", "mesh.zeta_m=0.02:0.15"]
# issue 23's case: four parameters, eighteen points, three reliefs
POINTS_18 = [(r, s, t) for r in ("none", "short", "long")
             for s, t in ((1000.0, 2500.0), (2000.0, 2500.0), (3000.0, 2500.0), (4000.0, 2500.0),
                          (2500.0, 1000.0), (2500.0, 4000.0))]
FITS_4 = FITS + ["supports.damping_ratio=0.005:0.08"]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--workers", type=int, default=os.cpu_count())
    ap.add_argument("--validate", type=int, default=0, metavar="K", help="K-fold cross-validation (0: none)")
    ap.add_argument("--residual", choices=cal.RESIDUALS, default="log")
    ap.add_argument("--issue23", action="store_true", help="four parameters on 18 points over three reliefs")
    args = ap.parse_args()
    cfg = load_config()
    raw = yaml.safe_load(DEFAULT_CONFIG.read_text())
    changes = {"gear_pair.face_width": cfg.gear_pair.face_width * 1.4,
               "supports.bearing_stiffness": tuple(3 * k for k in cfg.supports.bearing_stiffness),
               "mesh.zeta_m": cfg.mesh.zeta_m * 0.6}
    truths = [cfg.gear_pair.face_width * 1.4, cfg.supports.bearing_stiffness[0] * 3, cfg.mesh.zeta_m * 0.6]
    points, fits = [("none", s, t) for s, t in POINTS], FITS
    if args.issue23:
        changes["supports.damping_ratio"] = cfg.supports.damping_ratio * 1.5
        truths.append(cfg.supports.damping_ratio * 1.5)
        points, fits = POINTS_18, FITS_4
    truth = with_changes(cfg, changes)
    cache = Path(tempfile.mkdtemp(prefix="bench_calibrate_"))
    with PointRunner(workers=args.workers) as runner:  # the rig: no cache, not timed
        rows = pd.DataFrame(runner.run([(config_json(truth), Point(r, s, t)) for r, s, t in points]))
    rng = np.random.default_rng(1)
    table = rows[["relief", "speed_rpm", "torque_nm"] + COLUMNS].copy()
    for c in COLUMNS:
        table[c] *= 1 + 0.02 * rng.standard_normal(len(table))
    meas = measurements_from_table(table, "synthetic rig")
    params = cal.parse_fits(fits, cfg, raw)
    load0 = os.getloadavg()[0]
    t0 = time.perf_counter()
    result = cal.calibrate(cfg, params, meas, workers=args.workers, cache_dir=cache, progress=False,
                           residual=args.residual, validate=args.validate)
    elapsed = time.perf_counter() - t0
    e, it = result.evaluations, result.iterations
    print(f"calibration ({args.residual} residual) of {len(params)} parameters on {len(points)} points x "
          f"{len(COLUMNS)} columns, "
          f"{args.workers} workers on {os.cpu_count()} cores: {elapsed:.1f} s "
          f"(load average {load0:.1f} at the start, {os.getloadavg()[0]:.1f} at the end)")
    print(f"model evaluations (steady-state points): {e['computed']} simulated ({e['cache_hits']} cached); "
          f"screening {result.screening['points']} starts; least_squares {it['nfev']} residual and "
          f"{it['njev']} Jacobian evaluations; {e['computed'] / elapsed:.2f} points/s")
    target = 300.0 if args.issue23 else TARGET_S  # issue 23: under 5 min on 2 cores
    print(f"target under {target:.0f} s: {'met' if elapsed < target else 'NOT met'} "
          f"({elapsed / target:.2f} of the budget)")
    for row, true in zip(result.parameter_table(), truths):
        p = next(p for p in params if p.name == row["parameter"])
        print(f"  {row['parameter']}: {row['estimate']:.5g} {row['unit']} (true {p.display(true):.5g}), "
              f"95 % {cal.interval_text(row)}")
    print(f"cost {result.cost_before:.4g} -> {result.cost_after:.4g}")
    for w in result.warnings:
        print(f"warning: {w}")
    for line in cal.validation_lines(result):
        print(line)


if __name__ == "__main__":
    main()
