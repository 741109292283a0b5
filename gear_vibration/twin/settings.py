"""The twin's settings: one schema, with defaults read from ``config/node.yaml`` only.

``config/node.yaml`` (the ``/gear_vibration: ros__parameters:`` layout) is the one place the
twin's defaults live; :data:`SETTINGS` is the one place each setting is defined: its type,
unit, range, choices and description. From it come the node's ROS parameters and their
descriptors (``ros2 param describe``), the replay's options of the same names
(``block_rate`` is ``--block-rate``), the range check of both (:func:`check_parameter`) and
the table of docs/parameters.md (:func:`parameters_markdown`; a test keeps the two equal).
Values in the file and in ROS parameters are in the units a person types (r/min for
speeds); :class:`TwinSettings` holds them in SI.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

from ..config import DEFAULT_NODE_PARAMS, ConfigError, load_yaml
from ..units import SPEED_UNITS, si_factor
from .residual import ALARMS, OUTPUTS

NODE_NAME = "gear_vibration"


@dataclass(frozen=True)
class Setting:
    """A twin setting, as the node's ROS parameter and the replay's option of the same name.

    ``kind``: float, int, str or bool; ``unit``: the unit its value is given in (r/min for speeds;
    ``""`` for none), :attr:`si` the factor to SI; ``low``, ``high``: the range (None: any);
    ``choices``: the strings allowed (empty: any); ``replay_option``: the replay's command
    line takes it as ``--name-with-dashes``. The default is in ``config/node.yaml``.
    """

    name: str
    kind: type
    description: str
    unit: str = ""
    low: float | int | None = None
    high: float | int | None = None
    choices: tuple[str, ...] = ()
    replay_option: bool = False

    @property
    def allowed(self) -> str:
        """What is allowed, in words: ``5.0 .. 200.0``, ``hold or restart``, ``a string``."""
        if self.low is not None:
            return f"{self.low} .. {self.high}"
        if self.choices:
            *first, last = self.choices
            return f"{', '.join(first)} or {last}" if first else last
        return {str: "a string", float: "a number", int: "a whole number", bool: "true or false"}[self.kind]

    @property
    def si(self) -> float:
        """SI value of one :attr:`unit` (pi/30 for r/min, 1 for an SI unit or none)."""
        return si_factor(self.unit)

    def to_si(self, value):
        """A value in :attr:`unit` in SI (r/min: rad/s); one without a unit as it is."""
        return value * self.si if self.unit else value


def _table(*settings: Setting) -> dict[str, Setting]:
    return {s.name: s for s in settings}


SETTINGS = _table(
    Setting("config_file", str, "gear pair YAML; empty: the package's config/gear_pair.yaml"),
    Setting("relief", str, "relief design defined in the gear pair config"),
    Setting("input_type", str, "float64: std_msgs/Float64 on speed_topic and torque_topic; "
            "joint_state: sensor_msgs/JointState velocity/effort on joint_topic", choices=("float64", "joint_state")),
    Setting("speed_topic", str, "gear 1 speed topic (std_msgs/Float64), in speed_unit"),
    Setting("torque_topic", str, "input torque topic (std_msgs/Float64), N m"),
    Setting("joint_topic", str, "sensor_msgs/JointState topic (input_type joint_state)"),
    Setting("joint_index", int, "index of gear 1's shaft in the JointState arrays", low=0, high=1000),
    Setting("speed_unit", str, "unit of the speed values", choices=SPEED_UNITS),
    Setting("max_speed", float, "speeds above this are rejected", "r/min", 1.0, 30000.0, replay_option=True),
    Setting("max_torque", float, "torques above this are rejected", "N m", 1.0, 1.0e6, replay_option=True),
    Setting("stale_after", float, "stamped inputs older than this are rejected; silence longer than this "
            "is reported as stale", "s", 0.01, 60.0),
    Setting("block_rate", float, "prediction blocks per second of node time", "Hz", 5.0, 200.0, replay_option=True),
    Setting("output_rate", float, "samples per second in the published arrays", "Hz", 100.0, 200000.0, replay_option=True),
    Setting("summary_rate", float, "summaries per second", "Hz", 0.1, 50.0),
    Setting("summary_window", float, "simulated time summarised", "s", 0.05, 60.0),
    Setting("mesh_orders", int, "mesh orders whose amplitudes the summary carries", low=1, high=50),
    Setting("max_lag", float, "when the twin falls this far behind the clock it skips ahead", "s", 0.05, 60.0),
    Setting("gap", str, "silence longer than max_gap: hold (go on with the last inputs) or restart "
            "(wait, then restart from static equilibrium at the next inputs)", choices=("hold", "restart"), replay_option=True),
    Setting("max_gap", float, "silence longer than this is a gap", "s", 0.01, 3600.0, replay_option=True),
    Setting("max_hold", float, "silence longer than this ends the segment under either gap policy (the "
            "next inputs restart the twin): a hold never simulates more", "s", 0.01, 3600.0, replay_option=True),
    Setting("mcap_path", str, "rosbag2 output for inputs and predictions: a path ending in .mcap is one MCAP "
            "file, any other a new bag folder (metadata.yaml + <name>_0.mcap); empty: none"),
    Setting("rrd_path", str, "Rerun recording file (.rrd); empty: none (rerun_connect may be set as well)"),
    Setting("overwrite", bool, "true: an existing mcap_path or rrd_path file is replaced; false: refused "
            "(an earlier recording is never truncated unasked)"),
    Setting("rerun_connect", str, "gRPC URL of a running Rerun viewer, e.g. rerun+http://127.0.0.1:9876/proxy"),
    Setting("foxglove_port", int, "TCP port of a live Foxglove WebSocket server on 127.0.0.1 (predictions, "
            "summaries, residuals, /diagnostics; docs/node.md); 0: none", low=0, high=65535),
    Setting("rerun_full_rate_span", float, "of each second of the Rerun recording, the span whose output-rate "
            "samples are all kept; the rest as 10 ms min/max envelopes (1: every sample, some 2 MB per "
            "second; docs/rerun.md)", "s", 0.0, 1.0, replay_option=True),
    Setting("inject_blowup_after", float, "fault injection for tests: poison the state once after this much "
            "simulated time (0: never)", "s", 0.0, 1.0e6),
    # measured vibration signal and residuals (twin/residual.py); measured_topic empty: none
    Setting("measured_topic", str, "topic of a measured vibration signal to compare with the twin; empty: none"),
    Setting("measured_type", str, "its message type, pkg/msg/Type (imported by name), e.g. "
            "gear_vibration_msgs/msg/SampledSignal or std_msgs/msg/Float64MultiArray"),
    Setting("measured_field", str, "field path of the samples in the message: a number (one sample per "
            "message) or an array (a block of samples), e.g. data or wrench.force.x"),
    Setting("measured_period_field", str, "field path of the sample period (s) of an array; empty: "
            "measured_sample_period", replay_option=True),
    Setting("measured_sample_period", float, "sample period of an array without a period field", "s", 0.0, 1.0, replay_option=True),
    Setting("measured_output", str, "twin output the measured signal corresponds to", choices=tuple(OUTPUTS), replay_option=True),
    Setting("measured_unit", str, "unit of the measured values after the gain: N, kN, m, mm, um, rad, ... "
            "(any unit of the measured output's quantity)", replay_option=True),
    Setting("measured_gain", float, "factor applied to the raw measured values (sensor sensitivity)",
            low=-1.0e12, high=1.0e12, replay_option=True),
    Setting("residual_sidebands", int, "sidebands at the gear 1 shaft frequency on each side of a mesh "
            "order compared", low=0, high=20),
    Setting("residual_warn", float, "relative residual above which /diagnostics says WARN", low=0.001, high=100.0),
    Setting("residual_error", float, "relative residual above which /diagnostics says ERROR", low=0.001, high=100.0),
    Setting("residual_alarm", str, "what the alarm follows: threshold (the relative residual against "
            "residual_warn, residual_error) or band (an ensemble twin, ensemble >= 2: how far the measured order "
            "amplitudes fall outside the members' 5-95 % band widened by the noise, against band_warn, band_error; "
            "docs/residuals.md)", choices=ALARMS, replay_option=True),
    Setting("band_warn", float, "band exceedance (rms over the orders of how far the measured amplitude is "
            "outside the widened band, in widths of that band; 0 inside) above which /diagnostics says WARN "
            "(residual_alarm band)", low=0.001, high=100.0),
    Setting("band_error", float, "band exceedance above which /diagnostics says ERROR (residual_alarm band)",
            low=0.001, high=100.0),
    Setting("residual_clear", float, "a level clears below this fraction of its threshold (hysteresis)",
            low=0.05, high=1.0),
    Setting("residual_raise_after", int, "windows in a row above a threshold that raise its level", low=1, high=100),
    Setting("residual_clear_after", int, "windows in a row below the clear level that lower it", low=1, high=100),
    # ensemble twin (twin/ensemble.py): members drawn from the gear pair config's uncertainty section
    Setting("ensemble", int, "members of an ensemble twin: 1 the nominal twin alone; N > 1 adds N - 1 members "
            "drawn from the config's uncertainty: section and publishes the band they span", low=1, high=256,
            replay_option=True),
    Setting("ensemble_seed", int, "seed of the ensemble's draws (the same seed draws the same members)",
            low=0, high=999_999, replay_option=True),
)


def node_parameters(path: str | Path | None = None) -> dict:
    """The ``ros__parameters`` of ``config/node.yaml`` (or ``path``): every parameter's default."""
    path = Path(path) if path is not None else DEFAULT_NODE_PARAMS
    data = load_yaml(path, "node parameter file")
    try:
        params = data[f"/{NODE_NAME}"]["ros__parameters"]
    except (KeyError, TypeError):
        raise ConfigError(f"{path} must hold /{NODE_NAME}: ros__parameters: with the node's parameters") from None
    unknown = set(params) - set(SETTINGS)
    missing = set(SETTINGS) - set(params)
    if unknown or missing:
        raise ConfigError(f"{path}: unknown parameters {sorted(unknown)}, missing {sorted(missing)}")
    try:
        return check_parameters(params)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None


def check_parameter(name: str, value):
    """``value`` of setting ``name`` in the setting's type, or :class:`ConfigError` naming
    the parameter, the value and what is allowed: the one range check of the node's
    parameters, the replay's settings and the Python API.

    An integer is accepted for a real-valued setting (``block_rate:=100``); a real number
    is accepted for an integer one only when it is whole. Booleans are never numbers, and
    only booleans (``overwrite:=true``) are booleans.
    """
    setting = SETTINGS[name]
    allowed = None
    if setting.kind is bool:
        if not isinstance(value, bool):
            allowed = setting.allowed
    elif setting.kind is str:
        if not isinstance(value, str):
            allowed = "a string"
        elif setting.choices and value not in setting.choices:
            allowed = setting.allowed
    elif isinstance(value, bool) or not isinstance(value, (int, float)):
        allowed = "a number"
    elif not math.isfinite(value):
        allowed = "a finite number"
    elif setting.kind is int and not float(value).is_integer():
        allowed = "a whole number"
    else:
        value = setting.kind(value)
        if setting.low is not None and not setting.low <= value <= setting.high:
            allowed = setting.allowed + (f" {setting.unit}" if setting.unit else "")
    if allowed is not None:
        raise ConfigError(f"parameter {name} = {value!r}: allowed {allowed} ({setting.description})")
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
    rerun_full_rate_span: float  # s of each second (io/rerun_log.py)
    measured_output: str        # twin output the measured signal stands for (twin/residual.py)
    residual_sidebands: int
    residual_warn: float        # relative
    residual_error: float       # relative
    residual_alarm: str         # threshold | band (twin/residual.py)
    band_warn: float            # band exceedance, in band widths
    band_error: float           # band exceedance, in band widths
    residual_clear: float       # fraction of a threshold below which its level clears
    residual_raise_after: int   # windows
    residual_clear_after: int   # windows
    ensemble: int               # members (1: the nominal twin alone)
    ensemble_seed: int

    def __post_init__(self):
        # refused, not fallen back to the thresholds: an operator who asked for the band alarm
        # would otherwise watch an alarm other than the one asked for, with other thresholds
        if self.residual_alarm == "band" and self.ensemble < 2:
            raise ConfigError(f"parameter residual_alarm = 'band' with ensemble = {self.ensemble}: the band is the "
                              "ensemble members' spread; allowed: ensemble 2 .. 256 with a config's uncertainty: "
                              "section, or residual_alarm threshold")

    @classmethod
    def from_parameters(cls, params: dict, **overrides) -> "TwinSettings":
        """From node parameters (in their units: r/min for max_speed), with ``overrides``
        already in SI; both checked against the settings' ranges."""
        values = {name: SETTINGS[name].to_si(check_parameter(name, params[name])) for name in cls.__dataclass_fields__}
        for name, value in overrides.items():
            if value is None:
                continue
            if name not in values:
                raise TypeError(f"unknown twin setting {name!r}")
            setting = SETTINGS[name]
            if setting.unit and isinstance(value, (int, float)) and not isinstance(value, bool):
                check_parameter(name, value / setting.si)  # the range is in the setting's unit
                values[name] = float(value)                # kept as given, in SI
            else:
                values[name] = check_parameter(name, value)
        return cls(**values)

    @classmethod
    def defaults(cls, **overrides) -> "TwinSettings":
        return cls.from_parameters(node_parameters(), **overrides)


DOC_HEAD = """# Node parameters

Every setting of the twin: the ROS parameter of the `gear_vibration` node (`--ros-args -p
name:=value`, `ros2 param describe /gear_vibration name`) and, where the replay offers it, the
replay's option of the same name (`gear-vibration replay --help`). Both check the same range;
a bad value is refused in one line (exit 2), and so is a node parameter that is not in this
table. Defaults are those of
`config/node.yaml`; values are in the unit of the table (r/min for speeds), the twin converts
them to SI.

This file is generated from `gear_vibration/twin/settings.py` (`SETTINGS`) and
`config/node.yaml`; after changing either, regenerate it:

    python -c "from gear_vibration.twin.settings import parameters_markdown as m; print(m(), end='')" > docs/parameters.md

"""


def parameters_markdown() -> str:
    """The text of docs/parameters.md: a table of :data:`SETTINGS` with the defaults of
    ``config/node.yaml`` (a test keeps the committed file equal to it)."""
    defaults = node_parameters()
    rows = ["| Parameter | Replay option | Type | Default | Allowed | Unit | Description |", "|---" * 7 + "|"]
    for s in SETTINGS.values():
        option = f"`--{s.name.replace('_', '-')}`" if s.replay_option else ""
        cells = [f"`{s.name}`", option, s.kind.__name__, f"`{json.dumps(defaults[s.name])}`", s.allowed, s.unit,
                 s.description]
        rows.append("| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |")
    return DOC_HEAD + "\n".join(rows) + "\n"
