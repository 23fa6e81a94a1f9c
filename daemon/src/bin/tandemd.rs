//! `tandemd`: the daemon. Loads a config, brings up the drives, runs the control thread, serves
//! the Unix-socket API and records every frame and cycle to MCAP. SIGINT or SIGTERM stop it
//! with torque off, drives disabled and the recording finished; SIGHUP re-reads the config.
//!
//! Under systemd (`systemd/tandemd.service`) it is a `Type=notify` service: `READY=1` once the
//! drives are enabled, `WATCHDOG=1` only while the control cycle counter advances, and the API
//! listener taken from socket activation (`LISTEN_FDS`) when there is one.

use std::io::IsTerminal;
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use clap::Parser;
use tandem_daemon::api::{self, ApiLimits, ConfigView, Listen, ServerSettings};
use tandem_daemon::calibration::Table;
use tandem_daemon::calibration::file::{load_configured, tuned_configured};
use tandem_daemon::calibration::service::{self as calibration, ControlSide};
use tandem_daemon::config::service::{CONTROL_STACK_KIB, RealtimeConfig};
use tandem_daemon::config::{Config, reload};
use tandem_daemon::cycle::clock::{Clock, RealClock};
use tandem_daemon::cycle::runner::{CoSim, NoSim, Runner};
use tandem_daemon::recording::{self, RecordSink, Recorder, RecorderConfig};
use tandem_daemon::telemetry::{Command, StatusSnapshot};
use tandem_drivers::CanBus;
use tandem_drivers::socketcan_bus::SocketCanBus;

#[path = "tandemd/robot.rs"]
mod robot;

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
    /// On exit, print the control thread's wake-up lateness (p50, p99, max) and compute time.
    #[arg(long)]
    report_timing: bool,
    /// Stop by itself after this many seconds of running (benchmarks).
    #[arg(long, value_name = "SECS")]
    run_for: Option<f64>,
}

fn main() -> ExitCode {
    // No colour codes unless a person watches; no timestamps of our own under journald, which
    // stamps every line itself (systemd sets JOURNAL_STREAM for a service's stderr).
    let fmt = tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_target(false)
        .with_ansi(std::io::stderr().is_terminal());
    if std::env::var_os("JOURNAL_STREAM").is_some() {
        fmt.without_time().init();
    } else {
        fmt.init();
    }
    let args = Args::parse();
    match run(&args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("tandemd: {e}");
            ExitCode::FAILURE
        }
    }
}

/// The config, and the calibration table it names (read and checked here, at startup: a bad
/// file is refused like a bad config).
fn load(args: &Args) -> Result<(Config, Option<Table>), String> {
    let cfg = match &args.config {
        Some(p) => Config::from_path(p),
        None => Config::embedded(),
    }
    .map_err(|e| e.0)?;
    // A tuning in the calibration file is in force from the start: its gains and eps replace
    // the config's, and the recording carries the config that ran.
    let cfg = tuned_configured(&cfg)?;
    let table = load_configured(&cfg)?;
    Ok((cfg, table))
}

fn summary(cfg: &Config) -> String {
    let bus =
        cfg.bus.as_ref().map_or("embedded emulator".to_string(), |b| format!("{} at {} bit/s", b.interface, b.bitrate));
    let drives: Vec<String> =
        cfg.axis.drives.iter().map(|d| format!("node {} eps {:+.3} deg", d.node_id, d.eps_rad.to_degrees())).collect();
    format!(
        "{}: axis {} mode {} on {}; drives [{}]; output encoder node {} ({} counts/rev); period {} us on the {} clock; socket {}",
        cfg.source,
        cfg.axis.name,
        cfg.axis.mode.name(),
        bus,
        drives.join(", "),
        cfg.axis.output_encoder.node_id,
        cfg.axis.output_encoder.counts_per_rev,
        cfg.daemon.period_ns / 1000,
        cfg.daemon.clock.name(),
        cfg.daemon.socket_path.display()
    )
}

fn recording_path(cfg: &Config, args: &Args) -> Option<PathBuf> {
    if let Some(p) = &args.record {
        return Some(p.clone());
    }
    let dir = cfg.daemon.recording_dir.as_ref()?;
    let secs = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_secs());
    Some(dir.join(format!("tandemd-{secs}-{}.mcap", std::process::id())))
}

/// The recorder's settings from `[recording]`. A file named with `--record` is one file: it
/// is not rotated (only a write error makes it continue in `FILE_000001.mcap`).
fn recorder_config(cfg: &Config, path: &std::path::Path, named: bool) -> RecorderConfig {
    let r = &cfg.recording;
    let mut rc = RecorderConfig::new(path);
    rc.retry = Duration::from_millis(r.retry_ms);
    if !named {
        rc.rotate_bytes = r.rotate_bytes;
        rc.rotate_ns = r.rotate_s.map(|s| s * 1_000_000_000);
        rc.keep_files = r.keep_files;
        rc.keep_bytes = r.keep_bytes;
    }
    rc
}

fn run(args: &Args) -> Result<(), String> {
    // A robot config ([[axes]] on [[buses]]) runs one thread per bus (tandemd/robot.rs); a
    // one-axis file runs as it always has.
    if let Some(p) = &args.config {
        let robot = tandem_daemon::config::RobotConfig::from_path(p).map_err(|e| e.0)?;
        if !robot.legacy {
            return robot::run(args);
        }
    }
    let (cfg, table) = load(args)?;
    if args.check_config {
        println!("{}", summary(&cfg));
        return Ok(());
    }
    let (stop, reload) = signals()?;
    // Kept open for the daemon's life: closing it gives the idle states back.
    let _cpu_dma_latency = process_realtime(&cfg.realtime);

    // Open the bus before anything else, so a missing interface is the one line printed.
    enum Plant {
        Hardware(SocketCanBus),
        #[cfg(feature = "sim")]
        Embedded,
    }
    let plant = match &cfg.bus {
        Some(b) => Plant::Hardware(
            SocketCanBus::open(&b.interface, &tandem_daemon::cycle::cob::receive_filters(&cfg), true)
                .map_err(|e| format!("{}: bus: {e}", cfg.source))?,
        ),
        #[cfg(feature = "sim")]
        None => Plant::Embedded,
        #[cfg(not(feature = "sim"))]
        None => return Err(format!("{}: no [bus] configured, and this build has no embedded emulator", cfg.source)),
    };

    // The recording names the clock its times are on.
    let clock_name = match cfg.daemon.clock {
        tandem_daemon::config::ClockKind::Realtime => "monotonic",
        tandem_daemon::config::ClockKind::Simulated => "simulated",
    };
    let record_path = recording_path(&cfg, args);
    let (sink, recorder) = match &record_path {
        Some(p) => {
            let version = env!("CARGO_PKG_VERSION");
            let meta = [
                ("config_toml", cfg.text.as_str()),
                ("config_source", cfg.source.as_str()),
                ("version", version),
                ("clock", clock_name),
            ];
            let (s, r) = recording::start(recorder_config(&cfg, p, args.record.is_some()), &meta)
                .map_err(|e| format!("recording {}: {e}", p.display()))?;
            (Some(s), Some(r))
        }
        None => (None, None),
    };

    let (status_in, status_out) = triple_buffer::triple_buffer(&StatusSnapshot::default());
    let (cmd_tx, cmd_rx) = rtrb::RingBuffer::<Command>::new(64);
    let listen = match listenfd::ListenFd::from_env().take_unix_listener(0) {
        Ok(Some(l)) => Listen::Inherited(l),
        Ok(None) => Listen::Path(cfg.daemon.socket_path.clone()),
        Err(e) => {
            return Err(format!("socket activation: LISTEN_FDS names fd 3, but it is not a Unix stream listener: {e}"));
        }
    };
    // Ping at a third of the service manager's timeout, so one late ping is not a restart.
    let watchdog_interval = sd_notify::watchdog_enabled().map(|t| t / 3);
    // The calibration job: the API builds it, the control thread steps it between cycles,
    // a worker thread fits and writes the result (see calibration::service).
    let (cal_service, cal_control, cal_worker) = calibration::start(&cfg, table.as_ref())?;
    // Every device's EDS against what bring-up will do with it, before any thread or frame.
    tandem_daemon::cycle::runner::check_eds(&cfg).map_err(|e| e.to_string())?;
    let cal_stop = Arc::clone(&cal_service);
    let settings = ServerSettings {
        calibration: Some(cal_service),
        limits: ApiLimits::from_config(&cfg),
        api: cfg.api.clone(),
        own_uid: nix::unistd::geteuid().as_raw(),
        period_ns: cfg.daemon.period_ns,
        config: ConfigView::from_config(&cfg),
        watchdog_interval,
        api_log: recorder.as_ref().map(Recorder::api_log),
    };
    let server = api::spawn(listen, status_out, cmd_tx, settings).map_err(|e| e.to_string())?;
    tracing::info!("{}", summary(&cfg));
    if let Some(t) = watchdog_interval {
        tracing::info!("systemd watchdog: pinging every {} ms while the control thread cycles", t.as_millis());
    }

    let stop_c = Arc::clone(&stop);
    let opts = LoopOptions { report_timing: args.report_timing, run_for_s: args.run_for };
    let cfg_c = cfg.clone();
    // SIGHUP's live parameters reach the control thread through a ring of their own.
    let (mut reload_tx, reload_rx) = rtrb::RingBuffer::<Command>::new(4);
    let control = std::thread::Builder::new()
        .name("tandem-control".into())
        .stack_size(CONTROL_STACK_KIB as usize * 1024)
        .spawn(move || -> Result<(), String> {
            apply_realtime(&cfg_c.realtime);
            prefault_stack(cfg_c.realtime.prefault_stack_kib);
            match plant {
                Plant::Hardware(bus) => {
                    let mut r = Runner::new(&cfg_c, bus, RealClock, NoSim).map_err(|e| e.to_string())?;
                    r.set_calibration(table);
                    control_loop(r.with_reloads(reload_rx), sink, status_in, cmd_rx, cal_control, &stop_c, opts)
                }
                #[cfg(feature = "sim")]
                Plant::Embedded => match cfg_c.daemon.clock {
                    tandem_daemon::config::ClockKind::Realtime => {
                        let mut r =
                            tandem_daemon::embedded::runner(&cfg_c, RealClock, None).map_err(|e| e.to_string())?;
                        r.set_calibration(table);
                        control_loop(r.with_reloads(reload_rx), sink, status_in, cmd_rx, cal_control, &stop_c, opts)
                    }
                    tandem_daemon::config::ClockKind::Simulated => {
                        let clock = tandem_daemon::cycle::clock::SimClock::new();
                        let mut r = tandem_daemon::embedded::runner(&cfg_c, clock, None).map_err(|e| e.to_string())?;
                        r.set_calibration(table);
                        control_loop(r.with_reloads(reload_rx), sink, status_in, cmd_rx, cal_control, &stop_c, opts)
                    }
                },
            }
        })
        .map_err(|e| format!("cannot start the control thread: {e}"))?;

    // What the running daemon has in force: the startup config, then each reload's applied keys
    // over it. A reload is compared against this, so reverting a change takes effect too.
    let mut in_force = cfg.clone();
    let mut stopping_told = false;
    while !control.is_finished() {
        std::thread::sleep(Duration::from_millis(20));
        if stop.load(Ordering::Relaxed) && !stopping_told {
            stopping_told = true;
            notify(&[sd_notify::NotifyState::Stopping]);
            // Identification experiments run on the control thread for many cycles: cancel
            // them, so the control loop sees the stop at once.
            cal_stop.cancel_quietly();
        }
        if reload.swap(false, Ordering::Relaxed) {
            reload_config(args, &mut in_force, &mut reload_tx);
        }
    }
    let result = control.join().unwrap_or_else(|_| Err("the control thread panicked".into()));
    server.shutdown();
    drop(cal_worker);
    finish_recording(recorder, record_path);
    result
}

/// SIGINT and SIGTERM set the first flag (stop), SIGHUP the second (reload).
fn signals() -> Result<(Arc<AtomicBool>, Arc<AtomicBool>), String> {
    let stop = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register(sig, Arc::clone(&stop)).map_err(|e| format!("cannot handle signal {sig}: {e}"))?;
    }
    let reload = Arc::new(AtomicBool::new(false));
    signal_hook::flag::register(signal_hook::consts::SIGHUP, Arc::clone(&reload))
        .map_err(|e| format!("cannot handle SIGHUP: {e}"))?;
    Ok((stop, reload))
}

/// The process-wide parts of `[realtime]`: memory locked, and the CPU held out of deep idle
/// states while the returned file stays open.
fn process_realtime(rt: &RealtimeConfig) -> Option<std::fs::File> {
    if rt.lock_memory {
        lock_memory();
    }
    if rt.priority.is_some() { hold_cpu_dma_latency() } else { None }
}

fn notify(state: &[sd_notify::NotifyState<'_>]) {
    if let Err(e) = sd_notify::notify(state) {
        tracing::warn!("cannot notify the service manager: {e}");
    }
}

/// SIGHUP: re-read the file, report each key changed against the config in force, refuse those
/// that need a restart, and send the others to the control thread (`Command::SetParams`). What
/// was applied becomes the config in force (`in_force`): the next SIGHUP compares against it, so
/// a change and then its revert both take effect, and a refused key is refused again.
fn reload_config(args: &Args, in_force: &mut Config, reloads: &mut rtrb::Producer<Command>) {
    let running_text = in_force.text.as_str();
    let Some(path) = &args.config else {
        tracing::info!("SIGHUP: running the embedded config; there is no file to reload");
        return;
    };
    notify(&[sd_notify::NotifyState::Reloading]);
    // The file's calibration table is checked as at startup (its path needs a restart to change,
    // but a file that no longer loads is reported and the reload refused).
    let read = Config::from_path(path).map_err(|e| e.0).and_then(|c| load_configured(&c).map(|_| c));
    match read {
        Err(e) => tracing::error!("SIGHUP: keeping the running config: {e}"),
        Ok(new) => match reload::reload_plan(running_text, &new.text) {
            Err(e) => tracing::error!("SIGHUP: keeping the running config: {}: {e}", path.display()),
            Ok(plan) if plan.is_empty() => tracing::info!("SIGHUP: {} has no changes", path.display()),
            Ok(plan) => {
                for line in &plan.refused {
                    tracing::warn!("SIGHUP: refused {line}: needs a restart (systemctl restart tandemd)");
                }
                if !plan.apply.is_empty() {
                    // The keys refused stay as they run: the parameters come from the running
                    // config with the applied keys taken from the file.
                    let applied = reload::applied_text(running_text, &new.text)
                        .and_then(|t| Config::from_toml(&new.source, &t).map_err(|e| e.to_string()));
                    let new = match applied {
                        Ok(c) => c,
                        Err(e) => {
                            tracing::error!("SIGHUP: keeping the running config: {}: {e}", path.display());
                            notify(&[sd_notify::NotifyState::Ready]);
                            return;
                        }
                    };
                    match reloads.push(Command::SetParams(new.live_params())) {
                        Ok(()) => {
                            for line in &plan.apply {
                                tracing::info!("SIGHUP: applied {line}");
                            }
                            *in_force = new;
                        }
                        Err(_) => {
                            tracing::error!("SIGHUP: the control thread has not taken the last reload yet; try again")
                        }
                    }
                }
            }
        },
    }
    notify(&[sd_notify::NotifyState::Ready]);
}

fn lock_memory() {
    use nix::sys::mman::{MlockAllFlags, mlockall};
    match mlockall(MlockAllFlags::MCL_CURRENT | MlockAllFlags::MCL_FUTURE) {
        Ok(()) => tracing::info!("realtime: memory locked (mlockall)"),
        Err(e) => tracing::warn!(
            "realtime.lock_memory: mlockall failed ({e}); memory may be paged out. \
             Grant CAP_IPC_LOCK or raise RLIMIT_MEMLOCK (systemd: LimitMEMLOCK=infinity)"
        ),
    }
}

/// Hold the CPU out of deep idle states while the daemon runs (PM QoS: write 0 to
/// /dev/cpu_dma_latency and keep the file open). None, with a warning, when not permitted.
fn hold_cpu_dma_latency() -> Option<std::fs::File> {
    use std::io::Write;
    match std::fs::OpenOptions::new().write(true).open("/dev/cpu_dma_latency") {
        Ok(mut f) => match f.write_all(&0i32.to_ne_bytes()) {
            Ok(()) => {
                tracing::info!("realtime: /dev/cpu_dma_latency held at 0 us");
                Some(f)
            }
            Err(e) => {
                tracing::warn!("realtime: cannot write /dev/cpu_dma_latency ({e}); CPU idle states may add latency");
                None
            }
        },
        Err(e) => {
            tracing::warn!("realtime: cannot open /dev/cpu_dma_latency ({e}); CPU idle states may add latency");
            None
        }
    }
}

/// CPU affinity and SCHED_FIFO for the calling (control) thread, each only when permitted, and
/// the least timer slack (a normal thread's sleeps may end up to 50 us late otherwise).
fn apply_realtime(rt: &RealtimeConfig) {
    if let Err(e) = nix::sys::prctl::set_timerslack(1) {
        tracing::warn!("realtime: cannot set the timer slack to 1 ns ({e})");
    }
    if !rt.cpus.is_empty() {
        let mut set = nix::sched::CpuSet::new();
        let mut ok = true;
        for &cpu in &rt.cpus {
            if set.set(cpu).is_err() {
                ok = false;
            }
        }
        match (ok, nix::sched::sched_setaffinity(nix::unistd::Pid::from_raw(0), &set)) {
            (true, Ok(())) => tracing::info!("realtime: control thread pinned to CPUs {:?}", rt.cpus),
            (_, Err(e)) => tracing::warn!(
                "realtime.cpus {:?}: cannot set the control thread's CPU affinity ({e}); it runs on any CPU",
                rt.cpus
            ),
            (false, Ok(())) => tracing::warn!("realtime.cpus {:?}: some CPUs are out of range", rt.cpus),
        }
    }
    if let Some(priority) = rt.priority {
        use thread_priority::{
            RealtimeThreadSchedulePolicy, ThreadPriority, ThreadPriorityValue, ThreadSchedulePolicy,
            set_thread_priority_and_policy, thread_native_id,
        };
        let result = ThreadPriorityValue::try_from(priority).map_err(|e| e.to_string()).and_then(|v| {
            set_thread_priority_and_policy(
                thread_native_id(),
                ThreadPriority::Crossplatform(v),
                ThreadSchedulePolicy::Realtime(RealtimeThreadSchedulePolicy::Fifo),
            )
            .map_err(|e| match e {
                thread_priority::Error::OS(code) => nix::errno::Errno::from_raw(code).to_string(),
                other => format!("{other:?}"),
            })
        });
        match result {
            Ok(()) => tracing::info!("realtime: control thread runs SCHED_FIFO priority {priority}"),
            Err(e) => tracing::warn!(
                "realtime.priority {priority}: SCHED_FIFO not permitted ({e}); the control thread runs with \
                 normal scheduling. Grant CAP_SYS_NICE or RLIMIT_RTPRIO >= {priority} (systemd: LimitRTPRIO={priority})"
            ),
        }
    }
}

/// Touches `kib` KiB of the stack now, so the first cycles take no page faults on it.
fn prefault_stack(kib: u32) {
    const CHUNK: usize = 16 * 1024;
    #[inline(never)]
    fn touch(depth: u32) -> u8 {
        let mut buf = [0u8; CHUNK];
        for i in (0..CHUNK).step_by(4096) {
            buf[i] = depth as u8;
        }
        std::hint::black_box(&mut buf);
        // Using buf after the call keeps this frame alive while the deeper ones are touched.
        let deeper = if depth == 0 { 0 } else { touch(depth - 1) };
        deeper ^ buf[CHUNK - 1]
    }
    std::hint::black_box(touch(kib / 16));
}

fn control_loop<B: CanBus, C: Clock, S: CoSim>(
    runner: Runner<B, C, S>,
    sink: Option<RecordSink>,
    status: triple_buffer::Input<StatusSnapshot>,
    commands: rtrb::Consumer<Command>,
    mut calibration: ControlSide,
    stop: &AtomicBool,
    opts: LoopOptions,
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
    notify(&[sd_notify::NotifyState::Ready, sd_notify::NotifyState::Status("drives enabled")]);
    // Runs until stopped (or for --run-for); the calibration job, if any, is stepped between
    // cycles.
    let cycles = opts.run_for_s.map_or(u64::MAX, |secs| (secs * 1e9 / r.period_ns() as f64) as u64);
    for _ in 0..cycles {
        if stop.load(std::sync::atomic::Ordering::Relaxed) {
            break;
        }
        calibration.before_cycle(&mut r);
        r.run_cycle();
    }
    if calibration.busy() {
        tracing::info!("stopping: the calibration job in progress is abandoned; the previous calibration stays");
    }
    r.stop_and_disable();
    r.shutdown();
    if opts.report_timing {
        let h = r.lateness();
        let t = r.timing();
        println!(
            "timing: {} cycles, wake-up lateness p50 {} us, p99 {} us, max {} us; compute max {} us; overruns {}, deadlines skipped {}",
            h.count(),
            h.quantile_ns(0.5) / 1000,
            h.quantile_ns(0.99) / 1000,
            h.max_ns() / 1000,
            t.compute_max_ns / 1000,
            t.overruns,
            t.skipped_deadlines
        );
    }
    let states: Vec<&str> = r.drive_states().map(|s| s.name()).collect();
    tracing::info!("stopped: torque off, drives {}", states.join(", "));
    Ok(())
}

/// What the control loop is asked to do besides running.
#[derive(Debug, Clone, Copy)]
struct LoopOptions {
    report_timing: bool,
    run_for_s: Option<f64>,
}

fn finish_recording(recorder: Option<Recorder>, path: Option<PathBuf>) {
    if let (Some(rec), Some(p)) = (recorder, path) {
        match rec.finish() {
            Ok(stats) => tracing::info!(
                "recording {} finished: {} frames, {} cycles, {} events, {} commands, {} dropped; {} files, {} write failures, {} records lost to them",
                p.display(),
                stats.frames,
                stats.cycles,
                stats.events,
                stats.commands,
                stats.dropped,
                stats.files,
                stats.failures,
                stats.lost
            ),
            Err(e) => tracing::error!("recording {}: {e}", p.display()),
        }
    }
}
