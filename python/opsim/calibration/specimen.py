"""Test specimens: a lattice bar and the continuum solid it stands for.

Each lattice particle stands for a cube cell of side h centred on it, so a bar of
``counts = (nx, ny, nz)`` particles is the solid [0, nx h] × [0, ny h] × [0, nz h]. A clamped
end is a pinned layer of particles; its continuum counterpart is a clamp on the layer's centre
plane (``docs/theory.md`` §6: taking the outer particle centres as the solid's faces instead was
22–43 % off). So:

* cantilever (bending, tip load, twist, vibration): first layer pinned, FEM solid
  [h/2, nx h] × [0, ny h] × [0, nz h] clamped at x = h/2;
* stretch: both end layers pinned and pulled apart, FEM solid [h/2, (nx − ½) h] × … clamped on
  both faces (``ends="clamped"``).

All comparisons probe the FEM displacement at the particles' rest positions and apply the same
estimator to both sides; this module holds what the two sides share: the specimen, the load
sizes (:data:`LOADS`), the measurement names (:data:`ALL`) and the estimators

* tip deflection: −mean u_z over the tip layer;
* twist: least-squares rotation of the tip layer about the x axis through its centroid
  (:func:`tip_rotation`);
* stretch: axial strain and lateral strains as least-squares slopes of u_x(x), u_y(y), u_z(z)
  over the particles of the middle half (:func:`lateral_strains`); effective
  ν = −(ε_y + ε_z) / (2 ε_x) (:func:`effective_poisson`).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from ..material.formulation import MIN_ACROSS, stencil_size

__all__ = [
    "ALL",
    "LOADS",
    "MIN_ACROSS",
    "Specimen",
    "check_resolution",
    "effective_poisson",
    "lateral_strains",
    "tip_rotation",
]

#: Load sizes per unit (E = 1 Pa is not needed: linear results are rescaled by these).
LOADS = {"g": 1e-3, "force_per_E": 1e-9, "torque_per_E": 1e-11, "strain": 1e-4}

#: Every measurement, by the name both sides report it under.
ALL = ("gravity_deflection", "tip_deflection", "twist_rotation", "E_eff", "nu_eff", "frequency_hz")


def check_resolution(counts, group_radius: float, spacing: float) -> None:
    """ValueError when a bar is too coarse to calibrate: fewer than :data:`MIN_ACROSS`
    particles across, or a group stencil wider than the section."""
    c = [int(v) for v in counts]
    thin = min(c[1], c[2])
    if thin < MIN_ACROSS:
        raise ValueError(
            f"resolution: only {thin} particle(s) across the section (counts {tuple(c)}); "
            f"the calibration needs at least {MIN_ACROSS} — use a smaller spacing"
        )
    reach = int(math.floor(group_radius / spacing + 1e-9))
    if 2 * reach + 1 > thin + 1:
        raise ValueError(
            f"resolution: groups of radius {group_radius / spacing:.2f} h span {2 * reach + 1} "
            f"layers, wider than the {thin}-particle section; use a smaller spacing or radius"
        )
    if c[0] < 2 * thin:
        raise ValueError(
            f"resolution: the bar needs at least twice as many particles along x as across, "
            f"got counts {tuple(c)}"
        )


@dataclass(frozen=True)
class Specimen:
    """A lattice bar along +x: ``counts`` particles, spacing ``spacing`` (m), groups of
    radius ``group_radius`` (m, default 1.75 h: 27 members)."""

    counts: tuple
    spacing: float
    group_radius: float | None = None

    def __post_init__(self):
        c = tuple(int(v) for v in self.counts)
        if len(c) != 3 or min(c) < 1:
            raise ValueError(f"counts: expected three positive integers, got {self.counts!r}")
        h = float(self.spacing)
        if not (math.isfinite(h) and h > 0):
            raise ValueError(f"spacing: must be a positive length in m, got {self.spacing!r}")
        r = 1.75 * h if self.group_radius is None else float(self.group_radius)
        if not (math.isfinite(r) and r >= h * (1 - 1e-9)):
            raise ValueError(
                f"group_radius: must be at least the spacing ({h:g} m) to link neighbours, "
                f"got {self.group_radius!r}"
            )
        object.__setattr__(self, "counts", c)
        object.__setattr__(self, "spacing", h)
        # Radius exactly h links the six neighbours only if a hair above h (rounding).
        object.__setattr__(self, "group_radius", max(r, h * (1 + 1e-6)))
        check_resolution(c, self.group_radius, h)

    # --- geometry -----------------------------------------------------------------------
    @property
    def members(self) -> int:
        """Members of an interior group."""
        return stencil_size(self.group_radius, self.spacing)

    @property
    def across(self) -> int:
        """Particles across the thinner side of the section."""
        return min(self.counts[1], self.counts[2])

    @property
    def size(self) -> np.ndarray:
        """Extent of the cell union (m)."""
        return np.asarray(self.counts, float) * self.spacing

    def positions(self) -> np.ndarray:
        """(N, 3) rest positions (cell centres; lower corner of the solid at the origin), in the
        order of :meth:`opsim.Body.box`."""
        h = self.spacing
        ax = [np.arange(c) * h + 0.5 * h for c in self.counts]
        return np.stack(np.meshgrid(*ax, indexing="ij"), axis=-1).reshape(-1, 3)

    def layer(self, i: int) -> np.ndarray:
        """Mask of the particles of layer i along x (negative counts from the tip)."""
        x = self.positions()[:, 0]
        i = i % self.counts[0]
        return np.abs(x - (i + 0.5) * self.spacing) < 0.25 * self.spacing

    def fem_domain(self, kind: str = "cantilever", resolution: int | None = None):
        """The continuum solid as a :class:`opsim.fem.BoxDomain` (P2 tetrahedra; by default one
        element per lattice cell across, but at least 4 across the section)."""
        from ..fem import BoxDomain

        h = self.spacing
        nx, ny, nz = self.counts
        res = max(4, min(ny, nz)) if resolution is None else int(resolution)
        if kind == "cantilever":
            return BoxDomain(
                (nx - 0.5) * h, ny * h, nz * h, resolution=res, origin=(0.5 * h, 0.0, 0.0)
            )
        if kind == "stretch":
            return BoxDomain(
                (nx - 1.0) * h, ny * h, nz * h, resolution=res, origin=(0.5 * h, 0.0, 0.0)
            )
        raise ValueError(f"kind: expected 'cantilever' or 'stretch', got {kind!r}")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["counts"] = list(self.counts)
        return d


# ------------------------------------------------------------------ estimators
def lateral_strains(x, u, window=(0.25, 0.75)):
    """(ε_x, ε_y, ε_z): least-squares slopes of u_x(x), u_y(y), u_z(z) over the points whose
    x lies in the middle ``window`` fraction of the x extent."""
    x = np.asarray(x, float)
    u = np.asarray(u, float)
    lo, hi = x[:, 0].min(), x[:, 0].max()
    L = hi - lo
    sel = (x[:, 0] >= lo + window[0] * L - 1e-12) & (x[:, 0] <= lo + window[1] * L + 1e-12)
    if sel.sum() < 4:
        raise ValueError("stretch: fewer than 4 points in the measuring window")
    out = []
    for a in range(3):
        xa = x[sel, a]
        if np.ptp(xa) == 0:
            raise ValueError(f"stretch: the points have no extent along axis {a}")
        out.append(float(np.polyfit(xa, u[sel, a], 1)[0]))
    return tuple(out)


def effective_poisson(x, u, window=(0.25, 0.75)) -> float:
    """−(ε_y + ε_z)/(2 ε_x) from :func:`lateral_strains` (exact for an affine stretch)."""
    ex, ey, ez = lateral_strains(x, u, window)
    if ex == 0:
        raise ValueError("stretch: zero axial strain")
    return -(ey + ez) / (2 * ex)


def tip_rotation(x, u) -> float:
    """Least-squares rotation (rad) about the x axis through the points' centroid."""
    x = np.asarray(x, float)
    u = np.asarray(u, float)
    c = x.mean(axis=0)
    y, z = x[:, 1] - c[1], x[:, 2] - c[2]
    uy, uz = u[:, 1] - u[:, 1].mean(), u[:, 2] - u[:, 2].mean()
    return float(np.sum(y * uz - z * uy) / np.sum(y * y + z * z))
