//! The local step (every frame to its equilibrium), the orientation block, the objective and
//! its residual, and the two per-particle global steps (Jacobi, Gauss–Seidel).

use super::{Ctx, PhysSolver};
use crate::math::{rot, Mat3, Real, Vec3};
use crate::polar::best_rotation;
use crate::shape_match::moment;
use crate::state::{Particles, State};
use crate::step::{self, det_sum, PAR_MIN};
use rayon::prelude::*;

/// ‖M‖²_D = tr(M D Mᵀ) with D = diag(radii²).
#[inline]
fn d_norm2(d: &Mat3, radii: &Vec3) -> Real {
    let dd = [radii.x * radii.x, radii.y * radii.y, radii.z * radii.z];
    (0..3).map(|c| dd[c] * d.column(c).norm_squared()).sum()
}

impl PhysSolver {
    /// Local step: every frame to its equilibrium for the current state (centre, rotation).
    pub(crate) fn local(&mut self, st: &mut State) {
        step::ellipsoid_terms(&st.particles, &mut self.ell);
        if self.damp_beta > 0.0 {
            // The groups' k is (1 + β) k in a damped step; the ellipsoid terms keep k.
            let s = 1.0 / (1.0 + self.damp_beta);
            self.ell
                .par_iter_mut()
                .with_min_len(PAR_MIN)
                .for_each(|e| *e *= s);
        }
        let p = &st.particles;
        let g = &mut st.groups;
        let ell = &self.ell;
        let aff = &self.affine;
        let active = aff.is_active();
        // Rotation terms of the affine part enter their group's frame (`affine.rs`).
        let (offsets, members, q, use_ell, rest, kv) =
            (&g.offsets, &g.members, &g.q, &g.use_ell, &g.rest, &g.k);
        g.rot
            .par_iter_mut()
            .zip(self.rots.par_iter_mut())
            .zip(self.centers.par_iter_mut())
            .enumerate()
            .with_min_len(PAR_MIN / 8)
            .for_each(|(k, ((rq, rm), c))| {
                let r = offsets[k]..offsets[k + 1];
                let (cc, apq) = moment(
                    &members[r.clone()],
                    &p.x,
                    &p.weight,
                    &q[r.clone()],
                    Some(ell),
                    &use_ell[r],
                    rest[k].mass,
                );
                let a = if active {
                    apq + aff.frame_extra(offsets, members, k, &p.x, kv[k])
                } else {
                    apq
                };
                best_rotation(&a, rq);
                *rm = rot(rq);
                *c = cc;
            });
        let t0 = super::profile::now();
        self.affine.project(&st.groups, &st.particles, &self.rots);
        super::profile::add(super::profile::AFFINE, t0);
    }

    /// Spring energy of group k with the current frames.
    fn group_energy(&self, st: &State, k: usize) -> Real {
        let g = &st.groups;
        let p = &st.particles;
        let (r, c) = (&self.rots[k], &self.centers[k]);
        let ell_w = if self.damp_beta > 0.0 {
            1.0 / (5.0 * (1.0 + self.damp_beta))
        } else {
            1.0 / 5.0
        };
        let mut e = 0.0;
        for m in g.range(k) {
            let i = g.members[m] as usize;
            e += p.weight[i] * (p.x[i] - r * g.q[m] - c).norm_squared();
            if g.use_ell[m] {
                let d = r * rot(&p.q_rest[i]) - rot(&p.q[i]);
                e += p.weight[i] * ell_w * d_norm2(&d, &p.radii[i]);
            }
        }
        0.5 * g.k[k] * e
    }

    /// E with the current frames.
    pub(crate) fn energy_now(&self, st: &State) -> Real {
        det_sum(st.groups.len(), |k| self.group_energy(st, k)) + self.affine.energy()
    }

    /// Φ with the current frames (which must be at their equilibrium for the current state).
    pub(crate) fn objective(&self, st: &State, ctx: &Ctx) -> Real {
        let e = self.energy_now(st);
        let p = &st.particles;
        let kin = det_sum(st.len(), |i| {
            if p.pinned[i] {
                return 0.0;
            }
            let m = p.weight[i];
            let mut v = -m * ctx.f.dot(&p.x[i]);
            if ctx.a > 0.0 {
                v += 0.5 * ctx.a * m * (p.x[i] - self.x_tilde[i]).norm_squared();
                if p.oriented[i] {
                    let d = rot(&p.q[i]) - rot(&self.q_tilde[i]);
                    v += 0.5 * ctx.ar * m / 5.0 * d_norm2(&d, &p.radii[i]);
                    if ctx.a0h > 0.0 {
                        let d = rot(&p.q[i]) - rot(&self.start.q[i]);
                        v += 0.5 * ctx.a0h * m / 5.0 * d_norm2(&d, &p.radii[i]);
                    }
                }
            }
            v
        });
        e + kin
    }

    /// ∂E/∂x_i with the current frames.
    #[inline]
    pub(crate) fn gradient(&self, st: &State, i: usize) -> Vec3 {
        let g = &st.groups;
        let p = &st.particles;
        let mut gr = Vec3::zeros();
        for &mm in &g.p_members[g.of_particle(i)] {
            let k = g.group_of[mm as usize] as usize;
            let goal = self.rots[k] * g.q[mm as usize] + self.centers[k];
            gr += g.k[k] * p.weight[i] * (p.x[i] - goal);
        }
        gr + self.affine.gradient(i)
    }

    /// ‖∂Φ/∂x‖ over the free particles, relative to ‖M f‖ (absolute when f = 0).
    pub(crate) fn residual(&self, st: &State, ctx: &Ctx) -> Real {
        let p = &st.particles;
        let r2 = det_sum(st.len(), |i| {
            if p.pinned[i] {
                return 0.0;
            }
            let m = p.weight[i];
            let mut gr = -m * ctx.f;
            if ctx.a > 0.0 {
                gr += ctx.a * m * (p.x[i] - self.x_tilde[i]);
            }
            (gr + self.gradient(st, i)).norm_squared()
        });
        let f2 = det_sum(st.len(), |i| {
            if p.pinned[i] {
                0.0
            } else {
                (p.weight[i] * ctx.f).norm_squared()
            }
        });
        if f2 > 0.0 {
            (r2 / f2).sqrt()
        } else {
            r2.sqrt()
        }
    }

    /// Orientation block: R_i = argmax tr(R_iᵀ [a R̃_i + Σ_k k_k R_k R̄_i] D_i).
    pub(crate) fn orientations(&self, st: &mut State, ctx: &Ctx) {
        let g = &st.groups;
        let p: &mut Particles = &mut st.particles;
        let (pin, ori, q_rest, radii) = (&p.pinned, &p.oriented, &p.q_rest, &p.radii);
        p.q.par_iter_mut()
            .enumerate()
            .with_min_len(PAR_MIN)
            .for_each(|(i, qi)| {
                if pin[i] || !ori[i] {
                    return;
                }
                let mut b = if ctx.a > 0.0 {
                    ctx.ar * rot(&self.q_tilde[i])
                } else {
                    Mat3::zeros()
                };
                if ctx.a0h > 0.0 {
                    b += ctx.a0h * rot(&self.start.q[i]);
                }
                let rb = rot(&q_rest[i]);
                for &mm in &g.p_members[g.of_particle(i)] {
                    if g.use_ell[mm as usize] {
                        let k = g.group_of[mm as usize] as usize;
                        if self.damp_beta > 0.0 {
                            b += g.k[k] / (1.0 + self.damp_beta) * self.rots[k] * rb;
                        } else {
                            b += g.k[k] * self.rots[k] * rb;
                        }
                    }
                }
                let rad = radii[i];
                let bd = b * Mat3::from_diagonal(&rad.component_mul(&rad));
                best_rotation(&bd, qi);
            });
    }

    /// Jacobi global step into `x_new`.
    pub(crate) fn jacobi(&mut self, st: &State, ctx: &Ctx) {
        let g = &st.groups;
        let p = &st.particles;
        let (rots, centers, ksum, xt) = (&self.rots, &self.centers, &self.ksum, &self.x_tilde);
        self.x_new
            .par_iter_mut()
            .enumerate()
            .with_min_len(PAR_MIN)
            .for_each(|(i, xn)| {
                if p.pinned[i] {
                    *xn = p.x[i];
                    return;
                }
                let mut num = ctx.f + ctx.a * xt[i];
                for &mm in &g.p_members[g.of_particle(i)] {
                    let kk = g.group_of[mm as usize] as usize;
                    num += g.k[kk] * (rots[kk] * g.q[mm as usize] + centers[kk]);
                }
                *xn = num / (ctx.a + ksum[i]);
            });
    }

    /// Gauss–Seidel sweep (in place): each frame, then its members.
    pub(crate) fn gauss_seidel(&mut self, st: &mut State, ctx: &Ctx) {
        for k in 0..st.groups.len() {
            let g = &mut st.groups;
            let p = &mut st.particles;
            let r = g.range(k);
            let (c, apq) = moment(
                &g.members[r.clone()],
                &p.x,
                &p.weight,
                &g.q[r.clone()],
                Some(&self.ell),
                &g.use_ell[r.clone()],
                g.rest[k].mass,
            );
            best_rotation(&apq, &mut g.rot[k]);
            self.rots[k] = rot(&g.rot[k]);
            self.centers[k] = c;
            for m in r {
                let i = g.members[m] as usize;
                if p.pinned[i] {
                    continue;
                }
                let mut num = ctx.f + ctx.a * self.x_tilde[i];
                for &mm in &g.p_members[g.of_particle(i)] {
                    let kk = g.group_of[mm as usize] as usize;
                    num += g.k[kk] * (self.rots[kk] * g.q[mm as usize] + self.centers[kk]);
                }
                p.x[i] = num / (ctx.a + self.ksum[i]);
            }
        }
    }
}
