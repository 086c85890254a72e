//! Bindings of [`opsim_core::model`]: the spring-frame model of one group, the ellipsoid
//! quadrature, and the verification loop (GIL released).

use crate::conv::{self, err, guard};
use numpy::{PyArray1, PyArray2, PyReadonlyArray1, PyReadonlyArray2};
use opsim_core::model::{self, Ellipsoid, EquilibriumOptions, Rule, SpringGroup};
use opsim_core::verify::{self, Category, UNIQUE_TOL};
use opsim_core::{Mat3, Quat, Real, Vec3};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::PyDict;

fn rule(r: (usize, usize, usize)) -> PyResult<Rule> {
    let rule = Rule {
        radial: r.0,
        polar: r.1,
        azimuthal: r.2,
    };
    rule.validate().map_err(err)?;
    Ok(rule)
}

fn quat1(v: [f64; 4], name: &str) -> PyResult<Quat> {
    let n = v.iter().map(|x| x * x).sum::<f64>().sqrt();
    if !v.iter().all(|x| x.is_finite()) || n < 1e-12 {
        return Err(PyValueError::new_err(format!(
            "{name}: not a finite non-zero quaternion (x, y, z, w): {v:?}"
        )));
    }
    Ok(opsim_core::math::quat_from_xyzw(v))
}

#[allow(clippy::too_many_arguments)]
fn build(
    rest: &PyReadonlyArray2<f64>,
    current: &PyReadonlyArray2<f64>,
    masses: &PyReadonlyArray1<f64>,
    k: f64,
    rest_orientations: Option<PyReadonlyArray2<f64>>,
    orientations: Option<PyReadonlyArray2<f64>>,
    radii: Option<PyReadonlyArray2<f64>>,
    quadrature: (usize, usize, usize),
) -> PyResult<SpringGroup> {
    let rest = conv::vec3s(rest, "rest", None)?;
    let n = rest.len();
    let current = conv::vec3s(current, "current", Some(n))?;
    let masses = conv::reals(masses, "masses", n)?;
    let ell =
        match (rest_orientations, orientations, radii) {
            (None, None, None) => None,
            (Some(qr), Some(q), Some(r)) => {
                let qr = conv::quats(&qr, "rest_orientations", n)?;
                let q = conv::quats(&q, "orientations", n)?;
                let r = conv::vec3s(&r, "radii", Some(n))?;
                Some(
                    (0..n)
                        .map(|i| Ellipsoid {
                            rest_orientation: qr[i],
                            orientation: q[i],
                            radii: r[i],
                        })
                        .collect::<Vec<_>>(),
                )
            }
            _ => return Err(PyValueError::new_err(
                "orientations: give rest_orientations, orientations and radii together (or none)",
            )),
        };
    SpringGroup::new(
        &rest,
        &current,
        &masses,
        ell.as_deref(),
        k,
        rule(quadrature)?,
    )
    .map_err(err)
}

/// Energy, net force and torque (about t) of the springs on the frame (R, t), and the
/// attachment points R q_i + t.
#[pyfunction]
#[pyo3(signature = (rest, current, masses, k, rotation, translation, rest_orientations=None, orientations=None, radii=None, quadrature=(3, 3, 4)))]
#[allow(clippy::too_many_arguments)]
fn spring_frame_eval<'py>(
    py: Python<'py>,
    rest: PyReadonlyArray2<'py, f64>,
    current: PyReadonlyArray2<'py, f64>,
    masses: PyReadonlyArray1<'py, f64>,
    k: f64,
    rotation: PyReadonlyArray2<'py, f64>,
    translation: [f64; 3],
    rest_orientations: Option<PyReadonlyArray2<'py, f64>>,
    orientations: Option<PyReadonlyArray2<'py, f64>>,
    radii: Option<PyReadonlyArray2<'py, f64>>,
    quadrature: (usize, usize, usize),
) -> PyResult<Bound<'py, PyDict>> {
    let g = build(
        &rest,
        &current,
        &masses,
        k,
        rest_orientations,
        orientations,
        radii,
        quadrature,
    )?;
    let rv = rotation.as_array();
    if rv.shape() != [3, 3] {
        return Err(PyValueError::new_err("rotation: expected shape (3, 3)"));
    }
    let r = conv::mat3(&rv);
    let t = Vec3::from(translation);
    if !r.iter().all(|v| v.is_finite()) || !t.iter().all(|v| v.is_finite()) {
        return Err(PyValueError::new_err(
            "rotation, translation: must be finite",
        ));
    }
    let d = PyDict::new(py);
    d.set_item("energy", g.energy(&r, &t))?;
    d.set_item("force", conv::vec3_one(py, &g.force(&r, &t)))?;
    d.set_item("torque", conv::vec3_one(py, &g.torque(&r, &t)))?;
    d.set_item("attachments", conv::vec3_array(py, &g.attachments(&r, &t)))?;
    d.set_item("springs", g.springs.len())?;
    d.set_item("length_scale", g.length_scale())?;
    d.set_item("mass", g.mass())?;
    Ok(d)
}

/// The frame's equilibrium by Newton's method on SO(3) × R³ from several starts, and OP's
/// frame for the same group.
#[pyfunction]
#[pyo3(signature = (rest, current, masses, k, rest_orientations=None, orientations=None, radii=None, quadrature=(3, 3, 4), random_starts=2, seed=0x5eed))]
#[allow(clippy::too_many_arguments)]
fn spring_frame_equilibrium<'py>(
    py: Python<'py>,
    rest: PyReadonlyArray2<'py, f64>,
    current: PyReadonlyArray2<'py, f64>,
    masses: PyReadonlyArray1<'py, f64>,
    k: f64,
    rest_orientations: Option<PyReadonlyArray2<'py, f64>>,
    orientations: Option<PyReadonlyArray2<'py, f64>>,
    radii: Option<PyReadonlyArray2<'py, f64>>,
    quadrature: (usize, usize, usize),
    random_starts: usize,
    seed: u64,
) -> PyResult<Bound<'py, PyDict>> {
    let g = build(
        &rest,
        &current,
        &masses,
        k,
        rest_orientations,
        orientations,
        radii,
        quadrature,
    )?;
    let opts = EquilibriumOptions {
        random_starts,
        seed,
        ..Default::default()
    };
    let eq = guard("equilibrium", || g.equilibrium(&opts))?;
    let (c, r_op, goals) = g.op_frame().map_err(err)?;
    let d = PyDict::new(py);
    d.set_item("rotation", conv::mat3_one(py, &eq.rotation))?;
    d.set_item("translation", conv::vec3_one(py, &eq.translation))?;
    d.set_item("energy", eq.energy)?;
    d.set_item("gradient", eq.gradient)?;
    d.set_item("iterations", eq.iterations)?;
    d.set_item("starts", eq.starts)?;
    d.set_item("curvature", eq.curvature.to_vec())?;
    d.set_item("unique", eq.unique(UNIQUE_TOL))?;
    d.set_item(
        "attachments",
        conv::vec3_array(py, &g.attachments(&eq.rotation, &eq.translation)),
    )?;
    d.set_item("op_center", conv::vec3_one(py, &c))?;
    d.set_item("op_rotation", conv::mat3_one(py, &r_op))?;
    d.set_item("op_goals", conv::vec3_array(py, &goals))?;
    d.set_item("length_scale", g.length_scale())?;
    d.set_item("rest_length", g.length_scales().0)?;
    d.set_item("mass", g.mass())?;
    Ok(d)
}

fn ellipsoid_args(mass: f64, radii: [f64; 3]) -> PyResult<Vec3> {
    if !(mass > 0.0 && mass.is_finite()) {
        return Err(PyValueError::new_err(format!(
            "mass: must be finite and > 0, got {mass}"
        )));
    }
    if !radii.iter().all(|v| v.is_finite() && *v > 0.0) {
        return Err(PyValueError::new_err(format!(
            "radii: must be finite and > 0, got {radii:?}"
        )));
    }
    Ok(Vec3::from(radii))
}

/// ∫ρ (R y)(R̄ y)ᵀ dV over a solid ellipsoid by the quadrature rule.
#[pyfunction]
#[pyo3(signature = (mass, radii, orientation, rest_orientation, quadrature=(3, 3, 4)))]
fn ellipsoid_second_moment<'py>(
    py: Python<'py>,
    mass: f64,
    radii: [f64; 3],
    orientation: [f64; 4],
    rest_orientation: [f64; 4],
    quadrature: (usize, usize, usize),
) -> PyResult<Bound<'py, PyArray2<f64>>> {
    let r = ellipsoid_args(mass, radii)?;
    let q = quat1(orientation, "orientation")?;
    let qr = quat1(rest_orientation, "rest_orientation")?;
    let m: Mat3 = model::ellipsoid_second_moment(mass, &r, &q, &qr, &rule(quadrature)?);
    Ok(conv::mat3_one(py, &m))
}

/// Two (3, 3) arrays.
type MatPair<'py> = (Bound<'py, PyArray2<f64>>, Bound<'py, PyArray2<f64>>);

/// The closed forms: derived (1/5) m R D R̄ᵀ and printed (1/5) m D R.
#[pyfunction]
fn ellipsoid_closed_forms<'py>(
    py: Python<'py>,
    mass: f64,
    radii: [f64; 3],
    orientation: [f64; 4],
    rest_orientation: [f64; 4],
) -> PyResult<MatPair<'py>> {
    let r = ellipsoid_args(mass, radii)?;
    let q = quat1(orientation, "orientation")?;
    let qr = quat1(rest_orientation, "rest_orientation")?;
    Ok((
        conv::mat3_one(py, &model::closed_form_moment(mass, &r, &q, &qr)),
        conv::mat3_one(py, &model::printed_moment(mass, &r, &q)),
    ))
}

/// Points (unit ball) and volume fractions of the quadrature rule, its exact degree and its
/// rounding bound.
#[pyfunction]
#[pyo3(signature = (quadrature=(3, 3, 4)))]
#[allow(clippy::type_complexity)]
fn quadrature_rule<'py>(
    py: Python<'py>,
    quadrature: (usize, usize, usize),
) -> PyResult<(
    Bound<'py, PyArray2<f64>>,
    Bound<'py, PyArray1<f64>>,
    i64,
    f64,
)> {
    let r = rule(quadrature)?;
    let pts = r.unit_ball();
    let y: Vec<Vec3> = pts.iter().map(|p| p.0).collect();
    let w: Vec<Real> = pts.iter().map(|p| p.1).collect();
    Ok((
        conv::vec3_array(py, &y),
        PyArray1::from_vec(py, w),
        r.exact_degree(),
        r.rounding_bound(),
    ))
}

/// Names of the verification categories.
#[pyfunction]
fn verify_categories() -> Vec<&'static str> {
    Category::ALL.iter().map(|c| c.name()).collect()
}

/// Run the verification on `groups` random groups of each category (parallel, GIL released).
/// Returns (list of per-category dicts, quadrature dict).
#[pyfunction]
#[pyo3(signature = (groups, seed=0, categories=None, quadrature_samples=10000))]
fn verify_model<'py>(
    py: Python<'py>,
    groups: usize,
    seed: u64,
    categories: Option<Vec<String>>,
    quadrature_samples: usize,
) -> PyResult<(Vec<Bound<'py, PyDict>>, Bound<'py, PyDict>)> {
    if groups == 0 {
        return Err(PyValueError::new_err("groups: must be >= 1"));
    }
    let cats: Vec<Category> = match categories {
        None => Category::ALL.to_vec(),
        Some(v) => v
            .iter()
            .map(|s| Category::parse(s))
            .collect::<opsim_core::Result<Vec<_>>>()
            .map_err(err)?,
    };
    let (reports, quad) = py.allow_threads(|| {
        guard("verify", || {
            let reps: Vec<_> = cats
                .iter()
                .map(|&c| verify::verify_category(c, groups, seed))
                .collect();
            let q = verify::verify_quadrature(quadrature_samples.max(1), seed, &Rule::default());
            (reps, q)
        })
    })?;
    let mut out = Vec::new();
    for r in reports {
        let d = PyDict::new(py);
        d.set_item("category", r.name)?;
        d.set_item("groups", r.groups)?;
        d.set_item("unique", r.unique)?;
        d.set_item("nonunique", r.groups - r.unique)?;
        d.set_item("max_force", r.max_force)?;
        d.set_item("max_torque", r.max_torque)?;
        d.set_item("max_translation", r.max_translation)?;
        d.set_item("max_rotation", r.max_rotation)?;
        d.set_item("max_goals", r.max_goals)?;
        d.set_item("max_energy_gap", r.max_energy_gap)?;
        d.set_item("nonunique_max_rotation", r.nonunique_max_rotation)?;
        d.set_item("nonunique_max_goals", r.nonunique_max_goals)?;
        d.set_item(
            "min_curvature",
            if r.min_curvature.is_finite() {
                Some(r.min_curvature)
            } else {
                None
            },
        )?;
        out.push(d);
    }
    let q = PyDict::new(py);
    q.set_item("samples", quad.samples)?;
    q.set_item("points", quad.points)?;
    q.set_item("exact_degree", quad.exact_degree)?;
    q.set_item("bound", quad.bound)?;
    q.set_item("max_error_derived", quad.max_error_derived)?;
    q.set_item("min_error_printed", quad.min_error_printed)?;
    q.set_item("median_error_printed", quad.median_error_printed)?;
    Ok((out, q))
}

/// Register the model functions.
pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(spring_frame_eval, m)?)?;
    m.add_function(wrap_pyfunction!(spring_frame_equilibrium, m)?)?;
    m.add_function(wrap_pyfunction!(ellipsoid_second_moment, m)?)?;
    m.add_function(wrap_pyfunction!(ellipsoid_closed_forms, m)?)?;
    m.add_function(wrap_pyfunction!(quadrature_rule, m)?)?;
    m.add_function(wrap_pyfunction!(verify_categories, m)?)?;
    m.add_function(wrap_pyfunction!(verify_model, m)?)?;
    m.add("UNIQUE_TOL", UNIQUE_TOL)?;
    Ok(())
}
