"""Scene units: a scene written in millimetres (units = "mm") is the same simulation as the one
written in metres; a body far too large for its spacing names the likely unit mistake."""

from __future__ import annotations

import numpy as np
import pytest

from opsim import Scene
from opsim.cli import main as cli
from opsim.geometry import primitives

METRES = """
name = "units"
{units}
dt = 0.01
duration = 0.3
iterations = 8
[[planes]]
offset = {ground}
[[bodies]]
name = "ring"
mesh = "{mesh}"
position = [{x}, 0.0, {z}]
velocity = [{v}, 0.0, 0.0]
angular_velocity = [0.0, 0.0, 2.0]
spacing = {h}
density = 900.0
alpha = 0.5
[[bodies]]
name = "bar"
primitive = {{ kind = "box", size = [{bl}, {bw}, {bw}] }}
position = [0.0, {y}, {z}]
spacing = {h}
group_radius = {gr}
[[bodies.pins]]
region = "box"
min = [{pmin}, -1e4, -1e4]
max = [{pmax}, 1e4, 1e4]
[[bodies.pins]]
region = "sphere"
center = [{sx}, {y}, {z}]
radius = {sr}
[output]
fps = 20.0
"""


def _scene(tmp_path, factor: float, units: str | None, name: str):
    """The same scene with every length × ``factor`` (the mesh file too), ``units`` set."""
    f = factor
    mesh = tmp_path / f"ring_{name}.stl"
    primitives.torus(0.2 * f, 0.07 * f).export(mesh)
    text = METRES.format(
        units=f'units = "{units}"' if units else "",
        ground=-0.05 * f,
        mesh=mesh.name,
        x=0.1 * f,
        z=0.5 * f,
        y=0.6 * f,
        v=0.4 * f,
        h=0.05 * f,
        bl=0.6 * f,
        bw=0.1 * f,
        gr=0.12 * f,
        pmin=-0.31 * f,
        pmax=-0.2 * f,
        sx=0.3 * f,
        sr=0.06 * f,
    )
    p = tmp_path / f"{name}.toml"
    p.write_text(text)
    return p


def test_a_millimetre_scene_is_the_metre_scene(tmp_path):
    m = Scene.load(_scene(tmp_path, 1.0, None, "m"))
    mm = Scene.load(_scene(tmp_path, 1000.0, "mm", "mm"))
    assert mm.units == "mm" and m.units == "m"
    bm, bmm = m.build(), mm.build()
    wm, wmm = bm.world, bmm.world
    assert wm.num_particles == wmm.num_particles > 100
    assert np.allclose(wmm.masses, wm.masses, rtol=1e-12)  # kg: density is kg/m³ in both
    assert wmm.pinned.sum() == wm.pinned.sum() > 0
    assert np.allclose(wmm.positions, wm.positions, rtol=0, atol=1e-12)  # metres inside
    assert np.allclose(wmm.velocities, wm.velocities, rtol=0, atol=1e-12)
    rm, rmm = bm.simulate(), bmm.simulate()
    assert np.abs(rmm["positions"] - rm["positions"]).max() < 1e-9
    # the skinned mesh too, to the float32 rounding of the STL files' coordinates
    assert np.abs(rmm["vertices"][0] - rm["vertices"][0]).max() < 1e-7
    # the ring touched the plane at z = -0.05 m in both
    assert rm["positions"][..., 2].min() < 0.1


def test_units_in_run_and_on_the_command_line(tmp_path, capsys):
    import json

    # the mm file without a units key, told on the command line
    p = _scene(tmp_path, 1000.0, None, "bare")
    ref = Scene.load(_scene(tmp_path, 1.0, None, "ref")).run(
        tmp_path / "ref", progress=False, preview=False
    )
    assert cli(["run", str(p), "--out", str(tmp_path / "cli"), "--units", "mm", "-q"]) == 0
    capsys.readouterr()
    got = json.loads((tmp_path / "cli" / "summary.json").read_text())
    for a, b in zip(got["bodies"], ref["bodies"]):
        assert a["mass_kg"] == pytest.approx(b["mass_kg"], rel=1e-9)
        assert a["spacing_m"] == pytest.approx(0.05)
        assert a["center_of_mass_end_m"] == pytest.approx(b["center_of_mass_end_m"], abs=1e-6)
    assert got["units"] == "m"  # what is written out is in metres


def test_per_body_units_override_the_scene(tmp_path):
    # a scene in metres with one body given in centimetres
    primitives.sphere(10.0).export(tmp_path / "ball_cm.stl")  # radius 10 cm
    (tmp_path / "s.toml").write_text(
        '[[bodies]]\nmesh = "ball_cm.stl"\nunits = "cm"\nspacing = 4.0\nposition = [0, 0, 50]\n'
        "[[bodies]]\nname = 'b'\nprimitive = { kind = 'sphere', radius = 0.1 }\nspacing = 0.04\n"
    )
    w = Scene.load(tmp_path / "s.toml").build().world
    n = w.num_particles // 2
    assert w.num_particles == 2 * n  # same sphere, same spacing in metres
    x = w.positions
    # centre of mass (cut cells' particles are not symmetric one by one, their masses are)
    assert np.average(x[:n, 2], weights=w.masses[:n]) == pytest.approx(0.5, abs=1e-6)
    assert np.ptp(x[:n], axis=0).max() == pytest.approx(np.ptp(x[n:], axis=0).max(), abs=1e-9)


def test_an_oversized_mesh_names_the_likely_unit_mistake(tmp_path, capsys, monkeypatch):
    primitives.sphere(600.0).export(tmp_path / "part.stl")  # 1200 across: millimetres, surely
    (tmp_path / "s.toml").write_text('[[bodies]]\nmesh = "part.stl"\n')
    monkeypatch.chdir(tmp_path)
    assert cli(["run", "s.toml", "--out", "o", "-q"]) == 2
    err = capsys.readouterr().err.strip()
    assert "increase the spacing" in err
    assert "the mesh is 1200 units across" in err
    assert "if it is in millimetres, set units = 'mm'" in err
    assert len(err.splitlines()) == 1 and not (tmp_path / "o").exists()
    # with the units it asks for, the same file runs
    (tmp_path / "s.toml").write_text('units = "mm"\n[[bodies]]\nmesh = "part.stl"\nspacing = 100\n')
    built = Scene.load("s.toml").build()
    assert built.bodies[0].mass == pytest.approx(1000 * 4 / 3 * np.pi * 0.6**3, rel=0.1)


def test_units_axes_and_output_keys_round_trip(tmp_path):
    primitives.sphere(100.0).export(tmp_path / "b.stl")
    text = (
        'units = "mm"\n[[bodies]]\nmesh = "b.stl"\nup = "y"\nunits = "cm"\nspacing = 4.0\n'
        '[output]\ngltf_mode = "morph"\nmesh_sequence = "obj"\nusd = true\npreview_frames = 12\n'
    )
    (tmp_path / "s.toml").write_text(text)
    a = Scene.load(tmp_path / "s.toml")
    assert (a.units, a.bodies[0].units, a.bodies[0].up) == ("mm", "cm", "y")
    assert (a.output.gltf_mode, a.output.mesh_sequence, a.output.preview_frames) == (
        "morph",
        "obj",
        12,
    )
    b = Scene.load(a.save(tmp_path / "copy.toml"))
    assert a == b
    # up = "y": the file's +y is opsim's +z
    primitives.box([1.0, 3.0, 2.0]).export(tmp_path / "box.stl")
    (tmp_path / "box.toml").write_text('[[bodies]]\nmesh = "box.stl"\nup = "y"\nspacing = 0.5\n')
    x = Scene.load(tmp_path / "box.toml").build().world.positions
    ext = np.ptp(x, axis=0) + 0.5
    assert np.allclose(ext, [1.0, 2.0, 3.0])  # y (3) became z, z (2) became y
