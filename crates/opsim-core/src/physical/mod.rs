//! The physical solver: implicit Euler (or implicit midpoint) on the spring-frame energy, with a
//! stiffness and a damping that mean something (`docs/theory.md` §6).
//!
//! **Energy.** Every group k is a rigid frame tied to its members by zero-length springs of
//! stiffness k_k per unit mass (1/s²) ([`crate::model`]). With each frame at its equilibrium for
//! the current state, the body has one energy of the particle positions (and orientations):
//!
//! ```text
//! E(x) = Σ_k (k_k/2) [ Σ_{i∈k} m_i |x_i − (R_k q_ik + c_k)|²  +  Σ_{i∈k, oriented} (m_i/5) ‖R_k R̄_i − R_i‖²_D ]
//! ```
//!
//! with ‖M‖²_D = tr(M D Mᵀ), D = diag(a², b², c²): the springs spread over each ellipsoid's volume
//! (their first moments vanish). The frames' own derivatives drop out at equilibrium, so
//! −∂E/∂x_i = Σ_k k_k m_i (g_ik − x_i) with the goals g_ik = R_k q_ik + c_k ([`crate::world::World::energy_gradient`]).
//! E is zero exactly for rigid motions of the rest shape and never negative.
//!
//! **Time step.** One step of length h minimises
//!
//! ```text
//! Φ = Σ_i m_i/(2h²) |x_i − x̃_i|² + Σ_i (1/(2h²)) (m_i/5) ‖R_i − R̃_i‖²_D + E(x, R),   x̃ = x + h v + h² g,
//! ```
//!
//! (R̃ = exp(ω h) R), i.e. implicit Euler for E with the ellipsoid's rotational inertia, by
//! block-coordinate descent in which the frames (R_k, t_k) are variables of their own:
//!
//! * **local**: every frame to its equilibrium for the current x — t_k = c_k, R_k the polar
//!   rotation of A_pq (the same moment matrix as OP, ellipsoid terms included);
//! * **orientations**: R_i = argmax tr(R_iᵀ [R̃_i/h² + Σ_k k_k R_k R̄_i] D_i);
//! * **global**, one of [`GlobalStep`]: Jacobi (frames fixed, every particle at once:
//!   x_i = (x̃_i/h² + Σ_k k_k g_ik) / (1/h² + Σ_k k_k)), Gauss–Seidel (frame by frame, each
//!   followed by its members), or Direct (rotations fixed, translations eliminated: the sparse
//!   system (M/h² + Σ_k k_k P_kᵀ M_k P_k) x = M x̃/h² + Σ_k k_k M_k R_k q_k, a constant matrix,
//!   factored once ([`direct`]), or for large bodies solved by two-level preconditioned CG
//!   warm-started from the current iterate ([`multigrid`]), which keeps the fixed point).
//!
//! Each block step is an exact minimisation, so Φ never increases (Jacobi, Gauss–Seidel,
//! Direct). [`Acceleration`] adds Chebyshev (Wang 2015) or Anderson mixing (with an energy
//! safeguard: an accelerated iterate that raises Φ is replaced by the plain one).
//!
//! **Midpoint steps are converged.** The implicit midpoint rule ([`Scheme::Midpoint`]) damps
//! nothing, and a truncated solve by a nonlinear iteration (Anderson mixing, L-BFGS) adds energy
//! (for a linear oscillator a truncated *linear* iteration y = κ (x_n + h v_n/2) gives a step
//! of determinant 1, which only lowers the frequency; it is the state-dependent κ that pumps).
//! So a midpoint step continues past its budget until ‖∇Φ‖ ≤ 10⁻⁴ of its start: the
//! local–global rounds are finished by quasi-Newton iterations ([`newton`]) where those apply
//! with the energy's Hessian assembled, else the rounds continue to at most 10 n + 4; on bodies
//! too large for the assembly they continue only while they still halve ‖∇Φ‖, and a step left
//! unconverged is recorded (`unconverged_steps`; Python warns) (`docs/theory.md` §6.2, "Midpoint
//! local–global steps are converged too"). Implicit Euler damps and keeps its budget.
//!
//! **Iteration-count independence.** The iteration starts from x + h v (no gravity), not from
//! x̃. Then a body at rest in equilibrium is a fixed point of every iteration for any count, so
//! the steady state of a truncated solve is the static equilibrium itself, not a function of
//! the iteration count as in plain OP. Gravity enters through x̃, exactly in the Direct global
//! step.
//!
//! **Rayleigh damping** ([`crate::settings::Rayleigh`], `docs/theory.md` §6.2): C = a₀ M + a₁ K
//! inside the step, ζ = a₀/(2ω) + a₁ω/2 for a mode of frequency ω. The mass part adds
//! (a₀/2h) Σ m |x − x_n|² to Φ (an inertia weight 1/h² + a₀/h about a shifted x̃). The
//! stiffness part is a dashpot on every spring's residual in its frame: with p the member's
//! position in its frame at the start of the step, (β k/2) m |x − c − R p|², β = a₁/h, which
//! with the spring is one spring of stiffness k (1 + β) to the offset (q + β p)/(1 + β)
//! (`PhysSolver::begin_damping`); affine terms alike ([`affine`]). Rigid motion leaves every
//! residual at zero, so a₁ does not damp it (a dashpot a₁ K v with the rest-shape K would).
//!
//! **Goal modes.** A group in the linear or quadratic mode has the energy
//! E_β = β E_fit + (1 − β) E_rigid ([`modes`]): the blended goals of OP point down it exactly
//! (the linear fit without OP's volume normalisation). Its terms go through [`affine`], so such
//! bodies take the direct global step.
//!
//! **Scope.** Plasticity updates the rest offsets as in OP. Oriented particles without an
//! ellipsoid term in any group (shared members of explicit groups) keep their predicted
//! orientation. With the Jacobi global step and few iterations, gravity and rigid translations
//! reach the positions only through the inertial anchor, slowly for stiff bodies (the Direct step
//! treats them exactly).
//!
//! **Static solve** ([`crate::world::World::solve_static`]): minimises E(x) − Σ_i m_i g·x with
//! the pinned particles fixed, to a relative residual ‖∇E − M g‖/‖M g‖ below a tolerance, by
//! Newton–Krylov preconditioned with the energy's Hessian ([`statics`]), or the same iteration
//! as a step with 1/h² = 0 where that does not apply.
//!
//! **Determinism.** All sums run in a fixed order (parallel loops write disjoint outputs;
//! reductions go through fixed-size chunks), so results are bit-identical for any thread count.
//!
//! * [PD14] Bouaziz, Martin, Liu, Kavan, Pauly. Projective dynamics. SIGGRAPH 2014.
//! * [CHEB15] Wang. A Chebyshev semi-iterative approach for accelerating projective and
//!   position-based dynamics. SIGGRAPH Asia 2015.
//! * [AA18] Peng, Deng, Zhang, Liu. Anderson acceleration for geometry optimization and physics
//!   simulation. SIGGRAPH 2018.

mod accel;
pub mod affine;
mod constraints;
pub use constraints::{ConstraintStats, ContactForce, ContactWith};
mod direct;
pub use direct::{
    direct_method, factor_stats, set_direct_method, solve_global_system, DirectMethod, FactorStats,
    AUTO_MIN_ROWS,
};
mod local;
mod modes;
mod multigrid;
mod newton;
mod ordering;
#[doc(hidden)]
pub use multigrid::set_legacy_global;
pub use newton::MAX_HESSIAN_WORK;
pub use ordering::{
    factor_ordering, set_factor_ordering, set_single_precision_hessian, single_precision_hessian,
    FactorOrdering,
};
pub mod profile;
mod statics;
pub use statics::StaticMethod;

pub use crate::settings::{
    check_stiffness, Acceleration, GlobalStep, Integrator, PhysicalParams, Scheme, StaticOptions,
    StaticReport, StepMethod, DEFAULT_STIFFNESS,
};

use crate::contact::ContactSolver;
use crate::error::{Error, Result};
use crate::math::{Mat3, Quat, Real, Vec3};
use crate::settings::Params;
use crate::state::State;
use crate::step::{self, Prediction, StepStart, PAR_MIN};
use accel::Anderson;
use affine::Affine;
use rayon::prelude::*;

/// Chebyshev: plain iterations before the semi-iteration starts.
const CHEBYSHEV_DELAY: usize = 4;
/// A midpoint step on a body too large for the assembled Hessian continues its rounds n at a
/// time while each n leaves at most this fraction of ‖∇Φ‖ (past that they have stalled).
const LG_STALL: Real = 0.5;

/// Scratch state, the cached factorisation and the affine terms of the physical solver.
#[derive(Clone, Default)]
pub struct PhysSolver {
    start: StepStart,
    x_tilde: Vec<Vec3>,
    q_tilde: Vec<Quat>,
    x_new: Vec<Vec3>,
    x_prev: Vec<Vec3>,
    rots: Vec<Mat3>,
    centers: Vec<Vec3>,
    ell: Vec<Mat3>,
    ksum: Vec<Real>,
    solver: Option<(direct::SolverKey, direct::LinearSolver)>,
    /// Affine terms (volume stiffness, surface completion) and the goal modes' terms
    /// ([`modes`], appended after the user's): [`affine`].
    pub(crate) affine: Affine,
    /// The terms the user set, and what the goal modes' terms were built from.
    user_terms: Vec<affine::AffineTerm>,
    mode_key: Option<modes::ModeKey>,
    /// Contacts (planes, colliders, particle pairs) as constraints of the direct global step:
    /// [`constraints`].
    cons: constraints::ContactConstraints,
    /// The groups' rest offsets and stiffnesses while a Rayleigh-damped step runs (the step
    /// swaps in the damped ones, [`PhysSolver::begin_damping`]).
    undamped: Option<(Vec<Vec3>, Vec<Real>)>,
    /// β = a₁/h while a Rayleigh-damped step runs, else 0: the ellipsoid terms keep their
    /// own stiffness k (they are not damped by a₁) against the groups' scaled k (1 + β).
    pub(crate) damp_beta: Real,
    /// A contact touched a particle in the last step: the midpoint scheme takes an implicit
    /// Euler step instead ([`PhysSolver::step`]).
    in_contact: bool,
    /// The quasi-Newton step's initial Hessian ([`newton`]).
    newton: newton::NewtonCache,
    /// Whether the last step took the quasi-Newton iteration ([`StepMethod::Newton`]).
    pub last_step_newton: bool,
    /// Iterations the last step took: quasi-Newton iterations plus local–global rounds.
    pub last_step_iterations: usize,
    /// Whether quasi-Newton iterations finished the last step's unconverged midpoint
    /// local–global rounds.
    pub last_step_finished: bool,
    /// Whether the last midpoint step ended with ‖∇Φ‖ above [`newton::MIDPOINT_TOL`] of its
    /// start after every bounded continuation (it then adds energy); false for implicit Euler.
    pub last_step_unconverged: bool,
    /// Midpoint steps so far that ended unconverged (the Python layer warns on the first).
    pub unconverged_steps: u64,
}

/// What one iteration minimises: a = 1/h² + a₀/h the positions' inertia weight (0 for
/// statics; a₀ the Rayleigh mass coefficient), force f per unit mass (statics: g), ar = 1/h²
/// the orientations' inertia weight and a0h = a₀/h their mass-proportional dashpot.
#[derive(Clone, Copy)]
pub(crate) struct Ctx {
    pub a: Real,
    pub f: Vec3,
    pub ar: Real,
    pub a0h: Real,
}

impl PhysSolver {
    /// Size the scratch for the state and sum each particle's stiffness.
    pub fn prepare(&mut self, st: &State) {
        self.sync_mode_terms(st);
        let ng = st.groups.len();
        let np = st.len();
        self.rots.resize(ng, Mat3::identity());
        self.centers.resize(ng, Vec3::zeros());
        for v in [&mut self.x_tilde, &mut self.x_new, &mut self.x_prev] {
            v.resize(np, Vec3::zeros());
        }
        self.q_tilde.resize(np, Quat::identity());
        self.ell.resize(np, Mat3::zeros());
        self.affine.grow(np, ng);
        self.prepare_ksum(st);
    }

    /// Each particle's summed group stiffness Σ_k k_k (the Jacobi step's diagonal).
    fn prepare_ksum(&mut self, st: &State) {
        let np = st.len();
        let g = &st.groups;
        self.ksum.resize(np, 0.0);
        self.ksum
            .par_iter_mut()
            .enumerate()
            .with_min_len(PAR_MIN)
            .for_each(|(i, ks)| {
                *ks = g.p_members[g.of_particle(i)]
                    .iter()
                    .map(|&m| g.k[g.group_of[m as usize] as usize])
                    .sum();
            });
    }

    /// Rebuild the goal modes' terms ([`modes`]) when a body or a stiffness changed.
    fn sync_mode_terms(&mut self, st: &State) {
        if self.mode_key.as_ref().is_some_and(|k| k.matches(st)) {
            return;
        }
        let internal = modes::mode_terms(st);
        if !internal.is_empty() || self.affine.len() != self.user_terms.len() {
            // The user's terms were checked when set; they stay valid when bodies are added
            // (and on an error `set_with_internal` leaves the terms as they were).
            let _ = self.affine.set_with_internal(
                &st.groups,
                &st.particles,
                self.user_terms.clone(),
                internal,
            );
        }
        self.mode_key = Some(modes::ModeKey::of(st));
    }

    /// Number of affine terms set by the user (the goal modes' own terms not counted).
    pub fn affine_term_count(&self) -> usize {
        self.user_terms.len()
    }

    /// Replace the affine terms (see [`affine`]); on error they stay as they were.
    pub fn set_affine_terms(&mut self, st: &State, terms: Vec<affine::AffineTerm>) -> Result<()> {
        // `set_with_internal` changes nothing on error.
        let internal = modes::mode_terms(st);
        self.affine
            .set_with_internal(&st.groups, &st.particles, terms.clone(), internal)?;
        self.user_terms = terms;
        self.mode_key = Some(modes::ModeKey::of(st));
        Ok(())
    }

    /// Energy of every affine term set by the user (J) for the current state.
    pub fn affine_energies(&mut self, st: &mut State) -> Vec<Real> {
        let _ = self.energy(st);
        self.affine.energies()[..self.user_terms.len()].to_vec()
    }

    /// One physical time step starting at world time `t`. Errors (a singular system) are found
    /// before anything moves.
    pub fn step(
        &mut self,
        st: &mut State,
        params: &Params,
        contact: &mut ContactSolver,
        t: Real,
        trace: Option<&mut Vec<Real>>,
    ) -> Result<()> {
        self.prepare(st);
        // The midpoint rule is time-reversible: a contact that holds a particle still reflects
        // its velocity (v_{n+1} = 2 v_{n+½} − v_n), and a body resting on the floor pumped that
        // into bounces (a 6³ gel cube dropped 5 mm gained energy every step, to 20 m/s, at any
        // number of rounds). So while a contact holds (it touched something last step) the step
        // is implicit Euler, whose contact is inelastic; free flight keeps the midpoint rule.
        let mut eff = *params;
        if params.physical.scheme == Scheme::Midpoint && self.in_contact {
            eff.physical.scheme = Scheme::ImplicitEuler;
        }
        let params = &eff;
        let scheme = params.physical.scheme;
        // The minimisation is an implicit Euler step of length hs: the whole step, or the half
        // step to the midpoint.
        let hs = match scheme {
            Scheme::ImplicitEuler => params.dt,
            Scheme::Midpoint => 0.5 * params.dt,
        };
        let h = hs;
        let ray = params.rayleigh;
        let ctx = if ray.mass > 0.0 {
            Ctx {
                a: 1.0 / (h * h) + ray.mass / h,
                f: Vec3::zeros(),
                ar: 1.0 / (h * h),
                a0h: ray.mass / h,
            }
        } else {
            Ctx {
                a: 1.0 / (h * h),
                f: Vec3::zeros(),
                ar: 1.0 / (h * h),
                a0h: 0.0,
            }
        };
        let beta = ray.stiffness / h;
        if beta > 0.0 {
            if !beta.is_finite() {
                return Err(Error::new(format!(
                    "rayleigh_stiffness: a₁/dt overflows ({} / {h})",
                    ray.stiffness
                )));
            }
            // The frames at x_n: the dashpots act on the change of every residual from there.
            self.local(st);
            self.begin_damping(st, beta);
        }
        let r = self.step_inner(st, params, contact, t, trace, h, &ctx);
        if beta > 0.0 {
            self.end_damping(st);
        }
        r
    }

    /// Swap in the Rayleigh-damped springs for one step, with β = a₁/h and the frames
    /// (`rots`, `centers`) at x_n. Spring and dashpot of member i of group k,
    /// (k/2) m |x − c − R q|² + (β k/2) m |x − c − R p_n|² with p_n = R_nᵀ (x_n − c_n) (the
    /// member in its frame at the start of the step), are one spring of stiffness k (1 + β)
    /// to the offset (q + β p_n)/(1 + β), up to a constant: the local–global solver runs
    /// unchanged on those, and its frames minimise springs and dashpots together.
    fn begin_damping(&mut self, st: &mut State, beta: Real) {
        let g = &mut st.groups;
        let p = &st.particles;
        let s = 1.0 + beta;
        let mut q = g.q.clone();
        let (rots, centers) = (&self.rots, &self.centers);
        let (group_of, members) = (&g.group_of, &g.members);
        q.par_iter_mut()
            .enumerate()
            .with_min_len(PAR_MIN)
            .for_each(|(m, qm)| {
                let k = group_of[m] as usize;
                let i = members[m] as usize;
                let pn = rots[k].transpose() * (p.x[i] - centers[k]);
                *qm = (*qm + beta * pn) / s;
            });
        let q0 = std::mem::replace(&mut g.q, q);
        let k0 = g.k.clone();
        for k in g.k.iter_mut() {
            *k *= s;
        }
        self.undamped = Some((q0, k0));
        self.damp_beta = beta;
        self.affine.begin_damping(beta);
        self.prepare_ksum(st);
    }

    /// Restore the undamped springs after a damped step.
    fn end_damping(&mut self, st: &mut State) {
        if let Some((q, k)) = self.undamped.take() {
            st.groups.q = q;
            st.groups.k = k;
        }
        self.damp_beta = 0.0;
        self.affine.end_damping();
        self.prepare_ksum(st);
    }

    /// [`PhysSolver::step`] after the damping is set up.
    #[allow(clippy::too_many_arguments)]
    fn step_inner(
        &mut self,
        st: &mut State,
        params: &Params,
        contact: &mut ContactSolver,
        t: Real,
        trace: Option<&mut Vec<Real>>,
        h: Real,
        ctx: &Ctx,
    ) -> Result<()> {
        let scheme = params.physical.scheme;
        let global = self.global_step(params.physical.global);
        // The quasi-Newton step handles positions only ([`newton`]); where a contact is
        // possible the local–global iteration may have to take over, with its factor.
        // A contact that held in the last step will most likely hold again: skip straight to
        // the local–global rounds rather than pay for both.
        let newton_possible = params.physical.method == StepMethod::Newton
            && !self.in_contact
            && !(0..st.len()).any(|i| st.particles.oriented[i] && !st.particles.pinned[i]);
        if global == GlobalStep::Direct && (!newton_possible || any_contact(st, params, contact)) {
            self.ensure_factor(st, ctx.a)?;
        }
        // Constrained contact needs the factor's columns (not the iterative solvers).
        let factored = global == GlobalStep::Direct
            && self
                .solver
                .as_ref()
                .is_some_and(|(_, s)| s.factor_order().is_some());
        contact.begin_step(st, params, t);
        self.cons.begin_step(st, contact, factored);
        step::predict(
            &mut st.particles,
            &mut self.start,
            h,
            params.gravity,
            Prediction::Inertial,
        );
        {
            let p = &st.particles;
            let grav = params.gravity;
            let xs = &self.start.x;
            let (ar, a0h) = (ctx.ar, ctx.a0h);
            self.x_tilde
                .par_iter_mut()
                .zip(self.q_tilde.par_iter_mut())
                .enumerate()
                .with_min_len(PAR_MIN)
                .for_each(|(i, (xt, qt))| {
                    // x + h v, then h² g: the same rounding as x + h v + h² g in one line.
                    *xt = if p.pinned[i] {
                        p.x[i]
                    } else {
                        p.x[i] + h * h * grav
                    };
                    if a0h > 0.0 && !p.pinned[i] {
                        // Mass-proportional dashpot a₀ M v: (ar |x − x̃|² + a₀/h |x − x_n|²)/2
                        // is one quadratic about the weighted mean.
                        *xt = (ar * *xt + a0h * xs[i]) / (ar + a0h);
                    }
                    *qt = p.q[i];
                });
            self.x_prev.copy_from_slice(&p.x);
        }
        let pp = params.physical;
        // H₀ is assembled at x_n (`start`), known only after the prediction.
        let mut trace = trace;
        let mut newton = newton_possible && self.newton_prepare(st, ctx)?;
        self.last_step_iterations = 0;
        self.last_step_finished = false;
        // ‖∇Φ‖ at the end relative to the step's start, where measured (NaN: not measured,
        // e.g. a contact constrains the minimum, whose gradient does not vanish).
        let mut rel_end = Real::NAN;
        if newton {
            let n = params.iterations;
            // The midpoint rule needs each step converged (`newton::MIDPOINT_TOL`): the
            // budget is then a minimum.
            let (tol, max) = match scheme {
                Scheme::Midpoint => (
                    newton::MIDPOINT_TOL,
                    newton::MIDPOINT_FACTOR * n + newton::MIDPOINT_EXTRA,
                ),
                Scheme::ImplicitEuler => (0.0, n),
            };
            let (taken, rel) = self.newton_iterate(st, ctx, n, tol, max, trace.as_deref_mut())?;
            self.last_step_iterations = taken;
            rel_end = rel;
            // A contact pass on the result: if it moves or touches anything, the step is the
            // local–global one (contact constraints live in its global step), from here.
            if any_contact(st, params, contact) && self.contact_pass_hits(st, params, contact) {
                newton = false;
            }
        }
        self.last_step_newton = newton;
        if !newton {
            if global == GlobalStep::Direct {
                self.ensure_factor(st, ctx.a)?;
            }
            // The midpoint rule damps nothing: a step left unconverged adds energy (rubber on
            // bench_materials' bar diverged at 3 and 5 rounds with Anderson), so a midpoint step
            // continues until ‖∇Φ‖ is MIDPOINT_TOL of its start, as the quasi-Newton step does.
            // More rounds alone do not get there on a stiff, nearly incompressible body (the
            // rate A_L⁻¹ gives its bending modes, `newton`), so where the quasi-Newton iteration
            // applies (no free oriented particles, nothing touched) the step is finished by it
            // from the rounds' result; elsewhere the rounds continue, bounded.
            let n = params.iterations;
            let finish = scheme == Scheme::Midpoint
                && global == GlobalStep::Direct
                && !(0..st.len()).any(|i| st.particles.oriented[i] && !st.particles.pinned[i]);
            let bound = newton::LG_MIDPOINT_FACTOR * n + newton::MIDPOINT_EXTRA;
            let until = (scheme == Scheme::Midpoint)
                .then_some((newton::MIDPOINT_TOL, if finish { n } else { bound }));
            let (taken, rel) = self.iterate(
                st,
                ctx,
                pp.global,
                pp.acceleration,
                n,
                None,
                until,
                trace,
                None,
                Some((contact, params)),
            )?;
            self.last_step_iterations += taken;
            rel_end = rel;
            let unconverged = finish && rel > newton::MIDPOINT_TOL;
            let prepared = unconverged && self.newton_prepare(st, ctx)?;
            if prepared && !self.newton_uses_hessian() {
                // H₀ would be A_L itself (a body above MAX_HESSIAN_WORK): L-BFGS on it did not
                // reach the tolerance in 4 n + 4 iterations on a 30³ cube (4.9 s a step against
                // 0.85 s). The rounds continue, n at a time, while each n still halves ‖∇Φ‖,
                // bounded; a step left above the tolerance is recorded (`unconverged_steps`).
                let mut done = taken;
                while rel_end > newton::MIDPOINT_TOL && done < bound {
                    let chunk = n.min(bound - done);
                    let until = (newton::MIDPOINT_TOL / rel_end, chunk);
                    let (t, r) = self.continue_rounds(st, ctx, contact, params, until)?;
                    done += t;
                    self.last_step_iterations += t;
                    if r.is_nan() {
                        rel_end = r;
                        break;
                    }
                    rel_end *= r;
                    if r > LG_STALL {
                        break;
                    }
                }
            } else if unconverged && !prepared {
                // No H₀ (the legacy Jacobi-CG linear solver): the rounds continue, bounded.
                let until = (
                    newton::MIDPOINT_TOL / rel,
                    bound.saturating_sub(taken).max(1),
                );
                let (t, r) = self.continue_rounds(st, ctx, contact, params, until)?;
                self.last_step_iterations += t;
                rel_end *= r;
            } else if prepared {
                let (its, r) = self.newton_iterate(
                    st,
                    ctx,
                    0,
                    newton::MIDPOINT_TOL / rel,
                    newton::MIDPOINT_FACTOR * n + newton::MIDPOINT_EXTRA,
                    None,
                )?;
                self.last_step_iterations += its;
                self.last_step_finished = its > 0;
                rel_end *= r;
                // As after a quasi-Newton step: if a contact pass moves or touches anything,
                // the step ends with rounds that carry the contact constraints.
                if its > 0
                    && any_contact(st, params, contact)
                    && self.contact_pass_hits(st, params, contact)
                {
                    rel_end = Real::NAN;
                    let (t, _) = self.iterate(
                        st,
                        ctx,
                        pp.global,
                        pp.acceleration,
                        n,
                        None,
                        None,
                        None,
                        None,
                        Some((contact, params)),
                    )?;
                    self.last_step_iterations += t;
                }
            }
        }
        // NaN (unmeasured, or a contact) counts as converged; the slack absorbs the rounding
        // of the product of the continuations' relative gradients.
        self.last_step_unconverged =
            scheme == Scheme::Midpoint && rel_end > newton::MIDPOINT_TOL * (1.0 + 1e-6);
        if self.last_step_unconverged {
            self.unconverged_steps += 1;
        }
        match scheme {
            Scheme::ImplicitEuler => {
                step::finish(&mut st.particles, &self.start, h, params.damping);
                // Kept on every step, so that a switch to midpoint finds it current.
                self.in_contact = self.contact_holds(st, params, contact);
            }
            Scheme::Midpoint => self.extrapolate_midpoint(st, params, contact),
        }
        contact.end_step(st, params);
        Ok(())
    }

    /// A contact pass on the current positions (timed as contact): whether it moved any
    /// particle or left one touching, i.e. whether the contact constraints must enter the step.
    fn contact_pass_hits(
        &mut self,
        st: &mut State,
        params: &Params,
        contact: &mut ContactSolver,
    ) -> bool {
        let t0 = profile::now();
        let before = st.particles.x.clone();
        contact.project(st, &self.start, params);
        self.cons.after_contact_pass(st, contact);
        let hit = st.particles.x != before || self.cons.touching(st, contact).contains(&true);
        profile::add(profile::CONTACT, t0);
        hit
    }

    /// Implicit midpoint: from the solved midpoint y, x_{n+1} = 2y − x_n and
    /// v_{n+1} = 2 (y − x_n)/(h/2) − v_n (orientations alike); then a contact pass on x_{n+1},
    /// and every particle in contact (pushed by the pass or a constraint, resting on a plane,
    /// touching a collider or another particle) takes the velocity of its whole displacement
    /// (x_{n+1} − x_n)/h, as in the position-based step. Why: the midpoint rule reflects the
    /// velocity of a particle a contact holds still (v_{n+1} = −v_n when y = x_n), so a body
    /// resting on the floor kept a flipping normal velocity that the elastic coupling pumped
    /// into bounces (a 6³ gel cube dropped 5 mm gained energy every step, to 20 m/s); contact is
    /// inelastic in the normal direction (restitution, friction: the contact's velocity pass).
    fn extrapolate_midpoint(
        &mut self,
        st: &mut State,
        params: &Params,
        contact: &mut ContactSolver,
    ) {
        let h = params.dt;
        let damp = (1.0 - params.damping * h).max(0.0);
        let (xs, qs) = (&self.start.x, &self.start.q);
        {
            let p = &mut st.particles;
            p.x.par_iter_mut()
                .zip(p.v.par_iter_mut())
                .zip(p.q.par_iter_mut())
                .zip(p.omega.par_iter_mut())
                .zip(p.pinned.par_iter())
                .zip(p.oriented.par_iter())
                .enumerate()
                .with_min_len(PAR_MIN)
                .for_each(|(i, (((((x, v), q), w), &pin), &ori))| {
                    if pin {
                        *x = xs[i];
                        *v = Vec3::zeros();
                        *w = Vec3::zeros();
                        return;
                    }
                    let y = *x;
                    *x = 2.0 * y - xs[i];
                    *v = (4.0 / h * (y - xs[i]) - *v) * damp;
                    if ori {
                        let half = *q * qs[i].inverse();
                        let wh = crate::math::angular_velocity(&qs[i], q, 0.5 * h);
                        *q = half * *q;
                        *w = (2.0 * wh - *w) * damp;
                    }
                });
        }
        if !any_contact(st, params, contact) {
            self.in_contact = false;
            return;
        }
        self.x_prev.copy_from_slice(&st.particles.x);
        contact.project(st, &self.start, params);
        let touching = self.cons.touching(st, contact);
        self.in_contact = touching.iter().any(|&t| t);
        self.cons.after_contact_pass(st, contact);
        let p = &mut st.particles;
        let before = &self.x_prev;
        let pinned = &p.pinned;
        p.x.par_iter()
            .zip(p.v.par_iter_mut())
            .enumerate()
            .with_min_len(PAR_MIN)
            .for_each(|(i, (x, v))| {
                if !pinned[i] && (touching[i] || *x != before[i]) {
                    *v = (*x - xs[i]) * (damp / h);
                }
            });
    }

    /// Whether a contact touches a particle after the step's last contact pass.
    fn contact_holds(&self, st: &State, params: &Params, contact: &ContactSolver) -> bool {
        any_contact(st, params, contact) && self.cons.touching(st, contact).contains(&true)
    }

    fn global_step(&self, g: GlobalStep) -> GlobalStep {
        // Affine terms couple a group's members: only the direct global step handles them.
        if self.affine.is_active() {
            GlobalStep::Direct
        } else {
            g
        }
    }

    /// Total spring-frame energy E (J) of the current state, frames at equilibrium.
    pub fn energy(&mut self, st: &mut State) -> Real {
        self.prepare(st);
        self.local(st);
        self.energy_now(st)
    }

    /// Energy E (J) and its gradient ∂E/∂x_i = Σ_k k_k m_i (x_i − g_ik) (N), every particle.
    pub fn energy_gradient(&mut self, st: &mut State) -> (Real, Vec<Vec3>) {
        self.prepare(st);
        self.local(st);
        let e = self.energy_now(st);
        let grad: Vec<Vec3> = (0..st.len())
            .into_par_iter()
            .with_min_len(PAR_MIN)
            .map(|i| self.gradient(st, i))
            .collect();
        (e, grad)
    }

    /// Static equilibrium under gravity `grav` with the pinned particles fixed; also returns the
    /// mean position of the `probe` particles before the first iteration and after each one.
    pub fn solve_static(
        &mut self,
        st: &mut State,
        grav: Vec3,
        opts: &StaticOptions,
        probe: &[usize],
        method: StaticMethod,
    ) -> Result<(StaticReport, Vec<Vec3>)> {
        if let Some(&bad) = probe.iter().find(|&&i| i >= st.len()) {
            return Err(Error::new(format!(
                "probe: particle {bad} outside 0..{}",
                st.len()
            )));
        }
        opts.validate()?;
        if grav.norm() > 0.0 {
            for (b, r) in st.bodies.iter().enumerate() {
                if !r.particles().any(|i| st.particles.pinned[i]) {
                    return Err(Error::new(format!(
                        "solve_static: body {b} has no pinned particle, so it has no static \
                         equilibrium under gravity"
                    )));
                }
            }
        }
        self.prepare(st);
        let ctx = Ctx {
            a: 0.0,
            f: grav,
            ar: 0.0,
            a0h: 0.0,
        };
        if self.global_step(opts.global) == GlobalStep::Direct {
            self.ensure_factor(st, ctx.a)?;
        }
        self.x_prev.copy_from_slice(&st.particles.x);
        let mut hist = Vec::new();
        let (it, res) = self.static_iterate(
            st,
            &ctx,
            opts,
            method,
            (!probe.is_empty()).then_some((probe, &mut hist)),
        )?;
        let report = StaticReport {
            iterations: it,
            residual: res,
            converged: res < opts.tol,
            energy: self.energy_now(st),
        };
        st.particles.v.fill(Vec3::zeros());
        st.particles.omega.fill(Vec3::zeros());
        Ok((report, hist))
    }

    fn probe_mean(st: &State, idx: &[usize]) -> Vec3 {
        let s = idx
            .iter()
            .fold(Vec3::zeros(), |a, &i| a + st.particles.x[i]);
        s / (idx.len().max(1) as Real)
    }

    /// More local–global rounds of a midpoint step past its budget (`step_inner`'s
    /// continuations): at least one, at most `until.1`, until ‖∇Φ‖ is `until.0` of its value
    /// where they start. Returns the rounds taken and ‖∇Φ‖ at the end relative to that start.
    fn continue_rounds(
        &mut self,
        st: &mut State,
        ctx: &Ctx,
        contact: &mut ContactSolver,
        params: &Params,
        until: (Real, usize),
    ) -> Result<(usize, Real)> {
        let pp = params.physical;
        let contact = Some((contact, params));
        self.iterate(
            st,
            ctx,
            pp.global,
            pp.acceleration,
            1,
            None,
            Some(until),
            None,
            None,
            contact,
        )
    }

    /// The local–global iteration. Returns (iterations, residual if `tol` given).
    ///
    /// `until` = (rel, max): after the `n` rounds, continue (up to `max` rounds in all) while
    /// ‖∇Φ‖ is above `rel` of its value at the start — the midpoint scheme's convergence
    /// bound ([`newton::MIDPOINT_TOL`]) — and return ‖∇Φ‖ relative to the start as the
    /// residual (NaN where a contact touches a particle after the `n` rounds: the constrained
    /// minimum's gradient does not vanish there, and the rounds stop).
    #[allow(clippy::too_many_arguments)]
    fn iterate(
        &mut self,
        st: &mut State,
        ctx: &Ctx,
        global: GlobalStep,
        accel: Acceleration,
        n: usize,
        tol: Option<Real>,
        until: Option<(Real, usize)>,
        mut trace: Option<&mut Vec<Real>>,
        mut probe: Option<(&[usize], &mut Vec<Vec3>)>,
        mut contact: Option<(&mut ContactSolver, &Params)>,
    ) -> Result<(usize, Real)> {
        let global = self.global_step(global);
        let accel = if global == GlobalStep::GaussSeidel {
            Acceleration::None
        } else {
            accel
        };
        let mut anderson = match accel {
            Acceleration::Anderson { depth } => Some(Anderson::new(depth)),
            _ => None,
        };
        let need_obj = trace.is_some() || anderson.is_some();
        self.local(st);
        let mut obj = if need_obj {
            self.objective(st, ctx)
        } else {
            0.0
        };
        if let Some(t) = trace.as_deref_mut() {
            t.push(obj);
        }
        if let Some((idx, out)) = probe.as_mut() {
            out.push(Self::probe_mean(st, idx));
        }
        let mut omega = 1.0;
        let mut residual = Real::NAN;
        // The gradient the continuation is measured against: at the start of the step.
        let until = until.map(|(rel, max)| {
            let t0 = profile::now();
            let r0 = self.residual(st, ctx);
            profile::add(profile::OBJECTIVE, t0);
            (rel, r0, max.max(n))
        });
        if let Some(tol) = tol {
            residual = self.residual(st, ctx);
            if residual < tol {
                return Ok((0, residual));
            }
        }
        // Anderson mixes positions and orientations (as rotation vectors relative to the
        // orientations at the start, scaled by the ellipsoid size), so that its fixed-point map
        // has no hidden state.
        let any_oriented = anderson.is_some()
            && (0..st.len()).any(|i| st.particles.oriented[i] && !st.particles.pinned[i]);
        let (q_ref, q_scale): (Vec<Quat>, Vec<Real>) = if any_oriented {
            let p = &st.particles;
            (p.q.clone(), p.radii.iter().map(|r| r.norm()).collect())
        } else {
            (Vec::new(), Vec::new())
        };
        let mut q_cur: Vec<Quat> = Vec::new();
        let mut q_plain: Vec<Quat> = Vec::new();
        let rounds = until.map_or(n, |(_, _, max)| max);
        for it in 0..rounds {
            if any_oriented {
                q_cur.clone_from(&st.particles.q);
            }
            let t0 = profile::now();
            self.orientations(st, ctx);
            profile::add(profile::ORIENT, t0);
            match global {
                GlobalStep::GaussSeidel => self.gauss_seidel(st, ctx),
                GlobalStep::Jacobi | GlobalStep::Direct => {
                    if global == GlobalStep::Jacobi {
                        self.jacobi(st, ctx);
                    } else {
                        self.direct(st, ctx)?;
                        if let Some((c, params)) = contact.as_ref() {
                            let t0 = profile::now();
                            let cp = &params.contact;
                            self.constrain_contacts(
                                st,
                                c,
                                (cp.friction_static, cp.friction_kinetic),
                            );
                            profile::add(profile::CONTACT, t0);
                        }
                    }
                    match accel {
                        Acceleration::None => st.particles.x.copy_from_slice(&self.x_new),
                        Acceleration::Chebyshev { rho } => {
                            omega = if it < CHEBYSHEV_DELAY {
                                1.0
                            } else if it == CHEBYSHEV_DELAY {
                                2.0 / (2.0 - rho * rho)
                            } else {
                                4.0 / (4.0 - rho * rho * omega)
                            };
                            st.particles
                                .x
                                .par_iter_mut()
                                .zip(self.x_prev.par_iter_mut())
                                .zip(self.x_new.par_iter())
                                .with_min_len(PAR_MIN)
                                .for_each(|((x, xp), xn)| {
                                    let next = omega * (xn - *xp) + *xp;
                                    *xp = *x;
                                    *x = next;
                                });
                        }
                        Acceleration::Anderson { .. } => {
                            let t0 = profile::now();
                            let aa = anderson.as_mut().expect("set for Anderson");
                            if any_oriented {
                                q_plain.clone_from(&st.particles.q);
                                let enc =
                                    |x: &[Vec3], q: &[Quat]| -> Vec<Vec3> {
                                        let mut v = x.to_vec();
                                        v.extend(q.iter().zip(&q_ref).zip(&q_scale).map(
                                            |((q, r), s)| (q * r.inverse()).scaled_axis() * *s,
                                        ));
                                        v
                                    };
                                let cand = aa.mix(
                                    &enc(&st.particles.x, &q_cur),
                                    &enc(&self.x_new, &q_plain),
                                );
                                let np = st.len();
                                let p = &mut st.particles;
                                p.x.copy_from_slice(&cand[..np]);
                                for i in 0..np {
                                    if p.oriented[i] && !p.pinned[i] && q_scale[i] > 0.0 {
                                        p.q[i] = Quat::from_scaled_axis(cand[np + i] / q_scale[i])
                                            * q_ref[i];
                                    }
                                }
                            } else {
                                let cand = aa.mix(&st.particles.x, &self.x_new);
                                st.particles.x.copy_from_slice(&cand);
                            }
                            profile::add(profile::ACCEL, t0);
                        }
                    }
                }
            }
            if let Some((c, params)) = contact.as_mut() {
                let t0 = profile::now();
                c.project(st, &self.start, params);
                self.cons.after_contact_pass(st, c);
                profile::add(profile::CONTACT, t0);
            }
            let t0 = profile::now();
            self.local(st);
            profile::add(profile::LOCAL, t0);
            if let Some(aa) = anderson.as_mut() {
                let t0 = profile::now();
                let o = self.objective(st, ctx);
                profile::add(profile::OBJECTIVE, t0);
                if o > obj + 1e-12 * obj.abs().max(Real::MIN_POSITIVE) || !o.is_finite() {
                    // Safeguard: the plain iterate never raises Φ.
                    st.particles.x.copy_from_slice(&self.x_new);
                    if any_oriented {
                        st.particles.q.copy_from_slice(&q_plain);
                    }
                    if let Some((c, params)) = contact.as_mut() {
                        c.project(st, &self.start, params);
                        self.cons.after_contact_pass(st, c);
                    }
                    self.local(st);
                    obj = self.objective(st, ctx);
                    aa.reset();
                } else {
                    obj = o;
                }
            } else if need_obj {
                obj = self.objective(st, ctx);
            }
            if let Some(t) = trace.as_deref_mut() {
                t.push(obj);
            }
            if let Some((idx, out)) = probe.as_mut() {
                out.push(Self::probe_mean(st, idx));
            }
            if let Some(tol) = tol {
                residual = self.residual(st, ctx);
                if residual < tol {
                    return Ok((it + 1, residual));
                }
            }
            if let Some((rel, r0, _)) = until {
                if it + 1 >= n {
                    if it + 1 == n {
                        if let Some((c, _)) = contact.as_ref() {
                            if self.cons.touching(st, c).contains(&true) {
                                return Ok((it + 1, residual));
                            }
                        }
                    }
                    let t0 = profile::now();
                    residual = self.residual(st, ctx) / r0;
                    profile::add(profile::OBJECTIVE, t0);
                    if residual.is_nan() || residual <= rel {
                        return Ok((it + 1, residual));
                    }
                }
            }
        }
        Ok((rounds, residual))
    }
}

/// Whether anything can touch a particle: particle contact on, planes or colliders.
fn any_contact(st: &State, params: &Params, contact: &ContactSolver) -> bool {
    params.contact.enabled || !st.planes.is_empty() || !contact.colliders().is_empty()
}
