"""Linearized modal analysis of the 10-DOF gear pair at mean mesh stiffness."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg

from ..core import layout as lay

DOF_NAMES = ("x1", "y1", "thx1", "thy1", "thz1", "x2", "y2", "thx2", "thy2", "thz2")
_TORSION = (lay.TZ1, lay.TZ2)


@dataclass(frozen=True)
class ModalResult:
    """Undamped natural frequencies (Hz, ascending, rigid-body mode removed) and mode shapes.

    ``shapes[:, i]`` is mass-normalised; ``torsional_fraction[i]`` is the share of the
    mode's kinetic energy in thz1 and thz2; ``mesh_fraction[i]`` the share of its strain
    energy in the mesh spring. ``eigenvalues`` (1/s) are those of the damped, gyroscopic
    first-order system at gear 1 speed ``speed`` (rad/s).
    """

    frequencies: np.ndarray
    shapes: np.ndarray
    torsional_fraction: np.ndarray
    mesh_fraction: np.ndarray
    eigenvalues: np.ndarray
    mesh_stiffness: float
    speed: float

    def lowest_torsional(self, threshold: float = 0.5) -> float:
        """Lowest frequency (Hz) of a mode whose kinetic energy is mostly torsional."""
        idx = np.flatnonzero(self.torsional_fraction > threshold)
        return float(self.frequencies[idx[0]]) if idx.size else float("nan")

    def table(self) -> str:
        lines = ["mode  f (Hz)    torsional  mesh-energy  dominant dof"]
        for i, f in enumerate(self.frequencies):
            dom = DOF_NAMES[int(np.argmax(np.abs(self.shapes[:, i])))]
            lines.append(f"{i + 1:4d}  {f:8.1f}  {self.torsional_fraction[i]:9.2f}  {self.mesh_fraction[i]:11.2f}  {dom}")
        return "\n".join(lines)


def modal_analysis(pair, speed: float = 0.0, mesh_stiffness: float | None = None) -> ModalResult:
    """Natural frequencies and modes of ``pair`` linearized at ``mesh_stiffness`` (N/m)."""
    M, C, G, K = pair.linear_matrices(speed, mesh_stiffness)
    k_m = pair.mean_mesh_stiffness() if mesh_stiffness is None else mesh_stiffness
    w2, shapes = scipy.linalg.eigh(K, M)
    order = np.argsort(w2)
    w2, shapes = w2[order], shapes[:, order]
    # The torsional rigid-body mode (no torsional support) has w = 0: drop it.
    scale = max(abs(w2).max(), 1.0)
    keep = w2 > 1e-9 * scale
    w2, shapes = w2[keep], shapes[:, keep]
    kinetic = shapes**2 * np.diag(M)[:, None]
    torsional = kinetic[list(_TORSION)].sum(axis=0) / kinetic.sum(axis=0)
    g = pair.mesh_gradient()
    mesh_energy = k_m * (g @ shapes) ** 2 / w2
    n = lay.NQ
    A = np.zeros((2 * n, 2 * n))
    Minv = np.linalg.inv(M)
    A[:n, n:] = np.eye(n)
    A[n:, :n] = -Minv @ K
    A[n:, n:] = -Minv @ (C + G)
    return ModalResult(
        frequencies=np.sqrt(w2) / (2 * np.pi),
        shapes=shapes,
        torsional_fraction=torsional,
        mesh_fraction=mesh_energy,
        eigenvalues=np.linalg.eigvals(A),
        mesh_stiffness=k_m,
        speed=speed,
    )
