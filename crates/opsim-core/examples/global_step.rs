//! Candidates for the physical solver's direct global step, on lattices and an irregular body:
//! factorisation time, solve time per iteration, and a whole physical step.
//! `cargo run --release --example global_step`
use opsim_core::physical::{set_direct_method, DirectMethod};
use opsim_core::settings::{Integrator, Params};
use opsim_core::shape_match::Mode;
use opsim_core::state::{BodySpec, GroupSpec};
use opsim_core::world::World;
use opsim_core::Vec3;
use std::time::Instant;

fn body(pos: Vec<Vec3>, h: f64) -> BodySpec {
    let n = pos.len();
    let edges = opsim_core::neighbors::radius_edges(&pos, 1.75 * h).unwrap();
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

fn main() {
    let h = 0.01;
    let cases: Vec<(String, Vec<Vec3>)> = vec![
        ("lattice 10^3".into(), lattice(10, h)),
        ("lattice 20^3".into(), lattice(20, h)),
        ("lattice 30^3".into(), lattice(30, h)),
        ("irregular cylinder".into(), irregular(12, h)),
    ];
    println!("| body | particles | method | factor ms | step ms (10 rounds) |");
    println!("|---|---:|---|---:|---:|");
    for (name, pos) in cases {
        let n = pos.len();
        for method in [DirectMethod::Sparse, DirectMethod::Band] {
            set_direct_method(method);
            let mut w = World::new(Params {
                integrator: Integrator::Physical,
                ..Params::default()
            })
            .unwrap();
            w.set_threads(1).unwrap();
            w.add_body(&body(pos.clone(), h)).unwrap();
            let t = Instant::now();
            w.step(1).unwrap(); // factors, then one step
            let first = t.elapsed().as_secs_f64() * 1e3;
            let mut times = Vec::new();
            for _ in 0..5 {
                let t = Instant::now();
                w.step(1).unwrap();
                times.push(t.elapsed().as_secs_f64() * 1e3);
            }
            times.sort_by(f64::total_cmp);
            let step = times[times.len() / 2];
            println!(
                "| {name} | {n} | {method:?} | {:.1} | {step:.1} |",
                first - step
            );
        }
    }
}
