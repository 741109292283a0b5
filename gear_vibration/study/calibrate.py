"""Calibration: fit uncertain gear pair parameters to rig measurements, with confidence intervals.

``gear-vibration calibrate MEASUREMENTS --fit PATH=LO:HI [--fit ...] -o calibrated.yaml``

* **Parameters** are numeric fields of the configuration by dotted path
  (``gear_pair.face_width``, ``supports.bearing_stiffness``, ``mesh.damping_ratio``,
  ``reliefs.long.amount``, ...), bounded by ``LO:HI`` in the unit the config file writes
  the field in (``gear_pair.face_width=20:40`` is 20..40 mm when the file says ``24 mm``),
  or as quantities (``20mm:40mm``). A pair ``[gear 1, gear 2]`` is fitted as one parameter
  (gear 1's value; gear 2 keeps its ratio to gear 1, i.e. the same value when they are
  equal) or each value on its own as ``PATH[0]`` and ``PATH[1]``.
* **Residuals**, one per measured cell: (predicted - measured) / sigma, with the
  ``<column>_sigma`` of the table where given, else relative, (predicted - measured) /
  |measured|. A point whose simulation diverges scores :data:`FAILED_RESIDUAL`.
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
  freedom, mapped back through the scaling (asymmetric for log-scaled parameters). A
  parameter is *not identifiable* when its 95 % interval is as wide as its bounds or it
  lies along a near-flat direction of the fit (singular value below ``FLAT`` times the
  largest); *at its bound* when the fit stops on a bound (the interval then means little).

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

# Only light imports here: the CLI builds this module's parser on every start.
from ..errors import UserError
from ..config import DEFAULT_CONFIG, ConfigError, StudyConfig, load_config, parse_config

FAILED_RESIDUAL = 100.0   # residual of a point whose simulation failed (sigma units)
FLAT = 1e-3               # singular value ratio below which a direction of the fit counts as flat
CONFIDENCE = 0.95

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
    from ..config import _units

    if isinstance(raw_value, str):
        m = re.fullmatch(r"\s*([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)\s*(.*?)\s*", raw_value)
        if m and m.group(2):
            magnitude, unit = float(m.group(1)), m.group(2)
            if magnitude != 0.0 and si_value != 0.0:
                return unit, si_value / magnitude
            return unit, float(_units().Quantity(1.0, unit).to_base_units().magnitude)
    return "", 1.0


def _bound(text: str, spec: str, unit: str, factor: float) -> float:
    from ..config import _units

    text = text.strip()
    try:
        return float(text) * factor
    except ValueError:
        pass
    ureg = _units()
    try:
        q = ureg.Quantity(text)
        return float(q.to(unit).magnitude) * factor if unit else float(q.to_base_units().magnitude)
    except Exception:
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
    """A re-validated copy of ``cfg`` with the parameters set to ``values`` (SI)."""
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
    return parse_config(data)


# -- the fit ------------------------------------------------------------------------------
class Objective:
    """Weighted residuals and their Jacobian in scaled coordinates; every prediction a
    batch of steady-state points on the runner. Predictions are remembered by their exact
    scaled coordinates, so least_squares' repeated requests cost nothing."""

    def __init__(self, cfg: StudyConfig, params: list[Parameter], meas: Measurements, runner, *,
                 diff_step: float = 0.01, bar=None):
        from .sweep import Point

        self.cfg, self.params, self.meas, self.runner, self.bar = cfg, params, meas, runner, bar
        self.diff_step = diff_step
        self.points = [Point(str(r.relief), float(r.speed_rpm), float(r.torque_nm)) for r in meas.points.itertuples()]
        self.mask = np.isfinite(meas.values)
        self.scale = np.where(np.isfinite(meas.sigma), meas.sigma, np.abs(meas.values))
        self.lower = np.array([p.scaled(p.lower) for p in params])
        self.upper = np.array([p.scaled(p.upper) for p in params])
        self._memo: dict[bytes, np.ndarray] = {}
        self.rows: dict[bytes, list[dict]] = {}
        self.predictions = 0   # model evaluations requested (points), cache hits included
        self.residual_calls = 0
        self.jacobian_calls = 0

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
        r = (pred - self.meas.values) / self.scale
        r = np.where(np.isfinite(pred), r, FAILED_RESIDUAL)
        return r[self.mask]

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


def _number(v) -> float:
    try:
        return float(v)
    except (TypeError, ValueError):
        return float("nan")


@dataclass
class CalibrationResult:
    params: list[Parameter]
    measurements: Measurements
    config: StudyConfig
    initial: list[float]
    estimate: list[float]
    sd_scaled: np.ndarray
    interval: list[tuple[float, float]]
    correlation: np.ndarray
    singular_values: np.ndarray
    directions: np.ndarray           # rows: right singular vectors (scaled coordinates)
    at_bound: list[str]              # '' / 'lower' / 'upper'
    identifiable: list[bool]
    reasons: list[str]
    predicted_before: np.ndarray
    predicted_after: np.ndarray
    residuals_before: np.ndarray     # (points, columns) weighted, NaN where not measured
    residuals_after: np.ndarray
    cost_before: float
    cost_after: float
    dof: int
    residual_variance: float
    status: str
    screening: dict
    iterations: dict
    evaluations: dict
    wall_s: float
    warnings: list[str] = field(default_factory=list)

    def parameter_table(self) -> list[dict]:
        rows = []
        for j, p in enumerate(self.params):
            lo, hi = self.interval[j]
            rows.append({
                "parameter": p.name, "unit": p.unit, "scaling": "log" if p.log else "linear",
                "lower_bound": p.display(p.lower), "upper_bound": p.display(p.upper),
                "initial": p.display(self.initial[j]), "estimate": p.display(self.estimate[j]),
                "ci95_low": p.display(lo), "ci95_high": p.display(hi),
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
            "measurements": m.source, "columns": m.columns, "points": len(m),
            "parameters": self.parameter_table(),
            "correlation": {"parameters": [p.name for p in self.params], "matrix": clean(self.correlation)},
            "singular_values": clean(self.singular_values),
            "flat_directions": [dict(zip([p.name for p in self.params], clean(v)))
                                for s, v in zip(self.singular_values, self.directions)
                                if s < FLAT * max(self.singular_values.max(), 1e-300)],
            "cost_before": self.cost_before, "cost_after": self.cost_after, "dof": self.dof,
            "residual_variance": self.residual_variance,
            "residual_rms": math.sqrt(2 * self.cost_after / max(self.residuals_after[np.isfinite(self.residuals_after)].size, 1)),
            "status": self.status, "screening": self.screening, "iterations": self.iterations, "evaluations": self.evaluations,
            "wall_s": round(self.wall_s, 2), "warnings": self.warnings,
        }

    def point_table(self):
        """Per point and column: measured, predicted before and after, weighted residual after."""
        df = self.measurements.points.copy()
        for j, c in enumerate(self.measurements.columns):
            df[c] = self.measurements.values[:, j]
            df[f"{c}_before"] = self.predicted_before[:, j]
            df[f"{c}_after"] = self.predicted_after[:, j]
            df[f"{c}_residual"] = self.residuals_after[:, j]
        return df


def calibrate(cfg: StudyConfig, params: list[Parameter], meas: Measurements, *, scheduler: str | None = None,
              workers: int | None = None, cache_dir: Path | None = None, diff_step: float = 0.01,
              max_iterations: int = 40, xtol: float = 1e-4, ftol: float = 1e-6, starts: int = 32,
              progress: bool = True, runner=None, cluster=None) -> CalibrationResult:
    """Fit ``params`` of ``cfg`` to ``meas``; see the module docstring for the method.

    ``starts``: quasi-random (scrambled Sobol, seeded) points of the bounds screened with the
    initial configuration in one batch; the local fit starts from the lowest cost. A
    resonant response has local minima wherever a resonance of the model can be matched to
    the wrong measured peak, and a start from the initial configuration alone often ends in
    one. 0: start from the initial configuration.
    ``runner``: a :class:`~gear_vibration.study.sweep.PointRunner` to use (and leave open).
    ``cluster``: where the points run (gear_vibration.cluster), else ``scheduler``/``workers``.
    """
    from scipy import stats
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
    t0 = time.perf_counter()
    own = runner is None
    runner = runner or PointRunner(scheduler=scheduler, cache_dir=cache_dir, workers=workers, cluster=cluster)
    hits0, computed0 = runner.hits, runner.computed
    bar = tqdm(total=0, desc="calibrate", unit="pt", disable=not progress, file=sys.stderr)
    try:
        obj = Objective(cfg, params, meas, runner, diff_step=diff_step, bar=bar)
        u0 = np.array([p.scaled(p.initial) for p in params])
        start, screened = _screen(obj, u0, starts)
        fit = least_squares(obj.residuals, start, jac=obj.jacobian, bounds=(obj.lower, obj.upper), method="trf",
                            x_scale=1.0, xtol=xtol, ftol=ftol, gtol=1e-10, max_nfev=max_iterations)
        u = fit.x
        J = obj.jacobian(u)
        before, after = obj.predict([u0, u])
    finally:
        bar.close()
        if own:
            runner.close()

    r = obj.weighted(after)
    dof = m - n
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
    values = obj.values(u)
    interval, at_bound, ident, reasons = [], [], [], []
    for j, p in enumerate(params):
        half = tq * sd[j]
        lo_u, hi_u = u[j] - half, u[j] + half
        interval.append((_unscaled_any(p, lo_u), _unscaled_any(p, hi_u)))
        span = obj.upper[j] - obj.lower[j]
        bound = ""
        if fit.active_mask[j] < 0 or u[j] - obj.lower[j] < 1e-6 * span:
            bound = "lower"
        elif fit.active_mask[j] > 0 or obj.upper[j] - u[j] < 1e-6 * span:
            bound = "upper"
        at_bound.append(bound)
        on_flat = bool(np.any(flat & (vt[:, j] ** 2 > 0.5)))
        wide = not (2 * half < span)
        ok = not (on_flat or wide)
        ident.append(ok)
        why = []
        if on_flat:
            why.append("lies along a near-flat direction of the fit (singular value "
                       f"{sv[flat].min():.3g} vs {smax:.3g})")
        if wide:
            why.append("its 95 % interval is wider than its bounds")
        if bound:
            why.append(f"stopped at its {bound} bound: widen it or fix the parameter")
        reasons.append("; ".join(why))
    warnings = []
    for j, p in enumerate(params):
        if not ident[j]:
            warnings.append(f"{p.name} is not identifiable from these measurements: {reasons[j]}")
        elif at_bound[j]:
            warnings.append(f"{p.name} {reasons[j]}")
    from ..model.blank import blank_warnings

    warnings += blank_warnings(cfg, apply_values(cfg, params, values), [p.field for p in params])
    failed = int((~np.isfinite(after) & obj.mask).sum())
    if failed:
        warnings.append(f"{failed} predicted values at the estimate are missing (simulation failed)")

    def grid(pred):
        w = np.full(pred.shape, np.nan)
        w[obj.mask] = obj.weighted(pred)
        return w

    rb = obj.weighted(before)
    return CalibrationResult(
        params=params, measurements=meas, config=apply_values(cfg, params, values), initial=[p.initial for p in params],
        estimate=values, sd_scaled=sd, interval=interval, correlation=corr, singular_values=sv, directions=vt,
        at_bound=at_bound, identifiable=ident, reasons=reasons, predicted_before=before, predicted_after=after,
        residuals_before=grid(before), residuals_after=grid(after), cost_before=0.5 * float(rb @ rb),
        cost_after=0.5 * float(r @ r), dof=dof, residual_variance=s2, status=fit.message,
        screening=screened,
        iterations={"residuals": obj.residual_calls, "jacobians": obj.jacobian_calls, "nfev": int(fit.nfev),
                    "njev": int(fit.njev or 0)},
        evaluations={"requested": obj.predictions, "computed": runner.computed - computed0,
                     "cache_hits": runner.hits - hits0},
        wall_s=time.perf_counter() - t0, warnings=warnings)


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


def _unscaled_any(p: Parameter, u: float) -> float:
    if not math.isfinite(u):
        return (math.inf if u > 0 else 0.0) if p.log else (math.inf if u > 0 else -math.inf)
    try:
        return p.unscaled(u)
    except OverflowError:
        return math.inf


# -- results ------------------------------------------------------------------------------
def write_config(result: CalibrationResult, raw: dict, path: Path, source: str) -> Path:
    """The calibrated configuration: the input file's content with the fitted values replaced,
    written in the file's own units (quantity strings); checked by loading it back."""
    import yaml

    data = copy.deepcopy(raw)
    for p, v in zip(result.params, result.estimate):
        *parents, leaf = p.field.split(".")
        node = data
        for k in parents:
            node = node.setdefault(k, {})
        if p.is_pair:
            current = node.get(leaf)
            dumped = _dump_value(result.config.model_dump(), p.field)
            pair = list(current) if isinstance(current, list) and len(current) == 2 else [p.quantity(x) for x in dumped]
            if p.index is None:
                pair = [p.quantity(v), p.quantity(v * p.ratio)]
            else:
                pair[p.index] = p.quantity(v)
            node[leaf] = pair
        else:
            node[leaf] = p.quantity(v)
    lines = [f"# Calibrated by gear-vibration calibrate from {source} ({time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}).",
             "# Fitted (95 % interval):"]
    for row in result.parameter_table():
        flag = "" if row["identifiable"] else "  NOT IDENTIFIABLE"
        flag += f"  AT {row['at_bound'].upper()} BOUND" if row["at_bound"] else ""
        unit = f" {row['unit']}" if row["unit"] else ""
        lines.append(f"#   {row['parameter']} = {row['estimate']:.6g}{unit} "
                     f"[{row['ci95_low']:.4g}, {row['ci95_high']:.4g}]{flag}")
    lines.append("# Every other value is the input configuration's. Pairs are [gear 1, gear 2].")
    text = "\n".join(lines) + "\n" + yaml.safe_dump(data, sort_keys=False, default_flow_style=None, width=120)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    back = load_config(path)
    for p, v in zip(result.params, result.estimate):
        got = _dump_value(back.model_dump(), p.field)
        got = got[p.index or 0] if p.is_pair else got
        if not math.isclose(got, v, rel_tol=1e-7, abs_tol=1e-300):
            raise CalibrationError(f"{path}: {p.name} reads back as {got!r}, not {v!r}")
    return path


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
    figures["correlation"] = plots.plot_correlation(result, folder / "correlation.png")

    def fmt(v):
        return "" if v is None else (f"{v:.5g}" if isinstance(v, float) else html.escape(str(v)))

    table = result.parameter_table()
    head = ["parameter", "unit", "initial", "estimate", "ci95_low", "ci95_high", "lower_bound", "upper_bound",
            "identifiable", "at_bound", "note"]
    rows = "".join("<tr>" + "".join(f"<td>{fmt(r[h])}</td>" for h in head) + "</tr>" for r in table)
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
             f"degrees of freedom; {html.escape(result.status)}</p>",
             f"<p>Model evaluations: {result.evaluations['requested']} points requested, "
             f"{result.evaluations['computed']} simulated, {result.evaluations['cache_hits']} from the cache; "
             f"{result.wall_s:.1f} s.</p>",
             "<h2>Warnings</h2><ul class='w'>" + warn + "</ul>",
             "<h2>Estimates (95 % confidence intervals)</h2><table><tr>"
             + "".join(f"<th>{h}</th>" for h in head) + "</tr>" + rows + "</table>",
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


# -- command line -------------------------------------------------------------------------
HELP = """Fit configuration parameters to rig measurements (bounded least squares on Dask).

MEASUREMENTS is a CSV or Parquet table, one row per steady operating point: speed_rpm,
torque_nm, optionally relief, and measured columns named as the sweep table's (e.g.
p2p_force_n, dte_rms_m, order1_n), each with an optional <column>_sigma. With --bag, the
table is first extracted from a recording's steady windows and written to MEASUREMENTS.

--fit PATH=LO:HI: a numeric config field by dotted path, bounds in the unit the config file
writes it in (or quantities, 20mm:40mm). A pair is fitted as one (PATH) or per gear
(PATH[0], PATH[1])."""


def add_parser(sub) -> None:
    """Register ``calibrate`` on the CLI's subparsers."""
    import argparse

    p = sub.add_parser("calibrate", help="fit config parameters to rig measurements; calibrated YAML and report",
                       description=HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("measurements", type=Path, help="table (.csv or .parquet); with --bag: the table written")
    p.add_argument("--fit", action="append", default=[], metavar="PATH=LO:HI", help="a parameter and its bounds")
    p.add_argument("--config", type=Path, default=None, help="gear pair YAML to start from (default: config/gear_pair.yaml)")
    p.add_argument("--relief", default="none", help="relief design of rows without a relief column (default: none)")
    p.add_argument("-o", "--output", type=Path, default=Path("results/calibrated.yaml"), help="calibrated config YAML")
    p.add_argument("--report", type=Path, default=None, help="report folder (default: <output>_report)")
    from ..cli import add_cluster_options

    add_cluster_options(p)
    p.add_argument("--cache", type=Path, default=Path("results/cache"), help="per-point cache folder (resume)")
    p.add_argument("--max-iterations", type=int, default=40, help="residual evaluations of least_squares (max_nfev)")
    p.add_argument("--diff-step", type=float, default=0.01, help="finite-difference step in scaled coordinates")
    p.add_argument("--starts", type=int, default=32, help="Sobol points of the bounds screened for the start (0: none)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    g = p.add_argument_group("from a recording (rosbag2 MCAP)")
    g.add_argument("--bag", type=Path, default=None, help="recording to extract the steady windows from")
    g.add_argument("--speed", default="/rig/speed", help="TOPIC[:FIELD] of gear 1 speed")
    g.add_argument("--torque", default="/rig/torque", help="TOPIC[:FIELD] of input torque")
    g.add_argument("--speed-unit", default="rpm", choices=["rpm", "rad/s"])
    g.add_argument("--torque-unit", default="N*m", choices=["N*m", "kN*m"])
    g.add_argument("--measure", action="append", default=[], metavar="COLUMN=TOPIC[:FIELD][@STAT]",
                   help="measured signal -> sweep column; STAT mean|p2p|rms|order<k> (default from the column name "
                        "for arrays, mean for numbers)")
    g.add_argument("--sample-period", default=None, help="of array signals: seconds, or the message field holding it")
    g.add_argument("--steady-tolerance", type=float, default=0.01, help="relative speed/torque band of a window")
    g.add_argument("--settle", type=float, default=0.5, help="s dropped at the start of each window")
    g.add_argument("--min-window", type=float, default=0.5, help="s of window left after --settle")
    g.add_argument("--extract-only", action="store_true", help="write the table from --bag and stop")
    from .identify import add_identify_options

    add_identify_options(p)
    p.set_defaults(func=cmd_calibrate)


def cmd_calibrate(args) -> int:
    from ..io.bag import BagError
    from .identify import IdentificationError
    from .measurements import MeasurementError

    try:
        return _run(args)
    except (CalibrationError, MeasurementError, ConfigError, BagError, IdentificationError) as exc:
        print(f"error: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2


def _run(args) -> int:
    import yaml

    from .measurements import Measure, extract_steady_windows, read_measurements

    config_path = args.config or DEFAULT_CONFIG
    cfg = load_config(config_path)
    raw = yaml.safe_load(Path(config_path).read_text())
    if args.static_bag or args.runup_bag:  # from a slow roll and a run-up: study/identify.py
        from .identify import run_identification

        return run_identification(args, cfg, raw)
    if not args.fit and not args.extract_only:
        raise CalibrationError("calibrate: give at least one --fit PATH=LO:HI")
    params = parse_fits(args.fit, cfg, raw) if args.fit else []
    for name, v, ok, allowed in (("--max-iterations", args.max_iterations, args.max_iterations >= 1, "an integer >= 1"),
                                 ("--diff-step", args.diff_step, 0 < args.diff_step < 1, "0 < step < 1"),
                                 ("--starts", args.starts, args.starts >= 0, "an integer >= 0")):
        if not ok:
            raise CalibrationError(f"{name} {v}: allowed {allowed}")
    if args.bag is not None:
        if not args.measure:
            raise CalibrationError("--bag: give at least one --measure COLUMN=TOPIC[:FIELD]")
        for name, v in (("--steady-tolerance", args.steady_tolerance), ("--settle", args.settle),
                        ("--min-window", args.min_window)):
            if not (math.isfinite(v) and v >= 0):
                raise CalibrationError(f"{name} {v}: allowed a value >= 0")
        cfg.relief(args.relief)
        table = extract_steady_windows(
            args.bag, speed=args.speed, torque=args.torque, measures=[Measure.parse(s) for s in args.measure],
            z1=cfg.gear_pair.teeth[0], speed_unit=args.speed_unit, torque_unit=args.torque_unit,
            sample_period=args.sample_period, tolerance=args.steady_tolerance, settle=args.settle,
            min_duration=args.min_window, relief=args.relief)
        out = args.measurements
        out.parent.mkdir(parents=True, exist_ok=True)
        table.to_parquet(out, index=False) if out.suffix.lower() in (".parquet", ".pq") else table.to_csv(out, index=False)
        print(f"{len(table)} steady windows from {args.bag} -> {out}")
        if args.extract_only:
            return 0
    meas = read_measurements(args.measurements, args.relief)
    if meas.ignored:
        print(f"ignoring columns that are not sweep outputs: {', '.join(meas.ignored)}")
    for p in params:
        print(f"fit {p.name} in [{p.display(p.lower):g}, {p.display(p.upper):g}] {p.unit or '(SI)'} "
              f"from {p.display(p.initial):g} ({'log' if p.log else 'linear'} scale)")
    from ..cli import cluster_options

    result = calibrate(cfg, params, meas, cluster=cluster_options(args), cache_dir=args.cache,
                       diff_step=args.diff_step, max_iterations=args.max_iterations, starts=args.starts,
                       progress=not args.quiet)
    write_config(result, raw, args.output, str(args.measurements))
    folder = args.report or args.output.with_name(args.output.stem + "_report")
    index = write_report(result, folder, args.output)
    for row in result.parameter_table():
        flags = ("" if row["identifiable"] else "  NOT IDENTIFIABLE") + \
                (f"  at {row['at_bound']} bound" if row["at_bound"] else "")
        unit = f" {row['unit']}" if row["unit"] else ""
        print(f"  {row['parameter']} = {row['estimate']:.5g}{unit}  95 % [{row['ci95_low']:.4g}, "
              f"{row['ci95_high']:.4g}]{flags}")
    for w in result.warnings:
        print(f"warning: {w}")
    e = result.evaluations
    print(f"cost {result.cost_before:.4g} -> {result.cost_after:.4g}; {e['requested']} point evaluations "
          f"({e['computed']} simulated, {e['cache_hits']} cached) in {result.wall_s:.1f} s")
    print(f"calibrated config: {args.output}; report: {index}")
    return 0
