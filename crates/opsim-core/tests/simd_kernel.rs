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
    for _ in 0..steps {
        op.step(&mut st, &params);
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
