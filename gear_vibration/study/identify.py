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

Stage (a) needs the bearing stiffness that (b) finds and (b) the mesh that (a) finds, so the
two alternate (``rounds``). Harmonics are fitted by least squares on the angle of gear 1
integrated from the speed record, together with both shafts' orders and the first mesh
sidebands, so a window needs no whole number of revolutions: the eccentricities' once per
revolution TE (tens of um, against a ripple of about 1 um) does not leak into the mesh orders.
Residuals are log-ratios; intervals are linearized 95 % ones, s^2 (J^T J)^-1 with the
residual variance s^2, in log coordinates (asymmetric in the values). With a housing
accelerometer instead of encoders, ``gain`` turns its signal into TE (m per unit), the one
transfer function supported.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..config import StudyConfig
from ..errors import UserError
from ..units import RPM

SCALE_FIELD = "mesh.stiffness_scale"
BEARING_FIELD = "supports.bearing_stiffness"
DAMPING_FIELD = "mesh.damping_ratio"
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


def _fit_log(residuals, fields: list[str], initial: list[float], bounds: list[tuple[float, float]]) -> list[Estimate]:
    """Bounded least squares of ``residuals(values)`` in log coordinates; linearized intervals."""
    from scipy import stats
    from scipy.optimize import least_squares

    lo, hi = np.log([b[0] for b in bounds]), np.log([b[1] for b in bounds])
    u0 = np.clip(np.log(initial), lo + 1e-9, hi - 1e-9)
    fit = least_squares(lambda u: residuals(np.exp(u)), u0, bounds=(lo, hi), diff_step=1e-3, x_scale=1.0,
                        xtol=1e-6, ftol=1e-8, max_nfev=30)
    dof = max(fit.fun.size - len(u0), 1)
    s2 = float(fit.fun @ fit.fun) / dof
    cov = s2 * np.linalg.pinv(fit.jac.T @ fit.jac)
    half = float(stats.t.ppf(0.5 + CONFIDENCE / 2, dof)) * np.sqrt(np.clip(np.diag(cov), 0.0, None))
    return [Estimate(f, float(math.exp(u)), float(math.exp(max(u - h, l))), float(math.exp(min(u + h, t))), v0)
            for f, u, h, l, t, v0 in zip(fields, fit.x, half, lo, hi, initial)]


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


def fit_static(cfg: StudyConfig, relief: str, windows: list[StaticWindow]) -> tuple[list[Estimate], np.ndarray]:
    """Stage (a): stiffness scale, relief amount and length; returns the estimates and the
    model's (mean, orders) per window at them."""
    from ..model.gear_pair import GearPair, with_changes

    base = with_changes(cfg, {"gear_pair.eccentricity": (0.0, 0.0)})  # a shaft order, fitted out of the data
    backlash = cfg.gear_pair.backlash
    fields = [SCALE_FIELD, f"reliefs.{relief}.amount", f"reliefs.{relief}.length"]
    rel = cfg.relief(relief)
    if rel.amount == 0.0:
        raise IdentificationError(f"relief {relief!r} has none: stage (a) identifies a relief's amount and length")
    measured = np.array([[w.mean - backlash, *w.orders] for w in windows])
    contact = _contact_length(cfg)

    def model(values):
        pair = GearPair.from_config(_configured(base, dict(zip(fields, values))), relief)
        rows = [static_te(pair, w.torque) for w in windows]
        return np.array([[m - backlash, *o] for m, o in rows])

    def residuals(values):
        return np.log(np.maximum(model(values), 1e-15) / measured).ravel()

    estimates = _fit_log(residuals, fields, [cfg.mesh.stiffness_scale, rel.amount, rel.length],
                         [(0.2, 5.0), (1e-6, 2e-4), (2e-4, 0.45 * contact)])
    return estimates, model([e.value for e in estimates])


def _contact_length(cfg: StudyConfig) -> float:
    from ..model.geometry import GearGeometry

    return GearGeometry.from_config(cfg.gear_pair).contact_length


def fit_dynamic(cfg: StudyConfig, relief: str, record: RigRecord, track: OrderTrack) -> tuple[list[Estimate], np.ndarray]:
    """Stage (b): bearing stiffness and mesh damping ratio from the run-up's order track,
    each candidate's track that of the twin run through the same run-up (near the mesh
    resonance the response is not linear: a relief unloads, the peak leans and jumps);
    returns the estimates and the model's track at them."""
    from ..model.gear_pair import GearPair

    fields = [BEARING_FIELD, DAMPING_FIELD]
    z1, z2 = cfg.gear_pair.teeth
    measured = np.log(track.amplitude[:, 0])

    def model(values):
        pair = GearPair.from_config(_configured(cfg, dict(zip(fields, values))), relief)
        predicted = order_track(simulated_record(pair, record), z1, z2)
        return np.interp(track.times, predicted.times, predicted.amplitude[:, 0])

    estimates = _fit_log(lambda v: np.log(model(v)) - measured, fields,
                         [cfg.supports.bearing_stiffness[0], cfg.mesh.damping_ratio], [(1e7, 1e11), (1e-3, 0.45)])
    return estimates, model([e.value for e in estimates])


@dataclass
class Identification:
    """Both stages' estimates, the identified configuration and what they were fitted to."""

    config: StudyConfig
    static: list[Estimate]
    dynamic: list[Estimate]
    windows: list[StaticWindow] = field(default_factory=list)
    static_model: np.ndarray | None = None
    track: OrderTrack | None = None
    track_model: np.ndarray | None = None

    @property
    def estimates(self) -> list[Estimate]:
        return self.static + self.dynamic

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
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        written = []
        if self.windows:
            written.append(folder / "windows.csv")
            self.window_table().to_csv(written[-1], index=False)
        if self.track is not None:
            table = self.track.table()
            table["te_order1_model_m"] = self.track_model
            written.append(folder / "order_track.csv")
            table.to_csv(written[-1], index=False)
        written.append(folder / "estimates.csv")
        import pandas as pd

        pd.DataFrame([e.row() for e in self.estimates]).to_csv(written[-1], index=False)
        return written


def identify(cfg: StudyConfig, relief: str, static: RigRecord | None = None, runup: RigRecord | None = None,
             rounds: int = 2) -> Identification:
    """Both stages from the recordings given (either may be None), alternated ``rounds`` times."""
    if static is None and runup is None:
        raise IdentificationError("identification needs a slow-roll or a run-up recording")
    z1, z2 = cfg.gear_pair.teeth
    windows = static_windows(static, z1, z2) if static is not None else []
    track = order_track(runup, z1, z2) if runup is not None else None
    result = Identification(cfg, [], [], windows, None, track, None)
    for _ in range(rounds if static is not None and runup is not None else 1):
        if windows:
            result.static, result.static_model = fit_static(result.config, relief, windows)
            result.config = _configured(result.config, {e.field: e.value for e in result.static})
        if track is not None:
            result.dynamic, result.track_model = fit_dynamic(result.config, relief, runup, track)
            result.config = _configured(result.config, {e.field: e.value for e in result.dynamic})
    return result


# -- command line ------------------------------------------------------------------------------
def add_identify_options(parser) -> None:
    """``calibrate``'s options for identification from a slow roll and a run-up."""
    g = parser.add_argument_group(
        "from a slow roll and a run-up (rosbag2 MCAP; MEASUREMENTS is then the folder the windows, "
        "order track and estimates are written to)")
    g.add_argument("--static-bag", type=Path, default=None, help="slow roll at a few steady torques")
    g.add_argument("--runup-bag", type=Path, default=None, help="run-up at one torque through the mesh resonance")
    g.add_argument("--measured-topic", default="/rig/measured", help="SampledSignal topic of the encoder TE")
    g.add_argument("--measured-gain", type=float, default=1.0,
                   help="signal x gain = TE in m (e.g. a housing accelerometer's calibrated transfer)")
    g.add_argument("--rounds", type=int, default=2, help="alternations of the two stages")


def run_identification(args, cfg: StudyConfig, raw: dict) -> int:
    """``calibrate FOLDER --static-bag ... --runup-bag ...``: identify, write the tables and the config."""
    if args.rounds < 1:
        raise IdentificationError(f"--rounds {args.rounds}: allowed an integer >= 1")
    if not (math.isfinite(args.measured_gain) and args.measured_gain != 0.0):
        raise IdentificationError(f"--measured-gain {args.measured_gain}: allowed a finite, non-zero number")
    cfg.relief(args.relief)
    records = [read_rig_record(bag, measured=args.measured_topic, speed=args.speed.partition(":")[0],
                               torque=args.torque.partition(":")[0], speed_unit=args.speed_unit,
                               gain=args.measured_gain) if bag is not None else None
               for bag in (args.static_bag, args.runup_bag)]
    result = identify(cfg, args.relief, *records, rounds=args.rounds)
    for path in result.write(args.measurements):
        print(f"wrote {path}")
    write_identified_config(result, raw, args.output)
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
