//! The tuning suite (issue 14) on the embedded emulator, in stepped time: for one plant, tune
//! (identify, then choose eps and gains), calibrate with the tuned gains, and evaluate random
//! targets with the untuned config, `single` with the tuned gains, the tuned law without its
//! table and with it. Also the emulator's truth as a [`PlantModel`], to compare identification
//! with. Used by `tandem-calibrate suite` (docs/results.md) and the tests; emulator only.

use std::sync::atomic::AtomicBool;
use std::time::Instant;

use super::bench::{self, Law, Stats, Window};
use super::file::{CalibrationFile, FitParams, TuningRecord, apply_tuning};
use super::job::{EpsSearch, JobParams, Progress};
use crate::config::Config;
use crate::telemetry::Mode;
use crate::tuning::model::{ActuatorModel, Estimate, Friction, OutputModel, PlantModel};

/// How much of everything a plant's run does.
#[derive(Debug, Clone)]
pub struct SuiteParams {
    /// Random targets per evaluated variant.
    pub targets: usize,
    /// Seed of the targets and of the emulator.
    pub seed: u64,
    pub window: Window,
    /// The calibration job's grid, repeats and approaches (its eps candidates are set from the
    /// tuned eps, see [`EpsSearch::around_deg`]).
    pub job: JobParams,
    pub fit: FitParams,
    pub threads: usize,
    /// The calibration's eps candidates as multiples of the tuned eps (`[1.0]`: the tuned eps
    /// alone, as the daemon's calibration job after a tune).
    pub eps_scales: Vec<f64>,
}

/// One plant's results.
#[derive(Debug, Clone)]
pub struct PlantResult {
    pub source: String,
    pub n_drives: usize,
    pub tuning: TuningRecord,
    /// The emulator's truth, for the comparison table.
    pub truth: PlantModel,
    /// The config as a user writes it, untuned (its own gains and eps). Each evaluation is its
    /// statistics, or why it could not finish (a fault ends it: the policy stops the axis).
    pub untuned: Result<Stats, String>,
    /// `single` with the tuned gains.
    pub single: Result<Stats, String>,
    pub no_table: Result<Stats, String>,
    pub with_table: Result<Stats, String>,
    /// Wall times: tune (identify + choose), calibrate, evaluate the three tuned variants.
    pub tune_wall_s: f64,
    pub calibrate_wall_s: f64,
    pub evaluate_wall_s: f64,
    pub calibration_positionings: u64,
}

/// Identify the config's emulated axis and choose eps and gains from what was found (stepped
/// time; the axis time the experiments take is the record's `experiment_s`).
pub fn tune_on_emulator(cfg: &Config, seed: u64, _cancel: &AtomicBool) -> Result<TuningRecord, String> {
    let t0 = Instant::now();
    let plan = super::identify::Plan::default();
    let run = super::identify::sim::identify(cfg, &plan, seed, &mut |_| {})?;
    let (model, experiment_s) = (run.model, run.stepped_s);
    let tuned = crate::tuning::gains::tune(&model, cfg);
    Ok(TuningRecord {
        experiment_s,
        wall_s: t0.elapsed().as_secs_f64(),
        eps_deg: tuned.eps_deg,
        notes: tuned.notes,
        control: tuned.control,
        axis: tuned.axis,
        model,
    })
}

fn evaluate(
    cfg: &Config,
    table: Option<&super::Table>,
    p: &SuiteParams,
    trials: &[bench::Trial],
) -> Result<Stats, String> {
    let out = bench::run_trials_parallel(cfg, table, p.seed, trials, &p.window, p.threads)?;
    Ok(bench::stats(&out))
}

/// Tune, calibrate and evaluate one plant.
pub fn run_plant(
    cfg: &Config,
    p: &SuiteParams,
    cancel: &AtomicBool,
    progress: &(dyn Fn(&Progress) + Sync),
    say: &dyn Fn(&str),
) -> Result<PlantResult, String> {
    let trials = bench::random_trials(p.targets, p.seed, 5.0, 90.0, 3.0);
    say("evaluating the untuned config");
    let untuned = evaluate(cfg, None, p, &trials);

    say("tuning (identification experiments, then eps and gains)");
    let t0 = Instant::now();
    let tuning = tune_on_emulator(cfg, p.seed, cancel)?;
    let tune_wall_s = t0.elapsed().as_secs_f64();
    let tuned = apply_tuning(cfg, &tuning)?;

    say("calibrating with the tuned gains");
    let eps_mag = tuning.eps_deg.iter().fold(0.0f64, |m, e| m.max(e.abs()));
    let job = JobParams {
        eps: EpsSearch::Candidates(p.eps_scales.iter().map(|k| (k * eps_mag).to_radians()).collect()),
        ..p.job.clone()
    };
    let t0 = Instant::now();
    let results = bench::calibrate(&tuned, &job, p.seed, p.threads, cancel, progress)?;
    let calibrate_wall_s = t0.elapsed().as_secs_f64();
    let file = CalibrationFile::build(&tuned, &job, &results, &p.fit, job.positionings(), calibrate_wall_s)?
        .with_tuning(Some(tuning.clone()));
    let table = file.table(None)?;

    say("evaluating the tuned law: single, without the table, with it");
    let t0 = Instant::now();
    let single_cfg = bench::variant(&tuned, &Law { mode: Some(Mode::Single), ..Law::default() })?;
    let single = evaluate(&single_cfg, None, p, &trials);
    let no_table = evaluate(&tuned, None, p, &trials);
    let with_table = evaluate(&tuned, Some(&table), p, &trials);
    let evaluate_wall_s = t0.elapsed().as_secs_f64();
    Ok(PlantResult {
        source: cfg.source.clone(),
        n_drives: cfg.axis.drives.len(),
        tuning,
        truth: truth_model(cfg)?,
        untuned,
        single,
        no_table,
        with_table,
        tune_wall_s,
        calibrate_wall_s,
        evaluate_wall_s,
        calibration_positionings: job.positionings(),
    })
}

/// The emulator's own parameters of `cfg`'s plant as a model (every sd 0). For comparison
/// tables and tests only: a tuning never sees this.
pub fn truth_model(cfg: &Config) -> Result<PlantModel, String> {
    let plant = crate::embedded::plant_for(cfg).map_err(|e| e.0)?;
    let exact = |v: f64| Estimate::new(v, 0.0);
    let friction = |c: tandem_sim::plant::Directional, s: tandem_sim::plant::Directional, viscous: f64| Friction {
        coulomb_pos_nm: exact(c.pos),
        coulomb_neg_nm: exact(c.neg),
        stiction_pos_nm: exact(s.pos),
        stiction_neg_nm: exact(s.neg),
        viscous_nms_per_rad: exact(viscous),
    };
    let params = &plant.params;
    Ok(PlantModel {
        actuators: params
            .actuators
            .iter()
            .map(|a| ActuatorModel {
                inertia_kgm2: exact(a.inertia_kgm2),
                friction: friction(a.coulomb_nm, a.stiction_nm, a.viscous_nms_per_rad),
                backlash_rad: exact(a.backlash_rad),
                mesh_stiffness_nm_per_rad: exact(a.mesh_stiffness_nm_per_rad),
                encoder_dead_zone_rad: exact(a.encoder_dead_zone_rad),
            })
            .collect(),
        output: OutputModel {
            inertia_kgm2: exact(params.output.inertia_kgm2),
            friction: friction(params.output.coulomb_nm, params.output.stiction_nm, params.output.viscous_nms_per_rad),
            gravity_nm: exact(params.output.gravity_nm),
        },
    })
}

/// How close identification came: per quantity, the error of every estimate against the truth
/// over all plants and members. Relative to the truth, except where the truth may be 0
/// (gravity, viscous friction): there relative to the scale named.
#[derive(Debug, Clone, Default)]
pub struct IdentErrors {
    /// (quantity, errors in %).
    pub rows: Vec<(&'static str, Vec<f64>)>,
}

impl IdentErrors {
    fn push(&mut self, what: &'static str, err_pct: f64) {
        match self.rows.iter_mut().find(|r| r.0 == what) {
            Some(r) => r.1.push(err_pct),
            None => self.rows.push((what, vec![err_pct])),
        }
    }

    /// Compare `found` with `truth`; `limit_nm` is one drive's torque limit (the scale of
    /// gravity and of friction errors when the truth is small).
    pub fn add(&mut self, found: &PlantModel, truth: &PlantModel, limit_nm: f64) {
        let rel = |f: Estimate, t: Estimate| 100.0 * (f.value - t.value) / t.value.abs().max(1e-12);
        for (f, t) in found.actuators.iter().zip(&truth.actuators) {
            self.push("actuator inertia", rel(f.inertia_kgm2, t.inertia_kgm2));
            self.push("actuator Coulomb +", rel(f.friction.coulomb_pos_nm, t.friction.coulomb_pos_nm));
            self.push("actuator Coulomb -", rel(f.friction.coulomb_neg_nm, t.friction.coulomb_neg_nm));
            self.push("actuator stiction +", rel(f.friction.stiction_pos_nm, t.friction.stiction_pos_nm));
            self.push("actuator stiction -", rel(f.friction.stiction_neg_nm, t.friction.stiction_neg_nm));
            self.push("backlash", rel(f.backlash_rad, t.backlash_rad));
            self.push("mesh stiffness", rel(f.mesh_stiffness_nm_per_rad, t.mesh_stiffness_nm_per_rad));
            self.push("encoder dead zone", rel(f.encoder_dead_zone_rad, t.encoder_dead_zone_rad));
        }
        let (f, t) = (&found.output, &truth.output);
        self.push("output inertia", rel(f.inertia_kgm2, t.inertia_kgm2));
        self.push("output Coulomb +", rel(f.friction.coulomb_pos_nm, t.friction.coulomb_pos_nm));
        self.push("output Coulomb -", rel(f.friction.coulomb_neg_nm, t.friction.coulomb_neg_nm));
        self.push("output stiction +", rel(f.friction.stiction_pos_nm, t.friction.stiction_pos_nm));
        self.push("output stiction -", rel(f.friction.stiction_neg_nm, t.friction.stiction_neg_nm));
        self.push("gravity (% of a drive's limit)", 100.0 * (f.gravity_nm.value - t.gravity_nm.value) / limit_nm);
    }
}

/// One line for a person watching the suite run.
pub fn summary_line(r: &PlantResult, count_deg: f64) -> String {
    let f = |x: &Result<Stats, String>| match x {
        Ok(s) => {
            format!("sd {:.2} p95 {:.0} ms ({} unsettled)", counts(s, count_deg), s.settle_p95_s * 1e3, s.unsettled)
        }
        Err(e) => format!("FAILED {}", short(e)),
    };
    format!(
        "untuned {} | single {} | no table {} | table {}",
        f(&r.untuned),
        f(&r.single),
        f(&r.no_table),
        f(&r.with_table)
    )
}

/// A failure for a table cell: its first clause.
fn short(e: &str) -> String {
    e.split(';').next().unwrap_or(e).replace('|', "/")
}

/// One count of the output encoder in `r`'s stats units (deg) is `count_deg`.
fn counts(s: &Stats, count_deg: f64) -> f64 {
    s.sd_deg / count_deg
}

fn ms(s: f64) -> String {
    format!("{:.0}", s * 1e3)
}

/// The markdown of the suite: the plants table, identification against the truth, run times.
pub fn markdown(results: &[PlantResult], count_deg: f64, limit_nm: f64) -> String {
    let mut s = String::new();
    s.push_str(
        "| plant | drives | untuned sd / p95 | single sd | no table: sd, settle p50 / p95 / max (ms), unsettled | \
         with table: sd, settle p50 / p95 / max (ms), unsettled | single / with table | meets sd <= 2, p95 <= 200 ms |\n\
         |---|---|---|---|---|---|---|---|\n",
    );
    for r in results {
        let sd = |x: &Result<Stats, String>| x.as_ref().map_or(f64::NAN, |s| counts(s, count_deg));
        let cell = |x: &Result<Stats, String>| match x {
            Ok(s) => format!(
                "{:.2}, {} / {} / {}, {}",
                counts(s, count_deg),
                ms(s.settle_p50_s),
                ms(s.settle_p95_s),
                ms(s.settle_max_s),
                s.unsettled
            ),
            Err(e) => format!("**{}**", short(e)),
        };
        let untuned = match &r.untuned {
            Ok(u) => format!("{:.2} / {}", counts(u, count_deg), ms(u.settle_p95_s)),
            Err(e) => format!("**{}**", short(e)),
        };
        let single = match &r.single {
            Ok(s) => format!("{:.1}", counts(s, count_deg)),
            Err(e) => format!("**{}**", short(e)),
        };
        let ok = r.with_table.as_ref().is_ok_and(|w| counts(w, count_deg) <= 2.0 && w.settle_p95_s <= 0.2)
            && r.single.is_ok();
        let ratio = sd(&r.single) / sd(&r.with_table).max(1e-9);
        let ratio = if ratio.is_finite() { format!("{ratio:.0}x") } else { "-".to_string() };
        s.push_str(&format!(
            "| {} | {} | {untuned} | {single} | {} | {} | {ratio} | {} |\n",
            r.source,
            r.n_drives,
            cell(&r.no_table),
            cell(&r.with_table),
            if ok { "yes" } else { "**no**" }
        ));
    }
    let mut id = IdentErrors::default();
    for r in results {
        id.add(&r.tuning.model, &r.truth, limit_nm);
    }
    s.push_str(
        "\nIdentification against the emulator's truth, over every plant above (and every member): error in % of \
         the true value (gravity: in % of one drive's torque limit).\n\n\
         | quantity | estimates | median abs error (%) | p90 abs error (%) | worst (%) |\n|---|---|---|---|---|\n",
    );
    for (what, errs) in &id.rows {
        let abs: Vec<f64> = errs.iter().map(|e| e.abs()).collect();
        let worst = errs.iter().copied().fold(0.0f64, |m, e| if e.abs() > m.abs() { e } else { m });
        s.push_str(&format!(
            "| {what} | {} | {:.1} | {:.1} | {:+.1} |\n",
            abs.len(),
            tandem_proto::evaluate::quantile(&abs, 0.5),
            tandem_proto::evaluate::quantile(&abs, 0.9),
            worst
        ));
    }
    s.push_str(
        "\n| plant | tune: experiments on the axis (s) | tune wall (s) | calibrate: positionings, wall (s) | \
         evaluate 3 x targets, wall (s) |\n|---|---|---|---|---|\n",
    );
    for r in results {
        s.push_str(&format!(
            "| {} | {:.1} | {:.1} | {}, {:.1} | {:.1} |\n",
            r.source,
            r.tuning.experiment_s,
            r.tune_wall_s,
            r.calibration_positionings,
            r.calibrate_wall_s,
            r.evaluate_wall_s
        ));
    }
    s
}

/// The heading of the section [`replace_section`] owns in results.md.
pub const SECTION_HEADING: &str = "## Tuning on plants the project has not seen (issue 14)";

/// The whole tuning section of results.md.
pub fn section(
    results: &[PlantResult],
    failures: &[(String, String)],
    count_deg: f64,
    limit_nm: f64,
    p: &SuiteParams,
    wall_s: f64,
) -> String {
    let mut failed = String::new();
    if !failures.is_empty() {
        failed.push_str("\nPlants the suite could not finish, and why:\n\n");
        for (source, why) in failures {
            failed.push_str(&format!("- {source}: {why}\n"));
        }
    }
    let grid = &p.job.grid_rad;
    let (lo, hi) =
        (grid.first().copied().unwrap_or(0.0).to_degrees(), grid.last().copied().unwrap_or(0.0).to_degrees());
    format!(
        "{SECTION_HEADING}\n\nGenerated by `tandem-calibrate suite` ({} plants, {:.0} s wall on {} threads, stepped time). \
         For each plant: the untuned config as a user writes it (config/sim.toml's gains, eps 0.75 of the largest gap) \
         evaluated as it is; then `tune` (identification experiments on the bus, then eps and every gain chosen from \
         the model); a calibration with the tuned gains ({} points over {lo:.1}..{hi:.1} deg, {} repeats, eps {}); then {} random targets in [5, 90] deg with `single` (the paper's PID baseline \
         with the tuned gains), the tuned law without its table and with it. sd in output-encoder counts (one count is \
         {count_deg:.5} deg); settle is from the end of the motion profile until the output stays within 3 counts of \
         the target, in ms; unsettled ones (still outside at the end of the 3 s window) count with the time they \
         had.\n\n{}{failed}",
        results.len() + failures.len(),
        wall_s,
        p.threads,
        grid.len(),
        p.job.repeats,
        eps_words(&p.eps_scales),
        p.targets,
        markdown(results, count_deg, limit_nm)
    )
}

/// The calibration's eps candidates in words.
fn eps_words(scales: &[f64]) -> String {
    match scales {
        [k] if *k == 1.0 => "the tuned eps alone".to_string(),
        _ => format!(
            "candidates x{} of the tuned eps",
            scales.iter().map(|k| format!("{k}")).collect::<Vec<_>>().join(", x")
        ),
    }
}

/// The tuning section of a results.md text, if it has one (from its heading to the next `## `).
pub fn section_of(text: &str) -> Option<&str> {
    let start = text.find(SECTION_HEADING)?;
    let after = start + SECTION_HEADING.len();
    let end = text[after..].find("\n## ").map_or(text.len(), |i| after + i + 1);
    Some(&text[start..end])
}

/// Put `section` in place of the tuning section of the markdown file at `path` (from its
/// heading to the next `## ` heading), or append it; the rest of the file is kept.
pub fn replace_section(path: &std::path::Path, section: &str) -> Result<(), String> {
    let old = std::fs::read_to_string(path).unwrap_or_default();
    let new = match old.find(SECTION_HEADING) {
        Some(start) => {
            let after = start + SECTION_HEADING.len();
            let end = old[after..].find("\n## ").map_or(old.len(), |i| after + i + 1);
            format!("{}{}\n{}", &old[..start], section.trim_end(), &old[end..])
        }
        None if old.is_empty() => section.to_string(),
        None => format!("{}\n\n{}", old.trim_end(), section),
    };
    std::fs::write(path, new).map_err(|e| format!("{}: {e}", path.display()))
}

/// The model as text, one estimate a line (with the truth beside it when given).
pub fn model_text(m: &PlantModel, truth: Option<&PlantModel>) -> String {
    let mut s = String::new();
    let mut line = |what: String, f: Estimate, t: Option<Estimate>, unit: &str, scale: f64| {
        let found = format!("{:>12.5} +- {:<10.5}", f.value * scale, f.sd * scale);
        match t {
            // A true 0 (no gravity) has no relative error: the difference instead.
            Some(t) if t.value == 0.0 => s.push_str(&format!(
                "{what:34} {found} {unit:8} truth {:>12.5} (off by {:+.5})\n",
                t.value * scale,
                (f.value - t.value) * scale
            )),
            Some(t) => {
                let err = 100.0 * (f.value - t.value) / t.value.abs();
                s.push_str(&format!("{what:34} {found} {unit:8} truth {:>12.5} ({err:+.1} %)\n", t.value * scale));
            }
            None => s.push_str(&format!("{what:34} {found} {unit}\n")),
        }
    };
    let deg = 180.0 / std::f64::consts::PI;
    for (i, a) in m.actuators.iter().enumerate() {
        let t = truth.and_then(|t| t.actuators.get(i));
        line(format!("drive {i} inertia"), a.inertia_kgm2, t.map(|t| t.inertia_kgm2), "kg m2", 1.0);
        let (f, tf) = (&a.friction, t.map(|t| t.friction));
        line(format!("drive {i} Coulomb +"), f.coulomb_pos_nm, tf.map(|t| t.coulomb_pos_nm), "Nm", 1.0);
        line(format!("drive {i} Coulomb -"), f.coulomb_neg_nm, tf.map(|t| t.coulomb_neg_nm), "Nm", 1.0);
        line(format!("drive {i} stiction +"), f.stiction_pos_nm, tf.map(|t| t.stiction_pos_nm), "Nm", 1.0);
        line(format!("drive {i} stiction -"), f.stiction_neg_nm, tf.map(|t| t.stiction_neg_nm), "Nm", 1.0);
        line(format!("drive {i} viscous"), f.viscous_nms_per_rad, tf.map(|t| t.viscous_nms_per_rad), "Nms/rad", 1.0);
        line(format!("drive {i} backlash"), a.backlash_rad, t.map(|t| t.backlash_rad), "deg", deg);
        line(
            format!("drive {i} mesh stiffness"),
            a.mesh_stiffness_nm_per_rad,
            t.map(|t| t.mesh_stiffness_nm_per_rad),
            "Nm/rad",
            1.0,
        );
        line(
            format!("drive {i} encoder dead zone"),
            a.encoder_dead_zone_rad,
            t.map(|t| t.encoder_dead_zone_rad),
            "deg",
            deg,
        );
    }
    let (o, t) = (&m.output, truth.map(|t| &t.output));
    line("output inertia".into(), o.inertia_kgm2, t.map(|t| t.inertia_kgm2), "kg m2", 1.0);
    line("output Coulomb +".into(), o.friction.coulomb_pos_nm, t.map(|t| t.friction.coulomb_pos_nm), "Nm", 1.0);
    line("output Coulomb -".into(), o.friction.coulomb_neg_nm, t.map(|t| t.friction.coulomb_neg_nm), "Nm", 1.0);
    line("output stiction +".into(), o.friction.stiction_pos_nm, t.map(|t| t.friction.stiction_pos_nm), "Nm", 1.0);
    line("output stiction -".into(), o.friction.stiction_neg_nm, t.map(|t| t.friction.stiction_neg_nm), "Nm", 1.0);
    line(
        "output viscous".into(),
        o.friction.viscous_nms_per_rad,
        t.map(|t| t.friction.viscous_nms_per_rad),
        "Nms/rad",
        1.0,
    );
    line("output gravity".into(), o.gravity_nm, t.map(|t| t.gravity_nm), "Nm", 1.0);
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_tuning_section_is_replaced_in_place_and_the_rest_kept() {
        let dir = std::env::temp_dir().join(format!("tandem-suite-md-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap_or_else(|e| panic!("{e}"));
        let path = dir.join("results.md");
        let one = format!("{SECTION_HEADING}\n\nfirst\n");
        let two = format!("{SECTION_HEADING}\n\nsecond\n");
        std::fs::write(&path, "# Title\n\n## A\n\na\n").unwrap_or_else(|e| panic!("{e}"));
        replace_section(&path, &one).unwrap_or_else(|e| panic!("{e}"));
        let text = std::fs::read_to_string(&path).unwrap_or_default();
        assert!(text.starts_with("# Title\n\n## A\n\na\n") && text.ends_with("first\n"), "appended: {text}");
        // In the middle: the part after it stays.
        std::fs::write(&path, format!("# T\n\n{one}\n## B\n\nb\n")).unwrap_or_else(|e| panic!("{e}"));
        replace_section(&path, &two).unwrap_or_else(|e| panic!("{e}"));
        let text = std::fs::read_to_string(&path).unwrap_or_default();
        assert!(text.contains("second") && !text.contains("first") && text.ends_with("## B\n\nb\n"), "{text}");
        assert_eq!(section_of(&text).map(str::trim_end), Some(two.trim_end()));
        assert_eq!(section_of("# nothing\n"), None);
        std::fs::remove_dir_all(&dir).ok();
    }
}
