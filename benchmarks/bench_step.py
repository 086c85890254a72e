"""Step throughput of opsim against PositionBasedDynamics (``pypbd``) on the same groups.

Lattices of n³ oriented particles (n = 10, 20, 40), 27-member implicit groups (radius 1.75 h),
10 iterations per step, dt = 1/60 s, one face pinned so the body keeps deforming (a cantilever
sagging under gravity). The baseline is pypbd's ``addShapeMatchingConstraint`` with one cluster
per particle neighbourhood (the same groups), one sub-step of 10 iterations.

Both run in this process, interleaved, ``--repeat`` times; the table reports medians and the
ratio of memberships processed per second (Σ group sizes × iterations / time). Writes
``benchmarks/results/step.json``.

    python benchmarks/bench_step.py [--sizes 10 20 40] [--threads 1 2] [--repeat 5]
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

ITERATIONS = 10
DT = 1 / 60


def lattice(n: int, h: float) -> np.ndarray:
    g = np.stack(np.meshgrid(*[np.arange(n)] * 3, indexing="ij"), axis=-1).reshape(-1, 3)
    return (g + 0.5) * h


def time_steps(step, min_seconds: float, min_steps: int = 3) -> float:
    """Seconds per step: steps until both limits are reached."""
    step()
    t0 = time.perf_counter()
    k = 0
    while k < min_steps or time.perf_counter() - t0 < min_seconds:
        step()
        k += 1
    return (time.perf_counter() - t0) / k


def run_opsim(n: int, threads: int, seconds: float) -> tuple[float, int]:
    import opsim

    h = 0.05
    body = opsim.Body.box(counts=(n, n, n), spacing=h, oriented=True).pin(lambda p: p[:, 0] < h)
    world = opsim.World(dt=DT, iterations=ITERATIONS, threads=threads)
    world.add_body(body)
    return time_steps(lambda: world.step(1), seconds), world.num_memberships


def run_pypbd(n: int, seconds: float) -> tuple[float, int]:
    """pypbd's shape matching on the same lattice and groups (gravity along −y there)."""
    import pypbd as pbd

    import opsim

    h = 0.05
    pts = lattice(n, h)
    sim = pbd.Simulation.getCurrent()
    sim.initDefault()
    model = sim.getModel()
    pd = model.getParticles()
    for i, p in enumerate(pts):
        pd.addVertex(p)
        # Pin the same face (mass 0 is static in PBD).
        pd.setMass(i, 0.0 if p[0] < h else 1000 * h**3)
    edges = opsim._opsim.radius_edges(pts, 1.75 * h)
    groups = [[i] for i in range(len(pts))]
    for a, b in edges:
        groups[a].append(int(b))
        groups[b].append(int(a))
    counts = [len(g) for g in groups]
    for g in groups:
        model.addShapeMatchingConstraint(len(g), g, [counts[i] for i in g], 1.0)
    ts = sim.getTimeStep()
    ts.setValueUInt(pbd.TimeStepController.MAX_ITERATIONS, ITERATIONS)
    ts.setValueUInt(pbd.TimeStepController.NUM_SUB_STEPS, 1)
    pbd.TimeManager.getCurrent().setTimeStepSize(DT)
    return time_steps(lambda: ts.step(model), seconds), sum(counts)


def child(args) -> None:
    """One measurement in a fresh process (pypbd keeps global state; threads via env)."""
    if args.engine == "opsim":
        t, m = run_opsim(args.n, args.threads, args.seconds)
    else:
        t, m = run_pypbd(args.n, args.seconds)
    print(json.dumps({"seconds_per_step": t, "memberships": m}))


def measure(engine: str, n: int, threads: int, seconds: float) -> dict:
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), RAYON_NUM_THREADS=str(threads))
    cmd = [sys.executable, __file__, "--child", engine, "--n", str(n), "--threads", str(threads)]
    cmd += ["--seconds", str(seconds)]
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[10, 20, 40])
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--seconds", type=float, default=1.0, help="minimum timing per sample")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "step.json"))
    ap.add_argument("--child", choices=["opsim", "pypbd"])
    ap.add_argument("--n", type=int)
    args = ap.parse_args()
    if args.child:
        args.engine = args.child
        args.threads = args.threads[0]
        child(args)
        return

    rows = []
    for n in args.sizes:
        for th in args.threads:
            samples = {"opsim": [], "pypbd": []}
            memberships = {}
            for _ in range(args.repeat):
                for engine in ("opsim", "pypbd"):
                    r = measure(engine, n, th, args.seconds)
                    samples[engine].append(r["seconds_per_step"])
                    memberships[engine] = r["memberships"]
            med = {e: statistics.median(v) for e, v in samples.items()}
            rate = {e: memberships[e] * ITERATIONS / med[e] for e in med}
            row = {
                "particles": n**3,
                "threads": th,
                "memberships_per_iteration": memberships["opsim"],
                "opsim_ms_per_step": med["opsim"] * 1e3,
                "pypbd_ms_per_step": med["pypbd"] * 1e3,
                "opsim_memberships_per_s": rate["opsim"],
                "pypbd_memberships_per_s": rate["pypbd"],
                "ratio": rate["opsim"] / rate["pypbd"],
                "opsim_steps_per_s": 1.0 / med["opsim"],
                "samples_s": samples,
            }
            rows.append(row)
            print(
                f"{n:>3}³ {th} thr | opsim {row['opsim_ms_per_step']:8.2f} ms "
                f"({row['opsim_steps_per_s']:6.1f} steps/s, {rate['opsim'] / 1e6:7.1f} M memb/s) | "
                f"pypbd {row['pypbd_ms_per_step']:8.2f} ms ({rate['pypbd'] / 1e6:7.1f} M memb/s) | "
                f"ratio {row['ratio']:5.2f}×",
                flush=True,
            )
    meta = {
        "machine": platform.node(),
        "processor": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(),
        "python": platform.python_version(),
        "iterations": ITERATIONS,
        "dt": DT,
        "repeat": args.repeat,
        "note": "medians of interleaved fresh-process samples; ratio of memberships/s",
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps({"meta": meta, "rows": rows}, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
