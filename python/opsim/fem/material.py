"""Isotropic elastic materials: (E, ν, ρ), Lamé conversion and input validation.

Two constitutive laws share one parameter set:

* **linear elasticity** (small strain), stress σ = λ tr(ε) I + 2 μ ε with the Lamé parameters

  .. math:: λ = \\frac{E ν}{(1 + ν)(1 - 2ν)}, \\qquad μ = G = \\frac{E}{2(1 + ν)},

  computed by :func:`skfem.models.elasticity.lame_parameters`;
* **compressible Neo-Hookean** (large deformation), with the stored energy per reference volume

  .. math:: W(F) = \\frac{μ}{2}(\\operatorname{tr} F^T F - 3) - μ \\ln J + \\frac{λ}{2} (\\ln J)^2,
            \\qquad J = \\det F,

  whose linearisation at F = I is exactly the linear law with the same λ, μ (Bonet & Wood,
  *Nonlinear Continuum Mechanics for Finite Element Analysis*, 2nd ed., CUP 2008, §6.4.3).

Thermodynamic stability of an isotropic solid requires E > 0 and −1 < ν < 1/2 (a positive
bulk modulus K = E / (3(1 − 2ν)) and a positive shear modulus); ν = 1/2 is the incompressible
limit, which a pure-displacement formulation cannot represent (volumetric locking).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from skfem.models.elasticity import lame_parameters

__all__ = ["Material", "validate_elastic_constants"]


def validate_elastic_constants(E: float, nu: float, density: float = 0.0) -> None:
    """Raise :class:`ValueError` unless (E, ν, ρ) describe a stable isotropic solid.

    Parameters
    ----------
    E : float
        Young's modulus in Pa; must be finite and > 0.
    nu : float
        Poisson's ratio; must satisfy −1 < ν < 0.5.
    density : float, optional
        Mass density in kg/m³; must be finite and ≥ 0.

    Raises
    ------
    ValueError
        Naming the offending parameter and the admissible range.
    """
    values = {}
    for name, value in (("E", E), ("nu", nu), ("density", density)):
        try:
            values[name] = float(value)
        except (TypeError, ValueError):
            raise ValueError(f"{name} must be a real number, got {value!r}") from None
        if not math.isfinite(values[name]):
            raise ValueError(f"{name} must be finite, got {value!r}")
    E, nu, density = values["E"], values["nu"], values["density"]
    if E <= 0:
        raise ValueError(f"Young's modulus E must be > 0, got E={E!r}")
    if nu >= 0.5:
        raise ValueError(
            f"Poisson's ratio nu must be < 0.5 (0.5 is incompressible, above is unstable), "
            f"got nu={nu!r}"
        )
    if nu <= -1.0:
        raise ValueError(f"Poisson's ratio nu must be > -1 (stability), got nu={nu!r}")
    if density < 0:
        raise ValueError(f"density must be >= 0, got density={density!r}")


@dataclass(frozen=True)
class Material:
    """An isotropic elastic material.

    Parameters
    ----------
    E : float
        Young's modulus (Pa).
    nu : float
        Poisson's ratio, −1 < ν < 0.5.
    density : float, optional
        Mass density ρ (kg/m³), default 0 (no inertia, no gravity).

    Raises
    ------
    ValueError
        If the constants are out of range (see :func:`validate_elastic_constants`).

    Examples
    --------
    >>> m = Material(E=1e6, nu=0.25, density=1000.0)
    >>> round(m.mu), round(m.lam)
    (400000, 400000)
    """

    E: float
    nu: float
    density: float = 0.0

    def __post_init__(self) -> None:
        validate_elastic_constants(self.E, self.nu, self.density)
        object.__setattr__(self, "E", float(self.E))
        object.__setattr__(self, "nu", float(self.nu))
        object.__setattr__(self, "density", float(self.density))

    @property
    def lame(self) -> tuple[float, float]:
        """The Lamé parameters ``(lambda, mu)`` in Pa."""
        lam, mu = lame_parameters(self.E, self.nu)
        return float(lam), float(mu)

    @property
    def lam(self) -> float:
        """First Lamé parameter λ (Pa)."""
        return self.lame[0]

    @property
    def mu(self) -> float:
        """Shear modulus μ = G (Pa)."""
        return self.lame[1]

    @property
    def shear_modulus(self) -> float:
        """Shear modulus G = E / (2(1 + ν)) (Pa)."""
        return self.mu

    @property
    def bulk_modulus(self) -> float:
        """Bulk modulus K = E / (3(1 − 2ν)) (Pa)."""
        return self.E / (3.0 * (1.0 - 2.0 * self.nu))
