"""Calibration: OP's parameters from Young's modulus and Poisson's ratio, checked against FEM.

* :mod:`.formulation` — the homogenised map (E, ν) → (k, λ), the surface completion and the
  volume term of the physical solver;
* :mod:`.material` — :class:`Material`, what users build bodies with;
* :mod:`.specimen`, :mod:`.op_side`, :mod:`.fem_side`, :mod:`.measure` — the same
  measurements on both sides;
* :mod:`.identify` — least-squares identification of the correction factors;
* :mod:`.plain_op` — plain OP's α, n, Δt → E map;
* :mod:`.study`, :mod:`.sweep`, :mod:`.cache` — the sweep on dask.distributed with a disk
  cache of FEM results (``opsim calibrate``).

See ``docs/calibration.md`` for the method and the measured errors.
"""

from .material import Material
from .specimen import Specimen

__all__ = ["Material", "Specimen"]
