"""Gear blanks: solid discs' masses and inertias, and a pair whose masses follow its face width."""

import math

import pytest
from scipy import integrate

from gear_vibration.config import load_config
from gear_vibration.core import layout as lay
from gear_vibration.model.blank import Disc, blank_warnings, solid_blanks
from gear_vibration.model.gear_pair import GearPair, with_changes


def _integrated(disc: Disc) -> tuple[float, float, float]:
    """Mass, polar and diametral inertia of a hollow disc by integrating rho dV over it:
    radius s, angle phi, axial z from mid-face; r^2 to the axis, y^2 + z^2 to a diameter."""
    def over(f):
        return integrate.tplquad(lambda z, phi, s: disc.density * s * f(s, phi, z),
                                 disc.bore, disc.radius, 0.0, 2 * math.pi,
                                 -disc.width / 2, disc.width / 2, epsabs=0, epsrel=1e-10)[0]

    mass = over(lambda s, phi, z: 1.0)
    polar = over(lambda s, phi, z: s * s)
    diametral = over(lambda s, phi, z: (s * math.sin(phi)) ** 2 + z * z)
    return mass, polar, diametral


@pytest.mark.parametrize("disc", [Disc(0.105, 0.04875, 0.024, 7850.0), Disc(0.135, 0.0, 0.3, 2700.0)])
def test_disc_matches_the_integral_over_its_volume(disc):
    mass, polar, diametral = _integrated(disc)
    assert disc.mass == pytest.approx(mass, rel=1e-8)
    assert disc.polar_inertia == pytest.approx(polar, rel=1e-8)
    assert disc.rocking_inertia == pytest.approx(diametral, rel=1e-8)


def test_the_study_masses_are_solid_pitch_discs_of_24_mm_without_a_bore():
    # the issue's reading of the study's 6.5 kg: a full steel disc of gear 1's pitch radius
    assert Disc(0.105, 0.0, 0.024, 7850.0).mass == pytest.approx(6.5, rel=0.01)


def test_solid_blank_masses_follow_the_face_width_given_ones_do_not():
    cfg = with_changes(load_config(), {"gear_pair.blank": "solid"})
    narrow = GearPair.from_config(cfg)
    wide = GearPair.from_config(with_changes(cfg, {"gear_pair.face_width": 0.036}))
    for index in (lay.M1, lay.M2, lay.IZ1, lay.IZ2):
        assert wide.params[index] / narrow.params[index] == pytest.approx(1.5, rel=1e-12)
    # the rocking inertia grows more than the width: B^2 / 12 adds to it
    assert wide.params[lay.IR1] / narrow.params[lay.IR1] > 1.5
    d1, _ = solid_blanks(cfg.gear_pair)
    assert narrow.params[lay.M1] == pytest.approx(d1.mass)
    assert narrow.config.gear_pair.mass[0] == pytest.approx(d1.mass)  # the pair's config says what it uses

    given = load_config()
    wide_given = GearPair.from_config(with_changes(given, {"gear_pair.face_width": 0.036}))
    assert wide_given.params[lay.M1] == given.gear_pair.mass[0]


def test_a_face_width_fit_with_given_masses_is_flagged():
    cfg = load_config()
    fitted = with_changes(cfg, {"gear_pair.face_width": 0.0386})
    (warning,) = blank_warnings(cfg, fitted, ["gear_pair.face_width", "supports.bearing_stiffness"])
    assert "gear_pair.blank: given" in warning and "6.5/10.2 kg" in warning
    # a few per cent of width is within the tolerance, and a solid blank follows its width
    assert blank_warnings(cfg, with_changes(cfg, {"gear_pair.face_width": 0.025}), ["gear_pair.face_width"]) == []
    solid = with_changes(cfg, {"gear_pair.blank": "solid"})
    assert blank_warnings(solid, with_changes(solid, {"gear_pair.face_width": 0.0386}),
                          ["gear_pair.face_width"]) == []
    (ignored,) = blank_warnings(solid, solid, ["gear_pair.mass"])
    assert "not used" in ignored
