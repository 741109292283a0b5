"""Where the teeth touch (model/contact.py): the pairs in contact lie on both gears' drawn
flanks, they carry the kernel's mesh force by the kernel's load-sharing law, one pair alone
in the single-contact zone."""

import math

import numpy as np
import pytest

from gear_vibration.core import layout as lay
from gear_vibration.core.mesh import load_sharing
from gear_vibration.model.contact import contact_pairs, gear_outlines, line_of_action, mesh_deflection
from gear_vibration.model.gear_pair import GearPair


@pytest.fixture(scope="module")
def short_pair():
    return GearPair.from_config(relief="short")


def _rotate(xy, angle):
    c, s = math.cos(angle), math.sin(angle)
    return xy @ np.array([[c, s], [-s, c]])


def _distance(points, curve):
    """Distance of each point from the polyline ``curve`` (its segments, not its vertices)."""
    a, b = curve[:-1][None], curve[1:][None]
    p = points[:, None, :]
    ab = b - a
    w = np.clip(np.sum((p - a) * ab, axis=2) / np.maximum(np.sum(ab * ab, axis=2), 1e-30), 0.0, 1.0)
    return np.min(np.linalg.norm(p - (a + w[..., None] * ab), axis=2), axis=1)


def test_contact_pairs_lie_on_both_gears_flanks_and_match_the_contact_ratio(short_pair):
    """The pairs in contact are where the outlined teeth touch, and two pairs are in contact
    for the fraction epsilon - 1 of each mesh period (the path of contact over the base pitch)."""
    g = short_pair.geometry
    t1, u = line_of_action(g)
    o2 = np.array([g.nominal_center_distance, 0.0])
    pinion, wheel = gear_outlines(g, samples=600)
    pitch = short_pair.params[lay.PITCH1]
    angles = np.linspace(0.0, 3 * pitch, 90, endpoint=False) + 0.1234
    pairs = []
    for angle in angles:
        contact = contact_pairs(short_pair, angle, 31e3)
        positions = contact.positions
        pairs.append(len(positions))
        assert g.start_of_action - 1e-12 <= positions.min() and positions.max() <= g.end_of_action + 1e-12
        points = t1 + positions[:, None] * u
        # on gear 1's turned flanks and on gear 2's, turned the other way by the ratio
        # (tolerance: chords of about 60 um on flanks of some 30 mm curvature radius sag < 0.01 um)
        assert _distance(points, _rotate(pinion, angle)).max() < 2e-7
        assert _distance(points, o2 + _rotate(wheel, -angle * g.z1 / g.z2)).max() < 2e-7
        # and not if gear 2 lagged a quarter of a pitch (the test can fail)
        assert _distance(points, o2 + _rotate(wheel, -(angle - pitch / 4) * g.z1 / g.z2)).max() > 1e-3
        assert contact.shares.sum() == pytest.approx(1.0)
    two = np.mean(np.array(pairs) == 2)
    assert set(pairs) <= {1, 2}
    assert two == pytest.approx(g.contact_ratio - 1, abs=1.5 / 30)  # 30 angles per mesh period
    # T2 is where the line of action touches gear 2's base circle
    assert np.linalg.norm(t1 + g.line_of_action * u - o2) == pytest.approx(g.rb2, rel=1e-12)


def test_pair_loads_carry_the_kernels_force_at_static_equilibrium(short_pair):
    """The kernel's static equilibrium (solved on the whole model) puts the mesh at some
    deflection and force. Shared by the model, that force gives the kernel's deflection back,
    and the pair loads are the ones the kernel's law gives there; in the single-contact zone
    one pair carries it all."""
    P = short_pair.params
    g = short_pair.geometry
    torque = 2500.0
    single = [g.start_of_action + s for s in g.single_contact_zone]
    seen = set()
    for angle in np.linspace(0.0, P[lay.PITCH1], 13, endpoint=False) + 0.01:
        state = short_pair.static_state(torque, angle)
        mesh = short_pair.mesh_outputs(state, angle)
        contact = contact_pairs(short_pair, angle, mesh[lay.OUT_FORCE])
        assert contact.loads.sum() == pytest.approx(mesh[lay.OUT_FORCE], rel=1e-12)
        # (the kernel's pairs sit a few microradians further along: the supports' deflection
        # turns the line of action; the model leaves that out: deflection and loads move < 1 %)
        assert contact.deflection == pytest.approx(mesh[lay.OUT_DEFLECTION], rel=0.01)
        kernel_loads = contact.stiffness * np.maximum(0.0, mesh[lay.OUT_DEFLECTION] - contact.relief)
        np.testing.assert_allclose(contact.shares, kernel_loads / kernel_loads.sum(), atol=2e-3)
        alone = [single[0] + 1e-4 < s < single[1] - 1e-4 for s in contact.positions]
        if any(alone):
            seen.add("single")
            assert len(contact.positions) == 1 and contact.loads[0] == pytest.approx(mesh[lay.OUT_FORCE], rel=1e-12)
        elif len(contact.positions) == 2:
            seen.add("double")
            assert np.all(contact.loads > 0.0)  # 2500 N m deflects the mesh past the short relief's 20 um
    assert seen == {"single", "double"}  # both zones were met


def test_the_deflection_carries_the_force_under_the_kernels_law():
    """mesh_deflection inverts core.mesh.load_sharing exactly, relieved pairs touching or
    not, and a force <= 0 loads nothing."""
    rng = np.random.default_rng(7)
    for _ in range(200):
        n = int(rng.integers(1, 3, endpoint=True))
        k = rng.uniform(1e8, 4e8, n)
        relief = np.where(rng.random(n) < 0.5, 0.0, rng.uniform(0.0, 3e-5, n))
        force = float(rng.uniform(1.0, 6e4))
        d = mesh_deflection(k, relief, force)
        assert load_sharing(d, k, relief, n) == pytest.approx(force, rel=1e-12)
    assert mesh_deflection(np.array([3e8]), np.array([0.0]), -5e3) == 0.0
    # a relieved pair starts carrying once the deflection reaches its relief: continuous in F
    k, relief = np.array([2e8, 3e8]), np.array([0.0, 1e-5])
    at = 2e8 * 1e-5  # the force at which the second pair touches
    assert mesh_deflection(k, relief, at * (1 - 1e-9)) == pytest.approx(mesh_deflection(k, relief, at * (1 + 1e-9)),
                                                                       rel=1e-8)
