"""Static (linear and Neo-Hookean), modal and Newmark transient solves on a :class:`Domain`.

Discretisation
--------------
Displacement-based Galerkin FEM with vector Lagrange elements from scikit-fem (P2 tetrahedra
by default). The small-strain stiffness is assembled by :func:`skfem.models.elasticity.
linear_elasticity`, the consistent mass from ρ u·v; Dirichlet conditions are eliminated with
:func:`skfem.condense`. Quadrature: degree 2(p − 1) on tetrahedra for the stiffness (exact on
affine cells), 2p for mass and loads; Gauss (p + 1)³ on hexahedra.

Neo-Hookean statics
-------------------
Total Lagrangian formulation with dead loads: find u such that
R(u) = ∫ P(F) : ∇v dV − λ f_ext(v) = 0, F = I + ∇u, with the first Piola–Kirchhoff stress
P = μ (F − F⁻ᵀ) + λ_L ln J F⁻ᵀ and the consistent tangent
∂P/∂F : dF = μ dF + λ_L (F⁻ᵀ : dF) F⁻ᵀ + (μ − λ_L ln J) F⁻ᵀ dFᵀ F⁻ᵀ (Bonet & Wood 2008,
§6.4.3 and §9.4). The load factor λ goes from 0 to 1 in steps that land on k/n (halved on
failure, doubled again after two accepted steps); each step is warm-started from the previous
one's solution and solved by Newton's method with a backtracking line search on the total potential energy
Π(u) = ∫ W(F) dV − λ f_ext · u (Armijo condition, falling back on a decrease of the residual
norm; trial states with J ≤ 0 anywhere are rejected). Prescribed displacements are applied as a
Newton increment so that the first iterate of each step is the linear extrapolation
(Wriggers, *Nonlinear Finite Element Methods*, Springer 2008, §5.1). A prescribed displacement
is either scaled with λ or given along its path, u_D(X, λ) (:class:`Dirichlet` ``path``): a large
rotation is stepped by angle, each step prescribing the exact rotated positions, since λ times
the final displacement is the chord, not the arc, and crushes the rotated face towards its axis
(by 1 − cos(θ/2) at λ = ½). A step that does not
converge after the allowed cuts raises :class:`ConvergenceError` (a :class:`ValueError`).

Modal analysis
--------------
K φ = ω² M φ on the free DOFs, lowest modes by ARPACK in shift-invert mode about σ = 0
(:func:`scipy.sparse.linalg.eigsh`), f = ω / 2π.

Transient
---------
Newmark's method (β = 1/4, γ = 1/2: average acceleration, unconditionally stable and
non-dissipative for linear problems; Newmark, J. Eng. Mech. Div. 85 (1959) 67–94), with optional
Rayleigh damping C = a₀ M + a₁ K; the effective matrix is factorised once.

Linear solvers
--------------
``"direct"``: SuperLU (:func:`scipy.sparse.linalg.splu`); ``"amg"``: conjugate gradients
preconditioned by smoothed-aggregation AMG (pyamg) with the six rigid-body modes as
near-null-space; ``"cg"``: Jacobi-preconditioned conjugate gradients (scipy).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable, Sequence, Union

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spl
import skfem
from skfem.helpers import ddot, dot, grad
from skfem.models.elasticity import linear_elasticity

from .material import Material
from .measure import face_average, face_centroid
from .mesh import Domain, Selector, element_for

__all__ = [
    "ConvergenceError",
    "Dirichlet",
    "Traction",
    "Reaction",
    "FemModel",
    "StaticSolution",
    "ModalSolution",
    "TransientSolution",
    "solve_static",
    "solve_modal",
    "solve_transient",
    "SOLVERS",
]

SOLVERS = ("direct", "amg", "cg")

Vector = Union[Sequence[float], np.ndarray]
Field = Union[Vector, Callable[[np.ndarray], np.ndarray], None]


class ConvergenceError(ValueError):
    """A nonlinear (Newton) or iterative linear solve did not converge."""


@dataclass
class Dirichlet:
    """Prescribed displacement on boundary facets or on mesh vertices.

    Parameters
    ----------
    where : selector, optional
        Boundary facets (a face name such as ``"x_min"``, a predicate on facet midpoints or facet
        indices), see :meth:`Domain.facets`.
    value : (3,) array_like or callable, optional
        The displacement: a constant vector, or ``f(X) -> (3, n)`` of the reference coordinates
        ``X`` (shape ``(3, n)``) of the constrained DOFs. Default zero (a clamp).
    components : sequence of int, optional
        Which components (0 = x, 1 = y, 2 = z) are prescribed; default all three.
    nodes : array_like of int, optional
        Mesh vertex indices to constrain instead of facets (point supports).
    region : callable, optional
        A volume support instead: ``region(X) -> bool mask`` of DOF reference coordinates
        ``X`` (shape ``(3, n)``); every DOF located in the region is constrained (for P2 also
        the edge DOFs, so the solid inside is held entirely — the continuum analogue of pinning
        the particles whose rest positions fall in the region).
    name : str, optional
        Label used for the reaction; defaults to ``where`` if that is a string.
    path : callable, optional
        The prescribed displacement along the load path instead of ``value``:
        ``path(X, s) -> (3, n)`` at load factor ``s`` ∈ [0, 1] (``path(X, 1)`` is the final
        value). The Neo-Hookean load stepping evaluates it at every step, where ``value`` is
        scaled by ``s``: a rotation by θ stepped as the exact rotation by ``s`` θ, not as
        ``s`` times its chord (which shortens the radius by 1 − cos(θ/2) half way and, at
        90°, pulls the clamped face in by 29 %). Linear solves use ``path(X, 1)``.
    """

    where: Selector | None = None
    value: Field = None
    components: Sequence[int] = (0, 1, 2)
    nodes: Sequence[int] | None = None
    name: str | None = None
    region: Callable[[np.ndarray], np.ndarray] | None = None
    path: Callable[[np.ndarray, float], np.ndarray] | None = None

    def label(self, index: int) -> str:
        if self.name:
            return self.name
        if isinstance(self.where, str):
            return self.where
        return f"dirichlet_{index}"


@dataclass
class Traction:
    """A dead surface load (force per reference area, Pa) on boundary facets.

    Parameters
    ----------
    where : selector
        The loaded boundary facets.
    value : (3,) array_like or callable
        Traction vector, or ``f(x) -> (3, ...)`` of the reference coordinates ``x`` (shape
        ``(3, ...)``) at the facet quadrature points.
    """

    where: Selector
    value: Union[Vector, Callable[[np.ndarray], np.ndarray]]


@dataclass
class Reaction:
    """Resultant of the constraint forces on one :class:`Dirichlet` set.

    Attributes
    ----------
    force : numpy.ndarray
        Σ of the nodal reaction forces (N), shape (3,). Only the prescribed components are
        non-zero.
    moment : numpy.ndarray
        Σ (x − point) × r (N m) with the current nodal positions x.
    point : numpy.ndarray
        The moment's reference point: the area centroid of the constrained facets (or the mean
        of the constrained nodes), in the reference configuration.
    """

    force: np.ndarray
    moment: np.ndarray
    point: np.ndarray

    def to_dict(self) -> dict:
        return {
            "force": self.force.tolist(),
            "moment": self.moment.tolist(),
            "point": self.point.tolist(),
        }


@skfem.LinearForm
def _vector_load(v, w):
    """∫ t · v for a vector field t given at the quadrature points."""
    return dot(w["t"].value, v.value)


def _intorders(cell: str, order: int) -> tuple[int, int]:
    """(stiffness, mass/load) quadrature orders."""
    if cell == "hex":
        return 2 * order + 1, 2 * order + 1
    return max(1, 2 * (order - 1)), 2 * order


class FemModel:
    """Discretisation of one domain and material: bases, matrices and load vectors.

    Parameters
    ----------
    domain : Domain
        The solid.
    material : Material
        Its material.
    order : {1, 2}, optional
        Polynomial order of the displacement (default 2).

    Attributes
    ----------
    basis : skfem.CellBasis
        Basis with the stiffness quadrature.
    ndofs : int
        Number of displacement DOFs before constraints.
    component : numpy.ndarray
        Component (0, 1, 2) of each DOF.
    """

    def __init__(self, domain: Domain, material: Material, order: int = 2) -> None:
        if not isinstance(domain, Domain):
            raise ValueError(f"domain must be an opsim.fem Domain, got {type(domain).__name__}")
        if not isinstance(material, Material):
            raise ValueError(f"material must be an opsim.fem Material, got {material!r}")
        self.domain = domain
        self.material = material
        self.order = int(order)
        self.element = element_for(domain.cell, self.order)
        self._q_stiff, self._q_mass = _intorders(domain.cell, self.order)
        self.basis = skfem.Basis(domain.mesh, self.element, intorder=self._q_stiff)
        self.ndofs = int(self.basis.N)
        self.component = self._components()
        self._K = None
        self._M = None
        self._mass_basis = None
        self._facet_bases: dict = {}

    # ------------------------------------------------------------------ bookkeeping
    def _components(self) -> np.ndarray:
        """Component of each DOF (skfem's ElementVector interleaves u^1, u^2, u^3)."""
        comp = np.full(self.ndofs, -1, dtype=np.int8)
        ed = self.basis.element_dofs  # (Nbfun, nelems); local dofs interleaved by component
        for c in range(3):
            comp[ed[c::3].ravel()] = c
        if np.any(comp < 0):  # pragma: no cover - defensive
            raise RuntimeError("could not determine the component of every DOF")
        return comp

    @property
    def doflocs(self) -> np.ndarray:
        """Reference coordinates of each DOF, shape (3, ndofs)."""
        return self.basis.doflocs

    @property
    def mass_basis(self) -> skfem.CellBasis:
        if self._mass_basis is None:
            self._mass_basis = skfem.Basis(self.domain.mesh, self.element, intorder=self._q_mass)
        return self._mass_basis

    def facet_basis(self, where: Selector) -> skfem.FacetBasis:
        """A :class:`skfem.FacetBasis` on the selected boundary facets (cached for names)."""
        key = where if isinstance(where, str) else None
        if key is not None and key in self._facet_bases:
            return self._facet_bases[key]
        fb = skfem.FacetBasis(
            self.domain.mesh, self.element, facets=self.domain.facets(where), intorder=self._q_mass
        )
        if key is not None:
            self._facet_bases[key] = fb
        return fb

    def rigid_body_modes(self, dofs: np.ndarray | None = None) -> np.ndarray:
        """The six rigid-body displacement fields, shape (ndofs or len(dofs), 6)."""
        X = self.doflocs - self.doflocs.mean(axis=1, keepdims=True)
        comp = self.component
        B = np.zeros((self.ndofs, 6))
        for c in range(3):
            B[comp == c, c] = 1.0
        # rotations about x, y, z: ω × X
        for k, (a, b) in enumerate(((1, 2), (2, 0), (0, 1))):
            B[comp == a, 3 + k] = -X[b, comp == a]
            B[comp == b, 3 + k] = X[a, comp == b]
        return B if dofs is None else B[dofs]

    # ------------------------------------------------------------------ assembly
    def stiffness(self) -> sp.csr_matrix:
        """Small-strain stiffness matrix K (cached)."""
        if self._K is None:
            lam, mu = self.material.lame
            self._K = linear_elasticity(lam, mu).assemble(self.basis).tocsr()
        return self._K

    def mass(self) -> sp.csr_matrix:
        """Consistent mass matrix M = ∫ ρ u·v (cached)."""
        if self._M is None:
            rho = self.material.density

            @skfem.BilinearForm
            def mass_form(u, v, w):
                return rho * dot(u, v)

            self._M = mass_form.assemble(self.mass_basis).tocsr()
        return self._M

    def load_vector(
        self,
        gravity: Vector | None = None,
        body_force: Vector | None = None,
        tractions: Sequence[Traction] = (),
    ) -> np.ndarray:
        """Consistent external force vector.

        Parameters
        ----------
        gravity : (3,) array_like, optional
            Gravitational acceleration (m/s²); the body force is ρ g.
        body_force : (3,) array_like, optional
            Additional force per unit volume (N/m³).
        tractions : sequence of Traction
            Dead surface loads.

        Returns
        -------
        numpy.ndarray
            f, shape (ndofs,).
        """
        f = np.zeros(self.ndofs)
        b = np.zeros(3)
        if gravity is not None:
            b += self.material.density * np.asarray(gravity, dtype=float)
        if body_force is not None:
            b += np.asarray(body_force, dtype=float)
        if np.any(b != 0):
            mb = self.mass_basis
            field = np.broadcast_to(b[:, None, None], (3, mb.nelems, mb.X.shape[-1]))
            f += _vector_load.assemble(mb, t=np.ascontiguousarray(field))
        for tr in tractions:
            fb = self.facet_basis(tr.where)
            x = fb.global_coordinates().value
            if callable(tr.value):
                t = np.asarray(tr.value(x), dtype=float)
                if t.shape != x.shape:
                    raise ValueError(
                        f"traction function must return shape {x.shape}, got {t.shape}"
                    )
            else:
                tv = np.asarray(tr.value, dtype=float)
                if tv.shape != (3,):
                    raise ValueError(f"traction must be a 3-vector, got {tr.value!r}")
                t = np.broadcast_to(tv[:, None, None], x.shape)
            f += _vector_load.assemble(fb, t=np.ascontiguousarray(t))
        return f

    def dirichlet(self, conditions: Sequence[Dirichlet]) -> tuple[np.ndarray, np.ndarray, list]:
        """Constrained DOFs, their prescribed values and the DOFs of each condition.

        Returns
        -------
        D : numpy.ndarray
            Sorted unique constrained DOFs.
        values : numpy.ndarray
            Full-length vector with the prescribed displacement at ``D`` (zero elsewhere).
        sets : list of numpy.ndarray
            The DOFs of each condition, in order.
        """
        values = np.zeros(self.ndofs)
        sets = []
        for bc in conditions:
            comps = sorted({int(c) for c in bc.components})
            if not comps or min(comps) < 0 or max(comps) > 2:
                raise ValueError(f"Dirichlet components must be in 0..2, got {bc.components!r}")
            if bc.region is not None:
                X = self.doflocs
                mask = np.asarray(bc.region(X))
                if mask.shape != (self.ndofs,) or mask.dtype != bool:
                    raise ValueError(
                        f"Dirichlet region must return a boolean mask of shape ({self.ndofs},), "
                        f"got {mask.dtype} {mask.shape}"
                    )
                dofs = np.nonzero(mask & np.isin(self.component, comps))[0]
                if dofs.size == 0:
                    raise ValueError("Dirichlet region contains no DOF of the mesh")
            elif bc.nodes is not None:
                nodes = np.asarray(bc.nodes, dtype=int)
                dofs = self.basis.nodal_dofs[comps][:, nodes].ravel()
            elif bc.where is not None:
                view = self.basis.get_dofs(self.domain.facets(bc.where))
                dofs = view.all([f"u^{c + 1}" for c in comps])
            else:
                raise ValueError(
                    "a Dirichlet condition needs `where` (facets), `nodes` or `region`"
                )
            dofs = np.unique(dofs)
            if bc.path is not None and bc.value is not None:
                raise ValueError("a Dirichlet condition takes `value` or `path`, not both")
            if bc.path is not None and not callable(bc.path):
                raise ValueError(f"Dirichlet path must be callable f(X, s), got {bc.path!r}")
            self._set_values(values, bc, dofs, 1.0)
            sets.append(dofs)
        D = np.unique(np.concatenate(sets)) if sets else np.zeros(0, dtype=int)
        return D, values, sets

    def _set_values(self, values: np.ndarray, bc: Dirichlet, dofs: np.ndarray, s: float) -> None:
        """Write ``bc``'s prescribed displacement at load factor ``s`` into ``values[dofs]``
        (``s`` × value, or path(X, s))."""
        if bc.value is None and bc.path is None:
            values[dofs] = 0.0
            return
        X = self.doflocs[:, dofs]
        if bc.path is not None:
            val = np.asarray(bc.path(X, float(s)), dtype=float)
            what = "path function"
        elif callable(bc.value):
            val = float(s) * np.asarray(bc.value(X), dtype=float)
            what = "value function"
        else:
            vec = np.asarray(bc.value, dtype=float)
            if vec.shape != (3,):
                raise ValueError(f"Dirichlet value must be a 3-vector, got {bc.value!r}")
            val = float(s) * np.repeat(vec[:, None], X.shape[1], axis=1)
            what = "value"
        if val.shape != X.shape:
            raise ValueError(f"Dirichlet {what} must return shape {X.shape}, got {val.shape}")
        if not np.all(np.isfinite(val)):
            raise ValueError(f"Dirichlet {what} returned a non-finite displacement")
        values[dofs] = val[self.component[dofs], np.arange(dofs.size)]

    def dirichlet_at(self, conditions: Sequence[Dirichlet], sets: list, s: float) -> np.ndarray:
        """Full-length vector of the prescribed displacements at load factor ``s`` (the DOF
        sets from :meth:`dirichlet`; later conditions win where sets overlap, as there)."""
        values = np.zeros(self.ndofs)
        for bc, dofs in zip(conditions, sets):
            self._set_values(values, bc, dofs, s)
        return values

    # ------------------------------------------------------------------ Neo-Hookean
    def _kinematics(self, u: np.ndarray):
        G = self.basis.interpolate(u).grad  # (3, 3, nel, nqp), G[i, j] = du_i/dX_j
        F = np.moveaxis(G, (0, 1), (-2, -1)) + np.eye(3)  # (nel, nqp, 3, 3)
        J = np.linalg.det(F)
        return F, J

    def neo_hookean_energy(self, u: np.ndarray) -> float:
        """Stored energy ∫ W(F) dV (J); +inf if any quadrature point has J ≤ 0."""
        F, J = self._kinematics(u)
        if np.any(J <= 0) or not np.all(np.isfinite(J)):
            return np.inf
        lam, mu = self.material.lame
        lnJ = np.log(J)
        W = 0.5 * mu * (np.einsum("...ij,...ij->...", F, F) - 3.0) - mu * lnJ + 0.5 * lam * lnJ**2
        return float(np.sum(W * self.basis.dx))

    def neo_hookean_system(self, u: np.ndarray, tangent: bool = True):
        """Internal force vector and (optionally) tangent stiffness of the Neo-Hookean solid.

        Returns
        -------
        (numpy.ndarray, scipy.sparse.csr_matrix or None, float)
            f_int, K_t and the smallest J over the quadrature points.
        """
        F, J = self._kinematics(u)
        jmin = float(J.min())
        if jmin <= 0:
            raise ConvergenceError(f"element inversion: J = {jmin:.3g} <= 0")
        lam, mu = self.material.lame
        Ginv = np.swapaxes(np.linalg.inv(F), -1, -2)  # F^-T
        lnJ = np.log(J)[..., None, None]
        P = mu * (F - Ginv) + lam * lnJ * Ginv
        P_s = np.moveaxis(P, (-2, -1), (0, 1))

        @skfem.LinearForm
        def internal(v, w):
            return ddot(w["P"].value, grad(v))

        fint = internal.assemble(self.basis, P=P_s)
        if not tangent:
            return fint, None, jmin
        eye = np.eye(3)
        A = (
            mu * np.einsum("ik,jl->ijkl", eye, eye)[None, None]
            + lam * np.einsum("...ij,...kl->...ijkl", Ginv, Ginv)
            + (mu - lam * lnJ[..., None, None]) * np.einsum("...il,...kj->...ijkl", Ginv, Ginv)
        )
        nel, nqp = J.shape
        A9 = np.moveaxis(A.reshape(nel, nqp, 9, 9), (2, 3), (0, 1))  # (9, 9, nel, nqp)

        @skfem.BilinearForm
        def tangent_form(du, v, w):
            gu = grad(du).reshape(9, *du.value.shape[1:])
            gv = grad(v).reshape(9, *v.value.shape[1:])
            return np.einsum("a...,a...->...", gv, np.einsum("ab...,b...->a...", w["A"].value, gu))

        K = tangent_form.assemble(self.basis, A=A9).tocsr()
        return fint, K, jmin


# ---------------------------------------------------------------------- linear solvers
def _solve_linear(
    A: sp.spmatrix,
    b: np.ndarray,
    method: str,
    model: FemModel,
    free: np.ndarray,
) -> np.ndarray:
    """Solve A x = b on the free DOFs.

    The iterative solvers stop on the relative residual ‖b − A x‖ / ‖b‖: 1e-6 for AMG-CG and
    1e-8 for Jacobi-CG. Slender P2 beams are so ill-conditioned (κ ~ 1e10) that rounding puts
    a floor near 1e-9 under the residual, but the error of the displacement is then already
    ~1e-10 relative (measured against SuperLU, see benchmarks/bench_fem.py).
    """
    if method == "direct":
        return spl.splu(A.tocsc()).solve(b)
    if method == "amg":
        try:
            import pyamg
        except ImportError as exc:  # pragma: no cover - dependency is declared
            raise ValueError("solver='amg' needs the pyamg package") from exc
        rtol = 1e-6
        B = model.rigid_body_modes(free)
        # 'local' (Gershgorin) weighting of the prolongation smoother: deterministic, whereas
        # the default estimates a spectral radius from a random start vector and, for about
        # 1 in 300 start vectors, builds a hierarchy on which CG stalls
        ml = pyamg.smoothed_aggregation_solver(
            A.tocsr(),
            B=B,
            symmetry="hermitian",
            smooth=("jacobi", {"omega": 4.0 / 3.0, "weighting": "local"}),
        )
        res: list = []
        x = ml.solve(b, tol=rtol, accel="cg", maxiter=1000, residuals=res)
        r = np.linalg.norm(b - A @ x) / max(np.linalg.norm(b), 1e-300)
        if not r <= 10 * rtol:
            raise ConvergenceError(
                f"AMG-CG did not converge: relative residual {r:.2e} after {len(res) - 1} "
                "iterations (use solver='direct')"
            )
        return x
    if method == "cg":
        rtol = 1e-8
        d = A.diagonal()
        M = spl.LinearOperator(A.shape, matvec=lambda r: r / d)
        x, info = spl.cg(A, b, rtol=rtol, atol=0.0, M=M, maxiter=20 * A.shape[0])
        if info != 0:
            raise ConvergenceError(f"Jacobi-CG did not converge (info={info}); use solver='direct'")
        return x
    raise ValueError(f"solver must be one of {SOLVERS}, got {method!r}")


# ---------------------------------------------------------------------- results
@dataclass
class StaticSolution:
    """A static equilibrium.

    Attributes
    ----------
    model : FemModel
        The discretisation (gives access to the basis, matrices, mesh).
    u : numpy.ndarray
        Displacement DOF vector (m), shape (ndofs,).
    dofs : int
        Number of DOFs (before constraints).
    free_dofs : int
        Number of unknowns after elimination of the Dirichlet DOFs.
    nonlinear : bool
        Whether the Neo-Hookean model was solved.
    reactions : dict of str to Reaction
        Constraint force resultants per Dirichlet set.
    applied_force : numpy.ndarray
        Total external force (N), shape (3,).
    assemble_seconds, linear_solve_seconds, solve_seconds : float
        Assembly time, time in the linear solver(s), and total wall time of the analysis.
    newton_iterations : list of int
        Newton iterations of each accepted load step (empty for linear solves).
    load_steps : list of float
        Load factors reached.
    step_reactions : list of dict
        The :attr:`reactions` at each of ``load_steps`` (nonlinear only): a load–response
        curve from one solve, e.g. the torque at each angle of a stepped twist.
    """

    model: FemModel
    u: np.ndarray
    dofs: int
    free_dofs: int
    nonlinear: bool
    reactions: dict
    applied_force: np.ndarray
    assemble_seconds: float
    linear_solve_seconds: float
    solve_seconds: float
    newton_iterations: list = field(default_factory=list)
    load_steps: list = field(default_factory=list)
    step_reactions: list = field(default_factory=list)
    residual: np.ndarray | None = None
    constrained_dofs: np.ndarray | None = None

    @property
    def total_reaction(self) -> np.ndarray:
        """Sum of the reaction forces over all constrained DOFs (N); balances the load."""
        if self.residual is None or self.constrained_dofs is None:
            return np.zeros(3)
        D = self.constrained_dofs
        comp = self.model.component[D]
        return np.array([self.residual[D][comp == c].sum() for c in range(3)])


@dataclass
class ModalSolution:
    """Lowest natural modes.

    Attributes
    ----------
    frequencies_hz : numpy.ndarray
        Natural frequencies f_k = ω_k / 2π (Hz), ascending.
    omega2 : numpy.ndarray
        Eigenvalues ω² (rad²/s²).
    modes : numpy.ndarray
        Mass-normalised mode shapes, shape (ndofs, k).
    component_fractions : numpy.ndarray
        Kinetic-energy share of the x, y and z components of each mode, shape (k, 3).
    directions : list of str
        ``"x"``, ``"y"`` or ``"z"`` where one component carries > 80 % of the kinetic energy,
        ``"yz"`` (torsion-like, about the beam axis) where y and z together do, else ``"mixed"``.
    """

    model: FemModel
    frequencies_hz: np.ndarray
    omega2: np.ndarray
    modes: np.ndarray
    component_fractions: np.ndarray
    directions: list
    dofs: int
    free_dofs: int
    solve_seconds: float


@dataclass
class TransientSolution:
    """A Newmark time history.

    Attributes
    ----------
    times : numpy.ndarray
        Output times (s), including t = 0.
    history : numpy.ndarray
        Recorded quantity at each time (default: the average displacement of the ``record``
        face, shape (nt, 3)).
    u : numpy.ndarray
        Final displacement.
    """

    model: FemModel
    times: np.ndarray
    history: np.ndarray
    u: np.ndarray
    dofs: int
    solve_seconds: float


# ---------------------------------------------------------------------- helpers
def _reactions(model: FemModel, residual: np.ndarray, u: np.ndarray, conditions, sets) -> dict:
    X = model.doflocs
    out = {}
    for i, (bc, dofs) in enumerate(zip(conditions, sets)):
        comp = model.component[dofs]
        r = residual[dofs]
        force = np.array([r[comp == c].sum() for c in range(3)])
        # nodal positions (current configuration) for the moment
        pts = X[:, dofs].copy()
        if bc.where is not None and bc.nodes is None and bc.region is None:
            point = face_centroid(model, bc.where)
        else:
            point = pts.mean(axis=1)
        rvec = np.zeros((3, dofs.size))
        rvec[comp, np.arange(dofs.size)] = r
        # current position of the node that carries each DOF
        cur = pts + _nodal_displacement(model, u, dofs)
        moment = np.cross((cur - point[:, None]).T, rvec.T).sum(axis=0)
        label = bc.label(i)
        while label in out:
            label += "'"
        out[label] = Reaction(force=force, moment=moment, point=point)
    return out


def _nodal_displacement(model: FemModel, u: np.ndarray, dofs: np.ndarray) -> np.ndarray:
    """Displacement vector (3, n) at the location of each DOF (Lagrange elements)."""
    ed = model.basis.element_dofs  # interleaved (u^1, u^2, u^3) per local node
    triple = np.zeros((3, model.ndofs), dtype=np.int64)
    for c in range(3):
        for cp in range(3):
            triple[c, ed[cp::3].ravel()] = ed[c::3].ravel()
    return u[triple[:, dofs]]


def _applied_force(model: FemModel, f: np.ndarray) -> np.ndarray:
    return np.array([f[model.component == c].sum() for c in range(3)])


def _check_constraints(D: np.ndarray, model: FemModel) -> None:
    if D.size == 0:
        raise ValueError(
            "no Dirichlet condition: a static problem without supports is singular (rigid-body "
            "motion)"
        )


# ---------------------------------------------------------------------- static
def solve_static(
    domain: Domain,
    material: Material,
    *,
    dirichlet: Sequence[Dirichlet] = (Dirichlet("x_min"),),
    tractions: Sequence[Traction] = (),
    gravity: Vector | None = None,
    body_force: Vector | None = None,
    order: int = 2,
    nonlinear: bool = False,
    load_steps: int | None = None,
    max_newton_iterations: int = 25,
    newton_tol: float = 1e-9,
    max_step_cuts: int = 5,
    solver: str = "direct",
    model: FemModel | None = None,
) -> StaticSolution:
    """Static equilibrium of a linear-elastic or Neo-Hookean solid.

    Parameters
    ----------
    domain : Domain
        The solid (:class:`BoxDomain`, :class:`VoxelDomain`, :class:`MeshDomain`).
    material : Material
        (E, ν, ρ).
    dirichlet : sequence of Dirichlet, optional
        Supports and prescribed displacements; default: clamp the ``"x_min"`` face.
    tractions : sequence of Traction, optional
        Dead surface loads (Pa).
    gravity : (3,) array_like, optional
        Gravitational acceleration, e.g. ``(0, 0, -9.81)``.
    body_force : (3,) array_like, optional
        Extra force per volume (N/m³).
    order : {1, 2}, optional
        Element order (default quadratic).
    nonlinear : bool, optional
        Solve the compressible Neo-Hookean model (large deformation) instead of linear
        elasticity.
    load_steps : int, optional
        Number of load steps n (nonlinear only; default 5): the steps land on the load
        factors k/n, k = 1 … n (cut in half where Newton fails), each recorded in
        ``step_reactions``.
    max_newton_iterations : int, optional
        Newton iterations allowed per load step.
    newton_tol : float, optional
        Convergence when ‖R_free‖ ≤ tol · max(‖f_ext‖, ‖f_int‖, ‖r₀‖), r₀ the step's first
        out-of-balance force (the prescribed increment's included).
    max_step_cuts : int, optional
        How many times a failed load step may be halved before giving up.
    solver : {"direct", "amg", "cg"}, optional
        Linear solver.
    model : FemModel, optional
        Reuse an existing discretisation (must match domain, material and order).

    Returns
    -------
    StaticSolution

    Raises
    ------
    ValueError
        For inconsistent input (no supports, unknown solver, ...).
    ConvergenceError
        If the Newton solve does not converge (a subclass of ValueError).
    """
    t0 = time.perf_counter()
    if solver not in SOLVERS:
        raise ValueError(f"solver must be one of {SOLVERS}, got {solver!r}")
    if model is None:
        model = FemModel(domain, material, order)
    elif model.domain is not domain or model.material != material or model.order != order:
        raise ValueError("the given model does not match domain, material and order")
    conditions = list(dirichlet)
    D, gD, sets = model.dirichlet(conditions)
    _check_constraints(D, model)
    free = np.setdiff1d(np.arange(model.ndofs), D)
    f = model.load_vector(gravity=gravity, body_force=body_force, tractions=tractions)
    t_lin = 0.0
    iterations: list = []
    steps: list = []
    step_reactions: list = []
    if not nonlinear:
        K = model.stiffness()
        Kc, fc, _, _ = skfem.condense(K, f, x=gD, D=D)
        t_asm = time.perf_counter() - t0
        t1 = time.perf_counter()
        u = gD.copy()
        u[free] = _solve_linear(Kc, fc, solver, model, free)
        t_lin = time.perf_counter() - t1
        residual = K @ u - f
    else:
        u, residual, t_asm, t_lin, iterations, steps, step_reactions = _solve_neo_hookean(
            model,
            f,
            D,
            free,
            conditions,
            sets,
            load_steps or 5,
            max_newton_iterations,
            newton_tol,
            max_step_cuts,
            solver,
        )
    reactions = _reactions(model, residual, u, conditions, sets)
    sol = StaticSolution(
        model=model,
        u=u,
        dofs=model.ndofs,
        free_dofs=int(free.size),
        nonlinear=bool(nonlinear),
        reactions=reactions,
        applied_force=_applied_force(model, f),
        assemble_seconds=t_asm,
        linear_solve_seconds=t_lin,
        solve_seconds=time.perf_counter() - t0,
        newton_iterations=iterations,
        load_steps=steps,
        step_reactions=step_reactions,
        residual=residual,
        constrained_dofs=D,
    )
    return sol


def _solve_neo_hookean(model, f, D, free, conditions, sets, n_steps, max_it, tol, max_cuts, solver):
    """Load stepping: the steps land on the ``n_steps`` equal fractions k / n_steps (each
    one's reactions recorded); a failed step is halved, and after two accepted steps in a row
    the step doubles again, up to 1 / n_steps. Each step's Newton solve starts from the
    previous step's solution with the prescribed values of the new step (the warm start)."""
    t_asm = 0.0
    t_lin = 0.0
    u = np.zeros(model.ndofs)
    done = 0.0
    n_steps = max(1, int(n_steps))
    dl_max = 1.0 / n_steps
    dl = dl_max
    cuts = 0
    streak = 0
    iterations: list = []
    steps: list = []
    step_reactions: list = []
    last_msg = ""
    residual = None
    while done < 1.0 - 1e-12:
        # the next checkpoint k / n_steps above `done`
        nxt = min(1.0, (math.floor(done * n_steps + 1e-9) + 1) / n_steps)
        lam = min(nxt, done + dl)
        if nxt - lam < 1e-9 * dl_max:
            lam = nxt
        target = model.dirichlet_at(conditions, sets, lam)
        ok, u_new, res, its, ta, tl, msg = _newton(
            model, f * lam, D, target, free, u, max_it, tol, solver
        )
        t_asm += ta
        t_lin += tl
        if ok:
            u, residual = u_new, res
            done = lam
            iterations.append(its)
            steps.append(lam)
            step_reactions.append(_reactions(model, res, u, conditions, sets))
            streak += 1
            if streak >= 2 and dl < dl_max:
                dl, streak = min(dl_max, 2 * dl), 0
        else:
            last_msg = msg
            cuts += 1
            streak = 0
            if cuts > max_cuts:
                raise ConvergenceError(
                    f"Newton solve did not converge: load step {done:.4g} -> {lam:.4g} failed "
                    f"({msg}) after {cuts - 1} step cut(s); try more load_steps or "
                    "max_newton_iterations, or a smaller load"
                )
            dl = (lam - done) / 2.0
    if residual is None:  # pragma: no cover - zero steps
        raise ConvergenceError(f"Newton solve did not converge ({last_msg})")
    return u, residual, t_asm, t_lin, iterations, steps, step_reactions


def _newton(model, f, D, target, free, u0, max_it, tol, solver):
    """One load step: returns (ok, u, residual, iterations, t_asm, t_lin, message)."""
    t_asm = 0.0
    t_lin = 0.0
    u = u0.copy()
    ta = time.perf_counter()
    try:
        fint, K, _ = model.neo_hookean_system(u)
    except ConvergenceError as exc:
        return False, u, None, 0, 0.0, 0.0, str(exc)
    t_asm += time.perf_counter() - ta
    R = fint - f
    energy = model.neo_hookean_energy(u) - f @ u
    scale0 = 0.0
    for it in range(1, max_it + 1):
        duD = target[D] - u[D]
        rhs = -R[free]
        if np.any(duD != 0):
            rhs = rhs - K[free][:, D] @ duD
        if it == 1:
            # the step's first out-of-balance force (prescribed increment included): the force
            # scale where f_ext and f_int both vanish at the solution (a rigid motion)
            scale0 = float(np.linalg.norm(rhs))
        tl = time.perf_counter()
        Kff = K[free][:, free]
        try:
            du_free = _solve_linear(Kff, rhs, solver, model, free)
        except (RuntimeError, ConvergenceError) as exc:  # singular tangent
            return False, u, None, it, t_asm, t_lin, f"linear solve failed: {exc}"
        t_lin += time.perf_counter() - tl
        if not np.all(np.isfinite(du_free)):
            return False, u, None, it, t_asm, t_lin, "singular tangent stiffness"
        du = np.zeros_like(u)
        du[free] = du_free
        du[D] = duD
        slope = R[free] @ du_free
        rnorm = np.linalg.norm(R[free])
        accepted = False
        alpha = 1.0
        for _ in range(16):
            ut = u + alpha * du
            et = model.neo_hookean_energy(ut)
            if np.isfinite(et):
                et -= f @ ut
                ta = time.perf_counter()
                fint_t, _, _ = model.neo_hookean_system(ut, tangent=False)
                t_asm += time.perf_counter() - ta
                Rt = fint_t - f
                if (
                    np.any(duD != 0)
                    or (slope < 0 and et <= energy + 1e-4 * alpha * slope)
                    or np.linalg.norm(Rt[free]) <= (1 - 1e-4 * alpha) * rnorm
                    or abs(et - energy) <= 1e-12 * max(abs(energy), 1e-300)
                ):
                    accepted = True
                    break
            alpha *= 0.5
        if not accepted:
            return False, u, None, it, t_asm, t_lin, "line search found no admissible step"
        u, energy = ut, et
        ta = time.perf_counter()
        fint, K, _ = model.neo_hookean_system(u)
        t_asm += time.perf_counter() - ta
        R = fint - f
        ref = max(np.linalg.norm(f), np.linalg.norm(fint), scale0, 1e-300)
        reached = np.allclose(u[D], target[D], rtol=0, atol=1e-14 * max(1.0, np.abs(target).max()))
        if reached and np.linalg.norm(R[free]) <= tol * ref:
            return True, u, R, it, t_asm, t_lin, ""
    return (
        False,
        u,
        None,
        max_it,
        t_asm,
        t_lin,
        f"residual {np.linalg.norm(R[free]):.3e} after {max_it} iterations",
    )


# ---------------------------------------------------------------------- modal
def solve_modal(
    domain: Domain,
    material: Material,
    n_modes: int,
    *,
    dirichlet: Sequence[Dirichlet] = (Dirichlet("x_min"),),
    order: int = 2,
    solver: str = "direct",
    model: FemModel | None = None,
) -> ModalSolution:
    """Lowest natural frequencies and modes, K φ = ω² M φ.

    Parameters
    ----------
    domain : Domain
        The solid.
    material : Material
        Needs density > 0.
    n_modes : int
        Number of modes (≥ 1).
    dirichlet : sequence of Dirichlet, optional
        Homogeneous supports; default: clamp ``"x_min"``. With none, the six rigid-body modes
        (ω ≈ 0) come first.
    order : {1, 2}, optional
        Element order.
    solver : {"direct", "amg"}, optional
        ``"direct"``: ARPACK shift-invert about σ = 0 with a sparse LU of K (default);
        ``"amg"``: LOBPCG (Knyazev 2001) preconditioned by smoothed-aggregation AMG, which
        needs no factorisation (clamped problems only).
    model : FemModel, optional
        Reuse a discretisation.

    Returns
    -------
    ModalSolution

    Raises
    ------
    ValueError
        If density ≤ 0, n_modes < 1 or too many modes are requested.
    """
    t0 = time.perf_counter()
    if material.density <= 0:
        raise ValueError("modal analysis needs density > 0")
    n_modes = int(n_modes)
    if n_modes < 1:
        raise ValueError(f"n_modes must be >= 1, got {n_modes}")
    if model is None:
        model = FemModel(domain, material, order)
    D, gD, _ = model.dirichlet(list(dirichlet))
    if np.any(gD[D] != 0):
        raise ValueError("modal analysis takes homogeneous (zero) Dirichlet conditions only")
    free = np.setdiff1d(np.arange(model.ndofs), D)
    if n_modes >= free.size - 1:
        raise ValueError(f"n_modes={n_modes} is too many for {free.size} free DOFs")
    K = model.stiffness()[free][:, free].tocsc()
    M = model.mass()[free][:, free].tocsc()
    sigma = 0.0
    if D.size == 0:
        sigma = -1e-6 * float(K.diagonal().mean() / M.diagonal().mean())
    if solver == "direct":
        w2, vecs = spl.eigsh(K, k=n_modes, M=M, sigma=sigma, which="LM")
    elif solver == "amg":
        if D.size == 0:
            raise ValueError("solver='amg' needs supports (K must be positive definite)")
        w2, vecs = _lobpcg_amg(K, M, n_modes, model, free)
    else:
        raise ValueError(f"modal solver must be 'direct' or 'amg', got {solver!r}")
    order_ix = np.argsort(w2)
    w2 = w2[order_ix]
    vecs = vecs[:, order_ix]
    modes = np.zeros((model.ndofs, n_modes))
    modes[free] = vecs
    Mfull = model.mass()
    fr = np.zeros((n_modes, 3))
    for k in range(n_modes):
        Mphi = Mfull @ modes[:, k]
        for c in range(3):
            sel = model.component == c
            fr[k, c] = modes[sel, k] @ Mphi[sel]
        fr[k] /= max(fr[k].sum(), 1e-300)
    directions = []
    for k in range(n_modes):
        c = int(np.argmax(fr[k]))
        if fr[k, c] > 0.8:
            directions.append("xyz"[c])
        elif fr[k, 1] + fr[k, 2] > 0.8:
            directions.append("yz")
        else:
            directions.append("mixed")
    freqs = np.sqrt(np.clip(w2, 0.0, None)) / (2 * np.pi)
    return ModalSolution(
        model=model,
        frequencies_hz=freqs,
        omega2=w2,
        modes=modes,
        component_fractions=fr,
        directions=directions,
        dofs=model.ndofs,
        free_dofs=int(free.size),
        solve_seconds=time.perf_counter() - t0,
    )


def _lobpcg_amg(K, M, n_modes, model, free, tol=1e-10):
    """Lowest modes by AMG-preconditioned LOBPCG on the diagonally scaled pencil."""
    import warnings

    import pyamg

    kd = float(K.diagonal().mean())
    md = float(M.diagonal().mean())
    Ks = (K / kd).tocsr()
    Ms = (M / md).tocsr()
    ml = pyamg.smoothed_aggregation_solver(
        Ks,
        B=model.rigid_body_modes(free),
        symmetry="hermitian",
        smooth=("jacobi", {"omega": 4.0 / 3.0, "weighting": "local"}),
    )
    P = ml.aspreconditioner(cycle="V")
    X = np.random.default_rng(12345).standard_normal((K.shape[0], n_modes))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # lobpcg warns when it stops at maxiter; checked below
        w2, vecs = spl.lobpcg(Ks, X, B=Ms, M=P, tol=tol, maxiter=400, largest=False)
    order_ix = np.argsort(w2)[:n_modes]
    w2, vecs = w2[order_ix] * (kd / md), vecs[:, order_ix]
    Kv = K @ vecs
    resid = np.linalg.norm(Kv - (M @ vecs) * w2, axis=0) / np.linalg.norm(Kv, axis=0)
    if np.any(resid > 1e-3):  # eigenvalue error ~ residual**2
        raise ConvergenceError(f"LOBPCG did not converge (relative residual {resid.max():.2e})")
    return w2, vecs


# ---------------------------------------------------------------------- transient
def solve_transient(
    domain: Domain,
    material: Material,
    *,
    dt: float,
    n_steps: int,
    dirichlet: Sequence[Dirichlet] = (Dirichlet("x_min"),),
    tractions: Sequence[Traction] = (),
    gravity: Vector | None = None,
    body_force: Vector | None = None,
    load_factor: Callable[[float], float] | None = None,
    rayleigh: tuple[float, float] = (0.0, 0.0),
    beta: float = 0.25,
    gamma: float = 0.5,
    record: Selector = "x_max",
    probe: Callable[[np.ndarray], np.ndarray] | None = None,
    order: int = 2,
    model: FemModel | None = None,
) -> TransientSolution:
    """Linear elastodynamics M ü + C u̇ + K u = λ(t) f by Newmark's method, from rest.

    Parameters
    ----------
    domain, material
        The solid; density must be > 0.
    dt : float
        Time step (s).
    n_steps : int
        Number of steps.
    dirichlet : sequence of Dirichlet
        Homogeneous supports (default: clamp ``"x_min"``).
    tractions, gravity, body_force
        The load pattern f (see :func:`solve_static`).
    load_factor : callable, optional
        λ(t); default 1 (a load suddenly applied at t = 0).
    rayleigh : (float, float), optional
        Damping C = a₀ M + a₁ K.
    beta, gamma : float, optional
        Newmark parameters (default: average acceleration).
    record : selector, optional
        Face whose average displacement is recorded (default ``"x_max"``).
    probe : callable, optional
        ``g(u) -> array`` of the full displacement vector, recorded instead of ``record``.
    order : {1, 2}
        Element order.
    model : FemModel, optional
        Reuse a discretisation.

    Returns
    -------
    TransientSolution
    """
    t0 = time.perf_counter()
    if material.density <= 0:
        raise ValueError("a transient analysis needs density > 0")
    if not (dt > 0 and int(n_steps) >= 1):
        raise ValueError("dt must be > 0 and n_steps >= 1")
    if model is None:
        model = FemModel(domain, material, order)
    D, gD, _ = model.dirichlet(list(dirichlet))
    _check_constraints(D, model)
    if np.any(gD[D] != 0):
        raise ValueError("the transient solver takes homogeneous Dirichlet conditions only")
    free = np.setdiff1d(np.arange(model.ndofs), D)
    K = model.stiffness()[free][:, free].tocsc()
    M = model.mass()[free][:, free].tocsc()
    C = rayleigh[0] * M + rayleigh[1] * K
    f = model.load_vector(gravity=gravity, body_force=body_force, tractions=tractions)[free]
    lf = load_factor or (lambda t: 1.0)

    def measure(uf):
        full = np.zeros(model.ndofs)
        full[free] = uf
        if probe is not None:
            return np.asarray(probe(full), dtype=float)
        return face_average(model, full, record)

    u = np.zeros(free.size)
    v = np.zeros(free.size)
    a = spl.splu(M).solve(lf(0.0) * f - C @ v - K @ u)
    Keff = spl.splu((K + M / (beta * dt**2) + C * (gamma / (beta * dt))).tocsc())
    times = [0.0]
    hist = [measure(u)]
    for n in range(1, int(n_steps) + 1):
        t = n * dt
        u_pred = u + dt * v + dt**2 * (0.5 - beta) * a
        v_pred = v + dt * (1 - gamma) * a
        rhs = (
            lf(t) * f + M @ (u_pred / (beta * dt**2)) + C @ (u_pred * gamma / (beta * dt) - v_pred)
        )
        u_new = Keff.solve(rhs)
        a = (u_new - u_pred) / (beta * dt**2)
        v = v_pred + gamma * dt * a
        u = u_new
        times.append(t)
        hist.append(measure(u))
    full = np.zeros(model.ndofs)
    full[free] = u
    return TransientSolution(
        model=model,
        times=np.array(times),
        history=np.array(hist),
        u=full,
        dofs=model.ndofs,
        solve_seconds=time.perf_counter() - t0,
    )
