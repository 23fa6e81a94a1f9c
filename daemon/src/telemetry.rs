//! Plain-data records that leave the control thread.
//!
//! Everything here is `Copy` and fixed-size, so the control thread can push it into a
//! pre-allocated ring (`rtrb`) or a triple buffer without allocating or formatting. The
//! recorder and the API threads turn these into JSON.

use tandem_drivers::Frame;
use tandem_drivers::cia402::State402;

/// Most drives one axis can have; fixed so records stay `Copy`.
pub const MAX_DRIVES: usize = 8;

/// Control modes (see DESIGN.md "Control modes").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Mode {
    Single,
    Preload,
    #[default]
    PreloadBias,
}

impl Mode {
    pub fn name(self) -> &'static str {
        match self {
            Self::Single => "single",
            Self::Preload => "preload",
            Self::PreloadBias => "preload_bias",
        }
    }
}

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
    /// A fault stopped the axis.
    Fault { node_id: u8, code: FaultCode },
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
}

impl FaultCode {
    pub fn name(self) -> &'static str {
        match self {
            Self::TpdoTimeout => "tpdo_timeout",
            Self::EncoderTimeout => "encoder_timeout",
            Self::DriveFault { .. } => "drive_fault",
            Self::UnexpectedState => "unexpected_state",
            Self::BusOff => "bus_off",
            Self::TxQueueFull => "tx_queue_full",
            Self::FollowingError => "following_error",
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Event {
    pub t_ns: u64,
    pub kind: EventKind,
}

/// What the control thread hands to the recorder.
// Cycle is the big one and also the most frequent, so boxing it would only add an allocation.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Record {
    Frame(FrameRecord),
    Cycle(CycleRecord),
    Event(Event),
}

/// Per-drive part of the status.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct DriveStatus {
    pub node_id: u8,
    pub position_rad: f64,
    pub torque_nm: f64,
    pub state: State402,
}

/// Overall axis state, as the API reports it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum AxisState {
    #[default]
    Starting,
    Enabled,
    Faulted,
    ShuttingDown,
    Disabled,
}

impl AxisState {
    pub fn name(self) -> &'static str {
        match self {
            Self::Starting => "starting",
            Self::Enabled => "enabled",
            Self::Faulted => "faulted",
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
    pub recorder_dropped: u64,
}

/// Commands from the API to the control thread, through a bounded ring.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Command {
    /// Move to an absolute output position (already checked against the limits).
    Move { target_rad: f64 },
}
