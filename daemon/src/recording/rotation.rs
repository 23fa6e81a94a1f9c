//! Segments: how they are named ([`segment_path`]), opened (header, `tandem` metadata, schemas
//! and channels), closed (the `tandem_stats` trailer), when one is due to end and which old ones
//! retention deletes. The writer thread calls these; this part does not know the thread, and it
//! never reads a file.

use std::collections::{BTreeMap, VecDeque};
use std::io;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

use mcap::records::Metadata;

use super::config::{RecorderConfig, RecorderError, write_options};
use super::output::{Counted, Opener, Output};
use super::schema::{ChannelIndex, ChannelSpec, METADATA_NAME, STATS_METADATA_NAME};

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
    /// The MCAP channel id of each of the file's channels, in their order.
    pub(super) channel_ids: Vec<u16>,
    /// Log time of the first record written to it.
    pub(super) first_t_ns: Option<u64>,
    pub(super) counts: Counts,
}

/// Messages per channel, with each channel's kind.
#[derive(Debug, Clone, Default)]
pub(super) struct Counts {
    pub(super) per: Vec<u64>,
    kinds: Vec<ChannelIndex>,
}

impl Counts {
    /// No messages yet on `channels`.
    pub(super) fn of(channels: &[ChannelSpec]) -> Self {
        Self { per: vec![0; channels.len()], kinds: channels.iter().map(|c| c.kind).collect() }
    }

    pub(super) fn total(&self) -> u64 {
        self.per.iter().sum()
    }

    /// Messages on the channels of `kind`.
    pub(super) fn of_kind(&self, kind: ChannelIndex) -> u64 {
        self.per.iter().zip(&self.kinds).filter(|(_, k)| **k == kind).map(|(n, _)| n).sum()
    }
}

/// Creates segment `index`: header, `tandem` metadata (the caller's pairs and `segment`),
/// schemas and channels.
pub(super) fn open_segment<O: Opener>(
    opener: &mut O,
    cfg: &RecorderConfig,
    metadata: &BTreeMap<String, String>,
    channels: &[ChannelSpec],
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
    pairs.entry(super::schema::PROFILE_DEFAULT_KEY.to_owned()).or_insert_with(|| "out_of_box".to_owned());
    writer.write_metadata(&Metadata { name: METADATA_NAME.to_owned(), metadata: pairs }).map_err(start_err)?;
    let channel_ids = add_channels(&mut writer, channels).map_err(start_err)?;
    Ok(Segment { writer, bytes, path, index, channel_ids, first_t_ns: None, counts: Counts::of(channels) })
}

/// Adds `channels` to `writer` (one schema per kind, added before its first channel) and
/// returns their ids in order.
pub(super) fn add_channels<W: std::io::Write + std::io::Seek>(
    writer: &mut mcap::Writer<W>,
    channels: &[ChannelSpec],
) -> Result<Vec<u16>, mcap::McapError> {
    let mut schemas: BTreeMap<usize, u16> = BTreeMap::new();
    let mut ids = Vec::with_capacity(channels.len());
    for c in channels {
        let schema_id = match schemas.get(&(c.kind as usize)) {
            Some(&id) => id,
            None => {
                let (name, schema) = c.kind.schema();
                let id = writer.add_schema(name, "jsonschema", schema.as_bytes())?;
                schemas.insert(c.kind as usize, id);
                id
            }
        };
        ids.push(writer.add_channel(schema_id, &c.topic, "json", &BTreeMap::new())?);
    }
    Ok(ids)
}

/// The `tandem_stats` Metadata record written last in each segment: what the recorder counted
/// in it, so a reader can tell a complete segment from one cut short, and one that lost
/// records to a full ring (`dropped` counts since the recording started).
pub(super) fn stats_metadata(counts: &Counts, dropped: u64) -> Metadata {
    let c = |k| counts.of_kind(k);
    let pairs = [
        ("messages", counts.total()),
        ("frames", c(ChannelIndex::Frames)),
        ("cycles", c(ChannelIndex::Cycle)),
        ("events", c(ChannelIndex::Events)),
        ("commands", c(ChannelIndex::Commands)),
        ("send_errors", c(ChannelIndex::SendErrors)),
        ("api_requests", c(ChannelIndex::Api)),
        ("dropped", dropped),
    ];
    Metadata {
        name: STATS_METADATA_NAME.to_owned(),
        metadata: pairs.iter().map(|(k, v)| ((*k).to_owned(), v.to_string())).collect(),
    }
}

impl<W: Output> Segment<W> {
    /// Whether a message at `t_ns` finds this segment at `factor` times a rotation limit of
    /// `cfg` (bytes on disk, or time since its first message).
    pub(super) fn rotation_due(&self, cfg: &RecorderConfig, t_ns: u64, factor: u64) -> bool {
        let bytes = self.bytes.load(Ordering::Relaxed);
        cfg.rotate_bytes.is_some_and(|b| bytes >= b.saturating_mul(factor))
            || cfg
                .rotate_ns
                .is_some_and(|d| self.first_t_ns.is_some_and(|f| t_ns.saturating_sub(f) >= d.saturating_mul(factor)))
    }

    /// Writes the segment's trailer (`tandem_stats` with `dropped` since the recording started
    /// and `lost`) and summary and closes it; `soon`: the fsync may finish on another thread
    /// (rotation), else it is waited for (the end of the recording). `messages` (written so
    /// far) is for the error. Gives back the segment's path and size, also when it failed.
    pub(super) fn close(
        mut self,
        dropped: u64,
        lost: u64,
        messages: u64,
        soon: bool,
    ) -> (PathBuf, u64, Result<(), RecorderError>) {
        let path = self.path.clone();
        let write_err = |source| RecorderError::Write { path: path.clone(), messages, source };
        let mut trailer = stats_metadata(&self.counts, dropped);
        trailer.metadata.insert("lost".to_owned(), lost.to_string());
        trailer.metadata.insert("segment".to_owned(), self.index.to_string());
        let result = self.writer.write_metadata(&trailer).map_err(write_err).and_then(|()| {
            self.writer.finish().map_err(write_err)?;
            Ok(())
        });
        let size = self.bytes.load(Ordering::Relaxed);
        if let Err(err) = result {
            return (path, size, Err(err));
        }
        let mut out = self.writer.into_inner().inner;
        let closed = if soon { out.close_soon() } else { out.close() };
        let result = closed.map_err(|source| RecorderError::Close { path: path.clone(), source });
        (path, size, result)
    }
}

/// Opens the next segment, from `*next_index` on. A file that already has the next name is not
/// ours: it is left alone and the next number taken.
pub(super) fn open_next_free<O: Opener>(
    opener: &mut O,
    cfg: &RecorderConfig,
    metadata: &BTreeMap<String, String>,
    channels: &[ChannelSpec],
    next_index: &mut u64,
) -> Result<Segment<O::Out>, RecorderError> {
    let mut result = Err(RecorderError::InvalidConfig("no segment name left"));
    for _ in 0..1000 {
        let index = *next_index;
        *next_index += 1;
        result = open_segment(opener, cfg, metadata, channels, index);
        match &result {
            Err(RecorderError::Create { source, .. }) if source.kind() == io::ErrorKind::AlreadyExists => {}
            _ => break,
        }
    }
    result
}

/// Deletes the oldest `finished` segments of this recording while it holds more files or bytes
/// than `cfg` allows, counting the current one (`current`: its size). The current segment is
/// never deleted; nothing else is touched.
pub(super) fn apply_retention<O: Opener>(
    cfg: &RecorderConfig,
    opener: &mut O,
    finished: &mut VecDeque<(PathBuf, u64)>,
    current: Option<u64>,
) {
    loop {
        let files = finished.len() as u64 + u64::from(current.is_some());
        let bytes = current.unwrap_or(0) + finished.iter().map(|(_, b)| b).sum::<u64>();
        let over = cfg.keep_files.is_some_and(|k| files > k) || cfg.keep_bytes.is_some_and(|k| bytes > k);
        if !over {
            break;
        }
        let Some((path, _)) = finished.pop_front() else { break };
        if let Err(e) = opener.remove(&path) {
            tracing::warn!("retention: cannot delete old segment {}: {e}", path.display());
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
        let mut counts = Counts::of(&crate::recording::schema::one_axis_channels());
        counts.per.copy_from_slice(&[5, 2, 1, 0, 3, 4]);
        let m = stats_metadata(&counts, 7);
        assert_eq!(m.name, STATS_METADATA_NAME);
        let get = |k: &str| m.metadata[k].parse::<u64>().unwrap();
        assert_eq!((get("messages"), get("frames"), get("send_errors"), get("api_requests")), (15, 5, 3, 4));
        assert_eq!(get("dropped"), 7);
        // A robot file: the kinds summed over its buses and axes.
        let robot = crate::recording::schema::robot_channels(&["b0", "b1"], &["x"]).unwrap();
        let mut counts = Counts::of(&robot);
        counts.per.iter_mut().enumerate().for_each(|(i, n)| *n = i as u64 + 1);
        let m = stats_metadata(&counts, 0);
        let get = |k: &str| m.metadata[k].parse::<u64>().unwrap();
        // b0 frames 1, b1 frames 2; x: cycle 3, events 4, commands 5, send errors 6; /events 7, api 8.
        assert_eq!((get("frames"), get("cycles"), get("events"), get("api_requests")), (3, 3, 11, 8));
    }

    impl Output for io::Cursor<Vec<u8>> {}

    /// Opens nothing; remembers what it was told to delete.
    struct Deleter(Vec<PathBuf>);

    impl Opener for Deleter {
        type Out = io::Cursor<Vec<u8>>;
        fn open(&mut self, _path: &Path, _replace: bool) -> Result<Self::Out, RecorderError> {
            Ok(io::Cursor::new(Vec::new()))
        }
        fn remove(&mut self, path: &Path) -> io::Result<()> {
            self.0.push(path.to_owned());
            Ok(())
        }
    }

    #[test]
    fn retention_deletes_the_oldest_finished_segments_only() {
        let seg = |k: u64| (PathBuf::from(format!("run_{k:06}.mcap")), 100);
        let mut opener = Deleter(Vec::new());
        let cfg = RecorderConfig { keep_files: Some(3), ..RecorderConfig::new("run.mcap") };
        let mut finished: VecDeque<_> = (0..5).map(seg).collect();
        apply_retention(&cfg, &mut opener, &mut finished, Some(10));
        assert_eq!(opener.0, [seg(0).0, seg(1).0, seg(2).0]);
        assert_eq!(finished, [seg(3), seg(4)]);

        // By bytes: the current segment counts, and is never deleted itself.
        let cfg = RecorderConfig { keep_bytes: Some(250), ..RecorderConfig::new("run.mcap") };
        let mut opener = Deleter(Vec::new());
        let mut finished: VecDeque<_> = (0..3).map(seg).collect();
        apply_retention(&cfg, &mut opener, &mut finished, Some(400));
        assert!(finished.is_empty());
        assert_eq!(opener.0.len(), 3);
    }
}
