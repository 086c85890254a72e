"""Filling a solid with particles: a cubic lattice (the default) or blue noise, the voxel
occupancy of the lattice (what the FEM reference meshes), and the connectivity graph.

Inside test
-----------
A point is inside a closed surface when a ray from it crosses the surface an odd number of
times. Rays run along +z; the crossings of a whole lattice column are found at once, so
classifying a lattice costs one pass over the triangles. Ray origins are shifted by a tiny
fixed offset (a few 1e-8 of the mesh size, in x and y only) so that no ray passes exactly
through an edge or a vertex of an axis-aligned mesh; the lattice itself is not moved.

Lattice
-------
Each particle stands for a cube of side ``spacing`` (the voxel), at its centre; a voxel is
solid when its centre is inside. The lattice is centred on the mesh's bounding box unless an
``origin`` (corner of voxel (0, 0, 0)) is given. The particle count matches the volume up to
the cells cut by the surface: |N h³ − V| is of order (surface area) × h × (a small fraction).
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

__all__ = [
    "BYTES_PER_PARTICLE",
    "Sampling",
    "Voxels",
    "blue_noise",
    "connectivity",
    "contains",
    "lattice",
]

#: Memory one particle costs in a world with 27-member groups (engine state, groups, rest
#: data and the Python-side arrays), used to refuse spacings that would not fit.
BYTES_PER_PARTICLE = 2000


@dataclass
class Voxels:
    """A voxel occupancy: ``occupancy[i, j, k]`` is true where the cube
    ``origin + spacing * ([i, i+1] × [j, j+1] × [k, k+1])`` is solid.

    The same convention as :class:`opsim.fem.mesh.VoxelDomain`, which meshes it:
    ``VoxelDomain(v.occupancy, v.spacing, v.origin)`` or :meth:`to_domain`.
    """

    occupancy: np.ndarray
    spacing: float
    origin: np.ndarray

    @property
    def count(self) -> int:
        """Number of solid cells."""
        return int(self.occupancy.sum())

    @property
    def volume(self) -> float:
        """Volume of the solid cells (m³)."""
        return self.count * self.spacing**3

    def centers(self) -> np.ndarray:
        """(count, 3) centres of the solid cells, in ``np.argwhere`` order (i, then j, then k)."""
        idx = np.argwhere(self.occupancy)
        return self.origin + self.spacing * (idx + 0.5)

    def to_domain(self, **kwargs):
        """The FEM domain of this occupancy (:class:`opsim.fem.mesh.VoxelDomain`)."""
        from ..fem.mesh import VoxelDomain

        return VoxelDomain(self.occupancy, self.spacing, tuple(self.origin), **kwargs)


@dataclass
class Sampling:
    """Particles filling a solid: positions, the volume each stands for, and (for a lattice)
    the voxel occupancy they come from."""

    positions: np.ndarray
    volumes: np.ndarray
    spacing: float
    method: str
    voxels: Voxels | None = None

    @property
    def n(self) -> int:
        return int(self.positions.shape[0])


# --- inside test ---------------------------------------------------------------------------
def _jitter(scale: float) -> np.ndarray:
    return np.array([1.3710479e-8, 2.9133107e-8]) * scale


def _crossings(tri: np.ndarray, xy: np.ndarray, cell: float, chunk: int = 2_000_000):
    """Crossings of vertical lines through the points ``xy`` (P, 2) with triangles ``tri``
    (F, 3, 3): returns (point index, z) arrays. ``cell`` is the size of the 2-D bins used to
    pair triangles with lines."""
    P = len(xy)
    if P == 0 or len(tri) == 0:
        return np.zeros(0, int), np.zeros(0)
    lo = xy.min(0)
    nb = np.maximum(1, np.floor((xy.max(0) - lo) / cell).astype(int) + 1)
    b = np.minimum(np.floor((xy - lo) / cell).astype(np.int64), nb - 1)
    bid = b[:, 0] * nb[1] + b[:, 1]
    order = np.argsort(bid, kind="stable")
    start = np.searchsorted(bid[order], np.arange(nb[0] * nb[1] + 1))
    t2 = tri[:, :, :2]
    area = (t2[:, 1, 0] - t2[:, 0, 0]) * (t2[:, 2, 1] - t2[:, 0, 1]) - (
        t2[:, 2, 0] - t2[:, 0, 0]
    ) * (t2[:, 1, 1] - t2[:, 0, 1])
    keep = np.abs(area) > 1e-30
    tri, t2, area = tri[keep], t2[keep], area[keep]
    b0 = np.floor((t2.min(1) - lo) / cell).astype(np.int64)
    b1 = np.floor((t2.max(1) - lo) / cell).astype(np.int64)
    b0 = np.maximum(b0, 0)
    b1 = np.minimum(b1, nb - 1)
    ok = np.all(b1 >= b0, axis=1)
    tids = np.nonzero(ok)[0]
    out_p, out_z = [], []
    # triangles in batches so that the (triangle, bin, point) pairs stay bounded
    nbx = (b1[:, 0] - b0[:, 0] + 1) * (b1[:, 1] - b0[:, 1] + 1)
    cum = np.cumsum(nbx[tids])
    s = 0
    while s < len(tids):
        e = int(np.searchsorted(cum, (cum[s - 1] if s else 0) + chunk // 8, side="right"))
        e = max(e, s + 1)
        T = tids[s:e]
        s = e
        cnt = nbx[T]
        tt = np.repeat(T, cnt)
        k = np.arange(len(tt)) - np.repeat(np.cumsum(cnt) - cnt, cnt)
        ny = b1[tt, 1] - b0[tt, 1] + 1
        bx = b0[tt, 0] + k // ny
        by = b0[tt, 1] + k % ny
        bb = bx * nb[1] + by
        pc = start[bb + 1] - start[bb]
        tt = np.repeat(tt, pc)
        if len(tt) == 0:
            continue
        off = np.arange(len(tt)) - np.repeat(np.cumsum(pc) - pc, pc)
        pid = order[np.repeat(start[bb], pc) + off]
        q = xy[pid]
        a, bq, c = t2[tt, 0], t2[tt, 1], t2[tt, 2]
        w0 = (bq[:, 0] - q[:, 0]) * (c[:, 1] - q[:, 1]) - (c[:, 0] - q[:, 0]) * (bq[:, 1] - q[:, 1])
        w1 = (c[:, 0] - q[:, 0]) * (a[:, 1] - q[:, 1]) - (a[:, 0] - q[:, 0]) * (c[:, 1] - q[:, 1])
        w2 = (a[:, 0] - q[:, 0]) * (bq[:, 1] - q[:, 1]) - (bq[:, 0] - q[:, 0]) * (a[:, 1] - q[:, 1])
        sg = np.sign(area[tt])
        hit = (w0 * sg >= 0) & (w1 * sg >= 0) & (w2 * sg >= 0)
        if not hit.any():
            continue
        tt, pid = tt[hit], pid[hit]
        ar = area[tt]
        z = (w0[hit] * tri[tt, 0, 2] + w1[hit] * tri[tt, 1, 2] + w2[hit] * tri[tt, 2, 2]) / ar
        out_p.append(pid)
        out_z.append(z)
    if not out_p:
        return np.zeros(0, int), np.zeros(0)
    return np.concatenate(out_p), np.concatenate(out_z)


def contains(mesh, points) -> np.ndarray:
    """(P,) bool: which points lie inside the closed surface ``mesh`` (ray parity)."""
    pts = np.asarray(points, float).reshape(-1, 3)
    tri = np.asarray(mesh.triangles, float)
    scale = float(np.max(mesh.extents))
    xy = pts[:, :2] + _jitter(scale)
    cell = max(scale / max(np.sqrt(len(pts)), 1.0), 1e-12)
    pid, z = _crossings(tri, xy, cell)
    above = z > pts[pid, 2]
    return (np.bincount(pid[above], minlength=len(pts)) % 2).astype(bool)


# --- lattice -------------------------------------------------------------------------------
def _memory_check(n_est: float, spacing: float, name: str, max_particles: int | None):
    avail = _available_memory()
    cap = max_particles if max_particles is not None else int(0.5 * avail / BYTES_PER_PARTICLE)
    if n_est > cap:
        need = n_est * BYTES_PER_PARTICLE
        raise ValueError(
            f"{name}: spacing {spacing:g} gives about {n_est:,.0f} particles, needing about "
            f"{_bytes(need)} of memory (limit {cap:,} particles; this machine has "
            f"{_bytes(avail)}); increase the spacing"
        )


def _available_memory() -> float:
    try:
        return float(os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):
        return 8.0 * 2**30


def _bytes(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB", "TiB", "PiB"):
        if n < 1024 or unit == "PiB":
            return f"{n:.1f} {unit}"
        n /= 1024
    return f"{n:.1f} PiB"


def lattice(
    mesh, spacing: float, *, origin=None, name: str = "mesh", max_particles: int | None = None
) -> Sampling:
    """Particles at the centres of the voxels of side ``spacing`` whose centre is inside.

    ``origin``: corner of voxel (0, 0, 0); by default the lattice is centred on the bounding
    box. Raises ValueError naming ``name`` when the spacing gives no particle or more than fit
    in memory (``max_particles`` overrides the memory-based limit).
    """
    h = float(spacing)
    if not (np.isfinite(h) and h > 0):
        raise ValueError(f"spacing: must be finite and > 0, got {spacing!r}")
    lo, hi = np.asarray(mesh.bounds, float)
    _memory_check(abs(float(mesh.volume)) / h**3, h, name, max_particles)
    if origin is None:
        n = np.maximum(1, np.ceil((hi - lo) / h - 1e-6).astype(np.int64))
        org = 0.5 * (lo + hi) - 0.5 * n * h
    else:
        org = np.asarray(origin, float).reshape(3)
        n = np.maximum(1, np.ceil((hi - org) / h).astype(np.int64))
        org = org.copy()
    if float(np.prod(n.astype(float))) > 4e9:
        raise ValueError(
            f"{name}: spacing {h:g} gives a {n[0]} x {n[1]} x {n[2]} grid "
            f"({np.prod(n.astype(float)):.3g} cells), too large; increase the spacing"
        )
    tri = np.asarray(mesh.triangles, float)
    ii, jj = np.meshgrid(np.arange(n[0]), np.arange(n[1]), indexing="ij")
    cols = np.column_stack([ii.ravel(), jj.ravel()])
    xy = org[:2] + h * (cols + 0.5) + _jitter(float(np.max(hi - lo)))
    pid, z = _crossings(tri, xy, h)
    # crossing at z toggles every cell whose centre lies above it
    k = np.floor((z - org[2]) / h - 0.5).astype(np.int64) + 1
    k = np.clip(k, 0, n[2])
    toggle = np.zeros((len(xy), n[2] + 1), np.int32)
    np.add.at(toggle, (pid, k), 1)
    occ = (np.cumsum(toggle[:, :-1], axis=1) % 2).astype(bool).reshape(n[0], n[1], n[2])
    vox = Voxels(occ, h, org)
    count = vox.count
    if count == 0:
        raise ValueError(
            f"{name}: spacing {h:g} gives no particle (smallest extent of the solid is "
            f"{float(np.min(hi - lo)):.4g}); use a spacing below about {float(np.min(hi - lo)) / 2:.3g}"
        )
    _memory_check(count, h, name, max_particles)
    pos = vox.centers()
    return Sampling(pos, np.full(count, h**3), h, "lattice", vox)


# --- blue noise ----------------------------------------------------------------------------
def blue_noise(
    mesh,
    spacing: float,
    *,
    seed: int = 0,
    name: str = "mesh",
    oversample: int = 5,
    max_particles: int | None = None,
) -> Sampling:
    """About V / spacing³ particles spread as blue noise inside the solid: random candidates
    inside (``oversample`` times as many) thinned by weighted sample elimination (Yuksel 2015),
    which removes the most crowded sample until the target count is left. Each particle stands
    for V / N of the volume, so the masses add up to the mesh's volume exactly."""
    import heapq

    from scipy.spatial import cKDTree

    h = float(spacing)
    if not (np.isfinite(h) and h > 0):
        raise ValueError(f"spacing: must be finite and > 0, got {spacing!r}")
    V = abs(float(mesh.volume))
    target = int(round(V / h**3))
    if target == 0:
        lo, hi = mesh.bounds
        raise ValueError(
            f"{name}: spacing {h:g} gives no particle (volume {V:.4g} m³ is less than half a "
            f"cell); use a spacing below about {V ** (1 / 3):.3g}"
        )
    _memory_check(target * oversample / 4, h, name, max_particles)
    _memory_check(target, h, name, max_particles)
    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(mesh.bounds, float)
    frac = V / float(np.prod(hi - lo))
    cand = np.zeros((0, 3))
    while len(cand) < oversample * target:
        m = int(1.3 * (oversample * target - len(cand)) / frac) + 16
        p = lo + (hi - lo) * rng.random((m, 3))
        cand = np.vstack([cand, p[contains(mesh, p)]])
    cand = cand[: oversample * target]
    rmax = (V / (4 * np.sqrt(2) * target)) ** (1 / 3)
    r2 = 2 * rmax
    tree = cKDTree(cand)
    pairs = tree.query_pairs(r2, output_type="ndarray")
    d = np.linalg.norm(cand[pairs[:, 0]] - cand[pairs[:, 1]], axis=1)
    wp = (1 - d / r2) ** 8
    w = np.zeros(len(cand))
    np.add.at(w, pairs[:, 0], wp)
    np.add.at(w, pairs[:, 1], wp)
    # adjacency (CSR)
    a = np.concatenate([pairs[:, 0], pairs[:, 1]])
    b = np.concatenate([pairs[:, 1], pairs[:, 0]])
    ww = np.concatenate([wp, wp])
    o = np.argsort(a, kind="stable")
    a, b, ww = a[o], b[o], ww[o]
    start = np.searchsorted(a, np.arange(len(cand) + 1))
    alive = np.ones(len(cand), bool)
    heap = [(-w[i], i) for i in range(len(cand))]
    heapq.heapify(heap)
    left = len(cand)
    while left > target:
        negw, i = heapq.heappop(heap)
        if not alive[i] or -negw != w[i]:
            continue
        alive[i] = False
        left -= 1
        for j, wij in zip(b[start[i] : start[i + 1]], ww[start[i] : start[i + 1]]):
            if alive[j]:
                w[j] -= wij
                heapq.heappush(heap, (-w[j], j))
    pos = cand[alive]
    return Sampling(pos, np.full(len(pos), V / len(pos)), h, "blue-noise", None)


# --- connectivity --------------------------------------------------------------------------
def connectivity(positions, *, radius: float | None = None, k: int | None = None) -> np.ndarray:
    """(m, 2) undirected edges (i < j): between particles closer than ``radius``, or from each
    particle to its ``k`` nearest (symmetrised), via a KD-tree."""
    from scipy.spatial import cKDTree

    pts = np.asarray(positions, float)
    if (radius is None) == (k is None):
        raise ValueError("connectivity: give exactly one of radius or k")
    tree = cKDTree(pts)
    if radius is not None:
        e = tree.query_pairs(float(radius), output_type="ndarray")
    else:
        k = int(k)
        if k < 1:
            raise ValueError(f"k: must be >= 1, got {k}")
        kk = min(k + 1, len(pts))
        _, idx = tree.query(pts, k=kk)
        idx = np.asarray(idx).reshape(len(pts), kk)
        i = np.repeat(np.arange(len(pts)), kk - 1)
        j = idx[:, 1:].ravel()
        e = np.column_stack([np.minimum(i, j), np.maximum(i, j)])
        e = e[e[:, 0] != e[:, 1]]
    if len(e) == 0:
        return np.zeros((0, 2), np.int64)
    e = np.unique(np.sort(e, axis=1), axis=0)
    return e.astype(np.int64)
