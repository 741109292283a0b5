"""Figures (matplotlib, Agg): PNG files with labelled axes in engineering units."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def _save(fig, path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_stiffness(pair, path, load: float | None = None) -> Path:
    """Single pair stiffness along the path and mesh stiffness over two mesh periods, per relief.

    ``load`` (N) loads the relief (load sharing); default: the force of 2500 N m input.
    """
    from .model import GearPair

    geo = pair.geometry
    load = load if load is not None else 2500.0 / geo.rb1
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(8, 7))
    rolls = pair.table.rolls
    inside = (rolls >= geo.roll_start) & (rolls <= geo.roll_end)
    pos = (rolls[inside] - geo.roll_start) * geo.rb1 * 1e3
    ax1.plot(pos, pair.table.values[inside] / 1e6, color="k")
    ax1.set_xlabel("position along the path of contact from its start (mm)")
    ax1.set_ylabel("single pair stiffness (N/um)")
    ax1.set_title(f"Tooth pair stiffness, potential energy method (z = {geo.z1}/{geo.z2}, m = {geo.module * 1e3:g} mm)")
    ax1.grid(alpha=0.3)
    for name in pair.config.reliefs:
        design = GearPair.from_config(pair.config, name)
        angles, k = design.mesh_stiffness_curve(samples=1200, periods=2.0, load=load)
        ax2.plot(angles / geo.angular_pitch1, k / 1e6, label=f"relief {name}")
    ax2.set_xlabel("gear 1 rotation (mesh periods)")
    ax2.set_ylabel("mesh stiffness (N/um)")
    ax2.set_title(f"Effective mesh stiffness at {load / 1e3:.1f} kN (load sharing)")
    ax2.legend()
    ax2.grid(alpha=0.3)
    return _save(fig, path)
