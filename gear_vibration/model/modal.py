"""Linearized modal analysis of the 10-DOF gear pair at its loaded mean mesh stiffness.

Natural frequencies and mass-normalised shapes of the undamped system; damping ratios from
the eigenvalues of the damped, gyroscopic first-order system; and each mode's energy shares,
which name it (docs/model.md §7, "Names"): strain energy in the mesh spring, the bearings and the
rocking supports, and kinetic energy in the torsion.
"""

from __future__ import annotations

import copy
import math
import weakref
from dataclasses import dataclass

import numpy as np
import scipy.linalg

from ..core import layout as lay
from ..units import RPM

DOF_NAMES = ("x1", "y1", "thx1", "thy1", "thz1", "x2", "y2", "thx2", "thy2", "thz2")
_TORSION = (lay.TZ1, lay.TZ2)
_BEARINGS = (lay.X1, lay.Y1, lay.X2, lay.Y2)
_ROCKING = (lay.TX1, lay.TY1, lay.TX2, lay.TY2)


@dataclass(frozen=True)
class ModalResult:
    """Undamped natural frequencies (Hz, ascending, rigid-body mode removed) and mode shapes.

    ``shapes[:, i]`` is mass-normalised. Energy shares of mode i: ``torsional_fraction`` of
    its kinetic energy in thz1 and thz2; ``mesh_fraction``, ``bearing_fraction`` and
    ``rocking_fraction`` of its strain energy in the mesh spring, the bearings and the
    rocking supports (they sum to 1). ``damping_ratios[i]`` = -Re(lambda)/|lambda| of the
    damped eigenvalue lambda whose eigenvector matches shape i best; ``labels[i]`` names the
    mode by its dominant strain energy ("mesh", "bearing", "rocking"), with "-torsion" when
    most of its kinetic energy is torsional. ``eigenvalues`` (1/s) are those of the damped,
    gyroscopic first-order system at gear 1 speed ``speed`` (rad/s), linearized at
    ``mesh_stiffness`` (N/m), the loaded mean at input torque ``torque`` (N m) by default.
    """

    frequencies: np.ndarray
    shapes: np.ndarray
    torsional_fraction: np.ndarray
    mesh_fraction: np.ndarray
    bearing_fraction: np.ndarray
    rocking_fraction: np.ndarray
    damping_ratios: np.ndarray
    labels: tuple
    eigenvalues: np.ndarray
    mesh_stiffness: float
    speed: float
    torque: float = 0.0
    stiffness_given: bool = False  # mesh_stiffness passed in, not the loaded mean at ``torque``

    def header(self) -> str:
        """One line naming the state linearised at: the load, its mesh stiffness and the speed."""
        rpm = self.speed / RPM
        if self.stiffness_given:
            return f"linearized at a given mesh stiffness {self.mesh_stiffness:.4g} N/m, {rpm:.0f} r/min"
        return (f"linearized at the static equilibrium under input torque {self.torque:g} N m "
                f"(mean loaded mesh stiffness {self.mesh_stiffness:.4g} N/m), {rpm:.0f} r/min")

    def lowest_torsional(self, threshold: float = 0.5) -> float:
        """Lowest frequency (Hz) of a mode whose kinetic energy is mostly torsional."""
        idx = np.flatnonzero(self.torsional_fraction > threshold)
        return float(self.frequencies[idx[0]]) if idx.size else float("nan")

    @property
    def mesh_mode(self) -> int:
        """Index of the mesh mode: the mode with the largest share of strain energy in the mesh."""
        return int(np.argmax(self.mesh_fraction))

    def table(self) -> str:
        lines = ["mode  f (Hz)    zeta    torsional  mesh  bearings  rocking  name"]
        for i, f in enumerate(self.frequencies):
            lines.append(f"{i + 1:4d}  {f:8.1f}  {self.damping_ratios[i]:6.4f}  {self.torsional_fraction[i]:9.2f}"
                         f"  {self.mesh_fraction[i]:4.2f}  {self.bearing_fraction[i]:8.2f}  {self.rocking_fraction[i]:7.2f}"
                         f"  {self.labels[i]}")
        return "\n".join(lines)


def _label(mesh: float, bearing: float, rocking: float, torsion: float) -> str:
    name = ("mesh", "bearing", "rocking")[int(np.argmax([mesh, bearing, rocking]))]
    return name + "-torsion" if torsion > 0.5 and name != "mesh" else name


def modal_analysis(pair, speed: float = 0.0, mesh_stiffness: float | None = None, torque: float = 0.0) -> ModalResult:
    """Natural frequencies, damping ratios and modes of ``pair`` at gear 1 speed ``speed``
    (rad/s), linearized at ``mesh_stiffness`` (N/m; default: the design's mean loaded mesh
    stiffness at input torque ``torque``, N m)."""
    k_m = pair.mean_loaded_stiffness(torque) if mesh_stiffness is None else mesh_stiffness
    M, C, G, K = pair.linear_matrices(speed, k_m)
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
    support = shapes**2 * np.diag(K - k_m * np.outer(g, g))[:, None]  # diagonal supports
    mesh_energy = k_m * (g @ shapes) ** 2 / w2  # strain energy shares: shapes are mass-normalised
    bearing = support[list(_BEARINGS)].sum(axis=0) / w2
    rocking = support[list(_ROCKING)].sum(axis=0) / w2
    n = lay.NQ
    A = np.zeros((2 * n, 2 * n))
    Minv = np.linalg.inv(M)
    A[:n, n:] = np.eye(n)
    A[n:, :n] = -Minv @ K
    A[n:, n:] = -Minv @ (C + G)
    eigenvalues, vectors = np.linalg.eig(A)
    # Damping ratio of each undamped mode: from the damped eigenvalue (upper half plane)
    # whose displacement eigenvector is most nearly parallel to the mode (mass-weighted MAC).
    upper = np.flatnonzero(eigenvalues.imag > 1e-9 * np.abs(eigenvalues).max())
    disp = vectors[:n, upper]
    mac = np.abs(shapes.T @ M @ disp) ** 2 / (
        np.einsum("ij,ij->j", np.conj(disp), M @ disp).real[None, :] * np.einsum("ij,ij->j", shapes, M @ shapes)[:, None])
    match = upper[np.argmax(mac, axis=1)]
    lam = eigenvalues[match]
    zeta = -lam.real / np.abs(lam)
    return ModalResult(
        frequencies=np.sqrt(w2) / (2 * np.pi),
        shapes=shapes,
        torsional_fraction=torsional,
        mesh_fraction=mesh_energy,
        bearing_fraction=bearing,
        rocking_fraction=rocking,
        damping_ratios=zeta,
        labels=tuple(_label(m, b, r, t) for m, b, r, t in zip(mesh_energy, bearing, rocking, torsional)),
        eigenvalues=eigenvalues,
        mesh_stiffness=k_m,
        speed=speed,
        torque=torque,
        stiffness_given=mesh_stiffness is not None,
    )


# Figures of a pair that the steady-state driver asks for at every operating point (a modal
# analysis and a mean loaded stiffness, 4-8 ms of Python each), kept while the pair lives:
# id(pair) -> {key: value}. A GearPair is never changed after it is built.
_PER_PAIR: dict[int, dict] = {}


def _once_per_pair(pair, key, compute):
    """compute() the first time ``key`` is asked of ``pair``, then the same object."""
    memo = _PER_PAIR.get(id(pair))
    if memo is None:
        memo = _PER_PAIR[id(pair)] = {}
        weakref.finalize(pair, _PER_PAIR.pop, id(pair), None)  # the id may be reused after
    if key not in memo:
        memo[key] = compute()
    return memo[key]


def slowest_decay_rate(pair) -> float:
    """sigma_min (1/s): the smallest -Re(lambda) of the damped eigenvalues of ``pair`` at rest
    (the unloaded mean mesh stiffness), the torsional rigid-body pair left out; the slowest
    linearized mode's free vibration decays as exp(-sigma_min t). Computed once a pair."""
    def compute():
        sigma = -modal_analysis(pair).eigenvalues.real
        return float(sigma[sigma > 1e-6 * sigma.max()].min())

    return _once_per_pair(pair, "slowest decay rate", compute)


def decay_time(pair, tolerance: float = 1e-3) -> float:
    """Time (s) for every linearized mode of ``pair`` to decay to ``tolerance`` of its start:
    ln(1/tolerance)/sigma_min (:func:`slowest_decay_rate`).

    A replay segment starts from static equilibrium instead of the serial run's state; the
    difference is a free vibration that decays as exp(-sigma t) in each mode, so this is
    its warm-up. For the study pair with the short relief the slowest mode decays at
    sigma = 156 /s: 44 ms at 1e-3 (6.9 time constants).
    """
    return float(math.log(1.0 / tolerance) / slowest_decay_rate(pair))


class SteadyStateDistance:
    """How far a state is from the steady response of ``pair`` under input torque ``torque``
    (N m) and a forcing that repeats every ``period`` seconds, judged from where the state is
    one period later.

    The steady response is periodic: its state returns to itself after a period. A state
    y0 off it by e returns to y1 = y* + Phi e, Phi the linearized map over a period, which
    contracts the free vibration by rho = exp(-sigma_min period) at least (sigma_min:
    :func:`slowest_decay_rate`). So |y0 - y*| <= |y1 - y0| / (1 - rho). The norm is the
    energy of the difference, 1/2 dq^T K dq + 1/2 dv^T M dv (the linearized matrices at the
    mean loaded mesh stiffness k_m), as a deflection: divided by the mesh's static strain
    energy 1/2 F^2 / k_m (F = |T1| / rb1, at least 1 N) and square-rooted, it is the distance
    as a fraction of the static mesh deflection, hence of the mean mesh force: a window whose
    start is that far off has force samples off by about that fraction of the mean force.
    """

    def __init__(self, pair, torque: float, period: float):
        k_m = pair.mean_loaded_stiffness(torque)
        self.M, _, _, self.K = pair.linear_matrices(0.0, k_m)
        force = max(abs(torque / pair.geometry.rb1), 1.0)
        self.reference = 0.5 * force * force / k_m
        self.rate = slowest_decay_rate(pair)
        self.contraction = math.exp(-self.rate * period)

    @classmethod
    def of(cls, pair, torque: float, period: float) -> "SteadyStateDistance":
        """The same as the constructor, the matrices and the mean loaded stiffness (4 ms) made
        once a (pair, torque): a speed sweep's points share them."""
        base = _once_per_pair(pair, ("steady-state distance", float(torque)), lambda: cls(pair, torque, 1.0))
        other = copy.copy(base)
        other.contraction = math.exp(-base.rate * period)
        return other

    def __call__(self, start: np.ndarray, end: np.ndarray) -> float:
        """Distance of state ``start`` (layout.NSTATE) from the steady response, ``end`` being
        where it is one period later (fraction of the static mesh deflection)."""
        d = np.asarray(end, dtype=float) - np.asarray(start, dtype=float)
        q, v = d[:lay.NQ], d[lay.NQ:]
        energy = 0.5 * (q @ self.K @ q + v @ self.M @ v)
        return math.sqrt(max(energy, 0.0) / self.reference) / (1.0 - self.contraction)
