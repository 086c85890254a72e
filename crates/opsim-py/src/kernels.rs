//! Bindings of the pure kernels: rotation extraction, one-group shape matching, neighbours.

use crate::conv::{self, err, guard};
use numpy::{
    PyArray2, PyArray3, PyArrayMethods, PyReadonlyArray1, PyReadonlyArray2, PyReadonlyArray3,
};
use opsim_core::shape_match::{match_single, Mode};
use opsim_core::Mat3;
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::PyDict;

/// Polar rotations of a stack of matrices (n, 3, 3).
#[pyfunction]
fn polar_rotation_batch<'py>(
    py: Python<'py>,
    a: PyReadonlyArray3<'py, f64>,
) -> PyResult<Bound<'py, PyArray3<f64>>> {
    let v = a.as_array();
    let n = v.shape()[0];
    let mats: Vec<Mat3> = (0..n).map(|k| Mat3::from_fn(|r, c| v[[k, r, c]])).collect();
    if mats.iter().any(|m| !m.iter().all(|x| x.is_finite())) {
        return Err(PyValueError::new_err("A: contains NaN or inf"));
    }
    let out = py.allow_threads(|| {
        guard("polar_rotation", || {
            use rayon::prelude::*;
            mats.par_iter()
                .map(opsim_core::polar::polar_rotation)
                .collect::<Vec<_>>()
        })
    })?;
    Ok(conv::mat3_array(py, &out))
}

/// Reference polar rotation by SVD (for tests and comparisons).
#[pyfunction]
fn polar_rotation_svd<'py>(
    py: Python<'py>,
    a: PyReadonlyArray2<'py, f64>,
) -> PyResult<Bound<'py, PyArray2<f64>>> {
    let m = conv::mat3(&a.as_array());
    Ok(conv::mat3_one(
        py,
        &opsim_core::polar::polar_rotation_svd(&m),
    ))
}

/// One-group shape matching; returns a dict with goals, rotation, center, moment.
#[pyfunction]
#[pyo3(signature = (rest, current, masses, rest_orientations=None, orientations=None, radii=None, mode="rigid", beta=0.0))]
#[allow(clippy::too_many_arguments)]
fn shape_match<'py>(
    py: Python<'py>,
    rest: PyReadonlyArray2<'py, f64>,
    current: PyReadonlyArray2<'py, f64>,
    masses: PyReadonlyArray1<'py, f64>,
    rest_orientations: Option<PyReadonlyArray2<'py, f64>>,
    orientations: Option<PyReadonlyArray2<'py, f64>>,
    radii: Option<PyReadonlyArray2<'py, f64>>,
    mode: &str,
    beta: f64,
) -> PyResult<Bound<'py, PyDict>> {
    let rest_v = conv::vec3s(&rest, "rest", None)?;
    let n = rest_v.len();
    let cur = conv::vec3s(&current, "current", Some(n))?;
    let m = conv::reals(&masses, "masses", n)?;
    let mode = Mode::parse(mode).map_err(err)?;
    let any = rest_orientations.is_some() || orientations.is_some() || radii.is_some();
    let orient = if any {
        let rad = match &radii {
            Some(r) => conv::vec3s(r, "radii", Some(n))?,
            None => {
                return Err(PyValueError::new_err(
                    "radii: required with orientations (n, 3) ellipsoid radii",
                ))
            }
        };
        let qr = match &rest_orientations {
            Some(q) => conv::quats(q, "rest_orientations", n)?,
            None => vec![opsim_core::Quat::identity(); n],
        };
        let qn = match &orientations {
            Some(q) => conv::quats(q, "orientations", n)?,
            None => qr.clone(),
        };
        Some((qr, qn, rad))
    } else {
        None
    };
    let res = guard("shape_match", || {
        match_single(
            &rest_v,
            &cur,
            &m,
            orient
                .as_ref()
                .map(|(a, b, c)| (a.as_slice(), b.as_slice(), c.as_slice())),
            mode,
            beta,
        )
    })?
    .map_err(err)?;
    let d = PyDict::new(py);
    d.set_item("goals", conv::vec3_array(py, &res.goals))?;
    d.set_item("rotation", conv::mat3_one(py, &res.rotation))?;
    d.set_item("center", conv::vec3_one(py, &res.center))?;
    d.set_item("moment", conv::mat3_one(py, &res.moment))?;
    Ok(d)
}

/// Undirected edges (i < j) between points within `radius`, as an (m, 2) int64 array.
#[pyfunction]
fn radius_edges<'py>(
    py: Python<'py>,
    points: PyReadonlyArray2<'py, f64>,
    radius: f64,
) -> PyResult<Bound<'py, PyArray2<i64>>> {
    let pts = conv::vec3s(&points, "points", None)?;
    let edges = py
        .allow_threads(|| {
            guard("radius_edges", || {
                opsim_core::neighbors::radius_edges(&pts, radius)
            })
        })?
        .map_err(err)?;
    let flat: Vec<i64> = edges
        .iter()
        .flat_map(|e| [e[0] as i64, e[1] as i64])
        .collect();
    Ok(numpy::PyArray1::from_vec(py, flat)
        .reshape([edges.len(), 2])
        .unwrap())
}

/// Register the kernel functions.
pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(polar_rotation_batch, m)?)?;
    m.add_function(wrap_pyfunction!(polar_rotation_svd, m)?)?;
    m.add_function(wrap_pyfunction!(shape_match, m)?)?;
    m.add_function(wrap_pyfunction!(radius_edges, m)?)?;
    Ok(())
}
