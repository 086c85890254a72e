//! Settings of the time step and of both integrators, validated in one place.
//!
//! Every setter of [`crate::world::World`] and every binding goes through [`Params::validate`]
//! (or the checks it calls), so one rule has one message.

use crate::error::{check_positive, Error, Result};
use crate::math::{Real, Vec3};

/// Upper bound on shape-matching rounds / local–global iterations per step: far above any
/// useful value, low enough that a typo (1e18) cannot hang a step.
pub const MAX_ITERATIONS_PER_STEP: usize = 1_000_000;

/// Default spring stiffness per unit mass (1/s²) of every group.
pub const DEFAULT_STIFFNESS: Real = 1.0e4;

/// Iteration scheme for the shape-matching rounds.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Solver {
    /// All groups from the same positions, then every particle moved (parallel).
    Jacobi,
    /// Group by group, each moving its members at once (serial).
    GaussSeidel,
}

impl Solver {
    /// Parse "jacobi" or "gauss-seidel".
    pub fn parse(s: &str) -> Result<Solver> {
        match s {
            "jacobi" => Ok(Solver::Jacobi),
            "gauss-seidel" | "gauss_seidel" => Ok(Solver::GaussSeidel),
            _ => Err(Error::new(format!(
                "solver: unknown solver {s:?}; expected 'jacobi' or 'gauss-seidel'"
            ))),
        }
    }
    /// Name accepted by [`Solver::parse`].
    pub fn name(&self) -> &'static str {
        match self {
            Solver::Jacobi => "jacobi",
            Solver::GaussSeidel => "gauss-seidel",
        }
    }
}

/// Which time integrator [`crate::world::World::step`] runs.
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
    /// Rotations fixed, the sparse linear system solved exactly (factored once).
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

/// Time discretisation of the physical integrator. Both are one minimisation of the same form
/// (inertia + spring-frame energy) per step, so they share the local–global solver.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum Scheme {
    /// Implicit (backward) Euler: unconditionally stable, first order, and strongly damped at
    /// dt·ω ≳ 1 (the amplitude of a mode falls by a factor 1/(1 + (ω h)²)^½ per step).
    #[default]
    ImplicitEuler,
    /// Implicit midpoint: an implicit Euler half step to y = (x_n + x_{n+1})/2, then
    /// x_{n+1} = 2y − x_n. Second order and, for a quadratic energy, energy conserving: no
    /// numerical damping of any mode (damping comes only from [`Params::rayleigh`] and
    /// `damping`).
    Midpoint,
}

impl Scheme {
    /// Parse "implicit-euler" or "midpoint".
    pub fn parse(s: &str) -> Result<Scheme> {
        match s {
            "implicit-euler" | "euler" => Ok(Scheme::ImplicitEuler),
            "midpoint" | "implicit-midpoint" => Ok(Scheme::Midpoint),
            _ => Err(Error::new(format!(
                "scheme: unknown {s:?}; expected 'implicit-euler' or 'midpoint'"
            ))),
        }
    }
    /// Name accepted by [`Scheme::parse`].
    pub fn name(&self) -> &'static str {
        match self {
            Scheme::ImplicitEuler => "implicit-euler",
            Scheme::Midpoint => "midpoint",
        }
    }
}

/// How the physical integrator minimises a step's objective Φ (inertia + spring-frame energy).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum StepMethod {
    /// Block-coordinate descent: frames, then the global step ([`GlobalStep`], with
    /// [`Acceleration`]); one round per iteration.
    #[default]
    LocalGlobal,
    /// Quasi-Newton (L-BFGS) on Φ over the positions, its initial Hessian the energy's Hessian at
    /// rest plus M/h² (`crate::physical` `newton`); one line-searched iteration per iteration.
    /// Steps it does not apply to (contact possible, free oriented particles) take the
    /// local–global iteration.
    Newton,
}

impl StepMethod {
    /// Parse "local-global" or "newton".
    pub fn parse(s: &str) -> Result<StepMethod> {
        match s {
            "local-global" => Ok(StepMethod::LocalGlobal),
            "newton" => Ok(StepMethod::Newton),
            _ => Err(Error::new(format!(
                "step_method: unknown {s:?}; expected 'local-global' or 'newton'"
            ))),
        }
    }
    /// Name accepted by [`StepMethod::parse`].
    pub fn name(&self) -> &'static str {
        match self {
            StepMethod::LocalGlobal => "local-global",
            StepMethod::Newton => "newton",
        }
    }
}

/// Settings of the physical solver (used when [`Integrator::Physical`] is selected). The number
/// of iterations per step is [`Params::iterations`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PhysicalParams {
    /// Global step.
    pub global: GlobalStep,
    /// Acceleration.
    pub acceleration: Acceleration,
    /// Time discretisation.
    pub scheme: Scheme,
    /// Minimiser of each step.
    pub method: StepMethod,
}

impl Default for PhysicalParams {
    fn default() -> Self {
        PhysicalParams {
            global: GlobalStep::Direct,
            acceleration: Acceleration::None,
            scheme: Scheme::ImplicitEuler,
            method: StepMethod::LocalGlobal,
        }
    }
}

impl PhysicalParams {
    /// Check every field.
    pub fn validate(&self) -> Result<()> {
        self.acceleration.validate()
    }
}

/// Global parameters of the time step.
#[derive(Clone, Copy, Debug)]
pub struct Params {
    /// Time step Δt (s).
    pub dt: Real,
    /// Shape-matching rounds (or local–global iterations) per step.
    pub iterations: usize,
    /// Gravity (m/s²).
    pub gravity: Vec3,
    /// Velocity damping rate (1/s): v ← v · max(0, 1 − damping Δt).
    pub damping: Real,
    /// Iteration scheme of the position-based integrator.
    pub solver: Solver,
    /// Time integrator: position-based (OP, stiffness α) or physical (stiffness k).
    pub integrator: Integrator,
    /// Settings of the physical integrator.
    pub physical: PhysicalParams,
    /// Particle–particle contact ([`crate::contact`]).
    pub contact: ContactParams,
    /// Rayleigh damping C = a₀ M + a₁ K of the physical integrator, inside its implicit
    /// step ([`crate::physical`]); ignored by the position-based one.
    pub rayleigh: Rayleigh,
}

/// Rayleigh damping C = a₀ M + a₁ K of the physical integrator (`docs/theory.md` §6.2,
/// "Rayleigh damping"): a mode of angular frequency ω gets the damping ratio
/// ζ = a₀/(2ω) + a₁ω/2. The stiffness part is a dashpot on every spring's (and affine
/// term's) residual in its frame, so it does not damp rigid motion; the mass part does (it
/// damps every particle's velocity). Zero (the default) leaves the step as it was, bit for bit.
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub struct Rayleigh {
    /// a₀ (1/s): mass-proportional part.
    pub mass: Real,
    /// a₁ (s): stiffness-proportional part.
    pub stiffness: Real,
}

impl Rayleigh {
    /// Both coefficients zero.
    pub fn is_zero(&self) -> bool {
        self.mass == 0.0 && self.stiffness == 0.0
    }

    /// Stiffness-proportional damping with ratio `zeta` at angular frequency `omega` (rad/s):
    /// a₁ = 2ζ/ω.
    pub fn from_ratio(zeta: Real, omega: Real) -> Result<Rayleigh> {
        if !(zeta >= 0.0 && zeta.is_finite()) {
            return Err(Error::new(format!(
                "damping_ratio: must be finite and >= 0, got {zeta}"
            )));
        }
        check_positive("omega", omega)?;
        let r = Rayleigh {
            mass: 0.0,
            stiffness: 2.0 * zeta / omega,
        };
        r.validate()?;
        Ok(r)
    }

    /// Check both coefficients (finite, ≥ 0); errors name the argument.
    pub fn validate(&self) -> Result<()> {
        for (name, v) in [
            ("rayleigh_mass", self.mass),
            ("rayleigh_stiffness", self.stiffness),
        ] {
            if !(v >= 0.0 && v.is_finite()) {
                return Err(Error::new(format!(
                    "{name}: must be finite and >= 0, got {v}"
                )));
            }
        }
        Ok(())
    }
}

impl Default for Params {
    fn default() -> Self {
        Params {
            dt: 1.0 / 60.0,
            iterations: 10,
            gravity: Vec3::new(0.0, 0.0, -9.81),
            damping: 0.0,
            solver: Solver::Jacobi,
            integrator: Integrator::PositionBased,
            physical: PhysicalParams::default(),
            contact: ContactParams::default(),
            rayleigh: Rayleigh::default(),
        }
    }
}

impl Params {
    /// Check every field; errors name the field.
    pub fn validate(&self) -> Result<()> {
        check_positive("dt", self.dt)?;
        check_iterations(self.iterations)?;
        if !self.gravity.iter().all(|v| v.is_finite()) {
            return Err(Error::new("gravity: must be finite"));
        }
        if !(self.damping >= 0.0 && self.damping.is_finite()) {
            return Err(Error::new(format!(
                "damping: must be finite and >= 0, got {}",
                self.damping
            )));
        }
        self.physical.validate()?;
        self.rayleigh.validate()?;
        self.contact.validate()
    }
}

/// Particle–particle contact between bodies and within them ([`crate::contact`]); colliders
/// and planes carry their own friction and act whatever `enabled` says.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ContactParams {
    /// Particle–particle contact on (the default) or off.
    pub enabled: bool,
    /// Static friction coefficient μ_s ≥ 0 between particles.
    pub friction_static: Real,
    /// Kinetic friction coefficient μ_k ≥ 0 between particles (at most μ_s).
    pub friction_kinetic: Real,
    /// Coefficient of restitution e in [0, 1] of particle–particle and collider contacts
    /// (a velocity pass after the step; 0: inelastic, the default).
    pub restitution: Real,
    /// Over-relaxation ω in (0, 2) of the averaged (Jacobi) contact corrections.
    pub relaxation: Real,
    /// Particle–particle passes per projection (after every round or iteration), 1..=64.
    pub passes: usize,
}

impl Default for ContactParams {
    fn default() -> Self {
        ContactParams {
            enabled: true,
            friction_static: 0.5,
            friction_kinetic: 0.4,
            restitution: 0.0,
            relaxation: 1.5,
            passes: 1,
        }
    }
}

impl ContactParams {
    /// Check every field; errors name the field.
    pub fn validate(&self) -> Result<()> {
        for (name, v) in [
            ("contact_friction_static", self.friction_static),
            ("contact_friction_kinetic", self.friction_kinetic),
        ] {
            if !(v >= 0.0 && v.is_finite()) {
                return Err(Error::new(format!(
                    "{name}: must be finite and >= 0, got {v}"
                )));
            }
        }
        if self.friction_kinetic > self.friction_static {
            return Err(Error::new(format!(
                "contact_friction_kinetic: must not exceed the static coefficient {}, got {}",
                self.friction_static, self.friction_kinetic
            )));
        }
        if !(0.0..=1.0).contains(&self.restitution) {
            return Err(Error::new(format!(
                "contact_restitution: must lie in [0, 1], got {}",
                self.restitution
            )));
        }
        if !(1..=64).contains(&self.passes) {
            return Err(Error::new(format!(
                "contact_passes: must lie in 1..=64, got {}",
                self.passes
            )));
        }
        if !(self.relaxation > 0.0 && self.relaxation < 2.0) {
            return Err(Error::new(format!(
                "contact_relaxation: must lie in (0, 2), got {}",
                self.relaxation
            )));
        }
        Ok(())
    }
}

/// Iterations per step in 1..=[`MAX_ITERATIONS_PER_STEP`].
pub fn check_iterations(n: usize) -> Result<()> {
    if !(1..=MAX_ITERATIONS_PER_STEP).contains(&n) {
        return Err(Error::new(format!(
            "iterations: must lie in 1..={MAX_ITERATIONS_PER_STEP}, got {n}"
        )));
    }
    Ok(())
}

/// Options of [`crate::world::World::solve_static`].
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

impl StaticOptions {
    /// Check every field.
    pub fn validate(&self) -> Result<()> {
        if !(self.tol >= 0.0 && self.tol.is_finite()) {
            return Err(Error::new(format!(
                "tol: must be finite and >= 0, got {}",
                self.tol
            )));
        }
        if self.max_iterations > 100 * MAX_ITERATIONS_PER_STEP {
            return Err(Error::new(format!(
                "max_iterations: must be <= {}, got {}",
                100 * MAX_ITERATIONS_PER_STEP,
                self.max_iterations
            )));
        }
        self.acceleration.validate()
    }
}

/// Outcome of [`crate::world::World::solve_static`].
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
