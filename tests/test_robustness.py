"""The robustness findings of issue 10, one test per finding, named after the bug it pins.

Each finding was observed on valid or plainly invalid input: a call that never returns, a
silently wrong rotation, an answer that depends on the magnitude of the input, a Rust panic,
invalid input accepted without a word, and energy gained from nothing. What every test expects
is what the public contract says (README, ``docs/engine.md`` "Bad input"): the right answer, or
a ``ValueError`` (``TypeError`` for a wrong type) naming the argument — never a hang, a panic or
a silently wrong answer. The expected answers come from geometry (a rotation by 90° is a rotation
by 90° at any scale; goals of an undeformed group are its positions; masses scaled uniformly do
not change the fit), not from the code under test.

Calls that may never return run in a worker process (the ``guarded`` fixture of conftest.py),
so a hang fails its test after a few seconds instead of stalling the run.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest

import opsim
from conftest import Raised

RZ90 = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
QZ90 = np.array([0.0, 0.0, np.sqrt(0.5), np.sqrt(0.5)])  # (x, y, z, w) of RZ90

HANG_LIMIT = 10.0  # s; a correct call takes microseconds (the issue asks for "within a second")


def _random_rotations(rng, n):
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    x, y, z, w = q.T
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=1,
    )


def _quat_mul(a, b):
    """Hamilton product of (x, y, z, w) quaternions (rows)."""
    ax, ay, az, aw = np.moveaxis(np.asarray(a, float), -1, 0)
    bx, by, bz, bw = np.moveaxis(np.asarray(b, float), -1, 0)
    return np.stack(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ],
        axis=-1,
    )


def _kinetic(world) -> float:
    return float(0.5 * (world.masses * (world.velocities**2).sum(1)).sum())


def _expect_value_error_or(guarded, path, *args, check, **kwargs):
    """Call ``opsim.<path>`` guarded; a ValueError passes, a result must pass ``check``."""
    try:
        out = guarded(path, *args, timeout=HANG_LIMIT, **kwargs)
    except Raised as exc:
        assert exc.kind == "ValueError", f"raised {exc} (expected a result or a ValueError)"
        return None
    check(out)
    return out


# --- hangs ------------------------------------------------------------------------------------
def _goals_equal_positions(x):
    """Rest = current: the goals of every mode are the positions themselves."""

    def check(m):
        assert np.all(np.isfinite(m.goals)), f"non-finite goals {m.goals[:2]}"
        err = np.abs(m.goals - x).max() / np.abs(x).max()
        assert err < 1e-9, f"goals differ from the undeformed positions by {err:.1e} relative"

    return check


def test_quadratic_shape_match_hangs_for_positions_of_1e80(guarded):
    x = 1e80 * np.random.default_rng(0).normal(size=(10, 3))
    _expect_value_error_or(
        guarded, "shape_match", x, x, np.ones(10), mode="quadratic", check=_goals_equal_positions(x)
    )


def test_quadratic_shape_match_hangs_for_masses_of_1e300(guarded):
    x = 100 * np.random.default_rng(1).normal(size=(10, 3))
    _expect_value_error_or(
        guarded,
        "shape_match",
        x,
        x,
        np.full(10, 1e300),
        mode="quadratic",
        check=_goals_equal_positions(x),
    )


def test_quadratic_shape_match_hangs_for_one_rest_entry_of_1e308(guarded):
    rng = np.random.default_rng(2)
    x = rng.normal(size=(10, 3))
    rest = x.copy()
    rest[3, 1] = 1e308
    masses = np.ones(10)

    def check(m):
        assert np.all(np.isfinite(m.goals)), f"non-finite goals {m.goals[:2]}"
        drift = np.abs(masses @ (m.goals - x)).max() / (masses.sum() * np.abs(m.goals).max())
        assert drift < 1e-9, f"goals move the centre of mass ({drift:.1e})"

    _expect_value_error_or(guarded, "shape_match", rest, x, masses, mode="quadratic", check=check)


def test_add_body_hangs_for_an_oriented_quadratic_body_at_1e100(guarded):
    code = """
b = opsim.Body.box(spacing=0.1, counts=(3, 3, 3), mode="quadratic")
big = opsim.Body(positions=b.positions * 1e100, masses=b.masses, radii=b.radii * 1e100,
                 edges=b.edges, mode="quadratic", oriented=True)
w = opsim.World(gravity=(0, 0, 0))
try:
    w.add_body(big)
    w.step(1)
    result = ("added", w.positions, big.positions)
except ValueError as exc:
    result = ("ValueError", str(exc))
"""
    out = guarded.exec(code, timeout=HANG_LIMIT)
    if out[0] == "added":  # at rest, without gravity: nothing moves
        _, x, x0 = out
        assert np.all(np.isfinite(x))
        assert np.abs(x - x0).max() <= 1e-9 * np.abs(x0).max()


# --- wrong rotation ---------------------------------------------------------------------------
def test_polar_rotation_of_a_rotated_reflection_is_not_the_maximiser():
    """A = Q diag(1, 1, −1) Qᵀ: the best rotation reaches tr(RᵀA) = 1 (σ sum with the sign fix);
    the issue saw −2.22 in ~5 % of random Q."""
    Q = _random_rotations(np.random.default_rng(10), 400)
    A = Q @ np.diag([1.0, 1.0, -1.0]) @ np.transpose(Q, (0, 2, 1))
    R = opsim.polar_rotation(A)
    assert np.abs(np.transpose(R, (0, 2, 1)) @ R - np.eye(3)).max() < 1e-12
    assert np.abs(np.linalg.det(R) - 1).max() < 1e-12
    tr = np.einsum("nij,nij->n", R, A)
    bad = np.flatnonzero(tr < 1 - 1e-9)
    assert bad.size == 0, (
        f"{bad.size} of {len(A)} rotated reflections get a non-optimal rotation: "
        f"tr(RᵀA) as low as {tr.min():.3f} (optimum 1)"
    )


def test_quadratic_goals_of_an_undeformed_rank_deficient_group_are_not_its_positions():
    """11 particles on 4 distinct points (rest = current): the quadratic fit is rank-deficient
    with a clean gap (singular values 1, 0.98, 0.83, then rounding), so its pseudo-inverse fit
    reproduces the positions exactly. Observed: goals off by 4e-6 at β = 1, exact after
    translating everything by (1, 1, 1)."""
    x = np.full((11, 3), 0.0625)
    x[0], x[4], x[10] = [1.0, 0.0, 0.0625], [0.0625, 0.0625, 1.0], [0.0625, 1.0, 0.0625]
    for t in (0.0, 1.0):
        m = opsim.shape_match(x + t, x + t, np.ones(11), mode="quadratic", beta=1.0)
        err = np.abs(m.goals - (x + t)).max()
        # rounding through the kept modes' conditioning: 1.9e-12 seen (the bug gave 4e-6)
        assert err < 1e-11, f"goals of the undeformed group off by {err:.1e} (offset {t})"


# --- magnitude dependence ---------------------------------------------------------------------
@pytest.mark.parametrize("s", [1e-300, 1e-200, 1e-100, 1e100, 1e200, 1e300, 1.7e308])
def test_polar_rotation_of_a_scaled_rotation_is_identity_at_extreme_scale(guarded, s):
    def check(R):
        err = np.abs(R - RZ90).max()
        assert err < 1e-12, f"polar_rotation({s:g}·Rz90) is off by {err:.1e}: {R.round(3).tolist()}"

    _expect_value_error_or(guarded, "polar_rotation", s * RZ90, check=check)


def test_polar_rotation_drops_a_small_entry_of_a_rank_2_matrix_at_scale_1e103():
    """Found by test_properties: A = [[0, 0, 0], [6e-10, −1, 0], [0, 0, 1]] (rank 2, unique
    maximiser) is exact at scales 1, 1e100 and 1e150, but at 1e103 the rotation is off by 6e-10,
    the small entry itself."""
    A = np.array([[0.0, 0.0, 0.0], [6.00786987e-10, -1.0, 0.0], [0.0, 0.0, 1.0]])
    U, _, Vt = np.linalg.svd(A)
    ref = U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt
    for e in (0, 50, 100, 103, 150, 200):
        err = np.abs(opsim.polar_rotation(10.0**e * A) - ref).max()
        assert err < 1e-13, f"polar_rotation(1e{e}·A) off the SVD answer by {err:.1e}"


@pytest.mark.parametrize("s", [1e-200, 1e-100, 1e100, 1e160, 1e200, 1e250])
def test_rigid_shape_match_is_identity_or_nan_at_extreme_magnitude(guarded, s):
    """Current = rest turned by 90° about z, everything scaled by s: R = Rz90, goals = current."""
    rest = s * np.random.default_rng(3).normal(size=(10, 3))
    cur = rest @ RZ90.T

    def check(m):
        assert np.all(np.isfinite(m.goals)), f"non-finite goals at scale {s:g}"
        err = np.abs(m.rotation - RZ90).max()
        assert err < 1e-12, f"rotation off by {err:.1e} at scale {s:g}: {m.rotation.round(3)}"
        err = np.abs(m.goals - cur).max() / np.abs(cur).max()
        assert err <= 1e-12, f"goals off by {err:.1e} relative at scale {s:g}"

    _expect_value_error_or(guarded, "shape_match", rest, cur, np.ones(10), check=check)


def test_oriented_shape_match_fails_for_radii_of_1e300(guarded):
    """Positions and orientations turned by 90° about z: R = Rz90 whatever the radii."""
    rng = np.random.default_rng(4)
    rest = rng.normal(size=(10, 3))
    q0 = np.tile([0.0, 0.0, 0.0, 1.0], (10, 1))
    q1 = _quat_mul(QZ90, q0)

    def check(m):
        assert np.all(np.isfinite(m.goals)), "non-finite goals for radii 1e300"
        err = np.abs(m.rotation - RZ90).max()
        assert err < 1e-12, f"rotation off by {err:.1e} for radii 1e300: {m.rotation.round(3)}"

    _expect_value_error_or(
        guarded,
        "shape_match",
        rest,
        rest @ RZ90.T,
        np.ones(10),
        rest_orientations=q0,
        orientations=q1,
        radii=np.full((10, 3), 1e300),
        check=check,
    )


@pytest.mark.parametrize("mode", ["rigid", "linear", "quadratic"])
def test_shape_match_gives_nan_goals_for_denormal_masses(guarded, mode):
    """Scaling every mass by the same factor does not change the fit: compare with masses 1."""
    rng = np.random.default_rng(5)
    rest = rng.normal(size=(12, 3))
    cur = rest @ (np.eye(3) + 0.2 * rng.normal(size=(3, 3))).T + 0.5
    ref = opsim.shape_match(rest, cur, np.ones(12), mode=mode, beta=0.5)

    def check(m):
        assert np.all(np.isfinite(m.goals)), f"non-finite goals for masses 1e-310 ({mode})"
        err = np.abs(m.goals - ref.goals).max()
        assert err < 1e-9, f"goals for masses 1e-310 differ from masses 1 by {err:.2f} ({mode})"

    _expect_value_error_or(
        guarded, "shape_match", rest, cur, np.full(12, 1e-310), mode=mode, beta=0.5, check=check
    )


def test_quaternions_beyond_1e154_are_stored_as_zeros():
    """Orientation rows are unit quaternions; a row of norm 1e160 is either refused or stored
    normalised, never as (0, 0, 0, 0)."""
    w = opsim.World(gravity=(0, 0, 0))
    w.add_body(opsim.Body.box(spacing=0.1, counts=(2, 2, 2)))
    q = w.orientations
    q[0] = [0.0, 0.0, 1e160, 1e160]
    try:
        w.orientations = q
    except ValueError as exc:
        assert "orientations" in str(exc)
        return
    stored = w.orientations[0]
    assert np.allclose(stored, [0, 0, np.sqrt(0.5), np.sqrt(0.5)], atol=1e-12), (
        f"orientation row of norm 1.4e160 stored as {stored.tolist()}"
    )


def test_body_orientations_beyond_1e154_are_stored_as_zeros():
    b = opsim.Body.box(spacing=0.1, counts=(2, 2, 2))
    q = np.tile([0.0, 0.0, 0.0, 1.0], (b.n, 1))
    q[0] = [0.0, 0.0, 1e160, 1e160]
    try:
        body = opsim.Body(
            positions=b.positions, masses=b.masses, radii=b.radii, edges=b.edges, orientations=q
        )
        w = opsim.World(gravity=(0, 0, 0))
        w.add_body(body)
    except ValueError as exc:
        assert "orientations" in str(exc)
        return
    stored = w.rest_orientations[0]
    assert np.allclose(stored, [0, 0, np.sqrt(0.5), np.sqrt(0.5)], atol=1e-12), (
        f"rest orientation of norm 1.4e160 stored as {stored.tolist()}"
    )


# --- panic ------------------------------------------------------------------------------------
def test_physical_world_panics_when_a_body_follows_a_material_body():
    """Observed: step() raised RuntimeError "internal error (index out of bounds ... volume.rs)"."""
    w = opsim.World(integrator="physical", gravity=(0, 0, 0))
    mat = opsim.Material(E=1e5, nu=0.3, density=1000.0)
    w.add_body(mat.body_box(counts=(6, 3, 3), spacing=0.1))
    w.add_body(opsim.Body.box(spacing=0.1, counts=(2, 2, 2)).translated((2.0, 0.0, 0.0)))
    x0 = w.positions
    w.step(3)  # at rest, without gravity: both bodies stay where they are
    assert np.abs(w.positions - x0).max() < 1e-9


# --- silently accepted ------------------------------------------------------------------------
def _complex_calls():
    b = opsim.Body.box(spacing=0.1, counts=(2, 2, 2))
    z = b.positions.astype(complex) + 1e-3j

    def world():
        w = opsim.World()
        w.add_body(b)
        return w

    return [
        ("points", lambda: opsim.Body.from_points(z, spacing=0.1, density=1000.0)),
        ("positions", lambda: setattr(world(), "positions", z)),
        ("velocities", lambda: setattr(world(), "velocities", z)),
        ("rest", lambda: opsim.shape_match(z, b.positions, np.ones(8))),
        ("masses", lambda: opsim.shape_match(b.positions, b.positions, np.ones(8) + 1j)),
        ("A", lambda: opsim.polar_rotation(np.eye(3) + 1j)),
        ("alpha", lambda: setattr(world(), "alpha", np.full(8, 0.5 + 0.5j))),
    ]


@pytest.mark.parametrize("name, call", _complex_calls(), ids=[c[0] for c in _complex_calls()])
def test_complex_input_silently_drops_the_imaginary_part(name, call):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a ComplexWarning is not a refusal
        with pytest.raises((ValueError, TypeError), match=name):
            call()


def test_fractional_pin_indices_are_truncated():
    b = opsim.Body.box(spacing=0.1, counts=(2, 2, 2))
    with pytest.raises((ValueError, TypeError), match="pin"):
        b.pin([0.5])
    assert not b.pinned.any()


def test_fractional_edges_are_truncated():
    b = opsim.Body.box(spacing=0.1, counts=(2, 2, 2))
    with pytest.raises((ValueError, TypeError), match="edges"):
        opsim.Body(positions=b.positions, masses=b.masses, radii=b.radii, edges=[[0.5, 1.2]])


def test_fractional_group_members_are_truncated():
    b = opsim.Body.box(spacing=0.1, counts=(2, 2, 2))
    groups = [[0, 1.5, 2], [3, 4, 5, 6, 7]]
    with pytest.raises((ValueError, TypeError), match="groups"):  # by the Body or add_body
        body = opsim.Body(positions=b.positions, masses=b.masses, radii=b.radii, groups=groups)
        opsim.World().add_body(body)


# --- instability from valid input --------------------------------------------------------------
def _radial_linear_run(steps=100):
    b = opsim.Body.box(spacing=0.1, counts=(1, 5, 4), mode="linear", beta=1.0, alpha=0.2)
    w = opsim.World(gravity=(0, 0, 0), contact=False)
    w.add_body(b)
    d = b.positions - b.positions.mean(0)
    w.velocities = 10.0 * d / np.linalg.norm(d, axis=1, keepdims=True)
    k = [_kinetic(w)]
    for _ in range(steps):
        w.step(1)
        k.append(_kinetic(w))
    return np.array(k)


def test_linear_body_with_beta_1_does_not_run_away():
    """The runaway of the issue (46 J → 4e34 J; here 1e3 J → 3.3e6 J before the fix): the
    volume normalisation 1/cbrt(det A) of nearly collapsed groups is now bounded, so kinetic
    energy stays within 10× its start and has decayed below it after 100 steps."""
    k = _radial_linear_run()
    assert k.max() <= 10 * k[0] and k[-1] <= k[0], (k[0], k.max(), k[-1])


@pytest.mark.parametrize(
    "contact",
    [
        True,
        pytest.param(
            False,
            marks=pytest.mark.xfail(
                strict=True,
                reason="open: without self-contact the β = 1 linear mode overshoots transiently "
                "(kinetic energy peaks at 2.6× its start, then decays); see the issue-10 note",
            ),
        ),
    ],
)
def test_linear_body_with_beta_1_gains_kinetic_energy_without_forces(contact):
    """1×5×4 linear body, β = 1, α = 0.2, every particle moving radially out at 10 m/s, no gravity,
    no ground, the default 10 iterations: observed ×4.2 in 100 steps (×2e5 with 1 iteration).
    With self-contact (the default) the collapse that feeds the overshoot cannot happen."""
    b = opsim.Body.box(spacing=0.1, counts=(1, 5, 4), mode="linear", beta=1.0, alpha=0.2)
    w = opsim.World(gravity=(0, 0, 0), contact=contact)
    w.add_body(b)
    d = b.positions - b.positions.mean(0)
    w.velocities = 10.0 * d / np.linalg.norm(d, axis=1, keepdims=True)
    k0 = _kinetic(w)
    peak = k0
    for _ in range(100):
        w.step(1)
        peak = max(peak, _kinetic(w))
    assert peak <= 1.03 * k0, f"kinetic energy grew from {k0:.3g} J to {peak:.3g} J"


def test_quadratic_body_with_beta_1_gains_kinetic_energy_without_forces():
    """4×4×6 quadratic body, β = 1 (spacing 2 cm), one corner particle kicked at 10 m/s, no
    gravity, no ground: observed ×4.3 in 100 steps, from the inaccurate general-SVD
    pseudo-inverse of the clipped (rank-deficient) corner groups' 9×9 moments."""
    b = opsim.Body.box(spacing=0.02, counts=(4, 4, 6), mode="quadratic", beta=1.0)
    w = opsim.World(gravity=(0, 0, 0))
    w.add_body(b)
    v = np.zeros((b.n, 3))
    v[0] = [10.0, 0.0, 0.0]
    w.velocities = v
    k0 = _kinetic(w)
    peak = k0
    for _ in range(100):
        w.step(1)
        peak = max(peak, _kinetic(w))
    assert peak <= 1.03 * k0, f"kinetic energy grew from {k0:.3g} J to {peak:.3g} J"
