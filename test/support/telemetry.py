"""Synthetic telemetry bags: what ``ros2 bag record`` of the simulated rig would hold.

Used by the replay benchmark and tests; written with the same rosbag2 MCAP writer and rclpy
serialization as the node, stamped on a chosen timeline.
"""

from __future__ import annotations

import math
from pathlib import Path

from rclpy.serialization import serialize_message
from std_msgs.msg import Float64, String

from gear_vibration.io.bag import QOS_BEST_EFFORT, QOS_RELIABLE, Rosbag2McapWriter


def write_rig_bag(path, speed_rpm, torque_nm, duration: float, rate: float = 200.0, start_ns: int = 1_700_000_000 * 10**9,
                  chatter: bool = True, chunk_size: int = 256 * 1024) -> Path:
    """A bag with /rig/speed (r/min) and /rig/torque (N m) as Float64 at ``rate`` Hz.

    ``speed_rpm`` and ``torque_nm`` are functions of time (s). With ``chatter``, unrelated
    topics ride along (/chatter strings and /rig/temperature), as in a real recording.
    ``chunk_size``: bytes per MCAP chunk (small: many chunks).
    """
    bag = Rosbag2McapWriter(Path(path), chunk_size=chunk_size)
    bag.add_topic("/rig/speed", "std_msgs/msg/Float64", QOS_BEST_EFFORT)
    bag.add_topic("/rig/torque", "std_msgs/msg/Float64", QOS_BEST_EFFORT)
    if chatter:
        bag.add_topic("/chatter", "std_msgs/msg/String", QOS_RELIABLE)
        bag.add_topic("/rig/temperature", "std_msgs/msg/Float64", QOS_BEST_EFFORT)
    n = int(round(duration * rate))
    for k in range(n):
        t = k / rate
        ns = start_ns + int(round(t * 1e9))
        bag.write("/rig/speed", serialize_message(Float64(data=float(speed_rpm(t)))), ns)
        bag.write("/rig/torque", serialize_message(Float64(data=float(torque_nm(t)))), ns + 1000)
        if chatter and k % 20 == 0:
            bag.write("/chatter", serialize_message(String(data=f"hello {k}")), ns + 2000)
            bag.write("/rig/temperature", serialize_message(Float64(data=40.0 + 5 * math.sin(t))), ns + 3000)
    bag.close()
    return Path(path)


def write_measured_rig_bag(path, sensor, speed_rpm, torque_nm, duration: float, rate: float = 200.0,
                           start_ns: int = 1_700_000_000 * 10**9) -> Path:
    """What ``ros2 bag record`` of ``gear-vibration rig --measured`` holds, written offline:
    /rig/speed (r/min) and /rig/torque (N m) at ``rate`` Hz, and /rig/measured, the truth
    sensor's (twin/truth.py TruthSensor) blocks as SampledSignal, stamped with their first
    sample's time and logged when the block is over, as the rig publishes them.

    The truth steps block by block to the profile's values at each block's end (the rig's
    first-order hold); ``speed_rpm`` and ``torque_nm`` are functions of time (s).
    """
    from builtin_interfaces.msg import Time
    from gear_vibration_msgs.msg import SampledSignal

    from gear_vibration.units import RPM

    bag = Rosbag2McapWriter(Path(path))
    bag.add_topic("/rig/speed", "std_msgs/msg/Float64", QOS_BEST_EFFORT)
    bag.add_topic("/rig/torque", "std_msgs/msg/Float64", QOS_BEST_EFFORT)
    bag.add_topic("/rig/measured", "gear_vibration_msgs/msg/SampledSignal", QOS_BEST_EFFORT)
    block, period = sensor.block_duration, sensor.sample_period
    sensor.start(speed_rpm(0.0) * RPM, torque_nm(0.0))
    k = 0
    for b in range(int(duration / block)):
        t0, t1 = b * block, (b + 1) * block
        while k / rate < t1:
            ns = start_ns + int(round(k / rate * 1e9))
            bag.write("/rig/speed", serialize_message(Float64(data=float(speed_rpm(k / rate)))), ns)
            bag.write("/rig/torque", serialize_message(Float64(data=float(torque_nm(k / rate)))), ns + 1000)
            k += 1
        x = sensor.block(speed_rpm(t1) * RPM, torque_nm(t1))
        first = start_ns + int(round((t0 + period) * 1e9))
        msg = SampledSignal(sample_period=period, data=x.tolist())
        msg.header.stamp = Time(sec=first // 10**9, nanosec=first % 10**9)
        msg.header.frame_id = "truth"
        bag.write("/rig/measured", serialize_message(msg), start_ns + int(round(t1 * 1e9)) + 2000)
    bag.close()
    return Path(path)
