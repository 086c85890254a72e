//! The box-sum path of the Jacobi rounds: on a body whose particles form a full n₀×n₁×n₂
//! lattice and whose implicit groups are exactly the 3×3×3 stencils around each particle
//! (clipped at the faces), per-group moment sums and per-particle goal sums are box sums,
//! computed separably (three 1-D passes of 3 taps) instead of 27 taps per membership.

use super::Kernel;
use crate::math::{Real, Vec3};
use crate::state::{add12, Packed};
use rayon::prelude::*;

/// A body on the box-sum path.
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

impl LatticeBody {
    /// A lattice body of `dims` starting at particle `start` and group `group_start`.
    pub fn new(start: usize, group_start: usize, dims: [usize; 3]) -> LatticeBody {
        let n = dims.iter().product();
        LatticeBody {
            start,
            group_start,
            dims,
            a: vec![[0.0; 12]; n],
            b: vec![[0.0; 12]; n],
        }
    }

    /// The full 3×3×3 box sum at lattice index l: the last pass (along axis 0) over `b`, centre
    /// first, then the lower and upper neighbour.
    #[inline(always)]
    pub fn box_at(&self, l: usize) -> Packed {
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
    /// into `b`, slab by slab (fixed i₀), so that each slab's intermediate stays in cache. Each
    /// slab runs on `kernel`'s SIMD backend (compiled with its target features; the sums are
    /// the same).
    pub fn partial_box_sum(&mut self, kernel: Kernel, value: impl Fn(usize) -> Packed + Sync) {
        let [_, n1, n2] = self.dims;
        let s0 = n1 * n2;
        self.a
            .par_chunks_mut(s0)
            .zip(self.b.par_chunks_mut(s0))
            .enumerate()
            .for_each(|(i0, (a, b))| {
                kernel.run(
                    #[inline(always)]
                    || {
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
                    },
                )
            });
    }
}

/// One pass of the separable 3×3×3 box sum (zero outside the lattice) over a block of
/// `src.len() / stride` lines: out[l] = src[l] + src[l − stride] + src[l + stride], in this fixed
/// order (so results do not depend on the thread count), neighbours outside the block left out.
#[inline(always)]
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

/// Lattice structure of a body for the box-sum path: its dimensions, when the particles'
/// coordinates take n₀, n₁, n₂ distinct values along the axes with n₀ n₁ n₂ = n, particle
/// (i₀ n₁ + i₁) n₂ + i₂ sits at level (i₀, i₁, i₂) (axis 2 fastest, as `Body.box` orders them),
/// and every group (`lists[i]`, local indices, centre first) is exactly particle i's 3×3×3
/// stencil (clipped at the faces). None otherwise (the body takes the general fast path).
pub fn detect_lattice(pos: &[Vec3], lists: &[&[u32]]) -> Option<[usize; 3]> {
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
