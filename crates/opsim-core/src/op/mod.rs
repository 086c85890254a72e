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
//! **Membership loops.** Off the box-sum path a group's moment sums Σ_{j∈k} (P_j, s_j) and a
//! particle's goal sums Σ_{k∋i} (T_k, τ_k) are 12-wide gathers, one dependent add per
//! membership. [`ROWS`] groups (particles) are summed together, member by member, so that that
//! many independent chains of adds are in flight instead of one; each row still adds its terms
//! in its own stored order, so the sums are bit-identical to one row at a time (the previous
//! path, [`OpSolver::set_rows`]`(1)`, and the scalar kernel). The lane kernels sum a batch's
//! groups right where the per-group phase needs them ([`simd`]), so a Jacobi round off the
//! box-sum path is three passes (particle moments, groups, particles) instead of four, without
//! the per-group sums' round trip through memory.
//!
//! **Fused rounds.** Where every body takes the box-sum path in lattice order, a round is two
//! passes slab by slab instead of four (per-group phase with the goal sums, particle update with
//! the next round's moment sums; [`fused`]), the same bits.
//!
//! **Fused membership rounds.** Elsewhere, with all groups fast and nothing between the rounds,
//! the moment terms follow each particle's update in the same pass, the prediction and the
//! step's end ride on the first and last passes: two passes per round ([`loops`]), the same bits.
//!
//! **Determinism.** Groups and particles are processed in parallel with rayon, but every sum runs
//! over a fixed order (a particle's memberships are stored sorted by group), so results are
//! bit-identical for any number of threads.
//!
//! * [SM05] Müller, Heidelberger, Teschner, Gross. Meshless deformations based on shape
//!   matching. SIGGRAPH 2005.
//! * [OP11] Müller, Chentanez. Solid simulation with oriented particles. ACM TOG 30(4), 2011.

mod fused;
pub mod lattice;
mod loops;
pub mod simd;

use crate::contact::ContactSolver;
use crate::math::{Mat3, Quat, Real, Vec3};
use crate::polar::best_rotation_warm;
use crate::settings::{Params, Solver};
use crate::shape_match::{goal_map, linear_blend, GoalMap, Mat3x6, Mode};
use crate::state::{add12, pack, unpack, Groups, Packed, Particles, State};
use crate::step::{self, work_item_len, Prediction, StepStart, PAR_MIN};
use lattice::{detect_lattice, detect_lattice_sites, LatticeBody};
use rayon::prelude::*;
pub use simd::Kernel;

/// `lat_group` / `lat_particle` entry of groups and particles outside lattice bodies.
const NO_LATTICE: u32 = u32::MAX;

/// Rows (groups or particles) of the membership loops summed together (see the module docs).
pub const ROWS: usize = 4;

/// Particle work items are multiples of this (of [`ROWS`] and of every backend's lanes).
const PAR_ALIGN: usize = 64;

/// Σ_j vals[rows[r][j]] of every row r, each in its list's order, the rows' adds interleaved.
///
/// Without bounds checks: the ones the compiler kept were 8 of the loop's 37 instructions per
/// 4 memberships, and dropping them made the 1,000-particle blue-noise step ~5 % faster.
///
/// # Safety
/// Every index in `rows` is below `vals.len()`. The callers pass groups' member lists with the
/// per-particle terms, or particles' group lists with the per-group maps; [`OpSolver::prepare`]
/// checks both kinds of list against the particle and group counts it sizes those arrays to.
#[inline(always)]
unsafe fn gather_sums<const R: usize>(rows: &[&[u32]; R], vals: &[Packed]) -> [Packed; R] {
    debug_assert!(rows
        .iter()
        .flat_map(|r| r.iter())
        .all(|&i| (i as usize) < vals.len()));
    let mut acc = [[0.0; 12]; R];
    let mut common = usize::MAX;
    for row in rows {
        common = common.min(row.len());
    }
    for j in 0..common {
        for r in 0..R {
            // SAFETY: j < common ≤ rows[r].len(); the index is below vals.len() (the contract).
            let i = unsafe { *rows[r].get_unchecked(j) } as usize;
            add12(&mut acc[r], unsafe { vals.get_unchecked(i) });
        }
    }
    for r in 0..R {
        for &i in &rows[r][common..] {
            add12(&mut acc[r], &vals[i as usize]);
        }
    }
    acc
}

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
    /// The groups' rest constants in lanes, for the lane kernels.
    group_lanes: simd::GroupLanes,
    /// Never take the box-sum path (for comparisons).
    no_box_sums: bool,
    /// Every particle is on a lattice body (no per-particle moment terms to store).
    all_lattice: bool,
    /// Sum one row at a time in the membership loops (the previous path, for comparisons).
    single_rows: bool,
    /// Never take the fused rounds ([`OpSolver::set_fusion`]).
    no_fusion: bool,
    /// The structure takes the fused rounds ([`fused`]) on the Jacobi solver.
    fused: bool,
    /// The structure takes the fused membership-loop rounds ([`loops`]) on the Jacobi solver
    /// when contact is idle.
    loop_fused: bool,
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
    /// Read the thread's CPU time at every mark (off with `OPSIM_PHASE_CPU=0`: each read opens
    /// /proc, a few µs, which distorts the phases of a 1000-particle step).
    cpu: bool,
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
        self.cpu = std::env::var("OPSIM_PHASE_CPU").map_or(true, |v| v != "0");
        self.last = Some((std::time::Instant::now(), self.thread_cpu()));
    }

    fn thread_cpu(&self) -> f64 {
        if self.cpu {
            thread_cpu()
        } else {
            0.0
        }
    }

    /// Charge the time since the last mark to phase `p`.
    #[inline]
    fn mark(&mut self, p: usize) {
        let now = (std::time::Instant::now(), self.thread_cpu());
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
        // The contract of `gather_sums`, which indexes these arrays without bounds checks.
        let g = &st.groups;
        assert!(
            g.members.iter().all(|&i| (i as usize) < np),
            "group member out of range"
        );
        assert!(
            g.p_groups.iter().all(|&k| (k as usize) < ng),
            "particle group out of range"
        );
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
        self.group_lanes = simd::GroupLanes::build(&st.groups);
        self.lattices.clear();
        self.lat_group = vec![NO_LATTICE; ng];
        self.lat_particle = vec![NO_LATTICE; np];
        for (bi, b) in st.bodies.iter().enumerate() {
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
            // The sampling's sites where the positions do not show the lattice (not for the
            // scalar kernel: the previous engine read the positions only).
            let grid = detect_lattice(&st.particles.x_rest[b.particles()], &lists).or_else(|| {
                let sites = st.lattice_sites.get(&bi)?;
                (self.kernel != Kernel::Scalar).then(|| detect_lattice_sites(sites, &lists))?
            });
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
        self.fused = self.kernel != Kernel::Scalar && self.fusable(st);
        self.loop_fused = self.loop_fusable(st);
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

    /// Allow the fused rounds of the box-sum path ([`fused`]) and of the membership loop
    /// ([`loops`]; the default, unless `OPSIM_FUSED=0`) or not (four and three passes per
    /// round; the same bits, for comparisons).
    pub fn set_fusion(&mut self, on: bool) {
        self.no_fusion = !on;
        self.revision = None;
    }

    /// Whether the state prepared last takes the fused rounds on the Jacobi solver.
    pub fn fused(&self) -> bool {
        self.fused
    }

    /// Whether the state prepared last takes the fused membership-loop rounds ([`loops`]) on
    /// the Jacobi solver in steps where contact is idle.
    pub fn loop_fused(&self) -> bool {
        self.loop_fused
    }

    /// Rows of the membership loops summed together: [`ROWS`] (the default) or 1 (the previous
    /// path, which the scalar kernel always takes); results are bit-identical either way.
    pub fn set_rows(&mut self, rows: usize) -> crate::error::Result<()> {
        if rows != 1 && rows != ROWS {
            return Err(crate::error::Error::new(format!(
                "rows: must be 1 or {ROWS}, got {rows}"
            )));
        }
        self.single_rows = rows == 1;
        Ok(())
    }

    /// Rows of the membership loops summed together on this kernel.
    pub fn rows(&self) -> usize {
        if self.single_rows || self.kernel == Kernel::Scalar {
            1
        } else {
            ROWS
        }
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

    /// Work-item length of a particle loop over `n` particles: [`work_item_len`], or `min`
    /// on the scalar kernel (the previous engine, as it ran).
    fn work_items(&self, n: usize, min: usize, align: usize) -> usize {
        if self.kernel == Kernel::Scalar {
            min
        } else {
            work_item_len(n, min, align)
        }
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
        let fused = self.fused && params.solver == Solver::Jacobi;
        let loops = self.loop_fused && params.solver == Solver::Jacobi;
        // With nothing between the rounds, the fused path predicts and finishes slab by slab.
        let idle = (fused || loops) && contact.is_idle(st, params);
        if loops && idle {
            // The membership loop's rounds back to back, two passes each ([`loops`]).
            self.loop_rounds(st, params);
            contact.end_step(st, params);
            self.mark(0);
            return;
        }
        if !idle {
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
        }
        if fused {
            self.fused_rounds(st, params, contact, idle);
            if !idle {
                step::finish(&mut st.particles, &self.start, dt, params.damping);
            }
            contact.end_step(st, params);
            self.mark(0);
            return;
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
            all_fast,
            interleave: self.rows() > 1,
            fused: false,
        };
        let kernel = self.kernel;
        let len = self.work_items(p.x.len(), PAR_MIN, PAR_ALIGN);
        p.x.par_chunks_mut(len)
            .zip(p.q.par_chunks_mut(len))
            .enumerate()
            .for_each(|(c, (x, q))| {
                kernel.run(UpdateChunk {
                    u: &u,
                    first: c * len,
                    x,
                    q,
                })
            });
        self.mark(5);
    }

    /// Moment sums Σ_{j∈k} P_j, Σ_{j∈k} s_j of every fast group: box sums on lattice bodies, a
    /// loop over the members elsewhere.
    fn fast_group_sums(&mut self, st: &State) {
        let sums = GroupSums {
            g: &st.groups,
            pm: &self.pm,
            lat: &self.lat_group,
            interleave: self.rows() > 1,
        };
        let kernel = self.kernel;
        // The lane kernels sum the member loops batch by batch in the per-group phase (no pass
        // of their own, no `gsum` round trip); the scalar kernel, the previous engine, here.
        if !self.all_lattice && kernel == Kernel::Scalar {
            self.gsum
                .par_chunks_mut(PAR_MIN / 8)
                .enumerate()
                .for_each(|(c, out)| {
                    kernel.run(SumChunk {
                        s: &sums,
                        first: c * (PAR_MIN / 8),
                        out,
                    })
                });
        }
        let p = &st.particles;
        let kernel = self.kernel;
        let values: Vec<Moments> = self
            .lattices
            .iter()
            .map(|lb| Moments {
                p,
                start: lb.start,
                origin: self.body_origin[p.body[lb.start] as usize],
            })
            .collect();
        LatticeBody::partial_box_sums(&mut self.lattices, kernel, &values);
    }

    /// Σ_{k∋i} T_k and Σ_{k∋i} τ_k of every particle of a lattice body (box sums of the groups'
    /// fast maps).
    fn lattice_goal_sums(&mut self) {
        let fm = &self.fast_maps;
        let kernel = self.kernel;
        let values: Vec<Maps> = self
            .lattices
            .iter()
            .map(|lb| Maps {
                fm,
                start: lb.group_start,
            })
            .collect();
        LatticeBody::partial_box_sums(&mut self.lattices, kernel, &values);
    }

    /// Per-particle moment terms of the fast path (relative to each body's origin).
    /// Lattice bodies compute theirs on the fly in their box sums.
    fn update_particle_moments(&mut self, p: &Particles) {
        if self.all_lattice {
            return;
        }
        let m = MomentChunk {
            p,
            origin: &self.body_origin,
            lat: &self.lat_particle,
            first: 0,
            out: &mut [],
        };
        let kernel = self.kernel;
        let len = self.work_items(self.pm.len(), PAR_MIN, PAR_ALIGN);
        // (The general groups' ellipsoid terms come from `compute_goal_maps`, which runs first
        // and recomputes them every round.)
        self.pm
            .par_chunks_mut(len)
            .enumerate()
            .for_each(|(c, out)| {
                kernel.run(MomentChunk {
                    first: c * len,
                    out,
                    ..m
                })
            });
    }

    /// Rotation and factored goal map of every fast group.
    fn fast_group_maps(&mut self, g: &mut Groups) {
        if self.kernel == Kernel::Scalar {
            return self.fast_group_maps_scalar(g);
        }
        let data = simd::GroupData {
            lanes: &self.group_lanes,
            offsets: &g.offsets,
            members: &g.members,
            pm: &self.pm,
            rows: self.rows() > 1,
            lat_group: &self.lat_group,
            lattices: &self.lattices,
            origin: &self.body_origin,
            rest: &g.rest,
            mode: &g.mode,
            beta: &g.beta,
            weight: &g.weight,
            fast: &g.fast,
            crel: &g.rest_center_rel,
            body: &g.body,
        };
        let kernel = self.kernel;
        // Work items of whole chunks: batches start at the same groups for any item length.
        let len = work_item_len(g.len(), simd::CHUNK, simd::CHUNK);
        self.fast_maps
            .par_chunks_mut(len)
            .zip(g.rot.par_chunks_mut(len))
            .enumerate()
            .for_each(|(c, (fm, rot))| {
                kernel.run(simd::Chunk {
                    data: &data,
                    k0: c * len,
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

/// Moment sums of the fast groups off the box-sum path (a loop over the members).
struct GroupSums<'a> {
    g: &'a Groups,
    pm: &'a [Packed],
    lat: &'a [u32],
    /// [`ROWS`] groups at a time.
    interleave: bool,
}

/// One chunk of [`GroupSums`] on the kernel's backend.
struct SumChunk<'a, 'b> {
    s: &'b GroupSums<'a>,
    first: usize,
    out: &'b mut [Packed],
}

impl pulp::WithSimd for SumChunk<'_, '_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(mut self, _: S) {
        let (g, pm, lat) = (self.s.g, self.s.pm, self.s.lat);
        let n = self.out.len();
        let mut j = 0;
        if self.s.interleave {
            while j + ROWS <= n {
                let mut rows: [&[u32]; ROWS] = [&[]; ROWS];
                let mut all = true;
                for (r, row) in rows.iter_mut().enumerate() {
                    let k = self.first + j + r;
                    all &= g.fast[k] && lat[k] == NO_LATTICE;
                    *row = &g.members[g.range(k)];
                }
                if all {
                    // SAFETY: member lists against the per-particle terms (see `prepare`).
                    let sums = unsafe { gather_sums(&rows, pm) };
                    self.out[j..j + ROWS].copy_from_slice(&sums);
                } else {
                    for r in j..j + ROWS {
                        self.one(r);
                    }
                }
                j += ROWS;
            }
        }
        for j in j..n {
            self.one(j);
        }
    }
}

impl SumChunk<'_, '_> {
    /// The sums of the chunk's j-th group alone (if it is fast and off the box-sum path).
    #[inline(always)]
    fn one(&mut self, j: usize) {
        let (g, pm) = (self.s.g, self.s.pm);
        let k = self.first + j;
        if g.fast[k] && self.s.lat[k] == NO_LATTICE {
            let mut sum = [0.0; 12];
            for &i in &g.members[g.range(k)] {
                add12(&mut sum, &pm[i as usize]);
            }
            self.out[j] = sum;
        }
    }
}

/// One chunk of per-particle moment terms (particles off the box-sum path) on the kernel's
/// backend.
struct MomentChunk<'a, 'b> {
    p: &'a Particles,
    origin: &'a [Vec3],
    lat: &'a [u32],
    first: usize,
    out: &'b mut [Packed],
}

impl pulp::WithSimd for MomentChunk<'_, '_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, _: S) {
        let p = self.p;
        for (j, pm) in self.out.iter_mut().enumerate() {
            let i = self.first + j;
            if self.lat[i] == NO_LATTICE {
                *pm = particle_moment(p, i, &self.origin[p.body[i] as usize]);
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
        particle_moment(self.p, self.start + l, &self.origin)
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

    #[inline(always)]
    fn fill(&self, first: usize, out: &mut [Packed]) {
        let s = self.start + first;
        out.copy_from_slice(&self.fm[s..s + out.len()]);
    }

    #[inline(always)]
    fn stored(&self, first: usize, len: usize) -> Option<&[Packed]> {
        let s = self.start + first;
        Some(&self.fm[s..s + len])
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
        let u = self.u;
        let (g, n) = (u.g, self.x.len());
        let mut j = 0;
        if u.interleave && u.all_fast {
            // ROWS particles' goal sums at a time while they are all off the box-sum path.
            while j + ROWS <= n {
                let mut rows: [&[u32]; ROWS] = [&[]; ROWS];
                let mut all = true;
                for (r, row) in rows.iter_mut().enumerate() {
                    let i = self.first + j + r;
                    all &= u.lat[i] == NO_LATTICE;
                    *row = &g.p_groups[g.of_particle(i)];
                }
                if all {
                    // SAFETY: particle group lists against the per-group maps (`prepare`).
                    let sums = unsafe { gather_sums(&rows, u.fast_maps) };
                    for (r, sum) in sums.iter().enumerate() {
                        let i = self.first + j + r;
                        if !u.pin[i] {
                            let target = apply_packed(sum, &u.y_rest[i]);
                            u.finish(i, &mut self.x[j + r], &mut self.q[j + r], target);
                        }
                    }
                } else {
                    for r in j..j + ROWS {
                        u.particle(self.first + r, &mut self.x[r], &mut self.q[r]);
                    }
                }
                j += ROWS;
            }
        }
        for r in j..n {
            u.particle(self.first + r, &mut self.x[r], &mut self.q[r]);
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
    /// Every group is fast (the membership loop needs no per-group test).
    all_fast: bool,
    /// [`ROWS`] particles at a time.
    interleave: bool,
    /// The lattice goal sums are in the bodies' `g` (the fused rounds), else in `b`.
    fused: bool,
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
            let sum = if self.fused {
                lb.goal_at(i - lb.start)
            } else {
                lb.box_at(i - lb.start)
            };
            apply_packed(&sum, &self.y_rest[i])
        } else {
            let r = g.of_particle(i);
            let mut sum = [0.0; 12];
            if self.all_fast {
                for &k in &g.p_groups[r] {
                    add12(&mut sum, &self.fast_maps[k as usize]);
                }
                return self.finish(i, x, qi, apply_packed(&sum, &self.y_rest[i]));
            }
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
            apply_packed(&sum, &self.y_rest[i]) + acc
        };
        self.finish(i, x, qi, target);
    }

    /// x += α (Σ_k w_k g_ik − (Σ_k w_k) x); the orientation from the groups.
    #[inline(always)]
    fn finish(&self, i: usize, x: &mut Vec3, qi: &mut Quat, target: Vec3) {
        let g = self.g;
        *x += self.alpha[i] * (target - g.p_wsum[i] * *x);
        if self.ori[i] {
            if let Some(qn) = orientation_from_groups(g, i, &self.q_rest[i], qi) {
                *qi = qn;
            }
        }
    }
}

/// Moment terms of particle i relative to its body's origin, packed (m y ȳᵀ + ellipsoid term
/// R (1/5) m D R̄ᵀ of an oriented particle, m y).
///
/// Written out entry by entry in nalgebra's operation order (`UnitQuaternion::
/// to_rotation_matrix`, then the 3×3 product's columns as `((r₀ e₀ⱼ + r₁ e₁ⱼ) + r₂ e₂ⱼ)`, added
/// to m yᵢ ȳⱼ), so the bits are those of `m y ȳᵀ + rot(q) · ell_basis`; the generic matrix
/// code compiled to shuffles and horizontal adds in the lattice slabs' hot loop.
#[inline(always)]
fn particle_moment(p: &Particles, i: usize, origin: &Vec3) -> Packed {
    // (No closure here: it would be compiled without the SIMD backend's target features.)
    let ell = if p.oriented[i] && p.ell_on[i] {
        Some((&p.q[i], &p.ell_basis[i]))
    } else {
        None
    };
    moment_terms(p.weight[i], &(p.x[i] - origin), &p.y_rest[i], ell)
}

/// T y + τ of a packed (T, τ), written out in nalgebra's order (`unpack` then `t * y + tau`:
/// ((T₀ᵣ y₀ + T₁ᵣ y₁) + T₂ᵣ y₂) + τᵣ, column by column), the same bits without the generic
/// matrix code.
#[inline(always)]
fn apply_packed(p: &Packed, y: &Vec3) -> Vec3 {
    let mut out = Vec3::zeros();
    for r in 0..3 {
        out[r] = p[r] * y[0] + p[3 + r] * y[1] + p[6 + r] * y[2] + p[9 + r];
    }
    out
}

/// [`particle_moment`] of a particle of mass `w` at `y` (relative to the origin), rest offset
/// `yr`, with the ellipsoid term of orientation q and basis E where given.
#[inline(always)]
fn moment_terms(w: Real, y: &Vec3, yr: &Vec3, ell: Option<(&Quat, &Mat3)>) -> Packed {
    let s = w * y;
    let mut out = [0.0; 12];
    for j in 0..3 {
        for r in 0..3 {
            out[r + 3 * j] = s[r] * yr[j];
        }
    }
    if let Some((q, e)) = ell {
        let c = &q.as_ref().coords;
        let (qi, qj, qk, qw) = (c[0], c[1], c[2], c[3]);
        let (ww, ii, jj, kk) = (qw * qw, qi * qi, qj * qj, qk * qk);
        let ij = qi * qj * 2.0;
        let wk = qw * qk * 2.0;
        let wj = qw * qj * 2.0;
        let ik = qi * qk * 2.0;
        let jk = qj * qk * 2.0;
        let wi = qw * qi * 2.0;
        let rm = [
            [ww + ii - jj - kk, ij - wk, wj + ik],
            [wk + ij, ww - ii + jj - kk, jk - wi],
            [ik - wj, wi + jk, ww - ii - jj + kk],
        ];
        for j in 0..3 {
            for r in 0..3 {
                let t = rm[r][0] * e[(0, j)] + rm[r][1] * e[(1, j)] + rm[r][2] * e[(2, j)];
                out[r + 3 * j] += t;
            }
        }
    }
    out[9] = s[0];
    out[10] = s[1];
    out[11] = s[2];
    out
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::state::pack;

    /// The written-out moment terms are the bits of nalgebra's m y ȳᵀ + rot(q) · E (what the
    /// step computed before, and what the golden determinism hash holds).
    #[test]
    fn moment_terms_are_the_bits_of_the_matrix_expression() {
        let mut seed: u64 = 7;
        let mut rnd = || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (seed >> 11) as f64 / (1u64 << 53) as f64 - 0.5
        };
        for _ in 0..2000 {
            let w = rnd() + 1.0;
            let y = Vec3::new(rnd(), rnd(), rnd());
            let yr = Vec3::new(rnd(), rnd(), rnd());
            let q = Quat::from_quaternion(nalgebra::Quaternion::new(rnd(), rnd(), rnd(), rnd()));
            let e = Mat3::from_fn(|_, _| rnd() * 1e-3);
            let s = w * y;
            let plain = s * yr.transpose();
            assert_eq!(moment_terms(w, &y, &yr, None), pack(&plain, &s));
            let full = plain + crate::math::rot(&q) * e;
            assert_eq!(moment_terms(w, &y, &yr, Some((&q, &e))), pack(&full, &s));
            let p = pack(&full, &s);
            let (t, tau) = unpack(&p);
            assert_eq!(apply_packed(&p, &yr), t * yr + tau);
        }
    }
}
