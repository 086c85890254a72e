"""Input checks shared by the Python layer: every problem is a ValueError naming the argument."""

from __future__ import annotations

import numpy as np


def points(a, name: str, n: int | None = None, *, cols: int = 3) -> np.ndarray:
    """A finite float64 array of shape (n, cols), C-contiguous."""
    try:
        arr = np.ascontiguousarray(a, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: cannot be read as a float array ({exc})") from None
    if arr.ndim != 2 or arr.shape[1] != cols or (n is not None and arr.shape[0] != n):
        want = f"({n if n is not None else 'n'}, {cols})"
        raise ValueError(f"{name}: expected shape {want}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        bad = int(np.argwhere(~np.isfinite(arr))[0][0])
        raise ValueError(f"{name}: row {bad} contains NaN or inf")
    return arr


def vector(a, name: str, n: int, *, allow_scalar: bool = True) -> np.ndarray:
    """A finite float64 array of shape (n,), broadcasting a scalar when allowed."""
    arr = np.asarray(a, dtype=np.float64)
    if arr.ndim == 0 and allow_scalar:
        arr = np.full(n, float(arr))
    if arr.shape != (n,):
        raise ValueError(f"{name}: expected {n} values, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: contains NaN or inf")
    return np.ascontiguousarray(arr)


def finite(v, name: str) -> float:
    """A finite float."""
    try:
        x = float(v)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: must be a real number, got {v!r}") from None
    if not np.isfinite(x):
        raise ValueError(f"{name}: must be finite, got {v!r}")
    return x


def positive(v, name: str) -> float:
    """A finite float > 0."""
    try:
        x = float(v)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected a number, got {v!r}") from None
    if not (np.isfinite(x) and x > 0):
        raise ValueError(f"{name}: must be finite and > 0, got {v!r}")
    return x


def in_range(v, name: str, lo: float, hi: float) -> float:
    """A finite float in [lo, hi]."""
    x = float(v)
    if not (np.isfinite(x) and lo <= x <= hi):
        raise ValueError(f"{name}: must lie in [{lo}, {hi}], got {v!r}")
    return x
