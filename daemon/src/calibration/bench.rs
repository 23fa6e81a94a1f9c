//! Evaluations on the embedded emulator in stepped time: positionings from given start angles,
//! the error of the plant's *true* output against the target, and the time to settle. Used by
//! `tandem-calibrate evaluate` / `paper` and by the tests. Emulator only: hardware has no true
//! position to compare with.

use std::sync::atomic::AtomicBool;

use super::Table;
use super::job::{self, JobParams, PointResult, Progress};
use crate::clock::StepClock;
use crate::config::Config;
use crate::embedded::{self, EmbeddedSim};
use crate::runner::Runner;
use crate::telemetry::Mode;
use tandem_drivers::MemEndpoint;

pub type SimRunner = Runner<MemEndpoint, StepClock, EmbeddedSim>;

/// A variant of a config: another mode and other delta gains (None keeps the value).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Law {
    pub mode: Option<Mode>,
    pub alpha_per_s: Option<f64>,
    pub delta_kp: Option<f64>,
    pub delta_kd_s: Option<f64>,
}

impl Law {
    /// The paper's law: pure eq. 15 (no P or D on delta).
    pub fn paper(mode: Mode) -> Self {
        Self { mode: Some(mode), alpha_per_s: None, delta_kp: Some(0.0), delta_kd_s: Some(0.0) }
    }

    /// The table alone: delta is the feed-forward only (preload_bias with every delta gain 0).
    pub fn table_alone() -> Self {
        Self { mode: Some(Mode::PreloadBias), alpha_per_s: Some(0.0), delta_kp: Some(0.0), delta_kd_s: Some(0.0) }
    }
}

/// `base` with the law's changes applied (the text is edited and parsed again, so the result
/// is checked like any config).
pub fn variant(base: &Config, law: &Law) -> Result<Config, String> {
    let mut doc: toml::Table = toml::from_str(&base.text).map_err(|e| format!("{}: {}", base.source, e.message()))?;
    let mut set = |section: &str, key: &str, v: toml::Value| -> Result<(), String> {
        let t = doc
            .get_mut(section)
            .and_then(|s| s.as_table_mut())
            .ok_or_else(|| format!("{}: no [{section}] section", base.source))?;
        t.insert(key.to_string(), v);
        Ok(())
    };
    if let Some(m) = law.mode {
        set("axis", "mode", toml::Value::String(m.name().to_string()))?;
    }
    if let Some(v) = law.alpha_per_s {
        set("control", "alpha_per_s", toml::Value::Float(v))?;
    }
    if let Some(v) = law.delta_kp {
        set("control", "delta_kp", toml::Value::Float(v))?;
    }
    if let Some(v) = law.delta_kd_s {
        set("control", "delta_kd_s", toml::Value::Float(v))?;
    }
    let text = toml::to_string(&doc).map_err(|e| format!("{}: {e}", base.source))?;
    Config::from_toml(&base.source, &text).map_err(|e| e.0)
}

/// A brought-up stepped runner on the config's plant, with the table its
/// `axis.calibration_file` names (if any) in force.
pub fn runner(cfg: &Config, seed: u64) -> Result<SimRunner, String> {
    let mut r = embedded::runner(cfg, StepClock::new(), Some(seed)).map_err(|e| e.to_string())?;
    r.set_calibration(super::file::load_configured(cfg)?);
    r.bring_up().map_err(|e| e.to_string())?;
    Ok(r)
}

/// One positioning to evaluate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Trial {
    pub start_rad: f64,
    pub target_rad: f64,
}

/// How long each part of a positioning lasts.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Window {
    /// Held at the start angle after the move there arrived.
    pub start_hold_cycles: u32,
    /// Cycles after the move to the target is commanded; the error is taken at the end.
    pub settle_cycles: u32,
}

impl Default for Window {
    fn default() -> Self {
        Self { start_hold_cycles: 300, settle_cycles: 3000 }
    }
}

/// What one positioning gave.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Outcome {
    pub trial: Trial,
    /// True output minus target at the end of the window.
    pub error_rad: f64,
    /// Time from the move command until the output encoder stayed within 3 counts of its final
    /// reading.
    pub settle_s: f64,
}

/// Run `trials` on a fresh runner of `cfg` with `table` in force.
pub fn run_trials(
    cfg: &Config,
    table: Option<&Table>,
    seed: u64,
    trials: &[Trial],
    window: &Window,
) -> Result<Vec<Outcome>, String> {
    let mut r = runner(cfg, seed)?;
    r.set_calibration(table.cloned());
    let period_s = cfg.daemon.period_ns as f64 * 1e-9;
    let band = 3.0 * cfg.output_count_rad();
    let mut trace = Vec::with_capacity(window.settle_cycles as usize);
    let mut out = Vec::with_capacity(trials.len());
    for t in trials {
        if !r.set_target(t.start_rad) {
            return Err(format!("move to {:.3} deg refused: {:?}", t.start_rad.to_degrees(), r.last_fault()));
        }
        for _ in 0..100_000 {
            r.run_cycle();
            if r.controller().profile().done() {
                break;
            }
        }
        for _ in 0..window.start_hold_cycles {
            r.run_cycle();
        }
        if !r.set_target(t.target_rad) {
            return Err(format!("move to {:.3} deg refused: {:?}", t.target_rad.to_degrees(), r.last_fault()));
        }
        trace.clear();
        for _ in 0..window.settle_cycles {
            r.run_cycle();
            trace.push(r.output_position_rad());
        }
        let last = trace.last().copied().unwrap_or(f64::NAN);
        let settled_at = trace.iter().rposition(|y| (y - last).abs() > band).map_or(0, |i| i + 1);
        out.push(Outcome {
            trial: *t,
            error_rad: r.sim().emulator().plant().output_position_rad() - t.target_rad,
            settle_s: settled_at as f64 * period_s,
        });
    }
    if let Some(f) = r.last_fault() {
        return Err(format!("fault during the evaluation: {f:?}"));
    }
    Ok(out)
}

/// `run_trials` split over `threads` runners (same plant and seed), results in trial order.
pub fn run_trials_parallel(
    cfg: &Config,
    table: Option<&Table>,
    seed: u64,
    trials: &[Trial],
    window: &Window,
    threads: usize,
) -> Result<Vec<Outcome>, String> {
    let threads = threads.clamp(1, trials.len().max(1));
    if threads == 1 {
        return run_trials(cfg, table, seed, trials, window);
    }
    let chunk = trials.len().div_ceil(threads);
    std::thread::scope(|s| {
        let handles: Vec<_> =
            trials.chunks(chunk).map(|c| s.spawn(move || run_trials(cfg, table, seed, c, window))).collect();
        let mut all = Vec::with_capacity(trials.len());
        for h in handles {
            all.extend(h.join().map_err(|_| "evaluation thread panicked".to_string())??);
        }
        Ok(all)
    })
}

/// `n` random targets in [lo, hi] deg, approached alternately from `approach_deg` below and above.
pub fn random_trials(n: usize, seed: u64, lo_deg: f64, hi_deg: f64, approach_deg: f64) -> Vec<Trial> {
    let mut rng = super::Rng::new(seed);
    (0..n)
        .map(|k| {
            let target = lo_deg + (hi_deg - lo_deg) * rng.next_f64();
            let start = if k % 2 == 0 { target - approach_deg } else { target + approach_deg };
            Trial { start_rad: start.to_radians(), target_rad: target.to_radians() }
        })
        .collect()
}

/// The paper's figs. 3-5: every target, `repeats` times, the start angles cycled.
pub fn figure_trials(targets_deg: &[f64], repeats: usize, starts_deg: &[f64]) -> Vec<Trial> {
    let mut v = Vec::with_capacity(targets_deg.len() * repeats);
    for &t in targets_deg {
        for k in 0..repeats {
            let s = starts_deg[k % starts_deg.len().max(1)];
            v.push(Trial { start_rad: s.to_radians(), target_rad: t.to_radians() });
        }
    }
    v
}

/// Error statistics, deg.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Stats {
    pub n: usize,
    pub mean_deg: f64,
    pub var_deg2: f64,
    pub sd_deg: f64,
    pub max_abs_deg: f64,
    pub settle_mean_s: f64,
    pub settle_max_s: f64,
}

pub fn stats(outcomes: &[Outcome]) -> Stats {
    let n = outcomes.len();
    if n == 0 {
        return Stats::default();
    }
    let e: Vec<f64> = outcomes.iter().map(|o| o.error_rad.to_degrees()).collect();
    let mean = e.iter().sum::<f64>() / n as f64;
    let var = if n > 1 { e.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n as f64 - 1.0) } else { 0.0 };
    Stats {
        n,
        mean_deg: mean,
        var_deg2: var,
        sd_deg: var.sqrt(),
        max_abs_deg: e.iter().fold(0.0f64, |m, x| m.max(x.abs())),
        settle_mean_s: outcomes.iter().map(|o| o.settle_s).sum::<f64>() / n as f64,
        settle_max_s: outcomes.iter().fold(0.0f64, |m, o| m.max(o.settle_s)),
    }
}

/// A text histogram of the errors (deg), `bins` bars over [-range, range].
pub fn histogram_text(outcomes: &[Outcome], bins: usize, range_deg: f64) -> String {
    let bins = bins.max(1);
    let mut count = vec![0usize; bins];
    let mut outside = 0usize;
    for o in outcomes {
        let e = o.error_rad.to_degrees();
        let k = ((e + range_deg) / (2.0 * range_deg) * bins as f64).floor();
        if k >= 0.0 && (k as usize) < bins {
            count[k as usize] += 1;
        } else {
            outside += 1;
        }
    }
    let top = count.iter().copied().max().unwrap_or(0).max(1);
    let mut s = String::new();
    for (k, c) in count.iter().enumerate() {
        let lo = -range_deg + 2.0 * range_deg * k as f64 / bins as f64;
        let bar = "#".repeat((c * 50).div_ceil(top).min(50));
        s.push_str(&format!("{:+9.4} .. {:+9.4} deg |{bar:<50}| {c}\n", lo, lo + 2.0 * range_deg / bins as f64));
    }
    if outside > 0 {
        s.push_str(&format!("outside +/-{range_deg} deg: {outside}\n"));
    }
    s
}

/// Run the calibration job on the emulator, the grid split over `threads` runners (same plant
/// and seed). `progress` gets the combined progress. The config is switched to `preload`.
pub fn calibrate(
    cfg: &Config,
    params: &JobParams,
    seed: u64,
    threads: usize,
    cancel: &AtomicBool,
    progress: &(dyn Fn(&Progress) + Sync),
) -> Result<Vec<PointResult>, String> {
    let cfg = variant(cfg, &Law { mode: Some(Mode::Preload), ..Law::default() })?;
    let threads = threads.clamp(1, params.grid_rad.len().max(1));
    let chunk = params.grid_rad.len().div_ceil(threads).max(1);
    let done = std::sync::atomic::AtomicU64::new(0);
    let total = params.positionings();
    let start = std::time::Instant::now();
    let points = params.grid_rad.len();
    std::thread::scope(|s| {
        let handles: Vec<_> = params
            .grid_rad
            .chunks(chunk)
            .map(|grid| {
                let cfg = &cfg;
                let done = &done;
                s.spawn(move || -> Result<Vec<PointResult>, String> {
                    let mut r = runner(cfg, seed)?;
                    let p = JobParams { grid_rad: grid.to_vec(), ..params.clone() };
                    let mut cb = |_: &Progress| {
                        let d = done.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
                        let elapsed = start.elapsed();
                        let left = total.saturating_sub(d);
                        progress(&Progress {
                            point: (d as usize * points) / total.max(1) as usize,
                            points,
                            target_rad: grid[0],
                            positionings_done: d,
                            positionings_total: total,
                            elapsed,
                            eta: Some(elapsed.mul_f64(left as f64 / d as f64)),
                        });
                    };
                    job::run(&mut r, &p, None, cancel, &mut cb).map_err(|e| e.to_string())
                })
            })
            .collect();
        let mut all = Vec::with_capacity(points);
        for h in handles {
            all.extend(h.join().map_err(|_| "calibration thread panicked".to_string())??);
        }
        Ok(all)
    })
}
