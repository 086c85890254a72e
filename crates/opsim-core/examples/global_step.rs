//! Candidates for the physical solver's direct global step, on lattices and an irregular body
//! (19-member groups; `GS_MEMBERS=27` for 27): solver build time, wall and CPU ms per step, CG
//! iterations per round, and how far the positions move from faer's after six steps; plain OP
//! on the same body for comparison.
//!
//! `cargo run --release --example global_step -- [table|profile|accuracy] [threads] [sparse|band|twolevel|auto]`
//! `cargo run --release --example global_step -- compare FILE...`
//!
//! `table` (default): the candidates on 10³, 20³, 30³ and the irregular body (`GS_CASES=12`
//! picks cases by index). `profile`: where a 20³ physical step's time goes (phase timers of
//! [`opsim_core::physical::profile`]), against a plain-OP step of the same lattice.
//! `accuracy`: a 20³ cube's far-face sag over 2 s with faer's solve and the two-level one.
//! `GS_BODY=FILE` makes `profile` and `accuracy` use a calibrated body dumped from Python
//! (`benchmarks/dump_material_body.py`: `Material.body_box` with its stiffness and affine
//! terms); `compare FILE...` times such bodies before and after this session's changes to the
//! iterative global step ([`opsim_core::physical::set_legacy_global`]) against plain OP.
//! `GS_SCHEME=midpoint`, `GS_METHOD=newton`, `GS_ITERS=n` choose the step `profile` and
//! `accuracy` run (default: implicit Euler, 10 local–global rounds, Anderson).
//! `factor`: the sparse factors' size and cost with faer's AMD and with the nested-dissection
//! ordering (`GS_ORDER=amd` makes the other modes use AMD).
use opsim_core::physical::affine::{AffineKind, AffineTerm};
use opsim_core::physical::{profile, set_direct_method, set_legacy_global, DirectMethod};
use opsim_core::settings::{Acceleration, Integrator, Params, PhysicalParams, Scheme, StepMethod};
use opsim_core::shape_match::Mode;
use opsim_core::state::{BodySpec, GroupSpec};
use opsim_core::world::World;
use opsim_core::{Mat3, Vec3};
use std::time::Instant;

/// Group radius `r` spacings: 1.5 gives 19-member groups (as `Material.body_box`), 1.75 gives 27.
fn body_r(pos: Vec<Vec3>, h: f64, r: f64) -> BodySpec {
    let n = pos.len();
    let edges = opsim_core::neighbors::radius_edges(&pos, r * h).unwrap();
    let mut pinned = vec![false; n];
    let xmin = pos.iter().map(|p| p.x).fold(f64::INFINITY, f64::min);
    for (i, p) in pos.iter().enumerate() {
        pinned[i] = p.x < xmin + 0.5 * h;
    }
    BodySpec {
        masses: vec![1000.0 * h * h * h; n],
        pinned,
        orientations: None,
        radii: vec![Vec3::repeat(0.5 * h); n],
        alpha: vec![1.0; n],
        oriented: false,
        groups: GroupSpec::Implicit(edges),
        mode: Mode::Rigid,
        beta: 0.0,
        plasticity: None,
        stiffness: Some(vec![1e5]),
        positions: pos,
    }
}

fn lattice(n: usize, h: f64) -> Vec<Vec3> {
    let mut v = Vec::new();
    for i in 0..n {
        for j in 0..n {
            for k in 0..n {
                v.push(Vec3::new(i as f64, j as f64, k as f64) * h);
            }
        }
    }
    v
}

/// A jittered, irregularly ordered cylinder (a stand-in for a mesh-sampled body).
fn irregular(n: usize, h: f64) -> Vec<Vec3> {
    let mut s: u64 = 7;
    let mut rnd = || {
        s = s
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (s >> 11) as f64 / (1u64 << 53) as f64 - 0.5
    };
    let mut v = Vec::new();
    let r = n as f64 / 2.0;
    for k in 0..2 * n {
        for i in 0..n {
            for j in 0..n {
                let (y, z) = (i as f64 - r + 0.5, j as f64 - r + 0.5);
                if y * y + z * z <= r * r {
                    v.push(Vec3::new(k as f64 + 0.3 * rnd(), y + 0.3 * rnd(), z + 0.3 * rnd()) * h);
                }
            }
        }
    }
    // Shuffle: a mesh sampler gives no lattice order.
    for i in (1..v.len()).rev() {
        let j = ((rnd() + 0.5) * (i + 1) as f64) as usize % (i + 1);
        v.swap(i, j);
    }
    v
}

/// Implicit Euler, direct global step, 10 rounds, Anderson (depth 5, Python's default).
/// The physical step profiled: implicit Euler, 10 local–global rounds with Anderson, unless
/// `GS_SCHEME` (`midpoint`), `GS_METHOD` (`newton`) or `GS_ITERS` say otherwise.
fn phys_params() -> Params {
    let var = |k: &str| std::env::var(k).ok();
    Params {
        integrator: Integrator::Physical,
        iterations: var("GS_ITERS").and_then(|v| v.parse().ok()).unwrap_or(10),
        physical: PhysicalParams {
            acceleration: Acceleration::Anderson { depth: 5 },
            scheme: var("GS_SCHEME").map_or(Scheme::ImplicitEuler, |v| {
                Scheme::parse(&v).expect("GS_SCHEME")
            }),
            method: var("GS_METHOD").map_or(StepMethod::LocalGlobal, |v| {
                StepMethod::parse(&v).expect("GS_METHOD")
            }),
            ..PhysicalParams::default()
        },
        ..Params::default()
    }
}

/// CPU time of this process (ms; user + system, from /proc/self/stat): what a step costs
/// regardless of how the shared machine's cores were time-sliced between jobs.
fn cpu_ms() -> f64 {
    let Ok(stat) = std::fs::read_to_string("/proc/self/stat") else {
        return f64::NAN;
    };
    // Fields after the command name (which is in parentheses): utime is the 14th field.
    let rest = &stat[stat.rfind(')').map_or(0, |i| i + 2)..];
    let f: Vec<f64> = rest
        .split_whitespace()
        .map(|v| v.parse().unwrap_or(0.0))
        .collect();
    // SAFETY-free: clock ticks are 100 per second on Linux.
    (f[11] + f[12]) * 10.0
}

fn median_step(w: &mut World, reps: usize) -> f64 {
    let mut times = Vec::new();
    for _ in 0..reps {
        let t = Instant::now();
        w.step(1).unwrap();
        times.push(t.elapsed().as_secs_f64() * 1e3);
    }
    times.sort_by(f64::total_cmp);
    times[times.len() / 2]
}

/// A body dumped from Python (`benchmarks/dump_material_body.py`): the calibrated
/// `Material.body_box` with its stiffness and affine terms, exactly as the Python API sets them.
fn load_body(path: &str) -> (BodySpec, Vec<AffineTerm>) {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{path}: {e}"));
    let mut lines = text.lines();
    let head: Vec<usize> = lines
        .next()
        .unwrap()
        .split_whitespace()
        .map(|v| v.parse().unwrap())
        .collect();
    let (np, ne, nt) = (head[0], head[1], head[2]);
    let (mut pos, mut masses, mut pinned) = (Vec::new(), Vec::new(), Vec::new());
    for _ in 0..np {
        let v: Vec<f64> = lines
            .next()
            .unwrap()
            .split_whitespace()
            .map(|v| v.parse().unwrap())
            .collect();
        pos.push(Vec3::new(v[0], v[1], v[2]));
        masses.push(v[3]);
        pinned.push(v[4] != 0.0);
    }
    let k: Vec<f64> = lines
        .next()
        .unwrap()
        .split_whitespace()
        .map(|v| v.parse().unwrap())
        .collect();
    let edges: Vec<[u32; 2]> = (0..ne)
        .map(|_| {
            let v: Vec<u32> = lines
                .next()
                .unwrap()
                .split_whitespace()
                .map(|v| v.parse().unwrap())
                .collect();
            [v[0], v[1]]
        })
        .collect();
    let mut heads = Vec::new();
    for _ in 0..nt {
        let v: Vec<&str> = lines.next().unwrap().split_whitespace().collect();
        let m: Vec<f64> = v[2..].iter().map(|x| x.parse().unwrap()).collect();
        heads.push((
            v[0].parse::<usize>().unwrap(),
            AffineKind::parse(v[1]).unwrap(),
            Mat3::from_row_slice(&m),
        ));
    }
    let nb: usize = lines.next().unwrap().trim().parse().unwrap();
    let b: Vec<Vec3> = (0..nb)
        .map(|_| {
            let v: Vec<f64> = lines
                .next()
                .unwrap()
                .split_whitespace()
                .map(|v| v.parse().unwrap())
                .collect();
            Vec3::new(v[0], v[1], v[2])
        })
        .collect();
    let h = 0.01;
    let spec = BodySpec {
        masses,
        pinned,
        orientations: None,
        radii: vec![Vec3::repeat(0.5 * h); np],
        alpha: vec![1.0; np],
        oriented: false,
        groups: GroupSpec::Implicit(edges),
        mode: Mode::Rigid,
        beta: 0.0,
        plasticity: None,
        stiffness: Some(k),
        positions: pos,
    };
    // Group sizes follow from the edges: the world's groups, member order as built.
    let mut w = World::new(phys_params()).unwrap();
    w.add_body(&spec).unwrap();
    let g = w.groups();
    let mut terms = Vec::new();
    let mut off = 0;
    for (grp, kind, metric) in heads {
        let n = g.range(grp).len();
        terms.push(AffineTerm {
            group: grp,
            kind,
            metric,
            b: b[off..off + n].to_vec(),
        });
        off += n;
    }
    (spec, terms)
}

/// Profile of a dumped calibrated body (`GS_BODY=path`): ms per step and where it goes.
fn profile_file(path: &str, threads: usize) {
    let (spec, terms) = load_body(path);
    let mut op = World::new(Params::default()).unwrap();
    op.set_threads(threads).unwrap();
    op.add_body(&spec).unwrap();
    op.step(2).unwrap();
    let op_ms = median_step(&mut op, 7);
    let mut w = World::new(Params {
        gravity: Vec3::new(0.0, 0.0, -9.81),
        ..phys_params()
    })
    .unwrap();
    w.set_threads(threads).unwrap();
    w.add_body(&spec).unwrap();
    w.set_affine_terms(terms).unwrap();
    // The first step builds the solvers (and H₀ for a quasi-Newton or finished midpoint step).
    let c0 = cpu_ms();
    w.step(1).unwrap();
    let first = cpu_ms() - c0;
    w.step(1).unwrap();
    let label = format!(
        "{path} ({} particles), {threads} thread(s), first step {first:.0} CPU ms",
        spec.positions.len()
    );
    print_profile(&mut w, &label, op_ms);
}

/// Steps `w` 7 times with the phase timers on and prints "`label`: physical … ms/step", the CG
/// iterations per round and where the time goes (`op_ms`: plain OP's step for comparison).
fn print_profile(w: &mut World, label: &str, op_ms: f64) {
    let reps = 7;
    profile::take();
    profile::take_iterations();
    let t = Instant::now();
    let c0 = cpu_ms();
    w.step(reps).unwrap();
    let cpu = (cpu_ms() - c0) / reps as f64;
    let total = t.elapsed().as_secs_f64() * 1e3 / reps as f64;
    let ph = profile::take();
    let (solves, iters) = profile::take_iterations();
    println!(
        "{label}, {:?}: physical {total:.1} ms/step ({cpu:.0} CPU ms), plain OP {op_ms:.1} \
         ms/step, {:.1} CG iterations per round",
        opsim_core::physical::direct_method(),
        iters as f64 / solves.max(1) as f64
    );
    let mut acc = 0.0;
    for (j, (name, s)) in profile::PHASES.iter().zip(ph).enumerate() {
        let ms = s * 1e3 / reps as f64;
        if j < profile::TOP {
            acc += ms;
        }
        println!("  {name:<16} {ms:8.2} ms  {:5.1}%", 100.0 * ms / total);
    }
    println!("  {:<16} {:8.2} ms", "other", total - acc);
}

fn profile_main(threads: usize) {
    if let Ok(path) = std::env::var("GS_BODY") {
        profile_file(&path, threads);
        return;
    }
    let h = 0.01;
    let n = 20;
    println!("20³ lattice, {threads} thread(s), implicit Euler, 10 rounds, Anderson; ms per step");
    let radii: Vec<f64> = match std::env::var("GS_MEMBERS").as_deref() {
        Ok("19") => vec![1.5],
        Ok("27") => vec![1.75],
        _ => vec![1.5, 1.75],
    };
    for r in radii {
        let spec = body_r(lattice(n, h), h, r);
        let mut op = World::new(Params::default()).unwrap();
        op.set_threads(threads).unwrap();
        op.add_body(&spec).unwrap();
        op.step(2).unwrap();
        let op_ms = median_step(&mut op, 7);
        let mut w = World::new(phys_params()).unwrap();
        w.set_threads(threads).unwrap();
        w.add_body(&spec).unwrap();
        w.step(2).unwrap();
        let members = if r < 1.6 { 19 } else { 27 };
        print_profile(&mut w, &format!("{members}-member groups"), op_ms);
    }
}

/// How much the iterative solve changes a trajectory: a 20³ cube (19-member groups, k = 1e5,
/// one face pinned) released at rest under gravity, 120 steps of implicit Euler at dt = 1/60,
/// 10 rounds, Anderson; the far face's mean vertical displacement with each solver.
fn accuracy_main(threads: usize) {
    let h = 0.01;
    let (spec, terms) = match std::env::var("GS_BODY") {
        Ok(path) => load_body(&path),
        Err(_) => (body_r(lattice(20, h), h, 1.5), Vec::new()),
    };
    let steps: usize = std::env::var("GS_STEPS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(120);
    let xmax = spec.positions.iter().map(|p| p.x).fold(f64::MIN, f64::max);
    let far: Vec<usize> = (0..spec.positions.len())
        .filter(|&i| spec.positions[i].x > xmax - 0.5 * h)
        .collect();
    let mut runs = Vec::new();
    for m in [DirectMethod::Sparse, DirectMethod::TwoLevel] {
        set_direct_method(m);
        let mut w = World::new(phys_params()).unwrap();
        w.set_threads(threads).unwrap();
        w.add_body(&spec).unwrap();
        if !terms.is_empty() {
            w.set_affine_terms(terms.clone()).unwrap();
        }
        let z0: f64 = far.iter().map(|&i| w.particles().x[i].z).sum::<f64>() / far.len() as f64;
        let mut zs = Vec::new();
        profile::take_iterations();
        let c0 = cpu_ms();
        for _ in 0..steps {
            w.step(1).unwrap();
            let z: f64 = far.iter().map(|&i| w.particles().x[i].z).sum::<f64>() / far.len() as f64;
            zs.push(z0 - z);
        }
        let cpu = (cpu_ms() - c0) / steps as f64;
        let (solves, its) = profile::take_iterations();
        println!(
            "{m:?}: {:.1} CG iterations per round, {cpu:.0} CPU ms per step (mean of {steps}, \
             solver build included)",
            its as f64 / solves.max(1) as f64
        );
        runs.push(zs);
    }
    let peak = runs[0].iter().cloned().fold(0.0, f64::max);
    let dmax = runs[0]
        .iter()
        .zip(&runs[1])
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max);
    let half = steps / 2;
    let last = |v: &[f64]| v[half..].iter().sum::<f64>() / (steps - half) as f64;
    println!(
        "far-face sag over 2 s: peak {:.4e} m (sparse); largest difference two-level − sparse \
         {:.2e} m = {:.3}% of the peak; mean over the last second {:.6e} vs {:.6e} m \
         ({:+.2e} relative); final {:.6e} vs {:.6e}",
        peak,
        dmax,
        100.0 * dmax / peak,
        last(&runs[0]),
        last(&runs[1]),
        last(&runs[1]) / last(&runs[0]) - 1.0,
        runs[0][steps - 1],
        runs[1][steps - 1]
    );
}

/// `compare FILE...`: calibrated bodies dumped from Python (`benchmarks/dump_material_body.py`),
/// each timed in one run: plain OP, then the physical step (Auto) with the previous session's
/// iterative global step (`set_legacy_global(true)`) and with the current one, on 1 and 2
/// threads; wall ms (median of `GS_REPS` steps, default 5, at least 25 below 3,000
/// particles, after 2 warm-up steps) and CPU ms (mean per step, this process, from
/// /proc/self/stat).
fn compare_main(files: &[String]) {
    let reps: usize = std::env::var("GS_REPS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(5);
    println!(
        "calibrated bodies (Material, E = 1e6 Pa, nu = 0.45, rho = 1000, h = 1 cm), dt = 1/60, \
         10 rounds, Anderson, implicit Euler; wall ms = median of {reps} steps, CPU ms = mean"
    );
    println!(
        "| body | particles | threads | plain OP wall / CPU ms | physical before wall / CPU ms \
         | physical after wall / CPU ms | CG its/round before / after | after / plain OP (CPU) |"
    );
    println!("|---|---:|---:|---:|---:|---:|---:|---:|");
    for path in files {
        let (spec, terms) = load_body(path);
        // The CPU clock ticks in 10 ms: small bodies take more steps.
        let reps = if spec.positions.len() < 3000 {
            reps.max(25)
        } else {
            reps
        };
        let name = std::path::Path::new(path)
            .file_stem()
            .map_or(path.clone(), |s| s.to_string_lossy().into_owned());
        for threads in [1, 2] {
            let mut op = World::new(Params::default()).unwrap();
            op.set_threads(threads).unwrap();
            op.add_body(&spec).unwrap();
            op.step(2).unwrap();
            let c0 = cpu_ms();
            let op_ms = median_step(&mut op, reps);
            let op_cpu = (cpu_ms() - c0) / reps as f64;
            let mut res = Vec::new();
            for legacy in [true, false] {
                set_legacy_global(legacy);
                let mut w = World::new(Params {
                    gravity: Vec3::new(0.0, 0.0, -9.81),
                    ..phys_params()
                })
                .unwrap();
                w.set_threads(threads).unwrap();
                w.add_body(&spec).unwrap();
                w.set_affine_terms(terms.clone()).unwrap();
                w.step(2).unwrap();
                profile::take_iterations();
                let c0 = cpu_ms();
                let ms = median_step(&mut w, reps);
                let cpu = (cpu_ms() - c0) / reps as f64;
                let (solves, its) = profile::take_iterations();
                res.push((ms, cpu, its as f64 / solves.max(1) as f64));
            }
            set_legacy_global(false);
            println!(
                "| {name} | {} | {threads} | {op_ms:.1} / {op_cpu:.0} | {:.1} / {:.0} | {:.1} / {:.0} \
                 | {:.1} / {:.1} | {:.1} |",
                spec.positions.len(),
                res[0].0,
                res[0].1,
                res[1].0,
                res[1].1,
                res[0].2,
                res[1].2,
                res[1].1 / op_cpu
            );
        }
    }
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if args.first().map(String::as_str) == Some("compare") {
        compare_main(&args[1..]);
        return;
    }
    if args.first().map(String::as_str) == Some("factor") {
        factor_main();
        return;
    }
    let threads: usize = args.get(1).map(|a| a.parse().unwrap()).unwrap_or(1);
    let methods: Vec<DirectMethod> = match args.get(2).map(String::as_str) {
        Some("sparse") => vec![DirectMethod::Sparse],
        Some("band") => vec![DirectMethod::Band],
        Some("twolevel") => vec![DirectMethod::TwoLevel],
        Some("auto") => vec![DirectMethod::Auto],
        _ => vec![
            DirectMethod::Sparse,
            DirectMethod::TwoLevel,
            DirectMethod::Band,
        ],
    };
    // GS_ORDER=amd / nd: faer's AMD or the nested dissection alone for the sparse factors
    // (default: the one with fewer factor entries).
    match std::env::var("GS_ORDER").as_deref() {
        Ok("amd") => {
            opsim_core::physical::set_factor_ordering(opsim_core::physical::FactorOrdering::Amd)
        }
        Ok("nd") => opsim_core::physical::set_factor_ordering(
            opsim_core::physical::FactorOrdering::NestedDissection,
        ),
        _ => {}
    }
    // GS_H0=f64: the quasi-Newton step's H₀ factored in double precision.
    if std::env::var("GS_H0").is_ok_and(|v| v == "f64") {
        opsim_core::physical::set_single_precision_hessian(false);
    }
    // GS_LEGACY=1: the previous session's iterative global step (`profile`, `accuracy`).
    set_legacy_global(std::env::var("GS_LEGACY").is_ok_and(|v| v == "1"));
    if args.first().map(String::as_str) == Some("accuracy") {
        accuracy_main(threads);
        return;
    }
    if args.first().map(String::as_str) == Some("profile") {
        for m in methods {
            set_direct_method(m);
            profile_main(threads);
        }
        return;
    }
    let h = 0.01;
    let r = if std::env::var("GS_MEMBERS").as_deref() == Ok("27") {
        1.75
    } else {
        1.5
    };
    let only = std::env::var("GS_CASES").unwrap_or_default();
    let cases: Vec<(String, Vec<Vec3>)> = vec![
        ("lattice 10³".into(), lattice(10, h)),
        ("lattice 20³".into(), lattice(20, h)),
        ("lattice 30³".into(), lattice(30, h)),
        ("irregular cylinder".into(), irregular(12, h)),
    ];
    println!(
        "{} thread(s), {}-member groups, implicit Euler, 10 rounds, Anderson; wall ms: median \
         of 5 steps; CPU ms: mean per step",
        threads,
        if r > 1.6 { 27 } else { 19 }
    );
    println!(
        "| body | particles | global solve | setup ms | step ms | step CPU ms | CG its/round \
         | max Δx vs sparse (m) | plain OP ms | plain OP CPU ms |"
    );
    println!("|---|---:|---|---:|---:|---:|---:|---:|---:|---:|");
    for (ci, (name, pos)) in cases.into_iter().enumerate() {
        if !only.is_empty() && !only.contains(&ci.to_string()) {
            continue;
        }
        let n = pos.len();
        let spec = body_r(pos, h, r);
        let mut op = World::new(Params::default()).unwrap();
        op.set_threads(threads).unwrap();
        op.add_body(&spec).unwrap();
        op.step(1).unwrap();
        let c0 = cpu_ms();
        let op_ms = median_step(&mut op, 5);
        let op_cpu = (cpu_ms() - c0) / 5.0;
        let mut reference: Option<Vec<Vec3>> = None;
        for &method in &methods {
            set_direct_method(method);
            let mut w = World::new(phys_params()).unwrap();
            w.set_threads(threads).unwrap();
            w.add_body(&spec).unwrap();
            let t = Instant::now();
            w.step(1).unwrap(); // builds the solver, then one step
            let first = t.elapsed().as_secs_f64() * 1e3;
            profile::take_iterations();
            let c0 = cpu_ms();
            let step = median_step(&mut w, 5);
            let cpu = (cpu_ms() - c0) / 5.0;
            let (solves, its) = profile::take_iterations();
            let x = w.particles().x.clone();
            let dx = match (&reference, method) {
                (None, DirectMethod::Sparse) => {
                    reference = Some(x);
                    "0".to_string()
                }
                (Some(x0), _) => format!(
                    "{:.1e}",
                    x.iter()
                        .zip(x0)
                        .map(|(a, b)| (a - b).norm())
                        .fold(0.0, f64::max)
                ),
                _ => "—".to_string(),
            };
            println!(
                "| {name} | {n} | {method:?} | {:.1} | {step:.1} | {cpu:.0} | {:.1} | {dx} | \
                 {op_ms:.1} | {op_cpu:.0} |",
                first - step,
                its as f64 / solves.max(1) as f64
            );
        }
    }
}

/// `factor`: the sparse factors with faer's AMD and with the geometric nested dissection
/// (`physical::ordering`) on 10³, 20³, 30³ lattices and the irregular body (one face pinned,
/// dt = 1/60): the scalar A_L of the direct step (three right-hand sides, as a round solves)
/// and the 3n pattern of the quasi-Newton step's H₀ (one right-hand side). Factor entries,
/// analysis, factorisation and median solve times (CPU time of the serial code's thread;
/// `GS_CASES` as in `table`; `GS_NO_H0_30=1` skips 30³'s H₀ pattern, ~3 GB and ~100 s).
fn factor_main() {
    use opsim_core::physical::{factor_stats, set_factor_ordering, FactorOrdering};
    let h = 0.01;
    let only = std::env::var("GS_CASES").unwrap_or_default();
    let cases: Vec<(String, Vec<Vec3>)> = vec![
        ("lattice 10³".into(), lattice(10, h)),
        ("lattice 20³".into(), lattice(20, h)),
        ("lattice 30³".into(), lattice(30, h)),
        ("irregular cylinder".into(), irregular(12, h)),
    ];
    println!("19-member groups, one face pinned, dt = 1/60; thread CPU ms");
    println!(
        "| body | system | rows | ordering | factor entries | analyse ms | factor ms | solve ms |"
    );
    println!("|---|---|---:|---|---:|---:|---:|---:|");
    for (ci, (name, pos)) in cases.into_iter().enumerate() {
        if !only.is_empty() && !only.contains(&ci.to_string()) {
            continue;
        }
        let spec = body_r(pos, h, 1.5);
        let mut w = World::new(phys_params()).unwrap();
        w.add_body(&spec).unwrap();
        let a = 3600.0;
        for (sys, dofs, rhs) in [("A_L", 1, 3), ("H₀ pattern", 3, 1)] {
            if dofs == 3 && ci == 2 && std::env::var("GS_NO_H0_30").is_ok_and(|v| v == "1") {
                continue;
            }
            for o in [
                FactorOrdering::Amd,
                FactorOrdering::NestedDissection,
                FactorOrdering::Smaller,
            ] {
                set_factor_ordering(o);
                let s = factor_stats(w.state(), a, dofs, rhs, 5).unwrap();
                println!(
                    "| {name} | {sys} | {} | {o:?} | {} | {:.1} | {:.1} | {:.2} |",
                    s.rows,
                    s.nnz,
                    s.analyse_s * 1e3,
                    s.factor_s * 1e3,
                    s.solve_s * 1e3
                );
            }
        }
    }
    set_factor_ordering(FactorOrdering::Smaller);
}
