//! Segments: how they are named ([`segment_path`]), opened (header, `tandem` metadata, schemas
//! and channels), closed (the `tandem_stats` trailer), when the writer thread rotates to the next
//! one and which old ones retention deletes. Part of the writing side: it never reads a file.

use std::collections::BTreeMap;
use std::io;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

use mcap::records::Metadata;

use super::config::{RecorderConfig, RecorderError, write_options};
use super::output::{Counted, Opener, Output};
use super::schema::{CHANNELS, METADATA_NAME, N_CHANNELS, STATS_METADATA_NAME};
use super::writer::Worker;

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

/// One open segment.
pub(super) struct Segment<W: Output> {
    pub(super) writer: mcap::Writer<Counted<W>>,
    pub(super) bytes: Arc<AtomicU64>,
    pub(super) path: PathBuf,
    pub(super) index: u64,
    pub(super) channel_ids: [u16; N_CHANNELS],
    /// Log time of the first record written to it.
    pub(super) first_t_ns: Option<u64>,
    pub(super) counts: Counts,
}

/// Messages per channel.
#[derive(Debug, Clone, Copy, Default)]
pub(super) struct Counts(pub(super) [u64; N_CHANNELS]);

impl Counts {
    pub(super) fn total(&self) -> u64 {
        self.0.iter().sum()
    }
}

/// Creates segment `index`: header, `tandem` metadata (the caller's pairs and `segment`),
/// schemas and channels.
pub(super) fn open_segment<O: Opener>(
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

/// The `tandem_stats` Metadata record written last in each segment: what the recorder counted
/// in it, so a reader can tell a complete segment from one cut short, and one that lost
/// records to a full ring (`dropped` counts since the recording started).
pub(super) fn stats_metadata(counts: &Counts, dropped: u64) -> Metadata {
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

impl<O: Opener> Worker<O> {
    pub(super) fn rotation_due(&self, t_ns: u64, factor: u64) -> bool {
        let Some(seg) = self.segment.as_ref() else { return false };
        let bytes = seg.bytes.load(Ordering::Relaxed);
        self.cfg.rotate_bytes.is_some_and(|b| bytes >= b.saturating_mul(factor))
            || self
                .cfg
                .rotate_ns
                .is_some_and(|d| seg.first_t_ns.is_some_and(|f| t_ns.saturating_sub(f) >= d.saturating_mul(factor)))
    }

    /// Finishes the current segment and opens the next; then applies the retention limits.
    pub(super) fn rotate(&mut self, t_ns: u64) {
        let Some(seg) = self.segment.take() else { return };
        match self.close_segment(seg, true) {
            Ok(()) => {}
            Err(err) => return self.fail(err, t_ns),
        }
        self.open_next(t_ns);
    }

    pub(super) fn open_next(&mut self, t_ns: u64) {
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
    pub(super) fn close_segment(&mut self, mut seg: Segment<O::Out>, soon: bool) -> Result<(), RecorderError> {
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
}

#[cfg(test)]
// The workspace warns on unwrap/expect; a failing unwrap is how a test fails.
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    #[test]
    fn segment_names_sort_in_time_order_and_keep_the_stem() {
        let base = Path::new("/data/run.mcap");
        assert_eq!(segment_path(base, 0, false), base);
        assert_eq!(segment_path(base, 1, false), Path::new("/data/run_000001.mcap"));
        assert_eq!(segment_path(base, 0, true), Path::new("/data/run_000000.mcap"));
        assert_eq!(segment_path(Path::new("run"), 12, true), Path::new("run_000012"));
        let names: Vec<PathBuf> = (0..12).map(|k| segment_path(base, k * 97, true)).collect();
        let mut sorted = names.clone();
        sorted.sort();
        assert_eq!(names, sorted);
    }

    #[test]
    fn the_trailer_counts_each_channel() {
        let m = stats_metadata(&Counts([5, 2, 1, 0, 3, 4]), 7);
        assert_eq!(m.name, STATS_METADATA_NAME);
        let get = |k: &str| m.metadata[k].parse::<u64>().unwrap();
        assert_eq!((get("messages"), get("frames"), get("send_errors"), get("api_requests")), (15, 5, 3, 4));
        assert_eq!(get("dropped"), 7);
    }
}
