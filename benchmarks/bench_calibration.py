"""OP through opsim.Material against FEM on the same solid: accuracy and time to solution.

For the fitting bar (24×4×4 particles, h = 1 cm, E = 1e5 Pa, ν = 0.25, ρ = 1000 kg/m³):

* OP static sag: the engine's static solve (physical solver, direct global step with
  Anderson), stopped at a relative residual of 1e-3 — the loosest tolerance whose sag is
  still within 5 % of converged FEM (checked below); the body build (group rest data, surface
  completion, volume terms) is timed separately;
* OP first frequency: free vibration with the physical integrator (64 steps per period,
  20 iterations per step, 3 periods) and the damped-cosine estimator;
* FEM: quadratic tetrahedra, static gravity solve and modal solve at 2, 4 and 8 elements
  across (4 is the reference of the calibration, within 0.13 % of 8).

Medians of ``--repeats`` runs in one process; prints a table and writes
``benchmarks/results/calibration_speed.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import numpy as np

import opsim
from opsim import fem
from opsim.calibration import op_side as ms
from opsim.calibration.fem_side import _probe
from opsim.calibration.specimen import Specimen

OUT = Path(__file__).resolve().parent / "results" / "calibration_speed.json"


def median_time(fn, repeats):
    ts, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts)), out


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--E", type=float, default=1e5)
    p.add_argument("--nu", type=float, default=0.25)
    a = p.parse_args()
    spec = Specimen((24, 4, 4), 0.01)
    E, nu, rho, g = a.E, a.nu, 1000.0, 1e-3
    mat = opsim.Material(E, nu, rho)
    tip = spec.layer(-1)
    x = spec.positions()

    # ---- FEM
    fem_rows = []
    for res in (2, 4, 8):
        dom = spec.fem_domain("cantilever", res)

        def run_fem(dom=dom):
            r = fem.cantilever(
                E=E, nu=nu, density=rho, load="gravity", gravity=g, domain=dom, modes=1
            )
            return float(-_probe(r.solution, x[tip])[:, 2].mean()), r.frequencies_hz[0], r

        reps = a.repeats if res < 8 else 1
        t, (d, f, r) = median_time(run_fem, reps)
        fem_rows.append(
            {
                "resolution": res,
                "dofs": r.dofs,
                "seconds": t,
                "deflection": d,
                "frequency_hz": f,
                "static_seconds": r.linear_solve_seconds + r.assemble_seconds,
                "modal_seconds": r.modal_seconds,
            }
        )
        print(f"FEM res {res}: {r.dofs} dofs, {t:.2f} s, sag {d:.6e} m, f {f:.4f} Hz")
    ref = next(r for r in fem_rows if r["resolution"] == 4)

    # ---- OP static
    def build():
        return ms.build_world(spec, mat, gravity=0.0)

    t_build, (world, _) = median_time(build, a.repeats)
    x0 = world.positions
    op_rows = []
    for tol in (1e-2, 1e-3, 1e-6):

        def solve(tol=tol):
            world.positions = x0
            world.gravity = (0.0, 0.0, -g)
            r = world.solve_static(tol=tol, max_iterations=5000)
            return r, float(-(world.positions - x0)[tip, 2].mean())

        t, (r, d) = median_time(solve, a.repeats)
        err = d / ref["deflection"] - 1
        op_rows.append(
            {
                "tol": tol,
                "seconds": t,
                "iterations": r.iterations,
                "deflection": d,
                "error_vs_fem": err,
            }
        )
        print(
            f"OP static tol {tol:g}: {t * 1e3:.1f} ms, {r.iterations} it, sag {d:.6e} m, "
            f"error {100 * err:+.2f} %"
        )
    world.positions = x0
    world.gravity = (0.0, 0.0, 0.0)

    # ---- OP frequency by free vibration
    f_guess = ref["frequency_hz"]

    def vib():
        w, _ = build()
        return ms.free_vibration(w, spec, g=g, f_guess=f_guess, periods=3.0)

    t_vib, v = median_time(vib, 1)
    f_err = v["f_model"] / ref["frequency_hz"] - 1
    print(
        f"OP free vibration: {t_vib:.2f} s ({v['steps']} steps), f {v['f_model']:.4f} Hz "
        f"(discrete {v['f_discrete']:.4f}), error {100 * f_err:+.2f} %"
    )

    pick = next(r for r in op_rows if r["tol"] == 1e-3)
    conv = fem_rows[-1]  # 8 elements across: the converged reference
    for r in fem_rows:
        r["sag_vs_converged"] = r["deflection"] / conv["deflection"] - 1
        r["static_speedup_of_op"] = r["static_seconds"] / pick["seconds"]
        r["static_speedup_of_op_with_build"] = r["static_seconds"] / (pick["seconds"] + t_build)
    summary = {
        "machine": f"{platform.machine()} {platform.processor()} ({os.cpu_count()} cores)",
        "specimen": spec.to_dict(),
        "material": {"E": E, "nu": nu, "density": rho},
        "fem": fem_rows,
        "op_build_seconds": t_build,
        "op_static": op_rows,
        "op_static_sag_vs_converged_fem": pick["deflection"] / conv["deflection"] - 1,
        "op_vibration": {
            "seconds": t_vib,
            "f_model": v["f_model"],
            "f_discrete": v["f_discrete"],
            "steps": v["steps"],
            "dt": v["dt"],
            "error_vs_fem": f_err,
        },
    }
    print(
        f"OP static (tol 1e-3): {pick['seconds'] * 1e3:.1f} ms + build {t_build * 1e3:.0f} ms; "
        f"sag {100 * summary['op_static_sag_vs_converged_fem']:+.2f} % vs FEM at 8 across"
    )
    for r in fem_rows:
        print(
            f"  FEM {r['resolution']} across: static {r['static_seconds']:.2f} s "
            f"(sag {100 * r['sag_vs_converged']:+.2f} % vs 8 across): OP is "
            f"{r['static_speedup_of_op']:.1f}x faster "
            f"({r['static_speedup_of_op_with_build']:.1f}x with the build)"
        )
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(json.dumps(summary, indent=1) + "\n")
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
