//! The cycle runner: one control thread owns the bus, the clock and the control law.
//!
//! One cycle (period T): wake at the absolute deadline, send SYNC, let an in-process emulator
//! run (if any), collect the TPDOs until all have come or the receive window closes, take new
//! commands, supervise, run the control law, send one RPDO per drive, then hand the cycle's
//! frames and state to the recorder and the API through bounded lock-free queues. Nothing here
//! allocates, blocks on another thread or formats text once the axis is running.
//!
//! Bring-up: SDO checks and settings per device (device type, CST support, rated torque,
//! encoder resolution, mode 10, heartbeat consumer 0x1016 for the daemon's heartbeat, abort
//! connection option 0x6007), NMT start, then the CiA 402 enable sequence on the RPDO
//! controlword. Shutdown: torque to zero, Disable voltage until every drive reports Switch on
//! disabled, consumer off, NMT pre-operational. On any fault: stop all, torque off.

use std::sync::atomic::{AtomicBool, Ordering};

use tandem_drivers::cia301::{self, CobKind, NmtCommand, NmtState, SdoClient, SdoError, SdoRequest, SdoResponse, od};
use tandem_drivers::cia402::{self, Controlword, DriveRpdo, DriveTpdo, State402, Statusword};
use tandem_drivers::cia406::{self, EncoderTpdo};
use tandem_drivers::units::{NodeId, PerMille};
use tandem_drivers::{BusError, CanBus, Frame, Received};

use crate::clock::Clock;
use crate::config::Config;
use crate::control::{Controller, Inputs};
use crate::recorder::RecordSink;
use crate::telemetry::{
    AxisState, Command, CycleRecord, Direction, DriveCycle, DriveStatus, Event, EventKind, FaultCode, FrameRecord,
    Health, LatenessHistogram, MAX_DRIVES, Mode, Policy, Record, StatusSnapshot, TimingSnapshot,
};
use crate::telemetry::{CommandRecord, RecordingStatus, SendError, SendFailure};

/// Something that runs alongside the bus in the control thread: the embedded emulator.
pub trait CoSim {
    /// Let the co-simulation catch up to `now_ns` and answer what is on the bus.
    fn poll(&mut self, now_ns: u64);
}

/// No co-simulation (hardware).
#[derive(Debug, Default)]
pub struct NoSim;

impl CoSim for NoSim {
    fn poll(&mut self, _now_ns: u64) {}
}

/// Why the runner could not start or had to stop.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RunError {
    #[error("bring-up: node {node}: {message}")]
    BringUp { node: u8, message: String },
    #[error("bring-up timed out: {0}")]
    BringUpTimeout(String),
    #[error("bus: {0}")]
    Bus(#[from] BusError),
    #[error("bad node id in config: {0}")]
    Node(u8),
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Step {
    DeviceType,
    SupportedModes,
    RatedTorque,
    EncoderIncrements,
    EncoderRevolutions,
    WriteMode,
    ReadMode,
    WriteConsumer,
    WriteAbortOption,
    Done,
}

const DRIVE_STEPS: [Step; 10] = [
    Step::DeviceType,
    Step::SupportedModes,
    Step::RatedTorque,
    Step::EncoderIncrements,
    Step::EncoderRevolutions,
    Step::WriteMode,
    Step::ReadMode,
    Step::WriteConsumer,
    Step::WriteAbortOption,
    Step::Done,
];

#[derive(Debug, Clone, Copy)]
struct DriveSlot {
    node: NodeId,
    gear_ratio: f64,
    rated_torque_mnm: u32,
    encoder_increments: u32,
    encoder_revolutions: u32,
    rad_per_count: f64,
    state: State402,
    position_rad: f64,
    torque_actual_nm: f64,
    torque_cmd_nm: f64,
    /// The TPDO answering this cycle's SYNC came in its window.
    fresh: bool,
    /// The TPDO answering the previous SYNC came after its window (queued when this cycle began).
    late: bool,
    missed_in_row: u32,
    late_in_row: u32,
    last_emcy: Option<u16>,
    step: usize,
}

#[derive(Debug, Clone, Copy)]
struct EncoderSlot {
    node: NodeId,
    counts_per_rev: u32,
    position_rad: f64,
    fresh: bool,
    late: bool,
    seen: bool,
    missed_in_row: u32,
    late_in_row: u32,
}

/// Settings the runner takes from the config.
#[derive(Debug, Clone, Copy)]
struct Timing {
    period_ns: u64,
    window_ns: u64,
    heartbeat_ns: u64,
    missed_limit: u32,
    /// Deadlines skipped in a row that fault the axis (`ControlStalled`).
    stall_limit: u32,
    /// Output speed that faults the axis (`Overspeed`), rad/s.
    overspeed_rad_s: f64,
    consumer_timeout_ms: u16,
    abort_option: i16,
    bringup_timeout_ns: u64,
    in_position_rad: f64,
    master: NodeId,
    policy: Policy,
    /// Fraction of a ramp done per cycle (1 = no ramp).
    ramp_step: f64,
    following_limit_rad: f64,
    encoder_mismatch_limit_rad: f64,
    torque_difference_limit_nm: f64,
    device_hb_timeout_ns: u64,
}

/// How long the output must stay within tolerance before the axis reports in position.
const IN_POSITION_SETTLE_NS: u64 = 50_000_000;

/// Most cycles the torque slew limit stays on after a ramp, waiting for the law's torque.
const SLEW_GRACE_CYCLES: u32 = 20;

/// A device whose TPDO comes after the window this many cycles in a row gets a `late_frames`
/// event (once a streak): the law is running on samples a cycle old, the window is too short.
/// Lateness alone never faults the axis; a TPDO that does not come at all does (`missed_limit`).
pub const LATE_ALARM_CYCLES: u32 = 50;

/// A transition in progress.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Ramp {
    None,
    /// Torque and preload ramp in after enable.
    In,
    /// Torque and preload ramp out before disable.
    Out,
    /// Preload ramps out, then the law switches to `single`.
    ToSingle,
    /// The law switched to a preload mode; the preload ramps in.
    PreloadIn,
}

/// The control thread's state.
pub struct Runner<B: CanBus, C: Clock, S: CoSim> {
    bus: B,
    clock: C,
    sim: S,
    ctl: Controller,
    timing: Timing,
    drives: [Option<DriveSlot>; MAX_DRIVES],
    n: usize,
    encoder: EncoderSlot,
    sdo: [Option<SdoClient>; MAX_DRIVES + 1],
    sdo_results: [Option<Result<SdoResponse, SdoError>>; MAX_DRIVES + 1],
    sink: Option<RecordSink>,
    status: Option<triple_buffer::Input<StatusSnapshot>>,
    commands: Option<rtrb::Consumer<Command>>,
    /// A second command ring, for the daemon's own reloads (SIGHUP) beside the API's.
    reloads: Option<rtrb::Consumer<Command>>,
    cycle: u64,
    t_next_ns: u64,
    next_heartbeat_ns: u64,
    axis_state: AxisState,
    last_fault: Option<(u8, FaultCode)>,
    missed_total: u64,
    /// TPDOs that came after their cycle's window (taken at the start of the next cycle).
    late_total: u64,
    late_this_cycle: u32,
    /// `handle` is taking the frames queued before this cycle's SYNC: TPDOs among them are late.
    taking_late: bool,
    unexpected_frames: u64,
    tx_errors: u64,
    last_wake_late_ns: u64,
    /// Deadlines this cycle's late wake-up skipped (it serves one, the ones after it that had
    /// also passed are not run).
    skipped_this_cycle: u32,
    /// Deadlines skipped by consecutive late cycles: the drives got no new RPDO for as long.
    skipped_in_row: u32,
    /// The deadline this cycle serves and the one before it (a late TPDO was sampled at the
    /// previous SYNC).
    deadline_ns: u64,
    prev_deadline_ns: u64,
    /// The last output-encoder sample the speed supervision took: (position, sampled at).
    speed_sample: Option<(f64, u64)>,
    /// Configured mode (what enable and reset return to).
    mode: Mode,
    /// Drives carrying the axis; a lost drive is inactive and has its torque off.
    active: [bool; MAX_DRIVES],
    lost: [bool; MAX_DRIVES],
    encoder_lost: bool,
    last_cw: [u16; MAX_DRIVES],
    last_cmd_nm: [f64; MAX_DRIVES],
    torque_limit_nm: [f64; MAX_DRIVES],
    /// R / (gear * kt)^2: copper loss per output torque squared, W/(N m)^2.
    loss_coeff: [f64; MAX_DRIVES],
    torque_scale: f64,
    ramp: Ramp,
    /// The torque slew limit is on (during and right after transitions).
    slew: bool,
    /// In `Enabling`: the drives are still being stepped through CiA 402 (false once they are
    /// all in Operation enabled and the torque ramps in).
    enabling_drives: bool,
    /// Cycles the slew limit may still stay on after its ramp ended.
    slew_grace: u32,
    /// Offset left when a slew limit ends, fading to zero (bumpless release).
    transfer_nm: [f64; MAX_DRIVES],
    /// eps(y*) and delta(y*) tables, if the axis is calibrated.
    calibration: Option<crate::calibration_table::Table>,
    timing_now: TimingSnapshot,
    lateness: LatenessHistogram,
    /// Consecutive cycles with the output within the in-position tolerance.
    in_tolerance_cycles: u32,
    enable_started_ns: u64,
    last_hb_ns: [u64; MAX_DRIVES + 1],
    health: Health,
    crossing_sign: [i8; MAX_DRIVES],
    torque_alarm: bool,
    tx_failed_this_cycle: bool,
    tx_full_in_row: u32,
    tx_full_total: u64,
    last_error_class: u32,
}

impl<B: CanBus, C: Clock, S: CoSim> std::fmt::Debug for Runner<B, C, S> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Runner").field("cycle", &self.cycle).field("axis_state", &self.axis_state).finish()
    }
}

fn node(id: u8) -> Result<NodeId, RunError> {
    NodeId::new(id).map_err(|_| RunError::Node(id))
}

impl<B: CanBus, C: Clock, S: CoSim> Runner<B, C, S> {
    pub fn new(cfg: &Config, bus: B, clock: C, sim: S) -> Result<Self, RunError> {
        let mut drives = [None; MAX_DRIVES];
        for (i, d) in cfg.axis.drives.iter().enumerate().take(MAX_DRIVES) {
            drives[i] = Some(DriveSlot {
                node: node(d.node_id)?,
                gear_ratio: d.gear_ratio,
                rated_torque_mnm: 0,
                encoder_increments: 0,
                encoder_revolutions: 1,
                rad_per_count: 0.0,
                state: State402::NotReadyToSwitchOn,
                position_rad: 0.0,
                torque_actual_nm: 0.0,
                torque_cmd_nm: 0.0,
                fresh: false,
                late: false,
                missed_in_row: 0,
                late_in_row: 0,
                last_emcy: None,
                step: 0,
            });
        }
        let n = cfg.axis.drives.len().min(MAX_DRIVES);
        let mut sdo: [Option<SdoClient>; MAX_DRIVES + 1] = std::array::from_fn(|_| None);
        for (i, d) in drives.iter().enumerate().take(n) {
            if let Some(d) = d {
                sdo[i] = Some(SdoClient::new(d.node));
            }
        }
        let enc_node = node(cfg.axis.output_encoder.node_id)?;
        sdo[MAX_DRIVES] = Some(SdoClient::new(enc_node));
        let s = &cfg.supervision;
        let timing = Timing {
            period_ns: cfg.daemon.period_ns,
            window_ns: s.receive_window_ns,
            heartbeat_ns: u64::from(cfg.daemon.heartbeat_ms) * 1_000_000,
            missed_limit: s.missed_cycles_limit,
            stall_limit: s.stall_limit_cycles,
            overspeed_rad_s: s.overspeed_limit_rad_s,
            consumer_timeout_ms: s.drive_heartbeat_timeout_ms,
            abort_option: s.abort_connection_option,
            bringup_timeout_ns: s.bringup_timeout_ns,
            in_position_rad: f64::from(cfg.axis.in_position_counts) * cfg.output_count_rad(),
            master: node(cfg.daemon.node_id)?,
            policy: s.policy,
            ramp_step: if s.preload_ramp_ns == 0 {
                1.0
            } else {
                (cfg.daemon.period_ns as f64 / s.preload_ramp_ns as f64).min(1.0)
            },
            following_limit_rad: s.following_error_limit_rad,
            encoder_mismatch_limit_rad: s.encoder_mismatch_limit_rad,
            torque_difference_limit_nm: s.torque_difference_limit_nm,
            device_hb_timeout_ns: s.device_heartbeat_timeout_ns,
        };
        let mut torque_limit_nm = [0.0; MAX_DRIVES];
        let mut loss_coeff = [0.0; MAX_DRIVES];
        let mut active = [false; MAX_DRIVES];
        for (i, d) in cfg.axis.drives.iter().enumerate().take(MAX_DRIVES) {
            torque_limit_nm[i] = d.torque_limit_nm;
            loss_coeff[i] = d.motor_resistance_ohm / (d.gear_ratio * d.motor_torque_constant_nm_per_a).powi(2);
            active[i] = true;
        }
        let start = clock.now_ns();
        Ok(Self {
            bus,
            clock,
            sim,
            ctl: Controller::new(cfg.control, 0.0),
            timing,
            drives,
            n,
            encoder: EncoderSlot {
                node: enc_node,
                counts_per_rev: cfg.axis.output_encoder.counts_per_rev,
                position_rad: 0.0,
                fresh: false,
                late: false,
                seen: false,
                missed_in_row: 0,
                late_in_row: 0,
            },
            sdo,
            sdo_results: std::array::from_fn(|_| None),
            sink: None,
            status: None,
            commands: None,
            reloads: None,
            cycle: 0,
            t_next_ns: start,
            next_heartbeat_ns: start,
            axis_state: AxisState::Starting,
            last_fault: None,
            missed_total: 0,
            late_total: 0,
            late_this_cycle: 0,
            taking_late: false,
            unexpected_frames: 0,
            tx_errors: 0,
            last_wake_late_ns: 0,
            skipped_this_cycle: 0,
            skipped_in_row: 0,
            deadline_ns: start,
            prev_deadline_ns: start,
            speed_sample: None,
            mode: cfg.axis.mode,
            active,
            lost: [false; MAX_DRIVES],
            encoder_lost: false,
            last_cw: [0; MAX_DRIVES],
            last_cmd_nm: [0.0; MAX_DRIVES],
            torque_limit_nm,
            loss_coeff,
            torque_scale: 0.0,
            ramp: Ramp::None,
            slew: false,
            enabling_drives: false,
            slew_grace: 0,
            transfer_nm: [0.0; MAX_DRIVES],
            calibration: None,
            timing_now: TimingSnapshot::default(),
            lateness: LatenessHistogram::default(),
            in_tolerance_cycles: 0,
            enable_started_ns: 0,
            last_hb_ns: [start; MAX_DRIVES + 1],
            health: Health::default(),
            crossing_sign: [0; MAX_DRIVES],
            torque_alarm: false,
            tx_failed_this_cycle: false,
            tx_full_in_row: 0,
            tx_full_total: 0,
            last_error_class: 0,
        })
    }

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
        self.status = Some(status);
        self
    }

    /// Also take commands from `reloads` (the daemon's SIGHUP handler).
    pub fn with_reloads(mut self, reloads: rtrb::Consumer<Command>) -> Self {
        self.reloads = Some(reloads);
        self
    }

    /// Take commands from `commands`.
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
        self.timing.period_ns
    }

    /// Wake-up lateness of every cycle since start (real-time clock only).
    pub fn lateness(&self) -> &LatenessHistogram {
        &self.lateness
    }

    /// Loop timing, last and worst.
    pub fn timing(&self) -> TimingSnapshot {
        self.timing_now
    }

    /// Frames that matched no device of the axis.
    pub fn unexpected_frames(&self) -> u64 {
        self.unexpected_frames
    }

    /// Set a new target directly (tests; the daemon uses the command ring).
    /// Recorded as a `move` command, like one from the ring.
    pub fn set_target(&mut self, target_rad: f64) -> bool {
        let t_ns = self.now();
        self.record(Record::Command(CommandRecord { t_ns, command: Command::move_to(target_rad) }));
        self.move_to(target_rad, 0.0, 0.0)
    }

    fn move_to(&mut self, target_rad: f64, v: f64, a: f64) -> bool {
        if !self.axis_state.accepts_moves() {
            return false;
        }
        let ok = self.ctl.set_target_limited(target_rad, v, a);
        if ok {
            match self.calibration.as_ref().and_then(|t| t.offsets(target_rad, self.encoder.position_rad)) {
                Some(o) => self.ctl.set_offsets(o.eps_rad, o.delta_rad),
                None => self.ctl.clear_offsets(),
            }
        }
        if ok {
            self.event(EventKind::MoveAccepted { target_rad });
        }
        ok
    }

    /// True once the profile is done and the output is within the in-position tolerance.
    /// True once the profile is done and the output has stayed within the in-position
    /// tolerance for IN_POSITION_SETTLE_NS (so a hunting axis does not report arrival on a
    /// single lucky cycle).
    pub fn in_position(&self) -> bool {
        u64::from(self.in_tolerance_cycles) * self.timing.period_ns >= IN_POSITION_SETTLE_NS
    }

    fn within_tolerance(&self) -> bool {
        let p = self.ctl.profile();
        p.done() && (self.encoder.position_rad - p.target_rad).abs() <= self.timing.in_position_rad
    }

    fn now(&self) -> u64 {
        self.clock.now_ns()
    }

    fn record(&mut self, r: Record) {
        if let Some(s) = self.sink.as_mut() {
            s.push(r);
        }
    }

    fn event(&mut self, kind: EventKind) {
        let t_ns = self.now();
        self.record(Record::Event(Event { t_ns, kind }));
    }

    fn send(&mut self, frame: Frame) {
        let t_ns = self.now();
        let failed = |error| Record::SendFailed(SendFailure { t_ns, frame, error });
        match self.bus.send(&frame) {
            Ok(()) => {
                self.record(Record::Frame(FrameRecord { t_ns, direction: Direction::Tx, frame, kernel_ts_ns: None }))
            }
            Err(BusError::BusOff) => {
                self.record(failed(SendError::BusOff));
                self.tx_errors += 1;
                self.fault(0, FaultCode::BusOff);
            }
            Err(BusError::TxQueueFull(_)) => {
                self.record(failed(SendError::TxQueueFull));
                self.tx_errors += 1;
                self.tx_full_total += 1;
                self.tx_failed_this_cycle = true;
            }
            Err(_) => {
                self.record(failed(SendError::Other));
                self.tx_errors += 1;
            }
        }
    }

    fn send_heartbeat_if_due(&mut self) {
        let now = self.now();
        if self.timing.heartbeat_ns > 0 && now >= self.next_heartbeat_ns {
            self.next_heartbeat_ns = now + self.timing.heartbeat_ns;
            let state =
                if self.axis_state == AxisState::Starting { NmtState::PreOperational } else { NmtState::Operational };
            self.send(cia301::encode_heartbeat(self.timing.master, state));
        }
    }

    /// Wait for the next period boundary, catching up if the thread overran.
    fn wait_next(&mut self) -> u64 {
        let t = self.t_next_ns;
        self.clock.wait_until(t);
        let now = self.now();
        self.last_wake_late_ns = now.saturating_sub(t);
        self.t_next_ns = t + self.timing.period_ns;
        // Woke a whole period or more late: this cycle serves deadline `t`, and the `behind`
        // deadlines after it that have passed too are skipped (never run in a burst), each one
        // counted: the drives saw no SYNC and no RPDO for them.
        let behind = (now - t.min(now)) / self.timing.period_ns;
        if behind > 0 {
            self.timing_now.overruns += 1;
            self.timing_now.skipped_deadlines += behind;
            self.t_next_ns = t + (behind + 1) * self.timing.period_ns;
        }
        self.skipped_this_cycle = u32::try_from(behind).unwrap_or(u32::MAX);
        self.skipped_in_row = if behind > 0 { self.skipped_in_row.saturating_add(self.skipped_this_cycle) } else { 0 };
        t
    }

    /// Take everything the bus has until all TPDOs of this cycle came or `deadline` passed.
    fn collect(&mut self, deadline: u64, want_tpdos: bool) {
        loop {
            if want_tpdos && self.all_fresh() {
                // Drain what is already queued (SDO replies, heartbeats) without waiting.
                match self.bus.recv(0) {
                    Ok(Some(rx)) => self.handle(rx),
                    _ => return,
                }
                continue;
            }
            match self.bus.recv(deadline) {
                Ok(Some(rx)) => self.handle(rx),
                Ok(None) => return,
                Err(BusError::BusOff) => {
                    self.fault(0, FaultCode::BusOff);
                    return;
                }
                Err(_) => return,
            }
        }
    }

    /// Frames already queued before this cycle's SYNC cannot answer it: TPDOs among them are the
    /// previous cycle's, late. Taking them first updates the measurements (a sample one cycle old
    /// beats one two cycles old) without making them this cycle's fresh samples, and keeps them
    /// from satisfying this cycle's wait: otherwise the RPDOs go out before this cycle's TPDOs are
    /// in, overtake the lower-priority ones on the wire and make them late again, every cycle.
    fn take_late(&mut self) {
        self.late_this_cycle = 0;
        self.taking_late = true;
        // An error (bus-off) is left to the SYNC's send and `collect`, which report it as before.
        while let Ok(Some(rx)) = self.bus.recv(0) {
            self.handle(rx);
        }
        self.taking_late = false;
        self.late_total += u64::from(self.late_this_cycle);
    }

    fn all_fresh(&self) -> bool {
        self.encoder.fresh && self.drives.iter().take(self.n).flatten().all(|d| d.fresh)
    }

    fn handle(&mut self, rx: Received) {
        let t_ns = self.now();
        let frame = rx.frame;
        self.record(Record::Frame(FrameRecord {
            t_ns,
            direction: Direction::Rx,
            frame,
            kernel_ts_ns: rx.timestamp_ns,
        }));
        if frame.is_error() {
            self.on_error_frame(frame.raw_id());
            return;
        }
        let Some(id) = frame.standard_id() else {
            self.unexpected_frames += 1;
            return;
        };
        let payload = frame.payload();
        let late = self.taking_late;
        match cia301::classify(id) {
            CobKind::Tpdo { n: 1, node } => {
                if let Some(d) = self.drives.iter_mut().take(self.n).flatten().find(|d| d.node.get() == node) {
                    if let Ok(t) = DriveTpdo::decode(payload) {
                        d.state = Statusword(t.statusword).state().unwrap_or(d.state);
                        d.position_rad = f64::from(t.position.0) * d.rad_per_count;
                        d.torque_actual_nm = t.torque.to_nm(d.rated_torque_mnm) * d.gear_ratio;
                        if late {
                            d.late = true;
                            self.late_this_cycle += 1;
                        } else {
                            d.fresh = true;
                        }
                    } else {
                        self.unexpected_frames += 1;
                    }
                } else {
                    self.unexpected_frames += 1;
                }
            }
            CobKind::Tpdo { n: 2, node } if node == self.encoder.node.get() => match EncoderTpdo::decode(payload) {
                Ok(e) => {
                    let cpr = self.encoder.counts_per_rev;
                    // Centre of the count: unbiased against the true angle.
                    let count = std::f64::consts::TAU / f64::from(cpr);
                    self.encoder.position_rad = cia406::counts_to_rad(e.position, cpr) + 0.5 * count;
                    if late {
                        self.encoder.late = true;
                        self.late_this_cycle += 1;
                    } else {
                        self.encoder.fresh = true;
                    }
                    self.encoder.seen = true;
                }
                Err(_) => self.unexpected_frames += 1,
            },
            CobKind::Emcy(node) if self.is_our_node(node) => match cia301::decode_emcy(payload) {
                Ok(e) => {
                    if let Some(d) = self.drives.iter_mut().take(self.n).flatten().find(|d| d.node.get() == node)
                        && !e.is_reset()
                    {
                        d.last_emcy = Some(e.code);
                    }
                    self.event(EventKind::Emcy { node_id: node, code: e.code, register: e.register });
                }
                Err(_) => self.unexpected_frames += 1,
            },
            CobKind::SdoTx(node) if self.is_our_node(node) => self.sdo_reply(node, &frame),
            CobKind::Heartbeat(node) if self.is_our_node(node) => {
                if cia301::decode_heartbeat(payload).is_ok() {
                    let now = self.now();
                    if let Some(i) = self.slot_of(node) {
                        self.last_hb_ns[i] = now;
                    }
                } else {
                    self.unexpected_frames += 1;
                }
            }
            _ => self.unexpected_frames += 1,
        }
    }

    fn sdo_reply(&mut self, node: u8, frame: &Frame) {
        let slot = self.sdo.iter().position(|c| c.as_ref().is_some_and(|c| c.node().get() == node));
        if let Some(slot) = slot
            && let Some(result) = self.sdo[slot].as_mut().and_then(|c| c.on_frame(frame))
        {
            self.sdo_results[slot] = Some(result);
        }
    }

    /// One bring-up tick: wait a period, heartbeat, let the emulator run, take the replies.
    fn tick(&mut self) {
        let t = self.wait_next();
        self.send_heartbeat_if_due();
        self.sim.poll(t);
        self.collect(t, false);
    }

    fn drive_request(&self, i: usize, step: Step) -> Option<SdoRequest> {
        let master = self.timing.master.get();
        Some(match step {
            Step::DeviceType => SdoRequest::Upload { index: od::DEVICE_TYPE, sub: 0 },
            Step::SupportedModes => SdoRequest::Upload { index: od::SUPPORTED_MODES, sub: 0 },
            Step::RatedTorque => SdoRequest::Upload { index: od::RATED_TORQUE, sub: 0 },
            Step::EncoderIncrements => SdoRequest::Upload { index: od::POSITION_ENCODER_RESOLUTION, sub: 1 },
            Step::EncoderRevolutions => SdoRequest::Upload { index: od::POSITION_ENCODER_RESOLUTION, sub: 2 },
            Step::WriteMode => SdoRequest::download_i8(od::MODES_OF_OPERATION, 0, cia402::MODE_CST),
            Step::ReadMode => SdoRequest::Upload { index: od::MODES_DISPLAY, sub: 0 },
            Step::WriteConsumer => SdoRequest::download_u32(
                od::HEARTBEAT_CONSUMER,
                1,
                od::heartbeat_consumer_entry(master, self.timing.consumer_timeout_ms),
            ),
            Step::WriteAbortOption => SdoRequest::download_i16(od::ABORT_CONNECTION, 0, self.timing.abort_option),
            Step::Done => {
                let _ = i;
                return None;
            }
        })
    }

    /// Check one SDO reply of the bring-up and keep what it says. Errors name the object.
    fn accept(&mut self, i: usize, step: Step, r: SdoResponse) -> Result<(), RunError> {
        let Some(d) = self.drives[i].as_mut() else { return Ok(()) };
        let node = d.node.get();
        let fail = |message: String| RunError::BringUp { node, message };
        let v = r.value_u32();
        match step {
            Step::DeviceType => {
                if v & 0xFFFF != 402 {
                    return Err(fail(format!("device type 0x{v:08X} is not a CiA 402 drive")));
                }
            }
            Step::SupportedModes => {
                if v & cia402::SUPPORTED_MODES_CST == 0 {
                    return Err(fail(format!("supported modes 0x{v:08X} lack cyclic synchronous torque")));
                }
            }
            Step::RatedTorque => {
                if v == 0 {
                    return Err(fail("rated torque 0x6076 is 0".into()));
                }
                d.rated_torque_mnm = v;
            }
            Step::EncoderIncrements => {
                if v == 0 {
                    return Err(fail("encoder increments 0x608F:1 is 0".into()));
                }
                d.encoder_increments = v;
            }
            Step::EncoderRevolutions => {
                d.encoder_revolutions = v.max(1);
                d.rad_per_count = std::f64::consts::TAU * f64::from(d.encoder_revolutions)
                    / (f64::from(d.encoder_increments) * d.gear_ratio);
            }
            Step::ReadMode => {
                if v as u8 as i8 != cia402::MODE_CST {
                    return Err(fail(format!("mode display 0x6061 = {} after writing 10 (CST)", v as u8 as i8)));
                }
            }
            Step::WriteMode | Step::WriteConsumer | Step::WriteAbortOption | Step::Done => {}
        }
        Ok(())
    }

    /// SDO configuration, NMT start and the CiA 402 enable sequence. On error, the caller
    /// must run [`Runner::shutdown`] (torque off).
    pub fn bring_up(&mut self) -> Result<(), RunError> {
        let t0 = self.now();
        let timeout = self.timing.bringup_timeout_ns;
        self.t_next_ns = t0;
        // Put everything in pre-operational first, so PDOs stop while we configure.
        for i in 0..self.n {
            if let Some(d) = self.drives[i] {
                self.send(cia301::encode_nmt(NmtCommand::EnterPreOperational, Some(d.node)));
            }
        }
        self.send(cia301::encode_nmt(NmtCommand::EnterPreOperational, Some(self.encoder.node)));
        let mut encoder_checked = false;
        loop {
            self.tick();
            let now = self.now();
            if now.saturating_sub(t0) > timeout {
                return Err(RunError::BringUpTimeout(self.bring_up_progress()));
            }
            let mut all_done = true;
            for i in 0..self.n {
                let Some(d) = self.drives[i] else { continue };
                let step = DRIVE_STEPS[d.step.min(DRIVE_STEPS.len() - 1)];
                if step == Step::Done {
                    continue;
                }
                all_done = false;
                if let Some(result) = self.sdo_results[i].take() {
                    match result {
                        Ok(r) => {
                            self.accept(i, step, r)?;
                            if let Some(d) = self.drives[i].as_mut() {
                                d.step += 1;
                            }
                        }
                        Err(e) => return Err(RunError::BringUp { node: d.node.get(), message: e.to_string() }),
                    }
                }
                let busy = self.sdo[i].as_ref().is_some_and(SdoClient::is_busy);
                if let Some(err) = self.sdo[i].as_mut().and_then(|c| c.poll_timeout(now)) {
                    return Err(RunError::BringUp { node: d.node.get(), message: err.to_string() });
                }
                let step = self.drives[i].map_or(Step::Done, |d| DRIVE_STEPS[d.step.min(DRIVE_STEPS.len() - 1)]);
                if !busy
                    && self.sdo_results[i].is_none()
                    && let Some(req) = self.drive_request(i, step)
                    && let Some(f) = self.sdo[i].as_mut().map(|c| c.start(req, now, 100_000_000))
                {
                    self.send(f);
                }
            }
            // The output encoder: check it is a CiA 406 device.
            if !encoder_checked {
                all_done = false;
                if let Some(result) = self.sdo_results[MAX_DRIVES].take() {
                    let enc = self.encoder.node.get();
                    match result {
                        Ok(r) if cia406::is_encoder_device_type(r.value_u32()) => encoder_checked = true,
                        Ok(r) => {
                            return Err(RunError::BringUp {
                                node: enc,
                                message: format!("device type 0x{:08X} is not a CiA 406 encoder", r.value_u32()),
                            });
                        }
                        Err(e) => return Err(RunError::BringUp { node: enc, message: e.to_string() }),
                    }
                } else if let Some(c) = self.sdo[MAX_DRIVES].as_mut() {
                    if let Some(err) = c.poll_timeout(now) {
                        return Err(RunError::BringUp { node: self.encoder.node.get(), message: err.to_string() });
                    }
                    if !c.is_busy() {
                        let f = c.start(SdoRequest::Upload { index: od::DEVICE_TYPE, sub: 0 }, now, 100_000_000);
                        self.send(f);
                    }
                }
            }
            if all_done {
                break;
            }
        }
        // Operational: PDOs flow from the next SYNC.
        for i in 0..self.n {
            if let Some(d) = self.drives[i] {
                self.send(cia301::encode_nmt(NmtCommand::Start, Some(d.node)));
            }
        }
        self.send(cia301::encode_nmt(NmtCommand::Start, Some(self.encoder.node)));
        // Enable sequence through the RPDO controlword, one step per cycle.
        loop {
            self.exchange(None);
            let now = self.now();
            let all_enabled = self.drives.iter().take(self.n).flatten().all(|d| d.state == State402::OperationEnabled);
            if all_enabled && self.encoder.seen {
                break;
            }
            if let Some(d) = self.drives.iter().take(self.n).flatten().find(|d| d.state.is_fault()) {
                let msg = match d.last_emcy {
                    Some(code) => format!(
                        "drive is in Fault (EMCY 0x{code:04X}: {}); clear it before starting",
                        cia301::emcy_code_text(code)
                    ),
                    None => "drive is in Fault; clear it before starting".to_string(),
                };
                return Err(RunError::BringUp { node: d.node.get(), message: msg });
            }
            if now.saturating_sub(t0) > timeout {
                return Err(RunError::BringUpTimeout(self.bring_up_progress()));
            }
        }
        self.became_enabled();
        // Ramp the torque and the preload in before accepting moves.
        let per_s = (1e9 / self.timing.period_ns as f64) as u64;
        for _ in 0..2 * per_s {
            if self.axis_state != AxisState::Enabling {
                break;
            }
            self.run_cycle();
        }
        if self.axis_state != AxisState::Enabled {
            return Err(RunError::BringUpTimeout(format!("ramp-in ended in {}", self.axis_state.name())));
        }
        Ok(())
    }

    fn bring_up_progress(&self) -> String {
        let mut s = String::new();
        for d in self.drives.iter().take(self.n).flatten() {
            let step = DRIVE_STEPS[d.step.min(DRIVE_STEPS.len() - 1)];
            s.push_str(&format!("node {}: {:?}, {}; ", d.node.get(), step, d.state.name()));
        }
        s.push_str(&format!(
            "encoder node {}: {}",
            self.encoder.node.get(),
            if self.encoder.seen { "ok" } else { "no TPDO" }
        ));
        s
    }

    /// The first half of every cycle: wait for the deadline, take what came after the last
    /// window, send SYNC (and the heartbeat when due), let an embedded emulator run, collect the
    /// TPDOs. Returns the deadline.
    fn sync_and_collect(&mut self) -> u64 {
        let t = self.wait_next();
        self.prev_deadline_ns = self.deadline_ns;
        self.deadline_ns = t;
        for d in self.drives.iter_mut().flatten() {
            d.fresh = false;
            d.late = false;
        }
        self.encoder.fresh = false;
        self.encoder.late = false;
        self.take_late();
        self.send(cia301::encode_sync(None));
        self.send_heartbeat_if_due();
        self.sim.poll(t);
        self.collect(t + self.timing.window_ns, true);
        t
    }

    /// One cycle of SYNC, TPDO collection and RPDO output. With `torques` the drives are kept
    /// enabled and commanded; without, they are stepped towards Operation enabled with zero
    /// torque (bring-up).
    fn exchange(&mut self, torques: Option<&[f64; MAX_DRIVES]>) -> u64 {
        let t = self.sync_and_collect();
        for i in 0..self.n {
            let Some(d) = self.drives[i] else { continue };
            let (cw, torque_nm) = match torques {
                Some(tq) if self.axis_state == AxisState::Enabled => (Controlword::ENABLE_OPERATION, tq[i]),
                Some(_) => (Controlword::DISABLE_VOLTAGE, 0.0),
                None => (cia402::next_controlword(d.state, true), 0.0),
            };
            let pm = PerMille::from_nm(torque_nm / d.gear_ratio, d.rated_torque_mnm);
            if let Some(slot) = self.drives[i].as_mut() {
                slot.torque_cmd_nm = pm.to_nm(slot.rated_torque_mnm) * slot.gear_ratio;
            }
            self.send(DriveRpdo { controlword: cw.0, target_torque: pm }.encode(d.node));
        }
        t
    }

    fn is_our_node(&self, node: u8) -> bool {
        self.slot_of(node).is_some()
    }

    /// Index of a node in `last_hb_ns`: drives first, the encoder last.
    fn slot_of(&self, node: u8) -> Option<usize> {
        if node == self.encoder.node.get() {
            return Some(MAX_DRIVES);
        }
        self.drives.iter().take(self.n).position(|d| d.is_some_and(|d| d.node.get() == node))
    }

    fn on_error_frame(&mut self, class: u32) {
        const BUSOFF: u32 = 0x040;
        if class & BUSOFF != 0 {
            self.fault(0, FaultCode::BusOff);
        }
        if class != self.last_error_class {
            self.last_error_class = class;
            self.event(EventKind::BusErrorFrame { class });
        }
    }

    /// The drives are enabled and the law's torque goes out.
    fn running(&self) -> bool {
        match self.axis_state {
            AxisState::Enabled | AxisState::Degraded | AxisState::Holding | AxisState::Disabling => true,
            AxisState::Enabling => !self.enabling_drives,
            _ => false,
        }
    }

    /// Take a command now, outside a cycle (replay puts back the ones a run took after its
    /// last cycle, just before its shutdown).
    pub fn apply_command(&mut self, cmd: Command) {
        self.handle_command(cmd);
    }

    fn handle_command(&mut self, cmd: Command) {
        // Every command is recorded as it is taken, applied or not: replay feeds them back.
        let t_ns = self.now();
        self.record(Record::Command(CommandRecord { t_ns, command: cmd }));
        match cmd {
            Command::Move { target_rad, velocity_limit_rad_s, accel_limit_rad_s2 } => {
                self.move_to(target_rad, velocity_limit_rad_s, accel_limit_rad_s2);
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
                    self.ramp = Ramp::Out;
                    self.slew = true;
                }
            }
            Command::FaultReset => {
                if matches!(self.axis_state, AxisState::Faulted | AxisState::Degraded | AxisState::Holding) {
                    self.event(EventKind::FaultReset);
                    self.start_enabling();
                }
            }
            Command::SetMode(mode) => self.set_mode(mode),
            Command::SetParams(lp) => {
                self.ctl.set_gains_and_limits(&lp.control);
                self.timing.in_position_rad = lp.in_position_rad;
                self.timing.following_limit_rad = lp.following_error_limit_rad;
                self.timing.torque_difference_limit_nm = lp.torque_difference_limit_nm;
                self.event(EventKind::ParamsChanged);
            }
        }
    }

    /// Change the mode with the preload ramped, never stepped.
    fn set_mode(&mut self, mode: Mode) {
        // The law is still in its preload mode while the preload ramps out towards `single`:
        // asking for that mode again turns the ramp back.
        let turn_back = self.ramp == Ramp::ToSingle && mode == self.ctl.mode();
        if !matches!(self.axis_state, AxisState::Enabled | AxisState::Degraded)
            || (mode == self.ctl.mode() && !turn_back)
        {
            return;
        }
        let healthy = self.active.iter().take(self.n).filter(|a| **a).count();
        if mode != Mode::Single && (healthy < 2 || (mode == Mode::PreloadBias && self.encoder_lost)) {
            return;
        }
        if turn_back {
            self.ramp = Ramp::PreloadIn;
        } else if mode == Mode::Single {
            self.ramp = Ramp::ToSingle;
        } else {
            // Between `preload` and `preload_bias` the eps stay: the preload carries on from
            // where it is (only delta restarts, under the slew limit). From `single` it ramps
            // in from zero.
            let scale = if self.ctl.mode() == Mode::Single { 0.0 } else { self.ctl.preload_scale() };
            self.ctl.set_mode(mode);
            self.ctl.set_preload_scale(scale);
            self.ramp = Ramp::PreloadIn;
        }
        self.slew = true;
        self.event(EventKind::ModeChanged { mode });
    }

    /// Start the CiA 402 enable sequence (after `enable` or `fault_reset`).
    fn start_enabling(&mut self) {
        self.axis_state = AxisState::Enabling;
        self.enabling_drives = true;
        self.enable_started_ns = self.now();
        self.ramp = Ramp::None;
        self.torque_scale = 0.0;
    }

    /// Every drive is in Operation enabled: restart the law where the output is, and ramp the
    /// torque and the preload in.
    fn became_enabled(&mut self) {
        self.axis_state = AxisState::Enabling;
        self.enabling_drives = false;
        self.ctl.reset_at(self.encoder.position_rad);
        let mut active = [false; MAX_DRIVES];
        for a in active.iter_mut().take(self.n) {
            *a = true;
        }
        self.active = active;
        self.lost = [false; MAX_DRIVES];
        self.encoder_lost = false;
        self.ctl.set_active(active);
        self.ctl.set_mode(self.mode);
        self.ctl.set_preload_scale(0.0);
        self.torque_scale = 0.0;
        self.ramp = Ramp::In;
        self.slew = true;
        self.last_fault = None;
        let now = self.now();
        self.last_hb_ns = [now; MAX_DRIVES + 1];
        for d in self.drives.iter_mut().flatten() {
            d.missed_in_row = 0;
            d.last_emcy = None;
        }
        self.encoder.missed_in_row = 0;
        self.event(EventKind::DrivesEnabled);
    }

    /// The controlword that moves drive `i` one step towards Operation enabled; from Fault,
    /// a rising edge of bit 7 (0x0000, then 0x0080).
    fn enable_controlword(&self, i: usize, state: State402) -> Controlword {
        if state.is_fault() {
            if self.last_cw[i] & Controlword::FAULT_RESET.0 != 0 {
                Controlword::DISABLE_VOLTAGE
            } else {
                Controlword::FAULT_RESET
            }
        } else {
            cia402::next_controlword(state, true)
        }
    }

    /// Progress of enabling, ramps and disabling, once per cycle.
    fn advance_state(&mut self) {
        let step = self.timing.ramp_step;
        match self.axis_state {
            AxisState::Enabling if self.enabling_drives => {
                let all = self.drives.iter().take(self.n).flatten().all(|d| d.state == State402::OperationEnabled);
                if all && (self.encoder.fresh || self.encoder.late) {
                    self.became_enabled();
                } else if self.now().saturating_sub(self.enable_started_ns) > self.timing.bringup_timeout_ns {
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
            AxisState::Disabling => {
                self.torque_scale = (self.torque_scale - step).max(0.0);
                let scale = (self.ctl.preload_scale() - step).max(0.0);
                self.ctl.set_preload_scale(scale);
                if self.torque_scale == 0.0 && self.last_cmd_nm.iter().all(|t| *t == 0.0) {
                    self.axis_state = AxisState::Disabled;
                    self.ramp = Ramp::None;
                    self.slew = false;
                    self.event(EventKind::DrivesDisabled);
                }
            }
            _ => {}
        }
        match self.ramp {
            Ramp::In => {
                self.torque_scale = (self.torque_scale + step).min(1.0);
                let scale = (self.ctl.preload_scale() + step).min(1.0);
                self.ctl.set_preload_scale(scale);
                if self.torque_scale >= 1.0 && scale >= 1.0 {
                    self.ramp = Ramp::None;
                    if self.axis_state == AxisState::Enabling {
                        self.axis_state = AxisState::Enabled;
                    }
                }
            }
            Ramp::PreloadIn => {
                let scale = (self.ctl.preload_scale() + step).min(1.0);
                self.ctl.set_preload_scale(scale);
                if scale >= 1.0 {
                    self.ramp = Ramp::None;
                }
            }
            Ramp::ToSingle => {
                let scale = (self.ctl.preload_scale() - step).max(0.0);
                self.ctl.set_preload_scale(scale);
                if scale <= 0.0 {
                    self.ctl.set_mode_bumpless(Mode::Single, &self.last_cmd_nm);
                    self.ramp = Ramp::None;
                    // The other drives' torque falls to zero here: limited, even if a move
                    // released the limit earlier in the ramp.
                    self.slew = true;
                }
            }
            Ramp::Out | Ramp::None => {}
        }
    }

    /// One cycle while running.
    pub fn run_cycle(&mut self) {
        // Commands first: a new target takes effect in this cycle's profile step.
        while let Some(cmd) = self.commands.as_mut().and_then(|c| c.pop().ok()) {
            self.handle_command(cmd);
        }
        while let Some(cmd) = self.reloads.as_mut().and_then(|c| c.pop().ok()) {
            self.handle_command(cmd);
        }
        self.clock.entering_cycle(self.cycle);
        let t = self.sync_and_collect();
        // Sends refused since the last check (last cycle's RPDOs, this SYNC): a full queue
        // explains missing TPDOs, so it is judged first.
        self.tx_full_in_row = if self.tx_failed_this_cycle { self.tx_full_in_row + 1 } else { 0 };
        self.tx_failed_this_cycle = false;
        if self.tx_full_in_row >= self.timing.missed_limit && self.running() {
            self.fault(0, FaultCode::TxQueueFull);
        }
        // A starved control thread must not drive: the drives held the last torque through the
        // skipped deadlines, with no one watching.
        if self.skipped_in_row >= self.timing.stall_limit && self.running() {
            self.fault(0, FaultCode::ControlStalled);
        }
        self.supervise();
        self.watch_late();
        self.advance_state();

        // A late sample (the previous SYNC's) is new to the law but one cycle old; a fresh one
        // supersedes it.
        let mut inputs = Inputs {
            output_rad: self.encoder.position_rad,
            output_fresh: self.encoder.fresh,
            output_late: self.encoder.late && !self.encoder.fresh,
            ..Inputs::default()
        };
        for i in 0..self.n {
            if let Some(d) = self.drives[i] {
                inputs.actuator_rad[i] = d.position_rad;
                inputs.actuator_fresh[i] = d.fresh;
                inputs.actuator_late[i] = d.late && !d.fresh;
            }
        }
        let dt = self.timing.period_ns as f64 * 1e-9;
        let mut out = self.ctl.step(&inputs, dt);
        // A torque that is not a number (a NaN or infinite gain, limit or input) must not reach
        // a drive, nor become the slew limit's bounds: the axis stops, whatever the policy.
        if (0..self.n).any(|i| !out.torque_nm[i].is_finite()) {
            if self.running() {
                self.fault(0, FaultCode::LawNotFinite);
            }
            for t in out.torque_nm.iter_mut().filter(|t| !t.is_finite()) {
                *t = 0.0;
            }
        }
        let mut missed = 0u32;
        let mut settled = true;
        for i in 0..self.n {
            let Some(d) = self.drives[i] else { continue };
            if !d.fresh {
                missed += 1;
            }
            let (cw, wanted) = match self.axis_state {
                _ if self.running() => {
                    if self.lost[i] {
                        (Controlword::DISABLE_VOLTAGE, 0.0)
                    } else if self.active[i] {
                        (Controlword::ENABLE_OPERATION, out.torque_nm[i] * self.torque_scale)
                    } else {
                        (Controlword::ENABLE_OPERATION, 0.0)
                    }
                }
                AxisState::Enabling => (self.enable_controlword(i, d.state), 0.0),
                _ => (Controlword::DISABLE_VOLTAGE, 0.0),
            };
            let mut torque_nm = wanted + self.transfer_nm[i];
            if self.slew && cw == Controlword::ENABLE_OPERATION {
                let max_step = self.torque_limit_nm[i] * self.timing.ramp_step;
                let last = self.last_cmd_nm[i];
                torque_nm = wanted.clamp(last - max_step, last + max_step);
                if (wanted - torque_nm).abs() > 0.0 {
                    settled = false;
                }
            }
            let pm = PerMille::from_nm(torque_nm / d.gear_ratio, d.rated_torque_mnm);
            let sent_nm =
                if cw == Controlword::ENABLE_OPERATION { pm.to_nm(d.rated_torque_mnm) * d.gear_ratio } else { 0.0 };
            if let Some(slot) = self.drives[i].as_mut() {
                slot.torque_cmd_nm = sent_nm;
            }
            // Remember the exact torque (not the quantised one) so the slew limit stays exact.
            self.last_cmd_nm[i] = if cw == Controlword::ENABLE_OPERATION { torque_nm } else { 0.0 };
            self.last_cw[i] = cw.0;
            self.send(DriveRpdo { controlword: cw.0, target_torque: pm }.encode(d.node));
        }
        // The slew limit holds only while the profile is at rest. A transition that starts or
        // comes to a switch in motion, or a move that starts in one, is limited for that one
        // cycle; then what the limit holds back becomes an offset fading at the ramp's rate,
        // while the ramp goes on in the preload and torque scales (which step by its limit at
        // most). Rate-limiting a moving position loop makes it lag, then overshoot into a
        // following-error fault (a move sent during a mode change's ramp did). At rest, after a
        // ramp, the limit stays until the law's torque is reached, for at most
        // SLEW_GRACE_CYCLES; the disable ramp at rest keeps it to the end.
        let ramping = self.slew;
        let moving = !self.ctl.profile().done();
        let at_rest_release = self.ramp == Ramp::None && self.axis_state != AxisState::Disabling;
        if self.slew && (moving || at_rest_release) {
            self.slew_grace = self.slew_grace.saturating_sub(1);
            if moving || settled || self.slew_grace == 0 {
                self.release_slew(&out.torque_nm);
            }
        } else {
            self.slew_grace = SLEW_GRACE_CYCLES;
        }
        // The offset left by a release fades at the ramp's rate.
        for i in 0..self.n {
            let fade = self.torque_limit_nm[i] * self.timing.ramp_step;
            let t = self.transfer_nm[i];
            self.transfer_nm[i] = if t.abs() <= fade { 0.0 } else { t - fade * t.signum() };
        }
        if !self.encoder.fresh {
            missed += 1;
        }
        self.missed_total += u64::from(missed);
        self.update_health(dt);
        self.in_tolerance_cycles = if self.within_tolerance() { self.in_tolerance_cycles.saturating_add(1) } else { 0 };
        let stepped = self.clock.is_stepped();
        // From the wake-up, as documented: the deadline plus the lateness is when it woke (the
        // lateness is reported on its own; before, it was counted in both).
        let woke_ns = t + self.last_wake_late_ns;
        let compute_ns = if stepped { 0 } else { self.now().saturating_sub(woke_ns) };
        let wake_late_ns = if stepped { 0 } else { self.last_wake_late_ns };
        if !stepped {
            let tn = &mut self.timing_now;
            tn.wake_late_ns = wake_late_ns;
            tn.wake_late_max_ns = tn.wake_late_max_ns.max(wake_late_ns);
            tn.compute_ns = compute_ns;
            tn.compute_max_ns = tn.compute_max_ns.max(compute_ns);
            self.lateness.add(wake_late_ns);
        }

        let mut rec = CycleRecord {
            cycle: self.cycle,
            t_ns: t,
            wake_late_ns,
            compute_ns,
            mode: self.ctl.mode(),
            target_rad: self.ctl.profile().target_rad,
            setpoint_rad: out.setpoint_rad,
            output_rad: self.encoder.position_rad,
            delta_rad: out.delta_rad,
            n_drives: self.n as u8,
            drives: [DriveCycle::default(); MAX_DRIVES],
            missed_frames: missed,
            late_frames: self.late_this_cycle,
            skipped_deadlines: self.skipped_this_cycle,
            axis_state: self.axis_state,
            health: self.health,
            ramping,
        };
        for i in 0..self.n {
            if let Some(d) = self.drives[i] {
                rec.drives[i] = DriveCycle {
                    position_rad: d.position_rad,
                    reference_rad: out.reference_rad[i],
                    eps_rad: out.eps_rad[i],
                    torque_cmd_nm: d.torque_cmd_nm,
                    torque_actual_nm: d.torque_actual_nm,
                    state: d.state,
                    fresh: d.fresh,
                };
            }
        }
        self.record(Record::Cycle(rec));
        self.publish(&out);
        self.cycle += 1;
    }

    /// End the slew limit without a step: the difference between what was sent and what the
    /// law wants becomes an offset that fades at the ramp's rate.
    fn release_slew(&mut self, law_nm: &[f64; MAX_DRIVES]) {
        self.slew = false;
        for (i, law) in law_nm.iter().enumerate().take(self.n) {
            self.transfer_nm[i] =
                if self.active[i] && !self.lost[i] { self.last_cmd_nm[i] - law * self.torque_scale } else { 0.0 };
        }
    }

    fn update_health(&mut self, dt: f64) {
        let mut min = f64::INFINITY;
        let mut max = f64::NEG_INFINITY;
        let mut sum = 0.0;
        let mut sum_abs = 0.0;
        let mut coeff = 0.0;
        let mut members = 0;
        for i in 0..self.n {
            let Some(d) = self.drives[i] else { continue };
            if !self.active[i] || self.lost[i] {
                continue;
            }
            let t = d.torque_actual_nm;
            min = min.min(t);
            max = max.max(t);
            sum += t;
            sum_abs += t.abs();
            coeff += self.loss_coeff[i];
            members += 1;
            let threshold = 0.02 * self.torque_limit_nm[i];
            let sign = if t > threshold {
                1
            } else if t < -threshold {
                -1
            } else {
                0
            };
            if sign != 0 {
                if self.crossing_sign[i] != 0 && sign != self.crossing_sign[i] {
                    self.health.backlash_crossings += 1;
                }
                self.crossing_sign[i] = sign;
            }
        }
        if members == 0 {
            self.health.torque_difference_nm = 0.0;
            self.health.preload_torque_nm = 0.0;
            self.health.preload_loss_w = 0.0;
            return;
        }
        let diff = max - min;
        let preload = 0.5 * (sum_abs - f64::abs(sum));
        self.health.torque_difference_nm = diff;
        self.health.preload_torque_nm = preload;
        // Each member carries the preload torque against the others.
        self.health.preload_loss_w = coeff * preload * preload;
        self.health.preload_energy_j += self.health.preload_loss_w * dt;
        let limit = self.timing.torque_difference_limit_nm;
        if diff > limit && !self.torque_alarm {
            self.torque_alarm = true;
            self.event(EventKind::TorqueDifference { torque_nm: diff });
        } else if diff < 0.8 * limit {
            self.torque_alarm = false;
        }
    }

    fn publish(&mut self, out: &crate::control::Outputs) {
        if self.status.is_none() {
            return;
        }
        let mut active_drives = 0u8;
        for (i, a) in self.active.iter().enumerate().take(self.n) {
            if *a && !self.lost[i] {
                active_drives |= 1 << i;
            }
        }
        let mut s = StatusSnapshot {
            cycle: self.cycle,
            t_ns: self.now(),
            axis_state: self.axis_state,
            mode: self.ctl.mode(),
            output_position_rad: self.encoder.position_rad,
            target_position_rad: self.ctl.profile().target_rad,
            setpoint_rad: out.setpoint_rad,
            delta_rad: out.delta_rad,
            in_position: self.in_position(),
            n_drives: self.n as u8,
            drives: [DriveStatus::default(); MAX_DRIVES],
            last_fault: self.last_fault,
            missed_frames_total: self.missed_total,
            late_frames_total: self.late_total,
            recorder_dropped: self.sink.as_ref().map_or(0, RecordSink::dropped),
            recording: self.sink.as_ref().map_or_else(RecordingStatus::default, RecordSink::status),
            policy: self.timing.policy,
            health: self.health,
            unexpected_frames: self.unexpected_frames,
            tx_queue_full: self.tx_full_total,
            active_drives,
            encoder_ok: !self.encoder_lost,
            timing: TimingSnapshot { next_deadline_ns: self.t_next_ns, ..self.timing_now },
        };
        for i in 0..self.n {
            if let Some(d) = self.drives[i] {
                s.drives[i] = DriveStatus {
                    node_id: d.node.get(),
                    position_rad: d.position_rad,
                    torque_nm: d.torque_actual_nm,
                    state: d.state,
                    last_emcy: d.last_emcy.unwrap_or(0),
                };
            }
        }
        if let Some(st) = self.status.as_mut() {
            st.write(s);
        }
    }

    /// Count each device's late streak; one `late_frames` event when it reaches
    /// [`LATE_ALARM_CYCLES`]. A cycle with the TPDO in its window ends the streak.
    fn watch_late(&mut self) {
        let mut alarms = [None::<(u8, u32)>; MAX_DRIVES + 1];
        for (i, d) in self.drives.iter_mut().take(self.n).enumerate() {
            let Some(d) = d.as_mut() else { continue };
            d.late_in_row = if d.late && !d.fresh { d.late_in_row.saturating_add(1) } else { 0 };
            if d.late_in_row == LATE_ALARM_CYCLES {
                alarms[i] = Some((d.node.get(), d.late_in_row));
            }
        }
        let e = &mut self.encoder;
        e.late_in_row = if e.late && !e.fresh { e.late_in_row.saturating_add(1) } else { 0 };
        if e.late_in_row == LATE_ALARM_CYCLES {
            alarms[MAX_DRIVES] = Some((e.node.get(), e.late_in_row));
        }
        for (node_id, cycles) in alarms.into_iter().flatten() {
            self.event(EventKind::LateFrames { node_id, cycles });
        }
    }

    /// Check every device after the cycle's frames came in.
    fn supervise(&mut self) {
        if !self.running() {
            self.speed_sample = None;
            return;
        }
        let limit = self.timing.missed_limit;
        let now = self.now();
        let hb_timeout = self.timing.device_hb_timeout_ns;
        for i in 0..self.n {
            let Some(d) = self.drives[i].as_mut() else { continue };
            // A TPDO that came late still came: only one that did not come at all counts
            // towards the timeout.
            if d.fresh || d.late {
                d.missed_in_row = 0;
            } else {
                d.missed_in_row += 1;
            }
            if self.lost[i] {
                continue;
            }
            let d = *d;
            let node = d.node.get();
            if d.missed_in_row >= limit {
                self.drive_fault(i, node, FaultCode::TpdoTimeout);
            } else if (d.fresh || d.late) && d.state != State402::OperationEnabled {
                let code = if d.state.is_fault() {
                    FaultCode::DriveFault { emcy_code: d.last_emcy.unwrap_or(0) }
                } else {
                    FaultCode::UnexpectedState
                };
                self.drive_fault(i, node, code);
            } else if hb_timeout > 0 && now.saturating_sub(self.last_hb_ns[i]) > hb_timeout {
                self.drive_fault(i, node, FaultCode::HeartbeatTimeout);
            }
            if self.axis_state == AxisState::Faulted {
                return;
            }
        }
        if self.encoder.fresh || self.encoder.late {
            self.encoder.missed_in_row = 0;
        } else {
            self.encoder.missed_in_row += 1;
        }
        let speed_rad_s = self.output_speed();
        if !self.encoder_lost {
            let node = self.encoder.node.get();
            if self.encoder.missed_in_row >= limit {
                self.encoder_fault(node, FaultCode::EncoderTimeout);
            } else if hb_timeout > 0 && now.saturating_sub(self.last_hb_ns[MAX_DRIVES]) > hb_timeout {
                self.encoder_fault(node, FaultCode::HeartbeatTimeout);
            } else if self.encoder_mismatch() {
                self.encoder_fault(node, FaultCode::EncoderMismatch);
            } else if speed_rad_s.is_some_and(|v| v.abs() > self.timing.overspeed_rad_s) {
                // A loop gone unstable (feedback too late, gains too high) runs away faster than
                // any profile moves: stop it before the position error reaches its limit.
                self.fault(node, FaultCode::Overspeed);
            } else if (self.ctl.profile().position_rad - self.encoder.position_rad).abs()
                > self.timing.following_limit_rad
            {
                self.fault(node, FaultCode::FollowingError);
            }
        }
    }

    /// The output's speed between the last two encoder samples, each dated by the SYNC it
    /// answered (a late one by the previous SYNC), or None without a new sample.
    fn output_speed(&mut self) -> Option<f64> {
        if !(self.encoder.fresh || self.encoder.late) {
            return None;
        }
        let sampled_at = if self.encoder.fresh { self.deadline_ns } else { self.prev_deadline_ns };
        let now = (self.encoder.position_rad, sampled_at);
        let before = self.speed_sample.replace(now)?;
        let dt_ns = now.1.checked_sub(before.1).filter(|dt| *dt > 0)?;
        Some((now.0 - before.0) / (dt_ns as f64 * 1e-9))
    }

    /// The output encoder disagrees with every active actuator by more than the limit.
    fn encoder_mismatch(&self) -> bool {
        let y = self.encoder.position_rad;
        let lim = self.timing.encoder_mismatch_limit_rad;
        let mut any = false;
        for i in 0..self.n {
            if let Some(d) = self.drives[i]
                && self.active[i]
                && !self.lost[i]
            {
                if (d.position_rad - y).abs() <= lim {
                    return false;
                }
                any = true;
            }
        }
        any
    }

    /// Every drive to torque off, from this cycle on.
    fn stop_all(&mut self, node: u8, code: FaultCode) {
        if self.axis_state == AxisState::Faulted {
            return;
        }
        self.axis_state = AxisState::Faulted;
        self.ramp = Ramp::None;
        self.slew = false;
        self.last_fault = Some((node, code));
        self.event(EventKind::Fault { node_id: node, code, policy: Policy::StopAll });
    }

    /// A fault with no member to blame (bus, following error): stop all, or hold.
    fn fault(&mut self, node: u8, code: FaultCode) {
        if self.axis_state == AxisState::Faulted {
            return;
        }
        // Faults that leave nothing to hold with: no bus, or a thread that cannot keep time.
        let critical = matches!(
            code,
            FaultCode::BusOff
                | FaultCode::TxQueueFull
                | FaultCode::ControlStalled
                | FaultCode::LawNotFinite
                | FaultCode::Overspeed
        );
        if self.timing.policy == Policy::StopAll || critical || !self.running() {
            self.stop_all(node, code);
            return;
        }
        self.hold(node, code);
    }

    fn hold(&mut self, node: u8, code: FaultCode) {
        self.ctl.stop(4.0);
        self.axis_state = AxisState::Holding;
        self.last_fault = Some((node, code));
        self.event(EventKind::Fault { node_id: node, code, policy: Policy::Hold });
    }

    /// Member `i` failed: stop all, or carry on without it.
    fn drive_fault(&mut self, i: usize, node: u8, code: FaultCode) {
        if self.timing.policy == Policy::StopAll || self.axis_state == AxisState::Disabling {
            self.stop_all(node, code);
            return;
        }
        self.lost[i] = true;
        self.active[i] = false;
        let healthy = self.active.iter().take(self.n).filter(|a| **a).count();
        if healthy == 0 {
            self.stop_all(node, code);
            return;
        }
        let eps = self.ctl.params().eps_rad;
        let pos = (0..self.n).any(|k| self.active[k] && eps[k] > 0.0);
        let neg = (0..self.n).any(|k| self.active[k] && eps[k] < 0.0);
        self.ctl.set_active(self.active);
        if self.ctl.mode() != Mode::Single && !(healthy >= 2 && pos && neg) {
            self.ramp = Ramp::ToSingle;
            self.slew = true;
        }
        if self.timing.policy == Policy::Hold {
            self.hold(node, code);
        } else {
            self.axis_state = AxisState::Degraded;
            self.last_fault = Some((node, code));
            self.event(EventKind::Fault { node_id: node, code, policy: Policy::Degrade });
        }
    }

    /// The output encoder failed: stop all, or carry on without it (preload, no bias).
    fn encoder_fault(&mut self, node: u8, code: FaultCode) {
        if self.timing.policy == Policy::StopAll {
            self.stop_all(node, code);
            return;
        }
        self.encoder_lost = true;
        if self.ctl.mode() == Mode::PreloadBias {
            // The bias found so far stays (frozen); only its output-encoder terms go.
            self.ctl.freeze_bias();
        }
        if self.timing.policy == Policy::Hold {
            self.hold(node, code);
        } else {
            self.axis_state = AxisState::Degraded;
            self.last_fault = Some((node, code));
            self.event(EventKind::Fault { node_id: node, code, policy: Policy::Degrade });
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

    /// A profiled stop, then the torque and preload ramped out, then disabled. Bounded: at
    /// most 3 s of stopping and 2 s of ramping.
    pub fn stop_and_disable(&mut self) {
        let per_s = (1e9 / self.timing.period_ns as f64) as u64;
        if self.running() && self.axis_state != AxisState::Disabling {
            self.handle_command(Command::Stop);
            for _ in 0..3 * per_s {
                if self.ctl.profile().done() || !self.running() {
                    break;
                }
                self.run_cycle();
            }
        }
        self.handle_command(Command::Disable);
        for _ in 0..2 * per_s {
            if !self.running() {
                break;
            }
            self.run_cycle();
        }
    }

    /// Torque to zero, then Disable voltage until every drive reports Switch on disabled (or
    /// 200 cycles pass), heartbeat consumers off, NMT pre-operational.
    pub fn shutdown(&mut self) {
        if self.axis_state == AxisState::Enabled {
            self.axis_state = AxisState::ShuttingDown;
        }
        let zero = [0.0; MAX_DRIVES];
        // Not enabled: every drive already has Disable voltage and zero torque, so the rest of
        // the shutdown may wait for the recorder (see below).
        if self.axis_state != AxisState::ShuttingDown
            && let Some(s) = self.sink.as_mut()
        {
            s.set_lossless(true);
        }
        // One cycle of zero torque while still enabled, so the torque falls before the bridge
        // opens.
        if self.axis_state == AxisState::ShuttingDown {
            self.axis_state = AxisState::Enabled;
            self.exchange(Some(&zero));
            self.axis_state = AxisState::ShuttingDown;
        }
        for k in 0..200 {
            self.exchange(Some(&zero));
            if k == 0 {
                // Every drive has applied zero torque now (at this SYNC): from here on the
                // recording waits for the recorder rather than drop the end of the run (the
                // disable, `drives_disabled`), which a starved recorder thread lost in the
                // vcan tier's loaded VM. Blocking here costs no safety: a daemon that stops
                // sending heartbeats has its drives disable themselves (0x1016, 0x6007).
                if let Some(s) = self.sink.as_mut() {
                    s.set_lossless(true);
                }
            }
            let off =
                self.drives.iter().take(self.n).flatten().all(|d| {
                    matches!(d.state, State402::SwitchOnDisabled | State402::Fault | State402::ReadyToSwitchOn)
                });
            if off {
                break;
            }
        }
        let now = self.now();
        for i in 0..self.n {
            if let (Some(d), Some(c)) = (self.drives[i], self.sdo[i].as_mut()) {
                c.cancel();
                let f = c.start(SdoRequest::download_u32(od::HEARTBEAT_CONSUMER, 1, 0), now, 50_000_000);
                let _ = d;
                self.send(f);
            }
        }
        self.tick();
        for i in 0..self.n {
            if let Some(d) = self.drives[i] {
                self.send(cia301::encode_nmt(NmtCommand::EnterPreOperational, Some(d.node)));
            }
        }
        self.send(cia301::encode_nmt(NmtCommand::EnterPreOperational, Some(self.encoder.node)));
        self.tick();
        if self.axis_state != AxisState::Faulted {
            self.axis_state = AxisState::Disabled;
        }
        self.event(EventKind::DrivesDisabled);
        self.publish_final();
    }

    fn publish_final(&mut self) {
        let out = crate::control::Outputs::default();
        self.publish(&out);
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

    /// Let the bus and the co-simulation run for `cycles` periods without a control cycle
    /// (no SYNC, no heartbeat): what happens after the daemon stops.
    pub fn idle(&mut self, cycles: u64) {
        for _ in 0..cycles {
            let t = self.wait_next();
            self.sim.poll(t);
            self.collect(t, false);
        }
    }
}
