//! Seating: referencing each actuator to the output encoder across its backlash, at enable.
//!
//! An actuator's encoder counts from anywhere, so the daemon references it to the output
//! encoder at every enable (docs/referencing.md). Taken at rest, that reference is off by where
//! the gear happens to sit in its backlash (up to half of it), which makes the preload of every
//! enable a different one. Seating takes it across the backlash instead: the drives push
//! against each other with opposite torques, first against the preload's direction, then with
//! it. Between the two holds each actuator crossed its own backlash while the output did not,
//! so
//!
//! ```text
//! b_i = s_i * ((r_iB - r_iA) - (y_B - y_A))        (s_i: the sign of eps_i)
//! offset_i = y_B + s_i * b_i / 2 - r_iB              (centre of the backlash = the output)
//! ```
//!
//! with r the actuator readings and y the output at the end of hold A and B: the reference of
//! the encoders aligned at the centre of the backlash, which eps is measured from (the paper's
//! and the convenient emulator's), whatever the backlash is. The gears end on the preload's
//! flanks, where the ramp-in takes over.
//!
//! **Holding the output.** The opposed torques alone sum to zero: while the gears cross their
//! gaps nothing but the output's own friction holds it, and an output that gravity pulls harder
//! than that falls. So every seated drive also carries an equal share of a common torque from a
//! loop on the output encoder ([`Hold`]: proportional, integral and damping, around where the
//! output was when seating started). The torques then sum to what holds the output. That also
//! staggers the crossings: with a common torque `h` per drive, a drive's torque `±T·ρ + h`
//! passes through zero at `ρ = ∓h/T`, so the drives of one sign cross their gaps while those of
//! the other still push the output, each group holding it alone (with `2h`, the whole holding
//! torque, on two drives) while the other crosses. The common torque is the same at both
//! holds (the output is held still at both), so it cancels from `b_i`; it loads every mesh alike,
//! so it moves every centre alike (by `h` over the mesh stiffness), which delta takes up like any
//! common offset.
//!
//! Sans-IO: the runner feeds readings and sends torques; nothing here allocates; time is the
//! runner's cycle count, so a replay sends the same torques.

use crate::control::{ControlParams, MAX_DRIVES};

/// Each ramp of the seating torque, ns (at least [`MIN_PERIODS`] periods).
pub const RAMP_NS: u64 = 50_000_000;
/// Each hold before the readings are taken, ns (at least [`MIN_PERIODS`] periods).
pub const HOLD_NS: u64 = 50_000_000;
/// A ramp or hold spans this many periods at least: on a slow loop (a 40 ms period, devices
/// answering a period late) the readings must come from the hold, not the ramp.
pub const MIN_PERIODS: u64 = 5;

/// The loop that holds the output while seating: axis torque from the output encoder's error
/// to where the output was when seating started, shared equally by the seated drives.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Hold {
    /// Axis torque per rad of output error, N m/rad.
    pub kp_nm_per_rad: f64,
    /// Axis torque per rad of output error and second (the integral), N m/(rad s).
    pub ki_nm_per_rad_s: f64,
    /// Axis torque per rad/s of output velocity (damping), N m s/rad.
    pub kd_nms_per_rad: f64,
    /// Torque on each seated drive per rad/s of its own velocity (damping on the actuator,
    /// as the law's actuator loops have), N m s/rad.
    pub kd_actuator_nms_per_rad: f64,
    /// Cut-off of the velocity filters, Hz (0: no damping).
    pub velocity_filter_hz: f64,
    /// Most axis torque the loop adds, either way, N m.
    pub limit_nm: f64,
}

impl Hold {
    /// No loop: the torques sum to zero (and the output's friction alone holds it).
    pub const OFF: Hold = Hold {
        kp_nm_per_rad: 0.0,
        ki_nm_per_rad_s: 0.0,
        kd_nms_per_rad: 0.0,
        kd_actuator_nms_per_rad: 0.0,
        velocity_filter_hz: 0.0,
        limit_nm: 0.0,
    };

    /// The law's own output loop (`preload_bias`'s delta), as axis torque: delta moves the
    /// reference of every active drive, so one radian of output error gives
    /// `2 · kp · delta_kp` N m through its proportional part (the delta gains mean the axis
    /// torque as tuned on two drives, `control::delta_gain_scale`), `2 · kp · alpha` per second
    /// through its integral and `2 · kp · delta_kd_s` per rad/s of output velocity; each drive
    /// is damped by the law's `kd` on its own velocity, as the law's actuator loops damp it
    /// (without it an actuator crossing its gap hits the flank fast enough for the output loop
    /// to ring: 3 drives of config/sim-3drives.toml faulted). The velocity filter is the law's.
    /// At most `limit_nm`.
    pub fn from_law(p: &ControlParams, limit_nm: f64) -> Self {
        let axis = 2.0 * p.kp_nm_per_rad;
        let h = Hold {
            kp_nm_per_rad: axis * p.delta_kp,
            ki_nm_per_rad_s: axis * p.alpha_per_s,
            kd_nms_per_rad: axis * p.delta_kd_s,
            kd_actuator_nms_per_rad: p.kd_nms_per_rad,
            velocity_filter_hz: p.velocity_filter_hz,
            limit_nm,
        };
        if h.usable() { h } else { Hold::OFF }
    }

    /// Every gain finite and not negative, the limit finite and positive.
    fn usable(&self) -> bool {
        let ok = |x: f64| x.is_finite() && x >= 0.0;
        ok(self.kp_nm_per_rad)
            && ok(self.ki_nm_per_rad_s)
            && ok(self.kd_nms_per_rad)
            && ok(self.kd_actuator_nms_per_rad)
            && ok(self.velocity_filter_hz)
            && self.limit_nm.is_finite()
            && self.limit_nm > 0.0
    }
}

/// What the seating found, per drive.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Seated {
    /// Output minus reading, for the centre of the backlash.
    pub offset_rad: [f64; MAX_DRIVES],
    /// The backlash each actuator crossed (under the seating torque), rad.
    pub backlash_rad: [f64; MAX_DRIVES],
    /// The axis torque the hold loop gave at the end: what held the output, N m.
    pub hold_nm: f64,
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Phase {
    Idle,
    /// Against the preload, from `t0`.
    Against {
        t0: u64,
    },
    /// With the preload, from `t0`; the readings at the end of the first hold.
    With {
        t0: u64,
        readings: [f64; MAX_DRIVES],
        output: f64,
    },
}

/// The state of the hold loop.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
struct Holding {
    /// Where the output is held, rad.
    at_rad: f64,
    /// The output at the last step, rad.
    last_rad: f64,
    /// Filtered output velocity, rad/s.
    velocity_rad_s: f64,
    /// The integral part, N m.
    integral_nm: f64,
    /// The axis torque now, N m.
    torque_nm: f64,
    /// Each drive's last reading and filtered velocity, rad and rad/s.
    last_reading_rad: [f64; MAX_DRIVES],
    actuator_velocity_rad_s: [f64; MAX_DRIVES],
    /// Whether `last_reading_rad` holds a reading yet.
    primed: bool,
}

/// The seating of one enable.
#[derive(Debug, Clone, Copy)]
pub struct Seat {
    phase: Phase,
    ramp_ns: u64,
    hold_ns: u64,
    period_s: f64,
    /// Each drive's torque at full seating (sign of its eps; 0 for one not seated).
    torque_nm: [f64; MAX_DRIVES],
    hold: Hold,
    holding: Holding,
    /// The torque of each sign's drives together at full seating, N m (half the sum of every
    /// drive's magnitude).
    pair_nm: f64,
}

impl Default for Seat {
    fn default() -> Self {
        Self {
            phase: Phase::Idle,
            ramp_ns: RAMP_NS,
            hold_ns: HOLD_NS,
            period_s: 0.0,
            torque_nm: [0.0; MAX_DRIVES],
            hold: Hold::OFF,
            holding: Holding::default(),
            pair_nm: 0.0,
        }
    }
}

/// Per-drive seating torques: each active drive's preload torque, `nm_per_rad · eps_i`, in the
/// direction of its eps, the drives of each sign scaled to the same total so that the torques sum
/// to zero, then all scaled alike so that none exceeds its `max_nm`. `None` unless some active
/// drive has a positive eps and another a negative one.
///
/// Eps that sum to zero (the preload balanced, as the law wants them) keep every drive's own
/// preload torque: two drives at ±e each get `nm_per_rad · e`, four at ±e too (not half of it,
/// which could leave a drive below its friction), three at `+2e, −e, −e` get twice as much on
/// the first as on the others.
pub fn torques(
    eps_rad: &[f64; MAX_DRIVES],
    active: &[bool; MAX_DRIVES],
    nm_per_rad: f64,
    max_nm: &[f64; MAX_DRIVES],
) -> Option<[f64; MAX_DRIVES]> {
    let on = |i: usize| active[i] && eps_rad[i] != 0.0 && eps_rad[i].is_finite() && max_nm[i] > 0.0;
    let plus: f64 = (0..MAX_DRIVES).filter(|&i| on(i) && eps_rad[i] > 0.0).map(|i| eps_rad[i]).sum();
    let minus: f64 = (0..MAX_DRIVES).filter(|&i| on(i) && eps_rad[i] < 0.0).map(|i| -eps_rad[i]).sum();
    if plus == 0.0 || minus == 0.0 || !(nm_per_rad.is_finite() && nm_per_rad > 0.0) {
        return None;
    }
    let pair = plus.min(minus);
    let mut t = [0.0; MAX_DRIVES];
    for (i, t) in t.iter_mut().enumerate().filter(|(i, _)| on(*i)) {
        let group = if eps_rad[i] > 0.0 { plus } else { minus };
        *t = nm_per_rad * eps_rad[i] * pair / group;
    }
    let over = (0..MAX_DRIVES).filter(|&i| on(i)).map(|i| t[i].abs() / max_nm[i]).fold(0.0, f64::max);
    if !over.is_finite() {
        return None;
    }
    if over > 1.0 {
        for t in &mut t {
            *t /= over;
        }
    }
    Some(t)
}

/// What the runner does this cycle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Step {
    /// Send these torques.
    Torque([f64; MAX_DRIVES]),
    /// Seated: take these references; the gears are on the preload's flanks.
    Done(Seated),
}

impl Seat {
    /// Start seating at `now_ns` with full torques `torque_nm` (from [`torques`]), on a loop of
    /// `period_ns`, holding the output at `output_rad` (where it is) with `hold`.
    pub fn start(&mut self, now_ns: u64, torque_nm: [f64; MAX_DRIVES], period_ns: u64, hold: Hold, output_rad: f64) {
        self.phase = Phase::Against { t0: now_ns };
        self.ramp_ns = RAMP_NS.max(MIN_PERIODS.saturating_mul(period_ns));
        self.hold_ns = HOLD_NS.max(MIN_PERIODS.saturating_mul(period_ns));
        self.period_s = period_ns as f64 * 1e-9;
        self.torque_nm = torque_nm;
        self.pair_nm = 0.5 * torque_nm.iter().map(|t| t.abs()).sum::<f64>();
        self.hold = if hold.usable() && output_rad.is_finite() { hold } else { Hold::OFF };
        self.holding = Holding { at_rad: output_rad, last_rad: output_rad, ..Holding::default() };
    }

    /// How long seating takes on a loop of `period_ns`: three ramps and two holds.
    pub fn duration_ns(period_ns: u64) -> u64 {
        let ramp = RAMP_NS.max(MIN_PERIODS.saturating_mul(period_ns));
        let hold = HOLD_NS.max(MIN_PERIODS.saturating_mul(period_ns));
        3 * ramp + 2 * hold
    }

    pub fn active(&self) -> bool {
        self.phase != Phase::Idle
    }

    /// Stop (a fault, a disable): nothing more is sent.
    pub fn cancel(&mut self) {
        self.phase = Phase::Idle;
    }

    /// The axis torque the hold loop gives now, N m.
    pub fn hold_nm(&self) -> f64 {
        if self.active() { self.holding.torque_nm } else { 0.0 }
    }

    /// The torque the seating wants now from drive `i`, as of the last [`Seat::step`] (0 when
    /// idle): its opposed torque, ramped, and its share of the hold loop's.
    ///
    /// The hold's torque `H` goes to the drives that push its way: with `ρ` the ramp (from 0 to
    /// −1 against the preload, then to +1 with it) and `F` the torque of each sign's drives,
    /// drive i (seating torque `f_i`, sign `s_i`) carries `(H + s_i·ρ·|H|)·|f_i| / 2F`: all of
    /// it on the drives that push as `H` does at the holds, an equal part of it at `ρ = 0`.
    /// So no drive's push on its flank ever falls below its seating torque (which a hold
    /// shared alike would take from the drives pushing against it, leaving one below its
    /// friction), and the torque is continuous in `H` and in time.
    pub fn torque(&self, i: usize, now_ns: u64) -> f64 {
        let full = self.torque_nm.get(i).copied().unwrap_or(0.0);
        let rho = match self.phase {
            Phase::Idle => return 0.0,
            // 0 -> -1 over a ramp, then hold.
            Phase::Against { t0 } => -ramp(now_ns.saturating_sub(t0), self.ramp_ns),
            // -1 -> +1 over two ramps, then hold.
            Phase::With { t0, .. } => 2.0 * ramp(now_ns.saturating_sub(t0), 2 * self.ramp_ns) - 1.0,
        };
        if full == 0.0 || self.pair_nm <= 0.0 {
            return full * rho;
        }
        let h = &self.holding;
        let share = (h.torque_nm + full.signum() * rho * h.torque_nm.abs()) * full.abs() / (2.0 * self.pair_nm);
        let damping = self.hold.kd_actuator_nms_per_rad * h.actuator_velocity_rad_s.get(i).copied().unwrap_or(0.0);
        full * rho + share - damping
    }

    /// One cycle of the hold loop, with the output at `output_rad` and the drives' readings.
    fn hold_step(&mut self, readings: &[f64; MAX_DRIVES], output_rad: f64) {
        let (k, h, dt) = (self.hold, &mut self.holding, self.period_s);
        if k == Hold::OFF || !output_rad.is_finite() || dt <= 0.0 {
            *h = Holding { at_rad: h.at_rad, ..Holding::default() };
            return;
        }
        let e = h.at_rad - output_rad;
        if k.velocity_filter_hz > 0.0 {
            let tau = 1.0 / (2.0 * std::f64::consts::PI * k.velocity_filter_hz);
            let a = dt / (tau + dt);
            let raw = (output_rad - h.last_rad) / dt;
            h.velocity_rad_s += a * (raw - h.velocity_rad_s);
            for ((&r, last), v) in readings.iter().zip(&mut h.last_reading_rad).zip(&mut h.actuator_velocity_rad_s) {
                if h.primed && r.is_finite() {
                    *v += a * ((r - *last) / dt - *v);
                }
                *last = r;
            }
            h.primed = true;
        }
        h.last_rad = output_rad;
        let lim = k.limit_nm;
        h.integral_nm = (h.integral_nm + k.ki_nm_per_rad_s * e * dt).clamp(-lim, lim);
        let u = k.kp_nm_per_rad * e + h.integral_nm - k.kd_nms_per_rad * h.velocity_rad_s;
        h.torque_nm = if u.is_finite() { u.clamp(-lim, lim) } else { 0.0 };
    }

    /// One cycle at `now_ns` with the drives' readings (output radians, without offset) and the
    /// output's position.
    pub fn step(&mut self, now_ns: u64, readings: &[f64; MAX_DRIVES], output_rad: f64) -> Step {
        if !self.active() {
            return Step::Torque([0.0; MAX_DRIVES]);
        }
        self.hold_step(readings, output_rad);
        match self.phase {
            Phase::Against { t0 } if now_ns.saturating_sub(t0) >= self.ramp_ns + self.hold_ns => {
                self.phase = Phase::With { t0: now_ns, readings: *readings, output: output_rad };
            }
            Phase::With { t0, readings: first, output }
                if now_ns.saturating_sub(t0) >= 2 * self.ramp_ns + self.hold_ns =>
            {
                self.phase = Phase::Idle;
                let mut seated = Seated {
                    offset_rad: [0.0; MAX_DRIVES],
                    backlash_rad: [0.0; MAX_DRIVES],
                    hold_nm: self.holding.torque_nm,
                };
                for i in 0..MAX_DRIVES {
                    let s = self.torque_nm[i].signum();
                    if self.torque_nm[i] == 0.0 {
                        // Not seated: referenced where it is.
                        seated.offset_rad[i] = output_rad - readings[i];
                        continue;
                    }
                    // Noise (the encoders' counts) can make a tight mesh read a little below 0.
                    let b = (s * ((readings[i] - first[i]) - (output_rad - output))).max(0.0);
                    seated.backlash_rad[i] = b;
                    seated.offset_rad[i] = output_rad + s * b / 2.0 - readings[i];
                }
                return Step::Done(seated);
            }
            _ => {}
        }
        let mut t = [0.0; MAX_DRIVES];
        for (i, t) in t.iter_mut().enumerate() {
            *t = self.torque(i, now_ns);
        }
        Step::Torque(t)
    }
}

/// 0 at 0, 1 from `len` on, linear between.
fn ramp(elapsed: u64, len: u64) -> f64 {
    if len == 0 { 1.0 } else { (elapsed as f64 / len as f64).min(1.0) }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    #[test]
    fn torques_oppose_and_sum_to_zero() {
        let mut eps = [0.0; MAX_DRIVES];
        let mut active = [false; MAX_DRIVES];
        let max = [5.0; MAX_DRIVES];
        eps[..3].copy_from_slice(&[0.01, -0.01, -0.02]);
        active[..3].copy_from_slice(&[true, true, true]);
        // The negative drives (0.03 rad together) scaled to the positive one's 0.01 rad.
        let t = torques(&eps, &active, 200.0, &max).expect("both signs");
        for (got, want) in t[..3].iter().zip([2.0, -2.0 / 3.0, -4.0 / 3.0]) {
            assert!((got - want).abs() < 1e-12, "{t:?}");
        }
        assert!(t.iter().sum::<f64>().abs() < 1e-12);
        active[0] = false;
        assert_eq!(torques(&eps, &active, 200.0, &max), None, "no positive eps left");
        assert_eq!(torques(&[0.0; MAX_DRIVES], &[true; MAX_DRIVES], 200.0, &max), None);
    }

    /// Balanced eps keep each drive's own preload torque, whatever the drive count; a limit
    /// scales every torque alike.
    #[test]
    fn balanced_eps_keep_each_drives_preload_torque() {
        let mut eps = [0.0; MAX_DRIVES];
        let active = [true; MAX_DRIVES];
        eps[..4].copy_from_slice(&[0.01, -0.01, 0.01, -0.01]);
        let t = torques(&eps, &active, 200.0, &[5.0; MAX_DRIVES]).expect("both signs");
        assert_eq!(&t[..4], &[2.0, -2.0, 2.0, -2.0], "not split between the drives of a sign");
        eps[..4].copy_from_slice(&[0.02, -0.01, -0.01, 0.0]);
        let t = torques(&eps, &active, 200.0, &[5.0; MAX_DRIVES]).expect("both signs");
        assert_eq!(&t[..3], &[4.0, -2.0, -2.0]);
        let t = torques(&eps, &active, 200.0, &[2.0; MAX_DRIVES]).expect("both signs");
        assert_eq!(&t[..3], &[2.0, -1.0, -1.0], "the first at its limit, the others scaled alike");
    }

    /// Two actuators, each with its own backlash and its encoder counting from anywhere, on
    /// an output that stays: the seating finds both backlashes and centres both references.
    #[test]
    fn it_measures_each_backlash_and_references_the_centre() {
        let (b, c) = ([0.02, 0.012], [5.0, -3.0]); // backlash; where each encoder counts from
        let y = 0.3;
        let mut t = [0.0; MAX_DRIVES];
        t[0] = 2.0;
        t[1] = -2.0;
        let mut seat = Seat::default();
        seat.start(0, t, MS, Hold::OFF, 0.0);
        let mut now = 0;
        let seated = loop {
            // Each gear at the flank its torque pushes it to (at rest in the middle at 0).
            let mut r = [0.0; MAX_DRIVES];
            for i in 0..2 {
                let side = seat.torque(i, now).signum();
                r[i] = y + side * b[i] / 2.0 - c[i];
            }
            match seat.step(now, &r, y) {
                Step::Torque(_) => now += MS,
                Step::Done(s) => break s,
            }
            assert!(now < 1_000 * MS, "seating ends");
        };
        assert_eq!(now, 2 * (RAMP_NS + HOLD_NS) + RAMP_NS, "two ramps and two holds, then the reversal");
        for i in 0..2 {
            assert!((seated.backlash_rad[i] - b[i]).abs() < 1e-12, "drive {i}: {:?}", seated.backlash_rad);
            // Reading + offset is the output when the gear is centred (reading y - c).
            assert!(((y - c[i]) + seated.offset_rad[i] - y).abs() < 1e-12, "drive {i}");
        }
        assert!(!seat.active());
    }

    #[test]
    fn a_slow_loop_gets_longer_ramps_and_holds() {
        let mut t = [0.0; MAX_DRIVES];
        t[0] = 2.0;
        let mut seat = Seat::default();
        seat.start(0, t, 40 * MS, Hold::OFF, 0.0);
        assert!((seat.torque(0, 100 * MS) + 1.0).abs() < 1e-12, "half way down a 200 ms ramp");
        let r = [0.0; MAX_DRIVES];
        assert!(matches!(seat.step(390 * MS, &r, 0.0), Step::Torque(_)), "still holding");
        let _ = seat.step(400 * MS, &r, 0.0);
        assert_eq!(seat.torque(0, 400 * MS), -2.0, "the reversal starts after 200 + 200 ms");
        assert_eq!(Seat::duration_ns(40 * MS), 1000 * MS);
        assert_eq!(Seat::duration_ns(MS), 250 * MS);
    }

    #[test]
    fn the_torque_ramps_against_then_with_the_preload() {
        let mut t = [0.0; MAX_DRIVES];
        t[0] = 2.0;
        let mut seat = Seat::default();
        assert_eq!(seat.torque(0, 0), 0.0);
        seat.start(100 * MS, t, MS, Hold::OFF, 0.0);
        assert_eq!(seat.torque(0, 100 * MS), 0.0);
        assert!((seat.torque(0, 125 * MS) + 1.0).abs() < 1e-12, "half way down");
        assert_eq!(seat.torque(0, 160 * MS), -2.0);
        let r = [0.0; MAX_DRIVES];
        let _ = seat.step(200 * MS, &r, 0.0);
        assert_eq!(seat.torque(0, 200 * MS), -2.0, "the reversal starts where the hold was");
        assert!(seat.torque(0, 250 * MS).abs() < 1e-12);
        assert_eq!(seat.torque(0, 300 * MS), 2.0);
        seat.cancel();
        assert_eq!(seat.torque(0, 300 * MS), 0.0);
    }

    /// The hold loop's torque goes to the drives that push its way at the holds (so none
    /// pushes its flank with less than its seating torque), splits evenly mid-reversal, and
    /// the torques sum to it throughout.
    #[test]
    fn the_hold_goes_to_the_drives_that_push_its_way() {
        let hold = Hold { kp_nm_per_rad: 100.0, limit_nm: 5.0, ..Hold::OFF };
        let mut t = [0.0; MAX_DRIVES];
        t[0] = 2.0;
        t[1] = -2.0;
        let mut seat = Seat::default();
        seat.start(0, t, MS, hold, 0.0);
        let r = [0.0; MAX_DRIVES];
        // The output 0.01 rad low: the loop asks 1 N m up.
        let y = -0.01;
        let sum = |s: &Seat, now: u64| s.torque(0, now) + s.torque(1, now);
        let mut now = 0;
        while now < RAMP_NS + HOLD_NS {
            assert!(matches!(seat.step(now, &r, y), Step::Torque(_)));
            assert!((sum(&seat, now) - 1.0).abs() < 1e-9, "at {now}: sums to the hold");
            now += MS;
        }
        // Hold A: drive 0 pushes down with its 2 N m, drive 1 up with 2 + 1.
        let a = now - MS;
        assert!((seat.torque(0, a) + 2.0).abs() < 1e-9, "{}", seat.torque(0, a));
        assert!((seat.torque(1, a) - 3.0).abs() < 1e-9, "{}", seat.torque(1, a));
        let _ = seat.step(now, &r, y); // the reversal starts
        let mid = now + RAMP_NS;
        let _ = seat.step(mid, &r, y);
        assert!((seat.torque(0, mid) - 0.5).abs() < 1e-9 && (seat.torque(1, mid) - 0.5).abs() < 1e-9, "even");
        let b = mid + RAMP_NS + HOLD_NS / 2;
        let _ = seat.step(b, &r, y);
        assert!((seat.torque(0, b) - 3.0).abs() < 1e-9 && (seat.torque(1, b) + 2.0).abs() < 1e-9, "hold B");
        assert!((seat.hold_nm() - 1.0).abs() < 1e-9);
        // The loop's limit.
        let _ = seat.step(b + MS, &r, -1.0);
        assert_eq!(seat.hold_nm(), 5.0);
    }

    #[test]
    fn the_law_gives_the_hold_its_output_gains_as_axis_torque() {
        let p = crate::config::Config::embedded().expect("config").control;
        let h = Hold::from_law(&p, 4.0);
        assert_eq!(h.kp_nm_per_rad, 2.0 * p.kp_nm_per_rad * p.delta_kp);
        assert_eq!(h.ki_nm_per_rad_s, 2.0 * p.kp_nm_per_rad * p.alpha_per_s);
        assert_eq!(h.kd_nms_per_rad, 2.0 * p.kp_nm_per_rad * p.delta_kd_s);
        assert_eq!(h.kd_actuator_nms_per_rad, p.kd_nms_per_rad);
        assert_eq!(h.limit_nm, 4.0);
        assert_eq!(Hold::from_law(&p, f64::NAN), Hold::OFF, "no usable limit, no loop");
    }
}
