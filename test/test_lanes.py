"""The lane-batched kernel (core.lanes) against the single-pair kernel (core.kernel.run_block).

Each lane must compute what run_block computes for its pair alone. Not bit for bit: LLVM
fuses a * b + c * d into one multiply-add on either product, and decides differently in the
vectorized lane loop than in the scalar kernel, so the two differ at rounding level (about
1e-15 of a channel's range per step). The bound, 1e-12 of each channel's largest magnitude
over a block of 4000 steps with samples at every step, is far above that and far below any
difference of the model (a step of RK4 more or less, a missed mesh event: above 1e-6).
"""

from __future__ import annotations

import numpy as np
import pytest

from gear_vibration.core import layout as lay
from gear_vibration.core.kernel import WORK_SIZE, run_block
from gear_vibration.model.gear_pair import GearPair
from gear_vibration.simulation.lanes import LANES, LaneStepper
from gear_vibration.simulation.steady_state import simulate, simulate_many
from gear_vibration.units import RPM

STEPS = 4000
TOLERANCE = 1e-12


@pytest.fixture(scope="module")
def pairs():
    base = {r: GearPair.from_config(relief=r) for r in ("none", "short", "long")}
    base["soft"] = base["long"].with_tooth_stiffness({3: 0.6})
    return base


def _cases(pairs):
    """(name, pair, speed knots (rad/s), torque knots (N m)): one lane each."""
    return [
        ("relief none", pairs["none"], 2000 * RPM, 2500.0),
        ("relief short", pairs["short"], 2000 * RPM, 2500.0),
        ("relief long", pairs["long"], 2000 * RPM, 2500.0),
        ("soft tooth", pairs["soft"], 3000 * RPM, 2500.0),
        ("separation at 5000 r/min", pairs["none"], 5000 * RPM, 100.0),
        ("run-up 1000-5000 r/min", pairs["long"], np.linspace(1000, 5000, 5) * RPM, 1500.0),
        ("torque ramp", pairs["short"], 4000 * RPM, np.array([500.0, 2500.0])),
        ("rattle, long relief", pairs["long"], 5000 * RPM, 20.0),
    ]


def _single(pair, speed, torque, state):
    """run_block alone: (rows, end state, end angle)."""
    rows = np.full((STEPS, lay.NOUT), np.nan)
    y = state.copy()
    _, _, _, angle = run_block(y, 0.0, np.atleast_1d(np.asarray(speed, float)), np.atleast_1d(np.asarray(torque, float)),
                               pair.dt, STEPS, 1, pair.params, pair.table.values, rows, np.empty(WORK_SIZE), 512)
    return rows, y, angle


def _relative(a, b):
    """Largest |a - b| per column over the largest |b| of that column."""
    return np.max(np.abs(a - b), axis=0) / np.maximum(np.max(np.abs(b), axis=0), 1e-300)


@pytest.fixture(scope="module")
def lanes_and_singles(pairs):
    cases = _cases(pairs)
    assert len(cases) == LANES
    lanes = LaneStepper([c[1] for c in cases])
    singles = []
    for lane, (_, pair, speed, torque) in enumerate(cases):
        state = pair.static_state(float(np.atleast_1d(torque)[0]))
        lanes.load(lane, pair, state, 0.0, pair.dt)
        lanes.start_block(lane, STEPS, speed, torque, 1, STEPS)
        singles.append(_single(pair, speed, torque, state))
    while any(lanes.active(lane) for lane in range(LANES)):
        lanes.run()
    return cases, lanes, singles


@pytest.mark.parametrize("lane", range(LANES))
def test_each_lane_equals_the_single_pair_kernel(lanes_and_singles, lane):
    cases, lanes, singles = lanes_and_singles
    name = cases[lane][0]
    rows, state, angle = singles[lane]
    assert lanes.status(lane) == lay.STATUS_OK and lanes.steps_done(lane) == STEPS, name
    got = lanes.rows(lane, STEPS)
    assert np.all(np.isfinite(got)), name
    relative = _relative(got, rows)
    assert relative[lay.OUT_FORCE] < TOLERANCE, (name, relative[lay.OUT_FORCE])
    assert relative[lay.OUT_DTE] < TOLERANCE, (name, relative[lay.OUT_DTE])
    assert np.max(relative) < TOLERANCE, (name, relative)
    assert np.array_equal(got[:, lay.OUT_CASE], rows[:, lay.OUT_CASE]), name
    assert np.max(np.abs(lanes.Y[:, lane] - state)) < TOLERANCE * np.max(np.abs(state)), name
    assert abs(lanes.angle[lane] - angle) < 1e-12, name


def test_the_cases_exercise_what_they_name(lanes_and_singles):
    """Separation where the case says so, none where the load holds the flanks together, the
    soft tooth softer than its neighbours: a test of the cases, not of the lanes."""
    cases, _, singles = lanes_and_singles
    separation = {name: float(np.mean(rows[:, lay.OUT_CASE] == 0)) for (name, *_), (rows, _, _) in zip(cases, singles)}
    assert separation["separation at 5000 r/min"] > 0.05, separation
    assert separation["soft tooth"] == 0.0, separation
    stiffness = {name: rows[:, lay.OUT_STIFFNESS] for (name, *_), (rows, _, _) in zip(cases, singles)}
    assert np.min(stiffness["soft tooth"]) < 0.9 * np.min(stiffness["relief long"][stiffness["relief long"] > 0])


def test_a_lane_refilled_with_the_next_point_equals_simulate(pairs):
    """More points than lanes: a lane whose point is done takes the next one. A warm-up then one
    window per point (max_settle 0, min_settle beyond it: done after its first window), in
    their order. The warm-up is 5 ms, not the default 39-46 ms: in the separating points the
    lanes' and the single kernel's rounding differences grow with the time run, and 1e-12 is
    the equivalence asked of a lane over a window, not over longer runs."""
    points = [(pairs[r], speed * RPM, torque) for r in ("short", "long")
              for speed, torque in ((5000, 2500.0), (4500, 3000.0), (5000, 1800.0), (4000, 2200.0), (4800, 2800.0))]
    assert len(points) > LANES
    options = dict(min_settle=1.0, max_settle=0.0, unsettled_windows=1, warmup=0.005)
    many = simulate_many(points, **options)
    for (pair, speed, torque), got in zip(points, many):
        want = simulate(pair, speed, torque, **options)
        assert (got.speed, got.torque, got.relief, got.steady, got.status) == \
            (want.speed, want.torque, want.relief, want.steady, want.status)
        assert got.force.shape == want.force.shape and got.settle_time == want.settle_time
        scale = np.max(np.abs(want.force))
        assert np.max(np.abs(got.force - want.force)) < TOLERANCE * scale, (speed / RPM, torque, pair.relief_name)
        for key, value in want.summary.items():
            assert got.summary[key] == pytest.approx(value, rel=TOLERANCE, abs=TOLERANCE * scale), key


def test_finish_sees_each_point_as_it_is_done_and_the_batch_keeps_only_what_it_returns(pairs):
    """simulate_many(finish=...): each result is handed over when its point is done, and once
    finish has taken what it keeps, nothing holds the samples: at every call, no earlier result
    is alive, so a batch holds the samples of its running lanes only. The list holds what
    finish returned, in the points' order, equal to simulate's figures."""
    import gc
    import weakref

    points = [(pairs[r], speed * RPM, 2500.0) for r in ("none", "long") for speed in (3000, 3500, 4000, 4500, 5000)]
    assert len(points) > LANES
    options = dict(min_settle=1.0, max_settle=0.0, unsettled_windows=1, warmup=0.0)
    earlier, alive_at_calls = [], []

    def finish(index, result):
        gc.collect()
        alive_at_calls.append(sum(ref() is not None for ref in earlier))
        earlier.append(weakref.ref(result))
        return index, result.summary["p2p_force"]

    kept = simulate_many(points, finish=finish, **options)
    assert sorted(alive_at_calls) == [0] * len(points)
    assert [i for i, _ in kept] == list(range(len(points)))
    for (pair, speed, torque), (_, p2p) in zip(points, kept):
        want = simulate(pair, speed, torque, **options).summary["p2p_force"]
        assert p2p == pytest.approx(want, rel=TOLERANCE), (pair.relief_name, speed / RPM)


def test_a_batch_stops_when_asked_and_runs_the_same_bits_when_not(pairs, monkeypatch):
    """simulate_many(stop=...): asked between runs of the lanes (how a Ctrl-C reaches a worker
    thread), it raises Stopped at the first True; the runs in between give the bits of a
    batch run without looking (the lanes resume where they left off)."""
    from gear_vibration.simulation import steady_state

    points = [(pairs[r], speed * RPM, 2500.0) for r in ("none", "long") for speed in (3000, 4000, 5000)]
    options = dict(min_settle=1.0, max_settle=0.0, unsettled_windows=1, warmup=0.002)
    whole = simulate_many(points, **options)
    monkeypatch.setattr(steady_state, "STOP_CHECK_STEPS", 997)  # many looks, none at a block's end
    asked = []
    looked = simulate_many(points, stop=lambda: asked.append(1) and False, **options)
    assert len(asked) > 20
    for a, b in zip(whole, looked):
        assert np.array_equal(a.force, b.force) and a.summary == b.summary
    calls = iter([False, False, True])
    with pytest.raises(steady_state.Stopped):
        simulate_many(points, stop=lambda: next(calls), **options)


def test_a_lane_that_blows_up_is_parked_with_its_last_good_state(pairs):
    """The blow-up of run_block, per lane: status, steps done, last good state; the other
    lanes go on, and the parked lane keeps that state while they step."""
    pair = pairs["long"]
    tight = _blowing_up(pair)
    limit = tight.params
    lanes = LaneStepper([pair, tight])
    state = pair.static_state(2500.0)
    lanes.load(0, pair, state, 0.0, pair.dt)
    lanes.load(1, tight, state, 0.0, pair.dt)
    for lane in (0, 1):
        lanes.start_block(lane, 50, 3000 * RPM, 2500.0, 1, 50)
    lanes.run()
    assert lanes.status(1) == lay.STATUS_BLOWUP and not lanes.active(1)
    y = state.copy()
    status, done, _, _ = run_block(y, 0.0, np.array([3000 * RPM]), np.array([2500.0]), pair.dt, 50, 1, limit,
                                   pair.table.values, np.full((50, lay.NOUT), np.nan), np.empty(WORK_SIZE), 512)
    assert status == lay.STATUS_BLOWUP and lanes.steps_done(1) == done
    assert np.array_equal(lanes.Y[:, 1], y)
    while lanes.active(0):
        lanes.run()
    assert lanes.status(0) == lay.STATUS_OK and lanes.steps_done(0) == 50
    assert np.array_equal(lanes.Y[:, 1], y)


def _blowing_up(pair):
    """``pair`` with a blow-up limit far below its static deflection: the first step exceeds it."""
    limit = pair.params.copy()
    limit[lay.BLOWUP] = 1e-9
    limit.flags.writeable = False
    return type(pair)(pair.config, pair.relief_name, pair.geometry, pair.table, limit, pair.dt)


def test_a_blown_up_lanes_rows_are_nan_where_run_block_leaves_nan(pairs):
    """After a blow-up, a lane's rows are NaN where run_block writes none, not what the lane's
    block before left in its rows (the lanes do not clear their rows at each block)."""
    pair = pairs["long"]
    tight = _blowing_up(pair)
    lanes = LaneStepper([pair, tight])
    state = pair.static_state(2500.0)
    lanes.load(0, pair, state, 0.0, pair.dt)
    lanes.start_block(0, 50, 3000 * RPM, 2500.0, 1, 50)
    while lanes.active(0):
        lanes.run()
    assert np.all(np.isfinite(lanes.rows(0, 50)))
    lanes.load(0, tight, state, 0.0, pair.dt)
    lanes.start_block(0, 50, 3000 * RPM, 2500.0, 1, 50)
    while lanes.active(0):
        lanes.run()
    assert lanes.status(0) == lay.STATUS_BLOWUP
    want = np.full((50, lay.NOUT), np.nan)
    run_block(state.copy(), 0.0, np.array([3000 * RPM]), np.array([2500.0]), pair.dt, 50, 1, tight.params,
              pair.table.values, want, np.empty(WORK_SIZE), 512)
    got = lanes.rows(0, 50)
    assert np.array_equal(np.isnan(got), np.isnan(want))
    assert np.isnan(got).any()


def test_a_lane_refuses_a_pair_with_more_than_per_tooth_data(pairs):
    """The lane kernel reads parameters and per-tooth data only: a pair with more packed after
    them (a fault table) is refused by a lane, not run without it (simulate_many sends such a
    pair to simulate)."""
    from gear_vibration.simulation.lanes import lanes_can_run

    soft = pairs["soft"]
    extended = np.concatenate([soft.params, [0.0, 2.0, 45.0]])  # a fault table's header, no faulted tooth
    extended.flags.writeable = False
    more = type(soft)(soft.config, soft.relief_name, soft.geometry, soft.table, extended, soft.dt)
    assert lanes_can_run(soft) and not lanes_can_run(more)
    with pytest.raises(ValueError, match="fault table"):
        LaneStepper([more]).load(0, more, soft.static_state(2500.0), 0.0, more.dt)


def test_a_parabolic_or_per_gear_relief_runs_on_the_single_pair_kernel(config):
    """The lane kernel models a linear relief alike on both gears: a parabolic or per-gear one
    is left to simulate (docs/relief.md), which simulate_many then calls."""
    from gear_vibration.model.gear_pair import with_changes
    from gear_vibration.simulation.lanes import lanes_can_run

    cfg = with_changes(config, {"reliefs": {"para": {"shape": "parabolic", "length": 6e-3, "amount": 20e-6},
                                            "mixed": {"gear1": {"length": 6e-3, "amount": 20e-6},
                                                      "gear2": {"length": 3e-3, "amount": 10e-6}}}})
    para, mixed = GearPair.from_config(cfg, "para"), GearPair.from_config(cfg, "mixed")
    assert not lanes_can_run(para) and not lanes_can_run(mixed)
    assert lanes_can_run(GearPair.from_config(config, "long"))
    got = simulate_many([(para, 2000.0 * RPM, 1500.0)])[0]
    want = simulate(para, 2000.0 * RPM, 1500.0)
    assert np.array_equal(got.force, want.force) and got.steady == want.steady

