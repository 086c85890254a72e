//! Broad phase: candidate particle pairs from a sorted cell grid.
//!
//! Cells are cubes of side `cell` (at least the largest contact diameter plus the skin), so a
//! pair within reach lies in the same or neighbouring cells. The (cell, particle) entries are
//! sorted — unique keys, so the order, and everything after it, does not depend on the thread
//! count — and every occupied cell is tested against itself and the 13 neighbours of a
//! half-shell (found by binary search among the occupied cells), each pair once; the pairs
//! found are sorted at the end. Cell coordinates are clamped to ±2²⁰ cells: a scene larger
//! than that shares border cells, which costs distance tests, never a wrong pair.
//!
//! (A first version hashed the 27 neighbour cells of every particle: 20 ms for 20,000
//! particles on one thread of the project's sandbox; this one does the same list in about a
//! third of that: `cargo test --release --lib time_broad -- --ignored --nocapture`.)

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
