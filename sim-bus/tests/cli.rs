//! The `tandem-sim` binary as a user meets it: arguments, config errors, bus errors.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::PathBuf;
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

use nix::sys::signal::{Signal, kill};
use nix::unistd::Pid;

const BIN: &str = env!("CARGO_BIN_EXE_tandem-sim");

fn sim(args: &[&str]) -> Output {
    Command::new(BIN).args(args).output().unwrap()
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

/// A config file in a fresh temp dir.
fn config_file(name: &str, text: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("tandem-sim-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join(name);
    std::fs::write(&path, text).unwrap();
    path
}

fn assert_one_line_error(o: &Output) -> String {
    assert_eq!(o.status.code(), Some(1), "stdout: {}\nstderr: {}", stdout(o), stderr(o));
    let e = stderr(o);
    assert_eq!(e.lines().count(), 1, "one line on stderr: {e:?}");
    assert!(e.starts_with("tandem-sim: "), "{e:?}");
    e
}

#[test]
fn without_socketcan_or_the_interface_it_says_so_in_one_line() {
    let mut child =
        Command::new(BIN).args(["--iface", "vcan0"]).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
    let start = Instant::now();
    while child.try_wait().unwrap().is_none() && start.elapsed() < Duration::from_secs(3) {
        std::thread::sleep(Duration::from_millis(20));
    }
    if child.try_wait().unwrap().is_none() {
        // vcan0 exists here: the emulator is running. SIGTERM must stop it cleanly.
        kill(Pid::from_raw(i32::try_from(child.id()).unwrap()), Signal::SIGTERM).unwrap();
        let o = child.wait_with_output().unwrap();
        assert!(o.status.success(), "stderr: {}", stderr(&o));
        let out = stdout(&o);
        assert!(out.lines().next().unwrap().contains("nodes 1, 2 and CiA 406 encoder at node 10 on vcan0"), "{out}");
        assert!(out.contains("stopped"), "{out}");
        return;
    }
    let o = child.wait_with_output().unwrap();
    let e = assert_one_line_error(&o);
    let kernel_has_can = nix::sys::socket::socket(
        nix::sys::socket::AddressFamily::Can,
        nix::sys::socket::SockType::Raw,
        nix::sys::socket::SockFlag::SOCK_CLOEXEC,
        nix::sys::socket::SockProtocol::CanRaw,
    )
    .err()
        != Some(nix::errno::Errno::EAFNOSUPPORT);
    let expected = if kernel_has_can {
        "tandem-sim: vcan0: no such CAN interface"
    } else {
        "tandem-sim: vcan0: this kernel has no SocketCAN support"
    };
    assert!(e.starts_with(expected), "{e:?}");
    assert!(stdout(&o).is_empty(), "no start line before the bus is open: {}", stdout(&o));
}

#[test]
fn an_interface_that_cannot_exist_is_one_line() {
    let o = sim(&["--iface", "nosuchcan7"]);
    let e = assert_one_line_error(&o);
    assert!(e.starts_with("tandem-sim: nosuchcan7: "), "{e:?}");
}

#[test]
fn print_config_shows_the_validated_plant() {
    let o = sim(&["--print-config"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let out = stdout(&o);
    for needle in [
        "drive node 1: gear 20:1",
        "drive node 2:",
        "(10.00 Nm at the output)",
        "encoder node 10: 131072 counts/rev",
        "backlash 1.000 deg",
        "friction: coulomb 0.5 Nm",
    ] {
        assert!(out.contains(needle), "{needle:?} missing from:\n{out}");
    }
}

#[test]
fn print_config_reads_the_given_file() {
    let text =
        include_str!("../../config/sim.toml").replace("node_id = 10\ncounts_per_rev", "node_id = 42\ncounts_per_rev");
    let path = config_file("other.toml", &text);
    let o = sim(&["--config", path.to_str().unwrap(), "--print-config"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stdout(&o).contains("encoder node 42:"), "{}", stdout(&o));
}

#[test]
fn print_config_names_the_profile() {
    // The default (config/sim.toml names none).
    let o = sim(&["--print-config"]);
    assert!(
        stdout(&o).contains("plant: profile out_of_box, seed 1, substep 100 us, heartbeat off until 0x1017 is written"),
        "{}",
        stdout(&o)
    );
    let text = include_str!("../../config/sim.toml");
    let convenient = text
        .replace("[plant]\nseed = 1\n", "[plant]\nprofile = \"convenient\"\nseed = 1\n")
        .replace("offset_counts = 120000", "");
    let path = config_file("boxed.toml", &convenient);
    let o = sim(&["--config", path.to_str().unwrap(), "--print-config"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stdout(&o).contains("plant: profile convenient, seed 1,"), "{}", stdout(&o));
    // The convenient heartbeat with the strict profile: refused, with the line.
    let both = text.replace("seed = 1\n", "seed = 1\nheartbeat_ms = 100\n");
    let line = both.lines().position(|l| l == "heartbeat_ms = 100").unwrap() + 1;
    let path = config_file("both.toml", &both);
    let e = assert_one_line_error(&sim(&["--config", path.to_str().unwrap(), "--print-config"]));
    assert!(
        e.contains(&format!("both.toml:{line}:16: plant.heartbeat_ms: only for profile = \"convenient\"")),
        "{e:?}"
    );
}

#[test]
fn a_config_without_plant_is_one_line() {
    let path = config_file("noplant.toml", "[daemon]\nperiod_us = 1000\n");
    let o = sim(&["--config", path.to_str().unwrap(), "--iface", "vcan0"]);
    let e = assert_one_line_error(&o);
    assert!(e.contains("noplant.toml: no [plant] section"), "{e:?}");
}

#[test]
fn a_bad_plant_names_file_line_and_column() {
    let text = include_str!("../../config/sim.toml")
        .replace("[[plant.drives]]\nnode_id = 2", "[[plant.drives]]\nnode_id = 200");
    let line = text.lines().position(|l| l == "node_id = 200").unwrap() + 1;
    let path = config_file("badnode.toml", &text);
    let o = sim(&["--config", path.to_str().unwrap(), "--print-config"]);
    let e = assert_one_line_error(&o);
    assert!(e.contains(&format!("badnode.toml:{line}:11: plant.drives.node_id: node id 200")), "{e:?}");
}

#[test]
fn a_missing_config_file_is_one_line() {
    let o = sim(&["--config", "/nonexistent/tandem.toml", "--iface", "vcan0"]);
    let e = assert_one_line_error(&o);
    assert!(e.starts_with("tandem-sim: /nonexistent/tandem.toml: cannot read"), "{e:?}");
}

#[test]
fn help_and_missing_iface() {
    let o = sim(&["--help"]);
    assert!(o.status.success());
    let out = stdout(&o);
    assert!(out.contains("--iface <IFACE>") && out.contains("--print-config"), "{out}");
    let o = sim(&[]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("--iface"), "{}", stderr(&o));
}

#[test]
fn family_writes_the_config_and_the_truth_of_its_seed() {
    let dir = config_file("family-placeholder", "").parent().unwrap().to_path_buf();
    let (out, truth) = (dir.join("family-5.toml"), dir.join("family-5.json"));
    let o = sim(&["family", "--seed", "5", "--out", out.to_str().unwrap(), "--truth-json", truth.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stdout(&o).is_empty(), "{}", stdout(&o));
    let text = std::fs::read_to_string(&out).unwrap();
    assert_eq!(text, tandem_sim::family::draw(5));
    assert!(text.starts_with("# tandem plant family, seed 5:"), "{text}");
    assert_eq!(std::fs::read_to_string(&truth).unwrap(), tandem_sim::family::truth(5).to_json());
    // Without --out the config goes to stdout, and --print-config reads it back.
    let o = sim(&["family", "--seed", "5"]);
    assert_eq!(stdout(&o), text);
    let o = sim(&["--config", out.to_str().unwrap(), "--print-config"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stdout(&o).contains("plant: profile out_of_box, seed 5,"), "{}", stdout(&o));
}

#[test]
fn family_that_cannot_write_says_so_in_one_line() {
    let o = sim(&["family", "--seed", "1", "--out", "/nonexistent-dir/family.toml"]);
    let e = assert_one_line_error(&o);
    assert!(e.starts_with("tandem-sim: /nonexistent-dir/family.toml: cannot write: "), "{e:?}");
}
