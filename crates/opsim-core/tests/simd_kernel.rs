//! The per-group phase in SIMD lanes (`op::Kernel`) against the scalar path.
#![allow(clippy::needless_range_loop)]

mod common;
use common::*;
use opsim_core::op::{Kernel, OpSolver};
use opsim_core::settings::Params;
use opsim_core::shape_match::Mode;
use opsim_core::state::{BodySpec, State};
use opsim_core::{Quat, Vec3};
use rand::Rng;

const KERNELS: [Kernel; 4] = [Kernel::Scalar, Kernel::Portable, Kernel::Avx2, Kernel::Simd];

/// Run `steps` steps of `specs` (each perturbed) with `kernel`; positions and orientations.
fn run(specs: &[BodySpec], kernel: Kernel, steps: usize, seed: u64) -> (Vec<Vec3>, Vec<Quat>) {
    let mut st = State::default();
    for s in specs {
        st.add_body(s).unwrap();
    }
    let mut r = rng(seed);
    for i in 0..st.len() {
        if !st.particles.pinned[i] {
            st.particles.x[i] += rand_vec(&mut r, 0.01);
            st.particles.v[i] = rand_vec(&mut r, 0.5);
            st.particles.omega[i] = rand_vec(&mut r, 2.0);
        }
    }
    let mut op = OpSolver::default();
    op.set_kernel(kernel);
    let params = Params {
        dt: 1.0 / 60.0,
        iterations: 10,
        ..Params::default()
    };
    let mut contact = opsim_core::contact::ContactSolver::default();
    for k in 0..steps {
        op.step(&mut st, &params, &mut contact, k as f64 * params.dt);
    }
    (st.particles.x.clone(), st.particles.q.clone())
}

fn max_diff(a: &[Vec3], b: &[Vec3]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).norm())
        .fold(0.0, f64::max)
}

#[test]
fn lane_kernels_match_the_scalar_path() {
    let h = 0.1;
    let mut specs = vec![
        lattice_body([7, 5, 4], h, Vec3::new(0.3, -0.2, 0.1), true, Mode::Rigid),
        lattice_body([3, 4, 5], h, Vec3::new(2.0, 1.0, 0.0), false, Mode::Linear),
    ];
    specs[0].pinned[0] = true;
    specs[1].beta = 0.4;
    let reference = run(&specs, Kernel::Scalar, 100, 3);
    let size = 0.7;
    for k in KERNELS {
        let (x, q) = run(&specs, k, 100, 3);
        let dx = max_diff(&x, &reference.0);
        println!("{k:?}: lanes {}, max |Δx| = {dx:e}", k.lanes());
        assert!(dx <= 1e-12 * size, "{k:?}: {dx:e}");
        let dq = q
            .iter()
            .zip(&reference.1)
            .map(|(a, b)| a.angle_to(b))
            .fold(0.0, f64::max);
        assert!(dq <= 1e-12, "{k:?}: {dq:e}");
    }
    // Same bits from every lane backend.
    let lanes = run(&specs, Kernel::Portable, 100, 3);
    for k in [Kernel::Avx2, Kernel::Simd] {
        assert_eq!(run(&specs, k, 100, 3).0, lanes.0, "{k:?}");
    }
}

/// Random points in a box, implicit groups by radius (an irregular body: the general fast
/// path, group sizes varying).
fn random_body(n: usize, seed: u64, mode: Mode) -> BodySpec {
    let mut r = rng(seed);
    let h = 0.1;
    let pos: Vec<Vec3> = (0..n).map(|_| rand_vec(&mut r, 0.35)).collect();
    let mut spec = lattice_body([1, 1, 1], h, Vec3::zeros(), true, mode);
    let edges = opsim_core::neighbors::radius_edges(&pos, 1.6 * h).unwrap();
    spec.groups = opsim_core::state::GroupSpec::Implicit(edges);
    spec.masses = (0..n).map(|_| r.gen_range(0.5..1.5)).collect();
    spec.pinned = vec![false; n];
    spec.radii = (0..n).map(|_| Vec3::new(0.03, 0.02, 0.04)).collect();
    spec.orientations = Some((0..n).map(|_| rand_quat(&mut r)).collect());
    spec.alpha = vec![1.0; n];
    spec.positions = pos;
    spec
}

#[test]
fn lane_kernels_match_the_scalar_path_on_random_bodies() {
    for seed in 0..4 {
        let specs = vec![
            random_body(300, seed, Mode::Rigid),
            random_body(150, seed + 10, Mode::Linear),
        ];
        let reference = run(&specs, Kernel::Scalar, 100, seed);
        for k in KERNELS {
            let (x, _) = run(&specs, k, 100, seed);
            let dx = max_diff(&x, &reference.0);
            println!("seed {seed} {k:?}: max |Δx| = {dx:e}");
            assert!(dx <= 1e-12 * 0.7, "{k:?}: {dx:e}");
        }
    }
}

/// Matrices of every category: near rotations (the warm regime), random, flat (rank 2),
/// collinear (rank 1), inverted (det < 0), rotated reflections, zero, tiny and huge norms.
fn matrices(seed: u64, count: usize) -> Vec<(opsim_core::Mat3, Quat)> {
    use opsim_core::Mat3;
    let mut r = rng(seed);
    let mut out = Vec::new();
    for i in 0..count {
        let q0 = rand_quat(&mut r);
        let rot = q0.to_rotation_matrix().into_inner();
        let u = rand_vec(&mut r, 1.0).normalize();
        let v = rand_vec(&mut r, 1.0).normalize();
        let a = match i % 9 {
            0 => rot * (Mat3::identity() + 0.1 * rand_mat(&mut r)),
            1 => rand_mat(&mut r),
            2 => rot * Mat3::from_diagonal(&Vec3::new(1.0, 0.5, 0.0)),
            3 => u * v.transpose(),
            4 => rot * Mat3::from_diagonal(&Vec3::new(1.0, 0.8, -0.6)),
            5 => rot * Mat3::from_diagonal(&Vec3::new(1.0, 1.0, -1.0)),
            6 => Mat3::zeros(),
            7 => 1e-160 * rand_mat(&mut r),
            _ => 1e155 * rand_mat(&mut r),
        };
        // Warm starts: close to the answer, or anywhere.
        let warm = if i % 2 == 0 {
            Quat::from_scaled_axis(rand_vec(&mut r, 0.01)) * q0
        } else {
            rand_quat(&mut r)
        };
        out.push((a, warm));
    }
    out
}

/// Every matrix category takes the same fallback in lanes as in the scalar
/// `best_rotation_warm`, and ends on the same rotation, bit for bit, on every backend.
#[test]
fn degenerate_matrices_take_the_same_fallback_in_lanes() {
    use opsim_core::polar::{best_rotation_warm, extract_rotation_warm, STALL_ANGLE};
    use opsim_core::polar_simd::Batch;
    use pulp::Simd;
    let cases = matrices(11, 900);
    let a: Vec<_> = cases.iter().map(|c| c.0).collect();
    let warm: Vec<_> = cases.iter().map(|c| c.1).collect();
    // The scalar decisions.
    let mut expect = Vec::new();
    let mut q_scalar = warm.clone();
    let mut restarts = 0;
    for (k, q) in q_scalar.iter_mut().enumerate() {
        let s = a[k].norm();
        let unscaled = !(s > 1e-150 && s < 1e150);
        let mut probe = *q;
        let restart = !unscaled && extract_rotation_warm(&a[k], &mut probe) > STALL_ANGLE;
        restarts += restart as usize;
        expect.push((unscaled, restart));
        best_rotation_warm(&a[k], q);
    }
    assert!(restarts > 50, "too few restarts exercised: {restarts}");
    let check = |name: &str, exits: &[(bool, bool)], q: &[Quat]| {
        for k in 0..a.len() {
            assert_eq!(
                exits[k],
                expect[k],
                "{name}: matrix {k} ({}) fallback",
                k % 9
            );
            assert_eq!(q[k], q_scalar[k], "{name}: matrix {k} ({}) rotation", k % 9);
        }
    };
    let run = |name: &str, f: &dyn Fn(Batch)| {
        let mut q = warm.clone();
        let mut exits = vec![(false, false); a.len()];
        f(Batch {
            a: &a,
            q: &mut q,
            exits: &mut exits,
        });
        check(name, &exits, &q);
    };
    run("portable", &|b| pulp::Scalar::new().vectorize(b));
    run("best", &|b| pulp::Arch::new().dispatch(b));
    #[cfg(target_arch = "x86_64")]
    if let Some(v3) = pulp::x86::V3::try_new() {
        run("avx2", &|b| Simd::vectorize(v3, b));
    }
}
