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
from ..twin.twin import InputGate, OnlineTwin

SPEED_UNITS = {"rpm": math.pi / 30.0, "rad/s": 1.0}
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
        ])


def _check_sources(path, sources: dict) -> dict:
    topics = recorded_topics(path)
    missing = [s.topic for s in sources.values() if s.topic not in topics]
    if missing:
        listing = "\n".join(f"  {t.name}  [{t.type_name}]  {t.count} messages" for t in sorted(topics.values(), key=lambda t: t.name))
        raise BagError(f"{path} has no topic {', '.join(missing)}; it holds:\n{listing or '  (no topics)'}")
    return topics


def load_inputs(path, speed: Source, torque: Source, speed_scale: float, torque_scale: float, report: ReplayReport):
    """Time-ordered input samples: arrays of log time (ns), kind (0 speed, 1 torque), value (SI).

    Also the raw messages, to copy the inputs used into the output bag.
    """
    sources = {"speed": speed, "torque": torque}
    wanted = {speed.topic, torque.topic}
    times, kinds, values, raw = [], [], [], []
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
            kinds.append(kind)
            values.append(value * scale if math.isfinite(value) else value)
    if not times:
        raise BagError(f"{path}: no {speed.topic}:{speed.field} or {torque.topic}:{torque.field} samples")
    times = np.asarray(times, dtype=np.int64)
    kinds = np.asarray(kinds, dtype=np.int8)
    values = np.asarray(values, dtype=np.float64)
    order = np.lexsort((np.arange(len(times)), times))  # stable: later in the file wins a tie
    times, kinds, values = times[order], kinds[order], values[order]
    # duplicates: same kind at the same log time -> keep the last
    keep = np.ones(len(times), bool)
    for kind in (0, 1):
        idx = np.flatnonzero(kinds == kind)
        dup = idx[:-1][times[idx[1:]] == times[idx[:-1]]]
        keep[dup] = False
    report.duplicates = int((~keep).sum())
    return times[keep], kinds[keep], values[keep], raw


def replay(input_path, output_path, *, speed: Source, torque: Source, speed_unit: str = "rpm",
           torque_unit: str = "N*m", rrd_path=None, config_path=None, relief: str = "short",
           block_rate: float = 40.0, output_rate: float = 10000.0, summary_rate: float = 2.0,
           summary_window: float = 0.5, mesh_orders: int = 5, max_speed_rpm: float = 6000.0,
           max_torque: float = 10000.0, stale_after: float = 0.5, max_gap: float = 0.5, gap: str = "hold",
           progress: bool = True) -> ReplayReport:
    """Replay ``input_path`` (rosbag2 .mcap or bag folder) into ``output_path`` (``*.mcap``: one
    file; any other path: a new bag folder, see io.bag.bag_layout); returns the counts."""
    import time as _time

    from tqdm import tqdm

    from .messages import PREDICTION_TYPE, SUMMARY_TYPE, block_message, summary_message

    if speed_unit not in SPEED_UNITS:
        raise ValueError(f"speed unit {speed_unit!r}: allowed {', '.join(SPEED_UNITS)}")
    if torque_unit not in TORQUE_UNITS:
        raise ValueError(f"torque unit {torque_unit!r}: allowed {', '.join(TORQUE_UNITS)}")
    if gap not in ("hold", "restart"):
        raise ValueError(f"gap {gap!r}: allowed hold or restart")
    from rclpy.serialization import serialize_message

    wall0 = _time.perf_counter()
    report = ReplayReport(output=str(output_path))
    topics = _check_sources(input_path, {"speed": speed, "torque": torque})
    times, kinds, values, raw = load_inputs(input_path, speed, torque, SPEED_UNITS[speed_unit],
                                            TORQUE_UNITS[torque_unit], report)
    pair = GearPair.from_config(load_config(config_path), relief)
    frame = f"{pair.geometry.z1}x{pair.geometry.z2}/{relief}"
    gate = InputGate(max_speed_rpm * math.pi / 30, max_torque, stale_after=stale_after)
    bag = Rosbag2McapWriter(Path(output_path))
    pred_topic, summ_topic = "/gear_vibration/prediction", "/gear_vibration/summary"
    bag.add_topic(pred_topic, PREDICTION_TYPE, QOS_RELIABLE)
    bag.add_topic(summ_topic, SUMMARY_TYPE, QOS_RELIABLE)
    for t in {speed.topic, torque.topic}:
        rt = topics[t]
        bag.add_topic(t, rt.type_name, rt.qos, definition=rt.definition, hash_string=rt.hash_string or "unknown")
    rerun = None
    if rrd_path:
        from ..io.rerun_log import RerunLog

        rerun = RerunLog("gear_vibration_replay", rrd_path, pair=pair, n_orders=mesh_orders)

    def new_twin():
        return OnlineTwin(pair, 1.0 / block_rate, output_rate, summary_window, mesh_orders)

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
            result, t_start, t_now, summary, rtf, rejected, blowups, inputs = item
            msg = block_message(result, t_start, frame)
            bag.write(pred_topic, serialize_message(msg), int(round((t_start + t_now) * 1e9)))
            if rerun:
                rerun.log_block(result, int(round(t_start * 1e9)))
            if summary:
                sm = summary_message(summary, t_start + t_now, frame, real_time_factor=rtf, overruns=0,
                                     rejected=rejected, blowups=blowups)
                bag.write(summ_topic, serialize_message(sm), int(round((t_start + t_now) * 1e9)))
                report.summaries += 1
                if rerun:
                    rerun.log_summary(summary, int(round((t_start + t_now) * 1e9)))

    thread = threading.Thread(target=writer, name="replay_writer", daemon=True)
    # The kernel releases the GIL; hand it back and forth quickly so that neither thread
    # waits out the default 5 ms switch interval.
    switch = sys.getswitchinterval()
    sys.setswitchinterval(1e-4)
    thread.start()
    try:
        twin = new_twin()
        segments = plan_blocks(times, kinds, values, gate, twin.block_duration, max_gap, gap, report)
        raw.sort(key=lambda r: r[1])
        raw_i = 0
        bar = tqdm(total=float((times[-1] - times[0]) * 1e-9), unit="s", desc="replay", disable=not progress,
                   bar_format="{l_bar}{bar}| {n:.1f}/{total:.1f} s [{elapsed}<{remaining}]")
        chunk = max(1, int(round(1.0 / twin.block_duration)))  # about 1 s of simulated time per kernel call
        for seg_index, (start, initial, plan) in enumerate(segments):
            if seg_index:
                twin = new_twin()
            twin.start(*initial)  # as the node: join the machine at its first inputs
            next_summary = 0.0
            for c0 in range(0, len(plan), chunk):
                part = plan[c0:c0 + chunk]
                results = twin.advance_many([p[0] for p in part], [p[1] for p in part])
                t_block = twin.time - len(part) * twin.block_duration
                for result, (w, t, rejected) in zip(results, part):
                    t_block += twin.block_duration
                    t_end = start + t_block
                    first = raw_i
                    while raw_i < len(raw) and raw[raw_i][1] * 1e-9 <= t_end:
                        raw_i += 1
                    if raw_i > first:
                        out.put(("raw", raw[first:raw_i]))
                    summary = None
                    if t_block >= next_summary:
                        summary = twin.summary_at(t_block)
                        next_summary = t_block + 1.0 / summary_rate
                    # Serializing and writing run on another thread while the kernel (GIL
                    # released) computes the next chunk.
                    out.put(("block", (result, start, t_block, summary, twin.real_time_factor, rejected,
                                       twin.blowups, (w, t))))
                    report.blocks += 1
                    report.simulated += twin.block_duration
                    bar.update(twin.block_duration)
                report.blowups = max(report.blowups, twin.blowups)
        bar.close()
    finally:
        out.put(None)
        thread.join()
        sys.setswitchinterval(switch)
    bag.close()
    if rerun:
        rerun.close()
    report.rejected = dict(gate.rejected)
    report.wall = _time.perf_counter() - wall0
    return report


def plan_blocks(times, kinds, values, gate: InputGate, block: float, max_gap: float, gap: str,
                report: ReplayReport) -> list[tuple[float, tuple[float, float], list[tuple[float, float, int]]]]:
    """The node's view of the timeline: per segment, its start time (s), the (speed, torque)
    it starts from, and the (speed, torque, inputs rejected so far) each block ends with,
    taking every input up to the block's end through ``gate``."""
    segments = []
    current = [None, None]
    i, n = 0, len(times)
    start, plan, elapsed = None, [], 0.0
    last_input_t = None
    gap_open = False
    while True:
        if start is None:
            while i < n and (current[0] is None or current[1] is None):
                _take(gate, kinds[i], values[i], current, report)
                last_input_t = times[i] * 1e-9
                i += 1
            if current[0] is None or current[1] is None:
                break
            start, plan, elapsed = last_input_t, [], 0.0
            segments.append((start, (current[0], current[1]), plan))
        t_end = start + elapsed + block  # the very floating-point sum the node forms
        if i >= n and t_end > times[-1] * 1e-9 + block:
            break
        if i < n and times[i] * 1e-9 - last_input_t > max_gap and t_end - last_input_t > max_gap:
            if not gap_open:
                report.gaps += 1
                gap_open = True
            if gap == "restart":
                report.restarts += 1
                start, current = None, [None, None]
                continue
        while i < n and times[i] * 1e-9 <= t_end:
            _take(gate, kinds[i], values[i], current, report)
            last_input_t = times[i] * 1e-9
            gap_open = False
            i += 1
        plan.append((current[0], current[1], gate.total_rejected))
        elapsed += block
    return segments


def _take(gate: InputGate, kind: int, value: float, current: list, report: ReplayReport) -> None:
    if kind == 0:
        report.inputs["speed"] += 1
        if gate.speed(value):
            current[0] = value
    else:
        report.inputs["torque"] += 1
        if gate.torque(value):
            current[1] = value
