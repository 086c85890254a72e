//! The physical integrator's time schemes: implicit midpoint keeps the energy of a free
//! vibration that implicit Euler dissipates, and both keep the static equilibrium.

mod common;
use common::*;
use opsim_core::settings::{Integrator, Params, PhysicalParams, Scheme};
use opsim_core::shape_match::Mode;
use opsim_core::world::World;
use opsim_core::Vec3;

/// Total energy ½ Σ m v² + E of a pinned bar vibrating freely (no gravity) after an initial
/// bending velocity, over `steps` steps of dt = 1/60.
fn energies(scheme: Scheme, steps: usize) -> Vec<f64> {
    let mut w = World::new(Params {
        dt: 1.0 / 60.0,
        iterations: 100,
        physical: PhysicalParams {
            scheme,
            ..PhysicalParams::default()
        },
        gravity: Vec3::zeros(),
        integrator: Integrator::Physical,
        ..Params::default()
    })
    .unwrap();
    let mut spec = lattice_body([12, 3, 3], 0.01, Vec3::zeros(), false, Mode::Rigid);
    for (i, p) in spec.positions.iter().enumerate() {
        spec.pinned[i] = p.x < 0.01; // the first layer, at x = h/2
    }
    spec.masses = vec![1e-3; spec.positions.len()];
    spec.stiffness = Some(vec![3e5]);
    w.add_body(&spec).unwrap();
    let v = w
        .particles()
        .x_rest
        .iter()
        .map(|p| Vec3::new(0.0, 0.0, 2.0 * p.x * p.x))
        .collect();
    w.set_velocities(v).unwrap();
    let mut out = Vec::new();
    for _ in 0..steps {
        let p = w.particles();
        let kin: f64 = (0..w.len())
            .filter(|&i| !p.pinned[i])
            .map(|i| 0.5 * p.weight[i] * p.v[i].norm_squared())
            .sum();
        out.push(kin + w.energy());
        w.step(1).unwrap();
    }
    out
}

#[test]
fn implicit_midpoint_keeps_the_energy_of_a_free_vibration() {
    let e = energies(Scheme::Midpoint, 120);
    let (e0, min, max) = (
        e[0],
        e.iter().cloned().fold(f64::INFINITY, f64::min),
        e.iter().cloned().fold(0.0, f64::max),
    );
    assert!(
        min > 0.9 * e0 && max < 1.1 * e0,
        "E0 = {e0:e}, range {min:e}..{max:e}"
    );
}

#[test]
fn implicit_euler_dissipates_the_same_vibration() {
    let e = energies(Scheme::ImplicitEuler, 120);
    assert!(
        *e.last().unwrap() < 0.5 * e[0],
        "{:e} -> {:e}",
        e[0],
        e.last().unwrap()
    );
}

/// The midpoint step satisfies M (v₁ − v₀)/h = −∇E((x₀ + x₁)/2) on every free particle.
#[test]
fn a_midpoint_step_satisfies_its_defining_equation() {
    let mut w = World::new(Params {
        dt: 1.0 / 60.0,
        iterations: 500,
        gravity: Vec3::zeros(),
        integrator: Integrator::Physical,
        physical: PhysicalParams {
            scheme: Scheme::Midpoint,
            ..PhysicalParams::default()
        },
        ..Params::default()
    })
    .unwrap();
    let mut spec = lattice_body([12, 3, 3], 0.01, Vec3::zeros(), false, Mode::Rigid);
    for (i, p) in spec.positions.iter().enumerate() {
        spec.pinned[i] = p.x < 0.01;
    }
    spec.stiffness = Some(vec![3e5]);
    w.add_body(&spec).unwrap();
    let v0: Vec<Vec3> = w
        .particles()
        .x_rest
        .iter()
        .map(|p| Vec3::new(0.0, 0.0, 2.0 * p.x * p.x))
        .collect();
    w.set_velocities(v0.clone()).unwrap();
    let x0 = w.particles().x.clone();
    w.step(1).unwrap();
    let (x1, v1) = (w.particles().x.clone(), w.particles().v.clone());
    let y: Vec<Vec3> = x0.iter().zip(&x1).map(|(a, b)| 0.5 * (a + b)).collect();
    w.set_positions(y).unwrap();
    let (_, grad) = w.energy_gradient();
    let h = 1.0 / 60.0;
    let mut worst: f64 = 0.0;
    let mut scale: f64 = 0.0;
    for i in 0..w.len() {
        if w.particles().pinned[i] {
            continue;
        }
        let m = w.particles().weight[i];
        let lhs = m * (v1[i] - v0[i]) / h;
        worst = worst.max((lhs + grad[i]).norm());
        scale = scale.max(lhs.norm());
    }
    assert!(worst < 1e-6 * scale, "residual {worst:e}, scale {scale:e}");
}
