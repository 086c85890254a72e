//! Rotation extraction and one-group shape matching against independent references.

mod common;
use common::*;
use opsim_core::polar::{polar_rotation, polar_rotation_svd};
use opsim_core::shape_match::{match_single, Mode};
use opsim_core::{Mat3, Quat, Vec3};
use rand::Rng;

fn is_rotation(r: &Mat3) -> bool {
    (r.transpose() * r - Mat3::identity()).norm() < 1e-12 && (r.determinant() - 1.0).abs() < 1e-12
}

#[test]
fn polar_matches_svd_on_random_and_inverted_matrices() {
    let mut r = rng(1);
    for k in 0..20_000 {
        let mut a = rand_mat(&mut r);
        if k % 2 == 1 {
            // Inverted: reflect one column.
            let c = -a.column(0);
            a.set_column(0, &c);
        }
        let rot = polar_rotation(&a);
        assert!(is_rotation(&rot), "not a rotation for {a}");
        let reference = polar_rotation_svd(&a);
        let sv = a.svd(false, false).singular_values;
        let mut s = [sv[0], sv[1], sv[2]];
        s.sort_by(|x, y| x.partial_cmp(y).unwrap());
        // Unique unless the two smallest singular values (with the det sign) nearly coincide.
        if s[1] - s[0] > 1e-3 {
            assert!(
                (rot - reference).norm() < 1e-9,
                "polar differs from SVD by {} for {a}",
                (rot - reference).norm()
            );
        }
        // R maximises tr(Rᵀ A): no better than SVD's maximiser, and equal to it.
        let t = (rot.transpose() * a).trace();
        let tr = (reference.transpose() * a).trace();
        assert!(t >= tr - 1e-10);
    }
}

#[test]
fn polar_handles_rank_deficient_and_zero() {
    let mut r = rng(2);
    for _ in 0..2000 {
        let u = rand_vec(&mut r, 1.0);
        let v = rand_vec(&mut r, 1.0);
        let w = rand_vec(&mut r, 1.0);
        let rank1 = u * v.transpose();
        let rank2 = u * v.transpose() + w * u.transpose();
        for a in [rank1, rank2, Mat3::zeros()] {
            let rot = polar_rotation(&a);
            assert!(is_rotation(&rot));
            let tr = (polar_rotation_svd(&a).transpose() * a).trace();
            assert!((rot.transpose() * a).trace() >= tr - 1e-9 * (1.0 + a.norm()));
        }
    }
}

fn random_group(r: &mut rand_chacha::ChaCha8Rng, n: usize) -> (Vec<Vec3>, Vec<f64>) {
    let rest: Vec<Vec3> = (0..n).map(|_| rand_vec(r, 1.0)).collect();
    let m: Vec<f64> = (0..n).map(|_| r.gen_range(0.1..2.0)).collect();
    (rest, m)
}

#[test]
fn rigid_motions_give_goals_at_current_positions_in_all_modes() {
    let mut r = rng(3);
    for mode in [Mode::Rigid, Mode::Linear, Mode::Quadratic] {
        for oriented in [false, true] {
            for _ in 0..300 {
                let n = r.gen_range(if mode == Mode::Quadratic { 12 } else { 4 }..30);
                let (rest, m) = random_group(&mut r, n);
                let rot = rand_quat(&mut r);
                let t = rand_vec(&mut r, 5.0);
                let cur: Vec<Vec3> = rest.iter().map(|x| rot * x + t).collect();
                let q_rest: Vec<Quat> = (0..n).map(|_| rand_quat(&mut r)).collect();
                let q_now: Vec<Quat> = q_rest.iter().map(|q| rot * q).collect();
                let radii: Vec<Vec3> = (0..n)
                    .map(|_| {
                        Vec3::new(
                            r.gen_range(0.05..0.5),
                            r.gen_range(0.05..0.5),
                            r.gen_range(0.05..0.5),
                        )
                    })
                    .collect();
                let orient = oriented.then_some((&q_rest[..], &q_now[..], &radii[..]));
                let res = match_single(&rest, &cur, &m, orient, mode, 0.7).unwrap();
                for (g, x) in res.goals.iter().zip(&cur) {
                    assert!(
                        (g - x).norm() < 1e-9,
                        "{mode:?} oriented={oriented}: goal off by {}",
                        (g - x).norm()
                    );
                }
                assert!((res.rotation - rot.to_rotation_matrix().into_inner()).norm() < 1e-9);
            }
        }
    }
}

/// Independent reference: A_pq by the six-point representation of each ellipsoid (mass m/6 at
/// ±sqrt(3/5)·(a, b, c) along its axes, which has the same second moment as the solid
/// ellipsoid), then R by the SVD.
#[test]
fn shape_match_agrees_with_independent_svd_computation() {
    let mut r = rng(4);
    let s = (3.0f64 / 5.0).sqrt();
    for oriented in [false, true] {
        for _ in 0..2000 {
            let n = r.gen_range(3..20);
            let (rest, m) = random_group(&mut r, n);
            let cur: Vec<Vec3> = rest.iter().map(|x| x + rand_vec(&mut r, 0.4)).collect();
            let q_rest: Vec<Quat> = (0..n).map(|_| rand_quat(&mut r)).collect();
            let q_now: Vec<Quat> = (0..n).map(|_| rand_quat(&mut r)).collect();
            let radii: Vec<Vec3> = (0..n)
                .map(|_| {
                    Vec3::new(
                        r.gen_range(0.05..0.6),
                        r.gen_range(0.05..0.6),
                        r.gen_range(0.05..0.6),
                    )
                })
                .collect();
            // Reference: expand every particle into six points (or one).
            let (mut pr, mut pc, mut pm) = (Vec::new(), Vec::new(), Vec::new());
            for i in 0..n {
                if oriented {
                    for axis in 0..3 {
                        for sign in [-1.0, 1.0] {
                            let mut y = Vec3::zeros();
                            y[axis] = sign * s * radii[i][axis];
                            pr.push(rest[i] + q_rest[i] * y);
                            pc.push(cur[i] + q_now[i] * y);
                            pm.push(m[i] / 6.0);
                        }
                    }
                } else {
                    pr.push(rest[i]);
                    pc.push(cur[i]);
                    pm.push(m[i]);
                }
            }
            let mt: f64 = pm.iter().sum();
            let cr = pr
                .iter()
                .zip(&pm)
                .fold(Vec3::zeros(), |a, (x, w)| a + x * *w)
                / mt;
            let cc = pc
                .iter()
                .zip(&pm)
                .fold(Vec3::zeros(), |a, (x, w)| a + x * *w)
                / mt;
            let mut a = Mat3::zeros();
            for j in 0..pm.len() {
                a += pm[j] * (pc[j] - cc) * (pr[j] - cr).transpose();
            }
            let rot_ref = polar_rotation_svd(&a);
            let orient = oriented.then_some((&q_rest[..], &q_now[..], &radii[..]));
            let res = match_single(&rest, &cur, &m, orient, Mode::Rigid, 0.0).unwrap();
            assert!((res.moment - a).norm() < 1e-12 * (1.0 + a.norm()));
            let sv = a.svd(false, false).singular_values;
            let mut sv = [sv[0], sv[1], sv[2]];
            sv.sort_by(|x, y| x.partial_cmp(y).unwrap());
            if sv[1] - sv[0] > 1e-4 * sv[2] {
                assert!((res.rotation - rot_ref).norm() < 1e-9);
                for (goal, x) in res.goals.iter().zip(&rest) {
                    let g = rot_ref * (x - cr) + cc;
                    assert!((goal - g).norm() < 1e-9);
                }
            }
        }
    }
}

#[test]
fn single_oriented_particle_group_has_its_own_rotation() {
    let mut r = rng(5);
    for _ in 0..1000 {
        let q_rest = rand_quat(&mut r);
        let q_now = rand_quat(&mut r);
        let radii = Vec3::new(0.3, 0.2, 0.1);
        let x = [rand_vec(&mut r, 1.0)];
        let res = match_single(
            &x,
            &x,
            &[1.0],
            Some((&[q_rest], &[q_now], &[radii])),
            Mode::Rigid,
            0.0,
        )
        .unwrap();
        let want = (q_now * q_rest.inverse()).to_rotation_matrix().into_inner();
        assert!((res.rotation - want).norm() < 1e-9);
    }
}

#[test]
fn bad_input_is_an_error_not_a_panic() {
    let x = vec![Vec3::zeros(); 3];
    assert!(match_single(&[], &[], &[], None, Mode::Rigid, 0.0).is_err());
    assert!(match_single(&x, &x[..2], &[1.0; 3], None, Mode::Rigid, 0.0).is_err());
    assert!(match_single(&x, &x, &[0.0; 3], None, Mode::Rigid, 0.0).is_err());
    assert!(match_single(&x, &x, &[1.0, -1.0, 1.0], None, Mode::Rigid, 0.0).is_err());
    let mut bad = x.clone();
    bad[1].y = f64::NAN;
    assert!(match_single(&x, &bad, &[1.0; 3], None, Mode::Rigid, 0.0).is_err());
    assert!(match_single(&x, &x, &[1.0; 3], None, Mode::Linear, 1.5).is_err());
}
