//! Supervision: what counts as a fault (a TPDO missing too long, a drive out of Operation
//! enabled or in Fault, a silent heartbeat, the output encoder disagreeing with every actuator,
//! overspeed, a following error, refused sends, a stalled control thread), and what the
//! configured policy does about it ([`Policy`]: stop all, degrade without the failed member, or
//! hold). The runner feeds it each cycle's samples and carries out the [`Reaction`] it returns;
//! this module holds the members' bookkeeping (who is lost, missed and late streaks, the last
//! heartbeats) and never touches the bus, the law or the record sink.

use tandem_drivers::cia402::State402;

use super::bringup::{ENCODER, SLOTS};
use crate::telemetry::{AxisState, FaultCode, MAX_DRIVES, Mode, Policy};

/// A device whose TPDO comes after the window this many cycles in a row gets a `late_frames`
/// event (once a streak): the law is running on samples a cycle old, the window is too short.
/// Lateness alone never faults the axis; a TPDO that does not come at all does (`missed_limit`).
pub const LATE_ALARM_CYCLES: u32 = 50;

/// The limits supervision holds the axis to.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Limits {
    /// Cycles in a row without a device's TPDO (or with every send refused) that fault it.
    pub missed_limit: u32,
    /// Deadlines skipped in a row that fault the axis (`ControlStalled`).
    pub stall_limit: u32,
    /// Output speed that faults the axis (`Overspeed`), rad/s.
    pub overspeed_rad_s: f64,
    pub following_limit_rad: f64,
    pub encoder_mismatch_limit_rad: f64,
    /// A device's heartbeat older than this faults it (0: not watched).
    pub device_hb_timeout_ns: u64,
}

/// Who a fault is blamed on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Member {
    /// No one member (the bus, the thread, the law, the motion of the output).
    Axis,
    Drive(usize),
    Encoder,
}

/// What a device showed this cycle.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Sample {
    pub node: u8,
    /// Its TPDO came in the window.
    pub fresh: bool,
    /// Its TPDO to the previous SYNC came after that window.
    pub late: bool,
}

impl Sample {
    /// A TPDO that came late still came.
    fn came(self) -> bool {
        self.fresh || self.late
    }
}

/// What the runner does about a fault.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Reaction {
    /// Nothing: the axis is already stopped.
    None,
    /// Every drive to torque off.
    StopAll,
    /// Carry on without the member (if one is to blame), the output held where it is.
    Hold,
    /// Carry on without the member, moves still accepted.
    Degrade,
}

/// The supervisor of one axis.
#[derive(Debug, Clone)]
pub struct Supervisor {
    limits: Limits,
    policy: Policy,
    n: usize,
    missed_in_row: [u32; SLOTS],
    late_in_row: [u32; SLOTS],
    last_hb_ns: [u64; SLOTS],
    /// The last output-encoder sample the speed supervision took: (position, sampled at).
    speed_sample: Option<(f64, u64)>,
    /// Drives carrying the axis; a lost drive is inactive and has its torque off.
    active: [bool; MAX_DRIVES],
    lost: [bool; MAX_DRIVES],
    encoder_lost: bool,
    /// A send was refused (transmit queue full) since the last check.
    tx_refused: bool,
    tx_full_in_row: u32,
}

impl Supervisor {
    /// `n` drives, every one carrying the axis; heartbeats counted from `now_ns`.
    pub fn new(limits: Limits, policy: Policy, n: usize, now_ns: u64) -> Self {
        let n = n.min(MAX_DRIVES);
        let mut active = [false; MAX_DRIVES];
        active.iter_mut().take(n).for_each(|a| *a = true);
        Self {
            limits,
            policy,
            n,
            missed_in_row: [0; SLOTS],
            late_in_row: [0; SLOTS],
            last_hb_ns: [now_ns; SLOTS],
            speed_sample: None,
            active,
            lost: [false; MAX_DRIVES],
            encoder_lost: false,
            tx_refused: false,
            tx_full_in_row: 0,
        }
    }

    pub fn policy(&self) -> Policy {
        self.policy
    }

    pub fn limits_mut(&mut self) -> &mut Limits {
        &mut self.limits
    }

    /// Drive `i` carries the axis (active, not lost).
    pub fn carrying(&self, i: usize) -> bool {
        i < self.n && self.active[i] && !self.lost[i]
    }

    pub fn lost(&self, i: usize) -> bool {
        self.lost.get(i).copied().unwrap_or(false)
    }

    pub fn active(&self) -> [bool; MAX_DRIVES] {
        self.active
    }

    /// Drives still active.
    pub fn healthy(&self) -> usize {
        self.active.iter().take(self.n).filter(|a| **a).count()
    }

    pub fn encoder_lost(&self) -> bool {
        self.encoder_lost
    }

    /// Every drive enabled again (enable, fault reset): all members carry the axis, streaks and
    /// heartbeat ages start over.
    pub fn rearm(&mut self, now_ns: u64) {
        let fresh = Self::new(self.limits, self.policy, self.n, now_ns);
        self.active = fresh.active;
        self.lost = fresh.lost;
        self.encoder_lost = false;
        self.last_hb_ns = fresh.last_hb_ns;
        self.missed_in_row = fresh.missed_in_row;
    }

    /// Device `slot` sent its heartbeat at `now_ns`.
    pub fn heartbeat(&mut self, slot: usize, now_ns: u64) {
        if let Some(t) = self.last_hb_ns.get_mut(slot) {
            *t = now_ns;
        }
    }

    /// A send was refused: the transmit queue is full.
    pub fn send_refused(&mut self) {
        self.tx_refused = true;
    }

    /// Once a cycle, before the TPDOs are judged (a full queue explains missing ones): true
    /// when sends were refused in `missed_limit` checks in a row.
    pub fn sends_refused_too_long(&mut self) -> bool {
        self.tx_full_in_row = if self.tx_refused { self.tx_full_in_row + 1 } else { 0 };
        self.tx_refused = false;
        self.tx_full_in_row >= self.limits.missed_limit
    }

    /// A starved control thread must not drive: the drives held the last torque through the
    /// `skipped_in_row` deadlines, with no one watching.
    pub fn stalled(&self, skipped_in_row: u32) -> bool {
        skipped_in_row >= self.limits.stall_limit
    }

    /// The axis is not running: the speed supervision starts over when it runs again.
    pub fn idle(&mut self) {
        self.speed_sample = None;
    }

    /// Drive `i` this cycle, in `state`. A lost drive is no longer judged.
    pub fn check_drive(
        &mut self,
        i: usize,
        s: Sample,
        state: State402,
        last_emcy: Option<u16>,
        now_ns: u64,
    ) -> Option<FaultCode> {
        let missed = &mut self.missed_in_row[i];
        *missed = if s.came() { 0 } else { missed.saturating_add(1) };
        if self.lost[i] {
            return None;
        }
        let hb_timeout = self.limits.device_hb_timeout_ns;
        if *missed >= self.limits.missed_limit {
            Some(FaultCode::TpdoTimeout)
        } else if s.came() && state != State402::OperationEnabled {
            Some(if state.is_fault() {
                FaultCode::DriveFault { emcy_code: last_emcy.unwrap_or(0) }
            } else {
                FaultCode::UnexpectedState
            })
        } else if hb_timeout > 0 && now_ns.saturating_sub(self.last_hb_ns[i]) > hb_timeout {
            Some(FaultCode::HeartbeatTimeout)
        } else {
            None
        }
    }

    /// The output encoder this cycle: at `position_rad`, sampled at `sampled_at_ns` (the SYNC
    /// it answered), with the drives at `drives_rad` and the profile `following_error_rad`
    /// away. Overspeed and following error are the axis's, blamed on no member.
    pub fn check_encoder(
        &mut self,
        s: Sample,
        position_rad: f64,
        sampled_at_ns: u64,
        drives_rad: &[Option<f64>; MAX_DRIVES],
        following_error_rad: f64,
        now_ns: u64,
    ) -> Option<(Member, FaultCode)> {
        let missed = &mut self.missed_in_row[ENCODER];
        *missed = if s.came() { 0 } else { missed.saturating_add(1) };
        let missed = *missed;
        let speed_rad_s = if s.came() { self.output_speed(position_rad, sampled_at_ns) } else { None };
        if self.encoder_lost {
            return None;
        }
        let l = &self.limits;
        let hb_timeout = l.device_hb_timeout_ns;
        if missed >= l.missed_limit {
            Some((Member::Encoder, FaultCode::EncoderTimeout))
        } else if hb_timeout > 0 && now_ns.saturating_sub(self.last_hb_ns[ENCODER]) > hb_timeout {
            Some((Member::Encoder, FaultCode::HeartbeatTimeout))
        } else if self.encoder_mismatch(position_rad, drives_rad) {
            Some((Member::Encoder, FaultCode::EncoderMismatch))
        } else if speed_rad_s.is_some_and(|v| v.abs() > l.overspeed_rad_s) {
            // A loop gone unstable (feedback too late, gains too high) runs away faster than
            // any profile moves: stop it before the position error reaches its limit.
            Some((Member::Axis, FaultCode::Overspeed))
        } else if following_error_rad.abs() > l.following_limit_rad {
            Some((Member::Axis, FaultCode::FollowingError))
        } else {
            None
        }
    }

    /// The output's speed between the last two encoder samples, each dated by the SYNC it
    /// answered, or None for the first.
    fn output_speed(&mut self, position_rad: f64, sampled_at_ns: u64) -> Option<f64> {
        let before = self.speed_sample.replace((position_rad, sampled_at_ns))?;
        let dt_ns = sampled_at_ns.checked_sub(before.1).filter(|dt| *dt > 0)?;
        Some((position_rad - before.0) / (dt_ns as f64 * 1e-9))
    }

    /// The output encoder disagrees with every carrying actuator by more than the limit.
    fn encoder_mismatch(&self, y: f64, drives_rad: &[Option<f64>; MAX_DRIVES]) -> bool {
        let lim = self.limits.encoder_mismatch_limit_rad;
        let mut any = false;
        for (i, x) in drives_rad.iter().enumerate().take(self.n) {
            if let Some(x) = x
                && self.carrying(i)
            {
                if (x - y).abs() <= lim {
                    return false;
                }
                any = true;
            }
        }
        any
    }

    /// Count each device's late streak (`samples`: drives, then the encoder at ENCODER); the
    /// devices whose streak reaches [`LATE_ALARM_CYCLES`] now, as (node, cycles). A cycle with
    /// the TPDO in its window ends the streak.
    pub fn watch_late(&mut self, samples: &[Option<Sample>; SLOTS]) -> [Option<(u8, u32)>; SLOTS] {
        let mut alarms = [None; SLOTS];
        for (slot, s) in samples.iter().enumerate() {
            let Some(s) = s else { continue };
            let row = &mut self.late_in_row[slot];
            *row = if s.late && !s.fresh { row.saturating_add(1) } else { 0 };
            if *row == LATE_ALARM_CYCLES {
                alarms[slot] = Some((s.node, *row));
            }
        }
        alarms
    }

    /// The policy: what to do about `code`, blamed on `member`, with the axis in `axis` and its
    /// drives under torque (`running`). Taking a member out of the axis is recorded here.
    pub fn decide(&mut self, member: Member, code: FaultCode, axis: AxisState, running: bool) -> Reaction {
        let stop_all = self.policy == Policy::StopAll;
        let carry_on = if self.policy == Policy::Hold { Reaction::Hold } else { Reaction::Degrade };
        match member {
            Member::Axis if axis == AxisState::Faulted => Reaction::None,
            Member::Axis if stop_all || code.is_critical() || !running => Reaction::StopAll,
            // Nothing to take out: the output is held.
            Member::Axis => Reaction::Hold,
            Member::Drive(_) if stop_all || axis == AxisState::Disabling => Reaction::StopAll,
            Member::Drive(i) => {
                self.lost[i] = true;
                self.active[i] = false;
                if self.healthy() == 0 { Reaction::StopAll } else { carry_on }
            }
            Member::Encoder if stop_all => Reaction::StopAll,
            Member::Encoder => {
                self.encoder_lost = true;
                carry_on
            }
        }
    }

    /// After a drive was taken out: the preload cannot go on in `mode` unless two active
    /// drives remain, with offsets `eps_rad` on both sides.
    pub fn needs_single(&self, mode: Mode, eps_rad: &[f64; MAX_DRIVES]) -> bool {
        let side = |positive: bool| {
            (0..self.n).any(|k| self.active[k] && if positive { eps_rad[k] > 0.0 } else { eps_rad[k] < 0.0 })
        };
        mode != Mode::Single && !(self.healthy() >= 2 && side(true) && side(false))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const LIMITS: Limits = Limits {
        missed_limit: 3,
        stall_limit: 5,
        overspeed_rad_s: 10.0,
        following_limit_rad: 0.1,
        encoder_mismatch_limit_rad: 0.2,
        device_hb_timeout_ns: 1000,
    };

    const FRESH: Sample = Sample { node: 1, fresh: true, late: false };
    const LATE: Sample = Sample { node: 1, fresh: false, late: true };
    const NONE: Sample = Sample { node: 1, fresh: false, late: false };

    fn eps(a: f64, b: f64) -> [f64; MAX_DRIVES] {
        let mut e = [0.0; MAX_DRIVES];
        e[..2].copy_from_slice(&[a, b]);
        e
    }

    fn sup(policy: Policy) -> Supervisor {
        Supervisor::new(LIMITS, policy, 2, 0)
    }

    #[test]
    fn a_missing_tpdo_faults_after_the_limit_and_a_late_one_counts_as_come() {
        let mut s = sup(Policy::StopAll);
        let op = State402::OperationEnabled;
        assert_eq!(s.check_drive(0, NONE, op, None, 0), None);
        assert_eq!(s.check_drive(0, LATE, op, None, 0), None);
        assert_eq!(s.check_drive(0, NONE, op, None, 0), None);
        assert_eq!(s.check_drive(0, NONE, op, None, 0), None);
        assert_eq!(s.check_drive(0, NONE, op, None, 0), Some(FaultCode::TpdoTimeout));
    }

    #[test]
    fn a_drive_out_of_operation_enabled_or_silent_is_a_fault() {
        let mut s = sup(Policy::StopAll);
        let f = s.check_drive(0, FRESH, State402::Fault, Some(0x2310), 0);
        assert_eq!(f, Some(FaultCode::DriveFault { emcy_code: 0x2310 }));
        assert_eq!(s.check_drive(1, FRESH, State402::SwitchedOn, None, 0), Some(FaultCode::UnexpectedState));
        assert_eq!(s.check_drive(1, FRESH, State402::OperationEnabled, None, 1001), Some(FaultCode::HeartbeatTimeout));
        s.heartbeat(1, 1000);
        assert_eq!(s.check_drive(1, FRESH, State402::OperationEnabled, None, 1001), None);
    }

    #[test]
    fn the_encoder_checks_mismatch_overspeed_and_following_error() {
        let mut s = sup(Policy::Degrade);
        let mut at = [None; MAX_DRIVES];
        at[..2].copy_from_slice(&[Some(0.0), Some(0.05)]);
        let enc = Sample { node: 10, ..FRESH };
        assert_eq!(s.check_encoder(enc, 0.0, 0, &at, 0.0, 0), None);
        assert_eq!(
            s.check_encoder(enc, 0.3, 1_000_000, &at, 0.0, 0),
            Some((Member::Encoder, FaultCode::EncoderMismatch))
        );
        // 0.01 rad in 0.5 ms: 20 rad/s.
        assert_eq!(s.check_encoder(enc, 0.01, 1_500_000, &at, 0.0, 0), Some((Member::Axis, FaultCode::Overspeed)));
        assert_eq!(s.check_encoder(enc, 0.01, 2_500_000, &at, 0.2, 0), Some((Member::Axis, FaultCode::FollowingError)));
        assert_eq!(s.decide(Member::Encoder, FaultCode::EncoderMismatch, AxisState::Enabled, true), Reaction::Degrade);
        assert!(s.encoder_lost());
        assert_eq!(s.check_encoder(enc, 5.0, 3_500_000, &at, 0.0, 0), None, "a lost encoder is not judged");
    }

    #[test]
    fn the_policies() {
        for (policy, carry_on) in [(Policy::Degrade, Reaction::Degrade), (Policy::Hold, Reaction::Hold)] {
            let mut s = sup(policy);
            assert_eq!(s.decide(Member::Drive(0), FaultCode::TpdoTimeout, AxisState::Enabled, true), carry_on);
            assert!(!s.carrying(0) && s.carrying(1) && s.healthy() == 1);
            assert!(s.needs_single(Mode::Preload, &eps(0.01, -0.01)), "one drive cannot preload");
            assert_eq!(
                s.decide(Member::Drive(1), FaultCode::TpdoTimeout, AxisState::Degraded, true),
                Reaction::StopAll
            );
            assert_eq!(s.decide(Member::Axis, FaultCode::FollowingError, AxisState::Enabled, true), Reaction::Hold);
            assert_eq!(s.decide(Member::Axis, FaultCode::FollowingError, AxisState::Faulted, false), Reaction::None);
            for code in [FaultCode::BusOff, FaultCode::ControlStalled, FaultCode::LawNotFinite, FaultCode::Overspeed] {
                assert_eq!(s.decide(Member::Axis, code, AxisState::Enabled, true), Reaction::StopAll, "{code:?}");
            }
            s.rearm(0);
            assert!(s.carrying(0) && s.carrying(1));
        }
        let mut s = sup(Policy::StopAll);
        assert_eq!(s.decide(Member::Drive(0), FaultCode::TpdoTimeout, AxisState::Enabled, true), Reaction::StopAll);
        assert_eq!(s.decide(Member::Encoder, FaultCode::EncoderTimeout, AxisState::Enabled, true), Reaction::StopAll);
        let mut s = sup(Policy::Degrade);
        assert_eq!(s.decide(Member::Drive(0), FaultCode::TpdoTimeout, AxisState::Disabling, true), Reaction::StopAll);
        assert!(!s.needs_single(Mode::Single, &[0.0; MAX_DRIVES]));
    }

    #[test]
    fn refused_sends_stalls_and_late_streaks() {
        let mut s = sup(Policy::StopAll);
        for _ in 0..2 {
            s.send_refused();
            assert!(!s.sends_refused_too_long());
        }
        s.send_refused();
        assert!(s.sends_refused_too_long());
        assert!(!s.sends_refused_too_long(), "a cycle without a refusal ends the streak");
        assert!(!s.stalled(4) && s.stalled(5));
        let mut samples = [None; SLOTS];
        samples[ENCODER] = Some(Sample { node: 10, ..LATE });
        for k in 1..=LATE_ALARM_CYCLES + 5 {
            let alarms = s.watch_late(&samples);
            assert_eq!(alarms[ENCODER], (k == LATE_ALARM_CYCLES).then_some((10, LATE_ALARM_CYCLES)));
        }
    }
}
