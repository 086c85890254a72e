//! Contacts as constraints of the direct global step (`docs/theory.md` §6.2): planes,
//! colliders and particle pairs.
//!
//! **Why.** Projecting after an unconstrained global solve (the contact pass alone) has the
//! wrong fixed point: every round the whole body falls by the solve's g h² and only the
//! particles inside a plane are pushed back, so a resting body ends each step sunk by ≈ g h²
//! times its stiffness-independent response (the command in `docs/scenes.md` on `main`: a
//! 1 MPa rubber sphere kept 57.9 % of its height at h = 1/60 s). The constrained minimiser of
//! the step's quadratic model is what implicit Euler with contact asks for.
//!
//! **Rows.** Every contact is linear in the positions, linearised once per step (the first
//! round it is a candidate, from the state at the start of that round):
//!
//! * plane: n·x_i ≥ offset + s_i(n), s the particle's support distance along n;
//! * collider (sphere, box, capsule, plane, rectangle, triangle mesh): with c the closest point
//!   of the collider (at its end-of-step pose) to the centre and n the unit normal from c toward
//!   it (toward c inside a solid), n·x_i ≥ n·c + s_i(n): the half-space tangent to the surface
//!   at c ([`crate::contact::colliders::linear_row`]). Exact for flat faces; on a curved one the
//!   error is second order in the step's motion, and the contact pass after the solve takes it;
//! * particle pair (between bodies, and within one where the broad phase pairs them:
//!   self-contact): n·(x_i − x_j) ≥ s_i(n) + s_j(n), n the start-of-step centre line as in the
//!   projection ([`crate::contact::pairs`]). A pinned partner's term moves to the right side.
//!
//! **Constrained solve.** With rotations fixed the global step minimises ½ xᵀKx − bᵀx with
//! K = K_s ⊗ I₃ (one scalar SPD matrix K_s for x, y, z, factored once: [`super::direct`]).
//! A row is C_a x = Σ_t w_t n_aᵀ x_{p_t} (w = +1, or +1 and −1 for a pair). The KKT system
//! K x = b + Cᵀμ, C x = d is solved by the Schur complement (Woodbury) update of the
//! unconstrained solution x_u = K⁻¹b:
//!
//! ```text
//! x = x_u − K⁻¹Cᵀλ,   S λ = C x_u − d,   S_ab = (n_a·n_b) Σ_s Σ_t w_s w_t (K_s⁻¹)_{p_s p_t},   μ = −λ,
//! ```
//!
//! with the columns K_s⁻¹ e_p of the contact particles from one multi-right-hand-side solve
//! with the existing factor, cached per particle until the factor changes. K is block
//! diagonal over bodies, so a pair row couples the two bodies' columns. S has one row per
//! normal or tangent (c rows); its dense Cholesky factor follows the active set: a row that
//! leaves is deleted by rank-one updates of the rows after it, one that joins is appended by
//! a forward substitution (O(c²) each instead of O(c³) for a new factor; measured on eight
//! cubes poured into a bowl, `pile_cost` in `tests/contact_global.rs`: up to 0.5–5 s per step
//! with a new factor per change, 0.15–0.23 s with the updates). **Active set:** a primal–dual active
//! set iteration ([HIK02]) started from the rows that pushed in the last solve and those x_u
//! violates: a normal row stays while it pushes (μ > 0), a candidate joins (with its tangent
//! rows unless it slides) when the update leaves it violated; after [`MAX_PDAS`] rounds only
//! pulling rows are dropped, and after 3 × [`MAX_PDAS`] the solve stops (the contact pass
//! projects what is left). Candidates are the contacts that pushed in the last solve, every
//! particle a contact pass left on a plane, and the collider contacts and pairs the pass
//! touched; at most [`MAX_CONTACTS`] normal rows per solve (the rest are projected).
//!
//! **Friction** (Coulomb, in the same solve). A contact of friction μ > 0 (the plane's or the
//! collider's; a pair's static and kinetic coefficients from the contact settings) adds two
//! tangent rows holding the tangential position at its start-of-step value (for a moving
//! collider, the start position carried with the collider; for a pair, x_i − x_j): sticking.
//! When the sticking force |λ_t| exceeds μ_s times the normal force −λ_n, the contact slides for
//! the rest of the solve: its tangent rows leave and the force it could not hold, cut back to
//! μ_k times the final normal force (same direction), is applied as a known force through the
//! same columns — equal and opposite on a pair's two particles. Tangential to its contact, it
//! moves no particle along any normal when the normals are parallel (K = K_s ⊗ I₃). The
//! sliding direction is that of the force sticking would have needed, not the exact cone
//! projection (the cut is made once per solve, not iterated to the frictional fixed point).
//! The positional friction of the contact pass ([`crate::collision::collide`]) removed only the
//! last round's tangential push of the touching particles — the next global solve forgot it —
//! so a block on a slope of tan θ = 0.3 < μ_f = 0.6 slid (tested in
//! `tests/test_physical_contact.py`: it now sticks, and at tan θ = 1 slides with
//! a = g (sin θ − μ_f cos θ)).
//!
//! **Momentum.** With 1ᵀK_s = 1ᵀM/h² per body (the springs' energy is translation invariant),
//! Σ_i m_i (K⁻¹ f)_i = h² Σ_i f_i, and a pair's forces cancel: frictionless body–body contact
//! conserves linear momentum to the solves' rounding (tested).
//!
//! **Scope.** Only where the global step is a factorisation (sparse Cholesky, band). The
//! Jacobi and Gauss–Seidel global steps and the two-level PCG path ([`super::multigrid`], above
//! [`super::AUTO_MIN_ROWS`] free particles) have no factor to take columns from and keep the
//! projection of the contact pass (documented fallback: columns by CG solves would cost one
//! PCG solve per contact particle). Colliders beyond the first 64 are projected only. Every
//! loop runs in a fixed order, so results do not depend on the thread count.
//!
//! * [HIK02] Hintermüller, Ito, Kunisch. The primal-dual active set strategy as a semismooth
//!   Newton method. SIAM J. Optim. 13(3), 2002.
//! * [PD14] Bouaziz et al. Projective dynamics. SIGGRAPH 2014 (the constant global matrix).
//! * [GVL13] Golub, Van Loan. Matrix Computations, 4th ed., §6.5.4 (updating a Cholesky
//!   factor: rank-one updates after deleting a row).

use super::PhysSolver;
use crate::collision::{support_distance, Plane};
use crate::contact::{colliders, ContactSolver};
use crate::math::{Real, Vec3};
use crate::state::{Particles, State};
use crate::step::PAR_MIN;
use rayon::prelude::*;
use std::collections::BTreeMap;

/// Primal–dual active set rounds per global solve.
pub(crate) const MAX_PDAS: usize = 10;

/// Most normal rows of one solve (each with up to two tangent rows): S is dense (memory c²,
/// updates O(c²) per row). Beyond it the contacts that pushed in the last solve come first,
/// then the others in key order; the rest keep the projection of the contact pass. (At 400,
/// the jelly-bowl pile with a material left 2,140 contacts to the projection in 30 steps and
/// a particle ended 6.5 mm too close to the bowl; at 1,000 none, `docs/scenes.md`.)
pub(crate) const MAX_CONTACTS: usize = 1000;

/// A particle within this distance (m, relative to 1 + |d|) of a plane after a contact pass
/// is a candidate for the next solve: the pass leaves a pushed particle exactly on it.
const ON_PLANE: Real = 1e-9;

/// Tags of a contact's second element: what the particle touches.
const TAG_PLANE: u32 = 0;
const TAG_COLLIDER: u32 = 1 << 30;
const TAG_PAIR: u32 = 2 << 30;
const TAG_MASK: u32 = 3 << 30;

/// Counters of the constrained solves (tests and benchmarks).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ConstraintStats {
    /// Constrained global solves.
    pub solves: u64,
    /// Primal–dual active set rounds over all solves.
    pub rounds: u64,
    /// Columns K_s⁻¹ e_i solved for.
    pub columns: u64,
    /// Pushing constraints of the last solve.
    pub active: usize,
    /// Largest number of rows (normal and tangent) of one solve.
    pub max_rows: usize,
    /// Candidates left to the projection because of [`MAX_CONTACTS`], over all solves.
    pub truncated: u64,
    /// Schur complements built and factored.
    pub factorizations: u64,
    /// Wall-clock seconds building and factoring them.
    pub schur_seconds: f64,
}

/// What a constrained contact pushes against.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum ContactWith {
    /// A plane (index in the world's planes).
    Plane(usize),
    /// A collider (index in the world's colliders).
    Collider(usize),
    /// Another particle (pairs between bodies and self-contact).
    Particle(usize),
}

/// The force of one constrained contact of the last solve.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ContactForce {
    /// The particle pushed.
    pub particle: usize,
    /// What pushes it; a pair's other particle takes −`force`.
    pub with: ContactWith,
    /// Force on `particle` (N): the normal push and the friction, sticking or sliding.
    pub force: Vec3,
}

/// The constraint state of the physical solver: candidates, cached columns, last multipliers.
#[derive(Clone, Default)]
pub(crate) struct ContactConstraints {
    /// (particle, tag | index) to try in the next solve, sorted.
    cand: Vec<Contact>,
    /// Pushing constraints of the last solve: (contact, μ).
    last: Vec<(Contact, Real)>,
    /// Forces of the pushing constraints of the last solve.
    forces: Vec<ContactForce>,
    /// This step's linearisation of each contact, made the first time it is a candidate.
    lin: BTreeMap<Contact, Lin>,
    /// Particle → row of the factor (u32::MAX: pinned); empty when stale.
    row_of: Vec<u32>,
    /// Particle → K_s⁻¹ e_row (one entry per row).
    cols: BTreeMap<u32, Vec<Real>>,
    /// The last Schur complement's rows and its Cholesky factor.
    schur: Option<Factor>,
    /// What the candidates refer to: (revision, particles, planes as bits, colliders).
    key: Option<(u64, usize, Vec<[u64; 4]>, usize)>,
    /// The last step used the constrained solve (so the contact pass hook has work).
    on: bool,
    pub stats: ConstraintStats,
}

impl ContactConstraints {
    /// The factor changed: its columns and row map are stale.
    pub(crate) fn invalidate(&mut self) {
        self.cols.clear();
        self.row_of.clear();
        self.schur = None;
    }

    fn structure_key(st: &State, contact: &ContactSolver) -> (u64, usize, Vec<[u64; 4]>, usize) {
        let planes = st
            .planes
            .iter()
            .map(|p| {
                [
                    p.normal.x.to_bits(),
                    p.normal.y.to_bits(),
                    p.normal.z.to_bits(),
                    p.offset.to_bits(),
                ]
            })
            .collect();
        (st.revision, st.len(), planes, contact.colliders().len())
    }

    /// At the start of a step: forget candidates of another structure, drop cached columns of
    /// particles no longer candidates (memory stays O(contacts × rows)).
    pub(crate) fn begin_step(&mut self, st: &State, contact: &ContactSolver, enabled: bool) {
        self.on = enabled
            && (!st.planes.is_empty() || !contact.colliders().is_empty() || contact.has_pairs())
            && st.len() < TAG_COLLIDER as usize;
        let key = Self::structure_key(st, contact);
        if self.key.as_ref() != Some(&key) {
            self.cand.clear();
            self.last.clear();
            self.forces.clear();
            self.schur = None;
            self.key = Some(key);
        }
        let mut keep: std::collections::BTreeSet<u32> = self.cand.iter().map(|c| c.0).collect();
        keep.extend(
            self.cand
                .iter()
                .filter(|c| c.1 & TAG_MASK == TAG_PAIR)
                .map(|c| c.1 & !TAG_MASK),
        );
        self.cols.retain(|i, _| keep.contains(i));
        self.lin.clear();
    }

    /// After a contact pass: the candidates of the next solve (what pushed in the last solve,
    /// the particles the pass left on a plane, the pairs and collider contacts it touched).
    pub(crate) fn after_contact_pass(&mut self, st: &State, contact: &ContactSolver) {
        let cons = self;
        if !cons.on {
            return;
        }
        let p = &st.particles;
        let planes = &st.planes;
        let masks = contact.round_colliders();
        let ncol = contact.colliders().len().min(64) as u32;
        let on: Vec<Contact> = (0..p.len())
            .into_par_iter()
            .with_min_len(PAR_MIN)
            .flat_map_iter(|i| {
                let pinned = p.pinned[i];
                let mask = masks.get(i).copied().unwrap_or(0);
                let on_plane = (0..planes.len() as u32).filter_map(move |k| {
                    (!pinned && on_plane(&planes[k as usize], p, i))
                        .then_some((i as u32, TAG_PLANE | k))
                });
                let on_collider = (0..ncol)
                    .filter(move |&k| !pinned && mask & (1 << k) != 0)
                    .map(move |k| (i as u32, TAG_COLLIDER | k));
                on_plane.chain(on_collider)
            })
            .collect();
        let mut cand: Vec<Contact> = cons.last.iter().map(|&(c, _)| c).collect();
        cand.extend(on);
        cand.extend(contact.round_pairs().map(|[i, j]| (i, TAG_PAIR | j)));
        cand.sort_unstable();
        cand.dedup();
        cons.cand = cand;
    }
}

impl ContactConstraints {
    /// Particles in contact after a contact pass: pushed by a constraint of the last solve
    /// (both particles of a pair), on a plane, or touched by the pass (a collider or a pair).
    pub(crate) fn touching(&self, st: &State, contact: &ContactSolver) -> Vec<bool> {
        let p = &st.particles;
        let planes = &st.planes;
        let masks = contact.round_colliders();
        let mut on: Vec<bool> = (0..p.len())
            .into_par_iter()
            .with_min_len(PAR_MIN)
            .map(|i| {
                masks.get(i).is_some_and(|&m| m != 0) || planes.iter().any(|pl| on_plane(pl, p, i))
            })
            .collect();
        for [i, j] in contact.round_pairs() {
            on[i as usize] = true;
            on[j as usize] = true;
        }
        for f in &self.forces {
            on[f.particle] = true;
            if let ContactWith::Particle(j) = f.with {
                on[j] = true;
            }
        }
        on
    }
}

/// Particle i rests on (or is inside) plane `pl`, its support distance included.
fn on_plane(pl: &Plane, p: &Particles, i: usize) -> bool {
    let d = pl.offset + support_distance(&pl.normal, &p.q[i], &p.radii[i], p.oriented[i]);
    pl.normal.dot(&p.x[i]) - d <= ON_PLANE * (1.0 + d.abs())
}

/// A contact: (particle, tag | plane, collider or second particle).
type Contact = (u32, u32);

/// A contact's linear rows: terms (particle, sign), normal n, offset d, the start-of-step
/// target of its tangent rows, static and kinetic friction.
type Lin = (Vec<(usize, Real)>, Vec3, Real, Vec3, Real, Real);

/// What a row of S depends on: its contact and kind, and its direction (re-linearised
/// contacts change it).
type SchurKey = (u32, u64, [u64; 3]);

/// One constraint of a solve: Σ_t w_t n·x_{p_t} ≥ d (normal) or = d (tangent).
struct Row {
    /// Particles and their signs (a pair: +1 for the first, −1 for the second).
    p: [(usize, Real); 2],
    /// Terms in use (1 or 2).
    np: usize,
    tag: Contact,
    /// Row direction: the contact normal, or a tangent (sticking friction).
    n: Vec3,
    d: Real,
    /// 0: normal row; 1, 2: tangent rows of the normal row `owner`.
    kind: u8,
    owner: usize,
    /// Coulomb coefficients: static (the cone of sticking), kinetic (the sliding force).
    mu_s: Real,
    mu_k: Real,
}

impl Row {
    #[inline]
    fn terms(&self) -> &[(usize, Real)] {
        &self.p[..self.np]
    }
}

/// Two unit tangents of a unit normal (a fixed construction: the same for every call).
fn tangents(n: &Vec3) -> (Vec3, Vec3) {
    let e = if n.x.abs() <= n.y.abs() && n.x.abs() <= n.z.abs() {
        Vec3::x()
    } else if n.y.abs() <= n.z.abs() {
        Vec3::y()
    } else {
        Vec3::z()
    };
    let t1 = n.cross(&e).normalize();
    (t1, n.cross(&t1))
}

/// The normal row of a candidate and the start-of-step targets of its tangent rows, from the
/// state at the start of the round; None when it is gone or both particles are pinned.
fn linearize(
    c: Contact,
    st: &State,
    xs: &[Vec3],
    contact: &ContactSolver,
    row_of: &[u32],
    friction: (Real, Real),
) -> Option<Lin> {
    let p = &st.particles;
    let i = c.0 as usize;
    let idx = (c.1 & !TAG_MASK) as usize;
    let free = |k: usize| row_of[k] != u32::MAX;
    let support = |k: usize, n: &Vec3| support_distance(n, &p.q[k], &p.radii[k], p.oriented[k]);
    match c.1 & TAG_MASK {
        TAG_PLANE => {
            let pl = st.planes.get(idx)?;
            if !free(i) {
                return None;
            }
            let d = pl.offset + support(i, &pl.normal);
            Some((
                vec![(i, 1.0)],
                pl.normal,
                d,
                xs[i],
                pl.friction,
                pl.friction,
            ))
        }
        TAG_COLLIDER => {
            let col = contact.colliders().get(idx)?;
            if !free(i) {
                return None;
            }
            let reach = if p.oriented[i] {
                p.radii[i].max()
            } else {
                p.radii[i].x
            };
            let (n, d, carried) =
                colliders::linear_row(col, &p.x[i], &xs[i], |n| support(i, n), reach)?;
            let mu = col.desc().friction;
            Some((vec![(i, 1.0)], n, d, carried, mu, mu))
        }
        _ => {
            // Pair: n·(x_i − x_j) ≥ s_i(n) + s_j(n), n the start-of-step centre line
            // ([`crate::contact::pairs`]).
            let j = idx;
            let d0 = xs[i] - xs[j];
            let dn = p.x[i] - p.x[j];
            let n = if d0.norm() > 0.0 {
                d0.normalize()
            } else if dn.norm() > 0.0 {
                dn.normalize()
            } else {
                return None;
            };
            let mut d = support(i, &n) + support(j, &n);
            let mut terms = Vec::with_capacity(2);
            for (k, w) in [(i, 1.0), (j, -1.0)] {
                if free(k) {
                    terms.push((k, w));
                } else {
                    d -= w * n.dot(&p.x[k]);
                }
            }
            if terms.is_empty() {
                return None;
            }
            // The tangent rows hold x_i − x_j at its start-of-step value.
            Some((terms, n, d, d0, friction.0, friction.1))
        }
    }
}

impl PhysSolver {
    /// Counters of the constrained solves since the solver was made.
    pub fn constraint_stats(&self) -> ConstraintStats {
        self.cons.stats
    }

    /// Forces of the constrained contacts of the last solve (empty where the contacts were
    /// projected), in the order of their contacts.
    pub fn contact_forces(&self) -> &[ContactForce] {
        &self.cons.forces
    }

    /// Turn the unconstrained solution in `x_new` into the constrained one (see the module
    /// docs); records the pushing constraints for friction and the next candidates.
    pub(crate) fn constrain_contacts(
        &mut self,
        st: &State,
        contact: &ContactSolver,
        friction: (Real, Real),
    ) {
        let cons = &mut self.cons;
        // The contacts that pushed in the last solve (of this step or the one before): first
        // when the set is bounded, active from the start (warm start of the active set).
        let pushed: std::collections::BTreeSet<Contact> = std::mem::take(&mut cons.last)
            .into_iter()
            .map(|(c, _)| c)
            .collect();
        cons.forces.clear();
        cons.stats.active = 0;
        if !cons.on || cons.cand.is_empty() {
            return;
        }
        let Some((_, solver)) = &self.solver else {
            return;
        };
        let Some(order) = solver.factor_order() else {
            return;
        };
        if cons.row_of.len() != st.len() {
            cons.row_of = vec![u32::MAX; st.len()];
            for (r, &i) in order.iter().enumerate() {
                cons.row_of[i as usize] = r as u32;
            }
        }
        let xs = &self.start.x;
        let p = &st.particles;
        // Linearise the new candidates at the start of their first round of the step, in
        // parallel: fixed rows for the step let S and its factor be reused from round to round.
        let new: Vec<(Contact, Option<Lin>)> = cons
            .cand
            .par_iter()
            .with_min_len(16)
            .filter(|c| !cons.lin.contains_key(c))
            .map(|&c| (c, linearize(c, st, xs, contact, &cons.row_of, friction)))
            .collect();
        for (c, l) in new {
            if let Some(l) = l {
                cons.lin.insert(c, l);
            }
        }
        let lin: Vec<Option<&Lin>> = cons.cand.iter().map(|c| cons.lin.get(c)).collect();
        let mut order_c: Vec<usize> = (0..cons.cand.len()).filter(|&k| lin[k].is_some()).collect();
        if order_c.len() > MAX_CONTACTS {
            order_c.sort_by_key(|&k| (!pushed.contains(&cons.cand[k]), k));
            cons.stats.truncated += (order_c.len() - MAX_CONTACTS) as u64;
            order_c.truncate(MAX_CONTACTS);
            order_c.sort_unstable();
        }
        let mut rows: Vec<Row> = Vec::new();
        for k in order_c {
            let c = cons.cand[k];
            let (terms, n, d, target, mu_s, mu_k) = lin[k].cloned().expect("filtered");
            let mut pt = [(0usize, 0.0); 2];
            pt[..terms.len()].copy_from_slice(&terms);
            let np = terms.len();
            let owner = rows.len();
            rows.push(Row {
                p: pt,
                np,
                tag: c,
                n,
                d,
                kind: 0,
                owner,
                mu_s,
                mu_k,
            });
            if mu_s > 0.0 {
                // Sticking: the tangential position (of the particle relative to the
                // collider's surface, or of the pair's difference) as at the start of the step.
                let (t1, t2) = tangents(&n);
                for (kind, t) in [(1u8, t1), (2u8, t2)] {
                    let mut dt = t.dot(&target);
                    if c.1 & TAG_MASK == TAG_PAIR {
                        // Pinned partners: their fixed part moves to the right-hand side.
                        for (q, w) in [(c.0 as usize, 1.0), ((c.1 & !TAG_MASK) as usize, -1.0)] {
                            if cons.row_of[q] == u32::MAX {
                                dt -= w * t.dot(&p.x[q]);
                            }
                        }
                    }
                    rows.push(Row {
                        p: pt,
                        np,
                        tag: c,
                        n: t,
                        d: dt,
                        kind,
                        owner,
                        mu_s,
                        mu_k,
                    });
                }
            }
        }
        if rows.is_empty() {
            return;
        }
        cons.stats.max_rows = cons.stats.max_rows.max(rows.len());
        // Missing columns, in one multi-right-hand-side solve.
        let mut missing: Vec<u32> = rows
            .iter()
            .flat_map(|r| r.terms().iter().map(|t| t.0 as u32))
            .filter(|i| !cons.cols.contains_key(i))
            .collect();
        missing.sort_unstable();
        missing.dedup();
        if !missing.is_empty() {
            let rr: Vec<usize> = missing
                .iter()
                .map(|&i| cons.row_of[i as usize] as usize)
                .collect();
            let Some(cols) = solver.unit_columns(&rr) else {
                return;
            };
            cons.stats.columns += cols.len() as u64;
            for (i, c) in missing.into_iter().zip(cols) {
                cons.cols.insert(i, c);
            }
        }
        let (row_of, cols) = (&cons.row_of, &cons.cols);
        let xu = &self.x_new;
        let m = rows.len();
        let col: Vec<[&[Real]; 2]> = rows
            .iter()
            .map(|r| {
                let c0 = cols[&(r.p[0].0 as u32)].as_slice();
                let c1 = if r.np > 1 {
                    cols[&(r.p[1].0 as u32)].as_slice()
                } else {
                    c0
                };
                [c0, c1]
            })
            .collect();
        // (C K⁻¹ Cᵀ)_ab = (n_a·n_b) Σ_s Σ_t w_s w_t (K_s⁻¹)_{p_s p_t}.
        let coupling = |a: usize, b: usize| -> Real {
            let mut s = 0.0;
            for &(pa, wa) in rows[a].terms() {
                let ra = row_of[pa] as usize;
                for (t, &(_, wb)) in rows[b].terms().iter().enumerate() {
                    s += wa * wb * col[b][t][ra];
                }
            }
            rows[a].n.dot(&rows[b].n) * s
        };
        let value = |b: &Row| -> Real { b.terms().iter().map(|&(q, w)| w * b.n.dot(&xu[q])).sum() };
        // Gap of row b after the update by the active rows' λ.
        let gap = |b: usize, act: &[usize], lam: &[Real]| -> Real {
            let mut g = value(&rows[b]) - rows[b].d;
            for (t, &a) in act.iter().enumerate() {
                g -= coupling(b, a) * lam[t];
            }
            g
        };
        // Start from the rows that pushed last and those the unconstrained solution violates.
        let mut active: Vec<bool> = rows
            .iter()
            .map(|r| {
                let b = &rows[r.owner];
                pushed.contains(&b.tag) || value(b) - b.d < -ON_PLANE * (1.0 + b.d.abs())
            })
            .collect();
        // Per sliding normal row: the sticking force (tangential part) it could not hold.
        let mut slide_dir = vec![Vec3::zeros(); m];
        let mut sliding = vec![false; m];
        let mut lam_of = vec![0.0; m];
        let mut lam: Vec<Real> = Vec::new();
        let mut act: Vec<usize>;
        let mut rounds = 0u64;
        let mut pdas = true;
        let key_of = |a: usize| -> SchurKey {
            let r = &rows[a];
            let n = [r.n.x.to_bits(), r.n.y.to_bits(), r.n.z.to_bits()];
            (r.tag.0, ((r.tag.1 as u64) << 2) | r.kind as u64, n)
        };
        let by_key: BTreeMap<SchurKey, usize> = (0..m).map(|a| (key_of(a), a)).collect();
        let mut fac = cons.schur.take().unwrap_or_default();
        if fac.updates > MAX_UPDATES {
            fac = Factor::default();
        }
        loop {
            rounds += 1;
            // The factor follows the active set: rows that left are deleted, rows that joined
            // appended (each O(c²)); a row dependent on the others is not taken.
            let t0 = std::time::Instant::now();
            for pos in (0..fac.keys.len()).rev() {
                if by_key.get(&fac.keys[pos]).is_none_or(|&a| !active[a]) {
                    fac.delete(pos);
                }
            }
            let mut have: Vec<bool> = vec![false; m];
            for k in &fac.keys {
                have[by_key[k]] = true;
            }
            let mut rows_f: Vec<usize> = fac.keys.iter().map(|k| by_key[k]).collect();
            for a in 0..m {
                if !active[a] || have[a] {
                    continue;
                }
                if rows[a].kind != 0 && !active[rows[a].owner] {
                    active[a] = false;
                    continue;
                }
                let v: Vec<Real> = rows_f.iter().map(|&b| coupling(a, b)).collect();
                if fac.append(key_of(a), &v, coupling(a, a)) {
                    rows_f.push(a);
                    cons.stats.factorizations += 1;
                } else {
                    active[a] = false;
                }
            }
            cons.stats.schur_seconds += t0.elapsed().as_secs_f64();
            act = rows_f;
            if act.is_empty() {
                lam.clear();
                break;
            }
            let mut r: Vec<Real> = act.iter().map(|&a| value(&rows[a]) - rows[a].d).collect();
            fac.solve(&mut r);
            lam = r;
            let mut changed = false;
            lam_of.fill(0.0);
            for (t, &a) in act.iter().enumerate() {
                lam_of[a] = lam[t];
            }
            for a in 0..m {
                let ow = rows[a].owner;
                if !active[a] {
                    continue;
                }
                if rows[a].kind == 0 {
                    if lam_of[a] >= 0.0 {
                        // μ = −λ ≤ 0: it would pull.
                        active[a] = false;
                        changed = true;
                    }
                } else if !active[ow] || lam_of[ow] >= 0.0 {
                    active[a] = false;
                    changed = true;
                } else if rows[a].kind == 1 {
                    // Coulomb cone: the sticking force may not exceed μ_s times the normal one;
                    // beyond it the contact slides for the rest of this solve.
                    let ft = lam_of[a].hypot(lam_of[a + 1]);
                    if ft > rows[a].mu_s * -lam_of[ow] {
                        active[a] = false;
                        active[a + 1] = false;
                        sliding[ow] = true;
                        slide_dir[ow] = lam_of[a] * rows[a].n + lam_of[a + 1] * rows[a + 1].n;
                        changed = true;
                    }
                }
            }
            if pdas {
                let join: Vec<usize> = (0..m)
                    .into_par_iter()
                    .with_min_len(16)
                    .filter(|&b| {
                        rows[b].kind == 0
                            && !active[b]
                            && gap(b, &act, &lam) < -ON_PLANE * (1.0 + rows[b].d.abs())
                    })
                    .collect();
                for b in join {
                    active[b] = true;
                    if !sliding[b] {
                        let mut t = b + 1;
                        while t < m && rows[t].owner == b && rows[t].kind != 0 {
                            active[t] = true;
                            t += 1;
                        }
                    }
                    changed = true;
                }
            }
            if !changed {
                break;
            }
            if rounds as usize >= MAX_PDAS {
                // From here on only drop pulling rows: the set shrinks, so this ends.
                pdas = false;
            }
            if rounds as usize >= 3 * MAX_PDAS {
                // Still pulling rows: leave them (the contact pass projects what remains).
                break;
            }
        }
        cons.schur = Some(fac);
        cons.stats.solves += 1;
        cons.stats.rounds += rounds;
        if act.is_empty() {
            return;
        }
        // Per contact (normal row): its force in λ units, normal and friction together.
        let mut contact_f: BTreeMap<usize, Vec3> = BTreeMap::new();
        for (&a, &l) in act.iter().zip(&lam) {
            *contact_f.entry(rows[a].owner).or_insert_with(Vec3::zeros) += l * rows[a].n;
        }
        // Kinetic friction of the sliding contacts: the sticking force they could not hold,
        // cut back to μ_k times the final normal force, as a known force. Tangential to its
        // contact, it moves no particle along the normal when all normals are parallel
        // (K = K_s ⊗ I₃); otherwise the contact pass corrects what it moves.
        for (&a, &l) in act.iter().zip(&lam) {
            if rows[a].kind == 0 && sliding[a] && l < 0.0 {
                let f = slide_dir[a];
                let norm = f.norm();
                if norm > 0.0 {
                    *contact_f.get_mut(&a).expect("normal row") += f * (rows[a].mu_k * -l / norm);
                }
            }
        }
        // x = x_u − Σ_p K_s⁻¹ e_p f_p over every free particle, one column per contact
        // particle, its forces summed in contact order.
        let mut force: BTreeMap<usize, (&[Real], Vec3)> = BTreeMap::new();
        for (&a, f) in &contact_f {
            for (t, &(q, w)) in rows[a].terms().iter().enumerate() {
                force.entry(q).or_insert((col[a][t], Vec3::zeros())).1 += w * f;
            }
        }
        let upd: Vec<(&[Real], Vec3)> = force.into_values().collect();
        self.x_new
            .par_iter_mut()
            .enumerate()
            .with_min_len(PAR_MIN)
            .for_each(|(j, x)| {
                let r = row_of[j];
                if r == u32::MAX {
                    return;
                }
                let mut dx = Vec3::zeros();
                for (col, v) in &upd {
                    dx += col[r as usize] * v;
                }
                *x -= dx;
            });
        for (&a, f) in &contact_f {
            let r = &rows[a];
            let with = match r.tag.1 & TAG_MASK {
                TAG_PLANE => ContactWith::Plane((r.tag.1 & !TAG_MASK) as usize),
                TAG_COLLIDER => ContactWith::Collider((r.tag.1 & !TAG_MASK) as usize),
                _ => ContactWith::Particle((r.tag.1 & !TAG_MASK) as usize),
            };
            cons.last.push((r.tag, -lam_of[a]));
            // μ = −λ: the force on the row's first particle along +n.
            cons.forces.push(ContactForce {
                particle: r.tag.0 as usize,
                with,
                force: -f,
            });
        }
        cons.stats.active = cons.last.len();
    }
}

/// Factor updates after which it is rebuilt from scratch (rounding of the updates).
const MAX_UPDATES: usize = 20_000;

/// The Cholesky factor L Lᵀ = S of the active rows' Schur complement, rows in the order they
/// joined, kept from round to round and step to step while the rows stay: a row that leaves
/// is deleted by a rank-one update of the rows after it, one that joins is appended by a
/// forward substitution (both O(c²), against O(c³) for a new factorisation).
#[derive(Clone, Default)]
struct Factor {
    /// Row u of L: its entries 0..=u.
    l: Vec<Vec<Real>>,
    keys: Vec<SchurKey>,
    updates: usize,
}

impl Factor {
    /// Append a row with couplings `v` to the rows present and diagonal `s`; false (and
    /// nothing changes) when it depends on them (pivot ≤ 1e-10 s).
    fn append(&mut self, key: SchurKey, v: &[Real], s: Real) -> bool {
        let mut y = v.to_vec();
        for u in 0..y.len() {
            let row = &self.l[u];
            let mut t = y[u];
            for k in 0..u {
                t -= row[k] * y[k];
            }
            y[u] = t / row[u];
        }
        let d = s - y.iter().map(|v| v * v).sum::<Real>();
        if d.is_nan() || d <= 1e-10 * s.abs() {
            return false;
        }
        y.push(d.sqrt());
        self.l.push(y);
        self.keys.push(key);
        self.updates += 1;
        true
    }

    /// Delete row and column `k`: the rows after it take the rank-one update l lᵀ of their
    /// block, l the deleted column.
    fn delete(&mut self, k: usize) {
        let c = self.l.len();
        self.l.remove(k);
        self.keys.remove(k);
        let mut x: Vec<Real> = (k..c - 1).map(|u| self.l[u].remove(k)).collect();
        for t in 0..x.len() {
            let u = k + t;
            let lu = self.l[u][u];
            let r = lu.hypot(x[t]);
            let (cs, sn) = (r / lu, x[t] / lu);
            self.l[u][u] = r;
            for (s, xs) in (t + 1..x.len()).zip(k + t + 1..c - 1) {
                let v = (self.l[xs][u] + sn * x[s]) / cs;
                x[s] = cs * x[s] - sn * v;
                self.l[xs][u] = v;
            }
        }
        self.updates += 1;
    }

    /// Solve L Lᵀ λ = r in place.
    fn solve(&self, r: &mut [Real]) {
        let c = r.len();
        for i in 0..c {
            let row = &self.l[i];
            let mut v = r[i];
            for k in 0..i {
                v -= row[k] * r[k];
            }
            r[i] = v / row[i];
        }
        for i in (0..c).rev() {
            let mut v = r[i];
            for (row, rk) in self.l[i + 1..c].iter().zip(&r[i + 1..c]) {
                v -= row[i] * rk;
            }
            r[i] = v / self.l[i][i];
        }
    }
}
