//! Recording: every CAN frame sent or received, every frame the bus refused, every control
//! cycle, every command and every event, written to MCAP segments.
//!
//! The control thread must never wait on a disk. It holds a [`RecordSink`], whose
//! [`push`](RecordSink::push) copies a plain [`Record`](crate::telemetry::Record) into a pre-allocated `rtrb` ring and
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
//! Between the chunks, a `tandem.device` Metadata record for each device once bring-up has read
//! its identity (0x1000, 0x1018, 0x1008; again after a re-configuration), and the latest of each
//! again at the start of every later segment.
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
//! A robot ([`start_robot`]: several axes on several buses) records into one file too, one
//! `tandem-recorder` thread draining a ring per bus (its frames, `/<bus>/can/frames`) and a
//! ring per axis (`/<axis>/control/cycle`, `/<axis>/events`, `/<axis>/commands`,
//! `/<axis>/can/send_errors`), with the layout in the `tandem` metadata
//! ([`schema::robot_keys`]); docs/recording.md, "Robot recordings".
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
//! [`read`] reads the files back, including files cut short by a crash; [`rewrite`] turns such a
//! file into a whole one.
//!
//! # Parts
//!
//! Dependencies point down this list and never up; the writing side (sink, writer, rotation,
//! output, config, encode) and the reading side (reader) meet only in [`schema`], and what
//! needs both ([`rewrite`], the round-trip tests) sits above them.
//!
//! | part       | what                                                                   |
//! |------------|------------------------------------------------------------------------|
//! | `rewrite`  | a recording read back, written again as a whole file (recovery)        |
//! | `writer`   | the `tandem-recorder` thread, [`start`], [`Recorder`]                  |
//! | `rotation` | segments: names, opening, closing, rotation and retention              |
//! | `output`   | the file (or test fake) under the MCAP writer                          |
//! | `config`   | [`RecorderConfig`], [`RecorderStats`], [`RecorderError`]               |
//! | `encode`   | records to JSON message bytes                                          |
//! | `sink`     | the control thread's [`RecordSink`] and the API thread's [`ApiLog`]    |
//! | `reader`   | [`read`], [`read_truncated`], [`read_segments`]: files to [`Recording`] |
//! | `schema`   | topics, JSON schemas, channel order, Metadata names                    |

mod config;
pub(crate) mod encode;
mod output;
pub mod reader;
mod rewrite;
mod rotation;
#[cfg(test)]
mod roundtrip;
#[cfg(test)]
pub(crate) mod samples;
pub mod schema;
mod sink;
mod writer;

pub use config::{RecorderConfig, RecorderError, RecorderStats, THREAD_NAME};
pub use reader::{
    FrameDecodeError, RawMessage, RecordedFrame, RecordedIdentity, Recording, RecordingError, read, read_segments,
    read_truncated,
};
pub use rewrite::rewrite;
pub use rotation::segment_path;
pub use schema::{
    DEVICE_METADATA_NAME, METADATA_NAME, STATS_METADATA_NAME, TOPIC_API, TOPIC_COMMANDS, TOPIC_CYCLE, TOPIC_EVENTS,
    TOPIC_FRAMES, TOPIC_SEND_ERRORS,
};
pub use sink::{ApiLog, ApiRecord, RecordSink, memory_sink};
pub use writer::{AxisLayout, BusLayout, Recorder, RobotLayout, RobotSinks, start, start_robot};
