//! The runner's public face: its builders, its getters, and the commands a caller gives it
//! directly (tests, replay, the calibration job) beside the command rings.

use super::*;

impl<B: CanBus, C: Clock, S: CoSim> Runner<B, C, S> {
    /// Use `table` for eps(y*) and the delta feed-forward of every move from now on (None:
    /// the configured constant eps, no feed-forward).
    pub fn set_calibration(&mut self, table: Option<crate::calibration_table::Table>) {
        self.calibration = table;
    }

    /// The table in force, if any.
    pub fn calibration(&self) -> Option<&crate::calibration_table::Table> {
        self.calibration.as_ref()
    }

    /// Put `table` in force and give back the one it replaces, so the caller can drop that off
    /// the control thread (a move: nothing is allocated or freed here).
    pub fn replace_calibration(
        &mut self,
        table: Option<crate::calibration_table::Table>,
    ) -> Option<crate::calibration_table::Table> {
        std::mem::replace(&mut self.calibration, table)
    }

    /// A move with these offsets instead of the table's (the calibration job's trial eps).
    pub fn set_target_with_offsets(&mut self, target_rad: f64, eps_rad: [f64; MAX_DRIVES], delta_rad: f64) -> bool {
        let ok = self.move_to(target_rad, 0.0, 0.0);
        if ok {
            self.ctl.set_offsets(eps_rad, delta_rad);
        }
        ok
    }

    /// A move under its own velocity and acceleration limits with these offsets instead of the
    /// table's (identification's sweeps at a chosen speed and preload).
    pub fn set_target_limited_with_offsets(
        &mut self,
        target_rad: f64,
        velocity_rad_s: f64,
        accel_rad_s2: f64,
        eps_rad: [f64; MAX_DRIVES],
    ) -> bool {
        let ok = self.move_to(target_rad, velocity_rad_s, accel_rad_s2);
        if ok {
            self.ctl.set_offsets(eps_rad, 0.0);
        }
        ok
    }

    /// One count of drive `i`'s encoder, output-referred (rad; what the drive said at bring-up),
    /// or None for a drive the axis does not have.
    pub fn actuator_count_rad(&self, i: usize) -> Option<f64> {
        self.drives.get(i).copied().flatten().filter(|_| i < self.n).map(|d| d.params.rad_per_count)
    }

    /// Apply `cmd` now, as if it had come through the command ring (the daemon's calibration
    /// job switches the mode and stops the axis this way).
    pub fn command(&mut self, cmd: Command) {
        self.handle_command(cmd);
    }

    /// Record every frame and cycle into `sink`.
    pub fn with_recorder(mut self, sink: RecordSink) -> Self {
        self.sink = Some(sink);
        self
    }

    /// Publish the status into `status` every cycle.
    pub fn with_status(mut self, status: triple_buffer::Input<StatusSnapshot>) -> Self {
        self.publisher = Publisher::new(status);
        self
    }

    /// Also take commands from `reloads` (the daemon's SIGHUP handler).
    pub fn with_reloads(mut self, reloads: rtrb::Consumer<Command>) -> Self {
        self.reloads = Some(reloads);
        self
    }

    /// Take commands from `commands`.
    /// The daemon's heartbeat is the group's (one per bus, `cycle::group`), not this runner's.
    pub(crate) fn leave_heartbeat_to_group(&mut self) {
        self.timing.heartbeat_ns = 0;
    }

    /// Frames are recorded by the group this runner is in, not by it (`cycle::group`).
    pub(crate) fn leave_frames_to_group(&mut self) {
        self.record_frames = false;
    }

    pub fn with_commands(mut self, commands: rtrb::Consumer<Command>) -> Self {
        self.commands = Some(commands);
        self
    }

    pub fn sim(&self) -> &S {
        &self.sim
    }

    pub fn sim_mut(&mut self) -> &mut S {
        &mut self.sim
    }

    pub fn controller(&self) -> &Controller {
        &self.ctl
    }

    pub fn axis_state(&self) -> AxisState {
        self.axis_state
    }

    pub fn last_fault(&self) -> Option<(u8, FaultCode)> {
        self.last_fault
    }

    pub fn cycle(&self) -> u64 {
        self.cycle
    }

    pub fn output_position_rad(&self) -> f64 {
        self.encoder.position_rad
    }

    /// The cycle period, ns.
    pub fn period_ns(&self) -> u64 {
        self.schedule.period_ns()
    }

    /// Wake-up lateness of every cycle since start (real-time clock only).
    pub fn lateness(&self) -> &LatenessHistogram {
        &self.counters.lateness
    }

    /// Loop timing, last and worst, and the next deadline.
    pub fn timing(&self) -> TimingSnapshot {
        self.counters.timing(self.schedule.next_ns())
    }

    /// TPDOs missing from their cycle's window, and TPDOs taken late (the previous SYNC's),
    /// since start.
    pub fn frame_losses(&self) -> (u64, u64) {
        (self.counters.missed_total, self.counters.late_total)
    }

    /// Frames that matched no device of the axis.
    pub fn unexpected_frames(&self) -> u64 {
        self.counters.unexpected_frames
    }

    /// Frames the bus dropped from the receive queue before this runner read them, as last
    /// seen, and receives that failed with an error other than bus-off (both as in the status).
    pub fn rx_losses(&self) -> (u64, u64) {
        (self.counters.rx_dropped, self.counters.rx_errors)
    }

    /// Set a new target directly (tests; the daemon uses the command ring).
    /// Recorded as a `move` command, like one from the ring.
    pub fn set_target(&mut self, target_rad: f64) -> bool {
        let t_ns = self.now();
        self.record(Record::Command(CommandRecord { t_ns, command: Command::move_to(target_rad) }));
        self.move_to(target_rad, 0.0, 0.0)
    }

    pub(super) fn move_to(&mut self, target_rad: f64, v: f64, a: f64) -> bool {
        if !self.axis_state.accepts_moves() {
            return false;
        }
        let ok = self.ctl.set_target_limited(target_rad, v, a);
        if ok {
            match self.calibration.as_ref().and_then(|t| t.offsets(target_rad, self.encoder.position_rad)) {
                Some(o) => self.ctl.set_offsets(o.eps_rad, o.delta_rad),
                None => self.ctl.clear_offsets(),
            }
            self.event(EventKind::MoveAccepted { target_rad });
        }
        ok
    }

    /// True once the profile is done and the output has stayed within the in-position
    /// tolerance for IN_POSITION_SETTLE_NS (so a hunting axis does not report arrival on a
    /// single lucky cycle).
    pub fn in_position(&self) -> bool {
        u64::from(self.in_tolerance_cycles) * self.schedule.period_ns() >= IN_POSITION_SETTLE_NS
    }

    pub(super) fn within_tolerance(&self) -> bool {
        let p = self.ctl.profile();
        p.done() && (self.encoder.position_rad - p.target_rad).abs() <= self.timing.in_position_rad
    }

    /// Take a command now, outside a cycle (replay puts back the ones a run took after its
    /// last cycle, just before its shutdown).
    pub fn apply_command(&mut self, cmd: Command) {
        self.handle_command(cmd);
    }

    /// Give the record sink back (so the caller can finish the recording).
    pub fn take_recorder(&mut self) -> Option<RecordSink> {
        self.sink.take()
    }

    /// Abandon the runner without its shutdown path (tests of a dead daemon).
    pub fn abandon(self) -> S {
        self.sim
    }

    /// Drive state of each drive, as last reported.
    pub fn drive_states(&self) -> impl Iterator<Item = State402> + '_ {
        self.drives.iter().take(self.n).flatten().map(|d| d.state)
    }
}
