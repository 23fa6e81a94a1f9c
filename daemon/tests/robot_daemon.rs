//! `tandemd --config config/sim-robot.toml` as a user runs it: four joints on two emulated
//! buses, one thread per bus, commanded with `tandemctl`: a status of every axis, a coordinated
//! move, a move of one axis by name, the refusals a multi-axis daemon gives, the robot's stop,
//! and SIGTERM taking every axis's torque off.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod ctl_bin;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use nix::sys::signal::{Signal, kill};
use nix::unistd::Pid;
use serde_json::Value;

struct Daemon {
    child: Child,
    dir: PathBuf,
    socket: PathBuf,
    log: PathBuf,
}

fn start(name: &str) -> Daemon {
    let dir = std::env::temp_dir().join(format!("tandem-robot-daemon-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let socket = dir.join("tandemd.sock");
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let text = std::fs::read_to_string(root.join("config/sim-robot.toml")).unwrap();
    let text = text
        .replace("socket = \"/tmp/tandem/tandemd.sock\"", &format!("socket = \"{}\"", socket.display()))
        .replace("recording_dir = \"/tmp/tandem/recordings\"", &format!("recording_dir = \"{}\"", dir.display()));
    assert!(text.contains(&dir.display().to_string()), "config/sim-robot.toml changed shape");
    let cfg = dir.join("sim-robot.toml");
    std::fs::write(&cfg, text).unwrap();
    let log = dir.join("tandemd.log");
    let child = Command::new(env!("CARGO_BIN_EXE_tandemd"))
        .arg("--config")
        .arg(&cfg)
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(&log).unwrap())
        .spawn()
        .unwrap();
    let t0 = Instant::now();
    while !socket.exists() {
        assert!(t0.elapsed() < Duration::from_secs(60), "tandemd did not open its socket");
        std::thread::sleep(Duration::from_millis(10));
    }
    Daemon { child, dir, socket, log }
}

fn ctl(socket: &Path, args: &[&str]) -> (i32, String, String) {
    let out = Command::new(ctl_bin::tandemctl()).arg("--socket").arg(socket).args(args).output().unwrap();
    let text = |b: &[u8]| String::from_utf8_lossy(b).into_owned();
    (out.status.code().unwrap_or(-1), text(&out.stdout), text(&out.stderr))
}

/// Every axis's status, as `tandemctl --json status` prints it on a daemon with several.
fn statuses(socket: &Path) -> Vec<Value> {
    let (code, out, err) = ctl(socket, &["--json", "status"]);
    assert_eq!(code, 0, "{err}");
    match serde_json::from_str::<Value>(&out).unwrap() {
        Value::Array(a) => a,
        other => panic!("not every axis: {other}"),
    }
}

#[test]
fn sim_robot_runs_under_tandemd_and_tandemctl_commands_each_axis_and_all_of_them() {
    let mut d = start("all");
    let t0 = Instant::now();
    loop {
        let all = statuses(&d.socket);
        assert_eq!(all.len(), 4);
        if all.iter().all(|s| s["axis_state"] == "enabled") {
            let names: Vec<&str> = all.iter().map(|s| s["axis"].as_str().unwrap()).collect();
            assert_eq!(names, ["shoulder", "elbow", "wrist", "gripper"]);
            break;
        }
        assert!(t0.elapsed() < Duration::from_secs(60), "not every axis enabled: {all:?}");
        std::thread::sleep(Duration::from_millis(50));
    }
    let (code, human, _) = ctl(&d.socket, &["status"]);
    assert_eq!(code, 0);
    for name in ["shoulder", "elbow", "wrist", "gripper"] {
        assert!(human.contains(&format!("== axis {name} ==")), "{human}");
    }

    // A coordinated move of the four joints: every one in position at its target.
    let (code, out, err) =
        ctl(&d.socket, &["move", "shoulder=30deg", "elbow=-20deg", "wrist=45deg", "gripper=10deg", "--timeout", "30"]);
    assert_eq!(code, 0, "{out}{err}");
    assert!(out.contains("together in"), "{out}");
    for s in statuses(&d.socket) {
        let want = match s["axis"].as_str().unwrap() {
            "shoulder" => 30.0,
            "elbow" => -20.0,
            "wrist" => 45.0,
            _ => 10.0,
        };
        assert_eq!(s["target_position_rad"].as_f64().unwrap(), f64::to_radians(want), "{s}");
        assert_eq!(s["in_position"], true, "{s}");
    }

    // One axis by name; the others stay.
    let (code, out, err) = ctl(&d.socket, &["--axis", "wrist", "move", "25deg", "--timeout", "30"]);
    assert_eq!(code, 0, "{out}{err}");
    let all = statuses(&d.socket);
    assert_eq!(all[2]["target_position_rad"].as_f64().unwrap(), 25f64.to_radians());
    assert_eq!(all[0]["target_position_rad"].as_f64().unwrap(), 30f64.to_radians());

    // A move naming no axis, and an unknown axis: refused in one line naming the axes.
    let (code, _, err) = ctl(&d.socket, &["move", "3deg"]);
    assert_eq!(code, 1, "{err}");
    assert!(err.contains("shoulder, elbow, wrist, gripper") && err.contains("--axis"), "{err}");
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    let (code, _, err) = ctl(&d.socket, &["--axis", "knee", "status"]);
    assert_eq!(code, 1, "{err}");
    assert!(err.contains("no axis named \"knee\""), "{err}");
    let (code, _, err) = ctl(&d.socket, &["move", "shoulder=30deg", "knee=1deg"]);
    assert_eq!(code, 1, "{err}");
    assert!(err.contains("knee"), "{err}");
    // Out of one axis's limits: nothing moves.
    let (code, _, err) = ctl(&d.socket, &["move", "shoulder=50deg", "elbow=900deg"]);
    assert_eq!(code, 1, "{err}");
    assert!(err.contains("elbow"), "{err}");
    assert_eq!(statuses(&d.socket)[0]["target_position_rad"].as_f64().unwrap(), 30f64.to_radians());

    // Calibration on one axis while the others hold: the table alone (tuning runs only on a
    // one-axis daemon so far, and is refused in one line).
    let (code, _, err) = ctl(&d.socket, &["--axis", "shoulder", "calibrate", "--tune-only"]);
    assert_eq!(code, 1, "{err}");
    assert!(err.contains("one axis") && err.contains("--no-tune"), "{err}");
    let out_file = d.dir.join("shoulder-cal.toml");
    let (code, out, err) = ctl(
        &d.socket,
        &[
            "--axis",
            "shoulder",
            "calibrate",
            "--no-tune",
            "--grid",
            "15:45:10",
            "--eps-candidates",
            "1.0",
            "--repeats",
            "2",
            "--out",
            out_file.to_str().unwrap(),
            "--timeout",
            "120",
        ],
    );
    assert_eq!(code, 0, "{out}{err}");
    assert!(out_file.exists(), "{out}");
    let all = statuses(&d.socket);
    for s in &all[1..] {
        assert_eq!(s["axis_state"], "enabled", "{s}");
        assert_eq!(s["in_position"], true, "{s}");
    }
    assert_eq!(all[1]["target_position_rad"].as_f64().unwrap(), (-20f64).to_radians(), "elbow held its target");

    // `stop` naming no axis stops every axis (they stay enabled, at rest).
    let (code, out, err) = ctl(&d.socket, &["stop"]);
    assert_eq!(code, 0, "{out}{err}");

    kill(Pid::from_raw(d.child.id() as i32), Signal::SIGTERM).unwrap();
    let t1 = Instant::now();
    let status = loop {
        if let Some(s) = d.child.try_wait().unwrap() {
            break s;
        }
        assert!(t1.elapsed() < Duration::from_secs(60), "tandemd did not stop on SIGTERM");
        std::thread::sleep(Duration::from_millis(10));
    };
    let log = std::fs::read_to_string(&d.log).unwrap();
    assert!(status.success(), "tandemd exit status {status}: {log}");
    for name in ["shoulder", "elbow", "wrist", "gripper"] {
        let line =
            log.lines().find(|l| l.contains(&format!("axis {name}: stopped: torque off"))).unwrap_or_else(|| {
                panic!("no stop line for {name}: {log}");
            });
        assert!(!line.contains("operation_enabled"), "{line}");
    }
    std::fs::remove_dir_all(&d.dir).ok();
}
