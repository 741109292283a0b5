"""Configuration: the study's defaults load, bad values are refused by name; a pair that
cannot mesh is refused, by its design rules, when a gear pair is built from it."""

import math

import pytest
import yaml

from gear_vibration.config import DEFAULT_CONFIG, ConfigError, load_config, parse_config
from gear_vibration.model.gear_pair import GearPair, with_changes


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
    with pytest.raises(ConfigError, match="gear_pair: transverse contact ratio .* is outside"):
        GearPair.from_config(parse_config(raw))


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


def test_numbers_in_any_yaml_spelling_are_read_as_numbers(tmp_path):
    """YAML 1.1 (PyYAML) reads 6e-3 as a string; the loader reads it as 0.006 (SI)."""
    text = DEFAULT_CONFIG.read_text().replace("module: 6 mm", "module: 6e-3").replace(
        "youngs_modulus: 206 GPa", "youngs_modulus: 2.06E+11")
    path = tmp_path / "plain.yaml"
    path.write_text(text)
    gp = load_config(path).gear_pair
    assert gp.module == 6e-3 and gp.youngs_modulus == 2.06e11


def test_a_key_given_twice_is_refused_with_its_line(tmp_path):
    lines = DEFAULT_CONFIG.read_text().splitlines()
    at = next(i for i, line in enumerate(lines) if line.strip().startswith("module:"))
    lines.insert(at + 1, "  module: 8 mm")
    path = tmp_path / "twice.yaml"
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(ConfigError) as err:
        load_config(path)
    msg = str(err.value)
    assert "duplicate key 'module'" in msg and f"line {at + 2}" in msg and f"line {at + 1}" in msg, msg
    assert "\n" not in msg


def test_a_relief_longer_than_the_path_of_contact_is_refused(config):
    raw = _raw()
    from gear_vibration.model.geometry import GearGeometry

    contact = GearGeometry.from_config(config.gear_pair).contact_length  # about 29 mm
    raw["reliefs"]["deep"] = {"length": f"{contact * 1e3 + 0.5} mm", "amount": "0.02 mm"}
    with pytest.raises(ConfigError, match=r"reliefs.deep.length = .* not shorter than the path of contact"):
        GearPair.from_config(parse_config(raw), "deep")
    # on both gears' tips: the two zones together longer than the path (issue 22, case 9)
    raw["reliefs"]["deep"]["length"] = f"{contact * 1e3 - 0.5} mm"
    with pytest.raises(ConfigError, match=r"reliefs.deep.length = .* mm on each gear's tip: the two relief zones .* "
                                          r"longer than the path of contact \(\d+\.\d{3} mm\)"):
        GearPair.from_config(parse_config(raw), "deep")
    raw["reliefs"]["deep"]["length"] = f"{contact * 1e3 / 2 - 0.5} mm"  # just inside: accepted
    GearPair.from_config(parse_config(raw), "deep")


def test_undercut_teeth_are_refused_with_the_minimum():
    """A standard 20 deg rack cuts a pinion of fewer than 2 / sin^2(20 deg) = 17.1 teeth."""
    raw = _raw()
    raw["gear_pair"]["teeth"] = [17, 45]
    with pytest.raises(ConfigError, match="gear 1 with 17 teeth is undercut.*at least 18 teeth"):
        GearPair.from_config(parse_config(raw))
    raw["gear_pair"]["teeth"] = [18, 45]
    GearPair.from_config(parse_config(raw))


def test_design_rules_hold_for_every_changed_copy(config):
    """with_changes re-checks the design rules, not only the fields: a relief made longer
    than the path of contact is refused there, not later in a worker."""
    with pytest.raises(ConfigError, match=r"reliefs.long.length = 40 mm is not shorter than the path of contact"):
        with_changes(config, {"reliefs.long.length": 0.040})


# -- mesh damping: one key per form ------------------------------------------------------------
def test_each_damping_key_selects_its_form(config):
    assert config.mesh.zeta_m == 0.07 and config.mesh.xi is None and config.mesh.damping_form == "constant"
    study = with_changes(config, {"mesh.zeta_m": None, "mesh.xi": 0.05})
    assert study.mesh.damping_form == "study" and study.mesh.xi == 0.05


@pytest.mark.parametrize("old", [{"damping_ratio": 0.07}, {"damping_form": "study"},
                                 {"damping_ratio": 0.07, "damping_form": "constant"}])
def test_the_former_damping_keys_are_refused_with_the_new_ones_named(old):
    raw = _raw()
    raw["mesh"].update(old)
    with pytest.raises(ConfigError) as err:
        parse_config(raw)
    msg = str(err.value)
    assert "\n" not in msg and "no longer read" in msg, msg
    assert all(f"mesh.{key}" in msg for key in old), msg
    assert "mesh.zeta_m (constant form" in msg and "mesh.xi (the study's form" in msg, msg


def test_a_changed_copy_refuses_the_former_damping_key_too(config):
    """The rig's truth and the studies change configurations by dotted path: the former key
    is refused there with the same hint, an unknown one by name, a missing section as such."""
    with pytest.raises(ConfigError, match=r"mesh.damping_ratio is no longer read: give mesh.zeta_m"):
        with_changes(config, {"mesh.damping_ratio": 0.05})
    with pytest.raises(ConfigError, match=r"mesh.colour = 'blue': Extra inputs are not permitted"):
        with_changes(config, {"mesh.colour": "blue"})
    with pytest.raises(KeyError, match="no configuration section 'meshes'"):
        with_changes(config, {"meshes.zeta_m": 0.05})


@pytest.mark.parametrize("zeta_m, xi, words", [(0.07, 0.07, "both of"), (None, None, "neither of")])
def test_exactly_one_damping_form_is_given(zeta_m, xi, words):
    raw = _raw()
    raw["mesh"].pop("zeta_m")
    raw["mesh"].update({key: v for key, v in (("zeta_m", zeta_m), ("xi", xi)) if v is not None})
    with pytest.raises(ConfigError, match=f"{words} mesh.zeta_m .* and mesh.xi .* given: give exactly one"):
        parse_config(raw)


def test_damping_ratio_range_is_checked_for_either_key():
    for key in ("zeta_m", "xi"):
        raw = _raw()
        raw["mesh"].pop("zeta_m")
        raw["mesh"][key] = 0.8
        with pytest.raises(ConfigError, match=f"mesh.{key} = 0.8: .*less than or equal to 0.5"):
            parse_config(raw)
