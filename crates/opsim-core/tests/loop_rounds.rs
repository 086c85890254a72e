//! The fused Jacobi rounds of the membership loop (`op::loops`: the moment terms right after each
//! particle's update, the prediction and the step's end in the first and last passes) against
//! the three passes per round, bit for bit, on 1, 2 and 3 threads; and against the scalar kernel
//! (the previous engine) to 1e-12 of the body size after 100 steps. Scenes: random irregular
//! bodies of both fast modes, degenerate ones (flat, collinear: rank-2 and rank-1 moment
//! matrices; an inverted start, det A_pq < 0), lattice bodies on the (unfused) box-sum path
//! beside an irregular one (one, and three whose box sums share one parallel loop), explicit
//! groups of one, two and three members; with contact off
//! (idle: the fused rounds) and with a ground plane (contact between the rounds: three passes).

mod common;
use common::*;
use opsim_core::collision::Plane;
use opsim_core::op::{Kernel, OpSolver};
use opsim_core::settings::Params;
use opsim_core::shape_match::Mode;
use opsim_core::state::{BodySpec, GroupSpec, State};
use opsim_core::{Quat, Vec3};
use rand::Rng;

/// Irregular body: `pos` in the given (random) order, implicit groups by radius 1.6 h (from one
/// to a few dozen members), random masses, orientations, stiffness and a few pins.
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

/// (name, bodies, mirrored start).
fn scenes(seed: u64) -> Vec<(&'static str, Vec<BodySpec>, bool)> {
    let h = 0.1;
    let mut linear = body(
        random_points(180, seed + 1, Vec3::repeat(1.0)),
        seed,
        Mode::Linear,
        h,
    );
    linear.beta = 0.4;
    let unoriented = |mut s: BodySpec| {
        s.oriented = false;
        s
    };
    let mut lat = lattice_body([5, 4, 3], h, Vec3::new(2.0, 0.0, 0.0), true, Mode::Rigid);
    lat.pinned[0] = true;
    let mut lat2 = lattice_body([7, 3, 5], h, Vec3::new(-2.0, 0.0, 0.0), true, Mode::Rigid);
    lat2.pinned[3] = true;
    let mut lat3 = lattice_body([4, 6, 2], h, Vec3::new(0.0, 2.0, 0.0), true, Mode::Linear);
    lat3.beta = 0.5;
    // Explicit groups: singletons, pairs (collinear), triples (flat) and a few larger ones,
    // overlapping.
    let mut explicit = body(
        random_points(60, seed + 8, Vec3::repeat(0.6)),
        seed,
        Mode::Rigid,
        h,
    );
    let mut groups: Vec<Vec<u32>> = (0..60).step_by(7).map(|i| vec![i]).collect();
    groups.extend((0..58).step_by(3).map(|i| vec![i, i + 1]));
    groups.extend((0..57).step_by(4).map(|i| vec![i, i + 2, i + 3]));
    groups.extend((0..60).step_by(10).map(|i| (i..i + 10).collect()));
    explicit.groups = GroupSpec::Explicit(groups);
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
                random_points(150, seed + 2, Vec3::new(1.0, 1.0, 0.0)),
                seed,
                Mode::Rigid,
                h,
            ))],
            false,
        ),
        (
            "collinear",
            vec![unoriented(body(
                random_points(40, seed + 3, Vec3::new(1.0, 0.0, 0.0)),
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
        ("explicit", vec![explicit], false),
        (
            // Several lattice bodies off the fused path: their box sums in one loop.
            "three lattices+irregular",
            vec![
                lat2.clone(),
                body(
                    random_points(90, seed + 9, Vec3::repeat(1.0)),
                    seed,
                    Mode::Rigid,
                    h,
                ),
                lat3,
                lat2,
            ],
            false,
        ),
    ]
}

/// Positions, orientations and velocities at the end of a run.
type Final = (Vec<Vec3>, Vec<Quat>, Vec<Vec3>);

struct Run {
    kernel: Kernel,
    fusion: bool,
    threads: usize,
    plane: bool,
    iterations: usize,
    steps: usize,
}

/// `run.steps` steps from a perturbed start (velocities, one moving pin; `invert`: every
/// position mirrored through its body's first particle), contact off: the final state and
/// whether the structure takes the fused membership rounds.
fn run(specs: &[BodySpec], invert: bool, seed: u64, run: Run) -> (Final, bool) {
    let mut st = State::default();
    for s in specs {
        st.add_body(s).unwrap();
    }
    if run.plane {
        st.planes.push(Plane {
            normal: Vec3::z(),
            offset: -0.2,
            friction: 0.5,
        });
    }
    let mut r = rng(seed + 100);
    let mut moving = true;
    for i in 0..st.len() {
        if !st.particles.pinned[i] {
            if invert {
                let o = st.particles.x[st.bodies[st.particles.body[i] as usize].start];
                st.particles.x[i] = o - (st.particles.x[i] - o);
            }
            st.particles.x[i] += rand_vec(&mut r, 0.01);
            st.particles.v[i] = rand_vec(&mut r, 0.5);
            st.particles.omega[i] = rand_vec(&mut r, 2.0);
        } else if moving {
            // One pin moving along its path (the prediction's and the step end's other branch).
            st.particles.pin_v[i] = Vec3::new(0.1, 0.0, -0.05);
            moving = false;
        }
    }
    let mut op = OpSolver::default();
    op.set_kernel(run.kernel);
    op.set_fusion(run.fusion);
    let mut params = Params::default();
    params.contact.enabled = false;
    params.iterations = run.iterations;
    params.damping = 0.7;
    let mut contact = opsim_core::contact::ContactSolver::default();
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(run.threads)
        .build()
        .unwrap();
    pool.install(|| {
        for k in 0..run.steps {
            op.step(&mut st, &params, &mut contact, k as f64 * params.dt);
        }
    });
    let p = &st.particles;
    assert!(p.x.iter().all(|x| x.iter().all(|v| v.is_finite())));
    ((p.x.clone(), p.q.clone(), p.v.clone()), op.loop_fused())
}

fn simd(fusion: bool, threads: usize, plane: bool, iterations: usize) -> Run {
    Run {
        kernel: Kernel::Simd,
        fusion,
        threads,
        plane,
        iterations,
        steps: 30,
    }
}

#[test]
fn fused_loop_rounds_give_the_bits_of_three_passes() {
    for seed in 0..2 {
        for (name, specs, invert) in scenes(seed) {
            for plane in [false, true] {
                // One round: the prediction, the round and the step's end in two passes.
                for iterations in [10, 1] {
                    let (three, fused) =
                        run(&specs, invert, seed, simd(false, 1, plane, iterations));
                    assert!(!fused, "{name}: fusion off");
                    for threads in [1, 2, 3] {
                        let (got, fused) =
                            run(&specs, invert, seed, simd(true, threads, plane, iterations));
                        assert!(fused, "{name}: the fused membership rounds apply");
                        assert!(
                            got == three,
                            "{name}, seed {seed}, plane {plane}, {iterations} rounds, \
                             {threads} threads"
                        );
                    }
                }
            }
        }
    }
}

/// The fused lane path against the scalar kernel (one group at a time through the scalar
/// rotation, three passes) to 1e-12 of the body size after 100 steps: the lanes differ from it
/// at rounding level only (`polar_simd`'s module docs), degenerate groups take the same
/// fallback.
#[test]
fn fused_loop_rounds_agree_with_the_scalar_kernel() {
    for seed in 0..2 {
        for (name, specs, invert) in scenes(seed) {
            let long = |kernel, threads| Run {
                kernel,
                fusion: true,
                threads,
                plane: false,
                iterations: 10,
                steps: 100,
            };
            let ((x, _, _), fused) = run(&specs, invert, seed, long(Kernel::Simd, 2));
            assert!(fused);
            let ((xs, _, _), fused) = run(&specs, invert, seed, long(Kernel::Scalar, 1));
            assert!(!fused, "the scalar kernel takes the three passes");
            let dx = x
                .iter()
                .zip(&xs)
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

/// The bodies moved (equal bits of two paths that left them at rest would prove little).
#[test]
fn the_scenes_deform() {
    for (name, specs, invert) in scenes(0) {
        let ((x, _, _), _) = run(&specs, invert, 0, simd(true, 1, false, 10));
        let rest: Vec<Vec3> = specs.iter().flat_map(|s| s.positions.clone()).collect();
        let moved = x
            .iter()
            .zip(&rest)
            .map(|(a, b)| (a - b).norm())
            .fold(0.0, f64::max);
        assert!(moved > 0.05, "{name}: moved {moved}");
    }
}

/// The fused box-sum path, general (quadratic) groups and the scalar kernel do not take the
/// fused membership rounds.
#[test]
fn which_structures_take_the_fused_membership_rounds() {
    let h = 0.1;
    let prepared = |specs: &[&BodySpec], kernel: Kernel| {
        let mut st = State::default();
        for s in specs {
            st.add_body(s).unwrap();
        }
        let mut op = OpSolver::default();
        op.set_kernel(kernel);
        op.prepare(&st);
        (op.fused(), op.loop_fused())
    };
    let lat = lattice_body([6, 5, 4], h, Vec3::zeros(), true, Mode::Rigid);
    let irr = body(random_points(50, 3, Vec3::repeat(1.0)), 3, Mode::Rigid, h);
    let mut quad = body(
        random_points(50, 4, Vec3::repeat(1.0)),
        4,
        Mode::Quadratic,
        h,
    );
    quad.beta = 0.3;
    assert_eq!(prepared(&[&lat], Kernel::Simd), (true, false));
    assert_eq!(prepared(&[&irr], Kernel::Simd), (false, true));
    assert_eq!(prepared(&[&irr], Kernel::Portable), (false, true));
    assert_eq!(prepared(&[&lat, &irr], Kernel::Simd), (false, true));
    assert_eq!(prepared(&[&irr], Kernel::Scalar), (false, false));
    assert_eq!(prepared(&[&irr, &quad], Kernel::Simd), (false, false));
    // Every lattice body keeps its box sums beside the irregular one.
    let mut st = State::default();
    for s in [&lat, &irr, &lat, &lat] {
        st.add_body(s).unwrap();
    }
    let mut op = OpSolver::default();
    op.prepare(&st);
    assert_eq!((op.loop_fused(), op.lattice_body_count()), (true, 3));
}
