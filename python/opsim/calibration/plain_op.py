"""Plain OP (``World(integrator="position-based")``): stiffness α, iterations n, Δt → E.

Plain Oriented Particles / Shape Matching [SM05, OP11] has no material constant: how stiff a
body looks depends on the per-particle stiffness α (``world.alpha``), the Jacobi rounds per
step n (``world.iterations``) and the time step Δt. This module gives the number: the Young's
modulus E_eff of the linear-elastic (ν = 0) solid whose static sag under gravity equals the
steady-state sag of the plain-OP body, as a closed form (:func:`effective_modulus`), its
inverse (:func:`alpha_for`, used by :class:`opsim.Material` for the position-based integrator)
and the measurement behind it (:func:`measure_effective_modulus`).

Why E ∝ n α / Δt²
-----------------
A step predicts x_p = x + Δt v + Δt² g, runs n rounds x_i ← x_i + α Σ_k w_k (g_ik − x_i) with
w_k = 1/max_{j∈k} n_j (``docs/engine.md``), and sets v = (x − x_start)/Δt (then damping).
Since Σ_k w_k m_i (g_ik − x_i) = −∂E_w/∂x_i, with E_w the spring-frame energy of
``THEORY.md`` §6 at group stiffness w_k, one round is the gradient step x ← x − α M⁻¹∇E_w.
A steady state has v = 0 after the step, so it is a fixed point of one step entered at rest
(whatever the damping); linearised, with B = I − α M⁻¹K_w (K_w the Hessian of E_w),

    u = Bⁿ (u + Δt² g)   ⇔   (I − Bⁿ) u = Bⁿ Δt² g.

Mode by mode (eigenvalue λ = α w κ of α M⁻¹K_w), 1 − (1 − λ)ⁿ ≈ n λ for the slow modes that a
static load excites, so u ≈ (n α K_w / Δt²)⁻¹ M g: the static problem of the spring-frame
energy with k_k = n α w_k / Δt². By §6 (E = k J n_p, w = 1/N_g in the interior):

    E = c · n α J n_p / (N_g Δt²),

J the interior second moment (:func:`opsim.calibration.formulation.interior_moment`; 18 m h²
for the 27-member default), n_p = 1/h³, N_g the interior stencil size, and c the measured
surface factor below (1 in the interior of a large body). Δt only scales the load Δt² g, so
E ∝ 1/Δt² exactly. The saturating 1 − (1 − α)ⁿ of one round's contraction concerns modes with
λ ~ 1, one group wide, whose share of a static deflection is negligible; for the bending mode
n λ₁ = (ω₁ Δt)², ω₁ its angular frequency, at most 1e-3 on the grid below.

Measurement
-----------
A cantilever of 24 × 4 × 4 particles (h = 0.01 m, ρ = 1000 kg/m³, point particles, rigid
mode, Jacobi), first x layer pinned. Plain-OP side: the steady state's tip sag (−mean u_z of the
tip layer), as the exact small-load fixed point above, with ∂S/∂x of the engine's own step by
central differences (:func:`_fixed_point_deflection`); checked by damped time stepping at
8 grid points (damping 2 ω₁, small g, until the tip moves < 1e-7 of its sag per e-folding
time), which agreed to ≤ 1e-6. FEM side: :func:`opsim.fem.cantilever`, P2 tetrahedra, ν = 0,
the cell-union solid of :meth:`Specimen.fem_domain` clamped on the pinned layer's centre
plane, read with the same estimator at the tip layer's rest positions (the x_max face average
is 2.9 % larger and is returned too); linear FEM scales as 1/E, so E_eff = δ_FEM(1 Pa) / δ_OP.
FEM resolution 4 vs 8 elements across: 6e-5 apart.

Results on the grid α ∈ {0.01, 0.03, 0.1, 0.3, 0.6, 1}, n ∈ {1, 5, 10, 20, 50},
Δt ∈ {1/30, 1/60, 1/120, 1/240} s (120 points): E_eff / (n α J n_p / (N_g Δt²)) lies in
0.552905–0.553089. It does not depend on Δt (to 5e-9) and is linear in n and α to 3.3e-4 (the
residual grows with n α, ≈ 0.4 (ω₁ Δt)²): no saturation. c = 0.553 is the spring-frame model's
own bending softness at a 4-particle section (§6: truncated surface groups), not a plain-OP
effect: plain OP's steady state equals the physical solver's static solve with
k = n α / (N_g Δt²) and no surface completion (checked to 3e-7 at small n α).

Surface factor c(N_g, a) for cantilevers 6a × a × a (α = 1, Δt = 1/60; n = 1 fixed point,
n = 20 stepping at a = 8), :data:`BENDING_FACTOR`:

    a            3         4         5         6         8
    7 members    1.142721  1.099445  1.071184  1.052726  1.031553
    19 members   0.645425  0.704719  0.746676  0.778268  0.822777
    27 members   0.478044  0.552912  0.609719  0.654363  0.719580

(7-member groups are stiffer than homogenisation: their surface groups get w_k = 1/6 > 1/7.)
Fitted, with c → 1 for a thick body (:data:`FIT`):

    c = 1 + p1/a + p2/a² + p3/a³      (p1, p2, p3) = (−0.011475, 2.604509, −3.857754)   7
                                                     (−1.726942, 2.767111, −2.332596)  19
                                                     (−2.842964, 5.390162, −4.677361)  27

Relative error of the closed form, measured E / formula − 1:

    (α, n, Δt) grid, 27 members, a = 4          −2.8e-4 … +5.1e-5   (120 points)
      n = 1: −2.8e-4 … −2.7e-4;  n = 10: … −2.1e-4;  n = 50: … +5.1e-5
    surface fit, 7 / 19 / 27 members, a = 3–8   ≤ 1.7e-4 / 6.1e-5 / 2.7e-4
    time-stepped steady states (8 grid points)  −2.8e-4 … +5.1e-5
    all measurements                            ≤ 2.8e-4  (FIT["max_rel_error"] = 3e-4)

Validity
--------
* Jacobi solver, point particles (``oriented=False``), rigid goal mode, small loads.
* The surface factor was measured on 6:1 cantilevers; shorter bodies are softer (root
  compliance): at a = 3, c = 0.421 at 2:1 and 0.458 at 4:1 against 0.478 at 6:1.
* Bodies whose lowest mode spans few steps are stiffer than the formula, by ≈ 0.4 (ω₁ Δt)²:
  +4.5 % for a 6 × 3 × 3 bar at α = 1, n = 50, Δt = 1/60 s ((ω₁Δt)² ≈ 0.1), +0.27 % for
  12 × 3 × 3. Keep a bending period above ~120 steps for 0.1 %.
* α ≤ 1 caps the modulus at c n J n_p / (N_g Δt²); :func:`alpha_for` says which n or Δt
  reaches a stiffer target (or use the physical integrator, whose stiffness does not depend on
  n or Δt).

References
----------
* [SM05] Müller, Heidelberger, Teschner, Gross. Meshless deformations based on shape
  matching. SIGGRAPH 2005.
* [OP11] Müller, Chentanez. Solid simulation with oriented particles. ACM TOG 30(4), 2011.
* ``THEORY.md`` §6 (the spring-frame energy and its homogenisation).
"""

from __future__ import annotations

import functools
import math
import time

import numpy as np

from .._validate import finite
from . import formulation as fm
from .specimen import MIN_ACROSS, Specimen

__all__ = [
    "BENDING_FACTOR",
    "FIT",
    "bending_factor",
    "effective_modulus",
    "alpha_for",
    "measure_effective_modulus",
]

#: Measured surface factor c = E_eff / (n α J n_p / (N_g Δt²)) of plain-OP cantilevers
#: (6a × a × a particles, first layer pinned, ν = 0 FEM on the cell union), by interior
#: stencil size N_g: rows (a particles across, c). α = 1, Δt = 1/60 s; n = 1 (fixed point) for
#: a ≤ 6, n = 20 (time stepping) for a = 8.
BENDING_FACTOR: dict[int, tuple] = {
    7: ((3, 1.142721), (4, 1.099445), (5, 1.071184), (6, 1.052726), (8, 1.031553)),
    19: ((3, 0.645425), (4, 0.704719), (5, 0.746676), (6, 0.778268), (8, 0.822777)),
    27: ((3, 0.478044), (4, 0.552912), (5, 0.609719), (6, 0.654363), (8, 0.719580)),
}

#: The fitted closed form and its measured error (see the module docstring).
FIT: dict = {
    "formula": "E = c(N_g, a) * n * alpha * J * n_p / (N_g * dt^2), "
    "c = 1 + p1/a + p2/a^2 + p3/a^3 (c = 1 for across=None)",
    # (p1, p2, p3) by stencil size, least squares over BENDING_FACTOR (a = 3..8)
    "bending_fit": {
        7: (-0.011475, 2.604509, -3.857754),
        19: (-1.726942, 2.767111, -2.332596),
        27: (-2.842964, 5.390162, -4.677361),
    },
    # |E_measured / E_formula − 1|, largest over all measurements (grid, stencils, stepping)
    "max_rel_error": 3.0e-4,
    "grid_max_rel_error": 2.8e-4,
    "bending_fit_max_rel_error": 2.7e-4,
}

_GRAVITY = 1e-3  # m/s², for the FEM side and the finite-difference load (linear: rescaled)


# ------------------------------------------------------------------ validation
def _positive(v, name: str, unit: str) -> float:
    x = finite(v, name)
    if x <= 0:
        raise ValueError(f"{name}: must be > 0 {unit}, got {v!r}")
    return x


def _iterations(v) -> int:
    try:
        ok = int(v) == v and int(v) >= 1
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise ValueError(f"iterations: must be an integer >= 1, got {v!r}")
    return int(v)


def _alpha(v) -> float:
    a = finite(v, "alpha")
    if not 0.0 <= a <= 1.0:
        raise ValueError(f"alpha: plain OP's stiffness must lie in [0, 1], got {v!r}")
    return a


def _stencil(spacing, group_radius):
    """(h, r, members N_g, j = J / (m h²)) of an interior group of a cubic lattice."""
    h = _positive(spacing, "spacing", "m")
    r = 1.75 * h if group_radius is None else finite(group_radius, "group_radius")
    if r < h * (1 - 1e-9):
        raise ValueError(
            f"group_radius: must be at least the spacing ({h:g} m) to link neighbours, "
            f"got {group_radius!r}"
        )
    r = max(r, h * (1 + 1e-6))
    members = fm.stencil_size(r, h)
    j = fm.interior_moment(r, h, 1.0) / h**2
    return h, r, members, j


def _across(across):
    if across is None:
        return None
    a = finite(across, "across")
    if a < MIN_ACROSS:
        raise ValueError(
            f"across: {a:g} particle(s) through the thinnest side is too coarse to calibrate "
            f"(need >= {MIN_ACROSS})"
        )
    return a


# ------------------------------------------------------------------ closed form
def bending_factor(members: int, across: float | None) -> float:
    """Surface factor c(members, across) = 1 + p1/a + p2/a² + p3/a³ (:data:`FIT`), fitted to
    the measured :data:`BENDING_FACTOR` (a = 3..8, within 2.7e-4) and tending to 1, the
    homogenised interior, for thick bodies. ``across=None`` (the interior of a large body) and
    stencils without measurements (other than 7, 19, 27 members) give 1."""
    if across is None:
        return 1.0
    coef = FIT["bending_fit"].get(int(members))
    if coef is None:
        return 1.0
    x = 1.0 / float(across)
    p1, p2, p3 = coef
    return float(1.0 + x * (p1 + x * (p2 + x * p3)))


def _base(h, members, j, dt, n, density):
    """n J n_p / (N_g Δt²) per unit α (Pa): the homogenised modulus of stiffness k = n w/Δt²."""
    return n * j * density * h**2 / (members * dt**2)


def effective_modulus(
    alpha, *, spacing, dt, iterations, group_radius=None, density=1000.0, across=None
) -> float:
    """Young's modulus (Pa) that plain OP with stiffness ``alpha``, ``iterations`` Jacobi rounds
    per step and time step ``dt`` (s) gives a cubic-lattice body of ``spacing`` (m), groups of
    ``group_radius`` (m, default 1.75 × spacing) and ``density`` (kg/m³):

        E = c(N_g, across) · n α J n_p / (N_g Δt²)

    (the module docstring derives and measures it). ``across``: particles through the body's
    thinnest side, for the measured surface factor c; None gives the interior (c = 1).
    """
    a = _alpha(alpha)
    d = _positive(dt, "dt", "s")
    n = _iterations(iterations)
    rho = _positive(density, "density", "kg/m³")
    h, _, members, j = _stencil(spacing, group_radius)
    c = bending_factor(members, _across(across))
    return float(c * a * _base(h, members, j, d, n, rho))


def alpha_for(
    E, *, spacing, dt, iterations, group_radius=None, density=1000.0, across=None
) -> tuple[float, dict]:
    """The stiffness α that gives Young's modulus ``E`` (Pa) at ``dt`` and ``iterations``
    (inverse of :func:`effective_modulus`). Returns (α, info).

    ValueError when E ≤ 0, or when E needs α > 1 (plain OP cannot be stiffer than α = 1 at
    that n and Δt: the message gives the iterations or the time step that would reach it).
    """
    E = finite(E, "E")
    if E <= 0:
        raise ValueError(f"E: Young's modulus must be > 0 Pa, got {E!r}")
    d = _positive(dt, "dt", "s")
    n = _iterations(iterations)
    rho = _positive(density, "density", "kg/m³")
    h, r, members, j = _stencil(spacing, group_radius)
    acr = _across(across)
    c = bending_factor(members, acr)
    e1 = c * _base(h, members, j, d, n, rho)  # E at α = 1
    alpha = E / e1
    info = {
        "E": E,
        "E_max": e1,
        "bending_factor": c,
        "members": members,
        "J": j * rho * h**5,
        "iterations": n,
        "dt": d,
        "group_radius": r,
        "across": acr,
        "formula": "E = c n alpha J n_p / (N_g dt^2)",
    }
    if alpha > 1.0 + 1e-12:
        n_need = math.ceil(n * alpha * (1 - 1e-12))
        dt_need = d / math.sqrt(alpha)
        raise ValueError(
            f"E: {E:g} Pa needs alpha = {alpha:.3g} > 1 at iterations={n}, dt={d:g} s "
            f"(plain OP reaches at most {e1:.4g} Pa there); use iterations >= {n_need}, "
            f"or dt <= {dt_need:.4g} s, or the physical integrator"
        )
    return float(min(alpha, 1.0)), info


# ------------------------------------------------------------------ measurement
def _op_world(
    spec: Specimen,
    alpha: float,
    dt: float,
    n: int,
    density: float,
    damping: float = 0.0,
    g: float = 0.0,
):
    from ..body import Body
    from ..world import World

    body = Body.box(
        counts=spec.counts,
        spacing=spec.spacing,
        density=density,
        group_radius=spec.group_radius,
        oriented=False,
    )
    body.pin(spec.layer(0))
    world = World(dt=dt, iterations=n, gravity=(0.0, 0.0, -g), damping=damping, threads=1)
    world.add_body(body)
    a = world.alpha
    a[:] = alpha
    world.alpha = a
    return world


def _fixed_point_deflection(world, spec: Specimen, eps: float | None = None) -> dict:
    """Small-load steady state of plain OP, from the engine's own step.

    A steady state has v = 0 after the step, so it is a fixed point x = S_g(x) of one step
    entered with zero velocity (whatever the damping). Linearised about the rest state:
    (I − ∂S/∂x) u = S_g(x₀) − x₀, with ∂S/∂x by central differences of ``world.step`` (one
    step per column and sign) and the right side from one step with ±g. Returns the tip
    deflection per unit g (s²·m/s² → m per m/s²) and the displacement field per unit g."""
    x0 = np.asarray(world.rest_positions, float).copy()
    free = np.where(~np.asarray(world.pinned))[0]
    if 3 * len(free) > 8000:
        raise ValueError(
            f"counts: {len(free)} free particles is too many for the dense fixed-point "
            "solve (at most ~2600); use method='stepping' or a smaller bar"
        )
    zero = np.zeros_like(x0)
    if eps is None:
        eps = 1e-3 * spec.spacing

    def step(x):
        world.positions = x
        world.velocities = zero
        world.step(1)
        return np.asarray(world.positions, float)

    g = _GRAVITY
    world.gravity = (0.0, 0.0, -g)
    bp = step(x0) - x0
    world.gravity = (0.0, 0.0, g)
    bm = step(x0) - x0
    world.gravity = (0.0, 0.0, 0.0)
    b = (0.5 * (bp - bm) / g)[free].ravel()
    nf = 3 * len(free)
    jac = np.empty((nf, nf))
    for col in range(nf):
        i, c = free[col // 3], col % 3
        xp = x0.copy()
        xp[i, c] += eps
        sp = step(xp)
        xp[i, c] -= 2 * eps
        sm = step(xp)
        jac[:, col] = ((sp - sm)[free] / (2 * eps)).ravel()
    u = np.linalg.solve(np.eye(nf) - jac, b)
    U = np.zeros_like(x0)
    U[free] = u.reshape(-1, 3)
    world.positions = x0
    world.velocities = zero
    tip = spec.layer(-1)
    # contraction of the slowest (bending) mode per step: Rayleigh quotient of ∂S/∂x at the
    # sag shape (≈ the first mode), 1 − μ ≈ n λ₁
    mu = float(u @ (jac @ u) / (u @ u))
    return {"compliance": float(-U[tip, 2].mean()), "u_per_g": U, "mu_max": float(mu)}


def _stepping_deflection(
    spec: Specimen,
    alpha,
    dt,
    n,
    density,
    E_guess,
    *,
    tol=1e-7,
    max_steps=400_000,
    sag_fraction=1e-4,
) -> dict:
    """Steady state by stepping: gravity g small (tip sag ≈ ``sag_fraction`` of the length for
    the modulus ``E_guess``), velocity damping near critical for the bending mode
    (k_d Δt = 2 ω₁Δt, ω₁ from Euler–Bernoulli with ``E_guess``), until the tip moves by less than
    ``tol`` × its sag over one e-folding time of that mode."""
    h = spec.spacing
    nx, _, nz = spec.counts
    L = (nx - 0.5) * h
    t = nz * h
    EI_rhoA = E_guess * t * t / 12.0 / density
    om = 1.875**2 * math.sqrt(EI_rhoA) / L**2
    w_dt = om * dt
    damping = min(2.0 * w_dt, 0.9) / dt
    # Euler–Bernoulli sag under its weight: ρ g A L⁴ / (8 E I)
    g = sag_fraction * L * 8.0 * E_guess * t * t / 12.0 / (density * L**4)
    world = _op_world(spec, alpha, dt, n, density, damping=damping, g=g)
    tip = spec.layer(-1)
    x0 = np.asarray(world.rest_positions, float)
    window = max(1, int(math.ceil(1.0 / max(w_dt, 1e-12))))
    prev = None
    steps = 0
    t0 = time.perf_counter()
    d = float("nan")
    converged = False
    while steps < max_steps:
        world.step(window)
        steps += window
        d = float(-(np.asarray(world.positions)[tip, 2] - x0[tip, 2]).mean())
        if prev is not None and abs(d - prev) < tol * abs(d):
            converged = True
            break
        prev = d
    return {
        "compliance": d / g,
        "g": g,
        "deflection": d,
        "steps": steps,
        "damping": damping,
        "converged": converged,
        "seconds": time.perf_counter() - t0,
    }


@functools.lru_cache(maxsize=16)
def _fem_compliance(counts: tuple, spacing: float, density: float, resolution: int | None):
    """FEM (P2, ν = 0, E = 1 Pa) tip deflection per unit g of the specimen's solid: the mean
    u_z probed at the tip layer's rest positions, and the x_max face average."""
    from .. import fem

    spec = Specimen(counts, spacing)
    x = spec.positions()
    tip = spec.layer(-1)
    t0 = time.perf_counter()
    r = fem.cantilever(
        E=1.0,
        nu=0.0,
        density=density,
        load="gravity",
        gravity=_GRAVITY,
        domain=spec.fem_domain("cantilever", resolution),
    )
    P = r.solution.model.basis.probes(np.ascontiguousarray(x[tip].T))
    u = (P @ r.solution.u).reshape(3, -1).T
    return (
        float(-u[:, 2].mean()) / _GRAVITY,
        float(r.tip_deflection) / _GRAVITY,
        int(r.dofs),
        time.perf_counter() - t0,
    )


def measure_effective_modulus(
    alpha,
    *,
    counts=(24, 4, 4),
    spacing=0.01,
    dt,
    iterations,
    group_radius=None,
    density=1000.0,
    method="fixed-point",
    fem_resolution=None,
) -> dict:
    """Measure the Young's modulus plain OP gives a cantilever of ``counts`` particles
    (first x layer pinned) against linear FEM (ν = 0, the cell-union solid of
    :meth:`Specimen.fem_domain`).

    Both sides are read with the same estimator, −mean u_z of the tip layer at its rest
    positions; FEM is linear (δ ∝ 1/E), so E_eff = δ_FEM(E = 1 Pa) / δ_OP · 1 Pa.
    ``method``: "fixed-point" (default; the exact small-load steady state of the engine's step,
    see :func:`_fixed_point_deflection`) or "stepping" (damped time stepping until the tip
    stops, at a small g). Returns E_eff, the formula's value, their ratio, the sags per unit g
    and timings.
    """
    a = _alpha(alpha)
    if a == 0:
        raise ValueError("alpha: must be > 0 to measure a modulus (alpha = 0 has none)")
    d = _positive(dt, "dt", "s")
    n = _iterations(iterations)
    rho = _positive(density, "density", "kg/m³")
    if method not in ("fixed-point", "stepping"):
        raise ValueError(f"method: expected 'fixed-point' or 'stepping', got {method!r}")
    spec = Specimen(tuple(counts), spacing, group_radius)
    h, r, members, j = _stencil(spec.spacing, spec.group_radius)
    fem_c, fem_face, dofs, fem_s = _fem_compliance(spec.counts, spec.spacing, rho, fem_resolution)
    E_formula = effective_modulus(
        a, spacing=h, dt=d, iterations=n, group_radius=r, density=rho, across=spec.across
    )
    t0 = time.perf_counter()
    out = {
        "alpha": a,
        "iterations": n,
        "dt": d,
        "counts": list(spec.counts),
        "spacing": h,
        "members": members,
        "across": spec.across,
        "density": rho,
        "method": method,
    }
    if method == "fixed-point":
        world = _op_world(spec, a, d, n, rho)
        m = _fixed_point_deflection(world, spec)
        op_c = m["compliance"]
        out["slowest_contraction"] = m["mu_max"]
    else:
        m = _stepping_deflection(spec, a, d, n, rho, E_formula)
        op_c = m["compliance"]
        out.update(steps=m["steps"], converged=m["converged"], g=m["g"], damping=m["damping"])
    E_eff = fem_c / op_c
    out.update(
        E_eff=E_eff,
        E_formula=E_formula,
        ratio=E_eff / E_formula,
        E_homogenised=a * _base(h, members, j, d, n, rho),
        op_compliance=op_c,
        fem_compliance=fem_c,
        fem_face_compliance=fem_face,
        E_eff_face=fem_face / op_c,
        fem_dofs=dofs,
        fem_seconds=fem_s,
        op_seconds=time.perf_counter() - t0,
    )
    return out
