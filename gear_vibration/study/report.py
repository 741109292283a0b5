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
from ..io.paths import staged_files
from ..model.modal import modal_analysis
from ..model.gear_pair import GearPair
from ..simulation.steady_state import simulate_many
from ..units import RPM
from .sensitivity import frequencies_against_bearing_stiffness, sensitivity_of, sensitivity_tasks
from .sweep import run_tasks, speed_points, torque_points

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
    """Time histories and spectra at the study's chosen points, every design (in the lanes, all at once)."""
    from . import plots

    figures = {}
    points = [(n, SWEEP_TORQUE) for n in SPEEDS] + [(SWEEP_SPEED, t) for t in TORQUES]
    pairs = {r: GearPair.from_config(cfg, r) for r in cfg.reliefs}
    runs = iter(simulate_many([(pairs[r], speed * RPM, torque) for speed, torque in points for r in pairs]))
    for speed, torque in points:
        results = {r: next(runs) for r in pairs}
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


def _run_points(parts: list[list], **where) -> list:
    """The tables of the study's parts (lists of (configuration, point) tasks), run together on
    one cluster (:func:`.sweep.run_tasks`): one start-up instead of one a part, and the cheap
    points of one part fill the workers while the slowest points of another run."""
    tasks = [task for part in parts for task in part]
    table = run_tasks(tasks, desc="study", **where)
    tables, at = [], 0
    for part in parts:
        tables.append(table.iloc[at:at + len(part)].reset_index(drop=True))
        at += len(part)
    return tables


def run_report(cfg, out: Path, *, speed_step: float = 50.0, torque_step: float = 100.0, scheduler=None,
               workers=None, progress: bool = True, sensitivity_points=SENSITIVITY_POINTS, cluster=None) -> dict:
    """Run the whole study into ``out``; return the findings (also in findings.json).

    ``sensitivity_points``: the (r/min, N m) operating points of the sensitivity study.
    ``cluster``: where (gear_vibration.cluster); default: local workers (``scheduler``, ``workers``).
    """
    t0 = time.perf_counter()
    folder = Path(out)
    folder.mkdir(parents=True, exist_ok=True)
    reliefs = list(cfg.reliefs)
    design = SENSITIVITY_DESIGN if SENSITIVITY_DESIGN in cfg.reliefs else reliefs[-1]
    speed_table, torque_table, sensitivity_table = _run_points(
        [[(cfg, p) for p in speed_points(reliefs, 0.0, 5000.0, speed_step, SWEEP_TORQUE)],
         [(cfg, p) for p in torque_points(reliefs, 0.0, 5000.0, torque_step, SWEEP_SPEED)],
         sensitivity_tasks(cfg, sensitivity_points, design)],
        scheduler=scheduler, cache_dir=folder / "cache", workers=workers, progress=progress, cluster=cluster)
    # the pages and tables are moved in whole when all are written: a report stopped half-way
    # leaves the last one's files as they were, not some of them half written
    with staged_files(folder) as out:
        return _write_report(cfg, out, t0, speed_table, torque_table, sensitivity_table, sensitivity_points, design)


def _write_report(cfg, out: Path, t0: float, speed_table, torque_table, sensitivity_table, sensitivity_points,
                  design: str) -> dict:
    """The report's files into ``out`` from its tables; returns the findings."""
    from . import plots

    reliefs = list(cfg.reliefs)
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
    sens = sensitivity_of(cfg, sensitivity_points, design, sensitivity_table)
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


# -- the index page -------------------------------------------------------------------------
# Findings as tables in words and units, rounded as a reader reads them (findings.json keeps
# the numbers for programs); each figure under a heading in words with a text alternative; the
# page fits 1600 px: a figure beside the tables that read it, wide tables in a box that scrolls,
# the sweeps whole in their CSV files.

PAGE_STYLE = """
body{font-family:system-ui,sans-serif;margin:0 auto;padding:0 24px 40px;max-width:1552px;color:#222;line-height:1.4}
h1{font-size:26px;margin:18px 0 4px}h2{font-size:21px;margin:30px 0 8px;border-bottom:2px solid #ddd}
h3{font-size:15px;margin:14px 0 4px}p{margin:4px 0 8px;max-width:1100px}
.row{display:flex;flex-wrap:wrap;gap:20px;align-items:flex-start}
figure{margin:0;flex:0 1 1080px;min-width:0}figure img{max-width:100%;height:auto;display:block}
figcaption{font-size:13px;color:#555}
.aside{flex:1 1 380px;min-width:0}
.grid{display:grid;grid-template-columns:repeat(2,minmax(0,1fr));gap:16px 20px}
.scroll{display:inline-block;overflow:auto;max-width:100%;max-height:420px;border:1px solid #ddd;vertical-align:top}
.scroll table.t{margin:0}
.scroll thead th{position:sticky;top:0;background:#f4f4f4}
table.t{border-collapse:collapse;font-size:13px;margin:2px 0 10px}
.t th,.t td{padding:3px 8px;border-bottom:1px solid #e3e3e3;text-align:left;vertical-align:top}
.t th{background:#f4f4f4;font-weight:600}.t td:first-child{white-space:nowrap}
.t td.n{text-align:right;font-variant-numeric:tabular-nums}
.note{font-size:13px;color:#555}
"""


def _fmt(value, decimals: int = 0) -> str:
    """A number as a reader reads it: ``decimals`` after the point; blank for a missing one."""
    if value is None or (isinstance(value, float) and not np.isfinite(value)):
        return ""
    if round(value, decimals) == 0:
        value = 0.0  # not "-0"
    return f"{value:,.{decimals}f}".replace(",", "\u2009")  # thin space between thousands


class _Num(str):
    """A formatted number: right-aligned in its column."""


def _num(value, decimals: int = 0, signed: bool = False) -> _Num:
    text = _fmt(value, decimals)
    return _Num("+" + text if signed and text and not text.startswith("-") and float(value) != 0.0 else text)


def _table(head: list, rows: list, scroll: bool = False) -> str:
    """An HTML table of ``rows`` (cells: text, or :func:`_num` for numbers) under ``head``."""
    esc = html.escape
    cells = "".join(f"<th>{esc(h)}</th>" for h in head)
    body = "".join("<tr>" + "".join(f"<td class='n'>{esc(c)}</td>" if isinstance(c, _Num) else f"<td>{esc(str(c))}</td>"
                                    for c in row) + "</tr>" for row in rows)
    table = f"<table class='t'><thead><tr>{cells}</tr></thead><tbody>{body}</tbody></table>"
    return f"<div class='scroll'>{table}</div>" if scroll else table


def _unit_text(label: str) -> str:
    """A printed value for a reader: micrometres as µm."""
    return label.replace(" um", " µm").strip()


def _point_tag(speed: float, torque: float) -> str:
    return f"{speed:.0f} r/min, {torque:.0f} N m"


FIGURES = {  # name -> (heading, text alternative); {point}: the operating point
    "speed_sweep": ("Peak-to-peak mesh force over speed",
                    f"Line chart: peak-to-peak mesh force in kN against gear 1 speed from 0 to 5000 r/min at "
                    f"{SWEEP_TORQUE:.0f} N m, one line per relief design; dotted vertical lines mark where two "
                    "designs' curves cross; hollow markers are points that did not settle."),
    "torque_sweep": ("Peak-to-peak mesh force over torque",
                     f"Line chart: peak-to-peak mesh force in kN against input torque from 0 to 5000 N m at "
                     f"{SWEEP_SPEED:.0f} r/min, one line per relief design; dotted vertical lines mark each "
                     "design's optimal torque."),
    "resonance_map": ("Resonance map",
                      "Campbell diagram: frequency in Hz against gear 1 speed; solid lines are mesh orders 1 to 5, "
                      "dashed horizontal lines the linearized natural frequencies; marker size is the order's "
                      "mesh force amplitude in the speed sweep."),
    "stiffness": ("Tooth pair and mesh stiffness",
                  "Two line charts: the single tooth pair stiffness in N/µm along the path of contact, and the "
                  "effective mesh stiffness in N/µm over two mesh periods for each relief design."),
    "sensitivity_tornado": ("Sensitivity to the open quantities",
                            "Tornado chart: for each open quantity and operating point, the change of the "
                            "peak-to-peak mesh force in per cent at the low end (blue) and at the high end (red) of "
                            "the quantity's range, and a grey line from the lowest to the highest value over the "
                            "range."),
    "frequencies_vs_bearing_stiffness": ("Natural frequencies against bearing stiffness",
                                         "Scatter chart: linearized natural frequencies in Hz against the bearing "
                                         "stiffness in GN/m on a log scale, coloured by the mode's share of strain "
                                         "energy in the mesh; circled: the mesh mode; dotted: the pure torsional "
                                         "mesh frequency."),
    "time": ("Time histories at {point}",
             "Three line charts over four mesh periods at {point}: mesh force in kN, dynamic transmission error in "
             "µm and mesh stiffness in N/µm, one line per relief design."),
    "spectrum": ("Mesh force spectrum at {point}",
                 "Bar chart: mesh force amplitude in kN of mesh orders 1 to 10 at {point}, one bar per relief "
                 "design."),
}


def _figure(figures: dict, name: str, point: str = "") -> str:
    path = figures.get(name)
    if path is None:
        return ""
    kind = name.split("_")[0] if name.split("_")[0] in ("time", "spectrum") else name
    heading, alt = (text.format(point=point) for text in FIGURES[kind])
    csv = Path(path).with_suffix(".csv")
    link = f" Data: <a href='{csv.name}'>{csv.name}</a>." if csv.exists() else ""
    return (f"<figure><img src='{html.escape(Path(path).name)}' alt='{html.escape(alt, quote=True)}' "
            f"loading='lazy'><figcaption>{html.escape(heading)}.{link}</figcaption></figure>")


def _crossings_table(crossings: list, quantity: str, unit: str) -> str:
    if not crossings:
        return "<p class='note'>No design's curve crosses another's.</p>"
    return _table([f"{quantity} ({unit})", "higher force above it", "lower force above it"],
                  [[_num(c["at"]), c["worse_beyond"], c["better_beyond"]]
                   for c in sorted(crossings, key=lambda c: c["at"])])


def _speed_section(figures: dict, findings: dict) -> str:
    peaks = [[relief, _num(p["speed_rpm"]), _num(p["p2p_force_n"] / 1e3, 1),
              _num(p["nearest_resonance"][0]) if p["nearest_resonance"] else "",
              _num(p["nearest_resonance"][1]) if p["nearest_resonance"] else ""]
             for relief, ps in findings["peaks"].items() for p in ps]
    aside = ("<h3>Critical speeds</h3><p class='note'>Where one design's peak-to-peak mesh force crosses "
             "another's.</p>" + _crossings_table(findings["speed_crossings"], "speed", "r/min")
             + "<h3>Resonance peaks</h3>"
             + (_table(["design", "speed (r/min)", "peak-to-peak force (kN)", "nearest resonance (r/min)",
                        "its mesh order"], peaks, scroll=len(peaks) > 12) if peaks
                else "<p class='note'>No peak in the speed sweep.</p>"))
    return (f"<h2>Speed sweep at {SWEEP_TORQUE:.0f} N m</h2><div class='row'>{_figure(figures, 'speed_sweep')}"
            f"<div class='aside'>{aside}</div></div>")


def _torque_section(figures: dict, findings: dict) -> str:
    rows = []
    for relief, best in findings["optimal_torque"].items():
        if best is None:
            rows.append([relief, "no interior minimum", "", ""])
        else:
            rows.append([relief, _num(best["torque_nm"]), _num(best["p2p_over_mean"], 3),
                         _num(best["p2p_force_n"] / 1e3, 1)])
    aside = ("<h3>Optimal torque</h3><p class='note'>The interior minimum of each design's dynamic factor "
             "(peak-to-peak over mean mesh force).</p>"
             + _table(["design", "torque (N m)", "dynamic factor", "peak-to-peak force (kN)"], rows)
             + "<h3>Critical torques</h3>" + _crossings_table(findings["torque_crossings"], "torque", "N m"))
    return (f"<h2>Torque sweep at {SWEEP_SPEED:.0f} r/min</h2><div class='row'>{_figure(figures, 'torque_sweep')}"
            f"<div class='aside'>{aside}</div></div>")


def _modes_section(figures: dict, findings: dict) -> str:
    reliefs = list(findings["modes"])
    modes = findings["modes"]
    first = modes[reliefs[0]]
    head = ["mode"] + [f"{r}: frequency (Hz)" for r in reliefs] + [
        f"{reliefs[0]}: damping ratio (%)", f"{reliefs[0]}: mesh strain share (%)",
        f"{reliefs[0]}: torsional kinetic share (%)"]
    rows = [[m["name"]] + [_num(modes[r][k]["frequency_hz"]) if k < len(modes[r]) else "" for r in reliefs]
            + [_num(m["damping_ratio"] * 100, 1), _num(m["mesh_strain"] * 100), _num(m["torsional_kinetic"] * 100)]
            for k, m in enumerate(first)]
    stiffness = _table(["design", "mean loaded mesh stiffness (N/µm)"],
                       [[r, _num(findings["resonances"][r]["mesh_stiffness_n_per_m"] / 1e6)] for r in reliefs])
    speeds = [[r, _num(s["speed_rpm"]), _num(s["order"]), _num(s["frequency_hz"])]
              for r in reliefs for s in sorted(findings["resonances"][r]["speeds"], key=lambda s: s["speed_rpm"])]
    aside = (f"<h3>Resonance speeds</h3><p class='note'>Where mesh order k meets a mode with more than 5 % of its "
             f"strain energy in the mesh: k z1 n / 60 = f.</p>"
             + _table(["design", "speed (r/min)", "mesh order", "mode (Hz)"], speeds, scroll=len(speeds) > 12)
             + "<h3>Mesh stiffness</h3>" + stiffness)
    return (f"<h2>Natural frequencies and resonances</h2><p>Linearized at the mean loaded mesh stiffness at "
            f"{SWEEP_TORQUE:.0f} N m.</p><div class='row'>{_figure(figures, 'resonance_map')}"
            f"<div class='aside'>{aside}</div></div>"
            f"<h3>Modes of each design</h3>{_table(head, rows, scroll=True)}")


def _sensitivity_section(figures: dict, findings: dict) -> str:
    sens = findings["sensitivity"]
    tags = list(sens["ranked"][0]["p2p_force_n"]) if sens["ranked"] else []
    points = [t.replace("rpm_", " r/min, ").replace("Nm", " N m") for t in tags]
    head = ["open quantity", "range (low .. high)", "default"]
    for p in points:
        head += [f"{p}: low end (%)", f"{p}: high end (%)"]
    head.append("largest swing (% of the default's force)")
    rows = []
    for e in sens["ranked"]:
        row = [e["unknown"], f"{_unit_text(e['values'][0])} .. {_unit_text(e['values'][-1])}", _unit_text(e["default"])]
        for tag, base in zip(tags, sens["baseline_p2p_force_n"]):
            values = e["p2p_force_n"][tag]
            row += [_num((values[0] / base - 1) * 100, signed=True), _num((values[-1] / base - 1) * 100, signed=True)]
        row.append(_num(max(e["swing_of_default"]) * 100))
        rows.append(row)
    baseline = _table(["operating point", "peak-to-peak force, default configuration (kN)"],
                      [[p, _num(b / 1e3, 1)] for p, b in zip(points, sens["baseline_p2p_force_n"])])
    bearing = sens["mesh_mode_hz_vs_bearing_stiffness"]
    bearing_rows = [[_num(float(k) / 1e9, 2), _num(hz)] for k, hz in bearing.items()]
    return (f"<h2>Sensitivity to the open quantities (relief {html.escape(sens['design'])})</h2>"
            f"<p>{html.escape(sens['summary'][:1].upper() + sens['summary'][1:])}.</p>"
            f"<div class='row'>{_figure(figures, 'sensitivity_tornado')}<div class='aside'>"
            f"<h3>Default configuration</h3>{baseline}</div></div>"
            f"<h3>Change of the peak-to-peak mesh force from the default, at the ends of each range</h3>"
            f"{_table(head, rows, scroll=True)}"
            f"<div class='row'>{_figure(figures, 'frequencies_vs_bearing_stiffness')}<div class='aside'>"
            f"<h3>Mesh mode against bearing stiffness</h3><p class='note'>Pure torsional mesh frequency: "
            f"{_fmt(sens['torsional_mesh_hz'])} Hz. Also as <a href='mesh_mode_vs_bearing_stiffness.csv'>CSV</a>."
            f"</p>{_table(['bearing stiffness (GN/m)', 'mesh mode (Hz)'], bearing_rows, scroll=True)}</div></div>")


def _operating_points_section(figures: dict) -> str:
    cells = []
    for name in figures:
        if name.startswith("time_"):
            tag = name.removeprefix("time_")
            speed, torque = tag.removesuffix("Nm").split("rpm_")
            point = _point_tag(float(speed), float(torque))
            cells.append(_figure(figures, name, point) + _figure(figures, f"spectrum_{tag}", point))
    return ("<h2>Operating points</h2><p>Steady state of every design: time histories over four mesh periods "
            "and the mesh force spectrum.</p><div class='grid'>" + "".join(cells) + "</div>")


SWEEP_COLUMNS = [  # (column, heading, scale to the unit shown, decimals)
    ("relief", "design", None, 0), ("speed_rpm", "speed (r/min)", 1.0, 0), ("torque_nm", "torque (N m)", 1.0, 0),
    ("mean_force_n", "mean mesh force (kN)", 1e-3, 2), ("p2p_force_n", "peak-to-peak mesh force (kN)", 1e-3, 2),
    ("dte_rms_m", "DTE rms (µm)", 1e6, 2), ("ate_p2p_m", "transmission error, peak-to-peak (µm)", 1e6, 2),
    ("separation_fraction", "tooth separation (% of time)", 100.0, 1),
    ("back_contact_fraction", "back-flank contact (% of time)", 100.0, 1),
    *[(f"order{k}_n", f"mesh order {k} (kN)", 1e-3, 2) for k in range(1, 6)],
    ("steady", "settled", None, 0),
]


def _sweep_table(table, csv_name: str) -> str:
    columns = [c for c in SWEEP_COLUMNS if c[0] in table.columns]
    rows = []
    for rec in table.to_dict("records"):
        row = []
        for col, _, scale, decimals in columns:
            value = rec[col]
            if col == "steady":
                row.append("yes" if bool(value) else "no")
            elif scale is None:
                row.append(str(value))
            else:
                row.append(_num(float(value) * scale, decimals))
        rows.append(row)
    return (f"<p class='note'>The main columns; every column (rig channels, bearing forces, orders) in "
            f"<a href='{csv_name}'>{csv_name}</a> (SI units).</p>" + _table([c[1] for c in columns], rows, scroll=True))


def _unsettled(findings: dict) -> str:
    rows = [[relief, _num(x), "speed sweep" if key == "speed_sweep" else "torque sweep"]
            for key, points in findings["unsettled_points"].items() for relief, x in points]
    if not rows:
        return "<p>Every point of the sweeps settled.</p>"
    return ("<p>Points that did not settle (summarised over their last four windows):</p>"
            + _table(["design", "speed (r/min) or torque (N m)", "sweep"], rows, scroll=len(rows) > 10))


def render_index(figures: dict, findings: dict, speed_table, torque_table) -> str:
    """The study's index page (HTML): the ``figures`` (name -> PNG path, beside the page), the
    ``findings`` (as in findings.json) and the sweep tables (written beside it as CSV)."""
    reliefs = ", ".join(findings["modes"])
    parts = ["<!doctype html><html lang='en'><head><meta charset='utf-8'>",
             "<meta name='viewport' content='width=device-width, initial-scale=1'>",
             f"<title>Gear pair study</title><style>{PAGE_STYLE}</style></head><body>",
             "<h1>Gear pair study</h1>",
             f"<p>The study of docs/model.md §6 for the relief designs {html.escape(reliefs)}: speed and torque "
             f"sweeps, modes and resonances, operating points, sensitivity to the open quantities. "
             f"{_fmt(findings.get('elapsed_s', 0.0), 0)} s to compute. Data: "
             "<a href='findings.json'>findings.json</a>, <a href='speed_sweep.csv'>speed_sweep.csv</a>, "
             "<a href='torque_sweep.csv'>torque_sweep.csv</a>.</p>",
             _speed_section(figures, findings), _torque_section(figures, findings),
             _modes_section(figures, findings), _sensitivity_section(figures, findings),
             _operating_points_section(figures),
             f"<h2>Tooth pair and mesh stiffness</h2><div class='row'>{_figure(figures, 'stiffness')}</div>",
             "<h2>Sweep tables</h2>", _unsettled(findings),
             f"<h3>Speed sweep at {SWEEP_TORQUE:.0f} N m</h3>", _sweep_table(speed_table, "speed_sweep.csv"),
             f"<h3>Torque sweep at {SWEEP_SPEED:.0f} r/min</h3>", _sweep_table(torque_table, "torque_sweep.csv"),
             "</body></html>"]
    return "\n".join(parts)


def _index(out: Path, figures: dict, findings: dict, speed_table, torque_table) -> None:
    """index.html, and the mesh mode against the bearing stiffness as a CSV file it links to."""
    bearing = findings["sensitivity"]["mesh_mode_hz_vs_bearing_stiffness"]
    with open(out / "mesh_mode_vs_bearing_stiffness.csv", "w") as f:
        f.write("bearing_stiffness_n_per_m,mesh_mode_hz\n")
        f.writelines(f"{float(k):.6g},{hz}\n" for k, hz in bearing.items())
    (out / "index.html").write_text(render_index(figures, findings, speed_table, torque_table))
