"""From (E, ν) to the physical solver's parameters: homogenisation, surface completion, volume.

Homogenisation (``docs/theory.md`` §6)
---------------------------------
The spring-frame energy of a group k with stiffness k (1/s², per unit mass) under a uniform
small strain ε is (k/2) tr(ε² Q_k), Q_k = Σ_{j∈k} m_j q_j q_jᵀ its rest second moment about
its centroid. In the interior of a cubic lattice of spacing h every group has Q_k = J I
(:func:`interior_moment`: J = 2, 10, 18 m h² for 7, 19, 27 members) and there are
n_p = 1/h³ groups per unit volume, so the energy density is (k J n_p / 2)|ε|²: linear
elasticity with

    μ = k J n_p / 2,     λ = 0     (E = 2 μ = k J n_p, ν = 0).

So for a target (E, ν): μ = E / (2(1 + ν)) sets k = 2 μ / (J n_p), and the bulk part
λ = E ν / ((1 + ν)(1 − 2ν)) needs a term of its own (:func:`volume_terms`).

Surface completion
------------------
A group at a free surface has lost members, so Q_k < J I and the surface layer is soft
(`docs/theory.md` §6: bending stiffness 0.59–0.74 of the prediction for 27-member groups). A
constant factor cannot fix a layer whose share of the section depends on the geometry. The
completion adds to each such group the energy of the missing second moment, as if virtual
members completed the stencil and followed the group's own fitted deformation F:

    E_k^c = ½ tr((F_k − R) N_k (F_k − R)ᵀ),   N_k = k (J I − Q_k)⁺,

a projective-dynamics term of the physical solver (``crates/opsim-core/src/volume.rs``). The
deficit is split along the eigenvectors of Q_k: in **tangential** directions (the group kept
at least a third of J there) the fit is the gradient at the group's centre particle from a
one-sided quadratic least-squares fit (:func:`centre_fit_weights`), so the surface layer is
sampled at the surface; in the truncated **normal** directions it is the centroid's linear
fit (:func:`centroid_fit_weights`). Two choices of R, both measured against FEM
(``docs/calibration.md``, 24×4×4 bar, ν = 0.25, before identification):

* ``surface="frame"``: R = R_k, the group's frame rotation, which then maximises
  tr(Rᵀ(k A_pq + Σ F N)) — virtual members tied to the frame. A uniform strain stores exactly
  (k/2) J |ε|² in every group (tested to 1e-9), but the terms also resist the *gradient* of
  the rotation, which a Cauchy continuum does not: torsion comes out 25 % too stiff;
* ``surface="full"`` (the default for 19+ members): each term's own best rotation
  R = argmax tr(Rᵀ F N). For the rank-deficient normal part this restores the normal stretch
  but not the shear, so a uniform strain is short of the continuum energy near the surface
  (0.92–0.95 of it on small boxes), yet the bar's bending (+3.9 %), torsion (−4.5 %) and
  stretch (+1.1 %) all land within 5 % of FEM, and the identification
  (:mod:`opsim.calibration.identify`) removes the bending part.

7-member groups default to no completion (``"auto"`` → ``"none"``).

Volume term
-----------
With F = R S (polar), the term (w/2) ‖F − T‖², T = F − ((tr S − 3)/3) R the closest matrix
whose singular values sum to 3, equals (w/6)(tr ε)² at small strain; w = 3 λ V_k with V_k the
cell volume of the group's centre particle (m/ρ = h³ on a lattice) adds the bulk energy
(λ/2)(tr ε)² per cell. It uses the centre fit, so it is exact for uniform strain up to the
surface.

References
----------
* Müller, Heidelberger, Teschner, Gross. Meshless deformations based on shape matching.
  SIGGRAPH 2005.
* Bouaziz, Martin, Liu, Kavan, Pauly. Projective dynamics. SIGGRAPH 2014 (the volume
  constraint as a projection onto a set of singular values).
* Müller, Macklin, Chentanez, Jeschke. Physically based shape matching. SCA 2022 (shape
  matching behaves as ν ≈ 0; C = det F − 1 as a volume constraint).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = [
    "SURFACE_MODES",
    "MIN_ACROSS",
    "GroupGeometry",
    "lattice_across",
    "interior_moment",
    "stencil_size",
    "group_geometry",
    "centroid_fit_weights",
    "centre_fit_weights",
    "lame",
    "spring_stiffness",
    "affine_terms",
]

SURFACE_MODES = ("auto", "none", "tangential", "full", "frame")
#: Fewest particles across the thinnest side for which the calibration is defined.
MIN_ACROSS = 3
#: A direction of Q_k is tangential when the group kept at least this fraction of J there.
TANGENTIAL_FRACTION = 1.0 / 3.0


def stencil_offsets(group_radius: float, spacing: float) -> np.ndarray:
    """Lattice offsets d (in units of h) with |d| h ≤ ``group_radius`` (the group's members)."""
    r = group_radius / spacing
    m = int(math.floor(r + 1e-9))
    ax = np.arange(-m, m + 1)
    d = np.stack(np.meshgrid(ax, ax, ax, indexing="ij"), -1).reshape(-1, 3)
    return d[np.sum(d * d, axis=1) <= r * r * (1 + 1e-12)]


def lattice_across(positions: np.ndarray, spacing: float) -> float:
    """Particles through the thinnest side of a lattice body: extent / spacing + 1, rounded to
    the nearest integer when within 1e-6 of one. The extent of a translated body differs from
    the untranslated one by rounding (2.9999999999999996 h instead of 3 h), so neither a floor
    nor a strict comparison may see it; a body whose extent is not a whole number of spacings
    keeps its fractional count."""
    x = np.asarray(positions, float)
    a = float(np.min(x.max(axis=0) - x.min(axis=0)) / spacing + 1.0)
    r = round(a)
    return float(r) if abs(a - r) <= 1e-6 * max(a, 1.0) else a


def stencil_size(group_radius: float, spacing: float) -> int:
    """Members of an interior group on a cubic lattice (7, 19, 27, ...)."""
    return int(len(stencil_offsets(group_radius, spacing)))


def interior_moment(group_radius: float, spacing: float, mass: float) -> float:
    """J with Σ_{j∈k} m q_j q_jᵀ = J I for an interior group of a cubic lattice (kg m²)."""
    d = stencil_offsets(group_radius, spacing).astype(float)
    return float(mass * spacing**2 * np.sum(d[:, 0] ** 2))


def lame(E: float, nu: float) -> tuple[float, float]:
    """(λ, μ) in Pa."""
    return E * nu / ((1 + nu) * (1 - 2 * nu)), E / (2 * (1 + nu))


def spring_stiffness(mu: float, spacing: float, group_radius: float, density: float) -> float:
    """k (1/s²) with μ = k J n_p / 2 (interior homogenisation)."""
    m = density * spacing**3
    J = interior_moment(group_radius, spacing, m)
    return 2.0 * mu * spacing**3 / J


@dataclass
class GroupGeometry:
    """Rest geometry of every group of one body, in the body's own indices (particle 0 is the
    body's first particle, group 0 its first group)."""

    offsets: np.ndarray  # (G+1,) into members
    members: np.ndarray  # (M,) particle indices
    centre: np.ndarray  # (G,) centre particle of each group
    Q: np.ndarray  # (G, 3, 3) second moment about the centroid (kg m²)
    masses: np.ndarray  # (N,) shape-matching weights
    rest: np.ndarray  # (N, 3) rest positions


def group_geometry(offsets, members, rest, masses) -> GroupGeometry:
    """Rest moments of the implicit groups of one body (group i centred on particle i) from the
    engine's group structure (``offsets``, ``members``), rest positions and shape-matching
    weights, all in the body's own indices."""
    off = np.asarray(offsets, np.int64)
    mem = np.asarray(members, np.int64)
    x = np.asarray(rest, float)
    m = np.asarray(masses, float)
    gc = len(off) - 1
    Q = np.zeros((gc, 3, 3))
    for k in range(gc):
        idx = mem[off[k] : off[k + 1]]
        mm = m[idx]
        c = mm @ x[idx] / mm.sum()
        q = x[idx] - c
        Q[k] = (mm[:, None] * q).T @ q
    return GroupGeometry(off, mem, np.arange(gc), Q, m, x)


def centroid_fit_weights(q: np.ndarray, m: np.ndarray) -> np.ndarray | None:
    """b_j = m_j Q⁻¹ q_j: F = Σ x_j b_jᵀ is the least-squares linear fit about the centroid.
    None when the group is flat (Q singular)."""
    Q = (m[:, None] * q).T @ q
    ev = np.linalg.eigvalsh(Q)
    if ev[0] <= 1e-9 * ev[-1]:
        return None
    return np.linalg.solve(Q, (m[:, None] * q).T).T


def centre_fit_weights(p: np.ndarray, m: np.ndarray) -> np.ndarray | None:
    """Weights b_j of the gradient at p = 0 of a weighted least-squares fit with the basis
    1, x, y, z and every quadratic monomial the members resolve (added one by one while the
    basis keeps full rank), p the members' rest offsets from the centre particle. For a
    symmetric stencil the quadratic terms are orthogonal to the linear ones and this equals
    :func:`centroid_fit_weights`; for a one-sided (surface) stencil it is the gradient at the
    surface instead of half a cell inside. None when the group is flat."""
    s = float(np.abs(p).max())
    if s == 0:
        return None
    u = p / s
    w = m / m.max()
    cols = [np.ones(len(u)), u[:, 0], u[:, 1], u[:, 2]]
    base = np.column_stack(cols) * np.sqrt(w)[:, None]
    if np.linalg.matrix_rank(base, tol=1e-8 * np.linalg.norm(base)) < 4:
        return None
    quad = [
        u[:, 0] ** 2,
        u[:, 1] ** 2,
        u[:, 2] ** 2,
        u[:, 0] * u[:, 1],
        u[:, 1] * u[:, 2],
        u[:, 2] * u[:, 0],
    ]
    for c in quad:
        trial = np.column_stack(cols + [c]) * np.sqrt(w)[:, None]
        sv = np.linalg.svd(trial, compute_uv=False)
        if len(sv) == trial.shape[1] and sv[-1] > 1e-8 * sv[0]:
            cols.append(c)
    phi = np.column_stack(cols)
    A = phi.T @ (w[:, None] * phi)
    coef = np.linalg.solve(A, phi.T * w[None, :])
    return coef[1:4].T / s


def _psd(M: np.ndarray) -> np.ndarray:
    M = 0.5 * (M + M.T)
    ev, V = np.linalg.eigh(M)
    return (V * np.maximum(ev, 0.0)) @ V.T


def resolve_surface(surface: str, group_radius: float, spacing: float) -> str:
    """The surface mode that ``"auto"`` stands for: "none" for 7-member stencils, else "full"."""
    if surface not in SURFACE_MODES:
        raise ValueError(f"surface: expected one of {SURFACE_MODES}, got {surface!r}")
    if surface != "auto":
        return surface
    return "none" if stencil_size(group_radius, spacing) <= 7 else "full"


def affine_terms(
    geom: GroupGeometry,
    k: np.ndarray,
    J: float,
    lam: float,
    density: float,
    surface: str = "full",
) -> dict:
    """Affine terms of one body, its own group indices (:meth:`opsim.World.set_material_terms`
    puts them in place).

    ``k`` (G,) spring stiffness per group (1/s²), ``J`` the interior moment (kg m²), ``lam``
    the volume stiffness λ (Pa), ``surface`` "none", "tangential" or "full". Returns a dict
    with ``groups``, ``kinds``, ``metrics`` (T, 3, 3), ``b`` (Σ members, 3) and counters.
    """
    if surface not in ("none", "tangential", "full", "frame"):
        raise ValueError(
            f"surface: expected 'none', 'tangential', 'full' or 'frame', got {surface!r}"
        )
    kind = "rotation" if surface == "frame" else "free-rotation"
    groups, kinds, metrics, bs = [], [], [], []
    flat = 0
    completed = 0
    m_all, x_all = geom.masses, geom.rest
    for g in range(len(geom.centre)):
        idx = geom.members[geom.offsets[g] : geom.offsets[g + 1]]
        mm = m_all[idx]
        xc = x_all[geom.centre[g]]
        need_surface = surface != "none" and np.linalg.eigvalsh(geom.Q[g])[0] < J * (1 - 1e-9)
        if not need_surface and lam == 0.0:
            continue
        c = mm @ x_all[idx] / mm.sum()
        bc = centroid_fit_weights(x_all[idx] - c, mm)
        bt = centre_fit_weights(x_all[idx] - xc, mm)
        if bc is None or bt is None:
            flat += 1
            continue
        gid = int(g)
        if need_surface:
            lq, V = np.linalg.eigh(geom.Q[g])
            tang = lq >= TANGENTIAL_FRACTION * J
            deficit = np.maximum(J - lq, 0.0)
            Mt = (V[:, tang] * deficit[tang]) @ V[:, tang].T
            Mn = (V[:, ~tang] * deficit[~tang]) @ V[:, ~tang].T
            if np.any(Mt):
                groups.append(gid), kinds.append(kind)
                metrics.append(_psd(k[g] * Mt)), bs.append(bt)
            if surface in ("full", "frame") and np.any(Mn):
                groups.append(gid), kinds.append(kind)
                metrics.append(_psd(k[g] * Mn)), bs.append(bc)
            completed += 1
        if lam != 0.0:
            V_cell = m_all[geom.centre[g]] / density
            w = 3.0 * lam * V_cell
            groups.append(gid), kinds.append("volume")
            metrics.append(w * np.eye(3)), bs.append(bt)
    return {
        "groups": np.asarray(groups, np.int64),
        "kinds": kinds,
        "metrics": np.asarray(metrics, float).reshape(-1, 3, 3),
        "b": np.concatenate(bs) if bs else np.zeros((0, 3)),
        "flat_groups": flat,
        "completed_groups": completed,
    }
