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

/// Tolerance on the rotation increment (radians) at which the iteration stops.
pub const ROTATION_TOL: Real = 1e-15;
/// Iteration cap for a cold or badly warm-started extraction.
pub const MAX_ITERATIONS: usize = 40;

/// Warm-started rotation extraction (Müller et al. 2016). Updates `q` in place, iterating until
/// the increment falls below `tol` radians or `max_iter` steps; returns the iterations used.
/// A zero matrix leaves `q` unchanged.
pub fn extract_rotation(a: &Mat3, q: &mut Quat, max_iter: usize, tol: Real) -> usize {
    let scale = a.norm();
    if scale == 0.0 || !scale.is_finite() {
        return 0;
    }
    for it in 0..max_iter {
        let r = q.to_rotation_matrix().into_inner();
        let (c0, c1, c2) = (r.column(0), r.column(1), r.column(2));
        let (a0, a1, a2) = (a.column(0), a.column(1), a.column(2));
        let num = c0.cross(&a0) + c1.cross(&a1) + c2.cross(&a2);
        let den = (c0.dot(&a0) + c1.dot(&a1) + c2.dot(&a2)).abs() + 1e-12 * scale;
        let omega = num / den;
        let w = omega.norm();
        if !(w >= tol) {
            return it;
        }
        // Steps larger than π only arise far from the answer; clamp to keep the update a rotation
        // in the intended direction.
        let angle = w.min(std::f64::consts::PI);
        *q = Quat::from_axis_angle(&Unit::new_unchecked(omega / w), angle) * *q;
        q.renormalize_fast();
    }
    max_iter
}

/// Horn's closed-form maximiser of tr(Rᵀ A) over SO(3), as a quaternion.
pub fn horn_rotation(a: &Mat3) -> Quat {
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
    if a.norm() == 0.0 {
        return Quat::identity();
    }
    let mut q = horn_rotation(a);
    extract_rotation(a, &mut q, MAX_ITERATIONS, ROTATION_TOL);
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
