"""Calibration, offline: OP's parameters from Young's modulus and Poisson's ratio, measured
against FEM. What runs at simulation time — :class:`opsim.Material`, its formulation, the
plain-OP map and the identified corrections — is :mod:`opsim.material`; this package produced
those numbers and checks them.

* :mod:`.specimen` — the lattice bar, its continuum solid, the loads and the estimators both
  sides share;
* :mod:`.op_side`, :mod:`.fem_side` — the same measurements on OP and on FEM;
* :mod:`.identify` — least-squares identification of the correction factors;
* :mod:`.plain_op` — the measurement behind plain OP's α, n, Δt → E map;
* :mod:`.study`, :mod:`.sweep`, :mod:`.cache`, :mod:`.plots` — the sweep on dask.distributed
  with a disk cache of FEM results (``opsim calibrate``), its tables and figures.

See ``docs/calibration.md`` for the method and the measured errors.
"""

from ..material import Material
from .specimen import Specimen

__all__ = ["Material", "Specimen"]
