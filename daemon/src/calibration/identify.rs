//! Identification: the axis's plant model from experiments on the bus (issue 14).
//!
//! Everything here works from what the runner sees: the torques it commanded (as applied, one
//! cycle after they were sent), the drives' own encoder readings and the output encoder. Never
//! from an emulator's parameters. The result is a [`PlantModel`], every figure with its
//! uncertainty: each experiment is repeated at [`Plan::repeats`] places along the range, each
//! repeat gives one estimate of every figure, and the model holds their mean and the standard
//! error of that mean ([`Estimate::of_samples`]), so what varies with the position (the gears'
//! friction ripple) is in the sd.
//!
//! The experiments, per repeat `r` at output position `p_r`:
//!
//! 1. **Gap shuttle** (per drive, [`GapShuttle`]): the other drives hold the output under the
//!    law while this one, with its own torque, leaves its preload flank, crosses its backlash to
//!    the other flank and back: first with a slow torque ramp each way (the breakaway), then with
//!    torque steps of 1.0 to 1.4 times the breakaway. Inside the gap the actuator moves alone, so
//!    each flight is `J a = u - F(dir)`: a quadratic fitted to its encoder over the flight gives
//!    `a`, and a least-squares fit over the flights gives the actuator's inertia and Coulomb
//!    friction by direction ([`fit_actuator`]; viscous friction is the axis's, shared out). Its stiction is the
//!    torque at which the flight of a ramp started, found by simulating the flight from each
//!    candidate start with the fitted `J`, `F`, `B` and the recorded torques ([`breakaway`]).
//! 2. **Axis breakaway** ([`AxisPush`]): every drive adds the same slowly ramped torque to what
//!    held the output, each way, until the output moves: the torque sum at the start of the
//!    motion (found as in 1, on the whole axis) is gravity plus every body's stiction.
//! 3. **Sweeps** (recorded while the law moves the axis, [`Watch`]): over the range both ways,
//!    slow and fast in `preload`, slow with 1.8 times the preload, slow in `single`. The torque
//!    sum against the output's motion, `sum u = J_tot y'' + B_tot y' + C(dir) + G cos y`, gives the
//!    total inertia, viscous and Coulomb friction by direction and gravity ([`fit_axis`]); the
//!    output's own figures are these minus the actuators'. Each actuator in contact during a
//!    steady part reads `r - y = offset + sgn(m) b/2 + m/k - dir dz/2`, with `m` its mesh torque
//!    (its torque minus its friction; minus its friction alone when the output drags it in
//!    `single`): over the steady parts (preloads, directions, pushing or dragged) a weighted fit
//!    gives its backlash `b`, mesh compliance `1/k` and encoder dead zone `dz` ([`fit_contact`]).
//!
//! The plan runs in two stages, on a runner (stepped or live, the same code), into storage
//! allocated before it starts ([`Recorded::prepare`]: every trace at its full capacity, the
//! experiments built once and restarted in place by allocation-free setters):
//! [`Stage::Sweeps`] (every repeat's sweeps), then, after [`between_stages`] has fitted from
//! them what the shuttles need (each repeat's gravity, each drive's half backlash), and
//! [`Stage::Shuttles`] (every repeat's gap shuttles and axis breakaways, the move home and the
//! mode back). [`run_stage`] is the control thread's part: it allocates, frees and formats
//! nothing (progress as numbers, [`Progress`]; errors as static text). [`between_stages`] and
//! [`estimate`] (the model from the record) allocate: in the daemon they run on the
//! calibration worker; [`record`] runs all of it on one thread (the stepped driver).
//!
//! Where an experiment could not tell a figure (no flight, no steady contact, a fit of the
//! wrong sign), [`estimate`] still gives a finite one, as a prior with a wide sd: the other
//! actuators' figure, the axis's share, the sweeps' contact fit without friction (see
//! `complete_actuators`), so the tuning never meets NaN.

use std::sync::atomic::{AtomicBool, Ordering};

use nalgebra::{DMatrix, DVector};

use crate::control::{ControlParams, MAX_DRIVES};
use crate::cycle::clock::Clock;
use crate::cycle::experiment::{Action, Band, Experiment, Observation, Watch};
use crate::cycle::runner::{CoSim, Runner};
use crate::telemetry::{AxisState, Command, Mode};
use crate::tuning::model::{ActuatorModel, Estimate, Friction, OutputModel, PlantModel};
use tandem_drivers::CanBus;

// ---- the record ----

/// One recorded cycle.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Sample {
    pub output_rad: f64,
    /// Where the law's profile was.
    pub profile_rad: f64,
    /// Each drive's reading (output-referred, without its reference offset).
    pub actuator_rad: [f64; MAX_DRIVES],
    /// The torque applied from this sample to the next.
    pub applied_nm: [f64; MAX_DRIVES],
}

impl Sample {
    fn of(o: &Observation) -> Self {
        Self {
            output_rad: o.output_rad,
            profile_rad: o.profile_rad,
            actuator_rad: o.actuator_rad,
            applied_nm: o.applied_nm,
        }
    }
}

/// Samples in storage allocated up front: a full trace drops the rest (never reallocates).
#[derive(Debug, Clone, Default)]
pub struct Trace {
    pub samples: Vec<Sample>,
}

impl Trace {
    pub fn with_capacity(n: usize) -> Self {
        Self { samples: Vec::with_capacity(n) }
    }

    fn push(&mut self, s: Sample) {
        if self.samples.len() < self.samples.capacity() {
            self.samples.push(s);
        }
    }

    fn last_index(&self) -> usize {
        self.samples.len().saturating_sub(1)
    }
}

// ---- experiment 1: the gap shuttle ----

/// How a traverse of the gap is pushed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Push {
    /// A slow ramp until the actuator moves; then held.
    Ramp,
    /// A step of this many times the breakaway torque the ramp found in the same direction.
    Step(f64),
}

/// One traverse of the gap, as recorded.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Flight {
    /// Direction of the push (+1 or -1).
    pub dir: f64,
    pub ramp: bool,
    /// The sample the push started at (the reading before it is the reference).
    pub push_start: usize,
    /// The first sample with the held torque applied.
    pub held_from: usize,
    /// The first sample at the far flank (the flight ends before it).
    pub contact: usize,
    /// It reached the far flank within its limits.
    pub ok: bool,
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Shuttle {
    Unload,
    Rest,
    Push,
    Fly,
    Settle,
    Done,
}

/// Traverses per shuttle.
pub const SHUTTLE_TRAVERSES: usize = 10;
const UNLOAD_CYCLES: u32 = 20;
const REST_CYCLES: u32 = 20;
const SETTLE_CYCLES: u32 = 30;
/// Cycles the relative reading must stay within a count for a contact.
const CONTACT_CYCLES: usize = 6;

/// Experiment 1 on one drive: see the module's text.
#[derive(Debug, Clone)]
pub struct GapShuttle {
    drive: usize,
    /// The side its preload pushes (the sign of its eps).
    side: f64,
    count_rad: f64,
    plan: [(Push, f64); SHUTTLE_TRAVERSES],
    k: usize,
    phase: Shuttle,
    cycles: u32,
    start_nm: f64,
    torque_nm: f64,
    reference_rad: f64,
    /// The torque each ramp found, by direction (0: positive, 1: negative).
    breakaway_nm: [f64; 2],
    rel: [f64; CONTACT_CYCLES + 1],
    ramp_nm_per_cycle: f64,
    max_nm: f64,
    max_travel_rad: f64,
    band_half_rad: f64,
    band: Option<Band>,
    /// What the other drives apply while this one shuttles (ramped to from what they had):
    /// none of the law's preload, only a share of the gravity load, so the output stays.
    hold_nm: [f64; MAX_DRIVES],
    others_from_nm: [f64; MAX_DRIVES],
    /// The output over the last cycles (a contact pushes it).
    out: [f64; 4],
    /// Travel before the output moving counts as the contact (a part of the backlash the
    /// sweeps found; the output may still creep at the start of a flight).
    min_travel_rad: f64,
    pub trace: Trace,
    pub flights: Vec<Flight>,
}

fn dir_index(dir: f64) -> usize {
    usize::from(dir < 0.0)
}

impl GapShuttle {
    /// Drive `drive` (preload side `side`), with encoder counts of `count_rad`, torque limit
    /// `limit_nm`, the output kept within `band_half_rad` of where it starts, and room for
    /// `capacity` samples. Allocates: before the experiments (see [`GapShuttle::reset`]).
    pub fn new(drive: usize, side: f64, count_rad: f64, limit_nm: f64, band_half_rad: f64, capacity: usize) -> Self {
        let mut s = Self {
            drive,
            side: 1.0,
            count_rad: 1e-9,
            plan: [(Push::Ramp, 1.0); SHUTTLE_TRAVERSES],
            k: 0,
            phase: Shuttle::Unload,
            cycles: 0,
            start_nm: f64::NAN,
            torque_nm: 0.0,
            reference_rad: 0.0,
            breakaway_nm: [f64::NAN; 2],
            rel: [0.0; CONTACT_CYCLES + 1],
            ramp_nm_per_cycle: 0.0,
            max_nm: 0.0,
            max_travel_rad: 6f64.to_radians(),
            band_half_rad,
            band: None,
            hold_nm: [0.0; MAX_DRIVES],
            others_from_nm: [f64::NAN; MAX_DRIVES],
            out: [0.0; 4],
            min_travel_rad: 0.0,
            trace: Trace::with_capacity(capacity),
            flights: Vec::with_capacity(SHUTTLE_TRAVERSES),
        };
        s.reset(drive, side, count_rad, limit_nm, band_half_rad);
        s
    }

    /// Start afresh on drive `drive` (as [`GapShuttle::new`]), in the storage it has: its
    /// trace and flights are emptied, never reallocated, so this runs on the control thread.
    /// The hold and the minimum travel go back to none.
    pub fn reset(&mut self, drive: usize, side: f64, count_rad: f64, limit_nm: f64, band_half_rad: f64) {
        let s = if side < 0.0 { -1.0 } else { 1.0 };
        // Steps not far above the breakaway: slow flights, many samples of a coarse encoder.
        self.plan = [
            (Push::Ramp, -s),
            (Push::Ramp, s),
            (Push::Step(1.0), -s),
            (Push::Step(1.0), s),
            (Push::Step(1.1), -s),
            (Push::Step(1.1), s),
            (Push::Step(1.2), -s),
            (Push::Step(1.2), s),
            (Push::Step(1.4), -s),
            (Push::Step(1.4), s),
        ];
        self.drive = drive;
        self.side = s;
        self.count_rad = count_rad.max(1e-9);
        self.k = 0;
        self.phase = Shuttle::Unload;
        self.cycles = 0;
        self.start_nm = f64::NAN;
        self.torque_nm = 0.0;
        self.reference_rad = 0.0;
        self.breakaway_nm = [f64::NAN; 2];
        self.rel = [0.0; CONTACT_CYCLES + 1];
        // 40 % of the limit in 400 cycles: slow against the breakaway, quick enough.
        self.ramp_nm_per_cycle = 0.001 * limit_nm;
        self.max_nm = 0.4 * limit_nm;
        self.max_travel_rad = 6f64.to_radians();
        self.band_half_rad = band_half_rad;
        self.band = None;
        self.hold_nm = [0.0; MAX_DRIVES];
        self.others_from_nm = [f64::NAN; MAX_DRIVES];
        self.out = [0.0; 4];
        self.min_travel_rad = 0.0;
        self.trace.samples.clear();
        self.flights.clear();
    }

    /// The output moving counts as the far flank only after `rad` of travel.
    pub fn with_min_travel(mut self, rad: f64) -> Self {
        self.set_min_travel(rad);
        self
    }

    /// As [`GapShuttle::with_min_travel`], in place.
    pub fn set_min_travel(&mut self, rad: f64) {
        self.min_travel_rad = if rad.is_finite() { rad.max(0.0) } else { 0.0 };
    }

    /// The other drives apply `hold_nm` while this one shuttles (its own entry is ignored).
    pub fn with_hold(mut self, hold_nm: [f64; MAX_DRIVES]) -> Self {
        self.set_hold(hold_nm);
        self
    }

    /// As [`GapShuttle::with_hold`], in place.
    pub fn set_hold(&mut self, hold_nm: [f64; MAX_DRIVES]) {
        self.hold_nm = hold_nm;
    }

    pub fn done(&self) -> bool {
        self.phase == Shuttle::Done
    }

    pub fn drive(&self) -> usize {
        self.drive
    }

    pub fn side(&self) -> f64 {
        self.side
    }

    fn end_traverse(&mut self, ok: bool, idx: usize) {
        if let Some(f) = self.flights.last_mut() {
            f.ok = ok;
            if f.contact == 0 {
                f.contact = idx;
            }
        }
        self.phase = Shuttle::Settle;
        self.cycles = 0;
    }
}

impl Experiment for GapShuttle {
    fn step(&mut self, obs: &Observation) -> Action {
        if self.phase == Shuttle::Done {
            return Action::Law;
        }
        let d = self.drive.min(MAX_DRIVES - 1);
        self.trace.push(Sample::of(obs));
        let idx = self.trace.last_index();
        let band = *self.band.get_or_insert(Band::around(obs.output_rad, self.band_half_rad));
        // Half-way to the band's edge the shuttle ends and hands back to the law, which brings
        // the output back: on a plant whose output is freer than this actuator (family 18: a
        // step of 1.4 x the actuator's breakaway carried the output 4 deg, a following-error
        // fault) the traverses so far are kept and the axis stays enabled.
        let centre = 0.5 * (band.lo_rad + band.hi_rad);
        if (obs.output_rad - centre).abs() > 0.5 * self.band_half_rad {
            if matches!(self.phase, Shuttle::Push | Shuttle::Fly) {
                self.end_traverse(false, idx);
            }
            self.phase = Shuttle::Done;
            return Action::Law;
        }
        if self.start_nm.is_nan() {
            self.start_nm = obs.applied_nm[d];
            self.others_from_nm = obs.applied_nm;
            self.out = [obs.output_rad; 4];
        }
        self.out.rotate_left(1);
        self.out[3] = obs.output_rad;
        let pushed = (self.out[3] - self.out[0]).abs() > 2.5 * obs.output_count_rad;
        let r = obs.actuator_rad[d];
        let rel = r - obs.output_rad;
        let (push, dir) = self.plan[self.k.min(SHUTTLE_TRAVERSES - 1)];
        self.cycles += 1;
        match self.phase {
            Shuttle::Unload => {
                self.torque_nm = self.start_nm * (1.0 - f64::from(self.cycles) / f64::from(UNLOAD_CYCLES)).max(0.0);
                if self.cycles >= UNLOAD_CYCLES {
                    self.phase = Shuttle::Rest;
                    self.cycles = 0;
                }
            }
            Shuttle::Rest => {
                self.torque_nm = 0.0;
                if self.cycles >= REST_CYCLES {
                    self.reference_rad = r;
                    self.phase = Shuttle::Push;
                    self.cycles = 0;
                    if self.flights.len() < self.flights.capacity() {
                        self.flights.push(Flight {
                            dir,
                            ramp: push == Push::Ramp,
                            push_start: idx,
                            ..Flight::default()
                        });
                    }
                }
            }
            Shuttle::Push => {
                let c = f64::from(self.cycles);
                self.torque_nm = match push {
                    Push::Ramp => dir * (self.ramp_nm_per_cycle * c).min(self.max_nm),
                    Push::Step(f) => {
                        let b = self.breakaway_nm[dir_index(dir)];
                        let b = if b.is_finite() { b } else { 0.5 * self.max_nm };
                        dir * (f * b).min(self.max_nm)
                    }
                };
                if (r - self.reference_rad) * dir >= 3.0 * self.count_rad {
                    if push == Push::Ramp {
                        self.breakaway_nm[dir_index(dir)] = self.torque_nm.abs();
                    }
                    if let Some(f) = self.flights.last_mut() {
                        // Held from the next cycle's SYNC on (a step: from the start).
                        f.held_from = if push == Push::Ramp { idx + 1 } else { f.push_start + 1 };
                    }
                    self.rel = [rel; CONTACT_CYCLES + 1];
                    self.phase = Shuttle::Fly;
                    self.cycles = 0;
                } else if self.cycles > 600 {
                    self.end_traverse(false, idx);
                }
            }
            Shuttle::Fly => {
                self.rel.rotate_left(1);
                self.rel[CONTACT_CYCLES] = rel;
                let still = (self.rel[CONTACT_CYCLES] - self.rel[0]).abs() <= self.count_rad;
                let far = (r - self.reference_rad) * dir >= self.min_travel_rad;
                if self.cycles as usize > CONTACT_CYCLES && still || self.cycles > 3 && pushed && far {
                    if let Some(f) = self.flights.last_mut() {
                        f.contact = if pushed { idx.saturating_sub(3) } else { idx + 1 - CONTACT_CYCLES };
                    }
                    // At the flank: push no harder than it takes to stay there, so the output
                    // is not driven away.
                    self.torque_nm *= 0.3;
                    self.end_traverse(true, idx);
                } else if (r - self.reference_rad).abs() > self.max_travel_rad || self.cycles > 500 {
                    self.end_traverse(false, idx);
                }
            }
            Shuttle::Settle => {
                if self.cycles >= SETTLE_CYCLES {
                    self.k += 1;
                    if self.k >= SHUTTLE_TRAVERSES {
                        self.phase = Shuttle::Done;
                        return Action::Law;
                    }
                    self.start_nm = self.torque_nm;
                    self.phase = Shuttle::Unload;
                    self.cycles = 0;
                }
            }
            Shuttle::Done => {}
        }
        let mut t = [None; MAX_DRIVES];
        // The others go from what they had to their hold over the first unload.
        let first = self.k == 0 && self.phase == Shuttle::Unload;
        let f = if first { (f64::from(self.cycles) / f64::from(UNLOAD_CYCLES)).min(1.0) } else { 1.0 };
        for (i, t) in t.iter_mut().enumerate().take(obs.n.min(MAX_DRIVES)) {
            let from = self.others_from_nm[i];
            *t = Some(if i == d { self.torque_nm } else { from + (self.hold_nm[i] - from) * f });
        }
        Action::Torques { torque_nm: t, band }
    }
}

// ---- experiment 2: the axis breakaway ----

#[derive(Debug, Clone, Copy, PartialEq)]
enum AxisPhase {
    Wait,
    Ramp,
    Done,
}

/// Experiment 2, one direction: see the module's text.
#[derive(Debug, Clone)]
pub struct AxisPush {
    pub dir: f64,
    n: usize,
    phase: AxisPhase,
    cycles: u32,
    start_nm: [f64; MAX_DRIVES],
    start_rad: f64,
    rate_nm_per_cycle: f64,
    max_added_nm: f64,
    threshold_rad: f64,
    band: Option<Band>,
    band_half_rad: f64,
    /// The sample the ramp started at, and the one where the output had moved the threshold.
    pub ramp_start: usize,
    pub moved: Option<usize>,
    pub trace: Trace,
}

impl AxisPush {
    /// Direction `dir`, `n` drives, each adding up to half of `limit_nm`, room for `capacity`
    /// samples. Allocates: before the experiments (see [`AxisPush::reset`]).
    pub fn new(dir: f64, n: usize, limit_nm: f64, capacity: usize) -> Self {
        let mut p = Self {
            dir: 1.0,
            n: 1,
            phase: AxisPhase::Wait,
            cycles: 0,
            start_nm: [0.0; MAX_DRIVES],
            start_rad: 0.0,
            rate_nm_per_cycle: 0.0,
            max_added_nm: 0.0,
            threshold_rad: 0.1f64.to_radians(),
            band: None,
            band_half_rad: 1f64.to_radians(),
            ramp_start: 0,
            moved: None,
            trace: Trace::with_capacity(capacity),
        };
        p.reset(dir, n, limit_nm);
        p
    }

    /// Start afresh (as [`AxisPush::new`]) in the storage it has: allocation-free.
    pub fn reset(&mut self, dir: f64, n: usize, limit_nm: f64) {
        self.dir = if dir < 0.0 { -1.0 } else { 1.0 };
        self.n = n.clamp(1, MAX_DRIVES);
        self.phase = AxisPhase::Wait;
        self.cycles = 0;
        self.start_nm = [0.0; MAX_DRIVES];
        self.start_rad = 0.0;
        // Per drive: 0.1 % of its limit a cycle.
        self.rate_nm_per_cycle = 0.001 * limit_nm;
        self.max_added_nm = 0.5 * limit_nm;
        self.threshold_rad = 0.1f64.to_radians();
        self.band = None;
        self.band_half_rad = 1f64.to_radians();
        self.ramp_start = 0;
        self.moved = None;
        self.trace.samples.clear();
    }

    pub fn done(&self) -> bool {
        self.phase == AxisPhase::Done
    }
}

impl Experiment for AxisPush {
    fn step(&mut self, obs: &Observation) -> Action {
        if self.phase == AxisPhase::Done {
            return Action::Law;
        }
        self.trace.push(Sample::of(obs));
        let idx = self.trace.last_index();
        let band = *self.band.get_or_insert(Band::around(obs.output_rad, self.band_half_rad));
        self.cycles += 1;
        let mut t = [None; MAX_DRIVES];
        match self.phase {
            AxisPhase::Wait => {
                // A few cycles of the law, recorded, so the ramp starts from its torques.
                if self.cycles >= 10 {
                    self.start_nm = obs.applied_nm;
                    self.start_rad = obs.output_rad;
                    self.ramp_start = idx;
                    self.phase = AxisPhase::Ramp;
                    self.cycles = 0;
                }
                return Action::Law;
            }
            AxisPhase::Ramp => {
                let added = (self.rate_nm_per_cycle * f64::from(self.cycles)).min(self.max_added_nm);
                if (obs.output_rad - self.start_rad) * self.dir >= self.threshold_rad
                    || added >= self.max_added_nm && self.cycles > 2_000
                {
                    if (obs.output_rad - self.start_rad) * self.dir >= self.threshold_rad {
                        self.moved = Some(idx);
                    }
                    self.phase = AxisPhase::Done;
                    return Action::Law;
                }
                for (i, t) in t.iter_mut().enumerate().take(self.n) {
                    *t = Some(self.start_nm[i] + self.dir * added);
                }
            }
            AxisPhase::Done => return Action::Law,
        }
        Action::Torques { torque_nm: t, band }
    }
}

// ---- the plan and the record ----

/// What identification does.
#[derive(Debug, Clone, PartialEq)]
pub struct Plan {
    /// Places along the range (each experiment once at each).
    pub repeats: usize,
    /// Sweep speeds, rad/s, and their acceleration, rad/s^2.
    pub slow_rad_s: f64,
    pub fast_rad_s: f64,
    pub slow_accel_rad_s2: f64,
    /// Margin kept from each position limit, rad.
    pub margin_rad: f64,
    /// The preload of the second slow sweep, in eps of the configured one.
    pub high_preload: f64,
    /// Sweep in `single` too (the output drags the other actuators: their backlash).
    pub single: bool,
}

impl Default for Plan {
    fn default() -> Self {
        Self {
            repeats: 4,
            slow_rad_s: 20f64.to_radians(),
            fast_rad_s: 90f64.to_radians(),
            slow_accel_rad_s2: 400f64.to_radians(),
            margin_rad: 8f64.to_radians(),
            high_preload: 1.8,
            single: true,
        }
    }
}

/// One sweep, as recorded.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sweep {
    pub mode: Mode,
    /// Its cruise speed, signed.
    pub velocity_rad_s: f64,
    pub eps_scale: f64,
    pub start: usize,
    pub end: usize,
}

/// Everything one repeat recorded.
#[derive(Debug, Clone, Default)]
pub struct Repeat {
    pub position_rad: f64,
    /// One per drive, in drive order (allocated by [`Recorded::prepare`], run in
    /// [`Stage::Shuttles`]).
    pub shuttles: Vec<GapShuttle>,
    /// The axis breakaway, up then down.
    pub pushes: Vec<AxisPush>,
    pub sweeps: Vec<Sweep>,
    pub sweep_trace: Trace,
    /// Gravity at cos 1, from this repeat's sweeps ([`between_stages`]): who holds it while a
    /// drive shuttles.
    pub gravity_nm: f64,
    /// Half the backlash each drive showed in the sweeps ([`between_stages`]): the travel
    /// before the output moving counts as its far flank.
    pub gap_rad: [f64; MAX_DRIVES],
}

/// What [`record`] gathered: storage allocated before the experiments ([`Recorded::prepare`]),
/// filled by [`run_stage`] without allocating.
#[derive(Debug, Clone, Default)]
pub struct Recorded {
    pub n: usize,
    pub period_s: f64,
    /// Preload side of each drive (the sign of its eps).
    pub sides: [f64; MAX_DRIVES],
    pub count_rad: [f64; MAX_DRIVES],
    pub repeats: Vec<Repeat>,
    /// Cycles the experiments ran (times the period: their duration on the axis).
    pub cycles: u64,
    /// Where the output was and the mode the axis had when the sweeps started: where
    /// [`Stage::Shuttles`] leaves it.
    pub home_rad: f64,
    pub start_mode: Mode,
}

/// The two halves of the experiments, run on the control thread with the fits that the second
/// needs from the first ([`between_stages`]) run elsewhere in between.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Stage {
    /// Every repeat's sweeps: the axis ends in `preload`, at rest.
    #[default]
    Sweeps,
    /// Every repeat's gap shuttles and axis breakaways, then the move home and the mode back.
    Shuttles,
}

impl Stage {
    pub fn name(self) -> &'static str {
        match self {
            Self::Sweeps => "sweeps",
            Self::Shuttles => "gap shuttles and breakaways",
        }
    }
}

/// Where the experiments are: plain numbers and static text, published from the control
/// thread (formatted, if at all, by whoever reads it).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Progress {
    /// 1-based.
    pub repeat: usize,
    pub repeats: usize,
    pub what: &'static str,
    /// Where it happens (NaN: along the range).
    pub position_rad: f64,
}

impl std::fmt::Display for Progress {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "repeat {}/{}: {}", self.repeat, self.repeats, self.what)?;
        if self.position_rad.is_finite() {
            write!(f, " at {:.1} deg", self.position_rad.to_degrees())?;
        }
        Ok(())
    }
}

/// Why identification stopped. Every variant the control thread makes holds no heap memory;
/// `Invalid` is made only off it.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum IdentifyError {
    #[error("identification cancelled")]
    Cancelled,
    #[error("the axis left the enabled state (it is {0}) during {1}")]
    NotEnabled(&'static str, &'static str),
    /// The axis faulted: during what, the member (its node id, 0 for the axis) and the fault.
    #[error("the axis faulted ({2:?} on node {1}) during {0}")]
    Faulted(&'static str, u8, crate::telemetry::FaultCode),
    #[error("the axis refused the move to {0:.3} deg")]
    Refused(f64),
    #[error("the axis did not switch to {0}")]
    ModeNotReached(&'static str),
    #[error("cannot identify this axis: {0}")]
    Unfit(&'static str),
    #[error("cannot identify this axis: {0}")]
    Invalid(String),
}

/// The usable stretch of the range: the limits less the plan's margin.
fn usable_range(plan: &Plan, p: &ControlParams) -> (f64, f64) {
    (p.position_min_rad + plan.margin_rad, p.position_max_rad - plan.margin_rad)
}

/// Samples of one repeat's sweeps, with cycles of `period_s`, over `lo..hi`.
fn sweep_capacity(plan: &Plan, lo: f64, hi: f64, period_s: f64) -> usize {
    let per_s = (1.0 / period_s).ceil() as usize;
    let sweep_len = ((hi - lo - 4f64.to_radians()).max(0.0) / plan.slow_rad_s * 1.3 + 2.0) as usize * per_s;
    sweep_len * 8
}

fn cycles_per_s(period_s: f64) -> usize {
    (1.0 / period_s).ceil() as usize
}

impl Recorded {
    /// The storage `plan` fills on an axis of these parameters and this period: every
    /// repeat's traces, shuttles and breakaways, at their full capacity. Allocates: call it
    /// off the control thread, before [`run_stage`].
    pub fn prepare(plan: &Plan, p: &ControlParams, period_ns: u64) -> Self {
        let n = p.n_drives.min(MAX_DRIVES);
        let period_s = period_ns.max(1) as f64 * 1e-9;
        let (lo, hi) = usable_range(plan, p);
        let per_s = cycles_per_s(period_s);
        let sweep_cap = if lo.is_finite() && hi.is_finite() { sweep_capacity(plan, lo, hi, period_s) } else { 0 };
        let following = 4f64.to_radians();
        let repeats = (0..plan.repeats)
            .map(|_| Repeat {
                position_rad: f64::NAN,
                shuttles: (0..n)
                    .map(|i| GapShuttle::new(i, p.eps_rad[i], 1e-9, p.torque_limit_nm[i], following, 12 * per_s))
                    .collect(),
                // Built in place: a clone of a trace would not keep its capacity.
                pushes: [1.0, -1.0].into_iter().map(|d| AxisPush::new(d, n, p.torque_limit_nm[0], 4 * per_s)).collect(),
                sweeps: Vec::with_capacity(10),
                sweep_trace: Trace::with_capacity(sweep_cap),
                gravity_nm: 0.0,
                gap_rad: [0.0; MAX_DRIVES],
            })
            .collect();
        Self {
            n,
            period_s,
            sides: [0.0; MAX_DRIVES],
            count_rad: [0.0; MAX_DRIVES],
            repeats,
            cycles: 0,
            home_rad: f64::NAN,
            start_mode: p.mode,
        }
    }
}

struct Driver<'a, B: CanBus, C: Clock, S: CoSim> {
    runner: &'a mut Runner<B, C, S>,
    cancel: &'a AtomicBool,
    cycles: u64,
}

impl<B: CanBus, C: Clock, S: CoSim> Driver<'_, B, C, S> {
    fn check(&self, what: &'static str) -> Result<(), IdentifyError> {
        if self.cancel.load(Ordering::Relaxed) {
            return Err(IdentifyError::Cancelled);
        }
        match self.runner.axis_state() {
            AxisState::Enabled => Ok(()),
            s => match (s, self.runner.last_fault()) {
                (AxisState::Faulted, Some((node, code))) => Err(IdentifyError::Faulted(what, node, code)),
                _ => Err(IdentifyError::NotEnabled(s.name(), what)),
            },
        }
    }

    fn cycle(&mut self, e: &mut dyn Experiment, what: &'static str) -> Result<(), IdentifyError> {
        self.check(what)?;
        self.runner.run_cycle_with(e);
        self.cycles += 1;
        Ok(())
    }

    fn idle(&mut self, n: u32, what: &'static str) -> Result<(), IdentifyError> {
        for _ in 0..n {
            self.check(what)?;
            self.runner.run_cycle();
            self.cycles += 1;
        }
        Ok(())
    }

    /// Move (the law) and wait until the profile is done and `hold` cycles more.
    fn move_to(&mut self, target: f64, v: f64, a: f64, hold: u32) -> Result<(), IdentifyError> {
        let eps = self.runner.controller().params().eps_rad;
        if !self.runner.set_target_limited_with_offsets(target, v, a, eps) {
            return Err(IdentifyError::Refused(target.to_degrees()));
        }
        for _ in 0..200_000 {
            self.idle(1, "a move")?;
            if self.runner.controller().profile().done() {
                break;
            }
        }
        self.idle(hold, "a move")
    }

    fn sweep(&mut self, rep: &mut Repeat, target: f64, v: f64, a: f64, eps_scale: f64) -> Result<(), IdentifyError> {
        let mut eps = self.runner.controller().params().eps_rad;
        for e in &mut eps {
            *e *= eps_scale;
        }
        let start = rep.sweep_trace.samples.len();
        if !self.runner.set_target_limited_with_offsets(target, v, a, eps) {
            return Err(IdentifyError::Refused(target.to_degrees()));
        }
        let here = self.runner.output_position_rad();
        let mode = self.runner.controller().mode();
        let trace = &mut rep.sweep_trace;
        let mut w = Watch(|o: &Observation| trace.push(Sample::of(o)));
        for _ in 0..2_000_000 {
            self.check("a sweep")?;
            self.runner.run_cycle_with(&mut w);
            self.cycles += 1;
            if self.runner.controller().profile().done() {
                break;
            }
        }
        let end = rep.sweep_trace.samples.len();
        if rep.sweeps.len() < rep.sweeps.capacity() {
            rep.sweeps.push(Sweep { mode, velocity_rad_s: v * (target - here).signum(), eps_scale, start, end });
        }
        Ok(())
    }

    fn set_mode(&mut self, mode: Mode) -> Result<(), IdentifyError> {
        self.runner.command(Command::SetMode(mode));
        self.idle(800, "a mode change")?;
        if self.runner.controller().mode() != mode {
            return Err(IdentifyError::ModeNotReached(mode.name()));
        }
        Ok(())
    }
}

/// Run `plan` on `runner` (brought up and enabled), the whole of it: the storage
/// ([`Recorded::prepare`]), [`Stage::Sweeps`], the fits between ([`between_stages`]) and
/// [`Stage::Shuttles`], one after the other on this thread (the stepped driver; the daemon runs
/// the same stages, with the storage and the fits on other threads). The axis ends in the mode
/// it had, at the position it started from.
pub fn record<B: CanBus, C: Clock, S: CoSim>(
    runner: &mut Runner<B, C, S>,
    plan: &Plan,
    cancel: &AtomicBool,
    progress: &mut dyn FnMut(Progress),
) -> Result<Recorded, IdentifyError> {
    let mut rec = Recorded::prepare(plan, runner.controller().params(), runner.period_ns());
    run_stage(runner, Stage::Sweeps, plan, &mut rec, cancel, progress)?;
    between_stages(&mut rec);
    run_stage(runner, Stage::Shuttles, plan, &mut rec, cancel, progress)?;
    Ok(rec)
}

/// Run one stage of `plan` on `runner` (brought up and enabled), into `rec` (from
/// [`Recorded::prepare`] for this axis; [`between_stages`] run on it before
/// [`Stage::Shuttles`]). Allocates nothing, frees nothing, formats nothing: the control
/// thread's part. A cancel, or the axis leaving the enabled state, ends it at the next cycle.
pub fn run_stage<B: CanBus, C: Clock, S: CoSim>(
    runner: &mut Runner<B, C, S>,
    stage: Stage,
    plan: &Plan,
    rec: &mut Recorded,
    cancel: &AtomicBool,
    progress: &mut dyn FnMut(Progress),
) -> Result<(), IdentifyError> {
    let mut d = Driver { runner, cancel, cycles: 0 };
    let out = match stage {
        Stage::Sweeps => sweeps(&mut d, plan, rec, progress),
        Stage::Shuttles => shuttles(&mut d, plan, rec, progress),
    };
    rec.cycles += d.cycles;
    out
}

/// Stage 1: check the axis against the storage, then every repeat's sweeps.
fn sweeps<B: CanBus, C: Clock, S: CoSim>(
    d: &mut Driver<'_, B, C, S>,
    plan: &Plan,
    rec: &mut Recorded,
    progress: &mut dyn FnMut(Progress),
) -> Result<(), IdentifyError> {
    let p = *d.runner.controller().params();
    let n = p.n_drives.min(MAX_DRIVES);
    let mut sides = [0.0; MAX_DRIVES];
    let mut count_rad = [0.0; MAX_DRIVES];
    for i in 0..n {
        sides[i] = p.eps_rad[i].signum();
        count_rad[i] = d.runner.actuator_count_rad(i).unwrap_or(0.0);
        if p.eps_rad[i] == 0.0 || count_rad[i] <= 0.0 {
            return Err(IdentifyError::Unfit("a drive has no preload side or no encoder scale"));
        }
    }
    if !(sides.iter().any(|s| *s > 0.0) && sides.iter().any(|s| *s < 0.0)) {
        return Err(IdentifyError::Unfit("identification needs preloaded drives on both sides"));
    }
    let (lo, hi) = usable_range(plan, &p);
    if hi - lo <= 10f64.to_radians() || hi.is_nan() || lo.is_nan() || plan.repeats < 2 {
        return Err(IdentifyError::Unfit("the range or the repeats are too small"));
    }
    let period_s = d.runner.period_ns() as f64 * 1e-9;
    let per_s = cycles_per_s(period_s);
    let need = sweep_capacity(plan, lo, hi, period_s);
    let fits = rec.n == n
        && rec.repeats.len() == plan.repeats
        && rec.repeats.iter().all(|r| {
            r.sweep_trace.samples.capacity() >= need
                && r.sweeps.capacity() >= 8
                && r.shuttles.len() == n
                && r.shuttles.iter().all(|s| s.trace.samples.capacity() >= 12 * per_s)
                && r.pushes.len() == 2
                && r.pushes.iter().all(|p| p.trace.samples.capacity() >= 4 * per_s)
        });
    if !fits {
        return Err(IdentifyError::Unfit("its storage was prepared for other drives, limits or period"));
    }
    rec.period_s = period_s;
    rec.sides = sides;
    rec.count_rad = count_rad;
    rec.start_mode = d.runner.controller().mode();
    rec.home_rad = d.runner.output_position_rad();
    if rec.start_mode != Mode::Preload {
        d.set_mode(Mode::Preload)?;
    }
    let fast_a = p.accel_limit_rad_s2;
    for (r, rep) in rec.repeats.iter_mut().enumerate() {
        let frac = (r as f64 + 0.5) / plan.repeats as f64;
        rep.position_rad = lo + frac * (hi - lo);
        rep.sweeps.clear();
        rep.sweep_trace.samples.clear();
        // Each repeat sweeps a slightly different stretch, so the ripple differs between them.
        let shift = (r as f64 / plan.repeats as f64) * 4f64.to_radians();
        let (a, b) = (lo + shift, hi - 4f64.to_radians() + shift);
        progress(Progress { repeat: r + 1, repeats: plan.repeats, what: "sweeps", position_rad: f64::NAN });
        d.move_to(a, 0.0, 0.0, 300)?;
        for (v, acc, eps) in [
            (plan.slow_rad_s, plan.slow_accel_rad_s2, 1.0),
            (plan.fast_rad_s, fast_a, 1.0),
            (plan.slow_rad_s, plan.slow_accel_rad_s2, plan.high_preload),
        ] {
            d.sweep(rep, b, v, acc, eps)?;
            d.idle(200, "a sweep")?;
            d.sweep(rep, a, v, acc, eps)?;
            d.idle(200, "a sweep")?;
        }
        if plan.single {
            d.move_to(a, 0.0, 0.0, 100)?;
            d.set_mode(Mode::Single)?;
            d.sweep(rep, b, plan.slow_rad_s, plan.slow_accel_rad_s2, 1.0)?;
            d.idle(200, "a sweep")?;
            d.sweep(rep, a, plan.slow_rad_s, plan.slow_accel_rad_s2, 1.0)?;
            d.idle(200, "a sweep")?;
            d.set_mode(Mode::Preload)?;
        }
    }
    Ok(())
}

/// Between the stages, off the control thread: each repeat's gravity and each drive's half
/// backlash from its sweeps (what the shuttles need). Allocates (least squares).
pub fn between_stages(rec: &mut Recorded) {
    let (n, dt) = (rec.n, rec.period_s);
    for rep in &mut rec.repeats {
        rep.gravity_nm = fit_axis(&rep.sweep_trace, &rep.sweeps, n, dt).map_or(0.0, |a| a.gravity);
        // Half the backlash the sweeps show (friction not yet known: taken as none).
        let none = BodyFit { inertia: 1.0, coulomb_pos: 0.0, coulomb_neg: 0.0, viscous: 0.0, sd: [0.0; 3] };
        for i in 0..n {
            let rows = contact_rows(&rep.sweep_trace, &rep.sweeps, i, &none, rec.count_rad[i], dt);
            rep.gap_rad[i] = fit_contact(&rows).map_or(0.0, |c| 0.5 * c.0[0]);
        }
    }
}

/// Stage 2: every repeat's gap shuttles and axis breakaways, then home and the mode back.
fn shuttles<B: CanBus, C: Clock, S: CoSim>(
    d: &mut Driver<'_, B, C, S>,
    plan: &Plan,
    rec: &mut Recorded,
    progress: &mut dyn FnMut(Progress),
) -> Result<(), IdentifyError> {
    let p = *d.runner.controller().params();
    let n = p.n_drives.min(MAX_DRIVES);
    if rec.n != n || rec.repeats.len() != plan.repeats || !rec.home_rad.is_finite() {
        return Err(IdentifyError::Unfit("the gap shuttles need the sweeps of this axis first"));
    }
    let (lo, hi) = usable_range(plan, &p);
    let (sides, count_rad) = (rec.sides, rec.count_rad);
    let following = 4f64.to_radians();
    for (r, rep) in rec.repeats.iter_mut().enumerate() {
        let pos = rep.position_rad;
        let gravity = if rep.gravity_nm.is_finite() { rep.gravity_nm } else { 0.0 };
        progress(Progress { repeat: r + 1, repeats: plan.repeats, what: "gap shuttles", position_rad: pos });
        d.move_to(pos, 0.0, 0.0, 300)?;
        // Gravity from this repeat's sweeps: the other drives hold it (those whose preload side
        // pushes against it) while one shuttles, and nothing else.
        for i in 0..n {
            let mut at = pos;
            let mut load = gravity * at.cos();
            let mut helpers = (0..n).filter(|&j| j != i && sides[j] * load > 0.0).count();
            if helpers == 0 && load.abs() > 0.01 * p.torque_limit_nm[i] {
                // This drive alone holds the output against gravity here: shuttle it where
                // gravity pulls least (near 90 deg), a degree further down each repeat.
                let top = std::f64::consts::FRAC_PI_2.clamp(lo, hi);
                let down = if top >= hi { -1.0 } else { 1.0 } * r as f64 * 1f64.to_radians();
                at = (top + down).clamp(lo, hi);
                d.move_to(at, 0.0, 0.0, 300)?;
                load = gravity * at.cos();
                helpers = (0..n).filter(|&j| j != i && sides[j] * load > 0.0).count();
            }
            let mut hold = [0.0; MAX_DRIVES];
            for j in (0..n).filter(|&j| j != i && sides[j] * load > 0.0) {
                hold[j] = load / helpers as f64;
            }
            let s = &mut rep.shuttles[i];
            s.reset(i, sides[i], count_rad[i], p.torque_limit_nm[i], following);
            s.set_hold(hold);
            s.set_min_travel(rep.gap_rad[i]);
            while !s.done() {
                d.cycle(s, "a gap shuttle")?;
            }
            d.idle(200, "a gap shuttle")?;
            if at != pos {
                d.move_to(pos, 0.0, 0.0, 300)?;
            }
        }
        progress(Progress { repeat: r + 1, repeats: plan.repeats, what: "axis breakaway", position_rad: pos });
        for (k, dir) in [1.0, -1.0].into_iter().enumerate() {
            d.move_to(pos, 0.0, 0.0, 300)?;
            let e = &mut rep.pushes[k];
            e.reset(dir, n, p.torque_limit_nm[0]);
            while !e.done() {
                d.cycle(e, "an axis breakaway")?;
            }
            d.idle(100, "an axis breakaway")?;
        }
    }
    d.move_to(rec.home_rad, 0.0, 0.0, 200)?;
    if rec.start_mode != Mode::Preload {
        d.set_mode(rec.start_mode)?;
    }
    Ok(())
}

// ---- estimation ----

/// Weighted least squares: coefficients and their standard errors (from the weighted residual
/// variance), or None when singular or with no degree of freedom left.
pub fn lstsq(rows: &[Vec<f64>], y: &[f64], w: &[f64]) -> Option<(Vec<f64>, Vec<f64>)> {
    let m = rows.len();
    let p = rows.first()?.len();
    if m <= p || y.len() != m || w.len() != m {
        return None;
    }
    let x = DMatrix::from_fn(m, p, |i, j| rows[i][j] * w[i].sqrt());
    let yy = DVector::from_fn(m, |i, _| y[i] * w[i].sqrt());
    // Columns scaled to unit norm for the conditioning.
    let scale: Vec<f64> = (0..p).map(|j| x.column(j).norm().max(1e-300)).collect();
    let xs = DMatrix::from_fn(m, p, |i, j| x[(i, j)] / scale[j]);
    let xtx = xs.transpose() * &xs;
    let inv = xtx.clone().try_inverse()?;
    let beta_s = &inv * (xs.transpose() * &yy);
    let resid = &yy - &xs * &beta_s;
    let sigma2 = resid.norm_squared() / (m - p) as f64;
    let beta: Vec<f64> = (0..p).map(|j| beta_s[j] / scale[j]).collect();
    let sd: Vec<f64> = (0..p).map(|j| (sigma2 * inv[(j, j)]).max(0.0).sqrt() / scale[j]).collect();
    if beta.iter().chain(&sd).all(|v| v.is_finite()) { Some((beta, sd)) } else { None }
}

/// A quadratic `c0 + c1 t + c2 t^2` through `(t, x)`.
pub fn quadratic(t: &[f64], x: &[f64]) -> Option<[f64; 3]> {
    let rows: Vec<Vec<f64>> = t.iter().map(|t| vec![1.0, *t, t * t]).collect();
    let w = vec![1.0; t.len()];
    let (c, _) = lstsq(&rows, x, &w)?;
    Some([c[0], c[1], c[2]])
}

/// What one flight's fit gave: its acceleration, its velocity in the middle of the window and
/// the torque held through it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FlightFit {
    pub dir: f64,
    pub accel: f64,
    pub velocity: f64,
    pub torque_nm: f64,
    /// Samples in the window.
    pub samples: usize,
}

/// The output encoder's count, as the smallest step its readings made in `trace`.
fn output_count(trace: &Trace) -> f64 {
    let s = &trace.samples;
    let step = s
        .windows(2)
        .map(|w| (w[1].output_rad - w[0].output_rad).abs())
        .filter(|d| *d > 0.0)
        .fold(f64::INFINITY, f64::min);
    if step.is_finite() { step } else { 1e-4 }
}

/// The window of a flight the fits use: from the first sample the reading followed the shaft
/// with the held torque applied, to the contact: where the state machine saw the actuator stop
/// against the output, or earlier, where the output started to move (the actuator reached it
/// and pushes it; it bounces, and its reading holds in the dead zone while it does).
fn flight_window(trace: &Trace, f: &Flight, drive: usize) -> Option<(usize, usize)> {
    let s = &trace.samples;
    let r0 = s.get(f.push_start)?.actuator_rad[drive];
    let first_move = (f.push_start..f.contact.min(s.len())).find(|&k| s[k].actuator_rad[drive] != r0)?;
    // The sample of the first change has just crossed a count: its error is not the others'.
    let from = (first_move + 1).max(f.held_from);
    let count = output_count(trace);
    let pushed =
        (from + 3..f.contact.min(s.len())).find(|&k| (s[k].output_rad - s[k - 3].output_rad).abs() > 2.5 * count);
    let to = pushed.map_or(f.contact, |k| k - 2).min(f.contact).min(s.len());
    (f.ok && to >= from + 5).then_some((from, to))
}

/// Fit one flight of `drive` (period `dt`).
pub fn fit_flight(trace: &Trace, f: &Flight, drive: usize, dt: f64) -> Option<FlightFit> {
    let (from, to) = flight_window(trace, f, drive)?;
    let s = &trace.samples[from..to];
    let t: Vec<f64> = (0..s.len()).map(|k| k as f64 * dt).collect();
    // From the first reading: a drive's encoder may count from far away (1e4 rad).
    let x: Vec<f64> = s.iter().map(|p| p.actuator_rad[drive] - s[0].actuator_rad[drive]).collect();
    let c = quadratic(&t, &x)?;
    let t_mid = 0.5 * t[t.len() - 1];
    let accel = 2.0 * c[2];
    let velocity = c[1] + 2.0 * c[2] * t_mid;
    let torque_nm = s.iter().map(|s| s.applied_nm[drive]).sum::<f64>() / s.len() as f64;
    (accel * f.dir > 0.0 && velocity * f.dir > 0.0).then_some(FlightFit {
        dir: f.dir,
        accel,
        velocity,
        torque_nm,
        samples: s.len(),
    })
}

/// A body's inertia, Coulomb friction (positive, negative direction) and viscous friction.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BodyFit {
    pub inertia: f64,
    pub coulomb_pos: f64,
    pub coulomb_neg: f64,
    pub viscous: f64,
    /// Standard errors of the inertia and the two Coulomb levels, from the fit's residuals
    /// (0 where none was fitted).
    pub sd: [f64; 3],
}

/// An actuator's inertia and Coulomb friction by direction from its flights, `J a = u - Fc(dir)
/// dir`, by weighted least squares. Its viscous friction is not fitted: across a gap of a degree or two the
/// flights are too short for a coarse encoder to tell it from inertia (a fit with it put a
/// synthetic actuator's inertia 15 % off and its viscous friction 3x): it is given, `viscous`
/// (the share of the axis's that [`estimate`] gives each body).
pub fn fit_actuator(flights: &[FlightFit], viscous: f64) -> Option<BodyFit> {
    // The torque is known; the acceleration is what the coarse encoder gets wrong, and the
    // more so the shorter the flight (its sd goes as samples^-2.5): fit
    // `a = (u - B v) / J - Fc(dir) dir / J` with weights samples^5, B given.
    let rows: Vec<Vec<f64>> = flights
        .iter()
        .map(|f| {
            vec![
                f.torque_nm - viscous * f.velocity,
                -f64::from(u8::from(f.dir > 0.0)),
                f64::from(u8::from(f.dir < 0.0)),
            ]
        })
        .collect();
    let y: Vec<f64> = flights.iter().map(|f| f.accel).collect();
    let w: Vec<f64> = flights.iter().map(|f| (f.samples as f64 / 10.0).powi(5)).collect();
    let (c, sd) = lstsq(&rows, &y, &w)?;
    let inertia = 1.0 / c[0];
    // J = 1/c0, Fc = c/c0: their standard errors to first order.
    let sd_fc = |k: usize| ((sd[k] * inertia).powi(2) + (c[k] * sd[0] * inertia * inertia).powi(2)).sqrt();
    (inertia > 0.0).then_some(BodyFit {
        inertia,
        coulomb_pos: c[1] * inertia,
        coulomb_neg: c[2] * inertia,
        viscous,
        sd: [sd[0] * inertia * inertia, sd_fc(1), sd_fc(2)],
    })
}

/// The torque at which a body started to move under a ramp of torque: the start time whose
/// simulated motion (with the body's `fit`, the recorded torques `torque(k)` applied from
/// sample k to k+1, and a constant `load` against them) best matches the positions `x(k)` over
/// `from..to`, found among starts in `start..from` at a quarter of a period; the applied torque
/// minus the load at that start, and its uncertainty: half the spread of the torques at the
/// starts that fit about as well (a squared residual within one residual variance of the
/// best, the profile-likelihood interval), with the ramp's step per sample. `dir` is the
/// direction of the push.
#[allow(clippy::too_many_arguments)]
pub fn breakaway(
    x: &dyn Fn(usize) -> f64,
    torque: &dyn Fn(usize) -> f64,
    load: f64,
    fit: &BodyFit,
    dir: f64,
    start: usize,
    from: usize,
    to: usize,
    dt: f64,
) -> Option<(f64, f64)> {
    if to <= from + 3 || from <= start || fit.inertia.is_nan() || fit.inertia <= 0.0 {
        return None;
    }
    let coulomb = if dir > 0.0 { fit.coulomb_pos } else { fit.coulomb_neg };
    let sub = 8;
    let h = dt / sub as f64;
    let mut best = (f64::INFINITY, f64::NAN);
    let mut landscape = Vec::new();
    let mut pred = vec![0.0; to - from];
    // Not before the torque beat the Coulomb friction (before that nothing could move).
    let start = (start..from).find(|&k| (torque(k) - load) * dir >= coulomb)?;
    let quarters = 4 * (from - start);
    for q in 0..quarters {
        let t0 = start as f64 + q as f64 / 4.0;
        // Simulate from rest at t0 (in samples) to `to`.
        let (mut pos, mut vel) = (0.0f64, 0.0f64);
        let mut t = t0;
        let mut k = t0.floor() as usize;
        let mut moving = false;
        while k < to {
            let u = torque(k) - load;
            while t < (k + 1) as f64 - 1e-9 {
                let step = h.min(((k + 1) as f64 - t) * dt);
                if !moving {
                    moving = (u * dir) > 0.0;
                }
                if moving {
                    let a = (u - dir * coulomb - fit.viscous * vel) / fit.inertia;
                    let v_new = vel + a * step;
                    vel = if v_new * dir < 0.0 { 0.0 } else { v_new };
                    pos += vel * step;
                }
                t += step / dt;
            }
            k += 1;
            if k >= from && k < to {
                pred[k - from] = pos;
            }
        }
        let off = (from..to).map(|k| x(k) - pred[k - from]).sum::<f64>() / (to - from) as f64;
        let sse: f64 = (from..to).map(|k| (x(k) - pred[k - from] - off).powi(2)).sum();
        landscape.push((sse, t0));
        if sse < best.0 {
            best = (sse, t0);
        }
    }
    if !best.1.is_finite() {
        return None;
    }
    let at = |t: f64| ((torque(t.floor() as usize) - load) * dir).abs();
    let value = at(best.1);
    let var = best.0 / (to - from).saturating_sub(2).max(1) as f64;
    let near = landscape.iter().filter(|(e, _)| *e <= best.0 + var).map(|(_, t)| at(*t));
    let (lo, hi) = near.fold((value, value), |(lo, hi), v| (lo.min(v), hi.max(v)));
    let k = best.1.floor() as usize;
    let step = (torque(k + 1) - torque(k)).abs();
    Some((value, (0.25 * (hi - lo).powi(2) + step * step / 12.0).sqrt()))
}

/// The whole axis from the sweeps: `sum u = J y'' + B y' + Cp [y' > 0] - Cn [y' < 0] + G cos y`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AxisFit {
    pub inertia: f64,
    pub viscous: f64,
    pub coulomb_pos: f64,
    pub coulomb_neg: f64,
    pub gravity: f64,
    /// The standard errors of the five, in that order (from the fit's residuals).
    pub sd: [f64; 5],
}

/// Half-width, in samples, of the differences that give the output's speed and acceleration.
const DIFF_HALF: usize = 10;

/// The axis fit over `sweeps` of `trace` (`n` drives, period `dt`): samples moving faster
/// than a quarter of their sweep's cruise speed.
pub fn fit_axis(trace: &Trace, sweeps: &[Sweep], n: usize, dt: f64) -> Option<AxisFit> {
    let s = &trace.samples;
    let h = DIFF_HALF;
    let hf = h as f64;
    let (mut rows, mut y) = (Vec::new(), Vec::new());
    for sw in sweeps {
        let (a, b) = (sw.start + h, sw.end.min(s.len()).saturating_sub(h));
        for k in a..b {
            let v = (s[k + h].output_rad - s[k - h].output_rad) / (2.0 * hf * dt);
            if v.abs() < 0.25 * sw.velocity_rad_s.abs() || v * sw.velocity_rad_s < 0.0 {
                continue;
            }
            let acc = (s[k + h].output_rad - 2.0 * s[k].output_rad + s[k - h].output_rad) / (hf * dt).powi(2);
            // The second difference is the acceleration averaged with triangular weights; the
            // torque of sample m acts from m to m + 1: the same weights, half a sample on.
            let mut u = 0.0;
            for (j, p) in s[k - h..k + h].iter().enumerate() {
                let o = j as f64 - hf + 0.5;
                let wgt = (hf - o.abs()) / (hf * hf);
                u += wgt * p.applied_nm.iter().take(n).sum::<f64>();
            }
            rows.push(vec![acc, v, f64::from(u8::from(v > 0.0)), -f64::from(u8::from(v < 0.0)), s[k].output_rad.cos()]);
            y.push(u);
        }
    }
    let w = vec![1.0; y.len()];
    let (c, sd) = lstsq(&rows, &y, &w)?;
    // The residuals are a time series (the gears' ripple, the meshes' ringing): correlated
    // samples count for fewer, so the standard errors grow by the root of the residuals'
    // integrated autocorrelation time.
    let resid: Vec<f64> =
        rows.iter().zip(&y).map(|(r, y)| y - r.iter().zip(&c).map(|(x, c)| x * c).sum::<f64>()).collect();
    let inflate = autocorrelation_time(&resid).sqrt();
    let sd: Vec<f64> = sd.iter().map(|s| s * inflate).collect();
    Some(AxisFit {
        inertia: c[0],
        viscous: c[1],
        coulomb_pos: c[2],
        coulomb_neg: c[3],
        gravity: c[4],
        sd: [sd[0], sd[1], sd[2], sd[3], sd[4]],
    })
}

/// The integrated autocorrelation time of `x`, in samples: 1 + 2 sum of its autocorrelation
/// up to where that first falls below 0.05 (1 for white noise).
pub fn autocorrelation_time(x: &[f64]) -> f64 {
    let n = x.len();
    if n < 4 {
        return 1.0;
    }
    let mean = x.iter().sum::<f64>() / n as f64;
    let var = x.iter().map(|v| (v - mean).powi(2)).sum::<f64>();
    if var <= 0.0 {
        return 1.0;
    }
    let mut tau = 1.0;
    for lag in 1..(n / 4).min(5_000) {
        let c = (0..n - lag).map(|k| (x[k] - mean) * (x[k + lag] - mean)).sum::<f64>() / var;
        if c < 0.05 {
            break;
        }
        tau += 2.0 * c;
    }
    tau
}

/// One steady stretch of a sweep, for an actuator in contact.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ContactRow {
    /// Mean of its reading minus the output.
    pub rel_rad: f64,
    /// Its mean mesh torque (its torque minus its friction), Nm.
    pub mesh_nm: f64,
    /// Direction of motion.
    pub dir: f64,
    /// Counts its reading went through (the mean's weight).
    pub counts: f64,
}

/// An actuator's backlash, mesh compliance and encoder dead zone from its contact rows:
/// `rel = offset + sgn(m) b/2 + m c - dir dz/2`. Returns (b, c, dz) and their standard errors.
pub fn fit_contact(rows: &[ContactRow]) -> Option<([f64; 3], [f64; 3])> {
    let x: Vec<Vec<f64>> = rows.iter().map(|r| vec![1.0, 0.5 * r.mesh_nm.signum(), r.mesh_nm, -0.5 * r.dir]).collect();
    // From the first row's: the offset may be large (a drive's encoder counts from anywhere).
    let r0 = rows.first()?.rel_rad;
    let y: Vec<f64> = rows.iter().map(|r| r.rel_rad - r0).collect();
    let w: Vec<f64> = rows.iter().map(|r| r.counts.max(1.0)).collect();
    let (c, sd) = lstsq(&x, &y, &w)?;
    Some(([c[1], c[2], c[3]], [sd[1], sd[2], sd[3]]))
}

/// The steady stretches of the sweeps for actuator `i`: cruising (the profile at its sweep's
/// speed) after `skip` samples of it. Its mesh torque is its applied torque minus its friction
/// (`fit`) at the output's speed.
fn contact_rows(trace: &Trace, sweeps: &[Sweep], i: usize, fit: &BodyFit, count: f64, dt: f64) -> Vec<ContactRow> {
    let s = &trace.samples;
    let skip = (0.1 / dt) as usize;
    let mut out = Vec::new();
    for sw in sweeps {
        let v = sw.velocity_rad_s;
        let Some(y0) = s.get(sw.start).map(|p| p.output_rad) else { continue };
        // Cruising, 0.1 s into it and 8 deg from the start: a dragged actuator has crossed its
        // gap (up to 3 deg, from the other flank) by then.
        let cruise: Vec<usize> = (sw.start + 1..sw.end.min(s.len()))
            .filter(|&k| ((s[k].profile_rad - s[k - 1].profile_rad) / dt - v).abs() < 1e-6 * v.abs().max(1e-3))
            .filter(|&k| (s[k].output_rad - y0).abs() > 8f64.to_radians())
            .collect();
        if cruise.len() <= skip + 20 {
            continue;
        }
        let ks = &cruise[skip..];
        let dir = v.signum();
        let coulomb = if dir > 0.0 { fit.coulomb_pos } else { fit.coulomb_neg };
        let nk = ks.len() as f64;
        let rel = ks.iter().map(|&k| s[k].actuator_rad[i] - s[k].output_rad).sum::<f64>() / nk;
        let u = ks.iter().map(|&k| s[k].applied_nm[i]).sum::<f64>() / nk;
        let mesh = u - dir * coulomb - fit.viscous * v;
        let travel = (s[ks[ks.len() - 1]].actuator_rad[i] - s[ks[0]].actuator_rad[i]).abs();
        out.push(ContactRow { rel_rad: rel, mesh_nm: mesh, dir, counts: travel / count.max(1e-12) });
    }
    out
}

/// One repeat's estimates, every figure a plain number.
#[derive(Debug, Clone, Default)]
struct RepeatEstimates {
    act: Vec<Option<BodyFit>>,
    stiction: Vec<[Vec<(f64, f64)>; 2]>,
    contact: Vec<Option<([f64; 3], [f64; 3])>>,
    axis: Option<AxisFit>,
    axis_stiction: [Option<(f64, f64)>; 2],
}

fn estimate_repeat(rec: &Recorded, rep: &Repeat) -> RepeatEstimates {
    let n = rec.n;
    let dt = rec.period_s;
    let mut e = RepeatEstimates {
        act: vec![None; n],
        stiction: vec![[Vec::new(), Vec::new()]; n],
        contact: vec![None; n],
        ..Default::default()
    };
    e.axis = fit_axis(&rep.sweep_trace, &rep.sweeps, n, dt);
    // The viscous friction of the axis, shared out evenly (see fit_actuator).
    let share = e.axis.map_or(0.0, |a| a.viscous / (n + 1) as f64);
    for sh in &rep.shuttles {
        let i = sh.drive();
        if i >= n {
            continue;
        }
        let fits: Vec<FlightFit> = sh.flights.iter().filter_map(|f| fit_flight(&sh.trace, f, i, dt)).collect();
        let Some(body) = fit_actuator(&fits, share) else { continue };
        e.act[i] = Some(body);
        for f in sh.flights.iter().filter(|f| f.ramp) {
            let Some((from, to)) = flight_window(&sh.trace, f, i) else { continue };
            let s = &sh.trace.samples;
            let x0 = s[from].actuator_rad[i];
            let x = |k: usize| s[k].actuator_rad[i] - x0;
            let u = |k: usize| s[k].applied_nm[i];
            if let Some(fs) = breakaway(&x, &u, 0.0, &body, f.dir, f.push_start, from, to, dt) {
                e.stiction[i][dir_index(f.dir)].push(fs);
            }
        }
    }
    for i in 0..n {
        let Some(body) = e.act[i] else { continue };
        let rows = contact_rows(&rep.sweep_trace, &rep.sweeps, i, &body, rec.count_rad[i], dt);
        e.contact[i] = fit_contact(&rows);
    }
    if let Some(ax) = e.axis {
        let body = BodyFit {
            inertia: ax.inertia,
            coulomb_pos: ax.coulomb_pos,
            coulomb_neg: ax.coulomb_neg,
            viscous: ax.viscous,
            sd: [ax.sd[0], ax.sd[2], ax.sd[3]],
        };
        for p in &rep.pushes {
            let Some(moved) = p.moved else { continue };
            let s = &p.trace.samples;
            let y0 = s.get(p.ramp_start).map_or(0.0, |s| s.output_rad);
            // The motion from 0.03 deg on (the meshes give below that), to the end.
            let Some(from) = (p.ramp_start..=moved).find(|&k| (s[k].output_rad - y0) * p.dir > 0.03f64.to_radians())
            else {
                continue;
            };
            let x = |k: usize| s[k].output_rad - y0;
            let u = |k: usize| s[k].applied_nm.iter().take(n).sum::<f64>();
            let load = ax.gravity * y0.cos();
            let to = (moved + 1).min(s.len());
            if let Some(fs) = breakaway(&x, &u, load, &body, p.dir, p.ramp_start, from.max(p.ramp_start + 1), to, dt) {
                e.axis_stiction[dir_index(p.dir)] = Some(fs);
            }
        }
    }
    e
}

fn est(xs: &[f64]) -> Estimate {
    let v: Vec<f64> = xs.iter().copied().filter(|x| x.is_finite()).collect();
    Estimate::of_samples(&v)
}

/// A share of the axis's viscous friction: known only to within the share itself.
fn shared(e: Estimate) -> Estimate {
    Estimate::new(e.value, e.sd.max(e.value.abs()))
}

/// The plant model from what [`record`] gathered. Viscous friction is identified for the
/// whole axis (the sweeps at two speeds); each body's is an even share of it, with an
/// uncertainty as large as the share.
pub fn estimate(rec: &Recorded) -> PlantModel {
    let n = rec.n;
    let reps: Vec<RepeatEstimates> = rec.repeats.iter().map(|r| estimate_repeat(rec, r)).collect();
    let per = |f: &dyn Fn(&RepeatEstimates) -> Option<f64>| -> Estimate {
        let v: Vec<f64> = reps.iter().filter_map(f).collect();
        est(&v)
    };
    // Figures a fit gives with its own standard error: the mean over the repeats, with the
    // larger of the two standard errors of that mean (from the scatter between the repeats,
    // and from each fit's residuals).
    let per_fit = |f: &dyn Fn(&RepeatEstimates) -> Option<(f64, f64)>| -> Estimate {
        let v: Vec<(f64, f64)> = reps.iter().filter_map(f).filter(|(x, s)| x.is_finite() && s.is_finite()).collect();
        let values: Vec<f64> = v.iter().map(|p| p.0).collect();
        let e = est(&values);
        let rms = (v.iter().map(|p| p.1 * p.1).sum::<f64>() / v.len().max(1) as f64).sqrt();
        Estimate::new(e.value, e.sd.max(rms / (v.len().max(1) as f64).sqrt()))
    };
    let mut actuators = Vec::with_capacity(n);
    for i in 0..n {
        let stiction = |d: usize| {
            // One figure per repeat: the mean of its ramps, with their uncertainty.
            per_fit(&|r| {
                let v = &r.stiction[i][d];
                let m = v.len();
                (m > 0).then(|| {
                    let mean = v.iter().map(|p| p.0).sum::<f64>() / m as f64;
                    let sd = (v.iter().map(|p| p.1 * p.1).sum::<f64>()).sqrt() / m as f64;
                    (mean, sd)
                })
            })
        };
        let compliance = per_fit(&|r| r.contact[i].map(|c| (c.0[1], c.1[1])));
        let stiffness = Estimate::new(1.0 / compliance.value, compliance.sd / compliance.value.powi(2));
        let coulomb_pos = per_fit(&|r| r.act[i].map(|b| (b.coulomb_pos, b.sd[1])));
        let coulomb_neg = per_fit(&|r| r.act[i].map(|b| (b.coulomb_neg, b.sd[2])));
        // The mesh torques the contact fit works from are the drive's torque minus this
        // friction: its uncertainty, through the compliance, is the backlash's and the dead
        // zone's too.
        let through = (coulomb_pos.sd.powi(2) + coulomb_neg.sd.powi(2)).sqrt() * compliance.value.abs();
        let widen = |e: Estimate| Estimate::new(e.value, (e.sd * e.sd + through * through).sqrt());
        actuators.push(ActuatorModel {
            inertia_kgm2: per_fit(&|r| r.act[i].map(|b| (b.inertia, b.sd[0]))),
            friction: Friction {
                coulomb_pos_nm: coulomb_pos,
                coulomb_neg_nm: coulomb_neg,
                stiction_pos_nm: stiction(0),
                stiction_neg_nm: stiction(1),
                viscous_nms_per_rad: shared(per(&|r| r.act[i].map(|b| b.viscous))),
            },
            backlash_rad: widen(per_fit(&|r| r.contact[i].map(|c| (c.0[0], c.1[0])))),
            mesh_stiffness_nm_per_rad: stiffness,
            encoder_dead_zone_rad: widen(per_fit(&|r| r.contact[i].map(|c| (c.0[2], c.1[2])))),
        });
    }
    complete_actuators(rec, &mut actuators, &per_fit);
    // The output: the axis's figures minus the actuators' (per repeat, all of them found).
    let minus = |r: &RepeatEstimates, total: f64, part: &dyn Fn(&BodyFit) -> f64| -> Option<f64> {
        let mut sum = 0.0;
        for a in r.act.iter().take(n) {
            sum += part(a.as_ref()?);
        }
        Some(total - sum)
    };
    let stiction_out = |d: usize| {
        per_fit(&|r| {
            let (total, sd) = r.axis_stiction[d]?;
            let mut sum = 0.0;
            for s in r.stiction.iter().take(n) {
                if s[d].is_empty() {
                    return None;
                }
                sum += s[d].iter().map(|p| p.0).sum::<f64>() / s[d].len() as f64;
            }
            Some((total - sum, sd))
        })
    };
    // What the output's figures inherit from the actuators' (their uncertainties add), with
    // the axis fit's own, if that is more than the scatter of the differences says.
    let inherit = |e: Estimate, part: &dyn Fn(&ActuatorModel) -> Estimate, total: &dyn Fn(&AxisFit) -> f64| {
        let parts: f64 = actuators.iter().map(|a| part(a).sd.powi(2)).sum();
        let fits: Vec<f64> = reps.iter().filter_map(|r| r.axis.map(|a| total(&a))).collect();
        let fit =
            (fits.iter().map(|s| s * s).sum::<f64>() / fits.len().max(1) as f64 / fits.len().max(1) as f64).sqrt();
        Estimate::new(e.value, e.sd.max((parts + fit * fit).sqrt()))
    };
    let stiction_sum = |e: Estimate, d: usize| {
        let parts: f64 = actuators
            .iter()
            .map(|a| if d == 0 { a.friction.stiction_pos_nm.sd } else { a.friction.stiction_neg_nm.sd }.powi(2))
            .sum();
        Estimate::new(e.value, e.sd.max(parts.sqrt()))
    };
    let output = OutputModel {
        inertia_kgm2: inherit(
            per(&|r| r.axis.and_then(|a| minus(r, a.inertia, &|b| b.inertia))),
            &|a| a.inertia_kgm2,
            &|f| f.sd[0],
        ),
        friction: Friction {
            coulomb_pos_nm: inherit(
                per(&|r| r.axis.and_then(|a| minus(r, a.coulomb_pos, &|b| b.coulomb_pos))),
                &|a| a.friction.coulomb_pos_nm,
                &|f| f.sd[2],
            ),
            coulomb_neg_nm: inherit(
                per(&|r| r.axis.and_then(|a| minus(r, a.coulomb_neg, &|b| b.coulomb_neg))),
                &|a| a.friction.coulomb_neg_nm,
                &|f| f.sd[3],
            ),
            stiction_pos_nm: stiction_sum(stiction_out(0), 0),
            stiction_neg_nm: stiction_sum(stiction_out(1), 1),
            viscous_nms_per_rad: shared(per(&|r| r.axis.and_then(|a| minus(r, a.viscous, &|b| b.viscous)))),
        },
        gravity_nm: per_fit(&|r| r.axis.map(|a| (a.gravity, a.sd[4]))),
    };
    let mut model = PlantModel { actuators, output };
    complete_output(&mut model, &per_fit);
    model
}

/// A figure over the repeats from each repeat's value and sd (`estimate`'s `per_fit`).
type PerFit<'a> = dyn Fn(&dyn Fn(&RepeatEstimates) -> Option<(f64, f64)>) -> Estimate + 'a;

/// Known: a finite value with a finite sd.
fn known(e: Estimate) -> bool {
    e.value.is_finite() && e.sd.is_finite()
}

/// What stands in for a figure an experiment could not tell: `value`, known only to within
/// half of it (or `sd`, if wider): a prior, not a measurement.
fn prior(value: f64, sd: f64) -> Estimate {
    let sd = if sd.is_finite() { sd } else { 0.0 };
    Estimate::new(value, sd.max(0.5 * value.abs()))
}

/// The actuators' figures the experiments could not tell (a shuttle that found no flight, a
/// sweep with no steady contact, a fit of the wrong sign), filled so that every figure is finite, each with an honest
/// sd: the same figure of the other actuators (their mean, the sd their spread or half of it);
/// where none has it, the axis's share (inertia and friction: the axis fit over the bodies),
/// the actuator's own Coulomb friction for its stiction, and the sweeps' contact fit without
/// friction for its backlash, compliance and dead zone; as a last resort, 0 known to within
/// the largest value of the others' figures.
fn complete_actuators(rec: &Recorded, acts: &mut [ActuatorModel], per_fit: &PerFit<'_>) {
    type Field = fn(&mut ActuatorModel) -> &mut Estimate;
    let fields: [Field; 9] = [
        |a| &mut a.inertia_kgm2,
        |a| &mut a.friction.coulomb_pos_nm,
        |a| &mut a.friction.coulomb_neg_nm,
        |a| &mut a.friction.stiction_pos_nm,
        |a| &mut a.friction.stiction_neg_nm,
        |a| &mut a.friction.viscous_nms_per_rad,
        |a| &mut a.backlash_rad,
        |a| &mut a.mesh_stiffness_nm_per_rad,
        |a| &mut a.encoder_dead_zone_rad,
    ];
    let n = acts.len();
    let bodies = (n + 1) as f64;
    let axis = |f: &dyn Fn(&AxisFit) -> (f64, f64)| per_fit(&|r| r.axis.map(|a| f(&a)));
    // The sweeps' contact fit for drive i with no friction taken off (the gap shuttle's guess).
    let none = BodyFit { inertia: 1.0, coulomb_pos: 0.0, coulomb_neg: 0.0, viscous: 0.0, sd: [0.0; 3] };
    let bare = |i: usize, k: usize| {
        let v: Vec<f64> = rec
            .repeats
            .iter()
            .filter_map(|rep| {
                let rows = contact_rows(&rep.sweep_trace, &rep.sweeps, i, &none, rec.count_rad[i], rec.period_s);
                fit_contact(&rows).map(|c| c.0[k])
            })
            .filter(|x| x.is_finite())
            .collect();
        let e = est(&v);
        known(e).then_some(e)
    };
    for (fi, field) in fields.iter().enumerate() {
        // Viscous friction and the dead zone may be 0; the others are positive: a figure of
        // the wrong sign is one the experiment could not tell either.
        let valid = |e: Estimate| known(e) && if matches!(fi, 5 | 8) { e.value >= 0.0 } else { e.value > 0.0 };
        for i in 0..n {
            if valid(*field(&mut acts[i])) {
                continue;
            }
            let others: Vec<Estimate> =
                (0..n).filter(|&j| j != i).map(|j| *field(&mut acts[j])).filter(|e| valid(*e)).collect();
            let filled = if others.is_empty() {
                let coulomb = |d: usize| {
                    let c = if d == 0 { acts[i].friction.coulomb_pos_nm } else { acts[i].friction.coulomb_neg_nm };
                    known(c).then(|| prior(1.2 * c.value, c.sd))
                };
                let share = |e: Estimate| known(e).then(|| prior(e.value / bodies, e.sd / bodies));
                match fi {
                    0 => share(axis(&|a| (a.inertia, a.sd[0]))),
                    1 => share(axis(&|a| (a.coulomb_pos, a.sd[2]))),
                    2 => share(axis(&|a| (a.coulomb_neg, a.sd[3]))),
                    3 => coulomb(0),
                    4 => coulomb(1),
                    5 => share(axis(&|a| (a.viscous, a.sd[1]))),
                    6 => bare(i, 0).map(|e| prior(e.value, e.sd)),
                    7 => bare(i, 1).filter(|c| c.value > 0.0).map(|c| prior(1.0 / c.value, c.sd / c.value.powi(2))),
                    _ => bare(i, 2).map(|e| prior(e.value, e.sd)),
                }
            } else {
                let m = others.iter().map(|e| e.value).sum::<f64>() / others.len() as f64;
                let spread = others.iter().map(|e| (e.value - m).abs() + e.sd).fold(0.0, f64::max);
                Some(prior(m, spread))
            };
            *field(&mut acts[i]) = filled.filter(|e| valid(*e)).unwrap_or_else(|| {
                // Nothing tells: 0, within the largest of the figure anywhere on the axis.
                let wide =
                    (0..n).map(|j| field(&mut acts[j]).value.abs()).filter(|v| v.is_finite()).fold(0.0, f64::max);
                Estimate::new(0.0, wide)
            });
        }
    }
}

/// The output's figures that came out unknown (an actuator's missing made the differences
/// fail), from the axis fit minus the completed actuators' figures, their uncertainties
/// added; its stiction, if the breakaways could not tell, from its Coulomb friction.
fn complete_output(m: &mut PlantModel, per_fit: &PerFit<'_>) {
    let axis = |f: &dyn Fn(&AxisFit) -> (f64, f64)| per_fit(&|r| r.axis.map(|a| f(&a)));
    let acts = &m.actuators;
    let minus = |total: Estimate, part: &dyn Fn(&ActuatorModel) -> Estimate| -> Estimate {
        let v = total.value - acts.iter().map(|a| part(a).value).sum::<f64>();
        let var = total.sd.powi(2) + acts.iter().map(|a| part(a).sd.powi(2)).sum::<f64>();
        prior(v, var.sqrt())
    };
    let o = &mut m.output;
    let fill = |e: &mut Estimate, by: Estimate| {
        if !known(*e) && known(by) {
            *e = by;
        }
    };
    let axis_stiction = |d: usize| per_fit(&|r| r.axis_stiction[d]);
    fill(&mut o.inertia_kgm2, minus(axis(&|a| (a.inertia, a.sd[0])), &|a| a.inertia_kgm2));
    fill(&mut o.friction.coulomb_pos_nm, minus(axis(&|a| (a.coulomb_pos, a.sd[2])), &|a| a.friction.coulomb_pos_nm));
    fill(&mut o.friction.coulomb_neg_nm, minus(axis(&|a| (a.coulomb_neg, a.sd[3])), &|a| a.friction.coulomb_neg_nm));
    fill(
        &mut o.friction.viscous_nms_per_rad,
        minus(axis(&|a| (a.viscous, a.sd[1])), &|a| a.friction.viscous_nms_per_rad),
    );
    fill(&mut o.friction.stiction_pos_nm, minus(axis_stiction(0), &|a| a.friction.stiction_pos_nm));
    fill(&mut o.friction.stiction_neg_nm, minus(axis_stiction(1), &|a| a.friction.stiction_neg_nm));
    let cp = o.friction.coulomb_pos_nm;
    let cn = o.friction.coulomb_neg_nm;
    fill(&mut o.friction.stiction_pos_nm, prior(1.2 * cp.value, cp.sd));
    fill(&mut o.friction.stiction_neg_nm, prior(1.2 * cn.value, cn.sd));
    fill(&mut o.gravity_nm, axis(&|a| (a.gravity, a.sd[4])));
    // Nothing tells: 0, within the largest friction level found on the axis.
    let wide = [o.friction.coulomb_pos_nm, o.friction.coulomb_neg_nm, o.inertia_kgm2]
        .iter()
        .map(|e| e.value.abs())
        .filter(|v| v.is_finite())
        .fold(0.0, f64::max);
    for e in [
        &mut o.inertia_kgm2,
        &mut o.friction.coulomb_pos_nm,
        &mut o.friction.coulomb_neg_nm,
        &mut o.friction.stiction_pos_nm,
        &mut o.friction.stiction_neg_nm,
        &mut o.friction.viscous_nms_per_rad,
        &mut o.gravity_nm,
    ] {
        if !known(*e) {
            *e = Estimate::new(0.0, wide);
        }
    }
    // A difference below 0 (the parts' errors exceed the output's share): 0, known to within
    // what the difference said. Gravity keeps its sign.
    for e in [
        &mut o.inertia_kgm2,
        &mut o.friction.coulomb_pos_nm,
        &mut o.friction.coulomb_neg_nm,
        &mut o.friction.stiction_pos_nm,
        &mut o.friction.stiction_neg_nm,
        &mut o.friction.viscous_nms_per_rad,
    ] {
        if e.value < 0.0 {
            *e = Estimate::new(0.0, e.sd.max(-e.value));
        }
    }
}

/// Every figure of `m` with its name, in a fixed order (the tables' rows).
pub fn rows(m: &PlantModel) -> Vec<(String, Estimate)> {
    let mut out = Vec::new();
    let fr = |out: &mut Vec<(String, Estimate)>, who: &str, f: &Friction| {
        out.push((format!("{who} coulomb + (Nm)"), f.coulomb_pos_nm));
        out.push((format!("{who} coulomb - (Nm)"), f.coulomb_neg_nm));
        out.push((format!("{who} stiction + (Nm)"), f.stiction_pos_nm));
        out.push((format!("{who} stiction - (Nm)"), f.stiction_neg_nm));
        out.push((format!("{who} viscous (Nm s/rad)"), f.viscous_nms_per_rad));
    };
    for (i, a) in m.actuators.iter().enumerate() {
        let who = format!("actuator {}", i + 1);
        out.push((format!("{who} inertia (kg m^2)"), a.inertia_kgm2));
        fr(&mut out, &who, &a.friction);
        out.push((format!("{who} backlash (deg)"), deg(a.backlash_rad)));
        out.push((format!("{who} mesh stiffness (Nm/rad)"), a.mesh_stiffness_nm_per_rad));
        out.push((format!("{who} encoder dead zone (deg)"), deg(a.encoder_dead_zone_rad)));
    }
    out.push(("output inertia (kg m^2)".into(), m.output.inertia_kgm2));
    fr(&mut out, "output", &m.output.friction);
    out.push(("output gravity (Nm)".into(), m.output.gravity_nm));
    out
}

fn deg(e: Estimate) -> Estimate {
    Estimate::new(e.value.to_degrees(), e.sd.to_degrees())
}

/// The embedded emulator: identification in stepped time, and the emulator's truth to compare
/// with (for tables and tests only: nothing above reads it).
#[cfg(feature = "sim")]
pub mod sim {
    use super::*;
    use crate::config::Config;

    /// What a stepped identification run gave.
    #[derive(Debug, Clone)]
    pub struct Run {
        pub model: PlantModel,
        pub recorded: Recorded,
        /// Duration of the experiments on the axis (cycles x period), s.
        pub stepped_s: f64,
        /// Wall time of the experiments and of the estimation, s.
        pub wall_s: f64,
        pub estimate_wall_s: f64,
    }

    /// Bring up `cfg`'s emulated axis in stepped time (plant seed `seed`) and identify it.
    pub fn identify(cfg: &Config, plan: &Plan, seed: u64, progress: &mut dyn FnMut(Progress)) -> Result<Run, String> {
        let t0 = std::time::Instant::now();
        let mut r = super::super::bench::runner(cfg, seed)?;
        let cancel = AtomicBool::new(false);
        let recorded = record(&mut r, plan, &cancel, progress).map_err(|e| e.to_string())?;
        let wall_s = t0.elapsed().as_secs_f64();
        let t1 = std::time::Instant::now();
        if std::env::var_os("TANDEM_IDENTIFY_DEBUG").is_some() {
            debug(&recorded);
        }
        let model = estimate(&recorded);
        let stepped_s = recorded.cycles as f64 * recorded.period_s;
        Ok(Run { model, recorded, stepped_s, wall_s, estimate_wall_s: t1.elapsed().as_secs_f64() })
    }

    /// What each experiment of the first repeat recorded, on stderr.
    fn debug(rec: &Recorded) {
        let Some(rep) = rec.repeats.first() else { return };
        for sh in &rep.shuttles {
            let i = sh.drive();
            eprintln!("shuttle {i}: {} samples", sh.trace.samples.len());
            for f in &sh.flights {
                let fit = fit_flight(&sh.trace, f, i, rec.period_s);
                eprintln!("  {f:?} window {:?} fit {fit:?}", flight_window(&sh.trace, f, i));
            }
            if std::env::var_os("TANDEM_IDENTIFY_TRACE").is_some() {
                for (k, s) in sh.trace.samples.iter().enumerate() {
                    eprintln!(
                        "    {k} y {:.6} r {:.6} u {:.3} rel {:.6}",
                        s.output_rad,
                        s.actuator_rad[i],
                        s.applied_nm[i],
                        s.actuator_rad[i] - s.output_rad
                    );
                }
            }
        }
        for p in &rep.pushes {
            eprintln!("push {}: start {} moved {:?} samples {}", p.dir, p.ramp_start, p.moved, p.trace.samples.len());
        }
        for sw in &rep.sweeps {
            eprintln!("sweep {sw:?}");
        }
    }

    /// The emulator's true value of every row of [`rows`], for `cfg`'s plant (its mean
    /// friction: the emulator's ripple varies it along the range).
    pub fn truth(cfg: &Config) -> Result<Vec<(String, f64)>, String> {
        let plant = crate::embedded::plant_for(cfg).map_err(|e| e.0)?;
        let p = &plant.params;
        let mut out = Vec::new();
        let fr = |out: &mut Vec<(String, f64)>, who: &str, c: (f64, f64), s: (f64, f64), v: f64| {
            out.push((format!("{who} coulomb + (Nm)"), c.0));
            out.push((format!("{who} coulomb - (Nm)"), c.1));
            out.push((format!("{who} stiction + (Nm)"), s.0));
            out.push((format!("{who} stiction - (Nm)"), s.1));
            out.push((format!("{who} viscous (Nm s/rad)"), v));
        };
        for (i, a) in p.actuators.iter().enumerate() {
            let who = format!("actuator {}", i + 1);
            out.push((format!("{who} inertia (kg m^2)"), a.inertia_kgm2));
            fr(&mut out, &who, directional(&a.coulomb_nm), directional(&a.stiction_nm), a.viscous_nms_per_rad);
            out.push((format!("{who} backlash (deg)"), a.backlash_rad.to_degrees()));
            out.push((format!("{who} mesh stiffness (Nm/rad)"), a.mesh_stiffness_nm_per_rad));
            out.push((format!("{who} encoder dead zone (deg)"), a.encoder_dead_zone_rad.to_degrees()));
        }
        let o = &p.output;
        out.push(("output inertia (kg m^2)".into(), o.inertia_kgm2));
        fr(&mut out, "output", directional(&o.coulomb_nm), directional(&o.stiction_nm), o.viscous_nms_per_rad);
        out.push(("output gravity (Nm)".into(), o.gravity_nm));
        Ok(out)
    }

    /// A friction level by direction (positive, negative).
    fn directional(x: &tandem_sim::plant::Directional) -> (f64, f64) {
        (x.pos, x.neg)
    }

    /// The table: every estimate with its sd, and with `truth` the true value, the error and
    /// the error in sds.
    pub fn table(model: &PlantModel, truth: Option<&[(String, f64)]>) -> String {
        let mut s = String::new();
        let head =
            if truth.is_some() { format!("{:>12} {:>9} {:>7}", "truth", "error", "err/sd") } else { String::new() };
        s.push_str(&format!("{:40} {:>12} {:>11} {head}\n", "figure", "estimate", "sd"));
        for (name, e) in rows(model) {
            s.push_str(&format!("{name:40} {:>12.5} {:>11.5}", e.value, e.sd));
            if let Some(t) = truth.and_then(|t| t.iter().find(|(n, _)| *n == name)) {
                let err = if t.1 != 0.0 {
                    format!("{:+8.1}%", 100.0 * (e.value - t.1) / t.1)
                } else {
                    format!("{:+9.4}", e.value)
                };
                s.push_str(&format!(" {:>12.5} {err:>9} {:>7.1}", t.1, (e.value - t.1) / e.sd));
            }
            s.push('\n');
        }
        s
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use super::*;

    const DT: f64 = 1e-3;

    /// A body of inertia `j`, Coulomb `fc` (both ways), stiction `fs`, viscous `b`, under
    /// `torque(k)` from sample k to k+1, integrated finely; its position at each sample.
    fn simulate(j: f64, fc: f64, fs: f64, b: f64, n: usize, torque: &dyn Fn(usize) -> f64) -> Vec<f64> {
        let (mut x, mut v) = (0.0f64, 0.0f64);
        let mut out = Vec::with_capacity(n);
        let sub = 100;
        let h = DT / sub as f64;
        for k in 0..n {
            out.push(x);
            let u = torque(k);
            for _ in 0..sub {
                if v == 0.0 {
                    if u.abs() > fs {
                        v = (u - fc * u.signum()) / j * h;
                    }
                } else {
                    let nv = v + (u - fc * v.signum() - b * v) / j * h;
                    v = if nv.signum() != v.signum() { 0.0 } else { nv };
                }
                x += v * h;
            }
        }
        out
    }

    fn quantise(x: f64, q: f64) -> f64 {
        (x / q).floor() * q
    }

    #[test]
    fn least_squares_recovers_a_line_and_its_uncertainty() {
        let rows: Vec<Vec<f64>> = (0..50).map(|k| vec![1.0, k as f64]).collect();
        let y: Vec<f64> = (0..50).map(|k| 2.0 + 0.5 * k as f64 + if k % 2 == 0 { 0.1 } else { -0.1 }).collect();
        let (c, sd) = lstsq(&rows, &y, &vec![1.0; 50]).unwrap();
        assert!((c[0] - 2.0).abs() < 0.05 && (c[1] - 0.5).abs() < 0.005, "{c:?}");
        assert!(sd[1] > 0.0 && sd[1] < 0.01, "{sd:?}");
        assert!(lstsq(&rows[..2], &y[..2], &[1.0, 1.0]).is_none(), "no degree of freedom");
    }

    /// Flights of a synthetic actuator through a quantised encoder give back its inertia,
    /// friction by direction and viscous friction.
    #[test]
    fn flights_give_the_actuator() {
        let (j, fp, fneg, b) = (0.004, 0.5, 0.4, 0.05);
        let q = 0.05f64.to_radians();
        let mut fits = Vec::new();
        for (dir, du) in [1.0, -1.0].into_iter().flat_map(|d| [0.15, 0.3, 0.5, 0.75, 1.0].map(|x| (d, x))) {
            let fc = if dir > 0.0 { fp } else { fneg };
            let u = fc + du;
            let x = simulate(j, fc, fc, b, 80, &|_| dir * u);
            let gap = 0.0175;
            let mut trace = Trace::with_capacity(80);
            let mut contact = 80;
            for (k, x) in x.iter().enumerate() {
                if x.abs() > gap && contact == 80 {
                    contact = k;
                }
                let mut s = Sample { applied_nm: [dir * u; MAX_DRIVES], ..Default::default() };
                s.actuator_rad[0] = quantise(x.clamp(-gap, gap) + 1.0, q);
                trace.push(s);
            }
            let f = Flight { dir, ramp: false, push_start: 0, held_from: 1, contact, ok: true };
            fits.push(fit_flight(&trace, &f, 0, DT).unwrap());
        }
        let body = fit_actuator(&fits, b).unwrap();
        assert!((body.inertia - j).abs() < 0.05 * j, "{body:?}");
        assert!((body.coulomb_pos - fp).abs() < 0.03, "{body:?}");
        assert!((body.coulomb_neg - fneg).abs() < 0.03, "{body:?}");
    }

    /// A ramp of torque on a body with stiction above its Coulomb friction: the simulated start
    /// that matches what a coarse encoder saw gives the breakaway torque.
    #[test]
    fn the_start_of_a_ramped_flight_is_the_stiction() {
        let (j, fc, fs, b) = (0.004, 0.5, 0.65, 0.05);
        let rate = 0.01;
        let torque = |k: usize| rate * k as f64;
        let x = simulate(j, fc, fs, b, 140, &torque);
        let q = 0.05f64.to_radians();
        // A dead zone of 0.1 deg hides the first of the motion: the encoder follows from there.
        let dz = 0.1f64.to_radians();
        let seen: Vec<f64> = x.iter().map(|x| quantise((x - dz).max(0.0), q)).collect();
        let from = seen.iter().position(|v| *v > 0.0).unwrap();
        let fit = BodyFit { inertia: j, coulomb_pos: fc, coulomb_neg: fc, viscous: b, sd: [0.0; 3] };
        let (got, sd) = breakaway(&|k| seen[k], &torque, 0.0, &fit, 1.0, 0, from, 140, DT).unwrap();
        assert!((got - fs).abs() < 0.02, "breakaway {got} (sd {sd}), stiction {fs}");
        assert!(sd < 0.02, "{sd}");
    }

    /// The sweeps' torque sum of a rigid axis with gravity gives back its inertia, friction by
    /// direction and gravity.
    #[test]
    fn sweeps_give_the_axis() {
        let (j, b, cp, cn, g) = (0.03, 0.15, 1.6, 1.4, 2.0);
        let mut trace = Trace::with_capacity(20_000);
        let mut sweeps = Vec::new();
        for (v0, a0) in [(0.35f64, 7.0f64), (-0.35, 7.0), (1.5, 30.0), (-1.5, 30.0)] {
            let start = trace.samples.len();
            let (mut y, mut v): (f64, f64) = (if v0 > 0.0 { 0.1 } else { 1.4 }, 0.0);
            let dist: f64 = 1.3;
            let mut travelled = 0.0;
            while travelled < dist {
                // Accelerate, cruise, brake, with the torque that does it.
                let left = dist - travelled;
                let a = if left < v * v / (2.0 * a0) {
                    -a0 * v0.signum()
                } else if v.abs() < v0.abs() {
                    a0 * v0.signum()
                } else {
                    0.0
                };
                let fric = if v > 0.0 {
                    cp
                } else if v < 0.0 {
                    -cn
                } else {
                    0.0
                };
                let u = j * a + b * v + fric + g * y.cos();
                let mut s = Sample { output_rad: y, ..Default::default() };
                s.applied_nm[0] = 0.5 * u;
                s.applied_nm[1] = 0.5 * u;
                trace.push(s);
                v += a * DT;
                y += v * DT;
                travelled += (v * DT).abs();
            }
            sweeps.push(Sweep {
                mode: Mode::Preload,
                velocity_rad_s: v0,
                eps_scale: 1.0,
                start,
                end: trace.samples.len(),
            });
        }
        let ax = fit_axis(&trace, &sweeps, 2, DT).unwrap();
        assert!((ax.inertia - j).abs() < 0.1 * j, "{ax:?}");
        assert!((ax.coulomb_pos - cp).abs() < 0.05 && (ax.coulomb_neg - cn).abs() < 0.05, "{ax:?}");
        assert!((ax.gravity - g).abs() < 0.05, "{ax:?}");
        assert!((ax.viscous - b).abs() < 0.05, "{ax:?}");
    }

    /// Contact rows of an actuator pushing, preloaded at two levels, and dragged, both ways:
    /// its backlash, compliance and dead zone come back.
    #[test]
    fn contact_rows_give_backlash_compliance_and_dead_zone() {
        let (b, c, dz, off) = (0.0175, 1.0 / 3000.0, 0.00175, 0.3);
        let mut rows = Vec::new();
        for (m, dir) in
            [(1.3, 1.0), (0.8, -1.0), (2.9, 1.0), (2.2, -1.0), (-0.5, 1.0), (0.5, -1.0), (1.6, 1.0), (1.0, -1.0)]
        {
            let rel = off + 0.5 * b * f64::signum(m) + m * c - 0.5 * dir * dz;
            rows.push(ContactRow { rel_rad: rel + 1e-6 * dir, mesh_nm: m, dir, counts: 100.0 });
        }
        let ([gb, gc, gdz], _) = fit_contact(&rows).unwrap();
        assert!((gb - b).abs() < 1e-4 && (gc - c).abs() < 0.05 * c && (gdz - dz).abs() < 1e-4, "{gb} {gc} {gdz}");
    }
}
