//! The linear and quadratic goal modes as energies of the physical solver.
//!
//! Shape Matching's linear and quadratic modes [SM05 §4.2–4.3] blend the rigid goal with the
//! best linear (or quadratic) fit of the group: g_i = β (Ã q̃_i + c) + (1 − β)(R q_i + c), with
//! Ã = (Σ m (x − c) q̃ᵀ)(Σ m q̃ q̃ᵀ)⁻¹ and q̃ = q (linear) or (q, q2(q) − μ) (quadratic, the nine
//! monomials centred on their mass-weighted mean μ). These goals point down an energy too:
//!
//! ```text
//! E_β = β E_fit + (1 − β) E_rigid,   E_fit = (k/2) min_Ã Σ m |x − c − Ã q̃|²,
//!                                    E_rigid = (k/2) min_R Σ m |x − c − R q|²,
//! ```
//!
//! because each part is a minimum over its own frame (the derivatives of Ã and R drop out, and
//! with centred monomials Σ m q̃ = 0 so the centroid's drops out too): −∂E_β/∂x_i = k m_i (g_i − x_i).
//! E_fit is the energy of the motion the fit cannot follow — zero for every affine (quadratic)
//! motion — so β removes that share of the springs' stiffness against affine (quadratic)
//! deformation and keeps it against the rest: at β = 1 a body has none against uniform strain.
//! Written with the rigid springs the solver already has,
//!
//! ```text
//! E_β = E_rigid − (βk/2) [ tr((F − R) Q (F − R)ᵀ) + |H|² ],
//! ```
//!
//! F = Σ m x qᵀ Q⁻¹ the linear fit (Q = Σ m q qᵀ), and for the quadratic mode H = Σ x_j h_jᵀ the
//! fit's second-order part in an orthonormal basis: the monomials made orthogonal to q
//! (s' = s − C Q⁻¹ q with C = Σ m s qᵀ) and whitened by the eigen-decomposition of Σ m s' s'ᵀ
//! (absent modes dropped, as the pseudo-inverse of the position-based path does: the fitted goals
//! are the same). Both brackets are [`super::affine`] terms with negative semi-definite metrics:
//! a rotation term of metric −βkQ on the group's frame and, for the quadratic mode, two terms of
//! metric −βk I with target zero. Their Hessians do not depend on the state, so the direct global
//! step keeps one constant matrix (still positive definite: E_β ≥ 0 for 0 ≤ β ≤ 1), and the
//! frame's equilibrium, the rotation of (1 − β) k A_pq (plus the ellipsoid moments), is OP's R.
//!
//! **What differs from the position-based modes.** The linear fit is not volume-normalised
//! (OP scales A by det(A)^(−1/3) [SM05 §4.2]: no energy of this form has that gradient; the
//! volume terms of [`super::affine`] are the physical way to resist volume change), and the
//! oriented particles' ellipsoid moments stay in the rigid part (the fit uses positions only).
//! The terms use the rest shape and stiffness at the time they are built; they are rebuilt when a
//! body is added or a stiffness changes (plastic creep of the rest offsets does not update them).
//!
//! * [SM05] Müller, Heidelberger, Teschner, Gross. Meshless deformations based on shape
//!   matching. SIGGRAPH 2005.

use super::affine::{AffineKind, AffineTerm};
use crate::math::{Mat3, Real, Vec3};
use crate::shape_match::{quad_terms, Mode, QUAD_RANK_TOL};
use crate::state::State;
use nalgebra::{SMatrix, SVector};

type Vec6 = SVector<Real, 6>;

/// What the mode terms were built from: the state's revision (bodies) and the stiffness.
#[derive(Clone, Debug, Default, PartialEq)]
pub(crate) struct ModeKey {
    revision: u64,
    k: Vec<Real>,
}

impl ModeKey {
    pub(crate) fn of(st: &State) -> ModeKey {
        ModeKey {
            revision: st.revision,
            k: st.groups.k.clone(),
        }
    }

    /// Built from this state (compared without copying: it runs every step).
    pub(crate) fn matches(&self, st: &State) -> bool {
        self.revision == st.revision && self.k == st.groups.k
    }
}

/// The terms that turn the rigid springs of every linear- or quadratic-mode group into E_β.
/// Groups whose members are coplanar (no linear fit) keep their rigid springs.
pub(crate) fn mode_terms(st: &State) -> Vec<AffineTerm> {
    let g = &st.groups;
    let w = &st.particles.weight;
    let mut out = Vec::new();
    for k in 0..g.len() {
        let beta = g.beta[k];
        if g.mode[k] == Mode::Rigid || beta.is_nan() || beta <= 0.0 {
            continue;
        }
        let r = g.range(k);
        let mem = &g.members[r.clone()];
        let q = &g.q[r];
        let wj: Vec<Real> = mem.iter().map(|&i| w[i as usize]).collect();
        let mut qq = Mat3::zeros();
        for (j, qj) in q.iter().enumerate() {
            qq += wj[j] * qj * qj.transpose();
        }
        // Same rank test as the fit of the position-based path, relative to the largest moment.
        let ev = qq.symmetric_eigenvalues();
        if ev.min().is_nan() || ev.min() <= QUAD_RANK_TOL.sqrt() * ev.max() {
            continue;
        }
        let Some(qinv) = qq.try_inverse() else {
            continue;
        };
        let kb = beta * g.k[k];
        out.push(AffineTerm {
            group: k,
            kind: AffineKind::Rotation,
            metric: -kb * qq,
            b: q.iter().zip(&wj).map(|(qj, &m)| m * (qinv * qj)).collect(),
        });
        if g.mode[k] == Mode::Quadratic {
            out.extend(second_order(k, q, &wj, &qinv, -kb));
        }
    }
    out
}

/// The quadratic fit's second-order part as (up to) two target-zero terms of metric `metric`·I.
fn second_order(k: usize, q: &[Vec3], wj: &[Real], qinv: &Mat3, metric: Real) -> Vec<AffineTerm> {
    // Dimensionless monomials (s the RMS radius), so the rank test does not depend on the unit.
    let msum: Real = wj.iter().sum();
    let r2: Real = q.iter().zip(wj).map(|(qj, &m)| m * qj.norm_squared()).sum();
    let sc = if msum > 0.0 && r2 > 0.0 {
        (r2 / msum).sqrt()
    } else {
        1.0
    };
    let mut mu = Vec6::zeros();
    for (qj, &m) in q.iter().zip(wj) {
        mu += m * quad_terms(qj);
    }
    mu /= msum;
    let s: Vec<Vec6> = q
        .iter()
        .map(|qj| (quad_terms(qj) - mu) / (sc * sc))
        .collect();
    // Orthogonal to the linear part: s' = s − C Q⁻¹ q, C = Σ m s qᵀ.
    let mut c = SMatrix::<Real, 6, 3>::zeros();
    for ((sj, qj), &m) in s.iter().zip(q).zip(wj) {
        c += m * sj * qj.transpose();
    }
    let cq = c * qinv;
    let sp: Vec<Vec6> = s.iter().zip(q).map(|(sj, qj)| sj - cq * qj).collect();
    let mut ss = SMatrix::<Real, 6, 6>::zeros();
    for (v, &m) in sp.iter().zip(wj) {
        ss += m * v * v.transpose();
    }
    let eig = ss.symmetric_eigen();
    let lmax = eig.eigenvalues.iter().cloned().fold(0.0, Real::max);
    if !(lmax > 0.0 && lmax.is_finite()) {
        return Vec::new();
    }
    // Columns of the whitened basis: h_j = m_j (v·s'_j)/√λ for each mode present.
    let cols: Vec<Vec<Real>> = (0..6)
        .filter(|&a| eig.eigenvalues[a] > QUAD_RANK_TOL * lmax)
        .map(|a| {
            let v = eig.eigenvectors.column(a);
            let inv = 1.0 / eig.eigenvalues[a].sqrt();
            sp.iter()
                .zip(wj)
                .map(|(s, &m)| m * v.dot(s) * inv)
                .collect()
        })
        .collect();
    cols.chunks(3)
        .map(|ch| AffineTerm {
            group: k,
            kind: AffineKind::Null,
            metric: metric * Mat3::identity(),
            b: (0..q.len())
                .map(|j| Vec3::from_fn(|d, _| ch.get(d).map_or(0.0, |col| col[j])))
                .collect(),
        })
        .collect()
}
