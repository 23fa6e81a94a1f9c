//! The runner's start and end: the bring-up driven through [`BringUp`], the ramp-in, the
//! profiled stop, the shutdown, and idling after it.

use super::*;

impl<B: CanBus, C: Clock, S: CoSim> Runner<B, C, S> {
    // ---- bring-up ----

    /// SDO configuration, NMT start and the CiA 402 enable sequence. On error, the caller
    /// must run [`Runner::shutdown`] (torque off).
    pub fn bring_up(&mut self) -> Result<(), RunError> {
        let t0 = self.now();
        self.begin_bring_up(t0);
        while !self.bring_up_step()? {}
        Ok(())
    }

    /// Start the bring-up with the schedule's deadlines counted from `t0_ns`: reset every
    /// device (it comes back in pre-operational, PDOs stopped, its communication objects as
    /// shipped) to configure it from its boot-up message on. Then call
    /// [`Runner::bring_up_step`] once a period until it returns true. Several runners on one
    /// bus (`cycle::group`) start at the same `t0_ns`, so their periods are one grid.
    pub fn begin_bring_up(&mut self, t0_ns: u64) {
        self.schedule.restart(t0_ns);
        for d in self.drives.iter_mut().flatten() {
            d.bad_tpdo_len = None;
        }
        self.encoder.bad_tpdo_len = None;
        let reset = self.bringup.reset(t0_ns);
        self.send_all(reset);
        self.bring_up_phase = BringUpPhase::Configuring { t0_ns };
    }

    /// One period of the bring-up [`Runner::begin_bring_up`] started: a configuration tick, a
    /// step of the enable sequence, or a cycle of seating and ramp-in. True once the axis is
    /// enabled (that call ran no period: the caller runs the axis's first cycle in it). On
    /// error, the caller must run [`Runner::shutdown`] (torque off).
    pub fn bring_up_step(&mut self) -> Result<bool, RunError> {
        match self.bring_up_phase {
            BringUpPhase::Idle | BringUpPhase::Done => Ok(true),
            BringUpPhase::Configuring { t0_ns } => {
                let timeout = self.timing.bringup_timeout_ns;
                self.tick();
                let now = self.now();
                // Polled before the overall timeout is judged: a device that never booted is
                // named as such (its boot timeout is the bring-up's) rather than as a stalled step.
                let mut out = Outbox::default();
                let done = self.bringup.poll(now, &mut out);
                self.send_all(out);
                // What the devices said so far reaches the status (and the log) during bring-up.
                self.note_identities();
                self.publish(&crate::control::Outputs::default());
                if done == Ok(false) && now.saturating_sub(t0_ns) > timeout {
                    return Err(RunError::BringUpTimeout(self.bring_up_progress()));
                }
                for (i, d) in self.drives.iter_mut().enumerate() {
                    if let (Some(d), Some(p)) = (d.as_mut(), self.bringup.params(i)) {
                        d.params = p;
                    }
                }
                if done? {
                    // Operational: PDOs flow from the next SYNC.
                    self.send_all(self.bringup.nmt(NmtCommand::Start));
                    self.bring_up_phase = BringUpPhase::Enabling { t0_ns };
                }
                Ok(false)
            }
            BringUpPhase::Enabling { t0_ns } => {
                // Enable sequence through the RPDO controlword, one step per cycle.
                let timeout = self.timing.bringup_timeout_ns;
                self.exchange(None);
                let now = self.now();
                let all_enabled =
                    self.drives.iter().take(self.n).flatten().all(|d| d.state == State402::OperationEnabled);
                if all_enabled && self.encoder.seen {
                    self.became_enabled();
                    // Seating first, then the ramp-in: 2 s for the ramp-in after whatever
                    // seating takes on this loop (a second on a 40 ms one).
                    let period_ns = self.schedule.period_ns();
                    let per_s = (1e9 / period_ns as f64) as u64;
                    let seating = crate::cycle::seat::Seat::duration_ns(period_ns) / period_ns.max(1) + 1;
                    self.bring_up_phase = BringUpPhase::RampIn { cycles_left: 2 * per_s + seating };
                    return Ok(false);
                }
                if let Some(d) = self.drives.iter().take(self.n).flatten().find(|d| d.state.is_fault()) {
                    let failure = bringup::Failure::InFault { emcy_code: d.last_emcy };
                    return Err(DeviceError { node: d.node.get(), failure }.into());
                }
                if let Some(e) = self.bad_tpdo_length() {
                    return Err(e.into());
                }
                if now.saturating_sub(t0_ns) > timeout {
                    return Err(RunError::BringUpTimeout(self.bring_up_progress()));
                }
                Ok(false)
            }
            BringUpPhase::RampIn { cycles_left } => {
                // Ramp the torque and the preload in before accepting moves.
                if self.axis_state != AxisState::Enabling || cycles_left == 0 {
                    self.bring_up_phase = BringUpPhase::Done;
                    if self.axis_state != AxisState::Enabled {
                        return Err(RunError::RampIn(self.axis_state));
                    }
                    return Ok(true);
                }
                self.run_cycle();
                self.bring_up_phase = BringUpPhase::RampIn { cycles_left: cycles_left - 1 };
                Ok(false)
            }
        }
    }

    /// A device whose TPDO did not fit the mapping the daemon expects (its own default mapping,
    /// or another one stored), found while enabling.
    fn bad_tpdo_length(&self) -> Option<DeviceError> {
        use bringup::Failure::PdoLength;
        if let Some(d) = self.drives.iter().take(self.n).flatten().find(|d| d.bad_tpdo_len.is_some()) {
            // At most 8 bytes.
            let failure = PdoLength { tpdo: d.tpdo_n, got: d.bad_tpdo_len.unwrap_or(0), need: d.tpdo.len as u8 };
            return Some(DeviceError { node: d.node.get(), failure });
        }
        let got = self.encoder.bad_tpdo_len?;
        let e = &self.encoder;
        Some(DeviceError { node: e.node.get(), failure: PdoLength { tpdo: e.tpdo_n, got, need: e.tpdo_len as u8 } })
    }

    /// A boot-up message, or a heartbeat other than operational, from a member while the axis
    /// runs: it came back in its defaults or stopped its PDOs; either way it no longer carries
    /// the axis as configured.
    pub(super) fn watch_nmt_state(&mut self, node: u8, state: NmtState) {
        if !self.running() || self.reconfiguring.is_some() || state == NmtState::Operational {
            return;
        }
        let Some(slot) = self.slot_of(node) else { return };
        self.needs_config[slot] = true;
        let member = if slot == ENCODER { Member::Encoder } else { Member::Drive(slot) };
        let code = if state == NmtState::BootUp { FaultCode::Rebooted } else { FaultCode::NotOperational };
        self.react(member, node, code);
    }

    /// One cycle of the re-configuration `fault_reset` started: the bring-up's SDO steps for the
    /// members being reset, then NMT start for them and the CiA 402 sequence.
    pub(super) fn reconfigure_step(&mut self) {
        let Some(which) = self.reconfiguring else { return };
        let now = self.now();
        let mut out = Outbox::default();
        let done = self.bringup.poll(now, &mut out);
        self.send_all(out);
        self.note_identities();
        match done {
            Ok(false) => {}
            Ok(true) => {
                self.reconfiguring = None;
                for (i, d) in self.drives.iter_mut().enumerate() {
                    if let (Some(d), Some(p)) = (d.as_mut(), self.bringup.params(i)) {
                        d.params = p;
                    }
                }
                let start = self.bringup.start_only(which);
                self.send_all(start);
                self.start_enabling();
            }
            Err(e) => {
                self.reconfiguring = None;
                self.last_configuration_error = Some(e);
                // Nothing was enabled again: the axis stays (or becomes) stopped.
                self.stop_all_again(e.node, FaultCode::ConfigurationFailed);
            }
        }
    }

    /// Why the last re-configuration after `fault_reset` failed.
    pub fn last_configuration_error(&self) -> Option<DeviceError> {
        self.last_configuration_error
    }

    pub(super) fn bring_up_progress(&self) -> Progress {
        let mut states = [State402::NotReadyToSwitchOn; MAX_DRIVES];
        for (s, d) in states.iter_mut().zip(&self.drives) {
            if let Some(d) = d {
                *s = d.state;
            }
        }
        self.bringup.progress(states, self.encoder.seen)
    }

    /// Let the bus and the co-simulation run for `cycles` periods without a control cycle
    /// (no SYNC, no heartbeat): what happens after the daemon stops.
    pub fn idle(&mut self, cycles: u64) {
        for _ in 0..cycles {
            let t = self.wait_next();
            self.sim.poll(t);
            self.collect(t, false);
        }
    }

    /// Run until `stop` is set, then shut down. Returns when the drives are disabled.
    pub fn run(&mut self, stop: &AtomicBool) {
        while !stop.load(Ordering::Relaxed) {
            self.run_cycle();
        }
        self.stop_and_disable();
        self.shutdown();
    }

    // ---- stopping ----

    /// A profiled stop, then the torque and preload ramped out, then disabled. Bounded: at
    /// most 3 s of stopping and 2 s of ramping.
    pub fn stop_and_disable(&mut self) {
        self.begin_stop();
        while !self.stop_step() {}
    }

    /// Start [`Runner::stop_and_disable`]; then call [`Runner::stop_step`] once a period.
    pub fn begin_stop(&mut self) {
        let per_s = (1e9 / self.schedule.period_ns() as f64) as u64;
        self.stop_phase = if self.running() && self.axis_state != AxisState::Disabling {
            self.handle_command(Command::Stop);
            StopPhase::Profile { cycles_left: 3 * per_s }
        } else {
            StopPhase::Disable
        };
    }

    /// One period of the stop [`Runner::begin_stop`] started: true when it is over (that call
    /// ran no period).
    pub fn stop_step(&mut self) -> bool {
        let per_s = (1e9 / self.schedule.period_ns() as f64) as u64;
        loop {
            match self.stop_phase {
                StopPhase::Idle => return true,
                StopPhase::Profile { cycles_left } => {
                    if cycles_left == 0 || self.ctl.profile().done() || !self.running() {
                        self.stop_phase = StopPhase::Disable;
                        continue;
                    }
                    self.run_cycle();
                    self.stop_phase = StopPhase::Profile { cycles_left: cycles_left - 1 };
                    return false;
                }
                StopPhase::Disable => {
                    self.handle_command(Command::Disable);
                    self.stop_phase = StopPhase::Ramp { cycles_left: 2 * per_s };
                }
                StopPhase::Ramp { cycles_left } => {
                    if cycles_left == 0 || !self.running() {
                        self.stop_phase = StopPhase::Idle;
                        return true;
                    }
                    self.run_cycle();
                    self.stop_phase = StopPhase::Ramp { cycles_left: cycles_left - 1 };
                    return false;
                }
            }
        }
    }

    /// Torque to zero, then Disable voltage until every drive reports Switch on disabled (or
    /// 200 cycles pass), heartbeat consumers off, NMT pre-operational.
    pub fn shutdown(&mut self) {
        self.begin_shutdown();
        while !self.shutdown_step() {}
    }

    /// Start [`Runner::shutdown`]; then call [`Runner::shutdown_step`] once a period.
    pub fn begin_shutdown(&mut self) {
        // (A shutdown that was itself cut short is taken as enabled: its drives may be.)
        let enabled = matches!(self.axis_state, AxisState::Enabled | AxisState::ShuttingDown);
        self.shutdown_phase = if enabled { ShutdownPhase::ZeroEnabled } else { ShutdownPhase::Lossless { enabled } };
    }

    /// One period of the shutdown [`Runner::begin_shutdown`] started: true when it is over
    /// (that call ran no period).
    pub fn shutdown_step(&mut self) -> bool {
        let zero = [0.0; MAX_DRIVES];
        loop {
            match self.shutdown_phase {
                ShutdownPhase::Idle => return true,
                ShutdownPhase::ZeroEnabled => {
                    // One cycle of zero torque while still enabled, so the torque falls before
                    // the bridge opens; then the first Disable voltage.
                    self.axis_state = AxisState::Enabled;
                    self.exchange(Some(&zero));
                    self.axis_state = AxisState::ShuttingDown;
                    self.shutdown_phase = ShutdownPhase::FirstDisable;
                    return false;
                }
                ShutdownPhase::FirstDisable => {
                    self.exchange(Some(&zero));
                    self.shutdown_phase = ShutdownPhase::Lossless { enabled: true };
                    return false;
                }
                ShutdownPhase::Lossless { enabled } => {
                    // Every drive has zero torque now (applied at the last SYNC, or it was never
                    // enabled): from here on the recording waits for the recorder rather than
                    // drop the end of the run (the disable, `drives_disabled`), which a starved
                    // recorder thread lost in the vcan tier's loaded VM. Blocking here costs no
                    // safety: a daemon that stops sending heartbeats has its drives disable
                    // themselves (0x1016, 0x6007).
                    if let Some(s) = self.sink.as_mut() {
                        s.set_lossless(true);
                    }
                    // The first of the waits was exchanged above when enabled.
                    self.shutdown_phase = ShutdownPhase::WaitOff { k: 0, skip_first: enabled };
                }
                ShutdownPhase::WaitOff { k, skip_first } => {
                    if k >= 200 {
                        self.shutdown_phase = ShutdownPhase::ConsumersOff;
                        continue;
                    }
                    let exchanged = !(skip_first && k == 0);
                    if exchanged {
                        self.exchange(Some(&zero));
                    }
                    let off = self.drives.iter().take(self.n).flatten().all(|d| {
                        matches!(d.state, State402::SwitchOnDisabled | State402::Fault | State402::ReadyToSwitchOn)
                    });
                    self.shutdown_phase =
                        if off { ShutdownPhase::ConsumersOff } else { ShutdownPhase::WaitOff { k: k + 1, skip_first } };
                    if exchanged {
                        return false;
                    }
                }
                ShutdownPhase::ConsumersOff => {
                    let now = self.now();
                    let off = self.bringup.heartbeat_consumers_off(now);
                    self.send_all(off);
                    self.tick();
                    self.shutdown_phase = ShutdownPhase::PreOperational;
                    return false;
                }
                ShutdownPhase::PreOperational => {
                    let nmt = self.bringup.nmt(NmtCommand::EnterPreOperational);
                    self.send_all(nmt);
                    self.tick();
                    if self.axis_state != AxisState::Faulted {
                        self.axis_state = AxisState::Disabled;
                    }
                    self.event(EventKind::DrivesDisabled);
                    self.publish(&crate::control::Outputs::default());
                    self.shutdown_phase = ShutdownPhase::Idle;
                    return false;
                }
            }
        }
    }
}
