"""The measured vibration signal from any message: type by name, samples by field path.

Shared by the node (live messages) and the replay (messages decoded from the bag's own
schemas), so that both read the same samples with the same timing rule
(:func:`gear_vibration.twin.residual.measured_block`: the header stamp if the message has
one, else the receive time is the last sample's).
"""

from __future__ import annotations

import importlib
import re
from dataclasses import dataclass

from ..errors import UserError
from ..io.bag import BagError, field_object
from ..twin.residual import MeasuredBlock, measured_block

_PART = re.compile(r"([A-Za-z_][A-Za-z0-9_]*)((?:\[\d+\])*)")


def message_type(name: str, what: str = "message type"):
    """The message class of ``pkg/msg/Type`` (or ``pkg/Type``), imported by name; errors name
    it as ``what`` (e.g. the parameter that gave it)."""
    parts = name.split("/")
    if len(parts) == 2:
        parts = [parts[0], "msg", parts[1]]
    if len(parts) != 3 or not all(parts):
        raise UserError(f"{what} {name!r}: allowed the form pkg/msg/Type")
    try:
        return getattr(importlib.import_module(f"{parts[0]}.{parts[1]}"), parts[2])
    except (ImportError, AttributeError):
        raise UserError(f"{what} {name!r}: not found (allowed: a message type whose package is built "
                         f"and sourced)") from None


def _stamp(msg) -> float | None:
    header = getattr(msg, "header", None)
    stamp = getattr(header, "stamp", None)
    if stamp is None:
        return None
    t = stamp.sec + stamp.nanosec * 1e-9
    return t if t > 0 else None


@dataclass(frozen=True)
class MeasuredSource:
    """Where a message holds the samples: ``field`` (a number or an array), the sample period
    from ``period_field`` or, without one, ``sample_period`` (s); ``scale`` to SI."""

    field: str = "data"
    period_field: str = ""
    sample_period: float = 0.0
    scale: float = 1.0

    def block(self, msg, receive_time: float) -> MeasuredBlock:
        """The samples of ``msg`` received at ``receive_time`` (s, clock)."""
        values = field_object(msg, self.field)
        if isinstance(values, bool) or not (isinstance(values, (int, float)) or hasattr(values, "__len__")):
            raise BagError(f"field {self.field!r} is {type(values).__name__}, not a number or an array")
        if isinstance(values, (int, float)):
            values = [float(values)]
        period = float(field_object(msg, self.period_field)) if self.period_field else self.sample_period
        return measured_block(values, receive_time, period, _stamp(msg), self.scale)
