"""Rayleigh damping as a material property (``opsim.Material(damping_ratio=ζ)``,
``World(rayleigh=(a0, a1))``, the scene key ``material = {..., damping_ratio = ζ}``): the
decay of a calibrated body's first mode against exp(−2πζ/√(1−ζ²)), the frequency the
material sets it at against the frequency the run shows, and bad input.
(``crates/opsim-core/tests/physical_damping.rs`` has the modal, rigid-motion and static
checks on spring bodies.)"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

import opsim
from opsim.scene import Scene, SceneError

H = 0.01


def bar(mat, *, dt=1 / 240, rounds=20, pinned=True):
    w = opsim.World(
        integrator="physical",
        scheme="midpoint",
        acceleration="anderson",
        dt=dt,
        iterations=rounds,
        gravity=(0.0, 0.0, 0.0),
        threads=1,
    )
    b = mat.body_box(counts=(10, 3, 3), spacing=H)
    if pinned:
        b = b.pin(lambda p: p[:, 0] < H)
    return w, w.add_body(b)


def tip_signal(w, steps, g=1.0):
    """Gravity switched on at rest: the tip layer's mean sag after every step."""
    x0 = w.positions
    tip = x0[:, 0] > x0[:, 0].max() - 0.25 * H
    w.gravity = (0.0, 0.0, -g)
    out = []
    for _ in range(steps):
        w.step(1)
        out.append(float(x0[tip, 2].mean() - w.positions[tip, 2].mean()))
    return np.array(out)


def peaks(s, dt):
    """(time, value) of the largest sample between successive up-crossings of zero."""
    up = np.where((s[:-1] < 0) & (s[1:] >= 0))[0] + 1
    out = []
    for a, b in zip(up[:-1], up[1:]):
        i = a + int(np.argmax(s[a:b]))
        y0, y1, y2 = s[i - 1], s[i], s[i + 1]
        d = 0.5 * (y0 - y2) / (y0 - 2 * y1 + y2)
        out.append(((i + d) * dt, y1 - 0.25 * (y0 - y2) * d))
    return np.array(out)


def test_a_damped_material_decays_at_its_damping_ratio():
    """Foam (E = 1e5, ν = 0.2, with volume and surface terms), midpoint at ω₁Δt ≈ 0.13:
    the damping ratio measured from the decay is the ζ the material was given (within 5 %),
    and the frequency ζ was set at (Rayleigh quotient of the static deflection) is the
    frequency the run shows (within 2 %)."""
    zeta = 0.04
    mat = opsim.Material(1e5, 0.2, 1000.0, damping_ratio=zeta)
    w, h = bar(mat)
    info = mat.terms(w, h).info["damping"]
    a0, a1 = w.rayleigh
    assert a0 == 0.0 and a1 == pytest.approx(2 * zeta / (2 * math.pi * info["f1_hz"]), rel=1e-12)
    static = opsim.World(**w.settings())
    hs = static.add_body(mat.body_box(counts=(10, 3, 3), spacing=H).pin(lambda p: p[:, 0] < H))
    x0 = static.positions
    static.gravity = (0.0, 0.0, -1.0)
    static.solve_static(tol=1e-10)
    tip = x0[:, 0] > x0[:, 0].max() - 0.25 * H
    sag = float(x0[tip, 2].mean() - static.positions[tip, 2].mean())
    assert hs.count == h.count
    dt = w.dt
    s = tip_signal(w, 600) - sag
    pk = peaks(s, dt)[1:]  # the first cycle carries the higher modes the start excites
    assert len(pk) >= 4
    n = len(pk) - 1
    f = n / (pk[-1, 0] - pk[0, 0])
    ratio = (pk[-1, 1] / pk[0, 1]) ** (1 / n)
    d = -math.log(ratio)
    z_meas = d / math.sqrt(4 * math.pi**2 + d * d)
    # the run's ζ is a₁ω/2 at its own ω: compare both the frequency and the ratio
    assert f / math.sqrt(1 - z_meas**2) == pytest.approx(info["f1_hz"], rel=0.02)
    assert z_meas == pytest.approx(zeta, rel=0.05)


def test_no_damping_keeps_the_trajectory_and_damping_settles_to_the_same_sag():
    """damping_ratio=None is the undamped world bit for bit (ζ = 0 too); a damped run
    settles to the static sag of the same body."""
    plain, _ = bar(opsim.Material(1e5, 0.2, 1000.0), rounds=10)
    zero, _ = bar(opsim.Material(1e5, 0.2, 1000.0, damping_ratio=0.0), rounds=10)
    assert zero.rayleigh == (0.0, 0.0)
    assert np.array_equal(tip_signal(plain, 20), tip_signal(zero, 20))
    w, _ = bar(opsim.Material(1e5, 0.2, 1000.0, damping_ratio=0.5), rounds=10, dt=1 / 60)
    s = tip_signal(w, 240)
    ref, _ = bar(opsim.Material(1e5, 0.2, 1000.0), rounds=10, dt=1 / 60)
    x0 = ref.positions
    ref.gravity = (0.0, 0.0, -1.0)
    ref.solve_static(tol=1e-10)
    tip = x0[:, 0] > x0[:, 0].max() - 0.25 * H
    sag = float(x0[tip, 2].mean() - ref.positions[tip, 2].mean())
    assert s[-1] == pytest.approx(sag, rel=1e-5)


def test_a_frequency_given_with_the_ratio_and_a_free_body():
    zeta, f = 0.03, 7.0
    w, _ = bar(opsim.Material(1e5, 0.2, 1000.0, damping_ratio=(zeta, f)), pinned=False)
    assert w.rayleigh == (0.0, pytest.approx(2 * zeta / (2 * math.pi * f), rel=1e-12))
    # A free body's ζ is set at the frequency of the body held at its base.
    mat = opsim.Material(1e5, 0.2, 1000.0, damping_ratio=zeta)
    w, h = bar(mat, pinned=False)
    assert not np.any(w.pinned)  # the base is held only on the scratch world
    assert mat.terms(w, h).info["damping"]["f1_hz"] > 0
    assert w.rayleigh[1] > 0


@pytest.mark.parametrize(
    "bad", [-0.1, float("nan"), float("inf"), "0.1", True, (0.1,), (0.1, 0.0), (-0.1, 5.0)]
)
def test_bad_damping_ratio_is_refused(bad):
    with pytest.raises(ValueError, match="damping_ratio"):
        opsim.Material(1e5, 0.2, 1000.0, damping_ratio=bad)


def test_bad_rayleigh_and_conflicts_leave_the_world_unchanged():
    with pytest.raises(ValueError, match="rayleigh"):
        opsim.World(integrator="physical", rayleigh=(-1.0, 0.0))
    with pytest.raises(ValueError, match="rayleigh"):
        opsim.World(integrator="physical", rayleigh=0.1)
    w = opsim.World(integrator="physical", rayleigh=(0.5, 1e-3))
    assert w.rayleigh == (0.5, 1e-3)
    assert opsim.World(**w.settings()).rayleigh == (0.5, 1e-3)
    for bad in [(float("nan"), 0.0), (0.0, -1e-3), (0.0, float("inf"))]:
        with pytest.raises(ValueError, match="rayleigh"):
            w.rayleigh = bad
        assert w.rayleigh == (0.5, 1e-3)
    # One Rayleigh damping per world: a second body asking for another is refused whole.
    w, _ = bar(opsim.Material(1e5, 0.2, 1000.0, damping_ratio=0.02))
    before = (w.rayleigh, w.num_particles)
    other = opsim.Material(1e5, 0.2, 1000.0, damping_ratio=0.05)
    with pytest.raises(ValueError, match="damping_ratio"):
        w.add_body(
            other.body_box(counts=(10, 3, 3), spacing=H, origin=(0, 0.1, 0)).pin(
                lambda p: p[:, 0] < H
            )
        )
    assert (w.rayleigh, w.num_particles) == before
    # Same damping: accepted.
    same = opsim.Material(1e5, 0.2, 1000.0, damping_ratio=0.02)
    w.add_body(
        same.body_box(counts=(10, 3, 3), spacing=H, origin=(0, 0.1, 0)).pin(lambda p: p[:, 0] < H)
    )
    # Position-based worlds have no Rayleigh damping: refused, not ignored.
    pb = opsim.World(dt=1 / 60, iterations=10)
    with pytest.raises(ValueError, match="damping_ratio"):
        pb.add_body(
            opsim.Material(1000.0, 0.0, 1000.0, damping_ratio=0.02).body_box(
                counts=(6, 3, 3), spacing=H
            )
        )
    assert pb.num_particles == 0


SCENE = """
name = "damped"
dt = 0.004166666666666667
iterations = 10
[[bodies]]
name = "bar"
primitive = {{ kind = "box", size = [0.2, 0.05, 0.05] }}
spacing = 0.01
material = {{ E = 1e5, nu = 0.2, density = 1000{extra} }}
pins = [{{ region = "box", min = [-1, -1, -1], max = [-0.095, 1, 1] }}]
"""


def test_the_scene_key_sets_the_damping(tmp_path):
    sc = Scene.from_toml(SCENE.format(extra=", damping_ratio = 0.05"), source="d.toml")
    assert sc.bodies[0].material["damping_ratio"] == 0.05
    w = sc.build().world
    a0, a1 = w.rayleigh
    assert a0 == 0.0 and a1 > 0
    sc.output.preview = sc.output.glb = sc.output.npz = False
    sc.run(tmp_path / "out", progress=False, duration=0.02)
    j = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert j["rayleigh"] == [0.0, pytest.approx(a1, rel=1e-9)]
    assert j["bodies"][0]["stiffness"]["material"]["damping_ratio"] == 0.05
    plain = Scene.from_toml(SCENE.format(extra=""), source="d.toml").build().world
    assert plain.rayleigh == (0.0, 0.0)
    with pytest.raises(SceneError, match="damping_ratio"):
        Scene.from_toml(SCENE.format(extra=", damping_ratio = -0.1"), source="d.toml")


def test_rayleigh_is_refused_where_it_would_be_ignored():
    """Only the physical integrator applies Rayleigh damping: a position-based world refuses
    it (naming the argument) rather than ignoring it, and switching a damped physical world
    to position-based is refused with the world unchanged."""
    with pytest.raises(ValueError, match="rayleigh"):
        opsim.World(rayleigh=(0.0, 1e-3))
    w = opsim.World()
    with pytest.raises(ValueError, match="rayleigh"):
        w.rayleigh = (0.5, 0.0)
    assert w.rayleigh == (0.0, 0.0)
    w = opsim.World(integrator="physical", rayleigh=(0.0, 1e-3))
    with pytest.raises(ValueError, match="integrator"):
        w.integrator = "position-based"
    assert w.integrator == "physical" and w.rayleigh == (0.0, 1e-3)
    w.rayleigh = (0.0, 0.0)
    w.integrator = "position-based"  # allowed once undamped
    assert w.integrator == "position-based"
