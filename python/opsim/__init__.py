"""opsim: Shape Matching and Oriented Particles soft bodies.

The engine (Rust, ``opsim._opsim``) runs Shape Matching [SM05] and Oriented Particles [OP11];
this package gives it a notebook-friendly API:

>>> import opsim
>>> world = opsim.World(dt=1 / 60, iterations=10)
>>> body = world.add_body(opsim.Body.box((0.4, 0.4, 0.4), spacing=0.1).translated((0, 0, 0.5)))
>>> world.add_ground()
>>> world.step(60)
>>> bool(world.positions[:, 2].min() > 0)
True
"""

from . import _opsim
from .body import Body, Plasticity
from .kernels import ShapeMatch, polar_rotation, shape_match
from .material import Material
from .scene import Scene
from .world import BodyHandle, World

__version__ = "0.1.0"

__all__ = [
    "Body",
    "BodyHandle",
    "Material",
    "Plasticity",
    "Scene",
    "ShapeMatch",
    "World",
    "polar_rotation",
    "shape_match",
    "_opsim",
]
