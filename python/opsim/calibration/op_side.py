"""The particle side of the calibration: the same measurements as :mod:`.fem_side` on OP.

The static gravity sag is the engine's own static solve (:meth:`opsim.World.solve_static`, the
physical solver's local–global iteration). The other loads (a tip force, a torque, a prescribed
stretch) and the natural frequency use the linearisation of the same energy: the stiffness
matrix K = ∂²E/∂x² from central differences of the analytic gradient
(:meth:`opsim.World.energy_gradient`), which is exact for the small loads used here (the static
solve and K agree to ~1e-6, see ``tests/test_calibration.py``). K is sparse — particles
interact only through shared groups, within two group radii — so it is assembled column
colour by colour: particles whose lattice indices agree modulo ``2⌈r/h⌉ + 1`` in every axis
have disjoint column supports and are perturbed together (125 colour classes instead of one
per particle for 27-member groups).
"""

from __future__ import annotations

import math
import time

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spl

from . import measure as ms
from .fem_side import ALL, LOADS
from .specimen import Specimen

__all__ = ["sparse_stiffness", "op_measurements"]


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
        world, handle = ms.build_world(spec, material, **opts)
        out["configured"] = {
            "k": float(np.asarray(world.stiffness)[handle.group_start]),
            "affine_terms": int(world._w.affine_term_count),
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
            g = ms.static_gravity(world, spec, g_op)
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
                out["gravity_deflection"] = float(-ms.solve_linear(K, f, pinned)[tip, 2].mean())
            if "tip_deflection" in which:
                F = LOADS["force_per_E"] * E
                out["tip_deflection"] = ms.tip_load(K, world, spec, F)["deflection"]
            if "twist_rotation" in which:
                T = LOADS["torque_per_E"] * E
                out["twist_rotation"] = ms.torque_twist(K, world, spec, T)["rotation"]
            if "frequency_hz" in which:
                t0 = time.perf_counter()
                out["frequency_hz"] = _bending_frequency(K, m, pinned)
                out["seconds"]["modal"] = time.perf_counter() - t0
    if "E_eff" in which or "nu_eff" in which:
        t0 = time.perf_counter()
        world, handle = ms.build_world(spec, material, pin_tip=True, **opts)
        K = _full_stiffness(world, h, r)
        pinned = np.asarray(world.pinned, bool)
        eps = LOADS["strain"]
        L = (spec.counts[0] - 1) * h
        ufix = np.zeros_like(x)
        ufix[tip, 0] = eps * L
        u = ms.solve_linear(K, np.zeros_like(x), pinned, ufix)
        force = (K @ u.ravel()).reshape(-1, 3)[tip, 0].sum()
        inner = ~(spec.layer(0) | tip)
        ex, ey, ez = ms.lateral_strains(x[inner], u[inner])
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
