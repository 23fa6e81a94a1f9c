//! tandemd records a robot (issue 15, item 5): config/sim-robot.toml run for a while, its
//! recording in `daemon.recording_dir` (one file for the four joints on two buses), read by
//! `tandem-replay`: a summary per bus and per axis, `--verify` passing byte for byte (the
//! simulated clock), and a candump export naming each bus.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::{Path, PathBuf};
use std::process::Command;

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap().to_path_buf()
}

#[test]
fn tandemd_records_sim_robot_into_one_file_that_tandem_replay_verifies() {
    let dir = std::env::temp_dir().join(format!("tandem-robot-record-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let text = std::fs::read_to_string(root().join("config/sim-robot.toml")).unwrap();
    let recordings = dir.join("recordings");
    let text = text
        .replace("/tmp/tandem/tandemd.sock", &dir.join("tandemd.sock").display().to_string())
        .replace("/tmp/tandem/recordings", &recordings.display().to_string());
    assert!(text.contains(&recordings.display().to_string()), "sim-robot.toml names a recording_dir");
    let config = dir.join("robot.toml");
    std::fs::write(&config, &text).unwrap();

    let out = Command::new(env!("CARGO_BIN_EXE_tandemd"))
        .arg("--config")
        .arg(&config)
        .args(["--run-for", "1.5"])
        .output()
        .unwrap();
    let log = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "tandemd: {log}");
    let files: Vec<PathBuf> = std::fs::read_dir(&recordings).unwrap().map(|e| e.unwrap().path()).collect();
    assert_eq!(files.len(), 1, "one recording for the robot: {files:?}");
    let file = &files[0];
    assert!(file.file_name().unwrap().to_string_lossy().starts_with("tandemd-"), "{file:?}");
    assert!(log.contains("0 dropped"), "{log}");

    let candump = dir.join("run.log");
    let out = Command::new(env!("CARGO_BIN_EXE_tandem-replay"))
        .arg(file)
        .arg("--verify")
        .arg("--export")
        .arg("candump")
        .arg(&candump)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert_eq!(out.status.code(), Some(0), "{stdout}{}", String::from_utf8_lossy(&out.stderr));
    println!("{stdout}");
    assert!(stdout.contains("4 axes (shoulder, elbow, wrist, gripper) on 2 buses"), "{stdout}");
    for section in
        ["== bus sim0", "== bus sim1", "== axis shoulder", "== axis elbow", "== axis wrist", "== axis gripper"]
    {
        assert!(stdout.contains(section), "{section}: {stdout}");
    }
    let verify = stdout.lines().find(|l| l.starts_with("verify:")).unwrap();
    assert!(verify.starts_with("verify: OK") && verify.contains("byte for byte"), "{verify}");
    let lines = std::fs::read_to_string(&candump).unwrap();
    for bus in ["sim0", "sim1"] {
        let n = lines.lines().filter(|l| l.split(' ').nth(1) == Some(bus)).count();
        assert!(n > 1000, "{bus}: {n} lines");
    }
    assert!(lines.lines().all(|l| matches!(l.split(' ').nth(1), Some("sim0" | "sim1"))));
    let _ = std::fs::remove_dir_all(&dir);
}
