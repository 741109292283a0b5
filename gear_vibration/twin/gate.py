"""The input gate: every measured value is accepted or rejected, and rejections are counted by reason."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

REJECT_REASONS = ("nan", "inf", "negative", "out_of_range", "stale")


@dataclass
class InputGate:
    """Accepts or rejects each measured value, counting the rejections by reason.

    Speeds are gear 1 speed (rad/s) in [0, max_speed]; torques input torque (N m) in
    [min_torque, max_torque]; a stamped value older than ``stale_after`` seconds is stale.
    """

    max_speed: float
    max_torque: float
    min_torque: float = 0.0
    stale_after: float = 0.5
    rejected: dict = field(default_factory=lambda: {r: 0 for r in REJECT_REASONS})
    accepted: int = 0

    def check(self, value: float, low: float, high: float, age: float | None = None) -> bool:
        reason = None
        if value is None or math.isnan(value):
            reason = "nan"
        elif math.isinf(value):
            reason = "inf"
        elif value < 0.0 and low >= 0.0:
            reason = "negative"
        elif value < low or value > high:
            reason = "out_of_range"
        elif age is not None and age > self.stale_after:
            reason = "stale"
        if reason:
            self.rejected[reason] += 1
            return False
        self.accepted += 1
        return True

    def speed(self, value: float, age: float | None = None) -> bool:
        return self.check(value, 0.0, self.max_speed, age)

    def torque(self, value: float, age: float | None = None) -> bool:
        return self.check(value, self.min_torque, self.max_torque, age)

    @property
    def total_rejected(self) -> int:
        return sum(self.rejected.values())
