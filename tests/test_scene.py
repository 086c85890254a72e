"""Scenes: the TOML format, its errors, built-in scenes, Scene.run and `opsim run`."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
import trimesh

import opsim
from opsim import Scene
from opsim.cli import main as cli
from opsim.geometry import primitives
from opsim.scene import builtin_names, load_builtin

FULL = """
name = "full"
description = "every kind of key"
dt = 0.01
duration = 0.3
iterations = 7
gravity = [0.0, 0.0, -9.0]
damping = 0.25
solver = "gauss-seidel"

[[planes]]

[[planes]]
normal = [-1.0, 0.0, 1.0]
offset = -2.0
friction = 0.1

[[bodies]]
name = "from a file"
mesh = "meshes/ring.stl"
scale = [1.0, 1.0, 0.5]
rotation = [0.0, 90.0, 0.0]
position = [0.0, 0.0, 0.6]
velocity = [0.1, 0.0, 0.0]
angular_velocity = [0.0, 0.0, 1.0]
spacing = 0.05
density = 800
group_radius = 0.08
neighbors = "radius"
alpha = 0.4
mode = "linear"
beta = 0.5
plasticity = { yield = 0.05, creep = 0.5, max = 0.3 }
skin_k = 3
color = [0.1, 0.2, 0.3]

[[bodies]]
name = "primitive"
primitive = { kind = "box", size = [0.6, 0.1, 0.1] }
position = [1.0, 0.0, 0.5]
spacing = 0.05
neighbors = "knn"
k = 12
oriented = false
sampling = "lattice"
skin = false

[[bodies.pins]]
region = "box"
min = [0.6, -1.0, 0.0]
max = [0.8, 1.0, 1.0]

[[bodies.pins]]
region = "plane"
point = [1.25, 0.0, 0.0]
normal = [1.0, 0.0, 0.0]

[[bodies.pins]]
region = "sphere"
center = [1.0, 0.0, 0.5]
radius = 0.05

[output]
fps = 20.0
gif = false
ply = true
strip_frames = 3
size = [200, 150]
elevation = 25.0
azimuth = -40.0
"""


@pytest.fixture
def full_scene(tmp_path):
    (tmp_path / "meshes").mkdir()
    primitives.torus(0.2, 0.07).export(tmp_path / "meshes" / "ring.stl")
    p = tmp_path / "full.toml"
    p.write_text(FULL)
    return p


def write(tmp_path, text, name="scene.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


# --- format ----------------------------------------------------------------------------------
def test_full_scene_round_trips(full_scene, tmp_path):
    a = Scene.load(full_scene)
    assert a.bodies[0].mesh == str((tmp_path / "meshes" / "ring.stl").resolve())
    assert a.bodies[1].pins[2].radius == 0.05 and a.solver == "gauss-seidel"
    out = a.save(tmp_path / "copy.toml")
    b = Scene.load(out)
    assert a == b
    # saved elsewhere, the mesh path is rewritten relative to the new file and still resolves
    (tmp_path / "sub").mkdir()
    c = Scene.load(a.save(tmp_path / "sub" / "moved.toml"))
    assert c == a
    assert "../meshes/ring.stl" in (tmp_path / "sub" / "moved.toml").read_text()


@pytest.mark.parametrize("name", builtin_names())
def test_builtin_scenes_round_trip(name, tmp_path):
    a = load_builtin(name)
    b = Scene.load(a.save(tmp_path / f"{name}.toml"))
    assert a == b
    assert Scene.load(name) == a


def test_builtin_names_start_with_the_default():
    names = builtin_names()
    assert names[0] == "default" and len(names) >= 4
    d = load_builtin("default")
    assert any(b.pins for b in d.bodies) and any(not b.pins and b.oriented for b in d.bodies)


@pytest.mark.parametrize(
    "body, message",
    [
        ('spacing = "abc"', "scene.toml: bodies[0].spacing: expected a number, got 'abc'"),
        ("spacin = 0.1", "scene.toml: bodies[0].spacin: unknown key; expected one of"),
        ("alpha = 1.5", "scene.toml: bodies[0].alpha: must lie in [0.0, 1.0], got 1.5"),
        ("position = [1, 2]", "scene.toml: bodies[0].position: expected 3 numbers, got [1, 2]"),
        ('position = [1, "x", 2]', "scene.toml: bodies[0].position[1]: expected a number, got 'x'"),
        ("oriented = 1", "scene.toml: bodies[0].oriented: expected true or false, got 1"),
        (
            'mode = "cubic"',
            "scene.toml: bodies[0].mode: unknown value 'cubic'; expected one of rigid, linear, quadratic",
        ),
        ("k = 2.5", "scene.toml: bodies[0].k: expected an integer, got 2.5"),
        ("skin_k = 7", "scene.toml: bodies[0].skin_k: must be in 1..4, got 7"),
        ("plasticity = { yeld = 0.1 }", "scene.toml: bodies[0].plasticity.yeld: unknown key"),
        (
            'pins = [{ region = "box", min = [0, 0, 0] }]',
            "scene.toml: bodies[0].pins[0].max: missing",
        ),
        (
            'pins = [{ region = "cone" }]',
            "scene.toml: bodies[0].pins[0].region: unknown value 'cone'",
        ),
        (
            'pins = [{ region = "sphere", center = [0, 0, 0], radius = 1, min = [0, 0, 0] }]',
            "scene.toml: bodies[0].pins[0].min: unknown key",
        ),
    ],
)
def test_wrong_keys_and_types_name_the_file_and_key_path(tmp_path, monkeypatch, body, message):
    monkeypatch.chdir(tmp_path)
    write(tmp_path, f'[[bodies]]\nprimitive = "sphere"\n{body}\n')
    with pytest.raises(ValueError) as e:
        Scene.load("scene.toml")
    assert str(e.value).startswith(message), str(e.value)


@pytest.mark.parametrize(
    "text, message",
    [
        ("dt = 0", "scene.toml: dt: must be > 0, got 0"),
        ("iterations = 0", "scene.toml: iterations: must be >= 1, got 0"),
        ('gravity = "down"', "scene.toml: gravity: expected 3 numbers, got 'down'"),
        ("colour = 1", "scene.toml: colour: unknown key"),
        ("[output]\nfpss = 3", "scene.toml: output.fpss: unknown key"),
        ("[output]\nsize = [10, 10]", "scene.toml: output.size: expected two integers in 64..4096"),
        ("[[planes]]\nnormal = [0, 0, 0]", "scene.toml: planes[0].normal: must not be zero"),
        ("planes = 3", "scene.toml: planes: expected an array of tables"),
        (
            "[[bodies]]\nname = 'x'",
            "scene.toml: bodies[0]: give exactly one of mesh (a file) or primitive",
        ),
        (
            "[[bodies]]\nprimitive = 'cube'",
            "scene.toml: bodies[0].primitive.kind: unknown value 'cube'",
        ),
        (
            "[[bodies]]\nprimitive = { kind = 'sphere', size = 2 }",
            "scene.toml: bodies[0].primitive.size: unknown key",
        ),
        (
            "[[bodies]]\nprimitive = { kind = 'sphere', radius = -2 }",
            "scene.toml: bodies[0].primitive.radius: must be > 0",
        ),
        (
            "[[bodies]]\nprimitive = 'sphere'\n[[bodies]]\nprimitive = 'box'",
            "scene.toml: bodies[1].name: duplicate body name 'body'",
        ),
        ("dt = ", "scene.toml: invalid TOML"),
    ],
)
def test_scene_level_errors(tmp_path, monkeypatch, text, message):
    monkeypatch.chdir(tmp_path)
    write(tmp_path, text + "\n")
    with pytest.raises(ValueError) as e:
        Scene.load("scene.toml")
    assert str(e.value).startswith(message), str(e.value)


def test_missing_scene_and_mesh_files(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(FileNotFoundError, match="nope.toml: scene file not found"):
        Scene.load("nope.toml")
    with pytest.raises(FileNotFoundError, match="built-in scenes: default"):
        Scene.load("no-such-scene")
    write(tmp_path, '[[bodies]]\nmesh = "missing.obj"\n')
    sc = Scene.load("scene.toml")
    with pytest.raises(
        FileNotFoundError,
        match=r"scene.toml: bodies\[0\]\.mesh: .*missing\.obj: mesh file not found",
    ):
        sc.build()


def test_mesh_problems_in_a_scene_name_the_body_and_offer_repair(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    m = primitives.sphere(0.2, subdivisions=2)
    trimesh.Trimesh(m.vertices, m.faces[1:], process=False).export(tmp_path / "open.obj")
    write(
        tmp_path,
        '[[bodies]]\nmesh = "open.obj"\nspacing = 0.05\nposition = [0, 0, 0.5]\n[[planes]]\n',
    )
    sc = Scene.load("scene.toml")
    with pytest.raises(
        ValueError,
        match=r"scene.toml: bodies\[0\]\.mesh: .*open\.obj: mesh is not watertight .*--repair",
    ):
        sc.build()
    assert sc.build(repair=True).world.num_particles > 0
    write(tmp_path, '[[bodies]]\nprimitive = "torus"\nspacing = 5\n', "big.toml")
    with pytest.raises(
        ValueError, match=r"big.toml: bodies\[0\] \(body\): .*spacing 5 gives no particle"
    ):
        Scene.load("big.toml").build()
    write(
        tmp_path,
        '[[bodies]]\nprimitive = "sphere"\nspacing = 0.1\npins = [{ region = "sphere", center = [5, 5, 5], radius = 0.1 }]\n',
        "pin.toml",
    )
    with pytest.raises(
        ValueError, match=r"pin.toml: bodies\[0\]\.pins\[0\]: the sphere region selects no particle"
    ):
        Scene.load("pin.toml").build()


# --- building and running --------------------------------------------------------------------
def test_build_gives_world_handles_and_skins(full_scene):
    sc = Scene.load(full_scene)
    built = sc.build()
    assert isinstance(built.world, opsim.World)
    assert len(built.handles) == len(built.skins) == 2
    assert built.skins[1] is None and built.skins[0].faces.shape[1] == 3
    assert built.dt == sc.dt and built.duration == sc.duration
    h0, h1 = built.handles
    assert built.world.pinned[h1.slice].sum() > 0 and not built.world.pinned[h0.slice].any()
    # initial motion: translation plus spin about the centre of mass
    v = built.world.velocities[h0.slice]
    assert np.allclose(v.mean(0), [0.1, 0, 0], atol=0.02)
    assert np.allclose(built.world.angular_velocities[h0.slice], [0, 0, 1])
    assert np.allclose(built.world.velocities[h1.slice], 0)
    verts = built.skins[0].deform(built.world)
    assert verts.shape == (built.skins[0].num_vertices, 3)
    # the scaled (z × 0.5) and rotated (90° about y) ring: its z extent is the ring's diameter
    ext = verts.max(0) - verts.min(0)
    assert ext[2] == pytest.approx(0.54, abs=0.01) and ext[0] == pytest.approx(0.07, abs=0.01)


@pytest.mark.parametrize("name", builtin_names())
def test_each_builtin_scene_runs_finite_and_above_the_ground(name):
    sc = load_builtin(name)
    built = sc.build()
    rec = built.simulate(min(sc.duration, 0.8))
    assert rec["finite"]
    X = rec["positions"]
    assert len(rec["times"]) == round(min(sc.duration, 0.8) * sc.output.fps) + 1
    assert X[..., 2].min() > 0  # every particle centre above the ground z = 0
    from opsim.export import summary

    s = summary(built, rec, 0.8)
    for b, h in zip(s["bodies"], built.handles):
        assert b["lowest_point_m"] >= -1e-6  # particle ellipsoids do not pass the ground
        if "lowest_mesh_vertex_m" in b:
            assert b["lowest_mesh_vertex_m"] > -0.5 * h.body.spacing


def test_run_writes_every_output_and_a_summary(full_scene, tmp_path):
    out = tmp_path / "out"
    s = Scene.load(full_scene).run(out, progress=False)
    names = sorted(os.listdir(out))
    assert names == sorted(
        ["animation.glb", "frames", "particles.npz", "preview.png", "summary.json"]
    )
    assert len(os.listdir(out / "frames")) == s["frames"] == 7  # 0.3 s at 20 fps, plus frame 0
    j = json.loads((out / "summary.json").read_text())
    for key in ("frames", "particles", "groups", "wall_time_s", "finite", "lowest_point"):
        assert key in j
    assert j["finite"] is True and j["particles"] == sum(b["particles"] for b in j["bodies"])
    assert set(j["wall_time_s"]) == {"build", "simulate", "export", "preview", "total"}
    assert j["lowest_point"]["z"] >= -1e-6
    assert set(j["files"]) == {str(p.relative_to(out)) for p in out.rglob("*") if p.is_file()}
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".opsim-run-")]


def test_a_failed_run_writes_nothing(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    write(tmp_path, '[[bodies]]\nmesh = "gone.obj"\n')
    with pytest.raises(FileNotFoundError):
        Scene.load("scene.toml").run(tmp_path / "out", progress=False)
    assert not (tmp_path / "out").exists()
    (tmp_path / "kept").mkdir()
    (tmp_path / "kept" / "old.txt").write_text("x")
    with pytest.raises(FileNotFoundError):
        Scene.load("scene.toml").run(tmp_path / "kept", progress=False)
    assert os.listdir(tmp_path / "kept") == ["old.txt"]
    assert [p.name for p in tmp_path.iterdir()] != [] and not [
        p for p in tmp_path.iterdir() if p.name.startswith(".opsim")
    ]


def test_cli_run_prints_what_it_wrote(tmp_path, capsys):
    out = tmp_path / "demo"
    rc = cli(["run", "--out", str(out), "--duration", "0.2", "--no-preview", "--quiet"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "scene 'default'" in text and "finite: yes" in text
    for f in ("animation.glb", "particles.npz", "summary.json"):
        assert f"{out / f}" in text and (out / f).is_file()
    assert not (out / "preview.png").exists()
    assert json.loads((out / "summary.json").read_text())["duration_s"] == pytest.approx(0.2)


def test_cli_run_errors(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    write(tmp_path, '[[bodies]]\nprimitive = "sphere"\nspacing = "abc"\n')
    assert cli(["run", "scene.toml", "--out", "o", "-q"]) == 2
    err = capsys.readouterr().err
    assert err == "opsim: error: scene.toml: bodies[0].spacing: expected a number, got 'abc'\n"
    assert cli(["run", "nothing-here", "--out", "o", "-q"]) == 2
    assert "opsim: error: nothing-here: scene file not found" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()
    assert cli(["run", "--list"]) == 0
    assert "default" in capsys.readouterr().out
