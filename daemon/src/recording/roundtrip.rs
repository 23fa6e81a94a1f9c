//! Tests of the writing and the reading side together: what the writer thread writes, in one
//! file or in segments, after a write error or a crash, reads back as it was recorded. Test code
//! only, above both sides, so neither side's own tests need the other.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{self, BufWriter, Seek, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use proptest::prelude::*;
use tandem_drivers::Frame;

use super::config::{RecorderConfig, RecorderStats};
use super::encode::Encoder;
use super::output::{Opener, Output, open_file};
use super::reader::{self as recording, RecordedFrame, decode_frame, read, read_truncated};
use super::rotation::segment_path;
use super::samples::{all_files, cycles_then_frames, remove_quietly, sample_records, temp_path};
use super::schema::{CHANNELS, N_CHANNELS, TOPIC_CYCLE};
use super::sink::RecordSink;
use super::writer::{record_time, start, start_with};
use crate::recording::RecorderError;
use crate::telemetry::{CycleRecord, Direction, Event, EventKind, FaultCode, FrameRecord, Record};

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
    let cfg = RecorderConfig { rotate_ns: Some(100_000_000), keep_bytes: Some(60_000), ..RecorderConfig::new(&base) };
    let (mut sink, rec) = start(cfg, &[]).unwrap();
    for r in cycles_then_frames(1050) {
        sink.push(r);
    }
    rec.finish().unwrap();
    let kept: Vec<PathBuf> = all_files(&dir).into_iter().filter(|p| p.to_string_lossy().contains("bytes_")).collect();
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
    let cfg = RecorderConfig { chunk_size_bytes: 4096, retry: Duration::from_millis(20), ..RecorderConfig::new(&base) };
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

fn write(path: &Path, records: &[Record], chunk_size_bytes: u64) {
    let cfg = RecorderConfig { chunk_size_bytes, ..RecorderConfig::new(path) };
    let (mut sink, recorder) = start(cfg, &[("config_toml", "a = 1\n")]).unwrap();
    for &r in records {
        sink.push(r);
    }
    recorder.finish().unwrap();
}

#[test]
fn a_file_cut_short_gives_a_prefix() {
    let path = temp_path("full");
    let records = sample_records(6000);
    write(&path, &records, 4096);
    let full = read(&path).unwrap();
    let (again, stop) = read_truncated(&path).unwrap();
    assert!(stop.is_none(), "{stop:?}");
    assert_eq!(again, full);

    let bytes = std::fs::read(&path).unwrap();
    let cut_path = temp_path("cut");
    let mut last = 0;
    for frac in [0.1, 0.5, 0.9, 0.99] {
        let cut = (bytes.len() as f64 * frac) as usize;
        std::fs::write(&cut_path, &bytes[..cut]).unwrap();
        assert!(read(&cut_path).is_err());
        let (part, stop) = read_truncated(&cut_path).unwrap();
        assert!(stop.is_some());
        assert_eq!(part.metadata, full.metadata);
        assert_eq!(part.messages[..], full.messages[..part.messages.len()]);
        assert_eq!(part.frames[..], full.frames[..part.frames.len()]);
        assert!(part.messages.len() >= last);
        last = part.messages.len();
    }
    assert!(last > records.len() / 2, "a 99% file kept only {last} messages");
    remove_quietly(&path);
    remove_quietly(&cut_path);
}

fn any_frame() -> impl Strategy<Value = Frame> {
    (any::<u32>(), 0u8..=15, any::<[u8; 8]>()).prop_map(|(id, len, mut data)| {
        for b in data.iter_mut().skip(usize::from(len.min(8))) {
            *b = 0;
        }
        Frame { id, len, data }
    })
}

proptest! {
    #[test]
    fn any_frame_round_trips(
        frame in any_frame(),
        t_ns in any::<u64>(),
        tx in any::<bool>(),
        kernel_ts_ns in any::<Option<u64>>(),
    ) {
        let direction = if tx { Direction::Tx } else { Direction::Rx };
        let record = Record::Frame(FrameRecord { t_ns, direction, frame, kernel_ts_ns });
        let mut buf = Vec::new();
        Encoder::default().encode(&record, &mut buf).unwrap().unwrap();
        let got = decode_frame(&buf).unwrap();
        prop_assert_eq!(got, RecordedFrame { t_ns, direction, frame, kernel_ts_ns });
    }
}

#[test]
fn identities_are_device_metadata_in_their_segment_and_every_later_one() {
    use crate::telemetry::{DeviceIdentity, DeviceName, DeviceRole, IdentityRecord};
    let dir = temp_path("identity");
    let base = dir.join("run.mcap");
    let cfg =
        RecorderConfig { chunk_size_bytes: 16 * 1024, rotate_bytes: Some(64 * 1024), ..RecorderConfig::new(&base) };
    let (mut sink, rec) = start(cfg, &[]).unwrap();
    sink.set_lossless(true);
    let drive = IdentityRecord {
        t_ns: 5,
        identity: DeviceIdentity {
            role: DeviceRole::Drive(0),
            node_id: 1,
            device_type: 0x0002_0192,
            vendor_id: Some(0x0054_4E44),
            product_code: Some(0x0402_0001),
            serial_number: Some(0xDEAD_BEEF),
            name: DeviceName::new(b"a drive"),
        },
    };
    // No 0x1018:2/4 and no 0x1008: no keys for them.
    let encoder = IdentityRecord {
        t_ns: 6,
        identity: DeviceIdentity {
            role: DeviceRole::Encoder,
            node_id: 10,
            device_type: 0x0001_0196,
            vendor_id: Some(7),
            product_code: None,
            serial_number: None,
            name: DeviceName::new(b""),
        },
    };
    sink.push(Record::Identity(drive));
    sink.push(Record::Identity(encoder));
    let records = cycles_then_frames(6000);
    for &r in &records[..records.len() / 2] {
        sink.push(r);
    }
    // Read again after a re-configuration: another drive answers there now.
    let swapped = IdentityRecord {
        t_ns: 3_000_000_000,
        identity: DeviceIdentity { serial_number: Some(1234), ..drive.identity },
    };
    sink.push(Record::Identity(swapped));
    for &r in &records[records.len() / 2..] {
        sink.push(r);
    }
    let stats = rec.finish().unwrap();
    assert_eq!(stats.messages, records.len() as u64, "identities are no messages");
    let files = all_files(&dir);
    assert!(files.len() >= 4, "{files:?}");
    let line = |r: &IdentityRecord| r.identity.to_string();
    for (k, f) in files.iter().enumerate() {
        let seg = recording::read(f).unwrap();
        let got: Vec<String> = seg.identities().iter().map(ToString::to_string).collect();
        let first_drive = if seg.devices.iter().any(|d| d.serial_number == Some(1234)) { &swapped } else { &drive };
        assert_eq!(got, [line(first_drive), line(&encoder)], "segment {k} names both devices");
    }
    let (all, damage) = recording::read_segments(&files).unwrap();
    assert!(damage.is_empty());
    let got: Vec<String> = all.devices.iter().map(ToString::to_string).collect();
    assert_eq!(got, [line(&drive), line(&encoder), line(&swapped)], "the copies at segment starts left out");
    let e = &all.devices[1];
    assert_eq!((e.role.as_str(), e.index, e.node_id, e.t_ns), ("encoder", None, 10, 6));
    assert_eq!((e.product_code, e.serial_number, e.device_name.as_deref()), (None, None, None));
    assert_eq!((all.devices[0].index, all.devices[0].device_name.as_deref()), (Some(0), Some("a drive")));
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_robot_records_every_bus_and_axis_into_one_rotated_recording() {
    use super::writer::{AxisLayout, BusLayout, RobotLayout, start_robot};
    use crate::telemetry::{DeviceIdentity, DeviceName, DeviceRole, IdentityRecord};
    let dir = temp_path("robot");
    let base = dir.join("robot.mcap");
    let cfg =
        RecorderConfig { chunk_size_bytes: 16 * 1024, rotate_bytes: Some(64 * 1024), ..RecorderConfig::new(&base) };
    let layout = RobotLayout {
        buses: vec![
            BusLayout { name: "arm".into(), interface: Some("can0".into()) },
            BusLayout { name: "hand".into(), interface: None },
        ],
        axes: vec![
            AxisLayout { name: "shoulder".into(), bus: 0, config_toml: "[axis]\nname = \"shoulder\"\n".into() },
            AxisLayout { name: "elbow".into(), bus: 0, config_toml: "e".into() },
            AxisLayout { name: "arm".into(), bus: 1, config_toml: "a".into() },
        ],
    };
    let (mut sinks, rec) = start_robot(cfg, &[("robot_toml", "R"), ("version", "test")], &layout).unwrap();
    for s in sinks.buses.iter_mut().chain(sinks.axes.iter_mut()) {
        s.set_lossless(true);
    }
    let encoder = IdentityRecord {
        t_ns: 1,
        identity: DeviceIdentity {
            role: DeviceRole::Encoder,
            node_id: 10,
            device_type: 0x0002_0196,
            vendor_id: Some(7),
            product_code: None,
            serial_number: None,
            name: DeviceName::new(b""),
        },
    };
    // The same role on two axes: two devices.
    sinks.axes[1].push(Record::Identity(encoder));
    sinks.axes[2].push(Record::Identity(IdentityRecord { t_ns: 2, ..encoder }));
    let records = cycles_then_frames(4000);
    let mut pushed: BTreeMap<String, u64> = BTreeMap::new();
    for (k, &r) in records.iter().enumerate() {
        match r {
            Record::Frame(_) => {
                let b = k % 2;
                sinks.buses[b].push(r);
                *pushed.entry(format!("/{}/can/frames", layout.buses[b].name)).or_default() += 1;
            }
            _ => {
                for (a, s) in sinks.axes.iter_mut().enumerate() {
                    s.push(r);
                    *pushed.entry(format!("/{}/control/cycle", layout.axes[a].name)).or_default() += 1;
                }
            }
        }
    }
    drop(sinks);
    let stats = rec.finish().unwrap();
    assert_eq!(stats.messages, pushed.values().sum::<u64>());
    assert_eq!(stats.frames, 4000 * 6);
    assert_eq!(stats.cycles, 4000 * 3);
    let files = all_files(&dir);
    assert!(files.len() >= 3, "{files:?}");
    let topics = crate::recording::schema::robot_channels(&["arm", "hand"], &["shoulder", "elbow", "arm"]).unwrap();
    for f in &files {
        let seg = read(f).unwrap();
        let have: Vec<&String> = seg.channels.iter().collect();
        let mut want: Vec<&String> = topics.iter().map(|c| &c.topic).collect();
        want.sort();
        assert_eq!(have, want, "{f:?}: every segment has every channel");
        assert_eq!(seg.metadata["layout"], "robot");
        assert_eq!(seg.metadata["buses"], "arm,hand");
        assert_eq!(seg.metadata["axes"], "shoulder,elbow,arm");
        assert_eq!(seg.metadata["bus.arm.interface"], "can0");
        assert!(!seg.metadata.contains_key("bus.hand.interface"));
        assert_eq!(seg.metadata["axis.arm.bus"], "hand");
        assert_eq!(seg.metadata["axis.shoulder.config_toml"], "[axis]\nname = \"shoulder\"\n");
        let axes: Vec<Option<String>> = seg.identities().into_iter().map(|d| d.axis).collect();
        assert_eq!(
            axes,
            [Some("arm".to_owned()), Some("elbow".to_owned())],
            "{f:?}: each axis's encoder, named with its axis"
        );
    }
    let (all, damage) = recording::read_segments(&files).unwrap();
    assert!(damage.is_empty());
    let mut counted: BTreeMap<String, u64> = BTreeMap::new();
    let mut last_seq: BTreeMap<String, u32> = BTreeMap::new();
    for m in &all.messages {
        *counted.entry(m.topic.clone()).or_default() += 1;
        let prev = last_seq.insert(m.topic.clone(), m.sequence).unwrap_or(0);
        assert_eq!(m.sequence, prev + 1, "{}: sequence numbers continue across segments", m.topic);
    }
    assert_eq!(counted, pushed);
    let _ = std::fs::remove_dir_all(&dir);
}
