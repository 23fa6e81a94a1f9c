//! The CAN bus trait and the in-memory backend.
//!
//! Everything above this module talks to a bus only through [`CanBus`]: send one frame, or wait
//! for one until a deadline. The SocketCAN backend (`socketcan_bus`) and the in-memory hub here
//! are the two adapters; the plant emulator, the daemon and the tests use either unchanged.

use std::collections::VecDeque;
use std::sync::{Arc, Mutex, MutexGuard};

use thiserror::Error;

use crate::frame::Frame;

/// A frame taken off the bus.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Received {
    pub frame: Frame,
    /// Kernel receive time (CLOCK_REALTIME, ns) where the backend gives one.
    pub timestamp_ns: Option<u64>,
}

/// What can go wrong on a bus. Each maps to one supervision reaction in the daemon.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum BusError {
    /// The transmit queue is full (SocketCAN ENOBUFS); the frame was not sent.
    #[error("transmit queue full (ENOBUFS); frame {0:?} dropped")]
    TxQueueFull(Frame),
    /// The controller is bus-off, or the interface is down (ENETDOWN).
    #[error("bus-off or interface down")]
    BusOff,
    /// The interface does not exist.
    #[error("CAN interface '{0}' does not exist")]
    NoSuchInterface(String),
    /// The kernel has no SocketCAN (AF_CAN not supported).
    #[error(
        "this kernel has no SocketCAN support (AF_CAN: address family not supported); load the can and can-raw modules or use the embedded emulator"
    )]
    NoKernelSupport,
    /// Any other OS error, with errno and text.
    #[error("CAN I/O error on '{iface}': {message} (errno {errno})")]
    Io { iface: String, errno: i32, message: String },
}

/// Send frames and receive them with a deadline.
///
/// `recv` returns `Ok(None)` when the deadline passes without a frame. Deadlines are absolute
/// CLOCK_MONOTONIC nanoseconds for real backends; the in-memory bus never waits (its peers are
/// stepped by the same thread), so for it any deadline means "what is queued now".
pub trait CanBus {
    fn send(&mut self, frame: &Frame) -> Result<(), BusError>;
    fn recv(&mut self, deadline_ns: u64) -> Result<Option<Received>, BusError>;
}

impl<B: CanBus + ?Sized> CanBus for Box<B> {
    fn send(&mut self, frame: &Frame) -> Result<(), BusError> {
        (**self).send(frame)
    }
    fn recv(&mut self, deadline_ns: u64) -> Result<Option<Received>, BusError> {
        (**self).recv(deadline_ns)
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

#[derive(Debug)]
struct Port {
    rx: VecDeque<Frame>,
    capacity: usize,
    filters: Vec<IdFilter>,
    dropped: u64,
    open: bool,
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
}

/// An in-process CAN bus: every frame sent by one endpoint is queued at every other open
/// endpoint whose filters accept it. Queues are bounded and allocated up front; a full queue
/// drops the frame and counts it, as a receive overflow on a real controller would.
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

    /// Keep a copy of every frame sent on the bus (for tests that audit the traffic).
    pub fn with_log(self) -> Self {
        lock(&self.hub).log = Some(Vec::new());
        self
    }

    /// A new endpoint with the default queue depth.
    pub fn endpoint(&self) -> MemEndpoint {
        self.endpoint_with_capacity(DEFAULT_QUEUE_FRAMES)
    }

    pub fn endpoint_with_capacity(&self, capacity: usize) -> MemEndpoint {
        let mut hub = lock(&self.hub);
        hub.ports.push(Port {
            rx: VecDeque::with_capacity(capacity),
            capacity,
            filters: Vec::new(),
            dropped: 0,
            open: true,
        });
        MemEndpoint { hub: self.hub.clone(), port: hub.ports.len() - 1 }
    }

    /// Take the log of frames sent so far (empty unless [`MemBus::with_log`]).
    pub fn take_log(&self) -> Vec<Frame> {
        lock(&self.hub).log.as_mut().map(std::mem::take).unwrap_or_default()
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

    /// Take the next queued frame, if any.
    pub fn try_recv(&mut self) -> Option<Frame> {
        lock(&self.hub).ports[self.port].rx.pop_front()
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
        hub.frames += 1;
        if let Some(log) = hub.log.as_mut() {
            log.push(*frame);
        }
        for (i, port) in hub.ports.iter_mut().enumerate() {
            if i == self.port || !port.open {
                continue;
            }
            if !port.filters.is_empty() && !port.filters.iter().any(|f| f.matches(frame)) {
                continue;
            }
            if port.rx.len() >= port.capacity {
                port.dropped += 1;
            } else {
                port.rx.push_back(*frame);
            }
        }
        Ok(())
    }

    fn recv(&mut self, _deadline_ns: u64) -> Result<Option<Received>, BusError> {
        if lock(&self.hub).bus_off {
            return Err(BusError::BusOff);
        }
        Ok(self.try_recv().map(|frame| Received { frame, timestamp_ns: None }))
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
}
