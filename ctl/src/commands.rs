//! The one-shot commands: move, stop, enable, disable, reset, mode, status, config, version.

use std::time::{Duration, Instant};

use serde_json::{Value, json};
use tandem_proto::status::Status;
use tandem_proto::{Client, check_ok};

use crate::{
    Failure, POLL_INTERVAL, TARGET_MATCH_RAD, WaitArgs, counts_per_rev, fault_text, print_pretty, rad_to_counts, text,
    typed,
};

pub(crate) struct MoveRequest {
    pub(crate) target_rad: f64,
    pub(crate) velocity_rad_s: Option<f64>,
    pub(crate) accel_rad_s2: Option<f64>,
}

/// Sends a command and, with `wait`, polls the status until the axis is in one of `states`.
pub(crate) fn simple(
    client: &mut Client,
    json_out: bool,
    cmd: &str,
    fields: Value,
    wait: Option<(&WaitArgs, &[&str])>,
) -> Result<(), Failure> {
    let mut req = fields;
    req["cmd"] = json!(cmd);
    req["id"] = json!(1);
    let reply = raw_request(client, json_out, &req)?;
    let Some((wait, states)) = wait.filter(|(w, _)| !w.no_wait) else {
        if json_out {
            println!("{reply}");
        } else if reply.get("queued") == Some(&Value::Bool(false)) {
            println!("{cmd}: nothing to do ({})", text(&reply, "note"));
        } else {
            println!("{cmd}: accepted");
        }
        return Ok(());
    };
    let deadline = Instant::now() + wait.timeout;
    loop {
        let raw = client.status()?;
        let status: Status = typed(&raw, "status")?;
        let state = status.axis_state.clone();
        if states.contains(&state.as_str()) {
            if json_out {
                print_pretty(&raw);
            } else {
                println!("axis {state}");
            }
            return Ok(());
        }
        if state == "faulted" {
            return Err(Failure::refused(format!("{cmd}: axis faulted (last fault: {})", fault_text(&status))));
        }
        if Instant::now() >= deadline {
            return Err(Failure::timeout(format!(
                "{cmd}: axis still {state} after {:.1} s (waiting for {})",
                wait.timeout.as_secs_f64(),
                states.join(" or ")
            )));
        }
        std::thread::sleep(POLL_INTERVAL);
    }
}

/// Sends `req`; with `--json` the reply is printed whether it is an error or not.
pub(crate) fn raw_request(client: &mut Client, json_out: bool, req: &Value) -> Result<Value, Failure> {
    let reply = client.request(req)?;
    if json_out && reply.get("ok") == Some(&Value::Bool(false)) {
        println!("{reply}");
    }
    Ok(check_ok(reply)?)
}

pub(crate) fn cmd_move(
    client: &mut Client,
    json_out: bool,
    mv: MoveRequest,
    no_wait: bool,
    timeout: Duration,
    tolerance_counts: Option<u32>,
) -> Result<(), Failure> {
    let target_rad = mv.target_rad;
    // The tolerance is in the daemon's encoder counts, whatever its resolution; by default the
    // axis's own in-position tolerance.
    let (cpr, tolerance_counts) = if no_wait {
        (tandem_proto::OUTPUT_COUNTS_PER_REV, tolerance_counts.unwrap_or(0))
    } else {
        let config = client.get_config()?;
        (counts_per_rev(&config), tolerance_counts.unwrap_or(config.axis.in_position_counts))
    };
    let mut req = json!({"id": 1, "cmd": "move", "position": target_rad, "unit": "rad"});
    if let Some(v) = mv.velocity_rad_s {
        req["velocity"] = json!(v);
    }
    if let Some(a) = mv.accel_rad_s2 {
        req["acceleration"] = json!(a);
    }
    let reply = raw_request(client, json_out, &req)?;
    let accepted_rad = reply.get("target_rad").and_then(Value::as_f64).unwrap_or(target_rad);
    if no_wait {
        if json_out {
            println!("{reply}");
        } else {
            println!("moving to {:.4} deg", accepted_rad.to_degrees());
        }
        return Ok(());
    }

    let deadline = Instant::now() + timeout;
    loop {
        let raw = client.status()?;
        let status: Status = typed(&raw, "status")?;
        let output_rad = status.output_position_rad;
        let reported_target_rad = status.target_position_rad;
        let error_rad = output_rad - accepted_rad;
        let error_counts = rad_to_counts(error_rad, cpr);
        let arrived = status.in_position
            && (reported_target_rad - accepted_rad).abs() <= TARGET_MATCH_RAD
            && error_counts.abs() <= f64::from(tolerance_counts);
        if arrived {
            if json_out {
                print_pretty(&raw);
            } else {
                println!(
                    "in position at {:.4} deg (target {:.4} deg): error {:+.4} deg, {:+.1} counts",
                    output_rad.to_degrees(),
                    accepted_rad.to_degrees(),
                    error_rad.to_degrees(),
                    error_counts
                );
            }
            return Ok(());
        }
        let axis_state = status.axis_state.as_str();
        if axis_state != "enabled" && axis_state != "degraded" {
            return Err(Failure::refused(format!(
                "axis is {axis_state} (last fault: {}) before reaching {:.4} deg; output at {:.4} deg",
                fault_text(&status),
                accepted_rad.to_degrees(),
                output_rad.to_degrees()
            )));
        }
        if Instant::now() >= deadline {
            return Err(Failure::timeout(format!(
                "not in position after {:.1} s: output at {:.4} deg, target {:.4} deg, \
                 error {:+.4} deg ({:+.1} counts, tolerance {tolerance_counts})",
                timeout.as_secs_f64(),
                output_rad.to_degrees(),
                accepted_rad.to_degrees(),
                error_rad.to_degrees(),
                error_counts
            )));
        }
        std::thread::sleep(POLL_INTERVAL);
    }
}

/// A coordinated move: `move_together`, then (unless `no_wait`) a poll of every named axis's
/// status until each is in position at its target within `tolerance_counts` of its encoder.
pub(crate) fn cmd_move_together(
    client: &mut Client,
    json_out: bool,
    targets: &[(String, f64)],
    no_wait: bool,
    timeout: Duration,
    tolerance_counts: Option<u32>,
) -> Result<(), Failure> {
    let mut cpr = Vec::with_capacity(targets.len());
    let mut tolerance = Vec::with_capacity(targets.len());
    if !no_wait {
        for (axis, _) in targets {
            let reply = raw_request(client, json_out, &json!({"id": 1, "cmd": "config", "axis": axis}))?;
            let config: tandem_proto::ConfigJson = typed(reply.get("config").unwrap_or(&Value::Null), "config")?;
            cpr.push(counts_per_rev(&config));
            tolerance.push(tolerance_counts.unwrap_or(config.axis.in_position_counts));
        }
    }
    let map: serde_json::Map<String, Value> = targets.iter().map(|(n, rad)| (n.clone(), json!(rad))).collect();
    let req = json!({"id": 1, "cmd": "move_together", "targets": map, "unit": "rad"});
    let reply = raw_request(client, json_out, &req)?;
    let plan: tandem_proto::reply::MoveTogetherReply = tandem_proto::reply::body(&reply)
        .map_err(|e| Failure::from(tandem_proto::ApiError::BadReply(format!("move_together reply: {e}"))))?;
    if no_wait || !json_out {
        if json_out {
            println!("{reply}");
            return Ok(());
        }
        let names: Vec<String> = targets.iter().map(|(n, rad)| format!("{n} to {:.4} deg", rad.to_degrees())).collect();
        println!("moving {} together in {:.3} s", names.join(", "), plan.duration_s);
        if no_wait {
            return Ok(());
        }
    }
    let deadline = Instant::now() + timeout;
    loop {
        let mut arrived = 0;
        let mut statuses = Vec::with_capacity(targets.len());
        for (k, (axis, _)) in targets.iter().enumerate() {
            let reply = raw_request(client, json_out, &json!({"id": 1, "cmd": "status", "axis": axis}))?;
            let raw = reply.get("status").cloned().unwrap_or(Value::Null);
            let s: Status = typed(&raw, "status")?;
            let target = plan.axes.get(axis).map_or(f64::NAN, |a| a.target_rad);
            let error_counts = rad_to_counts(s.output_position_rad - target, cpr[k]);
            if s.in_position
                && (s.target_position_rad - target).abs() <= TARGET_MATCH_RAD
                && error_counts.abs() <= f64::from(tolerance[k])
            {
                arrived += 1;
            }
            if s.axis_state != "enabled" && s.axis_state != "degraded" {
                return Err(Failure::refused(format!(
                    "axis {axis} is {} (last fault: {}) before reaching {:.4} deg; output at {:.4} deg",
                    s.axis_state,
                    fault_text(&s),
                    target.to_degrees(),
                    s.output_position_rad.to_degrees()
                )));
            }
            statuses.push((axis, target, error_counts, raw, s));
        }
        if arrived == targets.len() {
            if json_out {
                let all: Vec<Value> = statuses.into_iter().map(|x| x.3).collect();
                print_pretty(&Value::Array(all));
            } else {
                for (axis, target, error_counts, _, s) in &statuses {
                    println!(
                        "{axis}: in position at {:.4} deg (target {:.4} deg): {:+.1} counts",
                        s.output_position_rad.to_degrees(),
                        target.to_degrees(),
                        error_counts
                    );
                }
            }
            return Ok(());
        }
        if Instant::now() >= deadline {
            let lines: Vec<String> = statuses
                .iter()
                .map(|(axis, target, e, _, s)| {
                    format!(
                        "{axis} at {:.4} deg (target {:.4}, {e:+.1} counts)",
                        s.output_position_rad.to_degrees(),
                        target.to_degrees()
                    )
                })
                .collect();
            return Err(Failure::timeout(format!(
                "not every axis in position after {:.1} s: {}",
                timeout.as_secs_f64(),
                lines.join("; ")
            )));
        }
        std::thread::sleep(POLL_INTERVAL);
    }
}

pub(crate) fn cmd_status(client: &mut Client, json_out: bool) -> Result<(), Failure> {
    let reply = raw_request(client, json_out, &json!({"id": 1, "cmd": "status"}))?;
    // A daemon with several axes answers a status naming none with every axis.
    if let Some(Value::Array(axes)) = reply.get("axes") {
        if json_out {
            print_pretty(&Value::Array(axes.clone()));
            return Ok(());
        }
        for (k, raw) in axes.iter().enumerate() {
            if k > 0 {
                println!();
            }
            let s: Status = typed(raw, "status")?;
            println!("== axis {} ==", s.axis.as_deref().unwrap_or("?"));
            print_status(&s);
        }
        return Ok(());
    }
    let raw = reply.get("status").cloned().unwrap_or(Value::Null);
    if json_out {
        print_pretty(&raw);
        return Ok(());
    }
    let s: Status = typed(&raw, "status")?;
    print_status(&s);
    Ok(())
}

/// One axis's status, as `tandemctl status` prints it.
fn print_status(s: &Status) {
    println!("axis      {} (mode {}, cycle {})", s.axis_state, s.mode, s.cycle);
    println!(
        "output    {:>10.4} deg   in position: {}",
        s.output_position_rad.to_degrees(),
        if s.in_position { "yes" } else { "no" }
    );
    println!(
        "target    {:>10.4} deg   setpoint {:.4} deg",
        s.target_position_rad.to_degrees(),
        s.setpoint_rad.to_degrees()
    );
    println!("delta     {:>10.4} deg", s.delta_rad.to_degrees());
    println!(
        "fault     {}   missed frames {}   recorder dropped {}",
        fault_text(s),
        s.missed_frames_total,
        s.recorder_dropped
    );
    for d in &s.drives {
        println!(
            "drive {:>3}  {:<24} {:>10.4} deg {:>9.3} Nm",
            d.node_id,
            d.state,
            d.position_rad.to_degrees(),
            d.torque_nm
        );
        println!("           {}", identity_text(d.identity.as_ref()));
    }
    if let Some(e) = &s.encoder {
        println!("encoder {:>3}  {}", e.node_id, if s.encoder_ok { "in use" } else { "lost" });
        println!("           {}", identity_text(e.identity.as_ref()));
    }
}

/// A device's identity in one line, worded as the daemon logs it; `-` for an object the device
/// does not have.
fn identity_text(id: Option<&tandem_proto::status::Identity>) -> String {
    let Some(id) = id else { return "identity not read yet".to_string() };
    let hex = |v: Option<u32>| v.map_or_else(|| "-".to_string(), |v| format!("0x{v:08X}"));
    format!(
        "device type 0x{:08X}, vendor id {}, product code {}, serial number {}, name {}",
        id.device_type,
        hex(id.vendor_id),
        hex(id.product_code),
        hex(id.serial_number),
        id.device_name.as_ref().map_or_else(|| "-".to_string(), |n| format!("{n:?}"))
    )
}

pub(crate) fn cmd_config(client: &mut Client, json_out: bool, toml: bool) -> Result<(), Failure> {
    let format = if toml { "toml" } else { "json" };
    let reply = raw_request(client, json_out, &json!({"id": 1, "cmd": "config", "format": format}))?;
    let config = reply.get("config").cloned().unwrap_or(Value::Null);
    match (&config, json_out) {
        (_, true) => println!("{reply}"),
        (Value::String(text), false) => print!("{text}"),
        (other, false) => print_pretty(other),
    }
    Ok(())
}

pub(crate) fn cmd_version(client: &mut Client, json_out: bool) -> Result<(), Failure> {
    let reply = raw_request(client, json_out, &json!({"id": 1, "cmd": "version"}))?;
    if json_out {
        println!("{reply}");
        return Ok(());
    }
    println!("tandemctl {}", env!("CARGO_PKG_VERSION"));
    let v: tandem_proto::reply::VersionReply = tandem_proto::reply::body(&reply)
        .map_err(|e| Failure::from(tandem_proto::ApiError::BadReply(format!("version: {e}"))))?;
    println!("tandemd   {} (protocol {})", v.version, v.protocol);
    Ok(())
}
