//! A seeded family of plants (issue 14 item 4): plants the project has not tuned for, to judge
//! identification and tuning on.
//!
//! [`truth`] draws every parameter of one plant from its seed; [`draw`] writes it as a whole
//! tandemd config file (the sections of `config/sim.toml`). The same seed always gives the same
//! plant, bit for bit, on any machine ([`SplitMix64`], no float functions but `+ - × ÷`,
//! `powf` for the log-uniform stiffness, and rounding). Values are rounded to the decimals the
//! file shows before they are used, so the [`Truth`] is exactly what the emulator runs.
//!
//! The ranges ([`RANGES`]), per plant:
//!
//! | what | drawn | range |
//! |---|---|---|
//! | drives | uniform integer | 2-4 |
//! | backlash | nominal gap uniform, then each mesh uniform within ±50 % of it, kept inside the range | 0.5-3° per mesh |
//! | Coulomb friction | uniform, each body (every actuator and the output) its own | 3-12 % of one drive's torque limit |
//! | stiction | Coulomb × a uniform factor, each body its own | 10-30 % above Coulomb |
//! | direction asymmetry | uniform `a`, each body its own, the same for its Coulomb and stiction (positive `× (1 + a)`, negative `× (1 − a)`) | ±20 % |
//! | mesh stiffness | log-uniform factor of the default, the same for every mesh | ×0.1-×1 |
//! | output inertia | uniform factor of the default | ×1-×5 |
//! | gravity | uniform | 0-25 % of one drive's torque limit |
//! | actuator encoder | resolution uniform, each drive its own, then rounded to whole counts per motor revolution | 0.03-0.1° output-referred |
//! | actuator encoder dead zone | uniform, each drive its own | 0.05-0.25° |
//!
//! Everything else is `config/sim.toml`'s: gear 20:1, the drives' torque limit (10 Nm at the
//! output), actuator inertia, viscous friction, mesh damping, friction ripple, the output
//! encoder, `[control]` (the untuned starting point a user has), `[supervision]` (but for the
//! encoder mismatch limit, widened where this plant's gaps and mesh deflection need it).
//!
//! The drives' eps are opposed and sum to zero, each above half the largest gap: with
//! `a` = 0.75 × the largest gap (rounded up to 0.01°), 2 drives get `+a, −a`, 3 drives
//! `+2a, −a, −a` (the one positive drive preloads against the other two together) and 4
//! drives `+a, −a, +a, −a`.

use std::fmt::Write;

use serde::{Deserialize, Serialize};
use tandem_drivers::rng::SplitMix64;

/// The embedded default config: the sections the family copies.
const SIM_TOML: &str = include_str!("../../config/sim.toml");

/// One drive's torque limit at the output, Nm (config/sim.toml: 0.25 Nm × 2000 ‰ × 20).
const TORQUE_LIMIT_NM: f64 = 10.0;
const GEAR_RATIO: f64 = 20.0;
const RATED_TORQUE_NM: f64 = 0.25;
const MAX_TORQUE_PERMILLE: u16 = 2000;
/// config/sim.toml's mechanics the family keeps.
const ACTUATOR_INERTIA_KGM2: f64 = 0.004;
const VISCOUS_NMS_PER_RAD: f64 = 0.05;
const MESH_DAMPING_NMS_PER_RAD: f64 = 1.0;
const DEFAULT_MESH_STIFFNESS_NM_PER_RAD: f64 = 3000.0;
const DEFAULT_OUTPUT_INERTIA_KGM2: f64 = 0.02;
const FRICTION_RIPPLE: f64 = 0.1;
const INITIAL_POSITION_DEG: f64 = 10.0;
/// Node ids of the drives (the first two are config/sim.toml's).
const DRIVE_NODE_IDS: [u8; 4] = [1, 2, 3, 4];
/// The eps magnitude unit, as a fraction of the largest gap.
const EPS_OF_LARGEST_GAP: f64 = 0.75;

/// The ranges the family draws from (issue 14 item 4), `(low, high)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Ranges {
    pub drives: (usize, usize),
    pub backlash_deg: (f64, f64),
    /// Relative spread of each mesh's gap around the plant's nominal gap.
    pub backlash_spread: f64,
    /// Fraction of one drive's torque limit.
    pub coulomb_of_limit: (f64, f64),
    /// Stiction over Coulomb.
    pub stiction_over_coulomb: (f64, f64),
    /// Largest direction asymmetry `|a|`.
    pub asymmetry: f64,
    /// Factor of the default mesh stiffness (drawn log-uniform).
    pub mesh_stiffness_factor: (f64, f64),
    /// Factor of the default output inertia.
    pub output_inertia_factor: (f64, f64),
    /// Fraction of one drive's torque limit.
    pub gravity_of_limit: (f64, f64),
    /// Output-referred resolution, before rounding to whole counts.
    pub encoder_resolution_deg: (f64, f64),
    pub encoder_dead_zone_deg: (f64, f64),
}

pub const RANGES: Ranges = Ranges {
    drives: (2, 4),
    backlash_deg: (0.5, 3.0),
    backlash_spread: 0.5,
    coulomb_of_limit: (0.03, 0.12),
    stiction_over_coulomb: (1.1, 1.3),
    asymmetry: 0.2,
    mesh_stiffness_factor: (0.1, 1.0),
    output_inertia_factor: (1.0, 5.0),
    gravity_of_limit: (0.0, 0.25),
    encoder_resolution_deg: (0.03, 0.1),
    encoder_dead_zone_deg: (0.05, 0.25),
};

/// One body's friction, output-referred. The `_pos`/`_neg` levels are what the emulator uses
/// (computed as `[plant]` parsing computes them from the mean and the asymmetry).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct FrictionTruth {
    /// Mean Coulomb level, Nm (the config's `coulomb_nm`).
    pub coulomb_nm: f64,
    /// Mean breakaway torque, Nm (the config's `stiction_nm`).
    pub stiction_nm: f64,
    /// Direction asymmetry of both (the config's `coulomb_asymmetry` and `stiction_asymmetry`).
    pub asymmetry: f64,
    pub coulomb_pos_nm: f64,
    pub coulomb_neg_nm: f64,
    pub stiction_pos_nm: f64,
    pub stiction_neg_nm: f64,
    pub viscous_nms_per_rad: f64,
}

impl FrictionTruth {
    fn new(coulomb_nm: f64, stiction_nm: f64, asymmetry: f64) -> Self {
        let coulomb_pos_nm = coulomb_nm * (1.0 + asymmetry);
        let coulomb_neg_nm = coulomb_nm * (1.0 - asymmetry);
        Self {
            coulomb_nm,
            stiction_nm,
            asymmetry,
            coulomb_pos_nm,
            coulomb_neg_nm,
            stiction_pos_nm: (stiction_nm * (1.0 + asymmetry)).max(coulomb_pos_nm),
            stiction_neg_nm: (stiction_nm * (1.0 - asymmetry)).max(coulomb_neg_nm),
            viscous_nms_per_rad: VISCOUS_NMS_PER_RAD,
        }
    }
}

/// One drive and its actuator, output-referred.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DriveTruth {
    pub node_id: u8,
    /// The config's starting eps (not identified: chosen from the gaps).
    pub eps_deg: f64,
    pub gear_ratio: f64,
    pub torque_limit_nm: f64,
    /// Total gap of this mesh at the output.
    pub backlash_deg: f64,
    /// The resolution drawn, before rounding to whole counts.
    pub encoder_resolution_drawn_deg: f64,
    pub encoder_counts_per_rev: u32,
    /// The resolution the emulator has: 360° / (counts × gear).
    pub encoder_resolution_deg: f64,
    pub encoder_dead_zone_deg: f64,
    pub inertia_kgm2: f64,
    pub mesh_stiffness_nm_per_rad: f64,
    pub mesh_damping_nms_per_rad: f64,
    pub friction: FrictionTruth,
}

/// Every drawn parameter of one plant (for comparison tables and tests; identification and
/// tuning must not read it).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Truth {
    pub seed: u64,
    /// The plant's nominal gap; each mesh's is in [`DriveTruth::backlash_deg`].
    pub nominal_backlash_deg: f64,
    pub mesh_stiffness_factor: f64,
    pub output_inertia_factor: f64,
    pub output_inertia_kgm2: f64,
    /// Gravity torque at output angle 0, varying as cos(angle).
    pub gravity_nm: f64,
    pub output_friction: FrictionTruth,
    pub output_counts_per_rev: u32,
    /// `[supervision] encoder_mismatch_limit_deg` of the generated file.
    pub encoder_mismatch_limit_deg: f64,
    pub drives: Vec<DriveTruth>,
}

/// `x` rounded to `decimals` places (the value the file shows, read back exactly).
fn round_to(x: f64, decimals: i32) -> f64 {
    let scale = 10f64.powi(decimals);
    (x * scale).round() / scale
}

fn uniform(rng: &mut SplitMix64, (lo, hi): (f64, f64)) -> f64 {
    lo + (hi - lo) * rng.next_f64()
}

fn draw_friction(rng: &mut SplitMix64) -> FrictionTruth {
    let coulomb = round_to(uniform(rng, RANGES.coulomb_of_limit) * TORQUE_LIMIT_NM, 4);
    let stiction = round_to(coulomb * uniform(rng, RANGES.stiction_over_coulomb), 4);
    let asymmetry = round_to(uniform(rng, (-RANGES.asymmetry, RANGES.asymmetry)), 3);
    FrictionTruth::new(coulomb, stiction, asymmetry)
}

/// The eps of `n` drives, from the largest gap (see the module docs).
fn eps_deg(n: usize, largest_gap_deg: f64) -> Vec<f64> {
    let a = (EPS_OF_LARGEST_GAP * largest_gap_deg * 100.0).ceil() / 100.0;
    match n {
        3 => vec![2.0 * a, -a, -a],
        _ => (0..n).map(|i| if i % 2 == 0 { a } else { -a }).collect(),
    }
}

/// Draw plant `seed`.
pub fn truth(seed: u64) -> Truth {
    let mut rng = SplitMix64::new(seed);
    let (lo, hi) = RANGES.drives;
    let n = (lo + (rng.next_u64() % (hi - lo + 1) as u64) as usize).min(DRIVE_NODE_IDS.len());
    let (g_lo, g_hi) = RANGES.backlash_deg;
    let nominal = round_to(uniform(&mut rng, RANGES.backlash_deg), 4);
    let spread = RANGES.backlash_spread;
    let mesh_stiffness_factor = {
        let (k_lo, k_hi) = RANGES.mesh_stiffness_factor;
        let u = rng.next_f64();
        round_to(k_lo * (k_hi / k_lo).powf(u), 3)
    };
    let mesh_stiffness_nm_per_rad = round_to(DEFAULT_MESH_STIFFNESS_NM_PER_RAD * mesh_stiffness_factor, 1);
    let output_inertia_factor = round_to(uniform(&mut rng, RANGES.output_inertia_factor), 3);
    let gravity_nm = round_to(uniform(&mut rng, RANGES.gravity_of_limit) * TORQUE_LIMIT_NM, 4);
    let output_friction = draw_friction(&mut rng);
    let mut drives: Vec<DriveTruth> = (0..n)
        .map(|i| {
            // Within ±spread of the nominal gap and inside the range, uniform.
            let low = (1.0 - spread).max(g_lo / nominal);
            let high = (1.0 + spread).min(g_hi / nominal);
            let backlash_deg = round_to(nominal * uniform(&mut rng, (low, high)), 4).clamp(g_lo, g_hi);
            let drawn = round_to(uniform(&mut rng, RANGES.encoder_resolution_deg), 4);
            let counts = (360.0 / (drawn * GEAR_RATIO)).round().max(1.0) as u32;
            let encoder_dead_zone_deg = round_to(uniform(&mut rng, RANGES.encoder_dead_zone_deg), 4);
            DriveTruth {
                node_id: DRIVE_NODE_IDS[i],
                eps_deg: 0.0,
                gear_ratio: GEAR_RATIO,
                torque_limit_nm: RATED_TORQUE_NM * f64::from(MAX_TORQUE_PERMILLE) / 1000.0 * GEAR_RATIO,
                backlash_deg,
                encoder_resolution_drawn_deg: drawn,
                encoder_counts_per_rev: counts,
                encoder_resolution_deg: 360.0 / (f64::from(counts) * GEAR_RATIO),
                encoder_dead_zone_deg,
                inertia_kgm2: ACTUATOR_INERTIA_KGM2,
                mesh_stiffness_nm_per_rad,
                mesh_damping_nms_per_rad: MESH_DAMPING_NMS_PER_RAD,
                friction: draw_friction(&mut rng),
            }
        })
        .collect();
    let largest_gap = drives.iter().map(|d| d.backlash_deg).fold(0.0, f64::max);
    for (d, e) in drives.iter_mut().zip(eps_deg(n, largest_gap)) {
        d.eps_deg = e;
    }
    let sim = SimDefaults::read();
    let encoder_mismatch_limit_deg = mismatch_limit_deg(&drives, sim.encoder_mismatch_limit_deg);
    Truth {
        seed,
        nominal_backlash_deg: nominal,
        mesh_stiffness_factor,
        output_inertia_factor,
        output_inertia_kgm2: round_to(DEFAULT_OUTPUT_INERTIA_KGM2 * output_inertia_factor, 6),
        gravity_nm,
        output_friction,
        output_counts_per_rev: sim.output_counts_per_rev,
        encoder_mismatch_limit_deg,
        drives,
    }
}

/// The encoder mismatch limit: config/sim.toml's, or 1.5 × the largest honest disagreement
/// between a carrying actuator and the output (half its gap, its mesh's deflection at the
/// drive's torque limit, half its dead zone and one encoder step) where that is more, rounded
/// up to 0.1°.
fn mismatch_limit_deg(drives: &[DriveTruth], sim_limit_deg: f64) -> f64 {
    let worst = drives
        .iter()
        .map(|d| {
            0.5 * d.backlash_deg
                + (d.torque_limit_nm / d.mesh_stiffness_nm_per_rad).to_degrees()
                + 0.5 * d.encoder_dead_zone_deg
                + d.encoder_resolution_deg
        })
        .fold(0.0, f64::max);
    sim_limit_deg.max((1.5 * worst * 10.0).ceil() / 10.0)
}

/// What the family takes from config/sim.toml by value.
struct SimDefaults {
    output_counts_per_rev: u32,
    output_node_id: u8,
    zero_counts: u32,
    encoder_mismatch_limit_deg: f64,
}

impl SimDefaults {
    fn read() -> Self {
        let table: toml::Table = toml::from_str(SIM_TOML).unwrap_or_default();
        let get = |path: &[&str]| -> Option<toml::Value> {
            let mut v = toml::Value::Table(table.clone());
            for key in path {
                v = v.get(key)?.clone();
            }
            Some(v)
        };
        let int = |path: &[&str], default: i64| get(path).and_then(|v| v.as_integer()).unwrap_or(default);
        Self {
            output_counts_per_rev: u32::try_from(int(&["axis", "output_encoder", "counts_per_rev"], 131_072))
                .unwrap_or(131_072),
            output_node_id: u8::try_from(int(&["axis", "output_encoder", "node_id"], 10)).unwrap_or(10),
            zero_counts: u32::try_from(int(&["axis", "output_encoder", "zero_counts"], 120_000)).unwrap_or(120_000),
            encoder_mismatch_limit_deg: get(&["supervision", "encoder_mismatch_limit_deg"])
                .and_then(|v| v.as_float())
                .unwrap_or(3.0),
        }
    }
}

/// The text of `[header]` in config/sim.toml, from its header line to the next header.
fn sim_section(header: &str) -> String {
    let mut out = String::new();
    let mut inside = false;
    for line in SIM_TOML.lines() {
        let trimmed = line.trim_start();
        if trimmed.starts_with('[') {
            if inside {
                break;
            }
            inside = trimmed.split('#').next().map(str::trim) == Some(header);
        }
        if inside {
            out.push_str(line);
            out.push('\n');
        }
    }
    // Blank lines and comments before the next header belong to that section, not this one.
    let mut lines: Vec<&str> = out.lines().collect();
    while lines.last().is_some_and(|l| l.trim().is_empty() || l.trim_start().starts_with('#')) {
        lines.pop();
    }
    lines.iter().map(|l| format!("{l}\n")).collect()
}

/// `section` with the line of `key` replaced by `key = value` (added if absent).
fn set_key(section: &str, key: &str, value: &str) -> String {
    let mut out = String::new();
    let mut found = false;
    for line in section.lines() {
        let is_key = line.trim_start().strip_prefix(key).is_some_and(|rest| rest.trim_start().starts_with('='));
        if is_key {
            found = true;
            let _ = writeln!(out, "{key} = {value}");
        } else {
            out.push_str(line);
            out.push('\n');
        }
    }
    if !found {
        let _ = writeln!(out, "{key} = {value}");
    }
    out
}

/// A float as TOML (always with a decimal point).
fn f(x: f64) -> String {
    let s = format!("{x}");
    if s.contains('.') || s.contains('e') || s.contains("inf") || s.contains("NaN") { s } else { format!("{s}.0") }
}

fn list(xs: impl Iterator<Item = f64>, sep: &str) -> String {
    xs.map(f).collect::<Vec<_>>().join(sep)
}

impl Truth {
    /// The whole tandemd config file of this plant.
    pub fn config_toml(&self) -> String {
        let sim = SimDefaults::read();
        let d = &self.drives;
        let o = &self.output_friction;
        let mut s = String::new();
        // Writing to a String cannot fail.
        let fo = format!("{}/{} {:+}", f(o.coulomb_nm), f(o.stiction_nm), o.asymmetry);
        let mut w = |text: &str| s.push_str(text);
        w(&format!(
            "# tandem plant family, seed {seed}: written by `tandem-sim family --seed {seed}` \
             (sim-bus/src/family.rs; config/family/README.md).\n\
             # Do not edit: regenerate it. [control] is config/sim.toml's, untuned.\n\
             #\n\
             # Drawn: {n} drives; backlash {gaps} deg (nominal {nominal}); mesh stiffness x{k} ({kn} Nm/rad);\n\
             # output inertia x{j} ({jo} kg m2); gravity {g} Nm;\n\
             # actuator encoders {res} deg ({counts} counts/rev), dead zones {dz} deg;\n\
             # Coulomb/stiction Nm (mean, asymmetry): drives {fr}; output {fo};\n\
             # eps {eps} deg; encoder mismatch limit {ml} deg.\n\n",
            seed = self.seed,
            n = d.len(),
            gaps = list(d.iter().map(|d| d.backlash_deg), "/"),
            nominal = f(self.nominal_backlash_deg),
            k = f(self.mesh_stiffness_factor),
            kn = f(d.first().map_or(0.0, |d| d.mesh_stiffness_nm_per_rad)),
            j = f(self.output_inertia_factor),
            jo = f(self.output_inertia_kgm2),
            g = f(self.gravity_nm),
            res = list(d.iter().map(|d| round_to(d.encoder_resolution_deg, 5)), "/"),
            counts = d.iter().map(|d| d.encoder_counts_per_rev.to_string()).collect::<Vec<_>>().join("/"),
            dz = list(d.iter().map(|d| d.encoder_dead_zone_deg), "/"),
            fr = d
                .iter()
                .map(|d| format!(
                    "{}/{} {:+}",
                    f(d.friction.coulomb_nm),
                    f(d.friction.stiction_nm),
                    d.friction.asymmetry
                ))
                .collect::<Vec<_>>()
                .join(", "),
            eps = d.iter().map(|d| format!("{:+}", d.eps_deg)).collect::<Vec<_>>().join(" "),
            ml = f(self.encoder_mismatch_limit_deg),
        ));
        w(&set_key(&sim_section("[daemon]"), "socket", &format!("\"/tmp/tandem/tandemd-family-{}.sock\"", self.seed)));
        w("\n");
        w(&sim_section("[axis]"));
        w("\n");
        w(&sim_section("[axis.output_encoder]"));
        for dr in d {
            w(&format!(
                "\n[[axis.drives]]\nnode_id = {}\ngear_ratio = {}\neps_deg = {}\ntorque_limit_nm = {}\n",
                dr.node_id,
                f(dr.gear_ratio),
                f(dr.eps_deg),
                f(dr.torque_limit_nm)
            ));
        }
        w("\n");
        w(&sim_section("[control]"));
        w("\n");
        w(&set_key(&sim_section("[supervision]"), "encoder_mismatch_limit_deg", &f(self.encoder_mismatch_limit_deg)));
        w(&format!(
            "\n[plant]\nseed = {}\nsubstep_us = 100.0\nfriction_ripple = {}\ninitial_position_deg = {}\n",
            self.seed,
            f(FRICTION_RIPPLE),
            f(INITIAL_POSITION_DEG)
        ));
        w(&format!(
            "\n# Shared by every actuator; each [[plant.drives]] gives its own gap, friction and dead zone.\n\
             [plant.actuator]\ninertia_kgm2 = {}\nviscous_nms_per_rad = {}\nmesh_stiffness_nm_per_rad = {}\n\
             mesh_damping_nms_per_rad = {}\n",
            f(ACTUATOR_INERTIA_KGM2),
            f(VISCOUS_NMS_PER_RAD),
            f(d.first().map_or(DEFAULT_MESH_STIFFNESS_NM_PER_RAD, |d| d.mesh_stiffness_nm_per_rad)),
            f(MESH_DAMPING_NMS_PER_RAD),
        ));
        w(&format!(
            "\n[plant.output]\ninertia_kgm2 = {}\ncoulomb_nm = {}\nstiction_nm = {}\ncoulomb_asymmetry = {}\n\
             stiction_asymmetry = {}\nviscous_nms_per_rad = {}\ngravity_nm = {}\n",
            f(self.output_inertia_kgm2),
            f(o.coulomb_nm),
            f(o.stiction_nm),
            f(o.asymmetry),
            f(o.asymmetry),
            f(o.viscous_nms_per_rad),
            f(self.gravity_nm),
        ));
        for dr in d {
            let fr = &dr.friction;
            w(&format!(
                "\n[[plant.drives]]\nnode_id = {}\ngear_ratio = {}\nencoder_counts_per_rev = {}  # {} deg output-referred\n\
                 rated_torque_nm = {}\nmax_torque_permille = {}\nbacklash_deg = {}\nencoder_dead_zone_deg = {}\n\
                 coulomb_nm = {}\nstiction_nm = {}\ncoulomb_asymmetry = {}\nstiction_asymmetry = {}\n",
                dr.node_id,
                f(dr.gear_ratio),
                dr.encoder_counts_per_rev,
                round_to(dr.encoder_resolution_deg, 5),
                f(RATED_TORQUE_NM),
                MAX_TORQUE_PERMILLE,
                f(dr.backlash_deg),
                f(dr.encoder_dead_zone_deg),
                f(fr.coulomb_nm),
                f(fr.stiction_nm),
                f(fr.asymmetry),
                f(fr.asymmetry),
            ));
        }
        w(&format!(
            "\n[plant.encoder]\nnode_id = {}\ncounts_per_rev = {}\noffset_counts = {}   # [axis.output_encoder] zero_counts\n",
            sim.output_node_id, self.output_counts_per_rev, sim.zero_counts
        ));
        s
    }

    /// The truth as JSON (an object of the fields above; `drives` an array of objects).
    pub fn to_json(&self) -> String {
        let mut s = String::new();
        let fr = |fr: &FrictionTruth| {
            format!(
                "{{\"coulomb_nm\":{},\"stiction_nm\":{},\"asymmetry\":{},\"coulomb_pos_nm\":{},\"coulomb_neg_nm\":{},\
                 \"stiction_pos_nm\":{},\"stiction_neg_nm\":{},\"viscous_nms_per_rad\":{}}}",
                f(fr.coulomb_nm),
                f(fr.stiction_nm),
                f(fr.asymmetry),
                f(fr.coulomb_pos_nm),
                f(fr.coulomb_neg_nm),
                f(fr.stiction_pos_nm),
                f(fr.stiction_neg_nm),
                f(fr.viscous_nms_per_rad)
            )
        };
        let drives: Vec<String> = self
            .drives
            .iter()
            .map(|d| {
                format!(
                    "{{\"node_id\":{},\"eps_deg\":{},\"gear_ratio\":{},\"torque_limit_nm\":{},\"backlash_deg\":{},\
                     \"encoder_resolution_drawn_deg\":{},\"encoder_counts_per_rev\":{},\"encoder_resolution_deg\":{},\
                     \"encoder_dead_zone_deg\":{},\"inertia_kgm2\":{},\"mesh_stiffness_nm_per_rad\":{},\
                     \"mesh_damping_nms_per_rad\":{},\"friction\":{}}}",
                    d.node_id,
                    f(d.eps_deg),
                    f(d.gear_ratio),
                    f(d.torque_limit_nm),
                    f(d.backlash_deg),
                    f(d.encoder_resolution_drawn_deg),
                    d.encoder_counts_per_rev,
                    f(d.encoder_resolution_deg),
                    f(d.encoder_dead_zone_deg),
                    f(d.inertia_kgm2),
                    f(d.mesh_stiffness_nm_per_rad),
                    f(d.mesh_damping_nms_per_rad),
                    fr(&d.friction)
                )
            })
            .collect();
        let _ = writeln!(
            s,
            "{{\"seed\":{},\"nominal_backlash_deg\":{},\"mesh_stiffness_factor\":{},\"output_inertia_factor\":{},\
             \"output_inertia_kgm2\":{},\"gravity_nm\":{},\"output_friction\":{},\"output_counts_per_rev\":{},\
             \"encoder_mismatch_limit_deg\":{},\"drives\":[{}]}}",
            self.seed,
            f(self.nominal_backlash_deg),
            f(self.mesh_stiffness_factor),
            f(self.output_inertia_factor),
            f(self.output_inertia_kgm2),
            f(self.gravity_nm),
            fr(&self.output_friction),
            self.output_counts_per_rev,
            f(self.encoder_mismatch_limit_deg),
            drives.join(",")
        );
        s
    }
}

/// The tandemd config file of plant `seed`.
pub fn draw(seed: u64) -> String {
    truth(seed).config_toml()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_same_seed_gives_the_same_plant() {
        assert_eq!(draw(7), draw(7));
        assert_ne!(draw(7), draw(8));
    }

    #[test]
    fn every_drawn_value_is_in_its_range() {
        let r = RANGES;
        let inside = |x: f64, (lo, hi): (f64, f64), what: &str| {
            assert!(x >= lo - 1e-9 && x <= hi + 1e-9, "{what} {x} outside [{lo}, {hi}]");
        };
        for seed in 0..200 {
            let t = truth(seed);
            assert!((r.drives.0..=r.drives.1).contains(&t.drives.len()), "seed {seed}: {} drives", t.drives.len());
            inside(t.mesh_stiffness_factor, r.mesh_stiffness_factor, "stiffness factor");
            inside(t.output_inertia_factor, r.output_inertia_factor, "inertia factor");
            inside(t.gravity_nm / TORQUE_LIMIT_NM, r.gravity_of_limit, "gravity");
            let largest = t.drives.iter().map(|d| d.backlash_deg).fold(0.0, f64::max);
            let bodies = t.drives.iter().map(|d| d.friction).chain([t.output_friction]);
            for fr in bodies {
                inside(fr.coulomb_nm / TORQUE_LIMIT_NM, r.coulomb_of_limit, "coulomb");
                inside(
                    fr.stiction_nm / fr.coulomb_nm,
                    (r.stiction_over_coulomb.0 - 1e-3, r.stiction_over_coulomb.1 + 1e-3),
                    "stiction ratio",
                );
                inside(fr.asymmetry, (-r.asymmetry, r.asymmetry), "asymmetry");
                assert!(fr.stiction_pos_nm > fr.coulomb_pos_nm && fr.stiction_neg_nm > fr.coulomb_neg_nm);
            }
            for d in &t.drives {
                inside(d.backlash_deg, r.backlash_deg, "backlash");
                let rel = d.backlash_deg / t.nominal_backlash_deg - 1.0;
                inside(rel, (-r.backlash_spread - 1e-3, r.backlash_spread + 1e-3), "backlash spread");
                inside(d.encoder_resolution_drawn_deg, r.encoder_resolution_deg, "resolution");
                let counts = 360.0 / (d.encoder_resolution_drawn_deg * d.gear_ratio);
                assert!((f64::from(d.encoder_counts_per_rev) - counts).abs() <= 0.5, "counts rounded");
                inside(d.encoder_dead_zone_deg, r.encoder_dead_zone_deg, "dead zone");
                assert!(d.eps_deg.abs() > 0.5 * largest, "seed {seed}: eps {} vs largest gap {largest}", d.eps_deg);
            }
            let sum: f64 = t.drives.iter().map(|d| d.eps_deg).sum();
            assert!(sum.abs() < 1e-9, "seed {seed}: eps sum to {sum}");
        }
    }

    #[test]
    fn the_file_parses_to_the_truth() {
        for seed in 1..=20 {
            let t = truth(seed);
            let text = t.config_toml();
            let p = crate::config::plant_from_file_text(&text).unwrap_or_else(|e| panic!("seed {seed}: {}", e.message));
            assert_eq!(p.drives.len(), t.drives.len());
            assert_eq!(p.seed, seed);
            let o = &p.params.output;
            assert_eq!(o.inertia_kgm2, t.output_inertia_kgm2);
            assert_eq!(o.gravity_nm, t.gravity_nm);
            assert_eq!(
                (o.coulomb_nm.pos, o.coulomb_nm.neg),
                (t.output_friction.coulomb_pos_nm, t.output_friction.coulomb_neg_nm)
            );
            assert_eq!(
                (o.stiction_nm.pos, o.stiction_nm.neg),
                (t.output_friction.stiction_pos_nm, t.output_friction.stiction_neg_nm)
            );
            for ((a, spec), d) in p.params.actuators.iter().zip(&p.drives).zip(&t.drives) {
                assert_eq!(spec.node_id, d.node_id);
                assert_eq!(spec.encoder_counts_per_rev, d.encoder_counts_per_rev);
                assert_eq!(a.backlash_rad, d.backlash_deg.to_radians());
                assert_eq!(a.encoder_dead_zone_rad, d.encoder_dead_zone_deg.to_radians());
                assert!((a.encoder_resolution_rad.to_degrees() - d.encoder_resolution_deg).abs() < 1e-12);
                assert_eq!(a.torque_limit_nm, d.torque_limit_nm);
                assert_eq!(a.mesh_stiffness_nm_per_rad, d.mesh_stiffness_nm_per_rad);
                assert_eq!(a.inertia_kgm2, d.inertia_kgm2);
                assert_eq!(
                    (a.coulomb_nm.pos, a.coulomb_nm.neg),
                    (d.friction.coulomb_pos_nm, d.friction.coulomb_neg_nm)
                );
                assert_eq!(
                    (a.stiction_nm.pos, a.stiction_nm.neg),
                    (d.friction.stiction_pos_nm, d.friction.stiction_neg_nm)
                );
            }
        }
    }

    #[test]
    fn the_sections_copied_from_sim_toml_are_whole() {
        let control = sim_section("[control]");
        assert!(control.starts_with("[control]\n") && control.contains("kp_nm_per_rad"), "{control}");
        assert!(!control.contains("[supervision]"));
        let supervision = sim_section("[supervision]");
        assert!(supervision.ends_with("\n") && !supervision.trim_end().ends_with(']'), "{supervision}");
        assert!(!supervision.lines().last().unwrap_or_default().starts_with('#'), "{supervision}");
        let axis = sim_section("[axis]");
        assert!(!axis.contains("output_encoder"), "{axis}");
        let s = set_key("[x]\na = 1  # one\nb = 2\n", "a", "3");
        assert_eq!(s, "[x]\na = 3\nb = 2\n");
    }
}
