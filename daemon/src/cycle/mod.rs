//! The cycle: the control thread's loop and the small parts it owns.
//!
//! - [`runner`]: the [`Runner`] itself (the cycle, waiting for the deadline, frame I/O), with
//!   its start and end, commands, fault reactions and status in `runner/`;
//! - [`clock`]: the clocks it runs on and its [`clock::Schedule`] of deadlines;
//! - [`bringup`]: the SDO and NMT bring-up of the devices, a sans-IO state machine;
//! - [`supervision`]: fault detection and the fault policies;
//! - [`transitions`]: enable, ramps and the torque slew limit;
//! - [`seat`]: referencing each actuator across its backlash at enable;
//! - [`experiment`]: torques an identification experiment chooses instead of the law's;
//! - [`group`]: several axes on one bus in one thread (one SYNC, one heartbeat, one clock),
//!   and the robot's fault policy across them;
//! - [`health`]: counters, health figures, status publishing;
//! - [`cob`]: the COB-IDs the cycle sends and the receive filters for what it hears. It sits
//!   here because it must change with the frames the runner sends and handles.
//!
//! The embedded emulator (`crate::embedded`) stays outside: it is one adapter plugged into the
//! runner (a bus and a [`runner::CoSim`]), built only with the `sim` feature, and the cycle must
//! not depend on it. Nothing here depends on the API, the recorder's internals (only its
//! [`crate::recording::RecordSink`]), replay or calibration jobs.

pub mod bringup;
pub mod clock;
pub mod cob;
pub mod experiment;
pub mod group;
pub mod health;
pub mod runner;
pub mod seat;
pub mod supervision;
pub mod transitions;

pub use runner::{CoSim, NoSim, RunError, Runner};
