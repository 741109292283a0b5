"""ROS 2 node: the gear pair's digital twin, fed by measured shaft speed and input torque.

A thin adapter: topics and parameters in; the twin's timeline and :class:`~gear_vibration.twin.twin.OnlineTwin`
in the middle; prediction blocks, summaries, /diagnostics, MCAP, Rerun and live Foxglove
(``foxglove_port``) out. The twin runs on its own thread against the node's clock (ROS time:
/clock with use_sim_time).

Run: ``gear-vibration node [--ros-args -p name:=value ...]``; parameters default from
``config/node.yaml``. Every parameter is checked at start-up against its range in
:data:`~gear_vibration.twin.settings.SETTINGS` (an integer is fine for a real number:
``block_rate:=100``); a bad one, a name that is not a setting (``blok_rate:=10``), an
unwritable recording path, one that another process is recording to (an exclusive lock), an
existing recording without ``overwrite:=true``, a ``foxglove_port`` that cannot be served (in
use), or the measured signal on an input's topic, refuses the start in one line, exit 2, before
any file is opened. A recording that fails later (disk full) stops the recording, not the
twin: /diagnostics reports it as ERROR.
"""

from __future__ import annotations

import difflib
import gc
import signal
import sys
import threading
import time
from pathlib import Path

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.executors import ExternalShutdownException
from rclpy.experimental import EventsExecutor
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from rclpy.serialization import serialize_message
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, String

from gear_vibration_msgs.msg import (
    ConditionIndicators, MeshPredictionBand, MeshPredictionBlock, VibrationResidual, VibrationSummary,
    VibrationSummaryBand,
)

from ..config import DEFAULT_CONFIG, DEFAULT_NODE_PARAMS, load_config
from ..errors import UserError
from ..io.bag import QOS_BEST_EFFORT, QOS_RELIABLE, Rosbag2McapWriter
from ..io.measured import MeasuredSource
from ..io.paths import PathLock, check_distinct, check_writable, refuse_existing_recording
from ..io.recorder import Recorder
from ..model.gear_pair import GearPair
from ..twin.residual import build_tracker, si_scale
from ..twin.settings import NODE_NAME, SETTINGS, Setting, TwinSettings, check_parameter, node_parameters
from ..twin.timeline import MEASURED, SPEED, TORQUE, TimelineState
from ..twin.twin import build_twin
from ..units import unit_factor
from .measured import message_type
from .messages import twin_messages

DEFAULT_PARAMS = DEFAULT_NODE_PARAMS


# Parameters every rclpy node declares itself: not the twin's, but not unknown either.
ROS_PARAMETERS = ("use_sim_time", "start_type_description_service")


def parameter_descriptor(setting: Setting) -> ParameterDescriptor:
    """What ``ros2 param describe`` shows, from the setting's one definition: description
    and unit, range or choices, read-only (the twin reads its parameters once, at start-up).
    Dynamically typed, so that ``block_rate:=100`` (an integer for a real number) is not
    refused by rclpy: it is applied after our own check
    (:func:`~gear_vibration.twin.settings.check_parameter`), which takes it as 100.0 and
    refuses a bad value in one line."""
    unit = f", {setting.unit}" if setting.unit else ""
    d = ParameterDescriptor(name=setting.name, description=setting.description + unit, dynamic_typing=True,
                            read_only=True)
    if setting.choices:
        d.additional_constraints = "one of " + ", ".join(setting.choices)
    if setting.low is not None and setting.kind is int:
        d.integer_range = [IntegerRange(from_value=setting.low, to_value=setting.high, step=1)]
    elif setting.low is not None:
        d.floating_point_range = [FloatingPointRange(from_value=float(setting.low), to_value=float(setting.high),
                                                     step=0.0)]
    return d


def refuse_unknown_parameters(names) -> None:
    """A parameter given to the node that is not one of its settings is a typing error
    (``blok_rate:=10``): refused by name, with the setting it was probably meant to be."""
    unknown = sorted(set(names) - set(SETTINGS) - set(ROS_PARAMETERS))
    if unknown:
        guess = difflib.get_close_matches(unknown[0], SETTINGS, n=1)
        hint = f" (did you mean {guess[0]}?)" if guess else ""
        raise UserError(f"parameter {unknown[0]} is not a parameter of the node{hint}: allowed the parameters "
                        "of config/node.yaml (docs/parameters.md)")


def refuse_shared_topics(p: dict) -> None:
    """The inputs and the measured signal each on a topic of its own: ``measured_topic:=/rig/speed``
    would subscribe a second type to the speed's topic (rcl refuses it with a traceback), and
    ``torque_topic`` equal to ``speed_topic`` would take every speed for a torque."""
    inputs = ["speed_topic", "torque_topic"] if p["input_type"] == "float64" else ["joint_topic"]
    named = inputs + (["measured_topic"] if p["measured_topic"] else [])
    for i, name in enumerate(named):
        for other in named[:i]:
            if p[name] == p[other]:
                raise UserError(f"parameter {name} = {p[name]!r} is also {other}: allowed a topic of its own "
                                f"({', '.join(named)} each name another)")


class ThreadTimes:
    """Where the twin's thread spends its time, summed over blocks (s of wall time): computing
    a block (the kernel call and the Python around it) and recording it (the residual, the
    messages, their publication, MCAP and Rerun). With the kernel's own wall and CPU time
    (OnlineTwin) the diagnostics give the figures per block, so a slow node can be told from a
    slow kernel."""

    def __init__(self):
        self.blocks, self.block, self.record = 0, 0.0, 0.0

    def add_block(self, block: float) -> None:
        self.blocks += 1
        self.block += block

    def per_block_ms(self, twin) -> dict:
        """Per block (ms): the kernel's wall and CPU time, the rest of computing it, recording it."""
        n = max(self.blocks, 1)
        return {"kernel_ms_per_block": twin.compute_time / n * 1e3,
                "kernel_cpu_ms_per_block": twin.compute_cpu / n * 1e3,
                "python_ms_per_block": (self.block - twin.compute_time) / n * 1e3,
                "record_ms_per_block": self.record / n * 1e3}


# Inputs: sensor-data QoS (best effort, volatile: any telemetry publisher matches), but a
# reader queue of 1 s at 200 Hz instead of its 5 samples: a callback thread held up for more
# than 25 ms (a busy machine, the first block) would otherwise lose samples nobody resends.
INPUT_QOS = QoSProfile(depth=200, reliability=qos_profile_sensor_data.reliability,
                       durability=qos_profile_sensor_data.durability, history=qos_profile_sensor_data.history)


class TwinNode(Node):
    """Subscribes to speed and torque, publishes predictions, summaries and diagnostics.

    The callbacks feed the twin's :class:`~gear_vibration.twin.timeline.Timeline`; the twin's
    thread asks it for the blocks that are due on the node's clock and publishes them. Every
    rule of when a block runs and with which inputs lives in the timeline, none here.
    """

    def __init__(self):
        # every parameter given (the params file, -p name:=value) is declared, so that one
        # that is not a setting can be refused by name
        super().__init__(NODE_NAME, automatically_declare_parameters_from_overrides=True)
        refuse_unknown_parameters(self.get_parameters_by_prefix(""))
        defaults = node_parameters()
        self.p = {}
        for name, setting in SETTINGS.items():
            # one not given is declared untyped and unranged; each is checked by us, then described in full
            if not self.has_parameter(name):
                self.declare_parameter(name, defaults[name], ParameterDescriptor(name=name, dynamic_typing=True))
            self.p[name] = check_parameter(name, self.get_parameter(name).value)
            self.set_descriptor(name, parameter_descriptor(setting))
        refuse_shared_topics(self.p)
        settings = TwinSettings.from_parameters(self.p)
        if settings.residual_alarm == "band" and not self.p["measured_topic"]:  # else no alarm at all, unsaid
            raise UserError("parameter residual_alarm = 'band' with measured_topic = '': the band alarm compares a "
                            "measured signal with the ensemble's band; allowed: a measured_topic, or residual_alarm "
                            "threshold")
        cfg = load_config(self.p["config_file"] or None)
        self.pair = GearPair.from_config(cfg, settings.relief)
        self.twin, self.timeline = build_twin(self.pair, settings)
        self.speed_scale = unit_factor(self.p["speed_unit"], "rad/s", "parameter speed_unit")
        self.frame = f"{self.pair.geometry.z1}x{self.pair.geometry.z2}/{self.pair.relief_name}"
        # One lock around reading the clock and feeding the timeline, and around asking it:
        # a block then gets exactly the inputs received up to its end, as the replay sees them.
        self.lock = threading.Lock()

        reliable = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
        self.pub_block = self.create_publisher(MeshPredictionBlock, "~/prediction", reliable)
        self.pub_summary = self.create_publisher(VibrationSummary, "~/summary", reliable)
        self.pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self.outputs = {"prediction": self.pub_block, "summary": self.pub_summary}
        if settings.ensemble > 1:  # an ensemble twin: its bands beside the nominal's predictions
            self.outputs["band"] = self.create_publisher(MeshPredictionBand, "~/prediction_band", reliable)
            self.outputs["summary_band"] = self.create_publisher(VibrationSummaryBand, "~/summary_band", reliable)

        if self.p["input_type"] == "float64":
            self.create_subscription(Float64, self.p["speed_topic"], self._on_speed, INPUT_QOS)
            self.create_subscription(Float64, self.p["torque_topic"], self._on_torque, INPUT_QOS)
            inputs = [(self.p["speed_topic"], "std_msgs/msg/Float64"), (self.p["torque_topic"], "std_msgs/msg/Float64")]
        else:
            self.create_subscription(JointState, self.p["joint_topic"], self._on_joint_state, INPUT_QOS)
            inputs = [(self.p["joint_topic"], "sensor_msgs/msg/JointState")]
        # the measured vibration signal (optional): compared with the twin in mesh orders
        self.residual = None
        if self.p["measured_topic"]:
            self._setup_measured(settings, inputs)
        # Recording paths: checked and locked before anything is truncated, and only once every
        # other parameter has been checked (a node that refuses to start has opened nothing).
        check_distinct({"config_file": self.p["config_file"] or DEFAULT_CONFIG},
                       {"mcap_path": self.p["mcap_path"] or None, "rrd_path": self.p["rrd_path"] or None})
        self.locks = []
        self.closing_error = None  # why the MCAP recording could not be finalized, if it failed
        self.live = None  # the Foxglove WebSocket server (foxglove_port), if any
        try:
            for name in ("mcap_path", "rrd_path"):
                if self.p[name]:
                    check_writable(self.p[name], f"parameter {name}", bag=name == "mcap_path")
                    self.locks.append(PathLock(self.p[name], f"parameter {name}"))
                    # after the lock: a live node's file is refused as such, not as an old one
                    if not self.p["overwrite"]:
                        refuse_existing_recording(self.p[name], f"parameter {name}", "-p overwrite:=true")
            if self.p["foxglove_port"]:  # a port in use refuses the start before any file is opened
                from ..io.foxglove_live import FoxgloveLive

                self.live = FoxgloveLive(self.p["foxglove_port"], log=self._foxglove_log)
        except UserError:
            self._release_locks()
            raise
        bag = Rosbag2McapWriter(Path(self.p["mcap_path"])) if self.p["mcap_path"] else None
        rerun = None
        if self.p["rrd_path"] or self.p["rerun_connect"]:
            from ..io.rerun_log import RerunLog

            rerun = RerunLog("gear_vibration", self.p["rrd_path"] or None, self.p["rerun_connect"] or None,
                             pair=self.pair, n_orders=self.p["mesh_orders"],
                             full_rate_span=self.p["rerun_full_rate_span"],
                             measured=settings.measured_output if self.residual is not None else None,
                             residual_levels=(settings.residual_warn, settings.residual_error))
        for lock in self.locks:  # the files now exist: their inodes locked too (another name, a hard link)
            lock.hold_inode()

        # every block, summary and residual goes out through one recorder, the replay's too
        self.recorder = Recorder(twin_messages(), self.frame, bag=bag, rerun=rerun, live=self.live,
                                 topics={name: pub.topic_name for name, pub in self.outputs.items()},
                                 residuals=self.residual is not None, bands=settings.ensemble > 1,
                                 publish=lambda name, msg: self.outputs[name].publish(msg),
                                 clock_ns=lambda: self.get_clock().now().nanoseconds,
                                 on_stopped=self._recording_stopped)
        if bag:
            bag.add_topic("/diagnostics", "diagnostic_msgs/msg/DiagnosticArray", QOS_RELIABLE)
            if self.residual is not None:
                bag.add_topic(self.p["measured_topic"], self.p["measured_type"], QOS_RELIABLE)
            for topic, type_name in inputs:
                bag.add_topic(topic, type_name, QOS_BEST_EFFORT)
        if self.live:
            self.live.add_topic("/diagnostics", "diagnostic_msgs/msg/DiagnosticArray")

        self.thread_times = ThreadTimes()
        self.create_timer(1.0, self._publish_diagnostics)
        self.running = True
        # What is alive now (the imports, the kernel, the pair: some 240 000 objects) lives as
        # long as the node; a full collection of the garbage collector scans it all, 60-160 ms
        # with the GIL held, the twin up to six blocks late (the demo's one overrun in some runs
        # of 1450 blocks). Frozen, collections scan only what comes after.
        gc.collect()
        gc.freeze()
        self.thread = threading.Thread(target=self._run, name="gear_vibration_twin", daemon=True)
        self.thread.start()
        description = (f"twin of {self.frame}: dt {self.pair.dt * 1e6:.3f} us, blocks of "
                       f"{self.twin.block_duration * 1e3:.2f} ms, {1 / self.twin.sample_period:.0f} samples/s; "
                       f"inputs {[t for t, _ in inputs]}")
        self._announce_ready(description)
        self.get_logger().info(description)
        if hasattr(self.twin, "describe"):  # an ensemble: its members and the kernels they step on
            self.get_logger().info(self.twin.describe())
        if self.live:
            self.get_logger().info(f"Foxglove: ws://127.0.0.1:{self.live.port} serves {sorted(self.live.channels)}")

    def _announce_ready(self, description: str) -> None:
        """Latch ``~/ready`` once the twin takes inputs: its kernel is compiled (or loaded from
        the cache) and every subscription exists. A rig (``rig --wait-for-twin``) or a launch
        file waits for this message, not for a subscriber, so a first start loses nothing."""
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.pub_ready = self.create_publisher(String, "~/ready", latched)
        self.pub_ready.publish(String(data=description))

    # -- inputs -----------------------------------------------------------------------------
    def _on_speed(self, msg: Float64) -> None:
        self._receive(self.p["speed_topic"], msg, [(SPEED, msg.data * self.speed_scale)], None)

    def _on_torque(self, msg: Float64) -> None:
        self._receive(self.p["torque_topic"], msg, [(TORQUE, msg.data)], None)

    def _on_joint_state(self, msg: JointState) -> None:
        i = self.p["joint_index"]
        samples = []
        if i < len(msg.velocity):
            samples.append((SPEED, msg.velocity[i] * self.speed_scale))
        if i < len(msg.effort):
            samples.append((TORQUE, msg.effort[i]))
        stamp = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
        self._receive(self.p["joint_topic"], msg, samples, stamp if stamp > 0 else None)

    def _setup_measured(self, settings: TwinSettings, inputs: list) -> None:
        """Subscribe to the measured signal (reliable: a lost block of samples is a hole in a
        window) and publish the residuals."""
        msg_type = message_type(self.p["measured_type"], "measured_type")
        self.measured = MeasuredSource(
            field=self.p["measured_field"], period_field=self.p["measured_period_field"],
            sample_period=self.p["measured_sample_period"],
            scale=si_scale(settings.measured_output, self.p["measured_unit"], self.p["measured_gain"]))
        self.residual = build_tracker(settings, self.twin, self.p["measured_sample_period"])
        reliable = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
        self.create_subscription(msg_type, self.p["measured_topic"], self._on_measured, reliable)
        self.outputs["residual"] = self.create_publisher(
            VibrationResidual, "~/residual", QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE))
        self.outputs["indicators"] = self.create_publisher(
            ConditionIndicators, "~/indicators", QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE))

    def _on_measured(self, msg) -> None:
        with self.lock:
            ns = self.get_clock().now().nanoseconds
            try:
                block = self.measured.block(msg, ns * 1e-9)
            except (ValueError, IndexError, TypeError) as exc:
                self.get_logger().warn(f"measured signal on {self.p['measured_topic']}: {exc}", throttle_duration_sec=5.0)
                return
            self.timeline.feed(MEASURED, ns * 1e-9, block)
        if self.recorder.recording:
            self.recorder.write(self.p["measured_topic"], serialize_message(msg), ns)

    def _receive(self, topic: str, msg, samples, stamp) -> None:
        """Feed a message's speed and torque samples to the timeline at their receive time; the
        MCAP gets the same receive time, which is what makes a replay reproduce the node."""
        with self.lock:
            ns = self.get_clock().now().nanoseconds
            t = ns * 1e-9
            age = t - stamp if stamp is not None else None
            for kind, value in samples:
                self.timeline.feed(kind, t, value, age)
        if self.recorder.recording:
            self.recorder.write(topic, serialize_message(msg), ns)

    # -- the recording ----------------------------------------------------------------------
    def _recording_stopped(self, error: str) -> None:
        """A failing write (disk full, I/O error) stops the recording, never the twin or the callbacks."""
        self.get_logger().error(f"recording stopped: {error}; the twin goes on predicting")

    def _foxglove_log(self, level: int, text: str) -> None:
        """The Foxglove server's events (a viewer came or went; Python logging levels) in the node's log."""
        logger = self.get_logger()
        if level >= 40:
            logger.error(text)
        elif level >= 30:
            logger.warn(text)
        elif level >= 20:
            logger.info(text)
        else:
            logger.debug(text)

    def _release_locks(self) -> None:
        for lock in self.locks:
            lock.release()
        self.locks = []

    # -- the twin's thread ------------------------------------------------------------------
    def _run(self) -> None:
        skips = 0
        # the last block computed and not yet recorded: it is recorded as soon as no block is
        # due, or, when the next one is due already (the twin behind the clock), while that
        # one's ensemble members compute on the ensemble's thread (EnsembleTwin.run's meanwhile),
        # with the twin's counters as they were when it was computed (that thread moves them on)
        unrecorded = None
        while self.running and rclpy.ok():
            with self.lock:
                now = self.get_clock().now().nanoseconds * 1e-9
                plan = self.timeline.next_block(now)
                wait = None if plan else self.timeline.seconds_until_due(now)
            if plan is None:
                if unrecorded is not None:
                    self._record(*unrecorded)
                    unrecorded = None
                    continue
                time.sleep(min(max(wait, 0.0), 0.005) if wait is not None else 0.005)
                continue
            t0 = time.perf_counter()
            if self.timeline.counters.skips > skips:
                skips = self.timeline.counters.skips
                self.get_logger().warn(f"twin too far behind the clock: skipping ahead "
                                       f"({self.timeline.counters.skipped:.3f} s skipped in all)")
            earlier, unrecorded = unrecorded, None
            meanwhile = None if earlier is None else (lambda: self._record(*earlier))
            recorded = self.thread_times.record
            [(block, summary)] = self.twin.run([plan], meanwhile=meanwhile)
            if block.blown_up:
                self.get_logger().error("numerical blow-up detected: state reset to the static equilibrium")
            # the block before, recorded meanwhile, counts as recording, not as this block
            self.thread_times.add_block(time.perf_counter() - t0 - (self.thread_times.record - recorded))
            unrecorded = (plan, block, summary, self.twin.real_time_factor, self.twin.blowups)
        if unrecorded is not None and rclpy.ok():
            self._record(*unrecorded)

    def _record(self, plan, block, summary, real_time_factor: float, blowups: int) -> None:
        """A computed block's residual, and its messages to the topics, the bag and Rerun, with
        the twin's real-time factor and blow-up count when the block was computed."""
        t0 = time.perf_counter()
        residual = self.residual.add(plan, block, summary) if self.residual is not None else None
        self.recorder.record(plan, block, summary, residual, real_time_factor=real_time_factor,
                             overruns=self.timeline.counters.overruns, blowups=blowups)
        self.thread_times.record += time.perf_counter() - t0

    def _publish(self, publisher, topic: str, msg) -> None:
        data = serialize_message(msg)  # once, for the publisher and the recording
        publisher.publish(data)
        if self.recorder.recording or self.live:  # to the bag and the Foxglove clients
            self.recorder.write(topic, data, self.get_clock().now().nanoseconds)

    def _publish_diagnostics(self) -> None:
        timeline, gate, counters = self.timeline, self.timeline.gate, self.timeline.counters
        status = DiagnosticStatus(name="gear_vibration: twin", hardware_id=self.frame)
        healthy = timeline.state is TimelineState.RUNNING and not (self.twin.blowups or counters.overruns)
        status.level = DiagnosticStatus.OK if healthy else DiagnosticStatus.WARN
        status.message = timeline.state.value
        values = {
            "state": timeline.state.value,
            "simulated_time_s": f"{self.twin.simulated:.3f}",
            "overruns": str(counters.overruns),
            "skipped_s": f"{counters.skipped:.3f}",
            "clock_jumps": str(counters.clock_jumps),
            "gaps": str(counters.gaps),
            "restarts": str(counters.restarts),
            "blowups": str(self.twin.blowups),
            "accepted_inputs": str(gate.accepted),
            "rejected_inputs": str(gate.total_rejected),
            "stale_periods": str(counters.stale_periods),
            **{f"rejected_{k}": str(v) for k, v in gate.rejected.items()},
            "published_predictions": str(self.recorder.counts["prediction"]),
        }
        if self.twin.compute_time > 0:  # no figure before the first block was computed
            values["real_time_factor"] = f"{self.twin.real_time_factor:.2f}"
            values.update({k: f"{v:.3f}" for k, v in self.thread_times.per_block_ms(self.twin).items()})
        status.values = [KeyValue(key=k, value=v) for k, v in values.items()]
        statuses = [status, self._recording_status()]
        if self.residual is not None:
            statuses.append(self._residual_status())
        msg = DiagnosticArray(status=statuses)
        msg.header.stamp = self.get_clock().now().to_msg()
        self._publish(self.pub_diag, "/diagnostics", msg)

    def _residual_status(self) -> DiagnosticStatus:
        """The residual alarm's level (its rules and hysteresis live in twin/residual.py)."""
        r, alarm = self.residual.last, self.residual.alarm
        status = DiagnosticStatus(name="gear_vibration: residual", hardware_id=self.frame)
        level, status.message = self.residual.status(self.p["measured_topic"])
        status.level = bytes([level])
        values = {"output": self.residual.output, "windows": str(self.residual.windows),
                  "raised": str(alarm.raised), "windows_without_measured_data": str(self.residual.silent),
                  "residual_alarm": self.residual.alarm_mode}
        if r is not None:
            values.update(valid=str(r.valid), residual=f"{r.residual:.4f}", mesh_residual=f"{r.mesh_residual:.4f}",
                          sideband_residual=f"{r.sideband_residual:.4f}", coherence=f"{r.coherence_mean:.3f}")
            if r.band_members:  # the band alarm's figures: VibrationResidual has no fields for them
                values.update(band_exceedance=f"{r.exceedance:.4f}", band_mesh_exceedance=f"{r.mesh_exceedance:.4f}",
                              band_sideband_exceedance=f"{r.sideband_exceedance:.4f}",
                              band_orders_outside=str(r.orders_outside),
                              band_orders=str(len(r.orders)), band_members=str(r.band_members))
        for gear, w in sorted(self.residual.indicators.last.items()):  # docs/monitoring.md
            values.update({f"gear{gear}_{k}": f"{v:.4g}" for k, v in w.as_dict().items()})
        status.values = [KeyValue(key=k, value=v) for k, v in values.items()]
        return status

    def _recording_status(self) -> DiagnosticStatus:
        """The MCAP recording's own status: OK while it records, ERROR with the reason once it failed."""
        status = DiagnosticStatus(name="gear_vibration: recording", hardware_id=self.frame)
        path = self.p["mcap_path"]
        bag = self.recorder.bag
        error = self.recorder.error or self.closing_error
        if error:
            status.level, status.message = DiagnosticStatus.ERROR, f"recording stopped: {error}"
        elif path:
            status.level, status.message = DiagnosticStatus.OK, "recording"
        else:
            status.level, status.message = DiagnosticStatus.OK, "not recording (mcap_path empty)"
        values = {"mcap_path": path, "recording": str(bag is not None).lower(), "error": error or ""}
        if bag is not None:
            values["messages"] = str(sum(bag.counts.values()))
        status.values = [KeyValue(key=k, value=v) for k, v in values.items()]
        return status

    def close(self) -> None:
        """Stop the twin's thread and close the files (MCAP footer, Rerun flush)."""
        self.running = False
        if self.thread.is_alive():
            self.thread.join(timeout=5.0)
        try:
            self.recorder.close()
        except OSError as exc:  # the .rrd's error names its file, the MCAP writer's none
            self.closing_error = f"{exc.strerror or exc} closing {exc.filename or self.p['mcap_path']}"
            self.get_logger().error(f"recording not finalized: {self.closing_error}")
        self._release_locks()
        published = self.recorder.counts
        self.get_logger().info(
            f"closed: published prediction={published['prediction']} summary={published['summary']}; "
            f"{self.timeline.gate.total_rejected} inputs rejected, {self.timeline.counters.overruns} overruns, "
            f"{self.twin.blowups} blow-ups")


def _with_default_params(args: list[str]) -> list[str]:
    """Add ``--params-file config/node.yaml`` unless the caller gave one."""
    if "--params-file" in args or not DEFAULT_PARAMS.exists():
        return args
    if "--ros-args" in args:
        i = args.index("--ros-args") + 1
        return args[:i] + ["--params-file", str(DEFAULT_PARAMS)] + args[i:]
    return args + ["--ros-args", "--params-file", str(DEFAULT_PARAMS)]


def _print_usage() -> None:
    """``--help``: the node's parameters with their defaults (config/node.yaml), not a node start."""
    from ..twin.settings import SETTINGS, node_parameters

    defaults = node_parameters()
    print("usage: gear-vibration node [--ros-args -p NAME:=VALUE ... | --params-file FILE]\n\n"
          "The ROS 2 digital twin node (docs/node.md). Parameters (docs/parameters.md), with their defaults "
          "from config/node.yaml:")
    for name, setting in SETTINGS.items():
        unit = f" {setting.unit}" if setting.unit else ""
        print(f"  {name} = {defaults[name]!r}{unit}: {setting.description}")


def main(argv=None) -> int:
    argv = list(sys.argv if argv is None else argv)
    own = argv[1:argv.index("--ros-args")] if "--ros-args" in argv else argv[1:]
    if "-h" in own or "--help" in own:  # else rclpy ignores it and the node starts, for good
        _print_usage()
        return 0
    args = _with_default_params(argv)
    # The twin's thread runs the kernel with the GIL released; let it take the GIL back
    # quickly from the executor's callbacks instead of waiting out the 5 ms default.
    sys.setswitchinterval(2e-4)
    try:
        rclpy.init(args=args)
    except _rclpy.RCLError as exc:
        # a --ros-args rule rcl cannot parse (a missing params file, `-p name` without a value)
        if "Couldn't parse" not in str(exc):
            raise
        reason = str(exc).removeprefix("failed to initialize rcl: ").split(", at /")[0]
        print(f"gear_vibration node: refusing to start: {reason}", file=sys.stderr, flush=True)
        return 2
    # Ctrl-C and SIGTERM end the spin loop; the files are then closed in order.
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        node = TwinNode()
    except (UserError, rclpy.exceptions.InvalidParameterValueException,
            rclpy.exceptions.ParameterException) as exc:
        print(f"gear_vibration node: refusing to start: {' '.join(str(exc).split())}", file=sys.stderr, flush=True)
        rclpy.try_shutdown()
        return 2
    # rclpy's events executor dispatches the callbacks from C++: at 400 inputs/s it holds the
    # GIL far less than SingleThreadedExecutor, which rebuilds its wait set in Python for every
    # callback (node CPU 22 % of a core instead of 34 %, benchmarks/bench_node.py), and the
    # twin's thread waits less for the GIL when its kernel returns.
    executor = EventsExecutor()
    executor.add_node(node)
    try:
        while rclpy.ok() and not stop.is_set():
            executor.spin_once(timeout_sec=0.1)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.close()
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
