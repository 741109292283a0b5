"""Involute geometry against the derived figures of docs/model.md §1."""

import math

import pytest

from gear_vibration.model.geometry import GearGeometry

# docs/model.md §1, "Derived" (mm)
RB1, RB2 = 98.668e-3, 126.859e-3
RA1, RA2 = 111e-3, 141e-3
PB = 17.713e-3
CONTACT_LENGTH = 30.311e-3


@pytest.fixture
def geo(config):
    return GearGeometry.from_config(config.gear_pair)


def test_radii_and_base_pitch_match_model(geo):
    for got, want in ((geo.rb1, RB1), (geo.rb2, RB2), (geo.ra1, RA1), (geo.ra2, RA2), (geo.base_pitch, PB)):
        # docs/model.md prints 5 significant figures: 1e-4 relative is the most they support
        assert got == pytest.approx(want, rel=1e-4)


def test_path_of_contact_and_contact_ratio(geo):
    assert geo.contact_length == pytest.approx(CONTACT_LENGTH, rel=1e-4)
    assert geo.contact_ratio == pytest.approx(CONTACT_LENGTH / PB, rel=1e-4)
    assert geo.contact_ratio == pytest.approx(1.711, abs=5e-4)


def test_roll_angles_span_the_path(geo):
    # gear 1's roll grows by contact_length / rb1 from start to end of action
    assert (geo.roll_end - geo.roll_start) * geo.rb1 == pytest.approx(geo.contact_length, rel=1e-12)
    # and tan(a_s) is the roll at gear 2's tip: gear 2's roll there is its tip roll
    assert geo.roll2_from_roll1(geo.roll_start) == pytest.approx(math.sqrt(geo.ra2**2 - geo.rb2**2) / geo.rb2, rel=1e-12)


def test_single_contact_zone_follows_from_the_contact_ratio(geo):
    lo, hi = geo.single_contact_zone
    eps = geo.contact_ratio
    assert hi - lo == pytest.approx((2 - eps) * geo.base_pitch, rel=1e-12)  # ~0.29 p_b alone
    assert lo == pytest.approx((eps - 1) * geo.base_pitch, rel=1e-12)  # ~0.71 p_b double


def test_center_distance_deviation_moves_the_working_pressure_angle(geo):
    nominal = GearGeometry(geo.z1, geo.z2, geo.module, geo.pressure_angle)
    assert nominal.working_pressure_angle == pytest.approx(geo.pressure_angle, abs=1e-12)
    # cos(alpha_w) = (rb1 + rb2) / (a + e_a)
    assert math.cos(geo.working_pressure_angle) == pytest.approx((geo.rb1 + geo.rb2) / (0.240 + 1e-5), rel=1e-12)
