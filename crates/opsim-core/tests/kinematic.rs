//! Kinematic pins (constant velocity, keyframes, per-step targets), particles attached to a
//! moving collider, and attachments between bodies (a hanging chain in static equilibrium).

mod common;
use common::{lattice_body, world};
use opsim_core::contact::colliders::{ColliderDesc, ColliderShape, Keyframe, Motion};
use opsim_core::settings::Integrator;
use opsim_core::shape_match::Mode;
use opsim_core::world::World;
use opsim_core::{Quat, Real, Vec3};

const G: Real = 9.81;

fn com_velocity(w: &World, free_only: bool) -> Vec3 {
    let p = w.particles();
    let (mut m, mut mv) = (0.0, Vec3::zeros());
    for i in 0..w.len() {
        if free_only && p.pinned[i] {
            continue;
        }
        m += p.weight[i];
        mv += p.weight[i] * p.v[i];
    }
    mv / m
}

fn com(w: &World) -> Vec3 {
    let p = w.particles();
    let idx = (0..w.len()).filter(|&i| !p.pinned[i]);
    let m: Real = idx.clone().map(|i| p.weight[i]).sum();
    idx.fold(Vec3::zeros(), |a, i| a + p.weight[i] * p.x[i]) / m
}

/// A 10 × 2 × 2 cantilever (h = 0.05) with its x = min layer as the root.
fn cantilever(integrator: Integrator) -> (World, Vec<usize>) {
    let mut w = world(1.0 / 60.0, 20, Vec3::new(0.0, 0.0, -G));
    w.update_params(|p| {
        p.integrator = integrator;
        p.damping = 2.0;
    })
    .unwrap();
    let spec = lattice_body(
        [10, 2, 2],
        0.05,
        Vec3::new(0.0, 0.0, 1.0),
        true,
        Mode::Rigid,
    );
    w.add_body(&spec).unwrap();
    let root: Vec<usize> = (0..w.len())
        .filter(|&i| w.particles().x[i].x < 0.05)
        .collect();
    (w, root)
}

#[test]
fn a_root_moved_at_constant_velocity_carries_the_cantilever_along() {
    let u = Vec3::new(0.4, 0.0, 0.2);
    for integ in [Integrator::PositionBased, Integrator::Physical] {
        let (mut w, root) = cantilever(integ);
        let x0: Vec<Vec3> = root.iter().map(|&i| w.particles().x[i]).collect();
        let lin = Motion::Velocity {
            linear: u,
            angular: Vec3::zeros(),
        };
        w.pin_motion(&root, lin, None).unwrap();
        let steps = 480; // 8 s
        let mut com_at = Vec::new();
        for s in 0..steps {
            let before: Vec<Vec3> = root.iter().map(|&i| w.particles().x[i]).collect();
            w.step(1).unwrap();
            let t = (s + 1) as Real * w.params().dt;
            for (k, &i) in root.iter().enumerate() {
                let p = w.particles();
                // On the path, with the velocity of its displacement.
                assert!((p.x[i] - (x0[k] + u * t)).norm() < 1e-12);
                let v = (p.x[i] - before[k]) / w.params().dt;
                assert!((p.v[i] - v).norm() < 1e-12, "{:?} vs {:?}", p.v[i], v);
            }
            com_at.push(com(&w));
        }
        // The free particles' centre of mass moves with the root once the start's swing has
        // died down: its mean velocity over the last two seconds.
        let vc = (com_at[steps - 1] - com_at[steps - 121]) / 2.0;
        assert!(
            (vc - u).norm() < 0.02 * u.norm(),
            "{integ:?}: centre-of-mass velocity {vc:?}, pin velocity {u:?}"
        );
    }
}

#[test]
fn keyframed_pins_hit_their_keyframes_exactly() {
    // dt = 1/64 s: the keyframe times are whole numbers of steps, exactly.
    let mut w = world(1.0 / 64.0, 10, Vec3::new(0.0, 0.0, -G));
    let spec = lattice_body([6, 2, 2], 0.05, Vec3::zeros(), true, Mode::Rigid);
    w.add_body(&spec).unwrap();
    let root: Vec<usize> = (0..w.len())
        .filter(|&i| w.particles().x[i].x < 0.05)
        .collect();
    let x0: Vec<Vec3> = root.iter().map(|&i| w.particles().x[i]).collect();
    let pivot = Vec3::new(0.0, 0.05, 0.05);
    let turn = Quat::from_axis_angle(&Vec3::z_axis(), 0.5);
    let keys = vec![
        Keyframe {
            time: 0.0,
            position: Vec3::zeros(),
            rotation: Quat::identity(),
        },
        Keyframe {
            time: 0.25,
            position: Vec3::new(0.1, -0.03, 0.2),
            rotation: Quat::identity(),
        },
        Keyframe {
            time: 0.5,
            position: Vec3::new(0.3, 0.0, 0.1),
            rotation: turn,
        },
    ];
    w.pin_motion(&root, Motion::Keyframes(keys.clone()), Some(pivot))
        .unwrap();
    w.step(16).unwrap(); // t = 0.25: a pure translation, hit bit for bit
    for (k, &i) in root.iter().enumerate() {
        assert_eq!(w.particles().x[i], x0[k] + keys[1].position);
    }
    w.step(8).unwrap(); // t = 0.375: halfway, linear in the displacement, slerp
    let half = Quat::from_axis_angle(&Vec3::z_axis(), 0.25);
    for (k, &i) in root.iter().enumerate() {
        let d = 0.5 * (keys[1].position + keys[2].position);
        let want = pivot + d + half * (x0[k] - pivot);
        assert!((w.particles().x[i] - want).norm() < 1e-12);
    }
    w.step(8).unwrap(); // t = 0.5: translation and rotation about the pivot
    for (k, &i) in root.iter().enumerate() {
        let want = pivot + keys[2].position + turn * (x0[k] - pivot);
        assert!((w.particles().x[i] - want).norm() < 1e-12);
        // Oriented particles turn with their pin.
        assert!(w.particles().q[i].angle_to(&turn) < 1e-12);
    }
    w.step(10).unwrap(); // after the last keyframe: held there, at rest
    for &i in &root {
        assert!(w.particles().v[i].norm() < 1e-9);
    }
}

#[test]
fn per_step_targets_move_a_pin_and_then_it_stays() {
    let mut w = world(0.01, 10, Vec3::zeros());
    let mut spec = lattice_body([2, 2, 2], 0.1, Vec3::zeros(), false, Mode::Rigid);
    spec.pinned[0] = true;
    w.add_body(&spec).unwrap();
    let x0 = w.particles().x[0];
    let y = x0 + Vec3::new(0.0, 0.0, 0.05);
    w.set_pin_targets(&[0], &[y]).unwrap();
    w.step(1).unwrap();
    assert_eq!(w.particles().x[0], y);
    assert!((w.particles().v[0] - Vec3::new(0.0, 0.0, 5.0)).norm() < 1e-9);
    w.step(1).unwrap(); // the target was for one step: it stays where it is
    assert_eq!(w.particles().x[0], y);
    assert_eq!(w.particles().v[0], Vec3::zeros());
    // Calls before a step add up; a later target for the same particle wins.
    w.set_pinned((0..w.len()).map(|i| i < 2).collect()).unwrap();
    let (y0, y1) = (y + Vec3::x() * 0.01, w.particles().x[1] + Vec3::y() * 0.01);
    w.set_pin_targets(&[0], &[y + Vec3::z()]).unwrap();
    w.set_pin_targets(&[1], &[y1]).unwrap();
    w.set_pin_targets(&[0], &[y0]).unwrap();
    w.step(1).unwrap();
    assert_eq!(w.particles().x[0], y0);
    assert_eq!(w.particles().x[1], y1);
}

#[test]
fn a_body_attached_to_a_moving_collider_follows_it() {
    for integ in [Integrator::PositionBased, Integrator::Physical] {
        let mut w = world(1.0 / 60.0, 20, Vec3::new(0.0, 0.0, -G));
        w.update_params(|p| {
            p.integrator = integ;
            p.damping = 1.0;
        })
        .unwrap();
        let h = 0.05;
        let spec = lattice_body(
            [3, 3, 4],
            h,
            Vec3::new(-0.075, -0.075, 0.5),
            true,
            Mode::Rigid,
        );
        w.add_body(&spec).unwrap();
        // A paddle just above the block, moving along x and spinning about z.
        let v = Vec3::new(0.3, 0.0, 0.0);
        let om = Vec3::new(0.0, 0.0, 0.5);
        let c = w
            .add_collider(ColliderDesc {
                shape: ColliderShape::Box {
                    half_extents: Vec3::new(0.1, 0.1, 0.02),
                },
                position: Vec3::new(0.0, 0.0, 0.72 + 0.02),
                rotation: Quat::identity(),
                friction: 0.5,
                motion: Motion::Velocity {
                    linear: v,
                    angular: om,
                },
            })
            .unwrap();
        let top: Vec<usize> = (0..w.len())
            .filter(|&i| w.particles().x[i].z > 0.5 + 3.0 * h)
            .collect();
        assert_eq!(top.len(), 9);
        let local: Vec<Vec3> = {
            let pose = w.colliders()[c].pose_at(0.0);
            top.iter()
                .map(|&i| {
                    pose.inverse_transform_point(&w.particles().x[i].into())
                        .coords
                })
                .collect()
        };
        w.attach_to_collider(&top, c).unwrap();
        w.step(120).unwrap();
        let pose = w.colliders()[c].pose_at(w.time());
        for (k, &i) in top.iter().enumerate() {
            let want = pose.transform_point(&local[k].into()).coords;
            assert!((w.particles().x[i] - want).norm() < 1e-12);
        }
        // The hanging block moves with the paddle: its centre of mass turns with it at the
        // paddle's rate about the paddle's axis, i.e. with velocity v + ω × (c − axis).
        let p = w.particles();
        let m: Real = (0..w.len()).map(|i| p.weight[i]).sum();
        let com = (0..w.len()).fold(Vec3::zeros(), |a, i| a + p.weight[i] * p.x[i]) / m;
        let axis = pose.translation.vector;
        let r = Vec3::new(com.x - axis.x, com.y - axis.y, 0.0);
        let want = v + om.cross(&r);
        let vc = com_velocity(&w, false);
        assert!(
            (vc - want).norm() < 0.03 * v.norm(),
            "{integ:?}: block velocity {vc:?}, paddle's {want:?}"
        );
    }
}

/// Three blocks hung in a chain: A pinned at its top, B attached under A, C under B, each by
/// links between facing particles one spacing apart, compliance `c`.
fn chain(c: Real, integ: Integrator) -> (World, [std::ops::Range<usize>; 2], [Real; 3]) {
    let mut w = world(1.0 / 60.0, 30, Vec3::new(0.0, 0.0, -G));
    w.update_params(|p| {
        p.integrator = integ;
        p.damping = 3.0;
    })
    .unwrap();
    let h = 0.05;
    let n = [3, 3, 3];
    let mut masses = [0.0; 3];
    for (k, z) in [1.0, 0.8, 0.6].iter().enumerate() {
        let mut s = lattice_body(n, h, Vec3::new(0.0, 0.0, *z), true, Mode::Rigid);
        if k == 0 {
            for (i, x) in s.positions.iter().enumerate() {
                s.pinned[i] = x.z > z + 2.0 * h;
            }
        }
        // C is heavier: the tensions of the two joints differ by more than a factor two.
        let rho = if k == 2 { 2.0 } else { 1.0 };
        s.masses.iter_mut().for_each(|m| *m *= rho);
        masses[k] = s.masses.iter().sum();
        w.add_body(&s).unwrap();
    }
    // Bottom layer of one block to the top layer of the next, particle under particle.
    let x = w.particles().x.clone();
    let mut ranges = [0..0, 0..0];
    for (j, range) in ranges.iter_mut().enumerate() {
        let (a0, b0) = (27 * j, 27 * (j + 1));
        let lo: Vec<usize> = (a0..a0 + 27)
            .filter(|&i| x[i].z < x[a0].z + 0.1 * h)
            .collect();
        let hi: Vec<usize> = lo
            .iter()
            .map(|&i| {
                let below = x[i] - Vec3::new(0.0, 0.0, 0.2 - 2.0 * h);
                (b0..b0 + 27)
                    .min_by(|&p, &q| {
                        let (dp, dq) = ((x[p] - below).norm(), (x[q] - below).norm());
                        dp.partial_cmp(&dq).unwrap()
                    })
                    .unwrap()
            })
            .collect();
        let first = w.attach(&lo, &hi, c).unwrap();
        assert_eq!(lo.len(), 9);
        *range = first..first + lo.len();
    }
    (w, ranges, masses)
}

#[test]
fn an_attached_chain_hangs_with_each_joint_carrying_the_weight_below() {
    let c = 2e-4; // m/N
    for integ in [Integrator::PositionBased, Integrator::Physical] {
        let (mut w, ranges, m) = chain(c, integ);
        w.step(600).unwrap(); // 10 s
        assert!(
            com_velocity(&w, true).norm() < 1e-4,
            "{integ:?}: not at rest"
        );
        let t = w.attachment_tensions();
        let links = w.attachments().to_vec();
        let x = &w.particles().x;
        for (j, below) in [(0, m[1] + m[2]), (1, m[2])] {
            let r = ranges[j].clone();
            // Sum of the tensions' vertical parts: from the multipliers, and from the stretch.
            let (mut from_lambda, mut from_stretch) = (0.0, 0.0);
            for l in &links[r.clone()] {
                let d = x[l.a as usize] - x[l.b as usize];
                let cos = d.z / d.norm();
                from_stretch += (d.norm() - l.rest) / c * cos;
            }
            for (k, l) in r.clone().zip(&links[r]) {
                let d = x[l.a as usize] - x[l.b as usize];
                from_lambda += t[k] * d.z / d.norm();
            }
            let wgt = below * G;
            // Measured: within 1e-8 (position-based) and 1e-11 (physical) of the weight.
            assert!(
                (from_lambda - wgt).abs() < 1e-5 * wgt,
                "{integ:?} joint {j}: tension {from_lambda} N, weight below {wgt} N"
            );
            assert!(
                (from_stretch - wgt).abs() < 1e-5 * wgt,
                "{integ:?} joint {j}: stretch/compliance {from_stretch} N, weight {wgt} N"
            );
        }
    }
}

#[test]
fn hard_attachments_hold_the_particles_at_their_distance() {
    let (mut w, ranges, _) = chain(0.0, Integrator::PositionBased);
    w.step(300).unwrap();
    let x = &w.particles().x;
    for r in ranges {
        for l in &w.attachments()[r] {
            let d = (x[l.a as usize] - x[l.b as usize]).norm();
            assert!((d - l.rest).abs() < 1e-3 * l.rest, "{d} vs rest {}", l.rest);
        }
    }
}

#[test]
fn pins_and_attachments_are_bit_identical_for_1_and_2_threads() {
    let run = |threads: usize| {
        let (mut w, _, _) = chain(1e-4, Integrator::PositionBased);
        w.set_threads(threads).unwrap();
        let top: Vec<usize> = (0..9).map(|k| 18 + k).collect();
        w.clear_pin_motions();
        w.pin_motion(
            &top,
            Motion::Velocity {
                linear: Vec3::new(0.2, 0.0, 0.0),
                angular: Vec3::new(0.0, 0.0, 1.0),
            },
            None,
        )
        .unwrap();
        w.step(60).unwrap();
        w.particles().x.clone()
    };
    assert_eq!(run(1), run(2));
}

#[test]
fn bad_pin_input_is_refused_and_changes_nothing() {
    let (mut w, root) = cantilever(Integrator::PositionBased);
    let before = w.state().clone();
    let vel = |v: Vec3| Motion::Velocity {
        linear: v,
        angular: Vec3::zeros(),
    };
    let e = w.pin_motion(&[0, 9999], vel(Vec3::x()), None).unwrap_err();
    assert!(e.0.starts_with("particles:"), "{}", e.0);
    let e = w.pin_motion(&[0, 0], vel(Vec3::x()), None).unwrap_err();
    assert!(e.0.contains("twice"), "{}", e.0);
    let e = w
        .pin_motion(&root, vel(Vec3::new(Real::NAN, 0.0, 0.0)), None)
        .unwrap_err();
    assert!(e.0.starts_with("velocity:"), "{}", e.0);
    let k = |t: Real| Keyframe {
        time: t,
        position: Vec3::zeros(),
        rotation: Quat::identity(),
    };
    let e = w
        .pin_motion(&root, Motion::Keyframes(vec![k(1.0), k(0.5)]), None)
        .unwrap_err();
    assert!(e.0.starts_with("keyframes:"), "{}", e.0);
    let e = w.attach_to_collider(&root, 3).unwrap_err();
    assert!(e.0.starts_with("collider:"), "{}", e.0);
    let e = w.set_pin_targets(&[5], &[Vec3::zeros()]).unwrap_err();
    assert!(e.0.contains("not pinned"), "{}", e.0);
    let e = w.attach(&[0, 1], &[2], 0.0).unwrap_err();
    assert!(e.0.starts_with("b:"), "{}", e.0);
    let e = w.attach(&[0], &[0], 0.0).unwrap_err();
    assert!(e.0.contains("itself"), "{}", e.0);
    let e = w.attach(&[0], &[1], -1.0).unwrap_err();
    assert!(e.0.starts_with("compliance:"), "{}", e.0);
    let e = w.attach(&[0], &[1], 1e300).unwrap_err();
    assert!(e.0.starts_with("compliance:"), "{}", e.0);
    let e = w
        .set_pin_targets(&[root[0]], &[Vec3::new(1e300, 0.0, 0.0)])
        .unwrap_err();
    assert!(e.0.starts_with("positions:"), "{}", e.0);
    assert_eq!(format!("{:?}", w.state()), format!("{before:?}"));
    // A particle follows one motion at a time.
    w.pin_motion(&root, vel(Vec3::x()), None).unwrap();
    let e = w.pin_motion(&root, vel(Vec3::y()), None).unwrap_err();
    assert!(e.0.contains("already follows"), "{}", e.0);
}
