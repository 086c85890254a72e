"""Kinematic pins and attachments (``World.pin_motion``, ``set_pin_targets``,
``step(pin_callback=...)``, ``attach_to_collider``, ``attach``) and their scene keys
(``[[bodies.pins]]`` with ``velocity`` / ``keyframes``, ``[[attachments]]``).

References: the prescribed paths themselves (analytic), the colliders' poses, and statics (a
hanging chain: each joint carries the weight below it)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import opsim
from opsim.scene import SceneError

G = 9.81


def beam(integrator="position-based", damping=2.0, **kw):
    w = opsim.World(dt=1 / 60, iterations=20, damping=damping, integrator=integrator, **kw)
    h = w.add_body(opsim.Body.box((0.5, 0.1, 0.1), spacing=0.05, origin=(0.0, 0.0, 1.0)))
    root = np.flatnonzero(w.positions[:, 0] < 0.05)
    return w, h, root


def com(w, idx):
    m = w.masses[idx]
    return (m[:, None] * w.positions[idx]).sum(0) / m.sum()


@pytest.mark.parametrize("integrator", ["position-based", "physical"])
def test_root_at_constant_velocity_carries_the_beam_along(integrator):
    w, h, root = beam(integrator)
    free = np.setdiff1d(np.arange(w.num_particles), root)
    u = np.array([0.3, 0.1, 0.0])
    x0 = w.positions[root]
    w.pin_motion(root, velocity=u)
    w.step(360)  # 6 s: the start's swing has died down
    t = w.time
    np.testing.assert_allclose(w.positions[root], x0 + u * t, atol=1e-12)
    np.testing.assert_allclose(w.velocities[root], np.tile(u, (len(root), 1)), atol=1e-9)
    c0 = com(w, free)
    w.step(120)
    vc = (com(w, free) - c0) / (120 * w.dt)
    np.testing.assert_allclose(vc, u, atol=0.01 * np.linalg.norm(u))


def test_keyframes_are_hit_exactly_and_rotate_about_the_pivot():
    w = opsim.World(dt=1 / 64, iterations=10)
    w.add_body(opsim.Body.box((0.3, 0.1, 0.1), spacing=0.05))
    root = np.flatnonzero(w.positions[:, 0] < 0.05)
    x0 = w.positions[root]
    pivot = np.array([0.0, 0.05, 0.05])
    d1, d2 = np.array([0.1, -0.02, 0.2]), np.array([0.25, 0.0, 0.1])
    turn = Rotation.from_euler("z", 40, degrees=True)
    w.pin_motion(
        root, keyframes=[(0.0, (0, 0, 0)), (0.25, d1), (0.5, d2, turn.as_quat())], pivot=pivot
    )
    w.step(16)
    assert np.array_equal(w.positions[root], x0 + d1)  # bit for bit
    w.step(16)
    want = pivot + d2 + turn.apply(x0 - pivot)
    np.testing.assert_allclose(w.positions[root], want, atol=1e-12)
    w.step(8)  # held at the last keyframe
    np.testing.assert_allclose(w.positions[root], want, atol=1e-12)
    assert np.abs(w.velocities[root]).max() < 1e-9


def test_pin_callback_drives_a_pin_round_a_circle_with_consistent_velocity():
    w = opsim.World(dt=0.01, iterations=10, gravity=(0, 0, 0))
    body = opsim.Body.box((0.2, 0.2, 0.2), spacing=0.05)
    body.pinned[0] = True
    w.add_body(body)
    p0 = w.positions[0].copy()
    r, om = 0.1, 2.0

    def path(t):
        return p0 + r * np.array([np.cos(om * t) - 1.0, np.sin(om * t), 0.0])

    seen = []

    def f(world, t):
        seen.append(t)
        return [0], path(t)[None]

    prev = w.positions[0].copy()
    for _ in range(50):
        w.step(1, pin_callback=f)
        np.testing.assert_allclose(w.positions[0], path(w.time), atol=1e-14)
        np.testing.assert_allclose(w.velocities[0], (w.positions[0] - prev) / w.dt, atol=1e-9)
        prev = w.positions[0].copy()
    assert np.allclose(seen, 0.01 * np.arange(1, 51))
    w.step(5)  # no callback: it stays where it was put
    np.testing.assert_allclose(w.positions[0], prev, atol=0)


def test_a_block_attached_to_a_moving_collider_follows_it():
    w = opsim.World(dt=1 / 60, iterations=20, damping=1.0)
    w.add_body(opsim.Body.box((0.15, 0.15, 0.2), spacing=0.05, origin=(-0.075, -0.075, 0.5)))
    c = w.add_collider(
        {"kind": "box", "size": (0.2, 0.2, 0.04)},
        position=(0.0, 0.0, 0.74),
        keyframes=[
            (0.0, (0, 0, 0.74)),
            (1.0, (0.3, 0.0, 0.9), Rotation.from_euler("y", 30, degrees=True).as_quat()),
        ],
    )
    top = np.flatnonzero(w.positions[:, 2] > 0.65)
    pos, quat = w.collider_pose(c)
    local = Rotation.from_quat(quat).inv().apply(w.positions[top] - pos)
    w.attach_to_collider(top, c)
    assert w.pin_motions[0]["kind"] == "collider"
    w.step(90)
    pos, quat = w.collider_pose(c)
    np.testing.assert_allclose(
        w.positions[top], pos + Rotation.from_quat(quat).apply(local), atol=1e-12
    )
    # The free part hangs below the attached layer (it came along, did not stay behind).
    free = np.setdiff1d(np.arange(w.num_particles), top)
    assert np.linalg.norm(com(w, free)[:2] - w.positions[top].mean(0)[:2]) < 0.1
    # Released with the colliders: they stay pinned where they are.
    w.clear_colliders()
    assert w.pin_motions == []
    x = w.positions[top]
    w.step(5)
    np.testing.assert_array_equal(w.positions[top], x)


@pytest.mark.parametrize("integrator", ["position-based", "physical"])
def test_an_attached_chain_hangs_with_each_joint_carrying_the_weight_below(integrator):
    c = 2e-4  # m/N
    w = opsim.World(dt=1 / 60, iterations=30, damping=3.0, integrator=integrator)
    hs = []
    for k, z in enumerate((1.0, 0.8, 0.6)):
        b = opsim.Body.box(
            (0.15, 0.15, 0.15), spacing=0.05, origin=(0, 0, z), density=1000.0 * (1 + k)
        )
        if k == 0:
            b.pinned[:] = b.positions[:, 2] > z + 0.1
        hs.append(w.add_body(b))
    x = w.positions
    joints = []
    for upper, lower in zip(hs, hs[1:]):
        xu, xl = x[upper.slice], x[lower.slice]
        a = upper.start + np.flatnonzero(xu[:, 2] < xu[:, 2].min() + 1e-9)
        b = [
            lower.start + int(np.argmin(np.linalg.norm(xl - (x[i] - (0, 0, 0.1)), axis=1)))
            for i in a
        ]
        first = w.attach(a, b, compliance=c)
        joints.append(slice(first, first + len(a)))
    w.step(600)
    t = w.attachment_tensions()
    at = w.attachments
    x = w.positions
    mass = [float(w.masses[h.slice].sum()) for h in hs]
    for j, below in ((0, mass[1] + mass[2]), (1, mass[2])):
        d = x[at["a"][joints[j]]] - x[at["b"][joints[j]]]
        n = np.linalg.norm(d, axis=1)
        from_stretch = ((n - at["rest"][joints[j]]) / c * d[:, 2] / n).sum()
        from_lambda = (t[joints[j]] * d[:, 2] / n).sum()
        np.testing.assert_allclose(from_lambda, below * G, rtol=1e-5)
        np.testing.assert_allclose(from_stretch, below * G, rtol=1e-5)


def test_pins_and_attachments_are_bit_identical_for_1_and_2_threads():
    def run(threads):
        w, h, root = beam(threads=threads)
        w.add_body(opsim.Body.box((0.1, 0.1, 0.1), spacing=0.05, origin=(0.45, 0.0, 0.85)))
        tip = np.flatnonzero((w.positions[:, 0] > 0.45) & (w.positions[:, 2] < 1.03))[:2]
        w.attach(tip, [h.count, h.count + 1], compliance=1e-4)
        w.pin_motion(root, velocity=(0.1, 0, 0), angular_velocity=(0, 0, 1.0))
        w.step(60, pin_callback=lambda world, t: None)
        return w.positions

    assert np.array_equal(run(1), run(2))


def test_bad_input_is_a_value_error_naming_the_argument_and_changes_nothing():
    w, h, root = beam()
    x, pinned = w.positions, w.pinned
    cases = [
        (lambda: w.pin_motion([0, 10_000], velocity=(1, 0, 0)), "particles"),
        (lambda: w.pin_motion([-1], velocity=(1, 0, 0)), "particles"),
        (lambda: w.pin_motion([], velocity=(1, 0, 0)), "particles"),
        (lambda: w.pin_motion([0, 0], velocity=(1, 0, 0)), "particles"),
        (lambda: w.pin_motion(root, velocity=(np.nan, 0, 0)), "velocity"),
        (lambda: w.pin_motion(root, keyframes=[(1.0, (0, 0, 0)), (0.5, (0, 0, 0))]), "keyframes"),
        (lambda: w.pin_motion(root, velocity=(1, 0, 0), keyframes=[(0, (0, 0, 0))]), "keyframes"),
        (lambda: w.pin_motion(root, velocity=(1, 0, 0), pivot=(0, 0)), "pivot"),
        (lambda: w.pin_motion(np.ones(3, bool)), "particles"),
        (lambda: w.attach_to_collider(root, 0), "collider"),
        (lambda: w.set_pin_targets([5], [[0, 0, 0]]), "indices"),
        (lambda: w.set_pin_targets(root, [[0, 0, 0]]), "positions"),
        (lambda: w.attach([0, 1], [2], compliance=0), "b"),
        (lambda: w.attach([0], [0]), "b"),
        (lambda: w.attach([0], [1], compliance=-1), "compliance"),
        (lambda: w.attach([0], [1], compliance=1e300), "compliance"),
        (lambda: w.set_pin_targets(root[:1], [[1e300, 0, 0]]), "positions"),
        (lambda: w.step(1, pin_callback=lambda world, t: 3), "pin_callback"),
        (lambda: w.step(1, pin_callback=5), "pin_callback"),
    ]
    for call, name in cases:
        with pytest.raises(ValueError, match=f"^{name}"):
            call()
    np.testing.assert_array_equal(w.positions, x)
    np.testing.assert_array_equal(w.pinned, pinned)
    assert w.pin_motions == [] and len(w.attachments["a"]) == 0 and w.time == 0.0
    # A particle follows one motion at a time.
    w.pin_motion(root, velocity=(1, 0, 0))
    with pytest.raises(ValueError, match="already follows"):
        w.pin_motion(root[:1], velocity=(0, 1, 0))


# --- scenes ---------------------------------------------------------------------------------
SCENE = """
name = "kinematic"
dt = 0.015625
duration = 0.5
iterations = 10

[[colliders]]
name = "hook"
primitive = { kind = "box", size = [0.2, 0.2, 0.04] }
position = [1.0, 0.0, 1.02]
velocity = [0.0, 0.0, 0.2]

[[bodies]]
name = "beam"
primitive = { kind = "box", size = [0.4, 0.1, 0.1] }
position = [0.0, 0.0, 1.0]
spacing = 0.05
skin = false

[[bodies.pins]]
min = [-0.2, -1.0, -1.0]
max = [-0.15, 1.0, 2.0]
keyframes = [[0.0, 0.0, 0.0, 0.0], [0.25, 0.0, 0.0, 0.1], [0.5, 0.0, 0.0, 0.1, 0.0, 0.0, 90.0]]

[[bodies]]
name = "weight"
primitive = { kind = "box", size = [0.1, 0.1, 0.1] }
position = [0.0, 0.0, 0.9]
spacing = 0.05
skin = false

[[bodies]]
name = "hanger"
primitive = { kind = "box", size = [0.1, 0.1, 0.1] }
position = [1.0, 0.0, 0.95]
spacing = 0.05
skin = false

[[attachments]]
body = "weight"
to = "beam"
min = [-1.0, -1.0, 0.92]
max = [1.0, 1.0, 1.0]
compliance = 1e-4

[[attachments]]
body = "hanger"
to = "hook"
min = [0.9, -1.0, 0.97]
max = [1.1, 1.0, 1.1]
"""


def test_scene_pins_with_keyframes_and_attachments_build_run_and_round_trip(tmp_path):
    sc = opsim.Scene.from_toml(SCENE)
    assert opsim.Scene.load(sc.save(tmp_path / "k.toml")) == sc
    built = sc.build()
    w, (beam_h, weight_h, hanger_h) = built.world, built.handles
    kinds = sorted(m["kind"] for m in w.pin_motions)
    assert kinds == ["collider", "keyframes"]
    root = beam_h.start + np.flatnonzero(w.pinned[beam_h.slice])
    x0 = w.positions[root]
    at = w.attachments
    # The weight's top layer (4 particles) hangs from the beam's particles just above it.
    assert len(at["a"]) == 4
    assert np.all((at["a"] >= weight_h.start) & (at["a"] < weight_h.start + weight_h.count))
    assert np.all((at["b"] >= beam_h.start) & (at["b"] < beam_h.start + beam_h.count))
    hang = hanger_h.start + np.flatnonzero(w.pinned[hanger_h.slice])
    y0 = w.positions[hang]
    w.step(16)  # t = 0.25: the second keyframe, a lift of 0.1
    assert np.array_equal(w.positions[root], x0 + (0.0, 0.0, 0.1))
    np.testing.assert_allclose(w.positions[hang], y0 + (0, 0, 0.2 * 0.25), atol=1e-12)


@pytest.mark.parametrize(
    ("edit", "key"),
    [
        (lambda d: d["bodies"][0]["pins"][0].update(keyframes=[[0.0, 1.0]]), "keyframes[0]"),
        (
            lambda d: d["bodies"][0]["pins"][0].update(keyframes=[[1.0, 0, 0, 0], [0.5, 0, 0, 0]]),
            "keyframes[1]",
        ),
        (lambda d: d["bodies"][0]["pins"][0].update(velocity=[1.0, 0.0, 0.0]), "keyframes"),
        (lambda d: d["bodies"][0]["pins"][0].update(pivot="x"), "pivot"),
        (lambda d: d["attachments"][0].update(to="nobody"), "attachments[0].to"),
        (lambda d: d["attachments"][0].update(body="nobody"), "attachments[0].body"),
        (lambda d: d["attachments"][0].update(compliance=-1.0), "attachments[0].compliance"),
        (lambda d: d["attachments"][0].update(spring=1.0), "attachments[0].spring"),
        (lambda d: d["attachments"][0].pop("min"), "attachments[0].min"),
    ],
)
def test_bad_pin_motion_and_attachment_keys_are_named(edit, key):
    import tomllib

    d = tomllib.loads(SCENE)
    edit(d)
    with pytest.raises(SceneError, match=key.replace("[", r"\[").replace("]", r"\]")):
        opsim.Scene.from_dict(d, source="k.toml")


def test_an_attachment_region_that_selects_nothing_is_named_at_build():
    sc = opsim.Scene.from_toml(SCENE, source="k.toml")
    sc.attachments[0].min = (5.0, 5.0, 5.0)
    sc.attachments[0].max = (6.0, 6.0, 6.0)
    with pytest.raises(SceneError, match=r"attachments\[0\]: the box region selects no"):
        sc.build()
