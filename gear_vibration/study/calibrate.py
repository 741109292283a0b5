"""Calibration: fit uncertain gear pair parameters to rig measurements, with confidence intervals.

``gear-vibration calibrate MEASUREMENTS --fit PATH=LO:HI [--fit ...] -o calibrated.yaml``

* **Parameters** are numeric fields of the configuration by dotted path
  (``gear_pair.face_width``, ``supports.bearing_stiffness``, ``mesh.zeta_m``,
  ``reliefs.long.amount``, ...), bounded by ``LO:HI`` in the unit the config file writes
  the field in (``gear_pair.face_width=20:40`` is 20..40 mm when the file says ``24 mm``),
  or as quantities (``20mm:40mm``). A pair ``[gear 1, gear 2]`` is fitted as one parameter
  (gear 1's value; gear 2 keeps its ratio to gear 1, i.e. the same value when they are
  equal) or each value on its own as ``PATH[0]`` and ``PATH[1]``.
* **Residuals**, one per measured cell, ``--residual``:

  - ``log`` (default): log(predicted / measured), symmetric in over- and under-prediction
    of a positive quantity (a factor 2 high and a factor 2 low weigh the same), which the
    relative residual is not (it cannot fall below -1 and has no bound above, so a fit
    drifts to predicting low). Divided by sigma / |measured| where ``<column>_sigma`` is
    given: the table's sigma is the measurement's standard uncertainty in the column's own
    unit (absolute), and sigma / |measured| is, to first order, the sigma of its log.
    Needs measured values > 0; a prediction <= 0 scores :data:`FAILED_RESIDUAL`.
  - ``relative``: (predicted - measured) / |measured|, or / sigma where given.
  - ``absolute``: (predicted - measured) / sigma where given, else / the column's rms
    measured value (one scale per column: the large values of a column dominate, as in
    plain least squares, while columns in different units stay comparable).

  A point whose simulation diverges scores :data:`FAILED_RESIDUAL`.
* **Fit**: ``scipy.optimize.least_squares`` (trust region reflective, bounded) in scaled
  coordinates: log(value) for bounds > 0, (value - LO)/(HI - LO) otherwise, so that a step
  means the same for a stiffness of 1e9 N/m and a damping ratio of 0.07. It starts from
  the best of the initial configuration and ``starts`` scrambled Sobol points of the
  bounds (one batch): the response is resonant, and a model resonance matched to the
  wrong measured peak is a local minimum that a start from the defaults often falls into
  (face width x 1.4 and bearing stiffness x 3 from the defaults do). Every prediction
  is the sweep's steady-state point (:func:`gear_vibration.study.sweep.run_point`) on Dask
  through the sweep's :class:`~gear_vibration.study.sweep.PointRunner`: the same per-point
  JSON cache (an interrupted calibration, rerun, follows the same deterministic path and
  reads back every point it had finished), the same local cluster or ``--scheduler``. The
  Jacobian is forward differences of ``diff_step`` in scaled coordinates, all of its
  columns' points submitted at once.
* **Uncertainty**: covariance (J^T J)^-1 s^2 in scaled coordinates, J the weighted Jacobian
  at the estimate and s^2 = sum(r^2)/(m - n) the residual variance (so relative weights
  need no absolute noise level); 95 % intervals with Student's t of m - n degrees of
  freedom, in scaled coordinates, mapped back through the scaling (asymmetric for
  log-scaled parameters) and clipped to the bounds: an end beyond a bound is reported as
  *unbounded* below or above (the data do not bound it there; the bound does), never as a
  value outside the bounds. These are linearised intervals, not profile-likelihood ones:
  along a curved valley of the cost they can be too narrow or too wide.
  A parameter is *not identifiable* when its 95 % interval is as wide as its bounds or it
  lies along a near-flat direction of the fit (singular value below ``FLAT`` times the
  largest); *at its bound* when the fit stops within :data:`NEAR_BOUND` (2 %) of the
  bounds' span (scaled coordinates) of a bound. Where a direction of the fit is weak (its
  95 % half-width is wider than the box along it), the warning names the combination of
  parameters the data do determine and the one they do not, from the right singular
  vectors of the scaled Jacobian: a direction (c_1, c_2, ...) of log-scaled parameters is
  the product a^c_1 x b^c_2 ...
* **Validation**, ``--validate K``: the points are dealt into K folds (point i into fold
  i mod K; K at least the number of points is leave-one-out); for each fold the fit is
  repeated on the other points, started from the full fit (its first residual and
  Jacobian are the full fit's, already computed), and the held-out points are predicted
  by that fit. Per point: the prediction of a fit that did not see it; per column: the
  cross-validated rms log error (and relative error in %), beside the fit's own. This is
  the figure to judge a twin by: the fit's residuals are optimistic by construction.

Only the steady-state summaries of each point are kept (the sweep's rows), never time
histories.
"""

from __future__ import annotations

import copy
import json
import math
import re
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..errors import UserError
from ..config import DEFAULT_CONFIG, ConfigError, StudyConfig, load_config, parse_config
from ..model.design import check_design
from ..units import quantity, si_factor

FAILED_RESIDUAL = 100.0   # residual of a point whose simulation failed (sigma units)
FLAT = 1e-3               # singular value ratio below which a direction of the fit counts as flat
CONFIDENCE = 0.95
NEAR_BOUND = 0.02         # an estimate this close to a bound, as a fraction of the span (scaled), is at it
RESIDUALS = ("log", "relative", "absolute")

if TYPE_CHECKING:
    from .measurements import Measurements


class CalibrationError(UserError):
    """A calibration request that cannot run; the message names the input, value and what is allowed."""


# -- parameters ---------------------------------------------------------------------------
@dataclass(frozen=True)
class Parameter:
    """One fitted quantity: a config field (or one element of a pair), its bounds and scaling.

    ``lower``, ``upper``, ``initial`` are SI; ``unit`` is the unit the config file writes
    the field in ('' for SI or dimensionless) and ``factor`` the SI value of one ``unit``.
    """

    name: str
    field: str
    index: int | None
    is_pair: bool
    ratio: float
    lower: float
    upper: float
    initial: float
    unit: str
    factor: float

    @property
    def log(self) -> bool:
        return self.lower > 0.0

    def scaled(self, value: float) -> float:
        return math.log(value) if self.log else (value - self.lower) / (self.upper - self.lower)

    def unscaled(self, u: float) -> float:
        return math.exp(u) if self.log else self.lower + u * (self.upper - self.lower)

    def display(self, si: float) -> float:
        return si / self.factor

    def quantity(self, si: float) -> str | float:
        """The value as the config file writes it: ``"33.6 mm"``, or a bare number."""
        return f"{si / self.factor:.9g} {self.unit}" if self.unit else float(f"{si:.9g}")


def _dump_value(data: dict, path: str):
    node = data
    for p in path.split("."):
        if not isinstance(node, dict) or p not in node:
            raise KeyError(path)
        node = node[p]
    return node


def _raw_value(raw: dict, path: str):
    try:
        return _dump_value(raw, path)
    except KeyError:
        return None


def _unit_of(raw_value, si_value: float) -> tuple[str, float]:
    """(unit text, SI per unit) of a value as the config file writes it."""
    if isinstance(raw_value, str):
        m = re.fullmatch(r"\s*([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)\s*(.*?)\s*", raw_value)
        if m and m.group(2):
            magnitude, unit = float(m.group(1)), m.group(2)
            if magnitude != 0.0 and si_value != 0.0:
                return unit, si_value / magnitude
            return unit, si_factor(unit)
    return "", 1.0


def _bound(text: str, spec: str, unit: str, factor: float) -> float:
    text = text.strip()
    try:
        return float(text) * factor
    except ValueError:
        pass
    try:
        q = quantity(text)
        return float(q.to(unit).magnitude) * factor if unit else float(q.to_base_units().magnitude)
    except Exception:  # not a quantity, or not one of the field's unit
        raise CalibrationError(f"--fit {spec}: bound {text!r} is not a number or a quantity"
                               + (f" in {unit}" if unit else "")) from None


def parse_fit(spec: str, cfg: StudyConfig, raw: dict) -> Parameter:
    """``PATH=LO:HI`` (see the module docstring) against the configuration ``cfg`` (and its file ``raw``)."""
    path, eq, bounds = spec.rpartition("=")
    lo_text, colon, hi_text = bounds.partition(":")
    if not eq or not colon or not path:
        raise CalibrationError(f"--fit {spec!r}: expected PATH=LO:HI, e.g. gear_pair.face_width=20:40")
    m = re.fullmatch(r"([A-Za-z_][\w.]*?)(?:\[(\d+)\])?", path.strip())
    if not m:
        raise CalibrationError(f"--fit {spec!r}: {path!r} is not a dotted config path (PATH or PATH[0], PATH[1])")
    field_path, index = m.group(1), (int(m.group(2)) if m.group(2) is not None else None)
    data = cfg.model_dump()
    try:
        value = _dump_value(data, field_path)
    except KeyError:
        raise CalibrationError(f"--fit {spec!r}: no configuration field {field_path!r}; numeric fields: "
                               + ", ".join(numeric_fields(cfg))) from None
    is_pair = isinstance(value, (tuple, list))
    if is_pair:
        if len(value) != 2 or index not in (None, 0, 1):
            raise CalibrationError(f"--fit {spec!r}: {field_path} is a pair [gear 1, gear 2]; use it whole, "
                                   "[0] or [1]")
        current = value[index if index is not None else 0]
    elif index is not None:
        raise CalibrationError(f"--fit {spec!r}: {field_path} is a single value, not a pair")
    else:
        current = value
    if isinstance(current, bool) or not isinstance(current, float):
        raise CalibrationError(f"--fit {spec!r}: {field_path} is {type(current).__name__} "
                               f"({current!r}), not a continuous quantity")
    raw_value = _raw_value(raw, field_path)
    if is_pair and isinstance(raw_value, list) and len(raw_value) == 2:
        raw_value = raw_value[index if index is not None else 0]
    unit, factor = _unit_of(raw_value, current)
    lower, upper = _bound(lo_text, spec, unit, factor), _bound(hi_text, spec, unit, factor)
    if not (math.isfinite(lower) and math.isfinite(upper) and lower < upper):
        raise CalibrationError(f"--fit {spec!r}: bounds {lo_text}:{hi_text} must be finite with LO < HI")
    ratio = 1.0
    if is_pair and index is None:
        ratio = value[1] / value[0] if value[0] != 0.0 else 1.0
    param = Parameter(spec.rpartition("=")[0].strip(), field_path, index, is_pair, ratio, lower, upper,
                      min(max(current, lower), upper), unit, factor)
    for v in (lower, upper):  # the whole box must be a valid configuration
        try:
            apply_values(cfg, [param], [v])
        except ConfigError as exc:
            detail = str(exc).splitlines()[-1].strip()
            raise CalibrationError(f"--fit {spec!r}: bound {param.display(v):g} {unit} is not a valid "
                                   f"configuration ({detail})") from None
    return param


def numeric_fields(cfg: StudyConfig) -> list[str]:
    """Dotted paths of the configuration's continuous fields (pairs included)."""
    out = []

    def walk(node, prefix):
        for k, v in node.items():
            p = f"{prefix}{k}"
            if isinstance(v, dict):
                walk(v, p + ".")
            elif (isinstance(v, float) or (isinstance(v, (tuple, list)) and v and all(isinstance(x, float) for x in v))):
                out.append(p)

    walk(cfg.model_dump(), "")
    return out


def parse_fits(specs: list[str], cfg: StudyConfig, raw: dict) -> list[Parameter]:
    params = [parse_fit(s, cfg, raw) for s in specs]
    seen = {}
    for p in params:
        for key in ([(p.field, 0), (p.field, 1)] if p.is_pair and p.index is None else [(p.field, p.index)]):
            if key in seen:
                raise CalibrationError(f"--fit {p.name} and --fit {seen[key]} set the same value")
            seen[key] = p.name
    return params


def apply_values(cfg: StudyConfig, params: list[Parameter], values) -> StudyConfig:
    """A re-validated copy of ``cfg`` (fields and design rules) with the parameters set to ``values`` (SI)."""
    data = copy.deepcopy(cfg.model_dump())
    for p, v in zip(params, values):
        node = data
        *parents, leaf = p.field.split(".")
        for k in parents:
            node = node[k]
        if p.is_pair:
            pair = list(node[leaf])
            if p.index is None:
                pair = [float(v), float(v) * p.ratio]
            else:
                pair[p.index] = float(v)
            node[leaf] = tuple(pair)
        else:
            node[leaf] = float(v)
    return check_design(parse_config(data))


# -- the fit ------------------------------------------------------------------------------
class Objective:
    """Weighted residuals and their Jacobian in scaled coordinates; every prediction a
    batch of steady-state points on the runner. Predictions are remembered by their exact
    scaled coordinates, so least_squares' repeated requests cost nothing.

    ``residual``: one of :data:`RESIDUALS` (see the module docstring). :meth:`on` counts
    only some points in the residuals while still predicting all of them, so that a fit on
    some points predicts the others at its estimate.
    """

    def __init__(self, cfg: StudyConfig, params: list[Parameter], meas: Measurements, runner, *,
                 diff_step: float = 0.01, bar=None, residual: str = "log"):
        from .sweep import Point

        self.cfg, self.params, self.meas, self.runner, self.bar = cfg, params, meas, runner, bar
        self.diff_step, self.residual = diff_step, residual
        self.points = [Point(str(r.relief), float(r.speed_rpm), float(r.torque_nm)) for r in meas.points.itertuples()]
        self.mask = np.isfinite(meas.values)
        self.scale = residual_scales(meas, residual)
        self.lower = np.array([p.scaled(p.lower) for p in params])
        self.upper = np.array([p.scaled(p.upper) for p in params])
        self._memo: dict[bytes, np.ndarray] = {}
        self.rows: dict[bytes, list[dict]] = {}
        self.predictions = 0   # model evaluations requested (points), cache hits included
        self.residual_calls = 0
        self.jacobian_calls = 0

    def on(self, use: np.ndarray) -> Objective:
        """The same objective counting only the points ``use``; it shares the predictions made."""
        other = copy.copy(self)
        other.mask = np.isfinite(self.meas.values) & np.asarray(use, dtype=bool)[:, None]
        other.residual_calls = other.jacobian_calls = 0
        return other

    def values(self, u) -> list[float]:
        return [p.unscaled(float(x)) for p, x in zip(self.params, u)]

    def predict(self, us: list[np.ndarray]) -> list[np.ndarray]:
        """(points, columns) predictions at each scaled parameter vector of ``us``, in one batch."""
        from .sweep import config_json

        keys = [np.asarray(u, dtype=np.float64).tobytes() for u in us]
        todo = list(dict.fromkeys(k for k in keys if k not in self._memo))
        tasks = []
        for k in todo:
            cfg = apply_values(self.cfg, self.params, self.values(np.frombuffer(k)))
            cj = config_json(cfg)
            tasks += [(cj, p) for p in self.points]
        if tasks:
            if self.bar is not None:
                self.bar.total = (self.bar.total or 0) + len(tasks)
                self.bar.refresh()
            rows = self.runner.run(tasks, self.bar)
            self.predictions += len(tasks)
            n = len(self.points)
            for i, k in enumerate(todo):
                chunk = rows[i * n:(i + 1) * n]
                self.rows[k] = chunk
                self._memo[k] = np.array([[_number(r.get(c)) for c in self.meas.columns] for r in chunk])
        return [self._memo[k] for k in keys]

    def weighted(self, pred: np.ndarray) -> np.ndarray:
        return cell_residuals(pred, self.meas.values, self.scale, self.residual)[self.mask]

    def residuals(self, u) -> np.ndarray:
        self.residual_calls += 1
        return self.weighted(self.predict([u])[0])

    def steps(self, u) -> np.ndarray:
        """Forward steps, turned backward where a forward one would leave the bounds."""
        h = np.full(len(u), self.diff_step)
        return np.where(u + h > self.upper, -h, h)

    def jacobian(self, u) -> np.ndarray:
        self.jacobian_calls += 1
        u = np.asarray(u, dtype=np.float64)
        h = self.steps(u)
        shifted = [u + h[j] * np.eye(len(u))[j] for j in range(len(u))]
        base, *others = self.predict([u] + shifted)
        r0 = self.weighted(base)
        return np.column_stack([(self.weighted(p) - r0) / h[j] for j, p in enumerate(others)])


def residual_scales(meas: Measurements, residual: str) -> np.ndarray:
    """(points, columns) divisor of each cell's raw residual (see the module docstring)."""
    values, sigma = meas.values, meas.sigma
    given = np.isfinite(sigma)
    if residual == "log":
        bad = np.argwhere(np.isfinite(values) & ~(values > 0))
        if bad.size:
            i, j = bad[0]
            raise CalibrationError(f"measurements {meas.source}: {meas.columns[j]} = {float(values[i, j])!r} "
                                   f"in row {i + 1}; the log residual needs measured values > 0 (use --residual relative or absolute)")
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(given, sigma / np.abs(values), 1.0)
    if residual == "relative":
        return np.where(given, sigma, np.abs(values))
    if residual == "absolute":
        with np.errstate(invalid="ignore"):
            column_rms = np.sqrt(np.nanmean(values ** 2, axis=0))
        return np.where(given, sigma, column_rms[None, :])
    raise CalibrationError(f"--residual {residual!r}: allowed {', '.join(RESIDUALS)}")


def cell_residuals(pred: np.ndarray, measured: np.ndarray, scale: np.ndarray, residual: str) -> np.ndarray:
    """(points, columns) weighted residuals of predictions ``pred``; a missing or (log)
    non-positive prediction scores FAILED_RESIDUAL; NaN where nothing was measured."""
    with np.errstate(invalid="ignore", divide="ignore"):
        raw = np.log(pred / measured) if residual == "log" else pred - measured
        r = np.where(np.isfinite(raw), raw / scale, FAILED_RESIDUAL)
    return np.where(np.isfinite(measured), r, np.nan)


def _number(v) -> float:
    try:
        return float(v)
    except (TypeError, ValueError):
        return float("nan")


@dataclass
class Uncertainty:
    """Linearised 95 % intervals at an estimate (see the module docstring), clipped to the
    bounds, and what the data determine. ``interval`` is SI and within the bounds;
    ``unbounded[j]`` = (below, above): the interval reaches that bound (the bound, not the
    data, ends it); ``position[j]`` the estimate's place in its bounds, 0 to 1 of the span in
    scaled coordinates; ``combinations``: one sentence per weak direction of two or more
    parameters, naming the combination determined and the one not."""

    sd_scaled: np.ndarray
    interval: list[tuple[float, float]]
    unbounded: list[tuple[bool, bool]]
    correlation: np.ndarray
    singular_values: np.ndarray
    directions: np.ndarray           # rows: right singular vectors (scaled coordinates)
    at_bound: list[str]              # '' / 'lower' / 'upper'
    position: list[float]
    identifiable: list[bool]
    reasons: list[str]
    combinations: list[str]
    dof: int
    residual_variance: float


def linearised_uncertainty(params: list[Parameter], u: np.ndarray, J: np.ndarray, r: np.ndarray,
                           active: np.ndarray | None = None) -> Uncertainty:
    """Intervals from the weighted Jacobian ``J`` and residuals ``r`` at the scaled estimate
    ``u``; ``active``: least_squares' active_mask (-1/+1 on a bound)."""
    from scipy import stats

    lower = np.array([p.scaled(p.lower) for p in params])
    upper = np.array([p.scaled(p.upper) for p in params])
    span = upper - lower
    dof = len(r) - len(params)
    s2 = float(r @ r) / dof
    _, sv, vt = np.linalg.svd(J, full_matrices=False)
    smax = sv.max() if sv.size and sv.max() > 0 else 1.0
    inv = np.where(sv > 1e-12 * smax, 1.0 / np.maximum(sv, 1e-300) ** 2, np.inf)
    cov = s2 * _covariance(vt, inv)
    sd = np.sqrt(np.clip(np.diag(cov), 0.0, np.inf))
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov / np.outer(sd, sd)
    corr[~np.isfinite(corr)] = np.nan
    tq = float(stats.t.ppf(0.5 + CONFIDENCE / 2, dof))
    flat = sv < FLAT * smax
    active = np.zeros(len(params), dtype=int) if active is None else active
    interval, unbounded, at_bound, position, ident, reasons = [], [], [], [], [], []
    for j, p in enumerate(params):
        half = tq * sd[j]
        lo_u, hi_u = u[j] - half, u[j] + half
        unbounded.append((bool(lo_u <= lower[j]), bool(hi_u >= upper[j])))
        interval.append((p.unscaled(max(lo_u, lower[j])), p.unscaled(min(hi_u, upper[j]))))
        where = float((u[j] - lower[j]) / span[j])
        position.append(where)
        bound = ("lower" if active[j] < 0 or where < NEAR_BOUND else
                 "upper" if active[j] > 0 or where > 1 - NEAR_BOUND else "")
        at_bound.append(bound)
        on_flat = bool(np.any(flat & (vt[:, j] ** 2 > 0.5)))
        wide = not (2 * half < span[j])
        ident.append(not (on_flat or wide))
        why = []
        if on_flat:
            why.append("lies along a near-flat direction of the fit (singular value "
                       f"{sv[flat].min():.3g} vs {smax:.3g})")
        if wide:
            why.append("its 95 % interval is wider than its bounds")
        if bound:
            why.append(f"stopped within {100 * NEAR_BOUND:g} % of its {bound} bound (at {100 * where:.1f} % of its "
                       f"{'log ' if p.log else ''}span): widen it or fix the parameter")
        for side, end, open_ in zip(("below", "above"), ("lower", "upper"), unbounded[-1]):
            if open_ and not wide:
                why.append(f"has a 95 % interval reaching its {end} bound (unbounded {side}: the bound, not the "
                           "data, ends it)")
        reasons.append("; ".join(why))
    half_along = tq * math.sqrt(s2) * np.sqrt(inv)          # 95 % half-width along each direction
    weak = flat | (half_along > 0.5 * np.abs(vt) @ span)     # wider than the box along it
    return Uncertainty(sd_scaled=sd, interval=interval, unbounded=unbounded, correlation=corr, singular_values=sv,
                       directions=vt, at_bound=at_bound, position=position, identifiable=ident, reasons=reasons,
                       combinations=_combinations(params, vt, weak), dof=dof, residual_variance=s2)


def _combinations(params: list[Parameter], vt: np.ndarray, weak: np.ndarray) -> list[str]:
    """For each weak direction of two or more parameters: the product of powers the data
    determine (the strongest direction, restricted to those parameters) and the one they
    do not (the weak direction)."""
    out = []
    for k in np.flatnonzero(weak):
        involved = np.flatnonzero(np.abs(vt[k]) > 0.3)
        if involved.size < 2:
            continue  # one parameter alone: its not-identifiable warning says it
        strong = [l for l in np.flatnonzero(~weak) if np.linalg.norm(vt[l, involved]) > 0.3]
        not_determined = _product(params, vt[k], involved)
        if not strong:
            out.append(f"no combination of {', '.join(params[j].name for j in involved)} is determined "
                       f"({not_determined} is not)")
            continue
        best = max(strong, key=lambda l: np.linalg.norm(vt[l, involved]))
        determined = vt[best, involved] / np.linalg.norm(vt[best, involved])
        full = np.zeros(len(params))
        full[involved] = determined
        out.append(f"{_product(params, full, involved)} is determined; {not_determined} is not")
    return out


def _product(params: list[Parameter], v: np.ndarray, involved: np.ndarray) -> str:
    """A direction of scaled coordinates as the quantity it moves: a product of powers of
    the log-scaled parameters (exp of a multiple of each linear one over its span)."""
    v = v * np.sign(v[involved[0]])  # the first parameter's power positive
    terms = []
    for j in involved:
        p, c = params[j], float(v[j])
        if abs(c) < 0.05:
            continue
        span = f"{p.display(p.upper - p.lower):g}{' ' + p.unit if p.unit else ''}"
        terms.append(f"{p.name}^{c:.2g}" if p.log else f"exp({c:.2g} {p.name} / {span})")
    return " x ".join(terms)


def uncertainty_warnings(params: list[Parameter], unc: Uncertainty) -> list[str]:
    out = []
    for j, p in enumerate(params):
        if not unc.identifiable[j]:
            out.append(f"{p.name} is not identifiable from these measurements: {unc.reasons[j]}")
        elif unc.reasons[j]:
            out.append(f"{p.name} {unc.reasons[j]}")
    return out + unc.combinations


def interval_text(row: dict) -> str:
    """A parameter_table row's interval, "unbounded below/above" where it reaches a bound."""
    lo = "unbounded below" if row["ci95_low_unbounded"] else f"{row['ci95_low']:.4g}"
    hi = "unbounded above" if row["ci95_high_unbounded"] else f"{row['ci95_high']:.4g}"
    return f"[{lo}, {hi}]"


@dataclass
class Validation:
    """Cross-validation (``--validate``): ``predicted`` (points, columns) by the fit of the fold
    that held each point out; ``fold`` of each point; the fold fits' ``estimates`` (SI)."""

    folds: int
    fold: np.ndarray
    predicted: np.ndarray
    estimates: list[list[float]]
    columns: dict

    def to_json(self, meas: Measurements, params: list[Parameter]) -> dict:
        points = []
        for i, r in enumerate(meas.points.itertuples()):
            row = {"relief": str(r.relief), "speed_rpm": float(r.speed_rpm), "torque_nm": float(r.torque_nm),
                   "fold": int(self.fold[i])}
            for j, c in enumerate(meas.columns):
                if np.isfinite(meas.values[i, j]):
                    row[c] = {"measured": float(meas.values[i, j]), "predicted": _finite(self.predicted[i, j]),
                              "log_error": _finite(_log_ratio(self.predicted[i, j], meas.values[i, j]))}
            points.append(row)
        return {"folds": self.folds, "scheme": "leave-one-out" if self.folds == len(meas) else f"{self.folds}-fold",
                "columns": self.columns, "points": points,
                "fold_estimates": [{p.name: p.display(v) for p, v in zip(params, est)} for est in self.estimates]}


def _finite(x) -> float | None:
    return float(x) if np.isfinite(x) else None


def _log_ratio(pred, measured):
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.log(np.asarray(pred, dtype=float) / measured)


def column_errors(pred: np.ndarray, measured: np.ndarray) -> dict:
    """rms log error and rms relative error (%) of predictions over the measured cells of a
    column; the log one None where a value is not positive, both None where one is missing."""
    ok = np.isfinite(measured)
    pred, measured = pred[ok], measured[ok]
    if not np.all(np.isfinite(pred)) or pred.size == 0:
        return {"rms_log": None, "rms_relative_percent": None}
    log = _log_ratio(pred, measured)
    return {"rms_log": float(np.sqrt(np.mean(log ** 2))) if np.all(np.isfinite(log)) else None,
            "rms_relative_percent": float(100 * np.sqrt(np.mean(((pred - measured) / measured) ** 2)))}


def fold_of_points(n_points: int, folds: int, meas: Measurements, n_params: int) -> np.ndarray:
    """Fold of each point (point i in fold i mod K; K >= points: leave-one-out), checked to
    leave every fold's fit more measured values than parameters."""
    if folds < 2:
        raise CalibrationError(f"--validate {folds}: allowed an integer >= 2 (folds; >= the points: leave-one-out)")
    fold = np.arange(n_points) % min(folds, n_points)
    counted = np.isfinite(meas.values)
    for f in range(int(fold.max()) + 1):
        m = int(counted[fold != f].sum())
        if m <= n_params:
            raise CalibrationError(f"--validate {folds}: fold {f + 1} leaves {m} measured values for {n_params} "
                                   "parameters; need more values than parameters (fewer folds or more points)")
    return fold


def cross_validate(obj: Objective, u: np.ndarray, fold: np.ndarray, fitted: np.ndarray,
                   fit_options: dict) -> Validation:
    """Per fold, the fit on the other points from the full fit's estimate ``u`` (so its first
    residual and Jacobian are the full fit's, shared through ``obj``), and its predictions
    of the held-out points; ``fitted``: the full fit's predictions, for the columns' figures."""
    from scipy.optimize import least_squares

    predicted = np.full(obj.meas.values.shape, np.nan)
    estimates = []
    for f in range(int(fold.max()) + 1):
        train = obj.on(fold != f)
        fit = least_squares(train.residuals, u, jac=train.jacobian, bounds=(obj.lower, obj.upper), method="trf",
                            x_scale=1.0, **fit_options)
        held = fold == f
        predicted[held] = train.predict([fit.x])[0][held]
        obj.predictions = train.predictions
        estimates.append(train.values(fit.x))
    meas = obj.meas
    columns = {}
    for j, c in enumerate(meas.columns):
        cv, own = column_errors(predicted[:, j], meas.values[:, j]), column_errors(fitted[:, j], meas.values[:, j])
        columns[c] = {"points": int(np.isfinite(meas.values[:, j]).sum()), "cv_rms_log": cv["rms_log"],
                      "cv_rms_relative_percent": cv["rms_relative_percent"], "fit_rms_log": own["rms_log"],
                      "fit_rms_relative_percent": own["rms_relative_percent"]}
    return Validation(int(fold.max()) + 1, fold, predicted, estimates, columns)


def validation_lines(result: CalibrationResult) -> list[str]:
    """The cross-validated error per column, as the CLI prints it."""
    v = result.validation
    if v is None:
        return []
    scheme = "leave-one-out" if v.folds == len(result.measurements) else f"{v.folds}-fold"
    lines = [f"cross-validated ({scheme}) error per column: rms log error (relative, %); in the fit"]
    for c, e in v.columns.items():
        def fmt(log, rel):
            return ("n/a" if log is None else f"{log:.4g}") + (f" ({rel:.3g} %)" if rel is not None else "")
        lines.append(f"  {c}: {fmt(e['cv_rms_log'], e['cv_rms_relative_percent'])}; in the fit "
                     f"{fmt(e['fit_rms_log'], e['fit_rms_relative_percent'])}")
    return lines


@dataclass
class CalibrationResult(Uncertainty):
    """A fit: the estimate's :class:`Uncertainty` fields, and what was fitted, how and to what."""

    params: list[Parameter]
    measurements: Measurements
    config: StudyConfig
    initial: list[float]
    estimate: list[float]
    residual: str
    predicted_before: np.ndarray
    predicted_after: np.ndarray
    residuals_before: np.ndarray     # (points, columns) weighted, NaN where not measured
    residuals_after: np.ndarray
    cost_before: float
    cost_after: float
    status: str
    screening: dict
    iterations: dict
    evaluations: dict
    wall_s: float
    warnings: list[str] = field(default_factory=list)
    validation: Validation | None = None

    def parameter_table(self) -> list[dict]:
        rows = []
        for j, p in enumerate(self.params):
            lo, hi = self.interval[j]
            rows.append({
                "parameter": p.name, "unit": p.unit, "scaling": "log" if p.log else "linear",
                "lower_bound": p.display(p.lower), "upper_bound": p.display(p.upper),
                "initial": p.display(self.initial[j]), "estimate": p.display(self.estimate[j]),
                "ci95_low": p.display(lo), "ci95_high": p.display(hi),
                "ci95_low_unbounded": self.unbounded[j][0], "ci95_high_unbounded": self.unbounded[j][1],
                "position_in_bounds": self.position[j],
                "sd_scaled": float(self.sd_scaled[j]), "at_bound": self.at_bound[j] or None,
                "identifiable": bool(self.identifiable[j]), "note": self.reasons[j],
            })
        return rows

    def to_json(self) -> dict:
        def clean(a):
            a = np.asarray(a, dtype=float)
            return [[None if not math.isfinite(x) else float(x) for x in row] for row in a] if a.ndim == 2 \
                else [None if not math.isfinite(x) else float(x) for x in a]

        m = self.measurements
        return {
            "measurements": m.source, "columns": m.columns, "points": len(m), "residual": self.residual,
            "parameters": self.parameter_table(),
            "correlation": {"parameters": [p.name for p in self.params], "matrix": clean(self.correlation)},
            "singular_values": clean(self.singular_values),
            "flat_directions": [dict(zip([p.name for p in self.params], clean(v)))
                                for s, v in zip(self.singular_values, self.directions)
                                if s < FLAT * max(self.singular_values.max(), 1e-300)],
            "determined_combinations": self.combinations,
            "cost_before": self.cost_before, "cost_after": self.cost_after, "dof": self.dof,
            "residual_variance": self.residual_variance,
            "residual_rms": math.sqrt(2 * self.cost_after / max(self.residuals_after[np.isfinite(self.residuals_after)].size, 1)),
            "status": self.status, "screening": self.screening, "iterations": self.iterations, "evaluations": self.evaluations,
            "wall_s": round(self.wall_s, 2), "warnings": self.warnings,
            "validation": None if self.validation is None else self.validation.to_json(m, self.params),
        }

    def point_table(self):
        """Per point and column: measured, predicted before and after, weighted residual after,
        and with --validate the held-out prediction and its fold."""
        df = self.measurements.points.copy()
        for j, c in enumerate(self.measurements.columns):
            df[c] = self.measurements.values[:, j]
            df[f"{c}_before"] = self.predicted_before[:, j]
            df[f"{c}_after"] = self.predicted_after[:, j]
            df[f"{c}_residual"] = self.residuals_after[:, j]
            if self.validation is not None:
                df[f"{c}_cv"] = self.validation.predicted[:, j]
        if self.validation is not None:
            df["fold"] = self.validation.fold + 1
        return df


def calibrate(cfg: StudyConfig, params: list[Parameter], meas: Measurements, *, scheduler: str | None = None,
              workers: int | None = None, cache_dir: Path | None = None, diff_step: float = 0.01,
              max_iterations: int = 40, xtol: float = 1e-4, ftol: float = 1e-6, starts: int = 32,
              residual: str = "log", validate: int = 0, progress: bool = True, runner=None,
              cluster=None) -> CalibrationResult:
    """Fit ``params`` of ``cfg`` to ``meas``; see the module docstring for the method.

    ``starts``: quasi-random (scrambled Sobol, seeded) points of the bounds screened with the
    initial configuration in one batch; the local fit starts from the lowest cost. A
    resonant response has local minima wherever a resonance of the model can be matched to
    the wrong measured peak, and a start from the initial configuration alone often ends in
    one. 0: start from the initial configuration.
    ``residual``: one of :data:`RESIDUALS`. ``validate``: K folds of cross-validation (0: none).
    ``runner``: a :class:`~gear_vibration.study.sweep.PointRunner` to use (and leave open).
    ``cluster``: where the points run (gear_vibration.cluster), else ``scheduler``/``workers``.
    """
    from scipy.optimize import least_squares
    from tqdm import tqdm

    from .sweep import PointRunner

    for r in sorted(set(meas.points["relief"])):
        try:
            cfg.relief(r)
        except ConfigError as exc:
            raise CalibrationError(f"measurements {meas.source}: {exc}") from None
    n = len(params)
    m = int(np.isfinite(meas.values).sum())
    if m <= n:
        raise CalibrationError(f"measurements {meas.source}: {m} measured values for {n} parameters; "
                               "need more values than parameters")
    residual_scales(meas, residual)  # refuse a residual the table cannot take before any simulation
    fold = fold_of_points(len(meas), validate, meas, n) if validate else None
    t0 = time.perf_counter()
    own = runner is None
    runner = runner or PointRunner(scheduler=scheduler, cache_dir=cache_dir, workers=workers, cluster=cluster)
    hits0, computed0 = runner.hits, runner.computed
    bar = tqdm(total=0, desc="calibrate", unit="pt", disable=not progress, file=sys.stderr)
    options = dict(xtol=xtol, ftol=ftol, gtol=1e-10, max_nfev=max_iterations)
    try:
        obj = Objective(cfg, params, meas, runner, diff_step=diff_step, bar=bar, residual=residual)
        u0 = np.array([p.scaled(p.initial) for p in params])
        start, screened = _screen(obj, u0, starts)
        fit = least_squares(obj.residuals, start, jac=obj.jacobian, bounds=(obj.lower, obj.upper), method="trf",
                            x_scale=1.0, **options)
        u = fit.x
        J = obj.jacobian(u)
        before, after = obj.predict([u0, u])
        iterations = {"residuals": obj.residual_calls, "jacobians": obj.jacobian_calls, "nfev": int(fit.nfev),
                      "njev": int(fit.njev or 0)}
        validation = cross_validate(obj, u, fold, after, options) if fold is not None else None
    finally:
        bar.close()
        if own:
            runner.close()

    r = obj.weighted(after)
    unc = linearised_uncertainty(params, u, J, r, fit.active_mask)
    warnings = uncertainty_warnings(params, unc)
    from ..model.blank import blank_warnings

    warnings += blank_warnings(cfg, apply_values(cfg, params, obj.values(u)), [p.field for p in params])
    failed = int((~np.isfinite(after) & obj.mask).sum())
    if failed:
        warnings.append(f"{failed} predicted values at the estimate are missing (simulation failed)")
    grid = {k: cell_residuals(p, meas.values, obj.scale, residual) for k, p in (("before", before), ("after", after))}
    rb = obj.weighted(before)
    values = obj.values(u)
    return CalibrationResult(
        params=params, measurements=meas, config=apply_values(cfg, params, values), initial=[p.initial for p in params],
        estimate=values, **vars(unc), residual=residual, predicted_before=before, predicted_after=after,
        residuals_before=grid["before"], residuals_after=grid["after"], cost_before=0.5 * float(rb @ rb),
        cost_after=0.5 * float(r @ r), status=fit.message, screening=screened, iterations=iterations,
        evaluations={"requested": obj.predictions, "computed": runner.computed - computed0,
                     "cache_hits": runner.hits - hits0},
        wall_s=time.perf_counter() - t0, warnings=warnings, validation=validation)


def _screen(obj: Objective, u0: np.ndarray, starts: int) -> tuple[np.ndarray, dict]:
    """The lowest-cost of ``u0`` and ``starts`` Sobol points of the bounds (one batch)."""
    if starts <= 0:
        return u0, {"points": 0}
    import warnings

    from scipy.stats import qmc

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # balance warning for a count that is not a power of 2
        unit = qmc.Sobol(len(u0), scramble=True, seed=0).random(starts)
    candidates = [u0] + list(obj.lower + unit * (obj.upper - obj.lower))
    costs = [float(np.sum(obj.weighted(p) ** 2)) for p in obj.predict(candidates)]
    best = int(np.argmin(costs))
    return candidates[best], {"points": starts, "best_cost": 0.5 * costs[best], "initial_cost": 0.5 * costs[0],
                              "start": obj.values(candidates[best])}


def _covariance(vt, inv):
    """(J^T J)^-1 = sum_k v_k v_k^T / s_k^2 over the right singular vectors v_k; infinite
    variance for the parameters along an exactly flat direction (s_k = 0)."""
    n = vt.shape[1]
    cov = np.zeros((n, n))
    for k in range(vt.shape[0]):
        if np.isfinite(inv[k]):
            cov += inv[k] * np.outer(vt[k], vt[k])
        else:
            touched = np.abs(vt[k]) > 1e-9
            cov[np.ix_(touched, touched)] = np.inf
    return cov


# -- results ------------------------------------------------------------------------------
def write_config(result: CalibrationResult, input_text: str, path: Path, source: str) -> Path:
    """The calibrated configuration: the input YAML ``input_text`` with only the fitted values
    changed (:func:`calibrated_yaml`) under a comment naming the calibration; checked by
    loading it back."""
    stamp = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    header = [f"# Calibrated by gear-vibration calibrate ({stamp}) from {source}: {len(result.measurements)} points, "
              f"{result.residual} residual, cost {result.cost_before:.4g} -> {result.cost_after:.4g}.",
              "# Fitted (95 % interval):"]
    for row in result.parameter_table():
        flag = "" if row["identifiable"] else "  NOT IDENTIFIABLE"
        flag += f"  AT {row['at_bound'].upper()} BOUND" if row["at_bound"] else ""
        unit = f" {row['unit']}" if row["unit"] else ""
        header.append(f"#   {row['parameter']} = {row['estimate']:.6g}{unit} {interval_text(row)}{flag}")
    header.append("# Every other line is the input configuration's. Pairs are [gear 1, gear 2].")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    body = calibrated_yaml(_without_uncertainty(input_text), result.params, result.estimate, header)
    path.write_text(body.rstrip("\n") + "\n" + uncertainty_yaml(result, source))
    back = load_config(path)
    for p, v in zip(result.params, result.estimate):
        got = _dump_value(back.model_dump(), p.field)
        got = got[p.index or 0] if p.is_pair else got
        if not math.isclose(got, v, rel_tol=1e-7, abs_tol=1e-300):
            raise CalibrationError(f"{path}: {p.name} reads back as {got!r}, not {v!r}")
    return path


def _without_uncertainty(text: str) -> str:
    """``text`` less a top-level ``uncertainty:`` section and the comment lines just above it
    (an earlier calibration's, replaced by this one's)."""
    lines = text.splitlines(keepends=True)
    start = next((i for i, line in enumerate(lines) if line.startswith("uncertainty:")), None)
    if start is None:
        return text
    end = next((i for i in range(start + 1, len(lines)) if lines[i][:1].strip() and lines[i][0] != "#"), len(lines))
    while start > 0 and lines[start - 1].startswith("#"):
        start -= 1
    return "".join(lines[:start] + lines[end:])


def uncertainty_yaml(result: Uncertainty, source: str) -> str:
    """The calibrated YAML's ``uncertainty:`` section (config.UncertaintyConfig): the estimates
    (SI), bounds, scaling and the covariance of the scaled coordinates, from which an ensemble
    twin draws its members. A parameter the data do not determine (an infinite or undefined
    standard deviation) gets half its bounds' span and no correlation: its members spread
    over the bounds, as its interval does."""
    sd = np.asarray(result.sd_scaled, dtype=float).copy()
    corr = np.asarray(result.correlation, dtype=float).copy()
    free = ~np.isfinite(sd) | ~np.all(np.isfinite(corr), axis=1)
    for j in np.flatnonzero(free):
        p = result.params[j]
        sd[j] = 0.5 * abs(p.scaled(p.upper) - p.scaled(p.lower))
        corr[j, :], corr[:, j], corr[j, j] = 0.0, 0.0, 1.0
    cov = corr * np.outer(sd, sd)
    lines = ["# What the fit leaves uncertain, for an ensemble twin (ensemble > 1): estimates and bounds in SI,",
             "# covariance of the scaled coordinates (ln of the value for log scaling).",
             "uncertainty:", f"  source: {json.dumps(str(source))}", "  parameters:"]
    for p, v in zip(result.params, result.estimate):
        lines.append(f"    - {{name: {json.dumps(p.name)}, estimate: {v:.10g}, lower: {p.lower:.10g}, upper: {p.upper:.10g}, "
                     f"scaling: {'log' if p.log else 'linear'}}}")
    lines.append("  covariance:")
    lines += ["    - [" + ", ".join(f"{x:.8g}" for x in row) + "]" for row in 0.5 * (cov + cov.T)]
    return "\n".join(lines) + "\n"


def calibrated_yaml(text: str, params: list[Parameter], values, header: list[str]) -> str:
    """``text`` with each fitted value rewritten where it stands, in the unit and notation
    the file writes it in (``24 mm`` -> ``33.6 mm``, ``1.0e9 N/m`` -> ``2.99e9 N/m``), so that
    comments, order, flow or block style and spacing stay the user's; ``header`` (comment
    lines) above. ruamel.yaml's round-trip loader finds each value's line and column. A
    fitted field the file does not write is added, and the document then goes through
    ruamel.yaml's round-trip dump (comments and styles kept, spacing normalised)."""
    from ruamel.yaml import YAML

    rt = YAML()
    doc = rt.load(text)
    edits, exact = [], True
    for p, v in zip(params, values):
        for parent, key, old, new in _fitted_scalars(doc, p, v):
            where = _position(parent, key) if old is not None else None
            exact &= where is not None
            if where is not None:
                edits.append((*where, _is_flow(parent), old, new))
            parent[key] = YAML(typ="safe").load(new)
    body = _splice(text, edits) if exact else None
    if body is None:
        import io

        out = io.StringIO()
        rt.dump(doc, out)
        body = out.getvalue()
    return "\n".join(header) + "\n" + body


def _fitted_scalars(doc, p: Parameter, v: float):
    """(container, key, its value in the file or None, the new value's YAML text) of each
    scalar the fitted parameter ``p`` = ``v`` (SI) changes."""
    from ruamel.yaml.comments import CommentedMap

    node = doc
    *parents, leaf = p.field.split(".")
    for k in parents:
        if k not in node:
            node[k] = CommentedMap()
        node = node[k]
    current = node.get(leaf)
    if not p.is_pair:
        return [(node, leaf, current, _written_like(current, v, p))]
    pair = [v, v * p.ratio] if p.index is None else [v]
    if isinstance(current, list) and len(current) == 2:
        which = [0, 1] if p.index is None else [p.index]
        return [(current, i, current[i], _written_like(current[i], x, p)) for i, x in zip(which, pair)]
    if p.index is not None:
        raise CalibrationError(f"--fit {p.name}: the configuration file does not write {p.field} as a pair "
                               "[gear 1, gear 2]; write it so to fit one gear's value")
    # written as one value, or not at all: the pair in full, as a flow sequence
    return [(node, leaf, current, f"[{', '.join(_written_like(current, x, p) for x in pair)}]")]


def _written_like(old, si: float, p: Parameter) -> str:
    """YAML text of ``si`` in the notation of ``old``: in the file's unit (a bare number: SI),
    in exponent notation where the file writes it so (``1.0e9 N/m`` -> ``2.99876543e9 N/m``)."""
    if not (isinstance(old, str) and re.match(r"\s*[-+]?[\d.]+[eE]", old)):
        q = p.quantity(si)
        return q if isinstance(q, str) else repr(q)
    mantissa, exponent = f"{si / p.factor:.8e}".split("e")
    mantissa = mantissa.rstrip("0")
    mantissa += "0" if mantissa.endswith(".") else ""
    return f"{mantissa}e{int(exponent)}" + (f" {p.unit}" if p.unit else "")


def _position(parent, key) -> tuple[int, int] | None:
    try:
        return tuple(parent.lc.item(key)) if isinstance(parent, list) else tuple(parent.lc.value(key))
    except (KeyError, IndexError, AttributeError, TypeError):
        return None


def _is_flow(node) -> bool:
    return bool(getattr(node, "fa", None) is not None and node.fa.flow_style())


def _splice(text: str, edits: list) -> str | None:
    """Replace each (line, column, flow, old value, new text) scalar in ``text``, keeping an
    end-of-line comment at its column where the line leaves room; None if a scalar at its
    position does not read back as its old value (a form this does not rewrite in place)."""
    from ruamel.yaml import YAML

    safe = YAML(typ="safe")
    lines = text.splitlines(keepends=True)
    for line_no in sorted({e[0] for e in edits}):
        line = lines[line_no]
        original_width = len(line)
        for _, col, flow, old, new in sorted((e for e in edits if e[0] == line_no), key=lambda e: -e[1]):
            end = _scalar_end(line, col, flow)
            if safe.load(line[col:end]) != old:
                return None
            line = line[:col] + new + line[end:]
        lines[line_no] = _keep_comment_column(line, len(line) - original_width)
    return "".join(lines)


def _scalar_end(line: str, col: int, flow: bool) -> int:
    """End column of the scalar starting at ``col``: a closing quote, or (plain) the text
    up to an end-of-line comment, or in a flow collection up to its next , ] or }."""
    if line[col] in "\"'":
        close = line.find(line[col], col + 1)
        return close + 1 if close > 0 else len(line.rstrip("\r\n"))
    end = col
    body = line.rstrip("\r\n")
    while end < len(body) and not body.startswith(" #", end) and not (flow and body[end] in ",]}"):
        end += 1
    return len(body[:end].rstrip())


def _keep_comment_column(line: str, grown: int) -> str:
    """Move an end-of-line comment back by ``grown`` columns (at least one space before it)."""
    match = re.search(r"( +)#[^\"']*$", line)
    if not grown or not match:
        return line
    spaces = max(1, len(match.group(1)) - grown)
    return line[:match.start(1)] + " " * spaces + line[match.end(1):]


def write_report(result: CalibrationResult, folder: Path, config_path: Path) -> Path:
    """index.html, calibration.json, points.csv and the figures, in ``folder``."""
    import html

    from . import calibration_plots as plots

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    summary = result.to_json()
    summary["calibrated_config"] = str(config_path)
    (folder / "calibration.json").write_text(json.dumps(summary, indent=2))
    points = result.point_table()
    points.to_csv(folder / "points.csv", index=False)
    figures = {f"fit_{c}": plots.plot_fit(result, j, folder / f"fit_{c}.png")
               for j, c in enumerate(result.measurements.columns)}
    figures["residuals"] = plots.plot_residuals(result, folder / "residuals.png")
    if result.validation is not None:
        figures["cross_validation"] = plots.plot_validation(result, folder / "cross_validation.png")
    figures["correlation"] = plots.plot_correlation(result, folder / "correlation.png")

    def fmt(v):
        return "" if v is None else (f"{v:.5g}" if isinstance(v, float) else html.escape(str(v)))

    table = result.parameter_table()
    head = ["parameter", "unit", "initial", "estimate", "ci95", "lower_bound", "upper_bound", "identifiable",
            "at_bound", "note"]
    rows = "".join("<tr>" + "".join(f"<td>{fmt(interval_text(r) if h == 'ci95' else r[h])}</td>" for h in head)
                   + "</tr>" for r in table)
    names = [p.name for p in result.params]
    corr = "".join("<tr><th>" + html.escape(a) + "</th>" + "".join(f"<td>{fmt(float(v))}</td>" for v in row)
                   + "</tr>" for a, row in zip(names, result.correlation))
    warn = "".join(f"<li>{html.escape(w)}</li>" for w in result.warnings) or "<li>none</li>"
    parts = ["<!doctype html><html><head><meta charset='utf-8'><title>gear_vibration calibration</title>",
             "<style>body{font-family:sans-serif;max-width:1100px;margin:auto}img{max-width:100%}"
             "table{border-collapse:collapse;font-size:12px}td,th{padding:2px 6px;border-bottom:1px solid #ddd}"
             ".w{color:#a00}</style></head><body><h1>Calibration</h1>",
             f"<p>Measurements: {html.escape(result.measurements.source)} ({len(result.measurements)} points, columns "
             f"{html.escape(', '.join(result.measurements.columns))}); calibrated config: "
             f"<code>{html.escape(str(config_path))}</code>. Cost {result.cost_before:.4g} before, "
             f"{result.cost_after:.4g} after; residual variance {result.residual_variance:.4g} on {result.dof} "
             f"degrees of freedom; {html.escape(result.residual)} residual; {html.escape(result.status)}</p>",
             f"<p>Model evaluations: {result.evaluations['requested']} points requested, "
             f"{result.evaluations['computed']} simulated, {result.evaluations['cache_hits']} from the cache; "
             f"{result.wall_s:.1f} s.</p>",
             "<h2>Warnings</h2><ul class='w'>" + warn + "</ul>",
             "<h2>Estimates (95 % confidence intervals)</h2><p>Linearised in scaled coordinates and clipped to the "
             "bounds: \"unbounded\" where the interval reaches a bound.</p><table><tr>"
             + "".join(f"<th>{h}</th>" for h in head) + "</tr>" + rows + "</table>",
             _validation_html(result),
             "<h2>Correlation</h2><table><tr><th></th>" + "".join(f"<th>{html.escape(n)}</th>" for n in names)
             + "</tr>" + corr + "</table>",
             f"<p>Singular values of the weighted Jacobian (scaled coordinates): "
             f"{', '.join(f'{s:.4g}' for s in result.singular_values)}</p>",
             "<p>Files: <a href='calibration.json'>calibration.json</a>, <a href='points.csv'>points.csv</a></p>"]
    for name, p in figures.items():
        parts.append(f"<h2>{html.escape(name.replace('_', ' '))}</h2><img src='{Path(p).name}'>")
    parts.append("<h2>Points</h2>" + points.to_html(index=False, float_format=lambda v: f"{v:.4g}", border=0))
    parts.append("</body></html>")
    (folder / "index.html").write_text("\n".join(parts))
    return folder / "index.html"


def _validation_html(result: CalibrationResult) -> str:
    import html

    lines = validation_lines(result)
    if not lines:
        return "<p>No cross-validation (<code>--validate K</code>).</p>"
    items = "".join(f"<li>{html.escape(line.strip())}</li>" for line in lines[1:])
    return (f"<h2>Cross-validation</h2><p>{html.escape(lines[0])}: each point predicted by the fit of the fold "
            f"that left it out (columns <code>*_cv</code> and <code>fold</code> of points.csv).</p><ul>{items}</ul>")


# -- command line (the parser: cli.py) ---------------------------------------------------
def _report_folder(args) -> Path:
    return args.report or args.output.with_name(args.output.stem + "_report")


def _calibration_outputs(args, config_path):
    """The files ``calibrate`` writes, checked before any work (io.paths.output_files): the
    table extracted from --bag (MEASUREMENTS), the calibrated YAML (-o) and the report folder;
    none of them an input; and the --cache folder, written as points finish (a resumed fit
    reads it), none of those files. Yields {name: the path to write}."""
    from ..io.paths import check_writable, output_files, same_file

    inputs = {"--config": config_path, "--bag": args.bag}
    outputs = {} if args.extract_only else {"-o": args.output, "--report": _report_folder(args)}
    if args.bag is not None:
        outputs = {"MEASUREMENTS": args.measurements, **outputs}
    else:
        inputs["MEASUREMENTS"] = args.measurements
    if not args.extract_only:
        for name, path in {**inputs, **outputs}.items():
            if path is not None and same_file(args.cache, path):
                raise CalibrationError(f"--cache {args.cache} is {name} {path}: allowed a folder of its own")
        check_writable(args.cache, "--cache", folder=True)
    return output_files(outputs, inputs=inputs, folders=("--report",))


def cmd_calibrate(args) -> int:
    """``gear-vibration calibrate``: the arguments checked by the parser (cli.py); the rest here."""
    import yaml

    from .measurements import Measure, extract_steady_windows, read_measurements

    if args.extract_only:
        given = [name for name, value in (("-o", args.output), ("--report", args.report)) if value is not None]
        if given:
            raise CalibrationError(f"{' and '.join(given)} with --extract-only: it writes only the table "
                                   f"MEASUREMENTS ({args.measurements}); allowed {' and '.join(given)} without it")
    args.output = args.output or Path("results/calibrated.yaml")
    config_path = args.config or DEFAULT_CONFIG
    cfg = load_config(config_path)
    raw = yaml.safe_load(Path(config_path).read_text())
    speed, torque = (f"{t}:{f or 'data'}" for t, _, f in (args.speed.partition(":"), args.torque.partition(":")))
    if speed == torque and (args.bag or args.static_bag or args.runup_bag):
        raise CalibrationError(f"--torque {torque}: the same topic and field as --speed; allowed a signal of its own")
    if args.static_bag or args.runup_bag:  # from a slow roll and a run-up: study/identify.py
        from .identify import run_identification

        return run_identification(args, cfg, raw, config_path)
    if not args.fit and not args.extract_only:
        raise CalibrationError("calibrate: give at least one --fit PATH=LO:HI")
    params = parse_fits(args.fit, cfg, raw) if args.fit else []
    if args.bag is not None and not args.measure:
        raise CalibrationError("--bag: give at least one --measure COLUMN=TOPIC[:FIELD]")
    with _calibration_outputs(args, config_path) as files:
        if args.bag is not None:
            cfg.relief(args.relief)
            table = extract_steady_windows(
                args.bag, speed=args.speed, torque=args.torque, measures=[Measure.parse(s) for s in args.measure],
                z1=cfg.gear_pair.teeth[0], speed_unit=args.speed_unit, torque_unit=args.torque_unit,
                sample_period=args.sample_period, tolerance=args.steady_tolerance, settle=args.settle,
                min_duration=args.min_window, relief=args.relief)
            out = files["MEASUREMENTS"]
            if out.suffix.lower() in (".parquet", ".pq"):
                table.to_parquet(out, index=False)
            else:
                table.to_csv(out, index=False)
            # written with the calibration's other files, all of them or none
            later = "" if args.extract_only else " (written with the calibrated YAML when the calibration is done)"
            print(f"{len(table)} steady windows from {args.bag} -> {args.measurements}{later}")
            if args.extract_only:
                return 0
        meas = read_measurements(files.get("MEASUREMENTS", args.measurements), args.relief, name=args.measurements)
        if meas.ignored:
            print(f"ignoring columns that are not sweep outputs: {', '.join(meas.ignored)}")
        for p in params:
            print(f"fit {p.name} in [{p.display(p.lower):g}, {p.display(p.upper):g}] {p.unit or '(SI)'} "
                  f"from {p.display(p.initial):g} ({'log' if p.log else 'linear'} scale)")
        from ..cluster import cluster_options

        result = calibrate(cfg, params, meas, cluster=cluster_options(args), cache_dir=args.cache,
                           diff_step=args.diff_step, max_iterations=args.max_iterations, starts=args.starts,
                           residual=args.residual, validate=args.validate, progress=not args.quiet)
        write_config(result, Path(config_path).read_text(), files["-o"], str(args.measurements))
        write_report(result, files["--report"], args.output)
    index = _report_folder(args) / "index.html"
    for row in result.parameter_table():
        flags = ("" if row["identifiable"] else "  NOT IDENTIFIABLE") + \
                (f"  at {row['at_bound']} bound" if row["at_bound"] else "")
        unit = f" {row['unit']}" if row["unit"] else ""
        print(f"  {row['parameter']} = {row['estimate']:.5g}{unit}  95 % {interval_text(row)}{flags}")
    for w in result.warnings:
        print(f"warning: {w}")
    for line in validation_lines(result):
        print(line)
    e = result.evaluations
    print(f"cost {result.cost_before:.4g} -> {result.cost_after:.4g}; {e['requested']} point evaluations "
          f"({e['computed']} simulated, {e['cache_hits']} cached) in {result.wall_s:.1f} s")
    print(f"calibrated config: {args.output}; report: {index}")
    return 0
