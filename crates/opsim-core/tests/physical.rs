//! The physical solver (`docs/theory.md` §6): the energy and its gradient, monotone local–global
//! iterations, iteration-count independence, static solves, determinism.
#![allow(clippy::needless_range_loop)] // index loops read clearer over parallel state arrays

use opsim_core::model::SplitMix64;
use opsim_core::physical::*;
use opsim_core::settings::{Params, Solver};
use opsim_core::shape_match::Mode;
use opsim_core::state::{BodySpec, GroupSpec};
use opsim_core::world::World;
use opsim_core::{Quat, Vec3};

/// Lattice bar of n[0] × n[1] × n[2] particles, spacing h, groups of radius `radius`·h, the
/// layer at x < h pinned when `pin`.
fn bar(n: [usize; 3], h: f64, radius: f64, oriented: bool, pin: bool) -> BodySpec {
    let mut pos = Vec::new();
    for i in 0..n[0] {
        for j in 0..n[1] {
            for k in 0..n[2] {
                pos.push(Vec3::new(i as f64 + 0.5, j as f64 + 0.5, k as f64 + 0.5) * h);
            }
        }
    }
    let np = pos.len();
    let edges = opsim_core::neighbors::radius_edges(&pos, radius * h).unwrap();
    BodySpec {
        masses: vec![1000.0 * h * h * h; np],
        pinned: pos.iter().map(|p| pin && p.x < h).collect(),
        orientations: None,
        radii: vec![Vec3::new(0.5, 0.4, 0.3) * h; np],
        oriented,
        groups: GroupSpec::Implicit(edges),
        mode: Mode::Rigid,
        beta: 0.0,
        alpha: vec![1.0; np],
        plasticity: None,
        stiffness: None,
        positions: pos,
    }
}

fn world(params: Params, spec: &BodySpec, k: f64) -> World {
    let mut w = World::new(params).unwrap();
    w.add_body(spec).unwrap();
    let ng = w.groups().len();
    w.set_stiffness(0, ng, &[k]).unwrap();
    w
}

fn physical(iterations: usize, dt: f64, damping: f64) -> Params {
    Params {
        dt,
        iterations,
        damping,
        integrator: Integrator::Physical,
        ..Params::default()
    }
}

/// Mean downward displacement of the free end.
fn sag(w: &World) -> f64 {
    let xr = &w.particles().x_rest;
    let xmax = xr.iter().map(|p| p.x).fold(f64::MIN, f64::max);
    let tip: Vec<usize> = (0..w.len()).filter(|&i| xr[i].x > xmax - 1e-9).collect();
    tip.iter()
        .map(|&i| xr[i].z - w.particles().x[i].z)
        .sum::<f64>()
        / tip.len() as f64
}

fn perturb(w: &mut World, seed: u64, s: f64) {
    let mut g = SplitMix64::new(seed);
    let mut x = w.particles().x.clone();
    for (x, pin) in x.iter_mut().zip(&w.particles().pinned) {
        if !pin {
            *x += g.vec(s);
        }
    }
    let mut q = w.particles().q.clone();
    for q in q.iter_mut() {
        *q = Quat::from_scaled_axis(g.vec(0.3)) * *q;
    }
    w.set_positions(x).unwrap();
    w.set_orientations(q).unwrap();
}

#[test]
fn energy_is_zero_for_rigid_motions_and_never_negative() {
    let mut w = world(
        Params::default(),
        &bar([5, 3, 3], 0.1, 1.75, true, false),
        1e4,
    );
    let q = SplitMix64::new(3).quat();
    let t = Vec3::new(0.3, -2.0, 5.0);
    let x: Vec<Vec3> = w.particles().x_rest.iter().map(|p| q * p + t).collect();
    w.set_positions(x).unwrap();
    let qr = w.particles().q_rest.clone();
    w.set_orientations(qr.iter().map(|r| q * r).collect())
        .unwrap();
    let e = w.energy();
    let scale = 1e4 * w.particles().weight.iter().sum::<f64>() * 0.1 * 0.1;
    assert!(e.abs() < 1e-24 * scale, "rigid motion: E = {e}");
    for s in 0..20 {
        perturb(&mut w, s, 0.05);
        assert!(w.energy() > 0.0);
    }
}

#[test]
fn gradient_matches_finite_differences_and_the_goals() {
    for oriented in [false, true] {
        let mut w = world(
            Params::default(),
            &bar([4, 3, 2], 0.1, 1.75, oriented, false),
            3e3,
        );
        perturb(&mut w, 1, 0.03);
        let ng = w.groups().len();
        let ks: Vec<f64> = (0..ng)
            .map(|k| 1e3 * (1.0 + k as f64 / ng as f64))
            .collect();
        w.set_stiffness(0, ng, &ks).unwrap();
        let (_, grad) = w.energy_gradient();
        let h = 1e-6;
        let gmax = grad.iter().map(|g| g.amax()).fold(0.0, f64::max);
        for i in [0, 5, 11, 23] {
            for a in 0..3 {
                let x0 = w.particles().x[i][a];
                let mut x = w.particles().x.clone();
                x[i][a] = x0 + h;
                w.set_positions(x).unwrap();
                let ep = w.energy();
                let mut x = w.particles().x.clone();
                x[i][a] = x0 - h;
                w.set_positions(x).unwrap();
                let em = w.energy();
                let mut x = w.particles().x.clone();
                x[i][a] = x0;
                w.set_positions(x).unwrap();
                let fd = (ep - em) / (2.0 * h);
                assert!(
                    (fd - grad[i][a]).abs() < 1e-6 * gmax,
                    "oriented={oriented} particle {i} axis {a}: fd {fd} vs {}",
                    grad[i][a]
                );
            }
        }
        // −∂E/∂x_i = Σ_k k_k m_i (g_ik − x_i) with the goals of the OP code path (rigid mode).
        let maps = w.goal_maps();
        let g = w.groups();
        for i in 0..w.len() {
            let mut f = Vec3::zeros();
            for &m in &g.p_members[g.p_offsets[i]..g.p_offsets[i + 1]] {
                let k = g.group_of[m as usize] as usize;
                let goal = maps[k].goal(&g.q[m as usize], false);
                f += ks[k] * w.particles().weight[i] * (goal - w.particles().x[i]);
            }
            assert!((f + grad[i]).norm() < 1e-9 * gmax, "particle {i}");
        }
    }
}

#[test]
fn local_global_iterations_never_raise_the_step_objective() {
    for global in [
        GlobalStep::Jacobi,
        GlobalStep::GaussSeidel,
        GlobalStep::Direct,
    ] {
        for oriented in [false, true] {
            let mut p = physical(30, 1.0 / 60.0, 0.0);
            p.physical.global = global;
            let mut w = world(p, &bar([6, 3, 3], 0.1, 1.75, oriented, true), 1e4);
            perturb(&mut w, 2, 0.04);
            let tr = w.physical_step_trace().unwrap();
            assert_eq!(tr.len(), 31);
            for (n, win) in tr.windows(2).enumerate() {
                assert!(
                    win[1] <= win[0] + 1e-12 * win[0].abs(),
                    "{global:?} oriented={oriented}: Φ rose at iteration {n}: {} -> {}",
                    win[0],
                    win[1]
                );
            }
            assert!(tr[30] < tr[0]);
        }
    }
}

fn settle(w: &mut World, max_steps: usize) -> f64 {
    let mut last = f64::NAN;
    for _ in 0..max_steps / 10 {
        w.step(10).unwrap();
        let s = sag(w);
        if (s - last).abs() < 1e-7 * s.abs() {
            break;
        }
        last = s;
    }
    sag(w)
}

#[test]
fn static_sag_does_not_depend_on_the_iteration_count_unlike_plain_op() {
    let spec = bar([12, 3, 3], 0.1, 1.75, false, true);
    let k = 2e4;
    let mut phys = Vec::new();
    for it in [20, 200] {
        let mut w = world(physical(it, 1.0 / 60.0, 6.0), &spec, k);
        phys.push(settle(&mut w, 3000));
    }
    let mut stat = world(Params::default(), &spec, k);
    let rep = stat.solve_static(&StaticOptions::default()).unwrap();
    assert!(rep.converged, "{rep:?}");
    let s_static = sag(&stat);
    let rel = (phys[0] - phys[1]).abs() / phys[1];
    assert!(rel < 0.01, "physical sag {phys:?}");
    assert!(
        (phys[1] - s_static).abs() < 1e-4 * s_static,
        "{phys:?} vs static {s_static}"
    );
    let mut op = Vec::new();
    for it in [20, 200] {
        let mut w = world(
            Params {
                iterations: it,
                damping: 6.0,
                ..Params::default()
            },
            &spec,
            k,
        );
        op.push(settle(&mut w, 3000));
    }
    assert!(
        op[0] > 2.0 * op[1],
        "plain OP sag should depend strongly on n: {op:?}"
    );
}

#[test]
fn static_sag_converges_as_dt_is_refined() {
    let spec = bar([10, 2, 2], 0.1, 1.75, false, true);
    let mut s = Vec::new();
    for dt in [1.0 / 30.0, 1.0 / 120.0] {
        let mut w = world(physical(20, dt, 6.0), &spec, 2e4);
        s.push(settle(&mut w, (20.0 / dt) as usize));
    }
    assert!((s[0] - s[1]).abs() < 1e-4 * s[1], "{s:?}");
}

#[test]
fn static_solve_converges_with_every_global_step() {
    let spec = bar([8, 2, 2], 0.1, 1.75, true, true);
    let mut reference = None;
    for (global, acceleration, iters) in [
        (GlobalStep::Direct, Acceleration::Anderson { depth: 5 }, 400),
        (GlobalStep::Direct, Acceleration::None, 3000),
        (
            GlobalStep::Jacobi,
            Acceleration::Anderson { depth: 8 },
            6000,
        ),
    ] {
        let mut w = world(Params::default(), &spec, 1e4);
        let rep = w
            .solve_static(&StaticOptions {
                max_iterations: iters,
                tol: 1e-8,
                global,
                acceleration,
            })
            .unwrap();
        assert!(rep.converged, "{global:?} {acceleration:?}: {rep:?}");
        let s = sag(&w);
        let r = *reference.get_or_insert(s);
        assert!((s - r).abs() < 1e-5 * r, "{global:?}: {s} vs {r}");
    }
}

#[test]
fn free_fall_is_exact_with_the_direct_global_step() {
    let mut w = world(
        physical(3, 0.01, 0.0),
        &bar([3, 3, 3], 0.1, 1.75, true, false),
        1e5,
    );
    let c0: Vec3 = w.particles().x.iter().sum::<Vec3>() / w.len() as f64;
    w.step(50).unwrap();
    let c: Vec3 = w.particles().x.iter().sum::<Vec3>() / w.len() as f64;
    // Implicit Euler free fall: z_n = z_0 − g h² n(n+1)/2.
    let expect = -9.81 * 0.01 * 0.01 * 50.0 * 51.0 / 2.0;
    assert!(
        ((c - c0).z - expect).abs() < 1e-9,
        "{} vs {expect}",
        (c - c0).z
    );
    assert!(w.energy() < 1e-18);
}

#[test]
fn physical_results_are_bit_identical_for_any_thread_count() {
    let run = |threads: usize, global: GlobalStep, acc: Acceleration, scheme: Scheme| {
        let mut p = physical(15, 1.0 / 60.0, 0.5);
        p.physical = PhysicalParams {
            global,
            acceleration: acc,
            scheme,
            ..PhysicalParams::default()
        };
        let mut w = world(p, &bar([14, 4, 4], 0.1, 1.75, true, true), 1e4);
        w.set_threads(threads).unwrap();
        perturb(&mut w, 4, 0.02);
        w.step(5).unwrap();
        let _ = w.solve_static(&StaticOptions {
            max_iterations: 20,
            ..StaticOptions::default()
        });
        let mut h = 0u64;
        for x in &w.particles().x {
            for v in x.iter() {
                h = h.rotate_left(7) ^ v.to_bits();
            }
        }
        h
    };
    for (g, a, s) in [
        (
            GlobalStep::Direct,
            Acceleration::None,
            Scheme::ImplicitEuler,
        ),
        (
            GlobalStep::Direct,
            Acceleration::Anderson { depth: 5 },
            Scheme::Midpoint,
        ),
        (
            GlobalStep::Jacobi,
            Acceleration::Chebyshev { rho: 0.9 },
            Scheme::ImplicitEuler,
        ),
        (
            GlobalStep::Jacobi,
            Acceleration::Anderson { depth: 4 },
            Scheme::ImplicitEuler,
        ),
    ] {
        assert_eq!(run(1, g, a, s), run(3, g, a, s), "{g:?} {a:?} {s:?}");
    }
}

#[test]
fn position_based_default_is_untouched() {
    let p = Params::default();
    assert_eq!(p.integrator, Integrator::PositionBased);
    assert_eq!(p.solver, Solver::Jacobi);
}

#[test]
fn bad_input_is_refused() {
    let mut w = world(
        Params::default(),
        &bar([4, 2, 2], 0.1, 1.75, false, false),
        1e4,
    );
    let ng = w.groups().len();
    assert!(w.set_stiffness(0, ng, &[0.0]).is_err());
    assert!(w.set_stiffness(0, ng, &[-1.0]).is_err());
    assert!(w.set_stiffness(0, ng, &[f64::NAN]).is_err());
    assert!(w.set_stiffness(0, ng + 1, &[1.0]).is_err());
    assert!(w.set_stiffness(0, ng, &[1.0, 2.0]).is_err());
    // No pinned particle: no static equilibrium under gravity.
    assert!(w.solve_static(&StaticOptions::default()).is_err());
    let mut p = Params::default();
    p.physical.acceleration = Acceleration::Chebyshev { rho: 1.5 };
    assert!(World::new(p).is_err());
    p.physical.acceleration = Acceleration::Anderson { depth: 0 };
    assert!(World::new(p).is_err());
}
