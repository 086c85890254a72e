//! `World::solve_static` by Newton–Krylov (`physical/statics.rs`) on a bar with volume terms:
//! it converges at a nearly incompressible bulk stiffness where the local–global iteration
//! stalls, and where both converge they find the same equilibrium (a sag of about a quarter of
//! the length: large deformation).

use opsim_core::physical::StaticMethod;
use opsim_core::settings::{Acceleration, Integrator, Params, PhysicalParams, StaticOptions};
use opsim_core::world::World;

mod common;

const H: f64 = 0.01;
/// Spring stiffness of `common::spring_bar` (1/s²): μ = k J n_p / 2 = 5 k ρ h² = 5e4 Pa for 19-member groups.
const K: f64 = 1e5;

/// A bar with one volume term (w = 3 λ h³, the centroid's linear fit) per non-flat group.
fn world(lam: f64) -> World {
    let p = Params {
        integrator: Integrator::Physical,
        physical: PhysicalParams {
            acceleration: Acceleration::Anderson { depth: 5 },
            ..PhysicalParams::default()
        },
        ..Params::default()
    };
    let mut w = World::new(p).unwrap();
    w.add_body(&common::spring_bar([16, 4, 4], H, 0.0)).unwrap();
    let terms = common::volume_terms(&w, H, lam);
    w.set_affine_terms(terms).unwrap();
    w
}

fn sag(w: &World) -> f64 {
    let p = w.particles();
    let xmax = p.x_rest.iter().map(|v| v.x).fold(f64::MIN, f64::max);
    let tip: Vec<usize> = (0..w.len())
        .filter(|&i| p.x_rest[i].x > xmax - 1e-9)
        .collect();
    tip.iter().map(|&i| p.x_rest[i].z - p.x[i].z).sum::<f64>() / tip.len() as f64
}

fn opts(tol: f64, max_iterations: usize) -> StaticOptions {
    StaticOptions {
        tol,
        max_iterations,
        ..StaticOptions::default()
    }
}

#[test]
fn newton_converges_where_the_local_global_iteration_stalls() {
    // λ = 9 μ: ν = 0.45.
    let lam = 9.0 * 5.0 * K * 1000.0 * H * H;
    let mut w = world(lam);
    let rep = w
        .solve_static_method(&opts(1e-9, 30), &[], StaticMethod::Newton)
        .unwrap()
        .0;
    assert!(rep.converged, "Newton: {rep:?}");
    assert!(
        sag(&w) > 0.1 * 16.0 * H,
        "large deformation: sag {}",
        sag(&w)
    );
    let mut w = world(lam);
    let old = w
        .solve_static_method(&opts(1e-9, 300), &[], StaticMethod::LocalGlobal)
        .unwrap()
        .0;
    assert!(
        !old.converged && old.residual > 1e-6,
        "local-global: {old:?}"
    );
}

#[test]
fn newton_and_local_global_find_the_same_equilibrium() {
    let lam = 3e4;
    let mut x = Vec::new();
    let mut s = Vec::new();
    let mut probes = Vec::new();
    for (m, its) in [
        (StaticMethod::Newton, 30),
        (StaticMethod::LocalGlobal, 6000),
    ] {
        let mut w = world(lam);
        let tip: Vec<usize> = (0..w.len())
            .filter(|&i| w.particles().x_rest[i].x > 15.0 * H)
            .collect();
        let (rep, hist) = w.solve_static_method(&opts(1e-10, its), &tip, m).unwrap();
        assert!(rep.converged, "{m:?}: {rep:?}");
        assert_eq!(hist.len(), rep.iterations + 1, "{m:?}: one probe per step");
        probes.push(rep.iterations);
        x.push(w.particles().x.clone());
        s.push(sag(&w));
    }
    assert!(probes[0] < probes[1] / 10, "iterations {probes:?}");
    let dx = x[0]
        .iter()
        .zip(&x[1])
        .map(|(a, b)| (a - b).norm())
        .fold(0.0, f64::max);
    assert!(
        dx < 1e-7 * s[0],
        "equilibria differ by {dx:e} (sag {})",
        s[0]
    );
}

#[test]
fn an_unknown_method_is_an_error() {
    let e = StaticMethod::parse("lbfgs").unwrap_err();
    assert!(e.to_string().contains("method"), "{e}");
    assert_eq!(
        StaticMethod::parse("local-global").unwrap(),
        StaticMethod::LocalGlobal
    );
}
