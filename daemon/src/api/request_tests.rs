//! Tests of [`super::handle_request`]: every command, its refusals and their codes.

#![allow(clippy::unwrap_used, clippy::expect_used)]
use super::*;
use crate::telemetry::DriveStatus;
use proptest::prelude::*;
use serde_json::json;
use tandem_drivers::cia402::State402;
use tandem_proto::COMMANDS;
use tandem_proto::parse_angle;

pub(crate) const LIMITS: ApiLimits = ApiLimits {
    position_min_rad: -std::f64::consts::PI,
    position_max_rad: std::f64::consts::PI,
    velocity_limit_rad_s: 3.0,
    accel_limit_rad_s2: 30.0,
};

pub(crate) fn enabled() -> StatusSnapshot {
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
    s.drives[0] = DriveStatus {
        node_id: 1,
        position_rad: 0.24,
        torque_nm: 1.5,
        state: State402::default(),
        last_emcy: 0,
        identity: None,
    };
    s.drives[1] = DriveStatus {
        node_id: 2,
        position_rad: 0.26,
        torque_nm: -1.5,
        state: State402::default(),
        last_emcy: 0,
        identity: None,
    };
    s
}

fn req_in(line: &str, s: &StatusSnapshot, access: Access) -> (Value, Option<Command>) {
    let config = ConfigView::default();
    let ctx =
        RequestContext { status: s, limits: &LIMITS, access, max_rate_hz: 1000.0, config: &config, axis_name: None };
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
        (r#"{"cmd":"move","position":30,"unit":"deg","speed":2}"#, "`speed`"),
        (r#"{"cmd":"move","position":30,"unit":"deg","velocity":"fast"}"#, "`velocity`"),
        (r#"{"cmd":"set_mode"}"#, "`mode`"),
        (r#"{"cmd":"set_mode","mode":"turbo"}"#, "`mode`"),
        (r#"{"cmd":"subscribe","rate_hz":"10"}"#, "`rate_hz`"),
        (r#"{"cmd":"subscribe","events":1}"#, "`events`"),
        (r#"{"cmd":"subscribe","rate_hz":0,"events":false}"#, "nothing"),
        (r#"{"cmd":"config","format":"yaml"}"#, "`format`"),
        (r#"{"cmd":"status","verbose":true}"#, "`verbose`"),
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
        axis_name: None,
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
        axis_name: None,
    };
    let (reply, _) = handle_request(r#"{"cmd":"config"}"#, &ctx);
    assert_eq!(reply["config"], json!({"a": {"b": 1}}));
    assert_eq!(reply["source"], "x.toml");
    let (reply, _) = handle_request(r#"{"cmd":"config","format":"toml"}"#, &ctx);
    assert_eq!(reply["config"], "[a]\nb = 1\n");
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
