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
    /// The runner is about to wait for the deadline of run cycle `cycle` (the number its cycle
    /// record will carry). Only replay's clock uses it, to wake where the recorded run woke.
    fn entering_cycle(&mut self, _cycle: u64) {}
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

/// Simulated time, for the embedded emulator (`daemon.clock = "simulated"`): virtual time
/// that advances to each deadline, as [`StepClock`] does, but paced so that it never runs ahead
/// of the wall clock. When the host stalls (a loaded or virtual machine), the emulated plant
/// waits with the control thread instead of coasting on the last torque, so no deadline is
/// ever skipped and nothing the axis does depends on the machine's load; the simulation only
/// runs slower than real time for a while. A lag of up to [`SimClock::CATCH_UP_NS`] is made
/// up by running without sleeping; beyond that the pace restarts from now (no long burst).
#[derive(Debug, Default, Clone, Copy)]
pub struct SimClock {
    now_ns: u64,
    /// Wall time (CLOCK_MONOTONIC) at virtual time 0; set at the first wait.
    origin_ns: Option<u64>,
    /// Wall-clock time the simulation has fallen behind in all, ns.
    behind_ns: u64,
}

impl SimClock {
    /// The most the simulation catches up on by running flat out after a stall.
    pub const CATCH_UP_NS: u64 = 20_000_000;

    /// Starts at the current CLOCK_MONOTONIC time, so the simulated times in a recording sit
    /// on the same scale as what other threads stamp with the real clock (the API's request
    /// log); a recording mixing a 0-based simulated clock with monotonic times rotated its
    /// segment as soon as the machine had been up for `rotate_s`.
    pub fn new() -> Self {
        Self { now_ns: monotonic_now_ns(), ..Self::default() }
    }

    /// Wall-clock time the simulation has fallen behind real time since it started, ns.
    pub fn behind_ns(&self) -> u64 {
        self.behind_ns
    }
}

impl Clock for SimClock {
    fn now_ns(&self) -> u64 {
        self.now_ns
    }
    fn wait_until(&mut self, t_ns: u64) {
        if t_ns <= self.now_ns {
            return;
        }
        let origin = *self.origin_ns.get_or_insert_with(|| monotonic_now_ns().saturating_sub(self.now_ns));
        let wall_target = origin.saturating_add(t_ns);
        sleep_until_ns(wall_target);
        let late = monotonic_now_ns().saturating_sub(wall_target);
        if late > Self::CATCH_UP_NS {
            self.origin_ns = Some(origin + late);
            self.behind_ns += late;
        }
        self.now_ns = t_ns;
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
