//! Affine terms of the physical solver (`volume.rs`): the energies of known deformations,
//! rotation invariance, and input checks.

use opsim_core::physical::affine::{AffineKind, AffineTerm};
use opsim_core::settings::Params;
use opsim_core::shape_match::Mode;
use opsim_core::state::{BodySpec, GroupSpec};
use opsim_core::world::World;
use opsim_core::{Mat3, Quat, Vec3};

const H: f64 = 0.01;

/// A 3×3×3 lattice: particle 13 is the centre, whose implicit group holds all 27.
fn cube() -> World {
    let mut pos = Vec::new();
    for i in 0..3 {
        for j in 0..3 {
            for k in 0..3 {
                pos.push(Vec3::new(i as f64, j as f64, k as f64) * H);
            }
        }
    }
    let np = pos.len();
    let spec = BodySpec {
        masses: vec![1000.0 * H * H * H; np],
        pinned: vec![false; np],
        orientations: None,
        radii: vec![Vec3::repeat(0.5 * H); np],
        oriented: false,
        groups: GroupSpec::Implicit(opsim_core::neighbors::radius_edges(&pos, 1.75 * H).unwrap()),
        mode: Mode::Rigid,
        beta: 0.0,
        alpha: vec![1.0; np],
        plasticity: None,
        stiffness: None,
        positions: pos,
    };
    let mut w = World::new(Params {
        integrator: opsim_core::physical::Integrator::Physical,
        gravity: Vec3::zeros(),
        ..Params::default()
    })
    .unwrap();
    w.add_body(&spec).unwrap();
    let ng = w.groups().len();
    w.set_stiffness(0, ng, &[100.0]).unwrap();
    w
}

/// Least-squares fit weights b_j = m Q⁻¹ q_j of group `g` (about its centroid).
fn centroid_weights(w: &World, g: usize) -> Vec<Vec3> {
    let r = w.groups().range(g);
    let idx: Vec<usize> = r.map(|mm| w.groups().members[mm] as usize).collect();
    let m = &w.particles().weight;
    let x = &w.particles().x_rest;
    let mt: f64 = idx.iter().map(|&i| m[i]).sum();
    let c = idx.iter().fold(Vec3::zeros(), |a, &i| a + m[i] * x[i]) / mt;
    let q = idx.iter().fold(Mat3::zeros(), |a, &i| {
        a + m[i] * (x[i] - c) * (x[i] - c).transpose()
    });
    let qi = q.try_inverse().unwrap();
    idx.iter().map(|&i| m[i] * (qi * (x[i] - c))).collect()
}

fn deform(w: &mut World, f: &Mat3) {
    let c = w.particles().x_rest[13];
    let x = (0..w.len())
        .map(|i| c + f * (w.particles().x_rest[i] - c) + Vec3::new(0.3, -0.1, 0.2))
        .collect();
    w.set_positions(x).unwrap();
}

fn terms(w: &World) -> Vec<AffineTerm> {
    let b = centroid_weights(w, 13);
    vec![
        AffineTerm {
            group: 13,
            kind: AffineKind::Volume,
            metric: Mat3::identity(),
            b: b.clone(),
        },
        AffineTerm {
            group: 13,
            kind: AffineKind::Rotation,
            metric: Mat3::identity(),
            b: b.clone(),
        },
        AffineTerm {
            group: 13,
            kind: AffineKind::FreeRotation,
            metric: Mat3::identity(),
            b,
        },
    ]
}

#[test]
fn energies_of_known_deformations() {
    let mut w = cube();
    w.set_affine_terms(terms(&w)).unwrap();
    // uniform dilatation (1 + e): volume term (3w/2) s², s = e; rotation terms ½ |F − I|²
    let e = 1e-3;
    deform(&mut w, &(Mat3::identity() * (1.0 + e)));
    let en = w.affine_energies();
    assert!(
        (en[0] / (1.5 * e * e) - 1.0).abs() < 1e-9,
        "volume {}",
        en[0]
    );
    for v in &en[1..] {
        assert!((v / (1.5 * e * e) - 1.0).abs() < 1e-6, "rotation term {v}");
    }
    // a volume-preserving shear costs the volume term nothing (to second order)
    let mut s = Mat3::identity();
    s[(0, 1)] = 1e-3;
    s[(1, 0)] = 1e-3;
    deform(&mut w, &s);
    let en = w.affine_energies();
    assert!(en[0] < 1e-12, "volume term under shear {}", en[0]);
    assert!(
        (en[1] / 1e-6 - 1.0).abs() < 1e-3,
        "½|ε|² = 1e-6, got {}",
        en[1]
    );
}

#[test]
fn rigid_motions_cost_nothing() {
    let mut w = cube();
    w.set_affine_terms(terms(&w)).unwrap();
    let r = Quat::from_euler_angles(0.7, -1.1, 2.3);
    deform(&mut w, &r.to_rotation_matrix().into_inner());
    for v in w.affine_energies() {
        assert!(v.abs() < 1e-20, "energy {v}");
    }
}

#[test]
fn bad_terms_are_errors() {
    let mut w = cube();
    let mut t = terms(&w);
    t[0].b.pop();
    let err = w.set_affine_terms(t).unwrap_err().to_string();
    assert!(err.contains("fit weights"), "{err}");
    let mut t = terms(&w);
    t[1].b = vec![Vec3::repeat(1.0); t[1].b.len()];
    let err = w.set_affine_terms(t).unwrap_err().to_string();
    assert!(err.contains("Σ b = 0"), "{err}");
    let mut t = terms(&w);
    t[2].metric = -Mat3::identity();
    let err = w.set_affine_terms(t).unwrap_err().to_string();
    assert!(err.contains("positive semi-definite"), "{err}");
    assert_eq!(w.affine_term_count(), 0); // nothing was set
}
