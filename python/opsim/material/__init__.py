"""Materials at run time: :class:`Material` (E, ν, ρ) and what it sets on a body.

* :mod:`.material` — :class:`Material`, the identified correction factors
  (``corrections.json``) and :class:`MaterialTerms`, what a material sets on one body;
* :mod:`.formulation` — the homogenised map (E, ν) → (k, λ), the surface completion and the
  volume term of the physical solver;
* :mod:`.plain_op` — plain OP's closed-form map between α, iterations, Δt and E.

The offline side — the studies against FEM that produced the corrections and the plain-OP
fit — is :mod:`opsim.calibration` (``docs/calibration.md``); nothing here imports it.
"""

from .formulation import MIN_ACROSS, lame, lattice_across
from .material import (
    CORRECTIONS,
    ORIENTED_WARNING,
    Material,
    MaterialTerms,
    PhysicalParameters,
    correction_for,
    validate_elastic_constants,
)

__all__ = [
    "CORRECTIONS",
    "MIN_ACROSS",
    "ORIENTED_WARNING",
    "Material",
    "MaterialTerms",
    "PhysicalParameters",
    "correction_for",
    "lame",
    "lattice_across",
    "validate_elastic_constants",
]
