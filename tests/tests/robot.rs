//! Several axes on one bus in one control thread (`cycle::group`), on the embedded emulator in
//! stepped time: one SYNC per period for all of them, every frame to its own axis, bring-up and
//! shutdown together, and the robot's fault policy.

use tandem_daemon::config::Config;
use tandem_daemon::cycle::clock::StepClock;
use tandem_daemon::cycle::group::{BusGroup, RobotPolicy, RobotStops};
use tandem_daemon::embedded::{self, EmbeddedSim};
use tandem_daemon::telemetry::{AxisState, FaultCode};
use tandem_drivers::{MemBus, MemEndpoint};
use tandem_sim::faults::{Fault, FaultKind};

type Group = BusGroup<MemEndpoint, StepClock, EmbeddedSim>;

/// config/sim.toml with its drives at `d1`, `d2` and its encoder at `enc` (axis and plant).
fn axis_config(name: &str, d1: u8, d2: u8, enc: u8) -> Config {
    let text = tandem_daemon::config::EMBEDDED_SIM_TOML
        .replace("name = \"joint1\"", &format!("name = \"{name}\""))
        .replace("node_id = 1\n", &format!("node_id = {d1}\n"))
        .replace("node_id = 2\n", &format!("node_id = {d2}\n"))
        .replace("node_id = 10\n", &format!("node_id = {enc}\n"));
    match Config::from_toml("config/sim.toml", &text) {
        Ok(c) => c,
        Err(e) => panic!("{e}"),
    }
}

fn two_axes(policy: RobotPolicy) -> (Group, MemBus, RobotStops) {
    let a = axis_config("a", 1, 2, 10);
    let b = axis_config("b", 3, 4, 11);
    let (g, bus) = match embedded::group(&[&a, &b], StepClock::new()) {
        Ok(x) => x,
        Err(e) => panic!("group: {e}"),
    };
    let stops = RobotStops::new();
    let mut g = g.with_robot(policy, stops.clone());
    if let Err((i, e)) = g.bring_up() {
        panic!("bring-up of axis {i}: {e}");
    }
    (g, bus, stops)
}

fn run(g: &mut Group, cycles: u64) {
    for _ in 0..cycles {
        g.run_cycle();
    }
}

#[test]
fn two_axes_share_one_sync_and_each_reads_only_its_own_devices() {
    let (mut g, bus, _) = two_axes(RobotPolicy::StopAll);
    for r in g.axes() {
        assert_eq!(r.axis_state(), AxisState::Enabled);
    }
    let bus = bus.with_log();
    let _ = bus.take_log();
    assert!(g.axis_mut(0).set_target(30f64.to_radians()));
    assert!(g.axis_mut(1).set_target(50f64.to_radians()));
    let cycles = 3000;
    let before: Vec<u64> = g.axes().iter().map(|r| r.cycle()).collect();
    let unexpected: Vec<u64> = g.axes().iter().map(|r| r.unexpected_frames()).collect();
    run(&mut g, cycles);
    let log = bus.take_log();
    let syncs = log.iter().filter(|f| f.standard_id() == Some(0x080)).count() as u64;
    assert_eq!(syncs, cycles, "one SYNC per period for both axes");
    for (i, r) in g.axes().iter().enumerate() {
        assert_eq!(r.cycle() - before[i], cycles, "axis {i} ran every period");
        assert_eq!(r.axis_state(), AxisState::Enabled, "axis {i}");
        assert!(r.in_position(), "axis {i} at {:.3} deg", r.output_position_rad().to_degrees());
        assert_eq!(r.unexpected_frames(), unexpected[i], "axis {i} was handed another axis's frames");
        assert_eq!(r.frame_losses(), (0, 0), "axis {i}: TPDOs missed and late");
        assert_eq!(r.rx_losses(), (0, 0), "axis {i}: frames dropped and receive errors");
    }
    let a = g.axes()[0].output_position_rad().to_degrees();
    let b = g.axes()[1].output_position_rad().to_degrees();
    assert!((a - 30.0).abs() < 0.01 && (b - 50.0).abs() < 0.01, "a {a:.4} b {b:.4}");
    g.stop_and_disable();
    g.shutdown();
    for r in g.axes() {
        assert_eq!(r.axis_state(), AxisState::Disabled);
    }
}

fn fault_axis_b(policy: RobotPolicy) -> Group {
    let (mut g, _bus, stops) = two_axes(policy);
    run(&mut g, 200);
    // Drive 3 of axis b stops answering: tpdo_timeout, and b's policy (stop_all) stops b.
    g.axis_mut(1).sim_mut().inject(Fault::node(3, FaultKind::Drop { fraction: 1.0 }));
    run(&mut g, 100);
    assert_eq!(g.axes()[1].axis_state(), AxisState::Faulted);
    assert_eq!(g.axes()[1].last_fault(), Some((3, FaultCode::TpdoTimeout)));
    let expect = if policy == RobotPolicy::StopAll { 1 } else { 0 };
    assert_eq!(stops.count(), expect);
    g
}

#[test]
fn a_fault_that_stops_one_axis_stops_every_axis_under_stop_all() {
    let mut g = fault_axis_b(RobotPolicy::StopAll);
    let a = &g.axes()[0];
    assert_eq!(a.axis_state(), AxisState::Faulted);
    assert_eq!(a.last_fault(), Some((0, FaultCode::RobotStop)));
    assert!(a.robot_stopped());
    g.shutdown();
}

#[test]
fn a_fault_stops_only_its_own_axis_under_own_axis() {
    let mut g = fault_axis_b(RobotPolicy::OwnAxis);
    assert_eq!(g.axes()[0].axis_state(), AxisState::Enabled);
    assert!(g.axis_mut(0).set_target(20f64.to_radians()));
    run(&mut g, 2000);
    assert!(g.axes()[0].in_position());
    g.stop_and_disable();
    g.shutdown();
}

#[test]
fn a_stop_from_another_bus_stops_this_one() {
    let (mut g, _bus, stops) = two_axes(RobotPolicy::StopAll);
    // Another bus thread's axis was stopped by a fault: the shared counter grew.
    let other = stops.clone();
    run(&mut g, 10);
    other_bus_stop(&other);
    run(&mut g, 1);
    for r in g.axes() {
        assert_eq!(r.axis_state(), AxisState::Faulted);
        assert_eq!(r.last_fault(), Some((0, FaultCode::RobotStop)));
    }
    g.shutdown();
}

/// What another bus's group does when one of its axes is stopped by a fault.
fn other_bus_stop(stops: &RobotStops) {
    let a = axis_config("c", 5, 6, 12);
    let (g, _bus) = match embedded::group(&[&a], StepClock::new()) {
        Ok(x) => x,
        Err(e) => panic!("{e}"),
    };
    let mut g = g.with_robot(RobotPolicy::StopAll, stops.clone());
    if let Err((_, e)) = g.bring_up() {
        panic!("{e}");
    }
    g.axis_mut(0).sim_mut().inject(Fault::node(5, FaultKind::Drop { fraction: 1.0 }));
    run(&mut g, 100);
    assert_eq!(g.axes()[0].axis_state(), AxisState::Faulted);
}
