//! The daemon's config: strict TOML, validated into domain types.
//!
//! Raw structs mirror the file with `deny_unknown_fields`; [`Config::from_toml`] converts them
//! (degrees to radians, ranges and cross-field rules checked). Every refusal is one line naming
//! the file, line, column and key, e.g.
//! `config/sim.toml:31:11: axis.drives.node_id: node id 200 is out of range 1..=127`.
//!
//! Parts: `raw` (the file as written, and every default), [`service`] (`[api]`, `[realtime]`),
//! [`recording`] (`[recording]`) and [`reload`] (what SIGHUP may change). The config reads no
//! other file: `axis.calibration_file` is carried as a path ([`CalibrationRef`]) and startup loads
//! the table. Depends on the control law's and telemetry's plain types only, never on the
//! runner, calibration, the API or the recorder.

use std::path::{Path, PathBuf};

use serde::Deserialize;
use tandem_drivers::config_text::{SpannedError, from_toml_error, node_id, render};

use crate::control::{Assist, ControlParams};
use crate::telemetry::{MAX_DRIVES, Mode, Policy};

pub mod pdo;
mod raw;
pub mod recording;
pub mod reload;
pub mod robot;
pub mod service;

use raw::RawConfig;
pub use recording::RecordingConfig;
pub use robot::{AxisEntry, BUS_BUDGET, BusKind, BusLoad, BusSpec, RobotConfig, RobotPolicy, bits_per_cycle_axes};
pub use service::{ApiConfig, RealtimeConfig};

/// The embedded default config (the emulator in process).
pub const EMBEDDED_SIM_TOML: &str = include_str!("../../../config/sim.toml");

/// A refused config: one line, ready to print.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{0}")]
pub struct ConfigError(pub String);

/// Whether the daemon writes the devices' PDO mapping or finds it stored on them
/// (`[daemon] pdo_mapping`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PdoMode {
    /// Write it, and disable the PDOs the daemon does not use: any CiA 402 drive.
    #[default]
    Configure,
    /// Stored on the device with a vendor tool (as the emulator's `convenient` profile has it,
    /// answering 0x06020000 for every PDO object): left as it is.
    Stored,
}

/// Which object a drive's TPDO1 carries as its position (`[axis] position_object`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
pub enum PositionObject {
    /// 0x6064 position actual value, in user units: scaled by the factor group (0x6091 gear
    /// ratio, 0x6092 feed constant) read at bring-up; a drive without them counts increments.
    #[default]
    #[serde(rename = "0x6064")]
    PositionActual,
    /// 0x6063 position actual internal value, in encoder increments (0x608F).
    #[serde(rename = "0x6063")]
    PositionInternal,
}

impl PositionObject {
    pub fn index(self) -> u16 {
        match self {
            Self::PositionActual => 0x6064,
            Self::PositionInternal => 0x6063,
        }
    }
}

/// How each actuator's position is referenced to the output (`[axis] actuator_reference`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ActuatorReference {
    /// At every enable, offset = output encoder - actuator reading (docs/referencing.md).
    Capture,
    /// The actuator encoders were aligned with the output at commissioning: readings as they
    /// are (the emulator's `convenient` profile).
    Aligned,
}

/// How bring-up resets the devices before configuring them (`[daemon] reset`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum NmtReset {
    /// Reset communication: the communication objects (0x1000..0x1FFF) as shipped, the rest
    /// of the dictionary kept.
    #[default]
    Communication,
    /// Reset node: the whole dictionary as shipped (or as stored with 0x1010).
    Node,
}

/// What the control thread's deadlines are measured on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ClockKind {
    /// CLOCK_MONOTONIC: absolute sleeps, a late wake-up skips deadlines (counted, and a long
    /// enough run of them faults the axis). What hardware needs.
    #[default]
    Realtime,
    /// Only with the embedded emulator: the plant's time advances exactly one period per cycle
    /// and is paced to the wall clock, never ahead of it. A host that stalls slows the
    /// simulation down instead of letting the emulated axis coast unwatched, so nothing the
    /// axis does depends on the machine's load (docs/faults.md, "Time and stalls").
    Simulated,
}

impl ClockKind {
    pub fn name(self) -> &'static str {
        match self {
            Self::Realtime => "realtime",
            Self::Simulated => "simulated",
        }
    }
}

/// `[daemon]`, validated.
#[derive(Debug, Clone, PartialEq)]
pub struct DaemonConfig {
    pub socket_path: PathBuf,
    pub period_ns: u64,
    pub recording_dir: Option<PathBuf>,
    pub node_id: u8,
    pub heartbeat_ms: u16,
    pub clock: ClockKind,
    /// 0x1017 written to every device: how often it sends its heartbeat.
    pub device_heartbeat_ms: u16,
    pub reset: NmtReset,
    /// Absent from the file: configure, unless the embedded emulator's devices have it stored.
    pub pdo_mapping: PdoMode,
}

/// `[bus]`, validated. Absent = the embedded emulator.
#[derive(Debug, Clone, PartialEq)]
pub struct BusConfig {
    pub interface: String,
    pub bitrate: u32,
}

#[derive(Debug, Clone, PartialEq)]
pub struct DriveConfig {
    pub node_id: u8,
    pub gear_ratio: f64,
    pub eps_rad: f64,
    /// Output-referred torque limit.
    pub torque_limit_nm: f64,
    pub motor_torque_constant_nm_per_a: f64,
    pub motor_resistance_ohm: f64,
    pub eds: Option<EdsRef>,
    /// `axis.drives[].sdo`: written in order after the daemon's own settings.
    pub sdo: Vec<SdoWrite>,
    /// The RPDO and TPDO the daemon uses on it (`axis.drives[].rpdo`/`tpdo`, or tandem's).
    pub rpdo: pdo::PdoSpec,
    pub tpdo: pdo::PdoSpec,
}

/// One extra SDO write of a drive (expedited: 1, 2 or 4 bytes, little-endian).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SdoWrite {
    pub index: u16,
    pub sub: u8,
    pub value: u32,
    pub bytes: u8,
}

/// Most extra SDO writes per drive (they live in the bring-up's fixed step list).
pub const MAX_SDO_WRITES: usize = 8;

/// A device's EDS named in the config: checked against what bring-up does with the device
/// when the runner is built.
#[derive(Debug, Clone, PartialEq)]
pub struct EdsRef {
    /// Resolved beside the config file.
    pub path: PathBuf,
    /// The config key and where it is, for messages: `config/sim.toml:34: axis.drives[0].eds`.
    pub key: String,
}

#[derive(Debug, Clone, PartialEq)]
pub struct EncoderConfig {
    pub node_id: u8,
    pub counts_per_rev: u32,
    /// The reading at the output's zero (`axis.output_encoder.zero_counts`, default 0): the
    /// axis position is the reading minus this, within half a turn of 0 at bring-up.
    pub zero_counts: u32,
    pub eds: Option<EdsRef>,
    /// The TPDO it sends its position in (`axis.output_encoder.tpdo`, or TPDO2).
    pub tpdo: pdo::PdoSpec,
}

#[derive(Debug, Clone, PartialEq)]
pub struct AxisConfig {
    pub name: String,
    pub mode: Mode,
    pub position_min_rad: f64,
    pub position_max_rad: f64,
    pub velocity_limit_rad_s: f64,
    pub accel_limit_rad_s2: f64,
    pub in_position_counts: u32,
    pub output_encoder: EncoderConfig,
    pub drives: Vec<DriveConfig>,
    pub position_object: PositionObject,
    /// Absent from the file: capture, unless the embedded emulator's devices come aligned.
    pub actuator_reference: ActuatorReference,
}

#[derive(Debug, Clone, PartialEq)]
pub struct SupervisionConfig {
    pub missed_cycles_limit: u32,
    /// Deadlines skipped in a row (the control thread woke that many periods late) that fault
    /// the axis with `control_stalled`.
    pub stall_limit_cycles: u32,
    /// Output speed that faults the axis (`overspeed`), rad/s.
    pub overspeed_limit_rad_s: f64,
    pub receive_window_ns: u64,
    pub drive_heartbeat_timeout_ms: u16,
    pub abort_connection_option: i16,
    pub bringup_timeout_ns: u64,
    pub policy: Policy,
    pub preload_ramp_ns: u64,
    pub following_error_limit_rad: f64,
    pub encoder_mismatch_limit_rad: f64,
    pub torque_difference_limit_nm: f64,
    pub device_heartbeat_timeout_ns: u64,
}

/// `axis.calibration_file`: where the eps(y*) / delta(y*) table is, and the axis limits as the
/// file gives them (degrees, unconverted), which the table's range must stay within.
#[derive(Debug, Clone, PartialEq)]
pub struct CalibrationRef {
    /// Resolved: a relative name is taken from the config file's directory.
    pub path: PathBuf,
    pub position_min_deg: f64,
    pub position_max_deg: f64,
}

/// `file` relative to the directory of the config `source` (when `source` is a file that
/// exists; else as given, i.e. relative to the working directory).
pub fn resolve_beside(source: &str, file: &Path) -> PathBuf {
    if file.is_absolute() {
        return file.to_path_buf();
    }
    match Path::new(source).parent() {
        Some(dir) if Path::new(source).exists() => dir.join(file),
        _ => file.to_path_buf(),
    }
}

fn sdo_writes(raw: &toml::Spanned<Vec<raw::RawSdoWrite>>, drive: usize) -> Result<Vec<SdoWrite>, SpannedError> {
    let key = format!("axis.drives[{drive}].sdo");
    if raw.get_ref().len() > MAX_SDO_WRITES {
        return Err(err(format!("{key}: at most {MAX_SDO_WRITES} writes"), Some(raw.span())));
    }
    raw.get_ref()
        .iter()
        .map(|w| {
            let fits = match w.bytes {
                1 => (-0x80..=0xFF).contains(&w.value),
                2 => (-0x8000..=0xFFFF).contains(&w.value),
                4 => (-0x8000_0000..=0xFFFF_FFFF).contains(&w.value),
                _ => return Err(err(format!("{key}: bytes must be 1, 2 or 4, got {}", w.bytes), Some(raw.span()))),
            };
            if !fits {
                let msg =
                    format!("{key}: value {} of 0x{:04X}:{} does not fit {} bytes", w.value, w.index, w.sub, w.bytes);
                return Err(err(msg, Some(raw.span())));
            }
            // Two's complement for negative values: the low `bytes` bytes are sent.
            Ok(SdoWrite { index: w.index, sub: w.sub, value: w.value as u32, bytes: w.bytes })
        })
        .collect()
}

fn eds_ref(source: &str, text: &str, key: &str, path: &toml::Spanned<PathBuf>) -> EdsRef {
    let line = 1 + text.get(..path.span().start).map_or(0, |t| t.matches('\n').count());
    EdsRef { path: resolve_beside(source, path.get_ref()), key: format!("{source}:{line}: {key}") }
}

/// A validated config.
#[derive(Debug, Clone)]
pub struct Config {
    /// Where it came from (a path, or "embedded config/sim.toml").
    pub source: String,
    /// The file's text, kept for the recording's metadata.
    pub text: String,
    pub daemon: DaemonConfig,
    pub bus: Option<BusConfig>,
    pub axis: AxisConfig,
    pub control: ControlParams,
    pub supervision: SupervisionConfig,
    pub api: ApiConfig,
    pub realtime: RealtimeConfig,
    pub recording: RecordingConfig,
    /// `axis.calibration_file`, if given: only where it is. Startup loads and checks the table
    /// (`calibration::file::load_configured`); the config never reads the file.
    pub calibration_file: Option<CalibrationRef>,
    /// Whether the file has a `[plant]` section (needed when no bus is configured).
    pub has_plant: bool,
}

/// Whether the devices are the embedded emulator's `convenient` ones (no `[bus]`, and
/// `[plant] profile = "convenient"`; the emulator's default is `out_of_box`): set up as tandem once assumed, PDO mapping stored
/// and actuator encoders aligned with the output, so `pdo_mapping` and `actuator_reference`
/// default to that. The emulator's own default profile is held equal to this by
/// tests/tests/bringup.rs.
fn embedded_devices_preconfigured(raw: &RawConfig) -> bool {
    let profile = raw.plant.as_ref().and_then(|p| p.get("profile")).and_then(|v| v.as_str());
    raw.bus.is_none() && profile == Some("convenient")
}

fn err(msg: impl Into<String>, span: Option<std::ops::Range<usize>>) -> SpannedError {
    SpannedError::new(msg, span)
}

fn positive(key: &str, v: f64) -> Result<f64, SpannedError> {
    if v.is_finite() && v > 0.0 { Ok(v) } else { Err(err(format!("{key} must be a positive number, got {v}"), None)) }
}

fn fraction(key: &str, v: f64) -> Result<f64, SpannedError> {
    if v.is_finite() && (0.0..=1.0).contains(&v) {
        Ok(v)
    } else {
        Err(err(format!("{key} must be between 0 and 1, got {v}"), None))
    }
}

fn finite(key: &str, v: f64) -> Result<f64, SpannedError> {
    if v.is_finite() { Ok(v) } else { Err(err(format!("{key} must be a finite number, got {v}"), None)) }
}

fn non_negative(key: &str, v: f64) -> Result<f64, SpannedError> {
    if v.is_finite() && v >= 0.0 { Ok(v) } else { Err(err(format!("{key} must be zero or more, got {v}"), None)) }
}

/// Worst-case bits on the wire per cycle with one axis of `n` drives on the bus: SYNC, one
/// TPDO (8 bytes) and one RPDO (4 bytes) per drive, the encoder TPDO (4 bytes), and the
/// daemon's heartbeat as if it came every cycle. Worst-case bit stuffing, 11-bit ids,
/// intermission included. Several axes on a bus: [`bits_per_cycle_axes`].
pub fn bits_per_cycle(n: usize) -> u32 {
    bits_per_cycle_axes(&[n])
}

/// Fraction of the bus a configuration needs in the worst case (1.0 = the whole period).
pub fn bus_load(bitrate: u32, period_ns: u64, n_drives: usize) -> f64 {
    robot::load_of(&[n_drives], period_ns, bitrate).load
}

impl Config {
    /// What of this config may change while the axis runs (a SIGHUP reload, a tuning loaded
    /// with a calibration file), as the control thread takes it.
    pub fn live_params(&self) -> crate::telemetry::LiveParams {
        crate::telemetry::LiveParams {
            control: self.control,
            in_position_rad: self.axis.in_position_counts as f64 * self.output_count_rad(),
            following_error_limit_rad: self.supervision.following_error_limit_rad,
            torque_difference_limit_nm: self.supervision.torque_difference_limit_nm,
        }
    }

    /// The nodes of the axis: its drives, then its output encoder.
    pub fn axis_nodes(&self) -> Vec<u8> {
        let mut nodes: Vec<u8> = self.axis.drives.iter().map(|d| d.node_id).collect();
        nodes.push(self.axis.output_encoder.node_id);
        nodes
    }

    /// Worst-case bus load of this configuration, if it has a bus.
    pub fn bus_load(&self) -> Option<f64> {
        self.bus.as_ref().map(|b| bus_load(b.bitrate, self.daemon.period_ns, self.axis.drives.len()))
    }

    /// The embedded default.
    pub fn embedded() -> Result<Self, ConfigError> {
        Self::from_toml("embedded config/sim.toml", EMBEDDED_SIM_TOML)
    }

    /// Read and validate a file.
    pub fn from_path(path: &std::path::Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| ConfigError(format!("{}: cannot read config: {e}", path.display())))?;
        Self::from_toml(&path.display().to_string(), &text)
    }

    /// Parse and validate config text; `source` names it in errors.
    pub fn from_toml(source: &str, text: &str) -> Result<Self, ConfigError> {
        Self::build(source, text).map_err(|e| ConfigError(render(source, text, &e)))
    }

    fn build(source: &str, text: &str) -> Result<Self, SpannedError> {
        let raw: RawConfig = toml::from_str(text).map_err(|e| from_toml_error(text, &e))?;
        let cfg = Self::validate(source, text, &raw)?;
        if let (Some(b), Some(bus)) = (&raw.bus, &cfg.bus) {
            let load = robot::load_of(&[cfg.axis.drives.len()], cfg.daemon.period_ns, bus.bitrate);
            if load.load > BUS_BUDGET {
                let span = b.bitrate.span();
                return Err(err(
                    format!(
                        "bus.bitrate: {} drives at {} us need {} bits per cycle, {:.0} % of a {} bit/s bus in the worst case (budget {:.0} %); raise the bitrate or daemon.period_us",
                        cfg.axis.drives.len(),
                        cfg.daemon.period_ns / 1000,
                        load.bits_per_cycle,
                        load.load * 100.0,
                        bus.bitrate,
                        BUS_BUDGET * 100.0,
                    ),
                    (!span.is_empty()).then_some(span),
                ));
            }
        }
        Ok(cfg)
    }

    /// Validate one axis's raw tables into a config: everything but the bus-load budget,
    /// which is per bus (the caller's: [`Config::build`] for a one-axis file, [`RobotConfig`]
    /// for every axis on a bus together). Spans are into `text`, which is kept as the config's.
    fn validate(source: &str, text: &str, raw: &RawConfig) -> Result<Self, SpannedError> {
        let a = &raw.axis;
        for (key, table, span) in [
            ("bus", "[bus]", a.bus.as_ref().map(toml::Spanned::span)),
            ("control", "[control]", a.control.as_ref().map(toml::Spanned::span)),
            ("plant", "[plant]", a.plant.as_ref().map(toml::Spanned::span)),
            ("supervision", "[supervision]", a.supervision.as_ref().map(toml::Spanned::span)),
        ] {
            if let Some(span) = span {
                return Err(err(
                    format!(
                        "axis.{key}: only an axis of the multi-axis form ([[axes]]) has its own `{key}`; a one-axis file has {table} (docs/configuration.md)"
                    ),
                    Some(span),
                ));
            }
        }
        let d = &raw.daemon;
        let preconfigured = embedded_devices_preconfigured(raw);
        let period_us = *d.period_us.get_ref();
        if !(100..=100_000).contains(&period_us) {
            return Err(err(
                format!("daemon.period_us must be in 100..=100000, got {period_us}"),
                Some(d.period_us.span()),
            ));
        }
        let master = node_id("daemon.node_id", &d.node_id)?;
        let daemon = DaemonConfig {
            socket_path: d.socket.clone(),
            period_ns: u64::from(period_us) * 1000,
            recording_dir: d.recording_dir.clone(),
            node_id: master,
            heartbeat_ms: d.heartbeat_ms,
            clock: *d.clock.get_ref(),
            device_heartbeat_ms: *d.device_heartbeat_ms.get_ref(),
            reset: d.reset,
            pdo_mapping: d.pdo_mapping.unwrap_or(if preconfigured { PdoMode::Stored } else { PdoMode::Configure }),
        };
        if daemon.device_heartbeat_ms == 0 {
            return Err(err(
                "daemon.device_heartbeat_ms must be at least 1: the daemon supervises the devices' heartbeats",
                Some(d.device_heartbeat_ms.span()),
            ));
        }
        let bus = raw.bus.as_ref().map(|b| BusConfig { interface: b.interface.clone(), bitrate: *b.bitrate.get_ref() });
        if bus.is_some() && daemon.clock == ClockKind::Simulated {
            return Err(err(
                "daemon.clock = \"simulated\" is for the embedded emulator only: a CAN bus runs in real time (remove it, or remove [bus])",
                Some(d.clock.span()),
            ));
        }
        if let Some(b) = &bus
            && b.interface.is_empty()
        {
            return Err(err(
                "bus.interface is empty: name a CAN interface such as can0, or remove [bus] to use the embedded emulator",
                None,
            ));
        }

        let mode = *a.mode.get_ref();
        let mut ids: Vec<u8> = vec![master];
        let enc_id = node_id("axis.output_encoder.node_id", &a.output_encoder.node_id)?;
        let mut claim = |key: &str, id: u8, span: std::ops::Range<usize>| -> Result<(), SpannedError> {
            if ids.contains(&id) {
                return Err(err(
                    format!("{key}: node id {id} is already used by another device (or the daemon)"),
                    Some(span),
                ));
            }
            ids.push(id);
            Ok(())
        };
        claim("axis.output_encoder.node_id", enc_id, a.output_encoder.node_id.span())?;
        if a.output_encoder.counts_per_rev < 2 {
            return Err(err("axis.output_encoder.counts_per_rev must be at least 2", None));
        }
        let zero_counts = match &a.output_encoder.zero_counts {
            Some(z) if *z.get_ref() >= a.output_encoder.counts_per_rev => {
                return Err(err(
                    format!(
                        "axis.output_encoder.zero_counts ({}) must be below counts_per_rev ({})",
                        z.get_ref(),
                        a.output_encoder.counts_per_rev
                    ),
                    Some(z.span()),
                ));
            }
            z => z.as_ref().map_or(0, |z| *z.get_ref()),
        };
        let mut drives = Vec::new();
        for rd in a.drives.get_ref() {
            let id = node_id("axis.drives.node_id", &rd.node_id)?;
            claim("axis.drives.node_id", id, rd.node_id.span())?;
            drives.push(DriveConfig {
                node_id: id,
                gear_ratio: positive("axis.drives.gear_ratio", rd.gear_ratio)?,
                eps_rad: rd.eps_deg.to_radians(),
                torque_limit_nm: positive("axis.drives.torque_limit_nm", rd.torque_limit_nm)?,
                motor_torque_constant_nm_per_a: positive(
                    "axis.drives.motor_torque_constant_nm_per_a",
                    rd.motor_torque_constant_nm_per_a,
                )?,
                motor_resistance_ohm: non_negative("axis.drives.motor_resistance_ohm", rd.motor_resistance_ohm)?,
                eds: rd.eds.as_ref().map(|e| eds_ref(source, text, &format!("axis.drives[{}].eds", drives.len()), e)),
                sdo: sdo_writes(&rd.sdo, drives.len())?,
                rpdo: match &rd.rpdo {
                    Some(p) => pdo::spec(p, &format!("axis.drives[{}].rpdo", drives.len()), pdo::Role::DriveRpdo)?,
                    None => pdo::default_drive_rpdo(),
                },
                tpdo: match &rd.tpdo {
                    Some(p) => pdo::spec(
                        p,
                        &format!("axis.drives[{}].tpdo", drives.len()),
                        pdo::Role::DriveTpdo(a.position_object),
                    )?,
                    None => pdo::default_drive_tpdo(a.position_object),
                },
            });
        }
        if drives.is_empty() {
            return Err(err("axis.drives: at least one drive is needed", Some(a.drives.span())));
        }
        if drives.len() > MAX_DRIVES {
            return Err(err(
                format!("axis.drives: at most {MAX_DRIVES} drives per axis, got {}", drives.len()),
                Some(a.drives.span()),
            ));
        }
        if mode != Mode::Single {
            if drives.len() < 2 {
                return Err(err(
                    format!("axis.mode: mode {} needs at least 2 drives, the axis has {}", mode.name(), drives.len()),
                    Some(a.mode.span()),
                ));
            }
            let pos = drives.iter().any(|d| d.eps_rad > 0.0);
            let neg = drives.iter().any(|d| d.eps_rad < 0.0);
            if !(pos && neg) {
                return Err(err(
                    "axis.drives.eps_deg: a preload mode needs drives with opposite eps signs",
                    Some(a.drives.span()),
                ));
            }
        }
        if !(a.position_min_deg.is_finite()
            && a.position_max_deg.is_finite()
            && a.position_min_deg < a.position_max_deg)
        {
            return Err(err("axis.position_min_deg must be below axis.position_max_deg", None));
        }
        let axis = AxisConfig {
            name: a.name.clone(),
            mode,
            position_min_rad: a.position_min_deg.to_radians(),
            position_max_rad: a.position_max_deg.to_radians(),
            velocity_limit_rad_s: positive("axis.velocity_limit_deg_s", a.velocity_limit_deg_s)?.to_radians(),
            accel_limit_rad_s2: positive("axis.accel_limit_deg_s2", a.accel_limit_deg_s2)?.to_radians(),
            in_position_counts: a.in_position_counts,
            output_encoder: EncoderConfig {
                node_id: enc_id,
                counts_per_rev: a.output_encoder.counts_per_rev,
                zero_counts,
                tpdo: match &a.output_encoder.tpdo {
                    Some(p) => pdo::spec(p, "axis.output_encoder.tpdo", pdo::Role::EncoderTpdo)?,
                    None => pdo::default_encoder_tpdo(),
                },
                eds: a.output_encoder.eds.as_ref().map(|e| eds_ref(source, text, "axis.output_encoder.eds", e)),
            },
            drives,
            position_object: a.position_object,
            actuator_reference: a.actuator_reference.unwrap_or(if preconfigured {
                ActuatorReference::Aligned
            } else {
                ActuatorReference::Capture
            }),
        };

        let c = &raw.control;
        let mut eps_rad = [0.0; MAX_DRIVES];
        let mut torque_limit_nm = [0.0; MAX_DRIVES];
        for (i, dcfg) in axis.drives.iter().enumerate() {
            eps_rad[i] = dcfg.eps_rad;
            torque_limit_nm[i] = dcfg.torque_limit_nm;
        }
        let control = ControlParams {
            mode,
            n_drives: axis.drives.len(),
            kp_nm_per_rad: positive("control.kp_nm_per_rad", c.kp_nm_per_rad)?,
            kd_nms_per_rad: non_negative("control.kd_nms_per_rad", c.kd_nms_per_rad)?,
            ki_single_nm_per_rad_s: non_negative("control.ki_single_nm_per_rad_s", c.ki_single_nm_per_rad_s)?,
            velocity_filter_hz: positive("control.velocity_filter_hz", c.velocity_filter_hz)?,
            eps_rad,
            alpha_per_s: non_negative("control.alpha_per_s", c.alpha_per_s)?,
            delta_limit_rad: non_negative("control.delta_limit_deg", c.delta_limit_deg)?.to_radians(),
            delta_kp: non_negative("control.delta_kp", c.delta_kp)?,
            delta_kd_s: non_negative("control.delta_kd_s", c.delta_kd_s)?,
            torque_limit_nm,
            velocity_limit_rad_s: axis.velocity_limit_rad_s,
            accel_limit_rad_s2: axis.accel_limit_rad_s2,
            position_min_rad: axis.position_min_rad,
            position_max_rad: axis.position_max_rad,
            assist: Assist {
                friction_pos_nm: non_negative("control.friction_ff_pos_nm", c.friction_ff_pos_nm)?,
                friction_neg_nm: non_negative("control.friction_ff_neg_nm", c.friction_ff_neg_nm)?,
                viscous_nms_per_rad: non_negative("control.viscous_ff_nms_per_rad", c.viscous_ff_nms_per_rad)?,
                inertia_kgm2: non_negative("control.inertia_ff_kgm2", c.inertia_ff_kgm2)?,
                gravity_nm: finite("control.gravity_ff_nm", c.gravity_ff_nm)?,
                integral_band_rad: non_negative("control.integral_band_counts", c.integral_band_counts)?
                    * 2.0
                    * std::f64::consts::PI
                    / f64::from(axis.output_encoder.counts_per_rev),
                breakaway_give_back: fraction("control.breakaway_give_back", c.breakaway_give_back)?,
                breakaway_ramp_nm_per_s: non_negative("control.breakaway_ramp_nm_per_s", c.breakaway_ramp_nm_per_s)?,
                single_kp_nm_per_rad: non_negative("control.single_kp_nm_per_rad", c.single_kp_nm_per_rad)?,
                single_kd_nms_per_rad: non_negative("control.single_kd_nms_per_rad", c.single_kd_nms_per_rad)?,
            },
        };
        let s = &raw.supervision;
        let stall_limit_cycles = match s.stall_limit_ms {
            None => s.missed_cycles_limit.max(1),
            Some(ms) => {
                let ms = positive("supervision.stall_limit_ms", ms)?;
                let cycles = (ms * 1e6 / daemon.period_ns as f64).ceil();
                if !(1.0..=1e6).contains(&cycles) {
                    return Err(err(
                        format!(
                            "supervision.stall_limit_ms must be at least one period and at most 10^6 periods, got {ms}"
                        ),
                        None,
                    ));
                }
                cycles as u32
            }
        };
        let overspeed_limit_rad_s = match s.overspeed_limit_deg_s {
            None => 2.0 * axis.velocity_limit_rad_s,
            Some(v) => {
                let rad_s = positive("supervision.overspeed_limit_deg_s", v)?.to_radians();
                if rad_s <= axis.velocity_limit_rad_s {
                    return Err(err(
                        format!(
                            "supervision.overspeed_limit_deg_s ({v}) must be above axis.velocity_limit_deg_s ({}): every move would fault",
                            axis.velocity_limit_rad_s.to_degrees()
                        ),
                        None,
                    ));
                }
                rad_s
            }
        };
        let supervision = SupervisionConfig {
            missed_cycles_limit: s.missed_cycles_limit.max(1),
            stall_limit_cycles,
            overspeed_limit_rad_s,
            receive_window_ns: u64::from(s.receive_window_us) * 1000,
            drive_heartbeat_timeout_ms: s.drive_heartbeat_timeout_ms,
            abort_connection_option: s.abort_connection_option,
            bringup_timeout_ns: u64::from(s.bringup_timeout_ms) * 1_000_000,
            policy: s.policy,
            preload_ramp_ns: u64::from(s.preload_ramp_ms) * 1_000_000,
            following_error_limit_rad: positive("supervision.following_error_limit_deg", s.following_error_limit_deg)?
                .to_radians(),
            encoder_mismatch_limit_rad: positive(
                "supervision.encoder_mismatch_limit_deg",
                s.encoder_mismatch_limit_deg,
            )?
            .to_radians(),
            torque_difference_limit_nm: positive(
                "supervision.torque_difference_limit_nm",
                s.torque_difference_limit_nm,
            )?,
            device_heartbeat_timeout_ns: u64::from(s.device_heartbeat_timeout_ms) * 1_000_000,
        };
        if !(0..=3).contains(&supervision.abort_connection_option) {
            return Err(err(
                "supervision.abort_connection_option must be 0 (none), 1 (fault), 2 (disable voltage) or 3 (quick stop)",
                None,
            ));
        }
        // The consumer must outlast a heartbeat that comes late by up to a period (bus load,
        // a device's own cycle), so one late heartbeat is not a lost device: twice the period.
        let hb_ms = u32::from(daemon.device_heartbeat_ms);
        if s.device_heartbeat_timeout_ms != 0 && s.device_heartbeat_timeout_ms < 2 * hb_ms {
            let span = d.device_heartbeat_ms.span();
            return Err(err(
                format!(
                    "supervision.device_heartbeat_timeout_ms = {} must be at least twice daemon.device_heartbeat_ms = {hb_ms} (the producer heartbeat written to 0x1017)",
                    s.device_heartbeat_timeout_ms
                ),
                (!span.is_empty()).then_some(span),
            ));
        }
        if supervision.receive_window_ns >= daemon.period_ns {
            return Err(err("supervision.receive_window_us must be shorter than daemon.period_us", None));
        }
        let has_plant = raw.plant.is_some();
        if bus.is_none() && !has_plant {
            return Err(err(
                "no [bus] and no [plant]: name a CAN interface in [bus], or describe the emulated plant in [plant]",
                None,
            ));
        }
        Ok(Self {
            source: source.to_string(),
            text: text.to_string(),
            daemon,
            bus,
            axis,
            control,
            supervision,
            calibration_file: raw.axis.calibration_file.as_deref().map(|f| CalibrationRef {
                path: resolve_beside(source, f),
                position_min_deg: raw.axis.position_min_deg,
                position_max_deg: raw.axis.position_max_deg,
            }),
            api: raw.api.validate()?,
            realtime: raw.realtime.validate()?,
            recording: raw.recording.validate()?,
            has_plant,
        })
    }

    /// One output-encoder count, in radians.
    pub fn output_count_rad(&self) -> f64 {
        2.0 * std::f64::consts::PI / f64::from(self.axis.output_encoder.counts_per_rev)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn a_calibration_file_is_carried_not_read() {
        let text = EMBEDDED_SIM_TOML
            .replace("in_position_counts = 3", "in_position_counts = 3\ncalibration_file = \"/nonexistent/cal.toml\"");
        let cfg = Config::from_toml("embedded", &text).unwrap();
        let c = cfg.calibration_file.unwrap();
        assert_eq!(c.path, Path::new("/nonexistent/cal.toml"));
        // The limits as config/sim.toml writes them, in degrees, for the table's range check.
        assert_eq!((c.position_min_deg, c.position_max_deg), (-5.0, 95.0));
        assert_eq!(Config::embedded().unwrap().calibration_file, None);
    }

    #[test]
    fn a_relative_calibration_file_is_beside_its_config() {
        let dir = std::env::temp_dir();
        let here = dir.join(format!("tandem-resolve-{}.toml", std::process::id()));
        std::fs::write(&here, "").unwrap();
        let source = here.display().to_string();
        assert_eq!(resolve_beside(&source, Path::new("cal.toml")), dir.join("cal.toml"));
        assert_eq!(resolve_beside(&source, Path::new("/abs/cal.toml")), Path::new("/abs/cal.toml"));
        // A source that is not a file (the embedded config, a recording's): as given.
        assert_eq!(resolve_beside("embedded config/sim.toml", Path::new("cal.toml")), Path::new("cal.toml"));
        std::fs::remove_file(&here).ok();
    }
}
