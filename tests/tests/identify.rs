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

/// An experiment's torques stay supervised: one that drives the output out of its band is a
/// following-error fault, and with `stop_all` the drives go to torque off at once.
#[test]
fn an_experiment_leaving_its_band_faults_the_axis() {
    use tandem_daemon::cycle::experiment::{Action, Band, Experiment, Observation};
    use tandem_daemon::telemetry::{AxisState, FaultCode, MAX_DRIVES};
    struct Shove(Option<f64>);
    impl Experiment for Shove {
        fn step(&mut self, o: &Observation) -> Action {
            let start = *self.0.get_or_insert(o.output_rad);
            let mut t = [None; MAX_DRIVES];
            t[0] = Some(5.0);
            t[1] = Some(5.0);
            Action::Torques { torque_nm: t, band: Band::around(start, 0.5f64.to_radians()) }
        }
    }
    let cfg = Config::embedded().unwrap();
    let mut r = tandem_daemon::calibration::bench::runner(&cfg, 1).unwrap();
    let mut e = Shove(None);
    for _ in 0..2000 {
        r.run_cycle_with(&mut e);
        if r.axis_state() != AxisState::Enabled {
            break;
        }
    }
    assert_eq!(r.axis_state(), AxisState::Faulted);
    assert_eq!(r.last_fault().map(|f| f.1), Some(FaultCode::FollowingError));
    let y = r.output_position_rad();
    assert!((y - 10f64.to_radians()).abs() < 1.5f64.to_radians(), "stopped near the band: {}", y.to_degrees());
}

/// Cancelling identification stops it at once, with the axis still enabled under the law.
#[test]
fn identification_is_cancelled_with_the_axis_held() {
    use std::sync::atomic::AtomicBool;
    use tandem_daemon::calibration::identify::{IdentifyError, record};
    use tandem_daemon::telemetry::AxisState;
    let cfg = Config::embedded().unwrap();
    let mut r = tandem_daemon::calibration::bench::runner(&cfg, 1).unwrap();
    let cancel = AtomicBool::new(true);
    let got = record(&mut r, &Plan::default(), &cancel, &mut |_| {});
    assert_eq!(got.err(), Some(IdentifyError::Cancelled));
    for _ in 0..500 {
        r.run_cycle();
    }
    assert_eq!(r.axis_state(), AxisState::Enabled);
}

/// Family plants where some experiment could not tell a figure (soft meshes on four drives, a
/// lone drive holding heavy gravity, a failed actuator fit): every figure still comes out
/// finite, with a finite sd, and the tuning chosen from the model has no NaN in it.
#[test]
fn every_figure_is_finite_where_an_experiment_could_not_tell() {
    for seed in [5, 6, 7] {
        let text = tandem_sim::family::truth(seed).config_toml();
        let cfg = Config::from_toml(&format!("family {seed}"), &text).unwrap();
        let run = sim::identify(&cfg, &Plan::default(), 1, &mut |_| {}).unwrap();
        let table = sim::table(&run.model, None);
        for (name, e) in tandem_daemon::calibration::identify::rows(&run.model) {
            assert!(e.value.is_finite() && e.sd.is_finite() && e.sd >= 0.0, "family {seed}: {name}\n{table}");
        }
        let tuned = tandem_daemon::tuning::gains::tune(&run.model, &cfg);
        for (k, v) in &tuned.control {
            assert!(v.is_finite(), "family {seed}: control.{k} = {v}\n{table}");
        }
        assert!(tuned.eps_deg.iter().all(|e| e.is_finite()), "family {seed}: eps {:?}", tuned.eps_deg);
    }
}

/// Family plant 18 (3 drives, gaps of 2.3-2.7 deg, an output freer than its lone positive
/// drive): a gap shuttle's step carried the output to its band's edge, a following-error fault
/// that stopped identification. The shuttle now hands back to the law half-way there, and the
/// experiments finish with every figure finite.
#[test]
fn family_18s_identification_finishes_without_a_fault() {
    let cfg = Config::from_toml("family-18", &tandem_sim::family::draw(18)).unwrap();
    let run = sim::identify(&cfg, &Plan::default(), 1, &mut |_| {}).unwrap_or_else(|e| panic!("family 18: {e}"));
    for (name, e) in tandem_daemon::calibration::identify::rows(&run.model) {
        assert!(e.value.is_finite(), "family 18: {name} is {}", e.value);
    }
}
