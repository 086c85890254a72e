"""FEM of a surface mesh's own solid: TetGen tetrahedralisation (via meshpy) to scikit-fem.

What a user hands opsim is an object — a closed triangle surface — not the staircase of cells a
lattice sampler fills it with. To judge a particle body against *that object*, the reference
solid must be the region the surface bounds, meshed by a real mesher, so that the sampling's
own error (staircase, blue-noise density, the pinned region's edge) is part of the error.

Meshing
-------
:func:`tetrahedralize` passes the surface as a piecewise linear complex to TetGen
(Si 2015), through meshpy's binding, with the switches

``p``
    tetrahedralise the PLC: the boundary of the result is exactly the input surface (facets may
    be split by Steiner points, which lie on them, so the solid is unchanged);
``q<ratio>``
    quality: no tetrahedron with a radius–edge ratio above ``ratio`` (default 2.0; TetGen's
    default 2.0 bounds the dihedral angles away from zero for all but slivers, which the
    ``q`` refinement does not remove but which do not harm P2 displacement accuracy here —
    see the convergence tests);
``a<vmax>``
    a volume bound from the target edge length ℓ: the regular tetrahedron of edge ℓ has volume
    ℓ³ / (6√2).

A surface's own facets bound the element size from below only through the quality criterion:
a long thin facet (the side of a faceted cylinder) forces edges of about its width.

The result is a linear ``skfem.MeshTet`` checked by :func:`opsim.fem.check_mesh`, wrapped in a
:class:`SolidDomain`, which every solver of :mod:`opsim.fem` takes (P2 elements by default).
Supports on a *volume* region — the analogue of pinning the particles whose rest positions fall
in it — are :class:`opsim.fem.Dirichlet` conditions with ``region=`` (all DOFs located in the
region), and a region's response is its volume average (:func:`region_average`).

References
----------
* Si, H. (2015). TetGen, a Delaunay-based quality tetrahedral mesh generator. *ACM Trans. Math.
  Softw.* 41(2), 11.
* Klöckner, A. meshpy: simplicial mesh generation from Python (bindings to TetGen and Triangle),
  https://github.com/inducer/meshpy.
* Gustafsson, T. & McBain, G. D. (2020). scikit-fem. *JOSS* 5(52), 2369.
"""

from __future__ import annotations

import time
from typing import Callable, Sequence

import numpy as np
import skfem

from .mesh import Domain

__all__ = [
    "HalfSpace",
    "SolidDomain",
    "cut_surface",
    "tetrahedralize",
    "region_average",
    "region_volume",
    "surface_arrays",
]

Region = Callable[[np.ndarray], np.ndarray]


def surface_arrays(surface) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (n, 3) float, faces (m, 3) int) of a ``trimesh.Trimesh`` or a
    ``(vertices, faces)`` pair, checked: finite, 3-D, indices in range, closed (every edge shared
    by exactly two faces). ValueError naming ``surface`` otherwise."""
    if hasattr(surface, "vertices") and hasattr(surface, "faces"):
        v, f = surface.vertices, surface.faces
    else:
        try:
            v, f = surface
        except (TypeError, ValueError):
            raise ValueError(
                "surface: expected a trimesh.Trimesh or a (vertices, faces) pair"
            ) from None
    v = np.asarray(v, dtype=float)
    f = np.asarray(f)
    if v.ndim != 2 or v.shape[1] != 3 or v.shape[0] < 4:
        raise ValueError(f"surface: vertices must have shape (n >= 4, 3), got {v.shape}")
    if not np.all(np.isfinite(v)):
        raise ValueError("surface: vertices must be finite")
    if f.ndim != 2 or f.shape[1] != 3 or f.shape[0] < 4 or not np.issubdtype(f.dtype, np.integer):
        raise ValueError(f"surface: faces must be an (m >= 4, 3) integer array, got {f.shape}")
    if f.min() < 0 or f.max() >= v.shape[0]:
        raise ValueError("surface: face indices out of range")
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    _, counts = np.unique(e, axis=0, return_counts=True)
    if np.any(counts != 2):
        raise ValueError(
            f"surface: not closed — {int(np.sum(counts != 2))} edge(s) are not shared by exactly "
            "two faces; a solid needs a watertight surface"
        )
    return v, f.astype(np.int64)


def cut_surface(vertices, faces, point, normal) -> tuple[np.ndarray, np.ndarray, list]:
    """Split a closed triangle surface along a plane: returns (vertices, faces, loops) where the
    new vertices lie on the plane, no face crosses it, and ``loops`` are the closed vertex
    cycles of the section (each the boundary of one internal facet). ValueError if the plane
    passes within a relative 1e-9 of a vertex (move it) or misses the surface."""
    v = np.asarray(vertices, dtype=float)
    f = np.asarray(faces, dtype=np.int64)
    n = np.asarray(normal, dtype=float)
    nn = np.linalg.norm(n)
    if n.shape != (3,) or not np.isfinite(nn) or nn == 0:
        raise ValueError(f"normal: must be a non-zero 3-vector, got {normal!r}")
    n = n / nn
    p0 = np.asarray(point, dtype=float)
    if p0.shape != (3,) or not np.all(np.isfinite(p0)):
        raise ValueError(f"point: must be a finite 3-vector, got {point!r}")
    s = (v - p0) @ n
    scale = float(np.ptp(v, axis=0).max())
    if np.any(np.abs(s) <= 1e-9 * scale):
        raise ValueError(
            "point: the cutting plane passes through a surface vertex; shift it slightly"
        )
    if s.min() > 0 or s.max() < 0:
        raise ValueError("point: the cutting plane does not cross the surface")
    verts = [row for row in v]
    edge_point: dict = {}

    def cross(a, b):
        key = (min(a, b), max(a, b))
        if key not in edge_point:
            t = s[a] / (s[a] - s[b])
            x = v[a] + t * (v[b] - v[a])
            x = x - ((x - p0) @ n) * n  # exactly on the plane up to rounding
            edge_point[key] = len(verts)
            verts.append(x)
        return edge_point[key]

    out = []
    segments = []
    pos = s > 0
    for tri in f:
        side = pos[tri]
        if side.all() or not side.any():
            out.append(tri)
            continue
        # rotate (orientation-preserving) so that the lone vertex comes first
        if side.sum() == 1:
            lone = int(np.nonzero(side)[0][0])
        else:
            lone = int(np.nonzero(~side)[0][0])
        a, b, c = (int(tri[(lone + k) % 3]) for k in range(3))
        pab, pac = cross(a, b), cross(a, c)
        out += [(a, pab, pac), (pab, b, c), (pab, c, pac)]
        segments.append((pab, pac))
    # order the section's segments into closed loops
    adj: dict = {}
    for a, b in segments:
        adj.setdefault(a, []).append(b)
        adj.setdefault(b, []).append(a)
    if any(len(x) != 2 for x in adj.values()):
        raise ValueError("surface: the section is not a set of simple closed curves")
    loops, seen = [], set()
    for start in adj:
        if start in seen:
            continue
        loop, prev, cur = [start], None, start
        seen.add(start)
        while True:
            nxt = adj[cur][0] if adj[cur][0] != prev else adj[cur][1]
            if nxt == start:
                break
            loop.append(nxt)
            seen.add(nxt)
            prev, cur = cur, nxt
        loops.append(loop)
    return np.array(verts), np.array(out, dtype=np.int64), loops


class HalfSpace:
    """The region (x − point) · normal ≤ 0 (boundary included, to a relative 1e-9): a
    callable ``region(x) -> bool mask`` on points of shape (3, n), usable as a volume support
    (``Dirichlet(region=...)``), a measuring region and a cut (``SolidDomain(cuts=...)``).

    Examples
    --------
    >>> import numpy as np
    >>> root = HalfSpace(point=(0.05, 0, 0), normal=(1, 0, 0))  # x <= 0.05
    >>> root(np.array([[0.0, 0.1], [0, 0], [0, 0]])).tolist()
    [True, False]
    """

    def __init__(self, point, normal, *, tol: float = 1e-9) -> None:
        p = np.asarray(point, dtype=float)
        n = np.asarray(normal, dtype=float)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise ValueError(f"point: must be a finite 3-vector, got {point!r}")
        nn = float(np.linalg.norm(n)) if n.shape == (3,) else 0.0
        if not (np.isfinite(nn) and nn > 0):
            raise ValueError(f"normal: must be a non-zero finite 3-vector, got {normal!r}")
        self.point = p
        self.normal = n / nn
        self.tol = float(tol) * max(1.0, float(np.abs(p).max()))

    def __call__(self, x) -> np.ndarray:
        x = np.asarray(x, dtype=float)
        if x.ndim != 2 or x.shape[0] != 3:
            raise ValueError(f"x: points must have shape (3, n), got {x.shape}")
        return (x - self.point[:, None]).T @ self.normal <= self.tol

    def rows(self, x) -> np.ndarray:
        """The same mask for points given as rows, shape (n, 3) (particle positions)."""
        return self(np.asarray(x, dtype=float).T)

    def __repr__(self) -> str:
        return f"HalfSpace(point={self.point.tolist()}, normal={self.normal.tolist()})"


def tetrahedralize(
    surface,
    *,
    edge_length: float | None = None,
    max_volume: float | None = None,
    quality: float = 2.0,
    cuts: Sequence[HalfSpace] = (),
) -> skfem.MeshTet:
    """Quality tetrahedral mesh of the solid bounded by a closed triangle surface (TetGen).

    Parameters
    ----------
    surface : trimesh.Trimesh or (vertices, faces)
        Closed, consistently oriented surface.
    edge_length : float, optional
        Target edge length ℓ (m): sets the volume bound ℓ³/(6√2) of a regular tetrahedron.
    max_volume : float, optional
        The volume bound directly (m³); exclusive with ``edge_length``. With neither, only the
        quality criterion refines.
    quality : float, optional
        Largest radius–edge ratio (TetGen ``q``; ≥ 1.1, default 2.0).
    cuts : sequence of HalfSpace, optional
        Planes the mesh conforms to: the surface is split along each (:func:`cut_surface`) and
        each section enters the PLC as an internal facet, so that no element crosses the plane.
        Planes must not cross one another's sections inside the solid (parallel ones never do).

    Returns
    -------
    skfem.MeshTet
        Linear tetrahedra; the surface's vertices come first, in their order.

    Raises
    ------
    ValueError
        For a bad surface (:func:`surface_arrays`), sizes or quality, or when TetGen fails
        (self-intersecting surface).
    """
    from meshpy.tet import MeshInfo, Options, build

    v, f = surface_arrays(surface)
    if edge_length is not None and max_volume is not None:
        raise ValueError("edge_length, max_volume: give one of them, not both")
    if edge_length is not None:
        ell = float(edge_length)
        if not (np.isfinite(ell) and ell > 0):
            raise ValueError(f"edge_length: must be finite and > 0, got {edge_length!r}")
        max_volume = ell**3 / (6.0 * np.sqrt(2.0))
    if max_volume is not None:
        max_volume = float(max_volume)
        if not (np.isfinite(max_volume) and max_volume > 0):
            raise ValueError(f"max_volume: must be finite and > 0, got {max_volume!r}")
    q = float(quality)
    if not (np.isfinite(q) and q >= 1.1):
        raise ValueError(f"quality: radius-edge ratio must be >= 1.1 (TetGen), got {quality!r}")
    cuts = list(cuts)
    sections: list = []
    for k, hs in enumerate(cuts):
        if not isinstance(hs, HalfSpace):
            raise ValueError(f"cuts: entry {k} must be a HalfSpace, got {type(hs).__name__}")
        # an earlier section's edges must not cross this plane (parallel planes never do)
        for loops in sections:
            for lp in loops:
                side = (v[lp] - hs.point) @ hs.normal
                if side.min() < 0 < side.max():
                    raise ValueError(f"cuts: plane {k} crosses the section of an earlier cut")
        v, f, loops = cut_surface(v, f, hs.point, hs.normal)
        sections.append(loops)
    facets = [list(map(int, t)) for t in f]
    for loops in sections:
        facets += [list(map(int, lp)) for lp in loops]
    info = MeshInfo()
    info.set_points(v.tolist())
    info.set_facets(facets)
    try:
        out = build(info, options=Options(f"pq{q:g}"), max_volume=max_volume)
    except RuntimeError as exc:  # TetGen reports self-intersections etc. this way
        raise ValueError(f"surface: TetGen could not mesh it ({exc})") from None
    p = np.array(out.points, dtype=float)
    t = np.array(out.elements, dtype=np.int64)
    if t.size == 0:
        raise ValueError("surface: TetGen produced no tetrahedra (is the surface closed?)")
    return skfem.MeshTet(np.ascontiguousarray(p.T), np.ascontiguousarray(t.T))


class SolidDomain(Domain):
    """The solid bounded by a closed surface mesh, tetrahedralised by TetGen.

    Parameters
    ----------
    surface : trimesh.Trimesh or (vertices, faces)
        The object's closed surface.
    edge_length, max_volume, quality
        Passed to :func:`tetrahedralize`.
    cuts : sequence of HalfSpace, optional
        Planes the mesh must conform to (see :func:`tetrahedralize`): give the supports'
        half-spaces so that a volume support ends exactly at its plane.

    Attributes
    ----------
    surface_volume : float
        Volume enclosed by the surface (divergence theorem), which the mesh's volume matches.
    meshing_seconds : float
        Wall time TetGen took.
    """

    def __init__(
        self,
        surface,
        *,
        edge_length: float | None = None,
        max_volume: float | None = None,
        quality: float = 2.0,
        cuts: Sequence[HalfSpace] = (),
    ) -> None:
        t0 = time.perf_counter()
        mesh = tetrahedralize(
            surface, edge_length=edge_length, max_volume=max_volume, quality=quality, cuts=cuts
        )
        self.meshing_seconds = time.perf_counter() - t0
        super().__init__(mesh, kind="tetgen")
        v, f = surface_arrays(surface)
        a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
        self.surface_volume = float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)
        self.edge_length = edge_length
        self.quality = float(quality)

    def describe(self) -> dict:
        d = super().describe()
        d.update(
            edge_length=self.edge_length,
            quality=self.quality,
            meshing_seconds=self.meshing_seconds,
        )
        return d


def _region_mask(region: Region, x: np.ndarray) -> np.ndarray:
    mask = np.asarray(region(x))
    if mask.shape != (x.shape[1],) or mask.dtype != bool:
        raise ValueError(
            f"region: must return a boolean mask of shape ({x.shape[1]},) for points of shape "
            f"{x.shape}, got {mask.dtype} {mask.shape}"
        )
    return mask


def _region_quadrature(model, region: Region):
    mb = model.mass_basis
    x = mb.global_coordinates().value  # (3, nel, nqp)
    mask = _region_mask(region, x.reshape(3, -1)).reshape(x.shape[1:])
    w = mb.dx * mask
    if not np.any(w > 0):
        raise ValueError("region: contains no quadrature point of the mesh")
    return mb, w


def region_volume(model, region: Region) -> float:
    """Volume (m³) of the part of the solid where ``region(x)`` holds (quadrature points of
    the mass basis; converges under refinement, exact for regions made of whole elements)."""
    _, w = _region_quadrature(model, region)
    return float(w.sum())


def region_average(model, u: np.ndarray, region: Region) -> np.ndarray:
    """Volume average (1/V_R) ∫_R u dV of the displacement over a region, shape (3,).

    Parameters
    ----------
    model : FemModel
        The discretisation.
    u : numpy.ndarray
        Displacement DOF vector.
    region : callable
        ``region(x) -> bool mask`` of points ``x`` of shape (3, n) (reference coordinates).
    """
    mb, w = _region_quadrature(model, region)
    uq = mb.interpolate(u).value  # (3, nel, nqp)
    return np.sum(uq * w, axis=(1, 2)) / np.sum(w)
