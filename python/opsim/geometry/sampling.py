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
A particle stands for the cube of side ``spacing`` (the voxel) around its cell centre; a voxel is
solid when its centre is inside. The lattice is centred on the mesh's bounding box unless an
``origin`` (corner of voxel (0, 0, 0)) is given. The particle count matches the volume up to
the cells cut by the surface: |N h³ − V| is of order (surface area) × h × (a small fraction).

Cut cells (``cut=True``, the default)
-------------------------------------
A particle's volume is the part of its cell that lies inside the solid, not h³: a cell next
to the surface (one whose 26-neighbourhood is not all solid or all empty) is split into
``subcells``³ sub-cells, each classified by the same ray parity at its centre (midpoint
quadrature of the cell's inside volume, error O((h/s)²) per unit area for a smooth surface).
Its particle moves to the centroid of the inside part, so the boundary of the particle set
lies where the surface is. Cells whose centre is outside but which hold a share of the solid
give that share (volume and first moment) to the nearest solid cell's particle, so nothing is
lost: the volumes add up to the mesh's volume to the quadrature error (``tests/
test_mass_volume.py``: within 1 % for a sphere, a capsule and a torus). Cells far from the
surface keep volume h³ at their exact centre, so a box aligned with the lattice is unchanged.
Features thinner than a cell that lie between cell centres are not seen (as without cuts).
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
    #: (n, 3) the lattice cell centres of the particles (a cut cell's particle sits at the
    #: centroid of its inside part instead); None for blue noise
    cells: np.ndarray | None = None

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
    mesh,
    spacing: float,
    *,
    origin=None,
    name: str = "mesh",
    max_particles: int | None = None,
    cut: bool = True,
    subcells: int = 6,
) -> Sampling:
    """One particle per voxel of side ``spacing`` whose centre is inside.

    ``cut`` (default): volumes and positions of the cells cut by the surface from ``subcells``³
    sub-cells each (module docstring); ``cut=False``: every particle at its cell centre with
    volume h³. ``origin``: corner of voxel (0, 0, 0); by default the lattice is centred on the
    bounding box. Raises ValueError naming ``name`` when the spacing gives no particle or more
    than fit in memory (``max_particles`` overrides the memory-based limit).
    """
    subcells = int(subcells)
    if subcells < 1:
        raise ValueError(f"subcells: must be an integer >= 1, got {subcells!r}")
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
    vol = np.full(count, h**3)
    centres = pos
    if cut and subcells > 1:
        pos, vol = _cut_cells(tri, occ, org, h, subcells, float(np.max(hi - lo)))
    return Sampling(pos, vol, h, "lattice", vox, centres)


def _near_surface(occ: np.ndarray) -> np.ndarray:
    """Cells whose 26-neighbourhood (padded with empty cells) is not uniform: the only ones the
    surface can cut, short of features thinner than a cell."""
    p = np.pad(occ, 1)
    any_ = np.zeros(occ.shape, bool)
    all_ = np.ones(occ.shape, bool)
    n = occ.shape
    for di in range(3):
        for dj in range(3):
            for dk in range(3):
                v = p[di : di + n[0], dj : dj + n[1], dk : dk + n[2]]
                any_ |= v
                all_ &= v
    return any_ & ~all_


def _cut_cells(tri, occ, org, h, s, scale, chunk_cells: int = 8192):
    """Positions and volumes of the solid cells (``np.argwhere(occ)`` order) with the cells
    near the surface integrated on s³ sub-cells, and the shares of empty cells given to the
    nearest solid cell."""
    from scipy.spatial import cKDTree

    solid = np.argwhere(occ)
    count = len(solid)
    pos = org + h * (solid + 0.5)
    vol = np.full(count, h**3)
    moment = pos * vol[:, None]
    near = _near_surface(occ)
    cand = np.argwhere(near)
    if len(cand) == 0:
        return pos, vol
    index = -np.ones(occ.shape, np.int64)
    index[tuple(solid.T)] = np.arange(count)
    # sub-cell offsets in units of h, from the cell's lower corner
    ai = np.arange(s)
    isub = np.stack(np.meshgrid(ai, ai, ai, indexing="ij"), -1).reshape(-1, 3)
    sub = (isub + 0.5) / s
    sub_xy = (np.stack(np.meshgrid(ai, ai, indexing="ij"), -1).reshape(-1, 2) + 0.5) / s
    col_of_sub = isub[:, 0] * s + isub[:, 1]  # s² fine columns per coarse column
    jit = _jitter(scale)
    give_v, give_m, give_at = [], [], []
    for c0 in range(0, len(cand), chunk_cells):
        cc = cand[c0 : c0 + chunk_cells]
        cols, inv = np.unique(cc[:, :2], axis=0, return_inverse=True)
        inv = inv.reshape(-1)
        # the crossings of every fine column of these coarse columns, sorted within a column
        xy = (org[:2] + h * (cols[:, None, :] + sub_xy[None, :, :])).reshape(-1, 2)
        pid, z = _crossings(tri, xy + jit, h / s)
        nfine = len(xy)
        order = np.lexsort((z, pid))
        pid, z = pid[order], z[order]
        start = np.searchsorted(pid, np.arange(nfine + 1))
        zlo, zhi = org[2] - h, org[2] + h * (occ.shape[2] + 1)
        key = pid + (z - zlo) / (zhi - zlo)  # column index + position in [0, 1)
        # sub-cell centres of every candidate cell: (cells, s³, 3)
        p = org + h * (cc[:, None, :] + sub[None, :, :])
        fcol = inv[:, None] * len(sub_xy) + col_of_sub[None, :]
        qk = fcol + (p[..., 2] - zlo) / (zhi - zlo)
        above = start[fcol + 1] - np.searchsorted(key, qk)  # crossings above the point
        inside = (above % 2).astype(bool)
        n_in = inside.sum(1)
        v = n_in * (h / s) ** 3
        m1 = np.einsum("cs,csk->ck", inside, p) * (h / s) ** 3
        own = index[tuple(cc.T)]
        keep = own >= 0
        # a solid cell keeps its particle even if no sub-cell centre is inside (a sliver)
        full = keep & (n_in == len(sub))
        part = keep & ~full & (n_in > 0)
        vol[own[part]] = v[part]
        moment[own[part]] = m1[part]
        tiny = keep & (n_in == 0)
        if tiny.any():  # keep a token volume at the cell centre rather than a massless particle
            vol[own[tiny]] = (h / s) ** 3
            moment[own[tiny]] = pos[own[tiny]] * (h / s) ** 3
        spill = ~keep & (n_in > 0)
        give_v.append(v[spill])
        give_m.append(m1[spill])
        give_at.append(m1[spill] / v[spill, None])
    gv = np.concatenate(give_v)
    if len(gv):
        gm = np.concatenate(give_m)
        at = np.concatenate(give_at)
        _, j = cKDTree(pos).query(at)
        np.add.at(vol, j, gv)
        np.add.at(moment, j, gm)
    moved = vol != h**3
    pos = pos.copy()
    pos[moved] = moment[moved] / vol[moved, None]
    return pos, vol


# --- blue noise ----------------------------------------------------------------------------
#: Lloyd steps of :func:`blue_noise` (an experimental knob; ``validate_shapes.py --lloyd-steps``:
#: six steps did not reduce the 4-across sag scatter from seed to seed, docs/calibration.md
#: "Held-out shapes", so one step stays the default).
LLOYD_STEPS = 1


def blue_noise(
    mesh,
    spacing: float,
    *,
    seed: int = 0,
    name: str = "mesh",
    oversample: int = 5,
    max_particles: int | None = None,
    lloyd: int = 32,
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
    # One Lloyd step (Du, Faber, Gunzburger 1999) on the solid: each particle moves to the
    # centroid of its Voronoi cell clipped to the mesh (Monte Carlo, ``lloyd`` points per
    # particle), so particles by the surface sit half a cell inside it, where the volume they
    # stand for is: without it the particle set's second moment is 4-13 % above the solid's.
    # (LLOYD_STEPS repeats it, with fresh points each time.)
    for _ in range(LLOYD_STEPS if lloyd > 0 else 0):
        m = lloyd * len(pos)
        pts = np.zeros((0, 3))
        while len(pts) < m:
            p = lo + (hi - lo) * rng.random((int(1.3 * (m - len(pts)) / frac) + 16, 3))
            pts = np.vstack([pts, p[contains(mesh, p)]])
        _, j = cKDTree(pos).query(pts[:m])
        cnt = np.bincount(j, minlength=len(pos))
        has = cnt > 0
        cen = np.stack([np.bincount(j, pts[:m, d], minlength=len(pos)) for d in range(3)], 1)
        pos = pos.copy()
        pos[has] = cen[has] / cnt[has, None]
    pos = pos[curve_order(pos, h)]
    return Sampling(pos, np.full(len(pos), V / len(pos)), h, "blue-noise", None)


def curve_order(points, cell: float) -> np.ndarray:
    """The permutation that sorts ``points`` along a Morton (Z-order) curve through cells of
    size ``cell`` (Morton 1966): particles near in space get near indices, so a group's members
    and a particle's groups share cache lines (the elimination above leaves its survivors in
    random order; docs/engine.md, Performance, has what the order is worth). Stable."""
    p = np.asarray(points, float)
    if len(p) == 0:
        return np.zeros(0, np.intp)
    q = np.floor((p - p.min(0)) / cell).astype(np.uint64)
    key = np.zeros(len(p), np.uint64)
    for b in range(21):  # 21 bits per axis fill the 63-bit key
        for d in range(3):
            key |= ((q[:, d] >> np.uint64(b)) & np.uint64(1)) << np.uint64(3 * b + d)
    return np.argsort(key, kind="stable")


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
