"""Exported files load back: animated glTF, particle states, per-frame PLY, previews."""

from __future__ import annotations

import numpy as np
import pygltflib
import pytest
import trimesh
from PIL import Image

from opsim import Scene, export

SCENE = """
name = "two"
dt = 0.02
duration = 0.4
[[planes]]
[[bodies]]
name = "ball"
primitive = { kind = "sphere", radius = 0.15 }
position = [0.0, 0.3, 0.4]
spacing = 0.06
alpha = 0.5
[[bodies]]
name = "bar"
primitive = { kind = "box", size = [0.5, 0.1, 0.1] }
position = [0.0, -0.3, 0.6]
spacing = 0.05
pins = [{ region = "plane", point = [-0.2, 0, 0], normal = [-1, 0, 0] }]
[output]
fps = 25.0
size = [160, 120]
strip_frames = 4
gif_fps = 10.0
"""


@pytest.fixture(scope="module")
def ran(tmp_path_factory):
    d = tmp_path_factory.mktemp("export")
    p = d / "two.toml"
    p.write_text(SCENE)
    sc = Scene.load(p)
    built = sc.build()
    rec = built.simulate()
    return d, sc, built, rec


def test_glb_loads_back_with_the_right_vertex_and_frame_counts(ran):
    d, sc, built, rec = ran
    path = export.write_glb(d / "anim.glb", built, rec)
    nf = len(rec["times"])
    assert nf == 11  # 0.4 s at 25 fps, plus frame 0
    g = pygltflib.GLTF2().load(str(path))
    assert [m.name for m in g.meshes] == ["ball", "bar"]
    for mesh, skin in zip(g.meshes, built.skins):
        prim = mesh.primitives[0]
        assert g.accessors[prim.attributes.POSITION].count == skin.num_vertices
        assert g.accessors[prim.indices].count == 3 * len(skin.faces)
        assert len(prim.targets) == nf
        assert len(mesh.weights) == nf
    anim = g.animations[0]
    assert len(anim.channels) == 2 and all(c.target.path == "weights" for c in anim.channels)
    s = anim.samplers[0]
    assert g.accessors[s.input].count == nf and g.accessors[s.output].count == nf * nf
    # decode frame 5 of the bar and compare with the skinned vertices (converted to y-up)
    blob = g.binary_blob()

    def read(acc_index):
        a = g.accessors[acc_index]
        v = g.bufferViews[a.bufferView]
        n = {"SCALAR": 1, "VEC3": 3}[a.type]
        return np.frombuffer(
            blob, np.float32, a.count * n, v.byteOffset + (a.byteOffset or 0)
        ).reshape(a.count, n)

    prim = g.meshes[1].primitives[0]
    base = read(prim.attributes.POSITION)
    delta = read(prim.targets[5]["POSITION"])
    want = export.z_up_to_y_up(rec["vertices"][1][5])
    assert np.abs(base + delta - want).max() < 1e-5
    times = read(s.input).ravel()
    assert np.allclose(times, rec["times"] - rec["times"][0], atol=1e-6)
    # trimesh reads the same meshes
    tm = trimesh.load(path)
    assert sorted(len(gm.vertices) for gm in tm.geometry.values()) == sorted(
        s.num_vertices for s in built.skins
    )
    # y-up: the bodies stand above y = 0 in the file
    assert tm.bounds[0][1] > -1e-3


def test_npz_holds_the_particle_states(ran):
    d, sc, built, rec = ran
    path = export.write_npz(d / "p.npz", built, rec)
    z = np.load(path)
    nf, n = len(rec["times"]), built.world.num_particles
    assert z["positions"].shape == (nf, n, 3) and z["orientations"].shape == (nf, n, 4)
    assert z["velocities"].shape == (nf, n, 3) and z["times"].shape == (nf,)
    assert list(z["body_names"]) == ["ball", "bar"]
    assert z["body_count"].sum() == n and z["pinned"].sum() > 0
    assert np.allclose(z["positions"][-1], rec["positions"][-1], atol=1e-6)


def test_ply_frames_and_previews(ran):
    d, sc, built, rec = ran
    files = export.write_ply_frames(d / "frames", built, rec)
    assert len(files) == len(rec["times"])
    m = trimesh.load(files[-1])
    assert len(m.vertices) == sum(s.num_vertices for s in built.skins)
    out = export.write_previews(d, built, rec)
    names = sorted(p.name for p in out)
    assert names == ["preview.gif", "preview.png"]
    png = Image.open(d / "preview.png")
    assert png.size == (4 * 160, 120 + 32)
    arr = np.asarray(png.convert("RGB")).astype(float)
    assert arr.std() > 10  # a picture, not a blank
    gif = Image.open(d / "preview.gif")
    assert gif.n_frames == 5  # 0.4 s at 10 fps, plus frame 0


def test_z_up_to_y_up():
    v = np.array([[1.0, 2.0, 3.0]])
    assert np.array_equal(export.z_up_to_y_up(v), [[1.0, 3.0, -2.0]])
