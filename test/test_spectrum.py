"""Mesh-order spectra recover known harmonics exactly."""

import numpy as np

from gear_vibration.analysis.spectrum import mesh_order_amplitudes


def test_recovers_amplitudes_and_orders_of_known_harmonics():
    f_mesh = 1458.333333
    dt = 1.0 / (f_mesh * 64)  # 64 samples per mesh period
    t = np.arange(64 * 37) * dt  # 37 whole periods
    amps = {1: 1200.0, 2: 340.0, 3: 0.0, 5: 77.5}
    x = 25000.0 + sum(a * np.cos(2 * np.pi * k * f_mesh * t + 0.3 * k) for k, a in amps.items())
    got = mesh_order_amplitudes(x, dt, f_mesh, 6)
    want = np.array([amps.get(k, 0.0) for k in range(1, 7)])
    np.testing.assert_allclose(got, want, atol=1e-6)


def test_partial_period_is_cut_and_short_records_give_zero():
    f_mesh = 100.0
    dt = 1e-4
    t = np.arange(1000 + 37) * dt  # 10 periods and a bit
    got = mesh_order_amplitudes(np.sin(2 * np.pi * 2 * f_mesh * t), dt, f_mesh, 3)
    np.testing.assert_allclose(got, [0, 1, 0], atol=1e-9)
    assert np.all(mesh_order_amplitudes(np.ones(50), dt, f_mesh, 3) == 0)
    assert np.all(mesh_order_amplitudes(np.ones(500), dt, 0.0, 3) == 0)
