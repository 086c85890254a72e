//! Python bindings of opsim-core (module `opsim._opsim`): array conversion, errors, and GIL
//! release around heavy calls. No physics here.

mod contact;
mod conv;
mod kernels;
mod kinematic;
mod model;
mod skinning;
mod volume;
mod world;

use pyo3::prelude::*;

#[pymodule]
fn _opsim(m: &Bound<'_, PyModule>) -> PyResult<()> {
    kernels::register(m)?;
    model::register(m)?;
    world::register(m)?;
    skinning::register(m)?;
    contact::register(m)?;
    kinematic::register(m)?;
    Ok(())
}
