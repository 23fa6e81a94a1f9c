//! Shared helpers for the integration tests: stepped runners on the embedded emulator.

use tandem_daemon::config::Config;
use tandem_daemon::cycle::clock::StepClock;
use tandem_daemon::cycle::runner::Runner;
use tandem_daemon::embedded::{self, EmbeddedSim};
use tandem_daemon::telemetry::Mode;
use tandem_drivers::MemEndpoint;

mod skip;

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

/// config/sim.toml with the emulator's `convenient` devices (set up as tandem needs: PDO
/// mapping stored, heartbeats on, encoders aligned), for tests about something else than the
/// bring-up that need the old, shorter one.
pub fn convenient_sim_toml() -> String {
    let text = tandem_daemon::config::EMBEDDED_SIM_TOML;
    let out = text
        .replace("zero_counts = 120000\n", "")
        .replace("offset_counts = 120000", "")
        .replace("[plant]\n", "[plant]\nprofile = \"convenient\"\n");
    assert!(out.len() < text.len() + 20 && out.contains("profile = \"convenient\""), "config/sim.toml changed shape");
    out
}

/// A brought-up stepped runner on the default plant, with the table the config's
/// `axis.calibration_file` names (if any) in force, as `tandemd` starts.
pub fn stepped_runner(cfg: &Config, seed: u64) -> SimRunner {
    // A tuning in the file is in force, as tandemd starts.
    let cfg = &match tandem_daemon::calibration::file::tuned_configured(cfg) {
        Ok(c) => c,
        Err(e) => panic!("{e}"),
    };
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

pub use skip::skip_or_fail;

/// Runs `cmd` and returns its standard output; panics with both outputs if it fails.
pub fn run_ok(cmd: &mut std::process::Command) -> String {
    let out = cmd.output().unwrap_or_else(|e| panic!("cannot run {cmd:?}: {e}"));
    let text = |b: &[u8]| String::from_utf8_lossy(b).into_owned();
    assert!(out.status.success(), "{cmd:?}: {}\n{}\n{}", out.status, text(&out.stdout), text(&out.stderr));
    text(&out.stdout)
}

/// The python of the virtualenv at `venv` with `pins` installed from PyPI, made (or remade
/// when the pins changed) on first use. The tests that read our files with other projects'
/// parsers (`mcap`, python-can) share it.
pub fn python_venv(venv: &std::path::Path, pins: &[&str]) -> std::path::PathBuf {
    use std::process::Command;
    let py = venv.join("bin").join("python");
    let stamp = venv.join("pins.txt");
    let wanted = pins.join("\n");
    if std::fs::read_to_string(&stamp).ok().as_deref() != Some(wanted.as_str()) {
        let _ = std::fs::remove_dir_all(venv);
        run_ok(Command::new("python3").args(["-m", "venv"]).arg(venv));
        run_ok(Command::new(&py).args(["-m", "pip", "install", "--quiet", "--disable-pip-version-check"]).args(pins));
        if let Err(e) = std::fs::write(&stamp, wanted) {
            panic!("{}: {e}", stamp.display());
        }
    }
    py
}

/// The emulator's truth for `cfg`'s plant as a [`PlantModel`](tandem_daemon::tuning::model::PlantModel) with zero uncertainty: what a
/// perfect identification would give. For tests and comparison tables only; the product path
/// tunes from what identification measured on the bus.
pub fn truth_model(cfg: &Config) -> tandem_daemon::tuning::model::PlantModel {
    match tandem_daemon::calibration::suite::truth_model(cfg) {
        Ok(m) => m,
        Err(e) => panic!("{}: no plant: {e}", cfg.source),
    }
}

/// A `move_together` of `targets` (degrees) planned as the API plans it, from each axis's
/// published snapshot (`(index in robot.axes, snapshot)`): the reply, and each share as
/// `(index in robot.axes, its command)`.
pub fn plan_together(
    robot: &tandem_daemon::config::RobotConfig,
    snapshots: &[(usize, tandem_daemon::telemetry::StatusSnapshot)],
    targets: &std::collections::BTreeMap<String, f64>,
) -> (tandem_proto::reply::MoveTogetherReply, Vec<(usize, tandem_daemon::telemetry::Command)>) {
    use tandem_daemon::api::together::{self, AxisNow};
    use tandem_daemon::api::{ApiLimits, ConfigView};
    let limits: Vec<ApiLimits> =
        snapshots.iter().map(|(i, _)| ApiLimits::from_config(&robot.axes[*i].config)).collect();
    let views: Vec<ConfigView> =
        snapshots.iter().map(|(i, _)| ConfigView::from_config(&robot.axes[*i].config)).collect();
    let now: Vec<AxisNow<'_>> = snapshots
        .iter()
        .zip(&limits)
        .zip(&views)
        .map(|(((i, s), l), v)| AxisNow {
            name: &robot.axes[*i].name,
            status: s,
            limits: l,
            config: v,
            calibrating: false,
            room: true,
        })
        .collect();
    match together::plan(targets, tandem_proto::Unit::Deg, &now, robot.daemon().period_ns) {
        Ok((reply, shares)) => (reply, shares.into_iter().map(|(k, c)| (snapshots[k].0, c)).collect()),
        Err(r) => panic!("{}", r.message),
    }
}
