//! The stand-ins a replayed [`Runner`](crate::cycle::runner::Runner) runs on: a [`ReplayClock`] that
//! starts where the recording started and jumps to each deadline, and a [`ReplayBus`] that hands
//! back the recorded received frames and refuses the sends the run's bus refused.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};

use tandem_drivers::{BusError, CanBus, Frame, Received};

use crate::cycle::clock::Clock;
use crate::recording::{RecordedFrame, Recording};
use crate::telemetry::SendError;

/// A clock that starts where the recording started and jumps to each deadline, and that the
/// [`ReplayBus`] reads to know which recorded frames have "arrived".
#[derive(Debug, Clone)]
pub struct ReplayClock {
    now_ns: Arc<AtomicU64>,
    /// Run cycles that woke late in the recording: cycle number -> deadlines it skipped, and
    /// the period, so the replay wakes as late (its deadlines, and what depends on them such
    /// as the output's speed, then follow the run's).
    skips: std::collections::HashMap<u64, u64>,
    period_ns: u64,
    pending_skip: u64,
}

impl ReplayClock {
    pub fn new(start_ns: u64) -> Self {
        Self { now_ns: Arc::new(AtomicU64::new(start_ns)), skips: Default::default(), period_ns: 0, pending_skip: 0 }
    }

    /// Wake `skipped_deadlines` periods late in the cycles whose record says so.
    pub fn with_skips(mut self, rec: &Recording, period_ns: u64) -> Self {
        self.period_ns = period_ns;
        self.skips = rec
            .cycles
            .iter()
            .filter_map(|c| Some((c["cycle"].as_u64()?, c.get("skipped_deadlines")?.as_u64()?)))
            .filter(|(_, k)| *k > 0)
            .collect();
        self
    }
}

impl Clock for ReplayClock {
    fn now_ns(&self) -> u64 {
        self.now_ns.load(Ordering::Relaxed)
    }
    fn wait_until(&mut self, t_ns: u64) {
        let late = std::mem::take(&mut self.pending_skip) * self.period_ns;
        self.now_ns.fetch_max(t_ns + late, Ordering::Relaxed);
    }
    fn entering_cycle(&mut self, cycle: u64) {
        self.pending_skip = self.skips.get(&cycle).copied().unwrap_or(0);
    }
    fn is_stepped(&self) -> bool {
        true
    }
}

/// A bus that plays back recorded received frames. `recv` hands out the next recorded rx frame
/// once the clock has reached the time it was handled (plus `slack_ns`: a period less 1 ns for
/// real-time recordings, whose frames were handled some time after the cycle's deadline).
/// `send` accepts everything: what was sent is compared in the record stream.
#[derive(Debug)]
pub struct ReplayBus {
    rx: Vec<RecordedFrame>,
    next: usize,
    /// Sends the recorded run's bus refused, in order: (time, frame, why).
    refused: Vec<(u64, Frame, SendError)>,
    next_refused: usize,
    /// For real-time recordings: rx frame `i` is handed out once this many frames have been
    /// sent (the ones the run had sent before it handled that frame), whatever the time.
    gate: Option<Vec<u64>>,
    /// With `gate`: a frame must also be due by time (stepped recordings).
    gate_and_time: bool,
    /// Frames sent so far (refused ones included), without the daemon's heartbeat (`skip_id`).
    sent: u64,
    skip_id: Option<u32>,
    now_ns: Arc<AtomicU64>,
    slack_ns: u64,
    stop: Arc<AtomicBool>,
    /// The recorded run's `rx_dropped` events: (time, frames the kernel had dropped by then).
    rx_dropped: Vec<(u64, u64)>,
}

impl ReplayBus {
    pub fn new(rx: Vec<RecordedFrame>, clock: &ReplayClock, slack_ns: u64, stop: Arc<AtomicBool>) -> Self {
        Self {
            rx,
            next: 0,
            refused: Vec::new(),
            next_refused: 0,
            gate: None,
            gate_and_time: false,
            sent: 0,
            skip_id: None,
            now_ns: Arc::clone(&clock.now_ns),
            slack_ns,
            stop,
            rx_dropped: Vec::new(),
        }
    }

    /// Report the recorded run's receive-queue drops as its bus did: from each `rx_dropped`
    /// event's time (less the slack) on, [`CanBus::rx_dropped`] answers its total, so the
    /// re-run writes the same events in the same cycles.
    pub fn with_rx_dropped(mut self, drops: Vec<(u64, u64)>) -> Self {
        self.rx_dropped = drops;
        self
    }

    /// Refuse these sends as the recorded run's bus did: the next refused frame, once the
    /// clock has reached its time (less the slack), is answered with its error again.
    pub fn with_refused_sends(mut self, refused: Vec<(u64, Frame, SendError)>) -> Self {
        self.refused = refused;
        self
    }

    /// Hand out received frames in the order the run handled them relative to what it sent,
    /// instead of by time: `gate[i]` frames (not counting `skip_id`, the daemon's heartbeat,
    /// whose phase follows when the thread woke) must have been sent before rx frame `i`. A
    /// real-time run handles a frame after a late wake-up in the cycle it woke in, which the
    /// cycle grid of the replay cannot tell.
    pub fn with_send_order(mut self, gate: Vec<u64>, skip_id: Option<u32>) -> Self {
        self.gate = Some(gate);
        self.skip_id = skip_id;
        self
    }

    /// With [`ReplayBus::with_send_order`]: hand a frame out only once it is due by time too.
    /// A stepped run takes the frames that came after the last window before it sends the
    /// SYNC, and this cycle's TPDOs after, at the same time stamp: only the order of sends and
    /// receives tells them apart.
    pub fn in_time_too(mut self) -> Self {
        self.gate_and_time = true;
        self
    }

    /// Recorded frames not handed out yet.
    pub fn remaining(&self) -> usize {
        self.rx.len() - self.next
    }
}

impl CanBus for ReplayBus {
    fn send(&mut self, frame: &Frame) -> Result<(), BusError> {
        let now = self.now_ns.load(Ordering::Relaxed);
        match self.refused.get(self.next_refused) {
            Some(&(t_ns, f, why)) if f == *frame && t_ns <= now.saturating_add(self.slack_ns) => {
                self.next_refused += 1;
                if self.skip_id != Some(frame.id) {
                    self.sent += 1;
                }
                Err(match why {
                    SendError::TxQueueFull => BusError::TxQueueFull(f),
                    SendError::BusOff => BusError::BusOff,
                    SendError::Other => BusError::Io { iface: "replay".into(), errno: 0 },
                })
            }
            _ => {
                if self.skip_id != Some(frame.id) {
                    self.sent += 1;
                }
                Ok(())
            }
        }
    }

    fn recv(&mut self, _deadline_ns: u64) -> Result<Option<Received>, BusError> {
        if self.stop.load(Ordering::Relaxed) {
            return Ok(None);
        }
        let now = self.now_ns.load(Ordering::Relaxed);
        let in_time = |f: &RecordedFrame| f.t_ns <= now.saturating_add(self.slack_ns);
        let due = |i: usize, f: &RecordedFrame| match &self.gate {
            Some(g) => g.get(i).is_some_and(|&n| n <= self.sent) && (!self.gate_and_time || in_time(f)),
            None => in_time(f),
        };
        match self.rx.get(self.next) {
            Some(f) if due(self.next, f) => {
                self.next += 1;
                Ok(Some(Received { frame: f.frame, timestamp_ns: f.kernel_ts_ns }))
            }
            _ => Ok(None),
        }
    }

    fn rx_dropped(&self) -> u64 {
        let now = self.now_ns.load(Ordering::Relaxed);
        self.rx_dropped
            .iter()
            .take_while(|&&(t, _)| t <= now.saturating_add(self.slack_ns))
            .map(|&(_, n)| n)
            .max()
            .unwrap_or(0)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use crate::telemetry::Direction;

    fn rx(t_ns: u64, id: u16) -> RecordedFrame {
        RecordedFrame { t_ns, direction: Direction::Rx, frame: Frame::new(id, &[1]).unwrap(), kernel_ts_ns: Some(t_ns) }
    }

    #[test]
    fn recorded_receive_drops_are_reported_from_their_time_on() {
        let mut clock = ReplayClock::new(1_000);
        let bus = ReplayBus::new(Vec::new(), &clock, 100, Arc::default()).with_rx_dropped(vec![(1_500, 7), (3_000, 9)]);
        assert_eq!(bus.rx_dropped(), 0);
        clock.wait_until(1_400);
        assert_eq!(bus.rx_dropped(), 7);
        clock.wait_until(2_950);
        assert_eq!(bus.rx_dropped(), 9);
    }

    #[test]
    fn recorded_frames_arrive_when_the_clock_reaches_them() {
        let mut clock = ReplayClock::new(1_000);
        let mut bus = ReplayBus::new(vec![rx(1_000, 0x181), rx(1_500, 0x182)], &clock, 100, Arc::default());
        let got = bus.recv(0).unwrap().unwrap();
        assert_eq!((got.frame.raw_id(), got.timestamp_ns), (0x181, Some(1_000)));
        // 1500 is not due at 1000 + slack 100.
        assert!(bus.recv(0).unwrap().is_none());
        clock.wait_until(1_400);
        assert_eq!(bus.recv(0).unwrap().unwrap().frame.raw_id(), 0x182);
        assert_eq!(bus.remaining(), 0);
    }

    #[test]
    fn with_a_send_order_a_frame_waits_for_the_sends_before_it() {
        let clock = ReplayClock::new(0);
        let hb = Frame::new(0x77F, &[5]).unwrap();
        let mut bus =
            ReplayBus::new(vec![rx(0, 0x181)], &clock, 0, Arc::default()).with_send_order(vec![1], Some(hb.raw_id()));
        assert!(bus.recv(0).unwrap().is_none());
        // The daemon's heartbeat does not count.
        bus.send(&hb).unwrap();
        assert!(bus.recv(0).unwrap().is_none());
        bus.send(&Frame::new(0x080, &[]).unwrap()).unwrap();
        assert!(bus.recv(0).unwrap().is_some());
    }

    #[test]
    fn a_send_the_run_had_refused_is_refused_again_once() {
        let clock = ReplayClock::new(10);
        let f = Frame::new(0x201, &[0, 0, 0, 0]).unwrap();
        let mut bus = ReplayBus::new(Vec::new(), &clock, 0, Arc::default()).with_refused_sends(vec![(
            10,
            f,
            SendError::TxQueueFull,
        )]);
        assert!(matches!(bus.send(&f), Err(BusError::TxQueueFull(g)) if g == f));
        assert!(bus.send(&f).is_ok());
    }

    #[test]
    fn a_stopped_bus_hands_out_nothing() {
        let clock = ReplayClock::new(0);
        let stop = Arc::new(AtomicBool::new(true));
        let mut bus = ReplayBus::new(vec![rx(0, 0x181)], &clock, 0, stop);
        assert!(bus.recv(0).unwrap().is_none());
        assert_eq!(bus.remaining(), 1);
    }
}
