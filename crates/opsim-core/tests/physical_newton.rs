//! The quasi-Newton time step (`physical/newton.rs`, `StepMethod::Newton`) against the
//! local–global iteration on the same objective: the same fixed point where both converge, far
//! faster convergence at a nearly incompressible bulk stiffness, a spring-only bar's trajectory
//! at 3 iterations against a converged reference, Rayleigh damping and pins, thread
//! independence, and the fall-backs.

use opsim_core::settings::{
    Acceleration, Integrator, Params, PhysicalParams, Rayleigh, Scheme, StepMethod,
};
use opsim_core::world::World;
use opsim_core::Vec3;

mod common;

const H: f64 = 0.01;
/// Spring stiffness of `common::spring_bar` (1/s²): μ = 5 k ρ h² = 5e4 Pa.
const K: f64 = 1e5;

fn params(method: StepMethod, scheme: Scheme, iterations: usize) -> Params {
    let mut p = Params {
        integrator: Integrator::Physical,
        iterations,
        dt: 1.0 / 60.0,
        gravity: Vec3::new(0.0, 0.0, -9.81),
        physical: PhysicalParams {
            acceleration: Acceleration::Anderson { depth: 5 },
            scheme,
            method,
            ..PhysicalParams::default()
        },
        ..Params::default()
    };
    p.contact.enabled = false;
    p
}

/// The 16×4×4 bar, with volume terms of bulk stiffness `lam` (Pa) if > 0.
fn bar(p: Params, lam: f64) -> World {
    let mut w = World::new(p).unwrap();
    w.add_body(&common::spring_bar([16, 4, 4], H, 0.0)).unwrap();
    if lam > 0.0 {
        let terms = common::volume_terms(&w, H, lam);
        w.set_affine_terms(terms).unwrap();
    }
    w
}

fn max_diff(a: &[Vec3], b: &[Vec3]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(a, b)| (a - b).amax())
        .fold(0.0, f64::max)
}

fn displacement(w: &World) -> f64 {
    let p = w.particles();
    max_diff(&p.x, &p.x_rest)
}

#[test]
fn parse() {
    assert_eq!(StepMethod::parse("newton").unwrap(), StepMethod::Newton);
    assert_eq!(
        StepMethod::parse("local-global").unwrap(),
        StepMethod::LocalGlobal
    );
    let e = StepMethod::parse("lbfgs").unwrap_err().to_string();
    assert!(e.contains("step_method"), "{e}");
    assert_eq!(StepMethod::default(), StepMethod::LocalGlobal);
}

#[test]
fn the_fixed_point_is_the_local_global_fixed_point() {
    // λ = μ: the local–global iteration converges here too (to rounding in 2000 rounds).
    let lam = 5.0 * K * 1000.0 * H * H;
    for scheme in [Scheme::ImplicitEuler, Scheme::Midpoint] {
        let mut lg = bar(params(StepMethod::LocalGlobal, scheme, 2000), lam);
        let mut nt = bar(params(StepMethod::Newton, scheme, 40), lam);
        for _ in 0..3 {
            lg.step(1).unwrap();
            nt.step(1).unwrap();
            assert!(nt.last_step_newton());
            assert!(!lg.last_step_newton());
        }
        let d = max_diff(&lg.particles().x, &nt.particles().x);
        let u = displacement(&lg);
        assert!(u > 1e-4, "the bar moved: {u}");
        assert!(
            d < 1e-8 * u,
            "{scheme:?}: |x_newton − x_lg| = {d:e}, displacement {u:e}"
        );
    }
}

#[test]
fn converges_where_the_local_global_iteration_stalls() {
    // λ = 9 μ (ν = 0.45): one step's objective after n iterations, above its converged value.
    let lam = 9.0 * 5.0 * K * 1000.0 * H * H;
    let mut reference = bar(params(StepMethod::Newton, Scheme::ImplicitEuler, 60), lam);
    let tr = reference.physical_step_trace().unwrap();
    let phi_star = *tr.last().unwrap();
    let gap0 = tr[0] - phi_star;
    let mut lg = bar(
        params(StepMethod::LocalGlobal, Scheme::ImplicitEuler, 5),
        lam,
    );
    let tr_lg = lg.physical_step_trace().unwrap();
    let mut nt = bar(params(StepMethod::Newton, Scheme::ImplicitEuler, 5), lam);
    let tr_nt = nt.physical_step_trace().unwrap();
    let gap_lg = tr_lg[5] - phi_star;
    let gap_nt = tr_nt[5] - phi_star;
    eprintln!("gaps: start {gap0:e}, local-global {gap_lg:e}, newton {gap_nt:e}");
    // Local–global's own limit is the same minimum: it never goes below it.
    assert!(gap_lg > -1e-12 * gap0, "{gap_lg:e}");
    assert!(
        gap_nt < 1e-6 * gap0 && gap_nt < 1e-3 * gap_lg,
        "gap after 5 Newton iterations {gap_nt:e}, after 5 local–global rounds {gap_lg:e} \
         (start {gap0:e})"
    );
}

#[test]
fn spring_bar_trajectory_matches_a_converged_reference() {
    // No affine terms; 3 iterations per step follow the 500-round trajectory of 30 midpoint
    // steps to 1e-3 of the motion. So do 3 local–global rounds, since a midpoint step continues
    // until converged (`newton::MIDPOINT_TOL`; with the budget alone they were off by more
    // than 1e-2).
    let p = |m, n| {
        let mut p = params(m, Scheme::Midpoint, n);
        // 1 m/s²: a tip sag of about 1 cm (a tenth of the bar's length at 9.81).
        p.gravity = Vec3::new(0.0, 0.0, -1.0);
        p
    };
    let mut reference = bar(p(StepMethod::LocalGlobal, 500), 0.0);
    let mut nt = bar(p(StepMethod::Newton, 3), 0.0);
    let mut lg = bar(p(StepMethod::LocalGlobal, 3), 0.0);
    let (mut worst, mut worst_lg, mut amp): (f64, f64, f64) = (0.0, 0.0, 0.0);
    for _ in 0..30 {
        for w in [&mut reference, &mut nt, &mut lg] {
            w.step(1).unwrap();
        }
        let x = &reference.particles().x;
        worst = worst.max(max_diff(x, &nt.particles().x));
        worst_lg = worst_lg.max(max_diff(x, &lg.particles().x));
        amp = amp.max(displacement(&reference));
    }
    assert!(amp > 1e-3, "{amp}");
    assert!(
        worst < 1e-3 * amp && worst_lg < 1e-3 * amp,
        "deviation {worst:e} (local–global at 3 rounds {worst_lg:e}), amplitude {amp:e}"
    );
}

#[test]
fn rayleigh_damping_and_pins_keep_the_same_fixed_point() {
    // Rayleigh damping swaps in damped springs and a shifted inertia: the same objective for
    // both methods, so 40 Newton iterations land on the 2000-round answer (λ = μ).
    let lam = 5.0 * K * 1000.0 * H * H;
    let ray = Rayleigh {
        mass: 0.5,
        stiffness: 2e-3,
    };
    let mut p_lg = params(StepMethod::LocalGlobal, Scheme::Midpoint, 2000);
    let mut p_nt = params(StepMethod::Newton, Scheme::Midpoint, 40);
    p_lg.rayleigh = ray;
    p_nt.rayleigh = ray;
    let mut lg = bar(p_lg, lam);
    let mut nt = bar(p_nt, lam);
    for _ in 0..5 {
        lg.step(1).unwrap();
        nt.step(1).unwrap();
        assert!(nt.last_step_newton());
    }
    let d = max_diff(&lg.particles().x, &nt.particles().x);
    let u = displacement(&lg);
    assert!(u > 1e-4, "{u}");
    assert!(
        d < 1e-8 * u,
        "|x_newton − x_lg| = {d:e}, displacement {u:e}"
    );
    // The pinned layer has not moved.
    let p = nt.particles();
    for i in 0..nt.len() {
        if p.pinned[i] {
            assert_eq!(p.x[i], p.x_rest[i]);
        }
    }
}

#[test]
fn one_and_two_threads_give_the_same_bits() {
    let lam = 9.0 * 5.0 * K * 1000.0 * H * H;
    let mut bits = Vec::new();
    for th in [1, 2] {
        let mut w = bar(params(StepMethod::Newton, Scheme::Midpoint, 4), lam);
        w.set_threads(th).unwrap();
        w.step(10).unwrap();
        assert!(w.last_step_newton());
        bits.push(common::state_bits(&w));
    }
    assert_eq!(bits[0], bits[1]);
}

#[test]
fn a_touching_contact_takes_the_local_global_step() {
    // A floor 1 cm below the bar: the Newton result is checked by a contact pass,
    // and once the bar touches, the step is the local–global one (same as its own world).
    let lam = 5.0 * K * 1000.0 * H * H;
    let floor = -0.01;
    let mut nt = bar(params(StepMethod::Newton, Scheme::ImplicitEuler, 10), lam);
    let mut lg = bar(
        params(StepMethod::LocalGlobal, Scheme::ImplicitEuler, 10),
        lam,
    );
    for w in [&mut nt, &mut lg] {
        w.add_plane(Vec3::z(), floor, 0.0).unwrap();
    }
    nt.step(1).unwrap();
    assert!(nt.last_step_newton(), "free first step");
    let mut touched = false;
    for _ in 0..40 {
        nt.step(1).unwrap();
        touched |= !nt.last_step_newton();
    }
    assert!(touched, "the bar reached the floor");
    let zmin = nt
        .particles()
        .x
        .iter()
        .map(|x| x.z)
        .fold(f64::INFINITY, f64::min);
    assert!(zmin > floor - 1e-6, "held by the floor: {zmin}");
    assert!(zmin.is_finite());
    // Without any contact possible the world takes Newton every step.
    let mut free = bar(params(StepMethod::Newton, Scheme::ImplicitEuler, 3), lam);
    for _ in 0..5 {
        free.step(1).unwrap();
        assert!(free.last_step_newton());
    }
    let _ = lg;
}

#[test]
fn oriented_particles_take_the_local_global_step() {
    let mut w = World::new(params(StepMethod::Newton, Scheme::ImplicitEuler, 5)).unwrap();
    let mut b = common::spring_bar([6, 3, 3], H, 0.0);
    b.oriented = true;
    w.add_body(&b).unwrap();
    let mut r = World::new(params(StepMethod::LocalGlobal, Scheme::ImplicitEuler, 5)).unwrap();
    r.add_body(&b).unwrap();
    w.step(3).unwrap();
    r.step(3).unwrap();
    assert!(!w.last_step_newton());
    assert_eq!(common::state_bits(&w), common::state_bits(&r));
}

#[test]
fn midpoint_local_global_steps_continue_until_converged() {
    // λ = μ, where 2000 local–global rounds converge (the reference) and 3 leave much of a
    // step's gradient: a midpoint step continues past its 3 rounds (finished by quasi-Newton
    // iterations to 1e-4 of the step's gradient) and follows the 2000-round trajectory, bit for
    // bit on 1 and 2 threads; implicit Euler keeps its budget.
    let lam = 5.0 * K * 1000.0 * H * H;
    let mut reference = bar(params(StepMethod::LocalGlobal, Scheme::Midpoint, 2000), lam);
    let mut bits = Vec::new();
    let mut worst: f64 = 0.0;
    for th in [1, 2] {
        let mut w = bar(params(StepMethod::LocalGlobal, Scheme::Midpoint, 3), lam);
        w.set_threads(th).unwrap();
        let mut taken = Vec::new();
        for _ in 0..8 {
            w.step(1).unwrap();
            assert!(!w.last_step_newton());
            taken.push(w.last_step_iterations());
            if th == 1 {
                reference.step(1).unwrap();
                worst = worst.max(max_diff(&reference.particles().x, &w.particles().x));
            }
        }
        assert!(
            taken.iter().all(|&t| (3..=3 + 4 * 3 + 4).contains(&t)),
            "{taken:?}"
        );
        assert!(taken.iter().any(|&t| t > 3), "{taken:?}");
        bits.push(common::state_bits(&w));
    }
    assert_eq!(bits[0], bits[1]);
    let u = displacement(&reference);
    assert!(u > 1e-3, "{u}");
    eprintln!("|x − x_2000| = {worst:e}, displacement {u:e}");
    assert!(
        worst < 1e-4 * u,
        "|x − x_2000| = {worst:e}, displacement {u:e}"
    );
    let mut ie = bar(
        params(StepMethod::LocalGlobal, Scheme::ImplicitEuler, 3),
        lam,
    );
    ie.step(3).unwrap();
    assert_eq!(ie.last_step_iterations(), 3);
}

#[test]
fn midpoint_rounds_against_a_contact_stay_bounded() {
    // A floor the bar falls onto: contact constraints live in the rounds' global step, so a
    // step that touches is not finished by quasi-Newton iterations; it keeps at most
    // 10 n + 4 rounds (and the midpoint step after a contact is implicit Euler, n rounds).
    let lam = 9.0 * 5.0 * K * 1000.0 * H * H;
    let floor = -0.005;
    let mut w = bar(params(StepMethod::LocalGlobal, Scheme::Midpoint, 3), lam);
    w.add_plane(Vec3::z(), floor, 0.0).unwrap();
    let mut free = bar(params(StepMethod::LocalGlobal, Scheme::Midpoint, 3), lam);
    let mut most = 0;
    for _ in 0..40 {
        w.step(1).unwrap();
        free.step(1).unwrap();
        most = most.max(w.last_step_iterations());
    }
    assert!((3..=10 * 3 + 4 + 4 * 3 + 4 + 3).contains(&most), "{most}");
    let zmin = |w: &World| {
        let p = w.particles();
        (0..w.len())
            .filter(|&i| !p.pinned[i])
            .map(|i| p.x[i].z - p.radii[i].x)
            .fold(f64::INFINITY, f64::min)
    };
    assert!(
        zmin(&free) < floor - 1e-2,
        "the floor is in the way: {}",
        zmin(&free)
    );
    assert!(
        (zmin(&w) - floor).abs() < 1e-6,
        "on the floor: {}",
        zmin(&w)
    );
}
