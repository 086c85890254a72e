"""opsim.Material on mesh bodies: a round cantilever (radius 0.05 m, length 0.5 m, E = 1e5 Pa,
ρ = 1000 kg/m³, first layer pinned, gravity g/100 so that the tip sags 2 % of the length)
sampled as a lattice (h = r/3, 19-member groups) with and without cut cells and as blue
noise (groups of 2 h), against Timoshenko beam theory (Cowper's κ for a circle).

Usage: PYTHONPATH=python .venv/bin/python benchmarks/material_any_body.py
Prints the table of docs/calibration.md, "Any body" ("add" includes computing the terms twice:
once for the table's counts, once in add_body).
"""

import math
import time
import warnings

import numpy as np
import trimesh

import opsim

R, L, E, RHO, G = 0.05, 0.5, 1e5, 1000.0, 0.0981


def cylinder():
    m = trimesh.creation.cylinder(radius=R, height=L, sections=64)
    m.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]))
    m.apply_translation([L / 2, 0, 0])
    return m


def timoshenko(nu, h):
    """Tip sag, clamp at x = h/2 (the pinned layer's centre), read at x = L − h/2."""
    A, II = math.pi * R**2, math.pi * R**4 / 4
    q = RHO * G * A
    ell, x = L - h / 2, L - h
    eb = q * x * x * (6 * ell**2 - 4 * ell * x + x * x) / (24 * E * II)
    kappa = 6 * (1 + nu) / (7 + 6 * nu)
    return eb, eb + q * (ell * x - x * x / 2) / (kappa * E / (2 * (1 + nu)) * A)


def run(sampling, nu, radius, cut=True, corrections=None):
    h = R / 3
    mat = opsim.Material(E=E, nu=nu, density=RHO, corrections=corrections)
    kw = {"cut": cut} if sampling == "lattice" else {}
    body = mat.body_mesh(cylinder(), spacing=h, sampling=sampling, group_radius=radius * h, **kw)
    body.pin(lambda p: p[:, 0] < 0.75 * h)
    w = opsim.World(integrator="physical", dt=1 / 60, gravity=(0.0, 0.0, -G))
    t0 = time.perf_counter()
    info = mat.terms(w, body).info
    w.add_body(body)
    t_add = time.perf_counter() - t0
    t0 = time.perf_counter()
    res = w.solve_static(tol=1e-6, max_iterations=5000)
    t_solve = time.perf_counter() - t0
    x0 = body.positions
    tip = x0[:, 0] > x0[:, 0].max() - 0.75 * h
    sag = -np.average(w.positions[tip, 2] - x0[tip, 2], weights=body.masses[tip])
    return body, res, sag, h, t_add, t_solve, info


def main():
    warnings.simplefilter("ignore", UserWarning)
    print(
        "| sampling | ν | particles | mass / ρV | sag (mm) | vs Timoshenko | vs Euler–Bernoulli "
        "| iterations | linear-fit / no-term groups | add (s) | solve (s) |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    V = math.pi * R**2 * L
    for label, sampling, radius, cut, corr in (
        ("lattice, cut cells, 1.5 h", "lattice", 1.5, True, None),
        ("lattice, cut cells, 1.5 h, c = 1", "lattice", 1.5, True, (1.0, 1.0)),
        ("lattice, whole cells (before), 1.5 h", "lattice", 1.5, False, None),
        ("blue noise, 2 h", "blue-noise", 2.0, True, None),
        ("blue noise, 1.5 h", "blue-noise", 1.5, True, None),
    ):
        for nu in (0.2, 0.45):
            body, res, sag, h, ta, ts, info = run(sampling, nu, radius, cut, corr)
            eb, tim = timoshenko(nu, h)
            print(
                f"| {label} | {nu:.2f} | {body.n} | {body.mass / (RHO * V):.3f} | "
                f"{sag * 1e3:.3f} | {sag / tim - 1:+.1%} | {sag / eb - 1:+.1%} | "
                f"{res.iterations}{'' if res.converged else ' (not converged)'} | "
                f"{info['linear_fit_groups']} / {info['flat_groups']} | {ta:.2f} | {ts:.1f} |",
                flush=True,
            )
    print(
        f"Timoshenko: ν = 0.2 {timoshenko(0.2, R / 3)[1] * 1e3:.3f} mm, "
        f"ν = 0.45 {timoshenko(0.45, R / 3)[1] * 1e3:.3f} mm"
    )


if __name__ == "__main__":
    main()
