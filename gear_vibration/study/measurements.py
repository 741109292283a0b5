"""Rig measurements for a calibration: a table of operating points, read from a file or
extracted from a recording.

The table has one row per steady operating point: ``speed_rpm`` (gear 1, r/min),
``torque_nm`` (input torque, N m), optionally ``relief`` (a design of the config), and one
or more measured columns named exactly as the sweep table's columns (``p2p_force_n``,
``dte_rms_m``, ``order1_n``, ...: whatever :data:`gear_vibration.study.sweep.COLUMNS`
holds), each in the sweep table's units, with an optional ``<column>_sigma`` (the same
units; its standard uncertainty). An empty cell means "not measured at this point".

From a recording (rosbag2 MCAP), :func:`extract_steady_windows` finds the windows in which
speed and torque hold still, drops their first ``settle`` seconds (the transient), and
reduces a measured signal over the rest to the column's statistic (peak-to-peak, rms about
the mean, mean, or the amplitude of a mesh order), so that the table compares like with
like with the model's steady-state summaries.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from ..errors import UserError
from ..twin.settings import SETTINGS
from .sweep import COLUMNS

POINT_COLUMNS = ("relief", "speed_rpm", "torque_nm")
# Sweep columns that describe the run, not the gear pair's response.
RUN_COLUMNS = ("steady", "settle_time_s", "status")
# Written by the extraction from a recording, for the reader; not fitted.
WINDOW_COLUMNS = ("t_start_s", "t_end_s")
STATISTICS = ("mean", "p2p", "rms", "order<k>")


class MeasurementError(UserError):
    """Measurements that cannot be used; the message names the input, the value and what is allowed."""


def measurable_columns() -> list[str]:
    """The sweep table's response columns: what a measurement table may hold."""
    return [c for c in COLUMNS if c not in POINT_COLUMNS and c not in RUN_COLUMNS]


@dataclass
class Measurements:
    """Operating points (``points``: relief, speed_rpm, torque_nm) and what was measured there.

    ``values`` and ``sigma`` are (points, columns) arrays in the sweep table's units; NaN in
    ``values``: not measured; NaN in ``sigma``: no uncertainty given (a relative residual).
    """

    source: str
    points: pd.DataFrame
    columns: list[str]
    values: np.ndarray
    sigma: np.ndarray
    ignored: list[str]

    def __len__(self) -> int:
        return len(self.points)


def read_table(path) -> pd.DataFrame:
    path = Path(path)
    if not path.exists():
        raise MeasurementError(f"measurements {path}: no such file")
    try:
        if path.suffix.lower() in (".parquet", ".pq"):
            return pd.read_parquet(path)
        return pd.read_csv(path)
    except Exception as exc:  # pandas and pyarrow raise many unrelated types
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise MeasurementError(f"measurements {path}: cannot be read as {'Parquet' if path.suffix.lower() in ('.parquet', '.pq') else 'CSV'} ({first})") from None


def measurements_from_table(table: pd.DataFrame, source: str, relief: str = "none") -> Measurements:
    """Validate a measurement table (see the module docstring) into :class:`Measurements`."""
    missing = [c for c in ("speed_rpm", "torque_nm") if c not in table.columns]
    if missing:
        raise MeasurementError(f"measurements {source}: missing column {', '.join(missing)}; "
                               f"columns there: {', '.join(map(str, table.columns)) or '(none)'}")
    if len(table) == 0:
        raise MeasurementError(f"measurements {source}: no rows")
    measurable = measurable_columns()
    columns = [c for c in table.columns if c in measurable]
    if not columns:
        raise MeasurementError(f"measurements {source}: no measured column; allowed (the sweep table's): "
                               f"{', '.join(measurable)}")
    sigma_names = {f"{c}_sigma" for c in measurable}
    ignored = [str(c) for c in table.columns if c not in columns and c not in POINT_COLUMNS
               and c not in WINDOW_COLUMNS and c not in sigma_names]
    orphans = [s for s in table.columns if s in sigma_names and s[: -len("_sigma")] not in columns]
    if orphans:
        raise MeasurementError(f"measurements {source}: {', '.join(orphans)} without the measured column")

    def numeric(name):
        try:
            return pd.to_numeric(table[name], errors="raise").to_numpy(dtype=np.float64)
        except (TypeError, ValueError):
            bad = next(v for v in table[name] if not _is_number(v))
            raise MeasurementError(f"measurements {source}: column {name} holds {bad!r}, not a number") from None

    speed, torque = numeric("speed_rpm"), numeric("torque_nm")
    # the node's limits (twin/settings.py): no point the twin would reject is fitted
    for name, v, high, unit in (("speed_rpm", speed, SETTINGS["max_speed"].high, "r/min"),
                                ("torque_nm", torque, SETTINGS["max_torque"].high, "N m")):
        bad = np.flatnonzero(~np.isfinite(v) | (v < 0) | (v > high))
        if bad.size:
            raise MeasurementError(f"measurements {source}: {name} = {float(v[bad[0]]):.6g} in row {bad[0] + 1}; "
                                   f"allowed 0 .. {high:g} {unit}")
    reliefs = table["relief"].astype(str).to_numpy() if "relief" in table.columns else np.full(len(table), relief)
    values = np.column_stack([numeric(c) for c in columns])
    bad = np.argwhere(np.isinf(values))  # an empty cell (NaN) is "not measured"; inf is no measurement
    if bad.size:
        row, j = bad[0]
        raise MeasurementError(f"measurements {source}: {columns[j]} = {float(values[row, j]):g} in row {row + 1}; "
                               "allowed a finite value, or an empty cell (not measured)")
    # every response column is a magnitude (peak-to-peak, rms, an order's amplitude, a mean
    # force at a positive torque) or a fraction of the window
    for j, c in enumerate(columns):
        high = 1.0 if c.endswith("_fraction") else math.inf
        bad = np.flatnonzero((values[:, j] < 0) | (values[:, j] > high))
        if bad.size:
            allowed = "0 .. 1 (a fraction)" if high == 1.0 else "≥ 0 (a magnitude), or an empty cell (not measured)"
            raise MeasurementError(f"measurements {source}: {c} = {float(values[bad[0], j]):.6g} in row {bad[0] + 1}; "
                                   f"allowed {allowed}")
    sigma = np.full_like(values, np.nan)
    for j, c in enumerate(columns):
        if f"{c}_sigma" in table.columns:
            s = numeric(f"{c}_sigma")
            bad = np.flatnonzero(np.isfinite(values[:, j]) & ~(np.isfinite(s) & (s > 0)))
            if bad.size:
                raise MeasurementError(f"measurements {source}: {c}_sigma = {float(s[bad[0]])!r} in row {bad[0] + 1}; "
                                       "allowed: a finite value > 0")
            sigma[:, j] = s
        zero = np.flatnonzero(np.isfinite(values[:, j]) & (values[:, j] == 0) & ~np.isfinite(sigma[:, j]))
        if zero.size:
            raise MeasurementError(f"measurements {source}: {c} = 0 in row {zero[0] + 1} has no relative scale; "
                                   f"give a {c}_sigma column")
    if not np.isfinite(values).any():
        raise MeasurementError(f"measurements {source}: every measured cell is empty")
    points = pd.DataFrame({"relief": reliefs, "speed_rpm": speed, "torque_nm": torque})
    return Measurements(source, points, columns, values, sigma, ignored)


def read_measurements(path, relief: str = "none", name=None) -> Measurements:
    """Read a CSV or Parquet measurement table; ``relief``: the design of rows without one;
    ``name``: what the messages call it (default ``path``; a table read from its temporary
    file is named as the user named it)."""
    return measurements_from_table(read_table(path), str(name or path), relief)


def _is_number(v) -> bool:
    try:
        float(v)
        return True
    except (TypeError, ValueError):
        return False


# -- from a recording ---------------------------------------------------------------------
@dataclass(frozen=True)
class Measure:
    """``COLUMN=TOPIC:FIELD[@STAT]``: a measured signal and the sweep column it yields.

    A numeric field is a value per message (default statistic: its mean over the window,
    i.e. the message already carries the column's quantity); an array field is a block of
    uniformly sampled signal (default statistic from the column's name: ``p2p`` for
    ``p2p_*``, ``rms`` for ``*_rms_*``, ``mean`` for ``mean_*``, ``order<k>`` for ``order<k>_*``).
    """

    column: str
    topic: str
    field: str
    stat: str | None

    @classmethod
    def parse(cls, spec: str) -> "Measure":
        column, eq, source = spec.partition("=")
        if not eq or not column or not source.startswith("/"):
            raise MeasurementError(f"--measure {spec!r}: expected COLUMN=/TOPIC[:FIELD][@STAT], "
                                   "e.g. p2p_force_n=/rig/measured:mesh_force")
        source, _, stat = source.partition("@")
        topic, _, path = source.partition(":")
        if column not in measurable_columns():
            raise MeasurementError(f"--measure {spec!r}: {column!r} is not a sweep column; allowed: "
                                   f"{', '.join(measurable_columns())}")
        if stat and not _valid_stat(stat):
            raise MeasurementError(f"--measure {spec!r}: statistic {stat!r}; allowed: {', '.join(STATISTICS)}")
        return cls(column, topic, path or "data", stat or None)

    def statistic(self, array: bool) -> str:
        if self.stat:
            return self.stat
        if not array:
            return "mean"
        m = re.match(r"order(\d+)_", self.column)
        if m:
            return f"order{m.group(1)}"
        if self.column.startswith("p2p_") or "_p2p" in self.column:
            return "p2p"
        if "_rms" in self.column or self.column.startswith("rms_"):
            return "rms"
        if self.column.startswith("mean_") or "_mean" in self.column:
            return "mean"
        raise MeasurementError(f"--measure {self.column}=...: cannot tell the statistic of {self.column!r} "
                               f"from its name; add @STAT ({', '.join(STATISTICS)})")


def _valid_stat(stat: str) -> bool:
    return stat in ("mean", "p2p", "rms") or re.fullmatch(r"order[1-9]\d*", stat) is not None


def reduce_signal(x: np.ndarray, stat: str, sample_period: float | None, mesh_frequency: float) -> float:
    """The statistic of a signal as the sweep table defines it (see simulation.steady_state.summarize)."""
    from ..analysis.spectrum import mesh_order_amplitudes

    if x.size == 0:
        return float("nan")
    if stat == "mean":
        return float(np.mean(x))
    if stat == "p2p":
        return float(np.ptp(x))
    if stat == "rms":
        return float(np.std(x))  # about the mean, like dte_rms_m
    k = int(stat[len("order"):])
    if sample_period is None:
        raise MeasurementError(f"statistic {stat} needs a sampled signal (an array field with a sample period)")
    if x.size * sample_period * mesh_frequency < 1.0:
        return float("nan")
    return float(mesh_order_amplitudes(x, sample_period, mesh_frequency, k)[k - 1])


@dataclass
class _Series:
    times: list
    values: list  # floats (numeric field) or arrays (array field)
    periods: list  # sample period of each array message (s)


def _period_value(sample_period: str | None) -> float | None:
    """``--sample-period`` as seconds, or None when it names a field (or is not given)."""
    try:
        value = float(sample_period) if sample_period is not None else None
    except ValueError:
        return None
    if value is not None and not (math.isfinite(value) and value > 0):
        raise MeasurementError(f"--sample-period {sample_period!r}: allowed a period > 0 (s) or a field name")
    return value


def extract_steady_windows(bag, *, speed: str, torque: str, measures: list[Measure], z1: int,
                           speed_unit: str = "rpm", torque_unit: str = "N*m", sample_period: str | None = None,
                           tolerance: float = 0.01, settle: float = 0.5, min_duration: float = 0.5,
                           relief: str = "none") -> pd.DataFrame:
    """Steady windows of a recording as a measurement table (one row per window).

    ``speed``/``torque``: ``/TOPIC[:FIELD]`` (default field ``data``), in ``speed_unit``
    (rpm, r/min or rad/s) and ``torque_unit`` (N*m, kN*m, N m, ...). A window holds while
    every speed and torque sample stays within ``tolerance`` (relative; at least 1 r/min and
    1 N m) of the window's first one; its first ``settle`` seconds are dropped and what
    remains must last ``min_duration`` seconds. The operating point is the median speed and
    torque over it. ``sample_period``: of the array signals, seconds or the name of a numeric
    field of the same message (e.g. ``sample_period``). ``z1``: pinion teeth,
    for the mesh orders (f_mesh = z1 n / 60). Times are log (receive) times; an array message
    belongs to the window its log time falls in.
    """
    from ..io.bag import BagError, field_array, field_value, iter_decoded, recorded_topics
    from ..units import unit_factor

    # the table's units: r/min and N m
    speed_scale = unit_factor(speed_unit, "r/min", "--speed-unit")
    torque_scale = unit_factor(torque_unit, "N*m", "--torque-unit", "torque")
    period_value = _period_value(sample_period)
    sources = {"speed": _source(speed), "torque": _source(torque)}
    try:
        topics = recorded_topics(bag)
    except FileNotFoundError:
        raise MeasurementError(f"recording {bag}: no such file") from None
    except Exception as exc:
        raise MeasurementError(f"recording {bag}: not a readable MCAP file ({exc})") from None
    wanted = {s[0] for s in sources.values()} | {m.topic for m in measures}
    missing = sorted(t for t in wanted if t not in topics)
    if missing:
        held = ", ".join(f"{t.name} [{t.type_name}]" for t in sorted(topics.values(), key=lambda t: t.name))
        raise MeasurementError(f"recording {bag}: no topic {', '.join(missing)}; it holds: {held or '(no topics)'}")

    inputs = {name: ([], []) for name in sources}
    series = {m.column: _Series([], [], []) for m in measures}
    kinds: dict[str, bool] = {}  # column -> array field?
    try:
        for topic, t_ns, msg, _raw in iter_decoded(bag, wanted):
            t = t_ns * 1e-9
            for name, (src_topic, src_field) in sources.items():
                if topic == src_topic:
                    v = field_value(msg, src_field)
                    if math.isfinite(v):
                        inputs[name][0].append(t)
                        inputs[name][1].append(v * (speed_scale if name == "speed" else torque_scale))
            for m in measures:
                if topic != m.topic:
                    continue
                if m.column not in kinds:
                    kinds[m.column] = _is_array_field(msg, m.field)
                    if kinds[m.column] and sample_period is None:
                        raise MeasurementError(f"--measure {m.column}={m.topic}:{m.field} is an array field: "
                                               "give --sample-period (seconds, or the field holding it)")
                s = series[m.column]
                s.times.append(t)
                if kinds[m.column]:
                    s.values.append(field_array(msg, m.field))
                    s.periods.append(period_value if period_value is not None else field_value(msg, sample_period))
                else:
                    s.values.append(field_value(msg, m.field))
    except BagError as exc:
        raise MeasurementError(f"recording {bag}: {exc}") from None
    for name, (ts, _) in inputs.items():
        if not ts:
            raise MeasurementError(f"recording {bag}: no {name} samples on {sources[name][0]}:{sources[name][1]}")

    t0 = min(inputs["speed"][0][0], inputs["torque"][0][0])
    rows = []
    for a, b in _steady_intervals(inputs["speed"], inputs["torque"], tolerance):
        a += settle
        if b - a < min_duration:
            continue
        sp = _median_between(inputs["speed"], a, b)
        tq = _median_between(inputs["torque"], a, b)
        row = {"relief": relief, "speed_rpm": sp, "torque_nm": tq}
        f_mesh = z1 * sp / 60.0
        for m in measures:
            s = series[m.column]
            idx = [i for i, t in enumerate(s.times) if a <= t <= b]
            array = kinds.get(m.column, False)
            if array and idx:
                periods = {s.periods[i] for i in idx}
                if max(periods) - min(periods) > 1e-9 * max(periods):
                    raise MeasurementError(f"recording {bag}: {m.topic}:{m.field} changes its sample period "
                                           f"within the window at {a - t0:.3f}..{b - t0:.3f} s")
                x = np.concatenate([s.values[i] for i in idx])
                row[m.column] = reduce_signal(x, m.statistic(True), s.periods[idx[0]], f_mesh)
            else:
                x = np.asarray([s.values[i] for i in idx], dtype=np.float64)
                row[m.column] = reduce_signal(x, m.statistic(array), None, f_mesh)
        row["t_start_s"], row["t_end_s"] = a - t0, b - t0
        rows.append(row)
    if not rows:
        raise MeasurementError(f"recording {bag}: no steady window of at least {settle + min_duration:.3g} s "
                               f"(speed and torque within {tolerance * 100:.3g} %)")
    return pd.DataFrame(rows, columns=list(POINT_COLUMNS) + [m.column for m in measures] + list(WINDOW_COLUMNS))


def _source(spec: str) -> tuple[str, str]:
    topic, _, path = spec.partition(":")
    if not topic.startswith("/"):
        raise MeasurementError(f"topic {spec!r}: expected /TOPIC[:FIELD]")
    return topic, path or "data"


def _is_array_field(msg, path: str) -> bool:
    from ..io.bag import BagError, field_array, field_value

    try:
        field_value(msg, path)
        return False
    except BagError:
        field_array(msg, path)  # raises when it is neither
        return True


def _steady_intervals(speed, torque, tolerance: float):
    """(start, end) log times of the stretches where speed and torque stay near their first values."""
    events = sorted([(t, 0, v) for t, v in zip(*speed)] + [(t, 1, v) for t, v in zip(*torque)])
    current = [None, None]
    ref = None
    start = last = None
    for t, kind, v in events:
        current[kind] = v
        if current[0] is None or current[1] is None:
            continue
        if ref is not None and (abs(current[0] - ref[0]) <= max(tolerance * abs(ref[0]), 1.0)
                                and abs(current[1] - ref[1]) <= max(tolerance * abs(ref[1]), 1.0)):
            last = t
            continue
        if ref is not None:
            yield start, last
        ref, start, last = tuple(current), t, t
    if ref is not None:
        yield start, last


def _median_between(series, a: float, b: float) -> float:
    # the median: the first samples of the next ramp that are still within the tolerance
    # band belong to the window but must not pull its operating point
    t = np.asarray(series[0])
    v = np.asarray(series[1])
    inside = (t >= a) & (t <= b)
    return float(np.median(v[inside])) if inside.any() else float("nan")
