//! Plain-data records that leave the control thread.
//!
//! Everything here is `Copy` and fixed-size, so the control thread can push it into a
//! pre-allocated ring (`rtrb`) or a triple buffer without allocating or formatting. The
//! recorder and the API threads turn these into JSON.
//!
//! Depends on the control law's types ([`crate::control`]) and nothing else in the daemon; the
//! law must not depend on this module.

use std::fmt;

use tandem_drivers::Frame;
use tandem_drivers::cia402::State402;

// Defined with the control law (the lowest module: it depends on nothing in the daemon), kept
// here for the records' users.
pub use crate::control::{MAX_DRIVES, Mode};

/// Direction of a frame as seen by the daemon.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Direction {
    Tx,
    Rx,
}

impl Direction {
    pub fn name(self) -> &'static str {
        match self {
            Self::Tx => "tx",
            Self::Rx => "rx",
        }
    }
}

/// One frame sent or received by the daemon.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FrameRecord {
    /// Daemon clock (monotonic, or stepped) when the frame was sent or taken off the bus.
    pub t_ns: u64,
    pub direction: Direction,
    pub frame: Frame,
    /// Kernel receive timestamp (CLOCK_REALTIME ns), where SocketCAN gives one.
    pub kernel_ts_ns: Option<u64>,
}

/// Per-drive part of a cycle record.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct DriveCycle {
    /// Output-referred actuator position from the drive's own encoder.
    pub position_rad: f64,
    /// Reference given to this actuator's loop: y* + eps_i + delta.
    pub reference_rad: f64,
    pub eps_rad: f64,
    /// Torque commanded this cycle, output-referred.
    pub torque_cmd_nm: f64,
    /// Torque the drive reported, output-referred.
    pub torque_actual_nm: f64,
    pub state: State402,
    /// Whether this drive's TPDO arrived in this cycle's window.
    pub fresh: bool,
}

/// One control cycle.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct CycleRecord {
    pub cycle: u64,
    /// Daemon clock at the cycle's deadline.
    pub t_ns: u64,
    /// How late the thread woke after the deadline (0 under the stepped clock).
    pub wake_late_ns: u64,
    /// Time from wake-up to the last RPDO sent (0 under the stepped clock).
    pub compute_ns: u64,
    pub mode: Mode,
    /// Commanded final target y*.
    pub target_rad: f64,
    /// Profiled setpoint this cycle (what the loops track).
    pub setpoint_rad: f64,
    /// Output encoder position.
    pub output_rad: f64,
    pub delta_rad: f64,
    pub n_drives: u8,
    pub drives: [DriveCycle; MAX_DRIVES],
    /// TPDOs that did not arrive in this cycle's window.
    pub missed_frames: u32,
    /// TPDOs of the previous cycle that came after its window (each was counted missed there).
    pub late_frames: u32,
    /// Deadlines after this one that had passed too when the thread woke for it: skipped, not
    /// run (the next cycle's `t_ns` is that many periods further on).
    pub skipped_deadlines: u32,
    pub axis_state: AxisState,
    pub health: Health,
    /// The torque slew limit of a ramp (enable, disable, degrade, mode change) was on.
    pub ramping: bool,
}

/// Why something notable happened. Numbers only: the recorder writes the text.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum EventKind {
    /// Bring-up finished; every drive is in Operation enabled.
    DrivesEnabled,
    /// Drives were disabled by a shutdown request.
    DrivesDisabled,
    /// A new target was accepted.
    MoveAccepted { target_rad: f64 },
    /// A fault was detected; `policy` is what the axis did about it.
    Fault { node_id: u8, code: FaultCode, policy: Policy },
    /// A drive sent an EMCY (error code and error register).
    Emcy { node_id: u8, code: u16, register: u8 },
    /// The torque difference between the members went over its limit.
    TorqueDifference { torque_nm: f64 },
    /// A fault reset was requested; the enable sequence starts.
    FaultReset,
    /// The mode changed.
    ModeChanged { mode: Mode },
    /// New gains and limits were applied (SIGHUP).
    ParamsChanged,
    /// The bus reported an error frame (class bits of the Linux error id).
    BusErrorFrame { class: u32 },
    /// A device's TPDO came after the receive window `cycles` cycles in a row: the law runs on
    /// samples a cycle old (not a fault: the device is there).
    LateFrames { node_id: u8, cycles: u32 },
    /// The bus dropped frames from the daemon's full receive queue before the control thread
    /// read them (SocketCAN's SO_RXQ_OVFL); `total` since the socket opened.
    RxDropped { total: u64 },
    /// Drive `node_id` was referenced to the output encoder across its backlash at enable
    /// (cycle/seat.rs): the backlash it crossed, rad.
    Seated { node_id: u8, backlash_rad: f64 },
    /// Written by the recorder itself, first in the segment it resumes in: writing failed at
    /// `t_ns` (`errno` 0: not an OS error).
    RecordingFailed { errno: i32 },
    /// Written by the recorder right after [`EventKind::RecordingFailed`]: recording resumed,
    /// `lost` records were discarded while it could not write.
    RecordingResumed { lost: u64 },
}

impl EventKind {
    /// Events the recorder writes about itself, not the control thread (replay skips them).
    pub fn from_recorder(kind: &str) -> bool {
        matches!(kind, "recording_failed" | "recording_resumed")
    }
}

/// A command as the control thread took it from the API or a reload, or gave it itself on
/// the way out (stop, disable), whether it changed anything or not.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CommandRecord {
    pub t_ns: u64,
    pub command: Command,
}

/// Why a frame could not be sent.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SendError {
    /// The transmit queue was full (ENOBUFS).
    TxQueueFull,
    /// Bus-off or interface down.
    BusOff,
    /// Any other error of the bus.
    Other,
}

impl SendError {
    pub fn name(self) -> &'static str {
        match self {
            Self::TxQueueFull => "tx_queue_full",
            Self::BusOff => "bus_off",
            Self::Other => "other",
        }
    }
}

/// A frame the bus refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SendFailure {
    pub t_ns: u64,
    pub frame: Frame,
    pub error: SendError,
}

/// The recorder's health, as the status shows it. Read from atomics the recorder thread sets.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct RecordingStatus {
    /// A recording was asked for.
    pub enabled: bool,
    /// Records are being written (false while an I/O error keeps the recorder from writing).
    pub ok: bool,
    /// errno of the last write failure (0: none, or not an OS error).
    pub last_errno: i32,
    /// Records dropped because the ring was full.
    pub dropped: u64,
    /// Records discarded while the recorder could not write.
    pub lost: u64,
    /// Segment files opened so far.
    pub files: u64,
    /// Times writing failed.
    pub failures: u64,
}

/// What the axis does when one of its members fails (`[supervision] policy`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Policy {
    /// Every drive goes to torque off.
    #[default]
    StopAll,
    /// The healthy drives carry on (single, or preload among the rest), preload ramped out.
    Degrade,
    /// The healthy drives hold position; no new moves until reset.
    Hold,
}

impl Policy {
    pub fn name(self) -> &'static str {
        match self {
            Self::StopAll => "stop_all",
            Self::Degrade => "degrade",
            Self::Hold => "hold",
        }
    }
}

/// Figures worth watching on a preloaded axis, per cycle and accumulated.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Health {
    /// Largest minus smallest actual torque among the active members, output-referred.
    pub torque_difference_nm: f64,
    /// Times a member's torque changed sign (its pinion crossed the backlash), since start.
    pub backlash_crossings: u64,
    /// Torque the members spend pushing against each other this cycle, output-referred.
    pub preload_torque_nm: f64,
    /// Copper loss of that preload torque this cycle.
    pub preload_loss_w: f64,
    /// Its integral since start.
    pub preload_energy_j: f64,
}

/// Fault causes the supervision can name.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FaultCode {
    /// A drive's TPDO did not arrive in too many consecutive cycles.
    TpdoTimeout,
    /// The output encoder's TPDO did not arrive in too many consecutive cycles.
    EncoderTimeout,
    /// A drive reported the Fault state, with the EMCY error code if one came.
    DriveFault { emcy_code: u16 },
    /// A drive left Operation enabled without being told to.
    UnexpectedState,
    /// The bus reported bus-off or the interface went down.
    BusOff,
    /// A send failed because the transmit queue was full.
    TxQueueFull,
    /// Following error above its limit.
    FollowingError,
    /// A device's heartbeat did not come within its timeout.
    HeartbeatTimeout,
    /// The output encoder disagrees with every actuator by more than the limit (frozen or
    /// slipped encoder).
    EncoderMismatch,
    /// The control thread skipped `supervision.stall_limit_ms` of deadlines in a row (it woke
    /// that late): the drives held their last torque unwatched, so the axis stops, whatever the
    /// policy.
    ControlStalled,
    /// The output moved faster than `supervision.overspeed_limit_deg_s` between two encoder
    /// samples: a runaway (a loop gone unstable); the axis stops, whatever the policy.
    Overspeed,
    /// The control law gave a torque that is not a finite number (a NaN or infinite gain,
    /// limit or input): the axis stops, whatever the policy.
    LawNotFinite,
    /// A member sent its boot-up message during the run: it power-cycled or reset, and came
    /// back in its defaults (no 0x1016, no 0x6007, another mode, its PDOs as shipped).
    Rebooted,
    /// A member's heartbeat said stopped or pre-operational during the run: its PDOs stopped.
    NotOperational,
    /// Re-configuring the members after `fault_reset` failed (the bring-up error is logged).
    ConfigurationFailed,
    /// Another axis of the robot was stopped by a fault, and the robot's policy
    /// (`[robot] on_fault = "stop_all"`, the default) stops every axis.
    RobotStop,
}

impl FaultCode {
    /// Faults that leave nothing to hold with (no bus, a thread that cannot keep time, a law
    /// or an output out of bounds): the axis stops, whatever the policy.
    pub fn is_critical(self) -> bool {
        matches!(self, Self::BusOff | Self::TxQueueFull | Self::ControlStalled | Self::LawNotFinite | Self::Overspeed)
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::TpdoTimeout => "tpdo_timeout",
            Self::EncoderTimeout => "encoder_timeout",
            Self::DriveFault { .. } => "drive_fault",
            Self::UnexpectedState => "unexpected_state",
            Self::BusOff => "bus_off",
            Self::TxQueueFull => "tx_queue_full",
            Self::FollowingError => "following_error",
            Self::HeartbeatTimeout => "heartbeat_timeout",
            Self::EncoderMismatch => "encoder_mismatch",
            Self::ControlStalled => "control_stalled",
            Self::Overspeed => "overspeed",
            Self::LawNotFinite => "law_not_finite",
            Self::Rebooted => "rebooted",
            Self::NotOperational => "not_operational",
            Self::ConfigurationFailed => "configuration_failed",
            Self::RobotStop => "robot_stop",
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Event {
    pub t_ns: u64,
    pub kind: EventKind,
}

/// Longest device name (0x1008) the records carry; a longer one is cut.
pub const DEVICE_NAME_CAPACITY: usize = 32;

/// A device name as 0x1008 gave it: bytes, not yet text (decoding allocates, so it is done
/// where the name is shown, off the control thread).
#[derive(Clone, Copy, PartialEq, Eq, Default)]
pub struct DeviceName {
    bytes: [u8; DEVICE_NAME_CAPACITY],
    len: u8,
}

impl DeviceName {
    /// The first [`DEVICE_NAME_CAPACITY`] bytes of `name`. Copies only: for the control thread.
    pub fn new(name: &[u8]) -> Self {
        let mut bytes = [0u8; DEVICE_NAME_CAPACITY];
        let n = name.len().min(DEVICE_NAME_CAPACITY);
        bytes[..n].copy_from_slice(&name[..n]);
        // n <= DEVICE_NAME_CAPACITY = 32.
        Self { bytes, len: n as u8 }
    }

    pub fn as_bytes(&self) -> &[u8] {
        self.bytes.get(..usize::from(self.len)).unwrap_or(&[])
    }

    /// The name as text: UTF-8, lossily (a VISIBLE_STRING is ASCII; anything else is shown as
    /// U+FFFD), without the NULs some devices pad it with. `None` for no name (the device has
    /// no 0x1008, or an empty one). Allocates: never on the control thread.
    pub fn text(&self) -> Option<String> {
        let b = self.as_bytes();
        let end = b.iter().rposition(|&c| c != 0).map_or(0, |i| i + 1);
        (end > 0).then(|| String::from_utf8_lossy(&b[..end]).into_owned())
    }
}

impl fmt::Debug for DeviceName {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{:?}", String::from_utf8_lossy(self.as_bytes()))
    }
}

/// Which device of the axis.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum DeviceRole {
    /// Drive `i` of the configuration (0-based).
    Drive(u8),
    /// The output encoder.
    Encoder,
}

impl DeviceRole {
    pub fn name(self) -> &'static str {
        match self {
            Self::Drive(_) => "drive",
            Self::Encoder => "encoder",
        }
    }

    /// The drive's index in the configuration; `None` for the encoder.
    pub fn index(self) -> Option<u8> {
        match self {
            Self::Drive(i) => Some(i),
            Self::Encoder => None,
        }
    }
}

/// What a device said it is at bring-up: 0x1000, 0x1018:1/2/4 and 0x1008. `None` (and an
/// empty name): the device has no such object (they are optional in CiA 301, and the emulator's
/// `convenient` profile has none of them).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DeviceIdentity {
    pub role: DeviceRole,
    pub node_id: u8,
    pub device_type: u32,
    pub vendor_id: Option<u32>,
    pub product_code: Option<u32>,
    pub serial_number: Option<u32>,
    pub name: DeviceName,
}

impl fmt::Display for DeviceIdentity {
    /// One line for people (the daemon's log, `tandem-replay`'s summary). Off the control
    /// thread only.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let hex = |v: Option<u32>| v.map_or_else(|| "-".to_string(), |v| format!("0x{v:08X}"));
        write!(
            f,
            "{} node {}: device type 0x{:08X}, vendor id {}, product code {}, serial number {}, name {}",
            self.role.name(),
            self.node_id,
            self.device_type,
            hex(self.vendor_id),
            hex(self.product_code),
            hex(self.serial_number),
            self.name.text().map_or_else(|| "-".to_string(), |n| format!("{n:?}"))
        )
    }
}

/// A device's identity, as bring-up read it (again after each re-configuration). The recorder
/// writes it as a `tandem.device` Metadata record, not as a message.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct IdentityRecord {
    /// Daemon clock when bring-up had read it.
    pub t_ns: u64,
    pub identity: DeviceIdentity,
}

/// What the control thread hands to the recorder.
// Cycle is the big one and also the most frequent, so boxing it would only add an allocation.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Record {
    Frame(FrameRecord),
    Cycle(CycleRecord),
    Event(Event),
    Command(CommandRecord),
    SendFailed(SendFailure),
    Identity(IdentityRecord),
}

/// Per-drive part of the status.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct DriveStatus {
    pub node_id: u8,
    pub position_rad: f64,
    pub torque_nm: f64,
    pub state: State402,
    /// The last EMCY error code this drive sent (0 = none).
    pub last_emcy: u16,
    /// What the drive said it is, once bring-up has read it.
    pub identity: Option<DeviceIdentity>,
}

/// Overall axis state, as the API reports it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum AxisState {
    #[default]
    Starting,
    /// Running the CiA 402 enable sequence (after `enable` or `fault_reset`).
    Enabling,
    Enabled,
    /// A drive was lost; the healthy ones carry on (policy `degrade`). Moves are accepted.
    Degraded,
    /// The healthy drives hold position (policy `hold`); no moves until a reset.
    Holding,
    /// Every drive has its torque off (policy `stop_all`, or a fault no policy can survive).
    Faulted,
    /// Ramping the torque out before disabling.
    Disabling,
    ShuttingDown,
    Disabled,
}

impl AxisState {
    /// Whether the axis accepts new moves in this state.
    pub fn accepts_moves(self) -> bool {
        matches!(self, Self::Enabled | Self::Degraded)
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::Starting => "starting",
            Self::Enabling => "enabling",
            Self::Enabled => "enabled",
            Self::Degraded => "degraded",
            Self::Holding => "holding",
            Self::Faulted => "faulted",
            Self::Disabling => "disabling",
            Self::ShuttingDown => "shutting_down",
            Self::Disabled => "disabled",
        }
    }
}

/// The latest state of the axis, published every cycle through a triple buffer.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct StatusSnapshot {
    pub cycle: u64,
    pub t_ns: u64,
    pub axis_state: AxisState,
    pub mode: Mode,
    pub output_position_rad: f64,
    pub target_position_rad: f64,
    pub setpoint_rad: f64,
    pub delta_rad: f64,
    /// True once the profile has finished and the output is within tolerance of the target.
    pub in_position: bool,
    pub n_drives: u8,
    pub drives: [DriveStatus; MAX_DRIVES],
    pub last_fault: Option<(u8, FaultCode)>,
    pub missed_frames_total: u64,
    /// TPDOs that came after their cycle's window (a subset of the missed ones).
    pub late_frames_total: u64,
    pub recorder_dropped: u64,
    /// The recorder's health (all zero when nothing is recorded).
    pub recording: RecordingStatus,
    pub policy: Policy,
    pub health: Health,
    /// Frames that matched no device of the axis (garbage, other nodes).
    pub unexpected_frames: u64,
    /// Sends refused with a full transmit queue.
    pub tx_queue_full: u64,
    /// Frames the bus dropped from the daemon's full receive queue, since it opened.
    pub rx_dropped: u64,
    /// Receives that failed with an OS error other than bus-off.
    pub rx_errors: u64,
    /// Drives still carrying the axis, as a bit mask of drive indices.
    pub active_drives: u8,
    /// The output encoder is in use (false after it was lost, until a reset).
    pub encoder_ok: bool,
    pub encoder_node_id: u8,
    /// What the output encoder said it is, once bring-up has read it.
    pub encoder_identity: Option<DeviceIdentity>,
    /// Cycle timing (0 under the stepped clock).
    pub timing: TimingSnapshot,
}

/// Loop timing, last and worst since start, ns.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct TimingSnapshot {
    pub wake_late_ns: u64,
    pub wake_late_max_ns: u64,
    pub compute_ns: u64,
    pub compute_max_ns: u64,
    /// Cycles whose deadline had already passed when the previous one ended (overruns).
    pub overruns: u64,
    /// Deadlines that were never run because the thread woke a period or more late: the
    /// drives saw no SYNC and no RPDO for them. Counted under every clock.
    pub skipped_deadlines: u64,
    /// The deadline the next cycle serves (the clock's time, ns). Between two snapshots it
    /// moves on by one period per cycle run plus one per deadline skipped, exactly.
    pub next_deadline_ns: u64,
}

/// Wake-up lateness histogram of the control thread, 1 µs bins up to 10 ms. Fixed size, so the
/// control thread can fill it without allocating.
#[derive(Debug, Clone)]
pub struct LatenessHistogram {
    bins: Box<[u32; LatenessHistogram::BINS]>,
    count: u64,
    max_ns: u64,
}

impl Default for LatenessHistogram {
    fn default() -> Self {
        Self { bins: Box::new([0; Self::BINS]), count: 0, max_ns: 0 }
    }
}

impl LatenessHistogram {
    pub const BINS: usize = 10_000;

    pub fn add(&mut self, late_ns: u64) {
        let bin = ((late_ns / 1000) as usize).min(Self::BINS - 1);
        self.bins[bin] = self.bins[bin].saturating_add(1);
        self.count += 1;
        self.max_ns = self.max_ns.max(late_ns);
    }

    pub fn count(&self) -> u64 {
        self.count
    }

    pub fn max_ns(&self) -> u64 {
        self.max_ns
    }

    /// The `q`-quantile (0..=1), as the upper edge of its 1 µs bin, ns.
    pub fn quantile_ns(&self, q: f64) -> u64 {
        if self.count == 0 {
            return 0;
        }
        let rank = ((q.clamp(0.0, 1.0) * self.count as f64).ceil() as u64).max(1);
        let mut seen = 0u64;
        for (i, n) in self.bins.iter().enumerate() {
            seen += u64::from(*n);
            if seen >= rank {
                return (i as u64 + 1) * 1000;
            }
        }
        self.max_ns
    }
}

/// Commands from the API to the control thread, through a bounded ring.
// SetParams is the big one; boxing it would allocate on the way into a pre-allocated ring.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Command {
    /// Move to an absolute output position (already checked against the limits). Limits of 0
    /// or less mean the axis defaults; larger ones are capped at the axis defaults.
    Move { target_rad: f64, velocity_limit_rad_s: f64, accel_limit_rad_s2: f64 },
    /// A [`Command::Move`] that starts with the first cycle whose deadline is at or after
    /// `start_ns` (the daemon's clock): the axes of a coordinated move get one each, with
    /// their limits scaled so they arrive together, and start in the same period.
    MoveAt { target_rad: f64, velocity_limit_rad_s: f64, accel_limit_rad_s2: f64, start_ns: u64 },
    /// Profiled stop at the axis deceleration; the drives stay enabled.
    Stop,
    /// Stop at the quick-stop deceleration (4x the axis deceleration); the drives stay enabled.
    QuickStop,
    /// Enable the drives through the CiA 402 sequence, preload ramped in.
    Enable,
    /// Ramp the preload and torque out, then disable the drives.
    Disable,
    /// Clear a fault: rising edge on the fault-reset bit, then the full enable sequence.
    FaultReset,
    /// Change the control mode (at rest or in motion; delta restarts).
    SetMode(Mode),
    /// New gains and limits that are safe to change in motion (SIGHUP).
    SetParams(LiveParams),
}

/// What a reload may change while the axis runs: the control law's gains and motion limits
/// (its mode, drive count, eps and torque limits stay), and the in-position and alarm limits.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LiveParams {
    pub control: crate::control::ControlParams,
    pub in_position_rad: f64,
    pub following_error_limit_rad: f64,
    pub torque_difference_limit_nm: f64,
}

impl Command {
    /// A plain move with the axis' own limits.
    pub fn move_to(target_rad: f64) -> Self {
        Self::Move { target_rad, velocity_limit_rad_s: 0.0, accel_limit_rad_s2: 0.0 }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_device_name_is_cut_at_its_capacity_and_shown_without_padding() {
        let long = [b'x'; DEVICE_NAME_CAPACITY + 5];
        assert_eq!(DeviceName::new(&long).as_bytes().len(), DEVICE_NAME_CAPACITY);
        assert_eq!(DeviceName::new(b"drive\0\0").text().as_deref(), Some("drive"));
        assert_eq!(DeviceName::new(b"\xFFok").text().as_deref(), Some("\u{FFFD}ok"));
        assert_eq!(DeviceName::new(b"").text(), None);
        assert_eq!(DeviceName::new(b"\0\0").text(), None);
    }

    #[test]
    fn an_identity_line_shows_absent_objects_as_dashes() {
        let id = DeviceIdentity {
            role: DeviceRole::Drive(0),
            node_id: 1,
            device_type: 0x0002_0192,
            vendor_id: Some(0x544E44),
            product_code: None,
            serial_number: None,
            name: DeviceName::new(b"a \"quoted\" name"),
        };
        assert_eq!(
            id.to_string(),
            "drive node 1: device type 0x00020192, vendor id 0x00544E44, product code -, serial number -, \
             name \"a \\\"quoted\\\" name\""
        );
    }
}
