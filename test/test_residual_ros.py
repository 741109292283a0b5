"""The measured-vs-predicted loop over real DDS: the twin node and the simulated rig as
processes, the rig publishing a truth sensor; and the offline replay of the node's recording.

Speed and torque come stamped (sensor_msgs/JointState): the measured signal's angle is
integrated from the speed at its stamps, which a busy machine does not jitter. The gear pair of these runs is the shipped one with a coarser time step (solver settings
only; twin and truth share it), so that two real-time kernels fit on a shared test machine;
``max_lag`` is long so that a busy machine makes the node late (overruns) but never skip,
which the replay could not reproduce.
"""

import math
import time
from pathlib import Path

import numpy as np
import pytest
from rosgraph import ROOT, listener, new_domain, start, stop, wait_for_log

from gear_vibration.cli import main as cli_main
from gear_vibration.twin.settings import node_parameters

SHARED_CONFIG = Path(ROOT) / "config" / "gear_pair.yaml"


def _coarse_config(tmp_path) -> Path:
    """The shipped pair with a step for 2000 r/min and 20 steps per highest period (~13 us)."""
    text = SHARED_CONFIG.read_text()
    text = text.replace("max_speed: 5000 rpm", "max_speed: 2000 rpm")
    text = text.replace("steps_per_highest_period: 40", "steps_per_highest_period: 20")
    path = tmp_path / "pair.yaml"
    path.write_text(text)
    return path


def _truth_file(tmp_path, config: Path) -> Path:
    path = tmp_path / "truth.yaml"
    shipped = (Path(ROOT) / "config" / "rig_truth.yaml").read_text()
    text = shipped.replace('config_file: ""', f'config_file: "{config}"').replace("noise: 0.0 ", "noise: 0.02")
    assert f'config_file: "{config}"' in text and "noise: 0.02" in text
    path.write_text(text)
    return path


def _run(tmp_path, rig_args, duration, node_args=(), config=None):
    """Node and rig on a private domain; returns (residual messages, diagnostics, mcap path).
    ``node_args``: more of the node's ``-p`` arguments; ``config``: the twin's pair (default
    the coarse one, which the truth always uses)."""
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    from gear_vibration_msgs.msg import VibrationResidual

    truth_config = _coarse_config(tmp_path)
    config = config or truth_config
    mcap = tmp_path / "twin.mcap"
    domain = new_domain()
    with listener(domain) as ls:
        residuals = []
        ls.node.create_subscription(VibrationResidual, "/gear_vibration/residual", residuals.append,
                                    QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE))
        node = start(["node", "--ros-args", "-p", f"config_file:={config}", "-p", "measured_topic:=/rig/measured",
                      "-p", f"mcap_path:={mcap}", "-p", "max_lag:=30.0", "-p", "input_type:=joint_state",
                      "-p", "speed_unit:=rad/s", *node_args], domain, tmp_path / "node.log")
        try:
            assert wait_for_log(tmp_path / "node.log", "twin of", 120), (tmp_path / "node.log").read_text()
            time.sleep(1.0)
            rig = start(["rig", "--joint-state", "--measured", "--truth", str(_truth_file(tmp_path, truth_config)), "--duration",
                         str(duration), *rig_args], domain, tmp_path / "rig.log")
            rig.wait(timeout=duration + 120)
            # the node may be late on a busy machine: let it work through what it received
            ls.wait_for(lambda: residuals and residuals[-1].header.stamp.sec > 0
                        and not any(r.valid for r in residuals[-3:]), timeout=60)
        finally:
            rc = stop(node, timeout=60)
        assert rc == 0, (tmp_path / "node.log").read_text()[-3000:]
        diags = [s for d in ls.diagnostics for s in d.status if s.name == "gear_vibration: residual"]
        return residuals, diags, mcap


def _level(status) -> int:
    return status.level[0] if isinstance(status.level, bytes) else int(status.level)


@pytest.mark.slow
def test_same_pair_with_2_percent_noise_stays_under_5_percent_over_a_run_up_and_replays_exactly(tmp_path):
    residuals, diags, mcap = _run(tmp_path, ["--profile", "runup", "--start", "600", "--speed", "1800",
                                             "--ramp", "8", "--torque", "2500"], 9.0)
    valid = [r for r in residuals if r.valid]
    assert len(valid) >= 10, [(r.valid, r.residual) for r in residuals]
    speeds = [r.speed * 30 / math.pi for r in valid]
    assert max(speeds) - min(speeds) > 500 and max(speeds) > 1500  # the windows span the run-up
    assert max(r.residual for r in valid) < 0.05, [round(r.residual, 4) for r in valid]
    assert all(r.level == 0 for r in residuals)
    # no WARN on /diagnostics (STALE, 3: no measured data once the rig has stopped)
    assert diags and all(_level(s) in (0, 3) for s in diags)

    # the replay of the node's recording gives the same residual messages (same windows)
    out = tmp_path / "replay.mcap"
    rrd = tmp_path / "replay.rrd"
    assert cli_main(["replay", str(mcap), "-o", str(out), "--config", str(_coarse_config(tmp_path)),
                     "--speed", "/joint_states:velocity[0]", "--torque", "/joint_states:effort[0]",
                     "--speed-unit", "rad/s", "--measured", "/rig/measured", "--rrd", str(rrd), "-q"]) == 0
    node_msgs = _read_residuals(mcap)
    replay_msgs = _read_residuals(out)
    assert len(replay_msgs) >= len(valid)
    # Rerun, read back with rerun's own reader: measured beside predicted per mesh order, and
    # the residual, one row per valid window (+ the static series style)
    from support.rerun_read import read_series

    rows = read_series(rrd)
    n_valid = sum(m.valid for m in replay_msgs.values())
    for entity in ("/residual/orders/1/measured", "/residual/orders/1/predicted", "/residual/relative"):
        assert rows[entity] == n_valid + 1, (entity, rows.get(entity))
    for stamp, r in replay_msgs.items():
        n = node_msgs[stamp]  # every window of the replay is one of the node's
        assert (r.valid, r.revolutions, r.measured_samples, r.level) == (n.valid, n.revolutions, n.measured_samples, n.level)
        for name in ("orders", "measured_amplitude", "predicted_amplitude", "coherence", "amplitude_ratio"):
            np.testing.assert_allclose(getattr(r, name), getattr(n, name), rtol=1e-9, atol=0)
        for name in ("residual", "mesh_residual", "sideband_residual", "window", "speed"):
            assert getattr(r, name) == pytest.approx(getattr(n, name), rel=1e-9, abs=0), name
    # the condition indicators of each window: on their topic, the node's and the replay's alike,
    # near 3 for this healthy pair's fourth-moment ones (FM4 of a Gaussian difference signal), and
    # in Rerun (one row per window with a whole revolution of gear 1, + the style)
    node_ind, replay_ind = _read_indicators(mcap), _read_indicators(out)
    assert replay_ind and set(replay_ind) <= set(node_ind)
    for stamp, r in replay_ind.items():
        n = node_ind[stamp]
        assert list(r.gear) == list(n.gear) and list(r.revolutions) == list(n.revolutions)
        np.testing.assert_allclose(r.fm4, n.fm4, rtol=1e-9)
    fm4 = [m.fm4[list(m.gear).index(1)] for m in replay_ind.values() if 1 in m.gear]
    assert 2.0 < np.median(fm4) < 4.5, fm4
    assert rows["/indicators/gear1/fm4"] == len(fm4) + 1


@pytest.mark.slow
def test_the_band_alarm_of_an_ensemble_node_says_its_mode_and_figures_and_replays_exactly(tmp_path):
    """The node with ensemble:=3 and residual_alarm:=band against the same pair: /diagnostics
    names the mode and carries the band's figures (VibrationResidual has no fields for them),
    the level is OK, and the replay with the same ensemble gives the same levels."""
    from test_ensemble import UNCERTAIN_YAML

    config = tmp_path / "uncertain.yaml"
    config.write_text(_coarse_config(tmp_path).read_text() + UNCERTAIN_YAML)
    residuals, diags, mcap = _run(tmp_path, ["--profile", "constant", "--speed", "1200", "--torque", "2500"], 4.0,
                                  ["-p", "ensemble:=3", "-p", "residual_alarm:=band"], config)
    valid = [r for r in residuals if r.valid]
    assert len(valid) >= 4 and all(r.level == 0 for r in residuals)
    figures = [dict((kv.key, kv.value) for kv in s.values) for s in diags]
    assert figures and all(f["residual_alarm"] == "band" for f in figures)
    with_band = [f for f in figures if "band_exceedance" in f]
    assert with_band and all(f["band_members"] == "3" and f["band_orders"] == str(len(valid[-1].orders))
                             for f in with_band)
    settings = node_parameters()
    assert all(float(f["band_exceedance"]) < settings["band_warn"] for f in with_band)
    assert {s.message for s in diags if _level(s) == 0} <= {"measured within the ensemble's band", "no residual yet"}
    out = tmp_path / "replay.mcap"
    assert cli_main(["replay", str(mcap), "-o", str(out), "--config", str(config), "--ensemble", "3",
                     "--residual-alarm", "band", "--speed", "/joint_states:velocity[0]",
                     "--torque", "/joint_states:effort[0]", "--speed-unit", "rad/s", "--measured", "/rig/measured",
                     "-q"]) == 0
    node_msgs, replay_msgs = _read_residuals(mcap), _read_residuals(out)
    assert sum(m.valid for m in replay_msgs.values()) >= len(valid) - 1
    for stamp, r in replay_msgs.items():
        assert (r.valid, r.level) == (node_msgs[stamp].valid, node_msgs[stamp].level)
        assert r.residual == pytest.approx(node_msgs[stamp].residual, rel=1e-9, abs=0)


def _read_indicators(path) -> dict:
    from rclpy.serialization import deserialize_message

    from gear_vibration.io.bag import iter_raw
    from gear_vibration_msgs.msg import ConditionIndicators

    return {(m.header.stamp.sec, m.header.stamp.nanosec): m
            for m in (deserialize_message(d, ConditionIndicators) for _, _, d in iter_raw(path, ["/gear_vibration/indicators"]))}


def _read_residuals(path) -> dict:
    from rclpy.serialization import deserialize_message

    from gear_vibration.io.bag import iter_raw
    from gear_vibration_msgs.msg import VibrationResidual

    out = {}
    for _, _, data in iter_raw(path, ["/gear_vibration/residual"]):
        m = deserialize_message(data, VibrationResidual)
        out[(m.header.stamp.sec, m.header.stamp.nanosec)] = m
    return out


@pytest.mark.slow
def test_a_tooth_40_percent_softer_raises_warn_within_three_windows_and_clears(tmp_path):
    fault_from, fault_until = 5.0, 8.5  # DDS discovery on a busy host can take 3 s
    residuals, diags, _ = _run(tmp_path, ["--profile", "constant", "--speed", "1200", "--torque", "2500",
                                          "--fault-tooth", "0:0.6", "--fault-from", str(fault_from),
                                          "--fault-until", str(fault_until)], 13.0)
    rig_log = (tmp_path / "rig.log").read_text()
    t0 = float(rig_log.split("first sample at ")[1].split()[0])
    end = [r.header.stamp.sec + r.header.stamp.nanosec * 1e-9 - t0 for r in residuals]
    valid = [(e, r) for e, r in zip(end, residuals) if r.valid]
    before = [r for e, r in valid if e < fault_from]
    after_on = [r for e, r in zip(end, residuals) if e > fault_from + 0.5][:3]  # the first three windows of the fault
    during = [r for e, r in valid if fault_from + 0.5 < e <= fault_until]
    late = [r for e, r in valid if e > fault_until + 1.5]
    warn = node_parameters()["residual_warn"]
    assert before and all(r.residual < warn for r in before)
    assert any(r.level == 1 for r in after_on), [(round(r.residual, 3), r.level) for r in after_on]
    assert all(r.residual > warn and r.sideband_residual > r.mesh_residual for r in during)
    assert any(_level(s) == 1 for s in diags)  # /diagnostics says WARN
    compared = [s for s in diags if _level(s) != 3]  # STALE: the rig has stopped, no measured data
    assert late and late[-1].level == 0 and _level(compared[-1]) == 0  # back to the same pair: cleared


def test_replay_refuses_a_bag_without_the_measured_topic_with_its_listing(tmp_path, capsys):
    from support.telemetry import write_rig_bag

    bag = write_rig_bag(tmp_path / "rig.mcap", lambda t: 1200.0, lambda t: 2500.0, 1.0)
    rc = cli_main(["replay", str(bag), "-o", str(tmp_path / "out.mcap"), "--measured", "/rig/measured", "-q"])
    err = capsys.readouterr().err
    assert rc == 2
    assert "has no topic /rig/measured; it holds:" in err
    for topic in ("/rig/speed  [std_msgs/msg/Float64]  200 messages", "/rig/torque", "/chatter", "/rig/temperature"):
        assert topic in err
    assert "Traceback" not in err and not (tmp_path / "out.mcap").exists()


@pytest.mark.parametrize("args, words", [
    (["-p", "measured_type:=no_such_pkg/msg/Signal"], ["measured_type 'no_such_pkg/msg/Signal': not found"]),
    (["-p", "measured_unit:=um", "-p", "measured_output:=mesh_force"],
     ["measured unit 'um' is not a unit of mesh_force: allowed N, kN"]),
    (["-p", "residual_warn:=0.5", "-p", "residual_error:=0.2"], ["warn 0.5, error 0.2: allowed 0 < warn < error"]),
    (["-p", "residual_alarm:=band"], ["residual_alarm = 'band' with ensemble = 1", "allowed: ensemble 2 .. 256"]),
])
@pytest.mark.slow
def test_bad_measured_parameters_refuse_to_start_with_one_line(tmp_path, args, words):
    node = start(["node", "--ros-args", "-p", "measured_topic:=/rig/measured", *args], new_domain(),
                 tmp_path / "node.log")
    assert node.wait(timeout=60) == 2
    log = (tmp_path / "node.log").read_text()
    refusals = [line for line in log.splitlines() if "refusing to start" in line]
    assert len(refusals) == 1 and all(w in refusals[0] for w in words), log
    assert "Traceback" not in log


def test_measured_samples_from_any_message_type_by_name_and_field_path():
    from gear_vibration.io.bag import BagError
    from gear_vibration.io.measured import MeasuredSource
    from gear_vibration.ros.measured import message_type

    signal_type = message_type("gear_vibration_msgs/msg/SampledSignal")
    msg = signal_type(sample_period=1e-3, data=[1.0, 2.0, 3.0])
    msg.header.stamp.sec, msg.header.stamp.nanosec = 100, 500_000_000
    block = MeasuredSource(field="data", period_field="sample_period", scale=1e-6).block(msg, 200.0)
    assert block.times == pytest.approx([100.5, 100.501, 100.502])  # stamped: the first sample's time
    assert block.values == pytest.approx([1e-6, 2e-6, 3e-6])

    array = message_type("std_msgs/msg/Float64MultiArray")(data=[4.0, 5.0])
    block = MeasuredSource(field="data", sample_period=0.01).block(array, 7.0)
    assert block.times == pytest.approx([6.99, 7.0])  # no header: received with its last sample

    scalar = message_type("std_msgs/Float64")(data=9.5)
    block = MeasuredSource(field="data").block(scalar, 3.0)
    assert block.times.tolist() == [3.0] and block.values.tolist() == [9.5]
    with pytest.raises(BagError, match="no field 'sample_period'"):
        MeasuredSource(field="data", period_field="sample_period").block(array, 1.0)
    with pytest.raises(ValueError, match="allowed the form pkg/msg/Type"):
        message_type("Float64")
