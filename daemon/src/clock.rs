//! Clocks for the cycle runner: real time (absolute sleeps on CLOCK_MONOTONIC) and stepped
//! (virtual time that advances exactly as far as the runner waits, for deterministic tests).

use tandem_drivers::MemBus;
use tandem_drivers::clock::{monotonic_now_ns, sleep_until_ns};

pub trait Clock {
    /// Current time, ns (CLOCK_MONOTONIC, or virtual).
    fn now_ns(&self) -> u64;
    /// Sleep until the absolute time `t_ns` (returns at once if it has passed).
    fn wait_until(&mut self, t_ns: u64);
    /// True for the stepped clock: timing figures are then not measured.
    fn is_stepped(&self) -> bool;
}

/// The real-time clock.
#[derive(Debug, Default, Clone, Copy)]
pub struct RealClock;

impl Clock for RealClock {
    fn now_ns(&self) -> u64 {
        monotonic_now_ns()
    }
    fn wait_until(&mut self, t_ns: u64) {
        sleep_until_ns(t_ns);
    }
    fn is_stepped(&self) -> bool {
        false
    }
}

/// Virtual time: `wait_until` jumps straight to the deadline.
#[derive(Debug, Default, Clone, Copy)]
pub struct StepClock {
    now_ns: u64,
}

impl StepClock {
    pub fn new() -> Self {
        Self::default()
    }
}

impl Clock for StepClock {
    fn now_ns(&self) -> u64 {
        self.now_ns
    }
    fn wait_until(&mut self, t_ns: u64) {
        self.now_ns = self.now_ns.max(t_ns);
    }
    fn is_stepped(&self) -> bool {
        true
    }
}

/// Stepped time kept by a [`MemBus`] with the bit-rate model on: the runner, the bus and the
/// embedded emulator share one clock, so a wait in `recv` (a frame still on the wire) moves the
/// runner's time as well, as it would on hardware.
#[derive(Debug, Clone)]
pub struct BusClock {
    bus: MemBus,
}

impl BusClock {
    /// The clock of `bus` (whose bit-rate model should be on; without it, time stands still).
    pub fn new(bus: &MemBus) -> Self {
        Self { bus: bus.clone() }
    }
}

impl Clock for BusClock {
    fn now_ns(&self) -> u64 {
        self.bus.now_ns()
    }
    fn wait_until(&mut self, t_ns: u64) {
        self.bus.advance_to(t_ns);
    }
    fn is_stepped(&self) -> bool {
        true
    }
}
