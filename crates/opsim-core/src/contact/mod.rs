//! Contact: particles against each other (between bodies and within a body) and against
//! static or kinematic colliders ([`colliders`]).
//!
//! Both integrators call `ContactSolver::project` where they project onto the planes: after
//! every shape-matching round (position-based) or local–global iteration (physical). One pass:
//!
//! 0. **attachments** between particles ([`crate::state::kinematic`]), if any;
//! 1. **particle–particle** ([`pairs`]): every candidate pair's correction from the positions
//!    at the start of the pass (Jacobi), then every particle moves by its weighted sum, pairs in
//!    a fixed order: no result depends on the thread count;
//! 2. **planes** ([`crate::collision`]);
//! 3. **colliders**, each particle against every collider in the order they were added, with a
//!    swept test from the particle's start-of-step position: hard, world-fixed constraints
//!    last, so that no particle ends a pass inside one.
//!
//! **Final projection** (position-based integrator). After the step's last round the pair
//! passes go on while some touching pair of different bodies overlaps by more than
//! `FINAL_DEPTH` (2 %) of its contact distance along its current centre line (the measure of
//! the rule of issue 13), at most `FINAL_PASSES` (8) more. One Jacobi pass per round removes only part of each
//! overlap: the weight 1/max(n_i, n_j) shares a particle's correction among its contacts, and
//! the next round's shape match pulls the particles back toward goals that lie inside the
//! other body (a soft box under load). In the 20-box pile of `benchmarks/bench_contact.py`
//! the rounds reached an equilibrium 0.42–0.5 of the radii sum deep (8,000–12,000 pairs of
//! different bodies closer than 0.9 of it, the upper boxes sunk into the lower ones); the
//! final passes end every step with the overlaps of that equilibrium removed, and the pile
//! then settles on its contacts (0 such pairs, tested in `tests/contact_pile.rs`) at a cost
//! of at most 8 passes per step instead of 30 (three more in every round, which it took
//! before). Measured before choosing:
//! per-particle weights 1/n_i left 2,457 pairs at 0.56; 2 passes per round 258 at 0.75; 1, 2
//! or 3 passes after the last round 671, 14 and 0 pairs. The stop measures along the current
//! centre line and only pairs of different bodies: with the depth along the start-of-step
//! normal n₀ of every pair (as before) it was never reached in that pile, all 8 passes ran in
//! every step: ~35 pairs stayed 35–40 % deep along n₀ — pairs of one body, whose shape match
//! holds them overlapped, and particles pulled through a partner within the step, deep along
//! n₀ but apart — while the overlaps between bodies fell from 0.6 to 0.2, 0.07 and 0.02 of
//! the contact distance in the first four passes (printed by a trace, then removed). The Rust
//! copy of the pile (`tests/contact_pile.rs`) now takes 5.1–5.4 final passes per step (the
//! benchmark's jittered pile 7.4); its closest pair of different bodies after 30–120
//! steps is 0.95–0.99 of the radii sum (tested), and the jelly-bowl pile's closest settled pair
//! 0.935 of its contact distance (main: 0.939; 0.909 with a 5 % stop, too close to the test's
//! 0.9).
//!
//! **Which pairs.** Particles of bodies whose contact flag is off, particles of radius zero and
//! pairs of pinned particles take no part. Within a body a pair is skipped when the two share a
//! group (the shape match holds them apart already; in \[OP11\] self-collision is between
//! particles of different groups) or when their bounding spheres touch or overlap in the rest
//! shape (they could never be separated).
//!
//! **Broad phase** ([`broad`]): a uniform grid of cells sized by the largest bounding radius,
//! built into a Verlet list: candidates are the pairs within the sum of their bounding radii
//! plus a skin of one largest radius, at each particle's reference position x_b. The list is
//! rebuilt at a step's first pass when some particle has moved more than half the skin from
//! x_b (then no touching pair can be missing), at later passes of the step only when one has
//! moved more than the whole skin: a pair that comes within reach by the passes' own jitter
//! may wait for the next step. A rebuild refreshes only the particles that moved more than
//! half the skin, when they are at most a quarter of all ([`broad::refresh_pairs`]): their
//! x_b becomes their position, their pairs are found again on a dense grid of the x_b (27
//! cells around each), the others' pairs stay. The list stays exactly the pairs within reach
//! plus skin at the x_b, and every particle is within half the skin of its x_b after it, so
//! the guarantee is that of a full rebuild. In the settled pile of
//! `tests/contact_pile.rs` about 460–500 of the 20,000 particles move that far between
//! rebuilds (the final projection's push, and the next step's shape match pulling them back),
//! 2 rebuilds per step, all of them partial (3 in the benchmark's jittered pile, against 1.35
//! full ones before: a particle not refreshed keeps its older x_b and crosses half the skin
//! sooner). Fast
//! bodies rebuild once per step, resting piles seldom; checking every pass at half the skin
//! rebuilt 20 times per step in the jiggling pile of `benchmarks/bench_contact.py` (4 pair
//! passes per round), 894 of its 994 ms of contact per step. Pairs within a body are excluded
//! by one bit test in the particle's bitset of the particles it shares a group with or touches
//! at rest (built when the state changes; a sorted list searched by bisection where their
//! indices are spread too far for a small bitset); before it, by one distance test on the
//! rest positions: a pair of a body closer at rest than the nearest non-partner of either
//! particle (ρ, found once by the broad phase on the rest shape) is a partner pair
//! ([`broad::Exclude`]; a lattice's neighbours within reach all are).
//!
//! **Per pass, cheaply.** The start-of-step normals n₀ are computed once per step (and after a
//! rebuild), not in every pass, and a pass stores a pair's normal only where n₀ is zero; the
//! gather reads each incidence's other particle from the incidence, not from the pair; a pair
//! whose centres are farther apart along n₀ or across it than the sum of the largest radii is
//! rejected before any support distance; spheres and
//! ellipsoids with three equal radii take `radii.x` as their support distance, without
//! R D² Rᵀ. Colliders: the first collider pass of a step marks, per particle, the colliders
//! within reach plus a margin (the largest radius) of the particle's start-to-now segment;
//! later passes test only those while the particle stays within the margin of where it was
//! marked (exactly the colliders the per-collider bounding-box test would accept), and the
//! primitives (sphere, box, capsule, plane) answer closest points and swept entries in closed
//! form ([`colliders`]).
//!
//! **Velocity pass** (`ContactSolver::end_step`), after the step's velocity update, for every
//! pair and every collider contact touched in some pass of the step: friction spends what the
//! step's positional friction left of its Coulomb budget on the relative tangential velocity
//! ([`pairs::velocity_friction`]); restitution (optional, e > 0) raises the separating speed of
//! a contact whose normal approach speed at the start of the step v⁻ exceeded 2|g|Δt (slower
//! ones are resting contact) to e v⁻. Pairs use the same mass shares and weights as the
//! positions.
//!
//! **Timing.** [`ContactStats`] accumulates the wall-clock time of all of this (and of its
//! parts), so that a benchmark can report the share of a step spent in contact.

pub mod broad;
pub mod colliders;
pub mod pairs;

use crate::error::{Error, Result};
use crate::math::{rot, Mat3, Real, Vec3};
use crate::settings::{Integrator, Params};
use crate::state::State;
use crate::step::{self, StepStart, PAR_MIN};
use colliders::{Collider, ColliderDesc};
use pairs::{Incidence, PairParams, Shapes};
use rayon::prelude::*;
use std::time::Instant;

/// Skin of the Verlet list, as a fraction of the largest bounding radius: the list is rebuilt
/// when a particle has moved half of it, so one radius makes a falling pile rebuild about once
/// per step (at its first pass, which sees the step's predicted motion) instead of in most
/// passes (measured with half a radius on the 20-box pile of `benchmarks/bench_contact.py`:
/// 5.8 rebuilds per step).
const SKIN: Real = 1.0;

/// The final projection stops when no touching pair of different bodies overlaps by more than
/// this fraction of its contact distance along its current centre line (the rule of issue 13
/// allows 0.1: no such pair closer than 0.9 of it; 0.05 left the jelly-bowl pile at 0.909)...
const FINAL_DEPTH: Real = 0.02;
/// ...or after this many passes.
const FINAL_PASSES: usize = 8;

/// A rebuild refreshes only the particles that moved more than half the skin when they are at
/// most this fraction of the particles, else it builds the whole list.
const PARTIAL_SHARE: Real = 0.25;

/// What the last contact pass found, and the time spent in contact.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ContactStats {
    /// Candidate pairs of the Verlet list.
    pub candidates: usize,
    /// Pairs in contact in some pass of the last step.
    pub active_pairs: usize,
    /// Particles touching a collider in some pass of the last step.
    pub collider_contacts: usize,
    /// Verlet list rebuilds since the world was made.
    pub rebuilds: u64,
    /// Passes of the final projection (after a step's last round) since the world was made.
    pub final_passes: u64,
    /// Of the rebuilds, those that refreshed only the particles that had moved (at most a
    /// quarter of them; [`broad::refresh_pairs`]).
    pub partial_rebuilds: u64,
    /// Particles refreshed by the partial rebuilds, in all.
    pub refreshed: u64,
    /// Wall-clock seconds spent in contact (broad phase, pair and collider passes,
    /// restitution) since the world was made or [`ContactSolver::reset_timer`].
    pub seconds: f64,
    /// Of which: building the Verlet list (broad phase).
    pub broad_seconds: f64,
    /// Of which: the particle–particle passes (without the broad phase).
    pub pair_seconds: f64,
    /// Of which: the collider passes.
    pub collider_seconds: f64,
    /// Of which: the velocity pass after the step (friction, restitution).
    pub velocity_seconds: f64,
}

/// Colliders, per-body switches and the scratch of the contact passes.
#[derive(Clone, Debug, Default)]
pub struct ContactSolver {
    colliders: Vec<Collider>,
    revision: Option<u64>,
    /// Largest radius of each particle (0 for a point): collider reach.
    reach: Vec<Real>,
    /// Bounding radius for particle–particle contact (0: takes no part).
    bound: Vec<Real>,
    /// Spheres and ellipsoids with three equal radii (support distance `radii.x`).
    round: Vec<bool>,
    /// The Verlet list: candidate pairs within the bounding radii plus the skin at its build,
    /// sorted; the per-pair arrays below are aligned with it.
    pairs: Vec<[u32; 2]>,
    inc: Incidence,
    /// Per particle, the particles it shares a group with (the broad phase's exclusion).
    partners: Partners,
    /// Rest positions when `partners` was built, and per particle a lower bound ρ of the rest
    /// distance to any particle of its body that is not a partner ([`broad::Exclude`]).
    rest: Vec<Vec3>,
    rho: Vec<Real>,
    /// Positions at the last build of the Verlet list.
    x_build: Vec<Vec3>,
    built: bool,
    skin: Real,
    sigma: Vec<Mat3>,
    /// Per pair, the unit start-of-step centre line ([`pairs::start_normals`]), valid when
    /// `n0_fresh`.
    n0: Vec<Vec3>,
    n0_fresh: bool,
    /// Per pair, this step's accumulated normal depth and friction (see
    /// [`pairs::correction_along`]).
    acc: Vec<[Real; 2]>,
    d: Vec<Vec3>,
    n: Vec<Vec3>,
    active: Vec<bool>,
    count: Vec<u32>,
    /// The touching pairs of the pass (indices, ascending) and per particle the sum of its
    /// weighted corrections ([`pairs::apply_live`]).
    live: Vec<u32>,
    dx: Vec<Vec3>,
    /// Start-of-step velocities (restitution only).
    v0: Vec<Vec3>,
    /// Last collider contact of each particle in the step: (collider, normal).
    touch: Vec<Option<(u32, Vec3)>>,
    /// Per particle, this step's normal depth and friction against colliders.
    col_acc: Vec<[Real; 2]>,
    /// Per particle, the colliders near it at the step's first collider pass (bits), and its
    /// position then ([`ContactSolver::collider_candidates`]); valid when `col_fresh`.
    near: Vec<u64>,
    x_near: Vec<Vec3>,
    margin: Real,
    col_fresh: bool,
    h: Real,
    /// The next pair pass is the step's first.
    first_pass: bool,
    /// Contact projections (`project` calls) so far in this step.
    rounds: usize,
    /// Per pair, touched in some pass of the last `project` call (the candidates of the
    /// physical integrator's constrained solve, [`crate::physical`]).
    round_active: Vec<bool>,
    /// Per particle, bit k set when it touched collider k (k < 64) in the last `project` call.
    round_mask: Vec<u64>,
    stats: ContactStats,
}

impl ContactSolver {
    /// The colliders, in the order they were added.
    pub fn colliders(&self) -> &[Collider] {
        &self.colliders
    }

    /// Validate and add a collider at world time `t`; returns its index. Unchanged on error.
    pub fn add_collider(&mut self, desc: ColliderDesc, t: Real) -> Result<usize> {
        let c = Collider::new(desc, t)?;
        self.colliders.push(c);
        Ok(self.colliders.len() - 1)
    }

    /// Remove every collider.
    pub fn clear_colliders(&mut self) {
        self.colliders.clear();
    }

    /// Pairs touched in some pass of the last contact pass (sorted).
    pub(crate) fn round_pairs(&self) -> impl Iterator<Item = [u32; 2]> + '_ {
        self.pairs
            .iter()
            .zip(&self.round_active)
            .filter(|(_, &a)| a)
            .map(|(p, _)| *p)
    }

    /// Per particle, the colliders (k < 64, as bits) it touched in the last contact pass.
    pub(crate) fn round_colliders(&self) -> &[u64] {
        &self.round_mask
    }

    /// Some particle can touch another (particle–particle contact is on for some body).
    pub(crate) fn has_pairs(&self) -> bool {
        self.bound.iter().any(|&b| b > 0.0)
    }

    /// Statistics of the last pass and the accumulated time.
    pub fn stats(&self) -> ContactStats {
        self.stats
    }

    /// Set the accumulated contact time to zero.
    pub fn reset_timer(&mut self) {
        self.stats.seconds = 0.0;
        self.stats.broad_seconds = 0.0;
        self.stats.pair_seconds = 0.0;
        self.stats.collider_seconds = 0.0;
        self.stats.velocity_seconds = 0.0;
    }

    fn prepare(&mut self, st: &State, enabled: bool) {
        let key = st.revision.wrapping_mul(2) + enabled as u64;
        if self.revision == Some(key) {
            return;
        }
        let p = &st.particles;
        let n = st.len();
        self.reach = (0..n)
            .map(|i| {
                if p.oriented[i] {
                    p.radii[i].max()
                } else {
                    p.radii[i].x
                }
            })
            .collect();
        self.bound = (0..n)
            .map(|i| {
                let on = enabled && st.bodies[p.body[i] as usize].contact;
                if on {
                    self.reach[i]
                } else {
                    0.0
                }
            })
            .collect();
        self.round = (0..n)
            .map(|i| {
                let r = &p.radii[i];
                !p.oriented[i] || (r.x == r.y && r.y == r.z)
            })
            .collect();
        let r_max = self.bound.iter().cloned().fold(0.0, Real::max);
        self.skin = SKIN * r_max;
        self.partners = Partners::build(st, &self.bound);
        self.rest.clone_from(&st.particles.x_rest);
        self.rho = exclusion_radii(st, &self.bound, &self.partners, 2.0 * r_max + self.skin);
        self.sigma.resize(n, Mat3::zeros());
        self.count.resize(n, 0);
        self.touch.resize(n, None);
        self.col_acc.resize(n, [0.0; 2]);
        self.round_mask.resize(n, 0);
        self.built = false;
        self.revision = Some(key);
    }

    /// Record the start of a step of length `h` at world time `t` (before the prediction).
    pub(crate) fn begin_step(&mut self, st: &State, params: &Params, t: Real) {
        let t0 = Instant::now();
        self.prepare(st, params.contact.enabled);
        self.h = params.dt;
        self.first_pass = true;
        self.rounds = 0;
        self.n0_fresh = false;
        self.col_fresh = false;
        for c in &mut self.colliders {
            c.set_step(t, t + params.dt);
        }
        if params.contact.restitution > 0.0 {
            self.v0.clone_from(&st.particles.v);
        }
        self.acc.fill([0.0; 2]);
        self.touch.fill(None);
        self.col_acc.fill([0.0; 2]);
        self.stats.seconds += t0.elapsed().as_secs_f64();
    }

    /// One contact pass: particle pairs, planes, colliders.
    /// Whether [`ContactSolver::project`] would leave every position as it is (no particle
    /// in contact, no pairs left to clear, no attachments, planes or colliders): then the
    /// position-based solver may skip it and run its rounds back to back (`op::fused`).
    pub(crate) fn is_idle(&mut self, st: &State, params: &Params) -> bool {
        self.prepare(st, params.contact.enabled);
        self.pairs.is_empty()
            && self.colliders.is_empty()
            && st.planes.is_empty()
            && st.kin.links.is_empty()
            && !self.bound.iter().any(|&b| b > 0.0)
    }

    pub(crate) fn project(&mut self, st: &mut State, start: &StepStart, params: &Params) {
        let t0 = Instant::now();
        self.prepare(st, params.contact.enabled);
        // Attachments first: contact has the last word.
        st.project_links(params.dt, params.integrator == Integrator::Physical);
        self.round_active.fill(false);
        self.round_mask.fill(0);
        self.rounds += 1;
        if self.bound.iter().any(|&b| b > 0.0) {
            let mut worst = 0.0;
            for _ in 0..params.contact.passes {
                worst = self.pair_pass(st, &start.x, params);
            }
            // The final projection (module docs): after the step's last round, more passes
            // while some pair is deeper than FINAL_DEPTH of its contact distance.
            if params.integrator == Integrator::PositionBased && self.rounds == params.iterations {
                let mut extra = 0;
                while worst > FINAL_DEPTH && extra < FINAL_PASSES {
                    worst = self.pair_pass(st, &start.x, params);
                    extra += 1;
                }
                self.stats.final_passes += extra as u64;
            }
        } else if !self.pairs.is_empty() {
            self.pairs.clear();
            self.acc.clear();
            self.n.clear();
            self.round_active.clear();
            self.inc.build(st.len(), &self.pairs);
            self.built = false;
            self.stats.candidates = 0;
        }
        let pairs_time = t0.elapsed().as_secs_f64();
        step::collide_all(st, start);
        let t1 = Instant::now();
        self.collider_pass(st, &start.x);
        let col_time = t1.elapsed().as_secs_f64();
        // The planes are timed with the step, as before contact existed.
        self.stats.seconds += pairs_time + col_time;
        self.stats.pair_seconds += pairs_time;
        self.stats.collider_seconds += col_time;
    }

    fn rebuild_if_needed(&mut self, st: &State) {
        let t0 = Instant::now();
        self.rebuild_inner(st);
        let dt = t0.elapsed().as_secs_f64();
        self.stats.broad_seconds += dt;
        self.stats.pair_seconds -= dt; // counted in the pass's time by `project`
    }

    fn rebuild_inner(&mut self, st: &State) {
        let x = &st.particles.x;
        let half = 0.5 * self.skin;
        // The particles to refresh: all at the first build, else those that moved more than
        // half the skin since their last refresh, when some moved more than half the skin
        // (first pass) or the whole skin (later passes, see the module docs).
        let mut moved: Option<Vec<u32>> = None;
        if self.built {
            let lim = if self.first_pass { half } else { self.skin };
            let xb = &self.x_build;
            let bound = &self.bound;
            let far = step::det_max(x.len(), |i| {
                if bound[i] > 0.0 {
                    (x[i] - xb[i]).norm_squared()
                } else {
                    0.0
                }
            });
            if far <= lim * lim {
                return;
            }
            let m: Vec<u32> = (0..x.len() as u32)
                .into_par_iter()
                .with_min_len(PAR_MIN)
                .filter(|&i| {
                    let i = i as usize;
                    bound[i] > 0.0 && (x[i] - xb[i]).norm_squared() > half * half
                })
                .collect();
            if m.len() as Real <= PARTIAL_SHARE * x.len() as Real {
                moved = Some(m);
            }
        }
        let p = &st.particles;
        let g = &st.groups;
        let (bound, partners) = (&self.bound, &self.partners);
        let keep = |i: usize, j: usize| {
            if p.pinned[i] && p.pinned[j] {
                return false;
            }
            p.body[i] != p.body[j] || !partner_of(p, g, partners, bound, i, j)
        };
        let exclude = broad::Exclude {
            body: &p.body,
            rest: &self.rest,
            rho: &self.rho,
        };
        let refreshed = moved.and_then(|m| {
            let mut xb = self.x_build.clone();
            for &i in &m {
                xb[i as usize] = x[i as usize];
            }
            let pairs =
                broad::refresh_pairs(&self.pairs, &xb, bound, self.skin, &m, Some(exclude), keep)?;
            Some((pairs, xb, m.len()))
        });
        let pairs = match refreshed {
            Some((pairs, xb, m)) => {
                self.x_build = xb;
                self.stats.partial_rebuilds += 1;
                self.stats.refreshed += m as u64;
                pairs
            }
            None => {
                let pairs =
                    broad::candidate_pairs_excluding(x, bound, self.skin, Some(exclude), keep);
                self.x_build.clone_from(x);
                pairs
            }
        };
        // Carry the step's accumulators and normals of the pairs that stay (both lists are
        // sorted): the velocity pass reads them for every pair touched in the step, also one
        // touched only before this rebuild.
        let mut acc = vec![[0.0; 2]; pairs.len()];
        let mut round = vec![false; pairs.len()];
        let mut nrm = vec![Vec3::zeros(); pairs.len()];
        let mut k = 0;
        for (q, pr) in pairs.iter().enumerate() {
            while k < self.pairs.len() && self.pairs[k] < *pr {
                k += 1;
            }
            if k < self.pairs.len() && self.pairs[k] == *pr {
                acc[q] = self.acc[k];
                round[q] = self.round_active.get(k).copied().unwrap_or(false);
                nrm[q] = self.n.get(k).copied().unwrap_or(Vec3::zeros());
            }
        }
        self.pairs = pairs;
        self.acc = acc;
        self.round_active = round;
        self.n = nrm;
        self.inc.build(x.len(), &self.pairs);
        self.built = true;
        self.n0_fresh = false;
        self.stats.rebuilds += 1;
        let np = self.pairs.len();
        self.d.resize(np, Vec3::zeros());
        self.active.resize(np, false);
        self.stats.candidates = np;
    }

    /// One particle–particle pass; returns the largest overlap of a touching pair of different
    /// bodies along its current centre line, as a fraction of its contact distance there,
    /// before the pass moved it (the final projection's measure).
    fn pair_pass(&mut self, st: &mut State, xs: &[Vec3], params: &Params) -> Real {
        self.rebuild_if_needed(st);
        self.first_pass = false;
        if self.pairs.is_empty() {
            return 0.0;
        }
        if !self.n0_fresh {
            pairs::start_normals(&self.pairs, xs, &mut self.n0);
            self.n0_fresh = true;
        }
        let cp = &params.contact;
        let worst;
        {
            let p = &st.particles;
            let (bound, inc, round) = (&self.bound, &self.inc, &self.round);
            self.sigma
                .par_iter_mut()
                .enumerate()
                .with_min_len(PAR_MIN)
                .for_each(|(i, s)| {
                    if !round[i] && bound[i] > 0.0 && !inc.of(i).is_empty() {
                        let r = rot(&p.q[i]);
                        let d = Mat3::from_diagonal(&p.radii[i].component_mul(&p.radii[i]));
                        *s = r * d * r.transpose();
                    }
                });
            let shapes = Shapes {
                round: &self.round,
                radii: &p.radii,
                sigma: &self.sigma,
                bound: &self.bound,
            };
            let pp = PairParams {
                mu_s: cp.friction_static,
                mu_k: cp.friction_kinetic,
                omega: cp.relaxation,
            };
            worst = pairs::all_corrections(
                &self.pairs,
                &p.x,
                xs,
                &self.n0,
                &shapes,
                &pp,
                &mut self.acc,
                &mut self.d,
                &mut self.n,
                &mut self.active,
                &p.body,
            );
        }
        self.round_active.resize(self.pairs.len(), false);
        // The pass's touching pairs, in pair order (a third of the candidates in the settled
        // pile of `benchmarks/bench_contact.py`, a tenth in the final passes): the weights and
        // the moves are summed over them alone, not over every particle's incidences.
        self.live.clear();
        self.live.extend(
            self.active
                .iter()
                .enumerate()
                .filter(|(_, &a)| a)
                .map(|(k, _)| k as u32),
        );
        for &k in &self.live {
            self.round_active[k as usize] = true;
        }
        if self.live.is_empty() {
            return worst;
        }
        self.dx.resize(st.len(), Vec3::zeros());
        let p = &mut st.particles;
        pairs::apply_live(
            &self.pairs,
            &self.live,
            &self.d,
            &p.weight,
            &p.pinned,
            &mut self.count,
            &mut self.dx,
            &mut p.x,
        );
        worst
    }

    fn collider_pass(&mut self, st: &mut State, xs: &[Vec3]) {
        if self.colliders.is_empty() {
            return;
        }
        if !self.col_fresh {
            self.collider_candidates(st, xs);
        }
        let cs = &self.colliders;
        let (reach, near, x_near, margin) = (&self.reach, &self.near, &self.x_near, self.margin);
        let round = &self.round;
        let p = &mut st.particles;
        let (q, radii, pin) = (&p.q, &p.radii, &p.pinned);
        p.x.par_iter_mut()
            .zip(self.touch.par_iter_mut())
            .zip(self.col_acc.par_iter_mut())
            .zip(self.round_mask.par_iter_mut())
            .enumerate()
            .with_min_len(PAR_MIN)
            .for_each(|(i, (((x, touch), acc), mask))| {
                if pin[i] {
                    return;
                }
                // The colliders near the particle at the step's first pass, while it has not
                // moved more than the margin since (a collider's push may take it farther);
                // every collider otherwise.
                let cand = |x: &Vec3| {
                    if (*x - x_near[i]).norm_squared() <= margin * margin {
                        near[i]
                    } else {
                        u64::MAX
                    }
                };
                if cand(x) == 0 {
                    return;
                }
                let may = |k: usize, c: &Collider, x: &Vec3| {
                    (k >= 64 || cand(x) & (1 << k) != 0) && c.may_touch(&xs[i], x, reach[i])
                };
                if !cs.iter().enumerate().any(|(k, c)| may(k, c, x)) {
                    return;
                }
                let sigma = if !round[i] {
                    let r = rot(&q[i]);
                    Some(
                        r * Mat3::from_diagonal(&radii[i].component_mul(&radii[i])) * r.transpose(),
                    )
                } else {
                    None
                };
                let support = |n: &Vec3| match &sigma {
                    Some(s) => n.dot(&(s * n)).max(0.0).sqrt(),
                    None => radii[i].x,
                };
                for (k, c) in cs.iter().enumerate() {
                    if !may(k, c, x) {
                        continue;
                    }
                    if let Some(t) =
                        colliders::project_particle(c, x, &xs[i], support, reach[i], acc)
                    {
                        *touch = Some((k as u32, t.normal));
                        if k < 64 {
                            *mask |= 1 << k;
                        }
                    }
                }
            });
    }

    /// Per particle, the colliders (bits, k < 64; colliders from 64 on are always tested) whose
    /// bounding box for the step is within reach plus `margin` of the segment from its start
    /// to its current position, and that position. A later pass tests only these while the
    /// particle stays within the margin of it: then its segment, grown by its reach, lies in
    /// the one tested here, so no collider that `Collider::may_touch` would accept is skipped
    /// and the passes are the same as testing every collider.
    fn collider_candidates(&mut self, st: &State, xs: &[Vec3]) {
        let x = &st.particles.x;
        let reach = &self.reach;
        self.margin = step::det_max(reach.len(), |i| reach[i]);
        let (cs, reach, m) = (&self.colliders, &self.reach, self.margin);
        self.near.resize(x.len(), 0);
        self.near
            .par_iter_mut()
            .enumerate()
            .with_min_len(PAR_MIN)
            .for_each(|(i, near)| {
                *near = cs
                    .iter()
                    .take(64)
                    .enumerate()
                    .filter(|(_, c)| c.may_touch(&xs[i], &x[i], reach[i] + m))
                    .fold(0, |acc, (k, _)| acc | (1u64 << k));
            });
        self.x_near.clone_from(x);
        self.col_fresh = true;
    }

    /// After the step's velocity update: friction and restitution at the velocity level.
    pub(crate) fn end_step(&mut self, st: &mut State, params: &Params) {
        let t0 = Instant::now();
        let cp = params.contact;
        let e = cp.restitution;
        let h = self.h;
        let thr = 2.0 * params.gravity.norm() * h;
        let v0_ok = e > 0.0 && self.v0.len() == st.len();
        // Particle pairs touched in any pass of the step.
        let touched: Vec<bool> = self.acc.iter().map(|a| a[0] > 0.0).collect();
        self.stats.active_pairs = touched.iter().filter(|&&t| t).count();
        if self.stats.active_pairs > 0 {
            pairs::active_counts(&self.inc, &touched, &mut self.count);
            let (v, v0) = (&st.particles.v, &self.v0);
            let (prs, n, n0, acc) = (&self.pairs, &self.n, &self.n0, &self.acc);
            let dv: Vec<Vec3> = prs
                .par_iter()
                .enumerate()
                .with_min_len(PAR_MIN)
                .map(|(k, pr)| {
                    if acc[k][0] <= 0.0 {
                        return Vec3::zeros();
                    }
                    let (i, j) = (pr[0] as usize, pr[1] as usize);
                    // The normal of the step's passes (`pairs::all_corrections`).
                    let nk = if n0[k] != Vec3::zeros() { n0[k] } else { n[k] };
                    let rel = v[i] - v[j];
                    let vn = rel.dot(&nk);
                    let mut out = pairs::velocity_friction(
                        &(rel - vn * nk),
                        acc[k],
                        cp.friction_static,
                        cp.friction_kinetic,
                        h,
                    );
                    if v0_ok {
                        let vn0 = (v0[i] - v0[j]).dot(&nk);
                        let gain = -e * vn0 - vn;
                        if vn0 < -thr && gain > 0.0 {
                            out += gain * nk;
                        }
                    }
                    out
                })
                .collect();
            let (inc, count) = (&self.inc, &self.count);
            let p = &mut st.particles;
            let (mass, pinned) = (&p.weight, &p.pinned);
            let touched = &touched;
            p.v.par_iter_mut()
                .enumerate()
                .with_min_len(PAR_MIN)
                .for_each(|(i, vi)| {
                    if count[i] > 0 && !pinned[i] {
                        *vi += pairs::gather(i, inc, touched, count, mass, pinned, 1.0, &dv);
                    }
                });
        }
        // Colliders: friction and restitution against the collider's surface velocity.
        self.stats.collider_contacts = self.touch.iter().filter(|t| t.is_some()).count();
        if self.stats.collider_contacts > 0 {
            let cs = &self.colliders;
            let (v0, touch, acc) = (&self.v0, &self.touch, &self.col_acc);
            let p = &mut st.particles;
            let (x, pinned) = (&p.x, &p.pinned);
            p.v.par_iter_mut()
                .enumerate()
                .with_min_len(PAR_MIN)
                .for_each(|(i, vi)| {
                    let Some((k, n)) = touch[i] else { return };
                    if pinned[i] {
                        return;
                    }
                    let c = &cs[k as usize];
                    let u = c.point_velocity(&x[i], h);
                    let rel = *vi - u;
                    let vn = rel.dot(&n);
                    let mu = c.desc().friction;
                    *vi += pairs::velocity_friction(&(rel - vn * n), acc[i], mu, mu, h);
                    if v0_ok {
                        let vn0 = (v0[i] - u).dot(&n);
                        let gain = -e * vn0 - vn;
                        if vn0 < -thr && gain > 0.0 {
                            *vi += gain * n;
                        }
                    }
                });
        }
        let dt = t0.elapsed().as_secs_f64();
        self.stats.seconds += dt;
        self.stats.velocity_seconds += dt;
    }
}

/// Largest Σ of group sizes over a particle's groups for which its partner list is stored
/// (larger explicit groups fall back to merging the two particles' group lists).
const MAX_PARTNERS: usize = 1024;

/// The particles each particle shares a group with or touches at rest (the pairs the broad
/// phase skips within a body). Where a particle's partners span few indices (a lattice or any
/// body numbered with some locality: the partners of a 10³ lattice's particle with 27-member
/// groups lie within ±222 of it) they are a bitset over that span, one bit test per pair of a
/// body; otherwise a sorted list searched by bisection. A particle whose groups are too large
/// has none stored and is tested by merging group lists.
///
/// (The broad phase meets every neighbour pair within a body at each rebuild — about 180,000
/// in the 20-box pile of `benchmarks/bench_contact.py`, all of them excluded — so this test
/// runs more often than any other of a rebuild; a bisection in a list of ~125 entries is
/// seven dependent, unpredictable steps, the bit test one load.)
#[derive(Clone, Debug, Default)]
struct Partners {
    rows: Vec<PartnerRow>,
    /// Sorted lists of the rows that are not bitsets.
    list: Vec<u32>,
    /// Bitsets of the rows that are.
    bits: Vec<u64>,
}

/// How one particle's partners are stored.
#[derive(Clone, Copy, Debug)]
enum PartnerRow {
    /// Not stored (groups too large): merge the group lists.
    Unknown,
    /// `list[start..end]`, sorted.
    List { start: usize, end: usize },
    /// Partner j ≥ `lo` iff bit j − lo of `bits[start..start + words]` is set.
    Bits { lo: u32, start: usize, words: u32 },
}

impl Partners {
    fn build(st: &State, bound: &[Real]) -> Partners {
        let g = &st.groups;
        let n = st.len();
        // Pairs of a body touching at rest, found by the broad phase on the rest positions.
        let p = &st.particles;
        let r_max = bound.iter().cloned().fold(0.0, Real::max);
        let rest_pairs = broad::candidate_pairs(&p.x_rest, bound, 1e-9 * r_max, |i, j| {
            p.body[i] == p.body[j] && touch_at_rest(p, bound, i, j)
        });
        let mut rest_inc = Incidence::default();
        rest_inc.build(n, &rest_pairs);
        let rows: Vec<Option<Vec<u32>>> = (0..n)
            .into_par_iter()
            .with_min_len(PAR_MIN)
            .map(|i| {
                if bound[i] <= 0.0 {
                    return Some(Vec::new());
                }
                let gs = &g.p_groups[g.of_particle(i)];
                let total: usize = gs.iter().map(|&k| g.range(k as usize).len()).sum();
                if total > MAX_PARTNERS {
                    return None;
                }
                let mut v: Vec<u32> = gs
                    .iter()
                    .flat_map(|&k| g.members[g.range(k as usize)].iter().copied())
                    .collect();
                v.extend(rest_inc.of(i).iter().map(|&k| {
                    let [a, b] = rest_pairs[k as usize];
                    if a as usize == i {
                        b
                    } else {
                        a
                    }
                }));
                v.sort_unstable();
                v.dedup();
                Some(v)
            })
            .collect();
        let mut out = Partners {
            rows: Vec::with_capacity(n),
            list: Vec::new(),
            bits: Vec::new(),
        };
        for r in rows {
            let row = match r {
                None => PartnerRow::Unknown,
                Some(v) if v.is_empty() => PartnerRow::List { start: 0, end: 0 },
                Some(v) => {
                    let (lo, hi) = (v[0], *v.last().unwrap());
                    let words = (hi - lo) as usize / 64 + 1;
                    // A bitset no larger than twice the list (4 bytes an entry).
                    if words <= v.len() {
                        let start = out.bits.len();
                        out.bits.resize(start + words, 0);
                        for &j in &v {
                            let k = (j - lo) as usize;
                            out.bits[start + k / 64] |= 1 << (k % 64);
                        }
                        PartnerRow::Bits {
                            lo,
                            start,
                            words: words as u32,
                        }
                    } else {
                        let start = out.list.len();
                        out.list.extend_from_slice(&v);
                        PartnerRow::List {
                            start,
                            end: out.list.len(),
                        }
                    }
                }
            };
            out.rows.push(row);
        }
        out
    }

    /// Whether j is a partner of i; None when i's partners are not stored.
    #[inline]
    fn has(&self, i: usize, j: u32) -> Option<bool> {
        match self.rows[i] {
            PartnerRow::Unknown => None,
            PartnerRow::List { start, end } => {
                Some(self.list[start..end].binary_search(&j).is_ok())
            }
            PartnerRow::Bits { lo, start, words } => {
                let k = j.wrapping_sub(lo) as usize;
                Some(k < 64 * words as usize && self.bits[start + k / 64] & (1 << (k % 64)) != 0)
            }
        }
    }
}

/// Particles i and j of one body share a group or touch at rest (the broad phase skips them).
#[inline]
fn partner_of(
    p: &crate::state::Particles,
    g: &crate::state::Groups,
    partners: &Partners,
    bound: &[Real],
    i: usize,
    j: usize,
) -> bool {
    match partners.has(i, j as u32) {
        // The stored partners hold the particles touching i at rest too.
        Some(partner) => partner,
        None => {
            touch_at_rest(p, bound, i, j)
                || share_group(&g.p_groups[g.of_particle(i)], &g.p_groups[g.of_particle(j)])
        }
    }
}

/// Per particle i, a lower bound ρ_i of the rest distance from i to any particle of its body
/// that is not a partner: the smallest such distance below `bound_i + reach`, else
/// `bound_i + reach` (the rest-shape broad phase with skin `reach` finds every non-partner
/// j closer than `bound_i + bound_j + reach`). Pairs of a body closer than ρ at rest are
/// partners, which lets the broad phase drop them by one distance test ([`broad::Exclude`]).
fn exclusion_radii(st: &State, bound: &[Real], partners: &Partners, reach: Real) -> Vec<Real> {
    let (p, g) = (&st.particles, &st.groups);
    let pairs = broad::candidate_pairs(&p.x_rest, bound, reach, |i, j| {
        p.body[i] == p.body[j] && !partner_of(p, g, partners, bound, i, j)
    });
    let mut rho: Vec<Real> = bound.iter().map(|&b| b + reach).collect();
    for &[i, j] in &pairs {
        let d = (p.x_rest[i as usize] - p.x_rest[j as usize]).norm();
        rho[i as usize] = rho[i as usize].min(d);
        rho[j as usize] = rho[j as usize].min(d);
    }
    // Below the distances by more than their rounding (the broad phase sums the squares in
    // another order).
    rho.iter_mut().for_each(|r| *r *= 1.0 - 1e-9);
    rho
}

/// The bounding spheres of particles i and j (of one body) touch or overlap in the rest shape.
#[inline]
fn touch_at_rest(p: &crate::state::Particles, bound: &[Real], i: usize, j: usize) -> bool {
    let rest = bound[i] + bound[j];
    (p.x_rest[i] - p.x_rest[j]).norm_squared() <= rest * rest
}

/// Two sorted lists of group ids share an entry.
fn share_group(a: &[u32], b: &[u32]) -> bool {
    let (mut i, mut j) = (0, 0);
    while i < a.len() && j < b.len() {
        match a[i].cmp(&b[j]) {
            std::cmp::Ordering::Less => i += 1,
            std::cmp::Ordering::Greater => j += 1,
            std::cmp::Ordering::Equal => return true,
        }
    }
    false
}

/// Check a per-body contact switch's body index.
pub fn check_body(st: &State, body: usize) -> Result<()> {
    if body >= st.bodies.len() {
        return Err(Error::new(format!(
            "body: no body {body}; the world has {}",
            st.bodies.len()
        )));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::shape_match::Mode;
    use crate::state::{BodySpec, GroupSpec};

    /// An n³ lattice body of spacing h from `origin`, 27-member groups; lattice point k is
    /// particle `perm(k)` (a scrambled numbering spreads the partners' indices).
    fn body(n: usize, h: Real, origin: Vec3, perm: impl Fn(usize) -> usize) -> BodySpec {
        let mut order: Vec<usize> = (0..n * n * n).collect();
        order.sort_by_key(|&k| perm(k));
        let pos: Vec<Vec3> = order
            .iter()
            .map(|&k| {
                let (i, j, l) = (k % n, (k / n) % n, k / (n * n));
                origin + Vec3::new(i as Real, j as Real, l as Real) * h
            })
            .collect();
        let np = pos.len();
        let edges = crate::neighbors::radius_edges(&pos, 1.75 * h).unwrap();
        BodySpec {
            masses: vec![1000.0 * h * h * h; np],
            pinned: vec![false; np],
            orientations: None,
            radii: vec![Vec3::repeat(0.5 * h); np],
            oriented: true,
            groups: GroupSpec::Implicit(edges),
            mode: Mode::Rigid,
            beta: 0.5,
            alpha: vec![1.0; np],
            plasticity: None,
            stiffness: None,
            positions: pos,
        }
    }

    #[test]
    fn partners_are_exactly_the_shared_groups_and_rest_contacts() {
        let (n, h) = (6, 0.02);
        let mut st = State::default();
        st.add_body(&body(n, h, Vec3::zeros(), |k| k)).unwrap();
        // 14³ particles scrambled: a corner's 27 partners span more indices than a bitset
        // the size of their list holds.
        let m = 14 * 14 * 14;
        st.add_body(&body(14, h, Vec3::new(0.3, 0.0, 0.0), |k| (k * 97) % m))
            .unwrap();
        let st = &st;
        let bound: Vec<Real> = st.particles.radii.iter().map(|r| r.x).collect();
        let part = Partners::build(st, &bound);
        let kinds = |f: fn(&PartnerRow) -> bool| part.rows.iter().filter(|r| f(r)).count();
        // The lattice's rows are bitsets, some of the scrambled body's lists: both are tested.
        assert!(kinds(|r| matches!(r, PartnerRow::Bits { .. })) >= n * n * n);
        assert!(kinds(|r| matches!(r, PartnerRow::List { .. })) > 0);
        let (g, p) = (&st.groups, &st.particles);
        let mut partners = 0;
        for i in 0..st.len() {
            for j in 0..st.len() {
                let want = p.body[i] == p.body[j]
                    && (touch_at_rest(p, &bound, i, j)
                        || share_group(
                            &g.p_groups[g.of_particle(i)],
                            &g.p_groups[g.of_particle(j)],
                        ));
                assert_eq!(part.has(i, j as u32), Some(want), "particles {i} and {j}");
                partners += want as usize;
            }
        }
        // Each particle shares a group with up to 5³ = 125 particles (itself included).
        assert!(partners > 50 * st.len(), "{partners} partners");
    }

    #[test]
    fn rest_distance_exclusion_drops_only_partners() {
        // Two lattices, one scrambled, squashed to 0.3 of their width and overlapping, so that
        // particles of a body that share no group come within reach of each other.
        let h = 0.02;
        let mut st = State::default();
        st.add_body(&body(8, h, Vec3::zeros(), |k| k)).unwrap();
        let m = 9 * 9 * 9;
        st.add_body(&body(9, h, Vec3::new(0.01, 0.0, 0.0), |k| (k * 97) % m))
            .unwrap();
        let bound: Vec<Real> = st.particles.radii.iter().map(|r| r.x).collect();
        let part = Partners::build(&st, &bound);
        let skin = 0.01;
        let rho = exclusion_radii(&st, &bound, &part, 2.0 * 0.01 + skin);
        let p = &st.particles;
        let x: Vec<Vec3> = p
            .x_rest
            .iter()
            .map(|r| Vec3::new(0.3 * r.x, r.y, r.z))
            .collect();
        let g = &st.groups;
        let keep =
            |i: usize, j: usize| p.body[i] != p.body[j] || !partner_of(p, g, &part, &bound, i, j);
        let ex = broad::Exclude {
            body: &p.body,
            rest: &p.x_rest,
            rho: &rho,
        };
        let with = broad::candidate_pairs_excluding(&x, &bound, skin, Some(ex), keep);
        let without = broad::candidate_pairs(&x, &bound, skin, keep);
        let same = with
            .iter()
            .filter(|[i, j]| p.body[*i as usize] == p.body[*j as usize]);
        assert!(same.count() > 1000, "too few self-contact pairs to test");
        assert_eq!(with, without);
        // A refresh after a tenth of the particles moved (by up to three spacings), with the
        // exclusion, gives the list found on the new positions without it.
        let mut x1 = x.clone();
        let mut moved = Vec::new();
        for (i, xi) in x1.iter_mut().enumerate() {
            if (i * 7919) % 10 == 3 {
                let k = i as Real;
                *xi += Vec3::new((k * 0.37).sin(), (k * 0.71).cos(), (k * 1.3).sin()) * 3.0 * h;
                moved.push(i as u32);
            }
        }
        let refreshed =
            broad::refresh_pairs(&with, &x1, &bound, skin, &moved, Some(ex), keep).unwrap();
        assert_eq!(refreshed, broad::candidate_pairs(&x1, &bound, skin, keep));
        assert_ne!(refreshed, with);
        // ρ is the nearest non-partner at rest (within the search): at least two spacings.
        assert!(
            rho.iter().all(|&r| r > 1.9 * h),
            "{:?}",
            rho.iter().cloned().fold(1.0, Real::min)
        );
    }
}
