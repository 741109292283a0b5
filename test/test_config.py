"""Configuration: the study's defaults load, bad values are refused by name."""

import math

import pytest
import yaml

from gear_vibration.config import DEFAULT_CONFIG, ConfigError, load_config, parse_config
from gear_vibration.model.gear_pair import GearPair


def _raw():
    return yaml.safe_load(DEFAULT_CONFIG.read_text())


def test_defaults_are_the_study_pair_in_si(config):
    gp = config.gear_pair
    assert gp.teeth == (35, 45)
    assert gp.module == pytest.approx(6e-3)
    assert gp.pressure_angle == pytest.approx(math.radians(20))
    assert gp.youngs_modulus == pytest.approx(206e9)
    assert gp.polar_inertia == pytest.approx((0.043, 0.11))
    assert gp.backlash == pytest.approx(0.2e-3)
    assert config.solver.max_speed == pytest.approx(5000 * math.pi / 30)
    assert set(config.reliefs) == {"none", "short", "long"}
    assert config.reliefs["long"].length == pytest.approx(6e-3)
    assert config.reliefs["short"].amount == pytest.approx(20e-6)


@pytest.mark.parametrize(
    "section, field, value, words",
    [
        ("gear_pair", "module", "6 kg", ["gear_pair.module", "6 kg", "[mass]"]),
        ("gear_pair", "module", "-6 mm", ["gear_pair.module", "greater than 0"]),
        ("gear_pair", "poisson_ratio", 0.7, ["gear_pair.poisson_ratio", "0.7", "less than 0.5"]),
        ("gear_pair", "teeth", [35, "many"], ["gear_pair.teeth.1", "many"]),
        ("supports", "damping_ratio", "lots", ["supports.damping_ratio", "lots"]),
        ("mesh", "gyroscopic", "sideways", ["mesh.gyroscopic", "standard", "study"]),
        ("gear_pair", "face_width", "24 parsecs", ["gear_pair.face_width"]),
    ],
)
def test_bad_field_is_named_with_value_and_allowed(section, field, value, words):
    raw = _raw()
    raw[section][field] = value
    with pytest.raises(ConfigError) as err:
        parse_config(raw)
    msg = str(err.value)
    for w in words:
        assert w in msg, msg


def test_unknown_field_is_refused():
    raw = _raw()
    raw["gear_pair"]["colour"] = "blue"
    with pytest.raises(ConfigError, match="gear_pair.colour"):
        parse_config(raw)


def test_contact_ratio_outside_one_to_two_is_refused():
    raw = _raw()
    raw["gear_pair"]["addendum_coefficient"] = 0.6
    raw["gear_pair"]["teeth"] = [12, 13]
    with pytest.raises(ConfigError, match="contact ratio"):
        parse_config(raw)


def test_relief_needs_length_and_amount_together():
    raw = _raw()
    raw["reliefs"]["odd"] = {"length": "2 mm", "amount": "0 mm"}
    with pytest.raises(ConfigError, match="reliefs.odd"):
        parse_config(raw)


def test_missing_file_and_unknown_relief_are_clear(tmp_path, config):
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "nope.yaml")
    with pytest.raises(ConfigError, match="defined: none, short, long"):
        GearPair.from_config(config, "medium")


def test_user_defined_pair(tmp_path):
    raw = _raw()
    raw["gear_pair"].update(teeth=[25, 50], module="4 mm", face_width="30 mm")
    raw["reliefs"] = {"mine": {"length": "1.5 mm", "amount": "15 um"}}
    path = tmp_path / "mine.yaml"
    path.write_text(yaml.safe_dump(raw))
    pair = GearPair.from_config(load_config(path), "mine")
    assert pair.geometry.r1 == pytest.approx(0.05)
    assert 1.0 < pair.geometry.contact_ratio < 2.0
    assert pair.mean_mesh_stiffness() > 0
