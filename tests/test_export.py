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


def _reader(g):
    """Accessor index → numpy array (float32, uint8/16/32), decoded by hand from the blob."""
    blob = g.binary_blob()
    comp = {5126: np.float32, 5125: np.uint32, 5123: np.uint16, 5121: np.uint8}
    ncomp = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}

    def read(i):
        a = g.accessors[i]
        v = g.bufferViews[a.bufferView]
        n = ncomp[a.type]
        off = (v.byteOffset or 0) + (a.byteOffset or 0)
        return np.frombuffer(blob, comp[a.componentType], a.count * n, off).reshape(a.count, n)

    return read


def test_glb_morph_mode_loads_back_with_the_right_vertex_and_frame_counts(ran):
    d, sc, built, rec = ran
    path = export.write_glb(d / "anim.glb", built, rec, mode="morph")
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
    read = _reader(g)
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


def _quat_matrices(q):
    """(n, 4) unit quaternions (x, y, z, w) → (n, 3, 3), written out (no scipy)."""
    x, y, z, w = (q[:, k].astype(float) for k in range(4))
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        1,
    )


def test_glb_skin_is_valid_and_its_joints_reproduce_opsims_skinning(ran):
    """The default glTF is a skin: decode it with pygltflib, check its structure, apply its
    joint animation by linear blend skinning written here, and compare every frame with the
    vertices opsim's own skinning (skinning.Skin.deform) computed."""
    d, sc, built, rec = ran
    path = export.write_glb(d / "skin.glb", built, rec)
    g = pygltflib.GLTF2().load(str(path))
    read = _reader(g)
    nf = len(rec["times"])
    assert [m.name for m in g.meshes] == ["ball", "bar"] and len(g.skins) == 2
    assert g.extras["modes"] == {"ball": "skin", "bar": "skin"}
    assert g.extras["skin_weight_truncation"] == 0.0  # opsim's skins have k <= 4 influences
    anim = g.animations[0]
    # joint node → (translation (F, 3), rotation (F, 4)) from the animation channels
    tracks = {}
    for ch in anim.channels:
        smp = anim.samplers[ch.sampler]
        t = read(smp.input).ravel()
        assert len(t) == nf and np.all(np.diff(t) > 0)  # sampler input strictly increasing
        assert g.accessors[smp.input].min == [0.0] and smp.interpolation == "LINEAR"
        assert np.allclose(t, rec["times"] - rec["times"][0], atol=1e-6)
        out = read(smp.output)
        assert len(out) == nf
        tracks.setdefault(ch.target.node, {})[ch.target.path] = out
    scene_nodes = set(g.scenes[0].nodes)
    for k, (mesh, skin, sk) in enumerate(zip(g.meshes, built.skins, g.skins)):
        node = next(n for n in g.nodes if n.mesh == k)
        assert node.skin == k and g.nodes.index(node) in scene_nodes
        assert node.matrix is None and node.translation is None  # skinned mesh: no transform
        prim = mesh.primitives[0]
        a = prim.attributes
        V = skin.num_vertices
        for acc in (a.POSITION, a.NORMAL, a.JOINTS_0, a.WEIGHTS_0):
            assert g.accessors[acc].count == V
        assert g.accessors[prim.indices].count == 3 * len(skin.faces)
        rest = read(a.POSITION).astype(float)
        joints = read(a.JOINTS_0).astype(int)
        weights = read(a.WEIGHTS_0).astype(float)
        J = len(sk.joints)
        assert joints.min() >= 0 and joints.max() < J
        assert np.abs(weights.sum(1) - 1).max() < 2e-7 and weights.min() >= 0
        assert np.all(joints[weights == 0] == 0)
        # a joint per particle that influences the mesh, and nothing else
        used = np.unique(np.asarray(skin.indices)[np.asarray(skin.weights) > 0])
        assert J == len(used) <= skin.count
        root = g.nodes[sk.skeleton]
        assert root.children == sk.joints and g.nodes.index(root) in scene_nodes
        ibm = read(sk.inverseBindMatrices).astype(float).reshape(J, 4, 4).transpose(0, 2, 1)
        assert np.allclose(ibm[:, 3], [0, 0, 0, 1])
        # the rest mesh is opsim's, y-up
        assert np.abs(rest - export.z_up_to_y_up(skin.rest_vertices)).max() < 1e-6
        Tr = np.stack([tracks[j]["translation"] for j in sk.joints], 1).astype(float)  # (F,J,3)
        Ro = np.stack([tracks[j]["rotation"] for j in sk.joints], 1).astype(float)  # (F,J,4)
        assert np.abs(np.linalg.norm(Ro, axis=2) - 1).max() < 1e-6
        # the node's own pose is frame 0
        assert np.allclose([g.nodes[j].translation for j in sk.joints], Tr[0], atol=1e-6)
        ref = rec["vertices"][k]
        scale = float(np.ptp(ref.reshape(-1, 3), axis=0).max())
        for f in range(nf):
            G = np.zeros((J, 4, 4))
            G[:, :3, :3] = _quat_matrices(Ro[f])
            G[:, :3, 3] = Tr[f]
            G[:, 3, 3] = 1
            S = G @ ibm  # joint matrix × inverse bind matrix
            vh = np.concatenate([rest, np.ones((V, 1))], 1)
            per = np.einsum("jab,vb->vja", S[:, :3], vh)  # (V, J, 3): every joint's transform
            v = np.einsum("vk,vka->va", weights, per[np.arange(V)[:, None], joints])
            want = export.z_up_to_y_up(ref[f])
            assert np.abs(v - want).max() / scale < 1e-5, f


def test_skin_influences_keeps_the_four_largest_and_renormalises():
    ind = np.array([[5, 7, 9, 11, 13, 15], [2, 3, 4, 5, 6, 7]])
    w = np.array([[0.05, 0.4, 0.1, 0.3, 0.15, 0.0], [0.0, 0.5, 0.5, 0.0, 0.0, 0.0]])
    joints, weights, used, trunc = export.skin_influences(ind, w)
    assert trunc == pytest.approx(0.05)  # the first vertex loses its smallest weight, 0.05
    assert np.allclose(weights.sum(1), 1) and weights.dtype == np.float32
    assert sorted(used[joints[0][weights[0] > 0]]) == [7, 9, 11, 13]
    assert np.allclose(sorted(weights[0]), np.array([0.1, 0.15, 0.3, 0.4]) / 0.95)
    assert sorted(used[joints[1][weights[1] > 0]]) == [3, 4]
    assert np.all(joints[weights == 0] == 0)
    # fewer influences than slots: exact, nothing truncated
    j2, w2, u2, t2 = export.skin_influences(ind[:, :3], w[:, :3])
    assert t2 == 0.0 and j2.shape == (2, 4) and np.all(w2[:, 3] == 0)


def test_skin_glb_is_much_smaller_than_morph_targets(ran, tmp_path):
    d, sc, built, rec = ran
    skin = export.write_glb(tmp_path / "s.glb", built, rec, mode="skin")
    morph = export.write_glb(tmp_path / "m.glb", built, rec, mode="morph")
    # 11 frames of small meshes: the morph file holds 11 copies of every mesh, the skin one
    assert morph.stat().st_size > 2 * skin.stat().st_size
    with pytest.raises(ValueError, match="mode: expected one of skin, morph"):
        export.write_glb(tmp_path / "x.glb", built, rec, mode="bones")


def test_axis_round_trip_gltf_out_and_in_is_the_identity(ran, tmp_path):
    """opsim writes glTF y-up and reads glTF as y-up: the exported rest mesh read back by
    load_mesh (and Body.from_mesh) is the input mesh, in place, not lying on its side."""
    from opsim.geometry import load_mesh

    d, sc, built, rec = ran
    path = export.write_glb(tmp_path / "r.glb", built, rec)
    rest = np.asarray(built.skins[0].rest_vertices)  # the ball at z = 0.4, y = 0.3
    back = load_mesh(path)  # both meshes, z-up again
    from scipy.spatial import cKDTree

    dist, _ = cKDTree(np.asarray(back.vertices)).query(rest)
    assert dist.max() < 1e-6
    assert np.allclose(export.y_up_to_z_up(export.z_up_to_y_up(rest)), rest)
    # a y-up OBJ is read with up = "y"; the same file read as z-up lies on its side
    obj = tmp_path / "yup.obj"
    ball = trimesh.Trimesh(export.z_up_to_y_up(rest), built.skins[0].faces, process=False)
    ball.export(obj)
    bounds = np.array([rest.min(0), rest.max(0)])
    assert np.allclose(load_mesh(obj, up="y").bounds, bounds, atol=1e-9)
    assert not np.allclose(load_mesh(obj).bounds, bounds, atol=1e-3)
    with pytest.raises(ValueError, match="up: expected one of z, y"):
        load_mesh(obj, up="x")


def test_mesh_sequences_obj_and_ply_load_back(ran, tmp_path):
    d, sc, built, rec = ran
    nv = [s.num_vertices for s in built.skins]
    objs = export.write_mesh_sequence(tmp_path / "obj", built, rec, "obj")
    assert [p.name for p in objs[:2]] == ["frame_0000.obj", "frame_0001.obj"]
    assert len(objs) == len(rec["times"])
    m = trimesh.load(objs[7], process=False)
    want = np.concatenate([rec["vertices"][k][7] for k in range(2)])
    assert len(m.vertices) == sum(nv) and len(m.faces) == sum(len(s.faces) for s in built.skins)
    assert np.abs(np.asarray(m.vertices) - want).max() < 1e-5  # z-up, metres, in body order
    # one named object per body
    names = [ln.split()[1] for ln in objs[7].read_text().splitlines() if ln.startswith("o ")]
    assert names == ["ball", "bar"]
    plys = export.write_mesh_sequence(tmp_path / "ply", built, rec, "ply")
    m = trimesh.load(plys[-1])
    assert len(m.vertices) == sum(nv)
    assert (
        np.abs(
            np.sort(m.vertices, 0)
            - np.sort(np.concatenate([rec["vertices"][k][-1] for k in range(2)]), 0)
        ).max()
        < 1e-5
    )
    with pytest.raises(ValueError, match="expected one of obj, ply"):
        export.write_mesh_sequence(tmp_path / "x", built, rec, "stl")


def test_usd_has_time_sampled_points(ran, tmp_path):
    pxr = pytest.importorskip(
        "pxr", reason="usd-core is an optional extra (pip install opsim[usd])"
    )
    from pxr import Usd, UsdGeom

    d, sc, built, rec = ran
    path = export.write_usd(tmp_path / "a.usdc", built, rec)
    stage = Usd.Stage.Open(str(path))
    assert UsdGeom.GetStageUpAxis(stage) == "Z" and stage.GetTimeCodesPerSecond() == 25
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/opsim/bar"))
    pts = mesh.GetPointsAttr()
    assert len(pts.GetTimeSamples()) == len(rec["times"])
    assert np.abs(np.array(pts.Get(5)) - rec["vertices"][1][5]).max() < 1e-6
    assert len(mesh.GetFaceVertexIndicesAttr().Get()) == 3 * len(built.skins[1].faces)
    assert pxr is not None


def test_json_is_strict_non_finite_numbers_become_null(tmp_path):
    import json

    p = export.write_json(
        tmp_path / "x.json",
        {"a": float("nan"), "b": [1.0, float("inf")], "c": np.float64(2.5), "d": np.int64(3)},
    )
    text = p.read_text()
    assert json.loads(text) == {"a": None, "b": [1.0, None], "c": 2.5, "d": 3}
    assert "NaN" not in text and "Infinity" not in text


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
