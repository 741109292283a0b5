"""How much the quantities the study leaves open move its results (docs/model.md §7, "Sensitivity").

For each unknown (face width, bearing stiffness, mesh damping ratio, relief amount, rocking
stiffness) the peak-to-peak mesh force of one relief design is computed at three operating
points over a range of the unknown, the others at their defaults: :func:`sensitivity_tasks`
gives the points, the report runs them on Dask with its sweeps and the sweeps' cache
(:func:`.sweep.run_tasks`), and :func:`sensitivity_of` reads the study from their rows. The
natural frequencies against the bearing stiffness come from the modal analysis at the loaded
mean mesh stiffness.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..model.gear_pair import GearPair, with_changes
from ..model.modal import modal_analysis
from .sweep import Point


@dataclass(frozen=True)
class Unknown:
    """An open quantity: its configuration path(s), the values tried (SI), how to print them."""

    name: str
    paths: tuple            # configuration fields set to the value (pairs get it twice)
    values: tuple           # SI
    unit: str               # printed unit
    scale: float            # SI value * scale = printed value
    pair: bool = False      # the field is a [gear 1, gear 2] pair

    def changes(self, value: float) -> dict:
        return {p: (value, value) if self.pair else value for p in self.paths}

    def label(self, value: float) -> str:
        return f"{value * self.scale:g} {self.unit}"


def unknowns(cfg, design: str) -> list[Unknown]:
    """The five unknowns of docs/model.md §7 over ranges a user might calibrate to (defaults inside)."""
    return [
        Unknown("face width", ("gear_pair.face_width",), (0.018, 0.024, 0.030, 0.036), "mm", 1e3),
        Unknown("bearing stiffness", ("supports.bearing_stiffness",), (5e8, 1e9, 3e9, 1e10), "GN/m", 1e-9, pair=True),
        Unknown("mesh damping ratio", ("mesh.zeta_m" if cfg.mesh.damping_form == "constant" else "mesh.xi",),
                (0.03, 0.05, 0.07, 0.10), "", 1.0),
        Unknown("relief amount", (f"reliefs.{design}.amount",), (10e-6, 20e-6, 40e-6, 80e-6), "um", 1e6),
        Unknown("rocking stiffness", ("supports.rocking_stiffness",), (3e6, 1e7, 3e7, 1e8), "MN m/rad", 1e-6,
                pair=True),
    ]


def sensitivity_tasks(cfg, operating_points, design: str) -> list:
    """The (configuration, point) tasks of the study: ``design`` at each (speed r/min, torque
    N m) operating point with ``cfg``, then with every value of every unknown (in the order of
    :func:`unknowns`, its values, the points)."""
    points = [Point(design, float(n), float(t)) for n, t in operating_points]
    tasks = [(cfg, p) for p in points]
    for u in unknowns(cfg, design):
        for v in u.values:
            changed = with_changes(cfg, u.changes(v))
            tasks += [(changed, p) for p in points]
    return tasks


def sensitivity_of(cfg, operating_points, design: str, table) -> dict:
    """The study from ``table``, the rows (:data:`.sweep.COLUMNS`) of :func:`sensitivity_tasks`
    in their order. Returns {"design", "points", "baseline_p2p_n": [per point], "unknowns":
    [{"name", "unit", "values", "labels", "default", "p2p_n": [[per value] per point], "swing":
    [per point: (max - min) / baseline]}], "most_influential"}, the unknowns by their swing."""
    n = len(operating_points)
    p2p = table["p2p_force_n"].to_numpy()
    out = {"design": design, "points": [list(op) for op in operating_points],
           "baseline_p2p_n": [float(b) for b in p2p[:n]], "unknowns": []}
    at = n
    for u in unknowns(cfg, design):
        by_value = p2p[at:at + n * len(u.values)].reshape(len(u.values), n)
        at += n * len(u.values)
        grid = [[float(by_value[k, j]) for k in range(len(u.values))] for j in range(n)]
        swing = [float((max(g) - min(g)) / b) for g, b in zip(grid, out["baseline_p2p_n"])]
        out["unknowns"].append({"name": u.name, "unit": u.unit, "values": list(u.values),
                                "labels": [u.label(v) for v in u.values], "default": u.label(_default(cfg, u)),
                                "p2p_n": grid, "swing": swing})
    out["unknowns"].sort(key=lambda e: -max(e["swing"]))
    out["most_influential"] = out["unknowns"][0]["name"]
    return out


def _default(cfg, u: Unknown) -> float:
    node = cfg.model_dump()
    for part in u.paths[0].split("."):
        node = node[part]
    return float(node[0] if u.pair else node)


def frequencies_against_bearing_stiffness(cfg, design: str, torque: float, stiffnesses) -> dict:
    """Linearized natural frequencies (Hz), mesh strain shares and names of ``design`` at its
    loaded mean mesh stiffness under ``torque`` (N m), for each bearing stiffness (N/m, both
    gears). Also the pure torsional mesh frequency sqrt(kbar/m_e)/2pi (Hz)."""
    rows = []
    for kb in stiffnesses:
        pair = GearPair.from_config(with_changes(cfg, {"supports.bearing_stiffness": (float(kb), float(kb))}), design)
        m = modal_analysis(pair, torque=torque)
        rows.append(m)
    k_bar = rows[0].mesh_stiffness
    m_e = GearPair.from_config(cfg, design).mesh_equivalent_mass
    return {
        "bearing_stiffness_n_per_m": [float(k) for k in stiffnesses],
        "frequencies_hz": np.array([m.frequencies for m in rows]),
        "mesh_fraction": np.array([m.mesh_fraction for m in rows]),
        "mesh_mode_hz": [float(m.frequencies[m.mesh_mode]) for m in rows],
        "torsional_mesh_hz": float(np.sqrt(k_bar / m_e) / (2 * np.pi)),
        "mesh_stiffness_n_per_m": float(k_bar),
    }
