//! `tandemctl`: command-line client for `tandemd`'s socket API (see `docs/api.md`).
//!
//! Exit codes: 0 ok, 1 refused by the daemon, 2 usage error, 3 cannot connect or talk to the
//! daemon, 4 timeout, 5 not permitted (socket permissions or a read-only connection), 130
//! interrupted (`evaluate`, after printing the results so far).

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
        daemon, 4 timeout, 5 not permitted (socket permissions, or a read-only connection), \
        130 interrupted (evaluate, after printing the results so far).",
    after_help = "Examples:\n  tandemctl status\n  tandemctl move 30deg\n  \
        tandemctl move 45deg --velocity 90deg --accel 900deg\n  \
        tandemctl move -0.5rad --no-wait\n  tandemctl watch\n  tandemctl --json status\n  \
        tandemctl calibrate --out /var/lib/tandem/joint1.toml\n  tandemctl calibration status\n  \
        tandemctl evaluate --targets 100 --seed 7 --plot hist.png\n  \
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

        /// Largest output-encoder error, in counts of the daemon's output encoder
        /// (axis.output_encoder.counts_per_rev), accepted as arrived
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

    /// Run a calibration job in the daemon (learn eps(y*) and delta(y*)) and wait for it
    #[command(
        long_about = "Run a calibration job in the daemon: at each grid point it positions \
        the axis repeatedly from alternating directions with each trial eps, keeps the eps of \
        least spread and sets delta = target - mean (the paper's section 5-6). Then it fits a \
        least-squares cubic spline and a small MLP, writes the calibration file, validates it \
        and puts it in force. It runs on whatever the daemon drives (the embedded emulator in \
        real time, or hardware), within the axis limits, in preload mode (switched to and back).\n\n\
        Progress and the estimated time left go to stderr while it runs. Ctrl-C cancels the job \
        (the previous calibration stays in force); so does `tandemctl stop`. With --no-wait it \
        returns once the job started; follow it with `tandemctl calibration status`.\n\n\
        Angles are in degrees. Without options: 5..90 deg every 5 deg, candidates \
        0.3,0.5,0.75,1.0,1.3,1.8 deg, 10 repeats, approaches below,above, 2 deg approach, 60 \
        knots (at most points - 2), spline, the file calibration-<axis>.toml beside the socket.",
        after_help = "Examples:\n  tandemctl calibrate --out /var/lib/tandem/joint1.toml\n  \
        tandemctl calibrate --grid 5:90:0.5 --repeats 30 --golden 0.2:2.0:6\n  \
        tandemctl calibrate --grid 10:40:10 --eps-candidates 0.75 --repeats 2 --no-wait"
    )]
    Calibrate(CalibrateArgs),

    /// Position the axis at N random targets and report the error statistics and a histogram
    #[command(
        long_about = "Position the axis at N random targets and report the error: mean, \
        variance, standard deviation, maximum and the time to settle, with a histogram (the \
        paper's Fig. 7). The targets are drawn uniformly from --range with --seed; each is \
        approached alternately from --approach-deg below and above: a move to the start angle, \
        a hold, then the move to the target and --settle-s of waiting before the error is read. \
        It runs over the socket API (moves and status) in real time, on whatever the daemon \
        drives, in the mode and with the calibration the daemon has.\n\n\
        The error is measured on the output encoder, the only output position tandemd has: it \
        cannot know the true output, so the figures include the encoder's quantisation (up to \
        half a count) and cannot show an error the encoder does not see. (tandem-calibrate \
        evaluate compares the emulator's true output instead.)\n\n\
        Progress and the time left go to stderr. Ctrl-C (or SIGTERM) stops the axis and prints \
        the results so far (exit code 130). A range whose start angles fall outside the axis \
        limits is refused.",
        after_help = "Examples:\n  tandemctl evaluate --targets 100 --seed 7\n  \
        tandemctl evaluate --targets 20 --range 10:40 --approach-deg 2 --settle-s 2 --plot hist.png\n  \
        tandemctl --json evaluate --targets 6"
    )]
    Evaluate(EvaluateArgs),

    /// Calibration: the job's state and the calibration in force, cancel the job, load a file
    Calibration {
        #[command(subcommand)]
        action: CalAction,
    },

    /// Print a shell completion script (bash, zsh, fish, elvish, powershell)
    Completions { shell: clap_complete::Shell },
}

#[derive(Debug, Subcommand)]
enum CalAction {
    /// Show the job's state, progress and time left, and which calibration is in force
    Status,
    /// Cancel the running job; the previous calibration stays in force
    Cancel,
    /// Load a calibration file and put it in force (a bad file is refused, the old one stays)
    Load {
        /// The calibration file (TOML, as written by `calibrate` or tandem-calibrate)
        file: PathBuf,
        /// Which fit of the file to use (default: the file's own `model`)
        #[arg(long, value_parser = ["spline", "mlp"])]
        model: Option<String>,
    },
}

#[derive(Debug, clap::Args)]
struct CalibrateArgs {
    /// Reference grid START:STOP:STEP in degrees
    #[arg(long, value_name = "START:STOP:STEP", default_value = "5:90:5", conflicts_with = "paper_grid")]
    grid: String,
    /// The paper's grid: 5:90:0.5 (171 points)
    #[arg(long)]
    paper_grid: bool,
    /// eps candidates in degrees (the paper's search: the one of least spread is kept)
    #[arg(long, value_name = "LIST", default_value = "0.3,0.5,0.75,1.0,1.3,1.8", conflicts_with = "golden")]
    eps_candidates: String,
    /// Golden-section search of the spread over [LO, HI] degrees with N evaluations instead
    #[arg(long, value_name = "LO:HI:N")]
    golden: Option<String>,
    /// Positionings per eps trial (at least 2)
    #[arg(long, default_value_t = 10)]
    repeats: usize,
    /// Approach directions, cycled over the repeats: below, above or both
    #[arg(long, value_name = "LIST", default_value = "below,above")]
    approach: String,
    /// Distance of the approach point from the target, degrees
    #[arg(long, value_name = "DEG", default_value_t = 2.0)]
    approach_distance_deg: f64,
    /// Spline breakpoints (clamped to points - 2)
    #[arg(long, default_value_t = 60)]
    knots: usize,
    /// The fit the daemon uses: spline or mlp (both are written)
    #[arg(long, default_value = "spline", value_parser = ["spline", "mlp"])]
    model: String,
    /// MLP training iterations
    #[arg(long, value_name = "N", default_value_t = 35_000)]
    mlp_iterations: usize,
    /// Where the daemon writes the calibration file (default: calibration-AXIS.toml beside the socket)
    #[arg(long, value_name = "FILE")]
    out: Option<PathBuf>,
    /// Return as soon as the job started
    #[arg(long)]
    no_wait: bool,
    /// Give up waiting after this many seconds (exit code 4; the job carries on)
    #[arg(long, value_name = "SECS", value_parser = parse_timeout)]
    timeout: Option<Duration>,
}

#[derive(Debug, clap::Args)]
struct EvaluateArgs {
    /// How many random targets
    #[arg(long, value_name = "N", default_value_t = 100, value_parser = clap::value_parser!(u32).range(1..=1_000_000))]
    targets: u32,
    /// Seed of the random targets (the same seed gives the same targets)
    #[arg(long, value_name = "S", default_value_t = 7)]
    seed: u64,
    /// Targets are drawn from LO:HI degrees
    #[arg(long, value_name = "LO:HI", default_value = "5:90", allow_hyphen_values = true, value_parser = parse_range_deg)]
    range: (f64, f64),
    /// Each target is approached from this many degrees below, then above, alternately
    #[arg(long, value_name = "DEG", default_value_t = 3.0, value_parser = parse_approach_deg)]
    approach_deg: f64,
    /// Seconds from the move to the target until the error is read
    #[arg(long, value_name = "SECS", default_value = "3", value_parser = parse_timeout)]
    settle_s: Duration,
    /// Seconds held at the start angle before the move to the target
    #[arg(long, value_name = "SECS", default_value = "0.3", value_parser = parse_timeout)]
    hold_s: Duration,
    /// Also write the error histogram (the paper's Fig. 7) to this PNG file
    #[arg(long, value_name = "FILE")]
    plot: Option<PathBuf>,
}

fn parse_range_deg(s: &str) -> Result<(f64, f64), String> {
    let bad = || format!("{s:?} is not LO:HI in degrees with LO < HI, e.g. 5:90");
    let (lo, hi) = s.split_once(':').ok_or_else(bad)?;
    let lo: f64 = lo.trim().parse().map_err(|_| bad())?;
    let hi: f64 = hi.trim().parse().map_err(|_| bad())?;
    if lo.is_finite() && hi.is_finite() && lo < hi { Ok((lo, hi)) } else { Err(bad()) }
}

fn parse_approach_deg(s: &str) -> Result<f64, String> {
    match s.trim().parse::<f64>() {
        Ok(v) if v.is_finite() && (0.0..=180.0).contains(&v) => Ok(v),
        _ => Err(format!("{s:?} is not an approach distance in degrees from 0 to 180")),
    }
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
    if let Cmd::Calibrate(a) = &cli.command {
        // A usage error is reported as one, before any connection.
        calibrate_request(a)?;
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
        Cmd::Calibrate(a) => cmd_calibrate(&mut client, cli.json, a),
        Cmd::Evaluate(a) => evaluate::run(&mut client, cli.json, a),
        Cmd::Calibration { action } => match action {
            CalAction::Status => cmd_calibration_status(&mut client, cli.json),
            CalAction::Cancel => {
                let reply = raw_request(&mut client, cli.json, &json!({"id": 1, "cmd": "calibration_cancel"}))?;
                if cli.json {
                    println!("{reply}");
                } else {
                    println!("calibration job {}: cancelling", reply.get("job").unwrap_or(&Value::Null));
                }
                Ok(())
            }
            CalAction::Load { file, model } => cmd_calibration_load(&mut client, cli.json, file, model.as_deref()),
        },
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
    // The tolerance is in the daemon's encoder counts, whatever its resolution.
    let cpr = if no_wait {
        api::OUTPUT_COUNTS_PER_REV
    } else {
        counts_per_rev(&client.call("config", json!({"format": "json"}))?)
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
        let status = client.status()?;
        let output_rad = num(&status, "output_position_rad");
        let reported_target_rad = num(&status, "target_position_rad");
        let error_rad = output_rad - accepted_rad;
        let error_counts = rad_to_counts(error_rad, cpr);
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
    let cpr = counts_per_rev(&config);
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
            print!("\x1b[H{}", watch_screen(s, &eps, cpr, cycle_hz, rate, dropped, &events));
            let _ = std::io::stdout().flush();
        }
    }
    Ok(())
}

/// One screen of `watch`; every line ends by clearing the rest of it.
fn watch_screen(
    s: &Value,
    eps: &[f64],
    cpr: f64,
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
        rad_to_counts(output - target, cpr)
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

fn calibrate_request(a: &CalibrateArgs) -> Result<Value, Failure> {
    let grid = if a.paper_grid { [5.0, 90.0, 0.5] } else { triple(&a.grid, "--grid")? };
    let eps = match &a.golden {
        Some(g) => json!({"golden_deg": triple(g, "--golden")?}),
        None => {
            let c: Vec<f64> =
                a.eps_candidates.split(',').map(|x| x.trim().parse::<f64>()).collect::<Result<_, _>>().map_err(
                    |_| Failure {
                        exit: 2,
                        message: format!("--eps-candidates: expected numbers, got {:?}", a.eps_candidates),
                    },
                )?;
            json!({"candidates_deg": c})
        }
    };
    let approaches: Vec<&str> = a.approach.split(',').map(str::trim).collect();
    if let Some(bad) = approaches.iter().find(|x| !matches!(**x, "below" | "above")) {
        return Err(Failure { exit: 2, message: format!("--approach: {bad:?} is not below or above") });
    }
    let mut req = json!({
        "id": 1,
        "cmd": "calibrate",
        "grid_deg": grid,
        "eps": eps,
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
    Ok(req)
}

fn calibration_status(client: &mut Client) -> Result<Value, Failure> {
    Ok(api::check_ok(client.request(&json!({"id": 1, "cmd": "calibration_status"}))?)?)
}

fn progress_line(st: &Value) -> String {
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

fn cmd_calibrate(client: &mut Client, json_out: bool, a: &CalibrateArgs) -> Result<(), Failure> {
    let req = calibrate_request(a)?;
    let reply = raw_request(client, json_out, &req)?;
    let job = reply.get("job").and_then(Value::as_u64).unwrap_or(0);
    if a.no_wait {
        if json_out {
            println!("{reply}");
        } else {
            println!(
                "calibration job {job} started: {} points, {} positionings, to {}",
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

fn cmd_calibration_status(client: &mut Client, json_out: bool) -> Result<(), Failure> {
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

fn cmd_calibration_load(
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

fn rad_to_counts(rad: f64, counts_per_rev: f64) -> f64 {
    rad / std::f64::consts::TAU * counts_per_rev
}

/// The output encoder's counts per revolution from a `config` reply (2^17 from a daemon too old
/// to say).
fn counts_per_rev(config: &Value) -> f64 {
    config["config"]["axis"]["output_encoder"]["counts_per_rev"].as_f64().unwrap_or(api::OUTPUT_COUNTS_PER_REV)
}

/// `tandemctl evaluate`: random positionings over the API, the error on the output encoder.
mod evaluate {
    use super::*;
    use tandem_daemon::calibration::bench::{self, Outcome, Trial};
    use tandem_daemon::calibration::plot;

    /// The error band, in output-encoder counts, within which the output counts as settled
    /// (as `tandem-calibrate evaluate`).
    const SETTLE_BAND_COUNTS: f64 = 3.0;
    /// Longest wait for a move to the start angle to finish its profile.
    const PROFILE_TIMEOUT: Duration = Duration::from_secs(30);

    /// Why a positioning did not finish.
    enum Stop {
        Interrupted,
        Failed(Failure),
    }

    impl From<ApiError> for Stop {
        fn from(e: ApiError) -> Self {
            Self::Failed(e.into())
        }
    }

    struct Axis {
        min_rad: f64,
        max_rad: f64,
        count_rad: f64,
        mode: String,
    }

    pub fn run(client: &mut Client, json_out: bool, a: &EvaluateArgs) -> Result<(), Failure> {
        let quit = Arc::new(AtomicBool::new(false));
        for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
            signal_hook::flag::register(sig, Arc::clone(&quit))
                .map_err(|e| Failure::io(format!("signal {sig}: {e}")))?;
        }
        let config = client.call("config", json!({"format": "json"}))?;
        let ax = &config["config"]["axis"];
        let cpr = counts_per_rev(&config);
        let status = client.status()?;
        let axis = Axis {
            min_rad: num(ax, "position_min_rad"),
            max_rad: num(ax, "position_max_rad"),
            count_rad: std::f64::consts::TAU / cpr,
            mode: text(&status, "mode").to_owned(),
        };
        let (lo, hi) = a.range;
        let (need_lo, need_hi) = (lo - a.approach_deg, hi + a.approach_deg);
        let (min_deg, max_deg) = (axis.min_rad.to_degrees(), axis.max_rad.to_degrees());
        if !(need_lo >= min_deg && need_hi <= max_deg) {
            return Err(Failure {
                exit: 2,
                message: format!(
                    "--range {lo}:{hi} with --approach-deg {} needs the axis from {need_lo} to {need_hi} deg; \
                     its limits are {min_deg} to {max_deg} deg",
                    a.approach_deg
                ),
            });
        }
        if status.get("accepts_moves") != Some(&Value::Bool(true)) {
            return Err(Failure::refused(format!(
                "the axis is {} and takes no moves (tandemctl enable, or tandemctl reset after a fault)",
                text(&status, "axis_state")
            )));
        }
        let trials = bench::random_trials(a.targets as usize, a.seed, lo, hi, a.approach_deg);
        let tty = std::io::stderr().is_terminal();
        let t0 = Instant::now();
        let mut done: Vec<Outcome> = Vec::with_capacity(trials.len());
        let mut stop = None;
        for (k, t) in trials.iter().enumerate() {
            match position(client, t, a, &axis, &quit) {
                Ok(o) => {
                    done.push(o);
                    let per = t0.elapsed().as_secs_f64() / done.len() as f64;
                    let left = per * (trials.len() - done.len()) as f64;
                    let from = if t.start_rad < t.target_rad { "below" } else { "above" };
                    let line = format!(
                        "[{}/{}] {:.3} deg from {from}: error {:+.4} deg ({:+.1} counts), settled in {:.2} s; {} left",
                        k + 1,
                        trials.len(),
                        t.target_rad.to_degrees(),
                        o.error_rad.to_degrees(),
                        o.error_rad / axis.count_rad,
                        o.settle_s,
                        duration_text(left)
                    );
                    if tty {
                        eprint!("\r{line}    ");
                    } else {
                        eprintln!("{line}");
                    }
                }
                Err(s) => {
                    stop = Some(s);
                    break;
                }
            }
        }
        if tty {
            eprintln!();
        }
        let interrupted = matches!(stop, Some(Stop::Interrupted));
        if interrupted {
            // Stop the axis where it is; the result is reported either way.
            let stopped = client.call("stop", json!({}));
            eprintln!(
                "interrupted after {} of {} positionings{}",
                done.len(),
                trials.len(),
                if stopped.is_ok() { "; the axis was stopped" } else { "; the stop was refused" }
            );
        }
        report(json_out, a, &axis, &done, trials.len(), t0.elapsed().as_secs_f64())?;
        match stop {
            None => Ok(()),
            Some(Stop::Interrupted) => Err(Failure {
                exit: 130,
                message: format!("evaluation interrupted ({} of {} positionings)", done.len(), trials.len()),
            }),
            Some(Stop::Failed(f)) => Err(f),
        }
    }

    fn duration_text(s: f64) -> String {
        if s >= 3600.0 {
            format!("{:.0} h {:.0} min", (s / 3600.0).floor(), (s % 3600.0) / 60.0)
        } else if s >= 60.0 {
            format!("{:.0} min {:.0} s", (s / 60.0).floor(), s % 60.0)
        } else {
            format!("{s:.0} s")
        }
    }

    /// Sleep one poll interval; Interrupted on Ctrl-C.
    fn tick(quit: &AtomicBool) -> Result<(), Stop> {
        if quit.load(Ordering::Relaxed) {
            return Err(Stop::Interrupted);
        }
        std::thread::sleep(POLL_INTERVAL);
        if quit.load(Ordering::Relaxed) { Err(Stop::Interrupted) } else { Ok(()) }
    }

    /// The axis still takes moves; otherwise why not, as a failure.
    fn check_axis(status: &Value, what: &str) -> Result<(), Stop> {
        if status.get("accepts_moves") == Some(&Value::Bool(true)) {
            return Ok(());
        }
        Err(Stop::Failed(Failure::refused(format!(
            "axis is {} (last fault: {}) during {what}; output at {:.4} deg",
            text(status, "axis_state"),
            fault_text(status),
            deg(status, "output_position_rad")
        ))))
    }

    /// One positioning: to the start angle, hold, to the target, wait, read the output encoder.
    fn position(
        client: &mut Client,
        t: &Trial,
        a: &EvaluateArgs,
        axis: &Axis,
        quit: &AtomicBool,
    ) -> Result<Outcome, Stop> {
        let what = format!("the move to {:.3} deg", t.start_rad.to_degrees());
        let start = client.move_to(t.start_rad)?;
        let deadline = Instant::now() + PROFILE_TIMEOUT;
        loop {
            let st = client.status()?;
            check_axis(&st, &what)?;
            // The profile is done when the setpoint sits on the target the daemon accepted.
            if (num(&st, "target_position_rad") - start).abs() <= TARGET_MATCH_RAD
                && (num(&st, "setpoint_rad") - start).abs() <= TARGET_MATCH_RAD
            {
                break;
            }
            if Instant::now() >= deadline {
                return Err(Stop::Failed(Failure::timeout(format!(
                    "{what} did not finish in {} s",
                    PROFILE_TIMEOUT.as_secs()
                ))));
            }
            tick(quit)?;
        }
        // Hold and settle times are the axis's own (the status' `t_ns`, on the daemon's clock):
        // on the embedded emulator's simulated clock a loaded machine slows the axis down, and
        // a window in wall time would then measure less motion.
        let axis_s = |st: &serde_json::Value| num(st, "t_ns") * 1e-9;
        let hold_from = axis_s(&client.status()?);
        while axis_s(&client.status()?) - hold_from < a.hold_s.as_secs_f64() {
            tick(quit)?;
        }
        let what = format!("the move to {:.3} deg", t.target_rad.to_degrees());
        let target = client.move_to(t.target_rad)?;
        let mut t_cmd: Option<f64> = None;
        let mut trace: Vec<(f64, f64)> = Vec::new();
        loop {
            let st = client.status()?;
            check_axis(&st, &what)?;
            let now = axis_s(&st);
            let elapsed = now - *t_cmd.get_or_insert(now);
            trace.push((elapsed, num(&st, "output_position_rad")));
            if elapsed >= a.settle_s.as_secs_f64() {
                break;
            }
            tick(quit)?;
        }
        let last = trace.last().map_or(f64::NAN, |p| p.1);
        let band = SETTLE_BAND_COUNTS * axis.count_rad;
        // Settled from the first sample after the last one outside the band around the final reading.
        let settle_s = match trace.iter().rposition(|p| (p.1 - last).abs() > band) {
            Some(i) => trace.get(i + 1).map_or(trace[i].0, |p| p.0),
            None => 0.0,
        };
        Ok(Outcome { trial: Trial { start_rad: start, target_rad: target }, error_rad: last - target, settle_s })
    }

    fn report(
        json_out: bool,
        a: &EvaluateArgs,
        axis: &Axis,
        done: &[Outcome],
        total: usize,
        wall_s: f64,
    ) -> Result<(), Failure> {
        let s = bench::stats(done);
        let count_deg = axis.count_rad.to_degrees();
        let range = (s.max_abs_deg * 1.05).max(count_deg * 5.0);
        let mut plot_error = None;
        if let Some(p) = &a.plot
            && !done.is_empty()
        {
            let fonts = plot::fonts();
            if !fonts.ok {
                eprintln!("warning: {}", plot::NO_FONT_HINT);
            }
            let title = format!("error on the output encoder, {} targets, mode {}", done.len(), axis.mode);
            match plot::histograms(p, &[(&title, done)], range, &fonts) {
                Ok(()) => eprintln!("wrote {}", p.display()),
                Err(e) => plot_error = Some(Failure::io(format!("{}: {e}", p.display()))),
            }
        }
        if json_out {
            let positionings: Vec<Value> = done
                .iter()
                .map(|o| {
                    json!({
                        "start_deg": o.trial.start_rad.to_degrees(),
                        "target_deg": o.trial.target_rad.to_degrees(),
                        "error_deg": o.error_rad.to_degrees(),
                        "error_counts": o.error_rad / axis.count_rad,
                        "settle_s": o.settle_s,
                    })
                })
                .collect();
            print_pretty(&json!({
                "measured_on": "output_encoder",
                "mode": axis.mode,
                "targets": total,
                "complete": done.len() == total,
                "seed": a.seed,
                "range_deg": [a.range.0, a.range.1],
                "approach_deg": a.approach_deg,
                "settle_window_s": a.settle_s.as_secs_f64(),
                "count_deg": count_deg,
                "wall_s": wall_s,
                "stats": {
                    "n": s.n,
                    "mean_deg": s.mean_deg,
                    "var_deg2": s.var_deg2,
                    "sd_deg": s.sd_deg,
                    "sd_counts": s.sd_deg / count_deg,
                    "max_abs_deg": s.max_abs_deg,
                    "settle_mean_s": s.settle_mean_s,
                    "settle_max_s": s.settle_max_s,
                },
                "positionings": positionings,
            }));
        } else {
            println!(
                "{} of {total} positionings in mode {}, targets {}..{} deg (seed {}), approached from {} deg below/above, \
                 error read {:.1} s after each move ({:.0} s in all)",
                s.n,
                axis.mode,
                a.range.0,
                a.range.1,
                a.seed,
                a.approach_deg,
                a.settle_s.as_secs_f64(),
                wall_s
            );
            println!(
                "error on the output encoder (tandemd cannot know the true output; one count is {count_deg:.5} deg, \
                 and each reading carries up to half a count of quantisation)"
            );
            if s.n > 0 {
                println!(
                    "mean {:+.5} deg  variance {:.3e} deg^2  sd {:.5} deg ({:.2} counts)  max {:.5} deg  \
                     settle {:.2} s (max {:.2})",
                    s.mean_deg,
                    s.var_deg2,
                    s.sd_deg,
                    s.sd_deg / count_deg,
                    s.max_abs_deg,
                    s.settle_mean_s,
                    s.settle_max_s
                );
                print!("{}", bench::histogram_text(done, 21, range));
            }
        }
        match plot_error {
            Some(f) => Err(f),
            None => Ok(()),
        }
    }
}
