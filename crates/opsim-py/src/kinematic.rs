//! Bindings of kinematic pins and attachments ([`opsim_core::state::kinematic`]).
//! Module-level functions taking the world, as for contact; `opsim.World` wraps them.

use crate::contact::parse_motion;
use crate::conv::{self, err};
use crate::world::PyWorld;
use numpy::{PyArray1, PyReadonlyArray1, PyReadonlyArray2};
use opsim_core::state::kinematic::{Motion, PinDriver};
use opsim_core::Vec3;
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::PyDict;

fn indices(name: &str, v: &[i64]) -> PyResult<Vec<usize>> {
    v.iter()
        .map(|&i| {
            usize::try_from(i)
                .map_err(|_| PyValueError::new_err(format!("{name}: particle {i} outside 0..n")))
        })
        .collect()
}

/// Pin particles and move them rigidly: `motion` "fixed", "velocity" or "keyframes" (as for
/// colliders; keyframe positions are displacements of `pivot`, rotations about it; `pivot`
/// defaults to the particles' centroid). Returns the motion's index.
#[pyfunction]
#[pyo3(signature = (w, particles, motion, velocity=[0.0; 3], angular_velocity=[0.0; 3], times=None, key_positions=None, key_rotations=None, pivot=None))]
#[allow(clippy::too_many_arguments)]
fn pin_motion(
    mut w: PyRefMut<'_, PyWorld>,
    particles: Vec<i64>,
    motion: &str,
    velocity: [f64; 3],
    angular_velocity: [f64; 3],
    times: Option<PyReadonlyArray1<f64>>,
    key_positions: Option<PyReadonlyArray2<f64>>,
    key_rotations: Option<PyReadonlyArray2<f64>>,
    pivot: Option<[f64; 3]>,
) -> PyResult<usize> {
    let idx = indices("particles", &particles)?;
    let m = parse_motion(
        motion,
        velocity,
        angular_velocity,
        times,
        key_positions,
        key_rotations,
    )?;
    w.inner
        .pin_motion(&idx, m, pivot.map(Vec3::from))
        .map_err(err)
}

/// Pin particles to a collider: they move rigidly with it. Returns the motion's index.
#[pyfunction]
fn attach_to_collider(
    mut w: PyRefMut<'_, PyWorld>,
    particles: Vec<i64>,
    collider: usize,
) -> PyResult<usize> {
    let idx = indices("particles", &particles)?;
    w.inner.attach_to_collider(&idx, collider).map_err(err)
}

/// The pin motions as dicts: particles, kind ("fixed", "velocity", "keyframes", "collider"),
/// collider (its index, or None), pivot (or None).
#[pyfunction]
fn pin_motions<'py>(py: Python<'py>, w: PyRef<'_, PyWorld>) -> PyResult<Vec<Bound<'py, PyDict>>> {
    w.inner
        .pin_motions()
        .iter()
        .map(|g| {
            let d = PyDict::new(py);
            let ids: Vec<i64> = g.particles.iter().map(|&i| i as i64).collect();
            d.set_item("particles", PyArray1::from_vec(py, ids))?;
            match &g.driver {
                PinDriver::Motion { motion, pivot, .. } => {
                    let kind = match motion {
                        Motion::Fixed => "fixed",
                        Motion::Velocity { .. } => "velocity",
                        Motion::Keyframes(_) => "keyframes",
                    };
                    d.set_item("kind", kind)?;
                    d.set_item("collider", py.None())?;
                    d.set_item("pivot", [pivot.x, pivot.y, pivot.z])?;
                }
                PinDriver::Collider { collider, .. } => {
                    d.set_item("kind", "collider")?;
                    d.set_item("collider", *collider)?;
                    d.set_item("pivot", py.None())?;
                }
            }
            Ok(d)
        })
        .collect()
}

/// Remove every pin motion (the particles stay pinned where they are).
#[pyfunction]
fn clear_pin_motions(mut w: PyRefMut<'_, PyWorld>) {
    w.inner.clear_pin_motions();
}

/// Targets of pinned particles for the next step only.
#[pyfunction]
fn set_pin_targets(
    mut w: PyRefMut<'_, PyWorld>,
    particles: Vec<i64>,
    positions: PyReadonlyArray2<f64>,
) -> PyResult<()> {
    let idx = indices("indices", &particles)?;
    let y = conv::vec3s(&positions, "positions", Some(idx.len()))?;
    w.inner.set_pin_targets(&idx, &y).map_err(err)
}

/// Attach particle a[k] to particle b[k] (distance constraints at their current distance,
/// compliance in m/N, 0 hard). Returns the index of the first new attachment.
#[pyfunction]
fn attach(
    mut w: PyRefMut<'_, PyWorld>,
    a: Vec<i64>,
    b: Vec<i64>,
    compliance: f64,
) -> PyResult<usize> {
    let (a, b) = (indices("a", &a)?, indices("b", &b)?);
    w.inner.attach(&a, &b, compliance).map_err(err)
}

/// The attachments: (a, b, rest length, compliance) as arrays.
#[pyfunction]
#[allow(clippy::type_complexity)]
fn attachments<'py>(
    py: Python<'py>,
    w: PyRef<'_, PyWorld>,
) -> (
    Bound<'py, PyArray1<i64>>,
    Bound<'py, PyArray1<i64>>,
    Bound<'py, PyArray1<f64>>,
    Bound<'py, PyArray1<f64>>,
) {
    let l = w.inner.attachments();
    (
        PyArray1::from_vec(py, l.iter().map(|l| l.a as i64).collect()),
        PyArray1::from_vec(py, l.iter().map(|l| l.b as i64).collect()),
        PyArray1::from_vec(py, l.iter().map(|l| l.rest).collect()),
        PyArray1::from_vec(py, l.iter().map(|l| l.compliance).collect()),
    )
}

/// Tension (N) of every attachment in the last step.
#[pyfunction]
fn attachment_tensions<'py>(py: Python<'py>, w: PyRef<'_, PyWorld>) -> Bound<'py, PyArray1<f64>> {
    PyArray1::from_vec(py, w.inner.attachment_tensions())
}

/// Remove every attachment.
#[pyfunction]
fn clear_attachments(mut w: PyRefMut<'_, PyWorld>) {
    w.inner.clear_attachments();
}

/// Register the functions.
pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(pin_motion, m)?)?;
    m.add_function(wrap_pyfunction!(attach_to_collider, m)?)?;
    m.add_function(wrap_pyfunction!(pin_motions, m)?)?;
    m.add_function(wrap_pyfunction!(clear_pin_motions, m)?)?;
    m.add_function(wrap_pyfunction!(set_pin_targets, m)?)?;
    m.add_function(wrap_pyfunction!(attach, m)?)?;
    m.add_function(wrap_pyfunction!(attachments, m)?)?;
    m.add_function(wrap_pyfunction!(attachment_tensions, m)?)?;
    m.add_function(wrap_pyfunction!(clear_attachments, m)?)?;
    Ok(())
}
