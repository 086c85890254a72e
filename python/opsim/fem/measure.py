"""Quantities measured on a displacement field, the same ones the OP side reports.

All are integrals over boundary faces with skfem's facet quadrature (exact for the polynomial
fields involved), so they are mesh-independent definitions rather than nodal samples:

* face average ū = (1/A) ∫_Γ u dA — for the free end of a cantilever this is the displacement
  of the face's centroid in the sense of a rigid cross-section (tip deflection = −ū_z);
* face rotation about an axis e through the face centroid c (least squares rigid rotation):
  θ = ∫ ((x − c) × u)·e dA / ∫ |(x − c) − ((x − c)·e) e|² dA;
* lateral strain across a pair of opposite faces: (ū(max face) − ū(min face))·e / distance.
"""

from __future__ import annotations

import numpy as np

from .mesh import Selector

__all__ = [
    "face_area",
    "face_centroid",
    "face_average",
    "face_rotation",
    "lateral_strain",
]


def _face(model, where: Selector):
    fb = model.facet_basis(where)
    x = fb.global_coordinates().value  # (3, nf, nqp)
    return fb, x, fb.dx


def face_area(model, where: Selector) -> float:
    """Area (m²) of the selected boundary facets."""
    _, _, dx = _face(model, where)
    return float(np.sum(dx))


def face_centroid(model, where: Selector) -> np.ndarray:
    """Area centroid (reference configuration) of the selected facets, shape (3,)."""
    _, x, dx = _face(model, where)
    return np.sum(x * dx, axis=(1, 2)) / np.sum(dx)


def face_average(model, u: np.ndarray, where: Selector) -> np.ndarray:
    """Area-averaged displacement ū of the selected facets (m), shape (3,).

    Parameters
    ----------
    model : FemModel
        The discretisation.
    u : numpy.ndarray
        Displacement DOF vector.
    where : selector
        Face name, predicate on facet midpoints or facet indices.
    """
    fb, _, dx = _face(model, where)
    uq = fb.interpolate(u).value
    return np.sum(uq * dx, axis=(1, 2)) / np.sum(dx)


def face_rotation(
    model, u: np.ndarray, where: Selector, axis: int = 0, center: np.ndarray | None = None
) -> float:
    """Least-squares rigid rotation (rad) of a face about a coordinate axis.

    Parameters
    ----------
    model : FemModel
        The discretisation.
    u : numpy.ndarray
        Displacement DOF vector (small rotations; for large ones this is sin θ-like).
    where : selector
        The face.
    axis : int, optional
        0, 1, 2 for x, y, z (default x, the beam axis).
    center : (3,) array_like, optional
        A point on the axis; default the face centroid.

    Returns
    -------
    float
        θ, positive counter-clockwise about +axis.
    """
    fb, x, dx = _face(model, where)
    c = face_centroid(model, where) if center is None else np.asarray(center, dtype=float)
    r = x - c[:, None, None]
    e = np.zeros(3)
    e[axis] = 1.0
    r_perp = r - np.einsum("i,i...->...", e, r)[None] * e[:, None, None]
    uq = fb.interpolate(u).value
    moment = np.cross(r, uq, axis=0)[axis]
    return float(np.sum(moment * dx) / np.sum(np.sum(r_perp**2, axis=0) * dx))


def lateral_strain(
    model, u: np.ndarray, axis: int, window: tuple | None = None, along: int = 0
) -> float:
    """Average normal strain across the domain between its two faces normal to ``axis``.

    Parameters
    ----------
    model : FemModel
        The discretisation.
    u : numpy.ndarray
        Displacement DOF vector.
    axis : int
        1 (y) or 2 (z) for a beam along x.
    window : (float, float), optional
        Only facets whose midpoint coordinate ``along`` lies in this interval (e.g. the middle
        half of the beam, away from the grips).
    along : int, optional
        Coordinate used by ``window`` (default x).

    Returns
    -------
    float
        (ū_axis(max face) − ū_axis(min face)) / (max − min).
    """
    name = "xyz"[axis]
    lo, hi = model.domain.bounds
    vals = []
    for side in ("min", "max"):
        facets = model.domain.facets(f"{name}_{side}")
        if window is not None:
            mid = model.domain.mesh.p[:, model.domain.mesh.facets[:, facets]].mean(axis=1)
            keep = (mid[along] >= window[0]) & (mid[along] <= window[1])
            if not keep.any():
                raise ValueError(f"no facet of {name}_{side} lies in the window {window}")
            facets = facets[keep]
        vals.append(face_average(model, u, facets)[axis])
    return float((vals[1] - vals[0]) / (hi[axis] - lo[axis]))
