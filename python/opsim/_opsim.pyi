"""Type stubs of the Rust extension ``opsim._opsim`` (bindings only; use the ``opsim`` API)."""

from typing import Any, Sequence

import numpy as np
from numpy.typing import NDArray

F = NDArray[np.float64]
I = NDArray[np.int64]

UNIQUE_TOL: float

def polar_rotation_batch(a: F) -> F: ...
def polar_rotation_svd(a: F) -> F: ...
def shape_match(
    rest: F,
    current: F,
    masses: F,
    rest_orientations: F | None = None,
    orientations: F | None = None,
    radii: F | None = None,
    mode: str = "rigid",
    beta: float = 0.0,
) -> dict[str, F]: ...
def radius_edges(points: F, radius: float) -> I: ...
def ellipsoid_closed_forms(
    mass: float,
    radii: Sequence[float],
    orientation: Sequence[float],
    rest_orientation: Sequence[float],
) -> tuple[F, F]: ...
def ellipsoid_second_moment(
    mass: float,
    radii: Sequence[float],
    orientation: Sequence[float],
    rest_orientation: Sequence[float],
    quadrature: Any = ...,
) -> Any: ...
def quadrature_rule(quadrature: Any = ...) -> Any: ...
def spring_frame_eval(
    rest: F,
    current: F,
    masses: F,
    k: float,
    rotation: F,
    translation: F,
    rest_orientations: F | None = None,
    orientations: F | None = None,
    radii: F | None = None,
    quadrature: Any = ...,
) -> dict[str, Any]: ...
def spring_frame_equilibrium(
    rest: F,
    current: F,
    masses: F,
    k: float,
    rest_orientations: F | None = None,
    orientations: F | None = None,
    radii: F | None = None,
    quadrature: Any = ...,
    random_starts: int = 2,
    seed: int = 24301,
) -> dict[str, Any]: ...
def verify_categories() -> list[str]: ...
def verify_model(
    groups: int,
    seed: int = 0,
    categories: Sequence[str] | None = None,
    quadrature_samples: int = 10000,
) -> Any: ...

class Skin:
    def __new__(cls, *args: Any, **kwargs: Any) -> Skin: ...
    def deform(self, positions: F, orientations: F) -> F: ...
    indices: I
    weights: F
    num_particles: int
    num_vertices: int

class WorldSnapshot:
    """An exact copy of a world's whole engine state (``World.snapshot``)."""

class World:
    def __new__(
        cls,
        dt: float,
        iterations: int,
        gravity: Sequence[float],
        damping: float,
        solver: str,
        threads: int,
    ) -> World: ...
    def add_body(
        self,
        positions: F,
        masses: F,
        pinned: list[bool],
        radii: F,
        alpha: F,
        oriented: bool,
        mode: str,
        beta: float,
        orientations: F | None = None,
        edges: I | None = None,
        groups: list[list[int]] | None = None,
        plasticity: tuple[float, float, float] | None = None,
        stiffness: F | None = None,
        lattice_sites: I | None = None,
    ) -> tuple[int, int, int, int]: ...
    def snapshot(self) -> WorldSnapshot: ...
    def restore(self, snapshot: WorldSnapshot) -> None: ...
    def add_plane(self, normal: Sequence[float], offset: float, friction: float) -> None: ...
    def planes(self) -> list[tuple[tuple[float, float, float], float, float]]: ...
    def clear_planes(self) -> None: ...
    def step(self, n: int) -> None: ...
    def set_threads(self, n: int) -> None: ...
    def goal_maps(self) -> tuple[F, F, F]: ...
    def group_structure(self) -> tuple[I, I]: ...
    def linear_momentum(self) -> list[float]: ...
    def angular_momentum(self) -> list[float]: ...
    def energy(self) -> float: ...
    def energy_gradient(self) -> Any: ...
    def set_stiffness(self, start: int, count: int, k: F) -> None: ...
    def stiffness(self) -> F: ...
    def set_acceleration(self, name: str, rho: float, depth: int) -> None: ...
    def solve_static(
        self,
        max_iterations: int,
        tol: float,
        solver: str,
        acceleration: str,
        chebyshev_rho: float,
        anderson_depth: int,
        probe: Sequence[int] | None = None,
        method: str = "newton",
    ) -> Any: ...
    def physical_step_trace(self) -> Any: ...
    def set_affine_terms(
        self, groups: Sequence[int], kinds: Sequence[str], metrics: F, b: F
    ) -> None: ...
    @property
    def affine_term_count(self) -> int: ...
    def affine_energies(self) -> F: ...
    dt: float
    iterations: int
    gravity: Sequence[float]
    damping: float
    solver: str
    integrator: str
    physical_solver: str
    scheme: str
    @property
    def acceleration(self) -> tuple[str, float, int]: ...
    positions: F
    velocities: F
    orientations: F
    angular_velocities: F
    alpha: F
    pinned: list[bool]
    rest_positions: F
    rest_orientations: F
    radii: F
    masses: F
    time: float
    steps: int
    num_particles: int
    num_groups: int
    num_memberships: int
    num_lattice_bodies: int

# --- contact (crates/opsim-py/src/contact.rs) ---------------------------------------------------
def contact_settings(world: World) -> tuple[bool, float, float, float, float, int]: ...
def set_contact_settings(
    world: World,
    enabled: bool,
    friction_static: float,
    friction_kinetic: float,
    restitution: float,
    relaxation: float,
    passes: int,
) -> None: ...
def body_contact(world: World) -> list[bool]: ...
def set_body_contact(world: World, body: int, on: bool) -> None: ...
def add_collider(
    world: World,
    kind: str,
    dims: Sequence[float],
    position: Sequence[float],
    rotation: Sequence[float],
    friction: float,
    motion: str = "fixed",
    vertices: F | None = None,
    triangles: I | None = None,
    solid: bool = False,
    velocity: Sequence[float] = ...,
    angular_velocity: Sequence[float] = ...,
    times: F | None = None,
    key_positions: F | None = None,
    key_rotations: F | None = None,
) -> int: ...
def colliders(world: World) -> list[dict[str, Any]]: ...
def collider_pose(world: World, i: int, t: float) -> tuple[list[float], list[float]]: ...
def clear_colliders(world: World) -> None: ...
def contact_stats(world: World) -> dict[str, Any]: ...
def reset_contact_timer(world: World) -> None: ...

# kinematic pins and attachments (crates/opsim-py/src/kinematic.rs)
def pin_motion(
    world: World,
    particles: Sequence[int],
    motion: str,
    velocity: Sequence[float] = ...,
    angular_velocity: Sequence[float] = ...,
    times: F | None = None,
    key_positions: F | None = None,
    key_rotations: F | None = None,
    pivot: Sequence[float] | None = None,
) -> int: ...
def attach_to_collider(world: World, particles: Sequence[int], collider: int) -> int: ...
def pin_motions(world: World) -> list[dict[str, Any]]: ...
def clear_pin_motions(world: World) -> None: ...
def set_pin_targets(world: World, particles: Sequence[int], positions: F) -> None: ...
def attach(world: World, a: Sequence[int], b: Sequence[int], compliance: float) -> int: ...
def attachments(world: World) -> tuple[I, I, F, F]: ...
def attachment_tensions(world: World) -> F: ...
def clear_attachments(world: World) -> None: ...
