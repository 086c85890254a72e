//! Plane contacts as constraints of the direct global step (`docs/theory.md` §6.2).
//!
//! **Why.** Projecting after an unconstrained global solve (the contact pass alone) has the
//! wrong fixed point: every round the whole body falls by the solve's g h² and only the
//! particles inside a plane are pushed back, so a resting body ends each step sunk by ≈ g h²
//! times its stiffness-independent response (the command in `docs/scenes.md` on `main`: a
//! 1 MPa rubber sphere kept 57.9 % of its height at h = 1/60 s). The constrained minimiser of the step's quadratic model is what implicit Euler
//! with contact asks for.
//!
//! **Constrained solve.** With rotations fixed the global step minimises ½ xᵀKx − bᵀx with
//! K = K_s ⊗ I₃ (one scalar SPD matrix K_s for x, y, z, factored once: [`super::direct`]).
//! Active plane contacts are rows C_a x = n_aᵀ x_{i_a} ≥ d_a (d_a = plane offset + the
//! particle's support distance along n_a). The KKT system K x = b + Cᵀμ, C x = d is solved by
//! the Schur complement (Woodbury) update of the unconstrained solution x_u = K⁻¹b:
//!
//! ```text
//! x = x_u − K⁻¹Cᵀλ,   S λ = C x_u − d,   S_ab = (n_a·n_b) (K_s⁻¹)_{i_a i_b},   μ = −λ,
//! ```
//!
//! with the columns Y = K_s⁻¹ E_A (E_A: unit columns of the contact particles) from one
//! multi-right-hand-side solve with the existing factor, cached per particle until the factor
//! changes, and S (one row per normal or tangent, c rows) by dense Cholesky, its factor kept
//! while the active rows stay. **Active set:** a primal–dual active
//! set iteration ([HIK02]) on the candidates: a normal row stays while it pushes (μ > 0), a
//! candidate joins (with its tangent rows unless it slides) when the update leaves it inside
//! its plane; at most [`MAX_PDAS`] rounds,
//! then only pulling constraints are dropped until none is left. Candidates are the contacts
//! that pushed in the last solve and every particle a contact pass left on a plane; they carry
//! over to the next step, so its first round is constrained too.
//!
//! **Friction** (Coulomb, in the same solve). A contact on a plane of friction μ_f > 0 adds two
//! tangent rows t·x_i = t·x_i(start of step): sticking, no tangential displacement over the
//! step. When the sticking force |λ_t| exceeds μ_f times the normal force −λ_n, the contact
//! slides for the rest of the solve: its tangent rows leave and the force it could not hold,
//! cut back to the cone (μ_f times the final normal force, same direction), is applied as a
//! known force through the same columns. Tangential to its plane, it moves no particle along
//! any normal when the planes are parallel (K = K_s ⊗ I₃). The sliding direction is that of
//! the force sticking would have needed, not the exact cone projection (the cut is made once
//! per solve, not iterated to the frictional fixed point). The positional friction of the
//! contact pass ([`crate::collision::collide`]) removed only the last round's tangential push
//! of the touching particles — the next global solve forgot it — so a block on a slope of
//! tan θ = 0.3 < μ_f = 0.6 slid (tested in `tests/test_physical_contact.py`: it now sticks,
//! and at tan θ = 1 slides with a = g (sin θ − μ_f cos θ)).
//!
//! **Scope.** Planes only (particle pairs and colliders keep the projection), and only where
//! the global step is a factorisation (sparse Cholesky, band); the Jacobi and Gauss–Seidel
//! global steps and the two-level PCG path ([`super::multigrid`], above
//! [`super::AUTO_MIN_ROWS`] free particles) keep the projection. Every loop runs in a fixed
//! order, so results do not depend on the thread count.
//!
//! * [HIK02] Hintermüller, Ito, Kunisch. The primal-dual active set strategy as a semismooth
//!   Newton method. SIAM J. Optim. 13(3), 2002.
//! * [PD14] Bouaziz et al. Projective dynamics. SIGGRAPH 2014 (the constant global matrix).

use super::PhysSolver;
use crate::collision::support_distance;
use crate::math::{Real, Vec3};
use crate::state::State;
use crate::step::PAR_MIN;
use rayon::prelude::*;
use std::collections::BTreeMap;

/// Primal–dual active set rounds per global solve.
pub(crate) const MAX_PDAS: usize = 10;

/// A particle within this distance (m, relative to 1 + |d|) of a plane after a contact pass
/// is a candidate for the next solve: the pass leaves a pushed particle exactly on it.
const ON_PLANE: Real = 1e-9;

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
}

/// The constraint state of the physical solver: candidates, cached columns, last multipliers.
#[derive(Clone, Default)]
pub(crate) struct PlaneConstraints {
    /// (particle, plane) to try in the next solve, sorted.
    cand: Vec<(u32, u32)>,
    /// Pushing constraints of the last solve: (particle, plane, μ).
    last: Vec<(u32, u32, Real)>,
    /// Particle → row of the factor (u32::MAX: pinned); empty when stale.
    row_of: Vec<u32>,
    /// Particle → K_s⁻¹ e_row (one entry per row).
    cols: BTreeMap<u32, Vec<Real>>,
    /// The last Schur complement's rows (particle, plane) and its Cholesky factor.
    schur: Option<(Vec<Contact>, Vec<Real>)>,
    /// What the candidates refer to: (revision, particles, planes as bits).
    key: Option<(u64, usize, Vec<[u64; 4]>)>,
    /// The last step used the constrained solve (so the contact pass hook has work).
    on: bool,
    pub stats: ConstraintStats,
}

impl PlaneConstraints {
    /// The factor changed: its columns and row map are stale.
    pub(crate) fn invalidate(&mut self) {
        self.cols.clear();
        self.row_of.clear();
        self.schur = None;
    }

    fn plane_key(st: &State) -> (u64, usize, Vec<[u64; 4]>) {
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
        (st.revision, st.len(), planes)
    }

    /// At the start of a step: forget candidates of another structure, drop cached columns of
    /// particles no longer candidates (memory stays O(contacts × rows)).
    pub(crate) fn begin_step(&mut self, st: &State, enabled: bool) {
        self.on = enabled && !st.planes.is_empty();
        let key = Self::plane_key(st);
        if self.key.as_ref() != Some(&key) {
            self.cand.clear();
            self.last.clear();
            self.schur = None;
            self.key = Some(key);
        }
        let keep: std::collections::BTreeSet<u32> = self.cand.iter().map(|c| c.0).collect();
        self.cols.retain(|i, _| keep.contains(i));
    }

    /// After a contact pass: the candidates of the next solve.
    pub(crate) fn after_contact_pass(&mut self, st: &State) {
        let cons = self;
        if !cons.on {
            return;
        }
        let p = &st.particles;
        let planes = &st.planes;
        let on: Vec<Contact> = (0..p.len())
            .into_par_iter()
            .with_min_len(PAR_MIN)
            .flat_map_iter(|i| {
                let pinned = p.pinned[i];
                (0..planes.len() as u32).filter_map(move |k| {
                    let pl = &planes[k as usize];
                    if pinned {
                        return None;
                    }
                    let ext = support_distance(&pl.normal, &p.q[i], &p.radii[i], p.oriented[i]);
                    let d = pl.offset + ext;
                    (pl.normal.dot(&p.x[i]) - d <= ON_PLANE * (1.0 + d.abs()))
                        .then_some((i as u32, k))
                })
            })
            .collect();
        let mut cand: Vec<Contact> = cons.last.iter().map(|&(i, k, _)| (i, k)).collect();
        cand.extend(on);
        cand.sort_unstable();
        cand.dedup();
        cons.cand = cand;
    }
}

/// A contact: (particle, plane).
type Contact = (u32, u32);

/// One constraint of a solve.
struct Row {
    i: usize,
    plane: u32,
    /// Row direction: the plane normal, or a tangent (sticking friction).
    n: Vec3,
    d: Real,
    /// 0: normal row; 1, 2: tangent rows of the normal row `owner`.
    kind: u8,
    owner: usize,
    /// Coulomb coefficient of the plane.
    mu: Real,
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

impl PhysSolver {
    /// Counters of the constrained solves since the solver was made.
    pub fn constraint_stats(&self) -> ConstraintStats {
        self.cons.stats
    }

    /// Turn the unconstrained solution in `x_new` into the constrained one (see the module
    /// docs); records the pushing constraints for friction and the next candidates.
    pub(crate) fn constrain_planes(&mut self, st: &State) {
        let cons = &mut self.cons;
        cons.last.clear();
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
        let p = &st.particles;
        if cons.row_of.len() != st.len() {
            cons.row_of = vec![u32::MAX; st.len()];
            for (r, &i) in order.iter().enumerate() {
                cons.row_of[i as usize] = r as u32;
            }
        }
        let xs = &self.start.x;
        let mut rows: Vec<Row> = Vec::new();
        for &(i, k) in cons
            .cand
            .iter()
            .filter(|&&(i, _)| cons.row_of[i as usize] != u32::MAX)
        {
            let (i, pl) = (i as usize, &st.planes[k as usize]);
            let ext = support_distance(&pl.normal, &p.q[i], &p.radii[i], p.oriented[i]);
            let owner = rows.len();
            rows.push(Row {
                i,
                plane: k,
                n: pl.normal,
                d: pl.offset + ext,
                kind: 0,
                owner,
                mu: pl.friction,
            });
            if pl.friction > 0.0 {
                // Sticking: no tangential displacement over the step.
                let (t1, t2) = tangents(&pl.normal);
                for (kind, t) in [(1u8, t1), (2u8, t2)] {
                    rows.push(Row {
                        i,
                        plane: k,
                        n: t,
                        d: t.dot(&xs[i]),
                        kind,
                        owner,
                        mu: pl.friction,
                    });
                }
            }
        }
        if rows.is_empty() {
            return;
        }
        // Missing columns, in one multi-right-hand-side solve.
        let mut missing: Vec<u32> = rows
            .iter()
            .map(|r| r.i as u32)
            .filter(|i| !cons.cols.contains_key(i))
            .collect();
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
        let col: Vec<&[Real]> = rows
            .iter()
            .map(|r| cols[&(r.i as u32)].as_slice())
            .collect();
        // Gap of row b after the update by the active rows' λ.
        let gap = |b: &Row, act: &[usize], lam: &[Real]| -> Real {
            let mut x = xu[b.i];
            for (t, &a) in act.iter().enumerate() {
                x -= col[a][row_of[b.i] as usize] * lam[t] * rows[a].n;
            }
            b.n.dot(&x) - b.d
        };
        let mut active = vec![true; m];
        let mut sliding = vec![false; m];
        // Per sliding normal row: the sticking force (tangential part) it could not hold.
        let mut slide_dir = vec![Vec3::zeros(); m];
        let mut lam_of = vec![0.0; m];
        let mut lam: Vec<Real> = Vec::new();
        let mut act: Vec<usize>;
        let mut rounds = 0u64;
        let mut pdas = true;
        loop {
            rounds += 1;
            act = (0..m).filter(|&a| active[a]).collect();
            if act.is_empty() {
                lam.clear();
                break;
            }
            let c = act.len();
            let mut r: Vec<Real> = act
                .iter()
                .map(|&a| rows[a].n.dot(&xu[rows[a].i]) - rows[a].d)
                .collect();
            // S depends on the active rows only (and the factor): a resting body reuses its
            // Cholesky factor round after round.
            let key: Vec<Contact> = act
                .iter()
                .map(|&a| (rows[a].i as u32, 4 * rows[a].plane + rows[a].kind as u32))
                .collect();
            if cons.schur.as_ref().is_none_or(|(k, _)| *k != key) {
                // S_uv = (n_a·n_b)(K_s⁻¹)_{i_a i_b}.
                let mut sm = vec![0.0; c * c];
                for (u, &a) in act.iter().enumerate() {
                    let ra = row_of[rows[a].i] as usize;
                    for (v, &b) in act.iter().enumerate().take(u + 1) {
                        sm[u * c + v] = rows[a].n.dot(&rows[b].n) * col[b][ra];
                    }
                }
                if let Err(bad) = cholesky_factor(&mut sm, c) {
                    // Dependent rows (one particle on parallel planes): drop one.
                    active[act[bad]] = false;
                    continue;
                }
                cons.schur = Some((key, sm));
            }
            let (_, l) = cons.schur.as_ref().expect("set above");
            cholesky_apply(l, &mut r, c);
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
                    // Coulomb cone: the sticking force may not exceed μ_f times the normal one;
                    // beyond it the contact slides for the rest of this solve.
                    let ft = lam_of[a].hypot(lam_of[a + 1]);
                    if ft > rows[a].mu * -lam_of[ow] {
                        active[a] = false;
                        active[a + 1] = false;
                        sliding[ow] = true;
                        slide_dir[ow] = lam_of[a] * rows[a].n + lam_of[a + 1] * rows[a + 1].n;
                        changed = true;
                    }
                }
            }
            if pdas {
                for b in 0..m {
                    if rows[b].kind == 0
                        && !active[b]
                        && gap(&rows[b], &act, &lam) < -ON_PLANE * (1.0 + rows[b].d.abs())
                    {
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
            }
            if !changed {
                break;
            }
            if rounds as usize >= MAX_PDAS {
                // From here on only drop pulling rows: the set shrinks, so this ends.
                pdas = false;
            }
        }
        cons.stats.solves += 1;
        cons.stats.rounds += rounds;
        if act.is_empty() {
            return;
        }
        // x = x_u − Σ_a K_s⁻¹ e_{i_a} n_a λ_a, every free particle, rows in a fixed order.
        // One force per contact particle (its normal and tangent rows together), summed in row
        // order, so that the update below runs over one column per particle.
        let mut force: BTreeMap<usize, (usize, Vec3)> = BTreeMap::new();
        for (&a, &l) in act.iter().zip(&lam) {
            force.entry(rows[a].i).or_insert((a, Vec3::zeros())).1 += l * rows[a].n;
        }
        // Kinetic friction of the sliding contacts: the sticking force they could not hold,
        // cut back to the cone, μ_f times the final normal force, as a known force. Tangential
        // to its plane, it moves no particle along the normal when all planes are parallel
        // (K = K_s ⊗ I₃); otherwise the contact pass corrects what it moves.
        for (&a, &l) in act.iter().zip(&lam) {
            if rows[a].kind == 0 && sliding[a] && l < 0.0 {
                let f = slide_dir[a];
                let norm = f.norm();
                if norm > 0.0 {
                    force.entry(rows[a].i).or_insert((a, Vec3::zeros())).1 +=
                        f * (rows[a].mu * -l / norm);
                }
            }
        }
        let upd: Vec<(&[Real], Vec3)> = force.values().map(|&(a, f)| (col[a], f)).collect();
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
        for (&a, &l) in act.iter().zip(&lam) {
            if rows[a].kind == 0 {
                cons.last.push((rows[a].i as u32, rows[a].plane, -l));
            }
        }
        cons.stats.active = cons.last.len();
    }
}

/// Cholesky factor L of S in place (c × c, row-major, lower triangle read and written);
/// Err(row) at a pivot that is not positive relative to its diagonal (dependent constraints).
fn cholesky_factor(s: &mut [Real], c: usize) -> Result<(), usize> {
    for j in 0..c {
        let diag = s[j * c + j];
        let mut d = diag;
        for k in 0..j {
            d -= s[j * c + k] * s[j * c + k];
        }
        if d.is_nan() || d <= 1e-10 * diag.abs() {
            return Err(j);
        }
        let d = d.sqrt();
        s[j * c + j] = d;
        for i in j + 1..c {
            let mut v = s[i * c + j];
            for k in 0..j {
                v -= s[i * c + k] * s[j * c + k];
            }
            s[i * c + j] = v / d;
        }
    }
    Ok(())
}

/// Solve L Lᵀ λ = r in place with the factor of [`cholesky_factor`].
fn cholesky_apply(l: &[Real], r: &mut [Real], c: usize) {
    for i in 0..c {
        let mut v = r[i];
        for k in 0..i {
            v -= l[i * c + k] * r[k];
        }
        r[i] = v / l[i * c + i];
    }
    for i in (0..c).rev() {
        let mut v = r[i];
        for k in i + 1..c {
            v -= l[k * c + i] * r[k];
        }
        r[i] = v / l[i * c + i];
    }
}
