"""ROS 2 node: the gear pair's digital twin, fed by measured shaft speed and input torque.

A thin adapter: topics and parameters in, :class:`~gear_vibration.twin.twin.OnlineTwin` in the
middle, prediction blocks, summaries, /diagnostics, MCAP and Rerun out. The twin runs on its
own thread in fixed blocks against the node's clock (ROS time: /clock with use_sim_time).

Run: ``gear-vibration node [--ros-args -p name:=value ...]``; parameters default from
``config/node.yaml``.
"""

from __future__ import annotations

import math
from collections import deque
import signal
import sys
import threading
import time
from pathlib import Path

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from rclpy.serialization import serialize_message
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64

from gear_vibration_msgs.msg import MeshPredictionBlock, VibrationSummary

from ..config import ConfigError, load_config
from ..io.bag import QOS_BEST_EFFORT, QOS_RELIABLE, Rosbag2McapWriter
from ..model.gear_pair import GearPair
from ..twin.twin import InputGate, OnlineTwin
from .messages import PREDICTION_TYPE, SUMMARY_TYPE, block_message, summary_message

RPM = math.pi / 30.0
DEFAULT_PARAMS = Path(__file__).resolve().parents[2] / "config" / "node.yaml"

# name: (default, description, (min, max) or None)
PARAMETERS = {
    "config_file": ("", "gear pair YAML; empty: the package's config/gear_pair.yaml", None),
    "relief": ("none", "relief design defined in the gear pair config", None),
    "input_type": ("float64", "float64: std_msgs/Float64 on speed_topic and torque_topic; "
                   "joint_state: sensor_msgs/JointState velocity/effort on joint_topic", None),
    "speed_topic": ("/rig/speed", "gear 1 speed topic (std_msgs/Float64)", None),
    "torque_topic": ("/rig/torque", "input torque topic (std_msgs/Float64), N m", None),
    "joint_topic": ("/joint_states", "sensor_msgs/JointState topic (input_type joint_state)", None),
    "joint_index": (0, "index of gear 1's shaft in the JointState arrays", (0, 1000)),
    "speed_unit": ("rpm", "unit of the speed values: rpm or rad/s", None),
    "max_speed": (6000.0, "speeds above this are rejected, r/min", (1.0, 30000.0)),
    "max_torque": (10000.0, "torques above this are rejected, N m", (1.0, 1.0e6)),
    "stale_after": (0.5, "stamped inputs older than this are rejected; silence longer than this is reported, s",
                    (0.01, 60.0)),
    "block_rate": (40.0, "prediction blocks per second of node time, Hz", (5.0, 200.0)),
    "output_rate": (10000.0, "samples per second in the published arrays, Hz", (100.0, 200000.0)),
    "summary_rate": (2.0, "summaries per second, Hz", (0.1, 50.0)),
    "summary_window": (0.5, "simulated time summarised, s", (0.05, 60.0)),
    "mesh_orders": (5, "mesh orders whose amplitudes the summary carries", (1, 50)),
    "max_lag": (0.5, "when the twin falls this far behind the clock it skips ahead, s", (0.05, 60.0)),
    "mcap_path": ("", "rosbag2 output for inputs and predictions: a path ending in .mcap is one MCAP file, "
                  "any other a new bag folder (metadata.yaml + <name>_0.mcap); empty: none", None),
    "rrd_path": ("", "Rerun recording file (.rrd); empty: none (rerun_connect may be set as well)", None),
    "rerun_connect": ("", "gRPC URL of a running Rerun viewer, e.g. rerun+http://127.0.0.1:9876/proxy", None),
    "inject_blowup_after": (0.0, "fault injection for tests: poison the state once after this much "
                            "simulated time, s (0: never)", (0.0, 1.0e6)),
}


def _descriptor(name: str, description: str, limits) -> ParameterDescriptor:
    d = ParameterDescriptor(name=name, description=description)
    if limits is not None:
        lo, hi = limits
        if isinstance(lo, int) and isinstance(hi, int):
            d.integer_range = [IntegerRange(from_value=lo, to_value=hi, step=1)]
        else:
            d.floating_point_range = [FloatingPointRange(from_value=float(lo), to_value=float(hi), step=0.0)]
    return d


class TwinNode(Node):
    """Subscribes to speed and torque, publishes predictions, summaries and diagnostics."""

    def __init__(self):
        super().__init__("gear_vibration")
        self.p = {}
        for name, (default, description, limits) in PARAMETERS.items():
            self.declare_parameter(name, default, _descriptor(name, description, limits))
            self.p[name] = self.get_parameter(name).value
        if self.p["input_type"] not in ("float64", "joint_state"):
            raise ValueError(f"parameter input_type = {self.p['input_type']!r}: allowed float64 or joint_state")
        if self.p["speed_unit"] not in ("rpm", "rad/s"):
            raise ValueError(f"parameter speed_unit = {self.p['speed_unit']!r}: allowed rpm or rad/s")
        cfg = load_config(self.p["config_file"] or None)
        self.pair = GearPair.from_config(cfg, self.p["relief"])
        self.twin = OnlineTwin(self.pair, 1.0 / self.p["block_rate"], self.p["output_rate"],
                               self.p["summary_window"], self.p["mesh_orders"])
        self.gate = InputGate(self.p["max_speed"] * RPM, self.p["max_torque"], stale_after=self.p["stale_after"])
        self.speed_scale = RPM if self.p["speed_unit"] == "rpm" else 1.0
        self.frame = f"{self.pair.geometry.z1}x{self.pair.geometry.z2}/{self.pair.relief_name}"

        self.lock = threading.Lock()
        self.pending = deque()  # accepted inputs (receive time s, 0 speed / 1 torque, value)
        self.stale_periods = 0
        self.overruns = 0
        self.skipped = 0.0
        self.published = {"prediction": 0, "summary": 0}
        self.state = "waiting for input"

        self.bag = Rosbag2McapWriter(Path(self.p["mcap_path"])) if self.p["mcap_path"] else None
        self.rerun = None
        if self.p["rrd_path"] or self.p["rerun_connect"]:
            from ..io.rerun_log import RerunLog

            self.rerun = RerunLog("gear_vibration", self.p["rrd_path"] or None, self.p["rerun_connect"] or None,
                                  pair=self.pair, n_orders=self.p["mesh_orders"])

        reliable = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
        self.pub_block = self.create_publisher(MeshPredictionBlock, "~/prediction", reliable)
        self.pub_summary = self.create_publisher(VibrationSummary, "~/summary", reliable)
        self.pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self.topics = {
            "prediction": self.pub_block.topic_name,
            "summary": self.pub_summary.topic_name,
        }
        if self.bag:
            self.bag.add_topic(self.topics["prediction"], PREDICTION_TYPE, QOS_RELIABLE)
            self.bag.add_topic(self.topics["summary"], SUMMARY_TYPE, QOS_RELIABLE)
            self.bag.add_topic("/diagnostics", "diagnostic_msgs/msg/DiagnosticArray", QOS_RELIABLE)

        if self.p["input_type"] == "float64":
            self.create_subscription(Float64, self.p["speed_topic"], self._on_speed, qos_profile_sensor_data)
            self.create_subscription(Float64, self.p["torque_topic"], self._on_torque, qos_profile_sensor_data)
            inputs = [(self.p["speed_topic"], "std_msgs/msg/Float64"), (self.p["torque_topic"], "std_msgs/msg/Float64")]
        else:
            self.create_subscription(JointState, self.p["joint_topic"], self._on_joint_state, qos_profile_sensor_data)
            inputs = [(self.p["joint_topic"], "sensor_msgs/msg/JointState")]
        if self.bag:
            for topic, type_name in inputs:
                self.bag.add_topic(topic, type_name, QOS_BEST_EFFORT)

        self.create_timer(1.0, self._publish_diagnostics)
        self.running = True
        self.thread = threading.Thread(target=self._run, name="gear_vibration_twin", daemon=True)
        self.thread.start()
        self.get_logger().info(
            f"twin of {self.frame}: dt {self.pair.dt * 1e6:.3f} us, blocks of {self.twin.block_duration * 1e3:.2f} ms, "
            f"{1 / self.twin.sample_period:.0f} samples/s; inputs {[t for t, _ in inputs]}")

    # -- inputs -----------------------------------------------------------------------------
    def _now(self) -> float:
        return self.get_clock().now().nanoseconds * 1e-9

    def _on_speed(self, msg: Float64) -> None:
        value = msg.data * self.speed_scale if math.isfinite(msg.data) else msg.data
        self._receive(self.p["speed_topic"], msg, [(0, value)], None)

    def _on_torque(self, msg: Float64) -> None:
        self._receive(self.p["torque_topic"], msg, [(1, msg.data)], None)

    def _on_joint_state(self, msg: JointState) -> None:
        i = self.p["joint_index"]
        samples = []
        if i < len(msg.velocity):
            v = msg.velocity[i]
            samples.append((0, v * self.speed_scale if math.isfinite(v) else v))
        if i < len(msg.effort):
            samples.append((1, msg.effort[i]))
        stamp = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
        self._receive(self.p["joint_topic"], msg, samples, stamp if stamp > 0 else None)

    def _receive(self, topic: str, msg, samples, stamp) -> None:
        """Gate speed (kind 0) and torque (kind 1) samples of a message and queue the good ones.

        The receive time is read and the samples queued under the lock the twin's thread
        takes them by, so a block gets exactly the inputs received up to its end; the MCAP
        gets the same receive time, which is what makes a replay reproduce the node.
        """
        with self.lock:
            ns = self.get_clock().now().nanoseconds
            t = ns * 1e-9
            age = t - stamp if stamp is not None else None
            for kind, value in samples:
                ok = self.gate.speed(value, age) if kind == 0 else self.gate.torque(value, age)
                if ok:
                    self.pending.append((t, kind, value))
        if self.bag:
            self.bag.write(topic, serialize_message(msg), ns)

    def _take_inputs(self, current: list, until: float | None, both: bool = False):
        """Apply accepted inputs received up to ``until`` (s) to current = [speed, torque, t_last].

        With ``both``, stop at the sample that makes speed and torque known (the twin starts
        there). The replay takes the recorded inputs by the same rule, so it reproduces the
        node's blocks.
        """
        with self.lock:
            while self.pending and (until is None or self.pending[0][0] <= until):
                t, kind, value = self.pending.popleft()
                current[kind] = value
                current[2] = t
                if both and current[0] is not None and current[1] is not None:
                    break

    # -- the twin's thread ------------------------------------------------------------------
    def _run(self) -> None:
        twin = self.twin
        block = twin.block_duration
        start = None  # node time of the twin's t = 0
        next_summary = 0.0
        injected = False
        stale = False
        current = [None, None, None]  # speed (rad/s), torque (N m), receive time of the last (s)
        while self.running and rclpy.ok():
            now = self._now()
            if start is None:
                self._take_inputs(current, None, both=True)
                if current[0] is None or current[1] is None:
                    time.sleep(0.005)
                    continue
                start = current[2] - twin.time
                twin.start(current[0], current[1])
                self.state = "running"
            last = current[2]
            is_stale = now - last > self.p["stale_after"]
            if is_stale and not stale:
                self.stale_periods += 1
            stale = is_stale
            self.state = "input stale: holding the last values" if stale else "running"
            target = start + twin.time + block  # node time at which this block ends
            if now < target:
                if now < start + twin.time - 1.0:  # the clock went back (a bag replayed again)
                    start = now - twin.time
                time.sleep(min(target - now, 0.005))
                continue
            lag = now - target
            if lag > self.p["max_lag"]:
                skip = math.floor(lag / block) * block
                start += skip  # drop simulated time rather than fall further behind
                self.skipped += skip
                self.get_logger().warn(f"twin {lag:.3f} s behind the clock: skipping {skip:.3f} s")
            elif lag > block:
                self.overruns += 1
            if self.p["inject_blowup_after"] > 0 and not injected and twin.time >= self.p["inject_blowup_after"]:
                twin.inject_blowup()
                injected = True
            self._take_inputs(current, target)
            speed, torque = current[0], current[1]
            result = twin.advance(speed, torque)
            if result.blown_up:
                self.get_logger().error("numerical blow-up detected: state reset to the static equilibrium")
            self._publish_block(result, start)
            if self.rerun:
                self.rerun.log_block(result, int(round(start * 1e9)))
            if twin.time >= next_summary:
                self._publish_summary(start)
                next_summary = twin.time + 1.0 / self.p["summary_rate"]

    def _publish(self, publisher, topic: str, msg) -> None:
        publisher.publish(msg)
        if self.bag:
            self.bag.write(topic, serialize_message(msg), self.get_clock().now().nanoseconds)

    def _publish_block(self, b, start: float) -> None:
        self._publish(self.pub_block, self.topics["prediction"], block_message(b, start, self.frame))
        self.published["prediction"] += 1

    def _publish_summary(self, start: float) -> None:
        s = self.twin.summary()
        if not s:
            return
        msg = summary_message(s, start + self.twin.time, self.frame, real_time_factor=self.twin.real_time_factor,
                              overruns=self.overruns, rejected=self.gate.total_rejected, blowups=self.twin.blowups)
        self._publish(self.pub_summary, self.topics["summary"], msg)
        self.published["summary"] += 1
        if self.rerun:
            self.rerun.log_summary(s, int(round((start + self.twin.time) * 1e9)))

    def _publish_diagnostics(self) -> None:
        status = DiagnosticStatus(name="gear_vibration: twin", hardware_id=self.frame)
        if self.twin.blowups or self.overruns:
            status.level = DiagnosticStatus.WARN
        else:
            status.level = DiagnosticStatus.OK
        if self.state.startswith("input stale") or self.state.startswith("waiting"):
            status.level = DiagnosticStatus.WARN
        status.message = self.state
        values = {
            "state": self.state,
            "real_time_factor": f"{min(self.twin.real_time_factor, 1e9):.2f}",
            "simulated_time_s": f"{self.twin.time:.3f}",
            "overruns": str(self.overruns),
            "skipped_s": f"{self.skipped:.3f}",
            "blowups": str(self.twin.blowups),
            "accepted_inputs": str(self.gate.accepted),
            "rejected_inputs": str(self.gate.total_rejected),
            "stale_periods": str(self.stale_periods),
            **{f"rejected_{k}": str(v) for k, v in self.gate.rejected.items()},
            "published_predictions": str(self.published["prediction"]),
        }
        status.values = [KeyValue(key=k, value=v) for k, v in values.items()]
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = self.get_clock().now().to_msg()
        self._publish(self.pub_diag, "/diagnostics", msg)

    def close(self) -> None:
        """Stop the twin's thread and close the files (MCAP footer, Rerun flush)."""
        self.running = False
        if self.thread.is_alive():
            self.thread.join(timeout=5.0)
        if self.bag:
            self.bag.close()
        if self.rerun:
            self.rerun.close()
        self.get_logger().info(
            f"closed: {self.published['prediction']} prediction blocks, {self.published['summary']} summaries, "
            f"{self.gate.total_rejected} inputs rejected, {self.overruns} overruns, {self.twin.blowups} blow-ups")
        print(f"published prediction={self.published['prediction']} summary={self.published['summary']} "
              f"rejected={self.gate.total_rejected}", flush=True)


def _with_default_params(args: list[str]) -> list[str]:
    """Add ``--params-file config/node.yaml`` unless the caller gave one."""
    if "--params-file" in args or not DEFAULT_PARAMS.exists():
        return args
    if "--ros-args" in args:
        i = args.index("--ros-args") + 1
        return args[:i] + ["--params-file", str(DEFAULT_PARAMS)] + args[i:]
    return args + ["--ros-args", "--params-file", str(DEFAULT_PARAMS)]


def main(argv=None) -> int:
    args = _with_default_params(list(sys.argv if argv is None else argv))
    # The twin's thread runs the kernel with the GIL released; let it take the GIL back
    # quickly from the executor's callbacks instead of waiting out the 5 ms default.
    sys.setswitchinterval(2e-4)
    rclpy.init(args=args)
    # Ctrl-C and SIGTERM end the spin loop; the files are then closed in order.
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        node = TwinNode()
    except (ConfigError, ValueError, rclpy.exceptions.InvalidParameterValueException,
            rclpy.exceptions.ParameterException) as exc:
        print(f"gear_vibration node: refusing to start: {exc}", file=sys.stderr)
        rclpy.try_shutdown()
        return 2
    executor = SingleThreadedExecutor()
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
