//! The simulation world: particles, groups, planes, and the Oriented Particles time step.
//!
//! One step of length Δt ([OP11] §4, `THEORY.md` §3):
//!
//! 1. predict: v += Δt g; x_p = x + Δt v; q_p = exp(ω Δt / 2) q;
//! 2. `iterations` rounds of shape matching: every group's goal map from its moment matrix, each
//!    particle moved toward its goals with stiffness α, orientations taken from the group
//!    rotation (an implicit group's centre particle; every member of an explicit group), then
//!    plane collisions;
//! 3. v = (x_p − x)/Δt, ω from q_p q⁻¹ (short arc), optional damping; plastic update of rest
//!    shapes ([SM05] §4.4).
//!
//! **Jacobi weights.** A particle i belonging to n_i groups is moved by
//! Δx_i = α Σ_k w_k (g_ik − x_i) with w_k = 1 / max_{j∈k} n_j. Where every member of a group has
//! the same count (the interior of a lattice) this is the plain average of [OP11]; at surfaces it
//! differs slightly, because the plain average 1/n_i does not conserve linear momentum there
//! (members of one group would take different fractions of its momentum-free correction). With a
//! common w_k per group, each group's correction Σ_j m_j (g_jk − x_j) = 0 is applied whole, so a
//! step without external forces conserves linear momentum exactly, and Σ_k w_k ≤ 1 keeps every
//! update a convex step toward the goals (unconditionally stable for α ≤ 1).
//!
//! **Determinism.** Groups and particles are processed in parallel with rayon, but every sum runs
//! over a fixed order (a particle's memberships are stored sorted by group), so results are
//! bit-identical for any number of threads.

use crate::collision::{collide, Plane};
use crate::error::{check_positive, check_unit_interval, Error, Result};
use crate::math::{angular_velocity, integrate_quat, Mat3, Quat, Real, Vec3};
use crate::neighbors::implicit_groups;
use crate::shape_match::{
    ellipsoid_moment, goal_map, moment, rest_from_offsets, rest_shape, GoalMap, Mat3x6, Mode,
    RestShape,
};
use crate::shape_match::{linear_blend, update_rotation};
use rayon::prelude::*;

const PAR_MIN: usize = 256;
/// Increment left after the iteration cap above which a group restarts from Horn's answer.
const STALL_ANGLE: Real = 1e-6;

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

/// Everything that defines a body, validated by [`World::add_body`].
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
}

/// Iteration scheme for the shape-matching rounds.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Solver {
    /// All groups from the same positions, then every particle moved (parallel).
    Jacobi,
    /// Group by group, each moving its members at once (serial).
    GaussSeidel,
}

/// Global parameters of the time step.
#[derive(Clone, Copy, Debug)]
pub struct Params {
    /// Time step Δt (s).
    pub dt: Real,
    /// Shape-matching rounds per step.
    pub iterations: usize,
    /// Gravity (m/s²).
    pub gravity: Vec3,
    /// Velocity damping rate (1/s): v ← v · max(0, 1 − damping Δt).
    pub damping: Real,
    /// Iteration scheme.
    pub solver: Solver,
    /// Time integrator: position-based (OP, stiffness α) or physical (stiffness k).
    pub integrator: crate::physical::Integrator,
    /// Settings of the physical integrator.
    pub physical: crate::physical::PhysicalParams,
}

impl Default for Params {
    fn default() -> Self {
        Params {
            dt: 1.0 / 60.0,
            iterations: 10,
            gravity: Vec3::new(0.0, 0.0, -9.81),
            damping: 0.0,
            solver: Solver::Jacobi,
            integrator: crate::physical::Integrator::PositionBased,
            physical: crate::physical::PhysicalParams::default(),
        }
    }
}

impl Params {
    /// Check every field; errors name the field.
    pub fn validate(&self) -> Result<()> {
        check_positive("dt", self.dt)?;
        if self.iterations < 1 {
            return Err(Error::new(format!(
                "iterations: must be >= 1, got {}",
                self.iterations
            )));
        }
        if !self.gravity.iter().all(|v| v.is_finite()) {
            return Err(Error::new("gravity: must be finite"));
        }
        if !(self.damping >= 0.0 && self.damping.is_finite()) {
            return Err(Error::new(format!(
                "damping: must be finite and >= 0, got {}",
                self.damping
            )));
        }
        self.physical.validate()?;
        Ok(())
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
    /// Pinned particles never move.
    pub pinned: Vec<bool>,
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
    /// Rest position relative to its body's rest origin.
    pub y_rest: Vec<Vec3>,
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
    /// Rotation (warm start of the extraction).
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
    /// Goal maps (filled by [`World::compute_goal_maps`], and each round for general groups).
    pub maps: Vec<GoalMap>,
    /// Group takes the fast path (rigid or linear mode, no plasticity).
    pub fast: Vec<bool>,
    /// Fast-path maps of the last round: what a group's goals contribute to one member,
    /// Δ = T ȳ + τ, packed as (T, τ) with T = w_k R (or the linear blend) and
    /// τ = w_k (c − T c̄), c̄ relative to the body's rest origin.
    pub fast_maps: Vec<Packed>,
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
    /// Number of groups.
    pub fn len(&self) -> usize {
        self.rest.len()
    }
    /// True when there are no groups.
    pub fn is_empty(&self) -> bool {
        self.rest.is_empty()
    }
}

/// A simulation world.
pub struct World {
    /// Step parameters.
    pub params: Params,
    /// Collision planes.
    pub planes: Vec<Plane>,
    /// Particle state.
    pub particles: Particles,
    /// Groups.
    pub groups: Groups,
    /// Bodies (ranges).
    pub bodies: Vec<BodyRange>,
    /// Simulated time (s).
    pub time: Real,
    /// Steps taken.
    pub steps: u64,
    pub(crate) pool: Option<rayon::ThreadPool>,
    /// State of the physical integrator (stiffness per group, cached factorisation).
    pub(crate) phys: crate::physical::PhysState,
    x_start: Vec<Vec3>,
    q_start: Vec<Quat>,
    ell: Vec<Mat3>,
    ell_rest: Vec<Mat3>,
    /// Per-particle moment terms of the fast path, packed (m y ȳᵀ + R (1/5) m D R̄ᵀ, m y), y
    /// relative to the body origin.
    pm: Vec<Packed>,
    body_origin: Vec<Vec3>,
    body_rest_origin: Vec<Vec3>,
    /// Bodies that take the box-sum path (see [`LatticeBody`]).
    lattices: Vec<LatticeBody>,
    /// Lattice body (index into `lattices`) whose box sums give group k's moment sums, or
    /// `NO_LATTICE`.
    lat_group: Vec<u32>,
    /// Lattice body whose box sums give particle i's goal sums, or `NO_LATTICE`.
    lat_particle: Vec<u32>,
    /// Per-group moment sums (Σ P_j, Σ s_j) of the fast path outside lattice bodies.
    gsum: Vec<Packed>,
}

/// A body whose particles form a full n₀×n₁×n₂ lattice and whose implicit groups are exactly
/// the 3×3×3 box stencils around each particle (clipped at the faces). Its per-group moment sums
/// and per-particle goal sums are box sums, computed separably (three 1-D passes of 3 taps).
#[derive(Clone, Debug)]
pub struct LatticeBody {
    /// First particle of the body (its group k is centred on particle `start + k`).
    pub start: usize,
    /// First group of the body.
    pub group_start: usize,
    /// Lattice dimensions (axis 2 varies fastest in the lattice index).
    pub dims: [usize; 3],
    /// Scratch of the first box-sum pass (along axis 2).
    a: Vec<Packed>,
    /// Sums over axes 2 and 1; the last pass (axis 0) is done by the consumer.
    b: Vec<Packed>,
}

/// `lat_group` / `lat_particle` entry of groups and particles outside lattice bodies.
const NO_LATTICE: u32 = u32::MAX;

impl LatticeBody {
    /// The full 3×3×3 box sum at lattice index l: the last pass (along axis 0) over `b`, centre
    /// first, then the lower and upper neighbour.
    #[inline]
    fn box_at(&self, l: usize) -> Packed {
        let s0 = self.dims[1] * self.dims[2];
        let mut v = self.b[l];
        // i₀ > 0 and i₀ + 1 < n₀, without a division.
        if l >= s0 {
            add12(&mut v, &self.b[l - s0]);
        }
        if l + s0 < self.b.len() {
            add12(&mut v, &self.b[l + s0]);
        }
        v
    }

    /// Sums over axes 2 and 1 of `value(l)` (l: lattice index = local particle or group index)
    /// into `b`, slab by slab (fixed i₀), so that each slab's intermediate stays in cache.
    fn partial_box_sum(&mut self, value: impl Fn(usize) -> Packed + Sync) {
        let [_, n1, n2] = self.dims;
        let s0 = n1 * n2;
        self.a
            .par_chunks_mut(s0)
            .zip(self.b.par_chunks_mut(s0))
            .enumerate()
            .for_each(|(i0, (a, b))| {
                let mut row = vec![[0.0; 12]; n2];
                // Along axis 2, row by row.
                for i1 in 0..n1 {
                    let base = i0 * s0 + i1 * n2;
                    for (c, v) in row.iter_mut().enumerate() {
                        *v = value(base + c);
                    }
                    three_taps(&row, &mut a[i1 * n2..(i1 + 1) * n2], 1);
                }
                // Along axis 1, within the slab.
                three_taps(a, b, n2);
            });
    }
}

/// One pass of the separable 3×3×3 box sum (zero outside the lattice) over a block of
/// `src.len() / stride` lines: out[l] = src[l] + src[l − stride] + src[l + stride], in this fixed
/// order (so results do not depend on the thread count), neighbours outside the block left out.
#[inline]
fn three_taps(src: &[Packed], out: &mut [Packed], stride: usize) {
    let len = src.len() / stride;
    for u in 0..len {
        for l in u * stride..(u + 1) * stride {
            let mut v = src[l];
            if u > 0 {
                add12(&mut v, &src[l - stride]);
            }
            if u + 1 < len {
                add12(&mut v, &src[l + stride]);
            }
            out[l] = v;
        }
    }
}

impl Default for World {
    fn default() -> Self {
        World::new(Params::default()).expect("default parameters are valid")
    }
}

impl World {
    /// Empty world with validated parameters.
    pub fn new(params: Params) -> Result<World> {
        params.validate()?;
        Ok(World {
            params,
            planes: Vec::new(),
            particles: Particles::default(),
            groups: Groups::default(),
            bodies: Vec::new(),
            time: 0.0,
            steps: 0,
            pool: None,
            phys: Default::default(),
            x_start: Vec::new(),
            q_start: Vec::new(),
            ell: Vec::new(),
            ell_rest: Vec::new(),
            pm: Vec::new(),
            body_origin: Vec::new(),
            body_rest_origin: Vec::new(),
            lattices: Vec::new(),
            lat_group: Vec::new(),
            lat_particle: Vec::new(),
            gsum: Vec::new(),
        })
    }

    /// Run the parallel loops on a pool of `n` threads (0: rayon's global pool).
    pub fn set_threads(&mut self, n: usize) -> Result<()> {
        self.pool = if n == 0 {
            None
        } else {
            Some(
                rayon::ThreadPoolBuilder::new()
                    .num_threads(n)
                    .build()
                    .map_err(|e| Error::new(format!("threads: {e}")))?,
            )
        };
        Ok(())
    }

    /// Number of bodies that take the lattice box-sum path (detected at [`World::add_body`]).
    pub fn lattice_body_count(&self) -> usize {
        self.lattices.len()
    }

    /// Number of particles.
    pub fn len(&self) -> usize {
        self.particles.x.len()
    }

    /// True when the world has no particles.
    pub fn is_empty(&self) -> bool {
        self.particles.x.is_empty()
    }

    /// Add a half-space plane n·x ≥ offset.
    pub fn add_plane(&mut self, normal: Vec3, offset: Real, friction: Real) -> Result<()> {
        let n = normal.norm();
        if !(n > 0.0 && n.is_finite()) {
            return Err(Error::new("normal: must be a finite non-zero vector"));
        }
        if !offset.is_finite() {
            return Err(Error::new("offset: must be finite"));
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
        if n == 0 {
            return Err(Error::new("positions: a body needs at least one particle"));
        }
        crate::error::check_points("positions", &spec.positions)?;
        if spec.masses.len() != n {
            return Err(Error::new(format!(
                "masses: expected {n} entries, got {}",
                spec.masses.len()
            )));
        }
        crate::error::check_masses(&spec.masses)?;
        if spec.pinned.len() != n || spec.radii.len() != n || spec.alpha.len() != n {
            return Err(Error::new(
                "shapes: pinned, radii and alpha need one entry per particle",
            ));
        }
        for (i, r) in spec.radii.iter().enumerate() {
            let ok = r.iter().all(|v| v.is_finite() && *v >= 0.0)
                && (!spec.oriented || r.iter().all(|v| *v > 0.0));
            if !ok {
                return Err(Error::new(format!(
                    "radii: row {i} is {:?}; radii must be finite and > 0 (>= 0 without orientation)",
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
        let orient: Vec<Quat> = match &spec.orientations {
            Some(o) => {
                if o.len() != n {
                    return Err(Error::new(format!(
                        "orientations: expected {n} rows, got {}",
                        o.len()
                    )));
                }
                if o.iter().any(|q| !q.coords.iter().all(|v| v.is_finite())) {
                    return Err(Error::new("orientations: must be finite"));
                }
                o.clone()
            }
            None => vec![Quat::identity(); n],
        };
        // Group lists (local indices) and orientation sources.
        let (lists, implicit) = match &spec.groups {
            GroupSpec::Implicit(edges) => (implicit_groups(n, edges)?, true),
            GroupSpec::Explicit(groups) => {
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
                (out, false)
            }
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
        // Rest data of every group (local indices), before touching the world.
        let quadratic = spec.mode == Mode::Quadratic;
        let mut rests = Vec::with_capacity(lists.len());
        let mut qs: Vec<Vec<Vec3>> = Vec::with_capacity(lists.len());
        let mut uses: Vec<Vec<bool>> = Vec::with_capacity(lists.len());
        for g in &lists {
            let use_ell: Vec<bool> = g
                .iter()
                .map(|&i| spec.oriented && (implicit || count[i as usize] == 1))
                .collect();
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
            uses.push(use_ell);
        }
        // Box-sum path: implicit rigid/linear groups without plasticity on a full lattice whose
        // groups are exactly the 3×3×3 stencils.
        let lattice = if implicit && spec.mode != Mode::Quadratic && spec.plasticity.is_none() {
            detect_lattice(&spec.positions, &lists)
        } else {
            None
        };
        // Commit.
        let base = self.len();
        let gbase = self.groups.len();
        let p = &mut self.particles;
        p.x.extend_from_slice(&spec.positions);
        p.x_rest.extend_from_slice(&spec.positions);
        p.v.extend(std::iter::repeat_n(Vec3::zeros(), n));
        p.weight.extend_from_slice(&weight);
        p.pinned
            .extend((0..n).map(|i| spec.pinned[i] || spec.masses[i] == 0.0));
        p.q.extend_from_slice(&orient);
        p.q_rest.extend_from_slice(&orient);
        p.omega.extend(std::iter::repeat_n(Vec3::zeros(), n));
        p.radii.extend_from_slice(&spec.radii);
        p.oriented.extend(std::iter::repeat_n(spec.oriented, n));
        p.alpha.extend_from_slice(&spec.alpha);
        let bid = self.bodies.len() as u32;
        let origin = spec.positions[0];
        p.body.extend(std::iter::repeat_n(bid, n));
        p.ell_on
            .extend((0..n).map(|i| spec.oriented && (implicit || count[i] == 1)));
        p.ell_basis.extend((0..n).map(|i| {
            let d = Mat3::from_diagonal(&spec.radii[i].component_mul(&spec.radii[i]));
            (weight[i] / 5.0) * d * crate::math::rot(&orient[i]).transpose()
        }));
        p.y_rest.extend(spec.positions.iter().map(|x| x - origin));
        self.body_origin.push(origin);
        self.body_rest_origin.push(origin);
        self.ell_rest.extend_from_slice(&ell_rest);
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
                g.use_ell.push(uses[k][j]);
            }
            g.offsets.push(g.members.len());
            g.rest.push(rests[k].clone());
            g.mode.push(spec.mode);
            g.beta.push(spec.beta);
            g.weight.push(1.0 / wmax as Real);
            g.rot.push(Quat::identity());
            g.plastic.push(spec.plasticity);
            g.sp.push(Mat3::identity());
            g.fast
                .push(spec.mode != Mode::Quadratic && spec.plasticity.is_none());
            g.rest_center_rel.push(rests[k].rest_center - origin);
            g.body.push(bid);
        }
        self.rebuild_particle_index(implicit, base, gbase, &lists);
        let lat = if lattice.is_some() {
            self.lattices.len() as u32
        } else {
            NO_LATTICE
        };
        self.lat_group.extend(std::iter::repeat_n(lat, lists.len()));
        self.lat_particle.extend(std::iter::repeat_n(lat, n));
        self.gsum.resize(self.groups.len(), [0.0; 12]);
        if let Some(dims) = lattice {
            self.lattices.push(LatticeBody {
                start: base,
                group_start: gbase,
                dims,
                a: vec![[0.0; 12]; n],
                b: vec![[0.0; 12]; n],
            });
        }
        let range = BodyRange {
            start: base,
            count: n,
            group_start: gbase,
            group_count: lists.len(),
        };
        self.bodies.push(range);
        Ok(range)
    }

    fn rebuild_particle_index(
        &mut self,
        implicit: bool,
        base: usize,
        gbase: usize,
        lists: &[Vec<u32>],
    ) {
        // Orientation sources of the new particles.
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
        // Orientation rows for earlier bodies are kept; new rows appended.
        if g.o_offsets.is_empty() {
            g.o_offsets.push(0);
        }
        for s in src {
            g.o_groups.extend_from_slice(&s);
            g.o_offsets.push(g.o_groups.len());
        }
        // Membership rows: rebuilt for everything (memberships sorted by group id per particle).
        let np = self.particles.x.len();
        let mut rows: Vec<Vec<u32>> = vec![Vec::new(); np];
        for (m, &i) in g.members.iter().enumerate() {
            rows[i as usize].push(m as u32);
        }
        g.p_offsets.clear();
        g.p_members.clear();
        g.p_groups.clear();
        g.p_wsum.clear();
        g.p_offsets.push(0);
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
        g.fast_maps = vec![[0.0; 12]; g.rest.len()];
        g.maps = vec![
            GoalMap {
                center: Vec3::zeros(),
                rotation: Quat::identity(),
                lin: Mat3::identity(),
                quad: Mat3x6::zeros(),
                shift: Vec3::zeros(),
            };
            g.rest.len()
        ];
        self.x_start.resize(np, Vec3::zeros());
        self.q_start.resize(np, Quat::identity());
        self.ell.resize(np, Mat3::zeros());
        self.pm.resize(np, [0.0; 12]);
    }

    /// Advance `n` steps.
    pub fn step(&mut self, n: usize) -> Result<()> {
        self.params.validate()?;
        let pool = self.pool.take();
        match &pool {
            Some(p) => p.install(|| {
                for _ in 0..n {
                    self.step_once();
                }
            }),
            None => {
                for _ in 0..n {
                    self.step_once();
                }
            }
        }
        self.pool = pool;
        Ok(())
    }

    fn step_once(&mut self) {
        if self.params.integrator == crate::physical::Integrator::Physical {
            self.physical_step();
            self.plastic_update();
            self.time += self.params.dt;
            self.steps += 1;
            return;
        }
        let dt = self.params.dt;
        let grav = self.params.gravity;
        self.x_start.copy_from_slice(&self.particles.x);
        self.q_start.copy_from_slice(&self.particles.q);
        for (b, o) in self.bodies.iter().zip(self.body_origin.iter_mut()) {
            *o = self.x_start[b.start];
        }
        {
            let p = &mut self.particles;
            p.x.par_iter_mut()
                .zip(p.v.par_iter_mut())
                .zip(p.q.par_iter_mut())
                .zip(p.omega.par_iter())
                .zip(p.pinned.par_iter())
                .zip(p.oriented.par_iter())
                .with_min_len(PAR_MIN)
                .for_each(|(((((x, v), q), w), &pin), &ori)| {
                    if pin {
                        *v = Vec3::zeros();
                        return;
                    }
                    *v += dt * grav;
                    *x += dt * *v;
                    if ori {
                        *q = integrate_quat(q, w, dt);
                    }
                });
        }
        for _ in 0..self.params.iterations {
            match self.params.solver {
                Solver::Jacobi => self.jacobi_round(),
                Solver::GaussSeidel => self.gauss_seidel_round(),
            }
            self.collide_all();
        }
        let damp = (1.0 - self.params.damping * dt).max(0.0);
        {
            let xs = &self.x_start;
            let qs = &self.q_start;
            let p = &mut self.particles;
            p.x.par_iter_mut()
                .zip(p.v.par_iter_mut())
                .zip(p.q.par_iter())
                .zip(p.omega.par_iter_mut())
                .zip(p.pinned.par_iter())
                .enumerate()
                .with_min_len(PAR_MIN)
                .for_each(|(i, ((((x, v), q), w), &pin))| {
                    if pin {
                        *x = xs[i];
                        *v = Vec3::zeros();
                        *w = Vec3::zeros();
                        return;
                    }
                    *v = (*x - xs[i]) * (damp / dt);
                    *w = angular_velocity(&qs[i], q, dt) * damp;
                });
        }
        self.plastic_update();
        self.time += dt;
        self.steps += 1;
    }

    fn update_ellipsoid_terms(&mut self) {
        let p = &self.particles;
        self.ell
            .par_iter_mut()
            .enumerate()
            .with_min_len(PAR_MIN)
            .for_each(|(i, e)| {
                if p.oriented[i] {
                    *e = ellipsoid_moment(p.weight[i], &p.q[i], &p.q_rest[i], &p.radii[i]);
                }
            });
    }

    /// Goal maps of every group from the current state (also used by the model and tools).
    pub fn compute_goal_maps(&mut self) {
        self.update_ellipsoid_terms();
        let g = &mut self.groups;
        let p = &self.particles;
        let ell = &self.ell;
        let (offsets, members, q, use_ell, rest, mode, beta) = (
            &g.offsets, &g.members, &g.q, &g.use_ell, &g.rest, &g.mode, &g.beta,
        );
        g.maps
            .par_iter_mut()
            .zip(g.rot.par_iter_mut())
            .enumerate()
            .with_min_len(PAR_MIN / 8)
            .for_each(|(k, (map, rot))| {
                let r = offsets[k]..offsets[k + 1];
                *map = goal_map(
                    mode[k],
                    beta[k],
                    &rest[k],
                    &members[r.clone()],
                    &p.x,
                    &p.weight,
                    &q[r.clone()],
                    Some(ell),
                    &use_ell[r],
                    rot,
                );
            });
    }

    fn jacobi_round(&mut self) {
        let all_fast = self.groups.fast.iter().all(|&f| f);
        if all_fast {
            self.update_particle_moments();
        } else {
            // General groups need the per-particle ellipsoid terms and full goal maps.
            self.compute_goal_maps();
            if self.groups.fast.iter().any(|&f| f) {
                self.update_particle_moments();
            }
        }
        self.fast_group_sums();
        self.fast_group_maps();
        self.lattice_goal_sums();
        let g = &self.groups;
        let lat = &self.lat_particle;
        let lattices = &self.lattices;
        let p = &mut self.particles;
        let (pin, alpha, ori, q_rest, y_rest) =
            (&p.pinned, &p.alpha, &p.oriented, &p.q_rest, &p.y_rest);
        p.x.par_iter_mut()
            .zip(p.q.par_iter_mut())
            .enumerate()
            .with_min_len(PAR_MIN)
            .for_each(|(i, (x, qi))| {
                if pin[i] {
                    return;
                }
                let target = if lat[i] != NO_LATTICE {
                    // Σ_k T_k and Σ_k τ_k from the lattice box sums (all groups fast).
                    let lb = &lattices[lat[i] as usize];
                    let (t, tau) = unpack(&lb.box_at(i - lb.start));
                    t * y_rest[i] + tau
                } else {
                    let r = g.p_offsets[i]..g.p_offsets[i + 1];
                    let mut sum = [0.0; 12];
                    let mut acc = Vec3::zeros();
                    for (&k, &m) in g.p_groups[r.clone()].iter().zip(&g.p_members[r]) {
                        let k = k as usize;
                        if g.fast[k] {
                            add12(&mut sum, &g.fast_maps[k]);
                        } else {
                            let goal =
                                g.maps[k].goal(&g.q[m as usize], g.mode[k] == Mode::Quadratic);
                            acc += g.weight[k] * goal;
                        }
                    }
                    // Σ_k w_k (g_ik − x_i), with the fast groups' goals summed in factored form.
                    let (t, tau) = unpack(&sum);
                    t * y_rest[i] + tau + acc
                };
                *x += alpha[i] * (target - g.p_wsum[i] * *x);
                if ori[i] {
                    if let Some(qn) = orientation_from_groups(g, i, &q_rest[i], qi) {
                        *qi = qn;
                    }
                }
            });
    }

    /// Moment sums Σ_{j∈k} P_j, Σ_{j∈k} s_j of every fast group: box sums on lattice bodies, a
    /// loop over the members elsewhere.
    fn fast_group_sums(&mut self) {
        let g = &self.groups;
        let pm = &self.pm;
        let lat = &self.lat_group;
        self.gsum
            .par_iter_mut()
            .enumerate()
            .with_min_len(PAR_MIN / 8)
            .for_each(|(k, out)| {
                if !g.fast[k] || lat[k] != NO_LATTICE {
                    return;
                }
                let mut sum = [0.0; 12];
                for &i in &g.members[g.offsets[k]..g.offsets[k + 1]] {
                    add12(&mut sum, &pm[i as usize]);
                }
                *out = sum;
            });
        let p = &self.particles;
        for lb in &mut self.lattices {
            let (start, origin) = (lb.start, self.body_origin[p.body[lb.start] as usize]);
            lb.partial_box_sum(|l| particle_moment(p, start + l, &origin).0);
        }
    }

    /// Σ_{k∋i} T_k and Σ_{k∋i} τ_k of every particle of a lattice body (box sums of the groups'
    /// fast maps).
    fn lattice_goal_sums(&mut self) {
        let fm = &self.groups.fast_maps;
        for lb in &mut self.lattices {
            let gs = lb.group_start;
            lb.partial_box_sum(|l| fm[gs + l]);
        }
    }

    /// Per-particle moment terms of the fast path (relative to each body's origin).
    /// Lattice bodies compute theirs on the fly in their box sums.
    fn update_particle_moments(&mut self) {
        let p = &self.particles;
        let origin = &self.body_origin;
        let lat = &self.lat_particle;
        self.pm
            .par_iter_mut()
            .zip(self.ell.par_iter_mut())
            .enumerate()
            .with_min_len(PAR_MIN)
            .for_each(|(i, (pm, ell))| {
                if lat[i] != NO_LATTICE {
                    return;
                }
                let (m, e) = particle_moment(p, i, &origin[p.body[i] as usize]);
                *pm = m;
                if let Some(e) = e {
                    *ell = e;
                }
            });
    }

    /// Rotation and factored goal map of every fast group.
    fn fast_group_maps(&mut self) {
        let g = &mut self.groups;
        let gsum = &self.gsum;
        let lat = &self.lat_group;
        let lattices = &self.lattices;
        let origin = &self.body_origin;
        let (rest, mode, beta, weight, fast, crel, body) = (
            &g.rest,
            &g.mode,
            &g.beta,
            &g.weight,
            &g.fast,
            &g.rest_center_rel,
            &g.body,
        );
        g.fast_maps
            .par_iter_mut()
            .zip(g.rot.par_iter_mut())
            .enumerate()
            .with_min_len(PAR_MIN / 8)
            .for_each(|(k, (fm, rot))| {
                if !fast[k] {
                    return;
                }
                let (sp, ss) = if lat[k] != NO_LATTICE {
                    let lb = &lattices[lat[k] as usize];
                    unpack(&lb.box_at(k - lb.group_start))
                } else {
                    unpack(&gsum[k])
                };
                let cr = crel[k];
                let apq = sp - ss * cr.transpose();
                let c = origin[body[k] as usize] + ss / rest[k].mass;
                if crate::polar::extract_rotation_warm(&apq, rot) > STALL_ANGLE {
                    update_rotation(&apq, rot);
                }
                let r = crate::math::rot(rot);
                let lin = match mode[k] {
                    Mode::Linear => linear_blend(&apq, &rest[k].aqq_inv, &r, beta[k]),
                    _ => r,
                };
                let t = weight[k] * lin;
                *fm = pack(&t, &(weight[k] * c - t * cr));
            });
    }

    fn gauss_seidel_round(&mut self) {
        self.update_ellipsoid_terms();
        for k in 0..self.groups.len() {
            let r = self.groups.range(k);
            let g = &mut self.groups;
            let p = &mut self.particles;
            let map = goal_map(
                g.mode[k],
                g.beta[k],
                &g.rest[k],
                &g.members[r.clone()],
                &p.x,
                &p.weight,
                &g.q[r.clone()],
                Some(&self.ell),
                &g.use_ell[r.clone()],
                &mut g.rot[k],
            );
            g.maps[k] = map;
            let quadratic = g.mode[k] == Mode::Quadratic;
            for m in r {
                let i = g.members[m] as usize;
                if p.pinned[i] {
                    continue;
                }
                let goal = map.goal(&g.q[m], quadratic);
                let d = p.alpha[i] * g.weight[k] * (goal - p.x[i]);
                p.x[i] += d;
            }
        }
        // Orientations from the final rotations of the sweep.
        let g = &self.groups;
        let p = &mut self.particles;
        for i in 0..p.x.len() {
            if p.oriented[i] && !p.pinned[i] {
                if let Some(qn) = orientation_from_groups(g, i, &p.q_rest[i], &p.q[i]) {
                    p.q[i] = qn;
                }
            }
        }
    }

    fn collide_all(&mut self) {
        if self.planes.is_empty() {
            return;
        }
        let planes = &self.planes;
        let xs = &self.x_start;
        let p = &mut self.particles;
        let (q, radii, ori, pin) = (&p.q, &p.radii, &p.oriented, &p.pinned);
        p.x.par_iter_mut()
            .enumerate()
            .with_min_len(PAR_MIN)
            .for_each(|(i, x)| {
                if !pin[i] {
                    collide(x, &xs[i], &q[i], &radii[i], ori[i], planes);
                }
            });
    }

    fn plastic_update(&mut self) {
        if self.groups.plastic.iter().all(|p| p.is_none()) {
            return;
        }
        self.update_ellipsoid_terms();
        let dt = self.params.dt;
        let p = &self.particles;
        let ell = &self.ell;
        let ell_rest = &self.ell_rest;
        let g = &mut self.groups;
        let offsets = &g.offsets;
        let members = &g.members;
        let use_ell = &g.use_ell;
        let q_bar = &g.q_bar;
        let mode = &g.mode;
        // Each group owns a disjoint slice of q: split it by the offsets.
        let mut q_slices: Vec<&mut [Vec3]> = Vec::with_capacity(g.rest.len());
        let mut rest_q: &mut [Vec3] = &mut g.q;
        for k in 0..g.rest.len() {
            let (a, b) = rest_q.split_at_mut(offsets[k + 1] - offsets[k]);
            q_slices.push(a);
            rest_q = b;
        }
        q_slices
            .into_par_iter()
            .zip(g.rest.par_iter_mut())
            .zip(g.sp.par_iter_mut())
            .zip(g.rot.par_iter())
            .zip(g.plastic.par_iter())
            .enumerate()
            .for_each(|(k, ((((qk, rest), sp), rot), pl))| {
                let Some(pl) = pl else { return };
                let r = offsets[k]..offsets[k + 1];
                let mem = &members[r.clone()];
                let (_, apq) = moment(
                    mem,
                    &p.x,
                    &p.weight,
                    qk,
                    Some(ell),
                    &use_ell[r.clone()],
                    rest.mass,
                );
                let a = apq * rest.aqq_inv;
                let rm = rot.to_rotation_matrix().into_inner();
                let s = rm.transpose() * a;
                let dev = s - Mat3::identity();
                if dev.norm() <= pl.yield_ {
                    return;
                }
                let mut spn = (Mat3::identity() + dt * pl.creep * dev) * *sp;
                let d = spn - Mat3::identity();
                let dn = d.norm();
                if dn > pl.max && dn > 0.0 {
                    spn = Mat3::identity() + d * (pl.max / dn);
                }
                let det = spn.determinant();
                if !(det > 0.0 && det.is_finite()) {
                    return;
                }
                spn /= det.cbrt();
                *sp = spn;
                for (j, qj) in qk.iter_mut().enumerate() {
                    *qj = spn * q_bar[r.start + j];
                }
                let center = rest.rest_center;
                *rest = rest_from_offsets(
                    mem,
                    &p.weight,
                    qk,
                    Some(ell_rest),
                    &use_ell[r],
                    mode[k] == Mode::Quadratic,
                );
                rest.rest_center = center;
            });
    }

    /// Linear momentum Σ m v (pinned particles excluded).
    pub fn linear_momentum(&self) -> Vec3 {
        let p = &self.particles;
        (0..self.len())
            .filter(|&i| !p.pinned[i])
            .fold(Vec3::zeros(), |acc, i| acc + p.weight[i] * p.v[i])
    }

    /// Angular momentum Σ m x × v about the origin (point masses, pinned excluded).
    pub fn angular_momentum(&self) -> Vec3 {
        let p = &self.particles;
        (0..self.len())
            .filter(|&i| !p.pinned[i])
            .fold(Vec3::zeros(), |acc, i| {
                acc + p.weight[i] * p.x[i].cross(&p.v[i])
            })
    }
}

/// Moment terms of particle i relative to its body's origin, packed (m y ȳᵀ + ellipsoid term,
/// m y), and the ellipsoid term R (1/5) m D R̄ᵀ of an oriented particle.
#[inline]
fn particle_moment(p: &Particles, i: usize, origin: &Vec3) -> (Packed, Option<Mat3>) {
    let y = p.x[i] - origin;
    let s = p.weight[i] * y;
    let mut m = s * p.y_rest[i].transpose();
    let mut ell = None;
    if p.oriented[i] {
        let e = crate::math::rot(&p.q[i]) * p.ell_basis[i];
        if p.ell_on[i] {
            m += e;
        }
        ell = Some(e);
    }
    (pack(&m, &s), ell)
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

#[inline]
fn add12(acc: &mut Packed, v: &Packed) {
    for t in 0..12 {
        acc[t] += v[t];
    }
}

/// Lattice structure of a body for the box-sum path: its dimensions, when the particles'
/// coordinates take n₀, n₁, n₂ distinct values along the axes with n₀ n₁ n₂ = n, particle
/// (i₀ n₁ + i₁) n₂ + i₂ sits at level (i₀, i₁, i₂) (axis 2 fastest, as `Body.box` orders them),
/// and every implicit group is exactly its centre's 3×3×3 stencil (clipped at the faces). None
/// otherwise (the body takes the general fast path).
pub fn detect_lattice(pos: &[Vec3], lists: &[Vec<u32>]) -> Option<[usize; 3]> {
    let n = pos.len();
    if lists.len() != n {
        return None;
    }
    let mut extent: Real = 0.0;
    for d in 0..3 {
        let (lo, hi) = pos
            .iter()
            .fold((Real::INFINITY, Real::NEG_INFINITY), |(lo, hi), p| {
                (lo.min(p[d]), hi.max(p[d]))
            });
        extent = extent.max(hi - lo);
    }
    let tol = 1e-9 * extent;
    let mut levels: [Vec<Real>; 3] = Default::default();
    for (d, lv) in levels.iter_mut().enumerate() {
        let mut v: Vec<Real> = pos.iter().map(|p| p[d]).collect();
        v.sort_by(|a, b| a.total_cmp(b));
        lv.push(v[0]);
        for w in v.windows(2) {
            if w[1] - w[0] > tol {
                lv.push(w[1]);
            }
        }
    }
    let dims = [levels[0].len(), levels[1].len(), levels[2].len()];
    if dims.iter().product::<usize>() != n {
        return None;
    }
    let mut coord = vec![[0usize; 3]; n];
    for (i, p) in pos.iter().enumerate() {
        for d in 0..3 {
            coord[i][d] = levels[d].partition_point(|&l| l <= p[d] + tol) - 1;
        }
        let [a, b, c] = coord[i];
        let l = (a * dims[1] + b) * dims[2] + c;
        if l != i {
            return None;
        }
    }
    let mut expect = Vec::with_capacity(27);
    for (i, g) in lists.iter().enumerate() {
        if g.first() != Some(&(i as u32)) {
            return None;
        }
        expect.clear();
        let c = coord[i];
        for a in c[0].saturating_sub(1)..(c[0] + 2).min(dims[0]) {
            for b in c[1].saturating_sub(1)..(c[1] + 2).min(dims[1]) {
                for e in c[2].saturating_sub(1)..(c[2] + 2).min(dims[2]) {
                    let j = ((a * dims[1] + b) * dims[2] + e) as u32;
                    if j != i as u32 {
                        expect.push(j);
                    }
                }
            }
        }
        expect.sort_unstable();
        if g[1..] != expect[..] {
            return None;
        }
    }
    Some(dims)
}

/// Orientation of particle i from the rotations of its source groups: R_k q̄_i, averaged
/// (sign-aligned to the current orientation) when it takes the rotation of several groups.
fn orientation_from_groups(g: &Groups, i: usize, q_rest: &Quat, q_now: &Quat) -> Option<Quat> {
    let src = &g.o_groups[g.o_offsets[i]..g.o_offsets[i + 1]];
    match src.len() {
        0 => None,
        1 => Some(g.rot[src[0] as usize] * q_rest),
        _ => {
            let mut sum = nalgebra::Quaternion::new(0.0, 0.0, 0.0, 0.0);
            for &k in src {
                let c = (g.rot[k as usize] * q_rest).into_inner();
                let sign = if c.dot(q_now.as_ref()) < 0.0 {
                    -1.0
                } else {
                    1.0
                };
                sum += c * sign;
            }
            if sum.norm() == 0.0 {
                None
            } else {
                Some(Quat::from_quaternion(sum))
            }
        }
    }
}
