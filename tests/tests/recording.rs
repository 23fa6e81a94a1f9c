//! The recording: complete (every bus frame exactly once, in order) and deterministic (two
//! stepped runs with one seed give byte-identical message streams).

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::PathBuf;

use tandem_daemon::cycle::clock::StepClock;
use tandem_daemon::embedded;
use tandem_daemon::recording::{self, RecorderConfig};
use tandem_daemon::telemetry::{Direction, Mode};
use tandem_drivers::MemBus;
use tandem_tests::config_with_mode;

fn temp(name: &str) -> PathBuf {
    std::env::temp_dir().join(format!("tandem-test-{}-{name}.mcap", std::process::id()))
}

/// Bring up, make three moves, shut down; everything recorded to `path`. Returns the bus log.
fn scripted_run(path: &PathBuf, seed: u64) -> Vec<tandem_drivers::Frame> {
    let cfg = config_with_mode(Mode::PreloadBias);
    let mut plant = embedded::plant_for(&cfg).unwrap();
    plant.seed = seed;
    let bus = MemBus::new().with_log();
    let (mut sink, rec) = recording::start(RecorderConfig::new(path), &[("config_toml", &cfg.text)]).unwrap();
    sink.set_lossless(true);
    let mut r = embedded::runner_on(&cfg, StepClock::new(), &plant, &bus).unwrap().with_recorder(sink);
    r.bring_up().unwrap();
    for target_deg in [30.0f64, 12.5, 47.0] {
        assert!(r.set_target(target_deg.to_radians()));
        for _ in 0..800 {
            r.run_cycle();
        }
    }
    r.shutdown();
    drop(r);
    let stats = rec.finish().unwrap();
    assert_eq!(stats.dropped, 0);
    bus.take_log()
}

#[test]
fn every_bus_frame_is_recorded_exactly_once_in_order() {
    let path = temp("complete");
    let log = scripted_run(&path, 3);
    let rec = recording::read(&path).unwrap();
    assert!(log.len() > 10_000, "a real amount of traffic: {}", log.len());
    let recorded: Vec<_> = rec.frames.iter().map(|f| f.frame).collect();
    assert_eq!(recorded.len(), log.len(), "same number of frames on the bus and in the file");
    assert_eq!(recorded, log, "same frames in the same order");
    let tx = rec.frames.iter().filter(|f| f.direction == Direction::Tx).count();
    assert!(tx > 0 && tx < rec.frames.len(), "both directions present");
    assert!(rec.cycles.len() >= 2400, "one record per control cycle: {}", rec.cycles.len());
    let c = &rec.cycles[100];
    for key in ["target_rad", "output_rad", "delta_rad", "setpoint_rad", "wake_late_ns", "compute_ns", "drives"] {
        assert!(c.get(key).is_some(), "cycle record has {key}");
    }
    let d = &c["drives"][0];
    for key in ["position_rad", "reference_rad", "eps_rad", "torque_cmd_nm", "torque_actual_nm", "state"] {
        assert!(d.get(key).is_some(), "drive record has {key}");
    }
    assert!(rec.metadata.contains_key("config_toml"));
    let kinds: Vec<_> = rec.events.iter().map(|e| e["kind"].as_str().unwrap_or("").to_string()).collect();
    assert!(
        kinds.contains(&"drives_enabled".to_string()) && kinds.contains(&"drives_disabled".to_string()),
        "{kinds:?}"
    );
    std::fs::remove_file(&path).ok();
}

/// FNV-1a 64 over every message's topic, log time, sequence and data, in file order.
fn digest(messages: &[recording::RawMessage]) -> String {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    let mut eat = |bytes: &[u8]| {
        for &b in bytes {
            h ^= u64::from(b);
            h = h.wrapping_mul(0x0100_0000_01b3);
        }
    };
    for m in messages {
        eat(m.topic.as_bytes());
        eat(&m.log_time.to_le_bytes());
        eat(&m.sequence.to_le_bytes());
        eat(&m.data);
    }
    format!("fnv1a64:{h:016x}")
}

#[test]
fn two_stepped_runs_with_one_seed_record_identical_messages() {
    let (a, b, c) = (temp("det-a"), temp("det-b"), temp("det-c"));
    scripted_run(&a, 11);
    scripted_run(&b, 11);
    scripted_run(&c, 12);
    let ra = recording::read(&a).unwrap();
    let rb = recording::read(&b).unwrap();
    let rc = recording::read(&c).unwrap();
    assert!(!ra.messages.is_empty());
    assert_eq!(ra.messages.len(), rb.messages.len());
    for (i, (x, y)) in ra.messages.iter().zip(&rb.messages).enumerate() {
        assert_eq!(x, y, "message {i} differs");
    }
    assert_ne!(ra.messages, rc.messages, "another seed gives another run");
    // The digest of the whole message stream (topic, log time, sequence, bytes), printed so a
    // restructuring can show its recordings are unchanged (`--nocapture`; issue 16).
    println!("messages {}: {}", ra.messages.len(), digest(&ra.messages));
    for p in [a, b, c] {
        std::fs::remove_file(&p).ok();
    }
}
