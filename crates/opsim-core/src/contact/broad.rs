//! Broad phase: candidate particle pairs from a uniform cell grid.
//!
//! Cells are cubes of side `cell` (at least the largest contact diameter plus the skin), so a
//! pair within reach lies in the same or neighbouring cells. Where the particles' bounding box
//! needs at most 8 cells per particle (piles, bodies, anything dense), the grid is dense and
//! filled by a counting sort (x fastest: a cell's particles are contiguous and by index, and a
//! row of three neighbouring cells is one range): each particle is tested against the rest of
//! its cell and the 13 cells of a half-shell in five contiguous ranges, in parallel, and the
//! pairs are put in (i, j) order by a counting sort on i and a sort of each particle's few
//! partners, so the result does not depend on the thread count. Sparse or huge scenes keep
//! the sorted cell keys: (cell, particle) entries sorted (unique keys), each occupied cell
//! tested against itself and the half-shell found by binary search among the occupied cells,
//! the pairs sorted at the end; cell coordinates clamped to ±2²⁰ cells there (a scene larger
//! than that shares border cells, which costs distance tests, never a wrong pair).
//! [`refresh_pairs`] updates a list after a few particles moved: their pairs found again in
//! the 27 cells around them on a dense grid, the other pairs kept.
//!
//! (A first version hashed the 27 neighbour cells of every particle: 20 ms for 20,000
//! particles on one thread of the project's sandbox; the sorted cells did the same list in
//! about a third of that, the dense grid in about half of the sorted cells' time on the settled
//! pile of `tests/contact_pile.rs`: `cargo test --release -p opsim-core --test contact_pile
//! pile_phases -- --ignored --nocapture` prints it.)

use crate::math::{Real, Vec3};
use rayon::prelude::*;

/// Largest |cell coordinate| kept apart.
const CELL_LIMIT: i64 = (1 << 20) - 1;

#[inline]
fn cell_of(x: &Vec3, inv: Real) -> [i64; 3] {
    // `as` saturates; the clamp keeps the packed key in range.
    [
        ((x.x * inv).floor() as i64).clamp(-CELL_LIMIT, CELL_LIMIT),
        ((x.y * inv).floor() as i64).clamp(-CELL_LIMIT, CELL_LIMIT),
        ((x.z * inv).floor() as i64).clamp(-CELL_LIMIT, CELL_LIMIT),
    ]
}

#[inline]
fn pack(c: [i64; 3]) -> u64 {
    let o = CELL_LIMIT + 1;
    (((c[0] + o) as u64) << 42) | (((c[1] + o) as u64) << 21) | ((c[2] + o) as u64)
}

/// The 13 neighbour offsets of a half-shell (each unordered pair of cells once).
const HALF_SHELL: [[i64; 3]; 13] = [
    [1, 0, 0],
    [1, 1, 0],
    [0, 1, 0],
    [-1, 1, 0],
    [1, 0, 1],
    [1, 1, 1],
    [0, 1, 1],
    [-1, 1, 1],
    [1, 0, -1],
    [1, 1, -1],
    [0, 1, -1],
    [-1, 1, -1],
    [0, 0, 1],
];

/// The particles with `bound > 0` and the cell size 2 r_max + skin; None below two of them.
fn active_cells(bound: &[Real], skin: Real) -> Option<(Vec<u32>, Real)> {
    let active: Vec<u32> = (0..bound.len() as u32)
        .filter(|&i| bound[i as usize] > 0.0)
        .collect();
    if active.len() < 2 {
        return None;
    }
    let r_max = active
        .iter()
        .map(|&i| bound[i as usize])
        .fold(0.0, Real::max);
    Some((active, 2.0 * r_max + skin))
}

/// Pairs (i, j), i < j, of particles with `bound > 0` whose centres are closer than
/// `bound_i + bound_j + skin` and for which `keep(i, j)` holds; sorted by (i, j).
pub fn candidate_pairs<F>(x: &[Vec3], bound: &[Real], skin: Real, keep: F) -> Vec<[u32; 2]>
where
    F: Fn(usize, usize) -> bool + Sync,
{
    candidate_pairs_excluding(x, bound, skin, None, keep)
}

/// A cheap test that drops pairs of one body before `keep` is asked: particles i and j with
/// `body[i] == body[j]` whose rest distance |rest_i − rest_j| is below max(ρ_i, ρ_j), where
/// ρ_i is at most the rest distance from i to any particle of its body that `keep` would
/// accept. Such a pair is one `keep` rejects, so the result is the same as without it.
#[derive(Clone, Copy)]
pub struct Exclude<'a> {
    /// Body of each particle.
    pub body: &'a [u32],
    /// Rest positions.
    pub rest: &'a [Vec3],
    /// ρ of each particle (see above).
    pub rho: &'a [Real],
}

/// [`candidate_pairs`] with pairs dropped by `exclude` before `keep` (the same result when
/// `exclude` keeps its promise; on the dense grid only, the sorted cells ignore it).
pub fn candidate_pairs_excluding<F>(
    x: &[Vec3],
    bound: &[Real],
    skin: Real,
    exclude: Option<Exclude>,
    keep: F,
) -> Vec<[u32; 2]>
where
    F: Fn(usize, usize) -> bool + Sync,
{
    let Some((active, cell)) = active_cells(bound, skin) else {
        return Vec::new();
    };
    match Grid::new(x, &active, cell) {
        Some(grid) => grid_pairs(x, bound, skin, &grid, exclude, &keep),
        None => sorted_cell_pairs(x, bound, skin, &active, cell, &keep),
    }
}

/// The pairs of [`candidate_pairs_excluding`] on positions `x` that differ from those of the
/// list `old` only at the particles `moved` (sorted, each with `bound > 0`): `old`'s pairs of
/// two other particles stay, and the pairs of each moved particle are found again in the 27
/// cells around it on a dense grid of `x` (a counting sort, cheaper than the half-shell scan
/// of every particle when a few moved). The result, sorted, is the list that
/// `candidate_pairs_excluding` would give on `x` when `old` was its list on the positions
/// before (to the rounding of a distance at the reach). None where the dense grid would be too
/// large (then the caller builds the whole list).
pub fn refresh_pairs<F>(
    old: &[[u32; 2]],
    x: &[Vec3],
    bound: &[Real],
    skin: Real,
    moved: &[u32],
    exclude: Option<Exclude>,
    keep: F,
) -> Option<Vec<[u32; 2]>>
where
    F: Fn(usize, usize) -> bool + Sync,
{
    let (active, cell) = active_cells(bound, skin)?;
    let g = Grid::new(x, &active, cell)?;
    let n = x.len();
    let mut is_moved = vec![false; n];
    for &i in moved {
        is_moved[i as usize] = true;
    }
    let (is_moved, g) = (&is_moved, &g);
    let [nx, ny, nz] = g.dims;
    let rows: Vec<Vec<[u32; 2]>> = moved
        .par_iter()
        .with_min_len(16)
        .map(|&i| {
            let i = i as usize;
            let mut out = Vec::new();
            let xi = x[i];
            let c = g.cell(&xi);
            let (cx, cy, cz) = (c % nx, (c / nx) % ny, c / (nx * ny));
            let x0 = cx.saturating_sub(1);
            let x1 = (cx + 1).min(nx - 1);
            for z in cz.saturating_sub(1)..=(cz + 1).min(nz - 1) {
                for y in cy.saturating_sub(1)..=(cy + 1).min(ny - 1) {
                    let base = (z * ny + y) * nx;
                    let (a, b) = (g.start[base + x0] as usize, g.start[base + x1 + 1] as usize);
                    for &j in &g.order[a..b] {
                        let j = j as usize;
                        // A pair of two moved particles is found from the smaller one's row.
                        if j == i || (j < i && is_moved[j]) {
                            continue;
                        }
                        let d = xi - x[j];
                        let reach = bound[i] + bound[j] + skin;
                        if d.x * d.x + d.y * d.y + d.z * d.z >= reach * reach {
                            continue;
                        }
                        if let Some(ex) = exclude {
                            if ex.body[i] == ex.body[j] {
                                let rho = ex.rho[i].max(ex.rho[j]);
                                if (ex.rest[i] - ex.rest[j]).norm_squared() < rho * rho {
                                    continue;
                                }
                            }
                        }
                        let (p, q) = (i.min(j), i.max(j));
                        if keep(p, q) {
                            out.push([p as u32, q as u32]);
                        }
                    }
                }
            }
            out
        })
        .collect();
    let mut new: Vec<[u32; 2]> = rows.into_iter().flatten().collect();
    new.sort_unstable();
    let mut out = Vec::with_capacity(old.len() + new.len());
    let mut fresh = new.into_iter().peekable();
    for p in old {
        if is_moved[p[0] as usize] || is_moved[p[1] as usize] {
            continue;
        }
        while let Some(q) = fresh.next_if(|q| q < p) {
            out.push(q);
        }
        out.push(*p);
    }
    out.extend(fresh);
    Some(out)
}

/// A dense uniform grid over the active particles' bounding box, x fastest, filled by a
/// counting sort: the particles of a cell are contiguous, by index, and a row of three
/// neighbouring cells is one contiguous range.
struct Grid {
    dims: [usize; 3],
    lo: Vec3,
    inv: Real,
    /// Start of each cell's particles in `order` (len = cells + 1).
    start: Vec<u32>,
    /// Active particles sorted by (cell, index).
    order: Vec<u32>,
    /// Cell of each entry of `order`.
    cell_of: Vec<u32>,
}

impl Grid {
    /// The cell of a point of the grid's box.
    #[inline]
    fn cell(&self, p: &Vec3) -> usize {
        let c = |k: usize| (((p[k] - self.lo[k]) * self.inv) as usize).min(self.dims[k] - 1);
        (c(2) * self.dims[1] + c(1)) * self.dims[0] + c(0)
    }

    /// None when the grid would have more than 8 cells per particle (a sparse or huge scene:
    /// the sorted cells are cheaper there) or the box is not finite.
    fn new(x: &[Vec3], active: &[u32], cell: Real) -> Option<Grid> {
        let (mut lo, mut hi) = (Vec3::repeat(Real::INFINITY), Vec3::repeat(-Real::INFINITY));
        for &i in active {
            lo = lo.inf(&x[i as usize]);
            hi = hi.sup(&x[i as usize]);
        }
        let inv = 1.0 / cell;
        let limit = (8 * active.len() + 64) as Real;
        let mut dims = [0usize; 3];
        let mut total: Real = 1.0;
        for k in 0..3 {
            let d = ((hi[k] - lo[k]) * inv).floor() + 1.0;
            if !d.is_finite() {
                return None;
            }
            total *= d;
            if total > limit {
                return None;
            }
            dims[k] = d as usize;
        }
        let cells = dims[0] * dims[1] * dims[2];
        let index = |p: &Vec3| {
            let c = |k: usize| (((p[k] - lo[k]) * inv) as usize).min(dims[k] - 1);
            (c(2) * dims[1] + c(1)) * dims[0] + c(0)
        };
        let cell_ids: Vec<u32> = active
            .par_iter()
            .with_min_len(1024)
            .map(|&i| index(&x[i as usize]) as u32)
            .collect();
        let mut start = vec![0u32; cells + 1];
        for &c in &cell_ids {
            start[c as usize + 1] += 1;
        }
        for c in 0..cells {
            start[c + 1] += start[c];
        }
        let mut fill = start[..cells].to_vec();
        let mut order = vec![0u32; active.len()];
        let mut cell_of = vec![0u32; active.len()];
        for (&i, &c) in active.iter().zip(&cell_ids) {
            let f = &mut fill[c as usize];
            order[*f as usize] = i;
            cell_of[*f as usize] = c;
            *f += 1;
        }
        Some(Grid {
            dims,
            lo,
            inv,
            start,
            order,
            cell_of,
        })
    }
}

/// [`candidate_pairs`] on a dense grid: every particle against the rest of its cell and the
/// 13 cells of a half-shell (five contiguous ranges), in parallel over the sorted entries;
/// the pairs are then put in (i, j) order by a counting sort on i and a sort of each
/// particle's few partners, which does not depend on the order they were found in.
///
/// The distance tests run over structure-of-arrays copies of the sorted entries in blocks of
/// [`BLOCK`]: a branch-free loop marks the entries within reach, and only those go on to
/// `keep` (about a quarter of the tests in a pile; a branch per test mispredicted often).
fn grid_pairs<F>(
    x: &[Vec3],
    bound: &[Real],
    skin: Real,
    g: &Grid,
    exclude: Option<Exclude>,
    keep: &F,
) -> Vec<[u32; 2]>
where
    F: Fn(usize, usize) -> bool + Sync,
{
    let [nx, ny, nz] = g.dims;
    let m = g.order.len();
    let (mut px, mut py, mut pz, mut pr) = (vec![0.0; m], vec![0.0; m], vec![0.0; m], vec![0.0; m]);
    for (e, &i) in g.order.iter().enumerate() {
        let p = &x[i as usize];
        (px[e], py[e], pz[e]) = (p.x, p.y, p.z);
        // Reach of a pair: r_i + r_j + skin, split as (r_i + skin/2) + (r_j + skin/2).
        pr[e] = bound[i as usize] + 0.5 * skin;
    }
    let (px, py, pz, pr) = (&px[..], &py[..], &pz[..], &pr[..]);
    // The exclusion's data in the same order: body, rest position, ρ.
    let ex: Vec<(u32, [Real; 4])> = match exclude {
        Some(ex) => g
            .order
            .iter()
            .map(|&i| {
                let (r, i) = (&ex.rest[i as usize], i as usize);
                (ex.body[i], [r.x, r.y, r.z, ex.rho[i]])
            })
            .collect(),
        None => Vec::new(),
    };
    let ex = &ex[..];
    let found: Vec<Vec<[u32; 2]>> = (0..m)
        .into_par_iter()
        .with_min_len(512)
        .fold(Vec::new, |mut out, e| {
            let c = g.cell_of[e] as usize;
            let (cx, cy, cz) = (c % nx, (c / nx) % ny, c / (nx * ny));
            let (xi, yi, zi, ri, i) = (px[e], py[e], pz[e], pr[e], g.order[e]);
            let (bi, ri_rest) = ex.get(e).copied().unwrap_or((u32::MAX, [0.0; 4]));
            let mut hit = [0u32; BLOCK];
            let mut scan = |a: usize, b: usize| {
                let mut s = a;
                while s < b {
                    let t = (s + BLOCK).min(b);
                    let mut k = 0;
                    for f in s..t {
                        let (dx, dy, dz) = (xi - px[f], yi - py[f], zi - pz[f]);
                        let reach = ri + pr[f];
                        hit[k] = f as u32;
                        k += (dx * dx + dy * dy + dz * dz < reach * reach) as usize;
                    }
                    for &f in &hit[..k] {
                        if let Some(&(bj, rj)) = ex.get(f as usize) {
                            if bj == bi {
                                let (dx, dy, dz) =
                                    (ri_rest[0] - rj[0], ri_rest[1] - rj[1], ri_rest[2] - rj[2]);
                                let rho = ri_rest[3].max(rj[3]);
                                if dx * dx + dy * dy + dz * dz < rho * rho {
                                    continue;
                                }
                            }
                        }
                        let j = g.order[f as usize];
                        let (p, q) = (i.min(j), i.max(j));
                        if keep(p as usize, q as usize) {
                            out.push([p, q]);
                        }
                    }
                    s = t;
                }
            };
            // Own cell after this entry, then (cx + 1, cy, cz).
            let own_end = g.start[c + 1] as usize;
            let row_end = if cx + 1 < nx {
                g.start[c + 2]
            } else {
                g.start[c + 1]
            } as usize;
            scan(e + 1, own_end.max(row_end));
            // Rows of three cells (cx − 1 ..= cx + 1): (cy + 1, cz) and (cy − 1 ..= cy + 1, cz + 1).
            let x0 = cx.saturating_sub(1);
            let x1 = (cx + 1).min(nx - 1);
            let mut row = |y: usize, z: usize| {
                let base = (z * ny + y) * nx;
                scan(g.start[base + x0] as usize, g.start[base + x1 + 1] as usize);
            };
            if cy + 1 < ny {
                row(cy + 1, cz);
            }
            if cz + 1 < nz {
                for y in cy.saturating_sub(1)..=(cy + 1).min(ny - 1) {
                    row(y, cz + 1);
                }
            }
            out
        })
        .collect();
    // Counting sort by i, then each particle's partners by j.
    let n = x.len();
    let mut start = vec![0usize; n + 1];
    for v in &found {
        for p in v {
            start[p[0] as usize + 1] += 1;
        }
    }
    for i in 0..n {
        start[i + 1] += start[i];
    }
    let total = start[n];
    let mut js = vec![0u32; total];
    let mut fill = start[..n].to_vec();
    for v in &found {
        for p in v {
            let f = &mut fill[p[0] as usize];
            js[*f] = p[1];
            *f += 1;
        }
    }
    let mut pairs = Vec::with_capacity(total);
    for i in 0..n {
        let seg = &mut js[start[i]..start[i + 1]];
        seg.sort_unstable();
        pairs.extend(seg.iter().map(|&j| [i as u32, j]));
    }
    pairs
}

/// Distance tests per block of the branch-free scan in [`grid_pairs`].
const BLOCK: usize = 32;

/// [`candidate_pairs`] on sorted cell keys whatever the extent (it uses them when a dense grid
/// would be too large); public for timing the two against each other.
#[doc(hidden)]
pub fn candidate_pairs_sorted<F>(x: &[Vec3], bound: &[Real], skin: Real, keep: F) -> Vec<[u32; 2]>
where
    F: Fn(usize, usize) -> bool + Sync,
{
    let Some((active, cell)) = active_cells(bound, skin) else {
        return Vec::new();
    };
    sorted_cell_pairs(x, bound, skin, &active, cell, &keep)
}

fn sorted_cell_pairs<F>(
    x: &[Vec3],
    bound: &[Real],
    skin: Real,
    active: &[u32],
    cell: Real,
    keep: &F,
) -> Vec<[u32; 2]>
where
    F: Fn(usize, usize) -> bool + Sync,
{
    let inv = 1.0 / cell;
    let mut entries: Vec<(u64, u32)> = active
        .par_iter()
        .with_min_len(1024)
        .map(|&i| (pack(cell_of(&x[i as usize], inv)), i))
        .collect();
    entries.par_sort_unstable();
    // Occupied cells: (key, first entry, coordinates).
    let mut cells: Vec<(u64, usize, [i64; 3])> = Vec::new();
    for (e, &(k, i)) in entries.iter().enumerate() {
        if cells.last().is_none_or(|c| c.0 != k) {
            cells.push((k, e, cell_of(&x[i as usize], inv)));
        }
    }
    let ends: Vec<usize> = (0..cells.len())
        .map(|c| cells.get(c + 1).map_or(entries.len(), |n| n.1))
        .collect();
    let (entries, cells, ends) = (&entries, &cells, &ends);
    let test = |a: u32, b: u32, out: &mut Vec<[u32; 2]>| {
        let (i, j) = (a.min(b) as usize, a.max(b) as usize);
        let reach = bound[i] + bound[j] + skin;
        if (x[i] - x[j]).norm_squared() < reach * reach && keep(i, j) {
            out.push([i as u32, j as u32]);
        }
    };
    let mut pairs: Vec<[u32; 2]> = (0..cells.len())
        .into_par_iter()
        .with_min_len(64)
        .flat_map_iter(|c| {
            let (key, start, coord) = cells[c];
            let own = &entries[start..ends[c]];
            let mut out = Vec::new();
            for (a, &(_, i)) in own.iter().enumerate() {
                for &(_, j) in &own[a + 1..] {
                    test(i, j, &mut out);
                }
            }
            for d in HALF_SHELL {
                let nc = [
                    (coord[0] + d[0]).clamp(-CELL_LIMIT, CELL_LIMIT),
                    (coord[1] + d[1]).clamp(-CELL_LIMIT, CELL_LIMIT),
                    (coord[2] + d[2]).clamp(-CELL_LIMIT, CELL_LIMIT),
                ];
                let nk = pack(nc);
                if nk == key {
                    continue;
                }
                if let Ok(n) = cells.binary_search_by(|cc| cc.0.cmp(&nk)) {
                    let other = &entries[cells[n].1..ends[n]];
                    for &(_, i) in own {
                        for &(_, j) in other {
                            test(i, j, &mut out);
                        }
                    }
                }
            }
            out.into_iter()
        })
        .collect();
    pairs.par_sort_unstable();
    pairs.dedup();
    pairs
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn finds_exactly_the_pairs_of_the_brute_force_search() {
        // A deterministic scatter with clusters, of mixed radii.
        let mut x = Vec::new();
        let mut r = Vec::new();
        let mut s: u64 = 12345;
        let mut next = || {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (s >> 11) as f64 / (1u64 << 53) as f64
        };
        for _ in 0..600 {
            x.push(Vec3::new(next(), next(), next() * 0.3));
            r.push(if next() < 0.2 {
                0.0
            } else {
                0.01 + 0.03 * next()
            });
        }
        let skin = 0.01;
        let keep = |i: usize, j: usize| !(i + j).is_multiple_of(7);
        let got = candidate_pairs(&x, &r, skin, keep);
        assert!(Grid::new(&x, &(0..600).collect::<Vec<u32>>(), 0.07).is_some());
        assert_eq!(candidate_pairs_sorted(&x, &r, skin, keep), got);
        // One far particle makes the dense grid too large: the sorted cells answer.
        let (mut xf, mut rf) = (x.clone(), r.clone());
        xf.push(Vec3::new(1e6, 0.0, 0.0));
        rf.push(0.02);
        assert!(Grid::new(&xf, &(0..601).collect::<Vec<u32>>(), 0.07).is_none());
        assert_eq!(candidate_pairs(&xf, &rf, skin, keep), got);
        let mut want = Vec::new();
        for i in 0..x.len() {
            for j in i + 1..x.len() {
                if r[i] > 0.0 && r[j] > 0.0 && keep(i, j) {
                    let reach = r[i] + r[j] + skin;
                    if (x[i] - x[j]).norm_squared() < reach * reach {
                        want.push([i as u32, j as u32]);
                    }
                }
            }
        }
        assert!(
            want.len() > 50,
            "the test scene has too few pairs: {}",
            want.len()
        );
        assert_eq!(got, want);
    }

    /// All pairs (i, j), i < j, within r_i + r_j + skin for which `keep` holds, by testing
    /// every pair.
    fn brute(
        x: &[Vec3],
        r: &[Real],
        skin: Real,
        keep: impl Fn(usize, usize) -> bool,
    ) -> Vec<[u32; 2]> {
        let mut want = Vec::new();
        for i in 0..x.len() {
            for j in i + 1..x.len() {
                if r[i] > 0.0 && r[j] > 0.0 && keep(i, j) {
                    let reach = r[i] + r[j] + skin;
                    if (x[i] - x[j]).norm_squared() < reach * reach {
                        want.push([i as u32, j as u32]);
                    }
                }
            }
        }
        want
    }

    #[test]
    fn a_refresh_of_the_moved_particles_finds_the_pairs_of_the_brute_force_search() {
        let mut s: u64 = 987654321;
        let mut next = || {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (s >> 11) as f64 / (1u64 << 53) as f64
        };
        // A random scatter of mixed radii, and a dense one squashed flat (many pairs each).
        for squash in [0.3, 0.02] {
            let (mut x, mut r) = (Vec::new(), Vec::new());
            for _ in 0..800 {
                x.push(Vec3::new(next(), next() * 0.5, next() * squash));
                r.push(if next() < 0.1 {
                    0.0
                } else {
                    0.01 + 0.02 * next()
                });
            }
            let skin = 0.015;
            let keep = |i: usize, j: usize| !(i + 2 * j).is_multiple_of(5);
            let old = candidate_pairs(&x, &r, skin, keep);
            // Move a tenth of the particles (with a radius) by up to 0.1 in each direction.
            let mut moved = Vec::new();
            for i in 0..x.len() {
                if r[i] > 0.0 && next() < 0.1 {
                    x[i] += Vec3::new(next() - 0.5, next() - 0.5, (next() - 0.5) * squash) * 0.2;
                    moved.push(i as u32);
                }
            }
            let got = refresh_pairs(&old, &x, &r, skin, &moved, None, keep).unwrap();
            let want = brute(&x, &r, skin, keep);
            let of_moved = want
                .iter()
                .filter(|p| {
                    moved.binary_search(&p[0]).is_ok() || moved.binary_search(&p[1]).is_ok()
                })
                .count();
            assert!(
                of_moved > 100 && want.len() > 500,
                "too few pairs to test: {of_moved} of {}",
                want.len()
            );
            assert_eq!(got, want, "squash {squash}");
        }
    }
}

#[cfg(test)]
mod timing {
    use super::*;

    #[test]
    #[ignore]
    fn time_broad_phase() {
        let mut x = Vec::new();
        for b in 0..20 {
            for i in 0..10 {
                for j in 0..10 {
                    for k in 0..10 {
                        x.push(Vec3::new(
                            (b % 5) as f64 * 0.21 + i as f64 * 0.02,
                            (b / 5) as f64 * 0.21 + j as f64 * 0.02,
                            k as f64 * 0.02,
                        ));
                    }
                }
            }
        }
        let r = vec![0.01; x.len()];
        for _ in 0..3 {
            let t = std::time::Instant::now();
            let p = candidate_pairs(&x, &r, 0.01, |i, j| i / 1000 != j / 1000);
            eprintln!(
                "{} pairs in {:.2} ms",
                p.len(),
                t.elapsed().as_secs_f64() * 1e3
            );
        }
    }
}
