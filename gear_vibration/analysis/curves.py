"""What an engineer reads off sweep curves: crossings, optima, peaks, resonance speeds."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Crossing:
    """Where curve ``a`` goes from below ``b`` to above it (``rising``) or back, at ``x``."""

    x: float
    a: str
    b: str
    rising: bool  # True: a becomes worse (larger) than b beyond x


def crossings(x, curves: dict, a: str, b: str, min_gap: float = 0.0) -> list[Crossing]:
    """Points where curves[a] and curves[b] cross, by linear interpolation between samples.

    ``min_gap``: ignore crossings where the curves differ by less than this on either side
    (noise between two nearly equal designs is not a critical speed).
    """
    x = np.asarray(x, dtype=float)
    d = np.asarray(curves[a], dtype=float) - np.asarray(curves[b], dtype=float)
    out = []
    for i in range(len(x) - 1):
        d0, d1 = d[i], d[i + 1]
        if not (np.isfinite(d0) and np.isfinite(d1)):
            continue
        if min_gap > 0 and (abs(d0) < min_gap or abs(d1) < min_gap):
            continue
        if d0 == 0.0 and i > 0:
            continue  # counted as the end of the previous interval
        if d0 * d1 < 0 or (d1 == 0.0 and d0 != 0.0):
            xc = x[i] + (x[i + 1] - x[i]) * d0 / (d0 - d1)
            out.append(Crossing(float(xc), a, b, rising=bool(d1 > d0)))
    return out


def minimum(x, y, exclude_below: float | None = None) -> tuple[float, float]:
    """Location and value of the minimum of y(x), refined by a parabola through the lowest
    sample and its neighbours. ``exclude_below`` drops x below it (e.g. zero load)."""
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    keep = np.isfinite(y) & (x >= (exclude_below if exclude_below is not None else -np.inf))
    x, y = x[keep], y[keep]
    i = int(np.argmin(y))
    if 0 < i < len(x) - 1:
        x0, x1, x2 = x[i - 1:i + 2]
        y0, y1, y2 = y[i - 1:i + 2]
        den = (x0 - x1) * (x0 - x2) * (x1 - x2)
        A = (x2 * (y1 - y0) + x1 * (y0 - y2) + x0 * (y2 - y1)) / den
        B = (x2 * x2 * (y0 - y1) + x1 * x1 * (y2 - y0) + x0 * x0 * (y1 - y2)) / den
        if A > 0:
            xv = -B / (2 * A)
            C = y1 - A * x1 * x1 - B * x1
            return float(xv), float(A * xv * xv + B * xv + C)
    return float(x[i]), float(y[i])


def optimum(x, y, exclude_below: float | None = None, rise: float = 0.1):
    """Interior minimum of y(x): (x, y) when y rises by ``rise`` (relative) on both sides of
    it within the range, else None (the curve is flat or falls to an edge: no optimum)."""
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    keep = np.isfinite(y) & (x >= (exclude_below if exclude_below is not None else -np.inf))
    x, y = x[keep], y[keep]
    if len(x) < 3:
        return None
    i = int(np.argmin(y))
    if i == 0 or i == len(x) - 1:
        return None
    if y[:i].max() < (1 + rise) * y[i] or y[i + 1:].max() < (1 + rise) * y[i]:
        return None
    return minimum(x, y)


def peaks(x, y, prominence: float = 0.1) -> list[tuple[float, float]]:
    """Local maxima of y(x) standing out by ``prominence`` (relative to the curve's range)."""
    from scipy.signal import find_peaks

    y = np.asarray(y, dtype=float)
    finite = np.where(np.isfinite(y), y, np.nanmin(y))
    idx, _ = find_peaks(finite, prominence=prominence * (np.nanmax(y) - np.nanmin(y)))
    return [(float(np.asarray(x)[i]), float(y[i])) for i in idx]


def resonance_speeds(frequencies_hz, z1: int, orders=(1, 2, 3), max_speed: float = np.inf) -> list[tuple[float, int, float]]:
    """Speeds n (r/min) where mesh order k meets natural frequency f: k z1 n / 60 = f.

    Returns (speed, order, frequency) sorted by speed, up to ``max_speed``.
    """
    out = []
    for f in frequencies_hz:
        for k in orders:
            n = 60.0 * f / (k * z1)
            if n <= max_speed:
                out.append((float(n), int(k), float(f)))
    return sorted(out)
