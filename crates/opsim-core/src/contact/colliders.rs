//! Static and kinematic colliders: spheres, boxes, capsules, planes (infinite half-spaces or
//! finite two-sided rectangles) and triangle meshes, fixed or moved by a script.
//!
//! Geometry queries (closest point, BVH traversal of meshes, ray casts) are parry's
//! (`parry3d-f64`, the collision layer of rapier); everything else — poses, motion, the
//! projection of a particle and its friction — is here, in the collider's local frame, so that
//! a moving collider is a fixed one seen by a particle that moves relative to it.
//!
//! **Projection.** With the collider's pose P₀ at the start of the step and P₁ now, a particle
//! whose centre was at x_s and is at x is seen at a = P₀⁻¹ x_s and b = P₁⁻¹ x. Its extent along a
//! unit normal n is its support distance s(n) (the radius of a sphere; √(nᵀ R D² Rᵀ n) for an
//! ellipsoid, exact for flat surfaces, the extent along the normal at the centre's closest point
//! otherwise). Two tests, in this order:
//!
//! 1. *swept*: the segment a → b is cast against the shape (parry ray cast); if the centre
//!    crossed the surface during the step, b is put back on the side of a, at s(n) above the
//!    plane of the surface it crossed (n the hit normal turned toward a). This is what stops
//!    thin colliders from being tunnelled: a particle at 10 m/s and Δt = 1/30 s moves 33 cm in
//!    a step, thirty times the thickness of a 1 cm plate;
//! 2. *closest point*: within a bound (the particle's largest radius), b's closest surface point
//!    c; b moves to c + s(n) n, with n from c toward b (from b toward c inside a solid).
//!
//! Spheres, boxes, capsules, infinite planes and closed meshes given as solid have an inside;
//! finite planes and other meshes (open ones included) are two-sided shells: a particle stays
//! on the side it came from.
//!
//! **Friction** (position-based Coulomb, Macklin et al. 2014, with the budget of
//! [`crate::contact::pairs`]): the tangential part t of b − a (the displacement relative to the
//! collider's surface) is removed if F + |t| ≤ μ Λ (static), otherwise shortened by at most
//! μ Λ − F (kinetic), Λ the particle's depth corrected over the step's passes so far and F the
//! friction they applied. On a 30° mesh ramp a sliding box's acceleration matches
//! g (sin θ − μ cos θ) (tested to 5 %, measured within 2e-4 relative); with the pass's own depth as
//! the budget (the planes' rule) a box with μ = 0.8 crept 0.4 mm in 1.5 s.

use crate::error::{Error, Result};
use crate::math::{Quat, Real, Vec3};
use nalgebra::{Isometry3, Translation3};
use parry3d_f64::math::Vector as PVec;
use parry3d_f64::query::Ray;
use parry3d_f64::shape::{SharedShape, TriMeshFlags};

/// Largest coordinate or size of a collider (m), as for bodies.
const MAX_SIZE: Real = 1e15;

/// The geometry of a collider, in its local frame.
#[derive(Clone, Debug, PartialEq)]
pub enum ColliderShape {
    /// Sphere of this radius about the origin.
    Sphere {
        /// Radius (m).
        radius: Real,
    },
    /// Box with these half-extents about the origin.
    Box {
        /// Half-extents (m).
        half_extents: Vec3,
    },
    /// Capsule: the segment from (0, 0, −half_length) to (0, 0, half_length) grown by `radius`.
    Capsule {
        /// Half the length of the axis segment (m).
        half_length: Real,
        /// Radius (m).
        radius: Real,
    },
    /// Infinite plane z = 0 whose solid side is z < 0 (a half-space).
    Plane,
    /// Finite two-sided rectangle |x| ≤ half_x, |y| ≤ half_y in the plane z = 0.
    Rect {
        /// Half-size along x (m).
        half_x: Real,
        /// Half-size along y (m).
        half_y: Real,
    },
    /// Triangle mesh; `solid`: closed, consistently oriented with outward normals (it has an
    /// inside); otherwise a two-sided shell.
    Mesh {
        /// Vertices (m).
        vertices: Vec<Vec3>,
        /// Triangles (vertex indices).
        triangles: Vec<[u32; 3]>,
        /// Closed and outward-oriented: particles inside are pushed out.
        solid: bool,
    },
}

impl ColliderShape {
    /// Name of the kind ("sphere", "box", "capsule", "plane", "rect", "mesh").
    pub fn kind(&self) -> &'static str {
        match self {
            ColliderShape::Sphere { .. } => "sphere",
            ColliderShape::Box { .. } => "box",
            ColliderShape::Capsule { .. } => "capsule",
            ColliderShape::Plane => "plane",
            ColliderShape::Rect { .. } => "rect",
            ColliderShape::Mesh { .. } => "mesh",
        }
    }
}

pub use crate::state::kinematic::{Keyframe, Motion};

/// Everything that defines a collider, validated by [`Collider::new`].
#[derive(Clone, Debug, PartialEq)]
pub struct ColliderDesc {
    /// Geometry in the local frame.
    pub shape: ColliderShape,
    /// Position of the local origin (m).
    pub position: Vec3,
    /// Rotation of the local frame.
    pub rotation: Quat,
    /// Coulomb friction coefficient μ ≥ 0 (static and kinetic).
    pub friction: Real,
    /// Motion.
    pub motion: Motion,
}

impl ColliderDesc {
    /// A fixed collider with friction μ at a pose.
    pub fn fixed(shape: ColliderShape, position: Vec3, rotation: Quat, friction: Real) -> Self {
        ColliderDesc {
            shape,
            position,
            rotation,
            friction,
            motion: Motion::Fixed,
        }
    }
}

/// Pose (rigid transform local → world).
pub type Pose = Isometry3<Real>;

/// A validated collider with its parry shape and this step's poses.
#[derive(Clone)]
pub struct Collider {
    desc: ColliderDesc,
    shape: SharedShape,
    /// The closed-form queries of a primitive ([`Prim`]); None: parry's (meshes, rectangles).
    prim: Option<Prim>,
    solid: bool,
    /// Local bounding box (not for the half-space, which has none).
    aabb: Option<(Vec3, Vec3)>,
    /// World time it was added (the origin of a velocity motion).
    t_added: Real,
    /// Pose at the start of the step and at its end.
    pub(crate) pose0: Pose,
    pub(crate) pose1: Pose,
    /// World bounding box of the collider at both poses (None: unbounded).
    world_box: Option<(Vec3, Vec3)>,
}

impl std::fmt::Debug for Collider {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Collider")
            .field("desc", &self.desc)
            .field("solid", &self.solid)
            .finish()
    }
}

#[inline]
fn pv(v: &Vec3) -> PVec {
    PVec::new(v.x, v.y, v.z)
}
#[inline]
fn nv(v: PVec) -> Vec3 {
    Vec3::new(v.x, v.y, v.z)
}

fn finite_vec(name: &str, v: &Vec3) -> Result<()> {
    if !v.iter().all(|c| c.is_finite() && c.abs() <= MAX_SIZE) {
        return Err(Error::new(format!(
            "{name}: must be finite with |components| <= {MAX_SIZE:e}, got {:?}",
            v.as_slice()
        )));
    }
    Ok(())
}

fn size(name: &str, v: Real, zero_ok: bool) -> Result<()> {
    let ok = v.is_finite() && v <= MAX_SIZE && (v > 0.0 || (zero_ok && v == 0.0));
    if !ok {
        let rule = if zero_ok { ">= 0" } else { "> 0" };
        return Err(Error::new(format!(
            "{name}: must be finite, {rule} and <= {MAX_SIZE:e} m, got {v}"
        )));
    }
    Ok(())
}

fn unit_quat(name: &str, q: &Quat) -> Result<()> {
    if !q.coords.iter().all(|v| v.is_finite()) || (q.norm() - 1.0).abs() > 1e-6 {
        return Err(Error::new(format!(
            "{name}: must be a finite unit quaternion"
        )));
    }
    Ok(())
}

/// Every undirected edge used by exactly two triangles, once in each direction.
fn closed_and_consistent(triangles: &[[u32; 3]]) -> bool {
    let mut directed: Vec<(u32, u32)> = Vec::with_capacity(3 * triangles.len());
    for t in triangles {
        for e in 0..3 {
            directed.push((t[e], t[(e + 1) % 3]));
        }
    }
    directed.sort_unstable();
    if directed.windows(2).any(|w| w[0] == w[1]) {
        return false; // an edge twice in the same direction: inconsistent or non-manifold
    }
    directed
        .iter()
        .all(|&(a, b)| directed.binary_search(&(b, a)).is_ok())
}

/// Six times the signed volume enclosed by a mesh (positive for outward normals).
fn signed_volume6(v: &[Vec3], triangles: &[[u32; 3]]) -> Real {
    triangles
        .iter()
        .map(|t| {
            let (a, b, c) = (v[t[0] as usize], v[t[1] as usize], v[t[2] as usize]);
            a.dot(&b.cross(&c))
        })
        .sum()
}

fn build_shape(shape: &ColliderShape) -> Result<(SharedShape, bool)> {
    Ok(match shape {
        ColliderShape::Sphere { radius } => {
            size("radius", *radius, false)?;
            (SharedShape::ball(*radius), true)
        }
        ColliderShape::Box { half_extents } => {
            for (c, v) in ["x", "y", "z"].iter().zip(half_extents.iter()) {
                size(&format!("half_extents.{c}"), *v, false)?;
            }
            let h = half_extents;
            (SharedShape::cuboid(h.x, h.y, h.z), true)
        }
        ColliderShape::Capsule {
            half_length,
            radius,
        } => {
            size("half_length", *half_length, true)?;
            size("radius", *radius, false)?;
            (SharedShape::capsule_z(*half_length, *radius), true)
        }
        ColliderShape::Plane => (SharedShape::halfspace(PVec::new(0.0, 0.0, 1.0)), true),
        ColliderShape::Rect { half_x, half_y } => {
            size("half_x", *half_x, false)?;
            size("half_y", *half_y, false)?;
            let (x, y) = (*half_x, *half_y);
            let v = vec![
                PVec::new(-x, -y, 0.0),
                PVec::new(x, -y, 0.0),
                PVec::new(x, y, 0.0),
                PVec::new(-x, y, 0.0),
            ];
            let mesh = SharedShape::trimesh(v, vec![[0, 1, 2], [0, 2, 3]])
                .map_err(|e| Error::new(format!("rect: {e}")))?;
            (mesh, false)
        }
        ColliderShape::Mesh {
            vertices,
            triangles,
            solid,
        } => {
            if vertices.is_empty() || triangles.is_empty() {
                return Err(Error::new(
                    "mesh: needs at least one triangle and its vertices",
                ));
            }
            if let Some(i) = vertices
                .iter()
                .position(|p| !p.iter().all(|c| c.is_finite() && c.abs() <= MAX_SIZE))
            {
                return Err(Error::new(format!(
                    "mesh: vertex {i} is {:?}; vertices must be finite within ±{MAX_SIZE:e} m",
                    vertices[i].as_slice()
                )));
            }
            let nv_ = vertices.len();
            if let Some((k, t)) = triangles
                .iter()
                .enumerate()
                .find(|(_, t)| t.iter().any(|&i| i as usize >= nv_))
            {
                return Err(Error::new(format!(
                    "mesh: triangle {k} {t:?} refers to a vertex outside 0..{nv_}"
                )));
            }
            let area = |t: &[u32; 3]| {
                let (a, b, c) = (
                    vertices[t[0] as usize],
                    vertices[t[1] as usize],
                    vertices[t[2] as usize],
                );
                (b - a).cross(&(c - a)).norm()
            };
            let tris: Vec<[u32; 3]> = triangles
                .iter()
                .filter(|t| area(t) > 0.0)
                .cloned()
                .collect();
            if tris.is_empty() {
                return Err(Error::new("mesh: every triangle is degenerate (zero area)"));
            }
            if *solid {
                if tris.len() != triangles.len() || !closed_and_consistent(&tris) {
                    return Err(Error::new(
                        "mesh: solid=true needs a closed mesh whose triangles are consistently \
                         oriented (each edge shared by two triangles in opposite directions, \
                         no degenerate triangle); pass solid=false for a two-sided surface",
                    ));
                }
                if signed_volume6(vertices, &tris) <= 0.0 {
                    return Err(Error::new(
                        "mesh: solid=true needs outward-facing triangles (the enclosed volume \
                         is negative: reverse the triangles' winding)",
                    ));
                }
            }
            let flags = if *solid {
                TriMeshFlags::ORIENTED
            } else {
                TriMeshFlags::empty()
            };
            let v: Vec<PVec> = vertices.iter().map(pv).collect();
            let mesh = SharedShape::trimesh_with_flags(v, tris, flags)
                .map_err(|e| Error::new(format!("mesh: {e}")))?;
            (mesh, *solid)
        }
    })
}

impl Collider {
    /// Validate a description and build the collider (added at world time `t`).
    pub fn new(desc: ColliderDesc, t: Real) -> Result<Collider> {
        finite_vec("position", &desc.position)?;
        unit_quat("rotation", &desc.rotation)?;
        if !(desc.friction >= 0.0 && desc.friction.is_finite()) {
            return Err(Error::new(format!(
                "friction: must be finite and >= 0, got {}",
                desc.friction
            )));
        }
        crate::state::kinematic::check_motion(&desc.motion)?;
        let (shape, solid) = build_shape(&desc.shape)?;
        let aabb = if desc.shape == ColliderShape::Plane {
            None
        } else {
            let bb = shape.compute_local_aabb();
            Some((nv(bb.mins), nv(bb.maxs)))
        };
        let prim = Prim::of(&desc.shape);
        let mut c = Collider {
            desc,
            shape,
            prim,
            solid,
            aabb,
            t_added: t,
            pose0: Pose::identity(),
            pose1: Pose::identity(),
            world_box: None,
        };
        c.set_step(t, t);
        Ok(c)
    }

    /// The description it was built from.
    pub fn desc(&self) -> &ColliderDesc {
        &self.desc
    }

    /// True when the collider has an inside (solid primitives and solid meshes).
    pub fn solid(&self) -> bool {
        self.solid
    }

    /// The parry shape (local frame).
    pub fn shape(&self) -> &SharedShape {
        &self.shape
    }

    /// Pose (local → world) at world time t.
    pub fn pose_at(&self, t: Real) -> Pose {
        let d = &self.desc;
        let make = |p: Vec3, q: Quat| Pose::from_parts(Translation3::from(p), q);
        match &d.motion {
            Motion::Fixed => make(d.position, d.rotation),
            Motion::Velocity { linear, angular } => {
                let tau = t - self.t_added;
                let q = crate::math::integrate_quat(&d.rotation, angular, tau);
                make(d.position + linear * tau, q)
            }
            Motion::Keyframes(k) => {
                let (p, q) = crate::math::keyframe_at(k, t, |f| (f.time, f.position, f.rotation));
                make(p, q)
            }
        }
    }

    /// Set this step's poses: at the start (world time t0) and the end (t1).
    pub(crate) fn set_step(&mut self, t0: Real, t1: Real) {
        self.pose0 = self.pose_at(t0);
        self.pose1 = self.pose_at(t1);
        self.world_box = self.aabb.map(|(lo, hi)| {
            let (mut wlo, mut whi) = (Vec3::repeat(Real::INFINITY), Vec3::repeat(-Real::INFINITY));
            for pose in [&self.pose0, &self.pose1] {
                for k in 0..8 {
                    let c = Vec3::new(
                        if k & 1 == 0 { lo.x } else { hi.x },
                        if k & 2 == 0 { lo.y } else { hi.y },
                        if k & 4 == 0 { lo.z } else { hi.z },
                    );
                    let w = pose.transform_point(&c.into()).coords;
                    wlo = wlo.inf(&w);
                    whi = whi.sup(&w);
                }
            }
            (wlo, whi)
        });
    }

    /// False when the segment from `a` to `b` grown by `bound` misses the collider's world box
    /// for this step (both poses; a collider turning far within one step may be missed).
    #[inline]
    pub(crate) fn may_touch(&self, a: &Vec3, b: &Vec3, bound: Real) -> bool {
        match &self.world_box {
            None => true,
            Some((lo, hi)) => {
                (0..3).all(|k| a[k].max(b[k]) + bound >= lo[k] && a[k].min(b[k]) - bound <= hi[k])
            }
        }
    }

    /// Where the segment from `a` to `a + dir` (local frame) first enters the surface from
    /// outside: (fraction of the segment, unnormalised surface normal); None when it does not,
    /// or when `a` is inside a solid (or on its surface) already.
    #[inline]
    fn entry(&self, a: &Vec3, dir: &Vec3) -> Option<(Real, Vec3)> {
        if let Some(p) = &self.prim {
            return p.entry(a, dir);
        }
        let shape = self.shape.as_ref();
        let hit =
            shape.cast_local_ray_and_get_normal(&Ray::new(pv(a), pv(dir)), 1.0, self.solid)?;
        let started_inside = hit.time_of_impact <= 0.0
            || (self.solid && shape.project_local_point(pv(a), false).is_inside);
        (!started_inside).then(|| (hit.time_of_impact, nv(hit.normal)))
    }

    /// Closest surface point to `b` (local frame) and whether `b` is inside (or on the surface
    /// of) the shape, if it lies within `max_dist` of `b`.
    #[inline]
    fn closest(&self, b: &Vec3, max_dist: Real) -> Option<(Vec3, bool)> {
        let (cp, inside) = match &self.prim {
            Some(p) => p.project(b),
            None => {
                let proj = self
                    .shape
                    .project_local_point_with_max_dist(pv(b), false, max_dist)?;
                return Some((nv(proj.point), proj.is_inside));
            }
        };
        ((cp - b).norm_squared() <= max_dist * max_dist).then_some((cp, inside))
    }

    /// Velocity (m/s) of the collider's material point at world position p during this step.
    pub(crate) fn point_velocity(&self, p: &Vec3, h: Real) -> Vec3 {
        let local = self.pose1.inverse_transform_point(&(*p).into());
        let before = self.pose0.transform_point(&local);
        (p - before.coords) / h
    }
}

/// Closed-form local queries of the solid primitives (spheres, boxes, capsules, the infinite
/// plane), the same as parry's `project_local_point(_, false)` and solid ray casts but
/// without the dispatch through `dyn Shape` and the generic paths: in a pile in a bin of box
/// colliders most particles near a wall are a clamp and a few comparisons away from their
/// answer. A point on the surface counts as inside, as in parry. Checked against parry on
/// random points and segments (`tests::primitives_agree_with_parry`).
#[derive(Clone, Copy, Debug, PartialEq)]
enum Prim {
    Sphere(Real),
    Box(Vec3),
    /// Half length along z, radius.
    Capsule(Real, Real),
    Plane,
}

impl Prim {
    fn of(shape: &ColliderShape) -> Option<Prim> {
        match shape {
            ColliderShape::Sphere { radius } => Some(Prim::Sphere(*radius)),
            ColliderShape::Box { half_extents } => Some(Prim::Box(*half_extents)),
            ColliderShape::Capsule {
                half_length,
                radius,
            } => Some(Prim::Capsule(*half_length, *radius)),
            ColliderShape::Plane => Some(Prim::Plane),
            _ => None,
        }
    }

    /// Closest surface point to p and whether p is inside or on the surface.
    #[inline]
    fn project(&self, p: &Vec3) -> (Vec3, bool) {
        match *self {
            Prim::Sphere(r) => ball_project(&Vec3::zeros(), r, p),
            Prim::Capsule(hl, r) => {
                let c = Vec3::new(0.0, 0.0, p.z.clamp(-hl, hl));
                ball_project(&c, r, p)
            }
            Prim::Plane => (Vec3::new(p.x, p.y, 0.0), p.z <= 0.0),
            Prim::Box(h) => {
                let q = Vec3::new(
                    p.x.clamp(-h.x, h.x),
                    p.y.clamp(-h.y, h.y),
                    p.z.clamp(-h.z, h.z),
                );
                if q != *p {
                    return (q, false);
                }
                // Inside: onto the nearest face.
                let mut best = (Real::INFINITY, 0, 0.0);
                for k in 0..3 {
                    let up = h[k] - p[k];
                    let down = h[k] + p[k];
                    if up < best.0 {
                        best = (up, k, h[k]);
                    }
                    if down < best.0 {
                        best = (down, k, -h[k]);
                    }
                }
                let mut q = *p;
                q[best.1] = best.2;
                (q, true)
            }
        }
    }

    /// First entry of the segment a → a + dir into the solid from outside: (fraction in
    /// [0, 1], outward normal); None when it misses or `a` is inside or on the surface.
    #[inline]
    fn entry(&self, a: &Vec3, dir: &Vec3) -> Option<(Real, Vec3)> {
        match *self {
            Prim::Sphere(r) => ball_entry(&Vec3::zeros(), r, a, dir),
            Prim::Plane => {
                if a.z <= 0.0 || dir.z >= 0.0 {
                    return None;
                }
                let t = a.z / -dir.z;
                (t <= 1.0).then(|| (t, Vec3::z()))
            }
            Prim::Box(h) => {
                if (0..3).all(|k| a[k].abs() <= h[k]) {
                    return None;
                }
                // Slabs: the entry is the latest of the three entering times.
                let (mut t0, mut t1, mut axis) = (0.0, 1.0, 3);
                for k in 0..3 {
                    if dir[k] == 0.0 {
                        if a[k].abs() > h[k] {
                            return None;
                        }
                        continue;
                    }
                    let inv = 1.0 / dir[k];
                    let (mut lo, mut hi) = ((-h[k] - a[k]) * inv, (h[k] - a[k]) * inv);
                    if lo > hi {
                        std::mem::swap(&mut lo, &mut hi);
                    }
                    if lo > t0 {
                        t0 = lo;
                        axis = k;
                    }
                    t1 = hi.min(t1);
                    if t0 > t1 {
                        return None;
                    }
                }
                if axis == 3 {
                    return None; // a is outside, so some slab is entered after 0
                }
                let mut n = Vec3::zeros();
                n[axis] = -dir[axis].signum();
                Some((t0, n))
            }
            Prim::Capsule(hl, r) => {
                let (_, inside) = self.project(a);
                if inside {
                    return None;
                }
                // The union of the two end balls and the finite cylinder: the first entry
                // into any of them (a is outside all three).
                let mut best: Option<(Real, Vec3)> = None;
                let mut take = |h: Option<(Real, Vec3)>| {
                    if let Some(h) = h {
                        if best.is_none_or(|b| h.0 < b.0) {
                            best = Some(h);
                        }
                    }
                };
                take(ball_entry(&Vec3::new(0.0, 0.0, -hl), r, a, dir));
                take(ball_entry(&Vec3::new(0.0, 0.0, hl), r, a, dir));
                let (qa, qd) = (a.xy(), dir.xy());
                let qq = qd.norm_squared();
                let qa2 = qa.norm_squared();
                if qq > 0.0 && qa2 > r * r {
                    let b = qa.dot(&qd);
                    let disc = b * b - qq * (qa2 - r * r);
                    if disc >= 0.0 && b < 0.0 {
                        let t = (-b - disc.sqrt()) / qq;
                        let z = a.z + t * dir.z;
                        if (0.0..=1.0).contains(&t) && z.abs() <= hl {
                            let pt = a + t * dir;
                            take(Some((t, Vec3::new(pt.x, pt.y, 0.0))));
                        }
                    }
                }
                best
            }
        }
    }
}

/// Closest point on the sphere (centre c, radius r) to p and whether p is inside or on it.
#[inline]
fn ball_project(c: &Vec3, r: Real, p: &Vec3) -> (Vec3, bool) {
    let d = p - c;
    let l2 = d.norm_squared();
    let inside = l2 <= r * r;
    if l2 == 0.0 {
        return (c + Vec3::new(0.0, 0.0, r), true);
    }
    (c + d * (r / l2.sqrt()), inside)
}

/// First entry of the segment a → a + dir into the ball (c, r) from outside.
#[inline]
fn ball_entry(c: &Vec3, r: Real, a: &Vec3, dir: &Vec3) -> Option<(Real, Vec3)> {
    let m = a - c;
    let c2 = m.norm_squared() - r * r;
    if c2 <= 0.0 {
        return None;
    }
    let b = m.dot(dir);
    let dd = dir.norm_squared();
    if b >= 0.0 || dd == 0.0 {
        return None;
    }
    let disc = b * b - dd * c2;
    if disc < 0.0 {
        return None;
    }
    let t = (-b - disc.sqrt()) / dd;
    (t <= 1.0).then(|| (t, m + t * dir))
}

/// Outcome of projecting one particle out of one collider.
#[derive(Clone, Copy, Debug)]
pub struct Touch {
    /// Contact normal (world, unit, pointing from the collider toward the particle).
    pub normal: Vec3,
    /// Depth corrected (m).
    pub depth: Real,
}

/// Project one particle (centre `x` now, `xs` at the start of the step) out of a collider,
/// with friction. `support(n)` is the particle's extent along a world unit normal; `bound` its
/// largest radius; `acc` the particle's normal depth Λ and friction F against colliders over
/// the step's earlier passes, updated. Returns the contact, if any.
pub fn project_particle(
    c: &Collider,
    x: &mut Vec3,
    xs: &Vec3,
    support: impl Fn(&Vec3) -> Real,
    bound: Real,
    acc: &mut [Real; 2],
) -> Option<Touch> {
    let a = c.pose0.inverse_transform_point(&(*xs).into()).coords;
    let mut b = c.pose1.inverse_transform_point(&(*x).into()).coords;
    if let Some((lo, hi)) = &c.aabb {
        let smin = a.inf(&b);
        let smax = a.sup(&b);
        if (0..3).any(|k| smax[k] + bound < lo[k] || smin[k] - bound > hi[k]) {
            return None;
        }
    }
    let rot = c.pose1.rotation;
    let support_local = |n: &Vec3| support(&(rot * n));
    let mut touch: Option<(Vec3, Real)> = None;
    // 1. swept: did the centre cross the surface during the step?
    let dir = b - a;
    if dir.norm_squared() > 0.0 {
        if let Some((toi, n_hit)) = c.entry(&a, &dir) {
            let nn = n_hit.norm();
            if nn > 0.0 {
                let p_hit = a + toi * dir;
                let mut n = n_hit / nn;
                if n.dot(&(a - p_hit)) < 0.0 {
                    n = -n;
                }
                let s = support_local(&n);
                let h = (b - p_hit).dot(&n);
                if h < s {
                    b += (s - h) * n;
                    touch = Some((n, s - h));
                }
            }
        }
    }
    // 2. closest point, within the particle's bound.
    if let Some((cp, is_inside)) = c.closest(&b, bound) {
        let diff = b - cp;
        let dist = diff.norm();
        let inside = c.solid && is_inside;
        let n = if dist > 0.0 {
            Some(if inside { -diff / dist } else { diff / dist })
        } else {
            // On the surface: the side the particle came from.
            let back = a - cp;
            (back.norm() > 0.0).then(|| back / back.norm())
        };
        if let Some(n) = n {
            let s = support_local(&n);
            let depth = if inside { dist + s } else { s - dist };
            if depth > 0.0 {
                b = cp + s * n;
                let total = touch.map_or(0.0, |t| t.1) + depth;
                touch = Some((n, total));
            }
        }
    }
    let (n, depth) = touch?;
    let mu = c.desc.friction;
    acc[0] += depth;
    if mu > 0.0 {
        let dx = b - a;
        let tang = dx - dx.dot(&n) * n;
        let t = tang.norm();
        if acc[1] + t <= mu * acc[0] {
            b -= tang;
            acc[1] += t;
        } else if t > 0.0 {
            let r = (mu * acc[0] - acc[1]).clamp(0.0, t);
            b -= tang * (r / t);
            acc[1] += r;
        }
    }
    *x = c.pose1.transform_point(&b.into()).coords;
    Some(Touch {
        normal: rot * n,
        depth,
    })
}

/// The contact of a particle with a collider as one linear row for the physical integrator's
/// constrained solve ([`crate::physical`]): with c the closest surface point to the centre `x`
/// (collider at its end-of-step pose) and n the unit normal from c toward x (from x toward c
/// inside a solid; the side the particle came from when x is on the surface), the particle
/// stays in the half-space n·y ≥ n·c + s(n) tangent to the surface at c. Returns (n, n·c +
/// s(n), the start-of-step position carried with the collider P₁P₀⁻¹ x_s: the target of
/// sticking friction); None when the centre is farther than `bound` plus its support from the
/// surface (the contact is gone).
pub(crate) fn linear_row(
    c: &Collider,
    x: &Vec3,
    xs: &Vec3,
    support: impl Fn(&Vec3) -> Real,
    bound: Real,
) -> Option<(Vec3, Real, Vec3)> {
    let a = c.pose0.inverse_transform_point(&(*xs).into()).coords;
    let b = c.pose1.inverse_transform_point(&(*x).into()).coords;
    let (cp, is_inside) = c.closest(&b, 2.0 * bound)?;
    let diff = b - cp;
    let dist = diff.norm();
    let inside = c.solid && is_inside;
    let n = if dist > 0.0 {
        if inside {
            -diff / dist
        } else {
            diff / dist
        }
    } else {
        let back = a - cp;
        let l = back.norm();
        if l == 0.0 {
            return None;
        }
        back / l
    };
    let rot = c.pose1.rotation;
    let nw = rot * n;
    let cw = c.pose1.transform_point(&cp.into()).coords;
    let carried = c.pose1.transform_point(&a.into()).coords;
    Some((nw, nw.dot(&cw) + support(&nw), carried))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The closed-form primitive queries give parry's answers: closest points and inside flags
    /// on random points around each primitive, and the entry of random segments.
    #[test]
    fn primitives_agree_with_parry() {
        let mut s: u64 = 99;
        let mut rnd = move || {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (s >> 11) as f64 / (1u64 << 53) as f64
        };
        let shapes = [
            ColliderShape::Sphere { radius: 0.3 },
            ColliderShape::Box {
                half_extents: Vec3::new(0.2, 0.5, 0.05),
            },
            ColliderShape::Capsule {
                half_length: 0.4,
                radius: 0.15,
            },
            ColliderShape::Capsule {
                half_length: 0.0,
                radius: 0.2,
            },
            ColliderShape::Plane,
        ];
        let (mut hits, mut insides) = (0, 0);
        for shape in &shapes {
            let (parry, _) = build_shape(shape).unwrap();
            let prim = Prim::of(shape).unwrap();
            for _ in 0..20_000 {
                let p = Vec3::new(rnd() - 0.5, rnd() - 0.5, rnd() - 0.5) * 1.4;
                let (cp, inside) = prim.project(&p);
                let proj = parry.project_local_point(pv(&p), false);
                assert_eq!(inside, proj.is_inside, "{shape:?} at {p:?}");
                insides += inside as usize;
                // Inside a box two faces can be nearly as close: compare the distances there.
                let (dg, dw) = ((cp - p).norm(), (nv(proj.point) - p).norm());
                assert!((dg - dw).abs() < 1e-12, "{shape:?} at {p:?}: {dg} vs {dw}");
                if !matches!(prim, Prim::Box(_)) || !inside {
                    assert!((cp - nv(proj.point)).norm() < 1e-12, "{shape:?} at {p:?}");
                }
                let dir = Vec3::new(rnd() - 0.5, rnd() - 0.5, rnd() - 0.5) * 1.5;
                let got = prim.entry(&p, &dir);
                let hit =
                    parry.cast_local_ray_and_get_normal(&Ray::new(pv(&p), pv(&dir)), 1.0, true);
                let want = hit.filter(|h| h.time_of_impact > 0.0 && !proj.is_inside);
                match (got, want) {
                    (None, None) => {}
                    (Some((t, n)), Some(h)) => {
                        hits += 1;
                        assert!(
                            (t - h.time_of_impact).abs() < 1e-9,
                            "{shape:?} {p:?} {dir:?}"
                        );
                        let (n, m) = (n.normalize(), nv(h.normal).normalize());
                        assert!(
                            (n - m).norm() < 1e-6,
                            "{shape:?} {p:?} {dir:?}: {n:?} {m:?}"
                        );
                    }
                    (g, w) => panic!("{shape:?} from {p:?} along {dir:?}: {g:?} vs {w:?}"),
                }
            }
        }
        assert!(
            hits > 3_000 && insides > 3_000,
            "{hits} hits, {insides} inside"
        );
    }
}
