"""docs/model.md §7 (issue 10): flanks that only push, mesh damping that means what it says,
eccentricity along the line of action, and what a rig measures."""

import dataclasses
import math

import numpy as np
import pytest

from gear_vibration.core import layout as lay
from gear_vibration.model.gear_pair import GearPair, with_changes
from gear_vibration.model.modal import modal_analysis
from gear_vibration.model.stiffness import tabulate_pair_stiffness
from gear_vibration.simulation.steady_state import simulate
from gear_vibration.simulation.stepper import Stepper
from gear_vibration.units import RPM

TORQUE = 2500.0

# The first implementation's figures (commit 7d83eb1, before docs/model.md §7's corrections) at
# 2500 r/min, 2500 N m, long relief, no eccentricity: simulate(...).summary.
BEFORE_NO_ECC = {"mean_force": 25310.884076707316, "p2p_force": 32605.048307666082, "dte_rms": 2.030105225553309e-05}


@pytest.fixture(scope="module")
def rigid_config(config):
    """Bearings and rocking supports as stiff as the configuration allows (1e12 N/m, 1e10 N m/rad:
    2000 and 1000 times the mesh's), and the load on mid-face (tau = 0)."""
    return with_changes(config, {"supports.bearing_stiffness": (1e12, 1e12),
                                 "supports.rocking_stiffness": (1e10, 1e10), "gear_pair.load_lever": 0.0})


# -- §7.1 a flank only pushes ---------------------------------------------------------------
@pytest.mark.parametrize("relief", ["none", "short", "long"])
def test_flanks_only_push(config, relief):
    """No drive-side sample (deflection f > 0) carries F < 0, no back-side one (f < 0) F > 0;
    where the clip acts (f != 0, F = 0) the sample counts as separation (case 0)."""
    pair = GearPair.from_config(config, relief)
    clipped = 0
    for speed in (1000.0, 2500.0, 5000.0):
        r = simulate(pair, speed * RPM, TORQUE)
        assert r.success
        drive, back = r.deflection > 0, r.deflection < 0
        assert np.all(r.force[drive] >= 0.0), (speed, r.force[drive].min())
        assert np.all(r.force[back] <= 0.0), (speed, r.force[back].max())
        parting = (r.deflection != 0) & (r.force == 0)
        assert np.all(r.case[parting] == 0)
        assert np.all(r.case[r.force != 0] != 0)
        assert r.summary["separation_fraction"] == pytest.approx(np.mean(r.case == 0))
        clipped += parting.sum()
    if relief == "long":
        # docs/model.md §7.1: at 5000 r/min the damping term would pull ~1 % of the drive samples
        assert clipped > 0


# -- §7.2 mesh damping -------------------------------------------------------------------------
def test_constant_mesh_damping_gives_the_torsional_mesh_mode_its_ratio(rigid_config):
    """Rigid bearings, tau = 0: the mesh mode is the pure torsional one, sqrt(kbar/m_e)/2pi,
    and its damping ratio from the damped eigenvalues is zeta_m (within 2 %)."""
    zeta_m = rigid_config.mesh.zeta_m
    for relief in ("none", "long"):
        pair = GearPair.from_config(rigid_config, relief)
        modes = modal_analysis(pair, torque=TORQUE)
        i = modes.mesh_mode
        assert modes.labels[i] == "mesh" and modes.mesh_fraction[i] > 0.99
        k_bar = pair.mean_loaded_stiffness(TORQUE)
        assert modes.frequencies[i] == pytest.approx(math.sqrt(k_bar / pair.mesh_equivalent_mass) / (2 * math.pi),
                                                     rel=0.01)
        assert modes.damping_ratios[i] == pytest.approx(zeta_m, rel=0.02)
    # the study's form gives that mode only ~0.6 xi (docs/model.md §7.2): no factor 2, lateral masses
    study = GearPair.from_config(with_changes(rigid_config, {"mesh.zeta_m": None, "mesh.xi": zeta_m}), "none")
    modes = modal_analysis(study, torque=TORQUE)
    m1, m2 = rigid_config.gear_pair.mass
    expected = 0.5 * math.sqrt(m1 * m2 / (m1 + m2) / study.mesh_equivalent_mass)
    assert modes.damping_ratios[modes.mesh_mode] / zeta_m == pytest.approx(expected, rel=0.02)
    assert 0.5 < expected < 0.7


def test_constant_mesh_damping_follows_the_operating_load(config):
    """The kernel's c_m is 2 zeta_m sqrt(kbar(T1) m_e), kbar the loaded mean at the input torque."""
    pair = GearPair.from_config(config, "long")
    p = pair.params
    step = 1.0 / p[lay.INV_DAMPING_TORQUE_STEP]
    for i in (0, 5, 10):
        k_bar = pair.mean_loaded_stiffness(i * step)
        assert p[lay.DAMPING_TABLE + i] == pytest.approx(2 * 0.07 * math.sqrt(k_bar * 2.683), rel=1e-3)
    # relief: light loads see fewer pairs, so a lower mean stiffness (452 MN/m at 2500 N m in
    # docs/model.md §7 before gear 1's root segment, which takes about 3 % off)
    assert pair.mean_loaded_stiffness(0.0) < pair.mean_loaded_stiffness(2500.0) < pair.mean_loaded_stiffness(10000.0)
    assert pair.mean_loaded_stiffness(2500.0) == pytest.approx(452e6 * 0.97, rel=0.02)


def test_mode_names_follow_energy_shares(config):
    """docs/model.md §7 "Names": the ~1.2 kHz mode is a bearing-torsion mode (mostly torsional
    kinetic energy, little mesh strain), the mesh mode the ~3 kHz one (most mesh strain)."""
    pair = GearPair.from_config(config, "long")
    modes = modal_analysis(pair, torque=TORQUE)
    low = int(np.argmax(modes.torsional_fraction))
    assert modes.frequencies[low] == pytest.approx(1220, rel=0.03)
    assert modes.labels[low] == "bearing-torsion" and modes.mesh_fraction[low] < 0.3
    assert modes.frequencies[modes.mesh_mode] == pytest.approx(2950, rel=0.05)
    assert modes.mesh_fraction[modes.mesh_mode] > 0.6
    shares = modes.mesh_fraction + modes.bearing_fraction + modes.rocking_fraction
    np.testing.assert_allclose(shares, 1.0, rtol=1e-9)


def test_study_damping_form_reproduces_the_first_implementations_figures(config):
    """With the study's damping and the first implementation's cantilever (no root segment),
    the figures of before the corrections come back: at this point no flank pulls and no
    back flank touches, and the theta_y term's move into b~ is the same on the drive flank.
    Settled as then, from the static equilibrium without a warm-up (a warm-up moves the
    peak-to-peak force by 0.3 %: test_the_warm_up_brings_a_point_to_its_long_run_figures)."""
    cfg = with_changes(config, {"mesh.zeta_m": None, "mesh.xi": 0.07, "gear_pair.eccentricity": (0.0, 0.0)})
    pair = GearPair.from_config(cfg, "long")
    old_table = tabulate_pair_stiffness(pair.geometry, cfg.gear_pair, cfg.solver.stiffness_table_points,
                                        root_segment=False)
    old = dataclasses.replace(pair, table=old_table)
    r = simulate(old, 2500 * RPM, TORQUE, warmup=0.0)
    assert r.steady
    assert r.summary["mean_force"] == pytest.approx(BEFORE_NO_ECC["mean_force"], rel=1e-4)
    assert r.summary["p2p_force"] == pytest.approx(BEFORE_NO_ECC["p2p_force"], rel=2e-3)
    assert r.summary["dte_rms"] == pytest.approx(BEFORE_NO_ECC["dte_rms"], rel=2e-3)
    # and the default (constant) form does change them: it is not the same model
    new = simulate(GearPair.from_config(with_changes(cfg, {"mesh.xi": None, "mesh.zeta_m": 0.07}), "long"),
                   2500 * RPM, TORQUE, warmup=0.0)
    assert abs(new.summary["p2p_force"] / BEFORE_NO_ECC["p2p_force"] - 1) > 0.02


# -- §7.3 eccentricity along the line of action -----------------------------------------------
def test_slow_roll_transmission_error_is_the_textbook_kinematic_error(config):
    """Rigid bearings, light load, very slow roll, no relief: the encoders' transmission
    error rb1 thz1 + rb2 thz2 is minus e1 sin(phi1 + alpha) - e2 sin(phi2 + alpha) (the
    approach of the flanks that the eccentric centres cause, which the torsion gives back),
    plus the static elastic deflection and a constant, within 2 % of e."""
    e = 0.05e-3
    cfg = with_changes(config, {"supports.bearing_stiffness": (1e11, 1e11), "supports.rocking_stiffness": (1e10, 1e10),
                                "gear_pair.load_lever": 0.0, "gear_pair.eccentricity": (e, e),
                                "gear_pair.eccentricity_phase": (0.0, math.radians(60.0))})
    pair = GearPair.from_config(cfg, "none")
    torque, speed = 5.0, 30 * RPM  # 0.1 um of elastic deflection; 17.5 Hz mesh frequency
    stepper = Stepper(pair, torque)
    stride = 20
    n = stride * int(round(1.35 * 2 * math.pi / speed / (pair.dt * stride)))  # over a full turn of gear 2
    rows = stepper.step(n, speed, torque, stride).rows
    angle1 = speed * pair.dt * stride * np.arange(1, rows.shape[0] + 1)
    alpha = pair.geometry.working_pressure_angle
    phi1 = angle1 + cfg.gear_pair.eccentricity_phase[0]
    phi2 = -angle1 * 35 / 45 + cfg.gear_pair.eccentricity_phase[1]  # counter-clockwise, as the frame's
    kinematic = e * np.sin(phi1 + alpha) - e * np.sin(phi2 + alpha)
    settled = angle1 > 0.1  # past the start-up ringing
    measured = rows[:, lay.OUT_ATE] - rows[:, lay.OUT_DEFLECTION]
    residual = (measured + kinematic)[settled]
    assert np.ptp(kinematic[settled]) > 1.2 * e  # both terms swing
    assert np.max(np.abs(residual - residual.mean())) < 0.02 * e


# -- what a rig measures ----------------------------------------------------------------------
def test_bearing_forces_balance_the_mesh_force(config):
    """Slow roll (no eccentricity), averaged over whole mesh periods (momentum balance: the
    mean accelerations vanish): the bearings carry the mesh force's components, equal and
    opposite on the two gears, of magnitude F_m (the force along the line of action)."""
    pair = GearPair.from_config(with_changes(config, {"gear_pair.eccentricity": (0.0, 0.0)}), "none")
    r = simulate(pair, 10 * RPM, TORQUE, record_periods=2)
    F = r.force
    assert abs(np.mean(r.bearing_x1 + r.bearing_x2)) < 1e-4 * F.mean()
    assert abs(np.mean(r.bearing_y1 + r.bearing_y2)) < 1e-4 * F.mean()
    magnitude = np.hypot(np.mean(r.bearing_x1), np.mean(r.bearing_y1))
    assert magnitude == pytest.approx(TORQUE / pair.geometry.rb1, rel=1e-3)
    # along the line of action: y1 carries -F cos(alpha_t), x1 -F sin(alpha) (docs/model.md §5 signs)
    assert np.mean(r.bearing_y1) == pytest.approx(-np.mean(F) * math.cos(config.gear_pair.pressure_angle), rel=2e-3)
    # the encoders' error holds the mesh deflection, the backlash (zero: flanks centred in the
    # gap), and the give of the bearings and rocking supports across the centre line
    kb, kr = config.supports.bearing_stiffness[0], config.supports.rocking_stiffness[0]
    ca0 = math.cos(config.gear_pair.pressure_angle)
    bearings = (np.mean(r.bearing_y2) - np.mean(r.bearing_y1)) / kb * ca0
    rocking = 2 * np.mean(F) * config.gear_pair.load_lever**2 * ca0**2 / kr
    assert np.mean(r.ate - r.deflection) == pytest.approx(np.mean(r.backlash) + bearings + rocking, rel=1e-4)
    assert bearings > 0.1 * np.mean(r.backlash)  # not a negligible term


def test_rig_outputs_reach_the_csv(config, tmp_path):
    pair = GearPair.from_config(config, "short")
    r = simulate(pair, 2500 * RPM, TORQUE)
    path = tmp_path / "point.csv"
    r.save_csv(path)
    table = np.genfromtxt(path, delimiter=",", names=True)
    np.testing.assert_allclose(table["ate_gear2_urad"], r.ate / pair.geometry.rb2 * 1e6, rtol=1e-9)
    np.testing.assert_allclose(table["bearing_y2_N"], r.bearing_y2, rtol=1e-9)
    np.testing.assert_allclose(table["mesh_deflection_m"], r.deflection, rtol=1e-9)
    assert r.summary["ate_p2p"] == pytest.approx(np.ptp(r.ate))


def _eccentric_energy(pair, y, torque):
    """Kinetic energy of eccentric gears (mass centre at e from the axis, Iz about it), supports,
    mesh (constant stiffness) and the work of the torques, at zero nominal speed."""
    p = pair.params
    q, v = y[:lay.NQ], y[lay.NQ:]
    energy = 0.0
    for base, m, ir, iz, kb, kr, e, psi in ((0, p[lay.M1], p[lay.IR1], p[lay.IZ1], p[lay.KB1], p[lay.KR1], p[lay.ECC1],
                                             p[lay.PSI1]),
                                            (5, p[lay.M2], p[lay.IR2], p[lay.IZ2], p[lay.KB2], p[lay.KR2], p[lay.ECC2],
                                             p[lay.PSI2])):
        phi, spin = psi + q[base + 4], v[base + 4]
        vx, vy = v[base] - e * math.sin(phi) * spin, v[base + 1] + e * math.cos(phi) * spin
        energy += 0.5 * m * (vx**2 + vy**2) + 0.5 * iz * spin**2 + 0.5 * ir * (v[base + 2] ** 2 + v[base + 3] ** 2)
        energy += 0.5 * kb * (q[base] ** 2 + q[base + 1] ** 2) + 0.5 * kr * (q[base + 2] ** 2 + q[base + 3] ** 2)
    f = pair.mesh_outputs(y)[lay.OUT_DEFLECTION]
    energy += 0.5 * p[lay.K_CONST] * f**2
    return energy - torque * q[lay.TZ1] - torque * p[lay.RB2] / p[lay.RB1] * q[lay.TZ2]


def test_eccentric_mesh_terms_conserve_energy(linear_config):
    """Undamped, constant mesh stiffness, eccentric gears at rest (so the system is autonomous):
    the eccentricity's terms in Delta and L and their torques are the gradient of the mesh
    potential, so the energy of a free vibration stays constant over 10 000 steps."""
    cfg = with_changes(linear_config, {"gear_pair.eccentricity": (0.05e-3, 0.05e-3),
                                       "gear_pair.eccentricity_phase": (math.radians(50.0), math.radians(-70.0))})
    base = GearPair.from_config(cfg, "none")
    pair = GearPair.from_config(cfg, "none", constant_stiffness=base.mean_mesh_stiffness())
    stepper = Stepper(pair, TORQUE)
    y = stepper.state.copy()
    # the lowest torsional mode, 2 um of mesh deflection (a high mode would lose energy to
    # RK4's own damping, ~(omega dt)^6/144 per step, and hide what is tested)
    modes = modal_analysis(pair)
    i = int(np.flatnonzero(modes.torsional_fraction > 0.5)[0])
    shape = modes.shapes[:, i] * 2e-6 / (pair.mesh_gradient() @ modes.shapes[:, i])
    y[:lay.NQ] += shape
    stepper.state = y
    e0 = _eccentric_energy(pair, stepper.state, TORQUE)
    e_rest = _eccentric_energy(pair, pair.static_state(TORQUE), TORQUE)
    drift = []
    for _ in range(100):
        stepper.step(100, 0.0, TORQUE, stride=100)
        drift.append(_eccentric_energy(pair, stepper.state, TORQUE) - e0)
    assert abs(e0 - e_rest) > 0
    # observed: 3e-6 of the vibration energy, oscillating, not growing; leaving out the
    # eccentric torque -F e cos(phi) cos(alpha_t) would miss ~F e theta ~ 3 % of it
    assert np.max(np.abs(drift)) / abs(e0 - e_rest) < 1e-5


def test_twin_publishes_what_a_rig_measures(config):
    """The online twin's blocks carry the rig channels, its summary their mesh-order
    amplitudes, and these agree with the steady-state run's at the same operating point;
    the ROS messages carry them with their units (ATE of gear 2 in urad)."""
    from gear_vibration.analysis.spectrum import mesh_order_amplitudes
    from gear_vibration.ros.messages import block_message, summary_message
    from gear_vibration.twin.twin import OnlineTwin

    cfg = with_changes(config, {"gear_pair.eccentricity": (0.0, 0.0)})
    pair = GearPair.from_config(cfg, "long")
    speed = 2500 * RPM
    twin = OnlineTwin(pair, summary_window=0.1, initial_torque=TORQUE)
    twin.start(speed, TORQUE)
    for _ in range(int(0.3 / twin.block_duration)):
        block = twin.advance(speed, TORQUE)
    s = twin.summary()
    steady = simulate(pair, speed, TORQUE)
    f_mesh = pair.mesh_frequency(speed)
    for name in ("ate", "deflection", "bearing_x1", "bearing_y2"):
        reference = mesh_order_amplitudes(getattr(steady, name), steady.time[1] - steady.time[0], f_mesh, 3)
        np.testing.assert_allclose(s["channel_orders"][name][:2], reference[:2], rtol=0.03, err_msg=name)
    assert np.all(np.isfinite(block.ate)) and block.bearing_y1.shape == block.force.shape
    msg = block_message(block, 0.0, "pair/long")
    np.testing.assert_allclose(msg.transmission_error_gear2, block.ate / pair.geometry.rb2 * 1e6, rtol=1e-12)
    np.testing.assert_array_equal(msg.bearing_force_x2, block.bearing_x2)
    summary = summary_message(s, 1.0, "pair/long", real_time_factor=1.0, overruns=0, rejected=0, blowups=0)
    np.testing.assert_allclose(summary.transmission_error_order_amplitudes, s["channel_orders"]["ate"])
    assert summary.transmission_error_gear2_rms == pytest.approx(s["ate_rms"] / pair.geometry.rb2 * 1e6)
