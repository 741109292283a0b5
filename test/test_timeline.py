"""The timeline's rules, one test each, on a simulated clock: no DDS, no wall time, no kernel.

Each test drives :class:`Timeline` the way the node does (feed at receive times, ask at clock
times) and would fail if its rule were taken out of ``twin/timeline.py``.
"""

import math

import pytest

from gear_vibration.twin.gate import InputGate
from gear_vibration.twin.timeline import SPEED, TORQUE, Timeline, TimelineRules, TimelineState

B = 0.025  # s per block


def _timeline(**rules) -> Timeline:
    rules = {"block_duration": B, "summary_period": 0.5, **rules}
    return Timeline(TimelineRules(**rules), InputGate(max_speed=1000.0, max_torque=1e4, stale_after=0.5))


def _feed_both(tl: Timeline, t: float, speed: float = 100.0, torque: float = 500.0) -> None:
    tl.feed(SPEED, t, speed)
    tl.feed(TORQUE, t, torque)


def _run_until(tl: Timeline, now: float) -> list:
    """The blocks due up to clock time ``now``, taken as a node on time takes them: the clock
    moves on to each block's end in turn, then to ``now``."""
    plans = []
    while (end := tl.next_end()) is not None and end <= now:
        plan = tl.next_block(end)
        if plan is None:
            break
        plans.append(plan)
    tl.next_block(now)  # the clock at ``now``: nothing more is due
    return plans


def test_starts_at_the_first_input_that_makes_speed_and_torque_known():
    tl = _timeline()
    tl.feed(SPEED, 10.0, 100.0)
    assert tl.next_block(20.0) is None and tl.state is TimelineState.WAITING  # torque still unknown
    tl.feed(TORQUE, 10.3, 500.0)
    tl.feed(SPEED, 10.31, 120.0)  # after the start: belongs to the first block, not to the join
    plan = tl.next_block(10.3 + B)
    assert plan.origin == 10.3 and plan.end == 10.3 + B
    assert plan.join == (100.0, 500.0)  # the twin joins at the values known at the start
    assert (plan.speed, plan.torque) == (120.0, 500.0)
    assert tl.next_block(10.3 + 2 * B).join is None  # joins once


def test_a_block_takes_the_inputs_received_up_to_its_end_and_no_later():
    tl = _timeline()
    _feed_both(tl, 0.0)
    tl.feed(SPEED, B, 200.0)          # exactly at the first block's end: in
    tl.feed(SPEED, B + 1e-9, 300.0)   # just after: next block
    first = tl.next_block(5 * B)      # asked late, the cut is still the block's end
    assert first.speed == 200.0
    assert tl.next_block(5 * B).speed == 300.0


def test_blocks_are_due_only_once_the_clock_has_passed_their_end():
    tl = _timeline()
    _feed_both(tl, 1.0)
    assert tl.next_block(1.0 + B - 1e-6) is None
    assert tl.seconds_until_due(1.0 + B - 1e-6) == pytest.approx(1e-6)
    ends = [p.end for p in _run_until(tl, 1.0 + 4 * B + 1e-9)]
    assert ends == pytest.approx([1.0 + k * B for k in (1, 2, 3, 4)])


def test_silence_longer_than_stale_after_is_reported_once_per_period():
    tl = _timeline(stale_after=0.1, max_gap=10.0)
    _feed_both(tl, 0.0)
    _run_until(tl, 0.09)
    assert tl.state is TimelineState.RUNNING
    _run_until(tl, 0.2)
    assert tl.state is TimelineState.STALE and tl.counters.stale_periods == 1
    _run_until(tl, 0.3)
    assert tl.counters.stale_periods == 1  # the same silence
    _feed_both(tl, 0.31)
    _run_until(tl, 0.35)
    assert tl.state is TimelineState.RUNNING
    _run_until(tl, 0.6)
    assert tl.state is TimelineState.STALE and tl.counters.stale_periods == 2


def test_a_gap_is_held_over_by_default_and_counted_once():
    tl = _timeline(max_gap=0.2)
    _feed_both(tl, 0.0, speed=150.0)
    plans = _run_until(tl, 1.0 + 1e-9)
    assert len(plans) == 40 and all(p.speed == 150.0 for p in plans)  # held through the silence
    assert tl.counters.gaps == 1 and tl.counters.restarts == 0


def test_a_gap_restarts_the_twin_at_the_next_inputs_under_gap_restart():
    tl = _timeline(max_gap=0.2, gap="restart")
    _feed_both(tl, 0.0)
    before = _run_until(tl, 1.0)
    assert len(before) == 8  # blocks up to 0.2 s after the last input, then the segment ends
    assert tl.state is TimelineState.WAITING and tl.counters.restarts == 1
    _feed_both(tl, 2.0, speed=90.0)
    after = _run_until(tl, 2.0 + B)
    assert after[0].origin == 2.0 and after[0].join == (90.0, 500.0)  # a new segment from static equilibrium


def test_a_clock_that_jumps_back_re_anchors_the_timeline():
    tl = _timeline()
    _feed_both(tl, 100.0)
    _run_until(tl, 101.0)
    assert tl.next_block(50.0) is None and tl.counters.clock_jumps == 1  # a bag played again
    _feed_both(tl, 50.01)
    plan = tl.next_block(50.0 + B)
    assert plan is not None and plan.end == pytest.approx(50.0 + B)
    assert plan.speed == 100.0  # the input received on the new timeline counts in the next block


def test_falling_behind_by_more_than_max_lag_skips_ahead_by_whole_blocks():
    tl = _timeline(max_lag=0.5)
    _feed_both(tl, 0.0)
    plan = tl.next_block(2.0)  # the twin's thread was stalled for two seconds
    assert tl.counters.skips == 1
    skipped = tl.counters.skipped
    assert skipped == pytest.approx(math.floor((2.0 - B) / B) * B)
    assert 2.0 - B <= plan.end <= 2.0  # the block computed now ends within a block of the clock
    assert plan.origin == pytest.approx(skipped)
    assert tl.counters.overruns == 0


def test_a_block_computed_more_than_a_block_late_is_an_overrun():
    tl = _timeline(max_lag=0.5)
    _feed_both(tl, 0.0)
    tl.next_block(B + 0.5 * B)   # half a block late: on time
    tl.next_block(2 * B + 1.5 * B)  # one and a half blocks late: an overrun
    assert tl.counters.overruns == 1 and tl.counters.skips == 0


def test_summaries_are_due_every_summary_period_of_simulated_time():
    tl = _timeline(summary_period=0.1)
    _feed_both(tl, 0.0)
    plans = _run_until(tl, 1.0 + 1e-9)
    due = [p.end for p in plans if p.summary]
    assert due[0] == B  # the first block has one: a summary as soon as there is something
    # then every 0.1 s of simulated time, to the block that reaches it (4 blocks, or 5 where
    # the sum of block durations falls short by a rounding error)
    spacing = [b - a for a, b in zip(due, due[1:])]
    assert all(0.1 - 1e-9 <= d <= 0.1 + B + 1e-9 for d in spacing), spacing
    assert len(due) in (9, 10)


def test_fault_injection_happens_once_after_the_set_simulated_time():
    tl = _timeline(inject_blowup_after=0.1)
    _feed_both(tl, 0.0)
    plans = _run_until(tl, 1.0)
    assert [k for k, p in enumerate(plans) if p.inject_blowup] == [4]  # after 4 blocks = 0.1 s


def test_rejected_inputs_are_counted_by_the_gate_and_never_reach_a_block():
    tl = _timeline()
    _feed_both(tl, 0.0)
    assert not tl.feed(SPEED, 0.01, float("nan"))
    assert not tl.feed(TORQUE, 0.01, -5.0)
    assert not tl.feed(SPEED, 0.02, 100.0, age=2.0)  # stamped and stale
    plan = tl.next_block(B)
    assert (plan.speed, plan.torque) == (100.0, 500.0) and plan.rejected == 3
    assert tl.gate.rejected["nan"] == 1 and tl.gate.rejected["negative"] == 1 and tl.gate.rejected["stale"] == 1


def test_rules_refuse_an_unknown_gap_policy():
    with pytest.raises(ValueError, match="gap 'wait': allowed hold or restart"):
        TimelineRules(block_duration=B, summary_period=0.5, gap="wait")


def test_a_hold_never_outlasts_max_hold_and_the_next_inputs_restart():
    tl = _timeline(max_gap=0.2, max_hold=1.01)
    _feed_both(tl, 0.0, speed=150.0)
    held = _run_until(tl, 86400.0)  # a day of silence
    # held up to max_hold after the last input, not a block more
    assert len(held) == 40 and held[-1].end == pytest.approx(1.0)
    assert tl.state is TimelineState.WAITING
    assert (tl.counters.gaps, tl.counters.hold_limits, tl.counters.restarts) == (1, 1, 1)
    _feed_both(tl, 86400.0, speed=90.0)
    after = _run_until(tl, 86400.0 + B)
    assert after[0].origin == 86400.0 and after[0].join == (90.0, 500.0)
    # an input within max_hold keeps the hold going
    tl = _timeline(max_gap=0.2, max_hold=1.01)
    _feed_both(tl, 0.0)
    _run_until(tl, 0.9)
    _feed_both(tl, 0.95)
    later = _run_until(tl, 1.9)  # 0.95 s after the last input: still held
    assert later[-1].end == pytest.approx(1.9, abs=B) and tl.counters.hold_limits == 0


# -- the measured signal: a third kind, cut by the same rule ------------------------------------

def test_measured_blocks_are_taken_by_the_block_whose_end_they_arrive_by():
    from gear_vibration.twin.timeline import MEASURED

    tl = _timeline()
    _feed_both(tl, 0.0)
    tl.feed(MEASURED, 0.5 * B, "a")
    tl.feed(MEASURED, B, "b")            # exactly at the first block's end: in
    tl.feed(MEASURED, B + 1e-9, "c")     # just after: next block
    first = tl.next_block(5 * B)         # asked late, the cut is still the block's end
    assert first.measured == ("a", "b")
    assert tl.next_block(5 * B).measured == ("c",)
    assert tl.next_block(5 * B).measured == ()


def test_measured_blocks_steer_nothing_and_are_not_inputs():
    from gear_vibration.twin.timeline import MEASURED

    tl = _timeline(stale_after=0.1, max_gap=0.2, gap="restart")
    tl.feed(MEASURED, 0.0, "early")      # before the start: waits for the first block
    assert tl.next_block(1.0) is None and tl.state is TimelineState.WAITING  # no speed, no torque: no start
    _feed_both(tl, 1.0)
    assert tl.next_block(1.0 + B).measured == ("early",)
    for k in range(2, 20):               # a measured stream alone is silence for the timeline
        tl.feed(MEASURED, 1.0 + k * B - 1e-3, k)
    plans = _run_until(tl, 1.0 + 20 * B)
    assert tl.counters.restarts == 1 and tl.gate.accepted == 2 and tl.gate.total_rejected == 0
    assert [m for p in plans for m in p.measured] == list(range(2, 2 + len(plans)))


def test_each_block_carries_the_speed_samples_it_took_at_their_sample_times():
    tl = _timeline()
    tl.feed(SPEED, 1.0, 100.0, age=0.004)   # stamped: sampled 4 ms before it was received
    tl.feed(TORQUE, 1.0, 500.0)
    tl.feed(SPEED, 1.01, 110.0)              # unstamped: its receive time
    tl.feed(SPEED, 1.0 + 1.5 * B, 120.0)
    first = tl.next_block(1.0 + B)
    times, values = zip(*first.speeds)
    assert times == pytest.approx((0.996, 1.01)) and values == (100.0, 110.0)  # the join's sample, then the block's
    assert tl.next_block(1.0 + 2 * B).speeds == ((1.0 + 1.5 * B, 120.0),)
