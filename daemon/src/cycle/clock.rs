//! Clocks for the cycle runner: real time (absolute sleeps on CLOCK_MONOTONIC) and stepped
//! (virtual time that advances exactly as far as the runner waits, for deterministic tests),
//! and the cycle's [`Schedule`] of deadlines. Depends on nothing of the daemon.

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

/// The cycle's deadlines, the one source of them: the next one to wake for, the SYNCs sent
/// (a late TPDO answers the one before the last) and the deadlines a late wake-up skipped.
#[derive(Debug, Clone, Copy)]
pub struct Schedule {
    period_ns: u64,
    next_ns: u64,
    /// Lateness of the last wake-up, ns.
    wake_late_ns: u64,
    /// Deadlines the last wake-up skipped (it serves one; the ones after it that had also
    /// passed are not run).
    skipped_this_cycle: u32,
    /// Deadlines skipped by consecutive late wake-ups: the drives got no new RPDO for as long.
    skipped_in_row: u32,
    /// The deadline of the last SYNC sent, and of the one before it.
    sync_ns: u64,
    prev_sync_ns: u64,
}

/// One wake-up, as [`Schedule::woke`] saw it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Wake {
    /// The deadline this wake-up serves.
    pub deadline_ns: u64,
    /// Deadlines skipped (0 for a wake-up less than a period late).
    pub skipped: u64,
}

impl Schedule {
    /// Period `period_ns` (> 0), first deadline `start_ns`.
    pub fn new(period_ns: u64, start_ns: u64) -> Self {
        Self {
            period_ns,
            next_ns: start_ns,
            wake_late_ns: 0,
            skipped_this_cycle: 0,
            skipped_in_row: 0,
            sync_ns: start_ns,
            prev_sync_ns: start_ns,
        }
    }

    pub fn period_ns(&self) -> u64 {
        self.period_ns
    }

    /// The deadline the next wake-up serves.
    pub fn next_ns(&self) -> u64 {
        self.next_ns
    }

    /// Start over with the next deadline at `t_ns`.
    pub fn restart(&mut self, t_ns: u64) {
        self.next_ns = t_ns;
    }

    /// The thread woke at `now_ns` for [`Schedule::next_ns`]. Woke a whole period or more late:
    /// the wake-up serves that deadline, and the ones after it that have passed too are skipped
    /// (never run in a burst), each one counted: the drives saw no SYNC and no RPDO for them.
    pub fn woke(&mut self, now_ns: u64) -> Wake {
        let t = self.next_ns;
        self.wake_late_ns = now_ns.saturating_sub(t);
        let behind = self.wake_late_ns / self.period_ns;
        self.next_ns = t + (behind + 1) * self.period_ns;
        self.skipped_this_cycle = u32::try_from(behind).unwrap_or(u32::MAX);
        self.skipped_in_row = if behind > 0 { self.skipped_in_row.saturating_add(self.skipped_this_cycle) } else { 0 };
        Wake { deadline_ns: t, skipped: behind }
    }

    /// Lateness of the last wake-up, ns.
    pub fn wake_late_ns(&self) -> u64 {
        self.wake_late_ns
    }

    pub fn skipped_this_cycle(&self) -> u32 {
        self.skipped_this_cycle
    }

    pub fn skipped_in_row(&self) -> u32 {
        self.skipped_in_row
    }

    /// A SYNC went out for deadline `t_ns`.
    pub fn synced(&mut self, t_ns: u64) {
        self.prev_sync_ns = self.sync_ns;
        self.sync_ns = t_ns;
    }

    /// When a sample was taken: at the last SYNC if it answered it in its window (`fresh`),
    /// else at the one before (a late sample).
    pub fn sampled_at(&self, fresh: bool) -> u64 {
        if fresh { self.sync_ns } else { self.prev_sync_ns }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_late_wake_up_serves_its_deadline_and_skips_the_ones_that_passed() {
        let mut s = Schedule::new(1000, 5000);
        assert_eq!(s.woke(5000), Wake { deadline_ns: 5000, skipped: 0 });
        assert_eq!(s.next_ns(), 6000);
        assert_eq!(s.woke(6999), Wake { deadline_ns: 6000, skipped: 0 });
        assert_eq!(s.wake_late_ns(), 999);
        // 2.5 periods late: serves 7000, skips 8000 and 9000, wakes next for 10000.
        assert_eq!(s.woke(9500), Wake { deadline_ns: 7000, skipped: 2 });
        assert_eq!((s.next_ns(), s.skipped_this_cycle(), s.skipped_in_row()), (10_000, 2, 2));
        s.woke(11_200);
        assert_eq!(s.skipped_in_row(), 3);
        s.woke(11_000);
        assert_eq!((s.skipped_this_cycle(), s.skipped_in_row()), (0, 0));
    }

    #[test]
    fn a_late_sample_is_dated_by_the_sync_before() {
        let mut s = Schedule::new(1000, 0);
        s.synced(1000);
        s.synced(3000);
        assert_eq!((s.sampled_at(true), s.sampled_at(false)), (3000, 1000));
    }
}
