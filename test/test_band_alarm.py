"""The band alarm (residual_alarm band, twin/residual.py): the measured order amplitudes
against the ensemble's band of the members' predicted ones, widened by the measurement's
noise. A truth drawn from the ensemble's own uncertainty stays inside; a truth beyond its
spread (a stiffer mesh, a cracked tooth) is outside; without an ensemble the mode is refused.
"""

import math

import numpy as np
import pytest

from gear_vibration.config import ConfigError, load_config, parse_config
from gear_vibration.model.gear_pair import GearPair
from gear_vibration.twin.residual import ERROR, OK, WARN, band_exceedance, compare
from gear_vibration.units import RPM

from test_residual import Z1, _runup, _signal

# The ensemble's uncertainty: the mesh stiffness and damping a calibration leaves open,
# given as spreads by hand (standard deviations of ln(value)): 5 % and 20 %.
NAMES = ["mesh.stiffness_scale", "mesh.zeta_m"]
SPREAD = np.array([0.05, 0.20])
OUTPUT = "bearing_force_y1"  # a load cell at gear 1's bearing (N)
SPEED, TORQUE = 1200 * RPM, 2500.0  # rad/s, N m


def _uncertain_config():
    data = load_config().model_dump()
    values = np.array([data["mesh"]["stiffness_scale"], data["mesh"]["zeta_m"]])
    data["uncertainty"] = {"parameters": [{"name": n, "estimate": v, "lower": v / 3, "upper": v * 3, "scaling": "log"}
                                          for n, v in zip(NAMES, values)], "spread": SPREAD.tolist()}
    return parse_config(data), values


# -- the exceedance and the margin, closed form and with noise ----------------------------------

def test_the_exceedance_is_zero_inside_the_widened_band_and_the_rms_distance_outside_it():
    low, high, margin = np.array([1.0, 2.0, 0.0]), np.array([2.0, 3.0, 0.5]), np.array([0.1, 0.1, 0.2])
    inside, widths = band_exceedance([0.95, 3.05, 0.7], low, high, margin, norm=4.0)
    assert inside == 0.0 and not widths.any()
    # 0.4 below a band 1.2 wide, 0.3 above one 1.2 wide, inside the third: rms of widths over 3 orders
    e, widths = band_exceedance([0.5, 3.4, 0.7], low, high, margin, norm=4.0)
    assert e == pytest.approx(math.sqrt(((0.4 / 1.2) ** 2 + (0.3 / 1.2) ** 2) / 3), rel=1e-12)
    assert widths == pytest.approx([0.4 / 1.2, 0.3 / 1.2, 0.0], rel=1e-12)
    # members that agree and no noise: the width is the floor, 1e-3 of the prediction (4e-3)
    e, _ = band_exceedance([1.01], np.array([1.0]), np.array([1.0]), np.array([0.0]), norm=4.0)
    assert e == pytest.approx(0.01 / 4e-3, rel=1e-12)


def _compare_with_members(member_parts, measured_parts, noise=0.0, seed=0, blown_up=()):
    """test_residual's run-up, with an ensemble whose members' predictions are ``member_parts``
    (those of ``blown_up`` NaN from 0.3 s on, as the tracker gives a member whose block blew up)."""
    t_k = np.arange(0.0, 0.525, 0.025)
    w_k, _ = _runup(t_k)
    t = np.arange(1e-4, 0.5, 1e-4)
    theta = _runup(t)[1]
    members = np.stack([_signal(theta, parts) for parts in member_parts])
    members[list(blown_up), int(0.3 / 1e-4):] = np.nan
    x_m = _signal(theta, measured_parts) + noise * np.random.default_rng(seed).standard_normal(t.size)
    return compare(0.5, 0.5, (t_k, w_k), (t, members[0], 1e-4), (t, x_m, 1e-4), z1=Z1, mesh_orders=2,
                   sidebands=10, output="dte", unit="m", members=members)


def test_the_band_spans_the_members_and_holds_the_measured_amplitudes_through_noise():
    """Members with mesh order 1 of amplitude 1.8 .. 2.2: the band's 5-95 % edges are those of
    the members' amplitudes; a measured 2.1 under noise is inside. The noise margin sqrt(2 N)
    keeps the 40 orders the signal does not hold inside the (zero-width) band in all but a
    few: exp(-3) = 5 % each by the margin's closed form (15 of 240 measured over 6 noise seeds)."""
    amplitudes = np.linspace(1.8, 2.2, 21)
    members = [{Z1: (a, 0.3), 2 * Z1: (0.5, 2.0)} for a in amplitudes]
    outside, orders = 0, 0
    for seed in range(6):
        r = _compare_with_members(members, {Z1: (2.1, 0.3), 2 * Z1: (0.5, 2.0)}, noise=1.0, seed=seed)
        mesh1 = list(np.round(r.orders, 9)).index(1.0)
        assert r.band_members == 21
        assert r.band_low[mesh1] == pytest.approx(np.percentile(amplitudes, 5), rel=2e-3)
        assert r.band_high[mesh1] == pytest.approx(np.percentile(amplitudes, 95), rel=2e-3)
        assert r.measured[mesh1] > r.band_low[mesh1] - r.band_margin[mesh1]
        assert r.measured[mesh1] < r.band_high[mesh1] + r.band_margin[mesh1]
        free = r.band_high < 0.01  # leakage of the mesh orders through the run-up only
        outside += int(np.sum(free & (r.measured > r.band_margin)))
        orders += int(free.sum())
    assert orders == 6 * 40
    assert outside / orders < 0.09  # 5 % expected: 12 of 240, binomial sd 3.4 orders; 0.09 is 21


def test_a_member_that_blew_up_is_left_out_of_the_band():
    members = [{Z1: (a, 0.3)} for a in (1.9, 2.0, 2.1, 9.0)]
    r = _compare_with_members(members, {Z1: (2.0, 0.3)}, blown_up=[3])
    mesh1 = list(np.round(r.orders, 9)).index(1.0)
    assert r.band_members == 3 and r.band_high[mesh1] < 2.2 and r.exceedance == 0.0


def test_an_order_no_member_predicts_is_outside_by_its_amplitude_less_the_margin():
    members = [{Z1: (a, 0.3)} for a in (1.9, 2.0, 2.1)]
    r = _compare_with_members(members, {Z1: (2.0, 0.3), Z1 + 3: (0.4, 1.0)})
    i = list(np.round(r.orders * Z1).astype(int)).index(Z1 + 3)
    assert r.orders_outside == 1 and r.band_margin[i] < 0.01  # no noise: the margin is the leakage alone
    width = max(2 * r.band_margin[i], 1e-3 * r.predicted.max())
    assert r.exceedance == pytest.approx((0.4 - r.band_margin[i]) / width / math.sqrt(r.orders.size), rel=1e-2)


# -- refused without an ensemble ---------------------------------------------------------------

def test_the_band_alarm_without_an_ensemble_is_refused_in_one_line(tmp_path):
    from gear_vibration.cli import main
    from gear_vibration.twin.settings import TwinSettings
    from support.telemetry import write_rig_bag

    with pytest.raises(ConfigError) as err:
        TwinSettings.defaults(residual_alarm="band")
    message = str(err.value)
    assert "residual_alarm = 'band' with ensemble = 1" in message and "allowed" in message and "\n" not in message
    assert TwinSettings.defaults(residual_alarm="band", ensemble=4).residual_alarm == "band"
    bag = write_rig_bag(tmp_path / "rig.mcap", lambda t: 1200.0, lambda t: 2000.0, 0.5)
    args = ["replay", str(bag), "-o", str(tmp_path / "out.mcap"), "--speed", "/rig/speed", "--torque", "/rig/torque"]
    assert main(args + ["--residual-alarm", "band"]) == 2
    assert not (tmp_path / "out.mcap").exists()


def test_a_band_tracker_refuses_blocks_without_members():
    from gear_vibration.twin.residual import build_tracker
    from gear_vibration.twin.settings import TwinSettings
    from gear_vibration.twin.twin import build_twin

    settings = TwinSettings.defaults()
    twin, timeline = build_twin(GearPair.from_config(None, settings.relief), settings)
    tracker = build_tracker(TwinSettings.defaults(residual_alarm="band", ensemble=2), twin)
    twin.start(SPEED, TORQUE)
    block = twin.advance(SPEED, TORQUE)
    plan = type("Plan", (), {"join": None, "origin": 0.0, "measured": [], "speeds": []})()
    with pytest.raises(ValueError, match="residual_alarm band: the twin is no ensemble"):
        tracker.add(plan, block, None)


# -- the whole loop: truth sensor, timeline, ensemble twin, tracker -------------------------------

MEMBERS = 8


def _band_loop(changes=None, faults=(), duration=2.5):
    """Residuals of a constant-speed run: an ensemble of MEMBERS against a truth with the
    config ``changes`` and ``faults``, 2 % sensor noise, on the band alarm."""
    from support.residual_loop import run_loop

    from gear_vibration.twin.settings import TwinSettings
    from gear_vibration.twin.truth import TruthSensor, TruthSpec
    from gear_vibration.twin.twin import build_twin

    cfg, _ = _uncertain_config()
    settings = TwinSettings.defaults(residual_alarm="band", ensemble=MEMBERS, measured_output=OUTPUT)
    twin, timeline = build_twin(GearPair.from_config(cfg, settings.relief), settings)
    spec = TruthSpec.load(None, noise=0.02, output=OUTPUT, changes=changes or {}, faults=list(faults))
    truth = TruthSensor(spec, *spec.pairs(settings.relief), twin.block_duration)
    results = run_loop(twin, timeline, settings, truth, lambda t: SPEED, TORQUE, duration, faulty_between=(0.0, 1e9))
    return settings, [r for r in results if r.valid]


def test_loop_the_nominal_truth_is_inside_the_band_where_the_residual_is_not_zero():
    settings, valid = _band_loop()
    assert len(valid) >= 3 and all(r.alarm == "band" and r.band_members == MEMBERS for r in valid)
    assert all(r.level == OK for r in valid)
    # the residual (0.004) is the noise and the loop's timing: the margin holds nearly all of it,
    # a few orders of 175 are outside by a fraction of their band's width (0.01 .. 0.02 measured)
    assert all(r.exceedance < 0.15 * settings.band_warn and r.orders_outside < 20 for r in valid)
    assert all(r.residual > 0.003 for r in valid)  # not inside by being equal


def _crack(level):
    return [{"type": "crack", "gear": 1, "tooth": 0, "level": level}]


@pytest.mark.parametrize("changes, faults, level", [
    ({"mesh.stiffness_scale": 1.15}, [], OK),       # 2.8 standard deviations: a machine the ensemble allows
    ({"mesh.stiffness_scale": 1.5}, [], WARN),      # 8 standard deviations
    ({}, _crack(0.25), WARN),                       # no member has a crack: sidebands outside
    ({}, _crack(0.5), ERROR),
])
def test_loop_a_truth_beyond_the_spread_is_outside_the_band(changes, faults, level):
    settings, valid = _band_loop(changes, faults)
    assert len(valid) >= 3
    thresholds = [0.0, settings.band_warn, settings.band_error, math.inf]
    # every window in the level's range, at least 20 % (of the threshold) clear of either end
    assert all(1.2 * thresholds[level] < r.exceedance < thresholds[level + 1] / 1.2 for r in valid), \
        [round(r.exceedance, 3) for r in valid]
    assert valid[-1].level == level
    for r in valid:
        assert r.exceedance ** 2 == pytest.approx(r.mesh_exceedance ** 2 + r.sideband_exceedance ** 2, rel=1e-9)
        if faults:  # a cracked tooth shows once a revolution: in the sidebands, which no member has
            assert r.sideband_exceedance > 0.9 * r.exceedance
        elif level > OK:  # a stiffer mesh moves the mesh orders
            assert r.mesh_exceedance > 0.5 * r.exceedance


# -- coverage: truths drawn from the ensemble's own uncertainty -----------------------------------

@pytest.mark.slow
def test_truths_drawn_from_the_ensembles_uncertainty_stay_inside_the_band():
    """100 truths drawn (by numpy, not the ensemble's code) from the spreads the 16 members are
    drawn from, each measured by a truth sensor with 2 % noise over one 0.5 s window at 1200
    r/min, compared with the ensemble's band as the tracker compares (compare, members).

    A truth drawn alike is outside an order's 5-95 % band in 10 % of draws per order, and then
    by a fraction of its width; about half the truths are outside at some order (51 of 100
    measured), but the rms over the 175 orders stays below band_warn unless the truth is some 5
    standard deviations out (stiffness x 1.3: 0.21): at least 95 of 100 OK (100 measured, the
    largest 0.14), a stiffness 40 % above (6.7 sd) never."""
    from gear_vibration.twin.ensemble import EnsembleTwin, member_pairs
    from gear_vibration.twin.settings import TwinSettings
    from gear_vibration.twin.truth import TruthSensor, TruthSpec
    from gear_vibration.twin.twin import OnlineTwin

    cfg, values = _uncertain_config()
    band_warn = TwinSettings.defaults().band_warn
    pair = GearPair.from_config(cfg, "long")
    blocks = 40  # of 25 ms: a 0.5 s window after 0.5 s to settle
    ensemble = EnsembleTwin([OnlineTwin(p, 0.025, 10000.0, summary_window=0.5) for p in member_pairs(pair, 16)])
    ensemble.start(SPEED, TORQUE)
    run = [ensemble.advance(SPEED, TORQUE) for _ in range(blocks)]
    times = np.concatenate([b.start_time + np.arange(len(b.force)) * b.sample_period for b in run])
    members = np.concatenate([np.stack([m.bearing_y1 for m in b.members]) for b in run], axis=1)
    end = run[-1].end_time

    def exceedance(changes):
        spec = TruthSpec.load(None, noise=0.02, output=OUTPUT, changes=changes, relief="long")
        truth = TruthSensor(spec, *spec.pairs("long"), 0.025)
        truth.start(SPEED, TORQUE)
        measured = np.concatenate([truth.block(SPEED, TORQUE) for _ in range(blocks)])
        r = compare(end, 0.5, ([0.0, end], [SPEED, SPEED]), (times, members[0], 1e-4), (times, measured, 1e-4),
                    z1=pair.geometry.z1, mesh_orders=5, sidebands=17, output=OUTPUT, unit="N", members=members)
        assert r.valid and r.band_members == 16
        return r.exceedance

    draws = np.exp(np.log(values) + SPREAD * np.random.default_rng(99).standard_normal((100, 2)))
    figures = [exceedance(dict(zip(NAMES, row))) for row in draws]
    inside = sum(e <= band_warn for e in figures)
    assert inside >= 95, f"{inside} of 100 truths inside; largest exceedances {sorted(figures)[-5:]}"
    assert exceedance({NAMES[0]: 1.4 * values[0]}) > band_warn
