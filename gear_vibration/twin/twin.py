"""The twin: a gear pair stepped in fixed blocks under measured speed and torque, and its summaries.

The timeline (:mod:`.timeline`) decides when a block runs and with which inputs;
:meth:`OnlineTwin.run` computes the blocks it planned. The node and the replay are adapters
around the two; everything here is plain Python over the kernel, tested without a ROS graph.
"""

from __future__ import annotations

import functools
import math
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from ..analysis.measures import RIG_CHANNELS, ate_angle, channel_orders
from ..analysis.spectrum import mesh_order_amplitudes
from ..core import layout as lay
from ..model.gear_pair import GearPair
from ..simulation.lanes import LANES, LaneGroup, lanes_can_run
from ..simulation.stepper import Stepper
from .ensemble import EnsembleTwin, member_pairs
from .gate import InputGate
from .settings import TwinSettings
from .timeline import BlockPlan, Timeline, TimelineRules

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
    end_time: float = 0.0    # s of simulated time at the block's end
    angle: float = 0.0       # rad, gear 1's nominal angle at the last sample (mod the pair's repeat period)
    # What a rig measures (analysis.measures.RIG_CHANNELS):
    deflection: np.ndarray = field(default_factory=lambda: np.empty(0))  # m, elastic mesh deflection
    ate: np.ndarray = field(default_factory=lambda: np.empty(0))          # m, rb1 thz1 + rb2 thz2
    ate_angle2: np.ndarray = field(default_factory=lambda: np.empty(0))   # rad, the same as gear 2's angle
    bearing_x1: np.ndarray = field(default_factory=lambda: np.empty(0))   # N, force on gear 1's bearing
    bearing_y1: np.ndarray = field(default_factory=lambda: np.empty(0))   # N
    bearing_x2: np.ndarray = field(default_factory=lambda: np.empty(0))   # N, force on gear 2's bearing
    bearing_y2: np.ndarray = field(default_factory=lambda: np.empty(0))   # N
    band: object = None  # an ensemble twin's spread over this block (twin.ensemble.BlockBand), else None
    members: list | None = None  # an ensemble twin's member blocks of this time (the nominal's first), else None


BLOCK_DURATION = 0.025  # s of simulated time a block, by default (a node's block_rate of 40 Hz)
OUTPUT_RATE = 10000.0   # Hz, output samples a second, by default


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
    stepper_factory : makes a fresh stepper of the pair (default: its own
        :class:`~..simulation.stepper.Stepper`; an ensemble member: a lane of a LaneGroup).
    """

    def __init__(self, pair: GearPair, block_duration: float = BLOCK_DURATION, output_rate: float = OUTPUT_RATE,
                 summary_window: float = 0.5, n_orders: int = 5, initial_torque: float = 0.0, stepper_factory=None):
        self.pair = pair
        self.dt = pair.dt
        self.stride, self.steps = block_steps(pair.dt, block_duration, output_rate)
        self.block_duration = self.steps * self.dt
        self.sample_period = self.stride * self.dt
        self.initial_torque = initial_torque
        # a fresh stepper of the pair at static equilibrium under initial_torque: its own
        # kernel (Stepper), or a lane of an ensemble's LaneGroup
        self._new_stepper = stepper_factory or (lambda: Stepper(pair, initial_torque))
        self.stepper = self._new_stepper()
        self.speed = 0.0
        self.torque = initial_torque
        self.time = 0.0             # s of simulated time in the current segment
        self.simulated = 0.0        # s of simulated time in all segments
        self.compute_time = 0.0     # s of wall time in the kernel
        self.compute_cpu = 0.0      # s of the calling thread's CPU time in the kernel (compute_time
                                    # less the time it waited: for a core, for the GIL on return)
        self._earlier_blowups = 0   # blow-ups in earlier segments
        self.n_orders = n_orders
        self._window_blocks = max(1, int(round(summary_window / self.block_duration)))
        # room for a batch of blocks beyond the window (advance_many, summary_at)
        self._window = deque(maxlen=self._window_blocks + 256)
        self._poison = False
        # Load (or compile) now, not on the first real-time input, what the twin runs: the
        # kernel, and the mesh evaluation of the static equilibrium it joins the machine at
        # (a compile holds the GIL for seconds: a node's callbacks would stall and drop inputs).
        Stepper(pair, initial_torque).step(self.stride, 0.0, initial_torque, self.stride, resync=self.steps)
        pair.static_state(1000.0, 0.0)

    def start(self, speed: float, torque: float) -> None:
        """Join a machine already running at ``speed`` (rad/s) and ``torque`` (N m): static
        equilibrium under that torque and no ramp from standstill in the first block.

        A twin that has run before starts a new segment: simulated time, nominal rotation and
        the summary window start afresh, as in a new twin.
        """
        if self.time > 0.0:
            self._earlier_blowups += self.stepper.blowups
            self.stepper = self._new_stepper()
            self.time = 0.0
            self._window.clear()
        self.stepper.state = self.pair.static_state(torque, self.stepper.angle)
        self.speed, self.torque = float(speed), float(torque)

    def run(self, plans: list[BlockPlan], meanwhile=None) -> list[tuple[Block, dict | None]]:
        """Compute the blocks the timeline planned, with the summary after each where one is due.

        Consecutive blocks go to the kernel in one call; a block that joins the machine or
        injects a fault starts a new call. The node runs one plan at a time, the replay many:
        the numbers are the same. ``meanwhile()``, if given, is called first (an ensemble
        calls it while its members compute on its thread: :meth:`.ensemble.EnsembleTwin.run`).
        """
        if meanwhile is not None:
            meanwhile()
        out = []
        i = 0
        while i < len(plans):
            if plans[i].join is not None:
                self.start(*plans[i].join)
            if plans[i].inject_blowup:
                self.inject_blowup()
            j = i + 1
            while j < len(plans) and plans[j].join is None and not plans[j].inject_blowup:
                j += 1
            batch = plans[i:j]
            blocks = self.advance_many([p.speed for p in batch], [p.torque for p in batch])
            for plan, block in zip(batch, blocks):
                out.append((block, self.summary_at(block.end_time) if plan.summary else None))
            i = j
        return out

    def resume(self, coast: "Coast") -> None:
        """Start where ``coast`` stands (a twin that followed the timeline without computing),
        from the static equilibrium at its torque and nominal angle.

        A segment of a long recording replayed on its own coasts up to its warm-up, then
        resumes: its simulated time and its mesh and eccentricity phases are then those of
        the serial replay.
        """
        if self.time > 0.0:
            self._earlier_blowups += self.stepper.blowups
            self.stepper = self._new_stepper()
        self._window.clear()
        self.speed, self.torque, self.time = coast.speed, coast.torque, coast.time
        self.stepper.angle, self.stepper.time = coast.angle, coast.time
        self.stepper.state = self.pair.static_state(coast.torque, coast.angle)

    def hand_over(self) -> "Handover":
        """The twin's state between two blocks, for another twin to :meth:`take_over`."""
        st = self.stepper
        return Handover(st.state.copy(), st.angle, st.time, self.time, self.speed, self.torque)

    def take_over(self, handover: "Handover") -> None:
        """Continue exactly where the twin that handed ``handover`` over stood (the summary
        window starts afresh)."""
        if self.time > 0.0:
            self._earlier_blowups += self.stepper.blowups
            self.stepper = self._new_stepper()
        self._window.clear()
        self.stepper.state = handover.state.copy()
        self.stepper.angle, self.stepper.time = handover.angle, handover.stepper_time
        self.time, self.speed, self.torque = handover.time, handover.speed, handover.torque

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
        t0, cpu0 = time.perf_counter(), time.thread_time()
        result = self.stepper.step(self.steps * k, knots_w, knots_t, self.stride, resync=self.steps)
        self.compute_time += time.perf_counter() - t0
        self.compute_cpu += time.thread_time() - cpu0
        if result.blown_up and k > 1:
            self.stepper.state, self.stepper.angle, self.stepper.time, self.stepper.blowups = saved
            return [self.advance(w, t) for w, t in zip(speeds, torques)]
        per = self.steps // self.stride
        # nominal angle at each block's end: the kernel's speed ramps linearly over a block
        angles = ramp_angles(saved[1], knots_w, self.block_duration, self.pair.params[lay.WRAP1])
        blocks = []
        for j in range(k):
            rows = result.rows[j * per:(j + 1) * per]
            block = Block(
                start_time=self.time + self.sample_period, sample_period=self.sample_period,
                speed=float(knots_w[j + 1]), torque=float(knots_t[j + 1]),
                force=rows[:, lay.OUT_FORCE].copy(), dte=rows[:, lay.OUT_DTE].copy(),
                stiffness=rows[:, lay.OUT_STIFFNESS].copy(),
                case=np.nan_to_num(rows[:, lay.OUT_CASE]).astype(np.int8), blown_up=result.blown_up,
                angle=float(angles[j]),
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
            self.simulated += self.block_duration
            block.end_time = self.time
            blocks.append(block)
        self.speed, self.torque = float(knots_w[-1]), float(knots_t[-1])
        return blocks

    @property
    def blowups(self) -> int:
        return self._earlier_blowups + self.stepper.blowups

    @property
    def real_time_factor(self) -> float:
        """Simulated seconds per second of kernel computation."""
        return self.simulated / self.compute_time if self.compute_time > 0 else float("inf")

    def summary(self) -> dict:
        """Statistics over the summary window (SI), empty before the first block."""
        return self._summarize(list(self._window)[-self._window_blocks:])

    def summary_at(self, t: float) -> dict:
        """The summary as it was when the block ending at simulated time ``t`` was the last.

        (After :meth:`advance_many` the window holds later blocks too.)
        """
        blocks = [b for b in self._window if b.end_time <= t]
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


@dataclass
class Handover:
    """A twin's state between two blocks (:meth:`OnlineTwin.hand_over`): the kernel state
    (SI, layout order), gear 1's nominal angle (rad), the stepper's and the segment's
    simulated time (s), and the speed (rad/s) and torque (N m) the next block ramps from."""

    state: np.ndarray
    angle: float
    stepper_time: float
    time: float
    speed: float
    torque: float


@dataclass
class Coast:
    """Where a twin that follows planned blocks without computing them stands: gear 1's
    nominal angle (rad, mod the pair's repeat period), speed (rad/s), torque (N m) and the
    simulated time of the current segment (s), as :meth:`OnlineTwin.run` would leave them.

    Cheap (no kernel, no state), so a long recording's timeline can be followed to any point
    and a twin resumed there (:meth:`OnlineTwin.resume`).
    """

    angle: float = 0.0
    speed: float = 0.0
    torque: float = 0.0
    time: float = 0.0

    def follow(self, plans, block_duration: float, wrap: float) -> None:
        """Move on over ``plans``: a join starts a new segment (angle and time 0, as
        :meth:`OnlineTwin.start` does); each block ramps the speed linearly, as the kernel."""
        for plan in plans:
            if plan.join is not None:
                self.angle, self.time = 0.0, 0.0
                self.speed, self.torque = plan.join
            self.angle = float(ramp_angles(self.angle, [self.speed, plan.speed], block_duration, wrap)[0])
            self.speed, self.torque = plan.speed, plan.torque
            self.time += block_duration


def block_steps(dt: float, block_duration: float, output_rate: float) -> tuple[int, int]:
    """(stride, steps): kernel steps of ``dt`` s per output sample (near ``output_rate`` Hz)
    and per block (a whole number of samples, near ``block_duration`` s)."""
    stride = max(1, int(round(1.0 / (output_rate * dt))))
    return stride, stride * max(1, int(round(block_duration / (stride * dt))))


def ramp_angles(angle: float, knots, block_duration: float, wrap: float) -> np.ndarray:
    """Gear 1's nominal angle (rad, mod ``wrap``) at each block's end, from ``angle`` at the
    first knot, the speed (rad/s) ramping linearly between ``knots`` over ``block_duration`` s
    each, as the kernel integrates it."""
    knots = np.asarray(knots, dtype=np.float64)
    return (angle + np.cumsum(knots[:-1] + knots[1:]) * 0.5 * block_duration) % wrap


def build_twin(pair: GearPair, settings: TwinSettings, *, threaded: bool = True) -> tuple[OnlineTwin, Timeline]:
    """The twin of ``pair`` and its timeline, as ``settings`` (the node's parameters) ask:
    with ``ensemble`` > 1 an :class:`~.ensemble.EnsembleTwin` of that many members, which
    compute in a thread of their own unless ``threaded`` is False (a Dask task)."""
    options = dict(block_duration=1.0 / settings.block_rate, output_rate=settings.output_rate,
                   summary_window=settings.summary_window, n_orders=settings.mesh_orders)
    if settings.ensemble > 1:
        twin = ensemble_twin(member_pairs(pair, settings.ensemble, settings.ensemble_seed), options, threaded)
    else:
        twin = OnlineTwin(pair, **options)
    return twin, build_timeline(pair, settings)


def ensemble_twin(pairs: list[GearPair], options: dict, threaded: bool = True) -> EnsembleTwin:
    """The ensemble of ``pairs`` (the nominal first), its members :class:`OnlineTwin` with
    ``options``. Where the lane kernel models them all (simulation.lanes.lanes_can_run), they
    step in lanes of lockstep groups, LANES to a group, in a thread of the ensemble's own
    (``threaded``: EnsembleTwin): the nominal in lane 0 of the first group, unless the drawn
    members fill their groups (N - 1 a multiple of LANES), where it would take a group of its
    own and steps on its own kernel beside them. Otherwise every member steps on its own kernel,
    the nominal exactly the twin without an ensemble, the drawn members in that thread beside it."""
    if not all(lanes_can_run(p) for p in pairs):
        return EnsembleTwin([OnlineTwin(p, **options) for p in pairs], threaded)
    lockstep = (len(pairs) - 1) % LANES != 0
    members = [] if lockstep else [OnlineTwin(pairs[0], **options)]
    _, steps = block_steps(pairs[0].dt, options.get("block_duration", BLOCK_DURATION),
                           options.get("output_rate", OUTPUT_RATE))
    torque = options.get("initial_torque", 0.0)
    in_lanes = pairs if lockstep else pairs[1:]
    for start in range(0, len(in_lanes), LANES):
        group = LaneGroup(in_lanes[start:start + LANES], resync=steps)
        members += [OnlineTwin(p, **options, stepper_factory=functools.partial(group.member, lane, torque))
                    for lane, p in enumerate(group.pairs)]
    return EnsembleTwin(members, threaded, lockstep=lockstep)


def build_timeline(pair: GearPair, settings: TwinSettings) -> Timeline:
    """The timeline alone (no kernel loaded): what the twin of ``pair`` would follow."""
    stride, steps = block_steps(pair.dt, 1.0 / settings.block_rate, settings.output_rate)
    rules = TimelineRules(
        block_duration=steps * pair.dt, summary_period=1.0 / settings.summary_rate,
        stale_after=settings.stale_after, max_lag=settings.max_lag, max_gap=settings.max_gap, gap=settings.gap,
        max_hold=settings.max_hold,
        inject_blowup_after=settings.inject_blowup_after,
    )
    gate = InputGate(settings.max_speed, settings.max_torque, stale_after=settings.stale_after)
    return Timeline(rules, gate)
