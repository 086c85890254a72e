//! The spring-frame model (`docs/theory.md` §4): quadrature, the independent equilibrium, and its
//! agreement with OP's goal frame.
#![allow(clippy::needless_range_loop)] // index loops read clearer over parallel state arrays

use opsim_core::model::*;
use opsim_core::verify::*;
use opsim_core::{Mat3, Quat, Vec3};

fn q(seed: u64) -> Quat {
    SplitMix64::new(seed).quat()
}

#[test]
fn gauss_legendre_is_exact_to_degree_2n_minus_1() {
    for n in 1..=8 {
        let (x, w) = gauss_legendre(n);
        for d in 0..2 * n {
            let quad: f64 = x.iter().zip(&w).map(|(x, w)| w * x.powi(d as i32)).sum();
            let exact = if d % 2 == 1 {
                0.0
            } else {
                2.0 / (d as f64 + 1.0)
            };
            assert!(
                (quad - exact).abs() < 1e-14,
                "n={n} d={d}: {quad} vs {exact}"
            );
        }
    }
}

#[test]
fn unit_ball_rule_weights_sum_to_one_and_integrate_monomials() {
    let rule = Rule::default();
    let pts = rule.unit_ball();
    assert_eq!(pts.len(), rule.len());
    let s: f64 = pts.iter().map(|p| p.1).sum();
    assert!((s - 1.0).abs() < 1e-15);
    // Second moment of the unit ball: ∫ y yᵀ dV / V = I / 5.
    let m = pts
        .iter()
        .fold(Mat3::zeros(), |a, (y, w)| a + *w * y * y.transpose());
    assert!((m - Mat3::identity() / 5.0).norm() < 1e-15);
    // First and third moments vanish.
    let m1 = pts.iter().fold(Vec3::zeros(), |a, (y, w)| a + *w * y);
    assert!(m1.norm() < 1e-16);
    let m3: f64 = pts.iter().map(|(y, w)| w * y.x * y.y * y.z).sum();
    assert!(m3.abs() < 1e-16);
    assert_eq!(rule.exact_degree(), 3);
}

#[test]
fn quadrature_reproduces_derived_moment_not_printed_one() {
    let rule = Rule::default();
    for s in 0..200 {
        let mut g = SplitMix64::new(s);
        let m = g.range(0.1, 5.0);
        let r = Vec3::new(g.range(0.1, 2.0), g.range(0.1, 2.0), g.range(0.1, 2.0));
        let (qc, qr) = (g.quat(), g.quat());
        let quad = ellipsoid_second_moment(m, &r, &qc, &qr, &rule);
        let derived = closed_form_moment(m, &r, &qc, &qr);
        let printed = printed_moment(m, &r, &qc);
        let scale = m * r.component_mul(&r).max() / 5.0;
        assert!((quad - derived).norm() / scale <= rule.rounding_bound());
        assert!(
            (quad - printed).norm() / scale > 1e-3,
            "printed form matched at seed {s}"
        );
    }
    // For a sphere with R̄ = I the printed form agrees.
    let r = Vec3::repeat(0.7);
    let quad = ellipsoid_second_moment(2.0, &r, &q(3), &Quat::identity(), &rule);
    assert!((quad - printed_moment(2.0, &r, &q(3))).norm() < 1e-14);
}

#[test]
fn an_underresolved_rule_shows_its_error() {
    // Two radial points integrate ρ⁴ (the second moment's radial factor) inexactly.
    let rule = Rule {
        radial: 2,
        polar: 2,
        azimuthal: 3,
    };
    assert_eq!(rule.exact_degree(), 1);
    let quad = ellipsoid_second_moment(
        1.0,
        &Vec3::repeat(1.0),
        &Quat::identity(),
        &Quat::identity(),
        &rule,
    );
    // 2-point Gauss on [0, 1] of ρ⁴: (ρ1⁴ + ρ2⁴)/2 with ρ = (1 ± 1/√3)/2, against 1/5.
    let (a, b) = (
        0.5 * (1.0 - 1.0 / 3f64.sqrt()),
        0.5 * (1.0 + 1.0 / 3f64.sqrt()),
    );
    let radial = 0.5 * (a.powi(4) + b.powi(4)) / 0.2; // relative to exact
    let expected = radial / 5.0; // times the exact angular factor
    assert!(
        (quad[(2, 2)] - expected).abs() < 1e-14,
        "{} vs {expected}",
        quad[(2, 2)]
    );
    assert!((quad[(2, 2)] - 0.2).abs() > 1e-3);
}

#[test]
fn rigid_group_has_zero_energy_force_and_torque_at_its_motion() {
    let g = random_group(Category::RigidOriented, 11);
    let rm = opsim_core::math::rot(&q(5));
    // The generator moves the group rigidly; OP's frame reproduces that motion.
    let (c, r, _) = g.op_frame().unwrap();
    let scale = g.k * g.mass() * g.length_scale().powi(2);
    assert!(g.energy(&r, &c) <= 1e-24 * scale);
    assert!(g.force(&r, &c).norm() < 1e-12 * scale);
    assert!(g.torque(&r, &c).norm() < 1e-12 * scale);
    // Any other frame stretches the springs.
    assert!(g.energy(&(rm * r), &c) > 1e-6 * scale);
}

#[test]
fn energy_force_torque_agree_with_finite_differences() {
    let g = random_group(Category::Oriented, 5);
    let mut s = SplitMix64::new(9);
    let r = opsim_core::math::rot(&s.quat());
    let t = g.current[0] + s.vec(0.5);
    let h = 1e-6;
    let f = g.force(&r, &t);
    let tau = g.torque(&r, &t);
    for a in 0..3 {
        let mut e = Vec3::zeros();
        e[a] = h;
        // Force = −∂E/∂t.
        let d = (g.energy(&r, &(t + e)) - g.energy(&r, &(t - e))) / (2.0 * h);
        assert!(
            (d + f[a]).abs() < 1e-6 * f.norm().max(1.0),
            "force {a}: {d} vs {}",
            -f[a]
        );
        // Torque about t = −∂E/∂θ for R ← exp([θ]×) R, with the frame turning about t:
        // the attachment R r + t turns about t, so perturb R only.
        let dth = (g.energy(&(rotation_exp(&e) * r), &t)
            - g.energy(&(rotation_exp(&(-e)) * r), &t))
            / (2.0 * h);
        assert!(
            (dth + tau[a]).abs() < 1e-6 * tau.norm().max(1.0),
            "torque {a}"
        );
    }
}

#[test]
fn newton_equilibrium_matches_op_frame() {
    let opts = EquilibriumOptions::default();
    for cat in Category::ALL {
        for s in 0..200 {
            let g = random_group(cat, 1000 + s);
            let c = check_group(&g, &opts).unwrap();
            assert!(c.force < 1e-9 && c.torque < 1e-9, "{cat:?} {s}: {c:?}");
            if c.unique {
                assert!(
                    c.translation < 1e-7 && c.rotation < 1e-7 && c.goals < 1e-7,
                    "{cat:?} {s}: {c:?}"
                );
            } else {
                assert_eq!(cat, Category::Collinear);
                // The goals stay unique on a collinear group, and both frames are minima.
                assert!(c.goals < 1e-7 && c.energy_gap < 1e-9, "{cat:?} {s}: {c:?}");
            }
        }
    }
}

#[test]
fn collinear_groups_are_reported_non_unique_and_oriented_ones_unique() {
    let r = verify_category(Category::Collinear, 300, 4);
    assert_eq!(r.unique, 0);
    let r = verify_category(Category::CollinearOriented, 300, 4);
    assert_eq!(r.unique, 300);
    let r = verify_category(Category::Flat, 300, 4);
    assert_eq!(
        r.unique, 300,
        "a flat (rank-2) group still has a unique rotation"
    );
}

#[test]
fn verify_is_deterministic_for_any_thread_count() {
    let run = |n| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(n)
            .build()
            .unwrap()
            .install(|| verify_category(Category::Oriented, 500, 7))
    };
    let (a, b) = (run(1), run(3));
    assert_eq!(a.max_force.to_bits(), b.max_force.to_bits());
    assert_eq!(a.max_rotation.to_bits(), b.max_rotation.to_bits());
}

#[test]
fn bad_input_is_refused() {
    let p = vec![Vec3::zeros(), Vec3::x()];
    let rule = Rule::default();
    assert!(SpringGroup::new(&p, &p, &[0.0, 0.0], None, 1.0, rule).is_err());
    assert!(SpringGroup::new(&p, &p, &[1.0, 1.0], None, 0.0, rule).is_err());
    assert!(SpringGroup::new(&p, &p, &[1.0, 1.0], None, -1.0, rule).is_err());
    let bad = vec![Vec3::zeros(), Vec3::new(f64::NAN, 0.0, 0.0)];
    assert!(SpringGroup::new(&bad, &p, &[1.0, 1.0], None, 1.0, rule).is_err());
    assert!(SpringGroup::new(&p, &bad, &[1.0, 1.0], None, 1.0, rule).is_err());
    let ell = vec![
        Ellipsoid {
            rest_orientation: Quat::identity(),
            orientation: Quat::identity(),
            radii: Vec3::new(1.0, 0.0, 1.0),
        };
        2
    ];
    assert!(SpringGroup::new(&p, &p, &[1.0, 1.0], Some(&ell), 1.0, rule).is_err());
    assert!(Rule {
        radial: 0,
        polar: 1,
        azimuthal: 1
    }
    .validate()
    .is_err());
}
