"""Plane contact on the physical integrator: contacts are constraints of the global step, so a
body resting on the ground is compressed by its weight as elasticity says, whatever the time
step (``docs/theory.md`` §6.2; the projection alone sank it by about g dt² per step)."""

from __future__ import annotations

import numpy as np
import pytest

import opsim

RHO, G = 1100.0, 9.81


def _cube_on_plane(dt, spacing=0.04, size=0.2, E=1e6):
    m = opsim.Material(E=E, nu=0.0, density=RHO)
    b = m.body_box(size=(size, size, size), spacing=spacing)
    w = opsim.World(integrator="physical", dt=dt, iterations=10, damping=0.8)
    w.add_body(b)
    w.add_ground(w.positions[:, 2].min() - spacing / 2, friction=0.0)  # radii spacing/2
    return w


@pytest.mark.parametrize("dt", [1 / 60, 1 / 240])
def test_cube_on_frictionless_plane_compresses_like_a_column_under_its_weight(dt):
    """Uniaxial column of height L under its own weight (ν = 0): u(z) = ρ g (L z − z²/2)/E
    from the ground z = 0; the top particle (z = L − s/2) comes closer to the bottom one
    (z = s/2) by u(L − s/2) − u(s/2). The 5-particle-high lattice is within 15 % of it (the
    1000-particle one, spacing 0.02 m, within 5 %: 1.840e-4 m against 1.942e-4 m)."""
    E, L, s = 1e6, 0.2, 0.04
    w = _cube_on_plane(dt, s, L, E)
    z0 = w.positions[:, 2].copy()
    w.step(round(2.0 / dt))
    z = w.positions[:, 2]
    assert np.abs(w.velocities).max() < 1e-8  # at rest

    def u(x):
        return RHO * G * (L * x - x * x / 2) / E

    expect = u(L - s / 2) - u(s / 2)
    got = (z0.max() - z0.min()) - (z.max() - z.min())
    assert 0.8 < got / expect < 1.2, (got, expect)
    # The bottom layer stays on the plane: it neither sinks nor floats.
    assert abs(z.min() - z0.min()) < 1e-9


def test_cube_compression_does_not_depend_on_the_time_step():
    sag = []
    for dt in (1 / 60, 1 / 240):
        w = _cube_on_plane(dt)
        h0 = np.ptp(w.positions[:, 2])
        w.step(round(2.0 / dt))
        sag.append(h0 - np.ptp(w.positions[:, 2]))
    assert sag[0] > 0
    assert abs(sag[0] - sag[1]) < 1e-6 * sag[1], sag


def _rubber_sphere(dt, radius=0.12, spacing=0.04):
    g = np.arange(-radius, radius + 1e-9, spacing)
    pts = np.array(np.meshgrid(g, g, g, indexing="ij")).reshape(3, -1).T
    pts = pts[np.linalg.norm(pts, axis=1) <= radius + 1e-9] + [0.0, 0.0, radius + 0.03]
    m = opsim.Material(E=1e6, nu=0.4, density=RHO)
    b = opsim.Body.from_points(
        pts, density=RHO, spacing=spacing, oriented=False, group_radius=1.5 * spacing
    )
    m.attach(b, group_radius=1.5 * spacing)
    w = opsim.World(integrator="physical", dt=dt, iterations=15, damping=0.8)
    w.add_body(b)
    w.add_ground(0.0, friction=0.6)
    return w


def test_rubber_sphere_dropped_on_the_ground_keeps_its_height_at_60_hz():
    """E = 1 MPa, ν = 0.4, radius 0.12 m: its weight squashes it by well under 1 % (Hertz-like
    flattening of ρ g R²/E ~ 1.6e-4 m against a 0.24 m height); the projection-only contact
    of fastglobal@9e4dbbf kept about half its height at dt = 1/60 s."""
    heights = []
    for dt in (1 / 60, 1 / 240):
        w = _rubber_sphere(dt)
        h0 = np.ptp(w.positions[:, 2])
        w.step(round(2.5 / dt))
        assert np.abs(w.velocities).max() < 1e-6
        assert w.positions[:, 2].min() > 0.02 - 1e-9  # particle radius 0.02: not in the ground
        heights.append(np.ptp(w.positions[:, 2]) / h0)
    assert heights[0] > 0.99, heights
    assert abs(heights[0] - heights[1]) < 1e-4, heights


@pytest.mark.parametrize("slope", [0.3, 1.0])
def test_coulomb_friction_on_a_slope_sticks_below_mu_and_slides_at_the_kinetic_rate(slope):
    """A block on a plane of friction μ = 0.6 under gravity tilted by θ (tan θ = slope): it
    sticks when tan θ < μ and otherwise slides with a = g (sin θ − μ cos θ) (a rigid block on
    an incline; the elastic block's contact forces sum to the same)."""
    mu, th = 0.6, np.arctan(slope)
    m = opsim.Material(E=1e6, nu=0.0, density=RHO)
    b = m.body_box(size=(0.2, 0.2, 0.2), spacing=0.04)
    grav = (G * np.sin(th), 0.0, -G * np.cos(th))
    w = opsim.World(integrator="physical", dt=1 / 60, iterations=10, gravity=grav)
    w.add_body(b)
    w.add_ground(w.positions[:, 2].min() - 0.02, friction=mu)
    w.step(30)
    x1, v1 = w.positions[:, 0].mean(), w.velocities[:, 0].mean()
    w.step(30)
    x2, v2 = w.positions[:, 0].mean(), w.velocities[:, 0].mean()
    if slope < mu:
        assert abs(x2 - x1) < 1e-7 and abs(v2) < 1e-6, (x2 - x1, v2)
    else:
        a = (v2 - v1) / 0.5
        expect = G * (np.sin(th) - mu * np.cos(th))
        assert abs(a - expect) < 0.02 * expect, (a, expect)


# --- colliders and body-body pairs are constraints of the same solve -------------------------


def test_material_cube_on_a_mesh_box_rests_as_on_the_equivalent_plane():
    """The same calibrated cube on the ground plane z = g and on a closed box mesh whose top
    face is z = g (trimesh's box, an independent mesh): the collider's rows are the plane's,
    so the settled positions agree to rounding and the bottom layer neither sinks nor floats."""
    import trimesh

    ends = []
    for ground in ("plane", "mesh"):
        w = _cube_on_plane(1 / 60) if ground == "plane" else None
        if w is None:
            m = opsim.Material(E=1e6, nu=0.0, density=RHO)
            b = m.body_box(size=(0.2, 0.2, 0.2), spacing=0.04)
            w = opsim.World(integrator="physical", dt=1 / 60, iterations=10, damping=0.8)
            w.add_body(b)
            top = w.positions[:, 2].min() - 0.02
            box = trimesh.creation.box(extents=(1.0, 1.0, 0.2))
            w.add_collider(box, position=(0.05, -0.03, top - 0.1), friction=0.0)
        z0 = w.positions[:, 2].min()
        w.step(120)
        assert np.abs(w.velocities).max() < 1e-8
        assert abs(w.positions[:, 2].min() - z0) < 1e-9  # on its surface
        ends.append(w.positions.copy())
    assert np.abs(ends[0] - ends[1]).max() < 1e-9


def test_two_material_cubes_dropped_on_each_other_stay_apart():
    """A 100 kPa cube dropped 5 cm onto another resting on the ground: no two particles of
    different bodies come closer than 0.9 of their radii sum in any step (the projection after
    each unconstrained solve let them sink to 0.35-0.6), and the upper one comes to rest."""
    m = opsim.Material(E=1e5, nu=0.3, density=RHO)
    w = opsim.World(integrator="physical", dt=1 / 60, iterations=10, damping=0.8)
    lower = m.body_box(size=(0.2, 0.2, 0.2), spacing=0.04)
    w.add_body(lower)
    n = len(w.positions)
    upper = m.body_box(size=(0.2, 0.2, 0.2), spacing=0.04)
    w.add_body(upper)
    x = w.positions.copy()
    x[n:] += (0.012, 0.006, 0.25)
    w.positions = x
    w.add_ground(x[:n, 2].min() - 0.02, friction=0.5)
    worst = np.inf
    for _ in range(90):
        w.step(1)
        p = w.positions
        d = np.linalg.norm(p[:n, None, :] - p[None, n:, :], axis=2)
        worst = min(worst, d.min() / 0.04)
    assert worst > 0.9, worst
    assert np.abs(w.velocities).max() < 1e-3
    assert w.positions[n:, 2].mean() > w.positions[:n, 2].max()  # it rests on top


def _drop(scheme, collider=False, steps=240, E=1e5):
    """A 6³ material cube (1 cm spacing) released 5 mm above the ground, no velocity damping."""
    m = opsim.Material(E=E, nu=0.3, density=1000.0)
    w = opsim.World(integrator="physical", scheme=scheme, dt=1 / 60, iterations=10)
    if collider:
        w.add_collider({"kind": "box", "size": (0.5, 0.5, 0.1)}, position=(0, 0, -0.05))
    else:
        w.add_ground(0.0)
    w.add_body(m.body_box(counts=(6, 6, 6), spacing=0.01, origin=(0.0, 0.0, 0.01)))
    ke = []
    for _ in range(steps):
        w.step()
        v = w.velocities
        ke.append(0.5 * float((w.masses[:, None] * v * v).sum()))
    return w, np.array(ke)


@pytest.mark.parametrize("collider", [False, True])
def test_midpoint_body_dropped_on_the_ground_comes_to_rest(collider):
    """The midpoint rule reflects the velocity a contact stops; a body resting on the ground
    used to pump that into bounces (kinetic energy 1000× its impact value, |v| 20 m/s after
    2 s). With a contact holding, the step is implicit Euler (inelastic contact): the cube
    lands and rests, its kinetic energy never above that of free fall at the same step
    (contact adds no energy), and nothing sinks below the ground."""
    w, ke = _drop("midpoint", collider)
    t = np.arange(1, len(ke) + 1) / 60
    free = 0.5 * float(w.masses.sum()) * (9.81 * t) ** 2
    assert np.all(ke <= free * (1 + 1e-9))
    assert ke[-1] < 1e-12 * ke.max()
    assert w.positions[:, 2].min() > 0.005 - 1e-6  # particle radius h/2 above z = 0


def test_midpoint_keeps_a_free_body_s_energy():
    """Free flight (no contact) keeps the midpoint rule: a spinning, vibrating cube with
    gravity off keeps its energy within the solve's tolerance, which implicit Euler does not."""
    out = {}
    for scheme in ("midpoint", "implicit-euler"):
        m = opsim.Material(E=1e5, nu=0.3, density=1000.0)
        w = opsim.World(integrator="physical", scheme=scheme, dt=1 / 60, iterations=40)
        w.gravity = (0.0, 0.0, 0.0)
        w.add_body(m.body_box(counts=(6, 6, 6), spacing=0.01, origin=(0.0, 0.0, 0.01)))
        x = w.positions
        v = np.zeros_like(x)
        v[:, 2] = -20.0 * (x[:, 2] - x[:, 2].mean())  # squeeze along z
        w.velocities = v
        e0 = w.energy() + 0.5 * float((w.masses[:, None] * v * v).sum())
        w.step(120)
        v = w.velocities
        out[scheme] = (w.energy() + 0.5 * float((w.masses[:, None] * v * v).sum())) / e0
    assert 0.8 < out["midpoint"] < 1.05
    assert out["implicit-euler"] < 0.5
