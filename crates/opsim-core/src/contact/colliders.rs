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
        let mut c = Collider {
            desc,
            shape,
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

    /// Velocity (m/s) of the collider's material point at world position p during this step.
    pub(crate) fn point_velocity(&self, p: &Vec3, h: Real) -> Vec3 {
        let local = self.pose1.inverse_transform_point(&(*p).into());
        let before = self.pose0.transform_point(&local);
        (p - before.coords) / h
    }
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
    let shape = c.shape.as_ref();
    let mut touch: Option<(Vec3, Real)> = None;
    // 1. swept: did the centre cross the surface during the step?
    let dir = b - a;
    if dir.norm_squared() > 0.0 {
        let ray = Ray::new(pv(&a), pv(&dir));
        if let Some(hit) = shape.cast_local_ray_and_get_normal(&ray, 1.0, c.solid) {
            let started_inside = hit.time_of_impact <= 0.0
                || (c.solid && shape.project_local_point(pv(&a), false).is_inside);
            let n_hit = nv(hit.normal);
            let nn = n_hit.norm();
            if !started_inside && nn > 0.0 {
                let p_hit = a + hit.time_of_impact * dir;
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
    if let Some(proj) = shape.project_local_point_with_max_dist(pv(&b), false, bound) {
        let cp = nv(proj.point);
        let diff = b - cp;
        let dist = diff.norm();
        let inside = c.solid && proj.is_inside;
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
    let proj = c
        .shape
        .project_local_point_with_max_dist(pv(&b), false, 2.0 * bound)?;
    let cp = nv(proj.point);
    let diff = b - cp;
    let dist = diff.norm();
    let inside = c.solid && proj.is_inside;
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
