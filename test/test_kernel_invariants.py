"""What the RK4 block stepper must hold whatever its code looks like: fourth order, blocks
that compose, samples that are the states' own outputs, and a dynamic backlash accurate to
the last digits. (Energy, free vibration and quasi-static balance: test_dynamics.py.)"""

import math
from decimal import Decimal, getcontext, localcontext

import numpy as np
import pytest

from gear_vibration.core import layout as lay
from gear_vibration.core.kernel import WORK_SIZE, backlash_geometry, run_block
from gear_vibration.model.gear_pair import GearPair, with_changes
from gear_vibration.model.modal import modal_analysis
from gear_vibration.units import RPM
from support.kernel import evaluate

TORQUE = 2500.0  # N m


def _run(pair, y, angle, speed, torque, dt, n_steps, stride=1, resync=512):
    """run_block from a copy of y; returns (state, nominal angle, output rows)."""
    y = np.array(y, dtype=np.float64)
    out = np.full((max(n_steps // stride, 1), lay.NOUT), np.nan)
    status, done, rows, angle = run_block(y, angle, np.atleast_1d(np.asarray(speed, float)),
                                          np.atleast_1d(np.asarray(torque, float)), dt, n_steps, stride, pair.params,
                                          pair.table.values, out, np.empty(WORK_SIZE), resync)
    assert status == lay.STATUS_OK and done == n_steps
    return y, angle, out[:rows]


def _vibrating_start(pair, amplitude=2e-6):
    """Static state plus the lowest torsional mode with ``amplitude`` (m) of mesh deflection."""
    modes = modal_analysis(pair)
    i = int(np.flatnonzero(modes.torsional_fraction > 0.5)[0])
    shape = modes.shapes[:, i] * amplitude / (pair.mesh_gradient() @ modes.shapes[:, i])
    y = pair.static_state(TORQUE)
    y[: lay.NQ] += shape
    return y


def _convergence_ratio(pair, y0, speed, duration, dt):
    """|y(dt) - y(dt/2)| / |y(dt/2) - y(dt/4)| after ``duration`` (s), each component over
    its largest magnitude: 2^p for a method of order p."""
    finals = []
    steps = int(round(duration / dt))
    for k in (1, 2, 4):  # the same end time for all three
        finals.append(_run(pair, y0, 0.0, speed, TORQUE, dt / k, steps * k, stride=steps * k)[0])
    scale = np.maximum(np.abs(finals[2]), 1e-300)
    return np.max(np.abs(finals[0] - finals[1]) / scale) / np.max(np.abs(finals[1] - finals[2]) / scale)


def test_halving_the_step_cuts_the_error_sixteenfold(linear_config):
    """Classical RK4 is of fourth order: on a smooth system (constant mesh stiffness, no
    damping) each halving of the step divides the global error by 2^4."""
    base = GearPair.from_config(linear_config, "none")
    pair = GearPair.from_config(linear_config, "none", constant_stiffness=base.mean_mesh_stiffness())
    # 4 dt: an error far above round-off after 2 ms (some 10 periods of the lowest mode)
    ratio = _convergence_ratio(pair, _vibrating_start(pair), 0.0, 2e-3, 4 * pair.dt)
    assert 14.0 < ratio < 18.0, ratio


def test_split_steps_keep_fourth_order_across_mesh_events(config):
    """The stiffness jumps when a pair enters or leaves contact; a step holding that jump
    is integrated to first order (the error would halve with the step), so the kernel
    splits it at the event. Across some 24 events (5000 r/min, no relief, so nothing but
    the jumps breaks smoothness) the error still falls by more than 2^3 per halving
    (observed: 10.8; the split is located from the nominal motion of the mesh phase)."""
    cfg = with_changes(config, {"gear_pair.eccentricity": (0.0, 0.0)})
    pair = GearPair.from_config(cfg, "none")
    speed = 5000 * RPM
    duration = 12.0 / pair.mesh_frequency(speed)  # 12 mesh periods: some 24 events
    ratio = _convergence_ratio(pair, pair.static_state(TORQUE), speed, duration, 4 * pair.dt)
    assert 8.0 < ratio < 20.0, ratio


@pytest.mark.parametrize("relief", ["long", "none"])
def test_blocks_compose_and_samples_are_the_states_outputs(config, relief):
    """One call of 600 steps along a speed and torque ramp computes bit for bit what six
    calls of 100 steps do (each given its share of the ramp, the rotation resynced at the
    block ends), and each sample row is bit for bit the mesh output of the state it was
    taken at."""
    pair = GearPair.from_config(config, relief)
    block, blocks, stride = 100, 6, 20
    speed = np.linspace(2000.0, 4000.0, blocks + 1) * RPM
    torque = np.linspace(TORQUE, 0.4 * TORQUE, blocks + 1)
    start = pair.static_state(TORQUE)
    whole, angle_whole, rows_whole = _run(pair, start, 0.0, speed, torque, pair.dt, block * blocks, stride, block)

    y, angle, rows, samples = start, 0.0, [], []
    for b in range(blocks):
        for s in range(block // stride):  # blocks of one stride: the state at each sample
            # the knots of this stride's share of the ramp
            f0, f1 = s / (block // stride), (s + 1) / (block // stride)
            sp = speed[b] + (speed[b + 1] - speed[b]) * np.array([f0, f1])
            tq = torque[b] + (torque[b + 1] - torque[b]) * np.array([f0, f1])
            # resynced at the sample, as evaluate() takes the rotation
            y, angle, r = _run(pair, y, angle, sp, tq, pair.dt, stride, stride, stride)
            rows.append(r[0])
            samples.append(evaluate(pair, y, angle, sp[1], tq[1])[1][: lay.NOUT])
    rows = np.array(rows)
    # the strides' knots are the block's knots interpolated, and their rotation is resynced
    # more often: equal to rounding (of each channel's range), not bit for bit
    assert np.all(np.abs(rows - rows_whole) <= 1e-9 * np.abs(rows_whole).max(axis=0))
    np.testing.assert_array_equal(np.array(samples), rows)  # samples: the very outputs of their states

    y, angle, by_block = start, 0.0, []
    for b in range(blocks):
        y, angle, r = _run(pair, y, angle, speed[b: b + 2], torque[b: b + 2], pair.dt, block, stride, block)
        by_block.append(r)
    np.testing.assert_array_equal(y, whole)
    assert angle == angle_whole
    np.testing.assert_array_equal(np.concatenate(by_block), rows_whole)


# -- dynamic backlash ----------------------------------------------------------------------
def _atan(x: Decimal) -> Decimal:
    """atan(x) to the context's precision: halve the angle until the series is short."""
    halvings = 0
    while abs(x) > Decimal("0.01"):
        x = x / (1 + (1 + x * x).sqrt())
        halvings += 1
    total, term, n, x2 = x, x, 1, x * x
    while True:
        term *= -x2
        n += 2
        if abs(term) < Decimal(10) ** -(2 * getcontext().prec):
            break
        total += term / n
    return total * 2**halvings


def _reference(P, stretch):
    """(alpha - alpha_t (rad), (rb1 + rb2)(inv alpha - inv alpha_t) (m)) to 60 digits for
    the kernel's doubles: R = rb1 + rb2, cos(alpha_t) = P[COS_AT], L = R / cos(alpha_t) + stretch."""
    with localcontext() as ctx:
        ctx.prec = 80
        R = Decimal(P[lay.RB1] + P[lay.RB2])  # the double sum, as the kernel forms it
        c = Decimal(P[lay.COS_AT])
        L = R / c + Decimal(stretch)
        tan_a = (L * L - R * R).sqrt() / R
        tan_t = (1 - c * c).sqrt() / c
        delta = _atan(tan_a) - _atan(tan_t)
        return float(delta), float(R * ((tan_a - tan_t) - delta))


def _textbook(P, stretch):
    """b~ - b as docs/model.md §2 writes it, in doubles: acos, then tan alpha - alpha - inv(alpha_t)."""
    R = P[lay.RB1] + P[lay.RB2]
    alpha = math.acos(R / (R / P[lay.COS_AT] + stretch))
    return R * (math.tan(alpha) - alpha - P[lay.INV_ALPHA_T])


STRETCHES = [s * m for m in (1e-15, 1e-12, 1e-9, 1e-6, 1e-4, 2.9e-4, 1e-3, 1e-2) for s in (1.0, -1.0)]  # m
# (2.9e-4 m: just inside the reach of the kernel's series in the stretch, where it is least accurate)


def test_dynamic_backlash_is_accurate_to_the_last_digits(pair):
    """b~ - b = (rb1 + rb2)(inv alpha - inv alpha_t) and alpha - alpha_t against a 60-digit
    reference, from a femtometre to 10 mm of centre distance change: within 18 ulp
    (observed: at most 7e-16 relative up to 1 mm, 1.6e-15 at 10 mm), where the formula as
    written keeps only the digits the stretch leaves over the 0.2 m centre distance
    (observed: 1.5e-5 relative error at 1e-12 m, 1.2e-2 at 1e-15 m)."""
    P = pair.params
    for stretch in STRETCHES:
        delta, opening, line = backlash_geometry(stretch, P)
        ref_delta, ref_opening = _reference(P, stretch)
        assert abs(delta / ref_delta - 1) < 4e-15, stretch
        assert abs(opening / ref_opening - 1) < 4e-15, stretch
        R = P[lay.RB1] + P[lay.RB2]
        L = R / P[lay.COS_AT] + stretch
        assert line == pytest.approx(math.sqrt(L * L - R * R), rel=1e-12)  # L sin(alpha)
    # the test tells the two apart: the textbook form fails it by orders of magnitude
    assert abs(_textbook(P, 1e-12) / _reference(P, 1e-12)[1] - 1) > 1e-7
