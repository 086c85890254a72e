"""Isotropic elastic materials for the FEM reference: the one :class:`opsim.Material`.

The FEM reference and the particle side share one class, :class:`opsim.material.Material`
(E, ν, ρ, its Lamé parameters and their validation); this module re-exports it under its FEM
name. Two constitutive laws share its parameter set:

* **linear elasticity** (small strain), stress σ = λ tr(ε) I + 2 μ ε with the Lamé parameters

  .. math:: λ = \\frac{E ν}{(1 + ν)(1 - 2ν)}, \\qquad μ = G = \\frac{E}{2(1 + ν)},

  computed by :func:`opsim.material.formulation.lame`;
* **compressible Neo-Hookean** (large deformation), with the stored energy per reference volume

  .. math:: W(F) = \\frac{μ}{2}(\\operatorname{tr} F^T F - 3) - μ \\ln J + \\frac{λ}{2} (\\ln J)^2,
            \\qquad J = \\det F,

  whose linearisation at F = I is exactly the linear law with the same λ, μ (Bonet & Wood,
  *Nonlinear Continuum Mechanics for Finite Element Analysis*, 2nd ed., CUP 2008, §6.4.3).

Thermodynamic stability of an isotropic solid requires E > 0 and −1 < ν < 1/2 (a positive
bulk modulus K = E / (3(1 − 2ν)) and a positive shear modulus); ν = 1/2 is the incompressible
limit, which a pure-displacement formulation cannot represent (volumetric locking).
:func:`validate_elastic_constants` checks these (a density of 0, no inertia, is allowed for
static analyses).
"""

from __future__ import annotations

from ..material.material import Material, validate_elastic_constants

__all__ = ["Material", "validate_elastic_constants"]
