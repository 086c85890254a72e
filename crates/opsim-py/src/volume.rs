//! Binding helpers for the physical solver's affine terms ([`opsim_core::volume`]): array
//! conversion and validation only.

use crate::conv::err;
use numpy::{PyReadonlyArray2, PyReadonlyArray3};
use opsim_core::physical::affine::{AffineKind, AffineTerm};
use opsim_core::world::World;
use opsim_core::{Mat3, Vec3};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;

/// Build the terms from flat arrays and set them on `world`.
pub fn set_affine_terms(
    world: &mut World,
    groups: Vec<usize>,
    kinds: Vec<String>,
    metrics: PyReadonlyArray3<f64>,
    b: PyReadonlyArray2<f64>,
) -> PyResult<()> {
    let nt = groups.len();
    let m = metrics.as_array();
    let b = b.as_array();
    if kinds.len() != nt || m.shape() != [nt, 3, 3] {
        return Err(PyValueError::new_err(format!(
            "affine terms: expected {nt} kinds and metrics of shape ({nt}, 3, 3), got {} and {:?}",
            kinds.len(),
            m.shape()
        )));
    }
    if b.ncols() != 3 {
        return Err(PyValueError::new_err(format!(
            "b: expected shape (n, 3), got {:?}",
            b.shape()
        )));
    }
    let mut terms = Vec::with_capacity(nt);
    let mut row = 0usize;
    for t in 0..nt {
        let g = groups[t];
        if g >= world.groups().len() {
            return Err(PyValueError::new_err(format!(
                "groups[{t}]: group {g} outside 0..{}",
                world.groups().len()
            )));
        }
        let size = world.groups().range(g).len();
        if row + size > b.nrows() {
            return Err(PyValueError::new_err(format!(
                "b: {} rows are too few for the members of the groups given",
                b.nrows()
            )));
        }
        let bv: Vec<Vec3> = (row..row + size)
            .map(|r| Vec3::new(b[[r, 0]], b[[r, 1]], b[[r, 2]]))
            .collect();
        row += size;
        let metric = Mat3::from_fn(|i, j| m[[t, i, j]]);
        terms.push(AffineTerm {
            group: g,
            kind: AffineKind::parse(&kinds[t]).map_err(err)?,
            metric,
            b: bv,
        });
    }
    if row != b.nrows() {
        return Err(PyValueError::new_err(format!(
            "b: expected {row} rows (the members of the groups given), got {}",
            b.nrows()
        )));
    }
    world.set_affine_terms(terms).map_err(err)
}
