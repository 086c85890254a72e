"""Convergence of the physical solver's static solve: iterations to 1% of the converged sag.

Cantilevers of n_x × n × n particles (spacing 0.1 m, the x < 0.1 m layer pinned) under gravity,
7- or 27-member implicit groups, stiffness k. Each global step / acceleration pair of
``World.solve_static`` runs from the rest shape; the tip's mean position is recorded after every
iteration. Reported: iterations until the tip sag stays within 1% (and 1e-6) of the converged
value (from the direct solve with Anderson acceleration at tol 1e-9), iterations to the residual
tolerance, and milliseconds per iteration. Writes ``benchmarks/results/physical.json``.

    python benchmarks/bench_physical.py [--max-iterations 5000] [--threads 0]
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

METHODS = [
    ("direct", "anderson"),
    ("direct", "none"),
    ("jacobi", "anderson"),
    ("jacobi", "chebyshev"),
    ("jacobi", "none"),
    ("gauss-seidel", "none"),
]
CASES = [  # (counts, group radius / h, members, k)
    ((20, 4, 4), 1.01, 7, 5e5),
    ((20, 4, 4), 1.75, 27, 1e5),
    ((30, 6, 6), 1.01, 7, 5e5),
    ((30, 6, 6), 1.75, 27, 1e5),
]


def body(counts, radius, k):
    b = opsim.Body.box(
        spacing=0.1, counts=counts, group_radius=radius * 0.1, oriented=False, stiffness_k=k
    )
    return b.pin(lambda p: p[:, 0] < 0.1)


def first_within(sags, ref, rel):
    ok = np.abs(sags - ref) <= rel * abs(ref)
    if not ok[-1]:
        return None
    bad = np.where(~ok)[0]
    return 0 if bad.size == 0 else int(bad[-1] + 1)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--max-iterations", type=int, default=5000)
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--chebyshev-rho", type=float, default=0.999)
    ap.add_argument("--out", default="benchmarks/results/physical.json")
    args = ap.parse_args(argv)
    results = []
    hdr = (
        f"{'bar':>9} {'grp':>3} {'solver':>12} {'accel':>9} {'it→1%':>6} {'it→1e-6':>7} "
        f"{'it→tol':>6} {'ms/it':>6}  sag (mm)"
    )
    print(hdr)
    print("-" * len(hdr))
    for counts, radius, members, k in CASES:
        b = body(counts, radius, k)
        x = b.positions[:, 0]
        tip = np.where(x > x.max() - 1e-9)[0]
        z0 = b.positions[tip, 2].mean()
        ref_w = opsim.World(integrator="physical", threads=args.threads)
        ref_w.add_body(b)
        ref = ref_w.solve_static(tol=1e-9, max_iterations=3000)
        sag_ref = z0 - ref_w.positions[tip, 2].mean()
        for solver, accel in METHODS:
            w = opsim.World(integrator="physical", threads=args.threads)
            w.add_body(b)
            t0 = time.perf_counter()
            r = w.solve_static(
                max_iterations=args.max_iterations,
                tol=1e-9,
                solver=solver,
                acceleration=accel,
                chebyshev_rho=args.chebyshev_rho,
                probe=tip,
            )
            dt = time.perf_counter() - t0
            sags = z0 - r.probe_history[:, 2]
            n1 = first_within(sags, sag_ref, 0.01)
            n6 = first_within(sags, sag_ref, 1e-6)
            row = dict(
                counts=list(counts),
                members=members,
                k=k,
                solver=solver,
                acceleration=accel,
                iterations_to_1pct=n1,
                iterations_to_1e6=n6,
                iterations_to_tol=r.iterations if r.converged else None,
                iterations_run=r.iterations,
                final_residual=r.residual,
                ms_per_iteration=1e3 * dt / max(r.iterations, 1),
                sag=float(sags[-1]),
                converged_sag=float(sag_ref),
                reference_iterations=ref.iterations,
            )
            results.append(row)

            def f(v):
                return f">{args.max_iterations}" if v is None else str(v)

            print(
                f"{'×'.join(map(str, counts)):>9} {members:>3} {solver:>12} {accel:>9} "
                f"{f(n1):>6} {f(n6):>7} {f(row['iterations_to_tol']):>6} "
                f"{row['ms_per_iteration']:>6.2f}  {row['sag'] * 1e3:.3f}"
            )
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    meta = dict(
        machine=platform.machine(),
        python=platform.python_version(),
        cpus=os.cpu_count(),
        threads=args.threads,
        max_iterations=args.max_iterations,
        chebyshev_rho=args.chebyshev_rho,
    )
    out.write_text(json.dumps(dict(meta=meta, results=results), indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
