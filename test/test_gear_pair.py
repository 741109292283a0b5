"""GearPair is built complete and never changed: read-only arrays, copies that stay copies,
and the time step and damping table it was built with."""

import dataclasses
import math

import numpy as np
import pytest

from gear_vibration.core import layout as lay
from gear_vibration.model.gear_pair import GearPair, with_changes
from gear_vibration.model.modal import decay_time, modal_analysis
from gear_vibration.simulation.stepper import Stepper


@pytest.fixture(scope="module")
def long_pair():
    return GearPair.from_config(relief="long")


def test_the_kernels_arrays_cannot_be_written(long_pair):
    for array in (long_pair.params, long_pair.table.values, long_pair.with_tooth_stiffness({3: 0.6}).params):
        with pytest.raises(ValueError, match="read-only"):
            array[0] = 1.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        long_pair.dt = 1e-6


def test_a_pair_sent_to_another_process_stays_read_only(long_pair):
    """Dask pickles what it sends; numpy does not keep the read-only flag through pickle."""
    import pickle

    arrived = pickle.loads(pickle.dumps(long_pair))
    np.testing.assert_array_equal(arrived.params, long_pair.params)
    for array in (arrived.params, arrived.table.values):
        with pytest.raises(ValueError, match="read-only"):
            array[0] = 1.0


def test_a_changed_copy_takes_its_own_read_only_arrays(long_pair):
    """A pair made from another with a writeable array (a test's unstable variant) holds a
    read-only copy: writing the caller's array afterwards changes neither pair."""
    before = long_pair.params.copy()
    mine = long_pair.params.copy()
    mine[lay.KB1] *= 2.0
    stiffer = dataclasses.replace(long_pair, params=mine)
    mine[lay.KB1] = 0.0
    assert stiffer.params[lay.KB1] == 2.0 * before[lay.KB1] and not stiffer.params.flags.writeable
    np.testing.assert_array_equal(long_pair.params, before)
    faulty = long_pair.with_tooth_stiffness({3: 0.6})
    np.testing.assert_array_equal(long_pair.params, before)  # the fault is the copy's alone
    assert faulty.tooth_stiffness[3] == 0.6 and long_pair.tooth_stiffness[3] == 1.0


def test_the_kernel_runs_on_the_read_only_pair(long_pair):
    """The compiled kernel reads the read-only arrays (it writes none of them), and starting
    at static equilibrium it stays there: the mean force is the static one, T1/rb1."""
    stepper = Stepper(long_pair, torque=2500.0)
    block = stepper.step(2000, 10 * math.pi / 30, 2500.0, stride=20)
    assert block.status == lay.STATUS_OK
    force = block.rows[:, lay.OUT_FORCE]
    assert np.mean(force) == pytest.approx(2500.0 / long_pair.geometry.rb1, rel=0.02)


def test_the_built_pair_comes_with_its_step(config, long_pair):
    """The step comes with the pair: it resolves the highest linearized mode (40 steps a
    period by default); a step given in the configuration is taken as it is, the rest of
    the pair unchanged."""
    f_high = modal_analysis(long_pair).frequencies.max()
    assert 0.0 < long_pair.dt <= 1.0 / (40 * f_high) * (1 + 1e-12)
    fixed = GearPair.from_config(with_changes(config, {"solver.time_step": 2e-6}), "long")
    assert fixed.dt == 2e-6
    np.testing.assert_array_equal(fixed.params, long_pair.params)


def test_the_warm_up_lets_every_linearized_mode_decay_to_its_tolerance(long_pair):
    """After decay_time, the free response of the linearized system (the matrix exponential
    of its first-order form) has shrunk every damped mode to at most the tolerance, the
    slowest one exactly to it."""
    import scipy.linalg

    tolerance = 1e-3
    t = decay_time(long_pair, tolerance)
    M, C, G, K = long_pair.linear_matrices()
    n = lay.NQ
    A = np.block([[np.zeros((n, n)), np.eye(n)], [-np.linalg.solve(M, K), -np.linalg.solve(M, C + G)]])
    eigenvalues, vectors = np.linalg.eig(A)
    decaying = -eigenvalues.real > 1.0  # the torsional rigid-body pair sits at ~0
    after = scipy.linalg.expm(A * t) @ vectors[:, decaying]
    shrink = np.linalg.norm(after, axis=0) / np.linalg.norm(vectors[:, decaying], axis=0)
    assert shrink.max() == pytest.approx(tolerance, rel=1e-6)
    assert 0.01 < t < 0.5  # tens of milliseconds: a few blocks of a replay, not seconds


def test_a_pair_built_where_a_dead_one_was_gets_its_own_decay_rate():
    """slowest_decay_rate is computed once a pair and kept while the pair lives (the steady-state
    driver asks at every point), under the pair's id. A calibration builds a pair at every
    evaluation, often at the address of one just freed: each must get its own rate (the
    eigenvalues' slowest decay, computed here directly), so what was kept goes with its pair."""
    import gc

    from gear_vibration.config import load_config
    from gear_vibration.model import modal

    config = load_config()
    zeta = config.mesh.zeta_m
    for k in range(6):
        pair = GearPair.from_config(with_changes(config, {"mesh.zeta_m": zeta * (1 + 0.5 * (k % 3))}), "long")
        sigma = -modal.modal_analysis(pair).eigenvalues.real
        assert modal.slowest_decay_rate(pair) == float(sigma[sigma > 1e-6 * sigma.max()].min())
        address = id(pair)
        assert address in modal._PER_PAIR
        del pair
        gc.collect()
        assert address not in modal._PER_PAIR  # a new pair at this address starts afresh
