"""The rig and the node's loop without DDS: a truth sensor, the timeline, the twin and the
residual tracker on a simulated clock, fed as the node is fed (test helper).

The rig publishes speed and torque every ``1 / rate`` s and one block of truth samples per
``block`` s, stamped with its first sample's time; everything arrives ``latency`` s later.
"""

from __future__ import annotations

from gear_vibration.twin.residual import build_tracker, measured_block
from gear_vibration.twin.timeline import MEASURED, SPEED, TORQUE


def run_loop(twin, timeline, settings, truth, speed_of, torque: float, duration: float, *, faulty_between=(0.0, 0.0),
             rate: float = 200.0, latency: float = 1e-3, t0: float = 1000.0, measured_until: float = float("inf"),
             tracker=None):
    """Residuals of every summary window (list of twin.residual.Residual) over ``duration`` s.

    ``speed_of(t)``: gear 1 speed (rad/s) at rig time t (s); ``faulty_between``: rig times
    (s) during which the truth's seeded faults are on; ``measured_until``: rig time (s) after
    which the sensor is silent (speed and torque go on); ``tracker``: the residual tracker
    (default: built here).
    """
    tracker = tracker if tracker is not None else build_tracker(settings, twin)
    events = []  # (receive time, kind, value)
    for k in range(int(duration * rate) + 1):
        t = k / rate
        events.append((t0 + t + latency, SPEED, speed_of(t)))
        events.append((t0 + t + latency, TORQUE, torque))
    truth.start(speed_of(0.0), torque)
    n_blocks = int(duration / truth.block_duration)
    for j in range(n_blocks):
        start, end = j * truth.block_duration, (j + 1) * truth.block_duration
        if start >= measured_until:
            break
        faulty = faulty_between[0] <= start < faulty_between[1]
        x = truth.block(speed_of(end), torque, faulty)
        # the truth's first sample is one sample period into the block (as the twin's)
        block = measured_block(x, t0 + end + latency, truth.sample_period, stamp=t0 + start + truth.sample_period)
        events.append((t0 + end + latency, MEASURED, block))
    events.sort(key=lambda e: e[0])
    results = []
    for t, kind, value in events:
        while (end := timeline.next_end()) is not None and end < t:
            plan = timeline.next_block(end)
            if plan is None:
                break
            [(blk, summary)] = twin.run([plan])
            r = tracker.add(plan, blk, summary)
            if r is not None:
                results.append(r)
        timeline.feed(kind, t, value)
    return results


def speed_ramp(start: float, stop: float, ramp: float):
    return lambda t: start + (stop - start) * min(max(t / ramp, 0.0), 1.0)

