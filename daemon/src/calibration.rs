//! Calibration tables: eps_i(y*) and a delta feed-forward delta(y*), learned by repeated
//! positioning (paper section 6) and interpolated. The runner asks the table for the offsets of
//! each accepted target; the eq. 15 integral then works on top of the feed-forward.
//!
//! - [`job`]: the calibration job, on any [`crate::cycle::runner::Runner`] (emulator or hardware);
//! - [`service`]: the same job run by the daemon, behind the socket API;
//! - the table itself, with [`spline`] and [`mlp`] (the two fits of the paper), is
//!   [`crate::calibration_table`], re-exported here: the control thread evaluates it, so it
//!   depends on nothing that drives a runner;
//! - [`mod@file`]: the calibration file (TOML), its validation and loading;
//! - [`identify`]: the plant model from experiments on the bus (issue 14);
//! - `bench` (with the `sim` feature): evaluations on the embedded emulator.
//!
//! A table stores one eps magnitude per target; drive `i` gets `eps(y*) * pattern[i]`, where the
//! pattern is the configured `eps_deg` of each drive divided by the largest of them, so a table
//! works unchanged for 2 or 3 drives.
//!
//! A table may also hold delta per approach direction (a spline of delta for moves that arrive
//! from below and one for moves from above): the actuator encoders' dead zone shifts where the
//! preload settles by the direction of the last move, so one delta per target only removes the
//! mean of the two. [`Table::offsets`] takes the position the move starts from for that.

#[cfg(feature = "sim")]
pub mod bench;
pub mod file;
pub mod identify;
pub mod job;
pub mod plot;
pub mod service;
#[cfg(feature = "sim")]
pub mod suite;

pub use file::{CalibrationFile, load_configured, load_for_axis};

// The table and its fits live below the runner (it evaluates them every accepted move); the
// job, the file and the service here drive a runner. Their old paths stay.
pub use crate::calibration_table::{
    Directional, Model, Offsets, Rng, Table, mlp, normalise, spline, strictly_increasing,
};
