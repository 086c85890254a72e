//! Connectivity graphs: edges between particles closer than a radius (uniform spatial hash),
//! and the implicit groups of [OP11] built from a graph (each particle with its neighbours).

use crate::error::{Error, Result};
use crate::math::{Real, Vec3};
use std::collections::HashMap;

/// Undirected edges (i < j, sorted) between points at distance ≤ `radius`.
pub fn radius_edges(points: &[Vec3], radius: Real) -> Result<Vec<[u32; 2]>> {
    crate::error::check_positive("group_radius", radius)?;
    crate::error::check_points("points", points)?;
    let inv = 1.0 / radius;
    let cell = |p: &Vec3| {
        (
            (p.x * inv).floor() as i64,
            (p.y * inv).floor() as i64,
            (p.z * inv).floor() as i64,
        )
    };
    let mut grid: HashMap<(i64, i64, i64), Vec<u32>> = HashMap::new();
    for (i, p) in points.iter().enumerate() {
        grid.entry(cell(p)).or_default().push(i as u32);
    }
    let r2 = radius * radius;
    let mut edges = Vec::new();
    for (i, p) in points.iter().enumerate() {
        let (cx, cy, cz) = cell(p);
        for dx in -1..=1 {
            for dy in -1..=1 {
                for dz in -1..=1 {
                    if let Some(list) = grid.get(&(cx + dx, cy + dy, cz + dz)) {
                        for &j in list {
                            if (j as usize) > i && (points[j as usize] - p).norm_squared() <= r2 {
                                edges.push([i as u32, j]);
                            }
                        }
                    }
                }
            }
        }
    }
    edges.sort_unstable();
    Ok(edges)
}

/// Implicit groups from a graph: group i = {i} ∪ neighbours(i), sorted, with i first.
pub fn implicit_groups(n: usize, edges: &[[u32; 2]]) -> Result<Vec<Vec<u32>>> {
    let mut groups: Vec<Vec<u32>> = (0..n as u32).map(|i| vec![i]).collect();
    for (k, e) in edges.iter().enumerate() {
        let (a, b) = (e[0] as usize, e[1] as usize);
        if a >= n || b >= n {
            return Err(Error::new(format!(
                "edges: edge {k} ({a}, {b}) refers to a particle outside 0..{n}"
            )));
        }
        if a == b {
            continue;
        }
        groups[a].push(b as u32);
        groups[b].push(a as u32);
    }
    for g in groups.iter_mut() {
        let first = g[0];
        g[1..].sort_unstable();
        g.dedup();
        debug_assert_eq!(g[0], first);
    }
    Ok(groups)
}
