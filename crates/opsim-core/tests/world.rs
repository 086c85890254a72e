//! Time stepping: conservation, pins, contact, long-run stability, determinism.
#![allow(clippy::needless_range_loop)] // index loops read clearer over parallel state arrays

mod common;
use common::*;
use opsim_core::settings::Solver;
use opsim_core::shape_match::Mode;
use opsim_core::Vec3;
use rand::Rng;

fn perturb(w: &mut opsim_core::world::World, seed: u64, s: f64) {
    let mut r = rng(seed);
    let mut x = w.particles().x.clone();
    for x in x.iter_mut() {
        *x += rand_vec(&mut r, s);
    }
    let v = (0..x.len()).map(|_| rand_vec(&mut r, 1.0)).collect();
    w.set_positions(x).unwrap();
    w.set_velocities(v).unwrap();
}

#[test]
fn linear_momentum_is_conserved_exactly_without_external_forces() {
    for mode in [Mode::Rigid, Mode::Linear, Mode::Quadratic] {
        for solver in [Solver::Jacobi, Solver::GaussSeidel] {
            let mut w = world(1.0 / 60.0, 10, Vec3::zeros());
            w.update_params(|p| p.solver = solver).unwrap();
            w.add_body(&lattice_body([5, 4, 3], 0.1, Vec3::zeros(), true, mode))
                .unwrap();
            perturb(&mut w, 7, 0.02);
            let p0 = w.linear_momentum();
            let scale: f64 = w.particles().weight.iter().sum::<f64>();
            for _ in 0..20 {
                w.step(1).unwrap();
                let p = w.linear_momentum();
                assert!(
                    (p - p0).norm() < 1e-12 * scale,
                    "{mode:?} {solver:?}: Δp = {}",
                    (p - p0).norm()
                );
            }
        }
    }
}

/// Position-based corrections are torque-free about the positions they act on, so the step
/// conserves angular momentum up to O(Δt²) per step (the correction Δ and the velocity v of the
/// previous step give L' − L = Σ m Δ × v). A spinning undeformed body shows it: the drift per
/// step falls at second order as Δt is refined.
#[test]
fn angular_momentum_drift_is_second_order_in_dt() {
    let spin = |dt: f64| {
        let mut w = world(dt, 10, Vec3::zeros());
        w.add_body(&lattice_body(
            [4, 4, 4],
            0.1,
            Vec3::repeat(-0.2),
            true,
            Mode::Rigid,
        ))
        .unwrap();
        let omega = Vec3::new(0.3, -0.5, 2.0);
        let v = (0..w.len())
            .map(|i| omega.cross(&w.particles().x[i]) + Vec3::new(0.1, 0.2, 0.3))
            .collect();
        w.set_velocities(v).unwrap();
        w.set_angular_velocities(vec![omega; w.len()]).unwrap();
        let l0 = w.angular_momentum();
        w.step(1).unwrap();
        (w.angular_momentum() - l0).norm() / l0.norm()
    };
    let (a, b, c) = (spin(1.0 / 30.0), spin(1.0 / 60.0), spin(1.0 / 120.0));
    assert!(a < 1e-2, "drift {a}");
    let (o1, o2) = ((a / b).log2(), (b / c).log2());
    assert!(
        o1 > 1.8 && o2 > 1.8,
        "orders {o1} {o2} (drifts {a} {b} {c})"
    );
}

#[test]
fn pinned_particles_never_move() {
    let mut spec = lattice_body([6, 2, 2], 0.1, Vec3::zeros(), true, Mode::Linear);
    for (i, p) in spec.positions.iter().enumerate() {
        if p.x < 0.1 {
            spec.pinned[i] = true;
        }
    }
    spec.masses[5] = 0.0; // a zero mass pins too
    let mut w = world(1.0 / 60.0, 10, Vec3::new(0.0, 0.0, -9.81));
    w.add_body(&spec).unwrap();
    let x0 = w.particles().x.clone();
    for _ in 0..200 {
        w.step(1).unwrap();
        for i in 0..w.len() {
            if w.particles().pinned[i] {
                assert_eq!(w.particles().x[i], x0[i]);
            }
        }
    }
    // And the free end did sag.
    let tip = (0..w.len())
        .filter(|&i| x0[i].x > 0.5)
        .map(|i| w.particles().x[i].z - x0[i].z);
    assert!(tip.fold(0.0, f64::min) < -1e-3);
}

fn drop_on_plane(dt: f64, alpha: f64, oriented: bool, mode: Mode) {
    let h = 0.1;
    let mut spec = lattice_body([4, 4, 4], h, Vec3::new(0.0, 0.0, 0.5), oriented, mode);
    spec.alpha = vec![alpha; spec.positions.len()];
    let mut w = world(dt, 10, Vec3::new(0.0, 0.0, -9.81));
    w.add_plane(Vec3::z(), 0.0, 0.5).unwrap();
    w.add_body(&spec).unwrap();
    let n_steps = (4.0 / dt) as usize;
    let radius = 0.5 * h;
    for _ in 0..n_steps {
        w.step(1).unwrap();
        let zmin = w
            .particles()
            .x
            .iter()
            .map(|x| x.z)
            .fold(f64::INFINITY, f64::min);
        assert!(zmin > radius - 1e-9 || oriented, "passed through: {zmin}");
        // Ellipsoids: the lowest support point stays above the plane.
        assert!(zmin > 0.0, "below the plane: {zmin}");
        let zmax = w
            .particles()
            .x
            .iter()
            .map(|x| x.z)
            .fold(f64::NEG_INFINITY, f64::max);
        assert!(zmax < 1.0, "exploded upward: {zmax}");
    }
    let vmax = w.particles().v.iter().map(|v| v.norm()).fold(0.0, f64::max);
    assert!(
        vmax < 0.05,
        "not at rest after 4 s: |v|max = {vmax} (dt {dt}, α {alpha})"
    );
    let zmin = w
        .particles()
        .x
        .iter()
        .map(|x| x.z)
        .fold(f64::INFINITY, f64::min);
    assert!(
        (zmin - radius).abs() < 0.02,
        "not resting on the plane: lowest centre {zmin}"
    );
}

#[test]
fn body_dropped_on_plane_comes_to_rest() {
    drop_on_plane(1.0 / 60.0, 0.5, true, Mode::Rigid);
    drop_on_plane(1.0 / 60.0, 0.8, false, Mode::Linear);
    drop_on_plane(1.0 / 30.0, 1.0, true, Mode::Rigid);
    drop_on_plane(1.0 / 30.0, 1.0, true, Mode::Quadratic);
}

#[test]
fn ten_thousand_steps_of_a_thousand_particles_stay_finite() {
    let mut w = world(1.0 / 60.0, 4, Vec3::new(0.0, 0.0, -9.81));
    w.add_plane(Vec3::z(), 0.0, 0.3).unwrap();
    w.add_plane(Vec3::new(1.0, 0.0, 1.0), -0.3, 0.1).unwrap();
    let mut spec = lattice_body(
        [10, 10, 10],
        0.05,
        Vec3::new(0.0, 0.0, 0.3),
        true,
        Mode::Linear,
    );
    let mut r = rng(11);
    spec.alpha = (0..1000).map(|_| r.gen_range(0.2..1.0)).collect();
    w.add_body(&spec).unwrap();
    perturb(&mut w, 12, 0.01);
    for _ in 0..10_000 {
        w.step(1).unwrap();
    }
    let p = w.particles();
    assert!(p
        .x
        .iter()
        .chain(&p.v)
        .chain(&p.omega)
        .all(|v| v.iter().all(|c| c.is_finite())));
    assert!(p.q.iter().all(|q| (q.norm() - 1.0).abs() < 1e-9));
    let zmin = p.x.iter().map(|x| x.z).fold(f64::INFINITY, f64::min);
    assert!(zmin > 0.0);
}

#[test]
fn results_are_bit_identical_for_any_thread_count() {
    let run = |threads: usize| {
        let mut w = world(1.0 / 60.0, 10, Vec3::new(0.0, 0.0, -9.81));
        w.set_threads(threads).unwrap();
        w.add_plane(Vec3::z(), 0.0, 0.5).unwrap();
        w.add_body(&lattice_body(
            [12, 10, 8],
            0.05,
            Vec3::new(0.0, 0.0, 0.2),
            true,
            Mode::Linear,
        ))
        .unwrap();
        // The lattice box-sum path is what this exercises.
        assert_eq!(w.lattice_body_count(), 1);
        perturb(&mut w, 13, 0.005);
        w.step(100).unwrap();
        (w.particles().x.clone(), w.particles().q.clone())
    };
    let (x1, q1) = run(1);
    for threads in [2, 3] {
        let (x2, q2) = run(threads);
        assert!(
            x1.iter().zip(&x2).all(|(a, b)| a == b),
            "positions differ with {threads} threads"
        );
        assert!(
            q1.iter().zip(&q2).all(|(a, b)| a == b),
            "orientations differ with {threads} threads"
        );
    }
}

/// The same body in reversed particle order (the box-sum path maps particles to lattice sites).
fn reversed(spec: &opsim_core::state::BodySpec) -> opsim_core::state::BodySpec {
    let n = spec.positions.len();
    let mut out = spec.clone();
    out.positions.reverse();
    out.masses.reverse();
    out.pinned.reverse();
    out.radii.reverse();
    out.alpha.reverse();
    if let Some(o) = out.orientations.as_mut() {
        o.reverse();
    }
    if let opsim_core::state::GroupSpec::Implicit(edges) = &mut out.groups {
        for e in edges.iter_mut() {
            *e = [n as u32 - 1 - e[1], n as u32 - 1 - e[0]];
        }
        edges.sort_unstable();
    }
    out
}

/// 60 steps of `spec` on a plane, with or without the box-sum path (expecting `lattice`
/// bodies on it); the positions.
fn run_op(spec: &opsim_core::state::BodySpec, box_sums: bool, lattice: usize) -> Vec<Vec3> {
    let mut st = opsim_core::state::State::default();
    st.add_plane(Vec3::z(), 0.05, 0.3).unwrap();
    st.add_body(spec).unwrap();
    let mut op = opsim_core::op::OpSolver::default();
    op.set_box_sums(box_sums);
    op.prepare(&st);
    assert_eq!(op.lattice_body_count(), lattice);
    let params = opsim_core::settings::Params {
        dt: 1.0 / 60.0,
        iterations: 10,
        gravity: Vec3::new(0.0, 0.0, -9.81),
        ..Default::default()
    };
    let mut contact = opsim_core::contact::ContactSolver::default();
    for _ in 0..60 {
        op.step(&mut st, &params, &mut contact, 0.0);
    }
    st.particles.x
}

/// A lattice filled only inside a ball (a mesh sampled on a lattice), in shuffled order, takes
/// the box-sum path over its bounding lattice and matches the membership loop.
#[test]
fn partial_lattices_take_the_box_sum_path() {
    let h = 0.05;
    let mut r = rng(5);
    for (dims, mode) in [([9, 8, 7], Mode::Rigid), ([6, 6, 6], Mode::Linear)] {
        let full = lattice_body(dims, h, Vec3::new(0.1, 0.2, 0.3), true, mode);
        let c = full.positions.iter().sum::<Vec3>() / full.positions.len() as f64;
        let rad = 0.5 * h * dims[1] as f64;
        let mut pos: Vec<Vec3> = full
            .positions
            .iter()
            .filter(|p| (*p - c).norm() < rad)
            .copied()
            .collect();
        for i in (1..pos.len()).rev() {
            pos.swap(i, r.gen_range(0..=i));
        }
        let np = pos.len();
        let mut spec = full.clone();
        spec.groups = opsim_core::state::GroupSpec::Implicit(
            opsim_core::neighbors::radius_edges(&pos, 1.75 * h).unwrap(),
        );
        spec.masses = (0..np).map(|i| 0.1 + 0.01 * (i % 7) as f64).collect();
        spec.pinned = pos.iter().map(|p| p.x < c.x - 0.5 * rad).collect();
        spec.radii = (0..np)
            .map(|i| Vec3::new(0.02, 0.025, 0.015 + 0.001 * (i % 3) as f64))
            .collect();
        spec.alpha = vec![0.9; np];
        spec.orientations = Some((0..np).map(|_| rand_quat(&mut r)).collect());
        spec.beta = 0.3;
        spec.positions = pos;
        let a = run_op(&spec, true, 1);
        let b = run_op(&spec, false, 0);
        let err = a
            .iter()
            .zip(&b)
            .map(|(x, y)| (x - y).norm())
            .fold(0.0, f64::max);
        assert!(err <= 1e-12 * rad, "{dims:?}: max |dx| = {err:e}");
    }
    // A thin shell in a large box has too many empty sites.
    let full = lattice_body([12, 12, 12], h, Vec3::zeros(), false, Mode::Rigid);
    let pos: Vec<Vec3> = full
        .positions
        .iter()
        .filter(|p| p.x < h || p.y < h)
        .copied()
        .collect();
    let mut spec = full.clone();
    let np = pos.len();
    spec.groups = opsim_core::state::GroupSpec::Implicit(
        opsim_core::neighbors::radius_edges(&pos, 1.75 * h).unwrap(),
    );
    spec.masses = vec![0.1; np];
    spec.pinned = vec![false; np];
    spec.radii = vec![Vec3::repeat(0.02); np];
    spec.alpha = vec![1.0; np];
    spec.positions = pos;
    let mut st = opsim_core::state::State::default();
    st.add_body(&spec).unwrap();
    let mut op = opsim_core::op::OpSolver::default();
    op.prepare(&st);
    assert_eq!(op.lattice_body_count(), 0);
}

#[test]
fn lattice_path_matches_the_general_path() {
    let h = 0.05;
    for (dims, mode, radius) in [
        ([7, 5, 4], Mode::Linear, 1.75),
        ([6, 1, 3], Mode::Rigid, 1.9),
        ([2, 2, 2], Mode::Rigid, 1.8),
    ] {
        let mut spec = lattice_body(dims, h, Vec3::new(0.3, -0.2, 0.1), true, mode);
        let pos = spec.positions.clone();
        spec.groups = opsim_core::state::GroupSpec::Implicit(
            opsim_core::neighbors::radius_edges(&pos, radius * h).unwrap(),
        );
        let np = pos.len();
        spec.pinned = pos.iter().map(|p| p.x < 0.3 + h).collect();
        spec.masses = (0..np).map(|i| 0.1 + 0.01 * (i % 5) as f64).collect();
        spec.alpha = (0..np).map(|i| 0.7 + 0.03 * (i % 10) as f64).collect();
        spec.orientations = Some(
            (0..np)
                .map(|i| opsim_core::Quat::from_euler_angles(0.1 * i as f64, 0.2, 0.05))
                .collect(),
        );
        let a = run_op(&spec, true, 1);
        let b = run_op(&reversed(&spec), true, 1);
        let general = run_op(&spec, false, 0);
        let size = (pos[np - 1] - pos[0]).norm();
        let err = (0..np)
            .map(|i| (a[i] - b[np - 1 - i]).norm())
            .fold(0.0, f64::max);
        assert!(err <= 1e-12 * size, "{dims:?} reversed: max |dx| = {err:e}");
        let err = (0..np)
            .map(|i| (a[i] - general[i]).norm())
            .fold(0.0, f64::max);
        assert!(err <= 1e-12 * size, "{dims:?} general: max |dx| = {err:e}");
    }
    // Other radii (not the 3×3×3 stencil) keep the general path.
    let mut spec = lattice_body([4, 4, 4], h, Vec3::zeros(), true, Mode::Rigid);
    spec.groups = opsim_core::state::GroupSpec::Implicit(
        opsim_core::neighbors::radius_edges(&spec.positions, 1.5 * h).unwrap(),
    );
    let mut w = world(1.0 / 60.0, 10, Vec3::zeros());
    w.add_body(&spec).unwrap();
    assert_eq!(w.lattice_body_count(), 0);
    // Quadratic mode and plasticity too.
    let mut spec = lattice_body([4, 4, 4], h, Vec3::zeros(), true, Mode::Quadratic);
    w.add_body(&spec).unwrap();
    spec.mode = Mode::Rigid;
    spec.plasticity = Some(opsim_core::state::Plasticity {
        yield_: 0.01,
        creep: 5.0,
        max: 0.5,
    });
    w.add_body(&spec).unwrap();
    assert_eq!(w.lattice_body_count(), 0);
}

#[test]
fn plasticity_keeps_a_permanent_set() {
    let h = 0.1;
    let mut spec = lattice_body([8, 2, 2], h, Vec3::zeros(), false, Mode::Rigid);
    spec.plasticity = Some(opsim_core::state::Plasticity {
        yield_: 0.01,
        creep: 5.0,
        max: 0.5,
    });
    for (i, p) in spec.positions.iter().enumerate() {
        spec.pinned[i] = p.x < h;
    }
    let mut w = world(1.0 / 60.0, 3, Vec3::new(0.0, 0.0, -9.81));
    w.add_body(&spec).unwrap();
    let tip = |w: &opsim_core::world::World| {
        (0..w.len())
            .filter(|&i| w.particles().x_rest[i].x > 0.7)
            .map(|i| w.particles().x[i].z)
            .sum::<f64>()
    };
    let z0 = tip(&w);
    w.step(240).unwrap();
    let loaded = tip(&w);
    w.update_params(|p| p.gravity = Vec3::zeros()).unwrap();
    w.update_params(|p| p.damping = 2.0).unwrap();
    w.step(600).unwrap();
    let unloaded = tip(&w);
    assert!(loaded < z0 - 1e-3);
    // With plasticity the beam does not spring back to its rest shape.
    assert!(
        unloaded < z0 - 0.3 * (z0 - loaded),
        "sprang back: {z0} {loaded} {unloaded}"
    );
}

#[test]
fn invalid_bodies_and_parameters_are_rejected_without_changes() {
    let mut w = world(1.0 / 60.0, 10, Vec3::zeros());
    let good = lattice_body([2, 2, 2], 0.1, Vec3::zeros(), true, Mode::Rigid);
    let mut bad = good.clone();
    bad.positions[3].x = f64::INFINITY;
    assert!(w.add_body(&bad).is_err());
    let mut bad = good.clone();
    bad.masses = vec![0.0; 8];
    assert!(w.add_body(&bad).is_err());
    let mut bad = good.clone();
    bad.radii[0] = Vec3::zeros();
    assert!(w.add_body(&bad).is_err());
    let mut bad = good.clone();
    bad.groups = opsim_core::state::GroupSpec::Explicit(vec![vec![0, 1], vec![]]);
    assert!(w.add_body(&bad).is_err());
    let mut bad = good.clone();
    bad.groups = opsim_core::state::GroupSpec::Implicit(vec![[0, 99]]);
    assert!(w.add_body(&bad).is_err());
    assert_eq!(w.len(), 0);
    assert!(w.bodies().is_empty());
    let dt = w.params().dt;
    assert!(w.update_params(|p| p.dt = 0.0).is_err());
    assert!(w.update_params(|p| p.iterations = 0).is_err());
    assert!(w.update_params(|p| p.iterations = usize::MAX).is_err());
    assert!(w.update_params(|p| p.damping = f64::NAN).is_err());
    assert_eq!(w.params().dt, dt);
    assert_eq!(w.params().iterations, 10);
    assert!(w.set_threads(usize::MAX).is_err());
}

/// One Jacobi round against the one-group kernel: with v = 0, no gravity, α = 1 and one
/// iteration, a step moves x_i to x_i + Σ_k w_k (g_ik − x_i), g from `match_single` on group k.
/// Rigid and linear groups take the engine's fast path, quadratic ones the general path.
#[test]
fn a_jacobi_round_matches_the_one_group_kernel() {
    use opsim_core::shape_match::match_single;
    for (mode, oriented) in [
        (Mode::Rigid, false),
        (Mode::Rigid, true),
        (Mode::Linear, true),
        (Mode::Quadratic, false),
    ] {
        let mut w = world(1.0 / 60.0, 1, Vec3::zeros());
        let mut spec = lattice_body([4, 3, 3], 0.1, Vec3::new(3.0, -2.0, 1.0), oriented, mode);
        let mut r = rng(21);
        spec.masses = (0..spec.positions.len())
            .map(|_| r.gen_range(0.5..1.5))
            .collect();
        w.add_body(&spec).unwrap();
        let rest = w.particles().x_rest.clone();
        let x = w
            .particles()
            .x
            .iter()
            .map(|x| x + rand_vec(&mut r, 0.03))
            .collect();
        w.set_positions(x).unwrap();
        let x0 = w.particles().x.clone();
        let mut expect = x0.clone();
        for k in 0..w.groups().len() {
            let rg = w.groups().range(k);
            let mem: Vec<usize> = w.groups().members[rg].iter().map(|&i| i as usize).collect();
            let pr: Vec<Vec3> = mem.iter().map(|&i| rest[i]).collect();
            let pc: Vec<Vec3> = mem.iter().map(|&i| x0[i]).collect();
            let pm: Vec<f64> = mem.iter().map(|&i| spec.masses[i]).collect();
            let q1 = vec![opsim_core::Quat::identity(); mem.len()];
            let radii: Vec<Vec3> = mem.iter().map(|&i| spec.radii[i]).collect();
            let orient = oriented.then_some((&q1[..], &q1[..], &radii[..]));
            let res = match_single(&pr, &pc, &pm, orient, mode, spec.beta).unwrap();
            for (j, &i) in mem.iter().enumerate() {
                expect[i] += w.groups().weight[k] * (res.goals[j] - x0[i]);
            }
        }
        w.step(1).unwrap();
        for i in 0..w.len() {
            let d = (w.particles().x[i] - expect[i]).norm();
            assert!(
                d < 1e-9,
                "{mode:?} oriented={oriented}: particle {i} off by {d}"
            );
        }
    }
}
