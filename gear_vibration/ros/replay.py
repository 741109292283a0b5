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
import heapq
import math
import queue
import signal
import sys
import threading
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..config import load_config
from ..errors import OutputError, UserError
from ..io.bag import QOS_RELIABLE, BagError, Rosbag2McapWriter, field_value, iter_decoded, open_bag
from ..io.paths import AtomicOutput, PathLock, check_distinct, check_writable, is_regular_target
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
    hold_limits: int = 0
    residuals: int = 0
    input_warning: str | None = None
    output: str = ""
    mean_force: float = 0.0       # N: mean mesh force over all blocks written
    max_p2p_force: float = 0.0    # N: the largest peak-to-peak mesh force of a block

    def add_block(self, block) -> None:
        n = self.blocks  # this block already counted
        self.mean_force += (float(block.force.mean()) - self.mean_force) / max(n, 1)
        self.max_p2p_force = max(self.max_p2p_force, float(np.ptp(block.force)))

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


def _check_sources(path, topics: dict, sources: dict) -> dict:
    missing = [s.topic for s in sources.values() if s.topic not in topics]
    if missing:
        listing = "; ".join(f"{t.name}  [{t.type_name}]  {t.count} messages"
                            for t in sorted(topics.values(), key=lambda t: t.name))
        raise BagError(f"{path} has no topic {', '.join(missing)}; it holds: {listing or '(no topics)'}")
    return topics


def load_inputs(path, speed: Source, torque: Source, speed_scale: float, torque_scale: float, report: ReplayReport,
                reader=None):
    """Time-ordered input samples: arrays of log time (ns), kind (0 speed, 1 torque), value (SI).

    Also the raw messages, to copy the inputs used into the output bag, and each sample's
    header stamp (s; NaN without one): the node feeds a stamped input with its age.
    ``reader``: an open :func:`~gear_vibration.io.bag.open_bag` reader of ``path`` (default:
    opened here).
    """
    reader = reader if reader is not None else open_bag(path)
    sources = {"speed": speed, "torque": torque}
    wanted = {speed.topic, torque.topic}
    times, kinds, values, raw, stamps = [], [], [], [], []
    last = {}
    checked = set()
    for topic, t_ns, msg, data in reader.messages(wanted):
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
    report.input_warning = reader.warning()
    if not times:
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
           window: tuple[float, float] | None = None, warmup: float | None = None,
           measured: Source | None = None, measured_period_field: str | None = None,
           measured_sample_period: float | None = None, measured_unit: str | None = None,
           measured_gain: float | None = None, **settings) -> ReplayReport:
    """Replay ``input_path`` (rosbag2 .mcap, bag folder or .db3) into ``output_path``
    (``*.mcap``: one file; any other path: a new bag folder, see io.bag.bag_layout); returns
    the counts.

    ``window`` (t0, t1), log times in s: replay only the blocks that end in (t0, t1], a segment
    of a long recording. The timeline still runs from the recording's start (without the
    kernel, so the blocks and the mesh phase are the serial replay's); the kernel starts
    ``warmup`` s before t0 (default :func:`default_warmup`) from static equilibrium, and the
    blocks of the warm-up are not written.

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
        raise UserError(f"speed unit {speed_unit!r}: allowed {', '.join(SPEED_UNITS)}")
    if torque_unit not in TORQUE_UNITS:
        raise UserError(f"torque unit {torque_unit!r}: allowed {', '.join(TORQUE_UNITS)}")
    settings = TwinSettings.defaults(**settings)
    measured_reader = None
    if measured is not None:
        params = node_parameters()
        unit = measured_unit or params["measured_unit"]
        gain = params["measured_gain"] if measured_gain is None else measured_gain
        period = params["measured_sample_period"] if measured_sample_period is None else measured_sample_period
        measured_reader = MeasuredSource(field=measured.field,
                                         period_field=params["measured_period_field"] if measured_period_field is None
                                         else measured_period_field,
                                         sample_period=period, scale=si_scale(settings.measured_output, unit, gain))

    wall0 = _time.perf_counter()
    report = ReplayReport(output=str(output_path))
    # Outputs never destroy inputs; everything that can be refused is refused before any work.
    check_distinct({"the input": input_path, "--config": config_path}, {"-o": output_path, "--rrd": rrd_path})
    check_writable(output_path, "-o", bag=True)
    if rrd_path:
        check_writable(rrd_path, "--rrd")
    reader = open_bag(input_path)
    sources = {"speed": speed, "torque": torque, **({"measured": measured} if measured is not None else {})}
    topics = _check_sources(input_path, reader.topics, sources)
    pair = GearPair.from_config(load_config(config_path), settings.relief)
    times, kinds, values, raw, stamps = load_inputs(input_path, speed, torque, SPEED_UNITS[speed_unit],
                                            TORQUE_UNITS[torque_unit], report, reader)
    if report.input_warning:
        print(report.input_warning, file=sys.stderr)
    measured_blocks = []
    if measured_reader is not None:
        measured_blocks, measured_raw = load_measured(input_path, measured, measured_reader, report)
        raw.extend(measured_raw)
    frame = f"{pair.geometry.z1}x{pair.geometry.z2}/{settings.relief}"
    twin, timeline = build_twin(pair, settings)
    tracker = build_tracker(settings, twin, measured_reader.sample_period) if measured_reader is not None else None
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
        for t in {s.topic for s in sources.values()}:
            rt = topics[t]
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

    def write_items():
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
            write_items()
        except BaseException as exc:  # disk full, I/O error: the main loop stops within a second
            failure.append(exc)
            while out.get() is not None:  # keep the queue moving until the main loop has seen it
                pass

    def put(item) -> None:
        """Queue an item for the writer; never blocks for good on a writer that has failed."""
        while True:
            if failure:
                raise failure[0]
            try:
                out.put(item, timeout=0.1)
                return
            except queue.Full:
                continue

    thread = threading.Thread(target=writer, name="replay_writer", daemon=True)
    # The kernel releases the GIL; hand it back and forth quickly so that neither thread
    # waits out the default 5 ms switch interval.
    switch = sys.getswitchinterval()
    sys.setswitchinterval(1e-4)
    thread.start()
    interrupted = False
    finished = False
    try:
        try:
            raw.sort(key=lambda r: r[1])
            raw_i = 0
            bar = tqdm(total=float((times[-1] - times[0]) * 1e-9), unit="s", desc="replay", disable=not progress,
                       bar_format="{l_bar}{bar}| {n:.1f}/{total:.1f} s [{elapsed}<{remaining}]")
            chunk = max(1, int(round(1.0 / twin.block_duration)))  # about 1 s of simulated time per kernel call
            t0, t1 = window if window is not None else (-math.inf, math.inf)
            warm_from = t0 - (warmup if warmup is not None else default_warmup(pair))
            computing = window is None
            for plans in _planned_in_chunks(timeline, times, kinds, values, chunk, report, measured_blocks, stamps):
                if failure:
                    raise failure[0]
                if plans[0].end > t1:
                    break
                plans = [p for p in plans if p.end <= t1]
                if not computing:
                    # a segment of a longer recording: follow the timeline without the kernel up
                    # to the warm-up, then start from static equilibrium at the serial run's phase
                    coasting = [p for p in plans if p.end <= warm_from]
                    twin.coast(coasting)
                    plans = plans[len(coasting):]
                    if not plans:
                        continue
                    twin.resume()
                    computing = True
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
                    report.add_block(block)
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
    report.rejected = dict(timeline.gate.rejected)
    report.gaps, report.restarts = timeline.counters.gaps, timeline.counters.restarts
    report.hold_limits = timeline.counters.hold_limits
    report.blowups = twin.blowups
    report.wall = _time.perf_counter() - wall0
    if interrupted:
        raise KeyboardInterrupt(f"replay interrupted after {report.blocks} blocks; {output_path} is finalized")
    return report


def default_warmup(pair, tolerance: float = 1e-3) -> float:
    """Warm-up (s) before a segment of a recording replayed on its own: the time for every
    linearized mode to decay to ``tolerance`` of its start.

    A segment starts from static equilibrium instead of the serial run's state; the
    difference is a free vibration of the linearized system, which decays as exp(-sigma t)
    in each mode, sigma = -Re(lambda) of its damped eigenvalue. The slowest non-rigid mode
    sets the warm-up: ln(1/tolerance)/sigma_min. The starting difference is at most of the
    order of the vibration itself (the peak-to-peak force), so 1e-3 (6.9 time constants)
    leaves a residue well under the 0.5 % to which segments must match the serial replay.
    For the study pair the slowest mode decays at sigma = 127 /s: 54 ms, about two blocks.
    """
    from ..model.modal import modal_analysis

    sigma = -modal_analysis(pair).eigenvalues.real
    sigma = sigma[sigma > 1e-6 * sigma.max()]  # without the torsional rigid-body pair
    return float(math.log(1.0 / tolerance) / sigma.min())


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
