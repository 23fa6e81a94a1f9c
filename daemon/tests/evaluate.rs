//! `tandemctl evaluate` as a user runs it: the real `tandemd` on the embedded emulator (on the
//! simulated clock of config/sim.toml, so the figures do not depend on the machine's load; the
//! settle window is the axis's time), random targets approached alternately from below and above, the error on the output
//! encoder, its statistics and histogram; bad ranges refused with one line; Ctrl-C stops the
//! axis and prints what it has.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod api_common;
mod ctl_bin;

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use api_common::Daemon;
use nix::sys::signal::{Signal, kill};
use nix::unistd::Pid;
use serde_json::Value;

/// The machine that runs the tests is shared: SCHED_FIFO keeps the control thread on time
/// (as calibration_api.rs; without permission the daemon runs without it).
const REALTIME: &str = "[realtime]\npriority = 50\n";

fn ctl(socket: &Path, args: &[&str]) -> (i32, String, String) {
    let out = Command::new(ctl_bin::tandemctl()).arg("--socket").arg(socket).args(args).output().unwrap();
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn evaluate_reports_the_error_statistics_refuses_bad_ranges_and_stops_on_ctrl_c() {
    // On the convenient devices, as this test was written: on the default out_of_box ones one
    // of its six positionings rests on its last count until 2.012 s of the 2 s window. Both
    // plants leave about 6 % of positionings unsettled after 2 s (5 of 80 each, 4 seeds x 20
    // targets, stepped; session 6's note), which is issue 14's settling work.
    let d = Daemon::start_plant("evaluate", REALTIME, true, |c| c);
    let s = d.socket.as_path();
    d.wait_state("enabled");

    let (code, help, _) = ctl(s, &["evaluate", "--help"]);
    assert_eq!(code, 0);
    for word in [
        "--targets",
        "--seed",
        "--range",
        "--approach-deg",
        "--settle-s",
        "plot-evaluation",
        "output encoder",
        "Ctrl-C",
    ] {
        assert!(help.contains(word), "--help names {word}: {help}");
    }
    // Refused with one line each, before any move.
    for (args, needle) in [
        (&["evaluate", "--range", "90:5"][..], "--range"),
        (&["evaluate", "--range", "abc"][..], "--range"),
        (&["evaluate", "--approach-deg=-1"][..], "--approach-deg"),
        (&["evaluate", "--targets", "0"][..], "--targets"),
        // 5..94 with a 3 deg approach needs 97 deg; the axis stops at 95.
        (&["evaluate", "--range", "5:94"][..], "limits are -5 to 95 deg"),
    ] {
        let (code, out, err) = ctl(s, args);
        assert_eq!(code, 2, "{args:?}: {out} {err}");
        assert!(err.contains(needle), "{args:?}: {err}");
        assert_eq!(
            err.trim_end().lines().filter(|l| l.starts_with("error") || l.starts_with("tandemctl")).count(),
            1,
            "{err}"
        );
    }
    let mut c = d.client();
    let before = c.status().unwrap();
    assert_eq!(before["axis_state"], "enabled");

    // Six targets, JSON.
    let t0 = Instant::now();
    let (code, out, err) =
        ctl(s, &["--json", "evaluate", "--targets", "6", "--seed", "3", "--range", "10:60", "--settle-s", "2"]);
    let wall = t0.elapsed();
    assert_eq!(code, 0, "{out} {err}");
    let v: Value = serde_json::from_str(&out).unwrap_or_else(|e| panic!("{e}: {out}"));
    eprintln!("evaluate, 6 targets: {wall:?} wall\n{err}{}", serde_json::to_string_pretty(&v["stats"]).unwrap());
    assert_eq!(v["measured_on"], "output_encoder");
    assert_eq!(v["complete"], true);
    assert_eq!(v["mode"], "preload_bias");
    let p = v["positionings"].as_array().unwrap();
    assert_eq!(p.len(), 6);
    let f = |o: &Value, k: &str| o[k].as_f64().unwrap();
    for (k, o) in p.iter().enumerate() {
        let (start, target) = (f(o, "start_deg"), f(o, "target_deg"));
        assert!((10.0..=60.0).contains(&target), "{o}");
        // Alternately from 3 deg below and 3 deg above, as tandem-calibrate evaluate.
        let want = if k % 2 == 0 { target - 3.0 } else { target + 3.0 };
        assert!((start - want).abs() < 1e-9, "{o}");
    }
    // The statistics are those of the listed errors.
    let e: Vec<f64> = p.iter().map(|o| f(o, "error_deg")).collect();
    let mean = e.iter().sum::<f64>() / 6.0;
    let var = e.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / 5.0;
    let st = &v["stats"];
    assert_eq!(st["n"], 6);
    assert!((f(st, "mean_deg") - mean).abs() < 1e-12);
    assert!((f(st, "var_deg2") - var).abs() < 1e-15);
    assert!((f(st, "sd_deg") - var.sqrt()).abs() < 1e-12);
    assert!((f(st, "max_abs_deg") - e.iter().fold(0.0f64, |m, x| m.max(x.abs()))).abs() < 1e-12);
    // preload_bias ends close to each target inside the 2 s window: within 10 counts, against
    // about 36 (0.1 deg) for `preload` without the bias (tests/tests/safety.rs). Whether it got
    // into the 3-count band in time is reported, not asserted: config/sim.toml's untuned law
    // settles p50 1.12 s, p95 2.15 s from the profile's end (docs/tuning.md, baseline), so a 2 s window
    // leaves some out (one run rested at +3.2 counts after 2.01 s). What must hold is the
    // report: a settled positioning settled within the window, an unsettled one is counted.
    for o in p {
        assert!(f(o, "error_counts").abs() <= 10.0, "{o}");
        let settled = o["settled"].as_bool().unwrap();
        assert_eq!(settled, f(o, "settle_s") < 2.0, "{o}");
    }
    let unsettled = p.iter().filter(|o| o["settled"] == false).count();
    assert_eq!(st["unsettled"], unsettled, "{st}");
    // Progress with the time left on stderr.
    assert!(err.contains("[6/6]") && err.contains("left"), "{err}");

    // The histogram as a PNG: tandemctl links no plotting library, so `--plot` points to
    // tandem-calibrate plot-evaluation, which draws it from the JSON report.
    let png = d.dir.join("hist.png");
    let png_s = png.display().to_string();
    let (code, _, err) = ctl(s, &["evaluate", "--targets", "2", "--plot", &png_s]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("tandem-calibrate plot-evaluation"), "{err}");
    let report = d.dir.join("eval.json");
    std::fs::write(&report, &out).unwrap();
    let plot = Command::new(env!("CARGO_BIN_EXE_tandem-calibrate"))
        .arg("plot-evaluation")
        .arg(&report)
        .arg("--out")
        .arg(&png)
        .output()
        .unwrap();
    assert!(plot.status.success(), "{}", String::from_utf8_lossy(&plot.stderr));
    let bytes = std::fs::read(&png).unwrap();
    assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");

    // Text, with the histogram.
    let (code, out, err) = ctl(s, &["evaluate", "--targets", "2", "--settle-s", "1.5"]);
    assert_eq!(code, 0, "{out} {err}");
    eprintln!("{out}");
    assert!(out.contains("2 of 2 positionings") && out.contains("variance") && out.contains("output encoder"), "{out}");
    assert!(out.contains(" deg |"), "a histogram: {out}");

    // Ctrl-C in the middle: the axis stops, what was measured is printed, exit 130.
    let child = Command::new(ctl_bin::tandemctl())
        .arg("--socket")
        .arg(s)
        .args(["--json", "evaluate", "--targets", "50", "--settle-s", "1"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // Interrupt once the first positioning is reported done (its progress line), during the next.
    let mut child = child;
    let mut err_pipe = child.stderr.take().unwrap();
    let mut early = Vec::new();
    let t0 = Instant::now();
    while !String::from_utf8_lossy(&early).contains("[1/50]") {
        assert!(t0.elapsed() < Duration::from_secs(60), "no first positioning: {}", String::from_utf8_lossy(&early));
        let mut buf = [0u8; 256];
        let n = std::io::Read::read(&mut err_pipe, &mut buf).unwrap();
        assert!(n > 0, "tandemctl closed stderr: {}", String::from_utf8_lossy(&early));
        early.extend_from_slice(&buf[..n]);
    }
    kill(Pid::from_raw(child.id() as i32), Signal::SIGINT).unwrap();
    let t_int = Instant::now();
    let mut rest = Vec::new();
    std::io::Read::read_to_end(&mut err_pipe, &mut rest).unwrap();
    let out = child.wait_with_output().unwrap();
    // How fast it stops is a figure of the machine; that it stops, what it prints and the
    // axis it leaves are what is checked.
    let stopped_in = t_int.elapsed();
    eprintln!("stopped {stopped_in:?} after Ctrl-C");
    early.extend_from_slice(&rest);
    let (stdout, stderr) = (String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&early));
    assert_eq!(out.status.code(), Some(130), "{stdout} {stderr}");
    assert!(stderr.contains("interrupted after") && stderr.contains("the axis was stopped"), "{stderr}");
    let v: Value = serde_json::from_str(&stdout).unwrap_or_else(|e| panic!("{e}: {stdout}"));
    assert_eq!(v["complete"], false);
    let n = v["positionings"].as_array().unwrap().len();
    assert!((1..50).contains(&n), "{n} positionings before Ctrl-C");
    // The axis comes to rest where the stop put it and is still enabled.
    let t0 = Instant::now();
    loop {
        let st = c.status().unwrap();
        assert_eq!(st["axis_state"], "enabled", "{st}");
        if (st["setpoint_rad"].as_f64().unwrap() - st["target_position_rad"].as_f64().unwrap()).abs() < 1e-9 {
            break;
        }
        assert!(t0.elapsed() < Duration::from_secs(30), "the stop never came to rest: {st}");
        std::thread::sleep(Duration::from_millis(20));
    }
    d.stop();
}
