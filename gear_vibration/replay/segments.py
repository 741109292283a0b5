"""One long recording replayed in time segments: planned once by the recording's timeline,
each segment computed on its own (a Dask task, see fleet.py) from a warm-up before its start.

A segment starts from static equilibrium instead of the serial run's state; the warm-up
(:func:`default_warmup`) lets that difference decay before the segment's first written block,
and the CHECK_BLOCKS blocks past its end let the next segment's cold start be checked.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from dataclasses import dataclass, field

import numpy as np

from ..core import layout as lay
from ..io.bag import BagError
from ..twin.settings import TwinSettings
from ..twin.timeline import SPEED, TORQUE
from ..twin.twin import Coast, Handover, build_timeline, build_twin
from .predict import predict
from .recording import (Source, check_outputs, gear_pair, planned_in_chunks, read_recording, recording_end,
                        replay_options)
from .report import CHECK_BLOCKS, ReplayReport, reading_counts

@dataclass
class SegmentPlan:
    """One time segment of a recording, planned by the recording's one timeline: everything a
    worker needs to replay it on its own (:func:`replay_segment`), without reading the bag.

    ``plans`` are the blocks ending in (t0 - warm-up, t1]; the twin resumes from ``coast``
    (where the serial replay's timeline stood before them) at static equilibrium; the blocks
    ending after t0 are written. Counts are the segment's: the input samples recorded in
    (t0, t1], the rejections, gaps and restarts while its blocks were planned.
    """

    index: int
    source: str                   # the recording (an output must not be it)
    window: tuple[float, float]   # (t0, t1], log time (s)
    coast: Coast
    plans: list
    raw: list                     # source messages after the block before ``plans``, up to their last end
    topics: dict
    check: list                   # the next CHECK_BLOCKS blocks after t1: computed, not written (see
                                  # :class:`SegmentEnd`)
    settings: TwinSettings
    config_path: str | None
    measured_period: float | None  # s, the measured signal's sample period (None: no measured topic)
    inputs: dict = field(default_factory=lambda: {"speed": 0, "torque": 0})  # samples within the segment
    rejected: dict = field(default_factory=dict)
    gaps: int = 0
    restarts: int = 0
    hold_limits: int = 0
    reading: dict = field(default_factory=dict)  # the recording's reading counts (ReplayReport fields)


@dataclass
class SegmentEnd:
    """What a segment's replay hands on: the twin's state after its last block (the next
    segment can continue from it exactly) and its continuation past the end, block end (s)
    -> (mean, peak-to-peak) mesh force (N), to compare with the next segment's first blocks."""

    handover: Handover | None
    check: dict


def plan_segments(input_path, windows, *, speed: Source, torque: Source, speed_unit: str = "rpm",
                  torque_unit: str = "N*m", config_path=None, warmup: float | None = None,
                  measured: Source | None = None, measured_period_field: str | None = None,
                  measured_sample_period: float | None = None, measured_unit: str | None = None,
                  measured_gain: float | None = None, parts=None, **settings):
    """Plan time segments of one recording: yields a :class:`SegmentPlan` per window (t0, t1]
    (in time order, not overlapping), each as soon as the timeline has passed it.

    The recording's timeline is followed once, here, without the kernel (a few per cent of a
    replay's work); a segment's worker then only computes its own blocks and its warm-up,
    from the plan alone (it does not read the recording), whatever the recording's length.
    ``parts``: the inputs already read, as (Recording, reading counts) of consecutive time
    ranges in time order (:func:`read_range`); a lazy iterable is consumed as planning needs
    it, so the first segments are handed out while later ranges are still being read.
    Default: the recording read here, whole. Options as for :func:`replay`.
    """
    windows = sorted(windows)
    settings, measured_reader = replay_options(settings, measured, measured_period_field, measured_sample_period,
                                               measured_unit, measured_gain)
    if parts is None:
        report = ReplayReport()
        whole = read_recording(input_path, speed, torque, speed_unit, torque_unit, measured, measured_reader, report)
        parts = [(whole, reading_counts(report))]
    pair = gear_pair(config_path, settings.relief)
    timeline = build_timeline(pair, settings)
    block = timeline.rules.block_duration
    wrap = float(pair.params[lay.WRAP1])
    warm = warmup if warmup is not None else default_warmup(pair)
    read = _ReadSoFar()
    parts = read.follow(parts)
    first = next(parts)
    common = dict(source=str(input_path), topics=first.topics, settings=settings,
                  config_path=None if config_path is None else str(config_path),
                  measured_period=measured_reader.sample_period if measured_reader else None)
    coast = Coast()
    waiting = list(enumerate(windows))   # not begun: the timeline has not reached their warm-up
    open_ = []                           # (segment, timeline counters and rejections at its start, raw from (s))
    last_end = -math.inf                 # end (s) of the last block planned

    def begin(k, window):
        segment = SegmentPlan(index=k, window=window, coast=dataclasses.replace(coast), plans=[], raw=[], check=[],
                              **common)
        return segment, dataclasses.replace(timeline.counters), dict(timeline.gate.rejected), last_end

    def finish(segment, counters, rejected, raw_from):
        # every input up to the segment's end has been read: the timeline planned past it
        if segment.plans:  # compared in s, as the replay compares them with the blocks' ends
            segment.raw = read.raw_between(raw_from, segment.plans[-1].end)
        segment.inputs = read.samples_between(*segment.window)
        segment.reading = dict(read.counts)
        now = timeline.counters
        segment.gaps, segment.restarts = now.gaps - counters.gaps, now.restarts - counters.restarts
        segment.hold_limits = now.hold_limits - counters.hold_limits
        segment.rejected = {k: v - rejected.get(k, 0) for k, v in timeline.gate.rejected.items()}
        return segment

    report = ReplayReport()  # the timeline's input counts (unused: each segment counts its own)
    hold_until = recording_end(input_path, look_back=settings.max_hold + 1.0)  # as the serial replay holds
    for plans in planned_in_chunks(timeline, itertools.chain([first], parts), max(1, int(round(1.0 / block))),
                                   report, hold_until):
        for plan in plans:
            for entry in [e for e in open_ if plan.end > e[0].window[1]]:
                entry[0].check.append(plan)
                if len(entry[0].check) == CHECK_BLOCKS:
                    open_.remove(entry)
                    yield finish(*entry)
            while waiting and plan.end > waiting[0][1][0] - warm:
                entry = begin(*waiting.pop(0))
                if plan.end > entry[0].window[1]:  # a window no block ends in (inside a block or a gap)
                    yield finish(*entry)
                else:
                    open_.append(entry)
            for segment, *_ in open_:
                if plan.end <= segment.window[1]:
                    segment.plans.append(plan)
            coast.follow([plan], block, wrap)
            last_end = plan.end
    if not read.samples:
        raise BagError(f"{input_path}: no {speed.topic}:{speed.field} or {torque.topic}:{torque.field} samples")
    for entry in open_ + [begin(k, window) for k, window in waiting]:  # the latter: beyond the last block
        yield finish(*entry)


class _ReadSoFar:
    """What the parts of a recording read so far hold: per part, its raw source messages and
    its input samples' times and kinds (to cut them per segment), and the reading counts
    summed. Parts are kept apart, not joined, so that taking one in costs its own size."""

    def __init__(self):
        self.parts = []  # (raw, raw times s, sample times s, kinds), in time order
        self.counts = {"out_of_order": 0, "duplicates": 0, "missing_field": 0, "input_warning": None}

    def follow(self, parts):
        """The Recordings of ``parts``, each taken in as it is reached."""
        for part, counts in parts:
            raw_times = np.array([r[1] for r in part.raw], dtype=np.int64) * 1e-9
            self.parts.append((part.raw, raw_times, part.times * 1e-9, part.kinds))
            for name in ("out_of_order", "duplicates", "missing_field"):
                self.counts[name] += counts[name]
            self.counts["input_warning"] = self.counts["input_warning"] or counts["input_warning"]
            yield part

    @property
    def samples(self) -> int:
        return sum(len(times) for _, _, times, _ in self.parts)

    def raw_between(self, after: float, until: float) -> list:
        """The raw messages logged in (after, until] (s)."""
        out = []
        for raw, times, _, _ in self.parts:
            lo, hi = np.searchsorted(times, [after, until], side="right")
            out += raw[lo:hi]
        return out

    def samples_between(self, after: float, until: float) -> dict:
        """Speed and torque samples logged in (after, until] (s)."""
        counts = {"speed": 0, "torque": 0}
        for _, _, times, kinds in self.parts:
            lo, hi = np.searchsorted(times, [after, until], side="right")
            counts["speed"] += int(np.sum(kinds[lo:hi] == SPEED))
            counts["torque"] += int(np.sum(kinds[lo:hi] == TORQUE))
        return counts


def replay_segment(segment: SegmentPlan, output_path, *, rrd_path=None, progress: bool = False,
                   start: Handover | None = None, writer_thread: bool = True,
                   stop_requested=None) -> tuple[ReplayReport, SegmentEnd]:
    """Replay one planned segment (:func:`plan_segments`) into ``output_path``: resume the twin
    where the serial timeline stood, compute the warm-up and the segment, write the segment;
    then compute its CHECK_BLOCKS continuation (not written).

    ``start``: the previous segment's hand-over (:class:`SegmentEnd`): continue from its
    state exactly, without a warm-up (a segment whose cold start settled elsewhere).
    ``writer_thread``, ``stop_requested``: see :func:`replay`.
    """
    import time as _time

    wall0 = _time.perf_counter()
    report = ReplayReport(output=str(output_path))
    check_outputs(segment.source, segment.config_path, output_path, rrd_path)
    pair = gear_pair(segment.config_path, segment.settings.relief)
    twin, _ = build_twin(pair, segment.settings, threaded=writer_thread)
    plans = segment.plans
    if start is not None:
        plans = [p for p in plans if p.end > segment.window[0]]
        twin.take_over(start)
    chunk = max(1, int(round(1.0 / twin.block_duration)))
    chunks = (plans[i:i + chunk] for i in range(0, len(plans), chunk))
    predict(chunks, twin, segment.settings, segment.raw, segment.topics, output_path, rrd_path, report,
            t0=segment.window[0], resume=segment.coast if start is None else None,
            measured_period=segment.measured_period, progress=progress,
            progress_total=sum(p.end > segment.window[0] for p in plans) * twin.block_duration,
            writer_thread=writer_thread, stop_requested=stop_requested)
    for name, value in segment.reading.items():
        setattr(report, name, value)
    report.inputs = dict(segment.inputs)
    report.rejected = dict(segment.rejected)
    report.gaps, report.restarts, report.hold_limits = segment.gaps, segment.restarts, segment.hold_limits
    end = SegmentEnd(handover=twin.hand_over() if plans else start, check={})
    if segment.check and (plans or start is not None):
        for plan, (block, _) in zip(segment.check, twin.run(segment.check)):
            end.check[plan.end] = (float(block.force.mean()), float(np.ptp(block.force)))
    report.wall = _time.perf_counter() - wall0
    return report, end


def default_warmup(pair, tolerance: float = 1e-3) -> float:
    """Warm-up (s) before a segment of a recording replayed on its own: the time for every
    linearized mode to decay to ``tolerance`` of its start (:func:`..model.modal.decay_time`).

    The starting difference is at most of the order of the vibration itself (the
    peak-to-peak force), so 1e-3 leaves a residue well under the 0.5 % to which segments
    must match the serial replay; for the study pair 44 ms, about two blocks.
    """
    from ..model.modal import decay_time

    return decay_time(pair, tolerance)
