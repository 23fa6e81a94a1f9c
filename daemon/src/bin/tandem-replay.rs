//! tandem-replay: read a tandemd recording and tell what happened, check that the control law
//! still decides the same, export it, plot it, or repair a file cut short by a crash.
//!
//! ```text
//! tandem-replay run.mcap                          summary
//! tandem-replay run_000000.mcap run_000001.mcap   the segments of one recording, as one
//! tandem-replay run.mcap --verify                 re-run the control law, compare every message
//! tandem-replay run.mcap --export candump run.log --export csv run.csv
//! tandem-replay run.mcap --plot run.png --from 10 --to 12
//! tandem-replay recover cut.mcap fixed.mcap       rewrite a cut file as a finished one
//! tandem-replay robot.mcap --verify               a robot file: every bus and axis
//! tandem-replay robot.mcap --axis wrist --export csv w.csv   one axis of a robot file
//! ```

use std::fs::File;
use std::io::{BufWriter, IsTerminal, Write};
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use clap::{Args, Parser, Subcommand, ValueEnum};
use tandem_daemon::recording::{self, RecorderConfig, Recording};
use tandem_daemon::replay;

#[derive(Debug, Parser)]
#[command(
    name = "tandem-replay",
    version,
    about = "Summarise, verify, export, plot or recover a tandemd MCAP recording",
    long_about = "Summarise, verify, export, plot or recover a tandemd MCAP recording.\n\n\
        With only FILE it prints a summary: duration, frames per CAN id, bus load, cycles and missed \
        cycles, loop-timing percentiles, events and faults, and tracking error per move. A file cut \
        short by a crash is read up to its last complete chunk. --to-bus IFACE plays the frames onto a \
        SocketCAN interface with their recorded timing.\n\n\
        Exit status: 0 ok, 1 error, 2 --verify found a divergence.",
    args_conflicts_with_subcommands = true,
    subcommand_negates_reqs = true
)]
struct Cli {
    #[command(subcommand)]
    command: Option<Cmd>,
    #[command(flatten)]
    run: RunArgs,
}

#[derive(Debug, Subcommand)]
enum Cmd {
    /// Rewrite a recording cut short (SIGKILL, power loss) as a valid, finished MCAP file with
    /// every message of its complete chunks.
    Recover {
        /// The damaged recording.
        input: PathBuf,
        /// Where to write the repaired one (must not be INPUT).
        output: PathBuf,
    },
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum Format {
    /// can-utils log format, `(secs.micros) IFACE ID#DATA`, for canplayer.
    Candump,
    /// One row per control cycle.
    Csv,
}

#[derive(Debug, Args)]
struct RunArgs {
    /// The recording (.mcap) to read; several segments of one recording (run_000000.mcap
    /// run_000001.mcap ...) are read in the order given, as one.
    #[arg(required = true, value_name = "FILE")]
    files: Vec<PathBuf>,
    /// Bit rate for the bus-load figures, bit/s [default: the config's, else 1000000].
    #[arg(long, value_name = "BIT/S")]
    bitrate: Option<u32>,
    /// Re-run the control law on the recorded received frames and commands and check that every
    /// transmitted frame, cycle record and event comes out identical.
    #[arg(long)]
    verify: bool,
    /// For --verify: the config to run instead of the recording's own (e.g. with another gain).
    #[arg(long, value_name = "FILE", requires = "verify")]
    config: Option<PathBuf>,
    /// Write the recording as FORMAT (candump or csv) to OUT; may be given more than once.
    #[arg(long, num_args = 2, value_names = ["FORMAT", "OUT"], action = clap::ArgAction::Append)]
    export: Vec<String>,
    /// Interface name written into candump lines (a robot recording names each bus's own:
    /// its SocketCAN interface, or the bus's name on the embedded emulator).
    #[arg(long, default_value = "can0", value_name = "IFACE")]
    iface: String,
    /// Plot position, target, torques, eps and delta to a PNG file.
    #[arg(long, value_name = "OUT.png")]
    plot: Option<PathBuf>,
    /// Start of the plotted window, s from the start of the recording.
    #[arg(long, value_name = "S", requires = "plot")]
    from: Option<f64>,
    /// End of the plotted window, s from the start of the recording.
    #[arg(long, value_name = "S", requires = "plot")]
    to: Option<f64>,
    /// Put the recorded frames back on a SocketCAN interface (e.g. vcan0) with their original
    /// timing. Never on a bus with powered drives: the recorded RPDOs would command them. A
    /// recording with a frame that can move a drive (NMT start, an enabling or torque RPDO) is
    /// refused unless --allow-motion is given.
    #[arg(long, value_name = "IFACE")]
    to_bus: Option<String>,
    /// For --to-bus: play frames that can move a drive too (NMT start, RPDOs that enable a drive
    /// or command torque, SDO writes of 0x6040/0x6071). Only on a bus with no powered drives.
    #[arg(long, requires = "to_bus")]
    allow_motion: bool,
    /// For --to-bus: a multiple of the recorded speed (2 = twice as fast).
    #[arg(long, value_name = "X", default_value_t = 1.0, requires = "to_bus")]
    speed: f64,
    /// For --to-bus: which recorded frames to send.
    #[arg(long, value_enum, value_name = "WHICH", default_value_t = Which::Both, requires = "to_bus")]
    frames: Which,
    /// In a robot recording (several axes): summarise, export as csv or plot only this axis,
    /// as a one-axis recording of it.
    #[arg(long, value_name = "NAME")]
    axis: Option<String>,
    /// Print no summary (with --verify, --export, --plot or --to-bus).
    #[arg(long, short)]
    quiet: bool,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum Which {
    /// Everything recorded.
    Both,
    /// What the daemon sent (SYNC, RPDOs, NMT, SDO requests, heartbeat).
    Tx,
    /// What the daemon received (TPDOs, EMCYs, SDO replies, heartbeats).
    Rx,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Some(Cmd::Recover { input, output }) => recover(&input, &output),
        None => run(&cli.run),
    };
    match result {
        Ok(code) => code,
        Err(e) => {
            eprintln!("tandem-replay: {e}");
            ExitCode::FAILURE
        }
    }
}

/// Progress on stderr, only where a person watches and only for long files.
struct Progress {
    on: bool,
    what: &'static str,
}

impl Progress {
    fn new(what: &'static str, total: usize) -> Self {
        Self { on: std::io::stderr().is_terminal() && total > 200_000, what }
    }
    fn report(&mut self, done: usize, total: usize) {
        if self.on {
            let pct = if total == 0 { 100.0 } else { 100.0 * done as f64 / total as f64 };
            eprint!("\r{} {pct:5.1} %", self.what);
            if done >= total {
                eprintln!();
            }
        }
    }
}

/// Reads a recording, falling back to its complete chunks if it was cut short.
fn load(path: &Path) -> Result<Recording, String> {
    match recording::read(path) {
        Ok(r) => Ok(r),
        Err(strict) => {
            let (rec, stop) = recording::read_truncated(path).map_err(|e| e.to_string())?;
            if rec.messages.is_empty() {
                return Err(format!("{strict}: {}", source_text(&strict)));
            }
            let why = stop.map_or(String::new(), |e| format!(" ({})", source_text(&e)));
            eprintln!(
                "tandem-replay: {} is not a finished MCAP file{why}; using the {} messages of its complete chunks \
                 (`tandem-replay recover` repairs it)",
                path.display(),
                rec.messages.len()
            );
            Ok(rec)
        }
    }
}

/// The innermost cause, for one-line errors.
fn source_text(e: &dyn std::error::Error) -> String {
    let mut s = e.to_string();
    let mut cur = e.source();
    while let Some(c) = cur {
        s = c.to_string();
        cur = c.source();
    }
    s
}

fn run(args: &RunArgs) -> Result<ExitCode, String> {
    // `required = true` on FILE: clap refuses a run without it.
    let Some((first, rest)) = args.files.split_first() else { return Err("no FILE given".into()) };
    let mut rec = load(first)?;
    for path in rest {
        let next = load(path)?;
        let seg = |r: &Recording| r.metadata.get("segment").and_then(|s| s.parse::<u64>().ok());
        if let (Some(a), Some(b)) = (seg(&rec), seg(&next))
            && b != a + 1
        {
            eprintln!(
                "tandem-replay: {} is segment {b}, after segment {a}: segments are missing or out of order",
                path.display()
            );
        }
        rec.metadata.insert("segment".into(), seg(&next).map_or(String::new(), |s| s.to_string()));
        rec.append(next);
    }
    if rest.is_empty() && rec.metadata.get("segment").is_some_and(|s| s != "0") {
        eprintln!(
            "tandem-replay: {} is segment {} of a recording: it starts in the middle of the run (give the \
             segments from _000000 on, in order, to --verify)",
            first.display(),
            rec.metadata["segment"]
        );
    }
    if let Some(file) = replay::robot_file(&rec) {
        let file = file.map_err(|e| format!("{}: a robot recording, but {e}", first.display()))?;
        match &args.axis {
            Some(name) => {
                let Some(a) = file.axes.iter().position(|x| &x.name == name) else {
                    let names: Vec<&str> = file.axes.iter().map(|a| a.name.as_str()).collect();
                    return Err(format!("--axis {name}: the recording's axes are {}", names.join(", ")));
                };
                if args.verify || args.to_bus.is_some() {
                    return Err("--axis: --verify and --to-bus take the whole robot (leave --axis out)".into());
                }
                rec = file.axis_part(&rec, a);
            }
            None => return run_robot(args, &rec, &file),
        }
    } else if args.axis.is_some() {
        return Err("--axis: this is a one-axis recording".into());
    }
    let mut code = ExitCode::SUCCESS;
    let quiet = args.quiet && (args.verify || !args.export.is_empty() || args.plot.is_some() || args.to_bus.is_some());
    if !quiet {
        let mut p = Progress::new("summary", rec.messages.len());
        let s = replay::summarize(&rec, args.bitrate, &mut |d, t| p.report(d, t));
        print!("{s}");
    }
    for pair in args.export.chunks(2) {
        let [format, out] = pair else { return Err("--export needs FORMAT and OUT".into()) };
        let format = Format::from_str(format, true)
            .map_err(|_| format!("--export: unknown format {format:?} (candump, csv)"))?;
        let out = PathBuf::from(out);
        let file = File::create(&out).map_err(|e| format!("cannot create {}: {e}", out.display()))?;
        let mut w = BufWriter::new(file);
        let n = match format {
            Format::Candump => replay::export_candump(&rec, &args.iface, &mut w),
            Format::Csv => replay::export_csv(&rec, &mut w),
        }
        .and_then(|n| w.flush().map(|()| n))
        .map_err(|e| format!("writing {}: {e}", out.display()))?;
        let what = if format == Format::Candump { "frames" } else { "cycles" };
        eprintln!("wrote {n} {what} to {}", out.display());
    }
    if let Some(out) = &args.plot {
        plot::plot(&rec, out, args.from, args.to)?;
        eprintln!("wrote {}", out.display());
    }
    if let Some(iface) = &args.to_bus {
        to_bus(&rec, iface, args)?;
    }
    if args.verify {
        let text = match &args.config {
            Some(p) => Some(std::fs::read_to_string(p).map_err(|e| format!("cannot read {}: {e}", p.display()))?),
            None => None,
        };
        let mut p = Progress::new("verify", rec.messages.len());
        let report = replay::verify(&rec, text.as_deref(), &mut |d, t| p.report(d, t)).map_err(|e| e.to_string())?;
        println!("{report}");
        if !report.passed() {
            code = ExitCode::from(2);
        }
    }
    Ok(code)
}

/// A robot recording: the summary per bus and per axis, the candump export naming each bus's
/// interface, verify of every bus.
fn run_robot(args: &RunArgs, rec: &Recording, file: &replay::RobotFile) -> Result<ExitCode, String> {
    if args.to_bus.is_some() {
        return Err("--to-bus: not for a robot recording yet (its buses' frames would need one interface each)".into());
    }
    if args.plot.is_some() {
        return Err("--plot: a robot recording has several axes; name one with --axis NAME".into());
    }
    if args.config.is_some() {
        return Err("--config: a robot recording replays with each axis's recorded config".into());
    }
    let quiet = args.quiet && (args.verify || !args.export.is_empty());
    if !quiet {
        print!("{}", robot_summary(rec, file, args.bitrate));
    }
    for pair in args.export.chunks(2) {
        let [format, out] = pair else { return Err("--export needs FORMAT and OUT".into()) };
        let format = Format::from_str(format, true)
            .map_err(|_| format!("--export: unknown format {format:?} (candump, csv)"))?;
        if format == Format::Csv {
            return Err("--export csv: a robot recording has several axes; name one with --axis NAME".into());
        }
        let out = PathBuf::from(out);
        let f = File::create(&out).map_err(|e| format!("cannot create {}: {e}", out.display()))?;
        let mut w = BufWriter::new(f);
        let n = replay::export_robot_candump(rec, file, &mut w)
            .and_then(|n| w.flush().map(|()| n))
            .map_err(|e| format!("writing {}: {e}", out.display()))?;
        eprintln!("wrote {n} frames of {} buses to {}", file.buses.len(), out.display());
    }
    let mut code = ExitCode::SUCCESS;
    if args.verify {
        let mut p = Progress::new("verify", rec.messages.len());
        let report = replay::verify_robot(rec, &mut |d, t| p.report(d, t)).map_err(|e| e.to_string())?;
        println!("{report}");
        if !report.passed() {
            code = ExitCode::from(2);
        }
    }
    Ok(code)
}

/// The robot's summary: its layout, each bus's traffic and load, each axis as one axis.
fn robot_summary(rec: &Recording, file: &replay::RobotFile, bitrate: Option<u32>) -> String {
    use std::fmt::Write as _;
    let mut out = String::new();
    let names: Vec<&str> = file.axes.iter().map(|a| a.name.as_str()).collect();
    let first = rec.messages.iter().map(|m| m.log_time).min().unwrap_or(0);
    let last = rec.messages.iter().map(|m| m.log_time).max().unwrap_or(0);
    let _ = writeln!(
        out,
        "robot         {} axes ({}) on {} buses, robot on_fault {}; {} messages over {:.3} s; recorder dropped {}",
        file.axes.len(),
        names.join(", "),
        file.buses.len(),
        file.on_fault,
        rec.messages.len(),
        (last - first) as f64 * 1e-9,
        rec.stats.get("dropped").map_or("unknown", String::as_str)
    );
    for (b, bus) in file.buses.iter().enumerate() {
        let part = file.bus_part(rec, b);
        let s = replay::summarize(&part, bitrate, &mut |_, _| {});
        let on: Vec<&str> = file.axes_on(b).map(|a| file.axes[a].name.as_str()).collect();
        let what = bus.interface.as_ref().map_or("embedded emulator".to_string(), |i| format!("SocketCAN {i}"));
        let _ = writeln!(out, "\n== bus {} ({what}; axes {}) ==", bus.name, on.join(", "));
        let _ = writeln!(out, "frames        {} ({} tx, {} rx)", s.frames_tx + s.frames_rx, s.frames_tx, s.frames_rx);
        let _ = writeln!(
            out,
            "bus load      {:.1} % (worst-case stuffing {:.1} %, peak 100 ms {:.1} %) at {} kbit/s",
            100.0 * s.bus_load,
            100.0 * s.bus_load_worst,
            100.0 * s.peak_bus_load_worst,
            s.bitrate / 1000
        );
        let dur = (s.last_ns - s.first_ns) as f64 * 1e-9;
        let _ = writeln!(out, "frames per id");
        for c in &s.per_id {
            let rate = if dur > 0.0 { c.frames as f64 / dur } else { 0.0 };
            let _ = writeln!(
                out,
                "  {:>8} {} {:<18} {:>9} frames {:>9.1}/s",
                format!("{:03X}", c.id),
                c.direction.name(),
                replay::cob_name(c.id),
                c.frames,
                rate
            );
        }
    }
    for (a, axis) in file.axes.iter().enumerate() {
        let part = file.axis_part(rec, a);
        let s = replay::summarize(&part, bitrate, &mut |_, _| {});
        let _ = writeln!(
            out,
            "\n== axis {} (bus {}; its own devices' frames only) ==",
            axis.name, file.buses[axis.bus].name
        );
        let _ = write!(out, "{s}");
    }
    out
}

fn to_bus(rec: &Recording, iface: &str, args: &RunArgs) -> Result<(), String> {
    use tandem_daemon::replay::playback::{self, Monotonic, Options};
    let which = match args.frames {
        Which::Both => playback::Which::Both,
        Which::Tx => playback::Which::Tx,
        Which::Rx => playback::Which::Rx,
    };
    let opts = Options { speed: args.speed, which, allow_motion: args.allow_motion, ..Options::default() };
    let mut bus = tandem_drivers::socketcan_bus::SocketCanBus::open(iface, &[], false)
        .map_err(|e| format!("--to-bus {iface}: {e}"))?;
    let mut p = Progress::new("to-bus", rec.frames.len());
    p.on = std::io::stderr().is_terminal() && rec.frames.len() > 20_000;
    let r = playback::play(&rec.frames, &mut bus, &mut Monotonic, &opts, &mut |d, t| p.report(d, t))
        .map_err(|e| format!("--to-bus {iface}: {e}"))?;
    eprintln!(
        "sent {} frames to {iface} over {:.3} s (recorded {:.3} s at speed {}); late p50 {} us, p99 {} us, max {} us; \
         {} retried on a full queue; skipped {} error frames and {} of the other direction",
        r.sent,
        r.wall_ns as f64 * 1e-9,
        r.recorded_span_ns as f64 * 1e-9,
        args.speed,
        r.late_p50_ns / 1000,
        r.late_p99_ns / 1000,
        r.late_max_ns / 1000,
        r.retried_frames,
        r.skipped_error_frames,
        r.skipped_direction
    );
    Ok(())
}

fn recover(input: &Path, output: &Path) -> Result<ExitCode, String> {
    let same = match (input.canonicalize(), output.canonicalize()) {
        (Ok(a), Ok(b)) => a == b,
        _ => false,
    };
    if same {
        return Err("recover: OUT must not be IN (the damaged file is kept)".into());
    }
    let (rec, stop) = recording::read_truncated(input).map_err(|e| format!("{e}: {}", source_text(&e)))?;
    let cfg = RecorderConfig::new(output);
    let stats = recording::rewrite(&rec, &cfg).map_err(|e| format!("{e}: {}", source_text(&e)))?;
    let how = match stop {
        None => "the input was already complete".to_string(),
        Some(e) => format!("the input stops at: {}", source_text(&e)),
    };
    println!(
        "recovered {} messages ({} frames, {} cycles, {} events) into {} ({} bytes); {how}",
        stats.messages,
        stats.frames,
        stats.cycles,
        stats.events,
        output.display(),
        stats.bytes
    );
    Ok(ExitCode::SUCCESS)
}

mod plot {
    //! The PNG: output position, target and setpoint; per-drive torques; eps_i and delta.

    use std::path::Path;

    use plotters::prelude::*;
    use plotters::style::FontStyle;
    use serde_json::Value;
    use tandem_daemon::recording::Recording;

    /// TrueType fonts looked for, in order (plotters draws text with ab_glyph, which needs one).
    const FONTS: [&str; 6] = [
        "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
        "/usr/share/fonts/TTF/DejaVuSans.ttf",
        "/usr/share/fonts/dejavu/DejaVuSans.ttf",
        "/usr/share/fonts/truetype/liberation/LiberationSans-Regular.ttf",
        "/usr/share/fonts/truetype/freefont/FreeSans.ttf",
        "/System/Library/Fonts/Supplemental/Arial.ttf",
    ];

    fn register_font() -> Result<(), String> {
        for p in FONTS {
            if let Ok(bytes) = std::fs::read(p) {
                // The font must live as long as the process: plotters keeps a reference.
                let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
                if plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).is_ok() {
                    return Ok(());
                }
            }
        }
        Err(format!("--plot needs a TrueType font and found none of {}; install fonts-dejavu-core", FONTS.join(", ")))
    }

    fn f(v: &Value) -> Option<f64> {
        v.as_f64()
    }

    struct Series {
        t: Vec<f64>,
        output_deg: Vec<Option<f64>>,
        target_deg: Vec<Option<f64>>,
        setpoint_deg: Vec<Option<f64>>,
        delta_mdeg: Vec<Option<f64>>,
        torque_cmd: Vec<Vec<Option<f64>>>,
        torque_act: Vec<Vec<Option<f64>>>,
        eps_mdeg: Vec<Vec<Option<f64>>>,
    }

    fn collect(rec: &Recording, from: f64, to: f64, t0: u64) -> Series {
        let n = rec.cycles.iter().map(|c| c["drives"].as_array().map_or(0, Vec::len)).max().unwrap_or(0);
        let mut s = Series {
            t: Vec::new(),
            output_deg: Vec::new(),
            target_deg: Vec::new(),
            setpoint_deg: Vec::new(),
            delta_mdeg: Vec::new(),
            torque_cmd: vec![Vec::new(); n],
            torque_act: vec![Vec::new(); n],
            eps_mdeg: vec![Vec::new(); n],
        };
        let deg = |v: &Value| f(v).map(f64::to_degrees);
        for c in &rec.cycles {
            let t = c["t_ns"].as_u64().unwrap_or(0).saturating_sub(t0) as f64 * 1e-9;
            if t < from || t > to {
                continue;
            }
            s.t.push(t);
            s.output_deg.push(deg(&c["output_rad"]));
            s.target_deg.push(deg(&c["target_rad"]));
            s.setpoint_deg.push(deg(&c["setpoint_rad"]));
            s.delta_mdeg.push(deg(&c["delta_rad"]).map(|d| d * 1e3));
            for i in 0..n {
                let d = &c["drives"][i];
                s.torque_cmd[i].push(f(&d["torque_cmd_nm"]));
                s.torque_act[i].push(f(&d["torque_actual_nm"]));
                s.eps_mdeg[i].push(deg(&d["eps_rad"]).map(|e| e * 1e3));
            }
        }
        s
    }

    fn range(series: &[&Vec<Option<f64>>]) -> (f64, f64) {
        let mut lo = f64::INFINITY;
        let mut hi = f64::NEG_INFINITY;
        for v in series.iter().flat_map(|s| s.iter()).flatten() {
            if v.is_finite() {
                lo = lo.min(*v);
                hi = hi.max(*v);
            }
        }
        if !lo.is_finite() {
            return (-1.0, 1.0);
        }
        let pad = ((hi - lo) * 0.05).max(1e-6);
        (lo - pad, hi + pad)
    }

    /// Line segments of a series with gaps where a value is missing.
    fn runs<'a>(t: &'a [f64], v: &'a [Option<f64>]) -> Vec<Vec<(f64, f64)>> {
        let mut out = vec![Vec::new()];
        for (x, y) in t.iter().zip(v) {
            match y {
                Some(y) if y.is_finite() => out.last_mut().map_or((), |r| r.push((*x, *y))),
                _ => {
                    if out.last().is_some_and(|r| !r.is_empty()) {
                        out.push(Vec::new());
                    }
                }
            }
        }
        out
    }

    type Panel<'a> = (&'a str, &'a str, Vec<(String, &'a Vec<Option<f64>>, RGBColor)>);

    pub fn plot(rec: &Recording, out: &Path, from: Option<f64>, to: Option<f64>) -> Result<(), String> {
        register_font()?;
        let t0 = rec.messages.first().map_or(0, |m| m.log_time);
        let from = from.unwrap_or(0.0);
        let to = to.unwrap_or(f64::INFINITY);
        if to <= from {
            return Err(format!("--to {to} must be after --from {from}"));
        }
        let s = collect(rec, from, to, t0);
        if s.t.len() < 2 {
            return Err(format!("no control cycles between {from} s and {to} s"));
        }
        let (x0, x1) = (s.t[0], s.t[s.t.len() - 1]);
        let palette = [RGBColor(31, 119, 180), RGBColor(214, 39, 40), RGBColor(44, 160, 44), RGBColor(148, 103, 189)];
        let mut torques = Vec::new();
        for i in 0..s.torque_cmd.len() {
            torques.push((format!("drive {i} commanded"), &s.torque_cmd[i], palette[i % 4]));
            torques.push((format!("drive {i} actual"), &s.torque_act[i], palette[(i + 2) % 4]));
        }
        let mut eps: Vec<(String, &Vec<Option<f64>>, RGBColor)> = Vec::new();
        for (i, e) in s.eps_mdeg.iter().enumerate() {
            eps.push((format!("eps {i}"), e, palette[i % 4]));
        }
        eps.push(("delta".into(), &s.delta_mdeg, BLACK));
        let panels: Vec<Panel<'_>> = vec![
            (
                "output position",
                "deg",
                vec![
                    ("target".into(), &s.target_deg, palette[1]),
                    ("setpoint".into(), &s.setpoint_deg, palette[2]),
                    ("output".into(), &s.output_deg, palette[0]),
                ],
            ),
            ("torques (output-referred)", "N m", torques),
            ("eps_i and delta", "mdeg", eps),
        ];
        let root = BitMapBackend::new(out, (1400, 1000)).into_drawing_area();
        let e = |e: &dyn std::fmt::Display| format!("plotting {}: {e}", out.display());
        root.fill(&WHITE).map_err(|x| e(&x))?;
        let areas = root.split_evenly((panels.len(), 1));
        for (area, (title, unit, series)) in areas.iter().zip(&panels) {
            let ys: Vec<&Vec<Option<f64>>> = series.iter().map(|(_, v, _)| *v).collect();
            let (y0, y1) = range(&ys);
            let mut chart = ChartBuilder::on(area)
                .caption(*title, ("sans-serif", 22))
                .margin(10)
                .x_label_area_size(35)
                .y_label_area_size(80)
                .build_cartesian_2d(x0..x1, y0..y1)
                .map_err(|x| e(&x))?;
            chart
                .configure_mesh()
                .x_desc("time, s")
                .y_desc(*unit)
                .label_style(("sans-serif", 15))
                .draw()
                .map_err(|x| e(&x))?;
            for (name, v, color) in series {
                let color = *color;
                let mut first = true;
                for run in runs(&s.t, v) {
                    let drawn = chart.draw_series(LineSeries::new(run, color.stroke_width(2))).map_err(|x| e(&x))?;
                    if first {
                        drawn
                            .label(name.as_str())
                            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2)));
                        first = false;
                    }
                }
            }
            chart
                .configure_series_labels()
                .background_style(WHITE.mix(0.8))
                .border_style(BLACK)
                .label_font(("sans-serif", 14))
                .position(SeriesLabelPosition::UpperRight)
                .draw()
                .map_err(|x| e(&x))?;
        }
        root.present().map_err(|x| e(&x))?;
        Ok(())
    }
}
