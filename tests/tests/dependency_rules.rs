//! The dependency rules each folder's README states, checked with `cargo tree`:
//!
//! - `drivers` (sans-IO codecs and the bus trait) pulls in no async runtime, no recording format,
//!   and neither the emulator nor the daemon;
//! - `sim-bus` (the emulator) pulls in no async runtime, no recording format and not the daemon;
//! - the daemon built without its default `sim` feature (the hardware path) does not contain the
//!   emulator;
//! - `tandemctl` (`ctl`) and the protocol crate (`proto`) are clients only: no async runtime, no
//!   recording format, no plotting, no linear algebra, not the daemon.
//!
//! Only normal dependencies count (`-e normal`): tests may use anything. The tree is the host
//! platform's: `--target all` would need crates for other platforms (Windows console support and
//! the like) that an `--offline` run on Linux never downloaded.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::process::Command;

fn workspace_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().expect("tests/ has a parent").to_path_buf()
}

/// The names of every crate in the normal-dependency tree of `package` (itself included).
fn dependency_names(package: &str, extra: &[&str]) -> BTreeSet<String> {
    let root = workspace_root();
    let manifest = root.join("Cargo.toml");
    let output = Command::new(env!("CARGO"))
        .current_dir(&root)
        .arg("tree")
        .arg("--manifest-path")
        .arg(&manifest)
        .args(["--offline", "-e", "normal", "--prefix", "none", "-p", package])
        .args(extra)
        .output()
        .unwrap_or_else(|e| panic!("cannot run {}: {e}", env!("CARGO")));
    let stdout = String::from_utf8_lossy(&output.stdout);
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(output.status.success(), "cargo tree -p {package} {extra:?} failed ({}):\n{stderr}", output.status);
    // Each line is `name vX.Y.Z [(path)] [(*)]`; with --prefix none there is no indentation.
    let names: BTreeSet<String> =
        stdout.lines().filter_map(|l| l.split_whitespace().next()).map(str::to_string).collect();
    assert!(names.contains(package), "cargo tree -p {package} did not list {package} itself:\n{stdout}");
    names
}

fn assert_free_of(package: &str, extra: &[&str], forbidden: &[&str]) {
    let names = dependency_names(package, extra);
    let found: Vec<&str> = forbidden.iter().copied().filter(|f| names.contains(*f)).collect();
    assert!(
        found.is_empty(),
        "{package} {extra:?} must not depend on {found:?}; run `cargo tree -p {package} {} -e normal -i {}` to see why",
        extra.join(" "),
        found.first().copied().unwrap_or_default(),
    );
}

#[test]
fn drivers_have_no_runtime_no_recorder_no_emulator_no_daemon() {
    assert_free_of("tandem-drivers", &[], &["tokio", "mcap", "tandem-sim", "tandem-daemon"]);
}

#[test]
fn sim_has_no_runtime_no_recorder_no_daemon() {
    assert_free_of("tandem-sim", &[], &["tokio", "mcap", "tandem-daemon"]);
}

#[test]
fn daemon_hardware_path_has_no_emulator() {
    assert_free_of("tandem-daemon", &["--no-default-features"], &["tandem-sim"]);
}

/// What a client of the socket API must not pull in.
const NOT_IN_A_CLIENT: &[&str] = &["tokio", "mcap", "plotters", "nalgebra", "tandem-daemon"];

#[test]
fn tandemctl_is_a_client_only() {
    assert_free_of("tandem-ctl", &[], NOT_IN_A_CLIENT);
    assert!(dependency_names("tandem-ctl", &[]).contains("tandem-proto"), "tandemctl speaks through tandem-proto");
}

#[test]
fn the_protocol_crate_is_a_client_only() {
    assert_free_of("tandem-proto", &[], NOT_IN_A_CLIENT);
}

#[test]
fn the_check_sees_real_edges() {
    // Guards the parser: with its default features the daemon does list the emulator and tokio,
    // so an empty or misparsed tree cannot pass the rules above by accident.
    let names = dependency_names("tandem-daemon", &[]);
    for expected in ["tandem-sim", "tandem-drivers", "tandem-proto", "tokio", "mcap", "plotters", "nalgebra"] {
        assert!(names.contains(expected), "tandem-daemon should list {expected}: {names:?}");
    }
}
