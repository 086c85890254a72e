//! The spring-frame model of `docs/theory.md` §4, made executable and kept independent of the
//! Oriented Particles code path.
//!
//! A group is a **rigid frame** (R, t) that carries the group's rest shape: the rest offset
//! q_i = x̄_i − c̄ sits at the attachment point R q_i + t. Each member particle is tied to its
//! attachment point by a **zero-length spring** of stiffness k per unit mass. An oriented
//! particle is a solid ellipsoid of uniform density, radii (a, b, c), rest orientation R̄_i and
//! current orientation R_i; its body point y sits at x̄_i + R̄_i y at rest and at x_i + R_i y
//! now, and every mass element ρ dV is tied to the frame by its own spring. So
//!
//! ```text
//! E(R, t) = (k/2) Σ_i ∫ ρ | R (q_i + R̄_i y) + t − (x_i + R_i y) |² dV     (point: ∫ρ dV → m_i δ(y))
//! F       = k Σ_i ∫ ρ ( x_i + R_i y − R(q_i + R̄_i y) − t ) dV              (net force on the frame)
//! τ       = k Σ_i ∫ ρ  R(q_i + R̄_i y) × ( x_i + R_i y − R(q_i + R̄_i y) − t ) dV   (about t)
//! ```
//!
//! Nothing here uses the closed-form second moment (1/5) m R D R̄ᵀ or the polar decomposition:
//!
//! * the volume integrals are done by a tensor-product **Gauss rule in ellipsoidal coordinates**
//!   ([`Rule`]): y = diag(a, b, c) ρ (√(1−u²) cos φ, √(1−u²) sin φ, u) with Gauss–Legendre in ρ
//!   (weight ρ²) and in u, and the trapezoid rule in φ. Every ellipsoid becomes a cloud of
//!   weighted point springs ([`Spring`]);
//! * the frame's equilibrium ([`SpringGroup::equilibrium`]) is found by damped Newton steps on
//!   SO(3) × R³ (a rotation vector applied on the left, R ← exp([θ]×) R, plus the translation)
//!   from several starting rotations, keeping the lowest energy;
//! * [`ellipsoid_second_moment`] integrates ∫ρ (R_i y)(R̄_i y)ᵀ dV numerically, the term that
//!   `docs/theory.md` §3 derives as (1/5) m R_i D R̄_iᵀ and the paper prints as (1/5) m D R.
//!
//! [`SpringGroup::op_frame`] runs the engine's shape matching ([`crate::shape_match`]) on the
//! same group, and [`verify`] compares the two on many random groups (the `opsim verify` CLI).

use crate::error::{Error, Result};
use crate::math::{Mat3, Quat, Real, Vec3};
use crate::shape_match::{match_single, Mode};
use nalgebra::{SMatrix, SVector};

type Mat6 = SMatrix<Real, 6, 6>;
type Vec6 = SVector<Real, 6>;

// ---------------------------------------------------------------------------------------------
// Quadrature
// ---------------------------------------------------------------------------------------------

/// Gauss–Legendre nodes and weights on [−1, 1] (Newton iteration on P_n; n ≥ 1).
pub fn gauss_legendre(n: usize) -> (Vec<Real>, Vec<Real>) {
    let n = n.max(1);
    let mut x = vec![0.0; n];
    let mut w = vec![0.0; n];
    for i in 0..n.div_ceil(2) {
        let mut z = (std::f64::consts::PI * (i as Real + 0.75) / (n as Real + 0.5)).cos();
        let mut pp = 1.0;
        for _ in 0..100 {
            let (mut p1, mut p2) = (1.0, 0.0);
            for j in 1..=n {
                let p3 = p2;
                p2 = p1;
                p1 = ((2 * j - 1) as Real * z * p2 - (j - 1) as Real * p3) / j as Real;
            }
            pp = n as Real * (z * p1 - p2) / (z * z - 1.0);
            let dz = p1 / pp;
            z -= dz;
            if dz.abs() <= 1e-16 {
                break;
            }
        }
        x[i] = -z;
        x[n - 1 - i] = z;
        let wi = 2.0 / ((1.0 - z * z) * pp * pp);
        w[i] = wi;
        w[n - 1 - i] = wi;
    }
    (x, w)
}

/// Tensor-product rule over the unit ball in ellipsoidal coordinates: `radial` Gauss–Legendre
/// points in ρ ∈ [0, 1] (weight ρ²), `polar` in u = cos θ ∈ [−1, 1], `azimuthal` trapezoid
/// points in φ.
///
/// It integrates every polynomial in y of total degree ≤ [`Rule::exact_degree`] =
/// min(2·radial − 3, 2·polar − 1, azimuthal − 1) exactly. The default (3, 3, 4), 36 points, is
/// exact to degree 3; the springs' energy, force and torque integrands are of degree ≤ 2, so
/// the only error left is rounding ([`Rule::rounding_bound`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Rule {
    /// Gauss–Legendre points in the radius.
    pub radial: usize,
    /// Gauss–Legendre points in cos θ.
    pub polar: usize,
    /// Trapezoid points in φ.
    pub azimuthal: usize,
}

impl Default for Rule {
    fn default() -> Self {
        Rule {
            radial: 3,
            polar: 3,
            azimuthal: 4,
        }
    }
}

impl Rule {
    /// Validate (every count ≥ 1, at most 64).
    pub fn validate(&self) -> Result<()> {
        for (name, v) in [
            ("radial", self.radial),
            ("polar", self.polar),
            ("azimuthal", self.azimuthal),
        ] {
            if !(1..=64).contains(&v) {
                return Err(Error::new(format!(
                    "quadrature.{name}: must lie in 1..=64, got {v}"
                )));
            }
        }
        Ok(())
    }

    /// Number of points.
    pub fn len(&self) -> usize {
        self.radial * self.polar * self.azimuthal
    }

    /// Never empty (every count ≥ 1).
    pub fn is_empty(&self) -> bool {
        false
    }

    /// Highest total polynomial degree in y integrated exactly (−1: not even constants).
    pub fn exact_degree(&self) -> i64 {
        let r = 2 * self.radial as i64 - 3;
        let u = 2 * self.polar as i64 - 1;
        let p = self.azimuthal as i64 - 1;
        r.min(u).min(p)
    }

    /// Bound on the relative rounding error of a second moment integrated with this rule
    /// (a sum of `len()` terms of size ≤ m max(a², b², c²)): 8 · len · ε.
    pub fn rounding_bound(&self) -> Real {
        8.0 * self.len() as Real * Real::EPSILON
    }

    /// Points y of the unit ball and their weights as fractions of the volume (Σ = 1).
    pub fn unit_ball(&self) -> Vec<(Vec3, Real)> {
        let (xr, wr) = gauss_legendre(self.radial);
        let (xu, wu) = gauss_legendre(self.polar);
        let np = self.azimuthal;
        let vol = 4.0 * std::f64::consts::PI / 3.0;
        let mut out = Vec::with_capacity(self.len());
        for (a, &r0) in xr.iter().enumerate() {
            let rho = 0.5 * (r0 + 1.0);
            let w_rho = 0.5 * wr[a] * rho * rho;
            for (b, &u) in xu.iter().enumerate() {
                let s = (1.0 - u * u).max(0.0).sqrt();
                for c in 0..np {
                    let phi = 2.0 * std::f64::consts::PI * (c as Real + 0.5) / np as Real;
                    let w = w_rho * wu[b] * (2.0 * std::f64::consts::PI / np as Real) / vol;
                    out.push((
                        Vec3::new(rho * s * phi.cos(), rho * s * phi.sin(), rho * u),
                        w,
                    ));
                }
            }
        }
        out
    }
}

/// ∫ρ (R y)(R̄ y)ᵀ dV over a solid ellipsoid of mass `m`, radii `radii`, current orientation
/// `q` (R) and rest orientation `q_rest` (R̄), by the quadrature `rule`.
///
/// The closed form is (1/5) m R D R̄ᵀ with D = diag(a², b², c²) ([`closed_form_moment`]); the
/// form printed in [OP11] is (1/5) m D R ([`printed_moment`]).
pub fn ellipsoid_second_moment(
    m: Real,
    radii: &Vec3,
    q: &Quat,
    q_rest: &Quat,
    rule: &Rule,
) -> Mat3 {
    let r = crate::math::rot(q);
    let rb = crate::math::rot(q_rest);
    let mut out = Mat3::zeros();
    for (y0, w) in rule.unit_ball() {
        let y = y0.component_mul(radii);
        out += (m * w) * (r * y) * (rb * y).transpose();
    }
    out
}

/// (1/5) m R D R̄ᵀ, the ellipsoid term derived in `docs/theory.md` §3.
pub fn closed_form_moment(m: Real, radii: &Vec3, q: &Quat, q_rest: &Quat) -> Mat3 {
    crate::shape_match::ellipsoid_moment(m, q, q_rest, radii)
}

/// (1/5) m D R, the ellipsoid term as printed in [OP11] and its slides (R the current
/// orientation). It agrees with the derivation only for spheres or R̄ = I with R commuting with D.
pub fn printed_moment(m: Real, radii: &Vec3, q: &Quat) -> Mat3 {
    let d = Mat3::from_diagonal(&radii.component_mul(radii));
    (m / 5.0) * d * crate::math::rot(q)
}

// ---------------------------------------------------------------------------------------------
// The group of springs
// ---------------------------------------------------------------------------------------------

/// One zero-length spring between a frame point and a body point: mass weight `w` (kg), rest
/// offset `r` in the frame (attachment R r + t), current body point `p`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Spring {
    /// Mass weight (kg).
    pub w: Real,
    /// Rest offset in the frame (m).
    pub r: Vec3,
    /// Current body point (m).
    pub p: Vec3,
}

/// An oriented particle's ellipsoid.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Ellipsoid {
    /// Rest orientation R̄_i.
    pub rest_orientation: Quat,
    /// Current orientation R_i.
    pub orientation: Quat,
    /// Radii (a, b, c) in m, all > 0.
    pub radii: Vec3,
}

/// A group of springs tied to one rigid frame, as the presentation models a shape-matching group.
#[derive(Clone, Debug)]
pub struct SpringGroup {
    /// Spring stiffness k per unit mass (1/s²).
    pub k: Real,
    /// Rest positions x̄_i (m).
    pub rest: Vec<Vec3>,
    /// Rest offsets q_i = x̄_i − c̄ (m).
    pub offsets: Vec<Vec3>,
    /// Current positions x_i (m).
    pub current: Vec<Vec3>,
    /// Masses m_i (kg).
    pub masses: Vec<Real>,
    /// Ellipsoids, when the particles are oriented.
    pub ellipsoids: Option<Vec<Ellipsoid>>,
    /// Rest centre of mass c̄ (m).
    pub rest_center: Vec3,
    /// The springs: one per point particle, `rule.len()` per ellipsoid.
    pub springs: Vec<Spring>,
    /// Quadrature rule used for the ellipsoids.
    pub rule: Rule,
}

/// Sums over the springs, from which E, ∇E and the Hessian at any frame follow in O(1).
/// Current points are taken relative to their centroid `p0` (for rounding).
#[derive(Clone, Copy, Debug)]
pub struct Moments {
    /// Σ w.
    pub w: Real,
    /// Centroid of the current points Σ w p / Σ w.
    pub p0: Vec3,
    /// Σ w r.
    pub sr: Vec3,
    /// Σ w |r|².
    pub rr: Real,
    /// Σ w |p − p0|².
    pub pp: Real,
    /// Σ w (p − p0) rᵀ.
    pub pr: Mat3,
}

impl SpringGroup {
    /// Build the springs of a group. `rest`, `current`, `masses` have one row per particle;
    /// `ellipsoids` (optional) one per particle. Errors: shapes, non-finite values, negative or
    /// all-zero masses, k ≤ 0, radii ≤ 0, a bad rule.
    pub fn new(
        rest: &[Vec3],
        current: &[Vec3],
        masses: &[Real],
        ellipsoids: Option<&[Ellipsoid]>,
        k: Real,
        rule: Rule,
    ) -> Result<SpringGroup> {
        crate::error::check_group(rest, current, masses)?;
        let n = rest.len();
        if !(k > 0.0 && k.is_finite()) {
            return Err(Error::new(format!(
                "k: stiffness must be finite and > 0, got {k}"
            )));
        }
        rule.validate()?;
        if let Some(e) = ellipsoids {
            if e.len() != n {
                return Err(Error::new(format!(
                    "shapes: {n} particles but {} ellipsoids",
                    e.len()
                )));
            }
            for (i, el) in e.iter().enumerate() {
                if !el.radii.iter().all(|v| v.is_finite() && *v > 0.0) {
                    return Err(Error::new(format!(
                        "radii: row {i} is {:?}; radii must be finite and > 0",
                        el.radii.as_slice()
                    )));
                }
                let ok = el.orientation.coords.iter().all(|v| v.is_finite())
                    && el.rest_orientation.coords.iter().all(|v| v.is_finite());
                if !ok {
                    return Err(Error::new(format!("orientations: row {i} is not finite")));
                }
            }
        }
        let mtot: Real = masses.iter().sum();
        if !(mtot > 0.0 && mtot.is_finite()) {
            return Err(Error::new(
                "masses: the group's total mass must be positive and finite",
            ));
        }
        let c = rest
            .iter()
            .zip(masses)
            .fold(Vec3::zeros(), |a, (x, m)| a + *m * x)
            / mtot;
        let offsets: Vec<Vec3> = rest.iter().map(|x| x - c).collect();
        let ball = rule.unit_ball();
        let mut springs = Vec::new();
        for i in 0..n {
            match ellipsoids {
                None => springs.push(Spring {
                    w: masses[i],
                    r: offsets[i],
                    p: current[i],
                }),
                Some(e) => {
                    let rb = crate::math::rot(&e[i].rest_orientation);
                    let rc = crate::math::rot(&e[i].orientation);
                    for (y0, w) in &ball {
                        let y = y0.component_mul(&e[i].radii);
                        springs.push(Spring {
                            w: masses[i] * w,
                            r: offsets[i] + rb * y,
                            p: current[i] + rc * y,
                        });
                    }
                }
            }
        }
        Ok(SpringGroup {
            k,
            rest: rest.to_vec(),
            offsets,
            current: current.to_vec(),
            masses: masses.to_vec(),
            ellipsoids: ellipsoids.map(|e| e.to_vec()),
            rest_center: c,
            springs,
            rule,
        })
    }

    /// Total mass (kg).
    pub fn mass(&self) -> Real {
        self.masses.iter().sum()
    }

    /// Spring energy (J) of the frame (R, t), summed spring by spring: never negative.
    pub fn energy(&self, r: &Mat3, t: &Vec3) -> Real {
        0.5 * self.k
            * self
                .springs
                .iter()
                .map(|s| s.w * (r * s.r + t - s.p).norm_squared())
                .sum::<Real>()
    }

    /// Net force (N) of the springs on the frame (R, t).
    pub fn force(&self, r: &Mat3, t: &Vec3) -> Vec3 {
        self.springs
            .iter()
            .fold(Vec3::zeros(), |a, s| a + s.w * (s.p - r * s.r - t))
            * self.k
    }

    /// Net torque (N m) of the springs on the frame (R, t), about the frame origin t (where the
    /// rest centre of mass is attached). Where the net force vanishes it is the torque about any
    /// point.
    pub fn torque(&self, r: &Mat3, t: &Vec3) -> Vec3 {
        self.springs.iter().fold(Vec3::zeros(), |a, s| {
            let arm = r * s.r;
            a + s.w * arm.cross(&(s.p - arm - t))
        }) * self.k
    }

    /// Attachment points R q_i + t of the particles (the goal positions of a frame).
    pub fn attachments(&self, r: &Mat3, t: &Vec3) -> Vec<Vec3> {
        self.offsets.iter().map(|q| r * q + t).collect()
    }

    /// Sums over the springs ([`Moments`]).
    pub fn moments(&self) -> Moments {
        let w: Real = self.springs.iter().map(|s| s.w).sum();
        let p0 = self
            .springs
            .iter()
            .fold(Vec3::zeros(), |a, s| a + s.w * s.p)
            / w;
        let mut m = Moments {
            w,
            p0,
            sr: Vec3::zeros(),
            rr: 0.0,
            pp: 0.0,
            pr: Mat3::zeros(),
        };
        for s in &self.springs {
            let p = s.p - p0;
            m.sr += s.w * s.r;
            m.rr += s.w * s.r.norm_squared();
            m.pp += s.w * p.norm_squared();
            m.pr += s.w * p * s.r.transpose();
        }
        m
    }

    /// Length scales (m): the root-mean-square rest radius L_r = sqrt(Σ w |r|² / Σ w) and
    /// current radius L_c = sqrt(Σ w |p − p̄|² / Σ w), ellipsoid volumes included.
    pub fn length_scales(&self) -> (Real, Real) {
        let m = self.moments();
        ((m.rr / m.w).sqrt(), (m.pp / m.w).sqrt())
    }

    /// L = L_r + L_c (m). With the frame at the centre of mass, each spring is at most
    /// |r| + |p − p̄| long, so k M L bounds Σ |f| (Cauchy–Schwarz) and k M L_r L bounds Σ |τ|:
    /// these are the force and torque scales of [`check_group`].
    pub fn length_scale(&self) -> Real {
        let (a, b) = self.length_scales();
        a + b
    }

    /// The frame OP computes for this group: centre c, rotation R (polar factor of A_pq with
    /// the ellipsoid terms) and goals g_i = R q_i + c, from [`crate::shape_match::match_single`].
    pub fn op_frame(&self) -> Result<(Vec3, Mat3, Vec<Vec3>)> {
        let orient = self.ellipsoids.as_ref().map(|e| {
            (
                e.iter().map(|x| x.rest_orientation).collect::<Vec<_>>(),
                e.iter().map(|x| x.orientation).collect::<Vec<_>>(),
                e.iter().map(|x| x.radii).collect::<Vec<_>>(),
            )
        });
        let sm = match_single(
            &self.rest,
            &self.current,
            &self.masses,
            orient
                .as_ref()
                .map(|(a, b, c)| (a.as_slice(), b.as_slice(), c.as_slice())),
            Mode::Rigid,
            0.0,
        )?;
        Ok((sm.center, sm.rotation, sm.goals))
    }

    /// The frame's equilibrium, by Newton's method on SO(3) × R³ from several starts
    /// ([`EquilibriumOptions`]); no polar decomposition is involved.
    pub fn equilibrium(&self, opts: &EquilibriumOptions) -> Equilibrium {
        let m = self.moments();
        let k = self.k;
        let len2 = (m.rr / m.w).max(m.pp / m.w).max(Real::MIN_POSITIVE);
        let escale = k * m.w * len2;
        // Energy, gradient and Hessian at (R, t'), t' = t − p0, from the moments.
        let eval = |r: &Mat3, t: &Vec3| -> Real {
            let u = r * m.sr;
            let e = m.rr + m.w * t.norm_squared() + m.pp + 2.0 * t.dot(&u)
                - 2.0 * (r.transpose() * m.pr).trace();
            0.5 * k * e
        };
        let grad_hess = |r: &Mat3, t: &Vec3| -> (Vec6, Mat6) {
            let u = r * m.sr;
            let y = m.pr * r.transpose(); // Σ w p' (R r)ᵀ
            let g_t = k * (m.w * t + u);
            let skew = y - y.transpose(); // Σ w (p' ρᵀ − ρ p'ᵀ)
            let cross_p = Vec3::new(skew[(2, 1)], skew[(0, 2)], skew[(1, 0)]); // Σ w ρ × p'
            let g_th = -k * (cross_p - u.cross(t));
            let sym_y = 0.5 * (y + y.transpose());
            let sym_tu = 0.5 * (t * u.transpose() + u * t.transpose());
            let h_thth = k * (Mat3::identity() * (y.trace() - t.dot(&u)) - sym_y + sym_tu);
            let h_tth = -k * u.cross_matrix(); // δtᵀ H δθ
            let mut h = Mat6::zeros();
            h.fixed_view_mut::<3, 3>(0, 0).copy_from(&h_thth);
            h.fixed_view_mut::<3, 3>(3, 3)
                .copy_from(&(Mat3::identity() * (k * m.w)));
            h.fixed_view_mut::<3, 3>(3, 0).copy_from(&h_tth);
            h.fixed_view_mut::<3, 3>(0, 3).copy_from(&h_tth.transpose());
            let mut g = Vec6::zeros();
            g.fixed_rows_mut::<3>(0).copy_from(&g_th);
            g.fixed_rows_mut::<3>(3).copy_from(&g_t);
            (g, h)
        };
        let gscale = Vec6::from([
            escale,
            escale,
            escale,
            escale / len2.sqrt(),
            escale / len2.sqrt(),
            escale / len2.sqrt(),
        ]);
        let starts = starting_rotations(opts.random_starts, opts.seed);
        let mut best: Option<Equilibrium> = None;
        let mut total_iter = 0;
        for r0 in &starts {
            let mut r = *r0;
            let mut t = -(r * m.sr) / m.w; // optimal t' for this R (zero net force)
            let mut e = eval(&r, &t);
            let mut iters = 0;
            for it in 0..opts.max_iterations {
                iters = it + 1;
                let (g, h) = grad_hess(&r, &t);
                let gn = g.component_div(&gscale).norm();
                if gn < opts.gradient_tol {
                    break;
                }
                // Damped Newton: Levenberg–Marquardt shift until the model is convex.
                let hn = h.norm();
                let mut mu = 0.0;
                let step = loop {
                    let hs = h + Mat6::identity() * mu;
                    if let Some(ch) = hs.cholesky() {
                        break ch.solve(&(-g));
                    }
                    mu = if mu == 0.0 { 1e-8 * hn } else { mu * 10.0 };
                };
                // Backtracking on the energy, accepting a step that lowers the gradient where
                // energy differences are below rounding.
                let mut a = 1.0;
                let mut accepted = false;
                for _ in 0..40 {
                    let th = step.fixed_rows::<3>(0) * a;
                    let rn = rotation_exp(&th) * r;
                    let tn = t + step.fixed_rows::<3>(3) * a;
                    let en = eval(&rn, &tn);
                    let ok = en < e - 1e-4 * a * (-g.dot(&step)).max(0.0)
                        || (en <= e + 64.0 * Real::EPSILON * escale && {
                            let (g2, _) = grad_hess(&rn, &tn);
                            g2.component_div(&gscale).norm() < gn
                        });
                    if ok {
                        r = rn;
                        t = tn;
                        e = en;
                        accepted = true;
                        break;
                    }
                    a *= 0.5;
                }
                // Re-orthonormalise (the products of exponentials drift by rounding).
                r = orthonormalize(&r);
                let stepn = step.fixed_rows::<3>(0).norm() * a
                    + step.fixed_rows::<3>(3).norm() * a / len2.sqrt();
                if !accepted || stepn < opts.step_tol {
                    break;
                }
            }
            total_iter += iters;
            let (g, h) = grad_hess(&r, &t);
            let tt = t + m.p0;
            let energy = self.energy(&r, &tt);
            let cand = Equilibrium {
                rotation: r,
                translation: tt,
                energy,
                gradient: g.component_div(&gscale).norm(),
                iterations: 0,
                starts: starts.len(),
                curvature: reduced_curvature(&h, k * m.w, escale),
            };
            let better = match &best {
                None => true,
                Some(b) => {
                    cand.energy < b.energy - 1e-13 * escale
                        || (cand.energy <= b.energy + 1e-13 * escale && cand.gradient < b.gradient)
                }
            };
            if better {
                best = Some(cand);
            }
        }
        let mut b = best.expect("at least one start");
        b.iterations = total_iter;
        b
    }
}

/// Options of [`SpringGroup::equilibrium`].
#[derive(Clone, Copy, Debug)]
pub struct EquilibriumOptions {
    /// Random starting rotations in addition to the identity and the three half-turns.
    pub random_starts: usize,
    /// Seed of the random starts.
    pub seed: u64,
    /// Newton iterations per start.
    pub max_iterations: usize,
    /// Stop when the gradient relative to the energy scale is below this.
    pub gradient_tol: Real,
    /// Stop when the step (radians + translation / L) is below this.
    pub step_tol: Real,
}

impl Default for EquilibriumOptions {
    fn default() -> Self {
        EquilibriumOptions {
            random_starts: 2,
            seed: 0x5eed,
            max_iterations: 100,
            gradient_tol: 1e-15,
            step_tol: 1e-15,
        }
    }
}

/// The frame equilibrium found by [`SpringGroup::equilibrium`].
#[derive(Clone, Copy, Debug)]
pub struct Equilibrium {
    /// Frame rotation R.
    pub rotation: Mat3,
    /// Frame translation t (m).
    pub translation: Vec3,
    /// Spring energy at the equilibrium (J).
    pub energy: Real,
    /// Relative norm of the gradient (net torque and force) left at the end.
    pub gradient: Real,
    /// Newton iterations, all starts together.
    pub iterations: usize,
    /// Number of starts.
    pub starts: usize,
    /// Eigenvalues (ascending) of the rotational Hessian with t eliminated, relative to
    /// k M L²: how sharply the energy rises when the frame turns. A zero smallest value means
    /// the rotation is not unique (a collinear group without orientation).
    pub curvature: [Real; 3],
}

impl Equilibrium {
    /// The rotation is unique: the smallest curvature is above `tol` times the largest.
    pub fn unique(&self, tol: Real) -> bool {
        self.curvature[0] > tol * self.curvature[2].abs().max(Real::MIN_POSITIVE)
    }
}

fn reduced_curvature(h: &Mat6, kw: Real, escale: Real) -> [Real; 3] {
    let hth = h.fixed_view::<3, 3>(0, 0).into_owned();
    let c = h.fixed_view::<3, 3>(0, 3).into_owned();
    let s = hth - c * c.transpose() / kw;
    let s = 0.5 * (s + s.transpose());
    let mut ev: Vec<Real> = s
        .symmetric_eigenvalues()
        .iter()
        .map(|v| v / escale)
        .collect();
    ev.sort_by(|a, b| a.partial_cmp(b).unwrap());
    [ev[0], ev[1], ev[2]]
}

/// exp([θ]×): rotation by |θ| about θ/|θ| (Rodrigues).
pub fn rotation_exp(th: &SVector<Real, 3>) -> Mat3 {
    let a = th.norm();
    if a < 1e-300 {
        return Mat3::identity();
    }
    let k = (th / a).cross_matrix();
    Mat3::identity() + a.sin() * k + (1.0 - a.cos()) * k * k
}

fn orthonormalize(r: &Mat3) -> Mat3 {
    // One Newton step of the polar iteration R ← (R + R⁻ᵀ)/2 would also do; Gram–Schmidt keeps
    // it independent of any polar code.
    let c0 = r.column(0).normalize();
    let c1 = (r.column(1) - c0 * c0.dot(&r.column(1))).normalize();
    let c2 = c0.cross(&c1);
    Mat3::from_columns(&[c0, c1, c2])
}

fn starting_rotations(random: usize, seed: u64) -> Vec<Mat3> {
    let mut v = vec![
        Mat3::identity(),
        Mat3::from_diagonal(&Vec3::new(1.0, -1.0, -1.0)),
        Mat3::from_diagonal(&Vec3::new(-1.0, 1.0, -1.0)),
        Mat3::from_diagonal(&Vec3::new(-1.0, -1.0, 1.0)),
    ];
    let mut rng = SplitMix64::new(seed);
    for _ in 0..random {
        v.push(crate::math::rot(&rng.quat()));
    }
    v
}

// ---------------------------------------------------------------------------------------------
// Random groups and the verification table
// ---------------------------------------------------------------------------------------------

/// Small deterministic generator (SplitMix64) for the verification groups.
#[derive(Clone, Debug)]
pub struct SplitMix64(u64);

impl SplitMix64 {
    /// Generator from a seed.
    pub fn new(seed: u64) -> SplitMix64 {
        SplitMix64(seed)
    }
    /// Next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// Uniform in [0, 1).
    pub fn uniform(&mut self) -> Real {
        (self.next_u64() >> 11) as Real / (1u64 << 53) as Real
    }
    /// Uniform in [a, b).
    pub fn range(&mut self, a: Real, b: Real) -> Real {
        a + (b - a) * self.uniform()
    }
    /// Standard normal (Box–Muller).
    pub fn normal(&mut self) -> Real {
        let u1 = self.uniform().max(1e-300);
        let u2 = self.uniform();
        (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
    }
    /// Vector of independent uniforms in [−s, s).
    pub fn vec(&mut self, s: Real) -> Vec3 {
        Vec3::new(self.range(-s, s), self.range(-s, s), self.range(-s, s))
    }
    /// Uniformly distributed rotation.
    pub fn quat(&mut self) -> Quat {
        let q =
            nalgebra::Quaternion::new(self.normal(), self.normal(), self.normal(), self.normal());
        Quat::from_quaternion(q)
    }
}
