"""Today's ensemble twin, band alarm and lane-batched sweeps, tried as a hostile new user
would (the style of test_hostile.py): bad input is one line naming it, exit code 2, no
traceback; help is help."""

import pytest

from gear_vibration.cli import main


@pytest.mark.parametrize("command", [["replay"], ["sweep"], ["simulate"], ["report"], ["calibrate"]])
def test_help_of_a_command_with_the_node_settings_prints(command, capsys):
    # a setting's description holds "5-95 % band": argparse %-formats help strings
    assert main(command + ["--help"]) == 0
    out, err = capsys.readouterr()
    assert "usage: gear-vibration" in out and "Traceback" not in err


UNCERTAIN_YAML = ("\nuncertainty:\n  parameters:\n"
                  "    - {name: mesh.zeta_m, estimate: 0.07, lower: 0.01, upper: 0.3}\n"
                  "  spread: [0.2]\n")


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    from gear_vibration.config import DEFAULT_CONFIG
    from support.telemetry import write_rig_bag

    d = tmp_path_factory.mktemp("hostile_ensemble")
    write_rig_bag(d / "rig.mcap", lambda t: 1200.0, lambda t: 1000.0, 0.5)
    (d / "uncertain.yaml").write_text(DEFAULT_CONFIG.read_text() + UNCERTAIN_YAML)
    return d


def _refused(argv, words, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err and len(err.splitlines()) == 1, err
    assert all(w in err for w in words), err


def test_the_band_alarm_without_a_measured_signal_is_refused(inputs, tmp_path, capsys):
    # accepted before: a replay with no alarm at all, where the band alarm was asked for
    _refused(["replay", str(inputs / "rig.mcap"), "-o", str(tmp_path / "out.mcap"), "--config",
              str(inputs / "uncertain.yaml"), "--ensemble", "4", "--residual-alarm", "band", "-q"],
             ["--residual-alarm band", "--measured"], capsys)
    assert not (tmp_path / "out.mcap").exists()


@pytest.mark.parametrize("name, words", [
    ("mesh.zeta_mm", ["'mesh.zeta_mm' is no configuration field", "allowed a field path"]),
    ("mesh", ["'mesh' is not a single number", "allowed"]),
])
def test_an_uncertain_parameter_that_is_no_field_is_said_as_such(name, words, inputs, tmp_path, capsys):
    # said before as "mesh.zeta_mm lower 0.01 is not a valid configuration ... allowed bounds within
    # the field's range": the bounds were blamed for the name
    from gear_vibration.config import DEFAULT_CONFIG

    config = tmp_path / "typo.yaml"
    config.write_text(DEFAULT_CONFIG.read_text() + UNCERTAIN_YAML.replace("mesh.zeta_m,", f"{name},"))
    _refused(["replay", str(inputs / "rig.mcap"), "-o", str(tmp_path / "out.mcap"), "--config", str(config),
              "--ensemble", "4", "-q"], words, capsys)


def test_node_help_prints_the_parameters_and_starts_no_node(capsys):
    # rclpy ignored --help before: the node started and ran until killed
    assert main(["node", "--help"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: gear-vibration node")
    assert "ensemble = 1: members of an ensemble twin" in out and "band_warn = 0.2" in out


def test_a_sweep_over_an_unknown_relief_names_the_option(tmp_path, capsys):
    _refused(["sweep", "speed", "--start", "1000", "--stop", "1100", "--reliefs", "none", "bogus",
              "--cache", str(tmp_path / "cache"), "-o", str(tmp_path / "s.csv")],
             ["--reliefs bogus", "allowed: none, short, long"], capsys)
    assert not (tmp_path / "s.csv").exists()


@pytest.mark.parametrize("fault, kernel", [(False, "on the lane-batched kernel"), (True, "on single-pair kernels")])
def test_an_ensemble_replay_says_its_members_and_their_kernel(fault, kernel, inputs, tmp_path, capsys):
    # a seeded fault: the lane kernel refuses fault tables, so the members step on single-pair
    # kernels; said, and the band still spans the nominal crack's response
    import numpy as np
    from mcap.reader import make_reader
    from rclpy.serialization import deserialize_message

    from gear_vibration_msgs.msg import VibrationSummary, VibrationSummaryBand

    config = tmp_path / "c.yaml"
    crack = "faults:\n  - {type: crack, gear: 1, tooth: 0, level: 0.25}\n" if fault else ""
    config.write_text((inputs / "uncertain.yaml").read_text() + crack)
    out = tmp_path / "e.mcap"
    assert main(["replay", str(inputs / "rig.mcap"), "-o", str(out), "--config", str(config), "--ensemble", "3",
                 "-q"]) == 0
    assert f"ensemble: 3 members, the nominal and 2 drawn, {kernel}" in capsys.readouterr().out
    got = {}
    with open(out, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages():
            got.setdefault(channel.topic, []).append(message.data)
    band = deserialize_message(got["/gear_vibration/summary_band"][-1], VibrationSummaryBand)
    nominal = deserialize_message(got["/gear_vibration/summary"][-1], VibrationSummary)
    p05, p50, p95 = band.mesh_force_peak_to_peak
    assert band.members == 3 and p05 <= p50 <= p95
    # 20 % spread of the mesh damping: the members' p2p lie within 20 % of the nominal's
    assert np.all(np.abs(np.array([p05, p95]) / nominal.mesh_force_peak_to_peak - 1.0) < 0.2)


@pytest.mark.slow
def test_a_segmented_ensemble_replay_says_its_members_and_their_kernel_as_a_serial_one_does(inputs, tmp_path,
                                                                                           capsys):
    # a hostile user's find: the serial replay printed the ensemble line, segments and fleets did not;
    # the fleet table carries it too
    import pandas as pd

    out = tmp_path / "parts"
    assert main(["replay", str(inputs / "rig.mcap"), "--segments", "2", "-o", str(out), "--config",
                 str(inputs / "uncertain.yaml"), "--ensemble", "3", "--workers", "1", "-q"]) == 0
    said = "ensemble: 3 members, the nominal and 2 drawn, on the lane-batched kernel"
    assert said in capsys.readouterr().out
    assert set(pd.read_csv(out / "segments.csv")["ensemble"]) == {said}


@pytest.mark.slow
def test_a_node_with_the_band_alarm_and_no_measured_topic_refuses_to_start(inputs, tmp_path):
    # it started before and ran with no alarm at all
    import subprocess
    import sys

    from conftest import ROOT
    from rosgraph import graph_env, new_domain

    run = subprocess.run([sys.executable, "-m", "gear_vibration", "node", "--ros-args", "-p", "ensemble:=3",
                          "-p", f"config_file:={inputs / 'uncertain.yaml'}", "-p", "residual_alarm:=band",
                          "-p", f"mcap_path:={tmp_path / 'twin.mcap'}"], cwd=ROOT, env=graph_env(new_domain()),
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 2, run.stderr[-2000:]
    assert "residual_alarm = 'band' with measured_topic = ''" in run.stderr and "Traceback" not in run.stderr
    assert list(tmp_path.iterdir()) == []


def test_an_estimate_that_is_not_the_configurations_value_is_refused(inputs, tmp_path, capsys):
    # accepted before: the members drawn about 30 mm, the nominal twin at the config's 24 mm, and
    # the 5-95 % band of p2p force (5666 .. 6849 N at 1200 r/min) lay wholly below the nominal's 7170 N
    from gear_vibration.config import DEFAULT_CONFIG

    config = tmp_path / "apart.yaml"
    config.write_text(DEFAULT_CONFIG.read_text() + "\nuncertainty:\n  parameters:\n"
                      "    - {name: gear_pair.face_width, estimate: 0.03, lower: 0.02, upper: 0.04}\n"
                      "  spread: [0.1]\n")
    _refused(["replay", str(inputs / "rig.mcap"), "-o", str(tmp_path / "out.mcap"), "--config", str(config),
              "--ensemble", "4", "-q"], ["gear_pair.face_width estimate 0.03", "value 0.024", "within 1 %"], capsys)
    assert not (tmp_path / "out.mcap").exists()
