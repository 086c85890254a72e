"""High-level experiments: cantilever, stretch and twist, with their beam-theory references.

Each function builds a domain (a :class:`BoxDomain` from length, width, height, or the
``domain`` you pass — e.g. the :class:`VoxelDomain` of the particle sampler), applies the
experiment's supports and loads on the ``x_min`` / ``x_max`` faces of its bounding box, solves,
and measures the quantities that the OP side reports. Conventions: the beam axis is +x, the
clamp is the ``x_min`` face, gravity acts along −z, deflections are positive downward.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np

from . import theory
from .material import Material
from .measure import face_area, face_average, face_centroid, face_rotation, lateral_strain
from .mesh import BoxDomain, Domain
from .solve import (
    Dirichlet,
    FemModel,
    ModalSolution,
    StaticSolution,
    Traction,
    solve_modal,
    solve_static,
)

__all__ = [
    "CantileverResult",
    "StretchResult",
    "TwistResult",
    "cantilever",
    "stretch",
    "twist",
    "GRAVITY",
]

GRAVITY = 9.81
"""Default gravitational acceleration (m/s²), acting along −z."""


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, (np.floating,)):
        return float(x)
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


class _Result:
    """Mixin: ``to_dict()`` for JSON, dropping the heavy solution objects."""

    _private = ("solution", "modal")

    def to_dict(self) -> dict:
        d = {f.name: getattr(self, f.name) for f in fields(self) if f.name not in self._private}
        return _jsonable(d)


@dataclass
class CantileverResult(_Result):
    """Result of :func:`cantilever` (SI units).

    Attributes
    ----------
    tip_deflection : float
        −ū_z of the free (``x_max``) face: the downward displacement of its centroid (m).
    tip_displacement : list of float
        Area-averaged displacement (x, y, z) of the free face (m).
    frequencies_hz : list of float
        Lowest natural frequencies (Hz), empty unless ``modes > 0``.
    mode_directions : list of str
        Dominant displacement direction of each mode (``"z"``: vertical bending, ...).
    dofs : int
        Displacement DOFs of the discretisation.
    solve_seconds : float
        Wall time of the whole analysis: meshing, assembly, static and modal solves (s).
    assemble_seconds, linear_solve_seconds, modal_seconds : float
        Its parts.
    reaction_force, reaction_moment : list of float
        Resultant of the clamp reactions (N) and their moment about the clamp-face centroid
        (N m).
    applied_force : list of float
        Total applied load (N); balances ``reaction_force``.
    theory : dict
        Euler–Bernoulli and Timoshenko deflections and beam frequencies for box domains.
    """

    tip_deflection: float
    tip_displacement: list
    frequencies_hz: list
    mode_directions: list
    dofs: int
    solve_seconds: float
    assemble_seconds: float
    linear_solve_seconds: float
    modal_seconds: float
    reaction_force: list
    reaction_moment: list
    applied_force: list
    load: str
    tip_force: float
    order: int
    cell: str
    nonlinear: bool
    newton_iterations: list
    material: dict
    domain: dict
    theory: dict
    solution: StaticSolution | None = field(default=None, repr=False)
    modal: ModalSolution | None = field(default=None, repr=False)


@dataclass
class StretchResult(_Result):
    """Result of :func:`stretch` (SI units).

    Attributes
    ----------
    axial_strain : float
        Prescribed engineering strain δ / L.
    lateral_strain_y, lateral_strain_z : float
        Engineering strain across y and z, from the average displacements of the two lateral
        faces over the middle half of the length.
    effective_nu : float
        −(ε_y + ε_z) / (2 ε_x).
    reaction_force : list of float
        Reaction on the ``x_max`` face (N).
    nominal_stress : float
        Axial reaction / undeformed area of the ``x_max`` face (Pa).
    effective_E : float
        nominal_stress / axial_strain (Pa).
    theory : dict
        Uniaxial-stress references (linear: E ε, −ν ε; Neo-Hookean: exact homogeneous solution).
    """

    axial_strain: float
    lateral_strain_y: float
    lateral_strain_z: float
    effective_nu: float
    reaction_force: list
    nominal_stress: float
    effective_E: float
    ends: str
    dofs: int
    solve_seconds: float
    order: int
    cell: str
    nonlinear: bool
    newton_iterations: list
    material: dict
    domain: dict
    theory: dict
    solution: StaticSolution | None = field(default=None, repr=False)


@dataclass
class TwistResult(_Result):
    """Result of :func:`twist` (SI units).

    Attributes
    ----------
    end_rotation : float
        Least-squares rotation of the ``x_max`` face about the x axis through its centroid (rad).
    torque : float
        Twisting moment about that axis (N m): the reaction for a prescribed angle, the applied
        value for a prescribed torque.
    torsional_stiffness : float
        torque × L / end_rotation, the effective G J (N m²).
    theory : dict
        Saint-Venant G J and rotation for box domains.
    """

    end_rotation: float
    torque: float
    torsional_stiffness: float
    control: str
    dofs: int
    solve_seconds: float
    order: int
    cell: str
    nonlinear: bool
    newton_iterations: list
    material: dict
    domain: dict
    theory: dict
    solution: StaticSolution | None = field(default=None, repr=False)


# ---------------------------------------------------------------------- helpers
def _domain(domain, length, width, height, resolution, cell) -> Domain:
    if domain is not None:
        if not isinstance(domain, Domain):
            raise ValueError(f"domain must be an opsim.fem Domain, got {type(domain).__name__}")
        return domain
    if length is None or width is None or height is None:
        raise ValueError("give length, width and height, or a domain")
    return BoxDomain(length, width, height, resolution=resolution, cell=cell)


def _box_dims(dom: Domain) -> tuple | None:
    if isinstance(dom, BoxDomain):
        return dom.length, dom.width, dom.height
    occ = getattr(dom, "occupancy", None)
    if occ is not None and occ.all():
        L, b, h = dom.extent
        return float(L), float(b), float(h)
    return None


def _mat_dict(mat: Material) -> dict:
    lam, mu = mat.lame
    return {"E": mat.E, "nu": mat.nu, "density": mat.density, "lambda": lam, "mu": mu}


def _finite(name: str, value) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(v):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return v


# ---------------------------------------------------------------------- cantilever
def cantilever(
    length: float | None = None,
    width: float | None = None,
    height: float | None = None,
    E: float = 1e6,
    nu: float = 0.3,
    density: float = 1000.0,
    *,
    load: str | None = None,
    tip_force: float | None = None,
    gravity: float = GRAVITY,
    order: int = 2,
    resolution: int = 2,
    cell: str = "tet",
    nonlinear: bool = False,
    load_steps: int | None = None,
    modes: int = 0,
    solver: str = "direct",
    domain: Domain | None = None,
) -> CantileverResult:
    """Cantilever clamped at its ``x_min`` face, loaded by its weight and/or a tip force.

    Parameters
    ----------
    length, width, height : float, optional
        L (x), b (y), h (z) of a box beam (m); ignored when ``domain`` is given.
    E, nu, density : float
        Young's modulus (Pa), Poisson's ratio, density (kg/m³).
    load : {"gravity", "tip", "both"}, optional
        Default ``"tip"`` when ``tip_force`` is given, else ``"gravity"``.
    tip_force : float, optional
        Downward force F (N) at the free end, spread as a uniform traction −F/A e_z over the
        ``x_max`` face.
    gravity : float, optional
        g (m/s²), acting along −z.
    order : {1, 2}, optional
        Element order (default quadratic; linear tetrahedra lock in bending).
    resolution : int, optional
        Elements across the smaller section side of the box (cells are near-cubic).
    cell : {"tet", "hex"}, optional
        Element shape for box domains.
    nonlinear : bool, optional
        Neo-Hookean large-deformation solve (dead loads) instead of linear elasticity.
    load_steps : int, optional
        Initial load steps for the nonlinear solve.
    modes : int, optional
        Also compute this many lowest natural frequencies (linear, about the undeformed state).
    solver : {"direct", "amg", "cg"}, optional
        Linear solver.
    domain : Domain, optional
        Use this solid (e.g. a :class:`VoxelDomain`) instead of a box.

    Returns
    -------
    CantileverResult

    Raises
    ------
    ValueError
        For invalid material constants, sizes, loads, or a non-converging Newton solve.

    Examples
    --------
    >>> r = cantilever(1.0, 0.05, 0.05, E=1e6, nu=0.0, density=0.0, tip_force=1e-3)
    >>> abs(r.tip_deflection / r.theory["timoshenko"] - 1) < 1e-3
    True
    """
    t0 = time.perf_counter()
    mat = Material(E, nu, density)
    if load is None:
        load = "tip" if tip_force is not None else "gravity"
    if load not in ("gravity", "tip", "both"):
        raise ValueError(f"load must be 'gravity', 'tip' or 'both', got {load!r}")
    F = 0.0
    if load in ("tip", "both"):
        if tip_force is None:
            raise ValueError(f"load={load!r} needs tip_force")
        F = _finite("tip_force", tip_force)
    g = _finite("gravity", gravity)
    if load in ("gravity", "both") and (density <= 0 or g == 0):
        raise ValueError("a gravity load needs density > 0 and gravity != 0")
    modes = int(modes)
    if modes < 0:
        raise ValueError(f"modes must be >= 0, got {modes}")
    if modes and density <= 0:
        raise ValueError("modal analysis (modes > 0) needs density > 0")
    dom = _domain(domain, length, width, height, resolution, cell)
    model = FemModel(dom, mat, order)
    tractions = []
    if F != 0.0:
        area = face_area(model, "x_max")
        tractions.append(Traction("x_max", [0.0, 0.0, -F / area]))
    grav = [0.0, 0.0, -g] if load in ("gravity", "both") else None
    sol = solve_static(
        dom,
        mat,
        dirichlet=[Dirichlet("x_min")],
        tractions=tractions,
        gravity=grav,
        order=order,
        nonlinear=nonlinear,
        load_steps=load_steps,
        solver=solver,
        model=model,
    )
    tip = face_average(model, sol.u, "x_max")
    freqs: list = []
    dirs: list = []
    modal = None
    t_modal = 0.0
    if modes:
        modal = solve_modal(dom, mat, modes, order=order, model=model)
        freqs = modal.frequencies_hz.tolist()
        dirs = list(modal.directions)
        t_modal = modal.solve_seconds
    ref: dict = {}
    dims = _box_dims(dom)
    if dims is not None:
        L, b, h = dims
        q = density * g * b * h if load in ("gravity", "both") else 0.0
        ref = {
            "euler_bernoulli": theory.euler_bernoulli_deflection(
                L, b, h, E, tip_force=F, line_load=q
            ),
            "timoshenko": theory.timoshenko_deflection(L, b, h, E, nu, tip_force=F, line_load=q),
            "second_moment": theory.second_moment(b, h),
        }
        if F and not q:
            ref["elastica"] = theory.elastica_tip_load(F * L**2 / (E * ref["second_moment"]))[0] * L
        if density > 0:
            ref["bending_frequencies_hz_z"] = theory.cantilever_frequencies_hz(L, b, h, E, density)
            ref["bending_frequencies_hz_y"] = theory.cantilever_frequencies_hz(L, h, b, E, density)
    react = sol.reactions["x_min"]
    return CantileverResult(
        tip_deflection=float(-tip[2]),
        tip_displacement=tip.tolist(),
        frequencies_hz=freqs,
        mode_directions=dirs,
        dofs=sol.dofs,
        solve_seconds=time.perf_counter() - t0,
        assemble_seconds=sol.assemble_seconds,
        linear_solve_seconds=sol.linear_solve_seconds,
        modal_seconds=t_modal,
        reaction_force=react.force.tolist(),
        reaction_moment=react.moment.tolist(),
        applied_force=sol.applied_force.tolist(),
        load=load,
        tip_force=F,
        order=int(order),
        cell=dom.cell,
        nonlinear=bool(nonlinear),
        newton_iterations=list(sol.newton_iterations),
        material=_mat_dict(mat),
        domain=dom.describe(),
        theory=ref,
        solution=sol,
        modal=modal,
    )


# ---------------------------------------------------------------------- stretch
def _free_end_supports(dom: Domain, model: FemModel) -> list:
    """u_x = 0 on x_min plus a minimal set of point supports that the uniaxial field obeys."""
    nodes = dom.face_nodes("x_min")
    p = dom.mesh.p[:, nodes]
    c = face_centroid(model, "x_min")
    a = nodes[np.argmin(np.sum((p[1:] - c[1:, None]) ** 2, axis=0))]
    pa = dom.mesh.p[:, a]
    tol = 1e-9 * float(np.max(dom.extent))
    row = nodes[(np.abs(p[2] - pa[2]) <= tol) & (np.abs(p[1] - pa[1]) > tol)]
    if row.size == 0:
        raise ValueError("x_min face too small for free-end supports (needs two nodes in a row)")
    b = row[np.argmax(np.abs(dom.mesh.p[1, row] - pa[1]))]
    return [
        Dirichlet("x_min", components=(0,), name="x_min"),
        Dirichlet(nodes=[a], components=(1, 2), name="pin"),
        Dirichlet(nodes=[b], components=(2,), name="roller"),
    ]


def stretch(
    length: float | None = None,
    width: float | None = None,
    height: float | None = None,
    E: float = 1e6,
    nu: float = 0.3,
    density: float = 0.0,
    *,
    strain: float = 0.01,
    ends: str = "free",
    order: int = 2,
    resolution: int = 2,
    cell: str = "tet",
    nonlinear: bool = False,
    load_steps: int | None = None,
    solver: str = "direct",
    domain: Domain | None = None,
) -> StretchResult:
    """Stretch (strain > 0) or compress (strain < 0) a bar by moving its ``x_max`` face.

    Parameters
    ----------
    length, width, height : float, optional
        Box dimensions (m); ignored when ``domain`` is given.
    E, nu, density : float
        Material constants.
    strain : float, optional
        Engineering axial strain δ / L (> −1).
    ends : {"free", "clamped"}, optional
        ``"free"``: the end faces slide freely in y and z (only u_x is prescribed, plus point
        supports that the uniaxial solution satisfies exactly), giving homogeneous uniaxial
        stress — the patch test; ``"clamped"``: both end faces fully gripped.
    order, resolution, cell, nonlinear, load_steps, solver, domain
        As in :func:`cantilever`.

    Returns
    -------
    StretchResult

    Raises
    ------
    ValueError
        For invalid input or a non-converging Newton solve.
    """
    t0 = time.perf_counter()
    mat = Material(E, nu, density)
    eps = _finite("strain", strain)
    if eps <= -1.0:
        raise ValueError(f"strain must be > -1 (the bar cannot be compressed to zero), got {eps}")
    if ends not in ("free", "clamped"):
        raise ValueError(f"ends must be 'free' or 'clamped', got {ends!r}")
    dom = _domain(domain, length, width, height, resolution, cell)
    model = FemModel(dom, mat, order)
    L = float(dom.extent[0])
    delta = eps * L
    if ends == "free":
        bcs = _free_end_supports(dom, model)
        bcs.append(Dirichlet("x_max", value=[delta, 0.0, 0.0], components=(0,), name="x_max"))
    else:
        bcs = [
            Dirichlet("x_min", name="x_min"),
            Dirichlet("x_max", value=[delta, 0.0, 0.0], name="x_max"),
        ]
    sol = solve_static(
        dom,
        mat,
        dirichlet=bcs,
        order=order,
        nonlinear=nonlinear,
        load_steps=load_steps,
        solver=solver,
        model=model,
    )
    lo, _ = dom.bounds
    window = (lo[0] + 0.25 * L, lo[0] + 0.75 * L)
    ey = lateral_strain(model, sol.u, 1, window=window)
    ez = lateral_strain(model, sol.u, 2, window=window)
    force = sol.reactions["x_max"].force
    area = face_area(model, "x_max")
    sigma = float(force[0] / area)
    if nonlinear:
        P, t = theory.neo_hookean_uniaxial(1.0 + eps, E, nu)
        ref = {"nominal_stress": P, "lateral_strain": t - 1.0, "model": "neo-hookean"}
    else:
        ref = {"nominal_stress": E * eps, "lateral_strain": -nu * eps, "model": "linear"}
    ref["valid_for"] = "uniaxial stress (ends='free')"
    return StretchResult(
        axial_strain=eps,
        lateral_strain_y=ey,
        lateral_strain_z=ez,
        effective_nu=float(-(ey + ez) / (2 * eps)) if eps else float("nan"),
        reaction_force=force.tolist(),
        nominal_stress=sigma,
        effective_E=sigma / eps if eps else float("nan"),
        ends=ends,
        dofs=sol.dofs,
        solve_seconds=time.perf_counter() - t0,
        order=int(order),
        cell=dom.cell,
        nonlinear=bool(nonlinear),
        newton_iterations=list(sol.newton_iterations),
        material=_mat_dict(mat),
        domain=dom.describe(),
        theory=ref,
        solution=sol,
    )


# ---------------------------------------------------------------------- twist
def twist(
    length: float | None = None,
    width: float | None = None,
    height: float | None = None,
    E: float = 1e6,
    nu: float = 0.3,
    density: float = 0.0,
    *,
    angle: float | None = None,
    torque: float | None = None,
    order: int = 2,
    resolution: int = 2,
    cell: str = "tet",
    nonlinear: bool = False,
    load_steps: int | None = None,
    solver: str = "direct",
    domain: Domain | None = None,
) -> TwistResult:
    """Twist a bar clamped at ``x_min`` about the x axis through the ``x_max`` face centroid.

    Parameters
    ----------
    length, width, height : float, optional
        Box dimensions (m); ignored when ``domain`` is given.
    E, nu, density : float
        Material constants.
    angle : float, optional
        Prescribed rotation of the ``x_max`` face (rad); its y, z displacements are those of a
        rigid rotation (exact for ``nonlinear``, and stepped by angle, linearised otherwise),
        u_x is free (warping).
    torque : float, optional
        Applied torque T (N m) instead, as the traction (T / I_p)(0, −z', y') on the ``x_max``
        face, I_p = ∫ (y'² + z'²) dA. Exactly one of ``angle`` and ``torque``; default
        ``angle=0.01``.
    order, resolution, cell, nonlinear, load_steps, solver, domain
        As in :func:`cantilever`.

    Returns
    -------
    TwistResult

    Raises
    ------
    ValueError
        For invalid input or a non-converging Newton solve.
    """
    t0 = time.perf_counter()
    mat = Material(E, nu, density)
    if angle is not None and torque is not None:
        raise ValueError("give either angle or torque, not both")
    if angle is None and torque is None:
        angle = 0.01
    dom = _domain(domain, length, width, height, resolution, cell)
    model = FemModel(dom, mat, order)
    c = face_centroid(model, "x_max")
    bcs = [Dirichlet("x_min", name="x_min")]
    tractions = []
    if angle is not None:
        th = _finite("angle", angle)
        control = "angle"

        def rotation(X, s=1.0, th=th, c=c):
            y, z = X[1] - c[1], X[2] - c[2]
            out = np.zeros_like(X)
            if nonlinear:  # the exact rotation by s θ: the load steps go by angle
                out[1] = (math.cos(s * th) - 1) * y - math.sin(s * th) * z
                out[2] = math.sin(s * th) * y + (math.cos(s * th) - 1) * z
            else:
                out[1] = -th * z
                out[2] = th * y
            return out

        if nonlinear:
            bcs.append(Dirichlet("x_max", path=rotation, components=(1, 2), name="x_max"))
        else:
            bcs.append(Dirichlet("x_max", value=rotation, components=(1, 2), name="x_max"))
    else:
        T = _finite("torque", torque)
        control = "torque"
        fb = model.facet_basis("x_max")
        x = fb.global_coordinates().value
        ip = float(np.sum(((x[1] - c[1]) ** 2 + (x[2] - c[2]) ** 2) * fb.dx))

        def traction(x, T=T, ip=ip, c=c):
            out = np.zeros_like(x)
            out[1] = -T / ip * (x[2] - c[2])
            out[2] = T / ip * (x[1] - c[1])
            return out

        tractions.append(Traction("x_max", traction))
    sol = solve_static(
        dom,
        mat,
        dirichlet=bcs,
        tractions=tractions,
        order=order,
        nonlinear=nonlinear,
        load_steps=load_steps,
        solver=solver,
        model=model,
    )
    if control == "angle":
        rot = float(angle)
        moment = sol.reactions["x_max"].moment
        T = float(moment[0])
    else:
        rot = face_rotation(model, sol.u, "x_max", axis=0, center=c)
    L = float(dom.extent[0])
    ref: dict = {}
    dims = _box_dims(dom)
    if dims is not None:
        Lb, b, h = dims
        J = theory.torsion_constant_rectangle(b, h)
        ref = {
            "torsion_constant": J,
            "GJ": mat.mu * J,
            "saint_venant_rotation_per_torque": Lb / (mat.mu * J),
        }
    return TwistResult(
        end_rotation=rot,
        torque=T,
        torsional_stiffness=T * L / rot if rot else float("nan"),
        control=control,
        dofs=sol.dofs,
        solve_seconds=time.perf_counter() - t0,
        order=int(order),
        cell=dom.cell,
        nonlinear=bool(nonlinear),
        newton_iterations=list(sol.newton_iterations),
        material=_mat_dict(mat),
        domain=dom.describe(),
        theory=ref,
        solution=sol,
    )
