//! The axis ends safe: a dead daemon leaves the drives disabled through their heartbeat
//! consumers, garbage on the bus moves nothing, and the torque never steps at enable, degrade
//! or disable.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use tandem_daemon::clock::StepClock;
use tandem_daemon::config::Config;
use tandem_daemon::embedded;
use tandem_daemon::recorder::{self, RecorderConfig};
use tandem_daemon::recording;
use tandem_daemon::telemetry::{AxisState, Command, Mode, Policy};
use tandem_drivers::MemBus;
use tandem_drivers::cia402::State402;
use tandem_sim::faults::{Fault, FaultKind};
use tandem_tests::{COUNT_RAD, config_with_mode, run, stepped_runner, true_output_rad};

#[test]
fn a_dead_daemon_leaves_the_drives_disabled_within_the_heartbeat_timeout() {
    let cfg = config_with_mode(Mode::PreloadBias);
    let timeout_cycles = u64::from(cfg.supervision.drive_heartbeat_timeout_ms); // 1 ms cycles
    let hb_cycles = u64::from(cfg.daemon.heartbeat_ms);
    let mut r = stepped_runner(&cfg, 5);
    assert!(r.set_target(25f64.to_radians()));
    run(&mut r, 800);
    for i in 0..2 {
        assert_eq!(r.sim().emulator().drive_state(i), Some(State402::OperationEnabled));
        assert_ne!(r.sim().emulator().applied_torque_nm(i), 0.0, "preload is on");
    }
    // The cycle dies: no SYNC, no RPDO, no heartbeat, no shutdown path. Only the plant runs.
    let mut off_after = None;
    for k in 1..=timeout_cycles + hb_cycles + 5 {
        r.idle(1);
        let e = r.sim().emulator();
        if (0..2).all(|i| e.applied_torque_nm(i) == 0.0) {
            off_after = Some(k);
            break;
        }
    }
    let k = off_after.expect("the drives removed their torque");
    // The consumer counts from the last heartbeat, which came at most one heartbeat period
    // before the daemon died.
    assert!(k <= timeout_cycles + 1, "torque off {k} cycles after the daemon died (timeout {timeout_cycles})");
    assert!(k + hb_cycles >= timeout_cycles, "not before the timeout ({k})");
    for i in 0..2 {
        // 0x6007 = 2: disable voltage -> Switch on disabled.
        assert_eq!(r.sim().emulator().drive_state(i), Some(State402::SwitchOnDisabled), "drive {i}");
    }
    eprintln!("dead daemon: torque off {k} cycles after the last cycle (consumer timeout {timeout_cycles} ms)");
}

#[test]
fn garbage_on_the_bus_moves_nothing_and_is_counted() {
    let cfg = config_with_mode(Mode::PreloadBias);
    let mut r = stepped_runner(&cfg, 9);
    assert!(r.set_target(40f64.to_radians()));
    run(&mut r, 2500);
    let before = true_output_rad(&r);
    let unexpected_before = r.unexpected_frames();
    r.sim_mut().inject(Fault::bus(FaultKind::Garbage { fraction: 0.1 }));
    let mut max_dev: f64 = 0.0;
    for _ in 0..10_000 {
        r.run_cycle();
        max_dev = max_dev.max((true_output_rad(&r) - before).abs());
    }
    let garbage = r.sim().emulator().garbage_sent();
    let counted = r.unexpected_frames() - unexpected_before;
    let dev_counts = max_dev / COUNT_RAD;
    eprintln!(
        "garbage: {garbage} frames in 10 s, {counted} counted by the daemon, output moved {dev_counts:.2} counts at most"
    );
    // 10 % of the traffic: 6 normal frames per cycle, so at least 0.6 garbage frames per cycle.
    assert!(garbage as f64 >= 0.1 / 0.9 * 6.0 * 10_000.0 * 0.9, "garbage was {garbage} frames");
    assert_eq!(counted, garbage, "every garbage frame is counted");
    assert!(dev_counts <= 2.0, "output moved {dev_counts} counts");
    assert_eq!(r.last_fault(), None);
    assert_eq!(r.axis_state(), AxisState::Enabled);
}

fn policy_config(policy: Policy) -> Config {
    let text = tandem_daemon::config::EMBEDDED_SIM_TOML
        .replace("policy = \"stop_all\"", &format!("policy = \"{}\"", policy.name()));
    Config::from_toml("config/sim.toml", &text).unwrap()
}

#[test]
fn torque_never_steps_at_enable_degrade_or_disable() {
    let cfg = policy_config(Policy::Degrade);
    let ramp_cycles = cfg.supervision.preload_ramp_ns / cfg.daemon.period_ns;
    let plant = embedded::plant_for(&cfg).unwrap();
    let path = std::env::temp_dir().join(format!("tandem-ramps-{}.mcap", std::process::id()));
    let (mut sink, rec) = recorder::start(RecorderConfig::new(&path), &[]).unwrap();
    sink.set_lossless(true);
    let (mut tx, rx) = rtrb::RingBuffer::new(8);
    let bus = MemBus::new();
    let mut r =
        embedded::runner_on(&cfg, StepClock::new(), &plant, &bus).unwrap().with_recorder(sink).with_commands(rx);
    r.bring_up().unwrap();
    assert!(r.set_target(30f64.to_radians()));
    run(&mut r, 1500);
    r.sim_mut().inject(Fault::node(2, FaultKind::Drop { fraction: 1.0 }));
    run(&mut r, 1500);
    assert_eq!(r.axis_state(), AxisState::Degraded);
    assert_eq!(r.controller().mode(), Mode::Single);
    tx.push(Command::Disable).unwrap();
    run(&mut r, 600);
    assert_eq!(r.axis_state(), AxisState::Disabled);
    r.shutdown();
    drop(r);
    rec.finish().unwrap();
    let file = recording::read(&path).unwrap();
    std::fs::remove_file(&path).ok();

    // Allowed change per cycle during a ramp: the torque limit over the ramp time, plus one
    // per-mille step of the drive's rated torque (the RPDO's resolution).
    let limit = cfg.axis.drives[0].torque_limit_nm;
    let quantum = 0.25 * 20.0 / 1000.0;
    let allowed = limit / ramp_cycles as f64 + quantum + 1e-9;
    let torque = |c: &serde_json::Value, i: usize| c["drives"][i]["torque_cmd_nm"].as_f64().unwrap();
    let state = |c: &serde_json::Value| c["axis_state"].as_str().unwrap().to_string();
    let mut checked = [0usize; 3];
    let mut worst: f64 = 0.0;
    let mut lost_drive_cut = false;
    for w in file.cycles.windows(2) {
        let (a, b) = (&w[0], &w[1]);
        if b["ramping"] != true {
            continue;
        }
        let sb = state(b);
        let which = match sb.as_str() {
            // The slew limit may stay a few cycles past the end of the enable ramp.
            "enabling" | "enabled" => 0,
            "degraded" => 1,
            "disabling" => 2,
            other => panic!("a ramp in state {other}"),
        };
        // The lost drive (index 1) is cut at once when it is lost: off, not ramped.
        let drives: &[usize] = if which == 1 { &[0] } else { &[0, 1] };
        if which == 1 {
            lost_drive_cut |= torque(b, 1) == 0.0;
        }
        for &i in drives {
            let step = (torque(b, i) - torque(a, i)).abs();
            worst = worst.max(step);
            assert!(
                step <= allowed,
                "{sb}: drive {i} torque stepped by {step:.4} N m (allowed {allowed:.4}) at cycle {}",
                b["cycle"]
            );
            checked[which] += 1;
        }
    }
    assert!(lost_drive_cut, "the lost drive has its torque off");
    eprintln!(
        "ramps: {checked:?} drive-cycles checked (enable, degrade, disable), worst step {worst:.4} N m, allowed {allowed:.4}"
    );
    assert!(checked.iter().all(|c| *c > 50), "each ramp was seen: {checked:?}");
}

#[test]
fn error_frames_are_events_and_bus_off_stops_all() {
    use tandem_drivers::{CanBus, Frame};
    let cfg = policy_config(Policy::Degrade);
    let plant = embedded::plant_for(&cfg).unwrap();
    let path = std::env::temp_dir().join(format!("tandem-errframes-{}.mcap", std::process::id()));
    let (mut sink, rec) = recorder::start(RecorderConfig::new(&path), &[]).unwrap();
    sink.set_lossless(true);
    let bus = MemBus::new();
    let mut kernel = bus.endpoint(); // stands in for the controller reporting errors
    let mut r = embedded::runner_on(&cfg, StepClock::new(), &plant, &bus).unwrap().with_recorder(sink);
    r.bring_up().unwrap();
    run(&mut r, 100);
    // Error warning (controller class 0x004, data[1] = TX_WARNING): an event, not a fault.
    let warn = Frame::from_raw(tandem_drivers::frame::ERR_FLAG | 0x004, &[0, 0x08, 0, 0, 0, 0, 0, 0]).unwrap();
    kernel.send(&warn).unwrap();
    run(&mut r, 10);
    assert_eq!(r.last_fault(), None);
    assert_eq!(r.axis_state(), AxisState::Enabled);
    // Bus-off (class 0x040): no policy survives it.
    let off = Frame::from_raw(tandem_drivers::frame::ERR_FLAG | 0x040, &[0; 8]).unwrap();
    kernel.send(&off).unwrap();
    run(&mut r, 2);
    assert_eq!(r.last_fault().map(|f| f.1), Some(tandem_daemon::telemetry::FaultCode::BusOff));
    assert_eq!(r.axis_state(), AxisState::Faulted);
    r.shutdown();
    drop(r);
    rec.finish().unwrap();
    let file = recording::read(&path).unwrap();
    std::fs::remove_file(&path).ok();
    let classes: Vec<f64> =
        file.events.iter().filter(|e| e["kind"] == "bus_error_frame").filter_map(|e| e["value"].as_f64()).collect();
    assert_eq!(classes, vec![4.0, 64.0], "one event per error class");
}

#[test]
fn live_parameters_apply_in_motion_and_keep_the_rest() {
    use tandem_daemon::telemetry::LiveParams;
    let cfg = policy_config(Policy::StopAll);
    let (mut tx, rx) = rtrb::RingBuffer::new(4);
    let mut r = embedded::runner(&cfg, StepClock::new(), Some(3)).unwrap().with_commands(rx);
    r.bring_up().unwrap();
    let mut slow = cfg.control;
    slow.velocity_limit_rad_s = 30f64.to_radians();
    slow.kp_nm_per_rad = 140.0;
    slow.eps_rad[0] = 0.0; // not reloadable: must stay
    let live = LiveParams {
        control: slow,
        in_position_rad: 5.0 * COUNT_RAD,
        following_error_limit_rad: 10f64.to_radians(),
        torque_difference_limit_nm: 20.0,
    };
    tx.push(Command::SetParams(live)).unwrap();
    run(&mut r, 1);
    assert_eq!(r.controller().params().kp_nm_per_rad, 140.0);
    assert_eq!(r.controller().params().eps_rad[0], cfg.control.eps_rad[0], "eps is not changed in motion");
    assert!(r.set_target(40f64.to_radians()));
    let mut vmax: f64 = 0.0;
    for _ in 0..1500 {
        r.run_cycle();
        vmax = vmax.max(r.controller().profile().velocity_rad_s.abs());
    }
    assert!(vmax <= 30f64.to_radians() + 1e-9, "profile velocity {} deg/s", vmax.to_degrees());
    assert!(vmax > 29f64.to_radians());
    assert_eq!(r.last_fault(), None);
}
