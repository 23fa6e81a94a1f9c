//! Requests: one line, one JSON object, tagged by `cmd`. Unknown fields are refused
//! (`deny_unknown_fields`): a motion command with a misspelt or not-yet-supported option must
//! not run as if the option were absent.
//!
//! Parsing is in two steps so the server can check access between them: [`RawRequest::split`]
//! reads the `id` and the command name, [`RawRequest::parse`] the fields, by serde. Each field
//! that can have the wrong type says so in its own one-line message (the `field_*` functions).

use serde::de::{Deserializer, Error as _};
use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};

use crate::{COMMANDS, code};

/// The unit of a `move`: it applies to the position, the velocity and the acceleration.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Unit {
    Deg,
    Rad,
}

impl Unit {
    /// The value in radians (per second, per second squared).
    pub fn to_rad(self, x: f64) -> f64 {
        match self {
            Unit::Deg => x.to_radians(),
            Unit::Rad => x,
        }
    }
}

/// The control mode, as `set_mode` and the status name it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Mode {
    Single,
    Preload,
    PreloadBias,
}

/// What `config` answers with.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ConfigFormat {
    #[default]
    Json,
    Toml,
}

/// The calibration model a file tells the daemon to use.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CalModel {
    Spline,
    Mlp,
}

impl CalModel {
    pub fn name(self) -> &'static str {
        match self {
            CalModel::Spline => "spline",
            CalModel::Mlp => "mlp",
        }
    }
}

/// What a calibration does about tuning: `first` (the default: identify the axis, choose eps
/// and gains, put them in force, then measure the table with them), `only` (the tuning alone,
/// no table) or `no` (the table with the gains in force, as before tuning existed).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Tune {
    #[default]
    First,
    Only,
    No,
}

impl Tune {
    pub fn name(self) -> &'static str {
        match self {
            Tune::First => "first",
            Tune::Only => "only",
            Tune::No => "no",
        }
    }
}

/// The side a calibration positioning comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Approach {
    Below,
    Above,
}

/// One request, without its `id`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "cmd", rename_all = "snake_case", deny_unknown_fields)]
pub enum Request {
    Move {
        #[serde(deserialize_with = "field_position")]
        position: f64,
        #[serde(deserialize_with = "field_unit")]
        unit: Unit,
        #[serde(default, skip_serializing_if = "Option::is_none", deserialize_with = "field_velocity")]
        velocity: Option<f64>,
        #[serde(default, skip_serializing_if = "Option::is_none", deserialize_with = "field_acceleration")]
        acceleration: Option<f64>,
    },
    Stop {},
    QuickStop {},
    Enable {},
    Disable {},
    FaultReset {},
    SetMode {
        #[serde(deserialize_with = "field_mode")]
        mode: Mode,
    },
    Status {},
    Subscribe {
        #[serde(default, skip_serializing_if = "Option::is_none", deserialize_with = "field_rate_hz")]
        rate_hz: Option<f64>,
        #[serde(default, skip_serializing_if = "Option::is_none", deserialize_with = "field_events")]
        events: Option<bool>,
    },
    Unsubscribe {},
    Config {
        #[serde(default, skip_serializing_if = "Option::is_none", deserialize_with = "field_format")]
        format: Option<ConfigFormat>,
    },
    Version {},
    Calibrate(CalibrateRequest),
    CalibrationStatus {},
    CalibrationCancel {},
    CalibrationLoad {
        #[serde(deserialize_with = "field_file")]
        file: String,
        #[serde(default, skip_serializing_if = "Option::is_none", deserialize_with = "field_model")]
        model: Option<CalModel>,
    },
    /// A coordinated move: every named axis to its position, their profiles time-scaled so
    /// all arrive together, starting in the same period.
    MoveTogether {
        #[serde(deserialize_with = "field_targets")]
        targets: std::collections::BTreeMap<String, f64>,
        #[serde(deserialize_with = "field_unit")]
        unit: Unit,
    },
}

impl Request {
    /// The `cmd` name.
    pub fn cmd(&self) -> &'static str {
        match self {
            Request::Move { .. } => "move",
            Request::Stop {} => "stop",
            Request::QuickStop {} => "quick_stop",
            Request::Enable {} => "enable",
            Request::Disable {} => "disable",
            Request::FaultReset {} => "fault_reset",
            Request::SetMode { .. } => "set_mode",
            Request::Status {} => "status",
            Request::Subscribe { .. } => "subscribe",
            Request::Unsubscribe {} => "unsubscribe",
            Request::Config { .. } => "config",
            Request::Version {} => "version",
            Request::Calibrate(_) => "calibrate",
            Request::CalibrationStatus {} => "calibration_status",
            Request::CalibrationCancel {} => "calibration_cancel",
            Request::CalibrationLoad { .. } => "calibration_load",
            Request::MoveTogether { .. } => "move_together",
        }
    }

    /// The request as a JSON object with this `id` (as [`crate::Client`] sends it).
    pub fn to_line_value(&self, id: &Value) -> Value {
        let mut v = serde_json::to_value(self).unwrap_or(Value::Null);
        if let Value::Object(m) = &mut v {
            m.insert("id".into(), id.clone());
        }
        v
    }
}

/// `calibrate`: every field optional (each missing one takes the `tandem-calibrate calibrate`
/// default). The form is checked here, the values by the daemon's calibration service.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CalibrateRequest {
    /// `[start, stop, step]`, deg.
    #[serde(default, skip_serializing_if = "Option::is_none", deserialize_with = "field_grid_deg")]
    pub grid_deg: Option<[f64; 3]>,
    #[serde(default, skip_serializing_if = "Option::is_none", deserialize_with = "field_eps")]
    pub eps: Option<EpsRequest>,
    #[serde(default, skip_serializing_if = "Option::is_none", deserialize_with = "field_repeats")]
    pub repeats: Option<u64>,
    #[serde(default, skip_serializing_if = "Option::is_none", deserialize_with = "field_approaches")]
    pub approaches: Option<Vec<Approach>>,
    #[serde(default, skip_serializing_if = "Option::is_none", deserialize_with = "field_approach_distance_deg")]
    pub approach_distance_deg: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none", deserialize_with = "field_knots")]
    pub knots: Option<u64>,
    #[serde(default, skip_serializing_if = "Option::is_none", deserialize_with = "field_model")]
    pub model: Option<CalModel>,
    #[serde(default, skip_serializing_if = "Option::is_none", deserialize_with = "field_mlp_hidden")]
    pub mlp_hidden: Option<u64>,
    #[serde(default, skip_serializing_if = "Option::is_none", deserialize_with = "field_mlp_iterations")]
    pub mlp_iterations: Option<u64>,
    /// Absolute path of the file to write.
    #[serde(default, skip_serializing_if = "Option::is_none", deserialize_with = "field_out")]
    pub out: Option<String>,
    /// Tuning: `first` (default), `only` or `no`.
    #[serde(default, skip_serializing_if = "Option::is_none", deserialize_with = "field_tune")]
    pub tune: Option<Tune>,
    /// How many times identification repeats each experiment (its estimates' sd comes from the
    /// scatter).
    #[serde(default, skip_serializing_if = "Option::is_none", deserialize_with = "field_tune_repeats")]
    pub tune_repeats: Option<u64>,
}

/// How the calibration picks eps: `{"candidates_deg": [...]}` or `{"golden_deg": [lo, hi, n]}`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EpsRequest {
    CandidatesDeg(Vec<f64>),
    /// `[lo, hi, evaluations]`.
    GoldenDeg([f64; 3]),
}

/// A refused request: an error code of [`code`] and a one-line message.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Refusal {
    pub code: &'static str,
    pub message: String,
}

impl Refusal {
    pub fn new(code: &'static str, message: impl Into<String>) -> Self {
        Self { code, message: message.into() }
    }

    pub fn bad_request(message: impl Into<String>) -> Self {
        Self::new(code::BAD_REQUEST, message)
    }
}

/// A request line read as far as its `id` and command name; the fields come next.
#[derive(Debug, Clone, PartialEq)]
pub struct RawRequest {
    /// The request's `id`, echoed in the reply (`null` when absent).
    pub id: Value,
    /// The command name, one of [`COMMANDS`].
    pub cmd: &'static str,
    /// Whether the command needs command access.
    pub needs_command: bool,
    /// The axis the request is for (`"axis": "name"`, any command); `None`: the daemon's sole
    /// axis, or for `status`, `stop`, `quick_stop` and `subscribe`, every axis.
    pub axis: Option<String>,
    fields: Map<String, Value>,
}

impl RawRequest {
    /// Reads the JSON, the `id` and `cmd`. A refusal carries the id when there was one.
    pub fn split(line: &str) -> Result<RawRequest, (Value, Refusal)> {
        let request: Value = serde_json::from_str(line)
            .map_err(|e| (Value::Null, Refusal::new(code::BAD_JSON, format!("request is not valid JSON: {e}"))))?;
        Self::from_value(request)
    }

    /// As [`RawRequest::split`], from a parsed value.
    pub fn from_value(request: Value) -> Result<RawRequest, (Value, Refusal)> {
        let Value::Object(mut fields) = request else {
            return Err((Value::Null, Refusal::bad_request("request must be a JSON object")));
        };
        let id = fields.remove("id").unwrap_or(Value::Null);
        let cmd = match fields.get("cmd") {
            None => return Err((id, Refusal::bad_request("missing field `cmd`"))),
            Some(Value::String(s)) => s.as_str(),
            Some(_) => return Err((id, Refusal::bad_request("field `cmd` must be a string"))),
        };
        let Some(&(cmd, needs_command)) = COMMANDS.iter().find(|(name, _)| *name == cmd) else {
            let names: Vec<&str> = COMMANDS.iter().map(|(n, _)| *n).collect();
            let message = format!("unknown cmd {}; expected one of {}", Value::String(cmd.into()), names.join(", "));
            return Err((id, Refusal::new(code::UNKNOWN_CMD, message)));
        };
        let axis = match fields.remove("axis") {
            None => None,
            Some(Value::String(s)) if !s.is_empty() => Some(s),
            Some(_) => {
                return Err((id, Refusal::bad_request("field `axis` must be an axis name (a non-empty string)")));
            }
        };
        Ok(RawRequest { id, cmd, needs_command, axis, fields })
    }

    /// Reads the fields into a [`Request`]: a missing, mistyped or unknown field is `bad_request`
    /// with a message that names it.
    pub fn parse(self) -> Result<Request, Refusal> {
        Request::deserialize(Value::Object(self.fields)).map_err(|e| Refusal::bad_request(e.to_string()))
    }
}

/// Generates a `deserialize_with` function that replaces serde's type error by one line naming
/// the field; `some` wraps the value for an optional field (present but wrong is still refused,
/// `null` included).
macro_rules! field {
    ($name:ident, $ty:ty, $msg:expr) => {
        fn $name<'de, D: Deserializer<'de>>(d: D) -> Result<$ty, D::Error> {
            <$ty>::deserialize(d).map_err(|_| D::Error::custom($msg))
        }
    };
    (some $name:ident, $ty:ty, $msg:expr) => {
        fn $name<'de, D: Deserializer<'de>>(d: D) -> Result<Option<$ty>, D::Error> {
            <$ty>::deserialize(d).map(Some).map_err(|_| D::Error::custom($msg))
        }
    };
}

field!(field_position, f64, "field `position` must be a number");
field!(field_unit, Unit, "field `unit` must be \"deg\" or \"rad\"");
field!(some field_velocity, f64, "field `velocity` must be a number");
field!(some field_acceleration, f64, "field `acceleration` must be a number");
field!(field_mode, Mode, "field `mode` must be \"single\", \"preload\" or \"preload_bias\"");
field!(some field_rate_hz, f64, "field `rate_hz` must be a number");
field!(some field_events, bool, "field `events` must be true or false");
field!(some field_format, ConfigFormat, "field `format` must be \"json\" or \"toml\"");
field!(field_file, String, "field `file` must be a string (a path)");
field!(
    field_targets,
    std::collections::BTreeMap<String, f64>,
    "field `targets` must be an object of axis names and positions, like {\"shoulder\": 30, \"elbow\": -45}"
);
field!(some field_model, CalModel, "field `model` must be \"spline\" or \"mlp\"");
field!(some field_grid_deg, [f64; 3], "field `grid_deg` must be an array of 3 numbers");
field!(some field_repeats, u64, "field `repeats` must be a whole number");
field!(some field_approaches, Vec<Approach>, "field `approaches` must be an array of \"below\" and \"above\"");
field!(some field_approach_distance_deg, f64, "field `approach_distance_deg` must be a number");
field!(some field_knots, u64, "field `knots` must be a whole number");
field!(some field_mlp_hidden, u64, "field `mlp_hidden` must be a whole number");
field!(some field_mlp_iterations, u64, "field `mlp_iterations` must be a whole number");
field!(some field_out, String, "field `out` must be a string (a path)");
field!(some field_tune_repeats, u64, "field `tune_repeats` must be a whole number");
field!(some field_tune, Tune, "field `tune` must be \"first\", \"only\" or \"no\"");

/// `eps`, with a message for each way it can be wrong.
fn field_eps<'de, D: Deserializer<'de>>(d: D) -> Result<Option<EpsRequest>, D::Error> {
    let shape = "field `eps` must be {\"candidates_deg\":[...]} or {\"golden_deg\":[lo,hi,n]}";
    let Value::Object(e) = Value::deserialize(d)? else {
        return Err(D::Error::custom("field `eps` must be an object"));
    };
    match (e.get("candidates_deg"), e.get("golden_deg"), e.len()) {
        (Some(c), None, 1) => Vec::<f64>::deserialize(c)
            .map(|c| Some(EpsRequest::CandidatesDeg(c)))
            .map_err(|_| D::Error::custom("field `eps.candidates_deg` must be an array of numbers")),
        (None, Some(g), 1) => <[f64; 3]>::deserialize(g)
            .map(|g| Some(EpsRequest::GoldenDeg(g)))
            .map_err(|_| D::Error::custom("field `eps.golden_deg` must be an array of 3 numbers")),
        _ => Err(D::Error::custom(shape)),
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn parse(line: &str) -> Result<Request, Refusal> {
        RawRequest::split(line).map_err(|(_, r)| r)?.parse()
    }

    #[test]
    fn a_move_reads_its_fields() {
        let r = parse(r#"{"id":3,"cmd":"move","position":30,"unit":"deg","velocity":90}"#).unwrap();
        assert_eq!(r, Request::Move { position: 30.0, unit: Unit::Deg, velocity: Some(90.0), acceleration: None });
        let raw = RawRequest::split(r#"{"id":[1],"cmd":"stop"}"#).unwrap();
        assert_eq!((raw.id.clone(), raw.cmd, raw.needs_command), (serde_json::json!([1]), "stop", true));
        assert_eq!(raw.parse().unwrap(), Request::Stop {});
    }

    #[test]
    fn refusals_name_the_field() {
        for (line, code, needle) in [
            (r#"{"position":1}"#, "bad_request", "`cmd`"),
            (r#"{"cmd":7}"#, "bad_request", "`cmd`"),
            (r#"{"cmd":"launch"}"#, "unknown_cmd", "launch"),
            (r#"{"cmd":"move","unit":"deg"}"#, "bad_request", "`position`"),
            (r#"{"cmd":"move","position":"30","unit":"deg"}"#, "bad_request", "`position`"),
            (r#"{"cmd":"move","position":30,"unit":"deg","velocity":null}"#, "bad_request", "`velocity`"),
            (r#"{"cmd":"move","position":30,"unit":"deg","speed":2}"#, "bad_request", "`speed`"),
            (r#"{"cmd":"status","verbose":true}"#, "bad_request", "`verbose`"),
            (r#"{"cmd":"calibrate","eps":{"candidates_deg":[1,"a"]}}"#, "bad_request", "eps.candidates_deg"),
            (r#"{"cmd":"calibrate","eps":{"both":1}}"#, "bad_request", "`eps`"),
            (r#"{"cmd":"calibrate","grid_deg":[1,2]}"#, "bad_request", "`grid_deg`"),
            (r#"{"cmd":"calibrate","grid":[1,2,3]}"#, "bad_request", "`grid`"),
            (r#"{"cmd":"calibration_load","file":3}"#, "bad_request", "`file`"),
            ("{", "bad_json", "JSON"),
            ("[1]", "bad_request", "object"),
            (r#"{"cmd":"move_together","targets":[1],"unit":"deg"}"#, "bad_request", "`targets`"),
            (r#"{"cmd":"stop","axis":3}"#, "bad_request", "`axis`"),
        ] {
            let e = parse(line).unwrap_err();
            assert_eq!(e.code, code, "{line}");
            assert!(e.message.contains(needle), "{line}: {}", e.message);
            assert!(!e.message.contains('\n'));
        }
    }

    #[test]
    fn every_command_has_a_variant_and_round_trips() {
        for (name, _) in COMMANDS {
            let line = match *name {
                "move" => r#"{"cmd":"move","position":1,"unit":"rad"}"#.to_owned(),
                "set_mode" => r#"{"cmd":"set_mode","mode":"single"}"#.to_owned(),
                "calibration_load" => r#"{"cmd":"calibration_load","file":"/x"}"#.to_owned(),
                "move_together" => r#"{"cmd":"move_together","targets":{"a":1,"b":-2},"unit":"deg"}"#.to_owned(),
                other => format!(r#"{{"cmd":"{other}"}}"#),
            };
            let r = parse(&line).unwrap();
            assert_eq!(r.cmd(), *name);
            let back = r.to_line_value(&Value::Null);
            assert_eq!(parse(&back.to_string()).unwrap(), r);
        }
    }
}
