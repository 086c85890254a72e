//! Steps a lattice of oriented particles with 27-member groups and prints where a step's time
//! goes (phase timers of the position-based solver); for profiling the hot loop.
//!
//! `cargo run --release --example step_profile -- [n] [steps] [threads] [box|ball|cylinder|jitter]`
//!
//! `box` (default): the n³ lattice. `ball`: the lattice sites inside the ball of diameter n h
//! (a mesh filled on a lattice: a partial lattice, box sums over its bounding lattice);
//! `cylinder`: those inside the cylinder of diameter n h along x.
//! `jitter`: the n³ box sampled irregularly (jittered, shuffled particle order), so that no
//! body takes the box-sum path. `file:PATH`: the positions in PATH (little-endian f64 triples,
//! e.g. a blue-noise sampling), the particles with x < min x + h/2 pinned. `CONTACT=0` turns
//! particle–particle contact off (what `bench_step.py` measures); `OPSIM_KERNEL` and
//! `OPSIM_ROWS` select the kernel and the rows of the membership loops; `OPSIM_FUSED=0` turns the
//! fused rounds of the box-sum path off; `BOXSUMS=0` turns the box-sum path off. `WINDOW=k`
//! prints each block of k steps' median time (built with `--features rotation-stats`: and the
//! lane rotation's iterations per batch, restarts and trigonometric updates per step).
use opsim_core::op::{OpSolver, PHASES};
use opsim_core::settings::Params;
use opsim_core::shape_match::Mode;
use opsim_core::state::{BodySpec, GroupSpec, State};
use opsim_core::Vec3;

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let num = |i: usize, d: usize| args.get(i).map(|a| a.parse().unwrap()).unwrap_or(d);
    let (n, steps, threads) = (num(0, 20), num(1, 100), num(2, 1));
    let shape = args.get(3).map(String::as_str).unwrap_or("box").to_string();
    let mesh = shape == "jitter";
    let h = 0.05;
    let mut pos = Vec::new();
    for i in 0..n {
        for j in 0..n {
            for k in 0..n {
                pos.push(Vec3::new(i as f64 + 0.5, j as f64 + 0.5, k as f64 + 0.5) * h);
            }
        }
    }
    if let Some(path) = shape.strip_prefix("file:") {
        let bytes = std::fs::read(path).unwrap();
        let v: Vec<f64> = bytes
            .chunks_exact(8)
            .map(|c| f64::from_le_bytes(c.try_into().unwrap()))
            .collect();
        pos = v
            .chunks_exact(3)
            .map(|c| Vec3::new(c[0], c[1], c[2]))
            .collect();
    }
    if shape == "ball" {
        let c = Vec3::repeat(0.5 * n as f64 * h);
        pos.retain(|p| (p - c).norm() < 0.5 * n as f64 * h);
    }
    if shape == "cylinder" {
        // The sites inside the cylinder of diameter n h along x (π/4 of its bounding lattice).
        let c = 0.5 * n as f64 * h;
        pos.retain(|p| ((p.y - c).powi(2) + (p.z - c).powi(2)).sqrt() < c);
    }
    if mesh {
        // Deterministic jitter and shuffle (a linear congruential generator).
        let mut s: u64 = 12345;
        let mut rnd = || {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (s >> 11) as f64 / (1u64 << 53) as f64
        };
        for p in pos.iter_mut() {
            *p += Vec3::new(rnd() - 0.5, rnd() - 0.5, rnd() - 0.5) * (0.2 * h);
        }
        for i in (1..pos.len()).rev() {
            let j = (rnd() * (i + 1) as f64) as usize;
            pos.swap(i, j);
        }
    }
    let np = pos.len();
    let x_pin = if shape.starts_with("file:") {
        pos.iter().map(|p| p.x).fold(f64::INFINITY, f64::min) + 0.5 * h
    } else {
        h
    };
    let edges = opsim_core::neighbors::radius_edges(&pos, 1.75 * h).unwrap();
    let spec = BodySpec {
        masses: vec![0.125; np],
        pinned: pos.iter().map(|p| p.x < x_pin).collect(),
        orientations: None,
        radii: vec![Vec3::repeat(0.5 * h); np],
        oriented: true,
        groups: GroupSpec::Implicit(edges),
        mode: Mode::Rigid,
        beta: 0.0,
        alpha: vec![1.0; np],
        plasticity: None,
        stiffness: None,
        positions: pos,
    };
    let mut st = State::default();
    st.add_body(&spec).unwrap();
    let mut params = Params::default();
    // CONTACT=0: particle-particle contact off (as `bench_step.py`, `World(contact=False)`).
    params.contact.enabled = std::env::var("CONTACT").map_or(true, |v| v != "0");
    let mut op = OpSolver::default();
    // BOXSUMS=0: the membership loop even for lattice bodies.
    if std::env::var("BOXSUMS").is_ok_and(|v| v == "0") {
        op.set_box_sums(false);
    }
    if let Ok(r) = std::env::var("OPSIM_ROWS") {
        op.set_rows(r.parse().unwrap()).unwrap();
    }
    let mut contact = opsim_core::contact::ContactSolver::default();
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap();
    pool.install(|| {
        op.step(&mut st, &params, &mut contact, 0.0);
        // NOPHASES=1: no phase timers (they read /proc at every phase, which costs at 1000
        // particles; for `perf` and plain timings).
        let phases = std::env::var_os("NOPHASES").is_none();
        op.set_profiling(phases);
        let (mut wall, mut cpu) = (Vec::new(), Vec::new());
        #[cfg(feature = "rotation-stats")]
        let mut counts = vec![opsim_core::polar_simd::stats::get()];
        for _ in 0..steps {
            let (t, c) = (std::time::Instant::now(), cpu_seconds());
            op.step(&mut st, &params, &mut contact, 0.0);
            wall.push(t.elapsed().as_secs_f64() * 1e3);
            cpu.push((cpu_seconds() - c) * 1e3);
            #[cfg(feature = "rotation-stats")]
            counts.push(opsim_core::polar_simd::stats::get());
        }
        // WINDOW=k: each block of k steps' median wall time (and, with the feature
        // `rotation-stats`, its rotation iterations): the sagging transient against later steps.
        if let Some(k) = std::env::var("WINDOW").ok().and_then(|v| v.parse::<usize>().ok()) {
            for b in 0..steps / k.max(1) {
                let r = b * k..(b + 1) * k;
                let (mut w, mut c) = (wall[r.clone()].to_vec(), cpu[r.clone()].to_vec());
                print!(
                    "  steps {:>4}..{:<4} median {:8.3} ms (CPU {:8.3})",
                    r.start + 1,
                    r.end,
                    median(&mut w),
                    median(&mut c)
                );
                #[cfg(feature = "rotation-stats")]
                {
                    let (a, z) = (counts[r.start], counts[r.end]);
                    let d: Vec<f64> = (0..5).map(|i| (z[i] - a[i]) as f64).collect();
                    print!(
                        ", {:.3} iterations per batch, per step {:.1} restarted, {:.1} unscaled, \
                         {:.1} trigonometric lane updates",
                        d[1] / d[0],
                        d[2] / k as f64,
                        d[3] / k as f64,
                        d[4] / k as f64
                    );
                }
                println!();
            }
        }
        let (total, med_wall, min_wall) = (
            wall.iter().sum::<f64>() / steps as f64,
            median(&mut wall),
            wall[0],
        );
        println!(
            "{n}^3{}: {total:.3} ms/step (median {med_wall:.3}, min {min_wall:.3}, CPU {:.3}), \
             {threads} threads, {} memberships, {} lattice bodies, kernel {:?}, rows {}",
            if shape == "box" {
                String::new()
            } else {
                format!(" ({shape})")
            },
            median(&mut cpu),
            st.groups.members.len(),
            op.lattice_body_count(),
            op.kernel(),
            op.rows()
        );
        let cs = contact.stats();
        println!(
            "  contact: {} candidate pairs, {} rebuilds, {:.3} ms/step broad phase, {:.3} ms/step pairs",
            cs.candidates,
            cs.rebuilds,
            cs.broad_seconds * 1e3 / steps as f64,
            cs.pair_seconds * 1e3 / steps as f64
        );
        if std::env::var_os("QUIET").is_some() || !phases {
            return;
        }
        let times = op.phase_times().unwrap();
        let total: f64 = times.seconds.iter().sum();
        let cpu_total: f64 = times.cpu_seconds.iter().sum();
        println!("  phase              wall ms/step        CPU ms/step (this thread)");
        for ((name, s), c) in PHASES.iter().zip(times.seconds).zip(times.cpu_seconds) {
            if s > 0.0 {
                println!(
                    "  {name:<18} {:8.3} {:5.1}%   {:8.3} {:5.1}%",
                    s * 1e3 / steps as f64,
                    100.0 * s / total,
                    c * 1e3 / steps as f64,
                    100.0 * c / cpu_total.max(1e-30)
                );
            }
        }
    });
}
/// Median (sorts `v`).
fn median(v: &mut [f64]) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

/// CPU time of every thread of this process (s), from /proc (0 where it cannot be read).
fn cpu_seconds() -> f64 {
    let Ok(dir) = std::fs::read_dir("/proc/self/task") else {
        return 0.0;
    };
    dir.filter_map(|e| std::fs::read_to_string(e.ok()?.path().join("schedstat")).ok())
        .filter_map(|s| s.split_whitespace().next()?.parse::<f64>().ok())
        .sum::<f64>()
        * 1e-9
}
