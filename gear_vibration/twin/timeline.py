"""The timeline: when the twin runs a block, and with which inputs.

Every rule that decides the twin's timeline lives here, so that the live node and the offline
replay follow the very same one (the replay of a node's recording reproduces its predictions
bit for bit) and so that each rule can be tested with a simulated clock:

* **Start.** The timeline starts at the receive time of the first input that makes both speed
  and torque known; the twin joins the machine there, at those values (no run-up transient).
* **Inputs.** A block takes every accepted input received up to its end; over the block the
  twin ramps from the values at its start to the latest ones (first-order hold, in the twin).
* **Stale.** No accepted input for ``stale_after`` seconds: the state is STALE (reported,
  counted once per silent period); the twin holds the last values.
* **Gaps.** Silence longer than ``max_gap``: counted once; under ``gap="hold"`` the twin goes
  on with the last values, under ``gap="restart"`` the segment ends and the next inputs start
  a new one from static equilibrium.
* **Hold limit.** A hold never outlasts ``max_hold``: a block that would end more than
  ``max_hold`` seconds after the last input, with no input to take, ends the segment under
  either policy (counted as a restart); the next inputs start a new one. A day's silence in
  a bag costs nothing, not a day of simulation.
* **Clock jumps.** A clock more than ``clock_jump`` seconds before the current block's start
  (a bag played again) re-anchors the timeline at the clock's time.
* **Lag.** A block is due once the clock has passed its end. One that is computed more than a
  block late is an overrun; beyond ``max_lag`` the timeline skips ahead by whole blocks
  rather than fall further behind (the skipped time is not simulated).
* **Summaries** every ``summary_period`` of simulated time; **fault injection** once after
  ``inject_blowup_after`` seconds of simulated time.
* **Measured signal.** Blocks of a measured vibration signal (kind ``MEASURED``) are queued
  beside the inputs and cut by the same rule: a block takes every measured block received up
  to its end (:attr:`BlockPlan.measured`). They steer nothing; the residual tracker
  (:mod:`.residual`) compares them with the predictions.

The timeline never reads a clock: it is fed ``(kind, receive_time, value)`` and asked, at a
time it is told, for the next block that is due. It plans; :meth:`OnlineTwin.run
<gear_vibration.twin.twin.OnlineTwin.run>` computes. A caller that feeds it from several
threads holds one lock around reading its clock and feeding, and around asking.
"""

from __future__ import annotations

import enum
import math
from collections import deque
from dataclasses import dataclass

from .gate import InputGate

SPEED, TORQUE, MEASURED = 0, 1, 2  # input kinds


class TimelineState(enum.Enum):
    WAITING = "waiting for input"
    RUNNING = "running"
    STALE = "input stale: holding the last values"


@dataclass(frozen=True)
class TimelineRules:
    """The timeline's parameters (s)."""

    block_duration: float            # s of simulated time per block (a whole number of steps)
    summary_period: float            # s of simulated time between summaries
    stale_after: float = 0.5         # s without an accepted input before the inputs are stale
    max_lag: float = 0.5             # s behind the clock before skipping ahead
    max_gap: float = 0.5             # s of silence that make a gap
    gap: str = "hold"                # hold | restart
    max_hold: float = 5.0            # s of silence the twin holds the last inputs over, at most
    inject_blowup_after: float = 0.0  # s of simulated time; 0: never
    clock_jump: float = 1.0          # s the clock may go back before the timeline re-anchors

    def __post_init__(self):
        if self.gap not in ("hold", "restart"):
            raise ValueError(f"gap {self.gap!r}: allowed hold or restart")
        if not self.max_hold > 0.0:
            raise ValueError(f"max_hold {self.max_hold!r}: allowed a positive number of seconds")


@dataclass(frozen=True)
class BlockPlan:
    """One block, as the timeline decided it; the twin computes it."""

    end: float               # clock time (s) at which the block ends; it took the inputs received up to then
    origin: float            # clock time (s) of the segment's simulated t = 0: stamps are origin + twin time
    speed: float             # gear 1 speed (rad/s) reached at the block's end
    torque: float            # input torque (N m) reached at the block's end
    join: tuple | None       # (speed, torque) the twin joins the machine at: the segment's first block
    inject_blowup: bool      # poison the state before this block (fault injection)
    summary: bool            # a summary is due after this block
    rejected: int            # inputs the gate had rejected when the block was planned
    measured: tuple = ()     # measured-signal blocks received up to ``end`` (kind MEASURED), in order
    speeds: tuple = ()       # (sample time s, speed rad/s) of the speed inputs taken (stamp if stamped)


@dataclass
class TimelineCounters:
    blocks: int = 0
    overruns: int = 0
    skips: int = 0
    skipped: float = 0.0      # s of simulated time skipped
    clock_jumps: int = 0
    stale_periods: int = 0
    gaps: int = 0
    restarts: int = 0
    hold_limits: int = 0      # holds ended by max_hold (also counted as restarts)


class Timeline:
    """Plans the twin's blocks from timed inputs; see the module docstring for the rules."""

    def __init__(self, rules: TimelineRules, gate: InputGate):
        self.rules = rules
        self.gate = gate
        self.counters = TimelineCounters()
        self.state = TimelineState.WAITING
        self._pending = deque()   # accepted inputs not yet taken: (receive time s, kind, value, sample time s)
        self._speeds = []         # (sample time s, speed rad/s) taken since the last block
        self._measured = deque()  # measured-signal blocks not yet taken: (receive time s, block)
        self._current = [None, None]  # speed (rad/s), torque (N m)
        self._last_input = None   # receive time (s) of the last accepted input taken
        self._origin = None       # clock time of the segment's t = 0; None: no segment running
        self._elapsed = 0.0       # s of simulated time in the segment
        self._join = None
        self._next_summary = 0.0
        self._injected = False
        self._gap_open = False

    # -- inputs -------------------------------------------------------------------------------
    def feed(self, kind: int, receive_time: float, value, age: float | None = None) -> bool:
        """Gate one input (``kind`` SPEED in rad/s or TORQUE in N m, received at ``receive_time``
        s on the clock, ``age`` s old if stamped) and queue it if accepted.

        ``kind`` MEASURED queues ``value`` (a block of measured samples, see
        :class:`~gear_vibration.twin.residual.MeasuredBlock`) for the block that ends at or after
        ``receive_time``; it is not gated and does not count as an input (silence and gaps are
        the speed's and torque's)."""
        if kind == MEASURED:
            self._measured.append((receive_time, value))
            return True
        ok = self.gate.speed(value, age) if kind == SPEED else self.gate.torque(value, age)
        if ok:
            # a stamped input's sample time is its stamp (receive time - age): the residual
            # tracker integrates the speed on it (twin/residual.py)
            self._pending.append((receive_time, kind, value, receive_time - age if age is not None else receive_time))
        return ok

    def _take(self, until: float | None, stop_when_known: bool = False) -> None:
        while self._pending and (until is None or self._pending[0][0] <= until):
            t, kind, value, sampled = self._pending.popleft()
            self._current[kind] = value
            if kind == SPEED:
                self._speeds.append((sampled, value))
            self._last_input = t
            self._gap_open = False
            if stop_when_known and None not in self._current:
                return

    def _take_measured(self, until: float) -> tuple:
        taken = []
        while self._measured and self._measured[0][0] <= until:
            taken.append(self._measured.popleft()[1])
        return tuple(taken)

    # -- blocks -------------------------------------------------------------------------------
    @property
    def running(self) -> bool:
        return self._origin is not None

    def next_end(self) -> float | None:
        """Clock time (s) at which the next block ends; None while waiting for inputs."""
        if self._origin is None:
            self._take(None, stop_when_known=True)
            if None in self._current:
                return None
            self._origin = self._last_input
            self._elapsed = 0.0
            self._next_summary = 0.0
            self._join = (self._current[0], self._current[1])
            self.state = TimelineState.RUNNING
        # the same floating-point sum wherever the timeline runs (node and replay)
        return self._origin + self._elapsed + self.rules.block_duration

    def next_block(self, now: float) -> BlockPlan | None:
        """The next block if it is due at clock time ``now`` (s), else None."""
        end = self.next_end()
        if end is None:
            return None
        rules = self.rules
        self._track_stale(now)
        if now < end:
            if now < end - rules.block_duration - rules.clock_jump:
                self._origin = now - self._elapsed  # the clock went back: carry on from now
                self.counters.clock_jumps += 1
            return None
        lag = now - end
        if lag > rules.max_lag:
            skip = math.floor(lag / rules.block_duration) * rules.block_duration
            self._origin += skip  # drop simulated time rather than fall further behind
            self.counters.skips += 1
            self.counters.skipped += skip
            end = self._origin + self._elapsed + rules.block_duration
        elif lag > rules.block_duration:
            self.counters.overruns += 1
        if self._is_gap(end):
            if not self._gap_open:
                self.counters.gaps += 1
                self._gap_open = True
            if rules.gap == "restart":
                self._end_segment()
                self.counters.restarts += 1
                return None
        if self._beyond_hold(end):
            self.counters.hold_limits += 1
            self._end_segment()
            self.counters.restarts += 1
            return None
        inject = (rules.inject_blowup_after > 0 and not self._injected
                  and self._elapsed >= rules.inject_blowup_after)
        self._injected |= inject
        self._take(end)
        measured = self._take_measured(end)
        speeds, self._speeds = tuple(self._speeds), []
        self._elapsed += rules.block_duration
        summary = self._elapsed >= self._next_summary
        if summary:
            self._next_summary = self._elapsed + rules.summary_period
        plan = BlockPlan(end=end, origin=self._origin, speed=self._current[0], torque=self._current[1],
                         join=self._join, inject_blowup=inject, summary=summary,
                         rejected=self.gate.total_rejected, measured=measured, speeds=speeds)
        self._join = None
        self.counters.blocks += 1
        return plan

    def seconds_until_due(self, now: float) -> float | None:
        """Clock seconds until the next block is due (<= 0: due now); None while waiting."""
        end = self.next_end()
        return None if end is None else end - now

    # -- rules --------------------------------------------------------------------------------
    def _is_gap(self, end: float) -> bool:
        """Silence longer than max_gap at the block's end: no accepted input within max_gap of
        the last one (an input already queued within reach is no gap)."""
        last, reach = self._last_input, self.rules.max_gap
        if end - last <= reach:
            return False
        return not self._pending or self._pending[0][0] - last > reach

    def _beyond_hold(self, end: float) -> bool:
        """The block would end more than max_hold after the last input, and takes none."""
        if end - self._last_input <= self.rules.max_hold:
            return False
        return not self._pending or self._pending[0][0] > end

    def _track_stale(self, now: float) -> None:
        stale = now - self._last_input > self.rules.stale_after
        if stale and self.state is not TimelineState.STALE:
            self.counters.stale_periods += 1
        self.state = TimelineState.STALE if stale else TimelineState.RUNNING

    def _end_segment(self) -> None:
        self._origin = None
        self._current = [None, None]
        self.state = TimelineState.WAITING
