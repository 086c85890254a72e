//! Phase timers of the physical solver (all worlds of the process), for profiling: wall time
//! per phase summed since the last [`take`]. The cost is two clock reads and a lock per phase
//! and round, far below any phase.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;
use std::time::Instant;

/// Phase names, in the order of [`take`]'s array. The first [`TOP`] partition a step; the
/// others are parts of one of them (named after it).
pub const PHASES: [&str; 10] = [
    "local (frames)",
    "orientations",
    "global: rhs",
    "global: solve",
    "anderson",
    "objective",
    "contact",
    "local: affine",
    "solve: A x",
    "solve: precond",
];
/// Number of top-level phases.
pub const TOP: usize = 7;
pub(crate) const LOCAL: usize = 0;
pub(crate) const ORIENT: usize = 1;
pub(crate) const RHS: usize = 2;
pub(crate) const SOLVE: usize = 3;
pub(crate) const ACCEL: usize = 4;
pub(crate) const OBJECTIVE: usize = 5;
pub(crate) const CONTACT: usize = 6;
pub(crate) const AFFINE: usize = 7;
pub(crate) const PRODUCT: usize = 8;
pub(crate) const PRECOND: usize = 9;

static TIMES: Mutex<[f64; 10]> = Mutex::new([0.0; 10]);
static SOLVES: AtomicUsize = AtomicUsize::new(0);
static ITERS: AtomicUsize = AtomicUsize::new(0);

/// Count one iterative global solve of `it` iterations.
pub(crate) fn count_iterations(it: usize) {
    SOLVES.fetch_add(1, Ordering::Relaxed);
    ITERS.fetch_add(it, Ordering::Relaxed);
}

/// (iterative global solves, their iterations) since the last call; resets them.
pub fn take_iterations() -> (usize, usize) {
    (
        SOLVES.swap(0, Ordering::Relaxed),
        ITERS.swap(0, Ordering::Relaxed),
    )
}

#[inline]
pub(crate) fn now() -> Instant {
    Instant::now()
}

#[inline]
pub(crate) fn add(phase: usize, t0: Instant) {
    let dt = t0.elapsed().as_secs_f64();
    if let Ok(mut t) = TIMES.lock() {
        t[phase] += dt;
    }
}

/// Seconds spent in each phase of [`PHASES`] since the last call; resets them.
pub fn take() -> [f64; 10] {
    TIMES
        .lock()
        .map(|mut t| std::mem::replace(&mut *t, [0.0; 10]))
        .unwrap_or([0.0; 10])
}
