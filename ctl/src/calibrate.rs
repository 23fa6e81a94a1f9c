//! `tandemctl calibrate` and `tandemctl calibration status | cancel | load`.

use std::io::IsTerminal;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use serde_json::{Value, json};
use tandem_proto::{Client, check_ok};

use crate::{CalibrateArgs, Failure, POLL_INTERVAL, num, print_pretty, raw_request, text};

/// A:B:C as three numbers.
fn triple(s: &str, what: &str) -> Result<[f64; 3], Failure> {
    let v: Vec<f64> =
        s.split(':').map(|x| x.trim().parse::<f64>()).collect::<Result<_, _>>().map_err(|_| usage(what, s))?;
    <[f64; 3]>::try_from(v).map_err(|_| usage(what, s))
}

fn usage(what: &str, s: &str) -> Failure {
    Failure { exit: 2, message: format!("{what}: expected A:B:C (numbers), got {s:?}") }
}

/// A path the daemon can use: absolute (the daemon does not know our working directory).
fn absolute(p: &std::path::Path) -> Result<PathBuf, Failure> {
    std::path::absolute(p).map_err(|e| Failure { exit: 2, message: format!("{}: {e}", p.display()) })
}

pub(crate) fn calibrate_request(a: &CalibrateArgs) -> Result<Value, Failure> {
    let grid = if a.paper_grid { [5.0, 90.0, 0.5] } else { triple(&a.grid, "--grid")? };
    let eps = match (&a.golden, &a.eps_candidates) {
        (Some(g), _) => Some(json!({"golden_deg": triple(g, "--golden")?})),
        (None, Some(list)) => {
            let c: Vec<f64> =
                list.split(',').map(|x| x.trim().parse::<f64>()).collect::<Result<_, _>>().map_err(|_| Failure {
                    exit: 2,
                    message: format!("--eps-candidates: expected numbers, got {list:?}"),
                })?;
            Some(json!({"candidates_deg": c}))
        }
        (None, None) => None,
    };
    let approaches: Vec<&str> = a.approach.split(',').map(str::trim).collect();
    if let Some(bad) = approaches.iter().find(|x| !matches!(**x, "below" | "above")) {
        return Err(Failure { exit: 2, message: format!("--approach: {bad:?} is not below or above") });
    }
    let mut req = json!({
        "id": 1,
        "cmd": "calibrate",
        "grid_deg": grid,
        "repeats": a.repeats,
        "approaches": approaches,
        "approach_distance_deg": a.approach_distance_deg,
        "knots": a.knots,
        "model": a.model,
        "mlp_iterations": a.mlp_iterations,
    });
    if let Some(out) = &a.out {
        req["out"] = json!(absolute(out)?.display().to_string());
    }
    if let Some(eps) = eps {
        req["eps"] = eps;
    }
    req["tune"] = json!(if a.tune_only {
        "only"
    } else if a.no_tune {
        "no"
    } else {
        "first"
    });
    if let Some(n) = a.tune_repeats {
        req["tune_repeats"] = json!(n);
    }
    Ok(req)
}

fn calibration_status(client: &mut Client) -> Result<Value, Failure> {
    Ok(check_ok(client.request(&json!({"id": 1, "cmd": "calibration_status"}))?)?)
}

fn progress_line(st: &Value) -> String {
    if st.get("stage").and_then(Value::as_str) == Some("identifying") {
        return format!(
            "calibration {}: identifying the axis (torque experiments on the bus), elapsed {:.0} s",
            text(st, "state"),
            num(st, "elapsed_s")
        );
    }
    let done = st.get("positionings_done").and_then(Value::as_u64).unwrap_or(0);
    let total = st.get("positionings_total").and_then(Value::as_u64).unwrap_or(0);
    let eta = match st.get("eta_s").and_then(Value::as_f64) {
        Some(s) => format!("{s:.0} s"),
        None => "?".into(),
    };
    format!(
        "calibration {}: {done}/{total} positionings ({:.1} %), point {}/{}, elapsed {:.0} s, left {eta}",
        text(st, "state"),
        100.0 * done as f64 / total.max(1) as f64,
        (st.get("point").and_then(Value::as_u64).unwrap_or(0) + 1)
            .min(st.get("points").and_then(Value::as_u64).unwrap_or(0)),
        st.get("points").and_then(Value::as_u64).unwrap_or(0),
        num(st, "elapsed_s"),
    )
}

fn in_force_text(st: &Value) -> String {
    let f = st.get("in_force").cloned().unwrap_or(Value::Null);
    match text(&f, "origin") {
        "none" => "none (the configured eps, no feed-forward)".into(),
        origin => format!(
            "{} ({}; from {origin}{}, since {})",
            f.get("file").and_then(Value::as_str).unwrap_or("axis.calibration_file"),
            text(&f, "model"),
            f.get("job").and_then(Value::as_u64).map_or(String::new(), |j| format!(" {j}")),
            text(&f, "since")
        ),
    }
}

pub(crate) fn cmd_calibrate(client: &mut Client, json_out: bool, a: &CalibrateArgs) -> Result<(), Failure> {
    let req = calibrate_request(a)?;
    let reply = raw_request(client, json_out, &req)?;
    let job = reply.get("job").and_then(Value::as_u64).unwrap_or(0);
    if a.no_wait {
        if json_out {
            println!("{reply}");
        } else {
            println!(
                "calibration job {job} started (tuning: {}): {} points, {} positionings, to {}",
                reply.get("tune").and_then(Value::as_str).unwrap_or("no"),
                reply.get("points").unwrap_or(&Value::Null),
                reply.get("positionings_total").unwrap_or(&Value::Null),
                text(&reply, "out")
            );
        }
        return Ok(());
    }
    let quit = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register(sig, Arc::clone(&quit)).map_err(|e| Failure::io(format!("signal {sig}: {e}")))?;
    }
    let tty = std::io::stderr().is_terminal();
    let t0 = Instant::now();
    let mut cancel_sent = false;
    let mut last_line = String::new();
    let mut last_print = Instant::now();
    loop {
        if quit.load(Ordering::Relaxed) && !cancel_sent {
            cancel_sent = true;
            eprintln!("\ncancelling calibration job {job}...");
            // The job may have ended meanwhile; the status below tells.
            let _ = client.request(&json!({"id": 2, "cmd": "calibration_cancel"}));
        }
        let st = calibration_status(client)?;
        let state = text(&st, "state").to_owned();
        let this_job = st.get("job").and_then(Value::as_u64) == Some(job);
        if !this_job {
            return Err(Failure::refused(format!(
                "calibration job {job} was replaced by job {}",
                st.get("job").unwrap_or(&Value::Null)
            )));
        }
        match state.as_str() {
            "running" | "fitting" => {
                let line = progress_line(&st);
                if tty {
                    eprint!("\r{line}    ");
                } else if line != last_line && last_print.elapsed() >= Duration::from_millis(500) {
                    eprintln!("{line}");
                    last_print = Instant::now();
                }
                last_line = line;
            }
            "done" => {
                let installed = st.get("in_force").and_then(|f| f.get("job")).and_then(Value::as_u64) == Some(job);
                if installed {
                    if tty {
                        eprintln!();
                    }
                    if json_out {
                        print_pretty(&st);
                    } else {
                        println!(
                            "calibration job {job} done: {} positionings in {:.1} s; written to {}",
                            st.get("positionings_done").unwrap_or(&Value::Null),
                            num(&st, "elapsed_s"),
                            text(&st, "out")
                        );
                        println!("in force: {}", in_force_text(&st));
                    }
                    return Ok(());
                }
            }
            "cancelled" | "failed" => {
                if tty {
                    eprintln!();
                }
                if json_out {
                    print_pretty(&st);
                }
                return Err(Failure::refused(format!(
                    "calibration job {job} {state}: {}",
                    st.get("error").and_then(Value::as_str).unwrap_or("no reason given")
                )));
            }
            _ => {}
        }
        if let Some(t) = a.timeout
            && t0.elapsed() >= t
        {
            return Err(Failure::timeout(format!(
                "calibration job {job} still {state} after {:.1} s; it carries on (tandemctl calibration status)",
                t.as_secs_f64()
            )));
        }
        std::thread::sleep(Duration::from_millis(100));
    }
}

pub(crate) fn cmd_calibration_status(client: &mut Client, json_out: bool) -> Result<(), Failure> {
    let st = calibration_status(client)?;
    if json_out {
        print_pretty(&st);
        return Ok(());
    }
    match text(&st, "state") {
        "idle" => println!("calibration: no job has run"),
        _ => {
            println!("{} (job {})", progress_line(&st), st.get("job").unwrap_or(&Value::Null));
            if let Some(e) = st.get("error").and_then(Value::as_str) {
                println!("error: {e}");
            }
            println!("file: {}", text(&st, "out"));
        }
    }
    println!("in force: {}", in_force_text(&st));
    Ok(())
}

pub(crate) fn cmd_calibration_load(
    client: &mut Client,
    json_out: bool,
    file: &std::path::Path,
    model: Option<&str>,
) -> Result<(), Failure> {
    let file = absolute(file)?;
    let mut req = json!({"id": 1, "cmd": "calibration_load", "file": file.display().to_string()});
    if let Some(m) = model {
        req["model"] = json!(m);
    }
    let reply = raw_request(client, json_out, &req)?;
    // Wait (briefly) until the control thread has put it in force.
    let t0 = Instant::now();
    loop {
        let st = calibration_status(client)?;
        let f = st.get("in_force").cloned().unwrap_or(Value::Null);
        if text(&f, "origin") == "load" && f.get("file").and_then(Value::as_str) == Some(&file.display().to_string()) {
            if json_out {
                print_pretty(&st);
            } else {
                println!("in force: {}", in_force_text(&st));
            }
            return Ok(());
        }
        if t0.elapsed() > Duration::from_secs(5) {
            return Err(Failure::timeout(format!(
                "{} ({}) was accepted but is not in force after 5 s",
                file.display(),
                text(&reply, "model")
            )));
        }
        std::thread::sleep(POLL_INTERVAL);
    }
}
