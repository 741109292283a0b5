"""What a replay counted: inputs read and refused, recording defects, blocks written, and the
mesh force they hold (one row of a fleet table)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


# Blocks a segment computes past its end, not written, to check the next segment's cold start
# against (fleet.replay_segments): a nonlinear pair can have two stable responses at one speed
# (contact loss), and a cold start may settle on the other one, whatever the warm-up.
CHECK_BLOCKS = 4


@dataclass
class ReplayReport:
    blocks: int = 0
    summaries: int = 0
    simulated: float = 0.0
    wall: float = 0.0
    inputs: dict = field(default_factory=lambda: {"speed": 0, "torque": 0})
    out_of_order: int = 0
    duplicates: int = 0
    gaps: int = 0
    restarts: int = 0
    rejected: dict = field(default_factory=dict)
    blowups: int = 0
    missing_field: int = 0
    hold_limits: int = 0
    residuals: int = 0
    input_warning: str | None = None
    output: str = ""
    mean_force: float = 0.0       # N: mean mesh force over all blocks written
    max_p2p_force: float = 0.0    # N: the largest peak-to-peak mesh force of a block
    # a segment's first blocks written: block end (s) -> (mean, peak-to-peak) mesh force (N)
    first_blocks: dict = field(default_factory=dict)
    indicators: object = None     # analysis.indicators.RunIndicators of the measured signal, if any
    ensemble: str = ""            # an ensemble twin's members and kernel (EnsembleTwin.describe); "": none

    def add_block(self, block, end: float) -> None:
        n = self.blocks  # this block already counted
        mean, p2p = float(block.force.mean()), float(np.ptp(block.force))
        self.mean_force += (mean - self.mean_force) / max(n, 1)
        self.max_p2p_force = max(self.max_p2p_force, p2p)
        if len(self.first_blocks) < CHECK_BLOCKS:
            self.first_blocks[end] = (mean, p2p)

    def as_row(self) -> dict:
        """One line of a fleet table: what was replayed, how fast, what it found."""
        return {"output": self.output, "blocks": self.blocks, "simulated_s": round(self.simulated, 6),
                "wall_s": round(self.wall, 3), "speed_samples": self.inputs["speed"],
                "torque_samples": self.inputs["torque"], "rejected": sum(self.rejected.values()),
                "gaps": self.gaps, "restarts": self.restarts, "blowups": self.blowups,
                "mean_force_n": round(self.mean_force, 3), "max_p2p_force_n": round(self.max_p2p_force, 3),
                "ensemble": self.ensemble}

    def format(self) -> str:
        rate = self.simulated / self.wall if self.wall > 0 else float("inf")
        rej = ", ".join(f"{k} {v}" for k, v in self.rejected.items() if v) or "none"
        return "\n".join([
            f"replayed {self.simulated:.2f} s of telemetry in {self.wall:.2f} s ({rate:.1f} simulated s per wall s)",
            f"inputs: {self.inputs['speed']} speed, {self.inputs['torque']} torque samples; rejected: {rej}",
            f"recording: {self.out_of_order} out of order, {self.duplicates} duplicates, {self.gaps} gaps "
            f"({self.restarts} restarts, {self.hold_limits} after max_hold), {self.missing_field} messages without the field",
            f"predictions: {self.blocks} blocks, {self.summaries} summaries, {self.blowups} blow-ups -> {self.output}",
        ] + ([self.ensemble + ", bands on /gear_vibration/prediction_band and summary_band"] if self.ensemble else [])
            + ([f"measured: {self.inputs['measured']} messages, {self.residuals} residual windows"]
             if "measured" in self.inputs else [])
            + (self.indicators.format() if self.indicators is not None else []))

    def why_nothing(self) -> str:
        """The reasons counted, for a replay that produced no block."""
        rej = ", ".join(f"{k} {v}" for k, v in self.rejected.items() if v) or "none"
        return (f"no prediction blocks: {self.inputs['speed']} speed and {self.inputs['torque']} torque samples "
                f"read, rejected: {rej}; {self.missing_field} messages without the field (the twin starts once "
                "both a speed and a torque have been accepted)")


READING_COUNTS = ("out_of_order", "duplicates", "missing_field", "input_warning")


def reading_counts(report: ReplayReport) -> dict:
    """What reading a recording counted (READING_COUNTS), from ``report``."""
    return {name: getattr(report, name) for name in READING_COUNTS}
