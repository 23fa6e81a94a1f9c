//! Can one drive follow the profile? A model of `single` (one drive's PID on its own encoder,
//! the paper's baseline, and where a `degrade` ends) on the identified plant, run over the
//! longest moves of the range both ways, to choose the motion-profile acceleration the axis is
//! given (issue 14: `single` faulted with a following error on 8 of 19 family plants at
//! config/sim.toml's 1800 deg/s^2).
//!
//! The model has two bodies: the working drive's actuator, and the rest of the axis (the
//! output and every other actuator, which the output drags through their meshes), joined by the
//! working drive's mesh: its gap, its stiffness and a light damping (5 % of critical; the mesh
//! damping is not identified). Each body has its Coulomb friction by direction, its breakaway
//! torque and viscous friction; gravity acts on the rest as `-g cos(y)`. The PID is the law's
//! `single` (control.rs): P and D on the actuator's position and velocity against the profile,
//! the integral restarted at each move and held while the torque is saturated, the drive's
//! torque limit. It is integrated at a twentieth of the period.
//!
//! What it gives is the peak of `|setpoint - output|`, the following error the supervision
//! faults on.

use super::model::{Friction, PlantModel};
use crate::control::{Profile, clamp_or_nan};

/// What the model of `single` needs, output-referred and SI.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SingleLoop {
    pub kp: f64,
    pub kd: f64,
    pub ki: f64,
    pub torque_limit_nm: f64,
    pub period_s: f64,
    /// The working actuator.
    pub j_act: f64,
    pub f_act: Body,
    /// The rest of the axis.
    pub j_rest: f64,
    pub f_rest: Body,
    pub gravity_nm: f64,
    /// Half the working mesh's gap, rad.
    pub half_gap_rad: f64,
    pub k_mesh: f64,
}

/// A body's friction: Coulomb and breakaway by direction (magnitudes), viscous.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Body {
    pub coulomb_pos: f64,
    pub coulomb_neg: f64,
    pub stiction_pos: f64,
    pub stiction_neg: f64,
    pub viscous: f64,
}

fn ok(x: f64) -> f64 {
    if x.is_finite() { x.max(0.0) } else { 0.0 }
}

impl Body {
    fn of(f: &Friction) -> Self {
        let cp = ok(f.coulomb_pos_nm.value);
        let cn = ok(f.coulomb_neg_nm.value);
        Self {
            coulomb_pos: cp,
            coulomb_neg: cn,
            stiction_pos: ok(f.stiction_pos_nm.value).max(cp),
            stiction_neg: ok(f.stiction_neg_nm.value).max(cn),
            viscous: ok(f.viscous_nms_per_rad.value),
        }
    }

    fn add(self, o: Self) -> Self {
        Self {
            coulomb_pos: self.coulomb_pos + o.coulomb_pos,
            coulomb_neg: self.coulomb_neg + o.coulomb_neg,
            stiction_pos: self.stiction_pos + o.stiction_pos,
            stiction_neg: self.stiction_neg + o.stiction_neg,
            viscous: self.viscous + o.viscous,
        }
    }

    /// One step of a body of inertia `j` at velocity `v` under the applied torque `applied`
    /// (friction not included): the new velocity.
    fn step(&self, j: f64, v: f64, applied: f64, dt: f64) -> f64 {
        if v == 0.0 {
            let breakaway = if applied > 0.0 { self.stiction_pos } else { self.stiction_neg };
            if applied.abs() <= breakaway {
                return 0.0;
            }
            let fc = if applied > 0.0 { self.coulomb_pos } else { self.coulomb_neg };
            return (applied - applied.signum() * fc) / j * dt;
        }
        let fc = if v > 0.0 { self.coulomb_pos } else { self.coulomb_neg };
        let next = v + (applied - v.signum() * fc - self.viscous * v) / j * dt;
        // Friction stops a body; it never turns it around.
        if next.signum() != v.signum() { 0.0 } else { next }
    }
}

impl SingleLoop {
    /// `single` on drive 0 of the identified `model` with the gains given.
    pub fn of_model(model: &PlantModel, kp: f64, kd: f64, ki: f64, torque_limit_nm: f64, period_s: f64) -> Self {
        let act = model.actuators.first().copied().unwrap_or_default();
        let mut f_rest = Body::of(&model.output.friction);
        let mut j_rest = ok(model.output.inertia_kgm2.value);
        for a in model.actuators.iter().skip(1) {
            f_rest = f_rest.add(Body::of(&a.friction));
            j_rest += ok(a.inertia_kgm2.value);
        }
        Self {
            kp,
            kd,
            ki,
            torque_limit_nm,
            period_s,
            j_act: ok(act.inertia_kgm2.value).max(1e-5),
            f_act: Body::of(&act.friction),
            j_rest: j_rest.max(1e-5),
            f_rest,
            gravity_nm: if model.output.gravity_nm.value.is_finite() { model.output.gravity_nm.value } else { 0.0 },
            half_gap_rad: 0.5 * ok(act.backlash_rad.value),
            k_mesh: ok(act.mesh_stiffness_nm_per_rad.value),
        }
    }

    /// The peak following error (rad) of a move from `from` to `to` at rest, under the profile
    /// limits given, until 0.3 s after the profile arrived. `back_flank`: the move starts with
    /// the actuator on the flank behind it and the output on the setpoint (as after seating,
    /// which leaves each gear on its preload's flank, and a move at once), so the drive crosses
    /// its whole gap first; else on the flank that holds the output against gravity, as the
    /// single loop leaves it at rest.
    pub fn peak_following_error(&self, from: f64, to: f64, v_max: f64, a_max: f64, back_flank: bool) -> f64 {
        let t = self.period_s;
        const SUB: u32 = 20;
        let dt = t / f64::from(SUB);
        // The mesh's damping: 5 % of critical on the mode of the two bodies.
        let j_red = self.j_act * self.j_rest / (self.j_act + self.j_rest);
        let c_mesh = 2.0 * 0.05 * (self.k_mesh * j_red).sqrt();
        let mut profile = Profile::at(from);
        profile.target_rad = to;
        // At rest: the actuator on the setpoint (its integral put it there), the rest hanging
        // on its mesh against gravity. The move restarts the integral, as the law does.
        let g0 = -self.gravity_nm * from.cos();
        let hang =
            if g0 == 0.0 || self.k_mesh <= 0.0 { 0.0 } else { g0.signum() * self.half_gap_rad + g0 / self.k_mesh };
        let (mut xa, mut y) =
            if back_flank { (from - (to - from).signum() * self.half_gap_rad, from) } else { (from, from + hang) };
        let mut v = 0.0;
        let mut va = 0.0;
        let mut integral = 0.0;
        let mut peak = 0.0f64;
        let hold = (0.3 / t).ceil() as u32;
        let mut after = 0u32;
        // A bound on the cycles, whatever the limits: the range at a tenth of the speed.
        let most = (((to - from).abs() / (0.1 * v_max).max(1e-3) + 2.0 * v_max / a_max.max(1e-3)) / t) as u64 + 10_000;
        for _ in 0..most {
            profile.step(v_max, a_max, t);
            let s = profile.position_rad;
            let e = s - xa;
            let unsat = self.kp * e + self.kd * (profile.velocity_rad_s - va);
            let candidate = integral + self.ki * e * t;
            if (unsat + candidate).abs() < self.torque_limit_nm {
                integral = candidate;
            }
            let tau = clamp_or_nan(unsat + integral, -self.torque_limit_nm, self.torque_limit_nm);
            for _ in 0..SUB {
                let d = xa - y;
                let pen = if d > self.half_gap_rad {
                    d - self.half_gap_rad
                } else if d < -self.half_gap_rad {
                    d + self.half_gap_rad
                } else {
                    0.0
                };
                let mesh = if pen != 0.0 { self.k_mesh * pen + c_mesh * (va - v) } else { 0.0 };
                va = self.f_act.step(self.j_act, va, tau - mesh, dt);
                v = self.f_rest.step(self.j_rest, v, mesh - self.gravity_nm * y.cos(), dt);
                xa += va * dt;
                y += v * dt;
            }
            peak = peak.max((s - y).abs());
            if !peak.is_finite() {
                return f64::INFINITY;
            }
            if profile.done() {
                after += 1;
                if after >= hold {
                    break;
                }
            }
        }
        peak
    }

    /// The worst peak following error over the longest moves of `range` (rad), both ways, from
    /// either start (see [`SingleLoop::peak_following_error`]).
    pub fn worst_following_error(&self, range: (f64, f64), v_max: f64, a_max: f64) -> f64 {
        let mut worst = 0.0f64;
        for back in [false, true] {
            worst = worst.max(self.peak_following_error(range.0, range.1, v_max, a_max, back));
            worst = worst.max(self.peak_following_error(range.1, range.0, v_max, a_max, back));
        }
        worst
    }
}

/// The largest acceleration, of `a_max` x 0.9^k (down to a twentieth of it), at which the model
/// of `single` stays within `budget_rad` of the profile over the range both ways; with its peak
/// error. None when not even the smallest does.
pub fn single_accel(l: &SingleLoop, range: (f64, f64), v_max: f64, a_max: f64, budget_rad: f64) -> (Option<f64>, f64) {
    let mut a = a_max;
    let mut last = f64::INFINITY;
    while a >= 0.05 * a_max {
        last = l.worst_following_error(range, v_max, a);
        if last <= budget_rad {
            return (Some(a), last);
        }
        a *= 0.9;
    }
    (None, last)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tuning::model::{ActuatorModel, Estimate, OutputModel};

    fn e(v: f64) -> Estimate {
        Estimate::new(v, 0.0)
    }

    fn friction(c: f64) -> Friction {
        Friction {
            coulomb_pos_nm: e(c),
            coulomb_neg_nm: e(c),
            stiction_pos_nm: e(1.2 * c),
            stiction_neg_nm: e(1.2 * c),
            viscous_nms_per_rad: e(0.05),
        }
    }

    /// Four drives on a heavy output with gravity (like family plant 1).
    fn heavy() -> PlantModel {
        let a = ActuatorModel {
            inertia_kgm2: e(0.004),
            friction: friction(0.9),
            backlash_rad: e(1.7f64.to_radians()),
            mesh_stiffness_nm_per_rad: e(2800.0),
            encoder_dead_zone_rad: e(0.002),
        };
        PlantModel {
            actuators: vec![a; 4],
            output: OutputModel { inertia_kgm2: e(0.055), friction: friction(1.0), gravity_nm: e(1.1) },
        }
    }

    #[test]
    fn a_gentler_profile_or_a_stiffer_loop_follows_closer_and_the_search_stays_in_its_budget() {
        let m = heavy();
        let range = (-5f64.to_radians(), 95f64.to_radians());
        let (v, a) = (180f64.to_radians(), 1800f64.to_radians());
        let shared = SingleLoop::of_model(&m, 150.0, 1.5, 500.0, 10.0, 1e-3);
        let fast = shared.worst_following_error(range, v, a);
        let slow = shared.worst_following_error(range, v, 0.5 * a);
        assert!(fast.is_finite() && slow < fast, "1800 deg/s^2: {fast} rad, 900: {slow} rad");
        // At least half the gap and the holding torque's error are always there.
        assert!(slow > 0.5 * 1.7f64.to_radians());
        let stiff = SingleLoop::of_model(&m, 450.0, 2.6, 1500.0, 10.0, 1e-3);
        assert!(stiff.worst_following_error(range, v, a) < fast);
        let budget = 0.8 * fast;
        let (found, peak) = single_accel(&shared, range, v, a, budget);
        let found = found.expect("a gentler profile within the budget");
        assert!(found < a && peak <= budget);
    }
}
