"""Linear blend skinning of a visual mesh over oriented particles ([OP11] §3).

Each vertex follows its k ≤ 4 nearest particles (at rest) through their frames:

    v = Σ_j w_j (x_j + R_j R̄_jᵀ (v̄ − x̄_j))

so the mesh stays smooth with few particles, reproduces the input at rest and follows rigid
motions exactly. Weights are computed once here, in :meth:`Skin.bind`; the deformation runs
in the Rust core (``opsim._opsim.Skin``, parallel, bit-identical for any thread count).

Weights: with d_0 ≤ … ≤ d_k the distances to the k + 1 nearest particles, particle j < k gets
w_j ∝ (1 − (d_j / d_k)²)². The weight of the k-th nearest vanishes as it ties with the next
one, so weights change continuously where the set of nearest particles changes over the
surface (no seams).

>>> import numpy as np, opsim
>>> from opsim.geometry import primitives
>>> body = opsim.Body.from_mesh(primitives.sphere(0.2, subdivisions=2), spacing=0.1)
>>> world = opsim.World(); h = world.add_body(body)
>>> skin = Skin.bind(body.mesh, world, handle=h)
>>> bool(np.allclose(skin.deform(world), body.mesh.vertices, atol=1e-12))
True
"""

from __future__ import annotations

import numpy as np

from . import _opsim
from ._validate import points

__all__ = ["Skin", "skin_weights"]


def skin_weights(vertices, rest_positions, k: int = 4):
    """(indices (V, 4), weights (V, 4)) of each vertex over its ``k`` ≤ 4 nearest particles."""
    from scipy.spatial import cKDTree

    if int(k) != k or not 1 <= k <= 4:
        raise ValueError(f"k: must be an integer in 1..4, got {k!r}")
    k = int(k)
    x = np.asarray(rest_positions, float)
    v = np.asarray(vertices, float)
    n = len(x)
    kk = min(k + 1, n)
    d, idx = cKDTree(x).query(v, k=kk)
    d = np.asarray(d).reshape(len(v), kk)
    idx = np.asarray(idx).reshape(len(v), kk)
    kin = min(k, n)
    if kk > kin:
        ref = d[:, kin : kin + 1]
        with np.errstate(invalid="ignore", divide="ignore"):
            w = np.clip(1.0 - (d[:, :kin] / ref) ** 2, 0.0, None) ** 2
        w = np.where(ref > 0, w, 0.0)
    else:  # fewer particles than k + 1: plain inverse-distance weights
        w = 1.0 / (d[:, :kin] + 1e-12) ** 2
    s = w.sum(1)
    dead = s <= 0  # all k tie with the next: share equally among the tied
    w[dead] = 1.0
    w /= w.sum(1, keepdims=True)
    ind = np.zeros((len(v), 4), np.int64)
    wt = np.zeros((len(v), 4))
    ind[:, :kin] = idx[:, :kin]
    ind[:, kin:] = idx[:, :1]
    wt[:, :kin] = w
    return ind, wt


class Skin:
    """A mesh bound to particles.

    Parameters
    ----------
    vertices : (V, 3) rest positions of the mesh vertices (m).
    faces : (T, 3) triangles (kept for export and drawing), or None.
    rest_positions, rest_orientations : (N, 3) and (N, 4) (x, y, z, w) of the particles.
    k : influences per vertex (1..4).
    start : index of the body's first particle in the world's arrays (used by
        ``deform(world)``).
    """

    def __init__(
        self, vertices, faces, rest_positions, rest_orientations, *, k: int = 4, start: int = 0
    ):
        self.rest_vertices = points(vertices, "vertices")
        x = points(rest_positions, "rest_positions")
        q = points(rest_orientations, "rest_orientations", len(x), cols=4)
        self.faces = None if faces is None else np.asarray(faces, np.int64).reshape(-1, 3)
        if (
            self.faces is not None
            and self.faces.size
            and (self.faces.min() < 0 or self.faces.max() >= len(self.rest_vertices))
        ):
            raise ValueError(f"faces: indices must lie in 0..{len(self.rest_vertices) - 1}")
        ind, w = skin_weights(self.rest_vertices, x, k)
        self._skin = _opsim.Skin(self.rest_vertices, x, q, ind, w)
        self.k = int(k)
        self.start = int(start)
        self.count = len(x)

    @classmethod
    def bind(cls, mesh, target, *, handle=None, faces=None, k: int = 4) -> Skin:
        """Bind a mesh (a Trimesh, or (V, 3) vertices with ``faces``) to particles at rest.

        ``target`` is an :class:`opsim.World` (with the body's ``handle``, or all of its
        particles), a :class:`opsim.BodyHandle` (with its world's rest data taken from the
        body), or an :class:`opsim.Body`.
        """
        from .body import Body
        from .world import BodyHandle, World

        if hasattr(mesh, "vertices") and hasattr(mesh, "faces"):
            verts, faces = np.asarray(mesh.vertices, float), np.asarray(mesh.faces)
        else:
            verts = np.asarray(mesh, float)
        start = 0
        if isinstance(target, World):
            sl = handle.slice if handle is not None else slice(0, target.num_particles)
            x, q = target.rest_positions[sl], target.rest_orientations[sl]
            start = sl.start
        elif isinstance(target, BodyHandle):
            b = target.body
            x = b.positions
            q = b.orientations if b.orientations is not None else np.tile([0.0, 0, 0, 1], (b.n, 1))
            start = target.start
        elif isinstance(target, Body):
            x = target.positions
            q = (
                target.orientations
                if target.orientations is not None
                else np.tile([0.0, 0, 0, 1], (target.n, 1))
            )
        else:
            raise ValueError(
                f"target: expected an opsim.World, BodyHandle or Body, got {type(target).__name__}"
            )
        return cls(verts, faces, x, q, k=k, start=start)

    @property
    def indices(self) -> np.ndarray:
        """(V, 4) particle indices (relative to the body)."""
        return self._skin.indices

    @property
    def weights(self) -> np.ndarray:
        """(V, 4) weights (rows sum to 1)."""
        return self._skin.weights

    @property
    def num_vertices(self) -> int:
        return self._skin.num_vertices

    def deform(self, positions, orientations=None) -> np.ndarray:
        """(V, 3) deformed vertices, from an :class:`opsim.World` (the bound body's slice of
        its state) or from the body's (N, 3) positions and (N, 4) orientations."""
        from .world import World

        if isinstance(positions, World):
            w = positions
            sl = slice(self.start, self.start + self.count)
            positions, orientations = w.positions[sl], w.orientations[sl]
        if orientations is None:
            raise ValueError("orientations: required with positions")
        return self._skin.deform(
            points(positions, "positions", self.count),
            points(orientations, "orientations", self.count, cols=4),
        )
