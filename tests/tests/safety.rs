//! The axis ends safe: a dead daemon leaves the drives disabled through their heartbeat
//! consumers, garbage on the bus moves nothing, and the torque never steps at enable, degrade
//! or disable.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use tandem_daemon::config::Config;
use tandem_daemon::cycle::clock::StepClock;
use tandem_daemon::embedded;
use tandem_daemon::recording::{self, RecorderConfig};
use tandem_daemon::telemetry::{AxisState, Command, FaultCode, Mode, Policy};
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
    let (mut sink, rec) = recording::start(RecorderConfig::new(&path), &[]).unwrap();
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
    let (mut sink, rec) = recording::start(RecorderConfig::new(&path), &[]).unwrap();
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

/// What a move sent around a transition did.
struct MoveTrace {
    fault: Option<(u8, FaultCode)>,
    /// Largest change of the preload scale (the fraction of every eps in force) in one cycle.
    worst_scale_step: f64,
    /// Largest torque step of drive 1 in one cycle once the law worked in `single` (drive 1 then
    /// carries only what the slew limit left behind, fading).
    worst_idle_drive_step_nm: f64,
    worst_step_nm: f64,
    in_position_after_ms: Option<u64>,
    error_deg: f64,
    state: AxisState,
}

/// From rest at 40 deg: `before` commands (each followed by its number of cycles), a move to
/// 25 deg, and `during` commands at given cycles of the move; 4 s in all.
fn move_around_a_ramp(
    policy: Policy,
    before: &[(Command, u64)],
    during: &[(u64, Command)],
    lose_drive_at: Option<u64>,
) -> MoveTrace {
    let cfg = policy_config(policy);
    let (mut tx, rx) = rtrb::RingBuffer::new(8);
    let mut r = embedded::runner(&cfg, StepClock::new(), Some(3)).unwrap().with_commands(rx);
    r.bring_up().unwrap();
    assert!(r.set_target(40f64.to_radians()));
    run(&mut r, 2500);
    for (c, gap) in before {
        tx.push(*c).unwrap();
        run(&mut r, *gap);
    }
    let target = 25f64.to_radians();
    tx.push(Command::move_to(target)).unwrap();
    let torque = |r: &tandem_tests::SimRunner| [0, 1].map(|i| r.sim().emulator().applied_torque_nm(i));
    let mut last = torque(&r);
    let mut last_scale = r.controller().preload_scale();
    let mut t = MoveTrace {
        fault: None,
        worst_scale_step: 0.0,
        worst_idle_drive_step_nm: 0.0,
        worst_step_nm: 0.0,
        in_position_after_ms: None,
        error_deg: 0.0,
        state: AxisState::Starting,
    };
    for k in 0..4000u64 {
        if lose_drive_at == Some(k) {
            r.sim_mut().inject(Fault::node(2, FaultKind::Drop { fraction: 1.0 }));
        }
        for (at, c) in during {
            if *at == k {
                tx.push(*c).unwrap();
            }
        }
        r.run_cycle();
        let now = torque(&r);
        for i in 0..2 {
            if now[i] != 0.0 || last[i] == 0.0 {
                t.worst_step_nm = t.worst_step_nm.max((now[i] - last[i]).abs());
            }
        }
        if r.controller().mode() == Mode::Single && lose_drive_at.is_none() {
            t.worst_idle_drive_step_nm = t.worst_idle_drive_step_nm.max((now[1] - last[1]).abs());
        }
        last = now;
        let scale = r.controller().preload_scale();
        t.worst_scale_step = t.worst_scale_step.max((scale - last_scale).abs());
        last_scale = scale;
        if t.fault.is_none() {
            t.fault = r.last_fault();
        }
        if t.in_position_after_ms.is_none() && r.in_position() {
            t.in_position_after_ms = Some(k);
        }
    }
    t.error_deg = (r.output_position_rad() - target).to_degrees();
    t.state = r.axis_state();
    t
}

/// (name, policy, before, during, drive lost at, mode it ends in)
type Case<'a> = (&'a str, Policy, &'a [(Command, u64)], &'a [(u64, Command)], Option<u64>, Mode);

#[test]
fn a_move_during_any_ramp_lands_without_a_fault_and_the_preload_never_steps() {
    use Command::SetMode;
    let cfg = policy_config(Policy::StopAll);
    let ramp_cycles = cfg.supervision.preload_ramp_ns / cfg.daemon.period_ns;
    let ramp_step = 1.0 / ramp_cycles as f64;
    let allowed = cfg.axis.drives[0].torque_limit_nm * ramp_step + 0.25 * 20.0 / 1000.0 + 1e-9;
    let backlash_deg = 1.0;
    let stop = Policy::StopAll;
    // (name, policy, before, during, drive lost at, mode it ends in)
    let cases: [Case<'_>; 8] = [
        ("a plain move (no ramp)", stop, &[], &[], None, Mode::PreloadBias),
        // The reported bug: a following-error fault 118 ms into the move.
        (
            "preload, preload_bias, move",
            stop,
            &[(SetMode(Mode::Preload), 1), (SetMode(Mode::PreloadBias), 1)],
            &[],
            None,
            Mode::PreloadBias,
        ),
        ("single (preload ramps out), move", stop, &[(SetMode(Mode::Single), 1)], &[], None, Mode::Single),
        (
            "single, preload_bias (ramps in from zero), move",
            stop,
            &[(SetMode(Mode::Single), 400), (SetMode(Mode::PreloadBias), 1)],
            &[],
            None,
            Mode::PreloadBias,
        ),
        ("move, single during it", stop, &[], &[(40, SetMode(Mode::Single))], None, Mode::Single),
        ("move, preload during it", stop, &[], &[(40, SetMode(Mode::Preload))], None, Mode::Preload),
        ("move, a drive lost during it (degrade)", Policy::Degrade, &[], &[], Some(40), Mode::Single),
        ("a drive lost (degrade ramp), move", Policy::Degrade, &[], &[], Some(0), Mode::Single),
    ];
    for (name, policy, before, during, lost, mode) in cases {
        let t = move_around_a_ramp(policy, before, during, lost);
        eprintln!(
            "{name:48} in position after {:?} ms, error {:+.4} deg, worst torque step {:.3} N m, preload scale step {:.4}, idle drive step {:.4} N m",
            t.in_position_after_ms, t.error_deg, t.worst_step_nm, t.worst_scale_step, t.worst_idle_drive_step_nm
        );
        match lost {
            None => assert_eq!(t.fault, None, "{name}"),
            Some(_) => assert_eq!(t.fault.map(|f| f.1), Some(FaultCode::TpdoTimeout), "{name}: only the lost drive"),
        }
        assert!(t.state.accepts_moves(), "{name}: ended {:?}", t.state);
        assert!(
            t.worst_scale_step <= ramp_step + 1e-12,
            "{name}: the preload stepped by {} of eps",
            t.worst_scale_step
        );
        assert!(
            t.worst_idle_drive_step_nm <= allowed,
            "{name}: the idle drive stepped {} N m",
            t.worst_idle_drive_step_nm
        );
        if mode == Mode::PreloadBias {
            assert!(t.in_position_after_ms.is_some_and(|ms| ms < 2000), "{name}: not in position in 2 s");
        } else {
            // Without the bias the output rests within the backlash of the target (paper Fig. 3/4).
            assert!(t.error_deg.abs() < backlash_deg, "{name}: error {} deg", t.error_deg);
        }
    }
}

#[test]
fn a_disable_in_motion_brakes_and_ramps_out_without_a_fault() {
    let t = move_around_a_ramp(Policy::StopAll, &[], &[(40, Command::Disable)], None);
    eprintln!("disable 40 ms into a move: ended {:?}, {:+.3} deg from the move's target", t.state, t.error_deg);
    // Before the fix the slew limit stayed on while the profile braked: the output swung back
    // 5 deg past the stop point and the following error stopped all, torque cut at once.
    assert_eq!(t.fault, None);
    assert_eq!(t.state, AxisState::Disabled);
    assert!(t.worst_scale_step <= 0.005 + 1e-12);
}

/// Every shutdown after the first (tandemd's error paths can reach `shutdown` again, and a
/// cut-short one is retried) only disables: no RPDO of it asks a drive for anything but
/// Disable voltage with zero torque, whatever state the first one left the axis in.
#[test]
fn a_second_shutdown_sends_nothing_but_disable_voltage() {
    use tandem_daemon::telemetry::{Direction, Record};
    use tandem_drivers::cia402::{Controlword, DriveRpdo};
    for faulted_first in [false, true] {
        let cfg = config_with_mode(Mode::PreloadBias);
        let (sink, mut records) = recording::memory_sink(1 << 16);
        let mut r = embedded::runner(&cfg, StepClock::new(), Some(3)).unwrap().with_recorder(sink);
        r.bring_up().unwrap();
        assert!(r.set_target(5f64.to_radians()));
        run(&mut r, 300);
        if faulted_first {
            r.sim_mut().inject(Fault::node(1, FaultKind::Emcy { code: 0x2310 }));
            run(&mut r, 20);
        }
        r.stop_and_disable();
        r.shutdown();
        let first = r.axis_state();
        while records.pop().is_ok() {}
        r.shutdown();
        let mut rpdos = 0;
        while let Ok(rec) = records.pop() {
            if let Record::Frame(f) = rec
                && f.direction == Direction::Tx
                && (0x201..=0x202).contains(&f.frame.id)
            {
                let p = DriveRpdo::decode(f.frame.payload()).unwrap();
                assert_eq!(
                    (p.controlword, p.target_torque.0),
                    (Controlword::DISABLE_VOLTAGE.0, 0),
                    "after a first shutdown that left the axis {first:?}"
                );
                rpdos += 1;
            }
        }
        assert!(rpdos >= 2, "{rpdos} RPDOs");
        for i in 0..2 {
            assert_eq!(r.sim().emulator().applied_torque_nm(i), 0.0);
        }
        eprintln!("second shutdown after {first:?}: {rpdos} RPDOs, all Disable voltage at 0 torque");
    }
}

/// Whenever a fault comes, every RPDO after it is Disable voltage with exactly zero torque: in
/// particular just after the enable ramp, while the offset the slew limit left behind is still
/// fading (`Transitions::limit` added that offset to every controlword, Disable voltage
/// included; seen in a loaded vcan run as 53 RPDOs after an overspeed fault that were not).
#[test]
fn every_rpdo_after_a_fault_has_zero_torque_even_while_the_release_offset_fades() {
    use tandem_daemon::telemetry::{Direction, EventKind, Record};
    use tandem_drivers::cia402::{Controlword, DriveRpdo};
    let cfg = config_with_mode(Mode::PreloadBias);
    let mut worst = 0i16;
    for k in [0u64, 1, 2, 3, 5, 8, 12, 20, 40, 80] {
        let (sink, mut records) = recording::memory_sink(1 << 16);
        let mut r = embedded::runner(&cfg, StepClock::new(), Some(7)).unwrap().with_recorder(sink);
        r.bring_up().unwrap();
        assert!(r.set_target(12f64.to_radians()));
        run(&mut r, k);
        r.sim_mut().inject(Fault::node(1, FaultKind::Emcy { code: 0x2310 }));
        run(&mut r, 30);
        let mut after_fault = false;
        let mut rpdos = 0;
        while let Ok(rec) = records.pop() {
            match rec {
                Record::Event(e) if matches!(e.kind, EventKind::Fault { .. }) => after_fault = true,
                Record::Frame(f)
                    if after_fault && f.direction == Direction::Tx && (0x201..=0x202).contains(&f.frame.id) =>
                {
                    let p = DriveRpdo::decode(f.frame.payload()).unwrap();
                    worst = worst.max(p.target_torque.0.abs());
                    assert_eq!(
                        (p.controlword, p.target_torque.0),
                        (Controlword::DISABLE_VOLTAGE.0, 0),
                        "fault {k} cycles after enabling: an RPDO after it"
                    );
                    rpdos += 1;
                }
                _ => {}
            }
        }
        assert!(after_fault && rpdos >= 40, "fault {k} cycles after enabling: {rpdos} RPDOs after it");
    }
    assert_eq!(worst, 0);
}
