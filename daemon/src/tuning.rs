//! Identification's result and the tuning that works from it (issue 14).
//!
//! [`model`] holds what the calibration job's experiments found out about the axis (inertia,
//! friction by direction, backlash, mesh compliance, encoder dead zone, gravity), each with its
//! uncertainty. It depends on nothing else in the crate, so the job, the file and the law's
//! tuning can all use it.

pub mod follow;
pub mod gains;
pub mod model;
