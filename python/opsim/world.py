"""The simulation world: bodies, gravity, planes, and the time step (Rust engine).

Units are SI; gravity is along −z by default (z is up). See ``opsim._opsim.World`` for the
engine and ``docs/engine.md`` for the algorithm.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import _opsim
from ._validate import points, positive, vector
from .body import Body


@dataclass(frozen=True)
class BodyHandle:
    """Where a body lives inside a world."""

    index: int
    start: int
    count: int
    group_start: int
    group_count: int
    body: Body

    @property
    def slice(self) -> slice:
        """Slice of the world's particle arrays belonging to this body."""
        return slice(self.start, self.start + self.count)


class World:
    """A world of soft bodies stepped by Oriented Particles / Shape Matching.

    Parameters
    ----------
    dt : time step in s (> 0).
    iterations : shape-matching rounds per step (>= 1).
    gravity : (3,) m/s².
    damping : velocity damping rate in 1/s (v ← v·(1 − damping·dt)).
    solver : "jacobi" (parallel) or "gauss-seidel" (serial).
    threads : worker threads (0: all cores). Results do not depend on it.
    """

    def __init__(
        self,
        *,
        dt: float = 1 / 60,
        iterations: int = 10,
        gravity=(0.0, 0.0, -9.81),
        damping: float = 0.0,
        solver: str = "jacobi",
        threads: int = 0,
    ):
        dt = positive(dt, "dt")
        if int(iterations) != iterations or iterations < 1:
            raise ValueError(f"iterations: must be an integer >= 1, got {iterations!r}")
        g = vector(gravity, "gravity", 3, allow_scalar=False)
        if int(threads) != threads or threads < 0:
            raise ValueError(f"threads: must be an integer >= 0, got {threads!r}")
        self._w = _opsim.World(dt, int(iterations), tuple(g), float(damping), solver, int(threads))
        self.bodies: list[BodyHandle] = []

    # --- scene --------------------------------------------------------------------------
    def add_body(self, body: Body) -> BodyHandle:
        """Copy a body into the world; returns its handle."""
        if not isinstance(body, Body):
            raise ValueError(f"body: expected an opsim.Body, got {type(body).__name__}")
        pl = body.plasticity
        start, count, gs, gc = self._w.add_body(
            body.positions,
            body.masses,
            [bool(b) for b in body.pinned],
            body.radii,
            body.alpha,
            bool(body.oriented),
            body.mode,
            float(body.beta),
            body.orientations,
            body.edges,
            None if body.groups is None else [list(map(int, g)) for g in body.groups],
            None if pl is None else (float(pl.yield_), float(pl.creep), float(pl.max)),
        )
        h = BodyHandle(len(self.bodies), start, count, gs, gc, body)
        self.bodies.append(h)
        return h

    def add_plane(self, normal=(0.0, 0.0, 1.0), offset: float = 0.0, friction: float = 0.5):
        """Half-space normal·x ≥ offset (the ground by default) with friction μ."""
        n = vector(normal, "normal", 3, allow_scalar=False)
        self._w.add_plane(tuple(n), float(offset), float(friction))

    def add_ground(self, height: float = 0.0, friction: float = 0.5):
        """The plane z = height."""
        self.add_plane((0.0, 0.0, 1.0), height, friction)

    @property
    def planes(self) -> list[tuple]:
        """Planes as (normal, offset, friction)."""
        return self._w.planes()

    # --- stepping -----------------------------------------------------------------------
    def step(self, n: int = 1) -> None:
        """Advance ``n`` steps."""
        if int(n) != n or n < 0:
            raise ValueError(f"n: must be an integer >= 0, got {n!r}")
        self._w.step(int(n))

    # --- parameters ---------------------------------------------------------------------
    dt = property(lambda s: s._w.dt, lambda s, v: setattr(s._w, "dt", positive(v, "dt")))
    iterations = property(
        lambda s: s._w.iterations, lambda s, v: setattr(s._w, "iterations", _int(v, "iterations"))
    )
    gravity = property(
        lambda s: np.array(s._w.gravity),
        lambda s, v: setattr(s._w, "gravity", tuple(vector(v, "gravity", 3, allow_scalar=False))),
    )
    damping = property(lambda s: s._w.damping, lambda s, v: setattr(s._w, "damping", float(v)))
    solver = property(lambda s: s._w.solver, lambda s, v: setattr(s._w, "solver", v))

    def set_threads(self, n: int) -> None:
        """Worker threads for the parallel loops (0: all cores)."""
        self._w.set_threads(_int(n, "threads", lo=0))

    @property
    def time(self) -> float:
        """Simulated time in s."""
        return self._w.time

    @property
    def num_particles(self) -> int:
        return self._w.num_particles

    @property
    def num_groups(self) -> int:
        return self._w.num_groups

    @property
    def num_memberships(self) -> int:
        """Total group memberships (Σ group sizes): the work of one shape-matching round."""
        return self._w.num_memberships

    # --- state --------------------------------------------------------------------------
    @property
    def positions(self) -> np.ndarray:
        """(N, 3) positions (a copy); assign to set them."""
        return self._w.positions

    @positions.setter
    def positions(self, v):
        self._w.positions = points(v, "positions", self.num_particles)

    @property
    def velocities(self) -> np.ndarray:
        """(N, 3) velocities; assign to set them."""
        return self._w.velocities

    @velocities.setter
    def velocities(self, v):
        self._w.velocities = points(v, "velocities", self.num_particles)

    @property
    def orientations(self) -> np.ndarray:
        """(N, 4) unit quaternions (x, y, z, w); assign to set them."""
        return self._w.orientations

    @orientations.setter
    def orientations(self, v):
        self._w.orientations = points(v, "orientations", self.num_particles, cols=4)

    @property
    def angular_velocities(self) -> np.ndarray:
        """(N, 3) angular velocities in rad/s; assign to set them."""
        return self._w.angular_velocities

    @angular_velocities.setter
    def angular_velocities(self, v):
        self._w.angular_velocities = points(v, "angular_velocities", self.num_particles)

    rest_positions = property(lambda s: s._w.rest_positions, doc="(N, 3) rest positions.")
    rest_orientations = property(lambda s: s._w.rest_orientations, doc="(N, 4) rest orientations.")
    radii = property(lambda s: s._w.radii, doc="(N, 3) ellipsoid radii.")
    masses = property(lambda s: s._w.masses, doc="(N,) shape-matching masses.")

    @property
    def pinned(self) -> np.ndarray:
        """(N,) pin flags; assign to change them."""
        return np.array(self._w.pinned, bool)

    @pinned.setter
    def pinned(self, v):
        m = np.asarray(v, bool)
        if m.shape != (self.num_particles,):
            raise ValueError(f"pinned: expected {self.num_particles} flags, got {m.shape}")
        self._w.pinned = [bool(b) for b in m]

    @property
    def alpha(self) -> np.ndarray:
        """(N,) stiffness α per particle; assign a scalar or an array."""
        return self._w.alpha

    @alpha.setter
    def alpha(self, v):
        self._w.alpha = vector(v, "alpha", self.num_particles)

    def goal_maps(self):
        """Group rotations (G, 3, 3), centres (G, 3) and goals (M, 3) from the current state."""
        return self._w.goal_maps()

    def group_structure(self):
        """(offsets (G+1,), members (M,)) of all groups."""
        return self._w.group_structure()

    def linear_momentum(self) -> np.ndarray:
        return np.array(self._w.linear_momentum())

    def angular_momentum(self) -> np.ndarray:
        return np.array(self._w.angular_momentum())


def _int(v, name: str, lo: int = 1) -> int:
    if int(v) != v or v < lo:
        raise ValueError(f"{name}: must be an integer >= {lo}, got {v!r}")
    return int(v)
