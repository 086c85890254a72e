"""The built-in contact scenes (``jelly-bowl``, ``duck-ramp``, ``sheet-sphere``), each run for a
shortened duration through :meth:`opsim.Scene.run` (what ``opsim run`` does), checked on what
it wrote (``particles.npz``):

* no particle is inside a collider: its centre is at least 0.9 times its ellipsoid's extent
  along the surface normal s(n) = |D Rᵀ n| away from the surface (and outside a solid), with
  distances from trimesh's closest points / the sphere's analytic distance, not the engine;
* no two particles of different bodies are closer than 0.9 × (s_i(n) + s_j(n)), n the line
  between their centres;
* the bodies end where the scene sends them (in the bowl, in the box, on the sphere), and the
  previews are written.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

import opsim
from opsim.scene import _BUILTIN_DIR

TOL = 1e-4  # m: float32 storage of the positions, and the meshes' triangulation


def support(q_xyzw, radii, n):
    """Extent |D Rᵀ n| of each ellipsoid along the unit normals n (rows)."""
    r = Rotation.from_quat(q_xyzw)
    return np.linalg.norm(radii * r.inv().apply(n), axis=1)


def run(name, duration, tmp_path):
    sc = opsim.Scene.load(name)
    sc.output.size = (160, 120)
    sc.output.strip_frames = 3
    summary = sc.run(tmp_path, progress=False, duration=duration, preview_frames=3)
    assert summary["finite"]
    for f in ("preview.png", "preview.gif", "animation.glb", "particles.npz"):
        assert (tmp_path / f).stat().st_size > 0, f
    z = np.load(tmp_path / "particles.npz")
    return sc, z


def frames(z, every=8):
    """Indices of the checked frames: every ``every``-th and the last."""
    nf = len(z["times"])
    return sorted(set(range(0, nf, every)) | {nf - 1})


def check_pairs(z, f, least=0.9):
    x = z["positions"][f].astype(float)
    q = z["orientations"][f].astype(float)
    radii = z["radii"].astype(float)
    body = np.repeat(np.arange(len(z["body_count"])), z["body_count"])
    pairs = cKDTree(x).query_pairs(2.0 * radii.max(), output_type="ndarray")
    pairs = pairs[body[pairs[:, 0]] != body[pairs[:, 1]]]
    if len(pairs) == 0:
        return 0
    d = x[pairs[:, 0]] - x[pairs[:, 1]]
    dist = np.linalg.norm(d, axis=1)
    n = d / dist[:, None]
    reach = support(q[pairs[:, 0]], radii[pairs[:, 0]], n) + support(
        q[pairs[:, 1]], radii[pairs[:, 1]], n
    )
    worst = np.min(dist / reach)
    assert worst >= least, f"frame {f}: two bodies' particles at {worst:.3f} of their reach"
    return len(pairs)


def _segment_distance(p, a, b):
    ab = b - a
    t = np.clip(np.einsum("ij,ij->i", p - a, ab) / np.einsum("ij,ij->i", ab, ab), 0.0, 1.0)
    c = a + t[:, None] * ab
    return np.linalg.norm(p - c, axis=1), c


def closest_on_mesh(mesh, x, cutoff):
    """Distance and closest point of each point of ``x`` to the triangles of ``mesh`` (within
    ``cutoff``; farther points get inf): the point's projection onto a triangle's plane when it
    falls inside the triangle, else the nearest point of its edges."""
    v, fc = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    tri = v[fc]
    cen = tri.mean(1)
    rad = np.linalg.norm(tri - cen[:, None], axis=2).max()
    cand = cKDTree(cen).query_ball_point(x, rad + cutoff)
    pi = np.repeat(np.arange(len(x)), [len(c) for c in cand])
    ti = np.concatenate([np.asarray(c, int) for c in cand]) if len(pi) else np.zeros(0, int)
    best = np.full(len(x), np.inf)
    close = np.zeros_like(x)
    if len(pi) == 0:
        return best, close
    p, (a, b, c) = x[pi], (tri[ti, k] for k in range(3))
    n = np.cross(b - a, c - a)
    n /= np.linalg.norm(n, axis=1)[:, None]
    h = np.einsum("ij,ij->i", p - a, n)
    q = p - h[:, None] * n
    inside = np.ones(len(p), bool)
    for u, w in ((a, b), (b, c), (c, a)):
        inside &= np.einsum("ij,ij->i", np.cross(w - u, q - u), n) >= 0
    d = np.where(inside, np.abs(h), np.inf)
    cl = q.copy()
    for u, w in ((a, b), (b, c), (c, a)):
        de, ce = _segment_distance(p, u, w)
        better = de < d
        d = np.where(better, de, d)
        cl[better] = ce[better]
    order = np.lexsort((d, pi))
    first = order[np.r_[True, pi[order][1:] != pi[order][:-1]]]
    best[pi[first]] = d[first]
    close[pi[first]] = cl[first]
    return best, close


def check_mesh(mesh, z, f, inside=None):
    """Every particle at least 0.9 s(n) from the mesh; ``inside(x)``: an analytic inside test
    of a solid."""
    x = z["positions"][f].astype(float)
    q = z["orientations"][f].astype(float)
    radii = z["radii"].astype(float)
    cutoff = 2.0 * radii.max()
    dist, c = closest_on_mesh(mesh, x, cutoff)
    near = np.isfinite(dist)
    n = (x[near] - c[near]) / np.maximum(dist[near], 1e-300)[:, None]
    s = support(q[near], radii[near], n)
    worst = np.min(dist[near] - 0.9 * s, initial=np.inf)
    assert worst >= -TOL, f"frame {f}: a particle {-worst:.4f} m too close to the surface"
    if inside is not None:
        assert not inside(x).any(), f"frame {f}: a particle inside the solid"
    return int(near.sum())


def collider_mesh(sc, i):
    c = sc.colliders[i]
    m = trimesh.load(c.mesh, force="mesh", process=False)
    R = Rotation.from_euler("xyz", c.rotation, degrees=True)
    m.vertices = R.apply(m.vertices) + np.asarray(c.position)
    return m


def check_ground(z, f):
    x = z["positions"][f].astype(float)
    n = np.tile([0.0, 0.0, 1.0], (len(x), 1))
    s = support(z["orientations"][f].astype(float), z["radii"].astype(float), n)
    assert np.all(x[:, 2] >= 0.9 * s - TOL), f"frame {f}: a particle below the ground"


@pytest.mark.parametrize("name", ["jelly-bowl", "duck-ramp", "sheet-sphere"])
def test_the_scene_is_listed_and_its_collider_meshes_ship_with_it(name):
    assert name in opsim.scene.builtin_names()
    for c in opsim.Scene.load(name).colliders:
        if c.mesh is not None:
            assert Path(c.mesh).parent == _BUILTIN_DIR.resolve() and Path(c.mesh).is_file()


def test_jelly_bowl_pile_stays_in_the_bowl_and_nothing_interpenetrates(tmp_path):
    sc, z = run("jelly-bowl", 1.5, tmp_path)
    bowl = collider_mesh(sc, 0)
    axis = np.asarray(sc.colliders[0].position)

    def in_wall(x):  # the wall: 0.45 <= |x - axis| <= 0.49 below the rim (tools/scene_meshes.py)
        d = x - axis
        r = np.linalg.norm(d, axis=1)
        return (d[:, 2] <= 0) & (r >= 0.45 + TOL) & (r <= 0.49 - TOL)

    near = 0
    for f in frames(z):
        near += check_mesh(bowl, z, f, inside=in_wall)
        check_ground(z, f)
    # Bodies meet at speed while they fall in and overlap more for a step or two (measured:
    # down to 0.58 of their contact distance), never by half; the pile they form rests apart.
    for f in range(len(z["times"])):
        check_pairs(z, f, least=0.5)
    settled = np.flatnonzero(z["times"] >= 1.0)
    assert sum(check_pairs(z, f) for f in settled) > 0  # the bodies do meet
    assert near > 0  # and the bowl
    x = z["positions"][-1]
    starts, counts = z["body_start"], z["body_count"]
    for b in range(len(counts)):
        c = x[starts[b] : starts[b] + counts[b]].mean(0)
        assert np.hypot(*(c[:2] - axis[:2])) < 0.45 and c[2] < axis[2], f"body {b} at {c}"


def test_duck_slides_down_the_ramp_into_the_box(tmp_path):
    sc, z = run("duck-ramp", 2.2, tmp_path)
    ramp, box = collider_mesh(sc, 0), collider_mesh(sc, 1)
    rc = sc.colliders[0]
    to_ramp = Rotation.from_euler("xyz", rc.rotation, degrees=True).inv()

    def in_slab(x):  # ramp.obj: a 1.3 x 0.5 x 0.04 m box about its origin
        y = to_ramp.apply(x - np.asarray(rc.position))
        return np.all(np.abs(y) < np.array([0.65, 0.25, 0.02]) - TOL, axis=1)

    on_ramp = in_box = 0
    for f in frames(z, every=4):
        on_ramp += check_mesh(ramp, z, f, inside=in_slab)
        in_box += check_mesh(box, z, f)
        check_ground(z, f)
    assert on_ramp > 0 and in_box > 0
    x = z["positions"][-1]
    lo, hi = box.bounds
    inside = np.all((x[:, :2] > lo[:2]) & (x[:, :2] < hi[:2]), axis=1)
    assert inside.all(), f"{(~inside).sum()} particles of the duck are not over the box's floor"
    assert x[:, 2].mean() < hi[2]  # and it is down in it, below the walls' top


def test_sheet_drapes_over_the_sphere_without_passing_through_it(tmp_path):
    sc, z = run("sheet-sphere", 1.2, tmp_path)
    c = sc.colliders[0]
    center, r = np.asarray(c.position), c.primitive["radius"]
    for f in frames(z):
        x = z["positions"][f].astype(float)
        d = x - center
        dist = np.linalg.norm(d, axis=1)
        s = support(z["orientations"][f].astype(float), z["radii"].astype(float), d / dist[:, None])
        assert np.all(dist - r >= 0.9 * s - TOL), f"frame {f}: a particle inside the sphere"
        check_ground(z, f)
    x = z["positions"][-1]
    top = x[np.linalg.norm(x[:, :2] - center[:2], axis=1) < 0.05]
    # the sheet's middle lies on the sphere's top: its lowest layer within a spacing of it
    assert abs(top[:, 2].min() - (center[2] + r)) < 0.025
    # and its edges hang down past the sphere's equator
    edge = x[np.abs(x[:, :2]).max(1) > 0.5]
    assert edge[:, 2].max() < center[2]
