//! Static equilibrium by a preconditioned Newton–Krylov iteration on the spring-frame energy.
//!
//! [`super::PhysSolver::solve_static`] minimises Φ(x) = E(x) − Σ_i m_i g·x_i with the pinned
//! particles fixed. The local–global iteration ([`super::PhysSolver::iterate`]) does so with the
//! constant matrix L = Σ_k k_k P_kᵀ M_k P_k + the affine terms' b_iᵀ N b_j (isotropic, one scalar
//! block for the three coordinates) in place of the Hessian H = ∇²E. Its rate is
//! 1 − λ_min(L⁻¹ H); with the volume terms of a nearly incompressible material (w = 3 λ V, λ/μ = 9
//! at ν = 0.45) L carries w on all nine entries of each fit F while H carries it on tr ε only,
//! so the deviatoric (bending) modes of a slender body converge at a rate near 1 and Anderson
//! mixing stalls: on a 4-across cylinder at ν = 0.45 the residual is still above 1e-5 after
//! 300 iterations, where the iteration below reaches 1e-8 in at most 10 Newton steps, and under
//! full gravity a blue-noise one does not converge where Newton takes at most 40 steps
//! (`tests/test_material_statics.py`; a bar with volume terms at ν = 0.45:
//! `crates/opsim-core/tests/static_newton.rs`).
//!
//! Here instead (inexact Newton [DS96 §6], truncated CG [ST83]):
//!
//! * **preconditioner**: the Hessian K₀ = ∇²E at the starting state, sparse (particles couple
//!   only through a common group), assembled by central differences of the exact gradient
//!   (frames at their equilibrium, so ∇E is the envelope gradient of the model) with a
//!   distance-2 colouring of the coupling graph: columns whose particles share no neighbour are
//!   perturbed together [CM83]; factored once by sparse Cholesky (a diagonal shift is added if
//!   the start is not a minimum). In the linear regime K₀ is the K of K u = f, so the first
//!   Newton step is the linear solution;
//! * **Newton step**: H(x) d = −∇Φ(x) by conjugate gradients preconditioned with K₀, Hessian
//!   products H v by central differences of ∇E along v, stopped at a forcing tolerance
//!   η = min(0.1, 0.1 √ρ) of the residual (ρ the relative residual) or at negative curvature
//!   (Steihaug's truncation: the last descent iterate, or the preconditioned gradient);
//! * **line search**: backtracking on α ∈ {1, ½, …}, accepting a sufficient decrease of Φ
//!   (Armijo, 10⁻⁴) or of ‖∇Φ‖ — near the solution Φ's decrease falls below its rounding
//!   while the residual still resolves it;
//! * K₀ is re-assembled at the current state when a Newton step needed more than
//!   [`REFRESH_CG`] CG iterations (large deformation moved H away from K₀).
//!
//! Newton is used for bodies with affine terms (volume, surface completion, goal modes: where
//! L and H part) under the default linear-solver choice; spring-only bodies, whose L is close
//! to H, keep the local–global iteration. The preconditioner holds 9 entries per pair of coupled particles; above [`MAX_ENTRIES`]
//! (about 2,500 free particles with 27-member groups) the solve keeps the local–global
//! iteration, whose memory is that of the isotropic factor. The iteration handles positions
//! only: bodies with free oriented particles (whose
//! orientations are variables of Φ too) and any global step other than the direct one or
//! acceleration other than Anderson (the default) keep the local–global iteration, which is
//! also the fall-back when a line search fails.
//!
//! * [DS96] Dennis, Schnabel. Numerical methods for unconstrained optimization and nonlinear
//!   equations. SIAM 1996.
//! * [ST83] Steihaug. The conjugate gradient method and trust regions in large scale
//!   optimization. SIAM J. Numer. Anal. 20 (1983).
//! * [CM83] Coleman, Moré. Estimation of sparse Jacobian matrices and graph coloring problems.
//!   SIAM J. Numer. Anal. 20 (1983).

use super::{profile, Ctx, PhysSolver};
use crate::error::{Error, Result};
use crate::math::{Real, Vec3};
use crate::settings::{Acceleration, GlobalStep, StaticOptions};
use crate::state::State;
use crate::step::{det_dot, PAR_MIN};
use rayon::prelude::*;

/// CG iterations per Newton step at most.
const MAX_CG: usize = 200;
/// A Newton step that took more CG iterations than this re-assembles the preconditioner.
const REFRESH_CG: usize = 25;
/// Backtracking halvings at most.
const MAX_HALVINGS: usize = 30;
/// Finite-difference step relative to the body's extent.
const FD_REL: Real = 1e-6;
/// Largest preconditioner (entries of the full 3N × 3N pattern) that is assembled.
const MAX_ENTRIES: usize = 20_000_000;

/// How [`super::PhysSolver::solve_static`] iterates.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum StaticMethod {
    /// Newton–Krylov (this module) where it applies, else the local–global iteration.
    #[default]
    Newton,
    /// The local–global iteration with the options' global step and acceleration.
    LocalGlobal,
}

impl StaticMethod {
    /// Parse "newton" or "local-global".
    pub fn parse(s: &str) -> Result<StaticMethod> {
        match s {
            "newton" => Ok(StaticMethod::Newton),
            "local-global" => Ok(StaticMethod::LocalGlobal),
            _ => Err(Error::new(format!(
                "method: unknown static method {s:?}; expected 'newton' or 'local-global'"
            ))),
        }
    }
}

/// The factored preconditioner K₀ (+ a M in a time step) over the free coordinates (3 per free
/// particle).
pub(super) struct Precond {
    llt: HessFactor,
    /// Free particle → its row block, u32::MAX for pinned particles.
    row: Vec<u32>,
    nf: usize,
}

/// The Hessian's factor: double precision for the static solve; the time step's H₀ in single
/// precision where [`super::ordering::single_precision_hessian`] says so.
enum HessFactor {
    F64(super::ordering::Factor),
    F32(super::ordering::Factor32),
}

impl Precond {
    /// z = K₀⁻¹ r (zero at pinned particles).
    pub(super) fn solve(&self, r: &[Vec3], z: &mut [Vec3]) {
        match &self.llt {
            HessFactor::F64(f) => {
                let mut b = faer::Mat::<Real>::zeros(3 * self.nf, 1);
                self.scatter(r, |k, v| b[(k, 0)] = v);
                f.solve_in_place(b.as_mut());
                self.gather(z, |k| b[(k, 0)]);
            }
            HessFactor::F32(f) => {
                let mut b = faer::Mat::<f32>::zeros(3 * self.nf, 1);
                self.scatter(r, |k, v| b[(k, 0)] = v as f32);
                f.solve_in_place(b.as_mut());
                self.gather(z, |k| Real::from(b[(k, 0)]));
            }
        }
    }

    fn scatter(&self, r: &[Vec3], mut set: impl FnMut(usize, Real)) {
        for (i, &rw) in self.row.iter().enumerate() {
            if rw != u32::MAX {
                for (c, &v) in r[i].iter().enumerate() {
                    set(3 * rw as usize + c, v);
                }
            }
        }
    }

    fn gather(&self, z: &mut [Vec3], get: impl Fn(usize) -> Real) {
        for (i, &rw) in self.row.iter().enumerate() {
            z[i] = if rw == u32::MAX {
                Vec3::zeros()
            } else {
                let o = 3 * rw as usize;
                Vec3::new(get(o), get(o + 1), get(o + 2))
            };
        }
    }
}

fn norm(v: &[Vec3]) -> Real {
    det_dot(v, v).sqrt()
}

impl PhysSolver {
    /// The static solve's iteration: Newton–Krylov where it applies (see the module), the
    /// local–global iteration otherwise or when Newton's line search fails. Returns
    /// (iterations, relative residual).
    pub(crate) fn static_iterate(
        &mut self,
        st: &mut State,
        ctx: &Ctx,
        opts: &StaticOptions,
        method: StaticMethod,
        mut probe: Option<(&[usize], &mut Vec<Vec3>)>,
    ) -> Result<(usize, Real)> {
        // Without affine terms L is close to H and the local–global iteration converges; a
        // linear solver forced by `set_direct_method` is there to be measured in it.
        let newton = method == StaticMethod::Newton
            && self.affine.is_active()
            && super::direct_method() == super::DirectMethod::Auto
            && self.global_step(opts.global) == GlobalStep::Direct
            && matches!(opts.acceleration, Acceleration::Anderson { .. })
            && !(0..st.len()).any(|i| st.particles.oriented[i] && !st.particles.pinned[i]);
        let mut done = 0;
        if newton {
            let (it, res, ok) = self.newton_static(st, ctx, opts, probe.as_mut())?;
            if ok || it >= opts.max_iterations {
                return Ok((it, res));
            }
            done = it;
            // The local–global iteration records its own starting point again.
            if let Some((_, out)) = probe.as_mut() {
                out.pop();
            }
        }
        let (it, res) = self.iterate(
            st,
            ctx,
            opts.global,
            opts.acceleration,
            opts.max_iterations - done,
            Some(opts.tol),
            None,
            None,
            probe,
            None,
        )?;
        Ok((done + it, res))
    }

    /// ∂Φ/∂x = ∂E/∂x − M f at the free particles (zero at pinned ones) for the current
    /// positions, frames and projections updated first.
    fn static_gradient(&mut self, st: &mut State, f: Vec3, out: &mut [Vec3]) {
        self.objective_gradient(st, 0.0, f, out);
    }

    /// ∂Φ/∂x = ∂E/∂x + M (a (x − x̃) − f) at the free particles (zero at pinned ones), frames
    /// and projections updated first: a = 0 is the static objective (x̃ unused), a > 0 a time
    /// step's ([`super::newton`]).
    pub(super) fn objective_gradient(
        &mut self,
        st: &mut State,
        a: Real,
        f: Vec3,
        out: &mut [Vec3],
    ) {
        let t0 = profile::now();
        self.local(st);
        profile::add(profile::LOCAL, t0);
        let t0 = profile::now();
        let p = &st.particles;
        let this = &*self;
        let stv = &*st;
        out.par_iter_mut()
            .enumerate()
            .with_min_len(PAR_MIN)
            .for_each(|(i, o)| {
                let m = p.weight[i];
                *o = if p.pinned[i] {
                    Vec3::zeros()
                } else if a == 0.0 {
                    this.gradient(stv, i) - m * f
                } else {
                    this.gradient(stv, i) + m * (a * (p.x[i] - this.x_tilde[i]) - f)
                };
            });
        profile::add(profile::RHS, t0);
    }

    /// H v by central differences of ∂E/∂x along v (v zero at pinned particles), about x0;
    /// leaves the positions at x0 (frames stale).
    #[allow(clippy::too_many_arguments)]
    fn hess_vec(
        &mut self,
        st: &mut State,
        f: Vec3,
        x0: &[Vec3],
        v: &[Vec3],
        step: Real,
        scratch: &mut [Vec3],
        out: &mut [Vec3],
    ) {
        let vmax = v.iter().map(|w| w.amax()).fold(0.0, Real::max);
        if vmax == 0.0 || !vmax.is_finite() {
            out.fill(Vec3::zeros());
            return;
        }
        let e = step / vmax;
        for (s, sign) in [(0, 1.0), (1, -1.0)] {
            for ((x, a), b) in st.particles.x.iter_mut().zip(x0).zip(v) {
                *x = a + sign * e * b;
            }
            if s == 0 {
                self.static_gradient(st, f, out);
            } else {
                self.static_gradient(st, f, scratch);
            }
        }
        for (o, m) in out.iter_mut().zip(scratch.iter()) {
            *o = (*o - m) / (2.0 * e);
        }
        st.particles.x.copy_from_slice(x0);
    }

    /// K₀ = ∇²E at the current state over the free coordinates by central differences of the
    /// gradient, distance-2 coloured, plus a M on the diagonal (a = 1/h² in a time step, 0 in
    /// statics); symmetrised and factored (shifted if not positive definite). None if no shift
    /// makes it factor, or if the assembly would take more than `max_work` particle-gradient
    /// evaluations (colours × particles). Leaves the positions as they were.
    pub(super) fn static_precond(
        &mut self,
        st: &mut State,
        f: Vec3,
        step: Real,
        a: Real,
        max_work: usize,
    ) -> Option<Precond> {
        let np = st.len();
        let g = &st.groups;
        let pinned = &st.particles.pinned;
        let mut row = vec![u32::MAX; np];
        let mut nf = 0usize;
        for i in 0..np {
            if !pinned[i] {
                row[i] = nf as u32;
                nf += 1;
            }
        }
        if nf == 0 {
            return None;
        }
        // Free particles sharing a group with i (i included): where ∂E/∂x_i depends on.
        let nb: Vec<Vec<u32>> = (0..np)
            .into_par_iter()
            .with_min_len(PAR_MIN)
            .map(|i| {
                if pinned[i] {
                    return Vec::new();
                }
                let mut v: Vec<u32> = Vec::new();
                for &mm in &g.p_members[g.of_particle(i)] {
                    let k = g.group_of[mm as usize] as usize;
                    v.extend(
                        g.members[g.range(k)]
                            .iter()
                            .filter(|&&j| !pinned[j as usize]),
                    );
                }
                v.sort_unstable();
                v.dedup();
                v
            })
            .collect();
        if nb.iter().map(|v| 9 * v.len()).sum::<usize>() > MAX_ENTRIES {
            return None;
        }
        // Greedy distance-2 colouring: no free particle neighbours two of one colour.
        let mut colour = vec![usize::MAX; np];
        let mut seen: Vec<usize> = Vec::new();
        let mut classes: Vec<Vec<usize>> = Vec::new();
        for i in 0..np {
            if pinned[i] {
                continue;
            }
            for &r in &nb[i] {
                for &j in &nb[r as usize] {
                    let c = colour[j as usize];
                    if c != usize::MAX {
                        seen[c] = i + 1;
                    }
                }
            }
            let c = (0..classes.len())
                .find(|&c| seen[c] != i + 1)
                .unwrap_or(classes.len());
            if c == classes.len() {
                classes.push(Vec::new());
                seen.push(0);
            }
            classes[c].push(i);
            colour[i] = c;
        }
        if classes.len().saturating_mul(np) > max_work {
            return None;
        }
        // Columns of K by differences, full pattern: cols[3 row(i) + d] = [(row dof, value)].
        let x0 = st.particles.x.clone();
        let mut cols: Vec<Vec<(usize, Real)>> = vec![Vec::new(); 3 * nf];
        let (mut gp, mut gm) = (vec![Vec3::zeros(); np], vec![Vec3::zeros(); np]);
        // The time step's H₀ (single precision) by forward differences from one gradient at
        // x0 — half the passes; its O(step) error (~1e-5 relative) is, like its rounding, a
        // departure from the Hessian the L-BFGS pairs correct. The static solve's Hessian, a
        // Newton–Krylov preconditioner, keeps central differences.
        let forward = a > 0.0 && super::ordering::single_precision_hessian();
        if forward {
            st.particles.x.copy_from_slice(&x0);
            self.static_gradient(st, f, &mut gm);
        }
        let signs: &[Real] = if forward { &[1.0] } else { &[1.0, -1.0] };
        let width = if forward { step } else { 2.0 * step };
        for class in &classes {
            for d in 0..3 {
                for &sign in signs {
                    st.particles.x.copy_from_slice(&x0);
                    for &i in class {
                        st.particles.x[i][d] += sign * step;
                    }
                    let out = if sign > 0.0 { &mut gp } else { &mut gm };
                    self.static_gradient(st, f, out);
                }
                for &i in class {
                    let col = &mut cols[3 * row[i] as usize + d];
                    for &j in &nb[i] {
                        let j = j as usize;
                        for e in 0..3 {
                            col.push((3 * row[j] as usize + e, (gp[j][e] - gm[j][e]) / width));
                        }
                    }
                }
            }
        }
        st.particles.x.copy_from_slice(&x0);
        self.local(st);
        for c in cols.iter_mut() {
            c.sort_unstable_by_key(|e| e.0);
        }
        // Lower triangle of (K + Kᵀ)/2 in compressed columns.
        let lookup = |r: usize, c: usize| -> Real {
            let col = &cols[r];
            col.binary_search_by_key(&c, |e| e.0)
                .map(|k| col[k].1)
                .unwrap_or(0.0)
        };
        let mut col_ptr = vec![0usize];
        let mut row_idx = Vec::new();
        let mut vals = Vec::new();
        let mut diag_max: Real = 0.0;
        let wfree: Vec<Real> = (0..np)
            .filter(|&i| !st.particles.pinned[i])
            .map(|i| st.particles.weight[i])
            .collect();
        for (c, col) in cols.iter().enumerate() {
            for &(r, v) in col {
                if r >= c {
                    let s = 0.5 * (v + lookup(r, c));
                    let s = if r == c {
                        // Free particle of this row block: its mass, for the inertia a M.
                        let s = s + a * wfree[c / 3];
                        diag_max = diag_max.max(s.abs());
                        s
                    } else {
                        s
                    };
                    row_idx.push(r);
                    vals.push(s);
                }
            }
            col_ptr.push(row_idx.len());
        }
        if !(diag_max > 0.0 && diag_max.is_finite()) {
            return None;
        }
        let n = 3 * nf;
        let pos: Vec<Vec3> = (0..np)
            .filter(|&i| !st.particles.pinned[i])
            .map(|i| st.particles.x_rest[i])
            .collect();
        let symbolic = super::ordering::analyse_particles(&pos, 3, &col_ptr, &row_idx).ok()?;
        // Diagonal positions, for the shift.
        let diag_pos: Vec<usize> = (0..n).map(|c| col_ptr[c]).collect();
        for shift in [0.0, 1e-8, 1e-6, 1e-4, 1e-2, 1.0] {
            let mut v = vals.clone();
            for &p in &diag_pos {
                v[p] += shift * diag_max;
            }
            let llt = if a > 0.0 && super::ordering::single_precision_hessian() {
                super::ordering::Factor::factor_f32(symbolic.clone(), &col_ptr, &row_idx, &v)
                    .map(HessFactor::F32)
            } else {
                super::ordering::Factor::numeric(symbolic.clone(), &col_ptr, &row_idx, &v)
                    .map(HessFactor::F64)
            };
            if let Ok(llt) = llt {
                return Some(Precond { llt, row, nf });
            }
        }
        None
    }

    /// Newton–Krylov from the current state. Returns (iterations, relative residual, whether
    /// it converged or ran out of iterations normally — false: fall back).
    fn newton_static(
        &mut self,
        st: &mut State,
        ctx: &Ctx,
        opts: &StaticOptions,
        mut probe: Option<&mut (&[usize], &mut Vec<Vec3>)>,
    ) -> Result<(usize, Real, bool)> {
        let f = ctx.f;
        let np = st.len();
        let fnorm = {
            let p = &st.particles;
            crate::step::det_sum(np, |i| {
                if p.pinned[i] {
                    0.0
                } else {
                    (p.weight[i] * f).norm_squared()
                }
            })
            .sqrt()
        };
        let scale = if fnorm > 0.0 { fnorm } else { 1.0 };
        let ext = {
            let x = &st.particles.x;
            let (mut lo, mut hi) = (Vec3::repeat(Real::INFINITY), Vec3::repeat(-Real::INFINITY));
            for v in x {
                lo = lo.inf(v);
                hi = hi.sup(v);
            }
            (hi - lo).amax().max(1e-9)
        };
        let step = FD_REL * ext;
        let mut r = vec![Vec3::zeros(); np];
        self.static_gradient(st, f, &mut r);
        if let Some((idx, out)) = probe.as_mut() {
            out.push(Self::probe_mean(st, idx));
        }
        let mut rn = norm(&r);
        if rn / scale < opts.tol {
            return Ok((0, rn / scale, true));
        }
        let mut energy = self.energy_now(st);
        let Some(mut pre) = self.static_precond(st, f, step, 0.0, usize::MAX) else {
            return Ok((0, rn / scale, false));
        };
        let mut x = st.particles.x.clone();
        let (mut d, mut res, mut z, mut p, mut hp, mut scratch, mut rt) = (
            vec![Vec3::zeros(); np],
            vec![Vec3::zeros(); np],
            vec![Vec3::zeros(); np],
            vec![Vec3::zeros(); np],
            vec![Vec3::zeros(); np],
            vec![Vec3::zeros(); np],
            vec![Vec3::zeros(); np],
        );
        for it in 0..opts.max_iterations {
            // Truncated, preconditioned CG on H d = −r.
            let rel = rn / scale;
            let eta = (0.1 * rel.sqrt()).min(0.1);
            d.fill(Vec3::zeros());
            for (a, b) in res.iter_mut().zip(&r) {
                *a = -b;
            }
            pre.solve(&res, &mut z);
            p.copy_from_slice(&z);
            let mut rz = det_dot(&res, &z);
            let mut cg_its = 0;
            for cg in 0..MAX_CG {
                cg_its = cg + 1;
                self.hess_vec(st, f, &x, &p, step, &mut scratch, &mut hp);
                let php = det_dot(&p, &hp);
                if !(php > 0.0 && php.is_finite()) {
                    if cg == 0 {
                        d.copy_from_slice(&z);
                    }
                    break;
                }
                let a = rz / php;
                for i in 0..np {
                    d[i] += a * p[i];
                    res[i] -= a * hp[i];
                }
                if norm(&res) <= eta * rn {
                    break;
                }
                pre.solve(&res, &mut z);
                let rz2 = det_dot(&res, &z);
                let beta = rz2 / rz;
                rz = rz2;
                for i in 0..np {
                    p[i] = z[i] + beta * p[i];
                }
            }
            let mut slope = det_dot(&r, &d);
            if !(slope < 0.0 && slope.is_finite()) {
                // Not a descent direction (noise in H v): the preconditioned gradient is.
                for (a, b) in res.iter_mut().zip(&r) {
                    *a = -b;
                }
                pre.solve(&res, &mut d);
                slope = det_dot(&r, &d);
                if !(slope < 0.0 && slope.is_finite()) {
                    st.particles.x.copy_from_slice(&x);
                    self.local(st);
                    return Ok((it, rn / scale, false));
                }
            }
            // Backtracking line search.
            let mut alpha = 1.0;
            let mut accepted = None;
            for _ in 0..MAX_HALVINGS {
                for i in 0..np {
                    st.particles.x[i] = x[i] + alpha * d[i];
                }
                self.static_gradient(st, f, &mut rt);
                let e = self.energy_now(st);
                let work = {
                    let pw = &st.particles.weight;
                    let dd = &d;
                    crate::step::det_sum(np, |i| pw[i] * f.dot(&dd[i]))
                };
                let dphi = (e - energy) - alpha * work;
                let rtn = norm(&rt);
                if rtn.is_finite()
                    && dphi.is_finite()
                    && (dphi <= 1e-4 * alpha * slope || rtn <= (1.0 - 1e-4 * alpha) * rn)
                {
                    accepted = Some((e, rtn));
                    break;
                }
                alpha *= 0.5;
            }
            let Some((e, rtn)) = accepted else {
                st.particles.x.copy_from_slice(&x);
                self.local(st);
                return Ok((it, rn / scale, false));
            };
            energy = e;
            rn = rtn;
            std::mem::swap(&mut r, &mut rt);
            x.copy_from_slice(&st.particles.x);
            if let Some((idx, out)) = probe.as_mut() {
                out.push(Self::probe_mean(st, idx));
            }
            if rn / scale < opts.tol {
                return Ok((it + 1, rn / scale, true));
            }
            if cg_its > REFRESH_CG {
                if let Some(q) = self.static_precond(st, f, step, 0.0, usize::MAX) {
                    pre = q;
                }
            }
        }
        Ok((opts.max_iterations, rn / scale, true))
    }
}
