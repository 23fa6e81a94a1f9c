//! The law's gains and eps chosen from the identified plant model (issue 14).
//!
//! [`tune`] is pure: the model, the period, the torque limits, the drive count and the output
//! encoder's resolution of the config go in; every `[control]` value the law uses and one eps
//! per drive come out, in the config's units, with a note per choice saying why. The rules are
//! frequency rules, the same for every plant, so that nothing is fitted to one:
//!
//! - **The mesh mode bounds the loops.** With torque on the actuators and the position read on
//!   the output, the first flexible mode of the gear train, `w_r = sqrt(k (1/J_act + 1/J_out))`
//!   (k the meshes' stiffness together, J_act the actuators' inertia together), is out of phase
//!   with the output above it: the loop on the output encoder crosses over at `w_r / 5` at
//!   most, and at `0.2 / T` at most for the period T (its delay). Its stiffness is `J w_c^2` on
//!   the axis inertia J, its damping `J w_c` (a damping ratio of 0.5), its integral zero at
//!   `w_c / 2.7`.
//! - **The actuator loops** (kp, kd on their own encoders) track the move: 16.5 Hz on each
//!   drive's share of the inertia (the loop is collocated, so the mesh mode does not bound it), damping ratio 0.52 (config/sim.toml's 150
//!   and 1.5 on the default plant), never above the config's kp and kd: the actuator encoders'
//!   step and dead zone (not in the model) make a stiffer, more damped loop on them noisier,
//!   not better (kd 2.4 instead of 1.5 on a heavy plant hunted at 6-18 counts). `single` keeps the paper's PI: its integral zero stays at
//!   3.3 rad/s.
//! - **eps** puts each drive past half its gap, by the mesh's deflection and the actuator
//!   loop's error at its preload torque. The preload must hold the two flanks in contact while
//!   delta carries the axis through its breakaway torque and gravity, so each side's preload is
//!   0.6 x (breakaway + gravity) plus what the actuator encoder's dead zone hides (kp x half of
//!   it), capped at 35 % of the weakest drive's limit.
//! - **Feed-forward** ([`crate::control::Assist`]): the axis inertia and viscous friction on the
//!   profile, half the Coulomb friction by direction, gravity at the setpoint, the share of the
//!   breakaway torque above the Coulomb level given back at each breakaway, and an integral band
//!   of one output count.

use std::collections::BTreeMap;

use super::model::{Friction, PlantModel};
use crate::config::Config;

/// What [`tune`] chose: `[control]` keys (exactly as the config's `[control]` section names
/// them, in its units), eps per drive in degrees (config order), and one line per choice.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Tuned {
    pub control: BTreeMap<String, f64>,
    /// `[axis]` keys: the motion-profile limits (`accel_limit_deg_s2`) where the config's are
    /// more than one drive can follow (see [`super::follow`]); empty when they are kept.
    pub axis: BTreeMap<String, f64>,
    pub eps_deg: Vec<f64>,
    pub notes: Vec<String>,
}

/// The share of the axis Coulomb friction fed forward. The whole of it, turned toward the
/// target at every crossing, hunted (3.5 counts on the default plant, 11 on a heavy 4-drive
/// one); half carries the move and leaves the rest to the loop.
const FRICTION_FF_SHARE: f64 = 0.5;

/// The breakaway ramp, per second, as a multiple of the axis breakaway torque (10: 100 ms to
/// reach it). Twice that ran the default plant to a p95 of 158 ms instead of 100.
const BREAKAWAY_RAMP_PER_S: f64 = 5.0;

/// The largest share of the breakaway torque given back at a breakaway.
const MAX_GIVE_BACK: f64 = 0.5;

/// Damping ratio of the actuator loops (config/sim.toml's kd 1.5 on kp 150 on the default
/// plant).
const ACTUATOR_DAMPING: f64 = 0.52;
/// Bandwidth of the actuator loops, rad/s (config/sim.toml's kp 150 on the default plant).
const ACTUATOR_BANDWIDTH_RAD_S: f64 = 103.5;
/// The `single` integral zero, rad/s (config/sim.toml's ki 500 on kp 150).
const SINGLE_INTEGRAL_ZERO_RAD_S: f64 = 500.0 / 150.0;

fn finite_or(x: f64, fallback: f64) -> f64 {
    if x.is_finite() { x } else { fallback }
}

/// Breakaway and Coulomb levels of a body, the larger direction (a cautious level for gains).
fn levels(f: &Friction) -> (f64, f64) {
    let fc = finite_or(f.coulomb_pos_nm.value.max(f.coulomb_neg_nm.value), 0.0).max(0.0);
    let fs = finite_or(f.stiction_pos_nm.value.max(f.stiction_neg_nm.value), fc).max(fc);
    (fs, fc)
}

/// Eps per drive and every `[control]` gain of the law, from `model` and `cfg`.
pub fn tune(model: &PlantModel, cfg: &Config) -> Tuned {
    let mut t = Tuned::default();
    let n = cfg.axis.drives.len().max(1);
    let nf = n as f64;
    let period_s = cfg.daemon.period_ns as f64 * 1e-9;
    let count_rad = cfg.output_count_rad();
    let act = |i: usize| model.actuators.get(i).copied().unwrap_or_default();
    let tau_min = cfg.axis.drives.iter().map(|d| d.torque_limit_nm).fold(f64::INFINITY, f64::min);
    let tau_min = if tau_min.is_finite() && tau_min > 0.0 { tau_min } else { 10.0 };

    // Inertia and stiffness of the gear train.
    let j_out = finite_or(model.output.inertia_kgm2.value, 0.0).max(0.0);
    let j_act: f64 = (0..n).map(|i| finite_or(act(i).inertia_kgm2.value, 0.0).max(0.0)).sum();
    let j = (j_out + j_act).max(1e-6);
    let k_mesh: f64 = (0..n).map(|i| finite_or(act(i).mesh_stiffness_nm_per_rad.value, 0.0).max(0.0)).sum();
    let w_r = if k_mesh > 0.0 && j_act > 0.0 && j_out > 0.0 {
        (k_mesh * (1.0 / j_act + 1.0 / j_out)).sqrt()
    } else {
        f64::INFINITY
    };

    // Friction and gravity of the axis (every member moves with the output).
    let mut fs_axis = 0.0;
    let mut excess = 0.0;
    let mut viscous = finite_or(model.output.friction.viscous_nms_per_rad.value, 0.0).max(0.0);
    let mut fc_pos = 0.0;
    let mut fc_neg = 0.0;
    let mut add = |f: &Friction| {
        let (fs, fc) = levels(f);
        fs_axis += fs;
        fc_pos += finite_or(f.coulomb_pos_nm.value, fc).max(0.0);
        fc_neg += finite_or(f.coulomb_neg_nm.value, fc).max(0.0);
        let ex_pos = f.stiction_pos_nm.value - f.coulomb_pos_nm.value;
        let ex_neg = f.stiction_neg_nm.value - f.coulomb_neg_nm.value;
        excess += finite_or(0.5 * (ex_pos + ex_neg), fs - fc).max(0.0);
    };
    add(&model.output.friction);
    for i in 0..n {
        let a = act(i);
        add(&a.friction);
        viscous += finite_or(a.friction.viscous_nms_per_rad.value, 0.0).max(0.0);
    }
    let gravity = finite_or(model.output.gravity_nm.value, 0.0);

    // Actuator loops.
    let j_share = j / nf;
    let w_a = ACTUATOR_BANDWIDTH_RAD_S;
    // The config's kp and kd are ceilings: the actuator encoders' step (not identified) turns
    // every count into a velocity spike that kd multiplies, and their dead zone into a
    // reference error that kp does; a heavier axis does not make them quieter.
    //
    // Nor below a quarter of the config's: an identified inertia that far under what the
    // config was set up for is more likely a failed experiment than the plant (one came out
    // at 2 % of the truth), and a loop that soft cannot follow the profile.
    let kp = (j_share * w_a * w_a).clamp(0.25 * cfg.control.kp_nm_per_rad, cfg.control.kp_nm_per_rad);
    let kd = (2.0 * ACTUATOR_DAMPING * (kp * j_share).sqrt()).min(cfg.control.kd_nms_per_rad);
    t.notes.push(format!(
        "axis inertia {j:.4} kg m^2 (output {j_out:.4}), mesh mode {w_r:.0} rad/s: actuator loops at {w_a:.0} rad/s, \
         kp {kp:.1} Nm/rad, kd {kd:.3} Nm s/rad"
    ));

    // The loop on the output encoder.
    let w_c = (0.2 * w_r).min(0.2 / period_s);
    let k_out = j * w_c * w_c;
    let d_out = j * w_c;
    // Delta's gains are the axis torque per output error as on two drives: n kp (2 / n) = 2 kp.
    let delta_kp = k_out / (2.0 * kp);
    let delta_kd_s = d_out / (2.0 * kp);
    let alpha = delta_kp * w_c / 2.7;
    t.notes.push(format!(
        "output loop at {w_c:.0} rad/s (mesh mode / 5, at most 0.2 / period): stiffness {k_out:.0} Nm/rad, \
         damping {d_out:.2} Nm s/rad, integral zero {:.0} rad/s",
        w_c / 2.7
    ));

    // Preload and eps.
    let load = fs_axis + gravity.abs();
    let dz_max = (0..n).map(|i| finite_or(act(i).encoder_dead_zone_rad.value, 0.0).max(0.0)).fold(0.0, f64::max);
    let preload = (0.6 * load + kp * 0.5 * dz_max).min(0.35 * tau_min);
    let signs: Vec<f64> = cfg
        .axis
        .drives
        .iter()
        .enumerate()
        .map(|(i, d)| {
            if d.eps_rad != 0.0 {
                d.eps_rad.signum()
            } else if i % 2 == 0 {
                1.0
            } else {
                -1.0
            }
        })
        .collect();
    let n_pos = signs.iter().filter(|s| **s > 0.0).count().max(1) as f64;
    let n_neg = signs.iter().filter(|s| **s < 0.0).count().max(1) as f64;
    for (i, s) in signs.iter().enumerate() {
        let a = act(i);
        let side = if *s > 0.0 { n_pos } else { n_neg };
        let p_i = preload * n_pos.max(n_neg) / side;
        let half_gap = 0.5 * finite_or(a.backlash_rad.upper(1.0), 0.0).max(0.0);
        let k = finite_or(a.mesh_stiffness_nm_per_rad.value, 0.0);
        let deflection = if k > 0.0 { p_i / k } else { 0.0 };
        let eps = half_gap + deflection + p_i / kp;
        t.eps_deg.push(s * eps.to_degrees());
    }
    t.notes.push(format!(
        "preload {preload:.2} Nm a side (breakaway {fs_axis:.2} Nm + gravity {:.2} Nm); eps {:?} deg",
        gravity.abs(),
        t.eps_deg.iter().map(|e| (e * 1000.0).round() / 1000.0).collect::<Vec<_>>()
    ));

    // Delta must reach the breakaway and gravity with room, within what the drives give.
    let total_tau: f64 = cfg.axis.drives.iter().map(|d| d.torque_limit_nm).sum();
    let delta_limit = (2.0 * load / (nf * kp)).max(1f64.to_radians()).min(0.8 * total_tau / (nf * kp));

    let c = &mut t.control;
    let mut set = |k: &str, v: f64| {
        c.insert(k.to_string(), v);
    };
    set("kp_nm_per_rad", kp);
    set("kd_nms_per_rad", kd);
    set("ki_single_nm_per_rad_s", kp * SINGLE_INTEGRAL_ZERO_RAD_S);
    set("velocity_filter_hz", cfg.control.velocity_filter_hz);
    set("alpha_per_s", alpha);
    set("delta_limit_deg", delta_limit.to_degrees());
    set("delta_kp", delta_kp);
    set("delta_kd_s", delta_kd_s);
    set("inertia_ff_kgm2", j);
    set("viscous_ff_nms_per_rad", viscous);
    set("gravity_ff_nm", gravity);
    set("friction_ff_pos_nm", FRICTION_FF_SHARE * fc_pos);
    set("friction_ff_neg_nm", FRICTION_FF_SHARE * fc_neg);
    // At most half: breakaway at twice the Coulomb level is beyond any plant measured here (the
    // family draws at most 1.3 times), and giving all of it back would stall every slip.
    set("breakaway_give_back", if fs_axis > 0.0 { (excess / fs_axis).clamp(0.0, MAX_GIVE_BACK) } else { 0.0 });
    set("integral_band_counts", 1.0);
    set("breakaway_ramp_nm_per_s", BREAKAWAY_RAMP_PER_S * fs_axis);
    single_and_profile(&mut t, model, cfg, kp, kd);
    t.notes.push(format!(
        "feed-forward: inertia {j:.4} kg m^2, viscous {viscous:.3} Nm s/rad, gravity {gravity:.2} Nm; \
         breakaway excess {excess:.3} Nm given back at each breakaway; integral band 1 count ({:.2e} rad)",
        count_rad
    ));
    t
}

/// The share of the following-error limit the model of `single` may use: the model left out
/// the encoders and the friction ripple; on family plants 1 and 14 it put the peak within
/// 0.1-0.3 deg of what the emulator's supervision faulted on or passed.
const FOLLOW_BUDGET: f64 = 0.8;

/// `single` with the tuned gains, and the profile the axis is given: one drive carries the
/// whole axis in `single` (the paper's baseline, and where a `degrade` ends), so the profile
/// must be one it can follow. In order, the first the model of `single` (`tuning::follow`)
/// keeps within [`FOLLOW_BUDGET`] of the following-error limit over the longest moves of the
/// range: the shared gains at the config's acceleration (nothing changes); `single`'s own
/// stiffer gains (the actuator loop's rule on the whole inertia, at most the drives' kp
/// together, kd at the same damping ratio, the paper's integral zero) at the config's
/// acceleration; those gains at the largest acceleration of the config's x 0.9^k that it
/// follows, for every mode (one profile for the baseline and the tandem law).
fn single_and_profile(t: &mut Tuned, model: &PlantModel, cfg: &Config, kp: f64, kd: f64) {
    use super::follow::{SingleLoop, single_accel};
    let period_s = cfg.daemon.period_ns as f64 * 1e-9;
    let tau = cfg.axis.drives.first().map_or(10.0, |d| d.torque_limit_nm);
    let budget = FOLLOW_BUDGET * cfg.supervision.following_error_limit_rad;
    let range = (cfg.axis.position_min_rad, cfg.axis.position_max_rad);
    let (v_max, a_cfg) = (cfg.axis.velocity_limit_rad_s, cfg.axis.accel_limit_rad_s2);
    let limit_deg = cfg.supervision.following_error_limit_rad.to_degrees();
    let shared = SingleLoop::of_model(model, kp, kd, kp * SINGLE_INTEGRAL_ZERO_RAD_S, tau, period_s);
    let e_shared = shared.worst_following_error(range, v_max, a_cfg);
    if e_shared <= budget {
        t.notes.push(format!(
            "single: the shared kp and kd follow the profile ({:.2} deg peak following error in the model, limit {limit_deg:.1})",
            e_shared.to_degrees()
        ));
        return;
    }
    let n = cfg.axis.drives.len().max(1) as f64;
    let j = (finite_or(model.output.inertia_kgm2.value, 0.0).max(0.0)
        + model.actuators.iter().map(|a| finite_or(a.inertia_kgm2.value, 0.0).max(0.0)).sum::<f64>())
    .max(1e-6);
    let kp_s = (j * ACTUATOR_BANDWIDTH_RAD_S * ACTUATOR_BANDWIDTH_RAD_S).clamp(kp, n * kp);
    let kd_s = kd * (kp_s / kp).sqrt();
    let ki_s = kp_s * SINGLE_INTEGRAL_ZERO_RAD_S;
    let own = SingleLoop::of_model(model, kp_s, kd_s, ki_s, tau, period_s);
    let (accel, e_own) = single_accel(&own, range, v_max, a_cfg, budget);
    t.control.insert("single_kp_nm_per_rad".to_string(), kp_s);
    t.control.insert("single_kd_nms_per_rad".to_string(), kd_s);
    t.control.insert("ki_single_nm_per_rad_s".to_string(), ki_s);
    let a = accel.unwrap_or(0.05 * a_cfg);
    if a < a_cfg {
        t.axis.insert("accel_limit_deg_s2".to_string(), a.to_degrees());
    }
    t.notes.push(format!(
        "single: the shared kp {kp:.0} peaks at {:.2} deg of following error in the model (limit {limit_deg:.1}); \
         its own kp {kp_s:.0}, kd {kd_s:.2}, ki {ki_s:.0} at {:.0} deg/s^2 for every mode (config {:.0}): {:.2} deg{}",
        e_shared.to_degrees(),
        a.to_degrees(),
        a_cfg.to_degrees(),
        e_own.to_degrees(),
        if accel.is_none() { " - still over the budget: one drive cannot follow this axis" } else { "" }
    ));
}

/// `cfg` with `tuned` applied: its `[control]` values and each drive's `eps_deg` written into
/// the config's text, which is parsed again (so the result is checked like any config).
pub fn apply(cfg: &Config, tuned: &Tuned) -> Result<Config, String> {
    let mut doc: toml::Table = toml::from_str(&cfg.text).map_err(|e| format!("{}: {}", cfg.source, e.message()))?;
    let control = doc
        .get_mut("control")
        .and_then(|s| s.as_table_mut())
        .ok_or_else(|| format!("{}: no [control] section", cfg.source))?;
    for (k, v) in &tuned.control {
        control.insert(k.clone(), toml::Value::Float(*v));
    }
    if !tuned.axis.is_empty() {
        let axis = doc
            .get_mut("axis")
            .and_then(|s| s.as_table_mut())
            .ok_or_else(|| format!("{}: no [axis] section", cfg.source))?;
        for (k, v) in &tuned.axis {
            axis.insert(k.clone(), toml::Value::Float(*v));
        }
    }
    if !tuned.eps_deg.is_empty() {
        let drives = doc
            .get_mut("axis")
            .and_then(|a| a.get_mut("drives"))
            .and_then(|d| d.as_array_mut())
            .ok_or_else(|| format!("{}: no [[axis.drives]]", cfg.source))?;
        if drives.len() != tuned.eps_deg.len() {
            return Err(format!("{}: {} drives, {} tuned eps", cfg.source, drives.len(), tuned.eps_deg.len()));
        }
        for (d, e) in drives.iter_mut().zip(&tuned.eps_deg) {
            if let Some(t) = d.as_table_mut() {
                t.insert("eps_deg".to_string(), toml::Value::Float(*e));
            }
        }
    }
    let text = toml::to_string(&doc).map_err(|e| format!("{}: {e}", cfg.source))?;
    Config::from_toml(&cfg.source, &text).map_err(|e| e.0)
}
