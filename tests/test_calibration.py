"""Calibration: estimators, the homogenised energy, the identification, OP against FEM."""

import numpy as np
import pytest

import opsim
from opsim.calibration import op_side
from opsim.calibration.fem_side import fem_measurements
from opsim.calibration.identify import identify
from opsim.calibration.specimen import Specimen
from opsim.calibration.study import errors, evaluate_case
from opsim.material import formulation as fm

# --------------------------------------------------------------------------- estimators


def test_frequency_of_a_known_damped_sinusoid():
    t = np.arange(0, 4.0, 1e-3)
    y = 0.3 * np.exp(-0.4 * t) * np.cos(2 * np.pi * 2.37 * t + 0.7) + 0.05
    est = op_side.estimate_frequency(t, y)
    assert est.f == pytest.approx(2.37, rel=1e-6)
    assert est.decay == pytest.approx(0.4, rel=1e-4)
    assert est.f_fft == pytest.approx(2.37, rel=5e-3)
    assert est.f_zero == pytest.approx(2.37, rel=2e-2)


def test_frequency_estimator_rejects_bad_signals():
    with pytest.raises(ValueError, match="constant"):
        op_side.estimate_frequency(np.arange(100.0), np.ones(100))
    with pytest.raises(ValueError, match="16 samples"):
        op_side.estimate_frequency(np.arange(5.0), np.arange(5.0))
    with pytest.raises(ValueError, match="uniformly"):
        op_side.estimate_frequency(
            np.r_[0.0, np.cumsum(np.linspace(1, 2, 99))], np.sin(np.arange(100))
        )


def test_implicit_euler_frequency_undoes_the_discretisation():
    # implicit Euler on x'' = -w² x: the discrete oscillation is atan(w dt)/dt, damped
    w, dt = 2 * np.pi * 3.0, 1 / 50
    A = np.linalg.inv(np.array([[1.0, -dt], [w * w * dt, 1.0]]))
    s = np.array([1.0, 0.0])
    xs = []
    for _ in range(400):
        s = A @ s
        xs.append(s[0])
    t = dt * np.arange(1, 401)
    f_d = op_side.estimate_frequency(t, np.array(xs)).f
    assert f_d == pytest.approx(np.arctan(w * dt) / (2 * np.pi * dt), rel=1e-5)
    assert op_side.implicit_euler_frequency(f_d, dt) == pytest.approx(3.0, rel=1e-5)


def test_effective_poisson_and_rotation_of_exact_fields():
    x = np.random.default_rng(0).uniform(0, 1, (300, 3)) * [4.0, 1.0, 0.5]
    for nu in (0.0, 0.25, 0.4):
        u = 1e-3 * np.c_[x[:, 0], -nu * x[:, 1], -nu * x[:, 2]] + [0.1, -0.2, 0.3]
        assert op_side.effective_poisson(x, u) == pytest.approx(nu, abs=1e-12)
    th = 2e-4
    c = x.mean(axis=0)
    y, z = x[:, 1] - c[1], x[:, 2] - c[2]
    u = np.c_[np.zeros(len(x)), -th * z, th * y]
    assert op_side.tip_rotation(x, u) == pytest.approx(th, rel=1e-12)


# --------------------------------------------------------------------------- the formulation


def _free_world(material, counts=(6, 5, 4), h=0.01):
    w = opsim.World(integrator="physical", gravity=(0.0, 0.0, 0.0))
    handle = w.add_body(material.body_box(counts=counts, spacing=h))
    return w, handle


@pytest.mark.parametrize("nu", [0.0, 0.3])
def test_uniform_strain_energy_is_the_continuum_energy_up_to_the_surface(nu):
    """With the frame-tied surface completion and the volume term, a uniform small strain ε
    stores (μ |ε|² + λ/2 (tr ε)²) per unit volume in the whole body, surface groups included;
    the default completion (free rotations) restores part of it; without completion the
    surface layer is soft."""
    E = 1e5
    lam, mu = fm.lame(E, nu)
    eps = 1e-5 * np.array([[1.0, 0.3, -0.2], [0.3, -0.5, 0.4], [-0.2, 0.4, 0.8]])
    W = mu * np.sum(eps * eps) + 0.5 * lam * np.trace(eps) ** 2
    energies = {}
    for surface in ("frame", "full", "none"):
        w, h = _free_world(opsim.Material(E, nu, 1000.0, surface=surface, corrections=(1, 1)))
        x0 = w.rest_positions
        w.positions = x0 @ (np.eye(3) + eps).T
        V = len(x0) * 0.01**3
        energies[surface] = w.energy() / (W * V)
    assert energies["frame"] == pytest.approx(1.0, abs=1e-6)
    assert energies["none"] < energies["full"] < 1.0
    assert energies["none"] < 0.9


def test_interior_group_is_the_homogenised_prediction():
    """An interior 27-member group: Q = J I with J = 18 m h² and k J n_p = 2 μ."""
    h, m = 0.01, 1000 * 0.01**3
    assert fm.stencil_size(1.75 * h, h) == 27
    assert fm.interior_moment(1.75 * h, h, m) == pytest.approx(18 * m * h * h)
    assert fm.stencil_size(1.0001 * h, h) == 7
    k = fm.spring_stiffness(1e4, h, 1.75 * h, 1000)
    assert k * 18 * m * h * h / h**3 == pytest.approx(2e4)


def test_fit_weights_reproduce_affine_motion():
    rng = np.random.default_rng(3)
    p = np.array([[i, j, k] for i in (-1, 0, 1) for j in (0, 1) for k in (-1, 0, 1)], float)
    m = rng.uniform(0.5, 2, len(p))
    A = np.eye(3) + 0.1 * rng.standard_normal((3, 3))
    for b in (fm.centroid_fit_weights(p - m @ p / m.sum(), m), fm.centre_fit_weights(p, m)):
        assert np.abs(b.sum(axis=0)).max() < 1e-12
        F = (p @ A.T + [1.0, 2.0, 3.0]).T @ b
        assert np.abs(F - A).max() < 1e-12


# --------------------------------------------------------------------------- OP side


SPEC = Specimen((12, 3, 3), 0.01)


def test_colored_stiffness_equals_the_dense_hessian_and_the_static_solve():
    mat = opsim.Material(1e5, 0.25, 1000.0, corrections=(1, 1))
    w, _ = op_side.build_world(SPEC, mat)
    K = op_side.sparse_stiffness(w, SPEC.spacing, SPEC.group_radius).toarray()
    Kd = op_side.linear_stiffness(w)
    free = np.repeat(~np.asarray(w.pinned), 3)
    sub = np.ix_(free, free)
    assert np.abs(K[sub] - Kd[sub]).max() < 1e-6 * np.abs(Kd).max()
    # the engine's static solve (local-global) and the linear solve agree at small load
    g = op_side.static_gravity(w, SPEC, 1e-3)
    f = np.zeros((w.num_particles, 3))
    f[:, 2] = -1e-3 * w.masses
    u = op_side.solve_linear(K, f, np.asarray(w.pinned))
    tip = SPEC.layer(-1)
    assert -u[tip, 2].mean() == pytest.approx(g["deflection"], rel=1e-4)


def test_identification_recovers_known_factors():
    """A synthetic target made by OP itself with (c_μ, c_λ) = (1.12, 0.85) is identified."""
    E, nu = 3e4, 0.3
    truth = op_side.op_measurements(
        SPEC,
        opsim.Material(E, nu, 800.0, corrections=(1.12, 0.85)),
        which=("gravity_deflection", "frequency_hz", "nu_eff"),
        engine_static=False,
    )
    r = identify(SPEC, E, nu, 800.0, reference=truth)
    assert r.converged
    assert r.c_mu == pytest.approx(1.12, rel=1e-4)
    assert r.c_lam == pytest.approx(0.85, rel=1e-3)
    # deflection ~ 1/stiffness, frequency ~ sqrt(stiffness)
    s = r.sensitivity
    assert s["gravity_deflection"]["c_mu"] + s["gravity_deflection"]["c_lam"] == pytest.approx(
        -1.0, abs=1e-3
    )
    assert s["frequency_hz"]["c_mu"] + s["frequency_hz"]["c_lam"] == pytest.approx(0.5, abs=1e-3)


def test_calibrated_material_matches_fem(tmp_path):
    """OP through opsim.Material (identified corrections) against quadratic FEM on the same
    solid: bending deflection and frequency within 5 %, ν_eff within 0.05."""
    case = {
        "E": 2e5,
        "nu": 0.25,
        "density": 1000.0,
        "counts": [18, 3, 3],
        "spacing": 0.01,
        "fem_resolution": 4,
    }
    r = evaluate_case(case, cache_dir=str(tmp_path))
    e = r["error"]
    assert abs(e["gravity_deflection"]) < 0.05
    assert abs(e["frequency_hz"]) < 0.05
    assert abs(e["tip_deflection"]) < 0.10
    assert abs(r["nu_target_error"]) < 0.05
    # the FEM results came from the cache the second time, unchanged
    again = fem_measurements(
        SPEC.__class__((18, 3, 3), 0.01), 2e5, 0.25, 1000.0, resolution=4, cache_dir=str(tmp_path)
    )
    assert again["gravity_deflection"] == r["fem"]["gravity_deflection"]


def test_physical_stiffness_does_not_depend_on_iterations_or_dt():
    """Steady sag of the calibrated body by time stepping: iterations 20 → 200 within 2 %,
    dt 1/30 → 1/240 within 5 % (the steady state is the static equilibrium)."""
    mat = opsim.Material(1e5, 0.25, 1000.0)
    tip = SPEC.layer(-1)

    def sag(iterations, dt):
        w, _ = op_side.build_world(
            SPEC, mat, gravity=9.81, dt=dt, iterations=iterations, damping=8.0
        )
        x0 = w.positions
        w.step(int(round(2.5 / dt)))
        return float(-(w.positions - x0)[tip, 2].mean())

    ref = sag(20, 1 / 60)
    assert sag(200, 1 / 60) == pytest.approx(ref, rel=0.02)
    assert sag(20, 1 / 30) == pytest.approx(ref, rel=0.05)
    assert sag(20, 1 / 240) == pytest.approx(ref, rel=0.05)


# --------------------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    "kw, match",
    [
        ({"E": 0.0}, "E: Young"),
        ({"E": -1.0}, "E: Young"),
        ({"E": 1e5, "nu": 0.5}, "nu:"),
        ({"E": 1e5, "nu": -1.0}, "nu:"),
        ({"E": float("nan")}, "E: must be finite"),
        ({"E": 1e5, "density": -1.0}, "density"),
    ],
)
def test_material_rejects_bad_constants(kw, match):
    with pytest.raises(ValueError, match=match):
        opsim.Material(**kw)


def test_material_without_density_builds_no_body():
    """Density 0 (no inertia) is a material for the FEM reference's static analyses; a body
    of it would have no mass."""
    mat = opsim.Material(1e5, 0.25, density=0.0)
    assert mat.lame == pytest.approx((1e5 * 0.25 / (1.25 * 0.5), 1e5 / 2.5))
    with pytest.raises(ValueError, match="density"):
        mat.body_box(counts=(6, 3, 3), spacing=0.01)


def test_too_coarse_resolution_is_an_error():
    with pytest.raises(ValueError, match="resolution: only 2 particle"):
        Specimen((12, 2, 2), 0.01)
    with pytest.raises(ValueError, match="too coarse"):
        opsim.Material(1e5, 0.2).physical_parameters(0.01, across=2)


def test_errors_helper():
    e = errors(
        {"gravity_deflection": 1.1, "nu_eff": 0.27}, {"gravity_deflection": 1.0, "nu_eff": 0.25}
    )
    assert e["gravity_deflection"] == pytest.approx(0.1)
    assert e["nu_eff"] == pytest.approx(0.02)


@pytest.mark.parametrize("surface", ["full", "frame"])
def test_gradient_with_affine_terms_matches_finite_differences(surface):
    """Every rotation is at its exact optimum (a term's own, or the frame's joint equilibrium
    with its terms), so the analytic gradient is the energy's derivative."""
    mat = opsim.Material(1e5, 0.3, 1000.0, surface=surface, corrections=(1, 1))
    w, _ = _free_world(mat, counts=(4, 3, 3))
    rng = np.random.default_rng(7)
    x = w.rest_positions + 2e-3 * rng.standard_normal((w.num_particles, 3))
    w.positions = x
    _, g = w.energy_gradient()
    d = rng.standard_normal(x.shape)
    eps = 1e-7
    w.positions = x + eps * d
    ep = w.energy()
    w.positions = x - eps * d
    em = w.energy()
    assert (ep - em) / (2 * eps) == pytest.approx(np.sum(g * d), rel=1e-6)


def test_bad_affine_terms_are_errors_not_crashes():
    w, _ = _free_world(opsim.Material(1e5, 0.0, 1000.0, corrections=(1, 1)), counts=(3, 3, 3))
    n = w.num_particles
    off, _ = w.group_structure()
    size = int(off[1] - off[0])
    eye = np.eye(3)[None]
    with pytest.raises(ValueError, match="group 999"):
        w._w.set_affine_terms([999], ["rotation"], eye, np.zeros((size, 3)))
    with pytest.raises(ValueError, match="unknown affine term"):
        w._w.set_affine_terms([0], ["bulk"], eye, np.zeros((size, 3)))
    with pytest.raises(ValueError, match="Σ b = 0"):
        w._w.set_affine_terms([0], ["volume"], eye, np.ones((size, 3)))
    with pytest.raises(ValueError, match="positive semi-definite"):
        w._w.set_affine_terms([0], ["rotation"], -eye, np.zeros((size, 3)))
    assert n == w.num_particles and np.isfinite(w.energy())


def test_material_docstring_example_runs():
    import doctest

    from opsim.material import material

    r = doctest.testmod(material)
    assert r.attempted > 0 and r.failed == 0
