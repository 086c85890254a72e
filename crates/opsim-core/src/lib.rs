//! # opsim-core
//!
//! Shape Matching [SM05] and Oriented Particles [OP11] in pure Rust, with the spring-frame
//! model that gives OP a physical meaning and a physical integrator built on it.
//!
//! Modules, in dependency order (each uses only those before it):
//!
//! * [`math`], [`error`], [`settings`]: vocabulary, errors, validated parameters;
//! * [`polar`]: rotation extraction (the one restart rule); [`shape_match`]: one-group kernels;
//!   [`neighbors`]: connectivity; [`collision`]: plane contact; [`skinning`];
//! * [`model`]: the spring-frame model of one group; [`verify`]: its randomized verification;
//! * [`state`]: particles, groups, bodies (validated, transactional `add_body`);
//! * [`step`]: prediction, collisions, velocity update, plasticity shared by the integrators;
//! * [`contact`]: particle–particle contact (broad phase, projection, friction) and colliders;
//! * [`op`]: the position-based integrator (Jacobi, Gauss–Seidel, lattice box sums);
//!   [`physical`]: implicit Euler on the spring-frame energy (local, global, acceleration,
//!   affine terms);
//! * [`world`]: the state plus the chosen integrator and the thread pool.
//!
//! Kernels are plain functions on slices; loops run in parallel (rayon) with results
//! independent of the thread count.
//!
//! * [SM05] Müller, Heidelberger, Teschner, Gross. Meshless deformations based on shape
//!   matching. SIGGRAPH 2005.
//! * [OP11] Müller, Chentanez. Solid simulation with oriented particles. ACM TOG 30(4), 2011.
#![warn(missing_docs)]

pub mod collision;
pub mod contact;
pub mod error;
pub mod math;
pub mod model;
pub mod neighbors;
pub mod op;
pub mod physical;
pub mod polar;
pub mod polar_simd;
pub mod settings;
pub mod shape_match;
pub mod skinning;
pub mod state;
pub mod step;
pub mod verify;
pub mod world;

pub use error::{Error, Result};
pub use math::{Mat3, Quat, Real, Vec3};
