//! # opsim-core
//!
//! Shape Matching [SM05] and Oriented Particles [OP11] in pure Rust: rotation extraction
//! ([`polar`]), the one-group kernels ([`shape_match`]), connectivity ([`neighbors`]), plane
//! collisions ([`collision`]) and the time-stepping [`world::World`].
//!
//! Kernels are plain functions on slices; [`world::World`] is the thin stateful wrapper that
//! calls them in parallel (rayon) with results independent of the thread count.
//!
//! * [SM05] Müller, Heidelberger, Teschner, Gross. Meshless deformations based on shape
//!   matching. SIGGRAPH 2005.
//! * [OP11] Müller, Chentanez. Solid simulation with oriented particles. ACM TOG 30(4), 2011.
#![warn(missing_docs)]

pub mod collision;
pub mod error;
pub mod math;
pub mod model;
pub mod neighbors;
pub mod physical;
pub mod polar;
pub mod shape_match;
pub mod skinning;
pub mod volume;
pub mod world;

pub use error::{Error, Result};
pub use math::{Mat3, Quat, Real, Vec3};
