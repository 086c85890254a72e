//! The fused Jacobi rounds of the box-sum path (`op::fused`: per-group phase and goal sums slab
//! by slab, particle update and the next round's moment sums slab by slab) against the four
//! passes per round, bit for bit, on 1, 2 and 3 threads: full lattices (odd slab sizes, two
//! bodies, rigid and linear groups), a ball cut from a lattice (a partial lattice in lattice
//! order), three bodies of different slab sizes, with contact idle (the rounds back to back),
//! with self-contact on and with a ground plane (contact between the rounds).

mod common;
use common::*;
use opsim_core::collision::Plane;
use opsim_core::op::{Kernel, OpSolver};
use opsim_core::settings::Params;
use opsim_core::shape_match::Mode;
use opsim_core::state::{BodySpec, GroupSpec, State};
use opsim_core::{Quat, Vec3};

/// A ball of lattice sites (radius `r` sites) around the centre of an n³ lattice at `origin`.
fn ball(n: usize, r: f64, h: f64, origin: Vec3) -> BodySpec {
    let mut s = lattice_body([1, 1, 1], h, origin, true, Mode::Rigid);
    let c = origin + Vec3::repeat(0.5 * n as f64 * h);
    let pos: Vec<Vec3> = lattice([n, n, n], h, origin)
        .into_iter()
        .filter(|p| (p - c).norm() < r * h)
        .collect();
    let np = pos.len();
    s.groups = GroupSpec::Implicit(opsim_core::neighbors::radius_edges(&pos, 1.75 * h).unwrap());
    s.masses = (0..np).map(|i| 0.1 + 0.01 * (i % 7) as f64).collect();
    s.pinned = (0..np).map(|i| i % 97 == 0).collect();
    s.radii = vec![Vec3::new(0.5, 0.4, 0.3) * h; np];
    s.alpha = (0..np).map(|i| 0.6 + 0.05 * (i % 5) as f64).collect();
    s.positions = pos;
    s
}

fn scenes() -> Vec<(&'static str, Vec<BodySpec>)> {
    let h = 0.1;
    // 13 slabs of 7 × 5 sites (35: batches of 8 lanes straddle the slabs), one face pinned.
    let mut full = lattice_body([13, 7, 5], h, Vec3::zeros(), true, Mode::Rigid);
    for (i, p) in full.positions.iter().enumerate() {
        full.pinned[i] = p.x < 0.5 * h;
    }
    let mut linear = lattice_body([5, 9, 6], h, Vec3::new(3.0, 0.0, 0.0), true, Mode::Linear);
    linear.beta = 0.4;
    linear.pinned[0] = true;
    let ball11 = ball(11, 5.2, h, Vec3::new(0.0, 3.0, 0.0));
    vec![
        ("full lattice", vec![full.clone()]),
        ("two lattices", vec![full.clone(), linear.clone()]),
        ("ball", vec![ball11.clone()]),
        ("three bodies", vec![linear, ball11, full]),
    ]
}

/// Positions, orientations and velocities at the end of a run.
type Final = (Vec<Vec3>, Vec<Quat>, Vec<Vec3>);

/// 40 steps (velocities perturbed first) with fusion on or off, on `threads` threads:
/// positions, orientations, velocities and whether the solver took the fused rounds.
fn run(
    specs: &[BodySpec],
    contact_on: bool,
    plane: bool,
    fusion: bool,
    threads: usize,
    iterations: usize,
) -> (Final, bool) {
    run_on(
        Kernel::Simd,
        specs,
        contact_on,
        plane,
        fusion,
        threads,
        iterations,
    )
}

/// [`run`] on `kernel`.
fn run_on(
    kernel: Kernel,
    specs: &[BodySpec],
    contact_on: bool,
    plane: bool,
    fusion: bool,
    threads: usize,
    iterations: usize,
) -> (Final, bool) {
    let mut st = State::default();
    for s in specs {
        st.add_body(s).unwrap();
    }
    if plane {
        st.planes.push(Plane {
            normal: Vec3::z(),
            offset: 0.02,
            friction: 0.5,
        });
    }
    let mut r = rng(5);
    let mut moving = true;
    for i in 0..st.len() {
        if !st.particles.pinned[i] {
            st.particles.v[i] = rand_vec(&mut r, 0.5);
            st.particles.omega[i] = rand_vec(&mut r, 2.0);
        } else if moving {
            // One pin moving along its path (the prediction's other branch).
            st.particles.pin_v[i] = Vec3::new(0.1, 0.0, -0.05);
            moving = false;
        }
    }
    let mut op = OpSolver::default();
    op.set_kernel(kernel);
    op.set_fusion(fusion);
    let mut params = Params::default();
    params.contact.enabled = contact_on;
    params.iterations = iterations;
    params.damping = 0.7;
    let mut contact = opsim_core::contact::ContactSolver::default();
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap();
    pool.install(|| {
        for k in 0..40 {
            op.step(&mut st, &params, &mut contact, k as f64 * params.dt);
        }
    });
    let p = &st.particles;
    assert!(p.x.iter().all(|x| x.iter().all(|v| v.is_finite())));
    ((p.x.clone(), p.q.clone(), p.v.clone()), op.fused())
}

#[test]
fn fused_rounds_give_the_bits_of_four_passes() {
    for (name, specs) in scenes() {
        for (contact_on, plane) in [(false, false), (true, false), (false, true)] {
            // One round: the prediction, the round and the step's end in two passes.
            for iterations in [10, 1] {
                let (four, fused) = run(&specs, contact_on, plane, false, 1, iterations);
                assert!(!fused, "{name}: fusion off");
                for threads in [1, 2, 3] {
                    let (got, fused) = run(&specs, contact_on, plane, true, threads, iterations);
                    assert!(fused, "{name}: the fused path applies");
                    assert!(
                        got == four,
                        "{name}, contact {contact_on}, plane {plane}, {iterations} rounds, \
                         {threads} threads"
                    );
                }
            }
        }
    }
}

/// The fused lane path against the scalar kernel (the previous engine: one group at a time
/// through the scalar rotation, no fusion) to 1e-12 of the body size: the lanes differ from it
/// at rounding level only (`polar_simd`'s module docs).
#[test]
fn fused_rounds_agree_with_the_scalar_kernel() {
    for (name, specs) in scenes() {
        let ((x, _, _), fused) = run(&specs, false, false, true, 2, 10);
        assert!(fused);
        let ((xs, _, _), fused) = run_on(Kernel::Scalar, &specs, false, false, true, 1, 10);
        assert!(!fused, "the scalar kernel takes the four passes");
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
        assert!(dx <= 1e-12 * size, "{name}: |Δx| {dx:e}");
    }
}

/// The body moved: a test of equal bits between two paths that left it at rest would prove
/// little.
#[test]
fn the_scenes_deform() {
    for (name, specs) in scenes() {
        let ((x, _, _), _) = run(&specs, false, false, true, 1, 10);
        let rest: Vec<Vec3> = specs.iter().flat_map(|s| s.positions.clone()).collect();
        let moved = x
            .iter()
            .zip(&rest)
            .map(|(a, b)| (a - b).norm())
            .fold(0.0, f64::max);
        assert!(moved > 0.05, "{name}: moved {moved}");
    }
}

/// Bodies off the box-sum path, the scalar kernel and lattices out of lattice order take the
/// four passes.
#[test]
fn fusion_needs_lattice_bodies_in_order() {
    let h = 0.1;
    let full = lattice_body([6, 5, 4], h, Vec3::zeros(), true, Mode::Rigid);
    let mut shuffled = full.clone();
    let n = shuffled.positions.len();
    // Reversed particle order: still a lattice (the box-sum path), slabs not consecutive.
    shuffled.positions.reverse();
    shuffled.groups = GroupSpec::Implicit(
        opsim_core::neighbors::radius_edges(&shuffled.positions, 1.75 * h).unwrap(),
    );
    let mut jitter = full.clone();
    for (i, p) in jitter.positions.iter_mut().enumerate() {
        p.x += 0.01 * h * ((i * 7919) % 13) as f64 / 13.0;
    }
    jitter.groups = GroupSpec::Implicit(
        opsim_core::neighbors::radius_edges(&jitter.positions, 1.75 * h).unwrap(),
    );
    assert_eq!(n, 120);
    let prepared = |specs: &[&BodySpec], kernel: Kernel| {
        let mut st = State::default();
        for s in specs {
            st.add_body(s).unwrap();
        }
        let mut op = OpSolver::default();
        op.set_kernel(kernel);
        op.prepare(&st);
        (op.fused(), op.lattice_body_count())
    };
    assert_eq!(prepared(&[&full], Kernel::Simd), (true, 1));
    assert_eq!(prepared(&[&full], Kernel::Scalar), (false, 1));
    assert_eq!(prepared(&[&shuffled], Kernel::Simd), (false, 1));
    assert_eq!(prepared(&[&full, &jitter], Kernel::Simd), (false, 1));
}
