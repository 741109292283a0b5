"""The measured vibration signal from any message: samples by field path.

Shared by the node (live messages) and the replay (messages decoded from the bag's own
schemas), so that both read the same samples with the same timing rule
(:func:`gear_vibration.twin.residual.measured_block`: the header stamp if the message has
one, else the receive time is the last sample's).
"""

from __future__ import annotations

from dataclasses import dataclass

from ..twin.residual import MeasuredBlock, measured_block
from .bag import BagError, field_object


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
