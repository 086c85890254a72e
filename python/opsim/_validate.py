"""Input checks shared by the Python layer: every problem is a ValueError naming the argument."""

from __future__ import annotations

import math
import operator

import numpy as np


def real_array(a, name: str) -> np.ndarray:
    """``a`` as a float64 array. Complex input is refused: the cast would drop the imaginary
    part without a word."""
    if np.iscomplexobj(a):
        raise ValueError(f"{name}: expected real numbers, got complex values")
    try:
        return np.asarray(a, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: cannot be read as a float array ({exc})") from None


def points(a, name: str, n: int | None = None, *, cols: int = 3) -> np.ndarray:
    """A finite float64 array of shape (n, cols), C-contiguous."""
    arr = np.ascontiguousarray(real_array(a, name))
    if arr.ndim != 2 or arr.shape[1] != cols or (n is not None and arr.shape[0] != n):
        want = f"({n if n is not None else 'n'}, {cols})"
        raise ValueError(f"{name}: expected shape {want}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        bad = int(np.argwhere(~np.isfinite(arr))[0][0])
        raise ValueError(f"{name}: row {bad} contains NaN or inf")
    return arr


def vector(a, name: str, n: int, *, allow_scalar: bool = True) -> np.ndarray:
    """A finite float64 array of shape (n,), broadcasting a scalar when allowed."""
    arr = real_array(a, name)
    if arr.ndim == 0 and allow_scalar:
        arr = np.full(n, float(arr))
    if arr.shape != (n,):
        raise ValueError(f"{name}: expected {n} values, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: contains NaN or inf")
    return np.ascontiguousarray(arr)


def finite(v, name: str) -> float:
    """A finite float."""
    if isinstance(v, (complex, np.complexfloating)):
        raise ValueError(f"{name}: must be a real number, got {v!r}")
    try:
        x = float(v)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: must be a real number, got {v!r}") from None
    if not np.isfinite(x):
        raise ValueError(f"{name}: must be finite, got {v!r}")
    return x


def positive(v, name: str) -> float:
    """A finite float > 0."""
    x = finite(v, name)
    if not x > 0:
        raise ValueError(f"{name}: must be finite and > 0, got {v!r}")
    return x


def nonnegative(v, name: str) -> float:
    """A finite float >= 0."""
    x = finite(v, name)
    if not x >= 0:
        raise ValueError(f"{name}: must be finite and >= 0, got {v!r}")
    return x


def in_range(v, name: str, lo: float, hi: float) -> float:
    """A finite float in [lo, hi]."""
    x = finite(v, name)
    if not lo <= x <= hi:
        raise ValueError(f"{name}: must lie in [{lo}, {hi}], got {v!r}")
    return x


def integer(v, name: str, lo: int = 0, hi: int | None = None) -> int:
    """An integer in [lo, hi]: Python or numpy integers, or floats with an integral value.
    Computed with Python ints, so nothing wraps or overflows before the bounds are checked."""
    if isinstance(v, (bool, np.bool_)):
        raise ValueError(f"{name}: expected an integer, got {v!r}")
    try:
        i = operator.index(v)
    except TypeError:
        try:
            x = float(v)
        except (TypeError, ValueError):
            raise ValueError(f"{name}: expected an integer, got {v!r}") from None
        if not (math.isfinite(x) and x == int(x)):
            raise ValueError(f"{name}: expected an integer, got {v!r}") from None
        i = int(x)
    if i < lo or (hi is not None and i > hi):
        bound = f">= {lo}" if hi is None else f"in {lo}..{hi}"
        raise ValueError(f"{name}: must be an integer {bound}, got {v!r}")
    return i


def choice(v, name: str, options) -> str:
    """One of the strings ``options``."""
    if not isinstance(v, str) or v not in options:
        raise ValueError(f"{name}: expected one of {tuple(options)}, got {v!r}")
    return v


def stiffness(k, name: str, count: int | None = None):
    """Spring stiffness k (1/s², finite, > 0): a float, or a 1-D float64 array of one value
    or ``count`` values (one per group)."""
    arr = real_array(k, name)
    if arr.ndim > 1 or arr.size == 0:
        raise ValueError(f"{name}: expected a scalar or one value per group, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)) or np.any(arr <= 0):
        raise ValueError(f"{name}: must be finite and > 0 (1/s²), got {k!r}")
    if arr.ndim == 1 and count is not None and arr.size not in (1, count):
        raise ValueError(
            f"{name}: expected a scalar or {count} values (one per group), got {arr.size}"
        )
    return float(arr) if arr.ndim == 0 else np.ascontiguousarray(arr)
