"""A simulated test rig: publishes gear 1 speed (r/min) and input torque (N m) like telemetry.

Profiles: ``runup`` ramps the speed from ``--start`` to ``--speed`` r/min over ``--ramp`` s
at constant torque, then holds; ``constant`` holds both. Values are std_msgs/Float64 on
/rig/speed and /rig/torque (sensor-data QoS), or sensor_msgs/JointState with ``--joint-state``.

Run: ``gear-vibration rig --profile runup --speed 5000 --torque 2500 --ramp 30 --duration 35``.
"""

from __future__ import annotations

import math
import signal
import sys
import time

import numpy as np

from ..arguments import Parser, number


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
    p.add_argument("--seed", type=number(0, 2**32 - 1, integer=True), default=1)
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    import rclpy
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64

    rclpy.init()
    node = rclpy.create_node("gear_vibration_rig")
    rng = np.random.default_rng(args.seed)
    if args.joint_state:
        pub = node.create_publisher(JointState, "/joint_states", qos_profile_sensor_data)
    else:
        pub_speed = node.create_publisher(Float64, "/rig/speed", qos_profile_sensor_data)
        pub_torque = node.create_publisher(Float64, "/rig/torque", qos_profile_sensor_data)
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    t0 = time.monotonic()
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
            k += 1
            time.sleep(max(0.0, t0 + k * period - time.monotonic()))
    except KeyboardInterrupt:
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    print(f"rig: published {k} samples per topic", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
