//! The membership loops with several rows (groups, particles) summed together against one row at
//! a time (the previous path) and the scalar kernel, on random irregular bodies, degenerate ones
//! (flat, collinear, inverted) and mixed scenes (lattice bodies on the box-sum path, general
//! quadratic groups), on one and two threads; and the lane kernels (whose per-group phase sums
//! the member loops itself) at 8, 4 and 1 lanes per batch against each other, bit for bit.

mod common;
use common::*;
use opsim_core::op::{Kernel, OpSolver, ROWS};
use opsim_core::settings::Params;
use opsim_core::shape_match::Mode;
use opsim_core::state::{BodySpec, GroupSpec, State};
use opsim_core::{Quat, Vec3};
use rand::Rng;

/// Irregular body: `pos` in the given (random) order, implicit groups by radius 1.6 h, random
/// masses, orientations and a few pinned particles.
fn body(pos: Vec<Vec3>, seed: u64, mode: Mode, h: f64) -> BodySpec {
    let mut r = rng(seed);
    let n = pos.len();
    let mut spec = lattice_body([1, 1, 1], h, Vec3::zeros(), true, mode);
    let edges = opsim_core::neighbors::radius_edges(&pos, 1.6 * h).unwrap();
    spec.groups = GroupSpec::Implicit(edges);
    spec.masses = (0..n).map(|_| r.gen_range(0.5..1.5)).collect();
    spec.pinned = (0..n).map(|_| r.gen_bool(0.05)).collect();
    spec.radii = vec![Vec3::new(0.03, 0.02, 0.04); n];
    spec.orientations = Some((0..n).map(|_| rand_quat(&mut r)).collect());
    spec.alpha = (0..n).map(|_| r.gen_range(0.5..1.0)).collect();
    spec.positions = pos;
    spec
}

fn random_points(n: usize, seed: u64, scale: Vec3) -> Vec<Vec3> {
    let mut r = rng(seed);
    (0..n)
        .map(|_| rand_vec(&mut r, 0.35).component_mul(&scale))
        .collect()
}

/// Scenes: random bodies of both fast modes; a flat and a collinear body (rank-2 and rank-1
/// moment matrices); an inverted start (rest shape mirrored: det A_pq < 0); a lattice body on
/// the box-sum path beside an irregular one; and a quadratic (general) body with a fast one.
fn scenes(seed: u64) -> Vec<(&'static str, Vec<BodySpec>, bool)> {
    let h = 0.1;
    let flat = Vec3::new(1.0, 1.0, 0.0);
    let line = Vec3::new(1.0, 0.0, 0.0);
    let mut linear = body(
        random_points(180, seed + 1, Vec3::repeat(1.0)),
        seed,
        Mode::Linear,
        h,
    );
    linear.beta = 0.4;
    let mut quad = body(
        random_points(90, seed + 5, Vec3::repeat(1.0)),
        seed,
        Mode::Quadratic,
        h,
    );
    quad.beta = 0.3;
    // Without orientation the ellipsoid terms cannot fill the missing rank.
    let unoriented = |mut s: BodySpec| {
        s.oriented = false;
        s
    };
    let mut lat = lattice_body([5, 4, 3], h, Vec3::new(2.0, 0.0, 0.0), true, Mode::Rigid);
    lat.pinned[0] = true;
    vec![
        (
            "random",
            vec![
                body(
                    random_points(301, seed, Vec3::repeat(1.0)),
                    seed,
                    Mode::Rigid,
                    h,
                ),
                linear,
            ],
            false,
        ),
        (
            "flat",
            vec![unoriented(body(
                random_points(150, seed + 2, flat),
                seed,
                Mode::Rigid,
                h,
            ))],
            false,
        ),
        (
            "collinear",
            vec![unoriented(body(
                random_points(40, seed + 3, line),
                seed,
                Mode::Linear,
                h,
            ))],
            false,
        ),
        (
            "inverted",
            vec![body(
                random_points(200, seed + 4, Vec3::repeat(1.0)),
                seed,
                Mode::Rigid,
                h,
            )],
            true,
        ),
        (
            "lattice+irregular",
            vec![
                lat,
                body(
                    random_points(133, seed + 6, Vec3::repeat(1.0)),
                    seed,
                    Mode::Rigid,
                    h,
                ),
            ],
            false,
        ),
        (
            "quadratic+fast",
            vec![
                quad,
                body(
                    random_points(77, seed + 7, Vec3::repeat(1.0)),
                    seed,
                    Mode::Rigid,
                    h,
                ),
            ],
            false,
        ),
    ]
}

/// `steps` steps (each particle perturbed first; `invert`: every position mirrored through its
/// body's first particle) with `kernel`, `rows` and `threads`: positions and orientations.
fn run(
    specs: &[BodySpec],
    invert: bool,
    kernel: Kernel,
    rows: usize,
    threads: usize,
    seed: u64,
) -> (Vec<Vec3>, Vec<Quat>) {
    let mut st = State::default();
    for s in specs {
        st.add_body(s).unwrap();
    }
    let mut r = rng(seed + 100);
    for i in 0..st.len() {
        if !st.particles.pinned[i] {
            if invert {
                let o = st.particles.x[st.bodies[st.particles.body[i] as usize].start];
                st.particles.x[i] = o - (st.particles.x[i] - o);
            }
            st.particles.x[i] += rand_vec(&mut r, 0.01);
            st.particles.v[i] = rand_vec(&mut r, 0.5);
            st.particles.omega[i] = rand_vec(&mut r, 2.0);
        }
    }
    let mut op = OpSolver::default();
    op.set_kernel(kernel);
    op.set_rows(rows).unwrap();
    let params = Params::default();
    let mut contact = opsim_core::contact::ContactSolver::default();
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap();
    pool.install(|| {
        for k in 0..100 {
            op.step(&mut st, &params, &mut contact, k as f64 * params.dt);
        }
    });
    assert!(st
        .particles
        .x
        .iter()
        .all(|x| x.iter().all(|v| v.is_finite())));
    (st.particles.x.clone(), st.particles.q.clone())
}

#[test]
fn several_rows_give_the_bits_of_one_row_at_a_time() {
    const { assert!(ROWS > 1) };
    for seed in 0..2 {
        for (name, specs, invert) in scenes(seed) {
            let one = run(&specs, invert, Kernel::Simd, 1, 1, seed);
            for kernel in [Kernel::Simd, Kernel::Portable] {
                for threads in [1, 2] {
                    let many = run(&specs, invert, kernel, ROWS, threads, seed);
                    let same = if kernel == Kernel::Simd {
                        many == one
                    } else {
                        many == run(&specs, invert, kernel, 1, 1, seed)
                    };
                    assert!(same, "{name}, seed {seed}, {kernel:?}, {threads} threads");
                }
            }
            // And the scalar kernel (the previous engine, one row at a time) to 1e-12 of the
            // body size after 100 steps.
            let scalar = run(&specs, invert, Kernel::Scalar, 1, 1, seed);
            let dx = one
                .0
                .iter()
                .zip(&scalar.0)
                .map(|(a, b)| (a - b).norm())
                .fold(0.0, f64::max);
            let size = specs
                .iter()
                .flat_map(|s| s.positions.iter())
                .map(|p| p.amax())
                .fold(0.0, f64::max);
            assert!(dx <= 1e-12 * size, "{name}, seed {seed}: |Δx| {dx:e}");
        }
    }
}

/// The lane kernels sum each batch's member loops inside the per-group phase and load the
/// groups' rest constants from flat arrays at the batch's first group: 8 (AVX-512), 4 (AVX2)
/// and 1 (portable) lanes per batch load them at different offsets and split the member loops
/// differently (batches across two bodies, lanes of general groups, a partial last batch), and
/// must give the same bits on every scene.
#[test]
fn every_lane_width_gives_the_same_bits() {
    for seed in 0..2 {
        for (name, specs, invert) in scenes(seed) {
            let one_lane = run(&specs, invert, Kernel::Portable, ROWS, 1, seed);
            for kernel in [Kernel::Avx2, Kernel::Simd] {
                let wide = run(&specs, invert, kernel, ROWS, 1, seed);
                assert!(
                    wide == one_lane,
                    "{name}, seed {seed}, {kernel:?} ({} lanes)",
                    kernel.lanes()
                );
            }
        }
    }
}

#[test]
fn rows_must_be_one_or_the_row_count() {
    let mut op = OpSolver::default();
    op.set_kernel(Kernel::Simd);
    for bad in [0, 2, ROWS + 1, usize::MAX] {
        let err = op.set_rows(bad).unwrap_err().to_string();
        assert!(err.contains("rows"), "{err}");
        assert_eq!(op.rows(), ROWS, "state unchanged");
    }
    op.set_rows(1).unwrap();
    assert_eq!(op.rows(), 1);
    op.set_kernel(Kernel::Scalar);
    op.set_rows(ROWS).unwrap();
    assert_eq!(
        op.rows(),
        1,
        "the scalar kernel is the previous engine: one row"
    );
}

/// Work items follow the thread count (one item per loop on one thread, about eight contiguous
/// pieces per thread otherwise, lattice slabs in runs): on 1, 2 and 3 threads — items of
/// different lengths and boundaries, a last partial one — a full lattice (31 slabs, two per
/// item on 2 and 3 threads), a partial
/// one (a ball cut from a lattice, box sums over its bounding lattice) and an irregular linear
/// body of 1,100 particles, each large enough for several items per loop, must give the same
/// bits, on the lane kernel and on the scalar one.
#[test]
fn work_items_do_not_change_the_bits() {
    let h = 0.1;
    let mut full = lattice_body([31, 6, 5], h, Vec3::zeros(), true, Mode::Rigid);
    for (i, p) in full.positions.iter().enumerate() {
        full.pinned[i] = p.x < 0.5 * h;
    }
    let mut ball = lattice_body([1, 1, 1], h, Vec3::new(4.0, 0.0, 0.0), true, Mode::Rigid);
    let c = Vec3::new(4.0, 0.0, 0.0) + Vec3::repeat(5.0 * h);
    let pos: Vec<Vec3> = lattice([11, 11, 11], h, Vec3::new(4.0, 0.0, 0.0))
        .into_iter()
        .filter(|p| (p - c).norm() < 5.2 * h)
        .collect();
    let n = pos.len();
    ball.groups = GroupSpec::Implicit(opsim_core::neighbors::radius_edges(&pos, 1.75 * h).unwrap());
    ball.masses = vec![1.0; n];
    ball.pinned = (0..n).map(|i| i % 97 == 0).collect();
    ball.radii = vec![Vec3::repeat(0.5 * h); n];
    ball.alpha = vec![1.0; n];
    ball.positions = pos;
    let mut irregular = body(
        random_points(1100, 9, Vec3::new(3.0, 2.0, 2.0)),
        9,
        Mode::Linear,
        h,
    );
    irregular.beta = 0.3;
    let specs = [full, ball, irregular];
    for kernel in [Kernel::Simd, Kernel::Scalar] {
        let one = run(&specs, false, kernel, ROWS, 1, 3);
        for threads in [2, 3] {
            let many = run(&specs, false, kernel, ROWS, threads, 3);
            assert!(many == one, "{kernel:?}, {threads} threads");
        }
    }
    // Both lattice bodies are on the box-sum path (else the test would not cover it).
    let mut st = State::default();
    for s in &specs {
        st.add_body(s).unwrap();
    }
    let mut op = OpSolver::default();
    op.set_kernel(Kernel::Simd);
    op.prepare(&st);
    assert_eq!(op.lattice_body_count(), 2);
}
