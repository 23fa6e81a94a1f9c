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

// transitional (issue 16 merge): the old paths of the modules now under `cycle`.
pub use crate::cycle::clock;
// transitional (issue 16 merge)
pub use crate::cycle::cob;
// transitional (issue 16 merge)
pub use crate::cycle::runner;
// transitional (issue 16 merge): `[api]` and `[realtime]` moved into `config`.
pub use crate::config::service as service_config;
// transitional (issue 16 merge): the recorder and the reader are one folder module now.
pub use crate::recording as recorder;
// transitional (issue 16 merge): playback is a part of replay now.
pub use crate::replay::playback;
