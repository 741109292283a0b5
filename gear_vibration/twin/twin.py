"""The digital twin without ROS: input validation, block stepping, summaries.

The node (``ros/node.py``) and the replay feed this from topics or a recording; everything
here is plain Python over the kernel, so it is tested and reused without a ROS graph.
"""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from ..analysis.measures import RIG_CHANNELS, ate_angle, channel_orders
from ..analysis.spectrum import mesh_order_amplitudes
from ..core import layout as lay
from ..model.gear_pair import GearPair
from ..simulation.stepper import Stepper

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


@dataclass
class Block:
    """One block of predictions, decimated to the output sample rate."""

    start_time: float        # s of simulated time at the first sample
    sample_period: float     # s
    speed: float             # rad/s at the end of the block
    torque: float            # N m at the end of the block
    force: np.ndarray        # N
    dte: np.ndarray          # m
    stiffness: np.ndarray    # N/m
    case: np.ndarray         # int8 contact case (0: no contact or flanks parting)
    blown_up: bool = False
    # What a rig measures (analysis.measures.RIG_CHANNELS):
    deflection: np.ndarray = field(default_factory=lambda: np.empty(0))  # m, elastic mesh deflection
    ate: np.ndarray = field(default_factory=lambda: np.empty(0))          # m, rb1 thz1 + rb2 thz2
    ate_angle2: np.ndarray = field(default_factory=lambda: np.empty(0))   # rad, the same as gear 2's angle
    bearing_x1: np.ndarray = field(default_factory=lambda: np.empty(0))   # N, force on gear 1's bearing
    bearing_y1: np.ndarray = field(default_factory=lambda: np.empty(0))   # N
    bearing_x2: np.ndarray = field(default_factory=lambda: np.empty(0))   # N, force on gear 2's bearing
    bearing_y2: np.ndarray = field(default_factory=lambda: np.empty(0))   # N


class OnlineTwin:
    """Steps a gear pair in fixed blocks under measured speed and torque.

    Inputs are held between measurements and ramped linearly over each block from the values
    at its start to the latest accepted ones (first-order hold over one block), so that the
    nominal rotation stays continuous and the speed's rate of change stays bounded.

    Parameters
    ----------
    pair : GearPair
    block_duration : s of simulated time per block (the node publishes one message each).
    output_rate : Hz, samples per second in the published arrays (kernel steps are decimated).
    summary_window : s of simulated time summarised.
    n_orders : mesh orders in the summary.
    """

    def __init__(self, pair: GearPair, block_duration: float = 0.025, output_rate: float = 10000.0,
                 summary_window: float = 0.5, n_orders: int = 5, initial_torque: float = 0.0):
        self.pair = pair
        self.dt = pair.dt
        self.stride = max(1, int(round(1.0 / (output_rate * self.dt))))
        self.steps = self.stride * max(1, int(round(block_duration / (self.stride * self.dt))))
        self.block_duration = self.steps * self.dt
        self.sample_period = self.stride * self.dt
        self.stepper = Stepper(pair, initial_torque)
        self.speed = 0.0
        self.torque = initial_torque
        self.time = 0.0
        self.compute_time = 0.0
        self.n_orders = n_orders
        self._window_blocks = max(1, int(round(summary_window / self.block_duration)))
        # room for a batch of blocks beyond the window (advance_many, summary_at)
        self._window = deque(maxlen=self._window_blocks + 256)
        self._poison = False
        # load (or compile) the kernel now, not on the first real-time block
        Stepper(pair, initial_torque).step(self.stride, 0.0, initial_torque, self.stride, resync=self.steps)

    def start(self, speed: float, torque: float) -> None:
        """Join a machine already running at ``speed`` (rad/s) and ``torque`` (N m): static
        equilibrium under that torque and no ramp from standstill in the first block."""
        self.stepper.state = self.pair.static_state(torque, self.stepper.angle)
        self.speed, self.torque = float(speed), float(torque)

    def inject_blowup(self) -> None:
        """Fault injection: poison the state before the next block (tests the recovery path)."""
        self._poison = True

    def advance(self, speed: float, torque: float) -> Block:
        """Simulate the next block, ramping to ``speed`` (rad/s) and ``torque`` (N m)."""
        return self.advance_many([speed], [torque])[0]

    def advance_many(self, speeds, torques) -> list[Block]:
        """Simulate one block per (speed, torque) pair in one kernel call (offline replay).

        Exactly what as many calls of :meth:`advance` compute; a blow-up inside falls back to
        block-by-block stepping, so that it costs one block, as it does online.
        """
        k = len(speeds)
        if self._poison:
            self.stepper.state[:] = np.nan
            self._poison = False
        saved = (self.stepper.state.copy(), self.stepper.angle, self.stepper.time, self.stepper.blowups)
        knots_w = np.concatenate([[self.speed], np.asarray(speeds, dtype=np.float64)])
        knots_t = np.concatenate([[self.torque], np.asarray(torques, dtype=np.float64)])
        t0 = time.perf_counter()
        result = self.stepper.step(self.steps * k, knots_w, knots_t, self.stride, resync=self.steps)
        self.compute_time += time.perf_counter() - t0
        if result.blown_up and k > 1:
            self.stepper.state, self.stepper.angle, self.stepper.time, self.stepper.blowups = saved
            return [self.advance(w, t) for w, t in zip(speeds, torques)]
        per = self.steps // self.stride
        blocks = []
        for j in range(k):
            rows = result.rows[j * per:(j + 1) * per]
            block = Block(
                start_time=self.time + self.sample_period, sample_period=self.sample_period,
                speed=float(knots_w[j + 1]), torque=float(knots_t[j + 1]),
                force=rows[:, lay.OUT_FORCE].copy(), dte=rows[:, lay.OUT_DTE].copy(),
                stiffness=rows[:, lay.OUT_STIFFNESS].copy(),
                case=np.nan_to_num(rows[:, lay.OUT_CASE]).astype(np.int8), blown_up=result.blown_up,
                **{name: rows[:, column].copy() for name, (column, _) in RIG_CHANNELS.items() if name != "force"},
            )
            block.ate_angle2 = ate_angle(block.ate, self.pair.geometry.rb2)
            if result.blown_up:
                # samples after the blow-up are NaN: report them as no prediction (0 force, no contact)
                bad = ~np.isfinite(block.force)
                block.force[bad] = 0.0
                block.dte[bad] = 0.0
                block.stiffness[bad] = 0.0
                for name in RIG_CHANNELS:
                    getattr(block, name)[bad] = 0.0
                block.ate_angle2[bad] = 0.0
                self._window.clear()
            else:
                self._window.append(block)
            self.time += self.block_duration
            blocks.append(block)
        self.speed, self.torque = float(knots_w[-1]), float(knots_t[-1])
        return blocks

    @property
    def blowups(self) -> int:
        return self.stepper.blowups

    @property
    def real_time_factor(self) -> float:
        """Simulated seconds per second of kernel computation."""
        return self.time / self.compute_time if self.compute_time > 0 else float("inf")

    def summary(self) -> dict:
        """Statistics over the summary window (SI), empty before the first block."""
        return self._summarize(list(self._window)[-self._window_blocks:])

    def summary_at(self, t: float) -> dict:
        """The summary as it was when the block ending at simulated time ``t`` was the last.

        (After :meth:`advance_many` the window holds later blocks too.)
        """
        blocks = [b for b in self._window if b.start_time - self.sample_period + self.block_duration <= t + 1e-12]
        return self._summarize(blocks[-self._window_blocks:])

    def _summarize(self, window) -> dict:
        if not window:
            return {}
        channels = {name: np.concatenate([getattr(b, name) for b in window]) for name in RIG_CHANNELS}
        force = channels["force"]
        dte = np.concatenate([b.dte for b in window])
        case = np.concatenate([b.case for b in window])
        speed = float(np.mean([b.speed for b in window]))
        f_mesh = self.pair.geometry.z1 * speed / (2 * math.pi)
        return {
            "window": len(window) * self.block_duration,
            "speed": speed,
            "torque": float(np.mean([b.torque for b in window])),
            "mesh_frequency": f_mesh,
            "mean_force": float(force.mean()),
            "p2p_force": float(np.ptp(force)),
            "dte_rms": float(dte.std()),
            "separation_fraction": float(np.mean(case == 0)),
            "back_contact_fraction": float(np.mean(case < 0)),
            "orders": mesh_order_amplitudes(force, self.sample_period, f_mesh, self.n_orders),
            # what a rig measures: ATE rms (m, and rad of gear 2) and mesh-order amplitudes
            # of the ATE (m), the mesh deflection (m) and each bearing force (N)
            "ate_rms": float(channels["ate"].std()),
            "ate_angle2_rms": float(ate_angle(channels["ate"], self.pair.geometry.rb2).std()),
            "channel_orders": channel_orders({k: v for k, v in channels.items() if k != "force"},
                                             self.sample_period, f_mesh, self.n_orders),
        }
