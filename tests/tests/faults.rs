//! Fault injection × fault policy, in the stepped emulator. For every injected fault under
//! every policy: the detection time, the drives' final states and torques, the event in the
//! recording and in the status, and that reset and re-enable work afterwards. The table this
//! prints (run with `--nocapture`) is the one in docs/faults.md.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::PathBuf;

use tandem_daemon::api::status_json;
use tandem_daemon::config::Config;
use tandem_daemon::cycle::clock::StepClock;
use tandem_daemon::embedded;
use tandem_daemon::recording::{self, RecorderConfig};
use tandem_daemon::telemetry::{AxisState, Command, FaultCode, Policy, StatusSnapshot};
use tandem_drivers::MemBus;
use tandem_drivers::cia402::State402;
use tandem_sim::faults::{Fault, FaultKind};
use tandem_tests::{COUNT_RAD, SimRunner};

const DRIVE_HB_TIMEOUT_CYCLES: u64 = 150;

fn config(policy: Policy) -> Config {
    let text = tandem_daemon::config::EMBEDDED_SIM_TOML
        .replace("policy = \"stop_all\"", &format!("policy = \"{}\"", policy.name()));
    Config::from_toml("config/sim.toml", &text).unwrap()
}

struct Rig {
    r: SimRunner,
    status: triple_buffer::Output<StatusSnapshot>,
    commands: rtrb::Producer<Command>,
    rec: Option<recording::Recorder>,
    path: PathBuf,
}

fn rig(policy: Policy, tag: &str) -> Rig {
    let cfg = config(policy);
    let plant = embedded::plant_for(&cfg).unwrap();
    let bus = MemBus::new();
    let path = std::env::temp_dir().join(format!("tandem-faults-{}-{tag}.mcap", std::process::id()));
    let (mut sink, rec) = recording::start(RecorderConfig::new(&path), &[]).unwrap();
    sink.set_lossless(true);
    let (st_in, status) = triple_buffer::triple_buffer(&StatusSnapshot::default());
    let (commands, cmd_rx) = rtrb::RingBuffer::new(16);
    let mut r = embedded::runner_on(&cfg, StepClock::new(), &plant, &bus)
        .unwrap()
        .with_recorder(sink)
        .with_status(st_in)
        .with_commands(cmd_rx);
    r.bring_up().unwrap();
    Rig { r, status, commands, rec: Some(rec), path }
}

fn cycles(r: &mut SimRunner, n: u64) {
    for _ in 0..n {
        r.run_cycle();
    }
}

fn applied(r: &SimRunner, i: usize) -> f64 {
    r.sim().emulator().applied_torque_nm(i)
}

/// Settle at `target_deg`, returns the true output angle.
fn settle(r: &mut SimRunner, target_deg: f64, n: u64) -> f64 {
    assert!(r.set_target(target_deg.to_radians()), "move refused in {:?}", r.axis_state());
    cycles(r, n);
    r.sim().emulator().plant().output_position_rad()
}

#[derive(Debug, Clone, Copy)]
struct Row {
    fault: &'static str,
    policy: Policy,
    code: FaultCode,
    detect_cycles: u64,
    safe_cycles: u64,
    final_state: AxisState,
}

fn inject_name(f: &Fault) -> &'static str {
    f.kind.name()
}

/// The fault, and the node it blames in the daemon (0 = the bus).
fn faults() -> Vec<(Fault, u8)> {
    vec![
        (Fault::node(2, FaultKind::Drop { fraction: 1.0 }), 2),
        (Fault::node(2, FaultKind::Emcy { code: 0x2310 }), 2),
        (Fault::node(2, FaultKind::Corrupt { fraction: 1.0 }), 2),
        (Fault::node(2, FaultKind::Delay { delay_ms: 5.0 }), 2),
        (Fault::node(10, FaultKind::FreezeEncoder), 10),
        (Fault::bus(FaultKind::FillTxQueue), 0),
        (Fault::bus(FaultKind::BusOff), 0),
    ]
}

fn scenario(fault: Fault, blamed: u8, policy: Policy) -> Row {
    let tag = format!("{}-{}", inject_name(&fault), policy.name());
    let mut g = rig(policy, &tag);
    let r = &mut g.r;
    settle(r, 30.0, 600);
    let cfg_timeout_cycles = 3; // supervision.missed_cycles_limit
    r.sim_mut().inject(fault);
    if matches!(fault.kind, FaultKind::FreezeEncoder) {
        // A frozen encoder is invisible at rest: move, so the actuators leave it behind.
        assert!(r.set_target(45f64.to_radians()));
    }
    let start = r.cycle();
    let mut detect = None;
    for _ in 0..2000 {
        r.run_cycle();
        if r.last_fault().is_some() {
            detect = Some(r.cycle() - start);
            break;
        }
    }
    let detect_cycles = detect.unwrap_or_else(|| panic!("{tag}: not detected"));
    let (node, code) = r.last_fault().unwrap();
    assert_eq!(node, blamed, "{tag}: blames node {node} with {code:?} after {detect_cycles} cycles");
    // Which drives must lose their torque: all for stop_all and bus faults, else the faulty one.
    let bus_fault = blamed == 0;
    let all_off = policy == Policy::StopAll || bus_fault;
    let must_be_off: Vec<usize> = if all_off {
        vec![0, 1]
    } else if blamed == 2 {
        vec![1]
    } else {
        vec![]
    };
    let t_detect = r.cycle();
    let mut safe = None;
    for _ in 0..400 {
        if must_be_off.iter().all(|&i| applied(r, i) == 0.0) {
            safe = Some(r.cycle() - t_detect);
            break;
        }
        r.run_cycle();
    }
    let safe_cycles = safe.unwrap_or_else(|| panic!("{tag}: torque not removed"));
    // Detection within the configured timeout plus one cycle.
    match code {
        FaultCode::TpdoTimeout | FaultCode::TxQueueFull => {
            assert!(detect_cycles <= cfg_timeout_cycles + 1, "{tag}: detected after {detect_cycles} cycles")
        }
        FaultCode::DriveFault { emcy_code } => {
            assert_eq!(emcy_code, 0x2310, "{tag}: EMCY code carried");
            assert!(detect_cycles <= 2, "{tag}: detected after {detect_cycles}");
        }
        FaultCode::BusOff => assert!(detect_cycles <= 1, "{tag}: detected after {detect_cycles}"),
        _ => {}
    }
    // Torque off within one cycle of detection when the bus can still carry the command;
    // over a dead bus only the drives' heartbeat consumers (0x1016 / 0x6007) can do it.
    if bus_fault {
        assert!(safe_cycles <= DRIVE_HB_TIMEOUT_CYCLES + 2, "{tag}: safe after {safe_cycles}");
    } else if !must_be_off.is_empty() {
        assert!(safe_cycles <= 1, "{tag}: safe after {safe_cycles} cycles");
    }
    cycles(r, 300);
    let final_state = r.axis_state();
    let expect = match (policy, bus_fault) {
        (_, true) | (Policy::StopAll, _) => AxisState::Faulted,
        (Policy::Degrade, _) => AxisState::Degraded,
        (Policy::Hold, _) => AxisState::Holding,
    };
    assert_eq!(final_state, expect, "{tag}");
    for &i in &must_be_off {
        assert_eq!(applied(r, i), 0.0, "{tag}: drive {i} torque");
    }
    if final_state == AxisState::Faulted {
        // The drives' own states (the daemon may not hear a silenced drive).
        for i in 0..2 {
            let s = r.sim().emulator().drive_state(i).unwrap();
            assert_ne!(s, State402::OperationEnabled, "{tag}: drive {i} disabled");
        }
    }
    // The survivors still hold or move the axis.
    match final_state {
        AxisState::Degraded => {
            let y = settle(r, 35.0, 2500);
            let tol = if blamed == 10 { 0.5 } else { 0.3 };
            assert!((y.to_degrees() - 35.0).abs() < tol, "{tag}: degraded move reached {:.3} deg", y.to_degrees());
        }
        AxisState::Holding => {
            assert!(!r.set_target(40f64.to_radians()), "{tag}: no moves while holding");
        }
        _ => {}
    }
    // The status says why.
    let status = status_json(g.status.read());
    assert_eq!(status["last_fault"]["code"], code.name(), "{tag}: {status}");
    // Reset and re-enable.
    r.sim_mut().clear_faults();
    cycles(r, 5);
    g.commands.push(Command::FaultReset).unwrap();
    let mut enabled = false;
    for _ in 0..3000 {
        r.run_cycle();
        if r.axis_state() == AxisState::Enabled {
            enabled = true;
            break;
        }
    }
    assert!(enabled, "{tag}: not re-enabled, state {:?} fault {:?}", r.axis_state(), r.last_fault());
    let y = settle(r, 40.0, 2500);
    assert!(
        ((y - 40f64.to_radians()) / COUNT_RAD).abs() <= 5.0,
        "{tag}: after reset reached {:.4} deg",
        y.to_degrees()
    );
    // The recording has the event with its cause.
    r.shutdown();
    let rec = g.rec.take().unwrap().finish().unwrap();
    assert_eq!(rec.dropped, 0);
    let file = recording::read(&g.path).unwrap();
    let ev = file.events.iter().find(|e| e["kind"] == "fault").expect("a fault event");
    assert_eq!(ev["code"], code.name(), "{tag}");
    assert_eq!(ev["node_id"], blamed, "{tag}");
    assert!(file.events.iter().any(|e| e["kind"] == "fault_reset"), "{tag}: reset recorded");
    std::fs::remove_file(&g.path).ok();
    Row { fault: inject_name(&fault), policy, code, detect_cycles, safe_cycles, final_state }
}

#[test]
fn every_fault_under_every_policy() {
    let mut rows = Vec::new();
    for (fault, blamed) in faults() {
        for policy in [Policy::StopAll, Policy::Degrade, Policy::Hold] {
            rows.push(scenario(fault, blamed, policy));
        }
    }
    println!("| fault | policy | detected as | cycles to detect | cycles to safe state | final state |");
    println!("|---|---|---|---|---|---|");
    for r in &rows {
        println!(
            "| {} | {} | {} | {} | {} | {} |",
            r.fault,
            r.policy.name(),
            r.code.name(),
            r.detect_cycles,
            r.safe_cycles,
            r.final_state.name()
        );
    }
}

/// The scripted plan of config/sim-faults.toml, run in the embedded emulator: drive 2 goes
/// silent at 5 s of emulator time and the degrade policy carries on with drive 1.
#[test]
fn the_fault_plan_in_the_example_config_runs_in_the_embedded_emulator() {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../config/sim-faults.toml");
    let cfg = Config::from_path(std::path::Path::new(path)).unwrap();
    assert_eq!(cfg.supervision.policy, Policy::Degrade);
    let mut r = embedded::runner(&cfg, StepClock::new(), None).unwrap();
    r.bring_up().unwrap();
    assert!(r.set_target(20f64.to_radians()));
    let mut detected_at_s = None;
    for _ in 0..6000 {
        r.run_cycle();
        if detected_at_s.is_none() && r.last_fault().is_some() {
            detected_at_s = Some(r.sim().emulator().time_ns() as f64 * 1e-9);
        }
    }
    let t = detected_at_s.expect("the planned fault was detected");
    assert!((5.0..=5.004).contains(&t), "detected at {t} s of emulator time");
    assert_eq!(r.last_fault(), Some((2, FaultCode::TpdoTimeout)));
    assert_eq!(r.axis_state(), AxisState::Degraded);
    assert_eq!(r.controller().mode(), tandem_daemon::telemetry::Mode::Single);
    assert!(r.set_target(25f64.to_radians()), "degraded moves are accepted");
}
