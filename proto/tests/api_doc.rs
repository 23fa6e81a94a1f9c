//! docs/api.md against the types: every JSON example in it parses into its type (requests into
//! `Request`, replies into the body type of the request before them, stream messages into
//! `Telemetry` / `EventMessage`, errors into `ErrorReply`), and goes back out unchanged, so a
//! field the doc invents or misspells fails here. The status table names exactly the fields of
//! `Status`, and every command and error code is documented.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use serde::Serialize;
use serde::de::DeserializeOwned;
use serde_json::{Value, json};
use tandem_proto::reply::{self, *};
use tandem_proto::request::RawRequest;
use tandem_proto::{COMMANDS, ErrorReply, EventMessage, Request, Status, Telemetry, code};

const DOC: &str = include_str!("../../docs/api.md");

#[derive(Debug, Clone, Copy, PartialEq)]
enum Dir {
    /// `->` or a bare request.
    Request,
    /// `<-` or a bare reply.
    Reply,
}

/// Every message in the ```json blocks, with its direction, in order.
fn examples() -> Vec<(Dir, String)> {
    let mut out = Vec::new();
    let mut in_block = false;
    for line in DOC.lines() {
        let t = line.trim();
        if t == "```json" {
            in_block = true;
            continue;
        }
        if in_block && t == "```" {
            in_block = false;
            continue;
        }
        if !in_block {
            continue;
        }
        if let Some(rest) = t.strip_prefix("->") {
            out.push((Dir::Request, rest.trim().to_owned()));
        } else if let Some(rest) = t.strip_prefix("<-") {
            out.push((Dir::Reply, rest.trim().to_owned()));
        } else if t.starts_with('{') && (out.is_empty() || balanced(&out[out.len() - 1].1)) {
            let dir = if t.contains("\"cmd\"") { Dir::Request } else { Dir::Reply };
            out.push((dir, t.to_owned()));
        } else if let Some(last) = out.last_mut() {
            last.1.push(' ');
            last.1.push_str(t);
        }
    }
    out
}

fn balanced(s: &str) -> bool {
    s.matches('{').count() == s.matches('}').count()
}

/// `{ ... }` and `{ ...the status object... }` stand for an object the doc does not spell out:
/// the status for `status` and `telemetry`, anything for `config`.
fn fill_elided(text: &str) -> Value {
    let mut s = text.to_owned();
    while let Some(start) = s.find("{ ...") {
        let end = start + s[start..].find("}").unwrap();
        s.replace_range(start..=end, "\"ELIDED\"");
    }
    let mut v: Value =
        serde_json::from_str(&s).unwrap_or_else(|e| panic!("docs/api.md example is not JSON: {e}: {text}"));
    for key in ["status", "telemetry"] {
        if v.get(key) == Some(&json!("ELIDED")) {
            v[key] = serde_json::to_value(sample_status()).unwrap();
        }
    }
    if v.get("config") == Some(&json!("ELIDED")) {
        v["config"] = json!({});
    }
    v
}

fn sample_status() -> Status {
    serde_json::from_value(json!({
        "cycle": 1, "t_ns": 1000000, "axis_state": "enabled", "accepts_moves": true, "mode": "preload_bias",
        "policy": "degrade", "output_position_rad": 0.1, "target_position_rad": 0.1, "setpoint_rad": 0.1,
        "delta_rad": null, "in_position": true, "last_fault": {"node_id": 2, "code": "drive_fault", "emcy_code": 8961},
        "missed_frames_total": 0, "late_frames_total": 0, "recorder_dropped": 0,
        "recording": {"enabled": false, "ok": true, "error": null, "last_error": null, "dropped": 0, "lost": 0,
                      "files": 0, "failures": 0},
        "unexpected_frames": 0, "tx_queue_full": 0, "rx_dropped": 0, "rx_errors": 0,
        "health": {"torque_difference_nm": 0.0, "backlash_crossings": 0, "preload_torque_nm": 1.0,
                   "preload_loss_w": 0.1, "preload_energy_j": 2.0},
        "encoder_ok": true,
        "timing": {"wake_late_ns": 0, "wake_late_max_ns": 0, "compute_ns": 0, "compute_max_ns": 0, "overruns": 0,
                   "skipped_deadlines": 0, "next_deadline_ns": 2000000},
        "encoder": {"node_id": 10, "identity": null},
        "drives": [{"node_id": 1, "position_rad": 0.1, "torque_nm": 1.0, "state": "operation_enabled",
                    "active": true, "last_emcy": 0,
                    "identity": {"device_type": 131474, "vendor_id": 5525060, "product_code": null,
                                 "serial_number": null, "device_name": "a drive"}}]
    }))
    .unwrap()
}

/// Numbers compared as numbers (`30` and `30.0` alike), NaN as null.
fn normalise(v: &Value) -> Value {
    match v {
        Value::Number(n) => n.as_f64().map_or(Value::Null, |x| json!(x)),
        Value::Array(a) => Value::Array(a.iter().map(normalise).collect()),
        Value::Object(m) => Value::Object(m.iter().map(|(k, v)| (k.clone(), normalise(v))).collect()),
        other => other.clone(),
    }
}

/// Parses `v` as `T` and checks it goes back out as it came.
fn round_trip<T: DeserializeOwned + Serialize>(v: &Value, what: &str) {
    let t: T = serde_json::from_value(v.clone()).unwrap_or_else(|e| panic!("{what}: {e}: {v}"));
    let back = serde_json::to_value(&t).unwrap();
    assert_eq!(normalise(&back), normalise(v), "{what}: the type drops or adds a field");
}

fn body_round_trip<T: DeserializeOwned + Serialize>(reply: &Value, what: &str) {
    let t: T = reply::body(reply).unwrap_or_else(|e| panic!("{what} reply: {e}: {reply}"));
    let id = reply["id"].clone();
    assert_eq!(normalise(&ok_reply(&id, &t)), normalise(reply), "{what} reply: the type drops or adds a field");
}

#[test]
fn every_example_parses_into_its_type() {
    let examples = examples();
    assert!(examples.len() >= 20, "found only {} examples", examples.len());
    let mut last_cmd: Option<&'static str> = None;
    let (mut requests, mut replies) = (0, 0);
    for (dir, text) in &examples {
        let v = fill_elided(text);
        match dir {
            Dir::Request => {
                let raw = RawRequest::from_value(v.clone()).unwrap_or_else(|(_, r)| panic!("{text}: {r:?}"));
                let cmd = raw.cmd;
                let req: Request = raw.parse().unwrap_or_else(|r| panic!("{text}: {}", r.message));
                let back = req.to_line_value(&v.get("id").cloned().unwrap_or(Value::Null));
                let mut want = v.clone();
                want.as_object_mut().unwrap().entry("id").or_insert(Value::Null);
                assert_eq!(normalise(&back), normalise(&want), "{text}");
                last_cmd = Some(cmd);
                requests += 1;
            }
            Dir::Reply if v.get("telemetry").is_some() => round_trip::<Telemetry>(&v, text),
            Dir::Reply if v.get("event").is_some() => round_trip::<EventMessage>(&v, text),
            Dir::Reply if v["ok"] == false => {
                round_trip::<ErrorReply>(&v, text);
                assert!(code::ALL.contains(&v["error"]["code"].as_str().unwrap()), "{text}");
            }
            Dir::Reply => {
                replies += 1;
                match last_cmd.unwrap_or_else(|| panic!("a reply with no request before it: {text}")) {
                    "move" => body_round_trip::<MoveReply>(&v, text),
                    "move_together" => body_round_trip::<MoveTogetherReply>(&v, text),
                    "status" => body_round_trip::<StatusReply>(&v, text),
                    "subscribe" => body_round_trip::<SubscribeReply>(&v, text),
                    "config" => body_round_trip::<ConfigReply>(&v, text),
                    "version" => body_round_trip::<VersionReply>(&v, text),
                    "calibrate" => body_round_trip::<CalibrateReply>(&v, text),
                    "calibration_status" => body_round_trip::<CalibrationStatus>(&v, text),
                    "calibration_load" => body_round_trip::<LoadReply>(&v, text),
                    "calibration_cancel" => body_round_trip::<CancelReply>(&v, text),
                    "stop" | "quick_stop" | "enable" | "disable" | "fault_reset" | "set_mode" => {
                        body_round_trip::<StateReply>(&v, text)
                    }
                    other => panic!("no reply type for {other}: {text}"),
                }
            }
        }
    }
    assert!(requests >= 9 && replies >= 8, "{requests} requests, {replies} replies");
}

#[test]
fn the_status_table_names_the_status_fields() {
    let section = DOC.split("### `status`").nth(1).unwrap().split("\n### ").next().unwrap();
    let mut documented: Vec<String> = section
        .lines()
        .filter_map(|l| l.strip_prefix("| `"))
        .filter_map(|l| l.split('`').next())
        .map(str::to_owned)
        .collect();
    let Value::Object(m) = serde_json::to_value(sample_status()).unwrap() else { panic!() };
    let mut fields: Vec<String> = m.keys().cloned().collect();
    documented.sort();
    fields.sort();
    assert_eq!(documented, fields);
}

#[test]
fn every_command_and_error_code_is_documented() {
    for c in code::ALL {
        assert!(DOC.contains(&format!("`{c}`")), "docs/api.md lacks error code {c}");
    }
    for (c, needs_command) in COMMANDS {
        let access = if *needs_command { "command" } else { "read" };
        assert!(DOC.contains(&format!("| `{c}` | {access} |")), "docs/api.md's table lacks `{c}` with {access} access");
    }
    assert!(DOC.starts_with(&format!("# tandemd socket API (protocol {})", tandem_proto::PROTOCOL_VERSION)));
}

#[test]
fn the_identity_example_and_table_are_the_identity_object() {
    let section = DOC.split("### Device identity").nth(1).unwrap().split("\n### ").next().unwrap();
    let example = section.split("```text\n").nth(1).unwrap().split("```").next().unwrap();
    let v: Value = serde_json::from_str(example.trim()).unwrap();
    round_trip::<tandem_proto::status::Identity>(&v, example);
    let mut documented: Vec<&str> =
        section.lines().filter_map(|l| l.strip_prefix("| `")).filter_map(|l| l.split('`').next()).collect();
    let mut fields: Vec<&str> = v.as_object().unwrap().keys().map(String::as_str).collect();
    documented.sort();
    fields.sort();
    assert_eq!(documented, fields);
}
