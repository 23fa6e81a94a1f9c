//! `tandem-sim`: the plant emulator's devices on a real SocketCAN interface, in real time.
//!
//! The same emulated CiA 402 drives and CiA 406 encoder that `tandemd` runs in process answer
//! on `--iface` (a vcan or a real bus), so the daemon, `candump` or any other CANopen master can
//! talk to them as to hardware. Errors are one line on stderr and exit status 1.

use std::process::ExitCode;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;

use clap::Parser;
use signal_hook::consts::{SIGINT, SIGTERM};
use tandem_drivers::clock::monotonic_now_ns;
use tandem_drivers::socketcan_bus::SocketCanBus;
use tandem_drivers::{BusError, IdFilter};
use tandem_sim::config::{PlantConfig, Profile, plant_from_file_text, render};
use tandem_sim::emulator::Emulator;
use tandem_sim::realtime;

const EMBEDDED_CONFIG: &str = include_str!("../../config/sim.toml");
const EMBEDDED_NAME: &str = "config/sim.toml (embedded)";

/// Emulated CANopen servo drives and output encoder on a SocketCAN interface.
///
/// Runs the devices of the config's [plant] section in real time: they send boot-up and
/// heartbeats, answer SDOs, follow NMT, and answer every SYNC with their TPDOs, driving the
/// emulated geared plant (backlash, friction) with the torques they receive. Stop with Ctrl-C
/// or SIGTERM.
///
/// Example: ip link add dev vcan0 type vcan && ip link set vcan0 up && tandem-sim --iface vcan0
#[derive(Debug, Parser)]
#[command(name = "tandem-sim", version, subcommand_negates_reqs = true, args_conflicts_with_subcommands = true)]
struct Args {
    #[command(subcommand)]
    command: Option<Command>,

    /// SocketCAN interface to put the devices on (e.g. vcan0, can0).
    #[arg(long, value_name = "IFACE", required_unless_present = "print_config")]
    iface: Option<String>,

    /// Config file whose [plant] section describes the devices [default: the embedded
    /// config/sim.toml].
    #[arg(long, value_name = "PATH")]
    config: Option<String>,

    /// Print the validated plant (drives, encoder, backlash, friction) and exit.
    #[arg(long)]
    print_config: bool,
}

#[derive(Debug, clap::Subcommand)]
enum Command {
    /// Write the tandemd config of plant SEED of the seeded family (issue 14; config/family/README.md).
    ///
    /// The same seed gives the same plant on any machine. The config goes to --out (or stdout),
    /// every drawn parameter as JSON to --truth-json.
    Family {
        /// Which plant of the family.
        #[arg(long)]
        seed: u64,
        /// Where to write the config [default: stdout].
        #[arg(long, value_name = "FILE")]
        out: Option<std::path::PathBuf>,
        /// Where to write the drawn parameters, as JSON.
        #[arg(long, value_name = "FILE")]
        truth_json: Option<std::path::PathBuf>,
    },
}

fn main() -> ExitCode {
    let args = Args::parse();
    match run(&args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(message) => {
            eprintln!("tandem-sim: {message}");
            ExitCode::FAILURE
        }
    }
}

/// Everything after argument parsing; an error is the one line to print.
fn run(args: &Args) -> Result<(), String> {
    if let Some(Command::Family { seed, out, truth_json }) = &args.command {
        return family(*seed, out.as_deref(), truth_json.as_deref());
    }
    let cfg = load_plant(args.config.as_deref())?;
    if args.print_config {
        print!("{}", describe(&cfg));
        return Ok(());
    }
    let Some(iface) = args.iface.as_deref() else {
        // clap requires --iface unless --print-config.
        return Err("--iface is required".into());
    };
    let mut emu = Emulator::new(&cfg)?;

    let stop = Arc::new(AtomicBool::new(false));
    for signal in [SIGINT, SIGTERM] {
        // A second signal while stopping kills the process the usual way.
        signal_hook::flag::register_conditional_shutdown(signal, 1, Arc::clone(&stop))
            .and_then(|_| signal_hook::flag::register(signal, Arc::clone(&stop)))
            .map_err(|e| format!("cannot install the signal handler: {e}"))?;
    }

    let no_filters: &[IdFilter] = &[];
    let mut bus = SocketCanBus::open(iface, no_filters, true).map_err(|e| bus_error(iface, &e))?;
    println!("tandem-sim: emulating {} on {iface}", device_list(&cfg));

    println!("tandem-sim: type `fault <kind> [node|-] [value]` or `clear` to inject faults (see docs/faults.md)");
    let (tx, rx) = std::sync::mpsc::sync_channel(16);
    // Reads commands until stdin closes; a closed stdin (CI, systemd) just ends the thread.
    let _ = std::thread::Builder::new().name("tandem-sim-stdin".into()).spawn(move || {
        for line in std::io::stdin().lines().map_while(Result::ok) {
            if line.trim().is_empty() {
                continue;
            }
            match tandem_sim::faults::parse_command(&line) {
                Ok(cmd) => {
                    if tx.send(cmd).is_err() {
                        break;
                    }
                    eprintln!("tandem-sim: {}", line.trim());
                }
                Err(e) => eprintln!("tandem-sim: {e}"),
            }
        }
    });
    // Kernel receive timestamps are CLOCK_REALTIME; the loop runs on CLOCK_MONOTONIC.
    let mono_minus_real = monotonic_now_ns() as i128 - realtime_now_ns() as i128;
    let arrival = |r: &tandem_drivers::Received| {
        r.timestamp_ns.and_then(|ts| u64::try_from(i128::from(ts) + mono_minus_real).ok())
    };
    let stats = realtime::run_with_arrival(&mut emu, &mut bus, &stop, monotonic_now_ns, Some(&rx), arrival)
        .map_err(|e| bus_error(iface, &e))?;
    println!(
        "tandem-sim: stopped: {} frames in, {} out, {} dropped (tx queue full), {} error frames, {} extended/remote frames ignored",
        stats.frames_in, stats.frames_out, stats.frames_dropped, stats.error_frames, stats.foreign_frames
    );
    Ok(())
}

fn family(seed: u64, out: Option<&std::path::Path>, truth_json: Option<&std::path::Path>) -> Result<(), String> {
    let truth = tandem_sim::family::truth(seed);
    let write = |path: &std::path::Path, text: &str| {
        std::fs::write(path, text).map_err(|e| format!("{}: cannot write: {e}", path.display()))
    };
    let text = truth.config_toml();
    match out {
        Some(path) => write(path, &text)?,
        None => print!("{text}"),
    }
    if let Some(path) = truth_json {
        write(path, &truth.to_json())?;
    }
    Ok(())
}

fn load_plant(path: Option<&str>) -> Result<PlantConfig, String> {
    let (name, text) = match path {
        Some(p) => (p, std::fs::read_to_string(p).map_err(|e| format!("{p}: cannot read: {e}"))?),
        None => (EMBEDDED_NAME, EMBEDDED_CONFIG.to_string()),
    };
    plant_from_file_text(&text).map_err(|e| render(name, &text, &e))
}

/// `iface: message`, without naming the interface twice.
fn bus_error(iface: &str, e: &BusError) -> String {
    match e {
        BusError::NoSuchInterface(_) => {
            format!("{iface}: no such CAN interface (create a virtual one: ip link add dev {iface} type vcan)")
        }
        BusError::Io { .. } => e.to_string(),
        _ => format!("{iface}: {e}"),
    }
}

fn device_list(cfg: &PlantConfig) -> String {
    let drives: Vec<String> = cfg.drives.iter().map(|d| d.node_id.to_string()).collect();
    let plural = if drives.len() == 1 { "" } else { "s" };
    format!(
        "CiA 402 drive{plural} at node{plural} {} and CiA 406 encoder at node {}",
        drives.join(", "),
        cfg.encoder_node_id
    )
}

fn describe(cfg: &PlantConfig) -> String {
    use std::fmt::Write;
    let p = &cfg.params;
    let mut s = String::new();
    // Writing to a String cannot fail.
    let mut line = |text: String| {
        let _ = writeln!(s, "{text}");
    };
    let heartbeat = match cfg.profile {
        Profile::Convenient => format!("heartbeat {} ms", cfg.heartbeat_ms),
        Profile::OutOfBox => "heartbeat off until 0x1017 is written".to_string(),
    };
    line(format!(
        "plant: profile {}, seed {}, substep {:.0} us, {heartbeat}, initial position {:.3} deg",
        cfg.profile.name(),
        cfg.seed,
        p.substep_s * 1e6,
        p.initial_position_rad.to_degrees()
    ));
    for (d, a) in cfg.drives.iter().zip(&p.actuators) {
        line(format!(
            "drive node {}: gear {}:1, {} counts/rev ({:.4} deg at the output), rated {} Nm, max {} per mille \
             ({:.2} Nm at the output)",
            d.node_id,
            d.gear_ratio,
            d.encoder_counts_per_rev,
            a.encoder_resolution_rad.to_degrees(),
            d.rated_torque_nm,
            d.max_torque_permille,
            a.torque_limit_nm
        ));
        line(format!(
            "  actuator: inertia {} kg m2, backlash {:.3} deg, mesh {} Nm/rad / {} Nm s/rad, \
             encoder dead zone {:.3} deg",
            a.inertia_kgm2,
            a.backlash_rad.to_degrees(),
            a.mesh_stiffness_nm_per_rad,
            a.mesh_damping_nms_per_rad,
            a.encoder_dead_zone_rad.to_degrees()
        ));
        line(format!(
            "  friction: coulomb {} Nm, stiction {} Nm, viscous {} Nm s/rad",
            level(a.coulomb_nm),
            level(a.stiction_nm),
            a.viscous_nms_per_rad
        ));
    }
    let o = &p.output;
    line(format!("encoder node {}: {} counts/rev", cfg.encoder_node_id, o.encoder_counts_per_rev));
    line(format!("output: inertia {} kg m2, gravity {} Nm", o.inertia_kgm2, o.gravity_nm));
    line(format!(
        "  friction: coulomb {} Nm, stiction {} Nm, viscous {} Nm s/rad, ripple +/-{:.0} %",
        level(o.coulomb_nm),
        level(o.stiction_nm),
        o.viscous_nms_per_rad,
        p.friction_ripple * 100.0
    ));
    s
}

/// A friction level as the config gave it when symmetric, else `+pos/-neg` to 0.1 mNm (the
/// product of a mean and an asymmetry has more digits than anyone typed).
fn level(l: tandem_sim::plant::Directional) -> String {
    if l.pos == l.neg { format!("{l}") } else { format!("{l:.4}") }
}

/// CLOCK_REALTIME now, ns since the epoch.
fn realtime_now_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| u64::try_from(d.as_nanos()).unwrap_or(u64::MAX))
}
