//! Another reader agrees: the `mcap` package from PyPI (a reader tandem does not contain) reads
//! every kind of file the project writes — a live recording, each segment of a rotated one, a
//! file rewritten by `recover`, the committed fixture — and its message counts agree with tandem's own summary, per topic, per
//! direction, per CAN id and per event kind. A file cut short is refused by that strict reader;
//! `recover` makes it acceptable again.
//!
//! The script is tests/py/mcap_counts.py. It runs in a virtualenv under the target directory
//! with pinned `mcap` and `zstandard` from PyPI, made on first use. Without python3 or without
//! PyPI the test fails (it never skips): `.ci/run` installs python3 and its venv module.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use serde_json::Value;
use tandem_daemon::cycle::clock::StepClock;
use tandem_daemon::embedded;
use tandem_daemon::recording::{self, RecorderConfig, Recording};
use tandem_daemon::replay::{self, Summary};
use tandem_daemon::telemetry::{Command as AxisCommand, Mode};
use tandem_drivers::MemBus;
use tandem_sim::faults::{Fault, FaultKind};
use tandem_tests::config_with_mode;

const PYPI_PINS: [&str; 2] = ["mcap==1.6.0", "zstandard==0.26.0"];

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap().to_path_buf()
}

fn temp(name: &str) -> PathBuf {
    std::env::temp_dir().join(format!("tandem-other-reader-{}-{name}.mcap", std::process::id()))
}

fn run(cmd: &mut Command) -> String {
    tandem_tests::run_ok(cmd)
}

/// The virtualenv's python, with the pinned packages installed.
fn python() -> PathBuf {
    tandem_tests::python_venv(&Path::new(env!("CARGO_TARGET_TMPDIR")).join("pyvenv-mcap"), &PYPI_PINS)
}

/// What the Python reader found in each file, in order.
fn python_counts(files: &[&Path]) -> Vec<Value> {
    let out = run(Command::new(python()).arg(root().join("tests/py/mcap_counts.py")).args(files));
    out.lines().map(|l| serde_json::from_str(l).unwrap()).collect()
}

/// A stepped session: moves in two modes, a mode change, an EMCY fault and its reset. With
/// `rotate_bytes` the recording is split into segments; returns how many files it wrote.
fn session(path: &Path, rotate_bytes: Option<u64>) -> u64 {
    let cfg = config_with_mode(Mode::PreloadBias);
    let plant = embedded::plant_for(&cfg).unwrap();
    let bus = MemBus::new();
    let rc = RecorderConfig { rotate_bytes, ..RecorderConfig::new(path) };
    let (mut sink, rec) = recording::start(rc, &[("config_toml", &cfg.text), ("version", "test")]).unwrap();
    sink.set_lossless(true);
    let (mut commands, cmd_rx) = rtrb::RingBuffer::new(16);
    let mut r =
        embedded::runner_on(&cfg, StepClock::new(), &plant, &bus).unwrap().with_recorder(sink).with_commands(cmd_rx);
    r.bring_up().unwrap();
    let cycles = |r: &mut tandem_tests::SimRunner, n: u32| (0..n).for_each(|_| r.run_cycle());
    commands.push(AxisCommand::move_to(25f64.to_radians())).unwrap();
    cycles(&mut r, 1500);
    commands.push(AxisCommand::SetMode(Mode::Preload)).unwrap();
    commands.push(AxisCommand::move_to(5f64.to_radians())).unwrap();
    cycles(&mut r, 1500);
    r.sim_mut().inject(Fault::node(1, FaultKind::Emcy { code: 0x2310 }));
    cycles(&mut r, 50);
    r.sim_mut().clear_faults();
    commands.push(AxisCommand::FaultReset).unwrap();
    cycles(&mut r, 1500);
    commands.push(AxisCommand::move_to(40f64.to_radians())).unwrap();
    cycles(&mut r, 1500);
    r.shutdown();
    drop(r);
    let stats = rec.finish().unwrap();
    assert_eq!(stats.dropped, 0);
    stats.files
}

/// tandem's summary and Python's counts must agree on everything both can count.
fn agree(name: &str, summary: &Summary, rec: &Recording, py: &Value) {
    assert!(py.get("error").is_none(), "{name}: the Python reader refused it: {}", py["error"]);
    let topics = |key: &str| -> BTreeMap<String, u64> {
        py[key].as_object().unwrap().iter().map(|(k, v)| (k.clone(), v.as_u64().unwrap())).collect()
    };
    let per_topic = topics("per_topic");
    assert_eq!(topics("stream_per_topic"), per_topic, "{name}: stream reader against seeking reader");
    assert_eq!(topics("statistics_per_topic"), per_topic, "{name}: statistics record against the messages");
    assert_eq!(per_topic.values().sum::<u64>(), summary.messages, "{name}: messages");
    assert_eq!(py["statistics_messages"].as_u64(), Some(summary.messages), "{name}: statistics message count");
    assert_eq!(per_topic.get("/can/frames").copied().unwrap_or(0), rec.frames.len() as u64, "{name}");
    assert_eq!(per_topic.get("/control/cycle").copied().unwrap_or(0), summary.cycles, "{name}: cycles");
    assert_eq!(py["cycles"].as_u64(), Some(summary.cycles), "{name}: cycles");
    assert_eq!(py["frames_tx"].as_u64(), Some(summary.frames_tx), "{name}: frames tx");
    assert_eq!(py["frames_rx"].as_u64(), Some(summary.frames_rx), "{name}: frames rx");
    let ours: BTreeMap<String, u64> = summary
        .per_id
        .iter()
        .map(|c| {
            (
                format!(
                    "{}:{:X}",
                    if c.direction == tandem_daemon::telemetry::Direction::Tx { "tx" } else { "rx" },
                    c.id
                ),
                c.frames,
            )
        })
        .collect();
    assert_eq!(topics("per_id"), ours, "{name}: frames per id");
    assert_eq!(topics("events_by_kind"), summary.events_by_kind, "{name}: events per kind");
    let meta: Vec<&str> = py["metadata"].as_array().unwrap().iter().map(|v| v.as_str().unwrap()).collect();
    assert!(meta.contains(&"tandem"), "{name}: metadata {meta:?}");
    println!(
        "{name}: Python mcap {} messages ({} frames: {} tx, {} rx; {} cycles; {} events), {} ids: agrees with tandem",
        summary.messages,
        rec.frames.len(),
        summary.frames_tx,
        summary.frames_rx,
        summary.cycles,
        summary.events_by_kind.values().sum::<u64>(),
        ours.len()
    );
}

#[test]
fn the_pypi_mcap_reader_agrees_with_tandems_summary_on_every_file_kind() {
    let live = temp("live");
    assert_eq!(session(&live, None), 1);
    // The same session in segments of about 256 KiB: each must stand alone for the other reader.
    let rotated = temp("rotated");
    let n_segments = session(&rotated, Some(256 * 1024));
    assert!(n_segments >= 3, "{n_segments} segments");
    let segments: Vec<PathBuf> = (0..n_segments).map(|i| recording::segment_path(&rotated, i, true)).collect();
    let bytes = std::fs::read(&live).unwrap();
    // Cut inside the data, past the first chunks: a SIGKILL mid-recording.
    let cut = temp("cut");
    std::fs::write(&cut, &bytes[..bytes.len() * 2 / 3]).unwrap();
    let recovered = temp("recovered");
    let (partial, stop) = recording::read_truncated(&cut).unwrap();
    assert!(stop.is_some(), "the cut file must read as cut");
    recording::rewrite(&partial, &RecorderConfig::new(&recovered)).unwrap();
    let fixture = root().join("tests/fixtures/tandem-v1.mcap");

    let files: [(&str, &Path); 3] = [("live", &live), ("recovered", &recovered), ("fixture", &fixture)];
    let mut paths: Vec<&Path> = files.iter().map(|(_, p)| *p).collect();
    paths.push(&cut);
    paths.extend(segments.iter().map(PathBuf::as_path));
    let py = python_counts(&paths);
    assert_eq!(py.len(), 4 + segments.len());
    for ((name, path), counts) in files.iter().zip(&py) {
        let rec = recording::read(path).unwrap();
        let summary = replay::summarize(&rec, None, &mut |_, _| {});
        agree(name, &summary, &rec, counts);
    }
    // Each segment alone, and all of them together, agree too.
    let mut total = 0;
    for (i, (seg, counts)) in segments.iter().zip(&py[4..]).enumerate() {
        let rec = recording::read(seg).unwrap();
        let summary = replay::summarize(&rec, None, &mut |_, _| {});
        agree(&format!("segment {i}"), &summary, &rec, counts);
        total += counts["statistics_messages"].as_u64().unwrap();
    }
    assert_eq!(total, py[0]["statistics_messages"].as_u64().unwrap(), "the segments add up to the unsplit file");
    // The live session had its fault: events of several kinds were compared.
    let kinds = py[0]["events_by_kind"].as_object().unwrap();
    assert!(kinds.contains_key("fault") && kinds.contains_key("fault_reset"), "{kinds:?}");
    // The cut file is not a valid MCAP file, and the strict reader says so.
    let err = py[3]["error"].as_str().unwrap_or_else(|| panic!("the Python reader accepted a cut file: {}", py[3]));
    println!(
        "cut at {} of {} bytes: Python refuses it ({err}); recover gave {} messages",
        bytes.len() * 2 / 3,
        bytes.len(),
        partial.messages.len()
    );
    for p in [&live, &cut, &recovered].into_iter().chain(&segments) {
        let _ = std::fs::remove_file(p);
    }
}
