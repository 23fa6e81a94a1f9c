//! Several axes on one bus, in one control thread: a [`BusGroup`].
//!
//! Every axis keeps its own [`Runner`] (its drives, encoder, law, supervision, status, commands
//! and recording), unchanged; what they share is the bus and the clock, and the group makes
//! them one cycle:
//! - one SYNC per period, so every drive on the bus switches torque at the same SYNC: the first
//!   runner to send it in a period puts it on the bus, the others' is taken as sent
//!   ([`AxisPort`]);
//! - one heartbeat of the daemon per bus, sent by the group (the runners' own are off);
//! - one clock ([`SharedClock`]) and one grid of deadlines: the group starts every runner's
//!   bring-up at the same instant, so they wait for the same deadlines;
//! - every frame reaches the runner whose device sent it: each runner reads the bus through
//!   its [`AxisPort`], which keeps what it reads for the others in their queues (fixed, allocated
//!   when the group is built; a full queue drops and counts, like a controller's);
//! - the bring-up, the stop and the shutdown go one period at a time for every axis together
//!   ([`Runner::bring_up_step`], [`Runner::stop_step`], [`Runner::shutdown_step`]);
//! - the robot's fault policy on top of each axis's own ([`RobotPolicy`]): with `StopAll`, an
//!   axis that a fault stopped stops every other axis of the robot, on this bus at once and on
//!   the others through a counter they read each period ([`RobotStops`]).
//!
//! Nothing here allocates after [`BusGroup::new`] and the runners' insertion, blocks on another
//! thread or formats text: the cross-bus counter is one atomic.

use std::cell::RefCell;
use std::collections::VecDeque;
use std::rc::Rc;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

use tandem_drivers::cia301::{self, CobKind, NmtState};
use tandem_drivers::units::NodeId;
use tandem_drivers::{BusError, CanBus, Frame, Received};

use super::clock::Clock;
use super::runner::{CoSim, RunError, Runner};
use crate::recording::RecordSink;
use crate::telemetry::{AxisState, Direction, FrameRecord, Record};

/// Frames an axis's share of the bus holds for it while another axis reads.
pub const PORT_QUEUE_FRAMES: usize = 256;

pub use crate::config::robot::RobotPolicy;

/// The robot-wide count of axes a fault stopped, shared by every bus thread: each reads it
/// once a period (one relaxed atomic load) and stops its axes when it grew.
#[derive(Debug, Clone, Default)]
pub struct RobotStops(Arc<AtomicU64>);

impl RobotStops {
    pub fn new() -> Self {
        Self::default()
    }
    /// How many axis stops the robot has seen.
    pub fn count(&self) -> u64 {
        self.0.load(Ordering::Relaxed)
    }
    fn raise(&self) {
        self.0.fetch_add(1, Ordering::Relaxed);
    }
}

/// A frame held for an axis, with the number of SYNCs sent before it was read off the bus.
#[derive(Debug, Clone, Copy)]
struct Held {
    rx: Received,
    syncs: u64,
}

#[derive(Debug)]
struct Queue {
    frames: VecDeque<Held>,
    dropped: u64,
    /// SYNCs sent on the bus when this axis last sent (or was taken to send) its own.
    synced_at: u64,
}

/// The bus and what the axes' shares of it keep.
struct Shared<B> {
    bus: B,
    /// Where every frame on the bus is recorded, once, as it was sent or read off it (each
    /// axis's own records, cycles, events and commands, go to its runner's sink).
    sink: Option<RecordSink>,
    clock: Rc<RefCell<dyn Clock>>,
    queues: Vec<Queue>,
    /// The axis each node belongs to (`u8::MAX`: none).
    owner: [u8; 128],
    /// SYNCs put on the bus so far.
    syncs: u64,
    /// This period's SYNC is on the bus.
    synced: bool,
}

impl<B> std::fmt::Debug for Shared<B> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Shared").field("syncs", &self.syncs).field("axes", &self.queues.len()).finish()
    }
}

impl<B: CanBus> Shared<B> {
    fn record(&mut self, direction: Direction, frame: Frame, kernel_ts_ns: Option<u64>) {
        if let Some(sink) = self.sink.as_mut() {
            let t_ns = self.clock.borrow().now_ns();
            sink.push(Record::Frame(FrameRecord { t_ns, direction, frame, kernel_ts_ns }));
        }
    }

    /// Send a frame, recorded when it went.
    fn send(&mut self, frame: &Frame) -> Result<(), BusError> {
        self.bus.send(frame)?;
        self.record(Direction::Tx, *frame, None);
        Ok(())
    }

    /// Read a frame, recorded as it came off the bus.
    fn recv(&mut self, deadline_ns: u64) -> Result<Option<Received>, BusError> {
        let rx = self.bus.recv(deadline_ns)?;
        if let Some(r) = rx {
            self.record(Direction::Rx, r.frame, r.timestamp_ns);
        }
        Ok(rx)
    }

    /// The axis a received frame is for: its device's, every axis for an error frame (`None`),
    /// or the reader for anything no axis owns (it counts it as unexpected).
    fn owner_of(&self, frame: &Frame, reader: usize) -> Option<usize> {
        if frame.is_error() {
            return None;
        }
        let node = frame.standard_id().and_then(|id| match cia301::classify(id) {
            CobKind::Tpdo { node, .. } | CobKind::Emcy(node) | CobKind::SdoTx(node) | CobKind::Heartbeat(node) => {
                Some(node)
            }
            _ => None,
        });
        match node.and_then(|n| self.owner.get(usize::from(n))) {
            Some(&o) if usize::from(o) < self.queues.len() => Some(usize::from(o)),
            _ => Some(reader),
        }
    }

    fn hold(&mut self, axis: usize, rx: Received) {
        let syncs = self.syncs;
        let q = &mut self.queues[axis];
        if q.frames.len() >= PORT_QUEUE_FRAMES {
            q.dropped += 1;
        } else {
            q.frames.push_back(Held { rx, syncs });
        }
    }

    /// A frame read off the bus by `reader`: kept for whoever it is for; returned when that is
    /// `reader` (an error frame goes to every axis).
    fn dispatch(&mut self, reader: usize, rx: Received) -> Option<Received> {
        match self.owner_of(&rx.frame, reader) {
            Some(o) if o == reader => Some(rx),
            Some(o) => {
                self.hold(o, rx);
                None
            }
            None => {
                for o in 0..self.queues.len() {
                    if o != reader {
                        self.hold(o, rx);
                    }
                }
                Some(rx)
            }
        }
    }

    /// Read everything already on the bus into the queues, without waiting.
    fn drain(&mut self, reader: usize) -> Result<(), BusError> {
        while let Some(rx) = self.recv(0)? {
            if let Some(rx) = self.dispatch(reader, rx) {
                self.hold(reader, rx);
            }
        }
        Ok(())
    }
}

/// One axis's share of a bus several axes use. It is the `CanBus` of that axis's runner.
#[derive(Debug)]
pub struct AxisPort<B> {
    shared: Rc<RefCell<Shared<B>>>,
    axis: usize,
}

impl<B: CanBus> CanBus for AxisPort<B> {
    fn send(&mut self, frame: &Frame) -> Result<(), BusError> {
        let mut s = self.shared.borrow_mut();
        if frame.standard_id() == Some(cia301::cob::SYNC) {
            if s.synced {
                // This period's SYNC is out: every drive on the bus samples on it.
                s.queues[self.axis].synced_at = s.syncs;
                return Ok(());
            }
            // What came before it is the previous cycle's: read it in first, so it is told
            // apart from the answers to this SYNC.
            s.drain(self.axis)?;
            s.send(frame)?;
            s.syncs += 1;
            s.synced = true;
            s.queues[self.axis].synced_at = s.syncs;
            return Ok(());
        }
        s.send(frame)
    }

    fn recv(&mut self, deadline_ns: u64) -> Result<Option<Received>, BusError> {
        let mut s = self.shared.borrow_mut();
        if let Some(h) = s.queues[self.axis].frames.pop_front() {
            return Ok(Some(h.rx));
        }
        loop {
            match s.recv(deadline_ns)? {
                None => return Ok(None),
                Some(rx) => {
                    if let Some(rx) = s.dispatch(self.axis, rx) {
                        return Ok(Some(rx));
                    }
                }
            }
        }
    }

    fn recv_queued(&mut self) -> Result<Option<Received>, BusError> {
        let mut s = self.shared.borrow_mut();
        s.drain(self.axis)?;
        let (syncs, synced) = (s.syncs, s.synced);
        let q = &mut s.queues[self.axis];
        // Another axis sent this period's SYNC: only what was read before it is this axis's
        // previous cycle; the rest answers this cycle's SYNC.
        let before_sync = synced && q.synced_at < syncs;
        match q.frames.front() {
            Some(h) if !before_sync || h.syncs < syncs => Ok(q.frames.pop_front().map(|h| h.rx)),
            _ => Ok(None),
        }
    }

    fn rx_dropped(&self) -> u64 {
        let s = self.shared.borrow();
        s.bus.rx_dropped() + s.queues[self.axis].dropped
    }
}

/// The clock the runners of a group share.
#[derive(Debug)]
pub struct SharedClock<C>(Rc<RefCell<C>>);

impl<C> Clone for SharedClock<C> {
    fn clone(&self) -> Self {
        Self(Rc::clone(&self.0))
    }
}

impl<C: Clock> Clock for SharedClock<C> {
    fn now_ns(&self) -> u64 {
        self.0.borrow().now_ns()
    }
    fn wait_until(&mut self, t_ns: u64) {
        self.0.borrow_mut().wait_until(t_ns);
    }
    fn is_stepped(&self) -> bool {
        self.0.borrow().is_stepped()
    }
    fn entering_cycle(&mut self, cycle: u64) {
        self.0.borrow_mut().entering_cycle(cycle);
    }
}

/// A group's runner.
pub type GroupRunner<B, C, S> = Runner<AxisPort<B>, SharedClock<C>, S>;

/// Where each axis of a group is in a lockstep sequence.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Step {
    /// Still in it: one period a call.
    Busy,
    /// Through: it runs its ordinary cycle (or, after the shutdown, nothing).
    Done,
}

/// The axes of one bus, run as one cycle by one thread.
#[derive(Debug)]
pub struct BusGroup<B: CanBus, C: Clock, S: CoSim> {
    shared: Rc<RefCell<Shared<B>>>,
    clock: SharedClock<C>,
    axes: Vec<GroupRunner<B, C, S>>,
    steps: Vec<Step>,
    /// The axis state each had after the last period, to see one become faulted.
    states: Vec<AxisState>,
    policy: RobotPolicy,
    stops: RobotStops,
    stops_seen: u64,
    master: NodeId,
    heartbeat_ns: u64,
    next_heartbeat_ns: u64,
}

impl<B: CanBus, C: Clock + 'static, S: CoSim> BusGroup<B, C, S> {
    /// A group on `bus`, with room for `axes` axes. `master` and `heartbeat_ms` are the
    /// daemon's own node and heartbeat (`[daemon]`), sent once per bus.
    pub fn new(bus: B, clock: C, axes: usize, master: NodeId, heartbeat_ms: u16) -> Self {
        let queues = (0..axes)
            .map(|_| Queue { frames: VecDeque::with_capacity(PORT_QUEUE_FRAMES), dropped: 0, synced_at: 0 })
            .collect();
        let clock = Rc::new(RefCell::new(clock));
        let dyn_clock: Rc<RefCell<dyn Clock>> = clock.clone();
        let shared =
            Shared { bus, sink: None, clock: dyn_clock, queues, owner: [u8::MAX; 128], syncs: 0, synced: false };
        Self {
            shared: Rc::new(RefCell::new(shared)),
            clock: SharedClock(clock),
            axes: Vec::with_capacity(axes),
            steps: Vec::with_capacity(axes),
            states: Vec::with_capacity(axes),
            policy: RobotPolicy::StopAll,
            stops: RobotStops::new(),
            stops_seen: 0,
            master,
            heartbeat_ns: u64::from(heartbeat_ms) * 1_000_000,
            next_heartbeat_ns: 0,
        }
    }

    /// Record every frame of the bus into `sink`, once, as it was sent or read (the runners then
    /// record their cycles, events and commands only). Call before adding axes.
    pub fn with_bus_recorder(self, sink: RecordSink) -> Self {
        self.shared.borrow_mut().sink = Some(sink);
        self
    }

    /// The bus recording's sink, to make it lossless (stepped runs) or read its health.
    pub fn bus_recorder_mut(&mut self) -> Option<std::cell::RefMut<'_, RecordSink>> {
        std::cell::RefMut::filter_map(self.shared.borrow_mut(), |s| s.sink.as_mut()).ok()
    }

    /// The robot's fault policy, and the counter every bus thread of the robot shares.
    pub fn with_robot(mut self, policy: RobotPolicy, stops: RobotStops) -> Self {
        self.stops_seen = stops.count();
        self.policy = policy;
        self.stops = stops;
        self
    }

    /// Add the next axis: `build` makes its runner from its share of the bus and the group's
    /// clock; `nodes` are its devices (drives and encoder), whose frames it is given.
    pub fn add_axis(
        &mut self,
        nodes: &[u8],
        build: impl FnOnce(AxisPort<B>, SharedClock<C>) -> Result<GroupRunner<B, C, S>, RunError>,
    ) -> Result<usize, RunError> {
        let axis = self.axes.len();
        {
            let mut s = self.shared.borrow_mut();
            if axis >= s.queues.len() {
                return Err(RunError::Group("more axes than the group was made for"));
            }
            for &n in nodes {
                match s.owner.get_mut(usize::from(n)) {
                    Some(o) if *o == u8::MAX => *o = axis as u8,
                    _ => return Err(RunError::Node(n)),
                }
            }
        }
        let port = AxisPort { shared: Rc::clone(&self.shared), axis };
        let mut r = build(port, self.clock.clone())?;
        r.leave_heartbeat_to_group();
        if self.shared.borrow().sink.is_some() {
            r.leave_frames_to_group();
        }
        self.states.push(r.axis_state());
        self.axes.push(r);
        self.steps.push(Step::Done);
        Ok(axis)
    }

    pub fn axes(&self) -> &[GroupRunner<B, C, S>] {
        &self.axes
    }

    pub fn axis_mut(&mut self, i: usize) -> &mut GroupRunner<B, C, S> {
        &mut self.axes[i]
    }

    pub fn now_ns(&self) -> u64 {
        self.clock.now_ns()
    }

    /// A new period: no SYNC on the bus yet.
    fn begin_period(&mut self) {
        self.shared.borrow_mut().synced = false;
    }

    /// The end of a period: the daemon's heartbeat when due, then the robot's policy.
    fn end_period(&mut self) {
        let now = self.clock.now_ns();
        if self.heartbeat_ns > 0 && now >= self.next_heartbeat_ns {
            self.next_heartbeat_ns = now + self.heartbeat_ns;
            let starting = self.axes.iter().all(|r| r.axis_state() == AxisState::Starting);
            let state = if starting { NmtState::PreOperational } else { NmtState::Operational };
            // A refused heartbeat is the bus's trouble, which every axis sees in its own sends.
            let _ = self.shared.borrow_mut().send(&cia301::encode_heartbeat(self.master, state));
        }
        for (i, r) in self.axes.iter().enumerate() {
            let now_faulted = r.axis_state() == AxisState::Faulted;
            let was_faulted = self.states[i] == AxisState::Faulted;
            if now_faulted && !was_faulted && self.policy == RobotPolicy::StopAll && !r.robot_stopped() {
                self.stops.raise();
            }
        }
        let count = self.stops.count();
        if count != self.stops_seen {
            self.stops_seen = count;
            for r in &mut self.axes {
                r.robot_stop();
            }
        }
        for (s, r) in self.states.iter_mut().zip(&self.axes) {
            *s = r.axis_state();
        }
    }

    /// One period of every axis: its ordinary cycle.
    pub fn run_cycle(&mut self) {
        self.begin_period();
        for r in &mut self.axes {
            r.run_cycle();
        }
        self.end_period();
    }

    /// Bring every axis up together, from one instant: configuration, enable, seating and
    /// ramp-in, one period at a time. An axis through it runs its ordinary cycle while the
    /// others finish. On error (the first axis's, with its index), the caller must run
    /// [`BusGroup::shutdown`].
    pub fn bring_up(&mut self) -> Result<(), (usize, RunError)> {
        let t0 = self.clock.now_ns();
        self.next_heartbeat_ns = t0;
        for (r, s) in self.axes.iter_mut().zip(&mut self.steps) {
            r.begin_bring_up(t0);
            *s = Step::Busy;
        }
        loop {
            self.begin_period();
            let mut busy = false;
            for (i, (r, s)) in self.axes.iter_mut().zip(&mut self.steps).enumerate() {
                if *s == Step::Done {
                    r.run_cycle();
                    continue;
                }
                match r.bring_up_step() {
                    Ok(false) => busy = true,
                    Ok(true) => {
                        *s = Step::Done;
                        // The bring-up's last call ran no period: this is the axis's first cycle.
                        r.run_cycle();
                    }
                    Err(e) => return Err((i, e)),
                }
            }
            self.end_period();
            if !busy {
                return Ok(());
            }
        }
    }

    /// Stop every axis together: profiled stop, ramp-out, disable ([`Runner::stop_and_disable`]).
    pub fn stop_and_disable(&mut self) {
        for (r, s) in self.axes.iter_mut().zip(&mut self.steps) {
            r.begin_stop();
            *s = Step::Busy;
        }
        self.lockstep(|r| r.stop_step(), true);
    }

    /// Shut every axis down together ([`Runner::shutdown`]): torque off, drives disabled,
    /// consumers off, NMT pre-operational.
    pub fn shutdown(&mut self) {
        // As each runner's own recording does from its second shutdown period on: the end of
        // the run (the disable) is kept, and every drive has zero torque by then.
        if let Some(mut sink) = self.bus_recorder_mut() {
            sink.set_lossless(true);
        }
        for (r, s) in self.axes.iter_mut().zip(&mut self.steps) {
            r.begin_shutdown();
            *s = Step::Busy;
        }
        self.lockstep(|r| r.shutdown_step(), false);
    }

    /// Periods of `step` on every axis still in it, until none is; an axis through it runs its
    /// ordinary cycle meanwhile when `cycle_when_done`.
    fn lockstep(&mut self, mut step: impl FnMut(&mut GroupRunner<B, C, S>) -> bool, cycle_when_done: bool) {
        loop {
            self.begin_period();
            let mut busy = false;
            for (r, s) in self.axes.iter_mut().zip(&mut self.steps) {
                if *s == Step::Done {
                    if cycle_when_done {
                        r.run_cycle();
                    }
                    continue;
                }
                if step(r) {
                    *s = Step::Done;
                    if cycle_when_done {
                        r.run_cycle();
                    }
                } else {
                    busy = true;
                }
            }
            self.end_period();
            if !busy {
                return;
            }
        }
    }
}
