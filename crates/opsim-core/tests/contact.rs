//! Contact (issue 13): particles against each other, within a body, and against colliders.

mod common;

use common::{lattice_body, world};
use opsim_core::contact::colliders::{ColliderDesc, ColliderShape, Keyframe, Motion};
use opsim_core::settings::{Integrator, Params};
use opsim_core::shape_match::Mode;
use opsim_core::state::{BodySpec, GroupSpec};
use opsim_core::world::World;
use opsim_core::{Quat, Real, Vec3};

const G: Vec3 = Vec3::new(0.0, 0.0, -9.81);

/// Smallest ratio |x_i − x_j| / (r_i + r_j) over pairs of particles of different bodies.
fn min_gap_ratio(w: &World) -> Real {
    let p = w.particles();
    let mut best = Real::INFINITY;
    for i in 0..w.len() {
        for j in i + 1..w.len() {
            if p.body[i] != p.body[j] {
                let r = p.radii[i].x + p.radii[j].x;
                best = best.min((p.x[i] - p.x[j]).norm() / r);
            }
        }
    }
    best
}

fn body_mean_z(w: &World, b: usize) -> Real {
    let r = w.bodies()[b];
    r.particles().map(|i| w.particles().x[i].z).sum::<Real>() / r.count as Real
}

/// A soft box dropped from 30 cm onto another resting on the ground, its lattice shifted by
/// `off` (m) in x and off/2 in y.
fn two_boxes(integrator: Integrator, iterations: usize, off: Real) -> World {
    let mut w = world(1.0 / 60.0, iterations, G);
    w.update_params(|p| p.integrator = integrator).unwrap();
    w.add_plane(Vec3::z(), 0.0, 0.5).unwrap();
    let h = 0.05;
    w.add_body(&lattice_body(
        [4, 4, 4],
        h,
        Vec3::zeros(),
        false,
        Mode::Linear,
    ))
    .unwrap();
    w.add_body(&lattice_body(
        [4, 4, 4],
        h,
        Vec3::new(off, off / 2.0, 0.5),
        false,
        Mode::Linear,
    ))
    .unwrap();
    w
}

/// Closest approach (ratio to the radii sum) between the bodies from the first contact on and
/// over the last second, and the upper box's final mean height.
fn drop_run(w: &mut World, steps: usize) -> (Real, Real, Real) {
    let (mut worst, mut end) = (Real::INFINITY, Real::INFINITY);
    let mut touched = false;
    for s in 0..steps {
        w.step(1).unwrap();
        touched |= w.contact_stats().active_pairs > 0;
        if touched {
            let g = min_gap_ratio(w);
            worst = worst.min(g);
            if s + 60 >= steps {
                end = end.min(g);
            }
        }
    }
    assert!(touched, "the bodies never touched");
    (worst, end, body_mean_z(w, 1))
}

#[test]
fn bodies_dropped_on_each_other_do_not_interpenetrate() {
    // Position-based, 10 iterations. A resting box is 0.2 m tall: on top of the other its mean
    // height is near 0.28, on the ground 0.1.
    for off in [0.0, 0.005] {
        let mut w = two_boxes(Integrator::PositionBased, 10, off);
        let (worst, _, top) = drop_run(&mut w, 240);
        assert!(
            worst >= 0.9,
            "offset {off}: closest pair at {worst:.3} of the radii sum"
        );
        assert!(
            top > 0.25,
            "offset {off}: the upper box left the lower (mean z {top})"
        );
    }
    // Lattices shifted by 0.4 spacing: with one pass per round the impact reaches 0.84 of the
    // radii sum, with four it stays above 0.98; at 10 iterations the upper box then slides off
    // (the shape-matching rounds let it tip), at 30 it stays.
    for (it, stays) in [(10, false), (30, true)] {
        let mut w = two_boxes(Integrator::PositionBased, it, 0.02);
        w.update_params(|p| p.contact.passes = 4).unwrap();
        let (worst, _, top) = drop_run(&mut w, 240);
        assert!(worst >= 0.9, "{it} iterations: closest pair at {worst:.3}");
        assert_eq!(top > 0.25, stays, "{it} iterations: mean z {top}");
    }
    // Without contact the same scene interpenetrates.
    let mut w = two_boxes(Integrator::PositionBased, 10, 0.0);
    w.update_params(|p| p.contact.enabled = false).unwrap();
    w.step(120).unwrap();
    assert!(min_gap_ratio(&w) < 0.5, "contact off should overlap");
    assert_eq!(w.contact_stats().active_pairs, 0);
}

#[test]
fn physical_integrator_rests_a_body_on_another() {
    // A soft box on a pinned slab: the contact projection after every local–global iteration
    // holds it (its own sag is 5 mm); without contact it falls through.
    let run = |on: bool| {
        let mut w = world(1.0 / 60.0, 10, G);
        w.update_params(|p| {
            p.integrator = Integrator::Physical;
            p.contact.enabled = on;
        })
        .unwrap();
        let h = 0.05;
        let mut base = lattice_body(
            [6, 6, 1],
            h,
            Vec3::new(-0.05, -0.05, -h),
            false,
            Mode::Rigid,
        );
        base.pinned = vec![true; 36];
        w.add_body(&base).unwrap();
        w.add_body(&lattice_body(
            [4, 4, 4],
            h,
            Vec3::zeros(),
            false,
            Mode::Linear,
        ))
        .unwrap();
        let mut worst = Real::INFINITY;
        for s in 0..240 {
            w.step(1).unwrap();
            if s >= 30 {
                worst = worst.min(min_gap_ratio(&w));
            }
        }
        (worst, body_mean_z(&w, 1))
    };
    let (worst, z) = run(true);
    assert!(
        worst >= 0.9 && (z - 0.1).abs() < 0.01,
        "physical: gap {worst:.3}, mean z {z}"
    );
    let (_, z) = run(false);
    assert!(
        z < 0.0,
        "without contact the box should fall through (mean z {z})"
    );
}

/// Two boxes flying at each other without gravity; returns the world after `steps`.
fn collision(mu: Real, steps: usize, on: bool) -> (World, Vec3, Real) {
    let mut w = world(1.0 / 60.0, 10, Vec3::zeros());
    w.update_params(|p| {
        p.contact.friction_static = mu;
        p.contact.friction_kinetic = mu;
        p.contact.enabled = on;
    })
    .unwrap();
    let h = 0.05;
    w.add_body(&lattice_body(
        [4, 4, 4],
        h,
        Vec3::zeros(),
        false,
        Mode::Linear,
    ))
    .unwrap();
    // The second is heavier (other masses exercise the shares) and hits off-centre.
    let mut b = lattice_body([3, 3, 3], h, Vec3::new(0.06, 0.03, 0.3), true, Mode::Linear);
    b.masses.iter_mut().for_each(|m| *m *= 2.5);
    w.add_body(&b).unwrap();
    let n = w.len();
    let v: Vec<Vec3> = (0..n)
        .map(|i| {
            if i < 64 {
                Vec3::new(0.1, 0.0, 0.5)
            } else {
                Vec3::new(-0.2, 0.1, -1.5)
            }
        })
        .collect();
    w.set_velocities(v).unwrap();
    let p0 = w.linear_momentum();
    let scale = (0..n)
        .map(|i| w.particles().weight[i] * w.particles().v[i].norm())
        .sum::<Real>();
    let mut touched = false;
    for _ in 0..steps {
        w.step(1).unwrap();
        touched |= w.contact_stats().active_pairs > 0;
    }
    assert!(touched || !on, "no contact happened");
    (w, p0, scale)
}

#[test]
fn body_contact_conserves_linear_momentum_to_rounding() {
    // Rounding of the shape-matching rounds alone (the boxes fly through each other): about
    // 1.2e-12 of Σ m|v| over 90 steps.
    let (w, p0, scale) = collision(0.0, 90, false);
    let base = (w.linear_momentum() - p0).norm();
    assert!(base < 1e-11 * scale, "no-contact drift {base:e}");
    for mu in [0.0, 0.5] {
        let (w, p0, scale) = collision(mu, 90, true);
        let dp = (w.linear_momentum() - p0).norm();
        assert!(
            dp <= (4.0 * base).max(1e-12 * scale),
            "mu {mu}: momentum changed by {dp:e}, rounding alone {base:e} (scale {scale})"
        );
        // The collision did something: the first box now moves down.
        let v0 = (0..64).map(|i| w.particles().v[i].z).sum::<Real>() / 64.0;
        assert!(
            v0 < 0.0,
            "mu {mu}: the struck box kept its upward velocity ({v0})"
        );
    }
}

#[test]
fn contact_results_are_bit_identical_for_1_and_2_threads() {
    let run = |threads: usize| {
        let mut w = two_boxes(Integrator::PositionBased, 10, 0.02);
        w.update_params(|p| p.contact.restitution = 0.3).unwrap();
        w.add_collider(ColliderDesc::fixed(
            ColliderShape::Sphere { radius: 0.05 },
            Vec3::new(0.3, 0.1, 0.04),
            Quat::identity(),
            0.3,
        ))
        .unwrap();
        let mut b = lattice_body(
            [3, 3, 3],
            0.04,
            Vec3::new(0.25, 0.0, 0.2),
            true,
            Mode::Rigid,
        );
        b.alpha = vec![0.5; 27];
        w.add_body(&b).unwrap();
        w.set_threads(threads).unwrap();
        let (mut pairs, mut touches) = (0, 0);
        for _ in 0..150 {
            w.step(1).unwrap();
            pairs += w.contact_stats().active_pairs;
            touches += w.contact_stats().collider_contacts;
        }
        assert!(
            pairs > 0 && touches > 0,
            "the scene must exercise pairs and the collider"
        );
        let mut ph = w.clone();
        ph.update_params(|p| p.integrator = Integrator::Physical)
            .unwrap();
        ph.step(30).unwrap();
        (
            w.particles().x.clone(),
            w.particles().v.clone(),
            ph.particles().x.clone(),
        )
    };
    let a = run(1);
    let b = run(2);
    assert!(
        a.0 == b.0 && a.1 == b.1 && a.2 == b.2,
        "results depend on the thread count"
    );
}

#[test]
fn self_contact_separates_parts_of_one_body_that_share_no_group() {
    // One body, two clusters in explicit groups of their own: the upper falls on the lower.
    let h = 0.05;
    let mut pos = common::lattice([3, 3, 2], h, Vec3::zeros());
    let upper = common::lattice([3, 3, 2], h, Vec3::new(0.01, 0.0, 0.3));
    pos.extend(upper);
    let n = pos.len();
    let spec = BodySpec {
        masses: vec![0.1; n],
        pinned: (0..n).map(|i| i < 18).collect(),
        orientations: None,
        radii: vec![Vec3::repeat(0.5 * h); n],
        oriented: false,
        groups: GroupSpec::Explicit(vec![(0..18).collect(), (18..36).collect()]),
        mode: Mode::Rigid,
        beta: 0.0,
        alpha: vec![1.0; n],
        plasticity: None,
        stiffness: None,
        positions: pos,
    };
    let run = |on: bool| {
        let mut w = world(1.0 / 60.0, 10, G);
        w.add_body(&spec).unwrap();
        w.set_body_contact(0, on).unwrap();
        w.step(90).unwrap();
        let x = &w.particles().x;
        let lowest_upper = (18..36).map(|i| x[i].z).fold(Real::INFINITY, Real::min);
        let highest_lower = (0..18).map(|i| x[i].z).fold(Real::NEG_INFINITY, Real::max);
        lowest_upper - highest_lower
    };
    let sep = run(true);
    assert!(sep > 0.9 * h, "self-contact: the clusters are {sep} apart");
    assert!(
        run(false) < 0.0,
        "with the body's contact off the upper cluster falls through"
    );
}

#[test]
fn pairs_sharing_a_group_or_touching_at_rest_are_skipped() {
    // A bent-over bar: its particles touch their neighbours at rest; nothing must push them.
    let run = |on: bool| {
        let mut w = world(1.0 / 60.0, 10, G);
        w.add_plane(Vec3::z(), 0.0, 0.5).unwrap();
        let h = 0.05;
        w.add_body(&lattice_body(
            [6, 2, 2],
            h,
            Vec3::zeros(),
            false,
            Mode::Linear,
        ))
        .unwrap();
        w.update_params(|p| p.contact.enabled = on).unwrap();
        w.step(60).unwrap();
        assert_eq!(w.contact_stats().active_pairs, 0);
        w.particles().x.clone()
    };
    assert_eq!(
        run(true),
        run(false),
        "contact changed a body resting on the ground"
    );
}

#[test]
fn ellipsoid_pairs_stop_at_the_sum_of_their_support_distances() {
    // Two single-particle oriented bodies, long along x (radii 0.1, 0.02, 0.02).
    for (dir, want) in [(Vec3::x(), 0.2), (Vec3::y(), 0.04)] {
        let mut w = world(1.0 / 120.0, 10, Vec3::zeros());
        w.update_params(|p| {
            p.contact.friction_static = 0.0;
            p.contact.friction_kinetic = 0.0;
        })
        .unwrap();
        for s in [-1.0, 1.0] {
            w.add_body(&BodySpec {
                masses: vec![1.0],
                pinned: vec![false],
                orientations: None,
                radii: vec![Vec3::new(0.1, 0.02, 0.02)],
                oriented: true,
                groups: GroupSpec::Explicit(vec![vec![0]]),
                mode: Mode::Rigid,
                beta: 0.0,
                alpha: vec![1.0],
                plasticity: None,
                stiffness: None,
                positions: vec![dir * (s * 0.3)],
            })
            .unwrap();
        }
        w.set_velocities(vec![dir * 0.3, -dir * 0.3]).unwrap();
        let mut closest = Real::INFINITY;
        for _ in 0..240 {
            w.step(1).unwrap();
            closest = closest.min((w.particles().x[0] - w.particles().x[1]).norm());
        }
        assert!(
            (closest - want).abs() < 0.01 * want,
            "along {dir:?}: closest centres {closest}, support distances give {want}"
        );
    }
}

#[test]
fn bad_contact_input_is_refused_and_changes_nothing() {
    let mut w = world(1.0 / 60.0, 10, G);
    w.add_body(&lattice_body(
        [2, 2, 2],
        0.05,
        Vec3::zeros(),
        false,
        Mode::Rigid,
    ))
    .unwrap();
    for (f, name) in [
        (
            Box::new(|p: &mut Params| p.contact.friction_static = -1.0) as Box<dyn Fn(&mut Params)>,
            "contact_friction_static",
        ),
        (
            Box::new(|p: &mut Params| p.contact.friction_kinetic = 0.9),
            "contact_friction_kinetic",
        ),
        (
            Box::new(|p: &mut Params| p.contact.restitution = 1.5),
            "contact_restitution",
        ),
        (
            Box::new(|p: &mut Params| p.contact.relaxation = 2.0),
            "contact_relaxation",
        ),
        (
            Box::new(|p: &mut Params| p.contact.passes = 0),
            "contact_passes",
        ),
    ] {
        let e = w.update_params(|p| f(p)).unwrap_err();
        assert!(e.0.starts_with(name), "{e}");
    }
    assert_eq!(
        w.params().contact,
        opsim_core::settings::ContactParams::default()
    );
    let e = w.set_body_contact(3, false).unwrap_err();
    assert!(e.0.starts_with("body:"), "{e}");
    assert!(w.bodies()[0].contact);
}

// --- colliders ---------------------------------------------------------------------------------

/// A body of one spherical particle of radius r at x.
fn ball(x: Vec3, r: Real) -> BodySpec {
    BodySpec {
        masses: vec![1.0],
        pinned: vec![false],
        orientations: None,
        radii: vec![Vec3::repeat(r)],
        oriented: false,
        groups: GroupSpec::Explicit(vec![vec![0]]),
        mode: Mode::Rigid,
        beta: 0.0,
        alpha: vec![1.0],
        plasticity: None,
        stiffness: None,
        positions: vec![x],
    }
}

#[test]
fn a_fast_particle_does_not_pass_a_thin_plate() {
    // 10 m/s against a 1 cm plate at Δt = 1/30 s: 33 cm per step, 33 plate thicknesses.
    let r = 0.005;
    let plates: Vec<(&str, ColliderShape)> = vec![
        (
            "mesh plate",
            common::box_mesh(Vec3::new(-0.5, -0.5, 0.0), Vec3::new(0.5, 0.5, 0.01)),
        ),
        ("open sheet", common::sheet(0.5)),
        (
            "box",
            ColliderShape::Box {
                half_extents: Vec3::new(0.5, 0.5, 0.005),
            },
        ),
        (
            "rect",
            ColliderShape::Rect {
                half_x: 0.5,
                half_y: 0.5,
            },
        ),
    ];
    for (name, shape) in plates {
        let top = if name == "box" {
            0.005
        } else if name == "mesh plate" {
            0.01
        } else {
            0.0
        };
        for dir in [
            Vec3::new(0.0, 0.0, -1.0),
            Vec3::new(0.3, -0.2, -1.0).normalize(),
        ] {
            let mut w = world(1.0 / 30.0, 10, G);
            w.add_collider(ColliderDesc::fixed(
                shape.clone(),
                Vec3::zeros(),
                Quat::identity(),
                0.5,
            ))
            .unwrap();
            w.add_body(&ball(Vec3::new(0.0, 0.0, 0.45), r)).unwrap();
            w.set_velocities(vec![dir * 10.0]).unwrap();
            let mut lowest = Real::INFINITY;
            for _ in 0..30 {
                w.step(1).unwrap();
                lowest = lowest.min(w.particles().x[0].z);
            }
            assert!(
                lowest >= top + r - 1e-9,
                "{name} {dir:?} ({:?}): the particle reached z = {lowest} (plate top {top})",
                w.params().integrator
            );
            // And the same shot with the plate moved away falls through the plane z = top.
            let mut free = world(1.0 / 30.0, 10, G);
            free.add_body(&ball(Vec3::new(0.0, 0.0, 0.45), r)).unwrap();
            free.set_velocities(vec![dir * 10.0]).unwrap();
            free.step(3).unwrap();
            assert!(free.particles().x[0].z < top - 0.2);
        }
    }
}

/// A 3×3×3 rigid box on a 30° mesh ramp (descending along +x); returns the acceleration along
/// the slope fitted over 0.4–1.0 s, and how far its bottom layer slid from 0.5 s to 2 s.
fn ramp(mu: Real) -> (Real, Real) {
    let theta = 30f64.to_radians();
    let mut w = world(1.0 / 60.0, 10, G);
    // The ramp: a 4 m × 4 m open sheet rotated about y by 30°, so that it falls along +x.
    let rot = Quat::from_axis_angle(&Vec3::y_axis(), theta);
    w.add_collider(ColliderDesc::fixed(
        common::sheet(2.0),
        Vec3::zeros(),
        rot,
        mu,
    ))
    .unwrap();
    let h = 0.04;
    let b = lattice_body([3, 3, 3], h, Vec3::zeros(), false, Mode::Rigid);
    common::slide_on_ramp(&mut w, b, rot, Vec3::repeat(1.5 * h), h, |_| {})
}

#[test]
fn friction_on_a_30_degree_mesh_ramp() {
    let theta = 30f64.to_radians();
    // μ ≥ tan 30° = 0.577: after settling the bottom layer stays (measured 0.76 mm for μ = 0.6,
    // which decelerates slowly from the settling; 0.07 and 0.05 mm for 0.8 and 1).
    for (mu, tol) in [(0.6, 1e-3), (0.8, 1e-4), (1.0, 1e-4)] {
        let (_, slid) = ramp(mu);
        eprintln!("μ = {mu}: slid {slid} m");
        assert!(
            slid.abs() < tol,
            "μ = {mu} ≥ tan 30°: the box slid {slid} m in 1.5 s"
        );
    }
    for mu in [0.0, 0.1, 0.3, 0.5] {
        let (a, _) = ramp(mu);
        let want = 9.81 * (theta.sin() - mu * theta.cos());
        eprintln!(
            "μ = {mu}: a = {a}, analytic {want}, relative {:e}",
            (a - want) / want
        );
        assert!(
            (a - want).abs() < 0.05 * want,
            "μ = {mu}: a = {a}, analytic {want}"
        );
    }
}

#[test]
fn particles_rest_on_spheres_and_capsules_at_their_radii() {
    let r = 0.02;
    for (shape, top) in [
        (ColliderShape::Sphere { radius: 0.3 }, 0.3),
        (
            ColliderShape::Capsule {
                half_length: 0.4,
                radius: 0.1,
            },
            0.1,
        ),
        (ColliderShape::Plane, 0.0),
    ] {
        let mut w = world(1.0 / 60.0, 10, G);
        // A capsule lying along x: its axis rotated from z to x.
        let rot = match shape {
            ColliderShape::Capsule { .. } => {
                Quat::from_axis_angle(&Vec3::y_axis(), std::f64::consts::FRAC_PI_2)
            }
            _ => Quat::identity(),
        };
        w.add_collider(ColliderDesc::fixed(
            shape.clone(),
            Vec3::new(0.0, 0.0, 1.0),
            rot,
            0.8,
        ))
        .unwrap();
        w.add_body(&ball(Vec3::new(0.01, 0.0, 1.0 + top + 0.3), r))
            .unwrap();
        w.step(120).unwrap();
        let x = w.particles().x[0];
        let d = match shape {
            ColliderShape::Sphere { .. } => (x - Vec3::new(0.0, 0.0, 1.0)).norm(),
            ColliderShape::Capsule { .. } => (x - Vec3::new(x.x, 0.0, 1.0)).norm(),
            _ => x.z - 1.0,
        };
        assert!(
            (d - (top + r)).abs() < 1e-6,
            "{shape:?}: rests at {d}, want {}",
            top + r
        );
    }
}

#[test]
fn a_particle_stays_inside_an_open_bowl() {
    // Hemispherical bowl of radius 0.5 (open mesh, 16 × 8 facets), centred at z = 0.5.
    let (nu, nv, rb) = (16usize, 8usize, 0.5);
    let mut v = vec![Vec3::new(0.0, 0.0, 0.0)];
    for j in 1..=nv {
        let phi = (j as Real / nv as Real) * std::f64::consts::FRAC_PI_2;
        for i in 0..nu {
            let th = i as Real / nu as Real * std::f64::consts::TAU;
            v.push(Vec3::new(
                rb * phi.sin() * th.cos(),
                rb * phi.sin() * th.sin(),
                rb - rb * phi.cos(),
            ));
        }
    }
    let idx = |j: usize, i: usize| (1 + (j - 1) * nu + i % nu) as u32;
    let mut t = Vec::new();
    for i in 0..nu {
        t.push([0, idx(1, i), idx(1, i + 1)]);
    }
    for j in 1..nv {
        for i in 0..nu {
            t.push([idx(j, i), idx(j + 1, i), idx(j + 1, i + 1)]);
            t.push([idx(j, i), idx(j + 1, i + 1), idx(j, i + 1)]);
        }
    }
    let mut w = world(1.0 / 60.0, 10, G);
    w.add_collider(ColliderDesc::fixed(
        ColliderShape::Mesh {
            vertices: v,
            triangles: t,
            solid: false,
        },
        Vec3::zeros(),
        Quat::identity(),
        0.3,
    ))
    .unwrap();
    // Thrown sideways against the wall from inside.
    w.add_body(&ball(Vec3::new(0.0, 0.0, 0.3), 0.02)).unwrap();
    w.set_velocities(vec![Vec3::new(4.0, 1.0, 0.0)]).unwrap();
    let centre = Vec3::new(0.0, 0.0, rb);
    for _ in 0..240 {
        w.step(1).unwrap();
        let x = w.particles().x[0];
        if x.z < rb {
            assert!((x - centre).norm() < rb, "left the bowl: {x:?}");
        }
    }
    let x = w.particles().x[0];
    assert!(
        x.z < 0.1 && (x - centre).norm() < rb,
        "did not settle in the bowl: {x:?}"
    );
}

#[test]
fn moving_colliders_carry_and_push() {
    // A platform sliding at 0.5 m/s carries a resting particle (μ = 1).
    let mut w = world(1.0 / 60.0, 10, G);
    w.add_collider(ColliderDesc {
        shape: ColliderShape::Box {
            half_extents: Vec3::new(1.0, 1.0, 0.05),
        },
        position: Vec3::new(0.0, 0.0, -0.05),
        rotation: Quat::identity(),
        friction: 1.0,
        motion: Motion::Velocity {
            linear: Vec3::new(0.5, 0.0, 0.0),
            angular: Vec3::zeros(),
        },
    })
    .unwrap();
    w.add_body(&ball(Vec3::new(0.0, 0.0, 0.02), 0.02)).unwrap();
    w.step(60).unwrap();
    let v = w.particles().v[0];
    assert!(
        (v.x - 0.5).abs() < 1e-6 && v.z.abs() < 1e-6,
        "carried at {v:?}"
    );
    // A keyframed paddle sweeps a particle along x.
    let mut w = world(1.0 / 60.0, 10, Vec3::zeros());
    let key = |t: Real, x: Real| Keyframe {
        time: t,
        position: Vec3::new(x, 0.0, 0.0),
        rotation: Quat::identity(),
    };
    w.add_collider(ColliderDesc {
        shape: ColliderShape::Box {
            half_extents: Vec3::new(0.05, 0.5, 0.5),
        },
        position: Vec3::zeros(),
        rotation: Quat::identity(),
        friction: 0.0,
        motion: Motion::Keyframes(vec![key(0.0, -0.3), key(1.0, 0.7)]),
    })
    .unwrap();
    w.add_body(&ball(Vec3::new(0.0, 0.0, 0.0), 0.02)).unwrap();
    w.step(45).unwrap();
    let x = w.particles().x[0];
    // The paddle face is at −0.3 + 0.75 + 0.05 = 0.5 at t = 0.75 s.
    assert!((x.x - (0.5 + 0.02)).abs() < 1e-9, "pushed to {x:?}");
    let pose = w.colliders()[0].pose_at(0.25);
    assert!((pose.translation.vector - Vec3::new(-0.05, 0.0, 0.0)).norm() < 1e-15);
}

#[test]
fn restitution_bounces_off_colliders_and_particles() {
    for e in [0.0, 0.5, 0.8] {
        let mut w = world(1.0 / 240.0, 10, G);
        w.update_params(|p| p.contact.restitution = e).unwrap();
        w.add_collider(ColliderDesc::fixed(
            ColliderShape::Plane,
            Vec3::zeros(),
            Quat::identity(),
            0.0,
        ))
        .unwrap();
        w.add_body(&ball(Vec3::new(0.0, 0.0, 0.5), 0.02)).unwrap();
        let mut vmin: Real = 0.0;
        let mut vmax: Real = 0.0;
        for _ in 0..150 {
            w.step(1).unwrap();
            let vz = w.particles().v[0].z;
            if vmax == 0.0 {
                vmin = vmin.min(vz);
            }
            if vz > 0.0 {
                vmax = vmax.max(vz);
            }
        }
        let want = e * -vmin;
        assert!(
            (vmax - want).abs() < 0.05 * -vmin,
            "e = {e}: rebound {vmax}, want {want}"
        );
    }
    // Two particles head-on, no gravity: relative speed after = e × before.
    let mut w = world(1.0 / 120.0, 10, Vec3::zeros());
    w.update_params(|p| p.contact.restitution = 0.6).unwrap();
    w.add_body(&ball(Vec3::new(-0.2, 0.0, 0.0), 0.05)).unwrap();
    w.add_body(&ball(Vec3::new(0.2, 0.0, 0.0), 0.05)).unwrap();
    w.set_velocities(vec![Vec3::new(1.0, 0.0, 0.0), Vec3::new(-1.0, 0.0, 0.0)])
        .unwrap();
    w.step(60).unwrap();
    let rel = w.particles().v[1].x - w.particles().v[0].x;
    assert!((rel - 1.2).abs() < 0.06, "separating at {rel}, want 1.2");
}

#[test]
fn bad_colliders_are_refused_and_change_nothing() {
    let mut w = world(1.0 / 60.0, 10, G);
    let ok = ColliderDesc::fixed(
        ColliderShape::Sphere { radius: 1.0 },
        Vec3::zeros(),
        Quat::identity(),
        0.5,
    );
    w.add_collider(ok.clone()).unwrap();
    let bad = |f: &dyn Fn(&mut ColliderDesc)| {
        let mut d = ok.clone();
        f(&mut d);
        d
    };
    let open = common::sheet(1.0);
    let cases: Vec<(ColliderDesc, &str)> = vec![
        (bad(&|d| d.position.x = Real::NAN), "position"),
        (bad(&|d| d.friction = -0.1), "friction"),
        (
            bad(&|d| d.shape = ColliderShape::Sphere { radius: 0.0 }),
            "radius",
        ),
        (
            bad(&|d| {
                d.shape = ColliderShape::Box {
                    half_extents: Vec3::new(1.0, -1.0, 1.0),
                }
            }),
            "half_extents.y",
        ),
        (
            bad(&|d| {
                d.shape = ColliderShape::Capsule {
                    half_length: -1.0,
                    radius: 1.0,
                }
            }),
            "half_length",
        ),
        (
            bad(&|d| {
                d.shape = ColliderShape::Rect {
                    half_x: Real::INFINITY,
                    half_y: 1.0,
                }
            }),
            "half_x",
        ),
        (
            bad(&|d| {
                d.shape = ColliderShape::Mesh {
                    vertices: vec![Vec3::zeros(); 3],
                    triangles: vec![[0, 1, 3]],
                    solid: false,
                }
            }),
            "mesh",
        ),
        (
            bad(&|d| {
                d.shape = ColliderShape::Mesh {
                    vertices: vec![Vec3::zeros(); 3],
                    triangles: vec![[0, 1, 2]],
                    solid: false,
                }
            }),
            "mesh",
        ),
        (
            bad(&|d| {
                if let ColliderShape::Mesh {
                    vertices,
                    triangles,
                    ..
                } = open.clone()
                {
                    d.shape = ColliderShape::Mesh {
                        vertices,
                        triangles,
                        solid: true,
                    };
                }
            }),
            "mesh",
        ),
        (
            bad(&|d| {
                let k = Keyframe {
                    time: 1.0,
                    position: Vec3::zeros(),
                    rotation: Quat::identity(),
                };
                d.motion = Motion::Keyframes(vec![k.clone(), k]);
            }),
            "keyframes",
        ),
        (bad(&|d| d.motion = Motion::Keyframes(vec![])), "keyframes"),
        (
            bad(&|d| {
                d.motion = Motion::Velocity {
                    linear: Vec3::zeros(),
                    angular: Vec3::new(Real::NAN, 0.0, 0.0),
                }
            }),
            "angular_velocity",
        ),
    ];
    for (d, name) in cases {
        let e = w.add_collider(d).unwrap_err();
        assert!(e.0.starts_with(name), "expected {name}: {e}");
    }
    // A mesh turned inside out is refused as a solid.
    if let ColliderShape::Mesh {
        vertices,
        mut triangles,
        ..
    } = common::box_mesh(Vec3::zeros(), Vec3::repeat(1.0))
    {
        triangles.iter_mut().for_each(|t| t.swap(1, 2));
        let e = w
            .add_collider(bad(&|d| {
                d.shape = ColliderShape::Mesh {
                    vertices: vertices.clone(),
                    triangles: triangles.clone(),
                    solid: true,
                }
            }))
            .unwrap_err();
        assert!(e.0.contains("outward"), "{e}");
    }
    assert_eq!(w.colliders().len(), 1);
}

/// Cost of one particle's projection against a collider (parry queries included), on one
/// thread: `cargo test --release --test contact time_collider -- --ignored --nocapture`.
#[test]
#[ignore]
fn time_collider_queries() {
    use opsim_core::contact::colliders::{project_particle, Collider};
    // A closed UV sphere of radius 0.5 (64 × 32 facets, 4,032 triangles), outward.
    let (nu, nv, r) = (64usize, 32usize, 0.5);
    let mut v = vec![Vec3::new(0.0, 0.0, -r)];
    for j in 1..nv {
        let phi = std::f64::consts::PI * j as Real / nv as Real;
        for i in 0..nu {
            let th = std::f64::consts::TAU * i as Real / nu as Real;
            v.push(Vec3::new(
                r * phi.sin() * th.cos(),
                r * phi.sin() * th.sin(),
                -r * phi.cos(),
            ));
        }
    }
    v.push(Vec3::new(0.0, 0.0, r));
    let ring = |j: usize, i: usize| (1 + (j - 1) * nu + i % nu) as u32;
    let top = v.len() as u32 - 1;
    let mut t = Vec::new();
    for i in 0..nu {
        t.push([0, ring(1, i + 1), ring(1, i)]);
        t.push([top, ring(nv - 1, i), ring(nv - 1, i + 1)]);
    }
    for j in 1..nv - 1 {
        for i in 0..nu {
            t.push([ring(j, i), ring(j, i + 1), ring(j + 1, i + 1)]);
            t.push([ring(j, i), ring(j + 1, i + 1), ring(j + 1, i)]);
        }
    }
    let shapes = [
        ("sphere primitive", ColliderShape::Sphere { radius: r }),
        (
            "box primitive",
            ColliderShape::Box {
                half_extents: Vec3::repeat(r),
            },
        ),
        (
            "UV-sphere mesh, solid",
            ColliderShape::Mesh {
                vertices: v.clone(),
                triangles: t.clone(),
                solid: true,
            },
        ),
        (
            "UV-sphere mesh, shell",
            ColliderShape::Mesh {
                vertices: v,
                triangles: t,
                solid: false,
            },
        ),
    ];
    // 20,000 particles of radius 1 cm in a shell 0.45..0.55 around the centre, each moved 5 mm.
    let mut s: u64 = 7;
    let mut rnd = || {
        s = s
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (s >> 11) as f64 / (1u64 << 53) as f64
    };
    let pts: Vec<(Vec3, Vec3)> = (0..20_000)
        .map(|_| {
            let d = Vec3::new(rnd() - 0.5, rnd() - 0.5, rnd() - 0.5).normalize();
            let x = d * (0.45 + 0.1 * rnd());
            (x + d * 0.005, x)
        })
        .collect();
    for (name, shape) in shapes {
        let c = Collider::new(
            ColliderDesc::fixed(shape, Vec3::zeros(), Quat::identity(), 0.5),
            0.0,
        )
        .unwrap();
        let t0 = std::time::Instant::now();
        let mut touched = 0;
        for (xs, x) in &pts {
            let mut y = *x;
            let mut acc = [0.0; 2];
            touched +=
                project_particle(&c, &mut y, xs, |_| 0.01, 0.01, &mut acc).is_some() as usize;
        }
        let us = t0.elapsed().as_secs_f64() * 1e6 / pts.len() as f64;
        eprintln!(
            "{name}: {us:.3} µs per particle ({touched} of {} touching)",
            pts.len()
        );
    }
}
