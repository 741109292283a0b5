"""Measured vs predicted vibration: order tracking over the summary window, residuals, alarm.

The twin predicts a signal (mesh force, DTE, ...) that a rig sensor measures. Comparing the
two sample by sample is hopeless (the twin's rotation angle is not the machine's, and the
speed changes in a run-up); comparing their **mesh-order spectra** over the same revolutions
is not:

* **Angle.** Gear 1's angle ``theta(t)`` is the integral of the measured speed over time.
  The predicted samples go on the angle the twin turned through (the speed it was driven
  with: the measured speed, first-order hold over each block, exactly as the twin ramps
  it); the measured samples on the angle of the speed samples at their sample times (their
  stamps when the speed messages carry a header, e.g. sensor_msgs/JointState; else their
  receive times), linear between samples: a tachometer of the machine. A constant offset
  between the two angles changes phases only; a steady drift (a speed that arrives late) is
  followed (:func:`_speed_offset`).
* **Window.** The twin's summary window on the timeline (clock time), cut to the common span
  of both signals and then to the largest whole number ``R`` of gear 1 revolutions in it.
* **Orders.** In gear 1 shaft orders ``q`` (mesh order ``k`` is ``q = k z1``), each signal's
  complex amplitude is its Fourier integral over the ``R`` revolutions in the angle domain,
  ``c_q = 1/(pi R) * sum_i (x_i - mean) exp(-i q theta_i) dtheta_i`` with ``dtheta_i =
  omega(t_i) dt``: the angle resampling done as an exact quadrature over the samples, so
  there is no interpolation loss, and for a signal periodic in angle over whole revolutions
  the orders do not leak into each other whatever the speed did. Amplitudes and phases are
  those of the whole span, coherent over the ``R`` revolutions (see
  :attr:`OrderSpectrum.amplitudes` for why not an rms over revolutions). The orders used are
  the mesh orders ``k = 1..mesh_orders`` and their sidebands ``k z1 +- s``, ``s =
  1..residual_sidebands`` (modulation at the gear 1 shaft frequency: eccentricity, a damaged
  tooth; each order once). Orders above 0.4 of either signal's sample rate at the window's
  top speed are left out (aliasing).
* **Noise floor.** Sensor noise adds its power to every measured order's. It is estimated at
  the off orders between the compared ones (:func:`off_orders`, :func:`noise_power`) and taken
  out of the measured powers, so that a small order is compared at its own size, not at the
  noise's (docs/residuals.md).
* **Residual.** ``|A_meas - A_pred| / |A_pred|`` over the orders (relative rms), split into
  the mesh orders and the sidebands (same denominator, so ``residual^2 = mesh^2 +
  sideband^2``); per order the ratio ``A_meas / A_pred`` and the magnitude-squared coherence
  over the ``R`` one-revolution segments (1: the two signals keep a fixed phase relation at
  that order; a constant angle offset between the twin and the machine does not lower it).
* **Alarm.** :class:`ResidualAlarm`: WARN above ``residual_warn``, ERROR above
  ``residual_error``, with hysteresis (raise after ``raise_after`` windows above, clear after
  ``clear_after`` windows below ``clear_ratio`` times the threshold).
* **Band alarm** (``residual_alarm: band``, an ensemble twin): every member's prediction is
  order-tracked as the nominal's, on the same angle; per order the members' 5th and 95th
  percentile amplitudes (:data:`~.ensemble.PERCENTILES`) make the band, widened each side by
  the measurement's uncertainty, ``sqrt(2 P)`` for the measured power ``P`` at the off orders
  near the order (:func:`band_margin`). The **exceedance** is the rms over the orders of how
  far each measured amplitude falls outside its widened band, in widths of that band
  (:func:`band_exceedance`; 0 inside), and the alarm follows it with ``band_warn``,
  ``band_error`` and the same hysteresis.

**Timing of measured samples.** A block of samples whose message carries a header stamp is
placed at the stamp (time of its first sample) plus ``i * sample_period``; without one, the
receive time is the time of its last sample. The receive time decides, as for speed and
torque, which twin block takes the samples (:class:`~.timeline.Timeline`, kind MEASURED), so
the replay of a recording reproduces the node's residuals exactly.

No ROS here: the node and the replay feed :class:`ResidualTracker` with the timeline's plans
and the twin's blocks.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from ..analysis.indicators import RunIndicators
from ..errors import UserError
from ..units import unit_factor
from .ensemble import PERCENTILES

# Twin outputs a measured signal can stand for: name -> (Block attribute, SI unit). A new twin
# output (angular transmission error, bearing forces) is one line here.
OUTPUTS = {
    "mesh_force": ("force", "N"),
    "dte": ("dte", "m"),
    "mesh_stiffness": ("stiffness", "N/m"),
    # what a rig measures (analysis/measures.py RIG_CHANNELS)
    "transmission_error": ("ate", "m"),         # shaft encoders, along the line of action
    "transmission_error_angle2": ("ate_angle2", "rad"),  # the same as gear 2's angle
    "mesh_deflection": ("deflection", "m"),
    "bearing_force_x1": ("bearing_x1", "N"),   # load cells at gear 1's and gear 2's bearings
    "bearing_force_y1": ("bearing_y1", "N"),
    "bearing_force_x2": ("bearing_x2", "N"),
    "bearing_force_y2": ("bearing_y2", "N"),
}

MIN_REVOLUTIONS = 2      # coherence needs at least two one-revolution segments
NYQUIST_MARGIN = 0.4     # orders above this fraction of a sample rate are left out
MIN_COVERAGE = 0.98      # measured samples must cover this share of the analysed span
OK, WARN, ERROR, STALE = 0, 1, 2, 3  # diagnostic levels (diagnostic_msgs/DiagnosticStatus)
NO_MEASURED_DATA = "no measured data in the window"  # Residual.reason of a silent sensor
ALARMS = ("threshold", "band")  # what the alarm follows: the residual, or the exceedance of the ensemble's band


def si_scale(output: str, unit: str, gain: float = 1.0) -> float:
    """Factor from a sensor's raw values (``unit`` after ``gain``: any unit of the output's
    quantity, read by :func:`~gear_vibration.units.unit_factor`) to the SI unit of ``output``."""
    if output not in OUTPUTS:
        raise UserError(f"measured output {output!r}: allowed {', '.join(OUTPUTS)}")
    factor = unit_factor(unit, OUTPUTS[output][1], "measured unit", output)
    if not math.isfinite(gain) or gain == 0.0:
        raise UserError(f"measured gain {gain!r}: allowed a finite, non-zero number")
    return gain * factor


@dataclass(frozen=True)
class MeasuredBlock:
    """Samples of the measured signal: clock times (s) and values (SI)."""

    times: np.ndarray
    values: np.ndarray


def measured_block(values, receive_time: float, sample_period: float = 0.0, stamp: float | None = None,
                   scale: float = 1.0) -> MeasuredBlock:
    """The samples of one message, timed by the module's rule: the header ``stamp`` (s, time of
    the first sample) if there is one (> 0), else ``receive_time`` (s) is the last sample's;
    ``sample_period`` (s) apart. Non-finite samples are dropped."""
    x = np.asarray(values, dtype=np.float64).ravel() * scale
    n = x.size
    if n > 1 and not sample_period > 0.0:
        raise UserError(f"{n} samples in one message need a sample period > 0 s, got {sample_period!r}")
    first = stamp if stamp is not None and stamp > 0.0 else receive_time - (n - 1) * sample_period
    t = first + np.arange(n) * sample_period
    keep = np.isfinite(x)
    return MeasuredBlock(times=t[keep], values=x[keep])


@dataclass(frozen=True)
class OrderSpectrum:
    """Complex order amplitudes of one signal: ``coefficients`` over the whole span (signal
    units), ``segments`` (R, n_orders) one revolution each."""

    coefficients: np.ndarray
    segments: np.ndarray

    @property
    def amplitudes(self) -> np.ndarray:
        """Order amplitudes (signal units) over the whole span: ``|coefficients|``.

        Coherent over the R revolutions, not the rms of the one-revolution ``segments``: a
        segment's edges fall between samples, so each segment's rectangle quadrature leaks a
        strong order (the mesh order) into every other by about its amplitude / samples per
        revolution, by an amount that changes with where the edges fall; and white noise adds
        its power per order to each segment's, a bias that averaging segments' powers never
        removes. Over the whole span the edge leakage is R times smaller and the noise power per
        order is 1/R of a segment's (docs/residuals.md, "Why coherent"). A slow drift of the
        tracked angle (a speed that arrives late) would shrink a coherent average:
        :func:`compare` follows it first (:func:`_speed_offset`)."""
        return np.abs(self.coefficients)

    @property
    def segment_rms(self) -> np.ndarray:
        """Rms over the one-revolution segments (signal units): insensitive to a phase drift."""
        return np.sqrt(np.mean(np.abs(self.segments) ** 2, axis=0))


def angle_spectrum(theta, values, dtheta, start: float, revolutions: int, shaft_orders) -> OrderSpectrum:
    """Order amplitudes of samples at gear 1 angles ``theta`` (rad), each standing for the angle
    step ``dtheta`` (rad), over ``revolutions`` whole revolutions from angle ``start``.

    ``c_q = 1/(pi R) sum (x - mean) exp(-i q theta) dtheta``: the Fourier integral over the
    revolutions (amplitude A of ``A cos(q theta + phi)`` is ``|c_q|``, phase ``arg c_q = phi``).
    """
    theta = np.asarray(theta, dtype=np.float64)
    x = np.asarray(values, dtype=np.float64)
    w = np.asarray(dtheta, dtype=np.float64)
    span = 2.0 * math.pi * revolutions
    inside = (theta >= start) & (theta < start + span)
    theta, x, w = theta[inside] - start, x[inside], w[inside]
    q = np.asarray(shaft_orders, dtype=np.float64)
    if x.size == 0:
        zeros = np.zeros(q.size, complex)
        return OrderSpectrum(zeros, np.zeros((revolutions, q.size), complex))
    x = x - np.sum(x * w) / np.sum(w)
    order = np.argsort(theta, kind="stable")  # the angle only grows where the speed is positive
    theta, xw = theta[order], (x * w)[order]
    rev = np.minimum((theta / (2.0 * math.pi)).astype(np.int64), revolutions - 1)
    first = np.searchsorted(rev, np.arange(revolutions), side="left")
    last = np.searchsorted(rev, np.arange(revolutions), side="right")
    segments = np.zeros((revolutions, q.size), complex)
    for j, rotor in _rotors(theta, q):
        running = np.concatenate([[0.0], np.cumsum(xw * rotor)])
        segments[:, j] = (running[last] - running[first]) / math.pi  # one revolution each
    return OrderSpectrum(segments.sum(axis=0) / revolutions, segments)


def _rotors(theta, q):
    """``(j, exp(-i q_j theta))`` for each order, in increasing order: each from the one before
    times ``exp(-i (q_j - q_prev) theta)`` (one product per sample, not an exponential; the
    steps between neighbouring orders are few and computed once each)."""
    steps = {}
    rotor, previous = None, None
    for j in np.argsort(q, kind="stable"):
        if rotor is None:
            rotor = np.exp(-1j * q[j] * theta)
        elif q[j] != previous:
            d = float(q[j] - previous)
            if d not in steps:
                steps[d] = np.exp(-1j * d * theta)
            rotor = rotor * steps[d]
        previous = q[j]
        yield j, rotor


def coherence(a: OrderSpectrum, b: OrderSpectrum) -> np.ndarray:
    """Magnitude-squared coherence per order over the one-revolution segments (0..1)."""
    cross = np.abs(np.sum(a.segments * np.conj(b.segments), axis=0)) ** 2
    power = np.sum(np.abs(a.segments) ** 2, axis=0) * np.sum(np.abs(b.segments) ** 2, axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(power > 0, cross / np.where(power > 0, power, 1.0), 0.0)


def order_set(z1: int, mesh_orders: int, sidebands: int):
    """Shaft orders of gear 1 compared, and which of them are sidebands: mesh order k is
    shaft order k z1, its sidebands k z1 +- s (s = 1..sidebands); an order that is a sideband
    of two mesh orders (sidebands >= z1 / 2) is compared once. ``sidebands`` >= z1 / 2 compares
    every shaft order from z1 - sidebands up to mesh_orders z1 + sidebands."""
    orders = sorted({k * z1 + s for k in range(1, mesh_orders + 1) for s in range(-sidebands, sidebands + 1)
                     if k * z1 + s > 0})
    q = np.asarray(orders, dtype=np.int64)
    return q, q % z1 != 0


def off_orders(orders, revolutions: int) -> np.ndarray:
    """Orders between the compared ones that hold no signal periodic in gear 1's angle: q + d
    with d = (R // 2) / R (1/2 for an even R). Over R whole revolutions they are orthogonal to
    every integer order, so what a measured signal has there is noise (and whatever is not
    periodic in gear 1's angle): the noise floor's estimate (:func:`noise_power`)."""
    q = np.asarray(orders, dtype=np.float64)
    d = (revolutions // 2) / revolutions
    return np.unique(np.concatenate([q - 1.0 + d, q + d]))


NOISE_BAND = 8.5  # orders each side over which an order's noise power is averaged


def noise_power(measured_off: np.ndarray, predicted_off: np.ndarray, off, orders) -> np.ndarray:
    """Expected noise power (signal units^2) in each of ``orders``' amplitudes: the measured
    signal's power at the off orders ``off`` less the prediction's there (what the twin itself
    has between the orders, e.g. gear 2's orders in a window that is not whole hunting
    periods), averaged over the off orders within NOISE_BAND of each order (a local floor:
    coloured noise), never below 0."""
    excess = np.abs(measured_off) ** 2 - np.abs(predicted_off) ** 2
    off, q = np.asarray(off, dtype=np.float64), np.asarray(orders, dtype=np.float64)
    near = np.abs(off[None, :] - q[:, None]) <= NOISE_BAND
    total = near @ excess
    return np.maximum(total / np.maximum(near.sum(axis=1), 1), 0.0)


@dataclass
class Residual:
    """Measured vs predicted over one window (see the module docstring); SI."""

    end: float                   # s, clock time at the end of the summary window
    output: str
    unit: str
    valid: bool
    window: float = 0.0          # s analysed
    revolutions: int = 0
    speed: float = 0.0           # rad/s, mean over the analysed span
    measured_samples: int = 0
    orders: np.ndarray = field(default_factory=lambda: np.zeros(0))  # mesh orders
    sideband: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    measured: np.ndarray = field(default_factory=lambda: np.zeros(0))    # amplitudes, unit
    predicted: np.ndarray = field(default_factory=lambda: np.zeros(0))
    measured_phase: np.ndarray = field(default_factory=lambda: np.zeros(0))   # rad
    predicted_phase: np.ndarray = field(default_factory=lambda: np.zeros(0))
    coherence: np.ndarray = field(default_factory=lambda: np.zeros(0))
    noise: np.ndarray = field(default_factory=lambda: np.zeros(0))  # measured noise amplitude per order, unit
    residual: float = 0.0
    mesh_residual: float = 0.0
    sideband_residual: float = 0.0
    coherence_mean: float = 0.0
    level: int = OK              # after the alarm's hysteresis
    alarm: str = "threshold"     # what the level follows: threshold (residual) or band (exceedance)
    # the ensemble's band of the predicted amplitudes (unit, per order; empty without members)
    band_members: int = 0        # members in the band (nominal included; a blown-up one left out)
    band_low: np.ndarray = field(default_factory=lambda: np.zeros(0))     # 5th percentile
    band_median: np.ndarray = field(default_factory=lambda: np.zeros(0))  # 50th
    band_high: np.ndarray = field(default_factory=lambda: np.zeros(0))    # 95th
    band_margin: np.ndarray = field(default_factory=lambda: np.zeros(0))  # widening for the noise, each side
    exceedance: float = 0.0      # band widths, rms over the orders: measured outside the widened band (0 inside)
    mesh_exceedance: float = 0.0      # the same sum over the mesh orders only (same count of orders)
    sideband_exceedance: float = 0.0  # ... over the sidebands; exceedance^2 = mesh^2 + sideband^2
    orders_outside: int = 0      # orders whose measured amplitude is outside the widened band
    reason: str = ""             # why the window has no residual (valid False)
    # the measured signal's condition indicators over the window: gear -> analysis.indicators.Indicators
    indicators: dict = field(default_factory=dict)

    @property
    def alarm_value(self) -> float | None:
        """The figure the alarm compares with its thresholds: the exceedance in band mode, else
        the residual; None for a window without one (not valid, or no band)."""
        if not self.valid or (self.alarm == "band" and self.band_members == 0):
            return None
        return self.exceedance if self.alarm == "band" else self.residual

    @property
    def ratio(self) -> np.ndarray:
        a_m, a_p = self.measured, self.predicted
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(a_p > 0, a_m / np.where(a_p > 0, a_p, 1.0), 0.0)


def _rotation(t_k, w_k):
    """Gear 1's angle (rad, 0 at t_k[0]) and speed (rad/s) as functions of clock time, for a
    speed linear between the knots (t_k s, w_k rad/s): the integral in closed form."""
    theta_k = np.concatenate([[0.0], np.cumsum(0.5 * (w_k[1:] + w_k[:-1]) * np.diff(t_k))])

    def angle(t):
        i = np.clip(np.searchsorted(t_k, t, side="right") - 1, 0, t_k.size - 2)
        h = t - t_k[i]
        slope = (w_k[i + 1] - w_k[i]) / (t_k[i + 1] - t_k[i])
        return theta_k[i] + w_k[i] * h + 0.5 * slope * h * h

    return angle, lambda t: np.interp(t, t_k, w_k)


def _knots(times, speeds):
    """Speed knots in strictly increasing time (a later sample at the same time wins)."""
    t, w = np.asarray(times, dtype=np.float64), np.asarray(speeds, dtype=np.float64)
    order = np.argsort(t, kind="stable")
    t, w = t[order], w[order]
    keep = np.append(np.diff(t) > 0, True)
    return t[keep], w[keep]


def compare(end: float, window: float, speed_knots, predicted, measured, *, z1: int, mesh_orders: int,
            sidebands: int, output: str, unit: str, measured_speed=None, members=None) -> Residual:
    """Order-track both signals over the window ``[end - window, end]`` (clock s).

    ``speed_knots``: (clock times, gear 1 speeds rad/s) of the speed the twin ran at, linear
    between knots: the predicted signal's angle. ``measured_speed``: (sample times, speeds) of
    the measured speed, the measured signal's angle (a tachometer); None: the twin's knots.
    ``predicted``, ``measured``: (times s, values SI, sample period s). ``members``: an
    ensemble's predictions (rows, SI) at the predicted times, the nominal's first: the
    residual then carries their band and the measured amplitudes' exceedance of it.
    """
    t_k, w_k = _knots(*speed_knots)
    (t_p, x_p, sp_p), (t_m, x_m, sp_m) = predicted, measured
    def invalid(reason: str) -> Residual:
        return Residual(end=end, output=output, unit=unit, valid=False, reason=reason)

    start = max(end - window, t_k[0] if t_k.size else end)
    sel_p = (t_p >= start) & (t_p <= end)
    sel_m = (t_m >= start) & (t_m <= end)
    if sel_m.sum() < 2:
        return invalid(NO_MEASURED_DATA)
    if sel_p.sum() < 2 or t_k.size < 2:
        return invalid("no prediction in the window")
    t_p, x_p, t_m, x_m = t_p[sel_p], x_p[sel_p], t_m[sel_m], x_m[sel_m]
    members = None if members is None else np.asarray(members, dtype=np.float64)[:, sel_p]
    lo, hi = max(t_p[0], t_m[0]), min(t_p[-1], t_m[-1])
    if hi <= lo:
        return invalid("the measured and predicted samples do not overlap")
    angle_p, speed_p = _rotation(t_k, w_k)
    angle_m, speed_m = angle_p, speed_p
    if measured_speed is not None:
        t_s, w_s = _knots(*measured_speed)
        if t_s.size >= 2 and t_s[0] <= lo and t_s[-1] >= hi:
            angle_m, speed_m = _rotation(t_s, w_s)
    th_lo, th_hi = angle_p(np.array([lo, hi]))
    thm_lo, thm_hi = angle_m(np.array([lo, hi]))
    revolutions = int(math.floor(min(th_hi - th_lo, thm_hi - thm_lo) / (2.0 * math.pi) + 1e-9))
    if revolutions < MIN_REVOLUTIONS:
        return invalid(f"fewer than {MIN_REVOLUTIONS} revolutions in the window")
    q, side = order_set(z1, mesh_orders, sidebands)
    top_speed = float(np.max(speed_p(np.linspace(lo, hi, 64))))
    f_limit = NYQUIST_MARGIN / max(sp_p, sp_m)
    keep = q * top_speed / (2.0 * math.pi) < f_limit
    q, side = q[keep], side[keep]
    if q.size == 0:
        return invalid("no mesh order below the sample rates' limit")
    off = off_orders(q, revolutions)
    off = off[off * top_speed / (2.0 * math.pi) < f_limit]
    both = np.concatenate([q, off])  # one pass over the samples for the orders and the off orders
    th_p, th_m = angle_p(t_p), angle_m(t_m)
    spec_p = angle_spectrum(th_p, x_p, speed_p(t_p) * sp_p, th_lo, revolutions, both)
    spec_m = angle_spectrum(th_m, x_m, speed_m(t_m) * sp_m, thm_lo, revolutions, both)
    grid = np.linspace(lo, hi, 2049)
    theta_grid = angle_p(grid)
    mid_times = np.interp(th_lo + 2.0 * math.pi * (np.arange(revolutions) + 0.5), theta_grid, grid)
    offset = _speed_offset(spec_m, spec_p, q, side, mid_times)
    if offset:
        # the machine turns faster than the tracked angle by a steady offset: follow it
        th_m = th_m + offset * (t_m - lo)
        spec_m = angle_spectrum(th_m, x_m, (speed_m(t_m) + offset) * sp_m, thm_lo, revolutions, both)
    spec_p, spec_p_off = _split(spec_p, q.size)
    spec_m, spec_m_off = _split(spec_m, q.size)
    noise = noise_power(spec_m_off.coefficients, spec_p_off.coefficients, off, q)
    # the measured amplitudes without their expected noise power: unbiased in power
    a_p, a_m = spec_p.amplitudes, np.sqrt(np.maximum(spec_m.amplitudes ** 2 - noise, 0.0))
    norm = math.sqrt(float(np.sum(a_p**2)))
    diff2 = (a_m - a_p) ** 2
    coh = coherence(spec_m, spec_p)
    # clock time at the end of the whole revolutions (the angle inverted on a fine grid)
    t_hi = float(np.interp(th_lo + 2.0 * math.pi * revolutions, theta_grid, grid))
    n_meas = int(np.sum((th_m >= thm_lo) & (th_m < thm_lo + 2.0 * math.pi * revolutions)))
    if norm <= 0.0:
        return invalid("nothing predicted at the orders compared")
    if n_meas * sp_m < MIN_COVERAGE * (t_hi - lo):
        return invalid("measured samples missing in the window (a lost message)")
    # the band's margin: all the measured signal holds between the orders (noise, and what is
    # not periodic in gear 1's angle, e.g. gear 2's orders), not only its excess over the twin's
    band = {} if members is None else _band_fields(
        [angle_spectrum(th_p, x, speed_p(t_p) * sp_p, th_lo, revolutions, q).amplitudes for x in members],
        a_m, noise_power(spec_m_off.coefficients, np.zeros(off.size), off, q), norm, side)
    return Residual(
        end=end, output=output, unit=unit, valid=True, window=t_hi - lo, revolutions=revolutions,
        speed=2.0 * math.pi * revolutions / (t_hi - lo), measured_samples=n_meas,
        orders=q / z1, sideband=side, measured=a_m, predicted=a_p, measured_phase=np.angle(spec_m.coefficients),
        predicted_phase=np.angle(spec_p.coefficients), coherence=coh, noise=np.sqrt(noise),
        residual=math.sqrt(float(diff2.sum())) / norm,
        mesh_residual=math.sqrt(float(diff2[~side].sum())) / norm,
        sideband_residual=math.sqrt(float(diff2[side].sum())) / norm,
        coherence_mean=float(np.sum(coh * a_p**2) / np.sum(a_p**2)), **band,
    )


def band_margin(noise_power) -> np.ndarray:
    """How far (signal units) the band is widened each side for the measurement's noise of
    power ``noise_power`` per order (signal units^2): ``sqrt(2 N)``. :func:`compare` gives it
    the measured power at the off orders near each order, whole (:func:`noise_power` against
    zero): sensor noise and whatever else the measured signal holds that is not periodic in
    gear 1's angle (gear 2's orders leak into gear 1's over a window that is not whole hunting
    periods, in the measured and the predicted signal alike but not with the same phases).

    Under a strong order, complex noise of power N moves the amplitude by its in-phase part,
    standard deviation ``sqrt(N / 2)``: ``sqrt(2 N)`` is two of them (one side 97.7 %). Where
    the order holds no signal, the noise-subtracted amplitude ``sqrt(|c|^2 - N)`` exceeds
    ``sqrt(2 N)`` when ``|c|^2 > 3 N``, with probability ``exp(-3)`` = 5 % (|c|^2 is
    exponential with mean N). Either way a measured amplitude within the band is taken out of
    it by noise alone in 2 to 5 % of orders, and then by little."""
    return np.sqrt(2.0 * np.maximum(np.asarray(noise_power, dtype=np.float64), 0.0))


BAND_FLOOR = 1e-3  # a band width below this share of the prediction's rms-sum is taken as this wide


def band_exceedance(measured, low, high, margin, norm: float) -> tuple[float, np.ndarray]:
    """Exceedance of the band (dimensionless) and each order's distance outside it (band widths).

    Per order the distance ``d`` (signal units) of the ``measured`` amplitude outside the
    widened band ``[low - margin, high + margin]`` (0 inside), in units of that band's width
    ``w = high - low + 2 margin``; the exceedance is the rms of ``d / w`` over the orders.
    Counted in widths, an order the members agree on (a narrow band: a sideband of a healthy
    pair) and one they spread over (a mesh order whose amplitude the uncertain stiffness
    moves) weigh by how improbable the measured amplitude is under the band, not by their
    size. ``w`` is at least :data:`BAND_FLOOR` times ``norm`` (the rms-sum of the nominal
    predicted amplitudes): the order tracking's own resolution (the same signal sampled
    otherwise compares to 2e-3, test_residual.py), so that a noise-free measurement and
    members that agree do not make an infinite exceedance of a rounding."""
    measured = np.asarray(measured, dtype=np.float64)
    d = np.maximum(np.maximum(measured - (high + margin), (low - margin) - measured), 0.0)
    width = np.maximum(high - low + 2.0 * margin, BAND_FLOOR * norm)
    widths = d / width
    return math.sqrt(float(np.mean(widths**2))) if d.size else 0.0, widths


def _band_fields(member_amplitudes, measured, noise, norm: float, side) -> dict:
    """The band fields of a :class:`Residual`: the members' :data:`PERCENTILES` of each order's
    amplitude (a member whose prediction is not finite, a blown-up block, left out), the
    noise margin, the exceedance of the measured amplitudes, split into the mesh orders and
    the sidebands (``side``) over the same count of orders: exceedance^2 = mesh^2 + sideband^2."""
    amplitudes = np.asarray(member_amplitudes, dtype=np.float64)
    amplitudes = amplitudes[np.all(np.isfinite(amplitudes), axis=1)]
    if amplitudes.shape[0] == 0:
        return {}
    low, median, high = np.percentile(amplitudes, PERCENTILES, axis=0)
    margin = band_margin(noise)
    exceedance, widths = band_exceedance(measured, low, high, margin, norm)
    mesh, sideband = (math.sqrt(float(np.sum(widths[sel] ** 2)) / widths.size) for sel in (~side, side))
    return dict(band_members=int(amplitudes.shape[0]), band_low=low, band_median=median, band_high=high,
                band_margin=margin, exceedance=exceedance, mesh_exceedance=mesh, sideband_exceedance=sideband,
                orders_outside=int(np.sum(widths > 0.0)))


def _split(spec: OrderSpectrum, n: int) -> tuple[OrderSpectrum, OrderSpectrum]:
    """The first ``n`` orders of a spectrum and the rest."""
    return (OrderSpectrum(spec.coefficients[:n], spec.segments[:, :n]),
            OrderSpectrum(spec.coefficients[n:], spec.segments[:, n:]))


def _speed_offset(measured: OrderSpectrum, predicted: OrderSpectrum, q, side, mid_times) -> float:
    """Steady speed offset (rad/s) of the machine's angle against the tracked one.

    The speed reaches the twin a few ms late, so in a run-up the tracked angle falls behind
    the machine's by acceleration x lag x time. The strongest mesh order shows it as a phase
    that drifts linearly in time against the prediction, revolution after revolution; the
    least-squares slope of that phase over the revolutions' mid-times (s) gives the offset.
    Nothing is corrected with fewer than three revolutions, or when the order does not keep
    a phase relation (a revolution-to-revolution phase step above 2 rad).
    """
    mesh = np.flatnonzero(~side)
    if mesh.size == 0 or measured.segments.shape[0] < 3:
        return 0.0
    i = mesh[np.argmax(predicted.segment_rms[mesh])]
    phase = np.unwrap(np.angle(measured.segments[:, i] * np.conj(predicted.segments[:, i])))
    if np.abs(np.diff(phase)).max() > 2.0:
        return 0.0
    slope = float(np.polyfit(np.asarray(mid_times) - mid_times[0], phase, 1)[0])  # rad/s of order q[i]
    return slope / float(q[i])


class ResidualAlarm:
    """OK / WARN / ERROR from the residual of each window, with hysteresis.

    A level is raised once the residual has been above its threshold for ``raise_after``
    windows in a row, and lowered once it has been below ``clear_ratio`` times that threshold
    for ``clear_after`` windows in a row; a residual between the two (the dead band) keeps the
    level. Windows without a residual (None) change nothing.
    """

    def __init__(self, warn: float, error: float, clear_ratio: float = 0.8, raise_after: int = 2,
                 clear_after: int = 2, what: str = "residual"):
        if not 0.0 < warn < error:
            raise UserError(f"{what} thresholds warn {warn!r}, error {error!r}: allowed 0 < warn < error")
        if not 0.0 < clear_ratio <= 1.0:
            raise UserError(f"residual clear ratio {clear_ratio!r}: allowed 0 < ratio <= 1")
        self.thresholds = (warn, error)
        self.clear_ratio = clear_ratio
        self.raise_after, self.clear_after = max(1, raise_after), max(1, clear_after)
        self.level = OK
        self._above = 0   # windows in a row above the next level's threshold
        self._below = 0   # windows in a row below the current level's clear threshold
        self.raised = 0   # times a level was raised

    def update(self, residual: float | None) -> int:
        if residual is None or not math.isfinite(residual):
            return self.level
        warn, error = self.thresholds
        target = ERROR if residual > error else WARN if residual > warn else OK
        if target > self.level:
            self._above += 1
            self._below = 0
            if self._above >= self.raise_after:
                self.level, self._above = target, 0
                self.raised += 1
            return self.level
        self._above = 0
        if self.level > OK and residual < self.clear_ratio * self.thresholds[self.level - 1]:
            self._below += 1
            if self._below >= self.clear_after:
                # down to the level the residual is in (ERROR may clear to WARN or to OK)
                self.level = WARN if self.level == ERROR and residual > warn else OK
                self._below = 0
        else:
            self._below = 0
        return self.level


class ResidualTracker:
    """Keeps the window's predicted and measured samples and the speed the twin ran at; after
    each summary it compares them (:func:`compare`) and runs the alarm.

    Fed by the node and the replay alike with ``(plan, block, summary)`` in block order.
    """

    def __init__(self, *, z1: int, output: str, unit: str, mesh_orders: int, sidebands: int,
                 alarm: ResidualAlarm, block_duration: float, window: float, measured_sample_period: float = 0.0,
                 z2: int | None = None, alarm_mode: str = "threshold"):
        if output not in OUTPUTS:
            raise UserError(f"measured output {output!r}: allowed {', '.join(OUTPUTS)}")
        if alarm_mode not in ALARMS:
            raise UserError(f"residual alarm {alarm_mode!r}: allowed {' or '.join(ALARMS)}")
        self.alarm_mode = alarm_mode  # band: every block must carry its ensemble's members (block.members)
        self.z1, self.output, self.unit = z1, output, unit
        self.attribute = OUTPUTS[output][0]
        self.mesh_orders, self.sidebands = mesh_orders, sidebands
        self.alarm = alarm
        self.block_duration = block_duration
        self.keep = window + 2.0 * block_duration  # s of history beyond the newest block
        self.measured_sample_period = measured_sample_period
        self._knots = deque()      # (clock time s, speed rad/s)
        self._predicted = deque()  # (times, values) per block
        self._measured = deque()   # MeasuredBlock
        self._speeds = deque()     # (sample time s, speed rad/s): the measured signal's tachometer
        self._origin = None
        self.last: Residual | None = None
        self.windows = 0
        self.silent = 0  # windows in a row without measured data
        # with gear 2's teeth: the measured signal's condition indicators too, window by window
        self.indicators = RunIndicators(z1, z2) if z2 is not None else None

    def add(self, plan, block, summary: dict | None) -> Residual | None:
        """One twin block (and the summary after it, if any); the residual when one was due."""
        if block.blown_up or plan.join is not None or plan.origin != self._origin:
            # a new segment, a skip ahead or a reset state: the angle history starts again
            self._knots.clear()
            self._predicted.clear()
            self._origin = plan.origin
        end = plan.origin + block.end_time
        if not self._knots:
            start_speed = plan.join[0] if plan.join is not None else block.speed
            self._knots.append((end - self.block_duration, start_speed))
        self._knots.append((end, block.speed))
        if not block.blown_up:
            n = len(block.force)
            times = plan.origin + block.start_time + np.arange(n) * block.sample_period
            self._predicted.append((times, np.asarray(getattr(block, self.attribute), dtype=np.float64),
                                    block.sample_period, self._member_values(block)))
        self._measured.extend(plan.measured)
        self._speeds.extend(plan.speeds)
        self._trim(end)
        if summary is None:
            return None
        result = self.compare(end, summary["window"])
        if self.indicators is not None:
            result.indicators = self.indicators.add(*self.measured_window(end, summary["window"]))
        result.alarm = self.alarm_mode
        result.level = self.alarm.update(result.alarm_value)
        self.last = result
        self.windows += 1
        self.silent = self.silent + 1 if result.reason == NO_MEASURED_DATA else 0
        return result

    def status(self, topic: str) -> tuple[int, str]:
        """The diagnostic level and message of the last window: the alarm's words for a
        residual; STALE (not OK: nothing was compared) while no measured data arrives on ``topic``."""
        r, level = self.last, self.alarm.level
        if r is None:
            return level, "no residual yet"
        if self.silent:
            return STALE, f"no measured data on {topic} in the last {self.silent} windows: nothing compared"
        if not r.valid:
            return level, f"no residual in the last window ({r.reason})"
        if self.alarm_mode == "band":
            return level, {OK: "measured within the ensemble's band",
                           WARN: "measured outside the ensemble's band (band_warn)",
                           ERROR: "measured far outside the ensemble's band (band_error)"}[level]
        return level, {OK: "measured matches the twin", WARN: "measured departs from the twin (residual_warn)",
                       ERROR: "measured departs far from the twin (residual_error)"}[level]

    def _member_values(self, block) -> np.ndarray | None:
        """In band mode, every member's samples of the compared output (rows, SI; the nominal's
        first; NaN for a member whose block blew up: left out of the band); else None."""
        if self.alarm_mode != "band":
            return None
        members = getattr(block, "members", None)
        if not members:
            raise UserError("residual_alarm band: the twin is no ensemble (its blocks carry no members); "
                            "allowed: ensemble >= 2, or residual_alarm threshold")
        rows = np.full((len(members), len(block.force)), np.nan)
        for i, m in enumerate(members):
            if not m.blown_up:
                rows[i] = getattr(m, self.attribute)
        return rows

    def compare(self, end: float, window: float) -> Residual:
        knots = np.asarray(self._knots, dtype=np.float64).reshape(-1, 2)
        if self._predicted:
            t_p = np.concatenate([p[0] for p in self._predicted])
            x_p = np.concatenate([p[1] for p in self._predicted])
            sp_p = self._predicted[-1][2]
            members = np.concatenate([p[3] for p in self._predicted], axis=1) if self.alarm_mode == "band" else None
        else:
            t_p = x_p = np.zeros(0)
            sp_p = self.block_duration
            members = None
        t_m, x_m = self._measured_samples()
        sp_m = self.measured_sample_period or (float(np.median(np.diff(t_m))) if t_m.size > 1 else sp_p)
        speeds = np.asarray(self._speeds, dtype=np.float64).reshape(-1, 2)
        return compare(end, window, (knots[:, 0], knots[:, 1]), (t_p, x_p, sp_p), (t_m, x_m, sp_m), z1=self.z1,
                       mesh_orders=self.mesh_orders, sidebands=self.sidebands, output=self.output, unit=self.unit,
                       measured_speed=(speeds[:, 0], speeds[:, 1]) if len(speeds) >= 2 else None, members=members)

    def _measured_samples(self) -> tuple[np.ndarray, np.ndarray]:
        """The measured samples held, (times s, values SI), in time order."""
        if not self._measured:
            return np.zeros(0), np.zeros(0)
        t = np.concatenate([m.times for m in self._measured])
        x = np.concatenate([m.values for m in self._measured])
        order = np.argsort(t, kind="stable")
        return t[order], x[order]

    def measured_window(self, end: float, window: float):
        """The measured samples of the ``window`` s up to ``end`` (s) and the measured speed's
        samples around it: (times s, values SI, speed times s, speeds rad/s), for the condition
        indicators (analysis/indicators.py); the speeds are the twin's knots without a tachometer."""
        t, x = self._measured_samples()
        inside = (t > end - window) & (t <= end)
        speeds = np.asarray(self._speeds or self._knots, dtype=np.float64).reshape(-1, 2)
        return t[inside], x[inside], speeds[:, 0], speeds[:, 1]

    def _trim(self, end: float) -> None:
        oldest = end - self.keep
        while len(self._knots) > 2 and self._knots[1][0] < oldest:
            self._knots.popleft()
        while self._predicted and self._predicted[0][0][-1] < oldest:
            self._predicted.popleft()
        while self._measured and (self._measured[0].times.size == 0 or self._measured[0].times[-1] < oldest):
            self._measured.popleft()
        while len(self._speeds) > 2 and self._speeds[1][0] < oldest:
            self._speeds.popleft()


def build_tracker(settings, twin, measured_sample_period: float = 0.0) -> ResidualTracker:
    """The residual tracker of ``twin`` as ``settings`` (:class:`~.settings.TwinSettings`) ask:
    the node, the replay and the tests build it here, so that they compare the same way."""
    band = settings.residual_alarm == "band"
    warn, error = (settings.band_warn, settings.band_error) if band else (settings.residual_warn, settings.residual_error)
    alarm = ResidualAlarm(warn, error, settings.residual_clear, settings.residual_raise_after,
                          settings.residual_clear_after, what="band" if band else "residual")
    return ResidualTracker(z1=twin.pair.geometry.z1, output=settings.measured_output,
                           unit=OUTPUTS[settings.measured_output][1], mesh_orders=twin.n_orders,
                           sidebands=settings.residual_sidebands, alarm=alarm, block_duration=twin.block_duration,
                           window=settings.summary_window,
                           measured_sample_period=measured_sample_period, z2=twin.pair.geometry.z2,
                           alarm_mode=settings.residual_alarm)
