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
    integrator : "position-based" (OP, stiffness α, the default) or "physical" (implicit Euler
        on the spring-frame energy, stiffness k per group in 1/s²; see :mod:`opsim.model` and
        ``docs/theory.md``). The physical integrator's steady state does not depend on
        ``iterations``.
    physical_solver : global step of the physical integrator: "direct" (sparse solve, default),
        "jacobi" or "gauss-seidel".
    acceleration : "none", "chebyshev" (with ``chebyshev_rho``) or "anderson" (with
        ``anderson_depth``) for the physical integrator.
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
        integrator: str = "position-based",
        physical_solver: str = "direct",
        acceleration: str = "none",
        chebyshev_rho: float = 0.95,
        anderson_depth: int = 5,
    ):
        dt = positive(dt, "dt")
        if int(iterations) != iterations or iterations < 1:
            raise ValueError(f"iterations: must be an integer >= 1, got {iterations!r}")
        g = vector(gravity, "gravity", 3, allow_scalar=False)
        if int(threads) != threads or threads < 0:
            raise ValueError(f"threads: must be an integer >= 0, got {threads!r}")
        self._w = _opsim.World(dt, int(iterations), tuple(g), float(damping), solver, int(threads))
        self.bodies: list[BodyHandle] = []
        self._material_terms: dict = {}  # opsim.Material's affine terms, by body index
        self._w.integrator = integrator
        self._w.physical_solver = physical_solver
        self.set_acceleration(
            acceleration, chebyshev_rho=chebyshev_rho, anderson_depth=anderson_depth
        )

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
        k = getattr(body, "stiffness_k", None)
        if k is not None:
            self._w.set_stiffness(gs, gc, np.atleast_1d(np.asarray(k, np.float64)))
        self.bodies.append(h)
        mat = body.extra.get("material") if body.extra else None
        if mat is not None:  # opsim.Material: solver parameters from (E, nu, density)
            mat.configure(self, h)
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

    @property
    def num_lattice_bodies(self) -> int:
        """Bodies on the lattice box-sum path: full cubic lattices whose groups are exactly the
        3×3×3 stencils (group radius in [√3 h, 2h)), rigid or linear, without plasticity."""
        return self._w.num_lattice_bodies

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

    # --- physical integrator (spring-frame energy, stiffness k) ---------------------------
    integrator = property(
        lambda s: s._w.integrator,
        lambda s, v: setattr(s._w, "integrator", v),
        doc='"position-based" (OP, stiffness α) or "physical" (stiffness k).',
    )
    physical_solver = property(
        lambda s: s._w.physical_solver,
        lambda s, v: setattr(s._w, "physical_solver", v),
        doc='Global step of the physical integrator: "direct", "jacobi" or "gauss-seidel".',
    )

    @property
    def acceleration(self) -> str:
        """Acceleration of the physical integrator ("none", "chebyshev", "anderson")."""
        return self._w.acceleration[0]

    @acceleration.setter
    def acceleration(self, v: str):
        self.set_acceleration(v)

    def set_acceleration(
        self, name: str, *, chebyshev_rho: float = 0.95, anderson_depth: int = 5
    ) -> None:
        """Acceleration of the physical integrator: "none", "chebyshev" (Wang 2015, with an
        estimate ``chebyshev_rho`` in (0, 1) of the plain iteration's spectral radius) or
        "anderson" (mixing of ``anderson_depth`` iterates, energy-safeguarded)."""
        self._w.set_acceleration(
            str(name), float(chebyshev_rho), _int(anderson_depth, "anderson_depth")
        )

    @property
    def stiffness(self) -> np.ndarray:
        """(G,) spring stiffness k per group (1/s², per unit mass) of the physical model;
        assign a scalar or a (G,) array."""
        return self._w.stiffness()

    @stiffness.setter
    def stiffness(self, v):
        self.set_stiffness(v)

    def set_stiffness(self, k, body: BodyHandle | int | None = None) -> None:
        """Set the stiffness k (1/s², > 0) of every group, or of one body's groups: a scalar
        or one value per group."""
        if body is None:
            start, count = 0, self.num_groups
        else:
            h = body if isinstance(body, BodyHandle) else self.bodies[int(body)]
            start, count = h.group_start, h.group_count
        arr = np.atleast_1d(np.asarray(k, np.float64))
        if arr.ndim != 1:
            raise ValueError(f"k: expected a scalar or a 1-D array, got shape {arr.shape}")
        self._w.set_stiffness(start, count, arr)

    def energy(self) -> float:
        """Spring-frame energy E(x) (J) of the current state: Σ_k (k_k/2) Σ_i m_i |x_i − g_ik|²
        plus the ellipsoid terms, every frame at its equilibrium (``THEORY.md`` §6)."""
        return self._w.energy()

    def energy_gradient(self):
        """(E, ∂E/∂x (N, 3) in N) of the current state; −∂E/∂x_i = Σ_k k_k m_i (g_ik − x_i)."""
        return self._w.energy_gradient()

    def solve_static(
        self,
        *,
        max_iterations: int = 1000,
        tol: float = 1e-9,
        solver: str = "direct",
        acceleration: str = "anderson",
        chebyshev_rho: float = 0.95,
        anderson_depth: int = 20,
        probe=None,
    ) -> StaticResult:
        """Static equilibrium under gravity with the pinned particles fixed: minimise
        E(x) − Σ m g·x by the physical model's local–global iteration (default: direct global
        step with Anderson acceleration). Positions are updated in place, velocities zeroed.
        ``anderson_depth`` 20 (not the stepping default 5): on a calibrated 24×4×4 bar with
        volume terms it cut the iterations to 1e-3 from 406 to 82
        (``docs/calibration.md``).

        Stops when ‖∇E − M g‖ / ‖M g‖ over the free particles is below ``tol`` (rounding
        leaves a floor near 1e-10 for stiff bodies). ``probe``
        (particle indices) records their mean position before and after every iteration.
        Raises ValueError for a body without pinned particles.
        """
        it = _int(max_iterations, "max_iterations", lo=0)
        tol = float(tol)
        if not (np.isfinite(tol) and tol >= 0):
            raise ValueError(f"tol: must be finite and >= 0, got {tol!r}")
        pr = None
        if probe is not None:
            pr = [int(i) for i in np.atleast_1d(np.asarray(probe, dtype=np.int64))]
            if not pr or min(pr) < 0:
                raise ValueError("probe: expected non-negative particle indices")
        d = self._w.solve_static(
            it,
            tol,
            solver,
            acceleration,
            float(chebyshev_rho),
            _int(anderson_depth, "anderson_depth"),
            pr,
        )
        return StaticResult(
            iterations=d["iterations"],
            residual=d["residual"],
            converged=d["converged"],
            energy=d["energy"],
            probe_history=d.get("probe_history"),
        )

    def physical_step_trace(self) -> np.ndarray:
        """Take one physical step; return the step's objective Φ (J) before and after every
        local–global iteration (non-increasing without acceleration)."""
        return np.array(self._w.physical_step_trace())


@dataclass(frozen=True)
class StaticResult:
    """Outcome of :meth:`World.solve_static`."""

    iterations: int
    residual: float
    converged: bool
    energy: float
    probe_history: np.ndarray | None = None


def _int(v, name: str, lo: int = 1) -> int:
    if int(v) != v or v < lo:
        raise ValueError(f"{name}: must be an integer >= {lo}, got {v!r}")
    return int(v)
