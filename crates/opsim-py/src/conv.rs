//! Conversions between numpy arrays and the core's types, and error mapping. All array
//! conversion of the bindings goes through here.

use numpy::{
    PyArray1, PyArray2, PyArray3, PyArrayMethods, PyReadonlyArray1, PyReadonlyArray2,
    PyUntypedArrayMethods,
};
use opsim_core::{Mat3, Quat, Vec3};
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;

/// Core error → ValueError.
pub fn err(e: opsim_core::Error) -> PyErr {
    PyValueError::new_err(e.0)
}

/// Run `f`, turning a Rust panic into a RuntimeError instead of aborting the interpreter.
pub fn guard<T>(what: &str, f: impl FnOnce() -> T) -> PyResult<T> {
    std::panic::catch_unwind(std::panic::AssertUnwindSafe(f)).map_err(|p| {
        let msg = p
            .downcast_ref::<&str>()
            .map(|s| s.to_string())
            .or_else(|| p.downcast_ref::<String>().cloned())
            .unwrap_or_else(|| "unknown panic".into());
        PyRuntimeError::new_err(format!("{what}: internal error ({msg}); please report it"))
    })
}

/// (n, 3) float64 array → points; `n` checked when given.
pub fn vec3s(a: &PyReadonlyArray2<f64>, name: &str, n: Option<usize>) -> PyResult<Vec<Vec3>> {
    let s = a.shape();
    if s[1] != 3 || n.is_some_and(|n| n != s[0]) {
        return Err(PyValueError::new_err(format!(
            "{name}: expected shape ({}, 3), got ({}, {})",
            n.map_or("n".into(), |n| n.to_string()),
            s[0],
            s[1]
        )));
    }
    let v = a.as_array();
    Ok((0..s[0])
        .map(|i| Vec3::new(v[[i, 0]], v[[i, 1]], v[[i, 2]]))
        .collect())
}

/// (n, 4) float64 array of (x, y, z, w) quaternions → unit quaternions (finite, non-zero).
pub fn quats(a: &PyReadonlyArray2<f64>, name: &str, n: usize) -> PyResult<Vec<Quat>> {
    let s = a.shape();
    if s[1] != 4 || s[0] != n {
        return Err(PyValueError::new_err(format!(
            "{name}: expected shape ({n}, 4) quaternions (x, y, z, w), got ({}, {})",
            s[0], s[1]
        )));
    }
    let v = a.as_array();
    (0..n)
        .map(|i| {
            let c = [v[[i, 0]], v[[i, 1]], v[[i, 2]], v[[i, 3]]];
            // Zero or not finite: no rotation. The scale of a quaternion does not matter, so
            // only an all-zero row is refused (components of any finite size normalise).
            if !c.iter().all(|x| x.is_finite()) || c.iter().all(|x| *x == 0.0) {
                return Err(PyValueError::new_err(format!(
                    "{name}: row {i} is not a finite non-zero quaternion ({c:?})"
                )));
            }
            Ok(opsim_core::math::quat_from_xyzw(c))
        })
        .collect()
}

/// (n,) float64 array → Vec, length checked.
pub fn reals(a: &PyReadonlyArray1<f64>, name: &str, n: usize) -> PyResult<Vec<f64>> {
    let v = a.as_array();
    if v.len() != n {
        return Err(PyValueError::new_err(format!(
            "{name}: expected {n} entries, got {}",
            v.len()
        )));
    }
    Ok(v.to_vec())
}

/// 3×3 from a (3, 3) view.
pub fn mat3(a: &numpy::ndarray::ArrayView2<f64>) -> Mat3 {
    Mat3::from_fn(|r, c| a[[r, c]])
}

/// Points → (n, 3) array.
pub fn vec3_array<'py>(py: Python<'py>, v: &[Vec3]) -> Bound<'py, PyArray2<f64>> {
    let flat: Vec<f64> = v.iter().flat_map(|p| [p.x, p.y, p.z]).collect();
    PyArray1::from_vec(py, flat).reshape([v.len(), 3]).unwrap()
}

/// Quaternions → (n, 4) (x, y, z, w) array.
pub fn quat_array<'py>(py: Python<'py>, v: &[Quat]) -> Bound<'py, PyArray2<f64>> {
    let flat: Vec<f64> = v.iter().flat_map(opsim_core::math::quat_to_xyzw).collect();
    PyArray1::from_vec(py, flat).reshape([v.len(), 4]).unwrap()
}

/// Matrices → (n, 3, 3) array.
pub fn mat3_array<'py>(py: Python<'py>, v: &[Mat3]) -> Bound<'py, PyArray3<f64>> {
    let mut flat = Vec::with_capacity(v.len() * 9);
    for m in v {
        for r in 0..3 {
            for c in 0..3 {
                flat.push(m[(r, c)]);
            }
        }
    }
    PyArray1::from_vec(py, flat)
        .reshape([v.len(), 3, 3])
        .unwrap()
}

/// One matrix → (3, 3) array.
pub fn mat3_one<'py>(py: Python<'py>, m: &Mat3) -> Bound<'py, PyArray2<f64>> {
    let flat: Vec<f64> = (0..9).map(|k| m[(k / 3, k % 3)]).collect();
    PyArray1::from_vec(py, flat).reshape([3, 3]).unwrap()
}

/// Vector → (3,) array.
pub fn vec3_one<'py>(py: Python<'py>, v: &Vec3) -> Bound<'py, PyArray1<f64>> {
    PyArray1::from_vec(py, vec![v.x, v.y, v.z])
}
