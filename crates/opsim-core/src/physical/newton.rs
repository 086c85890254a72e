//! The time step by quasi-Newton iteration on its objective ([`crate::settings::StepMethod::Newton`]).
//!
//! A step minimises Φ(x) = Σ_i (a m_i/2) |x_i − x̃_i|² + E(x) (`super` module; a = 1/h², h the
//! step or the midpoint's half step, x̃ shifted by a Rayleigh mass term). The local–global
//! iteration with the direct global step is x ← x − A_L⁻¹ ∇Φ(x) with the constant matrix
//! A_L = a M + L, L = Σ_k k_k P_kᵀ M_k P_k + the affine terms' bᵀ N b: a gradient descent
//! preconditioned with A_L. Its rate on a mode is 1 − λ(A_L⁻¹ A) for A = a M + ∇²E, and on a
//! stiff, nearly incompressible body A_L overestimates the bending modes many times (L carries
//! the volume weight 3λV on every entry of a fit where ∇²E carries it on tr ε only, and with
//! frozen rotations L sees bending as stiff as stretching), so those modes — the ones a
//! cantilever's first frequency measures — converge slowly: rubber at Δt = 1/60 is 35 % low in
//! f₁ after 20 rounds (`docs/calibration.md`).
//!
//! Here instead, after Liu, Bouaziz and Kavan [LBK17]: L-BFGS [NW06 Alg. 7.4] on Φ, with
//!
//! * **initial Hessian** H₀ = a M + K₀, K₀ = ∇²E assembled by central differences of the exact
//!   gradient with a distance-2 colouring and factored by sparse Cholesky (the static solve's
//!   preconditioner, [`super::statics`]; here in single precision, which halves the bytes its
//!   solves read — its rounding is one more departure from the Hessian that the curvature
//!   pairs correct — with the ordering of [`super::ordering`]), at the state x_n of the step where the system key
//!   (h, stiffness, pins, body revision, affine terms, damping) last changed. In the linear
//!   regime H₀ is the step's exact Hessian, so one iteration solves the step; [LBK17] use A_L
//!   instead, which is what this keeps where K₀'s assembly would cost more than
//!   [`MAX_HESSIAN_WORK`] particle gradients (large bodies): the global step's own solver
//!   (sparse factor or two-level CG) as H₀⁻¹;
//!   H₀ is re-assembled at the next step's x_n when a first iteration left more than
//!   [`REFRESH_RATIO`] of ‖∇Φ‖ (the body rotated away from where H₀ was assembled), at most
//!   every [`REFRESH_STEPS`] steps;
//! * **memory** [`MEMORY`] curvature pairs (s, y) of the step (reset every step), pairs with
//!   sᵀy ≤ 0 skipped, so the direction stays a descent direction;
//! * **line search**: backtracking from α = 1 on Armijo's condition (10⁻⁴), or a decrease of
//!   ‖∇Φ‖ — near the solution Φ's decrease falls below its rounding while the gradient still
//!   resolves it (as in the static solve).
//!
//! One iteration costs one local step with the gradient and Φ at the trial point and one H₀
//! solve — the cost of a local–global round. The iteration starts, like the local–global one,
//! from x_n + h v, so a body at rest in equilibrium is a fixed point for any iteration count,
//! and the fixed point is the same: ∇Φ = 0 with every frame at its equilibrium.
//!
//! **Scope.** Positions only: a world with free oriented particles (their orientations are
//! variables of Φ too) takes the local–global iteration, as does the legacy Jacobi-CG linear
//! solver. Contact constraints live in the local–global iteration's global step: where a contact
//! is possible (planes, colliders, particle contact on) a contact pass checks the Newton result,
//! and if it moves or touches anything the step continues with the local–global rounds from
//! there; a step after one in which a contact held goes to them directly
//! (`PhysSolver::step_inner`). [`crate::world::World::last_step_newton`] says which ran.
//!
//! * [LBK17] Liu, Bouaziz, Kavan. Quasi-Newton methods for real-time simulation of hyperelastic
//!   materials. ACM Trans. Graph. 36(3), 2017.
//! * [NW06] Nocedal, Wright. Numerical optimization, 2nd ed. Springer 2006.

use super::{profile, statics::Precond, Ctx, PhysSolver};
use crate::error::Result;
use crate::math::{Real, Vec3};
use crate::state::State;
use crate::step::{det_dot, PAR_MIN};
use rayon::prelude::*;
use std::collections::VecDeque;

/// Curvature pairs kept.
pub(crate) const MEMORY: usize = 8;
/// Backtracking halvings at most.
const MAX_HALVINGS: usize = 20;
/// Finite-difference step of the Hessian assembly, relative to the body's extent.
const FD_REL: Real = 1e-6;
/// Largest Hessian assembly (distance-2 colours × particles, each colour 6 gradients) done for
/// H₀; above it H₀ is the local–global matrix. A 16×4×4 bar needs about 4·10⁴, a 10³ cube
/// 7·10⁵, the 20³ cube of `Material.body_box` (19-member groups, 160 colours) 1.3·10⁶, a 30³
/// cube ~4.3·10⁶. At 30³, with the single-precision nested-dissection factor, the assembled H₀
/// costs 1.4× the wall time of a 10-round midpoint step and 2.2 GiB peak memory (0.5 GiB
/// without), but its first step takes 63 s against 5.5 s (one thread, host load ~6); without
/// it that body's midpoint steps stay unconverged and its energy grew ~10³-fold in 120 steps.
pub const MAX_HESSIAN_WORK: usize = 5_000_000;

/// [`MAX_HESSIAN_WORK`], or the hidden override `OPSIM_MAX_HESSIAN_WORK` (a test lowers it so
/// that a small body takes the large-body path; read when H₀ is (re)built).
pub(crate) fn max_hessian_work() -> usize {
    std::env::var("OPSIM_MAX_HESSIAN_WORK")
        .ok()
        .and_then(|v| v.trim().parse().ok())
        .unwrap_or(MAX_HESSIAN_WORK)
}
/// Relative gradient (to its value at the start of the step) below which the step is solved.
const TOL: Real = 1e-13;
/// A first iteration that leaves more than this fraction of the gradient means H₀ is far
/// from the Hessian (large rotation since it was assembled): a later step re-assembles it.
const REFRESH_RATIO: Real = 0.5;
/// With the midpoint scheme, the relative gradient a step must reach whatever its iteration
/// budget: x_{n+1} = 2y − x_n doubles the error of an unconverged midpoint y, and the scheme
/// damps nothing, so a loose solve adds energy step after step — measured on bench_materials'
/// 16×4×4 bar at Δt = 1/60 with the budget alone: gel (E = 1e4, ν = 0.45) at 1 iteration grew
/// to 17× its sag in 200 steps (its steps left a median 5.6e-2 of the gradient, up to 0.66),
/// rubber (1e6, 0.45) at 1 and 2 iterations to 0.99 m and 25× (2 iterations: median 9.2e-3,
/// up to 0.73). A bound of 1e-2 (what the stable budgets, gel 2 and rubber 3, left at most)
/// cured gel but not rubber, whose amplitude still grew after ~100 steps at 3 and 5
/// iterations; 1e-3 kept it within 1.5 % over 200 steps, 1e-4 within 0.8 % at every budget
/// from 1 (4.1 iterations a step on average, 6 at most; gel 3.3).
pub(crate) const MIDPOINT_TOL: Real = 1e-4;
/// The most iterations a midpoint step takes to reach [`MIDPOINT_TOL`], as a multiple of the
/// budget (plus [`MIDPOINT_EXTRA`]): beyond it the step ends where it is.
pub(crate) const MIDPOINT_FACTOR: usize = 4;
pub(crate) const MIDPOINT_EXTRA: usize = 4;
/// The same bound for the local–global rounds of a midpoint step, whose rate on a stiff body
/// is far slower than a quasi-Newton iteration's.
pub(crate) const LG_MIDPOINT_FACTOR: usize = 10;
/// Steps between re-assemblies at least: one costs about 70 iterations on the 16×4×4 bar
/// (135 ms against 1.9 ms for a 3-iteration step, measured), so it is amortised.
const REFRESH_STEPS: u64 = 50;

/// The initial Hessian's inverse, cached with the key of the system it belongs to.
#[derive(Default)]
pub(crate) struct NewtonCache {
    key: Option<super::direct::SolverKey>,
    /// The assembled a M + K₀; None: the local–global matrix.
    hess: Option<std::sync::Arc<Precond>>,
    /// Steps since H₀ was assembled.
    age: u64,
}

impl Clone for NewtonCache {
    fn clone(&self) -> Self {
        NewtonCache {
            key: self.key.clone(),
            hess: self.hess.clone(),
            age: self.age,
        }
    }
}

fn norm(v: &[Vec3]) -> Real {
    det_dot(v, v).sqrt()
}

fn axpy(y: &mut [Vec3], a: Real, x: &[Vec3]) {
    y.par_iter_mut()
        .zip(x.par_iter())
        .with_min_len(PAR_MIN)
        .for_each(|(y, x)| *y += a * x);
}

impl PhysSolver {
    /// ∂Φ/∂x at the free particles (zero at pinned ones), frames updated first.
    fn step_gradient(&mut self, st: &mut State, ctx: &Ctx, out: &mut [Vec3]) {
        self.objective_gradient(st, ctx.a, ctx.f, out);
    }

    /// Make H₀ current for the system of `ctx.a`; false if neither the Hessian nor a
    /// local–global solve is available (the step then takes the local–global iteration).
    pub(crate) fn newton_prepare(&mut self, st: &mut State, ctx: &Ctx) -> Result<bool> {
        let key = self.key(st, ctx.a);
        if self.newton.key.as_ref() != Some(&key) {
            // Assemble at x_n (the state before the prediction): at rest for a body just
            // built, where K₀ is the linear K.
            let x = st.particles.x.clone();
            st.particles.x.copy_from_slice(&self.start.x);
            let ext = {
                let (mut lo, mut hi) =
                    (Vec3::repeat(Real::INFINITY), Vec3::repeat(-Real::INFINITY));
                for v in &st.particles.x {
                    lo = lo.inf(v);
                    hi = hi.sup(v);
                }
                (hi - lo).amax().max(1e-9)
            };
            let hess =
                self.static_precond(st, Vec3::zeros(), FD_REL * ext, ctx.a, max_hessian_work());
            st.particles.x.copy_from_slice(&x);
            self.newton = NewtonCache {
                key: Some(key),
                hess: hess.map(std::sync::Arc::new),
                age: 0,
            };
        }
        self.newton.age += 1;
        if self.newton.hess.is_some() {
            return Ok(true);
        }
        self.ensure_factor(st, ctx.a)?;
        Ok(self
            .solver
            .as_ref()
            .is_some_and(|(_, s)| !matches!(s, super::direct::LinearSolver::Cg(_))))
    }

    /// Whether the step has H₀ assembled (else it uses the local–global matrix).
    pub fn newton_uses_hessian(&self) -> bool {
        self.newton.hess.is_some()
    }

    /// z = H₀⁻¹ r.
    fn apply_h0(&self, r: &[Vec3], z: &mut [Vec3]) {
        let t0 = profile::now();
        if let Some(h) = &self.newton.hess {
            h.solve(r, z);
        } else if let Some((_, s)) = &self.solver {
            s.apply_inverse(r, z);
        }
        profile::add(profile::SOLVE, t0);
    }

    /// `n` L-BFGS iterations on the step's Φ from the current positions ([`newton_prepare`]
    /// called first), then more, up to `max` in all, while the gradient is above `tol` of its
    /// value at the start (`tol` = 0: exactly `n`). Returns the iterations taken (fewer when
    /// the gradient vanished or no step along the direction decreased Φ) and ‖∇Φ‖ at the end
    /// relative to the start.
    ///
    /// [`newton_prepare`]: PhysSolver::newton_prepare
    pub(crate) fn newton_iterate(
        &mut self,
        st: &mut State,
        ctx: &Ctx,
        n: usize,
        tol: Real,
        max: usize,
        mut trace: Option<&mut Vec<Real>>,
    ) -> Result<(usize, Real)> {
        let np = st.len();
        let mut g = vec![Vec3::zeros(); np];
        self.step_gradient(st, ctx, &mut g);
        let t0 = profile::now();
        let mut phi = self.objective(st, ctx);
        profile::add(profile::OBJECTIVE, t0);
        if let Some(t) = trace.as_deref_mut() {
            t.push(phi);
        }
        let g0 = norm(&g);
        let mut x = st.particles.x.clone();
        let mut mem: VecDeque<(Vec<Vec3>, Vec<Vec3>, Real)> = VecDeque::new();
        let mut alphas = [0.0; MEMORY];
        let (mut q, mut d, mut gt) = (
            vec![Vec3::zeros(); np],
            vec![Vec3::zeros(); np],
            vec![Vec3::zeros(); np],
        );
        for it in 0..n.max(max) {
            let gn = norm(&g);
            if gn.is_nan() || gn <= TOL * g0 || (it >= n && gn <= tol * g0) {
                return Ok((it, gn / g0));
            }
            // Two-loop recursion: d = −H⁻¹ g with H₀⁻¹ the factored solve.
            let t0 = profile::now();
            for (a, b) in q.iter_mut().zip(&g) {
                *a = -b;
            }
            for (j, (s, y, rho)) in mem.iter().enumerate().rev() {
                alphas[j] = rho * det_dot(s, &q);
                axpy(&mut q, -alphas[j], y);
            }
            profile::add(profile::ACCEL, t0);
            self.apply_h0(&q, &mut d);
            let t0 = profile::now();
            for (j, (s, y, rho)) in mem.iter().enumerate() {
                let b = rho * det_dot(y, &d);
                axpy(&mut d, alphas[j] - b, s);
            }
            let mut slope = det_dot(&g, &d);
            profile::add(profile::ACCEL, t0);
            if !(slope < 0.0 && slope.is_finite()) {
                mem.clear();
                for (a, b) in q.iter_mut().zip(&g) {
                    *a = -b;
                }
                self.apply_h0(&q, &mut d);
                slope = det_dot(&g, &d);
                if !(slope < 0.0 && slope.is_finite()) {
                    return Ok((it, gn / g0));
                }
            }
            // Backtracking line search.
            let mut alpha = 1.0;
            let mut accepted = None;
            for _ in 0..MAX_HALVINGS {
                st.particles
                    .x
                    .par_iter_mut()
                    .zip(x.par_iter())
                    .zip(d.par_iter())
                    .with_min_len(PAR_MIN)
                    .for_each(|((xt, x), d)| *xt = x + alpha * d);
                self.step_gradient(st, ctx, &mut gt);
                let t0 = profile::now();
                let pt = self.objective(st, ctx);
                profile::add(profile::OBJECTIVE, t0);
                let gtn = norm(&gt);
                if pt.is_finite()
                    && gtn.is_finite()
                    && (pt - phi <= 1e-4 * alpha * slope || gtn <= (1.0 - 1e-4 * alpha) * gn)
                {
                    accepted = Some(pt);
                    break;
                }
                alpha *= 0.5;
            }
            let Some(pt) = accepted else {
                st.particles.x.copy_from_slice(&x);
                self.local(st);
                return Ok((it, gn / g0));
            };
            let t0 = profile::now();
            let s: Vec<Vec3> = st.particles.x.iter().zip(&x).map(|(a, b)| a - b).collect();
            let y: Vec<Vec3> = gt.iter().zip(&g).map(|(a, b)| a - b).collect();
            let sy = det_dot(&s, &y);
            if sy > 1e-12 * norm(&s) * norm(&y) && sy.is_finite() {
                if mem.len() == MEMORY {
                    mem.pop_front();
                }
                mem.push_back((s, y, 1.0 / sy));
            }
            if it == 0 && norm(&gt) > REFRESH_RATIO * g0 && self.newton.age >= REFRESH_STEPS {
                self.newton.key = None;
            }
            x.copy_from_slice(&st.particles.x);
            std::mem::swap(&mut g, &mut gt);
            phi = pt;
            profile::add(profile::ACCEL, t0);
            if let Some(t) = trace.as_deref_mut() {
                t.push(phi);
            }
        }
        Ok((n.max(max), norm(&g) / g0))
    }
}
