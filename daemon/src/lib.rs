//! tandem-daemon: the control side of tandem.
//!
//! `tandemd` drives two or more torque-mode servo drives on one geared output. The control law
//! ([`control`]) is pure; the cycle runner ([`cycle`]) owns the bus and the clock; the API
//! ([`api`]) and the recorder ([`recording`]) run on their own threads and meet the control
//! thread only through bounded lock-free queues carrying the plain records of [`telemetry`].

pub mod api;
pub mod calibration;
pub mod calibration_table;
pub mod config;
pub mod control;
pub mod cycle;
#[cfg(feature = "sim")]
pub mod embedded;
pub mod recording;
pub mod replay;
pub mod telemetry;
pub mod tuning;
