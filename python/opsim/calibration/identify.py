"""Identification: the correction factors (c_μ, c_λ) that make OP reproduce FEM.

The material map of :mod:`opsim.material` sets k = c_μ · 2μ/(J n_p) and the volume stiffness
c_λ · λ (with the surface completion of :mod:`opsim.material.formulation`). For a target
(E, ν, ρ) on a specimen, :func:`identify` finds (c_μ, c_λ) by least squares over the chosen measurements,

    r_j(c) = log(m_j^OP(c) / m_j^FEM)        (deflections, rotations, moduli, frequencies)
    r_ν(c) = ν_eff^OP(c) − ν_eff^FEM,

and reports the sensitivity of each measurement to each parameter, S_jp = ∂r_j/∂log c_p at
the optimum (−1 for a deflection that scales as 1/c_μ, +½ for a frequency). In the linear
regime every measurement is homogeneous in (k, λ): scaling both scales all stiffnesses, so
the factors do not depend on E (``docs/calibration.md`` shows the E sweep).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares

from .fem_side import fem_measurements
from .op_side import op_measurements
from .specimen import Specimen

__all__ = ["Identification", "identify", "residuals"]

DEFAULT_FIT = ("gravity_deflection", "frequency_hz", "nu_eff")


@dataclass
class Identification:
    """Outcome of :func:`identify`."""

    c_mu: float
    c_lam: float
    measurements: tuple
    op: dict
    fem: dict
    residuals: dict
    sensitivity: dict  # measurement -> {"c_mu": S, "c_lam": S}
    evaluations: int
    converged: bool
    extra: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {
            "c_mu": self.c_mu,
            "c_lam": self.c_lam,
            "measurements": list(self.measurements),
            "op": _clean(self.op),
            "fem": _clean(self.fem),
            "residuals": self.residuals,
            "sensitivity": self.sensitivity,
            "evaluations": self.evaluations,
            "converged": self.converged,
            **self.extra,
        }


def _clean(d: dict) -> dict:
    return {k: v for k, v in d.items() if isinstance(v, (int, float))}


def residuals(op: dict, ref: dict, names) -> np.ndarray:
    """Log ratios (and the ν difference) of ``op`` against ``ref`` for ``names``."""
    r = []
    for n in names:
        a, b = float(op[n]), float(ref[n])
        if n == "nu_eff":
            r.append(a - b)
        else:
            if not (a > 0 and b > 0):
                raise ValueError(f"{n}: cannot compare non-positive values (OP {a}, FEM {b})")
            r.append(np.log(a / b))
    return np.asarray(r)


def identify(
    spec: Specimen,
    E: float,
    nu: float,
    density: float = 1000.0,
    *,
    measurements=DEFAULT_FIT,
    surface: str = "auto",
    reference: dict | None = None,
    fem_resolution: int | None = None,
    cache_dir=None,
    start=(1.0, 1.0),
) -> Identification:
    """Identify (c_μ, c_λ) for ``spec`` and the target material against FEM (or against the
    measurements ``reference`` given: e.g. a synthetic target with a known answer).
    With ν = 0 only c_μ is identified (λ = 0)."""
    from ..material import Material

    Material(E, nu, density)  # validates the constants
    names = tuple(measurements)
    if not names:
        raise ValueError("measurements: need at least one")
    if reference is None:
        reference = fem_measurements(
            spec, E, nu, density, resolution=fem_resolution, cache_dir=cache_dir
        )  # all: shared with evaluations
    free_lam = nu > 0
    cache: dict = {}

    def evaluate(logc):
        key = tuple(np.round(logc, 14))
        if key not in cache:
            c_mu = float(np.exp(logc[0]))
            c_lam = float(np.exp(logc[1])) if free_lam else 1.0
            mat = Material(E, nu, density, surface=surface, corrections=(c_mu, c_lam))
            cache[key] = op_measurements(spec, mat, which=names, engine_static=False)
        return cache[key]

    def fun(logc):
        return residuals(evaluate(logc), reference, names)

    x0 = np.log(np.asarray(start, float))[: 2 if free_lam else 1]
    sol = least_squares(
        fun, x0, method="trf", diff_step=1e-4, xtol=1e-10, ftol=1e-12, gtol=1e-12, max_nfev=60
    )
    c_mu = float(np.exp(sol.x[0]))
    c_lam = float(np.exp(sol.x[1])) if free_lam else 1.0
    op = evaluate(sol.x)
    J = sol.jac
    sens = {
        n: {"c_mu": float(J[j, 0]), **({"c_lam": float(J[j, 1])} if free_lam else {})}
        for j, n in enumerate(names)
    }
    res = dict(zip(names, map(float, sol.fun)))
    return Identification(
        c_mu, c_lam, names, op, dict(reference), res, sens, len(cache), bool(sol.success)
    )
