//! Collisions with half-space planes, for spheres and for oriented ellipsoids, with friction.
//!
//! A plane keeps particles in {x : n·x ≥ offset}. For an ellipsoid with rotation R and radii
//! (a, b, c), Q = R diag(1/a², 1/b², 1/c²) Rᵀ, the point of the surface deepest along −n is
//! x − Q⁻¹n / sqrt(nᵀQ⁻¹n) [OP11 §5]; the particle is pushed along n until that point is on the
//! plane. Friction (position-based Coulomb, as in Macklin et al. 2014, "Unified particle physics
//! for real-time applications") removes the tangential displacement of the step up to μ times
//! the penetration depth.

use crate::math::{rot, Mat3, Quat, Real, Vec3};

/// A half-space plane n·x ≥ offset with a friction coefficient.
#[derive(Clone, Copy, Debug)]
pub struct Plane {
    /// Unit outward normal.
    pub normal: Vec3,
    /// Offset along the normal (m).
    pub offset: Real,
    /// Coulomb friction coefficient μ ≥ 0.
    pub friction: Real,
}

/// Extent of a particle's shape along −n: the support distance (a for a sphere of radius a,
/// sqrt(nᵀ Q⁻¹ n) for an ellipsoid).
#[inline]
pub fn support_distance(n: &Vec3, q: &Quat, radii: &Vec3, oriented: bool) -> Real {
    if oriented {
        let r = rot(q);
        let d = Mat3::from_diagonal(&radii.component_mul(radii));
        let qinv = r * d * r.transpose();
        n.dot(&(qinv * n)).max(0.0).sqrt()
    } else {
        radii.x
    }
}

/// Deepest point of an ellipsoid toward −n (the exact contact point).
pub fn contact_point(x: &Vec3, n: &Vec3, q: &Quat, radii: &Vec3) -> Vec3 {
    let r = rot(q);
    let d = Mat3::from_diagonal(&radii.component_mul(radii));
    let qn = r * d * r.transpose() * n;
    let s = n.dot(&qn);
    if s <= 0.0 {
        *x
    } else {
        x - qn / s.sqrt()
    }
}

/// Push one particle out of every plane and apply friction against its start-of-step position.
/// Returns true if it touched a plane.
#[inline]
pub fn collide(
    x: &mut Vec3,
    x_start: &Vec3,
    q: &Quat,
    radii: &Vec3,
    oriented: bool,
    planes: &[Plane],
) -> bool {
    let mut touched = false;
    for pl in planes {
        let ext = support_distance(&pl.normal, q, radii, oriented);
        let depth = pl.offset - (pl.normal.dot(x) - ext);
        if depth > 0.0 {
            touched = true;
            *x += depth * pl.normal;
            if pl.friction > 0.0 {
                let dx = *x - x_start;
                let tang = dx - dx.dot(&pl.normal) * pl.normal;
                let t = tang.norm();
                let lim = pl.friction * depth;
                if t <= lim {
                    *x -= tang;
                } else {
                    *x -= tang * (lim / t);
                }
            }
        }
    }
    touched
}
