"""The interactive viewer (``opsim view``): simulation core, CLI errors, and an end-to-end run in
headless Chromium (Debian's ``chromium``, driven by Python playwright).

The browser test fails, rather than skips, when Chromium or playwright is missing: CI installs
both (``apt-get install -y chromium``; playwright comes with the ``test`` extra). Set
``OPSIM_CHROMIUM`` to use another Chromium binary. The screenshot is kept as
``test-artifacts/viewer.png``.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from opsim.viewer import check_port, free_port, geometry, scenes
from opsim.viewer.sim import Simulation

ROOT = Path(__file__).resolve().parents[1]
ARTIFACTS = ROOT / "test-artifacts"


# --- geometry -------------------------------------------------------------------------------
@pytest.mark.parametrize("subdivisions", [0, 1, 2])
def test_icosphere_is_a_closed_outward_unit_sphere(subdivisions):
    v, f = geometry.icosphere(subdivisions)
    assert np.allclose(np.linalg.norm(v, axis=1), 1.0, atol=1e-6)
    assert len(f) == 20 * 4**subdivisions
    edges = {tuple(sorted(e)) for t in f for e in ((t[0], t[1]), (t[1], t[2]), (t[2], t[0]))}
    assert len(v) - len(edges) + len(f) == 2  # Euler characteristic of a sphere
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    normals = np.cross(b - a, c - a)
    assert np.all(np.einsum("ij,ij->i", normals, a + b + c) > 0)  # outward winding


def test_rotation_to_wxyz_maps_z_onto_the_normal():
    def rotate(q, x):
        w, u = q[0], q[1:]
        return x + 2 * np.cross(u, np.cross(u, x) + w * x)

    for n in ([0, 0, 1], [0, 0, -1], [1, 0, 0], [0.3, -0.4, 0.86]):
        q = geometry.rotation_to_wxyz(n)
        assert np.isclose(np.linalg.norm(q), 1.0)
        assert np.allclose(rotate(q, np.array([0.0, 0.0, 1.0])), np.array(n) / np.linalg.norm(n))


def test_quaternion_order_and_plane_anchor():
    q = np.array([[0.1, 0.2, 0.3, 0.9]])
    assert np.allclose(geometry.xyzw_to_wxyz(q), [[0.9, 0.1, 0.2, 0.3]])
    p = geometry.plane_anchor([0, 0, 2.0], 0.5, [1.0, 2.0, 3.0])
    assert np.allclose(p, [1.0, 2.0, 0.5])


def test_pick_along_ray_takes_the_first_hit_and_misses_cleanly():
    pos = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
    radii = np.full((3, 3), 0.1)
    down = (0.0, 0.0, -1.0)
    assert geometry.pick_along_ray(pos, radii, (0, 0, 5), down) == 1  # nearer of two on the ray
    assert geometry.pick_along_ray(pos, radii, (1.05, 0, 5), down) == 2
    assert geometry.pick_along_ray(pos, radii, (0.5, 0, 5), down) is None
    assert geometry.pick_along_ray(pos, radii, (0, 0, -5), down) is None  # behind the origin


def test_energies():
    pos = np.array([[0.0, 0.0, 2.0], [1.0, 0.0, 0.0]])
    vel = np.array([[1.0, 0.0, 0.0], [0.0, 2.0, 0.0]])
    kinetic, potential = geometry.energies(pos, vel, [2.0, 1.0], [0, 0, -10.0])
    assert np.isclose(kinetic, 0.5 * 2 * 1 + 0.5 * 1 * 4)
    assert np.isclose(potential, 2.0 * 10 * 2)


COLLIDERS_CM = """
name = "colliders-cm"
units = "cm"
[[planes]]
[[bodies]]
name = "gel"
primitive = { kind = "box", size = [30, 30, 30] }
position = [0, 0, 90]
spacing = 10
[[colliders]]
primitive = { kind = "box", size = [90, 60, 10] }
position = [0, 0, 35]
rotation = [0, 0, 90]
[[colliders]]
primitive = { kind = "sphere", radius = 15 }
scale = 2.0
position = [60, 0, 20]
[[colliders]]
primitive = { kind = "capsule", radius = 10, length = 30 }
position = [-60, 0, 30]
velocity = [0, 20, 0]
[[colliders]]
primitive = { kind = "plane", size = [40, 20] }
position = [0, 80, 5]
"""


def test_collider_meshes_have_the_colliders_sizes_in_metres(tmp_path):
    from opsim.scene import Scene

    sc = Scene.from_toml(COLLIDERS_CM)
    (box, _), (ball, _), (cap, _), (quad, qf) = geometry.collider_meshes(sc, 1.0)
    assert np.allclose(np.ptp(box, axis=0), [0.9, 0.6, 0.1])  # cm → m, own frame
    assert np.allclose(np.linalg.norm(ball, axis=1), 0.3, rtol=1e-6)  # 15 cm × scale 2
    assert np.allclose(np.ptp(cap, axis=0), [0.2, 0.2, 0.5])  # 30 cm between cap centres
    assert np.allclose(np.ptp(quad, axis=0), [0.4, 0.2, 0.0]) and len(qf) == 2
    w = sc.build().world
    world_box = geometry.placed(box, *w.collider_pose(0))  # rotated 90° about z
    assert np.allclose(np.ptp(world_box, axis=0), [0.6, 0.9, 0.1])
    assert np.allclose(world_box.mean(0), [0.0, 0.0, 0.35])


def test_previews_draw_the_colliders(tmp_path):
    """The preview strip shows the colliders in their colour, the moving one where it is."""
    from PIL import Image

    from opsim.preview import COLLIDER_COLOR
    from opsim.scene import Scene

    sc = Scene.from_toml(COLLIDERS_CM)
    sc.output.gif = sc.output.glb = sc.output.npz = False
    sc.output.strip_frames = 2
    sc.run(tmp_path / "out", progress=False, duration=1.0)
    rgb = np.asarray(Image.open(tmp_path / "out" / "preview.png").convert("RGB"))
    mask = body_mask(rgb, tuple(int(255 * c) for c in COLLIDER_COLOR))
    half = rgb.shape[1] // 2
    first, last = mask[:, :half], mask[:, half:]
    assert first.mean() > 0.02 and last.mean() > 0.02  # colliders cover part of each frame
    # the frames differ: the capsule moved 20 cm along y (and the gel fell onto the box)
    assert (first != last).mean() > 0.001


# --- simulation core ------------------------------------------------------------------------
BOX_SCENE = """
name = "test-box"
dt = 0.016666666666666666
damping = 0.25
[[planes]]
[[bodies]]
name = "box"
primitive = { kind = "box", size = [0.4, 0.4, 0.4] }
position = [0.0, 0.0, 0.5]
spacing = 0.1
[[bodies]]
name = "softer"
primitive = { kind = "box", size = [0.2, 0.2, 0.2] }
position = [1.0, 0.0, 0.3]
spacing = 0.1
alpha = 0.5
"""


@pytest.fixture
def box_scene(tmp_path) -> str:
    path = tmp_path / "box.toml"
    path.write_text(BOX_SCENE)
    return str(path)


@pytest.fixture
def sim(box_scene):
    return Simulation(box_scene)


def test_parameters_apply_to_the_world(sim):
    w = sim.world
    sim.set_param("alpha", 0.4)
    sim.set_param("iterations", 7)
    sim.set_param("dt", 0.004)
    sim.set_param("damping", 1.5)
    assert np.allclose(sim.world.alpha, 0.4)
    assert (w.iterations, w.dt, w.damping) == (7, 0.004, 1.5)
    assert sim.params["iterations"] == 7
    with pytest.raises(ValueError, match="alpha: must lie in"):
        sim.set_param("alpha", 1.5)
    with pytest.raises(ValueError, match="unknown parameter"):
        sim.set_param("stiffness", 1.0)
    with pytest.raises(ValueError, match="unknown mode"):
        sim.set_param("mode", "cubic")
    assert np.allclose(sim.world.alpha, 0.4)  # rejected values change nothing


def test_beta_and_mode_rebuild_the_world_keeping_the_state(sim):
    sim.step(20)
    before = {k: getattr(sim.world, k) for k in ("positions", "velocities", "orientations")}
    t = sim.time
    sim.set_param("mode", "quadratic")
    sim.set_param("beta", 0.6)
    assert all(h.body.beta == 0.6 and h.body.mode == "quadratic" for h in sim.scene.handles)
    for key, value in before.items():
        assert np.allclose(getattr(sim.world, key), value)
    assert sim.time == pytest.approx(t)
    assert sim.world.planes == [([0.0, 0.0, 1.0], 0.0, 0.5)]
    sim.step(5)
    assert np.all(np.isfinite(sim.world.positions))


def _body(sim, name):
    return next(r for r in sim.material_status()["bodies"] if r["name"] == name)


def test_material_mode_runs_the_physical_integrator(sim):
    assert sim.world.integrator == "position-based"
    assert _body(sim, "box")["material"] is False  # α mode: nothing takes the material
    sim.set_param("E", 2e3)  # stored, not applied in α mode
    assert np.allclose(sim.world.alpha, [1.0] * 64 + [0.5] * 8)
    sim.set_param("stiffness_from", "material")
    assert sim.world.integrator == "physical"
    box, softer = _body(sim, "box"), _body(sim, "softer")
    # The 4-particle box takes the material, oriented as the scene has it; the 2-across one
    # cannot.
    assert box["material"] and not box["point_particles"] and box["error"] is None
    assert "point-particle calibration" in box["note"]
    assert box["E"] == 2e3 and box["E_set"] == 2e3
    assert not softer["material"] and "needs >= 3" in softer["reason"]
    assert sim.scene.handles[0].body.oriented and sim.scene.handles[1].body.oriented
    k = box["k"]
    sim.set_param("E", 8e3)  # k ∝ μ ∝ E at a fixed ν
    assert _body(sim, "box")["k"] == pytest.approx(4 * k, rel=1e-9)
    h = sim.scene.handles[0]
    assert np.allclose(sim.world.stiffness[h.group_start : h.group_start + h.group_count], 4 * k)
    sim.step(5)
    assert np.all(np.isfinite(sim.world.positions))


def _width_after_settling(scene_path, nu):
    """Lateral extent and height of the box resting on the ground, squashed by its weight."""
    s = Simulation(scene_path)
    s.set_param("stiffness_from", "material")
    s.set_param("E", 2e4)
    s.set_param("nu", nu)
    s.step(90)
    x = s.world.positions[s.scene.handles[0].slice]
    return float(np.ptp(x[:, 0])), float(np.ptp(x[:, 2]))


def test_nu_has_a_visible_effect(tmp_path):
    """The Poisson effect: a block squashed by its own weight (E = 20 kPa, ρgH/2E ≈ 0.1) on a
    frictionless ground is in uniaxial stress, so its lateral strain is ν × the axial one. The
    axial strain grows linearly from 0 at the top to twice its mean at the bottom, so the
    widest layer widens by between ν ε̄ W and 2 ν ε̄ W (ε̄ the mean shortening, W = 0.3 m);
    with ν = 0 (springs alone) it keeps its width."""
    path = tmp_path / "box.toml"
    path.write_text(BOX_SCENE.replace("[[planes]]\n", "[[planes]]\nfriction = 0.0\n"))
    W = 0.3
    (w0, h0), *rest = (_width_after_settling(str(path), nu) for nu in (0, 0.25, 0.45))
    assert h0 < W * 0.95  # it sags (rest height 0.3 m)
    assert w0 == pytest.approx(W, abs=0.005)  # ν = 0: no lateral strain
    widths = [w0]
    for nu, (w, h) in zip((0.25, 0.45), rest):
        eps = (W - h) / W
        assert nu * eps * W * 0.9 < w - w0 < 2 * nu * eps * W * 1.1, (nu, w - w0, eps)
        widths.append(w)
    assert widths[0] + 0.005 < widths[1] < widths[2] - 0.003  # visibly wider with ν


def test_out_of_range_material_values_change_nothing(sim):
    sim.set_param("stiffness_from", "material")
    sim.set_param("E", 5e3)
    k = sim.world.stiffness.copy()
    with pytest.raises(ValueError, match="E: must lie in"):
        sim.set_param("E", -1.0)
    with pytest.raises(ValueError, match="nu: must lie in"):
        sim.set_param("nu", 0.5)
    with pytest.raises(ValueError, match="stiffness_from"):
        sim.set_param("stiffness_from", "steel")
    assert np.array_equal(sim.world.stiffness, k) and sim.params["E"] == 5e3
    sim.set_param("E", 1e9)  # stiff as glass at dt = 1/60 s: implicit Euler stays finite
    sim.step(10)
    assert np.all(np.isfinite(sim.world.positions)) and sim.material_status()["error"] is None


def test_material_mode_survives_rebuilds_reset_and_back(sim):
    alpha0 = sim.world.alpha.copy()
    sim.step(10)
    sim.set_param("E", 3e3)
    sim.set_param("point_particles", True)  # material mode: oriented bodies as points
    sim.set_param("stiffness_from", "material")
    k = _body(sim, "box")["k"]
    sim.set_param("beta", 0.5)  # a rebuild keeps the point particles and their k
    sim.set_param("mode", "linear")
    assert not sim.scene.handles[0].body.oriented
    # A material body stays rigid: β would take half its calibrated stiffness away.
    assert sim.params["beta"] == 0.5 and sim.scene.handles[0].body.beta == 0.0
    assert sim.material_status()["error"] is None
    assert _body(sim, "box")["k"] == pytest.approx(k) and sim.world.integrator == "physical"
    sim.reset()  # parameters changed since the scene loaded stay, material mode included
    assert sim.params["stiffness_from"] == "material" and sim.params["E"] == 3e3
    assert _body(sim, "box")["k"] == pytest.approx(k)
    sim.set_param("point_particles", False)  # oriented bodies keep their orientations then
    box = _body(sim, "box")
    assert box["material"] and "point-particle calibration" in box["note"]
    assert sim.scene.handles[0].body.oriented and box["k"] == pytest.approx(k)
    sim.set_param("stiffness_from", "alpha")  # back: oriented particles, the scene's α
    assert sim.world.integrator == "position-based"
    assert all(h.body.oriented for h in sim.scene.handles)
    assert np.allclose(sim.world.alpha, alpha0)
    sim.load(sim.scene_arg)  # a fresh load takes the scene's own parameters
    assert sim.params["stiffness_from"] == "alpha"


MATERIAL_SCENE = """
name = "test-materials"
dt = 0.016666666666666666
damping = 1.0
[[planes]]
[[bodies]]
name = "gel"
primitive = { kind = "box", size = [0.4, 0.4, 0.4] }
position = [0.0, 0.0, 0.3]
spacing = 0.1
oriented = false
material = { E = 2e4, nu = 0.3, density = 1000 }
[[bodies]]
name = "rubber"
primitive = { kind = "box", size = [0.4, 0.4, 0.4] }
position = [1.0, 0.0, 0.3]
spacing = 0.1
oriented = false
material = { E = 1e6, nu = 0.4, density = 1100 }
[[colliders]]
name = "paddle"
primitive = { kind = "box", size = [0.2, 0.6, 0.05] }
position = [-1.0, 0.0, 0.6]
velocity = [0.5, 0.0, 0.0]
"""


def test_a_scene_with_materials_opens_in_material_mode(tmp_path):
    path = tmp_path / "materials.toml"
    path.write_text(MATERIAL_SCENE)
    sim = Simulation(str(path))
    assert sim.params["stiffness_from"] == "material" and sim.world.integrator == "physical"
    gel, rubber = _body(sim, "gel"), _body(sim, "rubber")
    assert (gel["E"], gel["nu"], rubber["E"], rubber["nu"]) == (2e4, 0.3, 1e6, 0.4)
    assert sim.params["E"] == 2e4 and sim.params["nu"] == 0.3  # the first body's
    # the same ν, density and stencil: k ∝ E / ρ between the two bodies
    sim.set_param("nu", 0.3)  # now every body takes the controls' ν (E not moved yet)
    gel, rubber = _body(sim, "gel"), _body(sim, "rubber")
    assert rubber["E"] == 1e6 and rubber["nu"] == 0.3
    assert rubber["k"] / gel["k"] == pytest.approx((1e6 / 1100) / (2e4 / 1000), rel=1e-9)
    sim.set_param("E", 5e4)  # the E control sets every body's E
    assert _body(sim, "rubber")["E"] == 5e4 == _body(sim, "gel")["E"]
    # Through α mode and back, a scripted collider keeps its place on the scene's clock.
    sim.step(30)
    sim.set_param("stiffness_from", "alpha")
    sim.step(30)
    sim.set_param("stiffness_from", "material")
    sim.step(30)
    (p, _q), t = sim.world.collider_pose(0), sim.time
    assert sim.world.integrator == "physical" and t == pytest.approx(1.5)
    assert np.allclose(p, [-1.0 + 0.5 * t, 0.0, 0.6])
    assert sim.collider_status()[0]["position"] == pytest.approx(list(p))
    sim.load(str(path))  # a fresh load: the scene's own materials again
    assert _body(sim, "rubber")["E"] == 1e6


def test_material_mode_with_the_physical_integrator(sim):
    sim.set_param("nu", 0.3)
    sim.set_param("stiffness_from", "material")
    status = sim.material_status()
    assert status["integrator"] == "physical" and status["nu_applied"]
    k = _body(sim, "box")["k"]
    sim.set_param("E", 2 * sim.params["E"])
    assert _body(sim, "box")["k"] == pytest.approx(2 * k, rel=1e-9)  # k ∝ μ ∝ E
    sim.step(3)
    assert np.all(np.isfinite(sim.world.positions))


def test_material_controls_in_an_in_process_viewer(box_scene):
    from opsim.viewer import Viewer

    viewer = Viewer(box_scene, port=0)
    try:
        sim, r = viewer.sim, viewer.renderer
        assert r.e_slider.disabled and r.nu_slider.disabled  # α mode
        assert "applies to: box" in r.material_note.content
        sim.set_param("stiffness_from", "material")
        r._update_material_widgets()
        assert not r.e_slider.disabled and not r.nu_slider.disabled  # physical: ν acts
        r._set_e(1e6, "slider")
        assert r.e_number.value == 1e6
        note = r.material_note.content
        assert "**physical integrator**" in note and "box: E = 1 MPa" in note
        assert "softer: no material, default k" in note and "2 particle(s)" in note
        r._set_e(2e3, "number")
        assert r.e_slider.value == pytest.approx(np.log10(2e3), abs=0.01)
        r.on_stats(sim, sim.stats())
        assert "⚠" not in r.material_note.content and "box: E = 2 kPa" in r.material_note.content
    finally:
        viewer.close()


def test_hold_moves_a_particle_and_release_restores_its_pin(sim):
    i = 3
    assert not sim.world.pinned[i]
    start = sim.world.positions[i]
    sim.hold("mouse", i, grab_point=start + [0.01, 0, 0])  # grabbed 1 cm beside its centre
    sim.move_hold("mouse", start + [0.21, 0.0, 0.3])
    sim.step(10)
    assert sim.world.pinned[i]
    assert np.allclose(sim.world.positions[i], start + [0.2, 0.0, 0.3])
    sim.release("mouse")
    assert not sim.world.pinned[i]
    sim.step(1)
    assert not np.allclose(sim.world.positions[i], start + [0.2, 0.0, 0.3])  # falls again


def test_hold_keeps_a_pinned_particle_pinned(sim):
    pinned = sim.world.pinned
    pinned[0] = True
    sim.world.pinned = pinned
    sim.hold("gizmo", 0)
    sim.hold("mouse", 0)
    sim.release("gizmo")
    assert sim.world.pinned[0]  # still held by the mouse
    sim.release("mouse")
    assert sim.world.pinned[0]  # and its own pin survives both


def test_groups_of_a_particle(sim):
    offsets, members = sim.world.group_structure()
    for i in range(sim.world.num_particles):
        k = sim.own_group(i)
        assert k == i  # implicit groups: group i is centred on particle i
        assert np.array_equal(sim.group_members(k), members[offsets[k] : offsets[k + 1]])
        ks = sim.groups_of(i)
        assert k in ks
        expect = [g for g in range(len(offsets) - 1) if i in members[offsets[g] : offsets[g + 1]]]
        assert list(ks) == expect
    assert max(len(sim.group_members(k)) for k in range(sim.world.num_groups)) > 1


def test_reset_keeps_parameters_and_load_takes_the_scenes(sim, box_scene):
    x0 = sim.world.positions
    sim.set_param("damping", 2.0)
    sim.step(30)
    sim.reset()
    assert sim.steps == 0 and np.allclose(sim.world.positions, x0)
    assert sim.world.damping == 2.0 and sim.params["damping"] == 2.0
    sim.load(box_scene)
    assert sim.world.damping == 0.25 == sim.params["damping"]
    # Untouched parameters stay the scene's own, per body (the boxes have α 1 and 0.5).
    alpha = sim.world.alpha
    assert set(np.unique(alpha)) == {0.5, 1.0}
    sim.set_param("iterations", 3)
    sim.reset()
    assert np.array_equal(sim.world.alpha, alpha) and sim.world.iterations == 3


def test_thread_pause_freezes_the_state_and_status_file_reports_it(tmp_path, box_scene):
    status = tmp_path / "status.json"
    sim = Simulation(box_scene, status_file=status)
    sim.start()
    try:
        _wait(lambda: status.exists() and json.loads(status.read_text())["steps"] > 5, 10)
        sim.call(sim.set_param, "damping", 0.75)
        sim.call(sim.pause)
        a = sim.call(lambda: (sim.steps, sim.digest()))
        time.sleep(0.4)
        assert sim.call(lambda: (sim.steps, sim.digest())) == a
        _wait(lambda: json.loads(status.read_text())["playing"] is False, 5)
        s = json.loads(status.read_text())
        assert s["params"]["damping"] == 0.75 and s["steps"] == a[0]
        assert s["state_digest"] == a[1] and s["finite"]
        sim.call(sim.play)
        _wait(lambda: sim.call(lambda: sim.steps) > a[0], 5)
        # A failing command is reported and survived.
        sim.post(sim.set_param, "alpha", 7.0)
        _wait(lambda: sim.call(lambda: sim.error) is not None, 5)
        assert "alpha" in sim.error
        n = sim.call(lambda: sim.steps)
        _wait(lambda: sim.call(lambda: sim.steps) > n, 5)
    finally:
        sim.stop()


def test_renderer_draws_picks_and_holds_without_a_browser(box_scene):
    from opsim.viewer import Viewer

    viewer = Viewer(box_scene, port=0)  # any free port; the simulation thread is not started
    try:
        sim, r = viewer.sim, viewer.renderer
        assert viewer.port > 0 and viewer.url == f"http://127.0.0.1:{viewer.port}"
        assert {"particles", "plane0"} <= set(r.nodes)
        assert len(r.nodes["particles"].batched_positions) == sim.world.num_particles
        sim.step(3)
        r.on_frame(sim)
        skins = [(k, s) for k, s in enumerate(sim.scene.skins) if s is not None]
        assert skins  # the box primitives come with their surface mesh
        for k, skin in skins:
            assert np.allclose(r.nodes[f"skin{k}"].vertices, skin.deform(sim.world), atol=1e-6)
        assert not r.nodes["particles"].visible  # with a skin, particles start hidden
        r.show_particles.value = True  # runs the callback (and, with no thread, the command) now
        assert r.nodes["particles"].visible
        assert np.allclose(r.nodes["particles"].batched_positions, sim.world.positions, atol=1e-6)
        # A click ray straight down onto a particle picks it, and shows its group.
        i = int(np.argmax(sim.world.positions[:, 2]))
        x = sim.world.positions[i]
        r._pick_ray(tuple(x + [0, 0, 2.0]), (0.0, 0.0, -1.0))
        assert sim.picked == i
        r.on_frame(sim)
        assert r._group_handles is not None
        k = sim.own_group(i)
        assert len(r._group_handles[1].points) == len(sim.group_members(k))
        from opsim.viewer.app import MEMBER, PICKED

        colors = np.asarray(r.nodes["particles"].batched_colors)
        members = sim.group_members(k)
        assert tuple(colors[i]) == PICKED
        assert all(tuple(colors[m]) == MEMBER for m in members if m != i)
        others = np.setdiff1d(np.arange(len(colors)), members)
        assert all(tuple(colors[m]) == tuple(sim.scene.colors[-1]) for m in others[-3:])
        # The gizmo holds the picked particle where it is moved to.
        r.hold_gizmo.value = True
        assert sim.held() == {"gizmo": i} and r.gizmo is not None
        sim.move_hold("gizmo", x + [0.0, 0.0, 0.5])
        sim.step(5)
        assert np.allclose(sim.world.positions[i], x + [0.0, 0.0, 0.5])
        r.hold_gizmo.value = False
        assert sim.held() == {} and r.gizmo is None and not sim.world.pinned[i]
        # A scene switch rebuilds the nodes.
        old = r.nodes["particles"]
        sim.load(box_scene)
        assert r.nodes["particles"] is not old and sim.picked is None
        stats = sim.stats()
        assert stats["colors"] and stats["num_particles"] == sim.world.num_particles
        r.on_stats(sim, stats)
        assert f"**{sim.scene_name}**" in r.readout.content
        assert f"{sim.world.num_particles} particles" in r.readout.content
        assert r.play_button.label == "Pause"
        sim.pause()
        r.on_stats(sim, sim.stats())
        assert r.play_button.label == "Play" and "paused" in r.readout.content
    finally:
        viewer.close()


def test_every_builtin_scene_loads_into_the_viewer():
    from opsim.viewer import Viewer

    names = scenes.builtin_names()
    assert "default" in names
    viewer = Viewer(names[0], port=0)
    try:
        sim, r = viewer.sim, viewer.renderer
        assert list(r.scene_args) == names  # the scene picker offers every built-in scene
        for name in names:
            sim.load(name)
            sim.step(2)
            r.on_frame(sim)
            w = sim.world
            assert sum(k.startswith("plane") for k in r.nodes) == len(w.planes)
            for k, (normal, offset, _) in enumerate(w.planes):
                p = np.asarray(r.nodes[f"plane{k}"].position)
                assert np.isclose(p @ normal / np.linalg.norm(normal), offset)  # on its plane
            skins = [i for i, s in enumerate(sim.scene.skins) if s is not None]
            assert {f"skin{i}" for i in skins} <= set(r.nodes)
            assert (r._pin_handle is not None) == bool(w.pinned.any())
            assert sum(k.startswith("collider") for k in r.nodes) == len(w.colliders)
            assert np.all(np.isfinite(w.positions)), name
            # A scene with materials opens in material mode, on the physical integrator.
            has = any(b.material for b in sim.scene.spec.bodies)
            assert sim.material_mode == has and (w.integrator == "physical") == has, name
            # Material mode: the bodies take E, the others say why they cannot.
            sim.set_param("stiffness_from", "material")
            assert sim.world.integrator == "physical"
            sim.step(2)
            r.on_frame(sim)
            r.on_stats(sim, sim.stats())
            rows = sim.material_status()["bodies"]
            assert all(row["material"] or row["reason"] for row in rows), name
            assert all(row["name"] in r.material_note.content for row in rows), name
            assert np.all(np.isfinite(sim.world.positions)), name
    finally:
        viewer.close()


def test_unknown_scene_lists_the_builtin_ones():
    with pytest.raises(ValueError) as info:
        scenes.resolve("no-such-scene")
    msg = str(info.value)
    assert "no-such-scene" in msg
    for name in scenes.builtin_names():
        assert name in msg
    with pytest.raises(FileNotFoundError):
        scenes.resolve("missing/scene.toml")


def test_port_in_use_is_refused_with_a_free_suggestion():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        with pytest.raises(OSError, match=f"port {port} on 127.0.0.1 is already in use") as e:
            check_port("127.0.0.1", port)
        suggested = int(str(e.value).rsplit("--port", 1)[1])
        assert suggested != port
        check_port("127.0.0.1", suggested)  # really free


def _cli(*argv) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "opsim.cli", *argv],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=ROOT,
    )


def test_cli_errors():
    r = _cli("view", "no-such-scene", "--port", str(free_port()))
    assert r.returncode == 1
    assert "opsim view: error: unknown scene 'no-such-scene'" in r.stderr
    assert "default" in r.stderr
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        r = _cli("view", "--port", str(port))
    assert r.returncode == 1
    assert f"port {port} on 127.0.0.1 is already in use; try --port" in r.stderr
    r = _cli("view", "--list")
    assert r.returncode == 0 and "default" in r.stdout.split()


# --- end to end in headless Chromium --------------------------------------------------------
CHROMIUM_FLAGS = [
    "--headless=new",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--use-angle=swiftshader",  # software WebGL
    "--enable-unsafe-swiftshader",
]


def _chromium() -> str:
    path = os.environ.get("OPSIM_CHROMIUM") or next(
        (p for p in map(shutil.which, ("chromium", "chromium-browser")) if p), None
    )
    if not path or not Path(path).exists():
        pytest.fail(
            "Chromium not found: the viewer test needs a real browser. Install Debian's "
            "chromium (apt-get install -y chromium) or set OPSIM_CHROMIUM to a Chromium binary."
        )
    return path


def _wait(predicate, timeout: float, what: str = "condition"):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        try:
            value = predicate()
        except (OSError, ValueError, KeyError):  # status file half-written or not there yet
            value = None
        if value is not None and value is not False:
            return value
        time.sleep(0.1)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


def body_mask(rgb: np.ndarray, color) -> np.ndarray:
    """Pixels of the body's colour (its hue, clearly saturated) under viser's lighting."""
    from PIL import Image

    hsv = np.asarray(Image.fromarray(rgb).convert("HSV")).astype(int)
    target = np.asarray(Image.new("RGB", (1, 1), tuple(color)).convert("HSV")).astype(int)[0, 0]
    dh = np.abs(hsv[..., 0] - target[0])
    dh = np.minimum(dh, 256 - dh)  # hue wraps around
    return (dh <= 14) & (hsv[..., 1] > 90) & (hsv[..., 2] > 60)


class _Server:
    """``opsim view`` as a subprocess, stopped (and if need be killed) on exit."""

    # Software WebGL is slow: fewer frames, and no shadows or image-based light.
    def __init__(self, tmp_path: Path, options=("--fps", "15", "--lite"), scene="default"):
        self.status = tmp_path / "status.json"
        self.port = free_port()
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "opsim.cli", "view", scene, "--port", str(self.port)]
            + ["--status-file", str(self.status), *options],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            cwd=ROOT,
        )
        self.output: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self):
        for line in self.proc.stdout:
            self.output.append(line)

    def state(self) -> dict:
        if self.proc.poll() is not None:
            raise AssertionError(f"opsim view exited:\n{''.join(self.output)}")
        return json.loads(self.status.read_text())

    def close(self) -> int | None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
                return None
        return self.proc.returncode


@pytest.mark.timeout(240)
def test_viewer_in_headless_chromium(tmp_path):
    chromium = _chromium()
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        pytest.fail("playwright (Python) is missing: pip install -e '.[test]'")
    from PIL import Image

    server = _Server(tmp_path)
    try:
        url = f"http://127.0.0.1:{server.port}"
        _wait(lambda: any(url in line for line in server.output), 30, "the URL on stdout")
        _wait(lambda: server.state()["steps"] > 0, 10, "the first steps")
        with sync_playwright() as pw:
            browser = pw.chromium.launch(
                executable_path=chromium,
                args=CHROMIUM_FLAGS,  # playwright gives each launch a fresh temporary profile
                headless=True,
            )
            try:
                page = browser.new_page(viewport={"width": 900, "height": 560})
                page.goto(url, timeout=30_000)
                page.wait_for_selector("canvas", timeout=30_000)
                # viser warns about software WebGL in a toast: keep it out of the picture.
                page.add_style_tag(content=".mantine-Notifications-root{display:none!important}")
                _wait(lambda: server.state()["clients"] >= 1, 15, "the browser to connect")
                shot = tmp_path / "shot.png"
                colors = server.state()["colors"]  # one per body
                # The 3D view is the part of the page left of the control panel.
                panel_x = int(page.get_by_role("button", name="Pause").bounding_box()["x"]) - 30

                def body_visible():
                    page.screenshot(path=str(shot))
                    rgb = np.asarray(Image.open(shot).convert("RGB"))
                    mask = np.any([body_mask(rgb, c) for c in colors], axis=0)
                    mask[:, panel_x:] = False
                    return (rgb, mask) if mask.mean() > 0.01 else None  # >1% of the page

                rgb, mask = _wait(body_visible, 60, "the body to appear on the canvas")
                ARTIFACTS.mkdir(exist_ok=True)
                shutil.copy(shot, ARTIFACTS / "viewer.png")
                # Not blank: a real spread of colours, and the body is one sizeable blob.
                assert rgb.std() > 10
                ys, xs = np.nonzero(mask)
                assert mask.sum() > 2000
                assert np.percentile(xs, 95) - np.percentile(xs, 5) < 0.8 * panel_x

                # A slider moves a simulation parameter.
                before = server.state()["params"]["damping"]
                label = page.locator("label", has_text="Damping (1/s)")
                track = page.locator(f"[id='{label.get_attribute('for')}']")
                track.scroll_into_view_if_needed()
                box = track.bounding_box()
                page.mouse.click(box["x"] + 0.5 * box["width"], box["y"] + box["height"] / 2)
                damping = _wait(
                    lambda: (d := server.state()["params"]["damping"]) != before and d,
                    10,
                    "the damping slider to reach the simulation",
                )
                assert 3.0 < damping < 7.0  # the middle of 0..10

                # Click the body: a particle is picked. Drag it: it is held and follows.
                cy, cx = np.median(ys), np.median(xs)
                page.mouse.click(cx, cy)
                _wait(lambda: server.state()["picked"] is not None, 10, "a picked particle")
                page.mouse.move(cx, cy)
                page.mouse.down()
                for k in range(1, 9):
                    page.mouse.move(cx, cy - 10 * k)
                    time.sleep(0.05)
                held = _wait(lambda: server.state()["held"].get("mouse"), 10, "a held particle")
                page.mouse.up()
                _wait(lambda: "mouse" not in server.state()["held"], 10, "the release")
                assert server.state()["picked"] == held

                # Pause: the state stops changing.
                running = server.state()
                page.get_by_role("button", name="Pause").click()
                _wait(lambda: server.state()["playing"] is False, 10, "the pause")
                assert running["playing"] is True
                paused = server.state()
                time.sleep(1.0)
                again = server.state()
                assert again["steps"] == paused["steps"] > running["steps"] - 1
                assert again["state_digest"] == paused["state_digest"]
                assert again["time"] == paused["time"]

                page.get_by_role("button", name="Play").click()
                _wait(lambda: server.state()["steps"] > again["steps"], 10, "play again")
                page.close()
            finally:
                browser.close()

        # A closed tab, or a client that sends garbage, does not stop the simulation.
        with socket.create_connection(("127.0.0.1", server.port), timeout=5) as s:
            s.sendall(b"GET / HTTP/1.1\r\nUpgrade: websocket\r\n\r\n\x00\xff garbage")
        n = server.state()["steps"]
        _wait(lambda: server.state()["steps"] > n + 10, 10, "steps after the tab closed")
        final = server.state()
        assert final["finite"] and final["error"] is None and final["clients"] == 0
        assert server.close() == 0, "".join(server.output)
    finally:
        server.close()


def _slider_click(page, label: str, fraction: float) -> None:
    """Click a viser slider's track at ``fraction`` of its width."""
    lab = page.locator("label", has_text=label)
    track = page.locator(f"[id='{lab.get_attribute('for')}']")
    track.scroll_into_view_if_needed()
    box = track.bounding_box()
    page.mouse.click(box["x"] + fraction * box["width"], box["y"] + box["height"] / 2)


def _choose(page, label: str, option: str) -> None:
    """Pick ``option`` in a viser dropdown."""
    lab = page.locator("label", has_text=label)
    field = page.locator(f"[id='{lab.get_attribute('for')}']")
    field.scroll_into_view_if_needed()
    field.click()
    page.get_by_role("option", name=option).click()


@pytest.mark.timeout(240)
def test_material_controls_in_headless_chromium(tmp_path):
    """The Material folder in a real browser on the default scene (materials: the physical
    integrator): the log-scale E slider sets E on every body (k ∝ E), and the clamped
    cantilever sags less when E goes up; α mode switches to plain OP."""
    chromium = _chromium()
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        pytest.fail("playwright (Python) is missing: pip install -e '.[test]'")

    def row(state, name):
        return next(r for r in state["material"]["bodies"] if r["name"] == name)

    def com_z(state, name="cantilever"):
        return next(b for b in state["bodies"] if b["name"] == name)["com"][2]

    def settled(E_range, after: float):
        """A state with E in E_range, at least ``after`` s of simulated time after it came."""
        seen = {}

        def check():
            s = server.state()
            if not E_range[0] < s["params"]["E"] < E_range[1]:
                return None
            seen.setdefault("t", s["time"])
            return s if s["time"] > seen["t"] + after else None

        return check

    server = _Server(tmp_path)
    try:
        _wait(lambda: server.state()["steps"] > 0, 30, "the first steps")
        start = server.state()
        assert start["material"]["stiffness_from"] == "material"
        assert start["material"]["integrator"] == "physical"
        assert row(start, "cantilever")["E"] == 1e6 and row(start, "jelly bear")["E"] == 5e4
        z_rest = com_z(start)
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=chromium, args=CHROMIUM_FLAGS)
            try:
                page = browser.new_page(viewport={"width": 900, "height": 700})
                page.goto(f"http://127.0.0.1:{server.port}", timeout=30_000)
                page.wait_for_selector("canvas", timeout=30_000)
                # Only the panel matters here: no software WebGL drawing to wait behind.
                page.add_style_tag(
                    content=".mantine-Notifications-root,canvas{display:none!important}"
                )
                _wait(lambda: server.state()["clients"] >= 1, 15, "the browser to connect")
                # log10 E on 3..7: 0.25 of the track is 10 kPa, 0.9 is ~4 MPa.
                _slider_click(page, "log₁₀ E (Pa)", 0.25)
                soft = _wait(settled((5e3, 2e4), 1.0), 90, "a low E and 1 s of motion")
                _slider_click(page, "log₁₀ E (Pa)", 0.9)
                stiff = _wait(settled((2e6, 8e6), 1.0), 90, "a high E and 1 s of motion")
                ratio = stiff["params"]["E"] / soft["params"]["E"]
                for name in ("jelly bear", "cantilever"):  # every body takes the E control
                    assert row(soft, name)["E"] == soft["params"]["E"]
                    assert row(stiff, name)["k"] == pytest.approx(ratio * row(soft, name)["k"])
                # Softer material, more sag: 10 kPa lets the 0.58 m cantilever droop (the
                # Euler-Bernoulli estimate, far beyond its range, is metres); 4 MPa holds it
                # within a centimetre or so of its rest height (estimate 1.2 cm at the tip).
                z_soft, z_stiff = com_z(soft), com_z(stiff)
                assert z_soft < z_rest - 0.05, (z_rest, z_soft)
                assert z_stiff > z_soft + 0.04 and z_stiff > z_rest - 0.03, (z_soft, z_stiff)
                assert page.get_by_text("cantilever: E = ").is_visible()

                _choose(page, "Stiffness from", "α/β (plain OP)")
                back = _wait(
                    lambda: (
                        (s := server.state())["material"]["integrator"] == "position-based" and s
                    ),
                    15,
                    "plain OP",
                )
                assert back["material"]["stiffness_from"] == "alpha"
                n = back["steps"]
                _wait(lambda: server.state()["steps"] > n + 10, 20, "steps after the switch")
                final = server.state()
                assert final["playing"] and final["finite"] and final["error"] is None
                page.close()
            finally:
                browser.close()
        assert server.close() == 0, "".join(server.output)
    finally:
        server.close()


COLLIDER_SCENE = """
name = "collider-test"
dt = 0.016666666666666666
[[planes]]
[[bodies]]
name = "gel"
primitive = { kind = "box", size = [0.3, 0.3, 0.3] }
position = [0.0, 0.0, 0.9]
spacing = 0.1
oriented = false
color = [0.9, 0.2, 0.2]
material = { E = 3e4, nu = 0.3, density = 1000 }
[[colliders]]
name = "table"
primitive = { kind = "box", size = [0.9, 0.9, 0.1] }
position = [0.0, 0.0, 0.35]
[[colliders]]
name = "ball"
primitive = { kind = "sphere", radius = 0.15 }
position = [0.6, 0.0, 0.2]
velocity = [0.0, 0.1, 0.0]
"""


@pytest.mark.timeout(180)
def test_colliders_are_drawn_in_headless_chromium(tmp_path):
    """A scene with colliders: they show on the canvas in their colour, the body lands on
    the box collider rather than the ground, and the Colliders checkbox hides them."""
    from opsim.viewer.app import COLLIDER

    chromium = _chromium()
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        pytest.fail("playwright (Python) is missing: pip install -e '.[test]'")
    from PIL import Image

    path = tmp_path / "colliders.toml"
    path.write_text(COLLIDER_SCENE)
    server = _Server(tmp_path, scene=str(path))
    try:
        _wait(lambda: server.state()["steps"] > 0, 30, "the first steps")
        st = server.state()
        assert [c["kind"] for c in st["colliders"]] == ["box", "sphere"]
        assert [c["motion"] for c in st["colliders"]] == ["fixed", "velocity"]
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=chromium, args=CHROMIUM_FLAGS)
            try:
                page = browser.new_page(viewport={"width": 900, "height": 560})
                page.goto(f"http://127.0.0.1:{server.port}", timeout=30_000)
                page.wait_for_selector("canvas", timeout=30_000)
                page.add_style_tag(content=".mantine-Notifications-root{display:none!important}")
                _wait(lambda: server.state()["clients"] >= 1, 15, "the browser to connect")
                panel_x = int(page.get_by_role("button", name="Pause").bounding_box()["x"]) - 30
                shot = tmp_path / "colliders.png"

                def collider_share():
                    page.screenshot(path=str(shot))
                    rgb = np.asarray(Image.open(shot).convert("RGB"))
                    mask = body_mask(rgb, COLLIDER)
                    mask[:, panel_x:] = False
                    return float(mask.mean())

                share = _wait(lambda: (f := collider_share()) > 0.01 and f, 60, "the colliders")
                ARTIFACTS.mkdir(exist_ok=True)
                shutil.copy(shot, ARTIFACTS / "viewer-colliders.png")
                # The gel came to rest on the box (its top at z = 0.4 m), not on the ground.
                low = _wait(
                    lambda: (s := server.state())["time"] > 1.5 and s["bodies"][0]["lowest_z"],
                    60,
                    "1.5 s of simulated time",
                )
                assert 0.4 < low < 0.5, low  # a particle radius (0.05 m) above the top
                box = page.locator("label", has_text="Colliders")
                box.scroll_into_view_if_needed()
                box.click()
                _wait(lambda: collider_share() < 0.1 * share, 20, "the colliders to hide")
                page.close()
            finally:
                browser.close()
        assert server.close() == 0, "".join(server.output)
    finally:
        server.close()
