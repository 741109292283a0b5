"""Read-offs of sweep curves on constructed curves with known answers."""

import numpy as np
import pytest

from gear_vibration.analysis.curves import crossings, minimum, peaks, resonance_speeds


def test_crossings_are_located_by_interpolation_and_oriented():
    x = np.linspace(0, 10, 101)
    curves = {"a": x - 3.0, "b": 0.5 * x}  # cross at x = 6: a rises above b
    [c] = crossings(x, curves, "a", "b")
    assert c.x == pytest.approx(6.0, abs=1e-12) and c.rising
    curves = {"a": np.sin(x), "b": np.zeros_like(x)}
    found = [c.x for c in crossings(x, curves, "a", "b")]
    np.testing.assert_allclose(found, [np.pi, 2 * np.pi, 3 * np.pi], atol=2e-3)  # chord error of 0.1 steps
    assert [c.rising for c in crossings(x, curves, "a", "b")] == [False, True, False]
    assert crossings(x, {"a": x + 1, "b": x}, "a", "b") == []


def test_minimum_of_a_sampled_parabola_is_exact():
    x = np.arange(0, 5001, 100.0)
    y = 3e3 + 2e-3 * (x - 1234.0) ** 2
    t, f = minimum(x, y, exclude_below=100.0)
    assert t == pytest.approx(1234.0, abs=1e-6) and f == pytest.approx(3e3, abs=1e-6)
    # an edge minimum stays at the edge; excluded points are ignored
    t, _ = minimum(x, x.astype(float), exclude_below=100.0)
    assert t == 100.0


def test_peaks_and_resonance_speeds():
    x = np.linspace(0, 5000, 501)
    y = 1 / ((x - 2100) ** 2 + 50**2) + 0.5 / ((x - 1050) ** 2 + 40**2)
    found = [p for p, _ in peaks(x, y, prominence=0.05)]
    np.testing.assert_allclose(found, [1050, 2100], atol=10)
    res = resonance_speeds([1225.0], 35, orders=(1, 2), max_speed=5000)
    assert res == [(1050.0, 2, 1225.0), (2100.0, 1, 1225.0)]


def test_optimum_needs_an_interior_minimum():
    from gear_vibration.analysis.curves import optimum

    x = np.arange(100, 5001, 100.0)
    t, f = optimum(x, 0.3 + 1e-7 * (x - 900.0) ** 2)
    assert t == pytest.approx(900.0, abs=1e-6) and f == pytest.approx(0.3, abs=1e-9)
    assert optimum(x, np.full_like(x, 2.075)) is None  # flat: the unrelieved design
    assert optimum(x, 1.0 + x / 5000) is None  # lowest at the edge
    # noise-level crossings are not critical speeds
    curves = {"a": np.full(50, 10.0) + 0.01 * (-1.0) ** np.arange(50), "b": np.full(50, 10.0)}
    assert crossings(np.arange(50.0), curves, "a", "b", min_gap=0.2) == []
