"""A simulated test rig: publishes gear 1 speed (r/min) and input torque (N m) like telemetry.

Profiles: ``runup`` ramps the speed from ``--start`` to ``--speed`` r/min over ``--ramp`` s
at constant torque, then holds; ``constant`` holds both. Values are std_msgs/Float64 on
/rig/speed and /rig/torque (sensor-data QoS), or sensor_msgs/JointState with ``--joint-state``.

Run: ``gear-vibration rig --profile runup --speed 5000 --torque 2500 --ramp 30 --duration 35``.

With ``--measured`` the rig also publishes what a sensor on the machine measures, on
/rig/measured (gear_vibration_msgs/SampledSignal, one block of samples per 25 ms, stamped with
its first sample's time): the sensor output of a "truth" gear pair (``--truth``, default
config/rig_truth.yaml: the twin's own pair) under the same speed and torque, with seeded
faults (``--fault-tooth 0:0.6`` from ``--fault-from`` to ``--fault-until`` s) and sensor noise
(``--measured-noise``, seeded). The truth is stepped on its own thread (the kernel releases
the GIL) so that speed and torque keep their rate.
"""

from __future__ import annotations

import gc
import math
import signal
import sys
import time

import numpy as np

from ..arguments import Parser, number
from ..errors import UserError

READY_TOPIC = "/gear_vibration/ready"  # the twin node's latched readiness announcement


def profile_value(profile: str, t: float, start: float, speed: float, ramp: float) -> float:
    """Speed (r/min) at time t (s) of the profile."""
    if profile == "constant" or ramp <= 0:
        return speed
    return start + (speed - start) * min(max(t / ramp, 0.0), 1.0)


def build_parser() -> Parser:
    p = Parser(prog="gear-vibration rig", description=__doc__.splitlines()[0])
    p.add_argument("--profile", choices=["runup", "constant"], default="runup")
    p.add_argument("--start", type=number(0.0, 30000.0, unit="r/min"), default=0.0, help="speed at t = 0, r/min (runup)")
    p.add_argument("--speed", type=number(0.0, 30000.0, unit="r/min"), default=5000.0,
                   help="final or constant speed, r/min")
    p.add_argument("--torque", type=number(-1e6, 1e6, unit="N m"), default=2500.0, help="input torque, N m")
    p.add_argument("--ramp", type=number(0.0, 86400.0, unit="s"), default=30.0, help="ramp duration, s (runup)")
    p.add_argument("--duration", type=number(0.0, 86400.0, unit="s", low_open=True), default=35.0,
                   help="publishing time, s")
    p.add_argument("--rate", type=number(0.1, 10000.0, unit="Hz"), default=200.0,
                   help="messages per second per topic, Hz")
    p.add_argument("--noise", type=number(0.0, 1.0), default=0.0, help="relative Gaussian noise on both signals")
    p.add_argument("--joint-state", action="store_true", help="publish sensor_msgs/JointState on /joint_states")
    p.add_argument("--wait-for-twin", type=number(0.0, 3600.0, unit="s"), default=300.0,
                   help="s to wait for the twin to announce on READY_TOPIC that it takes inputs, and to "
                        "subscribe, before the profile starts: no sample is lost to a first start's "
                        "compilation or to DDS discovery (0: start at once)")
    p.add_argument("--ready-topic", default=READY_TOPIC, help="the twin's latched readiness topic")
    p.add_argument("--seed", type=number(0, 2**32 - 1, integer=True), default=None,
                   help="noise seed (default 1; for the truth sensor, default: the truth file's)")
    m = p.add_argument_group("measured signal (a truth pair and a sensor)")
    m.add_argument("--measured", action="store_true", help="also publish /rig/measured from the truth pair")
    m.add_argument("--truth", default=None, help="truth file (default config/rig_truth.yaml)")
    m.add_argument("--fault-tooth", action="append", default=[], metavar="TOOTH:FACTOR",
                   help="seed a tooth of gear 1 with this stiffness factor, e.g. 0:0.6 (40 %% softer)")
    m.add_argument("--fault-from", type=float, default=0.0, help="s: the seeded faults act from this time ...")
    m.add_argument("--fault-until", type=float, default=float("inf"), help="... until this time, s")
    m.add_argument("--measured-noise", type=number(0.0, 1.0), default=None,
                   help="relative sensor noise, 0 .. 1 (default: truth file)")
    m.add_argument("--measured-output", default=None, help="twin output measured (default: truth file)")
    m.add_argument("--truth-config", default=None, help="gear pair YAML of the truth (default: truth file's)")
    return p


def _truth_sensor(args):
    """The truth sensor the options ask for, or an error line."""
    from ..twin.settings import node_parameters
    from ..twin.truth import TruthSensor, TruthSpec

    faults = {}
    for spec in args.fault_tooth:
        tooth, _, factor = spec.partition(":")
        try:
            faults[int(tooth)] = float(factor)
        except ValueError:
            raise UserError(f"--fault-tooth {spec!r}: allowed TOOTH:FACTOR, e.g. 0:0.6") from None
    spec = TruthSpec.load(args.truth, noise=args.measured_noise, output=args.measured_output, seed=args.seed,
                          config_file=args.truth_config,
                          **({"tooth_stiffness": faults} if faults else {}))
    healthy, faulty = spec.pairs(node_parameters()["relief"])
    return TruthSensor(spec, healthy, faulty, 0.025)


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    # ROS arguments (``ros2 run gear_vibration rig ... --ros-args -r __ns:=/rig2``) go to rclpy
    ros_args = argv[argv.index("--ros-args"):] if "--ros-args" in argv else []
    args = build_parser().parse_args(argv[:len(argv) - len(ros_args)])
    import rclpy
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64

    truth = None
    if args.measured:
        from ..config import ConfigError

        try:
            truth = _truth_sensor(args)
        except (ConfigError, ValueError) as exc:
            print(f"gear-vibration rig: {exc}", file=sys.stderr)
            return 2
    rclpy.init(args=["gear_vibration_rig", *ros_args])
    node = rclpy.create_node("gear_vibration_rig")
    rng = np.random.default_rng(1 if args.seed is None else args.seed)
    if args.joint_state:
        pub = node.create_publisher(JointState, "/joint_states", qos_profile_sensor_data)
    else:
        pub_speed = node.create_publisher(Float64, "/rig/speed", qos_profile_sensor_data)
        pub_torque = node.create_publisher(Float64, "/rig/torque", qos_profile_sensor_data)
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    listened = pub if args.joint_state else pub_speed
    if args.wait_for_twin > 0 and not _wait_for_twin(node, listened, args, stop):
        node.destroy_node()
        rclpy.try_shutdown()
        if stop:
            return 0
        print(f"gear-vibration rig: no twin announced on {args.ready_topic} and subscribed within "
              f"{args.wait_for_twin:g} s (--wait-for-twin); nothing published", file=sys.stderr)
        return 1
    sensor = _SensorThread(node, truth, args) if truth else None
    # no pause of a full garbage collection over the start-up's objects in the publishing loop
    # (tens of ms: the twin would wait for its inputs)
    gc.collect()
    gc.freeze()
    t0 = time.monotonic()
    if sensor:
        sensor.start(t0, time.time())
    period = 1.0 / args.rate
    k = 0
    try:
        while not stop and rclpy.ok():
            t = time.monotonic() - t0
            if t > args.duration:
                break
            speed = profile_value(args.profile, t, args.start, args.speed, args.ramp)
            torque = args.torque
            if args.noise > 0:
                speed *= 1 + args.noise * rng.standard_normal()
                torque *= 1 + args.noise * rng.standard_normal()
            if args.joint_state:
                msg = JointState()
                msg.header.stamp = node.get_clock().now().to_msg()
                msg.name = ["gear1"]
                msg.position = [0.0]
                msg.velocity = [speed * math.pi / 30]
                msg.effort = [torque]
                pub.publish(msg)
            else:
                pub_speed.publish(Float64(data=float(speed)))
                pub_torque.publish(Float64(data=float(torque)))
            if k == 0:
                print(f"rig: first sample at {time.time():.6f} (epoch s)", flush=True)
            if sensor:
                sensor.due(t)
            k += 1
            time.sleep(max(0.0, t0 + k * period - time.monotonic()))
        # a period before the publishers go: best-effort samples still in flight when the
        # participant is destroyed are dropped, and the last one is as much data as the first
        time.sleep(period)
    except KeyboardInterrupt:
        pass
    finally:
        if sensor:
            sensor.stop()
        node.destroy_node()
        rclpy.try_shutdown()
    print(f"rig: published {k} samples per topic" + (f", {sensor.published} measured blocks" if sensor else ""),
          flush=True)
    return 0



def _wait_for_twin(node, listened, args, stop) -> bool:
    """Wait until the twin has announced that it takes inputs (its latched READY_TOPIC, sent
    once its kernel is compiled or loaded) and until it subscribes to this rig's publisher.

    A test rig starts its run-up only then: a first start's compilation (minutes on a busy
    machine) and DDS discovery cost no samples. True when both happened before the deadline."""
    import rclpy
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from std_msgs.msg import String

    announced = []
    latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
    node.create_subscription(String, args.ready_topic, announced.append, latched)
    deadline = time.monotonic() + args.wait_for_twin
    while not stop and time.monotonic() < deadline:
        rclpy.spin_once(node, timeout_sec=0.05)
        if announced and listened.get_subscription_count() > 0:
            print(f"rig: twin ready ({announced[-1].data})", flush=True)
            return True
    return False


class _SensorThread:
    """Steps the truth pair block by block as rig time passes and publishes each block of
    sensor samples once it is over (a sensor delivers what it has measured)."""

    def __init__(self, node, truth, args):
        import queue
        import threading

        from rclpy.qos import QoSProfile, ReliabilityPolicy

        from gear_vibration_msgs.msg import SampledSignal

        self.msg_type = SampledSignal
        self.pub = node.create_publisher(SampledSignal, "/rig/measured",
                                         QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))
        self.truth, self.args = truth, args
        self.jobs = queue.Queue()
        self.thread = threading.Thread(target=self._run, name="rig_truth", daemon=True)
        self.next_block = 0
        self.published = 0

    def start(self, t0_monotonic: float, t0_epoch: float) -> None:
        a = self.args
        self.t0_epoch = t0_epoch
        self.truth.start(profile_value(a.profile, 0.0, a.start, a.speed, a.ramp) * math.pi / 30, a.torque)
        self.thread.start()

    def due(self, t: float) -> None:
        """Rig time ``t`` (s): queue every truth block that has ended."""
        B = self.truth.block_duration
        while (self.next_block + 1) * B <= t:
            self.jobs.put(self.next_block)
            self.next_block += 1

    def _run(self) -> None:
        from ..ros.messages import stamp

        a, B = self.args, self.truth.block_duration
        while (j := self.jobs.get()) is not None:
            start, end = j * B, (j + 1) * B
            speed = profile_value(a.profile, end, a.start, a.speed, a.ramp) * math.pi / 30
            faulty = a.fault_from <= start < a.fault_until
            x = self.truth.block(speed, a.torque, faulty)
            msg = self.msg_type(sample_period=self.truth.sample_period, data=x.tolist())
            msg.header.stamp = stamp(self.t0_epoch + start + self.truth.sample_period)
            msg.header.frame_id = "truth/faulty" if faulty and self.truth.faulty is not self.truth.healthy else "truth"
            self.pub.publish(msg)
            self.published += 1

    def stop(self) -> None:
        self.jobs.put(None)
        self.thread.join(timeout=10.0)


if __name__ == "__main__":
    sys.exit(main())
