//! Binding of [`opsim_core::skinning::Skin`]: linear blend skinning, `deform` without the GIL.

use crate::conv::{self, err, guard};
use numpy::{PyArray2, PyReadonlyArray2, PyUntypedArrayMethods};
use opsim_core::skinning::{Skin, MAX_INFLUENCES};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;

fn rows4<T: Copy + numpy::Element>(
    a: &PyReadonlyArray2<T>,
    name: &str,
    n: usize,
) -> PyResult<Vec<[T; MAX_INFLUENCES]>> {
    let s = a.shape();
    if s[0] != n || s[1] != MAX_INFLUENCES {
        return Err(PyValueError::new_err(format!(
            "{name}: expected shape ({n}, {MAX_INFLUENCES}), got ({}, {})",
            s[0], s[1]
        )));
    }
    let v = a.as_array();
    Ok((0..n)
        .map(|i| [v[[i, 0]], v[[i, 1]], v[[i, 2]], v[[i, 3]]])
        .collect())
}

/// Skinning weights and rest-frame offsets. Use the Python wrapper `opsim.skinning.Skin`.
#[pyclass(name = "Skin", module = "opsim._opsim")]
pub struct PySkin {
    inner: Skin,
}

#[pymethods]
impl PySkin {
    /// Bind (V, 3) vertices to particles: (V, 4) indices and weights, (N, 3) rest positions,
    /// (N, 4) rest orientations (x, y, z, w).
    #[new]
    fn new(
        vertices: PyReadonlyArray2<f64>,
        rest_positions: PyReadonlyArray2<f64>,
        rest_orientations: PyReadonlyArray2<f64>,
        indices: PyReadonlyArray2<i64>,
        weights: PyReadonlyArray2<f64>,
    ) -> PyResult<Self> {
        let v = conv::vec3s(&vertices, "vertices", None)?;
        let x = conv::vec3s(&rest_positions, "rest_positions", None)?;
        let q = conv::quats(&rest_orientations, "rest_orientations", x.len())?;
        let idx64 = rows4(&indices, "indices", v.len())?;
        let mut idx = Vec::with_capacity(idx64.len());
        for (r, row) in idx64.iter().enumerate() {
            if let Some(j) = row.iter().find(|&&j| j < 0 || j as usize >= x.len()) {
                return Err(PyValueError::new_err(format!(
                    "indices: vertex {r} refers to particle {j} outside 0..{}",
                    x.len()
                )));
            }
            idx.push(row.map(|j| j as u32));
        }
        let w = rows4(&weights, "weights", v.len())?;
        let inner = guard("Skin", || Skin::new(&v, &x, &q, &idx, &w))?.map_err(err)?;
        Ok(PySkin { inner })
    }

    /// Deformed (V, 3) vertices for (N, 3) positions and (N, 4) orientations.
    fn deform<'py>(
        &self,
        py: Python<'py>,
        positions: PyReadonlyArray2<'py, f64>,
        orientations: PyReadonlyArray2<'py, f64>,
    ) -> PyResult<Bound<'py, PyArray2<f64>>> {
        let n = self.inner.num_particles();
        let x = conv::vec3s(&positions, "positions", Some(n))?;
        let q = conv::quats(&orientations, "orientations", n)?;
        let out = py
            .allow_threads(|| guard("Skin.deform", || self.inner.deform(&x, &q)))?
            .map_err(err)?;
        Ok(conv::vec3_array(py, &out))
    }

    /// Number of vertices.
    #[getter]
    fn num_vertices(&self) -> usize {
        self.inner.len()
    }

    /// Number of particles.
    #[getter]
    fn num_particles(&self) -> usize {
        self.inner.num_particles()
    }

    /// (V, 4) normalised weights.
    #[getter]
    fn weights<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        let rows: Vec<Vec<f64>> = self.inner.weights().iter().map(|w| w.to_vec()).collect();
        PyArray2::from_vec2(py, &rows).unwrap()
    }

    /// (V, 4) particle indices.
    #[getter]
    fn indices<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<i64>> {
        let rows: Vec<Vec<i64>> = self
            .inner
            .indices()
            .iter()
            .map(|r| r.iter().map(|&j| j as i64).collect())
            .collect();
        PyArray2::from_vec2(py, &rows).unwrap()
    }
}

/// Add the skinning class to the module.
pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PySkin>()?;
    Ok(())
}
