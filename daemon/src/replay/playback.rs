//! Putting a recording's frames back on a bus with their original timing (`tandem-replay
//! --to-bus`).
//!
//! Frame i is due at `start + (t_i - t_0) / speed`, measured on CLOCK_MONOTONIC from the moment
//! playback starts; the player sleeps to each absolute due time, so a late frame does not shift
//! the ones after it. Error frames are never sent (SocketCAN only receives them); they are
//! counted. A full transmit queue (ENOBUFS, common on vcan when nobody reads) is retried after a
//! short pause; bus-off ends the playback with an error.
//!
//! Replaying the daemon's transmitted frames commands any drive that listens: this is for a bus
//! analyser, a bench or a vcan, never for a bus with powered drives. So a recording with a frame
//! that can move something (an NMT start, an RPDO that enables a drive or commands torque, an
//! SDO write of the controlword or target torque; see [`motion`]) is refused whole, before
//! anything is sent, unless [`Options::allow_motion`] is set (`tandem-replay --allow-motion`).
//! SYNC, heartbeats, SDO reads and the devices' TPDOs need no flag.

use tandem_drivers::cia301::cob;
use tandem_drivers::frame::Frame;
use tandem_drivers::{BusError, CanBus};

use crate::recording::RecordedFrame;
use crate::telemetry::Direction;

/// Which recorded frames to send.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Which {
    Both,
    /// Only what the daemon sent.
    Tx,
    /// Only what the daemon received.
    Rx,
}

impl Which {
    fn takes(self, d: Direction) -> bool {
        match self {
            Self::Both => true,
            Self::Tx => d == Direction::Tx,
            Self::Rx => d == Direction::Rx,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Options {
    /// 1.0 = the recorded timing; 2.0 = twice as fast.
    pub speed: f64,
    pub which: Which,
    /// How long to wait before retrying a frame the queue refused.
    pub retry_pause_ns: u64,
    /// Give up on a frame after this many refusals.
    pub max_retries: u32,
    /// Send frames that can move a drive too (see [`motion`]); without it such a recording is
    /// refused before anything is sent.
    pub allow_motion: bool,
}

impl Default for Options {
    fn default() -> Self {
        Self { speed: 1.0, which: Which::Both, retry_pause_ns: 200_000, max_retries: 5_000, allow_motion: false }
    }
}

/// What `frame` could make a device on the bus do, if that is motion: an NMT start (a node
/// starts acting on its RPDOs), an RPDO1 whose controlword has the enable-operation bits
/// (0x000F) or whose target torque is not 0 (the drives' RPDO1 is controlword + torque), any
/// other RPDO (its mapping is unknown, so it could be either), or an SDO download to the
/// controlword (0x6040) or target torque (0x6071). None for everything else: SYNC, heartbeats,
/// EMCY, TPDOs, SDO reads and other SDO writes, NMT stop, pre-operational and reset.
pub fn motion(frame: &Frame) -> Option<&'static str> {
    let id = frame.standard_id()?;
    let d = frame.payload();
    let node = id & 0x7F;
    match id & !0x7F {
        _ if id == cob::NMT => (d.first() == Some(&0x01)).then_some("NMT start"),
        cob::RPDO1 if node != 0 => match tandem_drivers::cia402::DriveRpdo::decode(d) {
            Ok(r) if r.controlword & 0x000F == 0x000F => Some("RPDO with the enable-operation controlword"),
            Ok(r) if r.target_torque.0 != 0 => Some("RPDO commanding torque"),
            Ok(_) => None,
            Err(_) => Some("RPDO1 of unknown layout"),
        },
        cob::RPDO2 | cob::RPDO3 | cob::RPDO4 if node != 0 => Some("RPDO of unknown mapping"),
        cob::SDO_RX if node != 0 => {
            let download = d.first().is_some_and(|c| c >> 5 == 1);
            let index = (d.len() >= 3).then(|| u16::from_le_bytes([d[1], d[2]]));
            match index {
                Some(0x6040) if download => Some("SDO write of the controlword"),
                Some(0x6071) if download => Some("SDO write of the target torque"),
                _ => None,
            }
        }
        _ => None,
    }
}

/// What happened.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Report {
    pub sent: u64,
    /// Error frames in the recording (not sendable).
    pub skipped_error_frames: u64,
    /// Frames of the other direction (see [`Which`]).
    pub skipped_direction: u64,
    /// Frames the queue refused at least once before they went out.
    pub retried_frames: u64,
    /// Send time minus due time over all sent frames, ns.
    pub late_p50_ns: u64,
    pub late_p99_ns: u64,
    pub late_max_ns: u64,
    /// Recorded span of the sent frames, and the wall time playback took, ns.
    pub recorded_span_ns: u64,
    pub wall_ns: u64,
}

/// The clock the player runs on: real time in the tool, a virtual one in tests.
pub trait Timer {
    fn now_ns(&mut self) -> u64;
    fn sleep_until_ns(&mut self, t_ns: u64);
}

/// CLOCK_MONOTONIC with absolute sleeps.
#[derive(Debug, Clone, Copy, Default)]
pub struct Monotonic;

impl Timer for Monotonic {
    fn now_ns(&mut self) -> u64 {
        tandem_drivers::clock::monotonic_now_ns()
    }
    fn sleep_until_ns(&mut self, t_ns: u64) {
        tandem_drivers::clock::sleep_until_ns(t_ns);
    }
}

/// Send `frames` (in recorded order) on `bus`. `progress(done, total)` is called now and then.
pub fn play<B: CanBus + ?Sized, T: Timer + ?Sized>(
    frames: &[RecordedFrame],
    bus: &mut B,
    timer: &mut T,
    opts: &Options,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<Report, String> {
    if !(opts.speed.is_finite() && opts.speed > 0.0) {
        return Err(format!("speed must be a positive number, not {}", opts.speed));
    }
    let mut report = Report::default();
    let chosen: Vec<&RecordedFrame> = frames
        .iter()
        .filter(|f| {
            if f.frame.is_error() {
                report.skipped_error_frames += 1;
                false
            } else if !opts.which.takes(f.direction) {
                report.skipped_direction += 1;
                false
            } else {
                true
            }
        })
        .collect();
    if !opts.allow_motion
        && let Some((i, f, what)) =
            chosen.iter().enumerate().find_map(|(i, f)| motion(&f.frame).map(|what| (i, f, what)))
    {
        let t0 = chosen.first().map_or(0, |c| c.t_ns);
        return Err(format!(
            "refusing to play: frame {} of {} ({:03X} [{}], {:.6} s into the recording) is an {what}, which \
             would command any drive listening; pass --allow-motion on a bus with no powered drives",
            i + 1,
            chosen.len(),
            f.frame.raw_id() & tandem_drivers::frame::EFF_MASK,
            f.frame.payload().iter().map(|b| format!("{b:02X}")).collect::<Vec<_>>().join(" "),
            f.t_ns.saturating_sub(t0) as f64 * 1e-9
        ));
    }
    let Some(first) = chosen.first() else {
        return Ok(report);
    };
    let t0 = first.t_ns;
    report.recorded_span_ns = chosen.last().map_or(0, |l| l.t_ns.saturating_sub(t0));
    let mut late = Vec::with_capacity(chosen.len());
    let start = timer.now_ns();
    let total = chosen.len();
    let every = (total / 100).max(1);
    for (i, f) in chosen.iter().enumerate() {
        let offset = f.t_ns.saturating_sub(t0) as f64 / opts.speed;
        let due = start.saturating_add(offset as u64);
        // Frames due now or already due go straight out: no sleep call per frame of a burst.
        if timer.now_ns() < due {
            timer.sleep_until_ns(due);
        }
        let mut refusals = 0u32;
        loop {
            match bus.send(&f.frame) {
                Ok(()) => break,
                Err(BusError::TxQueueFull(_)) if refusals < opts.max_retries => {
                    refusals += 1;
                    let now = timer.now_ns();
                    timer.sleep_until_ns(now.saturating_add(opts.retry_pause_ns));
                }
                Err(e) => {
                    return Err(format!(
                        "frame {} of {total} ({:03X}, {:.6} s into the recording): {e}",
                        i + 1,
                        f.frame.raw_id() & tandem_drivers::frame::EFF_MASK,
                        f.t_ns.saturating_sub(t0) as f64 * 1e-9
                    ));
                }
            }
        }
        if refusals > 0 {
            report.retried_frames += 1;
        }
        late.push(timer.now_ns().saturating_sub(due));
        report.sent += 1;
        if i % every == 0 || i + 1 == total {
            progress(i + 1, total);
        }
    }
    report.wall_ns = timer.now_ns().saturating_sub(start);
    late.sort_unstable();
    let pick = |q: f64| late[((late.len() - 1) as f64 * q).round() as usize];
    report.late_p50_ns = pick(0.5);
    report.late_p99_ns = pick(0.99);
    report.late_max_ns = pick(1.0);
    Ok(report)
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use super::*;
    use tandem_drivers::{Frame, MemBus};

    /// A virtual clock: sleeping jumps to the due time; each send costs `send_cost_ns`.
    struct Virtual {
        now: u64,
    }

    impl Timer for Virtual {
        fn now_ns(&mut self) -> u64 {
            self.now
        }
        fn sleep_until_ns(&mut self, t: u64) {
            self.now = self.now.max(t);
        }
    }

    fn rec(t_ns: u64, direction: Direction, id: u16, data: &[u8]) -> RecordedFrame {
        RecordedFrame { t_ns, direction, frame: Frame::new(id, data).unwrap(), kernel_ts_ns: None }
    }

    /// A bus endpoint that notes when each frame went out, by the virtual clock.
    struct Noting<'a> {
        inner: tandem_drivers::MemEndpoint,
        clock: &'a std::cell::Cell<u64>,
        sent_at: Vec<u64>,
        refuse_first: u32,
    }

    impl CanBus for Noting<'_> {
        fn send(&mut self, f: &Frame) -> Result<(), BusError> {
            if self.refuse_first > 0 {
                self.refuse_first -= 1;
                return Err(BusError::TxQueueFull(*f));
            }
            self.sent_at.push(self.clock.get());
            self.inner.send(f)
        }
        fn recv(&mut self, d: u64) -> Result<Option<tandem_drivers::Received>, BusError> {
            self.inner.recv(d)
        }
    }

    struct Shared<'a>(&'a std::cell::Cell<u64>);
    impl Timer for Shared<'_> {
        fn now_ns(&mut self) -> u64 {
            self.0.get()
        }
        fn sleep_until_ns(&mut self, t: u64) {
            self.0.set(self.0.get().max(t));
        }
    }

    #[test]
    fn frames_go_out_in_order_at_their_recorded_offsets_scaled_by_speed() {
        let bus = MemBus::new();
        let mut listener = bus.endpoint();
        let clock = std::cell::Cell::new(1_000);
        let mut out = Noting { inner: bus.endpoint(), clock: &clock, sent_at: Vec::new(), refuse_first: 0 };
        let frames = [
            rec(5_000_000, Direction::Tx, 0x080, &[]),
            rec(5_100_000, Direction::Rx, 0x181, &[1, 2, 3]),
            rec(6_000_000, Direction::Tx, 0x201, &[0; 4]),
        ];
        let opts = Options { speed: 2.0, ..Options::default() };
        let r = play(&frames, &mut out, &mut Shared(&clock), &opts, &mut |_, _| {}).unwrap();
        assert_eq!(r.sent, 3);
        assert_eq!(out.sent_at, vec![1_000, 1_000 + 50_000, 1_000 + 500_000]);
        assert_eq!(r.recorded_span_ns, 1_000_000);
        assert_eq!(r.late_max_ns, 0);
        let got: Vec<Frame> = std::iter::from_fn(|| listener.recv(0).unwrap()).map(|x| x.frame).collect();
        assert_eq!(got, frames.iter().map(|f| f.frame).collect::<Vec<_>>());
    }

    #[test]
    fn one_direction_only_and_error_frames_are_skipped() {
        let bus = MemBus::new();
        let mut listener = bus.endpoint();
        let mut ep = bus.endpoint();
        let err = RecordedFrame {
            t_ns: 10,
            direction: Direction::Rx,
            frame: Frame::from_raw(tandem_drivers::frame::ERR_FLAG | 0x40, &[0; 8]).unwrap(),
            kernel_ts_ns: None,
        };
        let frames = [rec(0, Direction::Tx, 0x080, &[]), err, rec(20, Direction::Rx, 0x181, &[9])];
        let opts = Options { which: Which::Rx, ..Options::default() };
        let r = play(&frames, &mut ep, &mut Virtual { now: 0 }, &opts, &mut |_, _| {}).unwrap();
        assert_eq!((r.sent, r.skipped_direction, r.skipped_error_frames), (1, 1, 1));
        assert_eq!(listener.recv(0).unwrap().unwrap().frame.raw_id(), 0x181);
        assert_eq!(listener.recv(0).unwrap(), None);
    }

    #[test]
    fn a_full_queue_is_retried_and_a_bad_speed_refused() {
        let bus = MemBus::new();
        let clock = std::cell::Cell::new(0);
        let mut out = Noting { inner: bus.endpoint(), clock: &clock, sent_at: Vec::new(), refuse_first: 3 };
        let frames = [rec(0, Direction::Tx, 0x080, &[]), rec(1_000_000, Direction::Tx, 0x080, &[])];
        let opts = Options { retry_pause_ns: 100, ..Options::default() };
        let r = play(&frames, &mut out, &mut Shared(&clock), &opts, &mut |_, _| {}).unwrap();
        assert_eq!((r.sent, r.retried_frames), (2, 1));
        assert_eq!(out.sent_at, vec![300, 1_000_000]);
        assert_eq!(r.late_max_ns, 300);
        let bad = Options { speed: 0.0, ..Options::default() };
        let e = play(&frames, &mut out, &mut Shared(&clock), &bad, &mut |_, _| {}).unwrap_err();
        assert!(e.contains("speed"), "{e}");
    }

    #[test]
    fn bus_off_stops_with_a_line_naming_the_frame() {
        struct Off;
        impl CanBus for Off {
            fn send(&mut self, _: &Frame) -> Result<(), BusError> {
                Err(BusError::BusOff)
            }
            fn recv(&mut self, _: u64) -> Result<Option<tandem_drivers::Received>, BusError> {
                Ok(None)
            }
        }
        let frames = [rec(2_000_000_000, Direction::Tx, 0x201, &[0; 8])];
        let opts = Options { allow_motion: true, ..Options::default() };
        let e = play(&frames, &mut Off, &mut Virtual { now: 0 }, &opts, &mut |_, _| {}).unwrap_err();
        assert!(e.starts_with("frame 1 of 1 (201, 0.000000 s"), "{e}");
        assert!(e.contains("bus-off"), "{e}");
    }

    /// Issue 16, item 7: `--to-bus` played enable controlwords and torque onto whatever bus it
    /// was given. A recording with one such frame is refused before anything goes out, with a
    /// line naming the first; harmless traffic plays without the flag.
    #[test]
    fn frames_that_can_move_a_drive_need_allow_motion() {
        let harmless = [
            rec(0, Direction::Tx, 0x080, &[]),                                   // SYNC
            rec(1, Direction::Tx, 0x77F, &[0x05]),                               // heartbeat
            rec(2, Direction::Tx, 0x601, &[0x40, 0x41, 0x60, 0, 0, 0, 0, 0]),    // SDO read 0x6041
            rec(3, Direction::Tx, 0x601, &[0x2B, 0x17, 0x10, 0, 0x64, 0, 0, 0]), // SDO write 0x1017
            rec(4, Direction::Tx, 0x000, &[0x80, 0x00]),                         // NMT pre-operational
            rec(5, Direction::Tx, 0x201, &[0x06, 0x00, 0x00, 0x00]),             // shutdown, no torque
            rec(6, Direction::Rx, 0x181, &[0x37, 0x02, 1, 2, 3, 4, 5, 6]),       // a drive's TPDO
        ];
        let moving = [
            (rec(0, Direction::Tx, 0x000, &[0x01, 0x00]), "NMT start"),
            (rec(0, Direction::Tx, 0x202, &[0x0F, 0x00, 0x00, 0x00]), "enable-operation controlword"),
            (rec(0, Direction::Tx, 0x201, &[0x07, 0x00, 0x10, 0x00]), "commanding torque"),
            (rec(0, Direction::Tx, 0x302, &[0; 8]), "unknown mapping"),
            (rec(0, Direction::Tx, 0x601, &[0x2B, 0x40, 0x60, 0, 0x0F, 0, 0, 0]), "controlword"),
            (rec(0, Direction::Tx, 0x601, &[0x2B, 0x71, 0x60, 0, 0x10, 0, 0, 0]), "target torque"),
        ];
        let bus = MemBus::new();
        let mut listener = bus.endpoint();
        let mut ep = bus.endpoint();
        let r = play(&harmless, &mut ep, &mut Virtual { now: 0 }, &Options::default(), &mut |_, _| {}).unwrap();
        assert_eq!(r.sent, harmless.len() as u64);
        while listener.recv(0).unwrap().is_some() {}
        for (bad, what) in moving {
            let mut frames = harmless.to_vec();
            frames.insert(3, RecordedFrame { t_ns: 2_500_000_000, ..bad });
            frames.push(RecordedFrame { t_ns: 9, ..bad });
            let e = play(&frames, &mut ep, &mut Virtual { now: 0 }, &Options::default(), &mut |_, _| {}).unwrap_err();
            let id = bad.frame.raw_id();
            assert!(e.starts_with(&format!("refusing to play: frame 4 of 9 ({id:03X} [")), "{e}");
            assert!(e.contains(what) && e.contains("2.500000 s") && e.contains("--allow-motion"), "{e}");
            assert!(!e.contains('\n'), "one line: {e}");
            assert_eq!(listener.recv(0).unwrap(), None, "nothing was sent before the refusal");
            let opts = Options { allow_motion: true, ..Options::default() };
            let r = play(&frames, &mut ep, &mut Virtual { now: 0 }, &opts, &mut |_, _| {}).unwrap();
            assert_eq!(r.sent, 9);
            while listener.recv(0).unwrap().is_some() {}
        }
    }
}
