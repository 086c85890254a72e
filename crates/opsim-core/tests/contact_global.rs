//! Plane contacts as constraints of the physical integrator's direct global step: a body at rest
//! on a plane is a static equilibrium (checked with the energy gradient, an independent code
//! path, and against `solve_static`), the same for any time step; the active set lets go of a
//! body that lifts off; frictionless contact keeps the horizontal momentum; no energy is gained
//! in a fall onto the plane; results do not depend on the thread count.

use opsim_core::settings::{Acceleration, Integrator, Params, PhysicalParams, StaticOptions};
use opsim_core::shape_match::Mode;
use opsim_core::state::{BodySpec, GroupSpec};
use opsim_core::world::World;
use opsim_core::Vec3;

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
    let p = w.particles();
    p.x.iter()
        .chain(&p.v)
        .flat_map(|v| v.iter().map(|c| c.to_bits()).collect::<Vec<_>>())
        .collect()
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
