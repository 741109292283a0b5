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
    assert_load_sharing(pair, u, [k for k, _ in pairs], [p for _, p in pairs], deflections, case)


def assert_load_sharing(pair, u, ks, ps, deflections, case):
    """At mesh phase u, for each deflection (um): the kernel's contact case and its mesh
    stiffness against the closed form of pairs of stiffness ks (N/m) and relief ps (m)."""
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


# -- pitch errors -------------------------------------------------------------------------------
PITCH_TOOTH, PITCH_ERROR = 3, 5e-6  # tooth 3 of gear 1's drive flank 5 um behind its place
PITCH_TORQUE = 1000.0               # N m: every pair in contact stays loaded (d - e > 0)


def _static_te(pair, angles):
    return np.array([pair.mesh_outputs(pair.static_state(PITCH_TORQUE, a), a)[lay.OUT_ATE] for a in angles])


@pytest.fixture(scope="module")
def unrelieved(linear_config):
    return GearPair.from_config(linear_config, "none")


def test_a_pitch_error_moves_the_static_te_by_its_share_of_the_load(unrelieved):
    """Pair i carries k_i max(0, d - e_i) (the error inside the relief term, docs/model.md
    §4.2). At a fixed mesh force F: while tooth i is the only pair in contact, d = F/k_i + e_i,
    so the static TE moves by e_i; with a pair j beside it, k_i (d - e_i) + k_j d = F gives
    d = (F + k_i e_i)/(k_i + k_j), a move of k_i e_i / (k_i + k_j); with tooth i out of mesh,
    none. Over a revolution that is a pulse of height e_i about one pitch wide (the shares
    entering and leaving add to about one), whose first shaft order is 2 e_i / z1."""
    geo = unrelieved.geometry
    z1, pitch, per_pitch = geo.z1, geo.angular_pitch1, 8
    angles = (np.arange(z1 * per_pitch) + 0.5) * pitch / per_pitch  # off the zones' edges
    faulty = unrelieved.with_pitch_errors({PITCH_TOOTH: PITCH_ERROR})
    moved = _static_te(faulty, angles) - _static_te(unrelieved, angles)
    expected = []
    for a in angles:
        newest, u = divmod(a, pitch)
        # test_mesh.pairs_at keeps the pairs j = -1..2 in contact, in order; which j each is:
        rolls = [j for j in range(-1, 3)
                 if geo.start_of_action_at(geo.center_distance) <= geo.rb1 * (geo.roll_start + u + j * pitch)
                 <= geo.end_of_action]
        k = [kj for kj, _ in pairs_at(unrelieved, u)]
        share = [kj / sum(k) for kj, j in zip(k, rolls) if (int(newest) - j) % z1 == PITCH_TOOTH]
        expected.append(PITCH_ERROR * (share[0] if share else 0.0))
    np.testing.assert_allclose(moved, expected, rtol=2e-3, atol=1e-3 * PITCH_ERROR)
    assert max(moved) == pytest.approx(PITCH_ERROR, rel=2e-3)  # the single-pair zone
    first_order = 2.0 * abs(np.fft.rfft(moved)[1]) / moved.size
    assert first_order == pytest.approx(2.0 * PITCH_ERROR / z1, rel=0.05)


def test_zero_pitch_errors_are_the_pair_without_them_bit_for_bit(config, unrelieved):
    """No per-tooth data, or factors of 1 and offsets of 0: the same samples to the last bit
    (the eccentric study pair with its long relief, through a run at 400 r/min)."""
    from gear_vibration.simulation.stepper import Stepper

    long_relief = GearPair.from_config(config, "long")
    for pair in (long_relief, long_relief.with_tooth_stiffness({3: 0.6})):
        rows = []
        for variant in (pair, pair.with_pitch_errors({}), pair.with_pitch_errors({PITCH_TOOTH: 0.0})):
            stepper = Stepper(variant, torque=2500.0)
            rows.append(stepper.step(4000, 400 * math.pi / 30, 2500.0, stride=1).rows)
        assert np.array_equal(rows[0], rows[1]) and np.array_equal(rows[0], rows[2])
    assert np.array_equal(unrelieved.with_pitch_errors({}).with_tooth_stiffness({3: 0.6}).params,
                          unrelieved.with_tooth_stiffness({3: 0.6}).params)


def test_pitch_errors_keep_the_stiffness_faults_and_refuse_what_no_gear_has(unrelieved):
    from gear_vibration.errors import UserError

    both = unrelieved.with_tooth_stiffness({3: 0.6}).with_pitch_errors({3: 4e-6, 7: -2e-6})
    assert both.tooth_stiffness[3] == 0.6
    # only differences between teeth are physical: packed from the most advanced tooth
    assert both.pitch_errors[3] == pytest.approx(6e-6) and both.pitch_errors[7] == 0.0
    assert both.pitch_errors[0] == pytest.approx(2e-6)
    with pytest.raises(UserError, match="tooth 35: gear 1 has teeth 0..34"):
        unrelieved.with_pitch_errors({35: 1e-6})
    with pytest.raises(UserError, match=r"tooth 2 pitch error 0.001: allowed \|e\| <= 0.1 mm"):
        unrelieved.with_pitch_errors({2: 1e-3})


def test_the_truths_pitch_errors_are_its_gear_seeded_or_named():
    """config/rig_truth.yaml's pitch_error_rms draws every tooth's error (the same for the same
    seed), pitch_error names teeth; both truths (without and with tooth faults) have them."""
    from gear_vibration.config import ConfigError
    from gear_vibration.twin.truth import TruthSpec

    spec = TruthSpec.load(None, relief="long", pitch_error_rms="4 um", pitch_error_seed=5, pitch_error={3: "8 um"},
                          tooth_stiffness={0: 0.6})
    errors = spec.pitch_errors(35)
    assert errors[3] == pytest.approx(8e-6) and errors == TruthSpec.load(None, **{
        "pitch_error_rms": 4e-6, "pitch_error_seed": 5, "pitch_error": {3: 8e-6}}).pitch_errors(35)
    drawn = np.array([e for tooth, e in errors.items() if tooth != 3])
    # 34 draws of N(0, 4 um): their rms within the chi distribution's 99.9 % range
    from scipy import stats

    low, high = np.sqrt(stats.chi2.ppf([0.0005, 0.9995], drawn.size) / drawn.size)
    assert 4e-6 * low < math.sqrt(np.mean(drawn ** 2)) < 4e-6 * high
    healthy, faulty = spec.pairs("long")
    expected = np.array([errors[i] for i in range(35)])
    np.testing.assert_allclose(healthy.pitch_errors, expected - expected.min(), atol=1e-18)
    np.testing.assert_array_equal(faulty.pitch_errors, healthy.pitch_errors)
    assert faulty.tooth_stiffness[0] == 0.6 and healthy.tooth_stiffness[0] == 1.0
    with pytest.raises(ConfigError, match="truth pitch_error_rms '4 kg'"):
        TruthSpec.load(None, pitch_error_rms="4 kg").pairs("long")
    with pytest.raises(ConfigError, match="allowed a length >= 0"):
        TruthSpec.load(None, pitch_error_rms="-1 um").pairs("long")
