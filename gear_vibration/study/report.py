"""The study of docs/model.md §6 in one folder: sweeps, read-offs, figures, an index page."""

from __future__ import annotations

import html
import itertools
import json
import time
from pathlib import Path

import numpy as np

from ..analysis.curves import crossings, optimum, peaks, resonance_speeds
from ..analysis.spectrum import mesh_order_amplitudes
from ..model.modal import modal_analysis
from ..model.gear_pair import GearPair
from ..simulation.steady_state import simulate
from ..units import RPM
from .sensitivity import frequencies_against_bearing_stiffness, run_sensitivity
from .sweep import run_sweep, speed_points, torque_points

SWEEP_TORQUE = 2500.0   # N m, speed sweep
SWEEP_SPEED = 2500.0    # r/min, torque sweep
SPEEDS = (1000.0, 2500.0, 5000.0)
TORQUES = (400.0, 1600.0, 5000.0)
SENSITIVITY_POINTS = ((1000.0, 2500.0), (2500.0, 2500.0), (5000.0, 2500.0))  # (r/min, N m)
SENSITIVITY_DESIGN = "long"
BEARING_RANGE = np.geomspace(2e8, 2e10, 25)  # N/m, natural frequencies against bearing stiffness


def _curves(table, x):
    out = {}
    for relief, g in table.groupby("relief", sort=False):
        g = g.sort_values(x)
        out[relief] = (g[x].to_numpy(), g["p2p_force_n"].to_numpy())
    return out


def analyse(cfg, speed_table, torque_table) -> dict:
    """Crossings, optimal torques, resonance peaks against linearized frequencies."""
    reliefs = list(cfg.reliefs)
    findings = {"speed_crossings": [], "torque_crossings": [], "optimal_torque": {}, "resonances": {}, "peaks": {}}
    for table, key, col in ((speed_table, "speed_crossings", "speed_rpm"), (torque_table, "torque_crossings", "torque_nm")):
        curves = _curves(table, col)
        x = next(iter(curves.values()))[0]
        ys = {r: c[1] for r, c in curves.items()}
        gap = 0.02 * float(np.nanmean(table["p2p_force_n"]))  # 2 % of the typical level
        for a, b in itertools.combinations(reliefs, 2):
            for c in crossings(x, ys, a, b, min_gap=gap):
                worse, better = (a, b) if c.rising else (b, a)
                findings[key].append({"at": round(c.x, 1), "worse_beyond": worse, "better_beyond": better})
    # Optimal torque of a design: where its dynamic factor (peak-to-peak over mean mesh force)
    # has an interior minimum: the load the tip relief is matched to.
    for relief, g in torque_table.groupby("relief", sort=False):
        g = g[g["torque_nm"] > 0].sort_values("torque_nm")
        ratio = (g["p2p_force_n"] / g["mean_force_n"]).to_numpy()
        best = optimum(g["torque_nm"].to_numpy(), ratio)
        findings["optimal_torque"][relief] = None if best is None else {
            "torque_nm": round(best[0], 1), "p2p_over_mean": round(best[1], 4),
            "p2p_force_n": round(float(np.interp(best[0], g["torque_nm"], g["p2p_force_n"])), 1)}
    for relief in reliefs:
        pair = GearPair.from_config(cfg, relief)
        modes = modal_analysis(pair, torque=SWEEP_TORQUE)  # at the design's loaded mean stiffness
        k = modes.mesh_stiffness
        findings.setdefault("modes", {})[relief] = [
            {"frequency_hz": round(float(f), 1), "damping_ratio": round(float(z), 4), "name": name,
             "mesh_strain": round(float(m), 3), "torsional_kinetic": round(float(t), 3)}
            for f, z, name, m, t in zip(modes.frequencies, modes.damping_ratios, modes.labels, modes.mesh_fraction,
                                        modes.torsional_fraction)]
        # the modes a mesh excitation drives: those with a share of their strain energy in the mesh
        driven = [float(f) for f, m in zip(modes.frequencies, modes.mesh_fraction) if m > 0.05]
        res = resonance_speeds(driven, pair.geometry.z1, orders=(1, 2, 3), max_speed=float(speed_table["speed_rpm"].max()))
        findings["resonances"][relief] = {"mesh_stiffness_n_per_m": k, "frequencies_hz": driven,
                                          "speeds": [{"speed_rpm": round(n, 1), "order": o, "frequency_hz": round(f, 1)}
                                                     for n, o, f in res]}
        x, y = _curves(speed_table, "speed_rpm")[relief]
        findings["peaks"][relief] = [
            {"speed_rpm": px, "p2p_force_n": round(py, 1),
             "nearest_resonance": min(res, key=lambda r: abs(r[0] - px))[:2] if res else None}
            for px, py in peaks(x, y, prominence=0.05)
        ]
    return findings


def _operating_points(cfg, out: Path) -> dict:
    """Time histories and spectra at the study's chosen points, every design."""
    from . import plots

    figures = {}
    points = [(n, SWEEP_TORQUE) for n in SPEEDS] + [(SWEEP_SPEED, t) for t in TORQUES]
    for speed, torque in points:
        results = {r: simulate(GearPair.from_config(cfg, r), speed * RPM, torque) for r in cfg.reliefs}
        tag = f"{speed:.0f}rpm_{torque:.0f}Nm"
        figures[f"time_{tag}"] = plots.plot_time_histories(results, out / f"time_{tag}.png")
        spectra = {r: mesh_order_amplitudes(res.force, res.time[1] - res.time[0], res.mesh_frequency, 10)
                   for r, res in results.items()}
        figures[f"spectrum_{tag}"] = plots.plot_spectra(
            spectra, out / f"spectrum_{tag}.png", f"Mesh force spectrum, {speed:.0f} r/min, {torque:.0f} N m")
        with open(out / f"spectrum_{tag}.csv", "w") as f:
            f.write("order," + ",".join(f"{r}_amplitude_n" for r in spectra) + "\n")
            for k in range(10):
                f.write(f"{k + 1}," + ",".join(f"{spectra[r][k]:.3f}" for r in spectra) + "\n")
    return figures


def run_report(cfg, out: Path, *, speed_step: float = 50.0, torque_step: float = 100.0, scheduler=None,
               workers=None, progress: bool = True, sensitivity_points=SENSITIVITY_POINTS, cluster=None) -> dict:
    """Run the whole study into ``out``; return the findings (also in findings.json).

    ``sensitivity_points``: the (r/min, N m) operating points of the sensitivity study.
    ``cluster``: where (gear_vibration.cluster); default: local workers (``scheduler``, ``workers``).
    """
    from . import plots

    t0 = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    reliefs = list(cfg.reliefs)
    speed_table = run_sweep(cfg, speed_points(reliefs, 0.0, 5000.0, speed_step, SWEEP_TORQUE), scheduler=scheduler,
                            cache_dir=out / "cache", workers=workers, progress=progress, cluster=cluster)
    torque_table = run_sweep(cfg, torque_points(reliefs, 0.0, 5000.0, torque_step, SWEEP_SPEED), scheduler=scheduler,
                             cache_dir=out / "cache", workers=workers, progress=progress, cluster=cluster)
    speed_table.to_csv(out / "speed_sweep.csv", index=False)
    torque_table.to_csv(out / "torque_sweep.csv", index=False)
    findings = analyse(cfg, speed_table, torque_table)

    marks = [(c["at"], f"{c['worse_beyond']} > {c['better_beyond']}") for c in findings["speed_crossings"]]
    figures = {
        "speed_sweep": plots.plot_sweep(speed_table, "speed_rpm", out / "speed_sweep.png",
                                        f"Peak-to-peak mesh force over speed at {SWEEP_TORQUE:.0f} N m",
                                        "gear 1 speed (r/min)", marks),
        "torque_sweep": plots.plot_sweep(torque_table, "torque_nm", out / "torque_sweep.png",
                                         f"Peak-to-peak mesh force over torque at {SWEEP_SPEED:.0f} r/min",
                                         "input torque (N m)",
                                         [(v["torque_nm"], f"optimum {k}") for k, v in findings["optimal_torque"].items() if v]),
        "resonance_map": plots.plot_resonance_map(speed_table, findings["resonances"][reliefs[0]]["frequencies_hz"],
                                                  cfg.gear_pair.teeth[0], out / "resonance_map.png"),
        "stiffness": plots.plot_stiffness(GearPair.from_config(cfg, reliefs[0]), out / "stiffness.png"),
    }
    figures.update(_operating_points(cfg, out))
    design = SENSITIVITY_DESIGN if SENSITIVITY_DESIGN in cfg.reliefs else reliefs[-1]
    sens = run_sensitivity(cfg, sensitivity_points, design, scheduler=scheduler, cache_dir=out / "cache",
                           workers=workers, progress=progress, cluster=cluster)
    freq = frequencies_against_bearing_stiffness(cfg, design, SWEEP_TORQUE, BEARING_RANGE)
    figures["sensitivity_tornado"] = plots.plot_tornado(sens, out / "sensitivity_tornado.png")
    figures["frequencies_vs_bearing_stiffness"] = plots.plot_frequencies_vs_bearing_stiffness(
        freq, out / "frequencies_vs_bearing_stiffness.png")
    findings["sensitivity"] = _sensitivity_findings(sens, freq)
    findings["unsettled_points"] = {
        "speed_sweep": speed_table.loc[~speed_table["steady"].astype(bool), ["relief", "speed_rpm"]].values.tolist(),
        "torque_sweep": torque_table.loc[~torque_table["steady"].astype(bool), ["relief", "torque_nm"]].values.tolist(),
    }
    findings["elapsed_s"] = round(time.perf_counter() - t0, 1)
    (out / "findings.json").write_text(json.dumps(findings, indent=2, default=float))
    _index(out, figures, findings, speed_table, torque_table)
    return findings


def _sensitivity_findings(sens: dict, freq: dict) -> dict:
    """What a user reads off the sensitivity study: which unknown moves the force most."""
    ranked = [{"unknown": e["name"], "values": e["labels"], "default": e["default"],
               "p2p_force_n": {f"{n:.0f}rpm_{t:.0f}Nm": [round(v, 1) for v in e["p2p_n"][j]]
                               for j, (n, t) in enumerate(sens["points"])},
               "swing_of_default": [round(s, 3) for s in e["swing"]]} for e in sens["unknowns"]]
    kb = freq["bearing_stiffness_n_per_m"]
    return {
        "design": sens["design"],
        "baseline_p2p_force_n": [round(b, 1) for b in sens["baseline_p2p_n"]],
        "ranked": ranked,
        "most_influential": sens["most_influential"],
        "summary": f"{sens['most_influential']} moves the peak-to-peak mesh force most: by up to "
                   f"{max(sens['unknowns'][0]['swing']) * 100:.0f} % of its default value over its range",
        "mesh_mode_hz_vs_bearing_stiffness": {f"{k:.3g}": round(f, 1) for k, f in zip(kb, freq["mesh_mode_hz"])},
        "torsional_mesh_hz": round(freq["torsional_mesh_hz"], 1),
    }


def _index(out: Path, figures: dict, findings: dict, speed_table, torque_table) -> None:
    def table_html(df):
        return df.to_html(index=False, float_format=lambda v: f"{v:.4g}", border=0, classes="t")

    parts = ["<!doctype html><html><head><meta charset='utf-8'><title>gear_vibration study</title>",
             "<style>body{font-family:sans-serif;max-width:1100px;margin:auto}img{max-width:100%}"
             ".t{border-collapse:collapse;font-size:11px}.t td,.t th{padding:2px 6px;border-bottom:1px solid #ddd}"
             "</style></head><body><h1>Gear pair study (docs/model.md §6)</h1>",
             "<h2>Findings</h2><pre>" + html.escape(json.dumps({k: v for k, v in findings.items()
                                                             if k != "unsettled_points"}, indent=1)) + "</pre>",
             "<p>Points that did not settle (summarised over their last four windows): "
             + html.escape(json.dumps(findings["unsettled_points"])) + "</p>",
             "<p>Tables: <a href='speed_sweep.csv'>speed_sweep.csv</a>, <a href='torque_sweep.csv'>torque_sweep.csv</a>,"
             " <a href='findings.json'>findings.json</a></p>"]
    for name, path in figures.items():
        parts.append(f"<h2>{html.escape(name.replace('_', ' '))}</h2><img src='{Path(path).name}'>")
        csv = Path(path).with_suffix(".csv")
        if csv.exists():
            parts.append(f"<p><a href='{csv.name}'>{csv.name}</a></p>")
    parts.append("<h2>Speed sweep</h2>" + table_html(speed_table))
    parts.append("<h2>Torque sweep</h2>" + table_html(torque_table))
    parts.append("</body></html>")
    (out / "index.html").write_text("\n".join(parts))
