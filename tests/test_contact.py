"""Contact (issue 13): bodies against bodies and themselves, and colliders (meshes and
primitives, fixed or scripted), through the Python API."""

from __future__ import annotations

import math
import re
from dataclasses import replace

import numpy as np
import pytest
import trimesh

import opsim

G = 9.81


def box(size=0.2, spacing=0.05, contact=True, **kw) -> opsim.Body:
    b = opsim.Body.box((size, size, size), spacing=spacing, density=500, **kw)
    return replace(b, contact=contact)


def gap_ratio(w: opsim.World, a, b) -> float:
    """Smallest |x_i − x_j| / (r_i + r_j) between the particles of bodies a and b."""
    x, r = w.positions, w.radii[:, 0]
    d = np.linalg.norm(x[a.slice][:, None, :] - x[b.slice][None, :, :], axis=2)
    return float((d / (r[a.slice][:, None] + r[b.slice][None, :])).min())


# --- settings and bad input ------------------------------------------------------------------
def test_contact_is_on_by_default_and_settings_round_trip():
    w = opsim.World()
    assert w.contact is True
    w2 = opsim.World(contact=False, contact_friction=(0.8, 0.6), contact_restitution=0.3)
    s = w2.settings()
    assert s["contact"] is False and s["contact_friction"] == (0.8, 0.6)
    assert opsim.World(**s).settings() == s
    w2.contact = True
    assert w2.contact is True


@pytest.mark.parametrize(
    "kwargs, name",
    [
        ({"contact": "yes"}, "contact"),
        ({"contact_friction": -1}, "contact_friction"),
        ({"contact_friction": (0.2, 0.5)}, "contact_friction"),
        ({"contact_friction": (0.1, 0.2, 0.3)}, "contact_friction"),
        ({"contact_restitution": 2}, "contact_restitution"),
        ({"contact_passes": 0}, "contact_passes"),
        ({"contact_relaxation": 2.0}, "contact_relaxation"),
    ],
)
def test_bad_contact_settings_name_the_argument(kwargs, name):
    with pytest.raises(ValueError, match=f"^{name}"):
        opsim.World(**kwargs)
    w = opsim.World()
    before = w.settings()
    key = next(iter(kwargs))
    arg = {
        "contact": "enabled",
        "contact_friction": "friction",
        "contact_restitution": "restitution",
        "contact_passes": "passes",
        "contact_relaxation": "relaxation",
    }[key]
    with pytest.raises(ValueError, match=f"^{name}"):
        w.set_contact(**{arg: kwargs[key]})
    assert w.settings() == before


@pytest.mark.parametrize(
    "shape, kw, name",
    [
        ("box", {}, "shape"),
        ({"kind": "cone"}, {}, "shape.kind"),
        ({"kind": "box"}, {}, "shape.size"),
        ({"kind": "box", "size": (1, -1, 1)}, {}, "shape.size"),
        ({"kind": "sphere", "radius": 0}, {}, "shape.radius"),
        ({"kind": "sphere", "radius": 1, "height": 2}, {}, "shape"),
        ({"kind": "capsule", "radius": 1}, {}, "shape.length"),
        ({"kind": "sphere", "radius": 1}, {"scale": (1, 2, 1)}, "scale"),
        ({"kind": "plane", "size": (1, 0)}, {}, "shape.size"),
        ({"kind": "sphere", "radius": 1}, {"position": (0, np.nan, 0)}, "position"),
        ({"kind": "sphere", "radius": 1}, {"rotation": (0, 0, 0, 0)}, "rotation"),
        ({"kind": "sphere", "radius": 1}, {"rotation": np.diag([1, 1, -1])}, "rotation"),
        ({"kind": "sphere", "radius": 1}, {"friction": -0.1}, "friction"),
        ({"kind": "sphere", "radius": 1}, {"velocity": (1, 2)}, "velocity"),
        (
            {"kind": "sphere", "radius": 1},
            {"keyframes": [(1, (0, 0, 0)), (1, (1, 0, 0))]},
            "keyframes",
        ),
        ({"kind": "sphere", "radius": 1}, {"keyframes": [(0, (0, 0))]}, "keyframes[0].position"),
        (
            {"kind": "sphere", "radius": 1},
            {"keyframes": [(0, (0, 0, 0))], "velocity": (1, 0, 0)},
            "keyframes",
        ),
    ],
)
def test_bad_colliders_name_the_argument_and_change_nothing(shape, kw, name):
    w = opsim.World()
    w.add_collider({"kind": "plane"})
    with pytest.raises(ValueError, match="^" + re.escape(name)):
        w.add_collider(shape, **kw)
    assert len(w.colliders) == 1


def test_bad_meshes_are_refused():
    w = opsim.World()
    m = trimesh.creation.box((1, 1, 1))
    bad = trimesh.Trimesh(m.vertices, np.array([[0, 1, 99]]), process=False)
    with pytest.raises(ValueError, match="^mesh"):
        w.add_collider(bad)
    flat = trimesh.Trimesh(np.zeros((3, 3)), np.array([[0, 1, 2]]), process=False)
    with pytest.raises(ValueError, match="^mesh"):
        w.add_collider(flat)
    assert w.colliders == []


def test_body_contact_flag_is_checked():
    with pytest.raises(ValueError, match="^contact"):
        box(contact="no")
    w = opsim.World()
    h = w.add_body(box())
    with pytest.raises(ValueError, match="^on"):
        w.set_body_contact(h, 1)
    with pytest.raises(ValueError, match="^body"):
        w.set_body_contact(3, False)
    assert w.body_contact == [True]


# --- physics ---------------------------------------------------------------------------------
def drop_pair(lower_contact=True, offset=0.005, **world):
    w = opsim.World(dt=1 / 60, **world)
    w.add_ground()
    a = w.add_body(box(contact=lower_contact))
    b = w.add_body(box().translated((offset, offset / 2, 0.5)))
    return w, a, b


def test_two_bodies_dropped_on_each_other_stay_apart():
    w, a, b = drop_pair()
    worst, touched = np.inf, False
    for _ in range(180):
        w.step(1)
        touched |= w.contact_stats()["active_pairs"] > 0
        if touched:
            worst = min(worst, gap_ratio(w, a, b))
    assert touched and worst >= 0.9, worst
    assert w.positions[b.slice][:, 2].mean() > 0.25  # still on top
    # The lower body's flag off, or the world's: they pass through each other.
    for w, a, b in (drop_pair(lower_contact=False), drop_pair(contact=False)):
        w.step(180)
        assert gap_ratio(w, a, b) < 0.5


def test_frictionless_collision_conserves_linear_momentum():
    w = opsim.World(dt=1 / 60, gravity=(0, 0, 0), contact_friction=0.0)
    a = w.add_body(box())
    b = w.add_body(box(spacing=0.04, oriented=True).translated((0.05, 0.02, 0.35)))
    v = w.velocities
    v[b.slice] = (0.1, -0.2, -1.5)
    w.velocities = v
    p0 = w.linear_momentum()
    scale = float((w.masses[:, None] * np.abs(w.velocities)).sum())
    hit = False
    for _ in range(60):
        w.step(1)
        hit |= w.contact_stats()["active_pairs"] > 0
    assert hit
    assert np.linalg.norm(w.linear_momentum() - p0) < 1e-11 * scale
    assert w.velocities[a.slice][:, 2].mean() < -0.2  # momentum went into the struck box


def test_results_are_bit_identical_on_1_and_2_threads():
    def run(threads):
        w, a, b = drop_pair(offset=0.02, threads=threads, contact_restitution=0.2)
        w.add_collider({"kind": "sphere", "radius": 0.1}, position=(0.35, 0.1, 0.0))
        w.add_body(box(0.1, 0.025, oriented=True).translated((0.3, 0.05, 0.3)))
        touches = 0
        for _ in range(120):
            w.step(1)
            touches += w.contact_stats()["collider_contacts"]
        assert touches > 0
        return w.positions, w.velocities

    p1, v1 = run(1)
    p2, v2 = run(2)
    assert np.array_equal(p1, p2) and np.array_equal(v1, v2)


def ramp_run(mu, steps=120):
    """A 3×3×3 rigid box on a 30° ramp made of a trimesh box (a 4 m × 2 m × 5 cm slab)."""
    theta = math.radians(30)
    w = opsim.World(dt=1 / 60)
    rot = trimesh.transformations.rotation_matrix(theta, (0, 1, 0))[:3, :3]
    slab = trimesh.creation.box((4.0, 2.0, 0.05))
    w.add_collider(slab, rotation=rot, position=rot @ (0, 0, -0.025), friction=mu)
    b = opsim.Body.box((0.12, 0.12, 0.12), spacing=0.04, density=500)
    x = b.positions - b.positions.mean(0) + (0, 0, 0.06)
    b = opsim.Body.from_points(x @ rot.T, group_radius=0.07, radii=0.02, masses=b.masses)
    w.add_body(b)
    down, normal = rot @ (1, 0, 0), rot @ (0, 0, 1)
    bottom = w.positions @ normal < 0.03  # the layer on the ramp
    s = []
    for _ in range(steps):
        w.step(1)
        s.append(float(w.positions[bottom].mean(0) @ down))
    return np.array(s) - s[0]


def test_a_body_on_a_30_degree_mesh_ramp():
    theta = math.radians(30)
    s = ramp_run(0.8)
    assert abs(s[-1] - s[30]) < 2e-4, "μ > tan 30° must hold the box"
    for mu in (0.1, 0.3):
        s = ramp_run(mu, 60)
        t = np.arange(1, 61) / 60
        a = 2 * np.polyfit(t[24:], s[24:], 2)[0]
        want = G * (math.sin(theta) - mu * math.cos(theta))
        assert abs(a - want) < 0.05 * want, (mu, a, want)


def test_a_fast_particle_does_not_pass_a_1cm_mesh_plate():
    sheet = trimesh.Trimesh(
        [[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], [[0, 1, 2], [0, 2, 3]], process=False
    )
    for plate in (trimesh.creation.box((1, 1, 0.01)), sheet):
        w = opsim.World(dt=1 / 30)
        w.add_collider(plate, position=(0, 0, 0))
        p = opsim.Body.from_points(
            np.array([[0.0, 0.0, 0.4]]), groups=[[0]], radii=0.005, masses=[1.0]
        )
        w.add_body(p)
        w.velocities = np.array([[0.5, 0.0, -10.0]])
        low = np.inf
        for _ in range(20):
            w.step(1)
            low = min(low, w.positions[0, 2])
        top = 0.005 if plate.is_watertight else 0.0
        assert low > top, low


def test_kinematic_colliders_follow_their_script():
    w = opsim.World(dt=1 / 60)
    i = w.add_collider(
        {"kind": "box", "size": (2, 2, 0.1)},
        position=(0, 0, -0.05),
        velocity=(0.5, 0, 0),
        friction=1.0,
    )
    j = w.add_collider(
        {"kind": "capsule", "radius": 0.05, "length": 0.5},
        keyframes=[(0.0, (5, 0, 0)), (2.0, (5, 2, 0), (0, 0, math.sin(0.5), math.cos(0.5)))],
    )
    w.add_body(
        opsim.Body.from_points(np.array([[0.0, 0, 0.02]]), groups=[[0]], radii=0.02, masses=[1.0])
    )
    w.step(60)
    assert abs(w.velocities[0, 0] - 0.5) < 1e-6  # carried by the platform
    p, _ = w.collider_pose(i)
    assert np.allclose(p, (0.5, 0, -0.05))
    p, q = w.collider_pose(j, 1.0)
    assert np.allclose(p, (5, 1, 0)) and np.isclose(q[2], math.sin(0.25))
    assert [c["motion"] for c in w.colliders] == ["velocity", "keyframes"]


def test_a_stack_of_three_soft_boxes_rests():
    # 4×4×4 boxes, 20 shape-matching rounds (at 10 the soft middle box lets the stack tip over
    # after about 6 s; with 5×5×5 boxes it tips at 20 too: docs/engine.md, Contact).
    w = opsim.World(dt=1 / 60, iterations=20)
    w.add_ground()
    H = 0.2
    hs = [w.add_body(box(H).translated((0, 0, k * (H + 0.001) + 0.001))) for k in range(3)]
    w.step(120)  # settle
    top = lambda: w.positions[hs[-1].slice][:, 2].max()  # noqa: E731
    z0 = top()
    assert z0 > 2.5 * H
    w.step(600)
    assert z0 - top() < 0.01 * H
    assert np.allclose(w.positions[hs[-1].slice][:, :2].mean(0), (0.1, 0.1), atol=1e-3)


# --- scenes ----------------------------------------------------------------------------------
SCENE = """
name = "contact"
duration = 0.5
contact = {{ friction = [0.6, 0.5], passes = 2 }}

[[planes]]

[[colliders]]
name = "bowl"
mesh = "{mesh}"
scale = 2.0
position = [0.0, 0.0, 0.3]
friction = 0.3

[[colliders]]
primitive = {{ kind = "box", size = [0.4, 0.4, 0.02] }}
rotation = [0.0, 10.0, 0.0]
position = [1.0, 0.0, 0.2]

[[colliders]]
primitive = {{ kind = "capsule", radius = 0.05, length = 0.3 }}
keyframes = [{{ time = 0.0, position = [2.0, 0.0, 0.1] }}, {{ time = 1.0, position = [2.0, 1.0, 0.1], rotation = [0.0, 0.0, 90.0] }}]

[[bodies]]
primitive = {{ kind = "box", size = [0.1, 0.1, 0.1] }}
position = [0.0, 0.0, 0.9]
spacing = 0.025
"""


def test_scene_colliders_load_build_and_round_trip(tmp_path):
    from opsim.scene import Scene

    trimesh.creation.icosphere(2, radius=0.2).export(tmp_path / "bowl.obj")  # closed: solid
    sc = Scene.from_toml(SCENE.format(mesh="bowl.obj"), base_dir=tmp_path)
    assert [c.name for c in sc.colliders] == ["bowl", "collider", "collider"]
    assert sc.contact == {"friction": (0.6, 0.5), "passes": 2}
    built = sc.build()
    w = built.world
    cs = w.colliders
    assert [c["kind"] for c in cs] == ["mesh", "box", "capsule"] and cs[0]["solid"]
    assert cs[2]["motion"] == "keyframes"
    assert w.settings()["contact_friction"] == (0.6, 0.5)
    p, _ = w.collider_pose(2, 0.5)
    assert np.allclose(p, (2.0, 0.5, 0.1))
    w.step(30)
    # the body landed on the sphere of radius 0.4 (scaled) centred at z = 0.3
    assert w.positions[:, 2].min() > 0.3 + 0.4 - 0.02
    again = Scene.from_toml(sc.to_toml(base_dir=tmp_path), base_dir=tmp_path)
    assert again == sc


@pytest.mark.parametrize(
    "text, key",
    [
        ('[[colliders]]\nprimitive = { kind = "cone" }', "colliders[0].primitive.kind"),
        ('[[colliders]]\nprimitive = { kind = "sphere" }', "colliders[0].primitive.radius"),
        (
            '[[colliders]]\nprimitive = { kind = "box", size = [1, 1] }',
            "colliders[0].primitive.size",
        ),
        ('[[colliders]]\nprimitive = { kind = "plane" }\nfriction = -1', "colliders[0].friction"),
        ('[[colliders]]\nprimitive = { kind = "plane" }\ncolour = 1', "colliders[0].colour"),
        ("[[colliders]]\nposition = [0, 0, 0]", "colliders[0]"),
        (
            '[[colliders]]\nprimitive = { kind = "plane" }\nkeyframes = [{ time = 1.0 }, { time = 0.5 }]',
            "colliders[0].keyframes[1].time",
        ),
        ("contact = { passes = 0 }", "contact.passes"),
        ("contact = { friction = [0.1, 0.5] }", "contact.friction"),
    ],
)
def test_bad_scene_colliders_name_the_key(text, key):
    from opsim.scene import Scene, SceneError

    body = '\n[[bodies]]\nprimitive = { kind = "box", size = [0.1, 0.1, 0.1] }\n'
    with pytest.raises(SceneError, match=re.escape(key)):
        Scene.from_toml(text + body)


def test_contact_stats_count_partial_rebuilds_within_their_bound():
    # A partial rebuild refreshes only the particles that moved, at most a quarter of them
    # (broad::refresh_pairs); the counters are totals since the world was made.
    w, a, b = drop_pair()
    n = len(w.positions)
    before = w.contact_stats()
    w.step(120)
    s = w.contact_stats()
    for k in ("rebuilds", "partial_rebuilds", "refreshed", "final_passes"):
        assert s[k] >= before[k], k
    assert s["rebuilds"] > before["rebuilds"]  # the falling body leaves its skin
    assert s["partial_rebuilds"] <= s["rebuilds"]
    assert s["refreshed"] <= s["partial_rebuilds"] * (n // 4)
    assert (s["refreshed"] == 0) == (s["partial_rebuilds"] == 0)
