//! The whole socket protocol through a real client against `tandemd` on the embedded emulator:
//! every command, every error code, `subscribe` at the cycle rate, and the robustness rules.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod api_common;

use std::io::{BufRead, BufReader, Write};
use std::os::unix::net::UnixStream;
use std::time::{Duration, Instant};

use api_common::{Daemon, code_of, wait_in_position, wait_state};
use serde_json::{Value, json};
use tandem_daemon::api::MAX_CLIENTS;
use tandem_proto::{ApiError, Client, MAX_LINE_BYTES};

fn req(c: &mut Client, v: Value) -> Value {
    c.request(&v).unwrap()
}

/// Sends `bytes`, then a status request, on one raw connection: returns the reply to `bytes`
/// and checks the connection still answers.
fn raw_then_status(d: &Daemon, bytes: &[u8]) -> Value {
    let mut s = UnixStream::connect(&d.socket).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
    s.write_all(bytes).unwrap();
    s.write_all(b"{\"id\":\"after\",\"cmd\":\"status\"}\n").unwrap();
    let mut r = BufReader::new(s);
    let mut read = || {
        let mut line = String::new();
        r.read_line(&mut line).unwrap();
        serde_json::from_str::<Value>(&line).unwrap()
    };
    let first = read();
    let second = read();
    assert_eq!((second["ok"].clone(), second["id"].clone()), (json!(true), json!("after")), "{second}");
    first
}

#[test]
fn every_command_and_error_code_over_the_socket() {
    let d = Daemon::start("api-protocol", "");
    let mut c = d.client();
    wait_state(&mut c, "enabled");

    // version, config, status.
    let v = req(&mut c, json!({"id": "v", "cmd": "version"}));
    assert_eq!(
        (v["ok"].clone(), v["id"].clone(), v["protocol"].clone(), v["access"].clone()),
        (json!(true), json!("v"), json!(1), json!("command"))
    );
    let cfg = req(&mut c, json!({"cmd": "config"}));
    assert_eq!(cfg["config"]["axis"]["drives"].as_array().unwrap().len(), 2);
    assert_eq!(cfg["config"]["daemon"]["period_ns"], 1_000_000);
    let toml = req(&mut c, json!({"cmd": "config", "format": "toml"}));
    assert!(toml["config"].as_str().unwrap().contains("[axis]"));
    let s = c.status().unwrap();
    for key in ["accepts_moves", "policy", "health", "unexpected_frames", "tx_queue_full"] {
        assert!(s.get(key).is_some(), "status lacks {key}");
    }

    // move with its own limits, in degrees; the reply gives them in SI.
    let r = req(
        &mut c,
        json!({"id": 1, "cmd": "move", "position": 30, "unit": "deg", "velocity": 90, "acceleration": 900}),
    );
    assert_eq!(r["ok"], true, "{r}");
    assert!((r["velocity_limit_rad_s"].as_f64().unwrap() - 90f64.to_radians()).abs() < 1e-12);
    let t0 = Instant::now();
    wait_in_position(&mut c, 30f64.to_radians());
    // 20 deg at 90 deg/s takes more than 0.22 s: the limit took effect.
    assert!(t0.elapsed() > Duration::from_millis(200), "{:?}", t0.elapsed());

    // Error codes, each leaving the connection usable and the target unchanged.
    assert_eq!(code_of(&raw_then_status(&d, b"{nope\n")), "bad_json");
    assert_eq!(code_of(&raw_then_status(&d, b"\xff\xfe\n")), "bad_json");
    assert_eq!(code_of(&req(&mut c, json!([1, 2]))), "bad_request");
    assert_eq!(code_of(&req(&mut c, json!({"cmd": "move", "position": "30", "unit": "deg"}))), "bad_request");
    assert_eq!(code_of(&req(&mut c, json!({"cmd": "launch"}))), "unknown_cmd");
    assert_eq!(code_of(&req(&mut c, json!({"cmd": "move", "position": 200, "unit": "deg"}))), "out_of_range");
    assert_eq!(
        code_of(&req(&mut c, json!({"cmd": "move", "position": 40, "unit": "deg", "velocity": 1000}))),
        "out_of_range"
    );
    assert_eq!(code_of(&req(&mut c, json!({"cmd": "subscribe", "rate_hz": 1001}))), "out_of_range");
    assert_eq!(code_of(&req(&mut c, json!({"cmd": "fault_reset"}))), "bad_state");
    let mut huge = vec![b'x'; MAX_LINE_BYTES + 10];
    huge.push(b'\n');
    assert_eq!(code_of(&raw_then_status(&d, &huge)), "too_large");
    assert_eq!(c.status().unwrap()["target_position_rad"], json!(30f64.to_radians()));

    // busy: far more pipelined commands than the ring of 64 holds in one cycle.
    {
        let mut s = UnixStream::connect(&d.socket).unwrap();
        s.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
        let n = 3000;
        let batch: String = (0..n).map(|i| format!("{{\"id\":{i},\"cmd\":\"stop\"}}\n")).collect();
        s.write_all(batch.as_bytes()).unwrap();
        let mut r = BufReader::new(s);
        let (mut ok, mut busy) = (0, 0);
        for _ in 0..n {
            let mut line = String::new();
            r.read_line(&mut line).unwrap();
            let v: Value = serde_json::from_str(&line).unwrap();
            if v["ok"] == true {
                ok += 1;
            } else {
                assert_eq!(code_of(&v), "busy");
                busy += 1;
            }
        }
        // Whether the ring of 64 fills depends on how far the API thread gets ahead of the
        // control thread, that is on the machine's load; every command gets exactly one reply,
        // queued or busy, at any speed. (That a full ring answers busy is
        // api::server::tests::full_command_ring_replies_busy, on a ring nothing drains.)
        eprintln!("pipelined stops: {ok} queued, {busy} busy (a figure, not asserted)");
        assert_eq!(ok + busy, n);
    }

    // stop, quick_stop, set_mode. The burst above may still fill the ring when it ends (the
    // control thread drains 64 a cycle, whenever it gets a CPU): a stop then answers busy until
    // it has drained, and is queued after that, at any speed.
    let t0 = Instant::now();
    let reply = loop {
        let reply = req(&mut c, json!({"cmd": "stop"}));
        if reply["ok"] == true || code_of(&reply) != "busy" {
            break reply;
        }
        assert!(t0.elapsed() < Duration::from_secs(60), "the command ring never drained after the burst");
        std::thread::sleep(Duration::from_millis(10));
    };
    assert_eq!(reply["queued"], true, "{reply}");
    assert_eq!(req(&mut c, json!({"cmd": "quick_stop"}))["queued"], true);
    assert_eq!(req(&mut c, json!({"cmd": "set_mode", "mode": "preload_bias"}))["queued"], false);
    assert_eq!(req(&mut c, json!({"cmd": "set_mode", "mode": "single"}))["queued"], true);
    let t0 = Instant::now();
    while c.status().unwrap()["mode"] != "single" {
        assert!(t0.elapsed() < Duration::from_secs(60), "mode never single");
        std::thread::sleep(Duration::from_millis(10));
    }
    assert_eq!(req(&mut c, json!({"cmd": "set_mode", "mode": "preload_bias"}))["queued"], true);

    // subscribe at the cycle rate: telemetry over 1 s; events arrive for a move. How many
    // messages come in a second depends on how often the API thread and the control thread get
    // a CPU (a loaded machine gave 638 at 1000 Hz), so that figure is printed, not asserted.
    // What holds at any speed: messages come, each is a later cycle than the one before (never
    // a repeat), never faster than asked, and `dropped` only counts up.
    let mut sub = d.client();
    let r = sub.subscribe(1000.0, true).unwrap();
    assert_eq!(r["rate_hz"], 1000.0);
    let t0 = Instant::now();
    let (mut telemetry, mut last_cycle, mut dropped) = (0u32, 0u64, 0u64);
    while t0.elapsed() < Duration::from_secs(1) || telemetry == 0 {
        assert!(t0.elapsed() < Duration::from_secs(30), "no telemetry in 30 s");
        let m = sub.next_message().unwrap();
        if let Some(t) = m.get("telemetry") {
            let cycle = t["cycle"].as_u64().unwrap();
            assert!(cycle > last_cycle, "a cycle was sent twice");
            last_cycle = cycle;
            telemetry += 1;
            let now_dropped = m["dropped"].as_u64().unwrap();
            assert!(now_dropped >= dropped, "dropped went down: {dropped} -> {now_dropped}");
            dropped = now_dropped;
        }
    }
    let wall = t0.elapsed();
    eprintln!(
        "subscribe at 1000 Hz: {telemetry} telemetry messages in {wall:?}, {dropped} dropped (a figure, not asserted)"
    );
    // At most one early message after a stall; otherwise no faster than 1 kHz.
    assert!(u128::from(telemetry) <= wall.as_millis() + 2, "{telemetry} messages in {wall:?}: faster than asked");
    let mut events = d.client();
    events.subscribe(0.0, true).unwrap();
    c.move_to(20f64.to_radians()).unwrap();
    let mut kinds = Vec::new();
    let t0 = Instant::now();
    while !kinds.iter().any(|k| k == "in_position") {
        assert!(t0.elapsed() < Duration::from_secs(60), "events seen: {kinds:?}");
        let m = events.next_message().unwrap();
        assert!(m.get("telemetry").is_none(), "rate 0 sends no telemetry");
        kinds.push(m["event"]["kind"].as_str().unwrap().to_owned());
    }
    assert!(kinds.contains(&"target".to_owned()), "{kinds:?}");
    assert_eq!(req(&mut sub, json!({"cmd": "unsubscribe"}))["ok"], true);

    // disable, then a move is refused and changes nothing; enable again.
    assert_eq!(req(&mut c, json!({"cmd": "disable"}))["queued"], true);
    wait_state(&mut c, "disabled");
    let before = c.status().unwrap()["target_position_rad"].clone();
    let r = req(&mut c, json!({"cmd": "move", "position": 10, "unit": "deg"}));
    assert_eq!(code_of(&r), "not_enabled");
    assert!(r["error"]["message"].as_str().unwrap().contains("disabled"));
    assert_eq!(c.status().unwrap()["target_position_rad"], before);
    assert_eq!(code_of(&req(&mut c, json!({"cmd": "set_mode", "mode": "single"}))), "bad_state");
    assert_eq!(req(&mut c, json!({"cmd": "disable"}))["queued"], false);
    assert_eq!(req(&mut c, json!({"cmd": "enable"}))["queued"], true);
    wait_state(&mut c, "enabled");
    c.move_to(25f64.to_radians()).unwrap();
    wait_in_position(&mut c, 25f64.to_radians());

    // Too many clients: the next one gets busy and is closed; the others keep working.
    // The two dropped clients free their slots once the server has seen them go, which takes
    // as long as the machine makes it: each new client retries until it is admitted.
    drop((sub, events));
    let many: Vec<Client> = (0..MAX_CLIENTS - 1)
        .map(|_| {
            let t0 = Instant::now();
            loop {
                let mut m = d.client();
                match m.status() {
                    Ok(_) => return m,
                    Err(e) => assert!(t0.elapsed() < Duration::from_secs(60), "never admitted: {e}"),
                }
                std::thread::sleep(Duration::from_millis(20));
            }
        })
        .collect();
    let extra = UnixStream::connect(&d.socket).unwrap();
    extra.set_read_timeout(Some(Duration::from_secs(30))).unwrap();
    let mut line = String::new();
    BufReader::new(extra).read_line(&mut line).unwrap();
    assert!(line.contains("\"busy\""), "{line}");
    drop(many);

    // A client leaving mid-request harms nothing; the cut-off move never runs.
    {
        let mut s = UnixStream::connect(&d.socket).unwrap();
        s.write_all(br#"{"cmd":"move","position":5,"unit":"de"#).unwrap();
    }
    std::thread::sleep(Duration::from_millis(50));
    let s = c.status().unwrap();
    assert_eq!(s["target_position_rad"], json!(25f64.to_radians()));
    assert!(Client::connect(&d.socket).unwrap().status().is_ok());
    assert!(!matches!(c.version(), Err(ApiError::Closed)));
    d.stop();
}
