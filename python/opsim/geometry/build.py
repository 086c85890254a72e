"""From a mesh to a :class:`opsim.Body`: check the solid, fill it with particles, fit their
ellipsoids, connect them."""

from __future__ import annotations

import os

import numpy as np

from .ellipsoids import fit_ellipsoids as _fit_ellipsoids
from .mesh import as_mesh
from .sampling import blue_noise, connectivity, lattice

__all__ = ["body_from_mesh", "sample_mesh", "transformed"]

_SAMPLING = ("lattice", "blue-noise")
_NEIGHBORS = ("radius", "knn")


def sample_mesh(
    mesh,
    spacing: float,
    *,
    sampling: str = "lattice",
    seed: int = 0,
    origin=None,
    repair: bool = False,
    name: str | None = None,
    max_particles: int | None = None,
    cut: bool = True,
):
    """Check ``mesh`` (a path, a Trimesh or (vertices, faces)) and fill it: returns
    ``(mesh, Sampling)``. ``cut``: lattice cells cut by the surface get the volume they hold
    (:func:`opsim.geometry.sampling.lattice`)."""
    label = name or (os.fspath(mesh) if isinstance(mesh, (str, os.PathLike)) else "mesh")
    m = as_mesh(mesh, repair=repair, name=label)
    if sampling == "lattice":
        s = lattice(m, spacing, origin=origin, name=label, max_particles=max_particles, cut=cut)
    elif sampling in ("blue-noise", "blue_noise"):
        s = blue_noise(m, spacing, seed=seed, name=label, max_particles=max_particles)
    else:
        raise ValueError(f"sampling: unknown method {sampling!r}; expected one of {_SAMPLING}")
    return m, s


def body_from_mesh(
    mesh,
    *,
    spacing: float,
    density: float = 1000.0,
    group_radius: float | None = None,
    neighbors: str = "radius",
    k: int | None = None,
    oriented: bool = True,
    fit_ellipsoids: bool = True,
    sampling: str = "lattice",
    seed: int = 0,
    origin=None,
    repair: bool = False,
    mode: str = "rigid",
    beta: float = 0.0,
    alpha=1.0,
    plasticity=None,
    name: str | None = None,
    max_particles: int | None = None,
    cut: bool = True,
):
    """A soft body filling a closed surface.

    Parameters
    ----------
    mesh : path (OBJ, STL, PLY, OFF, glTF/GLB, or a volume mesh meshio reads), a
        :class:`trimesh.Trimesh`, or ``(vertices, faces)``.
    spacing : lattice spacing h in m; each particle stands for a cube of side h.
    density : kg/m³; a particle's mass is density × the volume it stands for: on a lattice
        the part of its cell inside the mesh (``cut=True``, the default; the particle sits at
        that part's centroid), or h³ at the cell centre (``cut=False``); with blue noise V/N.
    group_radius : implicit groups link particles closer than this (default 1.75 h: 27
        members on a lattice); with ``neighbors="knn"``, each particle links its ``k``
        nearest (default 26) instead.
    oriented, fit_ellipsoids : Oriented Particles, with ellipsoids fitted to the surface
        (radii in [r/2, r], r = (h/2)(V_i/h³)^{1/3} from the particle's volume V_i: h/2 for
        a whole cell); without the fit every particle is a sphere of radius r.
    sampling : "lattice" (cubic, with a voxel occupancy for the FEM reference) or
        "blue-noise" (``seed``).
    origin : corner of the lattice's voxel (0, 0, 0); default: centred on the bounding box.
    repair : try to mend a mesh that is not watertight (:func:`trimesh.repair.fill_holes`).
    mode, beta, alpha, plasticity : solver settings, as in :meth:`opsim.Body.from_points`.
    max_particles : refuse more particles than this (default: what half the memory holds).

    The body's ``mesh`` is the checked surface (for skinning), ``sampling`` the sampling and
    ``voxels`` its :class:`~opsim.geometry.sampling.Voxels` (lattice only).
    """
    from ..body import Body

    h = float(spacing)
    if not (np.isfinite(h) and h > 0):
        raise ValueError(f"spacing: must be finite and > 0, got {spacing!r}")
    if not (np.isfinite(float(density)) and float(density) > 0):
        raise ValueError(f"density: must be finite and > 0, got {density!r}")
    if neighbors not in _NEIGHBORS:
        raise ValueError(f"neighbors: unknown method {neighbors!r}; expected one of {_NEIGHBORS}")
    m, s = sample_mesh(
        mesh,
        h,
        sampling=sampling,
        seed=seed,
        origin=origin,
        repair=repair,
        name=name,
        max_particles=max_particles,
        cut=cut,
    )
    # nominal radius from the volume each particle stands for (h/2 for a whole cell)
    r = 0.5 * h * np.cbrt(s.volumes / h**3)
    if oriented and fit_ellipsoids:
        radii, q = _fit_ellipsoids(m, s.positions, r)
    else:
        radii, q = np.repeat(r[:, None], 3, axis=1), None
    if neighbors == "radius":
        gr = 1.75 * h if group_radius is None else float(group_radius)
        if not (np.isfinite(gr) and gr > 0):
            raise ValueError(f"group_radius: must be finite and > 0, got {group_radius!r}")
        # on a lattice the groups are the stencils of the cells (7, 19, 27 members), whatever
        # the cut cells' particles moved to
        at = s.cells if s.cells is not None else s.positions
        edges = connectivity(at, radius=gr)
        if s.n > 1 and len(edges) == 0:
            raise ValueError(
                f"group_radius: {gr:g} links no two particles; increase it (spacing is {h:g})"
            )
    else:
        edges = connectivity(s.positions, k=26 if k is None else k)
    body = Body(
        positions=s.positions,
        masses=float(density) * s.volumes,
        radii=radii,
        orientations=q,
        oriented=bool(oriented),
        edges=edges,
        mode=mode,
        beta=beta,
        alpha=alpha,
        plasticity=plasticity,
        spacing=h,
        name=name or "body",
        group_radius=gr if neighbors == "radius" else None,
        mesh=m,
        sampling=s,
        lattice=None if s.cells is None else _sites(s.cells, h),
    )
    return body


def _sites(cells: np.ndarray, h: float) -> np.ndarray | None:
    """Integer lattice sites of lattice cell centres, or None if they are not on one."""
    rel = (cells - cells.min(0)) / h
    idx = np.rint(rel)
    if not np.allclose(rel, idx, rtol=0.0, atol=1e-6):
        return None
    return idx.astype(np.int64)


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of (x, y, z, w) quaternions (broadcasting)."""
    ax, ay, az, aw = np.moveaxis(a, -1, 0)
    bx, by, bz, bw = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ],
        axis=-1,
    )


def transformed(body, rotation=None, translation=(0.0, 0.0, 0.0)):
    """Copy of ``body`` moved rigidly: x ← R x + t, orientations ← R q, and the same for its
    surface mesh ``body.mesh``. ``rotation`` is a 3×3 matrix or None."""
    from dataclasses import replace

    from scipy.spatial.transform import Rotation

    t = np.asarray(translation, float).reshape(3)
    R = np.eye(3) if rotation is None else np.asarray(rotation, float).reshape(3, 3)
    qr = Rotation.from_matrix(R).as_quat()
    q0 = (
        body.orientations
        if body.orientations is not None
        else np.tile([0.0, 0.0, 0.0, 1.0], (body.n, 1))
    )
    q = _quat_mul(qr, q0)
    mm = body.mesh
    if mm is not None:
        mm = mm.copy()
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, t
        mm.apply_transform(T)
    return replace(
        body,
        positions=body.positions @ R.T + t,
        orientations=q,
        pinned=body.pinned.copy(),
        mesh=mm,
    )
