//! Access over the socket: a uid that `[api]` does not list is refused, and a read-only uid can
//! read but cannot move the axis. Runs `tandemctl` as other users through `setpriv`, creating
//! them with `useradd` when the test runs as root; elsewhere it says why it skips, and under
//! `CI=true` it fails (CI runs as root, and `.ci/run` installs `passwd` and `util-linux`).

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod api_common;
mod ctl_bin;
mod skip;

use std::os::unix::fs::PermissionsExt;
use std::path::Path;
use std::process::Command;

use api_common::{Daemon, wait_in_position, wait_state};

const GROUP: &str = "tandem-t4";
const READ_ONLY: &str = "tandem-t4-ro";
const STRANGER: &str = "tandem-t4-no";
const OUTSIDER: &str = "tandem-t4-out";

fn have(tool: &str) -> bool {
    Command::new("sh").arg("-c").arg(format!("command -v {tool}")).output().is_ok_and(|o| o.status.success())
}

/// The test's group and users. Those this run created are removed again when it ends (also on
/// a failed assertion), so the machine keeps no accounts from the tests; ones that already
/// existed (a concurrent run's) are left to their creator.
struct Users {
    created_users: Vec<&'static str>,
    created_group: bool,
}

impl Drop for Users {
    fn drop(&mut self) {
        for u in &self.created_users {
            let _ = Command::new("userdel").arg(u).status();
        }
        if self.created_group {
            let _ = Command::new("groupdel").arg(GROUP).status();
        }
    }
}

fn exists(kind: &str, name: &str) -> bool {
    Command::new("getent").args([kind, name]).output().is_ok_and(|o| o.status.success())
}

/// Creates the group and users; why not, if that is impossible.
fn users() -> Result<Users, String> {
    if !nix::unistd::geteuid().is_root() {
        return Err("creating test users needs root".into());
    }
    // useradd, groupadd, userdel, groupdel: Debian's `passwd`; setpriv: `util-linux`.
    for tool in ["useradd", "groupadd", "userdel", "groupdel", "setpriv", "getent"] {
        if !have(tool) {
            return Err(format!("{tool} is not installed"));
        }
    }
    let mut made = Users { created_users: Vec::new(), created_group: false };
    if !exists("group", GROUP) {
        // A concurrent run may have made it meanwhile; the check below decides.
        made.created_group = Command::new("groupadd").arg("--system").arg(GROUP).status().is_ok_and(|s| s.success());
    }
    for (user, in_group) in [(READ_ONLY, true), (STRANGER, true), (OUTSIDER, false)] {
        if !exists("passwd", user) {
            let mut c = Command::new("useradd");
            c.args(["--system", "--no-create-home", "--shell", "/usr/sbin/nologin"]);
            if in_group {
                c.args(["--groups", GROUP]);
            }
            if c.arg(user).status().is_ok_and(|s| s.success()) {
                made.created_users.push(user);
            }
        }
    }
    match [READ_ONLY, STRANGER, OUTSIDER].iter().find(|u| !exists("passwd", u)) {
        None => Ok(made),
        Some(u) => Err(format!("could not create the test user {u}")),
    }
}

/// Runs tandemctl as `user` (with that user's groups); returns (exit code, stdout + stderr).
fn ctl_as(user: &str, bin: &Path, socket: &Path, args: &[&str]) -> (i32, String) {
    let out = Command::new("setpriv")
        .args([&format!("--reuid={user}"), &format!("--regid={user}"), "--init-groups", "--"])
        .arg(bin)
        .arg("--socket")
        .arg(socket)
        .args(args)
        .output()
        .unwrap();
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    (out.status.code().unwrap_or(-1), text)
}

#[test]
fn strangers_are_refused_and_read_only_clients_cannot_move() {
    let _users = match users() {
        Ok(u) => u,
        Err(why) => return skip::skip_or_fail("strangers_are_refused_and_read_only_clients_cannot_move", &why),
    };
    let extra = format!("[api]\nsocket_group = \"{GROUP}\"\nread_only_users = [\"{READ_ONLY}\"]\n");
    let d = Daemon::start("api-permissions", &extra);
    // The other users need a path they can reach, and a tandemctl they can run.
    std::fs::set_permissions(&d.dir, std::fs::Permissions::from_mode(0o755)).unwrap();
    let bin = d.dir.join("tandemctl");
    std::fs::copy(ctl_bin::tandemctl(), &bin).unwrap();
    std::fs::set_permissions(&bin, std::fs::Permissions::from_mode(0o755)).unwrap();
    let mut c = d.client();
    wait_state(&mut c, "enabled");
    c.move_to(20f64.to_radians()).unwrap();
    wait_in_position(&mut c, 20f64.to_radians());

    // Read-only: status and version work, motion is forbidden (exit 5) and changes nothing.
    let (code, out) = ctl_as(READ_ONLY, &bin, &d.socket, &["--json", "status"]);
    assert_eq!(code, 0, "{out}");
    assert!(out.contains("\"axis_state\": \"enabled\""), "{out}");
    let (code, out) = ctl_as(READ_ONLY, &bin, &d.socket, &["version"]);
    assert_eq!(code, 0, "{out}");
    for args in [&["move", "40deg"][..], &["stop"], &["disable"], &["mode", "single"]] {
        let (code, out) = ctl_as(READ_ONLY, &bin, &d.socket, args);
        assert_eq!(code, 5, "{args:?}: {out}");
        assert!(out.contains("forbidden"), "{args:?}: {out}");
    }
    let s = c.status().unwrap();
    assert_eq!(s["target_position_rad"].as_f64().unwrap(), 20f64.to_radians());
    assert_eq!(s["axis_state"], "enabled");

    // In the socket's group but in no [api] list: refused by the peer-credential check.
    let (code, out) = ctl_as(STRANGER, &bin, &d.socket, &["status"]);
    assert_eq!(code, 5, "{out}");
    assert!(out.contains("forbidden") && out.contains("not allowed"), "{out}");

    // Not even in the socket's group: the file mode (0660) stops it at connect.
    let (code, out) = ctl_as(OUTSIDER, &bin, &d.socket, &["status"]);
    assert_eq!(code, 5, "{out}");
    assert!(out.contains("ermission denied"), "{out}");

    let meta = std::fs::metadata(&d.socket).unwrap();
    assert_eq!(meta.permissions().mode() & 0o777, 0o660);
    let gid = nix::unistd::Group::from_name(GROUP).unwrap().unwrap().gid.as_raw();
    assert_eq!(std::os::unix::fs::MetadataExt::gid(&meta), gid, "socket group from [api] socket_group");
    assert!(d.log_text().contains("not allowed"), "refusals are logged");
    d.stop();
}
