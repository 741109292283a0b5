"""Kernel runs recorded for the old-vs-new kernel comparison (test_kernel_speed_equivalence).

Run as a script, ``python kernel_runs.py OUT.npz``, it imports whichever ``gear_vibration``
is first on the path (this checkout, or an older revision exported from git) and saves what
that kernel computes: states every 100 steps over 10 000 RK4 steps and the sampled mesh
outputs for several operating conditions, and the steady-state summaries of ``simulate``
at 1000 and 2500 r/min. The same script runs on both sides, so the comparison sees one
scenario computed by two kernels and nothing else.

``--starts STARTS.npz`` starts every run from the states in that file (written by
``--write-starts STARTS.npz``), so that both kernels step from one state. Each side's own
static equilibrium is a root found to brentq's tolerance (1e-15 m of approach, some 7e-16 rad
of twist between two kernels that round differently), and a start that differs by that much
is a different initial condition: its free vibration reaches about 5e-12 of a rate's range
in 10 000 steps, which would hide what the comparison is for, the stepping.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

TORQUE = 2500.0  # N m
STEPS = 10_000
BLOCK = 100  # steps per run_block call: a state is recorded after each
STRIDE = 20  # output sample every 20 steps, as the node publishes
SUMMARY_SPEEDS_RPM = (1000.0, 2500.0)


def _pairs():
    from gear_vibration.config import load_config
    from gear_vibration.model.gear_pair import GearPair, with_changes

    long_relief = GearPair.from_config(relief="long")
    base = load_config()
    # the study's damping form at xi = 0.07, in the keys of the tree this script runs against
    # (the baseline revision still spells it mesh.damping_form: study with mesh.damping_ratio)
    if hasattr(base.mesh, "xi"):
        study_damping = {"mesh.zeta_m": None, "mesh.xi": 0.07}
    else:
        study_damping = {"mesh.damping_form": "study", "mesh.damping_ratio": 0.07}
    study = with_changes(base, {**study_damping, "mesh.gyroscopic": "study"})
    return {
        "long": long_relief,  # the default pair: eccentric, constant mesh damping, standard gyroscopic form
        "short": GearPair.from_config(relief="short"),
        "none": GearPair.from_config(relief="none"),
        "soft_tooth": long_relief.with_tooth_stiffness({3: 0.6}),
        "study_forms": GearPair.from_config(study, "long"),  # the study's damping and gyroscopic forms
    }


def _run(pair, speed_knots, torque_knots, start):
    """STEPS steps from the state ``start`` in blocks of BLOCK; knots (rad/s, N m) span the
    whole run, as a stepper driven by one long ramp would see them block by block."""
    from gear_vibration.core import layout as lay
    from gear_vibration.core.kernel import WORK_SIZE, run_block

    y = np.array(start, dtype=np.float64)
    work = np.empty(WORK_SIZE)
    out = np.empty((BLOCK // STRIDE, lay.NOUT))
    states, outputs, angle = [], [], 0.0
    blocks = STEPS // BLOCK
    for b in range(blocks):
        # each block's knots: its share of the linear ramp, start and end
        f0, f1 = b / blocks, (b + 1) / blocks
        speed = np.array([speed_knots[0] + (speed_knots[1] - speed_knots[0]) * f for f in (f0, f1)])
        torque = np.array([torque_knots[0] + (torque_knots[1] - torque_knots[0]) * f for f in (f0, f1)])
        status, done, rows, angle = run_block(y, angle, speed, torque, pair.dt, BLOCK, STRIDE, pair.params,
                                              pair.table.values, out, work, 512)
        if status != lay.STATUS_OK:
            raise RuntimeError(f"kernel status {status} in block {b}")
        states.append(y.copy())
        outputs.append(out[:rows].copy())
    return np.array(states), np.concatenate(outputs)


# The scenarios: (pair, speed knots r/min, torque knots N m)
RUNS = {
    "long_1000": ("long", (1000.0, 1000.0), (TORQUE, TORQUE)),
    "long_2500": ("long", (2500.0, 2500.0), (TORQUE, TORQUE)),
    "long_5000": ("long", (5000.0, 5000.0), (TORQUE, TORQUE)),
    "short_2500": ("short", (2500.0, 2500.0), (TORQUE, TORQUE)),
    "none_5000": ("none", (5000.0, 5000.0), (TORQUE, TORQUE)),
    "soft_tooth_3000": ("soft_tooth", (3000.0, 3000.0), (TORQUE, TORQUE)),
    "study_forms_2500": ("study_forms", (2500.0, 2500.0), (TORQUE, TORQUE)),
    # run-up and torque ramp: acceleration terms, the damping table between its knots
    "long_ramp": ("long", (2000.0, 4000.0), (TORQUE, 0.4 * TORQUE)),
}


def static_states(pairs) -> dict:
    """Each run's start: its pair's static equilibrium at its first torque."""
    return {f"start_{name}": pairs[which].static_state(float(torque[0])) for name, (which, _, torque) in RUNS.items()}


def record(starts: dict | None = None) -> dict:
    from gear_vibration.simulation.steady_state import simulate
    from gear_vibration.units import RPM

    pairs = _pairs()
    starts = static_states(pairs) if starts is None else starts
    result = {}
    for name, (which, rpm, torque) in RUNS.items():
        states, outputs = _run(pairs[which], np.array(rpm) * RPM, np.array(torque), starts[f"start_{name}"])
        result[f"states_{name}"] = states
        result[f"outputs_{name}"] = outputs
    for speed in SUMMARY_SPEEDS_RPM:
        summary = simulate(pairs["long"], speed * RPM, TORQUE).summary
        for key, value in summary.items():
            result[f"summary_{speed:.0f}_{key}"] = np.float64(value)
    return result


if __name__ == "__main__":
    import argparse

    import gear_vibration

    ap = argparse.ArgumentParser()
    ap.add_argument("out", type=Path)
    ap.add_argument("--starts", type=Path, help="start every run from the states in this .npz")
    ap.add_argument("--write-starts", action="store_true", help="only write the runs' start states to OUT")
    args = ap.parse_args()
    if args.write_starts:
        data = static_states(_pairs())
    else:
        data = record(dict(np.load(args.starts)) if args.starts else None)
    data["module"] = np.array(str(Path(gear_vibration.__file__).resolve()))
    np.savez(args.out, **data)
