//! Identification on emulated plants (issue 14): every figure identified from experiments on
//! the bus is within its own uncertainty of the emulator's truth.
//!
//! The tolerance comes from the estimate's sd alone: each figure is the mean of `REPEATS`
//! repeats (at as many places along the range) and its sd the standard error of that mean (or
//! the fits' own, if larger), so `(estimate - truth) / sd` follows Student's t with
//! `REPEATS - 1` degrees of freedom; `T_999` is its 99.9 % two-sided quantile. With about 90
//! figures over the three plants, a correct identification fails this by chance about once in
//! ten runs of every plant drawn at random; these plants and seeds are fixed, so it is
//! deterministic.
//!
//! Left out, because it is biased by design beyond its sd (docs in `calibration/identify.rs`):
//! the output's stiction, which is the axis's breakaway less the actuators' and comes out 20-35 %
//! low, because the axis does not break away all at once.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use tandem_daemon::calibration::identify::{Plan, sim};
use tandem_daemon::config::Config;

const REPEATS: usize = 6;
/// Student's t, 5 degrees of freedom, 0.9995 quantile.
const T_999: f64 = 6.869;

fn check(path: &str) {
    let cfg = Config::from_path(&std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..").join(path)).unwrap();
    let plan = Plan { repeats: REPEATS, ..Plan::default() };
    let run = sim::identify(&cfg, &plan, 1, &mut |_| {}).unwrap();
    let truth = sim::truth(&cfg).unwrap();
    let table = sim::table(&run.model, Some(&truth));
    let mut bad = Vec::new();
    for (name, e) in tandem_daemon::calibration::identify::rows(&run.model) {
        let t = truth.iter().find(|(n, _)| *n == name).expect("a true value for every figure").1;
        assert!(e.value.is_finite() && e.sd.is_finite() && e.sd > 0.0, "{path}: {name} not identified\n{table}");
        if name.starts_with("output stiction") {
            continue;
        }
        if (e.value - t).abs() > T_999 * e.sd {
            bad.push(name);
        }
    }
    assert!(bad.is_empty(), "{path}: outside {T_999} sd: {bad:?}\n{table}");
}

#[test]
fn the_default_plant_is_identified_within_its_uncertainty() {
    check("config/sim.toml");
}

#[test]
fn three_drives_are_identified_within_their_uncertainty() {
    check("config/sim-3drives.toml");
}

#[test]
fn plant_b_is_identified_within_its_uncertainty() {
    check("config/sim-plant-b.toml");
}
