//! Randomized verification of the spring-frame model against the OP kernel: random groups of
//! every category, the equilibrium of each frame compared with OP's goal frame, and the
//! quadrature of the ellipsoid springs (`opsim verify`).

use crate::error::{Error, Result};
use crate::math::{Mat3, Real, Vec3};
use crate::model::*;
use rayon::prelude::*;

/// Kinds of random groups checked by [`crate::verify`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Category {
    /// Point particles moved rigidly from rest.
    Rigid,
    /// Oriented particles moved rigidly (positions and orientations).
    RigidOriented,
    /// Point particles, random deformation.
    Point,
    /// Oriented particles, random deformation, arbitrary rest and current orientations.
    Oriented,
    /// Point particles, rest shape nearly flat (thickness 1e-4 … 1e-2 of its size).
    NearlyFlat,
    /// Point particles, rest shape exactly flat.
    Flat,
    /// Point particles, rest shape nearly collinear.
    NearlyCollinear,
    /// Point particles, rest shape exactly collinear: the rotation about the line is free.
    Collinear,
    /// Oriented particles, exactly collinear positions: the ellipsoids fix the rotation.
    CollinearOriented,
    /// Point particles, current shape mirrored (det A < 0).
    Inverted,
    /// Oriented particles, mirrored positions, arbitrary orientations.
    InvertedOriented,
}

impl Category {
    /// Every category, in table order.
    pub const ALL: [Category; 11] = [
        Category::Rigid,
        Category::RigidOriented,
        Category::Point,
        Category::Oriented,
        Category::NearlyFlat,
        Category::Flat,
        Category::NearlyCollinear,
        Category::Collinear,
        Category::CollinearOriented,
        Category::Inverted,
        Category::InvertedOriented,
    ];

    /// Name used by the CLI.
    pub fn name(&self) -> &'static str {
        match self {
            Category::Rigid => "rigid",
            Category::RigidOriented => "rigid-oriented",
            Category::Point => "point",
            Category::Oriented => "oriented",
            Category::NearlyFlat => "nearly-flat",
            Category::Flat => "flat",
            Category::NearlyCollinear => "nearly-collinear",
            Category::Collinear => "collinear",
            Category::CollinearOriented => "collinear-oriented",
            Category::Inverted => "inverted",
            Category::InvertedOriented => "inverted-oriented",
        }
    }

    /// Parse a name of [`Category::name`].
    pub fn parse(s: &str) -> Result<Category> {
        Category::ALL
            .iter()
            .find(|c| c.name() == s)
            .copied()
            .ok_or_else(|| {
                let names: Vec<_> = Category::ALL.iter().map(|c| c.name()).collect();
                Error::new(format!(
                    "category: unknown {s:?}; expected one of {names:?}"
                ))
            })
    }

    /// Particles carry ellipsoids.
    pub fn oriented(&self) -> bool {
        matches!(
            self,
            Category::RigidOriented
                | Category::Oriented
                | Category::CollinearOriented
                | Category::InvertedOriented
        )
    }
}

/// A random group of a category (deterministic in `seed`).
pub fn random_group(cat: Category, seed: u64) -> SpringGroup {
    let mut g = SplitMix64::new(seed ^ 0xA076_1D64_78BD_642F);
    let oriented = cat.oriented();
    let n_min = match cat {
        Category::Collinear | Category::CollinearOriented => 2,
        _ if oriented => 1,
        _ => 3,
    };
    let n = n_min + (g.next_u64() % (13 - n_min as u64)) as usize;
    let size = Vec3::new(g.range(0.3, 2.0), g.range(0.3, 2.0), g.range(0.3, 2.0));
    let thin = 10f64.powf(g.range(-4.0, -2.0));
    let mut rest: Vec<Vec3> = (0..n)
        .map(|_| {
            let mut p = g.vec(1.0).component_mul(&size);
            match cat {
                Category::NearlyFlat => p.z *= thin,
                Category::Flat => p.z = 0.0,
                Category::NearlyCollinear => {
                    p.y *= thin;
                    p.z *= thin
                }
                Category::Collinear | Category::CollinearOriented => {
                    p.y = 0.0;
                    p.z = 0.0
                }
                _ => {}
            }
            p
        })
        .collect();
    // Put the group somewhere and turn it.
    let q_place = g.quat();
    let place = g.vec(5.0);
    for p in rest.iter_mut() {
        *p = q_place * *p + place;
    }
    let masses: Vec<Real> = (0..n).map(|_| g.range(0.1, 2.0)).collect();
    let q_motion = g.quat();
    let r_motion = crate::math::rot(&q_motion);
    let t_motion = g.vec(10.0);
    let mut deform = Mat3::identity();
    let mut noise = 0.0;
    match cat {
        Category::Rigid | Category::RigidOriented => {}
        Category::Inverted | Category::InvertedOriented => {
            deform = Mat3::from_diagonal(&Vec3::new(-1.0, 1.0, 1.0))
                * (Mat3::identity() + Mat3::from_fn(|_, _| g.range(-0.3, 0.3)));
            noise = 0.1;
        }
        _ => {
            deform = Mat3::identity() + Mat3::from_fn(|_, _| g.range(-0.4, 0.4));
            noise = 0.2;
        }
    }
    let c = rest.iter().fold(Vec3::zeros(), |a, p| a + p) / n as Real;
    let current: Vec<Vec3> = rest
        .iter()
        .map(|p| r_motion * deform * (p - c) + c + t_motion + g.vec(noise))
        .collect();
    let ellipsoids: Option<Vec<Ellipsoid>> = if oriented {
        Some(
            (0..n)
                .map(|_| {
                    let rest_orientation = g.quat();
                    let orientation = match cat {
                        Category::RigidOriented => q_motion * rest_orientation,
                        _ => g.quat(),
                    };
                    let radii =
                        Vec3::new(g.range(0.05, 0.6), g.range(0.05, 0.6), g.range(0.05, 0.6))
                            * size.max();
                    Ellipsoid {
                        rest_orientation,
                        orientation,
                        radii,
                    }
                })
                .collect(),
        )
    } else {
        None
    };
    let k = 10f64.powf(g.range(-1.0, 4.0));
    SpringGroup::new(
        &rest,
        &current,
        &masses,
        ellipsoids.as_deref(),
        k,
        Rule::default(),
    )
    .expect("random groups are valid")
}

/// One group's comparison of the model with OP (all relative, see [`CategoryReport`]).
#[derive(Clone, Copy, Debug, Default)]
pub struct GroupCheck {
    /// |F(R_OP, c)| / (k M L), L = L_r + L_c ([`SpringGroup::length_scale`]).
    pub force: Real,
    /// |τ(R_OP, c)| / (k M L_r L).
    pub torque: Real,
    /// |t* − c| / L.
    pub translation: Real,
    /// ‖R* − R_OP‖_F.
    pub rotation: Real,
    /// max_i |(R* q_i + t*) − g_i| / L.
    pub goals: Real,
    /// |E(R_OP, c) − E*| / (k M L_r L): OP's frame is as low as the minimum found.
    pub energy_gap: Real,
    /// Smallest relative rotational curvature at the minimum.
    pub curvature: Real,
    /// The rotation is unique (curvature above the threshold).
    pub unique: bool,
}

/// Threshold on the relative curvature below which a rotation counts as not unique.
pub const UNIQUE_TOL: Real = 1e-8;

/// Compare the model's equilibrium and OP's frame on one group.
pub fn check_group(g: &SpringGroup, opts: &EquilibriumOptions) -> Result<GroupCheck> {
    let (c, r_op, goals) = g.op_frame()?;
    let eq = g.equilibrium(opts);
    let m = g.mass();
    let l = g.length_scale().max(Real::MIN_POSITIVE);
    let lr = g.length_scales().0.max(Real::MIN_POSITIVE);
    let fs = g.k * m * l;
    let att = g.attachments(&eq.rotation, &eq.translation);
    let goal_d = att
        .iter()
        .zip(&goals)
        .map(|(a, b)| (a - b).norm())
        .fold(0.0, Real::max);
    Ok(GroupCheck {
        force: g.force(&r_op, &c).norm() / fs,
        torque: g.torque(&r_op, &c).norm() / (fs * lr),
        translation: (eq.translation - c).norm() / l,
        rotation: (eq.rotation - r_op).norm(),
        goals: goal_d / l,
        energy_gap: (g.energy(&r_op, &c) - eq.energy).abs() / (fs * lr),
        curvature: eq.curvature[0],
        unique: eq.unique(UNIQUE_TOL),
    })
}

/// Maxima of [`GroupCheck`] over the groups of one category.
#[derive(Clone, Debug, Default)]
pub struct CategoryReport {
    /// Category name.
    pub name: String,
    /// Groups checked.
    pub groups: usize,
    /// Groups whose rotation is unique.
    pub unique: usize,
    /// Largest relative net force at OP's frame (all groups).
    pub max_force: Real,
    /// Largest relative net torque at OP's frame (all groups).
    pub max_torque: Real,
    /// Largest |t* − c| / L over the unique groups.
    pub max_translation: Real,
    /// Largest ‖R* − R_OP‖_F over the unique groups.
    pub max_rotation: Real,
    /// Largest goal difference / L over the unique groups.
    pub max_goals: Real,
    /// Largest |E(R_OP, c) − E*| / (k M L_r L) over all groups (zero up to rounding: OP's frame is
    /// a minimum of the spring energy).
    pub max_energy_gap: Real,
    /// Non-unique groups: largest ‖R* − R_OP‖_F (not judged: any such rotation is a minimum).
    pub nonunique_max_rotation: Real,
    /// Non-unique groups: largest goal difference / L (the goals stay unique for collinear
    /// groups, whose offsets lie on the free axis).
    pub nonunique_max_goals: Real,
    /// Smallest relative curvature seen among the unique groups.
    pub min_curvature: Real,
}

/// Check `groups` random groups of a category in parallel (deterministic in `seed`, any thread
/// count).
pub fn verify_category(cat: Category, groups: usize, seed: u64) -> CategoryReport {
    let opts = EquilibriumOptions::default();
    let base = seed.wrapping_mul(0x1000_0000_01B3) ^ ((cat as u64 + 1) << 48);
    let checks: Vec<GroupCheck> = (0..groups)
        .into_par_iter()
        .with_min_len(64)
        .map(|i| {
            let g = random_group(cat, base.wrapping_add(i as u64));
            check_group(&g, &opts).expect("random groups are valid")
        })
        .collect();
    let mut r = CategoryReport {
        name: cat.name().into(),
        groups,
        min_curvature: Real::INFINITY,
        ..Default::default()
    };
    for c in &checks {
        r.max_force = r.max_force.max(c.force);
        r.max_torque = r.max_torque.max(c.torque);
        r.max_energy_gap = r.max_energy_gap.max(c.energy_gap);
        if c.unique {
            r.unique += 1;
            r.max_translation = r.max_translation.max(c.translation);
            r.max_rotation = r.max_rotation.max(c.rotation);
            r.max_goals = r.max_goals.max(c.goals);
            r.min_curvature = r.min_curvature.min(c.curvature);
        } else {
            r.nonunique_max_rotation = r.nonunique_max_rotation.max(c.rotation);
            r.nonunique_max_goals = r.nonunique_max_goals.max(c.goals);
        }
    }
    r
}

/// Quadrature check of the ellipsoid term on random ellipsoids.
#[derive(Clone, Debug, Default)]
pub struct QuadratureReport {
    /// Ellipsoids checked.
    pub samples: usize,
    /// Points of the rule.
    pub points: usize,
    /// Degree the rule integrates exactly.
    pub exact_degree: i64,
    /// The rule's stated error bound (relative to m max(a², b², c²) / 5).
    pub bound: Real,
    /// Largest |Q − (1/5) m R D R̄ᵀ| relative to m max(a², b², c²) / 5.
    pub max_error_derived: Real,
    /// Smallest |Q − (1/5) m D R| relative (the printed form; far from zero).
    pub min_error_printed: Real,
    /// Median |Q − (1/5) m D R| relative.
    pub median_error_printed: Real,
}

/// Integrate ∫ρ (R y)(R̄ y)ᵀ dV on `samples` random ellipsoids (random radii, rest and current
/// orientations) and compare with the derived and the printed closed forms.
pub fn verify_quadrature(samples: usize, seed: u64, rule: &Rule) -> QuadratureReport {
    let errs: Vec<(Real, Real)> = (0..samples)
        .into_par_iter()
        .with_min_len(64)
        .map(|i| {
            let mut g = SplitMix64::new(seed ^ (0xE11 << 40) ^ i as u64);
            let m = g.range(0.1, 10.0);
            let radii = Vec3::new(g.range(0.05, 2.0), g.range(0.05, 2.0), g.range(0.05, 2.0));
            let q = g.quat();
            let qr = g.quat();
            let quad = ellipsoid_second_moment(m, &radii, &q, &qr, rule);
            let scale = m * radii.component_mul(&radii).max() / 5.0;
            (
                (quad - closed_form_moment(m, &radii, &q, &qr)).norm() / scale,
                (quad - printed_moment(m, &radii, &q)).norm() / scale,
            )
        })
        .collect();
    let mut printed: Vec<Real> = errs.iter().map(|e| e.1).collect();
    printed.sort_by(|a, b| a.partial_cmp(b).unwrap());
    QuadratureReport {
        samples,
        points: rule.len(),
        exact_degree: rule.exact_degree(),
        bound: rule.rounding_bound(),
        max_error_derived: errs.iter().map(|e| e.0).fold(0.0, Real::max),
        min_error_printed: printed.first().copied().unwrap_or(0.0),
        median_error_printed: printed.get(printed.len() / 2).copied().unwrap_or(0.0),
    }
}
