"""The two pure functions of the public contract: ``polar_rotation`` and ``shape_match``.

Both follow ``docs/theory.md`` §2–§3 exactly and run the same Rust kernels as the engine.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import _opsim
from ._validate import points, real_array, vector

_MODES = ("rigid", "linear", "quadratic")


def polar_rotation(A) -> np.ndarray:
    """Rotation factor R of A = R S, a proper rotation (det +1).

    Parameters
    ----------
    A : array_like, shape (3, 3) or (n, 3, 3)
        Matrices. For inverted (det < 0), flat or rank-deficient matrices R is the rotation
        maximising tr(Rᵀ A) (the SVD answer U diag(1, 1, det UVᵀ) Vᵀ).

    Returns
    -------
    ndarray, same shape as ``A``.
    """
    arr = real_array(A, "A")
    if arr.shape == (3, 3):
        return _opsim.polar_rotation_batch(np.ascontiguousarray(arr[None]))[0]
    if arr.ndim == 3 and arr.shape[1:] == (3, 3):
        return _opsim.polar_rotation_batch(np.ascontiguousarray(arr))
    raise ValueError(f"A: expected shape (3, 3) or (n, 3, 3), got {arr.shape}")


@dataclass(frozen=True)
class ShapeMatch:
    """Result of :func:`shape_match`."""

    goals: np.ndarray
    """(n, 3) goal positions g_i."""
    rotation: np.ndarray
    """(3, 3) group rotation R."""
    center: np.ndarray
    """(3,) current centre of mass c."""
    moment: np.ndarray
    """(3, 3) moment matrix A_pq (with the ellipsoid terms A_i = (1/5) m_i R_i D_i R̄_iᵀ)."""


def shape_match(
    rest,
    current,
    masses,
    *,
    rest_orientations=None,
    orientations=None,
    radii=None,
    mode: str = "rigid",
    beta: float = 0.0,
) -> ShapeMatch:
    """Shape matching of one group ([SM05], with the oriented terms of [OP11]).

    Parameters
    ----------
    rest, current : array_like (n, 3)
        Rest and current positions.
    masses : array_like (n,)
        Particle masses (>= 0, not all zero).
    rest_orientations, orientations : array_like (n, 4), optional
        Unit quaternions (x, y, z, w). ``orientations`` defaults to ``rest_orientations``, which
        defaults to the identity.
    radii : array_like (n, 3), optional
        Ellipsoid radii (a, b, c); required when orientations are given.
    mode : {"rigid", "linear", "quadratic"}
    beta : float in [0, 1]
        Blend of the linear/quadratic fit with the rotation.
    """
    rest = points(rest, "rest")
    n = rest.shape[0]
    if n == 0:
        raise ValueError("rest: empty group (need at least one particle)")
    current = points(current, "current", n)
    masses = vector(masses, "masses", n, allow_scalar=False)
    if mode not in _MODES:
        raise ValueError(f"mode: unknown mode {mode!r}; expected one of {_MODES}")
    ro = (
        None
        if rest_orientations is None
        else points(rest_orientations, "rest_orientations", n, cols=4)
    )
    o = None if orientations is None else points(orientations, "orientations", n, cols=4)
    r = None if radii is None else points(radii, "radii", n)
    d = _opsim.shape_match(rest, current, masses, ro, o, r, mode, float(beta))
    return ShapeMatch(d["goals"], d["rotation"], d["center"], d["moment"])
