//! Rotation extraction: the rotation factor R of the polar decomposition A = R S.
//!
//! Shape matching [SM05] needs, for every group and every iteration, the proper rotation closest
//! to the moment matrix A, i.e. the R ∈ SO(3) maximising tr(Rᵀ A). For det A > 0 this is the
//! polar factor; for inverted (det A < 0), flat or degenerate A it is still well defined as that
//! maximiser (the SVD answer U diag(1, 1, det UVᵀ) Vᵀ), which is what keeps inverted groups
//! recovering instead of mirroring.
//!
//! * [`extract_rotation`] is the warm-started iteration of Müller, Bender, Chentanez and Macklin,
//!   "A robust method to extract the rotational part of deformations" (MIG 2016): each step
//!   rotates R by ω = Σ_c r_c × a_c / |Σ_c r_c · a_c|, the axial vector of the asymmetric part of
//!   Rᵀ A. It is cheap, continuous in time, and robust to inversion.
//! * [`polar_rotation`] is the cold-start entry point: Horn's quaternion method (the dominant
//!   eigenvector of a 4×4 symmetric matrix, B. K. P. Horn, JOSA A 4(4), 1987) gives the global
//!   maximiser, and the Müller iteration then polishes it to machine precision.
//! * [`polar_rotation_svd`] is the independent reference used by the tests.

use crate::math::{Mat3, Quat, Real};
use nalgebra::{Matrix4, SymmetricEigen, Unit};

/// Tolerance on the rotation increment (radians) at which the iteration stops: a few ulps above
/// the rounding floor of the increment itself, so converged extractions stop instead of cycling.
pub const ROTATION_TOL: Real = 1e-13;
/// Iteration cap of one extraction.
pub const MAX_ITERATIONS: usize = 40;
/// Increments below this size use the first-order quaternion update (no trigonometry); it has
/// the same fixed point, and its error is third order in the increment.
const SMALL_ANGLE: Real = 1e-2;

/// Increment (radians) left after the iteration cap above which a warm start is abandoned
/// for Horn's global answer.
pub const STALL_ANGLE: Real = 1e-6;

/// A with its Frobenius norm s, rescaled to norm 1 when s lies outside [1e-100, 1e100], so that
/// every product below (up to s³ in the Newton test) stays within the range of f64 (the maximiser of tr(Rᵀ A) does not depend
/// on a positive scale). None for a zero or non-finite A.
#[inline]
fn scaled(a: &Mat3) -> Option<(Mat3, Real)> {
    let s = a.norm();
    if s > 1e-100 && s < 1e100 {
        return Some((*a, s));
    }
    // The sum of squares may have under- or overflowed: divide by the largest entry first.
    let m = a.amax();
    if !(m > 0.0 && m.is_finite()) {
        return None;
    }
    let b = a / m;
    let n = b.norm();
    Some((b / n, 1.0))
}

/// Warm-started rotation extraction (Müller et al. 2016, with a Newton step length). Updates
/// `q` in place, iterating until the increment falls below `tol` radians or `max_iter` steps;
/// returns the last increment (radians), below `tol` on convergence. A zero or non-finite matrix
/// leaves `q` unchanged and returns 0.
pub fn extract_rotation(a: &Mat3, q: &mut Quat, max_iter: usize, tol: Real) -> Real {
    extract(a, q, max_iter, tol).0
}

/// As [`extract_rotation`], also saying whether the last increment was a Newton step (the
/// second-order model concave there, so q is at the maximum and not at another critical point).
fn extract(a: &Mat3, q: &mut Quat, max_iter: usize, tol: Real) -> (Real, bool) {
    let Some((a, scale)) = scaled(a) else {
        return (0.0, true);
    };
    let mut w = Real::INFINITY;
    let mut newton = false;
    for _ in 0..max_iter {
        let (omega, nt) = rotation_increment(&a, q, scale);
        newton = nt;
        w = omega.norm();
        // NaN (a degenerate A) stops too.
        if w < tol || w.is_nan() {
            return (w, newton);
        }
        apply_increment(q, &omega, w);
    }
    (w, newton)
}

/// The engine's variant: stops right after a step smaller than [`ENGINE_STEP_TOL`], without
/// the extra evaluation that would confirm it. In the Newton regime the error left after a step
/// of size w is O(w²), at most about 1e-6 rad, and the warm start carries the iteration on
/// across rounds and steps (tested: a Jacobi round agrees with the fully converged one-group
/// kernel to 1e-9, and angular momentum drifts at second order in Δt). Returns 0 after such a
/// step, else the last increment, or infinity when it stopped on a critical point that is not
/// the maximum (a non-Newton increment below the tolerance).
pub fn extract_rotation_warm(a: &Mat3, q: &mut Quat) -> Real {
    let Some((a, scale)) = scaled(a) else {
        return 0.0;
    };
    let mut w = Real::INFINITY;
    for _ in 0..MAX_ITERATIONS {
        let (omega, newton) = rotation_increment(&a, q, scale);
        w = omega.norm();
        if w < ROTATION_TOL || w.is_nan() {
            return if newton { w } else { Real::INFINITY };
        }
        apply_increment(q, &omega, w);
        if w < ENGINE_STEP_TOL && newton {
            return 0.0;
        }
    }
    w
}

/// Step size after which [`extract_rotation_warm`] stops.
pub const ENGINE_STEP_TOL: Real = 1e-3;

/// tr(Rᵀ A) for the rotation of `q`.
#[inline]
fn alignment(a: &Mat3, q: &Quat) -> Real {
    (q.to_rotation_matrix().into_inner().transpose() * a).trace()
}

/// The maximiser of tr(Rᵀ A) over SO(3), warm-started from `q` and iterated to convergence.
/// The one restart rule of the engine: a warm start that stalls (e.g. from the far side of a
/// flip) or ends on a critical point that is not the maximum restarts from Horn's global answer,
/// and Horn's answer is kept unless polishing it raised tr(Rᵀ A). A zero or non-finite A leaves
/// `q` unchanged.
#[inline]
pub fn best_rotation(a: &Mat3, q: &mut Quat) {
    let (w, newton) = extract(a, q, MAX_ITERATIONS, ROTATION_TOL);
    if w > STALL_ANGLE || !newton {
        restart(a, q);
    }
}

/// [`best_rotation`] with the engine's early stop ([`extract_rotation_warm`]) on the fast path.
#[inline]
pub fn best_rotation_warm(a: &Mat3, q: &mut Quat) {
    if extract_rotation_warm(a, q) > STALL_ANGLE {
        best_rotation(a, q);
    }
}

fn restart(a: &Mat3, q: &mut Quat) {
    let Some((a, _)) = scaled(a) else { return };
    let horn = horn_rotation(&a);
    let mut polished = horn;
    let (_, certified) = extract(&a, &mut polished, MAX_ITERATIONS, ROTATION_TOL);
    if certified {
        *q = polished;
        return;
    }
    // A degenerate maximum (repeated singular values, e.g. a rotated reflection): the
    // second-order model is flat there, and the eigenvector of Horn's 4×4 matrix for a repeated
    // eigenvalue may be inaccurate. Take the best of Horn's answer, its polish and the SVD
    // answer; polishing only refines, so it wins ties.
    let svd = Quat::from_rotation_matrix(&nalgebra::Rotation3::from_matrix_unchecked(
        polar_rotation_svd(&a),
    ));
    let mut best = polished;
    for c in [horn, svd] {
        if alignment(&a, &c) > alignment(&a, &best) + 1e-12 {
            best = c;
        }
    }
    *q = best;
}

/// One rotation increment ω (world frame) toward the maximiser of tr(Rᵀ A), and whether it is
/// a Newton step.
#[inline]
fn rotation_increment(a: &Mat3, q: &Quat, scale: Real) -> (crate::math::Vec3, bool) {
    let r = q.to_rotation_matrix().into_inner();
    // C = A Rᵀ carries everything: Müller's numerator g = Σ_c r_c × a_c is the axial vector of
    // C − Cᵀ, the denominator Σ_c r_c · a_c its trace.
    let cm = a * r.transpose();
    let g = crate::math::Vec3::new(
        cm[(2, 1)] - cm[(1, 2)],
        cm[(0, 2)] - cm[(2, 0)],
        cm[(1, 0)] - cm[(0, 1)],
    );
    let tr = cm.trace();
    // Newton step on tr(Rᵀ A) over rotations R ← exp(δ) R: the second-order model is
    // tr C + δ·g + ½ δᵀ (sym C − tr C · I) δ, so δ = (tr C · I − sym C)⁻¹ g. Müller et al.'s
    // step g / |tr C| drops sym C: near the answer it covers 2/3 of the angle (linear rate 1/3),
    // while Newton's converges quadratically. Where the model is not concave (far from the
    // answer, or an inverted A) Müller's step is taken.
    let h = Mat3::identity() * tr - 0.5 * (cm + cm.transpose());
    match newton_solve(&h, &g, scale) {
        Some(d) => (d, true),
        None => (g / (tr.abs() + 1e-12 * scale), false),
    }
}

#[inline]
fn apply_increment(q: &mut Quat, omega: &crate::math::Vec3, w: Real) {
    if w < SMALL_ANGLE {
        // exp(ω/2) ≈ (1, ω/2), then renormalise.
        let dq = nalgebra::Quaternion::new(1.0, 0.5 * omega.x, 0.5 * omega.y, 0.5 * omega.z);
        *q = Quat::new_normalize(dq * q.into_inner());
    } else {
        // Steps larger than π only arise far from the answer; clamp to keep the update a
        // rotation in the intended direction.
        let angle = w.min(std::f64::consts::PI);
        *q = Quat::from_axis_angle(&Unit::new_unchecked(omega / w), angle) * *q;
        q.renormalize_fast();
    }
}

/// Solve H δ = g for a symmetric H when it is clearly positive definite (leading minors above a
/// small multiple of the scale), else None.
#[inline]
fn newton_solve(h: &Mat3, g: &crate::math::Vec3, scale: Real) -> Option<crate::math::Vec3> {
    let eps = 1e-6 * scale;
    let m1 = h[(0, 0)];
    let m2 = h[(0, 0)] * h[(1, 1)] - h[(0, 1)] * h[(1, 0)];
    let det = h.determinant();
    if m1 > eps && m2 > eps * eps && det > eps * eps * eps {
        h.try_inverse().map(|inv| inv * g)
    } else {
        None
    }
}

/// Horn's closed-form maximiser of tr(Rᵀ A) over SO(3), as a quaternion.
pub fn horn_rotation(a: &Mat3) -> Quat {
    let Some((a, _)) = scaled(a) else {
        return Quat::identity();
    };
    // Horn's S_xy = Σ l_x r_y with l the source and r the target points; A = Σ p qᵀ maps q to p,
    // so S = Aᵀ.
    let s = a.transpose();
    let (sxx, sxy, sxz) = (s[(0, 0)], s[(0, 1)], s[(0, 2)]);
    let (syx, syy, syz) = (s[(1, 0)], s[(1, 1)], s[(1, 2)]);
    let (szx, szy, szz) = (s[(2, 0)], s[(2, 1)], s[(2, 2)]);
    #[rustfmt::skip]
    let n = Matrix4::new(
        sxx + syy + szz, syz - szy,       szx - sxz,        sxy - syx,
        syz - szy,       sxx - syy - szz, sxy + syx,        szx + sxz,
        szx - sxz,       sxy + syx,       -sxx + syy - szz, syz + szy,
        sxy - syx,       szx + sxz,       syz + szy,        -sxx - syy + szz,
    );
    let eig = SymmetricEigen::new(n);
    let mut best = 0;
    for i in 1..4 {
        if eig.eigenvalues[i] > eig.eigenvalues[best] {
            best = i;
        }
    }
    let v = eig.eigenvectors.column(best);
    let quat = nalgebra::Quaternion::new(v[0], v[1], v[2], v[3]);
    if quat.norm() == 0.0 || !quat.norm().is_finite() {
        Quat::identity()
    } else {
        Quat::from_quaternion(quat)
    }
}

/// Rotation factor of A = R S with det R = +1 (the maximiser of tr(Rᵀ A)), without a warm start.
/// A zero matrix gives the identity.
pub fn polar_rotation(a: &Mat3) -> Mat3 {
    polar_quat(a).to_rotation_matrix().into_inner()
}

/// As [`polar_rotation`], returned as a unit quaternion.
pub fn polar_quat(a: &Mat3) -> Quat {
    let mut q = Quat::identity();
    if scaled(a).is_some() {
        restart(a, &mut q);
    }
    q
}

/// Reference polar rotation through the SVD: R = U diag(1, 1, det(U Vᵀ)) Vᵀ.
pub fn polar_rotation_svd(a: &Mat3) -> Mat3 {
    let svd = a.svd(true, true);
    let u = svd.u.unwrap();
    let vt = svd.v_t.unwrap();
    let d = (u * vt).determinant().signum();
    let mut u2 = u;
    // The smallest singular value's column takes the sign flip.
    let mut imin = 0;
    for i in 1..3 {
        if svd.singular_values[i] < svd.singular_values[imin] {
            imin = i;
        }
    }
    if d < 0.0 {
        let col = -u2.column(imin);
        u2.set_column(imin, &col);
    }
    u2 * vt
}
