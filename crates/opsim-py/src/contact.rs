//! Bindings of contact ([`opsim_core::contact`]): particle–particle settings, per-body
//! switches, colliders and the contact timer. Module-level functions taking the world, so that
//! the `World` class's own file stays as it is; `opsim.World` wraps them.

use crate::conv::{self, err};
use crate::world::PyWorld;
use numpy::{PyReadonlyArray1, PyReadonlyArray2};
use opsim_core::contact::colliders::{ColliderDesc, ColliderShape, Keyframe, Motion};
use opsim_core::math::{quat_from_xyzw, quat_to_xyzw};
use opsim_core::{Quat, Vec3};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::PyDict;

/// Contact settings: (enabled, friction_static, friction_kinetic, restitution, relaxation,
/// passes).
#[pyfunction]
fn contact_settings(w: PyRef<'_, PyWorld>) -> (bool, f64, f64, f64, f64, usize) {
    let c = w.inner.params().contact;
    (
        c.enabled,
        c.friction_static,
        c.friction_kinetic,
        c.restitution,
        c.relaxation,
        c.passes,
    )
}

/// Set the contact settings (validated; unchanged on error).
#[pyfunction]
#[allow(clippy::too_many_arguments)]
fn set_contact_settings(
    mut w: PyRefMut<'_, PyWorld>,
    enabled: bool,
    friction_static: f64,
    friction_kinetic: f64,
    restitution: f64,
    relaxation: f64,
    passes: i64,
) -> PyResult<()> {
    let passes = usize::try_from(passes).unwrap_or(0);
    w.inner
        .update_params(|p| {
            p.contact.enabled = enabled;
            p.contact.friction_static = friction_static;
            p.contact.friction_kinetic = friction_kinetic;
            p.contact.restitution = restitution;
            p.contact.relaxation = relaxation;
            p.contact.passes = passes;
        })
        .map_err(err)
}

/// Per-body particle–particle contact switches.
#[pyfunction]
fn body_contact(w: PyRef<'_, PyWorld>) -> Vec<bool> {
    w.inner.bodies().iter().map(|b| b.contact).collect()
}

/// Turn particle–particle contact of one body on or off.
#[pyfunction]
fn set_body_contact(mut w: PyRefMut<'_, PyWorld>, body: usize, on: bool) -> PyResult<()> {
    w.inner.set_body_contact(body, on).map_err(err)
}

fn vec3(v: [f64; 3]) -> Vec3 {
    Vec3::new(v[0], v[1], v[2])
}

fn quat(name: &str, q: [f64; 4]) -> PyResult<Quat> {
    if !q.iter().all(|x| x.is_finite()) || q.iter().all(|x| *x == 0.0) {
        return Err(PyValueError::new_err(format!(
            "{name}: not a finite non-zero quaternion (x, y, z, w): {q:?}"
        )));
    }
    Ok(quat_from_xyzw(q))
}

/// A motion from the bindings' arguments: "fixed", "velocity" (`velocity`, `angular_velocity`)
/// or "keyframes" (`times`, `key_positions`, `key_rotations` (x, y, z, w)).
pub(crate) fn parse_motion(
    motion: &str,
    velocity: [f64; 3],
    angular_velocity: [f64; 3],
    times: Option<PyReadonlyArray1<f64>>,
    key_positions: Option<PyReadonlyArray2<f64>>,
    key_rotations: Option<PyReadonlyArray2<f64>>,
) -> PyResult<Motion> {
    Ok(match motion {
        "fixed" => Motion::Fixed,
        "velocity" => Motion::Velocity {
            linear: vec3(velocity),
            angular: vec3(angular_velocity),
        },
        "keyframes" => {
            let (Some(t), Some(p), Some(q)) = (times, key_positions, key_rotations) else {
                return Err(PyValueError::new_err(
                    "keyframes: give times (k,), positions (k, 3) and rotations (k, 4)",
                ));
            };
            let t = t.as_array().to_vec();
            let p = conv::vec3s(&p, "keyframes.positions", Some(t.len()))?;
            let q = conv::quats(&q, "keyframes.rotations", t.len())?;
            Motion::Keyframes(
                (0..t.len())
                    .map(|i| Keyframe {
                        time: t[i],
                        position: p[i],
                        rotation: q[i],
                    })
                    .collect(),
            )
        }
        _ => {
            return Err(PyValueError::new_err(format!(
                "motion: unknown {motion:?}; expected fixed, velocity or keyframes"
            )))
        }
    })
}

/// Add a collider; returns its index. `kind` is "sphere" (dims = [radius]), "box"
/// ([hx, hy, hz] half-extents), "capsule" ([half_length, radius], axis z), "plane" (no dims;
/// the half-space z ≤ 0 of its frame), "rect" ([half_x, half_y], two-sided, in z = 0) or "mesh"
/// (`vertices`, `triangles`, `solid`). `motion` is "fixed", "velocity" (`velocity`,
/// `angular_velocity`) or "keyframes" (`times`, `key_positions`, `key_rotations` (x, y, z, w)).
#[pyfunction]
#[pyo3(signature = (w, kind, dims, position, rotation, friction, motion="fixed", vertices=None, triangles=None, solid=false, velocity=[0.0; 3], angular_velocity=[0.0; 3], times=None, key_positions=None, key_rotations=None))]
#[allow(clippy::too_many_arguments)]
fn add_collider(
    mut w: PyRefMut<'_, PyWorld>,
    kind: &str,
    dims: Vec<f64>,
    position: [f64; 3],
    rotation: [f64; 4],
    friction: f64,
    motion: &str,
    vertices: Option<PyReadonlyArray2<f64>>,
    triangles: Option<PyReadonlyArray2<i64>>,
    solid: bool,
    velocity: [f64; 3],
    angular_velocity: [f64; 3],
    times: Option<PyReadonlyArray1<f64>>,
    key_positions: Option<PyReadonlyArray2<f64>>,
    key_rotations: Option<PyReadonlyArray2<f64>>,
) -> PyResult<usize> {
    let need = |n: usize| -> PyResult<()> {
        if dims.len() != n {
            return Err(PyValueError::new_err(format!(
                "dims: a {kind} takes {n} dimensions, got {}",
                dims.len()
            )));
        }
        Ok(())
    };
    let shape = match kind {
        "sphere" => {
            need(1)?;
            ColliderShape::Sphere { radius: dims[0] }
        }
        "box" => {
            need(3)?;
            ColliderShape::Box {
                half_extents: Vec3::new(dims[0], dims[1], dims[2]),
            }
        }
        "capsule" => {
            need(2)?;
            ColliderShape::Capsule {
                half_length: dims[0],
                radius: dims[1],
            }
        }
        "plane" => {
            need(0)?;
            ColliderShape::Plane
        }
        "rect" => {
            need(2)?;
            ColliderShape::Rect {
                half_x: dims[0],
                half_y: dims[1],
            }
        }
        "mesh" => {
            let (Some(v), Some(t)) = (vertices, triangles) else {
                return Err(PyValueError::new_err(
                    "mesh: give vertices (n, 3) and triangles (m, 3)",
                ));
            };
            let verts = conv::vec3s(&v, "mesh.vertices", None)?;
            let t = t.as_array();
            if t.ndim() != 2 || t.shape()[1] != 3 {
                return Err(PyValueError::new_err(
                    "mesh.triangles: expected shape (m, 3)",
                ));
            }
            let nv = verts.len() as i64;
            let mut tris = Vec::with_capacity(t.shape()[0]);
            for r in 0..t.shape()[0] {
                let mut tri = [0u32; 3];
                for c in 0..3 {
                    let i = t[[r, c]];
                    if i < 0 || i >= nv {
                        return Err(PyValueError::new_err(format!(
                            "mesh.triangles: row {r} refers to vertex {i}, outside 0..{nv}"
                        )));
                    }
                    tri[c] = i as u32;
                }
                tris.push(tri);
            }
            ColliderShape::Mesh {
                vertices: verts,
                triangles: tris,
                solid,
            }
        }
        _ => {
            return Err(PyValueError::new_err(format!(
                "kind: unknown collider {kind:?}; expected sphere, box, capsule, plane, rect \
                 or mesh"
            )))
        }
    };
    let motion = parse_motion(
        motion,
        velocity,
        angular_velocity,
        times,
        key_positions,
        key_rotations,
    )?;
    let desc = ColliderDesc {
        shape,
        position: vec3(position),
        rotation: quat("rotation", rotation)?,
        friction,
        motion,
    };
    w.inner.add_collider(desc).map_err(err)
}

/// The colliders as dicts (kind, position, rotation (x, y, z, w), friction, solid, motion).
#[pyfunction]
fn colliders<'py>(py: Python<'py>, w: PyRef<'_, PyWorld>) -> PyResult<Vec<Bound<'py, PyDict>>> {
    w.inner
        .colliders()
        .iter()
        .map(|c| {
            let d = PyDict::new(py);
            let desc = c.desc();
            d.set_item("kind", desc.shape.kind())?;
            d.set_item(
                "position",
                [desc.position.x, desc.position.y, desc.position.z],
            )?;
            d.set_item("rotation", quat_to_xyzw(&desc.rotation))?;
            d.set_item("friction", desc.friction)?;
            d.set_item("solid", c.solid())?;
            let motion = match desc.motion {
                Motion::Fixed => "fixed",
                Motion::Velocity { .. } => "velocity",
                Motion::Keyframes(_) => "keyframes",
            };
            d.set_item("motion", motion)?;
            Ok(d)
        })
        .collect()
}

/// Pose of collider `i` at world time `t`: (position, rotation (x, y, z, w)).
#[pyfunction]
fn collider_pose(w: PyRef<'_, PyWorld>, i: usize, t: f64) -> PyResult<([f64; 3], [f64; 4])> {
    let cs = w.inner.colliders();
    let c = cs.get(i).ok_or_else(|| {
        PyValueError::new_err(format!(
            "collider: no collider {i}; the world has {}",
            cs.len()
        ))
    })?;
    if !t.is_finite() {
        return Err(PyValueError::new_err(format!("t: must be finite, got {t}")));
    }
    let p = c.pose_at(t);
    let v = p.translation.vector;
    Ok(([v.x, v.y, v.z], quat_to_xyzw(&p.rotation)))
}

/// Remove every collider.
#[pyfunction]
fn clear_colliders(mut w: PyRefMut<'_, PyWorld>) {
    w.inner.clear_colliders();
}

/// Statistics of the last step's contact and the accumulated contact time (s).
#[pyfunction]
fn contact_stats<'py>(py: Python<'py>, w: PyRef<'_, PyWorld>) -> PyResult<Bound<'py, PyDict>> {
    let s = w.inner.contact_stats();
    let d = PyDict::new(py);
    d.set_item("candidates", s.candidates)?;
    d.set_item("active_pairs", s.active_pairs)?;
    d.set_item("collider_contacts", s.collider_contacts)?;
    d.set_item("rebuilds", s.rebuilds)?;
    d.set_item("final_passes", s.final_passes)?;
    d.set_item("partial_rebuilds", s.partial_rebuilds)?;
    d.set_item("refreshed", s.refreshed)?;
    d.set_item("seconds", s.seconds)?;
    d.set_item("broad_seconds", s.broad_seconds)?;
    d.set_item("pair_seconds", s.pair_seconds)?;
    d.set_item("collider_seconds", s.collider_seconds)?;
    d.set_item("velocity_seconds", s.velocity_seconds)?;
    // The physical integrator's constrained contacts (docs/engine.md, Constrained contact).
    let c = w.inner.constraint_stats();
    d.set_item("constrained_solves", c.solves)?;
    d.set_item("constrained_rounds", c.rounds)?;
    d.set_item("constrained_active", c.active)?;
    d.set_item("constrained_rows_max", c.max_rows)?;
    d.set_item("constrained_truncated", c.truncated)?;
    d.set_item("schur_seconds", c.schur_seconds)?;
    Ok(d)
}

/// Set the accumulated contact time to zero.
#[pyfunction]
fn reset_contact_timer(mut w: PyRefMut<'_, PyWorld>) {
    w.inner.reset_contact_timer();
}

/// Register the contact functions.
pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(contact_settings, m)?)?;
    m.add_function(wrap_pyfunction!(set_contact_settings, m)?)?;
    m.add_function(wrap_pyfunction!(body_contact, m)?)?;
    m.add_function(wrap_pyfunction!(set_body_contact, m)?)?;
    m.add_function(wrap_pyfunction!(add_collider, m)?)?;
    m.add_function(wrap_pyfunction!(colliders, m)?)?;
    m.add_function(wrap_pyfunction!(collider_pose, m)?)?;
    m.add_function(wrap_pyfunction!(clear_colliders, m)?)?;
    m.add_function(wrap_pyfunction!(contact_stats, m)?)?;
    m.add_function(wrap_pyfunction!(reset_contact_timer, m)?)?;
    Ok(())
}
