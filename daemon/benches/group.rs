//! Cost of one period of a bus's control thread with 1, 4 and 8 axes of 2 drives each on one
//! embedded bus (`cycle::group::BusGroup`), the emulator's share measured apart.
//!
//!     cargo bench -p tandem-daemon --bench group
//!     cargo bench -p tandem-daemon --bench group -- --rounds 60 --batch 2000
//!
//! Every axis is config/sim.toml's tandem joint (node ids moved so that the axes share the bus),
//! with its own emulated plant on the group's in-memory bus, in stepped time; after bring-up
//! each axis moves between 30° and 40° every 3 s. The emulator's `poll` (the plants' physics
//! and the devices answering frames) runs inside the runners' cycle, and costs far more than
//! the daemon: each emulator is wrapped in a `CoSim` that times its `poll` with `Instant`, and
//! the daemon's share is the period's time less that. The loads are measured side by side:
//! every round runs a batch of periods of each load in turn (and of one axis's `Runner` on its
//! own, outside any group, as `benches/cycle.rs` does), so a noisy neighbour hits all alike;
//! the figures are medians over the rounds of the per-period cost of each batch.
//!
//! The bus is the untimed in-memory one, where every frame arrives at once: 8 axes of 2 drives
//! (8 × 555 + 120 = 4560 bits per cycle in the worst case) would not fit one 1 Mbit/s bus at
//! 1 kHz, but this measures the control thread's work per period, not the wire (for the wire,
//! `benches/bus_limit.rs -- --group`).

use std::cell::Cell;
use std::process::ExitCode;
use std::rc::Rc;
use std::time::Instant;

use tandem_daemon::config::{Config, EMBEDDED_SIM_TOML};
use tandem_daemon::cycle::clock::StepClock;
use tandem_daemon::cycle::group::BusGroup;
use tandem_daemon::cycle::{CoSim, Runner};
use tandem_daemon::embedded::{self, EmbeddedSim};
use tandem_daemon::telemetry::AxisState;
use tandem_drivers::units::NodeId;
use tandem_drivers::{BusError, CanBus, Frame, MemBus, MemEndpoint, Received};

/// The embedded emulator, with the time spent in its `poll` added to a shared counter.
struct TimedSim {
    sim: EmbeddedSim,
    spent_ns: Rc<Cell<u64>>,
}

impl CoSim for TimedSim {
    fn poll(&mut self, now_ns: u64) {
        let t = Instant::now();
        self.sim.poll(now_ns);
        self.spent_ns.set(self.spent_ns.get() + t.elapsed().as_nanos() as u64);
    }
}

/// The group's end of the in-memory bus, counting its calls (each takes the hub's lock; a send
/// copies the frame into every other endpoint's queue): what a SocketCAN bus would make system
/// calls. Counted, not timed: two `Instant::now()` per call would cost as much as the call.
struct TimedBus {
    bus: MemEndpoint,
    calls: Rc<Cell<u64>>,
}

impl TimedBus {
    fn time<T>(&mut self, f: impl FnOnce(&mut MemEndpoint) -> T) -> T {
        self.calls.set(self.calls.get() + 1);
        f(&mut self.bus)
    }
}

impl CanBus for TimedBus {
    fn send(&mut self, frame: &Frame) -> Result<(), BusError> {
        self.time(|b| b.send(frame))
    }
    fn recv(&mut self, deadline_ns: u64) -> Result<Option<Received>, BusError> {
        self.time(|b| b.recv(deadline_ns))
    }
    fn rx_dropped(&self) -> u64 {
        self.bus.rx_dropped()
    }
}

/// config/sim.toml as axis `k` of a bus: drives at nodes 2k+1 and 2k+2, the encoder at 64+k.
fn axis_config(k: u8) -> Config {
    let text = EMBEDDED_SIM_TOML
        .replace("name = \"joint1\"", &format!("name = \"axis{k}\""))
        .replace("node_id = 10\n", &format!("node_id = {}\n", 64 + k))
        .replace("node_id = 1\n", &format!("node_id = {}\n", 2 * k + 1))
        .replace("node_id = 2\n", &format!("node_id = {}\n", 2 * k + 2));
    match Config::from_toml("config/sim.toml", &text) {
        Ok(c) => c,
        Err(e) => panic!("axis {k}: {e}"),
    }
}

type Group = BusGroup<TimedBus, StepClock, TimedSim>;

/// One load of the bench: `n` axes in one group, or one runner on its own.
enum Load {
    Group(Box<Group>),
    Alone(Box<Runner<TimedBus, StepClock, TimedSim>>),
}

/// Where a load's time is counted.
#[derive(Clone, Default)]
struct Meters {
    emulator_ns: Rc<Cell<u64>>,
    bus_calls: Rc<Cell<u64>>,
}

impl Meters {
    fn bus(&self, bus: &MemBus) -> TimedBus {
        TimedBus { bus: bus.endpoint(), calls: Rc::clone(&self.bus_calls) }
    }
}

struct Case {
    name: String,
    axes: usize,
    load: Load,
    meters: Meters,
    /// Periods run so far, for the moves.
    k: u64,
    /// Per-period cost of each batch, ns: whole, emulator, daemon (the rest).
    whole: Vec<f64>,
    emulator: Vec<f64>,
    daemon: Vec<f64>,
    bus_calls: f64,
}

fn group_of(n: usize, m: &Meters) -> Result<Group, String> {
    let cfgs: Vec<Config> = (0..n as u8).map(axis_config).collect();
    let master = NodeId::new(cfgs[0].daemon.node_id).map_err(|e| format!("{e:?}"))?;
    let bus = MemBus::new();
    let mut g = BusGroup::new(m.bus(&bus), StepClock::new(), n, master, cfgs[0].daemon.heartbeat_ms);
    for cfg in &cfgs {
        g.add_axis(&cfg.axis_nodes(), |port, clock| {
            let plant = embedded::plant_for(cfg).map_err(|e| tandem_daemon::cycle::RunError::Plant(e.0))?;
            let sim = TimedSim { sim: embedded::sim_on(&plant, &bus)?, spent_ns: Rc::clone(&m.emulator_ns) };
            Runner::new(cfg, port, clock, sim)
        })
        .map_err(|e| e.to_string())?;
    }
    g.bring_up().map_err(|(i, e)| format!("bring-up of axis {i}: {e}"))?;
    Ok(g)
}

fn alone(m: &Meters) -> Result<Runner<TimedBus, StepClock, TimedSim>, String> {
    let cfg = axis_config(0);
    let plant = embedded::plant_for(&cfg).map_err(|e| e.0)?;
    let bus = MemBus::new();
    let sim = TimedSim {
        sim: embedded::sim_on(&plant, &bus).map_err(|e| e.to_string())?,
        spent_ns: Rc::clone(&m.emulator_ns),
    };
    let mut r = Runner::new(&cfg, m.bus(&bus), StepClock::new(), sim).map_err(|e| e.to_string())?;
    r.bring_up().map_err(|e| e.to_string())?;
    Ok(r)
}

impl Case {
    fn new(name: String, axes: usize, load: Load, meters: Meters) -> Self {
        Self {
            name,
            axes,
            load,
            meters,
            k: 0,
            whole: Vec::new(),
            emulator: Vec::new(),
            daemon: Vec::new(),
            bus_calls: 0.0,
        }
    }

    /// A move every 3000 periods, on every axis.
    fn move_if_due(&mut self) {
        if !self.k.is_multiple_of(3000) {
            return;
        }
        let deg = if (self.k / 3000).is_multiple_of(2) { 30.0f64 } else { 40.0 };
        match &mut self.load {
            Load::Group(g) => {
                for i in 0..g.axes().len() {
                    g.axis_mut(i).set_target(deg.to_radians());
                }
            }
            Load::Alone(r) => {
                r.set_target(deg.to_radians());
            }
        }
    }

    fn step(&mut self) {
        match &mut self.load {
            Load::Group(g) => g.run_cycle(),
            Load::Alone(r) => r.run_cycle(),
        }
    }

    fn batch(&mut self, periods: u64) {
        // Moves are set outside the timed part (a command from the API does the same work).
        let mut spent_moves = 0u64;
        let m = self.meters.clone();
        let (emu0, calls0) = (m.emulator_ns.get(), m.bus_calls.get());
        let t0 = Instant::now();
        for _ in 0..periods {
            if self.k.is_multiple_of(3000) {
                let t = Instant::now();
                self.move_if_due();
                spent_moves += t.elapsed().as_nanos() as u64;
            }
            self.step();
            self.k += 1;
        }
        let whole = (t0.elapsed().as_nanos() as u64).saturating_sub(spent_moves) as f64 / periods as f64;
        let emu = (m.emulator_ns.get() - emu0) as f64 / periods as f64;
        self.bus_calls = (m.bus_calls.get() - calls0) as f64 / periods as f64;
        self.whole.push(whole);
        self.emulator.push(emu);
        self.daemon.push(whole - emu);
    }

    fn all_enabled(&self) -> bool {
        match &self.load {
            Load::Group(g) => g.axes().iter().all(|r| r.axis_state() == AxisState::Enabled),
            Load::Alone(r) => r.axis_state() == AxisState::Enabled,
        }
    }
}

fn median(v: &[f64]) -> f64 {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    if s.is_empty() { f64::NAN } else { s[s.len() / 2] }
}

fn args() -> Result<(usize, u64), String> {
    let (mut rounds, mut batch) = (40usize, 1000u64);
    let mut it = std::env::args().skip(1);
    while let Some(a) = it.next() {
        match a.as_str() {
            "--rounds" => rounds = it.next().and_then(|v| v.parse().ok()).ok_or("--rounds needs a number")?,
            "--batch" => batch = it.next().and_then(|v| v.parse().ok()).ok_or("--batch needs a number")?,
            "--bench" => {}
            "--help" | "-h" => {
                return Err("usage: group [--rounds R (default 40)] [--batch PERIODS (default 1000)]".into());
            }
            other => return Err(format!("unknown argument {other} (try --help)")),
        }
    }
    if rounds == 0 || batch == 0 {
        return Err("--rounds and --batch must be positive".into());
    }
    Ok((rounds, batch))
}

/// What one `Instant::now()` costs here, ns (each timed call takes two).
fn instant_cost_ns() -> f64 {
    let n = 1_000_000u32;
    let t = Instant::now();
    for _ in 0..n {
        std::hint::black_box(Instant::now());
    }
    t.elapsed().as_nanos() as f64 / f64::from(n)
}

fn main() -> ExitCode {
    let (rounds, batch) = match args() {
        Ok(a) => a,
        Err(e) => {
            eprintln!("group: {e}");
            return ExitCode::FAILURE;
        }
    };
    let mut cases = Vec::new();
    let m = Meters::default();
    match alone(&m) {
        Ok(r) => cases.push(Case::new("1 axis, its Runner alone (no group)".into(), 1, Load::Alone(Box::new(r)), m)),
        Err(e) => {
            eprintln!("group: one runner: {e}");
            return ExitCode::FAILURE;
        }
    }
    for n in [1usize, 4, 8] {
        let m = Meters::default();
        match group_of(n, &m) {
            Ok(g) => cases.push(Case::new(format!("{n} axes in one group"), n, Load::Group(Box::new(g)), m)),
            Err(e) => {
                eprintln!("group: {n} axes: {e}");
                return ExitCode::FAILURE;
            }
        }
    }
    // Warm-up: one batch each, not counted.
    for c in &mut cases {
        c.batch(batch);
        c.whole.clear();
        c.emulator.clear();
        c.daemon.clear();
    }
    for _ in 0..rounds {
        for c in &mut cases {
            c.batch(batch);
        }
    }
    for c in &cases {
        if !c.all_enabled() {
            eprintln!("group: {}: an axis is no longer enabled", c.name);
            return ExitCode::FAILURE;
        }
    }
    println!(
        "group: {rounds} rounds of {batch} periods of each load, interleaved; medians over the rounds, per period; one Instant::now() costs {:.0} ns",
        instant_cost_ns()
    );
    println!(
        "| load | drives | whole period | emulator | daemon (whole - emulator) | daemon per axis | daemon ÷ 1-axis group's | per axis ÷ 1-axis group's | daemon's bus calls per period |"
    );
    println!("|---|---|---|---|---|---|---|---|---|");
    let one =
        cases.iter().find(|c| c.axes == 1 && matches!(c.load, Load::Group(_))).map_or(f64::NAN, |c| median(&c.daemon));
    for c in &cases {
        let (w, e, d) = (median(&c.whole), median(&c.emulator), median(&c.daemon));
        let n = c.axes as f64;
        println!(
            "| {} | {} | {:.2} µs | {:.2} µs | **{:.2} µs** | {:.2} µs | {:.2} | {:.2} | {:.0} |",
            c.name,
            2 * c.axes,
            w / 1e3,
            e / 1e3,
            d / 1e3,
            d / n / 1e3,
            d / one,
            d / n / one,
            c.bus_calls
        );
    }
    ExitCode::SUCCESS
}
