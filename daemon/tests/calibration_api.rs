//! The daemon's calibration job, as a user runs it: `tandemd` on the embedded emulator (real
//! time), `tandemctl calibrate` with a small grid, progress on stderr, the file written and put
//! in force; a second job cancelled midway leaves the first table in force and the axis
//! enabled, within its limits and movable; bad files are refused and change nothing.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod api_common;
mod ctl_bin;

use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

use api_common::Daemon;
use serde_json::Value;
use tandem_daemon::calibration::file::CalibrationFile;

/// tandemd on the embedded emulator with its own socket and no recording. The machine that
/// runs the tests is shared: without SCHED_FIFO the control thread was seen starved for 66-445 ms
/// (load 8 on 2 cores), and the drives rightly stopped on the daemon's late heartbeat. Where
/// SCHED_FIFO is not permitted the daemon runs without it.
fn start() -> Daemon {
    start_named("calibration-api")
}

/// The same, under its own name (its own socket and directory): the tests run side by side.
fn start_named(name: &str) -> Daemon {
    Daemon::start(name, "[realtime]\npriority = 50")
}

/// Exit code, stdout, stderr.
fn ctl(socket: &Path, args: &[&str]) -> (i32, String, String) {
    let out = Command::new(ctl_bin::tandemctl()).arg("--socket").arg(socket).args(args).output().unwrap();
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

fn json(socket: &Path, args: &[&str]) -> Value {
    let mut a = vec!["--json"];
    a.extend_from_slice(args);
    let (code, out, err) = ctl(socket, &a);
    assert_eq!(code, 0, "tandemctl {args:?}: {out} {err}");
    serde_json::from_str(&out).unwrap_or_else(|e| panic!("{e}: {out}"))
}

fn wait_for(what: &str, timeout_s: u64, mut f: impl FnMut() -> bool) {
    let t0 = Instant::now();
    while !f() {
        // A guard against hanging, not a figure: the simulated clock slows down under load.
        assert!(t0.elapsed() < Duration::from_secs(timeout_s * 6), "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// A small table job with the gains in force (`--no-tune`: the tuning has its own test).
const SMALL: &[&str] = &[
    "calibrate",
    "--no-tune",
    "--grid",
    "10:40:10",
    "--eps-candidates",
    "0.75",
    "--repeats",
    "2",
    "--mlp-iterations",
    "2000",
];

#[test]
fn calibrate_cancel_and_refuse_bad_files_over_the_socket() {
    let d = start();
    let s = d.socket.as_path();
    wait_for("the axis enabled", 10, || json(s, &["status"])["axis_state"] == "enabled");
    let (code, help, _) = ctl(s, &["calibrate", "--help"]);
    assert_eq!(code, 0);
    assert!(help.contains("--golden") && help.contains("Ctrl-C cancels"), "{help}");
    let (code, _, e) = ctl(s, &["calibrate", "--grid", "5:90"]);
    assert_eq!(code, 2, "a usage error: {e}");
    assert!(e.contains("--grid") && e.trim_end().lines().count() == 1, "{e}");
    let (code, _, e) = ctl(s, &["calibrate", "--grid", "50:120:10"]);
    assert_eq!(code, 1, "refused by the daemon: {e}");
    assert!(e.contains("out_of_range") && e.contains("outside the axis limits"), "{e}");
    let before = json(s, &["calibration", "status"]);
    assert_eq!(before["state"], "idle");
    assert_eq!(before["in_force"]["origin"], "none");

    // 1. A small calibration, to the end: progress while it runs, then the file, in force.
    let out = d.dir.join("cal.toml");
    let mut args = SMALL.to_vec();
    let out_s = out.display().to_string();
    args.extend_from_slice(&["--out", &out_s]);
    let t0 = Instant::now();
    let (code, stdout, stderr) = ctl(s, &args);
    let wall = t0.elapsed();
    assert_eq!(code, 0, "{stdout} {stderr} {}", json(s, &["status"]));
    assert!(stderr.contains("positionings") && stderr.contains("left"), "progress and ETA on stderr: {stderr}");
    assert!(stdout.contains("done: 8 positionings") && stdout.contains(&out_s), "{stdout}");
    eprintln!("calibration of 4 points x 2 repeats: {wall:?} wall\n{stderr}{stdout}");
    let file = CalibrationFile::read(&out).unwrap();
    assert_eq!(file.axis, "joint1");
    assert_eq!(file.points.len(), 4);
    assert_eq!(file.search.positionings, 8);
    assert!(file.spline.is_some() && file.mlp.is_some());
    let st = json(s, &["calibration", "status"]);
    assert_eq!(st["state"], "done");
    assert_eq!((st["positionings_done"].as_u64(), st["positionings_total"].as_u64()), (Some(8), Some(8)));
    assert_eq!(st["in_force"]["origin"], "job");
    assert_eq!(st["in_force"]["job"], 1);
    assert_eq!(st["in_force"]["file"], out_s.as_str());
    assert_eq!(st["in_force"]["model"], "spline");
    // The axis is back in its configured mode and still takes moves.
    wait_for("the mode restored", 5, || json(s, &["status"])["mode"] == "preload_bias");
    let (code, o, e) = ctl(s, &["move", "25deg"]);
    assert_eq!(code, 0, "{o} {e}");

    // 2. A longer job, cancelled midway: the table of job 1 stays in force.
    let out2 = d.dir.join("cal2.toml");
    let out2_s = out2.display().to_string();
    let (code, o, e) = ctl(
        s,
        &[
            "calibrate",
            "--no-tune",
            "--grid",
            "10:80:10",
            "--eps-candidates",
            "0.75,1.0",
            "--repeats",
            "3",
            "--out",
            &out2_s,
            "--no-wait",
        ],
    );
    assert_eq!(code, 0, "{o} {e}");
    assert!(o.contains("job 2 started (tuning: no): 8 points, 48 positionings"), "{o}");
    let (code, _, e) = ctl(s, &["calibrate", "--out", &out2_s, "--no-wait"]);
    assert_eq!(code, 1, "a second job is refused while one runs");
    assert!(e.contains("bad_state") && e.contains("calibration job 2 is running"), "{e}");
    wait_for("2 positionings", 10, || json(s, &["calibration", "status"])["positionings_done"].as_u64() >= Some(2));
    let running = json(s, &["calibration", "status"]);
    assert_eq!(running["state"], "running");
    assert!(running["eta_s"].as_f64().is_some_and(|t| t > 0.0), "an ETA while running: {running}");
    assert_eq!(json(s, &["status"])["mode"], "preload", "the job runs in preload mode");
    let (code, _, e) = ctl(s, &["move", "20deg", "--no-wait"]);
    assert_eq!(code, 1, "moves are refused while the job moves the axis");
    assert!(e.contains("bad_state"), "{e}");
    let (code, o, e) = ctl(s, &["calibration", "cancel"]);
    assert_eq!(code, 0, "{o} {e}");
    wait_for("the job cancelled", 5, || json(s, &["calibration", "status"])["state"] == "cancelled");
    let st = json(s, &["calibration", "status"]);
    assert!(st["positionings_done"].as_u64().unwrap() < 48);
    assert!(st["error"].as_str().unwrap().contains("previous calibration stays in force"), "{st}");
    assert_eq!(st["in_force"]["job"], 1, "job 1's table stays in force: {st}");
    assert_eq!(st["in_force"]["file"], out_s.as_str());
    assert!(!out2.exists(), "a cancelled job writes no file");
    // Safe: enabled, no fault, within the limits, back in preload_bias, and it still moves.
    wait_for("the mode restored", 5, || json(s, &["status"])["mode"] == "preload_bias");
    let status = json(s, &["status"]);
    assert_eq!(status["axis_state"], "enabled", "{status}");
    assert_eq!(status["last_fault"], Value::Null);
    let y = status["output_position_rad"].as_f64().unwrap().to_degrees();
    assert!((-5.0..=95.0).contains(&y), "output {y} deg within the limits");
    let (code, o, e) = ctl(s, &["move", "30deg"]);
    assert_eq!(code, 0, "{o} {e}");
    let (code, _, e) = ctl(s, &["calibration", "cancel"]);
    assert_eq!(code, 1, "nothing to cancel");
    assert!(e.contains("no calibration is running"), "{e}");

    // 3. Bad files are refused with one line naming the file; job 1's table stays.
    let good = CalibrationFile::read(&out).unwrap();
    let mut wrong_axis = good.clone();
    wrong_axis.axis = "joint7".into();
    let mut bad_eps = good.clone();
    bad_eps.points[1].eps_deg = 20.0;
    let mut non_monotone = good.clone();
    non_monotone.points.swap(1, 2);
    for (name, f, want) in [
        ("axis", &wrong_axis, "not on axis \"joint1\""),
        ("eps", &bad_eps, "out of range"),
        ("grid", &non_monotone, "not monotone"),
    ] {
        let p = d.dir.join(format!("bad-{name}.toml"));
        f.save(&p).unwrap();
        let (code, o, e) = ctl(s, &["calibration", "load", &p.display().to_string()]);
        assert_eq!(code, 1, "{name}: {o} {e}");
        assert!(e.contains("bad_file") && e.contains(want) && e.contains(&p.display().to_string()), "{name}: {e}");
        assert_eq!(e.trim_end().lines().count(), 1, "one line: {e}");
        let st = json(s, &["calibration", "status"]);
        assert_eq!(st["in_force"]["job"], 1, "{name}: the previous table stays: {st}");
    }
    let (code, _, e) = ctl(s, &["calibration", "load", "/nonexistent/cal.toml"]);
    assert_eq!(code, 1);
    assert!(e.contains("/nonexistent/cal.toml"), "{e}");

    // 4. A good file loads and is in force.
    let (code, o, e) = ctl(s, &["calibration", "load", &out_s, "--model", "mlp"]);
    assert_eq!(code, 0, "{o} {e}");
    let st = json(s, &["calibration", "status"]);
    assert_eq!((st["in_force"]["origin"].as_str(), st["in_force"]["model"].as_str()), (Some("load"), Some("mlp")));

    // SIGTERM: a clean exit (torque off, drives disabled).
    d.stop();
}

/// A calibration file the config names is read at startup, not by the config parser: a bad one
/// is still refused before anything runs, in one line naming the config and the file, exit 1.
#[test]
fn a_bad_calibration_file_is_refused_at_startup() {
    let dir = std::env::temp_dir().join(format!("tandem-cal-startup-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(dir.join("garbage.toml"), "format = ").unwrap();
    for (name, want) in [("garbage", "garbage.toml: "), ("missing", "missing.toml: ")] {
        let text = tandem_daemon::config::EMBEDDED_SIM_TOML
            .replace("in_position_counts = 3", &format!("in_position_counts = 3\ncalibration_file = \"{name}.toml\""));
        let config = dir.join(format!("{name}-axis.toml"));
        std::fs::write(&config, &text).unwrap();
        let out =
            Command::new(env!("CARGO_BIN_EXE_tandemd")).arg("--check-config").arg("-c").arg(&config).output().unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(1), "{name}: {stderr}");
        let prefix = format!("tandemd: {}: axis.calibration_file: ", config.display());
        assert!(stderr.starts_with(&prefix) && stderr.contains(want), "{name}: {stderr}");
        assert_eq!(stderr.trim_end().lines().count(), 1, "{name}: one line: {stderr}");
        assert!(out.stdout.is_empty(), "{name}: no summary: {}", String::from_utf8_lossy(&out.stdout));
    }
    std::fs::remove_dir_all(&dir).ok();
}

/// `tandemctl calibrate --tune-only` on the live axis (real time, the embedded emulator):
/// identification experiments on the bus with progress, the tuning chosen from them, the file
/// holding the tuning alone and in force; the axis enabled and movable after. A second one,
/// cancelled while it identifies, leaves the first in force and the axis safe and movable.
#[test]
fn tune_only_identifies_the_live_axis_and_puts_the_tuning_in_force() {
    let d = start_named("calibration-tune");
    let s = d.socket.as_path();
    wait_for("the axis enabled", 10, || json(s, &["status"])["axis_state"] == "enabled");
    let out = d.dir.join("tuned.toml");
    let out_s = out.display().to_string();
    let t0 = Instant::now();
    let (code, stdout, stderr) = ctl(s, &["calibrate", "--tune-only", "--tune-repeats", "2", "--out", &out_s]);
    let wall = t0.elapsed();
    assert_eq!(code, 0, "{stdout} {stderr} {}", json(s, &["calibration", "status"]));
    assert!(stderr.contains("identifying the axis"), "progress while it identifies: {stderr}");
    assert!(stdout.contains(&out_s), "{stdout}");
    let file = CalibrationFile::read(&out).unwrap();
    let tuning = file.tuning.as_ref().expect("the file holds a tuning");
    assert_eq!(file.model, "tuning");
    assert!(file.points.is_empty() && file.spline.is_none(), "a tuning alone, no table");
    assert_eq!(tuning.eps_deg.len(), 2);
    assert!(tuning.eps_deg[0] > 0.0 && tuning.eps_deg[1] < 0.0, "opposed eps: {:?}", tuning.eps_deg);
    assert!(tuning.control.contains_key("kp_nm_per_rad"), "{:?}", tuning.control);
    assert_eq!(tuning.model.actuators.len(), 2);
    assert!(tuning.experiment_s > 0.0);
    eprintln!(
        "tune-only: experiments {:.1} s on the axis, {:.1} s wall for the whole command; eps {:?}",
        tuning.experiment_s,
        wall.as_secs_f64(),
        tuning.eps_deg
    );
    let st = json(s, &["calibration", "status"]);
    assert_eq!((st["state"].as_str(), st["in_force"]["model"].as_str()), (Some("done"), Some("tuning")), "{st}");
    assert_eq!(st["in_force"]["file"], out_s.as_str());
    let status = json(s, &["status"]);
    assert_eq!(status["axis_state"], "enabled", "{status}");
    assert_eq!(status["last_fault"], Value::Null);
    let (code, o, e) = ctl(s, &["move", "30deg"]);
    assert_eq!(code, 0, "the tuned axis moves: {o} {e}");

    // Cancelled while it identifies: the first tuning stays, the axis is safe and moves.
    let out2 = d.dir.join("tuned2.toml");
    let out2_s = out2.display().to_string();
    let (code, o, e) = ctl(s, &["calibrate", "--tune-only", "--out", &out2_s, "--no-wait"]);
    assert_eq!(code, 0, "{o} {e}");
    assert!(o.contains("(tuning: only)"), "{o}");
    wait_for("identification running", 10, || json(s, &["calibration", "status"])["stage"] == "identifying");
    let (code, _, e) = ctl(s, &["move", "20deg", "--no-wait"]);
    assert_eq!(code, 1, "moves are refused while it identifies: {e}");
    let (code, o, e) = ctl(s, &["calibration", "cancel"]);
    assert_eq!(code, 0, "{o} {e}");
    wait_for("the tuning cancelled", 10, || json(s, &["calibration", "status"])["state"] == "cancelled");
    let st = json(s, &["calibration", "status"]);
    assert_eq!(st["in_force"]["file"], out_s.as_str(), "the first tuning stays in force: {st}");
    assert!(!out2.exists(), "a cancelled tuning writes no file");
    wait_for("the axis back at rest", 10, || {
        let st = json(s, &["status"]);
        st["axis_state"] == "enabled" && st["accepts_moves"] == true
    });
    let status = json(s, &["status"]);
    assert_eq!(status["last_fault"], Value::Null, "{status}");
    let y = status["output_position_rad"].as_f64().unwrap().to_degrees();
    assert!((-5.0..=95.0).contains(&y), "output {y} deg within the limits");
    let (code, o, e) = ctl(s, &["move", "40deg"]);
    assert_eq!(code, 0, "{o} {e}");
    d.stop();
}
