//! The control law: pure, no I/O, no clock, no allocation.
//!
//! Per actuator `i` a PD position loop on its own encoder tracks `s + eps_i + delta`, where `s`
//! is the profiled setpoint (paper eq. 13-14). `delta` is common to all actuators and integrates
//! the output-encoder error (eq. 15) once the profile has arrived, clamped for anti-windup. In
//! `single` only the first actuator works (a PID on its own encoder, the paper's baseline) and
//! the others are commanded zero torque. `step` is called once per cycle with the latest
//! measurements and returns one torque per drive.
//!
//! The delta gains (alpha, delta_kp, delta_kd_s) are tuned for two drives and scaled by
//! 2 / active drives (`delta_gain_scale`), so they give the axis the same torque per unit of
//! output error on an axis with three or more drives.
//!
//! The axis' basic types ([`MAX_DRIVES`], [`Mode`]) live here, at the bottom: this module depends
//! on nothing else in the daemon (the telemetry records carry its types, not the other way).

/// Most drives one axis can have; fixed so records stay `Copy`.
pub const MAX_DRIVES: usize = 8;

/// Control modes: `single` (one drive alone, a PID on its own encoder: the paper's baseline),
/// `preload` (every drive toward its opposed eps, no delta) and `preload_bias` (preload plus
/// delta from the output encoder); see ARCHITECTURE.md, "The control law", and docs/api.md
/// (`set_mode`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Mode {
    Single,
    Preload,
    #[default]
    PreloadBias,
}

impl Mode {
    pub fn name(self) -> &'static str {
        match self {
            Self::Single => "single",
            Self::Preload => "preload",
            Self::PreloadBias => "preload_bias",
        }
    }
}

/// `x` limited to `lo..=hi`, or NaN when the bounds are not an interval (a NaN bound, or
/// `lo > hi`), where `f64::clamp` would panic. A NaN `x` stays NaN. The control thread must not
/// panic on a bad number: the runner turns a non-finite torque into the `law_not_finite` fault.
pub fn clamp_or_nan(x: f64, lo: f64, hi: f64) -> f64 {
    if lo <= hi { x.clamp(lo, hi) } else { f64::NAN }
}

/// Gains and limits of the control law. All SI, output-referred.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ControlParams {
    pub mode: Mode,
    /// Number of drives on the axis (1..=MAX_DRIVES).
    pub n_drives: usize,
    pub kp_nm_per_rad: f64,
    pub kd_nms_per_rad: f64,
    /// Integral gain of the actuator loop, used in `single` only (the paper's PI baseline).
    pub ki_single_nm_per_rad_s: f64,
    /// Corner frequency of the actuator velocity estimate.
    pub velocity_filter_hz: f64,
    /// Preload offsets, one per drive (opposite signs).
    pub eps_rad: [f64; MAX_DRIVES],
    /// Gain of eq. 15, 1/s.
    pub alpha_per_s: f64,
    /// |delta| never exceeds this (anti-windup).
    pub delta_limit_rad: f64,
    /// Proportional part of delta on the output error (rad per rad). 0 = the paper's pure eq. 15.
    pub delta_kp: f64,
    /// Damping part of delta on the output velocity error (s). 0 = the paper's pure eq. 15.
    pub delta_kd_s: f64,
    pub torque_limit_nm: [f64; MAX_DRIVES],
    pub velocity_limit_rad_s: f64,
    pub accel_limit_rad_s2: f64,
    pub position_min_rad: f64,
    pub position_max_rad: f64,
    /// What the law knows of the plant beyond the paper (feed-forwards, the integral's band);
    /// all zero is the law without them. Used in `preload` and `preload_bias`; `single` uses only its own gains.
    pub assist: Assist,
}

impl ControlParams {
    /// `single`'s P and D: its own ([`Assist::single_kp_nm_per_rad`]) where set, else the
    /// shared ones.
    pub fn single_gains(&self) -> (f64, f64) {
        let a = &self.assist;
        let kp = if a.single_kp_nm_per_rad > 0.0 { a.single_kp_nm_per_rad } else { self.kp_nm_per_rad };
        let kd = if a.single_kd_nms_per_rad > 0.0 { a.single_kd_nms_per_rad } else { self.kd_nms_per_rad };
        (kp, kd)
    }
}

/// The model-based parts of the law (issue 14), all output-referred and for the whole axis:
/// each drive adds its share (1 / active drives) of the feed-forward torque to its PD loop.
/// Every field at 0 switches its part off; all at 0 is the law as it was (the paper's with
/// delta's P and D).
///
/// - Friction: the axis Coulomb friction in the direction of the profile's velocity. When the
///   profile has arrived it stays in the direction of the approach, and in `preload_bias` turns
///   toward the target whenever the output is outside the integral's band: the torque that
///   keeps the output moving is what keeps it from stopping short. It is below the breakaway
///   torque, so it cannot move a resting axis alone.
/// - Viscous, inertia: `b v` and `J a` of the profile.
/// - Gravity: `g cos(s)`, the torque that holds the load at the setpoint.
/// - Integral band: delta's integral stops while the output is this close to the target, so a
///   resting output is not pushed through stiction into a hunting limit cycle.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Assist {
    /// Axis Coulomb friction moving toward positive angles, Nm.
    pub friction_pos_nm: f64,
    /// Axis Coulomb friction moving toward negative angles (a positive magnitude), Nm.
    pub friction_neg_nm: f64,
    pub viscous_nms_per_rad: f64,
    pub inertia_kgm2: f64,
    /// Gravity torque on the output at angle 0 (it acts as `-gravity_nm * cos(y)`).
    pub gravity_nm: f64,
    /// No integration of delta while `|target - output| <= integral_band_rad`.
    pub integral_band_rad: f64,
    /// 1 - Coulomb / breakaway friction of the axis: the share of the torque that broke a
    /// resting output away which delta's integral gives back when it starts to move (while
    /// it integrates). The torque had to reach the breakaway level there, and once moving only
    /// the Coulomb level is needed: the excess is what makes a stick-slip jump. A share, not a
    /// torque, because the friction where the output rests differs from the mean (ripple).
    pub breakaway_give_back: f64,
    /// Nm/s: while the output rests outside the integral's band, delta's integral also ramps
    /// the axis torque toward the target at this rate, so a small error breaks away in a time
    /// of its own instead of one inversely proportional to it.
    pub breakaway_ramp_nm_per_s: f64,
    /// `single`'s own P and D (0: `kp_nm_per_rad` and `kd_nms_per_rad`, the paper's baseline).
    /// In `single` one drive carries the whole axis; where the shared gains, tuned on a share
    /// of the inertia, cannot make it follow the profile, the tuning gives it stiffer ones
    /// (`tuning::follow`). The only parts of [`Assist`] `single` uses.
    pub single_kp_nm_per_rad: f64,
    pub single_kd_nms_per_rad: f64,
}

impl Assist {
    /// Every part switched off.
    pub fn is_off(&self) -> bool {
        *self == Self::default()
    }
}

/// Measurements for one cycle.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Inputs {
    /// Output-referred actuator positions from the drives' encoders.
    pub actuator_rad: [f64; MAX_DRIVES],
    /// Output encoder position.
    pub output_rad: f64,
    /// Which actuator positions are new this cycle (their TPDO came in the window). A stale
    /// one holds its velocity estimate; the next fresh one spans the whole gap.
    pub actuator_fresh: [bool; MAX_DRIVES],
    pub output_fresh: bool,
    /// Which positions answer the previous SYNC instead (their TPDO came after that cycle's
    /// window): a sample one cycle old, new to the law, used when no fresh one came. Its
    /// velocity and integral spans are counted from when it was sampled, so a run of late
    /// samples and the switches between late and fresh ones are all spaced exactly.
    pub actuator_late: [bool; MAX_DRIVES],
    pub output_late: bool,
}

/// What the law decided this cycle.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Outputs {
    pub torque_nm: [f64; MAX_DRIVES],
    pub reference_rad: [f64; MAX_DRIVES],
    pub eps_rad: [f64; MAX_DRIVES],
    pub setpoint_rad: f64,
    pub delta_rad: f64,
    /// The profile has reached the target.
    pub profile_done: bool,
}

/// Online trapezoidal profile towards a target, under velocity and acceleration limits.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Profile {
    pub position_rad: f64,
    pub velocity_rad_s: f64,
    pub target_rad: f64,
}

impl Profile {
    pub fn at(position_rad: f64) -> Self {
        Self { position_rad, velocity_rad_s: 0.0, target_rad: position_rad }
    }

    pub fn done(&self) -> bool {
        self.position_rad == self.target_rad && self.velocity_rad_s == 0.0
    }

    /// How long a move of `distance_rad` from rest to rest takes under `v_max` and `a_max`
    /// (the continuous trapezoid, or triangle when it never reaches `v_max`), s.
    pub fn rest_to_rest_s(distance_rad: f64, v_max: f64, a_max: f64) -> f64 {
        let d = distance_rad.abs();
        if d == 0.0 || v_max <= 0.0 || a_max <= 0.0 {
            return 0.0;
        }
        if d * a_max >= v_max * v_max { d / v_max + v_max / a_max } else { 2.0 * (d / a_max).sqrt() }
    }

    /// The limits that make a move of `distance_rad` take `duration_s` instead of its own
    /// fastest time under `v_max` and `a_max`: the same profile slowed by k = duration / fastest
    /// (velocity / k, acceleration / k²), so moves scaled to one duration arrive together.
    /// A `duration_s` below the fastest time gives the limits themselves.
    pub fn time_scaled(distance_rad: f64, v_max: f64, a_max: f64, duration_s: f64) -> (f64, f64) {
        let own = Self::rest_to_rest_s(distance_rad, v_max, a_max);
        if own <= 0.0 || duration_s <= own {
            return (v_max, a_max);
        }
        let k = duration_s / own;
        (v_max / k, a_max / (k * k))
    }

    /// Advance one period. Brakes in time for the target, so it never overshoots.
    pub fn step(&mut self, v_max: f64, a_max: f64, dt: f64) {
        let d = self.target_rad - self.position_rad;
        let dv = a_max * dt;
        if d.abs() <= 0.5 * dv * dt && self.velocity_rad_s.abs() <= dv {
            self.position_rad = self.target_rad;
            self.velocity_rad_s = 0.0;
            return;
        }
        // Fastest speed from which we can still stop at the target, allowing for one period
        // of travel before braking starts.
        let reach = (2.0 * a_max * (d.abs() - self.velocity_rad_s.abs() * dt).max(0.0)).sqrt();
        let v_des = d.signum() * reach.min(v_max);
        let v = self.velocity_rad_s + clamp_or_nan(v_des - self.velocity_rad_s, -dv, dv);
        let next = self.position_rad + v * dt;
        // Never step past the target.
        if (self.target_rad - next).signum() != d.signum() && d != 0.0 {
            self.position_rad = self.target_rad;
            self.velocity_rad_s = 0.0;
        } else {
            self.position_rad = next;
            self.velocity_rad_s = v;
        }
    }
}

/// The controller's state.
#[derive(Debug, Clone)]
pub struct Controller {
    params: ControlParams,
    /// Mode in force (starts as `params.mode`; changed by `set_mode` or a degrade).
    mode: Mode,
    /// Drives that carry the axis; the others get zero torque.
    active: [bool; MAX_DRIVES],
    /// The drive that works in `single`.
    single_drive: usize,
    /// 0..=1: multiplies every eps_i (preload ramps).
    preload_scale: f64,
    /// Limits of the move in progress.
    velocity_limit_rad_s: f64,
    accel_limit_rad_s2: f64,
    profile: Profile,
    delta_rad: f64,
    /// Integral of the single-mode actuator error.
    single_integral: f64,
    last_actuator_rad: [f64; MAX_DRIVES],
    velocity_rad_s: [f64; MAX_DRIVES],
    last_output_rad: f64,
    output_velocity_rad_s: f64,
    primed: bool,
    /// Offset kept in `preload` after the output encoder was lost (see `freeze_bias`).
    frozen_delta_rad: f64,
    /// Cycles since each actuator's last sample was taken (velocity estimates span the gap).
    sample_age: [u32; MAX_DRIVES],
    output_age: u32,
    /// Cycles the current output sample spans (1 when every sample is fresh).
    output_age_at_sample: u32,
    /// eps per drive from a calibration table, for the current target.
    eps_override: Option<[f64; MAX_DRIVES]>,
    /// Delta feed-forward from a calibration table, for the current target.
    delta_ff_rad: f64,
    /// 2 / (active drives), at most 1: multiplies the delta gains (alpha, delta_kp, delta_kd_s)
    /// so that they mean the torque of the whole axis as tuned on two drives
    /// (see `delta_gain_scale`).
    delta_gain_scale: f64,
    /// The profile's velocity last cycle (its acceleration for the inertia feed-forward).
    last_v_ref: f64,
    /// The direction friction is fed forward in once the profile has arrived: the last move's
    /// (0 before any), then toward the target whenever the output is outside the integral's
    /// band in `preload_bias`.
    approach_dir: f64,
    /// Output reading the output rests at (unchanged for `REST_CYCLES`), and the cycles it
    /// has been unchanged: a breakaway from it gives back `Assist::stiction_excess_nm`.
    rest_rad: f64,
    rest_cycles: u32,
    /// The torque of the active drives together last cycle (the preloads cancel in it).
    last_axis_torque_nm: f64,
}

/// Cycles of an unchanged output reading after which the output is taken as resting.
const REST_CYCLES: u32 = 5;

/// Cycles of rest outside the band before the breakaway ramp starts: a settling output often
/// rests a few cycles between slips, and the ramp is for one that stays stuck.
const RAMP_REST_CYCLES: u32 = 20;

/// What the delta gains are multiplied by with `active` drives carrying the axis: 2 / active,
/// never above 1.
///
/// Delta shifts the reference of every active drive, so the torque one unit of delta (or of the
/// output error, through delta_kp and delta_kd_s) gives the output is `active * kp`. The gains
/// are specified for the two drives of the paper's (and the default) plant, so this scale keeps
/// the axis torque per unit of output error what it was tuned to whatever the drive count:
/// exactly 1.0 with two drives (their results are bit-identical to the unscaled law), 2/3 with
/// three. It follows the *active* drives: a 3-drive axis that degrades to two keeps the torque
/// gain it was tuned with, since the lost drive's inertia and friction are still on the gear. One
/// active drive is no preloaded pair (it is on its way to `single`), so the gains are not raised
/// for it: 1.0, as before this scale existed.
pub fn delta_gain_scale(active: usize) -> f64 {
    2.0 / active.max(2) as f64
}

impl Controller {
    pub fn new(params: ControlParams, start_rad: f64) -> Self {
        let mut active = [false; MAX_DRIVES];
        for a in active.iter_mut().take(params.n_drives.min(MAX_DRIVES)) {
            *a = true;
        }
        Self {
            params,
            mode: params.mode,
            active,
            single_drive: 0,
            preload_scale: 1.0,
            velocity_limit_rad_s: params.velocity_limit_rad_s,
            accel_limit_rad_s2: params.accel_limit_rad_s2,
            profile: Profile::at(start_rad),
            delta_rad: 0.0,
            single_integral: 0.0,
            last_actuator_rad: [0.0; MAX_DRIVES],
            velocity_rad_s: [0.0; MAX_DRIVES],
            last_output_rad: start_rad,
            output_velocity_rad_s: 0.0,
            primed: false,
            frozen_delta_rad: 0.0,
            eps_override: None,
            delta_ff_rad: 0.0,
            delta_gain_scale: delta_gain_scale(params.n_drives.min(MAX_DRIVES)),
            sample_age: [0; MAX_DRIVES],
            output_age: 0,
            output_age_at_sample: 1,
            last_v_ref: 0.0,
            approach_dir: 0.0,
            rest_rad: start_rad,
            rest_cycles: 0,
            last_axis_torque_nm: 0.0,
        }
    }

    pub fn params(&self) -> &ControlParams {
        &self.params
    }

    pub fn mode(&self) -> Mode {
        self.mode
    }

    /// New gains and motion limits, in motion. The mode, drive count, eps and torque limits
    /// stay as they are (they need a restart); the state (profile, delta, filters) is kept.
    pub fn set_gains_and_limits(&mut self, p: &ControlParams) {
        let keep = self.params;
        self.params = ControlParams {
            mode: keep.mode,
            n_drives: keep.n_drives,
            eps_rad: keep.eps_rad,
            torque_limit_nm: keep.torque_limit_nm,
            ..*p
        };
        self.velocity_limit_rad_s = self.velocity_limit_rad_s.min(p.velocity_limit_rad_s);
        self.accel_limit_rad_s2 = self.accel_limit_rad_s2.min(p.accel_limit_rad_s2);
    }

    /// Change the mode. `single` works on the first active drive. Delta restarts.
    pub fn set_mode(&mut self, mode: Mode) {
        if mode != self.mode {
            self.mode = mode;
            self.delta_rad = 0.0;
            self.single_integral = 0.0;
            self.frozen_delta_rad = 0.0;
        }
        self.single_drive = self.active.iter().position(|a| *a).unwrap_or(0);
    }

    /// Change the mode so the torque of the single drive does not jump: its integral starts
    /// at the torque it has now minus what the P and D terms give (bumpless transfer).
    pub fn set_mode_bumpless(&mut self, mode: Mode, torque_now_nm: &[f64; MAX_DRIVES]) {
        self.set_mode(mode);
        if mode == Mode::Single {
            let k = self.single_drive.min(MAX_DRIVES - 1);
            let (kp, kd) = self.params.single_gains();
            let e = self.profile.position_rad - self.last_actuator_rad[k];
            let pd = kp * e + kd * (self.profile.velocity_rad_s - self.velocity_rad_s[k]);
            self.single_integral = torque_now_nm[k] - pd;
        }
    }

    /// Offsets of a calibration table for the move just accepted: eps per drive (replacing the
    /// configured ones) and a delta feed-forward the eq. 15 integral adds to.
    pub fn set_offsets(&mut self, eps_rad: [f64; MAX_DRIVES], delta_ff_rad: f64) {
        self.eps_override = Some(eps_rad);
        self.delta_ff_rad = delta_ff_rad;
    }

    /// Back to the configured eps and no feed-forward.
    pub fn clear_offsets(&mut self) {
        self.eps_override = None;
        self.delta_ff_rad = 0.0;
    }

    /// Lose the output encoder: `preload_bias` becomes `preload` with the integral part of
    /// delta kept as a constant offset, so the torque does not jump.
    pub fn freeze_bias(&mut self) {
        if self.mode == Mode::PreloadBias {
            self.frozen_delta_rad = self.delta_rad;
            self.mode = Mode::Preload;
        }
    }

    /// Which drives carry the axis; the others get zero torque. `single` works on the first
    /// active one.
    pub fn set_active(&mut self, active: [bool; MAX_DRIVES]) {
        self.active = active;
        self.single_drive = active.iter().position(|a| *a).unwrap_or(0);
        let n = self.params.n_drives.min(MAX_DRIVES);
        self.delta_gain_scale = delta_gain_scale(active.iter().take(n).filter(|a| **a).count());
    }

    /// The factor the delta gains are multiplied by now (2 / active drives).
    pub fn delta_gain_scale(&self) -> f64 {
        self.delta_gain_scale
    }

    pub fn active(&self) -> [bool; MAX_DRIVES] {
        self.active
    }

    /// Scale every eps_i by `scale` (0..=1), for the preload ramps.
    pub fn set_preload_scale(&mut self, scale: f64) {
        self.preload_scale = if scale.is_nan() { 0.0 } else { scale.clamp(0.0, 1.0) };
    }

    pub fn preload_scale(&self) -> f64 {
        self.preload_scale
    }

    /// A move with its own velocity and acceleration limits (capped at the axis limits;
    /// 0 or less = the axis limits). False (and nothing changes) outside the position limits.
    pub fn set_target_limited(&mut self, target_rad: f64, velocity_rad_s: f64, accel_rad_s2: f64) -> bool {
        if !self.set_target(target_rad) {
            return false;
        }
        let pick = |v: f64, max: f64| if v.is_finite() && v > 0.0 { v.min(max) } else { max };
        self.velocity_limit_rad_s = pick(velocity_rad_s, self.params.velocity_limit_rad_s);
        self.accel_limit_rad_s2 = pick(accel_rad_s2, self.params.accel_limit_rad_s2);
        true
    }

    /// Brake to rest at `accel_scale` times the axis acceleration; the target becomes where
    /// the profile stops.
    pub fn stop(&mut self, accel_scale: f64) {
        let a = self.params.accel_limit_rad_s2 * accel_scale.max(1.0);
        let v = self.profile.velocity_rad_s;
        let stop_at = self.profile.position_rad + v * v.abs() / (2.0 * a);
        let stop_at = clamp_or_nan(stop_at, self.params.position_min_rad, self.params.position_max_rad);
        self.profile.target_rad = stop_at;
        self.accel_limit_rad_s2 = a;
        self.delta_rad = 0.0;
    }

    pub fn profile(&self) -> &Profile {
        &self.profile
    }

    pub fn delta_rad(&self) -> f64 {
        self.delta_rad
    }

    /// Accept a new target. Returns false (and changes nothing) if it is outside the limits.
    pub fn set_target(&mut self, target_rad: f64) -> bool {
        let p = &self.params;
        if !target_rad.is_finite() || target_rad < p.position_min_rad || target_rad > p.position_max_rad {
            return false;
        }
        self.velocity_limit_rad_s = self.params.velocity_limit_rad_s;
        self.accel_limit_rad_s2 = self.params.accel_limit_rad_s2;
        if target_rad != self.profile.target_rad {
            self.profile.target_rad = target_rad;
            // The offset the integral found belongs to the old target.
            self.delta_rad = 0.0;
            self.single_integral = 0.0;
        }
        true
    }

    /// Restart the profile from where the output is (at enable, or after a fault).
    pub fn reset_at(&mut self, position_rad: f64) {
        self.profile = Profile::at(position_rad);
        self.delta_rad = 0.0;
        self.frozen_delta_rad = 0.0;
        self.single_integral = 0.0;
        self.primed = false;
        self.approach_dir = 0.0;
        self.last_v_ref = 0.0;
        // A non-finite input or gain may have left NaN in the filters; a restart clears it.
        for v in self.velocity_rad_s.iter_mut().chain([&mut self.output_velocity_rad_s]) {
            if !v.is_finite() {
                *v = 0.0;
            }
        }
    }

    pub fn step(&mut self, inputs: &Inputs, dt: f64) -> Outputs {
        let p = self.params;
        let n = p.n_drives.min(MAX_DRIVES);
        self.profile.step(self.velocity_limit_rad_s, self.accel_limit_rad_s2, dt);
        let s = self.profile.position_rad;
        let v_ref = self.profile.velocity_rad_s;
        let done = self.profile.done();
        let a_ref = (v_ref - self.last_v_ref) / dt;
        self.last_v_ref = v_ref;
        if v_ref != 0.0 {
            self.approach_dir = v_ref.signum();
        }

        // Velocity estimate per actuator: filtered difference of its encoder.
        let a = {
            let tau = 1.0 / (2.0 * std::f64::consts::PI * p.velocity_filter_hz);
            dt / (tau + dt)
        };
        for i in 0..n {
            self.sample_age[i] = self.sample_age[i].saturating_add(1);
            let lag = u32::from(!inputs.actuator_fresh[i]);
            if !inputs.actuator_fresh[i] && !inputs.actuator_late[i] {
                continue;
            }
            let x = inputs.actuator_rad[i];
            if self.primed {
                let span = self.sample_age[i].saturating_sub(lag).max(1);
                let raw = (x - self.last_actuator_rad[i]) / (dt * f64::from(span));
                self.velocity_rad_s[i] += a * (raw - self.velocity_rad_s[i]);
            }
            self.last_actuator_rad[i] = x;
            self.sample_age[i] = lag;
        }
        self.output_age = self.output_age.saturating_add(1);
        self.output_age_at_sample = self.output_age;
        let output_sample = inputs.output_fresh || inputs.output_late;
        if output_sample {
            let lag = u32::from(!inputs.output_fresh);
            let span = self.output_age.saturating_sub(lag).max(1);
            self.output_age_at_sample = span;
            if self.primed {
                let raw = (inputs.output_rad - self.last_output_rad) / (dt * f64::from(span));
                self.output_velocity_rad_s += a * (raw - self.output_velocity_rad_s);
            }
            self.last_output_rad = inputs.output_rad;
            self.output_age = lag;
        }
        self.primed = true;

        let mut out = Outputs { setpoint_rad: s, profile_done: done, ..Outputs::default() };
        match self.mode {
            Mode::Single => {
                let k = self.single_drive.min(MAX_DRIVES - 1);
                if !self.active[k] {
                    return out;
                }
                let e = s - inputs.actuator_rad[k];
                let lim = p.torque_limit_nm[k];
                let (kp, kd) = p.single_gains();
                let unsat = kp * e + kd * (v_ref - self.velocity_rad_s[k]);
                // Integrate only while the result is not saturated (anti-windup).
                let candidate = self.single_integral + p.ki_single_nm_per_rad_s * e * dt;
                if (unsat + candidate).abs() < lim {
                    self.single_integral = candidate;
                }
                out.reference_rad[k] = s;
                out.torque_nm[k] = clamp_or_nan(unsat + self.single_integral, -lim, lim);
            }
            Mode::Preload | Mode::PreloadBias => {
                let bias = self.mode == Mode::PreloadBias;
                let g = self.delta_gain_scale;
                // Integrate only on a new output sample, over the time since the last one was
                // taken: a missing encoder TPDO must not be counted twice.
                if bias && done && output_sample {
                    let e = s - inputs.output_rad;
                    let lim = p.delta_limit_rad;
                    if inputs.output_rad == self.rest_rad {
                        self.rest_cycles = self.rest_cycles.saturating_add(1);
                    } else {
                        if self.rest_cycles >= REST_CYCLES && p.assist.breakaway_give_back > 0.0 {
                            // Broke away from rest: the integral keeps only the Coulomb level.
                            let active = self.active.iter().take(n).filter(|a| **a).count().max(1) as f64;
                            let dir = (inputs.output_rad - self.rest_rad).signum();
                            let pushed = (self.last_axis_torque_nm - p.assist.gravity_nm * s.cos()) * dir;
                            let give =
                                p.assist.breakaway_give_back.min(1.0) * pushed.max(0.0) / (active * p.kp_nm_per_rad);
                            // Never past zero: only what the integral pushed that way.
                            let d = self.delta_rad;
                            self.delta_rad = if d * dir > 0.0 { d - dir * give.min(d.abs()) } else { d };
                        }
                        self.rest_rad = inputs.output_rad;
                        self.rest_cycles = 0;
                    }
                    if e.abs() > p.assist.integral_band_rad {
                        let span = dt * f64::from(self.output_age_at_sample.max(1));
                        let mut step = g * p.alpha_per_s * e * span;
                        if self.rest_cycles >= RAMP_REST_CYCLES && p.assist.breakaway_ramp_nm_per_s > 0.0 {
                            // Stuck outside the band: the torque ramps toward the target at a
                            // rate of its own, however small the error.
                            let active = self.active.iter().take(n).filter(|a| **a).count().max(1) as f64;
                            step += e.signum() * p.assist.breakaway_ramp_nm_per_s * span / (active * p.kp_nm_per_rad);
                        }
                        self.delta_rad = clamp_or_nan(self.delta_rad + step, -lim, lim);
                    }
                }
                let delta = if bias {
                    let e = s - inputs.output_rad;
                    let ev = v_ref - self.output_velocity_rad_s;
                    // The whole bias is bounded, not only its integral: an unstable loop must
                    // not be able to push the references anywhere.
                    let lim = p.delta_limit_rad;
                    self.delta_ff_rad
                        + clamp_or_nan(self.delta_rad + g * p.delta_kp * e + g * p.delta_kd_s * ev, -lim, lim)
                } else {
                    self.frozen_delta_rad
                };
                // At rest, friction is fed toward the target while the output is outside the
                // integral's band (inside it, the direction it had stays).
                let e_out = s - inputs.output_rad;
                if done && bias && e_out.abs() > p.assist.integral_band_rad {
                    self.approach_dir = e_out.signum();
                }
                let ff = self.feed_forward_nm(s, v_ref, a_ref);
                let share = 1.0 / self.active.iter().take(n).filter(|a| **a).count().max(1) as f64;
                for i in 0..n {
                    if !self.active[i] {
                        continue;
                    }
                    let eps = self.eps_override.map_or(p.eps_rad[i], |e| e[i]) * self.preload_scale;
                    let r = s + eps + delta;
                    let lim = p.torque_limit_nm[i];
                    let u = p.kp_nm_per_rad * (r - inputs.actuator_rad[i])
                        + p.kd_nms_per_rad * (v_ref - self.velocity_rad_s[i])
                        + ff * share;
                    out.reference_rad[i] = r;
                    out.eps_rad[i] = eps;
                    out.torque_nm[i] = clamp_or_nan(u, -lim, lim);
                }
                out.delta_rad = delta;
                self.last_axis_torque_nm = out.torque_nm.iter().take(n).sum();
            }
        }
        out
    }
}

impl Controller {
    /// The axis feed-forward torque of [`Assist`] at setpoint `s`, profile velocity `v_ref`
    /// and acceleration `a_ref`.
    fn feed_forward_nm(&self, s: f64, v_ref: f64, a_ref: f64) -> f64 {
        let m = &self.params.assist;
        if m.is_off() {
            return 0.0;
        }
        let dir = if v_ref != 0.0 { v_ref.signum() } else { self.approach_dir };
        let friction = if dir > 0.0 {
            m.friction_pos_nm
        } else if dir < 0.0 {
            -m.friction_neg_nm
        } else {
            0.0
        };
        friction + m.viscous_nms_per_rad * v_ref + m.inertia_kgm2 * a_ref + m.gravity_nm * s.cos()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn profile_reaches_target_without_overshoot() {
        let mut pr = Profile::at(0.0);
        pr.target_rad = 1.0;
        let mut max = 0.0f64;
        for _ in 0..5000 {
            pr.step(2.0, 10.0, 1e-3);
            max = max.max(pr.position_rad);
            assert!(pr.velocity_rad_s.abs() <= 2.0 + 1e-12);
        }
        assert!(pr.done());
        assert!(max <= 1.0);
    }

    fn params(n_drives: usize) -> ControlParams {
        let mut eps_rad = [0.0; MAX_DRIVES];
        eps_rad[0] = 0.01;
        for e in eps_rad.iter_mut().take(n_drives).skip(1) {
            *e = -0.01;
        }
        ControlParams {
            mode: Mode::PreloadBias,
            n_drives,
            kp_nm_per_rad: 150.0,
            kd_nms_per_rad: 1.5,
            ki_single_nm_per_rad_s: 500.0,
            velocity_filter_hz: 200.0,
            eps_rad,
            alpha_per_s: 10.0,
            delta_limit_rad: 0.02,
            delta_kp: 4.0,
            delta_kd_s: 0.02,
            torque_limit_nm: [10.0; MAX_DRIVES],
            velocity_limit_rad_s: 3.0,
            accel_limit_rad_s2: 30.0,
            position_min_rad: -0.1,
            position_max_rad: 1.6,
            assist: Assist::default(),
        }
    }

    /// Axis torque from the delta terms: the torque summed over the drives minus what it is with
    /// the output exactly on the setpoint (the preload pairs cancel, the rest is delta's).
    fn delta_torque(n_drives: usize, active: Option<[bool; MAX_DRIVES]>, output_error_rad: f64) -> (f64, f64) {
        let run = |err: f64| {
            let mut c = Controller::new(params(n_drives), 0.5);
            if let Some(a) = active {
                c.set_active(a);
            }
            let mut inputs = Inputs { output_rad: 0.5, output_fresh: true, ..Inputs::default() };
            inputs.actuator_rad[..n_drives].fill(0.5);
            inputs.actuator_fresh[..n_drives].fill(true);
            // Two cycles at rest so the velocity estimates are primed and zero.
            c.step(&inputs, 1e-3);
            inputs.output_rad = 0.5 - err;
            let out = c.step(&inputs, 1e-3);
            (out.torque_nm.iter().sum::<f64>(), c.delta_gain_scale())
        };
        let (with_error, g) = run(output_error_rad);
        let (without, _) = run(0.0);
        (with_error - without, g)
    }

    #[test]
    fn delta_gain_scale_is_one_for_two_drives_and_keeps_the_axis_torque() {
        assert_eq!(delta_gain_scale(2).to_bits(), 1.0f64.to_bits());
        assert_eq!(delta_gain_scale(1), 1.0);
        assert!((delta_gain_scale(3) - 2.0 / 3.0).abs() < 1e-15);
        let e = 1e-3;
        let (two, g2) = delta_torque(2, None, e);
        let (three, g3) = delta_torque(3, None, e);
        assert_eq!(g2, 1.0);
        assert!((g3 - 2.0 / 3.0).abs() < 1e-15);
        // The output moved by -e in one cycle: P on e plus D on the filtered velocity, from
        // every drive's kp. The same sum with two drives and with three.
        assert!(two > 0.0);
        assert!((three - two).abs() < 1e-9 * two.abs(), "two drives {two} Nm, three {three} Nm");
        // A 3-drive axis that lost drive 2 keeps the axis torque it was tuned to.
        let mut a = [false; MAX_DRIVES];
        a[0] = true;
        a[2] = true;
        let (degraded, gd) = delta_torque(3, Some(a), e);
        assert_eq!(gd, 1.0);
        assert!((degraded - two).abs() < 1e-9 * two.abs(), "degraded {degraded} Nm, two drives {two} Nm");
    }

    /// On a steady ramp every new sample, fresh or late (taken one cycle after its SYNC), is
    /// spaced by when it was sampled, so the velocity estimates settle on the ramp's slope
    /// exactly whatever the mix of fresh, late and missing samples.
    #[test]
    fn late_samples_are_spaced_from_when_they_were_taken() {
        let cfg = crate::config::Config::from_toml("sim.toml", crate::config::EMBEDDED_SIM_TOML).unwrap();
        let dt = 1e-3;
        let v = 0.25; // rad/s
        let mut c = Controller::new(cfg.control, 0.0);
        // Per cycle: 0 fresh, 1 late (the previous SYNC's sample), 2 nothing.
        let pattern = [0, 1, 1, 0, 2, 0, 1, 0, 2, 2, 1, 1, 1, 0];
        let mut delivered = [false; 2000];
        for k in 1..2000usize {
            let kind = pattern[k % pattern.len()];
            // A late sample is the previous SYNC's; it cannot have been delivered already.
            let kind = if kind == 1 && delivered[k - 1] { 2 } else { kind };
            let taken = if kind == 1 { k - 1 } else { k };
            let x = v * dt * taken as f64;
            let mut inputs = Inputs { output_rad: x, ..Inputs::default() };
            inputs.actuator_rad[0] = x;
            inputs.actuator_rad[1] = x;
            match kind {
                0 => {
                    inputs.output_fresh = true;
                    inputs.actuator_fresh = [true; MAX_DRIVES];
                    delivered[k] = true;
                }
                1 => {
                    inputs.output_late = true;
                    inputs.actuator_late = [true; MAX_DRIVES];
                    delivered[k - 1] = true;
                }
                _ => {}
            }
            c.step(&inputs, dt);
        }
        for got in [c.output_velocity_rad_s, c.velocity_rad_s[0], c.velocity_rad_s[1]] {
            assert!((got - v).abs() < 1e-9, "velocity estimate {got} rad/s, ramp {v} rad/s");
        }
    }
}
