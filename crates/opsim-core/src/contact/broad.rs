//! Broad phase: candidate particle pairs from a spatial hash.
//!
//! Cells are cubes of side `cell` (at least the largest contact diameter plus the skin), so a
//! pair within reach lies in neighbouring cells. Each particle's cell is hashed into a table
//! of 2^k ≥ 2N buckets; the (bucket, particle) entries are sorted — unique keys, so the order,
//! and everything after it, does not depend on the thread count — and each particle looks at
//! the distinct buckets of its 27 neighbour cells, keeping partners of larger index. Distinct
//! cells that share a bucket cost a distance test, never a wrong pair.

use crate::math::{Real, Vec3};
use rayon::prelude::*;

/// Bucket of a cell in a table of `mask + 1` buckets.
#[inline]
fn bucket(c: [i64; 3], mask: u64) -> u32 {
    let h = (c[0] as u64).wrapping_mul(73_856_093)
        ^ (c[1] as u64).wrapping_mul(19_349_663)
        ^ (c[2] as u64).wrapping_mul(83_492_791);
    (h & mask) as u32
}

#[inline]
fn cell_of(x: &Vec3, inv: Real) -> [i64; 3] {
    // `as` saturates: coordinates beyond the i64 range of cells share the border cells.
    [
        (x.x * inv).floor() as i64,
        (x.y * inv).floor() as i64,
        (x.z * inv).floor() as i64,
    ]
}

/// Pairs (i, j), i < j, of particles with `bound > 0` whose centres are closer than
/// `bound_i + bound_j + skin` and for which `keep(i, j)` holds; sorted by (i, j).
pub fn candidate_pairs<F>(x: &[Vec3], bound: &[Real], skin: Real, keep: F) -> Vec<[u32; 2]>
where
    F: Fn(usize, usize) -> bool + Sync,
{
    let active: Vec<u32> = (0..x.len() as u32)
        .filter(|&i| bound[i as usize] > 0.0)
        .collect();
    if active.len() < 2 {
        return Vec::new();
    }
    let r_max = active
        .iter()
        .map(|&i| bound[i as usize])
        .fold(0.0, Real::max);
    let cell = 2.0 * r_max + skin;
    let inv = 1.0 / cell;
    let mask = ((2 * active.len()).next_power_of_two() - 1) as u64;
    let mut entries: Vec<(u32, u32)> = active
        .par_iter()
        .with_min_len(1024)
        .map(|&i| (bucket(cell_of(&x[i as usize], inv), mask), i))
        .collect();
    entries.par_sort_unstable();
    let mut starts = vec![0u32; mask as usize + 2];
    for e in &entries {
        starts[e.0 as usize + 1] += 1;
    }
    for b in 0..=mask as usize {
        starts[b + 1] += starts[b];
    }
    let (entries, starts) = (&entries, &starts);
    active
        .par_iter()
        .with_min_len(128)
        .flat_map_iter(|&i| {
            let i = i as usize;
            let c = cell_of(&x[i], inv);
            let mut buckets = [0u32; 27];
            let mut k = 0;
            for dx in -1..=1 {
                for dy in -1..=1 {
                    for dz in -1..=1 {
                        let n = [
                            c[0].saturating_add(dx),
                            c[1].saturating_add(dy),
                            c[2].saturating_add(dz),
                        ];
                        buckets[k] = bucket(n, mask);
                        k += 1;
                    }
                }
            }
            buckets.sort_unstable();
            let mut out: Vec<[u32; 2]> = Vec::new();
            let mut prev = u32::MAX;
            for &b in &buckets {
                if b == prev {
                    continue;
                }
                prev = b;
                for e in &entries[starts[b as usize] as usize..starts[b as usize + 1] as usize] {
                    let j = e.1 as usize;
                    if j <= i {
                        continue;
                    }
                    let reach = bound[i] + bound[j] + skin;
                    if (x[i] - x[j]).norm_squared() < reach * reach && keep(i, j) {
                        out.push([i as u32, j as u32]);
                    }
                }
            }
            out.sort_unstable();
            out.into_iter()
        })
        .collect()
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
}
