"""One settings schema and one unit parser: the node's parameters, the replay's options, the
range checks and docs/parameters.md all come from ``twin.settings.SETTINGS``, and every unit
string goes through ``units.unit_factor``."""

import ast
import math
from pathlib import Path

import pytest

from gear_vibration.cli import REPLAY_SETTINGS, build_parser, main
from gear_vibration.config import ConfigError
from gear_vibration.errors import UserError
from gear_vibration.twin.residual import si_scale
from gear_vibration.twin.settings import SETTINGS, TwinSettings, check_parameter, node_parameters, parameters_markdown
from gear_vibration.units import RPM, UnitError, quantity, unit_factor

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = ROOT / "gear_vibration"


def test_the_docs_parameter_table_is_the_schemas():
    committed = (ROOT / "docs/parameters.md").read_text()
    assert committed == parameters_markdown(), (
        "docs/parameters.md differs from SETTINGS and config/node.yaml; regenerate it with the command in its head")
    for name in SETTINGS:  # every setting is a row, and nothing else is
        assert committed.count(f"| `{name}` |") == 1, name


def test_every_default_of_node_yaml_is_of_its_settings_type_and_range():
    defaults = node_parameters()
    assert set(defaults) == set(SETTINGS)
    for name, setting in SETTINGS.items():
        assert type(defaults[name]) is setting.kind, (name, defaults[name])
        assert check_parameter(name, defaults[name]) == defaults[name]


def _replay_args(option: str, value: str):
    return build_parser().parse_args(["replay", "in.mcap", "-o", "out.mcap", option, value])


def _outside(setting):
    """Values just outside the setting's range, in its type."""
    if setting.kind is int:
        return [setting.low - 1, setting.high + 1]
    return [setting.low - max(abs(setting.low), 1.0) * 1e-3, setting.high * (1 + 1e-3) + 1e-3]


@pytest.mark.parametrize("name", REPLAY_SETTINGS)
def test_the_replays_options_check_what_the_nodes_parameters_check(name, capsys):
    """The replay's option and the node's parameter of a setting accept and refuse the same values."""
    setting = SETTINGS[name]
    option = "--" + name.replace("_", "-")
    if setting.low is not None:
        for value in (setting.low, setting.high):
            assert getattr(_replay_args(option, str(value)), name) == value
            assert check_parameter(name, value) == value
        for value in _outside(setting):
            with pytest.raises(SystemExit) as refused:
                _replay_args(option, repr(value))
            assert refused.value.code == 2
            assert option in capsys.readouterr().err
            with pytest.raises(ConfigError, match=f"parameter {name} = "):
                check_parameter(name, value)
    for value in setting.choices:
        assert getattr(_replay_args(option, value), name) == value and check_parameter(name, value) == value
    if setting.choices:
        with pytest.raises(SystemExit):
            _replay_args(option, "none_of_them")
        with pytest.raises(ConfigError, match=f"parameter {name} = 'none_of_them': allowed"):
            check_parameter(name, "none_of_them")


def test_a_replay_sample_period_out_of_the_nodes_range_is_refused(capsys):
    """It had no range on the command line (the node's parameter had one)."""
    code = main(["replay", "in.mcap", "-o", "out.mcap", "--measured-sample-period", "2"])
    err = capsys.readouterr().err
    assert code == 2 and "--measured-sample-period: 2 is out of range: allowed >= 0 and <= 1 s" in err, err


def test_settings_are_held_in_si_and_an_si_override_is_kept_as_given():
    defaults = TwinSettings.defaults()
    assert defaults.max_speed == pytest.approx(628.3185307179587, rel=1e-15)  # 6000 r/min of node.yaml
    assert defaults.block_rate == 40.0 and defaults.mesh_orders == 5
    assert TwinSettings.defaults(max_speed=100.0).max_speed == 100.0
    with pytest.raises(ConfigError, match="parameter max_speed = 40000.0: allowed 1.0 .. 30000.0 r/min"):
        TwinSettings.defaults(max_speed=40000.0 * math.pi / 30)
    with pytest.raises(ConfigError, match="parameter block_rate = 'fast': allowed a number"):
        TwinSettings.defaults(block_rate="fast")


@pytest.mark.parametrize("text, to, factor", [
    ("r/min", "rad/s", math.pi / 30), ("rpm", "rad/s", math.pi / 30), ("rad/s", "rad/s", 1.0),
    ("rad/s", "r/min", 30 / math.pi), ("rpm", "r/min", 1.0),
    ("N*m", "N*m", 1.0), ("N m", "N*m", 1.0), ("kN*m", "N*m", 1e3), ("kN m", "N*m", 1e3), ("N*mm", "N*m", 1e-3),
    ("um", "m", 1e-6), ("mm", "m", 1e-3), ("kN", "N", 1e3), ("N/um", "N/m", 1e6), ("mrad", "rad", 1e-3),
    ("deg", "rad", math.pi / 180),
])
def test_unit_strings_convert(text, to, factor):
    assert unit_factor(text, to) == pytest.approx(factor, rel=1e-15)


def test_r_per_min_is_exactly_the_rpm_constant():
    """The node and the replay convert speeds with the parser; the studies with RPM: the same float."""
    assert unit_factor("r/min", "rad/s") == RPM and unit_factor("rpm", "rad/s") == RPM


@pytest.mark.parametrize("text, to, words", [
    ("Hz", "rad/s", "allowed rpm, r/min, rad/s"),      # revolutions or radians per second?
    ("rps", "rad/s", "allowed rpm, r/min, rad/s"),
    ("kg", "N*m", "'kg' is not a unit of N*m: allowed N*m, kN*m, N m"),
    ("J/rad", "N*m", "is not a unit of N*m"),             # an angle where a torque has none
    ("m", "rad", "'m' is not a unit of rad"),
    ("1", "rad", "'1' is not a unit of rad"),              # pint: rad is dimensionless; an angle is not
    ("furlongs per fortnight", "m", "is not a unit"),
])
def test_a_wrong_unit_is_refused_in_one_line_naming_it(text, to, words):
    with pytest.raises(UnitError, match=None) as refused:
        unit_factor(text, to, "--unit")
    message = str(refused.value)
    assert isinstance(refused.value, UserError) and "\n" not in message
    assert message.startswith(f"--unit {text!r}") and words in message, message


def test_measured_units_are_any_unit_of_the_outputs_quantity():
    assert si_scale("mesh_deflection", "um", gain=0.5) == pytest.approx(0.5e-6, rel=1e-15)
    assert si_scale("transmission_error_angle2", "urad") == pytest.approx(1e-6, rel=1e-15)
    assert si_scale("bearing_force_x1", "kN") == pytest.approx(1e3, rel=1e-15)
    with pytest.raises(UserError, match="measured unit 'rad' is not a unit of dte"):
        si_scale("dte", "rad")


def test_quantities_in_files_go_through_the_same_registry():
    assert quantity("6 mm").to("m").magnitude == pytest.approx(6e-3, rel=1e-15)
    with pytest.raises(UnitError, match="bound '6 parsecs per'"):
        quantity("6 parsecs per", "bound")


def _imported_modules(path: Path) -> set[str]:
    """Dotted names of the package's modules ``path`` imports, relative imports resolved."""
    package = ["gear_vibration", *path.relative_to(PACKAGE).parent.parts]
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            base = ".".join(package[: len(package) - node.level + 1]) if node.level else ""
            module = ".".join(p for p in (base, node.module or "") if p)
            names.add(module)
            names |= {f"{module}.{a.name}" for a in node.names}
        elif isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
    return names


def test_nothing_imports_the_command_line():
    """cli sits at the top: commands' modules hand it functions, never the other way round
    (__main__, the entry point, is the one exception)."""
    importers = [str(f.relative_to(PACKAGE)) for f in sorted(PACKAGE.rglob("*.py"))
                 if f.name not in ("cli.py", "__main__.py") and "gear_vibration.cli" in _imported_modules(f)]
    assert not importers, importers
    assert "gear_vibration.cli" in _imported_modules(PACKAGE / "__main__.py")  # the resolver sees an import


def test_ros_parameter_descriptors_come_from_the_schema():
    pytest.importorskip("rclpy")
    from gear_vibration.ros.node import parameter_descriptor, refuse_unknown_parameters

    rate = parameter_descriptor(SETTINGS["block_rate"])
    assert (rate.floating_point_range[0].from_value, rate.floating_point_range[0].to_value) == (5.0, 200.0)
    assert rate.read_only and rate.description.endswith(", Hz") and not rate.integer_range
    index = parameter_descriptor(SETTINGS["joint_index"])
    assert (index.integer_range[0].from_value, index.integer_range[0].to_value) == (0, 1000)
    assert parameter_descriptor(SETTINGS["gap"]).additional_constraints == "one of hold, restart"
    refuse_unknown_parameters(["block_rate", "use_sim_time"])  # its own and rclpy's: fine
    with pytest.raises(UserError, match=r"parameter blok_rate is not a parameter of the node \(did you mean "
                                        r"block_rate\?\)"):
        refuse_unknown_parameters(["block_rate", "blok_rate"])
