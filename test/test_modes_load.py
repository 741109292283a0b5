"""`gear-vibration modes --torque T`: the modes of the static equilibrium under load, the
header naming the load they were linearised at."""

import re

import pytest

from gear_vibration.cli import main
from gear_vibration.config import load_config
from gear_vibration.model.gear_pair import GearPair
from gear_vibration.model.modal import modal_analysis


def _modes(capsys, *args):
    assert main(["modes", "--relief", "long", *args]) == 0
    out = capsys.readouterr().out.splitlines()
    rows = [line.split() for line in out if re.match(r"\s+\d+\s+\d", line)]
    mesh = max(rows, key=lambda r: float(r[4]))  # the mode with the largest mesh strain energy share
    return out[0], float(mesh[1])


def test_loaded_mesh_mode_rises_with_torque_and_the_header_names_the_load(capsys):
    header0, f0 = _modes(capsys)
    header, f = _modes(capsys, "--torque", "2500")
    assert "under input torque 0 N m" in header0  # the default still says which load
    assert "under input torque 2500 N m" in header
    # The long relief keeps pairs out of contact at no load: the loaded mesh is stiffer and
    # its mode higher (issue 24: 2614 Hz unloaded, 2937 Hz at 2500 N m); sqrt of the mean
    # stiffness ratio bounds the rise from above (the supports in series only dilute it).
    assert f > 1.05 * f0, (f0, f)
    pair = GearPair.from_config(load_config(), "long")
    ratio = (pair.mean_loaded_stiffness(2500.0) / pair.mean_loaded_stiffness(0.0)) ** 0.5
    assert f < ratio * f0 * (1 + 1e-9), (f0, f, ratio)
    k = re.search(r"mean loaded mesh stiffness ([\d.e+]+) N/m", header).group(1)
    assert float(k) == pytest.approx(pair.mean_loaded_stiffness(2500.0), rel=1e-3)


def test_a_given_mesh_stiffness_is_named_as_given(pair):
    modes = modal_analysis(pair, mesh_stiffness=4e8)
    assert modes.header().startswith("linearized at a given mesh stiffness 4e+08 N/m")
