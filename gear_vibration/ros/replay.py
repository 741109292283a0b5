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
  from static equilibrium at the next input; either way counted.
"""

from __future__ import annotations

import heapq
import math
import queue
import sys
import threading
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..config import load_config
from ..io.bag import QOS_RELIABLE, BagError, Rosbag2McapWriter, field_value, iter_decoded, recorded_topics
from ..model.gear_pair import GearPair
from ..units import RPM
from ..twin.residual import build_tracker, si_scale
from ..twin.settings import TwinSettings, node_parameters
from ..twin.timeline import MEASURED, SPEED, TORQUE, Timeline
from ..twin.twin import build_twin
from .measured import MeasuredSource
from .messages import PREDICTION_TYPE, RESIDUAL_TYPE, SUMMARY_TYPE, block_message, residual_message, summary_message

SPEED_UNITS = {"rpm": RPM, "rad/s": 1.0}
TORQUE_UNITS = {"N*m": 1.0, "kN*m": 1000.0}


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
    residuals: int = 0
    output: str = ""

    def format(self) -> str:
        rate = self.simulated / self.wall if self.wall > 0 else float("inf")
        rej = ", ".join(f"{k} {v}" for k, v in self.rejected.items() if v) or "none"
        return "\n".join([
            f"replayed {self.simulated:.2f} s of telemetry in {self.wall:.2f} s ({rate:.1f} simulated s per wall s)",
            f"inputs: {self.inputs['speed']} speed, {self.inputs['torque']} torque samples; rejected: {rej}",
            f"recording: {self.out_of_order} out of order, {self.duplicates} duplicates, {self.gaps} gaps "
            f"({self.restarts} restarts), {self.missing_field} messages without the field",
            f"predictions: {self.blocks} blocks, {self.summaries} summaries, {self.blowups} blow-ups -> {self.output}",
        ] + ([f"measured: {self.inputs['measured']} messages, {self.residuals} residual windows"]
             if "measured" in self.inputs else []))


def _check_sources(path, sources: dict) -> dict:
    topics = recorded_topics(path)
    missing = [s.topic for s in sources.values() if s.topic not in topics]
    if missing:
        listing = "\n".join(f"  {t.name}  [{t.type_name}]  {t.count} messages" for t in sorted(topics.values(), key=lambda t: t.name))
        raise BagError(f"{path} has no topic {', '.join(missing)}; it holds:\n{listing or '  (no topics)'}")
    return topics


def load_inputs(path, speed: Source, torque: Source, speed_scale: float, torque_scale: float, report: ReplayReport):
    """Time-ordered input samples: arrays of log time (ns), kind (0 speed, 1 torque), value (SI).

    Also the raw messages, to copy the inputs used into the output bag, and each sample's
    header stamp (s; NaN without one): the node feeds a stamped input with its age.
    """
    sources = {"speed": speed, "torque": torque}
    wanted = {speed.topic, torque.topic}
    times, kinds, values, raw, stamps = [], [], [], [], []
    last = {}
    checked = set()
    for topic, t_ns, msg, data in iter_decoded(path, wanted):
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
                    raise BagError(f"{topic}: {exc}") from None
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
    if not times:
        raise BagError(f"{path}: no {speed.topic}:{speed.field} or {torque.topic}:{torque.field} samples")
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


def load_measured(path, source: Source, reader: MeasuredSource, report: ReplayReport):
    """The measured signal's blocks as the node fed them: (log time ns, MeasuredBlock) in
    time order, and the raw messages to copy."""
    blocks, raw = [], []
    for topic, t_ns, msg, data in iter_decoded(path, {source.topic}):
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


def replay(input_path, output_path, *, speed: Source, torque: Source, speed_unit: str = "rpm",
           torque_unit: str = "N*m", rrd_path=None, config_path=None, progress: bool = True,
           measured: Source | None = None, measured_period_field: str | None = None,
           measured_sample_period: float | None = None, measured_unit: str | None = None,
           measured_gain: float | None = None, **settings) -> ReplayReport:
    """Replay ``input_path`` into ``output_path`` (rosbag2 MCAP); returns the counts.

    ``measured``: the measured vibration signal's topic and field, compared with the twin as
    the node does (residuals on /gear_vibration/residual); ``measured_*`` default, like the
    settings, from ``config/node.yaml``.

    ``settings``: any field of :class:`~gear_vibration.twin.settings.TwinSettings` in SI
    (``relief``, ``block_rate``, ``gap``, ``max_gap``, ``max_speed`` in rad/s, ...); the rest
    default from ``config/node.yaml``, as for the node.
    """
    import time as _time

    from rclpy.serialization import serialize_message
    from tqdm import tqdm

    if speed_unit not in SPEED_UNITS:
        raise ValueError(f"speed unit {speed_unit!r}: allowed {', '.join(SPEED_UNITS)}")
    if torque_unit not in TORQUE_UNITS:
        raise ValueError(f"torque unit {torque_unit!r}: allowed {', '.join(TORQUE_UNITS)}")
    settings = TwinSettings.defaults(**settings)
    if settings.gap not in ("hold", "restart"):
        raise ValueError(f"gap {settings.gap!r}: allowed hold or restart")
    reader = None
    if measured is not None:
        params = node_parameters()
        unit = measured_unit or params["measured_unit"]
        gain = params["measured_gain"] if measured_gain is None else measured_gain
        period = params["measured_sample_period"] if measured_sample_period is None else measured_sample_period
        reader = MeasuredSource(field=measured.field,
                                period_field=params["measured_period_field"] if measured_period_field is None
                                else measured_period_field,
                                sample_period=period, scale=si_scale(settings.measured_output, unit, gain))

    wall0 = _time.perf_counter()
    report = ReplayReport(output=str(output_path))
    sources = {"speed": speed, "torque": torque, **({"measured": measured} if measured is not None else {})}
    topics = _check_sources(input_path, sources)
    times, kinds, values, raw, stamps = load_inputs(input_path, speed, torque, SPEED_UNITS[speed_unit],
                                            TORQUE_UNITS[torque_unit], report)
    measured_blocks = []
    if reader is not None:
        measured_blocks, measured_raw = load_measured(input_path, measured, reader, report)
        raw.extend(measured_raw)
    pair = GearPair.from_config(load_config(config_path), settings.relief)
    frame = f"{pair.geometry.z1}x{pair.geometry.z2}/{settings.relief}"
    twin, timeline = build_twin(pair, settings)
    tracker = build_tracker(settings, twin, reader.sample_period) if reader is not None else None
    bag = Rosbag2McapWriter(Path(output_path))
    pred_topic, summ_topic = "/gear_vibration/prediction", "/gear_vibration/summary"
    bag.add_topic(pred_topic, PREDICTION_TYPE, QOS_RELIABLE)
    bag.add_topic(summ_topic, SUMMARY_TYPE, QOS_RELIABLE)
    resid_topic = "/gear_vibration/residual"
    if tracker is not None:
        bag.add_topic(resid_topic, RESIDUAL_TYPE, QOS_RELIABLE)
    for t in {s.topic for s in sources.values()}:
        rt = topics[t]
        bag.add_topic(t, rt.type_name, rt.qos, definition=rt.definition, hash_string=rt.hash_string or "unknown")
    rerun = None
    if rrd_path:
        from ..io.rerun_log import RerunLog

        rerun = RerunLog("gear_vibration_replay", rrd_path)

    out: queue.Queue = queue.Queue(maxsize=256)

    def writer():
        while True:
            item = out.get()
            if item is None:
                return
            kind, item = item
            if kind == "raw":
                for topic, t_ns, data in item:
                    bag.write(topic, data, t_ns)
                continue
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
                rerun.log_block(int(round((plan.origin + block.start_time) * 1e9)), block.sample_period, block.force,
                                block.dte, block.stiffness)
                rerun.log_inputs([int(round((plan.origin + block.end_time) * 1e9))], [plan.speed], [plan.torque])
            if summary:
                sm = summary_message(summary, plan.origin + block.end_time, frame, real_time_factor=rtf, overruns=0,
                                     rejected=plan.rejected, blowups=blowups)
                bag.write(summ_topic, serialize_message(sm), log_ns)
                report.summaries += 1

    thread = threading.Thread(target=writer, name="replay_writer", daemon=True)
    # The kernel releases the GIL; hand it back and forth quickly so that neither thread
    # waits out the default 5 ms switch interval.
    switch = sys.getswitchinterval()
    sys.setswitchinterval(1e-4)
    thread.start()
    try:
        raw.sort(key=lambda r: r[1])
        raw_i = 0
        bar = tqdm(total=float((times[-1] - times[0]) * 1e-9), unit="s", desc="replay", disable=not progress,
                   bar_format="{l_bar}{bar}| {n:.1f}/{total:.1f} s [{elapsed}<{remaining}]")
        chunk = max(1, int(round(1.0 / twin.block_duration)))  # about 1 s of simulated time per kernel call
        for plans in _planned_in_chunks(timeline, times, kinds, values, chunk, report, measured_blocks, stamps):
            results = twin.run(plans)
            for plan, (block, summary) in zip(plans, results):
                first = raw_i
                while raw_i < len(raw) and raw[raw_i][1] * 1e-9 <= plan.end:
                    raw_i += 1
                if raw_i > first:
                    out.put(("raw", raw[first:raw_i]))
                # Serializing and writing run on another thread while the kernel (GIL
                # released) computes the next chunk.
                residual = tracker.add(plan, block, summary) if tracker is not None else None
                out.put(("block", (plan, block, summary, twin.real_time_factor, twin.blowups, residual)))
                report.blocks += 1
                report.simulated += twin.block_duration
                bar.update(twin.block_duration)
        bar.close()
    finally:
        out.put(None)
        thread.join()
        sys.setswitchinterval(switch)
    bag.close()
    if rerun:
        rerun.close()
    report.rejected = dict(timeline.gate.rejected)
    report.gaps, report.restarts = timeline.counters.gaps, timeline.counters.restarts
    report.blowups = twin.blowups
    report.wall = _time.perf_counter() - wall0
    return report


def _planned_in_chunks(timeline: Timeline, times, kinds, values, chunk: int, report: ReplayReport,
                       measured=(), stamps=None):
    """The timeline driven by the recording: the clock stands at each block's end in turn (a
    replay is never late), and every input recorded up to that end has been fed. Yields the
    planned blocks in lists of ``chunk``, up to one block past the last input.

    ``measured``: (log time ns, MeasuredBlock) of the measured signal, fed in time order with
    the inputs (kind MEASURED). ``stamps``: each input's header stamp (s, NaN: none), fed as
    its age like the node does."""
    plans = []
    block = timeline.rules.block_duration
    stamps = stamps.tolist() if stamps is not None else [math.nan] * len(times)
    events = zip(times.tolist(), kinds.tolist(), values.tolist(), stamps)
    if measured:
        events = heapq.merge(events, ((t, MEASURED, b, math.nan) for t, b in measured), key=lambda e: e[0])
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
    t_last = times[-1] * 1e-9
    while (end := timeline.next_end()) is not None and end <= t_last + block:
        plan = timeline.next_block(end)
        if plan is None:
            break
        plans.append(plan)
        if len(plans) == chunk:
            yield plans
            plans = []
    if plans:
        yield plans
