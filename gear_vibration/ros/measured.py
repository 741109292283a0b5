"""The measured signal's message type, by name: the class the node subscribes to.

Its samples are read by field path (gear_vibration.io.measured.MeasuredSource), from a live
message as from one the replay decoded from a bag.
"""

from __future__ import annotations

import importlib

from rclpy.exceptions import NoTypeSupportImportedException
from rclpy.type_support import check_is_valid_msg_type

from ..errors import UserError


def message_type(name: str, what: str = "message type"):
    """The message class of ``pkg/msg/Type`` (or ``pkg/Type``), imported by name; errors name
    it as ``what`` (e.g. the parameter that gave it)."""
    parts = name.split("/")
    if len(parts) == 2:
        parts = [parts[0], "msg", parts[1]]
    if len(parts) != 3 or not all(parts):
        raise UserError(f"{what} {name!r}: allowed the form pkg/msg/Type")
    try:
        found = getattr(importlib.import_module(f"{parts[0]}.{parts[1]}"), parts[2])
    except (ImportError, AttributeError):
        raise UserError(f"{what} {name!r}: not found (allowed: a message type whose package is built "
                        f"and sourced)") from None
    try:  # what rclpy checks when subscribing, refused here in one line
        check_is_valid_msg_type(found)
    except (AttributeError, RuntimeError, NoTypeSupportImportedException):
        raise UserError(f"{what} {name!r}: not a ROS 2 message type (allowed: pkg/msg/Type of a message, "
                        f"not a service or action)") from None
    return found
