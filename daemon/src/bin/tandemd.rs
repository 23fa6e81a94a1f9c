//! `tandemd`: the daemon. Loads a config, brings up the drives, runs the control thread, serves
//! the Unix-socket API and records every frame and cycle to MCAP. SIGINT or SIGTERM stop it
//! with torque off, drives disabled and the recording finished.

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;

use clap::Parser;
use tandem_daemon::api::{self, ApiLimits};
use tandem_daemon::clock::RealClock;
use tandem_daemon::config::Config;
use tandem_daemon::recorder::{self, RecordSink, Recorder, RecorderConfig};
use tandem_daemon::runner::{CoSim, NoSim, Runner};
use tandem_daemon::telemetry::{Command, StatusSnapshot};
use tandem_drivers::socketcan_bus::SocketCanBus;
use tandem_drivers::{CanBus, IdFilter};

/// Position one geared output with two or more torque-mode CANopen drives.
///
/// With no --config, tandemd runs the embedded default (config/sim.toml): the plant emulator
/// in process, in real time, on an in-memory CAN bus. Command it with `tandemctl`.
#[derive(Debug, Parser)]
#[command(version, about, long_about)]
struct Args {
    /// Config file (TOML). Default: the embedded config/sim.toml.
    #[arg(long, short)]
    config: Option<PathBuf>,
    /// Validate the config, print a summary and exit.
    #[arg(long)]
    check_config: bool,
    /// Write the recording to this file instead of a new file in daemon.recording_dir.
    #[arg(long)]
    record: Option<PathBuf>,
}

fn main() -> ExitCode {
    tracing_subscriber::fmt().with_writer(std::io::stderr).with_target(false).init();
    let args = Args::parse();
    match run(&args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("tandemd: {e}");
            ExitCode::FAILURE
        }
    }
}

fn load(args: &Args) -> Result<Config, String> {
    match &args.config {
        Some(p) => Config::from_path(p),
        None => Config::embedded(),
    }
    .map_err(|e| e.0)
}

fn summary(cfg: &Config) -> String {
    let bus =
        cfg.bus.as_ref().map_or("embedded emulator".to_string(), |b| format!("{} at {} bit/s", b.interface, b.bitrate));
    let drives: Vec<String> =
        cfg.axis.drives.iter().map(|d| format!("node {} eps {:+.3} deg", d.node_id, d.eps_rad.to_degrees())).collect();
    format!(
        "{}: axis {} mode {} on {}; drives [{}]; output encoder node {} ({} counts/rev); period {} us; socket {}",
        cfg.source,
        cfg.axis.name,
        cfg.axis.mode.name(),
        bus,
        drives.join(", "),
        cfg.axis.output_encoder.node_id,
        cfg.axis.output_encoder.counts_per_rev,
        cfg.daemon.period_ns / 1000,
        cfg.daemon.socket_path.display()
    )
}

/// The kernel filters for the frames this axis needs: TPDOs, EMCY, SDO replies, heartbeats.
fn filters(cfg: &Config) -> Vec<IdFilter> {
    let mut f = Vec::new();
    for d in &cfg.axis.drives {
        let id = u16::from(d.node_id);
        for base in [0x080, 0x180, 0x580, 0x700] {
            f.push(IdFilter::exact(base + id));
        }
    }
    let e = u16::from(cfg.axis.output_encoder.node_id);
    for base in [0x080, 0x280, 0x580, 0x700] {
        f.push(IdFilter::exact(base + e));
    }
    f
}

fn recording_path(cfg: &Config, args: &Args) -> Option<PathBuf> {
    if let Some(p) = &args.record {
        return Some(p.clone());
    }
    let dir = cfg.daemon.recording_dir.as_ref()?;
    let secs = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_secs());
    Some(dir.join(format!("tandemd-{secs}-{}.mcap", std::process::id())))
}

fn run(args: &Args) -> Result<(), String> {
    let cfg = load(args)?;
    if args.check_config {
        println!("{}", summary(&cfg));
        return Ok(());
    }
    let stop = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register(sig, Arc::clone(&stop)).map_err(|e| format!("cannot handle signal {sig}: {e}"))?;
    }

    // Open the bus before anything else, so a missing interface is the one line printed.
    enum Plant {
        Hardware(SocketCanBus),
        #[cfg(feature = "sim")]
        Embedded,
    }
    let plant = match &cfg.bus {
        Some(b) => Plant::Hardware(
            SocketCanBus::open(&b.interface, &filters(&cfg), true).map_err(|e| format!("{}: bus: {e}", cfg.source))?,
        ),
        #[cfg(feature = "sim")]
        None => Plant::Embedded,
        #[cfg(not(feature = "sim"))]
        None => return Err(format!("{}: no [bus] configured, and this build has no embedded emulator", cfg.source)),
    };

    let record_path = recording_path(&cfg, args);
    let (sink, recorder) = match &record_path {
        Some(p) => {
            let version = env!("CARGO_PKG_VERSION");
            let meta =
                [("config_toml", cfg.text.as_str()), ("config_source", cfg.source.as_str()), ("version", version)];
            let (s, r) = recorder::start(RecorderConfig::new(p), &meta)
                .map_err(|e| format!("recording {}: {e}", p.display()))?;
            (Some(s), Some(r))
        }
        None => (None, None),
    };

    let (status_in, status_out) = triple_buffer::triple_buffer(&StatusSnapshot::default());
    let (cmd_tx, cmd_rx) = rtrb::RingBuffer::<Command>::new(64);
    let limits = ApiLimits { position_min_rad: cfg.axis.position_min_rad, position_max_rad: cfg.axis.position_max_rad };
    let server = api::spawn(&cfg.daemon.socket_path, status_out, cmd_tx, limits).map_err(|e| e.to_string())?;
    tracing::info!("{}", summary(&cfg));

    let stop_c = Arc::clone(&stop);
    let cfg_c = cfg.clone();
    let control = std::thread::Builder::new()
        .name("tandem-control".into())
        .spawn(move || -> Result<(), String> {
            match plant {
                Plant::Hardware(bus) => {
                    let r = Runner::new(&cfg_c, bus, RealClock, NoSim).map_err(|e| e.to_string())?;
                    control_loop(r, sink, status_in, cmd_rx, &stop_c)
                }
                #[cfg(feature = "sim")]
                Plant::Embedded => {
                    let r = tandem_daemon::embedded::runner(&cfg_c, RealClock, None).map_err(|e| e.to_string())?;
                    control_loop(r, sink, status_in, cmd_rx, &stop_c)
                }
            }
        })
        .map_err(|e| format!("cannot start the control thread: {e}"))?;
    let result = control.join().unwrap_or_else(|_| Err("the control thread panicked".into()));
    server.shutdown();
    finish_recording(recorder, record_path);
    result
}

fn control_loop<B: CanBus, S: CoSim>(
    runner: Runner<B, RealClock, S>,
    sink: Option<RecordSink>,
    status: triple_buffer::Input<StatusSnapshot>,
    commands: rtrb::Consumer<Command>,
    stop: &AtomicBool,
) -> Result<(), String> {
    let mut r = runner.with_status(status).with_commands(commands);
    if let Some(s) = sink {
        r = r.with_recorder(s);
    }
    if let Err(e) = r.bring_up() {
        r.shutdown();
        return Err(e.to_string());
    }
    tracing::info!("drives enabled; output at {:.4} deg", r.output_position_rad().to_degrees());
    r.run(stop);
    let states: Vec<&str> = r.drive_states().map(|s| s.name()).collect();
    tracing::info!("stopped: torque off, drives {}", states.join(", "));
    Ok(())
}

fn finish_recording(recorder: Option<Recorder>, path: Option<PathBuf>) {
    if let (Some(rec), Some(p)) = (recorder, path) {
        match rec.finish() {
            Ok(stats) => tracing::info!(
                "recording {} finished: {} frames, {} cycles, {} events, {} dropped",
                p.display(),
                stats.frames,
                stats.cycles,
                stats.events,
                stats.dropped
            ),
            Err(e) => tracing::error!("recording {}: {e}", p.display()),
        }
    }
}
