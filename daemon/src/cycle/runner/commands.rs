//! Commands and transitions: what each [`Command`] does to the axis, and the enable, ramp and
//! disable progress driven through [`Transitions`] once a cycle.

use super::*;
use crate::cycle::seat;

impl<B: CanBus, C: Clock, S: CoSim> Runner<B, C, S> {
    // ---- commands and transitions ----

    pub(super) fn handle_command(&mut self, cmd: Command) {
        // Every command is recorded as it is taken, applied or not: replay feeds them back.
        let t_ns = self.now();
        self.record(Record::Command(CommandRecord { t_ns, command: cmd }));
        if !matches!(cmd, Command::SetParams(_)) {
            // A coordinated move's share not started yet: any other command replaces it.
            self.pending_move = None;
        }
        match cmd {
            Command::Move { target_rad, velocity_limit_rad_s, accel_limit_rad_s2 } => {
                self.move_to(target_rad, velocity_limit_rad_s, accel_limit_rad_s2);
            }
            Command::MoveAt { target_rad, velocity_limit_rad_s, accel_limit_rad_s2, start_ns } => {
                // Taken when its deadline comes (`start_pending_move`); a later move, stop or
                // state change drops it.
                self.pending_move = self.axis_state.accepts_moves().then_some((
                    target_rad,
                    velocity_limit_rad_s,
                    accel_limit_rad_s2,
                    start_ns,
                ));
            }
            Command::Stop => {
                if self.running() {
                    self.ctl.stop(1.0);
                }
            }
            Command::QuickStop => {
                if self.running() {
                    self.ctl.stop(4.0);
                }
            }
            Command::Enable => {
                if self.axis_state == AxisState::Disabled {
                    self.start_enabling();
                }
            }
            Command::Disable => {
                if matches!(self.axis_state, AxisState::Enabled | AxisState::Degraded | AxisState::Holding) {
                    self.ctl.stop(1.0);
                    self.axis_state = AxisState::Disabling;
                    self.transitions.start_disabling();
                }
            }
            Command::FaultReset => {
                if matches!(self.axis_state, AxisState::Faulted | AxisState::Degraded | AxisState::Holding) {
                    self.event(EventKind::FaultReset);
                    // Stopped, every member may have lost its settings (a power cut takes them
                    // all); degraded or holding, the ones seen rebooting have.
                    let which = if self.axis_state == AxisState::Faulted { [true; SLOTS] } else { self.needs_config };
                    if which.contains(&true) {
                        let now = self.now();
                        let reset = self.bringup.reset_only(now, which);
                        self.send_all(reset);
                        self.reconfiguring = Some(which);
                        // What the daemon last heard from a reset drive is stale (it may say
                        // Operation enabled): its state is unknown until its TPDO comes again.
                        for (d, reset) in self.drives.iter_mut().zip(which) {
                            if let (Some(d), true) = (d.as_mut(), reset) {
                                d.state = State402::NotReadyToSwitchOn;
                            }
                        }
                        self.needs_config = [false; SLOTS];
                    } else {
                        self.start_enabling();
                    }
                }
            }
            Command::SetMode(mode) => {
                let (healthy, encoder_lost) = (self.supervisor.healthy(), self.supervisor.encoder_lost());
                if self.transitions.change_mode(&mut self.ctl, mode, self.axis_state, healthy, encoder_lost) {
                    self.event(EventKind::ModeChanged { mode });
                }
            }
            Command::SetParams(lp) => {
                self.ctl.set_gains_and_limits(&lp.control);
                self.timing.in_position_rad = lp.in_position_rad;
                self.supervisor.limits_mut().following_limit_rad = lp.following_error_limit_rad;
                self.health.torque_difference_limit_nm = lp.torque_difference_limit_nm;
                self.event(EventKind::ParamsChanged);
            }
        }
    }

    /// Start the CiA 402 enable sequence (after `enable` or `fault_reset`).
    pub(super) fn start_enabling(&mut self) {
        self.axis_state = AxisState::Enabling;
        self.seat.cancel();
        let now = self.now();
        self.transitions.start_enabling(now);
    }

    /// Every drive is in Operation enabled: restart the law where the output is, and ramp the
    /// torque and the preload in.
    pub(super) fn became_enabled(&mut self) {
        self.axis_state = AxisState::Enabling;
        // Reference every actuator to the output encoder: its encoder may count from anywhere
        // (absolute, or wherever it was at power-on), so only the difference matters. At rest
        // the capture is off by where the gear sits in its backlash; seating (cycle/seat.rs)
        // then takes each across it and references the centre (docs/referencing.md).
        let y = self.encoder.position_rad;
        if self.capture_offsets {
            for d in self.drives.iter_mut().flatten() {
                d.offset_rad = y - d.raw_position_rad;
                d.position_rad = y;
            }
        }
        self.ctl.reset_at(y);
        let now = self.now();
        self.supervisor.rearm(now);
        self.ctl.set_active(self.supervisor.active());
        self.ctl.set_mode(self.mode);
        self.ctl.set_preload_scale(0.0);
        self.last_fault = None;
        for d in self.drives.iter_mut().flatten() {
            d.last_emcy = None;
        }
        self.event(EventKind::DrivesEnabled);
        if self.capture_offsets
            && let Some(t) = self.seating_torques()
        {
            // Timed in cycles (the deadlines'), so that a replay sends the same torques.
            let hold = self.seating_hold(&t);
            self.seat.start(self.seat_time_ns(), t, self.schedule.period_ns(), hold, y);
            return;
        }
        self.transitions.drives_enabled();
    }

    /// Each active drive's full seating torque: its preload's (kp·|eps_i|), balanced between
    /// the drives of each sign, at most half its torque limit, opposed so that the output feels
    /// none (`seat::torques`). `None` unless active drives have eps of both signs.
    fn seating_torques(&self) -> Option<[f64; MAX_DRIVES]> {
        let p = self.ctl.params();
        let active = self.supervisor.active();
        let mut half = [0.0; MAX_DRIVES];
        for (h, l) in half.iter_mut().zip(&p.torque_limit_nm).take(self.n) {
            *h = 0.5 * l;
        }
        seat::torques(&p.eps_rad, &active, p.kp_nm_per_rad, &half)
    }

    /// The loop that holds the output while seating: the law's own output loop as axis torque,
    /// with as much torque as keeps every seated drive within its limit. The drives that push
    /// the hold's way carry it at the holds, up to `|f_i| · (1 + H / F)` (`Seat::torque`), so
    /// `H` may reach `F · min(limit_i / |f_i| - 1)`.
    fn seating_hold(&self, torques: &[f64; MAX_DRIVES]) -> seat::Hold {
        let p = self.ctl.params();
        let pair = 0.5 * torques.iter().map(|t| t.abs()).sum::<f64>();
        let room = (0..self.n)
            .filter(|&i| torques[i] != 0.0)
            .map(|i| p.torque_limit_nm[i] / torques[i].abs() - 1.0)
            .fold(f64::INFINITY, f64::min);
        seat::Hold::from_law(p, pair * room.max(0.0))
    }

    /// The seating's clock: this cycle's number in periods (not the wall clock, which a late
    /// wake-up moves and a replay does not).
    fn seat_time_ns(&self) -> u64 {
        self.cycle.saturating_mul(self.schedule.period_ns())
    }

    /// One cycle of seating, if it is on: its torques replace the law's in `out` (true), and
    /// when it is done the actuators take its references and the ramp-in starts.
    pub(super) fn seat_step(&mut self, out: &mut crate::control::Outputs) -> bool {
        if !self.seat.active() || self.axis_state != AxisState::Enabling {
            return false;
        }
        let now = self.seat_time_ns();
        let mut readings = [0.0; MAX_DRIVES];
        for (r, d) in readings.iter_mut().zip(&self.drives) {
            *r = d.map_or(0.0, |d| d.raw_position_rad);
        }
        let y = self.encoder.position_rad;
        match self.seat.step(now, &readings, y) {
            seat::Step::Torque(t) => {
                out.torque_nm = t;
                true
            }
            seat::Step::Done(s) => {
                for (i, d) in self.drives.iter_mut().enumerate() {
                    let Some(d) = d.as_mut() else { continue };
                    d.offset_rad = s.offset_rad[i];
                    d.position_rad = d.raw_position_rad + d.offset_rad;
                }
                self.ctl.reset_at(y);
                self.ctl.set_preload_scale(0.0);
                self.transitions.drives_enabled();
                for i in 0..self.n {
                    if let Some(d) = self.drives[i]
                        && s.backlash_rad[i] > 0.0
                    {
                        self.event(EventKind::Seated { node_id: d.node.get(), backlash_rad: s.backlash_rad[i] });
                    }
                }
                // From here the ramp-in, slew-limited from the seating's last torques.
                false
            }
        }
    }

    /// One cycle of `experiment`, if one is given and the axis is enabled with no ramp going:
    /// its torques replace the law's in `out` (true), clamped to the torque limits; the output
    /// leaving its band is a following-error fault (and the law's torques stay). When an
    /// experiment's torques stop, the law takes over without a step.
    pub(super) fn experiment_step(
        &mut self,
        experiment: Option<&mut dyn crate::cycle::experiment::Experiment>,
        out: &mut crate::control::Outputs,
    ) -> bool {
        use crate::cycle::experiment::{Action, Observation};
        let allowed = self.axis_state == AxisState::Enabled
            && self.transitions.ramp() == crate::cycle::transitions::Ramp::None
            && !self.seat.active();
        let action = match experiment {
            Some(e) if allowed => {
                let mut obs = Observation {
                    cycle: self.cycle,
                    period_ns: self.schedule.period_ns(),
                    n: self.n,
                    output_rad: self.encoder.position_rad,
                    output_fresh: self.encoder.fresh,
                    output_count_rad: std::f64::consts::TAU / f64::from(self.encoder.counts_per_rev.max(1)),
                    law_nm: out.torque_nm,
                    torque_limit_nm: self.ctl.params().torque_limit_nm,
                    profile_rad: self.ctl.profile().position_rad,
                    ..Observation::default()
                };
                for (i, d) in self.drives.iter().enumerate().take(self.n) {
                    if let Some(d) = d {
                        obs.actuator_rad[i] = d.raw_position_rad;
                        obs.actuator_fresh[i] = d.fresh;
                        obs.applied_nm[i] = d.torque_cmd_nm;
                    }
                }
                e.step(&obs)
            }
            _ => Action::Law,
        };
        let on = match action {
            Action::Law => false,
            Action::Torques { torque_nm, band } if band.contains(self.encoder.position_rad) => {
                let limit = self.ctl.params().torque_limit_nm;
                for i in 0..self.n {
                    if let Some(t) = torque_nm[i] {
                        // NaN stays NaN: the runner turns it into the law_not_finite fault.
                        out.torque_nm[i] = if t.is_nan() { t } else { t.clamp(-limit[i], limit[i]) };
                    }
                }
                true
            }
            Action::Torques { .. } => {
                self.fault(0, FaultCode::FollowingError);
                false
            }
        };
        if on {
            self.transitions.clear_transfer();
        } else if self.experimenting {
            let mut carrying = [false; MAX_DRIVES];
            for (i, c) in carrying.iter_mut().enumerate() {
                *c = self.supervisor.carrying(i);
            }
            self.transitions.hand_back(&out.torque_nm, carrying);
        }
        self.experimenting = on;
        on
    }

    /// Progress of enabling, ramps and disabling, once per cycle.
    pub(super) fn advance_state(&mut self) {
        match self.axis_state {
            AxisState::Enabling if self.transitions.enabling_drives() && !self.seat.active() => {
                let all = self.drives.iter().take(self.n).flatten().all(|d| d.state == State402::OperationEnabled);
                if all && (self.encoder.fresh || self.encoder.late) {
                    self.became_enabled();
                } else if self.now().saturating_sub(self.transitions.enable_started_ns())
                    > self.timing.bringup_timeout_ns
                {
                    let node = self
                        .drives
                        .iter()
                        .take(self.n)
                        .flatten()
                        .find(|d| d.state != State402::OperationEnabled)
                        .map_or(self.encoder.node.get(), |d| d.node.get());
                    self.axis_state = AxisState::Enabled; // let `fault` record it
                    self.stop_all(node, FaultCode::UnexpectedState);
                }
            }
            // One cycle of the disable ramp; done once the torque is out.
            AxisState::Disabling if self.transitions.ramp_out(&mut self.ctl) => {
                self.axis_state = AxisState::Disabled;
                self.event(EventKind::DrivesDisabled);
            }
            _ => {}
        }
        if self.transitions.advance_ramp(&mut self.ctl) && self.axis_state == AxisState::Enabling {
            self.axis_state = AxisState::Enabled;
        }
    }
}
