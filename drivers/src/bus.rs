//! The CAN bus trait and the in-memory backend.
//!
//! Everything above this module talks to a bus only through [`CanBus`]: send one frame, or wait
//! for one until a deadline. The SocketCAN backend (`socketcan_bus`) and the in-memory hub here
//! are the two adapters; the plant emulator, the daemon and the tests use either unchanged. The
//! in-memory hub can also model the wire's time (bit rate, worst-case bit stuffing, arbitration
//! by identifier), to find how fast a cycle a real bus allows.

use std::collections::VecDeque;
use std::sync::{Arc, Mutex, MutexGuard};

use thiserror::Error;

use crate::frame::Frame;
use crate::ifname::IfName;

/// A frame taken off the bus.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Received {
    pub frame: Frame,
    /// Kernel receive time (CLOCK_REALTIME, ns) where the backend gives one.
    pub timestamp_ns: Option<u64>,
}

/// What can go wrong on a bus. Each maps to one supervision reaction in the daemon.
///
/// `Copy` and free of heap data: the control thread gets one from every failed send or receive,
/// and it must not allocate. The text (the interface, the OS's words for the errno) is made
/// only when something formats it, on the recorder or log side.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Error)]
pub enum BusError {
    /// The transmit queue is full (SocketCAN ENOBUFS); the frame was not sent.
    #[error("transmit queue full (ENOBUFS); frame {0:?} dropped")]
    TxQueueFull(Frame),
    /// The controller is bus-off, or the interface is down (ENETDOWN).
    #[error("bus-off or interface down")]
    BusOff,
    /// The interface does not exist.
    #[error("CAN interface '{0}' does not exist")]
    NoSuchInterface(IfName),
    /// The kernel has no SocketCAN (AF_CAN not supported).
    #[error(
        "this kernel has no SocketCAN support (AF_CAN: address family not supported); load the can and can-raw modules or use the embedded emulator"
    )]
    NoKernelSupport,
    /// Any other OS error, by errno; its text is the OS's, looked up when displayed.
    #[error("CAN I/O error on '{iface}': {} (errno {errno})", std::io::Error::from_raw_os_error(*.errno))]
    Io { iface: IfName, errno: i32 },
}

/// Send frames and receive them with a deadline.
///
/// `recv` returns `Ok(None)` when the deadline passes without a frame. Deadlines are absolute
/// CLOCK_MONOTONIC nanoseconds for real backends. The in-memory bus never blocks (its peers are
/// stepped by the same thread): without its bit-rate model any deadline means "what is queued
/// now"; with it, the deadline is in the bus's own time, which the wait moves on.
pub trait CanBus {
    fn send(&mut self, frame: &Frame) -> Result<(), BusError>;
    fn recv(&mut self, deadline_ns: u64) -> Result<Option<Received>, BusError>;
    /// Frames this endpoint lost because its receive queue was full, since it was opened. A
    /// backend that cannot lose frames, or cannot tell, answers 0. SocketCAN: the kernel's
    /// SO_RXQ_OVFL count, which the kernel stamps on each frame when it queues it, so drops
    /// become known with the first frame read that was queued after them (on a live bus, the
    /// next SYNC answer).
    fn rx_dropped(&self) -> u64 {
        0
    }
    /// A frame already queued that came before the SYNC of the current cycle, without waiting
    /// (the runner takes these first: a TPDO among them answers the previous SYNC, so it is
    /// late). An endpoint that is the bus's only reader sees nothing but such frames before it
    /// sends its SYNC: `recv(0)`. A share of a bus several axes use, where another axis may
    /// have sent this cycle's SYNC already, holds back what came after it.
    fn recv_queued(&mut self) -> Result<Option<Received>, BusError> {
        self.recv(0)
    }
}

impl<B: CanBus + ?Sized> CanBus for Box<B> {
    fn send(&mut self, frame: &Frame) -> Result<(), BusError> {
        (**self).send(frame)
    }
    fn recv(&mut self, deadline_ns: u64) -> Result<Option<Received>, BusError> {
        (**self).recv(deadline_ns)
    }
    fn rx_dropped(&self) -> u64 {
        (**self).rx_dropped()
    }
    fn recv_queued(&mut self) -> Result<Option<Received>, BusError> {
        (**self).recv_queued()
    }
}

/// An acceptance filter with SocketCAN semantics: a frame passes when
/// `frame.id & mask == id & mask`. A list of filters is OR'ed; an empty list passes everything.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct IdFilter {
    pub id: u32,
    pub mask: u32,
}

impl IdFilter {
    pub fn exact(id: u16) -> Self {
        Self { id: u32::from(id), mask: crate::frame::SFF_MASK | crate::frame::EFF_FLAG | crate::frame::RTR_FLAG }
    }
    pub fn matches(&self, frame: &Frame) -> bool {
        frame.id & self.mask == self.id & self.mask
    }
}

/// Default receive queue depth of one in-memory endpoint, in frames.
pub const DEFAULT_QUEUE_FRAMES: usize = 1024;

/// Frames the bit-rate model holds waiting for the wire, from all endpoints together (a
/// controller's transmit buffers plus the kernel's queue). A send beyond this fails with
/// [`BusError::TxQueueFull`], as ENOBUFS does on SocketCAN.
pub const TX_QUEUE_FRAMES: usize = 256;

/// A frame in an endpoint's receive queue, with the bus time it arrived (timed bus only).
#[derive(Debug, Clone, Copy)]
struct Delivered {
    frame: Frame,
    at_ns: Option<u64>,
}

/// The order an endpoint's own frames go out in, on a timed bus.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum TxOrder {
    /// One CAN controller behind one queue, as a SocketCAN interface is (its qdisc is a FIFO
    /// and most drivers keep one frame in the controller): the endpoint's oldest frame is the
    /// only one it offers to arbitration. The default.
    #[default]
    Fifo,
    /// Every waiting frame takes part in arbitration: several nodes behind one endpoint (the
    /// embedded emulator's devices), or a controller with priority-ordered mailboxes.
    ById,
}

#[derive(Debug)]
struct Port {
    rx: VecDeque<Delivered>,
    capacity: usize,
    filters: Vec<IdFilter>,
    dropped: u64,
    open: bool,
    tx_order: TxOrder,
}

impl Port {
    fn accepts(&self, frame: &Frame) -> bool {
        self.open && (self.filters.is_empty() || self.filters.iter().any(|f| f.matches(frame)))
    }

    fn deliver(&mut self, frame: Frame, at_ns: Option<u64>) {
        if self.rx.len() >= self.capacity {
            self.dropped += 1;
        } else {
            self.rx.push_back(Delivered { frame, at_ns });
        }
    }
}

/// One frame's passage over a timed [`MemBus`], in bus time (ns).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Transmission {
    pub frame: Frame,
    /// When the sender handed it to the bus.
    pub queued_ns: u64,
    /// When it won arbitration and its start-of-frame bit went out.
    pub start_ns: u64,
    /// When its last bit (intermission included) ended; receivers see it from then on.
    pub end_ns: u64,
}

#[derive(Debug, Clone, Copy)]
struct Pending {
    frame: Frame,
    from: usize,
    queued_ns: u64,
    /// Send order, to break ties between equal identifiers.
    seq: u64,
    tx_order: TxOrder,
}

/// The bit-rate model: one wire, one frame at a time, arbitration by identifier.
#[derive(Debug)]
struct Wire {
    bit_rate: u32,
    now_ns: u64,
    /// The wire is free from this time on (end of the last frame, intermission included).
    idle_at_ns: u64,
    pending: Vec<Pending>,
    /// The frame that won arbitration and is on the wire, with its start and end times.
    on_wire: Option<(Pending, u64, u64)>,
    seq: u64,
    busy_ns: u64,
    log: Option<Vec<Transmission>>,
}

/// The arbitration field as the wire sees it: a lower value wins. An 11-bit identifier is
/// compared with its 29-bit extended form's top bits, and a base frame beats an extended one
/// with the same top bits (its IDE bit is dominant), as does a data frame a remote one.
fn arbitration_key(frame: &Frame) -> u64 {
    let rtr = u64::from(frame.is_remote());
    if frame.is_extended() {
        let id = u64::from(frame.raw_id());
        // base id (11 bits), SRR (recessive), IDE (recessive), id extension (18), RTR.
        ((id >> 18) << 21) | (1 << 20) | (1 << 19) | ((id & 0x3FFFF) << 1) | rtr
    } else {
        // base id, RTR, IDE (dominant); aligned with the extended layout above.
        (u64::from(frame.raw_id()) << 21) | (rtr << 20)
    }
}

impl Wire {
    fn new(bit_rate: u32) -> Self {
        Self {
            bit_rate,
            now_ns: 0,
            idle_at_ns: 0,
            pending: Vec::with_capacity(TX_QUEUE_FRAMES),
            on_wire: None,
            seq: 0,
            busy_ns: 0,
            log: None,
        }
    }

    /// Time on the wire: worst-case stuffed bit length (intermission included) over the rate.
    fn duration_ns(&self, frame: &Frame) -> u64 {
        frame_duration_ns(frame, self.bit_rate)
    }

    /// The frame that would win arbitration next, and when it would start.
    fn next_start(&self) -> Option<(usize, u64)> {
        let first_ready = self.pending.iter().map(|p| p.queued_ns).min()?;
        let start = self.idle_at_ns.max(first_ready);
        let winner = self
            .pending
            .iter()
            .enumerate()
            .filter(|(_, p)| p.queued_ns <= start && self.offered(p))
            .min_by_key(|(_, p)| (arbitration_key(&p.frame), p.seq))
            .map(|(i, _)| i)?;
        Some((winner, start))
    }

    /// Whether the sender offers `p` to arbitration now (a FIFO sender only its oldest frame).
    fn offered(&self, p: &Pending) -> bool {
        p.tx_order == TxOrder::ById || !self.pending.iter().any(|q| q.from == p.from && q.seq < p.seq)
    }

    /// End time of the next frame to complete, without committing to anything.
    fn next_end(&self) -> Option<u64> {
        if let Some((_, _, end)) = self.on_wire {
            return Some(end);
        }
        self.next_start().map(|(i, start)| start + self.duration_ns(&self.pending[i].frame))
    }
}

/// Time a frame takes on a wire of `bit_rate` bit/s, ns: its worst-case stuffed length
/// ([`Frame::bit_length`], the 3-bit intermission included) over the bit rate, rounded to the
/// nearest ns.
pub fn frame_duration_ns(frame: &Frame, bit_rate: u32) -> u64 {
    let rate = u64::from(bit_rate.max(1));
    (u64::from(frame.bit_length(true)) * 1_000_000_000 + rate / 2) / rate
}

#[derive(Debug, Default)]
struct Hub {
    ports: Vec<Port>,
    /// Fault injection: every send is refused as if the transmit queue were full.
    tx_full: bool,
    /// Fault injection: the bus is off; sends and receives fail.
    bus_off: bool,
    /// Every frame delivered to the bus, in order, when logging is on (tests only).
    log: Option<Vec<Frame>>,
    frames: u64,
    /// The bit-rate model, when on.
    wire: Option<Wire>,
    /// The transmit order new endpoints start with.
    tx_order: TxOrder,
}

impl Hub {
    /// Run the wire up to bus time `t_ns`: frames whose last bit ends by then reach their
    /// receivers. Arbitration for a start instant is settled only once time has moved past it,
    /// so every frame sent at that instant takes part.
    fn advance_to(&mut self, t_ns: u64) {
        let Some(wire) = self.wire.as_mut() else { return };
        loop {
            if wire.on_wire.is_none()
                && let Some((i, start)) = wire.next_start()
                && start < t_ns
            {
                let p = wire.pending.swap_remove(i);
                let end = start + wire.duration_ns(&p.frame);
                wire.on_wire = Some((p, start, end));
            }
            match wire.on_wire {
                Some((p, start, end)) if end <= t_ns => {
                    wire.on_wire = None;
                    wire.idle_at_ns = end;
                    wire.busy_ns += end - start;
                    if let Some(log) = wire.log.as_mut() {
                        log.push(Transmission { frame: p.frame, queued_ns: p.queued_ns, start_ns: start, end_ns: end });
                    }
                    for (i, port) in self.ports.iter_mut().enumerate() {
                        if i != p.from && port.accepts(&p.frame) {
                            port.deliver(p.frame, Some(end));
                        }
                    }
                }
                _ => break,
            }
        }
        wire.now_ns = wire.now_ns.max(t_ns);
    }

    /// Whether a frame queued at or before `t_ns` is still to reach port `me`.
    fn undelivered_for(&self, me: usize, t_ns: u64) -> bool {
        let Some(wire) = self.wire.as_ref() else { return false };
        let port = &self.ports[me];
        let waiting = |p: &Pending| p.from != me && p.queued_ns <= t_ns && port.accepts(&p.frame);
        wire.on_wire.as_ref().is_some_and(|(p, _, _)| waiting(p)) || wire.pending.iter().any(waiting)
    }
}

/// An in-process CAN bus: every frame sent by one endpoint is queued at every other open
/// endpoint whose filters accept it. Queues are bounded and allocated up front; a full queue
/// drops the frame and counts it, as a receive overflow on a real controller would.
///
/// By default a frame arrives the moment it is sent and time plays no part. With a bit rate
/// ([`MemBus::with_bit_rate`]) the bus keeps its own clock (ns, advanced by
/// [`MemBus::advance_to`] and by receivers waiting in [`CanBus::recv`]): each frame occupies the
/// wire for its worst-case stuffed length over the bit rate, frames sent while the wire is
/// busy wait, the lowest identifier among the waiting ones wins arbitration when it frees, a
/// frame on the wire is never pre-empted, and receivers see a frame only from its end-of-frame
/// time on.
#[derive(Debug, Clone, Default)]
pub struct MemBus {
    hub: Arc<Mutex<Hub>>,
}

/// One node's connection to a [`MemBus`].
#[derive(Debug)]
pub struct MemEndpoint {
    hub: Arc<Mutex<Hub>>,
    port: usize,
}

fn lock(hub: &Mutex<Hub>) -> MutexGuard<'_, Hub> {
    // A panic while holding the lock leaves only queues of plain frames behind, which stay
    // consistent, so a poisoned lock is safe to keep using.
    hub.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
}

impl MemBus {
    pub fn new() -> Self {
        Self::default()
    }

    /// Keep a copy of every frame sent on the bus (for tests that audit the traffic); on a
    /// timed bus, also every [`Transmission`] with its times.
    pub fn with_log(self) -> Self {
        let mut hub = lock(&self.hub);
        hub.log = Some(Vec::new());
        if let Some(w) = hub.wire.as_mut() {
            w.log = Some(Vec::new());
        }
        drop(hub);
        self
    }

    /// Turn on the bit-rate model at `bit_rate` bit/s (0 leaves it off). Bus time starts at 0.
    pub fn with_bit_rate(self, bit_rate: u32) -> Self {
        let mut hub = lock(&self.hub);
        hub.wire = (bit_rate > 0).then(|| {
            let mut w = Wire::new(bit_rate);
            if hub.log.is_some() {
                w.log = Some(Vec::new());
            }
            w
        });
        drop(hub);
        self
    }

    /// The transmit order of the endpoints made from now on (default [`TxOrder::Fifo`]).
    pub fn with_tx_order(self, order: TxOrder) -> Self {
        lock(&self.hub).tx_order = order;
        self
    }

    /// The model's bit rate, bit/s, if it is on.
    pub fn bit_rate(&self) -> Option<u32> {
        lock(&self.hub).wire.as_ref().map(|w| w.bit_rate)
    }

    /// Bus time, ns (always 0 with the model off).
    pub fn now_ns(&self) -> u64 {
        lock(&self.hub).wire.as_ref().map_or(0, |w| w.now_ns)
    }

    /// Let bus time run to `t_ns` (no-op if it is already later, or the model is off): the
    /// frames that finish by then reach their receivers.
    pub fn advance_to(&self, t_ns: u64) {
        lock(&self.hub).advance_to(t_ns);
    }

    /// Total time frames have occupied the wire, ns (the bus load is this over bus time).
    pub fn busy_ns(&self) -> u64 {
        lock(&self.hub).wire.as_ref().map_or(0, |w| w.busy_ns)
    }

    /// A new endpoint with the default queue depth.
    pub fn endpoint(&self) -> MemEndpoint {
        self.endpoint_with_capacity(DEFAULT_QUEUE_FRAMES)
    }

    pub fn endpoint_with_capacity(&self, capacity: usize) -> MemEndpoint {
        let mut hub = lock(&self.hub);
        let tx_order = hub.tx_order;
        hub.ports.push(Port {
            rx: VecDeque::with_capacity(capacity),
            capacity,
            filters: Vec::new(),
            dropped: 0,
            open: true,
            tx_order,
        });
        MemEndpoint { hub: self.hub.clone(), port: hub.ports.len() - 1 }
    }

    /// Take the log of frames sent so far (empty unless [`MemBus::with_log`]).
    pub fn take_log(&self) -> Vec<Frame> {
        lock(&self.hub).log.as_mut().map(std::mem::take).unwrap_or_default()
    }

    /// Take the frames that have completed on the wire so far, in the order they went out
    /// (empty unless the bus is timed and [`MemBus::with_log`]).
    pub fn take_transmissions(&self) -> Vec<Transmission> {
        lock(&self.hub).wire.as_mut().and_then(|w| w.log.as_mut()).map(std::mem::take).unwrap_or_default()
    }

    /// Frames sent on the bus since it was made.
    pub fn frames_sent(&self) -> u64 {
        lock(&self.hub).frames
    }
}

impl MemEndpoint {
    /// Receive only frames matching one of `filters` (SocketCAN CAN_RAW_FILTER semantics).
    pub fn set_filters(&mut self, filters: &[IdFilter]) {
        let mut hub = lock(&self.hub);
        hub.ports[self.port].filters = filters.to_vec();
    }

    /// Frames dropped because this endpoint's queue was full.
    pub fn dropped(&self) -> u64 {
        lock(&self.hub).ports[self.port].dropped
    }

    /// Frames waiting in this endpoint's queue.
    pub fn pending(&self) -> usize {
        lock(&self.hub).ports[self.port].rx.len()
    }

    /// Fault injection: make every send on this bus fail with [`BusError::TxQueueFull`].
    pub fn set_tx_queue_full(&mut self, full: bool) {
        lock(&self.hub).tx_full = full;
    }

    /// Fault injection: put the whole bus off (sends and receives fail with
    /// [`BusError::BusOff`]); `false` recovers it.
    pub fn set_bus_off(&mut self, off: bool) {
        lock(&self.hub).bus_off = off;
    }

    /// The order this endpoint's own frames go out in on a timed bus (default: the bus's,
    /// [`MemBus::with_tx_order`]).
    pub fn set_tx_order(&mut self, order: TxOrder) {
        lock(&self.hub).ports[self.port].tx_order = order;
    }

    /// Whether the bus runs the bit-rate model.
    pub fn is_timed(&self) -> bool {
        lock(&self.hub).wire.is_some()
    }

    /// Bus time, ns (0 with the model off).
    pub fn now_ns(&self) -> u64 {
        lock(&self.hub).wire.as_ref().map_or(0, |w| w.now_ns)
    }

    /// Take the next frame that has arrived, if any (on a timed bus: whose end-of-frame time
    /// has passed).
    pub fn try_recv(&mut self) -> Option<Frame> {
        lock(&self.hub).ports[self.port].rx.pop_front().map(|d| d.frame)
    }

    /// The next frame for this endpoint among those sent on the bus at or before `t_ns`,
    /// letting bus time run to its end-of-frame time; `None` once every such frame has
    /// arrived. A device that is always listening catches up this way: on a timed bus it sees
    /// each frame at the time it would have. With the model off, the same as
    /// [`MemEndpoint::try_recv`].
    pub fn recv_sent_by(&mut self, t_ns: u64) -> Option<Received> {
        let mut hub = lock(&self.hub);
        loop {
            if let Some(d) = hub.ports[self.port].rx.pop_front() {
                return Some(Received { frame: d.frame, timestamp_ns: d.at_ns });
            }
            if !hub.undelivered_for(self.port, t_ns) {
                return None;
            }
            let next = hub.wire.as_ref().and_then(Wire::next_end)?;
            hub.advance_to(next);
        }
    }
}

impl Drop for MemEndpoint {
    fn drop(&mut self) {
        let mut hub = lock(&self.hub);
        let port = &mut hub.ports[self.port];
        port.open = false;
        port.rx.clear();
    }
}

impl CanBus for MemEndpoint {
    fn send(&mut self, frame: &Frame) -> Result<(), BusError> {
        let mut hub = lock(&self.hub);
        if hub.bus_off {
            return Err(BusError::BusOff);
        }
        if hub.tx_full {
            return Err(BusError::TxQueueFull(*frame));
        }
        let from = self.port;
        let tx_order = hub.ports[from].tx_order;
        if let Some(wire) = hub.wire.as_mut() {
            if wire.pending.len() >= TX_QUEUE_FRAMES {
                return Err(BusError::TxQueueFull(*frame));
            }
            wire.seq += 1;
            let p = Pending { frame: *frame, from, queued_ns: wire.now_ns, seq: wire.seq, tx_order };
            wire.pending.push(p);
        }
        hub.frames += 1;
        if let Some(log) = hub.log.as_mut() {
            log.push(*frame);
        }
        if hub.wire.is_some() {
            return Ok(());
        }
        for (i, port) in hub.ports.iter_mut().enumerate() {
            if i != from && port.accepts(frame) {
                port.deliver(*frame, None);
            }
        }
        Ok(())
    }

    /// With the model off, what is queued now (the deadline plays no part). On a timed bus,
    /// waits in bus time: the next frame to arrive by `deadline_ns`, with its end-of-frame time
    /// as the timestamp; if none does, bus time moves on to the deadline.
    fn recv(&mut self, deadline_ns: u64) -> Result<Option<Received>, BusError> {
        let mut hub = lock(&self.hub);
        if hub.bus_off {
            return Err(BusError::BusOff);
        }
        loop {
            if let Some(d) = hub.ports[self.port].rx.pop_front() {
                return Ok(Some(Received { frame: d.frame, timestamp_ns: d.at_ns }));
            }
            let Some(wire) = hub.wire.as_ref() else { return Ok(None) };
            match wire.next_end() {
                Some(end) if end <= deadline_ns => hub.advance_to(end),
                _ => {
                    hub.advance_to(deadline_ns);
                    return Ok(hub.ports[self.port]
                        .rx
                        .pop_front()
                        .map(|d| Received { frame: d.frame, timestamp_ns: d.at_ns }));
                }
            }
        }
    }

    fn rx_dropped(&self) -> u64 {
        self.dropped()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_reach_every_other_endpoint_through_filters() {
        let bus = MemBus::new().with_log();
        let mut a = bus.endpoint();
        let mut b = bus.endpoint();
        let mut c = bus.endpoint();
        c.set_filters(&[IdFilter::exact(0x181)]);
        a.send(&Frame::new(0x181, &[1]).unwrap()).unwrap();
        a.send(&Frame::new(0x182, &[2]).unwrap()).unwrap();
        assert_eq!(b.try_recv().unwrap().raw_id(), 0x181);
        assert_eq!(b.try_recv().unwrap().raw_id(), 0x182);
        assert_eq!(c.try_recv().unwrap().raw_id(), 0x181);
        assert!(c.try_recv().is_none());
        assert!(a.recv(0).unwrap().is_none(), "no loopback to the sender");
        assert_eq!(bus.take_log().len(), 2);
    }

    #[test]
    fn a_full_queue_drops_and_counts() {
        let bus = MemBus::new();
        let mut a = bus.endpoint();
        let b = bus.endpoint_with_capacity(2);
        for _ in 0..5 {
            a.send(&Frame::new(0x80, &[]).unwrap()).unwrap();
        }
        assert_eq!(b.pending(), 2);
        assert_eq!(b.dropped(), 3);
    }

    fn f(id: u16, len: usize) -> Frame {
        Frame::new(id, &[0x55; 8][..len]).unwrap()
    }

    #[test]
    fn frame_times_are_the_worst_case_stuffed_length_over_the_bit_rate() {
        // can-protocols.md §5.1: 55 + 10 N bit-times for an 11-bit frame, intermission included.
        for (rate, bit_ns) in [(1_000_000u32, 1_000u64), (500_000, 2_000)] {
            for (len, bits) in [(0usize, 55u64), (8, 135)] {
                let bus = MemBus::new().with_bit_rate(rate);
                let mut a = bus.endpoint();
                let mut b = bus.endpoint();
                a.send(&f(0x181, len)).unwrap();
                let end = bits * bit_ns;
                assert_eq!(frame_duration_ns(&f(0x181, len), rate), end);
                assert_eq!(b.recv(end - 1).unwrap(), None, "{len} B at {rate}: not before its last bit");
                assert_eq!(bus.now_ns(), end - 1, "waiting moves bus time to the deadline");
                let rx = b.recv(u64::MAX).unwrap().unwrap();
                assert_eq!((rx.frame, rx.timestamp_ns), (f(0x181, len), Some(end)));
                assert_eq!(bus.now_ns(), end, "a receiver wakes at the end of the frame");
            }
        }
    }

    #[test]
    fn the_lowest_id_wins_arbitration_and_a_frame_on_the_wire_is_not_preempted() {
        let bus = MemBus::new().with_bit_rate(1_000_000).with_log();
        let mut a = bus.endpoint();
        let mut c = bus.endpoint();
        let mut d = bus.endpoint();
        let mut rx = bus.endpoint();
        // Sent at the same instant from three nodes: arbitration orders them by identifier.
        a.send(&f(0x300, 8)).unwrap();
        c.send(&f(0x100, 8)).unwrap();
        d.send(&f(0x200, 4)).unwrap();
        // 1 us later the 0x100 frame is on the wire; a higher-priority frame now waits for it.
        bus.advance_to(1_000);
        c.send(&f(0x080, 0)).unwrap();
        let mut got = Vec::new();
        while let Some(r) = rx.recv(u64::MAX).unwrap() {
            got.push((r.frame.raw_id(), r.timestamp_ns.unwrap()));
            if got.len() == 4 {
                break;
            }
        }
        // 0x100 (135 us), then SYNC 0x080 (55), then 0x200 (95), then 0x300 (135).
        assert_eq!(got, vec![(0x100, 135_000), (0x080, 190_000), (0x200, 285_000), (0x300, 420_000)]);
        let log = bus.take_transmissions();
        assert_eq!(log.len(), 4);
        assert_eq!((log[1].queued_ns, log[1].start_ns), (1_000, 135_000), "the SYNC waited for the wire");
        assert_eq!(bus.busy_ns(), 420_000);
    }

    #[test]
    fn a_fifo_node_offers_only_its_oldest_frame_and_a_by_id_one_all_of_them() {
        for (order, want) in [(TxOrder::Fifo, [0x180, 0x300, 0x200]), (TxOrder::ById, [0x180, 0x200, 0x300])] {
            let bus = MemBus::new().with_bit_rate(1_000_000);
            let mut a = bus.endpoint();
            a.set_tx_order(order);
            let mut b = bus.endpoint();
            let mut rx = bus.endpoint();
            a.send(&f(0x300, 8)).unwrap();
            a.send(&f(0x200, 8)).unwrap();
            b.send(&f(0x180, 8)).unwrap();
            let got: Vec<u32> = (0..3).map(|_| rx.recv(u64::MAX).unwrap().unwrap().frame.raw_id()).collect();
            assert_eq!(got, want, "{order:?}");
        }
    }

    #[test]
    fn extended_and_remote_frames_lose_to_a_base_data_frame_with_the_same_top_bits() {
        let base = Frame::new(0x123, &[]).unwrap();
        let remote = Frame::from_raw(0x123 | crate::frame::RTR_FLAG, &[]).unwrap();
        let ext = Frame::from_raw((0x123 << 18) | crate::frame::EFF_FLAG, &[]).unwrap();
        let lower_ext = Frame::from_raw((0x122 << 18) | 0x3FFFF | crate::frame::EFF_FLAG, &[]).unwrap();
        assert!(arbitration_key(&base) < arbitration_key(&remote));
        assert!(arbitration_key(&remote) < arbitration_key(&ext));
        assert!(arbitration_key(&lower_ext) < arbitration_key(&base));
    }

    #[test]
    fn back_to_back_frames_run_at_the_theoretical_frame_rate() {
        // 7407 8-byte frames/s at 1 Mbit/s and 3704 at 500 kbit/s (can-protocols.md §5.1).
        for (rate, fps) in [(1_000_000u32, 7407u64), (500_000, 3704)] {
            let bus = MemBus::new().with_bit_rate(rate);
            let mut a = bus.endpoint();
            let mut b = bus.endpoint_with_capacity(8192);
            let n = 200u64;
            for k in 0..n {
                a.send(&f(0x181 + (k % 4) as u16, 8)).unwrap();
            }
            let mut last = 0;
            for _ in 0..n {
                last = b.recv(u64::MAX).unwrap().unwrap().timestamp_ns.unwrap();
            }
            assert_eq!(last, n * 135 * 1_000_000_000 / u64::from(rate));
            assert_eq!((1_000_000_000 * n + last / 2) / last, fps, "frames/s, rounded as the table is");
            assert_eq!(bus.busy_ns(), last, "no idle time between frames");
        }
    }

    #[test]
    fn a_frame_queued_while_the_wire_is_busy_waits_and_an_idle_wire_starts_at_once() {
        let bus = MemBus::new().with_bit_rate(500_000).with_log();
        let mut a = bus.endpoint();
        let mut b = bus.endpoint();
        bus.advance_to(1_000_000);
        a.send(&f(0x181, 8)).unwrap(); // 270 us
        bus.advance_to(1_100_000);
        assert!(b.try_recv().is_none(), "still on the wire");
        a.send(&f(0x181, 8)).unwrap();
        bus.advance_to(2_000_000);
        let log = bus.take_transmissions();
        assert_eq!((log[0].start_ns, log[0].end_ns), (1_000_000, 1_270_000));
        assert_eq!((log[1].queued_ns, log[1].start_ns, log[1].end_ns), (1_100_000, 1_270_000, 1_540_000));
        assert_eq!(b.pending(), 2);
    }

    #[test]
    fn a_listening_device_catches_up_on_what_was_sent_by_a_time() {
        let bus = MemBus::new().with_bit_rate(1_000_000);
        let mut master = bus.endpoint();
        let mut dev = bus.endpoint();
        master.send(&f(0x080, 0)).unwrap(); // SYNC at 0: 55 us
        master.send(&f(0x77F, 1)).unwrap(); // heartbeat at 0: 65 us, after the SYNC
        let sync = dev.recv_sent_by(0).unwrap();
        assert_eq!((sync.frame.raw_id(), sync.timestamp_ns), (0x080, Some(55_000)));
        assert_eq!(bus.now_ns(), 55_000, "bus time stops where the device saw the SYNC");
        dev.send(&f(0x181, 8)).unwrap(); // the reply wins over the waiting heartbeat
        let hb = dev.recv_sent_by(0).unwrap();
        assert_eq!((hb.frame.raw_id(), hb.timestamp_ns), (0x77F, Some(55_000 + 135_000 + 65_000)));
        assert!(dev.recv_sent_by(0).is_none());
        let reply = master.recv(0).unwrap().unwrap();
        assert_eq!((reply.frame.raw_id(), reply.timestamp_ns), (0x181, Some(190_000)));
    }

    #[test]
    fn a_full_transmit_queue_refuses_the_send() {
        let bus = MemBus::new().with_bit_rate(1_000_000);
        let mut a = bus.endpoint();
        for _ in 0..TX_QUEUE_FRAMES {
            a.send(&f(0x181, 8)).unwrap();
        }
        assert!(matches!(a.send(&f(0x181, 8)), Err(BusError::TxQueueFull(_))));
        assert_eq!(bus.frames_sent(), TX_QUEUE_FRAMES as u64);
    }

    #[test]
    fn with_the_model_off_frames_arrive_at_once_and_time_stands_still() {
        let bus = MemBus::new().with_bit_rate(0).with_log();
        assert_eq!(bus.bit_rate(), None);
        let mut a = bus.endpoint();
        let mut b = bus.endpoint();
        for k in 0..3 {
            a.send(&f(0x300 - k, 8)).unwrap();
        }
        bus.advance_to(5_000);
        assert_eq!(bus.now_ns(), 0);
        // Send order, no arbitration, no timestamps, and the deadline plays no part.
        for id in [0x300, 0x2FF, 0x2FE] {
            assert_eq!(b.recv(0).unwrap(), Some(Received { frame: f(id, 8), timestamp_ns: None }));
        }
        assert!(b.recv(u64::MAX).unwrap().is_none());
        assert!(bus.take_transmissions().is_empty());
        assert_eq!(bus.take_log().len(), 3);
        assert_eq!(bus.busy_ns(), 0);
    }
}
