"""Identification from what a rig records: a slow roll and a run-up of a truth pair that differs
from the configuration, read back from rosbag2 MCAP files like any recording."""

import csv

import pytest

from gear_vibration.cli import main
from gear_vibration.twin.truth import TruthSensor, TruthSpec
from support.telemetry import write_measured_rig_bag

# The truth: a softer mesh, a deeper relief, stiffer bearings and less mesh damping than
# config/gear_pair.yaml (stiffness scale 1, 0.02 mm, 1e9 N/m, 0.07).
TRUTH = {"mesh.stiffness_scale": 0.9, "reliefs.long.amount": 2.4e-5, "supports.bearing_stiffness": [1.3e9, 1.3e9],
         "mesh.zeta_m": 0.05}
SLOW_ROLL_TORQUES = (500.0, 1500.0, 3000.0)  # N m, each held 1 s at 120 r/min


def _sensor(seed: int) -> TruthSensor:
    spec = TruthSpec.load(None, changes=TRUTH, relief="long", output="transmission_error", sample_rate=20000.0,
                          noise=0.02, seed=seed)
    healthy, faulty = spec.pairs("long")
    return TruthSensor(spec, healthy, faulty, 0.025)


@pytest.mark.slow
def test_slow_roll_and_run_up_identify_the_truth_within_their_intervals(tmp_path):
    slow = write_measured_rig_bag(tmp_path / "slow_roll.mcap", _sensor(1), lambda t: 120.0,
                                  lambda t: SLOW_ROLL_TORQUES[min(int(t), 2)], 3.0)
    # through the loaded mesh resonance (about 2950 Hz, 5050 r/min at 3000 N m)
    runup = write_measured_rig_bag(tmp_path / "run_up.mcap", _sensor(2), lambda t: 4000.0 + 2200.0 * t / 1.5,
                                   lambda t: 3000.0, 1.5)
    folder, output = tmp_path / "identified", tmp_path / "identified.yaml"
    assert main(["calibrate", str(folder), "--static-bag", str(slow), "--runup-bag", str(runup),
                 "--relief", "long", "-o", str(output)]) == 0

    estimates = {r["parameter"]: {k: float(v) for k, v in r.items() if k != "parameter"}
                 for r in csv.DictReader(open(folder / "estimates.csv"))}
    truth = {"mesh.stiffness_scale": 0.9, "reliefs.long.amount": 2.4e-5, "reliefs.long.length": 6e-3,
             "supports.bearing_stiffness": 1.3e9, "mesh.zeta_m": 0.05}
    for name, value in truth.items():
        e = estimates[name]
        assert e["estimate"] == pytest.approx(value, rel=0.10), name
        assert e["ci95_low"] <= value <= e["ci95_high"], (name, e)
        if name != "reliefs.long.length":  # configured at the truth's 6 mm
            assert e["estimate"] != pytest.approx(e["initial"], rel=0.05), name  # moved from the configuration
    # The run-up's intervals carry the slow roll's uncertainty (identify.stage_estimates), yet
    # say something: narrower than +-10 % (a width of 20 % of the estimate), the accuracy asked
    # of the estimates themselves; an interval wider than that could not tell an estimate
    # within 10 % of the truth from one outside. (The order track's noise alone gave widths
    # of 0.1 % and 2 %, which the truth lay outside.)
    for name in ("supports.bearing_stiffness", "mesh.zeta_m"):
        e = estimates[name]
        assert (e["ci95_high"] - e["ci95_low"]) / e["estimate"] < 0.20, (name, e)

    windows = list(csv.DictReader(open(folder / "windows.csv")))
    assert [round(float(w["torque_nm"])) for w in windows] == [500, 1500, 3000]
    track = list(csv.DictReader(open(folder / "order_track.csv")))
    peak = max(track, key=lambda r: float(r["te_order1_m"]))
    assert 2700.0 < float(peak["mesh_frequency_hz"]) < 3100.0
    from gear_vibration.config import load_config

    identified = load_config(output)
    assert identified.mesh.stiffness_scale == pytest.approx(estimates["mesh.stiffness_scale"]["estimate"])
    assert identified.supports.bearing_stiffness[1] == pytest.approx(estimates["supports.bearing_stiffness"]["estimate"])


@pytest.mark.parametrize("output", ["-o", "MEASUREMENTS"])
def test_an_identification_output_on_its_recording_is_refused_and_the_recording_kept(output, tmp_path, capsys):
    """-o (the identified YAML) or the tables' folder on the slow roll's own file: refused in
    one line before anything is read or written (it once wrote the YAML over the recording)."""
    bag = tmp_path / "slow_roll.mcap"
    bag.write_bytes(b"a recording nobody may overwrite")
    folder, yaml_out = (tmp_path / "identified", bag) if output == "-o" else (bag, tmp_path / "identified.yaml")
    assert main(["calibrate", str(folder), "--static-bag", str(bag), "--relief", "long", "-o", str(yaml_out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"{output} {bag} is the same file as --static-bag" in err[0]
    assert bag.read_bytes() == b"a recording nobody may overwrite"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["slow_roll.mcap"]
