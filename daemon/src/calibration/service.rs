//! The daemon's calibration job: `calibrate`, `calibration_status`, `calibration_cancel` and
//! `calibration_load` on the socket API, on whatever plant the daemon drives.
//!
//! Three threads take part, and only lock-free rings join them to the control thread:
//!
//! - the API thread ([`Service`]) checks a request, builds the [`Job`] (all its memory is
//!   allocated there), and sends it to the control thread in a `Box` through a ring of
//!   [`ToControl`] messages; a `calibration_load` reads and validates the file there too and
//!   sends the [`Table`] the same way;
//! - the control thread ([`ControlSide::before_cycle`], called between two cycles) switches the
//!   axis to `preload`, steps the job once per cycle, publishes its progress in atomics, and
//!   hands the job back when it ends (and, after a table swap, the table it replaced), through
//!   a ring of [`FromControl`] messages. It never allocates, frees, blocks or formats: a message
//!   is taken only when its answer has room, and anything it cannot hand back yet waits in a
//!   slot for the next cycle;
//! - identification (`tune`) goes the same way in two stages ([`IdentifyJob`]): the API thread
//!   allocates its storage, the control thread runs the sweeps, the worker fits what the
//!   shuttles need ([`identify::between_stages`]) and sends it back, the control thread runs
//!   the shuttles and breakaways, the worker estimates and tunes. A cancel is seen at the next
//!   cycle of either stage; a stage that ends without its result puts the axis back in its mode;
//! - the worker thread (`tandem-calibration`) takes what comes back: it fits the spline and the
//!   MLP ([`CalibrationFile::build`], as `tandem-calibrate` does), writes the file, loads it back
//!   through the same validation as `calibration_load` and sends the table to be installed; and
//!   it drops the tables the control thread retired.
//!
//! A cancelled or failed job leaves the table in force untouched (the job never installs trial
//! tables: its eps go in with each move). At its end the axis is stopped where it is, the mode
//! it had is restored and its target re-issued, so the table in force applies again.

use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU8, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use serde_json::{Map, Value};

use super::Table;
use super::file::{CalibrationFile, FitParams, TuningRecord, apply_tuning, load_for_config, now_rfc3339};
use super::identify::{self, IdentifyError, Plan, Recorded};
use super::job::{Approach, EpsSearch, Job, JobError, JobParams, Step};
use super::mlp::MlpParams;
use crate::config::Config;
use crate::cycle::clock::Clock;
use crate::cycle::runner::{CoSim, Runner};
use crate::telemetry::{AxisState, Command, LiveParams, Mode, StatusSnapshot};
use tandem_drivers::CanBus;
use tandem_proto::request::{self as proto, CalModel, CalibrateRequest, EpsRequest, Tune};
use tandem_proto::{code, reply};

/// Messages to the control thread.
// A table travels by value: in a Box, the control thread would free the box when it moves the
// table out.
#[allow(clippy::large_enum_variant)]
#[derive(Debug)]
pub enum ToControl {
    /// Run this job.
    Start(Box<Job>),
    /// Run these identification experiments (the tuning's first half).
    Identify(Box<IdentifyJob>),
    /// Put these parameters in force (a tuning's gains, before its calibration job).
    Params(LiveParams),
    /// Put this table in force, and these parameters (a file's tuning) with it.
    Install(Table, Option<LiveParams>),
}

/// Messages from the control thread.
#[allow(clippy::large_enum_variant)] // as ToControl: boxing would allocate on the control thread
#[derive(Debug)]
pub enum FromControl {
    /// The job ended (its outcome says how).
    Finished(Box<Job>),
    /// The identification experiments ended (their outcome says how).
    Identified(Box<IdentifyJob>),
    /// A table was installed; this is the one it replaced, to be dropped here.
    Retired(Option<Table>),
}

/// Identification experiments for the control thread, one stage of them: the plan, the storage
/// they fill (allocated by the API thread, [`Recorded::prepare`]) and how the stage ended. The
/// worker runs the fits between the stages ([`identify::between_stages`]) and sends the job
/// back for the next; the control thread only steps the runner and fills the storage.
#[derive(Debug)]
pub struct IdentifyJob {
    pub plan: Plan,
    pub stage: identify::Stage,
    pub recorded: Recorded,
    /// Set by the control thread when the stage ends.
    pub outcome: Option<Result<(), IdentifyError>>,
}

/// Ring sizes. The control thread takes a message only when the other ring has room for its
/// answers, so neither ring can make it wait or drop.
const TO_CONTROL_SLOTS: usize = 4;
const FROM_CONTROL_SLOTS: usize = 8;
/// How long the control thread waits for the switch to `preload` (its preload ramp).
const MODE_SWITCH_TIMEOUT_NS: u64 = 5_000_000_000;
/// The worker's poll of the ring from the control thread.
const WORKER_POLL: Duration = Duration::from_millis(5);

/// What the control thread is doing with a job (published for the API).
const STAGE_IDLE: u8 = 0;
const STAGE_PREPARING: u8 = 1;
const STAGE_RUNNING: u8 = 2;
const STAGE_RESTORING: u8 = 3;
const STAGE_IDENTIFYING: u8 = 4;
/// Between the identification's stages: the worker fits the sweeps.
const STAGE_IDENTIFY_FITTING: u8 = 5;

/// Progress the control thread publishes, and the cancel flag it reads: atomics only.
#[derive(Debug, Default)]
struct Shared {
    cancel: AtomicBool,
    done: AtomicU64,
    point: AtomicU64,
    stage: AtomicU8,
}

/// Where the control thread is with a job.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Stage {
    /// Switching the axis to `preload` and waiting for its preload ramp.
    Prepare,
    Run,
    /// The job ended: back to the mode it had, its target re-issued.
    Restore,
}

/// A job the control thread is running.
#[derive(Debug)]
struct Active {
    job: Box<Job>,
    stage: Stage,
    mode_asked: bool,
    prev_mode: Mode,
    /// Cycles in this stage.
    cycles: u64,
}

/// The control thread's end: call [`ControlSide::before_cycle`] before every `run_cycle`.
#[derive(Debug)]
pub struct ControlSide {
    rx: rtrb::Consumer<ToControl>,
    tx: rtrb::Producer<FromControl>,
    shared: Arc<Shared>,
    active: Option<Active>,
    /// A message the ring had no room for; sent first next time.
    outbox: Option<FromControl>,
}

/// The mode is `mode` and its preload ramp is over.
fn settled_in<B: CanBus, C: Clock, S: CoSim>(r: &Runner<B, C, S>, mode: Mode) -> bool {
    r.controller().mode() == mode && (mode == Mode::Single || r.controller().preload_scale() >= 1.0)
}

impl ControlSide {
    fn send(&mut self, m: FromControl) {
        if let Err(rtrb::PushError::Full(m)) = self.tx.push(m) {
            self.outbox = Some(m);
        }
    }

    /// Between two cycles: take a new job or table, step the job in progress. Allocates
    /// nothing, frees nothing, never blocks.
    pub fn before_cycle<B: CanBus, C: Clock, S: CoSim>(&mut self, r: &mut Runner<B, C, S>) {
        if let Some(m) = self.outbox.take() {
            self.send(m);
        }
        if self.outbox.is_none()
            && self.tx.slots() >= 2
            && let Ok(msg) = self.rx.pop()
        {
            match msg {
                ToControl::Install(table, params) => {
                    let old = r.replace_calibration(Some(table));
                    if let Some(p) = params {
                        // As a SIGHUP reload: recorded, and replayed, as a command.
                        r.command(Command::SetParams(p));
                    }
                    self.send(FromControl::Retired(old));
                }
                ToControl::Params(p) => r.command(Command::SetParams(p)),
                ToControl::Identify(mut job) => {
                    // The experiments run here, cycle after cycle at the axis' own deadlines
                    // (the runner's, as every cycle), with every supervision on; their storage
                    // was allocated by the API thread. A cancel (the API's, or the daemon
                    // stopping) ends them at the next cycle.
                    let outcome = if self.active.is_some() {
                        Err(IdentifyError::Unfit("a calibration job is running"))
                    } else if r.axis_state() != AxisState::Enabled {
                        Err(IdentifyError::NotEnabled(r.axis_state().name(), "the start of identification"))
                    } else {
                        self.shared.stage.store(STAGE_IDENTIFYING, Ordering::Relaxed);
                        let IdentifyJob { plan, stage, recorded, .. } = &mut *job;
                        let out = identify::run_stage(r, *stage, plan, recorded, &self.shared.cancel, &mut |_| {});
                        let next = match (&out, *stage) {
                            (Ok(()), identify::Stage::Sweeps) => STAGE_IDENTIFY_FITTING,
                            _ => STAGE_IDLE,
                        };
                        // Cancelled or failed once the experiments had started: stop where the
                        // axis is, in the mode it had (as a job's end), its target re-issued.
                        if out.is_err() && recorded.home_rad.is_finite() && r.axis_state().accepts_moves() {
                            r.command(Command::Stop);
                            if r.controller().mode() != recorded.start_mode {
                                r.command(Command::SetMode(recorded.start_mode));
                            }
                            let target = r.controller().profile().target_rad;
                            r.set_target(target);
                        }
                        self.shared.stage.store(next, Ordering::Relaxed);
                        out
                    };
                    job.outcome = Some(outcome);
                    self.send(FromControl::Identified(job));
                }
                ToControl::Start(mut job) => {
                    if self.active.is_some() {
                        job.abort(JobError::Busy);
                        self.send(FromControl::Finished(job));
                    } else {
                        self.shared.done.store(0, Ordering::Relaxed);
                        self.shared.point.store(0, Ordering::Relaxed);
                        self.shared.stage.store(STAGE_PREPARING, Ordering::Relaxed);
                        let prev_mode = r.controller().mode();
                        self.active =
                            Some(Active { job, stage: Stage::Prepare, mode_asked: false, prev_mode, cycles: 0 });
                    }
                }
            }
        }
        let timeout_cycles = MODE_SWITCH_TIMEOUT_NS / r.period_ns().max(1);
        let Some(a) = self.active.as_mut() else { return };
        a.cycles += 1;
        if a.stage == Stage::Prepare {
            if self.shared.cancel.load(Ordering::Relaxed) {
                a.job.abort(JobError::Cancelled);
            } else if r.axis_state() != AxisState::Enabled {
                a.job.abort(JobError::AxisNotEnabled { state: r.axis_state().name() });
            } else if settled_in(r, Mode::Preload) {
                a.stage = Stage::Run;
                self.shared.stage.store(STAGE_RUNNING, Ordering::Relaxed);
            } else if r.controller().mode() != Mode::Preload && !a.mode_asked {
                r.command(Command::SetMode(Mode::Preload));
                a.mode_asked = true;
            } else if a.cycles > timeout_cycles {
                a.job.abort(JobError::ModeNotReached);
            }
        }
        if a.stage == Stage::Run {
            let ended = a.job.outcome().is_some() || {
                let step = a.job.step(r, &self.shared.cancel);
                self.shared.done.store(a.job.positionings_done(), Ordering::Relaxed);
                self.shared.point.store(a.job.point() as u64, Ordering::Relaxed);
                step == Step::Finished
            };
            if !ended {
                return;
            }
        }
        if a.stage != Stage::Restore && a.job.outcome().is_some() {
            // Stop where the axis is (unless the job ended well, at rest on its target) and go
            // back to the mode it had.
            a.stage = Stage::Restore;
            a.cycles = 0;
            self.shared.stage.store(STAGE_RESTORING, Ordering::Relaxed);
            a.mode_asked = false;
            if r.axis_state().accepts_moves() && !matches!(a.job.outcome(), Some(Ok(()))) {
                r.command(Command::Stop);
            }
        }
        if a.stage == Stage::Restore {
            let moves = r.axis_state().accepts_moves();
            // The mode changes at once, in motion or not: the runner's slew limit holds only at
            // rest, so a stop or a move during the mode's ramp lands without a fault.
            if moves && !a.mode_asked {
                a.mode_asked = true;
                if r.controller().mode() != a.prev_mode {
                    r.command(Command::SetMode(a.prev_mode));
                }
                // Re-issued, so the table in force applies at the target again.
                let target = r.controller().profile().target_rad;
                r.set_target(target);
            }
            // The hand-back waits while the ring is full (the job stays ended meanwhile).
            if self.outbox.is_none()
                && self.tx.slots() >= 1
                && let Some(a) = self.active.take()
            {
                self.shared.stage.store(STAGE_IDLE, Ordering::Relaxed);
                self.send(FromControl::Finished(a.job));
            }
        }
    }

    /// Whether a job is in progress on the control thread.
    pub fn busy(&self) -> bool {
        self.active.is_some()
    }
}

/// A refused calibration request: an API error code and one line.
#[derive(Debug, Clone, PartialEq)]
pub struct CalError {
    pub code: &'static str,
    pub message: String,
}

/// A reply body as the fields the API adds `ok` and `id` to.
fn fields(body: &impl serde::Serialize) -> Map<String, Value> {
    match serde_json::to_value(body) {
        Ok(Value::Object(m)) => m,
        _ => Map::new(),
    }
}

fn refuse(code: &'static str, message: impl Into<String>) -> CalError {
    CalError { code, message: message.into() }
}

/// A `calibrate` request, parsed.
#[derive(Debug, Clone, PartialEq)]
pub struct Spec {
    pub params: JobParams,
    pub fit: FitParams,
    /// Where the file goes (absolute); None: the default next to the socket.
    pub out: Option<PathBuf>,
    /// Tune first (identify, choose eps and gains), tune only, or not.
    pub tune: Tune,
    /// The request named its eps search; otherwise, after a tuning, the job tries eps around
    /// the tuned one.
    pub eps_given: bool,
    /// Identification repeats (each experiment this many times, for the estimates' sd).
    pub tune_repeats: usize,
}

fn count(v: Option<u64>, key: &str, default: usize, max: usize) -> Result<usize, CalError> {
    match v {
        None => Ok(default),
        Some(n) if n as usize <= max => Ok(n as usize),
        Some(n) => Err(refuse(code::OUT_OF_RANGE, format!("field `{key}` is {n}, at most {max} is allowed"))),
    }
}

/// Checks a `calibrate` request (its form was read by serde, see
/// [`tandem_proto::CalibrateRequest`]; each missing field takes the `tandem-calibrate
/// calibrate` default). The axis checks come at start.
pub fn parse_spec(req: &CalibrateRequest) -> Result<Spec, CalError> {
    let defaults = JobParams::modest();
    let grid_rad = match req.grid_deg {
        None => defaults.grid_rad.clone(),
        Some([start, stop, step]) => {
            if !(start.is_finite() && stop.is_finite() && step.is_finite() && step > 0.0 && stop >= start) {
                return Err(refuse(
                    code::BAD_REQUEST,
                    "field `grid_deg` is [start, stop, step] with step > 0 and stop >= start",
                ));
            }
            if (stop - start) / step > 100_000.0 {
                return Err(refuse(code::OUT_OF_RANGE, "field `grid_deg` has more than 100000 points"));
            }
            JobParams::grid_deg(start, stop, step)
        }
    };
    let eps = match &req.eps {
        None => defaults.eps.clone(),
        Some(EpsRequest::CandidatesDeg(c)) => EpsSearch::Candidates(c.iter().map(|x| x.to_radians()).collect()),
        Some(EpsRequest::GoldenDeg(g)) => {
            let [lo, hi, n] = *g;
            if !((0.0..=1000.0).contains(&n) && n.fract() == 0.0) {
                return Err(refuse(
                    code::BAD_REQUEST,
                    "eps.golden_deg is [lo, hi, evaluations], evaluations a whole number up to 1000",
                ));
            }
            EpsSearch::Golden { lo_rad: lo.to_radians(), hi_rad: hi.to_radians(), evaluations: n as usize }
        }
    };
    let repeats = count(req.repeats, "repeats", defaults.repeats, 10_000)?;
    let approaches = match &req.approaches {
        None => defaults.approaches.clone(),
        Some(a) => a
            .iter()
            .map(|x| match x {
                proto::Approach::Below => Approach::Below,
                proto::Approach::Above => Approach::Above,
            })
            .collect(),
    };
    let approach_distance_rad = req.approach_distance_deg.map_or(defaults.approach_distance_rad, f64::to_radians);
    let fit_default = FitParams::default();
    let mlp_default = MlpParams::default();
    let fit = FitParams {
        n_knots: count(req.knots, "knots", fit_default.n_knots, 10_000)?,
        mlp: MlpParams {
            hidden: count(req.mlp_hidden, "mlp_hidden", mlp_default.hidden, 256)?.max(1),
            iterations: count(req.mlp_iterations, "mlp_iterations", mlp_default.iterations, 10_000_000)?,
            ..mlp_default
        },
        use_mlp: req.model == Some(CalModel::Mlp),
    };
    let out = match &req.out {
        None => None,
        Some(s) => {
            let p = PathBuf::from(s);
            if !p.is_absolute() {
                return Err(refuse(code::BAD_REQUEST, format!("field `out` must be an absolute path, got {s:?}")));
            }
            Some(p)
        }
    };
    let params = JobParams { grid_rad, eps, repeats, approaches, approach_distance_rad, ..defaults };
    let tune_repeats = count(req.tune_repeats, "tune_repeats", Plan::default().repeats, 100)?.max(1);
    Ok(Spec { params, fit, out, tune: req.tune.unwrap_or_default(), eps_given: req.eps.is_some(), tune_repeats })
}

/// Where a job is, as `calibration_status` names it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
enum JobState {
    #[default]
    Idle,
    Running,
    Fitting,
    Done,
    Cancelled,
    Failed,
}

impl JobState {
    fn name(self) -> &'static str {
        match self {
            Self::Idle => "idle",
            Self::Running => "running",
            Self::Fitting => "fitting",
            Self::Done => "done",
            Self::Cancelled => "cancelled",
            Self::Failed => "failed",
        }
    }
}

/// Which calibration is in force.
#[derive(Debug, Clone, PartialEq, Default)]
struct InForce {
    /// "none", "config" (axis.calibration_file at start), "job" or "load".
    origin: &'static str,
    file: Option<PathBuf>,
    model: Option<String>,
    job: Option<u64>,
    /// When it was installed (RFC 3339 UTC).
    since: Option<String>,
}

impl InForce {
    fn view(&self) -> reply::InForce {
        reply::InForce {
            origin: self.origin.to_owned(),
            file: self.file.as_ref().map(|p| p.display().to_string()),
            model: self.model.clone(),
            job: self.job,
            since: self.since.clone(),
        }
    }
}

#[derive(Debug, Default)]
struct State {
    job: u64,
    state: JobState,
    started: Option<Instant>,
    /// Wall time of the ended job, s.
    elapsed_s: f64,
    error: Option<String>,
    out: Option<PathBuf>,
    spec: Option<Spec>,
    total: u64,
    points: usize,
    /// Positionings done and the grid point reached when the job ended.
    done: u64,
    point: usize,
    /// A cancel came while fitting: the result is not installed.
    cancel_fit: bool,
    /// The tuning this job found (it goes into the file with the table).
    tuning: Option<TuningRecord>,
    /// When the identification started (its wall time goes into the tuning).
    identify_started: Option<Instant>,
    /// The config with that tuning in force (the table is measured and fitted on it).
    tuned_cfg: Option<Config>,
    /// The parameters of the calibration in force (the config's, or its tuning's): what comes
    /// back when a job that put a new tuning's gains in force ends without a result.
    live: Option<LiveParams>,
    in_force: InForce,
    /// Installs sent to the control thread, not yet acknowledged (in order).
    pending: VecDeque<InForce>,
}

/// The API and worker side of the calibration job.
pub struct Service {
    cfg: Config,
    default_out: PathBuf,
    to_control: Mutex<rtrb::Producer<ToControl>>,
    shared: Arc<Shared>,
    state: Mutex<State>,
}

impl std::fmt::Debug for Service {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Service").field("axis", &self.cfg.axis.name).finish()
    }
}

/// The worker thread; stops (and is joined) when dropped.
#[derive(Debug)]
pub struct Worker {
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Drop for Worker {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take()
            && t.join().is_err()
        {
            tracing::error!("the calibration thread panicked");
        }
    }
}

/// Build the service for `cfg`, with `table` (loaded at startup from `axis.calibration_file`,
/// see [`super::file::load_configured`]) in force: the API's end, the control thread's end, and
/// the worker thread. The default output file is `calibration-<axis>.toml` beside the socket.
pub fn start(cfg: &Config, table: Option<&Table>) -> Result<(Arc<Service>, ControlSide, Worker), String> {
    let (to_tx, to_rx) = rtrb::RingBuffer::new(TO_CONTROL_SLOTS);
    let (from_tx, from_rx) = rtrb::RingBuffer::new(FROM_CONTROL_SLOTS);
    let shared = Arc::new(Shared::default());
    let dir = cfg.daemon.socket_path.parent().map_or_else(|| PathBuf::from("/tmp"), Path::to_path_buf);
    let in_force = match table {
        Some(t) => InForce {
            origin: "config",
            file: configured_file(cfg),
            model: Some(model_name(t).to_string()),
            since: Some(now_rfc3339()),
            job: None,
        },
        None => InForce { origin: "none", ..InForce::default() },
    };
    let service = Arc::new(Service {
        cfg: cfg.clone(),
        default_out: dir.join(format!("calibration-{}.toml", cfg.axis.name)),
        to_control: Mutex::new(to_tx),
        shared: Arc::clone(&shared),
        state: Mutex::new(State { in_force, live: Some(cfg.live_params()), ..State::default() }),
    });
    let control = ControlSide { rx: to_rx, tx: from_tx, shared, active: None, outbox: None };
    let stop = Arc::new(AtomicBool::new(false));
    let thread = {
        let service = Arc::clone(&service);
        let stop = Arc::clone(&stop);
        std::thread::Builder::new()
            .name("tandem-calibration".into())
            .spawn(move || worker(&service, from_rx, &stop))
            .map_err(|e| format!("cannot start the calibration thread: {e}"))?
    };
    Ok((service, control, Worker { stop, thread: Some(thread) }))
}

/// `axis.calibration_file` of the config, resolved (relative to the config file's directory).
fn configured_file(cfg: &Config) -> Option<PathBuf> {
    cfg.calibration_file.as_ref().map(|c| c.path.clone())
}

fn model_name(t: &Table) -> &'static str {
    match t.model() {
        super::Model::Empty => "none",
        super::Model::Constant { .. } => super::file::TUNING_ONLY_MODEL,
        super::Model::Spline { .. } => "spline",
        super::Model::Mlp(_) => "mlp",
    }
}

fn worker(service: &Service, mut rx: rtrb::Consumer<FromControl>, stop: &AtomicBool) {
    while !stop.load(Ordering::Relaxed) {
        match rx.pop() {
            Ok(FromControl::Finished(job)) => service.job_ended(*job),
            Ok(FromControl::Identified(job)) => service.identified(*job),
            Ok(FromControl::Retired(old)) => {
                drop(old);
                let mut s = service.lock();
                if let Some(next) = s.pending.pop_front() {
                    tracing::info!(
                        "calibration in force: {} ({})",
                        next.file.as_ref().map_or("-".into(), |p| p.display().to_string()),
                        next.model.as_deref().unwrap_or("-")
                    );
                    s.in_force = InForce { since: Some(now_rfc3339()), ..next };
                }
            }
            Err(_) => std::thread::sleep(WORKER_POLL),
        }
    }
}

impl Service {
    fn lock(&self) -> MutexGuard<'_, State> {
        // A panic while holding it leaves plain data behind; carry on with it.
        self.state.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    fn send(&self, m: ToControl) -> Result<(), CalError> {
        let mut p = self.to_control.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
        p.push(m).map_err(|_| {
            refuse(code::BUSY, "the control thread has not taken the last calibration message yet; try again")
        })
    }

    /// Whether a job is moving the axis (moves and mode changes are refused meanwhile).
    pub fn moving(&self) -> bool {
        self.lock().state == JobState::Running
    }

    /// `calibrate`: check against the axis and its state, build the job, send it.
    pub fn start(&self, spec: Spec, status: &StatusSnapshot) -> Result<Map<String, Value>, CalError> {
        let mut s = self.lock();
        if matches!(s.state, JobState::Running | JobState::Fitting) {
            return Err(refuse(
                code::BAD_STATE,
                format!("calibration job {} is {}; calibration_cancel stops it", s.job, s.state.name()),
            ));
        }
        if status.axis_state != AxisState::Enabled {
            return Err(refuse(
                code::NOT_ENABLED,
                format!("axis is {}; a calibration needs it enabled", status.axis_state.name()),
            ));
        }
        let active = status.active_drives.count_ones();
        if active < 2 {
            return Err(refuse(code::BAD_STATE, format!("a calibration needs 2 active drives, the axis has {active}")));
        }
        let out = spec.out.clone().unwrap_or_else(|| self.default_out.clone());
        match out.parent() {
            Some(dir) if dir.is_dir() => {}
            _ => {
                return Err(refuse(
                    code::BAD_REQUEST,
                    format!("cannot write {}: its directory does not exist", out.display()),
                ));
            }
        }
        if out.is_dir() {
            return Err(refuse(code::BAD_REQUEST, format!("cannot write {}: it is a directory", out.display())));
        }
        let job = Job::new(spec.params.clone(), &self.cfg.control).map_err(|e| match e {
            JobError::Invalid(m) => refuse(code::OUT_OF_RANGE, m),
            other => refuse(code::BAD_STATE, other.to_string()),
        })?;
        if spec.tune != Tune::Only && spec.params.grid_rad.len() < 4 {
            return Err(refuse(
                code::OUT_OF_RANGE,
                format!("a fit needs at least 4 grid points, the grid has {}", spec.params.grid_rad.len()),
            ));
        }
        let (total, points) = match spec.tune {
            Tune::Only => (0, 0),
            _ => (job.positionings_total(), job.points()),
        };
        self.shared.cancel.store(false, Ordering::Relaxed);
        self.shared.done.store(0, Ordering::Relaxed);
        self.shared.point.store(0, Ordering::Relaxed);
        match spec.tune {
            Tune::No => self.send(ToControl::Start(Box::new(job)))?,
            // Identification first; the worker tunes from it, then starts the table's job.
            Tune::First | Tune::Only => {
                let plan = Plan { repeats: spec.tune_repeats, ..Plan::default() };
                let recorded = Recorded::prepare(&plan, &self.cfg.control, self.cfg.daemon.period_ns);
                self.send(ToControl::Identify(Box::new(IdentifyJob {
                    plan,
                    stage: identify::Stage::Sweeps,
                    recorded,
                    outcome: None,
                })))?;
            }
        }
        s.job += 1;
        s.state = JobState::Running;
        s.started = Some(Instant::now());
        s.identify_started = (spec.tune != Tune::No).then(Instant::now);
        s.tuning = None;
        s.tuned_cfg = None;
        s.error = None;
        s.out = Some(out.clone());
        let tune = spec.tune;
        s.spec = Some(spec);
        s.total = total;
        s.points = points;
        s.done = 0;
        s.point = 0;
        s.cancel_fit = false;
        tracing::info!(
            "calibration job {} started (tuning: {}): {points} points, {total} positionings, to {}",
            s.job,
            tune.name(),
            out.display()
        );
        Ok(fields(&reply::CalibrateReply {
            job: s.job,
            points,
            positionings_total: total,
            out: out.display().to_string(),
            tune: Some(tune.name().to_owned()),
        }))
    }

    /// The worker: the identification experiments came back. Estimate the model, choose eps
    /// and gains; then either write the tuning alone and put it in force (`tune: only`), or
    /// put its gains in force and start the table's job with them (`tune: first`).
    fn identified(&self, mut job: IdentifyJob) {
        let (spec, out, id, started) = {
            let s = self.lock();
            (s.spec.clone(), s.out.clone(), s.job, s.identify_started)
        };
        let fail = |state: JobState, e: String| {
            let mut s = self.lock();
            tracing::info!("calibration job {id}: {e}");
            s.state = state;
            s.error = Some(format!("{e}; the previous calibration stays in force"));
            s.elapsed_s = s.started.map_or(0.0, |t| t.elapsed().as_secs_f64());
        };
        let recorded = match job.outcome.take() {
            Some(Ok(())) if job.stage == identify::Stage::Sweeps => {
                // The fits the shuttles need, here; then the second stage.
                // A cancel meanwhile is seen by the control thread at the second stage's first
                // cycle: it puts the axis back in its mode and hands the job back, cancelled.
                identify::between_stages(&mut job.recorded);
                job.stage = identify::Stage::Shuttles;
                if let Err(e) = self.send(ToControl::Identify(Box::new(job))) {
                    return fail(JobState::Failed, e.message);
                }
                return;
            }
            Some(Ok(())) => job.recorded,
            Some(Err(IdentifyError::Cancelled)) => return fail(JobState::Cancelled, "identification cancelled".into()),
            Some(Err(e)) => return fail(JobState::Failed, format!("identification: {e}")),
            None => return fail(JobState::Failed, "identification did not run".into()),
        };
        let (Some(spec), Some(out)) = (spec, out) else { return };
        if self.lock().cancel_fit || self.shared.cancel.load(Ordering::Relaxed) {
            return fail(JobState::Cancelled, "cancelled".into());
        }
        let experiment_s = recorded.cycles as f64 * recorded.period_s;
        let model = identify::estimate(&recorded);
        let tuned = crate::tuning::gains::tune(&model, &self.cfg);
        let record = TuningRecord {
            experiment_s,
            wall_s: started.map_or(0.0, |t| t.elapsed().as_secs_f64()),
            eps_deg: tuned.eps_deg,
            notes: tuned.notes,
            control: tuned.control,
            axis: tuned.axis,
            model,
        };
        let tuned_cfg = match apply_tuning(&self.cfg, &record) {
            Ok(c) => c,
            Err(e) => return fail(JobState::Failed, format!("tuning: {e}")),
        };
        tracing::info!(
            "calibration job {id}: identified in {experiment_s:.1} s of experiments; eps {:?} deg",
            record.eps_deg
        );
        if spec.tune == Tune::Only {
            let written = CalibrationFile::tuning_only(&self.cfg, record)
                .and_then(|f| write_atomically(&f, &out))
                .and_then(|()| self.read_file(&out, None));
            return match written {
                Err(e) => fail(JobState::Failed, e),
                Ok((table, params)) => self.install_result(id, &out, table, params),
            };
        }
        // The table is measured with the tuned gains, at eps around the tuned one unless the
        // request named its own.
        let eps_mag = record.eps_deg.iter().fold(0.0f64, |m, e| m.max(e.abs()));
        let params = if spec.eps_given {
            spec.params.clone()
        } else {
            JobParams { eps: EpsSearch::around_deg(eps_mag), ..spec.params.clone() }
        };
        let job = match Job::new(params.clone(), &tuned_cfg.control) {
            Ok(j) => j,
            Err(e) => return fail(JobState::Failed, format!("the table's job with the tuned gains: {e}")),
        };
        let total = job.positionings_total();
        if let Err(e) = self.send(ToControl::Params(tuned_cfg.live_params())) {
            return fail(JobState::Failed, e.message);
        }
        if let Err(e) = self.send(ToControl::Start(Box::new(job))) {
            return fail(JobState::Failed, e.message);
        }
        let mut s = self.lock();
        s.total = total;
        s.tuning = Some(record);
        s.tuned_cfg = Some(tuned_cfg);
        if let Some(sp) = s.spec.as_mut() {
            sp.params = params;
        }
    }

    /// Put a finished job's file in force: its table and its tuning's gains.
    fn install_result(&self, id: u64, out: &Path, table: Table, params: Option<LiveParams>) {
        let model = model_name(&table).to_string();
        let sent = self.send(ToControl::Install(table, params));
        let mut s = self.lock();
        s.elapsed_s = s.started.map_or(0.0, |t| t.elapsed().as_secs_f64());
        match sent {
            Ok(()) => {
                if params.is_some() {
                    s.live = params;
                }
                s.pending.push_back(InForce {
                    origin: "job",
                    file: Some(out.to_path_buf()),
                    model: Some(model),
                    job: Some(id),
                    since: None,
                });
                s.state = JobState::Done;
                tracing::info!("calibration job {id}: written to {} and installed", out.display());
            }
            Err(e) => {
                s.state = JobState::Failed;
                s.error = Some(format!("{}; {} is written, load it with calibration_load", e.message, out.display()));
            }
        }
    }

    /// `calibration_status`.
    pub fn status(&self) -> Map<String, Value> {
        let s = self.lock();
        let running = s.state == JobState::Running;
        let (done, elapsed_s) = if running {
            (self.shared.done.load(Ordering::Relaxed), s.started.map_or(0.0, |t| t.elapsed().as_secs_f64()))
        } else if s.state == JobState::Fitting {
            (s.done, s.started.map_or(0.0, |t| t.elapsed().as_secs_f64()))
        } else {
            (s.done, s.elapsed_s)
        };
        let eta_s = match s.state {
            JobState::Running if done > 0 => Some(elapsed_s * (s.total.saturating_sub(done)) as f64 / done as f64),
            JobState::Done | JobState::Cancelled | JobState::Failed => Some(0.0),
            _ => None,
        };
        let point = if running { self.shared.point.load(Ordering::Relaxed) as usize } else { s.point };
        let stage = match self.shared.stage.load(Ordering::Relaxed) {
            STAGE_PREPARING if running => "switching to preload",
            STAGE_RUNNING if running => "positioning",
            STAGE_RESTORING if running => "restoring the mode",
            STAGE_IDENTIFYING if running => "identifying",
            STAGE_IDENTIFY_FITTING if running => "identifying: fitting the sweeps",
            _ => "",
        };
        fields(&reply::CalibrationStatus {
            state: s.state.name().to_owned(),
            job: (s.job != 0).then_some(s.job),
            stage: (!stage.is_empty()).then(|| stage.to_owned()),
            positionings_done: done,
            positionings_total: s.total,
            point: point.min(s.points),
            points: s.points,
            elapsed_s,
            eta_s,
            error: s.error.clone(),
            out: s.out.as_ref().map(|p| p.display().to_string()),
            in_force: s.in_force.view(),
        })
    }

    /// `calibration_cancel`.
    pub fn cancel(&self) -> Result<Map<String, Value>, CalError> {
        let mut s = self.lock();
        match s.state {
            JobState::Running => self.shared.cancel.store(true, Ordering::Relaxed),
            JobState::Fitting => s.cancel_fit = true,
            other => {
                return Err(refuse(
                    code::BAD_STATE,
                    format!("no calibration is running (the last one is {})", other.name()),
                ));
            }
        }
        tracing::info!("calibration job {} cancelled by request", s.job);
        Ok(fields(&reply::CancelReply { job: s.job, state: "cancelling".into() }))
    }

    /// Cancel a running job without a reply (the axis was told to stop or disable).
    pub fn cancel_quietly(&self) {
        let mut s = self.lock();
        match s.state {
            JobState::Running => self.shared.cancel.store(true, Ordering::Relaxed),
            JobState::Fitting => s.cancel_fit = true,
            _ => {}
        }
    }

    /// A calibration file's table, and the parameters its tuning puts in force (None: it has
    /// no tuning), both checked against the config.
    fn read_file(&self, file: &Path, model: Option<&str>) -> Result<(Table, Option<LiveParams>), String> {
        let table = load_for_config(file, &self.cfg, model)?;
        let params = match CalibrationFile::read(file)?.tuning {
            None => None,
            Some(t) => Some(apply_tuning(&self.cfg, &t).map_err(|e| format!("{}: {e}", file.display()))?.live_params()),
        };
        Ok((table, params))
    }

    /// `calibration_load`: read and validate the file; refused with its one-line message (the
    /// table in force stays), or sent to the control thread to be installed.
    pub fn load(&self, file: &Path, model: Option<&str>) -> Result<Map<String, Value>, CalError> {
        let mut s = self.lock();
        if matches!(s.state, JobState::Running | JobState::Fitting) {
            return Err(refuse(
                code::BAD_STATE,
                format!("calibration job {} is {}; wait or cancel it", s.job, s.state.name()),
            ));
        }
        let (table, params) = self.read_file(file, model).map_err(|e| refuse(code::BAD_FILE, e))?;
        let model = model_name(&table).to_string();
        self.send(ToControl::Install(table, params))?;
        if params.is_some() {
            s.live = params;
        }
        s.pending.push_back(InForce {
            origin: "load",
            file: Some(file.to_path_buf()),
            model: Some(model.clone()),
            job: None,
            since: None,
        });
        tracing::info!("calibration {} ({model}) loaded; installing", file.display());
        let m = fields(&reply::LoadReply { file: file.display().to_string(), model, queued: true });
        Ok(m)
    }

    /// The worker: a job came back. Fit, write, validate, install; or record why not.
    fn job_ended(&self, job: Job) {
        let (spec, out, started, id, tuning, tuned_cfg) = {
            let mut s = self.lock();
            s.done = job.positionings_done();
            s.point = job.point();
            s.elapsed_s = s.started.map_or(0.0, |t| t.elapsed().as_secs_f64());
            (s.spec.clone(), s.out.clone(), s.started, s.job, s.tuning.take(), s.tuned_cfg.take())
        };
        // A tuning's gains went in force for the job: if the job ends without a result, the
        // gains of the calibration in force come back.
        let restore = |s: &Self| {
            if tuning.is_some() {
                let live = s.lock().live;
                if let Some(live) = live
                    && s.send(ToControl::Params(live)).is_err()
                {
                    tracing::error!("calibration job {id}: the tuned gains stay in force (the control ring is full)");
                }
            }
        };
        let positionings = job.positionings_done();
        let results = match job.into_results() {
            Ok(r) => r,
            Err(e) => {
                restore(self);
                let mut s = self.lock();
                s.state = if e == JobError::Cancelled { JobState::Cancelled } else { JobState::Failed };
                tracing::info!("calibration job {id}: {e}");
                s.error = Some(e.to_string());
                return;
            }
        };
        let (Some(spec), Some(out)) = (spec, out) else { return };
        self.lock().state = JobState::Fitting;
        let wall_s = started.map_or(0.0, |t| t.elapsed().as_secs_f64());
        let cfg = tuned_cfg.as_ref().unwrap_or(&self.cfg);
        let fitted = CalibrationFile::build(cfg, &spec.params, &results, &spec.fit, positionings, wall_s)
            .map(|f| f.with_tuning(tuning.clone()))
            .map_err(|e| format!("fit: {e}"))
            .and_then(|f| write_atomically(&f, &out))
            .and_then(|()| self.read_file(&out, None));
        let cancelled = {
            let mut s = self.lock();
            s.elapsed_s = started.map_or(0.0, |t| t.elapsed().as_secs_f64());
            s.cancel_fit
        };
        if cancelled {
            restore(self);
            let mut s = self.lock();
            s.state = JobState::Cancelled;
            s.error = Some(JobError::Cancelled.to_string());
            return;
        }
        match fitted {
            Err(e) => {
                restore(self);
                tracing::error!("calibration job {id}: {e}");
                let mut s = self.lock();
                s.state = JobState::Failed;
                s.error = Some(format!("{e}; the previous calibration stays in force"));
            }
            Ok((table, params)) => self.install_result(id, &out, table, params),
        }
    }
}

/// Write the file beside its place and rename it there, so a crash never leaves half a file.
fn write_atomically(f: &CalibrationFile, out: &Path) -> Result<(), String> {
    let text = f.to_toml()?;
    let mut tmp = out.as_os_str().to_owned();
    tmp.push(".part");
    let tmp = PathBuf::from(tmp);
    std::fs::write(&tmp, text).map_err(|e| format!("{}: {e}", tmp.display()))?;
    std::fs::rename(&tmp, out).map_err(|e| format!("{}: {e}", out.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A `calibrate` request's fields read by serde as the API does, then checked.
    fn spec(s: &str) -> Result<Spec, String> {
        let req: CalibrateRequest = serde_json::from_str(s).map_err(|e| e.to_string())?;
        parse_spec(&req).map_err(|e| e.message)
    }

    #[test]
    fn the_configured_file_is_named_in_force() {
        let dir = std::env::temp_dir().join(format!("tandem-service-cfg-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let text = crate::config::EMBEDDED_SIM_TOML
            .replace("in_position_counts = 3", "in_position_counts = 3\ncalibration_file = \"cal.toml\"");
        std::fs::write(dir.join("axis.toml"), &text).unwrap();
        let cfg = Config::from_toml(&dir.join("axis.toml").display().to_string(), &text).unwrap_or_else(|e| {
            // The file does not exist: the loader refuses it, so check the resolution alone.
            assert!(e.0.contains("cal.toml"), "{}", e.0);
            let mut c = Config::embedded().unwrap();
            c.text = text.clone();
            c.source = dir.join("axis.toml").display().to_string();
            c
        });
        assert_eq!(configured_file(&cfg), Some(dir.join("cal.toml")));
        assert_eq!(configured_file(&Config::embedded().unwrap()), None);
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn spec_defaults_are_tandem_calibrates() {
        let s = spec(r#"{}"#).unwrap();
        assert_eq!(s.params, JobParams::modest());
        assert_eq!(s.fit, FitParams::default());
        assert_eq!(s.out, None);
    }

    #[test]
    fn spec_fields() {
        let s = spec(
            r#"{"grid_deg":[10,40,10],"eps":{"golden_deg":[0.3,1.5,4]},"repeats":3,"approaches":["above"],
                "approach_distance_deg":1.5,"knots":3,"model":"mlp","mlp_iterations":100,"out":"/tmp/x.toml"}"#,
        )
        .unwrap();
        assert_eq!(s.params.grid_rad.len(), 4);
        assert_eq!(
            s.params.eps,
            EpsSearch::Golden { lo_rad: 0.3f64.to_radians(), hi_rad: 1.5f64.to_radians(), evaluations: 4 }
        );
        assert_eq!((s.params.repeats, s.params.approaches.clone()), (3, vec![Approach::Above]));
        assert_eq!(s.params.approach_distance_rad, 1.5f64.to_radians());
        assert_eq!((s.fit.n_knots, s.fit.use_mlp, s.fit.mlp.iterations), (3, true, 100));
        assert_eq!(s.out, Some(PathBuf::from("/tmp/x.toml")));
    }

    #[test]
    fn spec_errors_name_the_field() {
        for (req, field) in [
            (r#"{"grid_deg":[1,2]}"#, "grid_deg"),
            (r#"{"grid_deg":[5,1,1]}"#, "grid_deg"),
            (r#"{"eps":{"candidates_deg":[1,"a"]}}"#, "eps.candidates_deg"),
            (r#"{"eps":{"both":1}}"#, "eps"),
            (r#"{"eps":{"golden_deg":[0.3,1.5,2.5]}}"#, "golden_deg"),
            (r#"{"repeats":-1}"#, "repeats"),
            (r#"{"approaches":["sideways"]}"#, "approaches"),
            (r#"{"model":"cubic"}"#, "model"),
            (r#"{"out":"relative.toml"}"#, "out"),
        ] {
            let e = spec(req).unwrap_err();
            assert!(e.contains(field), "{req}: {e}");
        }
    }
}
