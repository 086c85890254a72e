//! Rotation extraction in SIMD lanes: [`crate::polar::extract_rotation_warm`] for several
//! matrices at once (f64, one matrix per lane), with the scalar [`crate::polar`] functions as
//! the per-lane fallback.
//!
//! The lane type [`L`] wraps one register of [`pulp`]'s portable SIMD (`S::f64s`: 8 lanes on
//! AVX-512, 4 on AVX2+FMA, 1 on the scalar backend); [`pulp::Arch`] picks the widest at run time.
//! Every function here is `#[inline(always)]`, so that it is compiled inside the caller's
//! `WithSimd::with_simd` with that level's target features.
//!
//! **What differs from the scalar path.** The arithmetic of one lane is the same sequence of
//! IEEE operations as [`crate::polar::extract_rotation_warm`] (quaternion to matrix,
//! C = A Rᵀ, the Newton system and its leading minors, the first-order quaternion update and
//! its normalisation, in nalgebra's operation order), with no fused multiply-add anywhere (no
//! `mul_add`; Rust never contracts `a * b + c` by itself), so all three backends give the same
//! bits. Two things differ from the scalar code: the Frobenius norm sums the nine squares in
//! column order (nalgebra's `norm` accumulates per column), and the Newton step is
//! δ = adj(H) g / det H (one division per component) instead of nalgebra's
//! (adj(H) / det H) g (nine divisions); both are rounding-level differences (tested against
//! the scalar path: 1e-12 of the body size after 100 steps). Lanes that are not certified by a
//! Newton step, that stall, whose matrix is zero, non-finite or outside [1e-150, 1e150] in norm,
//! or whose increment is too large for the first-order update (≥ 1e-2 rad, which needs sin and
//! cos) leave the lanes: the caller finishes them with the scalar functions, from the state the
//! lane reached, exactly where the scalar path branches.

use crate::math::{Mat3, Quat, Vec3};
use crate::polar::{ENGINE_STEP_TOL, MAX_ITERATIONS, ROTATION_TOL};
use pulp::{Simd, WithSimd};
use std::ops::{Add, Div, Mul, Neg, Sub};

/// Most lanes of any backend (AVX-512: 8 f64).
pub const MAX_LANES: usize = 8;

/// One f64 per lane.
#[derive(Clone, Copy, Debug)]
pub struct L<S: Simd> {
    /// The backend's token.
    pub s: S,
    /// The register.
    pub v: S::f64s,
}

impl<S: Simd> L<S> {
    /// Every lane `x`.
    #[inline(always)]
    pub fn splat(s: S, x: f64) -> Self {
        L {
            s,
            v: s.splat_f64s(x),
        }
    }
    /// Lanes from the first `S::F64_LANES` values of `a`.
    #[inline(always)]
    pub fn load(s: S, a: &[f64; MAX_LANES]) -> Self {
        // An unaligned full-width load (pulp's partial loads go through an out-of-line helper).
        L {
            s,
            v: bytemuck::pod_read_unaligned(bytemuck::cast_slice(&a[..S::F64_LANES])),
        }
    }
    /// Lanes from `a[off..off + S::F64_LANES]` (`off + S::F64_LANES ≤ MAX_LANES`).
    #[inline(always)]
    pub fn load_at(s: S, a: &[f64; MAX_LANES], off: usize) -> Self {
        L {
            s,
            v: bytemuck::pod_read_unaligned(bytemuck::cast_slice(&a[off..off + S::F64_LANES])),
        }
    }
    /// The lanes into the first `S::F64_LANES` values of `a`.
    #[inline(always)]
    pub fn store(self, a: &mut [f64; MAX_LANES]) {
        bytemuck::cast_slice_mut::<f64, u8>(&mut a[..S::F64_LANES])
            .copy_from_slice(bytemuck::bytes_of(&self.v));
    }
    /// The lanes as an array (the rest zero).
    #[inline(always)]
    pub fn to_array(self) -> [f64; MAX_LANES] {
        let mut a = [0.0; MAX_LANES];
        self.store(&mut a);
        a
    }
    /// Square root.
    #[inline(always)]
    pub fn sqrt(self) -> Self {
        L {
            s: self.s,
            v: self.s.sqrt_f64s(self.v),
        }
    }
    /// Absolute value.
    #[inline(always)]
    pub fn abs(self) -> Self {
        L {
            s: self.s,
            v: self.s.abs_f64s(self.v),
        }
    }
    /// Lanes where self < o (false where either is NaN).
    #[inline(always)]
    pub fn lt(self, o: Self) -> M<S> {
        M {
            s: self.s,
            m: self.s.less_than_f64s(self.v, o.v),
        }
    }
    /// Lanes where self > o (false where either is NaN).
    #[inline(always)]
    pub fn gt(self, o: Self) -> M<S> {
        M {
            s: self.s,
            m: self.s.greater_than_f64s(self.v, o.v),
        }
    }
    /// Lanes that hold NaN.
    #[inline(always)]
    pub fn is_nan(self) -> M<S> {
        !M {
            s: self.s,
            m: self.s.equal_f64s(self.v, self.v),
        }
    }
}

/// `m ? a : b`, lane by lane.
#[inline(always)]
pub fn select<S: Simd>(m: M<S>, a: L<S>, b: L<S>) -> L<S> {
    L {
        s: m.s,
        v: m.s.select_f64s(m.m, a.v, b.v),
    }
}

macro_rules! binop {
    ($tr:ident, $f:ident, $op:ident) => {
        impl<S: Simd> $tr for L<S> {
            type Output = L<S>;
            #[inline(always)]
            fn $f(self, o: Self) -> Self {
                L {
                    s: self.s,
                    v: self.s.$op(self.v, o.v),
                }
            }
        }
    };
}
binop!(Add, add, add_f64s);
binop!(Sub, sub, sub_f64s);
binop!(Mul, mul, mul_f64s);
binop!(Div, div, div_f64s);

impl<S: Simd> Neg for L<S> {
    type Output = L<S>;
    #[inline(always)]
    fn neg(self) -> Self {
        L {
            s: self.s,
            v: self.s.neg_f64s(self.v),
        }
    }
}

/// A lane mask.
#[derive(Clone, Copy, Debug)]
pub struct M<S: Simd> {
    /// The backend's token.
    pub s: S,
    /// The mask register.
    pub m: S::m64s,
}

impl<S: Simd> M<S> {
    /// The mask as bits (bit l: lane l).
    #[inline(always)]
    pub fn bits(self) -> u32 {
        let u = self
            .s
            .select_u64s(self.m, self.s.splat_u64s(1), self.s.splat_u64s(0));
        let lanes: &[u64] = bytemuck::cast_slice(std::slice::from_ref(&u));
        let mut out = 0;
        for (l, &b) in lanes.iter().enumerate() {
            out |= (b as u32) << l;
        }
        out
    }
    /// The mask of the lanes set in `bits`.
    #[inline(always)]
    pub fn from_bits(s: S, bits: u32) -> Self {
        let mut a = [0.0; MAX_LANES];
        for (l, v) in a.iter_mut().enumerate() {
            *v = ((bits >> l) & 1) as f64;
        }
        L::load(s, &a).gt(L::splat(s, 0.5))
    }
}

impl<S: Simd> std::ops::BitAnd for M<S> {
    type Output = M<S>;
    #[inline(always)]
    fn bitand(self, o: Self) -> Self {
        M {
            s: self.s,
            m: self.s.and_m64s(self.m, o.m),
        }
    }
}

impl<S: Simd> std::ops::BitOr for M<S> {
    type Output = M<S>;
    #[inline(always)]
    fn bitor(self, o: Self) -> Self {
        M {
            s: self.s,
            m: self.s.or_m64s(self.m, o.m),
        }
    }
}

impl<S: Simd> std::ops::Not for M<S> {
    type Output = M<S>;
    #[inline(always)]
    fn not(self) -> Self {
        M {
            s: self.s,
            m: self.s.not_m64s(self.m),
        }
    }
}

/// A 3×3 matrix per lane, `m[row][col]`.
pub type LMat3<S> = [[L<S>; 3]; 3];
/// A unit quaternion per lane: (i, j, k, w), nalgebra's coordinate order.
pub type LQuat<S> = [L<S>; 4];

/// The rotation matrix of a unit quaternion, in nalgebra's formula
/// (`UnitQuaternion::to_rotation_matrix`).
#[inline(always)]
pub fn quat_to_mat<S: Simd>(q: &LQuat<S>) -> LMat3<S> {
    let [i, j, k, w] = *q;
    let two = L::splat(i.s, 2.0);
    let ww = w * w;
    let ii = i * i;
    let jj = j * j;
    let kk = k * k;
    let ij = i * j * two;
    let wk = w * k * two;
    let wj = w * j * two;
    let ik = i * k * two;
    let jk = j * k * two;
    let wi = w * i * two;
    [
        [ww + ii - jj - kk, ij - wk, wj + ik],
        [wk + ij, ww - ii + jj - kk, jk - wi],
        [ik - wj, wi + jk, ww - ii - jj + kk],
    ]
}

/// Lanes leaving the warm iteration, as bit masks (bit l: lane l).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Exits {
    /// Zero, non-finite or badly scaled matrix: the lane was not iterated (its quaternion is
    /// unchanged); the scalar [`crate::polar::best_rotation_warm`] decides it whole.
    pub unscaled: u32,
    /// Stalled or not certified by a Newton step: [`crate::polar::best_rotation`] from the
    /// lane's quaternion, as the scalar `best_rotation_warm` does after its warm attempt.
    pub restart: u32,
}

/// Counters of [`warm_rotation`] over all batches (feature `rotation-stats`; a diagnostic for
/// `examples/step_profile.rs`).
#[cfg(feature = "rotation-stats")]
pub mod stats {
    use std::sync::atomic::{AtomicU64, Ordering::Relaxed};

    /// Batches, iterations (summed over batches), lanes restarted from scratch
    /// ([`super::Exits::restart`]), lanes left unscaled, lane updates through the trigonometric
    /// step (increments ≥ [`super::SMALL_ANGLE`]).
    pub static COUNTS: [AtomicU64; 5] = [const { AtomicU64::new(0) }; 5];

    pub(super) fn record(iterations: u64, exits: super::Exits, large: u64) {
        let add = [
            1,
            iterations,
            exits.restart.count_ones() as u64,
            exits.unscaled.count_ones() as u64,
            large,
        ];
        for (c, v) in COUNTS.iter().zip(add) {
            c.fetch_add(v, Relaxed);
        }
    }

    /// The counts so far.
    pub fn get() -> [u64; 5] {
        std::array::from_fn(|i| COUNTS[i].load(Relaxed))
    }
}

/// The first-order update's limit ([`crate::polar`]'s private `SMALL_ANGLE`).
pub const SMALL_ANGLE: f64 = 1e-2;

/// [`crate::polar::extract_rotation_warm`] followed by the stall test of
/// [`crate::polar::best_rotation_warm`], in lanes, for the lanes in `active` (bits). Updates
/// `q` in the lanes that converge; returns the lanes the caller must finish with the scalar
/// functions ([`Exits`]).
#[inline(always)]
pub fn warm_rotation<S: Simd>(s: S, a: &LMat3<S>, q: &mut LQuat<S>, active: u32) -> Exits {
    let zero = L::splat(s, 0.0);
    // Frobenius norm in nalgebra's order: per column ((a₀² + a₁²) + a₂²), columns in order.
    let mut n2 = [zero; 3];
    for (c, v) in n2.iter_mut().enumerate() {
        *v = a[0][c] * a[0][c] + a[1][c] * a[1][c] + a[2][c] * a[2][c];
    }
    let scale = (n2[0] + n2[1] + n2[2]).sqrt();
    let ok = scale.gt(L::splat(s, 1e-150)) & scale.lt(L::splat(s, 1e150));
    let ok_bits = ok.bits() & active;
    let mut exits = Exits {
        unscaled: active & !ok_bits,
        ..Exits::default()
    };
    let mut live = ok_bits;
    // The last increment, for lanes still live after the cap.
    let mut last_w = L::splat(s, f64::INFINITY);
    let eps = L::splat(s, 1e-6) * scale;
    let eps2 = eps * eps;
    let eps3 = eps2 * eps;
    let half = L::splat(s, 0.5);
    let one = L::splat(s, 1.0);
    let tiny = L::splat(s, 1e-12) * scale;
    #[cfg(feature = "rotation-stats")]
    let (mut iterations, mut large_lanes) = (0u64, 0u64);
    for _ in 0..MAX_ITERATIONS {
        if live == 0 {
            break;
        }
        #[cfg(feature = "rotation-stats")]
        {
            iterations += 1;
        }
        let r = quat_to_mat(q);
        // C = A Rᵀ, each entry ((a₀ r₀ + a₁ r₁) + a₂ r₂) as nalgebra's gemm.
        let mut cm = [[zero; 3]; 3];
        for (i, row) in cm.iter_mut().enumerate() {
            for (j, c) in row.iter_mut().enumerate() {
                *c = a[i][0] * r[j][0] + a[i][1] * r[j][1] + a[i][2] * r[j][2];
            }
        }
        let g = [
            cm[2][1] - cm[1][2],
            cm[0][2] - cm[2][0],
            cm[1][0] - cm[0][1],
        ];
        let tr = cm[0][0] + cm[1][1] + cm[2][2];
        // H = tr C · I − ½ (C + Cᵀ): symmetric bit for bit.
        let h00 = tr - half * (cm[0][0] + cm[0][0]);
        let h11 = tr - half * (cm[1][1] + cm[1][1]);
        let h22 = tr - half * (cm[2][2] + cm[2][2]);
        let h01 = zero - half * (cm[0][1] + cm[1][0]);
        let h02 = zero - half * (cm[0][2] + cm[2][0]);
        let h12 = zero - half * (cm[1][2] + cm[2][1]);
        // nalgebra's 3×3 determinant and inverse (cofactors of the first row).
        let c00 = h11 * h22 - h12 * h12;
        let c01 = h01 * h22 - h02 * h12;
        let c02 = h01 * h12 - h02 * h11;
        let det = h00 * c00 - h01 * c01 + h02 * c02;
        let m2 = h00 * h11 - h01 * h01;
        let newton = h00.gt(eps) & m2.gt(eps2) & det.gt(eps3);
        let nt = newton.bits();
        let mut om = g;
        if nt & live != 0 {
            let i00 = c00 / det;
            let i01 = (h02 * h12 - h22 * h01) / det;
            let i02 = c02 / det;
            let i11 = (h00 * h22 - h02 * h02) / det;
            let i12 = (h02 * h01 - h12 * h00) / det;
            let i22 = m2 / det;
            let d = [
                i00 * g[0] + i01 * g[1] + i02 * g[2],
                i01 * g[0] + i11 * g[1] + i12 * g[2],
                i02 * g[0] + i12 * g[1] + i22 * g[2],
            ];
            for c in 0..3 {
                om[c] = select(newton, d[c], g[c]);
            }
        }
        if !nt & live != 0 {
            // Müller's step where the second-order model is not concave.
            let den = tr.abs() + tiny;
            for c in 0..3 {
                om[c] = select(newton, om[c], g[c] / den);
            }
        }
        let w = (om[0] * om[0] + om[1] * om[1] + om[2] * om[2]).sqrt();
        last_w = w;
        // Converged (or NaN): kept if the last increment was Newton's, else a critical point
        // that is not the maximum (restart).
        let done = (w.lt(L::splat(s, ROTATION_TOL)) | w.is_nan()).bits() & live;
        exits.restart |= done & !nt;
        live &= !done;
        if live == 0 {
            break;
        }
        let large = !w.lt(L::splat(s, SMALL_ANGLE)).bits() & live;
        // exp(ω/2) ≈ (1, ω/2), then renormalise: dq ⊗ q in nalgebra's product order.
        let (x, y, z) = (half * om[0], half * om[1], half * om[2]);
        let [qi, qj, qk, qw] = *q;
        let nw = one * qw - x * qi - y * qj - z * qk;
        let ni = one * qi + x * qw + y * qk - z * qj;
        let nj = one * qj - x * qk + y * qw + z * qi;
        let nk = one * qk + x * qj - y * qi + z * qw;
        // nalgebra's 4-vector norm: (i² + k²) + (j² + w²).
        let norm = (ni * ni + nk * nk + (nj * nj + nw * nw)).sqrt();
        let upd = M::from_bits(s, live & !large);
        q[0] = select(upd, ni / norm, qi);
        q[1] = select(upd, nj / norm, qj);
        q[2] = select(upd, nk / norm, qk);
        q[3] = select(upd, nw / norm, qw);
        if large != 0 {
            #[cfg(feature = "rotation-stats")]
            {
                large_lanes += large.count_ones() as u64;
            }
            large_steps(s, q, &om, w, large);
        }
        // Stop right after a small Newton step.
        live &= !(w.lt(L::splat(s, ENGINE_STEP_TOL)).bits() & nt);
    }
    // Lanes still live after the cap: the scalar code returns the last increment, and
    // best_rotation_warm restarts when it exceeds the stall angle.
    exits.restart |= live & last_w.gt(L::splat(s, crate::polar::STALL_ANGLE)).bits();
    #[cfg(feature = "rotation-stats")]
    stats::record(iterations, exits, large_lanes);
    exits
}

/// The trigonometric update of [`crate::polar`] (increments of at least [`SMALL_ANGLE`]) for
/// the lanes in `lanes`, one lane at a time in scalar code.
#[cold]
#[inline(never)]
fn large_steps<S: Simd>(s: S, q: &mut LQuat<S>, om: &[L<S>; 3], w: L<S>, lanes: u32) {
    let mut qa = [[0.0; MAX_LANES]; 4];
    for c in 0..4 {
        q[c].store(&mut qa[c]);
    }
    let mut oa = [[0.0; MAX_LANES]; 3];
    for c in 0..3 {
        om[c].store(&mut oa[c]);
    }
    let wa = w.to_array();
    for l in 0..S::F64_LANES {
        if lanes >> l & 1 == 0 {
            continue;
        }
        let omega = Vec3::new(oa[0][l], oa[1][l], oa[2][l]);
        let mut ql = Quat::new_unchecked(nalgebra::Quaternion::new(
            qa[3][l], qa[0][l], qa[1][l], qa[2][l],
        ));
        let angle = wa[l].min(std::f64::consts::PI);
        ql = Quat::from_axis_angle(&nalgebra::Unit::new_unchecked(omega / wa[l]), angle) * ql;
        ql.renormalize_fast();
        let c = ql.coords;
        for (k, v) in qa.iter_mut().enumerate() {
            v[l] = c[k];
        }
    }
    for (k, v) in q.iter_mut().enumerate() {
        *v = L::load(s, &qa[k]);
    }
}

/// [`crate::polar::best_rotation_warm`] for every matrix of `a` (warm starts and results in
/// `q`), `S::F64_LANES` at a time; `exits[i]` says how matrix i left the lanes (bit 0 of its
/// batch's masks shifted to it: `unscaled` / `restart` as 0 or 1). For tests and batch callers.
pub struct Batch<'a> {
    /// The matrices.
    pub a: &'a [Mat3],
    /// Warm starts in, rotations out.
    pub q: &'a mut [Quat],
    /// Per matrix: (left unscaled, restarted).
    pub exits: &'a mut [(bool, bool)],
}

impl WithSimd for Batch<'_> {
    type Output = ();

    #[inline(always)]
    #[allow(clippy::needless_range_loop)] // lanes × components, read clearer as indices
    fn with_simd<S: Simd>(self, s: S) {
        let n = S::F64_LANES;
        let mut base = 0;
        while base < self.a.len() {
            let lanes = n.min(self.a.len() - base);
            let mut aa = [[[0.0; MAX_LANES]; 3]; 3];
            let mut qa = [[0.0; MAX_LANES]; 4];
            for l in 0..MAX_LANES {
                if l < lanes {
                    let m = &self.a[base + l];
                    for i in 0..3 {
                        for j in 0..3 {
                            aa[i][j][l] = m[(i, j)];
                        }
                    }
                    for c in 0..4 {
                        qa[c][l] = self.q[base + l].coords[c];
                    }
                } else {
                    qa[3][l] = 1.0;
                }
            }
            let mut al: LMat3<S> = [[L::splat(s, 0.0); 3]; 3];
            for i in 0..3 {
                for j in 0..3 {
                    al[i][j] = L::load(s, &aa[i][j]);
                }
            }
            let mut ql: LQuat<S> = [L::splat(s, 0.0); 4];
            for c in 0..4 {
                ql[c] = L::load(s, &qa[c]);
            }
            let active = (1u32 << lanes) - 1;
            let ex = warm_rotation(s, &al, &mut ql, active);
            let mut qn = [[0.0; MAX_LANES]; 4];
            for c in 0..4 {
                ql[c].store(&mut qn[c]);
            }
            for l in 0..lanes {
                let k = base + l;
                let (unscaled, restart) = (ex.unscaled >> l & 1 != 0, ex.restart >> l & 1 != 0);
                self.exits[k] = (unscaled, restart);
                if unscaled {
                    crate::polar::best_rotation_warm(&self.a[k], &mut self.q[k]);
                    continue;
                }
                let c = &mut self.q[k].as_mut_unchecked().coords;
                for (i, v) in qn.iter().enumerate() {
                    c[i] = v[l];
                }
                if restart {
                    crate::polar::best_rotation(&self.a[k], &mut self.q[k]);
                }
            }
            base += lanes;
        }
    }
}
