//! A robot's recording (issue 15, item 5): config/sim-robot.toml's four joints on two emulated
//! buses, stepped, recorded into one MCAP file by one recorder (`recording::start_robot`): a
//! sink per bus for its frames (`BusGroup::with_bus_recorder`) and per axis for its runner's
//! records. A coordinated move of all four joints, then the gripper's drive stops answering
//! and the default robot policy stops all four. The file has the documented topics, reads per
//! axis and per bus, verifies bit for bit, fails verify where one frame was tampered with
//! (naming the bus and the cycle), exports candump naming each bus, and PyPI's `mcap` reader
//! counts the same messages per topic.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use tandem_daemon::config::{BusKind, RobotConfig, RobotPolicy};
use tandem_daemon::cycle::clock::StepClock;
use tandem_daemon::cycle::group::{BusGroup, RobotStops};
use tandem_daemon::embedded::{self, EmbeddedSim};
use tandem_daemon::recording::{self, AxisLayout, BusLayout, RecorderConfig, Recording, RobotLayout};
use tandem_daemon::replay::{self, Exactness};
use tandem_daemon::telemetry::{AxisState, Command, FaultCode, StatusSnapshot};
use tandem_drivers::{MemBus, MemEndpoint};
use tandem_sim::faults::{Fault, FaultKind};

type Group = BusGroup<MemEndpoint, StepClock, EmbeddedSim>;

struct Bus {
    g: Group,
    axes: Vec<usize>,
    status: Vec<triple_buffer::Output<StatusSnapshot>>,
    /// Each axis's command ring, as the API feeds it in tandemd.
    commands: Vec<rtrb::Producer<Command>>,
}

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap().to_path_buf()
}

fn temp(name: &str) -> PathBuf {
    std::env::temp_dir().join(format!("tandem-robot-recording-{}-{name}", std::process::id()))
}

fn sim_robot() -> RobotConfig {
    RobotConfig::from_path(&root().join("config/sim-robot.toml")).unwrap_or_else(|e| panic!("{e}"))
}

fn layout(robot: &RobotConfig) -> RobotLayout {
    RobotLayout {
        buses: robot
            .buses
            .iter()
            .map(|b| BusLayout {
                name: b.name.clone(),
                interface: match &b.kind {
                    BusKind::SocketCan { interface, .. } => Some(interface.clone()),
                    BusKind::Embedded { .. } => None,
                },
            })
            .collect(),
        axes: robot
            .axes
            .iter()
            .map(|a| AxisLayout { name: a.name.clone(), bus: a.bus, config_toml: a.config.text.clone() })
            .collect(),
    }
}

/// The stepped session, recorded to `path`.
fn session(path: &Path) -> RobotConfig {
    let robot = sim_robot();
    assert_eq!(robot.robot, RobotPolicy::StopAll);
    let meta = [
        ("robot_toml", robot.text.as_str()),
        ("config_source", robot.source.as_str()),
        ("version", "test"),
        ("clock", "stepped"),
        ("robot_on_fault", "stop_all"),
    ];
    let (sinks, recorder) = recording::start_robot(RecorderConfig::new(path), &meta, &layout(&robot)).unwrap();
    let mut bus_sinks: Vec<Option<_>> = sinks.buses.into_iter().map(Some).collect();
    let mut axis_sinks: Vec<Option<_>> = sinks.axes.into_iter().map(Some).collect();
    let stops = RobotStops::new();
    let master = tandem_drivers::units::NodeId::new(robot.daemon().node_id).unwrap();
    let mut buses = Vec::new();
    for (b, slot) in bus_sinks.iter_mut().enumerate() {
        let axes: Vec<usize> = robot.axes_on(b).collect();
        let mem = MemBus::new();
        let mut sink = slot.take().unwrap();
        // Stepped: no deadline to keep, and a lost record would make the run irreproducible.
        sink.set_lossless(true);
        let mut g = BusGroup::new(mem.endpoint(), StepClock::new(), axes.len(), master, robot.daemon().heartbeat_ms)
            .with_bus_recorder(sink)
            .with_robot(robot.robot, stops.clone());
        let mut status = Vec::new();
        let mut commands = Vec::new();
        for &i in &axes {
            let (tx, rx) = rtrb::RingBuffer::<Command>::new(16);
            commands.push(tx);
            let cfg = &robot.axes[i].config;
            let (input, output) = triple_buffer::triple_buffer(&StatusSnapshot::default());
            status.push(output);
            let mut sink = axis_sinks[i].take().unwrap();
            sink.set_lossless(true);
            g.add_axis(&cfg.axis_nodes(), |port, clock| {
                Ok(embedded::group_runner(cfg, port, clock, &mem)?
                    .with_status(input)
                    .with_commands(rx)
                    .with_recorder(sink))
            })
            .unwrap();
        }
        if let Err((i, e)) = g.bring_up() {
            panic!("bus {b}: bring-up of its axis {i}: {e}");
        }
        buses.push(Bus { g, axes, status, commands });
    }
    let latest = buses.iter().map(|b| b.g.now_ns()).max().unwrap();
    for b in &mut buses {
        while b.g.now_ns() < latest {
            b.g.run_cycle();
        }
    }
    let cycle = |buses: &mut [Bus], n: u32| {
        for _ in 0..n {
            for b in buses.iter_mut() {
                b.g.run_cycle();
            }
        }
    };

    // A coordinated move of the four, planned as the API plans it.
    let targets: BTreeMap<String, f64> =
        [("shoulder", 30.0), ("elbow", -20.0), ("wrist", 45.0), ("gripper", 10.0)].map(|(n, d)| (n.into(), d)).into();
    let snapshots: Vec<(usize, StatusSnapshot)> = buses
        .iter_mut()
        .flat_map(|b| b.axes.clone().into_iter().zip(b.status.iter_mut().map(|s| *s.read()).collect::<Vec<_>>()))
        .collect();
    let (reply, shares) = tandem_tests::plan_together(&robot, &snapshots, &targets);
    for (axis, command) in shares {
        let b = robot.axes[axis].bus;
        let j = buses[b].axes.iter().position(|&a| a == axis).unwrap();
        buses[b].commands[j].push(command).unwrap();
    }
    let cycles = ((reply.duration_s + 1.0) * 1e9 / robot.daemon().period_ns as f64) as u32;
    cycle(&mut buses, cycles);
    for b in &buses {
        for (j, &a) in b.axes.iter().enumerate() {
            let r = &b.g.axes()[j];
            assert!(r.controller().profile().done(), "{}: its profile is not done", robot.axes[a].name);
            assert_eq!(r.axis_state(), AxisState::Enabled, "{}", robot.axes[a].name);
        }
    }

    // The gripper's drive stops answering: its tpdo_timeout stops all four (stop_all).
    let gripper = robot.axis_index("gripper").unwrap();
    let gb = robot.axes[gripper].bus;
    let gj = buses[gb].axes.iter().position(|&a| a == gripper).unwrap();
    let node = robot.axes[gripper].config.axis.drives[0].node_id;
    buses[gb].g.axis_mut(gj).sim_mut().inject(Fault::node(node, FaultKind::Drop { fraction: 1.0 }));
    cycle(&mut buses, 200);
    for b in &buses {
        for r in b.g.axes() {
            assert_eq!(r.axis_state(), AxisState::Faulted);
        }
    }
    assert_eq!(buses[gb].g.axes()[gj].last_fault(), Some((node, FaultCode::TpdoTimeout)));
    for b in &mut buses {
        b.g.shutdown();
    }
    drop(buses);
    let stats = recorder.finish().unwrap();
    assert_eq!(stats.dropped, 0);
    assert!(stats.frames > 10_000 && stats.cycles > 4 * 1000, "{stats:?}");
    robot
}

fn topics(robot: &RobotConfig) -> Vec<String> {
    let mut t: Vec<String> = robot.buses.iter().map(|b| format!("/{}/can/frames", b.name)).collect();
    for a in &robot.axes {
        for s in ["/control/cycle", "/events", "/commands", "/can/send_errors"] {
            t.push(format!("/{}{s}", a.name));
        }
    }
    t.push("/events".into());
    t.push("/api/requests".into());
    t
}

/// What tests/py/mcap_counts.py (PyPI's `mcap`, pinned as tests/tests/other_reader.rs pins
/// it, in the same virtualenv) found in `path`.
fn python_counts(path: &Path) -> serde_json::Value {
    let venv = Path::new(env!("CARGO_TARGET_TMPDIR")).join("pyvenv-mcap");
    let python = tandem_tests::python_venv(&venv, &["mcap==1.6.0", "zstandard==0.26.0"]);
    let out =
        tandem_tests::run_ok(std::process::Command::new(python).arg(root().join("tests/py/mcap_counts.py")).arg(path));
    serde_json::from_str(out.lines().next().unwrap()).unwrap()
}

fn count(rec: &Recording, topic: &str) -> usize {
    rec.messages.iter().filter(|m| m.topic == topic).count()
}

/// Rewrites the recording at `path` into `out` with `change` applied to its messages.
fn tamper(path: &Path, out: &Path, change: impl FnOnce(&mut Recording)) -> Recording {
    let mut rec = recording::read(path).unwrap();
    change(&mut rec);
    // `rewrite` writes the robot file's own channels again (from its metadata).
    recording::rewrite(&rec, &RecorderConfig::new(out)).unwrap();
    let back = recording::read(out).unwrap();
    // `recovered = true` in its trailer: a finished file all the same for verify.
    back
}

#[test]
fn a_robot_session_records_to_one_file_that_summarises_verifies_and_exports_per_bus_and_axis() {
    let path = temp("session.mcap");
    let robot = session(&path);
    let rec = recording::read(&path).unwrap();

    // Topics: one frame channel per bus, four per axis, the recorder's events and the API log.
    let want = topics(&robot);
    let have: Vec<String> = rec.channels.iter().cloned().collect();
    let mut sorted = want.clone();
    sorted.sort();
    assert_eq!(have, sorted);
    assert_eq!(rec.metadata["layout"], "robot");
    assert_eq!(rec.metadata["axes"], "shoulder,elbow,wrist,gripper");
    assert_eq!(rec.metadata["buses"], "sim0,sim1");
    assert_eq!(rec.metadata["robot_toml"], robot.text);
    for a in &robot.axes {
        assert_eq!(rec.metadata[&format!("axis.{}.bus", a.name)], robot.buses[a.bus].name);
        assert_eq!(rec.metadata[&format!("axis.{}.config_toml", a.name)], a.config.text);
        assert!(count(&rec, &format!("/{}/control/cycle", a.name)) > 1000, "{}", a.name);
    }
    assert!(!rec.metadata.contains_key("config_toml"), "a robot file has each axis's config, not one");
    // Each axis's devices are named with it.
    for a in &robot.axes {
        let n = rec.identities().iter().filter(|d| d.axis.as_deref() == Some(a.name.as_str())).count();
        assert_eq!(n, a.config.axis.drives.len() + 1, "{}: devices", a.name);
    }

    // Per axis and per bus.
    let file = replay::robot_file(&rec).unwrap().unwrap();
    assert_eq!(file.on_fault, "stop_all");
    assert_eq!(file.buses.iter().map(|b| b.iface()).collect::<Vec<_>>(), ["sim0", "sim1"]);
    let mut bus_frames = 0;
    for (b, bus) in file.buses.iter().enumerate() {
        let s = replay::summarize(&file.bus_part(&rec, b), None, &mut |_, _| {});
        let n = count(&rec, &format!("/{}/can/frames", bus.name)) as u64;
        assert_eq!(s.frames_tx + s.frames_rx, n, "bus {}", bus.name);
        assert!(s.bus_load_worst > 0.3 && s.bus_load_worst < 0.89, "bus {}: {:.3}", bus.name, s.bus_load_worst);
        bus_frames += n;
    }
    assert_eq!(bus_frames, rec.stats["frames"].parse::<u64>().unwrap());
    for (a, axis) in file.axes.iter().enumerate() {
        let part = file.axis_part(&rec, a);
        let s = replay::summarize(&part, None, &mut |_, _| {});
        assert_eq!(s.cycles as usize, count(&rec, &format!("/{}/control/cycle", axis.name)), "{}", axis.name);
        assert_eq!(s.devices.len(), robot.axes[a].config.axis.drives.len() + 1, "{}", axis.name);
        assert!(s.frames_rx > 0 && s.frames_tx > 0, "{}: its devices' frames", axis.name);
        let target = [("shoulder", 30.0), ("elbow", -20.0), ("wrist", 45.0), ("gripper", 10.0)]
            .into_iter()
            .find(|(n, _)| *n == axis.name)
            .map(|(_, d)| d)
            .unwrap();
        let mv = s.moves.iter().find(|m| (m.target_rad.to_degrees() - target).abs() < 1e-9);
        let mv = mv.unwrap_or_else(|| panic!("{}: no move to {target} deg among {:?}", axis.name, s.moves));
        assert!(mv.profile_s.is_some(), "{}: the coordinated move's profile ended", axis.name);
        assert_eq!(s.events_by_kind.get("fault"), Some(&1), "{}: {:?}", axis.name, s.events_by_kind);
        let fault = part.events.iter().find(|e| e["kind"] == "fault").unwrap();
        let want = if axis.name == "gripper" { "tpdo_timeout" } else { "robot_stop" };
        assert_eq!(fault["code"], want, "{}: {fault}", axis.name);
    }

    // Verify: every stream byte for byte.
    let report = replay::verify_robot(&rec, &mut |_, _| {}).unwrap();
    println!("{report}");
    assert!(report.passed(), "{report}");
    assert_eq!(report.exactness, Exactness::Bytes);
    let compared = rec.messages.iter().filter(|m| m.topic != "/api/requests" && m.topic != "/events").count();
    assert_eq!((report.matched, report.recorded, report.replayed), (compared, compared, compared));

    // One RPDO of sim1 changed in the middle of the run: verify names the bus and the cycle.
    let wrist = robot.axis_index("wrist").unwrap();
    let cycles: Vec<serde_json::Value> = rec
        .messages
        .iter()
        .filter(|m| m.topic == "/wrist/control/cycle")
        .map(|m| serde_json::from_slice(&m.data).unwrap())
        .collect();
    let k = &cycles[cycles.len() / 2];
    let (cycle_no, t) = (k["cycle"].as_u64().unwrap(), k["t_ns"].as_u64().unwrap());
    let drive = robot.axes[wrist].config.axis.drives[0].node_id;
    let rpdo = 0x200 + u32::from(drive);
    let bad = temp("tampered.mcap");
    let tampered = tamper(&path, &bad, |rec| {
        let m = rec
            .messages
            .iter_mut()
            .filter(|m| m.topic == "/sim1/can/frames")
            .find(|m| {
                let v: serde_json::Value = serde_json::from_slice(&m.data).unwrap();
                v["t_ns"] == t && v["direction"] == "tx" && v["id"] == rpdo
            })
            .expect("the wrist's RPDO of that cycle");
        let mut v: serde_json::Value = serde_json::from_slice(&m.data).unwrap();
        let data = v["data"].as_str().unwrap().to_owned();
        let flipped = if data.ends_with('0') {
            format!("{}1", &data[..data.len() - 1])
        } else {
            format!("{}0", &data[..data.len() - 1])
        };
        v["data"] = flipped.into();
        m.data = serde_json::to_vec(&v).unwrap();
    });
    let report = replay::verify_robot(&tampered, &mut |_, _| {}).unwrap();
    println!("{report}");
    let d = report.divergence.as_ref().expect("the tampered frame diverges");
    assert_eq!(d.topic, "/sim1/can/frames");
    assert_eq!(d.cycle, Some(cycle_no));
    assert_eq!(d.field, "data");
    assert!(report.to_string().contains(&format!("cycle {cycle_no}")), "{report}");
    assert!(report.notes.iter().any(|n| n.contains(&format!("node {drive}, of axis wrist"))), "{report}");

    // A cycle record of the elbow changed: its own stream names it.
    let bad2 = temp("tampered-cycle.mcap");
    let tampered = tamper(&path, &bad2, |rec| {
        let m = rec.messages.iter_mut().filter(|m| m.topic == "/elbow/control/cycle").nth(700).unwrap();
        let mut v: serde_json::Value = serde_json::from_slice(&m.data).unwrap();
        v["missed_frames"] = 7.into();
        m.data = serde_json::to_vec(&v).unwrap();
    });
    let report = replay::verify_robot(&tampered, &mut |_, _| {}).unwrap();
    let d = report.divergence.as_ref().expect("the tampered cycle diverges");
    assert_eq!((d.topic.as_str(), d.field.as_str()), ("/elbow/control/cycle", "missed_frames"), "{report}");

    // candump: every frame once, each line naming its bus.
    let mut out = Vec::new();
    let n = replay::export_robot_candump(&rec, &file, &mut out).unwrap();
    let text = String::from_utf8(out).unwrap();
    assert_eq!(n, bus_frames);
    for bus in &file.buses {
        let lines = text.lines().filter(|l| l.split(' ').nth(1) == Some(bus.name.as_str())).count();
        assert_eq!(lines, count(&rec, &format!("/{}/can/frames", bus.name)), "{}", bus.name);
    }
    assert_eq!(text.lines().count() as u64, n);

    // Another reader agrees: PyPI's `mcap` reads the file (every chunk's CRC, the end magic,
    // the summary's indexes) and counts the same messages per topic.
    let counts = python_counts(&path);
    assert!(counts.get("error").is_none(), "{counts}");
    for key in ["stream_per_topic", "per_topic", "statistics_per_topic"] {
        for t in &want {
            let theirs = counts[key].get(t).and_then(serde_json::Value::as_u64).unwrap_or(0);
            assert_eq!(theirs as usize, count(&rec, t), "{key} {t}");
        }
    }
    assert_eq!(counts["statistics_messages"].as_u64().unwrap() as usize, rec.messages.len());

    for p in [&path, &bad, &bad2] {
        let _ = std::fs::remove_file(p);
    }
}
