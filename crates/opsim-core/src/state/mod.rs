//! The simulated state: particles, groups and bodies, and the planes they collide with.
//!
//! Structure of arrays, shared read-only by every solver; only [`State::add_body`] (validated,
//! transactional) and the world's validated setters change its structure. Solvers keep their
//! own scratch and caches ([`crate::op`], [`crate::physical`]) and write only positions,
//! velocities, orientations and the groups' warm-start rotations and plastic rest shapes.

mod build;
pub mod kinematic;

use crate::collision::Plane;
use crate::math::{Mat3, Quat, Real, Vec3};
use crate::shape_match::{Mode, RestShape};

/// Plasticity of a body's groups ([SM05] §4.4): yield threshold, creep rate (1/s) and maximum
/// plastic deformation, all on ‖S − I‖_F.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Plasticity {
    /// Deformation ‖S − I‖ above which the rest shape creeps.
    pub yield_: Real,
    /// Creep rate c_creep (1/s).
    pub creep: Real,
    /// Bound on ‖S_p − I‖.
    pub max: Real,
}

/// How a body's groups are formed.
#[derive(Clone, Debug)]
pub enum GroupSpec {
    /// One group per particle: itself plus its neighbours in this graph (undirected edges).
    Implicit(Vec<[u32; 2]>),
    /// Any subsets; every member takes the group's rotation; members shared by several explicit
    /// groups carry no ellipsoid term (free joints).
    Explicit(Vec<Vec<u32>>),
}

/// Everything that defines a body, validated by [`State::add_body`].
#[derive(Clone, Debug)]
pub struct BodySpec {
    /// Rest positions (m), which are also the initial positions.
    pub positions: Vec<Vec3>,
    /// Masses (kg); 0 pins a particle (it keeps the body's mean mass as shape-matching weight).
    pub masses: Vec<Real>,
    /// Pin flags (in addition to zero masses).
    pub pinned: Vec<bool>,
    /// Rest (= initial) orientations; identity when absent.
    pub orientations: Option<Vec<Quat>>,
    /// Ellipsoid radii (a, b, c) in m; for non-oriented particles `a` is the collision radius.
    pub radii: Vec<Vec3>,
    /// Oriented particles (ellipsoid terms in the moment matrix, orientation integrated).
    pub oriented: bool,
    /// Groups.
    pub groups: GroupSpec,
    /// Goal mode.
    pub mode: Mode,
    /// β of the linear and quadratic modes, in [0, 1].
    pub beta: Real,
    /// Stiffness α per particle, in [0, 1].
    pub alpha: Vec<Real>,
    /// Plasticity, if any.
    pub plasticity: Option<Plasticity>,
    /// Spring stiffness k per unit mass (1/s²) of the physical integrator: one value for every
    /// group of the body, or one per group; `None` gives
    /// [`crate::settings::DEFAULT_STIFFNESS`].
    pub stiffness: Option<Vec<Real>>,
}

/// Particle range and group range of a body inside the world.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct BodyRange {
    /// First particle.
    pub start: usize,
    /// Number of particles.
    pub count: usize,
    /// First group.
    pub group_start: usize,
    /// Number of groups.
    pub group_count: usize,
    /// Implicit groups (one per particle, centred on it) rather than explicit ones.
    pub implicit: bool,
    /// Takes part in particle–particle contact (with other bodies and itself); on by default.
    pub contact: bool,
}

impl BodyRange {
    /// Particle indices.
    pub fn particles(&self) -> std::ops::Range<usize> {
        self.start..self.start + self.count
    }
    /// Group indices.
    pub fn groups(&self) -> std::ops::Range<usize> {
        self.group_start..self.group_start + self.group_count
    }
}

/// Particle state (structure of arrays).
#[derive(Clone, Debug, Default)]
pub struct Particles {
    /// Positions (m).
    pub x: Vec<Vec3>,
    /// Velocities (m/s).
    pub v: Vec<Vec3>,
    /// Rest positions (m).
    pub x_rest: Vec<Vec3>,
    /// Shape-matching weights (kg): the mass, or the body's mean mass for a pinned particle.
    pub weight: Vec<Real>,
    /// Pinned particles are moved only by their pin motion ([`kinematic`]), if any.
    pub pinned: Vec<bool>,
    /// Velocity of a pinned particle along its path during the current step (zero for a fixed
    /// pin and outside a step).
    pub pin_v: Vec<Vec3>,
    /// Orientations.
    pub q: Vec<Quat>,
    /// Rest orientations.
    pub q_rest: Vec<Quat>,
    /// Angular velocities (rad/s).
    pub omega: Vec<Vec3>,
    /// Ellipsoid radii (m).
    pub radii: Vec<Vec3>,
    /// Oriented flag.
    pub oriented: Vec<bool>,
    /// Stiffness α.
    pub alpha: Vec<Real>,
    /// Body index of each particle.
    pub body: Vec<u32>,
    /// The particle's ellipsoid term enters its groups' moment matrices (oriented, and not
    /// shared by several explicit groups).
    pub ell_on: Vec<bool>,
    /// (1/5) m D R̄ᵀ: the ellipsoid term is R · this.
    pub ell_basis: Vec<Mat3>,
    /// Rest ellipsoid moment (1/5) m R̄ D R̄ᵀ (zero for point particles).
    pub ell_rest: Vec<Mat3>,
    /// Rest position relative to its body's rest origin (its first particle).
    pub y_rest: Vec<Vec3>,
}

impl Particles {
    /// Number of particles.
    pub fn len(&self) -> usize {
        self.x.len()
    }
    /// No particles.
    pub fn is_empty(&self) -> bool {
        self.x.is_empty()
    }
    /// Current ellipsoid term (1/5) m R D R̄ᵀ of particle i (oriented particles).
    #[inline(always)]
    pub fn ellipsoid_term(&self, i: usize) -> Mat3 {
        crate::math::rot(&self.q[i]) * self.ell_basis[i]
    }
}

/// Packed 3×3 matrix and vector: the matrix column-major in the first 9 entries, the vector in
/// the last 3 (see [`pack`]). The fast path keeps its per-particle and per-group terms in this form
/// so that sums over groups and lattice box sums are plain 12-wide additions.
pub type Packed = [Real; 12];

/// Groups of all bodies, in compressed rows.
#[derive(Clone, Debug, Default)]
pub struct Groups {
    /// Row offsets into the membership arrays (len = groups + 1).
    pub offsets: Vec<usize>,
    /// Membership → particle.
    pub members: Vec<u32>,
    /// Membership → group.
    pub group_of: Vec<u32>,
    /// Current rest offsets q (plastically deformed).
    pub q: Vec<Vec3>,
    /// Original rest offsets q̄.
    pub q_bar: Vec<Vec3>,
    /// Membership carries its particle's ellipsoid term.
    pub use_ell: Vec<bool>,
    /// Rest data.
    pub rest: Vec<RestShape>,
    /// Mode per group.
    pub mode: Vec<Mode>,
    /// β per group.
    pub beta: Vec<Real>,
    /// Jacobi weight w_k.
    pub weight: Vec<Real>,
    /// Spring stiffness per unit mass k_k (1/s²) of the physical integrator.
    pub k: Vec<Real>,
    /// Rotation (warm start of the extraction, shared by both integrators).
    pub rot: Vec<Quat>,
    /// Plasticity per group.
    pub plastic: Vec<Option<Plasticity>>,
    /// Plastic deformation S_p.
    pub sp: Vec<Mat3>,
    /// Particle → its memberships (row offsets, then membership ids sorted by group).
    pub p_offsets: Vec<usize>,
    /// See `p_offsets`.
    pub p_members: Vec<u32>,
    /// Particle → groups whose rotation it takes (row offsets, then group ids).
    pub o_offsets: Vec<usize>,
    /// See `o_offsets`.
    pub o_groups: Vec<u32>,
    /// Group takes the factored fast path (rigid or linear mode, no plasticity).
    pub fast: Vec<bool>,
    /// Rest centre relative to the body's rest origin.
    pub rest_center_rel: Vec<Vec3>,
    /// Body of each group.
    pub body: Vec<u32>,
    /// Group ids parallel to `p_members`.
    pub p_groups: Vec<u32>,
    /// Σ_k w_k over a particle's groups.
    pub p_wsum: Vec<Real>,
}

impl Groups {
    /// Members of group k.
    #[inline]
    pub fn range(&self, k: usize) -> std::ops::Range<usize> {
        self.offsets[k]..self.offsets[k + 1]
    }
    /// Memberships of particle i (indices into `p_members` / `p_groups`).
    #[inline]
    pub fn of_particle(&self, i: usize) -> std::ops::Range<usize> {
        self.p_offsets[i]..self.p_offsets[i + 1]
    }
    /// Number of groups.
    pub fn len(&self) -> usize {
        self.rest.len()
    }
    /// True when there are no groups.
    pub fn is_empty(&self) -> bool {
        self.rest.is_empty()
    }
}

/// Everything that is simulated.
#[derive(Clone, Debug, Default)]
pub struct State {
    /// Particles.
    pub particles: Particles,
    /// Groups.
    pub groups: Groups,
    /// Bodies (ranges).
    pub bodies: Vec<BodyRange>,
    /// Collision planes.
    pub planes: Vec<Plane>,
    /// Pin motions and attachments.
    pub kin: kinematic::Kinematics,
    /// Incremented whenever the structure changes (bodies, pins, stiffness): solvers key their
    /// caches on it.
    pub revision: u64,
    /// Lattice sites (integer coordinates) of a body's particles where its sampling gave them
    /// (`World::set_lattice_sites`), by body index: lets the position-based solver take its
    /// box-sum path for a body whose positions are not on axis-aligned lattice levels.
    pub lattice_sites: std::collections::BTreeMap<usize, std::sync::Arc<Vec<[u32; 3]>>>,
}

impl State {
    /// Number of particles.
    pub fn len(&self) -> usize {
        self.particles.len()
    }
    /// True when there are no particles.
    pub fn is_empty(&self) -> bool {
        self.particles.is_empty()
    }
    /// One projection of the attachments ([`kinematic`]) for a step of length h (`fresh`: see
    /// [`kinematic::project_links`]).
    pub(crate) fn project_links(&mut self, h: Real, fresh: bool) {
        if self.kin.links.is_empty() {
            return;
        }
        let p = &mut self.particles;
        kinematic::project_links(
            &self.kin.links,
            &mut self.kin.lambda,
            &mut p.x,
            &p.weight,
            &p.pinned,
            h,
            fresh,
        );
    }
    /// Rest origin of body b (its first particle's rest position).
    #[inline]
    pub fn body_rest_origin(&self, b: usize) -> Vec3 {
        self.particles.x_rest[self.bodies[b].start]
    }
}

/// Lattice sites for a body of `count` particles ([`State::lattice_sites`]): one per particle,
/// every coordinate below 2³⁰ (so that the grid's extent and site indices cannot overflow).
pub fn check_lattice_sites(count: usize, sites: &[[u32; 3]]) -> crate::error::Result<()> {
    use crate::error::Error;
    if sites.len() != count {
        return Err(Error::new(format!(
            "lattice_sites: expected {count} sites (one per particle), got {}",
            sites.len()
        )));
    }
    if let Some((r, s)) = sites
        .iter()
        .enumerate()
        .find(|(_, s)| s.iter().any(|&v| v >= 1 << 30))
    {
        return Err(Error::new(format!(
            "lattice_sites: coordinates must be below 2^30, got {s:?} at row {r}"
        )));
    }
    Ok(())
}

/// A matrix and a vector as 12 numbers (column-major matrix first).
#[inline]
pub fn pack(m: &Mat3, v: &Vec3) -> Packed {
    let mut out = [0.0; 12];
    out[..9].copy_from_slice(m.as_slice());
    out[9..].copy_from_slice(v.as_slice());
    out
}

/// Inverse of [`pack`].
#[inline]
pub fn unpack(a: &Packed) -> (Mat3, Vec3) {
    (
        Mat3::from_column_slice(&a[..9]),
        Vec3::new(a[9], a[10], a[11]),
    )
}

/// acc += v, entry by entry.
#[inline(always)]
pub fn add12(acc: &mut Packed, v: &Packed) {
    for t in 0..12 {
        acc[t] += v[t];
    }
}
