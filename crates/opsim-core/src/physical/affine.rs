//! Affine terms of the physical solver: a volume (bulk) stiffness and surface completion.
//!
//! The spring-frame energy of [`super`] is, for a uniform small strain ε of the
//! lattice interior, (k/2) J |ε|² per group: linear elasticity with λ = 0, i.e. Poisson's ratio
//! ν = 0 (`docs/theory.md` §6). Two things need more than springs: a non-zero ν, and the groups at
//! a free surface, which have lost members (a smaller second moment Q_k = Σ m q qᵀ than the
//! interior J I) and soften the body. Both are written here with the **linear fit** of each
//! group,
//!
//! ```text
//! F_k = Σ_{j∈k} x_j b_jᵀ,        Σ_j b_j = 0,   Σ_j x̄_j b_jᵀ = I,
//! ```
//!
//! a 3×3 deformation gradient that is linear in the positions and exact for affine motions
//! (the weights b_j come from the caller: b_j = m_j Q_k⁻¹ q_j gives the least-squares fit about
//! the group's centroid; a one-sided quadratic fit evaluated at the centre particle gives the
//! gradient there). Each term is one constraint of projective dynamics [PD14]:
//!
//! ```text
//! rotation term:  E_t = ½ tr((F − R_k) N (F − R_k)ᵀ),  R_k the frame rotation of group k
//! volume term:    E_t = (w/2) ‖F − T‖²,  T = F − s R,  s = (tr S − 3)/3,  F = R S (polar)
//! ```
//!
//! N is a symmetric positive semi-definite metric (kg m² / s², e.g. k (J I − Q_k) for the
//! second moment a surface group is missing); for the volume term, T is the closest matrix to F
//! whose singular values sum to 3 (same singular vectors, each σ_i lowered by s; von Neumann's
//! trace inequality makes this the exact projection onto that unitarily invariant set), so
//! E_t = (3w/2) s² ≈ (w/6) (tr ε)² at small strain: with w = 3 λ V the term adds the bulk
//! energy (λ/2)(tr ε)² V of a cell of volume V. Rotations drop out of both terms.
//!
//! **Solver.** With the projections (R, T) fixed, every term is a quadratic in x whose Hessian
//! b_iᵀ N b_j I₃ does not depend on the state, so the direct global step keeps one constant
//! matrix (factored once) and the local–global iteration still never raises the objective:
//! the local step (the projections) and the global step (the linear solve) are each exact
//! minimisations. The projections are warm-started rotation extractions [POLAR16].
//! The terms couple the members of a group, so Jacobi and Gauss–Seidel steps (which move one
//! particle against fixed frames) do not apply: while terms are set, the physical solver uses
//! the direct global step.
//!
//! Gradient of a term with respect to a member: ∂E_t/∂x_i = (F N − P) b_i with P = R N
//! (rotation) or w T (volume), the form in which the terms enter the solver's residual and
//! right-hand side.
//!
//! The terms use the rest shape at the time they are set (plastic creep of the rest shape does
//! not update them).
//!
//! * [PD14] Bouaziz, Martin, Liu, Kavan, Pauly. Projective dynamics. SIGGRAPH 2014.
//! * [POLAR16] Müller, Bender, Chentanez, Macklin. A robust method to extract the rotational
//!   part of deformations. MIG 2016.

use crate::error::{Error, Result};
use crate::math::{rot, Mat3, Quat, Real, Vec3};
use crate::polar::best_rotation;
use crate::state::{Groups, Particles};
use rayon::prelude::*;

const PAR_MIN: usize = 64;

/// Kind of an affine term.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum AffineKind {
    /// ½ tr((F − R) N (F − R)ᵀ) with R the best rotation for F N.
    Rotation,
    /// ½ tr((F − R) N (F − R)ᵀ) with the term's own best rotation R = argmax tr(Rᵀ F N)
    /// (for a rank-deficient N this resists only the stretch along N's range).
    FreeRotation,
    /// (w/2) ‖F − T‖², T = F − ((tr S − 3)/3) R: volume change only.
    Volume,
    /// ½ tr(F N Fᵀ) with target zero; only built internally, for the quadratic goal mode's
    /// second-order part ([`super::modes`]).
    Null,
}

impl AffineKind {
    /// Parse "rotation" or "volume".
    pub fn parse(s: &str) -> Result<AffineKind> {
        match s {
            "rotation" => Ok(AffineKind::Rotation),
            "free-rotation" => Ok(AffineKind::FreeRotation),
            "volume" => Ok(AffineKind::Volume),
            _ => Err(Error::new(format!(
                "kind: unknown affine term {s:?}; expected 'rotation', 'free-rotation' or 'volume'"
            ))),
        }
    }
}

/// One term as given by the caller. Rotation terms share their group's frame rotation R_k,
/// which then maximises tr(Rᵀ (k A_pq + Σ_t F_t N_t)): the frame's equilibrium for springs and
/// terms together (a rank-deficient N, e.g. the missing normal moment of a surface group,
/// would otherwise let a term-local rotation absorb the shear it is there to resist).
#[derive(Clone, Debug)]
pub struct AffineTerm {
    /// Group whose members enter the fit.
    pub group: usize,
    /// Kind.
    pub kind: AffineKind,
    /// Metric N (rotation term) or w I (volume term); symmetric positive semi-definite.
    pub metric: Mat3,
    /// Fit weights b_j, one per member of the group, in the group's member order.
    pub b: Vec<Vec3>,
}

/// The affine terms of a world, with their projections for the current state.
#[derive(Clone, Debug, Default)]
pub struct Affine {
    /// Changes whenever the terms change (part of the direct solver's cache key).
    pub(crate) version: u64,
    group: Vec<u32>,
    kind: Vec<AffineKind>,
    metric: Vec<Mat3>,
    b_off: Vec<usize>,
    b: Vec<Vec3>,
    /// Group → its rotation terms, compressed rows (they share the group's frame rotation).
    gt_off: Vec<usize>,
    gt: Vec<u32>,
    /// Particle → (term, slot into `b`), compressed rows.
    pt_off: Vec<usize>,
    pt: Vec<(u32, u32)>,
    /// Current fit F, pinned part of the fit, P (= R N or w T), energy, warm-start rotation.
    f: Vec<Mat3>,
    f_pin: Vec<Mat3>,
    p: Vec<Mat3>,
    /// F N − P (gradient) and P − F_pin N (right-hand side), once per term and projection.
    grad_m: Vec<Mat3>,
    rhs_m: Vec<Mat3>,
    e: Vec<Real>,
    q: Vec<Quat>,
    /// Residual Δ = F − target and the rotation R the term used, at the last projection.
    res: Vec<Mat3>,
    rt: Vec<Mat3>,
    /// Rayleigh dashpot of a damped step: β = a₁/h (0: off) and every term's residual at
    /// the start of the step in its frame, Δ̂_n = R_nᵀ Δ_n ([`Affine::begin_damping`]).
    beta: Real,
    dhat: Vec<Mat3>,
}

impl Affine {
    /// Extend the index rows to `np` particles and `ng` groups (bodies added after the terms
    /// were set have no terms).
    pub(crate) fn grow(&mut self, np: usize, ng: usize) {
        if self.pt_off.is_empty() {
            return;
        }
        let last = *self.pt_off.last().unwrap_or(&0);
        self.pt_off.resize(np + 1, last);
        let last = *self.gt_off.last().unwrap_or(&0);
        self.gt_off.resize(ng + 1, last);
    }

    /// Any term set.
    pub fn is_active(&self) -> bool {
        !self.group.is_empty()
    }

    /// Number of terms.
    pub fn len(&self) -> usize {
        self.group.len()
    }

    /// No terms.
    pub fn is_empty(&self) -> bool {
        self.group.is_empty()
    }

    /// Replace all terms. Checks: group index, one weight per member, Σ b = 0 and
    /// Σ x̄ bᵀ = I on the rest positions (a fit that reproduces translations and affine
    /// motions), a symmetric positive semi-definite metric.
    pub fn set(
        &mut self,
        groups: &Groups,
        particles: &Particles,
        terms: Vec<AffineTerm>,
    ) -> Result<()> {
        self.set_with_internal(groups, particles, terms, Vec::new())
    }

    /// [`Affine::set`] with `internal` terms appended after the checked ones: built by the
    /// solver itself from a group's exact fit ([`super::modes`]), so exempt from the checks
    /// (their metrics are negative semi-definite: they remove part of the springs' energy).
    pub(crate) fn set_with_internal(
        &mut self,
        groups: &Groups,
        particles: &Particles,
        terms: Vec<AffineTerm>,
        internal: Vec<AffineTerm>,
    ) -> Result<()> {
        let np = particles.x.len();
        let mut out = Affine {
            version: self.version.wrapping_add(1),
            ..Default::default()
        };
        out.b_off.push(0);
        for (t, term) in terms.into_iter().enumerate() {
            if term.group >= groups.len() {
                return Err(Error::new(format!(
                    "terms[{t}]: group {} outside 0..{}",
                    term.group,
                    groups.len()
                )));
            }
            let r = groups.range(term.group);
            if term.b.len() != r.len() {
                return Err(Error::new(format!(
                    "terms[{t}]: expected {} fit weights (one per member of group {}), got {}",
                    r.len(),
                    term.group,
                    term.b.len()
                )));
            }
            let m = term.metric;
            if !m.iter().all(|v| v.is_finite()) || (m - m.transpose()).norm() > 1e-9 * m.norm() {
                return Err(Error::new(format!(
                    "terms[{t}]: metric must be finite and symmetric"
                )));
            }
            let ev = m.symmetric_eigenvalues();
            if ev.min() < -1e-9 * ev.abs().max() {
                return Err(Error::new(format!(
                    "terms[{t}]: metric must be positive semi-definite (eigenvalues {:?})",
                    ev.as_slice()
                )));
            }
            let mut sb = Vec3::zeros();
            let mut fit = Mat3::zeros();
            let mut scale: Real = 0.0;
            for (j, mm) in r.clone().enumerate() {
                let i = groups.members[mm] as usize;
                sb += term.b[j];
                fit += particles.x_rest[i] * term.b[j].transpose();
                scale = scale.max(term.b[j].norm());
            }
            // Σ b = 0 (translations) relative to the size of the weights; Σ x̄ bᵀ = I.
            let ext = r
                .clone()
                .map(|mm| groups.q[mm].norm())
                .fold(0.0, Real::max)
                .max(Real::MIN_POSITIVE);
            if sb.norm() * ext > 1e-8 * (1.0 + scale * ext)
                || (fit - Mat3::identity()).norm() > 1e-6
            {
                return Err(Error::new(format!(
                    "terms[{t}]: fit weights must satisfy Σ b = 0 and Σ x̄ bᵀ = I on the rest \
                     positions of group {} (|Σ b| = {:.3e}, |Σ x̄ bᵀ − I| = {:.3e})",
                    term.group,
                    sb.norm(),
                    (fit - Mat3::identity()).norm()
                )));
            }
            out.push(&term);
        }
        for term in &internal {
            out.push(term);
        }
        let nt = out.group.len();
        // Particle → (term, slot).
        let mut count = vec![0usize; np + 1];
        for t in 0..nt {
            for mm in groups.range(out.group[t] as usize) {
                count[groups.members[mm] as usize + 1] += 1;
            }
        }
        for i in 0..np {
            count[i + 1] += count[i];
        }
        let mut fill = count.clone();
        out.pt = vec![(0, 0); count[np]];
        for t in 0..nt {
            for (j, mm) in groups.range(out.group[t] as usize).enumerate() {
                let i = groups.members[mm] as usize;
                out.pt[fill[i]] = (t as u32, (out.b_off[t] + j) as u32);
                fill[i] += 1;
            }
        }
        out.pt_off = count;
        let ng = groups.len();
        let mut gc = vec![0usize; ng + 1];
        for t in 0..nt {
            if out.kind[t] == AffineKind::Rotation {
                gc[out.group[t] as usize + 1] += 1;
            }
        }
        for k in 0..ng {
            gc[k + 1] += gc[k];
        }
        let mut gfill = gc.clone();
        out.gt = vec![0; gc[ng]];
        for t in 0..nt {
            if out.kind[t] == AffineKind::Rotation {
                let k = out.group[t] as usize;
                out.gt[gfill[k]] = t as u32;
                gfill[k] += 1;
            }
        }
        out.gt_off = gc;
        out.f = vec![Mat3::identity(); nt];
        out.f_pin = vec![Mat3::zeros(); nt];
        out.p = vec![Mat3::zeros(); nt];
        out.grad_m = vec![Mat3::zeros(); nt];
        out.rhs_m = vec![Mat3::zeros(); nt];
        out.e = vec![0.0; nt];
        out.q = vec![Quat::identity(); nt];
        out.res = vec![Mat3::zeros(); nt];
        out.rt = vec![Mat3::identity(); nt];
        *self = out;
        Ok(())
    }

    fn push(&mut self, term: &AffineTerm) {
        self.group.push(term.group as u32);
        self.kind.push(term.kind);
        self.metric.push(term.metric);
        self.b.extend_from_slice(&term.b);
        self.b_off.push(self.b.len());
    }

    /// Σ F_t N_t / k over the rotation terms of group `k` (stiffness `kk`): what the terms add
    /// to the group's moment matrix, so that the frame rotation minimises springs and terms
    /// together (maximises tr(Rᵀ(k A_pq + Σ F N))).
    #[inline]
    pub(crate) fn frame_extra(
        &self,
        offsets: &[usize],
        members: &[u32],
        k: usize,
        x: &[Vec3],
        kk: Real,
    ) -> Mat3 {
        let mut a = Mat3::zeros();
        if self.gt_off.is_empty() {
            return a;
        }
        for &t in &self.gt[self.gt_off[k]..self.gt_off[k + 1]] {
            let t = t as usize;
            let mut f = Mat3::zeros();
            let g = self.group[t] as usize;
            for (j, mm) in (offsets[g]..offsets[g + 1]).enumerate() {
                f += x[members[mm] as usize] * self.b[self.b_off[t] + j].transpose();
            }
            if self.beta > 0.0 {
                // Term and dashpot, ½ tr(ΔNΔᵀ) + (β/2) tr((F − R G) N (F − R G)ᵀ) with
                // G = I + Δ̂_n, are linear in R through tr(Rᵀ F N (I + β Gᵀ)).
                let gm = Mat3::identity() + self.dhat[t];
                a += f * self.metric[t] * (Mat3::identity() + self.beta * gm.transpose());
            } else {
                a += f * self.metric[t];
            }
        }
        a / kk
    }

    /// Local step: fits and projections of every term for positions `x`; rotation terms take
    /// the frame rotation `rots` of their group (computed with [`Affine::frame_extra`]).
    pub(crate) fn project(&mut self, groups: &Groups, particles: &Particles, rots: &[Mat3]) {
        let (gr, kind, metric, b_off, b) =
            (&self.group, &self.kind, &self.metric, &self.b_off, &self.b);
        let (beta, dhat) = (self.beta, &self.dhat);
        let x = &particles.x;
        let pinned = &particles.pinned;
        self.f
            .par_iter_mut()
            .zip(self.f_pin.par_iter_mut())
            .zip(self.p.par_iter_mut())
            .zip(self.e.par_iter_mut())
            .zip(self.q.par_iter_mut())
            .zip(self.grad_m.par_iter_mut())
            .zip(self.rhs_m.par_iter_mut())
            .zip(self.res.par_iter_mut())
            .zip(self.rt.par_iter_mut())
            .enumerate()
            .with_min_len(PAR_MIN)
            .for_each(|(t, ((((((((f, fp), p), e), q), gm), rm), dres), drt))| {
                let mut ff = Mat3::zeros();
                let mut fpin = Mat3::zeros();
                for (j, mm) in groups.range(gr[t] as usize).enumerate() {
                    let i = groups.members[mm] as usize;
                    let c = x[i] * b[b_off[t] + j].transpose();
                    ff += c;
                    if pinned[i] {
                        fpin += c;
                    }
                }
                let n = metric[t];
                match kind[t] {
                    AffineKind::Rotation => {
                        // The group's own frame: virtual members tied to it by springs. A
                        // term-local rotation would absorb the shear of a rank-deficient N.
                        let r = rots[gr[t] as usize];
                        *p = r * n;
                        let d = ff - r;
                        *e = 0.5 * (d * n * d.transpose()).trace();
                        *dres = d;
                        *drt = r;
                    }
                    AffineKind::FreeRotation => {
                        best_rotation(&(ff * n), q);
                        let r = rot(q);
                        *p = r * n;
                        let d = ff - r;
                        *e = 0.5 * (d * n * d.transpose()).trace();
                        *dres = d;
                        *drt = r;
                    }
                    AffineKind::Volume => {
                        best_rotation(&ff, q);
                        let r = rot(q);
                        let s = ((r.transpose() * ff).trace() - 3.0) / 3.0;
                        let target = ff - s * r;
                        *p = n * target;
                        *e = 0.5 * n[(0, 0)] * 3.0 * s * s;
                        *dres = s * r;
                        *drt = r;
                    }
                    AffineKind::Null => {
                        *p = Mat3::zeros();
                        *e = 0.5 * (ff * n * ff.transpose()).trace();
                        *dres = ff;
                        *drt = rots[gr[t] as usize];
                    }
                }
                if beta > 0.0 {
                    // Dashpot (β/2) tr(D N Dᵀ) on the residual's change in the term's frame,
                    // D = Δ − R Δ̂_n: the gradient (1 + β) F N − [(1 + β) P + β R Δ̂_n N].
                    let dd = *dres - *drt * dhat[t];
                    *e += 0.5 * beta * (dd * n * dd.transpose()).trace();
                    *p = (1.0 + beta) * *p + beta * *drt * dhat[t] * n;
                    let ns = (1.0 + beta) * n;
                    *gm = ff * ns - *p;
                    *rm = *p - fpin * ns;
                } else {
                    *gm = ff * n - *p;
                    *rm = *p - fpin * n;
                }
                *f = ff;
                *fp = fpin;
            });
    }

    /// Start a Rayleigh-damped step (β = a₁/h): every term's residual at the last projection
    /// (which must be at x_n) in its frame becomes the dashpot's reference Δ̂_n = R_nᵀ Δ_n, and
    /// the terms' Hessian scales by 1 + β.
    pub(crate) fn begin_damping(&mut self, beta: Real) {
        self.dhat = self
            .res
            .iter()
            .zip(&self.rt)
            .map(|(d, r)| r.transpose() * d)
            .collect();
        self.beta = beta;
    }

    /// End a damped step.
    pub(crate) fn end_damping(&mut self) {
        self.beta = 0.0;
    }

    /// β of the damped step (0 outside one): part of the direct solver's cache key.
    pub(crate) fn damping_beta(&self) -> Real {
        self.beta
    }

    /// 1 + β in a damped step (the Hessian's scale), else 1.
    #[inline]
    fn hess_scale(&self) -> Real {
        if self.beta > 0.0 {
            1.0 + self.beta
        } else {
            1.0
        }
    }

    /// Σ of the term energies (J) at the last projection, in a fixed order.
    pub(crate) fn energy(&self) -> Real {
        self.e.iter().sum()
    }

    /// ∂E/∂x_i = Σ_t (F_t N_t − P_t) b_i at the last projection.
    #[inline]
    pub(crate) fn gradient(&self, i: usize) -> Vec3 {
        if self.pt_off.is_empty() {
            return Vec3::zeros();
        }
        let mut g = Vec3::zeros();
        for &(t, s) in &self.pt[self.pt_off[i]..self.pt_off[i + 1]] {
            g += self.grad_m[t as usize] * self.b[s as usize];
        }
        g
    }

    /// Right-hand side of the direct global step for a free particle:
    /// Σ_t (P_t − F_t^pinned N_t) b_i (the pinned members' share of the fit moves to the
    /// right-hand side).
    #[inline]
    pub(crate) fn rhs(&self, i: usize) -> Vec3 {
        if self.pt_off.is_empty() {
            return Vec3::zeros();
        }
        let mut r = Vec3::zeros();
        for &(t, s) in &self.pt[self.pt_off[i]..self.pt_off[i + 1]] {
            r += self.rhs_m[t as usize] * self.b[s as usize];
        }
        r
    }

    /// Diagonal of the terms' Hessian for particle i: Σ_t b_iᵀ N_t b_i.
    #[inline]
    pub(crate) fn diag(&self, i: usize) -> Real {
        if self.pt_off.is_empty() {
            return 0.0;
        }
        let d: Real = self.pt[self.pt_off[i]..self.pt_off[i + 1]]
            .iter()
            .map(|&(t, s)| {
                let bi = self.b[s as usize];
                bi.dot(&(self.metric[t as usize] * bi))
            })
            .sum();
        if self.beta > 0.0 {
            d * self.hess_scale()
        } else {
            d
        }
    }

    /// Off-diagonal Hessian entries b_aᵀ N b_b of every term, for members a ≠ b (calls
    /// `add(particle_a, particle_b, value)` for both orders).
    pub(crate) fn for_each_pair(&self, groups: &Groups, mut add: impl FnMut(usize, usize, Real)) {
        let scale = self.hess_scale();
        for t in 0..self.group.len() {
            let r = groups.range(self.group[t] as usize);
            let n = if self.beta > 0.0 {
                scale * self.metric[t]
            } else {
                self.metric[t]
            };
            for (ja, ma) in r.clone().enumerate() {
                let nb = n * self.b[self.b_off[t] + ja];
                let ia = groups.members[ma] as usize;
                for (jb, mb) in r.clone().enumerate() {
                    if ja != jb {
                        add(
                            ia,
                            groups.members[mb] as usize,
                            self.b[self.b_off[t] + jb].dot(&nb),
                        );
                    }
                }
            }
        }
    }

    /// Energy of every term (J) at the last projection.
    pub fn energies(&self) -> &[Real] {
        &self.e
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kind_parse() {
        assert_eq!(AffineKind::parse("volume").unwrap(), AffineKind::Volume);
        assert!(AffineKind::parse("bulk").is_err());
    }
}
