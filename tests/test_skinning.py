"""Linear blend skinning over oriented particles (Rust kernel, Python binding)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import opsim
from opsim.geometry import primitives, transformed
from opsim.skinning import Skin, skin_weights


@pytest.fixture(scope="module")
def bear_world():
    body = opsim.Body.from_mesh(primitives.bear(0.4, resolution=32), spacing=0.04)
    body = transformed(
        body, Rotation.from_euler("xyz", [10, 20, 30], degrees=True).as_matrix(), (0.3, -0.2, 0.6)
    )
    w = opsim.World(dt=1 / 60, iterations=8)
    w.add_ground()
    other = w.add_body(opsim.Body.box((0.2, 0.2, 0.2), spacing=0.1).translated((2, 0, 1)))
    h = w.add_body(body)
    return w, h, body, other


def test_undeformed_body_gives_the_input_mesh(bear_world):
    w, h, body, _ = bear_world
    mesh = body.mesh
    skin = Skin.bind(mesh, w, handle=h)
    assert skin.start == h.start and skin.count == h.count
    v = skin.deform(w)
    assert np.abs(v - mesh.vertices).max() < 1e-9
    assert np.array_equal(skin.faces, mesh.faces)
    # the body's own rest data give the same
    assert (
        np.abs(
            Skin.bind(mesh, body).deform(body.positions, body.orientations) - mesh.vertices
        ).max()
        < 1e-9
    )


def test_rigid_motion_is_followed_exactly(bear_world):
    w, h, body, _ = bear_world
    mesh = body.mesh
    skin = Skin.bind(mesh, w, handle=h)
    rng = np.random.default_rng(4)
    for _ in range(3):
        T = Rotation.random(random_state=rng)
        t = rng.normal(size=3)
        x = T.apply(body.positions) + t
        q = (T * Rotation.from_quat(body.orientations)).as_quat()
        v = skin.deform(x, q)
        assert np.abs(v - (T.apply(mesh.vertices) + t)).max() < 1e-9


def test_weights_are_a_partition_of_unity_over_four_nearest(bear_world):
    w, h, body, _ = bear_world
    mesh = body.mesh
    ind, wt = skin_weights(mesh.vertices, body.positions, 4)
    assert ind.shape == wt.shape == (len(mesh.vertices), 4)
    assert np.all(wt >= 0) and np.allclose(wt.sum(1), 1.0)
    d = np.linalg.norm(mesh.vertices[:, None] - body.positions[ind], axis=2)
    order = np.argsort(
        np.linalg.norm(mesh.vertices[:, None] - body.positions[None], axis=2), axis=1
    )[:, :4]
    assert np.all(
        np.sort(d, axis=1)[:, 0]
        <= np.linalg.norm(mesh.vertices - body.positions[order[:, 0]], axis=1) + 1e-12
    )
    skin = Skin.bind(mesh, w, handle=h)
    assert np.allclose(skin.weights, wt) and np.array_equal(skin.indices, ind)
    with pytest.raises(ValueError, match="k: must be an integer in 1..4"):
        skin_weights(mesh.vertices, body.positions, 5)


def test_weights_change_continuously_over_the_surface():
    # vertices along a line sweep past lattice particles: weights never jump
    x = opsim.Body.box((0.4, 0.1, 0.1), spacing=0.1).positions
    line = np.column_stack([np.linspace(0.0, 0.4, 4001), np.full(4001, 0.07), np.full(4001, 0.08)])
    ind, wt = skin_weights(line, x, 4)
    dense = np.zeros((len(line), len(x)))
    np.add.at(dense, (np.repeat(np.arange(len(line)), 4), ind.ravel()), wt.ravel())
    assert np.abs(np.diff(dense, axis=0)).max() < 0.01


def test_deformed_mesh_follows_a_simulation_and_stays_finite(bear_world):
    w, h, body, _ = bear_world
    skin = Skin.bind(body.mesh, w, handle=h)
    w2 = opsim.World(dt=1 / 60, iterations=8)
    w2.add_ground()
    h2 = w2.add_body(body)
    skin2 = Skin.bind(body.mesh, w2, handle=h2)
    w2.step(60)
    v = skin2.deform(w2)
    assert np.all(np.isfinite(v))
    # the mesh moved with the body's centre of mass
    com0 = body.positions.mean(0)
    com1 = w2.positions.mean(0)
    assert np.allclose(v.mean(0) - body.mesh.vertices.mean(0), com1 - com0, atol=0.05)
    assert skin.num_vertices == len(v)


def test_bad_input_is_refused(bear_world):
    w, h, body, _ = bear_world
    mesh = body.mesh
    skin = Skin.bind(mesh, w, handle=h)
    with pytest.raises(ValueError, match="positions: expected shape"):
        skin.deform(body.positions[:-1], body.orientations[:-1])
    with pytest.raises(ValueError, match="orientations: required"):
        skin.deform(body.positions)
    with pytest.raises(ValueError, match="vertices: row 0 contains NaN"):
        Skin(np.full((2, 3), np.nan), None, body.positions, body.orientations)
    with pytest.raises(ValueError, match="target: expected"):
        Skin.bind(mesh, "world")
    with pytest.raises(ValueError, match="faces: indices must lie"):
        Skin(mesh.vertices, mesh.faces + len(mesh.vertices), body.positions, body.orientations)
    with pytest.raises(ValueError, match="indices: vertex 0 refers to particle"):
        opsim._opsim.Skin(
            np.zeros((1, 3)),
            np.zeros((1, 3)),
            np.array([[0.0, 0, 0, 1]]),
            np.array([[1, 0, 0, 0]]),
            np.ones((1, 4)),
        )


def test_deform_is_identical_whatever_the_thread_count(bear_world):
    import subprocess
    import sys

    code = (
        "import numpy as np, opsim; from opsim.skinning import Skin;"
        "rng=np.random.default_rng(0); x=rng.random((300,3)); q=rng.normal(size=(300,4));"
        "v=rng.random((20000,3)); s=Skin(v,None,x,q/np.linalg.norm(q,axis=1)[:,None]);"
        "q2=rng.normal(size=(300,4)); out=s.deform(x+0.01*rng.random((300,3)), q2/np.linalg.norm(q2,axis=1)[:,None]);"
        "import hashlib,sys; sys.stdout.write(hashlib.sha256(out.tobytes()).hexdigest())"
    )
    import os

    outs = []
    for n in ("1", "2"):
        env = dict(os.environ, RAYON_NUM_THREADS=n)
        outs.append(
            subprocess.run(
                [sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True
            ).stdout
        )
    assert outs[0] == outs[1] and len(outs[0]) == 64
