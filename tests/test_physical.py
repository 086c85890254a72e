"""The physical solver: energy, gradient, monotone iterations, iteration-count independence."""

from __future__ import annotations

import numpy as np
import pytest

import opsim


def _bar(counts=(10, 3, 3), k=2e4, oriented=False, pin=True):
    b = opsim.Body.box(spacing=0.1, counts=counts, oriented=oriented, stiffness_k=k)
    if pin:
        b.pin(lambda p: p[:, 0] < 0.1)
    return b


def _tip(body):
    x = body.positions[:, 0]
    return np.where(x > x.max() - 1e-9)[0]


def _sag(world, body):
    t = _tip(body)
    return float((body.positions[t, 2] - world.positions[t, 2]).mean())


def _settle(world, body, steps=4000):
    last = np.nan
    for _ in range(steps // 10):
        world.step(10)
        s = _sag(world, body)
        if abs(s - last) < 1e-7 * abs(s):
            break
        last = s
    return _sag(world, body)


def test_energy_zero_for_rigid_motion_never_negative_and_gradient_is_fd():
    w = opsim.World(integrator="physical")
    b = _bar((4, 3, 2), pin=False, oriented=True)
    w.add_body(b)
    x0 = w.positions.copy()
    th = 0.7
    R = np.array([[np.cos(th), -np.sin(th), 0], [np.sin(th), np.cos(th), 0], [0, 0, 1]])
    w.positions = x0 @ R.T + [1.0, 2.0, 3.0]
    w.orientations = np.tile([0, 0, np.sin(th / 2), np.cos(th / 2)], (w.num_particles, 1))
    assert abs(w.energy()) < 1e-20
    rng = np.random.default_rng(0)
    w.positions = x0 + rng.normal(scale=0.02, size=x0.shape)
    e, g = w.energy_gradient()
    assert e > 0
    h = 1e-6
    for i, a in [(0, 0), (7, 2), (13, 1)]:
        x = w.positions
        x[i, a] += h
        w.positions = x
        ep = w.energy()
        x[i, a] -= 2 * h
        w.positions = x
        em = w.energy()
        x[i, a] += h
        w.positions = x
        assert abs((ep - em) / (2 * h) - g[i, a]) < 1e-6 * np.abs(g).max()


def test_minus_gradient_is_sum_of_k_m_goal_minus_x():
    w = opsim.World(integrator="physical")
    w.add_body(_bar((5, 3, 2), pin=False, k=3e3))
    rng = np.random.default_rng(1)
    w.positions = w.positions + rng.normal(scale=0.02, size=(w.num_particles, 3))
    _, g = w.energy_gradient()
    _, _, goals = w.goal_maps()
    offsets, members = w.group_structure()
    k = w.stiffness
    m = w.masses
    f = np.zeros_like(g)
    x = w.positions
    for grp in range(w.num_groups):
        for j in range(offsets[grp], offsets[grp + 1]):
            i = members[j]
            f[i] += k[grp] * m[i] * (goals[j] - x[i])
    assert np.abs(f + g).max() < 1e-9 * np.abs(g).max()


@pytest.mark.parametrize("solver", ["jacobi", "gauss-seidel", "direct"])
def test_objective_decreases_monotonically_over_one_step(solver):
    w = opsim.World(integrator="physical", physical_solver=solver, iterations=25)
    w.add_body(_bar((6, 3, 3), oriented=True))
    rng = np.random.default_rng(2)
    w.positions = w.positions + rng.normal(scale=0.03, size=(w.num_particles, 3))
    tr = w.physical_step_trace()
    assert len(tr) == 26
    assert np.all(np.diff(tr) <= 1e-12 * np.abs(tr[:-1])), np.diff(tr)
    assert tr[-1] < tr[0]


def test_static_sag_iteration_independent_unlike_plain_op():
    b = _bar()
    phys, op = [], []
    for n in (20, 200):
        w = opsim.World(integrator="physical", iterations=n, damping=6.0)
        w.add_body(b)
        phys.append(_settle(w, b))
        w = opsim.World(iterations=n, damping=6.0)
        w.add_body(b)
        op.append(_settle(w, b))
    assert abs(phys[0] - phys[1]) / phys[1] < 0.01, phys
    assert op[0] / op[1] > 2.0, op
    s = opsim.World(integrator="physical")
    s.add_body(b)
    r = s.solve_static()
    assert r.converged and r.iterations < 300, r
    assert abs(_sag(s, b) - phys[1]) < 1e-4 * phys[1]


def test_static_sag_converges_as_dt_is_refined():
    b = _bar((8, 2, 2))
    sags = []
    for dt in (1 / 30, 1 / 60, 1 / 120):
        w = opsim.World(integrator="physical", dt=dt, iterations=20, damping=6.0)
        w.add_body(b)
        sags.append(_settle(w, b, steps=int(20 / dt)))
    assert max(sags) - min(sags) < 1e-4 * sags[-1], sags


def _tips(b, scheme, dts):
    tips = []
    for dt in dts:
        w = opsim.World(
            integrator="physical", dt=dt, iterations=30, acceleration="anderson", scheme=scheme
        )
        w.add_body(b)
        w.step(round(0.25 / dt))
        tips.append(_sag(w, b))
    return np.array(tips)


def test_dynamic_tip_converges_first_order_in_dt():
    """Implicit Euler: successive differences of the tip at t = 0.25 s halve with dt (observed
    orders 0.83, 0.93, 0.98); an order above 1.25 or below 0.75 fails."""
    tips = _tips(_bar((8, 2, 2)), "implicit-euler", (1 / 60, 1 / 120, 1 / 240, 1 / 480, 1 / 960))
    d = np.abs(np.diff(tips))
    p = np.log2(d[:-1] / d[1:])
    assert np.all((0.75 < p) & (p < 1.25)) and abs(p[-1] - 1) < 0.1, (tips, p)


def test_static_solve_probe_history_and_energy():
    b = _bar((8, 2, 2))
    w = opsim.World(integrator="physical")
    w.add_body(b)
    r = w.solve_static(probe=_tip(b), tol=1e-9)
    assert r.converged
    assert r.probe_history.shape == (r.iterations + 1, 3)
    assert abs(r.energy - w.energy()) < 1e-9 * r.energy


def test_threads_do_not_change_results():
    out = []
    for threads in (1, 2):
        w = opsim.World(integrator="physical", threads=threads, acceleration="anderson")
        w.add_body(_bar((12, 4, 4), oriented=True))
        w.step(5)
        out.append(w.positions)
    assert np.array_equal(out[0], out[1])


def test_bad_input():
    with pytest.raises(ValueError):
        opsim.Body.box(spacing=0.1, counts=(3, 3, 3), stiffness_k=0.0)
    with pytest.raises(ValueError):
        opsim.Body.box(spacing=0.1, counts=(3, 3, 3), stiffness_k=-5.0)
    w = opsim.World(integrator="physical")
    h = w.add_body(opsim.Body.box(spacing=0.1, counts=(3, 3, 3)))
    with pytest.raises(ValueError):
        w.set_stiffness(0.0)
    with pytest.raises(ValueError):
        w.set_stiffness(np.ones(h.group_count + 1), body=h)
    with pytest.raises(ValueError):
        w.solve_static()  # nothing pinned
    with pytest.raises(ValueError):
        w.integrator = "magic"
    with pytest.raises(ValueError):
        w.physical_solver = "magic"
    with pytest.raises(ValueError):
        w.set_acceleration("chebyshev", chebyshev_rho=1.5)
    with pytest.raises(ValueError):
        opsim.World(integrator="physical", acceleration="anderson", anderson_depth=0)
    with pytest.raises(ValueError):
        w.positions = np.full((27, 3), np.nan)
