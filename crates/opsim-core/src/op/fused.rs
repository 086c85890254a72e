//! The Jacobi rounds of the box-sum path, fused slab by slab: two passes over the body per
//! round instead of four.
//!
//! A round on a lattice body ([`super::lattice`]) is four dependent passes: the moment sums
//! (per-particle moment terms, box sums along axes 2 and 1 per slab i₀ into `b`), the per-group
//! phase (each group's box sum finished along axis 0, its rotation and goal map), the goal sums
//! (the maps' box sums along axes 2 and 1) and the particle update (their last pass along axis
//! 0, the new position and orientation). Only the axis-0 passes read neighbouring slabs; the
//! axes-2-and-1 passes of slab i₀ read slab i₀ alone. So a slab's goal sums can follow its
//! groups' maps right away (while they are in cache), and the next round's moment sums of a slab
//! can follow its particles' update: a round is
//!
//! * pass A, per slab: the per-group phase of its groups, then their goal sums (into `g`, while
//!   `b` holds the moment sums that the per-group phase reads);
//! * pass B, per slab: the particle update of its particles (reading `g` of the slab and its
//!   neighbours), then the next round's moment sums of the slab (into `b`).
//!
//! Two fork–joins per round instead of four, and the maps, positions and orientations are read
//! again while they are still in cache instead of in a pass of their own. Every value is
//! computed by the same code in the same order as the four passes (the per-group lanes are
//! independent of which groups share a batch, [`super::simd`]), so the results are the same bits
//! for any thread count, with fusion or without (`tests/fused_rounds.rs`). On one thread this
//! measured no faster (the passes are bound by their arithmetic, and the 27 000-particle arrays
//! stay in L3); what it saves is the fork–joins and sweeps of a multi-threaded step
//! (`docs/engine.md`, *Fused rounds*).
//!
//! Pass B takes the next round's moment sums only where nothing runs between the rounds
//! ([`crate::contact::ContactSolver::is_idle`]: no contact, attachments, planes or colliders);
//! then the prediction also runs in the first round's moment pass and the step's end (the
//! velocities) in the last round's pass B. Otherwise contact runs after pass B as in the four
//! passes and the next round starts with the moment pass.
//!
//! The fused path needs every body on the box-sum path with each slab's particles consecutive
//! (a full lattice, or a partial one in lattice order), all groups fast, a lane kernel and the
//! Jacobi solver; everything else takes the four passes.

use super::lattice::{slab, SiteValue};
use super::{moment_terms, simd, OpSolver, Update, UpdateChunk};
use crate::contact::ContactSolver;
use crate::math::{Quat, Real, Vec3};
use crate::settings::Params;
use crate::state::{Packed, State};
use crate::step::work_item_len;
use pulp::{Simd, WithSimd};
use rayon::prelude::*;

/// `v` split into consecutive pieces of the given lengths (which sum to at most `v.len()`).
fn split_runs<T>(mut v: &mut [T], lens: impl Iterator<Item = usize>) -> Vec<&mut [T]> {
    let mut out = Vec::new();
    for n in lens {
        let (a, b) = std::mem::take(&mut v).split_at_mut(n);
        out.push(a);
        v = b;
    }
    out
}

/// The runs of slabs of a body of `n0` slabs, as work items ([`work_item_len`]).
fn slab_runs(n0: usize) -> Vec<(usize, usize)> {
    let slabs = work_item_len(n0, 1, 1);
    (0..n0.div_ceil(slabs))
        .map(|c| (c * slabs, ((c + 1) * slabs).min(n0)))
        .collect()
}

/// A run's group maps, as the goal sums' site values (local index l: group `first + j` of
/// the run's slice).
struct RunMaps<'a> {
    fm: &'a [Packed],
    first: usize,
}

impl SiteValue for RunMaps<'_> {
    #[inline(always)]
    fn value(&self, l: usize) -> Packed {
        self.fm[l - self.first]
    }

    #[inline(always)]
    fn fill(&self, first: usize, out: &mut [Packed]) {
        let s = first - self.first;
        out.copy_from_slice(&self.fm[s..s + out.len()]);
    }

    #[inline(always)]
    fn stored(&self, first: usize, len: usize) -> Option<&[Packed]> {
        let s = first - self.first;
        Some(&self.fm[s..s + len])
    }
}

/// A run's particle moment terms from its just-updated positions and orientations (what
/// `super::Moments` computes from the whole arrays).
struct RunMoments<'a> {
    x: &'a [Vec3],
    q: &'a [Quat],
    /// Local index of the run's first particle.
    first: usize,
    /// The body's first particle.
    start: usize,
    origin: Vec3,
    weight: &'a [Real],
    oriented: &'a [bool],
    ell_on: &'a [bool],
    ell_basis: &'a [crate::math::Mat3],
    y_rest: &'a [Vec3],
}

impl SiteValue for RunMoments<'_> {
    #[inline(always)]
    fn value(&self, l: usize) -> Packed {
        let (i, j) = (self.start + l, l - self.first);
        let ell = if self.oriented[i] && self.ell_on[i] {
            Some((&self.q[j], &self.ell_basis[i]))
        } else {
            None
        };
        moment_terms(
            self.weight[i],
            &(self.x[j] - self.origin),
            &self.y_rest[i],
            ell,
        )
    }
}

/// Pass A on one run of slabs.
struct MapsRun<'a, 'b> {
    data: &'b simd::GroupData<'a>,
    lb: &'b super::LatticeBody,
    slabs: (usize, usize),
    fm: &'b mut [Packed],
    rot: &'b mut [Quat],
    a: &'b mut [Packed],
    g: &'b mut [Packed],
}

impl WithSimd for MapsRun<'_, '_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: Simd>(self, s: S) {
        let MapsRun {
            data,
            lb,
            slabs: (s_first, s_end),
            fm,
            rot,
            a,
            g,
        } = self;
        let [_, n1, n2] = lb.dims;
        let s0 = n1 * n2;
        let sf = lb
            .slab_first
            .as_deref()
            .expect("fused path: consecutive slabs");
        let p0 = sf[s_first];
        let at = lb.site_particles();
        let mut row = vec![[0.0; 12]; n2];
        for j in s_first..s_end {
            let (lo, hi) = (sf[j] - p0, sf[j + 1] - p0);
            simd::Chunk {
                data,
                k0: lb.group_start + sf[j],
                fm: &mut fm[lo..hi],
                rot: &mut rot[lo..hi],
            }
            .with_simd(s);
            let v = RunMaps { fm, first: p0 };
            let o = (j - s_first) * s0;
            slab(
                &v,
                at,
                [j * s0, n1, n2],
                &mut row,
                &mut a[o..o + s0],
                &mut g[o..o + s0],
            );
        }
    }
}

/// What pass B's moment sums read besides the run's positions and orientations.
struct MomentData<'a> {
    origin: Vec3,
    weight: &'a [Real],
    oriented: &'a [bool],
    ell_on: &'a [bool],
    ell_basis: &'a [crate::math::Mat3],
    y_rest: &'a [Vec3],
}

/// Pass B on one run of slabs.
struct UpdateRun<'a, 'b> {
    u: &'b Update<'a>,
    lb: &'b super::LatticeBody,
    slabs: (usize, usize),
    x: &'b mut [Vec3],
    q: &'b mut [Quat],
    /// The next round's moment sums into (a, b), where given.
    next: Option<(&'b MomentData<'a>, &'b mut [Packed], &'b mut [Packed])>,
    /// The step's end (velocities v, ω of the run's particles), after the last round.
    finish: Option<(&'b FinishData<'a>, &'b mut [Vec3], &'b mut [Vec3])>,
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

impl WithSimd for UpdateRun<'_, '_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: Simd>(self, s: S) {
        let UpdateRun {
            u,
            lb,
            slabs: (s_first, s_end),
            x,
            q,
            mut next,
            mut finish,
        } = self;
        let [_, n1, n2] = lb.dims;
        let s0 = n1 * n2;
        let sf = lb
            .slab_first
            .as_deref()
            .expect("fused path: consecutive slabs");
        let p0 = sf[s_first];
        let at = lb.site_particles();
        let mut row = vec![[0.0; 12]; if next.is_some() { n2 } else { 0 }];
        for j in s_first..s_end {
            let (lo, hi) = (sf[j] - p0, sf[j + 1] - p0);
            UpdateChunk {
                u,
                first: lb.start + sf[j],
                x: &mut x[lo..hi],
                q: &mut q[lo..hi],
            }
            .with_simd(s);
            if let Some((f, v, w)) = finish.as_mut() {
                for l in lo..hi {
                    let i = lb.start + p0 + l;
                    crate::step::finish_one(
                        [&mut x[l], &mut v[l], &mut w[l]],
                        &q[l],
                        (&f.xs[i], &f.qs[i]),
                        f.pin[i],
                        &f.pin_v[i],
                        f.h,
                        f.damp,
                    );
                }
            }
            if let Some((m, a, b)) = next.as_mut() {
                let v = RunMoments {
                    x,
                    q,
                    first: p0,
                    start: lb.start,
                    origin: m.origin,
                    weight: m.weight,
                    oriented: m.oriented,
                    ell_on: m.ell_on,
                    ell_basis: m.ell_basis,
                    y_rest: m.y_rest,
                };
                let o = (j - s_first) * s0;
                slab(
                    &v,
                    at,
                    [j * s0, n1, n2],
                    &mut row,
                    &mut a[o..o + s0],
                    &mut b[o..o + s0],
                );
            }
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

/// The prediction and the first round's moment sums on one run of slabs.
struct PredictRun<'a, 'b> {
    d: &'b PredictData<'a>,
    m: &'b MomentData<'a>,
    lb: &'b super::LatticeBody,
    slabs: (usize, usize),
    x: &'b mut [Vec3],
    v: &'b mut [Vec3],
    q: &'b mut [Quat],
    xs: &'b mut [Vec3],
    qs: &'b mut [Quat],
    a: &'b mut [Packed],
    b: &'b mut [Packed],
}

impl WithSimd for PredictRun<'_, '_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: Simd>(self, _: S) {
        let PredictRun {
            d,
            m,
            lb,
            slabs: (s_first, s_end),
            x,
            v,
            q,
            xs,
            qs,
            a,
            b,
        } = self;
        let [_, n1, n2] = lb.dims;
        let s0 = n1 * n2;
        let sf = lb
            .slab_first
            .as_deref()
            .expect("fused path: consecutive slabs");
        let p0 = sf[s_first];
        let at = lb.site_particles();
        let mut row = vec![[0.0; 12]; n2];
        for j in s_first..s_end {
            for l in sf[j] - p0..sf[j + 1] - p0 {
                let i = lb.start + p0 + l;
                crate::step::predict_one(
                    [&mut x[l], &mut v[l]],
                    &mut q[l],
                    (&mut xs[l], &mut qs[l]),
                    &d.omega[i],
                    [d.pin[i], d.ori[i]],
                    &d.pin_v[i],
                    d.h,
                    d.g,
                    crate::step::Prediction::Explicit,
                );
            }
            let val = RunMoments {
                x,
                q,
                first: p0,
                start: lb.start,
                origin: m.origin,
                weight: m.weight,
                oriented: m.oriented,
                ell_on: m.ell_on,
                ell_basis: m.ell_basis,
                y_rest: m.y_rest,
            };
            let o = (j - s_first) * s0;
            slab(
                &val,
                at,
                [j * s0, n1, n2],
                &mut row,
                &mut a[o..o + s0],
                &mut b[o..o + s0],
            );
        }
    }
}

impl OpSolver {
    /// Whether the state can take the fused rounds (see the module docs; the solver and the
    /// kernel are checked by the caller).
    pub(super) fn fusable(&self, st: &State) -> bool {
        !self.no_fusion
            && std::env::var("OPSIM_FUSED").map_or(true, |v| v != "0")
            && self.all_lattice
            && st.groups.fast.iter().all(|&f| f)
            && self.lat_group.iter().all(|&l| l != super::NO_LATTICE)
            && self.lattices.iter().all(|lb| lb.slab_first.is_some())
    }

    /// The `iterations` Jacobi rounds of a step on the fused path, with contact after each
    /// round unless it is `idle`; when it is, the prediction is fused with the first round's
    /// moment sums and the step's end (velocities) with the last round's update, and the
    /// caller does neither (else the caller predicts before and finishes after).
    pub(super) fn fused_rounds(
        &mut self,
        st: &mut State,
        params: &Params,
        contact: &mut ContactSolver,
        idle: bool,
    ) {
        let mut have_moments = false;
        if idle {
            self.fused_predict(st, params);
            have_moments = true;
        }
        for r in 0..params.iterations {
            self.mark(0);
            if !have_moments {
                self.fast_group_sums(st);
            }
            self.mark(2);
            self.fused_maps(st);
            self.mark(3);
            let last = r + 1 == params.iterations;
            let next = idle && !last;
            let finish = (idle && last).then_some((params.dt, params.damping));
            self.fused_update(st, next, finish);
            have_moments = next;
            self.mark(5);
            if !idle {
                contact.project(st, &self.start, params);
                self.mark(6);
            }
        }
        if idle && params.iterations == 0 {
            // No round to carry the step's end.
            crate::step::finish(&mut st.particles, &self.start, params.dt, params.damping);
        }
    }

    /// The prediction ([`crate::step::predict`], explicit) and the first round's moment sums,
    /// slab by slab; the bodies' origins from the start of the step.
    fn fused_predict(&mut self, st: &mut State, params: &Params) {
        let kernel = self.kernel;
        let p = &mut st.particles;
        let n = p.len();
        self.start.x.resize(n, Vec3::zeros());
        self.start.q.resize(n, Quat::identity());
        for (b, o) in st.bodies.iter().zip(self.body_origin.iter_mut()) {
            *o = p.x[b.start];
        }
        let d = PredictData {
            omega: &p.omega,
            pin: &p.pinned,
            ori: &p.oriented,
            pin_v: &p.pin_v,
            h: params.dt,
            g: params.gravity,
        };
        let mut scratch: Vec<(Vec<Packed>, Vec<Packed>)> = self
            .lattices
            .iter_mut()
            .map(|lb| (std::mem::take(&mut lb.a), std::mem::take(&mut lb.b)))
            .collect();
        for (lb, (a, b)) in self.lattices.iter().zip(scratch.iter_mut()) {
            let sf = lb
                .slab_first
                .as_deref()
                .expect("fused path: consecutive slabs");
            let [n0, n1, n2] = lb.dims;
            let s0 = n1 * n2;
            let runs = slab_runs(n0);
            let len = (runs[0].1 - runs[0].0) * s0;
            let pr = lb.start..lb.start + sf[n0];
            let lens = || runs.iter().map(|&(s, e)| sf[e] - sf[s]);
            let xs = split_runs(&mut p.x[pr.clone()], lens());
            let vs = split_runs(&mut p.v[pr.clone()], lens());
            let qs = split_runs(&mut p.q[pr.clone()], lens());
            let sx = split_runs(&mut self.start.x[pr.clone()], lens());
            let sq = split_runs(&mut self.start.q[pr], lens());
            let m = MomentData {
                origin: self.body_origin[p.body[lb.start] as usize],
                weight: &p.weight,
                oriented: &p.oriented,
                ell_on: &p.ell_on,
                ell_basis: &p.ell_basis,
                y_rest: &p.y_rest,
            };
            let (d, m) = (&d, &m);
            xs.into_par_iter()
                .zip(vs)
                .zip(qs)
                .zip(sx.into_par_iter().zip(sq))
                .zip(a.par_chunks_mut(len).zip(b.par_chunks_mut(len)))
                .zip(runs.par_iter())
                .for_each(|(((((x, v), q), (xs, qs)), (a, b)), &slabs)| {
                    kernel.run(PredictRun {
                        d,
                        m,
                        lb,
                        slabs,
                        x,
                        v,
                        q,
                        xs,
                        qs,
                        a,
                        b,
                    })
                });
        }
        for (lb, (a, b)) in self.lattices.iter_mut().zip(scratch) {
            lb.a = a;
            lb.b = b;
        }
    }

    /// Pass A: every group's rotation and fast map, then the goal sums, slab by slab.
    fn fused_maps(&mut self, st: &mut State) {
        let kernel = self.kernel;
        // The goal sums' scratch out of the bodies, so that the per-group phase reads their
        // moment sums (`b`) while the runs write these.
        let mut scratch: Vec<(Vec<Packed>, Vec<Packed>)> = self
            .lattices
            .iter_mut()
            .map(|lb| {
                let n = lb.site_count();
                let mut g = std::mem::take(&mut lb.g);
                g.resize(n, [0.0; 12]);
                (std::mem::take(&mut lb.a), g)
            })
            .collect();
        let g = &mut st.groups;
        let data = simd::GroupData {
            lanes: &self.group_lanes,
            offsets: &g.offsets,
            members: &g.members,
            pm: &self.pm,
            rows: !self.single_rows,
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
        for (lb, (a, gs)) in self.lattices.iter().zip(scratch.iter_mut()) {
            let sf = lb
                .slab_first
                .as_deref()
                .expect("fused path: consecutive slabs");
            let [n0, n1, n2] = lb.dims;
            let s0 = n1 * n2;
            let runs = slab_runs(n0);
            let len = (runs[0].1 - runs[0].0) * s0;
            let gr = lb.group_start..lb.group_start + sf[n0];
            let lens = || runs.iter().map(|&(s, e)| sf[e] - sf[s]);
            let fm = split_runs(&mut self.fast_maps[gr.clone()], lens());
            let rot = split_runs(&mut g.rot[gr], lens());
            fm.into_par_iter()
                .zip(rot)
                .zip(a.par_chunks_mut(len).zip(gs.par_chunks_mut(len)))
                .zip(runs.par_iter())
                .for_each(|(((fm, rot), (a, g)), &slabs)| {
                    kernel.run(MapsRun {
                        data: &data,
                        lb,
                        slabs,
                        fm,
                        rot,
                        a,
                        g,
                    })
                });
        }
        for (lb, (a, g)) in self.lattices.iter_mut().zip(scratch) {
            lb.a = a;
            lb.g = g;
        }
    }

    /// Pass B: every particle's update, then (`next`) the next round's moment sums or
    /// (`finish`: step length and damping) the step's end, slab by slab.
    fn fused_update(&mut self, st: &mut State, next: bool, finish: Option<(Real, Real)>) {
        let kernel = self.kernel;
        let mut scratch: Vec<(Vec<Packed>, Vec<Packed>)> = self
            .lattices
            .iter_mut()
            .map(|lb| (std::mem::take(&mut lb.a), std::mem::take(&mut lb.b)))
            .collect();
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
            all_fast: true,
            interleave: !self.single_rows,
            fused: true,
        };
        for (lb, (a, b)) in self.lattices.iter().zip(scratch.iter_mut()) {
            let sf = lb
                .slab_first
                .as_deref()
                .expect("fused path: consecutive slabs");
            let [n0, n1, n2] = lb.dims;
            let s0 = n1 * n2;
            let runs = slab_runs(n0);
            let len = (runs[0].1 - runs[0].0) * s0;
            let pr = lb.start..lb.start + sf[n0];
            let lens = || runs.iter().map(|&(s, e)| sf[e] - sf[s]);
            let xs = split_runs(&mut p.x[pr.clone()], lens());
            let qs = split_runs(&mut p.q[pr.clone()], lens());
            let (mut vs, mut ws) = (Vec::new(), Vec::new());
            if finish.is_some() {
                vs = split_runs(&mut p.v[pr.clone()], lens());
                ws = split_runs(&mut p.omega[pr], lens());
            }
            vs.resize_with(runs.len(), || &mut []);
            ws.resize_with(runs.len(), || &mut []);
            let (h, damping) = finish.unwrap_or((1.0, 0.0));
            let f = FinishData {
                xs: &self.start.x,
                qs: &self.start.q,
                pin: &p.pinned,
                pin_v: &p.pin_v,
                h,
                damp: (1.0 - damping * h).max(0.0),
            };
            let f = &f;
            let m = MomentData {
                origin: self.body_origin[p.body[lb.start] as usize],
                weight: &p.weight,
                oriented: &p.oriented,
                ell_on: &p.ell_on,
                ell_basis: &p.ell_basis,
                y_rest: &p.y_rest,
            };
            let m = &m;
            xs.into_par_iter()
                .zip(qs)
                .zip(vs.into_par_iter().zip(ws))
                .zip(a.par_chunks_mut(len).zip(b.par_chunks_mut(len)))
                .zip(runs.par_iter())
                .for_each(|((((x, q), (v, w)), (a, b)), &slabs)| {
                    kernel.run(UpdateRun {
                        u: &u,
                        lb,
                        slabs,
                        x,
                        q,
                        next: next.then_some((m, a, b)),
                        finish: finish.map(|_| (f, v, w)),
                    })
                });
        }
        for (lb, (a, b)) in self.lattices.iter_mut().zip(scratch) {
            lb.a = a;
            lb.b = b;
        }
    }
}
