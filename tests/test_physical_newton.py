"""The physical integrator's quasi-Newton step (``World(step_method="newton")``,
``crates/opsim-core/src/physical/newton.rs``): rubber's first bending frequency at Δt = 1/60
within 5 % of FEM in 3 iterations per step (and with 3 midpoint local–global rounds, which
a midpoint step now finishes by quasi-Newton iterations until converged), midpoint steps
that do not gain energy, the argument's validation, and the settings round trip."""

import math
import sys
from pathlib import Path

import numpy as np
import pytest

import opsim

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import bench_materials as bm  # noqa: E402

COUNTS = (16, 4, 4)
H = 0.01
DT = 1 / 60


def test_rubber_first_frequency_within_5_percent_of_fem_in_3_iterations():
    """bench_materials' rubber bar (E = 1e6, ν = 0.45, midpoint, ω₁Δt ≈ 0.87): f₁ of the
    tip's free vibration against linear P2 FEM of the same solid (resolution 4, 0.4 % above
    the refined limit the bench extrapolates)."""
    fe = bm.fem_ladder(COUNTS, H, 0.45, [4], use_cache=False)
    E = 1e6
    ref_f = fe["frequency_hz"] * math.sqrt(E / fe["E"])
    s_per_g = fe["sag"] * (fe["E"] / E)
    g = 0.01 * COUNTS[0] * H / s_per_g  # FEM sag 1 % of the length: linear regime
    x = bm.lattice(COUNTS, H)
    tip = np.abs(x[:, 0] - x[:, 0].max()) < 0.25 * H
    steps = 60
    got = {}
    for method in ("newton", "local-global"):
        w = bm.op_world(
            opsim.Material(E, 0.45, 1000.0),
            COUNTS,
            H,
            integrator="physical",
            scheme="midpoint",
            rounds=3,
            dt=DT,
            method=method,
        )
        y, _, _ = bm.free_vibration(w, tip, g, steps)
        an = bm.analyse(np.arange(steps + 1) * DT, y, DT, "midpoint", None)
        got[method] = an["frequency_hz"]
        if method == "newton":
            assert w.last_step_newton
            assert abs(an["sag_dynamic"] / (s_per_g * g) - 1) < 0.06
    assert abs(got["newton"] / ref_f - 1) < 0.05, (got, ref_f)
    # 3 midpoint local–global rounds alone were 18.8 % low and started to diverge; a midpoint
    # step now continues until converged (the rounds' result finished by quasi-Newton
    # iterations), so it is the same converged step: the same f₁.
    assert abs(got["local-global"] / got["newton"] - 1) < 0.005, (got, ref_f)


@pytest.mark.parametrize("bad", ["lbfgs", "", None, 3])
def test_bad_step_method_is_refused(bad):
    with pytest.raises(ValueError, match="step_method"):
        opsim.World(integrator="physical", step_method=bad)
    w = opsim.World(integrator="physical", step_method="newton")
    with pytest.raises(ValueError, match="step_method"):
        w.step_method = bad
    assert w.step_method == "newton"


def test_settings_round_trip_and_default():
    w = opsim.World(integrator="physical")
    assert w.step_method == "local-global"
    w.step_method = "newton"
    s = w.settings()
    assert s["step_method"] == "newton"
    assert opsim.World(**s).step_method == "newton"


@pytest.mark.parametrize("E", [1e4, 1e6])
def test_midpoint_newton_does_not_gain_energy_at_one_iteration(E):
    """The midpoint rule damps nothing, so an unconverged midpoint step adds energy: with one
    iteration per step and nothing more, the gel bar's tip swung to 17× its sag within 200
    steps and the rubber bar's to 0.99 m. A midpoint Newton step now continues until its
    gradient has fallen to 1e-4 of its start: the undamped free vibration's amplitude (twice
    the sag at rest, released from rest under gravity) stays that of the first cycles."""
    x = bm.lattice(COUNTS, H)
    tip = np.abs(x[:, 0] - x[:, 0].max()) < 0.25 * H
    w = bm.op_world(
        opsim.Material(E, 0.45, 1000.0),
        COUNTS,
        H,
        integrator="physical",
        scheme="midpoint",
        rounds=1,
        dt=DT,
        method="newton",
    )
    g = 0.029 if E == 1e4 else 2.9  # static sag about 1.5 mm either way
    w.gravity = (0.0, 0.0, -g)
    z0 = w.positions[tip, 2].mean()
    sag, its = [], []
    for _ in range(200):
        w.step(1)
        assert w.last_step_newton
        its.append(w.last_step_iterations)
        sag.append(z0 - w.positions[tip, 2].mean())
    sag = np.asarray(sag)
    first, last = sag[:50].max(), np.abs(sag[-50:]).max()
    assert 0.9 < last / first < 1.03, (first, last)
    assert min(its) >= 1 and max(its) <= 4 * 1 + 4 and np.mean(its) > 1.5, its


@pytest.mark.parametrize("rounds", [3, 5])
def test_midpoint_local_global_does_not_gain_energy(rounds):
    """The same undamped rubber bar with local–global rounds: with 3 or 5 midpoint rounds and
    nothing more, its amplitude grew until the tip left ten times the sag (bench_materials'
    budget table: "unstable"). The rounds now continue until ‖∇Φ‖ is 1e-4 of the step's start
    (bounded): the free vibration about the static sag keeps the amplitude of its first cycles,
    and that amplitude is the undamped oscillator's, twice the static sag of ``solve_static``
    (an independent solve of the equilibrium)."""
    x = bm.lattice(COUNTS, H)
    tip = np.abs(x[:, 0] - x[:, 0].max()) < 0.25 * H
    mat = opsim.Material(1e6, 0.45, 1000.0)
    g = 2.9
    w = bm.op_world(
        mat,
        COUNTS,
        H,
        integrator="physical",
        scheme="midpoint",
        rounds=rounds,
        dt=DT,
        method="local-global",
    )
    z0 = w.positions[tip, 2].mean()
    ws = bm.op_world(mat, COUNTS, H, integrator="physical", dt=DT)
    ws.gravity = (0.0, 0.0, -g)
    assert ws.solve_static(tol=1e-9).converged
    static = z0 - ws.positions[tip, 2].mean()
    w.gravity = (0.0, 0.0, -g)
    sag, its = [], []
    for _ in range(200):
        w.step(1)
        assert not w.last_step_newton
        its.append(w.last_step_iterations)
        sag.append(z0 - w.positions[tip, 2].mean())
    sag = np.asarray(sag)
    first, last = sag[:50].max(), np.abs(sag[-50:]).max()
    assert abs(first / (2 * static) - 1) < 0.1, (first, static)
    assert last / first < 1.03, (first, last)
    # The bound continued the steps past the budget, and stayed bounded.
    assert min(its) >= rounds and np.mean(its) > rounds + 1, np.mean(its)
    assert max(its) <= 10 * rounds + 4, max(its)
