//! Calibration tables: eps_i(y*) and a delta feed-forward delta(y*), learned by repeated
//! positioning (paper section 6) and interpolated. The runner asks the table for the offsets of
//! each accepted target; the eq. 15 integral then works on top of the feed-forward.

use crate::telemetry::MAX_DRIVES;

/// Offsets for one target.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Offsets {
    /// Preload offset per drive, rad.
    pub eps_rad: [f64; MAX_DRIVES],
    /// Delta feed-forward, rad.
    pub delta_rad: f64,
}

/// A calibration table, as loaded from a calibration file.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Table {}

impl Table {
    /// The offsets for `target_rad`, or None outside the calibrated range. Must not allocate:
    /// it runs on the control thread.
    pub fn offsets(&self, _target_rad: f64) -> Option<Offsets> {
        None
    }
}
