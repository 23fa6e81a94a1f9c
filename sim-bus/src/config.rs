//! The `[plant]` section of a config file: what the emulator emulates.
//!
//! Parsed strictly (unknown keys are errors) into raw structs, then converted to
//! [`crate::plant::PlantParams`] and a device list with units converted and ranges checked.
//! The same section drives the in-process emulator of `tandemd` and the `tandem-sim` binary.
//!
//! `[plant.actuator]` gives every actuator's mechanics; a `[[plant.drives]]` entry may override
//! any of them for its own actuator (its mesh's gap, its friction, its encoder's dead zone...).
//! Friction may differ by direction: `coulomb_asymmetry = a` makes the Coulomb level
//! `coulomb_nm × (1 + a)` for positive velocity and `coulomb_nm × (1 − a)` for negative, so
//! `coulomb_nm` stays the mean of both (`a` between −1 and 1, default 0: symmetric);
//! `stiction_asymmetry` does the same for the breakaway torque, by the direction it is pushed
//! in. Stiction below the Coulomb level of the same direction is raised to it.

use std::ops::Range;

use serde::Deserialize;
pub use tandem_drivers::config_text::{SpannedError, from_toml_error, line_col, node_id, render};

use crate::plant::{ActuatorParams, Directional, OutputParams, PlantParams};

fn default_substep_us() -> f64 {
    100.0
}
fn default_ripple() -> f64 {
    0.1
}

/// `[plant]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawPlant {
    /// Seed of every random choice the plant makes (initial mesh offsets, friction ripple).
    #[serde(default)]
    pub seed: u64,
    #[serde(default = "default_substep_us")]
    pub substep_us: f64,
    #[serde(default = "default_ripple")]
    pub friction_ripple: f64,
    #[serde(default)]
    pub initial_position_deg: f64,
    /// How the emulated devices start: `out_of_box` (the default) or `convenient`.
    #[serde(default)]
    pub profile: Profile,
    /// Heartbeat period the emulated devices produce, ms (0 = off). `convenient` only: an
    /// `out_of_box` device produces none until the master writes 0x1017.
    pub heartbeat_ms: Option<toml::Spanned<u16>>,
    #[serde(default)]
    pub actuator: RawActuator,
    pub output: RawOutput,
    pub drives: Vec<RawDrive>,
    pub encoder: RawEncoder,
    /// Scripted faults (see [`crate::faults`]).
    #[serde(default)]
    pub faults: Vec<crate::faults::RawFault>,
}

/// Heartbeat period of a `convenient` device when the config gives none.
const DEFAULT_HEARTBEAT_MS: u16 = 100;

/// How the emulated devices come up, `[plant] profile`.
///
/// `OutOfBox`, the default, is a device fresh from its box, described by the EDS files in
/// `config/eds/`: the master has to configure it (0x1017, PDO mapping, mode), and its encoders
/// read from wherever they were mounted. `Convenient` is the emulator as it was before issue
/// 12, kept for tests that need it: devices that already agree with tandem (heartbeat every
/// `heartbeat_ms` without 0x1017 being written, tandem's PDO mapping, encoders aligned with
/// the output).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Profile {
    Convenient,
    #[default]
    OutOfBox,
}

impl Profile {
    pub fn name(self) -> &'static str {
        match self {
            Self::Convenient => "convenient",
            Self::OutOfBox => "out_of_box",
        }
    }
}

/// `[plant.actuator]`: mechanics shared by every emulated actuator, output-referred. Each key
/// may instead (or also) be given in a `[[plant.drives]]` entry, for that drive's actuator
/// alone; a key must be in one of the two places for every drive.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawActuator {
    pub inertia_kgm2: Option<f64>,
    /// Mean of the two directions' Coulomb levels.
    pub coulomb_nm: Option<f64>,
    /// Mean of the two directions' breakaway torques.
    pub stiction_nm: Option<f64>,
    /// Positive direction `× (1 + a)`, negative `× (1 − a)` (absent: 0).
    pub coulomb_asymmetry: Option<f64>,
    pub stiction_asymmetry: Option<f64>,
    pub viscous_nms_per_rad: Option<f64>,
    pub backlash_deg: Option<f64>,
    pub mesh_stiffness_nm_per_rad: Option<f64>,
    pub mesh_damping_nms_per_rad: Option<f64>,
    pub encoder_dead_zone_deg: Option<f64>,
}

/// `[plant.output]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawOutput {
    pub inertia_kgm2: f64,
    pub coulomb_nm: f64,
    pub stiction_nm: f64,
    #[serde(default)]
    pub coulomb_asymmetry: f64,
    #[serde(default)]
    pub stiction_asymmetry: f64,
    pub viscous_nms_per_rad: f64,
    #[serde(default)]
    pub gravity_nm: f64,
}

/// `[[plant.drives]]`: one emulated CiA 402 drive.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawDrive {
    pub node_id: toml::Spanned<i64>,
    /// Motor revolutions per output revolution.
    pub gear_ratio: f64,
    /// Motor encoder increments per motor revolution (0x608F).
    pub encoder_counts_per_rev: u32,
    /// Motor rated torque, Nm at the motor (0x6076).
    pub rated_torque_nm: f64,
    /// Max torque, per mille of rated (0x6072).
    pub max_torque_permille: u16,
    // This actuator's mechanics where they differ from `[plant.actuator]` (same keys, same
    // meaning; absent: the `[plant.actuator]` value).
    pub inertia_kgm2: Option<f64>,
    pub coulomb_nm: Option<f64>,
    pub stiction_nm: Option<f64>,
    pub coulomb_asymmetry: Option<f64>,
    pub stiction_asymmetry: Option<f64>,
    pub viscous_nms_per_rad: Option<f64>,
    pub backlash_deg: Option<f64>,
    pub mesh_stiffness_nm_per_rad: Option<f64>,
    pub mesh_damping_nms_per_rad: Option<f64>,
    pub encoder_dead_zone_deg: Option<f64>,
}

/// `[plant.encoder]`: the emulated CiA 406 output encoder.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawEncoder {
    pub node_id: toml::Spanned<i64>,
    pub counts_per_rev: u32,
    /// Where an `out_of_box` encoder's zero is: its reading (0x6004) with the output at 0.
    /// Absent: random from the seed, as an encoder mounted anywhere.
    pub offset_counts: Option<toml::Spanned<u32>>,
}

/// One emulated drive, validated.
#[derive(Debug, Clone, PartialEq)]
pub struct DriveSpec {
    pub node_id: u8,
    pub gear_ratio: f64,
    pub encoder_counts_per_rev: u32,
    pub rated_torque_nm: f64,
    pub max_torque_permille: u16,
}

/// The validated plant: mechanics plus the devices that answer on the bus.
#[derive(Debug, Clone, PartialEq)]
pub struct PlantConfig {
    pub params: PlantParams,
    pub drives: Vec<DriveSpec>,
    pub encoder_node_id: u8,
    pub seed: u64,
    pub profile: Profile,
    /// `convenient` devices' heartbeat period, ms (unused by `out_of_box` devices).
    pub heartbeat_ms: u16,
    /// `[plant.encoder] offset_counts`: the `out_of_box` encoder's reading at output 0
    /// (`None`: random from the seed).
    pub encoder_offset_counts: Option<u32>,
    /// The fault plan, sorted by start time.
    pub faults: Vec<crate::faults::PlannedFault>,
}

fn positive(name: &str, v: f64) -> Result<f64, SpannedError> {
    if v.is_finite() && v > 0.0 {
        Ok(v)
    } else {
        Err(SpannedError::new(format!("plant: {name} must be a positive number, got {v}"), None))
    }
}

fn non_negative(name: &str, v: f64) -> Result<f64, SpannedError> {
    if v.is_finite() && v >= 0.0 {
        Ok(v)
    } else {
        Err(SpannedError::new(format!("plant: {name} must be zero or more, got {v}"), None))
    }
}

fn finite(name: &str, v: f64) -> Result<f64, SpannedError> {
    if v.is_finite() {
        Ok(v)
    } else {
        Err(SpannedError::new(format!("plant: {name} must be a finite number, got {v}"), None))
    }
}

fn asymmetry(name: &str, v: f64) -> Result<f64, SpannedError> {
    if v.is_finite() && (-1.0..=1.0).contains(&v) {
        Ok(v)
    } else {
        Err(SpannedError::new(format!("plant: {name} must be between -1 and 1, got {v}"), None))
    }
}

/// A body's Coulomb and stiction levels per direction, from their means and asymmetries
/// (`body` names the section in errors). Stiction is at least Coulomb in each direction.
fn friction(
    body: &str,
    coulomb_nm: f64,
    stiction_nm: f64,
    coulomb_asymmetry: f64,
    stiction_asymmetry: f64,
) -> Result<(Directional, Directional), SpannedError> {
    let c = non_negative(&format!("{body}.coulomb_nm"), coulomb_nm)?;
    let s = non_negative(&format!("{body}.stiction_nm"), stiction_nm)?;
    let ca = asymmetry(&format!("{body}.coulomb_asymmetry"), coulomb_asymmetry)?;
    let sa = asymmetry(&format!("{body}.stiction_asymmetry"), stiction_asymmetry)?;
    let coulomb = Directional { pos: c * (1.0 + ca), neg: c * (1.0 - ca) };
    let stiction = Directional { pos: (s * (1.0 + sa)).max(coulomb.pos), neg: (s * (1.0 - sa)).max(coulomb.neg) };
    for (key, level) in [("coulomb_nm", coulomb), ("stiction_nm", stiction)] {
        if !(level.pos.is_finite() && level.neg.is_finite()) {
            return Err(SpannedError::new(
                format!("plant: {body}.{key} is too large: with its asymmetry it is not a finite number"),
                None,
            ));
        }
    }
    Ok((coulomb, stiction))
}

/// Drive `index`'s actuator: `[plant.actuator]` with the drive's own overrides.
fn actuator_params(a: &RawActuator, d: &RawDrive, index: usize) -> Result<ActuatorParams, SpannedError> {
    // Errors name the section the value came from.
    let drive = format!("drives[{index}]");
    let pick = |own: Option<f64>, shared: Option<f64>, key: &str| match (own, shared) {
        (Some(v), _) => Ok((v, format!("{drive}.{key}"))),
        (None, Some(v)) => Ok((v, format!("actuator.{key}"))),
        (None, None) => Err(SpannedError::new(
            format!(
                "plant.drives[{index}] (node {}): {key} is given neither there nor in [plant.actuator]",
                d.node_id.get_ref()
            ),
            Some(d.node_id.span()),
        )),
    };
    let (v, name) = pick(d.inertia_kgm2, a.inertia_kgm2, "inertia_kgm2")?;
    let inertia_kgm2 = positive(&name, v)?;
    let (v, name) = pick(d.viscous_nms_per_rad, a.viscous_nms_per_rad, "viscous_nms_per_rad")?;
    let viscous_nms_per_rad = non_negative(&name, v)?;
    let (v, name) = pick(d.backlash_deg, a.backlash_deg, "backlash_deg")?;
    let backlash_rad = non_negative(&name, v)?.to_radians();
    let (v, name) = pick(d.mesh_stiffness_nm_per_rad, a.mesh_stiffness_nm_per_rad, "mesh_stiffness_nm_per_rad")?;
    let mesh_stiffness_nm_per_rad = positive(&name, v)?;
    let (v, name) = pick(d.mesh_damping_nms_per_rad, a.mesh_damping_nms_per_rad, "mesh_damping_nms_per_rad")?;
    let mesh_damping_nms_per_rad = non_negative(&name, v)?;
    let (v, name) = pick(d.encoder_dead_zone_deg, a.encoder_dead_zone_deg, "encoder_dead_zone_deg")?;
    let encoder_dead_zone_rad = non_negative(&name, v)?.to_radians();
    let (coulomb, _) = pick(d.coulomb_nm, a.coulomb_nm, "coulomb_nm")?;
    let (stiction, _) = pick(d.stiction_nm, a.stiction_nm, "stiction_nm")?;
    let overridden = d.coulomb_nm.is_some()
        || d.stiction_nm.is_some()
        || d.coulomb_asymmetry.is_some()
        || d.stiction_asymmetry.is_some();
    let (coulomb_nm, stiction_nm) = friction(
        if overridden { &drive } else { "actuator" },
        coulomb,
        stiction,
        d.coulomb_asymmetry.or(a.coulomb_asymmetry).unwrap_or(0.0),
        d.stiction_asymmetry.or(a.stiction_asymmetry).unwrap_or(0.0),
    )?;
    Ok(ActuatorParams {
        inertia_kgm2,
        coulomb_nm,
        stiction_nm,
        viscous_nms_per_rad,
        torque_limit_nm: d.rated_torque_nm * f64::from(d.max_torque_permille) / 1000.0 * d.gear_ratio,
        backlash_rad,
        mesh_stiffness_nm_per_rad,
        mesh_damping_nms_per_rad,
        encoder_resolution_rad: 2.0 * std::f64::consts::PI / (f64::from(d.encoder_counts_per_rev) * d.gear_ratio),
        encoder_dead_zone_rad,
    })
}

impl RawPlant {
    pub fn validate(&self) -> Result<PlantConfig, SpannedError> {
        let a = &self.actuator;
        let o = &self.output;
        if self.drives.is_empty() {
            return Err(SpannedError::new("plant.drives: at least one drive is needed", None));
        }
        let mut seen: Vec<(u8, Range<usize>)> = Vec::new();
        let mut check = |key: &str, v: &toml::Spanned<i64>| -> Result<u8, SpannedError> {
            let id = node_id(key, v)?;
            if seen.iter().any(|(s, _)| *s == id) {
                return Err(SpannedError::new(format!("{key}: node id {id} is used twice"), Some(v.span())));
            }
            seen.push((id, v.span()));
            Ok(id)
        };
        let mut drives = Vec::new();
        for d in &self.drives {
            let id = check("plant.drives.node_id", &d.node_id)?;
            positive("drives.gear_ratio", d.gear_ratio)?;
            positive("drives.rated_torque_nm", d.rated_torque_nm)?;
            if d.encoder_counts_per_rev == 0 {
                return Err(SpannedError::new("plant.drives.encoder_counts_per_rev must be > 0", None));
            }
            drives.push(DriveSpec {
                node_id: id,
                gear_ratio: d.gear_ratio,
                encoder_counts_per_rev: d.encoder_counts_per_rev,
                rated_torque_nm: d.rated_torque_nm,
                max_torque_permille: d.max_torque_permille,
            });
        }
        let encoder_node_id = check("plant.encoder.node_id", &self.encoder.node_id)?;
        if self.encoder.counts_per_rev == 0 {
            return Err(SpannedError::new("plant.encoder.counts_per_rev must be > 0", None));
        }
        let actuators = self
            .drives
            .iter()
            .enumerate()
            .map(|(i, d)| actuator_params(a, d, i))
            .collect::<Result<Vec<_>, SpannedError>>()?;
        let (coulomb_nm, stiction_nm) =
            friction("output", o.coulomb_nm, o.stiction_nm, o.coulomb_asymmetry, o.stiction_asymmetry)?;
        let params = PlantParams {
            actuators,
            output: OutputParams {
                inertia_kgm2: positive("output.inertia_kgm2", o.inertia_kgm2)?,
                coulomb_nm,
                stiction_nm,
                viscous_nms_per_rad: non_negative("output.viscous_nms_per_rad", o.viscous_nms_per_rad)?,
                gravity_nm: finite("output.gravity_nm", o.gravity_nm)?,
                encoder_counts_per_rev: self.encoder.counts_per_rev,
            },
            substep_s: positive("substep_us", self.substep_us)? * 1e-6,
            friction_ripple: non_negative("friction_ripple", self.friction_ripple)?,
            initial_position_rad: self.initial_position_deg.to_radians(),
        };
        let mut faults = Vec::new();
        for f in &self.faults {
            faults.push(f.validate().map_err(|m| SpannedError::new(m, None))?);
        }
        faults.sort_by_key(|f| f.at_ns);
        let heartbeat_ms = match (&self.heartbeat_ms, self.profile) {
            (Some(h), Profile::OutOfBox) => {
                return Err(SpannedError::new(
                    "plant.heartbeat_ms: only for profile = \"convenient\"; an out_of_box device sends no \
                     heartbeat until the master writes 0x1017",
                    Some(h.span()),
                ));
            }
            (Some(h), Profile::Convenient) => *h.get_ref(),
            (None, _) => DEFAULT_HEARTBEAT_MS,
        };
        let encoder_offset_counts = match &self.encoder.offset_counts {
            Some(o) if self.profile == Profile::Convenient => {
                return Err(SpannedError::new(
                    "plant.encoder.offset_counts: only for profile = \"out_of_box\"; a convenient encoder reads 0 at \
                     output 0",
                    Some(o.span()),
                ));
            }
            Some(o) if *o.get_ref() >= self.encoder.counts_per_rev => {
                return Err(SpannedError::new(
                    format!(
                        "plant.encoder.offset_counts ({}) must be below counts_per_rev ({})",
                        o.get_ref(),
                        self.encoder.counts_per_rev
                    ),
                    Some(o.span()),
                ));
            }
            o => o.as_ref().map(|o| *o.get_ref()),
        };
        Ok(PlantConfig {
            params,
            drives,
            encoder_node_id,
            seed: self.seed,
            profile: self.profile,
            heartbeat_ms,
            encoder_offset_counts,
            faults,
        })
    }
}

/// Read the `[plant]` section of a whole config file (other sections are left to their owners).
pub fn plant_from_file_text(text: &str) -> Result<PlantConfig, SpannedError> {
    #[derive(Deserialize)]
    struct Outer {
        plant: Option<RawPlant>,
        #[serde(flatten)]
        _rest: toml::Table,
    }
    let outer: Outer = toml::from_str(text).map_err(|e| from_toml_error(text, &e))?;
    match outer.plant {
        Some(p) => p.validate(),
        None => Err(SpannedError::new("no [plant] section: the emulator needs one", None)),
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use super::*;

    const SIM: &str = include_str!("../../config/sim.toml");

    /// config/sim.toml with `to` put after the first line that is exactly `after`.
    fn with(after: &str, to: &str) -> String {
        let i =
            SIM.find(&format!("\n{after}\n")).unwrap_or_else(|| panic!("no {after:?} in sim.toml")) + after.len() + 2;
        format!("{}{to}\n{}", &SIM[..i], &SIM[i..])
    }

    fn parse(text: &str) -> Result<PlantConfig, String> {
        plant_from_file_text(text).map_err(|e| e.message)
    }

    /// The second `[[plant.drives]]` entry, with `line` added.
    fn second_drive(line: &str) -> String {
        let at = SIM.find("[[plant.drives]]\nnode_id = 2\n").unwrap_or(0) + "[[plant.drives]]\nnode_id = 2\n".len();
        format!("{}{line}\n{}", &SIM[..at], &SIM[at..])
    }

    #[test]
    fn the_default_plant_is_symmetric_with_one_gap() {
        let p = parse(SIM).unwrap_or_else(|e| panic!("{e}"));
        for a in &p.params.actuators {
            assert_eq!(a.coulomb_nm, Directional::symmetric(0.5));
            assert_eq!(a.stiction_nm, Directional::symmetric(0.6));
            assert_eq!(a.backlash_rad, 1f64.to_radians());
        }
        assert_eq!(p.params.output.coulomb_nm, Directional::symmetric(0.5));
    }

    #[test]
    fn a_drive_overrides_its_own_actuator_only() {
        let p = parse(&second_drive("backlash_deg = 2.0\ncoulomb_nm = 0.8\nencoder_dead_zone_deg = 0.2"))
            .unwrap_or_else(|e| panic!("{e}"));
        let [a, b] = [&p.params.actuators[0], &p.params.actuators[1]];
        assert_eq!((a.backlash_rad, b.backlash_rad), (1f64.to_radians(), 2f64.to_radians()));
        assert_eq!((a.coulomb_nm.pos, b.coulomb_nm.pos), (0.5, 0.8));
        // Stiction 0.6 shared, below the drive's own Coulomb level: raised to it.
        assert_eq!((a.stiction_nm.pos, b.stiction_nm.pos), (0.6, 0.8));
        assert_eq!((a.encoder_dead_zone_rad, b.encoder_dead_zone_rad), (0.1f64.to_radians(), 0.2f64.to_radians()));
    }

    #[test]
    fn asymmetry_splits_the_mean_by_direction() {
        let text = with("[plant.actuator]", "coulomb_asymmetry = 0.2\nstiction_asymmetry = -0.1");
        let p = parse(&text).unwrap_or_else(|e| panic!("{e}"));
        let a = &p.params.actuators[0];
        assert!((a.coulomb_nm.pos - 0.6).abs() < 1e-12 && (a.coulomb_nm.neg - 0.4).abs() < 1e-12, "{:?}", a.coulomb_nm);
        // Stiction 0.6 × 0.9 = 0.54 positive is below Coulomb's 0.6 there: raised to it.
        assert!(
            (a.stiction_nm.pos - 0.6).abs() < 1e-12 && (a.stiction_nm.neg - 0.66).abs() < 1e-12,
            "{:?}",
            a.stiction_nm
        );
        assert_eq!(p.params.output.coulomb_nm, Directional::symmetric(0.5), "the output keeps its own");
        let p = parse(&with("[plant.output]", "coulomb_asymmetry = -0.5")).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!((p.params.output.coulomb_nm.pos, p.params.output.coulomb_nm.neg), (0.25, 0.75));
        let p = parse(&second_drive("stiction_asymmetry = 0.5")).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(p.params.actuators[0].stiction_nm, Directional::symmetric(0.6));
        assert!((p.params.actuators[1].stiction_nm.pos - 0.9).abs() < 1e-12);
    }

    #[test]
    fn bad_values_are_refused_in_one_line_naming_the_key() {
        for (text, expected) in [
            (
                with("[plant.actuator]", "coulomb_asymmetry = 1.5"),
                "plant: actuator.coulomb_asymmetry must be between -1 and 1, got 1.5",
            ),
            (
                with("[plant.output]", "stiction_asymmetry = -2.0"),
                "plant: output.stiction_asymmetry must be between -1 and 1, got -2",
            ),
            (
                with("[plant.output]", "gravity_nm = inf").replacen("gravity_nm = 0.0\n", "", 1),
                "plant: output.gravity_nm must be a finite number, got inf",
            ),
            (second_drive("backlash_deg = -1.0"), "plant: drives[1].backlash_deg must be zero or more, got -1"),
            (
                second_drive("mesh_stiffness_nm_per_rad = 0.0"),
                "plant: drives[1].mesh_stiffness_nm_per_rad must be a positive number, got 0",
            ),
            (
                second_drive("coulomb_asymmetry = nan"),
                "plant: drives[1].coulomb_asymmetry must be between -1 and 1, got NaN",
            ),
        ] {
            let e = parse(&text).map(|_| ()).unwrap_err();
            assert_eq!(e, expected);
        }
    }

    #[test]
    fn unknown_and_missing_drive_keys_are_refused() {
        let e = parse(&second_drive("backlash = 2.0")).map(|_| ()).unwrap_err();
        assert!(e.contains("unknown field `backlash`"), "{e}");
        // Without [plant.actuator] backlash_deg, a drive that gives none is refused by name.
        let text = SIM.replacen("backlash_deg = 1.0\n", "", 1);
        assert_eq!(text.len() + "backlash_deg = 1.0\n".len(), SIM.len());
        let e = parse(&text).map(|_| ()).unwrap_err();
        assert_eq!(e, "plant.drives[0] (node 1): backlash_deg is given neither there nor in [plant.actuator]");
        let both =
            text.replacen("[[plant.drives]]\nnode_id = 1\n", "[[plant.drives]]\nnode_id = 1\nbacklash_deg = 1.5\n", 1);
        let e = parse(&both).map(|_| ()).unwrap_err();
        assert!(e.starts_with("plant.drives[1] (node 2)"), "{e}");
        let p = parse(&second_drive_in(&both, "backlash_deg = 0.5")).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(p.params.actuators[1].backlash_rad, 0.5f64.to_radians());
    }

    fn second_drive_in(text: &str, line: &str) -> String {
        text.replacen("[[plant.drives]]\nnode_id = 2\n", &format!("[[plant.drives]]\nnode_id = 2\n{line}\n"), 1)
    }

    /// A float as TOML writes it.
    fn toml_float(v: f64) -> String {
        if v.is_nan() {
            "nan".into()
        } else if v.is_infinite() {
            if v > 0.0 { "inf".into() } else { "-inf".into() }
        } else {
            format!("{v:?}")
        }
    }

    proptest::proptest! {
        /// Whatever friction a drive is given, the plant is refused or has finite levels with
        /// stiction at least Coulomb in each direction (what the stick/slip logic needs).
        #[test]
        fn any_friction_gives_a_sound_plant_or_an_error(
            c in proptest::num::f64::ANY,
            s in proptest::num::f64::ANY,
            ca in -1.5..1.5f64,
            sa in proptest::num::f64::ANY,
        ) {
            let lines = format!(
                "coulomb_nm = {}\nstiction_nm = {}\ncoulomb_asymmetry = {}\nstiction_asymmetry = {}",
                toml_float(c), toml_float(s), toml_float(ca), toml_float(sa)
            );
            if let Ok(p) = parse(&second_drive(&lines)) {
                for a in &p.params.actuators {
                    for (cl, st) in [(a.coulomb_nm.pos, a.stiction_nm.pos), (a.coulomb_nm.neg, a.stiction_nm.neg)] {
                        proptest::prop_assert!(cl.is_finite() && st.is_finite() && cl >= 0.0 && st >= cl, "{a:?}");
                    }
                }
            }
        }
    }
}
