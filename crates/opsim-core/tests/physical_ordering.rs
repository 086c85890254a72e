//! The sparse factors' nested-dissection ordering (`physical/ordering.rs`): the direct global
//! step's solve against a dense solve of the system built here from the energy's definition,
//! with either ordering, on lattice, jittered and shuffled, two-body and flat bodies; less fill
//! than AMD on a lattice; the quasi-Newton step (whose Hessian H₀ is factored with it) the same
//! under both orderings and bit for bit on 1 and 2 threads; a stiffness or pin change
//! refactoring.
//!
//! The ordering is process-wide, so every test holds `LOCK` and leaves the default set.

mod common;

use nalgebra::{DMatrix, DVector};
use opsim_core::physical::{
    factor_stats, set_factor_ordering, set_single_precision_hessian, solve_global_system,
    DirectMethod, FactorOrdering,
};
use opsim_core::settings::{Acceleration, Integrator, Params, PhysicalParams, Scheme, StepMethod};
use opsim_core::state::{BodySpec, State};
use opsim_core::world::World;
use opsim_core::Vec3;
use std::sync::Mutex;

static LOCK: Mutex<()> = Mutex::new(());

fn lock() -> std::sync::MutexGuard<'static, ()> {
    LOCK.lock().unwrap_or_else(|e| e.into_inner())
}

const H: f64 = 0.01;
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

/// The free particles' Hessian of Σ_i a m_i |x_i|²/2 + E with the frame rotations fixed, from
/// E = Σ_k (k_k/2) Σ_{i∈k} m_i |x_i − c_k − R_k q_i|², c_k = Σ m_j x_j / Σ m_j:
/// a m_i δ_ij + Σ_{k ∋ i,j} k_k m_i (δ_ij − m_j / M_k).
fn dense_system(st: &State, a: f64) -> (DMatrix<f64>, Vec<usize>) {
    let p = &st.particles;
    let g = &st.groups;
    let free: Vec<usize> = (0..st.len()).filter(|&i| !p.pinned[i]).collect();
    let mut row = vec![usize::MAX; st.len()];
    for (r, &i) in free.iter().enumerate() {
        row[i] = r;
    }
    let mut m = DMatrix::zeros(free.len(), free.len());
    for (r, &i) in free.iter().enumerate() {
        m[(r, r)] += a * p.weight[i];
    }
    for k in 0..g.len() {
        let mem: Vec<usize> = g.range(k).map(|x| g.members[x] as usize).collect();
        let mk: f64 = mem.iter().map(|&i| p.weight[i]).sum();
        for &i in &mem {
            if row[i] == usize::MAX {
                continue;
            }
            m[(row[i], row[i])] += g.k[k] * p.weight[i];
            for &j in &mem {
                if row[j] != usize::MAX {
                    m[(row[i], row[j])] -= g.k[k] * p.weight[i] * p.weight[j] / mk;
                }
            }
        }
    }
    (m, free)
}

/// A flat 12×12×1 sheet pinned along one edge: the dissection splits it in the plane only.
fn sheet() -> BodySpec {
    let mut s = common::spring_bar([12, 12, 1], H, 0.0);
    for (i, p) in s.positions.iter().enumerate() {
        s.pinned[i] = p.x < H;
    }
    s
}

#[test]
fn either_ordering_matches_a_dense_reference() {
    let _g = lock();
    // Two separate bars (no group couples them), one jittered and shuffled.
    let mut far = common::spring_bar([5, 4, 3], H, 0.1);
    for p in far.positions.iter_mut() {
        *p += Vec3::new(0.0, 0.1, 0.0);
    }
    let two = vec![common::spring_bar([6, 3, 3], H, 0.0), far];
    for (specs, label) in [
        (vec![common::spring_bar([8, 4, 4], H, 0.0)], "lattice"),
        (
            vec![common::spring_bar([10, 5, 5], H, 0.15)],
            "jittered, shuffled",
        ),
        (two, "two bodies"),
        (vec![sheet()], "flat sheet"),
    ] {
        let mut w = World::new(params(StepMethod::LocalGlobal, Scheme::ImplicitEuler, 10)).unwrap();
        for spec in &specs {
            w.add_body(spec).unwrap();
        }
        let st = w.state();
        let mut rng = common::Lcg(5);
        let b: Vec<Vec3> = (0..st.len())
            .map(|i| {
                if st.particles.pinned[i] {
                    Vec3::zeros()
                } else {
                    rng.vec()
                }
            })
            .collect();
        for a in [3600.0, 0.0] {
            let (m, free) = dense_system(st, a);
            let chol = m.clone().cholesky().expect("SPD reference");
            let mut reference = vec![Vec3::zeros(); st.len()];
            for c in 0..3 {
                let bv = DVector::from_iterator(free.len(), free.iter().map(|&i| b[i][c]));
                let xv = chol.solve(&bv);
                for (r, &i) in free.iter().enumerate() {
                    reference[i][c] = xv[r];
                }
            }
            let scale = reference.iter().map(|v| v.amax()).fold(0.0, f64::max);
            for o in [
                FactorOrdering::Amd,
                FactorOrdering::NestedDissection,
                FactorOrdering::Smaller,
            ] {
                set_factor_ordering(o);
                let mut x = vec![Vec3::zeros(); st.len()];
                solve_global_system(st, a, DirectMethod::Sparse, &b, &mut x, 0.0).unwrap();
                let err = x
                    .iter()
                    .zip(&reference)
                    .map(|(u, v)| (u - v).amax())
                    .fold(0.0, f64::max)
                    / scale;
                assert!(err < 1e-10, "{label}, a = {a}, {o:?}: error {err:e}");
            }
        }
    }
    set_factor_ordering(FactorOrdering::Smaller);
}

#[test]
fn nested_dissection_has_less_fill_than_amd_on_a_lattice() {
    let _g = lock();
    let mut spec = common::spring_bar([10, 10, 10], H, 0.0);
    for (i, p) in spec.positions.iter().enumerate() {
        spec.pinned[i] = p.x < H;
    }
    let mut w = World::new(params(StepMethod::LocalGlobal, Scheme::ImplicitEuler, 10)).unwrap();
    w.add_body(&spec).unwrap();
    for dofs in [1, 3] {
        set_factor_ordering(FactorOrdering::Amd);
        let amd = factor_stats(w.state(), 3600.0, dofs, 1, 1).unwrap();
        set_factor_ordering(FactorOrdering::NestedDissection);
        let nd = factor_stats(w.state(), 3600.0, dofs, 1, 1).unwrap();
        set_factor_ordering(FactorOrdering::Smaller);
        let best = factor_stats(w.state(), 3600.0, dofs, 1, 1).unwrap();
        assert_eq!(amd.rows, nd.rows);
        assert_eq!(
            best.nnz,
            nd.nnz.min(amd.nnz),
            "the default keeps the smaller factor"
        );
        assert!(
            (nd.nnz as f64) < 0.95 * amd.nnz as f64,
            "{dofs} dof(s) per particle: nested dissection {} entries, AMD {}",
            nd.nnz,
            amd.nnz
        );
    }
}

/// Positions after 8 quasi-Newton midpoint steps (`iterations` a step at least, converged to
/// the midpoint tolerance) of the 16×4×4 bar with volume terms (λ = 10 μ), released at rest;
/// H₀ factored in single precision if `single`.
fn newton_run(threads: usize, iterations: usize, single: bool) -> Vec<Vec3> {
    set_single_precision_hessian(single);
    let mut w = World::new(params(StepMethod::Newton, Scheme::Midpoint, iterations)).unwrap();
    w.set_threads(threads).unwrap();
    w.add_body(&common::spring_bar([16, 4, 4], H, 0.0)).unwrap();
    let terms = common::volume_terms(&w, H, 10.0 * 5.0 * K * 1000.0 * H * H);
    w.set_affine_terms(terms).unwrap();
    w.step(8).unwrap();
    assert!(w.last_step_newton(), "the quasi-Newton step ran");
    set_single_precision_hessian(true);
    w.particles().x.clone()
}

fn max_diff(a: &[Vec3], b: &[Vec3]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(u, v)| (u - v).amax())
        .fold(0.0, f64::max)
}

#[test]
fn the_newton_step_is_the_same_under_both_orderings_and_on_one_and_two_threads() {
    let _g = lock();
    let rest = common::spring_bar([16, 4, 4], H, 0.0).positions;
    // The ordering changes only the rounding of an exact factor of H₀.
    set_factor_ordering(FactorOrdering::Amd);
    let amd = newton_run(1, 3, false);
    set_factor_ordering(FactorOrdering::NestedDissection);
    let nd = newton_run(1, 3, false);
    let motion = max_diff(&amd, &rest);
    assert!(motion > 1e-2, "the bar moved ({motion:e} m)");
    let d = max_diff(&amd, &nd);
    assert!(
        d < 1e-6 * motion,
        "AMD vs nested dissection: {d:e} of {motion:e}"
    );
    // H₀ in single precision: as close to a converged reference (60 iterations a step) as
    // with H₀ in double precision — the L-BFGS iteration corrects its rounding like any other
    // departure of H₀ from the Hessian.
    let reference = newton_run(1, 60, false);
    let single = newton_run(1, 3, true);
    let (e64, e32) = (max_diff(&nd, &reference), max_diff(&single, &reference));
    assert!(
        e32 <= 1.2 * e64 + 1e-6 * motion,
        "single-precision H₀ {e32:e} from the reference, double {e64:e}"
    );
    // Bit for bit on 1 and 2 threads, in either precision.
    let bits = |x: &[Vec3]| -> Vec<u64> {
        x.iter()
            .flat_map(|v| v.iter().map(|c| c.to_bits()))
            .collect()
    };
    assert_eq!(
        bits(&single),
        bits(&newton_run(2, 3, true)),
        "1 and 2 threads differ (f32)"
    );
    assert_eq!(
        bits(&nd),
        bits(&newton_run(2, 3, false)),
        "1 and 2 threads differ (f64)"
    );
}

/// Steps a world 3 steps, applies `change`, steps 3 more; and a world built directly in the
/// changed configuration from the state after the first 3 steps. Returns the largest
/// difference of the two after the last steps, and the motion during them.
fn change_then_step(method: StepMethod, change: &dyn Fn(&mut World)) -> (f64, f64) {
    let spec = common::spring_bar([12, 4, 4], H, 0.0);
    let p = params(method, Scheme::ImplicitEuler, 2);
    let mut a = World::new(p).unwrap();
    a.add_body(&spec).unwrap();
    a.step(3).unwrap();
    let (x3, v3) = (a.particles().x.clone(), a.particles().v.clone());
    change(&mut a);
    a.step(3).unwrap();
    let mut b = World::new(p).unwrap();
    b.add_body(&spec).unwrap();
    change(&mut b);
    b.set_positions(x3.clone()).unwrap();
    b.set_velocities(v3).unwrap();
    b.step(3).unwrap();
    let diff = a
        .particles()
        .x
        .iter()
        .zip(&b.particles().x)
        .map(|(u, v)| (u - v).amax())
        .fold(0.0, f64::max);
    let motion = a
        .particles()
        .x
        .iter()
        .zip(&x3)
        .map(|(u, v)| (u - v).amax())
        .fold(0.0, f64::max);
    (diff, motion)
}

#[test]
fn a_stiffness_or_pin_change_refactors() {
    let _g = lock();
    set_factor_ordering(FactorOrdering::NestedDissection);
    let stiffer = |w: &mut World| {
        let ng = w.groups().len();
        w.set_stiffness(0, ng, &[4.0 * K]).unwrap();
    };
    let pin_more = |w: &mut World| {
        let pins: Vec<bool> = w.particles().x_rest.iter().map(|p| p.x < 3.0 * H).collect();
        w.set_pinned(pins).unwrap();
    };
    for method in [StepMethod::LocalGlobal, StepMethod::Newton] {
        for (label, change) in [
            ("stiffness", &stiffer as &dyn Fn(&mut World)),
            ("pins", &pin_more),
        ] {
            let (diff, motion) = change_then_step(method, change);
            assert!(motion > 1e-5, "{method:?}, {label}: moved {motion:e} m");
            // Two iterations a step: a stale factor (the old system) would leave the
            // continued world far from the rebuilt one (by 34 cm for the stiffness change with
            // the stiffness left out of the solver's key); rounding (H₀ in single precision)
            // leaves 1e-8 of the motion.
            assert!(
                diff < 1e-6 * motion,
                "{method:?}, {label}: {diff:e} against a world built changed ({motion:e} m)"
            );
        }
    }
}
