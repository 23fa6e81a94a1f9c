//! The control thread never allocates once running: a counting global allocator watches
//! 100,000 steady-state cycles on the embedded emulator, with moves, mode changes, a fault, a
//! reset, recording and status publishing all active.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

use tandem_daemon::clock::StepClock;
use tandem_daemon::config::Config;
use tandem_daemon::embedded;
use tandem_daemon::recorder::{self, RecorderConfig};
use tandem_daemon::telemetry::{AxisState, Command, Mode, StatusSnapshot};
use tandem_drivers::MemBus;
use tandem_sim::faults::{Fault, FaultKind};

struct Counting;

thread_local! {
    static ARMED: Cell<bool> = const { Cell::new(false) };
    // Per thread, so tests running in parallel do not count each other's allocations.
    static ALLOCS: Cell<u64> = const { Cell::new(0) };
}

fn count() {
    if ARMED.with(Cell::get) {
        ALLOCS.with(|n| n.set(n.get() + 1));
    }
}

// SAFETY: forwards every call to the system allocator unchanged; it only counts.
#[allow(unsafe_code)]
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        count();
        // SAFETY: same contract as the caller's.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: same contract as the caller's.
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        count();
        // SAFETY: same contract as the caller's.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

fn armed<T>(f: impl FnOnce() -> T) -> (T, u64) {
    let before = ALLOCS.with(Cell::get);
    ARMED.with(|a| a.set(true));
    let out = f();
    ARMED.with(|a| a.set(false));
    (out, ALLOCS.with(Cell::get) - before)
}

#[test]
fn the_counter_counts() {
    let (v, a) = armed(|| vec![1u8; 64]);
    assert_eq!(v.len(), 64);
    assert_eq!(a, 1);
}

#[test]
fn no_allocation_in_100k_cycles_with_moves_modes_a_fault_and_a_reset() {
    let text = tandem_daemon::config::EMBEDDED_SIM_TOML.replace("policy = \"stop_all\"", "policy = \"degrade\"");
    let cfg = Config::from_toml("config/sim.toml", &text).unwrap();
    let plant = embedded::plant_for(&cfg).unwrap();
    let bus = MemBus::new();
    let path = std::env::temp_dir().join(format!("tandem-alloc-{}.mcap", std::process::id()));
    let (sink, rec) = recorder::start(RecorderConfig::new(&path), &[]).unwrap();
    let (st_in, mut st_out) = triple_buffer::triple_buffer(&StatusSnapshot::default());
    let (mut tx, rx) = rtrb::RingBuffer::new(64);
    let mut r = embedded::runner_on(&cfg, StepClock::new(), &plant, &bus)
        .unwrap()
        .with_recorder(sink)
        .with_status(st_in)
        .with_commands(rx);
    r.bring_up().unwrap();
    // Warm-up outside the count: first move and its settling.
    tx.push(Command::move_to(30f64.to_radians())).unwrap();
    for _ in 0..2000 {
        r.run_cycle();
    }
    let mut total = 0;
    let mut n = 0u64;
    let targets = [20.0f64, 60.0, 35.0, 80.0, 10.0];
    for (k, t) in targets.iter().enumerate() {
        tx.push(Command::move_to(t.to_radians())).unwrap();
        if k == 2 {
            tx.push(Command::SetMode(Mode::Preload)).unwrap();
        }
        if k == 3 {
            tx.push(Command::SetMode(Mode::PreloadBias)).unwrap();
        }
        let ((), a) = armed(|| {
            for _ in 0..10_000 {
                r.run_cycle();
            }
        });
        total += a;
        n += 10_000;
    }
    // A fault (degrade), then a reset and more moves.
    let ((), a) = armed(|| r.sim_mut().inject(Fault::node(2, FaultKind::Drop { fraction: 1.0 })));
    total += a;
    let ((), a) = armed(|| {
        for _ in 0..10_000 {
            r.run_cycle();
        }
    });
    total += a;
    n += 10_000;
    assert_eq!(r.axis_state(), AxisState::Degraded);
    r.sim_mut().clear_faults();
    tx.push(Command::FaultReset).unwrap();
    let ((), a) = armed(|| {
        for _ in 0..10_000 {
            r.run_cycle();
        }
    });
    total += a;
    n += 10_000;
    assert_eq!(r.axis_state(), AxisState::Enabled, "reset worked");
    for t in [45.0f64, 15.0] {
        tx.push(Command::move_to(t.to_radians())).unwrap();
        let ((), a) = armed(|| {
            for _ in 0..15_000 {
                r.run_cycle();
            }
        });
        total += a;
        n += 15_000;
    }
    let _ = st_out.read();
    assert!(n >= 100_000);
    assert_eq!(total, 0, "{total} allocations in {n} control cycles");
    r.shutdown();
    drop(r);
    rec.finish().unwrap();
    std::fs::remove_file(&path).ok();
}

#[test]
fn no_allocation_on_the_timed_bus_with_moves_and_frames_waiting_for_the_wire() {
    // 2 drives at 800 us on a 1 Mbit/s bus: 84 % of the frame budget, so frames queue behind
    // each other and behind the heartbeats; the bit-rate model's queues must not grow.
    let text = tandem_daemon::config::EMBEDDED_SIM_TOML
        .replace("period_us = 1000", "period_us = 800")
        .replace("receive_window_us = 600", "receive_window_us = 610");
    let cfg = Config::from_toml("config/sim.toml", &text).unwrap();
    let plant = embedded::plant_for(&cfg).unwrap();
    let bus = MemBus::new().with_bit_rate(1_000_000);
    let (st_in, mut st_out) = triple_buffer::triple_buffer(&StatusSnapshot::default());
    let mut r =
        embedded::runner_on(&cfg, tandem_daemon::clock::BusClock::new(&bus), &plant, &bus).unwrap().with_status(st_in);
    r.bring_up().unwrap();
    r.set_target(30f64.to_radians());
    for _ in 0..2000 {
        r.run_cycle();
    }
    let mut total = 0;
    for t in [40.0f64, 20.0, 35.0, 25.0, 30.0] {
        r.set_target(t.to_radians());
        let ((), a) = armed(|| {
            for _ in 0..4_000 {
                r.run_cycle();
            }
        });
        total += a;
    }
    assert_eq!(r.axis_state(), AxisState::Enabled);
    assert_eq!(st_out.read().missed_frames_total, 0);
    assert_eq!(total, 0, "{total} allocations in 20,000 cycles on the timed bus");
}
