"""Tip relief shapes per gear (docs/relief.md): the parabolic law's closed forms as the linear
one's (test_mesh.py), the linear relief bit for bit as before, the static criterion against
the classical estimate, and the optimize-relief command's input checks and static run.

The parabolic law, x the distance into a tip's relief zone from its start (length L from the
tip, amount a at the tip): P = a (x / L)^2; P = a at the tip, a/4 half-way, and its slope
2 a x / L^2 is 0 where the relief starts (tangent to the involute).
"""

import json
import math

import numpy as np
import pytest

from gear_vibration.cli import main
from gear_vibration.config import ConfigError, load_config
from gear_vibration.core import layout as lay
from gear_vibration.model.contact import contact_deflections, pairs_at, static_transmission_error
from gear_vibration.model.gear_pair import GearPair, with_changes
from gear_vibration.simulation.stepper import Stepper
from gear_vibration.study.optimize_relief import Design, StaticModel
from gear_vibration.units import RPM
from test_mesh import assert_load_sharing

from conftest import ROOT



def tip_relief(into, shape, length, amount):
    """Independent statement of the law: relief ``into`` m into the zone from its start."""
    if length <= 0 or into <= 0:
        return 0.0
    return amount * (into / length) ** (2 if shape == "parabolic" else 1)


def independent_pairs(pair, u, tips):
    """(stiffness, relief) of each pair in contact at mesh phase u, by own bookkeeping;
    ``tips``: ((shape, length, amount) of gear 1, of gear 2)."""
    geo = pair.geometry
    start = geo.start_of_action_at(geo.center_distance)
    (s1, l1, a1), (s2, l2, a2) = tips
    out = []
    for j in range(-1, 3):
        s = geo.rb1 * (geo.roll_start + u + j * geo.angular_pitch1)  # m from T1
        if not (start <= s <= geo.end_of_action):
            continue
        relief = tip_relief(l1 - (geo.end_of_action - s), s1, l1, a1) + tip_relief(l2 - (s - start), s2, l2, a2)
        out.append((pair.table(s / geo.rb1), relief))
    return out


DESIGNS = {  # name: relief config, ((shape, length, amount) gear 1, gear 2)
    "parabolic": ({"shape": "parabolic", "length": 6e-3, "amount": 20e-6},
                  (("parabolic", 6e-3, 20e-6),) * 2),
    "parabolic overlap": ({"shape": "parabolic", "length": 9e-3, "amount": 40e-6},
                          (("parabolic", 9e-3, 40e-6),) * 2),
    "per gear": ({"gear1": {"shape": "parabolic", "length": 10e-3, "amount": 30e-6},
                  "gear2": {"length": 4e-3, "amount": 15e-6}},
                 (("parabolic", 10e-3, 30e-6), ("linear", 4e-3, 15e-6))),
}


@pytest.fixture(scope="module")
def relief_pairs(linear_config):
    cfg = with_changes(linear_config, {"reliefs": {name: spec for name, (spec, _) in DESIGNS.items()}})
    return {name: GearPair.from_config(cfg, name) for name in DESIGNS}


def _phase(pair, position_mm):
    return position_mm * 1e-3 / pair.geometry.rb1


CASES = [
    # design, newest pair position (mm from the start of action), deflections (um), case
    ("parabolic", 3.0, (1, 4, 40, 80), 4),        # newest pair in gear 2's parabolic zone
    ("parabolic", 11.0, (1, 4, 40, 80), 3),       # older pair (at 28.7 mm) in gear 1's
    ("parabolic overlap", 6.0, (1, 8, 20, 60), 5),  # both zones, both parabolic
    ("per gear", 3.0, (1, 4, 40, 80), 5),         # gear 2 linear 4 mm + gear 1 parabolic 10 mm
    ("per gear", 6.0, (1, 4, 40, 80), 3),         # only gear 1's (parabolic) in play
]


@pytest.mark.parametrize("design, position, deflections, case", CASES)
def test_parabolic_and_per_gear_load_sharing_matches_closed_forms(relief_pairs, design, position, deflections,
                                                                  case):
    pair = relief_pairs[design]
    u = _phase(pair, position)
    pairs = independent_pairs(pair, u, DESIGNS[design][1])
    ks, ps = [k for k, _ in pairs], [p for _, p in pairs]
    assert sum(p > 0 for p in ps) == (2 if case == 5 else 1)
    assert_load_sharing(pair, u, ks, ps, deflections, case)


def test_parabolic_relief_is_amount_at_the_tip_a_quarter_half_way_and_tangent_at_its_start(relief_pairs):
    pair = relief_pairs["parabolic"]
    geo, length, amount = pair.geometry, 6e-3, 20e-6
    # gear 2's tip is the start of action: put the newest pair `from_tip` m from it
    for from_tip, expected in ((0.0, amount), (length / 2, amount / 4), (length / 4, amount * 9 / 16),
                               (length - 1e-4, amount * (1e-4 / length) ** 2), (length + 1e-4, 0.0)):
        rolls, _, relief = pairs_at(pair.params, pair.table.values, from_tip / geo.rb1)
        newest = int(np.argmin(rolls))
        assert relief[newest] == pytest.approx(expected, rel=1e-9, abs=1e-18)
    # tangent: the relief 0.1 mm in is 100 times smaller than 1 mm in (quadratic, not linear)
    near = pairs_at(pair.params, pair.table.values, (length - 1e-4) / geo.rb1)[2].max()
    far = pairs_at(pair.params, pair.table.values, (length - 1e-3) / geo.rb1)[2].max()
    assert far / near == pytest.approx(100.0, rel=1e-6)


def test_parabolic_long_relief_static_te_closed_form():
    """Constant pair stiffness k and a parabolic relief over the whole double zone L_d on both
    tips: in double contact (u = s / L_d) the pairs' reliefs a (1 - u)^2 and a u^2 share
    F, d = F / 2k + a (1 - 2u + 2u^2) / 2 while both carry; in single contact d = F / k."""
    cfg = load_config()
    pair = GearPair.from_config(cfg, "none")
    geo = pair.geometry
    k = 3e8
    table = np.full_like(pair.table.values, k)
    ld = geo.contact_length - geo.rb1 * geo.angular_pitch1  # double zone length (eps - 1) p_b
    static = StaticModel(cfg)
    force, amount = 20000.0, 30e-6  # a < F / k: both pairs carry all through the double zone
    params = static.params(Design("parabolic", ld, amount))
    te = static_transmission_error(params, table, force * geo.rb1, samples=600)
    phase = np.arange(600) / 600 * geo.angular_pitch1
    s = phase * geo.rb1  # newest pair's distance from the start of action (nominal geometry)
    u = s / ld
    expected = np.where(s < ld, force / (2 * k) + amount * (1 - 2 * u + 2 * u * u) / 2, force / k)
    assert te == pytest.approx(expected, rel=1e-9, abs=1e-15)


# -- linear as before -----------------------------------------------------------------------
# (The lane kernel's and the replay's tests compare the linear relief's runs with the kernel as
# it is; a golden-bits file of an earlier revision would hold only on the CPU it was written on.)
def test_linear_written_explicitly_or_per_gear_alike_packs_the_same_parameters(config):
    forms = {"today": {"length": 6e-3, "amount": 20e-6},
             "explicit": {"shape": "linear", "length": 6e-3, "amount": 20e-6},
             "per_gear": {"gear1": {"length": 6e-3, "amount": 20e-6}, "gear2": {"length": 6e-3, "amount": 20e-6}}}
    cfg = with_changes(config, {"reliefs": forms})
    params = [GearPair.from_config(cfg, name).params for name in forms]
    for p in params[1:]:
        assert np.array_equal(p, params[0])
    assert params[0][lay.RELIEF_SHAPE1] == params[0][lay.RELIEF_SHAPE2] == lay.RELIEF_LINEAR


@pytest.mark.parametrize("relief, words", [
    ({"gear1": {"length": 6e-3, "amount": 2e-5}}, "only gear1 given: give both gear1 and gear2"),
    ({"length": 6e-3, "amount": 2e-5, "gear1": {"length": 1e-3, "amount": 1e-5}}, "either length and amount"),
    ({"shape": "cubic", "length": 6e-3, "amount": 2e-5}, "reliefs.x.shape"),
    ({"gear1": {"length": 20e-3, "amount": 2e-5}, "gear2": {"length": 12e-3, "amount": 2e-5}},
     "gear1.length + gear2.length = 32 mm is longer than the path of contact"),
    ({"gear1": {"length": 0, "amount": 2e-5}, "gear2": {"length": 1e-3, "amount": 2e-5}}, "both be zero"),
])
def test_a_bad_relief_is_refused_in_one_line(config, relief, words):
    with pytest.raises(ConfigError, match=words.replace("+", r"\+")) as info:
        with_changes(config, {"reliefs": {"x": relief}})
    assert "\n" not in str(info.value)


def test_a_relief_on_one_gear_only_relieves_only_its_end_of_the_path(linear_config):
    cfg = with_changes(linear_config, {"reliefs": {"g1": {"gear1": {"length": 6e-3, "amount": 2e-5},
                                                          "gear2": {"length": 0, "amount": 0}}}})
    pair = GearPair.from_config(cfg, "g1")
    geo = pair.geometry
    for position_mm, relieved in ((3.0, False), (11.0, True)):  # 11 mm: the older pair near gear 1's tip
        _, _, relief = pairs_at(pair.params, pair.table.values, position_mm * 1e-3 / geo.rb1)
        assert (relief.max() > 0) == relieved


# -- the static criterion and the classical estimate ----------------------------------------
def test_static_optimum_amount_agrees_with_the_classical_estimate(config):
    """At 2500 N m, the linear relief from each tip to the highest point of single contact
    (length (eps - 1) p_b, the classical long relief): the amount that minimises the loaded
    static TE's peak-to-peak agrees within 15 % with the classical estimate, the deflection
    difference between single and double contact made up by the relief. With both tips
    relieved, the two pairs in double contact share the load, so the relief lifts their
    deflection by about half its amount: the amount is twice the difference (docs/relief.md)."""
    torque = 2500.0
    static = StaticModel(config)
    geo = static.pair.geometry
    long_relief = geo.contact_length - geo.rb1 * geo.angular_pitch1
    amounts = np.arange(10e-6, 160e-6, 0.5e-6)
    te = [static.te_p2p(Design("linear", long_relief, a), torque) for a in amounts]
    best = amounts[int(np.argmin(te))]
    single, double = contact_deflections(static.pair.params, static.pair.table.values, torque)
    assert single > double > 0
    assert best / 2 == pytest.approx(single - double, rel=0.15)
    assert static.classical_amount(torque)["amount_m"] == pytest.approx(2 * (single - double), rel=1e-12)
    assert min(te) < 0.2 * static.te_p2p(Design("linear", 0.0, 0.0), torque)  # the relief does its job


# -- the command -----------------------------------------------------------------------------
def _run(capsys, argv):
    code = main(argv)
    captured = capsys.readouterr()
    return code, captured.out, captured.err


@pytest.mark.parametrize("extra, words", [
    (["--speeds", "5000:1000"], ["--speeds", "5000:1000 is out of range", "A < B"]),
    (["--speeds", "fast"], ["--speeds", "'fast' is not a range"]),
    (["--torques", "0:500"], ["--torques", "0:500 is out of range", "0 < A"]),
    (["--weights", "1", "2", "3"], ["--weights: 3 values given", "allowed 20"]),
    (["--weights", "0", "0", "0", "0"], ["--weights 0 0 0 0", "at least one > 0"]),
    (["--lengths", "1:20"], ["--lengths 1:20", "HI <= 15.155 mm"]),
    (["--objective", "rms"], ["--objective", "invalid choice"]),
])
def test_bad_input_is_one_line_and_exit_2(tmp_path, capsys, extra, words):
    argv = ["optimize-relief", "--speeds", "1000:5000", "--torques", "500:5000", "--objective", "static-te",
            "-o", str(tmp_path / "d.yaml"), "-q"]
    argv = argv + extra
    code, out, err = _run(capsys, argv)
    assert code == 2
    assert len(err.strip().splitlines()) == 1, err
    for w in words:
        assert w in err
    assert not (tmp_path / "d.yaml").exists()


def test_the_input_config_is_not_overwritten(tmp_path, capsys):
    cfg = tmp_path / "pair.yaml"
    cfg.write_text((ROOT / "config" / "gear_pair.yaml").read_text())
    before = cfg.read_text()
    code, _, err = _run(capsys, ["optimize-relief", "--config", str(cfg), "--speeds", "1000:2000", "--torques",
                                 "500:1000", "--objective", "static-te", "-o", str(cfg), "-q"])
    assert code == 2 and "must not overwrite an input" in err
    assert cfg.read_text() == before


def test_static_te_run_writes_a_config_whose_optimum_beats_long_relief(tmp_path, capsys):
    out = tmp_path / "design.yaml"
    code, stdout, _ = _run(capsys, ["optimize-relief", "--speeds", "1000:2000", "--torques", "2000:3000",
                                    "--torque-points", "2", "--objective", "static-te", "--screen", "4",
                                    "--refine", "1", "-o", str(out), "-q"])
    assert code == 0, stdout
    cfg = load_config(out)
    assert set(cfg.reliefs) == {"none", "short", "long", "optimum"}  # the input's, plus the design
    static = StaticModel(cfg)
    opt = cfg.relief("optimum").tips[0]
    design = Design(opt.shape, opt.length, opt.amount)
    long_relief = Design("linear", 6e-3, 20e-6)
    for torque in (2000.0, 3000.0):
        assert static.te_p2p(design, torque) < 0.5 * static.te_p2p(long_relief, torque)
    assert "# Tip relief designed by gear-vibration optimize-relief" in out.read_text()
    assert math.isfinite(float(stdout.split("static-te = ")[1].split()[0]))


@pytest.mark.slow
def test_dynamic_run_on_dask_resumes_from_its_cache_and_reports(tmp_path, capsys):
    """A tiny envelope (2 speeds x 1 torque, 2 x 2 designs per shape, linear only): the
    optimum beats the long relief on max-p2p; a second run simulates nothing (every point
    from the cache); the report holds its figures and findings."""
    argv = ["optimize-relief", "--speeds", "2000:3000", "--speed-points", "2", "--torques", "1500:2500",
            "--torque-points", "1", "--design-torque", "2000", "--shapes", "linear", "--screen", "2",
            "--refine", "0", "--lengths", "4:12", "--amounts", "20:80", "--workers", "2",
            "--cache", str(tmp_path / "cache"), "-q"]
    code, out, _ = _run(capsys, argv + ["-o", str(tmp_path / "d.yaml"), "--report", str(tmp_path / "report"),
                                        "--sweep-points", "3"])
    assert code == 0, out
    findings = json.loads((tmp_path / "report" / "findings.json").read_text())
    designs = findings["designs"]
    assert designs["optimum"]["objective"] < designs["long"]["objective"]
    for name in ("objective_map", "static_map", "speed_sweep", "torque_sweep", "robustness", "static_te"):
        assert (tmp_path / "report" / f"{name}.png").stat().st_size > 10000
    code, out, _ = _run(capsys, argv + ["-o", str(tmp_path / "d2.yaml")])
    assert code == 0 and " 0 points simulated, 8 cached" in out, out
    assert load_config(tmp_path / "d2.yaml").relief("optimum") == load_config(tmp_path / "d.yaml").relief("optimum")
