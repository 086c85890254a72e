"""Large twist in the Neo-Hookean FEM (opsim.fem): a rotation prescribed along its path
(``Dirichlet(path=...)``, stepped by angle) checked against the linear solve at small angle
and against frame indifference (a rigid rotation of both ends stores no energy and carries
no torque), and the OP's physical model against the same invariant."""

from __future__ import annotations

import math

import numpy as np
import pytest

import opsim
from opsim import fem

E, NU = 1e4, 0.3
L, B = 0.2, 0.04


def _bar():
    # 5 × 1 × 1 blocks of 6 P2 tetrahedra: a few hundred DOFs
    return fem.BoxDomain(L, B, B, divisions=(5, 1, 1))


def _rotation(theta):
    """Exact rotation by ``theta`` about the x axis (through the section's centroid, on the
    axis), as a displacement of points X (3, n)."""
    c, s = math.cos(theta), math.sin(theta)

    def value(X):
        out = np.zeros_like(X)
        out[1] = (c - 1) * X[1] - s * X[2]
        out[2] = s * X[1] + (c - 1) * X[2]
        return out

    return value


def _path(theta):
    return lambda X, s: _rotation(s * theta)(X)


def test_stepped_twist_at_small_angle_matches_the_linear_fem_torque():
    """At θ = 0.01 rad the Neo-Hookean torque is the linear solve's (the linearised rotation
    ω × X prescribed) to O(θ²): torque is odd in θ, so the relative difference is ~1e-4."""
    dom = _bar()
    mat = fem.Material(E, NU, 0.0)
    th = 0.01
    lin = fem.solve_static(
        dom,
        mat,
        dirichlet=[
            fem.Dirichlet("x_min"),
            fem.Dirichlet("x_max", value=lambda X: np.stack([0 * X[0], -th * X[2], th * X[1]])),
        ],
    )
    nl = fem.solve_static(
        dom,
        mat,
        dirichlet=[fem.Dirichlet("x_min"), fem.Dirichlet("x_max", path=_path(th))],
        nonlinear=True,
        load_steps=2,
    )
    t_lin, t_nl = lin.reactions["x_max"].moment[0], nl.reactions["x_max"].moment[0]
    assert t_lin > 0
    assert t_nl == pytest.approx(t_lin, rel=1e-3)
    # the steps land on the checkpoints, each with its reactions: half the angle, half the torque
    assert nl.load_steps == pytest.approx([0.5, 1.0])
    half = nl.step_reactions[0]["x_max"].moment[0]
    assert half == pytest.approx(0.5 * t_nl, rel=1e-3)


def test_rigid_rotation_of_both_ends_carries_no_torque():
    """Both ends turned by the same 90° (stepped by angle): the solution is the rigid rotation
    of the whole bar — no stored energy, no torque, no force — while turning one end alone
    takes a torque (frame indifference of W(F)). Three 30° steps."""
    dom = _bar()
    mat = fem.Material(E, NU, 0.0)
    th = math.pi / 2
    both = fem.solve_static(
        dom,
        mat,
        dirichlet=[
            fem.Dirichlet("x_min", path=_path(th), name="root"),
            fem.Dirichlet("x_max", path=_path(th), name="tip"),
        ],
        nonlinear=True,
        load_steps=3,
    )
    one = fem.solve_static(
        dom,
        mat,
        dirichlet=[fem.Dirichlet("x_min", name="root"), fem.Dirichlet("x_max", path=_path(th))],
        nonlinear=True,
        load_steps=3,
    )
    scale = abs(one.reactions["x_max"].moment[0])
    assert scale > 0
    X = both.model.doflocs
    rigid = _rotation(th)(X)
    u_rigid = rigid[both.model.component, np.arange(both.model.ndofs)]
    assert np.abs(both.u - u_rigid).max() < 1e-9 * B
    assert both.model.neo_hookean_energy(both.u) < 1e-12 * both.model.neo_hookean_energy(one.u)
    for r in both.reactions.values():
        assert np.abs(r.moment).max() < 1e-8 * scale
        assert np.abs(r.force).max() < 1e-8 * scale / B
    # and the one-end twist is balanced: root and tip torques opposite
    assert one.reactions["root"].moment[0] == pytest.approx(-scale, rel=1e-6)


def test_fem_twist_nonlinear_steps_its_angle_and_matches_linear_at_small_angle():
    """``fem.twist(nonlinear=True)`` prescribes the exact rotation along its path: at 0.01 rad
    its torque is the linear twist's to 1e-3, and at 90° (six 15° steps) it converges."""
    kw = dict(E=E, nu=NU, resolution=1)
    lin = fem.twist(L, B, B, angle=0.01, **kw)
    nl = fem.twist(L, B, B, angle=0.01, nonlinear=True, load_steps=1, **kw)
    assert nl.torque == pytest.approx(lin.torque, rel=1e-3)
    big = fem.twist(L, B, B, angle=math.pi / 2, nonlinear=True, load_steps=6, **kw)
    # Neo-Hookean torsion at this twist rate (r θ / L ≈ 0.16) stays within 2 % of linear
    assert big.torque == pytest.approx(lin.torque * (math.pi / 2) / 0.01, rel=0.02)


def test_stepping_the_angle_reaches_the_same_state_as_scaling_the_chord():
    """Where both routes converge (30°), the load path does not change the equilibrium: the
    torque from angle steps equals the torque from scaling the final displacement."""
    dom = _bar()
    mat = fem.Material(E, NU, 0.0)
    th = math.radians(30)
    kw = dict(nonlinear=True, load_steps=2)
    arc = fem.solve_static(
        dom, mat, dirichlet=[fem.Dirichlet("x_min"), fem.Dirichlet("x_max", path=_path(th))], **kw
    )
    chord = fem.solve_static(
        dom,
        mat,
        dirichlet=[fem.Dirichlet("x_min"), fem.Dirichlet("x_max", value=_rotation(th))],
        **kw,
    )
    assert arc.reactions["x_max"].moment[0] == pytest.approx(
        chord.reactions["x_max"].moment[0], rel=1e-7
    )
    assert np.abs(arc.u - chord.u).max() < 1e-9


def test_path_input_is_checked():
    dom = _bar()
    mat = fem.Material(E, NU, 0.0)
    with pytest.raises(ValueError, match="value.*path"):
        fem.solve_static(
            dom,
            mat,
            dirichlet=[fem.Dirichlet("x_min", value=(0, 0, 0), path=_path(0.1))],
            nonlinear=True,
        )
    with pytest.raises(ValueError, match="path function must return shape"):
        fem.solve_static(
            dom,
            mat,
            dirichlet=[fem.Dirichlet("x_min"), fem.Dirichlet("x_max", path=lambda X, s: X[:2])],
            nonlinear=True,
        )
    with pytest.raises(ValueError, match="non-finite"):
        fem.solve_static(
            dom,
            mat,
            dirichlet=[
                fem.Dirichlet("x_min"),
                fem.Dirichlet("x_max", path=lambda X, s: np.full_like(X, np.nan)),
            ],
            nonlinear=True,
        )
    with pytest.raises(ValueError, match="callable"):
        fem.solve_static(dom, mat, dirichlet=[fem.Dirichlet("x_min", path=1.0)])


def _op_twist_world(theta_root, theta_tip, nu=0.3):
    """A 10 × 3 × 3 lattice bar with a material, both end layers pinned and turned about the
    x axis; returns (world, root mask, tip mask)."""
    h = 0.02
    body = opsim.Body.from_mesh(_box_mesh(10 * h, 3 * h), spacing=h, oriented=False)
    rest = np.asarray(body.positions, float).copy()
    root = rest[:, 0] < rest[:, 0].min() + 0.5 * h
    tip = rest[:, 0] > rest[:, 0].max() - 0.5 * h
    body.pin(root | tip)
    opsim.Material(E, nu, 1000.0).attach(body)
    world = opsim.World(integrator="physical", dt=1 / 60)
    world.add_body(body)
    world.gravity = (0.0, 0.0, 0.0)
    x = rest.copy()
    for mask, th in ((root, theta_root), (tip, theta_tip)):
        x[mask] = rest[mask] + _rotation(th)(rest[mask].T).T
    world.positions = x
    return world, root, tip


def _box_mesh(length, width):
    import trimesh

    m = trimesh.creation.box(extents=(length, width, width))
    m.apply_translation([length / 2, 0, 0])
    return m


def _torque(world, mask):
    grad = np.asarray(world.energy_gradient()[1])
    x = np.asarray(world.positions)
    return float(np.cross(x[mask], grad[mask])[:, 0].sum())


def test_op_rigid_rotation_of_both_ends_carries_no_torque():
    """The physical model's energy is frame-indifferent too: both pinned ends turned by 90°
    relax to the rigidly turned bar with no torque on either end, where turning the tip alone
    takes one."""
    th = math.pi / 2
    twisted, _, tip = _op_twist_world(0.0, th)
    r = twisted.solve_static(tol=1e-9, max_iterations=2000)
    assert r.converged
    scale = abs(_torque(twisted, tip))
    assert scale > 0
    world, root, tip = _op_twist_world(th, th)
    rest = np.asarray(world.rest_positions)
    r = world.solve_static(tol=1e-9, max_iterations=2000)
    assert r.converged
    rigid = rest + _rotation(th)(rest.T).T
    assert np.abs(np.asarray(world.positions) - rigid).max() < 1e-6 * 0.02
    assert abs(_torque(world, tip)) < 1e-6 * scale
    assert abs(_torque(world, root)) < 1e-6 * scale
