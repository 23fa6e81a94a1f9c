//! The README's first move, as a user does it: `tandemd` on the embedded default config,
//! `tandemctl move 30deg`, `tandemctl status`, then SIGTERM or SIGINT: torque off, drives
//! disabled, recording finished.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod ctl_bin;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use nix::sys::signal::{Signal, kill};
use nix::unistd::Pid;
use tandem_daemon::config::EMBEDDED_SIM_TOML;
use tandem_daemon::recording;

struct Daemon {
    child: Child,
    dir: PathBuf,
    socket: PathBuf,
}

fn start(name: &str) -> Daemon {
    let dir = std::env::temp_dir().join(format!("tandem-first-move-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let socket = dir.join("tandemd.sock");
    let text = EMBEDDED_SIM_TOML
        .replace("socket = \"/tmp/tandem/tandemd.sock\"", &format!("socket = \"{}\"", socket.display()))
        .replace("recording_dir = \"/tmp/tandem/recordings\"", &format!("recording_dir = \"{}\"", dir.display()));
    let cfg = dir.join("sim.toml");
    std::fs::write(&cfg, text).unwrap();
    let child = Command::new(env!("CARGO_BIN_EXE_tandemd"))
        .arg("--config")
        .arg(&cfg)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let t0 = Instant::now();
    while !socket.exists() {
        assert!(t0.elapsed() < Duration::from_secs(60), "tandemd did not open its socket");
        std::thread::sleep(Duration::from_millis(10));
    }
    Daemon { child, dir, socket }
}

fn ctl(socket: &Path, args: &[&str]) -> (i32, String) {
    let out = Command::new(ctl_bin::tandemctl()).arg("--socket").arg(socket).args(args).output().unwrap();
    (out.status.code().unwrap_or(-1), String::from_utf8_lossy(&out.stdout).into_owned())
}

fn wait_enabled(socket: &Path) {
    let t0 = Instant::now();
    loop {
        let (_, s) = ctl(socket, &["--json", "status"]);
        if s.contains("\"axis_state\": \"enabled\"") {
            return;
        }
        assert!(t0.elapsed() < Duration::from_secs(60), "axis never enabled: {s}");
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn first_move_then(signal: Signal) {
    let mut d = start(signal.as_str());
    wait_enabled(&d.socket);
    let axis_ns = |v: &serde_json::Value| v["t_ns"].as_u64().unwrap();
    let before: serde_json::Value = serde_json::from_str(&ctl(&d.socket, &["--json", "status"]).1).unwrap();
    let t0 = Instant::now();
    let (code, out) = ctl(&d.socket, &["move", "30deg", "--tolerance-counts", "3"]);
    let wall = t0.elapsed();
    assert_eq!(code, 0, "move failed: {out}");
    let (code, status) = ctl(&d.socket, &["--json", "status"]);
    assert_eq!(code, 0);
    let v: serde_json::Value = serde_json::from_str(&status).unwrap();
    // The README's "about 1.5 s" is the axis's time: config/sim.toml runs the emulator on the
    // simulated clock, which a loaded machine slows down; the wall time is only printed.
    let axis_s = (axis_ns(&v) - axis_ns(&before)) as f64 * 1e-9;
    eprintln!("the first move: {axis_s:.3} s of axis time, {wall:?} wall");
    assert!(axis_s < 3.0, "the first move took {axis_s:.3} s of axis time");
    let out_rad = v["output_position_rad"].as_f64().unwrap();
    let count = std::f64::consts::TAU / 131072.0;
    assert!((out_rad - 30f64.to_radians()).abs() <= 3.0 * count, "status shows {out_rad} rad");
    assert_eq!(v["target_position_rad"].as_f64().unwrap(), 30f64.to_radians());
    assert_eq!(v["drives"].as_array().unwrap().len(), 2);
    let (code, human) = ctl(&d.socket, &["status"]);
    assert_eq!(code, 0);
    assert!(human.contains("operation_enabled"), "{human}");
    eprintln!("first move: {wall:?} wall, output {:.4} deg", out_rad.to_degrees());

    kill(Pid::from_raw(d.child.id() as i32), signal).unwrap();
    let t1 = Instant::now();
    let status = loop {
        if let Some(s) = d.child.try_wait().unwrap() {
            break s;
        }
        assert!(t1.elapsed() < Duration::from_secs(60), "tandemd did not stop on {signal}");
        std::thread::sleep(Duration::from_millis(10));
    };
    assert!(status.success(), "tandemd exit status {status}");
    // The recording is a finished MCAP file; the last RPDO each drive got was Disable voltage
    // with zero torque, the drives reported Switch on disabled, and an event says so.
    let file = std::fs::read_dir(&d.dir)
        .unwrap()
        .filter_map(Result::ok)
        .map(|e| e.path())
        .find(|p| p.extension().is_some_and(|x| x == "mcap"))
        .expect("a recording");
    let rec = recording::read(&file).expect("a finished, readable MCAP file");
    assert!(rec.events.iter().any(|e| e["kind"] == "drives_disabled"));
    for node in [1u32, 2] {
        let rpdo = rec.frames.iter().rev().find(|f| f.frame.raw_id() == 0x200 + node).unwrap();
        assert_eq!(rpdo.frame.payload(), &[0, 0, 0, 0], "node {node}: controlword 0, torque 0");
        let tpdo = rec.frames.iter().rev().find(|f| f.frame.raw_id() == 0x180 + node).unwrap();
        let sw = u16::from_le_bytes([tpdo.frame.data[0], tpdo.frame.data[1]]);
        assert_eq!(sw & 0x4F, 0x40, "node {node} ended in Switch on disabled (statusword 0x{sw:04X})");
        let torque = i16::from_le_bytes([tpdo.frame.data[6], tpdo.frame.data[7]]);
        assert_eq!(torque, 0, "node {node} reports zero torque");
    }
    std::fs::remove_dir_all(&d.dir).ok();
}

#[test]
fn first_move_then_sigterm() {
    first_move_then(Signal::SIGTERM);
}

#[test]
fn first_move_then_sigint() {
    first_move_then(Signal::SIGINT);
}
