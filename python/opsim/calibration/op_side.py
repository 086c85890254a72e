"""The particle side of the calibration: the measurements of :mod:`.fem_side` on OP bodies.

Every measurement is taken on the engine's own solver: static equilibria by
:meth:`opsim.World.solve_static` (the physical solver's local–global iteration), vibration by
stepping the physical integrator, and — for loads the engine cannot apply (a tip force, a
torque, a prescribed stretch) and the natural frequency — the linear response of the same
energy, K u = f with K = ∂²E/∂x² from central differences of its analytic gradient
(:meth:`opsim.World.energy_gradient`), which is exact for the small loads used here (the static
solve and K agree to ~1e-6, see ``tests/test_calibration.py``). K is sparse — particles
interact only through shared groups, within two group radii — so :func:`sparse_stiffness`
assembles it column colour by colour: particles whose lattice indices agree modulo
``2⌈r/h⌉ + 1`` in every axis have disjoint column supports and are perturbed together (125
colour classes instead of one per particle for 27-member groups); :func:`linear_stiffness` is
the dense reference.

The estimators are those of the FEM side (:mod:`.specimen`), applied to the particle
displacements. Frequency: FFT peak (zero-padded, parabolic interpolation), then a
least-squares fit of a damped cosine A e^{−σt} cos(2π f t + φ) + c
(:func:`estimate_frequency`); zero crossings as a check. Implicit Euler shifts an undamped mode
of angular frequency ω to a discrete one of atan(ω Δt)/Δt and damps it by
(1 + ω²Δt²)^{-1/2} per step, so the model's frequency is tan(2π f_d Δt)/(2π Δt)
(:func:`implicit_euler_frequency`).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spl

from .specimen import ALL, LOADS, Specimen, effective_poisson, lateral_strains, tip_rotation

__all__ = [
    "FrequencyEstimate",
    "estimate_frequency",
    "implicit_euler_frequency",
    "effective_poisson",
    "lateral_strains",
    "tip_rotation",
    "build_world",
    "static_gravity",
    "linear_stiffness",
    "sparse_stiffness",
    "solve_linear",
    "tip_load",
    "torque_twist",
    "free_vibration",
    "op_measurements",
]

STATIC_TOL = 1e-6
STATIC_MAX_IT = 6000


# ------------------------------------------------------------------ frequency
@dataclass(frozen=True)
class FrequencyEstimate:
    """Frequency (Hz) of a decaying oscillation: least-squares ``f``, decay rate ``decay`` (1/s),
    the FFT peak ``f_fft`` and the zero-crossing estimate ``f_zero``."""

    f: float
    decay: float
    f_fft: float
    f_zero: float
    amplitude: float
    rms_residual: float


def estimate_frequency(t, y) -> FrequencyEstimate:
    """Dominant frequency of the signal y(t) (uniform sampling, at least ~2 periods).

    ValueError for fewer than 16 samples, non-uniform times, or a constant signal.
    """
    t = np.asarray(t, float).ravel()
    y = np.asarray(y, float).ravel()
    if t.shape != y.shape or t.size < 16:
        raise ValueError(f"signal: need matching t and y with >= 16 samples, got {t.size}")
    dt = np.diff(t)
    if np.any(dt <= 0) or np.ptp(dt) > 1e-6 * dt.mean():
        raise ValueError("signal: times must be uniformly spaced and increasing")
    dt = float(dt.mean())
    yc = y - y.mean()
    if not np.any(np.abs(yc) > 1e-14 * max(1.0, np.abs(y).max())):
        raise ValueError("signal: constant, no oscillation to measure")
    n = y.size
    pad = 1 << int(np.ceil(np.log2(n * 8)))
    win = np.hanning(n)
    spec = np.abs(np.fft.rfft(yc * win, pad))
    spec[0] = 0.0
    i = int(np.argmax(spec))
    if 0 < i < len(spec) - 1:
        a, b, c = np.log(spec[i - 1 : i + 2] + 1e-300)
        shift = 0.5 * (a - c) / (a - 2 * b + c) if (a - 2 * b + c) != 0 else 0.0
    else:
        shift = 0.0
    f_fft = (i + shift) / (pad * dt)
    # zero crossings (linear interpolation)
    s = np.sign(yc)
    idx = np.where(s[:-1] * s[1:] < 0)[0]
    if idx.size >= 3:
        tz = t[idx] - yc[idx] * (t[idx + 1] - t[idx]) / (yc[idx + 1] - yc[idx])
        f_zero = (tz.size - 1) / (2.0 * (tz[-1] - tz[0]))
    else:
        f_zero = float("nan")
    # damped-cosine least squares from the FFT guess
    from scipy.optimize import least_squares

    t0 = t - t[0]
    amp0 = float(np.abs(yc).max())

    def model(p):
        A, sig, f, ph, c = p
        return A * np.exp(-sig * t0) * np.cos(2 * np.pi * f * t0 + ph) + c

    best = None
    for ph0 in (0.0, np.pi / 2, np.pi, -np.pi / 2):
        p0 = [amp0, 0.1 * f_fft, f_fft, ph0, 0.0]
        r = least_squares(lambda p: model(p) - yc, p0, method="lm", x_scale="jac")
        if best is None or r.cost < best.cost:
            best = r
    A, sig, f, ph, c = best.x
    if f < 0:
        f = -f
    rms = float(np.sqrt(np.mean(best.fun**2)))
    if not (abs(f - f_fft) < 0.25 * f_fft):  # the fit ran off: keep the spectral estimate
        f, sig = f_fft, float("nan")
    return FrequencyEstimate(float(f), float(sig), float(f_fft), float(f_zero), float(abs(A)), rms)


def implicit_euler_frequency(f_discrete: float, dt: float) -> float:
    """Undamped frequency (Hz) whose implicit-Euler discretisation oscillates at
    ``f_discrete``: ω = tan(ω_d Δt)/Δt."""
    wd = 2 * np.pi * f_discrete * dt
    if not (0 < wd < np.pi / 2):
        raise ValueError(f"dt: {dt} s resolves no oscillation at {f_discrete} Hz")
    return float(np.tan(wd) / (2 * np.pi * dt))


# ------------------------------------------------------------------ worlds and loads
def build_world(
    spec,
    material,
    *,
    pin_tip: bool = False,
    gravity=0.0,
    integrator: str = "physical",
    **world_options,
):
    """World with the specimen's bar built with ``material`` (an :class:`opsim.Material`,
    configured by :meth:`opsim.World.add_body`), first layer pinned (and the last with
    ``pin_tip``). Returns (world, handle)."""
    from ..body import Body
    from ..world import World

    body = Body.box(
        counts=spec.counts,
        spacing=spec.spacing,
        density=material.density,
        group_radius=spec.group_radius,
        oriented=False,
    )
    body.pin(spec.layer(0) | (spec.layer(-1) if pin_tip else False))
    material.attach(body, group_radius=spec.group_radius)
    world = World(integrator=integrator, gravity=(0.0, 0.0, -float(gravity)), **world_options)
    return world, world.add_body(body)


def static_gravity(world, spec, g: float) -> dict:
    """Static tip deflection under gravity g (m/s², small: linear regime). Returns the
    deflection, the compliance δ/g and the solve statistics."""
    x0 = world.positions
    world.gravity = (0.0, 0.0, -float(g))
    t0 = time.perf_counter()
    r = world.solve_static(tol=STATIC_TOL, max_iterations=STATIC_MAX_IT)
    dt = time.perf_counter() - t0
    if not r.converged and r.residual > 1e-5:
        raise RuntimeError(f"static solve did not converge (residual {r.residual:.2e})")
    u = world.positions - x0
    tip = spec.layer(-1)
    d = float(-u[tip, 2].mean())
    world.positions = x0
    world.gravity = (0.0, 0.0, 0.0)
    return {
        "deflection": d,
        "compliance": d / g,
        "iterations": r.iterations,
        "residual": r.residual,
        "seconds": dt,
        "u": u,
    }


def linear_stiffness(world, eps: float | None = None) -> np.ndarray:
    """Hessian of the model's energy at the current state (3N × 3N, N/m), free particles
    only are perturbed (pinned columns stay zero), by central differences of the gradient."""
    x0 = world.positions
    n = x0.shape[0]
    pinned = world.pinned
    if eps is None:
        ext = float(np.ptp(x0, axis=0).max())
        eps = 1e-6 * max(ext, 1e-9)
    K = np.zeros((3 * n, 3 * n))
    for i in np.where(~pinned)[0]:
        for c in range(3):
            xp = x0.copy()
            xp[i, c] += eps
            world.positions = xp
            gp = world.energy_gradient()[1].ravel()
            xp[i, c] -= 2 * eps
            world.positions = xp
            gm = world.energy_gradient()[1].ravel()
            K[:, 3 * i + c] = (gp - gm) / (2 * eps)
    world.positions = x0
    return 0.5 * (K + K.T)


def solve_linear(K, f: np.ndarray, pinned: np.ndarray, u_fixed: np.ndarray | None = None):
    """u with K_ff u_f = f_f − K_fp u_p: u = ``u_fixed`` (default 0) at pinned particles;
    K dense or sparse; returns (N, 3)."""
    n = pinned.size
    free = np.repeat(~pinned, 3)
    Kc = K.tocsc() if sp.issparse(K) else sp.csc_matrix(K)
    u = np.zeros(3 * n) if u_fixed is None else np.asarray(u_fixed, float).ravel().copy()
    rhs = f.ravel()[free]
    if u_fixed is not None:
        rhs = rhs - Kc[free][:, ~free] @ u[~free]
    u[free] = spl.spsolve(Kc[free][:, free], rhs)
    return u.reshape(n, 3)


def tip_load(K, world, spec, force: float) -> dict:
    """Tip deflection under a downward force F (N) at the free end face x = nx h: F spread
    over the tip layer plus the couple F h/2 that moves its line of action from the layer's
    centre plane to the face (equal resultants with the FEM traction)."""
    x = world.rest_positions
    tip = spec.layer(-1)
    f = np.zeros_like(x)
    f[tip, 2] = -force / tip.sum()
    dz = x[tip, 2] - x[tip, 2].mean()
    couple = force * 0.5 * spec.spacing  # about +y: moves the load +h/2 along x
    f[tip, 0] += couple * dz / np.sum(dz * dz)
    u = solve_linear(K, f, world.pinned)
    d = float(-u[tip, 2].mean())
    return {"deflection": d, "compliance": d / force, "u": u}


def torque_twist(K, world, spec, torque: float) -> dict:
    """Rotation (rad) of the tip layer under a torque T (N m) about the x axis (tangential
    forces ∝ the distance from the layer's centroid)."""
    x = world.rest_positions
    tip = spec.layer(-1)
    c = x[tip].mean(axis=0)
    y, z = x[tip, 1] - c[1], x[tip, 2] - c[2]
    r2 = np.sum(y * y + z * z)
    f = np.zeros_like(x)
    f[tip, 1] = -torque * z / r2
    f[tip, 2] = torque * y / r2
    u = solve_linear(K, f, world.pinned)
    th = tip_rotation(x[tip], u[tip])
    return {"rotation": th, "compliance": th / torque, "u": u}


def free_vibration(
    world,
    spec,
    *,
    g: float,
    f_guess: float,
    steps_per_period: int = 64,
    periods: float = 6.0,
    iterations: int = 20,
    dt: float | None = None,
) -> dict:
    """Release the bar from its static deflection under g and let the physical integrator
    run freely (no gravity, no damping); the tip's z(t) gives the frequency."""
    x0 = world.positions
    world.gravity = (0.0, 0.0, -float(g))
    world.solve_static(tol=STATIC_TOL, max_iterations=STATIC_MAX_IT)
    world.gravity = (0.0, 0.0, 0.0)
    world.velocities = np.zeros_like(x0)
    if dt is None:
        dt = 1.0 / (f_guess * steps_per_period)
    world.dt = dt
    world.iterations = iterations
    world.damping = 0.0
    tip = spec.layer(-1)
    n = int(np.ceil(periods / (f_guess * dt)))
    z = np.empty(n + 1)
    z[0] = world.positions[tip, 2].mean()
    t0 = time.perf_counter()
    for s in range(n):
        world.step(1)
        z[s + 1] = world.positions[tip, 2].mean()
    secs = time.perf_counter() - t0
    t = np.arange(n + 1) * dt
    est = estimate_frequency(t, z)
    world.positions = x0
    world.velocities = np.zeros_like(x0)
    return {
        "f_discrete": est.f,
        "f_model": implicit_euler_frequency(est.f, dt),
        "decay": est.decay,
        "f_fft": est.f_fft,
        "f_zero": est.f_zero,
        "dt": dt,
        "steps": n,
        "seconds": secs,
        "predicted_decay": float(
            np.log(1 + (2 * np.pi * implicit_euler_frequency(est.f, dt) * dt) ** 2) / (2 * dt)
        ),
    }


# ------------------------------------------------------------------ measurements
def sparse_stiffness(world, spacing: float, group_radius: float, eps: float | None = None):
    """K (3N × 3N, CSR, N/m) of the world's spring-frame energy at its current state, free
    particles only (pinned rows and columns are zero)."""
    x0 = np.array(world.positions)
    rest = np.asarray(world.rest_positions)
    n = x0.shape[0]
    pinned = np.asarray(world.pinned, bool)
    p = 2 * int(math.ceil(group_radius / spacing - 1e-9)) + 1
    idx = np.rint((rest - rest.min(axis=0)) / spacing).astype(np.int64)
    colour = ((idx[:, 0] % p) * p + idx[:, 1] % p) * p + idx[:, 2] % p
    if eps is None:
        eps = 1e-6 * max(float(np.ptp(rest, axis=0).max()), 1e-9)
    reach = 2 * int(math.ceil(group_radius / spacing - 1e-9))
    rows, cols, vals = [], [], []
    for col in np.unique(colour[~pinned]):
        sel = np.where((colour == col) & ~pinned)[0]
        for c in range(3):
            xp = x0.copy()
            xp[sel, c] += eps
            world.positions = xp
            gp = world.energy_gradient()[1]
            xp[sel, c] -= 2 * eps
            world.positions = xp
            gm = world.energy_gradient()[1]
            d = (gp - gm) / (2 * eps)  # (N, 3): sum of the columns of the particles in sel
            # assign each touched row to the perturbed particle within reach of it
            touched = np.where(np.any(d != 0, axis=1))[0]
            if touched.size == 0:
                continue
            dist = np.abs(idx[touched][:, None, :] - idx[sel][None, :, :]).max(axis=2)
            owner = sel[np.argmin(dist, axis=1)]
            ok = dist.min(axis=1) <= reach
            for r3 in range(3):
                rows.append(3 * touched[ok] + r3)
                cols.append(3 * owner[ok] + c)
                vals.append(d[touched[ok], r3])
    world.positions = x0
    K = sp.csr_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(3 * n, 3 * n)
    )
    K = 0.5 * (K + K.T)
    K.data[np.abs(K.data) < 1e-12 * np.abs(K.data).max()] = 0.0
    K.eliminate_zeros()
    free = np.repeat(~pinned, 3)
    D = sp.diags(free.astype(float))
    return (D @ K @ D).tocsr()


def _full_stiffness(world, spacing, group_radius):
    """K including the pinned particles' columns (for the stretch: prescribed motion)."""
    pinned = np.asarray(world.pinned)
    world.pinned = np.zeros_like(pinned)
    try:
        return sparse_stiffness(world, spacing, group_radius)
    finally:
        world.pinned = pinned


def op_measurements(
    spec: Specimen, material, *, which=ALL, engine_static: bool = True, integrator_options=None
) -> dict:
    """The measurements of :mod:`.fem_side` on OP bodies built with ``material``
    (an :class:`opsim.Material`)."""
    opts = dict(integrator_options or {})
    out: dict = {"seconds": {}}
    h, r = spec.spacing, spec.group_radius
    x = spec.positions()
    tip = spec.layer(-1)
    E = material.E
    need_k = any(w in which for w in ("tip_deflection", "twist_rotation", "frequency_hz"))
    need_g = "gravity_deflection" in which
    if need_k or need_g:
        t0 = time.perf_counter()
        world, handle = build_world(spec, material, **opts)
        out["configured"] = {
            "k": float(np.asarray(world.stiffness)[handle.group_start]),
            "affine_terms": int(world.num_affine_terms),
        }
        out["seconds"]["build"] = time.perf_counter() - t0
        m = np.asarray(world.masses)
        pinned = np.asarray(world.pinned, bool)
        if need_g and engine_static:
            t0 = time.perf_counter()
            # Stiff bodies sag little under the small reference load, and the solve's
            # rounding floor (relative residual ~1e-7) is then reached early: load them in
            # proportion to E (linear regime) and scale the sag back.
            g_op = LOADS["g"] * max(1.0, E / 1e5)
            g = static_gravity(world, spec, g_op)
            out["gravity_deflection"] = g["deflection"] * LOADS["g"] / g_op
            out["static_iterations"] = g["iterations"]
            out["seconds"]["gravity"] = time.perf_counter() - t0
        if need_k or (need_g and not engine_static):
            t0 = time.perf_counter()
            K = sparse_stiffness(world, h, r)
            out["seconds"]["stiffness"] = time.perf_counter() - t0
            if need_g and not engine_static:
                f = np.zeros((m.size, 3))
                f[:, 2] = -LOADS["g"] * m
                out["gravity_deflection"] = float(-solve_linear(K, f, pinned)[tip, 2].mean())
            if "tip_deflection" in which:
                F = LOADS["force_per_E"] * E
                out["tip_deflection"] = tip_load(K, world, spec, F)["deflection"]
            if "twist_rotation" in which:
                T = LOADS["torque_per_E"] * E
                out["twist_rotation"] = torque_twist(K, world, spec, T)["rotation"]
            if "frequency_hz" in which:
                t0 = time.perf_counter()
                out["frequency_hz"] = _bending_frequency(K, m, pinned)
                out["seconds"]["modal"] = time.perf_counter() - t0
    if "E_eff" in which or "nu_eff" in which:
        t0 = time.perf_counter()
        world, handle = build_world(spec, material, pin_tip=True, **opts)
        K = _full_stiffness(world, h, r)
        pinned = np.asarray(world.pinned, bool)
        eps = LOADS["strain"]
        L = (spec.counts[0] - 1) * h
        ufix = np.zeros_like(x)
        ufix[tip, 0] = eps * L
        u = solve_linear(K, np.zeros_like(x), pinned, ufix)
        force = (K @ u.ravel()).reshape(-1, 3)[tip, 0].sum()
        inner = ~(spec.layer(0) | tip)
        ex, ey, ez = lateral_strains(x[inner], u[inner])
        area = spec.counts[1] * spec.counts[2] * h**2
        out["E_eff"] = float(force / (area * eps))
        out["nu_eff"] = float(-(ey + ez) / (2 * ex))
        out["seconds"]["stretch"] = time.perf_counter() - t0
    return out


def _bending_frequency(K, m, pinned) -> float:
    """Lowest natural frequency (Hz) of K φ = ω² M φ with the lumped particle masses."""
    free = np.repeat(~pinned, 3)
    Kf = K.tocsc()[free][:, free]
    Mf = np.repeat(m[~pinned], 3)
    w2 = spl.eigsh(
        Kf,
        k=min(4, Kf.shape[0] - 2),
        M=sp.diags(Mf),
        sigma=0.0,
        which="LM",
        return_eigenvectors=False,
    )
    return float(np.sqrt(max(float(np.min(w2)), 0.0)) / (2 * np.pi))
