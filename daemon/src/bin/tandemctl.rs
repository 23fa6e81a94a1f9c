//! `tandemctl`: command-line client for `tandemd`'s socket API (see `docs/api.md`).
//!
//! Exit codes: 0 ok, 1 refused by the daemon, 2 usage error, 3 cannot connect or talk to the
//! daemon, 4 timeout, 5 not permitted (socket permissions or a read-only connection).

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::{Duration, Instant};

use std::io::{IsTerminal, Write};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use clap::{CommandFactory, Parser, Subcommand};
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
        daemon, 4 timeout, 5 not permitted (socket permissions, or a read-only connection).",
    after_help = "Examples:\n  tandemctl status\n  tandemctl move 30deg\n  \
        tandemctl move 45deg --velocity 90deg --accel 900deg\n  \
        tandemctl move -0.5rad --no-wait\n  tandemctl watch\n  tandemctl --json status\n  \
        tandemctl completions bash > /etc/bash_completion.d/tandemctl"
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

        /// Velocity limit for this move, per second, e.g. 90deg (default: the axis limit)
        #[arg(long, value_name = "ANGLE", value_parser = api::parse_angle)]
        velocity: Option<f64>,

        /// Acceleration limit for this move, per second squared, e.g. 900deg (default: the axis limit)
        #[arg(long, value_name = "ANGLE", value_parser = api::parse_angle)]
        accel: Option<f64>,
    },

    /// Stop the axis with a profiled deceleration; the drives stay enabled
    Stop {
        /// Stop at the quick-stop deceleration (4x the axis deceleration)
        #[arg(long)]
        quick: bool,
    },

    /// Enable the drives (CiA 402 enable sequence, preload ramped in) and wait until enabled
    Enable {
        #[command(flatten)]
        wait: WaitArgs,
    },

    /// Ramp the torque out and disable the drives, and wait until disabled
    Disable {
        #[command(flatten)]
        wait: WaitArgs,
    },

    /// Clear a fault (fault reset, then the enable sequence) and wait until enabled
    Reset {
        #[command(flatten)]
        wait: WaitArgs,
    },

    /// Change the control mode: single, preload or preload_bias
    Mode {
        /// single | preload | preload_bias
        #[arg(value_parser = ["single", "preload", "preload_bias"])]
        mode: String,
    },

    /// A live view of positions, targets, torques, eps, delta, health and cycle timing (q to quit)
    #[command(long_about = "A live view of the axis, refreshed in place: output, target and \
        setpoint, each drive's position, reference (setpoint + eps + delta) and torque, delta, \
        health figures, the cycle rate and missed frames, and the latest events. Quit with q or \
        Ctrl-C. With --json (or when stdout is not a terminal) it prints one JSON line per \
        telemetry or event message instead.")]
    Watch {
        /// Refresh rate in Hz
        #[arg(long, default_value_t = 10.0)]
        rate: f64,
    },

    /// Print the daemon's effective config (JSON), or the TOML it was loaded from
    Config {
        /// Print the TOML text instead of the effective config
        #[arg(long)]
        toml: bool,
    },

    /// Show the axis state, positions and each drive
    #[command(long_about = "Show the axis state, control mode, output and target positions, \
        the preload offset and one line per drive. With --json, print the daemon's status \
        object as pretty JSON; its field names are a stable contract (docs/api.md).")]
    Status,

    /// Show the versions of tandemctl and of the daemon, and the protocol version
    Version,

    /// Print a shell completion script (bash, zsh, fish, elvish, powershell)
    Completions { shell: clap_complete::Shell },
}

#[derive(Debug, clap::Args)]
struct WaitArgs {
    /// Return as soon as the daemon accepts the command
    #[arg(long)]
    no_wait: bool,

    /// Give up waiting after this many seconds (exit code 4)
    #[arg(long, value_name = "SECS", default_value = "10", value_parser = parse_timeout)]
    timeout: Duration,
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

    fn io(message: String) -> Self {
        Self { exit: 3, message }
    }
}

impl From<ApiError> for Failure {
    fn from(e: ApiError) -> Self {
        let exit = match &e {
            ApiError::Refused { code, .. } if code == api::code::FORBIDDEN => 5,
            ApiError::Refused { .. } => 1,
            ApiError::Timeout => 4,
            ApiError::Connect { source, .. } if source.kind() == std::io::ErrorKind::PermissionDenied => 5,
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
    if let Cmd::Completions { shell } = &cli.command {
        clap_complete::generate(*shell, &mut Cli::command(), "tandemctl", &mut std::io::stdout());
        return Ok(());
    }
    let mut client = Client::connect(&cli.socket)?;
    match &cli.command {
        Cmd::Move { angle, no_wait, timeout, tolerance_counts, velocity, accel } => {
            let req = MoveRequest { target_rad: *angle, velocity_rad_s: *velocity, accel_rad_s2: *accel };
            cmd_move(&mut client, cli.json, req, *no_wait, *timeout, *tolerance_counts)
        }
        Cmd::Stop { quick } => {
            let cmd = if *quick { "quick_stop" } else { "stop" };
            simple(&mut client, cli.json, cmd, json!({}), None)
        }
        Cmd::Enable { wait } => simple(&mut client, cli.json, "enable", json!({}), Some((wait, &["enabled"][..]))),
        Cmd::Disable { wait } => simple(&mut client, cli.json, "disable", json!({}), Some((wait, &["disabled"][..]))),
        Cmd::Reset { wait } => {
            simple(&mut client, cli.json, "fault_reset", json!({}), Some((wait, &["enabled", "degraded"][..])))
        }
        Cmd::Mode { mode } => simple(&mut client, cli.json, "set_mode", json!({"mode": mode}), None),
        Cmd::Status => cmd_status(&mut client, cli.json),
        Cmd::Watch { rate } => cmd_watch(&mut client, cli.json, *rate),
        Cmd::Config { toml } => cmd_config(&mut client, cli.json, *toml),
        Cmd::Version => cmd_version(&mut client, cli.json),
        Cmd::Completions { .. } => Ok(()),
    }
}

struct MoveRequest {
    target_rad: f64,
    velocity_rad_s: Option<f64>,
    accel_rad_s2: Option<f64>,
}

/// Sends a command and, with `wait`, polls the status until the axis is in one of `states`.
fn simple(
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
        let status = client.status()?;
        let state = text(&status, "axis_state").to_owned();
        if states.contains(&state.as_str()) {
            if json_out {
                print_pretty(&status);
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
    mv: MoveRequest,
    no_wait: bool,
    timeout: Duration,
    tolerance_counts: u32,
) -> Result<(), Failure> {
    let target_rad = mv.target_rad;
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

fn cmd_config(client: &mut Client, json_out: bool, toml: bool) -> Result<(), Failure> {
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

/// Puts the terminal in non-canonical, no-echo mode for `watch` and restores it on drop.
struct RawTerminal {
    saved: Option<nix::sys::termios::Termios>,
}

impl RawTerminal {
    fn new() -> Self {
        use nix::sys::termios::{LocalFlags, SetArg, tcgetattr, tcsetattr};
        let stdin = std::io::stdin();
        let Ok(saved) = tcgetattr(&stdin) else { return Self { saved: None } };
        let mut raw = saved.clone();
        // Keep ISIG, so Ctrl-C still raises SIGINT, which watch turns into a clean exit.
        raw.local_flags.remove(LocalFlags::ICANON | LocalFlags::ECHO);
        let _ = tcsetattr(&stdin, SetArg::TCSANOW, &raw);
        print!("\x1b[?25l\x1b[2J");
        Self { saved: Some(saved) }
    }
}

impl Drop for RawTerminal {
    fn drop(&mut self) {
        if let Some(saved) = &self.saved {
            let _ = nix::sys::termios::tcsetattr(std::io::stdin(), nix::sys::termios::SetArg::TCSANOW, saved);
        }
        println!("\x1b[?25h");
        let _ = std::io::stdout().flush();
    }
}

fn cmd_watch(client: &mut Client, json_out: bool, rate_hz: f64) -> Result<(), Failure> {
    let quit = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register(sig, Arc::clone(&quit)).map_err(|e| Failure::io(format!("signal {sig}: {e}")))?;
    }
    let config = client.call("config", json!({"format": "json"}))?;
    let eps: Vec<f64> = config["config"]["axis"]["drives"]
        .as_array()
        .map(|d| d.iter().map(|x| x["eps_rad"].as_f64().unwrap_or(0.0)).collect())
        .unwrap_or_default();
    let reply = client.subscribe(rate_hz, true)?;
    let rate = reply["rate_hz"].as_f64().unwrap_or(rate_hz);
    client.set_timeout(Duration::from_millis(200))?;
    let live = !json_out && std::io::stdout().is_terminal();
    let _terminal = live.then(RawTerminal::new);
    if live {
        let q = Arc::clone(&quit);
        // Reads keys until q; the thread ends with the process.
        let _ = std::thread::Builder::new().name("tandemctl-keys".into()).spawn(move || {
            use std::io::Read;
            let mut byte = [0u8; 1];
            while std::io::stdin().read(&mut byte).is_ok_and(|n| n == 1) {
                if byte[0] == b'q' || byte[0] == b'Q' {
                    q.store(true, Ordering::Relaxed);
                    return;
                }
            }
        });
    }
    let mut events: std::collections::VecDeque<String> = std::collections::VecDeque::new();
    let mut last: Option<(u64, u64)> = None;
    let mut cycle_hz = f64::NAN;
    while !quit.load(Ordering::Relaxed) {
        let msg = match client.next_message() {
            Ok(m) => m,
            Err(ApiError::Timeout) => {
                // A timeout poisons nothing here: stream lines need no pairing with requests.
                continue;
            }
            Err(e) => return Err(e.into()),
        };
        if !live {
            println!("{msg}");
            continue;
        }
        if let Some(e) = msg.get("event") {
            let mut line = format!("{:>9} {}", e["cycle"], text(e, "kind"));
            for (k, v) in e.as_object().into_iter().flatten() {
                if !matches!(k.as_str(), "kind" | "cycle" | "t_ns") {
                    line.push_str(&format!(" {k}={v}"));
                }
            }
            if events.len() >= 6 {
                events.pop_front();
            }
            events.push_back(line);
        }
        if let Some(s) = msg.get("telemetry") {
            let (cycle, t_ns) = (s["cycle"].as_u64().unwrap_or(0), s["t_ns"].as_u64().unwrap_or(0));
            if let Some((c0, t0)) = last
                && t_ns > t0
            {
                cycle_hz = (cycle - c0.min(cycle)) as f64 * 1e9 / (t_ns - t0) as f64;
            }
            last = Some((cycle, t_ns));
            let dropped = msg["dropped"].as_u64().unwrap_or(0);
            print!("\x1b[H{}", watch_screen(s, &eps, cycle_hz, rate, dropped, &events));
            let _ = std::io::stdout().flush();
        }
    }
    Ok(())
}

/// One screen of `watch`; every line ends by clearing the rest of it.
fn watch_screen(
    s: &Value,
    eps: &[f64],
    cycle_hz: f64,
    rate: f64,
    dropped: u64,
    events: &std::collections::VecDeque<String>,
) -> String {
    let mut out = String::new();
    let mut line = |l: String| {
        out.push_str(&l);
        out.push_str("\x1b[K\n");
    };
    line(format!(
        "tandem watch — axis {} · mode {} · policy {}   (q to quit)",
        text(s, "axis_state"),
        text(s, "mode"),
        text(s, "policy")
    ));
    line(String::new());
    let setpoint = num(s, "setpoint_rad");
    let delta = num(s, "delta_rad");
    let target = num(s, "target_position_rad");
    let output = num(s, "output_position_rad");
    line(format!(
        "output   {:>11.4} deg     target {:>11.4} deg   error {:>+9.1} counts",
        output.to_degrees(),
        target.to_degrees(),
        rad_to_counts(output - target)
    ));
    line(format!(
        "setpoint {:>11.4} deg     delta  {:>+11.4} deg   in position {}",
        setpoint.to_degrees(),
        delta.to_degrees(),
        if s["in_position"] == true { "yes" } else { "no" }
    ));
    line(String::new());
    line("drive  state                    active  position deg  reference deg   eps deg  torque Nm  emcy".into());
    for (i, d) in s["drives"].as_array().map(Vec::as_slice).unwrap_or_default().iter().enumerate() {
        let e = eps.get(i).copied().unwrap_or(0.0);
        line(format!(
            "{:>5}  {:<24} {:<6} {:>12.4} {:>14.4} {:>9.3} {:>10.3}  {:#06x}",
            d["node_id"].as_u64().unwrap_or(0),
            text(d, "state"),
            if d["active"] == true { "yes" } else { "no" },
            deg(d, "position_rad"),
            (setpoint + e + delta).to_degrees(),
            e.to_degrees(),
            num(d, "torque_nm"),
            d["last_emcy"].as_u64().unwrap_or(0)
        ));
    }
    line(String::new());
    let h = &s["health"];
    line(format!(
        "health   torque diff {:>7.3} Nm   preload {:>7.3} Nm   loss {:>7.3} W   energy {:>9.2} J   backlash crossings {}",
        num(h, "torque_difference_nm"),
        num(h, "preload_torque_nm"),
        num(h, "preload_loss_w"),
        num(h, "preload_energy_j"),
        h["backlash_crossings"].as_u64().unwrap_or(0)
    ));
    line(format!(
        "timing   cycle {:>10}   {:>7.1} Hz   missed frames {}   unexpected {}   tx full {}   recorder dropped {}",
        s["cycle"].as_u64().unwrap_or(0),
        cycle_hz,
        s["missed_frames_total"].as_u64().unwrap_or(0),
        s["unexpected_frames"].as_u64().unwrap_or(0),
        s["tx_queue_full"].as_u64().unwrap_or(0),
        s["recorder_dropped"].as_u64().unwrap_or(0)
    ));
    line(format!("view     {rate:.0} Hz, {dropped} messages dropped   last fault: {}", fault_text(s)));
    line(String::new());
    line("events".into());
    for i in 0..6 {
        line(events.get(i).cloned().unwrap_or_default());
    }
    out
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
