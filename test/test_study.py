"""Sweeps on Dask, resuming from the cache, resonances where the linearized model puts them."""

import json

import numpy as np
import pandas as pd
import pytest

from gear_vibration.analysis.curves import resonance_speeds
from gear_vibration.model.modal import modal_analysis
from gear_vibration.model.gear_pair import GearPair, with_changes
from gear_vibration.study.sweep import Point, run_sweep, speed_points


@pytest.mark.slow
def test_sweep_on_a_dask_scheduler_equals_the_local_run(config, tmp_path):
    from dask.distributed import LocalCluster

    points = speed_points(["none", "long"], 1000.0, 3000.0, 1000.0, 2500.0)
    local = run_sweep(config, points, workers=2, progress=False)
    with LocalCluster(n_workers=1, threads_per_worker=2, processes=False, dashboard_address=None,
                      scheduler_kwargs={"dashboard_address": "127.0.0.1:0"}) as cluster:
        remote = run_sweep(config, points, scheduler=cluster.scheduler_address, progress=False)
    pd.testing.assert_frame_equal(local, remote)
    assert list(local["relief"]) == ["none"] * 3 + ["long"] * 3
    assert np.all(np.abs(local["mean_force_n"] / (2500 / GearPair.from_config(config).geometry.rb1) - 1) < 0.01)


@pytest.mark.slow
def test_interrupted_sweep_resumes_from_the_cache(config, tmp_path):
    points = [Point("short", 1500.0, 2500.0), Point("short", 1600.0, 2500.0)]
    first = run_sweep(config, points, cache_dir=tmp_path, workers=1, progress=False)
    files = sorted(tmp_path.glob("*.json"))
    assert len(files) == 2
    # mark one cached point: a resumed sweep reads it back instead of recomputing it,
    # and recomputes the point whose file is gone
    row = json.loads(files[0].read_text())
    row["dte_rms_m"] = -1.0
    files[0].write_text(json.dumps(row))
    files[1].unlink()
    again = run_sweep(config, points, cache_dir=tmp_path, workers=1, progress=False)
    assert (again["dte_rms_m"] == -1.0).sum() == 1
    recomputed = again[again["dte_rms_m"] != -1.0].iloc[0]
    original = first[first["speed_rpm"] == recomputed["speed_rpm"]].iloc[0]
    assert recomputed["p2p_force_n"] == original["p2p_force_n"]


@pytest.mark.slow
def test_speed_sweep_peaks_where_mesh_harmonics_meet_natural_frequencies(config):
    """Peaks of peak-to-peak force sit at k z1 n / 60 = f_i of the linearized system.

    Tolerance 5 %: the linearization holds the mean loaded mesh stiffness, while the
    stiffness varies by about +-25 % over a mesh period (parametric excitation) and contact
    loss near a peak softens the mesh (peaks lean to lower speed); the 25 r/min step adds
    about 1 %.

    Run with the study's mesh damping (docs/model.md §7.2): its lighter damping of the mesh mode
    keeps the peaks sharp. With the default constant form (zeta 0.077 on the mesh mode) the
    2nd-order mesh-mode peak stands only about 1.2 times above its window's edges.
    """
    config = with_changes(config, {"mesh.zeta_m": None, "mesh.xi": 0.07})
    pair = GearPair.from_config(config, "long")
    modes = modal_analysis(pair, mesh_stiffness=pair.mean_loaded_stiffness(2500.0))
    f_torsion = modes.lowest_torsional()
    f_mesh_mode = modes.frequencies[np.argmax(modes.mesh_fraction)]
    expected = {
        "2x torsional": 60 * f_torsion / (2 * 35),
        "1x torsional": 60 * f_torsion / 35,
        "2x mesh mode": 60 * f_mesh_mode / (2 * 35),
    }
    assert resonance_speeds([f_torsion], 35, orders=(1, 2))[0][0] == pytest.approx(expected["2x torsional"])
    points = []
    for n in expected.values():
        points += speed_points(["long"], round(0.88 * n / 25) * 25, round(1.12 * n / 25) * 25, 25.0, 2500.0)
    table = run_sweep(config, points, workers=2, progress=False)
    for name, n in expected.items():
        window = table[(table["speed_rpm"] > 0.88 * n - 1) & (table["speed_rpm"] < 1.12 * n + 1)]
        peak = float(window.loc[window["p2p_force_n"].idxmax(), "speed_rpm"])
        assert peak == pytest.approx(n, rel=0.05), (name, peak, n)
        # and it is a real peak: well above the window's edges
        edges = window.sort_values("speed_rpm")["p2p_force_n"].to_numpy()[[0, -1]]
        assert window["p2p_force_n"].max() > 1.3 * edges.max(), name


@pytest.mark.slow
def test_report_writes_every_figure_and_table(config, tmp_path):
    from gear_vibration.study.report import run_report

    # concentric: a point then settles in a window of 8 mesh periods instead of the hunting
    # period's 315, and what is checked here (every figure and table written) is the same
    config = with_changes(config, {"gear_pair.eccentricity": (0.0, 0.0)})
    findings = run_report(config, tmp_path, speed_step=1250.0, torque_step=2500.0, workers=2, progress=False,
                          sensitivity_points=[(2500.0, 2500.0)])
    names = ["speed_sweep", "torque_sweep", "resonance_map", "stiffness", "sensitivity_tornado",
             "frequencies_vs_bearing_stiffness"]
    for tag in ("1000rpm_2500Nm", "2500rpm_2500Nm", "5000rpm_2500Nm", "2500rpm_400Nm", "2500rpm_1600Nm",
                "2500rpm_5000Nm"):
        names += [f"time_{tag}", f"spectrum_{tag}"]
        assert (tmp_path / f"spectrum_{tag}.csv").exists()
    index = (tmp_path / "index.html").read_text()
    for name in names:
        png = tmp_path / f"{name}.png"
        assert png.stat().st_size > 10_000 and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert png.name in index
    for table in ("speed_sweep.csv", "torque_sweep.csv", "findings.json"):
        assert (tmp_path / table).exists() and table in index
    speed = pd.read_csv(tmp_path / "speed_sweep.csv")
    assert len(speed) == 3 * 5 and set(speed["relief"]) == {"none", "short", "long"}
    assert not list(tmp_path.glob(".*"))  # the files written aside were all moved in
    assert set(findings) >= {"speed_crossings", "torque_crossings", "optimal_torque", "resonances", "peaks"}
    # the sensitivity study ranks the five unknowns and names the one that moves the force most
    sens = findings["sensitivity"]
    assert [e["unknown"] for e in sens["ranked"]][0] == sens["most_influential"]
    assert {e["unknown"] for e in sens["ranked"]} == {"face width", "bearing stiffness", "mesh damping ratio",
                                                      "relief amount", "rocking stiffness"}
    for e in sens["ranked"]:  # the default value reproduces the default configuration's point
        at_default = e["p2p_force_n"]["2500rpm_2500Nm"][e["values"].index(e["default"])]
        assert at_default == pytest.approx(sens["baseline_p2p_force_n"][0], abs=0.2)
    swings = [max(e["swing_of_default"]) for e in sens["ranked"]]
    assert swings == sorted(swings, reverse=True) and swings[0] > 0.05
    # the rig channels are in the sweep table
    assert {"ate_p2p_m", "ate_order1_m", "deflection_order2_m", "bearing_y1_order1_n"} <= set(speed.columns)
