"""Pure-numpy helpers for the viewer: instanced ellipsoids, planes, colliders, picking, energy.

Nothing here imports viser, so these pieces are unit-tested without a browser.
"""

from __future__ import annotations

import numpy as np


def icosphere(subdivisions: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Unit icosphere: (V, 3) float32 vertices and (F, 3) uint32 faces (outward winding)."""
    t = (1.0 + 5.0**0.5) / 2.0
    v = [
        (-1, t, 0), (1, t, 0), (-1, -t, 0), (1, -t, 0),
        (0, -1, t), (0, 1, t), (0, -1, -t), (0, 1, -t),
        (t, 0, -1), (t, 0, 1), (-t, 0, -1), (-t, 0, 1),
    ]  # fmt: skip
    f = [
        (0, 11, 5), (0, 5, 1), (0, 1, 7), (0, 7, 10), (0, 10, 11),
        (1, 5, 9), (5, 11, 4), (11, 10, 2), (10, 7, 6), (7, 1, 8),
        (3, 9, 4), (3, 4, 2), (3, 2, 6), (3, 6, 8), (3, 8, 9),
        (4, 9, 5), (2, 4, 11), (6, 2, 10), (8, 6, 7), (9, 8, 1),
    ]  # fmt: skip
    verts = [np.array(p, float) / np.linalg.norm(p) for p in v]
    faces = f
    cache: dict[tuple[int, int], int] = {}  # edge -> midpoint vertex

    def mid(a: int, b: int) -> int:
        key = (min(a, b), max(a, b))
        if key not in cache:
            m = verts[a] + verts[b]
            verts.append(m / np.linalg.norm(m))
            cache[key] = len(verts) - 1
        return cache[key]

    for _ in range(subdivisions):
        cache.clear()
        new = []
        for a, b, c in faces:
            ab, bc, ca = mid(a, b), mid(b, c), mid(c, a)
            new += [(a, ab, ca), (b, bc, ab), (c, ca, bc), (ab, bc, ca)]
        faces = new
    return np.asarray(verts, np.float32), np.asarray(faces, np.uint32)


def xyzw_to_wxyz(q: np.ndarray) -> np.ndarray:
    """Quaternions (N, 4) from opsim's (x, y, z, w) order to viser's (w, x, y, z)."""
    q = np.asarray(q, float)
    return np.ascontiguousarray(q[:, [3, 0, 1, 2]])


def rotation_to_wxyz(normal) -> np.ndarray:
    """Unit quaternion (w, x, y, z) rotating +z onto ``normal``."""
    n = np.asarray(normal, float)
    n = n / np.linalg.norm(n)
    z = np.array([0.0, 0.0, 1.0])
    c = float(z @ n)
    if c < -1.0 + 1e-12:  # opposite: half turn about x
        return np.array([0.0, 1.0, 0.0, 0.0])
    axis = np.cross(z, n)
    q = np.array([1.0 + c, *axis])
    return q / np.linalg.norm(q)


def plane_anchor(normal, offset: float, around) -> np.ndarray:
    """The point of the plane n·x = offset closest to ``around``."""
    n = np.asarray(normal, float)
    n = n / np.linalg.norm(n)
    p = np.asarray(around, float)
    return p - (p @ n - offset) * n


def pick_along_ray(
    positions: np.ndarray, radii: np.ndarray, origin, direction, slack: float = 1.5
) -> int | None:
    """Index of the first particle hit by a ray, or None.

    Each particle counts as a sphere of ``slack`` × its largest radius; among the hit ones the
    nearest to the ray origin wins. Picking works through a skin too, since the skin wraps the
    particles closely.
    """
    o = np.asarray(origin, float)
    d = np.asarray(direction, float)
    nd = np.linalg.norm(d)
    if nd == 0 or len(positions) == 0:
        return None
    d = d / nd
    rel = np.asarray(positions, float) - o
    t = rel @ d
    perp2 = np.einsum("ij,ij->i", rel, rel) - t**2
    r = slack * np.asarray(radii, float).max(axis=1)
    hit = (t > 0) & (perp2 <= r**2)
    if not hit.any():
        return None
    idx = np.flatnonzero(hit)
    return int(idx[np.argmin(t[idx])])


def nearest_particle(positions: np.ndarray, point) -> int:
    """Index of the particle nearest to ``point``."""
    d = np.asarray(positions, float) - np.asarray(point, float)
    return int(np.argmin(np.einsum("ij,ij->i", d, d)))


def energies(positions, velocities, masses, gravity) -> tuple[float, float]:
    """(kinetic, gravitational potential) energy in J; the potential is zero at the origin."""
    m = np.asarray(masses, float)
    v = np.asarray(velocities, float)
    kinetic = 0.5 * float(m @ np.einsum("ij,ij->i", v, v))
    potential = -float(m @ (np.asarray(positions, float) @ np.asarray(gravity, float)))
    return kinetic, potential


def placed(v, p, q) -> np.ndarray:
    """Vertices ``v`` (collider frame) in the world: rotated by ``q`` (x, y, z, w), moved by ``p``."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_quat(np.asarray(q, float)).apply(np.asarray(v, float)) + np.asarray(p)


def collider_meshes(spec, extent: float) -> list:
    """One (vertices (V, 3) float32, faces (F, 3) uint32) per collider of the scene ``spec``,
    in the collider's own frame and in metres (the world's pose places it): boxes, spheres,
    capsules (axis z, ``length`` between the cap centres), finite planes as a quad in z = 0,
    infinite planes as a quad ``6 × extent`` wide, meshes as loaded; times ``scale``."""
    import trimesh

    from ..scene import _collider_mesh  # open surfaces too, as the world takes them

    out = []
    if spec is None:
        return out
    F = spec.length_factor()
    for c in spec.colliders:
        if c.mesh is not None:
            m = _collider_mesh(c.mesh, c.up)
            v, f = np.asarray(m.vertices, float), np.asarray(m.faces)
        else:
            p = c.primitive
            kind = p["kind"]
            if kind == "box":
                m = trimesh.creation.box(extents=p["size"])
            elif kind == "sphere":
                m = trimesh.creation.icosphere(subdivisions=3, radius=p["radius"])
            elif kind == "capsule":
                m = trimesh.creation.capsule(height=p["length"], radius=p["radius"], count=[24, 24])
            else:  # a plane: finite (size) or the half-space z <= 0, drawn as a large quad
                sx, sy = p.get("size") or (6.0 * extent / F, 6.0 * extent / F)
                v = np.array([[-sx, -sy, 0], [sx, -sy, 0], [sx, sy, 0], [-sx, sy, 0]]) / 2
                m = trimesh.Trimesh(v, [[0, 1, 2], [0, 2, 3]], process=False)
            v, f = np.asarray(m.vertices, float), np.asarray(m.faces)
        s = np.broadcast_to(np.asarray(c.scale, float), (3,)) * F
        out.append((np.asarray(v * s, np.float32), np.asarray(f, np.uint32)))
    return out
