"""Step throughput of opsim against PositionBasedDynamics (``pypbd``) on the same groups.

Bodies of about n³ oriented particles (n = 10, 20, 30), 27-member implicit groups (radius
1.75 h), 10 iterations per step, dt = 1/60 s, one face pinned so the body keeps deforming (a
cantilever sagging under gravity):

* ``box``: the n³ lattice (``Body.box``; the lattice box-sum path);
* ``mesh``: a ball of the same particle count filled on a lattice (``Body.from_mesh``, lattice
  sampling: a partial lattice, box sums over its bounding lattice);
* ``blue-noise``: the same ball sampled with blue noise (irregular: the membership loop), in
  the sampler's Morton order;
* ``blue-noise-shuffled`` (only when asked for): the same particles in random order (what the
  sampler emitted before it sorted them; any user's unsorted points), to measure what the order
  is worth.

The baseline is pypbd's ``addShapeMatchingConstraint`` with one cluster per particle
neighbourhood (the same groups), one sub-step of 10 iterations. pypbd detects no collisions, so
opsim runs without particle–particle contact (``World(contact=False)``) unless ``--contact``
is given (the World's default: self-contact within the body, whose broad phase is rebuilt about
once per step while the body sags). Each engine runs in its own
process (pypbd keeps global state), interleaved, ``--repeat`` times: opsim, opsim's previous
engine (``OPSIM_KERNEL=scalar``: the scalar per-group path, box sums on full lattices in lattice
order only — what the engine did before the SIMD lanes) and pypbd. The tables report medians
and the ratio of memberships processed per second (Σ group sizes × iterations / time), from the
wall time and from the process's CPU time (on one thread of a shared machine the CPU time leaves
out the time the process waited for a core; on two threads it is the sum of both). Writes
``benchmarks/results/step.json``.

Each sample times the first second after one warm-up step, while the pinned body is still
falling into its sag (pypbd the same way). ``--settle-steps N`` also times a second window after
N steps in all (both engines, the same way), printed on the line below each row and stored as
``settled`` in the JSON: the steps of the transient cost more (see ``docs/engine.md``).

``--baseline DIR`` also runs a second build of opsim, interleaved with the others in the same
run: the ``opsim`` package found in DIR (for example another worktree's ``python`` folder with
its built extension), reported as ``base`` and ``new/base`` (wall and CPU) — the honest
before/after of a change on a machine whose speed drifts between runs.

    python benchmarks/bench_step.py [--sizes 10 20 30] [--threads 1 2] [--repeat 3]
        [--bodies box mesh blue-noise] [--contact] [--settle-steps N] [--dump DIR]
        [--baseline DIR]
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


def time_steps(step, min_seconds: float, settle: int = 0, min_steps: int = 3) -> tuple:
    """Wall and CPU seconds (of the whole process) per step: steps until both limits are
    reached, after one warm-up step (the default window: the first second of the pinned body's
    sag). With ``settle`` > 0, then steps untimed until ``settle`` steps have run in all and
    times a second window the same way (the body nearer its rest sag): (wall, CPU, settled
    wall, settled CPU), the last two None without ``settle``."""

    def window() -> tuple[float, float, int]:
        t0, c0 = time.perf_counter(), time.process_time()
        k = 0
        while k < min_steps or time.perf_counter() - t0 < min_seconds:
            step()
            k += 1
        return (time.perf_counter() - t0) / k, (time.process_time() - c0) / k, k

    step()
    wall, cpu, k = window()
    if settle <= 0:
        return wall, cpu, None, None
    for _ in range(settle - 1 - k):
        step()
    settled_wall, settled_cpu, _ = window()
    return wall, cpu, settled_wall, settled_cpu


H = 0.05
BODIES = ("box", "mesh", "blue-noise")
ALL_BODIES = (*BODIES, "blue-noise-shuffled")
#: Part of the cache name: bumped when the samplers' output changes (v2: blue noise in Morton
#: order).
CACHE_TAG = "v2"


def make_body(kind: str, n: int):
    """The benchmark body of about n³ particles, one face pinned (the sampled ones cached in
    the temporary directory: blue-noise sampling takes seconds)."""
    import pickle
    import tempfile

    import opsim

    if kind == "blue-noise-shuffled":
        body = make_body("blue-noise", n)
        perm = np.random.default_rng(0).permutation(body.n)  # new index -> old
        inv = np.argsort(perm)
        return opsim.Body.from_points(
            body.positions[perm],
            masses=body.masses[perm],
            radii=body.radii[perm],
            orientations=body.orientations[perm],
            edges=inv[body.edges],
            oriented=True,
        ).pin(body.pinned[perm])
    name = f"opsim_bench_{kind}_{n}_v{opsim.__version__}_{CACHE_TAG}.pkl"
    cache = Path(tempfile.gettempdir()) / name
    if kind != "box" and cache.exists():
        return pickle.loads(cache.read_bytes())

    h = H
    if kind == "box":
        body = opsim.Body.box(counts=(n, n, n), spacing=h, oriented=True)
    else:
        import trimesh

        # A ball of volume n³ h³.
        radius = n * h * (3 / (4 * np.pi)) ** (1 / 3)
        ball = trimesh.creation.icosphere(subdivisions=4, radius=radius)
        sampling = "lattice" if kind == "mesh" else "blue-noise"
        body = opsim.Body.from_mesh(ball, spacing=h, sampling=sampling, oriented=True)
    x0 = body.positions[:, 0].min()
    body = body.pin(lambda p: p[:, 0] < x0 + 0.5 * h)
    if kind != "box":
        tmp = cache.with_suffix(f".{os.getpid()}")
        tmp.write_bytes(pickle.dumps(body))
        tmp.replace(cache)
    return body


def run_opsim(
    kind: str, n: int, threads: int, seconds: float, contact: bool, settle: int = 0
) -> tuple:
    import opsim

    world = opsim.World(dt=DT, iterations=ITERATIONS, threads=threads, contact=contact)
    world.add_body(make_body(kind, n))
    t = time_steps(lambda: world.step(1), seconds, settle)
    return t, world.num_memberships, world.num_lattice_bodies, world.num_particles


def run_pypbd(kind: str, n: int, seconds: float, settle: int = 0) -> tuple:
    """pypbd's shape matching on the same particles and groups (gravity along −y there)."""
    import pypbd as pbd

    import opsim

    h = H
    body = make_body(kind, n)
    pts = body.positions
    sim = pbd.Simulation.getCurrent()
    sim.initDefault()
    model = sim.getModel()
    pd = model.getParticles()
    for i, p in enumerate(pts):
        pd.addVertex(p)
        # Pin the same face (mass 0 is static in PBD).
        pd.setMass(i, 0.0 if body.pinned[i] else 1000 * h**3)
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
    return time_steps(lambda: ts.step(model), seconds, settle), sum(counts), 0, len(pts)


ENGINES = ("opsim", "opsim-old", "pypbd")
#: The second build of opsim (``--baseline``), run as the ``opsim`` engine from another path.
BASE = "opsim-base"


def child(args) -> None:
    """One measurement in a fresh process (pypbd keeps global state; threads via env)."""
    if args.engine == "pypbd":
        t, m, lat, n = run_pypbd(args.body, args.n, args.seconds, args.settle_steps)
    else:
        t, m, lat, n = run_opsim(
            args.body, args.n, args.threads, args.seconds, args.contact, args.settle_steps
        )
    out = {
        "seconds_per_step": t[0],
        "cpu_seconds_per_step": t[1],
        "settled_seconds_per_step": t[2],
        "settled_cpu_seconds_per_step": t[3],
        "memberships": m,
        "lattice_bodies": lat,
        "particles": n,
    }
    print(json.dumps(out))


def measure(
    engine: str,
    body: str,
    n: int,
    threads: int,
    seconds: float,
    contact: bool,
    settle: int = 0,
    baseline: str | None = None,
) -> dict:
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), RAYON_NUM_THREADS=str(threads))
    env.pop("OPSIM_KERNEL", None)
    if engine == "opsim-old":
        env["OPSIM_KERNEL"] = "scalar"
    if engine == BASE:
        # The baseline build's package first on the path; the child runs it as ``opsim``.
        env["PYTHONPATH"] = os.pathsep.join([baseline, env.get("PYTHONPATH", "")])
        engine = "opsim"
    cmd = [sys.executable, __file__, "--child", engine, "--body", body, "--n", str(n)]
    cmd += ["--threads", str(threads), "--seconds", str(seconds)]
    cmd += ["--contact"] if contact else []
    cmd += ["--settle-steps", str(settle)] if settle > 0 else []
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def cpu_info() -> dict:
    """CPU model, clock and SIMD flags from /proc/cpuinfo (Linux)."""
    info = {"model": platform.processor() or platform.machine(), "mhz": None, "simd": []}
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return info
    for line in text.splitlines():
        key, _, val = line.partition(":")
        key, val = key.strip(), val.strip()
        if key == "model name":
            info["model"] = val
        elif key == "cpu MHz" and info["mhz"] is None:
            info["mhz"] = float(val)
        elif key == "flags" and not info["simd"]:
            want = ("avx512f", "avx2", "fma", "sse4_2")
            info["simd"] = [f for f in val.split() if f in want]
    return info


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[10, 20, 30])
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=1.0, help="minimum timing per sample")
    ap.add_argument("--bodies", nargs="+", choices=ALL_BODIES, default=list(BODIES))
    ap.add_argument(
        "--contact",
        action="store_true",
        help="opsim with particle-particle (self-)contact on, the World's default (pypbd "
        "detects no collisions; off, both engines do the same work)",
    )
    ap.add_argument(
        "--settle-steps",
        type=int,
        default=0,
        metavar="N",
        help="also time a second window after N steps in all (both engines), when the pinned "
        "body has settled nearer its sag; the default window stays the first second",
    )
    ap.add_argument(
        "--baseline",
        metavar="DIR",
        help="also run the opsim package in DIR (another build), interleaved: new/base",
    )
    ap.add_argument("--out", default=None, help="default: results/step.json (step_contact.json)")
    ap.add_argument("--child", choices=ENGINES)
    ap.add_argument("--body", choices=ALL_BODIES, default="box")
    ap.add_argument("--n", type=int)
    ap.add_argument(
        "--dump",
        metavar="DIR",
        help="write each body's positions (little-endian f64 triples, DIR/BODY_N.f64, for "
        "`cargo run --release --example step_profile -- N STEPS 1 file:PATH`) and exit",
    )
    args = ap.parse_args()
    if args.dump:
        for body in args.bodies:
            for n in args.sizes:
                out = Path(args.dump) / f"{body}_{n}.f64"
                out.parent.mkdir(parents=True, exist_ok=True)
                make_body(body, n).positions.astype("<f8").tofile(out)
                print(out)
        return
    if args.out is None:
        name = "step_contact.json" if args.contact else "step.json"
        args.out = str(Path(__file__).parent / "results" / name)
    if args.child:
        args.engine = args.child
        args.threads = args.threads[0]
        child(args)
        return

    if args.baseline:
        args.baseline = str(Path(args.baseline).resolve())
        if not (Path(args.baseline) / "opsim" / "__init__.py").is_file():
            raise SystemExit(f"--baseline: no opsim package in {args.baseline}")
    engines = (*ENGINES, BASE) if args.baseline else ENGINES
    rows = []
    for body in args.bodies:
        print(
            f"\n{body}: ms/step (steps/s) | old engine (OPSIM_KERNEL=scalar) | pypbd | "
            "ratio (memberships/s vs pypbd) | new / old",
            flush=True,
        )
        for n in args.sizes:
            for th in args.threads:
                samples = {e: [] for e in engines}
                cpu = {e: [] for e in engines}
                settled = {e: [] for e in engines}
                settled_cpu = {e: [] for e in engines}
                info = {}
                for _ in range(args.repeat):
                    for engine in engines:
                        r = measure(
                            engine,
                            body,
                            n,
                            th,
                            args.seconds,
                            args.contact,
                            args.settle_steps,
                            args.baseline,
                        )
                        samples[engine].append(r["seconds_per_step"])
                        cpu[engine].append(r["cpu_seconds_per_step"])
                        if args.settle_steps > 0:
                            settled[engine].append(r["settled_seconds_per_step"])
                            settled_cpu[engine].append(r["settled_cpu_seconds_per_step"])
                        info[engine] = r
                med = {e: statistics.median(v) for e, v in samples.items()}
                cmed = {e: statistics.median(v) for e, v in cpu.items()}
                rate = {e: info[e]["memberships"] * ITERATIONS / med[e] for e in med}
                crate = {e: info[e]["memberships"] * ITERATIONS / cmed[e] for e in cmed}
                row = {
                    "body": body,
                    "n": n,
                    "particles": info["opsim"]["particles"],
                    "threads": th,
                    "memberships_per_iteration": info["opsim"]["memberships"],
                    "lattice_bodies": info["opsim"]["lattice_bodies"],
                    "opsim_ms_per_step": med["opsim"] * 1e3,
                    "opsim_old_ms_per_step": med["opsim-old"] * 1e3,
                    "pypbd_ms_per_step": med["pypbd"] * 1e3,
                    "opsim_memberships_per_s": rate["opsim"],
                    "opsim_old_memberships_per_s": rate["opsim-old"],
                    "pypbd_memberships_per_s": rate["pypbd"],
                    "ratio": rate["opsim"] / rate["pypbd"],
                    "ratio_old": rate["opsim-old"] / rate["pypbd"],
                    "new_over_old": med["opsim"] / med["opsim-old"],
                    "opsim_steps_per_s": 1.0 / med["opsim"],
                    "opsim_cpu_ms_per_step": cmed["opsim"] * 1e3,
                    "opsim_old_cpu_ms_per_step": cmed["opsim-old"] * 1e3,
                    "pypbd_cpu_ms_per_step": cmed["pypbd"] * 1e3,
                    "ratio_cpu": crate["opsim"] / crate["pypbd"],
                    "new_over_old_cpu": cmed["opsim"] / cmed["opsim-old"],
                    "samples_s": samples,
                    "cpu_samples_s": cpu,
                }
                if args.baseline:
                    row["opsim_base_ms_per_step"] = med[BASE] * 1e3
                    row["opsim_base_cpu_ms_per_step"] = cmed[BASE] * 1e3
                    row["new_over_base"] = med["opsim"] / med[BASE]
                    row["new_over_base_cpu"] = cmed["opsim"] / cmed[BASE]
                if args.settle_steps > 0:
                    sm = {e: statistics.median(v) for e, v in settled.items()}
                    scm = {e: statistics.median(v) for e, v in settled_cpu.items()}
                    row["settled"] = {
                        "after_steps": args.settle_steps,
                        "opsim_ms_per_step": sm["opsim"] * 1e3,
                        "opsim_old_ms_per_step": sm["opsim-old"] * 1e3,
                        "pypbd_ms_per_step": sm["pypbd"] * 1e3,
                        "opsim_cpu_ms_per_step": scm["opsim"] * 1e3,
                        "pypbd_cpu_ms_per_step": scm["pypbd"] * 1e3,
                        # The same memberships: the ratio of memberships/s is that of times.
                        "ratio": sm["pypbd"] / sm["opsim"],
                        "ratio_cpu": scm["pypbd"] / scm["opsim"],
                        "new_over_old": sm["opsim"] / sm["opsim-old"],
                        "samples_s": settled,
                        "cpu_samples_s": settled_cpu,
                    }
                rows.append(row)
                print(
                    f"{body:>10} {n:>3}³ ({row['particles']:>5}) {th} thr | {row['opsim_ms_per_step']:8.2f} ms "
                    f"({row['opsim_steps_per_s']:6.1f}/s) | old {row['opsim_old_ms_per_step']:8.2f} "
                    f"| pypbd {row['pypbd_ms_per_step']:8.2f} | ratio {row['ratio']:5.2f}× "
                    f"(old {row['ratio_old']:5.2f}×) | new/old {row['new_over_old']:4.2f} "
                    f"| CPU {row['opsim_cpu_ms_per_step']:8.2f} / {row['opsim_old_cpu_ms_per_step']:8.2f}"
                    f" / {row['pypbd_cpu_ms_per_step']:8.2f} ms: ratio {row['ratio_cpu']:5.2f}×, "
                    f"new/old {row['new_over_old_cpu']:4.2f}",
                    flush=True,
                )
                if args.baseline:
                    print(
                        f"{'':>10} base {row['opsim_base_ms_per_step']:8.2f} ms (CPU "
                        f"{row['opsim_base_cpu_ms_per_step']:8.2f}) | new/base "
                        f"{row['new_over_base']:5.3f} (CPU {row['new_over_base_cpu']:5.3f})",
                        flush=True,
                    )
                if "settled" in row:
                    st = row["settled"]
                    print(
                        f"{'':>10} after {args.settle_steps} steps: {st['opsim_ms_per_step']:8.2f}"
                        f" ms ({1e3 / st['opsim_ms_per_step']:6.1f}/s) | old "
                        f"{st['opsim_old_ms_per_step']:8.2f} | pypbd {st['pypbd_ms_per_step']:8.2f}"
                        f" | ratio {st['ratio']:5.2f}× | new/old {st['new_over_old']:4.2f} | CPU "
                        f"{st['opsim_cpu_ms_per_step']:8.2f} / {st['pypbd_cpu_ms_per_step']:8.2f} "
                        f"ms: ratio {st['ratio_cpu']:5.2f}×",
                        flush=True,
                    )
    cpu = cpu_info()
    meta = {
        "machine": platform.node(),
        "processor": cpu["model"],
        "cpu_mhz": cpu["mhz"],
        "simd_flags": cpu["simd"],
        "cpus": os.cpu_count(),
        "python": platform.python_version(),
        "iterations": ITERATIONS,
        "dt": DT,
        "repeat": args.repeat,
        "opsim_self_contact": args.contact,
        "settle_steps": args.settle_steps,
        "baseline": args.baseline,
        "note": "medians of interleaved fresh-process samples (opsim, opsim's previous engine "
        "via OPSIM_KERNEL=scalar, pypbd); ratio of memberships/s; *_cpu: from the process's CPU "
        "time (time.process_time) instead of the wall time: on one thread of a loaded machine "
        "it leaves out the time the process waited for a core (on two threads it adds up both "
        "threads, pypbd's spinning barriers included)",
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps({"meta": meta, "rows": rows}, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
