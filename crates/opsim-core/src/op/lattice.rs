//! The box-sum path of the Jacobi rounds: on a body whose particles sit on the sites of an
//! n₀×n₁×n₂ lattice (all of them, or a part, as a mesh filled on a lattice) and whose implicit
//! groups are exactly the occupied sites of the 3×3×3 stencils around each particle, per-group
//! moment sums and per-particle goal sums are box sums over the lattice (empty sites adding
//! zero), computed separably (three 1-D passes of 3 taps) instead of 27 taps per membership.

use super::Kernel;
use crate::math::{Real, Vec3};
use crate::state::{add12, Packed};
use pulp::{Simd, WithSimd};
use rayon::prelude::*;

/// Marks an empty lattice site.
const EMPTY: u32 = u32::MAX;

/// The map between a body's particles and its lattice sites.
#[derive(Clone, Debug)]
pub struct Sites {
    /// Site of local particle l.
    pub of_particle: Vec<u32>,
    /// Local particle at each site, or `EMPTY`.
    pub particle: Vec<u32>,
}

/// A body's lattice: dimensions and, unless particle l sits at site l, the map between
/// particles and sites.
#[derive(Clone, Debug)]
pub struct Grid {
    /// Lattice dimensions.
    pub dims: [usize; 3],
    /// See [`LatticeBody`].
    pub sites: Option<Sites>,
}

/// A body on the box-sum path.
#[derive(Clone, Debug)]
pub struct LatticeBody {
    /// First particle of the body (its group k is centred on particle `start + k`).
    pub start: usize,
    /// First group of the body.
    pub group_start: usize,
    /// Lattice dimensions (axis 2 varies fastest in the lattice index).
    pub dims: [usize; 3],
    /// Site of each local particle and particle at each site (`EMPTY` where none), for a
    /// partial lattice or one in another order; `None` when particle l sits at site l.
    sites: Option<Sites>,
    /// Scratch of the first box-sum pass (along axis 2).
    pub(super) a: Vec<Packed>,
    /// Sums over axes 2 and 1; the last pass (axis 0) is done by the consumer.
    pub(super) b: Vec<Packed>,
    /// The goal sums' partial sums on the fused path (`super::fused`), which fills them while
    /// `b` still holds the moment sums (and the next round's moment sums into `b` while the
    /// particle update reads these).
    pub(super) g: Vec<Packed>,
    /// Local index of the first particle (= group) of each slab i₀ (n₀ + 1 entries), where
    /// every slab's particles are consecutive (particles in lattice order, e.g. a mesh filled
    /// row by row): then a run of slabs owns a contiguous range of particles and groups, and
    /// the fused path can work slab by slab. `None` otherwise.
    pub(super) slab_first: Option<Vec<usize>>,
}

impl LatticeBody {
    /// A lattice body on `grid` starting at particle `start` and group `group_start`.
    pub fn new(start: usize, group_start: usize, grid: Grid) -> LatticeBody {
        let n = grid.dims.iter().product();
        let s0 = grid.dims[1] * grid.dims[2];
        let slab_first = match &grid.sites {
            None => Some((0..=grid.dims[0]).map(|i| i * s0).collect()),
            Some(s) if s.of_particle.windows(2).all(|w| w[0] < w[1]) => Some(
                (0..=grid.dims[0])
                    .map(|i| s.of_particle.partition_point(|&l| (l as usize) < i * s0))
                    .collect(),
            ),
            Some(_) => None,
        };
        LatticeBody {
            start,
            group_start,
            dims: grid.dims,
            sites: grid.sites,
            a: vec![[0.0; 12]; n],
            b: vec![[0.0; 12]; n],
            g: Vec::new(),
            slab_first,
        }
    }

    /// The particle map for the slab passes (`None`: particle l at site l).
    pub(super) fn site_particles(&self) -> Option<&[u32]> {
        self.sites.as_ref().map(|s| &s.particle[..])
    }

    /// Number of lattice sites (occupied or not).
    pub fn site_count(&self) -> usize {
        self.b.len()
    }

    /// The full 3×3×3 box sum around local particle (or group) l: the last pass (along axis 0)
    /// over `b`, centre first, then the lower and upper neighbour.
    #[inline(always)]
    pub fn box_at(&self, l: usize) -> Packed {
        self.box_in(&self.b, l)
    }

    /// [`LatticeBody::box_at`] of the goal sums of the fused path (`g`).
    #[inline(always)]
    pub(super) fn goal_at(&self, l: usize) -> Packed {
        self.box_in(&self.g, l)
    }

    /// The last pass over the partial sums `b` (of the body's site count) at local index l.
    #[inline(always)]
    fn box_in(&self, b: &[Packed], l: usize) -> Packed {
        let l = match &self.sites {
            Some(s) => s.of_particle[l] as usize,
            None => l,
        };
        let s0 = self.dims[1] * self.dims[2];
        let mut v = b[l];
        // i₀ > 0 and i₀ + 1 < n₀, without a division.
        if l >= s0 {
            add12(&mut v, &b[l - s0]);
        }
        if l + s0 < b.len() {
            add12(&mut v, &b[l + s0]);
        }
        v
    }

    /// Sums over axes 2 and 1 of `value(l)` (l: lattice index = local particle or group index)
    /// into `b`, slab by slab (fixed i₀), so that each slab's intermediate stays in cache. A
    /// work item is a run of consecutive slabs ([`crate::step::work_item_len`]: all of them on
    /// one thread, about two runs per thread otherwise, so that a thread sums the slabs of the
    /// particles and groups it works on in the other loops); each runs on `kernel`'s SIMD
    /// backend (compiled with its target features; the sums are the same).
    pub fn partial_box_sum<V: SiteValue>(&mut self, kernel: Kernel, value: &V) {
        let [n0, n1, n2] = self.dims;
        let s0 = n1 * n2;
        let slabs = if kernel == Kernel::Scalar {
            1 // the previous engine, as it ran
        } else {
            crate::step::work_item_len(n0, 1, 1)
        };
        let at = self.sites.as_ref().map(|s| &s.particle[..]);
        self.a
            .par_chunks_mut(s0 * slabs)
            .zip(self.b.par_chunks_mut(s0 * slabs))
            .enumerate()
            .for_each(|(c, (a, b))| {
                kernel.run(Slab {
                    value,
                    at,
                    base: c * slabs * s0,
                    n1,
                    n2,
                    a,
                    b,
                })
            });
    }

    /// [`LatticeBody::partial_box_sum`] of every body of `bodies` (body j summing
    /// `values[j]`) in one parallel loop over all their runs of slabs, instead of one loop per
    /// body: a scene of many small lattice bodies (a pile) pays one fork–join per pass instead
    /// of one per body. Each run is the one `partial_box_sum` makes, so the sums are the same.
    /// The scalar kernel (the previous engine) keeps one loop per body.
    pub fn partial_box_sums<V: SiteValue>(
        bodies: &mut [LatticeBody],
        kernel: Kernel,
        values: &[V],
    ) {
        if kernel == Kernel::Scalar || bodies.len() == 1 {
            for (lb, v) in bodies.iter_mut().zip(values) {
                lb.partial_box_sum(kernel, v);
            }
            return;
        }
        let mut items = Vec::new();
        for (lb, value) in bodies.iter_mut().zip(values) {
            let [n0, n1, n2] = lb.dims;
            let s0 = n1 * n2;
            let slabs = crate::step::work_item_len(n0, 1, 1);
            let at = lb.sites.as_ref().map(|s| &s.particle[..]);
            let runs = lb.a.chunks_mut(s0 * slabs).zip(lb.b.chunks_mut(s0 * slabs));
            for (c, (a, b)) in runs.enumerate() {
                items.push(Slab {
                    value,
                    at,
                    base: c * slabs * s0,
                    n1,
                    n2,
                    a,
                    b,
                });
            }
        }
        items.into_par_iter().for_each(|item| kernel.run(item));
    }
}

/// What a box sum sums: the value of local particle (or group) l.
pub trait SiteValue: Sync {
    /// The value at local index l.
    fn value(&self, l: usize) -> Packed;

    /// The values at local indices first, first + 1, … into `out`.
    #[inline(always)]
    fn fill(&self, first: usize, out: &mut [Packed]) {
        for (j, v) in out.iter_mut().enumerate() {
            *v = self.value(first + j);
        }
    }

    /// The values at local indices first … first + len − 1 where they are stored in a slice
    /// already (then the first pass reads them there instead of copying them into a row).
    #[inline(always)]
    fn stored(&self, _first: usize, _len: usize) -> Option<&[Packed]> {
        None
    }
}

/// The first two passes of a run of slabs (fixed i₀ each), as a [`WithSimd`] so that
/// everything inlines into the backend's target features (a closure handed to `Kernel::run`
/// would not).
struct Slab<'a, V> {
    value: &'a V,
    at: Option<&'a [u32]>,
    base: usize,
    n1: usize,
    n2: usize,
    a: &'a mut [Packed],
    b: &'a mut [Packed],
}

impl<V: SiteValue> WithSimd for Slab<'_, V> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: Simd>(self, _: S) {
        let Slab {
            value,
            at,
            base,
            n1,
            n2,
            a,
            b,
        } = self;
        let s0 = n1 * n2;
        let mut row = vec![[0.0; 12]; n2];
        for (j, (a, b)) in a.chunks_mut(s0).zip(b.chunks_mut(s0)).enumerate() {
            slab(value, at, [base + j * s0, n1, n2], &mut row, a, b);
        }
    }
}

/// One slab from lattice index `base` (`[base, n1, n2]`): rows of `value` into `row` and
/// along axis 2 into `a`, then along axis 1 into `b`.
#[inline(always)]
pub(super) fn slab<V: SiteValue>(
    value: &V,
    at: Option<&[u32]>,
    [base0, n1, n2]: [usize; 3],
    row: &mut [Packed],
    a: &mut [Packed],
    b: &mut [Packed],
) {
    {
        // Along axis 2, row by row.
        for i1 in 0..n1 {
            let base = base0 + i1 * n2;
            let src: &[Packed] = match at {
                None => match value.stored(base, n2) {
                    Some(v) => v,
                    None => {
                        value.fill(base, row);
                        row
                    }
                },
                Some(at) => {
                    // Runs of consecutive particles (a body filled row by row) in one go.
                    let at = &at[base..base + n2];
                    let mut c = 0;
                    while c < n2 {
                        let p = at[c];
                        if p == EMPTY {
                            row[c] = [0.0; 12];
                            c += 1;
                            continue;
                        }
                        let mut e = c + 1;
                        while e < n2 && at[e] == p + (e - c) as u32 {
                            e += 1;
                        }
                        value.fill(p as usize, &mut row[c..e]);
                        c = e;
                    }
                    row
                }
            };
            three_taps(src, &mut a[i1 * n2..(i1 + 1) * n2], 1);
        }
        // Along axis 1, within the slab.
        three_taps(a, b, n2);
    }
}

/// One pass of the separable 3×3×3 box sum (zero outside the lattice) over a block of
/// `src.len() / stride` lines: out[l] = src[l] + src[l − stride] + src[l + stride], in this fixed
/// order (so results do not depend on the thread count), neighbours outside the block left out.
/// Written over the flat f64 entries, so that it vectorises (the order of the additions per
/// entry is that of [`add12`]).
#[inline(always)]
fn three_taps(src: &[Packed], out: &mut [Packed], stride: usize) {
    let len = src.len() / stride;
    let (src, out) = (src.as_flattened(), out.as_flattened_mut());
    let w = 12 * stride;
    if len == 1 {
        out.copy_from_slice(src);
        return;
    }
    // First line: itself and the one above.
    for ((o, &c), &u) in out[..w].iter_mut().zip(&src[..w]).zip(&src[w..2 * w]) {
        *o = c + u;
    }
    // Interior lines: centre, below, above.
    let n = (len - 2) * w;
    for (((o, &c), &d), &u) in out[w..w + n]
        .iter_mut()
        .zip(&src[w..w + n])
        .zip(&src[..n])
        .zip(&src[2 * w..2 * w + n])
    {
        *o = c + d + u;
    }
    // Last line: itself and the one below.
    let l0 = (len - 1) * w;
    for ((o, &c), &d) in out[l0..].iter_mut().zip(&src[l0..]).zip(&src[l0 - w..l0]) {
        *o = c + d;
    }
}

/// Most lattice sites per particle for the box-sum path (a sparser body, e.g. a thin shell in
/// a large box, sums more empty sites than the membership loop saves).
pub const MAX_SITES_PER_PARTICLE: usize = 4;

/// Most lattice sites per particle, as a ratio (numerator, denominator), for a grid read from
/// a body's sampling sites ([`detect_lattice_sites`]): 1.5. Measured on one thread
/// (`CONTACT=0 NOPHASES=1 step_profile`, `BOXSUMS=0` against the default, interleaved): box
/// sums are 7–11 % faster than the membership loop on a full 10³ / 20³ box and even at 30³; on
/// the sites inside a cylinder (1.27 sites per particle) 6–9 % faster at 10³, within the noise
/// at 20³; on a ball (1.9) 13–15 % *slower* (0.81 against 0.70 ms at 10³, 6.5 against 5.65 ms
/// at 20³), and on the ball filled from a mesh by `Body.from_mesh` 20–25 % slower. (The
/// positions' own grids keep [`MAX_SITES_PER_PARTICLE`]: the tests' partial lattices are balls.)
pub const MAX_HINTED_SITES: (usize, usize) = (3, 2);

/// Lattice structure of a body for the box-sum path: its grid, when the particles' coordinates
/// take n₀, n₁, n₂ distinct values along the axes (levels), the particles sit on distinct sites
/// of that grid, the grid has at most [`MAX_SITES_PER_PARTICLE`] sites per particle, and every
/// group (`lists[i]`, local indices, centre first, then ascending) is exactly the occupied sites
/// of particle i's 3×3×3 stencil of levels. None otherwise (the body takes the general fast
/// path). Which sites neighbour each other is decided by the groups themselves, so any mismatch
/// (uneven spacing, another radius) falls back.
pub fn detect_lattice(pos: &[Vec3], lists: &[&[u32]]) -> Option<Grid> {
    let n = pos.len();
    if lists.len() != n || n == 0 {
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
    let coord: Vec<[usize; 3]> = pos
        .iter()
        .map(|p| std::array::from_fn(|d| levels[d].partition_point(|&l| l <= p[d] + tol) - 1))
        .collect();
    grid_of_sites(dims, &coord, lists, (MAX_SITES_PER_PARTICLE, 1))
}

/// [`detect_lattice`] from given lattice sites instead of the positions' levels: the sites a
/// body's particles were sampled on (`State::lattice_sites`: a box turned in space, a mesh
/// filled on a lattice whose cut cells' particles sit at the cells' centroids). The box sums
/// add the per-particle terms of the actual positions; the sites only say which particles
/// neighbour which, and the groups must still be exactly their 3×3×3 stencils.
pub fn detect_lattice_sites(sites: &[[u32; 3]], lists: &[&[u32]]) -> Option<Grid> {
    if sites.len() != lists.len() || sites.is_empty() {
        return None;
    }
    let mut lo = [u32::MAX; 3];
    let mut hi = [0u32; 3];
    for s in sites {
        for d in 0..3 {
            lo[d] = lo[d].min(s[d]);
            hi[d] = hi[d].max(s[d]);
        }
    }
    let dims = std::array::from_fn(|d| (hi[d] - lo[d]) as usize + 1);
    let coord: Vec<[usize; 3]> = sites
        .iter()
        .map(|s| std::array::from_fn(|d| (s[d] - lo[d]) as usize))
        .collect();
    grid_of_sites(dims, &coord, lists, MAX_HINTED_SITES)
}

/// The grid of `dims` sites with particle i at `coord[i]`, if the particles sit on distinct
/// sites, the grid has at most `max.0 / max.1` sites per particle and every group is exactly
/// its particle's stencil (see [`detect_lattice`]).
fn grid_of_sites(
    dims: [usize; 3],
    coord: &[[usize; 3]],
    lists: &[&[u32]],
    max: (usize, usize),
) -> Option<Grid> {
    let n = coord.len();
    let sites = dims.iter().try_fold(1usize, |a, &d| a.checked_mul(d))?;
    if sites.saturating_mul(max.1) > max.0.saturating_mul(n) || sites >= EMPTY as usize {
        return None;
    }
    let mut of_particle = vec![0u32; n];
    let mut particle = vec![EMPTY; sites];
    let mut in_order = true;
    for i in 0..n {
        let [a, b, c] = coord[i];
        let l = (a * dims[1] + b) * dims[2] + c;
        if particle[l] != EMPTY {
            return None;
        }
        particle[l] = i as u32;
        of_particle[i] = l as u32;
        in_order &= l == i;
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
                    let j = particle[(a * dims[1] + b) * dims[2] + e];
                    if j != EMPTY && j != i as u32 {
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
    Some(Grid {
        dims,
        sites: (!in_order).then_some(Sites {
            of_particle,
            particle,
        }),
    })
}
