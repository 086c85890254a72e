//! The contact pile of `benchmarks/bench_contact.py` built in Rust: twenty 10×10×10 lattices of
//! oriented particles (27-member groups, rigid mode) in two layers in a bin of five box
//! colliders, 10 iterations, dt = 1/60 s.
//!
//! `cargo test --release -p opsim-core --test contact_pile pile_phases -- --ignored --nocapture`
//! prints ms per step and the contact phases on 1 and 2 threads (the Python benchmark is the
//! reported measurement; this one is for profiling without the bindings).
//!
//! Tested: with the default contact settings the pile settles with no two particles of
//! different bodies closer than 0.9 of their radii sum (the rule of issue 13), checked by a
//! sweep over sorted x independent of the engine's broad phase; and it is the same bit for
//! bit on 1 and 2 threads.

mod common;

use common::lattice_body;
use opsim_core::contact::colliders::{ColliderDesc, ColliderShape};
use opsim_core::shape_match::Mode;
use opsim_core::world::World;
use opsim_core::{Quat, Real, Vec3};

const N: usize = 10;
const H: Real = 0.02;

fn rot_z(a: Real) -> Quat {
    Quat::from_axis_angle(&Vec3::z_axis(), a)
}

/// The benchmark's pile (without its random 5 mm jitter: a fixed pattern instead).
fn pile(threads: usize, passes: usize) -> World {
    let mut w = common::world(1.0 / 60.0, 10, Vec3::new(0.0, 0.0, -9.81));
    w.set_threads(threads).unwrap();
    w.update_params(|p| p.contact.passes = passes).unwrap();
    let (wall, bx, by) = (0.05, 0.9, 0.7);
    let boxc = |half: Vec3, pos: Vec3, mu: Real| {
        ColliderDesc::fixed(
            ColliderShape::Box { half_extents: half },
            pos,
            Quat::identity(),
            mu,
        )
    };
    w.add_collider(boxc(
        Vec3::new(bx / 2.0 + wall, by / 2.0 + wall, wall / 2.0),
        Vec3::new(0.0, 0.0, -wall / 2.0),
        0.5,
    ))
    .unwrap();
    for (sx, sy) in [(1.0, 0.0), (-1.0, 0.0), (0.0, 1.0), (0.0, -1.0)] {
        let half = if sx != 0.0 {
            Vec3::new(wall / 2.0, by / 2.0, 0.5)
        } else {
            Vec3::new(bx / 2.0, wall / 2.0, 0.5)
        };
        let pos = Vec3::new(sx * (bx + wall) / 2.0, sy * (by + wall) / 2.0, 0.5);
        w.add_collider(boxc(half, pos, 0.3)).unwrap();
    }
    let side = N as Real * H;
    let base = lattice_body([N, N, N], H, Vec3::repeat(-side / 2.0), true, Mode::Rigid);
    let layers = [(3, 0.0, 0.0), (2, 0.5 * (side + 0.02), 0.08)];
    let mut k = 0;
    for (layer, &(rows, shift, ang)) in layers.iter().enumerate() {
        let r = rot_z(ang);
        for i in 0..4 {
            for j in 0..rows {
                k += 1;
                let jitter = Vec3::new(
                    0.004 * ((k * 7 % 5) as Real / 4.0 - 0.5),
                    0.004 * ((k * 3 % 5) as Real / 4.0 - 0.5),
                    0.0,
                );
                let off = Vec3::new(
                    (i as Real - 1.5) * (side + 0.02),
                    (j as Real - 1.0) * (side + 0.02) + shift,
                    side / 2.0 + 0.005 + layer as Real * (side + 0.005),
                ) + jitter;
                let mut b = base.clone();
                for x in b.positions.iter_mut() {
                    *x = r * *x + off;
                }
                w.add_body(&b).unwrap();
            }
        }
    }
    w
}

/// Pairs of particles of different bodies closer than `ratio` of their radii sum (spheres),
/// and the smallest distance over radii sum among all pairs of different bodies within 1.0 of
/// it: a sweep over the particles sorted by x.
fn close_pairs(w: &World, ratio: Real) -> (usize, Real) {
    let p = w.particles();
    let r: Vec<Real> = p.radii.iter().map(|r| r.x).collect();
    let r_max = r.iter().cloned().fold(0.0, Real::max);
    let mut order: Vec<usize> = (0..p.x.len()).collect();
    order.sort_by(|&a, &b| p.x[a].x.total_cmp(&p.x[b].x));
    let (mut close, mut min) = (0, 1.0);
    for (k, &i) in order.iter().enumerate() {
        for &j in &order[k + 1..] {
            if p.x[j].x - p.x[i].x >= 2.0 * r_max {
                break;
            }
            if p.body[i] == p.body[j] {
                continue;
            }
            let q = (p.x[i] - p.x[j]).norm() / (r[i] + r[j]);
            min = Real::min(min, q);
            close += (q < ratio) as usize;
        }
    }
    (close, min)
}

#[test]
fn settled_pile_keeps_bodies_apart() {
    // Default contact passes: the final projection after each step's last round keeps the
    // soft boxes out of each other (without it 8,000-12,000 pairs of this pile were closer
    // than 0.9 of the radii sum after 30-180 steps, at 0.42-0.5 of it).
    let passes = opsim_core::settings::ContactParams::default().passes;
    let mut w = pile(2, passes);
    for k in 1..=4 {
        w.step(30).unwrap();
        let (close, min) = close_pairs(&w, 0.9);
        eprintln!(
            "after {} steps: {close} pairs below 0.9 of the radii sum, min {min:.3}",
            30 * k
        );
        assert_eq!(
            close,
            0,
            "after {} steps: closest {min:.3} of the radii sum",
            30 * k
        );
    }
    // The upper layer rests on the lower (sagging into its gaps), not on the floor: its mean
    // height stays above one box side (0.2 m).
    let p = w.particles();
    let upper: Vec<Real> = (12 * N * N * N..p.x.len()).map(|i| p.x[i].z).collect();
    let mean = upper.iter().sum::<Real>() / upper.len() as Real;
    assert!(mean > 0.15, "upper layer mean height {mean}");
}

#[test]
fn pile_is_the_same_on_one_two_and_three_threads() {
    let mut a = pile(1, 1);
    a.step(20).unwrap();
    let sa = a.contact_stats();
    assert!(sa.active_pairs > 1000);
    // Partial rebuilds (only the moved particles refreshed) are among the rebuilds compared.
    assert!(sa.partial_rebuilds > 0, "{sa:?}");
    for threads in [2, 3] {
        let mut b = pile(threads, 1);
        b.step(20).unwrap();
        let same = a.particles().x.iter().zip(&b.particles().x).all(|(p, q)| {
            p.iter()
                .zip(q.iter())
                .all(|(u, v)| u.to_bits() == v.to_bits())
        });
        assert!(same, "1 and {threads} threads differ");
        let sb = b.contact_stats();
        assert_eq!(
            (
                sa.rebuilds,
                sa.partial_rebuilds,
                sa.refreshed,
                sa.final_passes
            ),
            (
                sb.rebuilds,
                sb.partial_rebuilds,
                sb.refreshed,
                sb.final_passes
            )
        );
    }
}

#[test]
#[ignore]
fn pile_phases() {
    let steps = 60;
    for passes in [1, 4] {
        for threads in [1, 2] {
            let mut w = pile(threads, passes);
            w.step(180).unwrap();
            let s0 = w.contact_stats();
            let t0 = std::time::Instant::now();
            w.step(steps).unwrap();
            let total = t0.elapsed().as_secs_f64() / steps as f64;
            let s1 = w.contact_stats();
            let per = |a: f64, b: f64| 1e3 * (b - a) / steps as f64;
            eprintln!(
                "passes {passes} threads {threads}: {:.2} ms/step, contact {:.2} ms \
                 (broad {:.2}, pairs {:.2}, colliders {:.2}, velocity {:.2}), {:.2} rebuilds/step, \
                 {} candidates, {} active pairs, {} collider contacts",
                1e3 * total,
                per(s0.seconds, s1.seconds),
                per(s0.broad_seconds, s1.broad_seconds),
                per(s0.pair_seconds, s1.pair_seconds),
                per(s0.collider_seconds, s1.collider_seconds),
                per(s0.velocity_seconds, s1.velocity_seconds),
                (s1.rebuilds - s0.rebuilds) as f64 / steps as f64,
                s1.candidates,
                s1.active_pairs,
                s1.collider_contacts,
            );
            if threads == 1 {
                // The broad phase alone on the settled pile (pairs of different bodies): the
                // dense grid and the sorted cells, best of 5 each.
                let p = w.particles();
                let r: Vec<Real> = p.radii.iter().map(|r| r.max()).collect();
                let body = &p.body;
                let keep = |i: usize, j: usize| body[i] != body[j];
                let best = |f: &dyn Fn() -> usize| {
                    (0..5)
                        .map(|_| {
                            let t0 = std::time::Instant::now();
                            let n = f();
                            (1e3 * t0.elapsed().as_secs_f64(), n)
                        })
                        .fold((f64::INFINITY, 0), |a, b| if b.0 < a.0 { b } else { a })
                };
                use opsim_core::contact::broad::{candidate_pairs, candidate_pairs_sorted};
                let (tg, n) = best(&|| candidate_pairs(&p.x, &r, 0.01, keep).len());
                let (ts, m) = best(&|| candidate_pairs_sorted(&p.x, &r, 0.01, keep).len());
                assert_eq!(n, m);
                eprintln!("  broad phase, {n} pairs: grid {tg:.2} ms, sorted cells {ts:.2} ms");
            }
        }
    }
}

/// Verlet rebuilds of a 20³ box pinned at one face sagging under gravity (self-contact on):
/// `cargo test --release -p opsim-core --test contact_pile sagging_rebuilds -- --ignored
/// --nocapture`.
#[test]
#[ignore]
fn sagging_rebuilds() {
    let mut w = common::world(1.0 / 60.0, 10, Vec3::new(0.0, 0.0, -9.81));
    let mut b = lattice_body([20, 20, 20], H, Vec3::zeros(), true, Mode::Linear);
    for (p, x) in b.pinned.iter_mut().zip(&b.positions) {
        *p = x.x < H;
    }
    w.add_body(&b).unwrap();
    // The plain criterion (some particle moved half the skin, one radius, since the last
    // build) checked at the end of each step only: a lower bound of its rebuilds.
    let skin = 0.5 * H;
    let mut x_ref = w.particles().x.clone();
    let mut plain = 1; // the first build
    let t0 = std::time::Instant::now();
    for step in 0..161 {
        if step == 41 {
            let s = w.contact_stats();
            eprintln!(
                "20^3 box pinned at one face: {} rebuilds in 41 steps (the plain criterion at \
                 step ends: {plain}), broad {:.2} of {:.2} ms per step",
                s.rebuilds,
                1e3 * s.broad_seconds / 41.0,
                1e3 * t0.elapsed().as_secs_f64() / 41.0
            );
        }
        w.step(1).unwrap();
        let x = &w.particles().x;
        if x.iter()
            .zip(&x_ref)
            .any(|(a, b)| (a - b).norm() > 0.5 * skin)
        {
            plain += 1;
            x_ref.clone_from(x);
        }
    }
    let s = w.contact_stats();
    eprintln!(
        "  after 161 steps: {} rebuilds (the plain criterion at step ends: {plain})",
        s.rebuilds
    );
}

/// The pile stepped for profiling (`perf record`): `PILE_SETTLE` (180) steps, then `PILE_STEPS`
/// (60) timed, on `PILE_THREADS` (1) threads.
#[test]
#[ignore]
fn pile_profile() {
    let env = |k: &str, d: usize| {
        std::env::var(k)
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(d)
    };
    let mut w = pile(env("PILE_THREADS", 1), 1);
    w.step(env("PILE_SETTLE", 180)).unwrap();
    let s0 = w.contact_stats();
    let steps = env("PILE_STEPS", 60);
    let t0 = std::time::Instant::now();
    w.step(steps).unwrap();
    let s1 = w.contact_stats();
    let per = |a: f64, b: f64| 1e3 * (b - a) / steps as f64;
    eprintln!(
        "{:.2} ms/step, contact {:.2} (broad {:.2}, pairs {:.2}, colliders {:.2}, velocity {:.2}), \
         {:.2} rebuilds/step, {} candidates",
        1e3 * t0.elapsed().as_secs_f64() / steps as f64,
        per(s0.seconds, s1.seconds),
        per(s0.broad_seconds, s1.broad_seconds),
        per(s0.pair_seconds, s1.pair_seconds),
        per(s0.collider_seconds, s1.collider_seconds),
        per(s0.velocity_seconds, s1.velocity_seconds),
        (s1.rebuilds - s0.rebuilds) as f64 / steps as f64,
        s1.candidates
    );
    let per_step = |a: u64, b: u64| (b - a) as f64 / steps as f64;
    eprintln!(
        "  partial rebuilds {:.2}/step ({:.1} particles each), final passes {:.2}/step",
        per_step(s0.partial_rebuilds, s1.partial_rebuilds),
        (s1.refreshed - s0.refreshed) as f64
            / (s1.partial_rebuilds - s0.partial_rebuilds).max(1) as f64,
        per_step(s0.final_passes, s1.final_passes),
    );
}
