//! Bit-exact replay: a stepped emulator session of over 60 s, with moves in every mode, a
//! degrade fault and a recovery, replays through the control law to zero divergences; the same
//! recording with one gain changed reports the first differing cycle.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::{Path, PathBuf};

use tandem_daemon::config::Config;
use tandem_daemon::cycle::clock::StepClock;
use tandem_daemon::embedded;
use tandem_daemon::recording::{self, RecorderConfig, Recording};
use tandem_daemon::replay::{self, Exactness};
use tandem_daemon::telemetry::{AxisState, Command, Mode, Policy};
use tandem_drivers::MemBus;
use tandem_sim::faults::{Fault, FaultKind};

fn temp(name: &str) -> PathBuf {
    std::env::temp_dir().join(format!("tandem-replay-{}-{name}.mcap", std::process::id()))
}

fn degrade_config() -> Config {
    let text = tandem_daemon::config::EMBEDDED_SIM_TOML.replace("policy = \"stop_all\"", "policy = \"degrade\"");
    let cfg = Config::from_toml("config/sim.toml", &text).unwrap();
    assert_eq!(cfg.supervision.policy, Policy::Degrade);
    cfg
}

/// Bring-up, moves in single, preload and preload_bias (modes changed through the command ring),
/// node 2 lost under `degrade`, moves while degraded, the fault cleared and reset, moves again,
/// shutdown. Returns the number of control cycles.
fn session(path: &Path) -> u64 {
    let cfg = degrade_config();
    let plant = embedded::plant_for(&cfg).unwrap();
    let bus = MemBus::new();
    let (mut sink, rec) = recording::start(
        RecorderConfig::new(path),
        &[("config_toml", &cfg.text), ("config_source", &cfg.source), ("version", "test")],
    )
    .unwrap();
    sink.set_lossless(true);
    let (mut commands, cmd_rx) = rtrb::RingBuffer::new(16);
    let mut r =
        embedded::runner_on(&cfg, StepClock::new(), &plant, &bus).unwrap().with_recorder(sink).with_commands(cmd_rx);
    r.bring_up().unwrap();
    let run = |r: &mut tandem_tests::SimRunner, n: u64| {
        for _ in 0..n {
            r.run_cycle();
        }
    };
    for (mode, targets) in [
        (Mode::Single, [20.0, -4.0, 35.5]),
        (Mode::Preload, [10.0, 42.0, -5.0]),
        (Mode::PreloadBias, [25.0, 0.5, 60.0]),
    ] {
        commands.push(Command::SetMode(mode)).unwrap();
        run(&mut r, 1500);
        assert_eq!(r.controller().mode(), mode);
        for t in targets {
            commands.push(Command::move_to(f64::to_radians(t))).unwrap();
            run(&mut r, 4000);
        }
    }
    // A member lost under `degrade`: the other carries on.
    r.sim_mut().inject(Fault::node(2, FaultKind::Drop { fraction: 1.0 }));
    run(&mut r, 500);
    assert_eq!(r.axis_state(), AxisState::Degraded);
    for t in [15.0, 30.0] {
        assert!(r.set_target(f64::to_radians(t)));
        run(&mut r, 4000);
    }
    // Recovery: the fault ends, a reset re-enables both.
    r.sim_mut().clear_faults();
    run(&mut r, 100);
    commands.push(Command::FaultReset).unwrap();
    run(&mut r, 3000);
    assert_eq!(r.axis_state(), AxisState::Enabled, "re-enabled after the reset");
    for t in [-3.0, 22.0] {
        commands.push(Command::move_to(f64::to_radians(t))).unwrap();
        run(&mut r, 4000);
    }
    let cycles = r.cycle();
    r.shutdown();
    drop(r);
    let stats = rec.finish().unwrap();
    assert_eq!(stats.dropped, 0);
    cycles
}

fn no_progress(_: usize, _: usize) {}

#[test]
fn a_60_s_session_replays_bit_exact_and_a_changed_gain_diverges() {
    let path = temp("session");
    let cycles = session(&path);
    assert!(cycles >= 60_000, "at least 60 s of 1 ms cycles: {cycles}");
    let rec: Recording = recording::read(&path).unwrap();
    let bytes = std::fs::metadata(&path).unwrap().len();

    let summary = replay::summarize(&rec, None, &mut no_progress);
    assert_eq!(summary.cycles, rec.cycles.len() as u64);
    assert!(summary.stepped);
    assert!(summary.moves.len() >= 14, "{} moves", summary.moves.len());
    assert_eq!(summary.events_by_kind.get("move_accepted"), Some(&13), "every move was accepted");
    assert_eq!(summary.events_by_kind.get("fault"), Some(&1));
    assert_eq!(summary.events_by_kind.get("fault_reset"), Some(&1));
    assert_eq!(summary.dropped, Some(0));
    assert!(summary.missed_cycles > 0, "the lost drive's TPDOs are missed");
    assert!(summary.bus_load > 0.1 && summary.bus_load < 1.0, "{}", summary.bus_load);
    println!("{summary}");

    let report = replay::verify(&rec, None, &mut no_progress).unwrap();
    println!("{report}");
    println!("recording: {bytes} bytes, {} messages", rec.messages.len());
    assert_eq!(report.exactness, Exactness::Bytes);
    assert!(report.passed(), "{report}");
    assert_eq!(report.matched, rec.messages.len());
    assert_eq!(report.replayed, rec.messages.len());

    // One gain changed: the replay must tell where it first decides otherwise.
    let text = rec.metadata["config_toml"].replace("kp_nm_per_rad = 150.0", "kp_nm_per_rad = 151.0");
    assert_ne!(text, rec.metadata["config_toml"]);
    let changed = replay::verify(&rec, Some(&text), &mut no_progress).unwrap();
    println!("{changed}");
    let d = changed.divergence.as_ref().expect("a changed kp must diverge");
    let cycle = d.cycle.expect("the divergence is in a control cycle, not in bring-up");
    let c = changed.cycle_divergence.as_ref().expect("a cycle record differs too");
    assert_eq!(c.topic, "/control/cycle");
    assert_eq!(c.cycle, Some(cycle), "the first differing cycle record is the cycle of the first difference");
    assert!(c.field.contains("torque") || c.field.contains("reference"), "{}", c.field);
    assert_eq!(d.topic, "/can/frames", "the RPDO goes out before the cycle's record");
    assert_eq!(d.field, "data");
    std::fs::remove_file(&path).ok();
}
