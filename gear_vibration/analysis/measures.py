"""What a test rig measures, as the twin predicts it: one list of channels for every output.

The kernel's rows (layout.OUT_*) hold, besides the mesh force, the quantities a rig can
compare with: the angular transmission error as a pair of shaft encoders reports it
(rb1 thz1 + rb2 thz2 along the line of action), the elastic mesh deflection and the force on
each bearing (what load cells, or accelerometers through the housing, see). Summaries, sweep
tables and messages carry the mesh-order amplitudes of each of these.
"""

from __future__ import annotations

import numpy as np

from ..core import layout as lay
from .spectrum import mesh_order_amplitudes

# name: (kernel output column, SI unit)
RIG_CHANNELS = {
    "force": (lay.OUT_FORCE, "N"),
    "ate": (lay.OUT_ATE, "m"),
    "deflection": (lay.OUT_DEFLECTION, "m"),
    "bearing_x1": (lay.OUT_BEARING_X1, "N"),
    "bearing_y1": (lay.OUT_BEARING_Y1, "N"),
    "bearing_x2": (lay.OUT_BEARING_X2, "N"),
    "bearing_y2": (lay.OUT_BEARING_Y2, "N"),
}


def ate_angle(ate, base_radius2: float):
    """Angular transmission error (m along the line of action) as gear 2's angle (rad)."""
    return np.asarray(ate) / base_radius2


def channel_orders(channels: dict, sample_period: float, mesh_frequency: float, n_orders: int) -> dict:
    """Mesh-order amplitudes (each channel's unit) of orders 1..n_orders of every channel."""
    names = list(channels)
    amplitudes = mesh_order_amplitudes(np.vstack([np.asarray(channels[k], dtype=np.float64) for k in names]),
                                       sample_period, mesh_frequency, n_orders)
    return dict(zip(names, amplitudes))


def rig_statistics(channels: dict) -> dict:
    """Mean, peak-to-peak and rms about the mean (SI) of each rig channel but the force."""
    out = {}
    for name, values in channels.items():
        if name == "force":
            continue
        v = np.asarray(values, dtype=np.float64)
        out[f"{name}_mean"] = float(np.mean(v))
        out[f"{name}_p2p"] = float(np.ptp(v))
        out[f"{name}_rms"] = float(np.std(v))
    return out
