//! The client socket API: a Unix-socket server speaking newline-delimited JSON, and the
//! blocking client that `tandemctl` and the integration tests use.
//!
//! The server runs a tokio current-thread runtime on its own thread (`tandem-api`). It meets the
//! control thread only through two lock-free structures it is handed at start-up: the triple
//! buffer the control thread publishes [`StatusSnapshot`]s into (the API only reads the latest
//! one), and the bounded `rtrb` ring it pushes [`Command`]s into. When that ring is full the
//! request is refused with `busy`; nothing here ever waits on the control thread.
//!
//! Each connection has a bounded outgoing queue. Replies wait for room in it (only that client
//! is slowed); telemetry and events are dropped when it is full, counted, and the count travels
//! in every later stream message to that client. A client that does not take a line within 5 s
//! is disconnected.
//!
//! Who may connect is decided per connection from its peer credentials (SO_PEERCRED) against
//! `[api]` (see [`crate::service_config`]): command access, read-only access, or a `forbidden`
//! line and the connection closed.
//!
//! Request parsing is the pure function [`handle_request`], so the protocol is tested without
//! sockets. The wire format is described in `docs/api.md`:
//!
//! ```text
//! -> {"id":7,"cmd":"move","position":30.0,"unit":"deg"}
//! <- {"ok":true,"id":7,"target_rad":0.5235987755982988,...}
//! -> {"cmd":"frobnicate"}
//! <- {"ok":false,"id":null,"error":{"code":"unknown_cmd","message":"..."}}
//! ```

use std::cell::{Cell, RefCell};
use std::collections::VecDeque;
use std::io::{self, BufRead, BufReader, Write};
use std::os::unix::fs::{FileTypeExt, MetadataExt, PermissionsExt};
use std::path::{Path, PathBuf};
use std::rc::Rc;
use std::time::Duration;

use serde_json::{Map, Value, json};
use tokio::io::{AsyncBufRead, AsyncBufReadExt, AsyncWriteExt};
use tokio::net::{UnixListener, UnixStream};
use tokio::sync::mpsc;

use crate::calibration::service::{self as calibration, Service as CalibrationService, Spec};
use crate::config::Config;
use crate::service_config::{Access, ApiConfig};
use crate::telemetry::{AxisState, Command, FaultCode, MAX_DRIVES, Mode, StatusSnapshot};

/// Socket path of the embedded default config, and `tandemctl`'s default.
pub const DEFAULT_SOCKET_PATH: &str = "/tmp/tandem/tandemd.sock";
/// Wire protocol version, reported by `version`. Bump it when a reply field changes meaning or
/// disappears; adding fields or commands does not bump it.
pub const PROTOCOL_VERSION: u32 = 1;
/// Longest request line accepted, newline excluded.
pub const MAX_LINE_BYTES: usize = 64 * 1024;
/// Most clients connected at once by default (`[api] max_clients`); further connections get
/// one `busy` line and are closed.
pub const MAX_CLIENTS: usize = crate::service_config::DEFAULT_MAX_CLIENTS;
/// Mode of the socket file: owner and group may connect, nobody else.
pub const SOCKET_MODE: u32 = 0o660;
/// Output-encoder resolution used when `tandemctl` reports errors in counts.
pub const OUTPUT_COUNTS_PER_REV: f64 = 131_072.0; // 2^17
/// The fastest telemetry the API can send: its timer ticks at 1 ms at best.
pub const MAX_TELEMETRY_HZ: f64 = 1000.0;

/// A client that does not take its reply within this long is dropped, so it cannot hold a slot.
const WRITE_TIMEOUT: Duration = Duration::from_secs(5);
/// Back-off after a failed `accept` (for example EMFILE), so the loop does not spin.
const ACCEPT_BACKOFF: Duration = Duration::from_millis(100);
/// Default read timeout of [`Client`].
pub const CLIENT_TIMEOUT: Duration = Duration::from_secs(2);
/// Stream messages a [`Client`] keeps while it waits for a reply; older ones are dropped.
const CLIENT_PENDING_MAX: usize = 4096;

/// Limits the API enforces on `move`, output-referred. Positions are inclusive; a move's own
/// velocity and acceleration limits may be at most these.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ApiLimits {
    pub position_min_rad: f64,
    pub position_max_rad: f64,
    pub velocity_limit_rad_s: f64,
    pub accel_limit_rad_s2: f64,
}

impl ApiLimits {
    pub fn from_config(cfg: &Config) -> Self {
        Self {
            position_min_rad: cfg.axis.position_min_rad,
            position_max_rad: cfg.axis.position_max_rad,
            velocity_limit_rad_s: cfg.axis.velocity_limit_rad_s,
            accel_limit_rad_s2: cfg.axis.accel_limit_rad_s2,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ApiError {
    #[error("cannot create socket directory {path}: {source}")]
    CreateDir { path: PathBuf, source: io::Error },
    #[error("another tandemd is already listening on {path}")]
    AlreadyListening { path: PathBuf },
    #[error("{path} exists and is not a socket; refusing to replace it")]
    NotASocket { path: PathBuf },
    #[error("cannot check existing socket {path}: {source}")]
    Probe { path: PathBuf, source: io::Error },
    #[error("cannot remove stale socket {path}: {source}")]
    RemoveStale { path: PathBuf, source: io::Error },
    #[error("cannot bind {path}: {source}")]
    Bind { path: PathBuf, source: io::Error },
    #[error("cannot set mode of {path}: {source}")]
    SetMode { path: PathBuf, source: io::Error },
    #[error("cannot give {path} to group {gid} (api.socket_group): {source}")]
    SetGroup { path: PathBuf, gid: u32, source: nix::Error },
    #[error("cannot use the socket passed by the service manager: {0}")]
    Inherited(io::Error),
    #[error("cannot start the API thread: {0}")]
    Thread(io::Error),
    #[error("cannot connect to {path}: {source}")]
    Connect { path: PathBuf, source: io::Error },
    #[error("i/o error talking to the daemon: {0}")]
    Io(io::Error),
    #[error("timed out waiting for a reply from the daemon")]
    Timeout,
    #[error("the daemon closed the connection")]
    Closed,
    #[error("the daemon sent an invalid reply: {0}")]
    BadReply(String),
    #[error("{code}: {message}")]
    Refused { code: String, message: String },
}

// ---------------------------------------------------------------------------------------------
// Protocol (pure)
// ---------------------------------------------------------------------------------------------

/// Error codes, a stable contract (see `docs/api.md`).
pub mod code {
    pub const BAD_JSON: &str = "bad_json";
    pub const BAD_REQUEST: &str = "bad_request";
    pub const UNKNOWN_CMD: &str = "unknown_cmd";
    pub const OUT_OF_RANGE: &str = "out_of_range";
    pub const NOT_ENABLED: &str = "not_enabled";
    pub const BAD_STATE: &str = "bad_state";
    pub const FORBIDDEN: &str = "forbidden";
    pub const BUSY: &str = "busy";
    pub const TOO_LARGE: &str = "too_large";
    /// A calibration file was refused (unreadable, another axis, values out of range...).
    pub const BAD_FILE: &str = "bad_file";
    /// Every code, for documentation tests.
    pub const ALL: &[&str] = &[
        BAD_JSON,
        BAD_REQUEST,
        UNKNOWN_CMD,
        OUT_OF_RANGE,
        NOT_ENABLED,
        BAD_STATE,
        FORBIDDEN,
        BUSY,
        TOO_LARGE,
        BAD_FILE,
    ];
}

/// Every command, with whether it needs command access.
pub const COMMANDS: &[(&str, bool)] = &[
    ("move", true),
    ("stop", true),
    ("quick_stop", true),
    ("enable", true),
    ("disable", true),
    ("fault_reset", true),
    ("set_mode", true),
    ("status", false),
    ("subscribe", false),
    ("unsubscribe", false),
    ("config", false),
    ("version", false),
    ("calibrate", true),
    ("calibration_status", false),
    ("calibration_cancel", true),
    ("calibration_load", true),
];

/// `{"ok":false,"id":..,"error":{"code":..,"message":..}}`. The message is kept to one line.
pub fn error_reply(id: &Value, code: &str, message: &str) -> Value {
    let message: String = message.chars().map(|c| if c == '\n' || c == '\r' { ' ' } else { c }).collect();
    json!({"ok": false, "id": id, "error": {"code": code, "message": message}})
}

fn ok_reply(id: &Value, fields: Map<String, Value>) -> Value {
    let mut reply = Map::new();
    reply.insert("ok".into(), Value::Bool(true));
    reply.insert("id".into(), id.clone());
    reply.extend(fields);
    Value::Object(reply)
}

/// The recorder's health: `ok` false while an I/O error keeps it from writing.
fn recording_json(r: &crate::telemetry::RecordingStatus) -> Value {
    let error = (r.failures > 0).then(|| match r.last_errno {
        0 => "not an OS error".to_string(),
        e => std::io::Error::from_raw_os_error(e).to_string(),
    });
    json!({
        "enabled": r.enabled,
        "ok": r.ok || !r.enabled,
        "error": if r.ok { None } else { error.clone() },
        "last_error": error,
        "dropped": r.dropped,
        "lost": r.lost,
        "files": r.files,
        "failures": r.failures,
    })
}

fn fault_json(fault: Option<(u8, FaultCode)>) -> Value {
    match fault {
        None => Value::Null,
        Some((node_id, fault)) => {
            let mut f = json!({"node_id": node_id, "code": fault.name()});
            if let (FaultCode::DriveFault { emcy_code }, Value::Object(m)) = (fault, &mut f) {
                m.insert("emcy_code".into(), json!(emcy_code));
            }
            f
        }
    }
}

/// The `status` object. Its field names are a stable contract.
pub fn status_json(s: &StatusSnapshot) -> Value {
    let n = usize::from(s.n_drives).min(MAX_DRIVES);
    let drives: Vec<Value> = s.drives[..n]
        .iter()
        .enumerate()
        .map(|(i, d)| {
            json!({
                "node_id": d.node_id,
                "position_rad": d.position_rad,
                "torque_nm": d.torque_nm,
                "state": d.state.name(),
                "active": s.active_drives & (1u8 << i) != 0,
                "last_emcy": d.last_emcy,
            })
        })
        .collect();
    let h = &s.health;
    // Non-finite floats become null (serde_json has no NaN); nothing here can fail.
    json!({
        "cycle": s.cycle,
        "t_ns": s.t_ns,
        "axis_state": s.axis_state.name(),
        "accepts_moves": s.axis_state.accepts_moves(),
        "mode": s.mode.name(),
        "policy": s.policy.name(),
        "output_position_rad": s.output_position_rad,
        "target_position_rad": s.target_position_rad,
        "setpoint_rad": s.setpoint_rad,
        "delta_rad": s.delta_rad,
        "in_position": s.in_position,
        "last_fault": fault_json(s.last_fault),
        "missed_frames_total": s.missed_frames_total,
        "late_frames_total": s.late_frames_total,
        "recorder_dropped": s.recorder_dropped,
        "recording": recording_json(&s.recording),
        "unexpected_frames": s.unexpected_frames,
        "tx_queue_full": s.tx_queue_full,
        "health": {
            "torque_difference_nm": h.torque_difference_nm,
            "backlash_crossings": h.backlash_crossings,
            "preload_torque_nm": h.preload_torque_nm,
            "preload_loss_w": h.preload_loss_w,
            "preload_energy_j": h.preload_energy_j,
        },
        "encoder_ok": s.encoder_ok,
        "timing": {
            "wake_late_ns": s.timing.wake_late_ns,
            "wake_late_max_ns": s.timing.wake_late_max_ns,
            "compute_ns": s.timing.compute_ns,
            "compute_max_ns": s.timing.compute_max_ns,
            "overruns": s.timing.overruns,
            "skipped_deadlines": s.timing.skipped_deadlines,
            "next_deadline_ns": s.timing.next_deadline_ns,
        },
        "drives": drives,
    })
}

/// The effective config as JSON: SI units and radians, as the daemon uses it.
pub fn config_json(cfg: &Config) -> Value {
    let drives: Vec<Value> = cfg
        .axis
        .drives
        .iter()
        .map(|d| {
            json!({
                "node_id": d.node_id,
                "gear_ratio": d.gear_ratio,
                "eps_rad": d.eps_rad,
                "torque_limit_nm": d.torque_limit_nm,
                "motor_torque_constant_nm_per_a": d.motor_torque_constant_nm_per_a,
                "motor_resistance_ohm": d.motor_resistance_ohm,
            })
        })
        .collect();
    let c = &cfg.control;
    let s = &cfg.supervision;
    let rt = &cfg.realtime;
    let api = &cfg.api;
    json!({
        "source": cfg.source,
        "daemon": {
            "socket": cfg.daemon.socket_path.display().to_string(),
            "period_ns": cfg.daemon.period_ns,
            "recording_dir": cfg.daemon.recording_dir.as_ref().map(|p| p.display().to_string()),
            "node_id": cfg.daemon.node_id,
            "heartbeat_ms": cfg.daemon.heartbeat_ms,
        },
        "bus": cfg.bus.as_ref().map(|b| json!({"interface": b.interface, "bitrate": b.bitrate})),
        "axis": {
            "name": cfg.axis.name,
            "mode": cfg.axis.mode.name(),
            "position_min_rad": cfg.axis.position_min_rad,
            "position_max_rad": cfg.axis.position_max_rad,
            "velocity_limit_rad_s": cfg.axis.velocity_limit_rad_s,
            "accel_limit_rad_s2": cfg.axis.accel_limit_rad_s2,
            "in_position_counts": cfg.axis.in_position_counts,
            "output_encoder": {
                "node_id": cfg.axis.output_encoder.node_id,
                "counts_per_rev": cfg.axis.output_encoder.counts_per_rev,
            },
            "drives": drives,
        },
        "control": {
            "kp_nm_per_rad": c.kp_nm_per_rad,
            "kd_nms_per_rad": c.kd_nms_per_rad,
            "ki_single_nm_per_rad_s": c.ki_single_nm_per_rad_s,
            "velocity_filter_hz": c.velocity_filter_hz,
            "alpha_per_s": c.alpha_per_s,
            "delta_limit_rad": c.delta_limit_rad,
            "delta_kp": c.delta_kp,
            "delta_kd_s": c.delta_kd_s,
        },
        "supervision": {
            "missed_cycles_limit": s.missed_cycles_limit,
            "receive_window_ns": s.receive_window_ns,
            "drive_heartbeat_timeout_ms": s.drive_heartbeat_timeout_ms,
            "abort_connection_option": s.abort_connection_option,
            "bringup_timeout_ns": s.bringup_timeout_ns,
            "policy": s.policy.name(),
            "preload_ramp_ns": s.preload_ramp_ns,
            "following_error_limit_rad": s.following_error_limit_rad,
            "torque_difference_limit_nm": s.torque_difference_limit_nm,
            "device_heartbeat_timeout_ns": s.device_heartbeat_timeout_ns,
        },
        "api": {
            "socket_group": api.socket_group,
            "command_uids": api.command.uids,
            "command_gids": api.command.gids,
            "read_only_uids": api.read_only.uids,
            "read_only_gids": api.read_only.gids,
            "max_clients": api.max_clients,
            "subscriber_queue": api.subscriber_queue,
        },
        "realtime": {
            "priority": rt.priority,
            "cpus": rt.cpus,
            "lock_memory": rt.lock_memory,
            "prefault_stack_kib": rt.prefault_stack_kib,
        },
        "embedded_plant": cfg.bus.is_none() && cfg.has_plant,
    })
}

/// What `config` answers with: fixed at start-up.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ConfigView {
    pub source: String,
    pub toml: String,
    pub json: Value,
}

impl ConfigView {
    pub fn from_config(cfg: &Config) -> Self {
        Self { source: cfg.source.clone(), toml: cfg.text.clone(), json: config_json(cfg) }
    }
}

/// Everything besides the line that a request is answered from.
#[derive(Debug, Clone, Copy)]
pub struct RequestContext<'a> {
    pub status: &'a StatusSnapshot,
    pub limits: &'a ApiLimits,
    pub access: Access,
    /// Highest `subscribe` rate: the cycle rate, at most [`MAX_TELEMETRY_HZ`].
    pub max_rate_hz: f64,
    pub config: &'a ConfigView,
}

/// A `subscribe` request, accepted.
#[derive(Debug, Clone, PartialEq)]
pub struct Subscription {
    /// The request's `id`, carried by every stream message.
    pub id: Value,
    /// Telemetry messages per second; 0 = none.
    pub rate_hz: f64,
    pub events: bool,
}

/// What the server does besides sending the reply.
#[derive(Debug, Clone, PartialEq)]
#[allow(clippy::large_enum_variant)] // carries a Command, which is Copy and ring-sized
pub enum Action {
    None,
    /// Push this to the control thread (a full ring turns the reply into `busy`).
    Command(Command),
    /// Start (or replace) this connection's subscription.
    Subscribe(Subscription),
    Unsubscribe,
    /// A calibration request, answered by the calibration service (the reply is its own).
    Calibration(CalRequest),
}

/// A calibration request, parsed (see [`crate::calibration::service`]).
#[derive(Debug, Clone, PartialEq)]
pub enum CalRequest {
    Start(Spec),
    Status,
    Cancel,
    Load { file: PathBuf, model: Option<String> },
}

/// A refused request: error code and one-line message.
struct Refusal(&'static str, String);

fn bad_request(message: impl Into<String>) -> Refusal {
    Refusal(code::BAD_REQUEST, message.into())
}

fn bad_state(message: impl Into<String>) -> Refusal {
    Refusal(code::BAD_STATE, message.into())
}

/// Parses and answers one request line.
///
/// Returns the reply and what the server must do with it. Never panics; every input gets a
/// reply carrying `"ok"`. A refused request has [`Action::None`]: it changes nothing.
pub fn handle_request(line: &str, ctx: &RequestContext<'_>) -> (Value, Action) {
    let request: Value = match serde_json::from_str(line) {
        Ok(v) => v,
        Err(e) => {
            let reply = error_reply(&Value::Null, code::BAD_JSON, &format!("request is not valid JSON: {e}"));
            return (reply, Action::None);
        }
    };
    let Value::Object(obj) = request else {
        let reply = error_reply(&Value::Null, code::BAD_REQUEST, "request must be a JSON object");
        return (reply, Action::None);
    };
    let id = obj.get("id").cloned().unwrap_or(Value::Null);
    match dispatch(&obj, &id, ctx) {
        Ok((fields, action)) => (ok_reply(&id, fields), action),
        Err(Refusal(code, message)) => (error_reply(&id, code, &message), Action::None),
    }
}

type Accepted = (Map<String, Value>, Action);

fn fields(pairs: &[(&str, Value)]) -> Map<String, Value> {
    pairs.iter().map(|(k, v)| ((*k).to_owned(), v.clone())).collect()
}

fn dispatch(obj: &Map<String, Value>, id: &Value, ctx: &RequestContext<'_>) -> Result<Accepted, Refusal> {
    let cmd = match obj.get("cmd") {
        None => return Err(bad_request("missing field `cmd`")),
        Some(Value::String(s)) => s.as_str(),
        Some(_) => return Err(bad_request("field `cmd` must be a string")),
    };
    let Some(&(_, needs_command)) = COMMANDS.iter().find(|(name, _)| *name == cmd) else {
        let names: Vec<&str> = COMMANDS.iter().map(|(n, _)| *n).collect();
        return Err(Refusal(
            code::UNKNOWN_CMD,
            format!("unknown cmd {}; expected one of {}", Value::String(cmd.into()), names.join(", ")),
        ));
    };
    if needs_command && ctx.access != Access::Command {
        return Err(Refusal(
            code::FORBIDDEN,
            format!("this connection is read-only; `{cmd}` needs command access ([api] command_users/command_groups)"),
        ));
    }
    let state = ctx.status.axis_state;
    let queued = |command: Command| -> Result<Accepted, Refusal> {
        Ok((fields(&[("axis_state", json!(state.name())), ("queued", json!(true))]), Action::Command(command)))
    };
    let unchanged = |why: &str| -> Result<Accepted, Refusal> {
        Ok((
            fields(&[("axis_state", json!(state.name())), ("queued", json!(false)), ("note", json!(why))]),
            Action::None,
        ))
    };
    match cmd {
        "move" => {
            only_fields(obj, &["id", "cmd", "position", "unit", "velocity", "acceleration"])?;
            handle_move(obj, ctx)
        }
        "stop" | "quick_stop" => {
            only_fields(obj, &["id", "cmd"])?;
            queued(if cmd == "stop" { Command::Stop } else { Command::QuickStop })
        }
        "enable" => {
            only_fields(obj, &["id", "cmd"])?;
            match state {
                AxisState::Disabled => queued(Command::Enable),
                AxisState::Enabled | AxisState::Enabling | AxisState::Degraded => unchanged("already enabled"),
                other => Err(bad_state(format!(
                    "axis is {}; enable works from disabled{}",
                    other.name(),
                    if matches!(other, AxisState::Faulted | AxisState::Holding) { " (send fault_reset)" } else { "" }
                ))),
            }
        }
        "disable" => {
            only_fields(obj, &["id", "cmd"])?;
            match state {
                AxisState::Enabled | AxisState::Degraded | AxisState::Holding => queued(Command::Disable),
                AxisState::Disabled | AxisState::Disabling => unchanged("already disabled"),
                other => Err(bad_state(format!(
                    "axis is {}; disable works from enabled, degraded or holding{}",
                    other.name(),
                    if other == AxisState::Faulted { " (the torque is already off)" } else { "" }
                ))),
            }
        }
        "fault_reset" => {
            only_fields(obj, &["id", "cmd"])?;
            match state {
                AxisState::Faulted | AxisState::Degraded | AxisState::Holding => queued(Command::FaultReset),
                other => Err(bad_state(format!(
                    "axis is {}; fault_reset works from faulted, degraded or holding",
                    other.name()
                ))),
            }
        }
        "set_mode" => {
            only_fields(obj, &["id", "cmd", "mode"])?;
            let mode = match obj.get("mode") {
                None => return Err(bad_request("missing field `mode` (\"single\", \"preload\" or \"preload_bias\")")),
                Some(v) => serde_json::from_value::<Mode>(v.clone())
                    .map_err(|_| bad_request("field `mode` must be \"single\", \"preload\" or \"preload_bias\""))?,
            };
            if !state.accepts_moves() {
                return Err(bad_state(format!("axis is {}; set_mode works when enabled or degraded", state.name())));
            }
            let active = ctx.status.active_drives.count_ones();
            if mode != Mode::Single && active < 2 {
                return Err(bad_state(format!("mode {} needs 2 active drives, the axis has {active}", mode.name())));
            }
            if mode == ctx.status.mode {
                return unchanged("already in this mode");
            }
            queued(Command::SetMode(mode))
        }
        "status" => {
            only_fields(obj, &["id", "cmd"])?;
            Ok((fields(&[("status", status_json(ctx.status))]), Action::None))
        }
        "subscribe" => {
            only_fields(obj, &["id", "cmd", "rate_hz", "events"])?;
            let rate_hz = match obj.get("rate_hz") {
                None => 10f64.min(ctx.max_rate_hz),
                Some(v) => v.as_f64().ok_or_else(|| bad_request("field `rate_hz` must be a number"))?,
            };
            if !(0.0..=ctx.max_rate_hz).contains(&rate_hz) {
                return Err(Refusal(
                    code::OUT_OF_RANGE,
                    format!("rate_hz {rate_hz} is outside 0..={} (the cycle rate)", ctx.max_rate_hz),
                ));
            }
            let events = match obj.get("events") {
                None => true,
                Some(Value::Bool(b)) => *b,
                Some(_) => return Err(bad_request("field `events` must be true or false")),
            };
            if rate_hz == 0.0 && !events {
                return Err(bad_request("nothing to subscribe to: rate_hz is 0 and events is false"));
            }
            let sub = Subscription { id: id.clone(), rate_hz, events };
            Ok((fields(&[("rate_hz", json!(rate_hz)), ("events", json!(events))]), Action::Subscribe(sub)))
        }
        "unsubscribe" => {
            only_fields(obj, &["id", "cmd"])?;
            Ok((Map::new(), Action::Unsubscribe))
        }
        "config" => {
            only_fields(obj, &["id", "cmd", "format"])?;
            let format = match obj.get("format") {
                None => "json",
                Some(Value::String(s)) if s == "json" || s == "toml" => s.as_str(),
                Some(_) => return Err(bad_request("field `format` must be \"json\" or \"toml\"")),
            };
            let body = if format == "toml" { json!(ctx.config.toml) } else { ctx.config.json.clone() };
            Ok((
                fields(&[("source", json!(ctx.config.source)), ("format", json!(format)), ("config", body)]),
                Action::None,
            ))
        }
        "version" => {
            only_fields(obj, &["id", "cmd"])?;
            Ok((
                fields(&[
                    ("protocol", json!(PROTOCOL_VERSION)),
                    ("version", json!(env!("CARGO_PKG_VERSION"))),
                    ("access", json!(ctx.access.name())),
                ]),
                Action::None,
            ))
        }
        "calibrate" => {
            only_fields(obj, calibration::CALIBRATE_FIELDS)?;
            let spec = calibration::parse_spec(obj).map_err(|e| Refusal(e.code, e.message))?;
            Ok((Map::new(), Action::Calibration(CalRequest::Start(spec))))
        }
        "calibration_status" => {
            only_fields(obj, &["id", "cmd"])?;
            Ok((Map::new(), Action::Calibration(CalRequest::Status)))
        }
        "calibration_cancel" => {
            only_fields(obj, &["id", "cmd"])?;
            Ok((Map::new(), Action::Calibration(CalRequest::Cancel)))
        }
        "calibration_load" => {
            only_fields(obj, &["id", "cmd", "file", "model"])?;
            let file = match obj.get("file") {
                None => return Err(bad_request("missing field `file`")),
                Some(Value::String(s)) if Path::new(s).is_absolute() => PathBuf::from(s),
                Some(Value::String(s)) => {
                    return Err(bad_request(format!("field `file` must be an absolute path, got {s:?}")));
                }
                Some(_) => return Err(bad_request("field `file` must be a string (a path)")),
            };
            let model = match obj.get("model") {
                None => None,
                Some(Value::String(s)) if s == "spline" || s == "mlp" => Some(s.clone()),
                Some(_) => return Err(bad_request("field `model` must be \"spline\" or \"mlp\"")),
            };
            Ok((Map::new(), Action::Calibration(CalRequest::Load { file, model })))
        }
        // COMMANDS and this match list the same names.
        other => Err(Refusal(code::UNKNOWN_CMD, format!("unknown cmd {}", Value::String(other.into())))),
    }
}

/// Unknown fields are refused rather than ignored: a motion command with a misspelt or
/// not-yet-supported option must not run as if the option were absent.
fn only_fields(obj: &Map<String, Value>, allowed: &[&str]) -> Result<(), Refusal> {
    match obj.keys().find(|k| !allowed.contains(&k.as_str())) {
        None => Ok(()),
        Some(k) => Err(bad_request(format!("unknown field {}", Value::String(k.clone())))),
    }
}

fn number(obj: &Map<String, Value>, key: &str) -> Result<Option<f64>, Refusal> {
    match obj.get(key) {
        None => Ok(None),
        Some(v) => v.as_f64().map(Some).ok_or_else(|| bad_request(format!("field `{key}` must be a number"))),
    }
}

fn handle_move(obj: &Map<String, Value>, ctx: &RequestContext<'_>) -> Result<Accepted, Refusal> {
    let Some(position) = number(obj, "position")? else {
        return Err(bad_request("missing field `position`"));
    };
    let to_rad: fn(f64) -> f64 = match obj.get("unit") {
        None => return Err(bad_request("missing field `unit` (\"deg\" or \"rad\")")),
        Some(Value::String(s)) if s == "rad" => |x| x,
        Some(Value::String(s)) if s == "deg" => f64::to_radians,
        Some(Value::String(_)) => return Err(bad_request("field `unit` must be \"deg\" or \"rad\"")),
        Some(_) => return Err(bad_request("field `unit` must be a string")),
    };
    let velocity = number(obj, "velocity")?.map(to_rad);
    let acceleration = number(obj, "acceleration")?.map(to_rad);
    let target_rad = to_rad(position);
    let l = ctx.limits;
    let (min, max) = (l.position_min_rad, l.position_max_rad);
    if !target_rad.is_finite() || target_rad < min || target_rad > max {
        return Err(Refusal(
            code::OUT_OF_RANGE,
            format!(
                "target {target_rad:.6} rad ({:.4} deg) is outside the limits \
                 [{min:.6}, {max:.6}] rad ([{:.4}, {:.4}] deg)",
                target_rad.to_degrees(),
                min.to_degrees(),
                max.to_degrees()
            ),
        ));
    }
    let check = |name: &str, v: Option<f64>, limit: f64, per: &str| -> Result<f64, Refusal> {
        match v {
            None => Ok(limit),
            Some(x) if x.is_finite() && x > 0.0 && x <= limit => Ok(x),
            Some(x) => Err(Refusal(
                code::OUT_OF_RANGE,
                format!(
                    "{name} {x:.6} rad/{per} ({:.4} deg/{per}) must be above 0 and at most the axis limit \
                     {limit:.6} rad/{per} ({:.4} deg/{per})",
                    x.to_degrees(),
                    limit.to_degrees()
                ),
            )),
        }
    };
    let velocity_rad_s = check("velocity", velocity, l.velocity_limit_rad_s, "s")?;
    let accel_rad_s2 = check("acceleration", acceleration, l.accel_limit_rad_s2, "s2")?;
    let state = ctx.status.axis_state;
    if !state.accepts_moves() {
        let hint = match state {
            AxisState::Faulted | AxisState::Holding => " (send fault_reset)",
            AxisState::Disabled => " (send enable)",
            _ => "",
        };
        return Err(Refusal(
            code::NOT_ENABLED,
            format!("axis is {}; moves are accepted only when enabled or degraded{hint}", state.name()),
        ));
    }
    let command = Command::Move {
        target_rad,
        velocity_limit_rad_s: velocity.map_or(0.0, |_| velocity_rad_s),
        accel_limit_rad_s2: acceleration.map_or(0.0, |_| accel_rad_s2),
    };
    Ok((
        fields(&[
            ("target_rad", json!(target_rad)),
            ("velocity_limit_rad_s", json!(velocity_rad_s)),
            ("accel_limit_rad_s2", json!(accel_rad_s2)),
        ]),
        Action::Command(command),
    ))
}

/// Events found by comparing two successive snapshots, as `event` objects.
pub fn events_between(prev: &StatusSnapshot, now: &StatusSnapshot) -> Vec<Value> {
    let mut out = Vec::new();
    let mut push = |kind: &str, mut extra: Value| {
        if let Value::Object(m) = &mut extra {
            m.insert("kind".into(), json!(kind));
            m.insert("cycle".into(), json!(now.cycle));
            m.insert("t_ns".into(), json!(now.t_ns));
        }
        out.push(extra);
    };
    if prev.axis_state != now.axis_state {
        push("axis_state", json!({"from": prev.axis_state.name(), "to": now.axis_state.name()}));
    }
    if prev.mode != now.mode {
        push("mode", json!({"from": prev.mode.name(), "to": now.mode.name()}));
    }
    if prev.last_fault != now.last_fault && now.last_fault.is_some() {
        push("fault", json!({"fault": fault_json(now.last_fault), "policy": now.policy.name()}));
    }
    if prev.target_position_rad.to_bits() != now.target_position_rad.to_bits() {
        push("target", json!({"target_rad": now.target_position_rad}));
    }
    if now.in_position && !prev.in_position {
        push("in_position", json!({"target_rad": now.target_position_rad, "output_rad": now.output_position_rad}));
    }
    let n = usize::from(now.n_drives).min(MAX_DRIVES);
    for i in 0..n {
        let (a, b) = (&prev.drives[i], &now.drives[i]);
        if b.last_emcy != a.last_emcy && b.last_emcy != 0 {
            push("emcy", json!({"node_id": b.node_id, "code": b.last_emcy}));
        }
        let bit = 1u8 << i;
        if prev.active_drives & bit != now.active_drives & bit {
            let kind = if now.active_drives & bit != 0 { "drive_active" } else { "drive_lost" };
            push(kind, json!({"node_id": b.node_id}));
        }
    }
    out
}

/// Parses an angle with a unit into radians: `30deg`, `30 deg`, `30°`, `-5.5deg`, `0.52rad`.
pub fn parse_angle(s: &str) -> Result<f64, String> {
    let t = s.trim();
    let (number, to_rad): (&str, fn(f64) -> f64) = if let Some(n) = t.strip_suffix("deg") {
        (n, f64::to_radians)
    } else if let Some(n) = t.strip_suffix('°') {
        (n, f64::to_radians)
    } else if let Some(n) = t.strip_suffix("rad") {
        (n, |x| x)
    } else if t.parse::<f64>().is_ok() {
        return Err("give a unit: 30deg or 0.52rad".into());
    } else {
        return Err(format!("cannot read angle {t:?}: expected a number and a unit, like 30deg or 0.52rad"));
    };
    let number = number.trim_end();
    // f64::from_str also takes "inf" and "NaN"; an angle must be finite.
    match number.parse::<f64>() {
        Ok(v) if v.is_finite() => Ok(to_rad(v)),
        _ => Err(format!("cannot read angle {t:?}: expected a number and a unit, like 30deg or 0.52rad")),
    }
}

// ---------------------------------------------------------------------------------------------
// Server
// ---------------------------------------------------------------------------------------------

/// Where the server listens.
#[derive(Debug)]
pub enum Listen {
    /// Bind this path (creating its directory, replacing a stale socket).
    Path(PathBuf),
    /// A listener the service manager passed (socket activation); its file is not ours.
    Inherited(std::os::unix::net::UnixListener),
}

/// Everything the server is configured with.
#[derive(Debug, Clone)]
pub struct ServerSettings {
    pub limits: ApiLimits,
    pub api: ApiConfig,
    /// The daemon's uid: always allowed to command.
    pub own_uid: u32,
    /// Control period, for the highest `subscribe` rate.
    pub period_ns: u64,
    pub config: ConfigView,
    /// Send `WATCHDOG=1` this often, and only while the status cycle counter advances.
    pub watchdog_interval: Option<Duration>,
    /// The daemon's calibration job (None: the `calibrat*` commands answer `bad_state`).
    pub calibration: Option<std::sync::Arc<CalibrationService>>,
    /// The recording's request log (`/api/requests`): every request that commands the axis or
    /// is refused, with the client's credentials (None: not recording).
    pub api_log: Option<crate::recorder::ApiLog>,
}

impl ServerSettings {
    /// Defaults for tests and tools: default `[api]`, a 1 ms period, no config, no watchdog.
    pub fn new(limits: ApiLimits) -> Self {
        Self {
            limits,
            api: ApiConfig::default(),
            own_uid: nix::unistd::geteuid().as_raw(),
            period_ns: 1_000_000,
            config: ConfigView::default(),
            watchdog_interval: None,
            calibration: None,
            api_log: None,
        }
    }

    fn max_rate_hz(&self) -> f64 {
        let cycle_hz = 1e9 / self.period_ns.max(1) as f64;
        cycle_hz.min(MAX_TELEMETRY_HZ)
    }
}

/// The running socket server. Dropping it shuts it down, as [`ApiServer::shutdown`] does.
#[derive(Debug)]
pub struct ApiServer {
    socket_path: Option<PathBuf>,
    /// (device, inode) of the socket we bound, so shutdown removes only our own file.
    socket_id: Option<(u64, u64)>,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

/// One connection's subscription.
struct Subscriber {
    conn: u64,
    /// The subscribe request's `id`, already serialised.
    id_json: String,
    period_ns: Option<u64>,
    next_due_ns: u64,
    events: bool,
    out: mpsc::Sender<String>,
    dropped: u64,
}

/// What the connections share. Only ever borrowed inside synchronous code, never across an
/// `.await`, so the `RefCell` cannot be borrowed twice.
struct Shared {
    status: triple_buffer::Output<StatusSnapshot>,
    commands: rtrb::Producer<Command>,
    settings: ServerSettings,
    subscribers: Vec<Subscriber>,
    active: usize,
    next_conn: u64,
}

/// Starts the API server.
///
/// With [`Listen::Path`] it creates the parent directory, replaces a stale socket file (one
/// nobody answers on), binds, sets the file mode to 0660 and the group from `[api]`. Then it
/// starts the `tandem-api` thread.
pub fn spawn(
    listen: Listen,
    status: triple_buffer::Output<StatusSnapshot>,
    commands: rtrb::Producer<Command>,
    settings: ServerSettings,
) -> Result<ApiServer, ApiError> {
    let runtime =
        tokio::runtime::Builder::new_current_thread().enable_io().enable_time().build().map_err(ApiError::Thread)?;
    let (listener, socket_path, socket_id) = match listen {
        Listen::Inherited(std_listener) => {
            std_listener.set_nonblocking(true).map_err(ApiError::Inherited)?;
            let _entered = runtime.enter();
            let l = UnixListener::from_std(std_listener).map_err(ApiError::Inherited)?;
            (l, None, None)
        }
        Listen::Path(path) => {
            let (l, id) = bind(&runtime, &path, settings.api.socket_group)?;
            (l, Some(path), id)
        }
    };
    let remove_ours = |p: &Option<PathBuf>| {
        if let Some(p) = p {
            let _ = std::fs::remove_file(p);
        }
    };

    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel();
    let shared = Shared { status, commands, settings, subscribers: Vec::new(), active: 0, next_conn: 0 };
    let thread = std::thread::Builder::new().name("tandem-api".into()).spawn(move || {
        let local = tokio::task::LocalSet::new();
        local.block_on(&runtime, serve(listener, shared, stop_rx));
        // Dropping the LocalSet here drops every connection task, closing their sockets.
    });
    let thread = match thread {
        Ok(t) => t,
        Err(e) => {
            remove_ours(&socket_path);
            return Err(ApiError::Thread(e));
        }
    };
    match &socket_path {
        Some(p) => tracing::info!(socket = %p.display(), "API listening"),
        None => tracing::info!("API listening on the socket passed by the service manager"),
    }
    Ok(ApiServer { socket_path, socket_id, stop: Some(stop_tx), thread: Some(thread) })
}

type Bound = (UnixListener, Option<(u64, u64)>);

fn bind(runtime: &tokio::runtime::Runtime, path: &Path, group: Option<u32>) -> Result<Bound, ApiError> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|source| ApiError::CreateDir { path: dir.to_path_buf(), source })?;
    }
    remove_stale_socket(path)?;
    let listener = {
        // Registering the listener needs the runtime's reactor.
        let _entered = runtime.enter();
        UnixListener::bind(path).map_err(|source| ApiError::Bind { path: path.into(), source })?
    };
    // Owner and group only. Between bind and this call the file has the umask's mode; the
    // umask is process-wide, so it is not changed here to narrow that window. The peer
    // credential check guards that window too.
    if let Err(source) = std::fs::set_permissions(path, std::fs::Permissions::from_mode(SOCKET_MODE)) {
        let _ = std::fs::remove_file(path);
        return Err(ApiError::SetMode { path: path.into(), source });
    }
    if let Some(gid) = group
        && let Err(source) = nix::unistd::chown(path, None, Some(nix::unistd::Gid::from_raw(gid)))
    {
        let _ = std::fs::remove_file(path);
        return Err(ApiError::SetGroup { path: path.into(), gid, source });
    }
    let socket_id = std::fs::symlink_metadata(path).ok().map(|m| (m.dev(), m.ino()));
    Ok((listener, socket_id))
}

/// Removes `path` if it is a socket nobody answers on. A live daemon is an error, and so is any
/// file that is not a socket: we never delete something we did not make.
fn remove_stale_socket(path: &Path) -> Result<(), ApiError> {
    let meta = match std::fs::symlink_metadata(path) {
        Ok(m) => m,
        Err(e) if e.kind() == io::ErrorKind::NotFound => return Ok(()),
        Err(source) => {
            return Err(ApiError::Probe { path: path.into(), source });
        }
    };
    if !meta.file_type().is_socket() {
        return Err(ApiError::NotASocket { path: path.into() });
    }
    match std::os::unix::net::UnixStream::connect(path) {
        Ok(_) => Err(ApiError::AlreadyListening { path: path.into() }),
        Err(e) if e.kind() == io::ErrorKind::ConnectionRefused => {
            tracing::info!(socket = %path.display(), "removing stale socket");
            std::fs::remove_file(path).map_err(|source| ApiError::RemoveStale { path: path.into(), source })
        }
        Err(source) => Err(ApiError::Probe { path: path.into(), source }),
    }
}

impl ApiServer {
    /// The socket file this server bound; `None` for a socket passed by the service manager.
    pub fn socket_path(&self) -> Option<&Path> {
        self.socket_path.as_deref()
    }

    /// Stops accepting, closes every connection, joins the thread and removes the socket file.
    pub fn shutdown(mut self) {
        self.stop_now();
    }

    fn stop_now(&mut self) {
        if let Some(stop) = self.stop.take() {
            // Err means the thread already ended; joining below reports why.
            let _ = stop.send(());
        }
        if let Some(thread) = self.thread.take()
            && thread.join().is_err()
        {
            tracing::error!("the API thread panicked");
        }
        if let (Some(id), Some(path)) = (self.socket_id.take(), &self.socket_path) {
            let ours = std::fs::symlink_metadata(path).map(|m| (m.dev(), m.ino()) == id).unwrap_or(false);
            if ours && let Err(e) = std::fs::remove_file(path) {
                tracing::warn!(socket = %path.display(), "cannot remove socket: {e}");
            }
        }
    }
}

impl Drop for ApiServer {
    fn drop(&mut self) {
        self.stop_now();
    }
}

/// Frees the client slot and the subscription when a connection task ends, however it ends.
struct ClientSlot {
    shared: Rc<RefCell<Shared>>,
    conn: u64,
}

impl Drop for ClientSlot {
    fn drop(&mut self) {
        // Connection tasks never hold a borrow across an await, so this cannot collide.
        if let Ok(mut s) = self.shared.try_borrow_mut() {
            s.active = s.active.saturating_sub(1);
            let conn = self.conn;
            s.subscribers.retain(|sub| sub.conn != conn);
        }
    }
}

/// The peer's groups: the primary one from SO_PEERCRED, then the supplementary ones from
/// `/proc/<pid>/status` when that can be read.
fn peer_groups(gid: u32, pid: Option<i32>) -> Vec<u32> {
    let mut gids = vec![gid];
    if let Some(pid) = pid
        && let Ok(text) = std::fs::read_to_string(format!("/proc/{pid}/status"))
        && let Some(line) = text.lines().find_map(|l| l.strip_prefix("Groups:"))
    {
        gids.extend(line.split_whitespace().filter_map(|g| g.parse::<u32>().ok()));
    }
    gids
}

async fn serve(listener: UnixListener, shared: Shared, mut stop: tokio::sync::oneshot::Receiver<()>) {
    let watchdog = shared.settings.watchdog_interval;
    let shared = Rc::new(RefCell::new(shared));
    let wake_sampler = Rc::new(tokio::sync::Notify::new());
    tokio::task::spawn_local(sampler(Rc::clone(&shared), Rc::clone(&wake_sampler)));
    if let Some(interval) = watchdog {
        tokio::task::spawn_local(watchdog_task(Rc::clone(&shared), interval));
    }
    let refused_logged = Cell::new(0u64);
    loop {
        tokio::select! {
            // Fires on shutdown, and also if the ApiServer vanished without sending.
            _ = &mut stop => break,
            accepted = listener.accept() => match accepted {
                Ok((stream, _)) => {
                    let (api, own_uid, max_clients, active) = {
                        let s = shared.borrow();
                        (s.settings.api.clone(), s.settings.own_uid, s.settings.api.max_clients, s.active)
                    };
                    if active >= max_clients {
                        tracing::warn!("refusing client: {max_clients} already connected");
                        let msg = format!("too many clients ({max_clients} connected); try again later");
                        tokio::task::spawn_local(refuse(stream, code::BUSY, msg));
                        continue;
                    }
                    let peer = stream.peer_cred().ok().map(|c| Peer { uid: c.uid(), gid: c.gid(), pid: c.pid() });
                    let access = match stream.peer_cred() {
                        Ok(cred) => {
                            let gids = if api.uses_groups() { peer_groups(cred.gid(), cred.pid()) } else { vec![cred.gid()] };
                            match api.access(cred.uid(), &gids, own_uid) {
                                Some(a) => Ok(a),
                                None => Err(format!("uid {} (gid {}) is not allowed to use this socket", cred.uid(), cred.gid())),
                            }
                        }
                        Err(e) => Err(format!("cannot read the peer's credentials: {e}")),
                    };
                    let access = match access {
                        Ok(a) => a,
                        Err(msg) => {
                            // A flood of refused connections must not flood the journal.
                            let n = refused_logged.get() + 1;
                            refused_logged.set(n);
                            if n <= 10 || n.is_power_of_two() {
                                tracing::warn!("refusing client ({n} refused so far): {msg}");
                            }
                            tokio::task::spawn_local(refuse(stream, code::FORBIDDEN, msg));
                            continue;
                        }
                    };
                    let conn = {
                        let mut s = shared.borrow_mut();
                        s.active += 1;
                        s.next_conn += 1;
                        s.next_conn
                    };
                    let slot = ClientSlot { shared: Rc::clone(&shared), conn };
                    tokio::task::spawn_local(connection(stream, Rc::clone(&shared), slot, access, peer, Rc::clone(&wake_sampler)));
                }
                Err(e) => {
                    tracing::warn!("accept failed: {e}");
                    tokio::time::sleep(ACCEPT_BACKOFF).await;
                }
            },
        }
    }
    tracing::debug!("API stopped accepting");
}

async fn refuse(mut stream: UnixStream, code: &'static str, message: String) {
    let line = format!("{}\n", error_reply(&Value::Null, code, &message));
    let _ = tokio::time::timeout(WRITE_TIMEOUT, stream.write_all(line.as_bytes())).await;
    let _ = stream.shutdown().await;
}

/// Writes queued lines to the client; ends (closing the connection) when the client does not
/// take a line within [`WRITE_TIMEOUT`] or the socket fails.
async fn writer(mut half: tokio::net::unix::OwnedWriteHalf, mut lines: mpsc::Receiver<String>) {
    while let Some(line) = lines.recv().await {
        match tokio::time::timeout(WRITE_TIMEOUT, half.write_all(line.as_bytes())).await {
            Ok(Ok(())) => {}
            Ok(Err(e)) => {
                tracing::debug!("client write failed: {e}");
                return;
            }
            Err(_) => {
                tracing::warn!("client did not read within {} s; closing", WRITE_TIMEOUT.as_secs());
                return;
            }
        }
    }
}

async fn connection(
    stream: UnixStream,
    shared: Rc<RefCell<Shared>>,
    slot: ClientSlot,
    access: Access,
    peer: Option<Peer>,
    wake_sampler: Rc<tokio::sync::Notify>,
) {
    let (read_half, write_half) = stream.into_split();
    let queue = shared.borrow().settings.api.subscriber_queue;
    let (out, out_rx) = mpsc::channel::<String>(queue);
    let mut writer_task = tokio::task::spawn_local(writer(write_half, out_rx));
    let mut lines = LineReader::new(tokio::io::BufReader::new(read_half), MAX_LINE_BYTES);
    let mut writer_done = false;
    loop {
        let read = tokio::select! {
            r = lines.next_line() => r,
            _ = &mut writer_task => {
                writer_done = true;
                break;
            }
        };
        let reply = match read {
            Ok(ReadLine::Eof) => break,
            Err(e) => {
                tracing::debug!("client read failed: {e}");
                break;
            }
            Ok(ReadLine::TooLarge) => error_reply(
                &Value::Null,
                code::TOO_LARGE,
                &format!("request line longer than {MAX_LINE_BYTES} bytes; discarded"),
            ),
            Ok(ReadLine::Line(bytes)) => match std::str::from_utf8(&bytes) {
                Err(_) => error_reply(&Value::Null, code::BAD_JSON, "request is not valid UTF-8"),
                // A blank line is not a request: no reply, so `socat` users can press Enter.
                Ok(s) if s.trim().is_empty() => continue,
                Ok(s) => {
                    let reply = answer(s, &shared, slot.conn, access, &out, &wake_sampler);
                    log_request(&shared.borrow(), slot.conn, peer, s, &reply);
                    reply
                }
            },
        };
        // Replies are never dropped: this waits for room in this client's own queue.
        if out.send(format!("{reply}\n")).await.is_err() {
            break;
        }
    }
    // The subscription holds a sender too: remove it, or the writer would wait forever.
    shared.borrow_mut().subscribers.retain(|sub| sub.conn != slot.conn);
    drop(out);
    if !writer_done {
        // Let queued replies go out (bounded by the writer's own timeout), then close.
        let _ = writer_task.await;
    }
    drop(slot);
}

/// The client at the other end of a connection (SO_PEERCRED).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Peer {
    uid: u32,
    gid: u32,
    pid: Option<i32>,
}

/// Logs a request to the recording when it commands the axis or was refused; status queries
/// (the bulk of the traffic) are not logged.
fn log_request(shared: &Shared, conn: u64, peer: Option<Peer>, line: &str, reply: &Value) {
    let Some(log) = shared.settings.api_log.as_ref() else { return };
    let ok = reply.get("ok") == Some(&Value::Bool(true));
    if ok {
        let cmd = serde_json::from_str::<Value>(line)
            .ok()
            .and_then(|v| v.get("cmd").and_then(Value::as_str).map(str::to_owned));
        let commands = cmd.is_some_and(|c| COMMANDS.iter().any(|(name, needs)| *needs && *name == c));
        if !commands {
            return;
        }
    }
    let mut request = line.trim_end().to_owned();
    if request.len() > crate::recorder::ApiRecord::MAX_REQUEST_BYTES {
        let mut cut = crate::recorder::ApiRecord::MAX_REQUEST_BYTES;
        while !request.is_char_boundary(cut) {
            cut -= 1;
        }
        request.truncate(cut);
    }
    let error = reply.get("error");
    let text = |k: &str| error.and_then(|e| e.get(k)).and_then(Value::as_str).map(str::to_owned);
    log.push(crate::recorder::ApiRecord {
        t_ns: tandem_drivers::clock::monotonic_now_ns(),
        conn,
        uid: peer.map_or(u32::MAX, |p| p.uid),
        gid: peer.map_or(u32::MAX, |p| p.gid),
        pid: peer.and_then(|p| p.pid),
        request,
        reply: if ok { "ok".to_owned() } else { text("code").unwrap_or_else(|| "error".to_owned()) },
        message: text("message"),
    });
}

/// Answers one request: reads the latest snapshot, parses, and carries out the action.
fn answer(
    line: &str,
    shared: &RefCell<Shared>,
    conn: u64,
    access: Access,
    out: &mpsc::Sender<String>,
    wake_sampler: &tokio::sync::Notify,
) -> Value {
    let mut guard = shared.borrow_mut();
    let s = &mut *guard;
    let status = *s.status.read();
    let ctx = RequestContext {
        status: &status,
        limits: &s.settings.limits,
        access,
        max_rate_hz: s.settings.max_rate_hz(),
        config: &s.settings.config,
    };
    let (reply, action) = handle_request(line, &ctx);
    let cal = s.settings.calibration.as_deref();
    match action {
        Action::None => reply,
        Action::Calibration(req) => {
            let id = reply.get("id").cloned().unwrap_or(Value::Null);
            calibration_reply(cal, req, &status, &id)
        }
        Action::Command(command)
            if cal.is_some_and(CalibrationService::moving) && !allowed_while_calibrating(&command) =>
        {
            let id = reply.get("id").cloned().unwrap_or(Value::Null);
            error_reply(
                &id,
                code::BAD_STATE,
                "a calibration job is moving the axis; calibration_cancel (or stop) ends it first",
            )
        }
        Action::Command(command) => {
            if let Some(c) = cal
                && allowed_while_calibrating(&command)
            {
                c.cancel_quietly();
            }
            match s.commands.push(command) {
                Ok(()) => reply,
                Err(rtrb::PushError::Full(_)) => {
                    let id = reply.get("id").cloned().unwrap_or(Value::Null);
                    error_reply(
                        &id,
                        code::BUSY,
                        "command queue is full; the control thread has not caught up, try again",
                    )
                }
            }
        }
        Action::Subscribe(sub) => {
            s.subscribers.retain(|x| x.conn != conn);
            let period_ns = (sub.rate_hz > 0.0).then(|| (1e9 / sub.rate_hz) as u64);
            s.subscribers.push(Subscriber {
                conn,
                id_json: sub.id.to_string(),
                period_ns,
                next_due_ns: 0,
                events: sub.events,
                out: out.clone(),
                dropped: 0,
            });
            wake_sampler.notify_one();
            reply
        }
        Action::Unsubscribe => {
            s.subscribers.retain(|x| x.conn != conn);
            reply
        }
    }
}

/// Stop, quick stop and disable also end a calibration job; everything else that moves the
/// axis waits until it is over.
fn allowed_while_calibrating(command: &Command) -> bool {
    matches!(command, Command::Stop | Command::QuickStop | Command::Disable)
}

/// Answers a calibration request through the service.
fn calibration_reply(cal: Option<&CalibrationService>, req: CalRequest, status: &StatusSnapshot, id: &Value) -> Value {
    let Some(cal) = cal else {
        return error_reply(id, code::BAD_STATE, "this server has no calibration service");
    };
    let r = match req {
        CalRequest::Start(spec) => cal.start(spec, status),
        CalRequest::Status => Ok(cal.status()),
        CalRequest::Cancel => cal.cancel(),
        CalRequest::Load { file, model } => cal.load(&file, model.as_deref()),
    };
    match r {
        Ok(fields) => ok_reply(id, fields),
        Err(e) => error_reply(id, e.code, &e.message),
    }
}

/// Samples the latest snapshot once per cycle (at most once per ms) while anyone subscribes,
/// and fans telemetry and events out to the subscribers' queues without waiting.
async fn sampler(shared: Rc<RefCell<Shared>>, wake: Rc<tokio::sync::Notify>) {
    let period_ns = shared.borrow().settings.period_ns.max(1_000_000);
    let mut interval = tokio::time::interval(Duration::from_nanos(period_ns));
    interval.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let mut prev: Option<StatusSnapshot> = None;
    loop {
        if shared.borrow().subscribers.is_empty() {
            prev = None;
            wake.notified().await;
            continue;
        }
        interval.tick().await;
        let mut guard = shared.borrow_mut();
        let s = &mut *guard;
        let now = *s.status.read();
        let Some(before) = prev.replace(now) else { continue };
        if before.cycle == now.cycle {
            continue;
        }
        let events: Vec<String> = events_between(&before, &now).iter().map(Value::to_string).collect();
        let half_cycle = s.settings.period_ns / 2;
        let mut status_text: Option<String> = None;
        for sub in &mut s.subscribers {
            if sub.events {
                for e in &events {
                    let line = format!("{{\"id\":{},\"dropped\":{},\"event\":{e}}}\n", sub.id_json, sub.dropped);
                    if sub.out.try_send(line).is_err() {
                        sub.dropped += 1;
                    }
                }
            }
            if let Some(p) = sub.period_ns
                && now.t_ns + half_cycle >= sub.next_due_ns
            {
                // At most one early message after a stall; the long-run rate stays the one asked.
                sub.next_due_ns = (sub.next_due_ns + p).max(now.t_ns + p / 2);
                let text = status_text.get_or_insert_with(|| status_json(&now).to_string());
                let line = format!("{{\"id\":{},\"dropped\":{},\"telemetry\":{text}}}\n", sub.id_json, sub.dropped);
                if sub.out.try_send(line).is_err() {
                    sub.dropped += 1;
                }
            }
        }
    }
}

/// Decides each watchdog ping: only when the control cycle counter moved since the last one.
#[derive(Debug, Default)]
pub struct WatchdogGate {
    last_cycle: Option<u64>,
    stalled: bool,
}

impl WatchdogGate {
    /// `true` when a ping should go out for this reading of the cycle counter.
    pub fn check(&mut self, cycle: u64) -> bool {
        let moved = self.last_cycle.is_some_and(|last| cycle > last);
        self.last_cycle = Some(cycle);
        moved
    }
}

async fn watchdog_task(shared: Rc<RefCell<Shared>>, interval: Duration) {
    let mut gate = WatchdogGate::default();
    let mut ticker = tokio::time::interval(interval);
    ticker.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        ticker.tick().await;
        let cycle = shared.borrow_mut().status.read().cycle;
        if gate.check(cycle) {
            if gate.stalled {
                tracing::info!("control thread cycling again at cycle {cycle}; watchdog pings resume");
                gate.stalled = false;
            }
            if let Err(e) = sd_notify::notify(&[sd_notify::NotifyState::Watchdog]) {
                tracing::warn!("cannot send the watchdog ping: {e}");
            }
        } else if cycle > 0 && !gate.stalled {
            tracing::error!("control thread stalled at cycle {cycle}; withholding the watchdog ping");
            gate.stalled = true;
        }
    }
}

enum ReadLine {
    Line(Vec<u8>),
    /// The line passed the limit; the rest of it will be skipped before the next line.
    TooLarge,
    /// End of stream. A partial last line without a newline is dropped, not executed: the
    /// client went away mid-request.
    Eof,
}

/// Reads newline-terminated lines with a length bound, never buffering more than the bound.
struct LineReader<R> {
    inner: R,
    max: usize,
    buf: Vec<u8>,
    discarding: bool,
}

impl<R: AsyncBufRead + Unpin> LineReader<R> {
    fn new(inner: R, max: usize) -> Self {
        Self { inner, max, buf: Vec::new(), discarding: false }
    }

    async fn next_line(&mut self) -> io::Result<ReadLine> {
        loop {
            let available = self.inner.fill_buf().await?;
            if available.is_empty() {
                self.buf.clear();
                return Ok(ReadLine::Eof);
            }
            let newline = available.iter().position(|&b| b == b'\n');
            let take = newline.unwrap_or(available.len());
            if self.discarding {
                self.inner.consume(newline.map_or(take, |i| i + 1));
                if newline.is_some() {
                    self.discarding = false;
                }
                continue;
            }
            if self.buf.len() + take > self.max {
                self.buf.clear();
                self.discarding = true;
                // Leave the bytes to the discarding branch, which also finds the newline.
                return Ok(ReadLine::TooLarge);
            }
            self.buf.extend_from_slice(&available[..take]);
            match newline {
                Some(i) => {
                    self.inner.consume(i + 1);
                    if self.buf.last() == Some(&b'\r') {
                        self.buf.pop();
                    }
                    return Ok(ReadLine::Line(std::mem::take(&mut self.buf)));
                }
                None => self.inner.consume(take),
            }
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Client
// ---------------------------------------------------------------------------------------------

/// A blocking client for one connection. One request is outstanding at a time; stream
/// messages (telemetry, events) that arrive while it waits for a reply are kept for
/// [`Client::next_message`].
#[derive(Debug)]
pub struct Client {
    reader: BufReader<std::os::unix::net::UnixStream>,
    writer: std::os::unix::net::UnixStream,
    next_id: u64,
    pending: VecDeque<Value>,
    /// Set after a timeout or a broken reply: a late reply could still arrive and be taken for
    /// the answer to the next request, so the connection is not used again.
    poisoned: bool,
}

impl Client {
    /// Connects with a read timeout of [`CLIENT_TIMEOUT`].
    pub fn connect(path: &Path) -> Result<Client, ApiError> {
        let connect_error = |source| ApiError::Connect { path: path.into(), source };
        let stream = std::os::unix::net::UnixStream::connect(path).map_err(connect_error)?;
        stream.set_read_timeout(Some(CLIENT_TIMEOUT)).map_err(connect_error)?;
        stream.set_write_timeout(Some(CLIENT_TIMEOUT)).map_err(connect_error)?;
        let writer = stream.try_clone().map_err(connect_error)?;
        Ok(Client { reader: BufReader::new(stream), writer, next_id: 1, pending: VecDeque::new(), poisoned: false })
    }

    /// Changes the read and write timeout.
    pub fn set_timeout(&mut self, timeout: Duration) -> Result<(), ApiError> {
        self.reader.get_ref().set_read_timeout(Some(timeout)).map_err(ApiError::Io)?;
        self.writer.set_write_timeout(Some(timeout)).map_err(ApiError::Io)
    }

    /// Sends one request and returns the reply as the daemon sent it, `"ok": false` included.
    pub fn request(&mut self, req: &Value) -> Result<Value, ApiError> {
        if self.poisoned {
            return Err(ApiError::BadReply("connection unusable after an earlier timeout or bad reply".into()));
        }
        let result = self.exchange(req);
        if matches!(result, Err(ApiError::Timeout | ApiError::BadReply(_) | ApiError::Io(_))) {
            self.poisoned = true;
        }
        result
    }

    fn read_value(&mut self) -> Result<Value, ApiError> {
        let mut line = String::new();
        let n = self.reader.read_line(&mut line).map_err(map_io_error)?;
        if n == 0 || !line.ends_with('\n') {
            return Err(ApiError::Closed);
        }
        serde_json::from_str(&line).map_err(|e| ApiError::BadReply(e.to_string()))
    }

    fn exchange(&mut self, req: &Value) -> Result<Value, ApiError> {
        let line = format!("{req}\n");
        if let Err(e) = self.writer.write_all(line.as_bytes()) {
            // A refused connection (`forbidden`, `busy`) is closed right after its one line;
            // that line is still worth more than the broken pipe.
            return self.read_value().map_err(|_| map_io_error(e));
        }
        loop {
            let v = self.read_value()?;
            if v.get("ok").is_some() {
                return Ok(v);
            }
            if self.pending.len() >= CLIENT_PENDING_MAX {
                self.pending.pop_front();
            }
            self.pending.push_back(v);
        }
    }

    /// The next stream message (`telemetry` or `event`), waiting up to the read timeout.
    pub fn next_message(&mut self) -> Result<Value, ApiError> {
        if let Some(v) = self.pending.pop_front() {
            return Ok(v);
        }
        loop {
            let v = self.read_value()?;
            if v.get("ok").is_none() {
                return Ok(v);
            }
        }
    }

    /// Sends `cmd` with `fields` and a fresh `id`, checks the echo and turns `"ok": false`
    /// into [`ApiError::Refused`].
    pub fn call(&mut self, cmd: &str, fields: Value) -> Result<Value, ApiError> {
        let id = self.next_id;
        self.next_id += 1;
        let mut req = match fields {
            Value::Object(m) => m,
            _ => Map::new(),
        };
        req.insert("cmd".into(), json!(cmd));
        req.insert("id".into(), json!(id));
        let reply = self.request(&Value::Object(req))?;
        // A connection-level refusal (`busy` with too many clients, `forbidden`) comes before
        // any request is read, so it carries no id.
        if reply.get("id") == Some(&Value::Null) && reply.get("ok") == Some(&Value::Bool(false)) {
            self.poisoned = true;
            return check_ok(reply);
        }
        if reply.get("id") != Some(&json!(id)) {
            self.poisoned = true;
            return Err(ApiError::BadReply(format!("reply id does not match request id {id}")));
        }
        check_ok(reply)
    }

    /// The `status` object (see [`status_json`]).
    pub fn status(&mut self) -> Result<Value, ApiError> {
        let mut reply = self.call("status", json!({}))?;
        match reply.get_mut("status") {
            Some(status @ Value::Object(_)) => Ok(status.take()),
            _ => Err(ApiError::BadReply("status reply has no status object".into())),
        }
    }

    /// Commands a move to `target_rad` and returns the target the daemon accepted.
    pub fn move_to(&mut self, target_rad: f64) -> Result<f64, ApiError> {
        let reply = self.call("move", json!({"position": target_rad, "unit": "rad"}))?;
        reply
            .get("target_rad")
            .and_then(Value::as_f64)
            .ok_or_else(|| ApiError::BadReply("move reply has no target_rad".into()))
    }

    /// Starts a subscription; messages then come from [`Client::next_message`].
    pub fn subscribe(&mut self, rate_hz: f64, events: bool) -> Result<Value, ApiError> {
        self.call("subscribe", json!({"rate_hz": rate_hz, "events": events}))
    }

    /// The daemon's `version` reply: `(protocol, version)`.
    pub fn version(&mut self) -> Result<(u64, String), ApiError> {
        let reply = self.call("version", json!({}))?;
        let protocol = reply.get("protocol").and_then(Value::as_u64);
        let version = reply.get("version").and_then(Value::as_str);
        match (protocol, version) {
            (Some(p), Some(v)) => Ok((p, v.to_owned())),
            _ => Err(ApiError::BadReply("version reply lacks protocol or version".into())),
        }
    }

    /// Raw access for tests that send bytes the protocol must survive.
    pub fn raw_writer(&mut self) -> &mut std::os::unix::net::UnixStream {
        &mut self.writer
    }
}

/// Passes an `"ok": true` reply through and turns an error reply into [`ApiError::Refused`].
pub fn check_ok(reply: Value) -> Result<Value, ApiError> {
    match reply.get("ok") {
        Some(Value::Bool(true)) => Ok(reply),
        Some(Value::Bool(false)) => {
            let error = reply.get("error");
            let field = |name: &str| error.and_then(|e| e.get(name)).and_then(Value::as_str).unwrap_or("?").to_owned();
            Err(ApiError::Refused { code: field("code"), message: field("message") })
        }
        _ => Err(ApiError::BadReply("reply has no boolean \"ok\"".into())),
    }
}

fn map_io_error(e: io::Error) -> ApiError {
    match e.kind() {
        io::ErrorKind::WouldBlock | io::ErrorKind::TimedOut => ApiError::Timeout,
        io::ErrorKind::BrokenPipe
        | io::ErrorKind::ConnectionReset
        | io::ErrorKind::ConnectionAborted
        | io::ErrorKind::UnexpectedEof => ApiError::Closed,
        _ => ApiError::Io(e),
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use crate::telemetry::{DriveStatus, Mode};
    use proptest::prelude::*;
    use std::os::unix::net::UnixStream as StdStream;
    use std::sync::atomic::{AtomicU32, Ordering};
    use tandem_drivers::cia402::State402;

    const LIMITS: ApiLimits = ApiLimits {
        position_min_rad: -std::f64::consts::PI,
        position_max_rad: std::f64::consts::PI,
        velocity_limit_rad_s: 3.0,
        accel_limit_rad_s2: 30.0,
    };

    fn enabled() -> StatusSnapshot {
        let mut s = StatusSnapshot {
            cycle: 42,
            t_ns: 1_000_000,
            axis_state: AxisState::Enabled,
            mode: Mode::PreloadBias,
            output_position_rad: 0.25,
            target_position_rad: 0.5,
            setpoint_rad: 0.3,
            delta_rad: 0.01,
            in_position: false,
            n_drives: 2,
            missed_frames_total: 3,
            recorder_dropped: 4,
            active_drives: 0b11,
            ..Default::default()
        };
        s.drives[0] =
            DriveStatus { node_id: 1, position_rad: 0.24, torque_nm: 1.5, state: State402::default(), last_emcy: 0 };
        s.drives[1] =
            DriveStatus { node_id: 2, position_rad: 0.26, torque_nm: -1.5, state: State402::default(), last_emcy: 0 };
        s
    }

    fn req_in(line: &str, s: &StatusSnapshot, access: Access) -> (Value, Option<Command>) {
        let config = ConfigView::default();
        let ctx = RequestContext { status: s, limits: &LIMITS, access, max_rate_hz: 1000.0, config: &config };
        let (reply, action) = handle_request(line, &ctx);
        let cmd = match action {
            Action::Command(c) => Some(c),
            _ => None,
        };
        (reply, cmd)
    }

    fn req(line: &str) -> (Value, Option<Command>) {
        req_in(line, &enabled(), Access::Command)
    }

    fn error_code(reply: &Value) -> &str {
        assert_eq!(reply["ok"], false, "{reply}");
        reply["error"]["code"].as_str().unwrap()
    }

    fn error_message(reply: &Value) -> &str {
        reply["error"]["message"].as_str().unwrap()
    }

    #[test]
    fn move_in_degrees_is_accepted_and_echoes_id() {
        let (reply, cmd) = req(r#"{"id":"a1","cmd":"move","position":30.0,"unit":"deg"}"#);
        let target = 30f64.to_radians();
        assert_eq!(
            reply,
            json!({"ok": true, "id": "a1", "target_rad": target, "velocity_limit_rad_s": 3.0, "accel_limit_rad_s2": 30.0})
        );
        assert_eq!(cmd, Some(Command::move_to(target)));
    }

    #[test]
    fn move_in_radians_and_at_the_limits_is_accepted() {
        let (reply, cmd) = req(r#"{"cmd":"move","position":-0.5,"unit":"rad"}"#);
        assert_eq!(reply["ok"], true);
        assert_eq!(reply["id"], Value::Null);
        assert_eq!(cmd, Some(Command::move_to(-0.5)));
        for edge in [LIMITS.position_min_rad, LIMITS.position_max_rad] {
            let line = json!({"cmd": "move", "position": edge, "unit": "rad"}).to_string();
            let (reply, cmd) = req(&line);
            assert_eq!(reply["ok"], true, "{reply}");
            assert_eq!(cmd, Some(Command::move_to(edge)));
        }
    }

    #[test]
    fn move_out_of_range() {
        for line in [
            r#"{"id":1,"cmd":"move","position":181,"unit":"deg"}"#,
            r#"{"id":1,"cmd":"move","position":-3.2,"unit":"rad"}"#,
            r#"{"id":1,"cmd":"move","position":1e300,"unit":"deg"}"#,
        ] {
            let (reply, cmd) = req(line);
            assert_eq!(error_code(&reply), "out_of_range", "{line}");
            assert_eq!(reply["id"], 1);
            assert!(error_message(&reply).contains("limits"));
            assert_eq!(cmd, None);
        }
    }

    #[test]
    fn move_refused_when_not_enabled_names_the_state() {
        let mut s = enabled();
        s.axis_state = AxisState::Faulted;
        let (reply, cmd) = req_in(r#"{"id":5,"cmd":"move","position":1,"unit":"deg"}"#, &s, Access::Command);
        assert_eq!(error_code(&reply), "not_enabled");
        assert!(error_message(&reply).contains("faulted"));
        assert_eq!(reply["id"], 5);
        assert_eq!(cmd, None);
    }

    #[test]
    fn bad_request_names_the_field() {
        let cases = [
            (r#"{"position":1,"unit":"deg"}"#, "`cmd`"),
            (r#"{"cmd":7}"#, "`cmd`"),
            (r#"{"cmd":"move","unit":"deg"}"#, "`position`"),
            (r#"{"cmd":"move","position":"30","unit":"deg"}"#, "`position`"),
            (r#"{"cmd":"move","position":30}"#, "`unit`"),
            (r#"{"cmd":"move","position":30,"unit":5}"#, "`unit`"),
            (r#"{"cmd":"move","position":30,"unit":"grad"}"#, "`unit`"),
            (r#"{"cmd":"move","position":30,"unit":"deg","speed":2}"#, "\"speed\""),
            (r#"{"cmd":"move","position":30,"unit":"deg","velocity":"fast"}"#, "`velocity`"),
            (r#"{"cmd":"set_mode"}"#, "`mode`"),
            (r#"{"cmd":"set_mode","mode":"turbo"}"#, "`mode`"),
            (r#"{"cmd":"subscribe","rate_hz":"10"}"#, "`rate_hz`"),
            (r#"{"cmd":"subscribe","events":1}"#, "`events`"),
            (r#"{"cmd":"subscribe","rate_hz":0,"events":false}"#, "nothing"),
            (r#"{"cmd":"config","format":"yaml"}"#, "`format`"),
            (r#"{"cmd":"status","verbose":true}"#, "\"verbose\""),
            (r#"[1,2]"#, "object"),
            (r#""status""#, "object"),
        ];
        for (line, field) in cases {
            let (reply, cmd) = req(line);
            assert_eq!(error_code(&reply), "bad_request", "{line}");
            assert!(error_message(&reply).contains(field), "{line}: {}", error_message(&reply));
            assert_eq!(cmd, None);
        }
    }

    #[test]
    fn bad_json_and_unknown_cmd() {
        let (reply, _) = req(r#"{"cmd":"status""#);
        assert_eq!(error_code(&reply), "bad_json");
        assert_eq!(reply["id"], Value::Null);
        let (reply, _) = req("");
        assert_eq!(error_code(&reply), "bad_json");
        let (reply, cmd) = req(r#"{"id":[1],"cmd":"launch"}"#);
        assert_eq!(error_code(&reply), "unknown_cmd");
        assert_eq!(reply["id"], json!([1]));
        assert!(error_message(&reply).contains("launch"));
        assert_eq!(cmd, None);
    }

    #[test]
    fn move_with_velocity_and_acceleration_in_the_request_unit() {
        let (reply, cmd) = req(r#"{"cmd":"move","position":30,"unit":"deg","velocity":90,"acceleration":900}"#);
        assert_eq!(reply["ok"], true, "{reply}");
        assert_eq!(
            cmd,
            Some(Command::Move {
                target_rad: 30f64.to_radians(),
                velocity_limit_rad_s: 90f64.to_radians(),
                accel_limit_rad_s2: 900f64.to_radians()
            })
        );
        for line in [
            r#"{"id":3,"cmd":"move","position":1,"unit":"rad","velocity":3.5}"#,
            r#"{"id":3,"cmd":"move","position":1,"unit":"rad","velocity":0}"#,
            r#"{"id":3,"cmd":"move","position":1,"unit":"rad","acceleration":-1}"#,
            r#"{"id":3,"cmd":"move","position":1,"unit":"deg","acceleration":1e6}"#,
        ] {
            let (reply, cmd) = req(line);
            assert_eq!(error_code(&reply), "out_of_range", "{line}");
            assert_eq!(cmd, None);
        }
    }

    #[test]
    fn moves_are_accepted_in_enabled_and_degraded_only() {
        for state in [
            AxisState::Starting,
            AxisState::Enabling,
            AxisState::Holding,
            AxisState::Faulted,
            AxisState::Disabling,
            AxisState::ShuttingDown,
            AxisState::Disabled,
        ] {
            let mut s = enabled();
            s.axis_state = state;
            let (reply, cmd) = req_in(r#"{"cmd":"move","position":1,"unit":"deg"}"#, &s, Access::Command);
            assert_eq!(error_code(&reply), "not_enabled", "{state:?}");
            assert!(error_message(&reply).contains(state.name()));
            assert_eq!(cmd, None);
        }
        let mut s = enabled();
        s.axis_state = AxisState::Degraded;
        let (_, cmd) = req_in(r#"{"cmd":"move","position":1,"unit":"deg"}"#, &s, Access::Command);
        assert!(cmd.is_some());
    }

    #[test]
    fn state_commands_map_to_commands_or_bad_state() {
        let at = |state: AxisState, line: &str| {
            let mut s = enabled();
            s.axis_state = state;
            req_in(line, &s, Access::Command)
        };
        let stop = r#"{"cmd":"stop"}"#;
        assert_eq!(at(AxisState::Enabled, stop).1, Some(Command::Stop));
        assert_eq!(at(AxisState::Enabled, r#"{"cmd":"quick_stop"}"#).1, Some(Command::QuickStop));
        assert_eq!(at(AxisState::Disabled, r#"{"cmd":"enable"}"#).1, Some(Command::Enable));
        let (reply, cmd) = at(AxisState::Enabled, r#"{"cmd":"enable"}"#);
        assert_eq!((reply["queued"].clone(), cmd), (json!(false), None));
        assert_eq!(error_code(&at(AxisState::Faulted, r#"{"cmd":"enable"}"#).0), "bad_state");
        assert_eq!(at(AxisState::Enabled, r#"{"cmd":"disable"}"#).1, Some(Command::Disable));
        assert_eq!(at(AxisState::Disabled, r#"{"cmd":"disable"}"#).1, None);
        assert_eq!(error_code(&at(AxisState::Faulted, r#"{"cmd":"disable"}"#).0), "bad_state");
        assert_eq!(at(AxisState::Faulted, r#"{"cmd":"fault_reset"}"#).1, Some(Command::FaultReset));
        assert_eq!(at(AxisState::Holding, r#"{"cmd":"fault_reset"}"#).1, Some(Command::FaultReset));
        assert_eq!(error_code(&at(AxisState::Enabled, r#"{"cmd":"fault_reset"}"#).0), "bad_state");
        let single = r#"{"cmd":"set_mode","mode":"single"}"#;
        assert_eq!(at(AxisState::Enabled, single).1, Some(Command::SetMode(Mode::Single)));
        assert_eq!(at(AxisState::Enabled, r#"{"cmd":"set_mode","mode":"preload_bias"}"#).1, None);
        assert_eq!(error_code(&at(AxisState::Disabled, single).0), "bad_state");
        let mut s = enabled();
        s.axis_state = AxisState::Degraded;
        s.active_drives = 0b01;
        let (reply, _) = req_in(r#"{"cmd":"set_mode","mode":"preload"}"#, &s, Access::Command);
        assert_eq!(error_code(&reply), "bad_state");
        assert!(error_message(&reply).contains("2 active drives"));
    }

    #[test]
    fn read_only_clients_may_read_but_not_command() {
        for (cmd, needs_command) in COMMANDS {
            let line = match *cmd {
                "move" => r#"{"cmd":"move","position":1,"unit":"deg"}"#.to_owned(),
                "set_mode" => r#"{"cmd":"set_mode","mode":"single"}"#.to_owned(),
                other => json!({"cmd": other}).to_string(),
            };
            let (reply, cmd_out) = req_in(&line, &enabled(), Access::ReadOnly);
            if *needs_command {
                assert_eq!(error_code(&reply), "forbidden", "{cmd}");
                assert_eq!(cmd_out, None);
            } else {
                assert_eq!(reply["ok"], true, "{cmd}: {reply}");
            }
        }
    }

    #[test]
    fn subscribe_rates() {
        let config = ConfigView::default();
        let s = enabled();
        let ctx = RequestContext {
            status: &s,
            limits: &LIMITS,
            access: Access::ReadOnly,
            max_rate_hz: 500.0,
            config: &config,
        };
        let (reply, action) = handle_request(r#"{"id":"s","cmd":"subscribe","rate_hz":500}"#, &ctx);
        assert_eq!(reply["rate_hz"], 500.0);
        assert_eq!(action, Action::Subscribe(Subscription { id: json!("s"), rate_hz: 500.0, events: true }));
        let (reply, action) = handle_request(r#"{"cmd":"subscribe","rate_hz":501}"#, &ctx);
        assert_eq!(error_code(&reply), "out_of_range");
        assert_eq!(action, Action::None);
        let (_, action) = handle_request(r#"{"cmd":"subscribe"}"#, &ctx);
        assert_eq!(action, Action::Subscribe(Subscription { id: Value::Null, rate_hz: 10.0, events: true }));
        let (_, action) = handle_request(r#"{"cmd":"unsubscribe"}"#, &ctx);
        assert_eq!(action, Action::Unsubscribe);
    }

    #[test]
    fn config_in_both_formats() {
        let config = ConfigView { source: "x.toml".into(), toml: "[a]\nb = 1\n".into(), json: json!({"a": {"b": 1}}) };
        let s = enabled();
        let ctx = RequestContext {
            status: &s,
            limits: &LIMITS,
            access: Access::ReadOnly,
            max_rate_hz: 1000.0,
            config: &config,
        };
        let (reply, _) = handle_request(r#"{"cmd":"config"}"#, &ctx);
        assert_eq!(reply["config"], json!({"a": {"b": 1}}));
        assert_eq!(reply["source"], "x.toml");
        let (reply, _) = handle_request(r#"{"cmd":"config","format":"toml"}"#, &ctx);
        assert_eq!(reply["config"], "[a]\nb = 1\n");
    }

    #[test]
    fn events_from_snapshot_changes() {
        let a = enabled();
        let mut b = a;
        b.cycle += 1;
        assert!(events_between(&a, &b).is_empty());
        b.axis_state = AxisState::Degraded;
        b.last_fault = Some((2, FaultCode::TpdoTimeout));
        b.active_drives = 0b01;
        b.target_position_rad = 1.0;
        b.drives[1].last_emcy = 0x8130;
        let kinds: Vec<String> =
            events_between(&a, &b).iter().map(|e| e["kind"].as_str().unwrap().to_owned()).collect();
        assert_eq!(kinds, ["axis_state", "fault", "target", "emcy", "drive_lost"]);
        let e = &events_between(&a, &b)[0];
        assert_eq!((e["from"].as_str(), e["to"].as_str()), (Some("enabled"), Some("degraded")));
    }

    #[test]
    fn watchdog_pings_only_when_the_cycle_moves() {
        let mut g = WatchdogGate::default();
        assert!(!g.check(10), "no ping before a second reading");
        assert!(g.check(11));
        assert!(!g.check(11), "stuck counter: no ping");
        assert!(g.check(500));
    }

    #[test]
    fn every_error_code_is_documented() {
        let doc = include_str!("../../docs/api.md");
        for c in code::ALL {
            assert!(doc.contains(&format!("`{c}`")), "docs/api.md lacks error code {c}");
        }
        for (c, _) in COMMANDS {
            assert!(doc.contains(&format!("`{c}`")), "docs/api.md lacks command {c}");
        }
    }

    #[test]
    fn error_messages_are_one_line() {
        let reply = error_reply(&Value::Null, "bad_json", "a\nb\r\nc");
        assert_eq!(error_message(&reply), "a b  c");
    }

    #[test]
    fn status_reply_holds_the_contract_fields() {
        let (reply, cmd) = req(r#"{"id":9,"cmd":"status"}"#);
        assert_eq!(cmd, None);
        assert_eq!(reply["ok"], true);
        assert_eq!(reply["id"], 9);
        let s = &reply["status"];
        for key in [
            "cycle",
            "t_ns",
            "axis_state",
            "mode",
            "output_position_rad",
            "target_position_rad",
            "setpoint_rad",
            "delta_rad",
            "in_position",
            "last_fault",
            "missed_frames_total",
            "late_frames_total",
            "recorder_dropped",
            "recording",
            "drives",
        ] {
            assert!(s.get(key).is_some(), "status lacks {key}");
        }
        assert_eq!(s["axis_state"], "enabled");
        assert_eq!(s["mode"], "preload_bias");
        assert_eq!(s["cycle"], 42);
        assert_eq!(s["output_position_rad"], 0.25);
        assert_eq!(s["last_fault"], Value::Null);
        let drives = s["drives"].as_array().unwrap();
        assert_eq!(drives.len(), 2);
        assert_eq!(drives[1]["node_id"], 2);
        assert_eq!(drives[1]["torque_nm"], -1.5);
        assert_eq!(drives[0]["state"], State402::default().name());
    }

    #[test]
    fn status_json_fault_and_odd_values() {
        let mut s = enabled();
        s.last_fault = Some((2, FaultCode::DriveFault { emcy_code: 0x2310 }));
        s.n_drives = 200; // more than MAX_DRIVES: clamped, not a panic
        s.delta_rad = f64::NAN;
        let j = status_json(&s);
        assert_eq!(j["last_fault"], json!({"node_id": 2, "code": "drive_fault", "emcy_code": 0x2310}));
        assert_eq!(j["drives"].as_array().unwrap().len(), MAX_DRIVES);
        assert_eq!(j["delta_rad"], Value::Null);
        s.last_fault = Some((0, FaultCode::EncoderTimeout));
        assert_eq!(status_json(&s)["last_fault"], json!({"node_id": 0, "code": "encoder_timeout"}));
    }

    #[test]
    fn version_reply() {
        let (reply, cmd) = req(r#"{"cmd":"version"}"#);
        assert_eq!(cmd, None);
        assert_eq!(
            reply,
            json!({"ok": true, "id": null, "protocol": 1, "version": env!("CARGO_PKG_VERSION"), "access": "command"})
        );
        let (reply, _) = req_in(r#"{"cmd":"version"}"#, &enabled(), Access::ReadOnly);
        assert_eq!(reply["access"], "read_only");
    }

    #[test]
    fn parse_angle_units() {
        let close = |a: f64, b: f64| (a - b).abs() < 1e-12;
        assert!(close(parse_angle("30deg").unwrap(), 30f64.to_radians()));
        assert!(close(parse_angle("30 deg").unwrap(), 30f64.to_radians()));
        assert!(close(parse_angle("30°").unwrap(), 30f64.to_radians()));
        assert!(close(parse_angle(" -5.5deg ").unwrap(), (-5.5f64).to_radians()));
        assert!(close(parse_angle("0.52rad").unwrap(), 0.52));
        assert!(close(parse_angle("1e-3 rad").unwrap(), 0.001));
        assert_eq!(parse_angle("30").unwrap_err(), "give a unit: 30deg or 0.52rad");
        for bad in ["", "deg", "abc", "30 grad", "infdeg", "NaN rad", "3 0deg"] {
            assert!(parse_angle(bad).is_err(), "{bad:?}");
        }
    }

    proptest! {
        #[test]
        fn any_string_gets_a_reply_with_ok(line in any::<String>()) {
            let (reply, cmd) = req(&line);
            prop_assert!(reply.get("ok").and_then(Value::as_bool).is_some());
            if cmd.is_some() {
                prop_assert_eq!(&reply["ok"], &Value::Bool(true));
            }
        }

        #[test]
        fn json_like_requests_are_answered_and_moves_stay_in_limits(
            cmd in prop_oneof![Just("move".to_owned()), Just("status".to_owned()), Just("version".to_owned()), "[a-z]{0,6}"],
            position in prop_oneof![any::<f64>().prop_map(|p| json!(p)), Just(json!("1")), Just(Value::Null)],
            unit in prop_oneof![Just("deg".to_owned()), Just("rad".to_owned()), "[a-z°]{0,4}"],
            id in any::<Option<i64>>(),
            state in 0u8..5,
        ) {
            let mut s = enabled();
            s.axis_state = [AxisState::Starting, AxisState::Enabled, AxisState::Faulted,
                AxisState::ShuttingDown, AxisState::Disabled][usize::from(state)];
            let mut obj = json!({"cmd": cmd, "position": position, "unit": unit});
            if let Some(id) = id {
                obj["id"] = json!(id);
            }
            let (reply, command) = req_in(&obj.to_string(), &s, Access::Command);
            prop_assert!(reply["ok"].is_boolean());
            prop_assert_eq!(&reply["id"], &id.map_or(Value::Null, |i| json!(i)));
            if let Some(Command::Move { target_rad, .. }) = command {
                prop_assert!(target_rad.is_finite());
                prop_assert!((LIMITS.position_min_rad..=LIMITS.position_max_rad).contains(&target_rad));
                prop_assert_eq!(s.axis_state, AxisState::Enabled);
            }
        }

        #[test]
        fn parse_angle_never_panics(s in any::<String>()) {
            if let Ok(rad) = parse_angle(&s) {
                prop_assert!(rad.is_finite());
            }
        }
    }

    // -- socket tests ---------------------------------------------------------------------

    fn temp_socket(name: &str) -> PathBuf {
        static N: AtomicU32 = AtomicU32::new(0);
        let dir = std::env::temp_dir().join(format!(
            "tandem-api-test-{}-{}",
            std::process::id(),
            N.fetch_add(1, Ordering::Relaxed)
        ));
        dir.join(name)
    }

    struct Harness {
        server: Option<ApiServer>,
        input: triple_buffer::Input<StatusSnapshot>,
        commands: rtrb::Consumer<Command>,
        path: PathBuf,
    }

    impl Drop for Harness {
        fn drop(&mut self) {
            drop(self.server.take());
            if let Some(dir) = self.path.parent() {
                let _ = std::fs::remove_dir_all(dir);
            }
        }
    }

    fn start(capacity: usize) -> Harness {
        let path = temp_socket("tandemd.sock");
        let (mut input, output) = triple_buffer::triple_buffer(&StatusSnapshot::default());
        input.write(enabled());
        let (producer, commands) = rtrb::RingBuffer::new(capacity);
        let server = spawn(Listen::Path(path.clone()), output, producer, ServerSettings::new(LIMITS)).unwrap();
        Harness { server: Some(server), input, commands, path }
    }

    fn raw_line(stream: &mut BufReader<StdStream>) -> Value {
        let mut line = String::new();
        stream.read_line(&mut line).unwrap();
        serde_json::from_str(&line).unwrap()
    }

    #[test]
    fn socket_round_trip() {
        let mut h = start(4);
        let mut client = Client::connect(&h.path).unwrap();

        let status = client.status().unwrap();
        assert_eq!(status["axis_state"], "enabled");
        assert_eq!(status["drives"].as_array().unwrap().len(), 2);

        let target = client.move_to(0.75).unwrap();
        assert_eq!(target, 0.75);
        assert_eq!(h.commands.pop(), Ok(Command::move_to(0.75)));

        // Malformed input gets an error and the connection stays usable.
        let reply = client.request(&json!("not an object")).unwrap();
        assert_eq!(reply["error"]["code"], "bad_request");
        client.writer.write_all(b"{nope\n").unwrap();
        let mut line = String::new();
        client.reader.read_line(&mut line).unwrap();
        assert!(line.contains("bad_json"), "{line}");
        client.writer.write_all(b"\n\xff\xfe\n").unwrap();
        line.clear();
        client.reader.read_line(&mut line).unwrap();
        assert!(line.contains("bad_json"), "{line}");

        // The newest snapshot is what the next request sees.
        let mut s = enabled();
        s.axis_state = AxisState::Faulted;
        h.input.write(s);
        match client.move_to(0.1) {
            Err(ApiError::Refused { code, message }) => {
                assert_eq!(code, "not_enabled");
                assert!(message.contains("faulted"));
            }
            other => panic!("{other:?}"),
        }
        assert_eq!(client.status().unwrap()["axis_state"], "faulted");
        assert_eq!(client.version().unwrap(), (1, env!("CARGO_PKG_VERSION").into()));
        assert!(h.commands.pop().is_err());

        h.server.take().unwrap().shutdown();
        assert!(!h.path.exists(), "shutdown removes the socket file");
    }

    #[test]
    fn socket_file_mode_is_0660() {
        let h = start(1);
        let mode = std::fs::metadata(&h.path).unwrap().permissions().mode();
        assert_eq!(mode & 0o777, 0o660, "{mode:o}");
    }

    #[test]
    fn full_command_ring_replies_busy() {
        let mut h = start(1);
        let mut client = Client::connect(&h.path).unwrap();
        client.move_to(0.1).unwrap();
        match client.move_to(0.2) {
            Err(ApiError::Refused { code, .. }) => assert_eq!(code, "busy"),
            other => panic!("{other:?}"),
        }
        assert_eq!(h.commands.pop(), Ok(Command::move_to(0.1)));
        assert_eq!(client.move_to(0.3).unwrap(), 0.3);
    }

    #[test]
    fn long_line_is_too_large_and_the_rest_discarded() {
        let h = start(1);
        let stream = StdStream::connect(&h.path).unwrap();
        stream.set_read_timeout(Some(CLIENT_TIMEOUT)).unwrap();
        let mut writer = stream.try_clone().unwrap();
        let mut reader = BufReader::new(stream);
        // Exactly at the limit is fine (it is just bad JSON).
        let mut at_limit = vec![b' '; MAX_LINE_BYTES];
        at_limit.push(b'\n');
        writer.write_all(&at_limit).unwrap();
        // A blank line gets no reply, so send a real one to see where we are.
        writer.write_all(b"{\"id\":1,\"cmd\":\"version\"}\n").unwrap();
        assert_eq!(raw_line(&mut reader)["id"], 1);

        let mut huge = vec![b'x'; 3 * MAX_LINE_BYTES];
        huge.extend_from_slice(b"{\"cmd\":\"move\"}\n{\"id\":2,\"cmd\":\"status\"}\n");
        writer.write_all(&huge).unwrap();
        assert_eq!(raw_line(&mut reader)["error"]["code"], "too_large");
        let reply = raw_line(&mut reader);
        assert_eq!(reply["id"], 2, "only the long line was dropped: {reply}");
        assert_eq!(reply["ok"], true);
    }

    #[test]
    fn too_many_clients_get_busy_and_the_rest_keep_working() {
        let h = start(1);
        let mut clients: Vec<Client> = (0..MAX_CLIENTS).map(|_| Client::connect(&h.path).unwrap()).collect();
        // Each answered request proves the server has counted that connection.
        for c in &mut clients {
            c.status().unwrap();
        }
        let extra = StdStream::connect(&h.path).unwrap();
        extra.set_read_timeout(Some(CLIENT_TIMEOUT)).unwrap();
        let mut extra = BufReader::new(extra);
        assert_eq!(raw_line(&mut extra)["error"]["code"], "busy");
        let mut rest = String::new();
        assert_eq!(extra.read_line(&mut rest).unwrap(), 0, "then closed");

        // A slot frees up when a client leaves.
        drop(clients.pop());
        let deadline = std::time::Instant::now() + Duration::from_secs(2);
        loop {
            let mut c = Client::connect(&h.path).unwrap();
            if c.status().is_ok() {
                break;
            }
            assert!(std::time::Instant::now() < deadline, "slot never freed");
            std::thread::sleep(Duration::from_millis(10));
        }
        assert!(clients[0].status().is_ok());
    }

    #[test]
    fn client_leaving_mid_request_harms_nothing() {
        let mut h = start(2);
        {
            let mut s = StdStream::connect(&h.path).unwrap();
            s.write_all(br#"{"cmd":"move","position":10,"unit":"de"#).unwrap();
        }
        {
            // Leaves without reading its reply.
            let mut s = StdStream::connect(&h.path).unwrap();
            s.write_all(b"{\"cmd\":\"status\"}\n").unwrap();
        }
        let mut client = Client::connect(&h.path).unwrap();
        assert!(client.status().is_ok());
        assert!(h.commands.pop().is_err(), "the cut-off move never ran");
    }

    #[test]
    fn stale_socket_is_replaced_but_live_one_and_other_files_are_not() {
        let path = temp_socket("stale.sock");
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        drop(std::os::unix::net::UnixListener::bind(&path).unwrap());
        assert!(path.exists());

        let new_server = |p: &Path| {
            let (_, output) = triple_buffer::triple_buffer(&enabled());
            let (producer, _) = rtrb::RingBuffer::new(1);
            spawn(Listen::Path(p.to_path_buf()), output, producer, ServerSettings::new(LIMITS))
        };
        let server = new_server(&path).unwrap();
        Client::connect(&path).unwrap().status().unwrap();

        match new_server(&path) {
            Err(e @ ApiError::AlreadyListening { .. }) => {
                assert_eq!(e.to_string(), format!("another tandemd is already listening on {}", path.display()))
            }
            other => panic!("{other:?}"),
        }
        // The refused second server must not have removed the first one's socket.
        Client::connect(&path).unwrap().status().unwrap();
        drop(server);
        assert!(!path.exists());

        let file = temp_socket("plain-file");
        std::fs::create_dir_all(file.parent().unwrap()).unwrap();
        std::fs::write(&file, b"keep me").unwrap();
        assert!(matches!(new_server(&file), Err(ApiError::NotASocket { .. })));
        assert_eq!(std::fs::read(&file).unwrap(), b"keep me");
        for p in [&path, &file] {
            std::fs::remove_dir_all(p.parent().unwrap()).unwrap();
        }
    }

    #[test]
    fn api_thread_is_named() {
        let h = start(1);
        let name = h.server.as_ref().and_then(|s| s.thread.as_ref()).and_then(|t| t.thread().name().map(str::to_owned));
        assert_eq!(name.as_deref(), Some("tandem-api"));
    }

    #[test]
    fn client_reports_a_missing_socket() {
        let path = temp_socket("absent.sock");
        match Client::connect(&path) {
            Err(e @ ApiError::Connect { .. }) => {
                assert!(e.to_string().contains(&path.display().to_string()));
            }
            other => panic!("{other:?}"),
        }
    }
}
