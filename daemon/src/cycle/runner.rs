//! The cycle runner: one control thread owns the bus, the clock and the control law.
//!
//! One cycle (period T): wake at the absolute deadline, send SYNC, let an in-process emulator
//! run (if any), collect the TPDOs until all have come or the receive window closes, take new
//! commands, supervise, run the control law, send one RPDO per drive, then hand the cycle's
//! frames and state to the recorder and the API through bounded lock-free queues. Nothing here
//! allocates, blocks on another thread or formats text once the axis is running.
//!
//! The runner keeps the cycle and the frame I/O; it owns the parts that decide: the bring-up
//! ([`BringUp`]: SDO checks and settings, NMT), the supervision and its fault policies
//! ([`Supervisor`]), the transitions ([`Transitions`]: enable, ramps, slew) and the health
//! counters and status ([`Counters`], [`HealthMonitor`], [`Publisher`]). Shutdown: torque to
//! zero, Disable voltage until every drive reports Switch on disabled, consumer off, NMT
//! pre-operational. On any fault: what the policy says, torque off at worst.

use std::sync::atomic::{AtomicBool, Ordering};

use crate::config::pdo::{DriveRpdoLayout, DriveTpdoLayout};
use tandem_drivers::cia301::{self, CobKind, NmtCommand, NmtState};
use tandem_drivers::cia402::{self, Controlword, DriveRpdo, State402, Statusword};
use tandem_drivers::cia406::{self, EncoderTpdo};
use tandem_drivers::units::{NodeId, PerMille};
use tandem_drivers::{BusError, CanBus, Frame, Received};

use super::bringup::{self, BringUp, DeviceError, DriveParams, ENCODER, Outbox, Progress, SLOTS};
use super::clock::{Clock, Schedule};
use super::health::{Counters, HealthMonitor, Publisher};
use super::supervision::{Limits, Member, Reaction, Sample, Supervisor};
use super::transitions::Transitions;
use crate::config::{ActuatorReference, Config, NmtReset};
use crate::control::{Controller, Inputs};
use crate::recording::RecordSink;
use crate::telemetry::{
    AxisState, Command, CommandRecord, CycleRecord, DeviceIdentity, Direction, DriveCycle, DriveStatus, Event,
    EventKind, FaultCode, FrameRecord, LatenessHistogram, MAX_DRIVES, Mode, Policy, Record, RecordingStatus, SendError,
    SendFailure, StatusSnapshot, TimingSnapshot,
};

pub use super::supervision::LATE_ALARM_CYCLES;

mod api;
mod commands;
mod faults;
mod lifecycle;
mod status;

/// Something that runs alongside the bus in the control thread: the embedded emulator.
pub trait CoSim {
    /// Let the co-simulation catch up to `now_ns` and answer what is on the bus.
    fn poll(&mut self, now_ns: u64);
}

/// The bring-up of `cfg`'s axis.
fn bring_up_for(cfg: &Config) -> Result<BringUp, RunError> {
    let s = &cfg.supervision;
    let settings = bringup::Settings {
        master: node(cfg.daemon.node_id)?,
        consumer_timeout_ms: s.drive_heartbeat_timeout_ms,
        abort_option: s.abort_connection_option,
        producer_heartbeat_ms: cfg.daemon.device_heartbeat_ms,
        reset: match cfg.daemon.reset {
            NmtReset::Communication => NmtCommand::ResetCommunication,
            NmtReset::Node => NmtCommand::ResetNode,
        },
        pdo_mode: cfg.daemon.pdo_mapping,
        boot_timeout_ns: s.bringup_timeout_ns,
        position_object: cfg.axis.position_object,
    };
    let mut specs = Vec::new();
    for c in cfg.axis.drives.iter().take(MAX_DRIVES) {
        let mut sdo = [None; bringup::MAX_SDO_WRITES];
        for (slot, w) in sdo.iter_mut().zip(&c.sdo) {
            *slot = Some(*w);
        }
        specs.push(bringup::DriveSpec {
            node: node(c.node_id)?,
            gear_ratio: c.gear_ratio,
            torque_limit_nm: c.torque_limit_nm,
            sdo,
            rpdo: c.rpdo,
            tpdo: c.tpdo,
        });
    }
    let encoder = &cfg.axis.output_encoder;
    Ok(BringUp::new(settings, specs, node(encoder.node_id)?, encoder.tpdo))
}

/// Every device's EDS named in `cfg`, read and checked against every object its bring-up
/// reads, writes or maps. For startup (it reads files and builds messages), before a frame is
/// sent, so a refusal leaves nothing moving: `tandemd` and the embedded runner call it; a
/// replay does not (the files it names need not exist where a recording is replayed).
pub fn check_eds(cfg: &Config) -> Result<(), RunError> {
    let bringup = bring_up_for(cfg)?;
    let drives = cfg.axis.drives.iter().enumerate().map(|(i, d)| (i, d.eds.as_ref()));
    let encoder = std::iter::once((ENCODER, cfg.axis.output_encoder.eds.as_ref()));
    for (slot, eds) in drives.chain(encoder) {
        let Some(eds) = eds else { continue };
        let fail = |e: String| RunError::Eds(format!("{}: {e}", eds.key));
        let text = std::fs::read_to_string(&eds.path).map_err(|e| fail(format!("{}: {e}", eds.path.display())))?;
        let parsed =
            tandem_drivers::eds::Eds::parse(&text, &eds.path.display().to_string()).map_err(|e| fail(e.to_string()))?;
        bringup.check_eds(slot, &parsed).map_err(|e| fail(e.to_string()))?;
    }
    Ok(())
}

/// No co-simulation (hardware).
#[derive(Debug, Default)]
pub struct NoSim;

impl CoSim for NoSim {
    fn poll(&mut self, _now_ns: u64) {}
}

/// Why the runner could not start or had to stop. Plain values: the text is made where the
/// error is displayed, off the control thread.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RunError {
    #[error("{0}")]
    BringUp(#[from] DeviceError),
    #[error("bring-up timed out: {0}")]
    BringUpTimeout(Progress),
    #[error("bring-up timed out: ramp-in ended in {}", .0.name())]
    RampIn(AxisState),
    /// The embedded emulator's plant could not be built (startup, not the control thread).
    #[error("bring-up: node 0: {0}")]
    Plant(String),
    /// A device's EDS refuses what bring-up would do with it (startup, before any frame).
    #[error("{0}")]
    Eds(String),
    #[error("bus: {0}")]
    Bus(#[from] BusError),
    #[error("bad node id in config: {0}")]
    Node(u8),
    /// Several axes on one bus could not be put together (`cycle::group`).
    #[error("axes on one bus: {0}")]
    Group(&'static str),
}

/// A drive of the axis, as the cycle last saw it.
#[derive(Debug, Clone, Copy)]
struct DriveSlot {
    node: NodeId,
    gear_ratio: f64,
    /// What the drive said at bring-up.
    params: DriveParams,
    state: State402,
    /// The output position the actuator's encoder gives: its reading plus `offset_rad`.
    position_rad: f64,
    /// The reading alone (absolute, from wherever the drive's encoder counts from).
    raw_position_rad: f64,
    /// Output encoder minus reading, captured at each enable (docs/referencing.md).
    offset_rad: f64,
    torque_actual_nm: f64,
    torque_cmd_nm: f64,
    /// The TPDO answering this cycle's SYNC came in its window.
    fresh: bool,
    /// The TPDO answering the previous SYNC came after its window (queued when this cycle began).
    late: bool,
    last_emcy: Option<u16>,
    /// The length of the last own TPDO that did not fit the expected mapping.
    bad_tpdo_len: Option<u8>,
    /// The PDOs it is read and commanded through (`axis.drives[].tpdo`/`rpdo`).
    tpdo_n: u16,
    tpdo: DriveTpdoLayout,
    rpdo_n: u16,
    rpdo: DriveRpdoLayout,
}

impl DriveSlot {
    /// This drive's RPDO: `controlword` and `torque` where its mapping puts them.
    fn rpdo_frame(&self, controlword: u16, torque: PerMille) -> Frame {
        let mut data = [0u8; 8];
        let l = self.rpdo;
        let n = l.len.min(8);
        if let Some(b) = data.get_mut(l.controlword..l.controlword + 2) {
            b.copy_from_slice(&controlword.to_le_bytes());
        }
        if let Some(b) = data.get_mut(l.torque..l.torque + 2) {
            b.copy_from_slice(&torque.0.to_le_bytes());
        }
        let id = 0x200 + 0x100 * (self.rpdo_n.max(1) - 1) + u16::from(self.node.get());
        // A predefined COB-ID (at most 0x57F) and at most 8 bytes: always a valid frame.
        Frame::new(id, &data[..n])
            .unwrap_or_else(|_| DriveRpdo { controlword, target_torque: torque }.encode(self.node))
    }

    /// Statusword, position counts and torque (0 when not mapped) from this drive's TPDO.
    fn decode_tpdo(&self, payload: &[u8]) -> Option<(u16, i32, i16)> {
        let l = self.tpdo;
        if payload.len() != l.len {
            return None;
        }
        let u16_at = |o: usize| payload.get(o..o + 2).map(|b| u16::from_le_bytes([b[0], b[1]]));
        let status = u16_at(l.statusword)?;
        let p = payload.get(l.position..l.position + 4)?;
        let position = i32::from_le_bytes([p[0], p[1], p[2], p[3]]);
        let torque = match l.torque {
            Some(o) => u16_at(o)? as i16,
            None => 0,
        };
        Some((status, position, torque))
    }
    fn sample(&self) -> Sample {
        Sample { node: self.node.get(), fresh: self.fresh, late: self.late }
    }
}

/// The output encoder, as the cycle last saw it.
#[derive(Debug, Clone, Copy)]
struct EncoderSlot {
    node: NodeId,
    counts_per_rev: u32,
    /// The reading at the output's zero (below `counts_per_rev`).
    zero_counts: u32,
    position_rad: f64,
    fresh: bool,
    late: bool,
    seen: bool,
    /// The length of the last TPDO that did not fit the expected mapping.
    bad_tpdo_len: Option<u8>,
    /// Its TPDO's number, and where the position value starts in it and its length.
    tpdo_n: u16,
    position_at: usize,
    tpdo_len: usize,
}

impl EncoderSlot {
    /// The position value (0x6004) from its TPDO.
    fn decode_tpdo(&self, payload: &[u8]) -> Option<u32> {
        if payload.len() != self.tpdo_len {
            return None;
        }
        let p = payload.get(self.position_at..self.position_at + 4)?;
        Some(u32::from_le_bytes([p[0], p[1], p[2], p[3]]))
    }
    fn sample(&self) -> Sample {
        Sample { node: self.node.get(), fresh: self.fresh, late: self.late }
    }
}

/// Settings of the cycle itself, from the config.
#[derive(Debug, Clone, Copy)]
struct Timing {
    window_ns: u64,
    heartbeat_ns: u64,
    bringup_timeout_ns: u64,
    in_position_rad: f64,
    master: NodeId,
}

/// How long the output must stay within tolerance before the axis reports in position.
const IN_POSITION_SETTLE_NS: u64 = 50_000_000;

/// The control thread's state.
pub struct Runner<B: CanBus, C: Clock, S: CoSim> {
    bus: B,
    clock: C,
    sim: S,
    ctl: Controller,
    timing: Timing,
    schedule: Schedule,
    drives: [Option<DriveSlot>; MAX_DRIVES],
    n: usize,
    encoder: EncoderSlot,
    bringup: BringUp,
    supervisor: Supervisor,
    transitions: Transitions,
    counters: Counters,
    health: HealthMonitor,
    publisher: Publisher,
    sink: Option<RecordSink>,
    commands: Option<rtrb::Consumer<Command>>,
    /// A second command ring, for the daemon's own reloads (SIGHUP) beside the API's.
    reloads: Option<rtrb::Consumer<Command>>,
    cycle: u64,
    next_heartbeat_ns: u64,
    axis_state: AxisState,
    last_fault: Option<(u8, FaultCode)>,
    /// `handle` is taking the frames queued before this cycle's SYNC: TPDOs among them are late.
    taking_late: bool,
    /// Configured mode (what enable and reset return to).
    mode: Mode,
    /// eps(y*) and delta(y*) tables, if the axis is calibrated.
    calibration: Option<crate::calibration_table::Table>,
    /// Consecutive cycles with the output within the in-position tolerance.
    in_tolerance_cycles: u32,
    last_error_class: u32,
    /// Members that rebooted or left operational during the run: `fault_reset` configures
    /// them again before their CiA 402 sequence.
    needs_config: [bool; SLOTS],
    /// After `fault_reset`: the slots being reset and configured again (one SDO step a cycle).
    reconfiguring: Option<[bool; SLOTS]>,
    /// Why the last re-configuration failed (`configuration_failed`), for the log.
    last_configuration_error: Option<DeviceError>,
    /// Reference each actuator to the output encoder at enable (`[axis] actuator_reference`).
    capture_offsets: bool,
    /// The seating of the current enable (capture only).
    seat: super::seat::Seat,
    /// What each device said it is, as last read (kept while a re-configuration reads it again).
    identities: [Option<DeviceIdentity>; SLOTS],
    /// The device's identity read since its bring-up last started over was handed out.
    identity_out: [bool; SLOTS],
    /// An experiment's torques went out last cycle (the law takes over bumplessly).
    experimenting: bool,
    /// Where the bring-up, the stop and the shutdown are: each runs one period a call, so
    /// several runners on one bus go through them together (`cycle::group`).
    bring_up_phase: BringUpPhase,
    /// Frames go to this runner's recording (false in a group that records its bus's frames
    /// itself, `cycle::group`: a frame is then recorded once, as it was on the bus).
    record_frames: bool,
    /// A `move_at` waiting for its deadline: target, velocity and acceleration limits, start.
    pending_move: Option<(f64, f64, f64, u64)>,
    stop_phase: StopPhase,
    shutdown_phase: ShutdownPhase,
}

/// The bring-up's parts, one period per [`Runner::bring_up_step`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum BringUpPhase {
    Idle,
    /// SDO configuration, until every device is configured; then NMT start.
    Configuring {
        t0_ns: u64,
    },
    /// The CiA 402 enable sequence through the RPDO controlword.
    Enabling {
        t0_ns: u64,
    },
    /// Seating and the ramp-in, through the cycle.
    RampIn {
        cycles_left: u64,
    },
    Done,
}

/// [`Runner::stop_and_disable`]'s parts, one period per [`Runner::stop_step`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum StopPhase {
    Idle,
    /// The profiled stop.
    Profile {
        cycles_left: u64,
    },
    /// The disable command (no period).
    Disable,
    /// The torque and the preload ramped out.
    Ramp {
        cycles_left: u64,
    },
}

/// [`Runner::shutdown`]'s parts, one period per [`Runner::shutdown_step`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum ShutdownPhase {
    Idle,
    ZeroEnabled,
    FirstDisable,
    /// The recording turns lossless (no period).
    Lossless {
        enabled: bool,
    },
    WaitOff {
        k: u32,
        skip_first: bool,
    },
    ConsumersOff,
    PreOperational,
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
        let mut torque_limit_nm = [0.0; MAX_DRIVES];
        let mut loss_coeff = [0.0; MAX_DRIVES];
        for (i, d) in cfg.axis.drives.iter().enumerate().take(MAX_DRIVES) {
            drives[i] = Some(DriveSlot {
                node: node(d.node_id)?,
                gear_ratio: d.gear_ratio,
                params: DriveParams::default(),
                state: State402::NotReadyToSwitchOn,
                position_rad: 0.0,
                raw_position_rad: 0.0,
                offset_rad: 0.0,
                torque_actual_nm: 0.0,
                torque_cmd_nm: 0.0,
                fresh: false,
                late: false,
                last_emcy: None,
                bad_tpdo_len: None,
                tpdo_n: d.tpdo.number,
                tpdo: d.tpdo.drive_tpdo(cfg.axis.position_object.index()),
                rpdo_n: d.rpdo.number,
                rpdo: d.rpdo.drive_rpdo(),
            });
            torque_limit_nm[i] = d.torque_limit_nm;
            loss_coeff[i] = d.motor_resistance_ohm / (d.gear_ratio * d.motor_torque_constant_nm_per_a).powi(2);
        }
        let n = cfg.axis.drives.len().min(MAX_DRIVES);
        let enc_node = node(cfg.axis.output_encoder.node_id)?;
        let s = &cfg.supervision;
        let master = node(cfg.daemon.node_id)?;
        let timing = Timing {
            window_ns: s.receive_window_ns,
            heartbeat_ns: u64::from(cfg.daemon.heartbeat_ms) * 1_000_000,
            bringup_timeout_ns: s.bringup_timeout_ns,
            in_position_rad: f64::from(cfg.axis.in_position_counts) * cfg.output_count_rad(),
            master,
        };
        let capture_offsets = cfg.axis.actuator_reference == ActuatorReference::Capture;
        let bringup = bring_up_for(cfg)?;
        let limits = Limits {
            missed_limit: s.missed_cycles_limit,
            stall_limit: s.stall_limit_cycles,
            overspeed_rad_s: s.overspeed_limit_rad_s,
            following_limit_rad: s.following_error_limit_rad,
            encoder_mismatch_limit_rad: s.encoder_mismatch_limit_rad,
            device_hb_timeout_ns: s.device_heartbeat_timeout_ns,
        };
        let ramp_step = if s.preload_ramp_ns == 0 {
            1.0
        } else {
            (cfg.daemon.period_ns as f64 / s.preload_ramp_ns as f64).min(1.0)
        };
        let start = clock.now_ns();
        Ok(Self {
            bus,
            clock,
            sim,
            ctl: Controller::new(cfg.control, 0.0),
            timing,
            schedule: Schedule::new(cfg.daemon.period_ns, start),
            drives,
            n,
            encoder: EncoderSlot {
                node: enc_node,
                counts_per_rev: cfg.axis.output_encoder.counts_per_rev,
                zero_counts: cfg.axis.output_encoder.zero_counts,
                position_rad: 0.0,
                fresh: false,
                late: false,
                seen: false,
                bad_tpdo_len: None,
                tpdo_n: cfg.axis.output_encoder.tpdo.number,
                position_at: cfg.axis.output_encoder.tpdo.encoder_tpdo().0,
                tpdo_len: cfg.axis.output_encoder.tpdo.encoder_tpdo().1,
            },
            bringup,
            supervisor: Supervisor::new(limits, s.policy, n, start),
            transitions: Transitions::new(n, ramp_step, torque_limit_nm),
            counters: Counters::default(),
            health: HealthMonitor::new(loss_coeff, torque_limit_nm, s.torque_difference_limit_nm),
            publisher: Publisher::default(),
            sink: None,
            commands: None,
            reloads: None,
            cycle: 0,
            next_heartbeat_ns: start,
            axis_state: AxisState::Starting,
            last_fault: None,
            taking_late: false,
            mode: cfg.axis.mode,
            calibration: None,
            in_tolerance_cycles: 0,
            last_error_class: 0,
            needs_config: [false; SLOTS],
            reconfiguring: None,
            last_configuration_error: None,
            capture_offsets,
            seat: super::seat::Seat::default(),
            identities: [None; SLOTS],
            identity_out: [false; SLOTS],
            experimenting: false,
            bring_up_phase: BringUpPhase::Idle,
            pending_move: None,
            record_frames: true,
            stop_phase: StopPhase::Idle,
            shutdown_phase: ShutdownPhase::Idle,
        })
    }

    // ---- frame I/O ----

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

    /// Send `frame`; a refusal is recorded and counted (the error is a plain value: nothing
    /// here formats or allocates), bus-off faults the axis.
    fn send(&mut self, frame: Frame) {
        let t_ns = self.now();
        let failed = |error| Record::SendFailed(SendFailure { t_ns, frame, error });
        match self.bus.send(&frame) {
            Ok(()) => {
                if self.record_frames {
                    self.record(Record::Frame(FrameRecord {
                        t_ns,
                        direction: Direction::Tx,
                        frame,
                        kernel_ts_ns: None,
                    }))
                }
            }
            Err(BusError::BusOff) => {
                self.record(failed(SendError::BusOff));
                self.counters.tx_errors += 1;
                self.fault(0, FaultCode::BusOff);
            }
            Err(BusError::TxQueueFull(_)) => {
                self.record(failed(SendError::TxQueueFull));
                self.counters.tx_errors += 1;
                self.counters.tx_full_total += 1;
                self.supervisor.send_refused();
            }
            Err(_) => {
                self.record(failed(SendError::Other));
                self.counters.tx_errors += 1;
            }
        }
    }

    fn send_all(&mut self, out: Outbox) {
        for f in out.frames() {
            self.send(*f);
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

    /// Wait for the next deadline; returns it. A thread that overran serves the deadline it
    /// woke for and skips the ones that passed as well (see [`Schedule::woke`]).
    fn wait_next(&mut self) -> u64 {
        self.clock.wait_until(self.schedule.next_ns());
        let now = self.now();
        let wake = self.schedule.woke(now);
        self.counters.woke(wake.skipped);
        wake.deadline_ns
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
                Err(_) => {
                    self.counters.rx_errors += 1;
                    return;
                }
            }
        }
    }

    /// Frames the kernel dropped before this thread read them (its queue overflowed while the
    /// thread was starved): counted in the status and, each time the count grows, an
    /// `rx_dropped` event, so a recording with holes says so at the time they happened.
    fn note_rx_dropped(&mut self) {
        let total = self.bus.rx_dropped();
        if total > self.counters.rx_dropped {
            self.counters.rx_dropped = total;
            self.event(EventKind::RxDropped { total });
        }
    }

    /// Frames already queued before this cycle's SYNC cannot answer it: TPDOs among them are the
    /// previous cycle's, late. Taking them first updates the measurements (a sample one cycle old
    /// beats one two cycles old) without making them this cycle's fresh samples, and keeps them
    /// from satisfying this cycle's wait: otherwise the RPDOs go out before this cycle's TPDOs are
    /// in, overtake the lower-priority ones on the wire and make them late again, every cycle.
    fn take_late(&mut self) {
        self.counters.late_this_cycle = 0;
        self.taking_late = true;
        // An error (bus-off) is left to the SYNC's send and `collect`, which report it as before.
        while let Ok(Some(rx)) = self.bus.recv_queued() {
            self.handle(rx);
        }
        self.taking_late = false;
        self.counters.late_total += u64::from(self.counters.late_this_cycle);
    }

    fn all_fresh(&self) -> bool {
        self.encoder.fresh && self.drives.iter().take(self.n).flatten().all(|d| d.fresh)
    }

    fn handle(&mut self, rx: Received) {
        let t_ns = self.now();
        let frame = rx.frame;
        if self.record_frames {
            self.record(Record::Frame(FrameRecord {
                t_ns,
                direction: Direction::Rx,
                frame,
                kernel_ts_ns: rx.timestamp_ns,
            }));
        }
        if frame.is_error() {
            self.on_error_frame(frame.raw_id());
            return;
        }
        let Some(id) = frame.standard_id() else {
            self.counters.unexpected_frames += 1;
            return;
        };
        let payload = frame.payload();
        let late = self.taking_late;
        match cia301::classify(id) {
            // Any TPDO but the encoder's: a drive's, or unexpected.
            CobKind::Tpdo { n, node } if node != self.encoder.node.get() || u16::from(n) != self.encoder.tpdo_n => {
                let d = self
                    .drives
                    .iter_mut()
                    .take(self.n)
                    .flatten()
                    .find(|d| d.node.get() == node && d.tpdo_n == u16::from(n));
                match d.map(|d| (d.decode_tpdo(payload), d)) {
                    Some((Some((statusword, position, torque)), d)) => {
                        d.state = Statusword(statusword).state().unwrap_or(d.state);
                        d.raw_position_rad = f64::from(position) * d.params.rad_per_count;
                        d.position_rad = d.raw_position_rad + d.offset_rad;
                        d.torque_actual_nm = PerMille(torque).to_nm(d.params.rated_torque_mnm) * d.gear_ratio;
                        if late {
                            d.late = true;
                            self.counters.late_this_cycle += 1;
                        } else {
                            d.fresh = true;
                        }
                    }
                    Some((None, d)) => {
                        // At most 8 bytes.
                        d.bad_tpdo_len = Some(payload.len() as u8);
                        self.counters.unexpected_frames += 1;
                    }
                    None => self.counters.unexpected_frames += 1,
                }
            }
            CobKind::Tpdo { n, node } if node == self.encoder.node.get() && u16::from(n) == self.encoder.tpdo_n => {
                match self.encoder.decode_tpdo(payload) {
                    Some(position) => {
                        let e = EncoderTpdo { position };
                        let cpr = self.encoder.counts_per_rev;
                        // Centre of the count: unbiased against the true angle.
                        let count = std::f64::consts::TAU / f64::from(cpr);
                        // Counted from the output's zero (the config's); the first reading is
                        // taken within half a turn of it (counts_to_rad is signed).
                        let from_zero = (u64::from(e.position) + u64::from(cpr) - u64::from(self.encoder.zero_counts))
                            % u64::from(cpr.max(1));
                        // Below cpr, a u32.
                        let reading = cia406::counts_to_rad(from_zero as u32, cpr) + 0.5 * count;
                        // A single-turn reading jumps by a turn where the encoder's zero is; its zero
                        // is wherever it was mounted (random out of the box), so the axis may well
                        // cross it. Take the nearest turn to the last position: continuous while the
                        // output moves less than half a turn between samples.
                        self.encoder.position_rad = if self.encoder.seen {
                            let prev = self.encoder.position_rad;
                            let step = reading - prev;
                            prev + (step - std::f64::consts::TAU * (step / std::f64::consts::TAU).round())
                        } else {
                            reading
                        };
                        if late {
                            self.encoder.late = true;
                            self.counters.late_this_cycle += 1;
                        } else {
                            self.encoder.fresh = true;
                        }
                        self.encoder.seen = true;
                    }
                    None => {
                        // At most 8 bytes.
                        self.encoder.bad_tpdo_len = Some(payload.len() as u8);
                        self.counters.unexpected_frames += 1;
                    }
                }
            }
            CobKind::Emcy(node) if self.is_our_node(node) => match cia301::decode_emcy(payload) {
                Ok(e) => {
                    if let Some(d) = self.drives.iter_mut().take(self.n).flatten().find(|d| d.node.get() == node)
                        && !e.is_reset()
                    {
                        d.last_emcy = Some(e.code);
                    }
                    self.event(EventKind::Emcy { node_id: node, code: e.code, register: e.register });
                }
                Err(_) => self.counters.unexpected_frames += 1,
            },
            CobKind::SdoTx(node) if self.is_our_node(node) => {
                let now = self.now();
                self.bringup.on_sdo_frame(node, &frame, now);
            }
            CobKind::Heartbeat(node) if self.is_our_node(node) => {
                if let Ok(state) = cia301::decode_heartbeat(payload) {
                    self.bringup.on_heartbeat(node, state);
                    self.watch_nmt_state(node, state);
                    let now = self.now();
                    if let Some(slot) = self.slot_of(node) {
                        self.supervisor.heartbeat(slot, now);
                    }
                } else {
                    self.counters.unexpected_frames += 1;
                }
            }
            _ => self.counters.unexpected_frames += 1,
        }
    }

    fn is_our_node(&self, node: u8) -> bool {
        self.slot_of(node).is_some()
    }

    /// Device slot of a node: drives first, the encoder at ENCODER.
    fn slot_of(&self, node: u8) -> Option<usize> {
        if node == self.encoder.node.get() {
            return Some(ENCODER);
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

    /// One bring-up tick: wait a period, heartbeat, let the emulator run, take the replies.
    fn tick(&mut self) {
        let t = self.wait_next();
        self.send_heartbeat_if_due();
        self.sim.poll(t);
        self.collect(t, false);
        self.note_rx_dropped();
    }

    /// The first half of every cycle: wait for the deadline, take what came after the last
    /// window, send SYNC (and the heartbeat when due), let an embedded emulator run, collect the
    /// TPDOs. Returns the deadline.
    fn sync_and_collect(&mut self) -> u64 {
        let t = self.wait_next();
        self.schedule.synced(t);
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
        self.note_rx_dropped();
        t
    }

    /// One cycle of SYNC, TPDO collection and RPDO output. With `torques` the drives are kept
    /// enabled and commanded; without, they are stepped towards Operation enabled with zero
    /// torque (bring-up).
    fn exchange(&mut self, torques: Option<&[f64; MAX_DRIVES]>) -> u64 {
        let t = self.sync_and_collect();
        for i in 0..self.n {
            let Some(d) = self.drives[i].as_mut() else { continue };
            let (cw, torque_nm) = match torques {
                Some(tq) if self.axis_state == AxisState::Enabled => (Controlword::ENABLE_OPERATION, tq[i]),
                Some(_) => (Controlword::DISABLE_VOLTAGE, 0.0),
                None => (cia402::next_controlword(d.state, true), 0.0),
            };
            let pm = PerMille::from_nm(torque_nm / d.gear_ratio, d.params.rated_torque_mnm);
            d.torque_cmd_nm = pm.to_nm(d.params.rated_torque_mnm) * d.gear_ratio;
            let f = d.rpdo_frame(cw.0, pm);
            self.send(f);
        }
        t
    }

    /// The drives are enabled and the law's torque goes out.
    fn running(&self) -> bool {
        match self.axis_state {
            AxisState::Enabled | AxisState::Degraded | AxisState::Holding | AxisState::Disabling => true,
            // Seating pushes the enabled drives against each other: supervised like the rest.
            AxisState::Enabling => !self.transitions.enabling_drives() || self.seat.active(),
            _ => false,
        }
    }

    // ---- the cycle ----

    /// One cycle while running.
    pub fn run_cycle(&mut self) {
        self.run_cycle_inner(None);
    }

    /// One cycle with `experiment` stepped after the law: while the axis is enabled with no
    /// ramp in progress, its torques replace the law's, every supervision still on
    /// ([`super::experiment`]).
    pub fn run_cycle_with(&mut self, experiment: &mut dyn super::experiment::Experiment) {
        self.run_cycle_inner(Some(experiment));
    }

    fn run_cycle_inner(&mut self, experiment: Option<&mut dyn super::experiment::Experiment>) {
        // Commands first: a new target takes effect in this cycle's profile step.
        while let Some(cmd) = self.commands.as_mut().and_then(|c| c.pop().ok()) {
            self.handle_command(cmd);
        }
        while let Some(cmd) = self.reloads.as_mut().and_then(|c| c.pop().ok()) {
            self.handle_command(cmd);
        }
        self.start_pending_move();
        self.clock.entering_cycle(self.cycle);
        let t = self.sync_and_collect();
        // Sends refused since the last check (last cycle's RPDOs, this SYNC): a full queue
        // explains missing TPDOs, so it is judged first.
        if self.supervisor.sends_refused_too_long() && self.running() {
            self.fault(0, FaultCode::TxQueueFull);
        }
        if self.supervisor.stalled(self.schedule.skipped_in_row()) && self.running() {
            self.fault(0, FaultCode::ControlStalled);
        }
        self.supervise();
        self.watch_late();
        self.reconfigure_step();
        self.advance_state();

        // A late sample (the previous SYNC's) is new to the law but one cycle old; a fresh one
        // supersedes it.
        let mut inputs = Inputs {
            output_rad: self.encoder.position_rad,
            output_fresh: self.encoder.fresh,
            output_late: self.encoder.late && !self.encoder.fresh,
            ..Inputs::default()
        };
        for (i, d) in self.drives.iter().enumerate().take(self.n) {
            if let Some(d) = d {
                inputs.actuator_rad[i] = d.position_rad;
                inputs.actuator_fresh[i] = d.fresh;
                inputs.actuator_late[i] = d.late && !d.fresh;
            }
        }
        let dt = self.schedule.period_ns() as f64 * 1e-9;
        let mut out = self.ctl.step(&inputs, dt);
        let seating = self.seat_step(&mut out);
        let experimenting = !seating && self.experiment_step(experiment, &mut out);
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
        let settled = self.send_rpdos(&out.torque_nm, seating || experimenting, &mut missed);
        let ramping = self.transitions.slewing();
        let mut carrying = [false; MAX_DRIVES];
        for (i, c) in carrying.iter_mut().enumerate() {
            *c = self.supervisor.carrying(i);
        }
        let moving = !self.ctl.profile().done();
        let disabling = self.axis_state == AxisState::Disabling;
        self.transitions.end_cycle(moving, disabling, settled, &out.torque_nm, carrying);
        if !self.encoder.fresh {
            missed += 1;
        }
        self.counters.missed_total += u64::from(missed);
        self.update_health(dt);
        self.in_tolerance_cycles = if self.within_tolerance() { self.in_tolerance_cycles.saturating_add(1) } else { 0 };
        let stepped = self.clock.is_stepped();
        // From the wake-up, as documented: the deadline plus the lateness is when it woke (the
        // lateness is reported on its own; before, it was counted in both).
        let woke_ns = t + self.schedule.wake_late_ns();
        let compute_ns = if stepped { 0 } else { self.now().saturating_sub(woke_ns) };
        let wake_late_ns = if stepped { 0 } else { self.schedule.wake_late_ns() };
        if !stepped {
            self.counters.measured(wake_late_ns, compute_ns);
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
            late_frames: self.counters.late_this_cycle,
            skipped_deadlines: self.schedule.skipped_this_cycle(),
            axis_state: self.axis_state,
            health: self.health.health(),
            ramping,
        };
        for (i, d) in self.drives.iter().enumerate().take(self.n) {
            if let Some(d) = d {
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

    /// A coordinated move's share starts with the first cycle whose deadline reaches its start
    /// (every axis of the move serves the same deadline); dropped if the axis stopped taking
    /// moves meanwhile.
    fn start_pending_move(&mut self) {
        let Some((target_rad, v, a, start_ns)) = self.pending_move else { return };
        if !self.axis_state.accepts_moves() {
            self.pending_move = None;
        } else if self.schedule.next_ns() >= start_ns {
            self.pending_move = None;
            self.move_to(target_rad, v, a);
        }
    }

    /// One RPDO per drive: the law's torque `law_nm` (scaled, slew-limited) while running, the
    /// enable sequence's controlword while enabling, Disable voltage otherwise. Counts the drives
    /// whose TPDO did not come into `missed`; false when the slew limit held a torque back.
    fn send_rpdos(&mut self, law_nm: &[f64; MAX_DRIVES], seating: bool, missed: &mut u32) -> bool {
        let mut settled = true;
        for (i, law) in law_nm.iter().enumerate().take(self.n) {
            let Some(d) = self.drives[i] else { continue };
            if !d.fresh {
                *missed += 1;
            }
            // Asked per drive: a send refused with bus-off stops the axis in the middle.
            let (cw, wanted) = if self.running() {
                if self.supervisor.lost(i) {
                    (Controlword::DISABLE_VOLTAGE, 0.0)
                } else if seating {
                    // The seating's own torques, unscaled: no ramp has started yet.
                    (Controlword::ENABLE_OPERATION, *law)
                } else if self.supervisor.active()[i] {
                    (Controlword::ENABLE_OPERATION, law * self.transitions.torque_scale())
                } else {
                    (Controlword::ENABLE_OPERATION, 0.0)
                }
            } else if self.axis_state == AxisState::Enabling {
                (self.transitions.enable_controlword(i, d.state), 0.0)
            } else {
                (Controlword::DISABLE_VOLTAGE, 0.0)
            };
            let (torque_nm, held) = self.transitions.limit(i, cw, wanted);
            if held {
                settled = false;
            }
            let rated = d.params.rated_torque_mnm;
            let pm = PerMille::from_nm(torque_nm / d.gear_ratio, rated);
            let sent_nm = if cw == Controlword::ENABLE_OPERATION { pm.to_nm(rated) * d.gear_ratio } else { 0.0 };
            if let Some(slot) = self.drives[i].as_mut() {
                slot.torque_cmd_nm = sent_nm;
            }
            self.transitions.sent(i, cw, torque_nm);
            self.send(d.rpdo_frame(cw.0, pm));
        }
        settled
    }
}
