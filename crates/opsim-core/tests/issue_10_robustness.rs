//! Findings of issue 10 (hostile input), one test each, named after the bug.

mod common;
use common::*;
use opsim_core::math::quat_from_xyzw;
use opsim_core::physical::affine::{AffineKind, AffineTerm};
use opsim_core::polar::{polar_rotation, polar_rotation_svd};
use opsim_core::settings::Integrator;
use opsim_core::shape_match::{match_single, Mode};
use opsim_core::{Mat3, Vec3};

fn alignment(r: &Mat3, a: &Mat3) -> f64 {
    (r.transpose() * a).trace()
}

#[test]
fn polar_rotation_of_a_rotated_reflection_is_the_maximiser() {
    let mut r = rng(10);
    let refl = Mat3::from_diagonal(&Vec3::new(1.0, 1.0, -1.0));
    for _ in 0..2000 {
        let q = rand_quat(&mut r).to_rotation_matrix().into_inner();
        let a = q * refl * q.transpose();
        let best = alignment(&polar_rotation_svd(&a), &a);
        let got = polar_rotation(&a);
        assert!((got.determinant() - 1.0).abs() < 1e-12);
        assert!(
            alignment(&got, &a) > best - 1e-9,
            "{} < {best}",
            alignment(&got, &a)
        );
    }
}

#[test]
fn polar_rotation_does_not_depend_on_the_scale_of_a() {
    let rz = Mat3::new(0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0);
    for s in [1e-300, 1e-200, 1e-100, 1.0, 1e100, 1e200, 1e300, 1.7e308] {
        let err = (polar_rotation(&(rz * s)) - rz).amax();
        assert!(err < 1e-12, "s = {s:e}: off by {err:e}");
    }
}

#[test]
fn shape_match_is_right_at_any_magnitude() {
    let mut r = rng(3);
    let rest: Vec<Vec3> = (0..10).map(|_| rand_vec(&mut r, 1.0)).collect();
    let rot = rand_quat(&mut r);
    for s in [1e-300, 1e-100, 1.0, 1e160, 1e250, 1e300] {
        let rs: Vec<Vec3> = rest.iter().map(|p| p * s).collect();
        let cur: Vec<Vec3> = rs.iter().map(|p| rot * p).collect();
        for mode in [Mode::Rigid, Mode::Linear, Mode::Quadratic] {
            let m = match_single(&rs, &cur, &[1.0; 10], None, mode, 0.5);
            if s > 1e150 {
                // The moment matrix (length²) leaves the f64 range: a clear error, not a wrong
                // answer.
                let e = m.unwrap_err();
                assert!(e.0.contains("range of f64"), "{e}");
                continue;
            }
            let m = m.unwrap();
            for (g, c) in m.goals.iter().zip(&cur) {
                assert!((g - c).norm() <= 1e-9 * c.norm(), "s = {s:e}, {mode:?}");
            }
            let err = (m.rotation - rot.to_rotation_matrix().into_inner()).amax();
            assert!(err < 1e-9, "s = {s:e}, {mode:?}: rotation off by {err:e}");
        }
    }
}

#[test]
fn quadratic_shape_match_with_huge_coordinates_or_masses_returns() {
    let mut r = rng(4);
    let x: Vec<Vec3> = (0..10).map(|_| rand_vec(&mut r, 1e80)).collect();
    let m = match_single(&x, &x, &[1.0; 10], None, Mode::Quadratic, 0.5).unwrap();
    for (g, c) in m.goals.iter().zip(&x) {
        assert!((g - c).norm() <= 1e-6 * c.norm());
    }
    let x: Vec<Vec3> = (0..10).map(|_| rand_vec(&mut r, 100.0)).collect();
    let m = match_single(&x, &x, &[1e300; 10], None, Mode::Quadratic, 0.5).unwrap();
    assert!(m.goals.iter().all(|g| g.iter().all(|v| v.is_finite())));
    let tiny = match_single(&x, &x, &[1e-310; 10], None, Mode::Quadratic, 0.5).unwrap();
    for (g, c) in tiny.goals.iter().zip(&x) {
        assert!((g - c).norm() <= 1e-9 * c.norm());
    }
}

#[test]
fn bodies_beyond_the_f64_range_of_the_moments_are_refused_and_change_nothing() {
    let mut w = world(1.0 / 60.0, 10, Vec3::zeros());
    let mut spec = lattice_body([2, 2, 2], 0.1, Vec3::zeros(), true, Mode::Quadratic);
    for p in spec.positions.iter_mut() {
        *p *= 1e100;
    }
    let e = w.add_body(&spec).unwrap_err();
    assert!(e.0.starts_with("positions:"), "{e}");
    let mut spec = lattice_body([2, 2, 2], 0.1, Vec3::zeros(), false, Mode::Rigid);
    spec.masses = vec![1e-310; 8];
    assert!(w.add_body(&spec).unwrap_err().0.starts_with("masses:"));
    assert_eq!(w.len(), 0);
    assert!(w.bodies().is_empty());
}

#[test]
fn a_body_added_after_affine_terms_steps_without_panic() {
    let mut w = world(1.0 / 60.0, 5, Vec3::new(0.0, 0.0, -9.81));
    w.update_params(|p| p.integrator = Integrator::Physical)
        .unwrap();
    let mut spec = lattice_body([3, 3, 3], 0.1, Vec3::zeros(), false, Mode::Rigid);
    spec.pinned[0] = true;
    let r = w.add_body(&spec).unwrap();
    // One volume term on the centre group (centroid least-squares weights).
    let g = r.group_start + 13;
    let members: Vec<usize> = w.groups().members[w.groups().range(g)]
        .iter()
        .map(|&i| i as usize)
        .collect();
    let x = &w.particles().x_rest;
    let c = members.iter().fold(Vec3::zeros(), |a, &i| a + x[i]) / members.len() as f64;
    let qq = members.iter().fold(Mat3::zeros(), |a, &i| {
        a + (x[i] - c) * (x[i] - c).transpose()
    });
    let qi = qq.try_inverse().unwrap();
    let b = members.iter().map(|&i| qi * (x[i] - c)).collect();
    w.set_affine_terms(vec![AffineTerm {
        group: g,
        kind: AffineKind::Volume,
        metric: Mat3::identity() * 10.0,
        b,
    }])
    .unwrap();
    let mut other = lattice_body([2, 2, 2], 0.1, Vec3::new(1.0, 0.0, 0.0), false, Mode::Rigid);
    other.pinned[0] = true;
    w.add_body(&other).unwrap();
    w.step(3).unwrap();
    assert!(w
        .particles()
        .x
        .iter()
        .all(|p| p.iter().all(|v| v.is_finite())));
}

#[test]
fn quaternions_with_huge_components_normalise_instead_of_vanishing() {
    let q = quat_from_xyzw([0.0, 0.0, 1e200, 1e200]);
    let expect = std::f64::consts::FRAC_1_SQRT_2;
    assert!((q.coords[2] - expect).abs() < 1e-15 && (q.coords[3] - expect).abs() < 1e-15);
    let q = quat_from_xyzw([1e-320, 0.0, 0.0, 0.0]);
    assert!((q.coords[0] - 1.0).abs() < 1e-15);
}

#[test]
fn quadratic_pseudo_inverse_does_not_depend_on_the_unit_of_length() {
    // A clipped 2×3×3 corner stencil: the quadratic fit is rank-deficient. Metres and
    // millimetres must give the same goals (relative to the size), deformed or not.
    let mut r = rng(8);
    let mut rest = Vec::new();
    for i in 0..2 {
        for j in 0..3 {
            for k in 0..3 {
                rest.push(Vec3::new(i as f64, j as f64, k as f64) * 0.01);
            }
        }
    }
    let cur: Vec<Vec3> = rest.iter().map(|p| p + rand_vec(&mut r, 0.002)).collect();
    let m = vec![1.0; rest.len()];
    let a = match_single(&rest, &cur, &m, None, Mode::Quadratic, 1.0).unwrap();
    let s = 1000.0;
    let rs: Vec<Vec3> = rest.iter().map(|p| p * s).collect();
    let cs: Vec<Vec3> = cur.iter().map(|p| p * s).collect();
    let b = match_single(&rs, &cs, &m, None, Mode::Quadratic, 1.0).unwrap();
    for (ga, gb) in a.goals.iter().zip(&b.goals) {
        assert!(
            (ga * s - gb).norm() < 1e-12 * s,
            "{:e}",
            (ga * s - gb).norm()
        );
    }
    let u = match_single(&rest, &rest, &m, None, Mode::Quadratic, 1.0).unwrap();
    for (g, x) in u.goals.iter().zip(&rest) {
        assert!((g - x).norm() < 1e-14, "undeformed: {:e}", (g - x).norm());
    }
}
