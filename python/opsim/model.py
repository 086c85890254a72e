"""The spring-frame model (``docs/theory.md`` §4): what Oriented Particles simulates, made executable.

Every shape-matching group is a **rigid frame** (R, t) carrying the group's rest shape; each member
particle is tied to its attachment point R q_i + t by a **zero-length spring** of stiffness k per
unit mass (1/s²). An oriented particle is a solid ellipsoid whose every mass element is tied to the
frame by its own spring. This module computes, independently of the OP code path:

* the springs' energy, net force and net torque on any frame pose (:meth:`SpringFrame.energy`,
  :meth:`SpringFrame.force`, :meth:`SpringFrame.torque`), the ellipsoid volumes integrated by a
  tensor-product Gauss rule in ellipsoidal coordinates (:func:`quadrature_rule`);
* the frame's equilibrium, by Newton's method on SO(3) × R³ from several starts — no polar
  decomposition (:meth:`SpringFrame.equilibrium`) — next to OP's (c, R) for the same group;
* the ellipsoid's second moment ∫ρ (R y)(R̄ y)ᵀ dV by quadrature, against the derived
  (1/5) m R D R̄ᵀ and the printed (1/5) m D R (:func:`ellipsoid_second_moment`);
* the whole check on many random groups (:func:`verify`, the ``opsim verify`` command);
* the body energy E(x) of a world and its gradient (:func:`body_energy`,
  :func:`body_energy_gradient`).

>>> import numpy as np, opsim.model as om
>>> rng = np.random.default_rng(0)
>>> rest = rng.normal(size=(6, 3)); cur = rest @ np.diag([1.2, 0.9, 1.0]) + 0.1
>>> sf = om.SpringFrame(rest, cur, np.ones(6), k=100.0)
>>> eq = sf.equilibrium()
>>> bool(np.allclose(eq.rotation, sf.op_frame().rotation, atol=1e-10))
True
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import _opsim
from ._validate import points, positive, vector

DEFAULT_QUADRATURE = (3, 3, 4)
#: Relative rotational curvature below which a frame's rotation counts as not unique.
UNIQUE_TOL = _opsim.UNIQUE_TOL


def _rule(q) -> tuple[int, int, int]:
    try:
        r = tuple(int(v) for v in q)
    except (TypeError, ValueError):
        raise ValueError(f"quadrature: expected three integers, got {q!r}") from None
    if len(r) != 3:
        raise ValueError(f"quadrature: expected (radial, polar, azimuthal), got {q!r}")
    return r


@dataclass(frozen=True)
class Frame:
    """A frame pose: rotation (3, 3) and translation (3,)."""

    rotation: np.ndarray
    translation: np.ndarray


@dataclass(frozen=True)
class Equilibrium:
    """The frame equilibrium found by Newton's method (see :meth:`SpringFrame.equilibrium`).

    ``curvature`` are the eigenvalues of the rotational Hessian (translation eliminated)
    relative to k M L²; ``unique`` is False where the smallest is ~0 (the rotation is free, as
    for a collinear group without orientation).
    """

    rotation: np.ndarray
    translation: np.ndarray
    energy: float
    gradient: float
    iterations: int
    starts: int
    curvature: tuple
    unique: bool
    attachments: np.ndarray


@dataclass(frozen=True)
class OPFrame:
    """OP's frame for the group: centre c, rotation R, goals g_i = R q_i + c."""

    center: np.ndarray
    rotation: np.ndarray
    goals: np.ndarray


class SpringFrame:
    """One group as a rigid frame tied to its particles by zero-length springs.

    Parameters
    ----------
    rest, current : (n, 3) rest and current positions (m).
    masses : (n,) kg (>= 0, not all zero).
    k : spring stiffness per unit mass (1/s², > 0).
    rest_orientations, orientations : (n, 4) quaternions (x, y, z, w) of oriented particles.
    radii : (n, 3) ellipsoid radii (m, > 0) of oriented particles.
    quadrature : (radial, polar, azimuthal) points of the ellipsoid rule.
    """

    def __init__(
        self,
        rest,
        current,
        masses,
        *,
        k: float = 1.0,
        rest_orientations=None,
        orientations=None,
        radii=None,
        quadrature=DEFAULT_QUADRATURE,
    ):
        self.rest = points(rest, "rest")
        n = self.rest.shape[0]
        if n == 0:
            raise ValueError("rest: empty group (need at least one particle)")
        self.current = points(current, "current", n)
        self.masses = vector(masses, "masses", n)
        if np.any(self.masses < 0) or not np.any(self.masses > 0):
            raise ValueError("masses: must be >= 0 and not all zero (a zero-mass group)")
        self.k = positive(k, "k")
        given = [rest_orientations is not None, orientations is not None, radii is not None]
        if any(given) and not all(given):
            raise ValueError(
                "orientations: give rest_orientations, orientations and radii together (or none)"
            )
        self.oriented = all(given)
        if self.oriented:
            self.rest_orientations = points(rest_orientations, "rest_orientations", n, cols=4)
            self.orientations = points(orientations, "orientations", n, cols=4)
            self.radii = points(np.broadcast_to(np.asarray(radii, float), (n, 3)), "radii", n)
        else:
            self.rest_orientations = self.orientations = self.radii = None
        self.quadrature = _rule(quadrature)

    def _args(self):
        return (self.rest, self.current, self.masses, self.k)

    def _kw(self):
        return dict(
            rest_orientations=self.rest_orientations,
            orientations=self.orientations,
            radii=self.radii,
            quadrature=self.quadrature,
        )

    def evaluate(self, rotation, translation) -> dict:
        """Energy (J), force (N), torque about t (N m) and attachments R q_i + t of a frame."""
        R = np.ascontiguousarray(rotation, dtype=np.float64)
        if R.shape != (3, 3) or not np.all(np.isfinite(R)):
            raise ValueError(f"rotation: expected a finite (3, 3) matrix, got shape {R.shape}")
        t = vector(translation, "translation", 3, allow_scalar=False)
        return _opsim.spring_frame_eval(*self._args(), R, tuple(t), **self._kw())

    def energy(self, rotation, translation) -> float:
        """Spring energy (J) of the frame (R, t)."""
        return self.evaluate(rotation, translation)["energy"]

    def force(self, rotation, translation) -> np.ndarray:
        """Net force (N) of the springs on the frame."""
        return self.evaluate(rotation, translation)["force"]

    def torque(self, rotation, translation) -> np.ndarray:
        """Net torque (N m) of the springs on the frame, about t."""
        return self.evaluate(rotation, translation)["torque"]

    def equilibrium(self, *, random_starts: int = 2, seed: int = 0x5EED) -> Equilibrium:
        """Minimise the spring energy over SO(3) × R³ by Newton steps on a rotation vector,
        from the identity, the three half-turns and ``random_starts`` random rotations."""
        d = self._equilibrium(random_starts, seed)
        return Equilibrium(
            rotation=d["rotation"],
            translation=d["translation"],
            energy=d["energy"],
            gradient=d["gradient"],
            iterations=d["iterations"],
            starts=d["starts"],
            curvature=tuple(d["curvature"]),
            unique=bool(d["unique"]),
            attachments=d["attachments"],
        )

    def _equilibrium(self, random_starts=2, seed=0x5EED) -> dict:
        if int(random_starts) != random_starts or random_starts < 0:
            raise ValueError(f"random_starts: must be an integer >= 0, got {random_starts!r}")
        return _opsim.spring_frame_equilibrium(
            *self._args(), **self._kw(), random_starts=int(random_starts), seed=int(seed)
        )

    def op_frame(self) -> OPFrame:
        """OP's frame for this group (the engine's shape matching, rigid mode)."""
        d = self._equilibrium(0)
        return OPFrame(d["op_center"], d["op_rotation"], d["op_goals"])

    def check(self) -> dict:
        """Compare the model with OP on this group: relative net force |F|/(k M L) and torque
        |τ|/(k M L_r L) at OP's frame, |t* − c|/L, ‖R* − R_OP‖_F, max goal difference / L, with
        L_r, L_c the RMS rest and current radii and L = L_r + L_c (bounds on Σ|f|, Σ|τ|)."""
        d = self._equilibrium()
        L, Lr = d["length_scale"], d["rest_length"]
        fs = self.k * d["mass"] * L
        ev = self.evaluate(d["op_rotation"], d["op_center"])
        return dict(
            force=float(np.linalg.norm(ev["force"]) / fs),
            torque=float(np.linalg.norm(ev["torque"]) / (fs * Lr)),
            translation=float(np.linalg.norm(d["translation"] - d["op_center"]) / L),
            rotation=float(np.linalg.norm(d["rotation"] - d["op_rotation"])),
            goals=float(np.abs(d["attachments"] - d["op_goals"]).max() / L),
            unique=bool(d["unique"]),
            curvature=tuple(d["curvature"]),
        )


# --- the ellipsoid term ---------------------------------------------------------------------
def _quat(q, name):
    a = np.asarray(q, float).reshape(-1)
    if a.shape != (4,):
        raise ValueError(f"{name}: expected a quaternion (x, y, z, w), got shape {a.shape}")
    return tuple(float(v) for v in a)


def ellipsoid_second_moment(
    mass, radii, orientation, rest_orientation=(0, 0, 0, 1), *, quadrature=DEFAULT_QUADRATURE
) -> np.ndarray:
    """∫ρ (R y)(R̄ y)ᵀ dV over a solid ellipsoid (mass kg, radii m, quaternions x, y, z, w), by
    the tensor-product Gauss rule. Equals (1/5) m R D R̄ᵀ up to rounding for the default rule."""
    r = tuple(float(v) for v in np.asarray(radii, float).reshape(3))
    return _opsim.ellipsoid_second_moment(
        float(mass),
        r,
        _quat(orientation, "orientation"),
        _quat(rest_orientation, "rest_orientation"),
        _rule(quadrature),
    )


def ellipsoid_closed_forms(mass, radii, orientation, rest_orientation=(0, 0, 0, 1)):
    """(derived (1/5) m R D R̄ᵀ, printed (1/5) m D R) — ``docs/theory.md`` §3."""
    r = tuple(float(v) for v in np.asarray(radii, float).reshape(3))
    return _opsim.ellipsoid_closed_forms(
        float(mass), r, _quat(orientation, "orientation"), _quat(rest_orientation, "rest")
    )


def quadrature_rule(quadrature=DEFAULT_QUADRATURE):
    """Points y of the unit ball (n, 3), their volume fractions (n,), the highest polynomial
    degree integrated exactly, and the rule's relative rounding bound for a second moment."""
    return _opsim.quadrature_rule(_rule(quadrature))


# --- verification ---------------------------------------------------------------------------
CATEGORIES = tuple(_opsim.verify_categories())

#: Pass thresholds of ``opsim verify``: a few times what 10,000 groups per category give over
#: seeds 0–5 (force ≤ 2.7e-14, torque ≤ 1.4e-13, translation and goals ≤ 7.2e-13, rotation ≤ 2.1e-11
#: where it is well determined). A rotation whose curvature c is small is determined only to
#: rounding / c, so it is judged by max rotation error × min curvature (≤ 3.3e-16 observed).
FORCE_TOL = 1e-13
TORQUE_TOL = 1e-12
#: Torque where every rotation of the group is an equilibrium (collinear groups; ≤ 5.3e-12 seen).
TORQUE_TOL_NONUNIQUE = 2e-11
EQUILIBRIUM_TOL = 2e-12
ROTATION_TOL = 1e-10
ROTATION_CURVATURE_TOL = 1e-14


def verify(groups: int = 10_000, seed: int = 0, categories=None, quadrature_samples=None):
    """Check the model against OP on ``groups`` random groups per category (Rust, parallel).

    Returns a dict: ``categories`` (one row per category, maxima over its groups, see
    :func:`format_table`), ``quadrature`` (the ellipsoid rule against the closed forms) and
    ``passed``.
    """
    if int(groups) != groups or groups < 1:
        raise ValueError(f"groups: must be an integer >= 1, got {groups!r}")
    if categories is not None:
        bad = [c for c in categories if c not in CATEGORIES]
        if bad:
            raise ValueError(f"categories: unknown {bad}; expected some of {list(CATEGORIES)}")
    qs = int(groups) if quadrature_samples is None else int(quadrature_samples)
    rows, quad = _opsim.verify_model(
        int(groups), int(seed), None if categories is None else list(categories), qs
    )
    for r in rows:
        r["pass"] = bool(
            r["max_force"] < FORCE_TOL
            and r["max_torque"] < (TORQUE_TOL if r["unique"] else TORQUE_TOL_NONUNIQUE)
            and r["max_translation"] < EQUILIBRIUM_TOL
            and (
                r["max_rotation"] < ROTATION_TOL
                or r["max_rotation"] * r["min_curvature"] < ROTATION_CURVATURE_TOL
            )
            and r["max_goals"] < EQUILIBRIUM_TOL
        )
    quad["pass"] = bool(quad["max_error_derived"] <= quad["bound"])
    return dict(
        groups=int(groups),
        seed=int(seed),
        thresholds=dict(
            force=FORCE_TOL,
            torque=TORQUE_TOL,
            torque_nonunique=TORQUE_TOL_NONUNIQUE,
            equilibrium=EQUILIBRIUM_TOL,
            rotation=ROTATION_TOL,
            rotation_curvature=ROTATION_CURVATURE_TOL,
        ),
        categories=rows,
        quadrature=quad,
        passed=all(r["pass"] for r in rows) and quad["pass"],
    )


def format_table(result: dict) -> str:
    """The verification result as a plain-text table."""
    lines = []
    hdr = (
        f"{'category':<20}{'groups':>7}{'non-uniq':>9}{'|F|/kML':>10}{'|τ|/kMLrL':>10}"
        f"{'|t*-c|/L':>10}{'‖R*-R‖':>10}{'goals/L':>10}{'min curv':>10}  pass"
    )
    lines.append(hdr)
    lines.append("-" * len(hdr))
    for r in result["categories"]:
        mc = r["min_curvature"]
        lines.append(
            f"{r['category']:<20}{r['groups']:>7}{r['nonunique']:>9}"
            f"{r['max_force']:>10.1e}{r['max_torque']:>10.1e}"
            f"{r['max_translation']:>10.1e}{r['max_rotation']:>10.1e}{r['max_goals']:>10.1e}"
            f"{(mc if mc is not None else float('nan')):>10.1e}  {'yes' if r['pass'] else 'NO'}"
        )
    nonu = [r for r in result["categories"] if r["nonunique"]]
    if nonu:
        lines.append("")
        lines.append("non-unique rotations (not judged; any of them minimises the energy):")
        for r in nonu:
            lines.append(
                f"  {r['category']:<18} {r['nonunique']} groups: ‖R*-R_OP‖ up to "
                f"{r['nonunique_max_rotation']:.2f}, goals/L up to {r['nonunique_max_goals']:.1e}, "
                f"|E_OP - E*|/(k M Lr L) up to {r['max_energy_gap']:.1e}"
            )
    q = result["quadrature"]
    lines.append("")
    lines.append(
        f"ellipsoid quadrature ({q['points']} points, exact to degree {q['exact_degree']}), "
        f"{q['samples']} random ellipsoids:"
    )
    lines.append(
        f"  |Q - (1/5) m R D R̄ᵀ| / (m max D / 5) <= {q['max_error_derived']:.1e} "
        f"(stated bound {q['bound']:.1e})  {'yes' if q['pass'] else 'NO'}"
    )
    lines.append(
        f"  |Q - (1/5) m D R|   / (m max D / 5): min {q['min_error_printed']:.2f}, "
        f"median {q['median_error_printed']:.2f}  (the printed form does not match)"
    )
    t = result["thresholds"]
    lines.append("")
    lines.append(
        f"thresholds: force < {t['force']:.0e}, torque < {t['torque']:.0e} "
        f"({t['torque_nonunique']:.0e} where the rotation is not unique); translation, goals < "
        f"{t['equilibrium']:.0e}; rotation < {t['rotation']:.0e} or rotation × curvature < "
        f"{t['rotation_curvature']:.0e} (unique rotations).  "
        f"{'PASSED' if result['passed'] else 'FAILED'}"
    )
    return "\n".join(lines)


# --- the body energy ------------------------------------------------------------------------
def body_energy(world) -> float:
    """Spring-frame energy E(x) (J) of a world's current state (``docs/theory.md`` §6)."""
    return world.energy()


def body_energy_gradient(world):
    """(E, ∂E/∂x (N, 3)) of a world's current state; −∂E/∂x_i = Σ_k k_k m_i (g_ik − x_i)."""
    return world.energy_gradient()
