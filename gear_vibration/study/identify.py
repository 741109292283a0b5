"""Identification from what a rig measures: a slow roll under load, then a run-up.

``gear-vibration calibrate FOLDER --static-bag SLOWROLL.mcap --runup-bag RUNUP.mcap --relief long``

The rig measures the transmission error of two shaft encoders (``/rig/measured``, the twin's
``transmission_error``: rb1 thz1 + rb2 thz2 along the line of action, m), with the input
speed and torque (``/rig/speed`` r/min, ``/rig/torque`` N m). A test engineer reads a gear pair
off it in two stages, and so does this module:

(a) **Quasi-static**, from a slow roll at a few torques held steady: in each steady window,
    the loaded static transmission error's mean and mesh-order amplitudes. The model's are
    the static equilibria over one mesh period (:meth:`GearPair.static_state`), so a
    candidate costs no simulation. Fitted: the mesh stiffness scale (``mesh.stiffness_scale``)
    and the relief's amount and length; the mean TE less the backlash is the compliance of
    mesh and bearings in series, its ripple the mesh alone and the relief.
(b) **Dynamic**, from a run-up at one torque: the order track of the first mesh order, fitted
    by the twin's own track, the twin run through the same run-up (the resonance of a loaded
    mesh is not linear: near the peak the relief unloads, the peak leans to lower speeds
    and jumps, and a linear frequency response put the damping 15 % low). Its resonance
    frequencies and peak heights give the bearing stiffness (pair fitted as one: gear 2
    keeps its ratio) and the mesh damping ratio.

Stage (b) needs the mesh that (a) finds, and (a) a little of the bearing stiffness that (b)
finds: each is fitted in turn with the other's fields held (``rounds``). Harmonics are fitted
by least squares on the angle of gear 1 integrated from the speed record, together with both
shafts' orders and the first mesh sidebands, so a window needs no whole number of
revolutions: the eccentricities' once per revolution TE (tens of um, against a ripple of
about 1 um) does not leak into the mesh orders. Residuals are log-ratios; intervals are 95 %
ones in log coordinates (asymmetric in the values): each stage's own, linearized,
s^2 (J^T J)^-1, with the other stage's uncertainty carried in by refitting it with the held
fields moved across their interval (:func:`stage_estimates`; the run-up's are mostly the slow
roll's, carried over). With a housing accelerometer instead of encoders, ``gain`` turns its
signal into TE (m per unit), the one transfer function supported.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from ..config import StudyConfig
from ..errors import UserError
from ..units import RPM

SCALE_FIELD = "mesh.stiffness_scale"
BEARING_FIELD = "supports.bearing_stiffness"
DAMPING_FIELD = "mesh.zeta_m"
STATIC_ORDERS = 2          # mesh orders of the static TE that stage (a) fits
STATIC_SAMPLES = 32        # static equilibria per mesh period of the model
TRACK_MESH_PERIODS = 60    # mesh periods per order-track window of the run-up
CONFIDENCE = 0.95


class IdentificationError(UserError):
    """Recordings that cannot be identified from; the message names the input and what is needed."""


# -- what the rig recorded ---------------------------------------------------------------
@dataclass(frozen=True)
class RigRecord:
    """A recording's speed (rad/s), torque (N m) and measured TE (m), on one clock (s)."""

    source: str
    speed_times: np.ndarray
    speed: np.ndarray
    torque_times: np.ndarray
    torque: np.ndarray
    times: np.ndarray
    signal: np.ndarray

    def rotation(self, times: np.ndarray) -> np.ndarray:
        """Gear 1's rotation (rad) at ``times``: the speed record integrated (trapezoids)."""
        fine = np.union1d(self.speed_times, times)
        w = np.interp(fine, self.speed_times, self.speed)
        total = np.concatenate([[0.0], np.cumsum(np.diff(fine) * 0.5 * (w[1:] + w[:-1]))])
        return np.interp(times, fine, total)


def read_rig_record(bag, *, measured: str = "/rig/measured", speed: str = "/rig/speed",
                    torque: str = "/rig/torque", speed_unit: str = "rpm", gain: float = 1.0) -> RigRecord:
    """The speed, torque and measured signal of ``bag`` (a rosbag2 MCAP); the signal's
    blocks (SampledSignal: ``sample_period``, ``data``) are placed by their header stamp
    (the first sample's time), or end at their log time when it is 0; ``gain`` (SI per unit)."""
    from ..io.bag import BagError, field_array, field_value, iter_decoded, recorded_topics

    speed_scale = {"rpm": RPM, "rad/s": 1.0}.get(speed_unit)
    if speed_scale is None:
        raise IdentificationError(f"speed unit {speed_unit!r}: allowed rpm, rad/s")
    try:
        topics = recorded_topics(bag)
    except FileNotFoundError:
        raise IdentificationError(f"recording {bag}: no such file") from None
    missing = [t for t in (measured, speed, torque) if t not in topics]
    if missing:
        raise IdentificationError(f"recording {bag}: no topic {', '.join(missing)}; it holds {', '.join(topics)}")
    inputs = {speed: ([], []), torque: ([], [])}
    times, values = [], []
    try:
        for topic, t_ns, msg, _ in iter_decoded(bag, {measured, speed, torque}):
            if topic in inputs:
                inputs[topic][0].append(t_ns * 1e-9)
                inputs[topic][1].append(field_value(msg, "data"))
                continue
            x = field_array(msg, "data")
            period = field_value(msg, "sample_period")
            stamp = field_value(msg, "header.stamp.sec") + 1e-9 * field_value(msg, "header.stamp.nanosec")
            first = stamp if stamp > 0 else t_ns * 1e-9 - (x.size - 1) * period
            times.append(first + period * np.arange(x.size))
            values.append(x * gain)
    except BagError as exc:
        raise IdentificationError(f"recording {bag}: {exc}") from None
    if not times or not inputs[speed][0] or not inputs[torque][0]:
        raise IdentificationError(f"recording {bag}: needs samples on {measured}, {speed} and {torque}")
    t0 = min(inputs[speed][0][0], inputs[torque][0][0])
    order = lambda ts, vs: (np.asarray(ts) - t0, np.asarray(vs))  # noqa: E731
    (st, sv), (tt, tv) = order(*inputs[speed]), order(*inputs[torque])
    return RigRecord(str(bag), st, sv * speed_scale, tt, tv, np.concatenate(times) - t0, np.concatenate(values))


def harmonics(times, signal, rotation, orders) -> tuple[float, np.ndarray]:
    """Mean and amplitudes of ``signal`` at ``orders`` of gear 1's ``rotation`` (rad), by
    least squares on cos/sin of each order's angle (no whole number of periods needed)."""
    basis = [np.ones_like(times)]
    for k in orders:
        basis += [np.cos(k * rotation), np.sin(k * rotation)]
    coef, *_ = np.linalg.lstsq(np.column_stack(basis), signal, rcond=None)
    return float(coef[0]), np.hypot(coef[1::2], coef[2::2])


def _orders(z1: int, z2: int, mesh_orders: int) -> list[float]:
    """Mesh orders 1..n first, then the nuisances: both shafts' first two orders and the first
    mesh order's sidebands of each shaft."""
    ratio = z1 / z2
    return ([k * z1 for k in range(1, mesh_orders + 1)] + [1.0, 2.0, ratio, 2 * ratio]
            + [z1 + side for side in (-1.0, 1.0, -ratio, ratio)])


# -- stage (a): the slow roll ----------------------------------------------------------------
@dataclass(frozen=True)
class StaticWindow:
    """A steady window of the slow roll: s from the recording's start, rad/s, N m, m."""

    start: float
    end: float
    speed: float
    torque: float
    mean: float
    orders: np.ndarray


def static_windows(record: RigRecord, z1: int, z2: int, *, tolerance: float = 0.01, settle: float = 0.2,
                   min_duration: float = 0.3) -> list[StaticWindow]:
    """The slow roll's steady windows (speed and torque within ``tolerance``), their first
    ``settle`` s dropped, at least ``min_duration`` s left, with the TE's harmonics."""
    from .measurements import _steady_intervals

    windows = []
    orders = _orders(z1, z2, STATIC_ORDERS)
    speed = (list(record.speed_times), list(record.speed / RPM))  # the band's 1 r/min floor is in r/min
    for a, b in _steady_intervals(speed, (list(record.torque_times), list(record.torque)), tolerance):
        a += settle
        inside = (record.times >= a) & (record.times <= b)
        if b - a < min_duration or inside.sum() < 4 * len(orders):
            continue
        t = record.times[inside]
        mean, amps = harmonics(t, record.signal[inside], record.rotation(t), orders)
        windows.append(StaticWindow(a, b, float(np.median(np.interp(t, record.speed_times, record.speed))),
                                    float(np.median(np.interp(t, record.torque_times, record.torque))),
                                    mean, amps[:STATIC_ORDERS]))
    if not windows:
        raise IdentificationError(f"slow roll {record.source}: no steady window of {settle + min_duration:g} s")
    return windows


def static_te(pair, torque: float) -> tuple[float, np.ndarray]:
    """Mean (m) and mesh-order amplitudes (m) of ``pair``'s loaded static TE at ``torque`` (N m):
    the static equilibria over one mesh period."""
    from ..analysis.spectrum import mesh_order_amplitudes
    from ..core import layout as lay

    angles = np.arange(STATIC_SAMPLES) * pair.geometry.angular_pitch1 / STATIC_SAMPLES
    te = np.array([pair.mesh_outputs(pair.static_state(torque, a), a)[lay.OUT_ATE] for a in angles])
    return float(te.mean()), mesh_order_amplitudes(te, 1.0 / STATIC_SAMPLES, 1.0, STATIC_ORDERS)


# -- stage (b): the run-up -------------------------------------------------------------------
@dataclass(frozen=True)
class OrderTrack:
    """The run-up's first mesh orders per window: s, rad/s, N m, Hz, m."""

    times: np.ndarray
    speed: np.ndarray
    torque: np.ndarray
    mesh_frequency: np.ndarray
    amplitude: np.ndarray      # (windows, 2): mesh orders 1 and 2

    def table(self):
        import pandas as pd

        return pd.DataFrame({"time_s": self.times, "speed_rpm": self.speed / RPM, "torque_nm": self.torque,
                             "mesh_frequency_hz": self.mesh_frequency, "te_order1_m": self.amplitude[:, 0],
                             "te_order2_m": self.amplitude[:, 1]})


def order_track(record: RigRecord, z1: int, z2: int, mesh_periods: int = TRACK_MESH_PERIODS) -> OrderTrack:
    """Mesh orders 1 and 2 of the TE in consecutive windows of ``mesh_periods`` mesh periods."""
    rotation = record.rotation(record.times)
    mesh_turns = rotation * z1 / (2 * math.pi)
    edges = np.arange(mesh_turns[0], mesh_turns[-1], mesh_periods)
    orders = _orders(z1, z2, 2)
    rows = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        inside = (mesh_turns >= lo) & (mesh_turns < hi)
        t = record.times[inside]
        if t.size < 8 * len(orders):
            continue
        _, amps = harmonics(t, record.signal[inside], rotation[inside], orders)
        w = float(np.mean(np.interp(t, record.speed_times, record.speed)))
        rows.append((float(t.mean()), w, float(np.mean(np.interp(t, record.torque_times, record.torque))),
                     z1 * w / (2 * math.pi), amps[0], amps[1]))
    if len(rows) < 8:
        raise IdentificationError(f"run-up {record.source}: {len(rows)} order-track windows; needs 8 or more "
                                  "(a longer or faster run-up)")
    a = np.array(rows)
    return OrderTrack(a[:, 0], a[:, 1], a[:, 2], a[:, 3], a[:, 4:6])


def simulated_record(pair, record: RigRecord, block_duration: float = 0.025) -> RigRecord:
    """What ``pair`` predicts the rig measured: the twin stepped under ``record``'s speed and
    torque (from the static equilibrium at its first values, like the rig's truth), its
    transmission error sampled at the record's rate."""
    from ..twin.twin import OnlineTwin

    rate = 1.0 / float(np.median(np.diff(record.times)))
    twin = OnlineTwin(pair, block_duration, rate, summary_window=block_duration)

    def inputs(t):
        return (float(np.interp(t, record.speed_times, record.speed)),
                float(np.interp(t, record.torque_times, record.torque)))

    twin.start(*inputs(0.0))
    times, values = [], []
    t = 0.0
    while t < record.times[-1]:
        block = twin.advance(*inputs(t + twin.block_duration))
        times.append(t + twin.sample_period * np.arange(1, block.ate.size + 1))
        values.append(np.asarray(block.ate, dtype=np.float64))
        t += twin.block_duration
    return RigRecord("model", record.speed_times, record.speed, record.torque_times, record.torque,
                     np.concatenate(times), np.concatenate(values))


# -- the fit -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class Estimate:
    """One identified value (SI) and its 95 % interval."""

    field: str
    value: float
    low: float
    high: float
    initial: float

    def row(self) -> dict:
        return {"parameter": self.field, "initial": self.initial, "estimate": self.value,
                "ci95_low": self.low, "ci95_high": self.high}


@dataclass(frozen=True)
class Stage:
    """One stage of the identification: the fields it fits (bounds SI) and its log-ratio
    residuals and model predictions at a configuration."""

    name: str
    fields: tuple[str, ...]
    bounds: tuple[tuple[float, float], ...]
    residuals: Callable[[StudyConfig], np.ndarray]
    predict: Callable[[StudyConfig], np.ndarray]


def _value(cfg: StudyConfig, path: str) -> float:
    """A field's value (SI; gear 1's of a pair)."""
    node = cfg.model_dump()
    for p in path.split("."):
        node = node[p]
    return float(node[0] if isinstance(node, (tuple, list)) else node)


def _configured(cfg: StudyConfig, values: dict) -> StudyConfig:
    """``cfg`` with identified values; a pair field is scaled as a whole (gear 2 keeps its ratio)."""
    from ..model.gear_pair import with_changes

    changes = {}
    for path, v in values.items():
        current = cfg.model_dump()
        for p in path.split("."):
            current = current[p]
        changes[path] = (v, v * current[1] / current[0]) if isinstance(current, (tuple, list)) else v
    return with_changes(cfg, changes)


def fit_stage(cfg: StudyConfig, stage: Stage) -> StudyConfig:
    """``cfg`` with ``stage``'s fields fitted (bounded least squares in log coordinates), the others held."""
    from scipy.optimize import least_squares

    lo, hi = np.log(np.array(stage.bounds)).T
    u0 = np.clip(np.log([_value(cfg, f) for f in stage.fields]), lo + 1e-9, hi - 1e-9)

    def at(u):
        return _configured(cfg, dict(zip(stage.fields, np.exp(u))))

    fit = least_squares(lambda u: stage.residuals(at(u)), u0, bounds=(lo, hi), diff_step=1e-3, x_scale=1.0,
                        xtol=1e-6, ftol=1e-8, max_nfev=30)
    return at(fit.x)


def stage_estimates(initial: StudyConfig, cfg: StudyConfig, stages: list[Stage], step: float = 1e-3) -> list[Estimate]:
    """Every stage's fields at ``cfg`` with 95 % intervals that carry the other stages'
    uncertainty, in log coordinates u.

    Stage i alone, the others' fields held: Cov_i = s_i^2 (A_i^T A_i)^-1 with A_i the
    Jacobian of its residuals in its own fields, s_i^2 = r_i.r_i / (n_i - p_i) (n_i residuals,
    p_i fields) (:func:`_own_covariance`). Its estimate moves with the held fields, S_i =
    du_i/du_o, and the recordings are independent, so Cov_i,total = Cov_i + S_i Cov_o S_i^T
    (the two-step estimator's covariance, Murphy & Topel 1985). The run-up's bearing
    stiffness and damping ratio follow the slow roll's stiffness scale and relief length
    almost one for one: their error is the slow roll's, carried over; their own covariance
    (the order track's noise alone) gives intervals a tenth as wide or less, which the truth
    of test_identify lay outside. S_i Cov_o S_i^T is found by refitting stage i with the held
    fields moved along Cov_o's axes (:func:`_carried_variance`), not from derivatives of the
    residuals: the run-up's residuals are rough on the scale of a small step (the loaded
    resonance jumps), and a linearized S moved the damping interval's width by a factor 1.7
    between steps of 0.1 % and 1 %. Nor is the response linear: the relief length at the top
    of its interval puts the damping 15 % lower, at the bottom 3 % higher; the central
    difference takes the symmetric part. Each Cov is scaled by its stage's Student t^2 on n_i - p_i
    degrees of freedom (the slow roll has 3, the run-up some 70), so the carried and the own
    half widths add in quadrature.

    s_i^2 is the residuals' own variance, not inflated for correlation: the order track's
    windows share no samples and the sensor's noise is white, so the windows' errors are
    independent (at the truth of test_identify the lag-1 autocorrelation of the run-up's
    residuals is 0.12, inside the +-0.23 of 72 independent values). The smooth misfit the
    held static fields leave at the estimate (lag 1: 0.49) is their uncertainty, which the
    carried term holds; inflating s_i^2 for it would count it twice.
    """
    scaled = [_own_covariance(cfg, s, step) for s in stages]
    estimates = []
    for i, s in enumerate(stages):
        variance = np.diag(scaled[i]).copy()
        for other, q in zip(stages, scaled):
            if other is not s:
                variance += _carried_variance(cfg, s, other, q)
        for f, h, b in zip(s.fields, np.sqrt(np.clip(variance, 0.0, None)), s.bounds):
            x = math.log(_value(cfg, f))
            estimates.append(Estimate(f, math.exp(x), max(math.exp(x - h), b[0]), min(math.exp(x + h), b[1]),
                                      _value(initial, f)))
    return estimates


def _own_covariance(cfg: StudyConfig, stage: Stage, step: float) -> np.ndarray:
    """t^2 s^2 (A^T A)^-1 of ``stage`` alone at ``cfg`` (log coordinates; A by forward
    differences of ``step``, t Student's 95 % quantile on its degrees of freedom): the square
    of its 95 % half widths on the diagonal."""
    from scipy import stats

    u = np.log([_value(cfg, f) for f in stage.fields])
    r = stage.residuals(cfg)
    A = np.column_stack([(stage.residuals(_configured(cfg, {f: math.exp(u[j] + step)})) - r) / step
                         for j, f in enumerate(stage.fields)])
    dof = max(r.size - u.size, 1)
    t = float(stats.t.ppf(0.5 + CONFIDENCE / 2, dof))
    return t * t * float(r @ r) / dof * np.linalg.pinv(A.T @ A)


def _carried_variance(cfg: StudyConfig, stage: Stage, other: Stage, scaled: np.ndarray) -> np.ndarray:
    """diag(S Q S^T) for ``stage``'s fields, Q = ``scaled`` the other stage's t^2 Cov: with
    Q = sum_k l_k l_k^T (its eigenvectors times the roots of its eigenvalues), ``stage`` is
    refitted with ``other``'s fields at u_o + l_k and at u_o - l_k, and S l_k is half the
    difference of the two estimates (central, over the width of the interval itself)."""
    u_own = np.log([_value(cfg, f) for f in stage.fields])
    u_other = np.log([_value(cfg, f) for f in other.fields])
    lo, hi = np.log(np.array(other.bounds)).T
    eigenvalues, axes = np.linalg.eigh(scaled)
    variance = np.zeros(u_own.size)
    for lam, axis in zip(eigenvalues, axes.T):
        if lam <= 0.0:
            continue
        moved = []
        for sign in (1.0, -1.0):
            held = np.clip(u_other + sign * math.sqrt(lam) * axis, lo, hi)
            refit = fit_stage(_configured(cfg, dict(zip(other.fields, np.exp(held)))), stage)
            moved.append(np.log([_value(refit, f) for f in stage.fields]))
        variance += ((moved[0] - moved[1]) / 2.0) ** 2
    return variance


def static_stage(relief: str, windows: list[StaticWindow], contact_length: float) -> Stage:
    """Stage (a): stiffness scale, relief amount and length from the slow roll's windows; the
    model's (mean TE less backlash, mesh orders) per window from the static equilibria."""
    from ..model.gear_pair import GearPair, with_changes

    def predict(cfg):
        no_eccentricity = with_changes(cfg, {"gear_pair.eccentricity": (0.0, 0.0)})  # fitted out of the data
        pair = GearPair.from_config(no_eccentricity, relief)
        rows = [static_te(pair, w.torque) for w in windows]
        return np.array([[m - cfg.gear_pair.backlash, *o] for m, o in rows])

    def residuals(cfg):
        measured = np.array([[w.mean - cfg.gear_pair.backlash, *w.orders] for w in windows])
        # the mesh orders only: the mean TE carries the backlash, which the shafts' eccentricities
        # move over a revolution (the truth's mean at 500 N m sits 7 % above the static model's)
        return np.log(np.maximum(predict(cfg)[:, 1:], 1e-15) / measured[:, 1:]).ravel()

    return Stage("slow roll", (SCALE_FIELD, f"reliefs.{relief}.amount", f"reliefs.{relief}.length"),
                 ((0.2, 5.0), (1e-6, 2e-4), (2e-4, 0.45 * contact_length)), residuals, predict)


def dynamic_stage(relief: str, record: RigRecord, track: OrderTrack) -> Stage:
    """Stage (b): bearing stiffness and mesh damping ratio from the run-up's order track, each
    candidate's track that of the twin run through the same run-up (near the mesh resonance
    the response is not linear: a relief unloads, the peak leans and jumps)."""
    from ..model.gear_pair import GearPair

    def predict(cfg):
        z1, z2 = cfg.gear_pair.teeth
        predicted = order_track(simulated_record(GearPair.from_config(cfg, relief), record), z1, z2)
        return np.interp(track.times, predicted.times, predicted.amplitude[:, 0])

    def residuals(cfg):
        return np.log(predict(cfg) / track.amplitude[:, 0])

    return Stage("run-up", (BEARING_FIELD, DAMPING_FIELD), ((1e7, 1e11), (1e-3, 0.45)), residuals, predict)


@dataclass
class Identification:
    """The identified configuration, its estimates and what they were fitted to."""

    config: StudyConfig
    estimates: list[Estimate]
    windows: list[StaticWindow] = field(default_factory=list)
    static_model: np.ndarray | None = None     # per window: mean TE less backlash, mesh orders (m)
    track: OrderTrack | None = None
    track_model: np.ndarray | None = None      # the twin's first mesh order at the track's times (m)

    def window_table(self):
        import pandas as pd

        rows = []
        for w, m in zip(self.windows, self.static_model):
            row = {"start_s": w.start, "end_s": w.end, "speed_rpm": w.speed / RPM, "torque_nm": w.torque,
                   "te_mean_m": w.mean, "te_mean_model_m": m[0] + self.config.gear_pair.backlash}
            for k in range(STATIC_ORDERS):
                row[f"te_order{k + 1}_m"], row[f"te_order{k + 1}_model_m"] = w.orders[k], m[k + 1]
            rows.append(row)
        return pd.DataFrame(rows)

    def write(self, folder: Path) -> list[Path]:
        """windows.csv (the slow roll's), order_track.csv (the run-up's), estimates.csv."""
        import pandas as pd

        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        tables = {"estimates.csv": pd.DataFrame([e.row() for e in self.estimates])}
        if self.windows:
            tables["windows.csv"] = self.window_table()
        if self.track is not None:
            tables["order_track.csv"] = self.track.table().assign(te_order1_model_m=self.track_model)
        for name, table in tables.items():
            table.to_csv(folder / name, index=False)
        return [folder / name for name in tables]


def identify(cfg: StudyConfig, relief: str, static: RigRecord | None = None, runup: RigRecord | None = None,
             rounds: int = 1) -> Identification:
    """Both stages from the recordings given (either may be None), each fitted in turn with
    the other's fields held, ``rounds`` times (the slow roll needs the bearing stiffness the
    run-up finds, a little), with intervals that carry each stage's uncertainty into the
    other's fields (:func:`stage_estimates`)."""
    if static is None and runup is None:
        raise IdentificationError("identification needs a slow-roll or a run-up recording")
    if static is not None and cfg.relief(relief).amount == 0.0:
        raise IdentificationError(f"relief {relief!r} has none: the slow roll identifies a relief's amount and length")
    z1, z2 = cfg.gear_pair.teeth
    windows = static_windows(static, z1, z2) if static is not None else []
    track = order_track(runup, z1, z2) if runup is not None else None
    from ..model.geometry import GearGeometry

    contact_length = GearGeometry.from_config(cfg.gear_pair).contact_length
    stages = ([static_stage(relief, windows, contact_length)] if windows else []) + \
             ([dynamic_stage(relief, runup, track)] if track is not None else [])
    fitted = cfg
    for _ in range(rounds):
        for stage in stages:
            fitted = fit_stage(fitted, stage)
    return Identification(fitted, stage_estimates(cfg, fitted, stages), windows,
                          stages[0].predict(fitted) if windows else None, track,
                          stages[-1].predict(fitted) if track is not None else None)


# -- command line ------------------------------------------------------------------------------
def run_identification(args, cfg: StudyConfig, raw: dict, config_path) -> int:
    """``calibrate FOLDER --static-bag ... --runup-bag ...``: identify, write the tables and the config.

    The tables' folder and the identified YAML are checked against the inputs (``config_path``
    and the bags) before any work, and written whole or not at all (io.paths.output_files)."""
    from ..io.paths import output_files

    if args.rounds < 1:
        raise IdentificationError(f"--rounds {args.rounds}: allowed an integer >= 1")
    if not (math.isfinite(args.measured_gain) and args.measured_gain != 0.0):
        raise IdentificationError(f"--measured-gain {args.measured_gain}: allowed a finite, non-zero number")
    cfg.relief(args.relief)
    outputs = {"MEASUREMENTS": args.measurements, "-o": args.output}
    inputs = {"--config": config_path, "--static-bag": args.static_bag, "--runup-bag": args.runup_bag}
    with output_files(outputs, inputs=inputs, folders=("MEASUREMENTS",)) as files:
        records = [read_rig_record(bag, measured=args.measured_topic, speed=args.speed.partition(":")[0],
                                   torque=args.torque.partition(":")[0], speed_unit=args.speed_unit,
                                   gain=args.measured_gain) if bag is not None else None
                   for bag in (args.static_bag, args.runup_bag)]
        result = identify(cfg, args.relief, *records, rounds=args.rounds)
        written = result.write(files["MEASUREMENTS"])
        write_identified_config(result, raw, files["-o"])
    for path in written:
        print(f"wrote {args.measurements / path.name}")
    for e in result.estimates:
        print(f"  {e.field} = {e.value:.5g}  95 % [{e.low:.4g}, {e.high:.4g}] (SI; from {e.initial:.4g})")
    print(f"identified config: {args.output}")
    return 0


def write_identified_config(result: Identification, raw: dict, path: Path) -> Path:
    """The input configuration's content with the identified values (SI numbers), checked by
    loading it back."""
    import copy

    import yaml

    from ..config import load_config

    data = copy.deepcopy(raw)
    dumped = result.config.model_dump()
    for e in result.estimates:
        *parents, leaf = e.field.split(".")
        node, value = data, dumped
        for k in parents:
            node, value = node.setdefault(k, {}), value[k]
        node[leaf] = list(value[leaf]) if isinstance(value[leaf], tuple) else value[leaf]
    lines = ["# Identified by gear-vibration calibrate from a slow roll and a run-up (95 % intervals, SI):"]
    lines += [f"#   {e.field} = {e.value:.6g} [{e.low:.4g}, {e.high:.4g}]" for e in result.estimates]
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n" + yaml.safe_dump(data, sort_keys=False, default_flow_style=None,
                                                             width=120))
    load_config(path)
    return path
