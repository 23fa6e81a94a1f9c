//! The robot config (`config::RobotConfig`): several axes on one or more buses in one file.
//!
//! - A one-axis file is a robot of one axis whose config is the one `Config` gives.
//! - Each axis's config is the one a one-axis file with the same content gives, and its text
//!   is such a file (parsed again, it gives the same config).
//! - Every refusal is one line naming the robot file, the line of the key as written there,
//!   and the key.
//! - The bus-load budget per bus, with its numbers (issue 15's figures checked).
//! - config/sim-robot.toml: four axes on two emulated buses, each of which moves alone.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::{Path, PathBuf};

use tandem_daemon::config::{
    BUS_BUDGET, BusKind, Config, EMBEDDED_SIM_TOML, RobotConfig, RobotPolicy, bits_per_cycle, bits_per_cycle_axes,
};
use tandem_daemon::embedded::plant_for;
use tandem_daemon::telemetry::Mode;
use tandem_tests::{COUNT_RAD, run, stepped_runner, true_output_rad};

const FILE: &str = "robot.toml";

fn config_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..").join("config")
}

fn sim_robot_path() -> PathBuf {
    config_dir().join("sim-robot.toml")
}

fn sim_robot_text() -> String {
    std::fs::read_to_string(sim_robot_path()).unwrap()
}

/// 1-based line of the first `needle` in `text`.
fn line_of(text: &str, needle: &str) -> usize {
    let at = text.find(needle).unwrap_or_else(|| panic!("{needle:?} is not in the text"));
    text[..at].matches('\n').count() + 1
}

/// 1-based line of the `nth` (0-based) `needle` in `text`.
fn line_of_nth(text: &str, needle: &str, nth: usize) -> usize {
    let (at, _) = text.match_indices(needle).nth(nth).unwrap_or_else(|| panic!("no {nth}th {needle:?}"));
    text[..at].matches('\n').count() + 1
}

/// Replace the `nth` (0-based) `from` in `text` with `to`.
fn replace_nth(text: &str, from: &str, to: &str, nth: usize) -> String {
    let (at, _) = text.match_indices(from).nth(nth).unwrap_or_else(|| panic!("no {nth}th {from:?}"));
    format!("{}{to}{}", &text[..at], &text[at + from.len()..])
}

fn refusal(text: &str) -> String {
    match RobotConfig::from_toml(FILE, text) {
        Ok(_) => panic!("accepted a bad config:\n{text}"),
        Err(e) => e.to_string(),
    }
}

/// One line, `robot.toml:<line>:<col>: ...`, naming each of `keys`.
fn assert_at(msg: &str, line: usize, keys: &[&str]) {
    eprintln!("refusal: {msg}");
    assert!(!msg.contains('\n'), "not one line: {msg:?}");
    let prefix = format!("{FILE}:{line}:");
    assert!(msg.starts_with(&prefix), "expected to start with {prefix:?}: {msg:?}");
    let col = msg[prefix.len()..].split(':').next().unwrap();
    assert!(col.parse::<usize>().is_ok(), "no column: {msg:?}");
    for key in keys {
        assert!(msg.contains(key), "does not name {key:?}: {msg:?}");
    }
}

// ---- hardware robots, written out -----------------------------------------------------------

const DAEMON: &str = "[daemon]\nsocket = \"/tmp/tandem-robot-test.sock\"\nperiod_us = 1000\n";

fn socketcan_bus(name: &str) -> String {
    format!("\n[[buses]]\nname = \"{name}\"\ninterface = \"{name}\"\nbitrate = 1000000\n")
}

/// A tandem axis of config/sim.toml's shape (2 drives, an encoder) on `bus`, with node ids
/// `first`, `first + 1` (drives) and `first + 2` (encoder).
fn tandem_axis(name: &str, bus: &str, first: u8) -> String {
    format!(
        r#"
[[axes]]
name = "{name}"
bus = "{bus}"
mode = "preload_bias"
position_min_deg = -5.0
position_max_deg = 95.0
velocity_limit_deg_s = 180.0
accel_limit_deg_s2 = 1800.0

[axes.output_encoder]
node_id = {enc}
counts_per_rev = 131072

[[axes.drives]]
node_id = {first}
gear_ratio = 20.0
eps_deg = 1.0
torque_limit_nm = 10.0

[[axes.drives]]
node_id = {second}
gear_ratio = 20.0
eps_deg = -1.0
torque_limit_nm = 10.0

[axes.control]
kp_nm_per_rad = 150.0
kd_nms_per_rad = 1.5
ki_single_nm_per_rad_s = 500.0
velocity_filter_hz = 200.0
alpha_per_s = 10.0
delta_limit_deg = 1.0
delta_kp = 4.0
delta_kd_s = 0.02
"#,
        second = first + 1,
        enc = first + 2
    )
}

/// `axes` tandem axes of 2 drives, spread over `buses` SocketCAN buses in turn, at `period_us`.
fn tandem_robot(axes: usize, buses: usize, period_us: u32) -> String {
    let mut text = DAEMON.replace("period_us = 1000", &format!("period_us = {period_us}"));
    for b in 0..buses {
        text.push_str(&socketcan_bus(&format!("can{b}")));
    }
    for a in 0..axes {
        let on_bus = a / buses;
        let first = u8::try_from(1 + 3 * on_bus).unwrap();
        text.push_str(&tandem_axis(&format!("joint{a}"), &format!("can{}", a % buses), first));
    }
    text
}

// ---- the one-axis form -----------------------------------------------------------------------

/// Every config/*.toml `Config` reads today is a robot of one axis with that very config.
#[test]
fn every_one_axis_file_is_a_robot_of_that_one_axis() {
    let mut files: Vec<PathBuf> = std::fs::read_dir(config_dir())
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "toml"))
        .collect();
    files.sort();
    let mut seen = 0;
    for path in &files {
        let Ok(one) = Config::from_path(path) else { continue };
        let robot = RobotConfig::from_path(path).unwrap_or_else(|e| panic!("{e}"));
        assert!(robot.legacy, "{}", path.display());
        assert_eq!(robot.axes.len(), 1);
        assert_eq!(robot.buses.len(), 1);
        assert_eq!(robot.robot, RobotPolicy::StopAll);
        let axis = &robot.axes[0];
        assert_eq!((axis.name.as_str(), axis.bus), (one.axis.name.as_str(), 0));
        assert_eq!(format!("{:?}", axis.config), format!("{one:?}"), "{}", path.display());
        match (&one.bus, &robot.buses[0].kind) {
            (Some(b), BusKind::SocketCan { interface, bitrate }) => {
                assert_eq!((interface, *bitrate), (&b.interface, b.bitrate));
                assert_eq!(robot.buses[0].name, b.interface);
            }
            (None, BusKind::Embedded { bitrate }) => {
                assert_eq!((robot.buses[0].name.as_str(), *bitrate), ("sim", 1_000_000));
            }
            (bus, kind) => panic!("{}: bus {bus:?} became {kind:?}", path.display()),
        }
        assert_eq!(robot.daemon(), &one.daemon);
        seen += 1;
    }
    assert!(seen >= 5, "only {seen} one-axis files under config/");
    let embedded = RobotConfig::embedded().unwrap();
    assert!(embedded.legacy);
    assert_eq!(format!("{:?}", embedded.axes[0].config), format!("{:?}", Config::embedded().unwrap()));
}

#[test]
fn a_one_axis_file_refuses_the_keys_of_the_multi_axis_form_with_a_hint() {
    for (key, value) in [("bus", "\"can0\""), ("control", "{ kp_nm_per_rad = 1.0 }")] {
        let text = EMBEDDED_SIM_TOML.replacen(
            "mode = \"preload_bias\"",
            &format!("mode = \"preload_bias\"\n{key} = {value}"),
            1,
        );
        let msg = refusal(&text);
        assert_at(&msg, line_of(&text, &format!("{key} = ")), &[&format!("axis.{key}"), "[[axes]]"]);
        // Config says the same.
        assert_eq!(Config::from_toml(FILE, &text).unwrap_err().to_string(), msg);
    }
    let text = EMBEDDED_SIM_TOML.replacen("[axis]\n", "[robot]\non_fault = \"own_axis\"\n\n[axis]\n", 1);
    assert_at(&refusal(&text), line_of(&text, "[robot]"), &["robot", "[[axes]]"]);
}

/// The axis name of a one-axis file names MCAP topics and CLI arguments too: `Config` takes
/// any name, the robot the plain ones.
#[test]
fn a_one_axis_file_needs_a_plain_axis_name() {
    let text = EMBEDDED_SIM_TOML.replacen("name = \"joint1\"", "name = \"Joint 1\"", 1);
    assert!(Config::from_toml(FILE, &text).is_ok());
    assert_at(&refusal(&text), line_of(&text, "name = \"Joint 1\""), &["axis.name", "a-z, 0-9"]);
}

#[test]
fn a_file_with_both_forms_is_refused() {
    let text = format!("{EMBEDDED_SIM_TOML}{}{}", socketcan_bus("can0"), tandem_axis("arm", "can0", 1));
    assert_at(&refusal(&text), line_of(&text, "[axis]"), &["[axis]", "[[axes]]", "not both"]);
}

#[test]
fn a_one_axis_file_with_a_bus_is_held_to_the_budget() {
    // Three drives at 1 ms need 55 + 65 + 3 x 230 + 95 = 905 bits, 90.5 % of 1 Mbit/s: within
    // the bus, over the budget.
    assert_eq!(bits_per_cycle(3), 905);
    let text = std::fs::read_to_string(config_dir().join("sim-3drives.toml"))
        .unwrap()
        .replace("clock = \"simulated\"", "")
        .replacen("[plant]\n", "[bus]\ninterface = \"can0\"\nbitrate = 1000000\n\n[plant]\n", 1);
    let msg = refusal(&text);
    assert_at(&msg, line_of(&text, "bitrate = 1000000"), &["bus.bitrate", "905 bits", "90 %", "budget 89 %"]);
    let slower = text.replace("period_us = 1000", "period_us = 1100");
    assert!(RobotConfig::from_toml(FILE, &slower).is_ok(), "{:?}", RobotConfig::from_toml(FILE, &slower).err());
}

// ---- the multi-axis form -----------------------------------------------------------------------

#[test]
fn sim_robot_has_four_axes_on_two_emulated_buses() {
    let robot = RobotConfig::from_path(&sim_robot_path()).unwrap_or_else(|e| panic!("{e}"));
    assert!(!robot.legacy);
    assert_eq!(robot.robot, RobotPolicy::StopAll);
    let buses: Vec<(&str, &BusKind)> = robot.buses.iter().map(|b| (b.name.as_str(), &b.kind)).collect();
    let sim = BusKind::Embedded { bitrate: 1_000_000 };
    assert_eq!(buses, [("sim0", &sim), ("sim1", &sim)]);
    let axes: Vec<(&str, usize, Mode, usize)> =
        robot.axes.iter().map(|a| (a.name.as_str(), a.bus, a.config.axis.mode, a.config.axis.drives.len())).collect();
    assert_eq!(
        axes,
        [
            ("shoulder", 0, Mode::PreloadBias, 2),
            ("elbow", 0, Mode::Single, 1),
            ("wrist", 1, Mode::Single, 1),
            ("gripper", 1, Mode::Single, 1)
        ]
    );
    assert_eq!(robot.axis_index("wrist"), Some(2));
    assert_eq!(robot.axis_index("knee"), None);
    assert_eq!(robot.axes_on(0).collect::<Vec<_>>(), [0, 1]);
    assert_eq!(robot.axes_on(1).collect::<Vec<_>>(), [2, 3]);

    // The budget: sim0 120 + 555 + 325 bits, sim1 120 + 2 x 325, at 1.2 ms.
    let (l0, l1) = (robot.bus_load(0), robot.bus_load(1));
    assert_eq!((l0.bits_per_cycle, l1.bits_per_cycle), (1000, 770));
    assert_eq!(l0.period_ns, 1_200_000);
    assert!((l0.load - 1000.0 / 1200.0).abs() < 1e-12 && l0.load <= BUS_BUDGET, "{l0:?}");
    assert!((l1.load - 770.0 / 1200.0).abs() < 1e-12, "{l1:?}");

    for a in &robot.axes {
        let c = &a.config;
        assert_eq!(c.axis.name, a.name);
        assert_eq!(c.bus, None, "{}: on an embedded bus", a.name);
        assert_eq!(c.source, sim_robot_path().display().to_string());
        assert_eq!(&c.daemon, robot.daemon());
        // Its plant is the one the emulator is given, and matches its drives and encoder.
        assert!(c.has_plant);
        plant_for(c).unwrap_or_else(|e| panic!("{}: {e}", a.name));
        tandem_daemon::calibration::file::load_configured(c).unwrap_or_else(|e| panic!("{e}"));
    }
    // The shoulder is config/sim.toml's axis: the same config but for the period and its name.
    let sim = Config::embedded().unwrap();
    let shoulder = &robot.axes[0].config;
    assert_eq!(shoulder.axis.drives, sim.axis.drives);
    assert_eq!(shoulder.control, sim.control);
    assert_eq!(shoulder.supervision, sim.supervision);
    assert_eq!(plant_for(shoulder).unwrap().params, plant_for(&sim).unwrap().params);
}

/// Each axis's text is a one-axis file that gives the same config again (the recorder stores
/// it, replay parses it, the embedded emulator reads its `[plant]`).
#[test]
fn each_axis_text_is_a_one_axis_file_of_that_axis() {
    let mut robots = vec![RobotConfig::from_path(&sim_robot_path()).unwrap()];
    robots.push(RobotConfig::from_toml(FILE, &tandem_robot(4, 4, 1000)).unwrap());
    for robot in &robots {
        for a in &robot.axes {
            let again = Config::from_toml(&a.config.source, &a.config.text)
                .unwrap_or_else(|e| panic!("{}: {e}\n{}", a.name, a.config.text));
            assert_eq!(format!("{again:?}"), format!("{:?}", a.config), "{}", a.name);
            assert!(!a.config.text.contains("[[axes"), "{}", a.config.text);
        }
    }
    // A SocketCAN bus becomes the axis's [bus].
    let can = &robots[1].axes[3].config;
    let bus = can.bus.as_ref().unwrap();
    assert_eq!((bus.interface.as_str(), bus.bitrate), ("can3", 1_000_000));
    assert!(can.text.contains("[bus]"), "{}", can.text);
}

#[test]
fn an_axis_may_override_the_supervision_defaults() {
    let text = replace_nth(
        &sim_robot_text(),
        "[axes.control]\n",
        "[axes.supervision]\nfollowing_error_limit_deg = 8.0\npolicy = \"hold\"\n\n[axes.control]\n",
        3,
    );
    let robot = RobotConfig::from_toml(FILE, &text).unwrap_or_else(|e| panic!("{e}"));
    let s = |i: usize| &robot.axes[i].config.supervision;
    assert!((s(3).following_error_limit_rad - 8f64.to_radians()).abs() < 1e-12);
    assert_eq!(s(3).policy, tandem_daemon::telemetry::Policy::Hold);
    // The other keys are the file's, and the other axes have the file's.
    assert_eq!(s(3).device_heartbeat_timeout_ns, s(0).device_heartbeat_timeout_ns);
    assert!((s(2).following_error_limit_rad - 5f64.to_radians()).abs() < 1e-12);
    let again = Config::from_toml(FILE, &robot.axes[3].config.text).unwrap();
    assert_eq!(&again.supervision, s(3));
    // An unknown key there is refused where it is written.
    let bad = text.replacen("policy = \"hold\"", "policy = \"hold\"\nfollowing_limit = 1.0", 1);
    assert_at(&refusal(&bad), line_of(&bad, "following_limit"), &["following_limit"]);
}

/// Relative paths in an axis (calibration_file, eds) are taken from the robot file's directory,
/// as in a one-axis file; an EDS key names the robot file's line.
#[test]
fn relative_paths_are_beside_the_robot_file() {
    let dir = std::env::temp_dir().join(format!("tandem-robot-paths-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("robot.toml");
    let text = replace_nth(
        &sim_robot_text(),
        "in_position_counts = 20",
        "in_position_counts = 20\ncalibration_file = \"cal/wrist.toml\"",
        1,
    );
    let text = replace_nth(&text, "torque_limit_nm = 10.0\n", "torque_limit_nm = 10.0\neds = \"eds/drive.eds\"\n", 3);
    std::fs::write(&path, &text).unwrap();
    let robot = RobotConfig::from_path(&path).unwrap_or_else(|e| panic!("{e}"));
    let wrist = &robot.axes[2].config;
    assert_eq!(wrist.calibration_file.as_ref().unwrap().path, dir.join("cal/wrist.toml"));
    assert_eq!(robot.axes[1].config.calibration_file, None);
    let eds = wrist.axis.drives[0].eds.as_ref().unwrap();
    assert_eq!(eds.path, dir.join("eds/drive.eds"));
    let line = line_of(&text, "eds = ");
    assert_eq!(eds.key, format!("{}:{line}: axes[2].drives[0].eds", path.display()));
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn the_robot_policy_is_read() {
    let text = sim_robot_text().replace("on_fault = \"stop_all\"", "on_fault = \"own_axis\"");
    assert_eq!(RobotConfig::from_toml(FILE, &text).unwrap().robot, RobotPolicy::OwnAxis);
    let bad = sim_robot_text().replace("on_fault = \"stop_all\"", "on_fault = \"some\"");
    assert_at(&refusal(&bad), line_of(&bad, "on_fault"), &["robot.on_fault"]);
    let bad = sim_robot_text().replace("on_fault = \"stop_all\"", "on_fault = \"stop_all\"\nwho = 1");
    assert_at(&refusal(&bad), line_of(&bad, "who = 1"), &["who"]);
}

// ---- refusals, each at its line -------------------------------------------------------------------

#[test]
fn axis_names_are_unique_and_plain() {
    let text = replace_nth(&sim_robot_text(), "name = \"wrist\"", "name = \"elbow\"", 0);
    assert_at(&refusal(&text), line_of_nth(&text, "name = \"elbow\"", 1), &["axes[2].name", "\"elbow\"", "axes[1]"]);
    for bad in ["", "Wrist", "wrist 1", "wrist.1", "wrist/1"] {
        let text = sim_robot_text().replacen("name = \"wrist\"", &format!("name = \"{bad}\""), 1);
        assert_at(&refusal(&text), line_of(&text, &format!("name = \"{bad}\"")), &["axes[2].name"]);
    }
    for good in ["wrist_1", "wrist-1", "w2"] {
        let text = sim_robot_text().replacen("name = \"wrist\"", &format!("name = \"{good}\""), 1);
        assert!(RobotConfig::from_toml(FILE, &text).is_ok(), "{good}");
    }
    let text = sim_robot_text().replacen("name = \"wrist\"\n", "", 1);
    let msg = refusal(&text);
    assert!(msg.starts_with(&format!("{FILE}:")) && msg.contains("name") && !msg.contains('\n'), "{msg}");
}

#[test]
fn bus_names_are_unique_and_every_axis_names_one() {
    let text = sim_robot_text().replacen("name = \"sim1\"", "name = \"sim0\"", 1);
    assert_at(&refusal(&text), line_of_nth(&text, "name = \"sim0\"", 1), &["buses[1].name", "\"sim0\""]);
    let text = sim_robot_text().replacen("bus = \"sim1\"", "bus = \"sim2\"", 1);
    assert_at(&refusal(&text), line_of(&text, "bus = \"sim2\""), &["axes[2].bus", "\"sim2\"", "\"sim0\", \"sim1\""]);
    let text = sim_robot_text().replacen("bus = \"sim1\"\n", "", 1);
    let msg = refusal(&text);
    assert!(msg.starts_with(&format!("{FILE}:")) && msg.contains("bus") && !msg.contains('\n'), "{msg}");
    // A bus no axis is on.
    let text = sim_robot_text().replacen("[[axes]]", "[[buses]]\nname = \"spare\"\nembedded = true\n\n[[axes]]", 1);
    assert_at(&refusal(&text), line_of(&text, "name = \"spare\""), &["buses[2]", "\"spare\"", "no axis"]);
    // Neither interface nor embedded, both, an empty interface.
    let text = sim_robot_text().replacen("embedded = true ", "", 1);
    assert_at(&refusal(&text), line_of(&text, "name = \"sim0\""), &["buses[0]", "interface", "embedded = true"]);
    let text = sim_robot_text().replacen("embedded = true ", "interface = \"can0\"\nembedded = true ", 1);
    assert_at(&refusal(&text), line_of(&text, "embedded = true "), &["buses[0]", "not both"]);
    let text = tandem_robot(1, 1, 1000).replace("interface = \"can0\"", "interface = \"\"");
    assert_at(&refusal(&text), line_of(&text, "interface = \"\""), &["buses[0].interface"]);
}

#[test]
fn node_ids_are_unique_per_bus() {
    // elbow's drive takes the shoulder's drive 2's id, on the same bus.
    let text = replace_nth(&sim_robot_text(), "node_id = 3", "node_id = 2", 0);
    let line = line_of_nth(&text, "node_id = 2", 2);
    assert_at(
        &refusal(&text),
        line,
        &["axes[1].drives[0].node_id", "node id 2", "\"sim0\"", "axes[0].drives[1].node_id"],
    );
    // elbow's encoder takes the shoulder's encoder's id.
    let text = replace_nth(&sim_robot_text(), "node_id = 11", "node_id = 10", 0);
    let line = line_of_nth(&text, "node_id = 10", 2);
    assert_at(&refusal(&text), line, &["axes[1].output_encoder.node_id", "axes[0].output_encoder.node_id"]);
    // The daemon's own id, on the second bus too.
    let text = replace_nth(&sim_robot_text(), "node_id = 11", "node_id = 127", 2);
    let line = line_of_nth(&text, "node_id = 127", 1);
    assert_at(&refusal(&text), line, &["axes[3].output_encoder.node_id", "node id 127", "daemon"]);
    // Within one axis, as for a one-axis file, at the axis's key.
    let text = replace_nth(&sim_robot_text(), "node_id = 2", "node_id = 1", 0);
    let line = line_of_nth(&text, "node_id = 1\n", 1);
    assert_at(&refusal(&text), line, &["axes[0].drives.node_id", "already used"]);
    // Different buses may use the same ids: sim-robot.toml does (1, 2, 10, 11 on both).
    RobotConfig::from_path(&sim_robot_path()).unwrap();
}

#[test]
fn an_axis_on_an_embedded_bus_needs_a_plant() {
    let text = sim_robot_text();
    let start = text.match_indices("[axes.plant]").nth(2).unwrap().0;
    let end = start + text[start..].find("# ---- gripper").unwrap();
    let text = format!("{}{}", &text[..start], &text[end..]);
    assert_at(
        &refusal(&text),
        line_of(&text, "name = \"wrist\""),
        &["axes[2]", "\"wrist\"", "\"sim1\"", "[axes.plant]"],
    );
}

#[test]
fn the_simulated_clock_is_refused_with_a_can_bus() {
    let text = tandem_robot(1, 1, 1000).replace("period_us = 1000\n", "period_us = 1000\nclock = \"simulated\"\n");
    assert_at(&refusal(&text), line_of(&text, "clock = "), &["daemon.clock", "buses[0]", "\"can0\""]);
    // With every bus embedded it is what sim-robot.toml has.
    assert!(sim_robot_text().contains("clock = \"simulated\""));
}

#[test]
fn unknown_keys_are_refused_where_they_are() {
    for (after, extra, nth) in [
        ("[daemon]\n", "periodus = 1\n", 0),
        ("embedded = true ", "\nspeed = 1\n", 0),
        ("bus = \"sim0\"\n", "gearing = 1\n", 1),
        ("[axes.output_encoder]\n", "zero = 1\n", 2),
        ("[[axes.drives]]\n", "eps = 1\n", 3),
        ("[axes.control]\n", "kp = 1\n", 0),
    ] {
        let text = replace_nth(&sim_robot_text(), after, &format!("{after}{extra}"), nth);
        let key = extra.trim().split(' ').next().unwrap();
        assert_at(&refusal(&text), line_of(&text, extra.trim()), &[key]);
    }
    let text = format!("{}\n[joints]\nx = 1\n", sim_robot_text());
    assert_at(&refusal(&text), line_of(&text, "[joints]"), &["joints"]);
}

#[test]
fn an_axis_value_is_refused_at_its_line_with_the_axis_named() {
    // A range check of the one-axis reader, inside the third axis.
    let text = replace_nth(&sim_robot_text(), "gear_ratio = 20.0\neps_deg = 0.0", "gear_ratio = 0.0\neps_deg = 0.0", 1);
    assert_at(&refusal(&text), line_of(&text, "name = \"wrist\""), &["axes[2].drives.gear_ratio", "positive"]);
    // A node id out of range, at its value.
    let text = replace_nth(&sim_robot_text(), "node_id = 1\n", "node_id = 200\n", 2);
    assert_at(&refusal(&text), line_of(&text, "node_id = 200"), &["axes[2].drives.node_id", "1..=127"]);
    // A type error, at its value, with the key as the file writes it.
    let text = replace_nth(&sim_robot_text(), "kp_nm_per_rad = 100.0", "kp_nm_per_rad = \"stiff\"", 0);
    assert_at(&refusal(&text), line_of(&text, "\"stiff\""), &["axes.control.kp_nm_per_rad"]);
    // A preload mode with one drive.
    let text = replace_nth(&sim_robot_text(), "mode = \"single\"", "mode = \"preload\"", 1);
    assert_at(&refusal(&text), line_of(&text, "mode = \"preload\""), &["axes[2].mode", "2 drives"]);
    // A missing table.
    let text = replace_nth(&sim_robot_text(), "[axes.control]", "[axes.kontrol]", 1);
    let msg = refusal(&text);
    assert!(msg.starts_with(&format!("{FILE}:")) && msg.contains("kontrol") && !msg.contains('\n'), "{msg}");
}

// ---- the bus-load budget ----------------------------------------------------------------------------

#[test]
fn the_budget_is_the_bus_limit_bench_figure() {
    // docs/benchmarks.md, "The bus's limit": measured / theoretical was 91.2 % (2 drives) and
    // 89.7 % (4 drives); the budget is the lower figure rounded down.
    assert!((BUS_BUDGET - 0.89).abs() < 1e-12);
    for n in 1..=8 {
        assert_eq!(bits_per_cycle_axes(&[n]), bits_per_cycle(n));
    }
    assert_eq!(bits_per_cycle_axes(&[2, 2]), 1230);
    assert_eq!(bits_per_cycle_axes(&[2, 2, 2, 2]), 2340);
    assert_eq!(bits_per_cycle_axes(&[2, 1]), 1000);
}

/// Issue 15: "4 tandem axes of 2 drives at 1 kHz on one 1 Mbit/s bus is refused; the same on
/// two buses is accepted". The first holds. The second does not: two such axes on a bus need
/// 1230 bits, 123 % of 1 ms at 1 Mbit/s, so two buses are refused too. What fits: one axis per
/// bus at 1 kHz (four buses, 67.5 % each), or two buses at a period of 1383 us or more.
#[test]
fn four_tandem_axes_need_four_buses_at_1_khz() {
    let one_bus = tandem_robot(4, 1, 1000);
    let msg = refusal(&one_bus);
    assert_at(
        &msg,
        line_of(&one_bus, "name = \"can0\""),
        &[
            "buses[0] \"can0\"",
            "4 axes, 8 drives at 1000 us",
            "2340 bits per cycle",
            "234 %",
            "1000000 bit/s",
            "budget 89 %",
        ],
    );
    let two_buses = tandem_robot(4, 2, 1000);
    let msg = refusal(&two_buses);
    assert_at(&msg, line_of(&two_buses, "name = \"can0\""), &["2 axes, 4 drives at 1000 us", "1230 bits", "123 %"]);

    let four_buses = RobotConfig::from_toml(FILE, &tandem_robot(4, 4, 1000)).unwrap_or_else(|e| panic!("{e}"));
    for b in 0..4 {
        let load = four_buses.bus_load(b);
        assert_eq!((load.bits_per_cycle, load.period_ns, load.bitrate), (675, 1_000_000, 1_000_000));
        assert!((load.load - 0.675).abs() < 1e-12);
    }
    // Two buses: 1230 bits fit 89 % of 1383 us (88.9 %), not of 1382 us (89.002 %).
    let msg = refusal(&tandem_robot(4, 2, 1382));
    assert!(msg.contains("1230 bits") && msg.contains("89 %"), "{msg}");
    let two = RobotConfig::from_toml(FILE, &tandem_robot(4, 2, 1383)).unwrap_or_else(|e| panic!("{e}"));
    assert!(two.bus_load(0).load < BUS_BUDGET && two.bus_load(0).load > 0.889, "{:?}", two.bus_load(0));
    let two = RobotConfig::from_toml(FILE, &tandem_robot(4, 2, 2000)).unwrap();
    assert!((two.bus_load(1).load - 0.615).abs() < 1e-12);
}

#[test]
fn sim_robot_at_1_khz_is_over_budget_on_sim0() {
    let text = sim_robot_text().replace("period_us = 1200", "period_us = 1000");
    let msg = refusal(&text);
    assert_at(
        &msg,
        line_of(&text, "name = \"sim0\""),
        &["buses[0] \"sim0\"", "2 axes, 3 drives", "1000 bits", "100 %"],
    );
}

// ---- each axis of sim-robot.toml moves, alone ------------------------------------------------------

/// Brought up alone on the stepped emulator, each joint makes a 20-degree move and is in
/// position within 3 s of plant time, with no fault: the file is good per axis.
#[test]
fn each_axis_of_sim_robot_moves_alone() {
    let robot = RobotConfig::from_path(&sim_robot_path()).unwrap();
    let mut failures = Vec::new();
    for a in &robot.axes {
        let cfg = &a.config;
        let mut r = stepped_runner(cfg, 7);
        let period_s = cfg.daemon.period_ns as f64 * 1e-9;
        run(&mut r, (0.5 / period_s) as u64);
        let start = true_output_rad(&r);
        let target = (start.to_degrees() + 20.0).round().to_radians();
        assert!(r.set_target(target), "{}: move refused, state {:?}", a.name, r.axis_state());
        let mut in_position_at = None;
        for k in 0..(3.0 / period_s) as u64 {
            r.run_cycle();
            if in_position_at.is_none() && r.in_position() {
                in_position_at = Some(k);
            }
        }
        let err_counts = (true_output_rad(&r) - target) / COUNT_RAD;
        eprintln!(
            "{:8} {:12}: in position after {:?} ms, true output {err_counts:.1} counts off ({:.4} deg)",
            a.name,
            cfg.axis.mode.name(),
            in_position_at.map(|k| (k as f64 * period_s * 1e3).round()),
            (err_counts * COUNT_RAD).to_degrees()
        );
        if r.last_fault().is_some() || in_position_at.is_none() || !r.in_position() {
            failures.push(format!(
                "{}: fault {:?}, in position at {in_position_at:?}, now {}",
                a.name,
                r.last_fault(),
                r.in_position()
            ));
        }
    }
    assert!(failures.is_empty(), "{failures:?}");
}

// ---- never a panic --------------------------------------------------------------------------------

/// Whatever the text, the loader gives a robot whose every axis's text parses back to its
/// config, or a one-line refusal naming the file.
fn check_total(text: &str) -> Result<(), proptest::test_runner::TestCaseError> {
    use proptest::{prop_assert, prop_assert_eq};
    match RobotConfig::from_toml(FILE, text) {
        Ok(robot) => {
            prop_assert!(!robot.axes.is_empty());
            for a in &robot.axes {
                let again = Config::from_toml(&a.config.source, &a.config.text);
                prop_assert!(again.is_ok(), "{}: {:?}", a.name, again.as_ref().err());
                // (sim-robot.toml names no EDS, whose key carries the robot file's line.)
                prop_assert_eq!(format!("{:?}", again.ok()), format!("{:?}", Some(&a.config)));
                if a.config.has_plant {
                    let _ = plant_for(&a.config);
                }
            }
        }
        Err(e) => {
            let msg = e.to_string();
            prop_assert!(!msg.contains('\n'), "refusal is not one line: {:?}", msg);
            prop_assert!(msg.starts_with(FILE), "{:?}", msg);
        }
    }
    Ok(())
}

proptest::proptest! {
    #![proptest_config(proptest::prelude::ProptestConfig {
        cases: 256,
        failure_persistence: Some(Box::new(proptest::test_runner::FileFailurePersistence::WithSource("proptest-regressions"))),
        ..proptest::prelude::ProptestConfig::default()
    })]

    #[test]
    fn deleting_a_byte_range_of_sim_robot_never_panics(start in 0usize..20_000, len in 0usize..300) {
        let text = sim_robot_text();
        let bytes = text.as_bytes();
        let start = start % bytes.len();
        let end = (start + len).min(bytes.len());
        let mut cut = bytes[..start].to_vec();
        cut.extend_from_slice(&bytes[end..]);
        check_total(&String::from_utf8_lossy(&cut))?;
    }

    #[test]
    fn moving_a_line_of_sim_robot_never_panics(from in proptest::prelude::any::<proptest::sample::Index>(), to in proptest::prelude::any::<proptest::sample::Index>()) {
        let text = sim_robot_text();
        let mut lines: Vec<&str> = text.split_inclusive('\n').collect();
        let line = lines.remove(from.index(lines.len()));
        let at = to.index(lines.len() + 1);
        lines.insert(at, line);
        check_total(&lines.concat())?;
    }
}
