//! The Jacobi rounds of the membership loop, fused: two passes per round instead of three.
//!
//! Off the fused box-sum path ([`super::fused`]) a round of fast groups is three dependent
//! passes: the per-particle moment terms (from the current positions and orientations), the
//! per-group phase (each group's moment sums gathered over its members, its rotation and goal
//! map, [`super::simd`]) and the particle update (each particle's goal sums gathered over its
//! groups, its new position and orientation). A particle's moment terms depend on nothing but
//! its own new position and orientation, so where nothing runs between the rounds
//! ([`crate::contact::ContactSolver::is_idle`]: no contact, attachments, planes or colliders)
//! they can follow its update right away, block by block while the block is in L1, instead of
//! in a sweep of their own at the start of the next round. Likewise the prediction runs in the
//! first round's moment pass and the step's end (the velocities) in the last round's update. A
//! step of `iterations` rounds is then 2·iterations + 1 parallel loops instead of
//! 3·iterations + 2 (and the contact pass, a no-op when idle, is not called): fewer fork–joins,
//! each a synchronisation of every thread, and fewer sweeps over the positions.
//!
//! Every value is computed by the same functions from the same inputs as in the three passes
//! (`moment_terms` of the updated position and orientation, `predict_one`, `finish_one`), so
//! the results are the same bits for any thread count, fused or not (`tests/fused_rounds.rs`).
//! Particles of lattice bodies (the box-sum path outside the fused rounds) compute their
//! moment terms on the fly in their box sums, as in the three passes.

use super::{moment_terms, OpSolver, Update, UpdateChunk, NO_LATTICE, PAR_ALIGN};
use crate::math::{Mat3, Quat, Real, Vec3};
use crate::settings::Params;
use crate::state::{Packed, State};
use crate::step::{self, PAR_MIN};
use pulp::{Simd, WithSimd};
use rayon::prelude::*;

/// Particles per block of a fused pass: updated (or predicted), then their moment terms taken
/// while their positions and orientations are in L1.
const BLOCK: usize = 64;

/// What a particle's moment terms read besides its position and orientation.
struct MomentData<'a> {
    origin: &'a [Vec3],
    body: &'a [u32],
    lat: &'a [u32],
    weight: &'a [Real],
    oriented: &'a [bool],
    ell_on: &'a [bool],
    ell_basis: &'a [Mat3],
    y_rest: &'a [Vec3],
}

impl MomentData<'_> {
    /// The moment terms of particles `first..first + x.len()` (those off the box-sum path)
    /// into `pm`, from their positions `x` and orientations `q` (what
    /// `super::particle_moment` computes from the whole arrays).
    #[inline(always)]
    fn fill(&self, first: usize, x: &[Vec3], q: &[Quat], pm: &mut [Packed]) {
        for (j, out) in pm.iter_mut().enumerate() {
            let i = first + j;
            if self.lat[i] != NO_LATTICE {
                continue;
            }
            let ell = if self.oriented[i] && self.ell_on[i] {
                Some((&q[j], &self.ell_basis[i]))
            } else {
                None
            };
            let y = x[j] - self.origin[self.body[i] as usize];
            *out = moment_terms(self.weight[i], &y, &self.y_rest[i], ell);
        }
    }
}

/// What the step's end reads ([`crate::step::finish`]).
struct FinishData<'a> {
    xs: &'a [Vec3],
    qs: &'a [Quat],
    pin: &'a [bool],
    pin_v: &'a [Vec3],
    h: Real,
    damp: Real,
}

/// One work item of a fused round's update pass.
struct UpdateRun<'a, 'b> {
    u: &'b Update<'a>,
    first: usize,
    x: &'b mut [Vec3],
    q: &'b mut [Quat],
    /// The next round's moment terms into the slice, where given.
    next: Option<(&'b MomentData<'a>, &'b mut [Packed])>,
    /// The step's end (velocities v, ω), after the last round.
    finish: Option<(&'b FinishData<'a>, &'b mut [Vec3], &'b mut [Vec3])>,
}

impl WithSimd for UpdateRun<'_, '_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: Simd>(self, s: S) {
        let UpdateRun {
            u,
            first,
            x,
            q,
            mut next,
            mut finish,
        } = self;
        let n = x.len();
        let mut lo = 0;
        while lo < n {
            let hi = (lo + BLOCK).min(n);
            UpdateChunk {
                u,
                first: first + lo,
                x: &mut x[lo..hi],
                q: &mut q[lo..hi],
            }
            .with_simd(s);
            if let Some((m, pm)) = next.as_mut() {
                m.fill(first + lo, &x[lo..hi], &q[lo..hi], &mut pm[lo..hi]);
            }
            if let Some((f, v, w)) = finish.as_mut() {
                for j in lo..hi {
                    let i = first + j;
                    step::finish_one(
                        [&mut x[j], &mut v[j], &mut w[j]],
                        &q[j],
                        (&f.xs[i], &f.qs[i]),
                        f.pin[i],
                        &f.pin_v[i],
                        f.h,
                        f.damp,
                    );
                }
            }
            lo = hi;
        }
    }
}

/// What the prediction reads ([`crate::step::predict`]).
struct PredictData<'a> {
    omega: &'a [Vec3],
    pin: &'a [bool],
    ori: &'a [bool],
    pin_v: &'a [Vec3],
    h: Real,
    g: Vec3,
}

/// One work item of the prediction with the first round's moment terms.
struct PredictRun<'a, 'b> {
    d: &'b PredictData<'a>,
    m: &'b MomentData<'a>,
    first: usize,
    x: &'b mut [Vec3],
    v: &'b mut [Vec3],
    q: &'b mut [Quat],
    xs: &'b mut [Vec3],
    qs: &'b mut [Quat],
    pm: &'b mut [Packed],
}

impl WithSimd for PredictRun<'_, '_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: Simd>(self, _: S) {
        let PredictRun {
            d,
            m,
            first,
            x,
            v,
            q,
            xs,
            qs,
            pm,
        } = self;
        let n = x.len();
        let mut lo = 0;
        while lo < n {
            let hi = (lo + BLOCK).min(n);
            for j in lo..hi {
                let i = first + j;
                step::predict_one(
                    [&mut x[j], &mut v[j]],
                    &mut q[j],
                    (&mut xs[j], &mut qs[j]),
                    &d.omega[i],
                    [d.pin[i], d.ori[i]],
                    &d.pin_v[i],
                    d.h,
                    d.g,
                    step::Prediction::Explicit,
                );
            }
            if !pm.is_empty() {
                m.fill(first + lo, &x[lo..hi], &q[lo..hi], &mut pm[lo..hi]);
            }
            lo = hi;
        }
    }
}

/// `v` in chunks of `len`, or `count` empty slices where `on` is false.
fn chunks_or_empty<T>(v: &mut [T], len: usize, count: usize, on: bool) -> Vec<&mut [T]> {
    let mut out: Vec<&mut [T]> = if on {
        v.chunks_mut(len).collect()
    } else {
        Vec::new()
    };
    out.resize_with(count, || &mut []);
    out
}

impl OpSolver {
    /// Whether the structure can take the fused membership-loop rounds on the Jacobi solver
    /// (the caller checks that contact is idle): every group fast, a lane kernel, not the
    /// fused box-sum path, fusion allowed.
    pub(super) fn loop_fusable(&self, st: &State) -> bool {
        !self.no_fusion
            && !self.fused
            && self.kernel != super::Kernel::Scalar
            && std::env::var("OPSIM_FUSED").map_or(true, |v| v != "0")
            && st.groups.fast.iter().all(|&f| f)
    }

    /// A whole step's `iterations` Jacobi rounds on the fused membership loop (contact idle):
    /// the prediction with the first round's moment terms, then per round the per-group phase
    /// and the update with the next round's moment terms (the last round: the step's end).
    pub(super) fn loop_rounds(&mut self, st: &mut State, params: &Params) {
        for (b, o) in st.bodies.iter().zip(self.body_origin.iter_mut()) {
            *o = st.particles.x[b.start];
        }
        self.loop_predict(st, params);
        self.mark(0);
        for r in 0..params.iterations {
            // The lattice bodies' moment box sums (the membership loops' sums are gathered in
            // the per-group phase).
            self.fast_group_sums(st);
            self.mark(2);
            self.fast_group_maps(&mut st.groups);
            self.mark(3);
            self.lattice_goal_sums();
            self.mark(4);
            let last = r + 1 == params.iterations;
            self.loop_update(st, !last, last.then_some((params.dt, params.damping)));
            self.mark(5);
        }
        if params.iterations == 0 {
            // No round to carry the step's end.
            step::finish(&mut st.particles, &self.start, params.dt, params.damping);
        }
    }

    /// The prediction ([`crate::step::predict`], explicit) and the first round's moment terms.
    fn loop_predict(&mut self, st: &mut State, params: &Params) {
        let kernel = self.kernel;
        let p = &mut st.particles;
        let n = p.len();
        self.start.x.resize(n, Vec3::zeros());
        self.start.q.resize(n, Quat::identity());
        let d = PredictData {
            omega: &p.omega,
            pin: &p.pinned,
            ori: &p.oriented,
            pin_v: &p.pin_v,
            h: params.dt,
            g: params.gravity,
        };
        let m = MomentData {
            origin: &self.body_origin,
            body: &p.body,
            lat: &self.lat_particle,
            weight: &p.weight,
            oriented: &p.oriented,
            ell_on: &p.ell_on,
            ell_basis: &p.ell_basis,
            y_rest: &p.y_rest,
        };
        let len = self.work_items(n, PAR_MIN, PAR_ALIGN);
        let count = n.div_ceil(len);
        let pm = chunks_or_empty(&mut self.pm, len, count, !self.all_lattice);
        let (d, m) = (&d, &m);
        p.x.par_chunks_mut(len)
            .zip(p.v.par_chunks_mut(len))
            .zip(p.q.par_chunks_mut(len))
            .zip(
                self.start
                    .x
                    .par_chunks_mut(len)
                    .zip(self.start.q.par_chunks_mut(len)),
            )
            .zip(pm)
            .enumerate()
            .for_each(|(c, ((((x, v), q), (xs, qs)), pm))| {
                kernel.run(PredictRun {
                    d,
                    m,
                    first: c * len,
                    x,
                    v,
                    q,
                    xs,
                    qs,
                    pm,
                })
            });
    }

    /// The particle update, then (`next`) the next round's moment terms or (`finish`: step
    /// length and damping) the step's end.
    fn loop_update(&mut self, st: &mut State, next: bool, finish: Option<(Real, Real)>) {
        let kernel = self.kernel;
        let g = &st.groups;
        let p = &mut st.particles;
        let n = p.len();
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
            all_fast: true,
            interleave: !self.single_rows,
            fused: false,
        };
        let m = MomentData {
            origin: &self.body_origin,
            body: &p.body,
            lat: &self.lat_particle,
            weight: &p.weight,
            oriented: &p.oriented,
            ell_on: &p.ell_on,
            ell_basis: &p.ell_basis,
            y_rest: &p.y_rest,
        };
        let (h, damping) = finish.unwrap_or((1.0, 0.0));
        let f = FinishData {
            xs: &self.start.x,
            qs: &self.start.q,
            pin: &p.pinned,
            pin_v: &p.pin_v,
            h,
            damp: (1.0 - damping * h).max(0.0),
        };
        let len = self.work_items(n, PAR_MIN, PAR_ALIGN);
        let count = n.div_ceil(len);
        let with_pm = next && !self.all_lattice;
        let pm = chunks_or_empty(&mut self.pm, len, count, with_pm);
        let vs = chunks_or_empty(&mut p.v, len, count, finish.is_some());
        let ws = chunks_or_empty(&mut p.omega, len, count, finish.is_some());
        let (u, m, f) = (&u, &m, &f);
        p.x.par_chunks_mut(len)
            .zip(p.q.par_chunks_mut(len))
            .zip(pm)
            .zip(vs.into_par_iter().zip(ws))
            .enumerate()
            .for_each(|(c, (((x, q), pm), (v, w)))| {
                kernel.run(UpdateRun {
                    u,
                    first: c * len,
                    x,
                    q,
                    next: with_pm.then_some((m, pm)),
                    finish: finish.map(|_| (f, v, w)),
                })
            });
    }
}
