//! Emulated CANopen devices around the plant: one CiA 402 drive per actuator and a CiA 406
//! output encoder.
//!
//! Each device behaves as the real one on the bus:
//! - start: sends its boot-up message and sits in NMT pre-operational, answering SDOs;
//!   NMT start makes it operational, and from then on it answers every SYNC with its TPDO;
//! - a drive follows the CiA 402 state machine from the controlword in its RPDO and applies the
//!   target torque only in Operation enabled and CST mode (0x6060 = 10); like a type-1 RPDO,
//!   a received torque is applied at the next SYNC, so all drives switch in the same period;
//! - stop or error: NMT stop/pre-operational or a fault removes the torque at once. If a
//!   heartbeat consumer is configured (0x1016) and the master's heartbeat stops, the drive
//!   sends EMCY 0x8130 and applies its abort connection option (0x6007).
//!
//! Frames go out through a callback so the same code runs on the in-memory bus (stepped by the
//! daemon's cycle) and on SocketCAN (`tandem-sim --iface`).

use tandem_drivers::Frame;
use tandem_drivers::cia301::{
    self, CobKind, Emcy, NmtCommand, NmtState, SdoAbortCode, SdoRequest, SdoResponse, emcy_codes, od,
};
use tandem_drivers::cia402::{self, AbortConnectionOption, DriveRpdo, DriveStateMachine, DriveTpdo};
use tandem_drivers::cia406::EncoderTpdo;
use tandem_drivers::units::{EncoderCounts, NodeId, PerMille};

use std::collections::VecDeque;

use crate::config::{DriveSpec, PlantConfig};
use crate::faults::{Fault, FaultKind, FaultTarget, PlannedFault};
use crate::plant::{Plant, SplitMix64};

const DEVICE_TYPE_DRIVE: u32 = 0x0002_0192;

#[derive(Debug, Clone)]
struct Device {
    node: NodeId,
    nmt: NmtState,
    heartbeat_ms: u16,
    next_heartbeat_ns: u64,
    booted: bool,
}

impl Device {
    fn new(node: NodeId, heartbeat_ms: u16) -> Self {
        Self { node, nmt: NmtState::PreOperational, heartbeat_ms, next_heartbeat_ns: 0, booted: false }
    }
}

#[derive(Debug, Clone)]
struct EmulatedDrive {
    /// Index of this drive's actuator in the plant.
    index: usize,
    dev: Device,
    spec: DriveSpec,
    sm: DriveStateMachine,
    mode: i8,
    /// Torque received since the last SYNC, applied at the next one.
    pending: Option<DriveRpdo>,
    target_torque: PerMille,
    max_torque_permille: u16,
    /// Heartbeat consumer (0x1016 sub 1): producer node and timeout.
    consumer: Option<(u8, u16)>,
    /// When the monitored producer's heartbeat was last seen (None = not yet: not armed).
    last_master_hb_ns: Option<u64>,
    consumer_tripped: bool,
    abort_option: i16,
    error_code: u16,
}

/// A fault the emulator was told to raise.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct InjectedFault {
    pub drive: usize,
    pub emcy_code: u16,
}

/// All emulated devices and the plant they sit on.
#[derive(Debug, Clone)]
pub struct Emulator {
    plant: Plant,
    drives: Vec<EmulatedDrive>,
    encoder: Device,
    encoder_cpr: u32,
    time_ns: u64,
    started: bool,
    /// Faults in force, each with its end time (None = until cleared).
    faults: Vec<(Fault, Option<u64>)>,
    plan: Vec<PlannedFault>,
    next_planned: usize,
    rng: SplitMix64,
    /// Frames held back by a `delay` fault, with their release time.
    delayed: VecDeque<(u64, Frame)>,
    frozen_actuator: Vec<Option<i64>>,
    frozen_output: Option<i64>,
    garbage_sent: u64,
    frames_dropped: u64,
}

/// Most frames one emulator call can produce (boot-ups, heartbeats, TPDOs, EMCYs, garbage).
const STAGE_FRAMES: usize = 64;
/// Most faults in force at once.
const MAX_FAULTS: usize = 16;

/// Frames produced by one call, before the faults see them. A fixed array: the embedded
/// emulator runs on the control thread, which must not allocate.
struct Staged {
    frames: [Frame; STAGE_FRAMES],
    n: usize,
}

impl Staged {
    fn new() -> Self {
        Self { frames: [Frame::default(); STAGE_FRAMES], n: 0 }
    }
    fn push(&mut self, f: Frame) {
        if let Some(slot) = self.frames.get_mut(self.n) {
            *slot = f;
            self.n += 1;
        }
    }
}

impl Emulator {
    /// Emulate `cfg`. Fails only for node ids outside 1..=127 (which validation refuses).
    pub fn new(cfg: &PlantConfig) -> Result<Self, String> {
        let plant = Plant::new(cfg.params.clone(), cfg.seed);
        let bad = |id: u8| format!("plant: node id {id} is out of range 1..=127");
        let drives = cfg
            .drives
            .iter()
            .enumerate()
            .map(|(index, d)| {
                let node = NodeId::new(d.node_id).map_err(|_| bad(d.node_id))?;
                Ok(EmulatedDrive {
                    index,
                    dev: Device::new(node, cfg.heartbeat_ms),
                    spec: d.clone(),
                    sm: DriveStateMachine::new(),
                    mode: cia402::MODE_NONE,
                    pending: None,
                    target_torque: PerMille::ZERO,
                    max_torque_permille: d.max_torque_permille,
                    consumer: None,
                    last_master_hb_ns: None,
                    consumer_tripped: false,
                    abort_option: AbortConnectionOption::FaultSignal.raw(),
                    error_code: 0,
                })
            })
            .collect::<Result<Vec<_>, String>>()?;
        let encoder_node = NodeId::new(cfg.encoder_node_id).map_err(|_| bad(cfg.encoder_node_id))?;
        Ok(Self {
            plant,
            drives,
            encoder: Device::new(encoder_node, cfg.heartbeat_ms),
            encoder_cpr: cfg.params.output.encoder_counts_per_rev,
            time_ns: 0,
            started: false,
            faults: Vec::with_capacity(MAX_FAULTS),
            plan: cfg.faults.clone(),
            next_planned: 0,
            rng: SplitMix64::new(cfg.seed ^ 0xFA17_FA17),
            delayed: VecDeque::with_capacity(4096),
            frozen_actuator: vec![None; cfg.drives.len()],
            frozen_output: None,
            garbage_sent: 0,
            frames_dropped: 0,
        })
    }

    /// Put a fault in force now (until [`Emulator::clear_faults`]).
    pub fn inject(&mut self, fault: Fault, out: &mut impl FnMut(Frame)) {
        self.inject_until(fault, None, out);
    }

    fn inject_until(&mut self, fault: Fault, until_ns: Option<u64>, out: &mut impl FnMut(Frame)) {
        match (fault.target, fault.kind) {
            (FaultTarget::Node(node), FaultKind::Emcy { code }) => {
                if let Some(i) = self.drive_index(node) {
                    self.raise_fault(i, code, out);
                }
                return;
            }
            (FaultTarget::Node(node), FaultKind::FreezeEncoder) => {
                if let Some(i) = self.drive_index(node) {
                    let c = self.plant.actuator_encoder_counts(i);
                    if let Some(f) = self.frozen_actuator.get_mut(i) {
                        *f = Some(c);
                    }
                } else if node == self.encoder.node.get() {
                    self.frozen_output = Some(self.plant.output_encoder_counts());
                }
            }
            _ => {}
        }
        if self.faults.len() < MAX_FAULTS {
            self.faults.push((fault, until_ns));
        }
    }

    /// End every fault (a faulted drive stays in Fault until the master resets it).
    pub fn clear_faults(&mut self) {
        self.faults.clear();
        for f in &mut self.frozen_actuator {
            *f = None;
        }
        self.frozen_output = None;
    }

    /// Faults in force now.
    pub fn faults(&self) -> impl Iterator<Item = &Fault> + '_ {
        self.faults.iter().map(|(f, _)| f)
    }

    /// (transmit queue full, bus off) as the bus-level faults say now.
    pub fn bus_faults(&self) -> (bool, bool) {
        let has =
            |k: fn(&FaultKind) -> bool| self.faults.iter().any(|(f, _)| f.target == FaultTarget::Bus && k(&f.kind));
        (has(|k| matches!(k, FaultKind::FillTxQueue)), has(|k| matches!(k, FaultKind::BusOff)))
    }

    /// Garbage frames sent so far.
    pub fn garbage_sent(&self) -> u64 {
        self.garbage_sent
    }

    /// Frames the faults dropped so far.
    pub fn frames_dropped(&self) -> u64 {
        self.frames_dropped
    }

    fn drive_index(&self, node: u8) -> Option<usize> {
        self.drives.iter().position(|d| d.dev.node.get() == node)
    }

    fn actuator_counts(&self, i: usize) -> i64 {
        match self.frozen_actuator.get(i) {
            Some(Some(c)) => *c,
            _ => self.plant.actuator_encoder_counts(i),
        }
    }

    /// Start and end planned faults due by `now`.
    fn run_plan(&mut self, now_ns: u64, out: &mut impl FnMut(Frame)) {
        while let Some(p) = self.plan.get(self.next_planned).copied() {
            if p.at_ns > now_ns {
                break;
            }
            self.next_planned += 1;
            let until = p.duration_ns.map(|d| p.at_ns + d);
            self.inject_until(p.fault, until, out);
        }
        let before = self.faults.len();
        self.faults.retain(|(_, until)| until.is_none_or(|u| u > now_ns));
        if self.faults.len() != before {
            // A freeze that ended thaws its encoder.
            let still = |faults: &Vec<(Fault, Option<u64>)>, node: u8| {
                faults.iter().any(|(f, _)| f.target == FaultTarget::Node(node) && f.kind == FaultKind::FreezeEncoder)
            };
            for i in 0..self.drives.len() {
                let node = self.drives[i].dev.node.get();
                if !still(&self.faults, node) {
                    self.frozen_actuator[i] = None;
                }
            }
            if !still(&self.faults, self.encoder.node.get()) {
                self.frozen_output = None;
            }
        }
    }

    /// Pass staged frames through the faults in force and out.
    fn emit(&mut self, staged: &Staged, out: &mut impl FnMut(Frame)) {
        for f in &staged.frames[..staged.n] {
            let node = frame_node(f);
            let mut frame = *f;
            let mut send = true;
            for (fault, _) in &self.faults {
                if fault.target != FaultTarget::Node(node) || node == 0 {
                    continue;
                }
                match fault.kind {
                    FaultKind::Drop { fraction } if self.rng.next_f64() < fraction => {
                        send = false;
                    }
                    FaultKind::Corrupt { fraction } if self.rng.next_f64() < fraction => {
                        frame.len = if frame.len > 0 { frame.len - 1 } else { 1 };
                        frame.data[0] ^= 0xA5;
                    }
                    FaultKind::Delay { delay_ms } => {
                        if self.delayed.len() < self.delayed.capacity() {
                            self.delayed.push_back((self.time_ns + (delay_ms * 1e6) as u64, frame));
                        }
                        send = false;
                    }
                    _ => {}
                }
            }
            if send {
                out(frame);
            } else {
                self.frames_dropped += 1;
            }
        }
    }

    fn release_delayed(&mut self, out: &mut impl FnMut(Frame)) {
        while let Some((t, f)) = self.delayed.front().copied() {
            if t > self.time_ns {
                break;
            }
            self.delayed.pop_front();
            out(f);
        }
    }

    /// Garbage for one SYNC period: foreign ids, or our ids with wrong lengths.
    fn garbage(&mut self, out: &mut impl FnMut(Frame)) {
        let fraction = self.faults.iter().find_map(|(f, _)| match f.kind {
            FaultKind::Garbage { fraction } => Some(fraction),
            _ => None,
        });
        let Some(fraction) = fraction else { return };
        // Normal traffic per cycle: SYNC, one TPDO and one RPDO per drive, the encoder TPDO.
        let normal = 2.0 * self.drives.len() as f64 + 2.0;
        let want = normal * fraction / (1.0 - fraction);
        let mut n = want.floor() as u32;
        if self.rng.next_f64() < want.fract() {
            n += 1;
        }
        for _ in 0..n {
            let r = self.rng.next_u64();
            let frame = if r & 1 == 0 {
                // A foreign id: not NMT, SYNC or any of our nodes.
                let mut id = ((r >> 8) % 0x7FF) as u16 + 1;
                let node = (id & 0x7F) as u8;
                if id == 0x080 || self.drive_index(node).is_some() || node == self.encoder.node.get() || node == 127 {
                    id = 0x7F0 | (id & 0x7); // 0x7F0..0x7F7: heartbeats of nodes 112..119, unused here
                }
                let len = ((r >> 24) % 9) as usize;
                let bytes = (r >> 32).to_le_bytes();
                Frame::new(id, &bytes[..len]).unwrap_or_default()
            } else {
                // One of our TPDO ids with a length no decoder accepts.
                let k = ((r >> 8) as usize) % (self.drives.len() + 1);
                let (id, len) = match self.drives.get(k) {
                    Some(d) => (0x180 + u16::from(d.dev.node.get()), 3),
                    None => (0x280 + u16::from(self.encoder.node.get()), 7),
                };
                let bytes = (r >> 16).to_le_bytes();
                Frame::new(id, &bytes[..len]).unwrap_or_default()
            };
            self.garbage_sent += 1;
            out(frame);
        }
    }

    pub fn plant(&self) -> &Plant {
        &self.plant
    }

    pub fn time_ns(&self) -> u64 {
        self.time_ns
    }

    /// CiA 402 state of drive `i`.
    pub fn drive_state(&self, i: usize) -> Option<cia402::State402> {
        self.drives.get(i).map(|d| d.sm.state())
    }

    /// Torque drive `i` applies now, output-referred (0 when not enabled).
    pub fn applied_torque_nm(&self, i: usize) -> f64 {
        self.plant.torque(i)
    }

    /// Raise a drive fault with its EMCY (fault injection).
    pub fn raise_fault(&mut self, drive: usize, emcy_code: u16, out: &mut impl FnMut(Frame)) {
        if let Some(d) = self.drives.get_mut(drive) {
            d.sm.raise_fault();
            d.error_code = emcy_code;
            out(cia301::encode_emcy(d.dev.node, &Emcy::new(emcy_code, 0x01)));
        }
        self.apply_torques();
    }

    /// Advance the mechanics to `now_ns` and send what is due by time (boot-up, heartbeats,
    /// heartbeat-consumer timeouts, delayed frames, planned faults).
    pub fn advance_to(&mut self, now_ns: u64, out: &mut impl FnMut(Frame)) {
        self.run_plan(now_ns, out);
        let mut staged = Staged::new();
        self.advance_inner(now_ns, &mut |f| staged.push(f));
        self.emit(&staged, out);
        self.release_delayed(out);
    }

    /// Handle one frame from the bus at the current time.
    pub fn on_frame(&mut self, frame: &Frame, out: &mut impl FnMut(Frame)) {
        let mut staged = Staged::new();
        self.on_frame_inner(frame, &mut |f| staged.push(f));
        self.emit(&staged, out);
        if frame.standard_id() == Some(cia301::cob::SYNC) {
            self.garbage(out);
        }
    }

    fn advance_inner(&mut self, now_ns: u64, out: &mut impl FnMut(Frame)) {
        if !self.started {
            self.started = true;
            for d in &mut self.drives {
                boot(&mut d.dev, self.time_ns, out);
            }
            boot(&mut self.encoder, self.time_ns, out);
        }
        if now_ns > self.time_ns {
            self.plant.advance((now_ns - self.time_ns) as f64 * 1e-9);
            self.time_ns = now_ns;
        }
        for i in 0..self.drives.len() {
            let d = &mut self.drives[i];
            d.sm.tick();
            if let (Some((_, timeout_ms)), Some(last)) = (d.consumer, d.last_master_hb_ns) {
                let timeout_ns = u64::from(timeout_ms) * 1_000_000;
                if timeout_ms > 0 && !d.consumer_tripped && now_ns.saturating_sub(last) > timeout_ns {
                    d.consumer_tripped = true;
                    out(cia301::encode_emcy(d.dev.node, &Emcy::new(emcy_codes::HEARTBEAT, 0x10)));
                    match AbortConnectionOption::from_raw(d.abort_option) {
                        AbortConnectionOption::FaultSignal => {
                            d.sm.raise_fault();
                            d.error_code = emcy_codes::HEARTBEAT;
                        }
                        AbortConnectionOption::DisableVoltage => d.sm.disable_voltage(),
                        AbortConnectionOption::QuickStop => d.sm.quick_stop(),
                        _ => {}
                    }
                }
            }
            heartbeat(&mut self.drives[i].dev, now_ns, out);
        }
        heartbeat(&mut self.encoder, now_ns, out);
        self.apply_torques();
    }

    fn on_frame_inner(&mut self, frame: &Frame, out: &mut impl FnMut(Frame)) {
        let Some(id) = frame.standard_id() else { return };
        let payload = frame.payload();
        match cia301::classify(id) {
            CobKind::Nmt => {
                if let Ok((cmd, target)) = cia301::decode_nmt(payload) {
                    let now = self.time_ns;
                    for d in &mut self.drives {
                        if target == 0 || target == d.dev.node.get() {
                            nmt_drive(d, cmd, now, out);
                        }
                    }
                    if target == 0 || target == self.encoder.node.get() {
                        nmt_device(&mut self.encoder, cmd, now, out);
                    }
                }
            }
            CobKind::Sync if cia301::decode_sync(payload).is_ok() => {
                self.on_sync(out);
            }
            CobKind::Rpdo { n: 1, node } => {
                if let Some(d) = self.drives.iter_mut().find(|d| d.dev.node.get() == node)
                    && d.dev.nmt == NmtState::Operational
                    && let Ok(r) = DriveRpdo::decode(payload)
                {
                    d.pending = Some(r);
                }
            }
            CobKind::SdoRx(node) => {
                let Ok(req) = cia301::decode_sdo_request(payload) else { return };
                let now = self.time_ns;
                if let Some(d) = self.drives.iter_mut().find(|d| d.dev.node.get() == node) {
                    if let Some(resp) = sdo_drive(d, &self.plant, &req, now) {
                        out(cia301::encode_sdo_response(d.dev.node, &resp));
                    }
                } else if node == self.encoder.node.get()
                    && let Some(resp) = sdo_encoder(&mut self.encoder, &self.plant, self.encoder_cpr, &req)
                {
                    out(cia301::encode_sdo_response(self.encoder.node, &resp));
                }
            }
            CobKind::Heartbeat(node) => {
                let now = self.time_ns;
                for d in &mut self.drives {
                    if d.consumer.is_some_and(|(n, _)| n == node) {
                        d.last_master_hb_ns = Some(now);
                        // A heartbeat after a timeout re-arms the consumer (CiA 301: the
                        // timeout is an event; monitoring resumes with the next heartbeat), so
                        // a master that comes back and then goes silent again is seen again.
                        d.consumer_tripped = false;
                    }
                }
            }
            _ => {}
        }
        self.apply_torques();
    }

    fn on_sync(&mut self, out: &mut impl FnMut(Frame)) {
        for i in 0..self.drives.len() {
            let d = &mut self.drives[i];
            if d.dev.nmt != NmtState::Operational {
                continue;
            }
            if let Some(r) = d.pending.take() {
                d.sm.on_controlword(r.controlword);
                d.target_torque = r.target_torque;
            }
            let counts = self.actuator_counts(i);
            let d = &mut self.drives[i];
            let tpdo = DriveTpdo {
                statusword: d.sm.statusword().0,
                position: EncoderCounts(wrap_i32(counts)),
                torque: torque_actual(d, self.plant.torque(i)),
            };
            out(tpdo.encode(d.dev.node));
        }
        self.apply_torques();
        if self.encoder.nmt == NmtState::Operational {
            let pos = self.output_encoder_position();
            out(EncoderTpdo { position: pos }.encode(self.encoder.node));
        }
    }

    fn output_encoder_position(&self) -> u32 {
        let counts = self.frozen_output.unwrap_or_else(|| self.plant.output_encoder_counts());
        counts.rem_euclid(i64::from(self.encoder_cpr)) as u32
    }

    fn apply_torques(&mut self) {
        for i in 0..self.drives.len() {
            let d = &self.drives[i];
            let on = d.dev.nmt == NmtState::Operational && d.sm.torque_enabled() && d.mode == cia402::MODE_CST;
            let torque = if on {
                let pm = i32::from(d.target_torque.0)
                    .clamp(-i32::from(d.max_torque_permille), i32::from(d.max_torque_permille));
                f64::from(pm) / 1000.0 * d.spec.rated_torque_nm * d.spec.gear_ratio
            } else {
                0.0
            };
            self.plant.set_torque(i, torque);
        }
    }
}

fn wrap_i32(v: i64) -> i32 {
    // Position actual is an INTEGER32 that wraps like the drive's counter does.
    (v as u64 & 0xFFFF_FFFF) as u32 as i32
}

fn torque_actual(d: &EmulatedDrive, output_torque_nm: f64) -> PerMille {
    let motor = output_torque_nm / d.spec.gear_ratio;
    PerMille::from_ratio(motor / d.spec.rated_torque_nm)
}

fn boot(dev: &mut Device, now: u64, out: &mut impl FnMut(Frame)) {
    out(cia301::encode_heartbeat(dev.node, NmtState::BootUp));
    dev.nmt = NmtState::PreOperational;
    dev.booted = true;
    dev.next_heartbeat_ns = now + u64::from(dev.heartbeat_ms) * 1_000_000;
}

fn heartbeat(dev: &mut Device, now: u64, out: &mut impl FnMut(Frame)) {
    if dev.heartbeat_ms == 0 || !dev.booted {
        return;
    }
    if now >= dev.next_heartbeat_ns {
        out(cia301::encode_heartbeat(dev.node, dev.nmt));
        let period = u64::from(dev.heartbeat_ms) * 1_000_000;
        dev.next_heartbeat_ns = now + period;
    }
}

fn nmt_device(dev: &mut Device, cmd: NmtCommand, now: u64, out: &mut impl FnMut(Frame)) {
    match cmd {
        NmtCommand::Start => dev.nmt = NmtState::Operational,
        NmtCommand::Stop => dev.nmt = NmtState::Stopped,
        NmtCommand::EnterPreOperational => dev.nmt = NmtState::PreOperational,
        NmtCommand::ResetNode | NmtCommand::ResetCommunication => boot(dev, now, out),
    }
}

fn nmt_drive(d: &mut EmulatedDrive, cmd: NmtCommand, now: u64, out: &mut impl FnMut(Frame)) {
    nmt_device(&mut d.dev, cmd, now, out);
    if d.dev.nmt != NmtState::Operational {
        d.pending = None;
        d.target_torque = PerMille::ZERO;
    }
    if cmd == NmtCommand::ResetNode {
        d.sm = DriveStateMachine::new();
        d.mode = cia402::MODE_NONE;
        d.consumer = None;
        d.last_master_hb_ns = None;
        d.consumer_tripped = false;
        d.error_code = 0;
    }
}

fn upload(index: u16, sub: u8, value: u32, len: u8) -> SdoResponse {
    SdoResponse::upload(index, sub, value, len)
}

fn abort(index: u16, sub: u8, code: SdoAbortCode) -> SdoResponse {
    SdoResponse::Abort { index, sub, code }
}

fn sdo_drive(d: &mut EmulatedDrive, plant: &Plant, req: &SdoRequest, now: u64) -> Option<SdoResponse> {
    let i = d.index;
    match *req {
        SdoRequest::Upload { index, sub } => Some(match (index, sub) {
            (od::DEVICE_TYPE, 0) => upload(index, sub, DEVICE_TYPE_DRIVE, 4),
            (od::ERROR_REGISTER, 0) => upload(index, sub, u32::from(d.sm.state().is_fault()), 1),
            (od::HEARTBEAT_PRODUCER, 0) => upload(index, sub, u32::from(d.dev.heartbeat_ms), 2),
            (od::HEARTBEAT_CONSUMER, 0) => upload(index, sub, 1, 1),
            (od::HEARTBEAT_CONSUMER, 1) => {
                let v = d.consumer.map_or(0, |(n, t)| od::heartbeat_consumer_entry(n, t));
                upload(index, sub, v, 4)
            }
            (od::ABORT_CONNECTION, 0) => upload(index, sub, u32::from(d.abort_option as u16), 2),
            (od::ERROR_CODE, 0) => upload(index, sub, u32::from(d.error_code), 2),
            (od::STATUSWORD, 0) => upload(index, sub, u32::from(d.sm.statusword().0), 2),
            (od::MODES_OF_OPERATION, 0) | (od::MODES_DISPLAY, 0) => upload(index, sub, u32::from(d.mode as u8), 1),
            (od::POSITION_ACTUAL, 0) => upload(index, sub, wrap_i32(plant.actuator_encoder_counts(i)) as u32, 4),
            (od::TARGET_TORQUE, 0) => upload(index, sub, u32::from(d.target_torque.0 as u16), 2),
            (od::MAX_TORQUE, 0) => upload(index, sub, u32::from(d.max_torque_permille), 2),
            (od::RATED_TORQUE, 0) => upload(index, sub, (d.spec.rated_torque_nm * 1000.0).round() as u32, 4),
            (od::TORQUE_ACTUAL, 0) => upload(index, sub, u32::from(torque_actual(d, plant.torque(i)).0 as u16), 2),
            (od::POSITION_ENCODER_RESOLUTION, 1) => upload(index, sub, d.spec.encoder_counts_per_rev, 4),
            (od::POSITION_ENCODER_RESOLUTION, 2) => upload(index, sub, 1, 4),
            (od::SUPPORTED_MODES, 0) => upload(index, sub, cia402::SUPPORTED_MODES_CST, 4),
            (od::DEVICE_TYPE | od::ERROR_REGISTER | od::HEARTBEAT_PRODUCER | od::STATUSWORD | od::RATED_TORQUE, _) => {
                abort(index, sub, SdoAbortCode::SUBINDEX_DOES_NOT_EXIST)
            }
            _ => abort(index, sub, SdoAbortCode::OBJECT_DOES_NOT_EXIST),
        }),
        SdoRequest::Download { index, sub, data, len } => {
            let v = u32::from_le_bytes(data);
            let need = |n: u8| len == n;
            Some(match (index, sub) {
                (od::HEARTBEAT_PRODUCER, 0) if need(2) => {
                    d.dev.heartbeat_ms = v as u16;
                    SdoResponse::DownloadAck { index, sub }
                }
                (od::HEARTBEAT_CONSUMER, 1) if need(4) => {
                    let (n, t) = od::parse_heartbeat_consumer_entry(v);
                    d.consumer = if t == 0 || n == 0 { None } else { Some((n, t)) };
                    d.last_master_hb_ns = None;
                    d.consumer_tripped = false;
                    let _ = now;
                    SdoResponse::DownloadAck { index, sub }
                }
                (od::ABORT_CONNECTION, 0) if need(2) => {
                    d.abort_option = v as u16 as i16;
                    SdoResponse::DownloadAck { index, sub }
                }
                (od::MODES_OF_OPERATION, 0) if need(1) => {
                    let m = v as u8 as i8;
                    if m == cia402::MODE_CST || m == cia402::MODE_NONE {
                        d.mode = m;
                        SdoResponse::DownloadAck { index, sub }
                    } else {
                        abort(index, sub, SdoAbortCode::INVALID_VALUE)
                    }
                }
                (od::MAX_TORQUE, 0) if need(2) => {
                    d.max_torque_permille = (v as u16).min(d.spec.max_torque_permille);
                    SdoResponse::DownloadAck { index, sub }
                }
                (od::CONTROLWORD, 0) if need(2) => {
                    d.sm.on_controlword(v as u16);
                    SdoResponse::DownloadAck { index, sub }
                }
                (od::TARGET_TORQUE, 0) if need(2) => {
                    d.target_torque = PerMille(v as u16 as i16);
                    SdoResponse::DownloadAck { index, sub }
                }
                (
                    od::HEARTBEAT_PRODUCER
                    | od::HEARTBEAT_CONSUMER
                    | od::ABORT_CONNECTION
                    | od::MODES_OF_OPERATION
                    | od::MAX_TORQUE
                    | od::CONTROLWORD
                    | od::TARGET_TORQUE,
                    _,
                ) => abort(index, sub, SdoAbortCode::TYPE_MISMATCH),
                (
                    od::DEVICE_TYPE
                    | od::STATUSWORD
                    | od::POSITION_ACTUAL
                    | od::RATED_TORQUE
                    | od::TORQUE_ACTUAL
                    | od::SUPPORTED_MODES
                    | od::MODES_DISPLAY,
                    _,
                ) => abort(index, sub, SdoAbortCode::READ_ONLY),
                _ => abort(index, sub, SdoAbortCode::OBJECT_DOES_NOT_EXIST),
            })
        }
        SdoRequest::Abort { .. } => None,
    }
}

fn sdo_encoder(dev: &mut Device, plant: &Plant, cpr: u32, req: &SdoRequest) -> Option<SdoResponse> {
    match *req {
        SdoRequest::Upload { index, sub } => Some(match (index, sub) {
            (od::DEVICE_TYPE, 0) => upload(index, sub, tandem_drivers::cia406::DEVICE_TYPE_ENCODER, 4),
            (od::HEARTBEAT_PRODUCER, 0) => upload(index, sub, u32::from(dev.heartbeat_ms), 2),
            (od::ENCODER_POSITION, 0) => {
                let counts = plant.output_encoder_counts().rem_euclid(i64::from(cpr)) as u32;
                upload(index, sub, counts, 4)
            }
            (od::ENCODER_UNITS_PER_REV, 0) => upload(index, sub, cpr, 4),
            _ => abort(index, sub, SdoAbortCode::OBJECT_DOES_NOT_EXIST),
        }),
        SdoRequest::Download { index, sub, data, len } => Some(match (index, sub) {
            (od::HEARTBEAT_PRODUCER, 0) if len == 2 => {
                dev.heartbeat_ms = u16::from_le_bytes([data[0], data[1]]);
                SdoResponse::DownloadAck { index, sub }
            }
            _ => abort(index, sub, SdoAbortCode::UNSUPPORTED_ACCESS),
        }),
        SdoRequest::Abort { .. } => None,
    }
}

/// The node a frame comes from, by its COB-ID (0 for NMT, SYNC and unknown ids).
fn frame_node(f: &Frame) -> u8 {
    match f.standard_id().map(cia301::classify) {
        Some(CobKind::Emcy(n) | CobKind::Tpdo { node: n, .. } | CobKind::SdoTx(n) | CobKind::Heartbeat(n)) => n,
        _ => 0,
    }
}
