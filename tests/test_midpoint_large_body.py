"""Midpoint steps on bodies too large for the assembled Hessian (issue 11): there a step's
local–global rounds may end unconverged, which adds energy, so it must not pass silently —
either the run stays bounded or ``World.step`` warns (RuntimeWarning, once per world) and
``World.last_step_converged`` / ``unconverged_steps`` record it. The hidden override
``OPSIM_MAX_HESSIAN_WORK`` lowers the size limit so that a small rubber bar is "large"."""

import warnings

import numpy as np

import opsim

COUNTS = (16, 4, 4)
H = 0.01
STEPS = 100


def cantilever(rounds=10, threads=1):
    w = opsim.World(
        threads=threads,
        integrator="physical",
        dt=1 / 60,
        iterations=rounds,
        gravity=(0.0, 0.0, 0.0),
        damping=0.0,
        physical_solver="direct",
        acceleration="anderson",
        scheme="midpoint",
    )
    w.add_body(
        opsim.Material(1e6, 0.45, 1000.0)
        .body_box(counts=COUNTS, spacing=H)
        .pin(lambda p: p[:, 0] < H)
    )
    return w


def run(w):
    """Gravity on at rest, STEPS steps: (tip amplitude over the last quarter / the first
    quarter, RuntimeWarnings raised, steps whose last_step_converged was False)."""
    x0 = w.positions
    tip = np.abs(x0[:, 0] - x0[:, 0].max()) < 0.25 * H
    w.gravity = (0.0, 0.0, -9.81)
    z, bad = [], 0
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always")
        for _ in range(STEPS):
            w.step(1)
            bad += not w.last_step_converged
            z.append(w.positions[tip, 2].mean())
    z, q = np.array(z), STEPS // 4
    ratio = np.ptp(z[-q:]) / np.ptp(z[:q])
    return ratio, [r for r in rec if issubclass(r.category, RuntimeWarning)], bad


def test_large_body_midpoint_is_bounded_or_warns(monkeypatch):
    """Rubber (E = 1 MPa, ν = 0.45, Δt = 1/60) with H₀ the local–global matrix: before, its
    10 rounds a step were kept silently and the amplitude grew 1.28-fold in 100 steps (energy
    60-fold over 200). Now either the oscillation stays within 3 % or the step says so."""
    monkeypatch.setenv("OPSIM_MAX_HESSIAN_WORK", "1")
    w = cantilever()
    ratio, warned, bad = run(w)
    assert len(warned) <= 1, "warned once per world"
    assert (len(warned) == 1) == (w.unconverged_steps > 0) == (bad > 0)
    assert bad == w.unconverged_steps
    if not warned:
        assert ratio <= 1.03, ratio
    else:
        msg = str(warned[0].message)
        assert "implicit-euler" in msg and "smaller dt" in msg, msg


def test_assembled_hessian_midpoint_converges_without_warning():
    """The same bar at its real size takes the assembled Hessian: every step converged, no
    warning, amplitude kept (the midpoint rule conserves a linear oscillator's energy)."""
    w = cantilever()
    ratio, warned, bad = run(w)
    assert not warned and bad == 0 and w.unconverged_steps == 0
    assert 0.97 <= ratio <= 1.03, ratio


def test_implicit_euler_is_never_flagged(monkeypatch):
    """Implicit Euler damps: a truncated step is not an energy gain, and is not flagged."""
    monkeypatch.setenv("OPSIM_MAX_HESSIAN_WORK", "1")
    w = cantilever(rounds=3)
    w.scheme = "implicit-euler"
    ratio, warned, bad = run(w)
    assert not warned and bad == 0 and w.last_step_converged


def test_continued_rounds_independent_of_thread_count(monkeypatch):
    """The bounded continuation stops on the same residuals on 1 and 2 threads."""
    monkeypatch.setenv("OPSIM_MAX_HESSIAN_WORK", "1")
    got = []
    for th in (1, 2):
        w = cantilever(threads=th)
        w.gravity = (0.0, 0.0, -9.81)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            w.step(20)
        got.append((w.positions, w.unconverged_steps))
    assert got[0][1] == got[1][1] > 0
    np.testing.assert_array_equal(got[0][0], got[1][0])
