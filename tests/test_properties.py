"""Properties of the two pure functions of the public contract, searched with hypothesis.

``opsim.polar_rotation`` against an independent reference (numpy's SVD with the determinant
sign fix, R = U diag(1, 1, det UVᵀ) Vᵀ, which maximises tr(RᵀA) over rotations), and its
invariance to a positive scale of A; ``opsim.shape_match`` under rigid motions of the current
positions (goals move with them), its momentum (Σ m (g − x) = 0 in every mode) and its
invariance to the scale of positions and masses. At extreme magnitudes a call must give the
right answer or a ValueError, within seconds: those calls run guarded in a worker process
(conftest.py), so a hang fails the test instead of stalling the run.

Profiles (conftest.py): ``fast`` by default, ``HYPOTHESIS_PROFILE=slow`` for a deeper search.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import assume, given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

import opsim
from conftest import Raised

# --- strategies -------------------------------------------------------------------------------
# no subnormals: their absolute rounding (5e-324) defeats relative tolerances; the magnitude of
# the input has its own tests below
unit = st.floats(-1.0, 1.0, allow_nan=False, allow_subnormal=False)


@st.composite
def quaternions(draw):
    q = np.array(draw(st.lists(unit, min_size=4, max_size=4)))
    assume(np.linalg.norm(q) > 0.1)
    return q / np.linalg.norm(q)


def rotation_of(q) -> np.ndarray:
    x, y, z, w = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def quat_mul(a, b):
    """Hamilton product of (x, y, z, w) quaternions; rows of b."""
    ax, ay, az, aw = a
    bx, by, bz, bw = np.asarray(b, float).T
    return np.stack(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ],
        axis=-1,
    )


rotations = quaternions().map(rotation_of)

#: singular values, signed: zeros, repeats, reflections, rank deficiency and spread
_sigma = st.one_of(
    unit,
    st.sampled_from([0.0, 1.0, -1.0, 0.5, 1e-8, -1e-8]),
)


@st.composite
def matrices(draw):
    """A 3×3 matrix of norm 0 or ≥ 1e-3 (the magnitude has its own tests): U diag(σ) Vᵀ with
    structured σ (degenerate cases), or raw entries."""
    if draw(st.booleans()):
        A = draw(arrays(np.float64, (3, 3), elements=unit))
    else:
        s = np.array(draw(st.lists(_sigma, min_size=3, max_size=3)))
        A = draw(rotations) @ np.diag(s) @ draw(rotations).T
    top = np.abs(A).max()
    assume(top == 0 or top >= 1e-3)
    return A


def svd_reference(A):
    """(R, optimum of tr(RᵀA), gap): R = U diag(1, 1, d) Vᵀ, d = det(UVᵀ); the maximiser is
    unique when gap = σ₂ + d σ₃ > 0."""
    U, s, Vt = np.linalg.svd(A)
    d = np.sign(np.linalg.det(U @ Vt)) or 1.0
    R = U @ np.diag([1.0, 1.0, d]) @ Vt
    return R, s[0] + s[1] + d * s[2], s[1] + d * s[2], s[0]


def is_rotation(R, tol=1e-12):
    return np.abs(R.T @ R - np.eye(3)).max() < tol and abs(np.linalg.det(R) - 1) < tol


@st.composite
def groups(draw, *, oriented=None, well_conditioned=True):
    """(rest, current, masses, orientation kwargs): a random group, current = F·rest + noise."""
    n = draw(st.integers(4, 14))
    rest = draw(arrays(np.float64, (n, 3), elements=unit))
    masses = draw(arrays(np.float64, (n,), elements=st.floats(0.1, 10.0)))
    if well_conditioned:
        q = rest - masses @ rest / masses.sum()
        sv = np.linalg.svd(q, compute_uv=False)
        assume(sv[2] > 0.2 * sv[0])
        F = np.eye(3) + draw(arrays(np.float64, (3, 3), elements=st.floats(-0.25, 0.25)))
        noise = draw(arrays(np.float64, (n, 3), elements=st.floats(-0.05, 0.05)))
        cur = rest @ F.T + noise
    else:
        cur = draw(
            arrays(np.float64, (n, 3), elements=st.floats(-10.0, 10.0, allow_subnormal=False))
        )
    kw = {}
    if draw(st.booleans()) if oriented is None else oriented:
        kw = dict(
            rest_orientations=np.array([draw(quaternions()) for _ in range(n)]),
            orientations=np.array([draw(quaternions()) for _ in range(n)]),
            radii=draw(arrays(np.float64, (n, 3), elements=st.floats(0.05, 0.5))),
        )
        if well_conditioned:  # current orientations near the rest ones, as F is near I
            kw["orientations"] = kw["rest_orientations"]
    return rest, cur, masses, kw


def quadratic_fit_is_well_posed(rest, masses) -> bool:
    """The quadratic mode's 9-column fit (q and its centred monomials) has a clean rank: every
    singular value is either rounding (< 1e-12 of the largest) or well resolved (> 1e-2).
    Between the two the fit is ill-conditioned (rounding is amplified by the inverse of the
    squared ratio) and shows in the goals legitimately."""
    q = rest - masses @ rest / masses.sum()
    q2 = np.c_[q**2, q[:, 0] * q[:, 1], q[:, 1] * q[:, 2], q[:, 2] * q[:, 0]]
    q2 = q2 - masses @ q2 / masses.sum()
    s = np.linalg.svd(np.c_[q, q2] * np.sqrt(masses)[:, None], compute_uv=False)
    r = s / s[0]
    return bool(np.all((r < 1e-12) | (r > 1e-2)))


modes = st.sampled_from(["rigid", "linear", "quadratic"])
betas = st.floats(0.0, 1.0)


# --- polar_rotation ---------------------------------------------------------------------------
@given(matrices())
def test_polar_rotation_is_a_proper_rotation_that_maximises_the_trace(A):
    R = opsim.polar_rotation(A)
    assert is_rotation(R), f"not a proper rotation: RᵀR = {R.T @ R}, det {np.linalg.det(R)}"
    R_ref, best, gap, s0 = svd_reference(A)
    tr = float(np.trace(R.T @ A))
    assert tr >= best - 1e-10 * s0, f"tr(RᵀA) = {tr:.6g}, the optimum is {best:.6g}"
    if gap > 1e-6 * s0:  # unique maximiser: it is the SVD answer
        err = np.abs(R - R_ref).max()
        assert err <= 1e-12 * s0 / gap + 1e-13, f"R off the SVD answer by {err:.1e}"


@given(st.lists(matrices(), min_size=1, max_size=6))
def test_polar_rotation_batch_is_the_per_matrix_answer(As):
    A = np.array(As)
    batch = opsim.polar_rotation(A)
    one = np.array([opsim.polar_rotation(a) for a in A])
    assert np.array_equal(batch, one), "a batch gives other rotations than one at a time"


@given(matrices(), st.integers(-200, 200))
def test_polar_rotation_is_invariant_to_positive_scaling_of_A(A, e):
    R_ref, _, gap, s0 = svd_reference(A)
    assume(gap > 1e-3 * s0)  # a unique answer, the same at every scale
    R = opsim.polar_rotation(10.0**e * A)
    err = np.abs(R - R_ref).max()
    assert err <= 1e-12 * s0 / gap + 1e-13, f"R off the SVD answer by {err:.1e} at scale 1e{e}"


@pytest.mark.timeout(120)
@given(matrices(), st.integers(-320, 308), st.floats(1.0, 9.99))
def test_polar_rotation_at_any_magnitude_is_right_or_a_value_error(guarded, A, e, mantissa):
    R_ref, _, gap, s0 = svd_reference(A)
    assume(gap > 1e-3 * s0)
    s = mantissa * 10.0**e
    assume(np.isfinite(s) and s * np.abs(A).max() < np.finfo(float).max)
    sA = s * A
    # no subnormal entry (its rounding would change A itself)
    assume(np.all((A == 0) | (np.abs(sA) >= np.finfo(float).tiny)))
    try:
        R = guarded("polar_rotation", sA, timeout=10)
    except Raised as exc:
        assert exc.kind == "ValueError", str(exc)
        assert abs(e) > 200, f"ValueError at scale {s:g}, inside 1e-200..1e200: {exc}"
        return
    assert np.all(np.isfinite(R)), f"non-finite rotation at scale {s:g}"
    err = np.abs(R - R_ref).max()
    assert err <= 1e-12 * s0 / gap + 1e-13, f"R off the SVD answer by {err:.1e} at scale {s:g}"


# --- shape_match ------------------------------------------------------------------------------
@given(
    groups(),
    modes,
    betas,
    rotations,
    arrays(np.float64, (3,), elements=st.floats(-100, 100, allow_subnormal=False)),
)
def test_shape_match_goals_follow_a_rigid_motion_of_the_current_positions(g, mode, beta, Q, t):
    rest, cur, m, kw = g
    assume(mode != "quadratic" or quadratic_fit_is_well_posed(rest, m))
    a = opsim.shape_match(rest, cur, m, mode=mode, beta=beta, **kw)
    kw2 = dict(kw)
    if kw:
        kw2["orientations"] = quat_mul(_quat_of(Q), kw["orientations"])
    b = opsim.shape_match(rest, cur @ Q.T + t, m, mode=mode, beta=beta, **kw2)
    scale = np.abs(cur).max() + np.abs(t).max()
    err = np.abs(b.goals - (a.goals @ Q.T + t)).max() / scale
    assert err <= 1e-11, f"goals do not follow the motion: {err:.1e} relative ({mode}, β {beta})"
    err = np.abs(b.center - (Q @ a.center + t)).max() / scale
    assert err <= 1e-12, f"centre does not follow the motion: {err:.1e} relative"
    err = np.abs(b.rotation - Q @ a.rotation).max()
    assert err <= 1e-10, f"rotation does not follow the motion: {err:.1e}"


def _quat_of(R):
    """Unit quaternion (x, y, z, w) of a rotation matrix (Shepperd)."""
    tr = np.trace(R)
    i = int(np.argmax([tr, R[0, 0], R[1, 1], R[2, 2]]))
    if i == 0:
        w = np.sqrt(1 + tr) / 2
        q = [
            (R[2, 1] - R[1, 2]) / (4 * w),
            (R[0, 2] - R[2, 0]) / (4 * w),
            (R[1, 0] - R[0, 1]) / (4 * w),
            w,
        ]
    elif i == 1:
        x = np.sqrt(1 + 2 * R[0, 0] - tr) / 2
        q = [
            x,
            (R[0, 1] + R[1, 0]) / (4 * x),
            (R[0, 2] + R[2, 0]) / (4 * x),
            (R[2, 1] - R[1, 2]) / (4 * x),
        ]
    elif i == 2:
        y = np.sqrt(1 + 2 * R[1, 1] - tr) / 2
        q = [
            (R[0, 1] + R[1, 0]) / (4 * y),
            y,
            (R[1, 2] + R[2, 1]) / (4 * y),
            (R[0, 2] - R[2, 0]) / (4 * y),
        ]
    else:
        z = np.sqrt(1 + 2 * R[2, 2] - tr) / 2
        q = [
            (R[0, 2] + R[2, 0]) / (4 * z),
            (R[1, 2] + R[2, 1]) / (4 * z),
            z,
            (R[1, 0] - R[0, 1]) / (4 * z),
        ]
    return np.array(q)


@given(groups(well_conditioned=False), modes, betas, st.data())
def test_shape_match_goals_conserve_momentum(g, mode, beta, data):
    """Σ m (g − x) = 0 in every mode, for any group (inverted, flat, collinear, zero masses)."""
    rest, cur, m, kw = g
    zero = data.draw(arrays(bool, m.shape))
    assume(not zero.all())
    m = np.where(zero, 0.0, m)
    try:
        r = opsim.shape_match(rest, cur, m, mode=mode, beta=beta, **kw)
    except ValueError as e:
        # The one refusal allowed: the particles with mass span < 1e-60 of the group (e.g. rest
        # 5.6e-132, 0, 0 beside a massless particle at 1, found by this test), so the fit's
        # moments leave f64's range; the engine says so instead of returning non-finite goals.
        heavy = rest[m > 0]
        extent = np.abs(heavy - heavy.mean(axis=0)).max()
        assert "range of f64" in str(e) and extent < 1e-60 * np.abs(rest).max(), e
        return
    assert np.all(np.isfinite(r.goals)), "non-finite goals"
    assert is_rotation(r.rotation), f"not a rotation: {r.rotation}"
    drift = np.abs(m @ (r.goals - cur)).max()
    scale = m.sum() * (np.abs(cur).max() + np.abs(rest).max() + np.abs(r.goals).max())
    assert drift <= 1e-12 * scale, f"Σ m (g − x) = {drift:.1e} ({drift / scale:.1e} relative)"
    err = np.abs(r.center - m @ cur / m.sum()).max()
    assert err <= 1e-12 * np.abs(cur).max(), f"centre off the centre of mass by {err:.1e}"


@given(
    groups(),
    modes,
    betas,
    arrays(np.float64, (3,), elements=st.floats(-100, 100, allow_subnormal=False)),
)
def test_shape_match_goals_do_not_depend_on_where_the_rest_shape_is(g, mode, beta, t):
    rest, cur, m, kw = g
    assume(mode != "quadratic" or quadratic_fit_is_well_posed(rest, m))
    a = opsim.shape_match(rest, cur, m, mode=mode, beta=beta, **kw)
    b = opsim.shape_match(rest + t, cur, m, mode=mode, beta=beta, **kw)
    err = np.abs(a.goals - b.goals).max() / (1 + np.abs(t).max())
    assert err <= 1e-11, f"moving the rest shape moves the goals: {err:.1e} ({mode}, β {beta})"


def _scaled_group_check(guarded, g, mode, beta, e, *, what):
    """shape_match with positions (what="positions") or masses scaled by 10^e: the goals scale
    with the positions and do not change with the masses; or a ValueError outside 1e±150."""
    rest, cur, m, _ = g
    assume(mode != "quadratic" or quadratic_fit_is_well_posed(rest, m))
    ref = opsim.shape_match(rest, cur, m, mode=mode, beta=beta)
    s = 10.0**e
    args = (s * rest, s * cur, m) if what == "positions" else (rest, cur, s * m)
    try:
        r = guarded("shape_match", *args, mode=mode, beta=beta, timeout=10)
    except Raised as exc:
        assert exc.kind == "ValueError", str(exc)
        assert abs(e) > 150, f"ValueError for {what} scaled by 1e{e}: {exc}"
        return
    want = s * ref.goals if what == "positions" else ref.goals
    assert np.all(np.isfinite(r.goals)), f"non-finite goals for {what} scaled by 1e{e}"
    err = np.abs(r.goals - want).max() / np.abs(want).max()
    assert err <= 1e-9, f"goals off by {err:.1e} relative for {what} scaled by 1e{e} ({mode})"


@pytest.mark.timeout(120)
@given(groups(oriented=False), modes, betas, st.integers(-300, 300))
def test_shape_match_goals_scale_with_the_positions_or_a_value_error(guarded, g, mode, beta, e):
    _scaled_group_check(guarded, g, mode, beta, e, what="positions")


@pytest.mark.timeout(120)
@given(groups(oriented=False), modes, betas, st.integers(-300, 300))
def test_shape_match_goals_do_not_depend_on_the_mass_scale_or_a_value_error(
    guarded, g, mode, beta, e
):
    _scaled_group_check(guarded, g, mode, beta, e, what="masses")
