//! Binding of [`opsim_core::world::World`]: state as numpy arrays, `step` without the GIL.

use crate::conv::{self, err, guard};
use numpy::{PyArray1, PyArray2, PyArray3, PyReadonlyArray1, PyReadonlyArray2};
use opsim_core::settings::{
    Acceleration, GlobalStep, Integrator, Params, Rayleigh, Scheme, Solver, StaticOptions,
    StepMethod,
};
use opsim_core::shape_match::Mode;
use opsim_core::state::{BodySpec, GroupSpec, Plasticity};
use opsim_core::world::World;
use opsim_core::Vec3;
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;

/// The engine's world. Use the Python wrapper `opsim.World`.
#[pyclass(name = "World", module = "opsim._opsim")]
pub struct PyWorld {
    pub(crate) inner: World,
}

/// An exact copy of a world's whole state (see `World.snapshot`).
#[pyclass(name = "WorldSnapshot", module = "opsim._opsim")]
pub struct PyWorldSnapshot {
    inner: World,
}

impl PyWorld {
    /// Change the parameters through the core's validation (unchanged on error).
    fn params_with(&mut self, f: impl FnOnce(&mut Params)) -> PyResult<()> {
        self.inner.update_params(f).map_err(err)
    }
}

#[pymethods]
impl PyWorld {
    #[new]
    #[pyo3(signature = (dt, iterations, gravity, damping, solver, threads))]
    fn new(
        dt: f64,
        iterations: i64,
        gravity: [f64; 3],
        damping: f64,
        solver: &str,
        threads: usize,
    ) -> PyResult<Self> {
        let params = Params {
            dt,
            iterations: usize::try_from(iterations).unwrap_or(0),
            gravity: Vec3::from(gravity),
            damping,
            solver: Solver::parse(solver).map_err(err)?,
            ..Params::default()
        };
        let mut inner = World::new(params).map_err(err)?;
        inner.set_threads(threads).map_err(err)?;
        Ok(PyWorld { inner })
    }

    /// Add a body; returns (start, count, group_start, group_count).
    #[pyo3(signature = (positions, masses, pinned, radii, alpha, oriented, mode, beta, orientations=None, edges=None, groups=None, plasticity=None, stiffness=None, lattice_sites=None))]
    #[allow(clippy::too_many_arguments)]
    fn add_body(
        &mut self,
        positions: PyReadonlyArray2<f64>,
        masses: PyReadonlyArray1<f64>,
        pinned: Vec<bool>,
        radii: PyReadonlyArray2<f64>,
        alpha: PyReadonlyArray1<f64>,
        oriented: bool,
        mode: &str,
        beta: f64,
        orientations: Option<PyReadonlyArray2<f64>>,
        edges: Option<PyReadonlyArray2<i64>>,
        groups: Option<Vec<Vec<i64>>>,
        plasticity: Option<(f64, f64, f64)>,
        stiffness: Option<PyReadonlyArray1<f64>>,
        lattice_sites: Option<PyReadonlyArray2<i64>>,
    ) -> PyResult<(usize, usize, usize, usize)> {
        let pos = conv::vec3s(&positions, "positions", None)?;
        let n = pos.len();
        // Checked before the body is added, so that setting them cannot fail after it.
        let sites = match lattice_sites {
            None => None,
            Some(a) => {
                let a = a.as_array();
                if a.ndim() != 2 || a.shape() != [n, 3] {
                    return Err(PyValueError::new_err(format!(
                        "lattice_sites: expected shape ({n}, 3), got {:?}",
                        a.shape()
                    )));
                }
                let mut out = Vec::with_capacity(n);
                for r in 0..n {
                    let mut s = [0u32; 3];
                    for d in 0..3 {
                        let v = a[[r, d]];
                        s[d] = u32::try_from(v).map_err(|_| {
                            PyValueError::new_err(format!(
                                "lattice_sites: coordinates must be in 0..2^30, got {v} at row {r}"
                            ))
                        })?;
                    }
                    out.push(s);
                }
                opsim_core::state::check_lattice_sites(n, &out).map_err(err)?;
                Some(out)
            }
        };
        let to_u32 = |v: i64, what: &str| -> PyResult<u32> {
            if v < 0 || v as usize >= n {
                Err(PyValueError::new_err(format!(
                    "{what}: index {v} outside 0..{n}"
                )))
            } else {
                Ok(v as u32)
            }
        };
        let gspec = match (edges, groups) {
            (Some(e), None) => {
                let e = e.as_array();
                if e.ndim() != 2 || e.shape()[1] != 2 {
                    return Err(PyValueError::new_err("edges: expected shape (m, 2)"));
                }
                let mut out = Vec::with_capacity(e.shape()[0]);
                for r in 0..e.shape()[0] {
                    out.push([to_u32(e[[r, 0]], "edges")?, to_u32(e[[r, 1]], "edges")?]);
                }
                GroupSpec::Implicit(out)
            }
            (None, Some(g)) => {
                let mut out = Vec::with_capacity(g.len());
                for grp in g {
                    out.push(
                        grp.into_iter()
                            .map(|i| to_u32(i, "groups"))
                            .collect::<PyResult<Vec<u32>>>()?,
                    );
                }
                GroupSpec::Explicit(out)
            }
            _ => {
                return Err(PyValueError::new_err(
                    "groups: give exactly one of edges (implicit groups) or groups (explicit)",
                ))
            }
        };
        let spec = BodySpec {
            masses: conv::reals(&masses, "masses", n)?,
            pinned: if pinned.len() == n {
                pinned
            } else {
                return Err(PyValueError::new_err(format!(
                    "pinned: expected {n} entries, got {}",
                    pinned.len()
                )));
            },
            radii: conv::vec3s(&radii, "radii", Some(n))?,
            alpha: conv::reals(&alpha, "alpha", n)?,
            orientations: match orientations {
                Some(o) => Some(conv::quats(&o, "orientations", n)?),
                None => None,
            },
            positions: pos,
            oriented,
            groups: gspec,
            mode: Mode::parse(mode).map_err(err)?,
            beta,
            plasticity: plasticity.map(|(y, c, m)| Plasticity {
                yield_: y,
                creep: c,
                max: m,
            }),
            stiffness: stiffness.map(|k| k.as_array().to_vec()),
        };
        let r = guard("add_body", || self.inner.add_body(&spec))?.map_err(err)?;
        if let Some(sites) = sites {
            let body = self.inner.state().bodies.len() - 1;
            self.inner.set_lattice_sites(body, sites).map_err(err)?;
        }
        Ok((r.start, r.count, r.group_start, r.group_count))
    }

    /// Add a half-space plane normal·x ≥ offset.
    fn add_plane(&mut self, normal: [f64; 3], offset: f64, friction: f64) -> PyResult<()> {
        self.inner
            .add_plane(Vec3::from(normal), offset, friction)
            .map_err(err)
    }

    /// Planes as a list of (normal, offset, friction).
    fn planes(&self) -> Vec<([f64; 3], f64, f64)> {
        self.inner
            .planes()
            .iter()
            .map(|p| ([p.normal.x, p.normal.y, p.normal.z], p.offset, p.friction))
            .collect()
    }

    /// Remove every plane.
    fn clear_planes(&mut self) {
        self.inner.clear_planes();
    }

    /// Advance n steps (GIL released).
    fn step(&mut self, py: Python<'_>, n: i64) -> PyResult<()> {
        if n < 0 {
            return Err(PyValueError::new_err(format!("n: must be >= 0, got {n}")));
        }
        let inner = &mut self.inner;
        py.allow_threads(|| guard("step", || inner.step(n as usize)))?
            .map_err(err)
    }

    /// Number of threads for the parallel loops (0: all cores).
    fn set_threads(&mut self, n: usize) -> PyResult<()> {
        self.inner.set_threads(n).map_err(err)
    }

    #[getter]
    fn dt(&self) -> f64 {
        self.inner.params().dt
    }
    #[setter]
    fn set_dt(&mut self, v: f64) -> PyResult<()> {
        self.params_with(|p| p.dt = v)
    }
    #[getter]
    fn iterations(&self) -> usize {
        self.inner.params().iterations
    }
    #[setter]
    fn set_iterations(&mut self, v: i64) -> PyResult<()> {
        let n = usize::try_from(v).unwrap_or(0);
        self.params_with(|p| p.iterations = n)
    }
    #[getter]
    fn gravity(&self) -> [f64; 3] {
        let g = self.inner.params().gravity;
        [g.x, g.y, g.z]
    }
    #[setter]
    fn set_gravity(&mut self, v: [f64; 3]) -> PyResult<()> {
        self.params_with(|p| p.gravity = Vec3::from(v))
    }
    #[getter]
    fn damping(&self) -> f64 {
        self.inner.params().damping
    }
    #[setter]
    fn set_damping(&mut self, v: f64) -> PyResult<()> {
        self.params_with(|p| p.damping = v)
    }
    #[getter]
    fn solver(&self) -> &'static str {
        self.inner.params().solver.name()
    }
    #[setter]
    fn set_solver(&mut self, s: &str) -> PyResult<()> {
        let solver = Solver::parse(s).map_err(err)?;
        self.params_with(|p| p.solver = solver)
    }
    #[getter]
    fn time(&self) -> f64 {
        self.inner.time()
    }
    #[getter]
    fn steps(&self) -> u64 {
        self.inner.steps()
    }
    #[getter]
    fn num_particles(&self) -> usize {
        self.inner.len()
    }
    #[getter]
    fn num_groups(&self) -> usize {
        self.inner.groups().len()
    }
    #[getter]
    fn num_memberships(&self) -> usize {
        self.inner.groups().members.len()
    }
    #[getter]
    fn num_lattice_bodies(&mut self) -> usize {
        self.inner.lattice_body_count()
    }

    #[getter]
    fn positions<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        conv::vec3_array(py, &self.inner.particles().x)
    }
    #[setter]
    fn set_positions(&mut self, a: PyReadonlyArray2<f64>) -> PyResult<()> {
        let v = conv::vec3s(&a, "positions", Some(self.inner.len()))?;
        self.inner.set_positions(v).map_err(err)
    }
    #[getter]
    fn velocities<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        conv::vec3_array(py, &self.inner.particles().v)
    }
    #[setter]
    fn set_velocities(&mut self, a: PyReadonlyArray2<f64>) -> PyResult<()> {
        let v = conv::vec3s(&a, "velocities", Some(self.inner.len()))?;
        self.inner.set_velocities(v).map_err(err)
    }
    #[getter]
    fn orientations<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        conv::quat_array(py, &self.inner.particles().q)
    }
    #[setter]
    fn set_orientations(&mut self, a: PyReadonlyArray2<f64>) -> PyResult<()> {
        let q = conv::quats(&a, "orientations", self.inner.len())?;
        self.inner.set_orientations(q).map_err(err)
    }
    #[getter]
    fn rest_orientations<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        conv::quat_array(py, &self.inner.particles().q_rest)
    }
    #[getter]
    fn angular_velocities<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        conv::vec3_array(py, &self.inner.particles().omega)
    }
    #[setter]
    fn set_angular_velocities(&mut self, a: PyReadonlyArray2<f64>) -> PyResult<()> {
        let v = conv::vec3s(&a, "angular_velocities", Some(self.inner.len()))?;
        self.inner.set_angular_velocities(v).map_err(err)
    }
    #[getter]
    fn rest_positions<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        conv::vec3_array(py, &self.inner.particles().x_rest)
    }
    #[getter]
    fn radii<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        conv::vec3_array(py, &self.inner.particles().radii)
    }
    #[getter]
    fn masses<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        PyArray1::from_slice(py, &self.inner.particles().weight)
    }
    #[getter]
    fn pinned(&self) -> Vec<bool> {
        self.inner.particles().pinned.clone()
    }
    #[setter]
    fn set_pinned(&mut self, v: Vec<bool>) -> PyResult<()> {
        self.inner.set_pinned(v).map_err(err)
    }
    #[getter]
    fn alpha<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        PyArray1::from_slice(py, &self.inner.particles().alpha)
    }
    #[setter]
    fn set_alpha(&mut self, a: PyReadonlyArray1<f64>) -> PyResult<()> {
        let v = conv::reals(&a, "alpha", self.inner.len())?;
        self.inner.set_alpha(v).map_err(err)
    }

    /// Group rows: (offsets (G+1,), members (M,)).
    fn group_structure<'py>(
        &self,
        py: Python<'py>,
    ) -> (Bound<'py, PyArray1<i64>>, Bound<'py, PyArray1<i64>>) {
        let g = self.inner.groups();
        (
            PyArray1::from_vec(py, g.offsets.iter().map(|&v| v as i64).collect()),
            PyArray1::from_vec(py, g.members.iter().map(|&v| v as i64).collect()),
        )
    }

    /// Goal maps from the current state: (rotations (G,3,3), centers (G,3), goals (M,3)).
    #[allow(clippy::type_complexity)]
    fn goal_maps<'py>(
        &mut self,
        py: Python<'py>,
    ) -> PyResult<(
        Bound<'py, PyArray3<f64>>,
        Bound<'py, PyArray2<f64>>,
        Bound<'py, PyArray2<f64>>,
    )> {
        let inner = &mut self.inner;
        let maps = guard("goal_maps", || inner.goal_maps())?;
        let g = self.inner.groups();
        let rots: Vec<_> = maps
            .iter()
            .map(|m| m.rotation.to_rotation_matrix().into_inner())
            .collect();
        let centers: Vec<Vec3> = maps.iter().map(|m| m.center).collect();
        let goals: Vec<Vec3> = (0..g.members.len())
            .map(|m| {
                let k = g.group_of[m] as usize;
                maps[k].goal(&g.q[m], g.mode[k] == Mode::Quadratic)
            })
            .collect();
        Ok((
            conv::mat3_array(py, &rots),
            conv::vec3_array(py, &centers),
            conv::vec3_array(py, &goals),
        ))
    }

    /// An exact copy of the whole engine state (particles, groups, solver caches, settings).
    fn snapshot(&self) -> PyWorldSnapshot {
        PyWorldSnapshot {
            inner: self.inner.clone(),
        }
    }

    /// Put back a state taken by `snapshot` (the snapshot stays usable).
    fn restore(&mut self, snap: &PyWorldSnapshot) {
        self.inner = snap.inner.clone();
    }

    /// Linear momentum Σ m v of the free particles.
    fn linear_momentum(&self) -> [f64; 3] {
        let v = self.inner.linear_momentum();
        [v.x, v.y, v.z]
    }

    /// Angular momentum Σ m x × v of the free particles about the origin.
    fn angular_momentum(&self) -> [f64; 3] {
        let v = self.inner.angular_momentum();
        [v.x, v.y, v.z]
    }

    // --- physical integrator (spring-frame energy, stiffness k) ---------------------------

    /// "position-based" (OP, stiffness α) or "physical" (implicit Euler, stiffness k).
    #[getter]
    fn integrator(&self) -> &'static str {
        self.inner.params().integrator.name()
    }
    #[setter]
    fn set_integrator(&mut self, s: &str) -> PyResult<()> {
        let i = Integrator::parse(s).map_err(err)?;
        self.params_with(|p| p.integrator = i)
    }
    /// Global step of the physical integrator: "jacobi", "gauss-seidel" or "direct".
    #[getter]
    fn physical_solver(&self) -> &'static str {
        self.inner.params().physical.global.name()
    }
    #[setter]
    fn set_physical_solver(&mut self, s: &str) -> PyResult<()> {
        let g = GlobalStep::parse(s).map_err(err)?;
        self.params_with(|p| p.physical.global = g)
    }
    /// Time scheme of the physical integrator: "implicit-euler" or "midpoint".
    #[getter]
    fn scheme(&self) -> &'static str {
        self.inner.params().physical.scheme.name()
    }
    #[setter]
    fn set_scheme(&mut self, s: &str) -> PyResult<()> {
        let sc = Scheme::parse(s).map_err(err)?;
        self.params_with(|p| p.physical.scheme = sc)
    }
    /// Minimiser of the physical integrator's step: "local-global" or "newton".
    #[getter]
    fn step_method(&self) -> &'static str {
        self.inner.params().physical.method.name()
    }
    #[setter]
    fn set_step_method(&mut self, s: &str) -> PyResult<()> {
        let m = StepMethod::parse(s).map_err(err)?;
        self.params_with(|p| p.physical.method = m)
    }
    /// Whether the last physical step took the quasi-Newton iteration (it falls back to the
    /// local–global one where a contact is possible or particles are oriented).
    #[getter]
    fn last_step_newton(&self) -> bool {
        self.inner.last_step_newton()
    }
    /// Iterations the last quasi-Newton step took (0 when it did not run).
    #[getter]
    fn last_step_iterations(&self) -> usize {
        self.inner.last_step_iterations()
    }
    /// Whether the last midpoint step reached its convergence tolerance.
    #[getter]
    fn last_step_converged(&self) -> bool {
        self.inner.last_step_converged()
    }
    /// Midpoint steps so far that ended unconverged.
    #[getter]
    fn unconverged_steps(&self) -> u64 {
        self.inner.unconverged_steps()
    }
    /// Acceleration of the physical integrator: (name, chebyshev_rho, anderson_depth).
    #[getter]
    fn acceleration(&self) -> (&'static str, f64, usize) {
        match self.inner.params().physical.acceleration {
            Acceleration::None => ("none", 0.0, 0),
            Acceleration::Chebyshev { rho } => ("chebyshev", rho, 0),
            Acceleration::Anderson { depth } => ("anderson", 0.0, depth),
        }
    }
    /// Set the acceleration: name ("none", "chebyshev", "anderson"), rho, depth.
    fn set_acceleration(&mut self, name: &str, rho: f64, depth: usize) -> PyResult<()> {
        let a = Acceleration::parse(name, rho, depth).map_err(err)?;
        self.params_with(|p| p.physical.acceleration = a)
    }
    /// Rayleigh damping (a₀ in 1/s, a₁ in s) of the physical integrator.
    #[getter]
    fn rayleigh(&self) -> (f64, f64) {
        let r = self.inner.params().rayleigh;
        (r.mass, r.stiffness)
    }
    /// Set the Rayleigh damping C = a₀ M + a₁ K (validated; unchanged on error).
    fn set_rayleigh(&mut self, a0: f64, a1: f64) -> PyResult<()> {
        self.params_with(|p| {
            p.rayleigh = Rayleigh {
                mass: a0,
                stiffness: a1,
            }
        })
    }
    /// Spring stiffness per group (1/s², per unit mass).
    fn stiffness<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        PyArray1::from_slice(py, self.inner.stiffness())
    }
    /// Set the stiffness of groups start..start+count (one value, or one per group).
    fn set_stiffness(
        &mut self,
        start: usize,
        count: usize,
        k: PyReadonlyArray1<f64>,
    ) -> PyResult<()> {
        let v = k.as_array().to_vec();
        self.inner.set_stiffness(start, count, &v).map_err(err)
    }
    /// Spring-frame energy E (J) of the current state.
    fn energy(&mut self, py: Python<'_>) -> PyResult<f64> {
        let inner = &mut self.inner;
        py.allow_threads(|| guard("energy", || inner.energy()))
    }
    /// (E, ∂E/∂x (N, 3)).
    fn energy_gradient<'py>(
        &mut self,
        py: Python<'py>,
    ) -> PyResult<(f64, Bound<'py, PyArray2<f64>>)> {
        let inner = &mut self.inner;
        let (e, g) = py.allow_threads(|| guard("energy_gradient", || inner.energy_gradient()))?;
        Ok((e, conv::vec3_array(py, &g)))
    }
    /// Static equilibrium under gravity (pinned particles fixed). Returns a dict with
    /// iterations, residual, converged, energy and, when `probe` is given, the mean position of
    /// the probe particles before and after each iteration.
    #[pyo3(signature = (max_iterations, tol, solver, acceleration, chebyshev_rho, anderson_depth, probe=None, method="newton"))]
    #[allow(clippy::too_many_arguments)]
    fn solve_static<'py>(
        &mut self,
        py: Python<'py>,
        max_iterations: usize,
        tol: f64,
        solver: &str,
        acceleration: &str,
        chebyshev_rho: f64,
        anderson_depth: usize,
        probe: Option<Vec<usize>>,
        method: &str,
    ) -> PyResult<Bound<'py, pyo3::types::PyDict>> {
        let method = opsim_core::physical::StaticMethod::parse(method).map_err(err)?;
        let opts = StaticOptions {
            max_iterations,
            tol,
            global: GlobalStep::parse(solver).map_err(err)?,
            acceleration: Acceleration::parse(acceleration, chebyshev_rho, anderson_depth)
                .map_err(err)?,
        };
        let probe = probe.unwrap_or_default();
        let inner = &mut self.inner;
        let (rep, hist) = py
            .allow_threads(|| {
                guard("solve_static", || {
                    inner.solve_static_method(&opts, &probe, method)
                })
            })?
            .map_err(err)?;
        let d = pyo3::types::PyDict::new(py);
        d.set_item("iterations", rep.iterations)?;
        d.set_item("residual", rep.residual)?;
        d.set_item("converged", rep.converged)?;
        d.set_item("energy", rep.energy)?;
        if !probe.is_empty() {
            d.set_item("probe_history", conv::vec3_array(py, &hist))?;
        }
        Ok(d)
    }
    /// One physical step; returns Φ before and after each iteration.
    fn physical_step_trace(&mut self, py: Python<'_>) -> PyResult<Vec<f64>> {
        let inner = &mut self.inner;
        py.allow_threads(|| guard("physical_step_trace", || inner.physical_step_trace()))?
            .map_err(err)
    }

    // --- affine terms of the physical solver (opsim_core::volume; calibration) -------------

    /// Set the affine terms: per term a group index, a kind ("rotation" or "volume"), a 3×3
    /// metric, and one fit weight b_j per member of the group (rows of `b`, terms in order).
    fn set_affine_terms(
        &mut self,
        groups: Vec<usize>,
        kinds: Vec<String>,
        metrics: numpy::PyReadonlyArray3<f64>,
        b: PyReadonlyArray2<f64>,
    ) -> PyResult<()> {
        crate::volume::set_affine_terms(&mut self.inner, groups, kinds, metrics, b)
    }
    /// Number of affine terms set.
    #[getter]
    fn affine_term_count(&self) -> usize {
        self.inner.affine_term_count()
    }
    /// Energy (J) of every affine term for the current state.
    fn affine_energies<'py>(&mut self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        PyArray1::from_vec(py, self.inner.affine_energies())
    }
}

/// Register the World class.
pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PyWorld>()?;
    m.add_class::<PyWorldSnapshot>()?;
    Ok(())
}
