"""``opsim.Material``: a body's solver parameters from Young's modulus, Poisson's ratio and density.

>>> import opsim
>>> steel_foam = opsim.Material(E=2e5, nu=0.25, density=300.0)
>>> world = opsim.World(integrator="physical", dt=1 / 240)
>>> body = steel_foam.body_box(counts=(12, 4, 4), spacing=0.01).pin(lambda p: p[:, 0] < 0.01)
>>> handle = world.add_body(body)          # stiffness and volume terms set from the material
>>> round(float(world.stiffness[0]))        # k (1/s²) of every 19-member group, c_μ included
513685

What the material sets (see :mod:`opsim.calibration.formulation` for the derivation):

* physical integrator: the spring stiffness k of every group from the shear modulus,
  k = c_μ · 2 μ / (J n_p), the surface completion of truncated groups, and for ν > 0 the
  volume term with λ (× c_λ); c_μ, c_λ are the identified correction factors
  (:data:`CORRECTIONS`, measured against FEM by ``opsim calibrate``; 1 = pure homogenisation);
* position-based (plain OP) integrator: the stiffness α of every particle from the plain-OP map
  E ≈ (n α / (N_g Δt²)) J n_p (:func:`opsim.calibration.plain_op.alpha_for`), valid where
  α ≤ 1 (ν is 0 in plain OP).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .._validate import finite
from . import formulation as fm

__all__ = ["Material", "PhysicalParameters", "CORRECTIONS", "correction_for"]

_DATA = Path(__file__).with_name("corrections.json")
#: Group radius (in spacings) of bodies built by :meth:`Material.body_box`: 19-member groups.
DEFAULT_RADIUS = 1.5


def _load_corrections() -> dict:
    try:
        return json.loads(_DATA.read_text())
    except (OSError, ValueError):
        return {}


#: Identified correction factors by stencil size and surface mode, written by the calibration
#: study (``opsim calibrate --identify``, ``docs/calibration.md``):
#: {"27/full": [{"across": 4, "nu": 0.25, "c_mu": ..., "c_lam": ...}, ...], ...}.
CORRECTIONS = _load_corrections()


def correction_for(members: int, surface: str, across: float | None, nu: float) -> tuple:
    """(c_μ, c_λ) for a stencil of ``members`` and a body ``across`` particles thick: linear
    in ν between the identified Poisson ratios, then linear in 1/across² between the
    identified resolutions (clamped at the ends); (1, 1) where nothing was identified."""
    rows = CORRECTIONS.get(f"{members}/{surface}") or []
    if not rows or across is None:
        return 1.0, 1.0
    by_across: dict = {}
    for r in rows:
        by_across.setdefault(float(r["across"]), []).append(r)
    pts = []
    for a, rs in sorted(by_across.items()):
        rs = sorted(rs, key=lambda r: r["nu"])
        nus = np.array([r["nu"] for r in rs], float)
        cm = float(np.interp(nu, nus, [r["c_mu"] for r in rs]))
        lam_rows = [r for r in rs if r["nu"] > 0]
        cl = (
            float(np.interp(nu, [r["nu"] for r in lam_rows], [r["c_lam"] for r in lam_rows]))
            if lam_rows and nu > 0
            else 1.0
        )
        pts.append((1.0 / a**2, cm, cl))
    pts.sort()
    xs = np.array([p[0] for p in pts])
    x = 1.0 / max(float(across), 1.0) ** 2
    return (
        float(np.interp(x, xs, [p[1] for p in pts])),
        float(np.interp(x, xs, [p[2] for p in pts])),
    )


@dataclass(frozen=True)
class PhysicalParameters:
    """Solver parameters of one body (physical integrator)."""

    k: float  # spring stiffness of an interior group (1/s²), correction included
    lam: float  # volume stiffness λ (Pa), correction included
    surface: str  # "none", "tangential", "full" or "frame"
    J: float  # interior second moment (kg m²)
    members: int
    across: float | None
    c_mu: float
    c_lam: float
    affine_terms: int = 0
    flat_groups: int = 0

    def to_dict(self) -> dict:
        return dict(self.__dict__)


@dataclass(frozen=True)
class Material:
    """An isotropic linear-elastic material: Young's modulus ``E`` (Pa, > 0), Poisson's ratio
    ``nu`` (−1 < ν < 0.5) and ``density`` (kg/m³, > 0).

    ``surface`` chooses the surface completion ("auto", "none", "tangential", "full",
    "frame"; see :mod:`opsim.calibration.formulation`);
    ``corrections`` overrides the identified (c_μ, c_λ) with a pair of numbers.
    """

    E: float
    nu: float = 0.0
    density: float = 1000.0
    surface: str = "auto"
    corrections: tuple | None = field(default=None)

    def __post_init__(self):
        vals = {}
        for name in ("E", "nu", "density"):
            vals[name] = finite(getattr(self, name), name)
        if vals["E"] <= 0:
            raise ValueError(f"E: Young's modulus must be > 0 Pa, got {vals['E']!r}")
        if not (-1.0 < vals["nu"] < 0.5):
            raise ValueError(
                f"nu: Poisson's ratio must lie in (-1, 0.5) for a stable isotropic solid, "
                f"got {vals['nu']!r}"
            )
        if vals["density"] <= 0:
            raise ValueError(f"density: must be > 0 kg/m³, got {vals['density']!r}")
        if self.surface not in fm.SURFACE_MODES:
            raise ValueError(f"surface: expected one of {fm.SURFACE_MODES}, got {self.surface!r}")
        if self.corrections is not None:
            c = tuple(float(v) for v in self.corrections)
            if len(c) != 2 or not all(math.isfinite(v) and v > 0 for v in c):
                raise ValueError(f"corrections: expected two positive factors, got {c!r}")
            object.__setattr__(self, "corrections", c)
        for name, v in vals.items():
            object.__setattr__(self, name, v)

    # --- constants ----------------------------------------------------------------------
    @property
    def lame(self) -> tuple[float, float]:
        """(λ, μ) in Pa."""
        return fm.lame(self.E, self.nu)

    @property
    def shear_modulus(self) -> float:
        return self.lame[1]

    def to_dict(self) -> dict:
        return {"E": self.E, "nu": self.nu, "density": self.density, "surface": self.surface}

    # --- parameters ---------------------------------------------------------------------
    def physical_parameters(
        self, spacing: float, group_radius: float | None = None, across: float | None = None
    ) -> PhysicalParameters:
        """Parameters of a cubic-lattice body of ``spacing`` (m), groups of ``group_radius``
        (default :data:`DEFAULT_RADIUS` × spacing) and ``across`` particles through its thinnest part (for the
        correction factors; None: none applied)."""
        h = float(spacing)
        if not (math.isfinite(h) and h > 0):
            raise ValueError(f"spacing: must be a positive length in m, got {spacing!r}")
        r = DEFAULT_RADIUS * h if group_radius is None else float(group_radius)
        r = max(r, h * (1 + 1e-6))
        if self.nu < 0:
            raise ValueError(
                f"nu: {self.nu} < 0 needs a negative volume stiffness, which the physical "
                "solver cannot represent (springs alone give nu = 0); use nu >= 0"
            )
        if across is not None and across < 3:
            raise ValueError(
                f"resolution: {across:g} particles across is too coarse to calibrate (need >= 3)"
            )
        members = fm.stencil_size(r, h)
        surface = fm.resolve_surface(self.surface, r, h)
        lam, mu = self.lame
        if self.corrections is not None:
            c_mu, c_lam = self.corrections
        else:
            c_mu, c_lam = correction_for(members, surface, across, self.nu)
        k = c_mu * fm.spring_stiffness(mu, h, r, self.density)
        J = fm.interior_moment(r, h, self.density * h**3)
        return PhysicalParameters(k, c_lam * lam, surface, J, members, across, c_mu, c_lam)

    # --- bodies -------------------------------------------------------------------------
    def body_box(
        self,
        size=(1.0, 1.0, 1.0),
        *,
        spacing: float = 0.1,
        counts=None,
        origin=(0.0, 0.0, 0.0),
        group_radius: float | None = None,
        **options,
    ):
        """:meth:`opsim.Body.box` with this material's density, point particles
        (``oriented=False``: the calibration is for them), groups of radius 1.5 × spacing
        (19 members: the stencil that matched FEM best, within 4.4 % in every measurement on
        held-out bars; ``docs/calibration.md``) unless ``group_radius`` is given, and the
        material attached, so that :meth:`opsim.World.add_body` configures the solver
        (:meth:`configure`)."""
        from ..body import Body

        options.setdefault("oriented", False)
        if group_radius is None:
            group_radius = DEFAULT_RADIUS * float(spacing)
        body = Body.box(
            size,
            spacing=spacing,
            counts=counts,
            origin=origin,
            density=self.density,
            group_radius=group_radius,
            **options,
        )
        return self.attach(body, group_radius=group_radius)

    def attach(self, body, group_radius: float | None = None):
        """Attach this material to ``body`` (returns it); the world configures it on add."""
        body.extra["material"] = self
        if group_radius is not None:
            body.extra["group_radius"] = float(group_radius)
        return body

    def configure(self, world, handle) -> dict:
        """Set the solver parameters of the body ``handle`` in ``world`` from this material.

        Physical integrator: per-group stiffness, surface completion and volume terms (the
        world's affine terms of all material bodies are kept together), and Anderson
        acceleration for the world if it had none. Position-based
        integrator: α per particle from the plain-OP map for the world's dt and iterations.
        Returns what was set.
        """
        body = handle.body
        h = body.spacing
        if h is None:
            raise ValueError("configure: the body has no lattice spacing (build it with a spacing)")
        geom = fm.group_geometry(world, handle)
        sizes = np.diff(geom.offsets)
        radius = body.extra.get("group_radius")
        if radius is None:
            radius = _radius_from_stencil(int(sizes.max()), h)
        across = _across(body.positions, h)
        if world.integrator != "physical":
            from .plain_op import alpha_for

            alpha, info = alpha_for(
                self.E,
                spacing=h,
                dt=world.dt,
                iterations=world.iterations,
                group_radius=radius,
                density=self.density,
                across=across,
            )
            a = world.alpha
            a[handle.slice] = alpha
            world.alpha = a
            return {"integrator": "position-based", "alpha": alpha, **info}
        p = self.physical_parameters(h, radius, across)
        k = np.full(handle.group_count, p.k)
        world.set_stiffness(k, body=handle)
        if world.acceleration == "none":
            # The volume and surface terms slow the plain local-global iteration (20 rounds
            # per step reach 96 % of the converged frequency at ν = 0, 88 % at ν = 0.25);
            # Anderson mixing converges them in 20 (docs/calibration.md §4).
            world.acceleration = "anderson"
        terms = fm.affine_terms(geom, k, p.J, p.lam, self.density, p.surface)
        reg = world._material_terms  # affine terms of every material body, by body index
        reg[handle.index] = terms
        _apply_terms(world, reg)
        out = p.to_dict()
        out.update(
            affine_terms=len(terms["groups"]),
            flat_groups=terms["flat_groups"],
            integrator="physical",
        )
        return out


def _apply_terms(world, reg: dict) -> None:
    items = [reg[i] for i in sorted(reg)]
    groups = np.concatenate([t["groups"] for t in items]) if items else np.zeros(0, np.int64)
    kinds = [s for t in items for s in t["kinds"]]
    metrics = np.concatenate([t["metrics"] for t in items]) if items else np.zeros((0, 3, 3))
    b = np.concatenate([t["b"] for t in items]) if items else np.zeros((0, 3))
    world._w.set_affine_terms(
        [int(g) for g in groups],
        kinds,
        np.ascontiguousarray(metrics, float),
        np.ascontiguousarray(b, float),
    )


def _radius_from_stencil(members: int, h: float) -> float:
    for r in (1.0, math.sqrt(2.0), math.sqrt(3.0), 2.0, math.sqrt(5.0), math.sqrt(6.0)):
        if fm.stencil_size(r * h * (1 + 1e-6), h) >= members:
            return r * h * (1 + 1e-6)
    return 1.75 * h


def _across(positions: np.ndarray, h: float) -> float:
    ext = positions.max(axis=0) - positions.min(axis=0)
    return float(np.min(ext) / h + 1.0)
