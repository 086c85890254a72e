//! The physical solver's global step: the two-level preconditioned CG solve and faer's sparse
//! Cholesky against a dense solve of the system built here from the energy's definition; the
//! static equilibrium the iterative solve converges to against the direct one; determinism.
//!
//! The solver selection is process-wide, so every test that sets it holds `LOCK`.

mod common;

use nalgebra::{DMatrix, DVector};
use opsim_core::physical::{
    profile, set_direct_method, set_legacy_global, solve_global_system, DirectMethod, AUTO_MIN_ROWS,
};
use opsim_core::settings::{Acceleration, Integrator, Params, PhysicalParams, StaticOptions};
use opsim_core::state::{BodySpec, State};
use opsim_core::world::World;
use opsim_core::Vec3;
use std::sync::Mutex;

static LOCK: Mutex<()> = Mutex::new(());

fn lock() -> std::sync::MutexGuard<'static, ()> {
    LOCK.lock().unwrap_or_else(|e| e.into_inner())
}

fn params(iterations: usize, damping: f64) -> Params {
    Params {
        integrator: Integrator::Physical,
        iterations,
        damping,
        physical: PhysicalParams {
            acceleration: Acceleration::Anderson { depth: 5 },
            ..PhysicalParams::default()
        },
        ..Params::default()
    }
}

/// The free particles' Hessian of Σ_i a m_i |x_i|²/2 + E with the frame rotations fixed, from
/// the energy E = Σ_k (k_k/2) Σ_{i∈k} m_i |x_i − c_k − R_k q_i|², c_k = Σ m_j x_j / Σ m_j:
/// a m_i δ_ij + Σ_{k ∋ i,j} k_k m_i (δ_ij − m_j / M_k). Returns it with the free indices.
fn dense_system(st: &State, a: f64) -> (DMatrix<f64>, Vec<usize>) {
    let p = &st.particles;
    let g = &st.groups;
    let free: Vec<usize> = (0..st.len()).filter(|&i| !p.pinned[i]).collect();
    let mut row = vec![usize::MAX; st.len()];
    for (r, &i) in free.iter().enumerate() {
        row[i] = r;
    }
    let n = free.len();
    let mut m = DMatrix::zeros(n, n);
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

/// Random right-hand side and start (pinned entries zero in b, kept in x).
fn problem(st: &State, seed: u64) -> (Vec<Vec3>, Vec<Vec3>) {
    let mut r = common::Lcg(seed);
    let b = (0..st.len())
        .map(|i| {
            if st.particles.pinned[i] {
                Vec3::zeros()
            } else {
                r.vec()
            }
        })
        .collect();
    let x0 = (0..st.len()).map(|_| r.vec() * 0.1).collect();
    (b, x0)
}

/// Per coordinate: ‖A x − b‖ over the free rows, with the dense matrix.
fn residual(m: &DMatrix<f64>, free: &[usize], b: &[Vec3], x: &[Vec3]) -> [f64; 3] {
    let mut out = [0.0; 3];
    for (c, o) in out.iter_mut().enumerate() {
        let xv = DVector::from_iterator(free.len(), free.iter().map(|&i| x[i][c]));
        let bv = DVector::from_iterator(free.len(), free.iter().map(|&i| b[i][c]));
        *o = (m * xv - bv).norm();
    }
    out
}

#[test]
fn global_solves_match_a_dense_reference() {
    for (spec, label) in [
        (common::spring_bar([8, 4, 4], 0.01, 0.0), "lattice"),
        (
            common::spring_bar([10, 5, 5], 0.01, 0.15),
            "jittered, shuffled",
        ),
    ] {
        let mut w = World::new(params(10, 0.0)).unwrap();
        w.add_body(&spec).unwrap();
        let st = w.state();
        for a in [3600.0, 0.0] {
            let (m, free) = dense_system(st, a);
            let (b, x0) = problem(st, 11);
            let chol = m.clone().cholesky().expect("SPD reference");
            let mut reference = x0.clone();
            for c in 0..3 {
                let bv = DVector::from_iterator(free.len(), free.iter().map(|&i| b[i][c]));
                let xv = chol.solve(&bv);
                for (r, &i) in free.iter().enumerate() {
                    reference[i][c] = xv[r];
                }
            }
            let scale = reference.iter().map(|v| v.amax()).fold(0.0, f64::max);
            let err = |x: &[Vec3]| {
                x.iter()
                    .zip(&reference)
                    .map(|(u, v)| (u - v).amax())
                    .fold(0.0, f64::max)
                    / scale
            };
            let mut xs = x0.clone();
            solve_global_system(st, a, DirectMethod::Sparse, &b, &mut xs, 0.0).unwrap();
            assert!(
                err(&xs) < 1e-10,
                "{label}, a = {a}: sparse error {:e}",
                err(&xs)
            );
            // The iterative solve meets its own tolerance (per coordinate, relative to the
            // start's residual), and at a tight tolerance matches the reference.
            let r0 = residual(&m, &free, &b, &x0);
            for tol in [1e-2, 1e-6, 1e-12] {
                let mut xt = x0.clone();
                let it =
                    solve_global_system(st, a, DirectMethod::TwoLevel, &b, &mut xt, tol).unwrap();
                assert!(it > 0, "{label}: the two-level solve must iterate");
                let r = residual(&m, &free, &b, &xt);
                for c in 0..3 {
                    assert!(
                        r[c] <= tol * r0[c] * (1.0 + 1e-6),
                        "{label}, a = {a}, tol {tol}: residual {:e} of {:e}",
                        r[c],
                        r0[c]
                    );
                }
                if tol == 1e-12 {
                    assert!(err(&xt) < 1e-9, "{label}, a = {a}: error {:e}", err(&xt));
                }
                // Pinned entries are left alone.
                for i in 0..st.len() {
                    if st.particles.pinned[i] {
                        assert_eq!(xt[i], x0[i]);
                    }
                }
            }
            // Started at the solution, the solve does not move it (beyond rounding): the fixed
            // point of the local–global iteration is kept.
            let mut xr = reference.clone();
            solve_global_system(st, a, DirectMethod::TwoLevel, &b, &mut xr, 1e-2).unwrap();
            assert!(
                err(&xr) < 1e-12,
                "{label}: moved off the solution by {:e}",
                err(&xr)
            );
        }
    }
}

/// Tip sag of a bar (−mean z displacement of the last x layer).
fn sag(w: &World) -> f64 {
    let xr = &w.particles().x_rest;
    let xmax = xr.iter().map(|p| p.x).fold(f64::MIN, f64::max);
    let tip: Vec<usize> = (0..w.len()).filter(|&i| xr[i].x > xmax - 1e-9).collect();
    tip.iter()
        .map(|&i| xr[i].z - w.particles().x[i].z)
        .sum::<f64>()
        / tip.len() as f64
}

#[test]
fn the_iterative_solve_keeps_the_static_equilibrium_and_the_steady_sag() {
    let _g = lock();
    let spec = common::spring_bar([14, 4, 4], 0.01, 0.0);
    let opts = StaticOptions {
        tol: 1e-11,
        max_iterations: 3000,
        ..StaticOptions::default()
    };
    let mut x = Vec::new();
    let mut sags = Vec::new();
    for m in [DirectMethod::Sparse, DirectMethod::TwoLevel] {
        set_direct_method(m);
        let mut w = World::new(params(10, 0.0)).unwrap();
        w.add_body(&spec).unwrap();
        profile::take_iterations();
        let rep = w.solve_static(&opts).unwrap();
        let (solves, _) = profile::take_iterations();
        assert_eq!(
            solves > 0,
            m == DirectMethod::TwoLevel,
            "{m:?}: which solver ran"
        );
        assert!(
            rep.converged,
            "{m:?}: static solve did not converge: {rep:?}"
        );
        x.push(w.particles().x.clone());
        sags.push(sag(&w));
    }
    let s = sags[0];
    assert!(s > 1e-4, "the bar must sag (got {s})");
    let dx = x[0]
        .iter()
        .zip(&x[1])
        .map(|(a, b)| (a - b).norm())
        .fold(0.0, f64::max);
    assert!(
        dx < 1e-8 * s,
        "static equilibria differ by {dx:e} (sag {s:e})"
    );
    // Dynamics: settled under damping with few rounds, the iterative solve reaches the same
    // static sag (the fixed point of every step is the static equilibrium).
    set_direct_method(DirectMethod::TwoLevel);
    let mut w = World::new(params(3, 8.0)).unwrap();
    w.add_body(&spec).unwrap();
    let mut last = f64::NAN;
    for _ in 0..100 {
        w.step(10).unwrap();
        let now = sag(&w);
        if (now - last).abs() < 1e-9 * now.abs() {
            break;
        }
        last = now;
    }
    set_direct_method(DirectMethod::Auto);
    let rel = sag(&w) / s - 1.0;
    assert!(
        rel.abs() < 1e-6,
        "settled sag off the static one by {rel:e}"
    );
}

fn run(spec: &BodySpec, threads: usize, steps: usize) -> Vec<u64> {
    let mut w = World::new(params(10, 0.0)).unwrap();
    w.set_threads(threads).unwrap();
    w.add_body(spec).unwrap();
    w.step(steps).unwrap();
    common::state_bits(&w)
}

#[test]
fn the_iterative_solve_is_bit_identical_on_one_and_two_threads() {
    let _g = lock();
    // A body above the automatic threshold takes the iterative solve by default.
    let big = common::spring_bar([22, 16, 16], 0.01, 0.0);
    let free = big.pinned.iter().filter(|&&p| !p).count();
    assert!(free >= AUTO_MIN_ROWS);
    set_direct_method(DirectMethod::Auto);
    profile::take_iterations();
    let one = run(&big, 1, 2);
    let (solves, its) = profile::take_iterations();
    assert!(
        solves > 0 && its > 0,
        "the default must solve {free} free particles iteratively"
    );
    assert_eq!(
        one,
        run(&big, 2, 2),
        "1 vs 2 threads (Auto, {free} free particles)"
    );
    // And a small jittered body with the iterative solve forced.
    set_direct_method(DirectMethod::TwoLevel);
    let small = common::spring_bar([10, 5, 5], 0.01, 0.15);
    let a = run(&small, 1, 10);
    let b = run(&small, 2, 10);
    set_direct_method(DirectMethod::Auto);
    assert_eq!(a, b, "1 vs 2 threads (TwoLevel, jittered)");
}

fn world_with_terms(spec: &BodySpec, p: Params, threads: usize, lam: f64) -> World {
    let mut w = World::new(p).unwrap();
    w.set_threads(threads).unwrap();
    w.add_body(spec).unwrap();
    let terms = common::volume_terms(&w, 0.01, lam);
    assert!(terms.len() > spec.positions.len() / 2, "too few terms");
    w.set_affine_terms(terms).unwrap();
    w
}

/// With volume terms (the calibrated bodies' case, whose residual the two-level step computes
/// as −∂Φ/∂x rather than b − A x), on a lattice and a jittered, shuffled body: the static
/// equilibrium of the iterative solve is the direct one; dynamics settled with 2 and with 10
/// rounds per step (the fewest the tests allow and the default) reach the same sag; the old
/// arithmetic (`set_legacy_global`) reaches it too.
#[test]
fn with_affine_terms_the_steady_state_does_not_depend_on_the_solver_or_the_rounds() {
    let _g = lock();
    for (spec, label) in [
        (common::spring_bar([12, 4, 4], 0.01, 0.0), "lattice"),
        (common::spring_bar([12, 5, 5], 0.01, 0.15), "jittered"),
    ] {
        let opts = StaticOptions {
            tol: 1e-11,
            max_iterations: 4000,
            ..StaticOptions::default()
        };
        set_direct_method(DirectMethod::Sparse);
        let mut w = world_with_terms(&spec, params(10, 0.0), 1, 3e4);
        let rep = w.solve_static(&opts).unwrap();
        assert!(rep.converged, "{label}: direct static solve: {rep:?}");
        let s = sag(&w);
        let x_ref = w.particles().x.clone();
        set_direct_method(DirectMethod::TwoLevel);
        let mut w = world_with_terms(&spec, params(10, 0.0), 1, 3e4);
        let rep = w.solve_static(&opts).unwrap();
        assert!(rep.converged, "{label}: two-level static solve: {rep:?}");
        let dx = x_ref
            .iter()
            .zip(&w.particles().x)
            .map(|(a, b)| (a - b).norm())
            .fold(0.0, f64::max);
        assert!(s > 1e-5, "{label}: the bar must sag (got {s})");
        assert!(
            dx < 1e-8 * s,
            "{label}: static equilibria differ by {dx:e} (sag {s:e})"
        );
        for (rounds, legacy) in [(2, false), (10, false), (10, true)] {
            set_legacy_global(legacy);
            let mut w = world_with_terms(&spec, params(rounds, 8.0), 1, 3e4);
            profile::take_iterations();
            let mut last = f64::NAN;
            for _ in 0..200 {
                w.step(10).unwrap();
                let now = sag(&w);
                if (now - last).abs() < 1e-10 * now.abs() {
                    break;
                }
                last = now;
            }
            set_legacy_global(false);
            let (solves, _) = profile::take_iterations();
            assert!(solves > 0, "{label}: the two-level solve must run");
            let rel = sag(&w) / s - 1.0;
            assert!(
                rel.abs() < 1e-6,
                "{label}, {rounds} rounds, legacy {legacy}: settled sag off the static one by \
                 {rel:e}"
            );
        }
    }
    set_direct_method(DirectMethod::Auto);
}

/// The two-level step with volume terms (fused residual, warm rotations) is bit-identical on one
/// and two threads, and a free vibration stays within 1 % of the direct solve's tip path.
#[test]
fn with_affine_terms_the_iterative_step_is_bit_identical_and_tracks_the_direct_one() {
    let _g = lock();
    let spec = common::spring_bar([12, 5, 5], 0.01, 0.15);
    let run = |threads: usize, m: DirectMethod| {
        set_direct_method(m);
        let mut w = world_with_terms(&spec, params(10, 0.0), threads, 3e4);
        let mut tip = Vec::new();
        for _ in 0..30 {
            w.step(1).unwrap();
            tip.push(sag(&w));
        }
        (common::state_bits(&w), tip)
    };
    let (one, tip) = run(1, DirectMethod::TwoLevel);
    let (two, _) = run(2, DirectMethod::TwoLevel);
    let (_, tip_direct) = run(1, DirectMethod::Sparse);
    set_direct_method(DirectMethod::Auto);
    assert_eq!(one, two, "1 vs 2 threads (TwoLevel with volume terms)");
    let peak = tip_direct.iter().cloned().fold(0.0, f64::max);
    let dev = tip
        .iter()
        .zip(&tip_direct)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max);
    assert!(peak > 1e-5, "the bar must swing (peak {peak:e})");
    assert!(
        dev < 0.01 * peak,
        "tip path off the direct solve's by {dev:e} (peak {peak:e})"
    );
}
