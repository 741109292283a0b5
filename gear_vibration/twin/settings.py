"""The twin's settings: one schema, with defaults read from ``config/node.yaml`` only.

``config/node.yaml`` (the ``/gear_vibration: ros__parameters:`` layout) is the one place the
twin's defaults live. The node declares its ROS parameters from :data:`PARAMETERS` with those
defaults; the replay, the demo and the command line read the same file, so a relief design or
a block rate means the same thing everywhere. Values in the file and in ROS parameters are in
the units a person types (r/min for speeds); :class:`TwinSettings` holds them in SI.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

from ..config import DEFAULT_NODE_PARAMS, ConfigError, load_yaml
from ..units import RPM
from .residual import OUTPUTS

NODE_NAME = "gear_vibration"


@dataclass(frozen=True)
class Parameter:
    """A node parameter: what it means, its unit, and the range it must lie in (None: any)."""

    description: str
    limits: tuple | None = None


PARAMETERS = {
    "config_file": Parameter("gear pair YAML; empty: the package's config/gear_pair.yaml"),
    "relief": Parameter("relief design defined in the gear pair config"),
    "input_type": Parameter("float64: std_msgs/Float64 on speed_topic and torque_topic; "
                            "joint_state: sensor_msgs/JointState velocity/effort on joint_topic"),
    "speed_topic": Parameter("gear 1 speed topic (std_msgs/Float64)"),
    "torque_topic": Parameter("input torque topic (std_msgs/Float64), N m"),
    "joint_topic": Parameter("sensor_msgs/JointState topic (input_type joint_state)"),
    "joint_index": Parameter("index of gear 1's shaft in the JointState arrays", (0, 1000)),
    "speed_unit": Parameter("unit of the speed values: rpm or rad/s"),
    "max_speed": Parameter("speeds above this are rejected, r/min", (1.0, 30000.0)),
    "max_torque": Parameter("torques above this are rejected, N m", (1.0, 1.0e6)),
    "stale_after": Parameter("stamped inputs older than this are rejected; silence longer than this "
                             "is reported as stale, s", (0.01, 60.0)),
    "block_rate": Parameter("prediction blocks per second of node time, Hz", (5.0, 200.0)),
    "output_rate": Parameter("samples per second in the published arrays, Hz", (100.0, 200000.0)),
    "summary_rate": Parameter("summaries per second, Hz", (0.1, 50.0)),
    "summary_window": Parameter("simulated time summarised, s", (0.05, 60.0)),
    "mesh_orders": Parameter("mesh orders whose amplitudes the summary carries", (1, 50)),
    "max_lag": Parameter("when the twin falls this far behind the clock it skips ahead, s", (0.05, 60.0)),
    "gap": Parameter("silence longer than max_gap: hold (go on with the last inputs) or restart "
                     "(wait, then restart from static equilibrium at the next inputs)"),
    "max_gap": Parameter("silence longer than this is a gap, s", (0.01, 3600.0)),
    "max_hold": Parameter("silence longer than this ends the segment under either gap policy (the "
                          "next inputs restart the twin): a hold never simulates more, s", (0.01, 3600.0)),
    "mcap_path": Parameter("rosbag2 output for inputs and predictions: a path ending in .mcap is one MCAP "
                           "file, any other a new bag folder (metadata.yaml + <name>_0.mcap); empty: none"),
    "rrd_path": Parameter("Rerun recording file (.rrd); empty: none (rerun_connect may be set as well)"),
    "rerun_connect": Parameter("gRPC URL of a running Rerun viewer, e.g. rerun+http://127.0.0.1:9876/proxy"),
    "inject_blowup_after": Parameter("fault injection for tests: poison the state once after this much "
                                     "simulated time, s (0: never)", (0.0, 1.0e6)),
    # measured vibration signal and residuals (twin/residual.py); measured_topic empty: none
    "measured_topic": Parameter("topic of a measured vibration signal to compare with the twin; empty: none"),
    "measured_type": Parameter("its message type, pkg/msg/Type (imported by name), e.g. "
                               "gear_vibration_msgs/msg/SampledSignal or std_msgs/msg/Float64MultiArray"),
    "measured_field": Parameter("field path of the samples in the message: a number (one sample per "
                                "message) or an array (a block of samples), e.g. data or wrench.force.x"),
    "measured_period_field": Parameter("field path of the sample period (s) of an array; empty: "
                                       "measured_sample_period"),
    "measured_sample_period": Parameter("sample period of an array without a period field, s", (0.0, 1.0)),
    "measured_output": Parameter("twin output the measured signal corresponds to: "
                                 + " | ".join(OUTPUTS)),
    "measured_unit": Parameter("unit of the measured values after the gain: N, kN, m, mm, um, rad, ..."),
    "measured_gain": Parameter("factor applied to the raw measured values (sensor sensitivity)", (-1.0e12, 1.0e12)),
    "residual_sidebands": Parameter("sidebands at the gear 1 shaft frequency on each side of a mesh "
                                    "order compared", (0, 20)),
    "residual_warn": Parameter("relative residual above which /diagnostics says WARN", (0.001, 100.0)),
    "residual_error": Parameter("relative residual above which /diagnostics says ERROR", (0.001, 100.0)),
    "residual_clear": Parameter("a level clears below this fraction of its threshold (hysteresis)", (0.05, 1.0)),
    "residual_raise_after": Parameter("windows in a row above a threshold that raise its level", (1, 100)),
    "residual_clear_after": Parameter("windows in a row below the clear level that lower it", (1, 100)),
}

CHOICES = {
    "input_type": ("float64", "joint_state"),
    "speed_unit": ("rpm", "rad/s"),
    "gap": ("hold", "restart"),
    "measured_output": tuple(OUTPUTS),
}


def node_parameters(path: str | Path | None = None) -> dict:
    """The ``ros__parameters`` of ``config/node.yaml`` (or ``path``): every parameter's default."""
    path = Path(path) if path is not None else DEFAULT_NODE_PARAMS
    data = load_yaml(path, "node parameter file")
    try:
        params = data[f"/{NODE_NAME}"]["ros__parameters"]
    except (KeyError, TypeError):
        raise ConfigError(f"{path} must hold /{NODE_NAME}: ros__parameters: with the node's parameters") from None
    unknown = set(params) - set(PARAMETERS)
    missing = set(PARAMETERS) - set(params)
    if unknown or missing:
        raise ConfigError(f"{path}: unknown parameters {sorted(unknown)}, missing {sorted(missing)}")
    try:
        return check_parameters(params)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None


def check_parameter(name: str, value):
    """``value`` of parameter ``name`` in the parameter's type, or :class:`ConfigError` naming
    the parameter, the value and what is allowed. (Ranged parameters are numbers of the type
    of their limits; the others are strings.)

    An integer is accepted for a real-valued parameter (``block_rate:=100``); a real number
    is accepted for an integer one only when it is whole. Booleans are never numbers.
    """
    param = PARAMETERS[name]
    kind = type(param.limits[0]) if param.limits is not None else str
    allowed = None
    if kind is str:
        if not isinstance(value, str):
            allowed = "a string"
        elif name in CHOICES and value not in CHOICES[name]:
            allowed = " or ".join(CHOICES[name])
    elif isinstance(value, bool) or not isinstance(value, (int, float)):
        allowed = "a number"
    elif not math.isfinite(value):
        allowed = "a finite number"
    elif kind is int and not float(value).is_integer():
        allowed = "a whole number"
    else:
        value = kind(value)
    if allowed is None and param.limits is not None and not param.limits[0] <= value <= param.limits[1]:
        allowed = f"{param.limits[0]} .. {param.limits[1]}"
    if allowed is not None:
        raise ConfigError(f"parameter {name} = {value!r}: allowed {allowed} ({param.description})")
    return value


def check_parameters(params: dict) -> dict:
    """Every parameter through :func:`check_parameter`; the checked values."""
    return {name: check_parameter(name, value) for name, value in params.items()}


@dataclass(frozen=True)
class TwinSettings:
    """What the twin and its timeline need, in SI (rad/s, N m, s, Hz)."""

    relief: str
    block_rate: float           # Hz
    output_rate: float          # Hz
    summary_rate: float         # Hz
    summary_window: float       # s
    mesh_orders: int
    max_speed: float            # rad/s
    max_torque: float           # N m
    stale_after: float          # s
    max_lag: float              # s
    gap: str                    # hold | restart
    max_gap: float              # s
    max_hold: float             # s
    inject_blowup_after: float  # s
    measured_output: str        # twin output the measured signal stands for (twin/residual.py)
    residual_sidebands: int
    residual_warn: float        # relative
    residual_error: float       # relative
    residual_clear: float       # fraction of a threshold below which its level clears
    residual_raise_after: int   # windows
    residual_clear_after: int   # windows

    @classmethod
    def from_parameters(cls, params: dict, **overrides) -> "TwinSettings":
        """From node parameters (r/min for max_speed), with ``overrides`` already in SI."""
        values = check_parameters({name: params[name] for name in cls.__dataclass_fields__})
        values["max_speed"] *= RPM
        for name, value in overrides.items():
            if value is None:
                continue
            if name not in values:
                raise TypeError(f"unknown twin setting {name!r}")
            # the same ranges as the node's parameters (max_speed: given in rad/s here)
            checked = check_parameter(name, value / RPM if name == "max_speed" else value)
            values[name] = checked * RPM if name == "max_speed" else checked
        return cls(**values)

    @classmethod
    def defaults(cls, **overrides) -> "TwinSettings":
        return cls.from_parameters(node_parameters(), **overrides)
