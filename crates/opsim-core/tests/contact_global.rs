//! Plane contacts as constraints of the physical integrator's direct global step: a body at rest
//! on a plane is a static equilibrium (checked with the energy gradient, an independent code
//! path, and against `solve_static`), the same for any time step; the active set lets go of a
//! body that lifts off; frictionless contact keeps the horizontal momentum; no energy is gained
//! in a fall onto the plane; results do not depend on the thread count.
//!
//! Colliders and particle pairs are constraints of the same solve: two bodies dropped on each
//! other keep their contact distance, a block on a box or mesh collider is the block on the
//! equivalent plane (its contact forces sum to its weight), a stack of three rests, frictionless
//! body–body contact conserves linear momentum, a block on a 30° mesh ramp sticks or slides
//! with the analytic acceleration.

mod common;

use opsim_core::contact::colliders::{ColliderDesc, ColliderShape};
use opsim_core::physical::ContactWith;
use opsim_core::settings::{Acceleration, Integrator, Params, PhysicalParams, StaticOptions};
use opsim_core::shape_match::Mode;
use opsim_core::state::{BodySpec, GroupSpec};
use opsim_core::world::World;
use opsim_core::{Quat, Vec3};

const RHO: f64 = 1000.0;
const G: f64 = 9.81;

/// An n³ lattice cube of spacing h (sphere radius h/2, so the bottom layer touches z = 0 when
/// `lift` = 0), 19-member groups, stiffness k (1/s²).
fn cube(n: usize, h: f64, k: f64, lift: f64) -> BodySpec {
    let mut pos = Vec::new();
    for i in 0..n {
        for j in 0..n {
            for l in 0..n {
                pos.push(Vec3::new(
                    i as f64 * h,
                    j as f64 * h,
                    (l as f64 + 0.5) * h + lift,
                ));
            }
        }
    }
    let np = pos.len();
    let edges = opsim_core::neighbors::radius_edges(&pos, 1.5 * h).unwrap();
    BodySpec {
        masses: vec![RHO * h * h * h; np],
        pinned: vec![false; np],
        orientations: None,
        radii: vec![Vec3::repeat(0.5 * h); np],
        oriented: false,
        groups: GroupSpec::Implicit(edges),
        mode: Mode::Rigid,
        beta: 0.0,
        alpha: vec![1.0; np],
        plasticity: None,
        stiffness: Some(vec![k]),
        positions: pos,
    }
}

fn params(dt: f64, iterations: usize, damping: f64) -> Params {
    Params {
        integrator: Integrator::Physical,
        dt,
        iterations,
        damping,
        physical: PhysicalParams {
            acceleration: Acceleration::Anderson { depth: 5 },
            ..PhysicalParams::default()
        },
        ..Params::default()
    }
}

fn world(spec: &BodySpec, dt: f64, iterations: usize, damping: f64, friction: f64) -> World {
    let mut w = World::new(params(dt, iterations, damping)).unwrap();
    w.add_body(spec).unwrap();
    w.add_plane(Vec3::z(), 0.0, friction).unwrap();
    w
}

/// Settle for `seconds`.
fn settle(w: &mut World, seconds: f64) {
    let n = (seconds / w.params().dt).round() as usize;
    w.step(n).unwrap();
}

const N: usize = 5;
const H: f64 = 0.02;
const K: f64 = 2e4;

#[test]
fn resting_cube_is_a_static_equilibrium_whatever_the_time_step() {
    let spec = cube(N, H, K, 0.0);
    let mut tops = Vec::new();
    for dt in [1.0 / 60.0, 1.0 / 240.0] {
        let mut w = world(&spec, dt, 10, 2.0, 0.0);
        settle(&mut w, 3.0);
        let p = w.particles();
        let vmax = p.v.iter().map(|v| v.norm()).fold(0.0, f64::max);
        assert!(vmax < 1e-6, "dt = {dt}: still moving, |v| = {vmax:e}");
        // Contact force on every particle from the energy gradient: c_i = ∇E_i − m_i g.
        let x = p.x.clone();
        let m = p.weight.clone();
        let (_, grad) = w.energy_gradient();
        let mg = m[0] * G;
        let (mut total, mut worst_free, mut worst_tangent) = (0.0, 0.0f64, 0.0f64);
        for i in 0..x.len() {
            let c = grad[i] + Vec3::new(0.0, 0.0, m[i] * G);
            let bottom = x[i].z < H;
            if bottom {
                assert!(
                    c.z > -1e-6 * mg,
                    "dt = {dt}: particle {i} pulled, c = {c:?}"
                );
                total += c.z;
                worst_tangent = worst_tangent.max(c.xy().norm());
            } else {
                worst_free = worst_free.max(c.norm());
            }
        }
        let weight = m.iter().sum::<f64>() * G;
        assert!(
            (total - weight).abs() < 1e-6 * weight,
            "dt = {dt}: contact forces {total} N, weight {weight} N"
        );
        // Off the plane every particle is in equilibrium; the frictionless plane pushes along
        // its normal only.
        assert!(
            worst_free < 1e-5 * mg,
            "dt = {dt}: net force {worst_free:e} N off the plane (m g = {mg:e} N)"
        );
        assert!(
            worst_tangent < 1e-5 * mg,
            "dt = {dt}: tangential contact force {worst_tangent:e} N"
        );
        let bottom_z: Vec<f64> = x.iter().filter(|v| v.z < H).map(|v| v.z).collect();
        for z in &bottom_z {
            assert!((z - 0.5 * H).abs() < 1e-9 * H, "dt = {dt}: bottom at {z}");
        }
        // solve_static with the bottom layer pinned where it rests: the same state.
        let bottom: Vec<bool> = x.iter().map(|v| v.z < H).collect();
        let mut s = World::new(params(dt, 10, 0.0)).unwrap();
        let mut pinned_spec = spec.clone();
        pinned_spec.pinned = bottom;
        s.add_body(&pinned_spec).unwrap();
        s.set_positions(x.clone()).unwrap();
        let rep = s
            .solve_static(&StaticOptions {
                tol: 1e-10,
                max_iterations: 3000,
                ..StaticOptions::default()
            })
            .unwrap();
        assert!(rep.converged, "static solve: {rep:?}");
        let err = s
            .particles()
            .x
            .iter()
            .zip(&x)
            .map(|(a, b)| (a - b).norm())
            .fold(0.0, f64::max);
        let sag = 0.5 * H + (N - 1) as f64 * H - x.iter().map(|v| v.z).fold(0.0, f64::max);
        assert!(sag > 0.0, "dt = {dt}: the top did not go down ({sag:e} m)");
        assert!(
            err < 1e-4 * sag,
            "dt = {dt}: settled state {err:e} m from the static one (top sag {sag:e} m)"
        );
        tops.push(sag);
    }
    assert!(
        (tops[0] - tops[1]).abs() < 1e-4 * tops[1],
        "top sag at dt = 1/60 and 1/240: {tops:?}"
    );
}

#[test]
fn the_active_set_lets_a_body_lift_off() {
    let spec = cube(N, H, K, 0.0);
    let mut w = world(&spec, 1.0 / 60.0, 10, 2.0, 0.5);
    settle(&mut w, 1.0);
    let z0: Vec<f64> = w.particles().x.iter().map(|v| v.z).collect();
    let up = 1.0;
    w.set_velocities(vec![Vec3::new(0.0, 0.0, up); w.len()])
        .unwrap();
    w.step(1).unwrap();
    let h = w.params().dt;
    // Gravity over one step takes g h² off v h; the plane holds nobody back.
    let expect = up * h - G * h * h;
    for (i, (x, z)) in w.particles().x.iter().zip(&z0).enumerate() {
        let dz = x.z - z;
        assert!(
            (dz - expect).abs() < 0.05 * expect,
            "particle {i} rose {dz:e} m, a free body {expect:e} m"
        );
    }
}

#[test]
fn frictionless_fall_keeps_horizontal_momentum_and_gains_no_energy() {
    let spec = cube(N, H, K, 0.05);
    let mut w = world(&spec, 1.0 / 60.0, 10, 0.0, 0.0);
    let v0 = Vec3::new(0.4, -0.3, 0.0);
    w.set_velocities(vec![v0; w.len()]).unwrap();
    let m: Vec<f64> = w.particles().weight.clone();
    let mass: f64 = m.iter().sum();
    let total = |w: &mut World| {
        let p = w.particles();
        let kin: f64 =
            p.v.iter()
                .zip(&m)
                .map(|(v, m)| 0.5 * m * v.norm_squared())
                .sum();
        let pot: f64 = p.x.iter().zip(&m).map(|(x, m)| m * G * x.z).sum();
        kin + pot + w.energy()
    };
    let e0 = total(&mut w);
    let mut touched = false;
    for _ in 0..120 {
        w.step(1).unwrap();
        let e = total(&mut w);
        assert!(e <= e0 + 1e-9 * e0.abs(), "energy rose from {e0} to {e} J");
        let p = w.particles();
        touched |= p.x.iter().any(|x| x.z < 0.5 * H + 1e-9);
        let mom = w.linear_momentum();
        assert!(
            (mom.xy() - mass * v0.xy()).norm() < 1e-9 * mass * v0.norm(),
            "horizontal momentum {mom:?}, at the start {:?}",
            mass * v0
        );
        assert!(p.x.iter().all(|x| x.z >= 0.5 * H - 1e-9), "a particle sank");
    }
    assert!(touched, "the cube never reached the plane");
}

fn run_bits(threads: usize) -> Vec<u64> {
    let spec = cube(N, H, K, 0.01);
    let mut w = world(&spec, 1.0 / 60.0, 10, 0.5, 0.6);
    w.set_threads(threads).unwrap();
    w.set_velocities(vec![Vec3::new(0.3, 0.0, -0.5); w.len()])
        .unwrap();
    w.step(40).unwrap();
    common::state_bits(&w)
}

#[test]
fn constrained_contact_is_bit_identical_on_one_and_two_threads() {
    assert_eq!(run_bits(1), run_bits(2));
}

/// Cost per step, free and resting on the plane (`cargo test --release -p opsim-core --test
/// contact_global -- --ignored --nocapture`): a 10³ cube and a 997-particle sphere, 10 rounds,
/// Anderson, dt = 1/60 s; the contact phase includes the constrained solve.
#[test]
#[ignore]
fn cost_per_step() {
    use opsim_core::physical::profile;
    use std::time::Instant;
    let sphere = {
        let (r, h) = (0.124, 0.02);
        let mut s = cube(13, h, K, 0.0);
        let c = Vec3::new(6.0 * h, 6.0 * h, 6.5 * h);
        let keep: Vec<bool> = s.positions.iter().map(|p| (p - c).norm() <= r).collect();
        let pos: Vec<Vec3> = s
            .positions
            .iter()
            .zip(&keep)
            .filter(|(_, &k)| k)
            .map(|(p, _)| p - Vec3::new(0.0, 0.0, c.z - r - 0.5 * h + 0.5 * h))
            .collect();
        let np = pos.len();
        s.groups = GroupSpec::Implicit(opsim_core::neighbors::radius_edges(&pos, 1.5 * h).unwrap());
        s.masses = vec![RHO * h * h * h; np];
        s.pinned = vec![false; np];
        s.radii = vec![Vec3::repeat(0.5 * h); np];
        s.alpha = vec![1.0; np];
        s.positions = pos;
        s
    };
    for (name, spec) in [("cube 10^3", cube(10, 0.02, K, 0.0)), ("sphere", sphere)] {
        for plane in [false, true] {
            let mut w = World::new(params(1.0 / 60.0, 10, 0.8)).unwrap();
            w.add_body(&spec).unwrap();
            let zmin = w
                .particles()
                .x
                .iter()
                .map(|x| x.z)
                .fold(f64::INFINITY, f64::min);
            if plane {
                w.add_plane(Vec3::z(), zmin - 0.01, 0.6).unwrap();
                w.step(120).unwrap();
            } else {
                w.step(2).unwrap();
            }
            let _ = profile::take();
            let n = 60;
            let t = Instant::now();
            w.step(n).unwrap();
            let ms = 1e3 * t.elapsed().as_secs_f64() / n as f64;
            let ph = profile::take();
            let x = &w.particles().x;
            let zmin = x.iter().map(|x| x.z).fold(f64::INFINITY, f64::min);
            let on = x.iter().filter(|x| x.z < zmin + 1e-9).count();
            println!(
                "{name}, {} particles, {}: {ms:.2} ms/step, contact phase {:.2} ms/step",
                w.len(),
                if plane {
                    format!("resting, {on} on the plane")
                } else {
                    "free".to_string()
                },
                1e3 * ph[6] / n as f64
            );
        }
    }
}

// --- colliders and particle pairs -------------------------------------------------------------

/// The spec moved by `off`.
fn shifted(spec: &BodySpec, off: Vec3) -> BodySpec {
    let mut s = spec.clone();
    for x in s.positions.iter_mut() {
        *x += off;
    }
    s
}

/// Smallest |x_i − x_j| / (r_i + r_j) over particles of different bodies.
fn min_pair_ratio(w: &World) -> f64 {
    let p = w.particles();
    let mut best = f64::INFINITY;
    for i in 0..w.len() {
        for j in i + 1..w.len() {
            if p.body[i] != p.body[j] {
                best = best.min((p.x[i] - p.x[j]).norm() / (p.radii[i].x + p.radii[j].x));
            }
        }
    }
    best
}

fn frictionless(w: &mut World) {
    w.update_params(|p| {
        p.contact.friction_static = 0.0;
        p.contact.friction_kinetic = 0.0;
    })
    .unwrap();
}

#[test]
fn two_bodies_dropped_on_each_other_keep_their_contact_distance() {
    let mut w = world(&cube(N, H, K, 0.0), 1.0 / 60.0, 10, 1.0, 0.5);
    w.add_body(&shifted(
        &cube(N, H, K, 0.0),
        Vec3::new(0.3 * H, 0.15 * H, 0.2),
    ))
    .unwrap();
    let mut worst = f64::INFINITY;
    let mut pairs = 0;
    for _ in 0..120 {
        w.step(1).unwrap();
        worst = worst.min(min_pair_ratio(&w));
        pairs = pairs.max(
            w.contact_forces()
                .iter()
                .filter(|f| matches!(f.with, ContactWith::Particle(_)))
                .count(),
        );
    }
    eprintln!("closest pair {worst:.4} of the contact distance, {pairs} pair rows");
    assert!(pairs > 0, "no pair was a constraint of the solve");
    assert!(
        worst > 0.9,
        "two bodies came to {worst:.3} of their contact distance"
    );
    // The upper body rests on the lower one: its bottom is one lattice spacing above the
    // lower body's top (spheres of radius H/2 touching), to the sag of the pile.
    let p = w.particles();
    let vmax = p.v.iter().map(|v| v.norm()).fold(0.0, f64::max);
    assert!(vmax < 1e-3, "still moving, |v| = {vmax:e}");
}

/// The settled cube on a ground of this kind, and the world.
fn block_on(ground: &str) -> World {
    let spec = cube(N, H, K, 0.0);
    let mut w = World::new(params(1.0 / 60.0, 10, 2.0)).unwrap();
    w.add_body(&spec).unwrap();
    let (half, top) = (Vec3::new(0.5, 0.5, 0.1), 0.0);
    let at = Vec3::new(0.04, 0.04, top - half.z);
    let mu = 0.5;
    match ground {
        "plane" => w.add_plane(Vec3::z(), top, mu).unwrap(),
        "box" => {
            w.add_collider(ColliderDesc::fixed(
                ColliderShape::Box { half_extents: half },
                at,
                Quat::identity(),
                mu,
            ))
            .unwrap();
        }
        "mesh" => {
            w.add_collider(ColliderDesc::fixed(
                common::box_mesh(-half, half),
                at,
                Quat::identity(),
                mu,
            ))
            .unwrap();
        }
        _ => unreachable!(),
    }
    settle(&mut w, 3.0);
    w
}

#[test]
fn a_block_on_a_box_or_mesh_collider_is_the_block_on_the_same_plane() {
    let plane = block_on("plane");
    let xp = plane.particles().x.clone();
    let weight = plane.particles().weight.iter().sum::<f64>() * G;
    for ground in ["plane", "box", "mesh"] {
        let w = if ground == "plane" {
            block_on("plane")
        } else {
            block_on(ground)
        };
        let f = w.contact_forces();
        assert!(
            f.iter().all(|f| match f.with {
                ContactWith::Plane(_) => ground == "plane",
                ContactWith::Collider(_) => ground != "plane",
                ContactWith::Particle(_) => false,
            }),
            "{ground}: contacts of the wrong kind"
        );
        let total = f.iter().fold(Vec3::zeros(), |a, f| a + f.force);
        eprintln!(
            "{ground}: {} contacts, force {total:?} N, weight {weight} N",
            f.len()
        );
        assert_eq!(f.len(), N * N, "{ground}: the bottom layer rests");
        assert!(
            (total.z - weight).abs() < 1e-6 * weight && total.xy().norm() < 1e-6 * weight,
            "{ground}: contact forces {total:?} N, weight {weight} N"
        );
        assert!(
            f.iter().all(|f| f.force.z > 0.0),
            "{ground}: a contact pulls"
        );
        let err = w
            .particles()
            .x
            .iter()
            .zip(&xp)
            .map(|(a, b)| (a - b).norm())
            .fold(0.0, f64::max);
        assert!(
            err < 1e-9 * H,
            "{ground}: {err:e} m from the block on the plane"
        );
    }
}

#[test]
fn a_stack_of_three_rests() {
    let gap = 0.002;
    let mut w = world(&cube(N, H, K, 0.0), 1.0 / 60.0, 10, 1.0, 0.5);
    for k in 1..3 {
        let lift = k as f64 * (N as f64 * H + gap);
        w.add_body(&shifted(&cube(N, H, K, 0.0), Vec3::new(0.0, 0.0, lift)))
            .unwrap();
    }
    let top = |w: &World| w.particles().x.iter().map(|x| x.z).fold(f64::MIN, f64::max);
    settle(&mut w, 2.0);
    let z0 = top(&w);
    let worst0 = min_pair_ratio(&w);
    settle(&mut w, 10.0);
    let z1 = top(&w);
    let height = N as f64 * H;
    let sink = z0 - z1;
    // Against the static pile: three columns of springs under the weight above them.
    let rest_top = 3.0 * height;
    eprintln!(
        "top {z0} after settling, {z1} 10 s later (sank {sink:e} m), rest height {rest_top}, \
         closest pair {worst0:.4}"
    );
    assert!(
        sink.abs() < 0.01 * height,
        "the top sank {sink} m in 10 s (height {height} m)"
    );
    // Stacked in order, each resting on the one below at its contact distance.
    let mean_z = |b: usize| {
        let r = w.bodies()[b];
        r.particles().map(|i| w.particles().x[i].z).sum::<f64>() / r.count as f64
    };
    assert!(mean_z(0) < mean_z(1) && mean_z(1) < mean_z(2));
    assert!(z1 < rest_top, "the top did not sag");
    let worst = min_pair_ratio(&w);
    assert!(
        worst > 0.999,
        "closest pair {worst} of the contact distance"
    );
}

/// Two cubes flying at each other without gravity, frictionless (`apart`: aimed to miss):
/// (largest momentum drift over 60 steps relative to m|v|, most pair rows of a solve).
fn collide_two(apart: f64) -> (f64, usize) {
    let mut w = World::new(Params {
        gravity: Vec3::zeros(),
        ..params(1.0 / 60.0, 10, 0.0)
    })
    .unwrap();
    frictionless(&mut w);
    w.add_body(&cube(N, H, K, 0.0)).unwrap();
    w.add_body(&shifted(
        &cube(N - 1, H, 0.5 * K, 0.0),
        Vec3::new(N as f64 * H + 0.01, 0.3 * H + apart, 0.2 * H),
    ))
    .unwrap();
    let nb = N * N * N;
    let v: Vec<Vec3> = (0..w.len())
        .map(|i| {
            if i < nb {
                Vec3::new(0.4, 0.0, 0.0)
            } else {
                Vec3::new(-0.6, 0.05, 0.0)
            }
        })
        .collect();
    w.set_velocities(v).unwrap();
    let p0 = w.linear_momentum();
    let m: f64 = w.particles().weight.iter().sum();
    let scale = m * 0.6;
    let mut pairs = 0;
    let mut worst = 0.0f64;
    for _ in 0..60 {
        w.step(1).unwrap();
        pairs = pairs.max(w.contact_forces().len());
        worst = worst.max((w.linear_momentum() - p0).norm() / scale);
    }
    if apart == 0.0 {
        // They met: the first body was slowed.
        let p = w.particles();
        let (m1, p1) = (0..nb).fold((0.0, 0.0), |(m, q), i| {
            (m + p.weight[i], q + p.weight[i] * p.v[i].x)
        });
        assert!(
            p1 < 0.3 * 0.4 * m1,
            "the first body kept {p1} of {} kg m/s",
            0.4 * m1
        );
    }
    (worst, pairs)
}

#[test]
fn frictionless_body_body_contact_conserves_linear_momentum() {
    // The implicit step conserves momentum up to its solves' rounding: the same bodies flying
    // past each other are the reference for what rounding is.
    let (free, none) = collide_two(1.0);
    let (worst, pairs) = collide_two(0.0);
    eprintln!("{pairs} pair rows at most, momentum drift {worst:e} of m|v|, {free:e} apart");
    assert_eq!(none, 0);
    assert!(pairs > 0, "the bodies never met as constraints");
    assert!(
        worst < 1e-10 && worst < 10.0 * free.max(1e-13),
        "momentum changed by {worst:e} of m|v| ({free:e} without contact)"
    );
}

/// A 3×3×3 stiff block resting on a 30° open mesh ramp (descending along +x), friction μ;
/// returns the acceleration along the slope fitted over 0.4–1.0 s and how far its bottom layer
/// slid from 0.5 s to 2 s.
fn ramp(mu: f64) -> (f64, f64) {
    let theta = 30f64.to_radians();
    let mut w = World::new(params(1.0 / 60.0, 10, 0.0)).unwrap();
    let rot = Quat::from_axis_angle(&Vec3::y_axis(), theta);
    w.add_collider(ColliderDesc::fixed(
        common::sheet(2.0),
        Vec3::zeros(),
        rot,
        mu,
    ))
    .unwrap();
    let h = 0.04;
    let b = cube(3, h, 1e5, 0.0);
    common::slide_on_ramp(&mut w, b, rot, Vec3::new(h, h, 1.5 * h), h, |w| {
        assert!(
            w.contact_forces()
                .iter()
                .all(|f| f.with == ContactWith::Collider(0)),
            "contacts with the ramp only"
        )
    })
}

#[test]
fn a_block_on_a_30_degree_mesh_ramp_sticks_or_slides_as_coulomb_says() {
    let theta = 30f64.to_radians();
    for mu in [0.6, 0.8] {
        let (_, slid) = ramp(mu);
        eprintln!("μ = {mu} ≥ tan 30°: slid {slid:e} m");
        assert!(
            slid.abs() < 1e-4,
            "μ = {mu}: the block slid {slid} m in 1.5 s"
        );
    }
    for mu in [0.1, 0.3] {
        let (a, _) = ramp(mu);
        let want = G * (theta.sin() - mu * theta.cos());
        eprintln!(
            "μ = {mu}: a = {a}, analytic {want}, relative {:e}",
            (a - want) / want
        );
        assert!(
            (a - want).abs() < 0.05 * want,
            "μ = {mu}: a = {a}, analytic {want}"
        );
    }
}

fn pile_bits(threads: usize) -> Vec<u64> {
    let mut w = World::new(params(1.0 / 60.0, 10, 0.5)).unwrap();
    w.set_threads(threads).unwrap();
    let half = Vec3::new(0.3, 0.3, 0.05);
    w.add_collider(ColliderDesc::fixed(
        common::box_mesh(-half, half),
        Vec3::new(0.05, 0.05, -0.05),
        Quat::from_axis_angle(&Vec3::x_axis(), 0.1),
        0.5,
    ))
    .unwrap();
    w.add_body(&cube(N, H, K, 0.03)).unwrap();
    w.add_body(&shifted(
        &cube(N, H, K, 0.03),
        Vec3::new(0.3 * H, 0.2 * H, 0.12),
    ))
    .unwrap();
    w.step(40).unwrap();
    assert!(w
        .contact_forces()
        .iter()
        .any(|f| matches!(f.with, ContactWith::Particle(_))));
    common::state_bits(&w)
}

#[test]
fn pairs_and_colliders_are_bit_identical_on_one_and_two_threads() {
    assert_eq!(pile_bits(1), pile_bits(2));
}

/// The bowl of the jelly-bowl scene (`python/opsim/scenes/bowl.obj`, a closed solid).
fn bowl() -> ColliderShape {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../python/opsim/scenes/bowl.obj"
    );
    let text = std::fs::read_to_string(path).unwrap();
    let (mut vertices, mut triangles) = (Vec::new(), Vec::new());
    for line in text.lines() {
        let f: Vec<&str> = line.split_whitespace().collect();
        match f.first() {
            Some(&"v") => vertices.push(Vec3::new(
                f[1].parse().unwrap(),
                f[2].parse().unwrap(),
                f[3].parse().unwrap(),
            )),
            Some(&"f") => {
                let t: Vec<u32> = f[1..4]
                    .iter()
                    .map(|s| s.split('/').next().unwrap().parse::<u32>().unwrap() - 1)
                    .collect();
                triangles.push([t[0], t[1], t[2]]);
            }
            _ => {}
        }
    }
    ColliderShape::Mesh {
        vertices,
        triangles,
        solid: true,
    }
}

/// Cost of the constrained contact in a pile (`cargo test --release -p opsim-core --test
/// contact_global pile_cost -- --ignored --nocapture`): eight 5³ cubes (r = 1.5 cm) poured
/// into the jelly-bowl scene's bowl, dt = 1/60 s, 10 rounds, Anderson.
#[test]
#[ignore]
fn pile_cost() {
    use opsim_core::physical::profile;
    use std::time::Instant;
    let h = 0.03;
    let mut w = World::new(params(1.0 / 60.0, 10, 0.3)).unwrap();
    w.add_plane(Vec3::z(), 0.0, 0.5).unwrap();
    w.add_collider(ColliderDesc::fixed(
        bowl(),
        Vec3::new(0.0, 0.0, 0.49),
        Quat::identity(),
        0.4,
    ))
    .unwrap();
    for k in 0..8 {
        let at = Vec3::new(
            if k % 2 == 0 { 0.1 } else { -0.1 },
            if k % 4 < 2 { 0.05 } else { -0.05 },
            0.6 + 0.2 * k as f64,
        ) - Vec3::repeat(2.0 * h);
        w.add_body(&shifted(&cube(N, h, K, 0.0), at)).unwrap();
    }
    let _ = profile::take();
    let mut s0 = w.constraint_stats();
    for chunk in 0..8 {
        let t = Instant::now();
        w.step(15).unwrap();
        let ms = 1e3 * t.elapsed().as_secs_f64() / 15.0;
        let s = w.constraint_stats();
        let ph = profile::take();
        println!(
            "steps {}-{}: {ms:.0} ms/step, contact phase {:.0} ms/step, {} rows max, {} active, \
             {:.1} factorizations/step ({:.0} ms/step), {:.1} rounds/solve, {} truncated",
            15 * chunk,
            15 * chunk + 15,
            1e3 * ph[6] / 15.0,
            s.max_rows,
            s.active,
            (s.factorizations - s0.factorizations) as f64 / 15.0,
            1e3 * (s.schur_seconds - s0.schur_seconds) / 15.0,
            (s.rounds - s0.rounds) as f64 / (s.solves - s0.solves).max(1) as f64,
            s.truncated - s0.truncated,
        );
        s0 = s;
    }
    println!(
        "closest pair {:.3} of the contact distance",
        min_pair_ratio(&w)
    );
}
