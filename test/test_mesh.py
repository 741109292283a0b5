"""Load sharing reproduces the closed forms of docs/model.md §4's five stiffness cases.

The closed forms, with k_A the pair outside relief, k_B the relieved pair and P its relief
at the contact point (docs/model.md prints k_s1 for the double-zone stiffness in the numerator
and for the lone pair in the "else" branch; the load-sharing derivation fixes which is which):

3/4. one pair relieved:  k = (k_A + k_B) / (1 + k_B P / F)   while F / k_A - P > 0,  else k_A
5.   both relieved, P_lo < P_hi (E3 = P1 - P2):
       F <= k_lo |E3|:   k = k_lo / (1 + k_lo P_lo / F)       (only the less relieved pair)
       otherwise:        k = (k1 + k2) / (1 + (k1 P1 + k2 P2) / F)
"""

import math

import numpy as np
import pytest

from gear_vibration.core import layout as lay
from support.kernel import evaluate
from gear_vibration.model.gear_pair import GearPair, with_changes


def closed_form(F, k, P):
    """docs/model.md §4 closed forms for 1 or 2 pairs with reliefs P at the contact points."""
    if len(k) == 1:
        return k[0]
    (k1, k2), (p1, p2) = k, P
    if p1 == 0 and p2 == 0:
        return k1 + k2
    if p1 == 0 or p2 == 0:
        (ka, pa), (kb, pb) = ((k1, p1), (k2, p2)) if p1 == 0 else ((k2, p2), (k1, p1))
        return (ka + kb) / (1 + kb * pb / F) if F / ka - pb > 0 else ka
    (klo, plo), (khi, phi) = sorted([(k1, p1), (k2, p2)], key=lambda kp: kp[1])
    if F <= klo * (phi - plo):
        return klo / (1 + klo * plo / F)
    return (k1 + k2) / (1 + (k1 * p1 + k2 * p2) / F)


def pairs_at(pair, u):
    """Independent bookkeeping: stiffness and relief of each pair in contact at mesh phase u."""
    geo, p = pair.geometry, pair.params
    length, amount = p[lay.RELIEF_LEN], p[lay.RELIEF_AMT]
    start = geo.start_of_action_at(geo.center_distance)
    out = []
    for j in range(-1, 3):
        s = geo.rb1 * (geo.roll_start + u + j * geo.angular_pitch1)  # m from T1
        if not (start <= s <= geo.end_of_action):
            continue
        relief = 0.0
        if length > 0:
            relief += amount * max(0.0, length - (geo.end_of_action - s)) / length
            relief += amount * max(0.0, length - (s - start)) / length
        out.append((pair.table(s / geo.rb1), relief))
    return out


def mesh_state(pair, u, deflection):
    """Mesh outputs of a state at rest whose newest pair sits at phase u, with the given deflection."""
    p = pair.params
    shift = pair.geometry.working_pressure_angle - p[lay.ALPHA_T]  # no eccentricity: gamma = 0
    angle = u - shift
    y = np.zeros(lay.NSTATE)
    backlash = p[lay.BACKLASH] + (p[lay.RB1] + p[lay.RB2]) * (
        math.tan(pair.geometry.working_pressure_angle) - pair.geometry.working_pressure_angle - p[lay.INV_ALPHA_T])
    y[lay.TZ1] = (backlash + deflection) / p[lay.RB1]
    return evaluate(pair, y, angle)[1]


@pytest.fixture(scope="module")
def designs(linear_config):
    cfg = with_changes(linear_config, {"reliefs": {
        "none": {"length": 0, "amount": 0},
        "long": {"length": 6e-3, "amount": 20e-6},
        "overlap": {"length": 8e-3, "amount": 20e-6},  # both relief zones in play at once
    }})
    return {name: GearPair.from_config(cfg, name) for name in ("none", "long", "overlap")}


def _phase(pair, position_mm):
    """Mesh phase (rad) that puts the newest pair at ``position_mm`` from the start of action."""
    return position_mm * 1e-3 / pair.geometry.rb1


CASES = [
    # design, newest pair position (mm), deflections (um), expected case
    ("none", 14.0, (5, 40, 80), 1),     # single-tooth zone
    ("none", 6.0, (5, 40, 80), 2),      # double zone, no relief
    ("long", 3.0, (2, 8, 40, 80), 4),   # newest pair in gear 2's relief zone
    ("long", 11.0, (2, 8, 40, 80), 3),  # older pair (at 28.7 mm) in gear 1's zone
    ("overlap", 6.0, (1, 6, 12, 40), 5),  # both zones
]


@pytest.mark.parametrize("design, position, deflections, case", CASES)
def test_load_sharing_matches_closed_forms(designs, design, position, deflections, case):
    pair = designs[design]
    u = _phase(pair, position)
    pairs = pairs_at(pair, u)
    ks, ps = [k for k, _ in pairs], [p for _, p in pairs]
    for d_um in deflections:
        mesh = mesh_state(pair, u, d_um * 1e-6)
        F = mesh[lay.OUT_FORCE]
        assert mesh[lay.OUT_DEFLECTION] == pytest.approx(d_um * 1e-6, rel=1e-9)
        if F == 0.0:  # all pairs relieved beyond the deflection: no contact
            assert min(ps) >= d_um * 1e-6 and mesh[lay.OUT_CASE] == 0
            continue
        assert mesh[lay.OUT_CASE] == case
        assert mesh[lay.OUT_STIFFNESS] == pytest.approx(closed_form(F, ks, ps), rel=1e-9)


def test_relieved_cases_cover_both_branches(designs):
    # case 3 with a deflection below the relief: only the unrelieved pair carries load
    pair = designs["long"]
    u = _phase(pair, 11.0)
    (ka, pa), (kb, pb) = pairs_at(pair, u)
    assert pa == 0 and pb > 5e-6
    light = mesh_state(pair, u, 0.5 * pb)
    assert light[lay.OUT_STIFFNESS] == pytest.approx(ka, rel=1e-9)
    heavy = mesh_state(pair, u, 3 * pb)
    assert heavy[lay.OUT_STIFFNESS] > ka


def test_back_side_contact_is_reported_negative(designs):
    pair = designs["none"]
    u = _phase(pair, 14.0)
    p = pair.params
    mesh = mesh_state(pair, u, -10e-6)  # 10 um short of the drive flank: in the gap
    backlash = mesh[lay.OUT_BACKLASH]
    # a DTE beyond -b~ presses the back flanks: negative force, negative case
    y = np.zeros(lay.NSTATE)
    y[lay.TZ1] = -(backlash + 30e-6) / p[lay.RB1]
    # the back flanks have their own phase (docs/model.md §3.2): put their newest pair at u
    angle = p[lay.BACK_PHASE] + (pair.geometry.working_pressure_angle - p[lay.ALPHA_T]) - u
    out = evaluate(pair, y, angle)[1]
    assert out[lay.OUT_CASE] == -1
    assert out[lay.OUT_FORCE] == pytest.approx(-out[lay.OUT_STIFFNESS] * 30e-6, rel=1e-9)
    # inside the dead zone: separation, zero force
    assert mesh[lay.OUT_FORCE] == 0.0 and mesh[lay.OUT_CASE] == 0
