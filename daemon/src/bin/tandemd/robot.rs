//! `tandemd` with a robot config (`[[axes]]` on `[[buses]]`): one control thread per bus, each
//! running the axes on it as one cycle (`cycle::group`), one API for all of them, the robot's
//! fault policy across buses.
//!
//! Order: the API and every axis's calibration service first; then every bus thread, each
//! bringing its axes up together from one instant shared by all buses (so their periods fall
//! on one grid); READY once every bus is up. On stop (SIGINT, SIGTERM, `--run-for`, or a bus
//! thread that failed): every bus stops its axes (profiled stop, ramp-out, disable) and shuts
//! them down together; the API goes last.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::time::Duration;

use tandem_daemon::api::{self, ApiLimits, AxisLink, ConfigView, Listen, ServerSettings};
use tandem_daemon::calibration::Table;
use tandem_daemon::calibration::file::{load_configured, tuned_configured};
use tandem_daemon::calibration::service::{self as calibration, ControlSide, Worker};
use tandem_daemon::config::service::CONTROL_STACK_KIB;
use tandem_daemon::config::{BusKind, ClockKind, Config, RobotConfig};
use tandem_daemon::cycle::clock::{Clock, RealClock};
use tandem_daemon::cycle::group::{BusGroup, RobotStops};
use tandem_daemon::cycle::runner::{CoSim, NoSim, Runner};
use tandem_daemon::recording::{self, RecordSink, Recorder};
use tandem_daemon::telemetry::{Command, StatusSnapshot};
use tandem_drivers::CanBus;
use tandem_drivers::socketcan_bus::SocketCanBus;
use tandem_drivers::units::NodeId;

use super::{Args, LoopOptions, apply_realtime, notify, prefault_stack, process_realtime, signals};

/// One axis, as its bus thread takes it.
struct AxisParts {
    cfg: Config,
    table: Option<Table>,
    status: triple_buffer::Input<StatusSnapshot>,
    commands: rtrb::Consumer<Command>,
    calibration: ControlSide,
    /// Its runner's recording (cycles, events, commands), or none.
    sink: Option<RecordSink>,
}

/// The robot's config with every axis's tuning in force and its table read and checked.
/// Every axis's config (its tuning in force) and calibration table, in config order.
type AxisConfigs = Vec<(Config, Option<Table>)>;

fn load(args: &Args) -> Result<(RobotConfig, AxisConfigs), String> {
    let robot = match &args.config {
        Some(p) => RobotConfig::from_path(p),
        None => RobotConfig::embedded(),
    }
    .map_err(|e| e.0)?;
    let mut axes = Vec::with_capacity(robot.axes.len());
    for a in &robot.axes {
        let cfg = tuned_configured(&a.config).map_err(|e| format!("axis {}: {e}", a.name))?;
        let table = load_configured(&cfg).map_err(|e| format!("axis {}: {e}", a.name))?;
        tandem_daemon::cycle::runner::check_eds(&cfg).map_err(|e| format!("axis {}: {e}", a.name))?;
        axes.push((cfg, table));
    }
    Ok((robot, axes))
}

/// The robot in lines: each bus with its load, each axis.
pub(super) fn summary(robot: &RobotConfig) -> String {
    let mut lines = vec![format!(
        "{}: {} axes on {} buses; robot on_fault {}; period {} us on the {} clock; socket {}",
        robot.source,
        robot.axes.len(),
        robot.buses.len(),
        match robot.robot {
            tandem_daemon::config::RobotPolicy::StopAll => "stop_all",
            tandem_daemon::config::RobotPolicy::OwnAxis => "own_axis",
        },
        robot.daemon().period_ns / 1000,
        robot.daemon().clock.name(),
        robot.daemon().socket_path.display()
    )];
    for (b, bus) in robot.buses.iter().enumerate() {
        let load = robot.bus_load(b);
        let what = match &bus.kind {
            BusKind::SocketCan { interface, bitrate } => format!("{interface} at {bitrate} bit/s"),
            BusKind::Embedded { bitrate } => format!("embedded emulator ({bitrate} bit/s for the budget)"),
        };
        let names: Vec<&str> = robot.axes_on(b).map(|i| robot.axes[i].name.as_str()).collect();
        lines.push(format!(
            "  bus {}: {what}; axes {}; {} bits per cycle worst case, {:.0} % of the period",
            bus.name,
            names.join(", "),
            load.bits_per_cycle,
            load.load * 100.0
        ));
    }
    for a in &robot.axes {
        let c = &a.config;
        let drives: Vec<String> = c.axis.drives.iter().map(|d| format!("node {}", d.node_id)).collect();
        lines.push(format!(
            "  axis {}: mode {} on bus {}; drives [{}]; output encoder node {}",
            a.name,
            c.axis.mode.name(),
            robot.buses[a.bus].name,
            drives.join(", "),
            c.axis.output_encoder.node_id
        ));
    }
    lines.join("\n")
}

pub(super) fn run(args: &Args) -> Result<(), String> {
    let (robot, axes) = load(args)?;
    if args.check_config {
        println!("{}", summary(&robot));
        return Ok(());
    }
    let daemon = robot.daemon().clone();
    let first = axes[0].0.clone();
    let (stop, reload) = signals()?;
    let _cpu_dma_latency = process_realtime(&first.realtime);

    // Every SocketCAN bus opened before anything else, so a missing interface is the one line.
    let mut hardware: Vec<Option<SocketCanBus>> = Vec::with_capacity(robot.buses.len());
    for (b, bus) in robot.buses.iter().enumerate() {
        hardware.push(match &bus.kind {
            BusKind::SocketCan { interface, .. } => {
                let mut filters = Vec::new();
                for i in robot.axes_on(b) {
                    filters.extend(tandem_daemon::cycle::cob::receive_filters(&axes[i].0));
                }
                Some(
                    SocketCanBus::open(interface, &filters, true)
                        .map_err(|e| format!("{}: bus {}: {e}", robot.source, bus.name))?,
                )
            }
            BusKind::Embedded { .. } => {
                if cfg!(not(feature = "sim")) {
                    return Err(format!(
                        "{}: bus {} is the embedded emulator, and this build has none",
                        robot.source, bus.name
                    ));
                }
                None
            }
        });
    }

    // One recording for the robot: a sink per bus (its frames) and per axis (its records).
    let (record_path, recorder, mut bus_sinks, mut axis_sinks) = start_recording(args, &robot, &axes)?;

    // Each axis: its snapshots, its command ring, its calibration service.
    let mut links = Vec::with_capacity(axes.len());
    let mut parts: Vec<Option<AxisParts>> = Vec::with_capacity(axes.len());
    let mut services = Vec::with_capacity(axes.len());
    let mut workers: Vec<Worker> = Vec::with_capacity(axes.len());
    for (i, (entry, (cfg, table))) in robot.axes.iter().zip(axes).enumerate() {
        let (status_in, status_out) = triple_buffer::triple_buffer(&StatusSnapshot::default());
        let (cmd_tx, cmd_rx) = rtrb::RingBuffer::<Command>::new(64);
        let (service, control, worker) = calibration::start(&cfg, table.as_ref())?;
        services.push(Arc::clone(&service));
        workers.push(worker);
        links.push(AxisLink {
            name: entry.name.clone(),
            status: status_out,
            commands: cmd_tx,
            limits: ApiLimits::from_config(&cfg),
            config: ConfigView::from_config(&cfg),
            calibration: Some(service),
        });
        let sink = axis_sinks.get_mut(i).and_then(Option::take);
        parts.push(Some(AxisParts { cfg, table, status: status_in, commands: cmd_rx, calibration: control, sink }));
    }
    let listen = match listenfd::ListenFd::from_env().take_unix_listener(0) {
        Ok(Some(l)) => Listen::Inherited(l),
        Ok(None) => Listen::Path(daemon.socket_path.clone()),
        Err(e) => {
            return Err(format!("socket activation: LISTEN_FDS names fd 3, but it is not a Unix stream listener: {e}"));
        }
    };
    let watchdog_interval = sd_notify::watchdog_enabled().map(|t| t / 3);
    let mut settings = ServerSettings::new(links[0].limits);
    settings.api = first.api.clone();
    settings.period_ns = daemon.period_ns;
    settings.watchdog_interval = watchdog_interval;
    settings.api_log = recorder.as_ref().map(Recorder::api_log);
    let server = api::spawn_axes(listen, links, settings).map_err(|e| e.to_string())?;
    tracing::info!("{}", summary(&robot));

    // One thread per bus; all start their bring-up at one instant.
    let t0 = tandem_drivers::clock::monotonic_now_ns() + 100_000_000;
    let stops = RobotStops::new();
    let up = Arc::new(AtomicUsize::new(0));
    let failed = Arc::new(AtomicBool::new(false));
    let opts = LoopOptions { report_timing: args.report_timing, run_for_s: args.run_for };
    let mut threads = Vec::with_capacity(robot.buses.len());
    for (b, bus) in robot.buses.iter().enumerate() {
        let axes_here: Vec<AxisParts> = robot.axes_on(b).filter_map(|i| parts[i].take()).collect();
        let names: Vec<String> = robot.axes_on(b).map(|i| robot.axes[i].name.clone()).collect();
        let hw = hardware[b].take();
        let bus_sink = bus_sinks.get_mut(b).and_then(Option::take);
        let ctx = BusThread {
            name: bus.name.clone(),
            names,
            master: daemon.node_id,
            heartbeat_ms: daemon.heartbeat_ms,
            clock: daemon.clock,
            policy: robot.robot,
            stops: stops.clone(),
            t0,
            stop: Arc::clone(&stop),
            up: Arc::clone(&up),
            failed: Arc::clone(&failed),
            opts,
            realtime: first.realtime.clone(),
        };
        let t = std::thread::Builder::new()
            .name(format!("tandem-bus-{}", bus.name))
            .stack_size(CONTROL_STACK_KIB as usize * 1024)
            .spawn(move || bus_thread(ctx, hw, bus_sink, axes_here))
            .map_err(|e| format!("cannot start the control thread of bus {}: {e}", bus.name))?;
        threads.push(t);
    }

    let buses = robot.buses.len();
    let mut ready_told = false;
    let mut stopping_told = false;
    while threads.iter().any(|t| !t.is_finished()) {
        std::thread::sleep(Duration::from_millis(20));
        if !ready_told && up.load(Ordering::Relaxed) == buses {
            ready_told = true;
            notify(&[sd_notify::NotifyState::Ready, sd_notify::NotifyState::Status("drives enabled")]);
        }
        // A bus that could not come up (or ended) stops the robot.
        if failed.load(Ordering::Relaxed) {
            stop.store(true, Ordering::Relaxed);
        }
        if stop.load(Ordering::Relaxed) && !stopping_told {
            stopping_told = true;
            notify(&[sd_notify::NotifyState::Stopping]);
            for s in &services {
                s.cancel_quietly();
            }
        }
        if reload.swap(false, Ordering::Relaxed) {
            tracing::warn!(
                "SIGHUP: reloading a config with [[axes]] is not supported yet; restart tandemd to apply it"
            );
        }
    }
    let mut result = Ok(());
    for t in threads {
        let r = t.join().unwrap_or_else(|_| Err("a control thread panicked".into()));
        if result.is_ok() {
            result = r;
        }
    }
    server.shutdown();
    drop(workers);
    super::finish_recording(recorder, record_path);
    result
}

/// Sinks of the robot's recording, `None` once handed to a thread.
type Sinks = Vec<Option<RecordSink>>;

/// The robot's recording (`--record FILE` or `daemon.recording_dir`, as for one axis), if any:
/// its path, the recorder, a sink per bus and per axis.
fn start_recording(
    args: &Args,
    robot: &RobotConfig,
    axes: &[(Config, Option<Table>)],
) -> Result<(Option<std::path::PathBuf>, Option<Recorder>, Sinks, Sinks), String> {
    let first = &axes[0].0;
    let Some(path) = super::recording_path(first, args) else { return Ok((None, None, Vec::new(), Vec::new())) };
    let clock = match first.daemon.clock {
        ClockKind::Realtime => "monotonic",
        ClockKind::Simulated => "simulated",
    };
    let on_fault = match robot.robot {
        tandem_daemon::config::RobotPolicy::StopAll => "stop_all",
        tandem_daemon::config::RobotPolicy::OwnAxis => "own_axis",
    };
    let meta = [
        ("robot_toml", robot.text.as_str()),
        ("config_source", robot.source.as_str()),
        ("version", env!("CARGO_PKG_VERSION")),
        ("clock", clock),
        ("robot_on_fault", on_fault),
    ];
    let layout = recording::RobotLayout {
        buses: robot
            .buses
            .iter()
            .map(|b| recording::BusLayout {
                name: b.name.clone(),
                interface: match &b.kind {
                    BusKind::SocketCan { interface, .. } => Some(interface.clone()),
                    BusKind::Embedded { .. } => None,
                },
            })
            .collect(),
        // Each axis's config as it runs (its tuning in force), as one axis records it.
        axes: robot
            .axes
            .iter()
            .zip(axes)
            .map(|(e, (cfg, _))| recording::AxisLayout {
                name: e.name.clone(),
                bus: e.bus,
                config_toml: cfg.text.clone(),
            })
            .collect(),
    };
    let (sinks, recorder) =
        recording::start_robot(super::recorder_config(first, &path, args.record.is_some()), &meta, &layout)
            .map_err(|e| format!("recording {}: {e}", path.display()))?;
    let bus_sinks = sinks.buses.into_iter().map(Some).collect();
    let axis_sinks = sinks.axes.into_iter().map(Some).collect();
    Ok((Some(path), Some(recorder), bus_sinks, axis_sinks))
}

/// What a bus thread is given besides its bus and axes.
struct BusThread {
    name: String,
    names: Vec<String>,
    master: u8,
    heartbeat_ms: u16,
    clock: ClockKind,
    policy: tandem_daemon::config::RobotPolicy,
    stops: RobotStops,
    t0: u64,
    stop: Arc<AtomicBool>,
    up: Arc<AtomicUsize>,
    failed: Arc<AtomicBool>,
    opts: LoopOptions,
    realtime: tandem_daemon::config::RealtimeConfig,
}

fn bus_thread(
    ctx: BusThread,
    hw: Option<SocketCanBus>,
    sink: Option<RecordSink>,
    axes: Vec<AxisParts>,
) -> Result<(), String> {
    apply_realtime(&ctx.realtime);
    prefault_stack(ctx.realtime.prefault_stack_kib);
    let result = match (hw, ctx.clock) {
        (Some(bus), _) => {
            run_group(&ctx, bus, RealClock, sink, axes, |cfg, port, clock| Runner::new(cfg, port, clock, NoSim))
        }
        #[cfg(feature = "sim")]
        (None, clock) => embedded_bus(&ctx, clock, sink, axes),
        #[cfg(not(feature = "sim"))]
        (None, _) => Err(format!("bus {}: this build has no embedded emulator", ctx.name)),
    };
    if result.is_err() {
        ctx.failed.store(true, Ordering::Relaxed);
    }
    result
}

#[cfg(feature = "sim")]
fn embedded_bus(
    ctx: &BusThread,
    clock: ClockKind,
    sink: Option<RecordSink>,
    axes: Vec<AxisParts>,
) -> Result<(), String> {
    use tandem_daemon::embedded;
    // One in-memory bus: the group reads one endpoint, each axis's plant is emulated on its own.
    let bus = tandem_drivers::MemBus::new();
    let endpoint = bus.endpoint();
    match clock {
        ClockKind::Realtime => run_group(ctx, endpoint, RealClock, sink, axes, |cfg, port, clk| {
            embedded::group_runner(cfg, port, clk, &bus)
        }),
        ClockKind::Simulated => {
            run_group(ctx, endpoint, tandem_daemon::cycle::clock::SimClock::new(), sink, axes, |cfg, port, clk| {
                embedded::group_runner(cfg, port, clk, &bus)
            })
        }
    }
}

fn run_group<B: CanBus, C: Clock + 'static, S: CoSim>(
    ctx: &BusThread,
    bus: B,
    clock: C,
    sink: Option<RecordSink>,
    axes: Vec<AxisParts>,
    build: impl Fn(
        &Config,
        tandem_daemon::cycle::group::AxisPort<B>,
        tandem_daemon::cycle::group::SharedClock<C>,
    ) -> Result<tandem_daemon::cycle::group::GroupRunner<B, C, S>, tandem_daemon::cycle::RunError>,
) -> Result<(), String> {
    let master = NodeId::new(ctx.master).map_err(|_| format!("bad daemon.node_id {}", ctx.master))?;
    let mut g = BusGroup::new(bus, clock, axes.len(), master, ctx.heartbeat_ms);
    // The bus's frames are recorded once, by the group, before any axis is added.
    if let Some(s) = sink {
        g = g.with_bus_recorder(s);
    }
    let mut g = g.with_robot(ctx.policy, ctx.stops.clone());
    let mut calibration = Vec::with_capacity(axes.len());
    for (a, name) in axes.into_iter().zip(&ctx.names) {
        let AxisParts { cfg, table, status, commands, calibration: cal, sink } = a;
        let nodes = cfg.axis_nodes();
        g.add_axis(&nodes, |port, clk| {
            let mut r = build(&cfg, port, clk)?;
            r.set_calibration(table);
            let r = r.with_status(status).with_commands(commands);
            Ok(match sink {
                Some(s) => r.with_recorder(s),
                None => r,
            })
        })
        .map_err(|e| format!("axis {name}: {e}"))?;
        calibration.push(cal);
    }
    if let Err((i, e)) = g.bring_up_at(ctx.t0) {
        g.shutdown();
        return Err(format!("axis {}: {e}", ctx.names[i]));
    }
    for (name, r) in ctx.names.iter().zip(g.axes()) {
        tracing::info!("axis {name}: drives enabled; output at {:.4} deg", r.output_position_rad().to_degrees());
    }
    ctx.up.fetch_add(1, Ordering::Relaxed);
    let cycles = ctx.opts.run_for_s.map_or(u64::MAX, |secs| (secs * 1e9 / g.axes()[0].period_ns() as f64) as u64);
    for _ in 0..cycles {
        if ctx.stop.load(Ordering::Relaxed) {
            break;
        }
        for (i, cal) in calibration.iter_mut().enumerate() {
            cal.before_cycle(g.axis_mut(i));
        }
        g.run_cycle();
    }
    g.stop_and_disable();
    g.shutdown();
    if ctx.opts.report_timing {
        let h = g.axes()[0].lateness();
        println!(
            "timing: bus {}: {} cycles, wake-up lateness p50 {} us, p99 {} us, max {} us",
            ctx.name,
            h.count(),
            h.quantile_ns(0.5) / 1000,
            h.quantile_ns(0.99) / 1000,
            h.max_ns() / 1000
        );
    }
    for (name, r) in ctx.names.iter().zip(g.axes()) {
        let states: Vec<&str> = r.drive_states().map(|s| s.name()).collect();
        tracing::info!("axis {name}: stopped: torque off, drives {}", states.join(", "));
    }
    // Stopping one bus (its own --run-for) stops the others.
    ctx.stop.store(true, Ordering::Relaxed);
    Ok(())
}
