//! Shape matching kernels for one group: rest data, the moment matrix, and the goal map.
//!
//! Notation of `docs/theory.md` §2–§3. A group has members i with masses m_i, rest positions x̄_i and
//! current positions x_i:
//!
//! * c̄ = Σ m_i x̄_i / M, q_i = x̄_i − c̄ (rest offsets, precomputed), c = Σ m_i x_i / M;
//! * A_pq = Σ m_i (x_i − c) q_iᵀ + Σ_i A_i, with the oriented-particle term of [OP11]
//!   A_i = (1/5) m_i R_i D_i R̄_iᵀ, D_i = diag(a², b², c²) — the second moment of a solid
//!   ellipsoid mapped from its rest to its current orientation (`docs/theory.md` §3 derives this order;
//!   the printed D R agrees only for spheres). The origin-relative form
//!   Σ(A_i + m_i x_i x̄_iᵀ) − M c c̄ᵀ is the same matrix because Σ m_i q_i = 0;
//! * R = rotation factor of A_pq ([`crate::polar`]); goals g_i = T q_i + c with T = R (rigid),
//!   T = β A + (1−β) R with A = A_pq A_qq⁻¹ / cbrt(det) (linear), or the quadratic map
//!   β Ã + (1−β)[R 0 0] acting on q̃_i = [q, q_x², q_y², q_z², q_x q_y, q_y q_z, q_z q_x] [SM05].
//!
//! The kernels work on index slices into shared particle arrays, so the engine and the one-group
//! Python function [`crate::shape_match::match_single`] run the same code.
//!
//! [SM05] Müller, Heidelberger, Teschner, Gross. Meshless deformations based on shape matching.
//! [OP11] Müller, Chentanez. Solid simulation with oriented particles.

use crate::error::{Error, Result};
use crate::math::{Mat3, Quat, Real, Vec3};
use crate::polar::best_rotation;
use nalgebra::{SMatrix, SVector};

/// 3×6 block of the quadratic goal map acting on the quadratic monomials.
pub type Mat3x6 = SMatrix<Real, 3, 6>;
/// 9×9 inverse moment of the quadratic mode.
pub type Mat9 = SMatrix<Real, 9, 9>;

/// Deformation mode of a group's goal map.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Mode {
    /// Goals from the rotation only.
    Rigid,
    /// Blend β of the best linear map (volume-normalised) with the rotation.
    Linear,
    /// Blend β of the best quadratic map with the rotation.
    Quadratic,
}

impl Mode {
    /// Parse "rigid", "linear" or "quadratic".
    pub fn parse(s: &str) -> Result<Mode> {
        match s {
            "rigid" => Ok(Mode::Rigid),
            "linear" => Ok(Mode::Linear),
            "quadratic" => Ok(Mode::Quadratic),
            _ => Err(Error::new(format!(
                "mode: unknown mode {s:?}; expected 'rigid', 'linear' or 'quadratic'"
            ))),
        }
    }
}

/// Precomputed rest data of one group.
#[derive(Clone, Debug)]
pub struct RestShape {
    /// Total mass M of the members (shape-matching weights).
    pub mass: Real,
    /// Rest centre of mass c̄.
    pub rest_center: Vec3,
    /// (Σ m q qᵀ + Σ rest ellipsoid moments)⁻¹ — pseudo-inverse where singular (flat groups).
    pub aqq_inv: Mat3,
    /// (Σ m q̃ q̃ᵀ)⁻¹ of the quadratic mode (pseudo-inverse where singular).
    pub quad_inv: Option<Box<Mat9>>,
    /// Mass-weighted mean μ of the quadratic monomials. They enter centred (q2 − μ), so that
    /// Σ m q̃ = 0 like Σ m q = 0: the quadratic goals then keep the group's centre of mass and
    /// conserve momentum (uncentred monomials, as printed in [SM05], shift it).
    pub quad_mean: SVector<Real, 6>,
}

/// The quadratic monomials [q_x², q_y², q_z², q_x q_y, q_y q_z, q_z q_x].
#[inline]
pub fn quad_terms(q: &Vec3) -> SVector<Real, 6> {
    SVector::<Real, 6>::from([
        q.x * q.x,
        q.y * q.y,
        q.z * q.z,
        q.x * q.y,
        q.y * q.z,
        q.z * q.x,
    ])
}

#[inline]
fn qtilde(q: &Vec3, mean: &SVector<Real, 6>) -> SVector<Real, 9> {
    let s = quad_terms(q) - mean;
    SVector::<Real, 9>::from([q.x, q.y, q.z, s[0], s[1], s[2], s[3], s[4], s[5]])
}

/// Moore–Penrose inverse of a symmetric positive semi-definite 3×3 matrix, dropping directions
/// below `1e-12` of the largest eigenvalue (a flat or collinear group has no extent there).
pub fn pinv_sym3(m: &Mat3) -> Mat3 {
    if let Some(inv) = m.try_inverse() {
        if inv.iter().all(|v| v.is_finite()) && m.determinant() > 1e-12 * m.norm().powi(3) {
            return inv;
        }
    }
    let eig = m.symmetric_eigen();
    let lmax = eig.eigenvalues.iter().cloned().fold(0.0, Real::max);
    let mut out = Mat3::zeros();
    for k in 0..3 {
        let l = eig.eigenvalues[k];
        if l > 1e-12 * lmax {
            let v = eig.eigenvectors.column(k);
            out += v * v.transpose() / l;
        }
    }
    out
}

/// Rest data of a group. `members` index the particle arrays; `use_ell[j]` says whether member j
/// carries its ellipsoid term; `ell_rest[i]` is particle i's rest moment (1/5) m R̄ D R̄ᵀ (ignored
/// where `use_ell` is false). Writes the rest offsets q_j into `q_out`.
pub fn rest_shape(
    members: &[u32],
    x_rest: &[Vec3],
    weights: &[Real],
    ell_rest: Option<&[Mat3]>,
    use_ell: &[bool],
    quadratic: bool,
    q_out: &mut [Vec3],
) -> Result<RestShape> {
    if members.is_empty() {
        return Err(Error::new("group: a group must have at least one member"));
    }
    let mut mass = 0.0;
    let mut c = Vec3::zeros();
    for &i in members {
        let m = weights[i as usize];
        mass += m;
        c += m * x_rest[i as usize];
    }
    if mass <= 0.0 || !mass.is_finite() {
        return Err(Error::new(
            "masses: a group's total mass must be positive and finite",
        ));
    }
    c /= mass;
    for (j, &i) in members.iter().enumerate() {
        q_out[j] = x_rest[i as usize] - c;
    }
    let mut rs = rest_from_offsets(members, weights, q_out, ell_rest, use_ell, quadratic);
    rs.rest_center = c;
    Ok(rs)
}

/// Rest data from given rest offsets (Σ m q = 0 assumed), e.g. after a plastic update.
pub fn rest_from_offsets(
    members: &[u32],
    weights: &[Real],
    q: &[Vec3],
    ell_rest: Option<&[Mat3]>,
    use_ell: &[bool],
    quadratic: bool,
) -> RestShape {
    let mut mass = 0.0;
    let mut aqq = Mat3::zeros();
    let mut quad_mean = SVector::<Real, 6>::zeros();
    for (j, &i) in members.iter().enumerate() {
        let m = weights[i as usize];
        mass += m;
        quad_mean += m * quad_terms(&q[j]);
        aqq += m * q[j] * q[j].transpose();
        if let Some(ell) = ell_rest {
            if use_ell[j] {
                aqq += ell[i as usize];
            }
        }
    }
    quad_mean /= mass;
    RestShape {
        mass,
        rest_center: Vec3::zeros(),
        aqq_inv: pinv_sym3(&aqq),
        quad_inv: if quadratic {
            Some(Box::new(quad_inverse(members, weights, q, &quad_mean)))
        } else {
            None
        },
        quad_mean,
    }
}

/// Relative eigenvalue below which a quadratic moment mode counts as absent: rounding in the
/// centred monomials leaves such modes near 1e-12 of the largest, and inverting them would
/// amplify rounding in the fit by as much.
pub const QUAD_RANK_TOL: Real = 1e-10;

/// (Σ m q̃ q̃ᵀ)⁻¹, a pseudo-inverse where the group cannot resolve all nine modes.
pub fn quad_inverse(
    members: &[u32],
    weights: &[Real],
    q: &[Vec3],
    mean: &SVector<Real, 6>,
) -> Mat9 {
    // The monomials have two degrees (lengths and squared lengths), so the spectrum of
    // Σ m q̃ q̃ᵀ depends on the unit of length. The pseudo-inverse is taken of the moment of the
    // dimensionless monomials D q̃, D = diag(1/s ×3, 1/s² ×6) with s the group's RMS radius,
    // and mapped back: (Σ m q̃ q̃ᵀ)⁺ := D (D Σ m q̃ q̃ᵀ D)⁺ D, the same for any unit.
    let (mut m_sum, mut r2) = (0.0, 0.0);
    for (j, &i) in members.iter().enumerate() {
        let m = weights[i as usize];
        m_sum += m;
        r2 += m * q[j].norm_squared();
    }
    let sc = if m_sum > 0.0 && r2 > 0.0 {
        (r2 / m_sum).sqrt()
    } else {
        1.0
    };
    let d = SVector::<Real, 9>::from_fn(|k, _| if k < 3 { 1.0 / sc } else { 1.0 / (sc * sc) });
    let mut aqq = Mat9::zeros();
    for (j, &i) in members.iter().enumerate() {
        let t = qtilde(&q[j], mean).component_mul(&d);
        aqq += weights[i as usize] * t * t.transpose();
    }
    let dm = Mat9::from_diagonal(&d);
    // Symmetric positive semi-definite: full rank takes the Cholesky inverse; otherwise the
    // eigen-decomposition (which is the SVD here) drops the absent modes.
    let eig = aqq.symmetric_eigen();
    let lmax = eig.eigenvalues.iter().cloned().fold(0.0, Real::max);
    let lmin = eig
        .eigenvalues
        .iter()
        .cloned()
        .fold(Real::INFINITY, Real::min);
    let mut out = Mat9::zeros();
    if !(lmax > 0.0 && lmax.is_finite()) {
        return out;
    }
    if lmin > QUAD_RANK_TOL * lmax {
        if let Some(ch) = aqq.cholesky() {
            return dm * ch.inverse() * dm;
        }
    }
    for k in 0..9 {
        let l = eig.eigenvalues[k];
        if l > QUAD_RANK_TOL * lmax {
            let v = eig.eigenvectors.column(k);
            out += v * v.transpose() / l;
        }
    }
    dm * out * dm
}

/// Centre of mass c and moment matrix A_pq of a group in its current state. `ell[i]` is particle
/// i's current term (1/5) m R_i D R̄_iᵀ, used where `use_ell[j]`.
#[inline]
pub fn moment(
    members: &[u32],
    x: &[Vec3],
    weights: &[Real],
    q: &[Vec3],
    ell: Option<&[Mat3]>,
    use_ell: &[bool],
    mass: Real,
) -> (Vec3, Mat3) {
    // One pass, relative to the first member: Σ m (x − c) qᵀ = Σ m (x − x0) qᵀ since Σ m q = 0,
    // and small differences keep precision for bodies far from the origin.
    let x0 = x[members[0] as usize];
    let mut s = Vec3::zeros();
    let mut a = Mat3::zeros();
    for (j, &i) in members.iter().enumerate() {
        let p = (x[i as usize] - x0) * weights[i as usize];
        s += p;
        a += p * q[j].transpose();
    }
    let c = x0 + s / mass;
    if let Some(ell) = ell {
        for (j, &i) in members.iter().enumerate() {
            if use_ell[j] {
                a += ell[i as usize];
            }
        }
    }
    (c, a)
}

/// A group's goal map: g_j = `lin` q_j + `quad` q2(q_j) + `center` + `shift`.
#[derive(Clone, Copy, Debug)]
pub struct GoalMap {
    /// Current centre of mass c.
    pub center: Vec3,
    /// Group rotation R (the frame's orientation).
    pub rotation: Quat,
    /// Linear part of the goal map (R in rigid mode).
    pub lin: Mat3,
    /// Quadratic part (zero unless the mode is quadratic).
    pub quad: Mat3x6,
    /// −`quad` μ: centres the quadratic monomials (zero unless the mode is quadratic).
    pub shift: Vec3,
}

impl GoalMap {
    /// Goal of a member with rest offset `q`.
    #[inline]
    pub fn goal(&self, q: &Vec3, quadratic: bool) -> Vec3 {
        let mut g = self.lin * q + self.center;
        if quadratic {
            g += self.quad * quad_terms(q) + self.shift;
        }
        g
    }
}

/// Goal map of a group. `rot` carries the warm start in and the new rotation out.
#[allow(clippy::too_many_arguments)]
pub fn goal_map(
    mode: Mode,
    beta: Real,
    rest: &RestShape,
    members: &[u32],
    x: &[Vec3],
    weights: &[Real],
    q: &[Vec3],
    ell: Option<&[Mat3]>,
    use_ell: &[bool],
    rot: &mut Quat,
) -> GoalMap {
    let (c, apq) = moment(members, x, weights, q, ell, use_ell, rest.mass);
    best_rotation(&apq, rot);
    let r = rot.to_rotation_matrix().into_inner();
    let mut map = GoalMap {
        center: c,
        rotation: *rot,
        lin: r,
        quad: Mat3x6::zeros(),
        shift: Vec3::zeros(),
    };
    match mode {
        Mode::Rigid => {}
        Mode::Linear => map.lin = linear_blend(&apq, &rest.aqq_inv, &r, beta),
        Mode::Quadratic => {
            if let Some(inv) = &rest.quad_inv {
                let mut apq9 = SMatrix::<Real, 3, 9>::zeros();
                for (j, &i) in members.iter().enumerate() {
                    let p = (x[i as usize] - c) * weights[i as usize];
                    apq9 += p * qtilde(&q[j], &rest.quad_mean).transpose();
                }
                let at = apq9 * **inv;
                let lin = at.fixed_view::<3, 3>(0, 0).into_owned();
                let quad = at.fixed_view::<3, 6>(0, 3).into_owned();
                map.lin = beta * lin + (1.0 - beta) * r;
                map.quad = beta * quad;
                map.shift = -(map.quad * rest.quad_mean);
            }
        }
    }
    map
}

/// Smallest volume ratio det A that the linear mode normalises away; a more compressed fit is
/// scaled as if it had this volume.
pub const MIN_VOLUME_RATIO: Real = 0.125;

/// Linear-mode map β A/cbrt(det A) + (1−β) R with A = A_pq A_qq⁻¹ [SM05 §4.2]. An inverted or
/// flattened group (det A ≤ 0) has no volume-preserving linear fit and keeps R. The
/// normalisation divides by cbrt(max(det A, [`MIN_VOLUME_RATIO`])): for a nearly collapsed fit
/// (det A → 0⁺, e.g. a thin group squeezed flat) 1/cbrt(det A) grows without bound and would
/// throw the goals far beyond the current positions, feeding energy into the body step after
/// step; bounding the gain at 2 keeps the goals within twice the fit.
#[inline]
pub fn linear_blend(apq: &Mat3, aqq_inv: &Mat3, r: &Mat3, beta: Real) -> Mat3 {
    let a = apq * aqq_inv;
    let det = a.determinant();
    if det > 1e-9 && det.is_finite() {
        beta * (a / det.max(MIN_VOLUME_RATIO).cbrt()) + (1.0 - beta) * r
    } else {
        *r
    }
}

/// Per-particle ellipsoid moment (1/5) m R D R̄ᵀ.
#[inline]
pub fn ellipsoid_moment(m: Real, q: &Quat, q_rest: &Quat, radii: &Vec3) -> Mat3 {
    let d = Mat3::from_diagonal(&radii.component_mul(radii));
    (m / 5.0) * crate::math::rot(q) * d * crate::math::rot(q_rest).transpose()
}

/// Result of [`match_single`].
#[derive(Clone, Debug)]
pub struct SingleMatch {
    /// Goal positions, one per member.
    pub goals: Vec<Vec3>,
    /// Group rotation.
    pub rotation: Mat3,
    /// Current centre of mass.
    pub center: Vec3,
    /// Moment matrix A_pq (with ellipsoid terms).
    pub moment: Mat3,
}

/// Power of two at or above `v` (1 for zero), so that dividing by it is exact.
fn pow2_scale(v: Real) -> Real {
    if v > 0.0 {
        v.log2().ceil().clamp(-1074.0, 1023.0).exp2()
    } else {
        1.0
    }
}

/// Shape matching of one free-standing group (every member carries its ellipsoid term if
/// orientations are given). Validates its input.
///
/// Any finite input computes: positions are taken relative to each set's first point, lengths
/// divided by a power of two L at or above the largest offset or radius and masses by one at
/// or above the largest mass (both exact), the match runs on numbers of order one, and the
/// results are scaled and moved back. A result beyond the range of
/// f64 is an error.
#[allow(clippy::too_many_arguments)]
pub fn match_single(
    rest: &[Vec3],
    current: &[Vec3],
    masses: &[Real],
    orient: Option<(&[Quat], &[Quat], &[Vec3])>,
    mode: Mode,
    beta: Real,
) -> Result<SingleMatch> {
    crate::error::check_group(rest, current, masses)?;
    let n = rest.len();
    crate::error::check_unit_interval("beta", beta)?;
    if let Some((q_rest, q_now, radii)) = orient {
        if q_rest.len() != n || q_now.len() != n || radii.len() != n {
            return Err(Error::new(
                "shapes: orientations, rest_orientations and radii need one row per particle",
            ));
        }
        for r in radii {
            if !(r.iter().all(|v| v.is_finite() && *v >= 0.0)) {
                return Err(Error::new("radii: must be finite and non-negative"));
            }
        }
    }
    // Each point set relative to its first point (a translation of either set changes nothing
    // but rounding), then divided by the same power of two.
    let (o_rest, o_cur) = (rest[0], current[0]);
    let rest: Vec<Vec3> = rest.iter().map(|p| p - o_rest).collect();
    let current: Vec<Vec3> = current.iter().map(|p| p - o_cur).collect();
    let amax = |v: &[Vec3]| v.iter().map(|p| p.amax()).fold(0.0, Real::max);
    let mut l = amax(&rest).max(amax(&current));
    if let Some((_, _, radii)) = orient {
        l = l.max(amax(radii));
    }
    if !l.is_finite() {
        return Err(Error::new(
            "current: the group's extent exceeds the range of f64 (rest or current positions \
             span more than 1.8e308)",
        ));
    }
    let ls = pow2_scale(l);
    let ms = pow2_scale(masses.iter().cloned().fold(0.0, Real::max));
    let rest: Vec<Vec3> = rest.iter().map(|p| p / ls).collect();
    let current: Vec<Vec3> = current.iter().map(|p| p / ls).collect();
    let masses: Vec<Real> = masses.iter().map(|m| m / ms).collect();
    let orient_s = orient.map(|(a, b, r)| (a, b, r.iter().map(|v| v / ls).collect::<Vec<_>>()));
    let out = match_scaled(
        &rest,
        &current,
        &masses,
        orient_s.as_ref().map(|(a, b, r)| (*a, *b, r.as_slice())),
        mode,
        beta,
    )?;
    let out = SingleMatch {
        goals: out.goals.iter().map(|g| o_cur + g * ls).collect(),
        rotation: out.rotation,
        center: o_cur + out.center * ls,
        moment: out.moment * (ms * ls * ls),
    };
    let finite = |v: &Vec3| v.iter().all(|c| c.is_finite());
    if !(out.goals.iter().all(finite)
        && finite(&out.center)
        && out.moment.iter().all(|c| c.is_finite()))
    {
        return Err(Error::new(
            "current: the goals or the moment matrix exceed the range of f64 for these \
             magnitudes",
        ));
    }
    Ok(out)
}

/// [`match_single`] on validated input of order one.
fn match_scaled(
    rest: &[Vec3],
    current: &[Vec3],
    masses: &[Real],
    orient: Option<(&[Quat], &[Quat], &[Vec3])>,
    mode: Mode,
    beta: Real,
) -> Result<SingleMatch> {
    let n = rest.len();
    let members: Vec<u32> = (0..n as u32).collect();
    let use_ell = vec![orient.is_some(); n];
    let (ell_rest, ell_now) = match orient {
        Some((q_rest, q_now, radii)) => {
            let er: Vec<Mat3> = (0..n)
                .map(|i| ellipsoid_moment(masses[i], &q_rest[i], &q_rest[i], &radii[i]))
                .collect();
            let en: Vec<Mat3> = (0..n)
                .map(|i| ellipsoid_moment(masses[i], &q_now[i], &q_rest[i], &radii[i]))
                .collect();
            (Some(er), Some(en))
        }
        None => (None, None),
    };
    let mut q = vec![Vec3::zeros(); n];
    let rs = rest_shape(
        &members,
        rest,
        masses,
        ell_rest.as_deref(),
        &use_ell,
        mode == Mode::Quadratic,
        &mut q,
    )?;
    let (_, apq) = moment(
        &members,
        current,
        masses,
        &q,
        ell_now.as_deref(),
        &use_ell,
        rs.mass,
    );
    let mut rot = crate::polar::polar_quat(&apq);
    let map = goal_map(
        mode,
        beta,
        &rs,
        &members,
        current,
        masses,
        &q,
        ell_now.as_deref(),
        &use_ell,
        &mut rot,
    );
    let quadratic = mode == Mode::Quadratic;
    Ok(SingleMatch {
        goals: q.iter().map(|qj| map.goal(qj, quadratic)).collect(),
        rotation: map.rotation.to_rotation_matrix().into_inner(),
        center: map.center,
        moment: apq,
    })
}
