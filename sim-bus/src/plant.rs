//! The mechanics: n geared actuators meshing with one output gear.
//!
//! Everything is output-referred: an actuator's angle is its motor angle divided by the gear
//! ratio, its inertia and friction are reflected through the gear. Each actuator's pinion
//! meshes with the output gear through a backlash gap; in contact the mesh is a stiff spring
//! with damping. Each mesh has its own gap. Each body has Coulomb friction with stiction and
//! viscous friction; the Coulomb and stiction levels may differ by direction ([`Directional`]).
//!
//! Integration is semi-implicit Euler at a fixed substep. Stiction follows the Karnopp idea:
//! a body at rest stays at rest while the other torques on it stay inside its breakaway torque
//! in their direction, and a body whose velocity would cross zero within a step stops there.
//! Nothing here reads a clock or a global random source, so a run is a pure function of its
//! parameters and seed.

use std::f64::consts::PI;
use std::fmt;

/// A friction level that may differ by direction of motion: `pos` while the body moves (or,
/// for stiction, is pushed to break away) in the positive direction, `neg` in the negative.
/// Both are magnitudes (zero or more).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Directional {
    pub pos: f64,
    pub neg: f64,
}

impl Directional {
    /// The same level both ways.
    pub const fn symmetric(level: f64) -> Self {
        Self { pos: level, neg: level }
    }

    /// The level for motion (or a push) of sign `direction`: `pos` for a positive one, `neg`
    /// for a negative one (zero counts as positive; callers use it only with a sign).
    pub fn toward(self, direction: f64) -> f64 {
        if direction < 0.0 { self.neg } else { self.pos }
    }

    /// The mean of both directions.
    pub fn mean(self) -> f64 {
        0.5 * (self.pos + self.neg)
    }

    fn scaled(self, factor: f64) -> Self {
        Self { pos: self.pos * factor, neg: self.neg * factor }
    }
}

/// One number when symmetric (as the plain level always printed), `+pos/-neg` otherwise.
/// Precision and width options apply to each number.
impl fmt::Display for Directional {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.pos == self.neg {
            fmt::Display::fmt(&self.pos, f)
        } else {
            f.write_str("+")?;
            fmt::Display::fmt(&self.pos, f)?;
            f.write_str("/-")?;
            fmt::Display::fmt(&self.neg, f)
        }
    }
}

/// Parameters of one actuator, output-referred.
#[derive(Debug, Clone, PartialEq)]
pub struct ActuatorParams {
    pub inertia_kgm2: f64,
    pub coulomb_nm: Directional,
    /// Breakaway torque (at least the Coulomb level in each direction).
    pub stiction_nm: Directional,
    pub viscous_nms_per_rad: f64,
    /// Largest torque the drive can apply, output-referred.
    pub torque_limit_nm: f64,
    /// Total gap of this mesh, measured at the output.
    pub backlash_rad: f64,
    pub mesh_stiffness_nm_per_rad: f64,
    pub mesh_damping_nms_per_rad: f64,
    /// Encoder step, output-referred.
    pub encoder_resolution_rad: f64,
    /// Width of the encoder's dead zone (reading holds until the shaft moves this far back).
    pub encoder_dead_zone_rad: f64,
}

/// Parameters of the output gear and its encoder.
#[derive(Debug, Clone, PartialEq)]
pub struct OutputParams {
    pub inertia_kgm2: f64,
    pub coulomb_nm: Directional,
    /// Breakaway torque (at least the Coulomb level in each direction).
    pub stiction_nm: Directional,
    pub viscous_nms_per_rad: f64,
    /// Gravity torque at 0 rad, varying as cos(angle) (0 for a horizontal axis).
    pub gravity_nm: f64,
    pub encoder_counts_per_rev: u32,
}

/// Parameters of the whole plant.
#[derive(Debug, Clone, PartialEq)]
pub struct PlantParams {
    pub actuators: Vec<ActuatorParams>,
    pub output: OutputParams,
    /// Integration substep.
    pub substep_s: f64,
    /// Relative amplitude of the position-dependent ripple on Coulomb friction (0.1 = ±10 %).
    pub friction_ripple: f64,
    /// Starting output angle.
    pub initial_position_rad: f64,
}

#[derive(Debug, Clone, Copy, PartialEq, Default)]
struct Body {
    x: f64,
    v: f64,
}

/// Dead zone + quantisation of one encoder.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Encoder {
    /// The position the reading follows; lags the shaft by up to half the dead zone.
    tracked: f64,
}

impl Encoder {
    fn update(&mut self, x: f64, dead_zone: f64) {
        let half = 0.5 * dead_zone;
        if x > self.tracked + half {
            self.tracked = x - half;
        } else if x < self.tracked - half {
            self.tracked = x + half;
        }
    }
}

pub use tandem_drivers::rng::SplitMix64;

/// The plant's state.
#[derive(Debug, Clone)]
pub struct Plant {
    params: PlantParams,
    actuators: Vec<Body>,
    encoders: Vec<Encoder>,
    output: Body,
    /// Torque each drive applies now (already limited), output-referred.
    torque_nm: Vec<f64>,
    /// Seeded phase of the friction ripple per body (actuators, then the output).
    ripple_phase: Vec<f64>,
    time_s: f64,
}

/// Number of ripple periods per revolution of the output (a gear-tooth-like frequency).
const RIPPLE_PERIODS_PER_REV: f64 = 60.0;

impl Plant {
    /// A plant at rest at its initial position, each mesh at a seeded place inside its gap.
    pub fn new(params: PlantParams, seed: u64) -> Self {
        let mut rng = SplitMix64::new(seed);
        let y0 = params.initial_position_rad;
        let actuators: Vec<Body> =
            params.actuators.iter().map(|a| Body { x: y0 + (rng.next_f64() - 0.5) * a.backlash_rad, v: 0.0 }).collect();
        let encoders = actuators
            .iter()
            .zip(&params.actuators)
            .map(|(b, a)| Encoder { tracked: b.x + (rng.next_f64() - 0.5) * a.encoder_dead_zone_rad })
            .collect();
        let ripple_phase = (0..=params.actuators.len()).map(|_| rng.next_f64() * 2.0 * PI).collect();
        let n = params.actuators.len();
        Self {
            params,
            actuators,
            encoders,
            output: Body { x: y0, v: 0.0 },
            torque_nm: vec![0.0; n],
            ripple_phase,
            time_s: 0.0,
        }
    }

    pub fn params(&self) -> &PlantParams {
        &self.params
    }

    pub fn actuator_count(&self) -> usize {
        self.actuators.len()
    }

    /// Set the torque drive `i` applies from now on; clipped to its limit.
    pub fn set_torque(&mut self, i: usize, torque_nm: f64) {
        if let (Some(t), Some(a)) = (self.torque_nm.get_mut(i), self.params.actuators.get(i)) {
            let lim = a.torque_limit_nm;
            *t = if torque_nm.is_finite() { torque_nm.clamp(-lim, lim) } else { 0.0 };
        }
    }

    pub fn torque(&self, i: usize) -> f64 {
        self.torque_nm.get(i).copied().unwrap_or(0.0)
    }

    pub fn time_s(&self) -> f64 {
        self.time_s
    }

    /// True output angle.
    pub fn output_position_rad(&self) -> f64 {
        self.output.x
    }

    pub fn output_velocity_rad_s(&self) -> f64 {
        self.output.v
    }

    /// True actuator angle (output-referred).
    pub fn actuator_position_rad(&self, i: usize) -> f64 {
        self.actuators.get(i).map_or(0.0, |b| b.x)
    }

    pub fn actuator_velocity_rad_s(&self, i: usize) -> f64 {
        self.actuators.get(i).map_or(0.0, |b| b.v)
    }

    /// What actuator `i`'s encoder reads, in its counts (output-referred resolution).
    pub fn actuator_encoder_counts(&self, i: usize) -> i64 {
        match (self.encoders.get(i), self.params.actuators.get(i)) {
            (Some(e), Some(a)) => (e.tracked / a.encoder_resolution_rad).floor() as i64,
            _ => 0,
        }
    }

    /// What the output encoder reads, in counts (not wrapped).
    pub fn output_encoder_counts(&self) -> i64 {
        let cpr = f64::from(self.params.output.encoder_counts_per_rev);
        (self.output.x / (2.0 * PI) * cpr).floor() as i64
    }

    /// Advance by `duration_s`, in whole substeps (the remainder is carried into the next call
    /// by rounding the count of substeps).
    pub fn advance(&mut self, duration_s: f64) {
        let h = self.params.substep_s;
        let steps = (duration_s / h).round().max(0.0) as u64;
        for _ in 0..steps {
            self.substep(h);
        }
    }

    fn ripple(&self, body: usize, x: f64) -> f64 {
        let phase = self.ripple_phase.get(body).copied().unwrap_or(0.0);
        1.0 + self.params.friction_ripple * (x * RIPPLE_PERIODS_PER_REV + phase).sin()
    }

    fn substep(&mut self, h: f64) {
        let n = self.actuators.len();
        let y = self.output;
        let mut out_torque = -self.params.output.gravity_nm * y.x.cos();
        for i in 0..n {
            let a = &self.params.actuators[i];
            let b = self.actuators[i];
            let mesh = mesh_torque(a, b.x - y.x, b.v - y.v);
            out_torque += mesh;
            let external = self.torque_nm[i] - mesh;
            let r = self.ripple(i, b.x);
            let friction = Friction {
                coulomb: a.coulomb_nm.scaled(r),
                stiction: a.stiction_nm.scaled(r),
                viscous: a.viscous_nms_per_rad,
            };
            self.actuators[i] = step_body(b, external, a.inertia_kgm2, &friction, h);
        }
        let o = &self.params.output;
        let r = self.ripple(n, y.x);
        let friction = Friction {
            coulomb: o.coulomb_nm.scaled(r),
            stiction: o.stiction_nm.scaled(r),
            viscous: o.viscous_nms_per_rad,
        };
        self.output = step_body(y, out_torque, o.inertia_kgm2, &friction, h);
        for i in 0..n {
            let dz = self.params.actuators[i].encoder_dead_zone_rad;
            let x = self.actuators[i].x;
            self.encoders[i].update(x, dz);
        }
        self.time_s += h;
    }
}

/// Torque the mesh puts on the output (the actuator gets the opposite). `rel` is actuator
/// minus output angle, `rel_v` its rate. Contact only pushes, never pulls.
fn mesh_torque(a: &ActuatorParams, rel: f64, rel_v: f64) -> f64 {
    let half_gap = 0.5 * a.backlash_rad;
    if rel > half_gap {
        (a.mesh_stiffness_nm_per_rad * (rel - half_gap) + a.mesh_damping_nms_per_rad * rel_v).max(0.0)
    } else if rel < -half_gap {
        (a.mesh_stiffness_nm_per_rad * (rel + half_gap) + a.mesh_damping_nms_per_rad * rel_v).min(0.0)
    } else {
        0.0
    }
}

/// The friction on one body in one substep (ripple applied).
#[derive(Debug, Clone, Copy)]
struct Friction {
    coulomb: Directional,
    stiction: Directional,
    viscous: f64,
}

/// One semi-implicit Euler step of a body with Coulomb + stiction + viscous friction.
///
/// At rest the body breaks away only when the external torque exceeds the stiction level of
/// the direction it pushes in, and then moves against that direction's Coulomb level. Moving,
/// it feels the Coulomb level of its direction of motion; a velocity that would change sign
/// within the step stops at zero, and the next step asks the stiction of the new direction.
fn step_body(b: Body, external: f64, inertia: f64, f: &Friction, h: f64) -> Body {
    let v = if b.v == 0.0 {
        if external.abs() <= f.stiction.toward(external) {
            0.0
        } else {
            let net = external - f.coulomb.toward(external) * external.signum();
            net / inertia * h
        }
    } else {
        let net = external - f.coulomb.toward(b.v) * b.v.signum() - f.viscous * b.v;
        let v_new = b.v + net / inertia * h;
        if v_new.signum() != b.v.signum() { 0.0 } else { v_new }
    };
    Body { x: b.x + v * h, v }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn deg(d: f64) -> f64 {
        d.to_radians()
    }

    pub(crate) fn test_params(n: usize) -> PlantParams {
        PlantParams {
            actuators: (0..n)
                .map(|_| ActuatorParams {
                    inertia_kgm2: 0.004,
                    coulomb_nm: Directional::symmetric(0.5),
                    stiction_nm: Directional::symmetric(0.6),
                    viscous_nms_per_rad: 0.05,
                    torque_limit_nm: 10.0,
                    backlash_rad: deg(1.0),
                    mesh_stiffness_nm_per_rad: 3000.0,
                    mesh_damping_nms_per_rad: 1.0,
                    encoder_resolution_rad: deg(0.05),
                    encoder_dead_zone_rad: deg(0.1),
                })
                .collect(),
            output: OutputParams {
                inertia_kgm2: 0.02,
                coulomb_nm: Directional::symmetric(0.5),
                stiction_nm: Directional::symmetric(0.6),
                viscous_nms_per_rad: 0.05,
                gravity_nm: 0.0,
                encoder_counts_per_rev: 1 << 17,
            },
            substep_s: 1e-4,
            friction_ripple: 0.0,
            initial_position_rad: 0.0,
        }
    }

    #[test]
    fn stays_at_rest_below_breakaway() {
        let mut p = Plant::new(test_params(1), 1);
        p.set_torque(0, 0.55);
        p.advance(0.5);
        assert_eq!(p.actuator_velocity_rad_s(0), 0.0);
    }

    #[test]
    fn a_pushed_actuator_takes_up_the_gap_then_drives_the_output() {
        let mut p = Plant::new(test_params(1), 2);
        p.set_torque(0, 3.0);
        p.advance(0.3);
        assert!(p.output_position_rad() > deg(1.0), "output moved: {}", p.output_position_rad());
        let rel = p.actuator_position_rad(0) - p.output_position_rad();
        assert!(rel >= 0.5 * deg(1.0), "actuator leads by at least half the gap: {rel}");
    }

    #[test]
    fn encoder_holds_inside_its_dead_zone() {
        let mut e = Encoder { tracked: 0.0 };
        e.update(0.04, 0.1);
        assert_eq!(e.tracked, 0.0);
        e.update(0.08, 0.1);
        assert!((e.tracked - 0.03).abs() < 1e-12);
        e.update(0.0, 0.1);
        assert!((e.tracked - 0.03).abs() < 1e-12, "reversal inside the dead zone holds");
    }

    #[test]
    fn same_seed_same_run() {
        let run = |seed| {
            let mut p = Plant::new(test_params(2), seed);
            p.set_torque(0, 2.0);
            p.set_torque(1, -1.0);
            p.advance(0.2);
            (p.output_position_rad(), p.actuator_position_rad(1))
        };
        assert_eq!(run(7), run(7));
        assert_ne!(run(7), run(8));
    }

    #[test]
    fn each_mesh_takes_up_its_own_gap() {
        let mut params = test_params(2);
        params.actuators[0].backlash_rad = deg(0.5);
        params.actuators[1].backlash_rad = deg(2.0);
        let mut p = Plant::new(params, 3);
        p.set_torque(0, 3.0);
        p.set_torque(1, 3.0);
        p.advance(0.3);
        assert!(p.output_position_rad() > deg(2.0), "output moved: {}", p.output_position_rad());
        for (i, half_gap_deg) in [(0, 0.25), (1, 1.0)] {
            let lead_deg = (p.actuator_position_rad(i) - p.output_position_rad()).to_degrees();
            // In contact: half the gap plus the mesh's deflection under at most 3 Nm (0.06 deg).
            assert!(
                lead_deg >= half_gap_deg && lead_deg < half_gap_deg + 0.1,
                "actuator {i} leads by {lead_deg} deg, half its gap is {half_gap_deg}"
            );
        }
    }

    /// The output alone (no actuator), pushed by gravity at 0 rad: `gravity_nm` = -t pushes it
    /// with +t, and t pushes it with -t.
    fn output_pushed(stiction: Directional, push_nm: f64) -> f64 {
        let mut params = test_params(0);
        params.output.coulomb_nm = Directional { pos: 0.5 * stiction.pos, neg: 0.5 * stiction.neg };
        params.output.stiction_nm = stiction;
        params.output.gravity_nm = -push_nm;
        let mut p = Plant::new(params, 4);
        p.advance(0.05);
        p.output_position_rad()
    }

    #[test]
    fn a_body_breaks_away_at_the_level_of_the_direction_it_is_pushed() {
        let s = Directional { pos: 0.6, neg: 0.9 };
        assert!(output_pushed(s, 0.7) > 0.0, "0.7 Nm beats the positive breakaway of 0.6");
        assert_eq!(output_pushed(s, -0.7), 0.0, "-0.7 Nm does not beat the negative breakaway of 0.9");
        assert!(output_pushed(s, -0.95) < 0.0, "-0.95 Nm beats it");
        assert_eq!(output_pushed(s, 0.55), 0.0, "0.55 Nm stays below the positive one");
        // And the other way round, with an actuator (through its own stiction, inside its gap).
        let mut params = test_params(1);
        params.actuators[0].coulomb_nm = Directional { pos: 0.8, neg: 0.3 };
        params.actuators[0].stiction_nm = Directional { pos: 1.0, neg: 0.4 };
        let mut p = Plant::new(params.clone(), 5);
        p.set_torque(0, 0.9);
        p.advance(0.1);
        assert_eq!(p.actuator_velocity_rad_s(0), 0.0, "+0.9 Nm stays below the positive breakaway of 1.0");
        let mut p = Plant::new(params, 5);
        let x0 = p.actuator_position_rad(0);
        p.set_torque(0, -0.5);
        p.advance(0.01);
        assert!(p.actuator_position_rad(0) < x0, "-0.5 Nm beats the negative breakaway of 0.4");
    }

    #[test]
    fn a_moving_body_feels_the_coulomb_level_of_its_direction() {
        let f = Friction {
            coulomb: Directional { pos: 0.5, neg: 1.0 },
            stiction: Directional { pos: 0.6, neg: 1.2 },
            viscous: 0.0,
        };
        let (inertia, h) = (0.01, 1e-4);
        let up = step_body(Body { x: 0.0, v: 1.0 }, 0.0, inertia, &f, h);
        let down = step_body(Body { x: 0.0, v: -1.0 }, 0.0, inertia, &f, h);
        assert!((up.v - (1.0 - 0.5 / inertia * h)).abs() < 1e-12, "{}", up.v);
        assert!((down.v - (-1.0 + 1.0 / inertia * h)).abs() < 1e-12, "{}", down.v);
        // Breaking away, the net torque is the push less the Coulomb level of its direction.
        let away = step_body(Body::default(), -1.5, inertia, &f, h);
        assert!((away.v - (-0.5 / inertia * h)).abs() < 1e-12, "{}", away.v);
        // A velocity that would cross zero stops, and stays stopped below the new direction's
        // breakaway (0.6 positive) although the push (0.55) is above the old Coulomb level.
        let stopped = step_body(Body { x: 0.0, v: -1e-6 }, 0.55, inertia, &f, h);
        assert_eq!(stopped.v, 0.0);
        assert_eq!(step_body(stopped, 0.55, inertia, &f, h).v, 0.0);
    }

    #[test]
    fn symmetric_levels_print_as_one_number() {
        assert_eq!(format!("{}", Directional::symmetric(0.5)), "0.5");
        assert_eq!(format!("{:.2}", Directional { pos: 0.55, neg: 0.45 }), "+0.55/-0.45");
    }
}
