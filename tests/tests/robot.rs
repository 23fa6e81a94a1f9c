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

// ---- config/sim-robot.toml: four joints on two buses ----

use std::collections::BTreeMap;
use tandem_daemon::config::RobotConfig;
use tandem_daemon::telemetry::StatusSnapshot;

/// One bus of the robot: its group, and each axis's snapshots (as the API reads them).
struct Bus {
    g: Group,
    axes: Vec<usize>,
    status: Vec<triple_buffer::Output<StatusSnapshot>>,
}

fn sim_robot(policy: Option<RobotPolicy>) -> (RobotConfig, Vec<Bus>) {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/sim-robot.toml");
    let robot = match RobotConfig::from_path(&path) {
        Ok(r) => r,
        Err(e) => panic!("{e}"),
    };
    let stops = RobotStops::new();
    let master = tandem_drivers::units::NodeId::new(robot.daemon().node_id).unwrap_or_else(|_| panic!("node id"));
    let mut buses = Vec::new();
    for b in 0..robot.buses.len() {
        let axes: Vec<usize> = robot.axes_on(b).collect();
        let bus = MemBus::new();
        let mut g = BusGroup::new(bus.endpoint(), StepClock::new(), axes.len(), master, robot.daemon().heartbeat_ms)
            .with_robot(policy.unwrap_or(robot.robot), stops.clone());
        let mut status = Vec::new();
        for &i in &axes {
            let cfg = &robot.axes[i].config;
            let (input, output) = triple_buffer::triple_buffer(&StatusSnapshot::default());
            status.push(output);
            let added = g.add_axis(&cfg.axis_nodes(), |port, clock| {
                Ok(embedded::group_runner(cfg, port, clock, &bus)?.with_status(input))
            });
            if let Err(e) = added {
                panic!("axis {}: {e}", robot.axes[i].name);
            }
        }
        if let Err((i, e)) = g.bring_up() {
            panic!("bus {b}: bring-up of its axis {i}: {e}");
        }
        buses.push(Bus { g, axes, status });
    }
    // Both buses' clocks on one instant (each grid is k periods from 0): the one behind catches up.
    let latest = buses.iter().map(|b| b.g.now_ns()).max().unwrap_or(0);
    for b in &mut buses {
        while b.g.now_ns() < latest {
            b.g.run_cycle();
        }
    }
    (robot, buses)
}

fn robot_cycle(buses: &mut [Bus]) {
    for b in buses {
        b.g.run_cycle();
    }
}

#[test]
fn a_coordinated_move_of_the_four_joints_of_sim_robot_arrives_within_one_period() {
    let (robot, mut buses) = sim_robot(None);
    let period_ns = robot.daemon().period_ns;
    for (targets, label) in [
        (vec![("shoulder", 30.0), ("elbow", -20.0), ("wrist", 45.0), ("gripper", 10.0)], "first"),
        (vec![("shoulder", 80.0), ("elbow", 5.0), ("wrist", -30.0), ("gripper", 2.0)], "second"),
    ] {
        let targets: BTreeMap<String, f64> = targets.into_iter().map(|(n, p)| (n.to_owned(), p)).collect();
        // Planned as the API plans it, from every axis's published snapshot.
        let snapshots: Vec<(usize, StatusSnapshot)> = buses
            .iter_mut()
            .flat_map(|b| b.axes.clone().into_iter().zip(b.status.iter_mut().map(|s| *s.read()).collect::<Vec<_>>()))
            .collect();
        let (reply, shares) = tandem_tests::plan_together(&robot, &snapshots, &targets);
        for (axis, command) in shares {
            let b = robot.axes[axis].bus;
            let j = buses[b].axes.iter().position(|&a| a == axis).unwrap_or(usize::MAX);
            buses[b].g.axis_mut(j).command(command);
        }
        // Each axis's arrival: the first deadline its profile is done at, after the start.
        let mut arrived: BTreeMap<String, u64> = BTreeMap::new();
        let mut started: BTreeMap<String, u64> = BTreeMap::new();
        let cycles = ((reply.duration_s + 1.0) * 1e9 / period_ns as f64) as u64;
        for _ in 0..cycles {
            robot_cycle(&mut buses);
            for b in &buses {
                for (j, &axis) in b.axes.iter().enumerate() {
                    let r = &b.g.axes()[j];
                    let name = &robot.axes[axis].name;
                    let t = b.g.now_ns();
                    if !r.controller().profile().done() {
                        started.entry(name.clone()).or_insert(t);
                    } else if started.contains_key(name) {
                        arrived.entry(name.clone()).or_insert(t);
                    }
                }
            }
        }
        assert_eq!(arrived.len(), 4, "{label}: arrived {arrived:?}, started {started:?}");
        let first_start = started.values().min().copied().unwrap_or(0);
        let last_start = started.values().max().copied().unwrap_or(0);
        assert_eq!(first_start, last_start, "{label}: every axis starts at the same deadline: {started:?}");
        assert!(first_start >= reply.start_ns, "{label}");
        let first = arrived.values().min().copied().unwrap_or(0);
        let last = arrived.values().max().copied().unwrap_or(0);
        println!(
            "{label} coordinated move: {:.3} s planned; arrivals (ms after start) {:?}; spread {} us (period {} us)",
            reply.duration_s,
            arrived.iter().map(|(n, t)| (n.as_str(), (t - first_start) as f64 * 1e-6)).collect::<Vec<_>>(),
            (last - first) / 1000,
            period_ns / 1000
        );
        assert!(last - first <= period_ns, "{label}: arrivals spread {} ns > one period: {arrived:?}", last - first);
        for b in &buses {
            for (j, &axis) in b.axes.iter().enumerate() {
                assert_eq!(b.g.axes()[j].axis_state(), AxisState::Enabled, "{}", robot.axes[axis].name);
            }
        }
        // Let them settle before the next.
        for _ in 0..500 {
            robot_cycle(&mut buses);
        }
    }
}

/// Drop every TPDO of the gripper's drive (a single-drive joint on the second bus): a
/// tpdo_timeout stops it by its own policy.
fn fault_the_gripper(policy: RobotPolicy) -> (RobotConfig, Vec<Bus>) {
    let (robot, mut buses) = sim_robot(Some(policy));
    let Some(gripper) = robot.axis_index("gripper") else { panic!("no gripper") };
    let b = robot.axes[gripper].bus;
    let j = buses[b].axes.iter().position(|&a| a == gripper).unwrap_or(usize::MAX);
    let node = robot.axes[gripper].config.axis.drives[0].node_id;
    buses[b].g.axis_mut(j).sim_mut().inject(Fault::node(node, FaultKind::Drop { fraction: 1.0 }));
    for _ in 0..200 {
        robot_cycle(&mut buses);
    }
    assert_eq!(buses[b].g.axes()[j].axis_state(), AxisState::Faulted);
    assert_eq!(buses[b].g.axes()[j].last_fault(), Some((node, FaultCode::TpdoTimeout)));
    (robot, buses)
}

#[test]
fn a_fault_on_one_joint_of_sim_robot_stops_all_four_under_the_default_policy() {
    let (robot, mut buses) = fault_the_gripper(robot_default_policy());
    for b in &buses {
        for (j, &axis) in b.axes.iter().enumerate() {
            let r = &b.g.axes()[j];
            assert_eq!(r.axis_state(), AxisState::Faulted, "{}", robot.axes[axis].name);
            if robot.axes[axis].name != "gripper" {
                assert_eq!(r.last_fault(), Some((0, FaultCode::RobotStop)), "{}", robot.axes[axis].name);
            }
        }
    }
    for b in &mut buses {
        b.g.shutdown();
    }
}

#[test]
fn a_fault_on_one_joint_of_sim_robot_stops_only_it_under_own_axis() {
    let (robot, mut buses) = fault_the_gripper(RobotPolicy::OwnAxis);
    for b in &buses {
        for (j, &axis) in b.axes.iter().enumerate() {
            let name = &robot.axes[axis].name;
            let want = if name == "gripper" { AxisState::Faulted } else { AxisState::Enabled };
            assert_eq!(b.g.axes()[j].axis_state(), want, "{name}");
        }
    }
    for b in &mut buses {
        b.g.stop_and_disable();
        b.g.shutdown();
    }
}

/// config/sim-robot.toml's own `[robot] on_fault` is the default one.
fn robot_default_policy() -> RobotPolicy {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/sim-robot.toml");
    let robot = RobotConfig::from_path(&path).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(robot.robot, RobotPolicy::default(), "sim-robot.toml runs the default robot policy");
    robot.robot
}
