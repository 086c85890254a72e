"""Cost of contact: 20 soft boxes of 1,000 particles piled in a box, ms per step and the share
of the step spent in contact.

Twenty 10×10×10 lattices (spacing 2 cm, oriented particles, 27-member groups, rigid mode) are
stacked 5 mm apart in two layers (4 × 3 on the floor, 4 × 2 turned and shifted on
top) into a 0.9 m × 0.7 m bin (a floor and four walls, box colliders),
and settle for ``--settle`` steps (10 iterations, dt = 1/60 s).
Then ``--steps`` steps are timed: the wall-clock time per step, and the core's own contact timer
(``World.contact_stats()["seconds"]``: broad phase, pair passes, collider passes, velocity pass).
The same settled state is then stepped with particle–particle contact off (colliders still on)
for the difference. The pile's state is reported with the timings: the upper layer's mean
height and the pairs of particles of different bodies closer than 0.9 of their radii sum
(with the smallest distance over radii sum), the Verlet rebuilds and the passes of the final
projection per step ("final": after each step's last round, see ``docs/engine.md``). Each
number of pair passes per round (``--passes``) and thread count is sampled ``--repeat`` times,
alternating, in fresh processes; the table reports medians and writes
``benchmarks/results/contact.json``.

    python benchmarks/bench_contact.py [--passes 1 4] [--threads 1 2] [--repeat 3]
        [--settle 180] [--steps 60] [--baseline PYTHONPATH]

``--baseline DIR`` also runs every sample with ``PYTHONPATH=DIR`` (another build of opsim, for
example the main branch's ``python`` folder), interleaved with this tree's samples, so that a
before/after comparison on a shared machine comes from one run; the table then has a row per
build. Besides wall-clock time, each sample reports the process's CPU time per step (all
threads), which a loaded machine inflates less.

The peer asked for, PositionBasedDynamics (``pypbd``), collides rigid bodies and tetrahedral
solids through signed distance fields; its shape-matching particles (the peer of
``bench_step.py``) have no collision with each other, so the same pile cannot be built there.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

DT = 1 / 60
ITERATIONS = 10
N = 10  # particles per side
H = 0.02  # spacing (m)
BIN = (0.9, 0.7)  # inner size of the bin (m)
PASSES = 1  # particle–particle passes per round (World contact_passes)


def build(threads: int, passes: int = PASSES):
    import opsim

    w = opsim.World(dt=DT, iterations=ITERATIONS, threads=threads, contact_passes=passes)
    wall = 0.05
    bx, by = BIN
    floor = {"kind": "box", "size": (bx + 2 * wall, by + 2 * wall, wall)}
    w.add_collider(floor, position=(0, 0, -wall / 2))
    for sx, sy in ((1, 0), (-1, 0), (0, 1), (0, -1)):
        size = (wall, by, 1.0) if sx else (bx, wall, 1.0)
        pos = (sx * (bx + wall) / 2, sy * (by + wall) / 2, 0.5)
        w.add_collider({"kind": "box", "size": size}, position=pos, friction=0.3)
    side = N * H
    base = opsim.Body.box(counts=(N, N, N), spacing=H, oriented=True, density=500)
    c0 = base.positions.mean(0)
    rng = np.random.default_rng(0)
    # 4 × 3 on the floor, 4 × 2 on top of them, shifted by half a box in y and turned.
    layers = [(3, 0.0, 0.0), (2, 0.5 * (side + 0.02), 0.08)]
    for k, (rows, shift, ang) in enumerate(layers):
        R = np.array([[np.cos(ang), -np.sin(ang), 0], [np.sin(ang), np.cos(ang), 0], [0, 0, 1]])
        for i in range(4):
            for j in range(rows):
                off = np.array([(i - 1.5) * (side + 0.02), (j - 1) * (side + 0.02) + shift, 0.0])
                off[:2] += rng.uniform(-0.005, 0.005, 2)
                z = side / 2 + 0.005 + k * (side + 0.005)
                x = (base.positions - c0) @ R.T + off + (0, 0, z)
                w.add_body(opsim.Body(**{**base.__dict__, "positions": x, "orientations": None}))
    return w


def pile_quality(w) -> dict:
    """Mean height of the upper layer's particles, and the pairs of particles of different
    bodies closer than 0.9 of their radii sum (with the smallest ratio)."""
    from scipy.spatial import cKDTree

    x, r = w.positions, w.radii[:, 0]
    body = np.repeat(np.arange(len(w.bodies)), [h.count for h in w.bodies])
    pairs = cKDTree(x).query_pairs(0.9 * 2 * r.max(), output_type="ndarray")
    pairs = pairs[body[pairs[:, 0]] != body[pairs[:, 1]]]
    ratio = np.linalg.norm(x[pairs[:, 0]] - x[pairs[:, 1]], axis=1) / (
        r[pairs[:, 0]] + r[pairs[:, 1]]
    )
    return {
        "upper_layer_mean_z": float(x[12 * N**3 :, 2].mean()),
        "overlapping_pairs": int((ratio < 0.9).sum()),
        "min_gap_ratio": float(ratio.min()) if len(ratio) else 1.0,
    }


def child(args) -> None:
    w = build(args.threads[0], args.passes[0])
    w.step(args.settle)
    st0 = w.contact_stats()
    t0 = time.perf_counter()
    cpu0 = time.process_time()
    c0 = w.contact_stats()["seconds"]
    w.step(args.steps)
    t_on = (time.perf_counter() - t0) / args.steps
    cpu_on = (time.process_time() - cpu0) / args.steps
    c_on = (w.contact_stats()["seconds"] - c0) / args.steps
    st1 = w.contact_stats()
    quality = pile_quality(w)
    w.contact = False
    w.step(2)  # the Verlet list emptied
    t0 = time.perf_counter()
    c0 = w.contact_stats()["seconds"]
    w.step(args.steps)
    t_off = (time.perf_counter() - t0) / args.steps
    c_off = (w.contact_stats()["seconds"] - c0) / args.steps
    print(
        json.dumps(
            {
                "particles": w.num_particles,
                "ms_per_step": 1e3 * t_on,
                "cpu_ms_per_step": 1e3 * cpu_on,
                "contact_ms_per_step": 1e3 * c_on,
                "ms_per_step_pairs_off": 1e3 * t_off,
                "collider_ms_per_step_pairs_off": 1e3 * c_off,
                "candidates": st1["candidates"],
                "active_pairs": st1["active_pairs"],
                "collider_contacts": st1["collider_contacts"],
                "rebuilds_per_step": (st1["rebuilds"] - st0["rebuilds"]) / args.steps,
                # Passes of the final projection after each step's last round (older builds
                # have none).
                "final_passes_per_step": (st1.get("final_passes", 0) - st0.get("final_passes", 0))
                / args.steps,
                **{
                    k + "_ms_per_step": 1e3
                    * (st1[k + "_seconds"] - st0[k + "_seconds"])
                    / args.steps
                    for k in ("broad", "pair", "collider", "velocity")
                },
                **quality,
            }
        )
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--settle", type=int, default=180)
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--passes", type=int, nargs="+", default=[1, 4])
    ap.add_argument("--baseline", default=None, help="PYTHONPATH of a build to compare with")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "contact.json"))
    ap.add_argument("--child", action="store_true")
    args = ap.parse_args()
    if args.child:
        child(args)
        return
    builds = [("this", os.environ.get("PYTHONPATH"))]
    if args.baseline:
        builds.append(("baseline", args.baseline))
    combos = [(b, p, t) for b in builds for p in args.passes for t in args.threads]
    samples = {c: [] for c in combos}
    for _ in range(args.repeat):
        for b, p, t in combos:
            env = dict(os.environ, RAYON_NUM_THREADS=str(t))
            if b[1] is None:
                env.pop("PYTHONPATH", None)
            else:
                env["PYTHONPATH"] = b[1]
            cmd = [sys.executable, __file__, "--child", "--threads", str(t)]
            cmd += ["--settle", str(args.settle), "--steps", str(args.steps)]
            cmd += ["--passes", str(p)]
            out = subprocess.run(cmd, env=env, capture_output=True, text=True)
            if out.returncode != 0:
                sys.exit(f"{b[0]} build, {p} passes, {t} threads failed:\n{out.stderr}")
            samples[(b, p, t)].append(json.loads(out.stdout.strip().splitlines()[-1]))
    rows = []
    print(
        f"{'build':>8} {'passes':>6} {'threads':>7} {'ms/step':>9} {'cpu ms':>8} {'steps/s':>8} "
        f"{'contact ms':>11} {'share':>6} {'b/p/c/v ms':>24} {'pairs off ms':>13} "
        f"{'rebuilds':>8} {'final':>5} {'overlaps':>9} {'min gap':>8}"
    )
    for b, p, t in combos:
        ss = samples[(b, p, t)]
        med = {k: statistics.median(s.get(k, float("nan")) for s in ss) for k in ss[0]}
        row = {"build": b[0], "passes": p, "threads": t, **med}
        row["steps_per_s"] = 1e3 / med["ms_per_step"]
        row["contact_share"] = med["contact_ms_per_step"] / med["ms_per_step"]
        row["samples"] = ss
        rows.append(row)
        parts = "/".join(
            f"{med[k + '_ms_per_step']:.1f}" for k in ("broad", "pair", "collider", "velocity")
        )
        print(
            f"{b[0]:>8} {p:>6} {t:>7} {med['ms_per_step']:9.2f} "
            f"{med.get('cpu_ms_per_step', float('nan')):8.2f} {row['steps_per_s']:8.1f} "
            f"{med['contact_ms_per_step']:11.2f} {100 * row['contact_share']:5.1f}% {parts:>24} "
            f"{med['ms_per_step_pairs_off']:13.2f} {med['rebuilds_per_step']:8.2f} "
            f"{med['final_passes_per_step']:5.2f} "
            f"{int(med['overlapping_pairs']):9d} {med['min_gap_ratio']:8.3f}"
        )
    meta = {
        "machine": platform.node(),
        "processor": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(),
        "python": platform.python_version(),
        "bodies": 20,
        "particles_per_body": N**3,
        "spacing_m": H,
        "iterations": ITERATIONS,
        "dt": DT,
        "passes": args.passes,
        "settle_steps": args.settle,
        "timed_steps": args.steps,
        "repeat": args.repeat,
        "baseline": args.baseline,
        "load_average_at_end": os.getloadavg(),
        "note": "medians of fresh-process samples; contact_ms from the core's timer",
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps({"meta": meta, "rows": rows}, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
