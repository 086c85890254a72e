"""The Python API of the engine: the two pure functions, the world, and bad input."""

from __future__ import annotations

import numpy as np
import pytest

import opsim


def random_rotation(rng):
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] *= -1
    return q


def quat_of(R):
    """(x, y, z, w) of a rotation matrix (Shepperd's method, independent of opsim)."""
    t = np.trace(R)
    if t > 0:
        s = np.sqrt(t + 1) * 2
        return np.array(
            [(R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s, s / 4]
        )
    i = int(np.argmax(np.diag(R)))
    j, k = (i + 1) % 3, (i + 2) % 3
    s = np.sqrt(1 + R[i, i] - R[j, j] - R[k, k]) * 2
    q = np.zeros(4)
    q[i] = s / 4
    q[j] = (R[j, i] + R[i, j]) / s
    q[k] = (R[k, i] + R[i, k]) / s
    q[3] = (R[k, j] - R[j, k]) / s
    return q


def rot_of(q):
    x, y, z, w = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def svd_polar(A):
    U, s, Vt = np.linalg.svd(A)
    D = np.diag([1, 1, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


# --- polar_rotation -----------------------------------------------------------------------


def test_polar_rotation_is_a_proper_rotation_matching_svd():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(2000, 3, 3))
    A[1::2, :, 0] *= -1  # inverted half
    R = opsim.polar_rotation(A)
    assert R.shape == A.shape
    assert np.allclose(np.einsum("nji,njk->nik", R, R), np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(R), 1.0, atol=1e-12)
    for a, r in zip(A, R):
        s = np.linalg.svd(a, compute_uv=False)
        if s[1] - s[2] > 1e-3:
            assert np.abs(r - svd_polar(a)).max() < 1e-9


def test_polar_rotation_of_rank_deficient_matrices_is_a_rotation():
    rng = np.random.default_rng(1)
    u, v, w = rng.normal(size=(3, 3))
    for A in (np.outer(u, v), np.outer(u, v) + np.outer(w, u), np.zeros((3, 3))):
        R = opsim.polar_rotation(A)
        assert np.isclose(np.linalg.det(R), 1.0)
        assert np.trace(R.T @ A) >= np.trace(svd_polar(A).T @ A) - 1e-9


def test_polar_rotation_rejects_bad_shapes_and_nan():
    with pytest.raises(ValueError, match="A: expected shape"):
        opsim.polar_rotation(np.zeros((2, 3)))
    with pytest.raises(ValueError, match="NaN"):
        opsim.polar_rotation(np.full((3, 3), np.nan))


# --- shape_match --------------------------------------------------------------------------


@pytest.mark.parametrize("mode", ["rigid", "linear", "quadratic"])
@pytest.mark.parametrize("oriented", [False, True])
def test_rigid_motion_of_the_rest_shape_gives_goals_at_current(mode, oriented):
    rng = np.random.default_rng(2)
    for _ in range(50):
        n = int(rng.integers(12, 30))
        rest = rng.normal(size=(n, 3))
        m = rng.uniform(0.1, 2, n)
        R = random_rotation(rng)
        cur = rest @ R.T + rng.normal(size=3) * 3
        kw = {}
        if oriented:
            q_rest = rng.normal(size=(n, 4))
            q_rest /= np.linalg.norm(q_rest, axis=1, keepdims=True)
            q_now = np.array([quat_of(R @ rot_of(q)) for q in q_rest])
            kw = dict(
                rest_orientations=q_rest, orientations=q_now, radii=rng.uniform(0.05, 0.5, (n, 3))
            )
        res = opsim.shape_match(rest, cur, m, mode=mode, beta=0.6, **kw)
        assert np.abs(res.goals - cur).max() < 1e-9
        assert np.abs(res.rotation - R).max() < 1e-9


def test_shape_match_agrees_with_numpy_svd_reference_with_orientations():
    """Reference: A = Σ m (x−c)(x̄−c̄)ᵀ + Σ (1/5) m R_i D R̄_iᵀ computed here, R by numpy's SVD."""
    rng = np.random.default_rng(3)
    for _ in range(300):
        n = int(rng.integers(3, 15))
        rest = rng.normal(size=(n, 3))
        cur = rest + 0.3 * rng.normal(size=(n, 3))
        m = rng.uniform(0.1, 2, n)
        qr = rng.normal(size=(n, 4))
        qn = rng.normal(size=(n, 4))
        radii = rng.uniform(0.05, 0.6, (n, 3))
        c0, c = m @ rest / m.sum(), m @ cur / m.sum()
        A = ((cur - c) * m[:, None]).T @ (rest - c0)
        for i in range(n):
            A += m[i] / 5 * rot_of(qn[i]) @ np.diag(radii[i] ** 2) @ rot_of(qr[i]).T
        res = opsim.shape_match(rest, cur, m, rest_orientations=qr, orientations=qn, radii=radii)
        assert np.allclose(res.moment, A, atol=1e-12 * (1 + np.abs(A).max()))
        s = np.linalg.svd(A, compute_uv=False)
        if s[1] - s[2] > 1e-4 * s[0]:
            R = svd_polar(A)
            assert np.abs(res.rotation - R).max() < 1e-9
            assert np.abs(res.goals - ((rest - c0) @ R.T + c)).max() < 1e-9
        assert np.allclose(res.center, c)


def test_printed_DR_order_is_not_what_shape_match_uses():
    """docs/theory.md §3: the printed (1/5) m D R agrees with R D R̄ᵀ only for spheres."""
    rng = np.random.default_rng(4)
    q_rest, q_now = rng.normal(size=(1, 4)), rng.normal(size=(1, 4))
    radii = np.array([[0.5, 0.2, 0.1]])
    res = opsim.shape_match(
        np.zeros((1, 3)),
        np.zeros((1, 3)),
        [1.0],
        rest_orientations=q_rest,
        orientations=q_now,
        radii=radii,
    )
    D = np.diag(radii[0] ** 2)
    ours = rot_of(q_now[0]) @ D @ rot_of(q_rest[0]).T / 5
    printed = D @ rot_of(q_now[0]) / 5
    assert np.allclose(res.moment, ours, atol=1e-14)
    assert np.abs(res.moment - printed).max() > 1e-3


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(rest=np.zeros((0, 3)), current=np.zeros((0, 3)), masses=[]), "rest: empty"),
        (
            dict(rest=np.zeros((3, 3)), current=np.zeros((2, 3)), masses=[1, 1, 1]),
            "current: expected shape",
        ),
        (
            dict(rest=np.zeros((3, 3)), current=np.zeros((3, 3)), masses=[1, 1]),
            "masses: expected 3",
        ),
        (
            dict(rest=np.zeros((3, 3)), current=np.zeros((3, 3)), masses=[0, 0, 0]),
            "masses: all masses are zero",
        ),
        (
            dict(rest=np.zeros((3, 3)), current=np.zeros((3, 3)), masses=[1, -1, 1]),
            "masses: entry 1",
        ),
        (dict(rest=[[0, 0, np.nan]], current=[[0, 0, 0]], masses=[1]), "rest: row 0"),
        (dict(rest=[[0, 0, 0]], current=[[0, np.inf, 0]], masses=[1]), "current: row 0"),
        (dict(rest=[[0, 0, 0]], current=[[0, 0, 0]], masses=[1], mode="cubic"), "mode: unknown"),
        (dict(rest=[[0, 0, 0]], current=[[0, 0, 0]], masses=[1], beta=2.0), "beta"),
        (
            dict(rest=[[0, 0, 0]], current=[[0, 0, 0]], masses=[1], orientations=[[0, 0, 0, 1]]),
            "radii: required",
        ),
        (
            dict(
                rest=[[0, 0, 0]],
                current=[[0, 0, 0]],
                masses=[1],
                orientations=[[0, 0, 0, 0]],
                radii=[[1, 1, 1]],
            ),
            "orientations: row 0",
        ),
    ],
)
def test_shape_match_bad_input_names_the_argument(kwargs, message):
    with pytest.raises(ValueError, match=message):
        opsim.shape_match(**kwargs)


# --- World --------------------------------------------------------------------------------


def test_world_state_arrays_read_and_write():
    w = opsim.World()
    h = w.add_body(opsim.Body.box((0.3, 0.2, 0.2), spacing=0.1))
    assert h.count == 12 and w.num_particles == 12
    x = w.positions
    x[:, 2] += 1.0
    w.positions = x
    assert np.allclose(w.positions, x)
    w.velocities = np.ones((12, 3))
    assert np.allclose(w.velocities, 1)
    q = np.tile([0, 0, np.sin(0.1), np.cos(0.1)], (12, 1))
    w.orientations = q
    assert np.allclose(w.orientations, q)
    w.alpha = 0.5
    assert np.allclose(w.alpha, 0.5)
    w.dt, w.iterations, w.damping = 0.01, 3, 0.1
    assert (w.dt, w.iterations, w.damping) == (0.01, 3, 0.1)
    w.step(5)
    assert np.isclose(w.time, 0.05)


def test_bad_world_input_raises_before_any_change():
    w = opsim.World()
    w.add_body(opsim.Body.box((0.2, 0.2, 0.2), spacing=0.1))
    before = w.positions.copy()
    with pytest.raises(ValueError, match="positions: expected shape"):
        w.positions = np.zeros((3, 3))
    with pytest.raises(ValueError, match="positions: row 2"):
        bad = before.copy()
        bad[2, 1] = np.nan
        w.positions = bad
    with pytest.raises(ValueError, match="dt"):
        w.dt = 0
    with pytest.raises(ValueError, match="dt"):
        w.dt = -1
    with pytest.raises(ValueError, match="iterations"):
        w.iterations = 0
    with pytest.raises(ValueError, match="alpha"):
        w.alpha = 1.5
    with pytest.raises(ValueError, match="n: must be"):
        w.step(-1)
    assert np.array_equal(w.positions, before)
    with pytest.raises(ValueError, match="dt"):
        opsim.World(dt=0)
    with pytest.raises(ValueError, match="iterations"):
        opsim.World(iterations=0)
    with pytest.raises(ValueError, match="solver"):
        opsim.World(solver="newton")
    assert w.num_particles == 8


@pytest.mark.parametrize(
    "make, message",
    [
        (
            lambda: opsim.Body.from_points(np.zeros((0, 3)), density=1, spacing=1),
            "points: a body needs",
        ),
        (
            lambda: opsim.Body.from_points(
                [[0, 0, 0], [5, 0, 0]], density=1, spacing=1, group_radius=1
            ),
            "links no two",
        ),
        (
            lambda: opsim.Body.from_points(
                [[0, 0, 0], [1, 0, 0], [9, 0, 0]], density=1, spacing=1, group_radius=1.5
            ),
            "particle 2",
        ),
        (
            lambda: opsim.Body.from_points([[0, 0, 0], [1, 0, 0]], masses=[0, 0], spacing=1),
            "all masses are zero",
        ),
        (
            lambda: opsim.Body.from_points([[0, 0, 0], [1, 0, 0]], masses=[1, -1], spacing=1),
            "masses",
        ),
        (
            lambda: opsim.Body.from_points([[0, 0, 0], [np.nan, 0, 0]], density=1, spacing=1),
            "points: row 1",
        ),
        (lambda: opsim.Body.box(spacing=0), "spacing"),
        (lambda: opsim.Body.box(spacing=1e-4), "too many"),
        (lambda: opsim.Body.box(spacing=0.1, mode="cubic"), "mode"),
        (lambda: opsim.Body.box(spacing=0.1, alpha=2), "alpha"),
    ],
)
def test_bad_body_input_names_the_problem(make, message):
    with pytest.raises(ValueError, match=message):
        make()


def test_failed_add_body_leaves_world_unchanged():
    w = opsim.World()
    w.add_body(opsim.Body.box((0.2, 0.2, 0.2), spacing=0.1))
    body = opsim.Body.box((0.2, 0.2, 0.2), spacing=0.1)
    body.groups, body.edges = [[0, 1], [99]], None
    with pytest.raises(ValueError, match="groups"):
        w.add_body(body)
    assert w.num_particles == 8 and len(w.bodies) == 1
    w.step(2)


def test_momentum_conserved_and_determinism_across_threads():
    def run(threads):
        w = opsim.World(gravity=(0, 0, 0), threads=threads)
        w.add_body(opsim.Body.box(counts=(6, 5, 4), spacing=0.1, mode="linear", beta=0.5))
        rng = np.random.default_rng(5)
        w.positions = w.positions + 0.01 * rng.normal(size=(120, 3))
        w.velocities = rng.normal(size=(120, 3))
        p0 = w.linear_momentum()
        w.step(100)
        return w, p0

    w1, p0 = run(1)
    assert w1.num_lattice_bodies == 1  # the box-sum path
    assert np.abs(w1.linear_momentum() - p0).max() < 1e-10 * w1.masses.sum()
    w2, _ = run(2)
    assert np.array_equal(w1.positions, w2.positions)
    assert np.array_equal(w1.orientations, w2.orientations)


def test_pinned_particles_stay_and_a_cantilever_sags():
    body = opsim.Body.box((1.0, 0.2, 0.2), spacing=0.1).pin(lambda p: p[:, 0] < 0.1)
    w = opsim.World(dt=1 / 60, iterations=5)
    w.add_body(body)
    assert w.num_lattice_bodies == 1
    x0 = w.positions
    w.step(120)
    x = w.positions
    assert np.array_equal(x[body.pinned], x0[body.pinned])
    tip = x0[:, 0] > 0.9
    assert (x[tip, 2] - x0[tip, 2]).mean() < -1e-3


def test_drop_on_ground_comes_to_rest_above_it():
    for dt, alpha in [(1 / 60, 0.5), (1 / 30, 1.0)]:
        w = opsim.World(dt=dt, iterations=10)
        w.add_ground()
        w.add_body(
            opsim.Body.box((0.4, 0.4, 0.4), spacing=0.1, alpha=alpha).translated((0, 0, 0.5))
        )
        for _ in range(int(3 / dt)):
            w.step(1)
            assert w.positions[:, 2].min() > 0
        assert np.abs(w.velocities).max() < 0.05
        assert abs(w.positions[:, 2].min() - 0.05) < 0.02


def _turned_box(lattice=True):
    """A 9×7×5 box turned 0.3 rad about z and 0.2 about x (its positions on no axis-aligned
    lattice levels), one end pinned; ``lattice=False`` drops its lattice sites."""
    b = opsim.Body.box(counts=(9, 7, 5), spacing=0.05, oriented=True)
    a, c = 0.3, 0.2
    rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    rx = np.array([[1, 0, 0], [0, np.cos(c), -np.sin(c)], [0, np.sin(c), np.cos(c)]])
    x = b.positions @ (rx @ rz).T
    body = opsim.Body(**{**b.__dict__, "positions": x, "orientations": None})
    if not lattice:
        body.lattice = None
    return body.pin(np.arange(body.n) < 35)


def test_a_turned_box_takes_the_box_sum_path_from_its_lattice_sites():
    # The box sums and the membership loop add the same terms in another order: the same
    # motion to rounding, while only the sites make the engine see the lattice.
    runs = {}
    for lattice in (True, False):
        w = opsim.World(dt=1 / 60, iterations=10, contact=False)
        w.add_body(_turned_box(lattice))
        w.step(60)
        runs[lattice] = (w.num_lattice_bodies, w.positions, w.orientations)
    assert runs[True][0] == 1 and runs[False][0] == 0
    x0 = _turned_box().positions
    size = np.ptp(x0, axis=0).max()
    assert np.abs(runs[True][1] - x0).max() > 0.05 * size  # it moved (sagged and swung)
    assert np.abs(runs[True][1] - runs[False][1]).max() < 1e-12 * size
    assert np.abs(np.abs((runs[True][2] * runs[False][2]).sum(1)) - 1).max() < 1e-12


def test_lattice_sites_that_do_not_match_the_groups_are_ignored():
    body = _turned_box()
    body.lattice = body.lattice[np.random.default_rng(1).permutation(body.n)]
    w = opsim.World(contact=False)
    w.add_body(body)
    assert w.num_lattice_bodies == 0
    ref = opsim.World(contact=False)
    ref.add_body(_turned_box(lattice=False))
    w.step(5)
    ref.step(5)
    assert np.array_equal(w.positions, ref.positions)


def test_bad_lattice_sites_name_the_argument():
    body = _turned_box()
    with pytest.raises(ValueError, match="lattice"):
        opsim.Body(**{**body.__dict__, "lattice": body.lattice[:-1]})
    with pytest.raises(ValueError, match="lattice"):
        opsim.Body(**{**body.__dict__, "lattice": body.lattice + 0.5})
    w = opsim.World()
    args = (body.positions, body.masses, [False] * body.n, body.radii, np.ones(body.n))
    with pytest.raises(ValueError, match="lattice_sites"):
        w._w.add_body(*args, True, "rigid", 0.0, None, body.edges, lattice_sites=-body.lattice)
    with pytest.raises(ValueError, match="lattice_sites"):
        w._w.add_body(*args, True, "rigid", 0.0, None, body.edges, lattice_sites=body.lattice[:3])
    assert w.num_particles == 0


def test_a_mesh_cylinder_filled_on_a_lattice_takes_the_box_sum_path():
    # Its curved side cuts cells whose particles sit at their parts' centroids (no lattice
    # levels), while its groups are the cells' stencils.
    import trimesh

    mesh = trimesh.creation.cylinder(radius=0.16, height=0.5, sections=48)
    body = opsim.Body.from_mesh(mesh, spacing=0.05, sampling="lattice")
    assert body.lattice is not None
    w = opsim.World(contact=False)
    w.add_body(body)
    assert w.num_lattice_bodies == 1
    plain = opsim.World(contact=False)
    plain.add_body(opsim.Body(**{**body.__dict__, "lattice": None}))
    assert plain.num_lattice_bodies == 0  # the positions alone do not show the lattice
