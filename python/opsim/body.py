"""Bodies: particles, their groups and solver settings, before they enter a :class:`World`.

A body is a description (numpy arrays); :meth:`opsim.World.add_body` validates it and copies it
into the engine. Build one from a box lattice (:meth:`Body.box`) or from given points
(:meth:`Body.from_points`); meshes come through :mod:`opsim.geometry`.

Implicit groups [OP11]: one per particle, the particle and its neighbours in a connectivity
graph. By default the graph links particles closer than ``group_radius``; on a cubic lattice of
spacing h, radius h gives 7-member groups, √2 h 19 and √3 h 27 (the default, 1.75 h).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from . import _opsim
from ._validate import (
    in_range,
    integer,
    nonnegative,
    points,
    positive,
    real_array,
    stiffness,
    vector,
)
from .material import Material

_MODES = ("rigid", "linear", "quadratic")


#: Most particles a body may have (about 12 GiB of engine state).
MAX_PARTICLES = 20_000_000


@dataclass
class Plasticity:
    """Plastic creep of rest shapes ([SM05] §4.4), thresholds on ‖S − I‖_F."""

    yield_: float = 0.1
    creep: float = 1.0
    max: float = 0.5

    def __post_init__(self):
        for name in ("yield_", "creep", "max"):
            setattr(self, name, nonnegative(getattr(self, name), f"plasticity.{name}"))


@dataclass
class Body:
    """A soft body: particles, groups and settings.

    Attributes
    ----------
    positions : (n, 3) rest positions in m (also the initial positions).
    masses : (n,) kg; 0 pins a particle.
    radii : (n, 3) ellipsoid radii (a, b, c) in m.
    orientations : (n, 4) rest orientations (x, y, z, w) or None for the identity.
    oriented : particles carry orientation and ellipsoid terms (Oriented Particles).
    edges : (m, 2) connectivity for implicit groups, or None when ``groups`` is given.
    groups : explicit groups (lists of particle indices), or None.
    mode, beta : goal mode ("rigid", "linear", "quadratic") and its blend β.
    alpha : (n,) stiffness α in [0, 1] of plain OP.
    pinned : (n,) bool.
    plasticity : :class:`Plasticity` or None.
    spacing : lattice spacing in m when known (used by calibration and the physical solver).
    stiffness_k : spring stiffness k per unit mass (1/s², > 0) of the physical integrator, a
        scalar or one value per group; None keeps the engine default (1e4).
    group_radius : radius (m) the implicit groups were built with, when known (a material
        computes its stencil from it).
    material : an :class:`opsim.Material` that :meth:`opsim.World.add_body` sets the solver
        parameters from (:meth:`opsim.Material.attach`), or None.
    mesh : the surface the particles fill (a ``trimesh.Trimesh``; bodies from meshes), for
        skinning.
    sampling : how the particles were placed (:class:`opsim.geometry.sampling.Sampling`;
        bodies from meshes).
    contact : takes part in particle–particle contact (with other bodies and itself); planes
        and colliders act on it either way.
    lattice : (n, 3) integer lattice sites of the particles when they were sampled on a
        lattice (:meth:`box`, lattice sampling in :meth:`from_mesh`), or None. The engine then
        sums the groups as box sums over that lattice even where the positions are not on
        axis-aligned lattice levels (a turned box, cut cells' particles at their centroids),
        when the groups are exactly the sites' 3×3×3 stencils; the same results up to the order
        of the sums (docs/engine.md, *Lattice path*).
    """

    positions: np.ndarray
    masses: np.ndarray
    radii: np.ndarray
    orientations: np.ndarray | None = None
    oriented: bool = True
    edges: np.ndarray | None = None
    groups: list | None = None
    mode: str = "rigid"
    beta: float = 0.0
    alpha: np.ndarray | None = None
    pinned: np.ndarray | None = None
    plasticity: Plasticity | None = None
    spacing: float | None = None
    name: str = "body"
    stiffness_k: float | np.ndarray | None = None
    group_radius: float | None = None
    material: Material | None = None
    mesh: Any = field(default=None, repr=False)
    sampling: Any = field(default=None, repr=False)
    contact: bool = True
    lattice: np.ndarray | None = field(default=None, repr=False)

    def __post_init__(self):
        self.validate()

    def validate(self) -> Body:
        """Check (and normalise) every field; ValueError naming the first bad one. A Body is
        mutable, so :meth:`opsim.World.add_body` checks it again. Returns self."""
        self.positions = points(self.positions, "positions")
        n = self.n
        if n == 0:
            raise ValueError("positions: a body needs at least one particle")
        if n > MAX_PARTICLES:
            raise ValueError(f"positions: {n:,} particles is more than {MAX_PARTICLES:,}")
        self.oriented = bool(self.oriented)
        if not isinstance(self.contact, (bool, np.bool_)):
            raise ValueError(f"contact: expected True or False, got {self.contact!r}")
        self.contact = bool(self.contact)
        self.masses = vector(self.masses, "masses", n)
        if np.any(self.masses < 0):
            raise ValueError("masses: must be >= 0 (0 pins a particle)")
        if not np.any(self.masses > 0):
            raise ValueError("masses: all masses are zero")
        self.radii = _radii(self.radii, n)
        if np.any(self.radii < 0) or (self.oriented and np.any(self.radii <= 0)):
            raise ValueError("radii: must be > 0 for oriented particles (>= 0 otherwise)")
        if self.orientations is not None:
            self.orientations = points(self.orientations, "orientations", n, cols=4)
        if not isinstance(self.mode, str) or self.mode not in _MODES:
            raise ValueError(f"mode: unknown mode {self.mode!r}; expected one of {_MODES}")
        self.beta = in_range(self.beta, "beta", 0.0, 1.0)
        self.alpha = vector(1.0 if self.alpha is None else self.alpha, "alpha", n)
        if np.any((self.alpha < 0) | (self.alpha > 1)):
            raise ValueError("alpha: stiffness must lie in [0, 1]")
        self.pinned = (
            np.zeros(n, bool) if self.pinned is None else np.asarray(self.pinned, bool).copy()
        )
        if self.pinned.shape != (n,):
            raise ValueError(f"pinned: expected {n} flags, got shape {self.pinned.shape}")
        if (self.edges is None) == (self.groups is None):
            raise ValueError("groups: give exactly one of edges (implicit) or groups (explicit)")
        if self.edges is not None:
            e = _indices(self.edges, "edges", n)
            if e.size == 0:
                e = e.reshape(0, 2)
            if e.ndim != 2 or e.shape[1] != 2:
                raise ValueError(f"edges: expected shape (m, 2), got {e.shape}")
            self.edges = np.ascontiguousarray(e)
        else:
            if isinstance(self.groups, np.ndarray):
                self.groups = list(self.groups)
            if not isinstance(self.groups, (list, tuple)) or len(self.groups) == 0:
                raise ValueError("groups: expected a non-empty list of particle index lists")
            out = []
            for k, g in enumerate(self.groups):
                idx = _indices(g, f"groups[{k}]", n)
                if idx.ndim != 1 or idx.size == 0:
                    raise ValueError(f"groups[{k}]: expected a non-empty list of indices")
                out.append(idx.tolist())
            self.groups = out
        if self.stiffness_k is not None:
            self.stiffness_k = stiffness(self.stiffness_k, "stiffness_k", self.num_groups)
            if isinstance(self.stiffness_k, np.ndarray):
                self.stiffness_k = self.stiffness_k.copy()
        if self.plasticity is not None and not isinstance(self.plasticity, Plasticity):
            raise ValueError(
                f"plasticity: expected an opsim.Plasticity or None, got {self.plasticity!r}"
            )
        if self.plasticity is not None:
            self.plasticity.__post_init__()  # its fields may have been changed since
        if self.spacing is not None:
            self.spacing = positive(self.spacing, "spacing")
        if self.group_radius is not None:
            self.group_radius = positive(self.group_radius, "group_radius")
        if self.material is not None and not isinstance(self.material, Material):
            raise ValueError(
                f"material: expected an opsim.Material or None, got {type(self.material).__name__}"
            )
        if self.lattice is not None:
            lat = np.asarray(self.lattice)
            if lat.shape != (n, 3) or not np.issubdtype(lat.dtype, np.integer):
                raise ValueError(
                    f"lattice: expected integer sites of shape ({n}, 3), got "
                    f"{lat.dtype} of shape {lat.shape}"
                )
            span = lat.max(0) - lat.min(0)
            if np.any(span >= 2**30):
                raise ValueError(f"lattice: sites span {span.tolist()}, more than 2^30")
            self.lattice = lat.astype(np.int64)
        return self

    @property
    def n(self) -> int:
        """Number of particles."""
        return int(self.positions.shape[0])

    @property
    def mass(self) -> float:
        """Total mass (kg)."""
        return float(self.masses.sum())

    @property
    def num_groups(self) -> int:
        """Number of groups: one per particle (implicit) or the explicit ones."""
        return self.n if self.groups is None else len(self.groups)

    @property
    def voxels(self):
        """The voxel occupancy of a lattice-sampled mesh body (:class:`opsim.geometry.sampling.
        Voxels`), else None."""
        return getattr(self.sampling, "voxels", None)

    # --- construction -------------------------------------------------------------------
    @classmethod
    def from_points(
        cls,
        points_,
        *,
        masses=None,
        density: float | None = None,
        spacing: float | None = None,
        edges=None,
        group_radius: float | None = None,
        groups=None,
        radii=None,
        orientations=None,
        oriented: bool = True,
        mode: str = "rigid",
        beta: float = 0.0,
        alpha=1.0,
        plasticity: Plasticity | None = None,
        name: str = "body",
        stiffness_k=None,
    ) -> Body:
        """Body from given points.

        Masses default to ``density * spacing**3`` each (both required then). Groups: explicit
        ``groups``, or implicit from ``edges``, or implicit from a ``group_radius`` (default
        1.75 × spacing, i.e. 27 members on a cubic lattice). Radii default to spheres of
        radius spacing/2.
        """
        pts = points(points_, "points")
        n = pts.shape[0]
        if n == 0:
            raise ValueError("points: a body needs at least one particle")
        if masses is None:
            if density is None or spacing is None:
                raise ValueError("masses: give masses, or density and spacing")
            masses = np.full(n, positive(density, "density") * positive(spacing, "spacing") ** 3)
        if radii is None:
            if spacing is None:
                raise ValueError("radii: give radii, or a spacing (spheres of radius spacing/2)")
            radii = np.full((n, 3), 0.5 * positive(spacing, "spacing"))
        radius = None  # what the implicit groups are built from, when it is a radius
        if groups is None and edges is None:
            if group_radius is None:
                if spacing is None:
                    raise ValueError("group_radius: give edges, groups, group_radius or spacing")
                group_radius = 1.75 * spacing
            group_radius = positive(group_radius, "group_radius")
            edges = _opsim.radius_edges(pts, group_radius)
            if n > 1 and len(edges) == 0:
                raise ValueError(
                    f"group_radius: {group_radius:g} links no two particles "
                    f"(closest pair is farther apart); increase it"
                )
            if n > 1:
                linked = np.zeros(n, bool)
                linked[edges.ravel()] = True
                if not linked.all():
                    i = int(np.argmin(linked))
                    raise ValueError(
                        f"group_radius: {group_radius:g} leaves particle {i} "
                        f"at {pts[i].tolist()} without neighbours; increase it"
                    )
            radius = group_radius
        return cls(
            positions=pts,
            masses=masses,
            radii=radii,
            orientations=orientations,
            oriented=oriented,
            edges=edges,
            groups=groups,
            mode=mode,
            beta=beta,
            alpha=alpha,
            plasticity=plasticity,
            spacing=spacing,
            name=name,
            stiffness_k=stiffness_k,
            group_radius=radius,
        )

    @classmethod
    def box(
        cls,
        size=(1.0, 1.0, 1.0),
        *,
        spacing: float = 0.1,
        counts=None,
        origin=(0.0, 0.0, 0.0),
        density: float = 1000.0,
        group_radius: float | None = None,
        oriented: bool = True,
        mode: str = "rigid",
        beta: float = 0.0,
        alpha=1.0,
        plasticity: Plasticity | None = None,
        name: str = "box",
        stiffness_k=None,
    ) -> Body:
        """Cubic lattice filling a box.

        Each particle stands for a cell of side ``spacing``: a box of ``counts`` (nx, ny, nz)
        particles (default: ``round(size / spacing)``) occupies nx·h × ny·h × nz·h starting at
        ``origin`` (its lower corner), with particles at the cell centres. Masses are
        ``density * spacing**3``.
        """
        h = positive(spacing, "spacing")
        # Counts and their product in Python ints: numpy's int64 product wraps (2**33 · 2**31
        # is 0) and would slip past the size check.
        if counts is None:
            what = "spacing"
            size = vector(size, "size", 3, allow_scalar=False)
            if np.any(size <= 0):
                raise ValueError(f"size: expected three positive lengths, got {size.tolist()}")
            q = [float(v) / h for v in size]
            counts = [max(1, round(c)) if c <= MAX_PARTICLES else MAX_PARTICLES + 1 for c in q]
        else:
            what = "counts"
            if np.ndim(counts) != 1 or len(counts) != 3:
                raise ValueError(f"counts: expected three positive integers, got {counts!r}")
            counts = [integer(c, "counts", lo=1) for c in counts]
        total = math.prod(counts)
        if total > MAX_PARTICLES:
            raise ValueError(
                f"{what}: {total:,} particles (~{total * 600 / 2**30:.1f} GiB) is too many "
                f"(at most {MAX_PARTICLES:,})"
            )
        ax = [np.arange(c) * h + 0.5 * h for c in counts]
        g = np.stack(np.meshgrid(*ax, indexing="ij"), axis=-1).reshape(-1, 3)
        g = g + vector(origin, "origin", 3, allow_scalar=False)
        body = cls.from_points(
            g,
            density=density,
            spacing=h,
            group_radius=group_radius,
            oriented=oriented,
            mode=mode,
            beta=beta,
            alpha=alpha,
            plasticity=plasticity,
            name=name,
            stiffness_k=stiffness_k,
        )
        idx = [np.arange(c) for c in counts]
        body.lattice = np.stack(np.meshgrid(*idx, indexing="ij"), axis=-1).reshape(-1, 3)
        return body.validate()

    @classmethod
    def from_mesh(
        cls,
        mesh,
        *,
        spacing: float,
        density: float = 1000.0,
        group_radius: float | None = None,
        oriented: bool = True,
        fit_ellipsoids: bool = True,
        **options,
    ) -> Body:
        """Body filling a closed surface mesh: a path (OBJ, STL, PLY, glTF/GLB, or a volume
        mesh meshio reads), a ``trimesh.Trimesh`` or ``(vertices, faces)``.

        Particles on a cubic lattice of ``spacing`` (or blue noise, ``sampling="blue-noise"``),
        masses ``density`` × their volume, ellipsoids fitted to the surface, implicit groups
        of radius ``group_radius`` (default 1.75 × spacing). The checked surface and the
        sampling are kept in :attr:`mesh` and :attr:`sampling` (the voxel occupancy in
        :attr:`voxels`). All options (``repair``, ``sampling``,
        ``neighbors``, ``k``, ``mode``, ``beta``, ``alpha``, ...):
        :func:`opsim.geometry.body_from_mesh`.
        """
        from .geometry import body_from_mesh

        return body_from_mesh(
            mesh,
            spacing=spacing,
            density=density,
            group_radius=group_radius,
            oriented=oriented,
            fit_ellipsoids=fit_ellipsoids,
            **options,
        )

    # --- editing ------------------------------------------------------------------------
    def pin(self, which) -> Body:
        """Pin particles: a boolean mask, indices, or a function of the (n, 3) positions
        returning a mask. Returns self."""
        if callable(which):
            which = which(self.positions)
        w = np.asarray(which)
        mask = np.zeros(self.n, bool)
        if w.dtype == bool:
            if w.shape != (self.n,):
                raise ValueError(f"pin: mask must have shape ({self.n},), got {w.shape}")
            mask = w
        else:
            mask[_indices(w, "pin", self.n).ravel()] = True
        if not mask.any():
            raise ValueError("pin: selects no particle")
        self.pinned = self.pinned | mask
        return self

    def translated(self, offset) -> Body:
        """Copy moved rigidly by ``offset``."""
        off = vector(offset, "offset", 3, allow_scalar=False)
        return replace(self, positions=self.positions + off, pinned=self.pinned.copy())


def _radii(r, n: int) -> np.ndarray:
    """(n, 3) radii from a scalar, a (3,) row or an (n, 3) array."""
    arr = real_array(r, "radii")
    try:
        arr = np.broadcast_to(arr, (n, 3))
    except ValueError:
        raise ValueError(
            f"radii: expected a scalar, 3 values or shape ({n}, 3), got shape {arr.shape}"
        ) from None
    return points(arr, "radii", n)


def _indices(a, name: str, n: int) -> np.ndarray:
    """Particle indices in 0..n-1 as int64; fractional, boolean or non-numeric ones are refused
    (a cast would truncate them silently)."""
    try:
        arr = np.asarray(a)
    except ValueError as exc:
        raise ValueError(f"{name}: cannot be read as indices ({exc})") from None
    if arr.size == 0:
        return arr.astype(np.int64)
    if arr.dtype == bool or not (
        np.issubdtype(arr.dtype, np.integer) or np.issubdtype(arr.dtype, np.floating)
    ):
        raise ValueError(f"{name}: expected integer particle indices, got {arr.dtype} values")
    if np.issubdtype(arr.dtype, np.floating) and not np.all(
        np.isfinite(arr) & (arr == np.round(arr))
    ):
        raise ValueError(f"{name}: expected integer particle indices, got fractional values")
    if arr.min() < 0 or arr.max() >= n:
        raise ValueError(f"{name}: indices must lie in 0..{n - 1}")
    return arr.astype(np.int64)
