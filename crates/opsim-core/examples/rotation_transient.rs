//! What a rotation increment of at least `polar_simd::SMALL_ANGLE` (1e-2 rad) costs the lane
//! kernel: batches of warm-started rotation extractions whose warm start is off by δ about a
//! random axis, δ = 5e-3 (the first-order update) against δ = 2e-2 (the trigonometric update,
//! one lane at a time in scalar code). Both take two Newton steps (the first is not below
//! `ENGINE_STEP_TOL`, the second is), so the difference is the trigonometric update alone.
//!
//! `cargo run --release --example rotation_transient -- [matrices] [repeats]` (with
//! `--features rotation-stats`: and the iterations per batch and trigonometric updates, which
//! show the two windows differ in the update alone; the counters cost time, so time without).
use opsim_core::polar_simd::Batch;
use opsim_core::{Mat3, Quat, Vec3};

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let num = |i: usize, d: usize| args.get(i).map(|a| a.parse().unwrap()).unwrap_or(d);
    let (n, repeats) = (num(0, 8192), num(1, 200));
    let mut seed: u64 = 11;
    let mut rnd = move || {
        seed = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (seed >> 11) as f64 / (1u64 << 53) as f64 - 0.5
    };
    let mut unit = || Vec3::new(rnd(), rnd(), rnd()).normalize();
    let truth: Vec<Quat> = (0..n)
        .map(|_| Quat::from_scaled_axis(unit() * 0.5))
        .collect();
    let stretch = Mat3::from_diagonal(&Vec3::new(1.1, 0.95, 1.02));
    let a: Vec<Mat3> = truth
        .iter()
        .map(|q| q.to_rotation_matrix().into_inner() * stretch)
        .collect();
    let axes: Vec<Vec3> = (0..n).map(|_| unit()).collect();
    println!("{n} matrices, {repeats} repeats, CPU time of this thread per matrix");
    for round in 0..3 {
        for delta in [5e-3, 2e-2] {
            let start: Vec<Quat> = truth
                .iter()
                .zip(&axes)
                .map(|(q, ax)| Quat::from_scaled_axis(ax * delta) * q)
                .collect();
            let mut q = start.clone();
            let mut exits = vec![(false, false); n];
            #[cfg(feature = "rotation-stats")]
            let before = opsim_core::polar_simd::stats::get();
            let c0 = thread_cpu();
            for _ in 0..repeats {
                q.copy_from_slice(&start);
                pulp::Arch::new().dispatch(Batch {
                    a: &a,
                    q: &mut q,
                    exits: &mut exits,
                });
            }
            let ns = (thread_cpu() - c0) * 1e9 / (n * repeats) as f64;
            let err = q
                .iter()
                .zip(&truth)
                .map(|(a, b)| a.angle_to(b))
                .fold(0.0, f64::max);
            println!(
                "  round {round}: delta {delta:.0e} rad: {ns:6.1} ns per matrix \
                 (max error {err:.1e} rad)"
            );
            #[cfg(feature = "rotation-stats")]
            {
                let after = opsim_core::polar_simd::stats::get();
                let d: Vec<f64> = (0..5).map(|i| (after[i] - before[i]) as f64).collect();
                println!(
                    "    {:.3} iterations per batch, {:.3} trigonometric updates per matrix",
                    d[1] / d[0],
                    d[4] / (n * repeats) as f64
                );
            }
        }
    }
}

/// CPU time (s) of the calling thread (0 where /proc is missing).
fn thread_cpu() -> f64 {
    std::fs::read_to_string("/proc/thread-self/schedstat")
        .ok()
        .and_then(|s| s.split_whitespace().next()?.parse::<f64>().ok())
        .map_or(0.0, |ns| ns * 1e-9)
}
