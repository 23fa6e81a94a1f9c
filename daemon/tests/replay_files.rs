//! Files the recorder writes, as files: cut at any byte they still give every complete chunk,
//! `tandem-replay recover` makes them whole again, the committed fixture still reads, and the
//! exports read back. The plot needs a TrueType font (`fonts-dejavu-core`, which `.ci/run`
//! installs); without one that test skips, and fails under `CI=true`.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod skip;

use std::path::{Path, PathBuf};
use std::process::Command as Process;

use tandem_daemon::config::Config;
use tandem_daemon::cycle::clock::StepClock;
use tandem_daemon::embedded;
use tandem_daemon::recording::{self, RecorderConfig, Recording};
use tandem_daemon::replay;
use tandem_drivers::Frame;

const BIN: &str = env!("CARGO_BIN_EXE_tandem-replay");

fn temp(name: &str) -> PathBuf {
    std::env::temp_dir().join(format!("tandem-replay-files-{}-{name}", std::process::id()))
}

/// A stepped emulator run: bring-up, two moves of `per_move` cycles, shutdown.
fn record(path: &Path, per_move: u64, chunk_size_bytes: u64) {
    let cfg = Config::embedded().unwrap();
    let recorder_cfg = RecorderConfig { chunk_size_bytes, ..RecorderConfig::new(path) };
    let (mut sink, rec) = recording::start(recorder_cfg, &[("config_toml", &cfg.text), ("version", "test")]).unwrap();
    sink.set_lossless(true);
    let mut r = embedded::runner(&cfg, StepClock::new(), Some(5)).unwrap().with_recorder(sink);
    r.bring_up().unwrap();
    for deg in [30.0f64, 12.0] {
        assert!(r.set_target(deg.to_radians()));
        for _ in 0..per_move {
            r.run_cycle();
        }
    }
    r.shutdown();
    drop(r);
    assert_eq!(rec.finish().unwrap().dropped, 0);
}

/// Messages of each chunk, and where each chunk ends, from the finished file's summary.
fn chunks(bytes: &[u8]) -> Vec<(u64, usize)> {
    let summary = mcap::Summary::read(bytes).unwrap().unwrap();
    let mut out: Vec<(u64, usize)> = summary
        .chunk_indexes
        .iter()
        .map(|c| (c.chunk_start_offset + c.chunk_length, summary.stream_chunk(bytes, c).unwrap().count()))
        .collect();
    out.sort_unstable();
    out
}

#[test]
fn a_file_cut_at_20_random_offsets_gives_every_complete_chunk_and_recovers() {
    let path = temp("full.mcap");
    record(&path, 1500, 32 * 1024);
    let full = recording::read(&path).unwrap();
    let bytes = std::fs::read(&path).unwrap();
    let chunks = chunks(&bytes);
    assert!(chunks.len() > 10, "{} chunks", chunks.len());
    let total: usize = chunks.iter().map(|c| c.1).sum();
    assert_eq!(total, full.messages.len());

    let cut_path = temp("cut.mcap");
    let fixed_path = temp("fixed.mcap");
    let mut x: u64 = 0x9E37_79B9_7F4A_7C15;
    let mut offsets = Vec::new();
    for _ in 0..20 {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        offsets.push((x % bytes.len() as u64) as usize);
    }
    offsets.sort_unstable();
    println!("file {} bytes, {} chunks, {} messages", bytes.len(), chunks.len(), total);
    for cut in offsets {
        std::fs::write(&cut_path, &bytes[..cut]).unwrap();
        let want: usize = chunks.iter().filter(|(end, _)| *end <= cut as u64).map(|c| c.1).sum();
        let (part, stop) = recording::read_truncated(&cut_path).unwrap();
        assert!(stop.is_some(), "a cut file is not whole");
        assert_eq!(part.messages.len(), want, "cut at {cut}: every complete chunk, nothing of the cut one");
        assert_eq!(part.messages[..], full.messages[..want]);
        if want > 0 {
            assert_eq!(part.metadata, full.metadata);
        }
        println!("cut at {cut:>8}: {want:>6} of {total} messages back");

        // recover: a finished file a strict reader takes, with the same messages.
        recording::rewrite(&part, &RecorderConfig::new(&fixed_path)).unwrap();
        let fixed = recording::read(&fixed_path).unwrap();
        assert_eq!(fixed.messages, part.messages);
        assert_eq!(fixed.metadata, part.metadata);
        assert_eq!(fixed.stats.get("recovered").map(String::as_str), Some("true"));
        assert!(mcap::Summary::read(&std::fs::read(&fixed_path).unwrap()).unwrap().is_some());
    }

    // The same through the binary.
    let cut = bytes.len() * 2 / 3;
    std::fs::write(&cut_path, &bytes[..cut]).unwrap();
    let out = Process::new(BIN).args(["recover"]).arg(&cut_path).arg(&fixed_path).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.starts_with("recovered "), "{stdout}");
    let fixed = recording::read(&fixed_path).unwrap();
    let want: usize = chunks.iter().filter(|(end, _)| *end <= cut as u64).map(|c| c.1).sum();
    assert_eq!(fixed.messages[..], full.messages[..want]);
    // A recovered stepped file still verifies up to where it stops.
    let report = replay::verify(&fixed, None, &mut |_, _| {}).unwrap();
    assert!(report.passed(), "{report}");
    assert_eq!(report.matched, fixed.messages.len());
    for p in [&path, &cut_path, &fixed_path] {
        std::fs::remove_file(p).ok();
    }
}

/// A candump log line parsed back by socketcan's candump reader (`tandem_drivers::candump`),
/// which takes only what candump -L writes: six fractional digits, 3- or 8-digit ids.
fn parse_candump(line: &str) -> (u64, String, Frame) {
    let l = tandem_drivers::candump::parse_line(line).unwrap_or_else(|e| panic!("{e}: {line}"));
    (l.t_us, l.iface, l.frame)
}

fn run_bin(args: &[&str]) -> (bool, String, String) {
    let out = Process::new(BIN).args(args).output().unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn the_binary_summarises_verifies_and_exports_what_reads_back() {
    let path = temp("cli.mcap");
    record(&path, 1000, recording::RecorderConfig::DEFAULT_CHUNK_SIZE_BYTES);
    let rec: Recording = recording::read(&path).unwrap();
    let p = path.to_str().unwrap();

    let (ok, stdout, stderr) = run_bin(&[p]);
    assert!(ok, "{stderr}");
    for want in ["duration", "bus load", "frames per id", "SYNC", "cycles", "moves", "events"] {
        assert!(stdout.contains(want), "summary lacks {want}:\n{stdout}");
    }

    let dump = temp("cli.log");
    let csv = temp("cli.csv");
    let (ok, stdout, stderr) = run_bin(&[
        p,
        "--verify",
        "--quiet",
        "--export",
        "candump",
        dump.to_str().unwrap(),
        "--export",
        "csv",
        csv.to_str().unwrap(),
        "--iface",
        "vcan0",
    ]);
    assert!(ok, "{stderr}");
    assert!(stdout.contains("verify: OK"), "{stdout}");

    // candump: the same frames, in order, at the recorded microsecond.
    let text = std::fs::read_to_string(&dump).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines.len(), rec.frames.len());
    for (line, f) in lines.iter().zip(&rec.frames) {
        let (t_us, iface, frame) = parse_candump(line);
        assert_eq!(iface, "vcan0");
        assert_eq!(frame, f.frame, "{line}");
        assert_eq!(t_us, f.t_ns / 1000);
    }

    // csv: a header and one row per cycle, the same number of cells in each.
    let text = std::fs::read_to_string(&csv).unwrap();
    let rows: Vec<&str> = text.lines().collect();
    assert_eq!(rows.len(), rec.cycles.len() + 1);
    let n = rows[0].split(',').count();
    assert!(rows[0].starts_with("cycle,t_ns,") && rows[0].contains("d1_torque_cmd_nm"), "{}", rows[0]);
    assert!(rows.iter().all(|r| r.split(',').count() == n));
    let last: Vec<&str> = rows[rows.len() - 1].split(',').collect();
    assert_eq!(last[0], rec.cycles[rec.cycles.len() - 1]["cycle"].to_string());

    // A gain changed in a config file: exit status 2 and the first differing cycle.
    let cfg = temp("kp.toml");
    std::fs::write(&cfg, rec.metadata["config_toml"].replace("kp_nm_per_rad = 150.0", "kp_nm_per_rad = 140.0"))
        .unwrap();
    let out = Process::new(BIN).args([p, "--verify", "--quiet", "--config", cfg.to_str().unwrap()]).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("DIVERGED") && stdout.contains("first differing cycle record: cycle "), "{stdout}");

    // One-line errors.
    let (ok, _, stderr) = run_bin(&["/nonexistent.mcap"]);
    assert!(!ok);
    assert_eq!(stderr.trim().lines().count(), 1, "{stderr}");
    for f in [&path, &dump, &csv, &cfg] {
        std::fs::remove_file(f).ok();
    }
}

#[test]
fn the_plot_is_a_png() {
    let path = temp("plot.mcap");
    record(&path, 500, recording::RecorderConfig::DEFAULT_CHUNK_SIZE_BYTES);
    let png = temp("plot.png");
    let (ok, _, stderr) =
        run_bin(&[path.to_str().unwrap(), "--quiet", "--plot", png.to_str().unwrap(), "--from", "0.5"]);
    if !ok && stderr.contains("needs a TrueType font") {
        return skip::skip_or_fail("the_plot_is_a_png", stderr.trim());
    }
    assert!(ok, "{stderr}");
    let bytes = std::fs::read(&png).unwrap();
    assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");
    let (ok, _, stderr) = run_bin(&[path.to_str().unwrap(), "--plot", png.to_str().unwrap(), "--from", "500"]);
    assert!(!ok && stderr.contains("no control cycles"), "{stderr}");
    std::fs::remove_file(&path).ok();
    std::fs::remove_file(&png).ok();
}

/// The committed fixture (written by the recorder of its day) must stay readable.
#[test]
fn the_committed_fixture_still_reads() {
    let fixture = Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures/tandem-v1.mcap");
    let rec = recording::read(&fixture).unwrap();
    assert!(rec.metadata.contains_key("config_toml"));
    assert_eq!(rec.stats.get("dropped").map(String::as_str), Some("0"));
    let count = |k: &str| rec.stats[k].parse::<usize>().unwrap();
    assert_eq!(rec.messages.len(), count("messages"));
    assert_eq!(rec.frames.len(), count("frames"));
    assert_eq!(rec.cycles.len(), count("cycles"));
    assert_eq!(rec.events.len(), count("events"));
    assert!(rec.cycles.len() >= 300);
    let kinds: Vec<&str> = rec.events.iter().filter_map(|e| e["kind"].as_str()).collect();
    assert!(kinds.contains(&"move_accepted") && kinds.contains(&"drives_disabled"), "{kinds:?}");
    // Not verified: the fixture pins the file format, not today's control law.
    let s = replay::summarize(&rec, None, &mut |_, _| {});
    assert_eq!(s.cycles as usize, rec.cycles.len());
}

/// Writes the fixture: `cargo test -p tandem-daemon --test replay_files -- --ignored`.
#[test]
#[ignore = "writes tests/fixtures/tandem-v1.mcap; run by hand when the format changes on purpose"]
fn write_the_fixture() {
    let fixture = Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures/tandem-v1.mcap");
    record(&fixture, 100, 64 * 1024);
    let len = std::fs::metadata(&fixture).unwrap().len();
    assert!(len < 200 * 1024, "fixture of {len} bytes");
}

/// A rotated recording: each segment reads and summarises alone, and the list of segments, in
/// order, verifies like one file; a later segment alone says it starts in the middle of a run.
#[test]
fn the_segments_of_a_rotated_recording_replay_as_one() {
    let dir = temp("segments");
    let base = dir.join("run.mcap");
    let cfg = Config::embedded().unwrap();
    let rc = RecorderConfig { rotate_ns: Some(500_000_000), ..RecorderConfig::new(&base) };
    let (mut sink, rec) = recording::start(rc, &[("config_toml", &cfg.text), ("clock", "stepped")]).unwrap();
    sink.set_lossless(true);
    let mut r = embedded::runner(&cfg, StepClock::new(), Some(9)).unwrap().with_recorder(sink);
    r.bring_up().unwrap();
    for deg in [30.0f64, 12.0] {
        assert!(r.set_target(deg.to_radians()));
        for _ in 0..800 {
            r.run_cycle();
        }
    }
    r.stop_and_disable();
    r.shutdown();
    drop(r);
    let stats = rec.finish().unwrap();
    let mut files: Vec<PathBuf> = std::fs::read_dir(&dir).unwrap().map(|e| e.unwrap().path()).collect();
    files.sort();
    assert_eq!(files.len() as u64, stats.files);
    assert!(files.len() >= 4, "{files:?}");
    for f in &files {
        let (ok, stdout, stderr) = run_bin(&[f.to_str().unwrap()]);
        assert!(ok && stdout.contains("cycles"), "{}: {stderr}", f.display());
    }
    let (_, _, stderr) = run_bin(&[files[1].to_str().unwrap(), "--verify", "-q"]);
    assert!(stderr.contains("starts in the middle of the run"), "{stderr}");

    let mut args: Vec<&str> = files.iter().map(|f| f.to_str().unwrap()).collect();
    args.extend(["--verify", "-q"]);
    let (ok, stdout, stderr) = run_bin(&args);
    eprintln!("{stdout}{stderr}");
    assert!(ok && stdout.starts_with("verify: OK"), "{stdout}{stderr}");
    let (all, damage) = recording::read_segments(&files).unwrap();
    assert!(damage.is_empty());
    assert_eq!(all.messages.len() as u64, stats.messages);
    assert!(stdout.contains(&format!("{} of {} messages identical", stats.messages, stats.messages)), "{stdout}");
    std::fs::remove_dir_all(&dir).ok();
}
