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
