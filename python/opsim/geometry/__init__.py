"""Geometry: from a surface mesh to a particle body.

* :mod:`~opsim.geometry.mesh` — loading (trimesh, meshio) and solid checks, with repair;
* :mod:`~opsim.geometry.primitives` — box, sphere, capsule, torus and built-in characters;
* :mod:`~opsim.geometry.sampling` — lattice and blue-noise filling, voxel occupancy,
  connectivity;
* :mod:`~opsim.geometry.ellipsoids` — per-particle ellipsoids fitted to the surface;
* :func:`body_from_mesh` (also :meth:`opsim.Body.from_mesh`).

>>> from opsim.geometry import primitives, body_from_mesh
>>> body = body_from_mesh(primitives.sphere(0.1), spacing=0.05, density=1000.0)
>>> body.n, round(body.mass, 3)
(32, 4.0)
"""

from .build import body_from_mesh, sample_mesh, transformed
from .ellipsoids import fit_ellipsoids
from .mesh import as_mesh, check_solid, load_mesh
from .primitives import PRIMITIVES, make_primitive
from .sampling import Sampling, Voxels, blue_noise, connectivity, contains, lattice

__all__ = [
    "PRIMITIVES",
    "Sampling",
    "Voxels",
    "as_mesh",
    "blue_noise",
    "body_from_mesh",
    "check_solid",
    "connectivity",
    "contains",
    "fit_ellipsoids",
    "lattice",
    "load_mesh",
    "make_primitive",
    "sample_mesh",
    "transformed",
]
