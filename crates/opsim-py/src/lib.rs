use pyo3::prelude::*;
#[pymodule]
fn _opsim(_m: &Bound<'_, PyModule>) -> PyResult<()> { Ok(()) }
