"""Tooth pair stiffness (potential energy method) against ISO 6336-1 and its own structure."""

import math

import numpy as np
import pytest

from gear_vibration.model.geometry import GearGeometry
from gear_vibration.model.gear_pair import GearPair
from gear_vibration.model.stiffness import hertz_stiffness, pair_stiffness, tooth_compliance


def iso_6336_mesh_stiffness(z1, z2, module, face_width, pressure_angle, contact_ratio, hfp_over_m=1.25):
    """ISO 6336-1:2019 method B, c_gamma_alpha * b (N/m) for solid, unshifted steel spur gears.

    q' = C1 + C2/zn1 + C3/zn2 (x = 0), c'_th = 1/q', c' = c'_th C_M C_R C_B,
    c_gamma_alpha = c' (0.75 eps_alpha + 0.25), all in N/(mm um).
    """
    q = 0.04723 + 0.15551 / z1 + 0.25791 / z2
    c_th = 1.0 / q
    c_m = 0.8  # theoretical to measured
    c_r = 1.0  # solid gear blanks
    c_b = (1 + 0.5 * (1.2 - hfp_over_m)) * (1 - 0.02 * (20 - math.degrees(pressure_angle)))
    c_single = c_th * c_m * c_r * c_b
    c_gamma_alpha = c_single * (0.75 * contact_ratio + 0.25)
    return c_gamma_alpha * (face_width * 1e3) * 1e6  # N/(mm um) * mm -> N/m


def test_mean_mesh_stiffness_within_10_percent_of_iso(config, pair):
    """The PE model with gear 1's root-to-base segment gives 19.5 N/(mm um) against ISO's
    20.8 (-6 %); ISO's method B is itself an empirical fit, so 10 % is the honest bound."""
    gp = config.gear_pair
    geo = pair.geometry
    iso = iso_6336_mesh_stiffness(geo.z1, geo.z2, geo.module, gp.face_width, gp.pressure_angle, geo.contact_ratio)
    assert 4e8 < iso < 6e8  # ~20 N/(mm um) * 24 mm: the order docs/model.md quotes
    mean = pair.mean_mesh_stiffness()
    assert mean == pytest.approx(iso, rel=0.10)


def test_root_to_base_segment_adds_a_short_cantilevers_compliance(config, pair):
    """Gear 1's root circle lies 1.17 mm below its base circle (docs/model.md §7): that segment adds
    the compliance of a short cantilever piece, which a one-point estimate at the base
    circle section (moment, shear and axial force there, length r_b - r_f along the centre
    line) gives to within a few per cent; it costs the pair about 3 % of its stiffness."""
    gp, geo = config.gear_pair, pair.geometry
    assert geo.rf1 < geo.rb1 and geo.rb1 - geo.rf1 == pytest.approx(1.17e-3, abs=0.01e-3)
    common = dict(pressure_angle=gp.pressure_angle, face_width=gp.face_width, youngs_modulus=gp.youngs_modulus,
                  poisson_ratio=gp.poisson_ratio, bore_radius=gp.bore_to_root_ratio * geo.rf1)
    E, B, nu = gp.youngs_modulus, gp.face_width, gp.poisson_ratio
    alpha2 = math.pi / (2 * geo.z1) + math.tan(gp.pressure_angle) - gp.pressure_angle
    for roll in np.linspace(geo.roll_start, geo.roll_end, 5):
        with_seg = tooth_compliance(geo.z1, geo.rb1, geo.rf1, roll, **common)
        without = tooth_compliance(geo.z1, geo.rb1, geo.rf1, roll, root_segment=False, **common)
        added = with_seg.total - without.total
        # one-point estimate: section at mid-segment, load point on the involute at ``roll``
        a1 = roll - alpha2
        r_c = geo.rb1 * math.hypot(1.0, roll)
        polar = alpha2 - (math.tan(math.atan(roll)) - math.atan(roll))
        y_c, h_c = r_c * math.cos(polar), r_c * math.sin(polar)
        length = (geo.rb1 - geo.rf1) * math.cos(alpha2)
        x_mid = 0.5 * (geo.rb1 + geo.rf1) * math.cos(alpha2)
        h = x_mid * math.tan(alpha2)
        area, inertia = 2 * h * B, (2 * h) ** 3 * B / 12
        moment = math.cos(a1) * (y_c - x_mid) - math.sin(a1) * h_c
        estimate = length * (moment**2 / (E * inertia) + 1.2 * math.cos(a1) ** 2 / (E / (2 * (1 + nu)) * area)
                             + math.sin(a1) ** 2 / (E * area))
        assert added == pytest.approx(estimate, rel=0.03)
    k_with = np.mean([pair_stiffness(geo, gp, r) for r in np.linspace(geo.roll_start, geo.roll_end, 21)])
    k_without = np.mean([pair_stiffness(geo, gp, r, root_segment=False) for r in np.linspace(geo.roll_start, geo.roll_end, 21)])
    assert 0.02 < 1 - k_with / k_without < 0.05


def test_single_pair_stiffness_is_of_iso_single_pair_order(config, pair):
    # ISO's single-pair c' ~ 14 N/(mm um); a PE model's maximum is of the same order
    k_max = pair.table.values.max()
    assert 8e6 * 24 < k_max < 25e6 * 24


def test_mesh_stiffness_is_periodic_and_doubles_in_double_contact(linear_config):
    # without eccentricity the mesh repeats every mesh period (with it, the centre line
    # angle gamma shifts the mesh position once per revolution)
    pair = GearPair.from_config(linear_config)
    angles, k = pair.mesh_stiffness_curve(samples=2000, periods=2.0)
    half = k.size // 2
    np.testing.assert_allclose(k[:half], k[half:], rtol=1e-9)
    # the single-contact share of a mesh period is 2 - eps, eps at the working centre
    # distance (e_a shortens the path of contact)
    geo = pair.geometry
    eps_w = (geo.end_of_action - geo.start_of_action_at(geo.center_distance)) / geo.base_pitch
    single = k < 0.75 * k.max()
    assert single.mean() == pytest.approx(2 - eps_w, abs=1e-3)


def test_hertz_and_compliance_terms(config):
    gp = config.gear_pair
    assert hertz_stiffness(0.024, 206e9, 0.3) == pytest.approx(math.pi * 206e9 * 0.024 / (4 * 0.91))
    geo = GearGeometry.from_config(gp)
    kw = dict(pressure_angle=gp.pressure_angle, face_width=gp.face_width, youngs_modulus=gp.youngs_modulus,
              poisson_ratio=gp.poisson_ratio, bore_radius=0.5 * geo.rf1)
    rolls = np.linspace(geo.roll_start, geo.roll_end, 7)
    comp = [tooth_compliance(geo.z1, geo.rb1, geo.rf1, r, **kw) for r in rolls]
    for c in comp:
        assert c.bending > 0 and c.shear > 0 and c.axial > 0 and c.fillet > 0
    # a load further out on the tooth bends it more
    bending = [c.bending for c in comp]
    assert all(b2 > b1 for b1, b2 in zip(bending, bending[1:]))
    # compliance scales as 1/E and 1/B
    stiff = tooth_compliance(geo.z1, geo.rb1, geo.rf1, rolls[3], **{**kw, "youngs_modulus": 2 * gp.youngs_modulus})
    assert stiff.total == pytest.approx(comp[3].total / 2, rel=1e-12)


def test_pair_stiffness_is_series_of_both_teeth_and_contact(config, pair):
    gp = config.gear_pair
    geo = pair.geometry
    roll = 0.5 * (geo.roll_start + geo.roll_end)
    kw = dict(pressure_angle=gp.pressure_angle, face_width=gp.face_width, youngs_modulus=gp.youngs_modulus,
              poisson_ratio=gp.poisson_ratio)
    t1 = tooth_compliance(geo.z1, geo.rb1, geo.rf1, roll, bore_radius=0.5 * geo.rf1, **kw)
    t2 = tooth_compliance(geo.z2, geo.rb2, geo.rf2, geo.roll2_from_roll1(roll), bore_radius=0.5 * geo.rf2, **kw)
    expected = 1 / (1 / hertz_stiffness(gp.face_width, gp.youngs_modulus, gp.poisson_ratio) + t1.total + t2.total)
    assert pair_stiffness(geo, gp, roll) == pytest.approx(expected, rel=1e-12)
    # the table interpolates the same function
    assert pair.table(roll) == pytest.approx(expected, rel=1e-5)
