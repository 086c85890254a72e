"""Colliders: static or scripted geometry the particles collide with (engine:
``opsim_core::contact::colliders``, queries by parry3d-f64).

:meth:`opsim.World.add_collider` takes a ``trimesh.Trimesh`` (any mesh, open ones included) or
a primitive description::

    {"kind": "box", "size": (sx, sy, sz)}                 # full sizes, about the origin
    {"kind": "sphere", "radius": r}
    {"kind": "capsule", "radius": r, "length": l}         # axis z, l between the cap centres
    {"kind": "plane"}                                     # infinite: the half-space z <= 0
    {"kind": "plane", "size": (sx, sy)}                   # finite, two-sided, in z = 0

placed by ``position`` and ``rotation``, scaled by ``scale``, moving by ``velocity`` /
``angular_velocity`` or ``keyframes``. A watertight, consistently wound mesh is solid (particles
inside are pushed out); any other mesh is a two-sided surface that particles stay on their side
of. Everything here checks its input and raises ValueError naming the argument.
"""

from __future__ import annotations

import numpy as np

from ._validate import finite, nonnegative, points, positive, real_array, vector

#: Primitive kinds and the keys each takes (with defaults, None: required).
PRIMITIVE_KEYS = {
    "box": {"size": None},
    "sphere": {"radius": None},
    "capsule": {"radius": None, "length": None},
    "plane": {"size": ()},
}


def quaternion(rotation, name: str = "rotation") -> tuple:
    """(x, y, z, w) of a rotation given as None (identity), a quaternion (x, y, z, w), a
    rotation matrix (3, 3) or a ``scipy.spatial.transform.Rotation``."""
    if rotation is None:
        return (0.0, 0.0, 0.0, 1.0)
    if hasattr(rotation, "as_quat") and callable(rotation.as_quat):
        q = np.asarray(rotation.as_quat(), float)
        if q.shape != (4,):
            raise ValueError(f"{name}: expected a single rotation, got {q.shape[0]}")
        return tuple(float(v) for v in q)
    a = real_array(rotation, name)
    if a.shape == (4,):
        if not np.all(np.isfinite(a)) or not np.any(a):
            raise ValueError(f"{name}: expected a finite non-zero quaternion (x, y, z, w)")
        a = a / np.linalg.norm(a)
        return tuple(float(v) for v in a)
    if a.shape == (3, 3):
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{name}: contains NaN or inf")
        if not np.allclose(a @ a.T, np.eye(3), atol=1e-6) or np.linalg.det(a) < 0:
            raise ValueError(f"{name}: a (3, 3) rotation must be orthonormal with det +1")
        from scipy.spatial.transform import Rotation

        return tuple(float(v) for v in Rotation.from_matrix(a).as_quat())
    raise ValueError(
        f"{name}: expected a quaternion (x, y, z, w), a (3, 3) matrix or a scipy Rotation, "
        f"got shape {a.shape}"
    )


def _scale(scale, name="scale") -> np.ndarray:
    s = real_array(scale, name)
    if s.ndim == 0:
        s = np.full(3, float(s))
    if s.shape != (3,) or not np.all(np.isfinite(s)) or np.any(s <= 0):
        raise ValueError(f"{name}: expected a positive number or 3 positive numbers, got {scale!r}")
    return s


def shape_args(shape, scale=1.0) -> dict:
    """Keyword arguments of the engine's ``add_collider`` for a mesh or a primitive:
    ``kind``, ``dims`` and, for meshes, ``vertices``, ``triangles``, ``solid``."""
    s = _scale(scale)
    if hasattr(shape, "vertices") and hasattr(shape, "faces"):
        v = points(np.asarray(shape.vertices, float) * s, "mesh.vertices")
        f = np.asarray(shape.faces)
        if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0 or not np.issubdtype(f.dtype, np.integer):
            raise ValueError(f"mesh.faces: expected (m, 3) integer triangles, got {f.shape}")
        solid = bool(getattr(shape, "is_watertight", False)) and bool(
            getattr(shape, "is_winding_consistent", False)
        )
        if solid:
            # Six times the signed volume: positive for outward-facing triangles.
            a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
            vol6 = float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum())
            if vol6 < 0:
                f = f[:, ::-1]
            solid = vol6 != 0
        return {
            "kind": "mesh",
            "dims": [],
            "vertices": np.ascontiguousarray(v),
            "triangles": np.ascontiguousarray(f, dtype=np.int64),
            "solid": solid,
        }
    if not isinstance(shape, dict):
        raise ValueError(
            "shape: expected a trimesh.Trimesh or a primitive dict such as "
            f"{{'kind': 'box', 'size': (1, 1, 1)}}, got {type(shape).__name__}"
        )
    kind = shape.get("kind")
    if kind not in PRIMITIVE_KEYS:
        raise ValueError(f"shape.kind: expected one of {tuple(PRIMITIVE_KEYS)}, got {kind!r}")
    allowed = PRIMITIVE_KEYS[kind]
    extra = set(shape) - {"kind", *allowed}
    if extra:
        raise ValueError(
            f"shape: unknown key {sorted(extra)[0]!r} for a {kind}; expected {sorted(allowed)}"
        )
    for k, d in allowed.items():
        if d is None and k not in shape:
            raise ValueError(f"shape.{k}: missing (a {kind} needs {', '.join(allowed)})")
    uniform = bool(np.allclose(s, s[0]))
    if kind == "box":
        size = vector(shape["size"], "shape.size", 3, allow_scalar=True)
        if np.any(size <= 0):
            raise ValueError(f"shape.size: must be > 0, got {shape['size']!r}")
        return {"kind": "box", "dims": list(0.5 * size * s)}
    if kind in ("sphere", "capsule"):
        if not uniform:
            raise ValueError(f"scale: a {kind} takes a uniform scale, got {scale!r}")
        r = positive(shape["radius"], "shape.radius") * s[0]
        if kind == "sphere":
            return {"kind": "sphere", "dims": [r]}
        length = nonnegative(shape["length"], "shape.length") * s[0]
        return {"kind": "capsule", "dims": [0.5 * length, r]}
    size = shape.get("size", ())
    if size is None or (np.ndim(size) == 1 and len(size) == 0):
        return {"kind": "plane", "dims": []}
    sz = vector(size, "shape.size", 2, allow_scalar=True)
    if np.any(sz <= 0):
        raise ValueError(f"shape.size: must be > 0, got {size!r}")
    return {"kind": "rect", "dims": list(0.5 * sz * s[:2])}


def motion_args(velocity=None, angular_velocity=None, keyframes=None) -> dict:
    """Keyword arguments of the engine's ``add_collider`` for the motion: fixed, constant
    ``velocity`` (m/s) and ``angular_velocity`` (rad/s, about the collider's origin), or
    ``keyframes``: a list of ``(time, position)`` or ``(time, position, rotation)`` (world
    times in s, strictly increasing)."""
    if keyframes is not None:
        if velocity is not None or angular_velocity is not None:
            raise ValueError("keyframes: give either keyframes or velocity/angular_velocity")
        try:
            frames = list(keyframes)
        except TypeError:
            raise ValueError("keyframes: expected a list of (time, position[, rotation])") from None
        if not frames:
            raise ValueError("keyframes: at least one keyframe is needed")
        times, pos, rot = [], [], []
        for i, k in enumerate(frames):
            if not isinstance(k, (tuple, list)) or len(k) not in (2, 3):
                raise ValueError(f"keyframes[{i}]: expected (time, position[, rotation])")
            times.append(finite(k[0], f"keyframes[{i}].time"))
            pos.append(vector(k[1], f"keyframes[{i}].position", 3, allow_scalar=False))
            rot.append(quaternion(k[2] if len(k) == 3 else None, f"keyframes[{i}].rotation"))
        if any(b <= a for a, b in zip(times, times[1:])):
            raise ValueError(f"keyframes: times must increase strictly, got {times}")
        return {
            "motion": "keyframes",
            "times": np.asarray(times, float),
            "key_positions": np.ascontiguousarray(pos, dtype=float),
            "key_rotations": np.ascontiguousarray(rot, dtype=float),
        }
    if velocity is None and angular_velocity is None:
        return {"motion": "fixed"}
    v = (0.0, 0.0, 0.0) if velocity is None else velocity
    w = (0.0, 0.0, 0.0) if angular_velocity is None else angular_velocity
    return {
        "motion": "velocity",
        "velocity": tuple(vector(v, "velocity", 3, allow_scalar=False)),
        "angular_velocity": tuple(vector(w, "angular_velocity", 3, allow_scalar=False)),
    }
