"""``opsim.Material``: an isotropic elastic material (E, ν, ρ) and the solver parameters it
gives a body.

>>> import opsim
>>> steel_foam = opsim.Material(E=2e5, nu=0.25, density=300.0)
>>> world = opsim.World(integrator="physical", dt=1 / 240)
>>> body = steel_foam.body_box(counts=(12, 4, 4), spacing=0.01).pin(lambda p: p[:, 0] < 0.01)
>>> handle = world.add_body(body)          # stiffness and volume terms set from the material
>>> round(float(world.stiffness[0]))        # k (1/s²) of every 19-member group, c_μ included
513685

What the material sets on a body (:meth:`Material.terms`; :mod:`.formulation` derives it):

* physical integrator: the spring stiffness k of every group from the shear modulus,
  k_g = c_μ · 2 μ V_g / J_g (V_g the volume the group's centre particle stands for, J_g the
  moment of a complete group; k = c_μ · 2 μ / (J n_p) on a box), the surface completion of
  truncated groups, and for ν > 0 the volume term with λ (× c_λ); c_μ, c_λ are the identified
  correction factors (:data:`CORRECTIONS`, measured against FEM by ``opsim calibrate`` on
  lattice boxes; 1 = pure homogenisation, what blue-noise bodies get);
* any body: boxes (:meth:`Material.body_box`) and bodies sampled from a mesh
  (:meth:`Material.body_mesh`, lattice with cut cells or blue noise), whose reference moments
  and thickness come from the mesh (:mod:`.formulation`, "Any body"); on a lattice the groups
  centred on cut cells take 1 + a(ν, across) φ times their k and volume weight (φ the part of
  the cell outside the mesh; :func:`cut_section_factor`, :data:`CUT_SECTION`): the box
  factors were fitted on whole-cell sections, and a is identified against FEM on training
  bars of curved section held by one layer (docs/calibration.md, "Held-out shapes");
* position-based (plain OP) integrator: the stiffness α of every particle from the plain-OP map
  E ≈ (n α / (N_g Δt²)) J n_p (:func:`opsim.material.plain_op.alpha_for`), valid where
  α ≤ 1 (ν is 0 in plain OP).

The FEM reference (:mod:`opsim.fem`) takes the same class: E, ν, the density and the Lamé
parameters (:func:`opsim.material.formulation.lame`, the one place the formula is written).
"""

from __future__ import annotations

import json
import math
import warnings
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from .._validate import finite
from . import formulation as fm
from .plain_op import alpha_for

__all__ = [
    "CORRECTIONS",
    "Material",
    "MaterialTerms",
    "PhysicalParameters",
    "correction_for",
    "validate_elastic_constants",
]

_DATA = Path(__file__).with_name("corrections.json")
#: Group radius (in spacings) of bodies built by :meth:`Material.body_box`: 19-member groups.
DEFAULT_RADIUS = 1.5
#: What the ellipsoid terms do to a calibrated body, measured (``docs/calibration.md``, "Any
#: body"), for the warning of :meth:`Material.attach`.
#: Start of the warning for oriented bodies (a regex for warnings.filterwarnings).
ORIENTED_WARNING = "material: the body has oriented particles"
ORIENTED_EFFECT = "they cut a calibrated lattice cylinder's static sag by 2-3 %"


def _load_corrections() -> dict:
    try:
        return json.loads(_DATA.read_text())
    except (OSError, ValueError):
        return {}


#: Identified correction factors by stencil size and surface mode, written by the calibration
#: study (``opsim calibrate --identify``, ``docs/calibration.md``) into ``corrections.json``
#: next to this module:
#: {"27/full": [{"across": 4, "nu": 0.25, "c_mu": ..., "c_lam": ...}, ...], ...}.
CORRECTIONS = _load_corrections()


#: The cut-cell section correction (``cut_corrections.json`` next to this module, written by
#: ``benchmarks/validate_shapes.py --cut-study``): a lattice group centred on a cut cell whose
#: particle stands for V < h³ takes 1 + a(ν, across) (1 − V/h³) times its spring stiffness and
#: volume weight, on top of the box-identified factors; a identified on training bars with
#: curved cut-cell sections, none of them held out. Empty: no correction.
_CUT_DATA = Path(__file__).with_name("cut_corrections.json")


def _load_cut() -> dict:
    try:
        return json.loads(_CUT_DATA.read_text())
    except (OSError, ValueError):
        return {}


CUT_SECTION = _load_cut()
#: Experimental override of a (the same a at every ν and thickness; ``--cut-study`` sets it):
#: None uses :data:`CUT_SECTION`.
CUT_SECTION_A = None


def cut_section_a(nu: float, across: float | None) -> float:
    """a(ν, across) of the cut-cell section correction: :data:`CUT_SECTION_A` if set, else
    p(ν) + q(ν)/across² with across clamped to the training range, p and q linear in ν between
    the identified ratios and constant beyond them; 0 without an identification or a
    thickness."""
    if CUT_SECTION_A is not None:
        return float(CUT_SECTION_A)
    fit = CUT_SECTION.get("fit") or {}
    if not fit or across is None:
        return 0.0
    lo, hi = CUT_SECTION["across_range"]
    x = 1.0 / float(np.clip(across, lo, hi)) ** 2
    nus = sorted(float(k) for k in fit)
    vals = [fit[f"{v:g}"]["p"] + fit[f"{v:g}"]["q"] * x for v in nus]
    return float(np.interp(float(nu), nus, vals))


def cut_section_factor(V, h: float, nu: float, across: float | None) -> np.ndarray:
    """(G,) factor on the stiffness and volume weight of lattice groups whose centre particle
    stands for volume ``V`` (G,): 1 + a(ν, across) φ, φ = clip(1 − V/h³, 0, 1) the part of
    the cell the surface removed (whole cells, and cells that took an outside neighbour's
    share: 1)."""
    phi = np.clip(1.0 - np.asarray(V, float) / h**3, 0.0, 1.0)
    return 1.0 + cut_section_a(nu, across) * phi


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


def validate_elastic_constants(E, nu, density=0.0) -> tuple[float, float, float]:
    """(E, ν, ρ) as floats; ValueError, naming the constant and its admissible range, unless
    they describe a stable isotropic solid: E > 0 (Pa), −1 < ν < 1/2 (a positive bulk modulus
    K = E / (3(1 − 2ν)) and shear modulus; 1/2 is the incompressible limit, which a
    pure-displacement formulation cannot represent), density ≥ 0 (kg/m³; 0: no inertia)."""
    E, nu, density = finite(E, "E"), finite(nu, "nu"), finite(density, "density")
    if E <= 0:
        raise ValueError(f"E: Young's modulus must be > 0 Pa, got {E!r}")
    if not -1.0 < nu < 0.5:
        raise ValueError(
            f"nu: Poisson's ratio must lie in (-1, 0.5) for a stable isotropic solid "
            f"(0.5 is incompressible), got {nu!r}"
        )
    if density < 0:
        raise ValueError(f"density: must be >= 0 kg/m³, got {density!r}")
    return E, nu, density


@dataclass(frozen=True)
class MaterialTerms:
    """What a material sets on one body, computed before anything is set
    (:meth:`Material.terms`) and set by :meth:`opsim.World.add_body` or
    :meth:`opsim.World.set_material_terms`."""

    integrator: str  # the world integrator they were computed for
    alpha: float | None = None  # position-based: α of every particle of the body
    stiffness: float | None = None  # physical: k of every group of the body (1/s²)
    affine: dict | None = None  # physical: affine terms, the body's own group indices
    acceleration: str | None = None  # for the world, where it has none
    rayleigh: tuple | None = None  # physical: the world's Rayleigh damping (a0, a1), from ζ
    info: dict = field(default_factory=dict)  # what was computed (for reports)


@dataclass(frozen=True)
class Material:
    """An isotropic linear-elastic material: Young's modulus ``E`` (Pa, > 0), Poisson's ratio
    ``nu`` (−1 < ν < 0.5) and ``density`` (kg/m³, ≥ 0; a body needs > 0, the FEM reference
    takes 0 for no inertia).

    ``surface`` chooses the surface completion ("auto", "none", "tangential", "full",
    "frame"; see :mod:`opsim.material.formulation`);
    ``corrections`` overrides the identified (c_μ, c_λ) with a pair of numbers.
    ``damping_ratio`` (physical integrator) is the modal damping ratio ζ of the body's first
    mode: a number ζ ≥ 0 sets stiffness-proportional Rayleigh damping a₁ = 2ζ/ω₁, ω₁ the
    body's first angular frequency (the Rayleigh quotient of its static deflection under a
    small load along each axis, the lowest of the three, with its pins — or, without any, held
    at its base as if it stood on the ground; an upper bound, 1–2 % high on bars), or
    a pair (ζ, f) sets a₁ = 2ζ/(2π f) for a frequency f in Hz of your choice. Higher modes then
    get ζ ω/ω₁ (``docs/theory.md`` §6.2, "Rayleigh damping"); rigid motion is not damped. The
    world holds one Rayleigh damping (:attr:`opsim.World.rayleigh`), which the body sets.
    """

    E: float
    nu: float = 0.0
    density: float = 1000.0
    surface: str = "auto"
    corrections: tuple | None = field(default=None)
    damping_ratio: float | tuple | None = field(default=None)

    def __post_init__(self):
        E, nu, density = validate_elastic_constants(self.E, self.nu, self.density)
        if self.surface not in fm.SURFACE_MODES:
            raise ValueError(f"surface: expected one of {fm.SURFACE_MODES}, got {self.surface!r}")
        if self.corrections is not None:
            try:
                c = tuple(float(v) for v in self.corrections)
            except (TypeError, ValueError):
                c = ()
            if len(c) != 2 or not all(math.isfinite(v) and v > 0 for v in c):
                raise ValueError(
                    f"corrections: expected two positive factors, got {self.corrections!r}"
                )
            object.__setattr__(self, "corrections", c)
        if self.damping_ratio is not None:
            object.__setattr__(self, "damping_ratio", _check_damping(self.damping_ratio))
        object.__setattr__(self, "E", E)
        object.__setattr__(self, "nu", nu)
        object.__setattr__(self, "density", density)

    # --- constants ----------------------------------------------------------------------
    @property
    def lame(self) -> tuple[float, float]:
        """The Lamé parameters (λ, μ) in Pa."""
        return fm.lame(self.E, self.nu)

    @property
    def lam(self) -> float:
        """First Lamé parameter λ (Pa)."""
        return self.lame[0]

    @property
    def mu(self) -> float:
        """Shear modulus μ = G = E / (2(1 + ν)) (Pa)."""
        return self.lame[1]

    @property
    def shear_modulus(self) -> float:
        """Shear modulus G = μ (Pa)."""
        return self.mu

    @property
    def bulk_modulus(self) -> float:
        """Bulk modulus K = E / (3(1 − 2ν)) (Pa)."""
        return self.E / (3.0 * (1.0 - 2.0 * self.nu))

    def to_dict(self) -> dict:
        d = {"E": self.E, "nu": self.nu, "density": self.density, "surface": self.surface}
        if self.damping_ratio is not None:
            d["damping_ratio"] = self.damping_ratio
        return d

    # --- parameters ---------------------------------------------------------------------
    def physical_parameters(
        self,
        spacing: float,
        group_radius: float | None = None,
        across: float | None = None,
        *,
        regular: bool = True,
    ) -> PhysicalParameters:
        """Parameters of a body of ``spacing`` (m), groups of ``group_radius`` (default
        :data:`DEFAULT_RADIUS` × spacing) and ``across`` particles through its thinnest part
        (for the correction factors; None: none applied). ``regular``: a cubic lattice, which
        the identified factors are for; an irregular (blue-noise) body gets none (c = 1, the
        homogenised prediction). ValueError for a ν beyond the identified ones (no
        extrapolation of the factors)."""
        h = float(spacing)
        if not (math.isfinite(h) and h > 0):
            raise ValueError(f"spacing: must be a positive length in m, got {spacing!r}")
        r = DEFAULT_RADIUS * h if group_radius is None else float(group_radius)
        r = max(r, h * (1 + 1e-6))
        self._check_density()
        if self.nu < 0:
            raise ValueError(
                f"nu: {self.nu} < 0 needs a negative volume stiffness, which the physical "
                "solver cannot represent (springs alone give nu = 0); use nu >= 0"
            )
        if across is not None and across < fm.MIN_ACROSS * (1 - 1e-9):  # 2.9999… is 3
            raise ValueError(
                f"resolution: {across:g} particles across is too coarse to calibrate "
                f"(need >= {fm.MIN_ACROSS})"
            )
        members = fm.stencil_size(r, h)
        surface = fm.resolve_surface(self.surface, r, h)
        lam, mu = self.lame
        if self.corrections is not None:
            c_mu, c_lam = self.corrections
        elif not regular:
            c_mu, c_lam = 1.0, 1.0
        else:
            rows = CORRECTIONS.get(f"{members}/{surface}") or []
            top = _top_nu(rows)
            if top is not None and self.nu > top + 1e-12:
                raise ValueError(
                    f"nu: {self.nu:g} is beyond the Poisson ratios the {members}-member "
                    f"'{surface}' correction factors were identified for (up to {top:g}); "
                    "pass corrections=(c_mu, c_lam) to use chosen factors instead"
                )
            c_mu, c_lam = correction_for(members, surface, across, self.nu)
        k = c_mu * fm.spring_stiffness(mu, h, r, self.density)
        J = fm.interior_moment(r, h, self.density * h**3)
        return PhysicalParameters(k, c_lam * lam, surface, J, members, across, c_mu, c_lam)

    def _check_density(self) -> None:
        if self.density <= 0:
            raise ValueError(
                f"density: a body needs a density > 0 kg/m³ (0 is for the FEM reference's "
                f"static analyses), got {self.density!r}"
            )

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
        material attached, so that :meth:`opsim.World.add_body` sets its terms
        (:meth:`terms`)."""
        from ..body import Body

        self._check_density()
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

    def body_mesh(
        self,
        mesh,
        *,
        spacing: float,
        sampling: str = "lattice",
        group_radius: float | None = None,
        **options,
    ):
        """:meth:`opsim.Body.from_mesh` with this material's density, point particles
        (``oriented=False``), groups of radius 1.5 × spacing unless ``group_radius`` is given
        (19 members on a lattice, as :meth:`body_box`), and the material attached.
        ``sampling``: "lattice" (masses from the cells' volume inside the mesh) or
        "blue-noise"; other options as :func:`opsim.geometry.body_from_mesh`."""
        from ..body import Body

        self._check_density()
        options.setdefault("oriented", False)
        h = float(spacing)
        if group_radius is None:
            group_radius = DEFAULT_RADIUS * h
        body = Body.from_mesh(
            mesh,
            spacing=h,
            density=self.density,
            group_radius=group_radius,
            sampling=sampling,
            **options,
        )
        return self.attach(body, group_radius=group_radius)

    def attach(self, body, group_radius: float | None = None):
        """Attach this material to ``body`` (returns it; ``group_radius``, when given, is the
        radius its implicit groups were built with); the world sets its terms on add.

        The material calibrates the physical energy's point-mass springs: on an oriented
        body (``oriented=True``) the physical integrator adds each particle's ellipsoid term,
        which the calibration does not include, and :meth:`terms` warns
        (:class:`UserWarning`) when it computes the physical terms of such a body. Build it
        with ``oriented=False``, as :meth:`body_box` and :meth:`body_mesh` do, to match E
        and ν."""
        body.material = self
        if group_radius is not None:
            body.group_radius = float(group_radius)
        body.validate()
        return body

    def terms(self, world, body) -> MaterialTerms:
        """What this material sets on ``body`` in ``world``: a :class:`opsim.Body` about to be
        added (:meth:`opsim.World.add_body` calls this before it touches the engine) or the
        :class:`opsim.BodyHandle` of one already there. Nothing is changed; ValueError when
        the body cannot take the material (no spacing, explicit groups, a linear or quadratic
        goal mode with β > 0, fewer than
        :data:`~opsim.material.formulation.MIN_ACROSS` particles across — on a mesh body the
        diameter of the largest ball inside, in spacings —, ν < 0 or ν beyond the identified
        factors for the physical integrator, an E plain OP cannot reach at the world's dt and
        iterations).

        Physical integrator: k of every group, the surface completion and volume terms
        (checked on a scratch world holding the body alone), and Anderson acceleration for
        the world if it has none. Position-based integrator: α of every particle from the
        plain-OP map for the world's dt and iterations.
        """
        from ..world import BodyHandle

        handle = body if isinstance(body, BodyHandle) else None
        b = handle.body if handle is not None else body
        h = b.spacing
        if h is None:
            raise ValueError(
                "spacing: the body has no lattice spacing; build it with one "
                "(Body.box, Body.from_points(spacing=...)) to take a material"
            )
        if b.groups is not None:
            raise ValueError("groups: a material needs implicit groups (edges), not explicit ones")
        if b.mode != "rigid" and b.beta > 0:
            # E_β = β E_fit + (1 − β) E_rigid (docs/theory.md §6.3): β would take that share of
            # the calibrated springs' stiffness away from affine deformation.
            raise ValueError(
                f"mode: a material calibrates rigid-mode springs; mode={b.mode!r} with "
                f"beta={b.beta} would remove {b.beta:g} of their stiffness against "
                f"{'affine' if b.mode == 'linear' else 'quadratic'} deformation; "
                "use mode='rigid' (or beta=0)"
            )
        self._check_density()
        regular = getattr(b.sampling, "method", "lattice") == "lattice"
        depth = _depth(b, h)
        if depth is not None:
            across = _mesh_across(b, depth, h)
        else:
            across = fm.lattice_across(b.positions, h)
        physical = world.integrator == "physical"
        source = None  # (world, handle) whose engine holds the body's groups
        if physical or b.group_radius is None:
            source = (world, handle) if handle is not None else _scratch(b)
            geom = _geometry(*source)
        radius = b.group_radius
        if radius is None:
            radius = _radius_from_stencil(int(np.diff(geom.offsets).max()), h)
        if not physical and self.damping_ratio is not None:
            raise ValueError(
                "damping_ratio: Rayleigh damping is a setting of the physical integrator; "
                "this world runs position-based (use World(integrator='physical'), or the "
                "world's velocity damping)"
            )
        if not physical:
            alpha, info = alpha_for(
                self.E,
                spacing=h,
                dt=world.dt,
                iterations=world.iterations,
                group_radius=radius,
                density=self.density,
                across=across,
            )
            info = {"integrator": "position-based", "alpha": alpha, **info}
            return MaterialTerms("position-based", alpha=alpha, info=info)
        p = self.physical_parameters(h, radius, across, regular=regular)
        ref = fm.body_reference(
            geom, self.density, h, radius, regular=regular, depth=depth, across=across
        )
        k = p.c_mu * fm.group_stiffness(self.mu, ref)
        # whole cells of a lattice take p.k itself, bit for bit (a box is unchanged)
        k = np.where(np.abs(ref.V / h**3 - 1.0) <= 1e-9, p.k, k) if regular else k
        lam_scale = None
        if regular and self.corrections is None:
            # the box factors were fitted on whole-cell sections; cut cells take their own
            f_cut = cut_section_factor(ref.V, h, self.nu, across)
            if np.any(f_cut != 1.0):
                k, lam_scale = k * f_cut, f_cut
        affine = fm.affine_terms(
            geom,
            k,
            ref.J,
            p.lam,
            self.density,
            p.surface,
            complete=ref.complete,
            cut=_cut_groups(ref, h, regular),
            lam_scale=lam_scale,
        )
        info = p.to_dict()
        info.update(
            affine_terms=len(affine["groups"]),
            flat_groups=affine["flat_groups"],
            linear_fit_groups=affine["linear_fit_groups"],
            sampling="lattice" if regular else "irregular",
            J_surface=ref.J_surface,
            interior_groups=ref.interior_groups,
            k_range=(float(k.min()), float(k.max())),
            integrator="physical",
        )
        stiff = p.k if np.all(k == p.k) else k
        # The volume and surface terms slow the plain local-global iteration (20 rounds
        # per step reach 96 % of the converged frequency at ν = 0, 88 % at ν = 0.25);
        # Anderson mixing converges them in 20 (docs/calibration.md §4).
        out = MaterialTerms(
            "physical", stiffness=stiff, affine=affine, acceleration="anderson", info=info
        )
        if handle is None:  # the engine's own checks, on the scratch world: nothing is lost
            source[0].set_material_terms(source[1], out)
        if self.damping_ratio is not None:
            ray, info["damping"] = self._rayleigh(b, out, source, handle)
            out = replace(out, rayleigh=ray)
        if b.oriented:
            info["oriented"] = f"ellipsoid terms not calibrated ({ORIENTED_EFFECT})"
            warnings.warn(
                f"{ORIENTED_WARNING}; the material calibrates the "
                "point-mass springs only, and the physical integrator's ellipsoid terms "
                f"({ORIENTED_EFFECT}) are not part of E and nu. Build it with "
                "oriented=False to match the material",
                UserWarning,
                stacklevel=3,
            )
        return out

    def _rayleigh(self, b, terms, source, handle) -> tuple:
        """(a₀, a₁) for :attr:`damping_ratio`, and what was computed."""
        d = self.damping_ratio
        if isinstance(d, tuple):
            zeta, f = d
            omega = 2.0 * math.pi * f
            how = "given"
        else:
            zeta = d
            if handle is not None:  # a scratch world, not the user's
                source = _scratch(b)
                source[0].set_material_terms(source[1], terms)
            omega = _first_omega(*source, b.spacing)
            how = "Rayleigh quotient of the static deflection"
        a1 = 2.0 * zeta / omega
        info = {"zeta": zeta, "f1_hz": omega / (2.0 * math.pi), "f1_from": how, "a1": a1}
        return (0.0, a1), info

    def configure(self, world, handle) -> dict:
        """Set this material's terms (:meth:`terms`) on the body ``handle`` already in
        ``world``; on error nothing changes. Returns what was set."""
        t = self.terms(world, handle)
        world.set_material_terms(handle, t)
        return dict(t.info)


def _check_damping(d):
    """ζ ≥ 0, or (ζ ≥ 0, f > 0 in Hz)."""
    msg = f"damping_ratio: expected ζ >= 0 or (ζ, frequency in Hz), got {d!r}"
    if isinstance(d, (tuple, list)):
        if len(d) != 2:
            raise ValueError(msg)
        z, f = (_float(v, msg) for v in d)
        if not (z >= 0 and f > 0):
            raise ValueError(msg)
        return (z, f)
    z = _float(d, msg)
    if not z >= 0:
        raise ValueError(msg)
    return z


def _float(v, msg) -> float:
    if isinstance(v, (bool, str, bytes)):
        raise ValueError(msg)
    try:
        x = float(v)
    except (TypeError, ValueError):
        raise ValueError(msg) from None
    if not math.isfinite(x):
        raise ValueError(msg)
    return x


def _first_omega(world, handle, spacing: float) -> float:
    """First angular frequency (rad/s) of the body ``handle``, alone in the physical ``world``
    (which this changes): the Rayleigh quotient ω² = Σ m g·u / Σ m |u|² of the static deflection
    u under a small uniform load g along each axis — an upper bound of ω₁² for the mode that
    load excites (1.2 / 1.4 % above the frequency the calibrated 16×4×4 gel / foam bars of
    ``benchmarks/bench_materials.py`` vibrate at) — the lowest of the three. The load is
    scaled until the deflection is below 1e-4 of the body's size: the model is geometrically
    nonlinear, and a large sag (a gel bar at 1 m/s² sags a third of its length) shifts it.
    A body without pinned particles is taken as standing on its base (its particles within
    half a spacing of the lowest z held): what a body resting on the ground approximates."""
    sl = handle.slice
    if not np.any(world.pinned[sl]):
        z = world.rest_positions[sl, 2]
        pins = world.pinned
        pins[sl] = z < z.min() + 0.5 * spacing
        world.pinned = pins
    rest = world.rest_positions
    m = world.masses[sl]
    size = float(np.ptp(rest[sl], axis=0).max()) or spacing
    best = math.inf
    for axis in range(3):
        mag = 1.0
        for _ in range(3):
            g = np.zeros(3)
            g[axis] = mag
            world.positions = rest
            world.gravity = g
            world.solve_static(tol=1e-8, max_iterations=2000)
            u = (world.positions - rest)[sl]
            umax = float(np.abs(u).max())
            if umax <= 1e-4 * size or umax == 0.0:
                break
            mag *= 0.5e-4 * size / umax
        den = float(np.sum(m * np.sum(u * u, axis=1)))
        if den > 0:
            best = min(best, math.sqrt(mag * float(np.sum(m * u[:, axis])) / den))
    world.positions = rest
    world.gravity = (0.0, 0.0, 0.0)
    return best


def _scratch(body):
    """A physical world holding only ``body`` (without its material), and its handle: the
    group structure the engine builds for it."""
    from ..world import World

    w = World(integrator="physical", gravity=(0.0, 0.0, 0.0), threads=1)
    return w, w.add_body(replace(body, material=None))


def _geometry(world, handle) -> fm.GroupGeometry:
    """Rest geometry of the groups of body ``handle`` in ``world``, in the body's indices."""
    off, mem = world.group_structure()
    g0, gc = handle.group_start, handle.group_count
    sub = np.asarray(off[g0 : g0 + gc + 1], np.int64)
    members = np.asarray(mem[sub[0] : sub[-1]], np.int64) - handle.start
    sl = handle.slice
    return fm.group_geometry(sub - sub[0], members, world.rest_positions[sl], world.masses[sl])


#: Experimental: the frame volume fit on an irregular body's surface groups too.
IRREGULAR_FRAME = False


def _cut_groups(ref, h: float, regular: bool) -> np.ndarray:
    """(G,) bool: the groups centred on a cut cell (a lattice particle standing for less or
    more than h³) or, on an irregular body, the groups that need completion."""
    if regular:
        return np.abs(ref.V / h**3 - 1.0) > 1e-9
    if not IRREGULAR_FRAME or ref.complete is None:
        return np.zeros(len(ref.V), bool)
    return ~np.asarray(ref.complete, bool)


def _top_nu(rows) -> float | None:
    """The largest ν identified at every resolution (beyond it some resolution would
    extrapolate)."""
    by: dict = {}
    for r in rows:
        by.setdefault(float(r["across"]), []).append(float(r["nu"]))
    return min(max(v) for v in by.values()) if by else None


def _depth(body, h: float):
    """(N,) depth of each particle below the body's mesh, or None without a mesh or when the
    mesh does not hold the particles (a body moved without its mesh)."""
    mesh = getattr(body, "mesh", None)
    if mesh is None:
        return None
    from ..geometry.sampling import contains

    if contains(mesh, body.positions).mean() < 0.99:
        return None
    return fm.surface_depth(mesh, body.positions, h)


def _mesh_across(body, depth, h: float) -> float:
    """Particles across the thinnest part of a mesh body: the diameter of the largest ball
    inside, 2 max depth / h, over the particles and the midpoints of their edges (so that an
    even number of rows, whose middle lies between particles, counts whole)."""
    d = float(depth.max())
    if body.edges is not None and len(body.edges):
        e = body.edges
        mid = 0.5 * (body.positions[e[:, 0]] + body.positions[e[:, 1]])
        cand = np.argsort(-0.5 * (depth[e[:, 0]] + depth[e[:, 1]]))[:256]
        d = max(d, float(fm.surface_depth(body.mesh, mid[cand], h).max()))
    return 2.0 * d / h


def _radius_from_stencil(members: int, h: float) -> float:
    for r in (1.0, math.sqrt(2.0), math.sqrt(3.0), 2.0, math.sqrt(5.0), math.sqrt(6.0)):
        if fm.stencil_size(r * h * (1 + 1e-6), h) >= members:
            return r * h * (1 + 1e-6)
    return 1.75 * h
