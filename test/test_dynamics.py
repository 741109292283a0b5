"""The 10-DOF dynamics: balance laws, linearization, free vibration, energy, convergence."""

import dataclasses

import numpy as np
import pytest

from gear_vibration.core import layout as lay
from gear_vibration.model.modal import modal_analysis
from gear_vibration.model.gear_pair import GearPair, with_changes
from gear_vibration.simulation.steady_state import simulate
from gear_vibration.simulation.stepper import Stepper
from gear_vibration.units import RPM
from support.kernel import evaluate

TORQUE = 2500.0


@pytest.fixture(scope="module")
def no_ecc(config):
    return with_changes(config, {"gear_pair.eccentricity": (0.0, 0.0)})


def _jacobian(pair, y0, angle, speed, torque):
    """Central finite-difference Jacobian of the kernel's right-hand side at y0."""

    def f(y):
        return evaluate(pair, y, angle, speed, torque)[0]

    J = np.empty((lay.NSTATE, lay.NSTATE))
    scale = np.concatenate([np.full(10, 1e-9), np.full(10, 1e-6)])
    for j in range(lay.NSTATE):
        h = scale[j]
        yp, ym = y0.copy(), y0.copy()
        yp[j] += h
        ym[j] -= h
        J[:, j] = (f(yp) - f(ym)) / (2 * h)
    return J


# -- quasi-static balance ------------------------------------------------------------------
@pytest.mark.parametrize("relief", ["none", "long"])
def test_quasi_static_force_and_deflection(no_ecc, relief):
    """At 1 r/min the mean mesh force is T1/rb1, and the deflection is F/k~ (Hooke)."""
    pair = GearPair.from_config(no_ecc, relief)
    stepper = Stepper(pair, TORQUE)
    n = int(round(1.0 / (pair.mesh_frequency(1.0 * RPM) * pair.dt)))  # one mesh period
    rows = stepper.step(n, 1.0 * RPM, TORQUE).rows
    F, f, k = rows[:, lay.OUT_FORCE], rows[:, lay.OUT_DEFLECTION], rows[:, lay.OUT_STIFFNESS]
    nominal = TORQUE / pair.geometry.rb1
    assert F.mean() == pytest.approx(nominal, rel=5e-3)
    # Away from the ringing that each stiffness jump excites (it decays within ~50 ms):
    case = rows[:, lay.OUT_CASE]
    calm = np.ones(n, bool)
    for j in np.flatnonzero(np.diff(case) != 0):
        calm[j: j + int(0.05 / pair.dt)] = False
    assert calm.mean() > 0.8
    assert np.max(np.abs(f - F / k)[calm] / f[calm]) < 0.01
    assert np.max(np.abs(F[calm] / nominal - 1)) < 0.01


def test_speed_ramp_loads_the_mesh_with_the_inertia_torque(no_ecc):
    """T2 is chosen so the rigid-body mode is not driven: F = (T1 - Iz1 dOmega1/dt) / rb1."""
    pair = GearPair.from_config(no_ecc, "none")
    stepper = Stepper(pair, TORQUE)
    accel = 2000.0 * RPM / 1.0  # 2000 r/min per second
    n = int(0.2 / pair.dt)
    w0 = 1000 * RPM
    rows = stepper.step(n, np.array([w0, w0 + accel * n * pair.dt]), TORQUE).rows
    expected = (TORQUE - no_ecc.gear_pair.polar_inertia[0] * accel) / pair.geometry.rb1
    assert rows[n // 2:, lay.OUT_FORCE].mean() == pytest.approx(expected, rel=5e-3)
    # and the torsional rigid-body coordinate stays at zero
    p = pair.params
    rigid = p[lay.IZ1] * stepper.state[lay.TZ1] / p[lay.RB1] - p[lay.IZ2] * stepper.state[lay.TZ2] / p[lay.RB2]
    assert abs(rigid) < 1e-12


# -- linearization -------------------------------------------------------------------------
@pytest.mark.parametrize("relief", ["none", "short", "long"])
@pytest.mark.parametrize("gyro", ["standard", "study"])
def test_linearized_kernel_is_stable(no_ecc, relief, gyro):
    """Every eigenvalue of the kernel's own Jacobian has a non-positive real part.

    Linearized without eccentricity: with it, turning both gears together moves the
    geometric centres and gives the torsional rigid-body mode a stiffness of about 1 N m/rad
    whose sign follows the shaft angle, which a frozen-time linearization reads as a slow
    (~1/s) divergence; running, it averages out, and the kernel projects that mode out.
    """
    cfg = with_changes(no_ecc, {"mesh.gyroscopic": gyro})
    pair = GearPair.from_config(cfg, relief)
    for position in (4e-3, 14e-3):  # double and single contact
        angle = position / pair.geometry.rb1
        y0 = pair.static_state(TORQUE, angle)
        lam = np.linalg.eigvals(_jacobian(pair, y0, angle, 5000 * RPM, TORQUE))
        # the torsional rigid-body mode: a double zero, +-0.05/s of finite-difference noise
        rigid = np.abs(lam) < 0.5
        assert rigid.sum() == 2
        assert lam[~rigid].real.max() <= 1e-6 * np.abs(lam).max()


def test_kernel_jacobian_matches_the_linear_matrices(no_ecc):
    """The kernel's signs and the analytic M, C, G, K of the modal analysis agree."""
    base = GearPair.from_config(no_ecc, "none")
    pair = GearPair.from_config(no_ecc, "none", constant_stiffness=base.mean_mesh_stiffness())
    y0 = pair.static_state(TORQUE)
    J = _jacobian(pair, y0, 0.0, 2500 * RPM, TORQUE)
    kernel = np.linalg.eigvals(J)
    analytic = modal_analysis(pair, 2500 * RPM).eigenvalues
    kernel = np.sort_complex(kernel[np.abs(kernel) > 0.5])  # without the rigid-body pair
    analytic = np.sort_complex(analytic[np.abs(analytic) > 0.5])
    # The rest differ by the geometric stiffness of the loaded mesh (F/L ~ 1e5 N/m against
    # bearings of 1e9 N/m) that the linear matrices leave out: ~1e-4 relative.
    np.testing.assert_allclose(kernel, analytic, rtol=1e-3)


def test_study_printed_lateral_signs_are_unstable(pair):
    """docs/model.md §5: forces +F sin(Phi) on x1, -F cos(Phi) on y1 against Delta's signs diverge."""
    M, C, G, K = pair.linear_matrices()
    g = pair.mesh_gradient()
    flipped = g.copy()
    flipped[[lay.X1, lay.Y1, lay.X2, lay.Y2]] *= -1  # force projection opposite to dDelta/dq
    k_m = pair.mean_mesh_stiffness()
    K_study = K - k_m * np.outer(g, g) + k_m * np.outer(flipped, g)
    n = lay.NQ
    A = np.block([[np.zeros((n, n)), np.eye(n)], [-np.linalg.solve(M, K_study), -np.linalg.solve(M, C + G)]])
    assert np.linalg.eigvals(A).real.max() > 100.0  # grows within milliseconds


# -- free vibration and energy -------------------------------------------------------------
@pytest.fixture(scope="module")
def conservative_pair(linear_config):
    base = GearPair.from_config(linear_config, "none")
    return GearPair.from_config(linear_config, "none", constant_stiffness=base.mean_mesh_stiffness())


def _mode_start(pair, amplitude=2e-6):
    """Static state plus the lowest torsional mode, scaled to ``amplitude`` of mesh deflection."""
    modes = modal_analysis(pair)
    i = int(np.flatnonzero(modes.torsional_fraction > 0.5)[0])
    shape = modes.shapes[:, i]
    shape = shape * amplitude / (pair.mesh_gradient() @ shape)
    y = pair.static_state(TORQUE)
    y[: lay.NQ] += shape
    return y, modes.frequencies[i]


def test_free_vibration_reproduces_lowest_torsional_frequency(conservative_pair):
    pair = conservative_pair
    stepper = Stepper(pair, TORQUE)
    stepper.state, f_modal = _mode_start(pair)
    n = int(60 / f_modal / pair.dt)
    f = stepper.step(n, 0.0, TORQUE).rows[:, lay.OUT_DEFLECTION]
    x = f - f.mean()
    up = np.flatnonzero((x[:-1] < 0) & (x[1:] >= 0))
    t = (up + x[up] / (x[up] - x[up + 1])) * pair.dt  # interpolated upward zero crossings
    f_sim = (len(t) - 1) / (t[-1] - t[0])
    assert f_sim == pytest.approx(f_modal, rel=0.01)
    assert f_sim == pytest.approx(f_modal, rel=1e-3)  # it is in fact much closer


def _energy(pair, y, torque):
    p = pair.params
    v = y[lay.NQ:]
    masses = np.array([p[lay.M1], p[lay.M1], p[lay.IR1], p[lay.IR1], p[lay.IZ1],
                       p[lay.M2], p[lay.M2], p[lay.IR2], p[lay.IR2], p[lay.IZ2]])
    springs = np.array([p[lay.KB1], p[lay.KB1], p[lay.KR1], p[lay.KR1], 0.0,
                        p[lay.KB2], p[lay.KB2], p[lay.KR2], p[lay.KR2], 0.0])
    q = y[: lay.NQ]
    f = pair.mesh_outputs(y)[lay.OUT_DEFLECTION]
    t2 = torque * p[lay.RB2] / p[lay.RB1]
    return 0.5 * masses @ v**2 + 0.5 * springs @ q**2 + 0.5 * p[lay.K_CONST] * f**2 - torque * q[lay.TZ1] - t2 * q[lay.TZ2]


def test_undamped_constant_stiffness_run_conserves_energy(conservative_pair):
    pair = conservative_pair
    stepper = Stepper(pair, TORQUE)
    e_static = _energy(pair, stepper.state, TORQUE)
    stepper.state, _ = _mode_start(pair)
    e0 = _energy(pair, stepper.state, TORQUE)
    vibration = e0 - e_static
    assert vibration > 0
    drift = []
    for _ in range(100):  # 10 000 steps
        stepper.step(100, 0.0, TORQUE, stride=100)
        drift.append(_energy(pair, stepper.state, TORQUE) - e0)
    assert np.max(np.abs(drift)) / vibration < 1e-6


# -- convergence ---------------------------------------------------------------------------
@pytest.mark.parametrize("relief", ["none", "short", "long"])
def test_step_halving_changes_peak_to_peak_force_by_under_one_percent(config, relief):
    pair = GearPair.from_config(config, relief)
    for speed in (1000.0, 2500.0, 5000.0):
        coarse = simulate(pair, speed * RPM, TORQUE)
        fine = simulate(pair, speed * RPM, TORQUE, dt=pair.dt / 2)
        assert coarse.success and fine.success
        assert fine.dt < 0.51 * coarse.dt
        change = abs(coarse.summary["p2p_force"] / fine.summary["p2p_force"] - 1)
        assert change < 0.01, (relief, speed, change)


@pytest.mark.parametrize("relief", ["none", "long"])
def test_the_warm_up_brings_a_point_to_its_long_run_figures(no_ecc, relief):
    """A point's figures against those after half a second (11-13 times its slowest mode's
    decay to 1e-3: the free vibration of the start is gone to rounding). With the default
    warm-up, the peak-to-peak force within 0.1 % (a fifth of the settling tolerance; measured
    at most 0.043 %) and the mean force within 1e-5. Without it the first window still holds
    the start's free vibration, the settling test passes on a decaying response, and the
    peak-to-peak force is off by more than 0.2 % (measured 0.26-0.61 %)."""
    pair = GearPair.from_config(no_ecc, relief)
    for speed in (2500.0, 4000.0):
        long_run = simulate(pair, speed * RPM, TORQUE, warmup=0.5).summary
        warmed = simulate(pair, speed * RPM, TORQUE).summary
        cold = simulate(pair, speed * RPM, TORQUE, warmup=0.0).summary
        assert warmed["p2p_force"] == pytest.approx(long_run["p2p_force"], rel=1e-3), (relief, speed)
        assert warmed["mean_force"] == pytest.approx(long_run["mean_force"], rel=1e-5), (relief, speed)
        assert abs(cold["p2p_force"] / long_run["p2p_force"] - 1) > 2e-3, (relief, speed)


@pytest.mark.parametrize("relief", ["none", "long"])
def test_a_window_s_return_bounds_its_start_s_distance_from_the_steady_response(no_ecc, relief):
    """SteadyStateDistance: the steady state y* after half a second, perturbed by e (random
    lateral and rocking positions and velocities, 1e-3 of the static mesh deflection in the energy norm), run one
    window: the estimate from where y* + e returns is at least |e| (the bound it claims, from
    the free vibration's contraction over a window) and at most 3 |e| (still informative); y*
    itself returns to within 1e-6."""
    from gear_vibration.model.modal import SteadyStateDistance
    from gear_vibration.simulation.steady_state import _plan

    pair = GearPair.from_config(no_ecc, relief)
    speed = 2500.0 * RPM
    plan = _plan(pair, speed, None, 8, 1, 4, None)
    gauge = SteadyStateDistance(pair, TORQUE, plan.window_steps * plan.dt)
    norm = lambda d: gauge(np.zeros(lay.NSTATE), d) * (1.0 - gauge.contraction)  # noqa: E731  |d| alone
    stepper = Stepper(pair, TORQUE, plan.dt)
    stepper.step(int(round(0.5 / plan.dt / plan.window_steps)) * plan.window_steps, speed, TORQUE, plan.window_steps)
    steady, angle = stepper.state.copy(), stepper.angle

    def one_window(start):
        stepper.state[:], stepper.angle = start, angle
        stepper.step(plan.window_steps, speed, TORQUE, plan.window_steps)
        return stepper.state.copy()

    assert gauge(steady, one_window(steady)) < 1e-6
    rng = np.random.default_rng(7)
    for _ in range(4):
        e = rng.standard_normal(lay.NSTATE)
        # not the torsion: a part of it along the rigid-body rotation would be removed by the kernel
        e[lay.TZ1] = e[lay.VTZ1] = e[lay.TZ2] = e[lay.VTZ2] = 0.0
        e *= 1e-3 / norm(e)
        estimate = gauge(steady + e, one_window(steady + e))
        assert 1e-3 <= estimate <= 3e-3, (relief, estimate)


def test_a_point_whose_state_returns_after_a_window_is_done_after_that_window(config):
    """The study pair (eccentric: a window is the hunting period) at points that do not
    separate: one window after the warm-up, its figures within a quarter of the settling
    tolerance of those after half a second (peak-to-peak measured within 0.035 %, what the
    second window the test of two windows needs would add)."""
    from gear_vibration.model.modal import decay_time

    pair = GearPair.from_config(config, "long")
    for speed in (1500.0, 3550.0):
        result = simulate(pair, speed * RPM, TORQUE)
        warmup = result.settle_time
        assert warmup == pytest.approx(decay_time(pair), abs=1.0 / result.mesh_frequency), speed  # one window
        long_run = simulate(pair, speed * RPM, TORQUE, warmup=0.5).summary
        scale = TORQUE / pair.geometry.rb1
        assert abs(result.summary["p2p_force"] - long_run["p2p_force"]) < 0.25 * 0.005 * scale, speed
        assert abs(result.summary["mean_force"] - long_run["mean_force"]) < 0.25 * 0.005 * scale, speed


# -- blow-up -------------------------------------------------------------------------------
def test_blowup_is_detected_reported_and_recovered(pair):
    unstable = pair.params.copy()
    unstable[lay.KB1] = -5e9  # a bearing that pushes: the state runs away
    bad = dataclasses.replace(pair, params=unstable)
    stepper = Stepper(bad, TORQUE)
    stepper.state[lay.X1] += 1e-6
    block = stepper.step(20000, 2500 * RPM, TORQUE)
    assert block.blown_up and block.status == lay.STATUS_BLOWUP
    assert stepper.blowups == 1
    assert np.all(np.isfinite(stepper.state))
    written = np.isfinite(block.rows[:, 0])
    assert 0 < written.sum() < written.size  # rows before the blow-up kept, the rest NaN
    # with the physical pair restored, the same stepper carries on
    stepper.pair = pair
    good = stepper.step(2000, 2500 * RPM, TORQUE)
    assert not good.blown_up and np.all(np.isfinite(good.rows))
