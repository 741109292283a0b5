"""The ensemble twin: member 0 is the nominal twin, the draws follow the configured
covariance, and the band holds the truth as often as it says it does."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gear_vibration.config import ConfigError, load_config, parse_config
from gear_vibration.model.gear_pair import GearPair
from gear_vibration.twin.ensemble import EnsembleTwin, draw_values, member_pairs
from gear_vibration.simulation.lanes import LaneMember
from gear_vibration.twin.twin import OnlineTwin, ensemble_twin

SPEED = 3000 * math.pi / 30  # rad/s
TORQUE = 2500.0              # N m

# Three parameters a calibration leaves uncertain, the stiffness scale and the mesh damping
# correlated (a stiffer mesh fitted with less damping reads the same resonance height).
NAMES = ["mesh.stiffness_scale", "mesh.zeta_m", "supports.bearing_stiffness"]
SD = np.array([0.04, 0.15, 0.10])  # of ln(value): about 4 %, 15 %, 10 %
CORR = np.array([[1.0, -0.5, 0.0], [-0.5, 1.0, 0.2], [0.0, 0.2, 1.0]])
COV = CORR * np.outer(SD, SD)


def _uncertain_config(**uncertainty):
    cfg = load_config()
    data = cfg.model_dump()
    values = [data["mesh"]["stiffness_scale"], data["mesh"]["zeta_m"], data["supports"]["bearing_stiffness"][0]]
    data["uncertainty"] = {
        "parameters": [{"name": n, "estimate": v, "lower": v / 3, "upper": v * 3, "scaling": "log"}
                       for n, v in zip(NAMES, values)],
        **(uncertainty or {"covariance": COV.tolist()}),
    }
    return parse_config(data), np.array(values)


def test_draws_follow_the_covariance_in_log_coordinates():
    cfg, values = _uncertain_config()
    draws = draw_values(cfg, 4000, seed=1)
    logs = np.log(draws)
    # 4000 draws: the sample mean is within 4 standard errors, the covariance within 15 %
    assert np.all(np.abs(logs.mean(axis=0) - np.log(values)) < 4 * SD / math.sqrt(4000))
    assert np.allclose(np.cov(logs.T), COV, rtol=0.15, atol=0.15 * SD.min() ** 2)
    assert draws.min() > 0.0


def test_spreads_by_hand_are_uncorrelated_relative_sds():
    cfg, values = _uncertain_config(spread=[0.02, 0.0, 0.05])
    logs = np.log(draw_values(cfg, 4000, seed=2))
    assert np.allclose(logs.std(axis=0), [0.02, 0.0, 0.05], rtol=0.08, atol=1e-12)
    assert np.all(logs[:, 1] == math.log(values[1]))  # a zero spread keeps the value


@pytest.mark.parametrize("bad, says", [
    ({"covariance": [[1e-3, 0.0], [0.0, 1e-3]]}, "3 x 3"),
    ({"covariance": (COV + np.triu(np.full((3, 3), 1e-4), 1)).tolist()}, "symmetric"),
    ({"covariance": COV.tolist(), "spread": [0.1, 0.1, 0.1]}, "exactly one"),
    ({"spread": [0.1, 0.1]}, "3 parameters"),
    ({"covariance": [[1e-3, 1e-2, 0.0], [1e-2, 1e-3, 0.0], [0.0, 0.0, 1e-3]]}, "positive semi-definite"),
])
def test_a_bad_uncertainty_section_is_refused_in_one_line(bad, says):
    with pytest.raises(ConfigError) as err:
        _uncertain_config(**bad)
    assert says in str(err.value) and "\n" not in str(err.value).strip()


def test_parameters_named_twice_or_with_reversed_or_impossible_bounds_are_refused():
    cfg, values = _uncertain_config(spread=[0.1, 0.1, 0.1])
    data = cfg.model_dump()
    twice = dict(data, uncertainty={**data["uncertainty"], "parameters": [data["uncertainty"]["parameters"][0]] * 2,
                                    "spread": [0.1, 0.1]})
    with pytest.raises(ConfigError, match="more than once"):
        parse_config(twice)
    reversed_ = dict(data["uncertainty"]["parameters"][0], lower=2.0, upper=0.5)
    with pytest.raises(ConfigError, match="lower 2 must be below upper 0.5"):
        parse_config(dict(data, uncertainty={**data["uncertainty"], "parameters": [reversed_], "spread": [0.1]}))
    # bounds beyond what the field allows (mesh.stiffness_scale <= 20): refused before any draw,
    # naming the bound, whatever the seed would have drawn
    wide = dict(data["uncertainty"]["parameters"][0], upper=1000.0)
    cfg_wide = parse_config(dict(data, uncertainty={**data["uncertainty"], "parameters": [wide], "spread": [2.0]}))
    with pytest.raises(ConfigError, match="mesh.stiffness_scale upper 1000 is not a valid configuration"):
        member_pairs(GearPair.from_config(cfg_wide, "long"), 3)


def test_an_ensemble_needs_an_uncertainty_section():
    pair = GearPair.from_config(load_config(), "long")
    with pytest.raises(ConfigError, match="uncertainty"):
        member_pairs(pair, 4)


def _run(twin, blocks: int):
    twin.start(SPEED, TORQUE)
    for _ in range(blocks):
        twin.advance(SPEED, TORQUE)
    return twin.summary()


def _nominal_against_alone(pair, members=3, blocks=3):
    """(ensemble of ``members`` on ``pair``, the twin of ``pair`` alone), both after ``blocks``
    blocks, the last blocks of each."""
    ensemble = ensemble_twin(member_pairs(pair, members, seed=5), dict(summary_window=0.05))
    alone = OnlineTwin(pair, summary_window=0.05)
    for twin in (ensemble, alone):
        twin.start(SPEED, TORQUE)
    for _ in range(blocks):
        a, b = ensemble.advance(SPEED, TORQUE), alone.advance(SPEED, TORQUE)
        assert a.band.members == members and np.all(a.band.force[0] <= a.band.force[2])
    return ensemble, alone, a, b


def test_member_0_is_the_nominal_twin_to_rounding_in_the_lockstep():
    """Member 0 steps in lane 0 of the members' lockstep: it equals the twin without an
    ensemble to rounding (the lane kernel's fused multiply-adds fall elsewhere than the
    single-pair kernel's: test_lanes' 1e-12 of a channel's range), as the drawn members equal
    their own twins. (This was bit for bit while the nominal stepped on its own kernel beside
    the lockstep, which cost a fifth of an ensemble's time: issue 23's 4 simulated s per wall
    s on one core.)"""
    cfg, _ = _uncertain_config()
    ensemble, alone, a, b = _nominal_against_alone(GearPair.from_config(cfg, "long"))
    assert ensemble.lockstep and isinstance(ensemble.nominal.stepper, LaneMember)
    assert np.max(np.abs(a.force - b.force)) < 1e-12 * np.max(np.abs(b.force))
    assert np.max(np.abs(a.dte - b.dte)) < 1e-12 * np.max(np.abs(b.dte))
    assert np.ptp(a.band.force, axis=0).max() > 1.0  # the members differ: a band of width
    s, want = ensemble.summary(), alone.summary()
    assert s["p2p_force"] == pytest.approx(want["p2p_force"], rel=1e-11)
    assert s["band"]["p2p_force"][0] <= s["band"]["p2p_force"][1] <= s["band"]["p2p_force"][2]


@pytest.mark.parametrize("relief, members", [("para", 3), ("long", 9)])
def test_member_0_is_the_nominal_twin_bit_for_bit_on_its_own_kernel(relief, members):
    """A parabolic relief (docs/relief.md) is the single-pair kernel's alone: every member
    steps on its own kernel. With 8 drawn members (or 16, ...) the nominal would take a
    lockstep of its own (8 lanes' cost for one): it steps on its own kernel beside theirs.
    Either way the nominal is exactly the twin without an ensemble."""
    from gear_vibration.model.gear_pair import with_changes

    cfg, _ = _uncertain_config()
    if relief == "para":
        cfg = with_changes(cfg, {"reliefs": {"para": {"shape": "parabolic", "length": 6e-3, "amount": 20e-6}}})
    ensemble, alone, a, b = _nominal_against_alone(GearPair.from_config(cfg, relief), members)
    assert not ensemble.lockstep and not isinstance(ensemble.nominal.stepper, LaneMember)
    assert all(isinstance(m.stepper, LaneMember) for m in ensemble.members[1:]) == (relief == "long")
    assert ensemble.describe().endswith("the nominal on its own" if relief == "long" else "e.g. a seeded fault)")
    assert np.array_equal(a.force, b.force) and np.array_equal(a.dte, b.dte)
    assert ensemble.summary()["p2p_force"] == alone.summary()["p2p_force"]


def test_drawn_members_on_the_lane_kernel_equal_their_own_twins():
    """Members 1..N-1 step in lanes of one lockstep (simulation.lanes.LaneGroup); each equals a
    twin of its pair alone to rounding (the lane kernel's fused multiply-adds fall elsewhere:
    test_lanes' 1e-12 of a channel's range over 4000 steps; here 6 blocks, 1500 steps, under
    a speed and torque ramp), and a member whose state is set apart (a new segment) is
    stepped from that state."""
    cfg, _ = _uncertain_config()
    pairs = member_pairs(GearPair.from_config(cfg, "long"), 4, seed=5)
    ensemble = ensemble_twin(pairs, dict(summary_window=0.05))
    assert all(isinstance(m.stepper, LaneMember) for m in ensemble.members[1:])
    alone = [OnlineTwin(p, summary_window=0.05) for p in pairs[1:]]
    for twin in [ensemble] + alone:
        twin.start(SPEED, TORQUE)
    for k in range(6):
        speed, torque = SPEED * (1.0 + 0.04 * k), TORQUE - 100.0 * k
        block = ensemble.advance(speed, torque)
        for member, twin in zip(block.members[1:], alone):
            want = twin.advance(speed, torque)
            scale = np.max(np.abs(want.force))
            assert np.max(np.abs(member.force - want.force)) < 1e-12 * scale
            assert np.max(np.abs(member.dte - want.dte)) < 1e-12 * np.max(np.abs(want.dte))
    ensemble.members[2].start(SPEED, TORQUE)  # only member 2 joins afresh
    alone[1].start(SPEED, TORQUE)
    block = ensemble.advance(SPEED, TORQUE)
    want = alone[1].advance(SPEED, TORQUE)
    assert np.max(np.abs(block.members[2].force - want.force)) < 1e-12 * np.max(np.abs(want.force))


def test_a_block_that_joins_the_machine_runs_the_lockstep_once_and_each_member_as_alone(monkeypatch):
    """The node's first block joins the machine (BlockPlan.join): every member starts at the
    join's speed and torque, each equal to its own twin run alone to rounding, and the drawn
    members' lockstep runs once for the block, not once a member."""
    from gear_vibration.simulation.lanes import LaneGroup
    from gear_vibration.twin.timeline import BlockPlan

    cfg, _ = _uncertain_config()
    pairs = member_pairs(GearPair.from_config(cfg, "long"), 4, seed=5)
    ensemble = ensemble_twin(pairs, dict(summary_window=0.05))
    alone = [OnlineTwin(p, summary_window=0.05) for p in pairs]
    runs = []
    lockstep = LaneGroup.run
    monkeypatch.setattr(LaneGroup, "run", lambda group, *args: (runs.append(1), lockstep(group, *args)))
    d = ensemble.block_duration
    plans = [BlockPlan(end=(k + 1) * d, origin=0.0, speed=SPEED * (1 + 0.02 * k), torque=TORQUE,
                       join=(SPEED, TORQUE) if k in (0, 2) else None, inject_blowup=False, summary=k == 1,
                       rejected=0) for k in range(3)]
    got = ensemble.run(plans[:1])
    assert len(runs) == 1
    got += ensemble.run(plans[1:])  # a join inside a batch (a replay's restart) alike
    assert len(runs) == 3
    for member, twin in enumerate(alone):
        for (block, _), (want, _) in zip(got, twin.run(plans)):
            scale = np.max(np.abs(want.force))
            assert np.max(np.abs(block.members[member].force - want.force)) < 1e-12 * scale


def test_the_drawn_members_thread_computes_the_same_bits_and_passes_on_its_failure():
    """The drawn members compute on the ensemble's thread beside the nominal (threaded, the
    node's and the replay's) or in the caller's (a Dask task): every member's arithmetic is
    its own, so the blocks and bands agree bit for bit; a drawn member that fails raises in
    the caller, after the nominal's block."""
    cfg, _ = _uncertain_config()
    pairs = member_pairs(GearPair.from_config(cfg, "long"), 4, seed=5)
    threaded, serial = (ensemble_twin(pairs, dict(summary_window=0.05), threaded=t) for t in (True, False))
    for twin in (threaded, serial):
        twin.start(SPEED, TORQUE)
    for k in range(4):
        speeds, torques = [SPEED * (1.0 + 0.03 * k)] * 2, [TORQUE - 50.0 * k] * 2
        for a, b in zip(threaded.advance_many(speeds, torques), serial.advance_many(speeds, torques)):
            for ma, mb in zip(a.members, b.members):
                assert np.array_equal(ma.force, mb.force) and np.array_equal(ma.dte, mb.dte)
            assert np.array_equal(a.band.force, b.band.force)
    assert threaded.summary()["band"]["p2p_force"].tolist() == serial.summary()["band"]["p2p_force"].tolist()
    simulated = threaded.nominal.simulated
    threaded.members[2].stepper = None  # a broken drawn member
    with pytest.raises(AttributeError):
        threaded.advance(SPEED, TORQUE)
    assert threaded.nominal.simulated > simulated  # the nominal's block was computed


def test_meanwhile_runs_once_while_the_drawn_members_compute_and_changes_no_bit(monkeypatch):
    """The node records the block before while the drawn members compute the next
    (EnsembleTwin.run's ``meanwhile``): it runs once, in the caller's thread, at the same time
    as the drawn members' lockstep (which here waits for it: run one after the other, it
    would wait in vain), and the blocks are those of a run without it."""
    import threading

    from gear_vibration.simulation.lanes import LaneGroup
    from gear_vibration.twin.timeline import BlockPlan

    cfg, _ = _uncertain_config()
    pairs = member_pairs(GearPair.from_config(cfg, "long"), 3, seed=5)
    plain, overlapped = (ensemble_twin(pairs, dict(summary_window=0.05)) for _ in range(2))
    d = plain.block_duration
    plans = [BlockPlan(end=(k + 1) * d, origin=0.0, speed=SPEED, torque=TORQUE, join=(SPEED, TORQUE) if k == 0 else None,
                       inject_blowup=False, summary=False, rejected=0) for k in range(2)]
    want = plain.run(plans)
    recorded, waited = threading.Event(), []
    lockstep = LaneGroup.run
    monkeypatch.setattr(LaneGroup, "run", lambda group, *args: (waited.append(recorded.wait(timeout=30)),
                                                                 lockstep(group, *args)))
    calls = []
    got = overlapped.run(plans, meanwhile=lambda: (calls.append(threading.current_thread()), recorded.set()))
    assert calls == [threading.current_thread()] and waited == [True]
    for (a, _), (b, _) in zip(got, want):
        for ma, mb in zip(a.members, b.members):
            assert np.array_equal(ma.force, mb.force) and np.array_equal(ma.dte, mb.dte)


@pytest.mark.slow
def test_the_90_percent_band_holds_a_truth_drawn_alike_90_percent_of_the_time():
    """Truths drawn (by numpy directly, not by the ensemble's code) from the covariance the
    ensemble draws from: the ensemble's 5-95 % band of peak-to-peak mesh force holds the
    truth's in 90 +- 7 % of 100 trials. 200 members put the band's own coverage within about
    +-2 % of 90 %; 100 trials add a binomial +-3 %: +-7 % is two standard deviations."""
    cfg, values = _uncertain_config()
    pair = GearPair.from_config(cfg, "none")
    ensemble = ensemble_twin(member_pairs(pair, 200, seed=11), dict(summary_window=0.05))
    band = _run(ensemble, 4)["band"]["p2p_force"]
    rng = np.random.default_rng(12345)
    truths = np.exp(rng.multivariate_normal(np.log(values), COV, size=100))
    inside = 0
    for row in truths:
        data = cfg.model_dump()
        data["mesh"]["stiffness_scale"], data["mesh"]["zeta_m"] = row[0], row[1]
        ratio = data["supports"]["bearing_stiffness"][1] / data["supports"]["bearing_stiffness"][0]
        data["supports"]["bearing_stiffness"] = (row[2], row[2] * ratio)
        data["solver"]["time_step"] = pair.dt
        truth = OnlineTwin(GearPair.from_config(parse_config(data), "none"), summary_window=0.05)
        inside += band[0] <= _run(truth, 4)["p2p_force"] <= band[2]
    assert 83 <= inside <= 97, f"band {band[0]:.0f} .. {band[2]:.0f} N held {inside} of 100 truths"


def _topic_messages(path):
    from mcap.reader import make_reader

    out = {}
    with open(path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages():
            out.setdefault(channel.topic, []).append(message.data)
    return out


def _assert_agree(got, want, rel: float) -> None:
    """Every field of two messages alike, but the real-time factor (a wall-clock figure):
    whole numbers, text and the header equal, floating-point fields within ``rel`` of the
    field's largest magnitude."""
    for f in want.get_fields_and_field_types():
        if f == "real_time_factor":
            continue
        a, b = getattr(got, f), getattr(want, f)
        if f == "header" or not np.issubdtype(np.asarray(b).dtype, np.floating):
            assert str(a) == str(b), f
        else:
            a, b = np.asarray(a), np.asarray(b)
            assert np.max(np.abs(a - b), initial=0.0) <= rel * np.max(np.abs(b), initial=0.0), f


UNCERTAIN_YAML = ("\nuncertainty:\n  parameters:\n"
                  "    - {name: mesh.zeta_m, estimate: 0.07, lower: 0.01, upper: 0.3}\n"
                  "    - {name: supports.bearing_stiffness, estimate: 1.0e9, lower: 1.0e8, upper: 1.0e10}\n"
                  "  spread: [0.3, 0.2]\n")


@pytest.mark.slow
def test_the_node_with_an_ensemble_publishes_a_band_with_every_block_and_summary(tmp_path):
    import time

    from rclpy.serialization import deserialize_message

    from gear_vibration.config import DEFAULT_CONFIG
    from gear_vibration_msgs.msg import MeshPredictionBand
    from rosgraph import new_domain, start, stop, wait_for_log

    config = tmp_path / "uncertain.yaml"
    config.write_text(DEFAULT_CONFIG.read_text() + UNCERTAIN_YAML)
    domain, mcap = new_domain(), tmp_path / "twin.mcap"
    node = start(["node", "--ros-args", "-p", f"mcap_path:={mcap}", "-p", f"config_file:={config}",
                  "-p", "ensemble:=3", "-p", "max_lag:=30.0"], domain, tmp_path / "node.log")
    assert wait_for_log(tmp_path / "node.log", "twin of", 300), (tmp_path / "node.log").read_text()
    time.sleep(1.0)  # discovery
    rig = start(["rig", "--profile", "constant", "--speed", "1500", "--torque", "2000", "--duration", "3"],
                domain, tmp_path / "rig.log")
    assert rig.wait(timeout=30) == 0
    time.sleep(0.5)
    assert stop(node) == 0
    assert "ensemble: 3 members, the nominal and 2 drawn, on the lane-batched kernel" in (tmp_path / "node.log").read_text()
    got = _topic_messages(mcap)
    assert len(got["/gear_vibration/prediction_band"]) == len(got["/gear_vibration/prediction"]) > 40
    assert len(got["/gear_vibration/summary_band"]) == len(got["/gear_vibration/summary"]) > 0
    band = deserialize_message(got["/gear_vibration/prediction_band"][-1], MeshPredictionBand)
    assert band.members == 3 and np.all(np.array(band.mesh_force_p05) <= np.array(band.mesh_force_p95))


@pytest.mark.slow
def test_a_replay_with_an_ensemble_adds_bands_and_keeps_the_nominal_predictions(tmp_path):
    from rclpy.serialization import deserialize_message

    from gear_vibration.cli import main
    from gear_vibration.config import DEFAULT_CONFIG
    from gear_vibration_msgs.msg import MeshPredictionBand, MeshPredictionBlock, VibrationSummary, VibrationSummaryBand
    from support.telemetry import write_rig_bag

    config = tmp_path / "uncertain.yaml"
    config.write_text(DEFAULT_CONFIG.read_text() + UNCERTAIN_YAML)
    bag = write_rig_bag(tmp_path / "rig.mcap", lambda t: 2000.0 + 500.0 * t, lambda t: 2000.0, 1.0)
    common = ["replay", str(bag), "--config", str(config), "--speed", "/rig/speed", "--torque", "/rig/torque"]
    assert main(common + ["-o", str(tmp_path / "alone.mcap")]) == 0
    assert main(common + ["-o", str(tmp_path / "ensemble.mcap"), "--ensemble", "4", "--rrd", str(tmp_path / "e.rrd")]) == 0
    alone, ensemble = _topic_messages(tmp_path / "alone.mcap"), _topic_messages(tmp_path / "ensemble.mcap")
    # the nominal predictions and summaries are the twin's without an ensemble, to rounding (the
    # nominal steps in the lockstep: test_member_0_is_the_nominal_twin_to_rounding_in_the_lockstep;
    # over this second between 1e-12 and 1e-11 of a field's largest magnitude; compared decoded: rclpy's CDR leaves its alignment padding unset)
    for topic, kind in (("/gear_vibration/prediction", MeshPredictionBlock), ("/gear_vibration/summary", VibrationSummary)):
        assert len(ensemble[topic]) == len(alone[topic])
        for a, b in zip(ensemble[topic], alone[topic]):
            _assert_agree(deserialize_message(a, kind), deserialize_message(b, kind), 1e-9)
    assert "/gear_vibration/prediction_band" not in alone
    assert len(ensemble["/gear_vibration/prediction_band"]) == len(ensemble["/gear_vibration/prediction"])
    assert len(ensemble["/gear_vibration/summary_band"]) == len(ensemble["/gear_vibration/summary"])
    last = deserialize_message(ensemble["/gear_vibration/prediction_band"][-1], MeshPredictionBand)
    nominal = deserialize_message(ensemble["/gear_vibration/prediction"][-1], MeshPredictionBlock)
    assert last.members == 4 and len(last.mesh_force_p05) == len(nominal.mesh_force)
    low, high = np.array(last.mesh_force_p05), np.array(last.mesh_force_p95)
    assert np.all(low <= high) and (high - low).max() > 10.0  # N: 30 % damping, 20 % bearing spread
    # the mean force is the torque's, T/rb1, in every member: the band is narrow about it
    assert abs(np.mean(last.mesh_force_p50) - np.mean(nominal.mesh_force)) < 0.02 * np.mean(nominal.mesh_force)
    summary = deserialize_message(ensemble["/gear_vibration/summary_band"][-1], VibrationSummaryBand)
    assert summary.members == 4
    assert summary.mesh_force_peak_to_peak[0] <= summary.mesh_force_peak_to_peak[1] <= summary.mesh_force_peak_to_peak[2]
    assert all(lo <= hi for lo, hi in zip(summary.mesh_order_amplitudes_p05, summary.mesh_order_amplitudes_p95))
    # Rerun draws the band: the 10 ms envelope of its edges over the 1 s, each order's edges per summary
    from support.rerun_read import read_series

    rows = read_series(tmp_path / "e.rrd")
    assert 95 <= rows["/mesh/force_kN/band"] <= 105 and 95 <= rows["/mesh/dte_um/band"] <= 105
    assert rows["/orders/amplitude_kN/1/band"] == len(ensemble["/gear_vibration/summary"]) + 1  # + its style
