//! The monotonic clock the cycle runs on.
//!
//! Deadlines in tandem are absolute CLOCK_MONOTONIC nanoseconds. Sleeping to an absolute time
//! (rather than for a duration) keeps a periodic loop free of drift: a late wake-up shortens
//! the next sleep instead of shifting every later cycle.

use nix::errno::Errno;
use nix::sys::time::TimeSpec;
use nix::time::{ClockId, ClockNanosleepFlags, clock_gettime, clock_nanosleep};

const NS_PER_S: u64 = 1_000_000_000;

/// CLOCK_MONOTONIC now, in nanoseconds.
pub fn monotonic_now_ns() -> u64 {
    // clock_gettime(CLOCK_MONOTONIC) cannot fail on Linux (the clock id is valid and the
    // buffer is ours); 0 is a harmless fallback that only makes deadlines look far away.
    clock_gettime(ClockId::CLOCK_MONOTONIC).map(timespec_to_ns).unwrap_or(0)
}

pub(crate) fn timespec_to_ns(t: TimeSpec) -> u64 {
    let s = u64::try_from(t.tv_sec()).unwrap_or(0);
    let ns = u64::try_from(t.tv_nsec()).unwrap_or(0);
    s.saturating_mul(NS_PER_S).saturating_add(ns)
}

pub(crate) fn ns_to_timespec(ns: u64) -> TimeSpec {
    let secs = i64::try_from(ns / NS_PER_S).unwrap_or(i64::MAX);
    // < 1e9, fits every nsec type.
    let nanos = (ns % NS_PER_S) as _;
    TimeSpec::new(secs as _, nanos)
}

/// Sleep until CLOCK_MONOTONIC reaches `deadline_ns` (returns at once if it already has).
/// Signals do not cut the sleep short.
pub fn sleep_until_ns(deadline_ns: u64) {
    let request = ns_to_timespec(deadline_ns);
    loop {
        match clock_nanosleep(ClockId::CLOCK_MONOTONIC, ClockNanosleepFlags::TIMER_ABSTIME, &request) {
            Err(Errno::EINTR) => continue,
            // Success, or an error that retrying cannot fix (EINVAL on a bad request).
            _ => return,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn monotonic_and_sleeps_to_an_absolute_time() {
        let a = monotonic_now_ns();
        assert!(a > 0);
        let deadline = a + 2_000_000;
        sleep_until_ns(deadline);
        let b = monotonic_now_ns();
        assert!(b >= deadline, "woke {} ns early", deadline - b);
        sleep_until_ns(0); // in the past: returns at once
        assert_eq!(timespec_to_ns(ns_to_timespec(12_345_678_901)), 12_345_678_901);
    }
}
