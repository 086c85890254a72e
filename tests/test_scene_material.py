"""Materials in scenes: ``material = {E, nu, density}`` on a body, ``integrator`` and ``scheme``
at the top level (:mod:`opsim.scene`), what ``summary.json`` reports, the units, and the
built-in scenes' bodies holding their shape under their own weight (checked against beam
theory and against a rubber's stiffness)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from opsim.scene import Scene, SceneError, builtin_names, load_builtin

G = 9.81

BAR = """
name = "bar"
dt = 0.004166666666666667
iterations = 4
{top}
[[planes]]
[[bodies]]
name = "bar"
primitive = {{ kind = "box", size = [0.4, 0.2, 0.2] }}
position = [0.0, 0.0, 0.3]
spacing = 0.05
{body}
"""


def bar(body="material = { E = 1e5, nu = 0.3, density = 500 }", top="") -> Scene:
    return Scene.from_toml(BAR.format(body=body, top=top), source="bar.toml")


# --- keys ---------------------------------------------------------------------------------
def test_a_material_makes_the_scene_physical_and_round_trips(tmp_path):
    sc = bar()
    assert sc.bodies[0].material == {"E": 1e5, "nu": 0.3, "density": 500.0}
    assert sc.integrator is None and sc.resolved_integrator == "physical"
    assert Scene.load(sc.save(tmp_path / "s.toml")) == sc  # alpha is not written beside it
    built = sc.build()
    w, h = built.world, built.handles[0]
    assert w.integrator == "physical" and w.scheme == "implicit-euler"
    assert h.body.material.E == 1e5 and h.body.material.nu == 0.3
    # density from the material: 128 lattice particles of h³ each weigh ρ·(0.4·0.2·0.2 m³)
    assert h.body.mass == pytest.approx(500.0 * 0.4 * 0.2 * 0.2, rel=1e-9)
    assert w.num_affine_terms > 0  # ν > 0: the volume term is set
    assert bar(top='scheme = "midpoint"').build().world.scheme == "midpoint"
    plain = bar(body="alpha = 0.4")
    assert plain.resolved_integrator == "position-based"
    assert np.allclose(plain.build().world.alpha, 0.4)


def test_material_density_overrides_the_body_density_and_defaults_to_it():
    assert bar("density = 800\nmaterial = { E = 1e5 }").build().handles[
        0
    ].body.mass == pytest.approx(800 * 0.016)
    assert bar("density = 800\nmaterial = { E = 1e5, density = 200 }").build().handles[
        0
    ].body.mass == pytest.approx(200 * 0.016)


@pytest.mark.parametrize(
    "body, top, where, what",
    [
        ("material = { nu = 0.3 }", "", "bodies[0].material.E", "missing"),
        ("material = { E = -1.0 }", "", "bodies[0].material.E", "must be > 0 Pa"),
        ("material = { E = 'soft' }", "", "bodies[0].material.E", "expected a number"),
        ("material = { E = 1e30 }", "", "bodies[0].material.E", "absurd value"),
        ("material = { E = 1e5, nu = 0.5 }", "", "bodies[0].material.nu", "incompressible"),
        ("material = { E = 1e5, nu = -1.0 }", "", "bodies[0].material.nu", "(-1, 0.5)"),
        ("material = { E = 1e5, density = 0 }", "", "bodies[0].material.density", "> 0"),
        ("material = { E = 1e5, G = 3e4 }", "", "bodies[0].material.G", "unknown key"),
        ("material = 1e5", "", "bodies[0].material", "expected a table"),
        ("alpha = 0.5\nmaterial = { E = 1e5 }", "", "bodies[0].alpha", "not both"),
        ("alpha = 0.5", 'integrator = "physical"', "bodies[0]", "has no material"),
        ("alpha = 0.5", 'scheme = "midpoint"', "scheme", "only for the physical"),
        ("material = { E = 1e5 }", 'integrator = "fem"', "integrator", "unknown value"),
        ("material = { E = 1e5 }", 'scheme = "rk4"', "scheme", "unknown value"),
    ],
)
def test_bad_material_keys_are_named(body, top, where, what):
    with pytest.raises(SceneError) as e:
        bar(body, top)
    msg = str(e.value)
    assert msg.startswith(f"bar.toml: {where}: ") and what in msg, msg


def test_a_material_changed_in_python_is_checked_before_building():
    sc = bar()
    sc.bodies[0].material = {"E": 0.0}
    with pytest.raises(SceneError, match=r"bodies\[0\]\.material\.E: .*must be > 0"):
        sc.build()
    sc.bodies[0].material = None  # a physical scene without a material on a body
    sc.integrator = "physical"
    with pytest.raises(SceneError, match=r"bodies\[0\]: 'bar' has no material"):
        sc.build()


def test_position_based_takes_e_through_plain_op_and_refuses_a_stiff_one():
    top = 'integrator = "position-based"'
    soft = bar("material = { E = 2e3, density = 500 }", top).build()
    softer = bar("material = { E = 1e3, density = 500 }", top).build()
    a, b = soft.world.alpha, softer.world.alpha
    assert soft.world.integrator == "position-based"
    assert 0 < a.min() and a.max() < 1 and np.allclose(a, 2 * b)  # plain OP: α ∝ E
    with pytest.raises(SceneError) as e:
        bar("material = { E = 1e8, density = 500 }", top).build()
    msg = str(e.value)
    assert msg.startswith("bar.toml: bodies[0].material (bar): ") and "needs alpha" in msg
    assert "use integrator = 'physical'" in msg


def test_too_coarse_a_body_for_a_material_is_named():
    sc = bar()
    sc.bodies[0].spacing = 0.1  # 2 particles through the 0.2 m sides
    with pytest.raises(SceneError, match=r"bodies\[0\]\.material \(bar\): resolution: 2 parti"):
        sc.build()


def test_units_mm_give_the_same_physics():
    """E in Pa and density in kg/m³ whatever the length unit: the same bar written in mm
    has the same masses and k, and moves the same (positions in metres)."""
    m = bar()
    mm = Scene.from_toml(
        BAR.format(body="material = { E = 1e5, nu = 0.3, density = 500 }", top='units = "mm"')
        .replace("[0.4, 0.2, 0.2]", "[400, 200, 200]")
        .replace("[0.0, 0.0, 0.3]", "[0.0, 0.0, 300.0]")
        .replace("spacing = 0.05", "spacing = 50")
    )
    a, b = m.build().world, mm.build().world
    assert np.allclose(a.masses, b.masses, rtol=1e-12)
    assert np.allclose(a.stiffness, b.stiffness, rtol=1e-9)
    a.step(40)
    b.step(40)
    assert np.allclose(a.positions, b.positions, rtol=0, atol=1e-9)
    assert a.positions[:, 2].min() < 0.3 - 0.1 - 0.01  # it fell: the comparison means something


def test_summary_reports_each_bodys_material(tmp_path):
    sc = bar()
    sc.bodies.append(
        Scene.from_toml(
            BAR.format(body="material = { E = 4e5, nu = 0.3, density = 500 }", top="")
        ).bodies[0]
    )
    sc.bodies[1].name, sc.bodies[1].position = "stiffer", (1.0, 0.0, 0.3)
    sc.output.preview = sc.output.glb = sc.output.npz = False
    s = sc.run(tmp_path / "out", progress=False, duration=0.1)
    j = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert s["integrator"] == j["integrator"] == "physical" and j["scheme"] == "implicit-euler"
    soft, stiff = (b["stiffness"] for b in j["bodies"])
    assert soft["from"] == "material" and soft["material"]["E"] == 1e5
    assert soft["material"]["nu"] == 0.3 and soft["material"]["density"] == 500.0
    t = soft["terms"]
    assert t["members"] == 27 and t["across"] == 4.0 and t["surface"] == "full"
    assert t["c_mu"] > 0 and t["c_lam"] > 0 and t["lam"] > 0
    # k ∝ μ ∝ E at the same ν, density and stencil; λ likewise
    assert stiff["k_1_s2"] == pytest.approx(4 * soft["k_1_s2"], rel=1e-9)
    assert stiff["terms"]["lam"] == pytest.approx(4 * t["lam"], rel=1e-9)
    # λ reported is c_λ times Lamé's λ = E ν / ((1 + ν)(1 − 2ν)) of the material
    assert t["lam"] == pytest.approx(t["c_lam"] * 1e5 * 0.3 / (1.3 * 0.4), rel=1e-9)
    plain = bar(body="alpha = 0.4")
    plain.output.preview = plain.output.glb = plain.output.npz = False
    p = plain.run(tmp_path / "plain", progress=False, duration=0.05)
    assert p["integrator"] == "position-based"
    assert p["bodies"][0]["stiffness"] == {"from": "alpha", "alpha": pytest.approx(0.4)}


# --- the built-in scenes --------------------------------------------------------------------
#: Built-in scenes kept on plain OP's α, and why (docs/scenes.md).
PLAIN_OP = {
    # two layers of particles: thinner than the calibration's MIN_ACROSS
    "sheet-sphere",
    # contact with the bowl and between bodies is a constraint of the physical global step,
    # and with a gelatin material test_contact_scenes' checks pass, but the pile costs 1-2 s
    # per step: opsim run would take minutes (docs/scenes.md)
    "jelly-bowl",
}


def test_builtin_bodies_have_materials_except_the_contact_scenes():
    """Every built-in body has a real material, but the plain-OP contact scenes'."""
    from opsim.material import MIN_ACROSS

    for name in builtin_names():
        sc = load_builtin(name)
        for b in sc.bodies:
            if name in PLAIN_OP:
                assert b.material is None
                continue
            assert b.material is not None, (name, b.name)
            assert 1e3 <= b.material["E"] <= 1e7 and 0 <= b.material["nu"] <= 0.45
        want = "position-based" if name in PLAIN_OP else "physical"
        assert sc.resolved_integrator == want, name
    sheet = load_builtin("sheet-sphere").build().world
    z = np.round(sheet.positions[:, 2] / 1e-6)
    assert len(np.unique(z)) < MIN_ACROSS  # the reason it is exempt


def _static(name: str, body: int):
    """The scene's body alone (no ground), at static equilibrium under gravity."""
    sc = load_builtin(name)
    sc.bodies, sc.planes = [sc.bodies[body]], []
    w = sc.build().world
    x0 = w.positions.copy()
    r = w.solve_static(max_iterations=3000, tol=1e-7)
    assert r.converged
    return sc.bodies[0].material, x0, w.positions


def test_the_foam_plank_sags_as_a_clamped_beam():
    """bridge's plank, clamped over its 1.04 m span: mid-span sag within 15 % of Timoshenko's
    clamped–clamped beam, q L⁴ / (384 E I) + q L² / (8 κ G A) with κ = 5/6 (measured: 9 %
    above)."""
    m, x0, x = _static("bridge", 0)
    E, nu, rho = m["E"], m["nu"], m["density"]
    t, L = 0.12, 1.04
    q = rho * G * t  # load per unit width; I and A per unit width too
    expected = q * L**4 / (384 * E * t**3 / 12) + q * L**2 / (8 * (5 / 6) * E / (2 + 2 * nu) * t)
    mid = np.abs(x0[:, 0]) < 0.021
    sag = float(np.mean(x0[mid, 2] - x[mid, 2]))
    assert sag == pytest.approx(expected, rel=0.15)


def test_the_silicone_cantilever_does_not_fold():
    """default's cantilever (free length about 0.56 m, 0.2 m thick, E = 1 MPa): its tip sags
    less than a fifth of its length (measured: 0.13), within a factor of 2 of Timoshenko's cantilever
    q L⁴ / (8 E I) + q L² / (2 κ G A) (measured: 1.6 times it — a short, thick beam clamped
    by a block of pinned particles)."""
    m, x0, x = _static("default", 1)
    E, nu, rho = m["E"], m["nu"], m["density"]
    t = 0.2
    L = float(x0[:, 0].max()) - 0.27  # from the edge of the clamp (pins up to x = 0.27)
    q = rho * G * t
    expected = q * L**4 / (8 * E * t**3 / 12) + q * L**2 / (2 * (5 / 6) * E / (2 + 2 * nu) * t)
    tip = x0[:, 0] > x0[:, 0].max() - 0.01
    sag = float(np.mean(x0[tip, 2] - x[tip, 2]))
    assert 0 < sag < 0.2 * L
    assert 0.5 * expected < sag < 2.0 * expected


def test_a_rubber_sphere_keeps_its_shape_on_the_ground():
    """bridge's rubber sphere (E = 1 MPa, r = 0.12 m) dropped on the ground: under its weight
    it should flatten by ρ g r / E ≈ 0.3 %; at the scenes' dt = 1/240 s plane contact
    squashes it by about 5 % once the impact has rung down (at 1/60 s: 42 %, docs/scenes.md).
    Less than 8 % after 2.5 s is asserted."""
    sc = load_builtin("bridge")
    sc.bodies = [sc.bodies[3]]
    w = sc.build().world
    h0 = float(np.ptp(w.positions[:, 2]))
    w.step(int(round(2.5 / sc.dt)))
    assert float(np.ptp(w.positions[:, 2])) > 0.92 * h0
