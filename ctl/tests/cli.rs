//! `tandemctl` without a daemon: usage errors (exit 2, one line), a missing socket (exit 3),
//! help and completions. The tests against a running `tandemd` are in daemon/tests/ (they need
//! both binaries; see daemon/tests/ctl_bin).

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::process::Command;

fn ctl(args: &[&str]) -> (i32, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_tandemctl")).args(args).output().unwrap();
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn usage_errors_exit_2_before_connecting() {
    let absent = std::env::temp_dir().join(format!("tandemctl-cli-{}.sock", std::process::id()));
    let socket = absent.display().to_string();
    for args in [
        &["move", "30"][..],
        &["move", "30 grad"][..],
        &["evaluate", "--range", "90:5"][..],
        &["evaluate", "--plot", "x.png"][..],
        &["calibrate", "--grid", "1:2"][..],
        &["frobnicate"][..],
    ] {
        let mut a = vec!["--socket", &socket];
        a.extend_from_slice(args);
        let (code, _, err) = ctl(&a);
        assert_eq!(code, 2, "{args:?}: {err}");
    }
    let (_, _, err) = ctl(&["--socket", &socket, "evaluate", "--plot", "x.png"]);
    assert!(err.contains("tandem-calibrate plot-evaluation"), "{err}");
}

#[test]
fn a_missing_daemon_is_exit_3_with_a_hint() {
    let absent = std::env::temp_dir().join(format!("tandemctl-cli-absent-{}.sock", std::process::id()));
    let (code, _, err) = ctl(&["--socket", &absent.display().to_string(), "status"]);
    assert_eq!(code, 3, "{err}");
    assert!(err.contains("is tandemd running?"), "{err}");
    assert_eq!(err.lines().count(), 1, "{err}");
}

#[test]
fn help_and_completions() {
    let (code, out, _) = ctl(&["--help"]);
    assert_eq!(code, 0);
    assert!(out.contains("Exit codes") && out.contains(tandem_proto::DEFAULT_SOCKET_PATH), "{out}");
    let (code, out, _) = ctl(&["completions", "bash"]);
    assert_eq!(code, 0);
    assert!(out.contains("tandemctl"), "{out}");
}
