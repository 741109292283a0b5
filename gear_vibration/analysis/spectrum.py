"""Spectra in orders of the mesh frequency."""

from __future__ import annotations

import numpy as np


def mesh_order_amplitudes(signal, sample_period: float, mesh_frequency: float, n_orders: int = 10) -> np.ndarray:
    """Amplitudes (signal units) of mesh orders 1..n_orders of a uniformly sampled signal.

    The record is cut to the largest whole number of mesh periods it holds and each order is
    the projection on exp(-2 pi i k f_mesh t): exact for a periodic signal recorded over whole
    periods (no window, no leakage). Returns zeros when less than one mesh period is given.
    """
    x = np.asarray(signal, dtype=np.float64)
    if mesh_frequency <= 0 or x.size < 2:
        return np.zeros(n_orders)
    per_period = 1.0 / (mesh_frequency * sample_period)
    periods = int(np.floor(x.size / per_period + 1e-9))
    if periods < 1:
        return np.zeros(n_orders)
    n = int(round(periods * per_period))
    x = x[:n] - x[:n].mean()
    t = np.arange(n) * sample_period
    orders = np.arange(1, n_orders + 1)
    phase = np.exp(-2j * np.pi * mesh_frequency * np.outer(orders, t))
    return 2.0 * np.abs(phase @ x) / n
