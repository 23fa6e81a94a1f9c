//! Shared helpers for the integration tests: stepped runners on the embedded emulator.

use tandem_daemon::clock::StepClock;
use tandem_daemon::config::Config;
use tandem_daemon::embedded::{self, EmbeddedSim};
use tandem_daemon::runner::Runner;
use tandem_daemon::telemetry::Mode;
use tandem_drivers::MemEndpoint;

pub type SimRunner = Runner<MemEndpoint, StepClock, EmbeddedSim>;

/// The embedded default config, with the mode replaced.
pub fn config_with_mode(mode: Mode) -> Config {
    let text = tandem_daemon::config::EMBEDDED_SIM_TOML
        .replace("mode = \"preload_bias\"", &format!("mode = \"{}\"", mode.name()));
    match Config::from_toml("config/sim.toml", &text) {
        Ok(c) => c,
        Err(e) => panic!("embedded config must parse: {e}"),
    }
}

/// A brought-up stepped runner on the default plant, with the table the config's
/// `axis.calibration_file` names (if any) in force, as `tandemd` starts.
pub fn stepped_runner(cfg: &Config, seed: u64) -> SimRunner {
    let mut r = match embedded::runner(cfg, StepClock::new(), Some(seed)) {
        Ok(r) => r,
        Err(e) => panic!("runner: {e}"),
    };
    match tandem_daemon::calibration::file::load_configured(cfg) {
        Ok(table) => r.set_calibration(table),
        Err(e) => panic!("{e}"),
    }
    if let Err(e) = r.bring_up() {
        panic!("bring-up: {e}");
    }
    r
}

/// Run `cycles` control cycles.
pub fn run(r: &mut SimRunner, cycles: u64) {
    for _ in 0..cycles {
        r.run_cycle();
    }
}

/// The true output angle of the plant (not the encoder reading).
pub fn true_output_rad(r: &SimRunner) -> f64 {
    r.sim().emulator().plant().output_position_rad()
}

/// One output-encoder count of the default plant, rad.
pub const COUNT_RAD: f64 = std::f64::consts::TAU / 131072.0;

/// Skip the calling test (which then returns): one line, `SKIPPED: <test>: <why>`, written
/// straight to stderr, past libtest's capture, so that it shows in a passing run too and
/// `scripts/check` counts it. With `CI` set to `true` (or `1`) it panics with the same line: CI
/// installs what the tests need (`.ci/run`), so a skip there means a broken machine, not a
/// pass. tests/README.md lists the tests that can skip. (The daemon's tests have the same
/// helper in daemon/tests/skip.)
#[track_caller]
pub fn skip_or_fail(test: &str, why: &str) {
    use std::io::Write;
    let line = format!("SKIPPED: {test}: {why}");
    if std::env::var("CI").is_ok_and(|v| v == "true" || v == "1") {
        panic!("{line} -- CI=true: a skip is a failure");
    }
    let _ = std::io::stderr().write_all(format!("{line}\n").as_bytes());
}
