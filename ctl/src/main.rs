//! `tandemctl`: command-line client for `tandemd`'s socket API (see `docs/api.md`).
//!
//! Exit codes: 0 ok, 1 refused by the daemon, 2 usage error, 3 cannot connect or talk to the
//! daemon, 4 timeout, 5 not permitted (socket permissions or a read-only connection), 130
//! interrupted (`evaluate`, after printing the results so far).

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use clap::{CommandFactory, Parser, Subcommand};
use serde_json::{Value, json};
use tandem_proto::status::Status;
use tandem_proto::{ApiError, Client, ConfigJson};

mod calibrate;
mod commands;
mod evaluate;
mod watch;

use calibrate::{calibrate_request, cmd_calibrate, cmd_calibration_load, cmd_calibration_status};
use commands::{MoveRequest, cmd_config, cmd_move, cmd_status, cmd_version, raw_request, simple};
use watch::cmd_watch;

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
        tandemctl --axis wrist move 30deg\n  tandemctl move shoulder=30deg elbow=-45deg\n  \
        tandemctl move 45deg --velocity 90deg --accel 900deg\n  \
        tandemctl move -0.5rad --no-wait\n  tandemctl watch\n  tandemctl --json status\n  \
        tandemctl calibrate --out /var/lib/tandem/joint1.toml\n  tandemctl calibration status\n  \
        tandemctl evaluate --targets 100 --seed 7\n  \
        tandemctl completions bash > /etc/bash_completion.d/tandemctl"
)]
struct Cli {
    /// Path of tandemd's API socket
    #[arg(long, global = true, value_name = "PATH", default_value = tandem_proto::DEFAULT_SOCKET_PATH)]
    socket: PathBuf,

    /// Print the daemon's JSON instead of human-readable text
    #[arg(long, global = true)]
    json: bool,

    /// The axis to command or show (`[[axes]] name`), on a daemon running several; the sole
    /// axis of a one-axis daemon needs none. Without it, `status`, `watch` and `stop` cover
    /// every axis.
    #[arg(long, global = true, value_name = "NAME")]
    axis: Option<String>,

    #[command(subcommand)]
    command: Cmd,
}

#[derive(Debug, Subcommand)]
enum Cmd {
    /// Move the output to an absolute angle and wait until it is in position; or several
    /// axes together (AXIS=ANGLE ...)
    #[command(long_about = "Move the output to an absolute angle and wait until it is in \
        position.\n\n\
        The angle needs a unit: 30deg, \"30 deg\", 30°, -5.5deg or 0.52rad. Unless --no-wait is \
        given, tandemctl polls the status every 20 ms until the daemon reports the output in \
        position at the target sent and the output encoder is within --tolerance-counts of \
        it, then prints the final position and the error. With --json it prints the final \
        status object (or, with --no-wait, the daemon's move reply).\n\n\
        A coordinated move names several axes: `tandemctl move shoulder=30deg elbow=-45deg`. \
        Every axis's profile is slowed to the slowest one's time, so they all arrive together, \
        and they start at the same deadline; it waits until every one is in position.")]
    Move {
        /// Target angle with a unit, e.g. 30deg or 0.52rad (negative: -5deg); or AXIS=ANGLE for
        /// each axis of a coordinated move
        #[arg(allow_hyphen_values = true, value_name = "ANGLE | AXIS=ANGLE")]
        target: String,

        /// The other axes of a coordinated move, AXIS=ANGLE each
        #[arg(value_name = "AXIS=ANGLE")]
        more: Vec<String>,

        /// Return as soon as the daemon accepts the move
        #[arg(long)]
        no_wait: bool,

        /// Give up waiting after this many seconds (exit code 4)
        #[arg(long, value_name = "SECS", default_value = "10", value_parser = parse_timeout)]
        timeout: Duration,

        /// Largest output-encoder error, in counts of the daemon's output encoder
        /// (axis.output_encoder.counts_per_rev), accepted as arrived (default: the axis's
        /// axis.in_position_counts, 3 in config/sim.toml)
        #[arg(long, value_name = "N")]
        tolerance_counts: Option<u32>,

        /// Velocity limit for this move, per second, e.g. 90deg (default: the axis limit)
        #[arg(long, value_name = "ANGLE", value_parser = tandem_proto::parse_angle)]
        velocity: Option<f64>,

        /// Acceleration limit for this move, per second squared, e.g. 900deg (default: the axis limit)
        #[arg(long, value_name = "ANGLE", value_parser = tandem_proto::parse_angle)]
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
        limits is refused.\n\n\
        The histogram as a PNG: save the JSON report and plot it with tandem-calibrate, which \
        has the plotting library tandemctl does without: `tandemctl --json evaluate > eval.json` \
        then `tandem-calibrate plot-evaluation eval.json --out hist.png`.",
        after_help = "Examples:\n  tandemctl evaluate --targets 100 --seed 7\n  \
        tandemctl evaluate --targets 20 --range 10:40 --approach-deg 2 --settle-s 2\n  \
        tandemctl --json evaluate --targets 6 > eval.json && tandem-calibrate plot-evaluation eval.json --out hist.png"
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
    /// eps candidates in degrees (the paper's search: the one of least spread is kept); default:
    /// around the tuned eps (x0.7 .. x1.4), or 0.3,0.5,0.75,1.0,1.3,1.8 with --no-tune
    #[arg(long, value_name = "LIST", conflicts_with = "golden")]
    eps_candidates: Option<String>,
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
    /// Only tune: identify the axis (experiments on the bus) and choose eps and every gain, no
    /// table; the file holds the tuning alone
    #[arg(long, conflicts_with = "no_tune")]
    tune_only: bool,
    /// No tuning: measure the table with the gains in force (as before tuning existed)
    #[arg(long)]
    no_tune: bool,
    /// Identification repeats of each experiment (the estimates' sd comes from their scatter)
    #[arg(long, value_name = "N")]
    tune_repeats: Option<u64>,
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
    /// Gone: the PNG histogram is drawn by `tandem-calibrate plot-evaluation` from `--json` output
    #[arg(long, value_name = "FILE", hide = true)]
    plot: Option<PathBuf>,
}

/// What `move`'s arguments say: one angle, or an angle for each of several axes.
enum MoveTargets {
    One(f64),
    Together(Vec<(String, f64)>),
}

fn parse_move_targets(args: &[String]) -> Result<MoveTargets, Failure> {
    let usage = |message: String| Failure { exit: 2, message };
    let named = args.iter().filter(|a| a.contains('=')).count();
    if named == 0 {
        if let [one] = args {
            return tandem_proto::parse_angle(one).map(MoveTargets::One).map_err(usage);
        }
        return Err(usage(format!(
            "move takes one angle, or AXIS=ANGLE for each axis of a coordinated move; got {}",
            args.join(" ")
        )));
    }
    if named != args.len() {
        return Err(usage("a coordinated move names every axis: AXIS=ANGLE AXIS=ANGLE ...".into()));
    }
    let mut out: Vec<(String, f64)> = Vec::with_capacity(args.len());
    for a in args {
        let (axis, angle) = a.split_once('=').unwrap_or((a, ""));
        let axis = axis.trim();
        if axis.is_empty() {
            return Err(usage(format!("{a:?}: no axis name before '='")));
        }
        if out.iter().any(|(n, _)| n == axis) {
            return Err(usage(format!("axis {axis} is named twice")));
        }
        let rad = tandem_proto::parse_angle(angle).map_err(|e| usage(format!("{axis}: {e}")))?;
        out.push((axis.to_owned(), rad));
    }
    Ok(MoveTargets::Together(out))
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

/// Reads a reply (or part of one) as its protocol type; a daemon that sends something else is
/// a bad reply (exit 3).
fn typed<T: serde::de::DeserializeOwned>(v: &Value, what: &str) -> Result<T, Failure> {
    serde_json::from_value(v.clone()).map_err(|e| ApiError::BadReply(format!("{what}: {e}")).into())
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
            ApiError::Refused { code, .. } if code == tandem_proto::code::FORBIDDEN => 5,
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
    if let Cmd::Evaluate(EvaluateArgs { plot: Some(p), .. }) = &cli.command {
        return Err(Failure {
            exit: 2,
            message: format!(
                "--plot is gone (tandemctl links no plotting library): run `tandemctl --json evaluate ... > eval.json`, \
                 then `tandem-calibrate plot-evaluation eval.json --out {}`",
                p.display()
            ),
        });
    }
    let move_targets = match &cli.command {
        Cmd::Move { target, more, .. } => {
            let all: Vec<String> = std::iter::once(target.clone()).chain(more.iter().cloned()).collect();
            Some(parse_move_targets(&all)?)
        }
        _ => None,
    };
    let mut client = Client::connect(&cli.socket)?.with_axis(cli.axis.clone());
    match &cli.command {
        Cmd::Move { no_wait, timeout, tolerance_counts, velocity, accel, .. } => match move_targets {
            Some(MoveTargets::One(angle)) => {
                let req = MoveRequest { target_rad: angle, velocity_rad_s: *velocity, accel_rad_s2: *accel };
                cmd_move(&mut client, cli.json, req, *no_wait, *timeout, *tolerance_counts)
            }
            Some(MoveTargets::Together(targets)) => {
                if velocity.is_some() || accel.is_some() || cli.axis.is_some() {
                    return Err(Failure {
                        exit: 2,
                        message: "a coordinated move (AXIS=ANGLE ...) takes no --velocity, --accel or --axis: \
                                  each axis moves at its own limits, slowed to the slowest"
                            .into(),
                    });
                }
                commands::cmd_move_together(&mut client, cli.json, &targets, *no_wait, *timeout, *tolerance_counts)
            }
            None => Ok(()),
        },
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

fn print_pretty(v: &Value) {
    // A serde_json::Value always serialises; the fallback is the compact form.
    println!("{}", serde_json::to_string_pretty(v).unwrap_or_else(|_| v.to_string()));
}

fn num(v: &Value, key: &str) -> f64 {
    v.get(key).and_then(Value::as_f64).unwrap_or(f64::NAN)
}

fn text<'a>(v: &'a Value, key: &str) -> &'a str {
    v.get(key).and_then(Value::as_str).unwrap_or("?")
}

fn fault_text(status: &Status) -> String {
    match &status.last_fault {
        Some(f) => format!("{} on node {}", f.code, f.node_id),
        None => "none".into(),
    }
}

fn rad_to_counts(rad: f64, counts_per_rev: f64) -> f64 {
    rad / std::f64::consts::TAU * counts_per_rev
}

/// The output encoder's counts per revolution.
fn counts_per_rev(config: &ConfigJson) -> f64 {
    f64::from(config.axis.output_encoder.counts_per_rev)
}
