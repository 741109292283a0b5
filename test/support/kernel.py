"""Calling the compiled right-hand side from a test: one place that knows its argument list."""

from __future__ import annotations

import numpy as np

from gear_vibration.core import layout as lay
from gear_vibration.core.kernel import derivatives, nominal_rotation
from gear_vibration.core.mesh import MAX_PAIRS


def evaluate(pair, y, angle: float = 0.0, speed: float = 0.0, torque: float = 0.0):
    """(dy/dt (20,), mesh outputs (layout.NMESH,)) of state ``y`` at gear 1 nominal angle
    ``angle`` (rad), speed (rad/s) and input torque (N m), no angular acceleration."""
    p = pair.params
    rot = np.empty(4)
    nominal_rotation(angle, p, rot)
    dydt = np.empty(lay.NSTATE)
    mesh = np.empty(lay.NMESH)
    derivatives(np.asarray(y, dtype=np.float64), angle, rot, speed, 0.0, torque, p, pair.table.values,
                np.empty(MAX_PAIRS), np.empty(MAX_PAIRS), np.empty(MAX_PAIRS), dydt, mesh)
    return dydt, mesh
