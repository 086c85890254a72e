//! An iterative global step: the direct step's system A x = b solved by conjugate gradients,
//! warm-started from the current iterate and preconditioned by a two-level (two-grid) cycle.
//!
//! **Why.** A is the same constant matrix as in [`super::direct`]: a M + Σ_k k_k P_kᵀ M_k P_k
//! (+ the affine Hessian), a graph Laplacian of the group stencil plus a mass term. Its sparse
//! Cholesky factor fills badly in 3-D (the coupling of a 19- or 27-member group reaches two
//! lattice spacings; the factor of an n³ lattice has O(n⁴)–O(n⁵) entries with AMD), so each
//! round's triangular solves cost far more than a product with A. A multigrid-preconditioned
//! Krylov method costs a few products with A per iteration and needs an iteration count that
//! does not grow with the body [TW01; BHM00].
//!
//! **Preconditioner** (built once per system, with the cache key of the direct step): a coarse
//! grid of spacing H = [`COARSEN`] × h (3 h) over each body's rest positions (h: the median distance
//! from a particle to its nearest group member), trilinear interpolation P from the coarse nodes
//! to the particles' rest positions (any particle layout: lattice or mesh-sampled; P reproduces
//! constants, so rigid translations — gravity's first effect — are corrected on the coarse
//! grid), the Galerkin coarse matrix A_c = Pᵀ A P factored once by faer's sparse Cholesky, and
//! the additive two-level preconditioner B = ω D⁻¹ + P A_c⁻¹ Pᵀ (a two-level additive
//! Schwarz method with point-Jacobi subdomains [TW05]), symmetric positive definite for any
//! ω > 0. A multiplicative cycle with Chebyshev smoothing [ABHT03] needs fewer iterations but
//! several products with A per iteration against one, and was slower in exploratory runs
//! (`docs/theory.md` §6.2).
//!
//! **Products and residual.** The initial residual of a round is not formed as b − A x: the
//! global step passes r = −∂Φ/∂x at the current iterate (inertia and load minus the spring and
//! affine gradient with the current frames and projections, [`super::direct`]), the same vector
//! in exact arithmetic, one pass over the particles, and without the cancellation of two
//! position-sized vectors — so a round costs one product with A per CG iteration and none for
//! the start. A row of A x sums its ~90 entries in four interleaved partial sums (a single
//! running sum waits on every add: the product was bound by the add latency, not by memory).
//! The coarse grid is 3 particle spacings (27 times fewer nodes than the particles): on the
//! calibrated bodies, whose volume terms make the round take ~10 iterations, the coarse
//! factor's solve at 2 spacings cost as much as a product with A and its iteration count was
//! the same at 2, 3 and 4 spacings (`docs/theory.md` §6.2).
//!
//! **Tolerance and fixed point.** Each round's solve starts from the current positions and
//! stops once every coordinate's residual is below [`REL_TOL`] times its initial residual
//! (an inexact Newton / inexact alternating step). Starting from the current iterate, CG only
//! lowers the round's quadratic, so Φ still never increases; and at a fixed point of the
//! local–global iteration (x solves A x = b(R(x))) the initial residual is zero and CG returns
//! x unchanged: the static equilibrium, and so the steady sag, is the direct step's. What the
//! inexact solve changes is the path inside a step (the first rounds of a truncated step).
//!
//! **Determinism.** Products with A run row by row (each row's sum in a fixed order), dots in
//! fixed chunks, the coarse factorisation sequentially: results are bit-identical for any
//! thread count.
//!
//! * [TW01] Trottenberg, Oosterlee, Schüller. Multigrid. Academic Press, 2001.
//! * [BHM00] Briggs, Henson, McCormick. A Multigrid Tutorial, 2nd ed. SIAM, 2000.
//! * [TW05] Toselli, Widlund. Domain Decomposition Methods — Algorithms and Theory. Springer,
//!   2005.
//! * [ABHT03] Adams, Brezina, Hu, Tuminaro. Parallel multigrid smoothing: polynomial versus
//!   Gauss–Seidel. J. Comput. Phys. 188 (2003).

use crate::error::{Error, Result};
use crate::math::{Real, Vec3};
use crate::state::State;
use rayon::prelude::*;
use std::collections::BTreeMap;

/// Coarse spacing in units of the particle spacing.
pub(crate) const COARSEN: Real = 3.0;
/// Jacobi weight ω = JACOBI_SCALE / λ̂ (λ̂: Gershgorin bound of λ_max(D⁻¹A)); 16/9 is the
/// degree-1 Chebyshev choice 2/(λ̂ + λ̂/8), the fastest of the settings measured.
pub(crate) const JACOBI_SCALE: Real = 16.0 / 9.0;
/// Residual reduction per round.
pub(crate) const REL_TOL: Real = 1e-2;
/// Iteration cap per round (never reached in the tests; a safeguard, the iterate is kept).
pub(crate) const MAX_ITERS: usize = 100;
/// Smallest total interpolation weight of a coarse node.
const MIN_NODE_WEIGHT: Real = 0.25;
/// Rows per parallel task.
const ROWS: usize = 256;
/// Chunk of a deterministic reduction.
const CHUNK: usize = 512;

/// The previous session's iterative global step (one running sum per row of A x, the residual
/// as b − A x, a coarse grid of spacing 2h): kept
/// to measure against ([`set_legacy_global`]); the same operations in the same order (not
/// re-checked bit for bit against that build).
static LEGACY: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

/// Use the previous session's physical step (`true`: the old arithmetic above) for systems and steps
/// from now on, or the current one (the default). For benchmarks; process-wide.
#[doc(hidden)]
pub fn set_legacy_global(on: bool) {
    LEGACY.store(on, std::sync::atomic::Ordering::Relaxed);
}

pub(crate) fn legacy_global() -> bool {
    LEGACY.load(std::sync::atomic::Ordering::Relaxed)
}

/// Sum over rows of a[i] ⊙ b[i] per coordinate, in a fixed order.
fn dot3(a: &[Vec3], b: &[Vec3]) -> Vec3 {
    let parts: Vec<Vec3> = a
        .par_chunks(CHUNK)
        .zip(b.par_chunks(CHUNK))
        .map(|(x, y)| {
            x.iter()
                .zip(y)
                .fold(Vec3::zeros(), |s, (u, v)| s + u.component_mul(v))
        })
        .collect();
    parts.iter().fold(Vec3::zeros(), |s, p| s + p)
}

/// Symmetric matrix in compressed rows (both triangles), shared by the three coordinates.
#[derive(Clone)]
pub(crate) struct Csr {
    ptr: Vec<usize>,
    col: Vec<u32>,
    val: Vec<Real>,
}

impl Csr {
    /// From the lower triangle in compressed columns (diagonal first in each column).
    pub(crate) fn from_lower(n: usize, col_ptr: &[usize], row_idx: &[usize], vals: &[Real]) -> Csr {
        let mut cnt = vec![0usize; n];
        for c in 0..n {
            for &r in &row_idx[col_ptr[c]..col_ptr[c + 1]] {
                cnt[r] += 1;
                if r != c {
                    cnt[c] += 1;
                }
            }
        }
        let mut ptr = vec![0usize; n + 1];
        for r in 0..n {
            ptr[r + 1] = ptr[r] + cnt[r];
        }
        let mut fill = ptr[..n].to_vec();
        let mut col = vec![0u32; ptr[n]];
        let mut val = vec![0.0; ptr[n]];
        // Columns in increasing order: row r receives its entries left of the diagonal from
        // columns c < r, in order, before column r appends the diagonal and the entries right
        // of it (column r's rows, by symmetry): every row ends up sorted.
        for c in 0..n {
            for ix in col_ptr[c]..col_ptr[c + 1] {
                let r = row_idx[ix];
                if r != c {
                    col[fill[r]] = c as u32;
                    val[fill[r]] = vals[ix];
                    fill[r] += 1;
                }
                col[fill[c]] = r as u32;
                val[fill[c]] = vals[ix];
                fill[c] += 1;
            }
        }
        Csr { ptr, col, val }
    }

    pub(crate) fn n(&self) -> usize {
        self.ptr.len() - 1
    }

    pub(crate) fn nnz(&self) -> usize {
        self.val.len()
    }

    /// Row r of A x. Four partial sums over interleaved entries: one running sum waits for
    /// every add before it (a row of ~90 entries is then bound by the add latency, not by
    /// memory); the partial sums are combined in a fixed order, so the result does not depend
    /// on the thread count.
    #[inline]
    fn row_dot(&self, r: usize, x: &[Vec3]) -> Vec3 {
        let (a, b) = (self.ptr[r], self.ptr[r + 1]);
        let (col, val) = (&self.col[a..b], &self.val[a..b]);
        let mut s = [[0.0 as Real; 3]; 4];
        let n4 = col.len() / 4 * 4;
        for (cc, vv) in col[..n4].chunks_exact(4).zip(val[..n4].chunks_exact(4)) {
            for l in 0..4 {
                let xv = &x[cc[l] as usize];
                let v = vv[l];
                s[l][0] += v * xv.x;
                s[l][1] += v * xv.y;
                s[l][2] += v * xv.z;
            }
        }
        for (l, (c, &v)) in col[n4..].iter().zip(&val[n4..]).enumerate() {
            let xv = &x[*c as usize];
            s[l][0] += v * xv.x;
            s[l][1] += v * xv.y;
            s[l][2] += v * xv.z;
        }
        Vec3::from_fn(|c, _| (s[0][c] + s[1][c]) + (s[2][c] + s[3][c]))
    }

    #[inline]
    fn row_dot_legacy(&self, r: usize, x: &[Vec3]) -> Vec3 {
        let mut s = Vec3::zeros();
        for ix in self.ptr[r]..self.ptr[r + 1] {
            s += self.val[ix] * x[self.col[ix] as usize];
        }
        s
    }

    /// y = A x.
    pub(crate) fn apply(&self, x: &[Vec3], y: &mut [Vec3]) {
        if legacy_global() {
            y.par_iter_mut()
                .enumerate()
                .with_min_len(ROWS)
                .for_each(|(r, yr)| *yr = self.row_dot_legacy(r, x));
            return;
        }
        y.par_iter_mut()
            .enumerate()
            .with_min_len(ROWS)
            .for_each(|(r, yr)| *yr = self.row_dot(r, x));
    }

    fn diag(&self, r: usize) -> Real {
        (self.ptr[r]..self.ptr[r + 1])
            .find(|&ix| self.col[ix] as usize == r)
            .map_or(0.0, |ix| self.val[ix])
    }
}

/// The two-level preconditioned CG solver of one system.
#[derive(Clone)]
pub(crate) struct TwoLevel {
    a: Csr,
    inv_diag: Vec<Real>,
    /// Weight of the Jacobi part.
    omega: Real,
    /// Prolongation rows (particle row → coarse nodes, weights) and its transpose.
    p: Csr,
    pt: Csr,
    coarse: faer::sparse::linalg::solvers::Llt<usize, Real>,
}

impl TwoLevel {
    /// Build for the system `(col_ptr, row_idx, vals)` (lower triangle, rows = `order`).
    pub(crate) fn new(
        st: &State,
        order: &[u32],
        col_ptr: &[usize],
        row_idx: &[usize],
        vals: &[Real],
    ) -> Result<TwoLevel> {
        let n = order.len();
        let a = Csr::from_lower(n, col_ptr, row_idx, vals);
        let inv_diag: Vec<Real> = (0..n).map(|r| 1.0 / a.diag(r)).collect();
        // Gershgorin bound of λ_max(D⁻¹A): a safe upper end keeps the smoother convergent.
        let hi = (0..n)
            .map(|r| {
                let s: Real = (a.ptr[r]..a.ptr[r + 1]).map(|ix| a.val[ix].abs()).sum();
                s * inv_diag[r]
            })
            .fold(0.0, Real::max);
        if !(hi.is_finite() && hi > 0.0) || inv_diag.iter().any(|d| !(d.is_finite() && *d > 0.0)) {
            return Err(Error::new(
                "physical: the system has a non-positive diagonal",
            ));
        }
        let (p, nc) = prolongation(st, order);
        let pt = transpose(&p, nc);
        let coarse = coarse_factor(&a, &p, &pt, nc)?;
        Ok(TwoLevel {
            a,
            inv_diag,
            omega: JACOBI_SCALE / hi,
            p,
            pt,
            coarse,
        })
    }

    /// z = B r = ω D⁻¹ r + P A_c⁻¹ Pᵀ r: the additive two-level preconditioner.
    fn precondition(&self, r: &[Vec3], z: &mut [Vec3]) {
        use faer::linalg::solvers::Solve;
        let nc = self.pt.n();
        let rc: Vec<Vec3> = (0..nc)
            .into_par_iter()
            .with_min_len(ROWS)
            .map(|c| self.pt.row_dot(c, r))
            .collect();
        let mut b = faer::Mat::<Real>::from_fn(nc, 3, |i, j| rc[i][j]);
        self.coarse.solve_in_place(b.as_mut());
        let ec: Vec<Vec3> = (0..nc)
            .map(|i| Vec3::new(b[(i, 0)], b[(i, 1)], b[(i, 2)]))
            .collect();
        let (inv, w) = (&self.inv_diag, self.omega);
        z.par_iter_mut()
            .enumerate()
            .with_min_len(ROWS)
            .for_each(|(i, zi)| *zi = (w * inv[i]) * r[i] + self.p.row_dot(i, &ec));
    }

    /// Solve A x = b (rows of the system), warm-started from `x`; every coordinate until its
    /// residual is `tol` times its initial one. Returns the iterations.
    pub(crate) fn solve(&self, b: &[Vec3], x: &mut [Vec3], tol: Real) -> usize {
        let n = b.len();
        let mut r = vec![Vec3::zeros(); n];
        self.a.apply(x, &mut r);
        r.par_iter_mut()
            .enumerate()
            .with_min_len(ROWS)
            .for_each(|(i, ri)| *ri = b[i] - *ri);
        // Below this the residual is rounding (relative to the right-hand side).
        let floor = dot3(b, b) * 1e-28;
        self.solve_from(r, x, tol, floor)
    }

    /// As [`Self::solve`], given the initial residual r = b − A x instead of b (the global
    /// step computes it as −∂Φ/∂x, saving one product with A per round). Its rounding is that
    /// of the gradient's terms k m (x − goal), each position-sized vector rounded to about
    /// ε |x|: the floor is ε² ‖D x‖² per coordinate (D the diagonal of A, so D x the size of
    /// those terms summed; ε² ≈ 4.9e-32 rounded down to 1e-32). b − A x, formed from two
    /// position-sized vectors of that size, is ~100× noisier ([`Self::solve`]'s 1e-28 ‖b‖²).
    pub(crate) fn solve_residual(&self, r: Vec<Vec3>, x: &mut [Vec3], tol: Real) -> usize {
        let dx: Vec<Vec3> = x
            .par_iter()
            .enumerate()
            .with_min_len(ROWS)
            .map(|(i, xi)| xi / self.inv_diag[i])
            .collect();
        let floor = dot3(&dx, &dx) * 1e-32;
        self.solve_from(r, x, tol, floor)
    }

    fn solve_from(&self, mut r: Vec<Vec3>, x: &mut [Vec3], tol: Real, floor: Vec3) -> usize {
        let n = r.len();
        let r0 = dot3(&r, &r);
        let goal = (r0 * (tol * tol)).sup(&floor);
        let done = |rr: &Vec3| (0..3).all(|c| rr[c] <= goal[c]);
        if done(&r0) {
            return 0;
        }
        let mut z = vec![Vec3::zeros(); n];
        self.precondition(&r, &mut z);
        let mut d = z.clone();
        let mut rz = dot3(&r, &z);
        let mut ad = vec![Vec3::zeros(); n];
        for it in 1..=MAX_ITERS {
            let t0 = super::profile::now();
            self.a.apply(&d, &mut ad);
            super::profile::add(super::profile::PRODUCT, t0);
            let dad = dot3(&d, &ad);
            // Per coordinate: a converged (or zero) coordinate takes no step.
            let alpha = Vec3::from_fn(|c, _| {
                if dad[c] > 0.0 && rz[c] > 0.0 {
                    rz[c] / dad[c]
                } else {
                    0.0
                }
            });
            x.par_iter_mut()
                .zip(r.par_iter_mut())
                .enumerate()
                .with_min_len(ROWS)
                .for_each(|(i, (xi, ri))| {
                    *xi += alpha.component_mul(&d[i]);
                    *ri -= alpha.component_mul(&ad[i]);
                });
            if done(&dot3(&r, &r)) {
                return it;
            }
            let t0 = super::profile::now();
            self.precondition(&r, &mut z);
            super::profile::add(super::profile::PRECOND, t0);
            let rz_new = dot3(&r, &z);
            let beta = Vec3::from_fn(|c, _| if rz[c] > 0.0 { rz_new[c] / rz[c] } else { 0.0 });
            rz = rz_new;
            d.par_iter_mut()
                .zip(z.par_iter())
                .with_min_len(ROWS)
                .for_each(|(di, zi)| *di = zi + beta.component_mul(di));
        }
        MAX_ITERS
    }
}

/// A coarse node: (body, grid indices).
type NodeKey = (u32, i64, i64, i64);

/// Trilinear interpolation from a grid of spacing COARSEN × h per body to the rest positions of
/// the rows' particles. Returns P (rows × coarse nodes) and the number of coarse nodes.
fn prolongation(st: &State, order: &[u32]) -> (Csr, usize) {
    let p = &st.particles;
    let g = &st.groups;
    let mut body_of = vec![0u32; st.len()];
    for (b, r) in st.bodies.iter().enumerate() {
        body_of[r.start..r.start + r.count].fill(b as u32);
    }
    // h: median distance from a particle to its nearest other group member (rest shape).
    let mut near: Vec<Real> = order
        .iter()
        .filter_map(|&i| {
            let i = i as usize;
            let mut m = Real::INFINITY;
            for &mm in &g.p_members[g.of_particle(i)] {
                let k = g.group_of[mm as usize] as usize;
                for &j in &g.members[g.range(k)] {
                    let d = (p.x_rest[j as usize] - p.x_rest[i]).norm();
                    if d > 0.0 {
                        m = m.min(d);
                    }
                }
            }
            m.is_finite().then_some(m)
        })
        .collect();
    near.sort_by(Real::total_cmp);
    let h = near.get(near.len() / 2).copied().unwrap_or(1.0);
    let hc = if legacy_global() { 2.0 } else { COARSEN } * h;
    let mut lo = vec![Vec3::repeat(Real::INFINITY); st.bodies.len().max(1)];
    for &i in order {
        let b = body_of[i as usize] as usize;
        lo[b] = lo[b].inf(&p.x_rest[i as usize]);
    }
    // Node keys (body, ix, iy, iz) → coarse index, numbered in key order (deterministic).
    let mut rows: Vec<[(NodeKey, Real); 8]> = Vec::with_capacity(order.len());
    let mut keys: BTreeMap<NodeKey, u32> = BTreeMap::new();
    for &i in order {
        let b = body_of[i as usize];
        let u = (p.x_rest[i as usize] - lo[b as usize]) / hc;
        let base = u.map(|v| v.floor());
        let f = u - base;
        let mut e = [((0u32, 0i64, 0i64, 0i64), 0.0); 8];
        for (c, ec) in e.iter_mut().enumerate() {
            let (dx, dy, dz) = (c & 1, (c >> 1) & 1, (c >> 2) & 1);
            let w = (if dx == 1 { f.x } else { 1.0 - f.x })
                * (if dy == 1 { f.y } else { 1.0 - f.y })
                * (if dz == 1 { f.z } else { 1.0 - f.z });
            let key = (
                b,
                base.x as i64 + dx as i64,
                base.y as i64 + dy as i64,
                base.z as i64 + dz as i64,
            );
            *ec = (key, w);
            if w > 0.0 {
                keys.insert(key, 0);
            }
        }
        rows.push(e);
    }
    // A node that carries almost no weight (a particle barely inside its cell) would make
    // A_c nearly singular: drop nodes whose weights sum below MIN_NODE_WEIGHT and renormalise
    // each row to a partition of unity (every row keeps its heaviest node, weight ≥ 1/8).
    let mut total: BTreeMap<NodeKey, Real> = BTreeMap::new();
    for e in &rows {
        for t in e.iter().filter(|t| t.1 > 0.0) {
            *total.entry(t.0).or_insert(0.0) += t.1;
        }
    }
    let mut nc = 0usize;
    for (key, v) in keys.iter_mut() {
        if total[key] >= MIN_NODE_WEIGHT {
            *v = nc as u32;
            nc += 1;
        } else {
            *v = u32::MAX;
        }
    }
    let mut ptr = vec![0usize];
    let (mut col, mut val) = (Vec::new(), Vec::new());
    for e in &rows {
        let mut ent: Vec<(u32, Real)> = e
            .iter()
            .filter(|t| t.1 > 0.0)
            .map(|t| (keys[&t.0], t.1))
            .filter(|t| t.0 != u32::MAX)
            .collect();
        ent.sort_by_key(|t| t.0);
        let sum: Real = ent.iter().map(|t| t.1).sum();
        for (c, w) in ent {
            col.push(c);
            val.push(w / sum);
        }
        ptr.push(col.len());
    }
    (Csr { ptr, col, val }, nc)
}

fn transpose(p: &Csr, nc: usize) -> Csr {
    let n = p.n();
    let mut cnt = vec![0usize; nc + 1];
    for &c in &p.col {
        cnt[c as usize + 1] += 1;
    }
    for c in 0..nc {
        cnt[c + 1] += cnt[c];
    }
    let mut fill = cnt[..nc].to_vec();
    let mut col = vec![0u32; p.nnz()];
    let mut val = vec![0.0; p.nnz()];
    for r in 0..n {
        for ix in p.ptr[r]..p.ptr[r + 1] {
            let c = p.col[ix] as usize;
            col[fill[c]] = r as u32;
            val[fill[c]] = p.val[ix];
            fill[c] += 1;
        }
    }
    Csr { ptr: cnt, col, val }
}

/// A_c = Pᵀ A P, lower triangle, factored by faer's sparse Cholesky (sequential).
fn coarse_factor(
    a: &Csr,
    p: &Csr,
    pt: &Csr,
    nc: usize,
) -> Result<faer::sparse::linalg::solvers::Llt<usize, Real>> {
    use faer::sparse::linalg::solvers::{Llt, SymbolicLlt};
    use faer::sparse::{SparseColMat, SymbolicSparseColMat};
    let n = a.n();
    // Rows of A P.
    let mut acc = vec![0.0; nc];
    let mut touched: Vec<u32> = Vec::new();
    let mut ap = Csr {
        ptr: vec![0],
        col: Vec::new(),
        val: Vec::new(),
    };
    for r in 0..n {
        for ix in a.ptr[r]..a.ptr[r + 1] {
            let (c, v) = (a.col[ix] as usize, a.val[ix]);
            for jx in p.ptr[c]..p.ptr[c + 1] {
                let j = p.col[jx];
                if acc[j as usize] == 0.0 {
                    touched.push(j);
                }
                acc[j as usize] += v * p.val[jx];
            }
        }
        touched.sort_unstable();
        touched.dedup();
        for &j in &touched {
            ap.col.push(j);
            ap.val.push(acc[j as usize]);
            acc[j as usize] = 0.0;
        }
        touched.clear();
        ap.ptr.push(ap.col.len());
    }
    // Column I of the lower triangle of Pᵀ (A P): rows J ≥ I of coarse row I.
    let mut col_ptr = vec![0usize];
    let (mut row_idx, mut vals) = (Vec::new(), Vec::new());
    for ci in 0..nc {
        for ix in pt.ptr[ci]..pt.ptr[ci + 1] {
            let (r, w) = (pt.col[ix] as usize, pt.val[ix]);
            for jx in ap.ptr[r]..ap.ptr[r + 1] {
                let j = ap.col[jx];
                if (j as usize) < ci {
                    continue;
                }
                if acc[j as usize] == 0.0 {
                    touched.push(j);
                }
                acc[j as usize] += w * ap.val[jx];
            }
        }
        touched.sort_unstable();
        touched.dedup();
        if touched.first() != Some(&(ci as u32)) {
            return Err(Error::new("physical: coarse grid node without support"));
        }
        for &j in &touched {
            row_idx.push(j as usize);
            vals.push(acc[j as usize]);
            acc[j as usize] = 0.0;
        }
        touched.clear();
        col_ptr.push(row_idx.len());
    }
    faer::set_global_parallelism(faer::Par::Seq);
    let sym = SymbolicSparseColMat::new_checked(nc, nc, col_ptr, None, row_idx);
    let mat = SparseColMat::<usize, Real>::new(sym, vals);
    let symbolic = SymbolicLlt::try_new(mat.symbolic(), faer::Side::Lower)
        .map_err(|e| Error::new(format!("physical: coarse Cholesky: {e:?}")))?;
    Llt::try_new_with_symbolic(symbolic, mat.as_ref(), faer::Side::Lower)
        .map_err(|e| Error::new(format!("physical: coarse Cholesky: {e:?}")))
}
