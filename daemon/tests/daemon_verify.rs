//! A recording made by the real `tandemd` (embedded emulator, on the simulated clock of
//! config/sim.toml and on the real-time clock) replays with `tandem-replay --verify` to the end,
//! shutdown included: moves, one with its own velocity
//! limit, a mode change, a stop in motion, a disable and an enable, then SIGTERM. Every command
//! is in `/commands`, so the replay takes the same decisions.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod ctl_bin;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use nix::sys::signal::{Signal, kill};
use nix::unistd::Pid;
use tandem_daemon::config::EMBEDDED_SIM_TOML;
use tandem_daemon::recording;

fn ctl(socket: &Path, args: &[&str]) -> (i32, String) {
    let out = Command::new(ctl_bin::tandemctl()).arg("--socket").arg(socket).args(args).output().unwrap();
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    (out.status.code().unwrap_or(-1), text)
}

fn wait_state(socket: &Path, state: &str) {
    let log = socket.with_file_name("tandemd.log");
    let t0 = Instant::now();
    loop {
        let (_, s) = ctl(socket, &["--json", "status"]);
        if s.contains(&format!("\"axis_state\": \"{state}\"")) {
            return;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(60),
            "axis never {state}: {s}; tandemd said: {}",
            std::fs::read_to_string(&log).unwrap_or_default()
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// config/sim.toml's clock: the recording is on simulated time and verifies byte for byte.
#[test]
fn a_tandemd_recording_verifies_through_its_shutdown() {
    verify_run("simulated", "", "byte for byte");
}

/// On CLOCK_MONOTONIC the recording verifies field by field (times cannot agree). A host stall
/// long enough to fault the axis (`control_stalled`) cannot happen again in the replay, which
/// runs on its own clock, so the stall limit is out of the way here; tests/tests/stall.rs has it.
#[test]
fn a_realtime_tandemd_recording_verifies_through_its_shutdown() {
    verify_run("realtime", "stall_limit_ms = 5000\n", "field by field");
}

fn verify_run(clock: &str, supervision: &str, exactness: &str) {
    let dir = std::env::temp_dir().join(format!("tandem-daemon-verify-{clock}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let socket = dir.join("tandemd.sock");
    let text = EMBEDDED_SIM_TOML
        .replace("socket = \"/tmp/tandem/tandemd.sock\"", &format!("socket = \"{}\"", socket.display()))
        .replace("recording_dir = \"/tmp/tandem/recordings\"", &format!("recording_dir = \"{}\"", dir.display()))
        .replace("clock = \"simulated\"", &format!("clock = \"{clock}\""))
        .replace("[supervision]\n", &format!("[supervision]\n{supervision}"));
    // SCHED_FIFO as tandemd runs on a robot (refused without root: tandemd warns and goes on),
    // so the rest of a busy test machine does not make the axis fault.
    let text = format!("{text}\n[realtime]\npriority = 50\n");
    let cfg = dir.join("sim.toml");
    std::fs::write(&cfg, text).unwrap();
    let mut child = Command::new(env!("CARGO_BIN_EXE_tandemd"))
        .arg("--config")
        .arg(&cfg)
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(dir.join("tandemd.log")).unwrap())
        .spawn()
        .unwrap();
    let t0 = Instant::now();
    while !socket.exists() {
        assert!(t0.elapsed() < Duration::from_secs(60), "tandemd did not open its socket");
        std::thread::sleep(Duration::from_millis(10));
    }
    wait_state(&socket, "enabled");

    // The commands reach the control thread whatever it does with them (on a loaded machine a
    // late wake-up can fault the axis; the recording shows it, and replay must agree), so the
    // script does not wait for arrival, and what it checks is the recording.
    let script: [(&[&str], u64); 10] = [
        (&["move", "20deg", "--no-wait"], 1200),
        (&["mode", "preload"], 400),
        (&["move", "8deg", "--no-wait"], 1200),
        (&["mode", "preload_bias"], 400),
        (&["move", "25deg", "--velocity", "60deg", "--no-wait"], 800),
        (&["move", "40deg", "--no-wait"], 300),
        (&["stop"], 400),
        (&["disable"], 800),
        (&["enable"], 800),
        (&["move", "5deg", "--no-wait"], 800),
    ];
    for (args, ms) in script {
        let (code, out) = ctl(&socket, args);
        eprintln!("tandemctl {args:?}: exit {code}: {}", out.trim());
        if code != 0 && out.contains("axis is faulted") {
            // A fault (a late wake-up on a loaded machine can trip the following-error limit)
            // is part of the run like any other: reset, and carry on with the script.
            let (code, out) = ctl(&socket, &["reset"]);
            eprintln!("tandemctl reset: exit {code}: {}", out.trim());
            wait_state(&socket, "enabled");
            let (code, out) = ctl(&socket, args);
            eprintln!("tandemctl {args:?} again: exit {code}: {}", out.trim());
        }
        std::thread::sleep(Duration::from_millis(ms));
    }

    // Straight from this process: a refused move, an unknown command and a status query. The
    // first two must be in the request log with this process's credentials, the third not.
    let mut client = tandem_proto::Client::connect(&socket).unwrap();
    let far = client.request(&serde_json::json!({"cmd": "move", "position": 400, "unit": "deg"})).unwrap();
    assert_eq!(far["ok"], false, "{far}");
    let bogus = client.request(&serde_json::json!({"cmd": "bogus"})).unwrap();
    assert_eq!(bogus["ok"], false, "{bogus}");
    assert_eq!(client.request(&serde_json::json!({"cmd": "status"})).unwrap()["ok"], true);
    drop(client);

    kill(Pid::from_raw(child.id() as i32), Signal::SIGTERM).unwrap();
    let t1 = Instant::now();
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        assert!(t1.elapsed() < Duration::from_secs(60), "tandemd did not stop");
        std::thread::sleep(Duration::from_millis(10));
    };
    assert!(status.success(), "tandemd exit status {status}");

    let files: Vec<PathBuf> = {
        let mut v: Vec<PathBuf> = std::fs::read_dir(&dir)
            .unwrap()
            .map(|e| e.unwrap().path())
            .filter(|p| p.extension().is_some_and(|x| x == "mcap"))
            .collect();
        v.sort();
        v
    };
    assert_eq!(files.len(), 1, "one segment: {files:?}");
    let rec = recording::read(&files[0]).unwrap();
    assert_eq!(rec.metadata["clock"], if clock == "simulated" { "simulated" } else { "monotonic" });
    let commands: Vec<String> = rec
        .messages
        .iter()
        .filter(|m| m.topic == "/commands")
        .map(|m| serde_json::from_slice::<serde_json::Value>(&m.data).unwrap()["command"].as_str().unwrap().to_owned())
        .collect();
    for want in ["move", "set_mode", "stop", "disable", "enable"] {
        assert!(commands.iter().any(|c| c == want), "no {want} in {commands:?}");
    }
    // The shutdown's own disable comes last (after its stop, if the axis was running).
    assert_eq!(commands.last().map(String::as_str), Some("disable"), "{commands:?}");

    // The request log: who asked for what (`/api/requests`).
    let requests: Vec<serde_json::Value> = rec
        .messages
        .iter()
        .filter(|m| m.topic == "/api/requests")
        .map(|m| serde_json::from_slice(&m.data).unwrap())
        .collect();
    let uid = nix::unistd::geteuid().as_raw();
    let ok_cmds: Vec<String> = requests
        .iter()
        .filter(|r| r["reply"] == "ok")
        .map(|r| serde_json::from_str::<serde_json::Value>(r["request"].as_str().unwrap()).unwrap()["cmd"].to_string())
        .collect();
    for want in ["\"move\"", "\"set_mode\"", "\"stop\"", "\"disable\"", "\"enable\""] {
        assert!(ok_cmds.iter().any(|c| c == want), "no {want} in the request log: {ok_cmds:?}");
    }
    assert!(requests.iter().all(|r| r["uid"] == uid && r["pid"].is_i64()), "{requests:?}");
    assert!(!requests.iter().any(|r| r["request"].as_str().unwrap().contains("\"status\"")), "status is not logged");
    let mine: Vec<&serde_json::Value> = requests.iter().filter(|r| r["pid"] == i64::from(std::process::id())).collect();
    assert_eq!(mine.len(), 2, "the refused move and the unknown cmd: {mine:?}");
    assert_eq!(mine[0]["reply"], far["error"]["code"], "{mine:?}");
    assert_eq!(mine[1]["reply"], "unknown_cmd", "{mine:?}");
    assert!(mine[1]["message"].as_str().unwrap().contains("bogus"), "{mine:?}");
    eprintln!(
        "request log: {} requests, {} accepted; refused: {} / {}",
        requests.len(),
        ok_cmds.len(),
        mine[0]["reply"],
        mine[1]["reply"]
    );

    let out =
        Command::new(env!("CARGO_BIN_EXE_tandem-replay")).arg(&files[0]).arg("--verify").arg("-q").output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    eprintln!("{stdout}{}", String::from_utf8_lossy(&out.stderr));
    assert_eq!(out.status.code(), Some(0), "verify failed");
    assert!(stdout.starts_with("verify: OK"), "{stdout}");
    assert!(stdout.contains(exactness), "{clock}: verified {exactness}: {stdout}");
    std::fs::remove_dir_all(&dir).ok();
}
