"""Masses from the true volume: a lattice body's cut cells hold the volume inside the mesh, and
the particle set carries the solid's mass and second moment (independent reference: the
mesh's own volume and inertia tensor, from its triangles by trimesh)."""

import numpy as np
import pytest

import opsim
from opsim.geometry import primitives
from opsim.geometry.sampling import contains, lattice

RHO = 800.0
SHAPES = {
    "sphere": lambda: primitives.sphere(0.3, subdivisions=4),
    "capsule": lambda: primitives.capsule(0.1, 0.3),
    "torus": lambda: primitives.torus(0.3, 0.1),
}


def _inertia(body):
    """Inertia tensor of the point masses about their centre of mass."""
    m, x = body.masses, body.positions
    q = x - m @ x / m.sum()
    S = np.einsum("i,ij,ik->jk", m, q, q)
    return np.trace(S) * np.eye(3) - S


@pytest.mark.parametrize("sampling", ["lattice", "blue-noise"])
@pytest.mark.parametrize("fraction", [6, 10])
@pytest.mark.parametrize("shape", sorted(SHAPES))
def test_masses_add_up_to_the_solid_and_carry_its_inertia(shape, fraction, sampling):
    mesh = SHAPES[shape]()
    h = float(np.min(mesh.extents)) / fraction
    body = opsim.Body.from_mesh(mesh, spacing=h, density=RHO, sampling=sampling, oriented=False)
    assert body.mass == pytest.approx(RHO * mesh.volume, rel=0.01)
    ref = RHO * np.asarray(mesh.moment_inertia)
    got = _inertia(body)
    # blue noise's equal masses reach nearer the surface than their volume: 3-5 % high
    tol = 0.06 if sampling == "blue-noise" else (0.05 if fraction == 6 else 0.03)
    assert np.allclose(np.diag(got), np.diag(ref), rtol=tol), np.diag(got) / np.diag(ref)


@pytest.mark.parametrize("shape", sorted(SHAPES))
def test_cut_cells_fix_the_old_cell_volume_error(shape):
    """Without cuts (one h³ per centre inside) the coarse lattice is off by several percent;
    with them the volume error is a tenth of that or less."""
    mesh = SHAPES[shape]()
    h = float(np.min(mesh.extents)) / 5
    old = lattice(mesh, h, cut=False).volumes.sum() / mesh.volume - 1
    new = lattice(mesh, h).volumes.sum() / mesh.volume - 1
    assert abs(old) > 0.02
    assert abs(new) < 0.1 * abs(old)


def test_cut_particles_sit_inside_at_the_centroid_of_what_they_hold():
    mesh = primitives.sphere(0.3, subdivisions=4)
    s = lattice(mesh, 0.06)
    moved = np.linalg.norm(s.positions - s.cells, axis=1) > 1e-12
    assert moved.any() and not moved.all()
    assert np.all(contains(mesh, s.positions))
    # a cut cell's centroid lies on the inner side of its centre: towards the sphere's centre
    r_pos = np.linalg.norm(s.positions[moved], axis=1)
    r_cell = np.linalg.norm(s.cells[moved], axis=1)
    got = s.volumes[moved] < 0.06**3
    assert np.mean(r_pos[got] < r_cell[got]) > 0.95
    # cells away from the surface keep h³ at their exact centre
    assert np.all(s.volumes[~moved] == 0.06**3)


def test_an_aligned_box_and_body_box_are_unchanged():
    size, h = (0.4, 0.2, 0.3), 0.05
    s = lattice(primitives.box(size), h)
    assert np.all(s.volumes == h**3)
    assert np.array_equal(s.positions, s.cells)
    ref = opsim.Body.box(size, spacing=h, origin=-0.5 * np.array(size), density=RHO)
    assert np.all(ref.masses == RHO * h**3)


def test_lattice_groups_keep_their_stencils_when_cut_cells_move():
    """Groups are built on the cell centres: a radius-h body has 7-member interior stencils
    and every particle keeps a neighbour, however far its cut cell's centroid moved."""
    mesh = primitives.sphere(0.3, subdivisions=4)
    h = 0.06
    body = opsim.Body.from_mesh(mesh, spacing=h, group_radius=1.01 * h, oriented=False)
    deg = np.bincount(body.edges.ravel(), minlength=body.n)
    assert deg.min() >= 1 and deg.max() == 6


def test_bad_subcells_is_refused():
    with pytest.raises(ValueError, match="subcells"):
        lattice(primitives.sphere(0.3), 0.1, subcells=0)


def test_particle_radii_follow_the_volume_they_stand_for():
    """A whole cell's particle is a sphere of radius h/2; a cut cell's is smaller, in
    proportion to the cube root of its share, and the fitted ellipsoids stay within [r/2, r]."""
    mesh = primitives.sphere(0.3, subdivisions=4)
    h = 0.06
    plain = opsim.Body.from_mesh(mesh, spacing=h, oriented=True, fit_ellipsoids=False)
    share = plain.masses / (1000.0 * h**3)
    whole = share == 1.0
    assert np.all(plain.radii[whole] == h / 2)
    assert np.allclose(plain.radii[~whole] ** 3, (h / 2) ** 3 * share[~whole, None])
    fitted = opsim.Body.from_mesh(mesh, spacing=h, oriented=True)
    r = plain.radii[:, :1]
    assert np.all(fitted.radii >= 0.5 * r - 1e-12) and np.all(fitted.radii <= r + 1e-12)
