"""Plain OP's map (α, n, Δt) → E: closed form against fresh measurements, inverse, signs, errors.

Measurements use the default 24 × 4 × 4 cantilever (about 1–2 s each; the FEM reference is
computed once per process)."""

from __future__ import annotations

import math

import numpy as np
import pytest

import opsim
from opsim.calibration import plain_op as po

H = 0.01


@pytest.mark.parametrize(
    "alpha, iterations, dt",
    [(0.3, 5, 1 / 60), (1.0, 10, 1 / 240), (0.03, 1, 1 / 30)],
)
def test_closed_form_matches_a_fresh_measurement(alpha, iterations, dt):
    m = po.measure_effective_modulus(alpha, dt=dt, iterations=iterations)
    E = po.effective_modulus(alpha, spacing=H, dt=dt, iterations=iterations, across=4)
    assert m["E_formula"] == pytest.approx(E, rel=1e-12)
    assert abs(m["E_eff"] / E - 1) <= po.FIT["max_rel_error"]


def test_time_stepped_steady_state_agrees_with_the_fixed_point():
    kw = dict(dt=1 / 60, iterations=10)
    fp = po.measure_effective_modulus(1.0, **kw)
    st = po.measure_effective_modulus(1.0, method="stepping", **kw)
    assert st["converged"]
    assert st["E_eff"] == pytest.approx(fp["E_eff"], rel=1e-4)


def test_other_stencil_and_thickness_match_the_table():
    m = po.measure_effective_modulus(
        0.5, counts=(18, 3, 3), dt=1 / 60, iterations=2, group_radius=1.5 * H
    )
    assert m["members"] == 19
    assert abs(m["ratio"] - 1) <= po.FIT["max_rel_error"]


@pytest.mark.parametrize("radius", [None, 1.0 * H, 1.5 * H])
@pytest.mark.parametrize("across", [None, 3, 4.5, 6, 12])
def test_alpha_for_inverts_effective_modulus(radius, across):
    for alpha, n, dt in [(0.01, 1, 1 / 30), (0.37, 7, 1 / 90), (1.0, 50, 1 / 240)]:
        kw = dict(spacing=H, dt=dt, iterations=n, group_radius=radius, density=700.0, across=across)
        E = po.effective_modulus(alpha, **kw)
        a, info = po.alpha_for(E, **kw)
        assert a == pytest.approx(alpha, rel=1e-12)
        assert info["E_max"] == pytest.approx(po.effective_modulus(1.0, **kw), rel=1e-12)


def test_more_iterations_and_smaller_dt_are_stiffer():
    base = po.measure_effective_modulus(0.5, dt=1 / 60, iterations=1)["E_eff"]
    more_n = po.measure_effective_modulus(0.5, dt=1 / 60, iterations=3)["E_eff"]
    small_dt = po.measure_effective_modulus(0.5, dt=1 / 120, iterations=1)["E_eff"]
    assert more_n > base and small_dt > base
    # measured: E ∝ n / Δt² (to the reported error)
    assert more_n / base == pytest.approx(3.0, rel=po.FIT["max_rel_error"])
    assert small_dt / base == pytest.approx(4.0, rel=po.FIT["max_rel_error"])
    f = dict(spacing=H, across=4)
    assert po.effective_modulus(0.5, dt=1 / 60, iterations=3, **f) > po.effective_modulus(
        0.5, dt=1 / 60, iterations=1, **f
    )
    assert po.effective_modulus(0.5, dt=1 / 120, iterations=1, **f) > po.effective_modulus(
        0.5, dt=1 / 60, iterations=1, **f
    )


def test_bending_factor_limits():
    for members in po.BENDING_FACTOR:
        assert po.bending_factor(members, None) == 1.0
        assert abs(po.bending_factor(members, 1e6) - 1) < 1e-4


@pytest.mark.parametrize("members, radius, a", [(7, 1.0 * H, 4), (27, None, 3)])
def test_bending_factor_matches_a_fresh_cantilever_measurement(members, radius, a):
    """The closed form (fitted to the stored table) against a new measurement: plain OP's
    effective modulus of a 6a × a × a cantilever against FEM, within the fit's stated error."""
    kw = {} if radius is None else dict(group_radius=radius)
    m = po.measure_effective_modulus(1.0, counts=(6 * a, a, a), dt=1 / 60, iterations=1, **kw)
    assert m["members"] == members
    assert abs(m["ratio"] - 1) <= po.FIT["max_rel_error"], m["ratio"]


def test_material_sets_alpha_for_plain_op():
    mat = opsim.Material(E=300.0, density=1000.0)
    world = opsim.World(integrator="position-based", dt=1 / 60, iterations=10)
    body = mat.body_box(counts=(24, 4, 4), spacing=H).pin(lambda p: p[:, 0] < H)
    h = world.add_body(body)
    # Material.body_box builds 19-member groups (radius 1.5 h)
    a, _ = po.alpha_for(300.0, spacing=H, dt=1 / 60, iterations=10, across=4, group_radius=1.5 * H)
    assert np.allclose(world.alpha[h.slice], a)


@pytest.mark.parametrize(
    "call, name",
    [
        (lambda: po.effective_modulus(1.5, spacing=H, dt=0.01, iterations=1), "alpha"),
        (lambda: po.effective_modulus(-0.1, spacing=H, dt=0.01, iterations=1), "alpha"),
        (lambda: po.effective_modulus(math.nan, spacing=H, dt=0.01, iterations=1), "alpha"),
        (lambda: po.effective_modulus(0.5, spacing=0.0, dt=0.01, iterations=1), "spacing"),
        (lambda: po.effective_modulus(0.5, spacing=H, dt=-1.0, iterations=1), "dt"),
        (lambda: po.effective_modulus(0.5, spacing=H, dt=0.01, iterations=0), "iterations"),
        (lambda: po.effective_modulus(0.5, spacing=H, dt=0.01, iterations=2.5), "iterations"),
        (lambda: po.effective_modulus(0.5, spacing=H, dt=0.01, iterations=1, density=0), "density"),
        (
            lambda: po.effective_modulus(
                0.5, spacing=H, dt=0.01, iterations=1, group_radius=0.5 * H
            ),
            "group_radius",
        ),
        (lambda: po.effective_modulus(0.5, spacing=H, dt=0.01, iterations=1, across=2), "across"),
        (lambda: po.alpha_for(0.0, spacing=H, dt=0.01, iterations=1), "E"),
        (lambda: po.alpha_for(-5.0, spacing=H, dt=0.01, iterations=1), "E"),
        (lambda: po.alpha_for("soft", spacing=H, dt=0.01, iterations=1), "E"),
        (lambda: po.measure_effective_modulus(0.5, dt=0.01, iterations=1, method="x"), "method"),
        (lambda: po.measure_effective_modulus(0.0, dt=0.01, iterations=1), "alpha"),
        (
            lambda: po.measure_effective_modulus(0.5, counts=(24, 2, 2), dt=0.01, iterations=1),
            "resolution",
        ),
    ],
)
def test_bad_input_raises_naming_the_parameter(call, name):
    with pytest.raises(ValueError, match=f"^{name}:"):
        call()


def test_too_stiff_target_says_what_would_reach_it():
    kw = dict(spacing=H, dt=1 / 60, iterations=10, across=4)
    e1 = po.effective_modulus(1.0, **kw)
    with pytest.raises(ValueError, match=r"^E: .*alpha = 4.*iterations >= 40.*dt <= 0.00833"):
        po.alpha_for(4 * e1, **kw)
    a, info = po.alpha_for(e1, **kw)  # α = 1 exactly is allowed
    assert a == pytest.approx(1.0) and info["E_max"] == pytest.approx(e1)
