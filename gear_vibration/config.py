"""Configuration: the gear pair, its supports, relief designs and solver settings.

A YAML file (``config/gear_pair.yaml``) is parsed into validated, frozen pydantic models.
Dimensional values are quantity strings such as ``"6 mm"`` or bare numbers in SI; both are
converted to SI floats here, so that nothing downstream ever sees a unit. Any error names
the field, the value and what is allowed.
"""

from __future__ import annotations

import math
from functools import lru_cache
from pathlib import Path
from typing import Annotated, Literal

import pint
import yaml
from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    ValidationError,
    field_validator,
    model_validator,
)

DEFAULT_CONFIG = Path(__file__).resolve().parent.parent / "config" / "gear_pair.yaml"


class ConfigError(ValueError):
    """A configuration that cannot be used; the message names every bad field."""


@lru_cache(maxsize=1)
def _units() -> pint.UnitRegistry:
    # cache_folder: pint parses its definitions once per machine, not on every start (0.6 s)
    return pint.UnitRegistry(cache_folder=":auto:")


def _quantity(si_unit: str):
    """A validator turning ``"6 mm"`` (or a bare SI number) into a float in ``si_unit``."""

    def parse(value):
        if isinstance(value, bool):
            raise ValueError(f"expected a quantity in {si_unit}, got {value!r}")
        if isinstance(value, (int, float)):
            return float(value)
        if not isinstance(value, str):
            raise ValueError(f"expected a quantity in {si_unit} (e.g. '1 {si_unit}'), got {value!r}")
        ureg = _units()
        try:
            q = ureg.Quantity(value)
        except Exception as exc:  # pint raises several unrelated types
            raise ValueError(f"cannot read {value!r} as a quantity: {exc}") from None
        try:
            return float(q.to(si_unit).magnitude)
        except pint.DimensionalityError:
            raise ValueError(
                f"{value!r} has units of {q.dimensionality}, expected a quantity convertible to {si_unit}"
            ) from None

    return BeforeValidator(parse)


Length = Annotated[float, _quantity("m")]
Mass = Annotated[float, _quantity("kg")]
Inertia = Annotated[float, _quantity("kg*m**2")]
Angle = Annotated[float, _quantity("rad")]
Pressure = Annotated[float, _quantity("Pa")]
LinearStiffness = Annotated[float, _quantity("N/m")]
AngularStiffness = Annotated[float, _quantity("N*m/rad")]
Duration = Annotated[float, _quantity("s")]
Speed = Annotated[float, _quantity("rad/s")]


def _pair(kind, **limits):
    return Annotated[tuple[Annotated[kind, Field(**limits)], Annotated[kind, Field(**limits)]], Field()]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class GearPairConfig(_Strict):
    """Geometry, material and inertia of the pair; SI units throughout (see the YAML)."""

    teeth: tuple[Annotated[int, Field(ge=12, le=400)], Annotated[int, Field(ge=12, le=400)]]
    module: Annotated[Length, Field(gt=0.0, le=0.1)]
    pressure_angle: Annotated[Angle, Field(ge=math.radians(10.0), le=math.radians(35.0))]
    addendum_coefficient: Annotated[float, Field(gt=0.5, le=1.5)]
    dedendum_coefficient: Annotated[float, Field(gt=0.8, le=1.6)]
    root_fillet_coefficient: Annotated[float, Field(ge=0.0, le=0.6)]
    face_width: Annotated[Length, Field(gt=0.0, le=1.0)]
    youngs_modulus: Annotated[Pressure, Field(gt=1e9, le=1e12)]
    poisson_ratio: Annotated[float, Field(gt=0.0, lt=0.5)]
    bore_to_root_ratio: Annotated[float, Field(ge=0.1, le=0.9)]
    mass: _pair(Mass, gt=0.0, le=1e4)
    rocking_inertia: _pair(Inertia, gt=0.0, le=1e3)
    polar_inertia: _pair(Inertia, gt=0.0, le=1e3)
    backlash: Annotated[Length, Field(ge=0.0, le=5e-3)]
    center_distance_deviation: Annotated[Length, Field(ge=-1e-3, le=1e-3)]
    eccentricity: _pair(Length, ge=0.0, le=1e-3)
    eccentricity_phase: _pair(Angle, ge=-2 * math.pi, le=2 * math.pi)
    load_lever: Annotated[Length, Field(ge=-0.5, le=0.5)]

    @model_validator(mode="after")
    def _contact_ratio(self):
        # Imported here: geometry depends on this module's types only through plain floats.
        from .model.geometry import GearGeometry

        geo = GearGeometry.from_config(self)
        if not 1.0 < geo.contact_ratio < 2.0:
            raise ValueError(
                f"transverse contact ratio {geo.contact_ratio:.3f} is outside (1, 2): the mesh "
                "model handles one or two tooth pairs in contact"
            )
        return self


class SupportConfig(_Strict):
    bearing_stiffness: _pair(LinearStiffness, gt=0.0, le=1e12)
    rocking_stiffness: _pair(AngularStiffness, gt=0.0, le=1e10)
    damping_ratio: Annotated[float, Field(ge=0.0, le=0.5)]


class MeshConfig(_Strict):
    damping_ratio: Annotated[float, Field(ge=0.0, le=0.5)]
    damping_form: Literal["constant", "study"] = "constant"
    gyroscopic: Literal["standard", "study", "none"] = "standard"


class ReliefConfig(_Strict):
    """Linear tip relief: ``length`` along the line of action from the tip, ``amount`` at the tip."""

    length: Annotated[Length, Field(ge=0.0, le=0.05)]
    amount: Annotated[Length, Field(ge=0.0, le=5e-4)]

    @model_validator(mode="after")
    def _both_or_neither(self):
        if (self.length == 0.0) != (self.amount == 0.0):
            raise ValueError("length and amount must both be zero (no relief) or both positive")
        return self


class SolverConfig(_Strict):
    time_step: Literal["auto"] | Annotated[Duration, Field(gt=1e-8, le=1e-4)] = "auto"
    max_speed: Annotated[Speed, Field(gt=0.0, le=2000.0)]
    steps_per_mesh_period: Annotated[int, Field(ge=16, le=10000)] = 64
    steps_per_highest_period: Annotated[int, Field(ge=10, le=10000)] = 40
    stiffness_table_points: Annotated[int, Field(ge=51, le=100001)] = 1201


class StudyConfig(_Strict):
    gear_pair: GearPairConfig
    supports: SupportConfig
    mesh: MeshConfig
    reliefs: dict[str, ReliefConfig]
    solver: SolverConfig

    @field_validator("reliefs")
    @classmethod
    def _some_reliefs(cls, value):
        if not value:
            raise ValueError("at least one relief design is required")
        return value

    def relief(self, name: str) -> ReliefConfig:
        try:
            return self.reliefs[name]
        except KeyError:
            raise ConfigError(
                f"relief design {name!r} is not defined; defined: {', '.join(self.reliefs)}"
            ) from None


def _describe(error: ValidationError) -> str:
    lines = []
    for e in error.errors():
        field = ".".join(str(p) for p in e["loc"]) or "(top level)"
        value = e.get("input")
        msg = e["msg"]
        ctx = e.get("ctx") or {}
        allowed = ", ".join(f"{k} {v}" for k, v in ctx.items() if k in ("ge", "gt", "le", "lt"))
        shown = repr(value) if not isinstance(value, dict) else "{...}"
        lines.append(f"  {field} = {shown}: {msg}" + (f" (allowed: {allowed}, SI units)" if allowed else ""))
    return "invalid gear pair configuration:\n" + "\n".join(lines)


def parse_config(data: dict) -> StudyConfig:
    """Validate a configuration mapping; raise :class:`ConfigError` naming every bad field."""
    try:
        return StudyConfig.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(_describe(exc)) from None


def load_config(path: str | Path | None = None) -> StudyConfig:
    """Load and validate a YAML configuration (default: ``config/gear_pair.yaml``)."""
    path = Path(path) if path is not None else DEFAULT_CONFIG
    try:
        data = yaml.safe_load(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"configuration file {path} does not exist") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path} is not valid YAML: {exc}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path} must hold a mapping with gear_pair, supports, mesh, reliefs, solver")
    return parse_config(data)
