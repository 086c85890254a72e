//! Small linear-algebra vocabulary shared by every kernel.
//!
//! Vectors, matrices and quaternions are `nalgebra` fixed-size types in `f64`. Quaternions cross
//! the Python boundary in (x, y, z, w) order.

use nalgebra::{Matrix3, UnitQuaternion, Vector3};

/// Floating-point type of the engine.
pub type Real = f64;
/// 3-vector.
pub type Vec3 = Vector3<Real>;
/// 3×3 matrix.
pub type Mat3 = Matrix3<Real>;
/// Unit quaternion (rotation).
pub type Quat = UnitQuaternion<Real>;

/// Unit quaternion from (x, y, z, w) components; normalised (after dividing by the largest
/// component, so that components near the ends of the f64 range normalise too), identity if all
/// are zero or any is not finite.
pub fn quat_from_xyzw(c: [Real; 4]) -> Quat {
    let m = c.iter().fold(0.0, |a: Real, v| a.max(v.abs()));
    if !(m > 0.0 && m.is_finite()) {
        return Quat::identity();
    }
    let q = nalgebra::Quaternion::new(c[3] / m, c[0] / m, c[1] / m, c[2] / m);
    Quat::from_quaternion(q)
}

/// (x, y, z, w) components of a unit quaternion.
pub fn quat_to_xyzw(q: &Quat) -> [Real; 4] {
    let c = q.as_ref().coords; // nalgebra stores (i, j, k, w)
    [c[0], c[1], c[2], c[3]]
}

/// Rotation matrix of a unit quaternion.
#[inline]
pub fn rot(q: &Quat) -> Mat3 {
    q.to_rotation_matrix().into_inner()
}

/// Position and rotation at time `t` along keyframes `keys` (times strictly increasing,
/// read by `key`): linear in the position, slerp in the rotation, the first before its time
/// and the last after. Colliders' and pins' keyframed motions both go through here.
pub fn keyframe_at<K>(keys: &[K], t: Real, key: impl Fn(&K) -> (Real, Vec3, Quat)) -> (Vec3, Quat) {
    let last = keys.len() - 1;
    let (t0, x0, q0) = key(&keys[0]);
    if t <= t0 {
        return (x0, q0);
    }
    let (tl, xl, ql) = key(&keys[last]);
    if t >= tl {
        return (xl, ql);
    }
    let j = keys.partition_point(|f| key(f).0 <= t); // time[j-1] <= t < time[j]
    let ((ta, xa, qa), (tb, xb, qb)) = (key(&keys[j - 1]), key(&keys[j]));
    let s = (t - ta) / (tb - ta);
    let q = qa.try_slerp(&qb, s, 1e-12).unwrap_or(qa);
    (xa + s * (xb - xa), q)
}

/// Quaternion after rotating by `omega * dt` (angular velocity in rad/s, world frame):
/// q ← exp(ω dt / 2) q, the prediction of [OP11] §4.
pub fn integrate_quat(q: &Quat, omega: &Vec3, dt: Real) -> Quat {
    let angle = omega.norm() * dt;
    if angle < 1e-300 {
        return *q;
    }
    let axis = nalgebra::Unit::new_unchecked(omega / omega.norm());
    Quat::from_axis_angle(&axis, angle) * q
}

/// Angular velocity that carries `q0` to `q1` in `dt` along the short arc.
pub fn angular_velocity(q0: &Quat, q1: &Quat, dt: Real) -> Vec3 {
    let mut r = (q1 * q0.inverse()).into_inner();
    if r.w < 0.0 {
        r = -r;
    }
    let s = r.imag().norm();
    if s < 1e-300 {
        return Vec3::zeros();
    }
    let angle = 2.0 * s.atan2(r.w);
    r.imag() * (angle / (s * dt))
}

/// Frobenius norm of a 3×3 matrix.
#[inline]
pub fn fro(m: &Mat3) -> Real {
    m.norm()
}

/// True when every entry is finite.
pub fn all_finite(v: &[Real]) -> bool {
    v.iter().all(|x| x.is_finite())
}
