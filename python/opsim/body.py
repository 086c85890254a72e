"""Bodies: particles, their groups and solver settings, before they enter a :class:`World`.

A body is a description (numpy arrays); :meth:`opsim.World.add_body` validates it and copies it
into the engine. Build one from a box lattice (:meth:`Body.box`) or from given points
(:meth:`Body.from_points`); meshes come through :mod:`opsim.geometry`.

Implicit groups [OP11]: one per particle, the particle and its neighbours in a connectivity
graph. By default the graph links particles closer than ``group_radius``; on a cubic lattice of
spacing h, radius h gives 7-member groups, √2 h 19 and √3 h 27 (the default, 1.75 h).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from . import _opsim
from ._validate import in_range, points, positive, vector

_MODES = ("rigid", "linear", "quadratic")


@dataclass
class Plasticity:
    """Plastic creep of rest shapes ([SM05] §4.4), thresholds on ‖S − I‖_F."""

    yield_: float = 0.1
    creep: float = 1.0
    max: float = 0.5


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
    extra: dict = field(default_factory=dict)
    stiffness_k: float | np.ndarray | None = None

    def __post_init__(self):
        self.positions = points(self.positions, "positions")
        n = self.n
        if n == 0:
            raise ValueError("positions: a body needs at least one particle")
        self.masses = vector(self.masses, "masses", n)
        if np.any(self.masses < 0):
            raise ValueError("masses: must be >= 0 (0 pins a particle)")
        if not np.any(self.masses > 0):
            raise ValueError("masses: all masses are zero")
        self.radii = points(np.broadcast_to(np.asarray(self.radii, float), (n, 3)), "radii", n)
        if np.any(self.radii < 0) or (self.oriented and np.any(self.radii <= 0)):
            raise ValueError("radii: must be > 0 for oriented particles (>= 0 otherwise)")
        if self.orientations is not None:
            self.orientations = points(self.orientations, "orientations", n, cols=4)
        if self.mode not in _MODES:
            raise ValueError(f"mode: unknown mode {self.mode!r}; expected one of {_MODES}")
        self.beta = in_range(self.beta, "beta", 0.0, 1.0)
        self.alpha = vector(1.0 if self.alpha is None else self.alpha, "alpha", n)
        if self.stiffness_k is not None:
            k = np.asarray(self.stiffness_k, dtype=np.float64)
            if k.ndim > 1 or k.size == 0 or not np.all(np.isfinite(k)) or np.any(k <= 0):
                raise ValueError(
                    "stiffness_k: must be a finite value > 0 (1/s²) or one such value per group"
                )
            self.stiffness_k = float(k) if k.ndim == 0 else k.copy()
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
            e = np.asarray(self.edges)
            if e.size == 0:
                e = e.reshape(0, 2)
            if e.ndim != 2 or e.shape[1] != 2:
                raise ValueError(f"edges: expected shape (m, 2), got {e.shape}")
            if e.size and (e.min() < 0 or e.max() >= n):
                raise ValueError(f"edges: indices must lie in 0..{n - 1}")
            self.edges = np.ascontiguousarray(e, dtype=np.int64)

    @property
    def n(self) -> int:
        """Number of particles."""
        return int(self.positions.shape[0])

    @property
    def mass(self) -> float:
        """Total mass (kg)."""
        return float(self.masses.sum())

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
        if counts is None:
            size = np.asarray(size, float)
            if size.shape != (3,) or np.any(~np.isfinite(size)) or np.any(size <= 0):
                raise ValueError(f"size: expected three positive lengths, got {size.tolist()}")
            counts = np.maximum(1, np.rint(size / h)).astype(int)
        counts = np.asarray(counts, int)
        if counts.shape != (3,) or np.any(counts < 1):
            raise ValueError(f"counts: expected three positive integers, got {counts.tolist()}")
        total = int(np.prod(counts))
        if total > 20_000_000:
            raise ValueError(
                f"spacing: {total:,} particles (~{total * 600 / 2**30:.1f} GiB) is too many"
            )
        ax = [np.arange(c) * h + 0.5 * h for c in counts]
        g = np.stack(np.meshgrid(*ax, indexing="ij"), axis=-1).reshape(-1, 3)
        g = g + np.asarray(origin, float)
        return cls.from_points(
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
        of radius ``group_radius`` (default 1.75 × spacing). The checked surface, the sampling
        and the voxel occupancy are kept in ``extra``. All options (``repair``, ``sampling``,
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
            idx = w.astype(int).ravel()
            if idx.size and (idx.min() < 0 or idx.max() >= self.n):
                raise ValueError(f"pin: indices must lie in 0..{self.n - 1}")
            mask[idx] = True
        if not mask.any():
            raise ValueError("pin: selects no particle")
        self.pinned = self.pinned | mask
        return self

    def translated(self, offset) -> Body:
        """Copy moved rigidly by ``offset``."""
        off = np.asarray(offset, float).reshape(3)
        return replace(self, positions=self.positions + off, pinned=self.pinned.copy())
