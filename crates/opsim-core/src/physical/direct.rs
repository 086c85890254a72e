//! The direct global step: with the frame rotations fixed, the translations eliminated, the
//! positions solve one sparse symmetric positive definite system
//! (M/h² + Σ_k k_k P_kᵀ M_k P_k + affine Hessian) x = b, whose matrix depends only on h, the
//! stiffness, the pins and the affine terms. Its solver is built once per such change and used
//! every iteration: faer's sparse Cholesky (nested-dissection or AMD ordering, whichever
//! factor is smaller: [`super::ordering`]) below [`AUTO_MIN_ROWS`] free
//! particles, above it conjugate gradients with a two-level preconditioner
//! ([`super::multigrid`], whose setup is a factorisation of a coarse matrix only); a banded
//! Cholesky (Jacobi-preconditioned CG when the band is too wide) is kept to measure against.
//! The factorisations take the right-hand side b; the iterative solve takes the residual
//! b − A x at the current iterate, formed directly as −∂Φ/∂x (inertia and load minus the
//! energy gradient with the current frames and projections), which saves it a product with A.

use super::{Ctx, PhysSolver};
use crate::error::{Error, Result};
use crate::math::{Real, Vec3};
use crate::state::{Groups, Particles, State};
use crate::step::{det_dot as dot, PAR_MIN};
use rayon::prelude::*;

/// Largest band (entries) the direct solver factors; wider systems use conjugate gradients.
const MAX_BAND_ENTRIES: usize = 40_000_000;

/// What the factorisation depends on.
#[derive(Clone, PartialEq)]
pub(crate) struct SolverKey {
    a: u64,
    revision: u64,
    pinned: Vec<bool>,
    k: Vec<Real>,
    affine: u64,
    /// β = a₁/h of a Rayleigh-damped step (the groups' k in `k` is already scaled by 1 + β;
    /// the affine terms' Hessian is too).
    damp: u64,
}

#[derive(Clone)]
pub(crate) enum LinearSolver {
    Band(Band),
    Cg(Vec<Real>),
    Sparse(SparseLlt),
    TwoLevel(Box<TwoLevelSolver>),
}

impl LinearSolver {
    /// Row → particle of a factorisation (Sparse, Band); None for the iterative solvers.
    pub(crate) fn factor_order(&self) -> Option<&[u32]> {
        match self {
            LinearSolver::Sparse(sp) => Some(&sp.order),
            LinearSolver::Band(b) => Some(&b.order),
            LinearSolver::Cg(_) | LinearSolver::TwoLevel(_) => None,
        }
    }

    /// z = A⁻¹ r for the system matrix A (the three coordinates alike), zero at the pinned
    /// particles; the two-level solve to its per-round tolerance. False for the Jacobi-CG
    /// fall-back, which has no solve of its own.
    pub(crate) fn apply_inverse(&self, r: &[Vec3], z: &mut [Vec3]) -> bool {
        z.fill(Vec3::zeros());
        match self {
            LinearSolver::Sparse(sp) => {
                let nf = sp.order.len();
                let mut b =
                    faer::Mat::<Real>::from_fn(nf, 3, |row, c| r[sp.order[row] as usize][c]);
                sp.llt.solve_in_place(b.as_mut());
                for (row, &i) in sp.order.iter().enumerate() {
                    z[i as usize] = Vec3::new(b[(row, 0)], b[(row, 1)], b[(row, 2)]);
                }
            }
            LinearSolver::Band(band) => {
                let mut y: Vec<Vec3> = band.order.iter().map(|&i| r[i as usize]).collect();
                band.solve(&mut y);
                for (row, &i) in band.order.iter().enumerate() {
                    z[i as usize] = y[row];
                }
            }
            LinearSolver::TwoLevel(tl) => {
                let b: Vec<Vec3> = tl.order.iter().map(|&i| r[i as usize]).collect();
                let mut y = vec![Vec3::zeros(); b.len()];
                let it = tl.mg.solve_residual(b, &mut y, super::multigrid::REL_TOL);
                super::profile::count_iterations(it);
                for (row, &i) in tl.order.iter().enumerate() {
                    z[i as usize] = y[row];
                }
            }
            LinearSolver::Cg(_) => return false,
        }
        true
    }

    /// Columns K_s⁻¹ e_r of the scalar system matrix for the given rows, by forward and back
    /// substitution with the existing factor (one multi-right-hand-side solve); None for the
    /// iterative solvers. Each column has one entry per row of [`Self::factor_order`].
    pub(crate) fn unit_columns(&self, rows: &[usize]) -> Option<Vec<Vec<Real>>> {
        match self {
            LinearSolver::Sparse(sp) => {
                let nf = sp.order.len();
                let mut b = faer::Mat::<Real>::zeros(nf, rows.len());
                for (c, &r) in rows.iter().enumerate() {
                    b[(r, c)] = 1.0;
                }
                sp.llt.solve_in_place(b.as_mut());
                Some(
                    (0..rows.len())
                        .map(|c| (0..nf).map(|r| b[(r, c)]).collect())
                        .collect(),
                )
            }
            LinearSolver::Band(band) => {
                // Three columns per solve (the band solves three right-hand sides).
                let mut out = Vec::with_capacity(rows.len());
                for chunk in rows.chunks(3) {
                    let mut y = vec![Vec3::zeros(); band.n];
                    for (c, &r) in chunk.iter().enumerate() {
                        y[r][c] = 1.0;
                    }
                    band.solve(&mut y);
                    for c in 0..chunk.len() {
                        out.push(y.iter().map(|v| v[c]).collect());
                    }
                }
                Some(out)
            }
            LinearSolver::Cg(_) | LinearSolver::TwoLevel(_) => None,
        }
    }
}

/// Two-level preconditioned CG ([`super::multigrid`]) on the free particles' system.
#[derive(Clone)]
pub(crate) struct TwoLevelSolver {
    mg: super::multigrid::TwoLevel,
    /// Row → particle.
    order: Vec<u32>,
}

/// faer's supernodal sparse Cholesky of the free particles' system, in the ordering of
/// [`super::ordering`] (nested dissection by default).
#[derive(Clone)]
pub(crate) struct SparseLlt {
    llt: super::ordering::Factor,
    /// Row → particle.
    order: Vec<u32>,
}

/// Which factorisation the direct step uses (the hand-written band is kept only to measure
/// against; see `docs/engine.md`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DirectMethod {
    /// faer's sparse Cholesky with a fill-reducing ordering (the default).
    Sparse,
    /// Banded Cholesky on an ordering along each body's longest extent, CG when too wide.
    Band,
    /// Conjugate gradients with a two-level preconditioner, warm-started, to a residual
    /// reduction per round ([`super::multigrid`]).
    TwoLevel,
    /// TwoLevel for systems of at least [`AUTO_MIN_ROWS`] free particles, Sparse below (the
    /// default: where the factor is small its solves are cheaper than the iteration).
    Auto,
}

/// Smallest system (free particles) that [`DirectMethod::Auto`] solves iteratively: the
/// crossover measured in `docs/theory.md` §6.2 lies between 2,688 (faer faster) and 8,000
/// (two-level faster) particles.
pub const AUTO_MIN_ROWS: usize = 5_000;

/// Process-wide (a world steps on its own thread pool, so a thread-local would not reach it).
static METHOD: std::sync::atomic::AtomicU8 = std::sync::atomic::AtomicU8::new(3);

fn method() -> DirectMethod {
    match METHOD.load(std::sync::atomic::Ordering::Relaxed) {
        0 => DirectMethod::Sparse,
        1 => DirectMethod::Band,
        2 => DirectMethod::TwoLevel,
        _ => DirectMethod::Auto,
    }
}

/// Select the linear solver of the direct global step for systems factored from now on, in
/// every world of the process (benchmarks and tests; the default is [`DirectMethod::Auto`]).
pub fn set_direct_method(m: DirectMethod) {
    let v = match m {
        DirectMethod::Sparse => 0,
        DirectMethod::Band => 1,
        DirectMethod::TwoLevel => 2,
        DirectMethod::Auto => 3,
    };
    METHOD.store(v, std::sync::atomic::Ordering::Relaxed);
}

/// The linear solver systems are factored with now.
pub fn direct_method() -> DirectMethod {
    method()
}

impl PhysSolver {
    pub(super) fn key(&self, st: &State, a: Real) -> SolverKey {
        SolverKey {
            a: a.to_bits(),
            revision: st.revision,
            pinned: st.particles.pinned.clone(),
            k: st.groups.k.clone(),
            affine: self.affine.version,
            damp: self.affine.damping_beta().to_bits(),
        }
    }

    /// Factor the system for 1/h² = `a` unless the cached factorisation is for the same system.
    pub(crate) fn ensure_factor(&mut self, st: &State, a: Real) -> Result<()> {
        let key = self.key(st, a);
        if self.solver.as_ref().is_some_and(|(k, _)| *k == key) {
            return Ok(());
        }
        let solver = self.build_solver(st, a)?;
        self.solver = Some((key, solver));
        // Cached columns of the old factor's inverse are stale.
        self.cons.invalidate();
        Ok(())
    }

    /// Direct global step into `x_new`.
    pub(crate) fn direct(&mut self, st: &State, ctx: &Ctx) -> Result<()> {
        self.ensure_factor(st, ctx.a)?;
        let t0 = super::profile::now();
        if let (Some((_, LinearSolver::TwoLevel(tl))), false) =
            (&self.solver, super::multigrid::legacy_global())
        {
            // The iterative solve needs only the residual b − A x at the current iterate,
            // which is −∂Φ/∂x with the current frames and projections: one pass over the
            // particles instead of the right-hand side and a product with A.
            let p = &st.particles;
            let r: Vec<Vec3> = tl
                .order
                .par_iter()
                .with_min_len(PAR_MIN)
                .map(|&i| {
                    let i = i as usize;
                    p.weight[i] * (ctx.f + ctx.a * (self.x_tilde[i] - p.x[i]))
                        - self.gradient(st, i)
                })
                .collect();
            super::profile::add(super::profile::RHS, t0);
            let t0 = super::profile::now();
            let mut y: Vec<Vec3> = tl.order.iter().map(|&i| p.x[i as usize]).collect();
            let it = tl.mg.solve_residual(r, &mut y, super::multigrid::REL_TOL);
            super::profile::count_iterations(it);
            self.x_new.copy_from_slice(&p.x);
            for (r, &i) in tl.order.iter().enumerate() {
                self.x_new[i as usize] = y[r];
            }
            super::profile::add(super::profile::SOLVE, t0);
            return Ok(());
        }
        // Right-hand side: m (a x̃ + f) + Σ_k k_k w (R_k q + c_k^pinned).
        let g = &st.groups;
        let p = &st.particles;
        let cpin: Vec<Vec3> = (0..g.len())
            .into_par_iter()
            .with_min_len(PAR_MIN / 8)
            .map(|k| {
                let mut c = Vec3::zeros();
                for m in g.range(k) {
                    let i = g.members[m] as usize;
                    if p.pinned[i] {
                        c += p.weight[i] * p.x[i];
                    }
                }
                c / g.rest[k].mass
            })
            .collect();
        let (rots, xt, aff) = (&self.rots, &self.x_tilde, &self.affine);
        let rhs: Vec<Vec3> = (0..p.x.len())
            .into_par_iter()
            .with_min_len(PAR_MIN)
            .map(|i| {
                if p.pinned[i] {
                    return Vec3::zeros();
                }
                let m = p.weight[i];
                let mut b = m * (ctx.f + ctx.a * xt[i]);
                for &mm in &g.p_members[g.of_particle(i)] {
                    let kk = g.group_of[mm as usize] as usize;
                    b += g.k[kk] * m * (rots[kk] * g.q[mm as usize] + cpin[kk]);
                }
                b += aff.rhs(i);
                b
            })
            .collect();
        let Some((_, solver)) = &self.solver else {
            return Err(Error::new("physical: internal error: no factorisation"));
        };
        super::profile::add(super::profile::RHS, t0);
        let t0 = super::profile::now();
        self.x_new.copy_from_slice(&p.x);
        match solver {
            LinearSolver::Band(band) => {
                let mut y: Vec<Vec3> = band.order.iter().map(|&i| rhs[i as usize]).collect();
                band.solve(&mut y);
                for (r, &i) in band.order.iter().enumerate() {
                    self.x_new[i as usize] = y[r];
                }
            }
            LinearSolver::Cg(diag) => {
                cg_solve(g, p, &g.k, ctx.a, diag, &rhs, &mut self.x_new);
            }
            LinearSolver::Sparse(sp) => {
                let nf = sp.order.len();
                let mut b = faer::Mat::<Real>::from_fn(nf, 3, |r, c| rhs[sp.order[r] as usize][c]);
                sp.llt.solve_in_place(b.as_mut());
                for (r, &i) in sp.order.iter().enumerate() {
                    self.x_new[i as usize] = Vec3::new(b[(r, 0)], b[(r, 1)], b[(r, 2)]);
                }
            }
            LinearSolver::TwoLevel(tl) => {
                let b: Vec<Vec3> = tl.order.iter().map(|&i| rhs[i as usize]).collect();
                let mut y: Vec<Vec3> = tl.order.iter().map(|&i| p.x[i as usize]).collect();
                let it = tl.mg.solve(&b, &mut y, super::multigrid::REL_TOL);
                super::profile::count_iterations(it);
                for (r, &i) in tl.order.iter().enumerate() {
                    self.x_new[i as usize] = y[r];
                }
            }
        }
        super::profile::add(super::profile::SOLVE, t0);
        Ok(())
    }

    /// The system matrix of the free particles, lower triangle in compressed columns, and the
    /// row → particle order: (a M + Σ_k k_k P_kᵀ M_k P_k + affine Hessian), one scalar block
    /// shared by the three coordinates.
    fn assemble(&self, st: &State, a: Real) -> (Vec<u32>, Vec<usize>, Vec<usize>, Vec<Real>) {
        let g = &st.groups;
        let p = &st.particles;
        let n = st.len();
        let order: Vec<u32> = (0..n as u32).filter(|&i| !p.pinned[i as usize]).collect();
        let mut row = vec![u32::MAX; n];
        for (r, &i) in order.iter().enumerate() {
            row[i as usize] = r as u32;
        }
        let nf = order.len();
        // Affine couplings, lower part, by column.
        let mut aff: Vec<Vec<(u32, Real)>> = Vec::new();
        if self.affine.is_active() {
            aff = vec![Vec::new(); nf];
            self.affine.for_each_pair(g, |ia, ib, v| {
                let (c, r) = (row[ia], row[ib]);
                if c != u32::MAX && r != u32::MAX && r > c {
                    aff[c as usize].push((r, v));
                }
            });
        }
        let mut acc = vec![0.0; nf];
        let mut touched: Vec<u32> = Vec::new();
        let mut col_ptr = Vec::with_capacity(nf + 1);
        let mut row_idx = Vec::new();
        let mut vals = Vec::new();
        col_ptr.push(0);
        for (c, &i) in order.iter().enumerate() {
            let i = i as usize;
            let w = p.weight[i];
            let mut d = a * w + self.affine.diag(i);
            for &mm in &g.p_members[g.of_particle(i)] {
                let k = g.group_of[mm as usize] as usize;
                let (kk, mass) = (g.k[k], g.rest[k].mass);
                d += kk * w * (1.0 - w / mass);
                for &j in &g.members[g.range(k)] {
                    let r = row[j as usize];
                    if r != u32::MAX && r as usize > c {
                        if acc[r as usize] == 0.0 {
                            touched.push(r);
                        }
                        acc[r as usize] -= kk * w * p.weight[j as usize] / mass;
                    }
                }
            }
            if let Some(list) = aff.get(c) {
                for &(r, v) in list {
                    if acc[r as usize] == 0.0 {
                        touched.push(r);
                    }
                    acc[r as usize] += v;
                }
            }
            touched.sort_unstable();
            touched.dedup();
            row_idx.push(c);
            vals.push(d);
            for &r in &touched {
                row_idx.push(r as usize);
                vals.push(acc[r as usize]);
                acc[r as usize] = 0.0;
            }
            touched.clear();
            col_ptr.push(row_idx.len());
        }
        (order, col_ptr, row_idx, vals)
    }

    fn build_two_level(&self, st: &State, a: Real) -> Result<LinearSolver> {
        let (order, col_ptr, row_idx, vals) = self.assemble(st, a);
        if order.is_empty() {
            return self.build_sparse(st, a);
        }
        match super::multigrid::TwoLevel::new(st, &order, &col_ptr, &row_idx, &vals) {
            Ok(mg) => Ok(LinearSolver::TwoLevel(Box::new(TwoLevelSolver {
                mg,
                order,
            }))),
            // A singular system (or a degenerate coarse grid): the direct factorisation
            // reports it, or solves it.
            Err(e) => {
                if std::env::var_os("OPSIM_MG_DEBUG").is_some() {
                    eprintln!("two-level: {e}");
                }
                self.build_sparse(st, a)
            }
        }
    }

    fn build_sparse(&self, st: &State, a: Real) -> Result<LinearSolver> {
        let (order, col_ptr, row_idx, vals) = self.assemble(st, a);
        let singular = |e: String| {
            Error::new(format!(
                "physical: the system is singular ({e}); a body without pinned particles has \
                 no static equilibrium under gravity"
            ))
        };
        let pos: Vec<Vec3> = order
            .iter()
            .map(|&i| st.particles.x_rest[i as usize])
            .collect();
        let sym = super::ordering::analyse_particles(&pos, 1, &col_ptr, &row_idx)
            .map_err(|e| Error::new(format!("physical: sparse Cholesky: {e}")))?;
        let llt =
            super::ordering::Factor::numeric(sym, &col_ptr, &row_idx, &vals).map_err(singular)?;
        Ok(LinearSolver::Sparse(SparseLlt { llt, order }))
    }

    fn build_solver(&self, st: &State, a: Real) -> Result<LinearSolver> {
        self.build_with(st, a, method())
    }

    #[allow(clippy::needless_range_loop)]
    fn build_with(&self, st: &State, a: Real, m: DirectMethod) -> Result<LinearSolver> {
        match m {
            DirectMethod::Sparse => return self.build_sparse(st, a),
            DirectMethod::TwoLevel => return self.build_two_level(st, a),
            DirectMethod::Auto => {
                let free = st.particles.pinned.iter().filter(|&&p| !p).count();
                return if free >= AUTO_MIN_ROWS {
                    self.build_two_level(st, a)
                } else {
                    self.build_sparse(st, a)
                };
            }
            DirectMethod::Band => {}
        }
        let g = &st.groups;
        let p = &st.particles;
        let k = &g.k;
        let n = st.len();
        // Order the free particles body by body along each body's longest rest extent.
        let mut order: Vec<u32> = Vec::with_capacity(n);
        for b in &st.bodies {
            let r = b.start..b.start + b.count;
            let (mut lo, mut hi) = (Vec3::repeat(Real::INFINITY), Vec3::repeat(-Real::INFINITY));
            for i in r.clone() {
                lo = lo.inf(&p.x_rest[i]);
                hi = hi.sup(&p.x_rest[i]);
            }
            let axis = (hi - lo).imax();
            let mut idx: Vec<u32> = r.filter(|&i| !p.pinned[i]).map(|i| i as u32).collect();
            idx.sort_by(|&u, &v| {
                p.x_rest[u as usize][axis]
                    .total_cmp(&p.x_rest[v as usize][axis])
                    .then(u.cmp(&v))
            });
            order.extend(idx);
        }
        let mut row = vec![u32::MAX; n];
        for (r, &i) in order.iter().enumerate() {
            row[i as usize] = r as u32;
        }
        let mut bw = 0usize;
        for kk in 0..g.len() {
            let rows = g
                .range(kk)
                .map(|m| row[g.members[m] as usize])
                .filter(|&r| r != u32::MAX);
            let (mut lo, mut hi) = (u32::MAX, 0u32);
            for r in rows {
                lo = lo.min(r);
                hi = hi.max(r);
            }
            if lo != u32::MAX {
                bw = bw.max((hi - lo) as usize);
            }
        }
        let nf = order.len();
        // Diagonal (always needed: CG preconditioner, and the band's diagonal).
        let mut diag = vec![0.0; n];
        for i in 0..n {
            if p.pinned[i] {
                continue;
            }
            let w = p.weight[i];
            let mut d = a * w;
            for &mm in &g.p_members[g.of_particle(i)] {
                let kk = g.group_of[mm as usize] as usize;
                d += k[kk] * w * (1.0 - w / g.rest[kk].mass);
            }
            d += self.affine.diag(i);
            diag[i] = d;
        }
        if nf * (bw + 1) > MAX_BAND_ENTRIES && self.affine.is_active() {
            return Err(Error::new(format!(
                "physical: affine terms need the banded direct solver, but the band has {} \
                 entries (limit {MAX_BAND_ENTRIES})",
                nf * (bw + 1)
            )));
        }
        if nf * (bw + 1) > MAX_BAND_ENTRIES {
            return Ok(LinearSolver::Cg(diag));
        }
        let mut band = Band {
            n: nf,
            bw,
            l: vec![0.0; nf * (bw + 1)],
            order,
        };
        for r in 0..nf {
            let ix = band.idx(r, r);
            band.l[ix] += diag[band.order[r] as usize];
        }
        for kk in 0..g.len() {
            let mass = g.rest[kk].mass;
            let mem: Vec<(usize, Real)> = g
                .range(kk)
                .filter_map(|m| {
                    let i = g.members[m] as usize;
                    (row[i] != u32::MAX).then(|| (row[i] as usize, p.weight[i]))
                })
                .collect();
            for &(ra, wa) in &mem {
                for &(rb, wb) in &mem {
                    if rb < ra {
                        let ix = band.idx(ra, rb);
                        band.l[ix] -= k[kk] * wa * wb / mass;
                    }
                }
            }
        }
        self.affine.for_each_pair(g, |ia, ib, v| {
            let (ra, rb) = (row[ia], row[ib]);
            if ra != u32::MAX && rb != u32::MAX && rb < ra {
                let ix = band.idx(ra as usize, rb as usize);
                band.l[ix] += v;
            }
        });
        band.factor().map_err(|r| {
            let i = band.order[r] as usize;
            Error::new(format!(
                "physical: the system is singular at particle {i} (a body without pinned \
                 particles has no static equilibrium under gravity)"
            ))
        })?;
        Ok(LinearSolver::Band(band))
    }
}

/// Lower band of a symmetric positive definite matrix, factored in place (L Lᵀ).
#[derive(Clone)]
pub(crate) struct Band {
    n: usize,
    bw: usize,
    l: Vec<Real>,
    /// Row → particle.
    order: Vec<u32>,
}

impl Band {
    #[inline]
    fn idx(&self, r: usize, c: usize) -> usize {
        r * (self.bw + 1) + (c + self.bw - r)
    }

    /// Cholesky in place; Err(row) where a pivot is not positive.
    fn factor(&mut self) -> std::result::Result<(), usize> {
        let (n, bw) = (self.n, self.bw);
        for r in 0..n {
            let r0 = r.saturating_sub(bw);
            for c in r0..=r {
                // Σ_{k=r0}^{c−1} L[r][k] L[c][k] (row c's band starts at c − bw ≤ r0).
                let (ir, ic) = (self.idx(r, r0), self.idx(c, r0));
                let mut s = self.l[self.idx(r, c)];
                for t in 0..c - r0 {
                    s -= self.l[ir + t] * self.l[ic + t];
                }
                if c == r {
                    let scale = self.l[self.idx(r, r)].abs().max(Real::MIN_POSITIVE);
                    if s.is_nan() || s <= 1e-13 * scale {
                        return Err(r);
                    }
                    let ix = self.idx(r, r);
                    self.l[ix] = s.sqrt();
                } else {
                    let ix = self.idx(r, c);
                    self.l[ix] = s / self.l[self.idx(c, c)];
                }
            }
        }
        Ok(())
    }

    /// Solve L Lᵀ y = b in place (three right-hand sides).
    #[allow(clippy::needless_range_loop)]
    fn solve(&self, y: &mut [Vec3]) {
        let (n, bw) = (self.n, self.bw);
        for r in 0..n {
            let r0 = r.saturating_sub(bw);
            let mut s = y[r];
            let base = self.idx(r, r0);
            for (t, yk) in y[r0..r].iter().enumerate() {
                s -= self.l[base + t] * yk;
            }
            y[r] = s / self.l[self.idx(r, r)];
        }
        for r in (0..n).rev() {
            let mut s = y[r];
            for i in r + 1..(r + bw + 1).min(n) {
                s -= self.l[self.idx(i, r)] * y[i];
            }
            y[r] = s / self.l[self.idx(r, r)];
        }
    }
}

/// (a M + L) v for the free particles (v zero at pinned ones).
fn apply_system(g: &Groups, p: &Particles, k: &[Real], a: Real, v: &[Vec3], out: &mut [Vec3]) {
    let c: Vec<Vec3> = (0..g.len())
        .into_par_iter()
        .with_min_len(PAR_MIN / 8)
        .map(|kk| {
            let mut s = Vec3::zeros();
            for m in g.range(kk) {
                let i = g.members[m] as usize;
                s += p.weight[i] * v[i];
            }
            s / g.rest[kk].mass
        })
        .collect();
    out.par_iter_mut()
        .enumerate()
        .with_min_len(PAR_MIN)
        .for_each(|(i, o)| {
            if p.pinned[i] {
                *o = Vec3::zeros();
                return;
            }
            let w = p.weight[i];
            let mut s = a * w * v[i];
            for &mm in &g.p_members[g.of_particle(i)] {
                let kk = g.group_of[mm as usize] as usize;
                s += k[kk] * w * (v[i] - c[kk]);
            }
            *o = s;
        });
}

/// Jacobi-preconditioned conjugate gradients on the free particles, warm-started from `x`
/// (pinned entries of `x` are kept and their coupling is already in `rhs`).
fn cg_solve(
    g: &Groups,
    p: &Particles,
    k: &[Real],
    a: Real,
    diag: &[Real],
    rhs: &[Vec3],
    x: &mut [Vec3],
) {
    let n = x.len();
    let mut v: Vec<Vec3> = (0..n)
        .map(|i| if p.pinned[i] { Vec3::zeros() } else { x[i] })
        .collect();
    let mut ax = vec![Vec3::zeros(); n];
    apply_system(g, p, k, a, &v, &mut ax);
    let mut r: Vec<Vec3> = (0..n)
        .map(|i| {
            if p.pinned[i] {
                Vec3::zeros()
            } else {
                rhs[i] - ax[i]
            }
        })
        .collect();
    let pre = |r: &[Vec3], z: &mut [Vec3]| {
        for i in 0..n {
            z[i] = if diag[i] > 0.0 {
                r[i] / diag[i]
            } else {
                Vec3::zeros()
            };
        }
    };
    let mut z = vec![Vec3::zeros(); n];
    pre(&r, &mut z);
    let mut d = z.clone();
    let mut rz = dot(&r, &z);
    let b2 = dot(rhs, rhs).max(Real::MIN_POSITIVE);
    for _ in 0..(10 * n).max(100) {
        if dot(&r, &r) <= 1e-26 * b2 {
            break;
        }
        apply_system(g, p, k, a, &d, &mut ax);
        let alpha = rz / dot(&d, &ax);
        for i in 0..n {
            v[i] += alpha * d[i];
            r[i] -= alpha * ax[i];
        }
        pre(&r, &mut z);
        let rz2 = dot(&r, &z);
        let beta = rz2 / rz;
        rz = rz2;
        for i in 0..n {
            d[i] = z[i] + beta * d[i];
        }
    }
    for i in 0..n {
        if !p.pinned[i] {
            x[i] = v[i];
        }
    }
}

/// Solve the direct step's system (a M + Σ_k k_k P_kᵀ M_k P_k + affine Hessian) x = b with the
/// given solver, warm-started from `x` (one entry per particle; pinned entries of `x` are kept,
/// their coupling must be in `b`, which is ignored at pinned particles). The two-level solve
/// stops at the residual reduction `tol`. Returns the iterations (0 for factorisations).
/// For tests against an independent reference.
#[doc(hidden)]
pub fn solve_global_system(
    st: &State,
    a: Real,
    method: DirectMethod,
    b: &[Vec3],
    x: &mut [Vec3],
    tol: Real,
) -> Result<usize> {
    let n = st.len();
    if b.len() != n || x.len() != n {
        return Err(Error::new(format!(
            "b, x: expected {n} entries, got {} and {}",
            b.len(),
            x.len()
        )));
    }
    let mut ps = PhysSolver::default();
    ps.prepare(st);
    let solver = ps.build_with(st, a, method)?;
    match solver {
        LinearSolver::Sparse(sp) => {
            let nf = sp.order.len();
            let mut m = faer::Mat::<Real>::from_fn(nf, 3, |r, c| b[sp.order[r] as usize][c]);
            sp.llt.solve_in_place(m.as_mut());
            for (r, &i) in sp.order.iter().enumerate() {
                x[i as usize] = Vec3::new(m[(r, 0)], m[(r, 1)], m[(r, 2)]);
            }
            Ok(0)
        }
        LinearSolver::TwoLevel(tl) => {
            let bb: Vec<Vec3> = tl.order.iter().map(|&i| b[i as usize]).collect();
            let mut y: Vec<Vec3> = tl.order.iter().map(|&i| x[i as usize]).collect();
            let it = tl.mg.solve(&bb, &mut y, tol);
            for (r, &i) in tl.order.iter().enumerate() {
                x[i as usize] = y[r];
            }
            Ok(it)
        }
        LinearSolver::Band(band) => {
            let mut y: Vec<Vec3> = band.order.iter().map(|&i| b[i as usize]).collect();
            band.solve(&mut y);
            for (r, &i) in band.order.iter().enumerate() {
                x[i as usize] = y[r];
            }
            Ok(0)
        }
        LinearSolver::Cg(diag) => {
            let g = &st.groups;
            cg_solve(g, &st.particles, &g.k, a, &diag, b, x);
            Ok(0)
        }
    }
}

/// Size and cost of a sparse factor (`factor_stats`).
#[doc(hidden)]
#[derive(Clone, Copy, Debug)]
pub struct FactorStats {
    /// Rows of the factored matrix.
    pub rows: usize,
    /// Entries of the factor L (faer's storage, supernodes' dense blocks included).
    pub nnz: usize,
    /// Ordering and symbolic analysis, seconds.
    pub analyse_s: f64,
    /// Numeric factorisation, seconds.
    pub factor_s: f64,
    /// One solve with `rhs` right-hand sides, seconds (mean of at least `reps`).
    pub solve_s: f64,
}

/// CPU time of the calling thread, seconds (Linux `/proc/thread-self/schedstat`; wall time
/// elsewhere): serial work timed regardless of how a shared machine time-slices its cores.
fn thread_cpu_s(wall: std::time::Instant) -> f64 {
    std::fs::read_to_string("/proc/thread-self/schedstat")
        .ok()
        .and_then(|s| s.split_whitespace().next()?.parse::<f64>().ok())
        .map_or_else(|| wall.elapsed().as_secs_f64(), |ns| ns * 1e-9)
}

/// The direct step's scalar system A_L of `st` (1/h² = `a`), or with `dofs` = 3 its pattern
/// with dense 3×3 blocks — the pattern of the quasi-Newton step's Hessian H₀ = a M + K₀ (the
/// free particles sharing a group), values A_L ⊗ (I₃ + J₃/10), positive definite — factored
/// with the current [`super::ordering::factor_ordering`]: sizes and the thread's CPU times.
/// For the ordering benchmark (`examples/global_step factor`).
#[doc(hidden)]
pub fn factor_stats(
    st: &State,
    a: Real,
    dofs: usize,
    rhs: usize,
    reps: usize,
) -> Result<FactorStats> {
    let mut ps = PhysSolver::default();
    ps.prepare(st);
    let (order, col_ptr, row_idx, vals) = ps.assemble(st, a);
    let (col_ptr, row_idx, vals) = if dofs == 3 {
        let nf = order.len();
        let mut cp = vec![0usize];
        let (mut ri, mut vs) = (Vec::new(), Vec::new());
        for c in 0..nf {
            for d in 0..3 {
                for k in col_ptr[c]..col_ptr[c + 1] {
                    let r = row_idx[k];
                    let e0 = if r == c { d } else { 0 };
                    for e in e0..3 {
                        ri.push(3 * r + e);
                        vs.push(vals[k] * if d == e { 1.1 } else { 0.1 });
                    }
                }
                cp.push(ri.len());
            }
        }
        (cp, ri, vs)
    } else {
        (col_ptr, row_idx, vals)
    };
    let pos: Vec<Vec3> = order
        .iter()
        .map(|&i| st.particles.x_rest[i as usize])
        .collect();
    let w0 = std::time::Instant::now();
    let now = || thread_cpu_s(w0);
    let t = now();
    let sym =
        super::ordering::analyse_particles(&pos, dofs, &col_ptr, &row_idx).map_err(Error::new)?;
    let analyse_s = now() - t;
    // Repeated until 0.2 s of CPU time (the thread clock advances in scheduler ticks).
    let t = now();
    let mut f = super::ordering::Factor::numeric(sym.clone(), &col_ptr, &row_idx, &vals)
        .map_err(Error::new)?;
    let mut count = 1;
    while now() - t < 0.2 {
        f = super::ordering::Factor::numeric(sym.clone(), &col_ptr, &row_idx, &vals)
            .map_err(Error::new)?;
        count += 1;
    }
    let factor_s = (now() - t) / count as f64;
    let n = col_ptr.len() - 1;
    let mut b = faer::Mat::<Real>::from_fn(n, rhs, |r, c| ((r * 7 + c * 3) % 11) as Real);
    let t = now();
    let mut count = 0;
    while count < reps.max(1) || now() - t < 0.2 {
        f.solve_in_place(b.as_mut());
        count += 1;
    }
    let solve_s = (now() - t) / count as f64;
    if std::env::var("GS_F32").is_ok_and(|v| v == "1") {
        let f32f = super::ordering::Factor::factor_f32(f.sym(), &col_ptr, &row_idx, &vals)
            .map_err(Error::new)?;
        let mut b = faer::Mat::<f32>::from_fn(n, rhs, |r, c| ((r * 7 + c * 3) % 11) as f32);
        let t = now();
        let mut count = 0;
        while count < reps.max(1) || now() - t < 0.2 {
            f32f.solve_in_place(b.as_mut());
            count += 1;
        }
        eprintln!("f32 solve {:.2} ms", (now() - t) / count as f64 * 1e3);
    }
    Ok(FactorStats {
        rows: n,
        nnz: f.nnz(),
        analyse_s,
        factor_s,
        solve_s,
    })
}
