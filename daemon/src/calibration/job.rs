//! The calibration job (paper section 5-6): at each grid point, position repeatedly from
//! alternating directions with a trial eps, keep the eps of least spread and set
//! `delta = target - mean` at that eps.
//!
//! It works on any [`Runner`]: it only moves the axis (`set_target`), runs cycles (`run_cycle`)
//! and reads the output encoder (`output_position_rad`) and whether the profile has arrived, so
//! it runs the emulator in stepped time as well as hardware in real time. The axis must be in
//! `preload` mode (no integral: the job measures where the preload alone settles). Each trial eps
//! goes in as a constant table; at the end, cancelled or not, the table in force before is put
//! back (the caller installs the new one once it is fitted and validated).

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use super::Table;
use crate::clock::Clock;
use crate::runner::{CoSim, Runner};
use crate::telemetry::{MAX_DRIVES, Mode};
use tandem_drivers::CanBus;

/// How eps is searched at each grid point.
#[derive(Debug, Clone, PartialEq)]
pub enum EpsSearch {
    /// The paper's way: try every candidate (eps magnitudes, rad), keep the least spread.
    Candidates(Vec<f64>),
    /// Golden-section search of the spread over [lo, hi] with this many evaluations; the best
    /// evaluated eps is kept.
    Golden { lo_rad: f64, hi_rad: f64, evaluations: usize },
}

impl EpsSearch {
    fn evaluations(&self) -> usize {
        match self {
            Self::Candidates(c) => c.len(),
            Self::Golden { evaluations, .. } => *evaluations,
        }
    }
}

/// Where a positioning starts from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Approach {
    /// From `target - approach_distance`.
    Below,
    /// From `target + approach_distance`.
    Above,
}

impl Approach {
    pub fn name(self) -> &'static str {
        match self {
            Self::Below => "below",
            Self::Above => "above",
        }
    }

    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "below" => Some(Self::Below),
            "above" => Some(Self::Above),
            _ => None,
        }
    }
}

/// When a positioning counts as settled.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Settle {
    /// Cycles to hold at the approach point after its profile arrived.
    pub approach_hold_cycles: u32,
    /// Settled once the output encoder stayed within `quiet_band_rad` for this many cycles
    /// after the profile arrived...
    pub quiet_cycles: u32,
    pub quiet_band_rad: f64,
    /// ...or at the latest this many cycles after it arrived.
    pub max_cycles: u32,
}

impl Default for Settle {
    fn default() -> Self {
        Self {
            approach_hold_cycles: 30,
            quiet_cycles: 80,
            quiet_band_rad: 1.5 * std::f64::consts::TAU / 131072.0,
            max_cycles: 1500,
        }
    }
}

/// The job's parameters.
#[derive(Debug, Clone, PartialEq)]
pub struct JobParams {
    /// Reference grid, rad, strictly increasing.
    pub grid_rad: Vec<f64>,
    pub eps: EpsSearch,
    /// Positionings per eps trial.
    pub repeats: usize,
    /// Approach directions, cycled over the repeats.
    pub approaches: Vec<Approach>,
    pub approach_distance_rad: f64,
    pub settle: Settle,
}

impl JobParams {
    /// `start..=stop` every `step`, in degrees (rounded to the step so 5..90 by 0.5 has 171 points).
    pub fn grid_deg(start: f64, stop: f64, step: f64) -> Vec<f64> {
        if !(step > 0.0 && stop >= start) {
            return Vec::new();
        }
        let n = ((stop - start) / step + 1e-9).floor() as usize;
        (0..=n).map(|i| (start + step * i as f64).to_radians()).collect()
    }

    /// The defaults: a modest grid (5..90 deg every 5 deg), the paper's candidate search over
    /// 0.3..1.8 deg, 10 repeats from alternating directions, 2 deg approach.
    pub fn modest() -> Self {
        Self {
            grid_rad: Self::grid_deg(5.0, 90.0, 5.0),
            eps: EpsSearch::Candidates([0.3, 0.5, 0.75, 1.0, 1.3, 1.8].iter().map(|d: &f64| d.to_radians()).collect()),
            repeats: 10,
            approaches: vec![Approach::Below, Approach::Above],
            approach_distance_rad: 2f64.to_radians(),
            settle: Settle::default(),
        }
    }

    /// The paper's grid: 5..90 deg every 0.5 deg, 30 repeats.
    pub fn paper() -> Self {
        Self { grid_rad: Self::grid_deg(5.0, 90.0, 0.5), repeats: 30, ..Self::modest() }
    }

    /// Positionings the whole job takes.
    pub fn positionings(&self) -> u64 {
        (self.grid_rad.len() * self.eps.evaluations() * self.repeats) as u64
    }
}

/// Progress, handed to the callback after every positioning.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Progress {
    /// Grid point being measured (0-based) and their number.
    pub point: usize,
    pub points: usize,
    pub target_rad: f64,
    pub positionings_done: u64,
    pub positionings_total: u64,
    pub elapsed: Duration,
    /// Estimated time left (None before the first positioning).
    pub eta: Option<Duration>,
}

/// What one eps trial gave.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Trial {
    pub eps_rad: f64,
    pub mean_rad: f64,
    pub sd_rad: f64,
}

/// The result at one grid point.
#[derive(Debug, Clone, PartialEq)]
pub struct PointResult {
    pub target_rad: f64,
    /// The eps magnitude of least spread.
    pub eps_rad: f64,
    /// target - mean at that eps.
    pub delta_rad: f64,
    pub sd_rad: f64,
    pub trials: Vec<Trial>,
}

/// Why the job stopped.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum JobError {
    #[error("calibration cancelled; the previous calibration stays in force")]
    Cancelled,
    #[error("invalid calibration parameters: {0}")]
    Invalid(String),
    #[error("the axis refused the move to {:.3} deg (state or fault); the previous calibration stays in force", .target_rad.to_degrees())]
    Refused { target_rad: f64 },
}

/// Run the job on `runner`. `in_force` is the table to put back when the job ends (the caller's
/// current calibration). `progress` is called after every positioning.
pub fn run<B: CanBus, C: Clock, S: CoSim>(
    runner: &mut Runner<B, C, S>,
    params: &JobParams,
    in_force: Option<&Table>,
    cancel: &AtomicBool,
    progress: &mut dyn FnMut(&Progress),
) -> Result<Vec<PointResult>, JobError> {
    let r = run_inner(runner, params, cancel, progress);
    runner.set_calibration(in_force.cloned());
    r
}

/// Check the parameters against the axis: everything it will visit lies within the limits.
pub fn check<B: CanBus, C: Clock, S: CoSim>(runner: &Runner<B, C, S>, params: &JobParams) -> Result<(), JobError> {
    let p = runner.controller().params();
    let bad = |m: String| Err(JobError::Invalid(m));
    if runner.controller().mode() != Mode::Preload {
        return bad(format!("the axis must be in preload mode, it is in {}", runner.controller().mode().name()));
    }
    if params.grid_rad.is_empty() {
        return bad("the grid is empty".into());
    }
    if !super::strictly_increasing(params.grid_rad.iter().copied()) {
        return bad("the grid must be strictly increasing".into());
    }
    for &t in &params.grid_rad {
        if !(t >= p.position_min_rad && t <= p.position_max_rad) {
            return bad(format!(
                "grid point {:.3} deg is outside the axis limits [{:.3}, {:.3}] deg",
                t.to_degrees(),
                p.position_min_rad.to_degrees(),
                p.position_max_rad.to_degrees()
            ));
        }
    }
    if params.repeats < 2 {
        return bad("at least 2 repeats are needed for a spread".into());
    }
    if params.approaches.is_empty() {
        return bad("at least one approach direction is needed".into());
    }
    if !(params.approach_distance_rad > 0.0 && params.approach_distance_rad.is_finite()) {
        return bad("the approach distance must be positive".into());
    }
    let limit = super::file::MAX_EPS_DEG.to_radians();
    match &params.eps {
        EpsSearch::Candidates(c) => {
            if c.is_empty() || c.iter().any(|e| !(*e > 0.0 && *e <= limit)) {
                return bad(format!("eps candidates must be in (0, {}] deg", super::file::MAX_EPS_DEG));
            }
        }
        EpsSearch::Golden { lo_rad, hi_rad, evaluations } => {
            if !(*lo_rad > 0.0 && lo_rad < hi_rad && *hi_rad <= limit) || *evaluations < 3 {
                return bad(format!(
                    "golden search needs 0 < lo < hi <= {} deg and at least 3 evaluations",
                    super::file::MAX_EPS_DEG
                ));
            }
        }
    }
    Ok(())
}

/// The approach point for a target, inside the limits; if one side is against a limit, the
/// other side is used.
fn approach_point(target: f64, dir: Approach, dist: f64, lo: f64, hi: f64) -> f64 {
    let (first, second) = match dir {
        Approach::Below => (target - dist, target + dist),
        Approach::Above => (target + dist, target - dist),
    };
    if (lo..=hi).contains(&first) {
        first
    } else if (lo..=hi).contains(&second) {
        second
    } else {
        first.clamp(lo, hi)
    }
}

struct Counter<'a> {
    start: Instant,
    done: u64,
    total: u64,
    points: usize,
    progress: &'a mut dyn FnMut(&Progress),
}

impl Counter<'_> {
    fn tick(&mut self, point: usize, target_rad: f64) {
        self.done += 1;
        let elapsed = self.start.elapsed();
        let left = self.total.saturating_sub(self.done);
        let eta = (self.done > 0).then(|| elapsed.mul_f64(left as f64 / self.done as f64));
        (self.progress)(&Progress {
            point,
            points: self.points,
            target_rad,
            positionings_done: self.done,
            positionings_total: self.total,
            elapsed,
            eta,
        });
    }
}

fn run_inner<B: CanBus, C: Clock, S: CoSim>(
    runner: &mut Runner<B, C, S>,
    params: &JobParams,
    cancel: &AtomicBool,
    progress: &mut dyn FnMut(&Progress),
) -> Result<Vec<PointResult>, JobError> {
    check(runner, params)?;
    let cp = *runner.controller().params();
    let n = cp.n_drives.min(MAX_DRIVES);
    let pattern = cp.eps_rad;
    let mut counter = Counter {
        start: Instant::now(),
        done: 0,
        total: params.positionings(),
        points: params.grid_rad.len(),
        progress,
    };
    let mut out = Vec::with_capacity(params.grid_rad.len());
    let mut samples = Vec::with_capacity(params.repeats);
    for (k, &target) in params.grid_rad.iter().enumerate() {
        let mut trials: Vec<Trial> = Vec::new();
        let mut measure = |eps: f64, trials: &mut Vec<Trial>, counter: &mut Counter<'_>| -> Result<f64, JobError> {
            runner.set_calibration(Some(Table::constant(n, pattern, eps, 0.0)));
            samples.clear();
            for rep in 0..params.repeats {
                let dir = params.approaches[rep % params.approaches.len()];
                let from =
                    approach_point(target, dir, params.approach_distance_rad, cp.position_min_rad, cp.position_max_rad);
                samples.push(position(runner, target, from, &params.settle, cancel)?);
                counter.tick(k, target);
            }
            let (mean, sd) = mean_sd(&samples);
            trials.push(Trial { eps_rad: eps, mean_rad: mean, sd_rad: sd });
            Ok(sd)
        };
        match &params.eps {
            EpsSearch::Candidates(c) => {
                for &e in c {
                    measure(e, &mut trials, &mut counter)?;
                }
            }
            EpsSearch::Golden { lo_rad, hi_rad, evaluations } => {
                let g = (5f64.sqrt() - 1.0) / 2.0;
                let (mut a, mut b) = (*lo_rad, *hi_rad);
                let mut x1 = b - g * (b - a);
                let mut x2 = a + g * (b - a);
                let mut f1 = measure(x1, &mut trials, &mut counter)?;
                let mut f2 = measure(x2, &mut trials, &mut counter)?;
                for _ in 2..*evaluations {
                    if f1 <= f2 {
                        b = x2;
                        x2 = x1;
                        f2 = f1;
                        x1 = b - g * (b - a);
                        f1 = measure(x1, &mut trials, &mut counter)?;
                    } else {
                        a = x1;
                        x1 = x2;
                        f1 = f2;
                        x2 = a + g * (b - a);
                        f2 = measure(x2, &mut trials, &mut counter)?;
                    }
                }
            }
        }
        // Least spread; ties go to the smaller eps (less preload, less heat).
        let best = trials
            .iter()
            .copied()
            .min_by(|p, q| p.sd_rad.total_cmp(&q.sd_rad).then(p.eps_rad.total_cmp(&q.eps_rad)))
            .ok_or_else(|| JobError::Invalid("no eps was tried".into()))?;
        out.push(PointResult {
            target_rad: target,
            eps_rad: best.eps_rad,
            delta_rad: target - best.mean_rad,
            sd_rad: best.sd_rad,
            trials,
        });
    }
    Ok(out)
}

fn mean_sd(v: &[f64]) -> (f64, f64) {
    let n = v.len() as f64;
    let mean = v.iter().sum::<f64>() / n;
    let var = if v.len() > 1 { v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0) } else { 0.0 };
    (mean, var.sqrt())
}

/// Run cycles until the profile has arrived and then `hold` more cycles, checking the cancel flag.
fn wait_arrived<B: CanBus, C: Clock, S: CoSim>(
    runner: &mut Runner<B, C, S>,
    cancel: &AtomicBool,
    max_cycles: u32,
) -> Result<(), JobError> {
    for _ in 0..max_cycles {
        if cancel.load(Ordering::Relaxed) {
            return Err(JobError::Cancelled);
        }
        runner.run_cycle();
        if runner.controller().profile().done() {
            return Ok(());
        }
    }
    Ok(())
}

/// One positioning: go to `from`, then to `target`; the settled output-encoder reading.
fn position<B: CanBus, C: Clock, S: CoSim>(
    runner: &mut Runner<B, C, S>,
    target: f64,
    from: f64,
    settle: &Settle,
    cancel: &AtomicBool,
) -> Result<f64, JobError> {
    // Generous bound on the profile time: the whole travel at a tenth of the velocity limit.
    let p = *runner.controller().params();
    let travel_cycles = |d: f64| -> u32 {
        let period_s = 1e-4;
        (20.0 + 10.0 * d.abs() / p.velocity_limit_rad_s.max(1e-6) / period_s).min(1e7) as u32
    };
    let here = runner.output_position_rad();
    if !runner.set_target(from) {
        return Err(JobError::Refused { target_rad: from });
    }
    wait_arrived(runner, cancel, travel_cycles(from - here))?;
    for _ in 0..settle.approach_hold_cycles {
        runner.run_cycle();
    }
    if !runner.set_target(target) {
        return Err(JobError::Refused { target_rad: target });
    }
    wait_arrived(runner, cancel, travel_cycles(target - from))?;
    let mut anchor = runner.output_position_rad();
    let mut quiet = 0u32;
    for _ in 0..settle.max_cycles {
        if cancel.load(Ordering::Relaxed) {
            return Err(JobError::Cancelled);
        }
        runner.run_cycle();
        let y = runner.output_position_rad();
        if (y - anchor).abs() <= settle.quiet_band_rad {
            quiet += 1;
            if quiet >= settle.quiet_cycles {
                break;
            }
        } else {
            anchor = y;
            quiet = 0;
        }
    }
    Ok(runner.output_position_rad())
}
