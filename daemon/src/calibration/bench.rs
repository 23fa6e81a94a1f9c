//! Evaluations on the embedded emulator in stepped time: positionings from given start angles,
//! the error of the plant's *true* output against the target, and the time to settle. Used by
//! `tandem-calibrate evaluate` / `paper` and by the tests. Emulator only: hardware has no true
//! position to compare with.

use std::sync::atomic::AtomicBool;

use super::Table;
use super::job::{self, JobParams, PointResult, Progress};
use crate::config::Config;
use crate::cycle::clock::StepClock;
use crate::cycle::runner::Runner;
use crate::embedded::{self, EmbeddedSim};
use crate::telemetry::Mode;
use tandem_drivers::MemEndpoint;

// The pure parts (trials, statistics, histogram) are shared with tandemctl, which cannot link
// the daemon.
pub use tandem_proto::evaluate::{
    Outcome, SETTLE_BAND_COUNTS, Stats, Trial, histogram_text, random_trials, settle_time, stats,
};

pub type SimRunner = Runner<MemEndpoint, StepClock, EmbeddedSim>;

/// A variant of a config: another mode and other delta gains (None keeps the value).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Law {
    pub mode: Option<Mode>,
    pub alpha_per_s: Option<f64>,
    pub delta_kp: Option<f64>,
    pub delta_kd_s: Option<f64>,
    /// Switch off every model-based part of the law (`control::Assist`: feed-forwards and the
    /// integral's band), as the paper's law and the table alone have them.
    pub no_assist: bool,
}

impl Law {
    /// The paper's law: pure eq. 15 (no P or D on delta).
    pub fn paper(mode: Mode) -> Self {
        Self { mode: Some(mode), alpha_per_s: None, delta_kp: Some(0.0), delta_kd_s: Some(0.0), no_assist: true }
    }

    /// The table alone: delta is the feed-forward only (preload_bias with every delta gain 0).
    pub fn table_alone() -> Self {
        Self {
            mode: Some(Mode::PreloadBias),
            alpha_per_s: Some(0.0),
            delta_kp: Some(0.0),
            delta_kd_s: Some(0.0),
            no_assist: true,
        }
    }
}

/// The `[control]` keys of the model-based parts of the law (`control::Assist`); 0 is off.
pub const ASSIST_KEYS: [&str; 10] = [
    "single_kp_nm_per_rad",
    "single_kd_nms_per_rad",
    "breakaway_give_back",
    "breakaway_ramp_nm_per_s",
    "friction_ff_pos_nm",
    "friction_ff_neg_nm",
    "viscous_ff_nms_per_rad",
    "inertia_ff_kgm2",
    "gravity_ff_nm",
    "integral_band_counts",
];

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
    if law.no_assist {
        for key in ASSIST_KEYS {
            set("control", key, toml::Value::Float(0.0))?;
        }
    }
    let text = toml::to_string(&doc).map_err(|e| format!("{}: {e}", base.source))?;
    Config::from_toml(&base.source, &text).map_err(|e| e.0)
}

/// A brought-up stepped runner on the config's plant, with the table its
/// `axis.calibration_file` names (if any) in force.
pub fn runner(cfg: &Config, seed: u64) -> Result<SimRunner, String> {
    // The file's tuning, if any, is in force as in tandemd.
    let cfg = &super::file::tuned_configured(cfg)?;
    let mut r = embedded::runner(cfg, StepClock::new(), Some(seed)).map_err(|e| e.to_string())?;
    r.set_calibration(super::file::load_configured(cfg)?);
    r.bring_up().map_err(|e| e.to_string())?;
    Ok(r)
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
    let band = SETTLE_BAND_COUNTS * cfg.output_count_rad();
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
        let mut arrival_s = None;
        for k in 0..window.settle_cycles {
            r.run_cycle();
            let now = f64::from(k + 1) * period_s;
            if arrival_s.is_none() && r.controller().profile().done() {
                arrival_s = Some(now);
            }
            trace.push((now, r.output_position_rad()));
        }
        let end_s = f64::from(window.settle_cycles) * period_s;
        let (settle_s, settled) = match arrival_s {
            Some(a) => settle_time(&trace, a, t.target_rad, band),
            // The profile never ended inside the window.
            None => (end_s, false),
        };
        out.push(Outcome {
            trial: *t,
            error_rad: r.sim().emulator().plant().output_position_rad() - t.target_rad,
            settle_s,
            settled,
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
