"""Domains for the FEM reference: boxes (beams), voxel occupancies and arbitrary skfem meshes.

Every domain wraps a *linear-geometry* :mod:`skfem` mesh (``MeshTet1`` or ``MeshHex1``) and
offers named boundary selectors, so that loads and constraints are written the same way for a
beam and for the voxel solid that the particle sampler produces:

``"x_min"``, ``"x_max"``, ``"y_min"``, ``"y_max"``, ``"z_min"``, ``"z_max"``
    the boundary facets that lie in the corresponding plane of the domain's bounding box
    (for a cantilever: ``"x_min"`` is the clamped face, ``"x_max"`` the free, loaded face);
a callable ``f(x) -> bool``
    boundary facets whose midpoints ``x`` (shape ``(3, n)``) satisfy ``f``;
an integer array
    explicit boundary facet indices.

Meshing
-------
* :class:`BoxDomain` — ``MeshTet.init_tensor`` (each cube of a tensor grid split into six
  tetrahedra around its main diagonal, a conforming Kuhn-type split) or ``MeshHex.init_tensor``.
* :class:`VoxelDomain` — the union of the occupied cubes of a boolean array ``occ[i, j, k]``
  with cell side ``spacing`` and corner ``origin``: cell ``(i, j, k)`` covers
  ``origin + spacing * ([i, i+1] x [j, j+1] x [k, k+1])``. The tensor mesh of the bounding grid
  is restricted to the elements whose centroid falls in an occupied cell, which keeps one node
  per grid point (shared nodes merged by construction) and the conforming split.
* :class:`MeshDomain` — any ``MeshTet1``/``MeshHex1`` built elsewhere (after validation).

Validation (:func:`check_mesh`) rejects zero-volume (degenerate) elements and inverted ones:
for tetrahedra, the two elements sharing an interior face must lie on opposite sides of it
(skfem does not impose one orientation on tetrahedra, so the sign of one Jacobian alone says
nothing); for hexahedra, the Jacobian determinant at the eight corners must have one sign over
the whole mesh.

References
----------
Gustafsson, T. & McBain, G. D. (2020). scikit-fem: A Python package for finite element
assembly. *Journal of Open Source Software* 5(52), 2369.
"""

from __future__ import annotations

from typing import Callable, Sequence, Union

import numpy as np
import skfem

__all__ = [
    "FACE_NAMES",
    "Selector",
    "Domain",
    "BoxDomain",
    "VoxelDomain",
    "MeshDomain",
    "check_mesh",
    "element_for",
]

FACE_NAMES = ("x_min", "x_max", "y_min", "y_max", "z_min", "z_max")

Selector = Union[str, Callable[[np.ndarray], np.ndarray], np.ndarray, Sequence[int]]

_CELLS = ("tet", "hex")


def element_for(cell: str, order: int) -> skfem.ElementVector:
    """Return the vector-valued Lagrange element for a cell type and polynomial order.

    Parameters
    ----------
    cell : {"tet", "hex"}
        Cell type of the mesh.
    order : {1, 2}
        Polynomial order: ``1`` gives P1 tetrahedra / trilinear Q1 hexahedra (both lock in
        bending, see docs/fem.md), ``2`` gives 10-node P2 tetrahedra / 27-node Q2 hexahedra.

    Returns
    -------
    skfem.ElementVector
        The element for the three displacement components.

    Raises
    ------
    ValueError
        For an unknown cell type or order.
    """
    if order not in (1, 2):
        raise ValueError(f"order must be 1 (linear) or 2 (quadratic), got {order!r}")
    if cell == "tet":
        base = skfem.ElementTetP1() if order == 1 else skfem.ElementTetP2()
    elif cell == "hex":
        base = skfem.ElementHex1() if order == 1 else skfem.ElementHex2()
    else:
        raise ValueError(f"cell must be one of {_CELLS}, got {cell!r}")
    return skfem.ElementVector(base)


def _cell_of(mesh: skfem.Mesh) -> str:
    if isinstance(mesh, skfem.MeshTet1) and type(mesh).__name__ == "MeshTet1":
        return "tet"
    if isinstance(mesh, skfem.MeshHex1) and type(mesh).__name__ == "MeshHex1":
        return "hex"
    raise ValueError(
        f"unsupported mesh type {type(mesh).__name__}: the FEM reference takes linear-geometry "
        "MeshTet1 or MeshHex1 meshes"
    )


def check_mesh(mesh: skfem.Mesh, rtol: float = 1e-10) -> None:
    """Raise :class:`ValueError` if the mesh has zero-volume or inverted elements.

    Parameters
    ----------
    mesh : skfem.MeshTet1 or skfem.MeshHex1
        The mesh to check.
    rtol : float, optional
        An element whose volume is below ``rtol * (longest edge)**3`` counts as zero-volume.

    Raises
    ------
    ValueError
        Naming the first offending element and the reason.
    """
    cell = _cell_of(mesh)
    p, t = mesh.p, mesh.t
    if p.shape[0] != 3:
        raise ValueError(f"mesh points must be 3-D, got shape {p.shape}")
    if t.shape[1] == 0:
        raise ValueError("mesh has no elements")
    if not np.all(np.isfinite(p)):
        raise ValueError("mesh has non-finite node coordinates")
    edges = mesh.edges
    elen = np.linalg.norm(p[:, edges[0]] - p[:, edges[1]], axis=0)
    longest = np.max(elen[mesh.t2e], axis=0)  # per element
    if cell == "tet":
        a, b, c, d = (p[:, t[i]] for i in range(4))
        vol = np.einsum("ij,ij->j", np.cross(b - a, c - a, axis=0), d - a) / 6.0
        bad = np.nonzero(np.abs(vol) <= rtol * longest**3)[0]
        if bad.size:
            raise ValueError(
                f"mesh has {bad.size} zero-volume (degenerate) element(s), first: element "
                f"{bad[0]} with nodes {t[:, bad[0]].tolist()}"
            )
        # inverted elements: both elements at an interior face on the same side of it
        f2t = mesh.f2t
        interior = np.nonzero(f2t[1] >= 0)[0]
        fac = mesh.facets[:, interior]
        fa, fb, fc = (p[:, fac[i]] for i in range(3))
        normal = np.cross(fb - fa, fc - fa, axis=0)
        side = []
        for k in range(2):
            tt = t[:, f2t[k, interior]]
            opp = tt.sum(axis=0) - fac.sum(axis=0)  # the vertex not on the face
            side.append(np.einsum("ij,ij->j", normal, p[:, opp] - fa))
        folded = np.nonzero(side[0] * side[1] >= 0)[0]
        if folded.size:
            f = interior[folded[0]]
            raise ValueError(
                f"mesh has inverted (folded) elements: elements {f2t[0, f]} and {f2t[1, f]} lie "
                f"on the same side of their shared face ({folded.size} such face(s))"
            )
    else:
        corners = np.array(
            [[i, j, k] for i in (0.0, 1.0) for j in (0.0, 1.0) for k in (0.0, 1.0)]
        ).T
        det = mesh.mapping().detDF(corners)  # (nel, 8)
        scale = longest[:, None] ** 3
        bad = np.nonzero(np.any(np.abs(det) <= rtol * scale, axis=1))[0]
        if bad.size:
            raise ValueError(
                f"mesh has {bad.size} zero-volume (degenerate) hexahedra, first: element {bad[0]}"
            )
        pos = np.all(det > 0, axis=1)
        neg = np.all(det < 0, axis=1)
        mixed = np.nonzero(~(pos | neg))[0]
        if mixed.size:
            raise ValueError(
                f"mesh has {mixed.size} inverted (tangled) hexahedra, first: element {mixed[0]}"
            )
        if pos.any() and neg.any():
            minority = np.nonzero(neg if pos.sum() >= neg.sum() else pos)[0]
            raise ValueError(
                f"mesh has {minority.size} inverted hexahedra (Jacobian of the opposite sign), "
                f"first: element {minority[0]}"
            )


class Domain:
    """Base class: a solid occupying a linear skfem mesh, with named boundary selectors.

    Parameters
    ----------
    mesh : skfem.MeshTet1 or skfem.MeshHex1
        The (validated) mesh.
    kind : str
        A short label (``"box"``, ``"voxel"``, ``"mesh"``).

    Attributes
    ----------
    mesh : skfem.Mesh
        The mesh.
    cell : {"tet", "hex"}
        Its cell type.
    """

    def __init__(self, mesh: skfem.Mesh, kind: str = "mesh") -> None:
        self.cell = _cell_of(mesh)
        check_mesh(mesh)
        self.mesh = mesh
        self.kind = kind
        self._facet_cache: dict = {}

    # ------------------------------------------------------------------ geometry
    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Bounding box ``(lower, upper)`` of the domain, each of shape ``(3,)``."""
        return self.mesh.p.min(axis=1), self.mesh.p.max(axis=1)

    @property
    def extent(self) -> np.ndarray:
        """Edge lengths of the bounding box, shape ``(3,)``."""
        lo, hi = self.bounds
        return hi - lo

    @property
    def volume(self) -> float:
        """Volume of the solid (m³)."""
        basis = skfem.Basis(
            self.mesh, skfem.ElementTetP0() if self.cell == "tet" else skfem.ElementHex0()
        )
        return float(np.sum(basis.dx))

    # ------------------------------------------------------------------ selectors
    def facets(self, where: Selector) -> np.ndarray:
        """Boundary facet indices selected by ``where``.

        Parameters
        ----------
        where : str, callable or array of int
            A face name from :data:`FACE_NAMES`, a predicate on facet midpoints (shape
            ``(3, n)``), or explicit boundary facet indices.

        Returns
        -------
        numpy.ndarray
            Sorted ``int32`` facet indices (non-empty).

        Raises
        ------
        ValueError
            If the name is unknown or nothing matches.
        """
        if isinstance(where, str):
            if where not in FACE_NAMES:
                raise ValueError(f"unknown boundary name {where!r}; use one of {FACE_NAMES}")
            if where in self._facet_cache:
                return self._facet_cache[where]
            axis = "xyz".index(where[0])
            lo, hi = self.bounds
            plane = lo[axis] if where.endswith("min") else hi[axis]
            tol = 1e-9 * max(float(np.max(self.extent)), 1e-300)
            bnd = self.mesh.boundary_facets()
            coords = self.mesh.p[axis, self.mesh.facets[:, bnd]]
            sel = bnd[np.all(np.abs(coords - plane) <= tol, axis=0)]
            out = np.sort(sel).astype(np.int32)
            self._facet_cache[where] = out
        elif callable(where):
            out = np.sort(self.mesh.facets_satisfying(where, boundaries_only=True))
        else:
            out = np.unique(np.asarray(where, dtype=np.int32))
            bnd = set(self.mesh.boundary_facets().tolist())
            if not all(int(f) in bnd for f in out):
                raise ValueError("explicit facet indices must all be boundary facets")
        if out.size == 0:
            raise ValueError(f"no boundary facets match {where!r}")
        return out

    def face_nodes(self, where: Selector) -> np.ndarray:
        """Mesh vertex indices on the selected boundary facets."""
        return np.unique(self.mesh.facets[:, self.facets(where)])

    def describe(self) -> dict:
        """A JSON-friendly summary of the domain."""
        lo, hi = self.bounds
        return {
            "kind": self.kind,
            "cell": self.cell,
            "elements": int(self.mesh.t.shape[1]),
            "vertices": int(self.mesh.p.shape[1]),
            "bounds": [lo.tolist(), hi.tolist()],
        }

    def __repr__(self) -> str:
        d = self.describe()
        return f"{type(self).__name__}({d['cell']}, {d['elements']} elements)"


def _tensor_mesh(xs: np.ndarray, ys: np.ndarray, zs: np.ndarray, cell: str) -> skfem.Mesh:
    if cell == "tet":
        return skfem.MeshTet.init_tensor(xs, ys, zs)
    if cell == "hex":
        return skfem.MeshHex.init_tensor(xs, ys, zs)
    raise ValueError(f"cell must be one of {_CELLS}, got {cell!r}")


class BoxDomain(Domain):
    """A rectangular box ``[0, L] x [-b/2, b/2] x [-h/2, h/2]`` (by default), meshed as a grid.

    Parameters
    ----------
    length, width, height : float
        Edge lengths L (along x, the beam axis), b (along y) and h (along z, gravity), in m.
    resolution : int, optional
        Elements across the smaller of width and height; the other directions get as many
        elements as keep the grid cells closest to cubes. Default 2.
    divisions : (int, int, int), optional
        Explicit element counts ``(nx, ny, nz)``; overrides ``resolution``.
    cell : {"tet", "hex"}, optional
        Tetrahedra (six per grid cell, default) or hexahedra.
    origin : (float, float, float), optional
        The corner with the smallest coordinates; default ``(0, -b/2, -h/2)`` so that the beam
        axis is the x axis.

    Raises
    ------
    ValueError
        For non-positive sizes or divisions.
    """

    def __init__(
        self,
        length: float,
        width: float,
        height: float,
        resolution: int = 2,
        divisions: Sequence[int] | None = None,
        cell: str = "tet",
        origin: Sequence[float] | None = None,
    ) -> None:
        for name, v in (("length", length), ("width", width), ("height", height)):
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive finite number, got {v!r}")
        size = np.array([length, width, height], dtype=float)
        if divisions is None:
            if int(resolution) != resolution or resolution < 1:
                raise ValueError(f"resolution must be a positive integer, got {resolution!r}")
            hcell = min(width, height) / int(resolution)
            divisions = [max(1, int(round(s / hcell))) for s in size]
        divisions = [int(n) for n in divisions]
        if len(divisions) != 3 or min(divisions) < 1:
            raise ValueError(f"divisions must be three positive integers, got {divisions!r}")
        if origin is None:
            origin = (0.0, -width / 2.0, -height / 2.0)
        origin = np.asarray(origin, dtype=float)
        axes = [origin[i] + np.linspace(0.0, size[i], divisions[i] + 1) for i in range(3)]
        super().__init__(_tensor_mesh(*axes, cell), kind="box")
        self.length, self.width, self.height = float(length), float(width), float(height)
        self.divisions = tuple(divisions)
        self.origin = origin

    def describe(self) -> dict:
        d = super().describe()
        d.update(size=[self.length, self.width, self.height], divisions=list(self.divisions))
        return d


class VoxelDomain(Domain):
    """The union of the occupied cubes of a voxel occupancy array.

    Parameters
    ----------
    occupancy : array_like of bool, shape (nx, ny, nz)
        ``occupancy[i, j, k]`` is true where cell ``(i, j, k)`` is solid.
    spacing : float or (float, float, float)
        Cell side(s) in m.
    origin : (float, float, float), optional
        Coordinates of the corner of cell ``(0, 0, 0)`` with the smallest coordinates.
    cell : {"tet", "hex"}, optional
        Split each cube into six tetrahedra (default) or keep it as one hexahedron.
    allow_disconnected : bool, optional
        By default, an occupancy whose solid falls into several pieces (cells connected only
        through faces count as one piece) raises :class:`ValueError`: a piece touching neither
        constraint would make the stiffness singular, and cubes meeting only at an edge or a
        corner form a hinge.

    Raises
    ------
    ValueError
        For an empty or non-3-D occupancy, bad spacing, or a disconnected solid.

    Examples
    --------
    >>> import numpy as np
    >>> occ = np.ones((8, 2, 2), dtype=bool)
    >>> dom = VoxelDomain(occ, spacing=0.01)
    >>> dom.describe()["elements"]
    192
    """

    def __init__(
        self,
        occupancy,
        spacing,
        origin: Sequence[float] = (0.0, 0.0, 0.0),
        cell: str = "tet",
        allow_disconnected: bool = False,
    ) -> None:
        occ = np.asarray(occupancy)
        if occ.ndim != 3:
            raise ValueError(f"occupancy must be a 3-D array, got shape {occ.shape}")
        occ = occ.astype(bool)
        if not occ.any():
            raise ValueError("occupancy has no occupied cell")
        h = np.broadcast_to(np.asarray(spacing, dtype=float), (3,)).copy()
        if not np.all(np.isfinite(h) & (h > 0)):
            raise ValueError(f"spacing must be positive, got {spacing!r}")
        origin = np.asarray(origin, dtype=float)
        if origin.shape != (3,):
            raise ValueError(f"origin must have three coordinates, got {origin!r}")
        if not allow_disconnected:
            from scipy import ndimage

            _, npieces = ndimage.label(occ)  # face (6-) connectivity
            if npieces != 1:
                raise ValueError(
                    f"occupancy forms {npieces} separate pieces (face connectivity); the FEM "
                    "reference needs one connected solid (pass allow_disconnected=True to "
                    "override)"
                )
        axes = [origin[i] + h[i] * np.arange(occ.shape[i] + 1) for i in range(3)]
        full = _tensor_mesh(*axes, cell)
        centroid = full.p[:, full.t].mean(axis=1)
        idx = np.floor((centroid - origin[:, None]) / h[:, None]).astype(int)
        for i in range(3):
            np.clip(idx[i], 0, occ.shape[i] - 1, out=idx[i])
        keep = np.nonzero(occ[idx[0], idx[1], idx[2]])[0]
        mesh = full.restrict(keep, skip_boundaries=True, skip_subdomains=True)
        super().__init__(mesh, kind="voxel")
        self.occupancy = occ
        self.spacing = h
        self.origin = origin

    def describe(self) -> dict:
        d = super().describe()
        d.update(
            shape=list(self.occupancy.shape),
            occupied=int(self.occupancy.sum()),
            spacing=self.spacing.tolist(),
            origin=self.origin.tolist(),
        )
        return d


class MeshDomain(Domain):
    """Wrap an existing linear ``MeshTet1``/``MeshHex1`` (validated with :func:`check_mesh`).

    Parameters
    ----------
    mesh : skfem.MeshTet1 or skfem.MeshHex1
        The mesh.

    Raises
    ------
    ValueError
        If the mesh type is unsupported or it has zero-volume or inverted elements.
    """

    def __init__(self, mesh: skfem.Mesh) -> None:
        super().__init__(mesh, kind="mesh")
