"""Benchmark and verification tables of the FEM reference (opsim.fem).

Measures, on this machine:

* static cantilever solve time against DOFs (P2 tetrahedra), direct (SuperLU) against iterative
  (pyamg smoothed-aggregation CG, Jacobi CG) solvers, for a slender beam (L/h ≈ 20) and a thick
  block (L/h = 5, where the direct solver's fill-in grows fastest);
* modal analysis (6 lowest modes) time against DOFs, ARPACK shift-invert (direct LU) against
  AMG-preconditioned LOBPCG;
* the 20,000-DOF quadratic cantilever static solve (target: under 5 s);
* the locking table (P1/P2 tetrahedra, Q1/Q2 hexahedra) and the verification errors against
  beam theory quoted in docs/fem.md.

Prints tables and writes ``benchmarks/results/fem.json``. ``--quick`` runs the small cases only.

Usage::

    .venv/bin/python benchmarks/bench_fem.py [--quick] [--out benchmarks/results/fem.json]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import time
from pathlib import Path

import numpy as np

from opsim import fem
from opsim.fem import theory

E, NU, RHO = 1.0e6, 0.3, 1000.0


def _static(L, b, h, res, solver, repeat=1):
    best = None
    for _ in range(repeat):
        t0 = time.perf_counter()
        try:
            r = fem.cantilever(L, b, h, E=E, nu=NU, density=RHO, resolution=res, solver=solver)
        except fem.ConvergenceError as exc:
            return {
                "analysis": "static",
                "solver": solver,
                "resolution": res,
                "dofs": fem.FemModel(
                    fem.BoxDomain(L, b, h, resolution=res), fem.Material(E, NU, RHO)
                ).ndofs,
                "total_seconds": time.perf_counter() - t0,
                "converged": False,
                "error": str(exc),
            }
        if best is None or r.solve_seconds < best.solve_seconds:
            best = r
    t = best.theory["timoshenko"]
    return {
        "analysis": "static",
        "solver": solver,
        "length": L,
        "width": b,
        "height": h,
        "resolution": res,
        "dofs": best.dofs,
        "total_seconds": best.solve_seconds,
        "assemble_seconds": best.assemble_seconds,
        "linear_solve_seconds": best.linear_solve_seconds,
        "tip_deflection": best.tip_deflection,
        "fem_over_timoshenko": best.tip_deflection / t,
        "converged": True,
    }


def _modal(L, b, h, res, solver, n=6):
    dom = fem.BoxDomain(L, b, h, resolution=res)
    mat = fem.Material(E, NU, RHO)
    t0 = time.perf_counter()
    model = fem.FemModel(dom, mat)
    model.stiffness()
    model.mass()
    t_asm = time.perf_counter() - t0
    try:
        m = fem.solve_modal(dom, mat, n, model=model, solver=solver)
    except fem.ConvergenceError as exc:
        return {
            "analysis": "modal",
            "solver": solver,
            "resolution": res,
            "dofs": model.ndofs,
            "converged": False,
            "error": str(exc),
        }
    f_eb = theory.cantilever_frequencies_hz(L, b, h, E, RHO)[0]
    return {
        "analysis": "modal",
        "solver": solver,
        "modes": n,
        "resolution": res,
        "dofs": m.dofs,
        "assemble_seconds": t_asm,
        "eigen_seconds": m.solve_seconds,
        "total_seconds": t_asm + m.solve_seconds,
        "frequencies_hz": m.frequencies_hz.tolist(),
        "f1_over_euler_bernoulli": float(m.frequencies_hz[0] / f_eb),
        "converged": True,
    }


def _locking():
    rows = []
    L, b, h = 1.0, 0.05, 0.05
    eb = theory.euler_bernoulli_deflection(L, b, h, E, tip_force=1e-3)
    f_eb = theory.cantilever_frequencies_hz(L, b, h, E, RHO)[0]
    for cell, order, resolutions in (
        ("tet", 1, (1, 2, 4)),
        ("tet", 2, (1, 2)),
        ("hex", 1, (1, 2, 4)),
        ("hex", 2, (1,)),
    ):
        for res in resolutions:
            r = fem.cantilever(
                L,
                b,
                h,
                E=E,
                nu=0.0,
                density=RHO,
                tip_force=1e-3,
                order=order,
                cell=cell,
                resolution=res,
                modes=1,
            )
            rows.append(
                {
                    "cell": cell,
                    "order": order,
                    "resolution": res,
                    "dofs": r.dofs,
                    "deflection_over_euler_bernoulli": r.tip_deflection / eb,
                    "f1_over_euler_bernoulli": r.frequencies_hz[0] / f_eb,
                    "seconds": r.solve_seconds,
                }
            )
    return rows


def _verification():
    out = {}
    # slender, nu = 0, L/h = 20
    r = fem.cantilever(1.0, 0.05, 0.05, E=E, nu=0.0, density=0.0, tip_force=1e-3, resolution=2)
    out["slender_tip_load_vs_euler_bernoulli"] = r.tip_deflection / r.theory["euler_bernoulli"] - 1
    out["slender_tip_load_vs_timoshenko"] = r.tip_deflection / r.theory["timoshenko"] - 1
    g = fem.cantilever(1.0, 0.05, 0.05, E=E, nu=0.0, density=RHO, resolution=2)
    out["slender_gravity_vs_euler_bernoulli"] = g.tip_deflection / g.theory["euler_bernoulli"] - 1
    out["slender_gravity_vs_timoshenko"] = g.tip_deflection / g.theory["timoshenko"] - 1
    # thick, L/h = 3
    for res in (2, 3, 4):
        t = fem.cantilever(0.3, 0.1, 0.1, E=E, nu=0.0, density=0.0, tip_force=1.0, resolution=res)
        out[f"thick_L/h=3_res{res}_vs_timoshenko"] = t.tip_deflection / t.theory["timoshenko"] - 1
        out[f"thick_L/h=3_res{res}_vs_euler_bernoulli"] = (
            t.tip_deflection / t.theory["euler_bernoulli"] - 1
        )
    t3 = fem.cantilever(0.3, 0.1, 0.1, E=E, nu=0.3, density=0.0, tip_force=1.0, resolution=3)
    out["thick_L/h=3_nu0.3_res3_vs_timoshenko"] = t3.tip_deflection / t3.theory["timoshenko"] - 1
    # convergence, L/h = 4, nu = 0
    seq = [
        fem.cantilever(
            0.4, 0.1, 0.1, E=E, nu=0.0, density=0.0, tip_force=1.0, resolution=n
        ).tip_deflection
        for n in (1, 2, 4)
    ]
    out["convergence_P2_observed_order_1_2_4"] = math.log2((seq[1] - seq[0]) / (seq[2] - seq[1]))
    out["convergence_P2_deflections"] = seq
    # frequency
    m = fem.cantilever(1.0, 0.1, 0.05, E=E, nu=0.0, density=RHO, resolution=1, modes=2)
    f_eb = m.theory["bending_frequencies_hz_z"][0]
    out["f1_res1_vs_euler_bernoulli"] = m.frequencies_hz[0] / f_eb - 1
    m2 = fem.cantilever(1.0, 0.1, 0.05, E=E, nu=0.0, density=RHO, resolution=2, modes=1)
    out["f1_res2_vs_euler_bernoulli"] = m2.frequencies_hz[0] / f_eb - 1
    # Neo-Hookean
    inertia = 0.1 * 0.1**3 / 12
    for alpha in (1e-3, 1.0):
        F = alpha * E * inertia
        lin = fem.cantilever(1.0, 0.1, 0.1, E=E, nu=0.0, density=0.0, tip_force=F, resolution=1)
        nl = fem.cantilever(
            1.0,
            0.1,
            0.1,
            E=E,
            nu=0.0,
            density=0.0,
            tip_force=F,
            resolution=1,
            nonlinear=True,
            load_steps=4,
        )
        el = theory.elastica_tip_load(alpha)[0]
        out[f"neo_hookean_alpha={alpha:g}"] = {
            "linear": lin.tip_deflection,
            "neo_hookean": nl.tip_deflection,
            "elastica": el,
            "neo_hookean_over_linear": nl.tip_deflection / lin.tip_deflection,
            "neo_hookean_over_elastica": nl.tip_deflection / el,
            "newton_iterations": nl.newton_iterations,
            "seconds": nl.solve_seconds,
        }
    for s in (1.5, 0.7):
        st = fem.stretch(0.1, 0.02, 0.02, E=E, nu=0.3, strain=s - 1, resolution=1, nonlinear=True)
        out[f"neo_hookean_uniaxial_stretch={s}"] = {
            "nominal_stress": st.nominal_stress,
            "theory": st.theory["nominal_stress"],
            "linear": E * (s - 1),
            "relative_error": st.nominal_stress / st.theory["nominal_stress"] - 1,
        }
    # patch test and torsion
    p = fem.stretch(0.1, 0.03, 0.02, E=E, nu=0.3, strain=1e-3, resolution=2)
    out["patch_test_lateral_strain_error"] = abs(p.lateral_strain_y + 0.3e-3) / 1e-3
    for res in (2, 3, 4):
        tw = fem.twist(0.2, 0.02, 0.02, E=E, nu=0.3, angle=0.01, resolution=res)
        out[f"torsion_res{res}_GJ_over_saint_venant"] = tw.torsional_stiffness / tw.theory["GJ"]
    return out


def _table(rows, cols):
    widths = [max(len(c), *(len(_fmt(r.get(c))) for r in rows)) for c in cols]
    line = "  ".join(c.rjust(w) for c, w in zip(cols, widths))
    print(line)
    print("-" * len(line))
    for r in rows:
        print("  ".join(_fmt(r.get(c)).rjust(w) for c, w in zip(cols, widths)))
    print()


def _fmt(v):
    if isinstance(v, float):
        return f"{v:.4g}"
    return "" if v is None else str(v)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small cases only")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "fem.json"))
    args = ap.parse_args(argv)
    t_start = time.perf_counter()

    static = []
    slender = [(1, ("direct", "amg", "cg")), (2, ("direct", "amg", "cg"))]
    thick = [(2, ("direct", "amg"))]
    if not args.quick:
        slender += [(3, ("direct", "amg", "cg")), (4, ("direct", "amg"))]
        thick += [(3, ("direct", "amg")), (4, ("direct", "amg")), (5, ("direct", "amg"))]
    for res, solvers in slender:
        for s in solvers:
            static.append({"shape": "slender L/h=20", **_static(1.0, 0.05, 0.05, res, s)})
    for res, solvers in thick:
        for s in solvers:
            static.append({"shape": "block L/h=5", **_static(0.5, 0.1, 0.1, res, s)})
    print("static cantilever (gravity, P2 tetrahedra, nu = 0.3)")
    _table(
        static,
        [
            "shape",
            "resolution",
            "dofs",
            "solver",
            "converged",
            "total_seconds",
            "assemble_seconds",
            "linear_solve_seconds",
            "fem_over_timoshenko",
        ],
    )

    target = _static(1.0, 0.045, 0.045, 3, "direct", repeat=3)
    target["under_5_seconds"] = bool(target["total_seconds"] < 5.0)
    print(
        f"20,000-DOF target: {target['dofs']} DOFs, {target['total_seconds']:.3f} s total "
        f"(best of 3; assembly {target['assemble_seconds']:.3f} s, SuperLU "
        f"{target['linear_solve_seconds']:.3f} s) -> under 5 s: {target['under_5_seconds']}\n"
    )

    modal = []
    for res in (1, 2) if args.quick else (1, 2, 3):
        for s in ("direct", "amg"):
            modal.append(_modal(1.0, 0.05, 0.05, res, s))
    print("modal cantilever (6 lowest modes, P2 tetrahedra, slender L/h=20)")
    _table(
        modal,
        [
            "resolution",
            "dofs",
            "solver",
            "converged",
            "total_seconds",
            "assemble_seconds",
            "eigen_seconds",
            "f1_over_euler_bernoulli",
        ],
    )

    locking = _locking()
    print("locking: slender cantilever L/h=20, nu=0, tip load (ratio to Euler-Bernoulli)")
    _table(
        locking,
        [
            "cell",
            "order",
            "resolution",
            "dofs",
            "deflection_over_euler_bernoulli",
            "f1_over_euler_bernoulli",
            "seconds",
        ],
    )

    verification = _verification()
    print("verification")
    for k, v in verification.items():
        print(f"  {k}: {json.dumps(v) if not isinstance(v, float) else f'{v:.3e}'}")

    data = {
        "machine": {
            "platform": platform.platform(),
            "python": platform.python_version(),
            "cpus": os.cpu_count(),
            "numpy": np.__version__,
        },
        "material": {"E": E, "nu": NU, "density": RHO},
        "static": static,
        "target_20k": target,
        "modal": modal,
        "locking": locking,
        "verification": verification,
        "quick": bool(args.quick),
        "benchmark_seconds": time.perf_counter() - t_start,
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(data, indent=2) + "\n")
    print(f"\nwrote {out} ({data['benchmark_seconds']:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
