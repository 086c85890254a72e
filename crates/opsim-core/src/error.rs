//! Errors of the engine: every invalid input is reported with the argument it concerns, before
//! any state changes.

use crate::math::{Quat, Real, Vec3};
use std::fmt;

/// An input the engine refuses, with a message naming the argument and the problem.
#[derive(Clone, Debug, PartialEq)]
pub struct Error(pub String);

impl Error {
    /// New error from a message of the form "argument: problem".
    pub fn new(msg: impl Into<String>) -> Error {
        Error(msg.into())
    }
}

impl fmt::Display for Error {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for Error {}

/// Result with the engine's error.
pub type Result<T> = std::result::Result<T, Error>;

/// Every coordinate finite.
pub fn check_points(name: &str, pts: &[Vec3]) -> Result<()> {
    if let Some(i) = pts.iter().position(|p| !p.iter().all(|v| v.is_finite())) {
        return Err(Error::new(format!(
            "{name}: row {i} is not finite ({:?})",
            pts[i].as_slice()
        )));
    }
    Ok(())
}

/// Masses finite, non-negative and not all zero.
pub fn check_masses(m: &[Real]) -> Result<()> {
    if let Some(i) = m.iter().position(|v| !v.is_finite() || *v < 0.0) {
        return Err(Error::new(format!(
            "masses: entry {i} is {} (masses must be finite and >= 0)",
            m[i]
        )));
    }
    if !m.iter().any(|v| *v > 0.0) {
        return Err(Error::new("masses: all masses are zero"));
    }
    Ok(())
}

/// A value in [0, 1].
pub fn check_unit_interval(name: &str, v: Real) -> Result<()> {
    if !(0.0..=1.0).contains(&v) {
        return Err(Error::new(format!("{name}: must lie in [0, 1], got {v}")));
    }
    Ok(())
}

/// A finite, strictly positive value.
pub fn check_positive(name: &str, v: Real) -> Result<()> {
    if !(v > 0.0 && v.is_finite()) {
        return Err(Error::new(format!(
            "{name}: must be finite and > 0, got {v}"
        )));
    }
    Ok(())
}

/// A group's rest and current positions and masses: non-empty, matching lengths, finite
/// points, valid masses.
pub fn check_group(rest: &[Vec3], current: &[Vec3], masses: &[Real]) -> Result<()> {
    let n = rest.len();
    if n == 0 {
        return Err(Error::new("rest: empty group (need at least one particle)"));
    }
    if current.len() != n || masses.len() != n {
        return Err(Error::new(format!(
            "shapes: rest has {n} points but current has {} and masses {}",
            current.len(),
            masses.len()
        )));
    }
    check_points("rest", rest)?;
    check_points("current", current)?;
    check_masses(masses)
}

/// Every quaternion finite and of unit norm (to 1e-6).
pub fn check_unit_quats(name: &str, q: &[Quat]) -> Result<()> {
    if let Some(i) = q
        .iter()
        .position(|q| !q.coords.iter().all(|v| v.is_finite()) || (q.norm() - 1.0).abs() > 1e-6)
    {
        return Err(Error::new(format!(
            "{name}: row {i} is not a finite unit quaternion"
        )));
    }
    Ok(())
}
