"""Spectra in orders of the mesh frequency."""

from __future__ import annotations

import functools

import numpy as np


def mesh_order_amplitudes(signal, sample_period: float, mesh_frequency: float, n_orders: int = 10) -> np.ndarray:
    """Amplitudes (signal units) of mesh orders 1..n_orders of a uniformly sampled signal.

    The record is cut to the largest whole number of mesh periods it holds and each order is
    the projection on exp(-2 pi i k f_mesh t): exact for a periodic signal recorded over whole
    periods (no window, no leakage). Returns zeros when less than one mesh period is given.
    A 2-D ``signal`` (channels, samples) gives one row of amplitudes per channel, sharing the
    projection (one complex exponential per sample, its powers for the higher orders).
    """
    x = np.asarray(signal, dtype=np.float64)
    shape = x.shape[:-1] + (n_orders,)
    if mesh_frequency <= 0 or x.shape[-1] < 2:
        return np.zeros(shape)
    per_period = 1.0 / (mesh_frequency * sample_period)
    periods = int(np.floor(x.shape[-1] / per_period + 1e-9))
    if periods < 1:
        return np.zeros(shape)
    n = int(round(periods * per_period))
    x = x[..., :n] - x[..., :n].mean(axis=-1, keepdims=True)
    kept = n * n_orders <= _KEPT_PHASES  # a summary's window, not a sweep's long record
    phase = (_kept_phases if kept else _phases)(n, sample_period, mesh_frequency, n_orders)
    # einsum's own loop, not a BLAS product (x @ phase.T): multithreaded BLAS leaves its
    # threads spinning for a while after each call, and a twin calls this every summary, so
    # they would take a core from the kernel (a replay used 1.7 cores instead of 1.0)
    return 2.0 * np.abs(np.einsum("...n,kn->...k", x, phase)) / n


_KEPT_PHASES = 200_000  # complex values (3.2 MB) at most in a table kept for the next call


def _phases(n: int, sample_period: float, mesh_frequency: float, n_orders: int) -> np.ndarray:
    """exp(-2 pi i k f_mesh t) for k = 1..n_orders at n samples (read-only)."""
    base = np.exp(-2j * np.pi * mesh_frequency * (np.arange(n) * sample_period))
    phase = np.empty((n_orders, n), dtype=np.complex128)
    phase[0] = base
    for k in range(1, n_orders):
        phase[k] = phase[k - 1] * base
    phase.flags.writeable = False
    return phase


# The members of an ensemble and a summary's two calls (force, the rig channels) ask for the
# same table: computing it was a third of a summary, and a summary block of 8 members took
# 11 ms more than a plain one.
_kept_phases = functools.lru_cache(maxsize=4)(_phases)
