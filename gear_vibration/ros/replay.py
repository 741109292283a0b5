"""Offline replay: the node's predictions from recorded telemetry (rosbag2 MCAP), faster than real time.

The recorded timeline is the messages' log (receive) time, as the live node sees it. The
replay does what the node does, block by block: before block k (ending at t0 + (k+1) B) it
takes every input recorded up to that time through the same input gate, then advances the
same twin with the latest accepted speed and torque. Inputs are decoded from the bag's own
ros2msg schemas, so no message package is needed for them.

Recording defects, as ``--help`` states:

* out-of-order stamps (a log time earlier than the previous one on its topic) are put in
  time order and counted;
* duplicates (a second sample on a topic at the same log time) replace the first, counted;
* gaps (no input for longer than ``max_gap``) are bridged by holding the last values
  (``gap=hold``, what the node does) or end the segment (``gap=restart``): the twin restarts
  from static equilibrium at the next input; either way counted. A hold never outlasts
  ``max_hold``: beyond it the twin restarts at the next input (a day's gap costs nothing).

Files: the input may be an MCAP file (a damaged or cut-off one is read up to the damage,
with a warning), a rosbag2 bag folder or a .db3 file. No output may be the input or another
output; the MCAP (and .rrd) are written beside their targets and renamed at the end, so a
failed run leaves nothing under the final names. A failing writer (disk full) stops the
replay within a second; Ctrl-C finalizes what was written and re-raises KeyboardInterrupt.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import heapq
import itertools
import math
import os
import queue
import signal
import sys
import threading
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..config import DEFAULT_CONFIG, load_config
from ..errors import OutputError
from ..io.bag import QOS_RELIABLE, BagError, Rosbag2McapWriter, field_value, iter_decoded, open_bag
from ..io.paths import AtomicOutput, PathLock, check_distinct, check_writable, is_regular_target
from ..core import layout as lay
from ..model.gear_pair import GearPair
from ..units import unit_factor
from ..twin.residual import build_tracker, si_scale
from ..twin.settings import TwinSettings, node_parameters
from ..twin.timeline import MEASURED, SPEED, TORQUE, Timeline
from ..twin.twin import Coast, Handover, build_timeline, build_twin
from .measured import MeasuredSource
from .messages import PREDICTION_TYPE, RESIDUAL_TYPE, SUMMARY_TYPE, block_message, residual_message, summary_message



@dataclass(frozen=True)
class Source:
    """A numeric field of a topic: ``/topic`` (field ``data``) or ``/topic:field.path[i]``."""

    topic: str
    field: str

    @classmethod
    def parse(cls, spec: str, default_field: str = "data") -> "Source":
        topic, _, path = spec.partition(":")
        return cls(topic, path or default_field)


@dataclass
class ReplayReport:
    blocks: int = 0
    summaries: int = 0
    simulated: float = 0.0
    wall: float = 0.0
    inputs: dict = field(default_factory=lambda: {"speed": 0, "torque": 0})
    out_of_order: int = 0
    duplicates: int = 0
    gaps: int = 0
    restarts: int = 0
    rejected: dict = field(default_factory=dict)
    blowups: int = 0
    missing_field: int = 0
    hold_limits: int = 0
    residuals: int = 0
    input_warning: str | None = None
    output: str = ""
    mean_force: float = 0.0       # N: mean mesh force over all blocks written
    max_p2p_force: float = 0.0    # N: the largest peak-to-peak mesh force of a block
    # a segment's first blocks written: block end (s) -> (mean, peak-to-peak) mesh force (N)
    first_blocks: dict = field(default_factory=dict)

    def add_block(self, block, end: float) -> None:
        n = self.blocks  # this block already counted
        mean, p2p = float(block.force.mean()), float(np.ptp(block.force))
        self.mean_force += (mean - self.mean_force) / max(n, 1)
        self.max_p2p_force = max(self.max_p2p_force, p2p)
        if len(self.first_blocks) < CHECK_BLOCKS:
            self.first_blocks[end] = (mean, p2p)

    def as_row(self) -> dict:
        """One line of a fleet table: what was replayed, how fast, what it found."""
        return {"output": self.output, "blocks": self.blocks, "simulated_s": round(self.simulated, 6),
                "wall_s": round(self.wall, 3), "speed_samples": self.inputs["speed"],
                "torque_samples": self.inputs["torque"], "rejected": sum(self.rejected.values()),
                "gaps": self.gaps, "restarts": self.restarts, "blowups": self.blowups,
                "mean_force_n": round(self.mean_force, 3), "max_p2p_force_n": round(self.max_p2p_force, 3)}

    def format(self) -> str:
        rate = self.simulated / self.wall if self.wall > 0 else float("inf")
        rej = ", ".join(f"{k} {v}" for k, v in self.rejected.items() if v) or "none"
        return "\n".join([
            f"replayed {self.simulated:.2f} s of telemetry in {self.wall:.2f} s ({rate:.1f} simulated s per wall s)",
            f"inputs: {self.inputs['speed']} speed, {self.inputs['torque']} torque samples; rejected: {rej}",
            f"recording: {self.out_of_order} out of order, {self.duplicates} duplicates, {self.gaps} gaps "
            f"({self.restarts} restarts, {self.hold_limits} after max_hold), {self.missing_field} messages without the field",
            f"predictions: {self.blocks} blocks, {self.summaries} summaries, {self.blowups} blow-ups -> {self.output}",
        ] + ([f"measured: {self.inputs['measured']} messages, {self.residuals} residual windows"]
             if "measured" in self.inputs else []))

    def why_nothing(self) -> str:
        """The reasons counted, for a replay that produced no block."""
        rej = ", ".join(f"{k} {v}" for k, v in self.rejected.items() if v) or "none"
        return (f"no prediction blocks: {self.inputs['speed']} speed and {self.inputs['torque']} torque samples "
                f"read, rejected: {rej}; {self.missing_field} messages without the field (the twin starts once "
                "both a speed and a torque have been accepted)")


def check_recording(path, speed: Source, torque: Source, measured: Source | None = None, **_) -> None:
    """Refuse, before any work is spread, a recording that cannot be replayed as asked: one
    :func:`open_bag` refuses, one without a source topic, or whose first speed or torque
    message has no such numeric field (BagError, one line naming the recording). Takes a
    replay's options whole."""
    sources = {"speed": speed, "torque": torque, **({"measured": measured} if measured is not None else {})}
    reader = open_bag(path)
    _check_sources(path, reader.topics, sources)
    for name, src in (("--speed", speed), ("--torque", torque)):
        for _, _, msg, _ in reader.messages({src.topic}):
            try:
                field_value(msg, src.field)
            except IndexError:
                pass  # a short array in one message: counted when replayed
            except BagError as exc:
                raise BagError(f"{path}: {name} {src.topic}:{src.field}: {exc}") from None
            break


def _check_sources(path, topics: dict, sources: dict) -> dict:
    missing = [s.topic for s in sources.values() if s.topic not in topics]
    if missing:
        listing = "; ".join(f"{t.name}  [{t.type_name}]  {t.count} messages"
                            for t in sorted(topics.values(), key=lambda t: t.name))
        raise BagError(f"{path} has no topic {', '.join(missing)}; it holds: {listing or '(no topics)'}")
    return topics


def load_inputs(path, speed: Source, torque: Source, speed_scale: float, torque_scale: float, report: ReplayReport,
                reader=None, start_ns: int | None = None, stop_ns: int | None = None):
    """Time-ordered input samples: arrays of log time (ns), kind (0 speed, 1 torque), value (SI).

    Also the raw messages, to copy the inputs used into the output bag, and each sample's
    header stamp (s; NaN without one): the node feeds a stamped input with its age. ``reader``: an open :func:`~gear_vibration.io.bag.open_bag` reader of ``path``
    (default: opened here). ``start_ns``, ``stop_ns``: only the log times in [start_ns,
    stop_ns) (one of several ranges read in parallel; a range may hold no sample).
    """
    reader = reader if reader is not None else open_bag(path)
    bounded = start_ns is not None or stop_ns is not None
    sources = {"speed": speed, "torque": torque}
    wanted = {speed.topic, torque.topic}
    times, kinds, values, raw, stamps = [], [], [], [], []
    last = {}
    checked = set()
    for topic, t_ns, msg, data in reader.messages(wanted, start_ns, stop_ns):
        raw.append((topic, t_ns, data))
        for kind, (name, src) in enumerate(sources.items()):
            if src.topic != topic:
                continue
            try:
                value = field_value(msg, src.field)
            except IndexError:
                report.missing_field += 1
                continue
            except BagError as exc:
                if (topic, src.field) not in checked:
                    raise BagError(f"{path}: {topic}:{src.field}: {exc}") from None
                raise
            checked.add((topic, src.field))
            key = (topic, kind)
            if key in last and t_ns < last[key]:
                report.out_of_order += 1
            last[key] = max(t_ns, last.get(key, t_ns))
            scale = speed_scale if kind == 0 else torque_scale
            times.append(t_ns)
            header = getattr(msg, "header", None)
            stamp = header.stamp.sec + header.stamp.nanosec * 1e-9 if header is not None else 0.0
            stamps.append(stamp if stamp > 0 else math.nan)
            kinds.append(kind)
            values.append(value * scale if math.isfinite(value) else value)
    report.input_warning = reader.warning()
    if not times and not bounded:
        raise BagError(f"{path}: no {speed.topic}:{speed.field} or {torque.topic}:{torque.field} samples "
                       f"({report.missing_field} messages without the field"
                       f"{'; ' + reader.damage if reader.damage else ''})")
    times = np.asarray(times, dtype=np.int64)
    kinds = np.asarray(kinds, dtype=np.int8)
    values = np.asarray(values, dtype=np.float64)
    stamps = np.asarray(stamps, dtype=np.float64)
    order = np.lexsort((np.arange(len(times)), times))  # stable: later in the file wins a tie
    times, kinds, values, stamps = times[order], kinds[order], values[order], stamps[order]
    # duplicates: same kind at the same log time -> keep the last
    keep = np.ones(len(times), bool)
    for kind in (0, 1):
        idx = np.flatnonzero(kinds == kind)
        dup = idx[:-1][times[idx[1:]] == times[idx[:-1]]]
        keep[dup] = False
    report.duplicates = int((~keep).sum())
    return times[keep], kinds[keep], values[keep], raw, stamps[keep]


def load_measured(path, source: Source, reader: MeasuredSource, report: ReplayReport,
                  start_ns: int | None = None, stop_ns: int | None = None):
    """The measured signal's blocks as the node fed them: (log time ns, MeasuredBlock) in
    time order, and the raw messages to copy; bounds as for :func:`load_inputs`."""
    blocks, raw = [], []
    for topic, t_ns, msg, data in iter_decoded(path, {source.topic}, start_ns, stop_ns):
        raw.append((topic, t_ns, data))
        try:
            blocks.append((t_ns, reader.block(msg, t_ns * 1e-9)))
        except IndexError:
            report.missing_field += 1
        except BagError as exc:
            raise BagError(f"{source.topic}: {exc}") from None
    blocks.sort(key=lambda b: b[0])
    report.inputs["measured"] = len(blocks)
    return blocks, raw


@dataclass
class Recording:
    """A recording's inputs, read once: the time-ordered samples the timeline is fed, the
    measured blocks, and the raw messages of the source topics that the outputs copy."""

    times: np.ndarray      # log time (ns) of each input sample
    kinds: np.ndarray      # SPEED or TORQUE
    values: np.ndarray     # SI (rad/s, N m)
    stamps: np.ndarray     # header stamp (s); NaN without one
    measured: list         # (log time ns, MeasuredBlock) of the measured signal, in time order
    raw: list              # (topic, log time ns, CDR bytes) of the source topics, in time order
    topics: dict           # name -> RecordedTopic of the source topics (the outputs declare them)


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


# Blocks a segment computes past its end, not written, to check the next segment's cold start
# against (fleet.replay_segments): a nonlinear pair can have two stable responses at one speed
# (contact loss), and a cold start may settle on the other one, whatever the warm-up.
CHECK_BLOCKS = 4


@dataclass
class SegmentEnd:
    """What a segment's replay hands on: the twin's state after its last block (the next
    segment can continue from it exactly) and its continuation past the end, block end (s)
    -> (mean, peak-to-peak) mesh force (N), to compare with the next segment's first blocks."""

    handover: Handover | None
    check: dict


def _replay_options(settings: dict, measured: Source | None, measured_period_field, measured_sample_period,
                    measured_unit, measured_gain) -> tuple[TwinSettings, MeasuredSource | None]:
    """The twin's settings and the measured signal's reader, defaults from config/node.yaml."""
    settings = TwinSettings.defaults(**settings)
    if measured is None:
        return settings, None
    params = node_parameters()
    unit = measured_unit or params["measured_unit"]
    gain = params["measured_gain"] if measured_gain is None else measured_gain
    period = params["measured_sample_period"] if measured_sample_period is None else measured_sample_period
    return settings, MeasuredSource(field=measured.field,
                                    period_field=params["measured_period_field"] if measured_period_field is None
                                    else measured_period_field,
                                    sample_period=period, scale=si_scale(settings.measured_output, unit, gain))


def read_recording(input_path, speed: Source, torque: Source, speed_unit: str, torque_unit: str,
                   measured: Source | None, measured_reader: MeasuredSource | None, report: ReplayReport,
                   start_ns: int | None = None, stop_ns: int | None = None) -> Recording:
    """The inputs of ``input_path`` (rosbag2 .mcap, bag folder or .db3), read once; the
    reading's counts (out of order, duplicates, ...) go into ``report``. ``start_ns``,
    ``stop_ns``: see :func:`load_inputs`."""
    speed_scale = unit_factor(speed_unit, "rad/s", "speed unit")
    torque_scale = unit_factor(torque_unit, "N*m", "torque unit", "torque")
    reader = open_bag(input_path)
    sources = {"speed": speed, "torque": torque, **({"measured": measured} if measured is not None else {})}
    topics = _check_sources(input_path, reader.topics, sources)
    times, kinds, values, raw, stamps = load_inputs(input_path, speed, torque, speed_scale, torque_scale,
                                                    report, reader, start_ns, stop_ns)
    if report.input_warning:
        print(report.input_warning, file=sys.stderr)
    measured_blocks = []
    if measured_reader is not None:
        measured_blocks, measured_raw = load_measured(input_path, measured, measured_reader, report, start_ns,
                                                      stop_ns)
        raw.extend(measured_raw)
    raw.sort(key=lambda r: r[1])
    return Recording(times, kinds, values, stamps, measured_blocks, raw,
                     {s.topic: topics[s.topic] for s in sources.values()})


def gear_pair(config_path, relief: str) -> GearPair:
    """The gear pair of ``config_path`` (None: the shipped configuration) and ``relief``,
    built once per process and version of the file: a worker that replays many segments or
    bags computes its stiffness and damping tables once (a tenth of a second each time)."""
    path = Path(config_path) if config_path is not None else DEFAULT_CONFIG
    try:
        st = os.stat(path)
        version = (st.st_mtime_ns, st.st_size)
    except OSError:  # load_config says why
        return GearPair.from_config(load_config(path), relief)
    return _gear_pair(str(path.resolve()), version, relief)


@functools.lru_cache(maxsize=8)
def _gear_pair(path: str, version: tuple, relief: str) -> GearPair:
    return GearPair.from_config(load_config(path), relief)


def read_range(input_path, start_ns: int, stop_ns: int, *, speed: Source, torque: Source, speed_unit: str = "rpm",
               torque_unit: str = "N*m", measured: Source | None = None, measured_period_field: str | None = None,
               measured_sample_period: float | None = None, measured_unit: str | None = None,
               measured_gain: float | None = None, config_path=None, **settings) -> tuple[Recording, dict]:
    """The inputs recorded in [start_ns, stop_ns) (log time, ns), for :func:`plan_segments`:
    ranges of a long recording read in parallel (an MCAP file reads only the chunks holding
    them). Returns the part and its reading counts (ReplayReport fields;
    out-of-order stamps are counted within a range). Takes a replay's options whole; the
    gear pair (``config_path``) does not enter."""
    _, measured_reader = _replay_options(settings, measured, measured_period_field, measured_sample_period,
                                         measured_unit, measured_gain)
    report = ReplayReport()
    part = read_recording(input_path, speed, torque, speed_unit, torque_unit, measured, measured_reader, report,
                          start_ns, stop_ns)
    return part, _reading_counts(report)


def check_outputs(input_path, config_path, output_path, rrd_path=None) -> None:
    """Refuse an output that is an input, or cannot be written (UserError, one line)."""
    # Outputs never destroy inputs; everything that can be refused is refused before any work.
    check_distinct({"the input": input_path, "--config": config_path}, {"-o": output_path, "--rrd": rrd_path})
    check_writable(output_path, "-o", bag=True)
    if rrd_path:
        check_writable(rrd_path, "--rrd")


def replay(input_path, output_path, *, speed: Source, torque: Source, speed_unit: str = "rpm",
           torque_unit: str = "N*m", rrd_path=None, config_path=None, progress: bool = True,
           window: tuple[float, float] | None = None, warmup: float | None = None,
           measured: Source | None = None, measured_period_field: str | None = None,
           measured_sample_period: float | None = None, measured_unit: str | None = None,
           measured_gain: float | None = None, writer_thread: bool = True, stop_requested=None,
           **settings) -> ReplayReport:
    """Replay ``input_path`` (rosbag2 .mcap, bag folder or .db3) into ``output_path``
    (``*.mcap``: one file; any other path: a new bag folder, see io.bag.bag_layout); returns
    the counts.

    ``window`` (t0, t1), log times in s: replay only the blocks that end in (t0, t1], a segment
    of a long recording (:func:`plan_segments`, :func:`replay_segment`). The timeline still
    runs from the recording's start (without the kernel, so the blocks and the mesh phase are
    the serial replay's); the kernel starts ``warmup`` s before t0 (default
    :func:`default_warmup`) from static equilibrium, and the blocks of the warm-up are not
    written.

    ``measured``: the measured vibration signal's topic and field, compared with the twin as
    the node does (residuals on /gear_vibration/residual); ``measured_*`` default, like the
    settings, from ``config/node.yaml``.

    ``writer_thread``: write on a thread of its own (False in a Dask task: see :func:`_predict`).
    ``stop_requested``: called between chunks; True stops the replay as a Ctrl-C does (what was
    written is finalized, then KeyboardInterrupt): how a Dask task hears of the user's Ctrl-C.

    ``settings``: any field of :class:`~gear_vibration.twin.settings.TwinSettings` in SI
    (``relief``, ``block_rate``, ``gap``, ``max_gap``, ``max_speed`` in rad/s, ...); the rest
    default from ``config/node.yaml``, as for the node.
    """
    import time as _time

    wall0 = _time.perf_counter()
    reading = dict(speed=speed, torque=torque, speed_unit=speed_unit, torque_unit=torque_unit,
                   config_path=config_path, measured=measured, measured_period_field=measured_period_field,
                   measured_sample_period=measured_sample_period, measured_unit=measured_unit,
                   measured_gain=measured_gain, **settings)
    if window is not None:
        check_outputs(input_path, config_path, output_path, rrd_path)
        segment = next(plan_segments(input_path, [window], warmup=warmup, **reading))
        report, _ = replay_segment(segment, output_path, rrd_path=rrd_path, progress=progress,
                                   writer_thread=writer_thread, stop_requested=stop_requested)
        report.wall = _time.perf_counter() - wall0
        return report
    settings, measured_reader = _replay_options(settings, measured, measured_period_field, measured_sample_period,
                                                measured_unit, measured_gain)
    report = ReplayReport(output=str(output_path))
    check_outputs(input_path, config_path, output_path, rrd_path)
    recording = read_recording(input_path, speed, torque, speed_unit, torque_unit, measured, measured_reader, report)
    pair = gear_pair(config_path, settings.relief)
    twin, timeline = build_twin(pair, settings)
    chunk = max(1, int(round(1.0 / twin.block_duration)))  # about 1 s of simulated time per kernel call
    span = float((recording.times[-1] - recording.times[0]) * 1e-9) + twin.block_duration
    _predict(_planned_in_chunks(timeline, [recording], chunk, report), twin, settings, recording.raw, recording.topics,
             output_path, rrd_path, report, measured_period=measured_reader.sample_period if measured_reader else None,
             progress=progress, progress_total=span, writer_thread=writer_thread, stop_requested=stop_requested)
    report.rejected = dict(timeline.gate.rejected)
    report.gaps, report.restarts = timeline.counters.gaps, timeline.counters.restarts
    report.hold_limits = timeline.counters.hold_limits
    report.wall = _time.perf_counter() - wall0
    return report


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
    settings, measured_reader = _replay_options(settings, measured, measured_period_field, measured_sample_period,
                                                measured_unit, measured_gain)
    if parts is None:
        report = ReplayReport()
        whole = read_recording(input_path, speed, torque, speed_unit, torque_unit, measured, measured_reader, report)
        parts = [(whole, _reading_counts(report))]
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
    for plans in _planned_in_chunks(timeline, itertools.chain([first], parts), max(1, int(round(1.0 / block))),
                                    report):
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


READING_COUNTS = ("out_of_order", "duplicates", "missing_field", "input_warning")


def _reading_counts(report: ReplayReport) -> dict:
    """What reading a recording counted (READING_COUNTS), from ``report``."""
    return {name: getattr(report, name) for name in READING_COUNTS}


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
    twin, _ = build_twin(pair, segment.settings)
    plans = segment.plans
    if start is not None:
        plans = [p for p in plans if p.end > segment.window[0]]
        twin.take_over(start)
    chunk = max(1, int(round(1.0 / twin.block_duration)))
    chunks = (plans[i:i + chunk] for i in range(0, len(plans), chunk))
    _predict(chunks, twin, segment.settings, segment.raw, segment.topics, output_path, rrd_path, report,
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


def _predict(chunks, twin, settings: TwinSettings, raw: list, topics: dict, output_path, rrd_path,
             report: ReplayReport, *, t0: float = -math.inf, resume: Coast | None = None,
             measured_period: float | None = None, progress: bool = True, progress_total: float = 0.0,
             writer_thread: bool = True, stop_requested=None) -> None:
    """Compute the planned ``chunks`` (lists of BlockPlan) and write the blocks that end after
    ``t0`` (s), with the ``raw`` source messages recorded up to each, into ``output_path`` (and
    a Rerun recording). ``resume``: start the twin there before the first block (a segment).
    Counts go into ``report``.

    ``writer_thread``: serialize and write on a thread of its own while the kernel computes the
    next chunk (a command alone on a machine: the writing costs no wall time where a core is
    free). False: write in this thread, between chunks (a Dask task, which has one core; a
    second thread would take it from the other tasks, see :func:`..fleet.replay_segments`).
    ``stop_requested``: see :func:`replay`.
    """
    from rclpy.serialization import serialize_message
    from tqdm import tqdm

    pair = twin.pair
    frame = f"{pair.geometry.z1}x{pair.geometry.z2}/{settings.relief}"
    tracker = build_tracker(settings, twin, measured_period) if measured_period is not None else None
    resid_topic = "/gear_vibration/residual"

    # A node recording to the same file holds its lock: refused, not overwritten.
    locks, targets = [], []
    try:
        for name, p in (("-o", output_path), ("--rrd", rrd_path)):
            if p and is_regular_target(Path(p)):
                locks.append(PathLock(p, name))
        targets = [AtomicOutput(output_path)] + ([AtomicOutput(rrd_path)] if rrd_path else [])
        try:
            bag = Rosbag2McapWriter(targets[0].path, name=Path(output_path).name)
        except OSError as exc:
            raise OutputError(f"cannot write -o {output_path}: {exc.strerror or exc}") from None
        pred_topic, summ_topic = "/gear_vibration/prediction", "/gear_vibration/summary"
        bag.add_topic(pred_topic, PREDICTION_TYPE, QOS_RELIABLE)
        bag.add_topic(summ_topic, SUMMARY_TYPE, QOS_RELIABLE)
        if tracker is not None:
            bag.add_topic(resid_topic, RESIDUAL_TYPE, QOS_RELIABLE)
        for t, rt in topics.items():
            bag.add_topic(t, rt.type_name, rt.qos, definition=rt.definition, hash_string=rt.hash_string or "unknown")
        rerun = None
        if rrd_path:
            from ..io.rerun_log import RerunLog

            rerun = RerunLog("gear_vibration_replay", targets[1].path, pair=pair, n_orders=settings.mesh_orders)
    except BaseException:
        for target in targets:
            target.discard()
        for lock in locks:
            lock.release()
        raise

    out: queue.Queue = queue.Queue(maxsize=256)
    failure: list[BaseException] = []  # the writer's exception, if it failed

    def write_item(item) -> None:
        kind, item = item
        if kind == "raw":
            for topic, t_ns, data in item:
                bag.write(topic, data, t_ns)
            return
        plan, block, summary, rtf, blowups, residual = item
        log_ns = int(round(plan.end * 1e9))
        if residual is not None:
            bag.write(resid_topic, serialize_message(residual_message(residual, frame)), log_ns)
            report.residuals += 1
            if rerun and residual.valid:
                rerun.log_residual(int(round(residual.end * 1e9)), residual.orders, residual.measured,
                                   residual.predicted, residual.residual, residual.unit)
        msg = block_message(block, plan.origin, frame)
        bag.write(pred_topic, serialize_message(msg), log_ns)
        if rerun:
            rerun.log_block(block, int(round(plan.origin * 1e9)))
        if summary:
            sm = summary_message(summary, plan.origin + block.end_time, frame, real_time_factor=rtf, overruns=0,
                                 rejected=plan.rejected, blowups=blowups)
            bag.write(summ_topic, serialize_message(sm), log_ns)
            report.summaries += 1
            if rerun:
                rerun.log_summary(summary, int(round((plan.origin + block.end_time) * 1e9)))

    def writer():
        try:
            while (item := out.get()) is not None:
                write_item(item)
        except BaseException as exc:  # disk full, I/O error: the main loop stops within a second
            failure.append(exc)
            while out.get() is not None:  # keep the queue moving until the main loop has seen it
                pass

    def put(item) -> None:
        """Queue an item for the writer; never blocks for good on a writer that has failed."""
        if not writer_thread:
            if item is not None:
                write_item(item)
            return
        while True:
            if failure:
                raise failure[0]
            try:
                out.put(item, timeout=0.1)
                return
            except queue.Full:
                continue

    thread = threading.Thread(target=writer, name="replay_writer", daemon=True)
    switch = sys.getswitchinterval()
    if writer_thread:
        # The kernel releases the GIL; hand it back and forth quickly so that neither thread
        # waits out the default 5 ms switch interval.
        sys.setswitchinterval(1e-4)
        thread.start()
    interrupted = False
    finished = False
    try:
        try:
            raw_i = 0
            bar = tqdm(total=progress_total, unit="s", desc="replay", disable=not progress,
                       bar_format="{l_bar}{bar}| {n:.1f}/{total:.1f} s [{elapsed}<{remaining}]")
            for plans in chunks:
                if failure:
                    raise failure[0]
                if stop_requested is not None and stop_requested():
                    raise KeyboardInterrupt
                if resume is not None:
                    twin.resume(resume)
                    resume = None
                results = twin.run(plans)
                for plan, (block, summary) in zip(plans, results):
                    first = raw_i
                    while raw_i < len(raw) and raw[raw_i][1] * 1e-9 <= plan.end:
                        raw_i += 1
                    if plan.end <= t0:  # warm-up: computed, not written
                        continue
                    if raw_i > first:
                        put(("raw", raw[first:raw_i]))
                    # Serializing and writing run on another thread while the kernel (GIL
                    # released) computes the next chunk.
                    residual = tracker.add(plan, block, summary) if tracker is not None else None
                    put(("block", (plan, block, summary, twin.real_time_factor, twin.blowups, residual)))
                    report.blocks += 1
                    report.simulated += twin.block_duration
                    report.add_block(block, plan.end)
                    bar.update(twin.block_duration)
            bar.close()
        except KeyboardInterrupt:
            interrupted = True  # finalize what was written, then re-raise
        # A second Ctrl-C must not cut the finalization short (main thread only).
        if threading.current_thread() is threading.main_thread():
            previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
        else:
            previous = None
        try:
            put(None)
            if writer_thread:
                thread.join()
            if failure:
                raise failure[0]
            bag.close()
            if rerun:
                rerun.close()
            for target in targets:
                target.commit()
            finished = True
        finally:
            if previous is not None:
                signal.signal(signal.SIGINT, previous)
    except OSError as exc:
        raise OutputError(f"cannot write -o {output_path}"
                          f"{' or --rrd ' + str(rrd_path) if rrd_path else ''}: {exc.strerror or exc}") from None
    finally:
        sys.setswitchinterval(switch)
        if not finished:
            if thread.is_alive():  # an internal error in the main loop: let the writer end
                with contextlib.suppress(queue.Full):
                    out.put(None, timeout=1.0)
                thread.join(timeout=1.0)
            with contextlib.suppress(Exception):  # a failed writer fails again on its footer
                bag.close()
            for target in targets:
                target.discard()
        for lock in locks:
            lock.release()
    report.blowups = twin.blowups
    if interrupted:
        raise KeyboardInterrupt(f"replay interrupted after {report.blocks} blocks; {output_path} is finalized")


def default_warmup(pair, tolerance: float = 1e-3) -> float:
    """Warm-up (s) before a segment of a recording replayed on its own: the time for every
    linearized mode to decay to ``tolerance`` of its start (:func:`..model.modal.decay_time`).

    The starting difference is at most of the order of the vibration itself (the
    peak-to-peak force), so 1e-3 leaves a residue well under the 0.5 % to which segments
    must match the serial replay; for the study pair 44 ms, about two blocks.
    """
    from ..model.modal import decay_time

    return decay_time(pair, tolerance)


def _planned_in_chunks(timeline: Timeline, parts, chunk: int, report: ReplayReport):
    """The timeline driven by the recording (Recordings of consecutive time ranges, in order):
    the clock stands at each block's end in turn (a replay is never late), and every input
    recorded up to that end has been fed. Yields the planned blocks in lists of ``chunk``, up
    to one block past the last input.

    The measured signal's blocks are fed in time order with the inputs (kind MEASURED); each
    input's header stamp, where it has one, is fed as its age, as the node does."""
    plans = []
    block = timeline.rules.block_duration
    t_last = None  # s, the last input sample's log time
    for part in parts:
        events = zip(part.times.tolist(), part.kinds.tolist(), part.values.tolist(), part.stamps.tolist())
        if part.measured:
            events = heapq.merge(events, ((t, MEASURED, b, math.nan) for t, b in part.measured), key=lambda e: e[0])
        for t_ns, kind, value, stamp in events:
            t = t_ns * 1e-9
            while (end := timeline.next_end()) is not None and end < t:
                plan = timeline.next_block(end)
                if plan is None:  # a gap ended the segment: the next inputs start a new one
                    break
                plans.append(plan)
                if len(plans) == chunk:
                    yield plans
                    plans = []
            if kind in (SPEED, TORQUE):
                report.inputs["speed" if kind == SPEED else "torque"] += 1
            timeline.feed(kind, t, value, t - stamp if stamp == stamp else None)
        if len(part.times):
            t_last = part.times[-1] * 1e-9
    while t_last is not None and (end := timeline.next_end()) is not None and end <= t_last + block:
        plan = timeline.next_block(end)
        if plan is None:
            break
        plans.append(plan)
        if len(plans) == chunk:
            yield plans
            plans = []
    if plans:
        yield plans
