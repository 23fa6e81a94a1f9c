//! tandem-daemon: the control side of tandem.
//!
//! `tandemd` drives two or more torque-mode servo drives on one geared output. The control law
//! ([`control`]) is pure; the cycle runner ([`runner`]) owns the bus and the clock; the API
//! ([`api`]) and the recorder ([`recording`]) run on their own threads and meet the control
//! thread only through bounded lock-free queues carrying the plain records of [`telemetry`].

pub mod api;
pub mod calibration;
pub mod clock;
pub mod cob;
pub mod config;
pub mod control;
#[cfg(feature = "sim")]
pub mod embedded;
pub mod recording;
pub mod replay;
pub mod runner;
pub mod service_config;
pub mod telemetry;

// transitional (issue 16 merge): the recorder and the reader are one folder module now.
pub use crate::recording as recorder;
// transitional (issue 16 merge): playback is a part of replay now.
pub use crate::replay::playback;
