"""Geometry: loading and checking meshes, filling solids with particles, ellipsoids, voxels."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

import opsim
from opsim.geometry import (
    Voxels,
    blue_noise,
    body_from_mesh,
    connectivity,
    contains,
    fit_ellipsoids,
    lattice,
    load_mesh,
    make_primitive,
    primitives,
)


def winding_number(mesh, pts):
    """Generalised winding number (Jacobson et al. 2013): an inside test independent of the
    ray parity used by the sampler; ~1 inside, ~0 outside."""
    out = []
    T = np.asarray(mesh.triangles)
    for s in range(0, len(pts), 64):
        tri = T[None] - pts[s : s + 64, None, None, :]
        a, b, c = tri[:, :, 0], tri[:, :, 1], tri[:, :, 2]
        la, lb, lc = (np.linalg.norm(x, axis=-1) for x in (a, b, c))
        det = np.einsum("pfi,pfi->pf", a, np.cross(b, c))
        den = (
            la * lb * lc + np.einsum("pfi,pfi->pf", a, b) * lc + np.einsum("pfi,pfi->pf", b, c) * la
        )
        den += np.einsum("pfi,pfi->pf", c, a) * lb
        out.append(np.arctan2(det, den).sum(1) / (2 * np.pi))
    return np.concatenate(out)


# --- sampling --------------------------------------------------------------------------------
@pytest.mark.parametrize("h", [0.1, 0.05, 0.025])
def test_sphere_lattice_matches_volume_and_mass_within_the_lattice_error(h):
    R, rho = 0.5, 1200.0
    mesh = primitives.sphere(R, subdivisions=4)
    body = body_from_mesh(mesh, spacing=h, density=rho)
    V = mesh.volume
    # Only cells within h·√3/2 of the surface can be misclassified: the error is bounded by
    # that shell's volume, A·h·√3. The lattice does much better (errors cancel).
    shell = mesh.area * h * np.sqrt(3)
    assert abs(body.n * h**3 - V) < shell
    assert abs(body.n * h**3 - V) < 0.12 * mesh.area * h
    # masses from the cells' volume inside the mesh (cut cells): ρV to the quadrature error
    assert body.mass == pytest.approx(rho * V, rel=0.01)


def test_lattice_error_shrinks_with_the_spacing():
    mesh = primitives.sphere(0.5, subdivisions=4)
    err = [abs(lattice(mesh, h).n * h**3 - mesh.volume) / mesh.volume for h in (0.1, 0.05, 0.025)]
    assert err[0] > err[1] > err[2]
    assert err[2] < 0.005


@pytest.mark.parametrize("kind", ["sphere", "torus", "bear", "duck"])
def test_every_particle_lies_inside_the_solid(kind):
    mesh = make_primitive(kind)
    if kind in ("bear", "duck"):
        mesh = getattr(primitives, kind)(resolution=28)
    h = float(np.min(mesh.extents)) / 6
    s = lattice(mesh, h)
    wn = winding_number(mesh, s.positions)
    assert np.all(wn > 0.5), f"{np.sum(wn <= 0.5)} particles outside"
    # and the cells left empty are outside
    occ = s.voxels.occupancy
    idx = np.argwhere(~occ)
    rng = np.random.default_rng(0)
    pick = idx[rng.choice(len(idx), size=min(300, len(idx)), replace=False)]
    out = s.voxels.origin + h * (pick + 0.5)
    assert np.all(winding_number(mesh, out) < 0.5)


def test_sphere_particles_inside_the_analytic_sphere():
    s = lattice(primitives.sphere(0.3), 0.02)
    assert np.linalg.norm(s.positions, axis=1).max() < 0.3


def test_contains_agrees_with_the_winding_number():
    mesh = primitives.bunny(0.5, resolution=28)
    rng = np.random.default_rng(1)
    p = mesh.bounds[0] + (mesh.bounds[1] - mesh.bounds[0]) * rng.random((1500, 3))
    assert np.array_equal(contains(mesh, p), winding_number(mesh, p) > 0.5)


def test_box_lattice_equals_body_box():
    size, h = (0.4, 0.2, 0.3), 0.05
    s = lattice(primitives.box(size), h)
    ref = opsim.Body.box(size, spacing=h, origin=-0.5 * np.array(size))
    assert s.n == ref.n == 8 * 4 * 6
    assert np.allclose(np.sort(s.positions, axis=0), np.sort(ref.positions, axis=0))


def test_voxels_describe_the_particles_and_mesh_for_fem():
    s = lattice(primitives.capsule(0.1, 0.3), 0.04)
    v = s.voxels
    assert isinstance(v, Voxels) and v.occupancy.dtype == bool
    assert v.count == s.n and v.volume == pytest.approx(s.n * 0.04**3)
    assert np.allclose(v.centers(), s.cells)  # cut cells' particles sit at their centroids
    dom = pytest.importorskip("opsim.fem.mesh").VoxelDomain(v.occupancy, v.spacing, tuple(v.origin))
    assert dom is not None
    dom2 = v.to_domain()
    assert type(dom2) is type(dom)


def test_blue_noise_fills_the_solid_with_the_exact_mass():
    mesh = primitives.sphere(0.3)
    s = blue_noise(mesh, 0.05, seed=3)
    target = round(mesh.volume / 0.05**3)
    assert s.n == target
    assert s.volumes.sum() == pytest.approx(mesh.volume)
    assert np.all(winding_number(mesh, s.positions) > 0.5)
    from scipy.spatial import cKDTree

    d, _ = cKDTree(s.positions).query(s.positions, k=2)
    assert d[:, 1].min() > 0.5 * 0.05  # well spread: no two particles close together
    body = body_from_mesh(mesh, spacing=0.05, sampling="blue-noise", density=500.0)
    assert body.mass == pytest.approx(500.0 * mesh.volume)
    assert body.voxels is None


def test_connectivity_radius_and_knn():
    pts = opsim.Body.box((0.3, 0.3, 0.3), spacing=0.1).positions
    e = connectivity(pts, radius=0.1 * 1.01)
    assert len(e) == 3 * 3 * 2 * 3  # 6-neighbour lattice edges of a 3x3x3 block
    e = connectivity(pts, k=6)
    deg = np.bincount(e.ravel(), minlength=len(pts))
    assert deg.min() >= 6
    assert np.all(e[:, 0] < e[:, 1])


# --- ellipsoids ------------------------------------------------------------------------------
def test_ellipsoid_radii_are_clamped_and_flattened_along_the_surface_normal():
    mesh = primitives.sphere(0.5, subdivisions=4)
    h = 0.05
    s = lattice(mesh, h)
    radii, q = fit_ellipsoids(mesh, s.positions, h / 2)
    assert radii.min() >= h / 4 - 1e-12 and radii.max() <= h / 2 + 1e-12
    from scipy.spatial.transform import Rotation

    R = Rotation.from_quat(q).as_matrix()
    assert np.allclose(np.linalg.det(R), 1.0)
    flat = np.nonzero(radii.min(1) < 0.999 * h / 2)[0]
    assert len(flat) > 0.1 * s.n
    for i in flat:
        k = np.argmin(radii[i])
        axis = R[i][:, k]
        radial = s.positions[i] / np.linalg.norm(s.positions[i])
        assert abs(axis @ radial) > 0.9  # the short axis points along the normal
        # and the ellipsoid reaches the surface no farther than the radius allows
        d = 0.5 - np.linalg.norm(s.positions[i])
        assert radii[i, k] == pytest.approx(np.clip(d, h / 4, h / 2), abs=0.15 * h)
    deep = np.linalg.norm(s.positions, axis=1) < 0.5 - h
    assert np.allclose(radii[deep], h / 2)


def test_from_mesh_builds_a_body_that_falls_and_lands():
    body = opsim.Body.from_mesh(primitives.bear(0.4), spacing=0.04, density=1000.0)
    assert body.oriented and body.orientations is not None
    assert body.mesh.is_watertight
    w = opsim.World(dt=1 / 60, iterations=10)
    w.add_body(opsim.geometry.transformed(body, None, (0, 0, 0.5)))
    w.add_ground()
    w.step(90)
    assert np.all(np.isfinite(w.positions)) and w.positions[:, 2].min() > 0


# --- files and bad input ---------------------------------------------------------------------
@pytest.mark.parametrize("ext", ["obj", "stl", "ply", "glb", "off"])
def test_surface_formats_load_back(tmp_path, ext):
    mesh = primitives.torus(0.3, 0.1)
    path = tmp_path / f"torus.{ext}"
    mesh.export(path)
    m = load_mesh(path)
    assert m.is_watertight and m.volume == pytest.approx(mesh.volume, rel=1e-5)
    b = opsim.Body.from_mesh(path, spacing=0.05)
    assert b.n > 0


def test_volume_mesh_boundary_through_meshio(tmp_path):
    import meshio

    # a unit cube split into 5 tetrahedra, one of them inverted on purpose
    p = np.array(
        [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]],
        float,
    )
    tets = np.array([[0, 1, 3, 4], [1, 2, 3, 6], [1, 4, 5, 6], [3, 6, 7, 4], [1, 6, 3, 4]])
    path = tmp_path / "cube.vtu"
    meshio.write(path, meshio.Mesh(p, [("tetra", tets)]))
    m = load_mesh(path)
    assert m.is_watertight and m.volume == pytest.approx(1.0)
    assert len(m.faces) == 12
    hexes = np.array([[0, 1, 2, 3, 4, 5, 6, 7]])
    path = tmp_path / "cube_hex.vtk"
    meshio.write(path, meshio.Mesh(p * 0.5, [("hexahedron", hexes)]))
    assert load_mesh(path).volume == pytest.approx(0.125)


def test_missing_mesh_file_names_the_file(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"nothere\.obj: mesh file not found"):
        opsim.Body.from_mesh(tmp_path / "nothere.obj", spacing=0.1)


def test_open_mesh_is_refused_with_a_repair_offer_and_repaired_on_request(tmp_path):
    mesh = primitives.sphere(0.3, subdivisions=2)
    holed = trimesh.Trimesh(mesh.vertices, mesh.faces[2:], process=False)
    path = tmp_path / "holed.stl"
    holed.export(path)
    with pytest.raises(
        ValueError, match=r"holed\.stl: mesh is not watertight \(\d+ open edges\); pass repair=True"
    ):
        opsim.Body.from_mesh(path, spacing=0.05)
    body = opsim.Body.from_mesh(path, spacing=0.05, repair=True)
    assert body.mesh.is_watertight
    assert body.n == lattice(mesh, 0.05).n


def test_zero_volume_and_empty_meshes_are_refused(tmp_path):
    flat = trimesh.Trimesh(
        [[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], [[0, 1, 2], [2, 1, 3], [0, 2, 1], [2, 3, 1]]
    )
    path = tmp_path / "flat.ply"
    flat.export(path)
    with pytest.raises(ValueError, match=r"flat\.ply: encloses zero volume"):
        load_mesh(path)
    with pytest.raises(ValueError, match="encloses zero volume"):
        opsim.Body.from_mesh(flat, spacing=0.1)
    bad = tmp_path / "garbage.obj"
    bad.write_text("this is not a mesh\n")
    with pytest.raises(ValueError, match=r"garbage\.obj"):
        load_mesh(bad)


def test_spacing_that_gives_no_particle_or_too_many(tmp_path):
    ring = primitives.torus(0.3, 0.1)  # one cell centred in the hole
    with pytest.raises(ValueError, match=r"spacing 1 gives no particle.*below about"):
        opsim.Body.from_mesh(ring, spacing=1.0)
    with pytest.raises(ValueError, match=r"spacing 1 gives no particle"):
        opsim.Body.from_mesh(ring, spacing=1.0, sampling="blue-noise")
    mesh = primitives.sphere(0.05)
    with pytest.raises(
        ValueError,
        match=r"spacing 1e-05 gives about [\d,]+ particles, needing about [\d.]+ [TGP]iB of memory",
    ):
        opsim.Body.from_mesh(mesh, spacing=1e-5)
    with pytest.raises(ValueError, match=r"limit 100 particles"):
        opsim.Body.from_mesh(mesh, spacing=0.005, max_particles=100)
    with pytest.raises(ValueError, match="spacing: must be finite and > 0"):
        opsim.Body.from_mesh(mesh, spacing=-1)
