//! The effective config as `config` (format `json`) sends it: SI units and radians, as the
//! daemon uses it. Built by the daemon from its `Config`; read back by clients.

use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ConfigJson {
    /// The file the daemon was started with (or the embedded default).
    pub source: String,
    pub daemon: DaemonView,
    /// None: the embedded emulator.
    pub bus: Option<BusView>,
    pub axis: AxisView,
    pub control: ControlView,
    pub supervision: SupervisionView,
    pub api: ApiView,
    pub realtime: RealtimeView,
    /// The embedded emulator drives a simulated plant.
    pub embedded_plant: bool,
}

#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DaemonView {
    pub socket: String,
    pub period_ns: u64,
    pub recording_dir: Option<String>,
    pub node_id: u8,
    pub heartbeat_ms: u16,
}

#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BusView {
    pub interface: String,
    pub bitrate: u32,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AxisView {
    pub name: String,
    pub mode: String,
    pub position_min_rad: f64,
    pub position_max_rad: f64,
    pub velocity_limit_rad_s: f64,
    pub accel_limit_rad_s2: f64,
    pub in_position_counts: u32,
    pub output_encoder: EncoderView,
    pub drives: Vec<DriveView>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EncoderView {
    pub node_id: u8,
    pub counts_per_rev: u32,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DriveView {
    pub node_id: u8,
    pub gear_ratio: f64,
    pub eps_rad: f64,
    pub torque_limit_nm: f64,
    pub motor_torque_constant_nm_per_a: f64,
    pub motor_resistance_ohm: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ControlView {
    pub kp_nm_per_rad: f64,
    pub kd_nms_per_rad: f64,
    pub ki_single_nm_per_rad_s: f64,
    pub velocity_filter_hz: f64,
    pub alpha_per_s: f64,
    pub delta_limit_rad: f64,
    pub delta_kp: f64,
    pub delta_kd_s: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SupervisionView {
    pub missed_cycles_limit: u32,
    pub receive_window_ns: u64,
    pub drive_heartbeat_timeout_ms: u16,
    pub abort_connection_option: i16,
    pub bringup_timeout_ns: u64,
    pub policy: String,
    pub preload_ramp_ns: u64,
    pub following_error_limit_rad: f64,
    pub torque_difference_limit_nm: f64,
    pub device_heartbeat_timeout_ns: u64,
}

#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ApiView {
    pub socket_group: Option<u32>,
    pub command_uids: Vec<u32>,
    pub command_gids: Vec<u32>,
    pub read_only_uids: Vec<u32>,
    pub read_only_gids: Vec<u32>,
    pub max_clients: usize,
    pub subscriber_queue: usize,
}

#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RealtimeView {
    pub priority: Option<u8>,
    pub cpus: Vec<usize>,
    pub lock_memory: bool,
    pub prefault_stack_kib: u32,
}
