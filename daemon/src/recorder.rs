//! The recorder: every CAN frame sent or received, every frame the bus refused, every control
//! cycle, every command and every event, written to MCAP segments.
//!
//! The control thread must never wait on a disk. It holds a [`RecordSink`], whose
//! [`push`](RecordSink::push) copies a plain [`Record`] into a pre-allocated `rtrb` ring and
//! returns; when the ring is full the record is dropped and counted. A thread named
//! `tandem-recorder` drains the ring, turns each record into JSON and writes it. When the ring is
//! empty the thread sleeps about 1 ms. [`Recorder::finish`] stops the thread, which drains what
//! is still queued, finishes the current segment and hands back [`RecorderStats`].
//!
//! # Segments
//!
//! Each segment is a whole MCAP file: header, one Metadata record named `tandem` (the `metadata`
//! pairs given to [`start`]: `config_toml`, `version`, `clock`, ..., plus `segment`), chunks
//! (`chunk_size_bytes` uncompressed, zstd unless turned off) holding the schemas, the five
//! channels and the messages, a `tandem_stats` Metadata record, the summary section and footer.
//! With `rotate_bytes` or `rotate_ns` set, a new segment starts after the cycle record that
//! reaches the limit ([`segment_path`] names them); `keep_files` and `keep_bytes` delete this
//! recording's oldest segments, never anything else. Sequence numbers continue across segments.
//!
//! # Channels
//!
//! Every channel has message encoding `json` and a `jsonschema` schema, so Foxglove can plot any
//! field. A message's log time and publish time are the record's `t_ns` (daemon clock).
//!
//! | topic              | schema             | one message per                                   |
//! |--------------------|--------------------|---------------------------------------------------|
//! | `/can/frames`      | `tandem.CanFrame`  | frame sent or received                            |
//! | `/can/send_errors` | `tandem.SendError` | frame the bus refused (full tx queue, bus-off)    |
//! | `/control/cycle`   | `tandem.Cycle`     | control cycle                                     |
//! | `/commands`        | `tandem.Command`   | command the control thread took                   |
//! | `/events`          | `tandem.Event`     | event (drives enabled or disabled, move, fault)   |
//!
//! Fields are written in a fixed order, so the message bytes are a pure function of the
//! records: two runs that record the same records produce byte-identical messages. Non-finite
//! floats are written as `null` (JSON has no NaN). docs/recording.md has every field.
//!
//! # Failure
//!
//! A write error does not panic and does not reach the control thread: the recorder thread
//! abandons the segment, raises the flag ([`RecordSink::status`]), keeps draining the ring and
//! counts what it discards as lost. Every `retry` it opens a new segment (if the file system has
//! `resume_free_bytes` free) that starts with a `recording_failed` and a `recording_resumed`
//! event. [`Recorder::finish`] returns the error only if the recorder never recovered.
//! [`crate::recording`] reads the files back, including files cut short by a crash.

use std::collections::{BTreeMap, VecDeque};
use std::fmt::Write as _;
use std::fs::File;
use std::io::{self, BufWriter, Seek, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicI32, AtomicU64, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use mcap::records::{MessageHeader, Metadata};
use mcap::{McapError, WriteOptions};
use serde::{Deserialize, Serialize};
use tandem_drivers::Frame;
use tandem_drivers::frame::{EFF_MASK, ERR_FLAG, RTR_FLAG};
use thiserror::Error;

use crate::control::ControlParams;
use crate::recording::Recording;
use crate::telemetry::{
    Command, CommandRecord, CycleRecord, DriveCycle, Event, EventKind, FaultCode, FrameRecord, LiveParams, MAX_DRIVES,
    Mode, Record, RecordingStatus,
};

/// Topic of the CAN frame channel.
pub const TOPIC_FRAMES: &str = "/can/frames";
/// Topic of the control cycle channel.
pub const TOPIC_CYCLE: &str = "/control/cycle";
/// Topic of the event channel.
pub const TOPIC_EVENTS: &str = "/events";
/// Topic of the command channel.
pub const TOPIC_COMMANDS: &str = "/commands";
/// Topic of the channel of frames the bus refused.
pub const TOPIC_SEND_ERRORS: &str = "/can/send_errors";
/// Topic of the API request log: who asked for what, and the answer.
pub const TOPIC_API: &str = "/api/requests";
/// Name of the MCAP Metadata record holding the run's metadata pairs.
pub const METADATA_NAME: &str = "tandem";

/// Name of the MCAP Metadata record the recorder writes last, with its counts.
pub const STATS_METADATA_NAME: &str = "tandem_stats";

/// Name of the recorder thread.
pub const THREAD_NAME: &str = "tandem-recorder";

/// How long the recorder thread sleeps when the ring is empty.
const IDLE_SLEEP: Duration = Duration::from_millis(1);

/// Buffer between the MCAP writer and the file.
const FILE_BUFFER_BYTES: usize = 64 * 1024;

const SCHEMA_FRAME: &str = r#"{
  "title": "tandem.CanFrame",
  "description": "One classic CAN frame sent (tx) or received (rx) by tandemd.",
  "type": "object",
  "properties": {
    "t_ns": {"type": "integer", "minimum": 0, "description": "Daemon clock when the frame was sent or taken off the bus, ns"},
    "direction": {"type": "string", "enum": ["tx", "rx"]},
    "id": {"type": "integer", "minimum": 0, "maximum": 536870911, "description": "Identifier without the EFF/RTR/ERR flag bits"},
    "extended": {"type": "boolean", "description": "29-bit identifier"},
    "rtr": {"type": "boolean", "description": "Remote frame"},
    "error": {"type": "boolean", "description": "Error frame"},
    "len": {"type": "integer", "minimum": 0, "maximum": 255, "description": "Data length code (0..=8 on a valid frame)"},
    "data": {"type": "string", "pattern": "^([0-9A-F]{2}){0,8}$", "description": "Payload bytes, upper-case hex"},
    "kernel_ts_ns": {"type": ["integer", "null"], "minimum": 0, "description": "Kernel receive timestamp (CLOCK_REALTIME), ns, where SocketCAN gave one"}
  },
  "required": ["t_ns", "direction", "id", "extended", "rtr", "error", "len", "data", "kernel_ts_ns"]
}"#;

const SCHEMA_CYCLE: &str = r#"{
  "title": "tandem.Cycle",
  "description": "One control cycle of tandemd. Non-finite numbers are written as null.",
  "type": "object",
  "properties": {
    "cycle": {"type": "integer", "minimum": 0, "description": "Cycle counter"},
    "t_ns": {"type": "integer", "minimum": 0, "description": "Daemon clock at the cycle's deadline, ns"},
    "wake_late_ns": {"type": "integer", "minimum": 0, "description": "How late the thread woke after the deadline, ns"},
    "compute_ns": {"type": "integer", "minimum": 0, "description": "Wake-up to last RPDO sent, ns"},
    "mode": {"type": "string", "enum": ["single", "preload", "preload_bias"]},
    "target_rad": {"type": ["number", "null"], "description": "Commanded final target y*, rad"},
    "setpoint_rad": {"type": ["number", "null"], "description": "Profiled setpoint this cycle, rad"},
    "output_rad": {"type": ["number", "null"], "description": "Output encoder position, rad"},
    "delta_rad": {"type": ["number", "null"], "description": "Preload offset delta, rad"},
    "missed_frames": {"type": "integer", "minimum": 0, "description": "TPDOs that did not arrive in this cycle's window"},
    "late_frames": {"type": "integer", "minimum": 0, "description": "TPDOs of the previous cycle that came after its window, taken before this cycle's SYNC (each was counted in that cycle's missed_frames); absent when 0"},
    "skipped_deadlines": {"type": "integer", "minimum": 0, "description": "Deadlines after this one that had passed too when the control thread woke for it: never run, the drives saw no SYNC or RPDO for them (the next cycle's t_ns is that many periods further on); absent when 0"},
    "axis_state": {"type": "string", "enum": ["starting", "enabling", "enabled", "degraded", "holding", "faulted", "disabling", "shutting_down", "disabled"]},
    "torque_difference_nm": {"type": ["number", "null"], "description": "Largest minus smallest actual torque of the active members, N m"},
    "backlash_crossings": {"type": "integer", "minimum": 0, "description": "Torque sign changes of members since start"},
    "preload_torque_nm": {"type": ["number", "null"], "description": "Torque the members spend against each other, N m"},
    "preload_loss_w": {"type": ["number", "null"], "description": "Copper loss of the preload torque, W"},
    "preload_energy_j": {"type": ["number", "null"], "description": "Integral of the preload loss since start, J"},
    "ramping": {"type": "boolean", "description": "A ramp's torque slew limit was on this cycle"},
    "drives": {
      "type": "array",
      "maxItems": 8,
      "description": "One entry per drive, in configuration order",
      "items": {
        "type": "object",
        "properties": {
          "position_rad": {"type": ["number", "null"], "description": "Output-referred actuator position, rad"},
          "reference_rad": {"type": ["number", "null"], "description": "Reference given to this actuator's loop, rad"},
          "eps_rad": {"type": ["number", "null"], "description": "Calibration offset eps_i, rad"},
          "torque_cmd_nm": {"type": ["number", "null"], "description": "Torque commanded this cycle, output-referred, N m"},
          "torque_actual_nm": {"type": ["number", "null"], "description": "Torque the drive reported, output-referred, N m"},
          "state": {"type": "string", "enum": ["not_ready_to_switch_on", "switch_on_disabled", "ready_to_switch_on", "switched_on", "operation_enabled", "quick_stop_active", "fault_reaction_active", "fault"]},
          "fresh": {"type": "boolean", "description": "The drive's TPDO arrived in this cycle's window"}
        },
        "required": ["position_rad", "reference_rad", "eps_rad", "torque_cmd_nm", "torque_actual_nm", "state", "fresh"]
      }
    }
  },
  "required": ["cycle", "t_ns", "wake_late_ns", "compute_ns", "mode", "target_rad", "setpoint_rad", "output_rad", "delta_rad", "missed_frames", "axis_state", "torque_difference_nm", "backlash_crossings", "preload_torque_nm", "preload_loss_w", "preload_energy_j", "ramping", "drives"]
}"#;

const SCHEMA_EVENT: &str = r#"{
  "title": "tandem.Event",
  "description": "Something notable that happened to the axis.",
  "type": "object",
  "properties": {
    "t_ns": {"type": "integer", "minimum": 0, "description": "Daemon clock, ns"},
    "kind": {"type": "string", "enum": ["drives_enabled", "drives_disabled", "move_accepted", "fault", "emcy", "torque_difference", "fault_reset", "mode_changed", "params_changed", "bus_error_frame", "late_frames", "recording_failed", "recording_resumed"]},
    "node_id": {"type": ["integer", "null"], "minimum": 0, "maximum": 255, "description": "Node concerned"},
    "code": {"type": ["string", "null"], "enum": ["tpdo_timeout", "encoder_timeout", "drive_fault", "unexpected_state", "bus_off", "tx_queue_full", "following_error", "heartbeat_timeout", "encoder_mismatch", "control_stalled", "overspeed", "law_not_finite", null]},
    "emcy_code": {"type": ["integer", "null"], "minimum": 0, "maximum": 65535, "description": "EMCY error code"},
    "emcy_register": {"type": ["integer", "null"], "minimum": 0, "maximum": 255, "description": "EMCY error register (0x1001)"},
    "policy": {"type": ["string", "null"], "enum": ["stop_all", "degrade", "hold", null], "description": "What the axis did about a fault"},
    "value": {"type": ["number", "null"], "description": "Torque difference (N m), error-frame class, errno (recording_failed) or records lost (recording_resumed), where the kind has one"},
    "target_rad": {"type": ["number", "null"], "description": "Accepted move target, rad"},
    "message": {"type": "string", "description": "One line for people"}
  },
  "required": ["t_ns", "kind", "node_id", "code", "emcy_code", "emcy_register", "policy", "value", "target_rad", "message"]
}"#;

const SCHEMA_COMMAND: &str = r#"{
  "title": "tandem.Command",
  "description": "A command the control thread took (from the API, a reload, or its own shutdown), whether it changed anything or not.",
  "type": "object",
  "properties": {
    "t_ns": {"type": "integer", "minimum": 0, "description": "Daemon clock when the control thread took the command, ns"},
    "command": {"type": "string", "enum": ["move", "stop", "quick_stop", "enable", "disable", "fault_reset", "set_mode", "set_params"]},
    "target_rad": {"type": ["number", "null"], "description": "move: target, rad"},
    "velocity_limit_rad_s": {"type": ["number", "null"], "description": "move: velocity limit, rad/s (0 or less = the axis default)"},
    "accel_limit_rad_s2": {"type": ["number", "null"], "description": "move: acceleration limit, rad/s^2 (0 or less = the axis default)"},
    "mode": {"type": ["string", "null"], "enum": ["single", "preload", "preload_bias", null], "description": "set_mode: the mode asked for"},
    "params": {"type": ["object", "null"], "description": "set_params: the control law's gains and limits (every field of ControlParams), in_position_rad, following_error_limit_rad, torque_difference_limit_nm"}
  },
  "required": ["t_ns", "command", "target_rad", "velocity_limit_rad_s", "accel_limit_rad_s2", "mode", "params"]
}"#;

const SCHEMA_API: &str = r#"{
  "title": "tandem.ApiRequest",
  "description": "A request a client sent over tandemd's socket that commands the axis or was refused, with the client's credentials and the reply. Status queries are not logged.",
  "type": "object",
  "properties": {
    "t_ns": {"type": "integer", "minimum": 0, "description": "CLOCK_MONOTONIC when the request was answered (the daemon clock)"},
    "conn": {"type": "integer", "minimum": 1, "description": "Connection number, counted from 1 since the daemon started"},
    "uid": {"type": "integer", "minimum": 0, "description": "Peer uid (SO_PEERCRED)"},
    "gid": {"type": "integer", "minimum": 0, "description": "Peer primary gid"},
    "pid": {"type": ["integer", "null"], "description": "Peer process id, where the kernel gave one"},
    "request": {"type": "string", "description": "The request line as received (cut at 1024 bytes)"},
    "reply": {"type": "string", "description": "ok, or the error code of the reply"},
    "message": {"type": ["string", "null"], "description": "The error message of a refused request"}
  },
  "required": ["t_ns", "conn", "uid", "gid", "pid", "request", "reply", "message"]
}"#;

const SCHEMA_SEND_ERROR: &str = r#"{
  "title": "tandem.SendError",
  "description": "A frame tandemd tried to send and the bus refused; it is not in /can/frames.",
  "type": "object",
  "properties": {
    "t_ns": {"type": "integer", "minimum": 0, "description": "Daemon clock when the send was tried, ns"},
    "reason": {"type": "string", "enum": ["tx_queue_full", "bus_off", "other"], "description": "tx_queue_full: ENOBUFS; bus_off: bus-off or interface down"},
    "id": {"type": "integer", "minimum": 0, "maximum": 536870911, "description": "Identifier without the EFF/RTR/ERR flag bits"},
    "extended": {"type": "boolean"},
    "rtr": {"type": "boolean"},
    "error": {"type": "boolean"},
    "len": {"type": "integer", "minimum": 0, "maximum": 255},
    "data": {"type": "string", "pattern": "^([0-9A-F]{2}){0,8}$", "description": "Payload bytes, upper-case hex"}
  },
  "required": ["t_ns", "reason", "id", "extended", "rtr", "error", "len", "data"]
}"#;

/// The channels, in the order they are added to each file.
const CHANNELS: [(&str, &str, &str); N_CHANNELS] = [
    (TOPIC_FRAMES, "tandem.CanFrame", SCHEMA_FRAME),
    (TOPIC_CYCLE, "tandem.Cycle", SCHEMA_CYCLE),
    (TOPIC_EVENTS, "tandem.Event", SCHEMA_EVENT),
    (TOPIC_COMMANDS, "tandem.Command", SCHEMA_COMMAND),
    (TOPIC_SEND_ERRORS, "tandem.SendError", SCHEMA_SEND_ERROR),
    (TOPIC_API, "tandem.ApiRequest", SCHEMA_API),
];

const N_CHANNELS: usize = 6;

/// Where and how to record.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RecorderConfig {
    /// The MCAP file to create (replaced if it exists). Missing parent folders are created.
    /// With rotation on, the segments are named after it (see [`segment_path`]).
    pub path: PathBuf,
    /// Records the ring holds before [`RecordSink::push`] starts dropping.
    pub queue_capacity: usize,
    /// Target uncompressed size of one MCAP chunk.
    pub chunk_size_bytes: u64,
    /// Compress chunks with zstd.
    pub compression: bool,
    /// Start a new segment once the current file holds this many bytes on disk (the chunk
    /// being filled is not counted, so a segment can pass it by up to one compressed chunk).
    pub rotate_bytes: Option<u64>,
    /// Start a new segment once the current one spans this much daemon-clock time.
    pub rotate_ns: Option<u64>,
    /// Keep at most this many segments of this recording, the current one included; the
    /// oldest are deleted.
    pub keep_files: Option<u64>,
    /// Keep at most this many bytes of segments of this recording; the oldest are deleted,
    /// never the current one.
    pub keep_bytes: Option<u64>,
    /// After a write error, how often (wall clock) the recorder tries to open a new segment.
    pub retry: Duration,
    /// Free space the file system must report before recording resumes on it.
    pub resume_free_bytes: u64,
}

impl RecorderConfig {
    /// Default ring capacity, in records.
    pub const DEFAULT_QUEUE_CAPACITY: usize = 65_536;
    /// Default chunk size: 1 MiB.
    pub const DEFAULT_CHUNK_SIZE_BYTES: u64 = 1024 * 1024;
    /// Default retry interval after a write error.
    pub const DEFAULT_RETRY: Duration = Duration::from_secs(1);

    /// The defaults: 65536 records queued, 1 MiB chunks, zstd on, no rotation, no retention
    /// limit, a retry every second after a write error once 2 chunks' worth of space is free.
    pub fn new(path: impl Into<PathBuf>) -> Self {
        Self {
            path: path.into(),
            queue_capacity: Self::DEFAULT_QUEUE_CAPACITY,
            chunk_size_bytes: Self::DEFAULT_CHUNK_SIZE_BYTES,
            compression: true,
            rotate_bytes: None,
            rotate_ns: None,
            keep_files: None,
            keep_bytes: None,
            retry: Self::DEFAULT_RETRY,
            resume_free_bytes: 2 * Self::DEFAULT_CHUNK_SIZE_BYTES,
        }
    }

    /// Whether the recording is split into numbered segments.
    pub fn rotates(&self) -> bool {
        self.rotate_bytes.is_some() || self.rotate_ns.is_some()
    }
}

/// The file of segment `index` of a recording at `base`. With rotation on, every segment is
/// numbered: `run.mcap` gives `run_000000.mcap`, `run_000001.mcap`, ... Without it, segment 0
/// is `base` itself, and the segments opened after a write error are `run_000001.mcap`, ...
/// Six digits and a common stem, so the names sort in time order.
pub fn segment_path(base: &Path, index: u64, rotates: bool) -> PathBuf {
    if !rotates && index == 0 {
        return base.to_owned();
    }
    let stem = base.file_stem().map_or_else(|| "recording".into(), |s| s.to_string_lossy().into_owned());
    let name = match base.extension() {
        Some(ext) => format!("{stem}_{index:06}.{}", ext.to_string_lossy()),
        None => format!("{stem}_{index:06}"),
    };
    base.with_file_name(name)
}

/// Counts from a finished recording (all its segments).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct RecorderStats {
    /// Messages written: `frames + cycles + events + commands + send_errors + api_requests`.
    pub messages: u64,
    pub frames: u64,
    pub cycles: u64,
    pub events: u64,
    pub commands: u64,
    pub send_errors: u64,
    /// API requests logged (from the API thread's own queue).
    pub api_requests: u64,
    /// Records dropped because the ring was full.
    pub dropped: u64,
    /// Records discarded while the recorder could not write (after an I/O error).
    pub lost: u64,
    /// Segment files opened.
    pub files: u64,
    /// Times writing failed.
    pub failures: u64,
    /// Bytes written to all segments (deleted ones included).
    pub bytes: u64,
}

/// Why recording could not start or did not finish cleanly.
#[derive(Debug, Error)]
pub enum RecorderError {
    #[error("invalid recorder config: {0}")]
    InvalidConfig(&'static str),
    #[error("cannot create the folder of recording {path}")]
    CreateDir {
        path: PathBuf,
        #[source]
        source: io::Error,
    },
    #[error("cannot create recording {path}")]
    Create {
        path: PathBuf,
        #[source]
        source: io::Error,
    },
    #[error("cannot write the MCAP header, metadata and channels of recording {path}")]
    Start {
        path: PathBuf,
        #[source]
        source: McapError,
    },
    #[error("cannot start the {THREAD_NAME} thread")]
    Spawn(#[source] io::Error),
    #[error("writing recording {path} failed after {messages} messages; later records were discarded")]
    Write {
        path: PathBuf,
        messages: u64,
        #[source]
        source: McapError,
    },
    #[error("encoding a record for recording {path} failed; later records were discarded")]
    Encode {
        path: PathBuf,
        #[source]
        source: serde_json::Error,
    },
    #[error("cannot flush and close recording {path}")]
    Close {
        path: PathBuf,
        #[source]
        source: io::Error,
    },
    #[error("the {THREAD_NAME} thread panicked")]
    ThreadPanicked,
}

impl RecorderError {
    /// The OS error number behind this error, where there is one.
    pub fn errno(&self) -> Option<i32> {
        match self {
            Self::CreateDir { source, .. } | Self::Create { source, .. } | Self::Close { source, .. } => {
                source.raw_os_error()
            }
            Self::Start { source, .. } | Self::Write { source, .. } => match source {
                McapError::Io(e) => e.raw_os_error(),
                _ => None,
            },
            _ => None,
        }
    }
}

/// What the recorder thread and the control thread share: counters and the health flag.
#[derive(Debug, Default)]
struct Shared {
    dropped: AtomicU64,
    failed: AtomicBool,
    last_errno: AtomicI32,
    lost: AtomicU64,
    files: AtomicU64,
    failures: AtomicU64,
}

/// One API request, as the API thread logs it (see [`ApiLog`]).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ApiRecord {
    /// CLOCK_MONOTONIC when the request was answered.
    pub t_ns: u64,
    pub conn: u64,
    pub uid: u32,
    pub gid: u32,
    pub pid: Option<i32>,
    /// The request line (the API cuts it at [`ApiRecord::MAX_REQUEST_BYTES`]).
    pub request: String,
    /// `ok`, or the reply's error code.
    pub reply: String,
    pub message: Option<String>,
}

impl ApiRecord {
    /// Longest request text kept.
    pub const MAX_REQUEST_BYTES: usize = 1024;
}

#[derive(Serialize)]
struct ApiMsg<'a> {
    t_ns: u64,
    conn: u64,
    uid: u32,
    gid: u32,
    pid: Option<i32>,
    request: &'a str,
    reply: &'a str,
    message: Option<&'a str>,
}

impl<'a> From<&'a ApiRecord> for ApiMsg<'a> {
    fn from(a: &'a ApiRecord) -> Self {
        Self {
            t_ns: a.t_ns,
            conn: a.conn,
            uid: a.uid,
            gid: a.gid,
            pid: a.pid,
            request: &a.request,
            reply: &a.reply,
            message: a.message.as_deref(),
        }
    }
}

/// Queue capacity of the API request log, in requests.
const API_QUEUE_CAPACITY: usize = 4096;

/// The API thread's end of the recorder: the request log of `/api/requests`. Cloned into every
/// connection; pushing never waits for the recorder (a full queue drops and counts). It is
/// never used on the control thread.
#[derive(Debug, Clone)]
pub struct ApiLog {
    producer: Arc<std::sync::Mutex<rtrb::Producer<ApiRecord>>>,
    dropped: Arc<AtomicU64>,
}

impl ApiLog {
    pub fn push(&self, record: ApiRecord) {
        let full = match self.producer.lock() {
            Ok(mut p) => p.push(record).is_err(),
            Err(_) => true,
        };
        if full {
            self.dropped.fetch_add(1, Ordering::Relaxed);
        }
    }

    /// Requests not logged because the queue was full.
    pub fn dropped(&self) -> u64 {
        self.dropped.load(Ordering::Relaxed)
    }
}

/// The control thread's end of the recorder: push records, never wait.
#[derive(Debug)]
pub struct RecordSink {
    producer: rtrb::Producer<Record>,
    shared: Arc<Shared>,
    /// Wait for room instead of dropping: only for the stepped clock, where no deadline
    /// exists and a lost record would make a run irreproducible.
    lossless: bool,
}

impl RecordSink {
    /// Queues `r` for the recorder, or drops and counts it if the ring is full. Never blocks,
    /// allocates or formats: the ring was allocated by [`start`] and `Record` is `Copy`.
    #[inline]
    pub fn push(&mut self, r: Record) {
        let mut r = r;
        loop {
            match self.producer.push(r) {
                Ok(()) => return,
                Err(rtrb::PushError::Full(back)) if self.lossless => {
                    r = back;
                    std::thread::yield_now();
                }
                Err(_) => {
                    self.shared.dropped.fetch_add(1, Ordering::Relaxed);
                    return;
                }
            }
        }
    }

    /// Make `push` wait for room instead of dropping. For stepped (simulated-time) runs, and
    /// for the end of a shutdown once every drive has zero torque (`Runner::shutdown`): a
    /// real-time control thread driving an axis must never wait on the recorder.
    pub fn set_lossless(&mut self, lossless: bool) {
        self.lossless = lossless;
    }

    /// Records dropped so far because the ring was full.
    pub fn dropped(&self) -> u64 {
        self.shared.dropped.load(Ordering::Relaxed)
    }

    /// The recorder's health now: a few relaxed atomic loads, nothing else.
    pub fn status(&self) -> RecordingStatus {
        let s = &self.shared;
        RecordingStatus {
            enabled: true,
            ok: !s.failed.load(Ordering::Relaxed),
            last_errno: s.last_errno.load(Ordering::Relaxed),
            dropped: s.dropped.load(Ordering::Relaxed),
            lost: s.lost.load(Ordering::Relaxed),
            files: s.files.load(Ordering::Relaxed),
            failures: s.failures.load(Ordering::Relaxed),
        }
    }
}

/// A sink whose records go to `consumer` instead of a file: for replay, which compares what a
/// re-run control law records with what the file holds, in the same process, and for tests
/// that read a run's records directly.
pub fn memory_sink(capacity: usize) -> (RecordSink, rtrb::Consumer<Record>) {
    let (producer, consumer) = rtrb::RingBuffer::new(capacity.max(1));
    (RecordSink { producer, shared: Arc::new(Shared::default()), lossless: false }, consumer)
}

/// The handle that owns the recorder thread. Dropping it finishes the file, best effort.
#[derive(Debug)]
pub struct Recorder {
    running: Option<Running>,
    shared: Arc<Shared>,
    api_log: ApiLog,
}

#[derive(Debug)]
struct Running {
    stop: Arc<AtomicBool>,
    thread: JoinHandle<Result<RecorderStats, RecorderError>>,
}

impl Recorder {
    /// The request log for the API thread (`/api/requests`).
    pub fn api_log(&self) -> ApiLog {
        self.api_log.clone()
    }

    /// Stops the thread after it has written everything still queued, finishes the current
    /// segment and returns the counts, or the error that keeps the recorder from writing now
    /// (a failure it recovered from is only counted in [`RecorderStats::failures`]).
    pub fn finish(mut self) -> Result<RecorderStats, RecorderError> {
        match self.running.take() {
            Some(running) => running.finish(),
            // `running` is only taken here and in Drop, and both consume the Recorder.
            None => Err(RecorderError::ThreadPanicked),
        }
    }

    /// Whether the recorder cannot write now (an I/O error it has not recovered from yet).
    pub fn write_failed(&self) -> bool {
        self.shared.failed.load(Ordering::Relaxed)
    }

    /// Segment files opened so far.
    pub fn files(&self) -> u64 {
        self.shared.files.load(Ordering::Relaxed)
    }
}

impl Running {
    fn finish(self) -> Result<RecorderStats, RecorderError> {
        self.stop.store(true, Ordering::Release);
        self.thread.thread().unpark();
        self.thread.join().map_err(|_| RecorderError::ThreadPanicked)?
    }
}

impl Drop for Recorder {
    fn drop(&mut self) {
        if let Some(running) = self.running.take()
            && let Err(err) = running.finish()
        {
            tracing::warn!(error = %err, "recording was not finished cleanly");
        }
    }
}

/// Opens the recording's first segment, writes the header, the `tandem` metadata, the schemas
/// and channels, and starts the `tandem-recorder` thread.
pub fn start(cfg: RecorderConfig, metadata: &[(&str, &str)]) -> Result<(RecordSink, Recorder), RecorderError> {
    start_with(FileOpener, cfg, metadata)
}

fn validate(cfg: &RecorderConfig) -> Result<(), RecorderError> {
    if cfg.queue_capacity == 0 {
        return Err(RecorderError::InvalidConfig("queue_capacity must be at least 1"));
    }
    // rtrb panics on a ring larger than isize::MAX bytes; refuse it here instead.
    let ring_bytes = cfg.queue_capacity.checked_mul(std::mem::size_of::<Record>());
    if ring_bytes.is_none_or(|b| b > isize::MAX as usize) {
        return Err(RecorderError::InvalidConfig("queue_capacity is too large"));
    }
    if cfg.chunk_size_bytes == 0 {
        return Err(RecorderError::InvalidConfig("chunk_size_bytes must be at least 1"));
    }
    if cfg.rotate_bytes == Some(0) || cfg.rotate_ns == Some(0) {
        return Err(RecorderError::InvalidConfig("a rotation limit must be above 0"));
    }
    if cfg.keep_files == Some(0) || cfg.keep_bytes == Some(0) {
        return Err(RecorderError::InvalidConfig("a retention limit must be above 0"));
    }
    Ok(())
}

/// The stream under the MCAP writer: a file in the daemon, an in-memory fake in tests.
trait Output: Write + Seek + Send + 'static {
    /// Makes everything written durable.
    fn close(&mut self) -> io::Result<()> {
        self.flush()
    }
    /// Like [`Output::close`], but the wait for the disk may happen on another thread: used at
    /// rotation, where an fsync of a full segment can take longer than the ring holds records.
    fn close_soon(&mut self) -> io::Result<()> {
        self.close()
    }
}

impl Output for BufWriter<File> {
    fn close(&mut self) -> io::Result<()> {
        self.flush()?;
        self.get_ref().sync_all()
    }
    fn close_soon(&mut self) -> io::Result<()> {
        self.flush()?;
        let file = self.get_ref().try_clone()?;
        let spawned = std::thread::Builder::new().name("tandem-rec-sync".into()).spawn(move || {
            if let Err(e) = file.sync_all() {
                tracing::warn!("recorder: fsync of a finished segment failed: {e}");
            }
        });
        match spawned {
            Ok(_) => Ok(()),
            // No thread to spare: wait here instead.
            Err(_) => self.get_ref().sync_all(),
        }
    }
}

/// Opens segment files.
trait Opener: Send + 'static {
    type Out: Output;
    /// Creates `path`; an existing file is replaced only if `replace` (the first segment, whose
    /// name was asked for), otherwise it is an `AlreadyExists` error and is left alone.
    fn open(&mut self, path: &Path, replace: bool) -> Result<Self::Out, RecorderError>;
    /// Bytes free for an unprivileged writer on the file system of `path`, if known.
    fn free_bytes(&self, _path: &Path) -> Option<u64> {
        None
    }
    /// Deletes a finished segment (retention).
    fn remove(&mut self, path: &Path) -> io::Result<()> {
        std::fs::remove_file(path)
    }
}

/// Real files, with missing folders created.
struct FileOpener;

impl Opener for FileOpener {
    type Out = BufWriter<File>;

    fn open(&mut self, path: &Path, replace: bool) -> Result<Self::Out, RecorderError> {
        open_file(path, replace)
    }

    fn free_bytes(&self, path: &Path) -> Option<u64> {
        let dir = path.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(Path::new("."));
        let s = nix::sys::statvfs::statvfs(dir).ok()?;
        Some(s.blocks_available().saturating_mul(s.fragment_size()))
    }
}

fn open_file(path: &Path, replace: bool) -> Result<BufWriter<File>, RecorderError> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|source| RecorderError::CreateDir { path: path.to_owned(), source })?;
    }
    let file = if replace { File::create(path) } else { File::create_new(path) }
        .map_err(|source| RecorderError::Create { path: path.to_owned(), source })?;
    Ok(BufWriter::with_capacity(FILE_BUFFER_BYTES, file))
}

/// Counts the bytes that reached the stream under the MCAP writer.
struct Counted<W> {
    inner: W,
    pos: u64,
    len: Arc<AtomicU64>,
}

impl<W: Write> Write for Counted<W> {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        let n = self.inner.write(buf)?;
        self.pos += n as u64;
        self.len.fetch_max(self.pos, Ordering::Relaxed);
        Ok(n)
    }
    fn flush(&mut self) -> io::Result<()> {
        self.inner.flush()
    }
}

impl<W: Seek> Seek for Counted<W> {
    fn seek(&mut self, pos: io::SeekFrom) -> io::Result<u64> {
        self.pos = self.inner.seek(pos)?;
        Ok(self.pos)
    }
}

fn write_options(cfg: &RecorderConfig) -> WriteOptions {
    WriteOptions::new()
        .library(format!("tandem {} (mcap-rs {})", env!("CARGO_PKG_VERSION"), mcap::VERSION))
        .use_chunks(true)
        .chunk_size(Some(cfg.chunk_size_bytes))
        .compression(cfg.compression.then_some(mcap::Compression::Zstd))
        // 0 = compress on the recorder thread itself; the default spawns one zstd worker per
        // physical CPU, which would compete with the control thread.
        .compression_threads(0)
}

/// One open segment.
struct Segment<W: Output> {
    writer: mcap::Writer<Counted<W>>,
    bytes: Arc<AtomicU64>,
    path: PathBuf,
    index: u64,
    channel_ids: [u16; N_CHANNELS],
    /// Log time of the first record written to it.
    first_t_ns: Option<u64>,
    counts: Counts,
}

/// Messages per channel.
#[derive(Debug, Clone, Copy, Default)]
struct Counts([u64; N_CHANNELS]);

impl Counts {
    fn total(&self) -> u64 {
        self.0.iter().sum()
    }
}

/// Creates segment `index`: header, `tandem` metadata (the caller's pairs and `segment`),
/// schemas and channels.
fn open_segment<O: Opener>(
    opener: &mut O,
    cfg: &RecorderConfig,
    metadata: &BTreeMap<String, String>,
    index: u64,
) -> Result<Segment<O::Out>, RecorderError> {
    let path = segment_path(&cfg.path, index, cfg.rotates());
    let out = opener.open(&path, index == 0)?;
    let bytes = Arc::new(AtomicU64::new(0));
    let counted = Counted { inner: out, pos: 0, len: Arc::clone(&bytes) };
    let start_err = |source| RecorderError::Start { path: path.clone(), source };
    let mut writer = write_options(cfg).create(counted).map_err(start_err)?;
    let mut pairs = metadata.clone();
    pairs.insert("segment".to_owned(), index.to_string());
    writer.write_metadata(&Metadata { name: METADATA_NAME.to_owned(), metadata: pairs }).map_err(start_err)?;
    let mut channel_ids = [0u16; N_CHANNELS];
    for (id, (topic, schema_name, schema)) in channel_ids.iter_mut().zip(CHANNELS) {
        let schema_id = writer.add_schema(schema_name, "jsonschema", schema.as_bytes()).map_err(start_err)?;
        *id = writer.add_channel(schema_id, topic, "json", &BTreeMap::new()).map_err(start_err)?;
    }
    Ok(Segment { writer, bytes, path, index, channel_ids, first_t_ns: None, counts: Counts::default() })
}

fn start_with<O: Opener>(
    mut opener: O,
    cfg: RecorderConfig,
    metadata: &[(&str, &str)],
) -> Result<(RecordSink, Recorder), RecorderError> {
    validate(&cfg)?;
    let metadata: BTreeMap<String, String> = metadata.iter().map(|&(k, v)| (k.to_owned(), v.to_owned())).collect();
    let segment = open_segment(&mut opener, &cfg, &metadata, 0)?;

    let (producer, consumer) = rtrb::RingBuffer::new(cfg.queue_capacity);
    let (api_producer, api_consumer) = rtrb::RingBuffer::new(API_QUEUE_CAPACITY);
    let api_log = ApiLog { producer: Arc::new(std::sync::Mutex::new(api_producer)), dropped: Arc::default() };
    let shared = Arc::new(Shared::default());
    shared.files.store(1, Ordering::Relaxed);
    let stop = Arc::new(AtomicBool::new(false));

    let worker = Worker {
        cfg,
        opener,
        metadata,
        segment: Some(segment),
        next_index: 1,
        finished: VecDeque::new(),
        sequences: [0; N_CHANNELS],
        encoder: Encoder::default(),
        buf: Vec::with_capacity(4096),
        stats: RecorderStats { files: 1, ..RecorderStats::default() },
        failure: None,
        shared: Arc::clone(&shared),
        last_was_cycle: false,
    };
    let thread = {
        let stop = Arc::clone(&stop);
        std::thread::Builder::new()
            .name(THREAD_NAME.to_owned())
            .spawn(move || worker.run(consumer, api_consumer, &stop))
            .map_err(RecorderError::Spawn)?
    };

    Ok((
        RecordSink { producer, shared: Arc::clone(&shared), lossless: false },
        Recorder { running: Some(Running { stop, thread }), shared, api_log },
    ))
}

/// Why the recorder is not writing, since when.
struct Failure {
    error: RecorderError,
    errno: i32,
    /// Log time of the record that could not be written.
    at_ns: u64,
    /// `stats.lost` when it failed.
    lost_before: u64,
    retry_at: Instant,
}

/// The recorder thread's state.
struct Worker<O: Opener> {
    cfg: RecorderConfig,
    opener: O,
    metadata: BTreeMap<String, String>,
    /// The segment being written; `None` while a failure keeps the recorder from writing.
    segment: Option<Segment<O::Out>>,
    next_index: u64,
    /// Finished (or abandoned) segments of this recording, oldest first, with their sizes.
    finished: VecDeque<(PathBuf, u64)>,
    /// Last sequence number used on each channel; continues across segments.
    sequences: [u32; N_CHANNELS],
    encoder: Encoder,
    buf: Vec<u8>,
    stats: RecorderStats,
    failure: Option<Failure>,
    shared: Arc<Shared>,
    /// The last record written was a cycle record: a segment may end here.
    last_was_cycle: bool,
}

impl<O: Opener> Worker<O> {
    fn run(
        mut self,
        mut consumer: rtrb::Consumer<Record>,
        mut api: rtrb::Consumer<ApiRecord>,
        stop: &AtomicBool,
    ) -> Result<RecorderStats, RecorderError> {
        loop {
            // Read the flag before counting what is queued: whatever was pushed before finish()
            // set it is in the ring by now, so the last pass takes it. Each pass takes only what
            // was queued when it began, so a producer that keeps pushing cannot hold off finish().
            let stopping = stop.load(Ordering::Acquire);
            let queued = consumer.slots();
            for _ in 0..queued {
                match consumer.pop() {
                    Ok(record) => self.write(&record),
                    Err(_) => break,
                }
            }
            let api_queued = api.slots();
            for _ in 0..api_queued {
                match api.pop() {
                    Ok(a) => self.write_api(&a),
                    Err(_) => break,
                }
            }
            let queued = queued + api_queued;
            if stopping {
                break;
            }
            if queued == 0 {
                std::thread::park_timeout(IDLE_SLEEP);
            }
        }
        self.stats.dropped = self.shared.dropped.load(Ordering::Relaxed);
        self.finish()
    }

    fn write(&mut self, record: &Record) {
        let t_ns = record_time(record);
        if !self.admit(t_ns) {
            return;
        }
        self.last_was_cycle = matches!(record, Record::Cycle(_));
        if let Err(err) = self.write_record(record) {
            self.fail(err, t_ns);
            self.stats.lost += 1;
            self.shared.lost.fetch_add(1, Ordering::Relaxed);
        }
    }

    /// One API request from the API thread's queue, through the same segments.
    fn write_api(&mut self, a: &ApiRecord) {
        if !self.admit(a.t_ns) {
            return;
        }
        let result = match self.segment.as_ref() {
            None => Ok(()),
            Some(seg) => {
                self.buf.clear();
                let path = seg.path.clone();
                serde_json::to_writer(&mut self.buf, &ApiMsg::from(a))
                    .map_err(|source| RecorderError::Encode { path, source })
                    .and_then(|()| self.put(ChannelIndex::Api, a.t_ns))
            }
        };
        if let Err(err) = result {
            self.fail(err, a.t_ns);
            self.stats.lost += 1;
            self.shared.lost.fetch_add(1, Ordering::Relaxed);
        }
    }

    /// Resumes or rotates as due before a message at `t_ns`; false if there is no segment to
    /// write it to (it is counted as lost).
    fn admit(&mut self, t_ns: u64) -> bool {
        if self.segment.is_none() {
            self.try_resume(t_ns);
        }
        if self.segment.is_none() {
            self.stats.lost += 1;
            self.shared.lost.fetch_add(1, Ordering::Relaxed);
            return false;
        }
        // A segment ends after a cycle record, so each starts with a cycle's frames and spans
        // [start, start + rotate_s); if no cycle record comes (bring-up), twice the limit ends
        // it anywhere.
        if (self.last_was_cycle && self.rotation_due(t_ns, 1)) || self.rotation_due(t_ns, 2) {
            self.rotate(t_ns);
            if self.segment.is_none() {
                self.stats.lost += 1;
                self.shared.lost.fetch_add(1, Ordering::Relaxed);
                return false;
            }
        }
        true
    }

    /// Encodes and writes one record to the open segment.
    fn write_record(&mut self, record: &Record) -> Result<(), RecorderError> {
        let Some(seg) = self.segment.as_mut() else { return Ok(()) };
        let (channel, t_ns) = self
            .encoder
            .encode(record, &mut self.buf)
            .map_err(|source| RecorderError::Encode { path: seg.path.clone(), source })?;
        self.put(channel, t_ns)
    }

    /// Writes the message in `self.buf` on `channel` to the open segment.
    fn put(&mut self, channel: ChannelIndex, t_ns: u64) -> Result<(), RecorderError> {
        let Some(seg) = self.segment.as_mut() else { return Ok(()) };
        let i = channel as usize;
        let sequence = self.sequences[i].wrapping_add(1);
        let header = MessageHeader { channel_id: seg.channel_ids[i], sequence, log_time: t_ns, publish_time: t_ns };
        seg.writer.write_to_known_channel(&header, &self.buf).map_err(|source| RecorderError::Write {
            path: seg.path.clone(),
            messages: self.stats.messages,
            source,
        })?;
        self.sequences[i] = sequence;
        seg.first_t_ns.get_or_insert(t_ns);
        seg.counts.0[i] += 1;
        self.stats.messages += 1;
        let count = match channel {
            ChannelIndex::Frames => &mut self.stats.frames,
            ChannelIndex::Cycle => &mut self.stats.cycles,
            ChannelIndex::Events => &mut self.stats.events,
            ChannelIndex::Commands => &mut self.stats.commands,
            ChannelIndex::SendErrors => &mut self.stats.send_errors,
            ChannelIndex::Api => &mut self.stats.api_requests,
        };
        *count += 1;
        Ok(())
    }

    fn rotation_due(&self, t_ns: u64, factor: u64) -> bool {
        let Some(seg) = self.segment.as_ref() else { return false };
        let bytes = seg.bytes.load(Ordering::Relaxed);
        self.cfg.rotate_bytes.is_some_and(|b| bytes >= b.saturating_mul(factor))
            || self
                .cfg
                .rotate_ns
                .is_some_and(|d| seg.first_t_ns.is_some_and(|f| t_ns.saturating_sub(f) >= d.saturating_mul(factor)))
    }

    /// Finishes the current segment and opens the next; then applies the retention limits.
    fn rotate(&mut self, t_ns: u64) {
        let Some(seg) = self.segment.take() else { return };
        match self.close_segment(seg, true) {
            Ok(()) => {}
            Err(err) => return self.fail(err, t_ns),
        }
        self.open_next(t_ns);
    }

    fn open_next(&mut self, t_ns: u64) {
        // A file that already has the next name is not ours: leave it, take the next number.
        let mut result = Err(RecorderError::InvalidConfig("no segment name left"));
        for _ in 0..1000 {
            let index = self.next_index;
            self.next_index += 1;
            result = open_segment(&mut self.opener, &self.cfg, &self.metadata, index);
            match &result {
                Err(RecorderError::Create { source, .. }) if source.kind() == io::ErrorKind::AlreadyExists => {}
                _ => break,
            }
        }
        match result {
            Ok(seg) => {
                self.segment = Some(seg);
                self.stats.files += 1;
                self.shared.files.fetch_add(1, Ordering::Relaxed);
                self.apply_retention();
            }
            Err(err) => {
                // Created, but the header did not go in: ours, with part of a header.
                if let RecorderError::Start { path, .. } = &err {
                    let size = std::fs::metadata(path).map_or(0, |m| m.len());
                    self.finished.push_back((path.clone(), size));
                }
                self.fail(err, t_ns);
            }
        }
    }

    /// Writes the segment's `tandem_stats`, its summary and footer, and closes the file.
    /// Writes the segment's trailer and summary and closes it; `soon`: the fsync may finish on
    /// another thread (rotation), else it is waited for (the end of the recording).
    fn close_segment(&mut self, mut seg: Segment<O::Out>, soon: bool) -> Result<(), RecorderError> {
        let path = seg.path.clone();
        let messages = self.stats.messages;
        let write_err = |source| RecorderError::Write { path: path.clone(), messages, source };
        let mut trailer = stats_metadata(&seg.counts, self.shared.dropped.load(Ordering::Relaxed));
        trailer.metadata.insert("lost".to_owned(), self.stats.lost.to_string());
        trailer.metadata.insert("segment".to_owned(), seg.index.to_string());
        let result = seg.writer.write_metadata(&trailer).map_err(write_err).and_then(|()| {
            seg.writer.finish().map_err(write_err)?;
            Ok(())
        });
        let size = seg.bytes.load(Ordering::Relaxed);
        self.finished.push_back((path.clone(), size));
        self.stats.bytes += size;
        result?;
        let mut out = seg.writer.into_inner().inner;
        let closed = if soon { out.close_soon() } else { out.close() };
        closed.map_err(|source| RecorderError::Close { path, source })
    }

    /// Deletes the oldest finished segments of this recording while it holds more files or
    /// bytes than allowed. The current segment is never deleted; nothing else is touched.
    fn apply_retention(&mut self) {
        let current = self.segment.as_ref().map_or(0, |s| s.bytes.load(Ordering::Relaxed));
        loop {
            let files = self.finished.len() as u64 + u64::from(self.segment.is_some());
            let bytes = current + self.finished.iter().map(|(_, b)| b).sum::<u64>();
            let over = self.cfg.keep_files.is_some_and(|k| files > k) || self.cfg.keep_bytes.is_some_and(|k| bytes > k);
            if !over {
                break;
            }
            let Some((path, _)) = self.finished.pop_front() else { break };
            if let Err(e) = self.opener.remove(&path) {
                tracing::warn!("retention: cannot delete old segment {}: {e}", path.display());
            }
        }
    }

    /// A write failed: abandon the segment (what reached the disk stays readable up to its last
    /// complete chunk), raise the flag and wait for the retry.
    fn fail(&mut self, err: RecorderError, t_ns: u64) {
        let errno = err.errno().unwrap_or(0);
        if let Some(seg) = self.segment.take() {
            let size = seg.bytes.load(Ordering::Relaxed);
            self.stats.bytes += size;
            self.finished.push_back((seg.path.clone(), size));
            // Dropping the writer tries to finish the file and ignores what fails.
            drop(seg);
        }
        self.shared.last_errno.store(errno, Ordering::Relaxed);
        self.shared.failed.store(true, Ordering::Relaxed);
        let retry_at = Instant::now() + self.cfg.retry;
        if let Some(f) = self.failure.as_mut() {
            // A retry that failed again: still the same outage.
            f.retry_at = retry_at;
            return;
        }
        tracing::warn!("recording stopped: {err}; retrying every {:?}", self.cfg.retry);
        self.stats.failures += 1;
        self.shared.failures.fetch_add(1, Ordering::Relaxed);
        self.failure = Some(Failure { error: err, errno, at_ns: t_ns, lost_before: self.stats.lost, retry_at });
    }

    /// After a failure, once the retry time has come and the file system has room: a new
    /// segment, starting with the events that tell what happened.
    fn try_resume(&mut self, t_ns: u64) {
        let Some(f) = self.failure.as_mut() else { return };
        let now = Instant::now();
        if now < f.retry_at {
            return;
        }
        f.retry_at = now + self.cfg.retry;
        let next = segment_path(&self.cfg.path, self.next_index, self.cfg.rotates());
        if self.opener.free_bytes(&next).is_some_and(|free| free < self.cfg.resume_free_bytes) {
            return;
        }
        self.open_next(t_ns);
        if self.segment.is_none() {
            return;
        }
        let Some((at_ns, errno, lost_before)) = self.failure.as_ref().map(|f| (f.at_ns, f.errno, f.lost_before)) else {
            return;
        };
        let lost = self.stats.lost - lost_before;
        let events = [
            Record::Event(Event { t_ns: at_ns, kind: EventKind::RecordingFailed { errno } }),
            Record::Event(Event { t_ns, kind: EventKind::RecordingResumed { lost } }),
        ];
        let mut result = Ok(());
        for e in &events {
            result = result.and_then(|()| self.write_record(e));
        }
        // Make sure the space is really there: the header and these events reach the disk now.
        if let Some(seg) = self.segment.as_mut()
            && result.is_ok()
        {
            let messages = self.stats.messages;
            result =
                seg.writer.flush().map_err(|source| RecorderError::Write { path: seg.path.clone(), messages, source });
        }
        match result {
            Ok(()) => {
                tracing::info!("recording resumed after {lost} records were lost");
                self.failure = None;
                self.shared.failed.store(false, Ordering::Relaxed);
            }
            Err(err) => self.fail(err, t_ns),
        }
    }

    fn finish(mut self) -> Result<RecorderStats, RecorderError> {
        match self.segment.take() {
            Some(seg) => {
                self.close_segment(seg, false)?;
                Ok(self.stats)
            }
            None => match self.failure.take() {
                Some(f) => Err(f.error),
                None => Ok(self.stats),
            },
        }
    }
}

fn record_time(r: &Record) -> u64 {
    match r {
        Record::Frame(f) => f.t_ns,
        Record::Cycle(c) => c.t_ns,
        Record::Event(e) => e.t_ns,
        Record::Command(c) => c.t_ns,
        Record::SendFailed(s) => s.t_ns,
    }
}

/// The `tandem_stats` Metadata record written last in each segment: what the recorder counted
/// in it, so a reader can tell a complete segment from one cut short, and one that lost
/// records to a full ring (`dropped` counts since the recording started).
fn stats_metadata(counts: &Counts, dropped: u64) -> Metadata {
    let c = &counts.0;
    let pairs = [
        ("messages", counts.total()),
        ("frames", c[0]),
        ("cycles", c[1]),
        ("events", c[2]),
        ("commands", c[3]),
        ("send_errors", c[4]),
        ("api_requests", c[5]),
        ("dropped", dropped),
    ];
    Metadata {
        name: STATS_METADATA_NAME.to_owned(),
        metadata: pairs.iter().map(|(k, v)| ((*k).to_owned(), v.to_string())).collect(),
    }
}

/// Writes `rec` as a new, finished MCAP file at `cfg.path`: the `tandem` metadata, the channels
/// and every message with its original log time and sequence number, chunked and compressed as
/// `cfg` says. This is how a file cut short by a crash becomes one that strict readers accept.
pub fn rewrite(rec: &Recording, cfg: &RecorderConfig) -> Result<RecorderStats, RecorderError> {
    validate(cfg)?;
    let path = &cfg.path;
    let out = open_file(path, true)?;
    let start_err = |source| RecorderError::Start { path: path.clone(), source };
    let mut writer = write_options(cfg).create(out).map_err(start_err)?;
    let metadata = Metadata { name: METADATA_NAME.to_owned(), metadata: rec.metadata.clone() };
    writer.write_metadata(&metadata).map_err(start_err)?;
    let mut channel_ids = [0u16; N_CHANNELS];
    for (id, (topic, schema_name, schema)) in channel_ids.iter_mut().zip(CHANNELS) {
        let schema_id = writer.add_schema(schema_name, "jsonschema", schema.as_bytes()).map_err(start_err)?;
        *id = writer.add_channel(schema_id, topic, "json", &BTreeMap::new()).map_err(start_err)?;
    }
    let mut counts = Counts::default();
    for m in &rec.messages {
        let Some(i) = CHANNELS.iter().position(|(t, _, _)| *t == m.topic) else { continue };
        let header = MessageHeader {
            channel_id: channel_ids[i],
            sequence: m.sequence,
            log_time: m.log_time,
            publish_time: m.log_time,
        };
        writer.write_to_known_channel(&header, &m.data).map_err(|source| RecorderError::Write {
            path: path.clone(),
            messages: counts.total(),
            source,
        })?;
        counts.0[i] += 1;
    }
    let write_err = |source| RecorderError::Write { path: path.clone(), messages: counts.total(), source };
    let dropped = rec.stats.get("dropped").and_then(|d| d.parse().ok()).unwrap_or(0);
    let mut trailer = stats_metadata(&counts, dropped);
    trailer.metadata.insert("recovered".to_owned(), "true".to_owned());
    writer.write_metadata(&trailer).map_err(write_err)?;
    writer.finish().map_err(write_err)?;
    let mut out = writer.into_inner();
    let close = |source| RecorderError::Close { path: path.clone(), source };
    let bytes = out.stream_position().map_err(close)?;
    out.close().map_err(close)?;
    let c = counts.0;
    Ok(RecorderStats {
        messages: counts.total(),
        frames: c[0],
        cycles: c[1],
        events: c[2],
        commands: c[3],
        send_errors: c[4],
        dropped,
        files: 1,
        bytes,
        ..RecorderStats::default()
    })
}

/// Index of a channel in [`CHANNELS`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum ChannelIndex {
    Frames = 0,
    Cycle = 1,
    Events = 2,
    Commands = 3,
    SendErrors = 4,
    Api = 5,
}

/// Turns records into message bytes, reusing its buffers.
#[derive(Debug, Default)]
pub(crate) struct Encoder {
    hex: String,
    text: String,
}

/// Appends `v` in decimal.
fn push_u64(out: &mut Vec<u8>, mut v: u64) {
    let mut buf = [0u8; 20];
    let mut i = buf.len();
    loop {
        i -= 1;
        buf[i] = b'0' + (v % 10) as u8;
        v /= 10;
        if v == 0 {
            break;
        }
    }
    out.extend_from_slice(&buf[i..]);
}

#[derive(Serialize)]
#[cfg(test)]
struct FrameMsg<'a> {
    t_ns: u64,
    direction: &'static str,
    id: u32,
    extended: bool,
    rtr: bool,
    error: bool,
    len: u8,
    data: &'a str,
    kernel_ts_ns: Option<u64>,
}

#[derive(Serialize)]
struct CycleMsg<'a> {
    cycle: u64,
    t_ns: u64,
    wake_late_ns: u64,
    compute_ns: u64,
    mode: &'static str,
    target_rad: f64,
    setpoint_rad: f64,
    output_rad: f64,
    delta_rad: f64,
    missed_frames: u32,
    /// Left out when 0, so that runs without late frames (every stepped run) are written as
    /// before and older recordings still verify byte for byte.
    #[serde(skip_serializing_if = "is_zero")]
    late_frames: u32,
    /// Left out when 0, for the same reason.
    #[serde(skip_serializing_if = "is_zero")]
    skipped_deadlines: u32,
    axis_state: &'static str,
    torque_difference_nm: f64,
    backlash_crossings: u64,
    preload_torque_nm: f64,
    preload_loss_w: f64,
    preload_energy_j: f64,
    ramping: bool,
    drives: &'a [DriveMsg],
}

#[derive(Serialize, Clone, Copy)]
struct DriveMsg {
    position_rad: f64,
    reference_rad: f64,
    eps_rad: f64,
    torque_cmd_nm: f64,
    torque_actual_nm: f64,
    state: &'static str,
    fresh: bool,
}

impl From<DriveCycle> for DriveMsg {
    fn from(d: DriveCycle) -> Self {
        Self {
            position_rad: d.position_rad,
            reference_rad: d.reference_rad,
            eps_rad: d.eps_rad,
            torque_cmd_nm: d.torque_cmd_nm,
            torque_actual_nm: d.torque_actual_nm,
            state: d.state.name(),
            fresh: d.fresh,
        }
    }
}

#[derive(Serialize)]
struct SendErrorMsg<'a> {
    t_ns: u64,
    reason: &'static str,
    id: u32,
    extended: bool,
    rtr: bool,
    error: bool,
    len: u8,
    data: &'a str,
}

/// A `/commands` message; read back by replay, so it also deserializes.
#[derive(Debug, Serialize, Deserialize, PartialEq)]
pub(crate) struct CommandMsg {
    pub t_ns: u64,
    pub command: String,
    pub target_rad: Option<f64>,
    pub velocity_limit_rad_s: Option<f64>,
    pub accel_limit_rad_s2: Option<f64>,
    pub mode: Option<Mode>,
    pub params: Option<ParamsMsg>,
}

/// [`LiveParams`], field for field.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq)]
pub(crate) struct ParamsMsg {
    mode: Mode,
    n_drives: usize,
    kp_nm_per_rad: f64,
    kd_nms_per_rad: f64,
    ki_single_nm_per_rad_s: f64,
    velocity_filter_hz: f64,
    eps_rad: [f64; MAX_DRIVES],
    alpha_per_s: f64,
    delta_limit_rad: f64,
    delta_kp: f64,
    delta_kd_s: f64,
    torque_limit_nm: [f64; MAX_DRIVES],
    velocity_limit_rad_s: f64,
    accel_limit_rad_s2: f64,
    position_min_rad: f64,
    position_max_rad: f64,
    in_position_rad: f64,
    following_error_limit_rad: f64,
    torque_difference_limit_nm: f64,
}

impl From<LiveParams> for ParamsMsg {
    fn from(lp: LiveParams) -> Self {
        let c = lp.control;
        Self {
            mode: c.mode,
            n_drives: c.n_drives,
            kp_nm_per_rad: c.kp_nm_per_rad,
            kd_nms_per_rad: c.kd_nms_per_rad,
            ki_single_nm_per_rad_s: c.ki_single_nm_per_rad_s,
            velocity_filter_hz: c.velocity_filter_hz,
            eps_rad: c.eps_rad,
            alpha_per_s: c.alpha_per_s,
            delta_limit_rad: c.delta_limit_rad,
            delta_kp: c.delta_kp,
            delta_kd_s: c.delta_kd_s,
            torque_limit_nm: c.torque_limit_nm,
            velocity_limit_rad_s: c.velocity_limit_rad_s,
            accel_limit_rad_s2: c.accel_limit_rad_s2,
            position_min_rad: c.position_min_rad,
            position_max_rad: c.position_max_rad,
            in_position_rad: lp.in_position_rad,
            following_error_limit_rad: lp.following_error_limit_rad,
            torque_difference_limit_nm: lp.torque_difference_limit_nm,
        }
    }
}

impl From<ParamsMsg> for LiveParams {
    fn from(p: ParamsMsg) -> Self {
        Self {
            control: ControlParams {
                mode: p.mode,
                n_drives: p.n_drives,
                kp_nm_per_rad: p.kp_nm_per_rad,
                kd_nms_per_rad: p.kd_nms_per_rad,
                ki_single_nm_per_rad_s: p.ki_single_nm_per_rad_s,
                velocity_filter_hz: p.velocity_filter_hz,
                eps_rad: p.eps_rad,
                alpha_per_s: p.alpha_per_s,
                delta_limit_rad: p.delta_limit_rad,
                delta_kp: p.delta_kp,
                delta_kd_s: p.delta_kd_s,
                torque_limit_nm: p.torque_limit_nm,
                velocity_limit_rad_s: p.velocity_limit_rad_s,
                accel_limit_rad_s2: p.accel_limit_rad_s2,
                position_min_rad: p.position_min_rad,
                position_max_rad: p.position_max_rad,
            },
            in_position_rad: p.in_position_rad,
            following_error_limit_rad: p.following_error_limit_rad,
            torque_difference_limit_nm: p.torque_difference_limit_nm,
        }
    }
}

impl CommandMsg {
    fn from_record(c: &CommandRecord) -> Self {
        let mut m = Self {
            t_ns: c.t_ns,
            command: String::new(),
            target_rad: None,
            velocity_limit_rad_s: None,
            accel_limit_rad_s2: None,
            mode: None,
            params: None,
        };
        let name = match c.command {
            Command::Move { target_rad, velocity_limit_rad_s, accel_limit_rad_s2 } => {
                m.target_rad = Some(target_rad);
                m.velocity_limit_rad_s = Some(velocity_limit_rad_s);
                m.accel_limit_rad_s2 = Some(accel_limit_rad_s2);
                "move"
            }
            Command::Stop => "stop",
            Command::QuickStop => "quick_stop",
            Command::Enable => "enable",
            Command::Disable => "disable",
            Command::FaultReset => "fault_reset",
            Command::SetMode(mode) => {
                m.mode = Some(mode);
                "set_mode"
            }
            Command::SetParams(lp) => {
                m.params = Some(lp.into());
                "set_params"
            }
        };
        m.command.push_str(name);
        m
    }

    /// The command this message records (`None`: a name or a field this build does not know).
    pub(crate) fn command(&self) -> Option<Command> {
        Some(match self.command.as_str() {
            "move" => Command::Move {
                target_rad: self.target_rad?,
                velocity_limit_rad_s: self.velocity_limit_rad_s.unwrap_or(0.0),
                accel_limit_rad_s2: self.accel_limit_rad_s2.unwrap_or(0.0),
            },
            "stop" => Command::Stop,
            "quick_stop" => Command::QuickStop,
            "enable" => Command::Enable,
            "disable" => Command::Disable,
            "fault_reset" => Command::FaultReset,
            "set_mode" => Command::SetMode(self.mode?),
            "set_params" => Command::SetParams(self.params?.into()),
            _ => return None,
        })
    }
}

#[derive(Serialize)]
struct EventMsg<'a> {
    t_ns: u64,
    kind: &'static str,
    node_id: Option<u8>,
    code: Option<&'static str>,
    emcy_code: Option<u16>,
    emcy_register: Option<u8>,
    policy: Option<&'static str>,
    value: Option<f64>,
    target_rad: Option<f64>,
    message: &'a str,
}

impl Encoder {
    /// Writes `record`'s JSON into `out` (cleared first); returns its channel and time.
    pub(crate) fn encode(
        &mut self,
        record: &Record,
        out: &mut Vec<u8>,
    ) -> Result<(ChannelIndex, u64), serde_json::Error> {
        out.clear();
        match record {
            Record::Frame(f) => {
                self.encode_frame(f, out)?;
                Ok((ChannelIndex::Frames, f.t_ns))
            }
            Record::Cycle(c) => {
                encode_cycle(c, out)?;
                Ok((ChannelIndex::Cycle, c.t_ns))
            }
            Record::Event(e) => {
                self.encode_event(e, out)?;
                Ok((ChannelIndex::Events, e.t_ns))
            }
            Record::Command(c) => {
                serde_json::to_writer(out, &CommandMsg::from_record(c))?;
                Ok((ChannelIndex::Commands, c.t_ns))
            }
            Record::SendFailed(f) => {
                self.hex_of(&f.frame);
                let fr = &f.frame;
                let msg = SendErrorMsg {
                    t_ns: f.t_ns,
                    reason: f.error.name(),
                    id: fr.id & EFF_MASK,
                    extended: fr.is_extended(),
                    rtr: fr.id & RTR_FLAG != 0,
                    error: fr.id & ERR_FLAG != 0,
                    len: fr.len,
                    data: &self.hex,
                };
                serde_json::to_writer(out, &msg)?;
                Ok((ChannelIndex::SendErrors, f.t_ns))
            }
        }
    }

    fn hex_of(&mut self, frame: &Frame) {
        const HEX: &[u8; 16] = b"0123456789ABCDEF";
        self.hex.clear();
        for &b in frame.payload() {
            self.hex.push(char::from(HEX[usize::from(b >> 4)]));
            self.hex.push(char::from(HEX[usize::from(b & 0x0F)]));
        }
    }

    /// The frame message, written by hand: it is most of the messages, and this is about
    /// twice as fast as serde for its nine fixed fields. The bytes are exactly serde's for
    /// [`FrameMsg`] (unit-tested), so files and replay comparisons do not change.
    fn encode_frame(&mut self, f: &FrameRecord, out: &mut Vec<u8>) -> serde_json::Result<()> {
        let frame: &Frame = &f.frame;
        self.hex_of(frame);
        let flag = |b: bool| if b { &b"true"[..] } else { &b"false"[..] };
        out.extend_from_slice(b"{\"t_ns\":");
        push_u64(out, f.t_ns);
        out.extend_from_slice(b",\"direction\":\"");
        out.extend_from_slice(f.direction.name().as_bytes());
        out.extend_from_slice(b"\",\"id\":");
        push_u64(out, u64::from(frame.id & EFF_MASK));
        out.extend_from_slice(b",\"extended\":");
        out.extend_from_slice(flag(frame.is_extended()));
        out.extend_from_slice(b",\"rtr\":");
        out.extend_from_slice(flag(frame.id & RTR_FLAG != 0));
        out.extend_from_slice(b",\"error\":");
        out.extend_from_slice(flag(frame.id & ERR_FLAG != 0));
        out.extend_from_slice(b",\"len\":");
        push_u64(out, u64::from(frame.len));
        out.extend_from_slice(b",\"data\":\"");
        out.extend_from_slice(self.hex.as_bytes());
        out.extend_from_slice(b"\",\"kernel_ts_ns\":");
        match f.kernel_ts_ns {
            Some(t) => push_u64(out, t),
            None => out.extend_from_slice(b"null"),
        }
        out.push(b'}');
        Ok(())
    }

    /// The frame message through serde: what [`Encoder::encode_frame`] must equal.
    #[cfg(test)]
    fn encode_frame_serde(&mut self, f: &FrameRecord, out: &mut Vec<u8>) -> serde_json::Result<()> {
        let frame: &Frame = &f.frame;
        self.hex_of(frame);
        let msg = FrameMsg {
            t_ns: f.t_ns,
            direction: f.direction.name(),
            // All identifier bits without the three flags, so any Frame value round-trips.
            id: frame.id & EFF_MASK,
            extended: frame.is_extended(),
            rtr: frame.id & RTR_FLAG != 0,
            error: frame.id & ERR_FLAG != 0,
            len: frame.len,
            data: &self.hex,
            kernel_ts_ns: f.kernel_ts_ns,
        };
        serde_json::to_writer(out, &msg)
    }

    fn encode_event(&mut self, e: &Event, out: &mut Vec<u8>) -> serde_json::Result<()> {
        self.text.clear();
        let mut emcy: Option<(u16, Option<u8>)> = None;
        let mut policy = None;
        let mut value = None;
        let (kind, node_id, code, target_rad) = match e.kind {
            EventKind::DrivesEnabled => {
                self.text.push_str("all drives in operation enabled");
                ("drives_enabled", None, None, None)
            }
            EventKind::DrivesDisabled => {
                self.text.push_str("drives disabled");
                ("drives_disabled", None, None, None)
            }
            EventKind::MoveAccepted { target_rad } => {
                // Writing to a String cannot fail.
                let _ = write!(self.text, "move to {target_rad:.6} rad accepted");
                ("move_accepted", None, None, Some(target_rad))
            }
            EventKind::Fault { node_id, code, policy: p } => {
                let _ = write!(self.text, "fault on node {node_id}: {}", fault_text(code));
                if let FaultCode::DriveFault { emcy_code } = code {
                    let _ = write!(
                        self.text,
                        " (EMCY 0x{emcy_code:04X}: {})",
                        tandem_drivers::cia301::emcy_code_text(emcy_code)
                    );
                    emcy = Some((emcy_code, None));
                }
                let _ = write!(self.text, "; policy {}", p.name());
                policy = Some(p.name());
                ("fault", Some(node_id), Some(code), None)
            }
            EventKind::Emcy { node_id, code, register } => {
                let _ = write!(
                    self.text,
                    "EMCY from node {node_id}: 0x{code:04X} ({}), error register 0x{register:02X}",
                    tandem_drivers::cia301::emcy_code_text(code)
                );
                emcy = Some((code, Some(register)));
                ("emcy", Some(node_id), None, None)
            }
            EventKind::TorqueDifference { torque_nm } => {
                let _ = write!(self.text, "torque difference between members {torque_nm:.3} N m is over its limit");
                value = Some(torque_nm);
                ("torque_difference", None, None, None)
            }
            EventKind::FaultReset => {
                self.text.push_str("fault reset requested; re-enabling through the CiA 402 sequence");
                ("fault_reset", None, None, None)
            }
            EventKind::ModeChanged { mode } => {
                let _ = write!(self.text, "mode is now {}", mode.name());
                ("mode_changed", None, None, None)
            }
            EventKind::ParamsChanged => {
                self.text.push_str("new gains and limits applied (reload)");
                ("params_changed", None, None, None)
            }
            EventKind::BusErrorFrame { class } => {
                let _ = write!(self.text, "CAN error frame, class 0x{class:03X}");
                value = Some(f64::from(class));
                ("bus_error_frame", None, None, None)
            }
            EventKind::LateFrames { node_id, cycles } => {
                let _ = write!(
                    self.text,
                    "TPDO from node {node_id} came after the receive window {cycles} cycles in a row; \
                     the control law runs on samples a cycle old (widen receive_window_us or lower the rate)"
                );
                value = Some(f64::from(cycles));
                ("late_frames", Some(node_id), None, None)
            }
            EventKind::RecordingFailed { errno } => {
                if errno == 0 {
                    self.text.push_str("recording failed (not an OS error); records were lost from here");
                } else {
                    let _ = write!(
                        self.text,
                        "recording failed: {}; records were lost from here",
                        io::Error::from_raw_os_error(errno)
                    );
                }
                value = Some(f64::from(errno));
                ("recording_failed", None, None, None)
            }
            EventKind::RecordingResumed { lost } => {
                let _ = write!(self.text, "recording resumed; {lost} records were lost");
                value = Some(lost as f64);
                ("recording_resumed", None, None, None)
            }
        };
        let emcy_code = emcy.map(|(c, _)| c);
        let emcy_register = emcy.and_then(|(_, r)| r);
        let msg = EventMsg {
            t_ns: e.t_ns,
            kind,
            node_id,
            code: code.map(FaultCode::name),
            emcy_code,
            emcy_register,
            policy,
            value,
            target_rad,
            message: &self.text,
        };
        serde_json::to_writer(out, &msg)
    }
}

fn is_zero(n: &u32) -> bool {
    *n == 0
}

fn encode_cycle(c: &CycleRecord, out: &mut Vec<u8>) -> serde_json::Result<()> {
    let drives = c.drives.map(DriveMsg::from);
    let n = usize::from(c.n_drives).min(drives.len());
    let msg = CycleMsg {
        cycle: c.cycle,
        t_ns: c.t_ns,
        wake_late_ns: c.wake_late_ns,
        compute_ns: c.compute_ns,
        mode: c.mode.name(),
        target_rad: c.target_rad,
        setpoint_rad: c.setpoint_rad,
        output_rad: c.output_rad,
        delta_rad: c.delta_rad,
        missed_frames: c.missed_frames,
        late_frames: c.late_frames,
        skipped_deadlines: c.skipped_deadlines,
        axis_state: c.axis_state.name(),
        torque_difference_nm: c.health.torque_difference_nm,
        backlash_crossings: c.health.backlash_crossings,
        preload_torque_nm: c.health.preload_torque_nm,
        preload_loss_w: c.health.preload_loss_w,
        preload_energy_j: c.health.preload_energy_j,
        ramping: c.ramping,
        drives: &drives[..n],
    };
    serde_json::to_writer(out, &msg)
}

fn fault_text(code: FaultCode) -> &'static str {
    match code {
        FaultCode::TpdoTimeout => "drive TPDO missing for too many cycles",
        FaultCode::EncoderTimeout => "output encoder TPDO missing for too many cycles",
        FaultCode::DriveFault { .. } => "drive reported Fault",
        FaultCode::UnexpectedState => "drive left operation enabled without being told to",
        FaultCode::BusOff => "CAN bus-off or interface down",
        FaultCode::TxQueueFull => "CAN transmit queue full",
        FaultCode::FollowingError => "following error above its limit",
        FaultCode::HeartbeatTimeout => "heartbeat not received within its timeout",
        FaultCode::EncoderMismatch => "output encoder disagrees with every actuator",
        FaultCode::ControlStalled => "control thread skipped too many deadlines in a row",
        FaultCode::Overspeed => "output faster than the overspeed limit",
        FaultCode::LawNotFinite => "control law gave a torque that is not a finite number",
    }
}

/// A path in the system temp folder unique to this process and call, for tests.
#[cfg(test)]
pub(crate) fn temp_path(tag: &str) -> PathBuf {
    static NEXT: AtomicU64 = AtomicU64::new(0);
    let n = NEXT.fetch_add(1, Ordering::Relaxed);
    std::env::temp_dir().join(format!("tandem-recorder-test-{}-{n}-{tag}.mcap", std::process::id()))
}

/// Removes a test file; a file already gone is fine.
#[cfg(test)]
pub(crate) fn remove_quietly(path: &std::path::Path) {
    let _ = std::fs::remove_file(path);
}

#[cfg(test)]
// The workspace warns on unwrap/expect; a failing unwrap is how a test fails.
#[allow(clippy::unwrap_used, clippy::expect_used)]
pub(crate) mod tests {
    use super::*;
    use crate::recording;
    use crate::telemetry::{AxisState, Direction, Health, MAX_DRIVES, Mode, Policy};
    use tandem_drivers::cia402::State402;
    use tandem_drivers::frame::EFF_FLAG;

    #[test]
    fn the_hand_written_frame_message_is_byte_for_byte_serdes() {
        let mut rng = tandem_drivers::rng::SplitMix64::new(99);
        let mut enc = Encoder::default();
        let (mut a, mut b) = (Vec::new(), Vec::new());
        for k in 0..20_000u64 {
            let r = rng.next_u64();
            let flags = [0, EFF_FLAG, RTR_FLAG, ERR_FLAG, EFF_FLAG | RTR_FLAG][(r % 5) as usize];
            let id = if flags & EFF_FLAG != 0 { (r >> 8) as u32 & EFF_MASK } else { (r >> 8) as u32 & 0x7FF };
            let len = ((r >> 40) % 9) as u8;
            let frame = Frame { id: id | flags, len, data: ((r >> 3) ^ k).to_le_bytes() };
            let t_ns = match k % 4 {
                0 => 0,
                1 => u64::MAX,
                _ => rng.next_u64() >> (k % 60),
            };
            let f = FrameRecord {
                t_ns,
                direction: if k % 2 == 0 { Direction::Tx } else { Direction::Rx },
                frame,
                kernel_ts_ns: (k % 3 != 0).then(|| rng.next_u64() >> 1),
            };
            a.clear();
            b.clear();
            enc.encode_frame(&f, &mut a).unwrap();
            enc.encode_frame_serde(&f, &mut b).unwrap();
            assert_eq!(String::from_utf8_lossy(&a), String::from_utf8_lossy(&b));
        }
    }

    /// A deterministic mix of frames (most), cycles and events of every kind.
    pub(crate) fn sample_records(n: usize) -> Vec<Record> {
        let mut x: u64 = 0x2545_F491_4F6C_DD1D;
        let mut next = move || {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            x
        };
        let states = [State402::OperationEnabled, State402::SwitchOnDisabled, State402::Fault];
        let faults = [
            FaultCode::TpdoTimeout,
            FaultCode::EncoderTimeout,
            FaultCode::DriveFault { emcy_code: 0x2310 },
            FaultCode::UnexpectedState,
            FaultCode::BusOff,
            FaultCode::TxQueueFull,
            FaultCode::FollowingError,
            FaultCode::ControlStalled,
            FaultCode::LawNotFinite,
        ];
        (0..n)
            .map(|i| {
                let t_ns = 1_000_000 + i as u64 * 250_000;
                let r = next();
                match i % 10 {
                    0..=6 => {
                        let len = (r % 9) as usize;
                        let bytes = (r >> 8).to_le_bytes();
                        let id = match r % 4 {
                            0 => EFF_FLAG | ((r >> 16) as u32 & EFF_MASK),
                            1 => RTR_FLAG | 0x601,
                            _ => 0x180 + (r % 4) as u32,
                        };
                        let mut frame = Frame::from_raw(id, &bytes[..len]).unwrap_or_default();
                        if frame.is_remote() {
                            frame.data = [0; 8];
                        }
                        Record::Frame(FrameRecord {
                            t_ns,
                            direction: if r % 3 == 0 { Direction::Tx } else { Direction::Rx },
                            frame,
                            kernel_ts_ns: (r % 5 != 0).then_some(r >> 3),
                        })
                    }
                    7 | 8 => {
                        let n_drives = (1 + r % MAX_DRIVES as u64) as u8;
                        let mut drives = [DriveCycle::default(); MAX_DRIVES];
                        for (k, d) in drives.iter_mut().enumerate() {
                            *d = DriveCycle {
                                position_rad: (r % 1000) as f64 * 1e-3 + k as f64,
                                reference_rad: 0.5 + k as f64 * 0.1,
                                eps_rad: -1e-4 * k as f64,
                                torque_cmd_nm: 1.25,
                                torque_actual_nm: -0.75,
                                state: states[(r as usize + k) % states.len()],
                                fresh: (r >> k) & 1 == 1,
                            };
                        }
                        Record::Cycle(CycleRecord {
                            cycle: i as u64,
                            t_ns,
                            wake_late_ns: r % 20_000,
                            compute_ns: r % 50_000,
                            mode: [Mode::Single, Mode::Preload, Mode::PreloadBias][i % 3],
                            target_rad: 1.5,
                            setpoint_rad: 1.0 / 3.0,
                            output_rad: if i % 90 == 7 { f64::NAN } else { 0.25 },
                            delta_rad: 0.001,
                            n_drives,
                            drives,
                            missed_frames: (r % 3) as u32,
                            late_frames: (r % 2) as u32,
                            skipped_deadlines: ((r >> 3) % 3) as u32,
                            axis_state: AxisState::Enabled,
                            health: Health { backlash_crossings: r % 7, preload_torque_nm: 1.5, ..Health::default() },
                            ramping: r % 2 == 0,
                        })
                    }
                    _ => {
                        let kind = match (i / 10) % 4 {
                            0 => EventKind::DrivesEnabled,
                            1 => EventKind::MoveAccepted { target_rad: -0.5 },
                            2 => EventKind::Fault {
                                node_id: (1 + r % 4) as u8,
                                code: faults[(i / 40) % faults.len()],
                                policy: Policy::Degrade,
                            },
                            _ => EventKind::DrivesDisabled,
                        };
                        Record::Event(Event { t_ns, kind })
                    }
                }
            })
            .collect()
    }

    /// serde_json without its `float_roundtrip` feature may parse a float 1 ulp off what was
    /// written; the written text is exact (the determinism test compares it).
    fn assert_close(got: &serde_json::Value, want: f64) {
        let got = got.as_f64().unwrap();
        assert!((got - want).abs() <= want.abs() * 4.0 * f64::EPSILON, "{got} vs {want}");
    }

    fn record_all(cfg: RecorderConfig, records: &[Record]) -> RecorderStats {
        let (mut sink, recorder) = start(cfg, &[("version", "test"), ("seed", "7")]).unwrap();
        for &r in records {
            sink.push(r);
        }
        recorder.finish().unwrap()
    }

    #[test]
    fn records_read_back_complete_and_in_order() {
        let path = temp_path("roundtrip");
        let records = sample_records(4000);
        let cfg = RecorderConfig { chunk_size_bytes: 16 * 1024, ..RecorderConfig::new(&path) };
        let stats = record_all(cfg, &records);

        let frames: Vec<FrameRecord> = records
            .iter()
            .filter_map(|r| match r {
                Record::Frame(f) => Some(*f),
                _ => None,
            })
            .collect();
        let cycles: Vec<CycleRecord> = records
            .iter()
            .filter_map(|r| match r {
                Record::Cycle(c) => Some(*c),
                _ => None,
            })
            .collect();
        let events: Vec<Event> = records
            .iter()
            .filter_map(|r| match r {
                Record::Event(e) => Some(*e),
                _ => None,
            })
            .collect();
        assert_eq!(stats.dropped, 0);
        assert_eq!(stats.messages, records.len() as u64);
        assert_eq!(stats.frames, frames.len() as u64);
        assert_eq!(stats.cycles, cycles.len() as u64);
        assert_eq!(stats.events, events.len() as u64);
        assert_eq!(stats.bytes, std::fs::metadata(&path).unwrap().len());

        let rec = recording::read(&path).unwrap();
        assert_eq!(rec.metadata.get("version").map(String::as_str), Some("test"));
        assert_eq!(rec.metadata.get("seed").map(String::as_str), Some("7"));
        assert_eq!(rec.messages.len(), records.len());

        assert_eq!(rec.frames.len(), frames.len());
        for (got, want) in rec.frames.iter().zip(&frames) {
            assert_eq!(got.t_ns, want.t_ns);
            assert_eq!(got.direction, want.direction);
            assert_eq!(got.frame, want.frame);
            assert_eq!(got.kernel_ts_ns, want.kernel_ts_ns);
        }

        assert_eq!(rec.cycles.len(), cycles.len());
        for (got, want) in rec.cycles.iter().zip(&cycles) {
            assert_eq!(got["cycle"], want.cycle);
            assert_eq!(got["t_ns"], want.t_ns);
            assert_eq!(got["mode"], want.mode.name());
            assert_eq!(got["missed_frames"], want.missed_frames);
            // Written only when not 0.
            assert_eq!(
                got.get("late_frames").and_then(serde_json::Value::as_u64).unwrap_or(0),
                u64::from(want.late_frames)
            );
            assert_eq!(
                got.get("skipped_deadlines").and_then(serde_json::Value::as_u64).unwrap_or(0),
                u64::from(want.skipped_deadlines)
            );
            assert_eq!(got.get("skipped_deadlines").is_some(), want.skipped_deadlines > 0);
            assert_eq!(got.get("late_frames").is_some(), want.late_frames > 0);
            assert_close(&got["setpoint_rad"], want.setpoint_rad);
            if want.output_rad.is_nan() {
                assert!(got["output_rad"].is_null());
            }
            let drives = got["drives"].as_array().unwrap();
            assert_eq!(drives.len(), usize::from(want.n_drives));
            for (d, w) in drives.iter().zip(&want.drives) {
                assert_close(&d["position_rad"], w.position_rad);
                assert_close(&d["reference_rad"], w.reference_rad);
                assert_close(&d["torque_actual_nm"], w.torque_actual_nm);
                assert_eq!(d["state"], w.state.name());
                assert_eq!(d["fresh"], w.fresh);
            }
        }

        assert_eq!(rec.events.len(), events.len());
        let mut kinds = std::collections::BTreeSet::new();
        for (got, want) in rec.events.iter().zip(&events) {
            assert_eq!(got["t_ns"], want.t_ns);
            kinds.insert(got["kind"].as_str().unwrap().to_owned());
            assert!(!got["message"].as_str().unwrap().is_empty());
            match want.kind {
                EventKind::Fault { node_id, code, policy } => {
                    assert_eq!(got["kind"], "fault");
                    assert_eq!(got["policy"], policy.name());
                    assert_eq!(got["node_id"], node_id);
                    assert_eq!(got["code"], code.name());
                    match code {
                        FaultCode::DriveFault { emcy_code } => {
                            assert_eq!(got["emcy_code"], emcy_code);
                            assert!(got["message"].as_str().unwrap().contains("0x2310"));
                        }
                        _ => assert!(got["emcy_code"].is_null()),
                    }
                }
                EventKind::MoveAccepted { target_rad } => {
                    assert_close(&got["target_rad"], target_rad);
                    assert!(got["node_id"].is_null() && got["code"].is_null());
                }
                _ => assert!(got["target_rad"].is_null() && got["code"].is_null()),
            }
        }
        assert_eq!(kinds.len(), 4, "{kinds:?}");

        // log time = t_ns; sequence counts from 1 on each channel.
        let mut seq: BTreeMap<&str, u32> = BTreeMap::new();
        for (m, r) in rec.messages.iter().zip(&records) {
            let t_ns = record_time(r);
            assert_eq!(m.log_time, t_ns);
            let s = seq.entry(m.topic.as_str()).or_insert(0);
            *s += 1;
            assert_eq!(m.sequence, *s, "{}", m.topic);
        }
        assert_eq!(seq.len(), 3);

        // Chunked, zstd, indexed, and the channels carry what Foxglove needs.
        let bytes = std::fs::read(&path).unwrap();
        let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
        assert!(summary.chunk_indexes.len() > 1);
        assert!(summary.chunk_indexes.iter().all(|c| c.compression == "zstd"));
        assert_eq!(summary.metadata_indexes.len(), 2, "tandem and tandem_stats");
        assert_eq!(summary.stats.unwrap().message_count, records.len() as u64);
        let mut channels: Vec<_> = summary.channels.values().collect();
        channels.sort_by_key(|c| c.id);
        for (ch, (topic, schema_name, schema)) in channels.iter().zip(CHANNELS) {
            assert_eq!(ch.topic, topic);
            assert_eq!(ch.message_encoding, "json");
            let s = ch.schema.as_ref().unwrap();
            assert_eq!((s.name.as_str(), s.encoding.as_str()), (schema_name, "jsonschema"));
            assert_eq!(&s.data[..], schema.as_bytes());
        }
        remove_quietly(&path);
    }

    #[test]
    fn same_records_give_identical_messages() {
        let records = sample_records(3000);
        let paths = [temp_path("det-a"), temp_path("det-b"), temp_path("det-c")];
        record_all(RecorderConfig::new(&paths[0]), &records);
        record_all(RecorderConfig::new(&paths[1]), &records);
        // Chunking and compression change the file, not the messages.
        record_all(
            RecorderConfig { chunk_size_bytes: 2048, compression: false, ..RecorderConfig::new(&paths[2]) },
            &records,
        );
        let runs: Vec<_> = paths.iter().map(|p| recording::read(p).unwrap().messages).collect();
        assert_eq!(runs[0].len(), records.len());
        assert!(runs[0] == runs[1], "same config, different messages");
        assert!(runs[0] == runs[2], "other chunking, different messages");
        for p in &paths {
            remove_quietly(p);
        }
    }

    #[test]
    fn a_full_queue_drops_and_counts_without_blocking() {
        let path = temp_path("tiny");
        let cfg = RecorderConfig { queue_capacity: 4, ..RecorderConfig::new(&path) };
        let (mut sink, recorder) = start(cfg, &[]).unwrap();
        let records = sample_records(20_000);
        for &r in &records {
            sink.push(r);
        }
        let dropped = sink.dropped();
        assert!(dropped > 0, "a 4-record ring took a 20000-record burst");
        let stats = recorder.finish().unwrap();
        assert_eq!(stats.dropped, dropped);
        assert_eq!(stats.messages + stats.dropped, records.len() as u64);
        let rec = recording::read(&path).unwrap();
        assert_eq!(rec.messages.len() as u64, stats.messages);
        remove_quietly(&path);
    }

    #[test]
    fn the_thread_is_named() {
        let path = temp_path("name");
        let (_sink, recorder) = start(RecorderConfig::new(&path), &[]).unwrap();
        let running = recorder.running.as_ref().unwrap();
        assert_eq!(running.thread.thread().name(), Some(THREAD_NAME));
        recorder.finish().unwrap();
        remove_quietly(&path);
    }

    #[test]
    fn drop_finishes_the_file() {
        let path = temp_path("drop");
        let records = sample_records(500);
        {
            let (mut sink, _recorder) = start(RecorderConfig::new(&path), &[("seed", "1")]).unwrap();
            for &r in &records {
                sink.push(r);
            }
        }
        let rec = recording::read(&path).unwrap();
        assert_eq!(rec.messages.len(), records.len());
        remove_quietly(&path);
    }

    #[test]
    fn creates_parent_folders() {
        let dir = temp_path("dir");
        let path = dir.join("a").join("b.mcap");
        let (_sink, recorder) = start(RecorderConfig::new(&path), &[]).unwrap();
        recorder.finish().unwrap();
        assert!(recording::read(&path).unwrap().messages.is_empty());
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn rejects_a_zero_sized_config() {
        let path = temp_path("bad-config");
        for cfg in [
            RecorderConfig { queue_capacity: 0, ..RecorderConfig::new(&path) },
            RecorderConfig { queue_capacity: usize::MAX, ..RecorderConfig::new(&path) },
            RecorderConfig { chunk_size_bytes: 0, ..RecorderConfig::new(&path) },
        ] {
            assert!(matches!(start(cfg, &[]), Err(RecorderError::InvalidConfig(_))));
        }
        assert!(!path.exists());
    }

    /// An in-memory stream whose writes fail once `fail` is set.
    struct FailingOutput {
        inner: io::Cursor<Vec<u8>>,
        fail: Arc<AtomicBool>,
    }

    impl Write for FailingOutput {
        fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
            if self.fail.load(Ordering::Relaxed) {
                return Err(io::Error::new(io::ErrorKind::StorageFull, "disk full"));
            }
            self.inner.write(buf)
        }
        fn flush(&mut self) -> io::Result<()> {
            Ok(())
        }
    }

    impl Seek for FailingOutput {
        fn seek(&mut self, pos: io::SeekFrom) -> io::Result<u64> {
            self.inner.seek(pos)
        }
    }

    impl Output for FailingOutput {}

    /// Opens in-memory streams that all fail once `fail` is set.
    struct FailingOpener {
        fail: Arc<AtomicBool>,
    }

    impl Opener for FailingOpener {
        type Out = FailingOutput;
        fn open(&mut self, _path: &Path, _replace: bool) -> Result<FailingOutput, RecorderError> {
            Ok(FailingOutput { inner: io::Cursor::new(Vec::new()), fail: Arc::clone(&self.fail) })
        }
    }

    /// Real files whose writes fail with ENOSPC while `fail` is set (the tmpfs test in
    /// tests/tests/recording_errors.rs does it with a real full disk, as root).
    struct FlakyFiles {
        fail: Arc<AtomicBool>,
    }

    struct FlakyFile {
        inner: BufWriter<File>,
        fail: Arc<AtomicBool>,
    }

    impl Write for FlakyFile {
        fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
            if self.fail.load(Ordering::Relaxed) {
                return Err(io::Error::from_raw_os_error(libc::ENOSPC));
            }
            self.inner.write(buf)
        }
        fn flush(&mut self) -> io::Result<()> {
            if self.fail.load(Ordering::Relaxed) {
                return Err(io::Error::from_raw_os_error(libc::ENOSPC));
            }
            self.inner.flush()
        }
    }

    impl Seek for FlakyFile {
        fn seek(&mut self, pos: io::SeekFrom) -> io::Result<u64> {
            self.inner.seek(pos)
        }
    }

    impl Output for FlakyFile {}

    impl Opener for FlakyFiles {
        type Out = FlakyFile;
        fn open(&mut self, path: &Path, replace: bool) -> Result<FlakyFile, RecorderError> {
            Ok(FlakyFile { inner: open_file(path, replace)?, fail: Arc::clone(&self.fail) })
        }
    }

    #[test]
    fn a_write_error_is_returned_and_the_queue_keeps_draining() {
        let fail = Arc::new(AtomicBool::new(false));
        let opener = FailingOpener { fail: Arc::clone(&fail) };
        let cfg = RecorderConfig {
            queue_capacity: 256,
            chunk_size_bytes: 512,
            compression: false,
            retry: Duration::from_millis(5),
            ..RecorderConfig::new("/nonexistent/failing.mcap")
        };
        let (mut sink, recorder) = start_with(opener, cfg, &[]).unwrap();
        fail.store(true, Ordering::Relaxed);

        let records = sample_records(200);
        let deadline = std::time::Instant::now() + Duration::from_secs(10);
        // Keep feeding until the thread notices the failure.
        while !recorder.write_failed() {
            assert!(std::time::Instant::now() < deadline, "no write error seen");
            for &r in &records {
                sink.push(r);
            }
            std::thread::sleep(Duration::from_millis(2));
        }
        // After the failure the thread still empties the ring: waiting for it to drain between
        // bursts means nothing is dropped.
        let dropped_before = sink.dropped();
        for _ in 0..20 {
            for &r in &records {
                sink.push(r);
            }
            while sink.producer.slots() < 256 {
                assert!(std::time::Instant::now() < deadline, "ring not drained");
                std::thread::sleep(Duration::from_millis(1));
            }
        }
        assert_eq!(sink.dropped(), dropped_before);
        match recorder.finish() {
            Err(RecorderError::Write { source, .. }) => {
                assert!(matches!(source, McapError::Io(_)), "{source:?}")
            }
            other => panic!("expected a write error, got {other:?}"),
        }
    }

    #[test]
    fn schemas_are_json_schemas_of_the_messages() {
        let mut enc = Encoder::default();
        let mut buf = Vec::new();
        let mut seen = [false; 3];
        for r in sample_records(100) {
            let (ch, _) = enc.encode(&r, &mut buf).unwrap();
            let i = ch as usize;
            let msg: serde_json::Value = serde_json::from_slice(&buf).unwrap();
            let schema: serde_json::Value = serde_json::from_str(CHANNELS[i].2).unwrap();
            assert_eq!(schema["title"], CHANNELS[i].1);
            let props = schema["properties"].as_object().unwrap();
            let keys: Vec<&String> = msg.as_object().unwrap().keys().collect();
            let required: Vec<&str> =
                schema["required"].as_array().unwrap().iter().map(|v| v.as_str().unwrap()).collect();
            // Every property is required but the cycle's `late_frames`, written only when not 0.
            let optional: &[&str] = if ch == ChannelIndex::Cycle { &["late_frames", "skipped_deadlines"] } else { &[] };
            assert_eq!(required.len() + optional.len(), props.len());
            let mut want: Vec<&String> =
                props.keys().filter(|k| !optional.contains(&k.as_str()) || msg.get(k.as_str()).is_some()).collect();
            let mut got = keys.clone();
            want.sort();
            got.sort();
            assert_eq!(got, want, "{}", CHANNELS[i].0);
            if ch == ChannelIndex::Cycle
                && let Some(d) = msg["drives"].as_array().unwrap().first()
            {
                let item = props["drives"]["items"]["properties"].as_object().unwrap();
                let mut want: Vec<&String> = item.keys().collect();
                let mut got: Vec<&String> = d.as_object().unwrap().keys().collect();
                want.sort();
                got.sort();
                assert_eq!(got, want);
            }
            seen[i] = true;
        }
        assert_eq!(seen, [true; 3]);
    }

    #[test]
    fn frame_json_matches_the_documented_layout() {
        let mut enc = Encoder::default();
        let mut buf = Vec::new();
        let frame = Frame::new(0x181, &[0x01, 0xAB, 0x00]).unwrap();
        let r = Record::Frame(FrameRecord { t_ns: 42, direction: Direction::Rx, frame, kernel_ts_ns: None });
        enc.encode(&r, &mut buf).unwrap();
        assert_eq!(
            std::str::from_utf8(&buf).unwrap(),
            r#"{"t_ns":42,"direction":"rx","id":385,"extended":false,"rtr":false,"error":false,"len":3,"data":"01AB00","kernel_ts_ns":null}"#
        );
    }

    fn all_files(dir: &Path) -> Vec<PathBuf> {
        let mut v: Vec<PathBuf> = std::fs::read_dir(dir).unwrap().map(|e| e.unwrap().path()).collect();
        v.sort();
        v
    }

    fn cycles_then_frames(n_cycles: u64) -> Vec<Record> {
        let mut out = Vec::new();
        for k in 0..n_cycles {
            let t_ns = k * 1_000_000;
            for id in [0x080u32, 0x181, 0x182, 0x28A, 0x201, 0x202] {
                let frame = Frame::from_raw(id, &(k ^ u64::from(id)).to_le_bytes()[..4]).unwrap();
                out.push(Record::Frame(FrameRecord { t_ns, direction: Direction::Rx, frame, kernel_ts_ns: None }));
            }
            out.push(Record::Cycle(CycleRecord { cycle: k, t_ns, n_drives: 2, ..CycleRecord::default() }));
        }
        out
    }

    #[test]
    fn segments_are_whole_files_that_add_up_to_the_unrotated_recording() {
        let dir = temp_path("rotate-size");
        let records = cycles_then_frames(6000);
        let one = dir.join("one.mcap");
        let meta = [("config_toml", "a = 1\n"), ("clock", "stepped")];
        let (mut sink, rec) =
            start(RecorderConfig { chunk_size_bytes: 16 * 1024, ..RecorderConfig::new(&one) }, &meta).unwrap();
        for &r in &records {
            sink.push(r);
        }
        rec.finish().unwrap();

        let base = dir.join("set").join("run.mcap");
        let cfg =
            RecorderConfig { chunk_size_bytes: 16 * 1024, rotate_bytes: Some(64 * 1024), ..RecorderConfig::new(&base) };
        let (mut sink, rec) = start(cfg, &meta).unwrap();
        for &r in &records {
            sink.push(r);
        }
        let stats = rec.finish().unwrap();
        let files = all_files(&dir.join("set"));
        assert!(files.len() >= 4, "{files:?}");
        assert_eq!(stats.files, files.len() as u64);
        assert_eq!(files[0], segment_path(&base, 0, true));
        assert!(files[0].ends_with("run_000000.mcap"));
        let mut joined: Option<recording::Recording> = None;
        for (k, f) in files.iter().enumerate() {
            // Each segment alone: a strict reader accepts it, with the run's metadata and counts.
            let seg = recording::read(f).unwrap();
            assert_eq!(seg.metadata["config_toml"], "a = 1\n");
            assert_eq!(seg.metadata["clock"], "stepped");
            assert_eq!(seg.metadata["segment"], k.to_string());
            assert_eq!(seg.stats["messages"], seg.messages.len().to_string());
            assert_eq!(seg.channels.len(), N_CHANNELS);
            // Segments end after a cycle record, so the next starts with a cycle's first frame.
            if k + 1 < files.len() {
                assert_eq!(seg.messages.last().unwrap().topic, TOPIC_CYCLE);
                let size = std::fs::metadata(f).unwrap().len();
                assert!((64 * 1024..64 * 1024 + 32 * 1024).contains(&size), "segment {k}: {size} bytes");
            }
            match joined.as_mut() {
                None => joined = Some(seg),
                Some(j) => j.append(seg),
            }
        }
        let joined = joined.unwrap();
        let whole = recording::read(&one).unwrap();
        assert_eq!(joined.messages, whole.messages, "sequence numbers continue across segments");
        assert_eq!(joined.stats["messages"], whole.stats["messages"]);
        let (again, damage) = recording::read_segments(&files).unwrap();
        assert!(damage.is_empty());
        assert_eq!(again.messages, whole.messages);
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn rotation_by_time_follows_the_record_clock() {
        let dir = temp_path("rotate-time");
        let base = dir.join("run.mcap");
        // 2500 cycles of 1 ms in segments of 1 s: 0..999, 1000..1999, 2000..2499.
        let cfg = RecorderConfig { rotate_ns: Some(1_000_000_000), ..RecorderConfig::new(&base) };
        let (mut sink, rec) = start(cfg, &[]).unwrap();
        for r in cycles_then_frames(2500) {
            sink.push(r);
        }
        rec.finish().unwrap();
        let files = all_files(&dir);
        assert_eq!(files.len(), 3, "{files:?}");
        for (k, f) in files.iter().enumerate() {
            let seg = recording::read(f).unwrap();
            let first = seg.cycles.first().unwrap()["cycle"].as_u64().unwrap();
            let last = seg.cycles.last().unwrap()["cycle"].as_u64().unwrap();
            assert_eq!((first, last), (k as u64 * 1000, (k as u64 * 1000 + 999).min(2499)), "segment {k}");
        }
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn retention_deletes_only_the_oldest_segments_of_this_recording() {
        let dir = temp_path("retention");
        std::fs::create_dir_all(&dir).unwrap();
        // Files that are not this recording's, some named like its segments.
        let strangers = [
            dir.join("run_999999.mcap"),
            dir.join("run_000004.mcap"),
            dir.join("other_000000.mcap"),
            dir.join("notes.txt"),
        ];
        for f in &strangers {
            std::fs::write(f, b"not ours").unwrap();
        }
        let base = dir.join("run.mcap");
        let cfg = RecorderConfig { rotate_ns: Some(100_000_000), keep_files: Some(3), ..RecorderConfig::new(&base) };
        let (mut sink, rec) = start(cfg, &[]).unwrap();
        for r in cycles_then_frames(1050) {
            sink.push(r);
        }
        let stats = rec.finish().unwrap();
        assert_eq!(stats.files, 11);
        // run_000004.mcap was there already: segment 4 is run_000005.mcap, and so on.
        let ours: Vec<PathBuf> = (9..12).map(|k| segment_path(&base, k, true)).collect();
        let mut want: Vec<PathBuf> = ours.iter().chain(&strangers).cloned().collect();
        want.sort();
        assert_eq!(all_files(&dir), want);
        for f in &ours {
            recording::read(f).unwrap();
        }
        for f in &strangers {
            assert_eq!(std::fs::read(f).unwrap(), b"not ours", "{} was touched", f.display());
        }

        // By bytes: the segments kept add up to at most keep_bytes.
        let base = dir.join("bytes.mcap");
        let cfg =
            RecorderConfig { rotate_ns: Some(100_000_000), keep_bytes: Some(60_000), ..RecorderConfig::new(&base) };
        let (mut sink, rec) = start(cfg, &[]).unwrap();
        for r in cycles_then_frames(1050) {
            sink.push(r);
        }
        rec.finish().unwrap();
        let kept: Vec<PathBuf> =
            all_files(&dir).into_iter().filter(|p| p.to_string_lossy().contains("bytes_")).collect();
        let total: u64 = kept.iter().map(|p| std::fs::metadata(p).unwrap().len()).sum();
        assert!(!kept.is_empty() && kept.len() < 11, "{kept:?}");
        assert!(kept.last().unwrap().ends_with("bytes_000010.mcap"));
        // Retention runs when a segment opens, so the newest may add to the sum after that.
        let but_last: u64 = kept[..kept.len() - 1].iter().map(|p| std::fs::metadata(p).unwrap().len()).sum();
        assert!(but_last <= 60_000, "{but_last} bytes kept before the last segment ({total} with it)");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn after_a_write_error_recording_resumes_in_a_new_segment_that_says_so() {
        let dir = temp_path("resume");
        let base = dir.join("run.mcap");
        let fail = Arc::new(AtomicBool::new(false));
        let cfg =
            RecorderConfig { chunk_size_bytes: 4096, retry: Duration::from_millis(20), ..RecorderConfig::new(&base) };
        let (mut sink, rec) = start_with(FlakyFiles { fail: Arc::clone(&fail) }, cfg, &[("config_toml", "x")]).unwrap();
        let records = cycles_then_frames(3000);
        let (a, rest) = records.split_at(7000);
        let (b, c) = rest.split_at(7000);
        let drain = |sink: &RecordSink| {
            let t0 = Instant::now();
            while sink.producer.slots() < RecorderConfig::DEFAULT_QUEUE_CAPACITY {
                assert!(t0.elapsed() < Duration::from_secs(10));
                std::thread::sleep(Duration::from_millis(1));
            }
        };
        for &r in a {
            sink.push(r);
        }
        drain(&sink);
        assert!(sink.status().ok);
        fail.store(true, Ordering::Relaxed);
        for &r in b {
            sink.push(r);
        }
        drain(&sink);
        let st = sink.status();
        assert!(!st.ok && st.failures == 1 && st.last_errno == libc::ENOSPC, "{st:?}");
        assert!(st.lost > 0);
        fail.store(false, Ordering::Relaxed);
        std::thread::sleep(Duration::from_millis(30));
        let t0 = Instant::now();
        let mut pushed = 0;
        while !sink.status().ok {
            assert!(t0.elapsed() < Duration::from_secs(10), "never resumed");
            sink.push(c[pushed]);
            pushed += 1;
            std::thread::sleep(Duration::from_millis(1));
        }
        for &r in &c[pushed..] {
            sink.push(r);
        }
        let stats = rec.finish().unwrap();
        assert_eq!((stats.failures, stats.files, stats.dropped), (1, 2, 0));
        assert_eq!(stats.messages + stats.lost, records.len() as u64 + 2, "2 events of the recorder's own");
        // The first file is cut where the error hit: its complete chunks still read.
        let (first, stop) = recording::read_truncated(&base).unwrap();
        assert!(stop.is_some() && !first.messages.is_empty());
        // The resumed segment is whole and starts with the two events.
        let resumed = recording::read(&segment_path(&base, 1, false)).unwrap();
        assert_eq!(resumed.metadata["config_toml"], "x");
        assert_eq!(resumed.events[0]["kind"], "recording_failed");
        assert_eq!(resumed.events[0]["value"], f64::from(libc::ENOSPC));
        assert!(resumed.events[0]["message"].as_str().unwrap().contains("No space left on device"));
        assert_eq!(resumed.events[1]["kind"], "recording_resumed");
        assert_eq!(resumed.events[1]["value"], stats.lost as f64);
        assert_eq!(resumed.stats["lost"], stats.lost.to_string());
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn commands_and_refused_sends_have_their_channels() {
        use crate::telemetry::{CommandRecord, SendError, SendFailure};
        let params = LiveParams {
            control: ControlParams {
                mode: Mode::Preload,
                n_drives: 2,
                kp_nm_per_rad: 150.0,
                kd_nms_per_rad: 1.0 / 3.0,
                ki_single_nm_per_rad_s: 0.0,
                velocity_filter_hz: 200.0,
                eps_rad: [1e-3, -1e-3, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
                alpha_per_s: 2.5,
                delta_limit_rad: 0.01,
                delta_kp: 0.1,
                delta_kd_s: 0.01,
                torque_limit_nm: [5.0; MAX_DRIVES],
                velocity_limit_rad_s: 3.0,
                accel_limit_rad_s2: 30.0,
                position_min_rad: -1.0,
                position_max_rad: 1.0,
            },
            in_position_rad: 1e-4,
            following_error_limit_rad: 0.2,
            torque_difference_limit_nm: 4.0,
        };
        let commands = [
            Command::Move { target_rad: 0.1 + 0.2, velocity_limit_rad_s: 1.5, accel_limit_rad_s2: 0.0 },
            Command::Stop,
            Command::QuickStop,
            Command::Enable,
            Command::Disable,
            Command::FaultReset,
            Command::SetMode(Mode::Single),
            Command::SetParams(params),
        ];
        let mut enc = Encoder::default();
        let mut buf = Vec::new();
        let schema: serde_json::Value = serde_json::from_str(SCHEMA_COMMAND).unwrap();
        for (k, &command) in commands.iter().enumerate() {
            let (ch, t) = enc.encode(&Record::Command(CommandRecord { t_ns: k as u64, command }), &mut buf).unwrap();
            assert_eq!((ch, t), (ChannelIndex::Commands, k as u64));
            let msg: CommandMsg = serde_json::from_slice(&buf).unwrap();
            assert_eq!(msg.command(), Some(command), "{}", String::from_utf8_lossy(&buf));
            let v: serde_json::Value = serde_json::from_slice(&buf).unwrap();
            let mut got: Vec<&String> = v.as_object().unwrap().keys().collect();
            let mut want: Vec<&String> = schema["properties"].as_object().unwrap().keys().collect();
            got.sort();
            want.sort();
            assert_eq!(got, want);
        }
        let frame = Frame::new(0x201, &[0x0F, 0x00, 0x10, 0x00]).unwrap();
        let r = Record::SendFailed(SendFailure { t_ns: 9, frame, error: SendError::TxQueueFull });
        assert_eq!(enc.encode(&r, &mut buf).unwrap(), (ChannelIndex::SendErrors, 9));
        assert_eq!(
            std::str::from_utf8(&buf).unwrap(),
            r#"{"t_ns":9,"reason":"tx_queue_full","id":513,"extended":false,"rtr":false,"error":false,"len":4,"data":"0F001000"}"#
        );
    }
}
