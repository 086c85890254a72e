"""FEM reference for opsim: linear and Neo-Hookean elasticity on scikit-fem, verified against
beam theory (docs/theory.md §5) before it is used to judge the Oriented Particles solver.

Quick start
-----------
>>> from opsim import fem
>>> r = fem.cantilever(1.0, 0.05, 0.05, E=1e6, nu=0.0, density=1000.0, modes=1)
>>> r.tip_deflection, r.frequencies_hz  # doctest: +SKIP

Lower level: build a :class:`BoxDomain` or a :class:`VoxelDomain` (the particle sampler's
occupancy), a :class:`Material`, then call :func:`solve_static`, :func:`solve_modal` or
:func:`solve_transient` with :class:`Dirichlet` and :class:`Traction` conditions on named faces
(``"x_min"``, ``"x_max"``, ...), and measure with :func:`face_average`, :func:`face_rotation`,
:func:`lateral_strain`.

The solid of a closed surface mesh: :class:`SolidDomain` (TetGen via meshpy, :mod:`.tet`),
with volume supports ``Dirichlet(region=...)`` and region averages :func:`region_average`.

Units are SI throughout. Conventions for the experiments: beam axis +x, clamp at the ``x_min``
face (x = 0 for boxes), gravity along −z, deflections positive downward.

References
----------
* Gustafsson & McBain (2020), scikit-fem, JOSS 5(52) 2369.
* Bonet & Wood (2008), Nonlinear Continuum Mechanics for Finite Element Analysis, CUP.
* Hughes (2000), The Finite Element Method: Linear Static and Dynamic FEA, Dover.
* Timoshenko & Goodier (1970), Theory of Elasticity, McGraw-Hill.
"""

from __future__ import annotations

from . import theory
from .api import (
    GRAVITY,
    CantileverResult,
    StretchResult,
    TwistResult,
    cantilever,
    stretch,
    twist,
)
from .material import Material, validate_elastic_constants
from .measure import face_area, face_average, face_centroid, face_rotation, lateral_strain
from .mesh import (
    FACE_NAMES,
    BoxDomain,
    Domain,
    MeshDomain,
    VoxelDomain,
    check_mesh,
    element_for,
)
from .solve import (
    SOLVERS,
    ConvergenceError,
    Dirichlet,
    FemModel,
    ModalSolution,
    Reaction,
    StaticSolution,
    Traction,
    TransientSolution,
    solve_modal,
    solve_static,
    solve_transient,
)
from .tet import (
    HalfSpace,
    SolidDomain,
    cut_surface,
    region_average,
    region_volume,
    surface_arrays,
    tetrahedralize,
)

__all__ = [
    "GRAVITY",
    "FACE_NAMES",
    "SOLVERS",
    "HalfSpace",
    "SolidDomain",
    "cut_surface",
    "BoxDomain",
    "CantileverResult",
    "ConvergenceError",
    "Dirichlet",
    "Domain",
    "FemModel",
    "Material",
    "MeshDomain",
    "ModalSolution",
    "Reaction",
    "StaticSolution",
    "StretchResult",
    "TransientSolution",
    "Traction",
    "TwistResult",
    "VoxelDomain",
    "cantilever",
    "check_mesh",
    "element_for",
    "face_area",
    "face_average",
    "face_centroid",
    "face_rotation",
    "lateral_strain",
    "region_average",
    "region_volume",
    "solve_modal",
    "solve_static",
    "solve_transient",
    "stretch",
    "surface_arrays",
    "tetrahedralize",
    "theory",
    "twist",
    "validate_elastic_constants",
]
