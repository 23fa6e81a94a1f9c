//! How to record ([`RecorderConfig`] and its checks), what a finished recording counted
//! ([`RecorderStats`]) and why recording failed ([`RecorderError`]). Shared by the writer thread
//! and [`super::rewrite`]; depends on no other part.

use std::io;
use std::path::PathBuf;
use std::time::Duration;

use mcap::{McapError, WriteOptions};
use thiserror::Error;

use crate::telemetry::Record;

/// Name of the recorder thread.
pub const THREAD_NAME: &str = "tandem-recorder";

/// Where and how to record.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RecorderConfig {
    /// The MCAP file to create (replaced if it exists). Missing parent folders are created.
    /// With rotation on, the segments are named after it (see [`segment_path`](super::segment_path)).
    pub path: PathBuf,
    /// Records the ring holds before [`RecordSink::push`](super::RecordSink::push) starts dropping.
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

pub(super) fn validate(cfg: &RecorderConfig) -> Result<(), RecorderError> {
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

pub(super) fn write_options(cfg: &RecorderConfig) -> WriteOptions {
    WriteOptions::new()
        .library(format!("tandem {} (mcap-rs {})", env!("CARGO_PKG_VERSION"), mcap::VERSION))
        .use_chunks(true)
        .chunk_size(Some(cfg.chunk_size_bytes))
        .compression(cfg.compression.then_some(mcap::Compression::Zstd))
        // 0 = compress on the recorder thread itself; the default spawns one zstd worker per
        // physical CPU, which would compete with the control thread.
        .compression_threads(0)
}
