//! The simulation world: the [`State`], the chosen integrator, and the thread pool.
//!
//! Dependencies run one way: `math → polar → shape_match → state → step → contact →
//! {op, physical} → world`. The world owns the state, both solvers' scratch and the contact
//! solver (colliders included); every change of the state from outside goes through a
//! validated setter here, and a rejected call leaves the world exactly as it was. `World` is
//! `Clone`: a copy is a snapshot (the bindings use it to make composite operations
//! transactional).

use crate::contact::colliders::Motion;
use crate::contact::colliders::{Collider, ColliderDesc};
use crate::contact::{ContactSolver, ContactStats};
use crate::error::{check_points, Error, Result};
use crate::math::{Mat3, Quat, Real, Vec3};
use crate::op::OpSolver;
use crate::physical::affine::AffineTerm;
use crate::physical::PhysSolver;
use crate::settings::{check_stiffness, Integrator, Params, StaticOptions, StaticReport};
use crate::shape_match::GoalMap;
use crate::state::kinematic::{self, Link, PinDriver, PinGroup};
use crate::state::{BodyRange, BodySpec, Groups, Particles, State};
use std::sync::Arc;

pub use crate::collision::Plane;

/// Most threads a world's pool may have.
pub const MAX_THREADS: usize = 1024;

/// A simulation world.
#[derive(Clone)]
pub struct World {
    params: Params,
    state: State,
    op: OpSolver,
    phys: PhysSolver,
    contact: ContactSolver,
    pool: Option<Arc<rayon::ThreadPool>>,
    ell: Vec<Mat3>,
    time: Real,
    steps: u64,
}

impl Default for World {
    fn default() -> Self {
        World {
            params: Params::default(),
            state: State::default(),
            op: OpSolver::default(),
            phys: PhysSolver::default(),
            contact: ContactSolver::default(),
            pool: None,
            ell: Vec::new(),
            time: 0.0,
            steps: 0,
        }
    }
}

impl World {
    /// Empty world with validated parameters.
    pub fn new(params: Params) -> Result<World> {
        params.validate()?;
        Ok(World {
            params,
            ..World::default()
        })
    }

    /// Run the parallel loops on a pool of `n` threads (0: rayon's global pool). Results do not
    /// depend on `n`.
    pub fn set_threads(&mut self, n: usize) -> Result<()> {
        if n > MAX_THREADS {
            return Err(Error::new(format!(
                "threads: must lie in 0..={MAX_THREADS}, got {n}"
            )));
        }
        self.pool = if n == 0 {
            None
        } else {
            Some(Arc::new(
                rayon::ThreadPoolBuilder::new()
                    .num_threads(n)
                    .build()
                    .map_err(|e| Error::new(format!("threads: {e}")))?,
            ))
        };
        Ok(())
    }

    fn with_pool<T: Send>(&mut self, f: impl FnOnce(&mut World) -> T + Send) -> T {
        match self.pool.clone() {
            Some(p) => p.install(|| f(self)),
            None => f(self),
        }
    }

    // --- reading -----------------------------------------------------------------------------

    /// Step parameters.
    pub fn params(&self) -> &Params {
        &self.params
    }
    /// Replace the step parameters (validated; unchanged on error).
    pub fn set_params(&mut self, p: Params) -> Result<()> {
        p.validate()?;
        self.params = p;
        Ok(())
    }
    /// Change the step parameters in place (validated; unchanged on error).
    pub fn update_params(&mut self, f: impl FnOnce(&mut Params)) -> Result<()> {
        let mut p = self.params;
        f(&mut p);
        self.set_params(p)
    }
    /// The simulated state.
    pub fn state(&self) -> &State {
        &self.state
    }
    /// Particles.
    pub fn particles(&self) -> &Particles {
        &self.state.particles
    }
    /// Groups.
    pub fn groups(&self) -> &Groups {
        &self.state.groups
    }
    /// Bodies (particle and group ranges).
    pub fn bodies(&self) -> &[BodyRange] {
        &self.state.bodies
    }
    /// Collision planes.
    pub fn planes(&self) -> &[Plane] {
        &self.state.planes
    }
    /// Simulated time (s).
    pub fn time(&self) -> Real {
        self.time
    }
    /// Steps taken.
    pub fn steps(&self) -> u64 {
        self.steps
    }
    /// Number of particles.
    pub fn len(&self) -> usize {
        self.state.len()
    }
    /// True when the world has no particles.
    pub fn is_empty(&self) -> bool {
        self.state.is_empty()
    }
    /// Number of bodies that take the lattice box-sum path of the position-based integrator.
    pub fn lattice_body_count(&mut self) -> usize {
        self.op.prepare(&self.state);
        self.op.lattice_body_count()
    }

    // --- building ----------------------------------------------------------------------------

    /// Add a half-space plane n·x ≥ offset with friction μ.
    pub fn add_plane(&mut self, normal: Vec3, offset: Real, friction: Real) -> Result<()> {
        self.state.add_plane(normal, offset, friction)
    }
    /// Remove every plane.
    pub fn clear_planes(&mut self) {
        self.state.planes.clear();
    }
    /// Validate a body and append it; on error nothing changes.
    pub fn add_body(&mut self, spec: &BodySpec) -> Result<BodyRange> {
        self.state.add_body(spec)
    }

    // --- contact -----------------------------------------------------------------------------

    /// Validate a collider and add it (its motion's clock starts now); returns its index.
    /// Unchanged on error.
    pub fn add_collider(&mut self, desc: ColliderDesc) -> Result<usize> {
        self.contact.add_collider(desc, self.time)
    }
    /// The colliders, in the order they were added.
    pub fn colliders(&self) -> &[Collider] {
        self.contact.colliders()
    }
    /// Remove every collider; particles attached to one stay pinned where they are.
    pub fn clear_colliders(&mut self) {
        self.contact.clear_colliders();
        self.state
            .kin
            .groups
            .retain(|g| !matches!(g.driver, PinDriver::Collider { .. }));
    }
    /// The lattice sites (integer coordinates) body `body`'s particles were sampled on, one per
    /// particle: a hint that lets the position-based solver sum its groups as box sums over
    /// that lattice (`docs/engine.md`, *Lattice path*) where the positions alone do not show
    /// the lattice (a turned box, a mesh filled on a lattice with its cut cells' particles at
    /// their centroids). It changes no result beyond the order of the sums, and only where the
    /// body's groups are exactly the sites' 3×3×3 stencils; otherwise it is ignored.
    /// Unchanged on error.
    pub fn set_lattice_sites(&mut self, body: usize, sites: Vec<[u32; 3]>) -> Result<()> {
        crate::contact::check_body(&self.state, body)?;
        crate::state::check_lattice_sites(self.state.bodies[body].count, &sites)?;
        self.state
            .lattice_sites
            .insert(body, std::sync::Arc::new(sites));
        self.state.revision += 1;
        Ok(())
    }
    /// Particle–particle contact of body `body` (with the others and itself) on or off.
    pub fn set_body_contact(&mut self, body: usize, on: bool) -> Result<()> {
        crate::contact::check_body(&self.state, body)?;
        if self.state.bodies[body].contact != on {
            self.state.bodies[body].contact = on;
            self.state.revision += 1;
        }
        Ok(())
    }
    /// What the last contact pass found, and the seconds spent in contact so far.
    pub fn contact_stats(&self) -> ContactStats {
        self.contact.stats()
    }
    /// Forces of the contacts that were constraints of the physical integrator's last global
    /// solve (planes, colliders, particle pairs; empty where contact was projected).
    pub fn contact_forces(&self) -> &[crate::physical::ContactForce] {
        self.phys.contact_forces()
    }
    /// Counters of the physical integrator's constrained contact solves.
    pub fn constraint_stats(&self) -> crate::physical::ConstraintStats {
        self.phys.constraint_stats()
    }
    /// Whether the physical integrator's last step took the quasi-Newton iteration
    /// ([`crate::settings::StepMethod::Newton`]; it falls back to local–global where it does not
    /// apply).
    pub fn last_step_newton(&self) -> bool {
        self.phys.last_step_newton
    }
    /// Iterations the last quasi-Newton step took: the budget, or more with the midpoint scheme
    /// where the budget left the step unconverged (`physical::newton::MIDPOINT_TOL`); 0 when it
    /// did not run.
    pub fn last_step_iterations(&self) -> usize {
        self.phys.last_step_iterations
    }
    /// Whether the physical integrator's last midpoint step reached its tolerance
    /// (`physical::newton::MIDPOINT_TOL` of the step's starting gradient); an unconverged midpoint
    /// step adds energy. True for implicit Euler and before any step.
    pub fn last_step_converged(&self) -> bool {
        !self.phys.last_step_unconverged
    }
    /// Midpoint steps so far that ended unconverged ([`World::last_step_converged`]).
    pub fn unconverged_steps(&self) -> u64 {
        self.phys.unconverged_steps
    }
    /// Set the accumulated contact time to zero.
    pub fn reset_contact_timer(&mut self) {
        self.contact.reset_timer();
    }

    // --- kinematic pins and attachments ([`crate::state::kinematic`]) ------------------------

    fn check_particles(&self, name: &str, idx: &[usize], distinct: bool) -> Result<()> {
        let n = self.len();
        if idx.is_empty() {
            return Err(Error::new(format!("{name}: no particle given")));
        }
        if let Some(&i) = idx.iter().find(|&&i| i >= n) {
            return Err(Error::new(format!("{name}: particle {i} outside 0..{n}")));
        }
        if distinct {
            let mut s = idx.to_vec();
            s.sort_unstable();
            if let Some(w) = s.windows(2).find(|w| w[0] == w[1]) {
                return Err(Error::new(format!(
                    "{name}: particle {} is given twice",
                    w[0]
                )));
            }
        }
        Ok(())
    }

    fn add_pin_group(&mut self, idx: &[usize], driver: PinDriver) -> Result<usize> {
        self.check_particles("particles", idx, true)?;
        let moving: Vec<bool> = {
            let mut m = vec![false; self.len()];
            for g in &self.state.kin.groups {
                for &i in &g.particles {
                    m[i as usize] = true;
                }
            }
            m
        };
        if let Some(&i) = idx.iter().find(|&&i| moving[i]) {
            return Err(Error::new(format!(
                "particles: particle {i} already follows a pin motion (clear_pin_motions first)"
            )));
        }
        let p = &mut self.state.particles;
        let group = PinGroup {
            particles: idx.iter().map(|&i| i as u32).collect(),
            x0: idx.iter().map(|&i| p.x[i]).collect(),
            q0: idx.iter().map(|&i| p.q[i]).collect(),
            driver,
        };
        let mut changed = false;
        for &i in idx {
            changed |= !p.pinned[i];
            p.pinned[i] = true;
        }
        if changed {
            self.state.revision += 1;
        }
        self.state.kin.groups.push(group);
        Ok(self.state.kin.groups.len() - 1)
    }

    /// Pin particles `idx` and move them rigidly from now on: `motion` a constant velocity
    /// (from the current time) or keyframes (world times; positions are displacements of
    /// `pivot`, rotations about it); `pivot` defaults to their centroid. Returns the motion's
    /// index. Unchanged on error (a particle out of range, given twice or already moving, an
    /// invalid motion).
    pub fn pin_motion(
        &mut self,
        idx: &[usize],
        motion: Motion,
        pivot: Option<Vec3>,
    ) -> Result<usize> {
        kinematic::check_motion(&motion)?;
        self.check_particles("particles", idx, true)?;
        let pivot = match pivot {
            Some(c) => {
                kinematic::check_bounded("pivot", &[c])?;
                c
            }
            None => {
                let p = &self.state.particles;
                idx.iter().fold(Vec3::zeros(), |a, &i| a + p.x[i]) / idx.len() as Real
            }
        };
        let t0 = self.time;
        self.add_pin_group(idx, PinDriver::Motion { motion, pivot, t0 })
    }

    /// Pin particles `idx` to collider `collider`: from now on they move rigidly with it.
    /// Returns the motion's index; unchanged on error.
    pub fn attach_to_collider(&mut self, idx: &[usize], collider: usize) -> Result<usize> {
        let nc = self.contact.colliders().len();
        let Some(c) = self.contact.colliders().get(collider) else {
            return Err(Error::new(format!(
                "collider: no collider {collider}; the world has {nc}"
            )));
        };
        let pose0 = c.pose_at(self.time);
        self.add_pin_group(idx, PinDriver::Collider { collider, pose0 })
    }

    /// The pin motions, in the order they were set.
    pub fn pin_motions(&self) -> &[PinGroup] {
        &self.state.kin.groups
    }

    /// Remove every pin motion; the particles stay pinned where they are.
    pub fn clear_pin_motions(&mut self) {
        self.state.kin.groups.clear();
        self.state.kin.once.clear();
    }

    /// Targets for the next step only: pinned particle `idx[k]` ends the step at `targets[k]`
    /// (moving along the straight line there, velocity (target − x)/Δt), overriding its
    /// motion for that step. Calls before a step add up (a later target for the same particle
    /// wins). Unchanged on error (a particle out of range, given twice or not pinned, a target
    /// not finite or beyond ±1e15 m).
    pub fn set_pin_targets(&mut self, idx: &[usize], targets: &[Vec3]) -> Result<()> {
        self.check_particles("indices", idx, true)?;
        if targets.len() != idx.len() {
            return Err(Error::new(format!(
                "positions: expected {} rows (one per index), got {}",
                idx.len(),
                targets.len()
            )));
        }
        kinematic::check_bounded("positions", targets)?;
        if let Some(&i) = idx.iter().find(|&&i| !self.state.particles.pinned[i]) {
            return Err(Error::new(format!(
                "indices: particle {i} is not pinned (pin it first)"
            )));
        }
        self.state
            .kin
            .once
            .extend(idx.iter().zip(targets).map(|(&i, &y)| (i as u32, y)));
        Ok(())
    }

    /// Attach particle `a[k]` to particle `b[k]` for every k: a distance constraint at their
    /// current distance, with compliance `compliance` (m/N, ≥ 0; 0 hard). Returns the index of
    /// the first new link. Unchanged on error.
    pub fn attach(&mut self, a: &[usize], b: &[usize], compliance: Real) -> Result<usize> {
        self.check_particles("a", a, false)?;
        self.check_particles("b", b, false)?;
        if a.len() != b.len() {
            return Err(Error::new(format!(
                "b: expected {} particles (one per particle of a), got {}",
                a.len(),
                b.len()
            )));
        }
        if let Some(k) = (0..a.len()).find(|&k| a[k] == b[k]) {
            return Err(Error::new(format!(
                "b: entry {k} attaches particle {} to itself",
                a[k]
            )));
        }
        if !(0.0..=kinematic::MAX_COMPLIANCE).contains(&compliance) {
            return Err(Error::new(format!(
                "compliance: must lie in [0, {:e}] m/N, got {compliance}",
                kinematic::MAX_COMPLIANCE
            )));
        }
        let x = &self.state.particles.x;
        let first = self.state.kin.links.len();
        self.state
            .kin
            .links
            .extend(a.iter().zip(b).map(|(&i, &j)| Link {
                a: i as u32,
                b: j as u32,
                rest: (x[i] - x[j]).norm(),
                compliance,
            }));
        let nl = self.state.kin.links.len();
        self.state.kin.lambda.resize(nl, Vec3::zeros());
        Ok(first)
    }

    /// The attachments, in the order they were made.
    pub fn attachments(&self) -> &[Link] {
        &self.state.kin.links
    }

    /// Tension (N) of every attachment in the last step (see [`kinematic::tensions`]).
    pub fn attachment_tensions(&self) -> Vec<Real> {
        kinematic::tensions(&self.state.kin, self.params.dt)
    }

    /// Remove every attachment.
    pub fn clear_attachments(&mut self) {
        self.state.kin.links.clear();
        self.state.kin.lambda.clear();
    }

    // --- validated setters -------------------------------------------------------------------

    fn check_len(&self, name: &str, len: usize) -> Result<()> {
        if len != self.len() {
            return Err(Error::new(format!(
                "{name}: expected {} rows (one per particle), got {len}",
                self.len()
            )));
        }
        Ok(())
    }
    /// Set all positions (m).
    pub fn set_positions(&mut self, x: Vec<Vec3>) -> Result<()> {
        self.check_len("positions", x.len())?;
        check_points("positions", &x)?;
        self.state.particles.x = x;
        Ok(())
    }
    /// Set all velocities (m/s).
    pub fn set_velocities(&mut self, v: Vec<Vec3>) -> Result<()> {
        self.check_len("velocities", v.len())?;
        check_points("velocities", &v)?;
        self.state.particles.v = v;
        Ok(())
    }
    /// Set all orientations (unit quaternions).
    pub fn set_orientations(&mut self, q: Vec<Quat>) -> Result<()> {
        self.check_len("orientations", q.len())?;
        crate::error::check_unit_quats("orientations", &q)?;
        self.state.particles.q = q;
        Ok(())
    }
    /// Set all angular velocities (rad/s).
    pub fn set_angular_velocities(&mut self, w: Vec<Vec3>) -> Result<()> {
        self.check_len("angular_velocities", w.len())?;
        check_points("angular_velocities", &w)?;
        self.state.particles.omega = w;
        Ok(())
    }
    /// Set the pin flags (a particle of zero mass stays pinned).
    pub fn set_pinned(&mut self, pinned: Vec<bool>) -> Result<()> {
        self.check_len("pinned", pinned.len())?;
        self.state.particles.pinned = pinned;
        self.state.revision += 1;
        Ok(())
    }
    /// Set α of every particle, each in [0, 1].
    pub fn set_alpha(&mut self, alpha: Vec<Real>) -> Result<()> {
        self.check_len("alpha", alpha.len())?;
        if let Some((i, a)) = alpha
            .iter()
            .enumerate()
            .find(|(_, a)| !(0.0..=1.0).contains(*a))
        {
            return Err(Error::new(format!(
                "alpha: entry {i} is {a}; stiffness must lie in [0, 1]"
            )));
        }
        self.state.particles.alpha = alpha;
        Ok(())
    }
    /// Stiffness per group (1/s²).
    pub fn stiffness(&self) -> &[Real] {
        &self.state.groups.k
    }
    /// Set the stiffness (1/s², per unit mass) of groups `start..start + count`; a single
    /// value applies to all `count` groups.
    pub fn set_stiffness(&mut self, start: usize, count: usize, k: &[Real]) -> Result<()> {
        let ng = self.state.groups.len();
        if start.checked_add(count).is_none_or(|e| e > ng) {
            return Err(Error::new(format!(
                "groups: range {start}..{start}+{count} outside 0..{ng}"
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
        for j in 0..count {
            self.state.groups.k[start + j] = if k.len() == 1 { k[0] } else { k[j] };
        }
        Ok(())
    }
    /// Set the affine terms of the physical solver (replacing any set before); see
    /// [`crate::physical::affine`]. An empty list removes them. Unchanged on error.
    pub fn set_affine_terms(&mut self, terms: Vec<AffineTerm>) -> Result<()> {
        self.phys.set_affine_terms(&self.state, terms)
    }
    /// Number of affine terms set.
    pub fn affine_term_count(&self) -> usize {
        self.phys.affine_term_count()
    }

    // --- stepping ----------------------------------------------------------------------------

    /// Advance `n` steps. An error (a singular physical system) is reported before the step
    /// that would hit it changes anything.
    pub fn step(&mut self, n: usize) -> Result<()> {
        self.params.validate()?;
        self.with_pool(|w| {
            for _ in 0..n {
                w.step_once(None)?;
            }
            Ok(())
        })
    }

    fn step_once(&mut self, trace: Option<&mut Vec<Real>>) -> Result<()> {
        let moving = self.begin_pins();
        let r = self.integrate(trace);
        self.end_pins(&moving, r.is_ok());
        r
    }

    /// Targets of the moving pins at the end of the coming step; their path velocity goes into
    /// `pin_v` (see [`crate::state::kinematic`]). Returns (particle, start, target, target q).
    fn begin_pins(&mut self) -> Vec<(u32, Vec3, Vec3, Quat)> {
        let kin = &mut self.state.kin;
        kin.lambda.clear();
        kin.lambda.resize(kin.links.len(), Vec3::zeros());
        if kin.groups.is_empty() && kin.once.is_empty() {
            return Vec::new();
        }
        let t1 = self.time + self.params.dt;
        let mut tg = Vec::new();
        let cs = self.contact.colliders();
        let pose = |c: usize, t: Real| cs.get(c).map(|c| c.pose_at(t));
        for g in &kin.groups {
            g.targets(&pose, t1, &mut tg);
        }
        let p = &mut self.state.particles;
        // A target set for this step overrides the particle's motion.
        for &(i, y) in &kin.once {
            tg.push((i, y, p.q[i as usize]));
        }
        let mut out: Vec<(u32, Vec3, Vec3, Quat)> = Vec::with_capacity(tg.len());
        let mut slot = vec![usize::MAX; p.len()];
        for (i, y, q) in tg {
            let iu = i as usize;
            if !p.pinned[iu] {
                continue; // unpinned since the motion was set: the solver moves it
            }
            let e = (i, p.x[iu], y, q);
            if slot[iu] == usize::MAX {
                slot[iu] = out.len();
                out.push(e);
            } else {
                out[slot[iu]] = e; // the later one wins
            }
        }
        let dt = self.params.dt;
        for &(i, x, y, _) in &out {
            p.pin_v[i as usize] = (y - x) / dt;
        }
        out
    }

    /// Put the moving pins exactly on their targets with the velocity of their displacement
    /// (`done`), or leave them as they were (the step failed), and clear `pin_v`.
    fn end_pins(&mut self, moving: &[(u32, Vec3, Vec3, Quat)], done: bool) {
        let dt = self.params.dt;
        if done {
            self.state.kin.once.clear();
        }
        let p = &mut self.state.particles;
        for &(i, x, y, q) in moving {
            let i = i as usize;
            p.pin_v[i] = Vec3::zeros();
            if done {
                p.v[i] = (y - x) / dt;
                p.omega[i] = if p.oriented[i] {
                    crate::math::angular_velocity(&p.q[i], &q, dt)
                } else {
                    Vec3::zeros()
                };
                p.x[i] = y;
                if p.oriented[i] {
                    p.q[i] = q;
                }
            }
        }
    }

    fn integrate(&mut self, trace: Option<&mut Vec<Real>>) -> Result<()> {
        match self.params.integrator {
            Integrator::PositionBased => {
                self.op
                    .step(&mut self.state, &self.params, &mut self.contact, self.time)
            }
            Integrator::Physical => self.phys.step(
                &mut self.state,
                &self.params,
                &mut self.contact,
                self.time,
                trace,
            )?,
        }
        crate::step::plastic_update(&mut self.state, self.params.dt, &mut self.ell);
        self.time += self.params.dt;
        self.steps += 1;
        Ok(())
    }

    /// One physical step that returns Φ before the first iteration and after each one (for
    /// checking that the local–global iteration never raises it). Counts as a step.
    pub fn physical_step_trace(&mut self) -> Result<Vec<Real>> {
        self.params.validate()?;
        let mut trace = Vec::new();
        let saved = self.params.integrator;
        self.params.integrator = Integrator::Physical;
        let r = self.with_pool(|w| w.step_once(Some(&mut trace)));
        self.params.integrator = saved;
        r.map(|_| trace)
    }

    /// Goal maps of every group from the current state (position-based; also used by the model
    /// and tools). Updates the groups' warm-start rotations.
    pub fn goal_maps(&mut self) -> Vec<GoalMap> {
        self.with_pool(|w| w.op.goal_maps(&mut w.state).to_vec())
    }

    /// Total spring-frame energy E (J) of the current state, frames at equilibrium.
    pub fn energy(&mut self) -> Real {
        self.with_pool(|w| w.phys.energy(&mut w.state))
    }

    /// Energy E (J) and its gradient ∂E/∂x_i = Σ_k k_k m_i (x_i − g_ik) (N), every particle.
    pub fn energy_gradient(&mut self) -> (Real, Vec<Vec3>) {
        self.with_pool(|w| w.phys.energy_gradient(&mut w.state))
    }

    /// Energy of every affine term (J) for the current state.
    pub fn affine_energies(&mut self) -> Vec<Real> {
        self.with_pool(|w| w.phys.affine_energies(&mut w.state))
    }

    /// Static equilibrium under gravity with the pinned particles fixed: minimise
    /// E(x) − Σ m g·x. Positions are updated in place, velocities set to zero.
    /// Errors: a body without pinned particles (no equilibrium), invalid options.
    pub fn solve_static(&mut self, opts: &StaticOptions) -> Result<StaticReport> {
        self.solve_static_probed(opts, &[]).map(|r| r.0)
    }

    /// As [`World::solve_static`], also returning the mean position of the `probe` particles
    /// before the first iteration and after each one (for convergence studies).
    pub fn solve_static_probed(
        &mut self,
        opts: &StaticOptions,
        probe: &[usize],
    ) -> Result<(StaticReport, Vec<Vec3>)> {
        self.solve_static_method(opts, probe, crate::physical::StaticMethod::Newton)
    }

    /// As [`World::solve_static_probed`] with a choice of iteration: Newton–Krylov on the
    /// energy's Hessian (the default; bodies with free oriented particles, and options other
    /// than the direct global step with Anderson, take the local–global iteration) or the
    /// local–global iteration itself.
    pub fn solve_static_method(
        &mut self,
        opts: &StaticOptions,
        probe: &[usize],
        method: crate::physical::StaticMethod,
    ) -> Result<(StaticReport, Vec<Vec3>)> {
        let grav = self.params.gravity;
        let opts = *opts;
        self.with_pool(move |w| {
            w.phys
                .solve_static(&mut w.state, grav, &opts, probe, method)
        })
    }

    /// Linear momentum Σ m v (pinned particles excluded).
    pub fn linear_momentum(&self) -> Vec3 {
        let p = &self.state.particles;
        (0..self.len())
            .filter(|&i| !p.pinned[i])
            .fold(Vec3::zeros(), |acc, i| acc + p.weight[i] * p.v[i])
    }

    /// Angular momentum Σ m x × v about the origin (point masses, pinned excluded).
    pub fn angular_momentum(&self) -> Vec3 {
        let p = &self.state.particles;
        (0..self.len())
            .filter(|&i| !p.pinned[i])
            .fold(Vec3::zeros(), |acc, i| {
                acc + p.weight[i] * p.x[i].cross(&p.v[i])
            })
    }
}
