"""``World.solve_static`` on material bodies sampled from a curved mesh (issue 12): the
Newton–Krylov iteration (``crates/opsim-core/src/physical/statics.rs``) converges where the
local–global iteration stalls (ν = 0.45 cylinders), its small-load answer is the linear response
K u = f of the same energy (K assembled here by central differences of the gradient, apart from
the engine's own Hessian), and at large deformation it finds the equilibrium the local–global
iteration finds where that one converges."""

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import validate_shapes as vs  # noqa: E402
from opsim.calibration.op_side import linear_stiffness, solve_linear  # noqa: E402

SHAPE = vs.cylinder_shape()  # 16-gon, radius 0.05 m, length 0.5 m
H = SHAPE["thin"] / 4  # 4 particles across


def _world(sampling, E, nu, g):
    w, b = vs.op_body(SHAPE, H, sampling, E, nu)
    w.gravity = (0.0, 0.0, -g)
    return w, b


@pytest.mark.parametrize("sampling", ["lattice", "blue-noise"])
def test_converges_at_nu_045_where_local_global_stalls(sampling):
    """Small load (sag 0.2 % of the length). Newton: residual below 1e-8 in at most 10 steps;
    the local–global iteration with Anderson is still above 1e-5 after 300."""
    w, _ = _world(sampling, 1e4, 0.45, 1e-3)
    r = w.solve_static(tol=1e-8, max_iterations=10)
    assert r.converged and r.residual < 1e-8 and r.iterations <= 10, r
    w, _ = _world(sampling, 1e4, 0.45, 1e-3)
    old = w.solve_static(tol=1e-8, max_iterations=300, method="local-global")
    assert not old.converged and old.residual > 1e-5, old


def test_small_load_is_the_linear_response():
    """u(g) − u(−g) cancels the even orders of the load: (u(g) − u(−g))/2 = K⁻¹ f + O(g³),
    with K the Hessian of the energy by central differences of ``energy_gradient`` (step
    5e-7 m; 3e-7 and 1e-6 give the same within 5e-7). Measured 3.8e-7 at g = 3e-4 (4.2e-6 at
    1e-3, 3.8e-5 at 3e-3: the O(g²) of the next odd order)."""
    g = 3e-4
    w, _ = _world("lattice", 1e4, 0.45, g)
    x0 = w.positions
    m = np.asarray(w.masses)
    pinned = np.asarray(w.pinned, bool)
    K = linear_stiffness(w, eps=5e-7)
    f = np.zeros_like(x0)
    f[:, 2] = -g * m
    u_lin = solve_linear(K, f, pinned)
    u = []
    for s in (1.0, -1.0):
        w.positions = x0
        w.gravity = (0.0, 0.0, -s * g)
        r = w.solve_static(tol=1e-8, max_iterations=20)
        assert r.converged, r
        u.append(w.positions - x0)
    odd = 0.5 * (u[0] - u[1])
    err = np.linalg.norm(odd - u_lin) / np.linalg.norm(u_lin)
    assert err < 1e-6, err
    # the even part is the geometric nonlinearity: second order, well above the solve's error
    even = 0.5 * (u[0] + u[1])
    assert 1e-4 < np.linalg.norm(even) / np.linalg.norm(u_lin) < 1e-2


@pytest.mark.parametrize("sampling, nu", [("lattice", 0.2), ("blue-noise", 0.2)])
def test_large_deformation_matches_local_global(sampling, nu):
    """Full gravity on E = 1e5 Pa: a sag of more than half the length. Where the local–global
    iteration converges (ν = 0.2, within 3,000 iterations) both find the same equilibrium."""
    out = []
    for method, its in (("newton", 40), ("local-global", 3000)):
        w, b = _world(sampling, 1e5, nu, 9.81)
        x0 = w.positions
        r = w.solve_static(tol=1e-8, max_iterations=its, method=method)
        assert r.converged, (method, r)
        out.append(w.positions - x0)
    assert -out[0][:, 2].min() > 0.5 * SHAPE["length"]
    assert np.linalg.norm(out[0] - out[1]) < 1e-7 * np.linalg.norm(out[0])


def test_large_deformation_at_nu_045_converges():
    """The blue-noise cylinder at ν = 0.45 under full gravity, where the local–global iteration
    does not converge: Newton converges within 40 steps, and its equilibrium is the one the
    load reaches continuously — the same state as when the load is applied in two halves
    (solved at g/2, then at g from there)."""
    w, _ = _world("blue-noise", 1e5, 0.45, 9.81)
    x0 = w.positions
    r = w.solve_static(tol=1e-8, max_iterations=40)
    assert r.converged, r
    direct = w.positions
    w.positions = x0
    w.gravity = (0.0, 0.0, -9.81 / 2)
    assert w.solve_static(tol=1e-8, max_iterations=40).converged
    w.gravity = (0.0, 0.0, -9.81)
    assert w.solve_static(tol=1e-8, max_iterations=40).converged
    assert np.linalg.norm(w.positions - direct) < 1e-7 * np.linalg.norm(direct - x0)


def test_bad_method():
    w, _ = _world("lattice", 1e4, 0.2, 1e-3)
    x0 = w.positions
    with pytest.raises(ValueError, match="method"):
        w.solve_static(method="lbfgs")
    assert np.array_equal(w.positions, x0)
