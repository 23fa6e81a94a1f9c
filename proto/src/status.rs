//! The `status` object, the events and the stream messages of a subscription.
//!
//! The field names are a stable contract within a protocol version (fields may be added). A
//! number that is not finite goes out as `null` and comes back as NaN (see [`nan`]).

use serde::{Deserialize, Deserializer, Serialize};
use serde_json::Value;

/// Reads a float sent as `null` (not finite at the daemon) as NaN.
pub fn nan<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
}

/// The `status` object.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Status {
    /// The axis's name, when the daemon runs several (absent with one).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub axis: Option<String>,
    pub cycle: u64,
    pub t_ns: u64,
    pub axis_state: String,
    pub accepts_moves: bool,
    pub mode: String,
    pub policy: String,
    #[serde(deserialize_with = "nan")]
    pub output_position_rad: f64,
    #[serde(deserialize_with = "nan")]
    pub target_position_rad: f64,
    #[serde(deserialize_with = "nan")]
    pub setpoint_rad: f64,
    #[serde(deserialize_with = "nan")]
    pub delta_rad: f64,
    pub in_position: bool,
    pub last_fault: Option<Fault>,
    pub missed_frames_total: u64,
    pub late_frames_total: u64,
    pub recorder_dropped: u64,
    pub recording: Recording,
    pub unexpected_frames: u64,
    pub tx_queue_full: u64,
    /// Frames the bus dropped from the daemon's full receive queue (SO_RXQ_OVFL).
    pub rx_dropped: u64,
    /// Receives that failed with an OS error other than bus-off.
    pub rx_errors: u64,
    pub health: Health,
    pub encoder_ok: bool,
    /// The output encoder: its node and what it said it is (absent from daemons before it).
    #[serde(default)]
    pub encoder: Option<Encoder>,
    pub timing: Timing,
    pub drives: Vec<Drive>,
}

/// What a device said it is at bring-up: 0x1000, 0x1018 and 0x1008. A `null` field: the
/// device has no such object (0x1018:2..4 and 0x1008 are optional in CiA 301).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Identity {
    /// 0x1000 (the low 16 bits are the profile: 402 for a drive, 406 for an encoder).
    pub device_type: u32,
    /// 0x1018:1.
    pub vendor_id: Option<u32>,
    /// 0x1018:2.
    pub product_code: Option<u32>,
    /// 0x1018:4.
    pub serial_number: Option<u32>,
    /// 0x1008, as text (bytes that are not UTF-8 shown as U+FFFD).
    pub device_name: Option<String>,
}

/// The output encoder.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Encoder {
    pub node_id: u8,
    /// `null` until bring-up has read it.
    pub identity: Option<Identity>,
}

/// A fault: the node it came from (0: the axis itself) and its code.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Fault {
    pub node_id: u8,
    pub code: String,
    /// The drive's EMCY code, for `drive_fault` only.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub emcy_code: Option<u16>,
}

/// The recorder's health.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Recording {
    /// A recording was asked for.
    pub enabled: bool,
    /// False while an I/O error keeps the recorder from writing.
    pub ok: bool,
    /// That error's text while not ok.
    pub error: Option<String>,
    /// The last failure's text, if any.
    pub last_error: Option<String>,
    pub dropped: u64,
    pub lost: u64,
    pub files: u64,
    pub failures: u64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Health {
    #[serde(deserialize_with = "nan")]
    pub torque_difference_nm: f64,
    pub backlash_crossings: u64,
    #[serde(deserialize_with = "nan")]
    pub preload_torque_nm: f64,
    #[serde(deserialize_with = "nan")]
    pub preload_loss_w: f64,
    #[serde(deserialize_with = "nan")]
    pub preload_energy_j: f64,
}

#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Timing {
    pub wake_late_ns: u64,
    pub wake_late_max_ns: u64,
    pub compute_ns: u64,
    pub compute_max_ns: u64,
    pub overruns: u64,
    pub skipped_deadlines: u64,
    pub next_deadline_ns: u64,
}

/// One drive of the axis.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Drive {
    pub node_id: u8,
    #[serde(deserialize_with = "nan")]
    pub position_rad: f64,
    #[serde(deserialize_with = "nan")]
    pub torque_nm: f64,
    /// CiA 402 state, snake_case (`operation_enabled`).
    pub state: String,
    pub active: bool,
    pub last_emcy: u16,
    /// `null` until bring-up has read it (absent from daemons before it).
    #[serde(default)]
    pub identity: Option<Identity>,
}

/// An event: something that changed between two successive status samples.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Event {
    pub cycle: u64,
    pub t_ns: u64,
    #[serde(flatten)]
    pub kind: EventKind,
}

/// What changed; tagged by `kind`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum EventKind {
    AxisState {
        from: String,
        to: String,
    },
    Mode {
        from: String,
        to: String,
    },
    Fault {
        fault: Fault,
        policy: String,
    },
    Target {
        #[serde(deserialize_with = "nan")]
        target_rad: f64,
    },
    InPosition {
        #[serde(deserialize_with = "nan")]
        target_rad: f64,
        #[serde(deserialize_with = "nan")]
        output_rad: f64,
    },
    Emcy {
        node_id: u8,
        code: u16,
    },
    DriveLost {
        node_id: u8,
    },
    DriveActive {
        node_id: u8,
    },
}

/// A telemetry message of a subscription.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Telemetry {
    /// The `subscribe` request's id.
    pub id: Value,
    /// Stream messages this client lost so far (its queue was full).
    pub dropped: u64,
    /// The axis it is about, when the daemon runs several.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub axis: Option<String>,
    pub telemetry: Status,
}

/// An event message of a subscription.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EventMessage {
    pub id: Value,
    pub dropped: u64,
    /// The axis it is about, when the daemon runs several.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub axis: Option<String>,
    pub event: Event,
}

/// Either stream message, as a client reads it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum StreamMessage {
    Telemetry(Box<Telemetry>),
    Event(EventMessage),
}
