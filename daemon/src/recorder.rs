//! The recorder: every CAN frame, every control cycle and every event, written to one MCAP file.
//!
//! The control thread must never wait on a disk. It holds a [`RecordSink`], whose
//! [`push`](RecordSink::push) copies a plain [`Record`] into a pre-allocated `rtrb` ring and
//! returns; when the ring is full the record is dropped and counted. A thread named
//! `tandem-recorder` drains the ring, turns each record into JSON and writes it. When the ring is
//! empty the thread sleeps about 1 ms. [`Recorder::finish`] stops the thread, which drains what
//! is still queued, writes the MCAP summary and footer, and hands back [`RecorderStats`].
//!
//! # File layout
//!
//! Header, then one Metadata record named `tandem` (the `metadata` pairs given to [`start`]:
//! `config_toml`, `version`, `seed`, ...), then chunks (`chunk_size_bytes` uncompressed,
//! zstd-compressed unless turned off) holding the schemas, the channels and the messages, then
//! the summary section (schemas, channels, statistics, chunk and metadata indexes) and footer.
//!
//! # Channels
//!
//! Every channel has message encoding `json` and a `jsonschema` schema, so Foxglove can plot any
//! field. A message's log time and publish time are the record's `t_ns` (daemon clock), and each
//! channel numbers its messages from 1.
//!
//! | topic            | schema            | one message per                                   |
//! |------------------|-------------------|---------------------------------------------------|
//! | `/can/frames`    | `tandem.CanFrame` | frame sent or received                            |
//! | `/control/cycle` | `tandem.Cycle`    | control cycle                                     |
//! | `/events`        | `tandem.Event`    | event (drives enabled or disabled, move, fault)   |
//!
//! ```text
//! /can/frames     {"t_ns","direction":"tx"|"rx","id","extended","rtr","error","len",
//!                  "data":"0123AB..","kernel_ts_ns":u64|null}
//! /control/cycle  {"cycle","t_ns","wake_late_ns","compute_ns","mode","target_rad",
//!                  "setpoint_rad","output_rad","delta_rad","missed_frames",
//!                  "drives":[{"position_rad","reference_rad","eps_rad","torque_cmd_nm",
//!                             "torque_actual_nm","state","fresh"}, ..one per drive]}
//! /events         {"t_ns","kind","node_id"|null,"code"|null,"emcy_code"|null,
//!                  "target_rad"|null,"message"}
//! ```
//!
//! `id` is the identifier word with the EFF/RTR/ERR flags taken out (they are the three booleans),
//! `data` is the payload in upper-case hex. Fields are written in a fixed order, so the message
//! bytes are a pure function of the records: two runs that record the same records produce
//! byte-identical messages. Non-finite floats are written as `null` (JSON has no NaN).
//!
//! # Failure
//!
//! A write error does not panic and does not reach the control thread: the recorder thread keeps
//! the first error, sets [`Recorder::write_failed`], discards everything it drains from then on,
//! and [`Recorder::finish`] returns the error. Records pushed after `finish` are lost.
//! [`crate::recording`] reads the files back, including files cut short by a crash.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::fs::File;
use std::io::{self, BufWriter, Seek, Write};
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::thread::JoinHandle;
use std::time::Duration;

use mcap::records::{MessageHeader, Metadata};
use mcap::{McapError, WriteOptions};
use serde::Serialize;
use tandem_drivers::Frame;
use tandem_drivers::frame::{EFF_MASK, ERR_FLAG, RTR_FLAG};
use thiserror::Error;

use crate::recording::Recording;
use crate::telemetry::{CycleRecord, DriveCycle, Event, EventKind, FaultCode, FrameRecord, Record};

/// Topic of the CAN frame channel.
pub const TOPIC_FRAMES: &str = "/can/frames";
/// Topic of the control cycle channel.
pub const TOPIC_CYCLE: &str = "/control/cycle";
/// Topic of the event channel.
pub const TOPIC_EVENTS: &str = "/events";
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
    "kind": {"type": "string", "enum": ["drives_enabled", "drives_disabled", "move_accepted", "fault", "emcy", "torque_difference", "fault_reset", "mode_changed", "params_changed", "bus_error_frame"]},
    "node_id": {"type": ["integer", "null"], "minimum": 0, "maximum": 255, "description": "Node concerned"},
    "code": {"type": ["string", "null"], "enum": ["tpdo_timeout", "encoder_timeout", "drive_fault", "unexpected_state", "bus_off", "tx_queue_full", "following_error", "heartbeat_timeout", "encoder_mismatch", null]},
    "emcy_code": {"type": ["integer", "null"], "minimum": 0, "maximum": 65535, "description": "EMCY error code"},
    "emcy_register": {"type": ["integer", "null"], "minimum": 0, "maximum": 255, "description": "EMCY error register (0x1001)"},
    "policy": {"type": ["string", "null"], "enum": ["stop_all", "degrade", "hold", null], "description": "What the axis did about a fault"},
    "value": {"type": ["number", "null"], "description": "Torque difference (N m) or error-frame class, where the kind has one"},
    "target_rad": {"type": ["number", "null"], "description": "Accepted move target, rad"},
    "message": {"type": "string", "description": "One line for people"}
  },
  "required": ["t_ns", "kind", "node_id", "code", "emcy_code", "emcy_register", "policy", "value", "target_rad", "message"]
}"#;

/// The three channels, in the order they are added to the file.
const CHANNELS: [(&str, &str, &str); 3] = [
    (TOPIC_FRAMES, "tandem.CanFrame", SCHEMA_FRAME),
    (TOPIC_CYCLE, "tandem.Cycle", SCHEMA_CYCLE),
    (TOPIC_EVENTS, "tandem.Event", SCHEMA_EVENT),
];

/// Where and how to record.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RecorderConfig {
    /// The MCAP file to create (replaced if it exists). Missing parent folders are created.
    pub path: PathBuf,
    /// Records the ring holds before [`RecordSink::push`] starts dropping.
    pub queue_capacity: usize,
    /// Target uncompressed size of one MCAP chunk.
    pub chunk_size_bytes: u64,
    /// Compress chunks with zstd.
    pub compression: bool,
}

impl RecorderConfig {
    /// Default ring capacity, in records.
    pub const DEFAULT_QUEUE_CAPACITY: usize = 65_536;
    /// Default chunk size: 1 MiB.
    pub const DEFAULT_CHUNK_SIZE_BYTES: u64 = 1024 * 1024;

    /// The defaults: 65536 records queued, 1 MiB chunks, zstd on.
    pub fn new(path: impl Into<PathBuf>) -> Self {
        Self {
            path: path.into(),
            queue_capacity: Self::DEFAULT_QUEUE_CAPACITY,
            chunk_size_bytes: Self::DEFAULT_CHUNK_SIZE_BYTES,
            compression: true,
        }
    }
}

/// Counts from a finished recording.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct RecorderStats {
    /// Messages written: `frames + cycles + events`.
    pub messages: u64,
    pub frames: u64,
    pub cycles: u64,
    pub events: u64,
    /// Records dropped because the ring was full.
    pub dropped: u64,
    /// Size of the finished file.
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

/// The control thread's end of the recorder: push records, never wait.
#[derive(Debug)]
pub struct RecordSink {
    producer: rtrb::Producer<Record>,
    dropped: Arc<AtomicU64>,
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
                    self.dropped.fetch_add(1, Ordering::Relaxed);
                    return;
                }
            }
        }
    }

    /// Make `push` wait for room instead of dropping. For stepped (simulated-time) runs only:
    /// a real-time control thread must never wait on the recorder.
    pub fn set_lossless(&mut self, lossless: bool) {
        self.lossless = lossless;
    }

    /// Records dropped so far because the ring was full.
    pub fn dropped(&self) -> u64 {
        self.dropped.load(Ordering::Relaxed)
    }
}

/// A sink whose records go to `consumer` instead of a file: for replay, which compares what a
/// re-run control law records with what the file holds, in the same process.
pub(crate) fn memory_sink(capacity: usize) -> (RecordSink, rtrb::Consumer<Record>) {
    let (producer, consumer) = rtrb::RingBuffer::new(capacity.max(1));
    (RecordSink { producer, dropped: Arc::new(AtomicU64::new(0)), lossless: false }, consumer)
}

/// The handle that owns the recorder thread. Dropping it finishes the file, best effort.
#[derive(Debug)]
pub struct Recorder {
    running: Option<Running>,
}

#[derive(Debug)]
struct Running {
    stop: Arc<AtomicBool>,
    write_failed: Arc<AtomicBool>,
    thread: JoinHandle<Result<RecorderStats, RecorderError>>,
}

impl Recorder {
    /// Stops the thread after it has written everything still queued, finishes the file and
    /// returns its counts, or the first error the thread met.
    pub fn finish(mut self) -> Result<RecorderStats, RecorderError> {
        match self.running.take() {
            Some(running) => running.finish(),
            // `running` is only taken here and in Drop, and both consume the Recorder.
            None => Err(RecorderError::ThreadPanicked),
        }
    }

    /// Whether a write has failed; from then on the thread discards what it drains.
    pub fn write_failed(&self) -> bool {
        self.running.as_ref().is_some_and(|r| r.write_failed.load(Ordering::Relaxed))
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

/// Opens the recording, writes the header, the `tandem` metadata, the schemas and channels, and
/// starts the `tandem-recorder` thread.
pub fn start(cfg: RecorderConfig, metadata: &[(&str, &str)]) -> Result<(RecordSink, Recorder), RecorderError> {
    validate(&cfg)?;
    if let Some(dir) = cfg.path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|source| RecorderError::CreateDir { path: cfg.path.clone(), source })?;
    }
    let file = File::create(&cfg.path).map_err(|source| RecorderError::Create { path: cfg.path.clone(), source })?;
    start_with(BufWriter::with_capacity(FILE_BUFFER_BYTES, file), cfg, metadata)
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
    Ok(())
}

/// The stream under the MCAP writer: a file in the daemon, an in-memory fake in tests.
trait Output: Write + Seek + Send + 'static {
    /// Makes everything written durable.
    fn close(&mut self) -> io::Result<()> {
        self.flush()
    }
}

impl Output for BufWriter<File> {
    fn close(&mut self) -> io::Result<()> {
        self.flush()?;
        self.get_ref().sync_all()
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

fn start_with<W: Output>(
    out: W,
    cfg: RecorderConfig,
    metadata: &[(&str, &str)],
) -> Result<(RecordSink, Recorder), RecorderError> {
    let start_err = |source| RecorderError::Start { path: cfg.path.clone(), source };
    let mut writer = write_options(&cfg).create(out).map_err(start_err)?;

    let metadata = Metadata {
        name: METADATA_NAME.to_owned(),
        metadata: metadata.iter().map(|&(k, v)| (k.to_owned(), v.to_owned())).collect(),
    };
    writer.write_metadata(&metadata).map_err(start_err)?;

    let mut channel_ids = [0u16; 3];
    for (id, (topic, schema_name, schema)) in channel_ids.iter_mut().zip(CHANNELS) {
        let schema_id = writer.add_schema(schema_name, "jsonschema", schema.as_bytes()).map_err(start_err)?;
        *id = writer.add_channel(schema_id, topic, "json", &BTreeMap::new()).map_err(start_err)?;
    }

    let (producer, consumer) = rtrb::RingBuffer::new(cfg.queue_capacity);
    let dropped = Arc::new(AtomicU64::new(0));
    let stop = Arc::new(AtomicBool::new(false));
    let write_failed = Arc::new(AtomicBool::new(false));

    let worker = Worker {
        path: cfg.path,
        writer,
        channel_ids,
        sequences: [0; 3],
        encoder: Encoder::default(),
        buf: Vec::with_capacity(4096),
        stats: RecorderStats::default(),
        error: None,
        write_failed: Arc::clone(&write_failed),
    };
    let thread = {
        let stop = Arc::clone(&stop);
        let dropped = Arc::clone(&dropped);
        std::thread::Builder::new()
            .name(THREAD_NAME.to_owned())
            .spawn(move || worker.run(consumer, &stop, &dropped))
            .map_err(RecorderError::Spawn)?
    };

    Ok((
        RecordSink { producer, dropped, lossless: false },
        Recorder { running: Some(Running { stop, write_failed, thread }) },
    ))
}

/// The recorder thread's state.
struct Worker<W: Output> {
    path: PathBuf,
    writer: mcap::Writer<W>,
    channel_ids: [u16; 3],
    /// Last sequence number used on each channel.
    sequences: [u32; 3],
    encoder: Encoder,
    buf: Vec<u8>,
    stats: RecorderStats,
    /// The first failure; once set, records are discarded.
    error: Option<RecorderError>,
    write_failed: Arc<AtomicBool>,
}

impl<W: Output> Worker<W> {
    fn run(
        mut self,
        mut consumer: rtrb::Consumer<Record>,
        stop: &AtomicBool,
        dropped: &AtomicU64,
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
            if stopping {
                break;
            }
            if queued == 0 {
                std::thread::park_timeout(IDLE_SLEEP);
            }
        }
        self.stats.dropped = dropped.load(Ordering::Relaxed);
        self.finish()
    }

    fn write(&mut self, record: &Record) {
        if self.error.is_some() {
            return;
        }
        let (channel, t_ns) = match self.encoder.encode(record, &mut self.buf) {
            Ok(v) => v,
            Err(source) => {
                return self.fail(RecorderError::Encode { path: self.path.clone(), source });
            }
        };
        let i = channel as usize;
        let sequence = self.sequences[i].wrapping_add(1);
        let header = MessageHeader { channel_id: self.channel_ids[i], sequence, log_time: t_ns, publish_time: t_ns };
        if let Err(source) = self.writer.write_to_known_channel(&header, &self.buf) {
            return self.fail(RecorderError::Write { path: self.path.clone(), messages: self.stats.messages, source });
        }
        self.sequences[i] = sequence;
        self.stats.messages += 1;
        match channel {
            ChannelIndex::Frames => self.stats.frames += 1,
            ChannelIndex::Cycle => self.stats.cycles += 1,
            ChannelIndex::Events => self.stats.events += 1,
        }
    }

    fn fail(&mut self, err: RecorderError) {
        self.write_failed.store(true, Ordering::Relaxed);
        self.error = Some(err);
    }

    fn finish(mut self) -> Result<RecorderStats, RecorderError> {
        if let Some(err) = self.error {
            return Err(err);
        }
        let path = self.path;
        let messages = self.stats.messages;
        let trailer = stats_metadata(&self.stats);
        self.writer.write_metadata(&trailer).map_err(|source| RecorderError::Write {
            path: path.clone(),
            messages,
            source,
        })?;
        self.writer.finish().map_err(|source| RecorderError::Write { path: path.clone(), messages, source })?;
        let mut out = self.writer.into_inner();
        let close = |source| RecorderError::Close { path: path.clone(), source };
        self.stats.bytes = out.stream_position().map_err(close)?;
        out.close().map_err(close)?;
        Ok(self.stats)
    }
}

/// The `tandem_stats` Metadata record written last: what the recorder counted, so a reader can
/// tell a complete recording from one that lost records to a full ring.
fn stats_metadata(stats: &RecorderStats) -> Metadata {
    let pairs = [
        ("messages", stats.messages),
        ("frames", stats.frames),
        ("cycles", stats.cycles),
        ("events", stats.events),
        ("dropped", stats.dropped),
    ];
    Metadata {
        name: STATS_METADATA_NAME.to_owned(),
        metadata: pairs.iter().map(|(k, v)| ((*k).to_owned(), v.to_string())).collect(),
    }
}

/// Writes `rec` as a new, finished MCAP file at `path`: the `tandem` metadata, the three channels
/// and every message with its original log time and sequence number, chunked and compressed as
/// `cfg` says. This is how a file cut short by a crash becomes one that strict readers accept.
pub fn rewrite(rec: &Recording, cfg: &RecorderConfig) -> Result<RecorderStats, RecorderError> {
    validate(cfg)?;
    let path = &cfg.path;
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|source| RecorderError::CreateDir { path: path.clone(), source })?;
    }
    let file = File::create(path).map_err(|source| RecorderError::Create { path: path.clone(), source })?;
    let start_err = |source| RecorderError::Start { path: path.clone(), source };
    let mut writer = write_options(cfg).create(BufWriter::with_capacity(FILE_BUFFER_BYTES, file)).map_err(start_err)?;
    let metadata = Metadata { name: METADATA_NAME.to_owned(), metadata: rec.metadata.clone() };
    writer.write_metadata(&metadata).map_err(start_err)?;
    let mut channel_ids = [0u16; 3];
    for (id, (topic, schema_name, schema)) in channel_ids.iter_mut().zip(CHANNELS) {
        let schema_id = writer.add_schema(schema_name, "jsonschema", schema.as_bytes()).map_err(start_err)?;
        *id = writer.add_channel(schema_id, topic, "json", &BTreeMap::new()).map_err(start_err)?;
    }
    let mut stats = RecorderStats::default();
    for m in &rec.messages {
        let (i, count) = match m.topic.as_str() {
            TOPIC_FRAMES => (0, &mut stats.frames),
            TOPIC_CYCLE => (1, &mut stats.cycles),
            TOPIC_EVENTS => (2, &mut stats.events),
            _ => continue,
        };
        let header = MessageHeader {
            channel_id: channel_ids[i],
            sequence: m.sequence,
            log_time: m.log_time,
            publish_time: m.log_time,
        };
        writer.write_to_known_channel(&header, &m.data).map_err(|source| RecorderError::Write {
            path: path.clone(),
            messages: stats.messages,
            source,
        })?;
        *count += 1;
        stats.messages += 1;
    }
    let write_err = |source| RecorderError::Write { path: path.clone(), messages: stats.messages, source };
    let mut trailer = stats_metadata(&stats);
    trailer.metadata.insert("recovered".to_owned(), "true".to_owned());
    writer.write_metadata(&trailer).map_err(write_err)?;
    writer.finish().map_err(write_err)?;
    let mut out = writer.into_inner();
    let close = |source| RecorderError::Close { path: path.clone(), source };
    stats.bytes = out.stream_position().map_err(close)?;
    out.close().map_err(close)?;
    Ok(stats)
}

/// Index of a channel in [`CHANNELS`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum ChannelIndex {
    Frames = 0,
    Cycle = 1,
    Events = 2,
}

/// Turns records into message bytes, reusing its buffers.
#[derive(Debug, Default)]
pub(crate) struct Encoder {
    hex: String,
    text: String,
}

#[derive(Serialize)]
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
        }
    }

    fn encode_frame(&mut self, f: &FrameRecord, out: &mut Vec<u8>) -> serde_json::Result<()> {
        const HEX: &[u8; 16] = b"0123456789ABCDEF";
        let frame: &Frame = &f.frame;
        self.hex.clear();
        for &b in frame.payload() {
            self.hex.push(char::from(HEX[usize::from(b >> 4)]));
            self.hex.push(char::from(HEX[usize::from(b & 0x0F)]));
        }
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
            let t_ns = match r {
                Record::Frame(f) => f.t_ns,
                Record::Cycle(c) => c.t_ns,
                Record::Event(e) => e.t_ns,
            };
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

    #[test]
    fn a_write_error_is_returned_and_the_queue_keeps_draining() {
        let fail = Arc::new(AtomicBool::new(false));
        let out = FailingOutput { inner: io::Cursor::new(Vec::new()), fail: Arc::clone(&fail) };
        let cfg = RecorderConfig {
            queue_capacity: 256,
            chunk_size_bytes: 512,
            compression: false,
            ..RecorderConfig::new("/nonexistent/failing.mcap")
        };
        let (mut sink, recorder) = start_with(out, cfg, &[]).unwrap();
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
            let mut want: Vec<&String> = props.keys().collect();
            let mut got = keys.clone();
            want.sort();
            got.sort();
            assert_eq!(got, want, "{}", CHANNELS[i].0);
            let required: Vec<&str> =
                schema["required"].as_array().unwrap().iter().map(|v| v.as_str().unwrap()).collect();
            assert_eq!(required.len(), props.len());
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
}
