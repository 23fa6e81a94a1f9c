//! tandemd as systemd runs it: `NOTIFY_SOCKET` and `WATCHDOG_USEC` (READY=1 once the drives are
//! up, then WATCHDOG=1 pings), socket activation (`LISTEN_FDS`, the listener on fd 3), SIGHUP
//! reload, and the unit files under `systemd-analyze verify` where systemd is installed.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod api_common;
mod skip;

use std::os::fd::OwnedFd;
use std::os::unix::net::{UnixDatagram, UnixListener};
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use api_common::{Daemon, wait_state};
use nix::sys::signal::{Signal, kill};
use nix::unistd::Pid;
use tandem_proto::Client;

fn recv(sock: &UnixDatagram) -> Option<String> {
    let mut buf = [0u8; 4096];
    sock.recv(&mut buf).ok().map(|n| String::from_utf8_lossy(&buf[..n]).into_owned())
}

#[test]
fn notify_ready_then_watchdog_pings_then_stopping() {
    let notify_path = std::env::temp_dir().join(format!("tandem-notify-{}.sock", std::process::id()));
    let _ = std::fs::remove_file(&notify_path);
    let notify = UnixDatagram::bind(&notify_path).unwrap();
    notify.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    let d = Daemon::start_with("systemd-notify", "", |c| {
        c.env("NOTIFY_SOCKET", &notify_path).env("WATCHDOG_USEC", "300000")
    });
    let t0 = Instant::now();
    let mut before_ready = Vec::new();
    loop {
        let m = recv(&notify).expect("no READY=1 within 10 s");
        if m.lines().any(|l| l == "READY=1") {
            break;
        }
        before_ready.push(m);
    }
    let ready_after = t0.elapsed();
    // READY means the drives are up: the axis is enabled right away.
    let mut c = d.client();
    assert_eq!(c.status().unwrap()["axis_state"], "enabled");
    // 300 ms watchdog: a ping every 100 ms while the control thread cycles. How many come in
    // a second of wall time is the machine's (a loaded one delays the pinging thread): the
    // count is printed; that they keep coming while the axis runs is checked.
    notify.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    let t1 = Instant::now();
    let mut pings = 0;
    while t1.elapsed() < Duration::from_secs(1) || pings < 3 {
        if recv(&notify).expect("watchdog pings stopped").lines().any(|l| l == "WATCHDOG=1") {
            pings += 1;
        }
    }
    eprintln!(
        "READY=1 after {ready_after:?}; {pings} WATCHDOG=1 in {:?} (a figure, not asserted); before READY: {before_ready:?}",
        t1.elapsed()
    );
    kill(Pid::from_raw(d.child.id() as i32), Signal::SIGTERM).unwrap();
    let mut stopping = false;
    while let Some(m) = recv(&notify) {
        stopping |= m.lines().any(|l| l == "STOPPING=1");
        if stopping {
            break;
        }
    }
    assert!(stopping, "no STOPPING=1 after SIGTERM");
    d.stop();
    let _ = std::fs::remove_file(&notify_path);
}

#[test]
fn socket_activated_start_uses_the_passed_listener() {
    let (dir, config_socket, cfg) = api_common::prepare("systemd-activation", "");
    let activated = dir.join("activated.sock");
    let listener = UnixListener::bind(&activated).unwrap();
    // What systemd does: the listener on fd 3, LISTEN_FDS=1 and LISTEN_PID = the daemon's pid.
    // `sh` moves stdin to fd 3 and execs, so its pid ($$) is tandemd's.
    let mut child = Command::new("sh")
        .arg("-c")
        .arg("exec 3<&0 0</dev/null; export LISTEN_FDS=1 LISTEN_PID=$$; exec \"$0\" \"$@\"")
        .arg(env!("CARGO_BIN_EXE_tandemd"))
        .arg("--config")
        .arg(&cfg)
        .stdin(Stdio::from(OwnedFd::from(listener)))
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(dir.join("tandemd.log")).unwrap())
        .spawn()
        .unwrap();
    let t0 = Instant::now();
    let mut c = loop {
        if let Ok(mut c) = Client::connect(&activated)
            && c.status().is_ok()
        {
            break c;
        }
        assert!(t0.elapsed() < Duration::from_secs(10), "no answer on the activated socket");
        std::thread::sleep(Duration::from_millis(20));
    };
    wait_state(&mut c, "enabled");
    c.move_to(15f64.to_radians()).unwrap();
    assert!(!config_socket.exists(), "tandemd bound its own socket despite LISTEN_FDS");
    drop(c);
    kill(Pid::from_raw(child.id() as i32), Signal::SIGTERM).unwrap();
    let status = child.wait().unwrap();
    assert!(status.success(), "{status}");
    assert!(activated.exists(), "the service manager's socket file is not tandemd's to remove");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn sighup_reports_changes_refuses_unsafe_ones_and_keeps_running() {
    let d = Daemon::start("systemd-sighup", "");
    let mut c = d.client();
    wait_state(&mut c, "enabled");
    let text = std::fs::read_to_string(&d.config).unwrap();
    let changed = text
        .replace("kp_nm_per_rad = 150.0", "kp_nm_per_rad = 160.0")
        .replace("heartbeat_ms = 50", "heartbeat_ms = 60");
    assert_ne!(changed, text);
    std::fs::write(&d.config, changed).unwrap();
    kill(Pid::from_raw(d.child.id() as i32), Signal::SIGHUP).unwrap();
    let t0 = Instant::now();
    while !d.log_text().contains("SIGHUP: applied") {
        assert!(t0.elapsed() < Duration::from_secs(60), "no reload report: {}", d.log_text());
        std::thread::sleep(Duration::from_millis(20));
    }
    let log = d.log_text();
    assert!(log.contains("applied control.kp_nm_per_rad: 150.0 -> 160.0"), "{log}");
    assert!(log.contains("refused daemon.heartbeat_ms: 50 -> 60"), "{log}");
    // The revert is a change against the config in force, not against the startup file (which
    // found "no changes" and left kp at 160). The refused key was never applied, so it is no
    // change now.
    std::fs::write(&d.config, &text).unwrap();
    kill(Pid::from_raw(d.child.id() as i32), Signal::SIGHUP).unwrap();
    let t0 = Instant::now();
    while !d.log_text().contains("applied control.kp_nm_per_rad: 160.0 -> 150.0") {
        assert!(t0.elapsed() < Duration::from_secs(60), "the revert was not applied: {}", d.log_text());
        std::thread::sleep(Duration::from_millis(20));
    }
    let log = d.log_text();
    assert_eq!(log.matches("refused daemon.heartbeat_ms").count(), 1, "{log}");
    // A broken file is refused whole.
    std::fs::write(&d.config, "[daemon\n").unwrap();
    kill(Pid::from_raw(d.child.id() as i32), Signal::SIGHUP).unwrap();
    let t0 = Instant::now();
    while !d.log_text().contains("keeping the running config") {
        assert!(t0.elapsed() < Duration::from_secs(60), "{}", d.log_text());
        std::thread::sleep(Duration::from_millis(20));
    }
    assert!(!d.log_text().contains('\x1b'), "colour codes in a log that is not a terminal");
    assert_eq!(c.status().unwrap()["axis_state"], "enabled");
    d.stop();
}

#[test]
fn unit_files_pass_systemd_analyze_verify() {
    let units = Path::new(env!("CARGO_MANIFEST_DIR")).join("../systemd");
    match Command::new("systemd-analyze").arg("--version").output() {
        Ok(_) => {}
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            return skip::skip_or_fail(
                "unit_files_pass_systemd_analyze_verify",
                "systemd-analyze is not installed (Debian: systemd; scripts/check installs it as root)",
            );
        }
        Err(e) => panic!("cannot run systemd-analyze: {e}"),
    }
    // verify checks that ExecStart exists: point it at the binary just built.
    let dir = std::env::temp_dir().join(format!("tandem-units-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    for name in ["tandemd.service", "tandemd.socket"] {
        let text = std::fs::read_to_string(units.join(name)).unwrap();
        let text = text.replace("/usr/local/bin/tandemd", env!("CARGO_BIN_EXE_tandemd"));
        std::fs::write(dir.join(name), text).unwrap();
    }
    let out = Command::new("systemd-analyze")
        .arg("verify")
        .arg(dir.join("tandemd.service"))
        .arg(dir.join("tandemd.socket"))
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    // Only complaints about our own units count (the host's other units are not ours).
    let ours: Vec<&str> = stderr.lines().filter(|l| l.contains("tandemd")).collect();
    assert!(out.status.success() && ours.is_empty(), "systemd-analyze verify: {stderr}");
    let out = Command::new("systemd-analyze")
        .args(["security", "--offline=yes", "--threshold=20"])
        .arg(dir.join("tandemd.service"))
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    let line = text.lines().find(|l| l.contains("Overall exposure level")).unwrap_or("").to_owned();
    eprintln!("{line}");
    let score: f64 =
        line.split(": ").nth(1).and_then(|r| r.split_whitespace().next()).and_then(|s| s.parse().ok()).unwrap_or(10.0);
    assert!(score <= 2.0, "exposure {score}: {line}");
    let _ = std::fs::remove_dir_all(&dir);
}
