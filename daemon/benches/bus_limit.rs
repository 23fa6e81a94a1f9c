//! The bus's limit: the highest cycle rate that runs without a missed or late frame, for 2 and
//! 4 drives at 1 Mbit/s and 500 kbit/s, beside the theoretical limit of the frame budget.
//!
//!     cargo bench -p tandem-daemon --bench bus_limit                 # 10 s of plant time a run
//!     cargo bench -p tandem-daemon --bench bus_limit -- --seconds 30 --window-fraction 0.6
//!     cargo bench -p tandem-daemon --bench bus_limit -- --no-heartbeats
//!     cargo bench -p tandem-daemon --bench bus_limit -- --master-tx-order by-id
//!     cargo bench -p tandem-daemon --bench bus_limit -- --group            # 1, 2, 4, 8 axes
//!     cargo bench -p tandem-daemon --bench bus_limit -- --group --axes 1,2 --bit-rates 1000000
//!
//! Each run is the daemon's real `Runner` on the embedded emulator over a [`MemBus`] with its
//! bit-rate model on, in stepped time shared by the runner, the bus and the emulator
//! ([`BusClock`]): every frame takes its worst-case stuffed length on the wire, waits while the
//! wire is busy, and arbitrates by identifier. The daemon's endpoint sends its own frames in
//! order (one FIFO, as a SocketCAN interface does; `--master-tx-order by-id` lets them arbitrate
//! among themselves instead), the emulated devices each by identifier. The axis is brought up, enabled and moved back
//! and forth between 30° and 40° every 1.5 s for the whole window. A period passes when, over
//! the window, no TPDO ended after its cycle's receive window closed (judged from the wire's
//! log; the runner counts them too: missed in their cycle, taken late in the next), no RPDO reached
//! the drives after the next SYNC (a drive would apply it a cycle late), the runner counted no
//! missed TPDO, no cycle overran, and the axis never faulted. Bisection on whole microseconds
//! finds the shortest passing period; the ten periods above it are run too, to show the
//! pass/fail boundary is a clean one.
//!
//! The theoretical limit is the daemon's own frame budget (`config::bits_per_cycle`, the one it
//! refuses configurations with): SYNC, a TPDO and an RPDO per drive, the encoder TPDO and the
//! daemon's heartbeat, all worst-case stuffed, back to back.
//!
//! With `--group`, the same for several axes of 2 drives on one bus, run as one cycle by one
//! [`BusGroup`] (as tandemd's bus thread does): config/sim.toml's axis once per axis, node ids
//! moved apart, each axis's plant emulated on the bus. The group's runners share one
//! [`BusClock`] through the group's `SharedClock`; the group sends the one SYNC and the one
//! daemon heartbeat per period. The theoretical limit is `config::bits_per_cycle_axes` over the
//! bit rate, and each row says where the config's budget (`config::BUS_BUDGET`) puts the
//! fastest period it accepts. An axis's emulated devices answer the SYNC when its runner polls
//! the emulator, i.e. after the axes before it in the group took their TPDOs: the wire carries
//! the same frames without a gap, axis by axis, where on hardware every device would queue its
//! TPDO at the SYNC's end and the drives' TPDOs of all axes would go first (lower identifiers).

use std::process::ExitCode;

use tandem_daemon::config::{BUS_BUDGET, Config, EMBEDDED_SIM_TOML, bits_per_cycle, bits_per_cycle_axes};
use tandem_daemon::cycle::clock::BusClock;
use tandem_daemon::cycle::group::BusGroup;
use tandem_daemon::embedded;
use tandem_daemon::telemetry::{AxisState, FaultCode, StatusSnapshot};
use tandem_drivers::bus::{Transmission, frame_duration_ns};
use tandem_drivers::cia301::{self, CobKind};
use tandem_drivers::units::NodeId;
use tandem_drivers::{Frame, MemBus, TxOrder};

/// A config for `n` drives at `period_us`, with the TPDO receive window closing `window_us`
/// after the SYNC.
fn config_text(n: usize, period_us: u64, window_us: u64, heartbeats: bool) -> String {
    let mut base = EMBEDDED_SIM_TOML.to_string();
    if !heartbeats {
        for key in ["heartbeat_ms", "drive_heartbeat_timeout_ms", "device_heartbeat_timeout_ms"] {
            base = base
                .lines()
                .map(|l| if l.starts_with(&format!("{key} =")) { format!("{key} = 0") } else { l.to_string() })
                .collect::<Vec<_>>()
                .join("\n");
        }
    }
    let base = base
        .replace("period_us = 1000", &format!("period_us = {period_us}"))
        .replace("receive_window_us = 600", &format!("receive_window_us = {window_us}"));
    let mut axis = String::new();
    let mut plant = String::new();
    for k in 0..n {
        let eps = if k % 2 == 0 { 1.0 } else { -1.0 };
        axis.push_str(&format!(
            "[[axis.drives]]\nnode_id = {}\ngear_ratio = 20.0\neps_deg = {eps}\ntorque_limit_nm = 10.0\n\n",
            k + 1
        ));
        plant.push_str(&format!(
            "[[plant.drives]]\nnode_id = {}\ngear_ratio = 20.0\nencoder_counts_per_rev = 360\nrated_torque_nm = 0.25\nmax_torque_permille = 2000\n\n",
            k + 1
        ));
    }
    let splice = |text: &str, from: &str, to: &str, with: &str| -> String {
        // The first `to` after `from`: a comment above may name `to` too.
        match text.find(from).and_then(|a| text[a..].find(to).map(|b| (a, a + b))) {
            Some((a, b)) => format!("{}{}{}", &text[..a], with, &text[b..]),
            None => panic!("config/sim.toml has no {from} .. {to}"),
        }
    };
    let text = splice(&base, "[[axis.drives]]", "[control]", &axis);
    splice(&text, "[[plant.drives]]", "[plant.encoder]", &plant)
}

/// What one run at one period saw.
#[derive(Debug, Default, Clone)]
struct Outcome {
    cycles: u64,
    /// TPDOs the runner counted as missing.
    missed_tpdos: u64,
    /// Of those, TPDOs the runner took late (after their window, before the next SYNC).
    late_taken: u64,
    /// TPDOs that ended after their cycle's receive window, from the wire's log.
    late_tpdos: u64,
    late_rpdos: u64,
    overruns: u64,
    faulted: bool,
    fault: Option<(u8, FaultCode)>,
    /// Latest end of a cycle's last TPDO after its SYNC was queued, ns.
    tpdos_done_max_ns: u64,
    /// Latest end of a cycle's last RPDO after its SYNC was queued, ns.
    rpdos_done_max_ns: u64,
    /// Longest a SYNC waited for the wire, ns.
    sync_wait_max_ns: u64,
    bus_load: f64,
    moves_in_position: u32,
    moves: u32,
    /// Group runs: the first fault of the law's own (overspeed, following error; the other
    /// axes' robot stop that follows it), with the cycle it came in. The frames go on as before
    /// (the drives still answer every SYNC), so the wire is still judged.
    control_fault: Option<(u8, FaultCode, u64)>,
    /// Group runs: each axis's cycles run when the group's bring-up ended (an axis through it
    /// early runs its ordinary cycle, holding, while the others finish).
    enabled_cycles: Vec<u64>,
}

impl Outcome {
    /// The wire and the runners' frame counts only, for group runs: a fault of the law's own
    /// (`control_fault`) does not fail the period, any other does.
    fn passed_bus(&self) -> bool {
        self.missed_tpdos == 0
            && self.late_tpdos == 0
            && self.late_rpdos == 0
            && self.overruns == 0
            && !self.faulted
            && self.cycles > 0
    }

    fn passed(&self) -> bool {
        self.missed_tpdos == 0
            && self.late_tpdos == 0
            && self.late_rpdos == 0
            && self.overruns == 0
            && !self.faulted
            && self.cycles > 0
    }
}

/// Timing of the cycles from the wire's log. Each PDO belongs to the cycle of the last SYNC
/// queued before it was: a TPDO is late when it ends after its cycle's receive window closed (the
/// runner either missed it or, worse, takes it as the next cycle's), an RPDO when the next SYNC
/// reached the drives before it did.
fn analyse(log: &[Transmission], window_ns: u64, out: &mut Outcome) {
    let syncs: Vec<&Transmission> =
        log.iter().filter(|t| t.frame.standard_id().map(cia301::classify) == Some(CobKind::Sync)).collect();
    // SYNCs share one identifier, so they go out in the order they were queued.
    let cycle_of = |queued_ns: u64| syncs.partition_point(|s| s.queued_ns <= queued_ns).checked_sub(1);
    for s in &syncs {
        out.sync_wait_max_ns = out.sync_wait_max_ns.max(s.start_ns - s.queued_ns);
    }
    for t in log {
        let Some(id) = t.frame.standard_id() else { continue };
        let kind = cia301::classify(id);
        let Some(k) = cycle_of(t.queued_ns) else { continue };
        let sync_ns = syncs[k].queued_ns;
        match kind {
            CobKind::Tpdo { .. } => {
                out.tpdos_done_max_ns = out.tpdos_done_max_ns.max(t.end_ns - sync_ns);
                if t.end_ns > sync_ns + window_ns {
                    out.late_tpdos += 1;
                }
            }
            CobKind::Rpdo { .. } => {
                out.rpdos_done_max_ns = out.rpdos_done_max_ns.max(t.end_ns - sync_ns);
                if syncs.get(k + 1).is_some_and(|next| t.end_ns > next.end_ns) {
                    out.late_rpdos += 1;
                }
            }
            _ => {}
        }
    }
}

fn run(n: usize, bit_rate: u32, period_us: u64, window_us: u64, a: &Args) -> Result<Outcome, String> {
    let seconds = a.seconds;
    let cfg = Config::from_toml("bus_limit.toml", &config_text(n, period_us, window_us, a.heartbeats))
        .map_err(|e| e.to_string())?;
    let plant = embedded::plant_for(&cfg).map_err(|e| e.to_string())?;
    let bus = MemBus::new().with_bit_rate(bit_rate).with_tx_order(a.master_tx_order).with_log();
    let (st_in, mut st_out) = triple_buffer::triple_buffer(&StatusSnapshot::default());
    let mut r =
        embedded::runner_on(&cfg, BusClock::new(&bus), &plant, &bus).map_err(|e| e.to_string())?.with_status(st_in);
    r.bring_up().map_err(|e| format!("bring-up at {period_us} us: {e}"))?;
    let _ = bus.take_transmissions();
    let busy0 = bus.busy_ns();
    let t0 = bus.now_ns();
    let cycles = (seconds * 1e6 / period_us as f64).ceil() as u64;
    let move_every = (1.5e6 / period_us as f64).ceil() as u64;
    let mut out = Outcome::default();
    let (missed0, late0, overruns0) = {
        r.run_cycle();
        let s = st_out.read();
        (s.missed_frames_total, s.late_frames_total, r.timing().overruns)
    };
    for k in 0..cycles {
        if k.is_multiple_of(move_every) {
            if k > 0 && r.in_position() {
                out.moves_in_position += 1;
            }
            let target_deg = if (k / move_every).is_multiple_of(2) { 30.0f64 } else { 40.0 };
            r.set_target(target_deg.to_radians());
            out.moves += 1;
        }
        r.run_cycle();
        if r.axis_state() != AxisState::Enabled {
            out.faulted = true;
            break;
        }
        out.cycles += 1;
    }
    let s = st_out.read();
    out.missed_tpdos = s.missed_frames_total - missed0;
    out.late_taken = s.late_frames_total - late0;
    out.overruns = r.timing().overruns - overruns0;
    out.faulted |= s.last_fault.is_some();
    out.fault = s.last_fault;
    let elapsed = bus.now_ns() - t0;
    out.bus_load = (bus.busy_ns() - busy0) as f64 / elapsed.max(1) as f64;
    analyse(&bus.take_transmissions(), window_us * 1000, &mut out);
    Ok(out)
}

/// Axis `k` of a group: the 2-drive axis of [`config_text`] with its drives at nodes 2k+1 and
/// 2k+2 and its encoder at 64+k (axis and plant alike).
fn group_axis_text(k: usize, period_us: u64, window_us: u64, heartbeats: bool) -> String {
    config_text(2, period_us, window_us, heartbeats)
        .replace("name = \"joint1\"", &format!("name = \"axis{k}\""))
        .replace("node_id = 10\n", &format!("node_id = {}\n", 64 + k))
        .replace("node_id = 1\n", &format!("node_id = {}\n", 2 * k + 1))
        .replace("node_id = 2\n", &format!("node_id = {}\n", 2 * k + 2))
}

/// [`run`] for `axes` axes of 2 drives in one [`BusGroup`] on the timed bus.
fn run_group(axes: usize, bit_rate: u32, period_us: u64, window_us: u64, a: &Args) -> Result<Outcome, String> {
    let mut cfgs = Vec::with_capacity(axes);
    for k in 0..axes {
        let text = group_axis_text(k, period_us, window_us, a.heartbeats);
        cfgs.push(Config::from_toml(&format!("axis{k}.toml"), &text).map_err(|e| e.to_string())?);
    }
    let bus = MemBus::new().with_bit_rate(bit_rate).with_tx_order(a.master_tx_order).with_log();
    let master = NodeId::new(cfgs[0].daemon.node_id).map_err(|e| format!("{e:?}"))?;
    let mut g = BusGroup::new(bus.endpoint(), BusClock::new(&bus), axes, master, cfgs[0].daemon.heartbeat_ms);
    let mut status = Vec::with_capacity(axes);
    for cfg in &cfgs {
        let (st_in, st_out) = triple_buffer::triple_buffer(&StatusSnapshot::default());
        status.push(st_out);
        g.add_axis(&cfg.axis_nodes(), |port, clock| {
            Ok(embedded::group_runner(cfg, port, clock, &bus)?.with_status(st_in))
        })
        .map_err(|e| e.to_string())?;
    }
    if let Err((i, e)) = g.bring_up() {
        g.shutdown();
        return Err(format!("bring-up of axis {i} at {period_us} us: {e}"));
    }
    let _ = bus.take_transmissions();
    let busy0 = bus.busy_ns();
    let t0 = bus.now_ns();
    let cycles = (a.seconds * 1e6 / period_us as f64).ceil() as u64;
    let move_every = (1.5e6 / period_us as f64).ceil() as u64;
    let mut out = Outcome { enabled_cycles: g.axes().iter().map(|r| r.cycle()).collect(), ..Outcome::default() };
    g.run_cycle();
    let totals = |g: &BusGroup<_, _, _>, status: &mut Vec<triple_buffer::Output<StatusSnapshot>>| {
        let (mut missed, mut late) = (0, 0);
        for s in status.iter_mut() {
            let s = s.read();
            missed += s.missed_frames_total;
            late += s.late_frames_total;
        }
        let overruns: u64 = g.axes().iter().map(|r| r.timing().overruns).sum();
        (missed, late, overruns)
    };
    let (missed0, late0, overruns0) = totals(&g, &mut status);
    'cycles: for k in 0..cycles {
        if k.is_multiple_of(move_every) {
            if k > 0 && g.axes().iter().all(|r| r.in_position()) {
                out.moves_in_position += 1;
            }
            let target_deg = if (k / move_every).is_multiple_of(2) { 30.0f64 } else { 40.0 };
            for i in 0..axes {
                g.axis_mut(i).set_target(target_deg.to_radians());
            }
            out.moves += 1;
        }
        g.run_cycle();
        for (i, r) in g.axes().iter().enumerate() {
            if r.axis_state() != AxisState::Enabled {
                match r.last_fault().map(|f| f.1) {
                    Some(FaultCode::Overspeed | FaultCode::FollowingError | FaultCode::RobotStop) => {
                        if out.control_fault.is_none() {
                            out.control_fault = r.last_fault().map(|f| (i as u8, f.1, k));
                        }
                    }
                    _ => {
                        out.faulted = true;
                        out.fault = r.last_fault();
                        break 'cycles;
                    }
                }
            }
        }
        out.cycles += 1;
    }
    let (missed, late, overruns) = totals(&g, &mut status);
    out.missed_tpdos = missed - missed0;
    out.late_taken = late - late0;
    out.overruns = overruns - overruns0;

    let elapsed = bus.now_ns() - t0;
    out.bus_load = (bus.busy_ns() - busy0) as f64 / elapsed.max(1) as f64;
    analyse(&bus.take_transmissions(), window_us * 1000, &mut out);
    Ok(out)
}

/// A group of `axes` axes on the untimed in-memory bus in stepped time: the cycle each axis
/// first left Enabled, if any, over the same moves as [`run_group`].
fn untimed_group(axes: usize, period_us: u64, a: &Args) -> String {
    let cfgs: Vec<Config> = (0..axes)
        .map(|k| Config::from_toml("axis.toml", &group_axis_text(k, period_us, period_us / 2, a.heartbeats)))
        .collect::<Result<_, _>>()
        .unwrap_or_else(|e| panic!("{e}"));
    let refs: Vec<&Config> = cfgs.iter().collect();
    let (mut g, _bus) =
        embedded::group(&refs, tandem_daemon::cycle::clock::StepClock::new()).unwrap_or_else(|e| panic!("{e}"));
    if let Err((i, e)) = g.bring_up() {
        return format!("bring-up of axis {i}: {e}");
    }
    let cycles = (a.seconds * 1e6 / period_us as f64).ceil() as u64;
    let move_every = (1.5e6 / period_us as f64).ceil() as u64;
    for k in 0..cycles {
        if k.is_multiple_of(move_every) {
            let target_deg = if (k / move_every).is_multiple_of(2) { 30.0f64 } else { 40.0 };
            for i in 0..axes {
                g.axis_mut(i).set_target(target_deg.to_radians());
            }
        }
        g.run_cycle();
        for (i, r) in g.axes().iter().enumerate() {
            if r.axis_state() != AxisState::Enabled {
                return format!("axis {i} left Enabled at cycle {k}: {:?}", r.last_fault());
            }
        }
    }
    format!("{cycles} cycles, every axis enabled")
}

struct Args {
    seconds: f64,
    /// Receive window as a fraction of the period; by default the window closes just in time
    /// for the RPDOs to fit before the next SYNC.
    window_fraction: Option<f64>,
    /// The daemon's and the devices' heartbeats (and their consumers); off shows what they cost.
    heartbeats: bool,
    /// How the daemon's own frames leave it: FIFO as on SocketCAN, or by identifier.
    master_tx_order: TxOrder,
    /// Several axes in one group (`--group`): the axis counts to run.
    group: Option<Vec<usize>>,
    bit_rates: Vec<u32>,
    /// Run this one period and print what each load saw (`--probe US`).
    probe: Option<u64>,
}

fn args() -> Result<Args, String> {
    let mut a = Args {
        seconds: 10.0,
        window_fraction: None,
        heartbeats: true,
        master_tx_order: TxOrder::Fifo,
        group: None,
        bit_rates: vec![1_000_000, 500_000],
        probe: None,
    };
    let mut axes = vec![1usize, 2, 4, 8];
    let mut it = std::env::args().skip(1);
    while let Some(arg) = it.next() {
        let mut value = |name: &str| -> Result<f64, String> {
            let v = it.next().ok_or(format!("{name} needs a value"))?;
            v.parse::<f64>().map_err(|_| format!("{name}: not a number: {v}"))
        };
        match arg.as_str() {
            "--seconds" => a.seconds = value("--seconds")?,
            "--window-fraction" => {
                let f = value("--window-fraction")?;
                if !f.is_finite() || f <= 0.0 || f >= 1.0 {
                    return Err(format!("--window-fraction must be between 0 and 1, got {f}"));
                }
                a.window_fraction = Some(f);
            }
            "--no-heartbeats" => a.heartbeats = false,
            "--group" => a.group = Some(Vec::new()),
            "--probe" => a.probe = Some(value("--probe")? as u64),
            "--axes" => {
                let v = it.next().ok_or("--axes needs a list, e.g. 1,2,4")?;
                axes = v
                    .split(',')
                    .map(|x| x.trim().parse::<usize>().ok().filter(|&n| (1..=32).contains(&n)))
                    .collect::<Option<Vec<_>>>()
                    .ok_or(format!("--axes: a list of axis counts from 1 to 32, got {v}"))?;
            }
            "--bit-rates" => {
                let v = it.next().ok_or("--bit-rates needs a list, e.g. 1000000,500000")?;
                a.bit_rates = v
                    .split(',')
                    .map(|x| x.trim().parse::<u32>().ok().filter(|&r| r > 0))
                    .collect::<Option<Vec<_>>>()
                    .ok_or(format!("--bit-rates: a list of bit rates, got {v}"))?;
            }
            "--master-tx-order" => {
                a.master_tx_order = match it.next().as_deref() {
                    Some("fifo") => TxOrder::Fifo,
                    Some("by-id") => TxOrder::ById,
                    other => return Err(format!("--master-tx-order is fifo or by-id, got {other:?}")),
                }
            }
            // cargo bench passes --bench to every bench binary.
            "--bench" => {}
            "--help" | "-h" => {
                return Err(
                    "usage: bus_limit [--seconds S (plant time per run, default 10)] [--window-fraction F] [--no-heartbeats] [--master-tx-order fifo|by-id] [--group [--axes 1,2,4,8]] [--bit-rates 1000000,500000]".into()
                );
            }
            other => return Err(format!("unknown argument {other} (try --help)")),
        }
    }
    if !a.seconds.is_finite() || a.seconds <= 0.0 {
        return Err(format!("--seconds must be positive, got {}", a.seconds));
    }
    if a.group.is_some() {
        a.group = Some(axes);
    }
    Ok(a)
}

fn window_us(n: usize, bit_rate: u32, period_us: u64, fraction: Option<f64>) -> u64 {
    match fraction {
        Some(f) => ((period_us as f64 * f) as u64).max(1),
        None => {
            let rpdo = Frame::new(0x201, &[0; 4]).map_or(0, |f| frame_duration_ns(&f, bit_rate));
            let rpdos_us = (n as u64 * rpdo).div_ceil(1000);
            period_us.saturating_sub(rpdos_us).max(1)
        }
    }
}

fn main() -> ExitCode {
    let a = match args() {
        Ok(a) => a,
        Err(e) => {
            eprintln!("bus_limit: {e}");
            return ExitCode::FAILURE;
        }
    };
    let window = match a.window_fraction {
        Some(f) => format!("{:.0} % of the period", f * 100.0),
        None => "period minus the RPDOs' worst-case time".to_string(),
    };
    let hb = if a.heartbeats { "on" } else { "off" };
    println!(
        "bus limit: {} s of plant time per run, receive window = {window}, heartbeats {hb}, the daemon sends {:?}",
        a.seconds, a.master_tx_order
    );
    if let Some(p) = a.probe {
        for &bit_rate in &a.bit_rates {
            match &a.group {
                Some(axes) => {
                    for &n in axes {
                        let o = run_group(n, bit_rate, p, window_us(2, bit_rate, p, a.window_fraction), &a);
                        println!("probe: {n} axes of 2 drives in a group, {bit_rate} bit/s, {p} us: {o:?}");
                        if let Ok(o) = &o {
                            println!("probe:   each axis's cycles at the end of the bring-up: {:?}", o.enabled_cycles);
                        }
                        println!("probe:   the same on the untimed bus: {}", untimed_group(n, p, &a));
                    }
                }
                None => {
                    for n in [2usize, 4] {
                        let o = run(n, bit_rate, p, window_us(n, bit_rate, p, a.window_fraction), &a);
                        println!("probe: one runner of {n} drives, {bit_rate} bit/s, {p} us: {o:?}");
                    }
                }
            }
        }
        return ExitCode::SUCCESS;
    }
    if let Some(axes) = &a.group {
        return group_table(axes, &a);
    }
    println!(
        "| bit rate | drives | budget bits/cycle | theoretical max | measured max (period) | ratio | SYNC + PDOs alone | last TPDO by | last RPDO by | longest SYNC wait | bus load | moves settled |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|---|---|");
    let mut failed = false;
    for &bit_rate in &a.bit_rates {
        for n in [2usize, 4] {
            let bits = bits_per_cycle(n);
            // The budget counts the daemon's heartbeat in every cycle; without it, the frames
            // every cycle carries.
            let heartbeat_bits = Frame::new(0x77F, &[0x05]).map_or(0, |f| f.bit_length(true));
            let pdo_us = f64::from(bits - heartbeat_bits) * 1e6 / f64::from(bit_rate);
            let theory_hz = f64::from(bit_rate) / f64::from(bits);
            let theory_us = 1e6 / theory_hz;
            let at = |p: u64| run(n, bit_rate, p, window_us(n, bit_rate, p, a.window_fraction), &a);
            // A period the daemon cannot even bring up at counts as failing.
            let passes = |p: u64| at(p).is_ok_and(|o| o.passed());
            // Bracket: half the budget's period must fail, a quarter more than it must pass.
            let (mut lo, mut hi) = ((theory_us * 0.5) as u64, (theory_us * 1.25).ceil() as u64);
            if passes(lo) || !passes(hi) {
                eprintln!(
                    "bus_limit: {n} drives at {bit_rate} bit/s: no bracket: {:?} at {lo} us, {:?} at {hi} us",
                    at(lo),
                    at(hi)
                );
                failed = true;
                continue;
            }
            while hi - lo > 1 {
                let mid = (lo + hi) / 2;
                if passes(mid) {
                    hi = mid;
                } else {
                    lo = mid;
                }
            }
            let above: Vec<u64> = (hi + 1..=hi + 10).filter(|&p| !passes(p)).collect();
            if !above.is_empty() {
                println!("note: {n} drives at {bit_rate} bit/s: periods above {hi} us that fail: {above:?}");
            }
            let best = match at(hi) {
                Ok(o) => o,
                Err(e) => {
                    eprintln!("bus_limit: {e}");
                    failed = true;
                    continue;
                }
            };
            let measured_hz = 1e6 / hi as f64;
            println!(
                "| {} kbit/s | {n} | {bits} | {theory_hz:.0} Hz ({theory_us:.0} us) | {measured_hz:.0} Hz ({hi} us) | {:.1} % | {:.0} Hz ({pdo_us:.0} us) | {:.0} us | {:.0} us | {:.0} us | {:.1} % | {}/{} |",
                bit_rate / 1000,
                100.0 * measured_hz / theory_hz,
                1e6 / pdo_us,
                best.tpdos_done_max_ns as f64 / 1e3,
                best.rpdos_done_max_ns as f64 / 1e3,
                best.sync_wait_max_ns as f64 / 1e3,
                100.0 * best.bus_load,
                best.moves_in_position,
                best.moves - 1,
            );
            match at(lo) {
                Ok(o) => println!(
                    "|   at {lo} us it fails: | | | | | | | runner: missed TPDOs {}, taken late {}; wire: late TPDOs {}, late RPDOs {}, overruns {}, fault {:?} | {:.0} us | {:.0} us | {:.0} us | | |",
                    o.missed_tpdos,
                    o.late_taken,
                    o.late_tpdos,
                    o.late_rpdos,
                    o.overruns,
                    o.fault,
                    o.tpdos_done_max_ns as f64 / 1e3,
                    o.rpdos_done_max_ns as f64 / 1e3,
                    o.sync_wait_max_ns as f64 / 1e3,
                ),
                Err(e) => println!("|   at {lo} us it fails: {e} | | | | | | | | | | | | |"),
            }
        }
    }
    if failed { ExitCode::FAILURE } else { ExitCode::SUCCESS }
}

/// What the law did in a group run the wire passed: stayed enabled, or its first own fault.
fn law(o: &Outcome) -> String {
    match o.control_fault {
        None => String::new(),
        Some((axis, code, k)) => format!("; law: axis {axis} {code:?} at cycle {k}"),
    }
}

/// The limit of a group of `axes` axes of 2 drives on one bus, for each count and bit rate.
fn group_table(axes: &[usize], a: &Args) -> ExitCode {
    println!(
        "several axes of 2 drives in one group (one bus thread, one SYNC and one daemon heartbeat per period), budget {:.0} %",
        BUS_BUDGET * 100.0
    );
    println!(
        "| bit rate | axes × drives | budget bits/cycle | theoretical max | budget's max (× {BUS_BUDGET}) | at the budget's period | measured max (period) | measured ÷ theoretical | last TPDO by | last RPDO by | longest SYNC wait | bus load | moves settled (all axes) |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|---|---|---|");
    let mut failed = false;
    for &bit_rate in &a.bit_rates {
        for &n in axes {
            let bits = bits_per_cycle_axes(&vec![2; n]);
            let theory_hz = f64::from(bit_rate) / f64::from(bits);
            let theory_us = 1e6 / theory_hz;
            let budget_us = theory_us / BUS_BUDGET;
            // The runners take their TPDOs axis by axis and each sends its RPDOs at once, so
            // only the last axis's RPDOs come after the last TPDO: the window closes in time for
            // those (2 drives), unless `--window-fraction` says otherwise.
            let at = |p: u64| run_group(n, bit_rate, p, window_us(2, bit_rate, p, a.window_fraction), a);
            let passes = |p: u64| at(p).is_ok_and(|o| o.passed_bus());
            // Bracket: half the budget's period must fail, and one of 1.25, 1.5, 1.75 or 2 times
            // it pass (much slower than the 1 kHz it is tuned for, config/sim.toml's law is
            // no longer stable: a failure there is the control's, not the bus's).
            let mut lo = (theory_us * 0.5) as u64;
            let hi = [1.25, 1.5, 2.0].iter().map(|f| (theory_us * f).ceil() as u64).find(|&p| passes(p));
            let Some(mut hi) = hi.filter(|_| !passes(lo)) else {
                eprintln!(
                    "bus_limit: {n} axes at {bit_rate} bit/s: no bracket: {:?} at {lo} us, {:?} at {} us",
                    at(lo),
                    at((theory_us * 2.0).ceil() as u64),
                    (theory_us * 2.0).ceil() as u64
                );
                failed = true;
                continue;
            };
            while hi - lo > 1 {
                let mid = (lo + hi) / 2;
                if passes(mid) {
                    hi = mid;
                } else {
                    lo = mid;
                }
            }
            let above: Vec<u64> = (hi + 1..=hi + 10).filter(|&p| !passes(p)).collect();
            if !above.is_empty() {
                println!("note: {n} axes at {bit_rate} bit/s: periods above {hi} us that fail: {above:?}");
                for &p in &above {
                    match at(p) {
                        Ok(o) => println!(
                            "note:   at {p} us: runner: missed TPDOs {}, taken late {}; wire: late TPDOs {}, late RPDOs {}; overruns {}; fault {:?}; longest SYNC wait {:.0} us",
                            o.missed_tpdos,
                            o.late_taken,
                            o.late_tpdos,
                            o.late_rpdos,
                            o.overruns,
                            o.fault,
                            o.sync_wait_max_ns as f64 / 1e3
                        ),
                        Err(e) => println!("note:   at {p} us: {e}"),
                    }
                }
            }
            let best = match at(hi) {
                Ok(o) => o,
                Err(e) => {
                    eprintln!("bus_limit: {e}");
                    failed = true;
                    continue;
                }
            };
            let measured_hz = 1e6 / hi as f64;
            // The fastest period the config's budget accepts for this load.
            let budget_p = budget_us.ceil() as u64;
            let at_budget = match at(budget_p) {
                Ok(o) if o.passed_bus() => format!("passes ({budget_p} us){}", law(&o)),
                Ok(o) => format!(
                    "fails ({budget_p} us: missed {}, late TPDOs {}, late RPDOs {}, fault {:?})",
                    o.missed_tpdos, o.late_tpdos, o.late_rpdos, o.fault
                ),
                Err(e) => format!("fails ({budget_p} us: {e})"),
            };
            println!(
                "| {} kbit/s | {n} × 2 | {bits} | {theory_hz:.0} Hz ({theory_us:.0} us) | {:.0} Hz ({budget_us:.0} us) | {at_budget} | {measured_hz:.0} Hz ({hi} us){} | {:.1} % | {:.0} us | {:.0} us | {:.0} us | {:.1} % | {}/{} |",
                bit_rate / 1000,
                1e6 / budget_us,
                law(&best),
                100.0 * measured_hz / theory_hz,
                best.tpdos_done_max_ns as f64 / 1e3,
                best.rpdos_done_max_ns as f64 / 1e3,
                best.sync_wait_max_ns as f64 / 1e3,
                100.0 * best.bus_load,
                best.moves_in_position,
                best.moves - 1,
            );
            match at(lo) {
                Ok(o) => println!(
                    "|   at {lo} us it fails: | | | | | | | runner: missed TPDOs {}, taken late {}; wire: late TPDOs {}, late RPDOs {}, overruns {}, fault {:?} | {:.0} us | {:.0} us | {:.0} us | | |",
                    o.missed_tpdos,
                    o.late_taken,
                    o.late_tpdos,
                    o.late_rpdos,
                    o.overruns,
                    o.fault,
                    o.tpdos_done_max_ns as f64 / 1e3,
                    o.rpdos_done_max_ns as f64 / 1e3,
                    o.sync_wait_max_ns as f64 / 1e3,
                ),
                Err(e) => println!("|   at {lo} us it fails: {e} | | | | | | | | | | | | |"),
            }
        }
    }
    if failed { ExitCode::FAILURE } else { ExitCode::SUCCESS }
}
