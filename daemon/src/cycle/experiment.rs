//! Experiments: torques an identification experiment chooses each cycle instead of the law's.
//!
//! The calibration job identifies the axis from experiments on the bus (torque steps inside a
//! backlash, opposed torques, recorded sweeps; `calibration::identify`). Each one is an
//! [`Experiment`]: a state machine the runner steps on the control thread, once a cycle, after
//! the law (`Runner::run_cycle_with`). It sees what the cycle saw ([`Observation`]: the
//! readings, the torques being applied, the law's torques) and answers with an [`Action`]: the
//! law's torques, or its own for some drives.
//!
//! Everything that supervises a move stays on: the drives' TPDOs, states and heartbeats, the
//! output encoder's plausibility, overspeed and the following error against the law's
//! profile (which holds where the experiment started). Besides, an experiment names a band the
//! output must stay in while its torques are applied; leaving it is a following-error fault,
//! handled by the policy like any other (torque off with `stop_all`). Its torques are clamped
//! to each drive's torque limit and a torque that is not a number is the `law_not_finite`
//! fault. The runner steps an experiment only while the axis is `Enabled` with no ramp in
//! progress; when it stops applying its torques (it answered [`Action::Law`], it is no longer
//! stepped, or it was cancelled) the law takes over without a step: the difference fades at
//! the ramp's rate. Nothing here allocates or formats: an experiment keeps its trace in storage
//! allocated before it starts.

use crate::control::MAX_DRIVES;

/// What the cycle saw, for an experiment.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Observation {
    /// This cycle's number.
    pub cycle: u64,
    pub period_ns: u64,
    /// Drives on the axis.
    pub n: usize,
    /// The output encoder (rad, continuous), and whether its sample is this cycle's.
    pub output_rad: f64,
    pub output_fresh: bool,
    /// One count of the output encoder, rad.
    pub output_count_rad: f64,
    /// Each drive's own reading, output-referred, without the reference offset (rad).
    pub actuator_rad: [f64; MAX_DRIVES],
    pub actuator_fresh: [bool; MAX_DRIVES],
    /// The torque each drive applies from this cycle's SYNC to the next (what was sent in the
    /// last cycle, as quantised on the wire), output-referred.
    pub applied_nm: [f64; MAX_DRIVES],
    /// The law's torque for this cycle.
    pub law_nm: [f64; MAX_DRIVES],
    pub torque_limit_nm: [f64; MAX_DRIVES],
    /// Where the law's profile is (where it holds the output).
    pub profile_rad: f64,
}

/// The output must stay within `lo_rad..=hi_rad` while an experiment's torques are applied.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Band {
    pub lo_rad: f64,
    pub hi_rad: f64,
}

impl Band {
    /// `centre_rad` plus or minus `half_rad`.
    pub fn around(centre_rad: f64, half_rad: f64) -> Self {
        Self { lo_rad: centre_rad - half_rad, hi_rad: centre_rad + half_rad }
    }

    pub fn contains(&self, y: f64) -> bool {
        y >= self.lo_rad && y <= self.hi_rad
    }
}

/// What an experiment wants this cycle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Action {
    /// The law's torques for every drive.
    Law,
    /// Its own torque for the drives with `Some`, the law's for the others; the output must
    /// stay in `band`.
    Torques { torque_nm: [Option<f64>; MAX_DRIVES], band: Band },
}

/// An experiment stepped once a cycle on the control thread. `step` must not allocate, block
/// or format text.
pub trait Experiment {
    fn step(&mut self, obs: &Observation) -> Action;
}

/// An experiment that only watches: the law drives, `f` sees every cycle (recording a sweep the
/// law moves).
#[derive(Debug)]
pub struct Watch<F: FnMut(&Observation)>(pub F);

impl<F: FnMut(&Observation)> Experiment for Watch<F> {
    fn step(&mut self, obs: &Observation) -> Action {
        (self.0)(obs);
        Action::Law
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_band_holds_its_ends() {
        let b = Band::around(1.0, 0.5);
        assert!(b.contains(0.5) && b.contains(1.5) && b.contains(1.0));
        assert!(!b.contains(0.49) && !b.contains(1.51) && !b.contains(f64::NAN));
    }

    #[test]
    fn watch_sees_and_leaves_the_law() {
        let mut seen = 0;
        let obs = Observation { cycle: 3, ..Default::default() };
        {
            let mut w = Watch(|o: &Observation| seen += o.cycle);
            assert_eq!(w.step(&obs), Action::Law);
            assert_eq!(w.step(&obs), Action::Law);
        }
        assert_eq!(seen, 6);
    }
}
