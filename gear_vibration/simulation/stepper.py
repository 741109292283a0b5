"""The kernel's block stepper: state and nominal rotation kept between calls, blow-up recovery.

:class:`Stepper` is the streaming driver that the twin (node and replay) and the steady-state
driver (:mod:`.steady_state`) advance the kernel with.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..core import layout as lay
from ..core.kernel import WORK_SIZE, run_block
from ..model.gear_pair import GearPair


@dataclass
class BlockResult:
    """Outputs of one kernel block: ``rows`` (n, layout.NOUT) sampled every ``sample_period`` s."""

    rows: np.ndarray
    sample_period: float
    status: int
    blown_up: bool = False


class Stepper:
    """Advances a gear pair block by block, keeping state and nominal rotation between calls.

    Parameters
    ----------
    pair : GearPair
    torque : float
        Input torque (N m) of the initial static equilibrium.
    dt : float, optional
        RK4 step (s); default ``pair.dt``.
    """

    def __init__(self, pair: GearPair, torque: float = 0.0, dt: float | None = None):
        self.pair = pair
        self.dt = float(dt or pair.dt)
        self.angle = 0.0
        self.time = 0.0
        self.blowups = 0
        self.state = pair.static_state(torque, 0.0)
        self._last_torque = torque
        self._work = np.empty(WORK_SIZE)

    def step(self, n_steps: int, speed, torque, stride: int = 1, resync: int = 512) -> BlockResult:
        """Advance ``n_steps`` steps under gear 1 speed (rad/s) and input torque (N m).

        ``speed`` and ``torque`` are scalars or arrays of knots spaced n_steps / (len - 1)
        steps apart (a whole number). ``resync``: steps between exact re-evaluations of the
        nominal rotation (see core.kernel.run_block). On a blow-up the state is reset to the
        static equilibrium at the current torque and the block's remaining samples are NaN:
        the caller sees and counts it.
        """
        speed = np.atleast_1d(np.asarray(speed, dtype=np.float64))
        torque = np.atleast_1d(np.asarray(torque, dtype=np.float64))
        for knots in (speed, torque):
            if knots.size > 1 and n_steps % (knots.size - 1):
                raise ValueError(f"{knots.size} knots do not divide {n_steps} steps evenly")
        rows, status, done, angle = self._kernel(n_steps, speed, torque, stride, resync)
        self.angle = angle
        self.time += n_steps * self.dt
        self._last_torque = float(torque[-1])
        blown = status == lay.STATUS_BLOWUP
        if blown:
            self.blowups += 1
            self.state = self.pair.static_state(self._last_torque, self.angle)
            # The remainder of the block is skipped in time, not replayed.
            self.angle = (self.angle + float(np.mean(speed)) * (n_steps - done) * self.dt) % self.pair.params[lay.WRAP1]
        return BlockResult(rows=rows, sample_period=self.dt * stride, status=int(status), blown_up=blown)

    def _kernel(self, n_steps: int, speed: np.ndarray, torque: np.ndarray, stride: int, resync: int):
        """The kernel's block from the state (in place): (rows, status, steps done, end angle)."""
        rows = np.full((n_steps // stride, lay.NOUT), np.nan)
        status, done, _, angle = run_block(self.state, self.angle, speed, torque, self.dt, n_steps, stride,
                                           self.pair.params, self.pair.table.values, rows, self._work, resync)
        return rows, status, done, angle
