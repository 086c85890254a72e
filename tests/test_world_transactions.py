"""World calls that fail leave the world exactly as it was (issue 10, the Python side).

One test per finding, named after it. Each builds a world with bodies in it and some motion,
records its whole observable state, makes the call that must be refused, and asserts that the
state is bit-for-bit what it was: positions, velocities, particle and group counts, stiffness,
α, bodies, affine terms and settings. Errors are ValueErrors naming the argument.
"""

from __future__ import annotations

import math
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest

import opsim
from opsim.material import lattice_across

H = 0.05


def _world(integrator: str = "position-based") -> opsim.World:
    """A world with a plain body and (physical) a material body, moving."""
    w = opsim.World(integrator=integrator, dt=1 / 120, iterations=5)
    w.add_ground()
    w.add_body(opsim.Body.box(counts=(3, 3, 3), spacing=H).translated((0, 0, 0.3)))
    if integrator == "physical":
        bar = opsim.Material(1e5, 0.3, 1000.0).body_box(counts=(6, 3, 3), spacing=H)
        w.add_body(bar.translated((1.0, 0, 0.3)))
        assert w.num_affine_terms > 0
    w.step(3)
    return w


def _state(w: opsim.World) -> dict:
    return {
        "positions": w.positions.copy(),
        "velocities": w.velocities.copy(),
        "num_particles": w.num_particles,
        "num_groups": w.num_groups,
        "stiffness": w.stiffness.copy(),
        "alpha": w.alpha.copy(),
        "bodies": len(w.bodies),
        "affine_terms": w.num_affine_terms,
        "settings": w.settings(),
        "planes": w.planes,
    }


def _assert_unchanged(w: opsim.World, before: dict) -> None:
    after = _state(w)
    for key, value in before.items():
        if isinstance(value, np.ndarray):
            np.testing.assert_array_equal(after[key], value, err_msg=key)
        else:
            assert after[key] == value, key


# --- add_body ---------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "k",
    [np.ones(5), -1.0, float("nan"), np.array([1e4, -1.0] * 13 + [1e4])],
    ids=["wrong-length", "negative", "nan", "one-negative"],
)
def test_add_body_bad_stiffness_leaves_world_unchanged(k):
    w = _world("physical")
    before = _state(w)
    body = opsim.Body.box(counts=(3, 3, 3), spacing=H).translated((0, 2, 0.3))
    body.stiffness_k = k  # a Body is mutable: set after the constructor checked it
    with pytest.raises(ValueError, match="stiffness_k"):
        w.add_body(body)
    _assert_unchanged(w, before)
    with pytest.raises(ValueError, match="stiffness_k"):
        opsim.Body.box(counts=(3, 3, 3), spacing=H, stiffness_k=k)


def test_add_body_plasticity_of_the_wrong_type_is_a_value_error():
    """Observed: AttributeError ('str' object has no attribute 'yield_') at add_body."""
    with pytest.raises(ValueError, match="plasticity"):
        opsim.Body.box(counts=(3, 3, 3), spacing=H, plasticity="soft")
    w = _world()
    before = _state(w)
    body = opsim.Body.box(counts=(3, 3, 3), spacing=H).translated((0, 2, 0.3))
    body.plasticity = "soft"
    with pytest.raises(ValueError, match="plasticity"):
        w.add_body(body)
    _assert_unchanged(w, before)
    with pytest.raises(ValueError, match="plasticity.yield_"):
        opsim.Plasticity(yield_=-0.1)
    body.plasticity = opsim.Plasticity()
    body.plasticity.yield_ = -0.1  # changed after its own check
    with pytest.raises(ValueError, match="plasticity.yield_"):
        w.add_body(body)
    _assert_unchanged(w, before)


def test_add_material_body_with_negative_nu_leaves_world_unchanged():
    """Observed: the body was in the engine (and in world.bodies) when the material refused."""
    w = _world("physical")
    before = _state(w)
    body = opsim.Material(1e5, -0.2).body_box(counts=(6, 3, 3), spacing=H)
    with pytest.raises(ValueError, match="nu"):
        w.add_body(body.translated((0, 2, 0.3)))
    _assert_unchanged(w, before)


@pytest.mark.parametrize("integrator", ["position-based", "physical"])
def test_add_material_body_too_thin_leaves_world_unchanged(integrator):
    w = _world(integrator)
    before = _state(w)
    body = opsim.Material(1e3).body_box(counts=(8, 2, 2), spacing=H)  # 2 particles across
    with pytest.raises(ValueError, match="too coarse"):
        w.add_body(body.translated((0, 2, 0.3)))
    _assert_unchanged(w, before)


@pytest.mark.parametrize("integrator", ["position-based", "physical"])
def test_add_material_body_without_spacing_leaves_world_unchanged(integrator):
    w = _world(integrator)
    before = _state(w)
    box = opsim.Body.box(counts=(4, 3, 3), spacing=H)
    body = opsim.Body.from_points(
        box.positions + [0, 2, 0.3], masses=box.masses, radii=box.radii, group_radius=1.5 * H
    )
    assert body.spacing is None
    opsim.Material(1e3).attach(body)
    with pytest.raises(ValueError, match="spacing"):
        w.add_body(body)
    _assert_unchanged(w, before)


def test_add_material_body_with_unreachable_E_leaves_world_unchanged():
    """Plain OP cannot be stiffer than α = 1 at the world's dt and iterations."""
    w = _world("position-based")
    before = _state(w)
    body = opsim.Material(1e12).body_box(counts=(6, 3, 3), spacing=H)
    with pytest.raises(ValueError, match="E: .* needs alpha"):
        w.add_body(body.translated((0, 2, 0.3)))
    _assert_unchanged(w, before)


def test_add_material_body_with_explicit_groups_leaves_world_unchanged():
    w = _world("physical")
    before = _state(w)
    box = opsim.Body.box(counts=(4, 3, 3), spacing=H)
    body = opsim.Body(
        positions=box.positions + [0, 2, 0.3],
        masses=box.masses,
        radii=box.radii,
        groups=[list(range(box.n))],
        spacing=H,
    )
    opsim.Material(1e5).attach(body)
    with pytest.raises(ValueError, match="groups"):
        w.add_body(body)
    _assert_unchanged(w, before)


@pytest.mark.parametrize("integrator", ["position-based", "physical"])
@pytest.mark.parametrize("mode", ["linear", "quadratic"])
def test_add_material_body_in_a_blended_goal_mode_leaves_world_unchanged(integrator, mode):
    """β > 0 would take β of the calibrated stiffness away (docs/theory.md §6.3)."""
    w = _world(integrator)
    before = _state(w)
    box = opsim.Body.box(counts=(4, 3, 3), spacing=H, mode=mode, beta=0.5)
    body = opsim.Material(1e3).attach(box.translated((0, 2, 0.3)))
    with pytest.raises(ValueError, match="mode: a material calibrates rigid-mode springs"):
        w.add_body(body)
    _assert_unchanged(w, before)


class _CorruptMaterial(opsim.Material):
    """A material whose affine terms the engine refuses (negative metrics): the refusal
    comes after the engine took the body, so only a rollback can undo it."""

    def terms(self, world, body):
        t = super().terms(world, body)
        return replace(t, affine={**t.affine, "metrics": -t.affine["metrics"]})


@pytest.mark.skipif(
    not hasattr(opsim._opsim.World, "snapshot"), reason="the extension has no snapshot yet"
)
def test_add_body_engine_refusal_after_the_body_is_in_is_rolled_back():
    w = _world("physical")
    before = _state(w)
    body = _CorruptMaterial(1e5, 0.3).body_box(counts=(6, 3, 3), spacing=H)
    with pytest.raises(ValueError, match="positive semi-definite"):
        w.add_body(body.translated((0, 2, 0.3)))
    _assert_unchanged(w, before)
    w.step(2)  # the restored engine runs, and a good body still goes in after it
    h = w.add_body(opsim.Material(1e5, 0.3).body_box(counts=(6, 3, 3), spacing=H))
    assert (h.index, w.num_particles) == (2, before["num_particles"] + 6 * 3 * 3)
    assert np.all(np.isfinite(w.positions))


# --- the material's resolution -----------------------------------------------------------------
def test_body_box_across_translation_invariant():
    """Observed: counts (4, 3, 3) were accepted at the origin and refused ("3 particles
    across … need >= 3") once translated by (0, 0.5, 0.2): the extent came out a hair under
    2 spacings and the count was floored."""
    mat = opsim.Material(1e5, 0.25, 1000.0)
    body = mat.body_box(counts=(4, 3, 3), spacing=H)
    moved = body.translated((0, 0.5, 0.2))
    assert lattice_across(body.positions, H) == 3.0
    assert lattice_across(moved.positions, H) == 3.0
    ks, terms = [], []
    for b in (body, moved):
        w = opsim.World(integrator="physical")
        w.add_body(b)
        ks.append(w.stiffness)
        terms.append(w.num_affine_terms)
    np.testing.assert_array_equal(ks[0], ks[1])
    assert terms[0] == terms[1] > 0
    soft = opsim.Material(1e3)  # plain OP reaches it: the same α wherever the body is
    w = opsim.World()
    body, moved = soft.attach(replace(body)), soft.attach(replace(moved))
    handles = [w.add_body(b) for b in (body, moved.translated((3, 0, 0)))]
    alphas = [w.alpha[h.slice] for h in handles]
    np.testing.assert_array_equal(alphas[0], alphas[1])
    assert 0 < alphas[0][0] < 1


def test_lattice_across_keeps_a_fractional_extent():
    x = np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 0.25]])
    assert lattice_across(x, 0.1) == pytest.approx(3.5)


# --- setters ---------------------------------------------------------------------------------
def test_set_stiffness_of_an_unknown_body_names_body():
    """Observed: IndexError (list index out of range)."""
    w = _world("physical")
    before = _state(w)
    with pytest.raises(ValueError, match="body: no body 99"):
        w.set_stiffness(1e3, body=99)
    with pytest.raises(ValueError, match="body"):
        w.set_stiffness(1e3, body=-1)
    other = opsim.World().add_body(opsim.Body.box(counts=(5, 5, 5), spacing=H))
    with pytest.raises(ValueError, match="body: the handle"):
        w.set_stiffness(1e3, body=other)
    with pytest.raises(ValueError, match="k: expected a scalar or 27 values"):
        w.set_stiffness(np.ones(3), body=0)
    with pytest.raises(ValueError, match="k: must be finite and > 0"):
        w.set_stiffness(float("nan"))
    _assert_unchanged(w, before)


@pytest.mark.parametrize(
    "name, value",
    [
        ("damping", "x"),
        ("damping", None),
        ("damping", float("nan")),
        ("damping", -1.0),
        ("dt", "x"),
        ("dt", 0.0),
        ("gravity", "x"),
        ("gravity", (0, 0, float("inf"))),
        ("iterations", math.inf),
        ("iterations", 2.5),
        ("iterations", 1_000_001),
        ("iterations", 2**64),
        ("solver", 3),
        ("solver", "newton"),
        ("integrator", 3),
        ("physical_solver", 3),
        ("acceleration", 3),
        ("threads", 2**63),
        ("threads", -1),
        ("stiffness", "stiff"),
        ("alpha", "x"),
        ("alpha", 1.5),
    ],
)
def test_setter_refusal_names_the_argument_and_changes_nothing(name, value):
    """Observed: "could not convert string to float" (no name), TypeError from the binding for
    ``w.solver = 3``, OverflowError for ``iterations = inf`` and a pool of 2**63 threads that
    never came up."""
    w = _world("physical")
    before = _state(w)
    with pytest.raises(ValueError, match=name if name != "stiffness" else "k"):
        setattr(w, name, value)
    _assert_unchanged(w, before)


@pytest.mark.parametrize(
    "kwargs, name",
    [
        ({"iterations": math.inf}, "iterations"),
        ({"iterations": 10**7}, "iterations"),
        ({"threads": 2**63}, "threads"),
        ({"threads": 1e300}, "threads"),
        ({"damping": "x"}, "damping"),
        ({"solver": 3}, "solver"),
        ({"acceleration": "anderson", "anderson_depth": math.inf}, "anderson_depth"),
        ({"acceleration": "anderson", "anderson_depth": 65}, "anderson_depth"),
        ({"acceleration": "chebyshev", "chebyshev_rho": "a"}, "chebyshev_rho"),
        ({"acceleration": "chebyshev", "chebyshev_rho": 1.0}, "chebyshev_rho"),
    ],
)
def test_world_arguments_name_the_argument(kwargs, name):
    with pytest.raises(ValueError, match=name):
        opsim.World(**kwargs)


def test_huge_step_and_solve_arguments_name_the_argument():
    """Observed: OverflowError ("Python int too large to convert to C long")."""
    w = _world("physical")
    before = _state(w)
    for n in (2**63, math.inf, -1, 1.5):
        with pytest.raises(ValueError, match="n: "):
            w.step(n)
    for kw, name in [
        ({"max_iterations": math.inf}, "max_iterations"),
        ({"max_iterations": 10**9}, "max_iterations"),
        ({"tol": "x"}, "tol"),
        ({"tol": -1.0}, "tol"),
        ({"solver": 3}, "solver"),
        ({"anderson_depth": 2**70}, "anderson_depth"),
        ({"probe": [0.5]}, "probe"),
        ({"probe": [10**6]}, "probe"),
    ]:
        with pytest.raises(ValueError, match=name):
            w.solve_static(**kw)
    for call, name in [
        (lambda: w.set_threads(2**63), "threads"),
        (lambda: w.add_plane(friction="x"), "friction"),
        (lambda: w.add_plane(friction=-1.0), "friction"),
        (lambda: w.add_plane(offset=float("nan")), "offset"),
        (lambda: w.add_ground(height="x"), "height"),
        (lambda: w.set_acceleration("chebyshev", chebyshev_rho=2.0), "chebyshev_rho"),
    ]:
        with pytest.raises(ValueError, match=name):
            call()
    _assert_unchanged(w, before)


def test_body_box_counts_whose_product_wraps_are_refused():
    """Observed: MemoryError; the int64 product 2**33 · 2**31 wraps to 0 and passed the
    particle-count check."""
    with pytest.raises(ValueError, match="counts: .* too many"):
        opsim.Body.box(counts=(2**33, 2**31, 1), spacing=0.1)
    with pytest.raises(ValueError, match="spacing: .* too many"):
        opsim.Body.box(size=(1e300, 1.0, 1.0), spacing=1e-10)
    with pytest.raises(ValueError, match="counts"):
        opsim.Body.box(counts=(2.5, 3, 3), spacing=0.1)


# --- materials on bodies already in the world ---------------------------------------------------
def test_configure_with_unreachable_E_leaves_world_unchanged():
    """The viewer sets a material on bodies already in the world: a refusal keeps what the body
    had."""
    w = _world("position-based")
    a = w.alpha
    a[:] = 0.4
    w.alpha = a
    before = _state(w)
    with pytest.raises(ValueError, match="E: .* needs alpha"):
        opsim.Material(1e12).configure(w, w.bodies[0])
    _assert_unchanged(w, before)


def test_material_terms_for_another_integrator_are_refused():
    w = _world("physical")
    terms = opsim.Material(1e5, 0.3).terms(w, w.bodies[1])
    plain = _world("position-based")
    before = _state(plain)
    with pytest.raises(ValueError, match="physical integrator"):
        plain.set_material_terms(0, terms)
    with pytest.raises(ValueError, match="terms: expected"):
        plain.set_material_terms(0, {"alpha": 0.5})
    _assert_unchanged(plain, before)


def test_material_terms_of_a_handle_match_those_of_the_body():
    """What a material computes for a body about to be added (from a scratch world) and for
    the same body once in the world are the same numbers."""
    w = opsim.World(integrator="physical")
    w.add_body(opsim.Body.box(counts=(3, 3, 3), spacing=H).translated((0, 0, 2)))
    mat = opsim.Material(1e5, 0.3)
    body = mat.body_box(counts=(6, 3, 3), spacing=H)
    fresh = mat.terms(w, body)
    placed = mat.terms(w, w.add_body(body))
    assert fresh.stiffness == placed.stiffness
    for key in ("groups", "metrics", "b"):
        np.testing.assert_array_equal(fresh.affine[key], placed.affine[key])
    assert fresh.affine["kinds"] == placed.affine["kinds"]


# --- settings --------------------------------------------------------------------------------
def test_settings_rebuild_an_equal_world():
    w = opsim.World(
        dt=0.004,
        iterations=7,
        gravity=(0, 1, -3),
        damping=0.5,
        solver="gauss-seidel",
        threads=2,
        integrator="physical",
        physical_solver="jacobi",
        acceleration="chebyshev",
        chebyshev_rho=0.8,
    )
    s = w.settings()
    assert opsim.World(**s).settings() == s
    assert s["threads"] == 2 and s["acceleration"] == "chebyshev" and s["chebyshev_rho"] == 0.8


# --- packaging ---------------------------------------------------------------------------------
def test_import_opsim_imports_no_calibration_and_no_dask():
    code = (
        "import sys, opsim; opsim.Material(1e5).body_box(counts=(6, 3, 3), spacing=0.01); "
        "print([m for m in sys.modules if 'calibration' in m or m.split('.')[0] in "
        "('dask', 'distributed')])"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_one_material_class_for_fem_and_particles():
    from opsim import fem

    assert fem.Material is opsim.Material
    assert set(opsim.material.CORRECTIONS) >= {"19/full", "27/full"}  # the stored data ships
