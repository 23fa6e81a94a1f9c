//! The config file as written: one struct per table, `deny_unknown_fields`, and the default of
//! every key that may be left out. Validation into domain types is in the parent module; this
//! part only mirrors the TOML and must not depend on anything but serde and toml.

use std::path::PathBuf;

use serde::Deserialize;

use super::recording::RawRecording;
use super::service::{RawApi, RawRealtime};
use super::{ActuatorReference, ClockKind, NmtReset, PdoMode, PositionObject};
use crate::telemetry::{Mode, Policy};

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct RawConfig {
    pub(super) daemon: RawDaemon,
    pub(super) bus: Option<RawBus>,
    pub(super) axis: RawAxis,
    pub(super) control: RawControl,
    #[serde(default)]
    pub(super) supervision: RawSupervision,
    #[serde(default)]
    pub(super) api: RawApi,
    #[serde(default)]
    pub(super) realtime: RawRealtime,
    #[serde(default)]
    pub(super) recording: RawRecording,
    /// Validated by the emulator's own parser (see `tandem_sim::config`).
    pub(super) plant: Option<toml::Table>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct RawDaemon {
    pub(super) socket: PathBuf,
    #[serde(default = "d_period")]
    pub(super) period_us: toml::Spanned<u32>,
    /// Directory for MCAP recordings; absent = no recording.
    pub(super) recording_dir: Option<PathBuf>,
    /// The daemon's own node id, for its heartbeat.
    #[serde(default = "d_master_node")]
    pub(super) node_id: toml::Spanned<i64>,
    #[serde(default = "d_heartbeat")]
    pub(super) heartbeat_ms: u16,
    /// `realtime` (CLOCK_MONOTONIC) or `simulated` (the embedded emulator's own time).
    #[serde(default = "d_clock")]
    pub(super) clock: toml::Spanned<ClockKind>,
    /// The producer heartbeat (0x1017) bring-up writes to every device.
    #[serde(default = "d_device_heartbeat")]
    pub(super) device_heartbeat_ms: toml::Spanned<u16>,
    /// The NMT reset before configuring: `communication` or `node`.
    #[serde(default)]
    pub(super) reset: NmtReset,
    /// `configure` or `stored`; absent: configure, unless the embedded emulator's devices
    /// come with it stored (its `convenient` profile).
    #[serde(default)]
    pub(super) pdo_mapping: Option<PdoMode>,
}

pub(super) fn d_device_heartbeat() -> toml::Spanned<u16> {
    toml::Spanned::new(0..0, 100)
}

pub(super) fn d_clock() -> toml::Spanned<ClockKind> {
    toml::Spanned::new(0..0, ClockKind::Realtime)
}
pub(super) fn d_period() -> toml::Spanned<u32> {
    toml::Spanned::new(0..0, 1000)
}
pub(super) fn d_master_node() -> toml::Spanned<i64> {
    toml::Spanned::new(0..0, 127)
}
pub(super) fn d_heartbeat() -> u16 {
    50
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct RawBus {
    pub(super) interface: String,
    #[serde(default = "d_bitrate")]
    pub(super) bitrate: toml::Spanned<u32>,
}

pub(super) fn d_bitrate() -> toml::Spanned<u32> {
    toml::Spanned::new(0..0, 1_000_000)
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct RawAxis {
    #[serde(default = "d_axis_name")]
    pub(super) name: String,
    pub(super) mode: toml::Spanned<Mode>,
    pub(super) position_min_deg: f64,
    pub(super) position_max_deg: f64,
    pub(super) velocity_limit_deg_s: f64,
    pub(super) accel_limit_deg_s2: f64,
    #[serde(default = "d_in_position")]
    pub(super) in_position_counts: u32,
    pub(super) output_encoder: RawEncoder,
    pub(super) drives: toml::Spanned<Vec<RawDrive>>,
    /// eps(y*) / delta(y*) tables (`tandem-calibrate`), relative to this file's directory.
    #[serde(default)]
    pub(super) calibration_file: Option<std::path::PathBuf>,
    /// The drives' position in TPDO1: "0x6064" (user units, scaled by the factor group) or
    /// "0x6063" (increments).
    #[serde(default)]
    pub(super) position_object: PositionObject,
    /// "capture" (at every enable) or "aligned"; absent: capture, unless the embedded
    /// emulator's devices come aligned (its `convenient` profile).
    #[serde(default)]
    pub(super) actuator_reference: Option<ActuatorReference>,
    /// Keys of an axis in the multi-axis form (`[[axes]]`, config/robot.rs), which takes them
    /// out before the axis is read as this one-axis file's `[axis]`: here they are refused
    /// with a hint to the top-level tables a one-axis file has instead.
    #[serde(default)]
    pub(super) bus: Option<toml::Spanned<serde::de::IgnoredAny>>,
    #[serde(default)]
    pub(super) control: Option<toml::Spanned<serde::de::IgnoredAny>>,
    #[serde(default)]
    pub(super) plant: Option<toml::Spanned<serde::de::IgnoredAny>>,
    #[serde(default)]
    pub(super) supervision: Option<toml::Spanned<serde::de::IgnoredAny>>,
}

pub(super) fn d_axis_name() -> String {
    "axis".into()
}
pub(super) fn d_in_position() -> u32 {
    3
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct RawEncoder {
    pub(super) node_id: toml::Spanned<i64>,
    pub(super) counts_per_rev: u32,
    /// The encoder's reading (0x6004) with the output at its zero.
    #[serde(default)]
    pub(super) zero_counts: Option<toml::Spanned<u32>>,
    /// The TPDO the daemon reads its position from (config/pdo.rs), instead of TPDO2.
    #[serde(default)]
    pub(super) tpdo: Option<toml::Spanned<super::pdo::RawPdo>>,
    /// The encoder's EDS or DCF (CiA 306), relative to this file's directory.
    #[serde(default)]
    pub(super) eds: Option<toml::Spanned<std::path::PathBuf>>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct RawDrive {
    pub(super) node_id: toml::Spanned<i64>,
    pub(super) gear_ratio: f64,
    pub(super) eps_deg: f64,
    pub(super) torque_limit_nm: f64,
    /// Motor torque constant, N m/A at the motor (for the preload's electrical cost).
    #[serde(default = "d_kt")]
    pub(super) motor_torque_constant_nm_per_a: f64,
    /// Motor winding resistance, ohm (for the preload's electrical cost).
    #[serde(default = "d_r")]
    pub(super) motor_resistance_ohm: f64,
    /// The drive's EDS or DCF (CiA 306), relative to this file's directory.
    #[serde(default)]
    pub(super) eds: Option<toml::Spanned<std::path::PathBuf>>,
    /// Extra SDO writes after the daemon's own, before NMT start (ros2_canopen's `sdo` list).
    #[serde(default = "d_sdo")]
    pub(super) sdo: toml::Spanned<Vec<RawSdoWrite>>,
    /// The PDOs the daemon uses on this drive (config/pdo.rs), instead of tandem's RPDO1/TPDO1.
    #[serde(default)]
    pub(super) rpdo: Option<toml::Spanned<super::pdo::RawPdo>>,
    #[serde(default)]
    pub(super) tpdo: Option<toml::Spanned<super::pdo::RawPdo>>,
}

pub(super) fn d_sdo() -> toml::Spanned<Vec<RawSdoWrite>> {
    toml::Spanned::new(0..0, Vec::new())
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct RawSdoWrite {
    pub(super) index: u16,
    #[serde(default)]
    pub(super) sub: u8,
    pub(super) value: i64,
    /// Bytes written: 1, 2 or 4 (the object's size).
    pub(super) bytes: u8,
}

pub(super) fn d_kt() -> f64 {
    0.05
}
pub(super) fn d_r() -> f64 {
    1.0
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct RawControl {
    pub(super) kp_nm_per_rad: f64,
    pub(super) kd_nms_per_rad: f64,
    pub(super) ki_single_nm_per_rad_s: f64,
    pub(super) velocity_filter_hz: f64,
    pub(super) alpha_per_s: f64,
    pub(super) delta_limit_deg: f64,
    pub(super) delta_kp: f64,
    pub(super) delta_kd_s: f64,
    /// The model-based parts of the law (`control::Assist`), absent = 0 = off.
    #[serde(default)]
    pub(super) friction_ff_pos_nm: f64,
    #[serde(default)]
    pub(super) friction_ff_neg_nm: f64,
    #[serde(default)]
    pub(super) viscous_ff_nms_per_rad: f64,
    #[serde(default)]
    pub(super) inertia_ff_kgm2: f64,
    #[serde(default)]
    pub(super) gravity_ff_nm: f64,
    #[serde(default)]
    pub(super) integral_band_counts: f64,
    #[serde(default)]
    pub(super) breakaway_give_back: f64,
    #[serde(default)]
    pub(super) breakaway_ramp_nm_per_s: f64,
    #[serde(default)]
    pub(super) single_kp_nm_per_rad: f64,
    #[serde(default)]
    pub(super) single_kd_nms_per_rad: f64,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct RawSupervision {
    #[serde(default = "d_missed")]
    pub(super) missed_cycles_limit: u32,
    /// The control thread skipping deadlines for this long in a row (consecutive late wake-ups)
    /// is a fault (`control_stalled`); absent: `missed_cycles_limit` periods, the silence that
    /// would make the daemon give up on a drive.
    #[serde(default)]
    pub(super) stall_limit_ms: Option<f64>,
    /// The output faster than this between two encoder samples is a fault (`overspeed`);
    /// absent: twice `axis.velocity_limit_deg_s`.
    #[serde(default)]
    pub(super) overspeed_limit_deg_s: Option<f64>,
    #[serde(default = "d_window")]
    pub(super) receive_window_us: u32,
    #[serde(default = "d_consumer")]
    pub(super) drive_heartbeat_timeout_ms: u16,
    #[serde(default = "d_abort")]
    pub(super) abort_connection_option: i16,
    #[serde(default = "d_bringup")]
    pub(super) bringup_timeout_ms: u32,
    /// What the axis does when a member fails: stop_all, degrade or hold.
    #[serde(default)]
    pub(super) policy: Policy,
    /// Time for the preload (and the torque at enable and disable) to ramp in or out.
    #[serde(default = "d_ramp")]
    pub(super) preload_ramp_ms: u32,
    /// Setpoint minus output above this is a fault.
    #[serde(default = "d_following")]
    pub(super) following_error_limit_deg: f64,
    /// The output encoder disagreeing with every actuator by more than this is a fault.
    #[serde(default = "d_mismatch")]
    pub(super) encoder_mismatch_limit_deg: f64,
    /// Torque difference between members above this raises an event (an alarm, not a fault).
    #[serde(default = "d_torque_diff")]
    pub(super) torque_difference_limit_nm: f64,
    /// The daemon's heartbeat consumer: a device silent this long is lost (0 = off).
    #[serde(default = "d_device_hb")]
    pub(super) device_heartbeat_timeout_ms: u32,
}

pub(super) fn d_ramp() -> u32 {
    200
}
pub(super) fn d_following() -> f64 {
    5.0
}
pub(super) fn d_mismatch() -> f64 {
    3.0
}
pub(super) fn d_torque_diff() -> f64 {
    15.0
}
pub(super) fn d_device_hb() -> u32 {
    350
}

impl Default for RawSupervision {
    fn default() -> Self {
        Self {
            missed_cycles_limit: d_missed(),
            stall_limit_ms: None,
            overspeed_limit_deg_s: None,
            receive_window_us: d_window(),
            drive_heartbeat_timeout_ms: d_consumer(),
            abort_connection_option: d_abort(),
            bringup_timeout_ms: d_bringup(),
            policy: Policy::default(),
            preload_ramp_ms: d_ramp(),
            following_error_limit_deg: d_following(),
            encoder_mismatch_limit_deg: d_mismatch(),
            torque_difference_limit_nm: d_torque_diff(),
            device_heartbeat_timeout_ms: d_device_hb(),
        }
    }
}

pub(super) fn d_missed() -> u32 {
    3
}
pub(super) fn d_window() -> u32 {
    600
}
pub(super) fn d_consumer() -> u16 {
    150
}
pub(super) fn d_abort() -> i16 {
    2
}
pub(super) fn d_bringup() -> u32 {
    2000
}
