"""Held-out validation of Material on shapes that are not boxes, against converged FEM of each
mesh's own solid (issue 12).

For each shape — a faceted round cylinder cantilever (lattice and blue-noise sampling), an
L-shaped bracket hung from the top of its upright, a ring (torus) pinned at one side — and each
E ∈ {1e4, 1e6} Pa, ν ∈ {0.2, 0.45}, density 1000 kg/m³:

* OP side: ``opsim.Material(E, nu, density).attach(opsim.Body.from_mesh(mesh, spacing=h,
  sampling=..., oriented=False, group_radius=1.5 h))`` in ``opsim.World(integrator="physical",
  dt=1/60)``, the particles within :data:`LAYERS` = 2 spacings of the support end pinned
  (:func:`support`). Static sag
  under gravity: ``world.solve_static`` (small g, linear regime) and, as a check of it, the
  linear response K u = f of the same energy (K: the dense Hessian by central differences of
  ``world.energy_gradient``, :func:`opsim.calibration.op_side.linear_stiffness` — on mesh
  bodies the physical model's surface-completion and volume terms couple particles up to
  ~14 h apart, so the lattice colouring of ``sparse_stiffness`` does not apply). First frequency: lowest eigenvalue of
  K φ = ω² M φ with the particle masses (as :mod:`opsim.calibration.op_side`).
* FEM side: :class:`opsim.fem.SolidDomain` — TetGen (via meshpy) tetrahedralises the same
  surface, conforming to the clamp plane; P2 elements; the DOFs on the end's side of the
  plane where the body's pinned block clamps clamped (:func:`support_depth`: the midpoint of
  the mass centroids of its last two pinned layers — (n − 1) h on a flat lattice end, deeper
  on the ring's curved one — plus an offset per ν identified on training shapes that are not
  held out, ``--support-study`` into ``validate_shapes_support.json``; one layer: its
  centroid, h/2 on a flat end); sag = −u_z probed at the OP's tip particles' rest
  positions, mass-weighted as on the OP side (the same estimator on both sides); first
  frequency by ARPACK. Before, the FEM was clamped on the pinned region's boundary and
  averaged over the tip region: a convention error that alone made the control bar 12 % too
  soft at 4 across. Refined (target edge d/2, d/3, d/4 of the thinnest part d) until
  both move less than 0.5 %. Linear elasticity: sag ∝ 1/E and f ∝ √E exactly, so the FEM is
  solved at each ν once and scaled to each E.

A square bar (0.1 × 0.1 × 0.5 m, whole cells at 4 across) is the control: the convention's
own error on the shape the factors were fitted on. Errors are OP/FEM − 1. Large deformation
(cylinder): Neo-Hookean FEM against the physical OP
under gravity giving sags of 10–30 % of the length, and the torque and axial force of a
prescribed twist of the tip region stepped by angle through 15°, 30°, … 90° on both sides
(root clamped; ``--twist-only``; the FEM solve is cached in ``~/.cache/opsim/fem``).
``--bending-split`` splits a body's bending and stretch stiffness into the springs' and the
volume term's parts against the exact continuum (no FEM; ``--split-cases shape:across[:sampling]``).
``--volume-fit centre`` runs anything with the cut-cell volume fit of before (the completion's
trimmed centre fit) instead of the default principal-axes fit (``formulation.VOLUME_FIT``).
``--seed-scatter shape:across`` samples a training shape with six blue-noise seeds (how much of
a blue-noise body's error is its particular sampling).

Prints a table, writes ``benchmarks/results/validate_shapes.json`` and
``docs/img/validate_shapes.png`` (error against particles across the thinnest part).

Usage::

    .venv/bin/python benchmarks/validate_shapes.py [--quick] [--no-plot]
    .venv/bin/python benchmarks/validate_shapes.py --twist-only
    .venv/bin/python benchmarks/validate_shapes.py --bending-split
    .venv/bin/python benchmarks/validate_shapes.py --clamp-sweep cylinder:4:blue-noise
    .venv/bin/python benchmarks/validate_shapes.py --support-study
    .venv/bin/python benchmarks/validate_shapes.py --seed-scatter cylinder:0.4:4
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import subprocess
import time
from pathlib import Path

import numpy as np
import scipy.sparse as sp
import trimesh

import opsim
from opsim import fem
from opsim.calibration.op_side import _bending_frequency, linear_stiffness, solve_linear
from opsim.geometry import sampling as sampling_module
from opsim.geometry.primitives import torus

ROOT = Path(__file__).resolve().parents[1]
RHO = 1000.0
G_LIN = 1e-3  # m/s², linear regime
MATERIALS = [(E, nu) for E in (1e4, 1e6) for nu in (0.2, 0.45)]
STATIC_TOL = 1e-7
STATIC_MAX_IT = 6000


# ------------------------------------------------------------------ shapes
def cylinder_shape():
    """Round cantilever (16-gon), radius 0.05 m, length 0.5 m along +x, clamp x <= 0.042."""
    r, L = 0.05, 0.5
    m = trimesh.creation.cylinder(radius=r, height=L, sections=16)
    m.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]))
    m.apply_translation([L / 2, 0, 0])
    c = 0.042
    return {
        "name": "cylinder",
        "mesh": m,
        "thin": 2 * r,
        "length": L,
        "end": ((0.0, 0.0, 0.0), (1.0, 0.0, 0.0)),
        "tip": fem.HalfSpace((L - c, 0, 0), (-1, 0, 0)),
    }


def bar_shape():
    """Control: a square bar 0.1 × 0.1 × 0.5 m, the shape the correction factors were
    identified on (a lattice of whole cells at 4 across), with the same support and
    measurement as the cylinder."""
    L, t = 0.5, 0.1
    m = trimesh.creation.box(extents=(L, t, t))
    m.apply_translation([L / 2, 0, 0])
    c = 0.042
    return {
        "name": "bar",
        "mesh": m,
        "thin": t,
        "length": L,
        "end": ((0.0, 0.0, 0.0), (1.0, 0.0, 0.0)),
        "tip": fem.HalfSpace((L - c, 0, 0), (-1, 0, 0)),
    }


def bracket_shape():
    """L-shaped bracket: profile in x–z (arm 0.3 m along x, upright 0.2 m along z, both
    0.05 m thick) extruded 0.06 m along y; hung from the top of the upright (z >= 0.168), the
    arm's tip (x >= 0.25) measured."""
    t, a, u, w = 0.05, 0.3, 0.2, 0.06
    prof = np.array([[0, 0], [a, 0], [a, t], [t, t], [t, u], [0, u]], float)  # (x, z), CCW
    # caps: the L split into the rectangles [0,a]x[0,t] and [0,t]x[t,u]
    tris = [(0, 1, 2), (0, 2, 3), (0, 3, 4), (0, 4, 5)]
    v = np.array([[x, -w / 2, z] for x, z in prof] + [[x, w / 2, z] for x, z in prof], dtype=float)
    faces = []
    for i, j, k in tris:  # y = -w/2 cap faces -y, y = +w/2 faces +y
        faces.append((i, j, k))
        faces.append((6 + i, 6 + k, 6 + j))
    for i in range(6):
        j = (i + 1) % 6
        faces.append((i, 6 + i, 6 + j))
        faces.append((i, 6 + j, j))
    m = trimesh.Trimesh(v, faces, process=True)
    if m.volume < 0:
        m.invert()
    return {
        "name": "bracket",
        "mesh": m,
        "thin": t,
        "length": a,
        "end": ((0.0, 0.0, u), (0.0, 0.0, -1.0)),
        "tip": fem.HalfSpace((a - t, 0, 0), (-1, 0, 0)),
    }


def ring_shape():
    """Ring (torus, major radius 0.2 m, minor 0.05 m, 24 × 12 facets) lying flat, pinned on
    the side x <= -0.21, the opposite side x >= 0.21 measured."""
    m = torus(0.2, 0.05, sections=24)
    c = 0.21
    return {
        "name": "ring",
        "mesh": m,
        "thin": 0.1,
        "length": 0.5,
        "end": ((-0.25, 0.0, 0.0), (1.0, 0.0, 0.0)),
        "tip": fem.HalfSpace((c, 0, 0), (-1, 0, 0)),
    }


def ellipse_shape():
    """Training shape (``--support-study``, not held out): an elliptic bar, semi-axes 0.06 m
    (y) and 0.04 m (z), 0.5 m long (a 24-gon scaled), end face x = 0: a curved section of cut
    cells that is neither the cylinder's nor the ring's."""
    L, a, b = 0.5, 0.06, 0.04
    m = trimesh.creation.cylinder(radius=1.0, height=L, sections=24)
    m.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]))
    m.apply_translation([L / 2, 0, 0])
    v = np.asarray(m.vertices, float) * (1.0, a, b)
    m = trimesh.Trimesh(v, m.faces, process=True)
    return {
        "name": "ellipse",
        "mesh": m,
        "thin": 2 * b,
        "length": L,
        "end": ((0.0, 0.0, 0.0), (1.0, 0.0, 0.0)),
        "tip": fem.HalfSpace((L - 0.042, 0, 0), (-1, 0, 0)),
    }


SHAPES = {
    "bar": bar_shape,
    "cylinder": cylinder_shape,
    "bracket": bracket_shape,
    "ring": ring_shape,
}
#: Shapes used only to identify conventions (``--support-study``), never validated.
TRAINING_SHAPES = {"bar": bar_shape, "ellipse": ellipse_shape}


# ------------------------------------------------------------------ support convention
#: Layers of particles pinned at the support end (particles within LAYERS·h of the end face).
LAYERS = 2
#: The cutting plane is moved off the surface's vertices by this much (m) where it hits one.
PLANE_NUDGE = 1e-5


def clamp_depth(h: float, layers: int | None = None) -> float:
    """Where a pinned end block of ``layers`` lattice layers clamps, from the end face: one
    layer at its centre plane (h/2, the convention the correction factors were identified
    with, ``opsim.calibration.specimen``); n >= 2 layers at (n − 1) h, half a spacing behind the
    last pinned layer's centres — the complete groups centred on that layer fit their
    gradient across it from a pinned member behind and a free one in front, so the kink at
    the clamp is read half a spacing deep (measured on the 20×4×4 control bar: n = 1, 2, 3
    within 2.2 % of FEM clamped there; clamped on the last pinned centres instead the bar is
    9 % too soft, on the pinned region's boundary 12 %; docs/calibration.md). The layer rule,
    read off the lattice: :func:`support_depth` reads it off the pinned particles and adds
    the offset identified on training shapes; the large twist keeps this one."""
    layers = LAYERS if layers is None else int(layers)
    return 0.5 * h if layers == 1 else (layers - 1) * h


def support(shape, h: float, layers: int | None = None):
    """(pin predicate on rest positions (N, 3), FEM clamp region) of ``shape`` at spacing h:
    the particles within ``layers`` (default :data:`LAYERS`) spacings of the end face pinned,
    the FEM clamped at :func:`clamp_depth` (the lattice layer rule, which ignores where the
    pinned particles are; the held-out table uses :func:`support_plane`, the large twist
    this one)."""
    layers = LAYERS if layers is None else int(layers)
    o, n = (np.asarray(v, float) for v in shape["end"])
    depth = layers * h

    def pinned(p):
        return (np.asarray(p, float) - o) @ n < depth * (1 - 1e-9)

    return pinned, _half_space(shape, clamp_depth(h, layers))


def _half_space(shape, depth: float):
    """The FEM clamp region: the solid within ``depth`` of the end face, the plane nudged off
    the surface's vertices (TetGen's cut must miss them)."""
    o, n = (np.asarray(v, float) for v in shape["end"])
    v = np.asarray(shape["mesh"].vertices, float)
    if np.any(np.abs((v - o) @ n - depth) < 1e-7):
        depth += PLANE_NUDGE
    return fem.HalfSpace(tuple(o + depth * n), tuple(n))


#: The support rule's identification (``--support-study``): where a block of two pinned
#: layers clamps, by ν, relative to the layer rule, measured on training shapes.
SUPPORT_RULE_PATH = ROOT / "benchmarks/results/validate_shapes_support.json"
#: Training shapes of ``--support-study`` (none of them in the held-out set): the square
#: control bar at 4 and 6 across (whole cells) and an elliptic bar (semi-axes 0.06 × 0.04 m,
#: 4 across its thin axis; cut cells on a curved section).
SUPPORT_TRAINING = (("bar", 4), ("bar", 6), ("ellipse", 4))


def layer_centroids(s, masses, pinned, h: float, layers: int) -> list[float]:
    """Mass centroids (distance from the end face along its normal, m) of the pinned
    particles in each slab [i h, (i + 1) h), i < ``layers``: the layers' centres on a lattice
    of whole cells, the centroid of the cut parts on a curved end (cut cells sit at the
    centroid of the part inside the solid), wherever an irregular sampling puts them."""
    s, m, pinned = np.asarray(s, float), np.asarray(masses, float), np.asarray(pinned, bool)
    out = []
    for i in range(layers):
        sel = pinned & (s >= i * h) & (s < (i + 1) * h)
        if not sel.any():
            raise ValueError(
                f"layers: no pinned particle in slab {i} ({i * h:g}-{(i + 1) * h:g} m)"
            )
        out.append(float(np.sum(m[sel] * s[sel]) / m[sel].sum()))
    return out


def clamp_offset(nu: float) -> float:
    """How far (in spacings) a block of n >= 2 pinned layers clamps beyond the midpoint of its
    last two layers' centroids, at Poisson ratio ``nu``: the mean over the training shapes of
    :data:`SUPPORT_RULE_PATH`, linear in ν between the identified ratios; ValueError outside
    them (no extrapolation)."""
    rule = json.loads(SUPPORT_RULE_PATH.read_text())["offset_h"]
    nus = sorted(float(k) for k in rule)
    if not nus[0] - 1e-12 <= float(nu) <= nus[-1] + 1e-12:
        raise ValueError(
            f"nu: the support rule was identified for {nus[0]:g} <= nu <= {nus[-1]:g}, got {nu!r}"
        )
    return float(np.interp(float(nu), nus, [rule[f"{v:g}"] for v in nus]))


def support_depth(shape, h: float, rest, masses, pinned, nu: float, layers=None) -> float:
    """Where the pinned block of a body clamps (m from the end face), from where its pinned
    particles are. One layer: its mass centroid (on a flat end its centre plane, h/2: the
    identification's convention). n >= 2 layers: the midpoint of the last two layers'
    centroids ((n − 1) h on a flat lattice end: :func:`clamp_depth`) plus
    :func:`clamp_offset` (ν) spacings — the block's own correction, measured on training
    shapes as the plane where the same body held by two layers agrees with its FEM as it does
    held by one (``--support-study``). On a curved end (the ring's cap) the first layer's cut
    cells are thin and their centroids sit deep, so the plane moves in; blue noise has no
    layers, its slabs' centroids stand in for them."""
    layers = LAYERS if layers is None else int(layers)
    o, n = (np.asarray(v, float) for v in shape["end"])
    s = (np.asarray(rest, float) - o) @ n
    c = layer_centroids(s, masses, pinned, h, layers)
    if layers == 1:
        return c[0]
    return 0.5 * (c[-1] + c[-2]) + clamp_offset(nu) * h


def support_plane(shape, h: float, world, nu: float, layers=None):
    """(depth (m), FEM clamp region) of :func:`support_depth` for the bodies of ``world``."""
    d = support_depth(
        shape,
        h,
        world.rest_positions,
        world.masses,
        np.asarray(world.pinned, bool),
        nu,
        layers,
    )
    return d, _half_space(shape, d)


# ------------------------------------------------------------------ FEM side
def _probe(model, u, points):
    """FEM displacement (n, 3) at ``points`` (n, 3)."""
    P = model.basis.probes(np.ascontiguousarray(np.asarray(points, float).T))
    return (P @ u).reshape(3, -1).T


def fem_linear(shape, nu, h, levels=(2, 3, 4), tol=0.005):
    """Converged linear FEM at E = 1 Pa (scale: sag/E, f·√E), clamped where the OP's support
    at spacing ``h`` clamps (:func:`support`). Each level keeps its solution, so that the sag
    can be probed at the OP's tip particles (:func:`fem_sag_at`); "sag" in the levels is the
    volume average of −u_z over the tip region, the convergence check uses it and f."""
    mat = fem.Material(1.0, nu, RHO)
    clamp = shape.get("_clamp") or support(shape, h)[1]
    bc = [fem.Dirichlet(region=clamp)]
    hist, sols = [], []
    for k in levels:
        ell = shape["thin"] / k
        t0 = time.perf_counter()
        dom = fem.SolidDomain(shape["mesh"], edge_length=ell, cuts=[clamp])
        s = fem.solve_static(dom, mat, dirichlet=bc, gravity=(0, 0, -G_LIN))
        sag = float(-fem.region_average(s.model, s.u, shape["tip"])[2])
        md = fem.solve_modal(dom, mat, 1, dirichlet=bc, model=s.model)
        sols.append((s.model, s.u))
        hist.append(
            {
                "edge_length": ell,
                "elements": int(dom.mesh.t.shape[1]),
                "dofs": int(s.dofs),
                "sag": sag,
                "frequency_hz": float(md.frequencies_hz[0]),
                "meshing_seconds": dom.meshing_seconds,
                "seconds": time.perf_counter() - t0,
            }
        )
        if len(hist) >= 2:
            a, b = hist[-2], hist[-1]
            ds = abs(b["sag"] / a["sag"] - 1)
            df = abs(b["frequency_hz"] / a["frequency_hz"] - 1)
            hist[-1]["change"] = max(ds, df)
            if max(ds, df) < tol:
                break
    last = hist[-1]
    return {
        "h": h,
        "clamp_point": [float(v) for v in clamp.point],
        "sag_E1": last["sag"],
        "f_E1": last["frequency_hz"],
        "converged_change": last.get("change"),
        "converged": last.get("change", 1.0) < tol,
        "levels": hist,
        "_solutions": sols,
    }


def fem_sag_at(ref, points, weights):
    """(sag at E = 1 Pa, its change from the previous level): −u_z of the converged FEM probed
    at ``points`` and averaged with ``weights`` (the OP's tip particles and masses)."""
    vals = [
        float(-np.sum(weights * _probe(mdl, u, points)[:, 2]) / np.sum(weights))
        for mdl, u in ref["_solutions"][-2:]
    ]
    return vals[-1], (abs(vals[-1] / vals[0] - 1) if len(vals) == 2 else None)


# ------------------------------------------------------------------ OP side
#: ``Material(corrections=...)`` for every OP body (None: the identified factors).
CORRECTIONS = None


def op_body(shape, h, sampling, E, nu):
    body = opsim.Body.from_mesh(
        shape["mesh"], spacing=h, sampling=sampling, oriented=False, group_radius=1.5 * h
    )
    body.pin(support(shape, h)[0])
    opsim.Material(E, nu, RHO, corrections=CORRECTIONS).attach(body)
    world = opsim.World(integrator="physical", dt=1 / 60)
    world.add_body(body)
    return world, body


def tip_mean(u, body, tip_mask):
    m = np.asarray(body.masses)[tip_mask]
    return float(np.sum(m * u[tip_mask, 2]) / m.sum())


def op_linear(shape, h, sampling, E, nu, static=True):
    """OP sag (K u = f and, with ``static``, ``solve_static``) and first frequency; also
    returns the tip particles' rest positions and masses (where the FEM is probed)."""
    t0 = time.perf_counter()
    world, body = op_body(shape, h, sampling, E, nu)
    rest = np.asarray(world.rest_positions)
    tip = shape["tip"].rows(rest)
    m = np.asarray(world.masses)
    pinned = np.asarray(world.pinned, bool)
    out = {
        "particles": int(rest.shape[0]),
        "pinned": int(pinned.sum()),
        "tip_particles": int(tip.sum()),
        "build_seconds": time.perf_counter() - t0,
    }
    t0 = time.perf_counter()
    K = sp.csr_matrix(linear_stiffness(world))
    f = np.zeros((m.size, 3))
    f[:, 2] = -G_LIN * m
    u = solve_linear(K, f, pinned)
    out["sag_hessian"] = -tip_mean(u, body, tip)
    out["frequency_hz"] = _bending_frequency(K, m, pinned)
    out["hessian_seconds"] = time.perf_counter() - t0
    if static:
        t0 = time.perf_counter()
        g = G_LIN * max(1.0, E / 1e5)  # above the solve's rounding floor, still linear
        x0 = world.positions
        world.gravity = (0.0, 0.0, -g)
        r = world.solve_static(tol=STATIC_TOL, max_iterations=STATIC_MAX_IT)
        u = world.positions - x0
        out["sag_static"] = -tip_mean(u, body, tip) * G_LIN / g
        out["static_converged"] = bool(r.converged)
        out["static_iterations"] = int(r.iterations)
        out["static_residual"] = float(r.residual)
        out["static_seconds"] = time.perf_counter() - t0
    return out, (rest[tip], m[tip])


# ------------------------------------------------------------------ support convention study
def clamp_study(nu=0.2, E=1e4, layers=(1, 2, 3)):
    """Where does a pinned end block clamp? The control bar at 4 across with ``layers`` pinned
    layers (K u = f) against the FEM clamped at three planes: :func:`clamp_depth`, the last
    pinned layer's centres ((n − ½) h) and the pinned region's boundary (n h; with the tip
    region's volume average as well, the convention before)."""
    global LAYERS
    shape = bar_shape()
    h = shape["thin"] / 4
    keep, rows = LAYERS, []
    o, n = (np.asarray(v, float) for v in shape["end"])
    try:
        for k in layers:
            LAYERS = k
            op, (tip_x, tip_m) = op_linear(shape, h, "lattice", E, nu, static=False)
            planes = [
                ("clamp_depth", clamp_depth(h, k)),
                ("last pinned centres", (k - 0.5) * h),
                ("pinned region's boundary", k * h),
            ]
            if k == 2:  # the convention before: pinned x <= 0.042 m (2 layers), FEM there
                planes.append(("x = 0.042 m (before)", 0.042))
            for name, depth in planes:
                clamp = fem.HalfSpace(tuple(o + depth * n), tuple(n))
                ref = fem_linear({**shape, "_clamp": clamp}, nu, h, levels=(2, 3))
                sag = fem_sag_at(ref, tip_x, tip_m)[0] / E
                rows.append(
                    {
                        "layers": k,
                        "clamp": name,
                        "clamp_depth_h": depth / h,
                        "sag_error": op["sag_hessian"] / sag - 1,
                        "sag_error_region_average": op["sag_hessian"] / (ref["sag_E1"] / E) - 1,
                        "frequency_error": op["frequency_hz"] / (ref["f_E1"] * math.sqrt(E)) - 1,
                    }
                )
                r = rows[-1]
                print(
                    f"| {k} | {name} | {depth / h:.1f} h | {100 * r['sag_error']:+.1f} % | "
                    f"{100 * r['sag_error_region_average']:+.1f} % | "
                    f"{100 * r['frequency_error']:+.1f} % |",
                    flush=True,
                )
    finally:
        LAYERS = keep
    return rows


# ------------------------------------------------------------------ large deformation
def large_deformation(shape, h, E, nu, fractions=(0.1, 0.2, 0.3), fem_level=3):
    """Neo-Hookean FEM against the physical OP under gravity giving sags of ``fractions`` of
    the length (from the linear compliance; the nonlinear sag comes out a little smaller)."""
    L = shape["length"]
    mat = fem.Material(E, nu, RHO)
    world, body = op_body(shape, h, "lattice", E, nu)
    clamp = support_plane(shape, h, world, nu)[1]
    bc = [fem.Dirichlet(region=clamp)]
    dom = fem.SolidDomain(shape["mesh"], edge_length=shape["thin"] / fem_level, cuts=[clamp])
    rest = np.asarray(world.rest_positions)
    tip = shape["tip"].rows(rest)
    mt = np.asarray(body.masses)[tip]

    def fem_tip(model, u):  # probed at the OP's tip particles, mass-weighted as the OP side
        return (mt[:, None] * _probe(model, u, rest[tip])).sum(axis=0) / mt.sum()

    lin = fem.solve_static(dom, mat, dirichlet=bc, gravity=(0, 0, -G_LIN))
    c_lin = float(-fem_tip(lin.model, lin.u)[2]) / G_LIN
    rows = []
    for frac in fractions:
        g = frac * L / c_lin
        t0 = time.perf_counter()
        s = fem.solve_static(
            dom,
            mat,
            dirichlet=bc,
            gravity=(0, 0, -g),
            nonlinear=True,
            load_steps=4,
            model=lin.model,
        )
        uf = fem_tip(s.model, s.u)
        tf = time.perf_counter() - t0
        t0 = time.perf_counter()
        world.positions = rest
        world.gravity = (0.0, 0.0, -g)
        r = world.solve_static(tol=STATIC_TOL, max_iterations=STATIC_MAX_IT)
        u = world.positions - rest
        uo = (mt[:, None] * u[tip]).sum(axis=0) / mt.sum()
        rows.append(
            {
                "g": g,
                "linear_fraction": frac,
                "fem_sag_fraction": float(-uf[2] / L),
                "op_sag_fraction": float(-uo[2] / L),
                "fem_shortening_fraction": float(-uf[0] / L),
                "op_shortening_fraction": float(-uo[0] / L),
                "sag_error": float(uo[2] / uf[2] - 1),
                "op_converged": bool(r.converged),
                "op_iterations": int(r.iterations),
                "fem_seconds": tf,
                "op_seconds": time.perf_counter() - t0,
            }
        )
        print(
            f"  large: sag {rows[-1]['fem_sag_fraction']:.3f} L (FEM) vs "
            f"{rows[-1]['op_sag_fraction']:.3f} L (OP), error {rows[-1]['sag_error']:+.1%}",
            flush=True,
        )
    return {
        "shape": shape["name"],
        "E": E,
        "nu": nu,
        "h": h,
        "fem_dofs": int(lin.dofs),
        "rows": rows,
    }


def _rotation_x(theta, centre):
    """Displacement field of a rigid rotation by ``theta`` about the x axis through
    ``centre``, for points of shape (3, n)."""
    c, s_ = math.cos(theta), math.sin(theta)

    def value(X):
        y, z = X[1] - centre[1], X[2] - centre[2]
        out = np.zeros_like(X)
        out[1] = (c - 1) * y - s_ * z
        out[2] = s_ * y + (c - 1) * z
        return out

    return value


def _rotation_path(theta, centre):
    """The rotation by ``theta`` stepped by angle: ``path(X, s)`` is the exact rotation by
    ``s`` θ (:class:`opsim.fem.Dirichlet` ``path``), not ``s`` times its chord."""
    return lambda X, s: _rotation_x(s * theta, centre)(X)


#: Twist angles (°) of the large-twist comparison: the FEM steps through them in one solve.
TWIST_ANGLES = (15.0, 30.0, 45.0, 60.0, 75.0, 90.0)
#: Bump when the FEM twist's set-up changes, so that cached results are not reused.
TWIST_CACHE_VERSION = 2


def fem_twist(shape, h, E, nu, angles_deg=TWIST_ANGLES, fem_level=2, cache=True):
    """Torque of the Neo-Hookean FEM cylinder twisted through ``angles_deg`` (the tip region
    prescribed to the exact rotation at each angle, the root clamped; one solve, one load step
    per angle, each warm-started from the previous angle's solution), and the linear FEM's
    torque per radian on the same mesh. Cached in ``~/.cache/opsim/fem``
    (:class:`opsim.calibration.cache.DiskCache`): the solve takes minutes. A solve that does
    not converge is cached as its ``error`` too (bump :data:`TWIST_CACHE_VERSION`, or
    ``cache=False``, to retry)."""
    from opsim.calibration.cache import DiskCache

    L = shape["length"]
    root = support(shape, h)[1]
    tip = support({**shape, "end": ((L, 0.0, 0.0), (-1.0, 0.0, 0.0))}, h)[1]
    steps = [a / angles_deg[-1] for a in angles_deg]
    if not np.allclose(steps, np.arange(1, len(steps) + 1) / len(steps)):
        raise ValueError(f"angles_deg must be equally spaced from 0, got {angles_deg!r}")
    key = {
        "kind": "validate_shapes.fem_twist",
        "version": TWIST_CACHE_VERSION,
        "shape": shape["name"],
        "vertices": np.round(np.asarray(shape["mesh"].vertices), 9).tolist(),
        "h": h,
        "E": E,
        "nu": nu,
        "angles_deg": list(angles_deg),
        "fem_level": fem_level,
        "root": [list(root.point), list(root.normal)],
        "tip": [list(tip.point), list(tip.normal)],
    }

    def compute():
        t0 = time.perf_counter()
        dom = fem.SolidDomain(
            shape["mesh"], edge_length=shape["thin"] / fem_level, cuts=[root, tip]
        )
        mat = fem.Material(E, nu, 0.0)
        model = fem.FemModel(dom, mat)
        centre = np.zeros(3)
        # linear FEM: torque per radian (the small-angle reference)
        lin_bcs = [
            fem.Dirichlet(region=root, name="root"),
            # the linearised rotation by 1 rad, ω × X
            fem.Dirichlet(
                region=tip,
                value=lambda X: np.stack([0 * X[0], -(X[2] - centre[2]), X[1] - centre[1]]),
                name="tip",
            ),
        ]
        lin = fem.solve_static(dom, mat, dirichlet=lin_bcs, model=model)
        bcs = [
            fem.Dirichlet(region=root, name="root"),
            fem.Dirichlet(
                region=tip, path=_rotation_path(math.radians(angles_deg[-1]), centre), name="tip"
            ),
        ]
        out = {"dofs": int(model.ndofs), "rows": []}
        out["linear_torque_per_rad"] = float(lin.reactions["tip"].moment[0])
        # the mesh's convergence, on the linear torque: one level finer
        fine = fem.SolidDomain(
            shape["mesh"], edge_length=shape["thin"] / (fem_level + 1), cuts=[root, tip]
        )
        lin_f = fem.solve_static(fine, mat, dirichlet=lin_bcs)
        out["linear_torque_per_rad_finer"] = float(lin_f.reactions["tip"].moment[0])
        out["dofs_finer"] = int(lin_f.dofs)
        try:
            s = fem.solve_static(
                dom,
                mat,
                dirichlet=bcs,
                nonlinear=True,
                load_steps=len(angles_deg),
                model=model,
            )
        except fem.ConvergenceError as exc:
            out["error"] = str(exc)
            out["seconds"] = time.perf_counter() - t0
            return out
        for lam, its, r in zip(s.load_steps, s.newton_iterations, s.step_reactions):
            # axial moment of the reaction; its reference point (the mean of the region's DOF
            # locations) lies on the axis up to the mesh's asymmetry, and the resultant
            # transverse force is nil by symmetry
            out["rows"].append(
                {
                    "angle_deg": lam * angles_deg[-1],
                    "torque": float(r["tip"].moment[0]),
                    "axial_force": float(r["tip"].force[0]),
                    "newton_iterations": int(its),
                }
            )
        out["seconds"] = time.perf_counter() - t0
        return out

    if not cache:
        return compute()
    return DiskCache().get_or_compute(key, compute)


def _op_torque(world, tipm):
    """(axial torque, axial force) the pinned tip particles carry: Σ (x × ∂E/∂x)_x and
    Σ (∂E/∂x)_x over them (the FEM reaction's sign: f_int at the constrained DOFs)."""
    grad = np.asarray(world.energy_gradient()[1])
    xc = np.asarray(world.positions)[tipm]
    return float(np.sum(np.cross(xc, grad[tipm])[:, 0])), float(np.sum(grad[tipm, 0]))


def large_twist(shape, h, E, nu, angles_deg=TWIST_ANGLES, fem_level=2):
    """Prescribed twist of the cylinder's tip region (a rigid rotation about the axis) with
    the root region clamped, stepped through ``angles_deg``: torque from the Neo-Hookean FEM's
    reaction (:func:`fem_twist`) against the torque the OP's pinned tip particles carry
    (Σ r × ∇E over them), both sides stepping the angle. The OP's static solve at each angle
    starts from the previous angle's equilibrium with the increment of rotation spread
    linearly along the axis (the tip block at the exact new angle)."""
    L = shape["length"]
    tip_pin = support({**shape, "end": ((L, 0.0, 0.0), (-1.0, 0.0, 0.0))}, h)[0]
    t0 = time.perf_counter()
    ref = fem_twist(shape, h, E, nu, angles_deg, fem_level)
    t_fem = time.perf_counter() - t0
    world, body = op_body(shape, h, "lattice", E, nu)
    rest = np.asarray(world.rest_positions)
    tipm = tip_pin(rest)
    pinned = np.asarray(world.pinned, bool) | tipm
    world.pinned = pinned
    world.gravity = (0.0, 0.0, 0.0)
    centre = np.zeros(3)
    root_pin = support(shape, h)[0](rest)
    x_root, x_tip = rest[root_pin, 0].max(), rest[tipm, 0].min()
    frac = np.clip((rest[:, 0] - x_root) / (x_tip - x_root), 0.0, 1.0)
    # OP's small-angle torsional stiffness (0.1°), as the FEM's linear one
    th = math.radians(0.1)
    x = rest.copy()
    x[tipm] = rest[tipm] + _rotation_x(th, centre)(rest[tipm].T).T
    world.positions = x
    world.solve_static(tol=STATIC_TOL, max_iterations=STATIC_MAX_IT)
    op_lin = _op_torque(world, tipm)[0] / th
    fem_lin = ref["linear_torque_per_rad"]
    print(
        f"  twist, linear: torque/rad {fem_lin:.4g} N m (FEM) vs {op_lin:.4g} (OP), "
        f"error {op_lin / fem_lin - 1:+.1%}",
        flush=True,
    )
    fem_rows = {round(r["angle_deg"], 6): r for r in ref["rows"]}
    rows = []
    prev_th, x = 0.0, rest.copy()
    for deg in angles_deg:
        th = math.radians(deg)
        t0 = time.perf_counter()
        # warm start: the previous equilibrium turned by the increment, in proportion along x
        d = th - prev_th
        c, s_ = np.cos(d * frac), np.sin(d * frac)
        y, z = x[:, 1].copy(), x[:, 2].copy()
        x[:, 1], x[:, 2] = c * y - s_ * z, s_ * y + c * z
        x[tipm] = rest[tipm] + _rotation_x(th, centre)(rest[tipm].T).T
        world.positions = x
        r = world.solve_static(tol=STATIC_TOL, max_iterations=STATIC_MAX_IT)
        x = np.asarray(world.positions).copy()
        prev_th = th
        t_op, f_op = _op_torque(world, tipm)
        row = {
            "angle_deg": deg,
            "op_torque": t_op,
            "op_axial_force": f_op,
            "op_converged": bool(r.converged),
            "op_iterations": int(r.iterations),
            "op_seconds": time.perf_counter() - t0,
            "linear_fem_torque": fem_lin * th,
        }
        f = fem_rows.get(round(deg, 6))
        if f is None:
            row["error"] = ref.get("error", "FEM did not reach this angle")
            print(f"  twist {deg:4.0f}°: OP torque {t_op:.4g} N m; FEM: {row['error']}")
        else:
            row.update(
                fem_torque=f["torque"],
                fem_axial_force=f["axial_force"],
                fem_newton_iterations=f["newton_iterations"],
                torque_error=t_op / f["torque"] - 1,
            )
            print(
                f"  twist {deg:4.0f}°: torque {f['torque']:.4g} N m (FEM; linear "
                f"{fem_lin * th:.4g}) vs {t_op:.4g} (OP), error {row['torque_error']:+.1%}",
                flush=True,
            )
        rows.append(row)
    return {
        "shape": shape["name"],
        "E": E,
        "nu": nu,
        "h": h,
        "length": L,
        "fem_level": fem_level,
        "fem_dofs": ref["dofs"],
        "fem_seconds": ref.get("seconds"),
        "fem_wall_seconds_this_run": t_fem,
        "fem_linear_torque_per_rad": fem_lin,
        "fem_linear_torque_per_rad_finer": ref.get("linear_torque_per_rad_finer"),
        "fem_dofs_finer": ref.get("dofs_finer"),
        "op_linear_torque_per_rad": op_lin,
        "linear_torque_error": op_lin / fem_lin - 1,
        "rows": rows,
    }


def clamp_sweep(case, depths=(0.5, 0.75, 1.0, 1.25), nu=0.2, E=1e4):
    """How much of a body's error is where its FEM is clamped: the OP body of ``case``
    (shape, across, sampling) with the usual support (:data:`LAYERS` pinned) against the FEM
    clamped ``depths`` (in spacings) from the end face (K u = f; FEM edges d/2, d/3)."""
    sname, across, sampling = case
    shape = SHAPES[sname]()
    h = shape["thin"] / across
    op, (tip_x, tip_m) = op_linear(shape, h, sampling, E, nu, static=False)
    o, n = (np.asarray(v, float) for v in shape["end"])
    rows = []
    for d in depths:
        sh = dict(shape)
        sh["_clamp"] = fem.HalfSpace(tuple(o + (d * h + PLANE_NUDGE) * n), tuple(n))
        ref = fem_linear(sh, nu, h, levels=(2, 3))
        sag, _ = fem_sag_at(ref, tip_x, tip_m)
        rows.append(
            {
                "shape": sname,
                "sampling": sampling,
                "across": across,
                "nu": nu,
                "clamp_depth_h": d,
                "sag_error": op["sag_hessian"] / (sag / E) - 1,
                "frequency_error": op["frequency_hz"] / (ref["f_E1"] * math.sqrt(E)) - 1,
            }
        )
        r = rows[-1]
        print(
            f"| {sname} | {sampling} | {across} | {d:g} h | {r['sag_error']:+.1%} | "
            f"{r['frequency_error']:+.1%} |".replace("%", " %"),
            flush=True,
        )
    return rows


def support_study(training=SUPPORT_TRAINING, nus=(0.2, 0.45), E=1e4):
    """Identify :func:`clamp_offset`: on each training shape (lattice) the same body held by
    one pinned layer and by two, K u = f. One layer clamps on its centroid plane (h/2 on these
    flat ends; the convention the correction factors were identified in), so its error against
    the FEM clamped there is the body's own (material and sampling). The two-layer block
    clamps where the FEM, clamped at depth d, gives the two-layer body the **same** error:
    d is interpolated from the FEM at 0.5, 0.75, 1 and 1.25 h, from the sag and (a check)
    from the first frequency. The offset is d − (the midpoint of the two layers' centroids,
    h here), averaged over the shapes at each ν. None of the shapes is held out."""
    global LAYERS
    keep, rows = LAYERS, []
    depths = (0.5, 0.75, 1.0, 1.25)
    try:
        for sname, across in training:
            shape = TRAINING_SHAPES[sname]()
            h = shape["thin"] / across
            for nu in nus:
                res = {}
                for k in (1, 2):
                    LAYERS = k
                    op, tip = op_linear(shape, h, "lattice", E, nu, static=False)
                    res[k] = (op["sag_hessian"], op["frequency_hz"], *tip)
                LAYERS = 2
                world, _ = op_body(shape, h, "lattice", E, nu)
                o, n = (np.asarray(v, float) for v in shape["end"])
                s = (np.asarray(world.rest_positions) - o) @ n
                cen = layer_centroids(s, world.masses, np.asarray(world.pinned, bool), h, 2)
                mid = 0.5 * (cen[0] + cen[1])
                e2s, e2f = [], []
                for d in depths:
                    ref = fem_linear({**shape, "_clamp": _half_space(shape, d * h)}, nu, h, (2, 3))
                    f_fem = ref["f_E1"] * math.sqrt(E)
                    e2s.append(res[2][0] / (fem_sag_at(ref, res[2][2], res[2][3])[0] / E) - 1)
                    e2f.append(res[2][1] / f_fem - 1)
                    if d == 0.5:
                        e1s = res[1][0] / (fem_sag_at(ref, res[1][2], res[1][3])[0] / E) - 1
                        e1f = res[1][1] / f_fem - 1
                d_sag = float(np.interp(e1s, e2s, depths))  # e2s rises with d
                d_f = float(np.interp(-e1f, [-v for v in e2f], depths))  # e2f falls with d
                rows.append(
                    {
                        "shape": sname,
                        "across": across,
                        "nu": nu,
                        "h": h,
                        "one_layer_sag_error": e1s,
                        "one_layer_frequency_error": e1f,
                        "depths_h": list(depths),
                        "two_layer_sag_error": e2s,
                        "two_layer_frequency_error": e2f,
                        "layer_midpoint_h": mid / h,
                        "depth_from_sag_h": d_sag,
                        "depth_from_frequency_h": d_f,
                        "offset_h": d_sag - mid / h,
                    }
                )
                print(support_row(rows[-1]), flush=True)
    finally:
        LAYERS = keep
    offsets = {
        f"{nu:g}": float(np.mean([r["offset_h"] for r in rows if r["nu"] == nu])) for nu in nus
    }
    return rows, offsets


def training_ring(R: float):
    """A training torus (not held out): the ring's tube (r = 0.05 m, 24 sections) on another
    major radius ``R``, pinned from its outer side x = −(R + r), the far side's outer 0.04 m
    measured."""
    r = 0.05
    return {
        "name": f"ring R={R:g}",
        "mesh": torus(R, r, sections=24),
        "thin": 2 * r,
        "length": 2 * (R + r),
        "end": ((-(R + r), 0.0, 0.0), (1.0, 0.0, 0.0)),
        "tip": fem.HalfSpace((R + r - 0.04, 0, 0), (-1, 0, 0)),
    }


def training_section(name: str, a: float, b: float, sections: int = 24):
    """A training bar (not held out) of elliptic section, semi-axes ``a`` (y) × ``b`` (z),
    0.5 m long, end face x = 0, tip x >= 0.458 m: a ``sections``-gon scaled."""
    L = 0.5
    m = trimesh.creation.cylinder(radius=1.0, height=L, sections=sections)
    m.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]))
    m.apply_translation([L / 2, 0, 0])
    m = trimesh.Trimesh(np.asarray(m.vertices, float) * (1.0, a, b), m.faces, process=True)
    return {
        "name": name,
        "mesh": m,
        "thin": 2 * min(a, b),
        "length": L,
        "end": ((0.0, 0.0, 0.0), (1.0, 0.0, 0.0)),
        "tip": fem.HalfSpace((L - 0.042, 0, 0), (-1, 0, 0)),
    }


#: Training cases of ``--cut-study`` (name, semi-axes y, z (m), polygon sides, spacing (m)):
#: curved cut-cell sections that are none of the held-out ones — the support study's elliptic
#: bar, a flatter ellipse, and round bars of other diameters than the held-out cylinder's
#: (0.12 m, 0.09 m), at 3.6-4.8 and at 6 across their thin axis.
CUT_TRAINING = (
    ("ellipse 0.06x0.04", 0.06, 0.04, 24, 0.02),
    ("ellipse 0.075x0.04", 0.075, 0.04, 24, 0.02),
    ("round d=0.12", 0.06, 0.06, 24, 0.025),
    ("round d=0.09", 0.045, 0.045, 24, 0.025),
    ("ellipse 0.06x0.04", 0.06, 0.04, 24, 0.08 / 6),
    ("round d=0.12", 0.06, 0.06, 24, 0.02),
)
#: Where cut_corrections.json lives (opsim.material.material.CUT_SECTION).
CUT_PATH = ROOT / "python/opsim/material/cut_corrections.json"


def cut_study(training=CUT_TRAINING, nus=(0.0, 0.2, 0.45), E=1e4, trial=0.5, done=()):
    """Identify the cut-cell section correction a(ν, across) (``opsim.material.material``,
    :func:`~opsim.material.material.cut_section_factor`) on training bars of curved section
    (:data:`CUT_TRAINING`; none held out): each lattice bar held by **one** pinned layer (the
    convention the box factors were identified in: it clamps on its centroid plane, so the
    error is the section's own and no support rule enters), K u = f, its tip sag against the
    FEM clamped there, with a = 0 and a = ``trial``. The sag error is taken linear in a, and
    at each ν a = p + q/across² minimises the sum of the squared corrected errors over the
    shapes (across: the thin axis in spacings). The frequency is reported, not fitted. Rows of
    ``done`` (an earlier run of the same code) are kept, not recomputed."""
    from opsim.material import material as mm

    global LAYERS
    keep, keep_a = LAYERS, mm.CUT_SECTION_A
    rows = list(done)
    have = {(r["shape"], round(r["h"], 9), r["nu"]) for r in rows}
    try:
        LAYERS = 1
        for name, a_y, b_z, sides, h in training:
            shape = training_section(name, a_y, b_z, sides)
            for nu in nus:
                if (name, round(h, 9), nu) in have:
                    continue
                res = {}
                for a in (0.0, trial):
                    mm.CUT_SECTION_A = a
                    res[a] = op_linear(shape, h, "lattice", E, nu, static=False)
                world, _ = op_body(shape, h, "lattice", E, nu)
                depth = support_plane(shape, h, world, nu, layers=1)[0]
                ref = fem_linear({**shape, "_clamp": _half_space(shape, depth)}, nu, h, (2, 3))
                f_fem = ref["f_E1"] * math.sqrt(E)
                es, ef = {}, {}
                for a, (op, (tx, tm)) in res.items():
                    es[a] = op["sag_hessian"] / (fem_sag_at(ref, tx, tm)[0] / E) - 1
                    ef[a] = op["frequency_hz"] / f_fem - 1
                V = np.asarray(world.masses) / RHO
                rows.append(
                    {
                        "shape": name,
                        "semi_axes": [a_y, b_z],
                        "h": h,
                        "across": 2 * min(a_y, b_z) / h,
                        "nu": nu,
                        "clamp_h": depth / h,
                        "cut_particles": int(np.sum(V < h**3 * (1 - 1e-9))),
                        "particles": int(V.size),
                        "trial_a": trial,
                        "sag_error": [es[0.0], es[trial]],
                        "frequency_error": [ef[0.0], ef[trial]],
                        "a_zero": -es[0.0] / ((es[trial] - es[0.0]) / trial),
                    }
                )
                print(cut_row(rows[-1]), flush=True)
    finally:
        LAYERS, mm.CUT_SECTION_A = keep, keep_a
    return rows, cut_fit(rows)


def cut_fit(rows) -> dict:
    """{ν: {"p", "q"}}: at each ν the a = p + q/across² that minimises Σ (e0 + s a)² over the
    rows (e0 the sag error at a = 0, s its slope in a)."""
    fit = {}
    for nu in sorted({r["nu"] for r in rows}):
        rs = [r for r in rows if r["nu"] == nu]
        e0 = np.array([r["sag_error"][0] for r in rs])
        sl = np.array([(r["sag_error"][1] - r["sag_error"][0]) / r["trial_a"] for r in rs])
        A = sl[:, None] * np.stack([np.ones(len(rs)), [1 / r["across"] ** 2 for r in rs]], 1)
        p, q = np.linalg.lstsq(A, -e0, rcond=None)[0]
        fit[f"{nu:g}"] = {"p": float(p), "q": float(q)}
    return fit


CUT_HEADER = (
    "| training shape | h (m) | across | ν | cut / all particles | sag err a = 0 | a = 0.5 "
    "| f err a = 0 | a = 0.5 | zero at a |\n| --- | --- | --- | --- | --- | --- | --- | --- "
    "| --- | --- |"
)


def cut_fit_row(nu: float, pq: dict) -> str:
    """One line of the fitted a(ν, across) = p + q/across², with its values at 4 and 6."""
    from opsim.material import material as mm

    a4, a6 = (mm.cut_section_a(nu, x) for x in (4.0, 6.0))
    return f"| {nu:g} | {pq['p']:+.3f} | {pq['q']:+.3f} | {a4:+.3f} | {a6:+.3f} |"


def cut_row(r: dict) -> str:
    e, f = r["sag_error"], r["frequency_error"]
    return (
        f"| {r['shape']} | {r['h']:g} | {r['across']:.1f} | {r['nu']:g} | "
        f"{r['cut_particles']} / {r['particles']} | {100 * e[0]:+.1f} % | {100 * e[1]:+.1f} % "
        f"| {100 * f[0]:+.1f} % | {100 * f[1]:+.1f} % | {r['a_zero']:+.3f} |"
    )


def rule_check(radii=(0.15, 0.3), nus=(0.2, 0.45), E=1e4, across=4):
    """The support rule on training tori (curved ends it was not fitted on): the lattice
    ring of major radius R, two layers pinned, K u = f, against the FEM clamped at
    :func:`support_depth` and at the layer rule's h."""
    rows = []
    for R in radii:
        shape = training_ring(R)
        h = shape["thin"] / across
        for nu in nus:
            op, (tip_x, tip_m) = op_linear(shape, h, "lattice", E, nu, static=False)
            world, _ = op_body(shape, h, "lattice", E, nu)
            depth = support_plane(shape, h, world, nu)[0]
            row = {"shape": shape["name"], "across": across, "nu": nu, "rule_depth_h": depth / h}
            for label, d in (("layer_rule", h), ("rule", depth)):
                ref = fem_linear({**shape, "_clamp": _half_space(shape, d)}, nu, h, (2, 3))
                row[f"{label}_sag_error"] = (
                    op["sag_hessian"] / (fem_sag_at(ref, tip_x, tip_m)[0] / E) - 1
                )
                row[f"{label}_frequency_error"] = (
                    op["frequency_hz"] / (ref["f_E1"] * math.sqrt(E)) - 1
                )
            rows.append(row)
            print(rule_check_row(row), flush=True)
    return rows


RULE_CHECK_HEADER = (
    "| training shape | across | ν | FEM at 1 h: sag err | f err | support_depth | sag err "
    "| f err |\n| --- | --- | --- | --- | --- | --- | --- | --- |"
)


def rule_check_row(r: dict) -> str:
    """One markdown row of :func:`rule_check` (docs/calibration.md "Held-out shapes")."""
    return (
        f"| {r['shape']} | {r['across']} | {r['nu']} | {100 * r['layer_rule_sag_error']:+.1f} % | "
        f"{100 * r['layer_rule_frequency_error']:+.1f} % | {r['rule_depth_h']:.3f} h | "
        f"{100 * r['rule_sag_error']:+.1f} % | {100 * r['rule_frequency_error']:+.1f} % |"
    )


SUPPORT_HEADER = (
    "| training shape | across | ν | 1 layer: sag err | f err | 2 layers, FEM at 0.5 / 0.75 / "
    "1 / 1.25 h: sag err | clamp from sag | from f | offset |\n"
    "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"
)


def support_row(r: dict) -> str:
    """One markdown row of :func:`support_study` (docs/calibration.md "Held-out shapes")."""
    e2 = " / ".join(f"{100 * v:+.1f}" for v in r["two_layer_sag_error"])
    return (
        f"| {r['shape']} | {r['across']} | {r['nu']} | {100 * r['one_layer_sag_error']:+.1f} % | "
        f"{100 * r['one_layer_frequency_error']:+.1f} % | {e2} % | "
        f"{r['depth_from_sag_h']:.3f} h | {r['depth_from_frequency_h']:.3f} h | "
        f"{r['offset_h']:+.3f} h |"
    )


def seed_scatter(case, seeds=range(6), depths=(0.75, 1.0), nu=0.2, E=1e4):
    """How much of a blue-noise body's error is its particular sampling: the body of ``case``
    (shape, across; training shapes: ``bar``, or ``cylinder:L`` — the held-out cylinder's
    section at another length L) sampled with ``seeds``, two layers pinned, K u = f, against
    the FEM clamped ``depths`` (spacings) from the end (solved once, probed at each sampling's
    tip particles)."""
    sname, across = case[:2]
    shape = _seed_shape(sname)
    h = shape["thin"] / across
    refs = {
        d: fem_linear({**shape, "_clamp": _half_space(shape, d * h)}, nu, h, (2, 3)) for d in depths
    }
    rows = []
    for seed in seeds:
        world = _seed_world(shape, h, seed, nu, E)
        x, m = np.asarray(world.rest_positions), np.asarray(world.masses)
        pinned = np.asarray(world.pinned, bool)
        tip = shape["tip"].rows(x)
        K = sp.csr_matrix(linear_stiffness(world))
        f = np.zeros((m.size, 3))
        f[:, 2] = -G_LIN * m
        u = solve_linear(K, f, pinned)
        sag = -float(np.sum(m[tip] * u[tip, 2]) / m[tip].sum())
        freq = _bending_frequency(K, m, pinned)
        row = {"shape": sname, "across": across, "nu": nu, "seed": int(seed)}
        for d in depths:
            row[f"sag_error_{d:g}h"] = sag / (fem_sag_at(refs[d], x[tip], m[tip])[0] / E) - 1
            row[f"frequency_error_{d:g}h"] = freq / (refs[d]["f_E1"] * math.sqrt(E)) - 1
        row["lloyd_steps"] = sampling_module.LLOYD_STEPS
        rows.append(row)
        print(seed_row(row), flush=True)
    return rows


def _seed_shape(sname: str):
    """The training shape of ``--seed-scatter`` / ``--seed-diagnosis``."""
    if sname.startswith("cylinder:"):
        L = float(sname.split(":")[1])
        m = trimesh.creation.cylinder(radius=0.05, height=L, sections=16)
        m.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]))
        m.apply_translation([L / 2, 0, 0])
        return {
            **cylinder_shape(),
            "mesh": m,
            "length": L,
            "tip": fem.HalfSpace((L - 0.042, 0, 0), (-1, 0, 0)),
        }
    return TRAINING_SHAPES[sname]()


def _seed_world(shape, h, seed, nu, E, pinned=True):
    """One blue-noise sampling (``seed``) of ``shape`` at spacing ``h`` with the material, in a
    physical world: two layers pinned as in the held-out table, or nothing (``pinned=False``)."""
    body = opsim.Body.from_mesh(
        shape["mesh"],
        spacing=h,
        sampling="blue-noise",
        oriented=False,
        group_radius=1.5 * h,
        seed=int(seed),
    )
    if pinned:
        body.pin(support(shape, h)[0])
    opsim.Material(E, nu, RHO).attach(body)
    world = opsim.World(integrator="physical", dt=1 / 60)
    world.add_body(body)
    return world


def seed_diagnosis(case, seeds=range(6), nu=0.2, E=1e4):
    """Where the blue-noise seed scatter comes from (no FEM: the reference is the same for
    every sampling of one shape, so the scatter of the OP's own sag is the scatter of its
    error). For each sampling of ``case``: the tip sag (K u = f, two layers pinned, as
    :func:`seed_scatter`); the body's bending stiffness without any support, the energy of
    pure bending u_x = −κ x z with free lateral components over the continuum's ½ E κ² ∫ z² dV
    (as :func:`bending_split`); where its
    pinned block clamps (:func:`support_depth`); the fewest particles in a slab h thick along
    the axis; and the tip sag of a cantilever whose compliance is that of the free span alone,
    sag_beam = w L'^4 / (8 EI_eff) with the clamp at the support depth, so that sag/sag_beam is
    the part the supports and the load's distribution add."""
    sname, across = case[:2]
    shape = _seed_shape(sname)
    h = shape["thin"] / across
    z2 = _section_z2(shape["mesh"])
    rows = []
    for seed in seeds:
        world = _seed_world(shape, h, seed, nu, E)
        x, m = np.asarray(world.rest_positions), np.asarray(world.masses)
        pinned = np.asarray(world.pinned, bool)
        tip = shape["tip"].rows(x)
        K = linear_stiffness(world)
        f = np.zeros((m.size, 3))
        f[:, 2] = -G_LIN * m
        u = solve_linear(sp.csr_matrix(K), f, pinned)
        sag = -float(np.sum(m[tip] * u[tip, 2]) / m[tip].sum())
        # pure bending of the free body (no support: the same sampling, nothing pinned)
        wf = _seed_world(shape, h, seed, nu, E, pinned=False)
        K = linear_stiffness(wf)
        xc = np.asarray(wf.rest_positions) - np.asarray(wf.rest_positions).mean(axis=0)
        ax = np.zeros(K.shape[0], bool)
        ax[0::3] = True
        ub = np.zeros(K.shape[0])
        ub[ax] = -xc[:, 0] * xc[:, 2]
        ub[~ax] = -np.linalg.lstsq(K[np.ix_(~ax, ~ax)], K[np.ix_(~ax, ax)] @ ub[ax], rcond=1e-10)[0]
        bend = 0.5 * ub @ K @ ub / (0.5 * z2) / E
        depth = support_depth(shape, h, x, m, pinned, nu)
        counts = np.histogram(x[:, 0], bins=np.arange(0.0, shape["length"] + 1e-9, h))[0]
        w = RHO * G_LIN * float(shape["mesh"].volume) / shape["length"]
        Lf = shape["length"] - depth
        sag_beam = w * Lf**4 / (8 * E * bend * z2 / shape["length"])
        rows.append(
            {
                "shape": sname,
                "across": across,
                "nu": nu,
                "seed": int(seed),
                "sag": sag,
                "bending_ratio": float(bend),
                "support_depth_h": depth / h,
                "pinned_mass_fraction": float(m[pinned].sum() / m.sum()),
                "min_slab_particles": int(counts.min()),
                "particles": int(m.size),
                "sag_over_free_span_beam": sag / sag_beam,
            }
        )
        print(seed_diagnosis_row(rows[-1]), flush=True)
    return rows


SEED_DIAGNOSIS_HEADER = (
    "| shape | seed | OP sag (m) | free bending / continuum | clamp | fewest per slab | pinned mass "
    "| sag / free-span beam |\n| --- | --- | --- | --- | --- | --- | --- | --- |"
)


def seed_diagnosis_row(r: dict) -> str:
    """One markdown row of :func:`seed_diagnosis`."""
    return (
        f"| {r['shape']} | {r['seed']} | {r['sag']:.4e} | {r['bending_ratio']:.3f} | "
        f"{r['support_depth_h']:.3f} h | {r['min_slab_particles']} | "
        f"{100 * r['pinned_mass_fraction']:.1f} % | {r['sag_over_free_span_beam']:.3f} |"
    )


def seed_row(r: dict) -> str:
    """One markdown row of :func:`seed_scatter` (docs/calibration.md "Held-out shapes")."""
    errs = " | ".join(
        f"{100 * r[f'sag_error_{d:g}h']:+.1f} % | {100 * r[f'frequency_error_{d:g}h']:+.1f} %"
        for d in (0.75, 1.0)
    )
    return f"| {r['shape']} | {r['across']} | {r.get('lloyd_steps', 1)} | {r['seed']} | {errs} |"


# ------------------------------------------------------------------ bending split
def _section_z2(mesh) -> float:
    """∫ z² dV of the solid about its centroid (m⁵), from the mesh's inertia tensor."""
    inertia = np.asarray(mesh.moment_inertia, float)  # about the centre of mass, density 1
    return float(0.5 * (inertia[0, 0] + inertia[1, 1] - inertia[2, 2]))


def _untrimmed_fit_amplification(shape, h, sampling="lattice"):
    """(groups, groups whose full one-sided quadratic centre fit exceeds the common bound
    ``formulation.MAX_AMPLIFICATION`` — those refitted with fewer quadratic terms — and the
    largest such amplification) of the lattice body of ``shape`` at spacing ``h``."""
    from opsim.material import formulation as fm
    from opsim.material import material as mm

    body = opsim.Body.from_mesh(
        shape["mesh"], spacing=h, sampling=sampling, oriented=False, group_radius=1.5 * h
    )
    w, hd = mm._scratch(body)
    geom = mm._geometry(w, hd)
    J = fm.interior_moment(1.5 * h, h, RHO * h**3)
    _, _, bt, okt, _ = fm._batched_fits(geom, np.arange(len(geom.centre)))
    amp = np.sum(bt * bt, axis=(1, 2)) * J / float(np.median(geom.masses))
    over = okt & (amp > fm.MAX_AMPLIFICATION)
    return len(geom.centre), int(over.sum()), float(amp[okt].max())


def bending_split(cases=(("bar", 4), ("cylinder", 4), ("cylinder", 6)), nus=(0.2, 0.45)):
    """Which part of the energy carries the lattice cylinder's ν-dependent miss? For each body
    (lattice, c = 1) the OP's energy under an imposed axial field — pure bending
    u_x = −κ x z, or a uniform stretch u_x = ε x — with the lateral components free (the
    minimum over them, from the dense Hessian K), against the continuum's with free lateral
    surfaces, ½ E κ² ∫ z² dV and ½ E ε² V (uniaxial stress: exact for a prism with free
    ends). Run twice, with the volume term (c_λ = 1) and without it (c_λ = 1e-9: the springs
    and completion alone, a ν = 0 solid of modulus 2μ), which splits the OP's stiffness into a
    shear part (against 2μ) and the volume term's share (against E − 2μ, the share λ adds
    when the lateral contraction is free). No FEM, no supports: the reference is exact."""
    rows = []
    for case in cases:
        sname, across = case[:2]
        sampling = case[2] if len(case) > 2 else "lattice"
        shape = SHAPES[sname]()
        h = shape["thin"] / across
        z2, vol = _section_z2(shape["mesh"]), float(shape["mesh"].volume)
        n_groups, n_trim, amp_max = _untrimmed_fit_amplification(shape, h, sampling)
        print(
            f"  {sname} {sampling} {across} across: {n_trim} of {n_groups} centre fits above "
            "the bound "
            f"(largest amplification {amp_max:.2g})",
            flush=True,
        )
        for nu in nus:
            E = 1e4
            mu = E / (2 * (1 + nu))
            ratios = {}
            for label, corr in (("with", (1.0, 1.0)), ("without", (1.0, 1e-9))):
                body = opsim.Body.from_mesh(
                    shape["mesh"],
                    spacing=h,
                    sampling=sampling,
                    oriented=False,
                    group_radius=1.5 * h,
                )
                opsim.Material(E, nu, RHO, corrections=corr).attach(body)
                world = opsim.World(integrator="physical", dt=1 / 60)
                world.add_body(body)
                x = np.asarray(world.rest_positions)
                xc = x - x.mean(axis=0)
                K = linear_stiffness(world)
                fixed = np.zeros(K.shape[0], bool)
                fixed[0::3] = True
                Kff, Kfp = K[np.ix_(~fixed, ~fixed)], K[np.ix_(~fixed, fixed)]
                for mode, ux, cont in (
                    ("bending", -xc[:, 0] * xc[:, 2], 0.5 * z2),
                    ("stretch", xc[:, 0], 0.5 * vol),
                ):
                    u = np.zeros(K.shape[0])
                    u[0::3] = ux
                    # the free lateral field: min over u_y, u_z (rigid modes by least squares)
                    u[~fixed] = -np.linalg.lstsq(Kff, Kfp @ ux, rcond=1e-10)[0]
                    ratios[(label, mode)] = 0.5 * u @ K @ u / cont  # modulus seen (Pa)
            for mode in ("bending", "stretch"):
                e_with, e_without = ratios[("with", mode)], ratios[("without", mode)]
                rows.append(
                    {
                        "shape": sname,
                        "sampling": sampling,
                        "across": across,
                        "nu": nu,
                        "mode": mode,
                        "total": e_with / E,
                        "shear_part": e_without / (2 * mu),
                        "volume_share": (e_with - e_without) / (E - 2 * mu),
                        "groups": n_groups,
                        "fits_above_bound": n_trim,
                        "largest_fit_amplification": amp_max,
                    }
                )
                print(bending_row(rows[-1]), flush=True)
    return rows


BENDING_HEADER = (
    "| shape | across | ν | field | OP / continuum | shear part | volume share |\n"
    "| --- | --- | --- | --- | --- | --- | --- |"
)


def bending_row(r: dict) -> str:
    """One markdown row of :func:`bending_split` (``--bending-split``, docs/calibration.md)."""
    sampling = r.get("sampling", "lattice")
    name = r["shape"] if sampling == "lattice" else f"{r['shape']} ({sampling})"
    return (
        f"| {name} | {r['across']} | {r['nu']} | {r['mode']} | {r['total']:.3f} | "
        f"{r['shear_part']:.3f} | {r['volume_share']:.3f} |"
    )


# ------------------------------------------------------------------ driver
def cases(quick: bool):
    """(shape, sampling, particles across the thinnest part)."""
    if quick:
        return [("bar", "lattice", 4), ("cylinder", "lattice", 4)]
    return [
        ("bar", "lattice", 4),
        ("cylinder", "lattice", 4),
        ("cylinder", "lattice", 6),
        ("cylinder", "blue-noise", 4),
        ("cylinder", "blue-noise", 6),
        ("bracket", "lattice", 4),
        ("ring", "lattice", 4),
    ]


CLIP = 30.0  # % : the plot's range


def plot(rows, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharex=True)
    markers = {"bar": "D", "cylinder": "o", "bracket": "s", "ring": "^"}
    colours = {(1e4, 0.2): "C0", (1e4, 0.45): "C1", (1e6, 0.2): "C2", (1e6, 0.45): "C3"}
    for r in rows:
        filled = r["sampling"] == "lattice"
        shift = {"bar": -0.45, "cylinder": -0.25, "bracket": 0.0, "ring": 0.25}[r["shape"]]
        x = r["across"] + shift + (0.06 if r["E"] > 1e5 else -0.06) + (0.03 if r["nu"] > 0.3 else 0)
        kw = dict(
            marker=markers[r["shape"]],
            color=colours[(r["E"], r["nu"])],
            mfc=colours[(r["E"], r["nu"])] if filled else "none",
            ls="none",
        )
        for ax, err in zip(axes, (r["sag_error"], r["frequency_error"])):
            y = 100 * err
            if abs(y) > CLIP:  # off the scale: drawn at the edge, value written beside it
                ax.annotate(
                    f"{y:+.0f} %",
                    (x, math.copysign(CLIP, y)),
                    fontsize=6,
                    xytext=(4, 0),
                    textcoords="offset points",
                    va="center",
                )
                y = math.copysign(CLIP, y)
            ax.plot(x, y, **kw)
    for ax, name in zip(axes, ("static sag", "first frequency")):
        ax.set_ylim(-CLIP * 1.05, CLIP * 1.05)
        ax.axhspan(-10, 10, color="0.9", zorder=0)
        ax.axhspan(-5, 5, color="0.8", zorder=0)
        ax.axhline(0, color="k", lw=0.5)
        ax.set_xlabel("particles across the thinnest part")
        ax.set_ylabel(f"{name}: OP / FEM − 1 (%)")
    from matplotlib.lines import Line2D

    handles = [Line2D([], [], marker=m, ls="none", color="k", label=s) for s, m in markers.items()]
    handles += [
        Line2D([], [], marker="o", ls="none", color=c, label=f"E={E:g}, ν={nu}")
        for (E, nu), c in colours.items()
    ]
    handles.append(Line2D([], [], marker="o", ls="none", color="k", mfc="none", label="blue noise"))
    axes[1].legend(handles=handles, fontsize=7, loc="best")
    fig.suptitle(
        "Held-out shapes: OP (Material on mesh bodies) against FEM of the mesh's solid "
        "(2 pinned layers, FEM clamped at support_depth)"
    )
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)


def _clamp_text(r: dict) -> str:
    d = r.get("clamp_depth_h")
    return "1 h" if d is None else f"{d:.3f} h"


def markdown(data: dict) -> str:
    """The docs/calibration.md tables from a results JSON."""
    lines = [
        "| shape | sampling | across | N | E (Pa) | ν | FEM clamped at | FEM sag (m) | sag err "
        "| from | K u = f err | FEM f (Hz) | f err | ≤ target |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in data["rows"]:
        if "sag_error" not in r:
            lines.append(
                f"| {r['shape']} | {r['sampling']} | {r['across']} | | {r['E']:.0e} | "
                f"{r['nu']} | | failed: {r['error']} | | | | | | |"
            )
            continue
        lines.append(
            f"| {r['shape']} | {r['sampling']} | {r['across']} | {r['particles']} | "
            f"{r['E']:.0e} | {r['nu']} | {_clamp_text(r)} | {r['fem_sag']:.3e} | "
            f"{100 * r['sag_error']:+.1f} % | "
            f"{r['sag_source']} | {100 * r['sag_error_hessian']:+.1f} % | "
            f"{r['fem_frequency_hz']:.3g} | "
            f"{100 * r['frequency_error']:+.1f} % | {'yes' if r['within_target'] else 'no'} |"
        )
    lines += [
        "",
        "| shape | h (m) | ν | clamped at | ℓ (m) | elements | DOFs | sag·E (m Pa) | f/√E "
        "| change |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for f in data["fem"]:
        for lv in f["levels"]:
            ch = lv.get("change")
            lines.append(
                f"| {f['shape']} | {f.get('h', float('nan')):.4f} | {f['nu']} | "
                f"{_clamp_text(f)} | "
                f"{lv['edge_length']:.4f} | {lv['elements']} | "
                f"{lv['dofs']} | {lv['sag']:.4e} | {lv['frequency_hz']:.4e} | "
                + ("" if ch is None else f"{100 * ch:.2f} %")
                + " |"
            )
    tw = data.get("twist")
    if tw:
        lines += [
            "",
            "| twist (°) | FEM torque (N m) | FEM / linear FEM | OP torque (N m) | OP / linear OP "
            "| torque err | FEM axial force (N) | OP axial force (N) | FEM Newton its "
            "| OP converged |",
            "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
        ]
        if "fem_linear_torque_per_rad" in tw:
            lines.append(
                f"| linear (per rad) | {tw['fem_linear_torque_per_rad']:.4g} | 1 | "
                f"{tw['op_linear_torque_per_rad']:.4g} | 1 | "
                f"{100 * tw['linear_torque_error']:+.1f} % | | | | |"
            )
        for r in tw["rows"]:
            th = math.radians(r["angle_deg"])
            op_lin = (
                f"{r['op_torque'] / (tw['op_linear_torque_per_rad'] * th):.3f}"
                if "op_linear_torque_per_rad" in tw
                else ""
            )
            if "fem_torque" not in r:
                lines.append(
                    f"| {r['angle_deg']:.0f} | FEM failed | | {r['op_torque']:.4g} | {op_lin} "
                    f"| | | {r.get('op_axial_force', float('nan')):.3g} | | {r['op_converged']} |"
                )
                continue
            fem_lin = (
                f"{r['fem_torque'] / r['linear_fem_torque']:.3f}"
                if "linear_fem_torque" in r
                else ""
            )
            lines.append(
                f"| {r['angle_deg']:.0f} | {r['fem_torque']:.4g} | {fem_lin} | "
                f"{r['op_torque']:.4g} | {op_lin} | {100 * r['torque_error']:+.1f} % | "
                f"{r.get('fem_axial_force', float('nan')):.3g} | "
                f"{r.get('op_axial_force', float('nan')):.3g} | "
                f"{r.get('fem_newton_iterations', '')} | {r['op_converged']} |"
            )
    big = data.get("large_deformation")
    if big:
        lines += [
            "",
            "| g (m/s²) | FEM sag / L | OP sag / L | sag err | FEM shortening / L "
            "| OP shortening / L | OP converged |",
            "| --- | --- | --- | --- | --- | --- | --- |",
        ]
        for r in big["rows"]:
            lines.append(
                f"| {r['g']:.3g} | {r['fem_sag_fraction']:.3f} | {r['op_sag_fraction']:.3f} | "
                f"{100 * r['sag_error']:+.1f} % | {r['fem_shortening_fraction']:.4f} | "
                f"{r['op_shortening_fraction']:.4f} | {r['op_converged']} |"
            )
    return "\n".join(lines)


def markdown_compact(data: dict) -> str:
    """One line per case at E = 1e4 (the errors do not depend on E): for the cross-checks."""
    lines = [
        "| shape | sampling | across | ν | sag err (K u = f) | f err |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for r in data["rows"]:
        if "sag_error" in r and r["E"] < 1e5:
            lines.append(
                f"| {r['shape']} | {r['sampling']} | {r['across']} | {r['nu']} | "
                f"{100 * r['sag_error_hessian']:+.1f} % | {100 * r['frequency_error']:+.1f} % |"
            )
    return "\n".join(lines)


def markdown_compare(before: dict, after: dict) -> str:
    """Before → after, one line per case at E = 1e4 (the errors do not depend on E): sag (the
    quoted estimator) and first frequency, the FEM's clamp plane of each."""
    lines = [
        "| case | ν | clamp before | clamp after | sag before | sag after | f before | f after |",
        "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    old = {
        (r["shape"], r["sampling"], r["across"], r["nu"]): r
        for r in before["rows"]
        if "sag_error" in r and r["E"] < 1e5
    }
    for r in after["rows"]:
        if "sag_error" not in r or r["E"] >= 1e5:
            continue
        b = old.get((r["shape"], r["sampling"], r["across"], r["nu"]))
        if b is None:
            continue
        lines.append(
            f"| {r['shape']}, {r['sampling']}, {r['across']} | {r['nu']} | {_clamp_text(b)} | "
            f"{_clamp_text(r)} | {100 * b['sag_error']:+.1f} % | {100 * r['sag_error']:+.1f} % | "
            f"{100 * b['frequency_error']:+.1f} % | {100 * r['frequency_error']:+.1f} % |"
        )
    return "\n".join(lines)


def _git(*args) -> str:
    try:
        return subprocess.run(
            ["git", *args], capture_output=True, text=True, cwd=ROOT
        ).stdout.strip()
    except OSError:
        return ""


def main(argv=None) -> int:
    global LAYERS, CORRECTIONS
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--quick",
        action="store_true",
        help="lattice cylinder at 4 across, E = 1e4, no engine static solve, no large deformation",
    )
    ap.add_argument("--no-plot", action="store_true")
    ap.add_argument(
        "--layers",
        type=int,
        default=LAYERS,
        help=f"particle layers pinned at the support (default {LAYERS}; clamp_depth says where "
        "the FEM is clamped)",
    )
    ap.add_argument(
        "--no-static", action="store_true", help="K u = f only (no engine static solve)"
    )
    ap.add_argument(
        "--corrections",
        type=float,
        nargs=2,
        metavar=("C_MU", "C_LAM"),
        help="Material(corrections=...) instead of the identified factors",
    )
    ap.add_argument("--no-large", action="store_true", help="skip the large-deformation part")
    ap.add_argument(
        "--cut-amplification",
        type=float,
        default=None,
        metavar="A",
        help="experimental: the fit-amplification bound of the groups centred on cut cells "
        "(opsim.material.formulation.CUT_MAX_AMPLIFICATION; default: the common bound, 100)",
    )
    ap.add_argument(
        "--volume-fit",
        choices=("frame", "centre"),
        default=None,
        help="the cut-cell groups' volume fit (opsim.material.formulation.VOLUME_FIT; default "
        "frame: principal axes, no square of a truncated direction; centre: the completion's "
        "trimmed centre fit, the default before)",
    )
    ap.add_argument(
        "--volume-normal-fraction",
        type=float,
        default=None,
        metavar="F",
        help="with the frame volume fit: a principal direction whose moment is below F J counts "
        "as truncated (formulation.VOLUME_NORMAL_FRACTION; default 1/3)",
    )
    ap.add_argument(
        "--irregular-frame",
        action="store_true",
        help="experimental: the frame volume fit on a blue-noise body's surface groups too "
        "(opsim.material.material.IRREGULAR_FRAME)",
    )
    ap.add_argument(
        "--out",
        default=None,
        help="results JSON (default benchmarks/results/validate_shapes.json; with --quick "
        "validate_shapes_quick.json and no plot, so that the quoted results stay)",
    )
    ap.add_argument("--plot", default=str(ROOT / "docs/img/validate_shapes.png"))
    ap.add_argument(
        "--twist-only",
        action="store_true",
        help="run the large-twist comparison only and add it to --out",
    )
    ap.add_argument("--replot", action="store_true", help="redraw the plot from --out and exit")
    ap.add_argument(
        "--clamp-study",
        action="store_true",
        help="where a pinned end block clamps (control bar, 1-3 layers; ~1 min) and exit",
    )
    ap.add_argument(
        "--table", action="store_true", help="print the markdown tables of --out and exit"
    )
    ap.add_argument("--compact", action="store_true", help="with --table: one line per case")
    ap.add_argument(
        "--compare",
        default=None,
        metavar="BEFORE_JSON",
        help="with --table: before (that JSON) -> after (--out), one line per case",
    )
    ap.add_argument(
        "--bending-split",
        action="store_true",
        help="split the lattice bodies' bending and stretch stiffness into the springs' and the "
        "volume term's parts (no FEM; ~4 min) into validate_shapes_bending[_cutA].json and exit",
    )
    ap.add_argument(
        "--clamp-sweep",
        default=None,
        metavar="SHAPE:ACROSS:SAMPLING",
        help="the OP body against the FEM clamped 0.5-1.25 h from the end (K u = f, nu = 0.2) "
        "into validate_shapes_clamp_sweep.json and exit",
    )
    ap.add_argument(
        "--support-study",
        action="store_true",
        help="identify where a block of two pinned layers clamps (clamp_offset) on the training "
        "shapes (SUPPORT_TRAINING; K u = f, ~10 min) into validate_shapes_support.json and exit",
    )
    ap.add_argument(
        "--cut-study",
        action="store_true",
        help="identify the cut-cell section correction a(nu) on training bars of curved "
        "section (CUT_TRAINING; one pinned layer, K u = f) into "
        "python/opsim/material/cut_corrections.json and exit (with --table: print its tables)",
    )
    ap.add_argument(
        "--rule-check",
        action="store_true",
        help="the support rule on two training tori (R = 0.15, 0.3 m; K u = f) into "
        "validate_shapes_rule_check.json and exit",
    )
    ap.add_argument(
        "--seed-scatter",
        default=None,
        metavar="SHAPE:ACROSS",
        help="blue-noise sampling scatter on a training shape (bar:4, or cylinder:L:4 — the "
        "held-out section at length L), six seeds, into validate_shapes_seeds.json and exit",
    )
    ap.add_argument(
        "--seed-diagnosis",
        default=None,
        metavar="SHAPE:ACROSS",
        help="where the blue-noise seed scatter comes from (no FEM) into "
        "validate_shapes_seed_diagnosis.json and exit",
    )
    ap.add_argument(
        "--seed-diagnosis-table",
        action="store_true",
        help="print the table of validate_shapes_seed_diagnosis.json and exit",
    )
    ap.add_argument(
        "--lloyd-steps",
        type=int,
        default=None,
        metavar="N",
        help="experimental: Lloyd steps of the blue-noise sampling "
        "(opsim.geometry.sampling.LLOYD_STEPS; default 1); with --seed-scatter the rows go to "
        "validate_shapes_seeds_lloydN.json",
    )
    ap.add_argument(
        "--split-cases",
        default="bar:4,cylinder:4,cylinder:6",
        help="with --bending-split: shape:across[:sampling] (default bar:4,cylinder:4,cylinder:6)",
    )
    args = ap.parse_args(argv)
    if args.layers < 1:
        ap.error("--layers: must be >= 1")
    LAYERS = args.layers
    if args.out is None:
        name = "validate_shapes_quick.json" if args.quick else "validate_shapes.json"
        args.out = str(ROOT / "benchmarks/results" / name)
    # a quick run never redraws the quoted plot, whatever --out is
    args.no_plot = args.no_plot or args.quick
    CORRECTIONS = tuple(args.corrections) if args.corrections else None
    if args.cut_amplification is not None:
        from opsim.material import formulation

        formulation.CUT_MAX_AMPLIFICATION = float(args.cut_amplification)
    from opsim.material import formulation as fm_
    from opsim.material import material as mm_

    if args.volume_fit is not None:
        fm_.VOLUME_FIT = args.volume_fit
    mm_.IRREGULAR_FRAME = bool(args.irregular_frame)
    if args.volume_normal_fraction is not None:
        fm_.VOLUME_NORMAL_FRACTION = float(args.volume_normal_fraction)
    if args.lloyd_steps is not None:
        if args.lloyd_steps < 1:
            ap.error("--lloyd-steps: must be >= 1")
        sampling_module.LLOYD_STEPS = int(args.lloyd_steps)
    if args.table and args.cut_study:  # the identification's tables, from cut_corrections.json
        data = json.loads(CUT_PATH.read_text())
        print(CUT_HEADER)
        for r in data["rows"]:
            print(cut_row(r))
        print("\n| ν | p | q | a at 4 across | a at 6 across |\n| --- | --- | --- | --- | --- |")
        for nu, pq in data["fit"].items():
            print(cut_fit_row(float(nu), pq))
        return 0
    if args.table:
        data = json.loads(Path(args.out).read_text())
        if args.compare:
            print(markdown_compare(json.loads(Path(args.compare).read_text()), data))
            return 0
        print(markdown_compact(data) if args.compact else markdown(data))
        return 0
    if args.bending_split:
        print(BENDING_HEADER)
        t0 = time.perf_counter()
        split_cases = tuple(
            (c.split(":")[0], int(c.split(":")[1]), *c.split(":")[2:3])
            for c in args.split_cases.split(",")
        )
        rows = bending_split(split_cases)
        name = "validate_shapes_bending"
        if args.cut_amplification is not None:
            name += f"_cut{args.cut_amplification:g}"
        if args.volume_fit is not None:
            name += f"_{args.volume_fit}"
        if args.irregular_frame:
            name += "_irregular"
        if args.volume_normal_fraction is not None:
            name += f"_normal{args.volume_normal_fraction:g}"
        path = ROOT / "benchmarks/results" / f"{name}.json"
        path.write_text(
            json.dumps(
                {
                    "commit": _git("rev-parse", "--short", "HEAD"),
                    "seconds": time.perf_counter() - t0,
                    "cut_amplification": args.cut_amplification,
                    "volume_fit": fm_.VOLUME_FIT,
                    "irregular_frame": bool(args.irregular_frame),
                    "volume_normal_fraction": fm_.VOLUME_NORMAL_FRACTION,
                    "rows": rows,
                },
                indent=1,
            )
        )
        print(f"wrote {path}")
        return 0
    if args.clamp_sweep:
        sname, across, sampling = args.clamp_sweep.split(":")
        print("| shape | sampling | across | FEM clamped at | sag err (K u = f) | f err |")
        print("| --- | --- | --- | --- | --- | --- |")
        rows = clamp_sweep((sname, int(across), sampling))
        path = ROOT / "benchmarks/results/validate_shapes_clamp_sweep.json"
        old = json.loads(path.read_text()) if path.exists() else {"rows": []}
        keep = [
            r
            for r in old["rows"]
            if (r["shape"], r["sampling"], r["across"]) != (sname, sampling, int(across))
        ]
        path.write_text(
            json.dumps(
                {"commit": _git("rev-parse", "--short", "HEAD"), "rows": keep + rows}, indent=1
            )
        )
        print(f"wrote {path}")
        return 0
    if args.seed_diagnosis:
        parts = args.seed_diagnosis.split(":")
        case = (":".join(parts[:-1]), int(parts[-1]))
        print(SEED_DIAGNOSIS_HEADER)
        rows = seed_diagnosis(case)
        path = ROOT / "benchmarks/results/validate_shapes_seed_diagnosis.json"
        old = json.loads(path.read_text()) if path.exists() else {"rows": []}
        keep = [r for r in old["rows"] if (r["shape"], r["across"]) != case]
        path.write_text(
            json.dumps(
                {"commit": _git("rev-parse", "--short", "HEAD"), "rows": keep + rows}, indent=1
            )
        )
        print(f"wrote {path}")
        return 0
    if args.seed_diagnosis_table:
        path = ROOT / "benchmarks/results/validate_shapes_seed_diagnosis.json"
        print(SEED_DIAGNOSIS_HEADER)
        for r in json.loads(path.read_text())["rows"]:
            print(seed_diagnosis_row(r))
        return 0
    if args.cut_study:
        print(CUT_HEADER)
        t0 = time.perf_counter()
        old = json.loads(CUT_PATH.read_text()) if CUT_PATH.exists() else {}
        rows, fit = cut_study(done=old.get("rows", ()))
        CUT_PATH.write_text(
            json.dumps(
                {
                    "commit": _git("rev-parse", "--short", "HEAD"),
                    "seconds": time.perf_counter() - t0 + old.get("seconds", 0.0),
                    "method": cut_study.__doc__,
                    "training": [list(t) for t in CUT_TRAINING],
                    "across_range": [
                        min(r["across"] for r in rows),
                        max(r["across"] for r in rows),
                    ],
                    "fit": fit,
                    "rows": rows,
                },
                indent=1,
            )
            + "\n"
        )
        from opsim.material import material as mm

        mm.CUT_SECTION = json.loads(CUT_PATH.read_text())
        print("| ν | p | q | a at 4 across | a at 6 across |\n| --- | --- | --- | --- | --- |")
        for nu, pq in fit.items():
            print(cut_fit_row(float(nu), pq))
        print(f"wrote {CUT_PATH}")
        return 0
    if args.support_study:
        print(SUPPORT_HEADER)
        t0 = time.perf_counter()
        rows, offsets = support_study()
        SUPPORT_RULE_PATH.write_text(
            json.dumps(
                {
                    "commit": _git("rev-parse", "--short", "HEAD"),
                    "seconds": time.perf_counter() - t0,
                    "method": support_study.__doc__,
                    "training": [list(t) for t in SUPPORT_TRAINING],
                    "offset_h": offsets,
                    "rows": rows,
                },
                indent=1,
            )
        )
        print(f"offsets (h): {offsets}; wrote {SUPPORT_RULE_PATH}")
        return 0
    if args.rule_check:
        print(RULE_CHECK_HEADER)
        t0 = time.perf_counter()
        rows = rule_check()
        path = ROOT / "benchmarks/results/validate_shapes_rule_check.json"
        path.write_text(
            json.dumps(
                {
                    "commit": _git("rev-parse", "--short", "HEAD"),
                    "seconds": time.perf_counter() - t0,
                    "rows": rows,
                },
                indent=1,
            )
        )
        print(f"wrote {path} ({time.perf_counter() - t0:.0f} s)")
        return 0
    if args.seed_scatter:
        parts = args.seed_scatter.split(":")
        case = (":".join(parts[:-1]), int(parts[-1]))
        print(
            "| shape | across | Lloyd steps | seed | sag err (FEM at 0.75 h) | f err "
            "| sag err (FEM at 1 h) | f err |"
        )
        print("| --- | --- | --- | --- | --- | --- | --- | --- |")
        rows = seed_scatter(case)
        suffix = "" if args.lloyd_steps is None else f"_lloyd{args.lloyd_steps}"
        path = ROOT / f"benchmarks/results/validate_shapes_seeds{suffix}.json"
        old = json.loads(path.read_text()) if path.exists() else {"rows": []}
        keep = [r for r in old["rows"] if (r["shape"], r["across"]) != case]
        path.write_text(
            json.dumps(
                {"commit": _git("rev-parse", "--short", "HEAD"), "rows": keep + rows}, indent=1
            )
        )
        print(f"wrote {path}")
        return 0
    if args.clamp_study:
        print(
            "| pinned layers | FEM clamped at | depth | sag err (probed) | sag err (region "
            "average) | f err |"
        )
        print("| --- | --- | --- | --- | --- | --- |")
        clamp_study()
        return 0
    if args.replot:
        rows = json.loads(Path(args.out).read_text())["rows"]
        plot([r for r in rows if "sag_error" in r], Path(args.plot))
        print(f"wrote {args.plot}")
        return 0
    if args.twist_only:
        data = json.loads(Path(args.out).read_text())
        shape = cylinder_shape()
        t0 = time.perf_counter()
        data["twist"] = large_twist(shape, shape["thin"] / 4, 1e4, 0.2)
        data["twist"]["seconds"] = time.perf_counter() - t0
        data["twist"]["commit"] = _git("rev-parse", "--short", "HEAD")
        Path(args.out).write_text(json.dumps(data, indent=1))
        table = markdown({"rows": [], "fem": [], "twist": data["twist"]}).splitlines()
        start = next(i for i, line in enumerate(table) if line.startswith("| twist"))
        print("\n".join(table[start:]))
        print(f"wrote the twist into {args.out} ({data['twist']['seconds']:.0f} s)")
        return 0
    t_start = time.perf_counter()
    commit = _git("rev-parse", "--short", "HEAD")
    branch = _git("rev-parse", "--abbrev-ref", "HEAD")
    shapes = {k: f() for k, f in SHAPES.items()}
    fem_ref: dict = {}
    rows = []
    print(
        f"{'shape':9} {'sampling':10} {'across':>6} {'N':>5} {'E':>6} {'nu':>5} "
        f"{'sag err':>8} {'(K u=f)':>8} {'f err':>7} {'static':>7}",
        flush=True,
    )
    for sname, sampling, across in cases(args.quick):
        shape = shapes[sname]
        h = shape["thin"] / across
        keys = {}
        for nu in (0.2, 0.45):
            # the FEM is clamped where this body's pinned block clamps (support_depth)
            world, _ = op_body(shape, h, sampling, 1e4, nu)
            depth, clamp = support_plane(shape, h, world, nu)
            keys[nu] = (sname, nu, h, round(depth / h, 6))
            if keys[nu] not in fem_ref:
                fem_ref[keys[nu]] = fem_linear({**shape, "_clamp": clamp}, nu, h)
                fem_ref[keys[nu]]["clamp_depth_h"] = depth / h
        for E, nu in MATERIALS:
            if args.quick and E > 1e5:
                continue
            ref = fem_ref[keys[nu]]
            try:
                # the engine's static solve at E = 1e4 only (linear: the same sag × E at 1e6,
                # which the K u = f column shows), none with --quick or --no-static
                static = not (args.quick or args.no_static) and E < 1e5
                op, (tip_x, tip_m) = op_linear(shape, h, sampling, E, nu, static=static)
            except (ValueError, RuntimeError) as exc:
                rows.append(
                    dict(shape=sname, sampling=sampling, across=across, E=E, nu=nu, error=str(exc))
                )
                print(f"{sname:9} {sampling:10} {across:6d} failed: {exc}", flush=True)
                continue
            sag_e1, probe_change = fem_sag_at(ref, tip_x, tip_m)
            sag_fem, f_fem = sag_e1 / E, ref["f_E1"] * math.sqrt(E)
            use_static = bool(op.get("static_converged"))
            sag_op = op["sag_static"] if use_static else op["sag_hessian"]
            row = dict(
                shape=sname,
                sampling=sampling,
                across=across,
                h=h,
                E=E,
                nu=nu,
                fem_sag=sag_fem,
                fem_sag_region=ref["sag_E1"] / E,
                fem_sag_probe_change=probe_change,
                fem_frequency_hz=f_fem,
                clamp_depth_h=ref["clamp_depth_h"],
                op_sag=sag_op,
                op_frequency_hz=op["frequency_hz"],
                sag_error=sag_op / sag_fem - 1,
                sag_source="solve_static" if use_static else "K u = f",
                sag_error_hessian=op["sag_hessian"] / sag_fem - 1,
                frequency_error=op["frequency_hz"] / f_fem - 1,
                target=0.05 if across >= 4 else 0.10,
                **{k: v for k, v in op.items() if k not in ("frequency_hz",)},
            )
            row["within_target"] = bool(
                abs(row["sag_error"]) <= row["target"]
                and abs(row["frequency_error"]) <= row["target"]
            )
            rows.append(row)
            print(
                f"{sname:9} {sampling:10} {across:6d} {op['particles']:5d} {E:6.0e} {nu:5.2f} "
                f"{row['sag_error']:+8.1%} {row['sag_error_hessian']:+8.1%} "
                f"{row['frequency_error']:+7.1%} "
                f"{'conv' if use_static else ('NOT' if 'sag_static' in op else '-'):>7}",
                flush=True,
            )
    large = None
    if not (args.no_large or args.quick):
        shape = shapes["cylinder"]
        large = large_deformation(shape, shape["thin"] / 4, 1e4, 0.2)
        # the twist (109 s here) runs with --twist-only, which adds it to this JSON
    out = {
        "commit": commit,
        "branch": branch,
        "machine": platform.platform(),
        "quick": bool(args.quick),
        "seconds": time.perf_counter() - t_start,
        "layers": LAYERS,
        "corrections": CORRECTIONS,
        "cut_amplification": args.cut_amplification,
        "volume_fit": fm_.VOLUME_FIT,
        "irregular_frame": bool(args.irregular_frame),
        "fem": [
            {"shape": s, "nu": nu, **{k: v for k, v in ref.items() if not k.startswith("_")}}
            for (s, nu, *_), ref in fem_ref.items()
        ],
        "rows": rows,
        "large_deformation": large,
    }
    path = Path(args.out)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, indent=1))
    print(f"wrote {path} ({out['seconds']:.0f} s)")
    if not args.no_plot:
        plot([r for r in rows if "sag_error" in r], Path(args.plot))
        print(f"wrote {args.plot}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
