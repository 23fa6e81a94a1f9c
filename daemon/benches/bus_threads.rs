//! Two (or more) bus threads on the real clock, as tandemd runs a robot: one thread per bus,
//! each running its axes as one cycle (`cycle::group::BusGroup`) on an embedded in-memory bus,
//! every bus brought up from one instant so that their deadlines fall on one grid. Prints each
//! bus thread's wake-up lateness (p50, p99, max: the runner's own histogram, the one
//! `tandemd --report-timing` prints) and how well the threads' SYNCs line up: each SYNC is
//! stamped on CLOCK_MONOTONIC as the group hands it to the bus, and the SYNCs of one deadline
//! on two buses are compared.
//!
//!     cargo bench -p tandem-daemon --bench bus_threads -- --config ROBOT.toml --seconds 10
//!
//! ROBOT.toml is a robot config (`[[axes]]` on `[[buses]]`) whose buses are all embedded, on the
//! real clock (`daemon.clock = "realtime"`) for the figures to mean anything; its `[realtime]`
//! section is applied to every bus thread as tandemd does (SCHED_FIFO priority, locked memory),
//! and, with a priority, /dev/cpu_dma_latency is held at 0 and the timer slack set to 1 ns.
//! `scripts/bench-robot-loop.sh` runs it beside cyclictest.

use std::cell::RefCell;
use std::path::PathBuf;
use std::process::ExitCode;
use std::rc::Rc;

use tandem_daemon::config::{BusKind, Config, RobotConfig};
use tandem_daemon::cycle::clock::RealClock;
use tandem_daemon::cycle::group::BusGroup;
use tandem_daemon::cycle::{RunError, Runner};
use tandem_daemon::embedded;
use tandem_drivers::clock::monotonic_now_ns;
use tandem_drivers::units::NodeId;
use tandem_drivers::{BusError, CanBus, Frame, MemBus, MemEndpoint, Received};

/// A bus endpoint that stamps every SYNC it sends (CLOCK_MONOTONIC, ns) into a buffer
/// allocated up front (the control thread must not allocate).
struct Stamped {
    bus: MemEndpoint,
    syncs: Rc<RefCell<Vec<u64>>>,
}

impl CanBus for Stamped {
    fn send(&mut self, frame: &Frame) -> Result<(), BusError> {
        if frame.standard_id() == Some(tandem_drivers::cia301::cob::SYNC) {
            let mut syncs = self.syncs.borrow_mut();
            if syncs.len() < syncs.capacity() {
                syncs.push(monotonic_now_ns());
            }
        }
        self.bus.send(frame)
    }
    fn recv(&mut self, deadline_ns: u64) -> Result<Option<Received>, BusError> {
        self.bus.recv(deadline_ns)
    }
    fn rx_dropped(&self) -> u64 {
        self.bus.rx_dropped()
    }
}

/// What one bus thread measured.
struct BusReport {
    name: String,
    cycles: u64,
    p50_us: u64,
    p99_us: u64,
    max_us: u64,
    /// Every SYNC's send time, from the first period of the bring-up.
    syncs: Vec<u64>,
    /// The next deadline when the thread stopped, ns.
    next_deadline_ns: u64,
    overruns: u64,
}

struct Args {
    config: PathBuf,
    seconds: f64,
}

fn args() -> Result<Args, String> {
    let mut config = None;
    let mut seconds = 10.0;
    let mut it = std::env::args().skip(1);
    while let Some(a) = it.next() {
        match a.as_str() {
            "--config" => config = it.next().map(PathBuf::from),
            "--seconds" => {
                seconds = it.next().and_then(|v| v.parse::<f64>().ok()).ok_or("--seconds needs a number")?;
            }
            "--bench" => {}
            "--help" | "-h" => return Err("usage: bus_threads --config ROBOT.toml [--seconds S (default 10)]".into()),
            other => return Err(format!("unknown argument {other} (try --help)")),
        }
    }
    if !seconds.is_finite() || seconds <= 0.0 {
        return Err(format!("--seconds must be positive, got {seconds}"));
    }
    Ok(Args { config: config.ok_or("--config ROBOT.toml is needed")?, seconds })
}

/// SCHED_FIFO at `priority` for the calling thread, as tandemd sets it; false when refused.
fn set_fifo(priority: u8) -> bool {
    use thread_priority::{
        RealtimeThreadSchedulePolicy, ThreadPriority, ThreadPriorityValue, ThreadSchedulePolicy,
        set_thread_priority_and_policy, thread_native_id,
    };
    ThreadPriorityValue::try_from(priority).is_ok_and(|v| {
        set_thread_priority_and_policy(
            thread_native_id(),
            ThreadPriority::Crossplatform(v),
            ThreadSchedulePolicy::Realtime(RealtimeThreadSchedulePolicy::Fifo),
        )
        .is_ok()
    })
}

/// Touch `kib` KiB of stack, so the first periods take no page faults on it (as tandemd does).
fn prefault_stack(kib: u32) {
    let mut buf = [0u8; 256 * 1024];
    let n = (kib as usize * 1024).min(buf.len());
    for b in buf.iter_mut().take(n).step_by(4096) {
        *b = 1;
    }
    std::hint::black_box(&buf);
}

/// What every bus thread is told alike.
#[derive(Clone, Copy)]
struct Plan {
    master: NodeId,
    heartbeat_ms: u16,
    /// The instant every bus brings its axes up from, CLOCK_MONOTONIC ns.
    t0: u64,
    cycles: u64,
    priority: Option<u8>,
    prefault_kib: u32,
}

fn bus_thread(name: String, cfgs: Vec<Config>, plan: Plan) -> Result<BusReport, String> {
    let Plan { master, heartbeat_ms, t0, cycles, priority, prefault_kib } = plan;
    if priority.is_some() {
        let _ = nix::sys::prctl::set_timerslack(1);
    }
    prefault_stack(prefault_kib);
    if let Some(p) = priority
        && !set_fifo(p)
    {
        eprintln!("bus_threads: bus {name}: SCHED_FIFO {p} refused; running at normal priority");
    }
    let bus = MemBus::new();
    let period_ns = cfgs[0].daemon.period_ns;
    // The bring-up's periods too: a few seconds at most.
    let room = cycles as usize + (10_000_000_000 / period_ns) as usize;
    let syncs = Rc::new(RefCell::new(Vec::with_capacity(room)));
    let stamped = Stamped { bus: bus.endpoint(), syncs: Rc::clone(&syncs) };
    let mut g = BusGroup::new(stamped, RealClock, cfgs.len(), master, heartbeat_ms);
    for cfg in &cfgs {
        g.add_axis(&cfg.axis_nodes(), |port, clock| {
            let plant = embedded::plant_for(cfg).map_err(|e| RunError::Plant(e.0))?;
            Runner::new(cfg, port, clock, embedded::sim_on(&plant, &bus)?)
        })
        .map_err(|e| format!("bus {name}: {e}"))?;
    }
    if let Err((i, e)) = g.bring_up_at(t0) {
        g.shutdown();
        return Err(format!("bus {name}: bring-up of axis {i}: {e}"));
    }
    for _ in 0..cycles {
        g.run_cycle();
    }
    let h = g.axes()[0].lateness();
    let (p50_us, p99_us, max_us, count) =
        (h.quantile_ns(0.5) / 1000, h.quantile_ns(0.99) / 1000, h.max_ns() / 1000, h.count());
    let timing = g.axes()[0].timing();
    g.stop_and_disable();
    g.shutdown();
    let syncs = syncs.take();
    Ok(BusReport {
        name,
        cycles: count,
        p50_us,
        p99_us,
        max_us,
        syncs,
        next_deadline_ns: timing.next_deadline_ns,
        overruns: timing.overruns,
    })
}

fn quantile(sorted: &[i64], q: f64) -> i64 {
    if sorted.is_empty() {
        return 0;
    }
    sorted[((sorted.len() - 1) as f64 * q).round() as usize]
}

fn main() -> ExitCode {
    let a = match args() {
        Ok(a) => a,
        Err(e) => {
            eprintln!("bus_threads: {e}");
            return ExitCode::FAILURE;
        }
    };
    let robot = match RobotConfig::from_path(&a.config) {
        Ok(r) => r,
        Err(e) => {
            eprintln!("bus_threads: {e}");
            return ExitCode::FAILURE;
        }
    };
    let daemon = robot.daemon().clone();
    let first = &robot.axes[0].config;
    let master = match NodeId::new(daemon.node_id) {
        Ok(n) => n,
        Err(_) => {
            eprintln!("bus_threads: bad daemon.node_id {}", daemon.node_id);
            return ExitCode::FAILURE;
        }
    };
    let priority = first.realtime.priority;
    let prefault_kib = first.realtime.prefault_stack_kib;
    if first.realtime.lock_memory {
        use nix::sys::mman::{MlockAllFlags, mlockall};
        if let Err(e) = mlockall(MlockAllFlags::MCL_CURRENT | MlockAllFlags::MCL_FUTURE) {
            eprintln!("bus_threads: mlockall refused ({e})");
        }
    }
    // As tandemd does with a priority: no deep C-states, no timer slack.
    let _dma = priority.and_then(|_| {
        use std::io::Write;
        let mut f = std::fs::OpenOptions::new().write(true).open("/dev/cpu_dma_latency").ok()?;
        f.write_all(&0i32.to_ne_bytes()).ok()?;
        Some(f)
    });
    let period_ns = daemon.period_ns;
    let cycles = (a.seconds * 1e9 / period_ns as f64) as u64;
    let t0 = monotonic_now_ns() + 200_000_000;
    let plan = Plan { master, heartbeat_ms: daemon.heartbeat_ms, t0, cycles, priority, prefault_kib };
    let mut threads = Vec::new();
    for (b, bus) in robot.buses.iter().enumerate() {
        if !matches!(bus.kind, BusKind::Embedded { .. }) {
            eprintln!("bus_threads: bus {} is not embedded", bus.name);
            return ExitCode::FAILURE;
        }
        let cfgs: Vec<Config> = robot.axes_on(b).map(|i| robot.axes[i].config.clone()).collect();
        let name = bus.name.clone();
        let t = std::thread::Builder::new()
            .name(format!("tandem-bus-{name}"))
            .stack_size(8 << 20)
            .spawn(move || bus_thread(name, cfgs, plan));
        match t {
            Ok(t) => threads.push(t),
            Err(e) => {
                eprintln!("bus_threads: cannot start a bus thread: {e}");
                return ExitCode::FAILURE;
            }
        }
    }
    let mut reports = Vec::new();
    for t in threads {
        match t.join() {
            Ok(Ok(r)) => reports.push(r),
            Ok(Err(e)) => {
                eprintln!("bus_threads: {e}");
                return ExitCode::FAILURE;
            }
            Err(_) => {
                eprintln!("bus_threads: a bus thread panicked");
                return ExitCode::FAILURE;
            }
        }
    }
    println!(
        "bus_threads: {} buses, period {} us, {} s, priority {:?}",
        reports.len(),
        period_ns / 1000,
        a.seconds,
        priority
    );
    for r in &reports {
        println!(
            "timing: bus {}: {} cycles, wake-up lateness p50 {} us, p99 {} us, max {} us; overruns {}",
            r.name, r.cycles, r.p50_us, r.p99_us, r.max_us, r.overruns
        );
    }
    // Deadlines: every bus started at t0 with the same period on one clock.
    let grid: Vec<String> = reports
        .iter()
        .map(|r| {
            let off = r.next_deadline_ns.wrapping_sub(t0);
            format!("{} {} ns off the grid", r.name, off % period_ns)
        })
        .collect();
    println!("deadlines: next deadline of each bus against t0 + k x period: {}", grid.join(", "));
    // Each SYNC belongs to the deadline before it (a wake-up is never a period late here; one
    // that is skips, and that deadline has no SYNC).
    let index = |s: u64| (s.saturating_sub(t0) / period_ns, s.saturating_sub(t0) % period_ns);
    for r in &reports {
        let mut after: Vec<i64> = r.syncs.iter().map(|&s| index(s).1 as i64).collect();
        after.sort_unstable();
        println!(
            "sync: bus {}: {} SYNCs, sent after their deadline p50 {} us, p99 {} us, max {} us",
            r.name,
            r.syncs.len(),
            quantile(&after, 0.5) / 1000,
            quantile(&after, 0.99) / 1000,
            quantile(&after, 1.0) / 1000
        );
    }
    for (i, x) in reports.iter().enumerate() {
        for y in reports.iter().skip(i + 1) {
            let by_k: std::collections::HashMap<u64, u64> = y.syncs.iter().map(|&s| (index(s).0, s)).collect();
            let mut off: Vec<i64> =
                x.syncs.iter().filter_map(|&s| by_k.get(&index(s).0).map(|&t| s as i64 - t as i64)).collect();
            let n = off.len();
            let mut abs: Vec<i64> = off.iter().map(|o| o.abs()).collect();
            off.sort_unstable();
            abs.sort_unstable();
            println!(
                "align: {} - {}: {n} deadlines with a SYNC on both; offset p50 {:.1} us; |offset| p50 {:.1} us, p99 {:.1} us, max {:.1} us",
                x.name,
                y.name,
                quantile(&off, 0.5) as f64 / 1e3,
                quantile(&abs, 0.5) as f64 / 1e3,
                quantile(&abs, 0.99) as f64 / 1e3,
                quantile(&abs, 1.0) as f64 / 1e3
            );
        }
    }
    ExitCode::SUCCESS
}
