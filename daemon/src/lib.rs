//! tandem-daemon: the control side of tandem.
//!
//! `tandemd` drives two or more torque-mode servo drives on one geared output. The control law
//! ([`control`]) is pure; the cycle runner ([`runner`]) owns the bus and the clock; the API and
//! the recorder run on their own threads and meet the control thread only through bounded
//! lock-free queues carrying the plain records of [`telemetry`].

pub mod telemetry;
