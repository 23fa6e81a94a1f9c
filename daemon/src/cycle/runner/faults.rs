//! The runner's side of supervision: it feeds [`Supervisor`] the cycle's samples and carries
//! out the reaction its policy returns (the law, the transitions, the axis state, the event).

use super::*;

impl<B: CanBus, C: Clock, S: CoSim> Runner<B, C, S> {
    // ---- supervision, health, status ----

    /// Check every device after the cycle's frames came in.
    pub(super) fn supervise(&mut self) {
        if !self.running() {
            self.supervisor.idle();
            return;
        }
        let now = self.now();
        for i in 0..self.n {
            let Some(d) = self.drives[i] else { continue };
            if let Some(code) = self.supervisor.check_drive(i, d.sample(), d.state, d.last_emcy, now) {
                self.react(Member::Drive(i), d.node.get(), code);
            }
            if self.axis_state == AxisState::Faulted {
                return;
            }
        }
        let e = self.encoder;
        let mut drives_rad = [None; MAX_DRIVES];
        for (x, d) in drives_rad.iter_mut().zip(&self.drives) {
            *x = d.map(|d| d.position_rad);
        }
        let following_rad = self.ctl.profile().position_rad - e.position_rad;
        let sampled_at = self.schedule.sampled_at(e.fresh);
        if let Some((member, code)) =
            self.supervisor.check_encoder(e.sample(), e.position_rad, sampled_at, &drives_rad, following_rad, now)
        {
            self.react(member, e.node.get(), code);
        }
    }

    /// One `late_frames` event for each device whose late streak reached the alarm.
    pub(super) fn watch_late(&mut self) {
        let mut samples = [None; SLOTS];
        for (s, d) in samples.iter_mut().zip(self.drives.iter().take(self.n)) {
            *s = d.map(|d| d.sample());
        }
        samples[ENCODER] = Some(self.encoder.sample());
        for (node_id, cycles) in self.supervisor.watch_late(&samples).into_iter().flatten() {
            self.event(EventKind::LateFrames { node_id, cycles });
        }
    }

    /// A fault with no member to blame (bus, thread, law, output motion).
    pub(super) fn fault(&mut self, node: u8, code: FaultCode) {
        self.react(Member::Axis, node, code);
    }

    /// Carry out what the policy says about `code`, blamed on `member` (at `node`).
    pub(super) fn react(&mut self, member: Member, node: u8, code: FaultCode) {
        let running = self.running();
        let reaction = self.supervisor.decide(member, code, self.axis_state, running);
        let policy = match reaction {
            Reaction::None => return,
            Reaction::StopAll => return self.stop_all(node, code),
            Reaction::Hold => Policy::Hold,
            Reaction::Degrade => Policy::Degrade,
        };
        if self.seat.active() {
            // Seating needs every member it started with: the rest keep the references taken
            // at rest, and the ramp-in starts from the seating's torques (slew-limited).
            self.seat.cancel();
            self.transitions.drives_enabled();
        }
        match member {
            Member::Drive(_) => {
                self.ctl.set_active(self.supervisor.active());
                if self.supervisor.needs_single(self.ctl.mode(), &self.ctl.params().eps_rad) {
                    self.transitions.to_single();
                }
            }
            // The bias found so far stays (frozen); only its output-encoder terms go.
            Member::Encoder if self.ctl.mode() == Mode::PreloadBias => self.ctl.freeze_bias(),
            Member::Encoder | Member::Axis => {}
        }
        if policy == Policy::Hold {
            self.ctl.stop(4.0);
            self.axis_state = AxisState::Holding;
        } else {
            self.axis_state = AxisState::Degraded;
        }
        self.last_fault = Some((node, code));
        self.event(EventKind::Fault { node_id: node, code, policy });
    }

    /// Every drive to torque off, from this cycle on.
    pub(super) fn stop_all(&mut self, node: u8, code: FaultCode) {
        if self.axis_state == AxisState::Faulted {
            return;
        }
        self.stop_all_again(node, code);
    }

    /// The robot's policy stops this axis: another axis was stopped by a fault
    /// (`cycle::group`). Torque off as `stop_all`, unless the axis is not running or is
    /// stopped already.
    pub fn robot_stop(&mut self) {
        let live = self.running() || self.axis_state == AxisState::Enabling;
        if live && self.axis_state != AxisState::Faulted {
            self.stop_all(0, FaultCode::RobotStop);
        }
    }

    /// Whether the axis's last stop was the robot's (not a fault of its own).
    pub fn robot_stopped(&self) -> bool {
        self.axis_state == AxisState::Faulted && matches!(self.last_fault, Some((_, FaultCode::RobotStop)))
    }

    /// [`Runner::stop_all`] also when already stopped: a new fault while faulted (the
    /// re-configuration `fault_reset` started failed) is recorded as its own.
    pub(super) fn stop_all_again(&mut self, node: u8, code: FaultCode) {
        self.axis_state = AxisState::Faulted;
        self.transitions.stop();
        self.last_fault = Some((node, code));
        self.event(EventKind::Fault { node_id: node, code, policy: Policy::StopAll });
    }
}
