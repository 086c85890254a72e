"""Verification of the FEM reference (opsim.fem) against closed-form continuum mechanics.

Every test asserts a physical quantity against an independent reference (beam theory, the exact
homogeneous solution, equilibrium), with a tolerance the wrong physics would violate. Meshes are
kept small so that the whole file runs in well under a minute on two cores.
"""

from __future__ import annotations

import argparse
import json
import math

import numpy as np
import pytest
import skfem

from opsim import fem
from opsim.fem import theory

E = 1.0e6


# --------------------------------------------------------------------------- material input
@pytest.mark.parametrize(
    ("E_", "nu", "match"),
    [
        (1e6, 0.5, "Poisson"),
        (1e6, 0.6, "Poisson"),
        (1e6, -1.0, "Poisson"),
        (1e6, -1.5, "Poisson"),
        (0.0, 0.3, "Young"),
        (-5.0, 0.3, "Young"),
        (float("nan"), 0.3, "finite"),
    ],
)
def test_material_rejects_unstable_constants(E_, nu, match):
    with pytest.raises(ValueError, match=match):
        fem.Material(E_, nu)
    with pytest.raises(ValueError, match=match):
        fem.cantilever(1.0, 0.1, 0.1, E=E_, nu=nu, density=1.0, resolution=1)


def test_lame_conversion():
    m = fem.Material(E=2.0e6, nu=0.25, density=500.0)
    assert m.lam == pytest.approx(2.0e6 * 0.25 / (1.25 * 0.5))
    assert m.mu == pytest.approx(2.0e6 / 2.5)
    assert m.bulk_modulus == pytest.approx(m.lam + 2 * m.mu / 3)
    with pytest.raises(ValueError, match="density"):
        fem.Material(1e6, 0.3, density=-1.0)


# --------------------------------------------------------------------------- patch test
@pytest.mark.parametrize(("cell", "order"), [("tet", 2), ("tet", 1), ("hex", 1)])
@pytest.mark.parametrize("nu", [0.0, 0.3, 0.45])
def test_patch_uniaxial_stretch_reproduces_poisson_contraction(cell, order, nu):
    eps = 1e-3
    r = fem.stretch(
        0.1, 0.03, 0.02, E=E, nu=nu, strain=eps, ends="free", order=order, resolution=2, cell=cell
    )
    assert abs(r.lateral_strain_y + nu * eps) <= 1e-6 * eps
    assert abs(r.lateral_strain_z + nu * eps) <= 1e-6 * eps
    assert r.effective_nu == pytest.approx(nu, abs=1e-6)
    assert r.effective_E == pytest.approx(E, rel=1e-6)
    # the supports of the free-end setting carry no force beyond the axial one
    sol = r.solution
    assert np.allclose(sol.reactions["pin"].force, 0.0, atol=1e-9 * E * eps * 0.03 * 0.02)


def test_compression_is_symmetric_to_tension_in_linear_elasticity():
    r = fem.stretch(0.1, 0.02, 0.02, E=E, nu=0.3, strain=-0.02, resolution=1)
    assert r.effective_nu == pytest.approx(0.3, abs=1e-9)
    assert r.nominal_stress == pytest.approx(-0.02 * E, rel=1e-9)


def test_clamped_grips_stiffen_the_bar_and_restrain_contraction():
    free = fem.stretch(0.1, 0.02, 0.02, E=E, nu=0.3, strain=0.01, ends="free", resolution=2)
    grip = fem.stretch(0.1, 0.02, 0.02, E=E, nu=0.3, strain=0.01, ends="clamped", resolution=2)
    assert grip.effective_E > 1.005 * free.effective_E
    # equilibrium: the two grips pull with equal and opposite forces
    react = grip.solution.reactions
    assert np.allclose(react["x_min"].force, -react["x_max"].force, rtol=0, atol=1e-9)


# --------------------------------------------------------------------------- beam theory
def test_slender_cantilever_matches_euler_bernoulli():
    L, b, h = 1.0, 0.05, 0.05  # L/h = 20, nu = 0: no anticlastic/plate effect
    eb = theory.euler_bernoulli_deflection(L, b, h, E, tip_force=1e-3)
    r = fem.cantilever(L, b, h, E=E, nu=0.0, density=0.0, tip_force=1e-3, resolution=2)
    assert r.tip_deflection == pytest.approx(eb, rel=0.01)
    assert r.tip_deflection == pytest.approx(r.theory["timoshenko"], rel=1e-3)
    g = fem.cantilever(L, b, h, E=E, nu=0.0, density=1000.0, load="gravity", resolution=2)
    q = 1000.0 * fem.GRAVITY * b * h
    assert g.tip_deflection == pytest.approx(q * L**4 / (8 * E * b * h**3 / 12), rel=0.01)
    assert g.tip_deflection > 0  # gravity along -z deflects downward: positive


def test_thick_cantilever_matches_timoshenko_not_euler_bernoulli():
    L, b, h = 0.3, 0.1, 0.1  # L/h = 3: shear deflection is 6.7 % of the total
    r = fem.cantilever(L, b, h, E=E, nu=0.0, density=0.0, tip_force=1.0, resolution=3)
    assert r.tip_deflection == pytest.approx(r.theory["timoshenko"], rel=0.01)
    assert r.tip_deflection / r.theory["euler_bernoulli"] > 1.05


def _observed_order(values):
    d1, d2, d4 = values
    return math.log2((d2 - d1) / (d4 - d2))


def test_mesh_convergence_rate_quadratic_and_locking_of_linear_tets():
    L, b, h = 0.4, 0.1, 0.1
    timo = theory.timoshenko_deflection(L, b, h, E, 0.0, tip_force=1.0)
    p2 = [
        fem.cantilever(
            L, b, h, E=E, nu=0.0, density=0.0, tip_force=1.0, resolution=n
        ).tip_deflection
        for n in (1, 2, 4)
    ]
    # conforming FEM bounds the compliance from below: nested refinement increases it
    assert p2[0] < p2[1] < p2[2] <= timo * 1.002
    # compliance error ~ h^(2p) = h^4 for P2 (smooth regime); measured 3.1 on 1-2-4
    assert 2.5 <= _observed_order(p2) <= 4.5
    assert p2[2] == pytest.approx(timo, rel=1e-3)
    p1 = [
        fem.cantilever(
            L, b, h, E=E, nu=0.0, density=0.0, tip_force=1.0, resolution=n, order=1
        ).tip_deflection
        for n in (1, 2, 4)
    ]
    # linear tetrahedra lock: far too stiff, and no asymptotic rate yet on these meshes
    assert p1[1] < 0.6 * timo
    assert p1[2] < 0.85 * timo
    assert _observed_order(p1) < 1.0


def test_first_bending_frequency_matches_beam_theory():
    L, b, h = 1.0, 0.1, 0.05  # b = 2h: the first mode is vertical (z) bending
    r = fem.cantilever(L, b, h, E=E, nu=0.0, density=1000.0, resolution=1, modes=2)
    f_eb = theory.cantilever_frequencies_hz(L, b, h, E, 1000.0)[0]
    assert f_eb == pytest.approx(
        1.8751**2 * math.sqrt(E * b * h**3 / 12 / (1000 * b * h)) / (2 * math.pi), rel=1e-4
    )
    assert r.frequencies_hz[0] == pytest.approx(f_eb, rel=0.01)
    assert r.mode_directions[0] == "z"
    # the second mode bends sideways, about the stiffer axis: twice the frequency
    assert r.mode_directions[1] == "y"
    assert r.frequencies_hz[1] == pytest.approx(2 * f_eb, rel=0.02)


def test_torsion_matches_saint_venant_and_controls_agree():
    L, b, h = 0.2, 0.02, 0.02
    by_angle = fem.twist(L, b, h, E=E, nu=0.3, angle=0.01, resolution=3)
    gj = by_angle.theory["GJ"]
    # warping is restrained at the clamp, so the bar is slightly stiffer than Saint-Venant
    assert 1.0 < by_angle.torsional_stiffness / gj < 1.02
    by_torque = fem.twist(L, b, h, E=E, nu=0.3, torque=by_angle.torque, resolution=3)
    assert by_torque.end_rotation == pytest.approx(0.01, rel=2e-3)
    react = by_angle.solution.reactions
    assert react["x_min"].moment[0] == pytest.approx(-react["x_max"].moment[0], rel=1e-9)


# --------------------------------------------------------------------------- equilibrium
def test_reactions_balance_gravity_and_tip_load():
    L, b, h, rho = 0.5, 0.05, 0.05, 800.0
    g = fem.cantilever(L, b, h, E=E, nu=0.3, density=rho, resolution=1)
    weight = rho * fem.GRAVITY * L * b * h
    assert g.applied_force[2] == pytest.approx(-weight, rel=1e-12)
    assert np.allclose(g.reaction_force, [0.0, 0.0, weight], rtol=0, atol=1e-9 * weight)
    # the clamp carries the weight's moment about its centroid: W L / 2
    assert g.reaction_moment[1] == pytest.approx(-weight * L / 2, rel=1e-9)
    t = fem.cantilever(L, b, h, E=E, nu=0.3, density=rho, tip_force=2.0, resolution=1)
    assert np.allclose(t.reaction_force, [0.0, 0.0, 2.0], rtol=0, atol=1e-9)
    assert t.reaction_moment[1] == pytest.approx(-2.0 * L, rel=1e-9)
    total = t.solution.total_reaction + t.solution.applied_force
    assert np.allclose(total, 0.0, atol=1e-9)


# --------------------------------------------------------------------------- Neo-Hookean
def test_neo_hookean_equals_linear_for_small_loads():
    L, b, h = 1.0, 0.1, 0.1
    F = 1e-3 * E * b * h**3 / 12 / L**2  # F L^2 / EI = 1e-3
    lin = fem.cantilever(L, b, h, E=E, nu=0.3, density=0.0, tip_force=F, resolution=1)
    nl = fem.cantilever(
        L, b, h, E=E, nu=0.3, density=0.0, tip_force=F, resolution=1, nonlinear=True, load_steps=1
    )
    assert nl.tip_deflection == pytest.approx(lin.tip_deflection, rel=1e-3)
    s_lin = fem.stretch(0.1, 0.02, 0.02, E=E, nu=0.3, strain=1e-4, resolution=1)
    s_nl = fem.stretch(
        0.1, 0.02, 0.02, E=E, nu=0.3, strain=1e-4, resolution=1, nonlinear=True, load_steps=1
    )
    assert s_nl.nominal_stress == pytest.approx(s_lin.nominal_stress, rel=1e-3)
    assert s_nl.effective_nu == pytest.approx(s_lin.effective_nu, rel=1e-3)


@pytest.mark.parametrize("stretch_ratio", [1.5, 0.7])
def test_neo_hookean_uniaxial_is_exact_softer_in_tension_stiffer_in_compression(stretch_ratio):
    eps = stretch_ratio - 1.0
    r = fem.stretch(0.1, 0.02, 0.02, E=E, nu=0.3, strain=eps, resolution=1, nonlinear=True)
    P, t = theory.neo_hookean_uniaxial(stretch_ratio, E, 0.3)
    assert r.nominal_stress == pytest.approx(P, rel=1e-6)
    assert r.lateral_strain_y == pytest.approx(t - 1.0, rel=1e-6)
    linear = E * eps
    if eps > 0:
        assert r.nominal_stress < 0.9 * linear  # softer in tension
    else:
        assert abs(r.nominal_stress) > 1.1 * abs(linear)  # stiffer in compression


def test_neo_hookean_large_deflection_follows_the_elastica():
    L, b, h = 1.0, 0.1, 0.1
    alpha = 1.0  # F L^2 / EI
    F = alpha * E * b * h**3 / 12 / L**2
    lin = fem.cantilever(L, b, h, E=E, nu=0.0, density=0.0, tip_force=F, resolution=1)
    nl = fem.cantilever(
        L, b, h, E=E, nu=0.0, density=0.0, tip_force=F, resolution=1, nonlinear=True, load_steps=4
    )
    elastica = theory.elastica_tip_load(alpha)[0] * L
    assert elastica == pytest.approx(0.30172 * L, rel=1e-4)  # Bisshopp & Drucker (1945)
    # the dead load rotates relative to the bending beam: geometric stiffening of ~9.5 %
    assert nl.tip_deflection < 0.93 * lin.tip_deflection
    assert nl.tip_deflection == pytest.approx(elastica, rel=0.015)
    assert np.allclose(nl.reaction_force, [0.0, 0.0, F], atol=1e-8 * F)


def test_newton_failure_raises_a_clear_error():
    dom = fem.BoxDomain(1.0, 0.1, 0.1, resolution=1)
    mat = fem.Material(E, 0.3)
    area = 0.1 * 0.1
    with pytest.raises(fem.ConvergenceError, match="did not converge") as info:
        fem.solve_static(
            dom,
            mat,
            tractions=[fem.Traction("x_max", [0, 0, -50.0 / area])],
            nonlinear=True,
            load_steps=1,
            max_newton_iterations=2,
            max_step_cuts=0,
        )
    assert isinstance(info.value, ValueError)


# --------------------------------------------------------------------------- domains
def test_voxel_box_is_the_same_solid_as_the_box_domain():
    occ = np.ones((20, 2, 2), dtype=bool)
    vox = fem.VoxelDomain(occ, spacing=0.025, origin=(0.0, -0.025, -0.025))
    box = fem.BoxDomain(0.5, 0.05, 0.05, divisions=(20, 2, 2))
    a = fem.cantilever(E=E, nu=0.3, density=1000.0, domain=vox)
    b = fem.cantilever(E=E, nu=0.3, density=1000.0, domain=box)
    assert a.dofs == b.dofs
    assert a.tip_deflection == pytest.approx(b.tip_deflection, rel=1e-10)
    assert a.theory["euler_bernoulli"] == pytest.approx(b.theory["euler_bernoulli"])
    # the stretch and twist experiments run on the voxel solid as well
    s = fem.stretch(E=E, nu=0.3, strain=1e-3, domain=vox)
    assert s.effective_nu == pytest.approx(0.3, abs=1e-9)
    t = fem.twist(E=E, nu=0.3, torque=1e-4, domain=vox)
    assert t.torsional_stiffness == pytest.approx(
        fem.twist(E=E, nu=0.3, torque=1e-4, domain=box).torsional_stiffness, rel=1e-9
    )


def test_voxel_notch_softens_the_beam_and_keeps_its_weight():
    h = 0.01
    occ = np.ones((30, 2, 3), dtype=bool)
    full = fem.VoxelDomain(occ, h)
    occ[10:12, :, 2] = False  # a notch in the top near the clamp
    notched = fem.VoxelDomain(occ, h)
    assert notched.volume == pytest.approx(occ.sum() * h**3, rel=1e-12)
    a = fem.cantilever(E=E, nu=0.3, density=1000.0, domain=full)
    b = fem.cantilever(E=E, nu=0.3, density=1000.0, domain=notched)
    assert b.tip_deflection > a.tip_deflection
    weight = 1000.0 * fem.GRAVITY * notched.volume
    assert b.reaction_force[2] == pytest.approx(weight, rel=1e-9)
    assert b.theory == {}  # no beam theory for a non-prismatic solid


def test_voxel_hex_cells_and_boundary_faces():
    occ = np.ones((4, 2, 2), dtype=bool)
    dom = fem.VoxelDomain(occ, 0.5, cell="hex")
    assert dom.describe()["elements"] == 16
    assert dom.facets("x_max").size == 4
    with pytest.raises(ValueError, match="unknown boundary"):
        dom.facets("top")


def test_disconnected_voxels_are_rejected():
    occ = np.zeros((3, 3, 3), dtype=bool)
    occ[0, 0, 0] = occ[1, 1, 0] = True  # touching along an edge only: a hinge
    with pytest.raises(ValueError, match="separate pieces"):
        fem.VoxelDomain(occ, 1.0)
    with pytest.raises(ValueError, match="no occupied"):
        fem.VoxelDomain(np.zeros((2, 2, 2), bool), 1.0)


def test_bad_meshes_are_rejected():
    base = skfem.MeshTet.init_tensor(*[np.linspace(0.0, 1.0, 3)] * 3)
    centre = int(np.argmin(np.linalg.norm(base.p - 0.5, axis=0)))
    p = base.p.copy()
    p[:, centre] = [0.5, 0.5, 1.6]  # pushed through the top: folded elements
    with pytest.raises(ValueError, match="inverted"):
        fem.MeshDomain(skfem.MeshTet(p, base.t))
    p = base.p.copy()
    p[:, centre] = [0.5, 0.5, 0.0]  # onto the bottom face: flat tetrahedra
    with pytest.raises(ValueError, match="zero-volume"):
        fem.MeshDomain(skfem.MeshTet(p, base.t))
    hexes = skfem.MeshHex.init_tensor(*[np.linspace(0.0, 1.0, 3)] * 3)
    p = hexes.p.copy()
    p[:, centre] = [0.5, 0.5, 1.7]
    with pytest.raises(ValueError, match="inverted"):
        fem.MeshDomain(skfem.MeshHex(p, hexes.t))
    fem.MeshDomain(hexes)  # the untouched mesh is fine


def test_input_errors_name_their_cause():
    with pytest.raises(ValueError, match="length"):
        fem.cantilever(-1.0, 0.1, 0.1, E=E, nu=0.3)
    with pytest.raises(ValueError, match="density"):
        fem.cantilever(1.0, 0.1, 0.1, E=E, nu=0.3, density=0.0, load="gravity")
    with pytest.raises(ValueError, match="order"):
        fem.cantilever(1.0, 0.1, 0.1, E=E, nu=0.3, order=3)
    with pytest.raises(ValueError, match="no Dirichlet"):
        fem.solve_static(
            fem.BoxDomain(1, 0.1, 0.1, resolution=1),
            fem.Material(E, 0.3),
            dirichlet=[],
            gravity=[0, 0, -1.0],
        )


# --------------------------------------------------------------------------- solvers, dynamics
def test_iterative_solvers_agree_with_the_direct_one():
    args = dict(E=E, nu=0.3, density=1000.0, resolution=1)
    direct = fem.cantilever(0.5, 0.05, 0.05, **args)
    for solver in ("amg", "cg"):
        it = fem.cantilever(0.5, 0.05, 0.05, solver=solver, **args)
        assert it.tip_deflection == pytest.approx(direct.tip_deflection, rel=1e-6)


def test_newmark_step_load_overshoots_to_twice_static_at_the_first_frequency():
    L, b, h = 1.0, 0.05, 0.05
    dom = fem.BoxDomain(L, b, h, resolution=1)
    mat = fem.Material(E, 0.0, 1000.0)
    model = fem.FemModel(dom, mat)
    load = [fem.Traction("x_max", [0.0, 0.0, -1e-3 / (b * h)])]
    static = fem.solve_static(dom, mat, tractions=load, model=model)
    d_static = -fem.face_average(model, static.u, "x_max")[2]
    period = 1.0 / fem.solve_modal(dom, mat, 1, model=model).frequencies_hz[0]
    run = fem.solve_transient(dom, mat, dt=period / 50, n_steps=100, tractions=load, model=model)
    z = -run.history[:, 2]
    assert z.max() == pytest.approx(2.0 * d_static, rel=0.05)
    s = z - d_static
    up = np.nonzero((s[:-1] < 0) & (s[1:] >= 0))[0]
    t_cross = run.times[up] - s[up] * (run.times[up + 1] - run.times[up]) / (s[up + 1] - s[up])
    assert np.diff(t_cross)[0] == pytest.approx(period, rel=0.01)


# --------------------------------------------------------------------------- CLI
def _cli(argv):
    from opsim.commands import fem as fem_cmd

    parser = argparse.ArgumentParser(prog="opsim")
    fem_cmd.register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(argv)
    return args.func(args)


def test_cli_cantilever_json(capsys, tmp_path):
    argv = [
        "fem",
        "cantilever",
        "--length",
        "1",
        "--width",
        "0.1",
        "--height",
        "0.05",
        "--E",
        "1e6",
        "--nu",
        "0",
        "--density",
        "1000",
        "--resolution",
        "1",
        "--modes",
        "2",
    ]
    assert _cli(argv + ["--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    for key in ("tip_deflection", "frequencies_hz", "dofs", "solve_seconds"):
        assert key in data
    assert data["tip_deflection"] == pytest.approx(data["theory"]["timoshenko"], rel=0.01)
    assert len(data["frequencies_hz"]) == 2
    out = tmp_path / "r.json"
    assert _cli(argv + ["--json", str(out)]) == 0
    assert "tip deflection" in capsys.readouterr().out
    assert json.loads(out.read_text())["dofs"] == data["dofs"]


def test_cli_stretch_twist_and_errors(capsys, tmp_path):
    common = [
        "--length",
        "0.1",
        "--width",
        "0.02",
        "--height",
        "0.02",
        "--E",
        "1e6",
        "--nu",
        "0.3",
        "--resolution",
        "1",
    ]
    assert _cli(["fem", "stretch", *common, "--strain", "0.002", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["effective_nu"] == pytest.approx(0.3, abs=1e-9)
    assert _cli(["fem", "twist", *common, "--torque", "1e-4", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["end_rotation"] > 0
    occ = tmp_path / "occ.npy"
    np.save(occ, np.ones((10, 2, 2), dtype=bool))
    assert (
        _cli(
            [
                "fem",
                "cantilever",
                "--occupancy",
                str(occ),
                "--spacing",
                "0.01",
                "--E",
                "1e6",
                "--nu",
                "0.3",
                "--json",
            ]
        )
        == 0
    )
    assert json.loads(capsys.readouterr().out)["domain"]["kind"] == "voxel"
    with pytest.raises(ValueError, match="Poisson"):
        _cli(
            [
                "fem",
                "stretch",
                "--length",
                "0.1",
                "--width",
                "0.02",
                "--height",
                "0.02",
                "--E",
                "1e6",
                "--nu",
                "0.5",
            ]
        )
    with pytest.raises(ValueError, match="--length"):
        _cli(["fem", "twist", "--E", "1e6", "--nu", "0.3"])


def test_opsim_entry_point_reports_bad_input(capsys):
    from opsim.cli import main

    argv = [
        "fem",
        "cantilever",
        "--length",
        "1",
        "--width",
        "0.1",
        "--height",
        "0.1",
        "--E",
        "-1",
        "--nu",
        "0.3",
        "--resolution",
        "1",
    ]
    assert main(argv) == 1
    assert "Young's modulus" in capsys.readouterr().err
