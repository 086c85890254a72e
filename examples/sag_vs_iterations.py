"""Static sag of a cantilever against the iteration count: plain OP vs the physical solver.

A 1.6 m × 0.3 m × 0.3 m bar of 16 × 3 × 3 particles (spacing 0.1 m, 27-member groups), its
x < 0.1 m layer pinned, settles under gravity (dt = 1/60 s, damping 6/s) with n iterations per
step. Plain OP (stiffness α = 1) converges to the rest shape as n grows, so its sag is a
function of n; the physical solver (stiffness k = 3e5 1/s², direct global step) settles to the
static equilibrium of the spring-frame energy for every n, which ``World.solve_static`` also
gives directly.

    python examples/sag_vs_iterations.py [--out docs/img/sag_vs_iterations.png]

Prints a table and, last, ``physical sag spread: <relative spread over n>``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

import opsim

ITERATIONS = (1, 2, 5, 10, 20, 50, 100, 200)
K = 3e5


def cantilever() -> opsim.Body:
    b = opsim.Body.box(spacing=0.1, counts=(16, 3, 3), stiffness_k=K, oriented=False)
    return b.pin(lambda p: p[:, 0] < 0.1)


def tip_sag(world, body) -> float:
    x = body.positions[:, 0]
    tip = x > x.max() - 1e-9
    return float((body.positions[tip, 2] - world.positions[tip, 2]).mean())


def settle(world, body, max_steps=6000) -> tuple[float, int]:
    last = np.nan
    for s in range(max_steps // 10):
        world.step(10)
        v = tip_sag(world, body)
        if abs(v - last) < 1e-7 * abs(v):
            return v, 10 * (s + 1)
        last = v
    return tip_sag(world, body), max_steps


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="docs/img/sag_vs_iterations.png")
    ap.add_argument("--json", default="out/sag_vs_iterations.json")
    args = ap.parse_args(argv)
    body = cantilever()
    static = opsim.World(integrator="physical")
    static.add_body(body)
    rep = static.solve_static(tol=1e-9)
    s_static = tip_sag(static, body)
    rows = []
    print(f"static solve: sag {s_static * 1e3:.4f} mm in {rep.iterations} iterations")
    print(
        f"{'n':>5}  {'plain OP sag (mm)':>18}  {'physical sag (mm)':>18}  {'phys/static - 1':>16}"
    )
    for n in ITERATIONS:
        w = opsim.World(iterations=n, damping=6.0)
        w.add_body(body)
        s_op, _ = settle(w, body)
        w = opsim.World(integrator="physical", iterations=n, damping=6.0)
        w.add_body(body)
        s_ph, steps = settle(w, body)
        rows.append(dict(iterations=n, op_sag=s_op, physical_sag=s_ph, physical_steps=steps))
        print(f"{n:>5}  {s_op * 1e3:>18.4f}  {s_ph * 1e3:>18.4f}  {s_ph / s_static - 1:>16.1e}")
    phys = np.array([r["physical_sag"] for r in rows])
    spread = float((phys.max() - phys.min()) / s_static)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.8), dpi=110)
    ax.plot(ITERATIONS, [r["op_sag"] * 1e3 for r in rows], "o-", label="plain OP (α = 1)")
    ax.plot(ITERATIONS, phys * 1e3, "s-", label=f"physical solver (k = {K:g} 1/s²)")
    ax.axhline(s_static * 1e3, color="k", lw=0.8, ls="--", label="static solve")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("iterations per step n")
    ax.set_ylabel("steady tip sag (mm)")
    ax.set_title("Cantilever 16×3×3, dt = 1/60 s: sag vs iteration count")
    ax.legend(fontsize=8)
    ax.grid(True, which="both", lw=0.3)
    fig.tight_layout()
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    print(f"wrote {out}")
    if args.json:
        jp = Path(args.json)
        jp.parent.mkdir(parents=True, exist_ok=True)
        jp.write_text(
            json.dumps(
                dict(static_sag=s_static, static_iterations=rep.iterations, rows=rows), indent=2
            )
        )
    print(f"physical sag spread: {spread:.1e}")


if __name__ == "__main__":
    main()
