//! The physical solver: implicit Euler on the spring-frame energy, with a stiffness that means
//! something (`THEORY.md` §6).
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
//! −∂E/∂x_i = Σ_k k_k m_i (g_ik − x_i) with the goals g_ik = R_k q_ik + c_k ([`World::energy_gradient`]).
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
//!   factored once by a banded Cholesky, with conjugate gradients as fallback when the band is too
//!   wide).
//!
//! Each block step is an exact minimisation, so Φ never increases (Jacobi, Gauss–Seidel,
//! Direct). [`Acceleration`] adds Chebyshev (Wang 2015) or Anderson mixing (with an energy
//! safeguard: an accelerated iterate that raises Φ is replaced by the plain one).
//!
//! **Iteration-count independence.** The iteration starts from x + h v (no gravity), not from
//! x̃. Then a body at rest in equilibrium is a fixed point of every iteration for any count, so
//! the steady state of a truncated solve is the static equilibrium itself, not a function of
//! the iteration count as in plain OP. Gravity enters through x̃, exactly in the Direct global
//! step.
//!
//! **Scope.** Frames are rigid: a body's goal mode (linear / quadratic β) does not enter the
//! energy, and plasticity updates the rest offsets as in OP. Oriented particles without an
//! ellipsoid term in any group (shared members of explicit groups) keep their predicted
//! orientation. With the Jacobi global step and few iterations, gravity and rigid translations
//! reach the positions only through the inertial anchor, slowly for stiff bodies (the Direct step
//! treats them exactly).
//!
//! **Static solve** ([`World::solve_static`]): the same iteration with 1/h² = 0 minimises
//! E(x) − Σ_i m_i g·x with the pinned particles fixed, to a relative residual
//! ‖∇E − M g‖/‖M g‖ below a tolerance.
//!
//! **Determinism.** All sums run in a fixed order (parallel loops write disjoint outputs;
//! reductions go through fixed-size chunks), so results are bit-identical for any thread count.
//!
//! * [PD14] Bouaziz, Martin, Liu, Kavan, Pauly. Projective dynamics. SIGGRAPH 2014.
//! * [CHEB15] Wang. A Chebyshev semi-iterative approach for accelerating projective and
//!   position-based dynamics. SIGGRAPH Asia 2015.
//! * [AA18] Peng, Deng, Zhang, Liu. Anderson acceleration for geometry optimization and physics
//!   simulation. SIGGRAPH 2018.

use crate::collision::collide;
use crate::error::{Error, Result};
use crate::math::{angular_velocity, integrate_quat, rot, Mat3, Quat, Real, Vec3};
use crate::polar::{extract_rotation, horn_rotation, MAX_ITERATIONS, ROTATION_TOL};
use crate::shape_match::{ellipsoid_moment, moment};
use crate::world::World;
use rayon::prelude::*;

/// Default spring stiffness per unit mass (1/s²) of every group.
pub const DEFAULT_STIFFNESS: Real = 1.0e4;
const PAR_MIN: usize = 256;
const CHUNK: usize = 512;
/// Largest band (entries) the direct solver factors; wider systems use conjugate gradients.
const MAX_BAND_ENTRIES: usize = 40_000_000;
/// Chebyshev: plain iterations before the semi-iteration starts.
const CHEBYSHEV_DELAY: usize = 4;

/// Which time integrator [`World::step`] runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum Integrator {
    /// Oriented Particles / shape matching with stiffness α ([OP11]); the default.
    #[default]
    PositionBased,
    /// Implicit Euler on the spring-frame energy with stiffness k ([`crate::physical`]).
    Physical,
}

impl Integrator {
    /// Parse "position-based" or "physical".
    pub fn parse(s: &str) -> Result<Integrator> {
        match s {
            "position-based" | "position_based" | "op" => Ok(Integrator::PositionBased),
            "physical" => Ok(Integrator::Physical),
            _ => Err(Error::new(format!(
                "integrator: unknown {s:?}; expected 'position-based' or 'physical'"
            ))),
        }
    }
    /// Name accepted by [`Integrator::parse`].
    pub fn name(&self) -> &'static str {
        match self {
            Integrator::PositionBased => "position-based",
            Integrator::Physical => "physical",
        }
    }
}

/// Global step of the physical solver.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum GlobalStep {
    /// Frames fixed, every particle at once (parallel, cheapest per iteration, slowest to converge).
    Jacobi,
    /// Frame by frame, each followed by its members (serial).
    GaussSeidel,
    /// Rotations fixed, the sparse linear system solved exactly (banded Cholesky, factored once).
    Direct,
}

impl GlobalStep {
    /// Parse "jacobi", "gauss-seidel" or "direct".
    pub fn parse(s: &str) -> Result<GlobalStep> {
        match s {
            "jacobi" => Ok(GlobalStep::Jacobi),
            "gauss-seidel" | "gauss_seidel" => Ok(GlobalStep::GaussSeidel),
            "direct" => Ok(GlobalStep::Direct),
            _ => Err(Error::new(format!(
                "solver: unknown {s:?}; expected 'jacobi', 'gauss-seidel' or 'direct'"
            ))),
        }
    }
    /// Name accepted by [`GlobalStep::parse`].
    pub fn name(&self) -> &'static str {
        match self {
            GlobalStep::Jacobi => "jacobi",
            GlobalStep::GaussSeidel => "gauss-seidel",
            GlobalStep::Direct => "direct",
        }
    }
}

/// Acceleration of the Jacobi and Direct iterations (ignored by Gauss–Seidel).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Acceleration {
    /// Plain local–global iteration (monotone in the energy).
    None,
    /// Chebyshev semi-iteration [CHEB15] with an estimate `rho` ∈ (0, 1) of the plain
    /// iteration's spectral radius (too high an estimate diverges).
    Chebyshev {
        /// Spectral radius estimate.
        rho: Real,
    },
    /// Anderson mixing [AA18] of the last `depth` iterates, with an energy safeguard.
    Anderson {
        /// History length (≥ 1).
        depth: usize,
    },
}

impl Acceleration {
    /// Parse "none", "chebyshev" (with `rho`) or "anderson" (with `depth`).
    pub fn parse(s: &str, rho: Real, depth: usize) -> Result<Acceleration> {
        let a = match s {
            "none" => Acceleration::None,
            "chebyshev" => Acceleration::Chebyshev { rho },
            "anderson" => Acceleration::Anderson { depth },
            _ => {
                return Err(Error::new(format!(
                    "acceleration: unknown {s:?}; expected 'none', 'chebyshev' or 'anderson'"
                )))
            }
        };
        a.validate()?;
        Ok(a)
    }
    /// Name accepted by [`Acceleration::parse`].
    pub fn name(&self) -> &'static str {
        match self {
            Acceleration::None => "none",
            Acceleration::Chebyshev { .. } => "chebyshev",
            Acceleration::Anderson { .. } => "anderson",
        }
    }
    /// Check the parameter.
    pub fn validate(&self) -> Result<()> {
        match *self {
            Acceleration::Chebyshev { rho } if !(rho > 0.0 && rho < 1.0) => Err(Error::new(
                format!("chebyshev_rho: must lie in (0, 1), got {rho}"),
            )),
            Acceleration::Anderson { depth } if !(1..=64).contains(&depth) => Err(Error::new(
                format!("anderson_depth: must lie in 1..=64, got {depth}"),
            )),
            _ => Ok(()),
        }
    }
}

/// Settings of the physical solver (used when [`Integrator::Physical`] is selected). The number
/// of iterations per step is `Params::iterations`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PhysicalParams {
    /// Global step.
    pub global: GlobalStep,
    /// Acceleration.
    pub acceleration: Acceleration,
}

impl Default for PhysicalParams {
    fn default() -> Self {
        PhysicalParams {
            global: GlobalStep::Direct,
            acceleration: Acceleration::None,
        }
    }
}

impl PhysicalParams {
    /// Check every field.
    pub fn validate(&self) -> Result<()> {
        self.acceleration.validate()
    }
}

/// Options of [`World::solve_static`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StaticOptions {
    /// Iteration cap.
    pub max_iterations: usize,
    /// Stop when ‖∇E − M g‖ / ‖M g‖ over the free particles falls below this (default 1e-9;
    /// rounding sets a floor near k h ε √N / g, about 1e-10 for stiff bodies).
    pub tol: Real,
    /// Global step.
    pub global: GlobalStep,
    /// Acceleration.
    pub acceleration: Acceleration,
}

impl Default for StaticOptions {
    fn default() -> Self {
        StaticOptions {
            max_iterations: 1000,
            tol: 1e-9,
            global: GlobalStep::Direct,
            acceleration: Acceleration::Anderson { depth: 5 },
        }
    }
}

/// Outcome of [`World::solve_static`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StaticReport {
    /// Iterations done.
    pub iterations: usize,
    /// Final relative residual ‖∇E − M g‖ / ‖M g‖ (absolute when g = 0).
    pub residual: Real,
    /// Residual below the tolerance.
    pub converged: bool,
    /// Final spring energy E (J).
    pub energy: Real,
}

/// Check a stiffness value.
pub fn check_stiffness(name: &str, k: Real) -> Result<()> {
    if !(k > 0.0 && k.is_finite()) {
        return Err(Error::new(format!(
            "{name}: stiffness k must be finite and > 0 (1/s²), got {k}"
        )));
    }
    Ok(())
}

// ---------------------------------------------------------------------------------------------
// Solver state kept in the world
// ---------------------------------------------------------------------------------------------

/// Scratch state and the cached factorisation of the physical solver.
#[derive(Default)]
pub struct PhysState {
    /// Stiffness per group (1/s²); groups without an entry use [`DEFAULT_STIFFNESS`].
    pub(crate) k: Vec<Real>,
    x_start: Vec<Vec3>,
    q_start: Vec<Quat>,
    x_tilde: Vec<Vec3>,
    q_tilde: Vec<Quat>,
    x_new: Vec<Vec3>,
    x_prev: Vec<Vec3>,
    rots: Vec<Mat3>,
    centers: Vec<Vec3>,
    ell: Vec<Mat3>,
    ksum: Vec<Real>,
    solver: Option<(SolverKey, LinearSolver)>,
    /// Affine terms (volume stiffness, surface completion): [`crate::volume`].
    pub(crate) affine: crate::volume::Affine,
}

#[derive(Clone, PartialEq)]
struct SolverKey {
    a: u64,
    pinned: Vec<bool>,
    k: Vec<Real>,
    n: usize,
    memberships: usize,
    affine: u64,
}

enum LinearSolver {
    Band(Band),
    Cg(Vec<Real>),
}

/// What one iteration minimises: a = 1/h² (0 for statics), force f per unit mass (statics: g).
#[derive(Clone, Copy)]
struct Ctx {
    a: Real,
    f: Vec3,
    dynamic: bool,
}

/// Sum of `f(i)` for i in 0..n, in a fixed order whatever the thread count.
fn det_sum<F: Fn(usize) -> Real + Sync>(n: usize, f: F) -> Real {
    let parts: Vec<Real> = (0..n.div_ceil(CHUNK))
        .into_par_iter()
        .map(|c| (c * CHUNK..((c + 1) * CHUNK).min(n)).map(&f).sum::<Real>())
        .collect();
    parts.iter().sum()
}

fn dot(a: &[Vec3], b: &[Vec3]) -> Real {
    det_sum(a.len(), |i| a[i].dot(&b[i]))
}

/// Warm-started rotation maximising tr(Rᵀ a), restarting from Horn's answer if it stalls.
pub(crate) fn best_rotation(a: &Mat3, q: &mut Quat) {
    let s = a.norm();
    if s == 0.0 || !s.is_finite() {
        return;
    }
    let _ = extract_rotation(a, q, MAX_ITERATIONS, ROTATION_TOL);
    let m = rot(q).transpose() * a;
    if (m - m.transpose()).norm() > 1e-9 * s {
        *q = horn_rotation(a);
        let _ = extract_rotation(a, q, MAX_ITERATIONS, ROTATION_TOL);
    }
}

impl World {
    fn phys_prepare(&mut self) {
        let ng = self.groups.len();
        let np = self.len();
        let s = &mut self.phys;
        if s.k.len() < ng {
            s.k.resize(ng, DEFAULT_STIFFNESS);
        }
        s.rots.resize(ng, Mat3::identity());
        s.centers.resize(ng, Vec3::zeros());
        for v in [&mut s.x_start, &mut s.x_tilde, &mut s.x_new, &mut s.x_prev] {
            v.resize(np, Vec3::zeros());
        }
        s.q_start.resize(np, Quat::identity());
        s.q_tilde.resize(np, Quat::identity());
        s.ell.resize(np, Mat3::zeros());
        let g = &self.groups;
        let k = &s.k;
        s.ksum.resize(np, 0.0);
        s.ksum
            .par_iter_mut()
            .enumerate()
            .with_min_len(PAR_MIN)
            .for_each(|(i, ks)| {
                *ks = g.p_members[g.p_offsets[i]..g.p_offsets[i + 1]]
                    .iter()
                    .map(|&m| k[g.group_of[m as usize] as usize])
                    .sum();
            });
    }

    /// Stiffness per group (1/s²).
    pub fn stiffness(&mut self) -> &[Real] {
        self.phys_prepare();
        &self.phys.k[..self.groups.len()]
    }

    /// Set the stiffness (1/s², per unit mass) of groups `start..start + k.len()`; a single
    /// value applies to all `count` groups from `start`.
    pub fn set_stiffness(&mut self, start: usize, count: usize, k: &[Real]) -> Result<()> {
        if start + count > self.groups.len() {
            return Err(Error::new(format!(
                "groups: range {start}..{} outside 0..{}",
                start + count,
                self.groups.len()
            )));
        }
        if k.len() != 1 && k.len() != count {
            return Err(Error::new(format!(
                "k: expected 1 or {count} values, got {}",
                k.len()
            )));
        }
        for (i, v) in k.iter().enumerate() {
            check_stiffness(&format!("k[{i}]"), *v)?;
        }
        self.phys_prepare();
        for j in 0..count {
            self.phys.k[start + j] = if k.len() == 1 { k[0] } else { k[j] };
        }
        Ok(())
    }

    /// Local step: every frame to its equilibrium for the current state (centre, rotation).
    fn phys_local(&mut self) {
        let p = &self.particles;
        let s = &mut self.phys;
        s.ell
            .par_iter_mut()
            .enumerate()
            .with_min_len(PAR_MIN)
            .for_each(|(i, e)| {
                if p.oriented[i] {
                    *e = ellipsoid_moment(p.weight[i], &p.q[i], &p.q_rest[i], &p.radii[i]);
                }
            });
        let g = &mut self.groups;
        let ell = &s.ell;
        let (aff, kv) = (&s.affine, &s.k);
        let active = aff.is_active();
        // Rotation terms of the affine part enter their group's frame (`volume.rs`).
        let (offsets, members, q, use_ell, rest) =
            (&g.offsets, &g.members, &g.q, &g.use_ell, &g.rest);
        g.rot
            .par_iter_mut()
            .zip(s.rots.par_iter_mut())
            .zip(s.centers.par_iter_mut())
            .enumerate()
            .with_min_len(PAR_MIN / 8)
            .for_each(|(k, ((rq, rm), c))| {
                let r = offsets[k]..offsets[k + 1];
                let (cc, apq) = moment(
                    &members[r.clone()],
                    &p.x,
                    &p.weight,
                    &q[r.clone()],
                    Some(ell),
                    &use_ell[r],
                    rest[k].mass,
                );
                let a = if active {
                    apq + aff.frame_extra(offsets, members, k, &p.x, kv[k])
                } else {
                    apq
                };
                best_rotation(&a, rq);
                *rm = rot(rq);
                *c = cc;
            });
        let s = &mut self.phys;
        s.affine.project(&self.groups, &self.particles, &s.rots);
    }

    /// Spring energy of group k with the current frames.
    fn phys_group_energy(&self, k: usize) -> Real {
        let g = &self.groups;
        let p = &self.particles;
        let s = &self.phys;
        let (r, c) = (&s.rots[k], &s.centers[k]);
        let mut e = 0.0;
        for m in g.range(k) {
            let i = g.members[m] as usize;
            e += p.weight[i] * (p.x[i] - r * g.q[m] - c).norm_squared();
            if g.use_ell[m] {
                let d = r * rot(&p.q_rest[i]) - rot(&p.q[i]);
                let rad = p.radii[i];
                let dd = [rad.x * rad.x, rad.y * rad.y, rad.z * rad.z];
                let t: Real = (0..3).map(|c| dd[c] * d.column(c).norm_squared()).sum();
                e += p.weight[i] / 5.0 * t;
            }
        }
        0.5 * s.k[k] * e
    }

    fn phys_energy_now(&self) -> Real {
        det_sum(self.groups.len(), |k| self.phys_group_energy(k)) + self.phys.affine.energy()
    }

    /// Φ with the current frames (which must be at their equilibrium for the current state).
    fn phys_objective(&self, ctx: &Ctx) -> Real {
        let e = self.phys_energy_now();
        let p = &self.particles;
        let s = &self.phys;
        let kin = det_sum(self.len(), |i| {
            if p.pinned[i] {
                return 0.0;
            }
            let m = p.weight[i];
            let mut v = -m * ctx.f.dot(&p.x[i]);
            if ctx.a > 0.0 {
                v += 0.5 * ctx.a * m * (p.x[i] - s.x_tilde[i]).norm_squared();
                if p.oriented[i] {
                    let d = rot(&p.q[i]) - rot(&s.q_tilde[i]);
                    let rad = p.radii[i];
                    let dd = [rad.x * rad.x, rad.y * rad.y, rad.z * rad.z];
                    let t: Real = (0..3).map(|c| dd[c] * d.column(c).norm_squared()).sum();
                    v += 0.5 * ctx.a * m / 5.0 * t;
                }
            }
            v
        });
        e + kin
    }

    /// ∂Φ/∂x per particle (zero for pinned particles) with the current frames.
    fn phys_residual(&self, ctx: &Ctx) -> Real {
        let p = &self.particles;
        let g = &self.groups;
        let s = &self.phys;
        let r2 = det_sum(self.len(), |i| {
            if p.pinned[i] {
                return 0.0;
            }
            let m = p.weight[i];
            let mut gr = -m * ctx.f;
            if ctx.a > 0.0 {
                gr += ctx.a * m * (p.x[i] - s.x_tilde[i]);
            }
            for &mm in &g.p_members[g.p_offsets[i]..g.p_offsets[i + 1]] {
                let k = g.group_of[mm as usize] as usize;
                let goal = s.rots[k] * g.q[mm as usize] + s.centers[k];
                gr += s.k[k] * m * (p.x[i] - goal);
            }
            gr += s.affine.gradient(i);
            gr.norm_squared()
        });
        let f2 = det_sum(self.len(), |i| {
            if p.pinned[i] {
                0.0
            } else {
                (p.weight[i] * ctx.f).norm_squared()
            }
        });
        if f2 > 0.0 {
            (r2 / f2).sqrt()
        } else {
            r2.sqrt()
        }
    }

    /// Orientation block: R_i = argmax tr(R_iᵀ [a R̃_i + Σ_k k_k R_k R̄_i] D_i).
    fn phys_orientations(&mut self, ctx: &Ctx) {
        let g = &self.groups;
        let s = &self.phys;
        let p = &mut self.particles;
        let (pin, ori, q_rest, radii) = (&p.pinned, &p.oriented, &p.q_rest, &p.radii);
        p.q.par_iter_mut()
            .enumerate()
            .with_min_len(PAR_MIN)
            .for_each(|(i, qi)| {
                if pin[i] || !ori[i] {
                    return;
                }
                let mut b = if ctx.a > 0.0 {
                    ctx.a * rot(&s.q_tilde[i])
                } else {
                    Mat3::zeros()
                };
                let rb = rot(&q_rest[i]);
                for &mm in &g.p_members[g.p_offsets[i]..g.p_offsets[i + 1]] {
                    if g.use_ell[mm as usize] {
                        let k = g.group_of[mm as usize] as usize;
                        b += s.k[k] * s.rots[k] * rb;
                    }
                }
                let rad = radii[i];
                let bd = b * Mat3::from_diagonal(&rad.component_mul(&rad));
                best_rotation(&bd, qi);
            });
    }

    /// Jacobi global step into `phys.x_new`.
    fn phys_jacobi(&mut self, ctx: &Ctx) {
        let g = &self.groups;
        let p = &self.particles;
        let s = &mut self.phys;
        let (rots, centers, k, ksum, xt) = (&s.rots, &s.centers, &s.k, &s.ksum, &s.x_tilde);
        s.x_new
            .par_iter_mut()
            .enumerate()
            .with_min_len(PAR_MIN)
            .for_each(|(i, xn)| {
                if p.pinned[i] {
                    *xn = p.x[i];
                    return;
                }
                let mut num = ctx.f + ctx.a * xt[i];
                for &mm in &g.p_members[g.p_offsets[i]..g.p_offsets[i + 1]] {
                    let kk = g.group_of[mm as usize] as usize;
                    num += k[kk] * (rots[kk] * g.q[mm as usize] + centers[kk]);
                }
                *xn = num / (ctx.a + ksum[i]);
            });
    }

    /// Gauss–Seidel sweep (in place): each frame, then its members.
    fn phys_gauss_seidel(&mut self, ctx: &Ctx) {
        for k in 0..self.groups.len() {
            let g = &mut self.groups;
            let p = &mut self.particles;
            let s = &mut self.phys;
            let r = g.offsets[k]..g.offsets[k + 1];
            let (c, apq) = moment(
                &g.members[r.clone()],
                &p.x,
                &p.weight,
                &g.q[r.clone()],
                Some(&s.ell),
                &g.use_ell[r.clone()],
                g.rest[k].mass,
            );
            best_rotation(&apq, &mut g.rot[k]);
            s.rots[k] = rot(&g.rot[k]);
            s.centers[k] = c;
            for m in r {
                let i = g.members[m] as usize;
                if p.pinned[i] {
                    continue;
                }
                let mut num = ctx.f + ctx.a * s.x_tilde[i];
                for &mm in &g.p_members[g.p_offsets[i]..g.p_offsets[i + 1]] {
                    let kk = g.group_of[mm as usize] as usize;
                    num += s.k[kk] * (s.rots[kk] * g.q[mm as usize] + s.centers[kk]);
                }
                p.x[i] = num / (ctx.a + s.ksum[i]);
            }
        }
    }

    /// Direct global step into `phys.x_new`.
    fn phys_direct(&mut self, ctx: &Ctx) -> Result<()> {
        let key = SolverKey {
            a: ctx.a.to_bits(),
            pinned: self.particles.pinned.clone(),
            k: self.phys.k[..self.groups.len()].to_vec(),
            n: self.len(),
            memberships: self.groups.members.len(),
            affine: self.phys.affine.version,
        };
        let fresh = match &self.phys.solver {
            Some((k, _)) => *k != key,
            None => true,
        };
        if fresh {
            let solver = self.phys_build_solver(ctx.a)?;
            self.phys.solver = Some((key, solver));
        }
        // Right-hand side: m (a x̃ + f) + Σ_k k_k w (R_k q + c_k^pinned).
        let g = &self.groups;
        let p = &self.particles;
        let s = &mut self.phys;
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
        let (rots, k, xt) = (&s.rots, &s.k, &s.x_tilde);
        let rhs: Vec<Vec3> = (0..p.x.len())
            .into_par_iter()
            .with_min_len(PAR_MIN)
            .map(|i| {
                if p.pinned[i] {
                    return Vec3::zeros();
                }
                let m = p.weight[i];
                let mut b = m * (ctx.f + ctx.a * xt[i]);
                for &mm in &g.p_members[g.p_offsets[i]..g.p_offsets[i + 1]] {
                    let kk = g.group_of[mm as usize] as usize;
                    b += k[kk] * m * (rots[kk] * g.q[mm as usize] + cpin[kk]);
                }
                b += s.affine.rhs(i);
                b
            })
            .collect();
        let solver = &s.solver.as_ref().expect("built above").1;
        match solver {
            LinearSolver::Band(band) => {
                let mut y: Vec<Vec3> = band.order.iter().map(|&i| rhs[i as usize]).collect();
                band.solve(&mut y);
                s.x_new.copy_from_slice(&p.x);
                for (r, &i) in band.order.iter().enumerate() {
                    s.x_new[i as usize] = y[r];
                }
            }
            LinearSolver::Cg(diag) => {
                s.x_new.copy_from_slice(&p.x);
                let k = s.k.clone();
                cg_solve(g, p, &k, ctx.a, diag, &rhs, &mut s.x_new);
            }
        }
        Ok(())
    }

    #[allow(clippy::needless_range_loop)]
    fn phys_build_solver(&self, a: Real) -> Result<LinearSolver> {
        let g = &self.groups;
        let p = &self.particles;
        let k = &self.phys.k;
        let n = self.len();
        // Order the free particles body by body along each body's longest rest extent.
        let mut order: Vec<u32> = Vec::with_capacity(n);
        for b in &self.bodies {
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
                    .partial_cmp(&p.x_rest[v as usize][axis])
                    .unwrap()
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
            for &mm in &g.p_members[g.p_offsets[i]..g.p_offsets[i + 1]] {
                let kk = g.group_of[mm as usize] as usize;
                d += k[kk] * w * (1.0 - w / g.rest[kk].mass);
            }
            d += self.phys.affine.diag(i);
            diag[i] = d;
        }
        if nf * (bw + 1) > MAX_BAND_ENTRIES && self.phys.affine.is_active() {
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
        self.phys.affine.for_each_pair(g, |ia, ib, v| {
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

    fn phys_collide(&mut self) {
        if self.planes.is_empty() {
            return;
        }
        let planes = &self.planes;
        let xs = &self.phys.x_start;
        let p = &mut self.particles;
        let (q, radii, ori, pin) = (&p.q, &p.radii, &p.oriented, &p.pinned);
        p.x.par_iter_mut()
            .enumerate()
            .with_min_len(PAR_MIN)
            .for_each(|(i, x)| {
                if !pin[i] {
                    collide(x, &xs[i], &q[i], &radii[i], ori[i], planes);
                }
            });
    }

    /// The local–global iteration. Returns (iterations, residual if `tol` given).
    #[allow(clippy::too_many_arguments)]
    fn phys_iterate(
        &mut self,
        ctx: &Ctx,
        global: GlobalStep,
        accel: Acceleration,
        n: usize,
        tol: Option<Real>,
        mut trace: Option<&mut Vec<Real>>,
        mut probe: Option<(&[usize], &mut Vec<Vec3>)>,
    ) -> Result<(usize, Real)> {
        // Affine terms couple a group's members: only the direct global step handles them.
        let global = if self.phys.affine.is_active() {
            GlobalStep::Direct
        } else {
            global
        };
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
        self.phys_local();
        let mut obj = if need_obj {
            self.phys_objective(ctx)
        } else {
            0.0
        };
        if let Some(t) = trace.as_deref_mut() {
            t.push(obj);
        }
        if let Some((idx, out)) = probe.as_mut() {
            out.push(self.probe_mean(idx));
        }
        let mut omega = 1.0;
        let mut residual = Real::NAN;
        if let Some(tol) = tol {
            residual = self.phys_residual(ctx);
            if residual < tol {
                return Ok((0, residual));
            }
        }
        // Anderson mixes positions and orientations (as rotation vectors relative to the
        // orientations at the start, scaled by the ellipsoid size), so that its fixed-point map
        // has no hidden state.
        let any_oriented = anderson.is_some()
            && (0..self.len()).any(|i| self.particles.oriented[i] && !self.particles.pinned[i]);
        let (q_ref, q_scale): (Vec<Quat>, Vec<Real>) = if any_oriented {
            let p = &self.particles;
            (p.q.clone(), p.radii.iter().map(|r| r.norm()).collect())
        } else {
            (Vec::new(), Vec::new())
        };
        let mut q_cur: Vec<Quat> = Vec::new();
        let mut q_plain: Vec<Quat> = Vec::new();
        for it in 0..n {
            if any_oriented {
                q_cur.clone_from(&self.particles.q);
            }
            self.phys_orientations(ctx);
            match global {
                GlobalStep::GaussSeidel => {
                    self.phys_gauss_seidel(ctx);
                }
                GlobalStep::Jacobi | GlobalStep::Direct => {
                    if global == GlobalStep::Jacobi {
                        self.phys_jacobi(ctx);
                    } else {
                        self.phys_direct(ctx)?;
                    }
                    match accel {
                        Acceleration::None => self.particles.x.copy_from_slice(&self.phys.x_new),
                        Acceleration::Chebyshev { rho } => {
                            omega = if it < CHEBYSHEV_DELAY {
                                1.0
                            } else if it == CHEBYSHEV_DELAY {
                                2.0 / (2.0 - rho * rho)
                            } else {
                                4.0 / (4.0 - rho * rho * omega)
                            };
                            let s = &mut self.phys;
                            let x = &mut self.particles.x;
                            x.par_iter_mut()
                                .zip(s.x_prev.par_iter_mut())
                                .zip(s.x_new.par_iter())
                                .with_min_len(PAR_MIN)
                                .for_each(|((x, xp), xn)| {
                                    let next = omega * (xn - *xp) + *xp;
                                    *xp = *x;
                                    *x = next;
                                });
                        }
                        Acceleration::Anderson { .. } => {
                            let aa = anderson.as_mut().expect("anderson state");
                            if any_oriented {
                                q_plain.clone_from(&self.particles.q);
                                let enc =
                                    |x: &[Vec3], q: &[Quat]| -> Vec<Vec3> {
                                        let mut v = x.to_vec();
                                        v.extend(q.iter().zip(&q_ref).zip(&q_scale).map(
                                            |((q, r), s)| (q * r.inverse()).scaled_axis() * *s,
                                        ));
                                        v
                                    };
                                let cand = aa.mix(
                                    &enc(&self.particles.x, &q_cur),
                                    &enc(&self.phys.x_new, &q_plain),
                                );
                                let np = self.len();
                                self.particles.x.copy_from_slice(&cand[..np]);
                                let p = &mut self.particles;
                                for i in 0..np {
                                    if p.oriented[i] && !p.pinned[i] && q_scale[i] > 0.0 {
                                        p.q[i] = Quat::from_scaled_axis(cand[np + i] / q_scale[i])
                                            * q_ref[i];
                                    }
                                }
                            } else {
                                let cand = aa.mix(&self.particles.x, &self.phys.x_new);
                                self.particles.x.copy_from_slice(&cand);
                            }
                        }
                    }
                }
            }
            if ctx.dynamic {
                self.phys_collide();
            }
            self.phys_local();
            if let Some(aa) = anderson.as_mut() {
                let o = self.phys_objective(ctx);
                if o > obj + 1e-12 * obj.abs().max(Real::MIN_POSITIVE) || !o.is_finite() {
                    // Safeguard: the plain iterate never raises Φ.
                    self.particles.x.copy_from_slice(&self.phys.x_new);
                    if any_oriented {
                        self.particles.q.copy_from_slice(&q_plain);
                    }
                    if ctx.dynamic {
                        self.phys_collide();
                    }
                    self.phys_local();
                    obj = self.phys_objective(ctx);
                    aa.reset();
                } else {
                    obj = o;
                }
            } else if need_obj {
                obj = self.phys_objective(ctx);
            }
            if let Some(t) = trace.as_deref_mut() {
                t.push(obj);
            }
            if let Some((idx, out)) = probe.as_mut() {
                out.push(self.probe_mean(idx));
            }
            if let Some(tol) = tol {
                residual = self.phys_residual(ctx);
                if residual < tol {
                    return Ok((it + 1, residual));
                }
            }
        }
        Ok((n, residual))
    }

    /// One physical time step (called by [`World::step`] when the integrator is physical).
    pub(crate) fn physical_step(&mut self) {
        self.physical_step_impl(None)
            .expect("the physical step's linear system is positive definite");
    }

    fn physical_step_impl(&mut self, trace: Option<&mut Vec<Real>>) -> Result<()> {
        self.phys_prepare();
        let h = self.params.dt;
        let grav = self.params.gravity;
        {
            let p = &mut self.particles;
            let s = &mut self.phys;
            s.x_start.copy_from_slice(&p.x);
            s.q_start.copy_from_slice(&p.q);
            p.x.par_iter_mut()
                .zip(p.v.par_iter_mut())
                .zip(p.q.par_iter_mut())
                .zip(p.omega.par_iter())
                .zip(s.x_tilde.par_iter_mut())
                .zip(s.q_tilde.par_iter_mut())
                .enumerate()
                .with_min_len(PAR_MIN)
                .for_each(|(i, (((((x, v), q), w), xt), qt))| {
                    if p.pinned[i] {
                        *v = Vec3::zeros();
                        *xt = *x;
                        *qt = *q;
                        return;
                    }
                    *xt = *x + h * *v + h * h * grav;
                    *x += h * *v;
                    if p.oriented[i] {
                        *q = integrate_quat(q, w, h);
                    }
                    *qt = *q;
                });
            s.x_prev.copy_from_slice(&p.x);
        }
        let ctx = Ctx {
            a: 1.0 / (h * h),
            f: Vec3::zeros(),
            dynamic: true,
        };
        let pp = self.params.physical;
        self.phys_iterate(
            &ctx,
            pp.global,
            pp.acceleration,
            self.params.iterations,
            None,
            trace,
            None,
        )?;
        let damp = (1.0 - self.params.damping * h).max(0.0);
        let s = &self.phys;
        let p = &mut self.particles;
        p.x.par_iter_mut()
            .zip(p.v.par_iter_mut())
            .zip(p.q.par_iter())
            .zip(p.omega.par_iter_mut())
            .enumerate()
            .with_min_len(PAR_MIN)
            .for_each(|(i, (((x, v), q), w))| {
                if p.pinned[i] {
                    *x = s.x_start[i];
                    *v = Vec3::zeros();
                    *w = Vec3::zeros();
                    return;
                }
                *v = (*x - s.x_start[i]) * (damp / h);
                *w = angular_velocity(&s.q_start[i], q, h) * damp;
            });
        Ok(())
    }

    fn with_pool<T: Send>(&mut self, f: impl FnOnce(&mut World) -> T + Send) -> T {
        let pool = self.pool.take();
        let out = match &pool {
            Some(p) => p.install(|| f(self)),
            None => f(self),
        };
        self.pool = pool;
        out
    }

    /// One physical step that returns Φ before the first iteration and after each one (for
    /// checking that the local–global iteration never raises it). Counts as a step.
    pub fn physical_step_trace(&mut self) -> Result<Vec<Real>> {
        self.params.validate()?;
        let mut trace = Vec::new();
        self.with_pool(|w| w.physical_step_impl(Some(&mut trace)))?;
        self.time += self.params.dt;
        self.steps += 1;
        Ok(trace)
    }

    /// Total spring-frame energy E (J) of the current state, frames at equilibrium.
    pub fn energy(&mut self) -> Real {
        self.with_pool(|w| {
            w.phys_prepare();
            w.phys_local();
            w.phys_energy_now()
        })
    }

    /// Energy E (J) and its gradient ∂E/∂x_i = Σ_k k_k m_i (x_i − g_ik) (N), every particle.
    pub fn energy_gradient(&mut self) -> (Real, Vec<Vec3>) {
        self.with_pool(|w| {
            w.phys_prepare();
            w.phys_local();
            let e = w.phys_energy_now();
            let g = &w.groups;
            let p = &w.particles;
            let s = &w.phys;
            let grad: Vec<Vec3> = (0..p.x.len())
                .into_par_iter()
                .with_min_len(PAR_MIN)
                .map(|i| {
                    let mut gr = Vec3::zeros();
                    for &mm in &g.p_members[g.p_offsets[i]..g.p_offsets[i + 1]] {
                        let k = g.group_of[mm as usize] as usize;
                        let goal = s.rots[k] * g.q[mm as usize] + s.centers[k];
                        gr += s.k[k] * p.weight[i] * (p.x[i] - goal);
                    }
                    gr += s.affine.gradient(i);
                    gr
                })
                .collect();
            (e, grad)
        })
    }

    /// Static equilibrium under gravity with the pinned particles fixed: minimise
    /// E(x) − Σ m g·x. Positions are updated in place, velocities set to zero.
    /// Errors: a body without pinned particles (no equilibrium), invalid options.
    pub fn solve_static(&mut self, opts: &StaticOptions) -> Result<StaticReport> {
        self.solve_static_probed(opts, &[]).map(|r| r.0)
    }

    fn probe_mean(&self, idx: &[usize]) -> Vec3 {
        let s = idx
            .iter()
            .fold(Vec3::zeros(), |a, &i| a + self.particles.x[i]);
        s / (idx.len().max(1) as Real)
    }

    /// As [`World::solve_static`], also returning the mean position of the `probe` particles
    /// before the first iteration and after each one (for convergence studies).
    pub fn solve_static_probed(
        &mut self,
        opts: &StaticOptions,
        probe: &[usize],
    ) -> Result<(StaticReport, Vec<Vec3>)> {
        if let Some(&bad) = probe.iter().find(|&&i| i >= self.len()) {
            return Err(Error::new(format!(
                "probe: particle {bad} outside 0..{}",
                self.len()
            )));
        }
        if !(opts.tol >= 0.0 && opts.tol.is_finite()) {
            return Err(Error::new(format!(
                "tol: must be finite and >= 0, got {}",
                opts.tol
            )));
        }
        opts.acceleration.validate()?;
        if self.params.gravity.norm() > 0.0 {
            for (b, r) in self.bodies.iter().enumerate() {
                if !(r.start..r.start + r.count).any(|i| self.particles.pinned[i]) {
                    return Err(Error::new(format!(
                        "solve_static: body {b} has no pinned particle, so it has no static \
                         equilibrium under gravity"
                    )));
                }
            }
        }
        let grav = self.params.gravity;
        let opts = *opts;
        let mut hist = Vec::new();
        let h = &mut hist;
        let out = self.with_pool(move |w| -> Result<StaticReport> {
            w.phys_prepare();
            let ctx = Ctx {
                a: 0.0,
                f: grav,
                dynamic: false,
            };
            w.phys.x_prev.copy_from_slice(&w.particles.x);
            let (it, res) = w.phys_iterate(
                &ctx,
                opts.global,
                opts.acceleration,
                opts.max_iterations,
                Some(opts.tol),
                None,
                (!probe.is_empty()).then_some((probe, h)),
            )?;
            Ok(StaticReport {
                iterations: it,
                residual: res,
                converged: res < opts.tol,
                energy: w.phys_energy_now(),
            })
        })?;
        for v in self.particles.v.iter_mut() {
            *v = Vec3::zeros();
        }
        for w in self.particles.omega.iter_mut() {
            *w = Vec3::zeros();
        }
        Ok((out, hist))
    }
}

// ---------------------------------------------------------------------------------------------
// Linear algebra: banded Cholesky, conjugate gradients, Anderson mixing
// ---------------------------------------------------------------------------------------------

/// Lower band of a symmetric positive definite matrix, factored in place (L Lᵀ).
struct Band {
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
fn apply_system(
    g: &crate::world::Groups,
    p: &crate::world::Particles,
    k: &[Real],
    a: Real,
    v: &[Vec3],
    out: &mut [Vec3],
) {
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
            for &mm in &g.p_members[g.p_offsets[i]..g.p_offsets[i + 1]] {
                let kk = g.group_of[mm as usize] as usize;
                s += k[kk] * w * (v[i] - c[kk]);
            }
            *o = s;
        });
}

/// Jacobi-preconditioned conjugate gradients on the free particles, warm-started from `x`
/// (pinned entries of `x` are kept and their coupling is already in `rhs`).
fn cg_solve(
    g: &crate::world::Groups,
    p: &crate::world::Particles,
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

/// Anderson mixing (type II) on the particle positions.
struct Anderson {
    depth: usize,
    df: Vec<Vec<Vec3>>,
    dg: Vec<Vec<Vec3>>,
    prev: Option<(Vec<Vec3>, Vec<Vec3>)>,
}

impl Anderson {
    fn new(depth: usize) -> Anderson {
        Anderson {
            depth,
            df: Vec::new(),
            dg: Vec::new(),
            prev: None,
        }
    }

    fn reset(&mut self) {
        self.df.clear();
        self.dg.clear();
        self.prev = None;
    }

    /// Next iterate from x and its plain update g = G(x).
    fn mix(&mut self, x: &[Vec3], g: &[Vec3]) -> Vec<Vec3> {
        let f: Vec<Vec3> = x.iter().zip(g).map(|(a, b)| b - a).collect();
        if let Some((fp, gp)) = self.prev.take() {
            if self.df.len() == self.depth {
                self.df.remove(0);
                self.dg.remove(0);
            }
            self.df
                .push(f.iter().zip(&fp).map(|(a, b)| a - b).collect());
            self.dg
                .push(g.iter().zip(&gp).map(|(a, b)| a - b).collect());
        }
        self.prev = Some((f.clone(), g.to_vec()));
        let m = self.df.len();
        if m == 0 {
            return g.to_vec();
        }
        let mut gram = nalgebra::DMatrix::<Real>::zeros(m, m);
        let mut rhs = nalgebra::DVector::<Real>::zeros(m);
        for a in 0..m {
            for b in a..m {
                let v = dot(&self.df[a], &self.df[b]);
                gram[(a, b)] = v;
                gram[(b, a)] = v;
            }
            rhs[a] = dot(&self.df[a], &f);
        }
        let tr = gram.trace().max(Real::MIN_POSITIVE);
        for a in 0..m {
            gram[(a, a)] += 1e-12 * tr;
        }
        let Some(gamma) = gram.cholesky().map(|c| c.solve(&rhs)) else {
            return g.to_vec();
        };
        let mut out = g.to_vec();
        for (a, dg) in self.dg.iter().enumerate() {
            let ga = gamma[a];
            for (o, d) in out.iter_mut().zip(dg) {
                *o -= ga * d;
            }
        }
        out
    }
}
