"""opsim: Shape Matching and Oriented Particles soft bodies."""
from . import _opsim

__all__ = ["_opsim"]
