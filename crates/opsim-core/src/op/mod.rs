//! The position-based integrator: Oriented Particles / shape matching with stiffness α.
//!
//! One step of length Δt ([OP11] §4, `docs/theory.md` §3):
//!
//! 1. predict: v += Δt g; x_p = x + Δt v; q_p = exp(ω Δt / 2) q;
//! 2. `iterations` rounds of shape matching: every group's goal map from its moment matrix, each
//!    particle moved toward its goals with stiffness α, orientations taken from the group
//!    rotation (an implicit group's centre particle; every member of an explicit group), then
//!    contact ([`crate::contact`]: particle pairs, planes, colliders);
//! 3. v = (x_p − x)/Δt, ω from q_p q⁻¹ (short arc), optional damping; plastic update of rest
//!    shapes ([SM05] §4.4).
//!
//! **Jacobi weights.** A particle i belonging to n_i groups is moved by
//! Δx_i = α Σ_k w_k (g_ik − x_i) with w_k = 1 / max_{j∈k} n_j. Where every member of a group has
//! the same count (the interior of a lattice) this is the plain average of [OP11]; at surfaces it
//! differs slightly, because the plain average 1/n_i does not conserve linear momentum there
//! (members of one group would take different fractions of its momentum-free correction). With a
//! common w_k per group, each group's correction Σ_j m_j (g_jk − x_j) = 0 is applied whole, so a
//! step without external forces conserves linear momentum exactly, and Σ_k w_k ≤ 1 keeps every
//! update a convex step toward the goals (unconditionally stable for α ≤ 1).
//!
//! **Fast path.** Rigid and linear groups without plasticity keep their goal map in factored
//! form (T, τ) relative to the body's origin, so a particle's goal sum is one 12-wide sum of its
//! groups' maps; on full lattices with 3×3×3 stencils those sums are separable box sums
//! ([`lattice`]).
//!
//! **Determinism.** Groups and particles are processed in parallel with rayon, but every sum runs
//! over a fixed order (a particle's memberships are stored sorted by group), so results are
//! bit-identical for any number of threads.
//!
//! * [SM05] Müller, Heidelberger, Teschner, Gross. Meshless deformations based on shape
//!   matching. SIGGRAPH 2005.
//! * [OP11] Müller, Chentanez. Solid simulation with oriented particles. ACM TOG 30(4), 2011.

pub mod lattice;
pub mod simd;

use crate::contact::ContactSolver;
use crate::math::{Mat3, Quat, Real, Vec3};
use crate::polar::best_rotation_warm;
use crate::settings::{Params, Solver};
use crate::shape_match::{goal_map, linear_blend, GoalMap, Mat3x6, Mode};
use crate::state::{add12, pack, unpack, Groups, Packed, Particles, State};
use crate::step::{self, Prediction, StepStart, PAR_MIN};
use lattice::{detect_lattice, LatticeBody};
use rayon::prelude::*;
pub use simd::Kernel;

/// `lat_group` / `lat_particle` entry of groups and particles outside lattice bodies.
const NO_LATTICE: u32 = u32::MAX;

/// Scratch and caches of the position-based integrator, rebuilt when the state's structure
/// changes.
#[derive(Clone, Debug, Default)]
pub struct OpSolver {
    /// Structure revision the caches were built for (`u64::MAX`: never).
    revision: Option<u64>,
    start: StepStart,
    ell: Vec<Mat3>,
    /// Per-particle moment terms of the fast path, packed (m y ȳᵀ + R (1/5) m D R̄ᵀ, m y), y
    /// relative to the body origin.
    pm: Vec<Packed>,
    /// Each body's origin for this step (its first particle at the start of the step).
    body_origin: Vec<Vec3>,
    /// Bodies that take the box-sum path.
    lattices: Vec<LatticeBody>,
    /// Lattice body (index into `lattices`) whose box sums give group k's moment sums, or
    /// `NO_LATTICE`.
    lat_group: Vec<u32>,
    /// Lattice body whose box sums give particle i's goal sums, or `NO_LATTICE`.
    lat_particle: Vec<u32>,
    /// Per-group moment sums (Σ P_j, Σ s_j) of the fast path outside lattice bodies.
    gsum: Vec<Packed>,
    /// Goal maps of the general groups (and of every group after [`OpSolver::goal_maps`]).
    maps: Vec<GoalMap>,
    /// Fast-path maps of the last round: what a group's goals contribute to one member,
    /// Δ = T ȳ + τ, packed as (T, τ) with T = w_k R (or the linear blend) and
    /// τ = w_k (c − T c̄), c̄ relative to the body's rest origin.
    fast_maps: Vec<Packed>,
    /// Wall time per phase of the Jacobi rounds, when profiling is on ([`OpSolver::set_profiling`]).
    profile: Option<Box<PhaseTimes>>,
    /// Implementation of the per-group phase.
    kernel: Kernel,
    /// Each group's total mass (compact copy of `rest[k].mass`).
    group_mass: Vec<f64>,
    /// Never take the box-sum path (for comparisons).
    no_box_sums: bool,
    /// Every particle is on a lattice body (no per-particle moment terms to store).
    all_lattice: bool,
}

/// Phases of a position-based step, for profiling ([`OpSolver::phase_times`]).
pub const PHASES: [&str; 8] = [
    "predict+finish",
    "particle moments",
    "group sums",
    "group maps",
    "goal sums",
    "particle update",
    "collisions",
    "general maps",
];

/// Accumulated wall time (s) of each of [`PHASES`], and the CPU time of the thread that runs
/// the step (meaningful on one thread; from /proc where it exists, on a noisy machine a better
/// measure than the wall time).
#[derive(Clone, Debug, Default)]
pub struct PhaseTimes {
    /// Wall seconds per phase, in the order of [`PHASES`].
    pub seconds: [f64; PHASES.len()],
    /// CPU seconds of the stepping thread per phase (zeros where /proc is missing).
    pub cpu_seconds: [f64; PHASES.len()],
    last: Option<(std::time::Instant, f64)>,
}

/// CPU time (s) of the calling thread, from /proc/thread-self/schedstat (0 where missing).
fn thread_cpu() -> f64 {
    std::fs::read_to_string("/proc/thread-self/schedstat")
        .ok()
        .and_then(|s| s.split_whitespace().next()?.parse::<f64>().ok())
        .map_or(0.0, |ns| ns * 1e-9)
}

impl PhaseTimes {
    /// Start timing.
    fn start(&mut self) {
        self.last = Some((std::time::Instant::now(), thread_cpu()));
    }

    /// Charge the time since the last mark to phase `p`.
    #[inline]
    fn mark(&mut self, p: usize) {
        let now = (std::time::Instant::now(), thread_cpu());
        if let Some((t, c)) = self.last {
            self.seconds[p] += (now.0 - t).as_secs_f64();
            self.cpu_seconds[p] += now.1 - c;
        }
        self.last = Some(now);
    }
}

impl OpSolver {
    /// Resize the scratch and detect lattice bodies if the structure changed.
    pub fn prepare(&mut self, st: &State) {
        if self.revision == Some(st.revision) {
            return;
        }
        let (np, ng) = (st.len(), st.groups.len());
        self.ell.resize(np, Mat3::zeros());
        self.pm.resize(np, [0.0; 12]);
        self.gsum.resize(ng, [0.0; 12]);
        self.fast_maps.resize(ng, [0.0; 12]);
        self.maps.resize(
            ng,
            GoalMap {
                center: Vec3::zeros(),
                rotation: Quat::identity(),
                lin: Mat3::identity(),
                quad: Mat3x6::zeros(),
                shift: Vec3::zeros(),
            },
        );
        self.body_origin.resize(st.bodies.len(), Vec3::zeros());
        self.group_mass = st.groups.rest.iter().map(|r| r.mass).collect();
        self.lattices.clear();
        self.lat_group = vec![NO_LATTICE; ng];
        self.lat_particle = vec![NO_LATTICE; np];
        let g = &st.groups;
        for b in &st.bodies {
            let fast = b.implicit && b.groups().all(|k| g.fast[k]);
            if !fast || b.group_count != b.count || self.no_box_sums {
                continue;
            }
            let local: Vec<Vec<u32>> = b
                .groups()
                .map(|k| {
                    g.members[g.range(k)]
                        .iter()
                        .map(|&i| i - b.start as u32)
                        .collect()
                })
                .collect();
            let lists: Vec<&[u32]> = local.iter().map(|v| v.as_slice()).collect();
            let grid = detect_lattice(&st.particles.x_rest[b.particles()], &lists);
            // The scalar kernel is the previous engine: full lattices in lattice order only.
            let grid = grid.filter(|g| self.kernel != Kernel::Scalar || g.sites.is_none());
            if let Some(grid) = grid {
                let id = self.lattices.len() as u32;
                self.lat_group[b.groups()].fill(id);
                self.lat_particle[b.particles()].fill(id);
                self.lattices
                    .push(LatticeBody::new(b.start, b.group_start, grid));
            }
        }
        self.all_lattice = self.lat_particle.iter().all(|&l| l != NO_LATTICE);
        self.revision = Some(st.revision);
    }

    /// Select the implementation of the per-group phase (default: [`Kernel::from_env`]).
    pub fn set_kernel(&mut self, kernel: Kernel) {
        self.kernel = kernel;
        self.revision = None;
    }

    /// Allow the box-sum path (the default) or not (every body takes the membership loop; for
    /// comparisons).
    pub fn set_box_sums(&mut self, on: bool) {
        self.no_box_sums = !on;
        self.revision = None;
    }

    /// The implementation of the per-group phase.
    pub fn kernel(&self) -> Kernel {
        self.kernel
    }

    /// Turn the per-phase timers on (reset) or off.
    pub fn set_profiling(&mut self, on: bool) {
        self.profile = on.then(Box::default);
    }

    /// Accumulated seconds per phase ([`PHASES`]) since profiling was turned on.
    pub fn phase_times(&self) -> Option<&PhaseTimes> {
        self.profile.as_deref()
    }

    #[inline]
    fn mark(&mut self, phase: usize) {
        if let Some(p) = self.profile.as_deref_mut() {
            p.mark(phase);
        }
    }

    /// Number of bodies on the box-sum path.
    pub fn lattice_body_count(&self) -> usize {
        self.lattices.len()
    }

    /// One position-based step starting at world time `t`.
    pub fn step(&mut self, st: &mut State, params: &Params, contact: &mut ContactSolver, t: Real) {
        self.prepare(st);
        let dt = params.dt;
        if let Some(p) = self.profile.as_deref_mut() {
            p.start();
        }
        contact.begin_step(st, params, t);
        step::predict(
            &mut st.particles,
            &mut self.start,
            dt,
            params.gravity,
            Prediction::Explicit,
        );
        for (b, o) in st.bodies.iter().zip(self.body_origin.iter_mut()) {
            *o = self.start.x[b.start];
        }
        for _ in 0..params.iterations {
            match params.solver {
                Solver::Jacobi => self.jacobi_round(st),
                Solver::GaussSeidel => self.gauss_seidel_round(st),
            }
            self.mark(0);
            contact.project(st, &self.start, params);
            self.mark(6);
        }
        step::finish(&mut st.particles, &self.start, dt, params.damping);
        contact.end_step(st, params);
        self.mark(0);
    }

    /// Goal maps of every group from the current state (warm-start rotations updated).
    pub fn goal_maps(&mut self, st: &mut State) -> &[GoalMap] {
        self.prepare(st);
        self.compute_goal_maps(st);
        &self.maps
    }

    fn compute_goal_maps(&mut self, st: &mut State) {
        step::ellipsoid_terms(&st.particles, &mut self.ell);
        let g = &mut st.groups;
        let p = &st.particles;
        let ell = &self.ell;
        let (offsets, members, q, use_ell, rest, mode, beta) = (
            &g.offsets, &g.members, &g.q, &g.use_ell, &g.rest, &g.mode, &g.beta,
        );
        self.maps
            .par_iter_mut()
            .zip(g.rot.par_iter_mut())
            .enumerate()
            .with_min_len(PAR_MIN / 8)
            .for_each(|(k, (map, rot))| {
                let r = offsets[k]..offsets[k + 1];
                *map = goal_map(
                    mode[k],
                    beta[k],
                    &rest[k],
                    &members[r.clone()],
                    &p.x,
                    &p.weight,
                    &q[r.clone()],
                    Some(ell),
                    &use_ell[r],
                    rot,
                );
            });
    }

    fn jacobi_round(&mut self, st: &mut State) {
        self.mark(0);
        let all_fast = st.groups.fast.iter().all(|&f| f);
        if all_fast {
            self.update_particle_moments(&st.particles);
        } else {
            // General groups need the per-particle ellipsoid terms and full goal maps.
            self.compute_goal_maps(st);
            self.mark(7);
            if st.groups.fast.iter().any(|&f| f) {
                self.update_particle_moments(&st.particles);
            }
        }
        self.mark(1);
        self.fast_group_sums(st);
        self.mark(2);
        self.fast_group_maps(&mut st.groups);
        self.mark(3);
        self.lattice_goal_sums();
        self.mark(4);
        let g = &st.groups;
        let p = &mut st.particles;
        let u = Update {
            g,
            lat: &self.lat_particle,
            lattices: &self.lattices,
            maps: &self.maps,
            fast_maps: &self.fast_maps,
            pin: &p.pinned,
            alpha: &p.alpha,
            ori: &p.oriented,
            q_rest: &p.q_rest,
            y_rest: &p.y_rest,
        };
        let kernel = self.kernel;
        p.x.par_chunks_mut(PAR_MIN)
            .zip(p.q.par_chunks_mut(PAR_MIN))
            .enumerate()
            .for_each(|(c, (x, q))| {
                kernel.run(UpdateChunk {
                    u: &u,
                    first: c * PAR_MIN,
                    x,
                    q,
                })
            });
        self.mark(5);
    }

    /// Moment sums Σ_{j∈k} P_j, Σ_{j∈k} s_j of every fast group: box sums on lattice bodies, a
    /// loop over the members elsewhere.
    fn fast_group_sums(&mut self, st: &State) {
        let g = &st.groups;
        let pm = &self.pm;
        let lat = &self.lat_group;
        let sum = |k: usize| {
            let mut sum = [0.0; 12];
            for &i in &g.members[g.range(k)] {
                add12(&mut sum, &pm[i as usize]);
            }
            sum
        };
        self.gsum
            .par_iter_mut()
            .enumerate()
            .with_min_len(PAR_MIN / 8)
            .for_each(|(k, out)| {
                if g.fast[k] && lat[k] == NO_LATTICE {
                    *out = sum(k);
                }
            });
        let p = &st.particles;
        let kernel = self.kernel;
        for lb in &mut self.lattices {
            let (start, origin) = (lb.start, self.body_origin[p.body[lb.start] as usize]);
            lb.partial_box_sum(kernel, &Moments { p, start, origin });
        }
    }

    /// Σ_{k∋i} T_k and Σ_{k∋i} τ_k of every particle of a lattice body (box sums of the groups'
    /// fast maps).
    fn lattice_goal_sums(&mut self) {
        let fm = &self.fast_maps;
        let kernel = self.kernel;
        for lb in &mut self.lattices {
            let gs = lb.group_start;
            lb.partial_box_sum(kernel, &Maps { fm, start: gs });
        }
    }

    /// Per-particle moment terms of the fast path (relative to each body's origin).
    /// Lattice bodies compute theirs on the fly in their box sums.
    fn update_particle_moments(&mut self, p: &Particles) {
        if self.all_lattice {
            return;
        }
        let origin = &self.body_origin;
        let lat = &self.lat_particle;
        self.pm
            .par_iter_mut()
            .zip(self.ell.par_iter_mut())
            .enumerate()
            .with_min_len(PAR_MIN)
            .for_each(|(i, (pm, ell))| {
                if lat[i] != NO_LATTICE {
                    return;
                }
                let (m, e) = particle_moment(p, i, &origin[p.body[i] as usize]);
                *pm = m;
                if let Some(e) = e {
                    *ell = e;
                }
            });
    }

    /// Rotation and factored goal map of every fast group.
    fn fast_group_maps(&mut self, g: &mut Groups) {
        if self.kernel == Kernel::Scalar {
            return self.fast_group_maps_scalar(g);
        }
        let data = simd::GroupData {
            gsum: &self.gsum,
            lat_group: &self.lat_group,
            lattices: &self.lattices,
            origin: &self.body_origin,
            rest: &g.rest,
            mass: &self.group_mass,
            mode: &g.mode,
            beta: &g.beta,
            weight: &g.weight,
            fast: &g.fast,
            crel: &g.rest_center_rel,
            body: &g.body,
        };
        let kernel = self.kernel;
        self.fast_maps
            .par_chunks_mut(simd::CHUNK)
            .zip(g.rot.par_chunks_mut(simd::CHUNK))
            .enumerate()
            .for_each(|(c, (fm, rot))| {
                kernel.run(simd::Chunk {
                    data: &data,
                    k0: c * simd::CHUNK,
                    fm,
                    rot,
                })
            });
    }

    /// [`OpSolver::fast_group_maps`] one group at a time (the scalar path).
    fn fast_group_maps_scalar(&mut self, g: &mut Groups) {
        let (gsum, lat, lattices, origin) = (
            &self.gsum,
            &self.lat_group,
            &self.lattices,
            &self.body_origin,
        );
        let (rest, mode, beta, weight, fast, crel, body) = (
            &g.rest,
            &g.mode,
            &g.beta,
            &g.weight,
            &g.fast,
            &g.rest_center_rel,
            &g.body,
        );
        self.fast_maps
            .par_iter_mut()
            .zip(g.rot.par_iter_mut())
            .enumerate()
            .with_min_len(PAR_MIN / 8)
            .for_each(|(k, (fm, rot))| {
                if !fast[k] {
                    return;
                }
                let (sp, ss) = if lat[k] != NO_LATTICE {
                    let lb = &lattices[lat[k] as usize];
                    unpack(&lb.box_at(k - lb.group_start))
                } else {
                    unpack(&gsum[k])
                };
                let cr = crel[k];
                let apq = sp - ss * cr.transpose();
                let c = origin[body[k] as usize] + ss / rest[k].mass;
                best_rotation_warm(&apq, rot);
                let r = crate::math::rot(rot);
                let lin = match mode[k] {
                    Mode::Linear => linear_blend(&apq, &rest[k].aqq_inv, &r, beta[k]),
                    _ => r,
                };
                let t = weight[k] * lin;
                *fm = pack(&t, &(weight[k] * c - t * cr));
            });
    }

    fn gauss_seidel_round(&mut self, st: &mut State) {
        step::ellipsoid_terms(&st.particles, &mut self.ell);
        for k in 0..st.groups.len() {
            let r = st.groups.range(k);
            let g = &mut st.groups;
            let p = &mut st.particles;
            let map = goal_map(
                g.mode[k],
                g.beta[k],
                &g.rest[k],
                &g.members[r.clone()],
                &p.x,
                &p.weight,
                &g.q[r.clone()],
                Some(&self.ell),
                &g.use_ell[r.clone()],
                &mut g.rot[k],
            );
            self.maps[k] = map;
            let quadratic = g.mode[k] == Mode::Quadratic;
            for m in r {
                let i = g.members[m] as usize;
                if p.pinned[i] {
                    continue;
                }
                let goal = map.goal(&g.q[m], quadratic);
                let d = p.alpha[i] * g.weight[k] * (goal - p.x[i]);
                p.x[i] += d;
            }
        }
        // Orientations from the final rotations of the sweep.
        let g = &st.groups;
        let p = &mut st.particles;
        for i in 0..p.x.len() {
            if p.oriented[i] && !p.pinned[i] {
                if let Some(qn) = orientation_from_groups(g, i, &p.q_rest[i], &p.q[i]) {
                    p.q[i] = qn;
                }
            }
        }
    }
}

/// A lattice body's per-particle moment terms, for its box sums.
struct Moments<'a> {
    p: &'a Particles,
    start: usize,
    origin: Vec3,
}

impl lattice::SiteValue for Moments<'_> {
    #[inline(always)]
    fn value(&self, l: usize) -> Packed {
        particle_moment(self.p, self.start + l, &self.origin).0
    }
}

/// A lattice body's group maps, for its box sums.
struct Maps<'a> {
    fm: &'a [Packed],
    start: usize,
}

impl lattice::SiteValue for Maps<'_> {
    #[inline(always)]
    fn value(&self, l: usize) -> Packed {
        self.fm[self.start + l]
    }
}

/// One chunk of the particle update, as a [`pulp::WithSimd`] (everything inlined into the
/// backend's target features).
struct UpdateChunk<'a, 'b> {
    u: &'b Update<'a>,
    first: usize,
    x: &'b mut [Vec3],
    q: &'b mut [Quat],
}

impl pulp::WithSimd for UpdateChunk<'_, '_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, _: S) {
        for (j, (x, qi)) in self.x.iter_mut().zip(self.q.iter_mut()).enumerate() {
            self.u.particle(self.first + j, x, qi);
        }
    }
}

/// What a particle's update reads.
struct Update<'a> {
    g: &'a Groups,
    lat: &'a [u32],
    lattices: &'a [LatticeBody],
    maps: &'a [GoalMap],
    fast_maps: &'a [Packed],
    pin: &'a [bool],
    alpha: &'a [Real],
    ori: &'a [bool],
    q_rest: &'a [Quat],
    y_rest: &'a [Vec3],
}

impl Update<'_> {
    /// Move particle i toward its goals; its orientation from its groups.
    #[inline(always)]
    fn particle(&self, i: usize, x: &mut Vec3, qi: &mut Quat) {
        let g = self.g;
        if self.pin[i] {
            return;
        }
        let target = if self.lat[i] != NO_LATTICE {
            // Σ_k T_k and Σ_k τ_k from the lattice box sums (all groups fast).
            let lb = &self.lattices[self.lat[i] as usize];
            let (t, tau) = unpack(&lb.box_at(i - lb.start));
            t * self.y_rest[i] + tau
        } else {
            let r = g.of_particle(i);
            let mut sum = [0.0; 12];
            let mut acc = Vec3::zeros();
            for (&k, &m) in g.p_groups[r.clone()].iter().zip(&g.p_members[r]) {
                let k = k as usize;
                if g.fast[k] {
                    add12(&mut sum, &self.fast_maps[k]);
                } else {
                    let goal = self.maps[k].goal(&g.q[m as usize], g.mode[k] == Mode::Quadratic);
                    acc += g.weight[k] * goal;
                }
            }
            // Σ_k w_k (g_ik − x_i), with the fast groups' goals summed in factored form.
            let (t, tau) = unpack(&sum);
            t * self.y_rest[i] + tau + acc
        };
        *x += self.alpha[i] * (target - g.p_wsum[i] * *x);
        if self.ori[i] {
            if let Some(qn) = orientation_from_groups(g, i, &self.q_rest[i], qi) {
                *qi = qn;
            }
        }
    }
}

/// Moment terms of particle i relative to its body's origin, packed (m y ȳᵀ + ellipsoid term,
/// m y), and the ellipsoid term R (1/5) m D R̄ᵀ of an oriented particle.
#[inline(always)]
fn particle_moment(p: &Particles, i: usize, origin: &Vec3) -> (Packed, Option<Mat3>) {
    let y = p.x[i] - origin;
    let s = p.weight[i] * y;
    let mut m = s * p.y_rest[i].transpose();
    let mut ell = None;
    if p.oriented[i] {
        let e = p.ellipsoid_term(i);
        if p.ell_on[i] {
            m += e;
        }
        ell = Some(e);
    }
    (pack(&m, &s), ell)
}

/// Orientation of particle i from the rotations of its source groups: R_k q̄_i, averaged
/// (sign-aligned to the current orientation) when it takes the rotation of several groups.
#[inline(always)]
fn orientation_from_groups(g: &Groups, i: usize, q_rest: &Quat, q_now: &Quat) -> Option<Quat> {
    let src = &g.o_groups[g.o_offsets[i]..g.o_offsets[i + 1]];
    match src.len() {
        0 => None,
        1 => Some(g.rot[src[0] as usize] * q_rest),
        _ => {
            let mut sum = nalgebra::Quaternion::new(0.0, 0.0, 0.0, 0.0);
            for &k in src {
                let c = (g.rot[k as usize] * q_rest).into_inner();
                let sign = if c.dot(q_now.as_ref()) < 0.0 {
                    -1.0
                } else {
                    1.0
                };
                sum += c * sign;
            }
            if sum.norm() == 0.0 {
                None
            } else {
                Some(Quat::from_quaternion(sum))
            }
        }
    }
}
