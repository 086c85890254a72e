"""The FEM side of the calibration: the specimen's continuum solid on :mod:`opsim.fem`.

Every quantity is measured with the estimator the particle side uses
(:mod:`opsim.calibration.specimen`), applied to the FEM displacement *probed at the particles'
rest positions* (skfem's ``Basis.probes``), so that both sides are read at the same points:

* ``gravity_deflection``: −mean u_z of the tip layer under gravity ``g`` (m);
* ``tip_deflection``: the same under a downward tip force ``F`` on the free face (m);
* ``twist_rotation``: least-squares rotation of the tip layer under a torque ``T`` (rad);
* ``E_eff``, ``nu_eff``: reaction over section and strain, and −(ε_y + ε_z)/(2 ε_x) over the
  middle half, of a bar clamped at both end planes and stretched by ``strain``;
* ``frequency_hz``: the lowest natural frequency (Hz; the first bending mode of a slender bar).

Loads are small (linear elasticity): both sides scale as 1/E, so the relative errors do not
depend on the load size. Results are cached on disk (:class:`opsim.calibration.cache.DiskCache`)
keyed by everything that determines them.
"""

from __future__ import annotations

import time

import numpy as np

from .specimen import ALL, LOADS, Specimen, lateral_strains, tip_rotation

__all__ = ["ALL", "LOADS", "fem_resolution", "fem_measurements"]


def fem_resolution(spec: Specimen, resolution: int | None = None) -> int:
    """Quadratic elements across the section: by default max(4, across) (on the 24×4×4 bar the
    tip deflection at 4 elements is within 0.13 % of 8 elements, at 6 within 0.04 %;
    ``docs/calibration.md``)."""
    if resolution is not None:
        return int(resolution)
    return max(4, spec.across)


def _probe(sol, points: np.ndarray) -> np.ndarray:
    """FEM displacement (n, 3) at ``points`` (n, 3)."""
    P = sol.model.basis.probes(np.ascontiguousarray(points.T))
    return (P @ sol.u).reshape(3, -1).T


def _compute(spec: Specimen, E: float, nu: float, density: float, resolution: int, which) -> dict:
    from .. import fem

    x = spec.positions()
    tip = spec.layer(-1)
    out: dict = {"dofs": {}, "seconds": {}}
    dom = spec.fem_domain("cantilever", resolution)
    if "gravity_deflection" in which or "frequency_hz" in which:
        t0 = time.perf_counter()
        modes = 6 if "frequency_hz" in which else 0
        r = fem.cantilever(
            E=E, nu=nu, density=density, load="gravity", gravity=LOADS["g"], domain=dom, modes=modes
        )
        u = _probe(r.solution, x[tip])
        out["gravity_deflection"] = float(-u[:, 2].mean())
        if modes:
            out["frequency_hz"] = float(r.frequencies_hz[0])
            out["mode_direction"] = r.mode_directions[0]
        out["dofs"]["cantilever"] = r.dofs
        out["seconds"]["gravity"] = time.perf_counter() - t0
    if "tip_deflection" in which:
        t0 = time.perf_counter()
        F = LOADS["force_per_E"] * E
        r = fem.cantilever(E=E, nu=nu, density=density, load="tip", tip_force=F, domain=dom)
        out["tip_deflection"] = float(-_probe(r.solution, x[tip])[:, 2].mean())
        out["tip_force"] = F
        out["seconds"]["tip"] = time.perf_counter() - t0
    if "twist_rotation" in which:
        t0 = time.perf_counter()
        T = LOADS["torque_per_E"] * E
        r = fem.twist(E=E, nu=nu, density=density, torque=T, domain=dom)
        out["twist_rotation"] = tip_rotation(x[tip], _probe(r.solution, x[tip]))
        out["torque"] = T
        out["seconds"]["twist"] = time.perf_counter() - t0
    if "E_eff" in which or "nu_eff" in which:
        t0 = time.perf_counter()
        eps = LOADS["strain"]
        r = fem.stretch(
            E=E,
            nu=nu,
            density=density,
            strain=eps,
            ends="clamped",
            domain=spec.fem_domain("stretch", resolution),
        )
        inner = ~(spec.layer(0) | spec.layer(-1))
        u = _probe(r.solution, x[inner])
        ex, ey, ez = lateral_strains(x[inner], u)
        area = spec.counts[1] * spec.counts[2] * spec.spacing**2
        out["E_eff"] = float(abs(r.reaction_force[0]) / (area * eps))
        out["nu_eff"] = float(-(ey + ez) / (2 * ex))
        out["dofs"]["stretch"] = r.dofs
        out["seconds"]["stretch"] = time.perf_counter() - t0
    return out


def fem_measurements(
    spec: Specimen,
    E: float,
    nu: float,
    density: float,
    *,
    resolution: int | None = None,
    which=ALL,
    cache_dir=None,
) -> dict:
    """The FEM measurements of ``spec`` (see the module docstring), from the disk cache when
    this exact computation was done before (``cache_dir``: None = the default cache,
    False = no cache)."""
    res = fem_resolution(spec, resolution)
    which = tuple(sorted(which))
    key = {
        "kind": "opsim.calibration.fem/1",
        "spec": spec.to_dict(),
        "E": float(E),
        "nu": float(nu),
        "density": float(density),
        "resolution": res,
        "which": list(which),
        "loads": LOADS,
    }
    if cache_dir is False:
        return _compute(spec, E, nu, density, res, which)
    from .cache import DiskCache

    cache = DiskCache(cache_dir)
    return cache.get_or_compute(key, lambda: _compute(spec, E, nu, density, res, which))
