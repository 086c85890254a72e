"""Plain OP's α, iterations, Δt → E map, measured: the cantilever behind the closed form.

The closed form (:func:`opsim.material.plain_op.effective_modulus`, its inverse
:func:`~opsim.material.plain_op.alpha_for`, the surface factor table and the fit) is run-time
code in :mod:`opsim.material.plain_op`, re-exported here; this module measures it
(:func:`measure_effective_modulus`).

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
"""

from __future__ import annotations

import functools
import math
import time

import numpy as np

from ..material.plain_op import (
    BENDING_FACTOR,
    FIT,
    _alpha,
    _base,
    _iterations,
    _positive,
    _stencil,
    alpha_for,
    bending_factor,
    effective_modulus,
)
from .specimen import Specimen

__all__ = [
    "BENDING_FACTOR",
    "FIT",
    "bending_factor",
    "effective_modulus",
    "alpha_for",
    "measure_effective_modulus",
]

_GRAVITY = 1e-3  # m/s², for the FEM side and the finite-difference load (linear: rescaled)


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
