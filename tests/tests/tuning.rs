//! Tuning from the plant model (issue 14): the gains `tuning::gains::tune` chooses make the
//! axis settle fast and precisely on plants nobody tuned it for, where the untuned defaults do
//! not. The model here is the emulator's truth (what a perfect identification would give).

use tandem_daemon::calibration::bench::{self, Stats, Window};
use tandem_daemon::config::Config;
use tandem_daemon::telemetry::Mode;
use tandem_daemon::tuning::gains;
use tandem_tests::truth_model;

fn ok<T, E: std::fmt::Display>(r: Result<T, E>, what: &str) -> T {
    match r {
        Ok(v) => v,
        Err(e) => panic!("{what}: {e}"),
    }
}

/// A config path from the repository's root, or `family:N` for the family's plant N.
fn plant(name: &str) -> Config {
    if let Some(seed) = name.strip_prefix("family:") {
        let seed: u64 = ok(seed.parse(), name);
        ok(Config::from_toml(&format!("family-{seed}"), &tandem_sim::family::draw(seed)), name)
    } else {
        let path = format!("{}/../{name}", env!("CARGO_MANIFEST_DIR"));
        ok(Config::from_toml(name, &ok(std::fs::read_to_string(&path), name)), name)
    }
}

fn tuned(cfg: &Config) -> Config {
    let t = gains::tune(&truth_model(cfg), cfg);
    ok(gains::apply(cfg, &t), &cfg.source)
}

fn evaluate(cfg: &Config, targets: usize, seed: u64) -> Result<Stats, String> {
    let trials = bench::random_trials(targets, seed, 5.0, 90.0, 3.0);
    let out = bench::run_trials_parallel(cfg, None, seed, &trials, &Window::default(), 2)?;
    Ok(bench::stats(&out))
}

fn line(name: &str, cfg: &Config, s: &Result<Stats, String>) -> String {
    let count_deg = cfg.output_count_rad().to_degrees();
    match s {
        Ok(s) => format!(
            "{name:<28} sd {:5.2} counts  settle p50 {:.3} p95 {:.3} max {:.3} s  unsettled {}",
            s.sd_deg / count_deg,
            s.settle_p50_s,
            s.settle_p95_s,
            s.settle_max_s,
            s.unsettled
        ),
        Err(e) => format!("{name:<28} {e}"),
    }
}

/// The figures of the report: `TUNING_PLANTS` (comma-separated config paths or `family:N`),
/// `TUNING_TARGETS` targets each, untuned and tuned, and `single` with the tuned gains.
#[test]
#[ignore = "a report, minutes long: cargo test --release -p tandem-tests --test tuning -- --ignored --nocapture"]
fn report() {
    let plants = std::env::var("TUNING_PLANTS")
        .unwrap_or_else(|_| "config/sim.toml,config/sim-plant-b.toml,config/sim-3drives.toml".into());
    let targets = std::env::var("TUNING_TARGETS").map_or(200, |s| ok(s.parse(), "TUNING_TARGETS"));
    let untuned = std::env::var("TUNING_UNTUNED").is_ok();
    for name in plants.split(',') {
        let cfg = plant(name);
        let t = tuned(&cfg);
        if let Ok(dir) = std::env::var("TUNING_WRITE") {
            let file = format!("{dir}/{}.toml", name.replace(['/', ':'], "_"));
            ok(std::fs::write(&file, &t.text), &file);
            for n in gains::tune(&truth_model(&cfg), &cfg).notes {
                println!("  {n}");
            }
        }
        if untuned {
            println!("{}", line(&format!("{name} untuned"), &cfg, &evaluate(&cfg, targets, 1)));
        }
        println!("{}", line(&format!("{name} tuned"), &t, &evaluate(&t, targets, 1)));
        if std::env::var("TUNING_IDENTIFIED").is_ok() {
            use tandem_daemon::calibration::identify::{Plan, sim};
            match sim::identify(&cfg, &Plan::default(), 1, &mut |_| {}) {
                Ok(run) => {
                    let ti = ok(gains::apply(&cfg, &gains::tune(&run.model, &cfg)), name);
                    if let Ok(dir) = std::env::var("TUNING_WRITE") {
                        let file = format!("{dir}/{}-identified.toml", name.replace(['/', ':'], "_"));
                        ok(std::fs::write(&file, &ti.text), &file);
                    }
                    let what = format!("{name} identified ({:.0} s stepped)", run.stepped_s);
                    println!("{}", line(&what, &ti, &evaluate(&ti, targets, 1)));
                }
                Err(e) => println!("{name} identification: {e}"),
            }
        }
        if std::env::var("TUNING_SINGLE").is_ok() {
            let single =
                ok(bench::variant(&t, &bench::Law { mode: Some(Mode::Single), ..bench::Law::default() }), name);
            println!("{}", line(&format!("{name} single tuned"), &single, &evaluate(&single, targets / 4, 1)));
        }
    }
}

/// Issue 14's targets for one plant: settle p95 and error sd (output counts), no unsettled
/// positioning. `Err` says which missed, in numbers.
fn meets(cfg: &Config, targets: usize, p95_s: f64, sd_counts: f64) -> Result<String, String> {
    let s = evaluate(cfg, targets, 1)?;
    let sd = s.sd_deg / cfg.output_count_rad().to_degrees();
    let text = format!("sd {sd:.2} counts, settle p95 {:.3} s, {} unsettled", s.settle_p95_s, s.unsettled);
    if s.settle_p95_s <= p95_s && sd <= sd_counts && s.unsettled == 0 { Ok(text) } else { Err(text) }
}

/// A reduced run of issue 14's targets on three plants: the default (p95 <= 100 ms, sd <= 1
/// count), the 3-drive one and family plant 16 (4 drives, output inertia x3.4, gravity 1.6 Nm,
/// coarse actuator encoders with dead zones up to 0.23 deg; p95 <= 200 ms, sd <= 2 counts). With
/// the gains `tune` chose from the model each meets them; with the config's untuned gains
/// (tuning switched off) each misses. Most family plants do not meet the settle target yet
/// (their figures are in the branch's report); these are three that do.
#[test]
fn tuned_gains_meet_the_settling_targets_and_untuned_ones_do_not() {
    let plants = [
        ("config/sim.toml", 60, 0.100, 1.0),
        ("config/sim-3drives.toml", 30, 0.200, 2.0),
        ("family:16", 30, 0.200, 2.0),
    ];
    for (name, targets, p95, sd) in plants {
        let cfg = plant(name);
        match meets(&tuned(&cfg), targets, p95, sd) {
            Ok(t) => eprintln!("{name} tuned: {t}"),
            Err(t) => panic!("{name} tuned misses p95 <= {p95} s, sd <= {sd} counts: {t}"),
        }
        match meets(&cfg, targets, p95, sd) {
            Ok(t) => panic!("{name} untuned already meets p95 <= {p95} s, sd <= {sd} counts: {t}"),
            Err(t) => eprintln!("{name} untuned: {t}"),
        }
    }
}

/// `single` (one drive alone, the paper's baseline) with the tuned gains follows the profile on
/// family plants 1 and 14, where one drive at config/sim.toml's kp and 1800 deg/s^2 cannot
/// (peaks of 5.8 and 11.5 deg against the 5 deg following-error limit): the tuning gives
/// `single` its own gains and the axis the acceleration the model of `single` follows. A reduced
/// run; with the tuning switched off (the config's gains and profile) each faults.
#[test]
fn single_with_the_tuned_gains_does_not_fault_where_the_config_profile_does() {
    for name in ["family:1", "family:14"] {
        let cfg = plant(name);
        let single =
            |c: &Config| ok(bench::variant(c, &bench::Law { mode: Some(Mode::Single), ..bench::Law::default() }), name);
        let t = tuned(&cfg);
        match evaluate(&single(&t), 12, 1) {
            Ok(s) => eprintln!("{name} single tuned: {}", line(name, &t, &Ok(s))),
            Err(e) => panic!("{name}: single with the tuned gains: {e}"),
        }
        match evaluate(&single(&cfg), 12, 1) {
            Ok(s) => panic!("{name}: single with the config's gains already follows: {}", line(name, &cfg, &Ok(s))),
            Err(e) => eprintln!("{name} single untuned: {e}"),
        }
    }
}
