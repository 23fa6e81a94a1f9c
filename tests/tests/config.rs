//! The config loader: every file under `config/` parses, the embedded default is what tandemctl
//! expects, and every refusal is one line naming the file, the line and column, and the key.
//!
//! Bad configs are made by editing the embedded text, and the expected line and column of the
//! offending value are computed from the edited text, so the tests follow sim.toml as it changes.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::{Path, PathBuf};

use proptest::prelude::*;
use tandem_daemon::config::{Config, EMBEDDED_SIM_TOML, RobotConfig};
use tandem_daemon::embedded::plant_for;
use tandem_daemon::telemetry::Mode;

/// The name bad configs are given in messages.
const FILE: &str = "bad.toml";

fn config_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..").join("config")
}

/// Every `*.toml` under `config/`, sorted.
fn config_files() -> Vec<PathBuf> {
    let dir = config_dir();
    let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("read {}: {e}", dir.display()))
        .map(|entry| entry.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "toml"))
        .collect();
    files.sort();
    files
}

/// 1-based line and column of a byte offset, counted the way an editor shows them.
fn line_col(text: &str, offset: usize) -> (usize, usize) {
    let before = &text[..offset];
    let line = before.matches('\n').count() + 1;
    let col = before.rfind('\n').map_or(offset, |p| offset - p - 1) + 1;
    (line, col)
}

/// An edited config and where its offending value sits.
struct Edited {
    text: String,
    line: usize,
    col: usize,
}

/// Replace the first `from` in `text` with `to`; the offending value is the first `marker` inside
/// `to`.
fn edit(text: &str, from: &str, to: &str, marker: &str) -> Edited {
    let at = text.find(from).unwrap_or_else(|| panic!("{from:?} is not in the config any more"));
    let within = to.find(marker).unwrap_or_else(|| panic!("marker {marker:?} is not in {to:?}"));
    let mut out = String::with_capacity(text.len() + to.len());
    out.push_str(&text[..at]);
    out.push_str(to);
    out.push_str(&text[at + from.len()..]);
    let (line, col) = line_col(&out, at + within);
    Edited { text: out, line, col }
}

/// Replace the first `from` in `text` with `to`, where nothing in `to` is the culprit.
fn replace(text: &str, from: &str, to: &str) -> String {
    assert!(text.contains(from), "{from:?} is not in the config any more");
    text.replacen(from, to, 1)
}

/// The refusal `Config::from_toml` gives; panics if the text is accepted.
fn refusal(text: &str) -> String {
    match Config::from_toml(FILE, text) {
        Ok(_) => panic!("accepted a bad config:\n{text}"),
        Err(e) => e.to_string(),
    }
}

/// One line, `bad.toml:<line>:<col>: ...`, naming `key`.
fn assert_refusal_at(msg: &str, line: usize, col: usize, key: &str) {
    eprintln!("refusal: {msg}");
    assert!(!msg.contains('\n'), "not one line: {msg:?}");
    let prefix = format!("{FILE}:{line}:{col}: ");
    assert!(msg.starts_with(&prefix), "expected to start with {prefix:?}: {msg:?}");
    assert!(msg.contains(key), "does not name {key:?}: {msg:?}");
}

/// One line, `bad.toml:<line>:<col>: ...` with some position, naming `key`; returns the line.
fn assert_refusal_positioned(msg: &str, key: &str) -> usize {
    eprintln!("refusal: {msg}");
    assert!(!msg.contains('\n'), "not one line: {msg:?}");
    let rest = msg.strip_prefix(&format!("{FILE}:")).unwrap_or_else(|| panic!("does not start with {FILE}: {msg:?}"));
    let mut parts = rest.splitn(3, ':');
    let line: usize = parts.next().and_then(|l| l.parse().ok()).unwrap_or_else(|| panic!("no line: {msg:?}"));
    let col: Option<usize> = parts.next().and_then(|c| c.parse().ok());
    assert!(col.is_some(), "no column: {msg:?}");
    assert!(parts.next().is_some_and(|m| m.starts_with(' ')), "no message after the position: {msg:?}");
    assert!(msg.contains(key), "does not name {key:?}: {msg:?}");
    line
}

/// One line starting with the file name and naming `key`, position or not.
fn assert_refusal_unpositioned(msg: &str, key: &str) {
    eprintln!("refusal: {msg}");
    assert!(!msg.contains('\n'), "not one line: {msg:?}");
    assert!(msg.starts_with(&format!("{FILE}:")), "does not start with {FILE}: {msg:?}");
    assert!(msg.contains(key), "does not name {key:?}: {msg:?}");
}

// ---- every file, and the embedded default ------------------------------------------------------

#[test]
fn every_file_under_config_parses() {
    let files = config_files();
    assert!(files.iter().any(|p| p.ends_with("sim.toml")), "config/sim.toml not found in {files:?}");
    for path in &files {
        // Calibration files are another format: they must load as one, and fit their axis.
        if path.file_name().is_some_and(|n| n.to_string_lossy().starts_with("calibration-")) {
            let file = tandem_daemon::calibration::file::CalibrationFile::read(path).unwrap_or_else(|e| panic!("{e}"));
            file.table(None).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
            continue;
        }
        // A robot file (`[[axes]]`, tests/tests/config_robot.rs) is checked axis by axis.
        let robot = RobotConfig::from_path(path).unwrap_or_else(|e| panic!("{e}"));
        let configs: Vec<Config> = if robot.legacy {
            vec![Config::from_path(path).unwrap_or_else(|e| panic!("{e}"))]
        } else {
            robot.axes.into_iter().map(|a| a.config).collect()
        };
        for cfg in &configs {
            // A calibration file it names loads, as tandemd loads it at startup.
            tandem_daemon::calibration::file::load_configured(cfg).unwrap_or_else(|e| panic!("{e}"));
            if cfg.has_plant {
                plant_for(cfg).unwrap_or_else(|e| panic!("{e}"));
            } else {
                assert!(cfg.bus.is_some(), "{}: neither [bus] nor [plant]", path.display());
            }
        }
    }
}

#[test]
fn can0_example_is_hardware_only() {
    let cfg = Config::from_path(&config_dir().join("can0.toml")).unwrap_or_else(|e| panic!("{e}"));
    let bus = cfg.bus.as_ref().expect("[bus]");
    assert_eq!(bus.interface, "can0");
    assert_eq!(bus.bitrate, 1_000_000);
    assert!(!cfg.has_plant, "a hardware example has no [plant]");
    let ids: Vec<u8> = cfg.axis.drives.iter().map(|d| d.node_id).collect();
    assert_eq!(ids, [1, 2]);
    assert_eq!(cfg.axis.output_encoder.node_id, 10);
    assert_eq!(cfg.daemon.socket_path, Path::new("/run/tandem/tandemd.sock"));
    assert_eq!(cfg.daemon.recording_dir.as_deref(), Some(Path::new("/var/lib/tandem/recordings")));
}

#[test]
fn embedded_default_is_the_emulator_in_preload_bias() {
    let cfg = Config::embedded().unwrap_or_else(|e| panic!("{e}"));
    assert!(cfg.bus.is_none(), "the embedded default runs the emulator: no [bus]");
    assert!(cfg.has_plant);
    assert_eq!(cfg.axis.mode, Mode::PreloadBias);
    plant_for(&cfg).unwrap_or_else(|e| panic!("{e}"));
    // tandemctl's default --socket is this constant; it must find the default daemon.
    assert_eq!(cfg.daemon.socket_path, Path::new(tandem_proto::DEFAULT_SOCKET_PATH));
}

#[test]
fn a_refusal_from_a_file_names_the_path() {
    let dir = std::env::temp_dir().join(format!("tandem-config-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("typo.toml");
    let e = edit(EMBEDDED_SIM_TOML, "kp_nm_per_rad = ", "kp_nm_per_radd = ", "kp_nm_per_radd");
    std::fs::write(&path, &e.text).unwrap();
    let msg = Config::from_path(&path).map(|_| ()).unwrap_err().to_string();
    std::fs::remove_dir_all(&dir).unwrap();
    eprintln!("refusal: {msg}");
    assert!(!msg.contains('\n'), "{msg:?}");
    assert!(msg.starts_with(&format!("{}:{}:{}: ", path.display(), e.line, e.col)), "{msg:?}");
    assert!(msg.contains("kp_nm_per_radd"), "{msg:?}");

    let missing = dir.join("missing.toml");
    let msg = Config::from_path(&missing).map(|_| ()).unwrap_err().to_string();
    assert!(!msg.contains('\n') && msg.starts_with(&missing.display().to_string()), "{msg:?}");
}

// ---- (a) unknown keys ----------------------------------------------------------------------

#[test]
fn unknown_keys_are_refused_with_their_position() {
    let cases = [
        // (where, from, to, misspelt key)
        ("top level", "[daemon]\n", "verbose = true\n\n[daemon]\n", "verbose"),
        ("[daemon]", "heartbeat_ms = 50", "heartbeat_msec = 50", "heartbeat_msec"),
        ("[axis]", "position_min_deg = ", "postion_min_deg = ", "postion_min_deg"),
        ("[axis.output_encoder]", "counts_per_rev = 131072", "count_per_rev = 131072", "count_per_rev"),
        ("[[axis.drives]]", "gear_ratio = 20.0", "gear_raito = 20.0", "gear_raito"),
        ("[control]", "kp_nm_per_rad = ", "kp_nm_per_radd = ", "kp_nm_per_radd"),
        ("[supervision]", "missed_cycles_limit = ", "missed_cycle_limits = ", "missed_cycle_limits"),
    ];
    for (place, from, to, key) in cases {
        eprintln!("{place}:");
        let e = edit(EMBEDDED_SIM_TOML, from, to, key);
        assert_refusal_at(&refusal(&e.text), e.line, e.col, key);
    }
}

#[test]
fn unknown_plant_keys_are_refused_with_their_position() {
    // `[plant]` belongs to the emulator: the daemon's parser keeps it as a table and
    // `plant_for` parses it strictly, with positions in the whole file.
    let cases = [
        ("[plant]", "friction_ripple = ", "friction_ripples = ", "friction_ripples"),
        ("[plant.actuator]", "backlash_deg = ", "backlash_dge = ", "backlash_dge"),
        ("[plant.output]", "gravity_nm = ", "gravity = ", "gravity"),
        ("[[plant.drives]]", "rated_torque_nm = ", "rated_torque = ", "rated_torque"),
    ];
    for (place, from, to, key) in cases {
        eprintln!("{place}:");
        let e = edit(EMBEDDED_SIM_TOML, from, to, key);
        let cfg = Config::from_toml(FILE, &e.text).unwrap_or_else(|e| panic!("{e}"));
        let msg = plant_for(&cfg).map(|_| ()).unwrap_err().to_string();
        assert_refusal_at(&msg, e.line, e.col, key);
    }
}

// ---- (b) node ids out of range ---------------------------------------------------------------

#[test]
fn drive_node_ids_out_of_range_are_refused_on_their_line() {
    for bad in ["0", "128", "200", "-1"] {
        let to = format!("[[axis.drives]]\nnode_id = {bad}\n");
        let e = edit(EMBEDDED_SIM_TOML, "[[axis.drives]]\nnode_id = 1\n", &to, bad);
        let msg = refusal(&e.text);
        assert_refusal_at(&msg, e.line, e.col, "node_id");
        assert!(msg.contains("out of range"), "{msg}");
        assert!(msg.contains(&format!("node id {bad} ")), "names the value: {msg}");
    }
}

#[test]
fn encoder_and_daemon_node_ids_out_of_range_are_refused_on_their_line() {
    let e =
        edit(EMBEDDED_SIM_TOML, "[axis.output_encoder]\nnode_id = 10", "[axis.output_encoder]\nnode_id = 300", "300");
    let msg = refusal(&e.text);
    assert_refusal_at(&msg, e.line, e.col, "axis.output_encoder.node_id");
    assert!(msg.contains("out of range"), "{msg}");

    let e = edit(EMBEDDED_SIM_TOML, "node_id = 127", "node_id = 0", "0");
    let msg = refusal(&e.text);
    assert_refusal_at(&msg, e.line, e.col, "daemon.node_id");
    assert!(msg.contains("out of range"), "{msg}");
}

// ---- (c) node ids used twice ---------------------------------------------------------------

#[test]
fn node_ids_used_twice_are_refused_on_the_second_use() {
    let cases = [
        ("two drives on one node id", "1"),
        ("a drive on the encoder's node id", "10"),
        ("a drive on the daemon's node id", "127"),
    ];
    for (what, id) in cases {
        eprintln!("{what}:");
        let to = format!("[[axis.drives]]\nnode_id = {id}\n");
        let e = edit(EMBEDDED_SIM_TOML, "[[axis.drives]]\nnode_id = 2\n", &to, id);
        let msg = refusal(&e.text);
        assert_refusal_at(&msg, e.line, e.col, "axis.drives.node_id");
        assert!(msg.contains("already used"), "{msg}");
    }
}

#[test]
fn encoder_on_the_daemons_node_id_is_refused() {
    let e =
        edit(EMBEDDED_SIM_TOML, "[axis.output_encoder]\nnode_id = 10", "[axis.output_encoder]\nnode_id = 127", "127");
    let msg = refusal(&e.text);
    assert_refusal_at(&msg, e.line, e.col, "axis.output_encoder.node_id");
    assert!(msg.contains("already used"), "{msg}");
}

// ---- (d) drive count against the mode ------------------------------------------------------

const SECOND_AXIS_DRIVE: &str =
    "[[axis.drives]]\nnode_id = 2\ngear_ratio = 20.0\neps_deg = -1.0\ntorque_limit_nm = 10.0\n";
const SECOND_PLANT_DRIVE: &str = "[[plant.drives]]\nnode_id = 2\ngear_ratio = 20.0\nencoder_counts_per_rev = 360\nrated_torque_nm = 0.25\nmax_torque_permille = 2000\n";

#[test]
fn preload_modes_need_two_drives() {
    let one_drive = replace(EMBEDDED_SIM_TOML, SECOND_AXIS_DRIVE, "");
    for mode in ["preload", "preload_bias"] {
        let quoted = format!("\"{mode}\"");
        let e = edit(&one_drive, "mode = \"preload_bias\"", &format!("mode = {quoted}"), &quoted);
        let msg = refusal(&e.text);
        assert_refusal_at(&msg, e.line, e.col, "axis.mode");
        assert!(msg.contains("at least 2 drives"), "{msg}");
        assert!(msg.contains(mode), "names the mode: {msg}");
    }
}

#[test]
fn single_mode_with_one_drive_is_accepted() {
    let text = replace(EMBEDDED_SIM_TOML, SECOND_AXIS_DRIVE, "");
    let text = replace(&text, SECOND_PLANT_DRIVE, "");
    let text = replace(&text, "mode = \"preload_bias\"", "mode = \"single\"");
    let cfg = Config::from_toml(FILE, &text).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(cfg.axis.mode, Mode::Single);
    assert_eq!(cfg.axis.drives.len(), 1);
    plant_for(&cfg).unwrap_or_else(|e| panic!("{e}"));
}

#[test]
fn no_drives_at_all_is_refused() {
    let text = replace(EMBEDDED_SIM_TOML, SECOND_AXIS_DRIVE, "");
    let text = replace(&text, "[[axis.drives]]\nnode_id = 1\n", "[[axis.drives_gone]]\nnode_id = 1\n");
    // An unknown table is refused by name before the drive count is looked at.
    let msg = refusal(&text);
    assert_refusal_positioned(&msg, "drives_gone");
}

// ---- (e) preload needs eps of both signs ---------------------------------------------------

#[test]
fn preload_with_eps_of_one_sign_is_refused() {
    for mode in ["preload", "preload_bias"] {
        for (from, to) in [("eps_deg = -1.0", "eps_deg = 1.0"), ("eps_deg = 1.0", "eps_deg = -1.0")] {
            let text = replace(EMBEDDED_SIM_TOML, from, to);
            let text = replace(&text, "mode = \"preload_bias\"", &format!("mode = \"{mode}\""));
            let msg = refusal(&text);
            let line = assert_refusal_positioned(&msg, "eps_deg");
            assert!(msg.contains("opposite eps signs"), "{msg}");
            // The position is somewhere in the [[axis.drives]] tables.
            let first = line_col(&text, text.find("[[axis.drives]]").unwrap()).0;
            let control = line_col(&text, text.find("[control]").unwrap()).0;
            assert!(
                (first..control).contains(&line),
                "line {line} is outside [[axis.drives]] ({first}..{control}): {msg}"
            );
        }
    }
    // Single mode does not care about eps.
    let text = replace(EMBEDDED_SIM_TOML, "eps_deg = -1.0", "eps_deg = 1.0");
    let text = replace(&text, "mode = \"preload_bias\"", "mode = \"single\"");
    Config::from_toml(FILE, &text).unwrap_or_else(|e| panic!("{e}"));
}

// ---- (f) period out of range ---------------------------------------------------------------

#[test]
fn period_out_of_range_is_refused() {
    for bad in ["50", "99", "100001", "200000"] {
        let text = replace(EMBEDDED_SIM_TOML, "period_us = 1000", &format!("period_us = {bad}"));
        let msg = refusal(&text);
        assert_refusal_unpositioned(&msg, "daemon.period_us");
        assert!(msg.contains(bad), "names the value: {msg}");
    }
    for good in ["100", "100000"] {
        let text = replace(EMBEDDED_SIM_TOML, "period_us = 1000", &format!("period_us = {good}"));
        let text = replace(&text, "receive_window_us = 600", "receive_window_us = 60");
        Config::from_toml(FILE, &text).unwrap_or_else(|e| panic!("period {good}: {e}"));
    }
}

#[test]
fn period_out_of_range_is_refused_on_its_line() {
    let e = edit(EMBEDDED_SIM_TOML, "period_us = 1000", "period_us = 50", "50");
    assert_refusal_at(&refusal(&e.text), e.line, e.col, "daemon.period_us");
}

#[test]
fn a_negative_period_is_refused_by_type_on_its_line() {
    let e = edit(EMBEDDED_SIM_TOML, "period_us = 1000", "period_us = -1000", "-1000");
    assert_refusal_at(&refusal(&e.text), e.line, e.col, "-1000");
}

#[test]
fn type_errors_name_their_key() {
    let e = edit(EMBEDDED_SIM_TOML, "period_us = 1000", "period_us = -1000", "-1000");
    assert_refusal_at(&refusal(&e.text), e.line, e.col, "daemon.period_us");
    let e = edit(EMBEDDED_SIM_TOML, "kd_nms_per_rad = 1.5", "kd_nms_per_rad = \"1.5\"", "\"1.5\"");
    assert_refusal_at(&refusal(&e.text), e.line, e.col, "control.kd_nms_per_rad");
}

// ---- (g) neither bus nor plant -------------------------------------------------------------

#[test]
fn no_bus_and_no_plant_is_refused() {
    let at = EMBEDDED_SIM_TOML.find("\n[plant]\n").expect("[plant]");
    let text = &EMBEDDED_SIM_TOML[..=at];
    let msg = refusal(text);
    // There is no offending value to point at: the message names the file and both sections.
    assert_refusal_unpositioned(&msg, "[bus]");
    assert!(msg.contains("[plant]"), "{msg}");

    // With a bus instead (and the real-time clock a bus needs), the same text is a hardware config.
    let text = format!("{}\n[bus]\ninterface = \"can0\"\n", text.replace(SIM_CLOCK, ""));
    let cfg = Config::from_toml(FILE, &text).unwrap_or_else(|e| panic!("{e}"));
    assert!(!cfg.has_plant);
}

#[test]
fn an_empty_bus_interface_is_refused() {
    let text = format!("{}\n[bus]\ninterface = \"\"\n", EMBEDDED_SIM_TOML.replace(SIM_CLOCK, ""));
    let msg = refusal(&text);
    assert_refusal_unpositioned(&msg, "bus.interface");
}

/// config/sim.toml's clock line: the embedded emulator's simulated time.
const SIM_CLOCK: &str = "clock = \"simulated\"\n";

#[test]
fn the_simulated_clock_is_refused_with_a_bus() {
    assert!(EMBEDDED_SIM_TOML.contains(SIM_CLOCK), "config/sim.toml runs the emulator on simulated time");
    let cfg = Config::from_toml(FILE, EMBEDDED_SIM_TOML).unwrap();
    assert_eq!(cfg.daemon.clock, tandem_daemon::config::ClockKind::Simulated);
    let text = format!("{EMBEDDED_SIM_TOML}\n[bus]\ninterface = \"can0\"\n");
    let msg = refusal(&text);
    let line = assert_refusal_positioned(&msg, "daemon.clock");
    assert_eq!(line, EMBEDDED_SIM_TOML.lines().position(|l| l.starts_with("clock = ")).unwrap() + 1, "{msg}");
    // Absent, the clock is the real one, with a bus or without.
    let cfg = Config::from_toml(FILE, &text.replace(SIM_CLOCK, "")).unwrap();
    assert_eq!(cfg.daemon.clock, tandem_daemon::config::ClockKind::Realtime);
    let msg = refusal(&EMBEDDED_SIM_TOML.replace(SIM_CLOCK, "clock = \"wall\"\n"));
    assert_refusal_positioned(&msg, "clock");
}

// ---- a CAN interface that is not there -----------------------------------------------------

#[test]
fn a_missing_can_interface_is_one_clear_line() {
    use tandem_drivers::socketcan_bus::SocketCanBus;
    match SocketCanBus::open("can-none0", &[], true) {
        Ok(_) => panic!("can-none0 exists on this machine"),
        Err(e) => {
            let msg = e.to_string();
            eprintln!("open can-none0: {msg}");
            assert!(!msg.is_empty() && !msg.contains('\n'), "{msg:?}");
            assert!(msg.contains("can-none0") || msg.contains("SocketCAN"), "{msg:?}");
        }
    }
}

// ---- never a panic ---------------------------------------------------------------------------

/// Whatever the text, the loader returns a config or a one-line refusal naming the source.
fn check_total(text: &str) -> Result<(), TestCaseError> {
    let refused = match Config::from_toml(FILE, text) {
        Ok(cfg) if cfg.has_plant => plant_for(&cfg).err(),
        Ok(_) => None,
        Err(e) => Some(e),
    };
    if let Some(e) = refused {
        let msg = e.to_string();
        prop_assert!(!msg.contains('\n'), "refusal is not one line: {:?}", msg);
        prop_assert!(msg.starts_with(FILE), "{:?}", msg);
    }
    Ok(())
}

fn lines(text: &str) -> Vec<&str> {
    text.split_inclusive('\n').collect()
}

proptest! {
    #![proptest_config(ProptestConfig {
        cases: 512,
        // Integration tests have no lib.rs beside them: keep failures next to this file.
        failure_persistence: Some(Box::new(proptest::test_runner::FileFailurePersistence::WithSource("proptest-regressions"))),
        ..ProptestConfig::default()
    })]

    #[test]
    fn arbitrary_text_never_panics(text in any::<String>()) {
        check_total(&text)?;
    }

    #[test]
    fn toml_looking_text_never_panics(text in "([a-z_.\\[\\]]{0,12} ?= ?(-?[0-9]{1,4}(\\.[0-9])?|\"[a-z0-9/]{0,6}\"|true)?\n){0,12}") {
        check_total(&text)?;
    }

    #[test]
    fn deleting_a_byte_range_never_panics(start in 0..EMBEDDED_SIM_TOML.len(), len in 0usize..200) {
        let bytes = EMBEDDED_SIM_TOML.as_bytes();
        let end = (start + len).min(bytes.len());
        let mut cut = bytes[..start].to_vec();
        cut.extend_from_slice(&bytes[end..]);
        check_total(&String::from_utf8_lossy(&cut))?;
    }

    #[test]
    fn duplicating_a_line_never_panics(pick in any::<prop::sample::Index>()) {
        let ls = lines(EMBEDDED_SIM_TOML);
        let i = pick.index(ls.len());
        let mut text = String::new();
        for (k, l) in ls.iter().enumerate() {
            text.push_str(l);
            if k == i {
                text.push_str(l);
            }
        }
        check_total(&text)?;
    }

    #[test]
    fn replacing_a_byte_range_never_panics(
        start in 0..EMBEDDED_SIM_TOML.len(),
        len in 0usize..20,
        with in "[-0-9a-z_.=\"\\[\\] \n]{0,8}",
    ) {
        let bytes = EMBEDDED_SIM_TOML.as_bytes();
        let end = (start + len).min(bytes.len());
        let mut out = bytes[..start].to_vec();
        out.extend_from_slice(with.as_bytes());
        out.extend_from_slice(&bytes[end..]);
        check_total(&String::from_utf8_lossy(&out))?;
    }
}

#[test]
fn a_configuration_the_bus_cannot_carry_is_refused() {
    use tandem_daemon::config::{bits_per_cycle, bus_load};
    // can-protocols.md §5.1: 2 drives + encoder at 1 ms is 610 worst-case bits without the
    // heartbeat; ours adds a 1-byte heartbeat (65 bits).
    assert_eq!(bits_per_cycle(2), 610 + 65);
    assert!((bus_load(1_000_000, 1_000_000, 2) - 0.675).abs() < 1e-9);
    let hw = tandem_daemon::config::EMBEDDED_SIM_TOML
        .replace(SIM_CLOCK, "")
        .replace("[plant]\n", "[bus]\ninterface = \"can0\"\nbitrate = 500000\n\n[plant]\n");
    let e = Config::from_toml("bad.toml", &hw).unwrap_err().to_string();
    assert!(!e.contains('\n'), "{e}");
    assert!(e.contains("bus.bitrate") && e.contains("135 %"), "{e}");
    let ok = hw.replace("bitrate = 500000", "bitrate = 1000000");
    let cfg = Config::from_toml("ok.toml", &ok).unwrap();
    assert!((cfg.bus_load().unwrap() - 0.675).abs() < 1e-9);
}
