"""Dump a calibrated body — what ``opsim.Material`` hands the engine — for the Rust example
``crates/opsim-core/examples/global_step.rs`` (``GS_BODY=FILE`` and ``compare FILE...``), so
that the physical step of the Python API's own bodies is timed and profiled without Python.

The body is built by the Python API exactly as a user would (``Material.body_box``, or
``Body.from_points`` + ``Material.attach`` for an irregular body), and the engine calls
``add_body`` and ``set_affine_terms`` are recorded on their way to the extension. Format (text):
a line ``particles edges terms stiffnesses``; per particle ``x y z mass pinned``; the
stiffness line; per edge ``i j``; per term ``group kind m00 … m22``; the number of fit
weights, then one ``bx by bz`` per line.

    python benchmarks/dump_material_body.py box 20 20 20 /tmp/cal20.txt
    python benchmarks/dump_material_body.py sphere 0.07 /tmp/sphere.txt   # jittered, shuffled
"""

from __future__ import annotations

import sys

import numpy as np

import opsim

H = 0.01


class _Recorder:
    """Forwards every call to the extension's world, keeping two of them."""

    def __init__(self, inner, rec):
        self._inner, self._rec = inner, rec

    def __getattr__(self, name):
        return getattr(self._inner, name)

    def add_body(self, *a, **kw):
        self._rec["body"] = (a, kw)
        return self._inner.add_body(*a, **kw)

    def set_affine_terms(self, *a):
        self._rec["affine"] = a
        return self._inner.set_affine_terms(*a)


def body(kind: str, args: list[str]):
    mat = opsim.Material(1e6, 0.45, 1000.0)
    if kind == "box":
        n = tuple(int(v) for v in args)
        return mat.body_box(counts=n, spacing=H).pin(lambda p: p[:, 0] < H)
    if kind == "sphere":
        r = float(args[0])
        g = np.arange(-r, r + 1e-9, H)
        pts = np.array(np.meshgrid(g, g, g, indexing="ij")).reshape(3, -1).T
        pts = pts[np.linalg.norm(pts, axis=1) <= r + 1e-9]
        rng = np.random.default_rng(5)
        pts = pts + rng.uniform(-0.15 * H, 0.15 * H, pts.shape)
        pts = pts[rng.permutation(len(pts))]
        b = opsim.Body.from_points(
            pts, density=1000.0, spacing=H, oriented=False, group_radius=1.5 * H
        )
        mat.attach(b, group_radius=1.5 * H)
        return b.pin(lambda p: p[:, 0] < p[:, 0].min() + 1.5 * H)
    raise ValueError(f"kind: expected 'box' or 'sphere', got {kind!r}")


def main(argv):
    kind, args, out = argv[0], argv[1:-1], argv[-1]
    w = opsim.World(integrator="physical", dt=1 / 60, iterations=10, damping=0.0)
    rec: dict = {}
    w._w = _Recorder(w._w, rec)
    w.add_body(body(kind, args))
    a, kw = rec["body"]
    pos, masses, pinned = np.asarray(a[0]), np.asarray(a[1]), a[2]
    edges = a[9]
    if edges is None:
        raise ValueError("only implicit groups (edges) are written")
    k = np.atleast_1d(kw["stiffness"])
    groups, kinds, metrics, b = rec["affine"]
    metrics, b = np.asarray(metrics).reshape(-1, 9), np.asarray(b).reshape(-1, 3)
    with open(out, "w") as f:
        f.write(f"{len(pos)} {len(edges)} {len(groups)} {len(k)}\n")
        for p, m, pn in zip(pos, masses, pinned):
            f.write(f"{float(p[0])!r} {float(p[1])!r} {float(p[2])!r} {float(m)!r} {int(pn)}\n")
        f.write(" ".join(repr(float(v)) for v in k) + "\n")
        for e in np.asarray(edges):
            f.write(f"{int(e[0])} {int(e[1])}\n")
        for g, kd, m in zip(groups, kinds, metrics):
            f.write(f"{int(g)} {kd} " + " ".join(repr(float(v)) for v in m) + "\n")
        f.write(f"{len(b)}\n")
        for v in b:
            f.write(f"{float(v[0])!r} {float(v[1])!r} {float(v[2])!r}\n")
    print(f"{out}: {len(pos)} particles, {len(groups)} affine terms, {int(sum(pinned))} pinned")


if __name__ == "__main__":
    main(sys.argv[1:])
