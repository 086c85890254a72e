//! What a second thread can give on this machine: a compute-bound loop, a STREAM-like copy
//! (64 MiB arrays, beyond the caches) and a position-based step of an n³ lattice, each timed on
//! 1 and 2 threads, interleaved, `rounds` times; prints medians and the 2-thread speed-ups.
//!
//! `cargo run --release --example scaling_probe -- [n] [rounds]`
use opsim_core::op::OpSolver;
use opsim_core::settings::Params;
use opsim_core::shape_match::Mode;
use opsim_core::state::{BodySpec, GroupSpec, State};
use opsim_core::Vec3;
use rayon::prelude::*;
use std::time::Instant;

fn main() {
    let args: Vec<usize> = std::env::args()
        .skip(1)
        .map(|a| a.parse().unwrap())
        .collect();
    let n = args.first().copied().unwrap_or(20);
    let rounds = args.get(1).copied().unwrap_or(7);
    let pools: Vec<rayon::ThreadPool> = [1, 2]
        .iter()
        .map(|&t| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(t)
                .build()
                .unwrap()
        })
        .collect();
    let len = 8 << 20; // 8 Mi f64 = 64 MiB per array
    let src = vec![1.0f64; len];
    let mut dst = vec![0.0f64; len];
    let mut st = lattice_state(n);
    let mut op = OpSolver::default();
    let params = Params::default();
    let mut contact = opsim_core::contact::ContactSolver::default();
    op.step(&mut st, &params, &mut contact, 0.0);
    let mut t = [
        [Vec::new(), Vec::new()],
        [Vec::new(), Vec::new()],
        [Vec::new(), Vec::new()],
    ];
    for _ in 0..rounds {
        for (p, pool) in pools.iter().enumerate() {
            pool.install(|| {
                // Compute: 8 independent multiply-add chains per work item, no memory traffic.
                let c = Instant::now();
                let s: f64 = (0..64u64)
                    .into_par_iter()
                    .map(|i| {
                        let mut a = [1.0 + i as f64 * 1e-9; 8];
                        for _ in 0..400_000 {
                            for v in a.iter_mut() {
                                *v = *v * 0.999_999_9 + 1e-7;
                            }
                        }
                        a.iter().sum::<f64>()
                    })
                    .sum();
                std::hint::black_box(s);
                t[0][p].push(c.elapsed().as_secs_f64());
                // STREAM copy.
                let c = Instant::now();
                for _ in 0..4 {
                    dst.par_chunks_mut(1 << 16)
                        .zip(src.par_chunks(1 << 16))
                        .for_each(|(d, s)| d.copy_from_slice(s));
                }
                std::hint::black_box(&dst);
                t[1][p].push(c.elapsed().as_secs_f64() / 4.0);
                // The step.
                let c = Instant::now();
                for _ in 0..5 {
                    op.step(&mut st, &params, &mut contact, 0.0);
                }
                t[2][p].push(c.elapsed().as_secs_f64() / 5.0);
            });
        }
    }
    let names = ["compute loop", "STREAM copy", "opsim step"];
    for (name, v) in names.iter().zip(t.iter_mut()) {
        let m1 = median(&mut v[0]);
        let m2 = median(&mut v[1]);
        let extra = if *name == "STREAM copy" {
            let gb = 2.0 * (len * 8) as f64 / 1e9;
            format!(" ({:.1} / {:.1} GB/s)", gb / m1, gb / m2)
        } else {
            String::new()
        };
        println!(
            "{name:<13} 1 thread {:8.3} ms, 2 threads {:8.3} ms: speed-up {:.2}×{extra}",
            m1 * 1e3,
            m2 * 1e3,
            m1 / m2
        );
    }
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

fn lattice_state(n: usize) -> State {
    let h = 0.05;
    let mut pos = Vec::new();
    for i in 0..n {
        for j in 0..n {
            for k in 0..n {
                pos.push(Vec3::new(i as f64 + 0.5, j as f64 + 0.5, k as f64 + 0.5) * h);
            }
        }
    }
    let np = pos.len();
    let edges = opsim_core::neighbors::radius_edges(&pos, 1.75 * h).unwrap();
    let spec = BodySpec {
        masses: vec![0.125; np],
        pinned: pos.iter().map(|p| p.x < h).collect(),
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
    st
}
