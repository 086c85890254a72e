"""Plain OP (``World(integrator="position-based")``): stiffness α, iterations n, Δt → E.

Plain Oriented Particles / Shape Matching [SM05, OP11] has no material constant: how stiff a
body looks depends on the per-particle stiffness α (``world.alpha``), the Jacobi rounds per
step n (``world.iterations``) and the time step Δt. This module gives the number: the Young's
modulus E_eff of the linear-elastic (ν = 0) solid whose static sag under gravity equals the
steady-state sag of the plain-OP body, as a closed form (:func:`effective_modulus`), its
inverse (:func:`alpha_for`, used by :class:`opsim.Material` for the position-based integrator);
the measurement behind it is :func:`opsim.calibration.plain_op.measure_effective_modulus`.

Why E ∝ n α / Δt²
-----------------
A step predicts x_p = x + Δt v + Δt² g, runs n rounds x_i ← x_i + α Σ_k w_k (g_ik − x_i) with
w_k = 1/max_{j∈k} n_j (``docs/engine.md``), and sets v = (x − x_start)/Δt (then damping).
Since Σ_k w_k m_i (g_ik − x_i) = −∂E_w/∂x_i, with E_w the spring-frame energy of
``docs/theory.md`` §6 at group stiffness w_k, one round is the gradient step x ← x − α M⁻¹∇E_w.
A steady state has v = 0 after the step, so it is a fixed point of one step entered at rest
(whatever the damping); linearised, with B = I − α M⁻¹K_w (K_w the Hessian of E_w),

    u = Bⁿ (u + Δt² g)   ⇔   (I − Bⁿ) u = Bⁿ Δt² g.

Mode by mode (eigenvalue λ = α w κ of α M⁻¹K_w), 1 − (1 − λ)ⁿ ≈ n λ for the slow modes that a
static load excites, so u ≈ (n α K_w / Δt²)⁻¹ M g: the static problem of the spring-frame
energy with k_k = n α w_k / Δt². By §6 (E = k J n_p, w = 1/N_g in the interior):

    E = c · n α J n_p / (N_g Δt²),

J the interior second moment (:func:`opsim.material.formulation.interior_moment`; 18 m h²
for the 27-member default), n_p = 1/h³, N_g the interior stencil size, and c the measured
surface factor below (1 in the interior of a large body). Δt only scales the load Δt² g, so
E ∝ 1/Δt² exactly. The saturating 1 − (1 − α)ⁿ of one round's contraction concerns modes with
λ ~ 1, one group wide, whose share of a static deflection is negligible; for the bending mode
n λ₁ = (ω₁ Δt)², ω₁ its angular frequency, at most 1e-3 on the grid below.

Measured on cantilevers against FEM (:mod:`opsim.calibration.plain_op` says how):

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
* ``docs/theory.md`` §6 (the spring-frame energy and its homogenisation).
"""

from __future__ import annotations

import math

from .._validate import finite, integer
from . import formulation as fm
from .formulation import MIN_ACROSS

__all__ = [
    "BENDING_FACTOR",
    "FIT",
    "bending_factor",
    "effective_modulus",
    "alpha_for",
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


# ------------------------------------------------------------------ validation
def _positive(v, name: str, unit: str) -> float:
    x = finite(v, name)
    if x <= 0:
        raise ValueError(f"{name}: must be > 0 {unit}, got {v!r}")
    return x


def _iterations(v) -> int:
    return integer(v, "iterations", lo=1)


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
    if a < MIN_ACROSS * (1 - 1e-9):  # 2.9999… from a geometric depth is 3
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
