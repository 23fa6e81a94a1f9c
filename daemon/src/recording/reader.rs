//! Reads back the MCAP files that the writer thread ([`start`](super::start)) writes. The reading side: it
//! depends only on [`super::schema`], never on the writing side.
//!
//! Used by replay, by the determinism tests (which compare [`Recording::messages`] of two runs
//! byte for byte) and by tools. The channel layout is described in [`crate::recording`]:
//! `/can/frames` messages are rebuilt into [`Frame`] values equal to the ones recorded,
//! `/control/cycle` and `/events` messages are kept as JSON values, the `tandem` Metadata record
//! becomes [`Recording::metadata`], and every message of every topic is kept raw, in file order.
//!
//! [`read`] wants a complete file. [`read_truncated`] takes a file cut short (the daemon was
//! killed, the disk filled up) and returns everything before the damage: MCAP chunks are only
//! whole once closed, so that is every message in the chunks closed before the cut.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use mcap::McapError;
use mcap::read::{ChunkFlattener, Options};
use mcap::records::Record as McapRecord;
use serde::Deserialize;
use tandem_drivers::Frame;
use tandem_drivers::frame::{EFF_FLAG, EFF_MASK, ERR_FLAG, RTR_FLAG};
use thiserror::Error;

use super::schema::{
    DEVICE_METADATA_NAME, METADATA_NAME, STATS_METADATA_NAME, TOPIC_CYCLE, TOPIC_EVENTS, TOPIC_FRAMES, device_keys,
};
use crate::telemetry::Direction;

/// Everything in one recording.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Recording {
    /// `/can/frames`, in file order.
    pub frames: Vec<RecordedFrame>,
    /// `/control/cycle` messages, in file order.
    pub cycles: Vec<serde_json::Value>,
    /// `/events` messages, in file order.
    pub events: Vec<serde_json::Value>,
    /// The pairs of the `tandem` Metadata record (`config_toml`, `version`, `seed`, ...).
    pub metadata: BTreeMap<String, String>,
    /// Every message of every topic, in file order.
    pub messages: Vec<RawMessage>,
    /// The pairs of the `tandem_stats` Metadata record the recorder writes when it finishes
    /// (`messages`, `frames`, `cycles`, `events`, `commands`, `send_errors`, `dropped`, `lost`);
    /// empty for a file cut short.
    pub stats: BTreeMap<String, String>,
    /// Topics of the channels the file defines (older files have no `/commands` and no
    /// `/can/send_errors`).
    pub channels: BTreeSet<String>,
    /// The `tandem.device` Metadata records: each device's identity every time bring-up read
    /// it, in file order (a later segment's copies of the ones before it are left out). Older
    /// files have none. [`Recording::identities`] gives the latest of each device.
    pub devices: Vec<RecordedIdentity>,
}

/// A device's identity as a `tandem.device` Metadata record holds it (docs/recording.md).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RecordedIdentity {
    /// `drive` or `encoder`.
    pub role: String,
    /// The drive's index in the configuration (drives only).
    pub index: Option<u8>,
    pub node_id: u8,
    /// Daemon clock when bring-up had read it, ns.
    pub t_ns: u64,
    pub device_type: Option<u32>,
    pub vendor_id: Option<u32>,
    pub product_code: Option<u32>,
    pub serial_number: Option<u32>,
    pub device_name: Option<String>,
    /// The axis the device belongs to, in a robot file (`axis`); `None` in a one-axis file.
    pub axis: Option<String>,
}

impl RecordedIdentity {
    /// The record's pairs; `None` without a role or a node id (not one of ours).
    pub fn from_pairs(m: &BTreeMap<String, String>) -> Option<Self> {
        let hex = |k: &str| {
            m.get(k).and_then(|v| {
                let v = v.trim();
                match v.strip_prefix("0x").or_else(|| v.strip_prefix("0X")) {
                    Some(h) => u32::from_str_radix(h, 16).ok(),
                    None => v.parse().ok(),
                }
            })
        };
        Some(Self {
            role: m.get(device_keys::ROLE)?.clone(),
            index: m.get(device_keys::INDEX).and_then(|v| v.parse().ok()),
            node_id: m.get(device_keys::NODE_ID)?.parse().ok()?,
            t_ns: m.get(device_keys::T_NS).and_then(|v| v.parse().ok()).unwrap_or(0),
            device_type: hex(device_keys::DEVICE_TYPE),
            vendor_id: hex(device_keys::VENDOR_ID),
            product_code: hex(device_keys::PRODUCT_CODE),
            serial_number: hex(device_keys::SERIAL_NUMBER),
            device_name: m.get(device_keys::DEVICE_NAME).cloned(),
            axis: m.get(super::schema::DEVICE_AXIS_KEY).cloned(),
        })
    }

    /// The same device (role and drive index).
    fn same_device(&self, other: &Self) -> bool {
        self.role == other.role && self.index == other.index && self.axis == other.axis
    }
}

impl std::fmt::Display for RecordedIdentity {
    /// One line, as the daemon logs it.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let hex = |v: Option<u32>| v.map_or_else(|| "-".to_string(), |v| format!("0x{v:08X}"));
        write!(
            f,
            "{} node {}: device type {}, vendor id {}, product code {}, serial number {}, name {}",
            self.role,
            self.node_id,
            hex(self.device_type),
            hex(self.vendor_id),
            hex(self.product_code),
            hex(self.serial_number),
            self.device_name.as_ref().map_or_else(|| "-".to_string(), |n| format!("{n:?}"))
        )
    }
}

impl Recording {
    /// The latest identity of each device (drives in index order, then the encoder).
    pub fn identities(&self) -> Vec<RecordedIdentity> {
        let mut latest: Vec<RecordedIdentity> = Vec::new();
        for d in &self.devices {
            match latest.iter_mut().find(|l| l.same_device(d)) {
                Some(l) => *l = d.clone(),
                None => latest.push(d.clone()),
            }
        }
        latest.sort_by(|a, b| (&a.axis, a.role != "drive", a.index).cmp(&(&b.axis, b.role != "drive", b.index)));
        latest
    }

    fn add_device(&mut self, d: RecordedIdentity) {
        // A segment starts with copies of the identities before it: the same record again.
        let latest = self.devices.iter().rev().find(|l| l.same_device(&d));
        if latest != Some(&d) {
            self.devices.push(d);
        }
    }

    /// Appends `next` (the following segment of the same recording): its messages after these,
    /// its final counts summed into these (`dropped` and `lost`, which count from the start of
    /// the recording, taken from `next`). The metadata stays the first segment's.
    pub fn append(&mut self, next: Recording) {
        self.frames.extend(next.frames);
        self.cycles.extend(next.cycles);
        self.events.extend(next.events);
        self.messages.extend(next.messages);
        self.channels.extend(next.channels);
        for d in next.devices {
            self.add_device(d);
        }
        if next.stats.is_empty() {
            // The last segment decides whether the whole looks finished.
            self.stats.clear();
            return;
        }
        let mut merged = next.stats.clone();
        for key in ["messages", "frames", "cycles", "events", "commands", "send_errors", "api_requests"] {
            let n = |m: &BTreeMap<String, String>| m.get(key).and_then(|v| v.parse::<u64>().ok()).unwrap_or(0);
            merged.insert(key.to_owned(), (n(&self.stats) + n(&next.stats)).to_string());
        }
        self.stats = merged;
    }
}

/// One recorded CAN frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RecordedFrame {
    pub t_ns: u64,
    pub direction: Direction,
    pub frame: Frame,
    /// Kernel receive timestamp, where one was recorded.
    pub kernel_ts_ns: Option<u64>,
}

/// One message as stored.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RawMessage {
    pub topic: String,
    pub log_time: u64,
    pub sequence: u32,
    pub data: Vec<u8>,
}

/// Why a recording could not be read.
#[derive(Debug, Error)]
pub enum RecordingError {
    #[error("cannot read recording {path}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("recording {path} is not a valid MCAP file")]
    Mcap {
        path: PathBuf,
        #[source]
        source: McapError,
    },
    #[error("recording {path}: message {sequence} names channel {channel_id}, which was never defined")]
    UnknownChannel { path: PathBuf, channel_id: u16, sequence: u32 },
    #[error("recording {path}: message {sequence} on {topic} is not the expected JSON")]
    Json {
        path: PathBuf,
        topic: String,
        sequence: u32,
        #[source]
        source: serde_json::Error,
    },
    #[error("recording {path}: frame message {sequence} is malformed: {reason}")]
    BadFrame { path: PathBuf, sequence: u32, reason: FrameDecodeError },
}

/// What is wrong with a `/can/frames` message.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Error)]
pub enum FrameDecodeError {
    #[error("direction is neither \"tx\" nor \"rx\"")]
    Direction,
    #[error("id 0x{0:X} does not fit in 29 bits")]
    Id(u32),
    #[error("data is not upper- or lower-case hex bytes")]
    Hex,
    #[error("data carries {got} bytes but len {len} means {want}")]
    Length { len: u8, got: usize, want: usize },
}

/// Reads a complete recording. Any damage is an error; see [`read_truncated`] for crashed runs.
pub fn read(path: &Path) -> Result<Recording, RecordingError> {
    let bytes = read_file(path)?;
    let mut rec = Recording::default();
    parse(path, &bytes, false, &mut rec)?;
    Ok(rec)
}

/// Reads what can be read of a recording that may have been cut short: everything up to the
/// first damaged or missing record, and the error that stopped the reading (`None` if the file
/// was whole). Only a file that cannot be opened is an `Err`.
pub fn read_truncated(path: &Path) -> Result<(Recording, Option<RecordingError>), RecordingError> {
    let bytes = read_file(path)?;
    let mut rec = Recording::default();
    let stop = parse(path, &bytes, true, &mut rec).err();
    Ok((rec, stop))
}

/// Reads the segments of one recording, in the order given, as one [`Recording`]. Each
/// segment may be cut short (the last complete chunk is where it ends); the error that cut a
/// segment short is returned with its path. An empty list is an empty recording.
pub fn read_segments(paths: &[PathBuf]) -> Result<(Recording, Vec<RecordingError>), RecordingError> {
    let mut all: Option<Recording> = None;
    let mut damage = Vec::new();
    for p in paths {
        let (rec, stop) = read_truncated(p)?;
        damage.extend(stop);
        match all.as_mut() {
            None => all = Some(rec),
            Some(a) => a.append(rec),
        }
    }
    Ok((all.unwrap_or_default(), damage))
}

fn read_file(path: &Path) -> Result<Vec<u8>, RecordingError> {
    std::fs::read(path).map_err(|source| RecordingError::Io { path: path.to_owned(), source })
}

/// Appends the file's content to `rec` record by record, so on an error `rec` holds everything
/// before it. A message is appended whole or not at all.
fn parse(path: &Path, bytes: &[u8], truncated_ok: bool, rec: &mut Recording) -> Result<(), RecordingError> {
    let mcap_err = |source| RecordingError::Mcap { path: path.to_owned(), source };
    let mut topics: BTreeMap<u16, String> = BTreeMap::new();
    let records = if truncated_ok {
        ChunkFlattener::new_with_options(bytes, Options::ValidateChunkCrcs | Options::IgnoreEndMagic)
    } else {
        ChunkFlattener::new_with_options(bytes, Options::ValidateChunkCrcs.into())
    };
    for record in records.map_err(mcap_err)? {
        match record.map_err(mcap_err)? {
            McapRecord::Channel(ch) => {
                rec.channels.insert(ch.topic.clone());
                topics.insert(ch.id, ch.topic);
            }
            McapRecord::Metadata(m) if m.name == METADATA_NAME => {
                rec.metadata.extend(m.metadata);
            }
            McapRecord::Metadata(m) if m.name == STATS_METADATA_NAME => {
                rec.stats.extend(m.metadata);
            }
            McapRecord::Metadata(m) if m.name == DEVICE_METADATA_NAME => {
                if let Some(d) = RecordedIdentity::from_pairs(&m.metadata) {
                    rec.add_device(d);
                }
            }
            McapRecord::Message { header, data } => {
                let sequence = header.sequence;
                let topic = topics.get(&header.channel_id).ok_or_else(|| RecordingError::UnknownChannel {
                    path: path.to_owned(),
                    channel_id: header.channel_id,
                    sequence,
                })?;
                let json_err =
                    |source| RecordingError::Json { path: path.to_owned(), topic: topic.clone(), sequence, source };
                match topic.as_str() {
                    TOPIC_FRAMES => {
                        let frame = decode_frame(&data).map_err(|e| match e {
                            DecodeError::Json(source) => json_err(source),
                            DecodeError::Frame(reason) => {
                                RecordingError::BadFrame { path: path.to_owned(), sequence, reason }
                            }
                        })?;
                        rec.frames.push(frame);
                    }
                    TOPIC_CYCLE => rec.cycles.push(serde_json::from_slice(&data).map_err(json_err)?),
                    TOPIC_EVENTS => rec.events.push(serde_json::from_slice(&data).map_err(json_err)?),
                    _ => {}
                }
                rec.messages.push(RawMessage {
                    topic: topic.clone(),
                    log_time: header.log_time,
                    sequence,
                    data: data.into_owned(),
                });
            }
            _ => {}
        }
    }
    Ok(())
}

#[derive(Deserialize)]
struct FrameIn<'a> {
    t_ns: u64,
    direction: &'a str,
    id: u32,
    extended: bool,
    rtr: bool,
    error: bool,
    len: u8,
    data: &'a str,
    kernel_ts_ns: Option<u64>,
}

#[derive(Debug)]
pub(crate) enum DecodeError {
    Json(serde_json::Error),
    Frame(FrameDecodeError),
}

/// Rebuilds a frame from its `/can/frames` JSON.
pub(crate) fn decode_frame(data: &[u8]) -> Result<RecordedFrame, DecodeError> {
    let m: FrameIn<'_> = serde_json::from_slice(data).map_err(DecodeError::Json)?;
    let bad = DecodeError::Frame;
    let direction = match m.direction {
        "tx" => Direction::Tx,
        "rx" => Direction::Rx,
        _ => return Err(bad(FrameDecodeError::Direction)),
    };
    if m.id & !EFF_MASK != 0 {
        return Err(bad(FrameDecodeError::Id(m.id)));
    }
    let hex = m.data.as_bytes();
    let want = usize::from(m.len.min(8));
    if !hex.len().is_multiple_of(2) {
        return Err(bad(FrameDecodeError::Hex));
    }
    if hex.len() / 2 != want {
        return Err(bad(FrameDecodeError::Length { len: m.len, got: hex.len() / 2, want }));
    }
    let mut bytes = [0u8; 8];
    for (b, pair) in bytes.iter_mut().zip(hex.chunks_exact(2)) {
        let (Some(hi), Some(lo)) = (nibble(pair[0]), nibble(pair[1])) else {
            return Err(bad(FrameDecodeError::Hex));
        };
        *b = hi << 4 | lo;
    }
    let mut id = m.id;
    for (set, flag) in [(m.extended, EFF_FLAG), (m.rtr, RTR_FLAG), (m.error, ERR_FLAG)] {
        if set {
            id |= flag;
        }
    }
    Ok(RecordedFrame {
        t_ns: m.t_ns,
        direction,
        frame: Frame { id, len: m.len, data: bytes },
        kernel_ts_ns: m.kernel_ts_ns,
    })
}

fn nibble(c: u8) -> Option<u8> {
    match c {
        b'0'..=b'9' => Some(c - b'0'),
        b'A'..=b'F' => Some(c - b'A' + 10),
        b'a'..=b'f' => Some(c - b'a' + 10),
        _ => None,
    }
}

#[cfg(test)]
// The workspace warns on unwrap/expect; a failing unwrap is how a test fails.
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use crate::recording::samples::{remove_quietly, temp_path};
    use proptest::prelude::*;

    #[test]
    fn not_an_mcap_file_is_an_error() {
        let path = temp_path("garbage");
        std::fs::write(&path, b"definitely not mcap").unwrap();
        assert!(matches!(read(&path), Err(RecordingError::Mcap { .. })));
        remove_quietly(&path);
        assert!(matches!(read(&path), Err(RecordingError::Io { .. })));
        assert!(matches!(read_truncated(&path), Err(RecordingError::Io { .. })));
    }

    #[test]
    fn rejects_malformed_frames() {
        let ok = r#"{"t_ns":1,"direction":"tx","id":1,"extended":false,"rtr":false,"error":false,"len":2,"data":"0aFF","kernel_ts_ns":7}"#;
        let f = decode_frame(ok.as_bytes()).unwrap();
        assert_eq!(f.frame, Frame::new(1, &[0x0A, 0xFF]).unwrap());
        assert_eq!(f.kernel_ts_ns, Some(7));
        for (from, to, want) in [
            (r#""tx""#, r#""up""#, FrameDecodeError::Direction),
            (r#""id":1"#, r#""id":536870912"#, FrameDecodeError::Id(0x2000_0000)),
            (r#""0aFF""#, r#""0aF""#, FrameDecodeError::Hex),
            (r#""0aFF""#, r#""0aFG""#, FrameDecodeError::Hex),
            (r#""0aFF""#, r#""0a""#, FrameDecodeError::Length { len: 2, got: 1, want: 2 }),
        ] {
            match decode_frame(ok.replace(from, to).as_bytes()) {
                Err(DecodeError::Frame(got)) => assert_eq!(got, want),
                other => panic!("{to}: {other:?}"),
            }
        }
        assert!(matches!(decode_frame(b"{}"), Err(DecodeError::Json(_))));
    }

    proptest! {
        #[test]
        fn decoding_any_bytes_never_panics(data in proptest::collection::vec(any::<u8>(), 0..200)) {
            let _ = decode_frame(&data);
        }

        #[test]
        fn decoding_any_field_values_never_panics(
            direction in ".{0,4}",
            id in any::<u64>(),
            len in any::<u16>(),
            hex in "[0-9A-Za-z]{0,20}",
        ) {
            let json = serde_json::json!({
                "t_ns": 1, "direction": direction, "id": id, "extended": true, "rtr": false,
                "error": false, "len": len, "data": hex, "kernel_ts_ns": null,
            });
            let _ = decode_frame(json.to_string().as_bytes());
        }
    }
}
