//! `tandemctl`: command-line client for `tandemd`'s socket API (see `docs/api.md`).
//!
//! Exit codes: 0 ok, 1 refused by the daemon, 2 usage error, 3 cannot connect or talk to the
//! daemon, 4 timeout.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::{Duration, Instant};

use clap::{Parser, Subcommand};
use serde_json::{Value, json};
use tandem_daemon::api::{self, ApiError, Client};

const POLL_INTERVAL: Duration = Duration::from_millis(20);
/// How closely the daemon's reported target must match the one sent; far below one count.
const TARGET_MATCH_RAD: f64 = 1e-9;

#[derive(Debug, Parser)]
#[command(
    name = "tandemctl",
    version,
    about = "Command and inspect tandemd, the dual-drive positioning daemon",
    long_about = "Command and inspect tandemd, the dual-drive positioning daemon.\n\n\
        tandemctl talks to tandemd over its Unix socket using newline-delimited JSON \
        (see docs/api.md).\n\n\
        Exit codes: 0 ok, 1 refused by the daemon, 2 usage error, 3 cannot connect to the \
        daemon, 4 timeout.",
    after_help = "Examples:\n  tandemctl status\n  tandemctl move 30deg\n  \
        tandemctl move -0.5rad --no-wait\n  tandemctl --json status"
)]
struct Cli {
    /// Path of tandemd's API socket
    #[arg(long, global = true, value_name = "PATH", default_value = api::DEFAULT_SOCKET_PATH)]
    socket: PathBuf,

    /// Print the daemon's JSON instead of human-readable text
    #[arg(long, global = true)]
    json: bool,

    #[command(subcommand)]
    command: Cmd,
}

#[derive(Debug, Subcommand)]
enum Cmd {
    /// Move the output to an absolute angle and wait until it is in position
    #[command(long_about = "Move the output to an absolute angle and wait until it is in \
        position.\n\n\
        The angle needs a unit: 30deg, \"30 deg\", 30°, -5.5deg or 0.52rad. Unless --no-wait is \
        given, tandemctl polls the status every 20 ms until the daemon reports the output in \
        position at the target sent and the output encoder is within --tolerance-counts of \
        it, then prints the final position and the error. With --json it prints the final \
        status object (or, with --no-wait, the daemon's move reply).")]
    Move {
        /// Target angle with a unit, e.g. 30deg or 0.52rad (negative: -5deg)
        #[arg(allow_hyphen_values = true, value_parser = api::parse_angle)]
        angle: f64,

        /// Return as soon as the daemon accepts the move
        #[arg(long)]
        no_wait: bool,

        /// Give up waiting after this many seconds (exit code 4)
        #[arg(long, value_name = "SECS", default_value = "10", value_parser = parse_timeout)]
        timeout: Duration,

        /// Largest output-encoder error, in counts (2^17 per rev), accepted as arrived
        #[arg(long, value_name = "N", default_value_t = 3)]
        tolerance_counts: u32,
    },

    /// Show the axis state, positions and each drive
    #[command(long_about = "Show the axis state, control mode, output and target positions, \
        the preload offset and one line per drive. With --json, print the daemon's status \
        object as pretty JSON; its field names are a stable contract (docs/api.md).")]
    Status,

    /// Show the versions of tandemctl and of the daemon, and the protocol version
    Version,
}

fn parse_timeout(s: &str) -> Result<Duration, String> {
    let secs: f64 = s.trim().parse().map_err(|_| format!("{s:?} is not a number of seconds"))?;
    if secs <= 0.0 {
        return Err("the timeout must be positive".into());
    }
    Duration::try_from_secs_f64(secs).map_err(|_| format!("{s:?} is not a usable timeout"))
}

/// Why tandemctl failed: the exit code and one line for stderr.
struct Failure {
    exit: u8,
    message: String,
}

impl Failure {
    fn refused(message: String) -> Self {
        Self { exit: 1, message }
    }

    fn timeout(message: String) -> Self {
        Self { exit: 4, message }
    }
}

impl From<ApiError> for Failure {
    fn from(e: ApiError) -> Self {
        let exit = match e {
            ApiError::Refused { .. } => 1,
            ApiError::Timeout => 4,
            _ => 3,
        };
        let message = match &e {
            ApiError::Connect { .. } => {
                format!("{e}; is tandemd running? Start it with `tandemd`, or pass --socket PATH")
            }
            ApiError::Refused { code, message } => format!("refused ({code}): {message}"),
            _ => e.to_string(),
        };
        Self { exit, message }
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match run(&cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(f) => {
            eprintln!("tandemctl: {}", f.message);
            ExitCode::from(f.exit)
        }
    }
}

fn run(cli: &Cli) -> Result<(), Failure> {
    let mut client = Client::connect(&cli.socket)?;
    match &cli.command {
        Cmd::Move { angle, no_wait, timeout, tolerance_counts } => {
            cmd_move(&mut client, cli.json, *angle, *no_wait, *timeout, *tolerance_counts)
        }
        Cmd::Status => cmd_status(&mut client, cli.json),
        Cmd::Version => cmd_version(&mut client, cli.json),
    }
}

/// Sends `req`; with `--json` the reply is printed whether it is an error or not.
fn raw_request(client: &mut Client, json_out: bool, req: &Value) -> Result<Value, Failure> {
    let reply = client.request(req)?;
    if json_out && reply.get("ok") == Some(&Value::Bool(false)) {
        println!("{reply}");
    }
    Ok(api::check_ok(reply)?)
}

fn cmd_move(
    client: &mut Client,
    json_out: bool,
    target_rad: f64,
    no_wait: bool,
    timeout: Duration,
    tolerance_counts: u32,
) -> Result<(), Failure> {
    let req = json!({"id": 1, "cmd": "move", "position": target_rad, "unit": "rad"});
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
        let status = client.status()?;
        let output_rad = num(&status, "output_position_rad");
        let reported_target_rad = num(&status, "target_position_rad");
        let error_rad = output_rad - accepted_rad;
        let error_counts = rad_to_counts(error_rad);
        let arrived = status.get("in_position") == Some(&Value::Bool(true))
            && (reported_target_rad - accepted_rad).abs() <= TARGET_MATCH_RAD
            && error_counts.abs() <= f64::from(tolerance_counts);
        if arrived {
            if json_out {
                print_pretty(&status);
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
        let axis_state = text(&status, "axis_state");
        if axis_state != "enabled" {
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

fn cmd_status(client: &mut Client, json_out: bool) -> Result<(), Failure> {
    let reply = raw_request(client, json_out, &json!({"id": 1, "cmd": "status"}))?;
    let status = reply.get("status").cloned().unwrap_or(Value::Null);
    if json_out {
        print_pretty(&status);
        return Ok(());
    }
    println!(
        "axis      {} (mode {}, cycle {})",
        text(&status, "axis_state"),
        text(&status, "mode"),
        status.get("cycle").and_then(Value::as_u64).unwrap_or(0)
    );
    println!(
        "output    {:>10.4} deg   in position: {}",
        deg(&status, "output_position_rad"),
        if status.get("in_position") == Some(&Value::Bool(true)) { "yes" } else { "no" }
    );
    println!(
        "target    {:>10.4} deg   setpoint {:.4} deg",
        deg(&status, "target_position_rad"),
        deg(&status, "setpoint_rad")
    );
    println!("delta     {:>10.4} deg", deg(&status, "delta_rad"));
    println!(
        "fault     {}   missed frames {}   recorder dropped {}",
        fault_text(&status),
        status.get("missed_frames_total").and_then(Value::as_u64).unwrap_or(0),
        status.get("recorder_dropped").and_then(Value::as_u64).unwrap_or(0)
    );
    let drives = status.get("drives").and_then(Value::as_array).map(Vec::as_slice).unwrap_or_default();
    for d in drives {
        println!(
            "drive {:>3}  {:<24} {:>10.4} deg {:>9.3} Nm",
            d.get("node_id").and_then(Value::as_u64).unwrap_or(0),
            text(d, "state"),
            deg(d, "position_rad"),
            num(d, "torque_nm")
        );
    }
    Ok(())
}

fn cmd_version(client: &mut Client, json_out: bool) -> Result<(), Failure> {
    let reply = raw_request(client, json_out, &json!({"id": 1, "cmd": "version"}))?;
    if json_out {
        println!("{reply}");
        return Ok(());
    }
    println!("tandemctl {}", env!("CARGO_PKG_VERSION"));
    println!(
        "tandemd   {} (protocol {})",
        text(&reply, "version"),
        reply.get("protocol").and_then(Value::as_u64).unwrap_or(0)
    );
    Ok(())
}

fn print_pretty(v: &Value) {
    // A serde_json::Value always serialises; the fallback is the compact form.
    println!("{}", serde_json::to_string_pretty(v).unwrap_or_else(|_| v.to_string()));
}

fn num(v: &Value, key: &str) -> f64 {
    v.get(key).and_then(Value::as_f64).unwrap_or(f64::NAN)
}

fn deg(v: &Value, key: &str) -> f64 {
    num(v, key).to_degrees()
}

fn text<'a>(v: &'a Value, key: &str) -> &'a str {
    v.get(key).and_then(Value::as_str).unwrap_or("?")
}

fn fault_text(status: &Value) -> String {
    match status.get("last_fault") {
        Some(f @ Value::Object(_)) => {
            format!("{} on node {}", text(f, "code"), f.get("node_id").and_then(Value::as_u64).unwrap_or(0))
        }
        _ => "none".into(),
    }
}

fn rad_to_counts(rad: f64) -> f64 {
    rad / std::f64::consts::TAU * api::OUTPUT_COUNTS_PER_REV
}
