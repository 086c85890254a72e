"""opsim.Material on mesh bodies: a round cantilever (radius 0.05 m, length 0.5 m, E = 1e5 Pa,
ρ = 1000 kg/m³, first layer pinned, gravity g/100 so that the tip sags 2 % of the length)
sampled as a lattice (h = r/3, 19-member groups) with and without cut cells and as blue
noise (groups of 2 h), against Timoshenko beam theory (Cowper's κ for a circle).

Usage: PYTHONPATH=python .venv/bin/python benchmarks/material_any_body.py [--held-out]
Prints the table of docs/calibration.md, "Any body"; ``--held-out`` also the errors against
FEM of the 24×4×4 and 12×4×4 boxes at ν = 0 and 0.45 (19 members; a few minutes) ("add" includes computing the terms twice:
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


def run(sampling, nu, radius, cut=True, corrections=None, oriented=False):
    h = R / 3
    mat = opsim.Material(E=E, nu=nu, density=RHO, corrections=corrections)
    kw = {"cut": cut, "oriented": oriented} if sampling == "lattice" else {}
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
    for label, sampling, radius, cut, corr, ori in (
        ("lattice, cut cells, 1.5 h", "lattice", 1.5, True, None, False),
        ("lattice, cut cells, 1.5 h, c = 1", "lattice", 1.5, True, (1.0, 1.0), False),
        ("lattice, cut cells, 1.5 h, oriented", "lattice", 1.5, True, None, True),
        ("lattice, whole cells (before), 1.5 h", "lattice", 1.5, False, None, False),
        ("blue noise, 2 h", "blue-noise", 2.0, True, None, False),
        ("blue noise, 1.5 h", "blue-noise", 1.5, True, None, False),
    ):
        for nu in (0.2, 0.45):
            body, res, sag, h, ta, ts, info = run(sampling, nu, radius, cut, corr, ori)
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
    amplification()


def amplification():
    """How much the one-sided quadratic centre fit amplifies the members' motion on the
    blue-noise cylinder's groups (1.5 h), before the bound: Σ|b|² J / m."""
    from opsim.material import formulation as fm
    from opsim.material import material as mm

    h = R / 3
    mat = opsim.Material(E=E, nu=0.3, density=RHO)
    body = mat.body_mesh(cylinder(), spacing=h, sampling="blue-noise")
    g = mm._geometry(*mm._scratch(body))
    _, _, bt, ok, n = fm._batched_fits(g, np.arange(body.n))
    J = fm.interior_moment(1.5 * h, h, RHO * h**3)
    m = float(np.median(body.masses))
    a = np.array([fm.amplification(bt[i, : n[i]], J, m) for i in np.nonzero(ok)[0]])
    print(
        f"blue-noise cylinder (1.5 h, {n.min()}-{n.max()} members, median {np.median(n):.0f}): "
        f"centre-fit amplification median {np.median(a):.0f}, 90th percentile "
        f"{np.percentile(a, 90):.0f}, max {a.max():.2g}"
    )


def held_out():
    """OP (through opsim.Material) against FEM P2 on two boxes, ν = 0 and 0.45."""
    from opsim.calibration import study

    for counts in ((24, 4, 4), (12, 4, 4)):
        for nu in (0.0, 0.45):
            case = {
                "E": 1e5,
                "nu": nu,
                "density": 1000.0,
                "counts": counts,
                "spacing": 0.01,
                "group_radius": 0.015,
            }
            err = study.evaluate_case(case)["error"]
            print(
                "x".join(map(str, counts)), f"ν = {nu}:", {k: f"{v:+.2%}" for k, v in err.items()}
            )


if __name__ == "__main__":
    import sys

    main()
    if "--held-out" in sys.argv:
        held_out()
