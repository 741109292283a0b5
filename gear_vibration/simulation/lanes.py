"""Many gear pairs or operating points stepped in lockstep by the lane-batched kernel.

:class:`LaneStepper` is :class:`.stepper.Stepper` for L lanes at once (core.lanes.run_lanes):
each lane its own pair (parameters, stiffness table, per-tooth data), state, nominal angle,
step, speed and torque knots, and block length; every lane computes what a Stepper of its
own computes. The steady-state driver on top of it is :func:`.steady_state.simulate_many`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..core import layout as lay
from ..core import lanes as kl
from ..model.gear_pair import GearPair
from .stepper import Stepper

LANES = kl.LANES  # lanes per batch (a constant of the compiled kernel)


def _tooth_data(pair: GearPair) -> tuple[np.ndarray, np.ndarray]:
    """(stiffness factors, drive flank offsets) of gear 1's teeth as the kernel applies them;
    a pair without per-tooth data: four teeth of factor 1 and offset 0 (the same arithmetic;
    the lane kernel's tooth count wraps by one correction, which needs at least 3)."""
    extra = pair.params[lay.TOOTH_FACTORS:]
    if extra.size == 0:
        return np.ones(4), np.zeros(4)
    n = pair.geometry.z1  # z1 factors, then z1 offsets (whatever may be packed after them)
    return extra[:n], extra[n:2 * n]


def lanes_can_run(pair: GearPair) -> bool:
    """Whether the lane kernel models ``pair``: parameters and per-tooth data (stiffness factors,
    flank offsets) only, and a linear tip relief alike on both gears. Anything packed after the
    per-tooth data (a fault table, issue 26) and the parabolic or per-gear reliefs (issue 27) it
    does not read."""
    P = pair.params
    alike = (P[lay.RELIEF_SHAPE1] == P[lay.RELIEF_SHAPE2] == lay.RELIEF_LINEAR
             and P[lay.RELIEF_LEN2] == P[lay.RELIEF_LEN] and P[lay.RELIEF_SLOPE2] == P[lay.RELIEF_SLOPE])
    return alike and P.size <= lay.TOOTH_FACTORS + 2 * pair.geometry.z1


class LaneStepper:
    """Advances LANES lanes in lockstep; a lane is loaded with :meth:`load` (a pair, its
    state and angle) and stepped by :meth:`run` until some lane finishes its block.
    ``pairs``: every pair a lane will hold (sizes the per-tooth and table rows); ``rows``: the
    most output rows a block will have, if known (a longer block grows every lane's rows, a copy
    of all of them)."""

    def __init__(self, pairs: list[GearPair], resync: int = 512, rows: int = 1):
        lanes = self.lanes = LANES
        self.resync = resync
        teeth = max(_tooth_data(p)[0].size for p in pairs)
        table = max(p.table.values.size for p in pairs)
        self.PL = np.zeros((lay.TOOTH_FACTORS + 2 * teeth, lanes))
        self.teeth = np.zeros((3, lanes))  # teeth, 1 / teeth, 1 with per-tooth data
        self.TL = np.zeros((table + 1, lanes))  # the table, then its last entry again
        self.tn = np.full(lanes, 2, dtype=np.int64)
        # each lane's own P and table, contiguous, for the single-pair kernel's part of a step
        # after a mesh event: P in pairs[l, :sizes[l, 0]], the table after it (sizes[l, 1])
        self.pairs = np.zeros((lanes, max(p.params.size + p.table.values.size for p in pairs)))
        self.sizes = np.zeros((lanes, 2), dtype=np.int64)
        self.Y = np.zeros((lay.NSTATE, lanes))
        self.angle = np.zeros(lanes)
        self.dt = np.ones(lanes)
        self.counters = np.zeros((kl.N_COUNTERS, lanes), dtype=np.int64)
        self.work = np.zeros((kl.WORK_ROWS, lanes))
        self.flags = np.zeros(lanes, dtype=np.int64)
        self.mask = np.zeros(lanes, dtype=np.bool_)
        self.speed = np.zeros((lanes, 1))
        self.torque = np.zeros((lanes, 1))
        self.n_knots = np.ones(lanes, dtype=np.int64)
        # (lane, channel, row): run_lanes writes channel-major. np.empty: the pages of the rows a
        # lane never uses are not touched
        self.out = np.empty((lanes, lay.NOUT, max(rows, 1)))
        self._loaded = [False] * lanes

    def load(self, lane: int, pair: GearPair, state: np.ndarray, angle: float, dt: float) -> None:
        """Put ``pair`` into ``lane`` at ``state`` (NSTATE), nominal angle (rad), step ``dt`` (s)."""
        if not lanes_can_run(pair):
            raise ValueError("the lane kernel reads parameters and per-tooth data only; this pair has more "
                             "(a fault table): run it with the single-pair kernel")
        params = pair.params
        factors, offsets = _tooth_data(pair)
        n = factors.size
        col = self.PL[:, lane]
        col[:] = 0.0
        col[:lay.TOOTH_FACTORS] = params[:lay.TOOTH_FACTORS]
        col[lay.TOOTH_FACTORS:lay.TOOTH_FACTORS + n] = factors
        col[lay.TOOTH_FACTORS + n:lay.TOOTH_FACTORS + 2 * n] = offsets
        self.teeth[:, lane] = n, 1.0 / n, float(pair.params.size > lay.TOOTH_FACTORS)
        table = pair.table.values
        self.TL[:, lane] = 0.0
        self.TL[:table.size, lane] = table
        self.TL[-1, lane] = table[-1]
        self.tn[lane] = table.size
        self.pairs[lane, :params.size] = params
        self.pairs[lane, params.size:params.size + table.size] = table
        self.sizes[lane] = params.size, table.size
        self.Y[:, lane] = state
        self.angle[lane] = angle
        self.dt[lane] = dt
        self.counters[:, lane] = 0
        if not self._loaded[lane]:  # empty lanes copy a loaded one: their (unused) steps stay finite
            for other in range(self.lanes):
                if not self._loaded[other]:
                    self.PL[:, other] = self.PL[:, lane]
                    self.teeth[:, other] = self.teeth[:, lane]
                    self.TL[:, other] = self.TL[:, lane]
                    self.tn[other] = self.tn[lane]
                    self.pairs[other] = self.pairs[lane]
                    self.sizes[other] = self.sizes[lane]
                    self.Y[:, other] = state
                    self.dt[other] = dt
            self._loaded[lane] = True

    def start_block(self, lane: int, n_steps: int, speed, torque, stride: int, rows: int) -> None:
        """Give ``lane`` a block: ``n_steps`` steps under speed (rad/s) and torque (N m)
        knots as Stepper.step, a sample every ``stride`` steps into its ``rows`` output rows."""
        speed = np.atleast_1d(np.asarray(speed, dtype=np.float64))
        torque = np.atleast_1d(np.asarray(torque, dtype=np.float64))
        for knots in (speed, torque):
            if knots.size > 1 and n_steps % (knots.size - 1):
                raise ValueError(f"{knots.size} knots do not divide {n_steps} steps evenly")
        if speed.size != torque.size:  # run_block takes the longer one's count for both
            if speed.size == 1:
                speed = np.full(torque.size, speed[0]) if torque.size > 1 else speed
            elif torque.size == 1:
                torque = np.full(speed.size, torque[0])
            else:
                raise ValueError("speed and torque knots differ in number")
        k = speed.size
        if k > self.speed.shape[1]:
            self.speed = np.pad(self.speed, ((0, 0), (0, k - self.speed.shape[1])))
            self.torque = np.pad(self.torque, ((0, 0), (0, k - self.torque.shape[1])))
        self.speed[lane, :k] = speed
        self.torque[lane, :k] = torque
        self.n_knots[lane] = k
        if rows > self.out.shape[2]:  # longer rows for all lanes, keeping the others' blocks
            out = np.empty((self.lanes, lay.NOUT, rows))
            out[:, :, :self.out.shape[2]] = self.out
            self.out = out
        c = self.counters[:, lane]
        c[kl.C_ACTIVE] = 1
        c[kl.C_FRESH] = 1
        c[kl.C_STEPS] = n_steps
        c[kl.C_STRIDE] = stride
        c[kl.C_STATUS] = lay.STATUS_OK

    def active(self, lane: int) -> bool:
        return bool(self.counters[kl.C_ACTIVE, lane])

    def run(self, max_steps: int = 1 << 40) -> int:
        """Step the active lanes until one finishes its block (or ``max_steps``); lockstep steps taken."""
        # row-major (rows, LANES) arrays go in flat: row r of lane l at r * LANES + l
        return int(kl.run_lanes(self.Y.reshape(-1), self.angle, self.speed, self.torque, self.n_knots, self.dt,
                                self.counters, self.PL.reshape(-1), self.teeth.reshape(-1), self.TL.reshape(-1), self.tn,
                                self.pairs, self.sizes, self.out, self.work.reshape(-1), self.flags, self.mask, self.resync, max_steps))

    def rows(self, lane: int, n: int) -> np.ndarray:
        """The first ``n`` output rows (n, NOUT) of ``lane``'s block, a copy whose columns are
        contiguous; after a blow-up, NaN from the first row not written."""
        channels = self.out[lane, :, :n].copy()
        if self.status(lane) == lay.STATUS_BLOWUP:
            written = self.counters[kl.C_ROWS, lane] - (self.counters[kl.C_PENDING, lane] > 0)
            channels[:, written:] = np.nan
        return channels.T

    def status(self, lane: int) -> int:
        return int(self.counters[kl.C_STATUS, lane])

    def steps_done(self, lane: int) -> int:
        """Steps of ``lane``'s block done (0 for a block given but not yet started)."""
        return 0 if self.counters[kl.C_FRESH, lane] else int(self.counters[kl.C_DONE, lane])



class LaneGroup:
    """Several pairs stepped under the same inputs, one lane each (an ensemble's members).

    Each member is a :class:`LaneMember`, which stands where a :class:`.stepper.Stepper`
    stands; the first member asked for a block runs every member's lane at once, from each
    member's own state, and the others then take their lane's result (as long as they ask for
    the same block from the same state: otherwise the lanes run again). ``resync``: as
    Stepper.step's, fixed for the group."""

    def __init__(self, pairs: list[GearPair], resync: int):
        if not 0 < len(pairs) <= LANES:
            raise ValueError(f"{len(pairs)} pairs: a lane group holds 1 to {LANES}")
        self.pairs = list(pairs)
        self.lanes = LaneStepper(self.pairs, resync=resync)
        for lane, pair in enumerate(self.pairs):
            self.lanes.load(lane, pair, pair.static_state(0.0), 0.0, pair.dt)
        # load (or compile) the lane kernel now, not in the first block a node runs in real time
        self.lanes.start_block(0, 1, 0.0, 0.0, 1, 1)
        self.lanes.run()
        self.members = [LaneMember(self, lane) for lane in range(len(self.pairs))]

    def member(self, lane: int, torque: float = 0.0) -> "LaneMember":
        """A fresh stepper for ``lane`` (its pair at static equilibrium under ``torque`` N m)."""
        self.members[lane] = member = LaneMember(self, lane, torque)
        return member

    def run(self, key: tuple, speed: np.ndarray, torque: np.ndarray) -> None:
        """Every member's block ``key`` = (steps, stride, resync) under the knots ``speed``
        (rad/s) and ``torque`` (N m), from its current state; each result waits in its member."""
        n_steps, stride, resync = key
        lanes = self.lanes
        if resync != lanes.resync:
            raise ValueError(f"resync {resync}: this group steps with {lanes.resync}")
        for lane, m in enumerate(self.members):
            lanes.Y[:, lane] = m.state
            lanes.angle[lane] = m.angle
            lanes.start_block(lane, n_steps, speed, torque, stride, n_steps // stride)
        while any(lanes.active(lane) for lane in range(len(self.members))):
            lanes.run()
        for lane, m in enumerate(self.members):
            m.pending = _LaneResult((key, speed.tobytes(), torque.tobytes()), m.state.copy(), m.angle,
                                    lanes.rows(lane, n_steps // stride), lanes.status(lane), lanes.steps_done(lane),
                                    lanes.Y[:, lane].copy(), float(lanes.angle[lane]))


@dataclass
class _LaneResult:
    """One member's block as its lane computed it, and the state it started from."""

    key: tuple
    start_state: np.ndarray
    start_angle: float
    rows: np.ndarray
    status: int
    done: int
    state: np.ndarray
    angle: float


class LaneMember(Stepper):
    """A :class:`.stepper.Stepper` whose blocks run in one lane of a :class:`LaneGroup`
    (equal to its own Stepper's to rounding: test/test_lanes.py)."""

    def __init__(self, group: LaneGroup, lane: int, torque: float = 0.0):
        super().__init__(group.pairs[lane], torque)
        self.group, self.lane = group, lane
        self.pending: _LaneResult | None = None

    def _kernel(self, n_steps, speed, torque, stride, resync):
        key = ((n_steps, stride, resync), speed.tobytes(), torque.tobytes())
        p = self.pending
        if p is None or p.key != key or p.start_angle != self.angle \
                or not np.array_equal(p.start_state, self.state, equal_nan=True):
            self.group.run(key[0], speed, torque)
            p = self.pending
        self.pending = None
        self.state[:] = p.state
        return p.rows, p.status, p.done, p.angle
