//! A control thread that wakes late: every deadline it skips is counted, exactly, in the
//! status, the cycle record and the recording, and a run of skipped deadlines as long as
//! `supervision.stall_limit_ms` stops the axis with its torque off (`control_stalled`), whatever
//! the fault policy. The stall is injected through the clock, on stepped time, so the test
//! asserts exact counts and does not depend on how loaded the machine is.
//!
//! Before this test, a wake-up k periods late skipped k deadlines but counted one overrun, and
//! nothing faulted however long the thread stalled (issue 17, case 2: "37 deadlines skipped
//! without an overrun").

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::cell::Cell;
use std::rc::Rc;

use tandem_daemon::config::Config;
use tandem_daemon::cycle::clock::{Clock, StepClock};
use tandem_daemon::cycle::runner::Runner;
use tandem_daemon::embedded::{self, EmbeddedSim};
use tandem_daemon::recording;
use tandem_daemon::telemetry::{AxisState, CycleRecord, FaultCode, Policy, Record};
use tandem_drivers::cia402::{Controlword, DriveRpdo};
use tandem_drivers::{CanBus, MemBus, MemEndpoint};

const PERIOD_NS: u64 = 1_000_000;

/// Stepped time with a stall to inject: the next wait returns `stall_ns` after its deadline.
#[derive(Clone)]
struct StallClock {
    inner: StepClock,
    stall_ns: Rc<Cell<u64>>,
}

impl Clock for StallClock {
    fn now_ns(&self) -> u64 {
        self.inner.now_ns()
    }
    fn wait_until(&mut self, t_ns: u64) {
        self.inner.wait_until(t_ns);
        let stall = self.stall_ns.take();
        if stall > 0 {
            let now = self.inner.now_ns();
            self.inner.wait_until(now + stall);
        }
    }
    fn is_stepped(&self) -> bool {
        true
    }
}

struct Rig {
    r: Runner<MemEndpoint, StallClock, EmbeddedSim>,
    stall_ns: Rc<Cell<u64>>,
    records: rtrb::Consumer<Record>,
    tap: MemEndpoint,
}

fn config(policy: Policy, extra_supervision: &str) -> Config {
    let text = tandem_daemon::config::EMBEDDED_SIM_TOML
        .replace("policy = \"stop_all\"", &format!("policy = \"{}\"", policy.name()))
        .replace("[supervision]\n", &format!("[supervision]\n{extra_supervision}\n"));
    Config::from_toml("config/sim.toml", &text).unwrap()
}

fn rig(cfg: &Config) -> Rig {
    assert_eq!(cfg.daemon.period_ns, PERIOD_NS);
    let stall_ns = Rc::new(Cell::new(0));
    let clock = StallClock { inner: StepClock::new(), stall_ns: Rc::clone(&stall_ns) };
    let plant = embedded::plant_for(cfg).unwrap();
    let bus = MemBus::new();
    let tap = bus.endpoint_with_capacity(1 << 16);
    let (sink, records) = recording::memory_sink(1 << 16);
    let mut r = embedded::runner_on(cfg, clock, &plant, &bus).unwrap().with_recorder(sink);
    r.bring_up().unwrap();
    let mut rig = Rig { r, stall_ns, records, tap };
    assert!(rig.r.set_target(20f64.to_radians()));
    for _ in 0..300 {
        rig.r.run_cycle();
    }
    rig.drain();
    rig
}

impl Rig {
    /// The cycle records pushed since the last call.
    fn drain(&mut self) -> Vec<CycleRecord> {
        let mut out = Vec::new();
        while let Ok(rec) = self.records.pop() {
            if let Record::Cycle(c) = rec {
                out.push(c);
            }
        }
        while self.tap.recv(0).unwrap().is_some() {}
        out
    }

    /// One cycle that wakes `periods` and a half periods after its deadline.
    fn stalled_cycle(&mut self, periods: u64) {
        self.stall_ns.set(periods * PERIOD_NS + PERIOD_NS / 2);
        self.r.run_cycle();
    }
}

#[test]
fn every_skipped_deadline_is_counted() {
    let cfg = config(Policy::StopAll, "");
    assert_eq!(cfg.supervision.stall_limit_cycles, 3, "the default: missed_cycles_limit periods");
    let mut g = rig(&cfg);
    let before = g.r.timing();
    let mut injected = 0;
    // Stalls shorter than the limit, each followed by cycles on time: counted, not a fault.
    for k in [1u64, 2, 1, 2, 2] {
        g.stalled_cycle(k);
        injected += k;
        let c = g.drain();
        assert_eq!(c.len(), 1);
        assert_eq!(u64::from(c[0].skipped_deadlines), k, "a wake-up {k}.5 periods late skips {k} deadlines");
        for _ in 0..5 {
            g.r.run_cycle();
        }
        let after = g.drain();
        // The next cycle serves the deadline after the skipped ones.
        assert_eq!(after[0].t_ns, c[0].t_ns + (k + 1) * PERIOD_NS);
        assert!(after.iter().all(|c| c.skipped_deadlines == 0));
        assert!(after.windows(2).all(|w| w[1].t_ns == w[0].t_ns + PERIOD_NS));
        assert_eq!(g.r.axis_state(), AxisState::Enabled, "{k} skipped deadlines are below the limit of 3");
    }
    let t = g.r.timing();
    assert_eq!(t.skipped_deadlines - before.skipped_deadlines, injected, "exactly the injected stalls");
    assert_eq!(t.overruns - before.overruns, 5, "one overrun per late wake-up");
    assert_eq!(g.r.last_fault(), None);
}

#[test]
fn a_stall_as_long_as_the_limit_stops_the_axis() {
    for policy in [Policy::StopAll, Policy::Degrade, Policy::Hold] {
        let cfg = config(policy, "");
        let mut g = rig(&cfg);
        g.stalled_cycle(3);
        let c = g.drain();
        assert_eq!(c[0].skipped_deadlines, 3);
        assert_eq!(g.r.axis_state(), AxisState::Faulted, "{policy:?}: a stall of 3 periods (the limit)");
        assert_eq!(g.r.last_fault(), Some((0, FaultCode::ControlStalled)), "{policy:?}");
        // From this cycle on, every drive gets Disable voltage with zero torque.
        assert_eq!(c[0].drives[0].torque_cmd_nm, 0.0);
        for _ in 0..20 {
            g.r.run_cycle();
        }
        let mut rpdos = 0;
        while let Some(rx) = g.tap.recv(0).unwrap() {
            if let Some(node) = [1u8, 2].into_iter().find(|n| rx.frame.id == 0x200 + u32::from(*n)) {
                let p =
                    DriveRpdo::decode(rx.frame.payload()).unwrap_or_else(|e| panic!("node {node}: not an RPDO: {e:?}"));
                assert_eq!(p.controlword, Controlword::DISABLE_VOLTAGE.0, "{policy:?}");
                assert_eq!(p.target_torque.0, 0, "{policy:?}");
                rpdos += 1;
            }
        }
        assert!(rpdos >= 40, "{rpdos} RPDOs after the fault");
    }
}

#[test]
fn late_cycles_in_a_row_add_up_and_an_on_time_cycle_resets_the_run() {
    // Two late wake-ups of 2 skipped deadlines each, with an on-time cycle between: no fault.
    let cfg = config(Policy::StopAll, "");
    let mut g = rig(&cfg);
    g.stalled_cycle(2);
    g.r.run_cycle();
    g.stalled_cycle(2);
    g.r.run_cycle();
    assert_eq!(g.r.axis_state(), AxisState::Enabled);
    // The same two back to back: 4 deadlines without an on-time cycle, above the limit.
    g.stalled_cycle(2);
    assert_eq!(g.r.axis_state(), AxisState::Enabled, "2 of 3");
    g.stalled_cycle(2);
    assert_eq!(g.r.last_fault(), Some((0, FaultCode::ControlStalled)));
    assert_eq!(g.r.timing().skipped_deadlines, 8);
}

#[test]
fn the_stall_limit_is_configured_in_milliseconds() {
    // 10 ms at a 1 ms period: a stall of 9 periods is counted only, one of 10 faults.
    let cfg = config(Policy::StopAll, "stall_limit_ms = 10");
    assert_eq!(cfg.supervision.stall_limit_cycles, 10);
    let mut g = rig(&cfg);
    g.stalled_cycle(9);
    assert_eq!(g.r.axis_state(), AxisState::Enabled);
    g.r.run_cycle();
    g.stalled_cycle(10);
    assert_eq!(g.r.last_fault(), Some((0, FaultCode::ControlStalled)));
    for bad in ["stall_limit_ms = 0", "stall_limit_ms = -1", "stall_limit_ms = nan"] {
        let text =
            tandem_daemon::config::EMBEDDED_SIM_TOML.replace("[supervision]\n", &format!("[supervision]\n{bad}\n"));
        let e = Config::from_toml("config/sim.toml", &text).unwrap_err().to_string();
        assert!(e.contains("supervision.stall_limit_ms") && e.lines().count() == 1, "{bad}: {e}");
    }
}

/// Replay wakes where the recorded run woke: a stepped recording with stalls (skipped
/// deadlines in its cycle records) verifies byte for byte, times included, so the decisions
/// that depend on the deadlines (the output's speed for `overspeed`) are taken again alike.
#[test]
fn a_recording_with_skipped_deadlines_replays_byte_for_byte() {
    use tandem_daemon::recording::RecorderConfig;
    use tandem_daemon::{recording, replay};
    let cfg = config(Policy::StopAll, "");
    let path = std::env::temp_dir().join(format!("tandem-stall-replay-{}.mcap", std::process::id()));
    let (mut sink, rec) = recording::start(RecorderConfig::new(&path), &[("config_toml", &cfg.text)]).unwrap();
    sink.set_lossless(true);
    let stall_ns = Rc::new(Cell::new(0));
    let clock = StallClock { inner: StepClock::new(), stall_ns: Rc::clone(&stall_ns) };
    let mut r = embedded::runner(&cfg, clock, Some(3)).unwrap().with_recorder(sink);
    r.bring_up().unwrap();
    assert!(r.set_target(60f64.to_radians()));
    for k in 0..600u64 {
        if k % 37 == 5 {
            // Whole periods: a stepped record carries no wake-up lateness (0 under stepped time),
            // only the deadlines skipped.
            stall_ns.set((1 + k % 2) * PERIOD_NS);
        }
        r.run_cycle();
    }
    assert!(r.timing().skipped_deadlines > 20, "{:?}", r.timing());
    assert_eq!(r.last_fault(), None);
    r.stop_and_disable();
    r.shutdown();
    drop(r);
    rec.finish().unwrap();
    let file = recording::read(&path).unwrap();
    let skipped: u64 = file.cycles.iter().filter_map(|c| c.get("skipped_deadlines").and_then(|v| v.as_u64())).sum();
    assert!(skipped > 20);
    let report = replay::verify(&file, None, &mut |_, _| {}).unwrap();
    eprintln!("{skipped} skipped deadlines in the recording; {report}");
    assert!(report.passed(), "{report}");
    std::fs::remove_file(&path).ok();
}

/// While the control thread stalls, frames pile up in its receive queue; what the queue cannot
/// hold is lost before the daemon reads it. The bus's count of those (SO_RXQ_OVFL on SocketCAN,
/// the endpoint's on the in-memory bus) reaches the status exactly and the recording as an
/// `rx_dropped` event at the cycle it was seen, and replay reproduces that event. Before this,
/// nothing counted such frames: the vcan tier's loaded VM lost TPDOs and an error frame that
/// way, and neither the status nor the recording said so (issue 17).
#[test]
fn frames_the_bus_dropped_before_the_daemon_read_them_are_counted_and_recorded() {
    use tandem_daemon::recording::RecorderConfig;
    use tandem_daemon::{recording, replay};
    use tandem_drivers::bus::DEFAULT_QUEUE_FRAMES;
    use tandem_drivers::cia301::{self, NmtState};
    use tandem_drivers::units::NodeId;
    let cfg = config(Policy::StopAll, "");
    let path = std::env::temp_dir().join(format!("tandem-rx-dropped-{}.mcap", std::process::id()));
    let (mut sink, rec) = recording::start(RecorderConfig::new(&path), &[("config_toml", &cfg.text)]).unwrap();
    sink.set_lossless(true);
    let plant = embedded::plant_for(&cfg).unwrap();
    let bus = MemBus::new();
    let mut noise = bus.endpoint();
    let clock = StallClock { inner: StepClock::new(), stall_ns: Rc::default() };
    let mut r = embedded::runner_on(&cfg, clock, &plant, &bus).unwrap().with_recorder(sink);
    r.bring_up().unwrap();
    assert!(r.set_target(10f64.to_radians()));
    for _ in 0..50 {
        r.run_cycle();
    }
    assert_eq!(r.rx_losses(), (0, 0));
    // Between two cycles (the thread is away), a burst the daemon's queue cannot hold: node 1's
    // heartbeat, a frame the daemon takes, 3000 times.
    let burst = 3000;
    let hb = cia301::encode_heartbeat(NodeId::new(1).unwrap(), NmtState::Operational);
    for _ in 0..burst {
        noise.send(&hb).unwrap();
    }
    let lost = (burst - DEFAULT_QUEUE_FRAMES) as u64;
    for _ in 0..20 {
        r.run_cycle();
    }
    assert_eq!(r.rx_losses(), (lost, 0), "the queue held {DEFAULT_QUEUE_FRAMES} of the {burst}");
    assert_eq!(r.axis_state(), AxisState::Enabled, "lost heartbeats are counted, not a fault");
    r.stop_and_disable();
    r.shutdown();
    drop(r);
    rec.finish().unwrap();
    let file = recording::read(&path).unwrap();
    let events: Vec<_> = file.events.iter().filter(|e| e["kind"] == "rx_dropped").collect();
    assert_eq!(events.len(), 1, "one event, when the count grew: {events:?}");
    assert_eq!(events[0]["value"].as_f64(), Some(lost as f64));
    let msg = events[0]["message"].as_str().unwrap();
    assert!(msg.contains(&lost.to_string()) && !msg.contains('\n'), "{msg}");
    let report = replay::verify(&file, None, &mut |_, _| {}).unwrap();
    assert!(report.passed(), "{report}");
    std::fs::remove_file(&path).ok();
}
