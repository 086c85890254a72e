//! The parts of a time step that both integrators share: prediction, plane collisions,
//! the velocity update, plastic creep of the rest shapes, and deterministic reductions.
//!
//! All loops write disjoint outputs or reduce in fixed-size chunks in a fixed order, so results
//! are bit-identical for any number of threads.

use crate::collision::collide;
use crate::math::{angular_velocity, integrate_quat, Mat3, Quat, Real, Vec3};
use crate::shape_match::{ellipsoid_moment, moment, rest_from_offsets, Mode};
use crate::state::{Particles, State};
use rayon::prelude::*;

/// Smallest work item of a parallel particle loop.
pub(crate) const PAR_MIN: usize = 256;
/// Chunk of a deterministic reduction.
const CHUNK: usize = 512;

/// Contiguous pieces per thread of the position-based step's loops ([`work_item_len`];
/// `OPSIM_PIECES` overrides it, for measurements). Two per thread (one half each, kept in each
/// core's cache) measured slower on a shared machine than eight or 32, which let a thread that
/// finishes first take part of a late one's work.
pub(crate) const PIECES_PER_THREAD: usize = 8;

/// Length of the work items of a parallel loop over `n` items: all of them in one item on a
/// one-thread pool (no splitting: one fork–join-free call and one SIMD backend dispatch per
/// loop, instead of one per 256 particles), else about [`PIECES_PER_THREAD`] contiguous pieces
/// per thread, a multiple of `align`, at least `min` (a multiple of `align`). Rayon hands the
/// calling thread the first half and the other thread the second, and a thread that runs out
/// takes pieces of the other's half. Results do not depend on the work items (every item
/// computes its indices as alone).
pub(crate) fn work_item_len(n: usize, min: usize, align: usize) -> usize {
    let threads = rayon::current_num_threads();
    if threads <= 1 {
        return n.max(1);
    }
    static PIECES: std::sync::OnceLock<usize> = std::sync::OnceLock::new();
    let pieces = *PIECES.get_or_init(|| {
        std::env::var("OPSIM_PIECES")
            .ok()
            .and_then(|v| v.parse().ok())
            .filter(|&p| p > 0)
            .unwrap_or(PIECES_PER_THREAD)
    });
    let per = n.div_ceil(threads * pieces).div_ceil(align) * align;
    per.max(min).max(1)
}

/// Sum of `f(i)` for i in 0..n, in a fixed order whatever the thread count.
pub(crate) fn det_sum<F: Fn(usize) -> Real + Sync>(n: usize, f: F) -> Real {
    let parts: Vec<Real> = (0..n.div_ceil(CHUNK))
        .into_par_iter()
        .map(|c| (c * CHUNK..((c + 1) * CHUNK).min(n)).map(&f).sum::<Real>())
        .collect();
    parts.iter().sum()
}

/// Largest `f(i)` for i in 0..n (0 when n = 0); the maximum does not depend on the order.
pub(crate) fn det_max<F: Fn(usize) -> Real + Sync + Send>(n: usize, f: F) -> Real {
    (0..n)
        .into_par_iter()
        .with_min_len(PAR_MIN)
        .map(f)
        .reduce(|| 0.0, Real::max)
}

/// Σ a_i · b_i in a fixed order whatever the thread count.
pub(crate) fn det_dot(a: &[Vec3], b: &[Vec3]) -> Real {
    det_sum(a.len(), |i| a[i].dot(&b[i]))
}

/// Start-of-step positions and orientations, kept by the step for the velocity update,
/// friction and pins.
#[derive(Clone, Debug, Default)]
pub(crate) struct StepStart {
    pub x: Vec<Vec3>,
    pub q: Vec<Quat>,
}

/// How gravity enters the prediction.
#[derive(Clone, Copy, PartialEq, Eq)]
pub(crate) enum Prediction {
    /// Symplectic Euler (position-based): v += h g, x += h v.
    Explicit,
    /// Implicit integrators: x += h v (gravity enters the solve through the inertial target).
    Inertial,
}

/// Record the start of the step and predict positions and orientations.
pub(crate) fn predict(p: &mut Particles, start: &mut StepStart, h: Real, g: Vec3, how: Prediction) {
    // The start is copied inside the parallel loop (a serial copy of 56 bytes per particle
    // did not scale with the threads).
    let n = p.len();
    start.x.resize(n, Vec3::zeros());
    start.q.resize(n, Quat::identity());
    p.x.par_iter_mut()
        .zip(p.v.par_iter_mut())
        .zip(p.q.par_iter_mut())
        .zip(p.omega.par_iter())
        .zip(p.pinned.par_iter())
        .zip(p.oriented.par_iter())
        .zip(p.pin_v.par_iter())
        .zip(start.x.par_iter_mut().zip(start.q.par_iter_mut()))
        .with_min_len(PAR_MIN)
        .for_each(|(((((((x, v), q), w), &pin), &ori), &u), (xs, qs))| {
            predict_one([x, v], q, (xs, qs), w, [pin, ori], &u, h, g, how);
        });
}

/// [`predict`] of one particle: the start (xs, qs) recorded, then x, v, q predicted (ω `w`,
/// pinned and oriented flags `[pin, ori]`, pin velocity `u`).
#[inline(always)]
#[allow(clippy::too_many_arguments)] // one particle's fields, as the loops hold them
pub(crate) fn predict_one(
    [x, v]: [&mut Vec3; 2],
    q: &mut Quat,
    (xs, qs): (&mut Vec3, &mut Quat),
    w: &Vec3,
    [pin, ori]: [bool; 2],
    u: &Vec3,
    h: Real,
    g: Vec3,
    how: Prediction,
) {
    *xs = *x;
    *qs = *q;
    if pin {
        // Along its path (kinematic pins, crate::state::kinematic); a fixed pin stays.
        *v = *u;
        if *u != Vec3::zeros() {
            *x += h * *u;
        }
        return;
    }
    if how == Prediction::Explicit {
        *v += h * g;
    }
    *x += h * *v;
    if ori {
        *q = integrate_quat(q, w, h);
    }
}

/// Velocities from the step's displacement, damped by max(0, 1 − damping h); fixed pinned
/// particles return to their start, moving ones keep their path's position and velocity (the
/// world then puts them exactly on their target).
pub(crate) fn finish(p: &mut Particles, start: &StepStart, h: Real, damping: Real) {
    let damp = (1.0 - damping * h).max(0.0);
    let (xs, qs) = (&start.x, &start.q);
    p.x.par_iter_mut()
        .zip(p.v.par_iter_mut())
        .zip(p.q.par_iter())
        .zip(p.omega.par_iter_mut())
        .zip(p.pinned.par_iter())
        .zip(p.pin_v.par_iter())
        .enumerate()
        .with_min_len(PAR_MIN)
        .for_each(|(i, (((((x, v), q), w), &pin), &u))| {
            finish_one([x, v, w], q, (&xs[i], &qs[i]), pin, &u, h, damp);
        });
}

/// [`finish`] of one particle (start (xs, qs), damping factor `damp` = max(0, 1 − damping h)).
#[inline(always)]
#[allow(clippy::too_many_arguments)] // one particle's fields, as the loops hold them
pub(crate) fn finish_one(
    [x, v, w]: [&mut Vec3; 3],
    q: &Quat,
    (xs, qs): (&Vec3, &Quat),
    pin: bool,
    u: &Vec3,
    h: Real,
    damp: Real,
) {
    if pin {
        if *u == Vec3::zeros() {
            *x = *xs;
        }
        *v = *u;
        *w = Vec3::zeros();
        return;
    }
    *v = (*x - xs) * (damp / h);
    *w = angular_velocity(qs, q, h) * damp;
}

/// Push every free particle out of the planes, with friction against its start position.
pub(crate) fn collide_all(st: &mut State, start: &StepStart) {
    if st.planes.is_empty() {
        return;
    }
    let planes = &st.planes;
    let xs = &start.x;
    let p = &mut st.particles;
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

/// Current ellipsoid moments (1/5) m R D R̄ᵀ of the oriented particles into `ell`.
pub(crate) fn ellipsoid_terms(p: &Particles, ell: &mut Vec<Mat3>) {
    ell.resize(p.len(), Mat3::zeros());
    ell.par_iter_mut()
        .enumerate()
        .with_min_len(PAR_MIN)
        .for_each(|(i, e)| {
            if p.oriented[i] {
                *e = ellipsoid_moment(p.weight[i], &p.q[i], &p.q_rest[i], &p.radii[i]);
            }
        });
}

/// Plastic creep of the rest shapes ([SM05] §4.4), after a step of length `dt`; `ell` is
/// scratch for the current ellipsoid moments.
pub(crate) fn plastic_update(st: &mut State, dt: Real, ell: &mut Vec<Mat3>) {
    if st.groups.plastic.iter().all(|p| p.is_none()) {
        return;
    }
    ellipsoid_terms(&st.particles, ell);
    let p = &st.particles;
    let ell = &*ell;
    let g = &mut st.groups;
    let (offsets, members, use_ell, q_bar, mode) =
        (&g.offsets, &g.members, &g.use_ell, &g.q_bar, &g.mode);
    // Each group owns a disjoint slice of q: split it by the offsets.
    let mut q_slices: Vec<&mut [Vec3]> = Vec::with_capacity(g.rest.len());
    let mut rest_q: &mut [Vec3] = &mut g.q;
    for k in 0..g.rest.len() {
        let (a, b) = rest_q.split_at_mut(offsets[k + 1] - offsets[k]);
        q_slices.push(a);
        rest_q = b;
    }
    q_slices
        .into_par_iter()
        .zip(g.rest.par_iter_mut())
        .zip(g.sp.par_iter_mut())
        .zip(g.rot.par_iter())
        .zip(g.plastic.par_iter())
        .enumerate()
        .for_each(|(k, ((((qk, rest), sp), rot), pl))| {
            let Some(pl) = pl else { return };
            let r = offsets[k]..offsets[k + 1];
            let mem = &members[r.clone()];
            let (_, apq) = moment(
                mem,
                &p.x,
                &p.weight,
                qk,
                Some(ell),
                &use_ell[r.clone()],
                rest.mass,
            );
            let a = apq * rest.aqq_inv;
            let rm = rot.to_rotation_matrix().into_inner();
            let s = rm.transpose() * a;
            let dev = s - Mat3::identity();
            if dev.norm() <= pl.yield_ {
                return;
            }
            let mut spn = (Mat3::identity() + dt * pl.creep * dev) * *sp;
            let d = spn - Mat3::identity();
            let dn = d.norm();
            if dn > pl.max && dn > 0.0 {
                spn = Mat3::identity() + d * (pl.max / dn);
            }
            let det = spn.determinant();
            if !(det > 0.0 && det.is_finite()) {
                return;
            }
            spn /= det.cbrt();
            *sp = spn;
            for (j, qj) in qk.iter_mut().enumerate() {
                *qj = spn * q_bar[r.start + j];
            }
            let center = rest.rest_center;
            *rest = rest_from_offsets(
                mem,
                &p.weight,
                qk,
                Some(&p.ell_rest),
                &use_ell[r],
                mode[k] == Mode::Quadratic,
            );
            rest.rest_center = center;
        });
}
