"""The simulation world: bodies, gravity, planes, and the time step (Rust engine).

Units are SI; gravity is along −z by default (z is up). See ``opsim._opsim.World`` for the
engine and ``docs/engine.md`` for the algorithm.
"""

from __future__ import annotations

import warnings
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np

from . import _opsim
from . import colliders as _col
from ._validate import (
    choice,
    finite,
    integer,
    nonnegative,
    points,
    positive,
    stiffness,
    vector,
)
from .body import Body
from .material import MaterialTerms

#: Bounds the engine enforces, checked here first so that a huge value is a ValueError naming
#: the argument (not an OverflowError, nor a pool of 2**63 threads).
MAX_ITERATIONS = 1_000_000
MAX_THREADS = 1024
MAX_STATIC_ITERATIONS = 100 * MAX_ITERATIONS
MAX_STEPS = 2**63 - 1
MAX_ANDERSON_DEPTH = 64
#: Names the engine accepts.
SOLVERS = ("jacobi", "gauss-seidel", "gauss_seidel")
INTEGRATORS = ("position-based", "position_based", "op", "physical")
PHYSICAL_SOLVERS = ("direct", "jacobi", "gauss-seidel", "gauss_seidel")
SCHEMES = ("implicit-euler", "euler", "midpoint", "implicit-midpoint")
STEP_METHODS = ("local-global", "newton")
ACCELERATIONS = ("none", "chebyshev", "anderson")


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
    iterations : shape-matching rounds per step (1 to 1e6).
    gravity : (3,) m/s².
    damping : velocity damping rate in 1/s (v ← v·(1 − damping·dt) after each step: a side
        effect of the step that damps every motion; for the physical integrator prefer
        ``rayleigh``).
    solver : "jacobi" (parallel) or "gauss-seidel" (serial).
    threads : worker threads (0: all cores, at most 1024). Results do not depend on it.
    integrator : "position-based" (OP, stiffness α, the default) or "physical" (implicit Euler
        on the spring-frame energy, stiffness k per group in 1/s²; see :mod:`opsim.model` and
        ``docs/theory.md``). The physical integrator's steady state does not depend on
        ``iterations``.
    physical_solver : global step of the physical integrator: "direct" (sparse solve, default),
        "jacobi" or "gauss-seidel".
    acceleration : "none", "chebyshev" (with ``chebyshev_rho``) or "anderson" (with
        ``anderson_depth``) for the physical integrator.
    scheme : time discretisation of the physical integrator: "implicit-euler" (the default;
        first order, strongly damps modes with ω·dt ≳ 1) or "midpoint" (implicit midpoint:
        second order, keeps the energy of a free vibration; damping then comes only from
        ``rayleigh`` and ``damping``). The midpoint rule damps nothing, so it needs each step
        converged, and a midpoint step continues past ``iterations`` until its gradient is 1e-4
        of where it started: with ``step_method="newton"`` by more iterations; with the
        local–global rounds by quasi-Newton iterations from the rounds' result (more rounds
        alone do not converge a stiff, nearly incompressible material: rubber, E = 1 MPa,
        ν = 0.45, dt = 1/60, diverged at 3 and 5 rounds before; ``docs/calibration.md``,
        "Accuracy at a budget"), or by more rounds where that does not apply (oriented
        particles, ``physical_solver`` other than "direct"). On bodies too large for the
        energy's Hessian to be assembled (above a 30³ cube) the rounds continue only while
        they still halve the gradient, and a step that ends unconverged (it adds energy) is
        counted in :attr:`unconverged_steps` and :meth:`step` raises a RuntimeWarning once per
        world: use ``scheme="implicit-euler"`` or a smaller ``dt`` there. The first midpoint step assembles and
        factors that Hessian (seconds for a 20³ cube), so
        step once before an interactive loop starts. :attr:`last_step_iterations` says how many
        a step took.
    step_method : how the physical integrator minimises each step: "local-global" (the
        default: ``iterations`` rounds of frames then global step) or "newton" (``iterations``
        L-BFGS iterations whose initial Hessian is the energy's Hessian at rest plus M/dt²:
        converges on stiff, nearly incompressible materials in a few iterations where the
        local–global rounds stall; ``docs/theory.md`` §6; with ``scheme="midpoint"`` a step
        continues past ``iterations`` until converged, :attr:`last_step_iterations`). A step in which a contact is possible
        (planes, colliders, particle contact on) or with oriented particles takes the
        local–global rounds instead (:attr:`last_step_newton` says which ran).
    rayleigh : Rayleigh damping (a₀ in 1/s, a₁ in s) of the physical integrator,
        C = a₀ M + a₁ K inside its implicit step: a mode of angular frequency ω gets the damping
        ratio ζ = a₀/(2ω) + a₁ω/2. a₁ acts on every spring's residual in its frame, so rigid
        motion is not damped; a₀ damps every velocity. ``opsim.Material(damping_ratio=ζ)`` sets
        a₁ = 2ζ/ω₁ for its body's first frequency ω₁. Default (0, 0): no damping. A
        position-based world refuses a nonzero value (it would be ignored).
    contact : particle–particle contact between bodies and within them (on by default;
        ``Body.contact`` turns it off for one body). Planes and colliders act either way.
    contact_friction : Coulomb friction between particles: μ, or (μ_static, μ_kinetic).
    contact_restitution : coefficient of restitution e in [0, 1] of particle and collider
        contacts (0: inelastic).
    contact_passes : particle–particle projection passes per round (1 to 64; more resolve deep
        impacts better, each costs a pass). On the position-based integrator the step's last
        round adds passes while a pair is deeper than 5 % of its contact distance (at most 8).
    contact_relaxation : over-relaxation ω in (0, 2) of the averaged contact corrections.

    Every call that fails raises ValueError naming the argument and leaves the world as it
    was (:meth:`add_body` included: a body is checked, and what its material sets computed,
    before the engine is touched).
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
        scheme: str = "implicit-euler",
        step_method: str = "local-global",
        rayleigh=(0.0, 0.0),
        contact: bool = True,
        contact_friction=(0.5, 0.4),
        contact_restitution: float = 0.0,
        contact_passes: int = 1,
        contact_relaxation: float = 1.5,
    ):
        dt = positive(dt, "dt")
        iterations = integer(iterations, "iterations", lo=1, hi=MAX_ITERATIONS)
        g = vector(gravity, "gravity", 3, allow_scalar=False)
        damping = nonnegative(damping, "damping")
        solver = choice(solver, "solver", SOLVERS)
        threads = integer(threads, "threads", lo=0, hi=MAX_THREADS)
        integrator = choice(integrator, "integrator", INTEGRATORS)
        physical_solver = choice(physical_solver, "physical_solver", PHYSICAL_SOLVERS)
        accel = _acceleration(acceleration, chebyshev_rho, anderson_depth)
        scheme = choice(scheme, "scheme", SCHEMES)
        step_method = choice(step_method, "step_method", STEP_METHODS)
        ray = _rayleigh(rayleigh)
        _rayleigh_applies(ray, integrator)
        self._w = _opsim.World(dt, iterations, tuple(g), damping, solver, threads)
        self._threads = threads
        self.bodies: list[BodyHandle] = []
        self._material_terms: dict = {}  # affine terms of the material bodies, by body index
        self._w.integrator = integrator
        self._w.physical_solver = physical_solver
        self._w.set_acceleration(*accel)
        self._w.scheme = scheme
        self._w.step_method = step_method
        self._w.set_rayleigh(*ray)
        self.set_contact(
            enabled=contact,
            friction=contact_friction,
            restitution=contact_restitution,
            passes=contact_passes,
            relaxation=contact_relaxation,
        )

    def settings(self) -> dict:
        """The solver settings as keyword arguments of :class:`World`: ``World(**w.settings())``
        is a world stepped the same way (without bodies or planes)."""
        name, rho, depth = self._w.acceleration
        return {
            "dt": self.dt,
            "iterations": self.iterations,
            "gravity": tuple(float(v) for v in self.gravity),
            "damping": self.damping,
            "solver": self.solver,
            "threads": self._threads,
            "integrator": self.integrator,
            "physical_solver": self.physical_solver,
            "acceleration": name,
            "chebyshev_rho": rho if name == "chebyshev" else 0.95,
            "anderson_depth": depth if name == "anderson" else 5,
            "scheme": self.scheme,
            "step_method": self.step_method,
            "rayleigh": self.rayleigh,
            **self._contact_settings(),
        }

    # --- scene --------------------------------------------------------------------------
    def add_body(self, body: Body) -> BodyHandle:
        """Copy a body into the world; returns its handle.

        Transactional: the body is checked again (:meth:`Body.validate`) and what its material
        sets is computed (:meth:`opsim.Material.terms`) before the engine is touched, so an
        error leaves the world exactly as it was."""
        if not isinstance(body, Body):
            raise ValueError(f"body: expected an opsim.Body, got {type(body).__name__}")
        body.validate()
        terms = body.material.terms(self, body) if body.material is not None else None
        self._check_rayleigh(terms)
        alpha, k = body.alpha, body.stiffness_k
        if terms is not None and terms.alpha is not None:
            alpha = np.full(body.n, terms.alpha)
        if terms is not None and terms.stiffness is not None:
            k = terms.stiffness
        pl = body.plasticity
        # The engine's add_body is one atomic call; material terms take more (snapshot).
        several = (terms is not None and terms.affine is not None) or not body.contact
        with self._transaction(several=several):
            start, count, gs, gc = self._w.add_body(
                body.positions,
                body.masses,
                [bool(b) for b in body.pinned],
                body.radii,
                alpha,
                body.oriented,
                body.mode,
                body.beta,
                body.orientations,
                body.edges,
                body.groups,
                None if pl is None else (pl.yield_, pl.creep, pl.max),
                stiffness=None if k is None else np.atleast_1d(np.asarray(k, np.float64)),
                lattice_sites=None if body.lattice is None else body.lattice - body.lattice.min(0),
            )
            h = BodyHandle(len(self.bodies), start, count, gs, gc, body)
            self.bodies.append(h)
            if not body.contact:
                _opsim.set_body_contact(self._w, h.index, False)
            if terms is not None and terms.affine is not None:
                self._set_affine(h, terms)
            if terms is not None and terms.rayleigh is not None:
                self._w.set_rayleigh(*terms.rayleigh)
        return h

    def _check_rayleigh(self, terms) -> None:
        """A material's damping is the world's Rayleigh damping (one per world): refuse one that
        differs from damping already set (by more than the 1e-6 to which the same material on
        the same body reproduces its a₁)."""
        ray = getattr(terms, "rayleigh", None)
        if ray is None:
            return
        now = self.rayleigh
        if now != (0.0, 0.0) and not np.allclose(now, ray, rtol=1e-6, atol=0.0):
            raise ValueError(
                f"damping_ratio: the material asks for Rayleigh damping (a0, a1) = {ray}, but "
                f"the world already has {now}; the physical integrator holds one Rayleigh "
                "damping per world (give the bodies the same damping, or set "
                "World.rayleigh yourself)"
            )

    def set_material_terms(self, body: BodyHandle | int, terms: MaterialTerms) -> None:
        """Set what a material computed for one of this world's bodies
        (:meth:`opsim.Material.terms`): α of its particles (position-based integrator), or k
        of its groups, its affine terms and the acceleration (physical). The terms must be
        for the world's integrator. On error nothing changes."""
        h = self._handle(body)
        if not isinstance(terms, MaterialTerms):
            raise ValueError(
                f"terms: expected opsim.material.MaterialTerms, got {type(terms).__name__}"
            )
        if choice(terms.integrator, "terms.integrator", INTEGRATORS) != self.integrator:
            raise ValueError(
                f"terms: computed for the {terms.integrator} integrator; the world runs "
                f"{self.integrator}"
            )
        if terms.alpha is not None:
            a = self.alpha
            a[h.slice] = finite(terms.alpha, "terms.alpha")
            self.alpha = a  # one engine call: atomic
        if terms.stiffness is None and terms.affine is None:
            return
        k = None if terms.stiffness is None else stiffness(terms.stiffness, "terms.stiffness")
        self._check_rayleigh(terms)
        with self._transaction(several=True):
            if terms.affine is not None:
                self._set_affine(h, terms)  # the call most likely to refuse goes first
            if k is not None:
                self._w.set_stiffness(h.group_start, h.group_count, np.atleast_1d(k))
            if terms.rayleigh is not None:
                self._w.set_rayleigh(*terms.rayleigh)

    def _set_affine(self, h: BodyHandle, terms: MaterialTerms) -> None:
        """Put the body's affine terms (its own group indices) in with those of the other
        material bodies; the engine holds one list for the world."""
        reg = dict(self._material_terms)
        reg[h.index] = terms.affine
        items = [(self.bodies[i].group_start, reg[i]) for i in sorted(reg)]
        groups = [int(g0 + g) for g0, t in items for g in t["groups"]]
        kinds = [s for _, t in items for s in t["kinds"]]
        metrics = np.concatenate([t["metrics"] for _, t in items]).reshape(-1, 3, 3)
        b = np.concatenate([t["b"] for _, t in items]).reshape(-1, 3)
        self._w.set_affine_terms(
            groups, kinds, np.ascontiguousarray(metrics, float), np.ascontiguousarray(b, float)
        )
        if terms.acceleration is not None and self.acceleration == "none":
            self.set_acceleration(terms.acceleration)
        self._material_terms = reg

    @contextmanager
    def _transaction(self, several: bool):
        """Undo a change that takes ``several`` engine calls if one of them fails: the engine
        state by its snapshot (where the extension has one; the inputs were checked before,
        so a failure is not expected), the Python side by copies. A single engine call is
        atomic and needs no snapshot (a snapshot copies the whole state)."""
        take = getattr(self._w, "snapshot", None) if several else None
        snap = take() if take is not None else None
        bodies, terms = list(self.bodies), dict(self._material_terms)
        try:
            yield
        except BaseException:
            if snap is not None:
                self._w.restore(snap)
            self.bodies[:] = bodies
            self._material_terms = terms
            raise

    def _handle(self, body) -> BodyHandle:
        """The handle of one of this world's bodies, from a handle or an index."""
        if isinstance(body, BodyHandle):
            i = body.index
            own = self.bodies[i] if 0 <= i < len(self.bodies) else None
            span = (body.start, body.count, body.group_start, body.group_count)
            if own is None or (own.start, own.count, own.group_start, own.group_count) != span:
                raise ValueError("body: the handle is not one of this world's bodies")
            return own
        i = integer(body, "body", lo=0)
        if i >= len(self.bodies):
            raise ValueError(f"body: no body {i}; the world has {len(self.bodies)}")
        return self.bodies[i]

    # --- contact ----------------------------------------------------------------------------
    def _contact_settings(self) -> dict:
        on, fs, fk, e, relax, passes = _opsim.contact_settings(self._w)
        return {
            "contact": on,
            "contact_friction": (fs, fk),
            "contact_restitution": e,
            "contact_passes": passes,
            "contact_relaxation": relax,
        }

    def set_contact(
        self, *, enabled=None, friction=None, restitution=None, passes=None, relaxation=None
    ) -> None:
        """Change the particle–particle contact settings (see :class:`World`); arguments left
        None keep their value. On error nothing changes."""
        on, fs, fk, e, relax, n = _opsim.contact_settings(self._w)
        if enabled is not None:
            if not isinstance(enabled, (bool, np.bool_)):
                raise ValueError(f"contact: expected True or False, got {enabled!r}")
            on = bool(enabled)
        if friction is not None:
            f = np.atleast_1d(np.asarray(friction, dtype=object))
            if f.shape not in ((1,), (2,)):
                raise ValueError(
                    f"contact_friction: expected μ or (μ_static, μ_kinetic), got {friction!r}"
                )
            fs = nonnegative(f[0], "contact_friction")
            fk = nonnegative(f[-1], "contact_friction")
            if fk > fs:
                raise ValueError(
                    f"contact_friction: the kinetic coefficient {fk} exceeds the static {fs}"
                )
        if restitution is not None:
            e = finite(restitution, "contact_restitution")
            if not 0.0 <= e <= 1.0:
                raise ValueError(f"contact_restitution: must lie in [0, 1], got {restitution!r}")
        if passes is not None:
            n = integer(passes, "contact_passes", lo=1, hi=64)
        if relaxation is not None:
            relax = finite(relaxation, "contact_relaxation")
            if not 0.0 < relax < 2.0:
                raise ValueError(f"contact_relaxation: must lie in (0, 2), got {relaxation!r}")
        _opsim.set_contact_settings(self._w, on, fs, fk, e, relax, n)

    @property
    def contact(self) -> bool:
        """Particle–particle contact on or off (planes and colliders act either way)."""
        return bool(_opsim.contact_settings(self._w)[0])

    @contact.setter
    def contact(self, on):
        self.set_contact(enabled=on)

    def set_body_contact(self, body: BodyHandle | int, on: bool) -> None:
        """Particle–particle contact of one body (with the others and with itself)."""
        h = self._handle(body)
        if not isinstance(on, (bool, np.bool_)):
            raise ValueError(f"on: expected True or False, got {on!r}")
        _opsim.set_body_contact(self._w, h.index, bool(on))

    @property
    def body_contact(self) -> list:
        """Per-body particle–particle contact switches."""
        return _opsim.body_contact(self._w)

    def add_collider(
        self,
        shape,
        *,
        position=(0.0, 0.0, 0.0),
        rotation=None,
        scale=1.0,
        friction: float = 0.5,
        velocity=None,
        angular_velocity=None,
        keyframes=None,
    ) -> int:
        """Add a static or scripted collider; returns its index.

        ``shape``: a ``trimesh.Trimesh`` (solid if watertight and consistently wound, else a
        two-sided surface) or a primitive dict (:mod:`opsim.colliders`). ``rotation``: a
        quaternion (x, y, z, w), a (3, 3) matrix or a scipy ``Rotation``; ``scale`` multiplies
        the shape's lengths before it is placed. Motion: fixed, or ``velocity`` (m/s) and
        ``angular_velocity`` (rad/s, about ``position``) from now on, or ``keyframes``
        [(time, position[, rotation]), ...] at world times. Particles are pushed out to their
        radius (their ellipsoid's extent along the surface normal), with friction μ, and a
        particle that crossed the surface during the step is put back on its side."""
        args = _col.shape_args(shape, scale)
        motion = _col.motion_args(velocity, angular_velocity, keyframes)
        pos = tuple(vector(position, "position", 3, allow_scalar=False))
        q = _col.quaternion(rotation)
        mu = nonnegative(friction, "friction")
        return _opsim.add_collider(self._w, position=pos, rotation=q, friction=mu, **args, **motion)

    @property
    def colliders(self) -> list:
        """The colliders as dicts: kind, position, rotation (x, y, z, w), friction, solid,
        motion."""
        return _opsim.colliders(self._w)

    def collider_pose(self, index: int, t: float | None = None):
        """(position, quaternion (x, y, z, w)) of collider ``index`` at world time ``t``
        (default: now)."""
        i = integer(index, "index", lo=0)
        t = self.time if t is None else finite(t, "t")
        p, q = _opsim.collider_pose(self._w, i, t)
        return np.array(p), np.array(q)

    def clear_colliders(self) -> None:
        """Remove every collider."""
        _opsim.clear_colliders(self._w)

    def contact_stats(self) -> dict:
        """The last step's contact: candidate pairs, pairs in contact, particles touching a
        collider; since the world was made: Verlet-list ``rebuilds``, of which
        ``partial_rebuilds`` refreshed only the particles that had moved (``refreshed`` of them
        in all), and ``final_passes`` of the final projection; and ``seconds`` spent in contact
        (broad phase, pair and collider passes, velocity pass) since the world was made or the
        timer reset, split into ``broad_seconds``, ``pair_seconds``, ``collider_seconds`` and
        ``velocity_seconds``."""
        return _opsim.contact_stats(self._w)

    def reset_contact_timer(self) -> None:
        """Set the accumulated contact time of :meth:`contact_stats` to zero."""
        _opsim.reset_contact_timer(self._w)

    def add_plane(self, normal=(0.0, 0.0, 1.0), offset: float = 0.0, friction: float = 0.5):
        """Half-space normal·x ≥ offset (the ground by default) with friction μ."""
        n = vector(normal, "normal", 3, allow_scalar=False)
        offset = finite(offset, "offset")
        friction = nonnegative(friction, "friction")
        self._w.add_plane(tuple(n), offset, friction)

    def add_ground(self, height: float = 0.0, friction: float = 0.5):
        """The plane z = height."""
        self.add_plane((0.0, 0.0, 1.0), finite(height, "height"), friction)

    @property
    def planes(self) -> list[tuple]:
        """Planes as (normal, offset, friction)."""
        return self._w.planes()

    # --- kinematic pins and attachments -----------------------------------------------------
    def _particles(self, particles, name: str = "particles") -> list:
        """Particle indices from indices or a boolean mask over the world's particles."""
        a = np.asarray(particles)
        if a.dtype == bool:
            if a.shape != (self.num_particles,):
                raise ValueError(
                    f"{name}: a mask needs {self.num_particles} entries, got shape {a.shape}"
                )
            a = np.flatnonzero(a)
        a = np.atleast_1d(a)
        if a.ndim != 1 or (a.size and not np.issubdtype(a.dtype, np.integer)):
            raise ValueError(f"{name}: expected particle indices or a boolean mask")
        if a.size == 0:
            raise ValueError(f"{name}: no particle given")
        if a.min() < 0 or a.max() >= self.num_particles:
            bad = int(a[(a < 0) | (a >= self.num_particles)][0])
            raise ValueError(f"{name}: particle {bad} outside 0..{self.num_particles}")
        return [int(i) for i in a]

    def pin_motion(
        self, particles, *, velocity=None, angular_velocity=None, keyframes=None, pivot=None
    ) -> int:
        """Pin ``particles`` (indices or a boolean mask) and move them rigidly from now on.

        ``velocity`` (m/s) and ``angular_velocity`` (rad/s, about ``pivot``): constant, from
        the current time; or ``keyframes`` ``[(time, displacement[, rotation]), ...]`` at world
        times (strictly increasing): the displacement of ``pivot`` from where it is now and a
        rotation about it (quaternion (x, y, z, w), (3, 3) matrix or scipy ``Rotation``),
        interpolated linearly and by slerp, the first before the first time and the last after
        the last. ``pivot`` defaults to the particles' centroid. A keyframe that only
        translates is hit exactly. Each step ends with the particles on their path and with
        the velocity of their displacement, which contact and friction see. Returns the
        motion's index; a particle follows one motion at a time (:meth:`clear_pin_motions`)."""
        idx = self._particles(particles)
        motion = _col.motion_args(velocity, angular_velocity, keyframes)
        c = None if pivot is None else tuple(vector(pivot, "pivot", 3, allow_scalar=False))
        return _opsim.pin_motion(self._w, idx, pivot=c, **motion)

    def attach_to_collider(self, particles, collider: int) -> int:
        """Pin ``particles`` (indices or a boolean mask) to collider ``collider``: from now
        on they move rigidly with it (its velocity or keyframes). Returns the motion's index;
        :meth:`clear_colliders` releases them (they stay pinned where they are)."""
        idx = self._particles(particles)
        c = integer(collider, "collider", lo=0)
        return _opsim.attach_to_collider(self._w, idx, c)

    @property
    def pin_motions(self) -> list:
        """The pin motions as dicts: ``particles``, ``kind`` ("fixed", "velocity",
        "keyframes" or "collider"), ``collider`` and ``pivot``."""
        return _opsim.pin_motions(self._w)

    def clear_pin_motions(self) -> None:
        """Stop every pin motion; the particles stay pinned where they are."""
        _opsim.clear_pin_motions(self._w)

    def set_pin_targets(self, indices, positions) -> None:
        """Where pinned particles ``indices`` are at the end of the next step (m): they move
        there along a straight line, with velocity (target − x)/dt, overriding their motion
        for that step; afterwards they stay put. Calls before a step add up (a later target for
        the same particle wins). For a path computed in Python each step, see
        ``step(n, pin_callback=...)``."""
        idx = self._particles(indices, "indices")
        y = points(positions, "positions", len(idx))
        _opsim.set_pin_targets(self._w, idx, y)

    def attach(self, a, b, *, compliance: float = 0.0) -> int:
        """Attach particle ``a[k]`` to particle ``b[k]`` (of another body, or the same):
        a distance constraint at their current distance (zero length where they coincide),
        ``compliance`` c = 1/k in m/N (0: hard). Solved by XPBD in every contact pass of both
        integrators: stable for any compliance; at rest a link carries the weight hanging from
        it and stretches by c times that. Returns the index of the first new attachment."""
        ia, ib = self._particles(a, "a"), self._particles(b, "b")
        c = nonnegative(compliance, "compliance")
        return _opsim.attach(self._w, ia, ib, c)

    @property
    def attachments(self) -> dict:
        """The attachments as arrays: ``a``, ``b``, ``rest`` (m) and ``compliance`` (m/N)."""
        a, b, rest, c = _opsim.attachments(self._w)
        return {"a": a, "b": b, "rest": rest, "compliance": c}

    def attachment_tensions(self) -> np.ndarray:
        """Tension (N) of every attachment in the last step (negative: it pushes)."""
        return np.asarray(_opsim.attachment_tensions(self._w))

    def clear_attachments(self) -> None:
        """Remove every attachment."""
        _opsim.clear_attachments(self._w)

    # --- stepping -----------------------------------------------------------------------
    def step(self, n: int = 1, *, pin_callback=None) -> None:
        """Advance ``n`` steps.

        ``pin_callback(world, t)``, if given, is called before each step with the time ``t``
        the step ends at and returns ``(indices, positions)`` of pinned particles — where they
        are at ``t`` (as :meth:`set_pin_targets`) — or None to leave them to their motion. A
        bad return value raises ValueError before that step; the steps before it stay taken."""
        n = integer(n, "n", lo=0, hi=MAX_STEPS)
        if pin_callback is None:
            self._w.step(n)
            self._warn_unconverged()
            return
        if not callable(pin_callback):
            raise ValueError(f"pin_callback: expected a function, got {pin_callback!r}")
        for _ in range(n):
            got = pin_callback(self, self.time + self.dt)
            if got is not None:
                try:
                    idx, pos = got
                except (TypeError, ValueError):
                    raise ValueError(
                        "pin_callback: must return (indices, positions) or None"
                    ) from None
                self.set_pin_targets(idx, pos)
            self._w.step(1)
            self._warn_unconverged()

    def _warn_unconverged(self) -> None:
        # Once per world: an unconverged midpoint step adds energy, so it must not pass silently.
        if self._w.unconverged_steps and not getattr(self, "_warned_unconverged", False):
            self._warned_unconverged = True
            warnings.warn(
                f"opsim: {self._w.unconverged_steps} midpoint step(s) ended unconverged "
                "(gradient above 1e-4 of its start after the bounded iterations, e.g. a body "
                "too large for the assembled Hessian): the midpoint rule then adds energy. Use "
                'scheme="implicit-euler" or a smaller dt (World.last_step_converged, '
                "World.unconverged_steps).",
                RuntimeWarning,
                stacklevel=3,
            )

    # --- parameters ---------------------------------------------------------------------
    dt = property(lambda s: s._w.dt, lambda s, v: setattr(s._w, "dt", positive(v, "dt")))
    iterations = property(
        lambda s: s._w.iterations,
        lambda s, v: setattr(s._w, "iterations", integer(v, "iterations", lo=1, hi=MAX_ITERATIONS)),
    )
    gravity = property(
        lambda s: np.array(s._w.gravity),
        lambda s, v: setattr(s._w, "gravity", tuple(vector(v, "gravity", 3, allow_scalar=False))),
    )
    damping = property(
        lambda s: s._w.damping,
        lambda s, v: setattr(s._w, "damping", nonnegative(v, "damping")),
    )
    solver = property(
        lambda s: s._w.solver, lambda s, v: setattr(s._w, "solver", choice(v, "solver", SOLVERS))
    )

    @property
    def threads(self) -> int:
        """Worker threads for the parallel loops (0: all cores); assign to change them."""
        return self._threads

    @threads.setter
    def threads(self, n: int):
        self.set_threads(n)

    def set_threads(self, n: int) -> None:
        """Worker threads for the parallel loops (0: all cores, at most 1024)."""
        n = integer(n, "threads", lo=0, hi=MAX_THREADS)
        self._w.set_threads(n)
        self._threads = n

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
    def num_affine_terms(self) -> int:
        """Affine terms of the physical solver (surface completion and volume terms that
        materials set, :meth:`set_material_terms`)."""
        return self._w.affine_term_count

    @property
    def num_lattice_bodies(self) -> int:
        """Bodies on the lattice box-sum path: particles on the sites of a cubic lattice (all of
        them, or a part, as a mesh filled on a lattice; any order) whose groups are exactly the
        occupied sites of the 3×3×3 stencils (group radius in [√3 h, 2h)), rigid or linear,
        without plasticity."""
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
    @property
    def integrator(self) -> str:
        """ "position-based" (OP, stiffness α) or "physical" (stiffness k)."""
        return self._w.integrator

    @integrator.setter
    def integrator(self, v) -> None:
        v = choice(v, "integrator", INTEGRATORS)
        if v != "physical" and any(a > 0 for a in self.rayleigh):
            raise ValueError(
                f"integrator: this world has Rayleigh damping {self.rayleigh}, which only the "
                "physical integrator applies (set rayleigh = (0, 0) first)"
            )
        self._w.integrator = v

    scheme = property(
        lambda s: s._w.scheme,
        lambda s, v: setattr(s._w, "scheme", choice(v, "scheme", SCHEMES)),
        doc='Time scheme of the physical integrator: "implicit-euler" or "midpoint".',
    )

    step_method = property(
        lambda s: s._w.step_method,
        lambda s, v: setattr(s._w, "step_method", choice(v, "step_method", STEP_METHODS)),
        doc='Minimiser of the physical step: "local-global" or "newton" (see :class:`World`).',
    )

    @property
    def last_step_newton(self) -> bool:
        """Whether the last physical step took the quasi-Newton iteration (``step_method =
        "newton"`` falls back to local–global where a contact is possible or particles are
        oriented)."""
        return bool(self._w.last_step_newton)

    @property
    def last_step_iterations(self) -> int:
        """Iterations the last physical step took (quasi-Newton iterations, then local–global
        rounds where it fell back to them): ``iterations``, or more under the midpoint scheme,
        which continues a step until its gradient is 1e-4 of where it started (quasi-Newton: at
        most 4 × ``iterations`` + 4; local–global rounds: at most 10 × ``iterations`` + 4): an
        unconverged midpoint step adds energy, and a gel bar at 1 quasi-Newton iteration grew
        17-fold in 200 steps without it."""
        return int(self._w.last_step_iterations)

    @property
    def last_step_converged(self) -> bool:
        """Whether the last midpoint step reached its tolerance (gradient 1e-4 of its start;
        True for implicit Euler). A step on a body too large for the assembled Hessian (above
        ``MAX_HESSIAN_WORK``, e.g. a 35³ cube) continues its local–global rounds only while they
        still halve the gradient (at most 10 × ``iterations`` + 4), and any midpoint step may
        end above it at its bound: it then adds energy, and :meth:`step` warns (RuntimeWarning,
        once per world; use ``scheme="implicit-euler"`` or a smaller ``dt``)."""
        return bool(self._w.last_step_converged)

    @property
    def unconverged_steps(self) -> int:
        """Midpoint steps so far that ended unconverged (:attr:`last_step_converged`)."""
        return int(self._w.unconverged_steps)

    @property
    def rayleigh(self) -> tuple[float, float]:
        """Rayleigh damping (a₀ in 1/s, a₁ in s) of the physical integrator: C = a₀ M + a₁ K,
        ζ = a₀/(2ω) + a₁ω/2 for a mode of angular frequency ω (``docs/theory.md`` §6.2)."""
        return tuple(float(v) for v in self._w.rayleigh)

    @rayleigh.setter
    def rayleigh(self, v) -> None:
        ray = _rayleigh(v)
        _rayleigh_applies(ray, self.integrator)
        self._w.set_rayleigh(*ray)

    physical_solver = property(
        lambda s: s._w.physical_solver,
        lambda s, v: setattr(
            s._w, "physical_solver", choice(v, "physical_solver", PHYSICAL_SOLVERS)
        ),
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
        self._w.set_acceleration(*_acceleration(name, chebyshev_rho, anderson_depth))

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
        or one value per group.

        On a body given an :class:`opsim.Material` this changes the springs (the shear part)
        only: the volume and surface terms `Material.attach` set keep their values, so the body
        no longer has that material's (E, ν). Attach a new ``Material`` to change it."""
        if body is None:
            start, count = 0, self.num_groups
        else:
            h = self._handle(body)
            start, count = h.group_start, h.group_count
        k = stiffness(k, "k", count)
        self._w.set_stiffness(start, count, np.atleast_1d(k))

    def energy(self) -> float:
        """Spring-frame energy E(x) (J) of the current state: Σ_k (k_k/2) Σ_i m_i |x_i − g_ik|²
        plus the ellipsoid terms, every frame at its equilibrium (``docs/theory.md`` §6)."""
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
        method: str = "newton",
    ) -> StaticResult:
        """Static equilibrium under gravity with the pinned particles fixed: minimise
        E(x) − Σ m g·x. Positions are updated in place, velocities zeroed.

        ``method="newton"`` (default): Newton–Krylov — conjugate gradients on the energy's
        Hessian (products by differences of the exact gradient), preconditioned with the
        Hessian at the start (sparse, factored once), with a line search
        (``crates/opsim-core/src/physical/statics.rs``); an iteration is one Newton step. It
        converges where the local–global iteration stalls (a 4-across cylinder with a material
        at ν = 0.45: residual below 1e-8 in ≤ 10 steps, the local–global iteration still above
        1e-5 after 300, ``tests/test_material_statics.py``).
        It is used for bodies with affine terms (a material's volume and surface terms, goal
        modes), where the local–global iteration's matrix and the Hessian part. Bodies without
        them (plain springs: the two are close), with free oriented particles or very large
        ones (a preconditioner above 2e7 entries), and ``solver``/``acceleration`` other than
        "direct"/"anderson", take the local–global iteration, as does ``method="local-global"``:
        the physical model's local–global iteration (direct global step with Anderson
        acceleration by default; ``anderson_depth`` 20, not the stepping default 5: on a
        calibrated 24×4×4 bar with volume terms it cut the iterations to 1e-3 from 406 to 82,
        ``docs/calibration.md``).

        Stops when ‖∇E − M g‖ / ‖M g‖ over the free particles is below ``tol`` (rounding
        leaves a floor near 1e-10 for stiff bodies). ``probe``
        (particle indices) records their mean position before and after every iteration.
        Raises ValueError for a body without pinned particles.
        """
        it = integer(max_iterations, "max_iterations", lo=0, hi=MAX_STATIC_ITERATIONS)
        tol = nonnegative(tol, "tol")
        solver = choice(solver, "solver", PHYSICAL_SOLVERS)
        accel = _acceleration(acceleration, chebyshev_rho, anderson_depth)
        method = choice(method, "method", ("newton", "local-global"))
        pr = None
        if probe is not None:
            pr = [
                integer(i, "probe", lo=0, hi=self.num_particles - 1)
                for i in np.atleast_1d(np.asarray(probe)).tolist()
            ]
            if not pr:
                raise ValueError("probe: expected particle indices, got none")
        d = self._w.solve_static(it, tol, solver, *accel, pr, method)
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


def _rayleigh_applies(ray, integrator: str) -> None:
    """Rayleigh damping acts inside the physical integrator's implicit step only."""
    if integrator != "physical" and any(a > 0 for a in ray):
        raise ValueError(
            f"rayleigh: damps the physical integrator only, this world is {integrator} "
            "(use damping, or integrator='physical')"
        )


def _rayleigh(v) -> tuple[float, float]:
    """Checked (a₀, a₁) of the Rayleigh damping."""
    try:
        a0, a1 = v
    except (TypeError, ValueError):
        raise ValueError(f"rayleigh: expected (a0, a1), got {v!r}") from None
    return nonnegative(a0, "rayleigh[0] (a0)"), nonnegative(a1, "rayleigh[1] (a1)")


def _acceleration(name, chebyshev_rho, anderson_depth) -> tuple[str, float, int]:
    """Checked arguments of the engine's set_acceleration."""
    name = choice(name, "acceleration", ACCELERATIONS)
    rho = finite(chebyshev_rho, "chebyshev_rho")
    if name == "chebyshev" and not 0.0 < rho < 1.0:
        raise ValueError(f"chebyshev_rho: must lie in (0, 1), got {chebyshev_rho!r}")
    depth = integer(anderson_depth, "anderson_depth", lo=1, hi=MAX_ANDERSON_DEPTH)
    return name, rho, depth
