//! Adding bodies: every check first, then one commit, so a rejected body leaves the state
//! exactly as it was.

use super::{BodyRange, BodySpec, GroupSpec, State};
use crate::collision::Plane;
use crate::error::{check_masses, check_points, check_unit_interval, Error, Result};
use crate::math::{Mat3, Quat, Real, Vec3};
use crate::neighbors::implicit_groups;
use crate::settings::{check_stiffness, DEFAULT_STIFFNESS};
use crate::shape_match::{ellipsoid_moment, rest_shape, Mode};

/// Largest coordinate or radius (m) a body may have: beyond it the moment sums of the quadratic
/// mode (fourth powers of offsets, times masses) leave the range of f64.
pub const MAX_COORDINATE: Real = 1e15;
/// Range of positive masses (kg), for the same reason.
pub const MASS_RANGE: (Real, Real) = (1e-100, 1e100);
/// Smallest extent (m) of a body of several particles: below it second moments underflow.
pub const MIN_EXTENT: Real = 1e-20;

impl State {
    /// Add a half-space plane n·x ≥ offset.
    pub fn add_plane(&mut self, normal: Vec3, offset: Real, friction: Real) -> Result<()> {
        let n = normal.norm();
        if !(n > 0.0 && n.is_finite()) {
            return Err(Error::new("normal: must be a finite non-zero vector"));
        }
        if !(offset.is_finite() && offset.abs() <= MAX_COORDINATE) {
            return Err(Error::new(format!(
                "offset: must be finite with |offset| <= {MAX_COORDINATE:e}, got {offset}"
            )));
        }
        if !(friction >= 0.0 && friction.is_finite()) {
            return Err(Error::new("friction: must be finite and >= 0"));
        }
        self.planes.push(Plane {
            normal: normal / n,
            offset,
            friction,
        });
        Ok(())
    }

    /// Validate a body and append it; on error nothing changes.
    pub fn add_body(&mut self, spec: &BodySpec) -> Result<BodyRange> {
        let n = spec.positions.len();
        check_spec(spec)?;
        let orient: Vec<Quat> = spec
            .orientations
            .clone()
            .unwrap_or_else(|| vec![Quat::identity(); n]);
        // Group lists (local indices) and orientation sources.
        let (lists, implicit) = match &spec.groups {
            GroupSpec::Implicit(edges) => (implicit_groups(n, edges)?, true),
            GroupSpec::Explicit(groups) => (explicit_groups(n, groups)?, false),
        };
        let mut count = vec![0usize; n];
        for g in &lists {
            for &i in g {
                count[i as usize] += 1;
            }
        }
        if let Some(i) = count.iter().position(|&c| c == 0) {
            return Err(Error::new(format!(
                "groups: particle {i} belongs to no group"
            )));
        }
        let stiffness: Vec<Real> = match &spec.stiffness {
            None => vec![DEFAULT_STIFFNESS; lists.len()],
            Some(k) if k.len() == 1 => vec![k[0]; lists.len()],
            Some(k) if k.len() == lists.len() => k.clone(),
            Some(k) => {
                return Err(Error::new(format!(
                    "stiffness_k: expected 1 or {} values (one per group), got {}",
                    lists.len(),
                    k.len()
                )))
            }
        };
        for (i, k) in stiffness.iter().enumerate() {
            check_stiffness(&format!("stiffness_k[{i}]"), *k)?;
        }
        let positive: Vec<Real> = spec.masses.iter().cloned().filter(|m| *m > 0.0).collect();
        let mean_mass = positive.iter().sum::<Real>() / positive.len() as Real;
        let weight: Vec<Real> = spec
            .masses
            .iter()
            .map(|&m| if m > 0.0 { m } else { mean_mass })
            .collect();
        let ell_rest: Vec<Mat3> = (0..n)
            .map(|i| {
                if spec.oriented {
                    ellipsoid_moment(weight[i], &orient[i], &orient[i], &spec.radii[i])
                } else {
                    Mat3::zeros()
                }
            })
            .collect();
        // Rest data of every group (local indices), before touching the state.
        let quadratic = spec.mode == Mode::Quadratic;
        let ell_on: Vec<bool> = (0..n)
            .map(|i| spec.oriented && (implicit || count[i] == 1))
            .collect();
        let mut rests = Vec::with_capacity(lists.len());
        let mut qs: Vec<Vec<Vec3>> = Vec::with_capacity(lists.len());
        for g in &lists {
            let use_ell: Vec<bool> = g.iter().map(|&i| ell_on[i as usize]).collect();
            let mut q = vec![Vec3::zeros(); g.len()];
            let rs = rest_shape(
                g,
                &spec.positions,
                &weight,
                Some(&ell_rest),
                &use_ell,
                quadratic,
                &mut q,
            )?;
            rests.push(rs);
            qs.push(q);
        }

        // Commit: nothing below can fail.
        let base = self.len();
        let gbase = self.groups.len();
        let bid = self.bodies.len() as u32;
        let origin = spec.positions[0];
        let p = &mut self.particles;
        p.x.extend_from_slice(&spec.positions);
        p.x_rest.extend_from_slice(&spec.positions);
        p.v.extend(std::iter::repeat_n(Vec3::zeros(), n));
        p.pin_v.extend(std::iter::repeat_n(Vec3::zeros(), n));
        p.weight.extend_from_slice(&weight);
        p.pinned
            .extend((0..n).map(|i| spec.pinned[i] || spec.masses[i] == 0.0));
        p.q.extend_from_slice(&orient);
        p.q_rest.extend_from_slice(&orient);
        p.omega.extend(std::iter::repeat_n(Vec3::zeros(), n));
        p.radii.extend_from_slice(&spec.radii);
        p.oriented.extend(std::iter::repeat_n(spec.oriented, n));
        p.alpha.extend_from_slice(&spec.alpha);
        p.body.extend(std::iter::repeat_n(bid, n));
        p.ell_on.extend_from_slice(&ell_on);
        p.ell_basis.extend((0..n).map(|i| {
            let d = Mat3::from_diagonal(&spec.radii[i].component_mul(&spec.radii[i]));
            (weight[i] / 5.0) * d * crate::math::rot(&orient[i]).transpose()
        }));
        p.ell_rest.extend_from_slice(&ell_rest);
        p.y_rest.extend(spec.positions.iter().map(|x| x - origin));
        let g = &mut self.groups;
        if g.offsets.is_empty() {
            g.offsets.push(0);
        }
        for (k, list) in lists.iter().enumerate() {
            let gid = (gbase + k) as u32;
            let wmax = list.iter().map(|&i| count[i as usize]).max().unwrap_or(1);
            for (j, &i) in list.iter().enumerate() {
                g.members.push(base as u32 + i);
                g.group_of.push(gid);
                g.q.push(qs[k][j]);
                g.q_bar.push(qs[k][j]);
                g.use_ell.push(ell_on[i as usize]);
            }
            g.offsets.push(g.members.len());
            g.rest.push(rests[k].clone());
            g.mode.push(spec.mode);
            g.beta.push(spec.beta);
            g.weight.push(1.0 / wmax as Real);
            g.k.push(stiffness[k]);
            g.rot.push(Quat::identity());
            g.plastic.push(spec.plasticity);
            g.sp.push(Mat3::identity());
            g.fast
                .push(spec.mode != Mode::Quadratic && spec.plasticity.is_none());
            g.rest_center_rel.push(rests[k].rest_center - origin);
            g.body.push(bid);
        }
        self.index_particles(implicit, base, gbase, &lists);
        let range = BodyRange {
            start: base,
            count: n,
            group_start: gbase,
            group_count: lists.len(),
            implicit,
            contact: true,
        };
        self.bodies.push(range);
        self.revision += 1;
        Ok(range)
    }

    /// Orientation sources of the new particles and the membership rows of every particle.
    fn index_particles(&mut self, implicit: bool, base: usize, gbase: usize, lists: &[Vec<u32>]) {
        let n_new = self.len() - base;
        let mut src: Vec<Vec<u32>> = vec![Vec::new(); n_new];
        for (k, list) in lists.iter().enumerate() {
            if implicit {
                src[list[0] as usize].push((gbase + k) as u32);
            } else {
                for &i in list {
                    src[i as usize].push((gbase + k) as u32);
                }
            }
        }
        let g = &mut self.groups;
        if g.o_offsets.is_empty() {
            g.o_offsets.push(0);
        }
        for s in src {
            g.o_groups.extend_from_slice(&s);
            g.o_offsets.push(g.o_groups.len());
        }
        // Membership rows of the new particles (memberships sorted by group id per particle);
        // bodies do not share particles, so earlier rows stay as they are.
        let np = self.particles.len();
        let mut rows: Vec<Vec<u32>> = vec![Vec::new(); n_new];
        let first = g.offsets[gbase];
        for (m, &i) in g.members.iter().enumerate().skip(first) {
            rows[i as usize - base].push(m as u32);
        }
        if g.p_offsets.is_empty() {
            g.p_offsets.push(0);
        }
        for r in rows {
            g.p_members.extend_from_slice(&r);
            g.p_groups.extend(r.iter().map(|&m| g.group_of[m as usize]));
            g.p_wsum.push(
                r.iter()
                    .map(|&m| g.weight[g.group_of[m as usize] as usize])
                    .sum(),
            );
            g.p_offsets.push(g.p_members.len());
        }
        debug_assert_eq!(g.p_offsets.len(), np + 1);
    }
}

/// Every per-particle check of a body specification.
fn check_spec(spec: &BodySpec) -> Result<()> {
    let n = spec.positions.len();
    if n == 0 {
        return Err(Error::new("positions: a body needs at least one particle"));
    }
    if n >= u32::MAX as usize / 2 {
        return Err(Error::new(format!(
            "positions: {n} particles exceed the engine's index range"
        )));
    }
    check_points("positions", &spec.positions)?;
    if let Some(i) = spec
        .positions
        .iter()
        .position(|p| p.amax() > MAX_COORDINATE)
    {
        return Err(Error::new(format!(
            "positions: row {i} is {:?}; coordinates must lie within ±{MAX_COORDINATE:e} m",
            spec.positions[i].as_slice()
        )));
    }
    let origin = spec.positions[0];
    let extent = spec
        .positions
        .iter()
        .map(|p| (p - origin).amax())
        .fold(0.0, Real::max);
    if n > 1 && extent < MIN_EXTENT {
        return Err(Error::new(format!(
            "positions: the body spans {extent:e} m; bodies of several particles must span \
             at least {MIN_EXTENT:e} m"
        )));
    }
    if spec.masses.len() != n {
        return Err(Error::new(format!(
            "masses: expected {n} entries, got {}",
            spec.masses.len()
        )));
    }
    check_masses(&spec.masses)?;
    let (lo, hi) = MASS_RANGE;
    if let Some(i) = spec
        .masses
        .iter()
        .position(|&m| m != 0.0 && !(lo..=hi).contains(&m))
    {
        return Err(Error::new(format!(
            "masses: entry {i} is {:e}; positive masses must lie in [{lo:e}, {hi:e}] kg",
            spec.masses[i]
        )));
    }
    for (name, len) in [
        ("pinned", spec.pinned.len()),
        ("radii", spec.radii.len()),
        ("alpha", spec.alpha.len()),
    ] {
        if len != n {
            return Err(Error::new(format!(
                "{name}: expected {n} entries (one per particle), got {len}"
            )));
        }
    }
    for (i, r) in spec.radii.iter().enumerate() {
        let ok = r
            .iter()
            .all(|v| v.is_finite() && *v >= 0.0 && *v <= MAX_COORDINATE)
            && (!spec.oriented || r.iter().all(|v| *v > 0.0));
        if !ok {
            return Err(Error::new(format!(
                "radii: row {i} is {:?}; radii must be finite, at most {MAX_COORDINATE:e} m, \
                 and > 0 (>= 0 without orientation)",
                r.as_slice()
            )));
        }
    }
    for (i, a) in spec.alpha.iter().enumerate() {
        if !(0.0..=1.0).contains(a) {
            return Err(Error::new(format!(
                "alpha: entry {i} is {a}; stiffness must lie in [0, 1]"
            )));
        }
    }
    check_unit_interval("beta", spec.beta)?;
    if let Some(p) = spec.plasticity {
        for (name, v) in [("yield", p.yield_), ("creep", p.creep), ("max", p.max)] {
            if !(v >= 0.0 && v.is_finite()) {
                return Err(Error::new(format!(
                    "plasticity.{name}: must be finite and >= 0, got {v}"
                )));
            }
        }
    }
    if let Some(o) = &spec.orientations {
        if o.len() != n {
            return Err(Error::new(format!(
                "orientations: expected {n} rows, got {}",
                o.len()
            )));
        }
        crate::error::check_unit_quats("orientations", o)?;
    }
    Ok(())
}

/// Sorted, de-duplicated explicit groups, each checked.
fn explicit_groups(n: usize, groups: &[Vec<u32>]) -> Result<Vec<Vec<u32>>> {
    if groups.is_empty() {
        return Err(Error::new("groups: no explicit group given"));
    }
    let mut out = Vec::with_capacity(groups.len());
    for (k, g) in groups.iter().enumerate() {
        if g.is_empty() {
            return Err(Error::new(format!("groups: group {k} is empty")));
        }
        if let Some(&bad) = g.iter().find(|&&i| i as usize >= n) {
            return Err(Error::new(format!(
                "groups: group {k} refers to particle {bad}, outside 0..{n}"
            )));
        }
        let mut g = g.clone();
        g.sort_unstable();
        g.dedup();
        out.push(g);
    }
    Ok(out)
}
