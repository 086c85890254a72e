"""Per-particle ellipsoids fitted to the nearby surface ([OP11] §3, sampling).

A particle of nominal radius r far from the surface is a sphere of radius r; a body from a mesh
gives each particle r = (h/2)(V_i/h³)^{1/3}, half the spacing scaled to the volume V_i it
stands for (a cut cell's smaller share, blue noise's V/N), so its ellipsoid's size follows its
mass. Near the surface its ellipsoid is flattened so that it follows the surface:

1. the faces closer than r are found (exact point–triangle distances);
2. the ellipsoid's axes are the eigenvectors of the weighted normal covariance
   M = Σ_f w_f n_f n_fᵀ of those faces (w_f = area, capped at π r², times 1 − d_f / r), so a
   particle near a flat face gets one axis along its normal, near an edge two, near a corner
   three;
3. along each axis e the radius is the distance from the particle to the nearest of those
   faces that face that way (|n_f · e| ≥ ½), measured along e to the face's tangent plane
   through its closest point, clamped to [r/2, r]. Axes no face looks along keep radius r.

Radii come out in the order of the columns of the particle's rest rotation, as the engine
expects (D = diag(a², b², c²) in the particle frame).
"""

from __future__ import annotations

import numpy as np

__all__ = ["fit_ellipsoids"]


def _matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """(n, 3, 3) proper rotations -> (n, 4) quaternions (x, y, z, w) with w ≥ 0."""
    from scipy.spatial.transform import Rotation

    q = Rotation.from_matrix(R).as_quat()
    q[q[:, 3] < 0] *= -1
    return q


def fit_ellipsoids(mesh, positions, radius: float, *, chunk: int = 4096):
    """Fit ellipsoids to particles at ``positions`` inside ``mesh``.

    Returns ``(radii (n, 3), orientations (n, 4) as (x, y, z, w))``. ``radius`` is the nominal
    radius r, one for all or (n,) one per particle; radii lie in [r/2, r].
    """
    import trimesh
    from scipy.spatial import cKDTree

    pts = np.asarray(positions, float)
    n = len(pts)
    rad = np.broadcast_to(np.asarray(radius, float), (n,)).copy()
    radii = np.repeat(rad[:, None], 3, axis=1)
    R = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
    tri = np.asarray(mesh.triangles, float)
    normals = np.asarray(mesh.face_normals, float)
    areas = np.asarray(mesh.area_faces, float)
    cen = tri.mean(1)
    reach = float(np.max(np.linalg.norm(tri - cen[:, None], axis=2)))
    tree = cKDTree(cen)
    # only particles within r of some face matter: their distance to the nearest centroid is
    # below r + reach
    dmin, _ = tree.query(pts, k=1)
    near = np.nonzero(dmin < rad + reach)[0]
    for s in range(0, len(near), chunk):
        ids = near[s : s + chunk]
        lists = tree.query_ball_point(pts[ids], rad[ids] + reach)
        cnt = np.array([len(x) for x in lists])
        if cnt.sum() == 0:
            continue
        pi = np.repeat(np.arange(len(ids)), cnt)
        fi = np.concatenate([np.asarray(x, int) for x in lists if len(x)])
        cp = trimesh.triangles.closest_point(tri[fi], pts[ids][pi])
        d = np.linalg.norm(cp - pts[ids][pi], axis=1)
        rp = rad[ids][pi]
        m = d < rp
        if not m.any():
            continue
        pi, fi, cp, d, rp = pi[m], fi[m], cp[m], d[m], rp[m]
        nf = normals[fi]
        w = np.minimum(areas[fi], np.pi * rp * rp) * (1.0 - d / rp)
        M = np.zeros((len(ids), 3, 3))
        np.add.at(M, pi, w[:, None, None] * nf[:, :, None] * nf[:, None, :])
        has = np.bincount(pi, minlength=len(ids)) > 0
        _, vec = np.linalg.eigh(M)  # ascending: the last axis is the dominant normal
        vec = vec[:, :, ::-1]
        # deterministic signs and a right-handed frame
        sgn = np.sign(np.sum(vec, axis=1))
        sgn[sgn == 0] = 1
        vec = vec * sgn[:, None, :]
        vec[:, :, 2] = np.cross(vec[:, :, 0], vec[:, :, 1])
        # plane distance of each face along each axis
        plane = np.einsum("ij,ij->i", cp - pts[ids][pi], nf)  # ≥ 0 for a particle inside
        cosines = np.einsum("ij,ijk->ik", nf, vec[pi])  # (pairs, 3): n_f · e_k
        along = np.where(
            np.abs(cosines) >= 0.5,
            np.abs(plane)[:, None] / np.maximum(np.abs(cosines), 1e-12),
            np.inf,
        )
        best = np.full((len(ids), 3), np.inf)
        np.minimum.at(best, pi, along)
        ri = rad[ids][:, None]
        fit = np.clip(np.where(np.isfinite(best), best, ri), 0.5 * ri, ri)
        sel = ids[has]
        radii[sel] = fit[has]
        R[sel] = vec[has]
    return radii, _matrix_to_quat(R)
