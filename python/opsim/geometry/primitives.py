"""Procedural solids, so that scenes work without files: box, sphere, capsule, torus, and three
characterful shapes built in code (a bunny-like blob, a rubber duck and a jelly bear).

All primitives are closed, outward-wound :class:`trimesh.Trimesh` surfaces in metres, z up,
centred on the origin in x and y with their lowest point at z = −height/2 (the bounding box is
centred on the origin). The character shapes are smooth unions of ellipsoids and capsules (a
signed-distance function), meshed by marching cubes (scikit-image) and lightly smoothed.
"""

from __future__ import annotations

import numpy as np
import trimesh

__all__ = [
    "PRIMITIVES",
    "bear",
    "box",
    "bunny",
    "capsule",
    "duck",
    "make_primitive",
    "sphere",
    "torus",
]


# --- plain shapes ---------------------------------------------------------------------------
def box(size=(1.0, 1.0, 1.0), *, max_edge: float | None = None) -> trimesh.Trimesh:
    """Box of ``size`` (x, y, z) centred on the origin; faces subdivided so that no edge is
    longer than ``max_edge`` (default: 1/32 of the longest side) — a skinned box needs
    vertices along its length to bend."""
    size = _lengths(size, "size")
    h = float(max_edge) if max_edge else float(max(size)) / 32
    n = np.maximum(1, np.ceil(size / h)).astype(int)
    verts, faces = [], []
    # each face of the box as a grid: (axis normal, sign)
    for axis in range(3):
        u, v = [a for a in range(3) if a != axis]
        for sign in (-1.0, 1.0):
            gu = np.linspace(-0.5, 0.5, n[u] + 1) * size[u]
            gv = np.linspace(-0.5, 0.5, n[v] + 1) * size[v]
            U, V = np.meshgrid(gu, gv, indexing="ij")
            p = np.zeros(U.shape + (3,))
            p[..., u], p[..., v], p[..., axis] = U, V, 0.5 * sign * size[axis]
            base = sum(len(x) for x in verts)
            verts.append(p.reshape(-1, 3))
            idx = np.arange(U.size).reshape(U.shape) + base
            a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
            q = np.stack([a, b, c, d], axis=-1).reshape(-1, 4)
            # (u, v, axis) right-handed when (u, v) = cyclic successors of axis
            right = (u, v) in ((1, 2), (2, 0), (0, 1))
            if (sign > 0) != right:
                q = q[:, ::-1]
            faces.append(np.concatenate([q[:, [0, 1, 2]], q[:, [0, 2, 3]]]))
    m = trimesh.Trimesh(np.concatenate(verts), np.concatenate(faces), process=True)
    m.merge_vertices()
    return m


def sphere(radius: float = 0.5, *, subdivisions: int = 3) -> trimesh.Trimesh:
    """Icosphere of ``radius``."""
    return trimesh.creation.icosphere(subdivisions=int(subdivisions), radius=_pos(radius, "radius"))


def capsule(radius: float = 0.25, length: float = 1.0, *, sections: int = 32) -> trimesh.Trimesh:
    """Capsule along z: a cylinder of ``length`` (between the cap centres) with hemispherical
    caps of ``radius``; total height length + 2 radius."""
    r, ln = _pos(radius, "radius"), _pos(length, "length")
    return trimesh.creation.capsule(height=ln, radius=r, count=[sections, sections])


def torus(
    major_radius: float = 0.4, minor_radius: float = 0.15, *, sections: int = 48
) -> trimesh.Trimesh:
    """Torus around z (a ring lying flat)."""
    R, r = _pos(major_radius, "major_radius"), _pos(minor_radius, "minor_radius")
    if r >= R:
        raise ValueError(f"minor_radius: must be < major_radius ({R:g}), got {r:g}")
    return trimesh.creation.torus(
        R, r, major_sections=sections, minor_sections=max(12, sections // 2)
    )


# --- characterful shapes: smooth unions of simple distance functions ---------------------------
def _ellipsoid(c, r):
    c, r = np.asarray(c, float), np.asarray(r, float)

    def f(p):
        q = (p - c) / r
        k0 = np.linalg.norm(q, axis=-1)
        k1 = np.linalg.norm(q / r, axis=-1)
        return k0 * (k0 - 1.0) / np.maximum(k1, 1e-12)

    return f


def _capsule(a, b, r):
    a, b = np.asarray(a, float), np.asarray(b, float)
    ab = b - a

    def f(p):
        t = np.clip(((p - a) @ ab) / (ab @ ab), 0.0, 1.0)
        return np.linalg.norm(p - (a + t[..., None] * ab), axis=-1) - r

    return f


def _smooth_union(fs, k):
    def f(p):
        d = fs[0](p)
        for g in fs[1:]:
            e = g(p)
            h = np.clip(0.5 + 0.5 * (e - d) / k, 0.0, 1.0)
            d = e * (1 - h) + d * h - k * h * (1 - h)
        return d

    return f


def _subtract(f, g, k):
    """Smooth subtraction of g from f."""

    def s(p):
        d1, d2 = f(p), -g(p)
        h = np.clip(0.5 - 0.5 * (d1 - d2) / k, 0.0, 1.0)
        return d1 * (1 - h) + d2 * h + k * h * (1 - h)

    return s


def _mesh_sdf(f, lo, hi, resolution: int, height: float, smooth: int = 6) -> trimesh.Trimesh:
    from skimage.measure import marching_cubes

    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    step = float(np.max(hi - lo)) / resolution
    n = np.ceil((hi - lo) / step).astype(int) + 3
    lo = lo - step
    axes = [lo[i] + step * np.arange(n[i]) for i in range(3)]
    P = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
    d = f(P.reshape(-1, 3)).reshape(P.shape[:3])
    v, faces, _, _ = marching_cubes(d, level=0.0, spacing=(step, step, step))
    m = trimesh.Trimesh(v + lo, faces, process=True)
    m.merge_vertices()
    if m.volume < 0:
        m.invert()
    if smooth:
        trimesh.smoothing.filter_taubin(m, iterations=smooth)
    # keep the largest piece (marching cubes can leave specks where parts barely touch)
    parts = m.split(only_watertight=True)
    if len(parts) > 1:
        m = max(parts, key=lambda p: p.volume)
    return _normalise(m, height)


def _normalise(m: trimesh.Trimesh, height: float) -> trimesh.Trimesh:
    """Scale to ``height`` along z and centre the bounding box on the origin."""
    lo, hi = m.bounds
    m.apply_translation(-(lo + hi) / 2)
    m.apply_scale(height / (hi[2] - lo[2]))
    return m


def bear(height: float = 0.5, *, resolution: int = 44) -> trimesh.Trimesh:
    """A jelly ("gummy") bear sitting upright: round belly, head with ears and a muzzle, stubby
    arms and legs. ``height`` is the total height in m."""
    _pos(height, "height")
    parts = [
        _ellipsoid([0, 0.04, -0.02], [0.36, 0.32, 0.42]),  # body, sitting on its bottom
        _ellipsoid([0, 0.0, 0.54], [0.26, 0.24, 0.24]),  # head
        _ellipsoid([0, -0.21, 0.48], [0.12, 0.09, 0.09]),  # muzzle
        _ellipsoid([0.18, 0.02, 0.75], [0.09, 0.06, 0.09]),  # ears
        _ellipsoid([-0.18, 0.02, 0.75], [0.09, 0.06, 0.09]),
        _capsule([0.27, -0.06, 0.2], [0.4, -0.16, -0.02], 0.1),  # arms
        _capsule([-0.27, -0.06, 0.2], [-0.4, -0.16, -0.02], 0.1),
        _ellipsoid([0.19, -0.2, -0.34], [0.14, 0.2, 0.12]),  # legs, stretched forward
        _ellipsoid([-0.19, -0.2, -0.34], [0.14, 0.2, 0.12]),
    ]
    f = _smooth_union(parts, 0.1)

    def below(p):  # a flat seat: without it the round bottom rocks and the bear rolls over
        return p[..., 2] + 0.36

    f = _subtract(f, below, 0.04)
    return _mesh_sdf(f, [-0.6, -0.45, -0.55], [0.6, 0.4, 1.0], resolution, height)


def bunny(height: float = 0.5, *, resolution: int = 44) -> trimesh.Trimesh:
    """A bunny-like blob: crouching body, round head, two long ears, a tail puff and big feet.
    ``height`` is the total height (ear tips included) in m."""
    _pos(height, "height")
    parts = [
        _ellipsoid([0, 0.05, 0.0], [0.30, 0.42, 0.30]),  # body
        _ellipsoid([0, -0.34, 0.26], [0.22, 0.22, 0.21]),  # head
        _ellipsoid([0.1, -0.33, 0.6], [0.075, 0.05, 0.2]),  # ears
        _ellipsoid([-0.1, -0.33, 0.6], [0.075, 0.05, 0.2]),
        _ellipsoid([0, 0.47, 0.06], [0.11, 0.10, 0.11]),  # tail
        _ellipsoid([0.17, -0.12, -0.25], [0.10, 0.22, 0.07]),  # feet
        _ellipsoid([-0.17, -0.12, -0.25], [0.10, 0.22, 0.07]),
    ]
    f = _smooth_union(parts, 0.05)
    return _mesh_sdf(f, [-0.45, -0.65, -0.4], [0.45, 0.65, 0.95], resolution, height)


def duck(height: float = 0.4, *, resolution: int = 44) -> trimesh.Trimesh:
    """A rubber duck: a plump body with a raised tail, a round head and a flat beak.
    ``height`` is the total height in m."""
    _pos(height, "height")
    body = _smooth_union(
        [
            _ellipsoid([0, 0, 0], [0.30, 0.42, 0.24]),
            _ellipsoid([0, 0.34, 0.10], [0.13, 0.16, 0.12]),  # tail
        ],
        0.08,
    )
    parts = [
        body,
        _ellipsoid([0, -0.2, 0.34], [0.19, 0.19, 0.18]),  # head
        _ellipsoid([0, -0.42, 0.30], [0.10, 0.12, 0.04]),  # beak
    ]
    f = _smooth_union(parts, 0.06)

    # a flat bottom so it floats upright
    def below(p):  # the half-space z < -0.18 (negative inside)
        return p[..., 2] + 0.18

    f = _subtract(f, below, 0.03)
    return _mesh_sdf(f, [-0.4, -0.6, -0.3], [0.4, 0.55, 0.6], resolution, height)


def _pos(v, name):
    x = float(v)
    if not (np.isfinite(x) and x > 0):
        raise ValueError(f"{name}: must be finite and > 0, got {v!r}")
    return x


def _lengths(v, name):
    a = np.asarray(v, float).reshape(-1)
    if a.size == 1:
        a = np.repeat(a, 3)
    if a.shape != (3,) or not np.all(np.isfinite(a)) or np.any(a <= 0):
        raise ValueError(f"{name}: expected three positive lengths, got {np.asarray(v).tolist()}")
    return a


#: name -> (function, {parameter: default}) of every primitive a scene can name.
PRIMITIVES = {
    "box": (box, {"size": [1.0, 1.0, 1.0]}),
    "sphere": (sphere, {"radius": 0.5}),
    "capsule": (capsule, {"radius": 0.25, "length": 1.0}),
    "torus": (torus, {"major_radius": 0.4, "minor_radius": 0.15}),
    "bear": (bear, {"height": 0.5}),
    "bunny": (bunny, {"height": 0.5}),
    "duck": (duck, {"height": 0.4}),
}


def make_primitive(kind: str, **params) -> trimesh.Trimesh:
    """Build primitive ``kind`` (a key of :data:`PRIMITIVES`) with its parameters."""
    if kind not in PRIMITIVES:
        raise ValueError(f"primitive: unknown kind {kind!r}; expected one of {sorted(PRIMITIVES)}")
    fn, defaults = PRIMITIVES[kind]
    unknown = set(params) - set(defaults)
    if unknown:
        raise ValueError(
            f"primitive {kind!r}: unknown parameter {sorted(unknown)[0]!r}; "
            f"expected {sorted(defaults)}"
        )
    return fn(**{**defaults, **params})
