//! Answering one request line, pure: the line is read by serde into a
//! [`tandem_proto::Request`] (access checked between the command name and the fields), then
//! refused with a code and one line, or accepted with the reply and what the server must do.
//! No sockets, no threads: the protocol is tested without them.

use std::path::{Path, PathBuf};

use serde_json::Value;
use tandem_proto::reply::{ConfigReply, Empty, MoveReply, StateReply, StatusReply, SubscribeReply, VersionReply};
use tandem_proto::request::{ConfigFormat, RawRequest, Refusal};
use tandem_proto::{PROTOCOL_VERSION, Request, code, error_reply, ok_reply};

use crate::calibration::service::{self as calibration, Spec};
use crate::config::Config;
use crate::config::service::Access;
use crate::telemetry::{AxisState, Command, Mode, StatusSnapshot};

use super::views;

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

/// What `config` answers with: fixed at start-up.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ConfigView {
    pub source: String,
    pub toml: String,
    pub json: Value,
}

impl ConfigView {
    pub fn from_config(cfg: &Config) -> Self {
        Self { source: cfg.source.clone(), toml: cfg.text.clone(), json: views::config_json(cfg) }
    }
}

/// Everything besides the line that a request is answered from.
#[derive(Debug, Clone, Copy)]
pub struct RequestContext<'a> {
    pub status: &'a StatusSnapshot,
    pub limits: &'a ApiLimits,
    pub access: Access,
    /// Highest `subscribe` rate: the cycle rate, at most [`tandem_proto::MAX_TELEMETRY_HZ`].
    pub max_rate_hz: f64,
    pub config: &'a ConfigView,
    /// The axis's name when the daemon runs several (shown in its status); `None` with one.
    pub axis_name: Option<&'a str>,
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

type Accepted = (Value, Action);

fn bad_request(message: impl Into<String>) -> Refusal {
    Refusal::new(code::BAD_REQUEST, message)
}

fn bad_state(message: impl Into<String>) -> Refusal {
    Refusal::new(code::BAD_STATE, message)
}

/// Parses and answers one request line.
///
/// Returns the reply and what the server must do with it. Never panics; every input gets a
/// reply carrying `"ok"`. A refused request has [`Action::None`]: it changes nothing.
pub fn handle_request(line: &str, ctx: &RequestContext<'_>) -> (Value, Action) {
    let raw = match RawRequest::split(line) {
        Ok(raw) => raw,
        Err((id, r)) => return (error_reply(&id, r.code, &r.message), Action::None),
    };
    let id = raw.id.clone();
    match dispatch(raw, &id, ctx) {
        Ok(accepted) => accepted,
        Err(r) => (error_reply(&id, r.code, &r.message), Action::None),
    }
}

fn dispatch(raw: RawRequest, id: &Value, ctx: &RequestContext<'_>) -> Result<Accepted, Refusal> {
    let cmd = raw.cmd;
    if raw.needs_command && ctx.access != Access::Command {
        return Err(Refusal::new(
            code::FORBIDDEN,
            format!("this connection is read-only; `{cmd}` needs command access ([api] command_users/command_groups)"),
        ));
    }
    let request = raw.parse()?;
    let state = ctx.status.axis_state;
    let queued = |command: Command| -> Result<Accepted, Refusal> {
        let body = StateReply { axis_state: state.name().into(), queued: true, note: None };
        Ok((ok_reply(id, &body), Action::Command(command)))
    };
    let unchanged = |why: &str| -> Result<Accepted, Refusal> {
        let body = StateReply { axis_state: state.name().into(), queued: false, note: Some(why.into()) };
        Ok((ok_reply(id, &body), Action::None))
    };
    match request {
        Request::Move { position, unit, velocity, acceleration } => handle_move(
            unit.to_rad(position),
            velocity.map(|v| unit.to_rad(v)),
            acceleration.map(|a| unit.to_rad(a)),
            id,
            ctx,
        ),
        Request::Stop {} => queued(Command::Stop),
        Request::QuickStop {} => queued(Command::QuickStop),
        Request::Enable {} => match state {
            AxisState::Disabled => queued(Command::Enable),
            AxisState::Enabled | AxisState::Enabling | AxisState::Degraded => unchanged("already enabled"),
            other => Err(bad_state(format!(
                "axis is {}; enable works from disabled{}",
                other.name(),
                if matches!(other, AxisState::Faulted | AxisState::Holding) { " (send fault_reset)" } else { "" }
            ))),
        },
        Request::Disable {} => match state {
            AxisState::Enabled | AxisState::Degraded | AxisState::Holding => queued(Command::Disable),
            AxisState::Disabled | AxisState::Disabling => unchanged("already disabled"),
            other => Err(bad_state(format!(
                "axis is {}; disable works from enabled, degraded or holding{}",
                other.name(),
                if other == AxisState::Faulted { " (the torque is already off)" } else { "" }
            ))),
        },
        Request::FaultReset {} => match state {
            AxisState::Faulted | AxisState::Degraded | AxisState::Holding => queued(Command::FaultReset),
            other => {
                Err(bad_state(format!("axis is {}; fault_reset works from faulted, degraded or holding", other.name())))
            }
        },
        Request::SetMode { mode } => {
            let mode = match mode {
                tandem_proto::request::Mode::Single => Mode::Single,
                tandem_proto::request::Mode::Preload => Mode::Preload,
                tandem_proto::request::Mode::PreloadBias => Mode::PreloadBias,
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
        Request::Status {} => {
            let mut status = views::status(ctx.status);
            status.axis = ctx.axis_name.map(str::to_owned);
            Ok((ok_reply(id, &StatusReply { status, axes: None }), Action::None))
        }
        // Several axes at once: the server answers it (`api::server`), never one axis.
        Request::MoveTogether { .. } => Err(bad_request("move_together is answered for every axis by the server")),
        Request::Subscribe { rate_hz, events } => {
            let rate_hz = rate_hz.unwrap_or(10f64.min(ctx.max_rate_hz));
            if !(0.0..=ctx.max_rate_hz).contains(&rate_hz) {
                return Err(Refusal::new(
                    code::OUT_OF_RANGE,
                    format!("rate_hz {rate_hz} is outside 0..={} (the cycle rate)", ctx.max_rate_hz),
                ));
            }
            let events = events.unwrap_or(true);
            if rate_hz == 0.0 && !events {
                return Err(bad_request("nothing to subscribe to: rate_hz is 0 and events is false"));
            }
            let sub = Subscription { id: id.clone(), rate_hz, events };
            Ok((ok_reply(id, &SubscribeReply { rate_hz, events }), Action::Subscribe(sub)))
        }
        Request::Unsubscribe {} => Ok((ok_reply(id, &Empty {}), Action::Unsubscribe)),
        Request::Config { format } => {
            let format = format.unwrap_or_default();
            let config = match format {
                ConfigFormat::Toml => Value::String(ctx.config.toml.clone()),
                ConfigFormat::Json => ctx.config.json.clone(),
            };
            Ok((ok_reply(id, &ConfigReply { source: ctx.config.source.clone(), format, config }), Action::None))
        }
        Request::Version {} => {
            let body = VersionReply {
                protocol: PROTOCOL_VERSION,
                version: env!("CARGO_PKG_VERSION").into(),
                access: ctx.access.name().into(),
            };
            Ok((ok_reply(id, &body), Action::None))
        }
        Request::Calibrate(req) => {
            let spec = calibration::parse_spec(&req).map_err(|e| Refusal::new(e.code, e.message))?;
            Ok((ok_reply(id, &Empty {}), Action::Calibration(CalRequest::Start(spec))))
        }
        Request::CalibrationStatus {} => Ok((ok_reply(id, &Empty {}), Action::Calibration(CalRequest::Status))),
        Request::CalibrationCancel {} => Ok((ok_reply(id, &Empty {}), Action::Calibration(CalRequest::Cancel))),
        Request::CalibrationLoad { file, model } => {
            if !Path::new(&file).is_absolute() {
                return Err(bad_request(format!("field `file` must be an absolute path, got {file:?}")));
            }
            let load = CalRequest::Load { file: PathBuf::from(file), model: model.map(|m| m.name().to_owned()) };
            Ok((ok_reply(id, &Empty {}), Action::Calibration(load)))
        }
    }
}

fn handle_move(
    target_rad: f64,
    velocity: Option<f64>,
    acceleration: Option<f64>,
    id: &Value,
    ctx: &RequestContext<'_>,
) -> Result<Accepted, Refusal> {
    let l = ctx.limits;
    let (min, max) = (l.position_min_rad, l.position_max_rad);
    if !target_rad.is_finite() || target_rad < min || target_rad > max {
        return Err(Refusal::new(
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
            Some(x) => Err(Refusal::new(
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
        return Err(Refusal::new(
            code::NOT_ENABLED,
            format!("axis is {}; moves are accepted only when enabled or degraded{hint}", state.name()),
        ));
    }
    let command = Command::Move {
        target_rad,
        velocity_limit_rad_s: velocity.map_or(0.0, |_| velocity_rad_s),
        accel_limit_rad_s2: acceleration.map_or(0.0, |_| accel_rad_s2),
    };
    let body = MoveReply { target_rad, velocity_limit_rad_s: velocity_rad_s, accel_limit_rad_s2: accel_rad_s2 };
    Ok((ok_reply(id, &body), Action::Command(command)))
}

#[cfg(test)]
#[path = "request_tests.rs"]
pub(crate) mod tests;
