//! tandem-calibrate: learn eps(y*) and delta(y*) on the embedded emulator in stepped time,
//! evaluate a calibration over random targets, and reproduce the paper's figures.

use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;
use std::time::Instant;

use anyhow::{Context, Result, anyhow, bail};
use clap::{Parser, Subcommand};
use tandem_daemon::calibration::Table;
use tandem_daemon::calibration::bench::{self, Law, Outcome, Stats, Window};
use tandem_daemon::calibration::file::{
    CalibrationFile, FitParams, apply_tuning, load_configured, load_for_config, tuned_configured,
};
use tandem_daemon::calibration::job::{Approach, EpsSearch, JobParams, Progress};
use tandem_daemon::calibration::mlp::MlpParams;
use tandem_daemon::calibration::suite;
use tandem_daemon::config::Config;
use tandem_daemon::telemetry::Mode;

#[derive(Parser, Debug)]
#[command(
    name = "tandem-calibrate",
    version,
    about = "Learn the preload eps(y*) and the delta feed-forward delta(y*) of a tandem axis by repeated positioning \
             (paper sections 5-6), on the embedded emulator in stepped time; evaluate a calibration; reproduce the paper.",
    after_help = "Examples:\n  tandem-calibrate calibrate --config config/sim.toml --out config/calibration-sim.toml\n  \
                  tandem-calibrate calibrate --config config/sim.toml --out cal.toml --paper-grid --repeats 30\n  \
                  tandem-calibrate calibrate --config config/sim.toml --out cal-dir.toml --paper-grid --repeats 15 --per-direction\n  \
                  tandem-calibrate evaluate --config config/sim.toml --calibration cal.toml --targets 1000 --seed 7 --plot hist.png\n  \
                  tandem-calibrate identify --config config/sim.toml --out model.toml --truth\n  \
                  tandem-calibrate paper --out docs/ --plants config/sim-plant-b.toml,config/sim-3drives.toml"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(clap::Args, Debug, Clone)]
struct CalArgs {
    /// Reference grid START:STOP:STEP in degrees.
    #[arg(long, default_value = "5:90:5", value_name = "START:STOP:STEP")]
    grid: String,
    /// The paper's grid, 5:90:0.5 (171 points); overrides --grid.
    #[arg(long)]
    paper_grid: bool,
    /// eps candidates in degrees (the paper's least-variance pick), comma separated.
    #[arg(long, default_value = "0.3,0.5,0.75,1.0,1.3,1.8", value_name = "DEG,...")]
    eps_candidates: String,
    /// Golden-section search of the spread instead: LO:HI:EVALUATIONS in degrees.
    #[arg(long, value_name = "LO:HI:N")]
    golden: Option<String>,
    /// Positionings per eps trial.
    #[arg(long, default_value_t = 10)]
    repeats: usize,
    /// Approach directions, cycled over the repeats: below, above (comma separated).
    #[arg(long, default_value = "below,above")]
    approach: String,
    /// Distance of the approach point from the target, degrees.
    #[arg(long, default_value_t = 2.0)]
    approach_distance_deg: f64,
    /// Spline breakpoints, ends included (clamped to points - 2, which interpolates).
    #[arg(long, default_value_t = 60)]
    knots: usize,
    /// MLP hidden units.
    #[arg(long, default_value_t = 12)]
    mlp_hidden: usize,
    /// MLP back-propagation iterations.
    #[arg(long, default_value_t = 35_000)]
    mlp_iterations: usize,
    /// The fit the file tells the daemon to use.
    #[arg(long, default_value = "spline", value_parser = ["spline", "mlp"])]
    model: String,
    /// Emulator seed (the plant's friction ripple depends on it; keep it for evaluation).
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Emulator threads (the grid is split; each thread runs its own emulator of the same plant).
    #[arg(long, default_value_t = 2)]
    jobs: usize,
    /// Also learn delta per approach direction: the job runs twice, every positioning from below,
    /// then every one from above (twice the positionings; needs eps candidates, not --golden).
    #[arg(long)]
    per_direction: bool,
}

#[derive(Subcommand, Debug)]
enum Cmd {
    /// Measure eps and delta on a grid and write a calibration file (spline and MLP fits).
    Calibrate {
        /// Config with a `[plant]` (default: the embedded config/sim.toml).
        #[arg(long)]
        config: Option<PathBuf>,
        /// Calibration file to write.
        #[arg(long)]
        out: PathBuf,
        #[command(flatten)]
        cal: CalArgs,
    },
    /// Position at N random targets in [5, 90] deg and report the error of the true output:
    /// mean, variance, standard deviation, max, time to settle, and a histogram (paper fig. 7).
    Evaluate {
        #[arg(long)]
        config: Option<PathBuf>,
        /// Calibration file (default: the config's axis.calibration_file, if any).
        #[arg(long)]
        calibration: Option<PathBuf>,
        /// Use this fit of the file instead of the one it names.
        #[arg(long, value_parser = ["spline", "mlp"])]
        model: Option<String>,
        /// Ignore the file's per-direction delta (use the one delta per target).
        #[arg(long)]
        no_direction: bool,
        #[arg(long, default_value_t = 200)]
        targets: usize,
        /// Seed of the targets and of the emulator.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Control mode (default: the config's).
        #[arg(long, value_parser = ["single", "preload", "preload_bias"])]
        mode: Option<String>,
        /// paper: pure eq. 15 (delta_kp = delta_kd_s = 0); config: the config's gains.
        #[arg(long, default_value = "config", value_parser = ["config", "paper"])]
        law: String,
        /// No eq. 15 integral (alpha = 0, and no P/D on delta): the table alone.
        #[arg(long)]
        no_integral: bool,
        /// Write the histogram as a PNG.
        #[arg(long)]
        plot: Option<PathBuf>,
        #[arg(long, default_value_t = 2)]
        jobs: usize,
    },
    /// Identify the axis from experiments on the bus (gap shuttles, axis breakaway, sweeps) in
    /// stepped time on the config's emulated plant; print every estimate with its sd and write
    /// the plant model as TOML.
    Identify {
        #[arg(long)]
        config: Option<PathBuf>,
        /// Plant model to write (TOML).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Also print the emulator's true values beside the estimates (comparison only).
        #[arg(long)]
        truth: bool,
        /// Repeats of every experiment, at as many places along the range.
        #[arg(long, default_value_t = 4)]
        repeats: usize,
        /// Emulator seed.
        #[arg(long, default_value_t = 1)]
        seed: u64,
    },
    /// Draw the error histogram (the paper's Fig. 7) of a `tandemctl --json evaluate` report
    /// as a PNG (tandemctl itself links no plotting library).
    PlotEvaluation {
        /// The JSON report of `tandemctl --json evaluate`.
        report: PathBuf,
        /// The PNG to write.
        #[arg(long)]
        out: PathBuf,
    },
    /// Reproduce the paper (figs. 3, 4, 5 and 7) and the comparisons beyond it; writes
    /// results.md and img/*.png under DIR.
    Paper {
        #[arg(long)]
        config: Option<PathBuf>,
        /// Output directory (docs/).
        #[arg(long)]
        out: PathBuf,
        /// Repeats per grid point of the full calibration (the paper: 30).
        #[arg(long, default_value_t = 30)]
        repeats: usize,
        /// Grid step of the full calibration, deg (the paper: 0.5).
        #[arg(long, default_value_t = 0.5)]
        step_deg: f64,
        /// Random targets for fig. 7 (the paper: 1000).
        #[arg(long, default_value_t = 1000)]
        targets: usize,
        #[arg(long, default_value_t = 2)]
        jobs: usize,
        /// Also write the full calibration (paper's pick) to this file.
        #[arg(long)]
        save_calibration: Option<PathBuf>,
        /// Other plants (configs with a `[plant]` section) to calibrate with the same job and compare with
        /// the default, in output-encoder counts (issue #6, "other plants"); comma separated.
        #[arg(long, value_delimiter = ',', value_name = "CONFIG,...")]
        plants: Vec<PathBuf>,
    },
    /// Identify the axis (experiments on the bus: torque steps in the backlash, breakaways, sweeps)
    /// and choose eps and every gain from what was found; write a calibration file holding only
    /// that tuning (`tandemctl calibration load` puts it in force).
    Tune {
        /// Config with a `[plant]` (default: the embedded config/sim.toml).
        #[arg(long)]
        config: Option<PathBuf>,
        /// Calibration file to write.
        #[arg(long)]
        out: PathBuf,
        /// Emulator seed.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Also print the emulator's truth beside every estimate.
        #[arg(long)]
        truth: bool,
    },
    /// The tuning suite (issue 14): for each plant, evaluate the untuned config, tune, calibrate
    /// with the tuned gains, evaluate single, the tuned law without the table and with it; write
    /// the tables into the tuning section of DIR/results.md (the rest of the file is kept).
    Suite {
        /// Seeds of the plant family (`tandem-sim family`), START..=END or a list.
        #[arg(long, value_name = "A..B|A,B,...", default_value = "1..20")]
        family: String,
        /// Configs to run as well, before the family (e.g. the default plant).
        #[arg(long, value_delimiter = ',', value_name = "CONFIG,...")]
        plants: Vec<PathBuf>,
        /// Also the embedded default plant (config/sim.toml), first.
        #[arg(long)]
        default_plant: bool,
        /// Random targets per evaluated variant.
        #[arg(long, default_value_t = 1000)]
        targets: usize,
        /// The calibration's grid START:STOP:STEP (deg) and repeats per eps candidate.
        #[arg(long, default_value = "5:90:2.5", value_name = "START:STOP:STEP")]
        grid: String,
        #[arg(long, default_value_t = 10)]
        repeats: usize,
        /// The calibration's eps candidates, as multiples of the tuned eps (default: the tuned
        /// eps alone, as `tandemctl calibrate` after a tune; see `EpsSearch::around_deg`).
        #[arg(long, value_delimiter = ',', default_value = "1")]
        eps_scales: Vec<f64>,
        /// Where results.md is (its tuning section is replaced).
        #[arg(long)]
        out: Option<PathBuf>,
        #[arg(long, default_value_t = 2)]
        jobs: usize,
    },
}

/// `A..B` (inclusive) or `A,B,...`.
fn seeds(s: &str) -> Result<Vec<u64>> {
    if let Some((a, b)) = s.split_once("..") {
        let (a, b): (u64, u64) = (a.trim().parse().context("--family")?, b.trim().parse().context("--family")?);
        if b < a {
            bail!("--family: {a}..{b} is empty");
        }
        return Ok((a..=b).collect());
    }
    s.split(',').map(|x| x.trim().parse::<u64>().with_context(|| format!("--family: {x}"))).collect()
}

/// The config; a calibration file it names is loaded and checked too (refused like a bad
/// config), see [`load_with_table`].
fn load_config(path: &Option<PathBuf>) -> Result<Config> {
    load_with_table(path).map(|(cfg, _)| cfg)
}

/// The config and the table its `axis.calibration_file` names, if any, with that file's tuning
/// in force (as tandemd starts).
fn load_with_table(path: &Option<PathBuf>) -> Result<(Config, Option<Table>)> {
    let cfg = match path {
        Some(p) => Config::from_path(p).map_err(|e| anyhow!("{}", e.0)),
        None => Config::embedded().map_err(|e| anyhow!("{}", e.0)),
    }?;
    let cfg = tuned_configured(&cfg).map_err(|e| anyhow!(e))?;
    let table = load_configured(&cfg).map_err(|e| anyhow!(e))?;
    Ok((cfg, table))
}

fn triple(s: &str, what: &str) -> Result<(f64, f64, f64)> {
    let v: Vec<f64> = s
        .split(':')
        .map(|x| x.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .with_context(|| format!("{what}: {s}"))?;
    match v[..] {
        [a, b, c] => Ok((a, b, c)),
        _ => bail!("{what}: expected A:B:C, got {s}"),
    }
}

fn job_params(a: &CalArgs) -> Result<JobParams> {
    let (start, stop, step) = if a.paper_grid { (5.0, 90.0, 0.5) } else { triple(&a.grid, "--grid")? };
    let eps = match &a.golden {
        Some(g) => {
            let (lo, hi, n) = triple(g, "--golden")?;
            EpsSearch::Golden { lo_rad: lo.to_radians(), hi_rad: hi.to_radians(), evaluations: n as usize }
        }
        None => EpsSearch::Candidates(
            a.eps_candidates
                .split(',')
                .map(|x| x.trim().parse::<f64>().map(f64::to_radians))
                .collect::<Result<_, _>>()
                .context("--eps-candidates")?,
        ),
    };
    let approaches = a
        .approach
        .split(',')
        .map(|x| Approach::parse(x.trim()).ok_or_else(|| anyhow!("--approach: {x} is not below or above")))
        .collect::<Result<_>>()?;
    Ok(JobParams {
        grid_rad: JobParams::grid_deg(start, stop, step),
        eps,
        repeats: a.repeats,
        approaches,
        approach_distance_rad: a.approach_distance_deg.to_radians(),
        ..JobParams::modest()
    })
}

fn fit_params(a: &CalArgs) -> FitParams {
    FitParams {
        n_knots: a.knots,
        mlp: MlpParams { hidden: a.mlp_hidden, iterations: a.mlp_iterations, ..MlpParams::default() },
        use_mlp: a.model == "mlp",
    }
}

/// Progress on stderr, at most twice a second.
fn progress_printer() -> impl Fn(&Progress) + Sync {
    let last = std::sync::Mutex::new(Instant::now());
    move |p: &Progress| {
        let Ok(mut l) = last.lock() else { return };
        if l.elapsed().as_millis() < 500 && p.positionings_done < p.positionings_total {
            return;
        }
        *l = Instant::now();
        let eta = p.eta.map_or("?".to_string(), |d| format!("{:.0} s", d.as_secs_f64()));
        eprint!(
            "\r  {:5.1} %  {}/{} positionings  elapsed {:.0} s  left {eta}     ",
            100.0 * p.positionings_done as f64 / p.positionings_total.max(1) as f64,
            p.positionings_done,
            p.positionings_total,
            p.elapsed.as_secs_f64()
        );
        if p.positionings_done >= p.positionings_total {
            eprintln!();
        }
    }
}

/// Calibrate once from below and once from above, with delta per direction.
fn calibrate_per_direction(
    cfg: &Config,
    job: &JobParams,
    fit: &FitParams,
    seed: u64,
    jobs: usize,
) -> Result<(CalibrationFile, f64)> {
    if matches!(job.eps, EpsSearch::Golden { .. }) {
        bail!("--per-direction needs eps candidates (both directions must try the same eps), not --golden");
    }
    let t0 = Instant::now();
    let cancel = AtomicBool::new(false);
    let mut runs = Vec::new();
    for dir in [Approach::Below, Approach::Above] {
        let one = JobParams { approaches: vec![dir], ..job.clone() };
        eprintln!("calibrating from {}: {} positionings on {} thread(s)", dir.name(), one.positionings(), jobs);
        let printer = progress_printer();
        runs.push(bench::calibrate(cfg, &one, seed, jobs, &cancel, &printer).map_err(|e| anyhow!(e))?);
    }
    let wall = t0.elapsed().as_secs_f64();
    let file = CalibrationFile::build_directional(cfg, job, &runs[0], &runs[1], fit, 2 * job.positionings(), wall)
        .map_err(|e| anyhow!("fit: {e}"))?;
    file.table(Some("spline"))
        .map_err(|e| anyhow!("the spline fit is not usable (with few grid points, try fewer --knots): {e}"))?;
    Ok((file, wall))
}

/// Calibrate; returns the file and the wall time.
fn calibrate(cfg: &Config, job: &JobParams, fit: &FitParams, seed: u64, jobs: usize) -> Result<(CalibrationFile, f64)> {
    eprintln!(
        "calibrating {} grid points x {} eps trials x {} repeats = {} positionings on {} thread(s)",
        job.grid_rad.len(),
        match &job.eps {
            EpsSearch::Candidates(c) => c.len(),
            EpsSearch::Golden { evaluations, .. } => *evaluations,
        },
        job.repeats,
        job.positionings(),
        jobs
    );
    let t0 = Instant::now();
    let cancel = AtomicBool::new(false);
    let printer = progress_printer();
    let results = bench::calibrate(cfg, job, seed, jobs, &cancel, &printer).map_err(|e| anyhow!(e))?;
    let wall = t0.elapsed().as_secs_f64();
    let file =
        CalibrationFile::build(cfg, job, &results, fit, job.positionings(), wall).map_err(|e| anyhow!("fit: {e}"))?;
    // The file must pass the same validation the daemon applies.
    file.table(Some("spline"))
        .map_err(|e| anyhow!("the spline fit is not usable (with few grid points, try fewer --knots): {e}"))?;
    Ok((file, wall))
}

fn print_stats(name: &str, s: &Stats, count_deg: f64) {
    println!(
        "{name:32} n {:4}  mean {:+.5} deg  var {:.3e} deg^2  sd {:.5} deg ({:.2} counts)  max {:.5} deg  settle p50 {:.3} p95 {:.3} max {:.3} s, {} unsettled",
        s.n,
        s.mean_deg,
        s.var_deg2,
        s.sd_deg,
        s.sd_deg / count_deg,
        s.max_abs_deg,
        s.settle_p50_s,
        s.settle_p95_s,
        s.settle_max_s,
        s.unsettled
    );
}

/// `plot-evaluation`: the histogram of a `tandemctl evaluate` report, over the range tandemctl
/// used for its text histogram.
fn plot_evaluation(report: &Path, out: &Path) -> Result<()> {
    let text = std::fs::read_to_string(report).with_context(|| format!("{}", report.display()))?;
    let r: tandem_proto::evaluate::Report = serde_json::from_str(&text)
        .with_context(|| format!("{}: not a tandemctl evaluate report", report.display()))?;
    let done: Vec<Outcome> = r.positionings.iter().map(|p| p.outcome()).collect();
    if done.is_empty() {
        bail!("{}: no positionings to plot", report.display());
    }
    let range = tandem_proto::evaluate::histogram_range_deg(&bench::stats(&done), r.count_deg);
    let fonts = tandem_daemon::calibration::plot::fonts();
    if !fonts.ok {
        eprintln!("warning: {}", tandem_daemon::calibration::plot::NO_FONT_HINT);
    }
    let title = format!("error on the output encoder, {} targets, mode {}", done.len(), r.mode);
    tandem_daemon::calibration::plot::histograms(out, &[(&title, &done)], range, &fonts)
        .map_err(|e| anyhow!("{}: {e}", out.display()))?;
    eprintln!("wrote {}", out.display());
    Ok(())
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    match cli.cmd {
        Cmd::Calibrate { config, out, cal } => {
            let cfg = load_config(&config)?;
            let (job, fit) = (job_params(&cal)?, fit_params(&cal));
            let (file, wall) = if cal.per_direction {
                calibrate_per_direction(&cfg, &job, &fit, cal.seed, cal.jobs)?
            } else {
                calibrate(&cfg, &job, &fit, cal.seed, cal.jobs)?
            };
            file.save(&out).map_err(|e| anyhow!(e))?;
            if let Some(s) = &file.spline {
                eprintln!(
                    "spline: {} knots, residual rms eps {:.4} deg, delta {:.4} deg",
                    s.n_knots, s.residual_rms_eps_deg, s.residual_rms_delta_deg
                );
            }
            if let Some(m) = &file.mlp {
                eprintln!(
                    "mlp: {} hidden, residual rms eps {:.4} deg, delta {:.4} deg",
                    m.hidden, m.residual_rms_eps_deg, m.residual_rms_delta_deg
                );
            }
            eprintln!("wrote {} in {wall:.1} s", out.display());
        }
        Cmd::Evaluate {
            config,
            calibration,
            model,
            no_direction,
            targets,
            seed,
            mode,
            law,
            no_integral,
            plot,
            jobs,
        } => {
            let (base, configured) = load_with_table(&config)?;
            // A file given here puts its tuning in force too, as `tandemctl calibration load`.
            let base = match &calibration {
                Some(p) => match CalibrationFile::read(p).map_err(|e| anyhow!(e))?.tuning {
                    Some(t) => apply_tuning(&base, &t).map_err(|e| anyhow!("{}: {e}", p.display()))?,
                    None => base,
                },
                None => base,
            };
            let mode = match mode.as_deref() {
                None => base.axis.mode,
                Some("single") => Mode::Single,
                Some("preload") => Mode::Preload,
                Some(_) => Mode::PreloadBias,
            };
            let mut l = if law == "paper" { Law::paper(mode) } else { Law { mode: Some(mode), ..Law::default() } };
            if no_integral {
                l = Law { mode: Some(mode), ..Law::table_alone() };
            }
            let cfg = bench::variant(&base, &l).map_err(|e| anyhow!(e))?;
            let table = match &calibration {
                Some(p) => Some(load_for_config(p, &cfg, model.as_deref()).map_err(|e| anyhow!(e))?),
                None => configured,
            };
            let table = if no_direction { table.map(|t| t.with_directional(None)) } else { table };
            let directional = table.as_ref().is_some_and(|t| t.directional().is_some());
            let trials = bench::random_trials(targets, seed, 5.0, 90.0, 3.0);
            let t0 = Instant::now();
            let out = bench::run_trials_parallel(&cfg, table.as_ref(), seed, &trials, &Window::default(), jobs)
                .map_err(|e| anyhow!(e))?;
            let s = bench::stats(&out);
            let count_deg = cfg.output_count_rad().to_degrees();
            let what = match (&table, directional) {
                (None, _) => "",
                (Some(_), false) => " + table",
                (Some(_), true) => " + table per direction",
            };
            print_stats(&format!("{}{what}", mode.name()), &s, count_deg);
            let range = (s.max_abs_deg * 1.05).max(count_deg * 5.0);
            print!("{}", bench::histogram_text(&out, 21, range));
            eprintln!("{} positionings in {:.1} s", out.len(), t0.elapsed().as_secs_f64());
            if let Some(p) = plot {
                let fonts = plot::fonts();
                plot::histograms(&p, &[("error", &out)], range, &fonts)?;
                eprintln!("wrote {}", p.display());
            }
        }
        Cmd::PlotEvaluation { report, out } => plot_evaluation(&report, &out)?,
        Cmd::Identify { config, out, truth, repeats, seed } => {
            use tandem_daemon::calibration::identify::{Plan, sim};
            let cfg = load_config(&config)?;
            let plan = Plan { repeats, ..Plan::default() };
            let run = sim::identify(&cfg, &plan, seed, &mut |p| eprintln!("  {p}")).map_err(|e| anyhow!(e))?;
            let t = if truth { Some(sim::truth(&cfg).map_err(|e| anyhow!(e))?) } else { None };
            print!("{}", sim::table(&run.model, t.as_deref()));
            println!(
                "experiments: {} cycles = {:.1} s on the axis (stepped); wall {:.1} s, estimation {:.2} s",
                run.recorded.cycles, run.stepped_s, run.wall_s, run.estimate_wall_s
            );
            if let Some(out) = out {
                let text = toml::to_string(&run.model).context("plant model to TOML")?;
                std::fs::write(&out, text).with_context(|| format!("{}", out.display()))?;
                eprintln!("wrote {}", out.display());
            }
        }
        Cmd::Tune { config, out, seed, truth } => {
            let cfg = load_config(&config)?;
            let cancel = AtomicBool::new(false);
            eprintln!("tuning {}: identification experiments in stepped time", cfg.source);
            let t = suite::tune_on_emulator(&cfg, seed, &cancel).map_err(|e| anyhow!(e))?;
            let truth = if truth { Some(suite::truth_model(&cfg).map_err(|e| anyhow!(e))?) } else { None };
            print!("{}", suite::model_text(&t.model, truth.as_ref()));
            println!("eps (deg): {:?}", t.eps_deg);
            for (k, v) in &t.control {
                println!("control.{k} = {v}");
            }
            for n in &t.notes {
                println!("note: {n}");
            }
            println!(
                "experiments: {:.1} s on the axis (what they take in real time on the live axis); {:.1} s wall",
                t.experiment_s, t.wall_s
            );
            CalibrationFile::tuning_only(&cfg, t).map_err(|e| anyhow!(e))?.save(&out).map_err(|e| anyhow!(e))?;
            eprintln!("wrote {}", out.display());
        }
        Cmd::Suite { family, plants, default_plant, targets, grid, repeats, eps_scales, out, jobs } => {
            let mut cfgs = Vec::new();
            if default_plant {
                cfgs.push(load_config(&None)?);
            }
            for p in &plants {
                cfgs.push(load_config(&Some(p.clone()))?);
            }
            for seed in seeds(&family)? {
                let text = tandem_sim::family::draw(seed);
                let c = Config::from_toml(&format!("family {seed}"), &text).map_err(|e| anyhow!("{}", e.0))?;
                cfgs.push(c);
            }
            let (a, b, c) = triple(&grid, "--grid")?;
            let p = suite::SuiteParams {
                targets,
                seed: 1,
                window: Window::default(),
                job: JobParams { grid_rad: JobParams::grid_deg(a, b, c), repeats, ..JobParams::modest() },
                // A third as many knots as points (the paper's 60 per 171): more interpolate the
                // points' noise and can ring out of range at the ends.
                fit: FitParams { n_knots: (JobParams::grid_deg(a, b, c).len() / 3).max(4), ..FitParams::default() },
                threads: jobs,
                eps_scales,
            };
            let cancel = AtomicBool::new(false);
            let t_all = Instant::now();
            let mut results = Vec::new();
            let mut failures: Vec<(String, String)> = Vec::new();
            for (k, cfg) in cfgs.iter().enumerate() {
                eprintln!("[{}/{}] {}", k + 1, cfgs.len(), cfg.source);
                let printer = progress_printer();
                let say = |m: &str| eprintln!("  {m}");
                let r = match suite::run_plant(cfg, &p, &cancel, &printer, &say) {
                    Ok(r) => r,
                    Err(e) => {
                        eprintln!("  FAILED: {e}");
                        failures.push((cfg.source.clone(), e));
                        continue;
                    }
                };
                eprintln!("  {}", suite::summary_line(&r, cfg.output_count_rad().to_degrees()));
                results.push(r);
            }
            let base = cfgs.first().ok_or_else(|| anyhow!("no plants"))?;
            let limit = base.axis.drives.first().map_or(10.0, |d| d.torque_limit_nm);
            let md = suite::section(
                &results,
                &failures,
                base.output_count_rad().to_degrees(),
                limit,
                &p,
                t_all.elapsed().as_secs_f64(),
            );
            match out {
                Some(dir) => {
                    let path = dir.join("results.md");
                    suite::replace_section(&path, &md).map_err(|e| anyhow!(e))?;
                    eprintln!("wrote the tuning section of {}", path.display());
                }
                None => print!("{md}"),
            }
        }
        Cmd::Paper { config, out, repeats, step_deg, targets, jobs, save_calibration, plants } => {
            let others = plants.iter().map(|p| load_config(&Some(p.clone()))).collect::<Result<Vec<_>>>()?;
            let p = PaperArgs { repeats, step_deg, n_targets: targets, jobs, save: save_calibration.as_deref() };
            paper(&load_config(&config)?, &out, &p, &others)?;
        }
    }
    Ok(())
}

struct Row {
    name: String,
    paper: String,
    stats: Stats,
}

struct PaperArgs<'a> {
    repeats: usize,
    step_deg: f64,
    n_targets: usize,
    jobs: usize,
    save: Option<&'a Path>,
}

/// One plant of the other-plants comparison: error sd in output-encoder counts.
struct PlantRow {
    source: String,
    what: String,
    table_alone: f64,
    paper_law: f64,
    tandem_law: f64,
    /// The same with the per-direction table.
    dir_table_alone: f64,
    dir_paper_law: f64,
    dir_tandem_law: f64,
    eps_deg: (f64, f64),
    wall_s: f64,
}

/// What a plant is, from its config: drives, backlash, friction, dead zone.
fn describe_plant(cfg: &Config) -> Result<String> {
    let p = tandem_daemon::embedded::plant_for(cfg).map_err(|e| anyhow!("{}", e.0))?;
    let a = p.params.actuators.first().ok_or_else(|| anyhow!("{}: no actuators", cfg.source))?;
    let o = &p.params.output;
    let eps: Vec<String> =
        cfg.axis.drives.iter().map(|d| format!("{:+}", (d.eps_rad.to_degrees() * 1e6).round() / 1e6)).collect();
    Ok(format!(
        "{} drives (eps {} deg), backlash {} deg, Coulomb/stiction {}/{} Nm (output {}/{}), dead zone {} deg",
        p.drives.len(),
        eps.join(" "),
        a.backlash_rad.to_degrees(),
        a.coulomb_nm,
        a.stiction_nm,
        o.coulomb_nm,
        o.stiction_nm,
        a.encoder_dead_zone_rad.to_degrees()
    ))
}

fn eps_range(f: &CalibrationFile) -> (f64, f64) {
    f.points.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), p| (lo.min(p.eps_deg), hi.max(p.eps_deg)))
}

fn paper(base: &Config, out: &Path, a: &PaperArgs<'_>, others: &[Config]) -> Result<()> {
    let PaperArgs { repeats, step_deg, n_targets, jobs, save } = *a;
    let t_all = Instant::now();
    std::fs::create_dir_all(out.join("img")).with_context(|| out.display().to_string())?;
    let fonts = plot::fonts();
    let count_deg = base.output_count_rad().to_degrees();
    let run = |cfg: &Config, table: Option<&Table>, trials: &[bench::Trial]| -> Result<(Vec<Outcome>, f64)> {
        let t0 = Instant::now();
        let o = bench::run_trials_parallel(cfg, table, 1, trials, &Window::default(), jobs).map_err(|e| anyhow!(e))?;
        Ok((o, t0.elapsed().as_secs_f64()))
    };
    let paper_law = |m: Mode| bench::variant(base, &Law::paper(m)).map_err(|e| anyhow!(e));
    let table_alone = bench::variant(base, &Law::table_alone()).map_err(|e| anyhow!(e))?;
    let mut log = String::new();

    // Figs. 3-5: [0, 20] deg every 2 deg, 30 repeats from 0, 45, 90 deg.
    let fig_targets: Vec<f64> = (0..=10).map(|k| 2.0 * k as f64).collect();
    let fig_trials = bench::figure_trials(&fig_targets, 30, &[0.0, 45.0, 90.0]);
    eprintln!("fig. 3 (single)");
    let (f3, _) = run(&paper_law(Mode::Single)?, None, &fig_trials)?;
    eprintln!("fig. 4 (preload, fixed eps)");
    let (f4, _) = run(&paper_law(Mode::Preload)?, None, &fig_trials)?;
    eprintln!("fig. 5: calibrating eps and delta at each of its targets (paper section 5)");
    let job5 = JobParams { grid_rad: JobParams::grid_deg(0.0, 20.0, 2.0), repeats: 30, ..JobParams::modest() };
    let (cal5, wall5) = calibrate(base, &job5, &FitParams::default(), 1, jobs)?;
    let t5 = cal5.table(Some("spline")).map_err(|e| anyhow!(e))?;
    eprintln!("fig. 5 (preload + delta from the table)");
    let (f5, _) = run(&table_alone, Some(&t5), &fig_trials)?;
    log.push_str(&format!("- Fig. 5 table: 11 points x 6 eps x 30 repeats, {wall5:.1} s wall\n"));
    for (name, o, file) in [
        ("Fig. 3: single", &f3, "fig3-single.png"),
        ("Fig. 4: preload, fixed eps", &f4, "fig4-preload.png"),
        ("Fig. 5: preload + delta (table)", &f5, "fig5-preload-delta.png"),
    ] {
        plot::scatter(&out.join("img").join(file), name, o, &fonts)?;
    }

    // Fig. 7: the full calibration, then 1000 random targets.
    let job = JobParams { grid_rad: JobParams::grid_deg(5.0, 90.0, step_deg), repeats, ..JobParams::modest() };
    let (cal, wall) = calibrate(base, &job, &FitParams::default(), 1, jobs)?;
    if let Some(p) = save {
        cal.save(p).map_err(|e| anyhow!(e))?;
    }
    log.push_str(&format!(
        "- full calibration (paper's pick): {} points x 6 eps x {repeats} repeats = {} positionings, {wall:.1} s wall on {jobs} threads\n",
        job.grid_rad.len(),
        job.positionings()
    ));
    let gjob = JobParams {
        eps: EpsSearch::Golden { lo_rad: 0.2f64.to_radians(), hi_rad: 2.0f64.to_radians(), evaluations: 6 },
        ..job.clone()
    };
    let (gcal, gwall) = calibrate(base, &gjob, &FitParams::default(), 1, jobs)?;
    log.push_str(&format!(
        "- full calibration (golden section, 6 evaluations): {} positionings, {gwall:.1} s wall\n",
        gjob.positionings()
    ));
    let geps: Vec<f64> = gcal.points.iter().map(|p| p.eps_deg).collect();
    log.push_str(&format!(
        "- golden-section eps: {:.3} .. {:.3} deg (mean {:.3}); the paper's pick chose {:.3} .. {:.3} deg\n",
        geps.iter().copied().fold(f64::INFINITY, f64::min),
        geps.iter().copied().fold(f64::NEG_INFINITY, f64::max),
        geps.iter().sum::<f64>() / geps.len().max(1) as f64,
        cal.points.iter().map(|p| p.eps_deg).fold(f64::INFINITY, f64::min),
        cal.points.iter().map(|p| p.eps_deg).fold(f64::NEG_INFINITY, f64::max),
    ));
    let spline = cal.table(Some("spline")).map_err(|e| anyhow!(e))?;
    let mlp = cal.table(Some("mlp")).map_err(|e| anyhow!(e))?;
    let gspline = gcal.table(Some("spline")).map_err(|e| anyhow!(e))?;
    // Per approach direction, at the same cost: half the repeats from below, half from above.
    let djob = JobParams { repeats: (repeats / 2).max(2), ..job.clone() };
    let (dcal, dwall) = calibrate_per_direction(base, &djob, &FitParams::default(), 1, jobs)?;
    log.push_str(&format!(
        "- full calibration per direction: {} points x 6 eps x {} repeats from below, the same from above = {} positionings, {dwall:.1} s wall\n",
        djob.grid_rad.len(),
        djob.repeats,
        2 * djob.positionings()
    ));
    let (de0, de1) = eps_range(&dcal);
    log.push_str(&format!("- per-direction eps (least pooled within-direction spread): {de0:.3} .. {de1:.3} deg\n"));
    let dspline = dcal.table(Some("spline")).map_err(|e| anyhow!(e))?;
    plot::fit(&out.join("img").join("fig6-spline.png"), &cal, &spline, &mlp, &fonts)?;

    let trials = bench::random_trials(n_targets, 2026, 5.0, 90.0, 3.0);
    let tandem_bias =
        bench::variant(base, &Law { mode: Some(Mode::PreloadBias), ..Law::default() }).map_err(|e| anyhow!(e))?;
    let variants: Vec<(&str, &str, Config, Option<&Table>)> = vec![
        ("single (paper's law)", "spread of Fig. 3 (no number given)", paper_law(Mode::Single)?, None),
        ("preload, fixed eps", "Fig. 4 (no number given)", paper_law(Mode::Preload)?, None),
        ("MLP table alone", "0.0204", table_alone.clone(), Some(&mlp)),
        ("spline table alone", "0.0087", table_alone.clone(), Some(&spline)),
        ("spline table alone (golden-section eps)", "-", table_alone.clone(), Some(&gspline)),
        ("eq. 15 integral alone (paper's law)", "-", paper_law(Mode::PreloadBias)?, None),
        ("spline table + eq. 15 integral (paper's law)", "-", paper_law(Mode::PreloadBias)?, Some(&spline)),
        ("tandem law: integral + P + D, no table", "-", tandem_bias.clone(), None),
        ("tandem law + spline table", "-", tandem_bias.clone(), Some(&spline)),
        ("spline table alone, delta per direction", "-", table_alone.clone(), Some(&dspline)),
        (
            "spline table per direction + eq. 15 integral (paper's law)",
            "-",
            paper_law(Mode::PreloadBias)?,
            Some(&dspline),
        ),
        ("tandem law + spline table per direction", "-", tandem_bias, Some(&dspline)),
    ];
    let mut rows = Vec::new();
    let mut hist: Vec<(String, Vec<Outcome>)> = Vec::new();
    for (name, p, cfg, table) in &variants {
        eprintln!("fig. 7 evaluation: {name}");
        let (o, w) = run(cfg, *table, &trials)?;
        let s = bench::stats(&o);
        print_stats(name, &s, count_deg);
        log.push_str(&format!("- evaluation \"{name}\": {} positionings, {w:.1} s wall\n", o.len()));
        rows.push(Row { name: name.to_string(), paper: p.to_string(), stats: s });
        hist.push((name.to_string(), o));
    }
    let pick = |n: &str| hist.iter().find(|(k, _)| k == n).map(|(_, o)| o.as_slice()).unwrap_or(&[]);
    let max_of = |o: &[Outcome]| o.iter().fold(0.0f64, |m, x| m.max(x.error_rad.to_degrees().abs()));
    let range = (max_of(pick("MLP table alone")).max(max_of(pick("spline table alone"))) * 1.05).max(0.01);
    plot::histograms(
        &out.join("img").join("fig7-mlp-vs-spline.png"),
        &[("(a) MLP table alone", pick("MLP table alone")), ("(b) spline table alone", pick("spline table alone"))],
        range,
        &fonts,
    )?;
    for (file, a, b) in [
        ("beyond-paper-law.png", "eq. 15 integral alone (paper's law)", "spline table + eq. 15 integral (paper's law)"),
        ("beyond-tandem-law.png", "tandem law: integral + P + D, no table", "tandem law + spline table"),
    ] {
        let range = (max_of(pick(a)).max(max_of(pick(b))) * 1.05).max(0.005);
        plot::histograms(&out.join("img").join(file), &[(a, pick(a)), (b, pick(b))], range, &fonts)?;
    }
    let fig_stats = [
        ("Fig. 3 single", bench::stats(&f3)),
        ("Fig. 4 preload, fixed eps", bench::stats(&f4)),
        ("Fig. 5 preload + delta", bench::stats(&f5)),
    ];
    // Other plants: the same job (grid, candidates, repeats, fits), the same targets.
    let sd_of = |name: &str| rows.iter().find(|r| r.name == name).map_or(f64::NAN, |r| r.stats.sd_deg / count_deg);
    let mut plant_rows = vec![PlantRow {
        source: base.source.clone(),
        what: describe_plant(base)?,
        table_alone: sd_of("spline table alone"),
        paper_law: sd_of("spline table + eq. 15 integral (paper's law)"),
        tandem_law: sd_of("tandem law + spline table"),
        dir_table_alone: sd_of("spline table alone, delta per direction"),
        dir_paper_law: sd_of("spline table per direction + eq. 15 integral (paper's law)"),
        dir_tandem_law: sd_of("tandem law + spline table per direction"),
        eps_deg: eps_range(&cal),
        wall_s: wall,
    }];
    for other in others {
        eprintln!("other plant: {}", other.source);
        let (c, w) = calibrate(other, &job, &FitParams::default(), 1, jobs)?;
        let t = c.table(Some("spline")).map_err(|e| anyhow!(e))?;
        let (dc, _) = calibrate_per_direction(other, &djob, &FitParams::default(), 1, jobs)?;
        let dt = dc.table(Some("spline")).map_err(|e| anyhow!(e))?;
        let count = other.output_count_rad().to_degrees();
        let mut sd = |law: &Law, table: &Table| -> Result<f64> {
            let cfg = bench::variant(other, law).map_err(|e| anyhow!(e))?;
            let (o, ew) = run(&cfg, Some(table), &trials)?;
            log.push_str(&format!("- evaluation on {}: {} positionings, {ew:.1} s wall\n", other.source, o.len()));
            Ok(bench::stats(&o).sd_deg / count)
        };
        let tandem = Law { mode: Some(Mode::PreloadBias), ..Law::default() };
        let row = PlantRow {
            source: other.source.clone(),
            what: describe_plant(other)?,
            table_alone: sd(&Law::table_alone(), &t)?,
            paper_law: sd(&Law::paper(Mode::PreloadBias), &t)?,
            tandem_law: sd(&tandem, &t)?,
            dir_table_alone: sd(&Law::table_alone(), &dt)?,
            dir_paper_law: sd(&Law::paper(Mode::PreloadBias), &dt)?,
            dir_tandem_law: sd(&tandem, &dt)?,
            eps_deg: eps_range(&c),
            wall_s: w,
        };
        eprintln!(
            "  sd (counts): table alone {:.2}, paper law {:.2}, tandem law {:.2}",
            row.table_alone, row.paper_law, row.tandem_law
        );
        log.push_str(&format!(
            "- full calibration of {}: {} positionings, {w:.1} s wall\n",
            other.source,
            job.positionings()
        ));
        plant_rows.push(row);
    }
    let md = results_md(base, &rows, &fig_stats, &cal, &log, t_all.elapsed().as_secs_f64(), &plant_rows);
    // The tuning suite's section (tandem-calibrate suite) is kept as it is.
    let path = out.join("results.md");
    let kept = std::fs::read_to_string(&path).ok().and_then(|old| suite::section_of(&old).map(str::to_owned));
    let md = match kept {
        Some(section) => format!("{}\n\n{}\n", md.trim_end(), section.trim_end()),
        None => md,
    };
    std::fs::write(&path, md).with_context(|| path.display().to_string())?;
    eprintln!("wrote {} in {:.0} s", out.join("results.md").display(), t_all.elapsed().as_secs_f64());
    Ok(())
}

fn results_md(
    base: &Config,
    rows: &[Row],
    figs: &[(&str, Stats)],
    cal: &CalibrationFile,
    log: &str,
    total_s: f64,
    plants: &[PlantRow],
) -> String {
    let count_deg = base.output_count_rad().to_degrees();
    let mut s = String::new();
    s.push_str("# The paper reproduced on the emulator\n\n");
    s.push_str(&format!(
        "Generated by `tandem-calibrate paper --out docs/{}` on `{}` ({}), {} UTC, in {:.0} s wall. \
         Errors are the plant's true output minus the target after 3 s, in degrees; variances in deg^2; \
         one output-encoder count is {:.5} deg. \"Settle\" is the time from the move command until the \
         output encoder stays within 3 counts of its final reading. The paper's law means delta_kp = \
         delta_kd_s = 0 (pure eq. 15); the table alone means alpha = 0 too.\n\n",
        if plants.len() > 1 {
            format!(" --plants {}", plants[1..].iter().map(|p| p.source.as_str()).collect::<Vec<_>>().join(","))
        } else {
            String::new()
        },
        base.source,
        tandem_daemon::calibration::file::fnv1a_hex(&base.text),
        cal.created,
        total_s,
        count_deg
    ));
    s.push_str("## Figs. 3-5: [0, 20] deg every 2 deg, 30 repeats from 0, 45 and 90 deg\n\n");
    s.push_str("| figure | mean (deg) | variance (deg^2) | sd (deg) | max abs (deg) | settle mean / max (s) |\n|---|---|---|---|---|---|\n");
    for (n, st) in figs {
        s.push_str(&format!(
            "| {n} | {:+.5} | {:.3e} | {:.5} | {:.5} | {:.3} / {:.3} |\n",
            st.mean_deg, st.var_deg2, st.sd_deg, st.max_abs_deg, st.settle_mean_s, st.settle_max_s
        ));
    }
    s.push_str(
        "\n![fig3](img/fig3-single.png)\n![fig4](img/fig4-preload.png)\n![fig5](img/fig5-preload-delta.png)\n\n",
    );
    s.push_str(&format!(
        "## Fig. 7: {} random targets in [5, 90] deg\n\nCalibration: {} points, {} repeats, {} knots.\n\n",
        rows.first().map_or(0, |r| r.stats.n),
        cal.points.len(),
        cal.search.repeats,
        cal.spline.as_ref().map_or(0, |sp| sp.n_knots)
    ));
    s.push_str("| variant | paper variance (deg^2) | tandem variance (deg^2) | sd (deg) | sd (counts) | mean (deg) | max abs (deg) | settle mean / max (s) |\n|---|---|---|---|---|---|---|---|\n");
    for r in rows {
        let st = &r.stats;
        s.push_str(&format!(
            "| {} | {} | {:.3e} | {:.5} | {:.2} | {:+.5} | {:.5} | {:.3} / {:.3} |\n",
            r.name,
            r.paper,
            st.var_deg2,
            st.sd_deg,
            st.sd_deg / count_deg,
            st.mean_deg,
            st.max_abs_deg,
            st.settle_mean_s,
            st.settle_max_s
        ));
    }
    s.push_str("\n![fig6](img/fig6-spline.png)\n![fig7](img/fig7-mlp-vs-spline.png)\n![beyond, paper law](img/beyond-paper-law.png)\n![beyond, tandem law](img/beyond-tandem-law.png)\n\n");
    if plants.len() > 1 {
        s.push_str(&format!(
            "## Other plants (issue #6)\n\nThe same job on each plant (the full calibration above: {} points, the same eps \
             candidates, {} repeats, both approach directions, 60 knots), then the same {} random targets with its \
             spline table. Error sd in output-encoder counts; in brackets the ratio to the default plant's (the issue \
             asks for at most 2).\n\n",
            cal.points.len(),
            cal.search.repeats,
            rows.first().map_or(0, |r| r.stats.n)
        ));
        s.push_str("| config | plant | eps picked (deg) | table alone | table + eq. 15 (paper's law) | tandem law + table | calibration wall (s) |\n|---|---|---|---|---|---|---|\n");
        let b = &plants[0];
        let cell = |v: f64, base: f64| format!("{v:.2} ({:.2}x)", v / base);
        for p in plants {
            s.push_str(&format!(
                "| `{}` | {} | {:.2} .. {:.2} | {} | {} | {} | {:.1} |\n",
                p.source,
                p.what,
                p.eps_deg.0,
                p.eps_deg.1,
                cell(p.table_alone, b.table_alone),
                cell(p.paper_law, b.paper_law),
                cell(p.tandem_law, b.tandem_law),
                p.wall_s
            ));
        }
        s.push_str(
            "\nThe same with delta per approach direction (`--per-direction`, half the repeats each way, the same \
             positionings); ratios to the default plant's per-direction figures.\n\n\
             | config | table alone | table + eq. 15 (paper's law) | tandem law + table |\n|---|---|---|---|\n",
        );
        for p in plants {
            s.push_str(&format!(
                "| `{}` | {} | {} | {} |\n",
                p.source,
                cell(p.dir_table_alone, b.dir_table_alone),
                cell(p.dir_paper_law, b.dir_paper_law),
                cell(p.dir_tandem_law, b.dir_tandem_law)
            ));
        }
        s.push('\n');
    }
    s.push_str("What these numbers mean, and where tandem is worse than the paper or than hoped: see [calibration.md](calibration.md).\n\n## Run times\n\n");
    s.push_str(log);
    s
}

mod plot {
    use std::path::Path;

    use anyhow::{Result, anyhow};
    use plotters::prelude::*;
    use tandem_daemon::calibration::Table;
    use tandem_daemon::calibration::bench::Outcome;
    use tandem_daemon::calibration::file::CalibrationFile;

    pub use tandem_daemon::calibration::plot::Fonts;

    pub fn fonts() -> Fonts {
        let f = tandem_daemon::calibration::plot::fonts();
        if !f.ok {
            eprintln!("warning: {}", tandem_daemon::calibration::plot::NO_FONT_HINT);
        }
        f
    }

    fn e<E: std::fmt::Debug>(x: E) -> anyhow::Error {
        anyhow!("plot: {x:?}")
    }

    /// Error against target, one dot per positioning (figs. 3-5).
    pub fn scatter(path: &Path, title: &str, o: &[Outcome], f: &Fonts) -> Result<()> {
        let root = BitMapBackend::new(path, (900, 600)).into_drawing_area();
        root.fill(&WHITE).map_err(e)?;
        let ymax = o.iter().fold(0.01f64, |m, x| m.max(x.error_rad.to_degrees().abs())) * 1.1;
        let mut b = ChartBuilder::on(&root);
        b.margin(15);
        if f.ok {
            b.caption(title, ("sans-serif", 24)).x_label_area_size(45).y_label_area_size(80);
        }
        let mut c = b.build_cartesian_2d(-1.0f64..21.0, -ymax..ymax).map_err(e)?;
        let mut mesh = c.configure_mesh();
        if f.ok {
            mesh.x_desc("target (deg)").y_desc("error (deg)").label_style(("sans-serif", 16));
        } else {
            mesh.x_labels(0).y_labels(0);
        }
        mesh.draw().map_err(e)?;
        c.draw_series(o.iter().map(|x| {
            Circle::new((x.trial.target_rad.to_degrees(), x.error_rad.to_degrees()), 3, BLUE.mix(0.5).filled())
        }))
        .map_err(e)?;
        root.present().map_err(e)?;
        Ok(())
    }

    /// Histograms side by side (fig. 7), drawn by the library (tandemctl evaluate uses it too).
    pub fn histograms(path: &Path, sets: &[(&str, &[Outcome])], range_deg: f64, f: &Fonts) -> Result<()> {
        tandem_daemon::calibration::plot::histograms(path, sets, range_deg, f).map_err(|m| anyhow!(m))
    }

    /// The learned eps and delta with the spline and MLP fits (fig. 6).
    pub fn fit(path: &Path, cal: &CalibrationFile, spline: &Table, mlp: &Table, f: &Fonts) -> Result<()> {
        let root = BitMapBackend::new(path, (1000, 700)).into_drawing_area();
        root.fill(&WHITE).map_err(e)?;
        let panels = root.split_evenly((2, 1));
        let (lo, hi) = (cal.range_deg[0], cal.range_deg[1]);
        for (k, area) in panels.iter().enumerate() {
            let pts: Vec<(f64, f64)> =
                cal.points.iter().map(|p| (p.target_deg, if k == 0 { p.eps_deg } else { p.delta_deg })).collect();
            let (ymin, ymax) =
                pts.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| (a.min(p.1), b.max(p.1)));
            let pad = ((ymax - ymin) * 0.1).max(1e-3);
            let mut b = ChartBuilder::on(area);
            b.margin(12);
            if f.ok {
                b.caption(
                    if k == 0 {
                        "eps(y*): measured, spline (red), MLP (green)"
                    } else {
                        "delta(y*): measured, spline (red), MLP (green)"
                    },
                    ("sans-serif", 18),
                )
                .x_label_area_size(40)
                .y_label_area_size(70);
            }
            let mut c = b.build_cartesian_2d(lo..hi, (ymin - pad)..(ymax + pad)).map_err(e)?;
            let mut mesh = c.configure_mesh();
            if f.ok {
                mesh.x_desc("target (deg)").y_desc("deg").label_style(("sans-serif", 14));
            } else {
                mesh.x_labels(0).y_labels(0);
            }
            mesh.draw().map_err(e)?;
            c.draw_series(pts.iter().map(|p| Circle::new(*p, 2, BLACK.filled()))).map_err(e)?;
            for (t, col) in [(spline, RED), (mlp, GREEN)] {
                let line = (0..=1000).filter_map(|i| {
                    let x = lo + (hi - lo) * i as f64 / 1000.0;
                    t.eval(x.to_radians()).map(|(ep, de)| (x, if k == 0 { ep } else { de }.to_degrees()))
                });
                c.draw_series(LineSeries::new(line, col.stroke_width(2))).map_err(e)?;
            }
        }
        root.present().map_err(e)?;
        Ok(())
    }
}
