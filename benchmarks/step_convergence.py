"""How the steady-state response moves with the RK4 step: the grounds for
``solver.steps_per_mesh_period`` (docs/model.md §5.2).

Run: ``tools/run python benchmarks/step_convergence.py [--relief none short long]``. For each
design, speed and torque, the steady state at 32, 48 and 64 steps per mesh period (at
max_speed) against 256 steps: the change of the peak-to-peak mesh force and of the DTE's rms,
in per cent, and the largest change per step over all points. Takes a few minutes a design.
"""

import math

from gear_vibration.arguments import Parser, number
from gear_vibration.model.gear_pair import GearPair
from gear_vibration.simulation.steady_state import simulate

RPM = math.pi / 30.0
REFERENCE = 256


def main() -> None:
    ap = Parser(prog="step_convergence.py")
    ap.add_argument("--relief", nargs="+", default=["none", "short", "long"], choices=["none", "short", "long"])
    ap.add_argument("--speeds", type=number(100, 10000, unit="r/min"), nargs="+",
                    default=[1000.0, 2000.0, 2500.0, 3000.0, 4000.0, 5000.0], help="r/min")
    ap.add_argument("--torques", type=number(0, 20000, unit="N m", low_open=True), nargs="+", default=[1000.0, 2500.0],
                    help="N m")
    # run at exactly mesh period / N, even where solver.time_step: auto would not go so coarse
    # (its modal limit, 7.6 us, is about 45 steps): the trend, not a configuration
    ap.add_argument("--steps", type=number(8, REFERENCE // 2, integer=True), nargs="+", default=[32, 48, 64],
                    help="steps per mesh period (at max_speed) to compare")
    args = ap.parse_args()
    worst = {n: (0.0, 0.0, "") for n in args.steps}
    print(f"change against {REFERENCE} steps per mesh period, %: peak-to-peak force / DTE rms")
    for relief in args.relief:
        pair = GearPair.from_config(relief=relief)
        mesh_period = 2.0 * math.pi / (pair.config.solver.max_speed * pair.geometry.z1)
        for speed in args.speeds:
            for torque in args.torques:
                ref = simulate(pair, speed * RPM, torque, dt=mesh_period / REFERENCE).summary
                cells = []
                for n in args.steps:
                    s = simulate(pair, speed * RPM, torque, dt=mesh_period / n).summary
                    p2p = 100.0 * (s["p2p_force"] / ref["p2p_force"] - 1.0)
                    rms = 100.0 * (s["dte_rms"] / ref["dte_rms"] - 1.0)
                    cells.append(f"{n}: {p2p:+.2f} / {rms:+.2f}")
                    at = f"{relief} {speed:g} r/min {torque:g} N m"
                    w = worst[n]
                    worst[n] = (max(w[0], abs(p2p)), max(w[1], abs(rms)), at if abs(p2p) > w[0] else w[2])
                print(f"{relief:6s} {speed:6g} r/min {torque:6g} N m  separated {ref['separation_fraction']:.3f}  "
                      + "   ".join(cells), flush=True)
    for n, (p2p, rms, at) in worst.items():
        print(f"{n} steps: peak-to-peak within {p2p:.2f} % (largest at {at}), DTE rms within {rms:.2f} %")


if __name__ == "__main__":
    main()
