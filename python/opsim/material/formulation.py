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

Any body (no lattice)
---------------------
Nothing above needs a lattice once each group's volume and reference moment are known
(``docs/calibration.md``, "Any body"). Group k stands for its centre particle's volume
V_k = m_k / ρ, so the homogenisation reads μ V_k = k_k J_k / 2 group by group:

    k_k = 2 μ V_k / J_k,

with J_k the moment of a *complete* group (:func:`body_reference`). On a lattice J_k is the
stencil's interior moment J for every group (m = ρh³), and V_k = h³ away from the surface, so
this is the formula above; cut surface cells (:func:`opsim.geometry.sampling.lattice`) get
their own smaller V_k. On an irregular sampling (blue noise) a group whose centre lies deeper
than the group radius below the surface (the distance to the body's mesh,
:func:`surface_depth`) is complete and uses its own J_k = tr Q_k / 3, so it stores μ V_k |ε|²
on average; a shallower group is completed to the median J of the complete ones (or, with
fewer than :data:`MIN_INTERIOR` of them, to the continuum ball's ρ 4π r⁵ / 15). The body's
thickness ("across", for the correction factors and :data:`MIN_ACROSS`) is the diameter of the
largest ball inside the mesh in spacings, 2 max depth / h, where a mesh is known; a lattice
box without one keeps :func:`lattice_across`.

Fits on irregular groups. The one-sided quadratic centre fit needs a well-spread group; a
blue-noise group of 1.5 h holds 3–18 particles and its fit can amplify the members'
displacements a thousandfold (Σ|b_j|² J/m up to 1e5, where the lattice stencils stay below
81 < :data:`MAX_AMPLIFICATION`). Such a term is a nearly singular, very stiff constraint: the
local–global iteration of ``solve_static`` stalls on it (residual 0.27 after 3,000 iterations
on a blue-noise cylinder at ν = 0.3). The same happens on a lattice's cut cells, whose
members' light masses and moved positions leave some quadratic terms barely determined. A
centre fit above the bound keeps fewer quadratic terms: the basis is rebuilt with a stricter
column threshold (a column is kept while the smallest singular value stays above 1e-4, 1e-3,
1e-2, 1e-1 of the largest, the first that brings the fit within the bound). A group whose fit
is still above it takes the centroid's linear fit (``linear_fit_groups``), and one whose linear
fit is above it too gets no term (``flat_groups``).

Volume term
-----------
With F = R S (polar), the term (w/2) ‖F − T‖², T = F − ((tr S − 3)/3) R the closest matrix
whose singular values sum to 3, equals (w/6)(tr ε)² at small strain; w = 3 λ V_k with V_k the
cell volume of the group's centre particle (m/ρ = h³ on a lattice) adds the bulk energy
(λ/2)(tr ε)² per cell. It uses the centre fit, so it is exact for uniform strain up to the
surface.

On a group centred on a **cut cell** (a lattice particle standing for a volume other than h³)
the volume term takes a fit of its own (:data:`VOLUME_FIT` = "frame"): the quadratic centre
fit written in the principal axes of the group's Q_k, without the square of a truncated
direction (eigenvalue below :data:`VOLUME_NORMAL_FRACTION` · J = 1/3 J, the completion's
"normal"). That is what a stencil at a flat face resolves anyway (two layers along the normal
cannot carry a normal curvature), now also where a curved surface leaves the normal square
barely resolved: the full fit is then ill-conditioned (amplification up to 5e4 on a 4-across
cylinder), and the amplification bound dropped quadratic columns in the body's axes, group by
group, which set how much of the bending stiffness the volume term carried (0.74–0.81 of the
continuum's on that cylinder instead of 0.99 on a bar; ``docs/calibration.md``, "Held-out
shapes"; in principal axes 0.88–0.90). A fit still above the bound is trimmed as the centre
fit is, and one that stays above it takes the completion's fit. Whole cells — every group of
a box — keep the completion's centre fit, bit for bit, so the factors identified on boxes stay
valid.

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
    "BodyReference",
    "body_reference",
    "group_stiffness",
    "surface_depth",
    "amplification",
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
#: Largest amplification Σ_j |b_j|² J / m of a fit that gets a term (m the body's median
#: particle mass; the stencils of 7, 19 and 27 members on boxes reach 12, 60 and 81, at their
#: corners: ``tests/test_material_any_body.py``).
MAX_AMPLIFICATION = 100.0
#: Experimental (``benchmarks/validate_shapes.py --cut-amplification``): the bound for the groups
#: centred on a cut cell (centre particle's mass not the median's, so never on a box or a
#: blue-noise body); None keeps :data:`MAX_AMPLIFICATION` for every group.
CUT_MAX_AMPLIFICATION: float | None = None
#: The volume term's fit on cut-cell groups (module docstring, "Volume term"): "frame" the
#: quadratic fit in the group's principal axes without the squares of its truncated
#: directions, "centre" the centre fit of the surface completion.
VOLUME_FIT = "frame"
#: Fewest complete groups whose median moment is the reference of an irregular body.
MIN_INTERIOR = 10
#: Fewest particles across the thinnest side for which the calibration is defined.
MIN_ACROSS = 3
#: A direction of Q_k is tangential when the group kept at least this fraction of J there.
TANGENTIAL_FRACTION = 1.0 / 3.0
#: The same for the cut-cell volume fit (:data:`VOLUME_FIT`): below it a direction's square
#: is left out of the fit.
VOLUME_NORMAL_FRACTION = TANGENTIAL_FRACTION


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
    gid = np.repeat(np.arange(gc), np.diff(off))
    mm = m[mem]
    msum = np.bincount(gid, mm, minlength=gc)
    c = np.stack([np.bincount(gid, mm * x[mem, d], minlength=gc) for d in range(3)], 1)
    c /= msum[:, None]
    q = x[mem] - c[gid]
    Q = np.zeros((gc, 3, 3))
    np.add.at(Q, gid, mm[:, None, None] * q[:, :, None] * q[:, None, :])
    return GroupGeometry(off, mem, np.arange(gc), Q, m, x)


def surface_depth(mesh, points, spacing: float) -> np.ndarray:
    """(P,) distance (m) from each point inside ``mesh`` to its surface, to about
    spacing / 100: the nearest of surface samples spaced h / 8 apart (an error δ²/(2d) at depth
    d for a sample spacing δ), refined to the nearest face's plane."""
    from scipy.spatial import cKDTree

    pts = np.asarray(points, float).reshape(-1, 3)
    tri = np.asarray(mesh.triangles, float)
    area = np.asarray(mesh.area_faces, float)
    h = float(spacing) / 8.0
    # per face, barycentric samples on a grid of about (edge / h)² points
    n_f = np.maximum(1, np.ceil(np.sqrt(2.0 * area) / h)).astype(np.int64)
    samples, owner = [], []
    for n in np.unique(n_f):
        f = np.nonzero(n_f == n)[0]
        i, j = np.meshgrid(np.arange(n + 1), np.arange(n + 1), indexing="ij")
        keep = i + j <= n
        u, v = i[keep] / n, j[keep] / n
        w = np.stack([1 - u - v, u, v], 1)  # (S, 3)
        samples.append(np.einsum("sk,fkd->fsd", w, tri[f]).reshape(-1, 3))
        owner.append(np.repeat(f, len(w)))
    S = np.concatenate(samples)
    own = np.concatenate(owner)
    d, j = cKDTree(S).query(pts)
    # the nearest sample's face: the distance to its plane where that is closer (flat faces)
    nrm = np.asarray(mesh.face_normals, float)[own[j]]
    plane = np.abs(np.einsum("ij,ij->i", pts - S[j], nrm))
    return np.minimum(d, np.maximum(plane, d - h))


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


@dataclass
class BodyReference:
    """What the formulation needs from a body besides its groups (:func:`body_reference`)."""

    J: np.ndarray  # (G,) moment of each group when complete (kg m²)
    V: np.ndarray  # (G,) volume each group stands for: its centre particle's m / ρ (m³)
    complete: np.ndarray | None  # (G,) bool, groups that need no completion; None: from Q
    J_surface: float  # the moment surface groups are completed to (kg m²)
    across: float | None  # particles through the thinnest part (diameter of inscribed ball)
    regular: bool  # a cubic lattice (J the stencil's interior moment)
    interior_groups: int = 0


def body_reference(
    geom: GroupGeometry,
    density: float,
    spacing: float,
    group_radius: float,
    *,
    regular: bool,
    depth: np.ndarray | None = None,
    across: float | None = None,
) -> BodyReference:
    """Per-group reference moment and volume of one body (module docstring, "Any body").

    ``regular``: a cubic lattice of ``spacing`` (J = :func:`interior_moment` with m = ρh³,
    completion decided by Q_k < J I as for a box); else irregular: ``depth`` (N,) the distance
    of each particle to the surface (None: a group is complete when its centroid lies within
    a tenth of the radius of its centre particle)."""
    h, r = float(spacing), float(group_radius)
    V = geom.masses[geom.centre] / density
    G = len(geom.centre)
    if regular:
        J = interior_moment(r, h, density * h**3)
        return BodyReference(np.full(G, J), V, None, J, across, True)
    trQ = np.trace(geom.Q, axis1=1, axis2=2) / 3.0
    if depth is not None:
        complete = np.asarray(depth, float)[geom.centre] >= r
    else:
        off = geom.offsets
        gid = np.repeat(np.arange(G), np.diff(off))
        mm = geom.masses[geom.members]
        c = (
            np.stack(
                [np.bincount(gid, mm * geom.rest[geom.members, d], minlength=G) for d in range(3)],
                1,
            )
            / np.bincount(gid, mm, minlength=G)[:, None]
        )
        complete = np.linalg.norm(c - geom.rest[geom.centre], axis=1) <= 0.1 * r
    n_in = int(complete.sum())
    if n_in >= MIN_INTERIOR:
        Js = float(np.median(trQ[complete]))
    else:  # the continuum ball of radius r: ∫ ρ x² dV = ρ 4π r⁵ / 15
        Js = density * 4.0 * math.pi * r**5 / 15.0
        complete = np.zeros(G, bool)
    J = np.where(complete, trQ, Js)
    return BodyReference(J, V, complete, Js, across, False, n_in)


def group_stiffness(mu: float, ref: BodyReference) -> np.ndarray:
    """(G,) k_k = 2 μ V_k / J_k (1/s²): each group stores μ V_k |ε|² under a uniform strain."""
    return 2.0 * mu * ref.V / ref.J


def amplification(b: np.ndarray, J: float, m: float) -> float:
    """Σ_j |b_j|² J / m: how much a fit F = Σ x_j b_jᵀ amplifies the members' noise (3 for the
    centroid fit of a complete lattice group)."""
    return float(np.sum(b * b) * J / m)


def _batched_fits(
    geom: GroupGeometry,
    sel: np.ndarray,
    chunk: int = 4096,
    tol: float = 1e-8,
    frame: np.ndarray | None = None,
    allow: np.ndarray | None = None,
):
    """:func:`centroid_fit_weights` and :func:`centre_fit_weights` of the groups ``sel`` at
    once (members padded with zero weights; a quadratic column left out is a zero column with
    a unit diagonal in the normal equations, so its coefficient is 0, as if omitted). ``tol``:
    a quadratic column is kept while the basis' smallest singular value stays above ``tol``
    times its largest (1e-8: :func:`centre_fit_weights`).
    Returns (bc, ok_c, bt, ok_t, size): weights (S, M, 3) and validity flags (S,)."""
    off, mem = geom.offsets, geom.members
    sizes = np.diff(off)[sel]
    S = len(sel)
    Mx = max(int(sizes.max()) if S else 1, 10)
    bc = np.zeros((S, Mx, 3))
    bt = np.zeros((S, Mx, 3))
    ok_c = np.zeros(S, bool)
    ok_t = np.zeros(S, bool)
    for a in range(0, S, chunk):
        g = sel[a : a + chunk]
        n = sizes[a : a + chunk]
        G = len(g)
        slot = np.arange(Mx)[None, :]
        valid = slot < n[:, None]
        idx = np.where(valid, off[g][:, None] + np.minimum(slot, n[:, None] - 1), 0)
        pidx = mem[idx]
        X = geom.rest[pidx] * valid[..., None]
        m = geom.masses[pidx] * valid
        # centroid fit: b_j = m_j Q⁻¹ q_j
        c = np.einsum("gj,gjd->gd", m, X) / m.sum(1)[:, None]
        q = (X - c[:, None, :]) * valid[..., None]
        Q = np.einsum("gj,gjd,gje->gde", m, q, q)
        ev = np.linalg.eigvalsh(Q)
        okc = ev[:, 0] > 1e-9 * ev[:, -1]
        Qs = np.where(okc[:, None, None], Q, np.eye(3))
        bc[a : a + G] = m[..., None] * np.linalg.solve(Qs[:, None], q[..., None])[..., 0]
        ok_c[a : a + G] = okc
        # centre fit: gradient at the centre particle of a quadratic least-squares fit
        p = (X - geom.rest[geom.centre[g]][:, None, :]) * valid[..., None]
        sc = np.abs(p).reshape(G, -1).max(1)
        oks = sc > 0
        u = p / np.where(oks, sc, 1.0)[:, None, None]
        if frame is not None:  # coordinates along the columns of frame (orthonormal)
            u = np.einsum("gjd,gde->gje", u, frame[a : a + G])
        w = m / m.max(1)[:, None]
        sw = np.sqrt(w)[..., None]
        one = valid.astype(float)
        cols = [one, u[..., 0], u[..., 1], u[..., 2]]
        cols += [u[..., 0] ** 2, u[..., 1] ** 2, u[..., 2] ** 2]
        cols += [u[..., 0] * u[..., 1], u[..., 1] * u[..., 2], u[..., 2] * u[..., 0]]
        phi = np.stack(cols, -1)  # (G, Mx, 10)
        base = phi[..., :4] * sw
        sv = np.linalg.svd(base, compute_uv=False)
        rank = np.sum(sv > 1e-8 * np.linalg.norm(base, axis=(1, 2))[:, None], axis=1)
        okt = oks & (rank >= 4)
        inc = np.zeros((G, 10), bool)
        inc[:, :4] = True
        for col in range(4, 10):
            trial = inc.copy()
            trial[:, col] = True
            sv = np.linalg.svd(phi * sw * trial[:, None, :], compute_uv=False)
            na = trial.sum(1)
            last = np.take_along_axis(sv, (na - 1)[:, None], 1)[:, 0]
            inc[:, col] = (n >= na) & (last > tol * sv[:, 0])
            if allow is not None:
                inc[:, col] &= allow[a : a + G, col - 4]
        ph = phi * inc[:, None, :]
        A = np.einsum("gjc,gj,gjd->gcd", ph, w, ph) + np.eye(10) * (~inc)[:, :, None]
        A = np.where(okt[:, None, None], A, np.eye(10))
        coef = np.linalg.solve(A, np.transpose(ph * w[..., None], (0, 2, 1)))
        grad = np.transpose(coef[:, 1:4, :], (0, 2, 1)) / np.where(oks, sc, 1.0)[:, None, None]
        if frame is not None:  # back to the body's axes
            grad = np.einsum("gjd,ged->gje", grad, frame[a : a + G])
        bt[a : a + G] = grad
        ok_t[a : a + G] = okt
    return bc, ok_c, bt, ok_t, sizes


def _tame(geom, sel, BT, OKT, amp, scale, bound, frame=None, allow=None):
    """Centre fits ``BT`` (S, M, 3) of the groups ``sel`` whose amplification ``amp`` exceeds
    ``bound`` refitted with fewer quadratic terms: the first stricter column threshold (1e-4
    ... 1e-1) that brings a fit within its bound (module docstring, "Fits on irregular
    groups"). ``scale`` (G,): J / m of each group. Returns the new (BT, amp)."""
    for tol in (1e-4, 1e-3, 1e-2, 1e-1):
        bad = np.nonzero(OKT & (amp > bound))[0]
        if len(bad) == 0:
            break
        _, _, bt2, okt2, _ = _batched_fits(
            geom,
            sel[bad],
            tol=tol,
            frame=None if frame is None else frame[bad],
            allow=None if allow is None else allow[bad],
        )
        a2 = np.sum(bt2 * bt2, axis=(1, 2)) * scale[sel[bad]]
        better = okt2 & (a2 <= bound[bad])
        w = bt2.shape[1]
        BT[bad[better], :w] = bt2[better, : BT.shape[1]]
        amp[bad[better]] = a2[better]
    return BT, amp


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
    J,
    lam: float,
    density: float,
    surface: str = "full",
    complete: np.ndarray | None = None,
    max_amplification: float = MAX_AMPLIFICATION,
    cut: np.ndarray | None = None,
    lam_scale: np.ndarray | None = None,
) -> dict:
    """Affine terms of one body, its own group indices (:meth:`opsim.World.set_material_terms`
    puts them in place).

    ``k`` (G,) spring stiffness per group (1/s²), ``J`` the moment surface groups are
    completed to (kg m²; a scalar, or (G,)), ``lam`` the volume stiffness λ (Pa), ``surface``
    "none", "tangential" or "full", ``complete`` (G,) bool the groups that need no completion
    (None: those with Q_k ≥ J I, a lattice's interior), ``max_amplification`` the bound on
    a fit's :func:`amplification` (module docstring), ``cut`` (G,) bool the groups centred on
    a cut cell, whose volume term takes the principal-axes fit of :data:`VOLUME_FIT` (None:
    none), ``lam_scale`` (G,) a factor on each group's volume weight (None: 1). Returns a dict with ``groups``,
    ``kinds``, ``metrics`` (T, 3, 3), ``b`` (Σ members, 3) and counters.
    """
    Jg = np.broadcast_to(np.asarray(J, float), (len(geom.centre),))
    if surface not in ("none", "tangential", "full", "frame"):
        raise ValueError(
            f"surface: expected 'none', 'tangential', 'full' or 'frame', got {surface!r}"
        )
    kind = "rotation" if surface == "frame" else "free-rotation"
    groups, kinds, metrics, bs = [], [], [], []
    flat = 0
    completed = 0
    m_all = geom.masses
    ill = 0
    m_c = float(np.median(m_all))
    if complete is None:
        need = np.linalg.eigvalsh(geom.Q)[:, 0] < Jg * (1 - 1e-9)
    else:
        need = ~np.asarray(complete, bool)
    todo = np.arange(len(geom.centre))
    if lam == 0.0:
        todo = todo[need] if surface != "none" else todo[:0]
    BC, OKC, BT, OKT, SIZE = _batched_fits(geom, todo)
    bound = np.full(len(geom.centre), float(max_amplification))
    if CUT_MAX_AMPLIFICATION is not None:
        light = np.abs(m_all[geom.centre] - m_c) > 1e-9 * m_c
        bound[light] = float(CUT_MAX_AMPLIFICATION)
    amp = np.sum(BT * BT, axis=(1, 2)) * Jg[todo] / m_c
    BT, amp = _tame(geom, todo, BT, OKT, amp, Jg / m_c, bound[todo])
    BV, OKV = BT, OKT  # the volume term's fit
    if VOLUME_FIT == "frame" and cut is not None and lam != 0.0:
        ci = np.nonzero(np.asarray(cut, bool)[todo])[0]
        if len(ci):
            sel = todo[ci]
            lq, Vq = np.linalg.eigh(geom.Q[sel])
            allow = np.ones((len(sel), 6), bool)
            allow[:, :3] = lq >= VOLUME_NORMAL_FRACTION * Jg[sel][:, None]
            _, _, bv, okv, _ = _batched_fits(geom, sel, frame=Vq, allow=allow)
            av = np.sum(bv * bv, axis=(1, 2)) * Jg[sel] / m_c
            bv, av = _tame(geom, sel, bv, okv, av, Jg / m_c, bound[sel], frame=Vq, allow=allow)
            BV, OKV = BT.copy(), OKT.copy()
            BV[ci] = 0.0
            BV[ci, : bv.shape[1]] = bv[:, : BV.shape[1]]
            OKV[ci] = okv & (av <= bound[sel])
    for i, g in enumerate(todo):
        n = int(SIZE[i])
        J = float(Jg[g])
        need_surface = surface != "none" and bool(need[g])
        bc = BC[i, :n] if OKC[i] else None
        bt = BT[i, :n] if OKT[i] else None
        if bc is not None and amplification(bc, J, m_c) > bound[g]:
            bc = None
        if bc is not None and (bt is None or amplification(bt, J, m_c) > bound[g]):
            bt = bc  # an ill-conditioned centre fit: the centroid's linear fit instead
            ill += 1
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
            w = 3.0 * lam * V_cell * (1.0 if lam_scale is None else float(lam_scale[g]))
            groups.append(gid), kinds.append("volume")
            bv = BV[i, :n] if OKV[i] else None
            if bv is None or amplification(bv, J, m_c) > bound[g]:
                bv = bt
            metrics.append(w * np.eye(3)), bs.append(bv)
    return {
        "groups": np.asarray(groups, np.int64),
        "kinds": kinds,
        "metrics": np.asarray(metrics, float).reshape(-1, 3, 3),
        "b": np.concatenate(bs) if bs else np.zeros((0, 3)),
        "flat_groups": flat,
        "linear_fit_groups": ill,
        "completed_groups": completed,
    }
