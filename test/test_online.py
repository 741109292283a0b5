"""The twin without ROS: input gate, block stepping, summaries."""

import math

import numpy as np
import pytest

from gear_vibration.core import layout as lay
from gear_vibration.simulation.stepper import Stepper
from gear_vibration.twin.gate import InputGate
from gear_vibration.twin.twin import OnlineTwin
from gear_vibration.units import RPM


def test_input_gate_rejects_and_counts_by_reason():
    gate = InputGate(max_speed=6000 * RPM, max_torque=1e4, stale_after=0.5)
    assert gate.speed(2500 * RPM) and gate.torque(2500.0)
    assert not gate.speed(math.nan) and not gate.torque(math.inf)
    assert not gate.speed(-1.0) and not gate.torque(-1.0)
    assert not gate.speed(7000 * RPM) and not gate.torque(2e4)
    assert not gate.speed(100.0, age=2.0)
    assert gate.speed(100.0, age=0.1)
    assert gate.rejected == {"nan": 1, "inf": 1, "negative": 2, "out_of_range": 2, "stale": 1}
    assert gate.total_rejected == 7 and gate.accepted == 3


def test_blocks_join_into_one_continuous_run(pair):
    """Blocks at constant input equal one long kernel run sampled the same way."""
    twin = OnlineTwin(pair, block_duration=0.01, output_rate=20000.0, initial_torque=2500.0)
    twin.start(3000 * RPM, 2500.0)  # join at the operating point: no ramp in the first block
    blocks = [twin.advance(3000 * RPM, 2500.0) for _ in range(5)]
    joined = np.concatenate([b.force for b in blocks])
    ref = Stepper(pair, 2500.0)
    rows = ref.step(5 * twin.steps, 3000 * RPM, 2500.0, twin.stride).rows
    np.testing.assert_allclose(joined, rows[:, lay.OUT_FORCE], rtol=1e-9, atol=1e-6)
    starts = np.array([b.start_time for b in blocks])
    np.testing.assert_allclose(np.diff(starts), twin.block_duration, rtol=1e-12)


def test_ramp_follows_the_inputs_and_summary_reports_them(pair):
    twin = OnlineTwin(pair, block_duration=0.02, output_rate=10000.0, summary_window=0.2, initial_torque=2500.0)
    for k in range(20):
        twin.advance(2000 * RPM, 2500.0)
    s = twin.summary()
    assert s["speed"] == pytest.approx(2000 * RPM)
    assert s["mesh_frequency"] == pytest.approx(35 * 2000 / 60)
    assert s["mean_force"] == pytest.approx(2500 / pair.geometry.rb1, rel=0.01)
    # Amplitudes of the mesh orders: the first dominates (the stiffness varies at the mesh
    # frequency), and none exceeds (2/pi) p2p, the bound of any harmonic of a signal of that
    # range (a square wave of the same range reaches it).
    orders = s["orders"]
    assert len(orders) == 5 and np.argmax(orders) == 0 and orders[0] > 0.1 * s["p2p_force"]
    assert np.all(orders <= 2 / np.pi * s["p2p_force"])


def test_blowup_in_a_block_is_recovered(pair):
    twin = OnlineTwin(pair, block_duration=0.01, initial_torque=2500.0)
    twin.advance(1000 * RPM, 2500.0)
    twin.inject_blowup()
    bad = twin.advance(1000 * RPM, 2500.0)
    assert bad.blown_up and twin.blowups == 1
    assert np.all(np.isfinite(bad.force))
    good = twin.advance(1000 * RPM, 2500.0)
    assert not good.blown_up and np.all(np.isfinite(good.force))
    assert good.force.mean() == pytest.approx(2500 / pair.geometry.rb1, rel=0.05)


def test_many_blocks_in_one_call_equal_one_call_per_block(pair):
    speeds = np.linspace(2000, 2600, 12) * RPM  # a ramp
    torques = np.linspace(2500, 2300, 12)
    one = OnlineTwin(pair, block_duration=0.01, initial_torque=2500.0)
    many = OnlineTwin(pair, block_duration=0.01, initial_torque=2500.0)
    a = [one.advance(w, t) for w, t in zip(speeds, torques)]
    b = many.advance_many(speeds, torques)
    for x, y in zip(a, b):
        assert np.array_equal(x.force, y.force) and np.array_equal(x.dte, y.dte) and x.start_time == y.start_time
    assert np.array_equal(one.stepper.state, many.stepper.state) and one.stepper.angle == many.stepper.angle
    # a blow-up inside a batch costs one block, as online
    many.inject_blowup()
    c = many.advance_many(speeds[:4], torques[:4])
    assert [blk.blown_up for blk in c] == [True, False, False, False] and many.blowups == 1
