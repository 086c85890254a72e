//! Kinematic pins and attachments.
//!
//! **Kinematic pins.** A pinned particle is moved by a script instead of the solver: its
//! target y(t) at the end of each step comes from a rigid motion of the set of particles it
//! was pinned with (a [`PinGroup`]), from a collider it is attached to, or from a target set
//! for one step ([`crate::world::World::set_pin_targets`]). Either integrator treats it as a
//! moving boundary condition: the prediction carries it along the straight line from x(t) to
//! y(t + Δt) at velocity u = (y − x)/Δt (so the shape match, contact and friction of the step
//! see it where it is going), the solvers never move it, and the step ends with x = y exactly
//! and v = (y − x_old)/Δt: its velocity is the one its displacement implies, which the contact
//! velocity pass uses for friction and restitution against it. A pinned particle without a
//! motion stays where it is (u = 0), as before.
//!
//! A group's pose P(t) (a rigid transform) maps each particle's place at the time the motion
//! was set, expressed in the group's frame, to its target: y_i(t) = P(t) ℓ_i, and its
//! orientation q_i(t) = rot(P(t)) q̄_i. For a [`Motion`] the frame is centred on a pivot c:
//! P(t) = translation(c + d(t)) · R(t) · translation(−c), with d and R a constant velocity
//! (d = v τ, R = exp(ω τ), τ the time since the motion was set) or keyframes (d: displacement
//! of the pivot, interpolated linearly; R: rotation about the pivot, slerp). Keyframes are hit
//! exactly at their times: a keyframe that is a pure translation gives y = x₀ + d, one
//! floating-point addition. For a collider, P(t) is the collider's pose composed with the
//! inverse of its pose when the particles were attached: they move rigidly with it.
//!
//! **Attachments** ([`Link`]) tie particle a (of one body) to particle b (of another body, or
//! of the same one): a distance constraint |x_a − x_b| = L, with L their distance when they
//! were attached (a zero-length one, x_a = x_b, when they coincide), solved by compliant
//! position-based dynamics (XPBD, Macklin, Müller, Chentanez, *XPBD: position-based
//! simulation of compliant constrained dynamics*, MIG 2016) in every contact pass of both
//! integrators: with compliance c (m/N; 0 is a hard constraint) and α̃ = c/Δt², each
//! projection changes the step's multiplier by Δλ = (−C − α̃ λ)/(w_a + w_b + α̃) and moves the
//! particles by w ∇C Δλ (w = 1/m; 0 for a pinned particle). The projection is unconditionally
//! stable for any compliance (it is an implicit spring, never an explicit force), so a hard
//! attachment is as stable as contact; the multiplier gives the tension T = −λ/Δt² (N), and at
//! rest a compliant link stretches by c T: a chain of bodies hangs with each link's tension
//! the weight below it. The links are projected in order (Gauss–Seidel, serial): they are few,
//! and the order fixes the result whatever the thread count.

use crate::error::{Error, Result};
use crate::math::{Quat, Real, Vec3};
use nalgebra::Isometry3;

/// Pose (rigid transform local → world), as a collider's.
pub type Pose = Isometry3<Real>;

/// One keyframe of a motion: a collider's pose, or a pin group's displacement and rotation
/// about its pivot.
#[derive(Clone, Debug, PartialEq)]
pub struct Keyframe {
    /// World time (s).
    pub time: Real,
    /// Position of a collider's origin, or displacement of a pin group's pivot (m).
    pub position: Vec3,
    /// Rotation (of the collider, or of the pins about their pivot).
    pub rotation: Quat,
}

/// How a collider or a group of pins moves.
#[derive(Clone, Debug, PartialEq)]
pub enum Motion {
    /// Stays where it is.
    Fixed,
    /// Constant linear (m/s) and angular (rad/s, world frame, about a collider's origin or the
    /// pins' pivot) velocity from the time it was set.
    Velocity {
        /// Linear velocity (m/s).
        linear: Vec3,
        /// Angular velocity (rad/s).
        angular: Vec3,
    },
    /// Keyframes at world times (strictly increasing), interpolated linearly (positions) and by
    /// slerp (rotations); the first before its time, the last after. A keyframed collider's
    /// own `position` and `rotation` are ignored.
    Keyframes(Vec<Keyframe>),
}

/// Largest |coordinate| or |velocity| of a pin motion, as for bodies.
const MAX_VALUE: Real = 1e15;

/// What moves a group of pinned particles.
#[derive(Clone, Debug, PartialEq)]
pub enum PinDriver {
    /// A rigid motion about `pivot`, set at world time `t0` (the origin of a velocity motion).
    /// Keyframe positions are displacements of the pivot, their rotations about it.
    Motion {
        /// The path ([`Motion::Fixed`] keeps the particles where they are).
        motion: Motion,
        /// Centre of the rotations (m).
        pivot: Vec3,
        /// World time the motion was set (s).
        t0: Real,
    },
    /// Rigidly with collider `collider`, whose pose when they were attached was `pose0`.
    Collider {
        /// Index of the collider.
        collider: usize,
        /// Its pose (local → world) when the particles were attached.
        pose0: Pose,
    },
}

/// Pinned particles that move together.
#[derive(Clone, Debug, PartialEq)]
pub struct PinGroup {
    /// Particle indices.
    pub particles: Vec<u32>,
    /// Positions when the motion was set (m).
    pub x0: Vec<Vec3>,
    /// Orientations when the motion was set.
    pub q0: Vec<Quat>,
    /// What moves them.
    pub driver: PinDriver,
}

/// An attachment: a distance constraint between two particles.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Link {
    /// First particle.
    pub a: u32,
    /// Second particle.
    pub b: u32,
    /// Rest length L (m): their distance when attached.
    pub rest: Real,
    /// Compliance c = 1/k (m/N); 0: a hard constraint.
    pub compliance: Real,
}

/// Pin motions and attachments of a world.
#[derive(Clone, Debug, Default)]
pub struct Kinematics {
    /// Moving pin groups, in the order they were set.
    pub groups: Vec<PinGroup>,
    /// Attachments, in the order they were made.
    pub links: Vec<Link>,
    /// Step multipliers λ of the links (reset at the start of each step); for a zero-length
    /// link the three components of a vector constraint, otherwise `.x`.
    pub lambda: Vec<Vec3>,
    /// Targets for the next step only (particle, position), set from outside.
    pub once: Vec<(u32, Vec3)>,
}

/// Largest compliance of an attachment (m/N): anything softer is no attachment, and the bound
/// keeps c/Δt² finite for every valid Δt.
pub const MAX_COMPLIANCE: Real = 1e6;

/// Every point finite with |components| ≤ 1e15 (as for colliders), so that a path's velocity
/// (y − x)/Δt stays finite.
pub fn check_bounded(name: &str, pts: &[Vec3]) -> Result<()> {
    if let Some(i) = pts
        .iter()
        .position(|p| !p.iter().all(|c| c.is_finite() && c.abs() <= MAX_VALUE))
    {
        return Err(Error::new(format!(
            "{name}: row {i} must be finite with |components| <= {MAX_VALUE:e}, got {:?}",
            pts[i].as_slice()
        )));
    }
    Ok(())
}

fn finite_vec(name: &str, v: &Vec3) -> Result<()> {
    if !v.iter().all(|c| c.is_finite() && c.abs() <= MAX_VALUE) {
        return Err(Error::new(format!(
            "{name}: must be finite with |components| <= {MAX_VALUE:e}, got {:?}",
            v.as_slice()
        )));
    }
    Ok(())
}

/// Validate a motion (a collider's or a pin group's): finite values, keyframe times strictly
/// increasing, unit rotations.
pub fn check_motion(m: &Motion) -> Result<()> {
    match m {
        Motion::Fixed => Ok(()),
        Motion::Velocity { linear, angular } => {
            finite_vec("velocity", linear)?;
            finite_vec("angular_velocity", angular)
        }
        Motion::Keyframes(k) => {
            if k.is_empty() {
                return Err(Error::new("keyframes: at least one keyframe is needed"));
            }
            for (i, f) in k.iter().enumerate() {
                if !f.time.is_finite() {
                    return Err(Error::new(format!(
                        "keyframes[{i}].time: must be finite, got {}",
                        f.time
                    )));
                }
                if i > 0 && f.time <= k[i - 1].time {
                    return Err(Error::new(format!(
                        "keyframes: times must increase strictly; keyframe {i} at {} s follows \
                         {} s",
                        f.time,
                        k[i - 1].time
                    )));
                }
                finite_vec(&format!("keyframes[{i}].position"), &f.position)?;
                let q = &f.rotation;
                if !q.coords.iter().all(|v| v.is_finite()) || (q.norm() - 1.0).abs() > 1e-6 {
                    return Err(Error::new(format!(
                        "keyframes[{i}].rotation: must be a finite unit quaternion"
                    )));
                }
            }
            Ok(())
        }
    }
}

/// Displacement d(t) of the pivot and rotation R(t) about it.
fn motion_at(m: &Motion, t0: Real, t: Real) -> (Vec3, Quat) {
    match m {
        Motion::Fixed => (Vec3::zeros(), Quat::identity()),
        Motion::Velocity { linear, angular } => {
            let tau = t - t0;
            let q = if *angular == Vec3::zeros() {
                Quat::identity()
            } else {
                crate::math::integrate_quat(&Quat::identity(), angular, tau)
            };
            (linear * tau, q)
        }
        Motion::Keyframes(k) => {
            crate::math::keyframe_at(k, t, |f| (f.time, f.position, f.rotation))
        }
    }
}

impl PinGroup {
    /// Targets (position, orientation) of the group's particles at world time t, pushed onto
    /// `out` as (particle, position, orientation); `collider_pose(c, t)` is collider c's pose
    /// (None: no such collider, no targets).
    pub fn targets(
        &self,
        collider_pose: &dyn Fn(usize, Real) -> Option<Pose>,
        t: Real,
        out: &mut Vec<(u32, Vec3, Quat)>,
    ) {
        match &self.driver {
            PinDriver::Motion { motion, pivot, t0 } => {
                let (d, q) = motion_at(motion, *t0, t);
                let still = q == Quat::identity();
                for (k, &i) in self.particles.iter().enumerate() {
                    let x0 = self.x0[k];
                    if still {
                        // x₀ + d: a keyframe that translates is hit exactly.
                        out.push((i, x0 + d, self.q0[k]));
                    } else {
                        let r = x0 - pivot;
                        out.push((i, x0 + d + (q * r - r), q * self.q0[k]));
                    }
                }
            }
            PinDriver::Collider { collider, pose0 } => {
                let Some(now) = collider_pose(*collider, t) else {
                    return;
                };
                let rel: Pose = now * pose0.inverse();
                for (k, &i) in self.particles.iter().enumerate() {
                    let y = rel.transform_point(&self.x0[k].into()).coords;
                    out.push((i, y, rel.rotation * self.q0[k]));
                }
            }
        }
    }
}

/// One projection of every link (XPBD, in order) with step length `h`; `lambda` holds the
/// step's multipliers. `fresh`: start them from zero (the physical integrator, whose global
/// step recomputes the positions from the step's start, so that only its last projection
/// counts); otherwise they accumulate over the step's passes (position-based: each round
/// starts from the last one's positions).
pub(crate) fn project_links(
    links: &[Link],
    lambda: &mut [Vec3],
    x: &mut [Vec3],
    weight: &[Real],
    pinned: &[bool],
    h: Real,
    fresh: bool,
) {
    if fresh {
        lambda.fill(Vec3::zeros());
    }
    let inv = |i: usize| {
        if pinned[i] || weight[i] <= 0.0 {
            0.0
        } else {
            1.0 / weight[i]
        }
    };
    for (l, lam) in links.iter().zip(lambda.iter_mut()) {
        let (a, b) = (l.a as usize, l.b as usize);
        let (wa, wb) = (inv(a), inv(b));
        let at = l.compliance / (h * h);
        let denom = wa + wb + at;
        if denom <= 0.0 {
            continue; // both pinned, hard: nothing can move
        }
        let d = x[a] - x[b];
        if l.rest == 0.0 {
            // Zero length: the vector constraint C = x_a − x_b (∇ = ±I).
            let dl = (-d - at * *lam) / denom;
            *lam += dl;
            x[a] += wa * dl;
            x[b] -= wb * dl;
        } else {
            let len = d.norm();
            if len <= 0.0 {
                continue; // direction undefined; the next pass sees them apart
            }
            let n = d / len;
            let dl = (-(len - l.rest) - at * lam.x) / denom;
            lam.x += dl;
            x[a] += (wa * dl) * n;
            x[b] -= (wb * dl) * n;
        }
    }
}

/// Tension (N) of each link from the multipliers of the last step of length h: the pull that
/// holds the two particles together (negative: the link pushes them apart). Zero-length links
/// report the magnitude of their force.
pub fn tensions(k: &Kinematics, h: Real) -> Vec<Real> {
    k.links
        .iter()
        .zip(&k.lambda)
        .map(|(l, lam)| {
            if l.rest == 0.0 {
                lam.norm() / (h * h)
            } else {
                -lam.x / (h * h)
            }
        })
        .collect()
}
