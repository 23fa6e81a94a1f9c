//! Replies: `{"ok": true, "id": .., <fields>}` or `{"ok": false, "id": .., "error": {..}}`.
//!
//! An ok reply is the command's body type (below) with `ok` and `id` added by [`ok_reply`];
//! a client reads it back with [`body`].

use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};

use crate::Status;
use crate::request::ConfigFormat;

/// `error` of a refused request.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ErrorBody {
    /// One of [`crate::code`].
    pub code: String,
    /// One line, for people.
    pub message: String,
}

/// A refused request.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ErrorReply {
    /// Always false.
    pub ok: bool,
    pub id: Value,
    pub error: ErrorBody,
}

/// `{"ok":false,"id":..,"error":{"code":..,"message":..}}`. The message is kept to one line.
pub fn error_reply(id: &Value, code: &str, message: &str) -> Value {
    let message: String = message.chars().map(|c| if c == '\n' || c == '\r' { ' ' } else { c }).collect();
    let reply = ErrorReply { ok: false, id: id.clone(), error: ErrorBody { code: code.into(), message } };
    serde_json::to_value(reply).unwrap_or(Value::Null)
}

/// An ok reply: `body`'s fields after `ok` and `id`. A body that is not a struct adds nothing.
pub fn ok_reply(id: &Value, body: &impl Serialize) -> Value {
    let mut reply = Map::new();
    reply.insert("ok".into(), Value::Bool(true));
    reply.insert("id".into(), id.clone());
    if let Ok(Value::Object(fields)) = serde_json::to_value(body) {
        reply.extend(fields);
    }
    Value::Object(reply)
}

/// The body of an ok reply (without `ok` and `id`), typed.
pub fn body<T: DeserializeOwned>(reply: &Value) -> Result<T, serde_json::Error> {
    let mut fields = reply.as_object().cloned().unwrap_or_default();
    fields.remove("ok");
    fields.remove("id");
    T::deserialize(Value::Object(fields))
}

/// The ok reply of a command that carries no fields (`unsubscribe`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Empty {}

/// `move`: the target and the limits in force, rad.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MoveReply {
    pub target_rad: f64,
    pub velocity_limit_rad_s: f64,
    pub accel_limit_rad_s2: f64,
}

/// `stop`, `quick_stop`, `enable`, `disable`, `fault_reset`, `set_mode`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StateReply {
    /// The axis state when asked.
    pub axis_state: String,
    /// False for a no-op, with a `note`.
    pub queued: bool,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub note: Option<String>,
}

/// `status`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StatusReply {
    /// The axis named in the request; without one, the sole axis (with several, the first).
    pub status: Status,
    /// Every axis, in config order, when the daemon runs several and the request named none.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub axes: Option<Vec<Status>>,
}

/// `move_together`: when it starts, how long it takes, and each axis's share.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MoveTogetherReply {
    /// The deadline every axis starts at (the daemon's clock), ns.
    pub start_ns: u64,
    /// The slowest axis's time at its own limits, which every axis takes, s.
    pub duration_s: f64,
    pub axes: std::collections::BTreeMap<String, MoveShare>,
}

/// One axis's share of a `move_together`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MoveShare {
    pub target_rad: f64,
    pub velocity_limit_rad_s: f64,
    pub accel_limit_rad_s2: f64,
    /// The time it would take at the axis's own limits, s.
    pub own_duration_s: f64,
}

/// `subscribe`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SubscribeReply {
    pub rate_hz: f64,
    pub events: bool,
}

/// `config`: `config` is a [`crate::ConfigJson`] for `json`, the TOML text for `toml`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ConfigReply {
    pub source: String,
    pub format: ConfigFormat,
    pub config: Value,
}

/// `version`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VersionReply {
    pub protocol: u32,
    pub version: String,
    /// `command` or `read_only`.
    pub access: String,
}

/// `calibrate`, accepted.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CalibrateReply {
    pub job: u64,
    pub points: usize,
    pub positionings_total: u64,
    pub out: String,
    /// `first`, `only` or `no` (absent from daemons before tuning).
    #[serde(default)]
    pub tune: Option<String>,
}

/// `calibration_status`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CalibrationStatus {
    /// `idle`, `running`, `fitting`, `done`, `cancelled` or `failed`.
    pub state: String,
    pub job: Option<u64>,
    /// While running: `switching to preload`, `positioning`, `restoring the mode`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stage: Option<String>,
    pub positionings_done: u64,
    pub positionings_total: u64,
    pub point: usize,
    pub points: usize,
    pub elapsed_s: f64,
    /// Null before the first positioning.
    pub eta_s: Option<f64>,
    pub error: Option<String>,
    pub out: Option<String>,
    pub in_force: InForce,
}

/// The calibration the control thread uses now.
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InForce {
    /// `none`, `config`, `job` or `load`.
    pub origin: String,
    pub file: Option<String>,
    pub model: Option<String>,
    pub job: Option<u64>,
    /// When the control thread took it (RFC 3339 UTC).
    pub since: Option<String>,
}

/// `calibration_cancel`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CancelReply {
    pub job: u64,
    /// `cancelling`.
    pub state: String,
}

/// `calibration_load`, accepted.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LoadReply {
    pub file: String,
    pub model: String,
    pub queued: bool,
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn error_messages_are_one_line() {
        let reply = error_reply(&Value::Null, "bad_json", "a\nb\r\nc");
        assert_eq!(reply, json!({"ok": false, "id": null, "error": {"code": "bad_json", "message": "a b  c"}}));
    }

    #[test]
    fn ok_replies_carry_their_body() {
        let r = ok_reply(&json!(4), &SubscribeReply { rate_hz: 5.0, events: true });
        assert_eq!(r, json!({"ok": true, "id": 4, "rate_hz": 5.0, "events": true}));
        assert_eq!(body::<SubscribeReply>(&r).unwrap(), SubscribeReply { rate_hz: 5.0, events: true });
        assert_eq!(ok_reply(&Value::Null, &Empty {}), json!({"ok": true, "id": null}));
        assert!(body::<Empty>(&r).is_err(), "unknown fields are refused");
    }
}
