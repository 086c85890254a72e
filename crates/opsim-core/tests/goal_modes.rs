//! The linear and quadratic goal modes in the physical energy (`physical/modes.rs`):
//! E_β = β E_fit + (1 − β) E_rigid. Checked against goals computed here from scratch (SVD polar
//! decomposition, least-squares fits through a pseudo-inverse), against the exact scaling
//! E_β = (1 − β) E_rigid for motions the fit follows, and on a cantilever's static sag.

use nalgebra::{DMatrix, DVector};
use opsim_core::settings::{Params, StaticOptions};
use opsim_core::shape_match::Mode;
use opsim_core::state::{BodySpec, GroupSpec};
use opsim_core::world::World;
use opsim_core::{Mat3, Vec3};

const H: f64 = 0.01;
const K: f64 = 400.0;

/// An n0×n1×n2 lattice (spacing H, a little jitter so no group is symmetric), 27-member groups.
fn block(n: [usize; 3], mode: Mode, beta: f64, pin_x0: bool, gravity: bool) -> World {
    let mut pos = Vec::new();
    let mut s: u64 = 0x1234_5678;
    let mut rnd = || {
        s = s
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((s >> 11) as f64 / (1u64 << 53) as f64) - 0.5
    };
    for i in 0..n[0] {
        for j in 0..n[1] {
            for k in 0..n[2] {
                let p =
                    Vec3::new(i as f64, j as f64, k as f64) + 0.1 * Vec3::new(rnd(), rnd(), rnd());
                pos.push(p * H);
            }
        }
    }
    let np = pos.len();
    let pinned = (0..np).map(|i| pin_x0 && i < n[1] * n[2]).collect();
    let spec = BodySpec {
        masses: (0..np)
            .map(|i| 1e-3 * (1.0 + 0.2 * ((i * 7) % 5) as f64))
            .collect(),
        pinned,
        orientations: None,
        radii: vec![Vec3::repeat(0.5 * H); np],
        oriented: false,
        groups: GroupSpec::Implicit(opsim_core::neighbors::radius_edges(&pos, 1.8 * H).unwrap()),
        mode,
        beta,
        alpha: vec![1.0; np],
        plasticity: None,
        stiffness: None,
        positions: pos,
    };
    let mut w = World::new(Params {
        integrator: opsim_core::physical::Integrator::Physical,
        gravity: if gravity {
            Vec3::new(0.0, 0.0, -9.81)
        } else {
            Vec3::zeros()
        },
        ..Params::default()
    })
    .unwrap();
    w.add_body(&spec).unwrap();
    let ng = w.groups().len();
    w.set_stiffness(0, ng, &[K]).unwrap();
    w
}

fn monomials(q: &Vec3) -> [f64; 6] {
    [
        q.x * q.x,
        q.y * q.y,
        q.z * q.z,
        q.x * q.y,
        q.y * q.z,
        q.z * q.x,
    ]
}

/// Goals of group `g` for the current positions, from scratch: β (Ã q̃ + c) + (1 − β)(R q + c).
fn goals(w: &World, g: usize, mode: Mode, beta: f64) -> Vec<(usize, Vec3)> {
    let grp = w.groups();
    let idx: Vec<usize> = grp.range(g).map(|mm| grp.members[mm] as usize).collect();
    let m = &w.particles().weight;
    let (xr, x) = (&w.particles().x_rest, &w.particles().x);
    let mt: f64 = idx.iter().map(|&i| m[i]).sum();
    let cr = idx.iter().fold(Vec3::zeros(), |a, &i| a + m[i] * xr[i]) / mt;
    let c = idx.iter().fold(Vec3::zeros(), |a, &i| a + m[i] * x[i]) / mt;
    // In units of H: the fitted goals do not depend on the basis' scale, its conditioning does.
    let q: Vec<Vec3> = idx.iter().map(|&i| (xr[i] - cr) / H).collect();
    let apq = idx.iter().zip(&q).fold(Mat3::zeros(), |a, (&i, qj)| {
        a + m[i] * (x[i] - c) * qj.transpose()
    });
    // R is the same for q and q/H (a positive multiple of A_pq).
    let svd = apq.svd(true, true);
    let (u, vt) = (svd.u.unwrap(), svd.v_t.unwrap());
    let mut d = Mat3::identity();
    d[(2, 2)] = (u * vt).determinant().signum();
    let r = u * d * vt;
    // Basis: q (linear) or q with the centred monomials (quadratic).
    let nb = if mode == Mode::Quadratic { 9 } else { 3 };
    let mut mu = [0.0; 6];
    for (&i, qj) in idx.iter().zip(&q) {
        for (a, v) in monomials(qj).iter().enumerate() {
            mu[a] += m[i] * v / mt;
        }
    }
    let basis = |qj: &Vec3| {
        let mono = monomials(qj);
        DVector::from_fn(nb, |a, _| {
            if a < 3 {
                qj[a]
            } else {
                mono[a - 3] - mu[a - 3]
            }
        })
    };
    let mut aqq = DMatrix::zeros(nb, nb);
    let mut apq_t = DMatrix::zeros(3, nb);
    for (&i, qj) in idx.iter().zip(&q) {
        let b = basis(qj);
        aqq += m[i] * &b * b.transpose();
        let y = x[i] - c;
        apq_t += m[i] * DVector::from_column_slice(y.as_slice()) * b.transpose();
    }
    let eps = 1e-12 * aqq.norm();
    let fit = &apq_t * aqq.pseudo_inverse(eps).unwrap();
    idx.iter()
        .zip(&q)
        .map(|(&i, qj)| {
            let f = &fit * basis(qj);
            let fitted = Vec3::new(f[0], f[1], f[2]) + c;
            (i, beta * fitted + (1.0 - beta) * (r * qj * H + c))
        })
        .collect()
}

fn deform(w: &mut World, amp: f64) {
    let xr = w.particles().x_rest.clone();
    let x = xr
        .iter()
        .enumerate()
        .map(|(i, p)| {
            let s = (i as f64 * 0.37).sin();
            let bend = Vec3::new(-p.z * p.x, 0.2 * p.y * p.z, 0.5 * p.x * p.x) * (amp / H);
            let shear = Mat3::new(1.0, 0.3, 0.0, 0.0, 1.1, 0.2, 0.1, 0.0, 0.9) * p;
            shear + bend + Vec3::new(s, -s * s, 0.5 * s) * (0.05 * amp)
        })
        .collect();
    w.set_positions(x).unwrap();
}

#[test]
fn gradient_is_the_blended_goal_force() {
    for mode in [Mode::Linear, Mode::Quadratic] {
        for beta in [0.3, 1.0] {
            let mut w = block([4, 4, 4], mode, beta, false, false);
            deform(&mut w, 0.05 * H);
            let (_, grad) = w.energy_gradient();
            let m = w.particles().weight.clone();
            let mut want = vec![Vec3::zeros(); w.len()];
            for g in 0..w.groups().len() {
                for (i, goal) in goals(&w, g, mode, beta) {
                    want[i] += K * m[i] * (w.particles().x[i] - goal);
                }
            }
            let scale = want.iter().map(|v| v.norm()).fold(0.0, f64::max);
            let err = grad
                .iter()
                .zip(&want)
                .map(|(a, b)| (a - b).norm())
                .fold(0.0, f64::max);
            assert!(
                err < 1e-9 * scale,
                "{mode:?} beta {beta}: |grad - goal force| = {err:.3e} of {scale:.3e}"
            );
        }
    }
}

#[test]
fn energy_scales_by_one_minus_beta_for_motions_the_fit_follows() {
    // An affine motion (rotation + stretch + shear) for the linear mode, a quadratic field for
    // the quadratic mode: E_fit = 0, so E_β = (1 − β) E_rigid exactly.
    let rot = nalgebra::Rotation3::from_euler_angles(0.3, -0.2, 0.5).into_inner();
    let lin = rot * Mat3::new(1.05, 0.04, 0.0, 0.0, 0.97, 0.03, 0.02, 0.0, 1.02);
    for (mode, quad) in [(Mode::Linear, 0.0), (Mode::Quadratic, 0.2)] {
        let field = |p: &Vec3| lin * p + quad * Vec3::new(p.x * p.z, p.y * p.y, -p.x * p.x) / H;
        let energy = |mode: Mode, beta: f64| {
            let mut w = block([4, 3, 3], mode, beta, false, false);
            let x = w.particles().x_rest.iter().map(field).collect();
            w.set_positions(x).unwrap();
            w.energy()
        };
        let e_rigid = energy(Mode::Rigid, 0.0);
        assert!(e_rigid > 0.0);
        for beta in [0.25, 0.5, 1.0] {
            let e = energy(mode, beta);
            let want = (1.0 - beta) * e_rigid;
            assert!(
                (e - want).abs() <= 1e-9 * e_rigid,
                "{mode:?} beta {beta}: E = {e:.6e}, (1 - beta) E_rigid = {want:.6e}"
            );
        }
    }
}

#[test]
fn energy_is_non_negative_and_zero_for_rigid_motions() {
    for mode in [Mode::Linear, Mode::Quadratic] {
        let mut w = block([4, 4, 3], mode, 0.7, false, false);
        deform(&mut w, 0.1 * H);
        assert!(w.energy() > 0.0);
        let rot = nalgebra::Rotation3::from_euler_angles(1.0, 0.4, -2.0).into_inner();
        let x = w
            .particles()
            .x_rest
            .iter()
            .map(|p| rot * p + Vec3::new(1.0, 2.0, -3.0))
            .collect();
        w.set_positions(x).unwrap();
        let e = w.energy();
        assert!(e.abs() < 1e-16, "{mode:?}: E of a rigid motion = {e:.3e}");
    }
}

/// Work of gravity on the static displacement, Σ m g·u (J), of a 12×3×3 cantilever pinned at
/// x = 0: the load's compliance, which the energy bounds below act on.
fn work(mode: Mode, beta: f64) -> f64 {
    let mut w = block([12, 3, 3], mode, beta, true, true);
    let x0 = w.particles().x.clone();
    let rep = w
        .solve_static(&StaticOptions {
            max_iterations: 4000,
            tol: 1e-10,
            ..StaticOptions::default()
        })
        .unwrap();
    assert!(
        rep.converged,
        "{mode:?} beta {beta}: static solve did not converge"
    );
    let p = w.particles();
    (0..w.len())
        .map(|i| p.weight[i] * 9.81 * (x0[i].z - p.x[i].z))
        .sum()
}

#[test]
fn beta_softens_a_cantilever_within_the_energy_bounds() {
    // (1 − β) E_rigid ≤ E_β^quadratic ≤ E_β^linear ≤ E_rigid for every displacement (the fits'
    // residuals are at most the rigid one's, the quadratic's at most the linear's), so in linear
    // elasticity the compliance f·K⁻¹f keeps the reverse order: 1 ≤ W_lin/W_rigid ≤
    // W_quad/W_rigid ≤ 1/(1 − β). Bending moves most groups of this thin bar in ways a linear
    // fit follows only in part (surface groups cannot resolve curvature), so both lie inside.
    let rigid = work(Mode::Rigid, 0.0);
    let beta = 0.5;
    let quad = work(Mode::Quadratic, beta) / rigid;
    let lin = work(Mode::Linear, beta) / rigid;
    eprintln!("compliance ratios at beta {beta}: quadratic {quad:.4}, linear {lin:.4}");
    assert!(lin > 1.05, "linear ratio {lin}");
    assert!(quad >= lin, "quadratic {quad} < linear {lin}");
    assert!(
        quad <= 1.0 / (1.0 - beta) * (1.0 + 1e-6),
        "quadratic ratio {quad}"
    );
}
