//! The calibration job (paper section 5-6): at each grid point, position repeatedly from
//! alternating directions with a trial eps, keep the eps of least spread and set
//! `delta = target - mean` at that eps.
//!
//! It works on any [`Runner`]: it only moves the axis (`set_target_with_offsets`), reads the
//! output encoder (`output_position_rad`) and whether the profile has arrived, so it runs the
//! emulator in stepped time as well as hardware in real time. The axis must be in `preload` mode
//! (no integral: the job measures where the preload alone settles).
//!
//! The job is a per-cycle state machine, [`Job`]: [`Job::step`] is called between two control
//! cycles and says whether to run another. Its storage (results, trials, samples) is allocated
//! when it is built, so stepping it allocates nothing: the daemon builds it on the API thread
//! and steps it on the control thread (see [`super::service`]); [`run`] steps it in a loop for
//! `tandem-calibrate` and the benches. Each trial eps goes in with the move
//! (`Runner::set_target_with_offsets`); the table in force is never touched by the job, so a
//! cancelled or failed job leaves it in force (the caller installs the new one once it is
//! fitted and validated).

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use super::Table;
use crate::control::ControlParams;
use crate::cycle::clock::Clock;
use crate::cycle::runner::{CoSim, Runner};
use crate::telemetry::{AxisState, MAX_DRIVES, Mode};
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
    /// The eps of a tuned law (deg): that eps alone, and the table learns delta at it.
    ///
    /// The job's pick is the least spread in `preload` (no integral, paper section 5), the
    /// paper law's criterion; the tuned law's eps is chosen for what its integral and
    /// feed-forward need (the preload that holds the flanks while delta carries the breakaway,
    /// `tuning::gains`). Candidates x0.7..x1.4 around it made the table worse than none on
    /// family 3 (sd 0.91 against 0.67 counts, settle p95 2.2 against 1.4 s, 300 targets),
    /// family 10 (5.13 against 4.21) and family 7's settling (253 against 229 ms); x1..x1.4
    /// alone as well (family 10: 6.10); the tuned eps alone: 0.67 / 1.40 s, 4.00, 185 ms.
    pub fn around_deg(eps_deg: f64) -> Self {
        Self::Candidates(vec![eps_deg.to_radians()])
    }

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
    #[error("the axis left the enabled state (it is {state}); the previous calibration stays in force")]
    AxisNotEnabled { state: &'static str },
    #[error("the axis did not switch to preload mode; the previous calibration stays in force")]
    ModeNotReached,
    #[error("another calibration job is running")]
    Busy,
}

/// Run the job on `runner` until it ends. `in_force` is the table to put back when the job ends
/// (the caller's current calibration). `progress` is called after every positioning.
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

fn run_inner<B: CanBus, C: Clock, S: CoSim>(
    runner: &mut Runner<B, C, S>,
    params: &JobParams,
    cancel: &AtomicBool,
    progress: &mut dyn FnMut(&Progress),
) -> Result<Vec<PointResult>, JobError> {
    check(runner, params)?;
    let mut job = Job::new(params.clone(), runner.controller().params())?;
    let start = Instant::now();
    let mut reported = 0;
    loop {
        // A step finishes at most one positioning, of the point being measured before it.
        let point = job.point().min(job.points().saturating_sub(1));
        let target_rad = job.current_target_rad();
        let step = job.step(runner, cancel);
        if job.positionings_done() > reported {
            reported = job.positionings_done();
            let elapsed = start.elapsed();
            let left = job.positionings_total().saturating_sub(reported);
            progress(&Progress {
                point,
                points: job.points(),
                target_rad,
                positionings_done: reported,
                positionings_total: job.positionings_total(),
                elapsed,
                eta: Some(elapsed.mul_f64(left as f64 / reported as f64)),
            });
        }
        match step {
            Step::Cycle => runner.run_cycle(),
            Step::Finished => break,
        }
    }
    job.into_results()
}

/// Check the parameters against the axis: it is in preload mode, and everything it will visit
/// lies within the limits.
pub fn check<B: CanBus, C: Clock, S: CoSim>(runner: &Runner<B, C, S>, params: &JobParams) -> Result<(), JobError> {
    if runner.controller().mode() != Mode::Preload {
        return Err(JobError::Invalid(format!(
            "the axis must be in preload mode, it is in {}",
            runner.controller().mode().name()
        )));
    }
    check_params(params, runner.controller().params())
}

/// Check the parameters against the axis' control parameters (limits, eps bounds), whatever
/// its mode.
pub fn check_params(params: &JobParams, p: &ControlParams) -> Result<(), JobError> {
    let bad = |m: String| Err(JobError::Invalid(m));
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

fn mean_sd(v: &[f64]) -> (f64, f64) {
    let n = v.len() as f64;
    let mean = v.iter().sum::<f64>() / n;
    let var = if v.len() > 1 { v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0) } else { 0.0 };
    (mean, var.sqrt())
}

/// What the caller does after [`Job::step`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Step {
    /// Run one control cycle, then call `step` again.
    Cycle,
    /// The job has ended ([`Job::outcome`] says how).
    Finished,
}

/// Where one positioning is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Phase {
    /// Between positionings: the next one starts with the move to its approach point.
    Start,
    /// Moving to the approach point (until the profile arrived or `limit` cycles).
    ToApproach,
    /// Holding at the approach point.
    Hold,
    /// Moving to the target.
    ToTarget,
    /// Waiting for the output encoder to stay quiet.
    Settle,
}

/// Which golden-section point is being measured.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Pending {
    X1,
    X2,
}

/// The eps search at one grid point.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Search {
    Candidates { index: usize },
    Golden { a: f64, b: f64, x1: f64, x2: f64, f1: f64, f2: f64, evaluated: usize, pending: Pending },
}

const GOLDEN: f64 = 0.618_033_988_749_894_9; // (sqrt 5 - 1) / 2

/// The calibration job as a per-cycle state machine. Built (and its storage allocated) by
/// [`Job::new`]; [`Job::step`] allocates nothing and never blocks.
#[derive(Debug, Clone)]
pub struct Job {
    params: JobParams,
    n_drives: usize,
    /// Each drive's configured eps over the largest.
    pattern: [f64; MAX_DRIVES],
    position_min_rad: f64,
    position_max_rad: f64,
    velocity_limit_rad_s: f64,
    /// One per grid point, trials pre-allocated; filled as the points are done.
    results: Vec<PointResult>,
    samples: Vec<f64>,
    point: usize,
    search: Search,
    eps_rad: f64,
    repeat: usize,
    phase: Phase,
    cycles: u32,
    limit: u32,
    from_rad: f64,
    anchor_rad: f64,
    quiet: u32,
    done: u64,
    total: u64,
    outcome: Option<Result<(), JobError>>,
}

impl Job {
    /// A job for an axis with these control parameters; the parameters are checked
    /// ([`check_params`]). This is where all of the job's memory is allocated.
    pub fn new(params: JobParams, axis: &ControlParams) -> Result<Self, JobError> {
        check_params(&params, axis)?;
        let n = axis.n_drives.min(MAX_DRIVES);
        let evaluations = params.eps.evaluations();
        let results = params
            .grid_rad
            .iter()
            .map(|&t| PointResult {
                target_rad: t,
                eps_rad: 0.0,
                delta_rad: 0.0,
                sd_rad: 0.0,
                trials: Vec::with_capacity(evaluations),
            })
            .collect();
        let total = params.positionings();
        let samples = Vec::with_capacity(params.repeats);
        let mut job = Self {
            n_drives: n,
            pattern: super::normalise(axis.eps_rad, n),
            position_min_rad: axis.position_min_rad,
            position_max_rad: axis.position_max_rad,
            velocity_limit_rad_s: axis.velocity_limit_rad_s,
            results,
            samples,
            point: 0,
            search: Search::Candidates { index: 0 },
            eps_rad: 0.0,
            repeat: 0,
            phase: Phase::Start,
            cycles: 0,
            limit: 0,
            from_rad: 0.0,
            anchor_rad: 0.0,
            quiet: 0,
            done: 0,
            total,
            outcome: None,
            params,
        };
        job.start_point();
        Ok(job)
    }

    pub fn params(&self) -> &JobParams {
        &self.params
    }

    pub fn positionings_done(&self) -> u64 {
        self.done
    }

    pub fn positionings_total(&self) -> u64 {
        self.total
    }

    /// The grid point being measured (0-based; `points()` once all are done).
    pub fn point(&self) -> usize {
        self.point
    }

    pub fn points(&self) -> usize {
        self.results.len()
    }

    /// The target being measured (the last one once all are done).
    pub fn current_target_rad(&self) -> f64 {
        self.params.grid_rad.get(self.point).or(self.params.grid_rad.last()).copied().unwrap_or(0.0)
    }

    /// None while running; then done, or why it stopped.
    pub fn outcome(&self) -> Option<&Result<(), JobError>> {
        self.outcome.as_ref()
    }

    /// End the job now with `why` (the daemon's side: a mode that was not reached, a busy slot).
    pub fn abort(&mut self, why: JobError) {
        if self.outcome.is_none() {
            self.outcome = Some(Err(why));
        }
    }

    /// The results, once the job has ended well.
    pub fn into_results(self) -> Result<Vec<PointResult>, JobError> {
        match self.outcome {
            Some(Ok(())) => Ok(self.results),
            Some(Err(e)) => Err(e),
            None => Err(JobError::Invalid("the job has not finished".into())),
        }
    }

    fn fail(&mut self, why: JobError) -> Step {
        self.outcome = Some(Err(why));
        Step::Finished
    }

    fn start_point(&mut self) {
        let Some(result) = self.results.get_mut(self.point) else { return };
        result.trials.clear();
        match &self.params.eps {
            EpsSearch::Candidates(c) => {
                self.search = Search::Candidates { index: 0 };
                self.eps_rad = c.first().copied().unwrap_or(0.0);
            }
            EpsSearch::Golden { lo_rad, hi_rad, .. } => {
                let (a, b) = (*lo_rad, *hi_rad);
                let x1 = b - GOLDEN * (b - a);
                let x2 = a + GOLDEN * (b - a);
                self.search = Search::Golden { a, b, x1, x2, f1: 0.0, f2: 0.0, evaluated: 0, pending: Pending::X1 };
                self.eps_rad = x1;
            }
        }
        self.repeat = 0;
        self.samples.clear();
    }

    /// The next eps to try after a trial gave spread `sd`, or None when the point is done.
    fn next_eps(&mut self, sd: f64) -> Option<f64> {
        let evaluations = self.params.eps.evaluations();
        match (&mut self.search, &self.params.eps) {
            (Search::Candidates { index }, EpsSearch::Candidates(c)) => {
                *index += 1;
                c.get(*index).copied()
            }
            (Search::Golden { a, b, x1, x2, f1, f2, evaluated, pending }, _) => {
                match pending {
                    Pending::X1 => *f1 = sd,
                    Pending::X2 => *f2 = sd,
                }
                *evaluated += 1;
                if *evaluated == 1 {
                    *pending = Pending::X2;
                    return Some(*x2);
                }
                if *evaluated >= evaluations {
                    return None;
                }
                if *f1 <= *f2 {
                    *b = *x2;
                    *x2 = *x1;
                    *f2 = *f1;
                    *x1 = *b - GOLDEN * (*b - *a);
                    *pending = Pending::X1;
                    Some(*x1)
                } else {
                    *a = *x1;
                    *x1 = *x2;
                    *f1 = *f2;
                    *x2 = *a + GOLDEN * (*b - *a);
                    *pending = Pending::X2;
                    Some(*x2)
                }
            }
            _ => None,
        }
    }

    /// Generous bound on a profile's time: the whole travel at a tenth of the velocity limit.
    fn travel_cycles(&self, d: f64) -> u32 {
        let period_s = 1e-4;
        (20.0 + 10.0 * d.abs() / self.velocity_limit_rad_s.max(1e-6) / period_s).min(1e7) as u32
    }

    /// A move with the trial eps on every drive and no feed-forward.
    fn trial_move<B: CanBus, C: Clock, S: CoSim>(&self, runner: &mut Runner<B, C, S>, target: f64) -> bool {
        let mut eps = [0.0; MAX_DRIVES];
        for (e, p) in eps.iter_mut().zip(&self.pattern).take(self.n_drives) {
            *e = self.eps_rad * p;
        }
        runner.set_target_with_offsets(target, eps, 0.0)
    }

    /// A positioning has settled: record it, and go on to the next repeat, eps or point.
    fn positioned(&mut self, y: f64) {
        self.samples.push(y);
        self.done += 1;
        self.repeat += 1;
        self.phase = Phase::Start;
        if self.repeat < self.params.repeats {
            return;
        }
        let (mean, sd) = mean_sd(&self.samples);
        let trial = Trial { eps_rad: self.eps_rad, mean_rad: mean, sd_rad: sd };
        if let Some(r) = self.results.get_mut(self.point) {
            r.trials.push(trial);
        }
        self.repeat = 0;
        self.samples.clear();
        if let Some(eps) = self.next_eps(sd) {
            self.eps_rad = eps;
            return;
        }
        if let Some(r) = self.results.get_mut(self.point) {
            // Least spread; ties go to the smaller eps (less preload, less heat).
            let best = r
                .trials
                .iter()
                .copied()
                .min_by(|p, q| p.sd_rad.total_cmp(&q.sd_rad).then(p.eps_rad.total_cmp(&q.eps_rad)))
                .unwrap_or(trial);
            r.eps_rad = best.eps_rad;
            r.delta_rad = r.target_rad - best.mean_rad;
            r.sd_rad = best.sd_rad;
        }
        self.point += 1;
        self.start_point();
    }

    /// Called between two control cycles: decides what the axis does next. Returns whether
    /// to run another cycle. Allocates nothing, blocks on nothing.
    pub fn step<B: CanBus, C: Clock, S: CoSim>(&mut self, runner: &mut Runner<B, C, S>, cancel: &AtomicBool) -> Step {
        if self.outcome.is_some() {
            return Step::Finished;
        }
        let state = runner.axis_state();
        if state != AxisState::Enabled && self.phase != Phase::Start {
            return self.fail(JobError::AxisNotEnabled { state: state.name() });
        }
        let settle = self.params.settle;
        loop {
            match self.phase {
                Phase::Start => {
                    let Some(&target) = self.params.grid_rad.get(self.point) else {
                        self.outcome = Some(Ok(()));
                        return Step::Finished;
                    };
                    let dir = self.params.approaches[self.repeat % self.params.approaches.len()];
                    let (lo, hi) = (self.position_min_rad, self.position_max_rad);
                    self.from_rad = approach_point(target, dir, self.params.approach_distance_rad, lo, hi);
                    let here = runner.output_position_rad();
                    if !self.trial_move(runner, self.from_rad) {
                        return self.fail(JobError::Refused { target_rad: self.from_rad });
                    }
                    self.limit = self.travel_cycles(self.from_rad - here);
                    self.cycles = 0;
                    self.phase = Phase::ToApproach;
                }
                Phase::ToApproach | Phase::ToTarget => {
                    let arrived = self.cycles > 0 && runner.controller().profile().done();
                    if arrived || self.cycles >= self.limit {
                        self.cycles = 0;
                        if self.phase == Phase::ToApproach {
                            self.phase = Phase::Hold;
                        } else {
                            self.phase = Phase::Settle;
                            self.anchor_rad = runner.output_position_rad();
                            self.quiet = 0;
                        }
                        continue;
                    }
                    if cancel.load(Ordering::Relaxed) {
                        return self.fail(JobError::Cancelled);
                    }
                    self.cycles += 1;
                    return Step::Cycle;
                }
                Phase::Hold => {
                    if self.cycles >= settle.approach_hold_cycles {
                        let target = self.params.grid_rad[self.point];
                        if !self.trial_move(runner, target) {
                            return self.fail(JobError::Refused { target_rad: target });
                        }
                        self.limit = self.travel_cycles(target - self.from_rad);
                        self.cycles = 0;
                        self.phase = Phase::ToTarget;
                        continue;
                    }
                    self.cycles += 1;
                    return Step::Cycle;
                }
                Phase::Settle => {
                    let y = runner.output_position_rad();
                    if self.cycles > 0 {
                        if (y - self.anchor_rad).abs() <= settle.quiet_band_rad {
                            self.quiet += 1;
                            if self.quiet >= settle.quiet_cycles {
                                self.positioned(y);
                                continue;
                            }
                        } else {
                            self.anchor_rad = y;
                            self.quiet = 0;
                        }
                    }
                    if self.cycles >= settle.max_cycles {
                        self.positioned(y);
                        continue;
                    }
                    if cancel.load(Ordering::Relaxed) {
                        return self.fail(JobError::Cancelled);
                    }
                    self.cycles += 1;
                    return Step::Cycle;
                }
            }
        }
    }
}
