"""Accuracy at a budget: opsim's materials against converged FEM, per millisecond of step.

A cantilever — a lattice of ``--counts`` particles (default 16×4×4), spacing h = 1 cm, first
x layer pinned — of three materials, density 1000 kg/m³, Δt = 1/60 s:

    gel     E = 1e4 Pa, ν = 0.45      foam  E = 1e5 Pa, ν = 0.2      rubber  E = 1e6 Pa, ν = 0.45

Reference: linear P2 FEM (``opsim.fem``) of the solid the lattice stands for — the box
[h/2, nx h] × [0, ny h] × [0, nz h], clamped on the pinned layer's centre plane x = h/2
(``opsim.calibration.specimen``) — read with the same estimator as every simulator: −mean u_z
at the rest positions of the tip layer's particles. FEM is converged by refining
(``--fem-res``, elements across the section, default 4 6 8) and Richardson-extrapolated with
the order the three resolutions show; results are cached on disk (``$OPSIM_CACHE``).

The load is gravity switched on at rest, scaled per material (``--amplitude``, default: the
FEM static sag is 1 % of the bar's length) so that linear FEM is the right reference (the gel
bar would hang past vertical at 9.81 m/s²). Every row but (i) is one free vibration with damping = 0,
from which: the steady sag (mean over whole periods), the first bending frequency (damped-
cosine fit of the tip's vertical displacement, FFT peak as a start, zero crossings as a check)
and the amplitude decay per cycle; the physical rows also give the static sag
(``World.solve_static``). Milliseconds per step: the median step of a run, best of the
accuracy run and ``--repeats`` interleaved timing runs on 1 and on 2 threads (opsim's
trajectories checked bit-identical across them); "steps/s" takes the better thread count.
The machine is shared: the JSON keeps every run's median and the load average.

Rows:

* (a) physical, implicit Euler, 10 rounds, Anderson;  (b) physical, implicit midpoint, 10
  rounds, Anderson;  (c) physical, midpoint, 20 rounds, Anderson;
* (i) as (b), damped: ``opsim.Material(..., damping_ratio=ζ)`` (``--damping-ratio``, default
  0.02: stiffness-proportional Rayleigh damping a₁ = 2ζ/ω₁ at the body's own first frequency),
  its decay per cycle measured against the 1 − exp(−2πζ/√(1−ζ²)) the set ζ gives;
* (d) plain OP (position-based) with α from ``opsim.Material`` at 10 rounds — or the error
  Material raises where the modulus is out of reach; (d′) plain OP at the rounds Material names
  (up to ``--max-plain-rounds``);
* peers given the same E, ν, ρ on a tetrahedralisation of the same box (5 tets per cell of
  ~h, nodes probed by barycentric interpolation at the same tip points): PositionBasedDynamics'
  XPBD FEM (``pypbd``, solid method 3) at 10 iterations, and at 10 substeps × 1 iteration (the
  same constraint work); NVIDIA Newton's VBD solver (``newton`` on ``warp-lang``, CPU device)
  likewise, where ``--vbd-python`` names an interpreter that has them.

Also: the steady sag of the midpoint scheme from ``--sweep-rounds`` (fewest to 200); the
budget table — f₁, dynamic sag and decay against FEM and CPU ms per step for both schemes and
both step methods (``step_method="newton"``: L-BFGS, ``"local-global"``: Anderson) at
``--budget-iterations`` per step, with the iterations a step took (a midpoint step of either
method continues until converged; ``--budget-only``: that table alone, written to
``results/materials_budget.json``); and the step time of the ``--speed-counts`` body (default
the issue's 20³ cube) for rows a–c, Newton at 3 and 5 iterations (n3, n5) and the peers. Prints
markdown tables, writes ``benchmarks/results/materials.json`` and ``materials.png``.

    python benchmarks/bench_materials.py [--counts 16 4 4] [--quick] [--vbd-python PY]
    python benchmarks/bench_materials.py --budget-only
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import subprocess
import sys
import time
from itertools import product
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
OUT = HERE / "results" / "materials.json"
PLOT = HERE / "results" / "materials.png"

MATERIALS = [("gel", 1e4, 0.45), ("foam", 1e5, 0.2), ("rubber", 1e6, 0.45)]
DENSITY = 1000.0
G_FULL = 9.81
#: pypbd's tet init and XPBD solve compare with an absolute eps = 1e-6 (det of the rest
#: edge matrix, Σ w |∇U|²); in SI a 1 cm tet (det ~ 1e-6 m³) is dropped and small strains are
#: not corrected. The worker runs it in units of h (length) and PBD_MASS_UNIT × ρ h³ (mass):
#: the result is then independent of the unit (checked at 1e9 and 1e12).
PBD_MASS_UNIT = 1e9
TARGETS = {
    "steps_per_second_2_threads": 60.0,
    "sag_rel": 0.05,
    "frequency_rel": 0.05,
    "decay_per_cycle": 0.10,
    "sag_rounds_rel": 0.01,
}


# ---------------------------------------------------------------------------- geometry
def lattice(counts, h):
    ax = [np.arange(c) * h + 0.5 * h for c in counts]
    return np.stack(np.meshgrid(*ax, indexing="ij"), axis=-1).reshape(-1, 3)


def solid(counts, h):
    """(lower corner, size) of the FEM / tet solid: clamped on the pinned layer's centre."""
    nx, ny, nz = counts
    return np.array([0.5 * h, 0.0, 0.0]), np.array([(nx - 0.5) * h, ny * h, nz * h])


def box_tets(lo, size, div):
    """Nodes (N, 3) and positively oriented tets (T, 4) of a box: 5 tets per grid cell, the
    central tet alternating with the cell's parity so that neighbours share face diagonals."""
    axes = [lo[i] + np.linspace(0.0, size[i], div[i] + 1) for i in range(3)]
    X = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)

    def node(i, j, k):
        return (i * (div[1] + 1) + j) * (div[2] + 1) + k

    tets = []
    for i, j, k in product(range(div[0]), range(div[1]), range(div[2])):
        v = {b: node(i + b[0], j + b[1], k + b[2]) for b in product((0, 1), repeat=3)}
        even = [b for b in v if sum(b) % 2 == 0]
        odd = [b for b in v if sum(b) % 2 == 1]
        centre, corners = (even, odd) if (i + j + k) % 2 == 0 else (odd, even)
        tets.append([v[b] for b in centre])
        for c in corners:
            nb = [b for b in centre if sum(abs(x - y) for x, y in zip(b, c)) == 1]
            tets.append([v[c]] + [v[b] for b in nb])
    T = np.array(tets, np.int64)
    P = X[T]
    det = np.einsum("ij,ij->i", P[:, 1] - P[:, 0], np.cross(P[:, 2] - P[:, 0], P[:, 3] - P[:, 0]))
    flip = det < 0
    T[flip, 1], T[flip, 2] = T[flip, 2].copy(), T[flip, 1].copy()
    return X, T


def barycentric_probe(X, T, points):
    """(P, 4) node indices and weights interpolating a P1 field of the mesh at ``points``."""
    P = X[T]
    D = np.stack([P[:, 1] - P[:, 0], P[:, 2] - P[:, 0], P[:, 3] - P[:, 0]], axis=2)
    inv = np.linalg.inv(D)
    idx, wts = [], []
    for p in points:
        lam = np.einsum("tij,tj->ti", inv, p - P[:, 0])
        bary = np.column_stack([1 - lam.sum(1), lam])
        t = int(np.argmax(bary.min(axis=1)))
        if bary[t].min() < -1e-9:
            raise ValueError(f"probe point {p} is outside the mesh")
        idx.append(T[t])
        wts.append(bary[t])
    return np.array(idx), np.array(wts)


# ---------------------------------------------------------------------------- signals
def estimate(t, z, floor):
    """Frequency (Hz) and decay rate σ (1/s) of an oscillation z(t) about 0: zero crossings
    while |z| stays above ``floor`` give a first estimate (and the check), then a least-squares
    fit of A e^{−σt} cos(2π f t + φ) + c. None where z does not cross zero twice above the
    floor (an oscillation damped out within half a period)."""
    from scipy.optimize import least_squares

    above = np.where(np.abs(z) > floor)[0]
    if above.size < 4:
        return None
    last = int(above[-1]) + 1
    zs, ts = z[: last + 1], t[: last + 1]
    idx = np.where(np.sign(zs[:-1]) * np.sign(zs[1:]) < 0)[0]
    if idx.size < 2:
        return None
    tz = ts[idx] - zs[idx] * (ts[idx + 1] - ts[idx]) / (zs[idx + 1] - zs[idx])
    f_zero = (tz.size - 1) / (2.0 * (tz[-1] - tz[0]))
    t0 = ts - ts[0]
    amp = float(np.abs(zs).max())

    def model(p):
        A, sig, f, ph, c = p
        return A * np.exp(-sig * t0) * np.cos(2 * np.pi * f * t0 + ph) + c

    best = None
    for ph0 in (0.0, np.pi / 2, np.pi, -np.pi / 2):
        r = least_squares(lambda p: model(p) - zs, [amp, 0.0, f_zero, ph0, 0.0], method="lm")
        if best is None or r.cost < best.cost:
            best = r
    A, sig, f, ph, c = best.x
    f = abs(f)
    fit_ok = abs(f / f_zero - 1) < 0.25
    return {
        "frequency_hz": float(f if fit_ok else f_zero),
        "sigma": float(sig) if fit_ok else None,
        "f_zero": float(f_zero),
        "f_fit": float(f),
        "crossings": int(idx.size),
        "fit_rms": float(np.sqrt(np.mean(best.fun**2))) / max(amp, 1e-300),
    }


def analyse(t, y, dt, scheme=None, ref=None):
    """Frequency, decay per cycle and steady sag of a tip signal y(t) (sag, m) that starts at
    rest, about ``ref`` (the static sag where known, else the mean of the second half)."""
    y = np.asarray(y, float)
    base = float(np.mean(y[len(y) // 2 :])) if ref is None else float(ref)
    est = estimate(t, y - base, 0.02 * abs(base))
    out = {"frequency_hz": None, "decay_per_cycle": None, "oscillation_about": base}
    if est is not None:
        f = est["frequency_hz"]
        out.update(est)
        if est["sigma"] is not None:
            out["decay_per_cycle"] = float(1.0 - math.exp(-est["sigma"] / f))
        periods = int(math.floor((t[-1] - t[0]) * f))
        if periods >= 1:
            n = int(round(periods / (f * dt)))
            out["sag_dynamic"] = float(np.mean(y[:n]))
            out["periods"] = periods
        wd = 2 * math.pi * f * dt
        if scheme == "implicit-euler" and wd < math.pi / 2:
            out["model_frequency_hz"] = math.tan(wd) / (2 * math.pi * dt)
        elif scheme == "midpoint" and wd < math.pi:
            out["model_frequency_hz"] = 2 * math.tan(wd / 2) / (2 * math.pi * dt)
    else:
        out["note"] = "no oscillation: damped out within half a period"
    if "sag_dynamic" not in out:  # no whole period: the mean of the second half
        out["sag_dynamic"] = float(np.mean(y[len(y) // 2 :]))
        out["periods"] = 0
    return out


def median_ms(ts):
    return 1e3 * statistics.median(ts) if ts else None


# ---------------------------------------------------------------------------- FEM
def richardson(res, vals):
    """Limit of vals(res) ~ v∞ + C res^-p from the last three resolutions: (v∞, p) or
    (finest, None) when the differences do not shrink monotonically."""
    if len(vals) < 3:
        return vals[-1], None
    (r1, r2, r3), (v1, v2, v3) = res[-3:], vals[-3:]
    d1, d2 = v2 - v1, v3 - v2
    if d1 == 0 or d2 == 0 or d1 * d2 < 0 or abs(d2) >= abs(d1):
        return vals[-1], None
    ratio = d1 / d2

    def g(p):
        return (r1**-p - r2**-p) / (r2**-p - r3**-p) - ratio

    lo, hi = 0.2, 8.0
    if g(lo) * g(hi) > 0:
        return vals[-1], None
    for _ in range(100):
        mid = 0.5 * (lo + hi)
        if g(lo) * g(mid) <= 0:
            hi = mid
        else:
            lo = mid
    p = 0.5 * (lo + hi)
    return v3 + d2 * r3**-p / (r2**-p - r3**-p), p


def fem_ladder(counts, h, nu, resolutions, use_cache=True):
    """Linear P2 FEM of the cantilever solid at E = 1e6 Pa, ρ = 1000 kg/m³, g = 1 m/s²: tip
    sag (probed at the tip layer's particles) and first frequency per resolution, and their
    extrapolated limits. Linear: sag scales as ρ g / E, frequency as √(E/ρ)."""
    from opsim import fem

    lo, size = solid(counts, h)
    x = lattice(counts, h)
    tip = x[np.abs(x[:, 0] - x[:, 0].max()) < 0.25 * h]

    def compute(res):
        t0 = time.perf_counter()
        dom = fem.BoxDomain(*size, resolution=res, origin=tuple(lo))
        r = fem.cantilever(
            E=1e6, nu=nu, density=DENSITY, load="gravity", gravity=1.0, domain=dom, modes=4
        )
        P = r.solution.model.basis.probes(np.ascontiguousarray(tip.T))
        u = (P @ r.solution.u).reshape(3, -1).T
        return {
            "resolution": res,
            "dofs": int(r.dofs),
            "sag": float(-u[:, 2].mean()),
            "face_sag": float(r.tip_deflection),
            "frequencies_hz": [float(f) for f in r.frequencies_hz],
            "mode_directions": list(r.mode_directions),
            "seconds": time.perf_counter() - t0,
        }

    cache = None
    if use_cache:
        from opsim.calibration.cache import DiskCache

        cache = DiskCache()
    rows = []
    for res in resolutions:
        key = {
            "kind": "bench_materials/fem/1",
            "lo": [float(v) for v in lo],
            "size": [float(v) for v in size],
            "nu": float(nu),
            "resolution": int(res),
            "probe": "tip-layer-particles",
        }
        t0 = time.perf_counter()
        row = cache.get_or_compute(key, lambda res=res: compute(res)) if cache else compute(res)
        row = dict(row, cached=bool(time.perf_counter() - t0 < 0.5 * row["seconds"]))
        rows.append(row)
        print(
            f"  FEM ν={nu} res {res}: {row['dofs']} DOFs, sag {row['sag']:.6e} m, "
            f"f₁ {row['frequencies_hz'][0]:.4f} Hz ({row['seconds']:.1f} s"
            f"{', cached' if row['cached'] else ''})",
            flush=True,
        )
    rs = [r["resolution"] for r in rows]
    sag, p_s = richardson(rs, [r["sag"] for r in rows])
    f1, p_f = richardson(rs, [r["frequencies_hz"][0] for r in rows])
    return {
        "nu": nu,
        "E": 1e6,
        "density": DENSITY,
        "gravity": 1.0,
        "ladder": rows,
        "sag": sag,
        "sag_order": p_s,
        "sag_finest_vs_limit": rows[-1]["sag"] / sag - 1,
        "frequency_hz": f1,
        "frequency_order": p_f,
        "frequency_finest_vs_limit": rows[-1]["frequencies_hz"][0] / f1 - 1,
        "first_mode_direction": rows[-1]["mode_directions"][0],
    }


# ---------------------------------------------------------------------------- opsim rows
def op_world(
    mat,
    counts,
    h,
    *,
    integrator,
    scheme="implicit-euler",
    rounds=10,
    threads=1,
    dt,
    method="local-global",
):
    import opsim

    kw = {}
    if integrator == "physical":
        kw = dict(
            physical_solver="direct", acceleration="anderson", scheme=scheme, step_method=method
        )
    w = opsim.World(
        integrator=integrator,
        dt=dt,
        iterations=rounds,
        gravity=(0.0, 0.0, 0.0),
        damping=0.0,
        threads=threads,
        **kw,
    )
    b = mat.body_box(counts=counts, spacing=h).pin(lambda p: p[:, 0] < h)
    w.add_body(b)
    return w


def free_vibration(w, tip, g, steps, record_at=None, iterations=None):
    """Gravity on at rest; tip sag after every step, per-step seconds, and the positions after
    ``record_at`` steps (``iterations``: a list that gets each step's quasi-Newton iterations)."""
    x0 = w.positions
    z0 = x0[tip, 2].mean()
    w.gravity = (0.0, 0.0, -g)
    ys, ts, snap = [0.0], [], None
    for s in range(steps):
        t0 = time.perf_counter()
        w.step(1)
        ts.append(time.perf_counter() - t0)
        if iterations is not None:
            iterations.append(w.last_step_iterations)
        x = w.positions
        ys.append(float(z0 - x[tip, 2].mean()))
        if record_at is not None and s + 1 == record_at:
            snap = x
    return np.array(ys), ts[1:] if len(ts) > 1 else ts, snap


def run_op_row(
    mat,
    counts,
    h,
    g,
    steps,
    *,
    dt,
    timing_steps,
    repeats,
    integrator,
    scheme,
    rounds,
    ref=None,
    method="local-global",
):
    """One free vibration on 1 thread (the accuracy), then ``repeats`` interleaved timing runs
    of ``timing_steps`` on 1 and 2 threads: ms per step = the best run's median step."""
    x = lattice(counts, h)
    tip = np.abs(x[:, 0] - x[:, 0].max()) < 0.25 * h
    t0 = time.perf_counter()
    w = op_world(
        mat, counts, h, integrator=integrator, scheme=scheme, rounds=rounds, dt=dt, method=method
    )
    build = time.perf_counter() - t0
    k = min(timing_steps, steps)
    y, ts_run, snap = free_vibration(w, tip, g, steps, record_at=k)
    row = {
        "build_seconds": build,
        "steps": steps,
        "rounds": rounds,
        "scheme": scheme,
        "method": method if integrator == "physical" else None,
    }
    phys = integrator == "physical"
    row.update(analyse(np.arange(steps + 1) * dt, y, dt, scheme if phys else None, ref))
    runs = {1: [median_ms(ts_run)], 2: []}
    same = True
    for _ in range(repeats):
        for th in (1, 2):
            wt = op_world(
                mat,
                counts,
                h,
                integrator=integrator,
                scheme=scheme,
                rounds=rounds,
                threads=th,
                dt=dt,
                method=method,
            )
            _, ts, snap_t = free_vibration(wt, tip, g, k, record_at=k)
            runs[th].append(median_ms(ts))
            same = same and bool(np.array_equal(snap, snap_t))
    row["ms_per_step_1"] = min(runs[1])
    row["ms_per_step_2"] = min(runs[2]) if runs[2] else None
    row["ms_per_step_runs"] = {"1": runs[1], "2": runs[2]}
    row["threads_identical"] = same
    row["signal"] = y.tolist()
    return row, w


def static_sag(mat, counts, h, g, dt):
    x = lattice(counts, h)
    tip = np.abs(x[:, 0] - x[:, 0].max()) < 0.25 * h
    w = op_world(mat, counts, h, integrator="physical", dt=dt)
    x0 = w.positions
    w.gravity = (0.0, 0.0, -g)
    t0 = time.perf_counter()
    r = w.solve_static(tol=1e-8, max_iterations=3000)
    return {
        "sag": float(-(w.positions - x0)[tip, 2].mean()),
        "iterations": r.iterations,
        "residual": r.residual,
        "seconds": time.perf_counter() - t0,
    }


# ---------------------------------------------------------------------------- peers
def peer_mesh(counts, h):
    lo, size = solid(counts, h)
    div = [max(1, int(round(s / h))) for s in size]
    X, T = box_tets(lo, size, div)
    x = lattice(counts, h)
    tip = x[np.abs(x[:, 0] - x[:, 0].max()) < 0.25 * h]
    pidx, pw = barycentric_probe(X, T, tip)
    pinned = np.abs(X[:, 0] - lo[0]) < 1e-9 * h
    return {
        "X": X.tolist(),
        "T": T.tolist(),
        "pinned": pinned.tolist(),
        "probe_idx": pidx.tolist(),
        "probe_w": pw.tolist(),
        "divisions": div,
    }


def run_peer(python, job, threads, timeout=1800):
    env = dict(os.environ, OMP_NUM_THREADS=str(threads))
    t0 = time.perf_counter()
    try:
        p = subprocess.run(
            [python, str(Path(__file__).resolve()), "--worker"],
            input=json.dumps(job),
            capture_output=True,
            text=True,
            env=env,
            timeout=timeout,
        )
    except (OSError, subprocess.TimeoutExpired) as e:
        return {"error": f"{type(e).__name__}: {e}"}
    if p.returncode != 0:
        tail = (p.stderr or p.stdout).strip().splitlines()[-3:]
        return {"error": " | ".join(tail) or f"exit {p.returncode}"}
    out = json.loads(p.stdout.strip().splitlines()[-1])
    out["wall_seconds"] = time.perf_counter() - t0
    return out


def worker_main():
    """Runs one peer simulation (JSON job on stdin, JSON result on stdout); imports only numpy
    and the peer, so it runs under any interpreter that has them."""
    job = json.loads(sys.stdin.read())
    X = np.array(job["X"], float)
    T = np.array(job["T"], np.int64)
    pinned = np.array(job["pinned"], bool)
    pidx = np.array(job["probe_idx"], np.int64)
    pw = np.array(job["probe_w"], float)
    E, nu, rho, g, h = job["E"], job["nu"], job["density"], job["g"], job["h"]
    dt, steps, sub, it = job["dt"], job["steps"], job["substeps"], job["iterations"]
    P = X[T]
    vol = (
        np.abs(
            np.einsum("ij,ij->i", P[:, 1] - P[:, 0], np.cross(P[:, 2] - P[:, 0], P[:, 3] - P[:, 0]))
        )
        / 6
    )
    mass = np.zeros(len(X))
    np.add.at(mass, T.ravel(), np.repeat(rho * vol / 4, 4))
    sags, ts, info = [0.0], [], {}
    if job["engine"] == "pypbd":
        import pypbd as pbd

        Lu, Mu = h, PBD_MASS_UNIT * rho * h**3
        Es = E * Lu / Mu  # Pa = kg m⁻¹ s⁻² in units (Mu, Lu, s)
        R = np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])  # ours → PBD (y up)
        Xs = (X / Lu) @ R.T
        sim = pbd.Simulation.getCurrent()
        sim.initDefault()
        model = sim.getModel()
        ts_ = sim.getTimeStep()
        ts_.setValueUInt(pbd.TimeStepController.NUM_SUB_STEPS, 1)  # substeps run below
        ts_.setValueUInt(pbd.TimeStepController.MAX_ITERATIONS, it)
        pbd.TimeManager.getCurrent().setTimeStepSize(dt / sub)
        tm = model.addTetModel([np.array(p) for p in Xs], T.ravel().tolist())
        pd = model.getParticles()
        for i in range(len(X)):
            pd.setMass(i, 0.0 if pinned[i] else mass[i] / Mu)
        model.addSolidConstraints(tm, 3, Es, nu, Es, False, False)
        info["constraints"] = len(model.getConstraints())
        info["unit_length_m"], info["unit_mass_kg"] = Lu, Mu
        # PBD's gravity is fixed at 9.81 (length units)/s² along -y: kick the difference.
        dv = np.array([0.0, -(g / Lu - 9.81) * dt / sub, 0.0])
        free = np.where(~pinned)[0].tolist()
        y0 = np.array(pd.getVertices())[:, 1].copy()
        for _ in range(steps):
            el = 0.0
            for _ in range(sub):
                for i in free:
                    pd.setVelocity(i, pd.getVelocity(i) + dv)
                t0 = time.perf_counter()
                ts_.step(model)
                el += time.perf_counter() - t0
            ts.append(el)
            uy = (np.array(pd.getVertices())[:, 1] - y0) * Lu
            sags.append(float(-(pw * uy[pidx]).sum(1).mean()))
    elif job["engine"] == "vbd":
        import warp as wp

        wp.config.quiet = True
        import newton

        wp.init()
        mu, lam = E / (2 * (1 + nu)), E * nu / ((1 + nu) * (1 - 2 * nu))
        b = newton.ModelBuilder(gravity=(0.0, 0.0, -g))
        b.add_soft_mesh(
            pos=wp.vec3(0.0, 0.0, 0.0),
            rot=wp.quat_identity(),
            scale=1.0,
            vel=wp.vec3(0.0, 0.0, 0.0),
            vertices=[wp.vec3(*p) for p in X],
            indices=T.ravel().tolist(),
            density=rho,
            k_mu=mu,
            k_lambda=lam,
            k_damp=0.0,
        )
        for i in np.where(pinned)[0]:
            b.particle_mass[int(i)] = 0.0
        b.color()
        with wp.ScopedDevice("cpu"):
            m = b.finalize(device="cpu")
            solver = newton.solvers.SolverVBD(
                model=m,
                iterations=it,
                particle_enable_self_contact=False,
                particle_enable_tile_solve=False,
            )
            s0, s1, ctl = m.state(), m.state(), m.control()
            z0 = s0.particle_q.numpy()[:, 2].copy()
            info["warp"] = getattr(wp, "__version__", None)
            for _ in range(steps):
                t0 = time.perf_counter()
                for _ in range(sub):
                    s0.clear_forces()
                    solver.step(s0, s1, ctl, None, dt / sub)
                    s0, s1 = s1, s0
                uz = s0.particle_q.numpy()[:, 2] - z0  # the copy waits for the step
                ts.append(time.perf_counter() - t0)
                sags.append(float(-(pw * uz[pidx]).sum(1).mean()))
    else:
        raise SystemExit(f"unknown engine {job['engine']!r}")
    print(json.dumps({"sag": sags, "step_seconds": ts, "nodes": len(X), "tets": len(T), **info}))


def peer_row(
    python, engine, mesh, mat_E, nu, g, h, dt, steps, iterations, substeps, timing_steps, repeats
):
    job = dict(
        mesh,
        engine=engine,
        E=mat_E,
        nu=nu,
        density=DENSITY,
        g=g,
        h=h,
        dt=dt,
        steps=steps,
        iterations=iterations,
        substeps=substeps,
    )
    r1 = run_peer(python, job, 1)
    if "error" in r1:
        return {"skipped": r1["error"]}
    # warp runs CPU kernels on one thread: no 2-thread runs for VBD
    threads = (1,) if engine == "vbd" else (1, 2)
    runs = {1: [median_ms(r1["step_seconds"][1:])], 2: []}
    for _ in range(1 if engine == "vbd" else repeats):  # a VBD process takes ~5 s to start
        for th in threads:
            r = run_peer(python, dict(job, steps=min(timing_steps, steps)), th)
            if "error" not in r:
                runs[th].append(median_ms(r["step_seconds"][1:]))
    y = np.array(r1["sag"])
    row = {
        "steps": steps,
        "iterations": iterations,
        "substeps": substeps,
        "nodes": r1["nodes"],
        "tets": r1["tets"],
        "ms_per_step_1": min(runs[1]),
        "ms_per_step_2": min(runs[2]) if runs[2] else None,
        "ms_per_step_runs": {"1": runs[1], "2": runs[2]},
        "signal": y.tolist(),
    }
    if engine == "vbd":
        row["threads_note"] = "warp executes CPU kernels on one thread"
    row.update({k: v for k, v in r1.items() if k not in ("sag", "step_seconds")})
    if np.all(np.isfinite(y)):
        row.update(analyse(np.arange(len(y)) * dt, y, dt))
    else:
        row["note"] = "diverged (non-finite positions)"
    return row


# ---------------------------------------------------------------------------- speed block
def timed_steps(w, tip, steps):
    """Gravity on at rest, ``steps`` steps: (median wall ms, mean CPU ms of this process) per
    step, the first step (solver build) left out, and the mean iterations a step took
    (``World.last_step_iterations``; 0 for plain OP)."""
    w.gravity = (0.0, 0.0, -1.0)
    w.step(1)
    ts, its = [], []
    c0 = time.process_time()
    for _ in range(steps):
        t0 = time.perf_counter()
        w.step(1)
        ts.append(time.perf_counter() - t0)
        its.append(w.last_step_iterations if w.integrator == "physical" else 0)
    return median_ms(ts), 1e3 * (time.process_time() - c0) / steps, float(np.mean(its))


def speed_block(counts, h, dt, steps, peers_python, vbd_python):
    """ms per step of rows a–c, plain OP and the peers on a bigger body (rubber; E changes
    little). Wall ms (median) and CPU ms (mean, this process: on a shared machine the better
    measure of what a step costs; on 2 threads it sums both)."""
    import opsim

    mat = opsim.Material(1e6, 0.45, DENSITY)
    x = lattice(counts, h)
    tip = np.abs(x[:, 0] - x[:, 0].max()) < 0.25 * h
    out = {"counts": list(counts), "particles": int(np.prod(counts)), "steps": steps, "rows": {}}
    for key, scheme, rounds, method in (
        ("a", "implicit-euler", 10, "local-global"),
        ("b", "midpoint", 10, "local-global"),
        ("c", "midpoint", 20, "local-global"),
        ("n3", "midpoint", 3, "newton"),
        ("n5", "midpoint", 5, "newton"),
        ("p", None, 10, None),
    ):
        r = {}
        for th in (1, 2):
            t0 = time.perf_counter()
            if key == "p":
                # The same lattice and groups, position-based, α = 1: the cost yardstick.
                w = opsim.World(integrator="position-based", dt=dt, iterations=rounds, threads=th)
                w.add_body(
                    opsim.Body.box(
                        counts=counts,
                        spacing=h,
                        density=DENSITY,
                        group_radius=1.5 * h,
                        oriented=False,
                    ).pin(lambda p: p[:, 0] < h)
                )
            else:
                w = op_world(
                    mat,
                    counts,
                    h,
                    integrator="physical",
                    scheme=scheme,
                    rounds=rounds,
                    threads=th,
                    dt=dt,
                    method=method,
                )
            r[f"build_seconds_{th}"] = time.perf_counter() - t0
            (
                r[f"ms_per_step_{th}"],
                r[f"cpu_ms_per_step_{th}"],
                r[f"iterations_mean_{th}"],
            ) = timed_steps(w, tip, steps)
        out["rows"][key] = r
        print(
            f"  speed {'×'.join(map(str, counts))} ({key}): {r['ms_per_step_1']:.1f} / "
            f"{r['ms_per_step_2']:.1f} ms per step on 1 / 2 threads (CPU "
            f"{r['cpu_ms_per_step_1']:.1f} / {r['cpu_ms_per_step_2']:.1f} ms)",
            flush=True,
        )
    mesh = peer_mesh(counts, h)
    for key, python, engine, it, sub in (
        ("e", peers_python, "pypbd", 10, 1),
        ("f", peers_python, "pypbd", 1, 10),
        ("g", vbd_python, "vbd", 10, 1),
        ("h", vbd_python, "vbd", 1, 10),
    ):
        if python is None:
            continue
        job = dict(mesh, engine=engine, E=1e6, nu=0.45, density=DENSITY, g=1.0, h=h, dt=dt)
        job.update(steps=steps + 1, iterations=it, substeps=sub)
        r = {}
        for th in (1,) if engine == "vbd" else (1, 2):
            res = run_peer(python, job, th)
            r[f"ms_per_step_{th}"] = None if "error" in res else median_ms(res["step_seconds"][1:])
            if "error" in res:
                r["error"] = res["error"]
        out["rows"][key] = r
    return out


# ---------------------------------------------------------------------------- report
ROWS = {
    "a": "physical, implicit Euler, 10 rounds, Anderson",
    "b": "physical, midpoint, 10 rounds, Anderson",
    "c": "physical, midpoint, 20 rounds, Anderson",
    "d": "plain OP, α from Material, 10 rounds",
    "d2": "plain OP, α from Material, rounds Material names",
    "e": "XPBD FEM (pypbd), 10 iterations",
    "f": "XPBD FEM (pypbd), 10 substeps × 1 iteration",
    "g": "VBD (newton, CPU), 10 iterations",
    "h": "VBD (newton, CPU), 10 substeps × 1 iteration",
    "i": "physical, midpoint, 10 rounds, Anderson, damped: Material(damping_ratio=ζ)",
    "p": "plain OP, α = 1, 10 rounds (the same lattice and groups: cost yardstick)",
    "n3": "physical, midpoint, Newton (L-BFGS), 3 iterations",
    "n5": "physical, midpoint, Newton (L-BFGS), 5 iterations",
}


def judge(row, ref_sag, ref_f):
    """Relative errors against FEM and the targets met or missed."""
    if "skipped" in row or "unreachable" in row:
        return
    err = {}
    if row.get("sag_static") is not None:
        err["sag_static"] = row["sag_static"] / ref_sag - 1
    if row.get("sag_dynamic") is not None:
        err["sag_dynamic"] = row["sag_dynamic"] / ref_sag - 1
    if row.get("frequency_hz") is not None:
        err["frequency"] = row["frequency_hz"] / ref_f - 1
    row["error"] = err
    t = {}
    both = [v for v in (row.get("ms_per_step_1"), row.get("ms_per_step_2")) if v]
    if both:  # the best of 1 and 2 threads: what a 2-core budget gives
        row["steps_per_second_2"] = 1e3 / min(both)
    # (the 60 steps/s target is for the 20³ body: judged in the speed block)
    for k, name in (("sag_static", "static sag ±5 %"), ("sag_dynamic", "dynamic sag ±5 %")):
        if k in err:
            t[name] = abs(err[k]) <= TARGETS["sag_rel"]
    t["f₁ ±5 %"] = "frequency" in err and abs(err["frequency"]) <= TARGETS["frequency_rel"]
    d = row.get("decay_per_cycle")
    if row.get("zeta_set") is not None:
        # damped on purpose: the decay is judged against the damping set, not against zero
        z = zeta_of_decay(d)
        row["zeta_measured"] = z
        t["ζ within 10 % of the set ζ"] = z is not None and abs(z / row["zeta_set"] - 1) <= 0.10
    else:
        # a negative decay is growth: beyond the fit's noise (1 %/cycle) it misses too
        t["decay <10 %/cycle"] = d is not None and -0.01 < d < TARGETS["decay_per_cycle"]
    row["targets"] = t


def zeta_of_decay(d):
    """Damping ratio ζ of an amplitude decay d per cycle: δ = −ln(1 − d), ζ = δ/√(4π² + δ²)."""
    if d is None or not d < 1:
        return None
    delta = -math.log(1.0 - d)
    return delta / math.sqrt(4 * math.pi**2 + delta**2)


def decay_of_zeta(z):
    """Amplitude decay per cycle of a mode with damping ratio ζ: 1 − exp(−2πζ/√(1 − ζ²))."""
    return 1.0 - math.exp(-2 * math.pi * z / math.sqrt(1 - z * z))


def damped_table(results):
    """The damped row (i): the decay per cycle measured against the one the set ζ gives."""
    lines = [
        "| material | ζ set | f₁ it was set at (Rayleigh quotient) | f₁ measured | "
        "decay/cycle expected | decay/cycle measured | ζ measured | ζ measured / set − 1 |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for m in results["materials"]:
        row = m["rows"].get("i")
        if not row or "zeta_set" not in row:
            continue
        z, zm = row["zeta_set"], row.get("zeta_measured")
        lines.append(
            f"| {m['name']} | {z:g} | {num(row.get('zeta_f1_hz'), '{:.3f} Hz')} | "
            f"{num(row.get('frequency_hz'), '{:.3f} Hz')} | "
            f"{100 * decay_of_zeta(z):.1f} % | "
            f"{num(row.get('decay_per_cycle') and 100 * row['decay_per_cycle'], '{:.1f} %')} | "
            f"{num(zm, '{:.4f}')} | {pct(zm / z - 1 if zm is not None else None)} |"
        )
    return "\n".join(lines) if len(lines) > 2 else ""


def pct(v, digits=1):
    return "–" if v is None else f"{100 * v:+.{digits}f} %"


def num(v, fmt="{:.1f}"):
    return "–" if v is None else fmt.format(v)


def table(results):
    lines = [
        "| material | row | ms/step 1 thr | ms/step 2 thr | steps/s (≤ 2 thr) | static sag | "
        "dynamic sag | f₁ | decay/cycle (− grows) | targets missed |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---|",
    ]
    for m in results["materials"]:
        for key, row in m["rows"].items():
            label = f"({key.replace('d2', 'd′')}) {ROWS[key]}"
            if "unreachable" in row:
                import re

                emax = re.search(r"reaches at most (\S+) Pa", row["unreachable"])
                need = re.search(r"iterations >= (\d+)", row["unreachable"])
                why = (
                    f"Material refuses: plain OP reaches ≤ {emax.group(1)} Pa at 10 rounds, "
                    f"needs ≥ {need.group(1)}"
                    if emax and need
                    else row["unreachable"]
                )
                lines.append(f"| {m['name']} | {label} | – | – | – | – | – | – | – | {why} |")
                continue
            if "skipped" in row:
                lines.append(
                    f"| {m['name']} | {label} | – | – | – | – | – | – | – | "
                    f"skipped: {row['skipped']} |"
                )
                continue
            e = row.get("error", {})
            missed = [k for k, ok in row.get("targets", {}).items() if not ok]
            lines.append(
                f"| {m['name']} | {label} | {num(row.get('ms_per_step_1'))} | "
                f"{num(row.get('ms_per_step_2'))} | {num(row.get('steps_per_second_2'), '{:.0f}')} | "
                f"{pct(e.get('sag_static'))} | {pct(e.get('sag_dynamic'))} | "
                f"{pct(e.get('frequency'))} | "
                f"{num(row.get('decay_per_cycle') and 100 * row['decay_per_cycle'], '{:.1f} %')} | "
                f"{', '.join(missed) if missed else 'none'}"
                + (f" (at {row['rounds']} rounds)" if key == "d2" else "")
                + " |"
            )
    return "\n".join(lines)


def speed_table(sp):
    # The targets: 60 steps/s for the 20³ body, 20 for 30³.
    target = 60.0 if sp["particles"] <= 8000 else 20.0
    lines = [
        f"Step time, {'×'.join(map(str, sp['counts']))} body ({sp['particles']} particles, "
        f"rubber), wall: median of {sp['steps']} steps; CPU: mean per step (this process)",
        "",
        "| row | ms/step 1 thr | ms/step 2 thr | CPU ms 1 thr | CPU ms 2 thr | steps/s (≤ 2 thr) "
        f"| CPU × plain OP (1 thr) | iterations/step | {target:g} steps/s |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---|",
    ]
    op_cpu = sp["rows"].get("p", {}).get("cpu_ms_per_step_1")
    for k, r in sp["rows"].items():
        both = [v for v in (r.get("ms_per_step_1"), r.get("ms_per_step_2")) if v]
        sps = 1e3 / min(both) if both else None
        r["steps_per_second"] = sps
        ok = "met" if sps and sps >= target else "missed"
        cpu1 = r.get("cpu_ms_per_step_1")
        ratio = cpu1 / op_cpu if (cpu1 and op_cpu) else None
        lines.append(
            f"| ({k}) {ROWS[k]} | {num(r.get('ms_per_step_1'))} | {num(r.get('ms_per_step_2'))} | "
            f"{num(cpu1)} | {num(r.get('cpu_ms_per_step_2'))} | {num(sps)} | "
            f"{num(ratio)} | {num(r.get('iterations_mean_1'))} | {ok} |"
        )
    return "\n".join(lines)


def sweep_table(results):
    rounds = [r["rounds"] for r in results["materials"][0]["rounds_sweep"]["rows"]]
    head = " | ".join(f"{n} rounds" for n in rounds)
    lines = [
        "Midpoint, Anderson: steady sag vs the most rounds / f₁ vs FEM",
        "",
        f"| material | {head} | sag within 1 % of {rounds[-1]} rounds from |",
        "|---|" + "---:|" * len(rounds) + "---|",
    ]
    for m in results["materials"]:
        sw = m["rounds_sweep"]
        cells = [f"{pct(r['vs_last'], 2)} / {pct(r['frequency_vs_fem'])}" for r in sw["rows"]]
        k = sw["fewest_rounds_within_1pct_onwards"]
        lines.append(f"| {m['name']} | " + " | ".join(cells) + f" | {k if k else 'never'} |")
    return "\n".join(lines)


def budget_rows(mat, counts, h, g, steps, dt, ref_sag, ref_f, iterations):
    """Accuracy against FEM as the iterations per step drop: both schemes, both step methods
    (quasi-Newton, local–global with Anderson), one free vibration each; CPU ms per step
    (process time over the run, 1 thread: the figure a shared machine keeps)."""
    x = lattice(counts, h)
    tip = np.abs(x[:, 0] - x[:, 0].max()) < 0.25 * h
    rows = []
    for scheme in ("midpoint", "implicit-euler"):
        for method in ("newton", "local-global"):
            for n in iterations:
                w = op_world(
                    mat,
                    counts,
                    h,
                    integrator="physical",
                    scheme=scheme,
                    rounds=n,
                    dt=dt,
                    method=method,
                )
                w.step(1)  # at rest, no gravity: the factor / H₀ assembly, untimed
                c0 = time.process_time()
                taken = []
                y, _, _ = free_vibration(w, tip, g, steps, iterations=taken)
                cpu = (time.process_time() - c0) / steps * 1e3
                an = analyse(np.arange(steps + 1) * dt, y, dt, scheme, None)
                f = an.get("frequency_hz")
                stable = bool(np.all(np.isfinite(y)) and np.max(np.abs(y)) < 10 * ref_sag)
                row = {
                    "scheme": scheme,
                    "method": method,
                    "iterations": n,
                    "stable": stable,
                    "frequency_vs_fem": (f / ref_f - 1) if (f and stable) else None,
                    "sag_vs_fem": (an["sag_dynamic"] / ref_sag - 1) if stable else None,
                    "decay_per_cycle": an.get("decay_per_cycle") if stable else None,
                    "cpu_ms_per_step": cpu,
                    "newton_last_step": bool(w.last_step_newton),
                    # a midpoint step continues past its budget until converged (both methods)
                    "iterations_mean": float(np.mean(taken)),
                }
                rows.append(row)
                print(f"  budget {json.dumps(row, default=str)}", flush=True)
    return rows


def budget_table(results):
    its = sorted({r["iterations"] for m in results["materials"] for r in m.get("budget", [])})
    if not its:
        return ""
    head = " | ".join(f"{n} it" for n in its)
    lines = [
        "Accuracy at a budget: f₁ / dynamic sag vs FEM, decay per cycle, CPU ms per step "
        "(1 thread), by iterations per step",
        "",
        f"| material | scheme | method | {head} |",
        "|---|---|---|" + "---:|" * len(its),
    ]
    for m in results["materials"]:
        for scheme in ("midpoint", "implicit-euler"):
            for method in ("newton", "local-global"):
                cells = []
                for n in its:
                    r = next(
                        (
                            q
                            for q in m.get("budget", [])
                            if q["scheme"] == scheme
                            and q["method"] == method
                            and q["iterations"] == n
                        ),
                        None,
                    )
                    if r is None:
                        cells.append("–")
                    elif not r["stable"]:
                        cells.append(f"unstable ({r['cpu_ms_per_step']:.1f} ms)")
                    else:
                        d = r["decay_per_cycle"]
                        im = r.get("iterations_mean")
                        took = f" ({im:.1f} it)" if im is not None and im > n + 0.05 else ""
                        cells.append(
                            f"{pct(r['frequency_vs_fem'])} / {pct(r['sag_vs_fem'])} / "
                            f"{'–' if d is None else f'{100 * d:.0f} %'} / "
                            f"{r['cpu_ms_per_step']:.1f} ms{took}"
                        )
                lines.append(f"| {m['name']} | {scheme} | {method} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def report(results):
    print("\n" + table(results))
    bt = budget_table(results)
    if bt:
        print("\n" + bt)
    dt = damped_table(results)
    if dt:
        print("\nDamped row (i): decay per cycle against the set ζ\n\n" + dt)
    print("\n" + sweep_table(results))
    if "speed" in results:
        print("\n" + speed_table(results["speed"]))
    for sp in results.get("speed_more", []):
        print("\n" + speed_table(sp))


def plot(results, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    markers = {"gel": "o", "foam": "s", "rubber": "^"}
    colours = dict(zip(ROWS, plt.get_cmap("tab10").colors))
    fig, axes = plt.subplots(1, 2, figsize=(12, 6.2), constrained_layout=True)
    for ax, key, title in (
        (axes[0], "sag_dynamic", "steady sag (mean of the free vibration)"),
        (axes[1], "frequency", "first bending frequency"),
    ):
        seen = set()
        for m in results["materials"]:
            for rk, row in m["rows"].items():
                e = row.get("error", {}).get(key)
                both = [v for v in (row.get("ms_per_step_1"), row.get("ms_per_step_2")) if v]
                ms = min(both) if both else None
                if e is None or ms is None:
                    continue
                lab = f"({rk.replace('d2', 'd′')}) {ROWS[rk]}" if rk not in seen else None
                seen.add(rk)
                ax.scatter(
                    ms,
                    max(abs(e), 1e-4),
                    marker=markers[m["name"]],
                    color=colours[rk],
                    s=60,
                    label=lab,
                    edgecolors="k",
                    linewidths=0.5,
                )
        ax.axhline(0.05, color="g", ls="--", lw=1)
        ax.axvline(1e3 / 60, color="r", ls=":", lw=1)
        ax.set_xscale("log")
        ax.set_yscale("log")
        lo, hi = ax.get_xlim()
        ticks = [v for v in (0.5, 1, 2, 5, 10, 20, 50, 100, 200, 500, 1000) if lo <= v <= hi]
        ax.set_xticks(ticks, [f"{v:g}" for v in ticks])
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.set_xlabel("ms per step (best of 1 and 2 threads; dotted: 60 steps/s)")
        ax.set_ylabel("|error| against converged FEM (dashed: 5 %)")
        ax.set_title(title)
        ax.grid(True, which="both", alpha=0.3)
    handles = [
        plt.Line2D([], [], marker=mk, ls="", color="grey", label=n) for n, mk in markers.items()
    ]
    h1, l1 = axes[0].get_legend_handles_labels()
    h2, l2 = axes[1].get_legend_handles_labels()
    by = dict(zip(l1 + l2, h1 + h2))
    fig.legend(
        handles + list(by.values()),
        [h.get_label() for h in handles] + list(by),
        fontsize=8,
        loc="outside lower center",
        ncol=4,
    )
    c = results["config"]
    fig.suptitle(
        f"Accuracy at a budget: {'×'.join(map(str, c['counts']))} cantilever, h = "
        f"{c['spacing'] * 100:g} cm, dt = 1/{round(1 / c['dt'])} s, damping 0"
    )
    fig.savefig(path, dpi=110)
    plt.close(fig)


def machine():
    model = "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        load = os.getloadavg()
    except OSError:
        load = None
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=HERE
        ).stdout.strip()
    except OSError:
        commit = None
    try:
        import opsim

        ext = Path(opsim._opsim.__file__)
        built = time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime(ext.stat().st_mtime))
    except (ImportError, OSError, AttributeError):
        built = None
    return {
        "git_commit": commit or None,
        "extension_built_utc": built,
        "cpu_model": model,
        "cores": os.cpu_count(),
        "machine": platform.machine(),
        "python": platform.python_version(),
        "platform": platform.platform(),
        "loadavg_start": load,
    }


def peer_python(arg, module):
    """Interpreter for a peer: ``arg``, or this one when it can import ``module``."""
    if arg:
        return arg
    import importlib.util

    return sys.executable if importlib.util.find_spec(module) is not None else None


# ---------------------------------------------------------------------------- main
def speed_only(a, speeds):
    """The step-time blocks alone, written into the existing JSON (its accuracy rows stay)."""
    out = Path(a.out)
    results = json.loads(out.read_text()) if out.exists() else {"meta": {}}
    meta = machine()
    pbd_py = peer_python(a.pypbd_python, "pypbd")
    vbd_py = a.vbd_python or (peer_python(None, "newton") if peer_python(None, "warp") else None)
    print(f"# bench_materials --speed-only, {meta['cpu_model']}, load {meta['loadavg_start']}")
    blocks = []
    for speed in speeds:
        print(f"\n## step time, {'×'.join(map(str, speed))} body", flush=True)
        blocks.append(speed_block(speed, a.spacing, a.dt, a.speed_steps, pbd_py, vbd_py))
    results["speed"], results["speed_more"] = blocks[0], blocks[1:]
    meta["loadavg_end"] = os.getloadavg()
    meta["command"] = "python benchmarks/bench_materials.py " + " ".join(sys.argv[1:])
    results["speed_meta"] = meta
    for sp in blocks:
        print("\n" + speed_table(sp))
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=1, default=float) + "\n")
    print(f"wrote {out}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--counts", type=int, nargs=3, default=None, help="default 16 4 4")
    ap.add_argument("--spacing", type=float, default=0.01)
    ap.add_argument("--dt", type=float, default=1 / 60)
    ap.add_argument(
        "--quick",
        action="store_true",
        help="CI size: 12×3×3, FEM res 2 3 4, sweep 2 200, 1 timing repeat, no speed block",
    )
    ap.add_argument("--fem-res", type=int, nargs="+", default=None, help="default 4 6 8")
    ap.add_argument(
        "--amplitude",
        type=float,
        default=0.01,
        help="FEM static sag / bar length that sets each material's gravity",
    )
    ap.add_argument("--periods", type=float, default=4.0)
    ap.add_argument("--min-steps", type=int, default=120)
    ap.add_argument("--timing-steps", type=int, default=60)
    ap.add_argument(
        "--repeats", type=int, default=None, help="timing runs per thread count (3; --quick: 1)"
    )
    ap.add_argument(
        "--sweep-rounds", type=int, nargs="+", default=None, help="default 2 5 10 20 200"
    )
    ap.add_argument("--sweep-periods", type=float, default=2.0)
    ap.add_argument(
        "--budget-iterations",
        type=int,
        nargs="+",
        default=None,
        help="iterations per step of the budget table (default 1 2 3 5 10; --quick 1 3)",
    )
    ap.add_argument("--max-plain-rounds", type=int, default=1000)
    ap.add_argument(
        "--damping-ratio",
        type=float,
        default=0.02,
        help="ζ of the damped row (i), Material(damping_ratio=ζ); 0: no damped row",
    )
    ap.add_argument(
        "--speed-counts",
        type=int,
        nargs=3,
        action="append",
        default=None,
        help="body for the step-time block (default 20 20 20; --quick: none); repeat for more",
    )
    ap.add_argument(
        "--speed-only",
        action="store_true",
        help="only the step-time blocks, merged into the JSON of --out (accuracy rows kept)",
    )
    ap.add_argument("--speed-steps", type=int, default=5)
    ap.add_argument("--no-speed", action="store_true")
    ap.add_argument(
        "--budget-only",
        action="store_true",
        help="only the budget table (writes results/materials_budget.json)",
    )
    ap.add_argument("--pypbd-python", default=None, help="interpreter with pypbd (default: this)")
    ap.add_argument(
        "--vbd-python",
        default=None,
        help="interpreter with warp-lang and newton (default: this, if it has them)",
    )
    ap.add_argument("--no-cache", action="store_true", help="recompute FEM")
    ap.add_argument("--out", default=str(OUT))
    ap.add_argument("--plot", default=str(PLOT))
    ap.add_argument("--from-json", default=None, help="print the tables and plot of a run")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.worker:
        return worker_main()
    if a.from_json:
        results = json.loads(Path(a.from_json).read_text())
        for m in results["materials"]:
            for row in m["rows"].values():
                judge(row, m["fem_sag"], m["fem_frequency_hz"])
        report(results)
        if a.plot:
            plot(results, a.plot)
            print(f"wrote {a.plot}")
        return None

    import opsim

    t_start = time.perf_counter()
    counts = tuple(a.counts or ((12, 3, 3) if a.quick else (16, 4, 4)))
    fem_res = a.fem_res or ([2, 3, 4] if a.quick else [4, 6, 8])
    sweep = a.sweep_rounds or ([2, 200] if a.quick else [2, 5, 10, 20, 200])
    a.budget_iterations = a.budget_iterations or ([1, 3] if a.quick else [1, 2, 3, 5, 10])
    if a.repeats is None:
        a.repeats = 1 if a.quick else 3
    speeds = (
        []
        if (a.no_speed or (a.quick and a.speed_counts is None))
        else [tuple(c) for c in (a.speed_counts or [(20, 20, 20)])]
    )
    if a.speed_only:
        return speed_only(a, speeds)
    h, dt = a.spacing, a.dt
    pbd_py = peer_python(a.pypbd_python, "pypbd")
    vbd_py = a.vbd_python or (peer_python(None, "newton") if peer_python(None, "warp") else None)
    lo, size = solid(counts, h)
    length = size[0]
    meta = machine()
    print(f"# bench_materials: {'×'.join(map(str, counts))} cantilever, h = {h} m, dt = {dt:.6g} s")
    print(f"  {meta['cpu_model']}, {meta['cores']} cores, load {meta['loadavg_start']}")

    fem_by_nu = {}
    for nu in sorted({m[2] for m in MATERIALS}):
        fem_by_nu[nu] = fem_ladder(counts, h, nu, fem_res, use_cache=not a.no_cache)
    mesh = peer_mesh(counts, h) if (pbd_py or vbd_py) else None

    results = {
        "meta": meta,
        "config": {
            "counts": list(counts),
            "spacing": h,
            "dt": dt,
            "density": DENSITY,
            "amplitude": a.amplitude,
            "fem_resolutions": fem_res,
            "sweep_rounds": sweep,
            "periods": a.periods,
            "min_steps": a.min_steps,
            "timing_steps": a.timing_steps,
            "repeats": a.repeats,
            "group_radius": "1.5 h (19 members, Material.body_box)",
            "command": "python benchmarks/bench_materials.py " + " ".join(sys.argv[1:]),
            "peer_mesh": None
            if mesh is None
            else {
                "divisions": mesh["divisions"],
                "nodes": len(mesh["X"]),
                "tets": len(mesh["T"]),
            },
            "pypbd_python": pbd_py,
            "vbd_python": vbd_py,
        },
        "targets": TARGETS,
        "fem": {str(k): v for k, v in fem_by_nu.items()},
        "materials": [],
    }

    for name, E, nu in MATERIALS:
        fe = fem_by_nu[nu]
        s_per_g = fe["sag"] * (fe["E"] / E)  # m per (m/s²)
        g = min(G_FULL, a.amplitude * length / s_per_g)
        ref_sag = s_per_g * g
        ref_f = fe["frequency_hz"] * math.sqrt(E / fe["E"])
        steps = max(a.min_steps, int(math.ceil(a.periods / (ref_f * dt))))
        mat = opsim.Material(E, nu, DENSITY)
        print(
            f"\n## {name}: E = {E:g} Pa, ν = {nu}; g = {g:.4g} m/s², FEM sag {ref_sag * 1e3:.4f} mm, "
            f"f₁ {ref_f:.4f} Hz, {steps} steps",
            flush=True,
        )
        m = {
            "name": name,
            "E": E,
            "nu": nu,
            "gravity": g,
            "fem_sag": ref_sag,
            "fem_frequency_hz": ref_f,
            "steps": steps,
            "rows": {},
        }
        if a.budget_only:
            m["budget"] = budget_rows(
                mat, counts, h, g, steps, dt, ref_sag, ref_f, a.budget_iterations
            )
            results["materials"].append(m)
            continue
        st = static_sag(mat, counts, h, g, dt)
        m["static_solve"] = st
        for key, scheme, rounds in (
            ("a", "implicit-euler", 10),
            ("b", "midpoint", 10),
            ("c", "midpoint", 20),
            ("i", "midpoint", 10),
        ):
            if key == "i" and not a.damping_ratio > 0:
                continue
            rmat = (
                opsim.Material(E, nu, DENSITY, damping_ratio=a.damping_ratio) if key == "i" else mat
            )
            row, w_row = run_op_row(
                rmat,
                counts,
                h,
                g,
                steps,
                dt=dt,
                timing_steps=a.timing_steps,
                repeats=a.repeats,
                integrator="physical",
                scheme=scheme,
                rounds=rounds,
                ref=st["sag"],
            )
            row["sag_static"] = st["sag"]
            if key == "i":
                info = rmat.terms(w_row, w_row.bodies[0]).info["damping"]
                row.update(
                    zeta_set=a.damping_ratio,
                    zeta_f1_hz=info["f1_hz"],
                    rayleigh=list(w_row.rayleigh),
                )
            judge(row, ref_sag, ref_f)
            m["rows"][key] = row
            print(
                f"  ({key}) {json.dumps({k: row.get(k) for k in ('ms_per_step_1', 'ms_per_step_2', 'error', 'decay_per_cycle')}, default=str)}",
                flush=True,
            )
        # plain OP
        try:
            row, _ = run_op_row(
                mat,
                counts,
                h,
                g,
                steps,
                dt=dt,
                timing_steps=a.timing_steps,
                repeats=a.repeats,
                integrator="position-based",
                scheme=None,
                rounds=10,
            )
            judge(row, ref_sag, ref_f)
            m["rows"]["d"] = row
        except ValueError as e:
            m["rows"]["d"] = {"unreachable": str(e)}
            need = None
            from opsim.material.plain_op import alpha_for

            try:
                alpha_for(
                    E,
                    spacing=h,
                    dt=dt,
                    iterations=10,
                    group_radius=1.5 * h,
                    density=DENSITY,
                    across=min(counts[1], counts[2]),
                )
            except ValueError as e2:
                import re

                mt = re.search(r"iterations >= (\d+)", str(e2))
                need = int(mt.group(1)) if mt else None
            if need is not None and need <= a.max_plain_rounds:
                row, _ = run_op_row(
                    mat,
                    counts,
                    h,
                    g,
                    steps,
                    dt=dt,
                    timing_steps=a.timing_steps,
                    repeats=a.repeats,
                    integrator="position-based",
                    scheme=None,
                    rounds=need,
                )
                row["rounds"] = need
                judge(row, ref_sag, ref_f)
                m["rows"]["d2"] = row
            else:
                m["rows"]["d2"] = {
                    "skipped": f"needs {need} rounds per step (> --max-plain-rounds {a.max_plain_rounds})"
                }
        print(f"  (d) {str(m['rows']['d'].get('unreachable', m['rows']['d'].get('error')))[:160]}")
        if "d2" in m["rows"]:
            print(f"  (d′) {m['rows']['d2'].get('error', m['rows']['d2'].get('skipped'))}")
        # peers
        for key, python, engine, it, sub in (
            ("e", pbd_py, "pypbd", 10, 1),
            ("f", pbd_py, "pypbd", 1, 10),
            ("g", vbd_py, "vbd", 10, 1),
            ("h", vbd_py, "vbd", 1, 10),
        ):
            if python is None:
                m["rows"][key] = {
                    "skipped": f"{engine} not installed"
                    + (" (pip install warp-lang newton; --vbd-python)" if engine == "vbd" else "")
                }
                continue
            row = peer_row(
                python, engine, mesh, E, nu, g, h, dt, steps, it, sub, a.timing_steps, a.repeats
            )
            judge(row, ref_sag, ref_f)
            m["rows"][key] = row
            print(
                f"  ({key}) {row.get('skipped') or json.dumps({k: row.get(k) for k in ('ms_per_step_1', 'ms_per_step_2', 'error', 'decay_per_cycle')}, default=str)}",
                flush=True,
            )
        # rounds sweep (midpoint)
        fb = m["rows"]["b"].get("frequency_hz") or ref_f
        sw_steps = max(60, int(math.ceil(a.sweep_periods / (fb * dt))))
        x = lattice(counts, h)
        tip = np.abs(x[:, 0] - x[:, 0].max()) < 0.25 * h
        sweep_rows = []
        for n in sweep:
            w = op_world(mat, counts, h, integrator="physical", scheme="midpoint", rounds=n, dt=dt)
            y, ts, _ = free_vibration(w, tip, g, sw_steps)
            an = analyse(np.arange(sw_steps + 1) * dt, y, dt, "midpoint", st["sag"])
            sweep_rows.append(
                {
                    "rounds": n,
                    "steps": sw_steps,
                    "sag_dynamic": an["sag_dynamic"],
                    "periods": an.get("periods"),
                    "frequency_hz": an["frequency_hz"],
                    "ms_per_step_1": median_ms(ts),
                }
            )
        top = sweep_rows[-1]["sag_dynamic"]
        for r in sweep_rows:
            r["vs_last"] = r["sag_dynamic"] / top - 1
            r["vs_static"] = r["sag_dynamic"] / st["sag"] - 1
            r["vs_fem"] = r["sag_dynamic"] / ref_sag - 1
            f = r["frequency_hz"]
            r["frequency_vs_fem"] = None if f is None else f / ref_f - 1
            r["within_1pct"] = abs(r["vs_last"]) < TARGETS["sag_rounds_rel"]
        ok = [r["rounds"] for r in sweep_rows if r["within_1pct"]]
        m["rounds_sweep"] = {
            "scheme": "midpoint",
            "acceleration": "anderson",
            "rows": sweep_rows,
            "fewest_vs_most": sweep_rows[0]["vs_last"],
            "met": abs(sweep_rows[0]["vs_last"]) < TARGETS["sag_rounds_rel"],
            "fewest_rounds_within_1pct_onwards": next(
                (
                    r["rounds"]
                    for i, r in enumerate(sweep_rows)
                    if all(q["within_1pct"] for q in sweep_rows[i:])
                ),
                None,
            ),
            "rounds_within_1pct": ok,
        }
        print(
            "  sweep " + ", ".join(f"{r['rounds']}: {pct(r['vs_last'], 2)}" for r in sweep_rows),
            flush=True,
        )
        m["budget"] = budget_rows(mat, counts, h, g, steps, dt, ref_sag, ref_f, a.budget_iterations)
        results["materials"].append(m)

    if a.budget_only:
        results["meta"]["seconds"] = time.perf_counter() - t_start
        print("\n" + budget_table(results))
        out = Path(a.out if a.out != str(OUT) else OUT.with_name("materials_budget.json"))
        out.write_text(json.dumps(results, indent=1, default=float) + "\n")
        print(f"wrote {out}")
        return
    blocks = []
    for speed in speeds:
        print(f"\n## step time, {'×'.join(map(str, speed))} body", flush=True)
        blocks.append(speed_block(speed, h, dt, a.speed_steps, pbd_py, vbd_py))
    if blocks:
        results["speed"], results["speed_more"] = blocks[0], blocks[1:]

    results["meta"]["loadavg_end"] = os.getloadavg()
    results["meta"]["seconds"] = time.perf_counter() - t_start
    report(results)
    print(f"\ntotal {results['meta']['seconds']:.0f} s")
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=1, default=float) + "\n")
    print(f"wrote {out}")
    if a.plot:
        plot(results, a.plot)
        print(f"wrote {a.plot}")


if __name__ == "__main__":
    main()
