//! Bring-up: what each device is asked and told over SDO before the axis runs, and the NMT
//! commands around it, as a sans-IO state machine (SDO replies in, request frames out, what the
//! drives said kept as [`DriveParams`]). The runner ticks it once a period; it never touches the
//! bus, the clock or the runner itself, so it is tested here frame by frame.
//!
//! Each device walks its own list of [`Step`]s, one SDO transfer at a time: a step says what to
//! send ([`Step`]'s request) and what the reply means (its check, and what is kept). Configuring
//! more of a drive (identity objects, PDO mappings, heartbeat producer times, SYNC settings) is
//! a new `Step` with its request and its check, put in the device's list.
//!
//! Errors are plain values ([`DeviceError`], [`Progress`]); their text is made only when they
//! are displayed, off the control thread.

use std::fmt;

use tandem_drivers::Frame;
use tandem_drivers::cia301::{self, NmtCommand, SdoClient, SdoError, SdoRequest, SdoResponse, od};
use tandem_drivers::cia402::{self, State402};
use tandem_drivers::cia406;
use tandem_drivers::units::NodeId;

use crate::telemetry::MAX_DRIVES;

/// Device slots: the drives at 0..MAX_DRIVES, the output encoder last.
pub const ENCODER: usize = MAX_DRIVES;
/// Number of device slots.
pub const SLOTS: usize = MAX_DRIVES + 1;

/// How long a bring-up SDO transfer may take.
const SDO_TIMEOUT_NS: u64 = 100_000_000;
/// How long the shutdown's SDO transfers may take.
const SHUTDOWN_SDO_TIMEOUT_NS: u64 = 50_000_000;

/// One SDO transfer of the bring-up.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Step {
    /// 0x1000: a CiA 402 drive.
    DeviceType,
    /// 0x6502: cyclic synchronous torque among the supported modes.
    SupportedModes,
    /// 0x6076: the rated torque, the unit of the per-mille torques.
    RatedTorque,
    /// 0x608F:1: encoder increments.
    EncoderIncrements,
    /// 0x608F:2: motor revolutions for those increments.
    EncoderRevolutions,
    /// 0x6060 = 10 (CST).
    WriteMode,
    /// 0x6061: the mode took.
    ReadMode,
    /// 0x1016:1: consume the daemon's heartbeat.
    WriteConsumer,
    /// 0x6007: what the drive does when the connection is lost.
    WriteAbortOption,
    /// 0x1000 of the output encoder: a CiA 406 device.
    EncoderDeviceType,
    /// Nothing left to do.
    Done,
}

/// A drive's steps, in order.
const DRIVE_STEPS: &[Step] = &[
    Step::DeviceType,
    Step::SupportedModes,
    Step::RatedTorque,
    Step::EncoderIncrements,
    Step::EncoderRevolutions,
    Step::WriteMode,
    Step::ReadMode,
    Step::WriteConsumer,
    Step::WriteAbortOption,
    Step::Done,
];

/// The output encoder's steps.
const ENCODER_STEPS: &[Step] = &[Step::EncoderDeviceType, Step::Done];

/// What the master writes into the devices.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Settings {
    /// The daemon's own node id (its heartbeat is the one the drives consume).
    pub master: NodeId,
    pub consumer_timeout_ms: u16,
    pub abort_option: i16,
}

/// What a drive told the master.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DriveParams {
    pub rated_torque_mnm: u32,
    pub encoder_increments: u32,
    pub encoder_revolutions: u32,
    /// Output radians per encoder count (through the gear).
    pub rad_per_count: f64,
}

impl Default for DriveParams {
    fn default() -> Self {
        Self { rated_torque_mnm: 0, encoder_increments: 0, encoder_revolutions: 1, rad_per_count: 0.0 }
    }
}

/// Why a device cannot carry the axis.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Failure {
    NotCia402 {
        device_type: u32,
    },
    NoCyclicTorque {
        supported_modes: u32,
    },
    RatedTorqueZero,
    EncoderIncrementsZero,
    ModeNotTaken {
        mode: i8,
    },
    NotCia406 {
        device_type: u32,
    },
    Sdo(SdoError),
    /// The drive is in Fault when it should enable (with the EMCY code, if one came).
    InFault {
        emcy_code: Option<u16>,
    },
}

impl fmt::Display for Failure {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match *self {
            Self::NotCia402 { device_type } => write!(f, "device type 0x{device_type:08X} is not a CiA 402 drive"),
            Self::NoCyclicTorque { supported_modes } => {
                write!(f, "supported modes 0x{supported_modes:08X} lack cyclic synchronous torque")
            }
            Self::RatedTorqueZero => f.write_str("rated torque 0x6076 is 0"),
            Self::EncoderIncrementsZero => f.write_str("encoder increments 0x608F:1 is 0"),
            Self::ModeNotTaken { mode } => write!(f, "mode display 0x6061 = {mode} after writing 10 (CST)"),
            Self::NotCia406 { device_type } => write!(f, "device type 0x{device_type:08X} is not a CiA 406 encoder"),
            Self::Sdo(e) => write!(f, "{e}"),
            Self::InFault { emcy_code: Some(code) } => write!(
                f,
                "drive is in Fault (EMCY 0x{code:04X}: {}); clear it before starting",
                cia301::emcy_code_text(code)
            ),
            Self::InFault { emcy_code: None } => f.write_str("drive is in Fault; clear it before starting"),
        }
    }
}

/// A device failed its bring-up.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("bring-up: node {node}: {failure}")]
pub struct DeviceError {
    pub node: u8,
    pub failure: Failure,
}

/// Where the bring-up stood (for a timeout): each drive's step and CiA 402 state, and whether
/// the encoder's TPDO came.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Progress {
    drives: [Option<(u8, Step, State402)>; MAX_DRIVES],
    encoder_node: u8,
    encoder_seen: bool,
}

impl fmt::Display for Progress {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        for (node, step, state) in self.drives.iter().flatten() {
            write!(f, "node {node}: {step:?}, {}; ", state.name())?;
        }
        write!(f, "encoder node {}: {}", self.encoder_node, if self.encoder_seen { "ok" } else { "no TPDO" })
    }
}

/// Frames the bring-up wants sent, in order (at most one per device and call).
#[derive(Debug, Clone, Copy)]
pub struct Outbox {
    frames: [Frame; SLOTS],
    len: usize,
}

impl Default for Outbox {
    fn default() -> Self {
        Self { frames: [Frame { id: 0, len: 0, data: [0; 8] }; SLOTS], len: 0 }
    }
}

impl Outbox {
    fn push(&mut self, f: Frame) {
        if let Some(slot) = self.frames.get_mut(self.len) {
            *slot = f;
            self.len += 1;
        }
    }

    pub fn frames(&self) -> &[Frame] {
        &self.frames[..self.len]
    }
}

#[derive(Debug, Clone, Copy)]
struct Device {
    node: NodeId,
    steps: &'static [Step],
    at: usize,
    gear_ratio: f64,
    params: DriveParams,
}

impl Device {
    fn step(&self) -> Step {
        self.steps.get(self.at).copied().unwrap_or(Step::Done)
    }
}

/// The bring-up of one axis: its devices, their SDO clients and where each one is.
#[derive(Debug, Clone)]
pub struct BringUp {
    settings: Settings,
    devices: [Option<Device>; SLOTS],
    sdo: [Option<SdoClient>; SLOTS],
    replies: [Option<Result<SdoResponse, SdoError>>; SLOTS],
}

impl BringUp {
    /// `drives`: node id and gear ratio of each drive (at most MAX_DRIVES are taken).
    pub fn new(settings: Settings, drives: impl IntoIterator<Item = (NodeId, f64)>, encoder: NodeId) -> Self {
        let mut devices = [None; SLOTS];
        for (slot, (node, gear_ratio)) in devices.iter_mut().zip(drives).take(MAX_DRIVES) {
            *slot = Some(Device { node, steps: DRIVE_STEPS, at: 0, gear_ratio, params: DriveParams::default() });
        }
        devices[ENCODER] = Some(Device {
            node: encoder,
            steps: ENCODER_STEPS,
            at: 0,
            gear_ratio: 1.0,
            params: DriveParams::default(),
        });
        let sdo = std::array::from_fn(|i| devices[i].map(|d| SdoClient::new(d.node)));
        Self { settings, devices, sdo, replies: [None; SLOTS] }
    }

    /// `cmd` to every device, drives first.
    pub fn nmt(&self, cmd: NmtCommand) -> Outbox {
        let mut out = Outbox::default();
        for d in self.devices.iter().flatten() {
            out.push(cia301::encode_nmt(cmd, Some(d.node)));
        }
        out
    }

    /// An SDO reply from `node`, if it is one of ours (kept for the next [`BringUp::poll`]).
    pub fn on_sdo_frame(&mut self, node: u8, frame: &Frame) {
        let slot = self.sdo.iter().position(|c| c.as_ref().is_some_and(|c| c.node().get() == node));
        if let Some(slot) = slot
            && let Some(result) = self.sdo[slot].as_mut().and_then(|c| c.on_frame(frame))
        {
            self.replies[slot] = Some(result);
        }
    }

    /// One tick: take each device's reply, check it, and start its next transfer. The frames to
    /// send go to `out` (also those started before an error). True once every device is done.
    pub fn poll(&mut self, now_ns: u64, out: &mut Outbox) -> Result<bool, DeviceError> {
        let mut all_done = true;
        for slot in 0..SLOTS {
            let Some(d) = self.devices[slot] else { continue };
            if d.step() == Step::Done {
                continue;
            }
            all_done = false;
            let node = d.node.get();
            if let Some(result) = self.replies[slot].take() {
                let reply = result.map_err(|e| DeviceError { node, failure: Failure::Sdo(e) })?;
                self.accept(slot, reply).map_err(|failure| DeviceError { node, failure })?;
            }
            let Some(client) = self.sdo[slot].as_mut() else { continue };
            let busy = client.is_busy();
            if let Some(e) = client.poll_timeout(now_ns) {
                return Err(DeviceError { node, failure: Failure::Sdo(e) });
            }
            if !busy
                && self.replies[slot].is_none()
                && let Some(req) = self.devices[slot].and_then(|d| self.request(d.step()))
                && let Some(client) = self.sdo[slot].as_mut()
            {
                out.push(client.start(req, now_ns, SDO_TIMEOUT_NS));
            }
        }
        Ok(all_done)
    }

    /// What to send for `step`.
    fn request(&self, step: Step) -> Option<SdoRequest> {
        let s = &self.settings;
        Some(match step {
            Step::DeviceType | Step::EncoderDeviceType => SdoRequest::Upload { index: od::DEVICE_TYPE, sub: 0 },
            Step::SupportedModes => SdoRequest::Upload { index: od::SUPPORTED_MODES, sub: 0 },
            Step::RatedTorque => SdoRequest::Upload { index: od::RATED_TORQUE, sub: 0 },
            Step::EncoderIncrements => SdoRequest::Upload { index: od::POSITION_ENCODER_RESOLUTION, sub: 1 },
            Step::EncoderRevolutions => SdoRequest::Upload { index: od::POSITION_ENCODER_RESOLUTION, sub: 2 },
            Step::WriteMode => SdoRequest::download_i8(od::MODES_OF_OPERATION, 0, cia402::MODE_CST),
            Step::ReadMode => SdoRequest::Upload { index: od::MODES_DISPLAY, sub: 0 },
            Step::WriteConsumer => SdoRequest::download_u32(
                od::HEARTBEAT_CONSUMER,
                1,
                od::heartbeat_consumer_entry(s.master.get(), s.consumer_timeout_ms),
            ),
            Step::WriteAbortOption => SdoRequest::download_i16(od::ABORT_CONNECTION, 0, s.abort_option),
            Step::Done => return None,
        })
    }

    /// What the reply to the device's current step means: check it, keep what it says, go on.
    fn accept(&mut self, slot: usize, r: SdoResponse) -> Result<(), Failure> {
        let Some(d) = self.devices[slot].as_mut() else { return Ok(()) };
        let v = r.value_u32();
        let step = d.step();
        let p = &mut d.params;
        match step {
            Step::DeviceType if v & 0xFFFF != 402 => return Err(Failure::NotCia402 { device_type: v }),
            Step::SupportedModes if v & cia402::SUPPORTED_MODES_CST == 0 => {
                return Err(Failure::NoCyclicTorque { supported_modes: v });
            }
            Step::RatedTorque if v == 0 => return Err(Failure::RatedTorqueZero),
            Step::RatedTorque => p.rated_torque_mnm = v,
            Step::EncoderIncrements if v == 0 => return Err(Failure::EncoderIncrementsZero),
            Step::EncoderIncrements => p.encoder_increments = v,
            Step::EncoderRevolutions => {
                p.encoder_revolutions = v.max(1);
                p.rad_per_count = std::f64::consts::TAU * f64::from(p.encoder_revolutions)
                    / (f64::from(p.encoder_increments) * d.gear_ratio);
            }
            Step::ReadMode if v as u8 as i8 != cia402::MODE_CST => {
                return Err(Failure::ModeNotTaken { mode: v as u8 as i8 });
            }
            Step::EncoderDeviceType if !cia406::is_encoder_device_type(v) => {
                return Err(Failure::NotCia406 { device_type: v });
            }
            _ => {}
        }
        d.at += 1;
        Ok(())
    }

    /// What drive `i` said so far.
    pub fn params(&self, i: usize) -> Option<DriveParams> {
        self.devices.get(i).copied().flatten().map(|d| d.params)
    }

    /// The step device `slot` is at.
    pub fn step(&self, slot: usize) -> Step {
        self.devices.get(slot).copied().flatten().map_or(Step::Done, |d| d.step())
    }

    /// Where the bring-up stands, with each drive's CiA 402 state (drive order).
    pub fn progress(&self, states: [State402; MAX_DRIVES], encoder_seen: bool) -> Progress {
        let mut drives = [None; MAX_DRIVES];
        for (i, d) in self.devices.iter().take(MAX_DRIVES).enumerate() {
            drives[i] = d.map(|d| (d.node.get(), d.step(), states[i]));
        }
        let encoder_node = self.devices[ENCODER].map_or(0, |d| d.node.get());
        Progress { drives, encoder_node, encoder_seen }
    }

    /// The shutdown's undo: every drive stops consuming the daemon's heartbeat (whatever
    /// transfer was in flight is dropped).
    pub fn heartbeat_consumers_off(&mut self, now_ns: u64) -> Outbox {
        let mut out = Outbox::default();
        for c in self.sdo.iter_mut().take(MAX_DRIVES).flatten() {
            c.cancel();
            out.push(c.start(SdoRequest::download_u32(od::HEARTBEAT_CONSUMER, 1, 0), now_ns, SHUTDOWN_SDO_TIMEOUT_NS));
        }
        out
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use super::*;
    use tandem_drivers::cia301::SdoAbortCode;

    fn node(n: u8) -> NodeId {
        NodeId::new(n).unwrap()
    }

    fn bring_up(drives: &[u8]) -> BringUp {
        let s = Settings { master: node(100), consumer_timeout_ms: 250, abort_option: 1 };
        BringUp::new(s, drives.iter().map(|n| (node(*n), 2.0)), node(10))
    }

    /// What a well-behaved device answers at `step`.
    fn answer(step: Step) -> u32 {
        match step {
            Step::DeviceType => 0x0002_0192,
            Step::SupportedModes => cia402::SUPPORTED_MODES_CST,
            Step::RatedTorque => 2000,
            Step::EncoderIncrements => 4096,
            Step::EncoderRevolutions => 1,
            Step::ReadMode => cia402::MODE_CST as u8 as u32,
            Step::EncoderDeviceType => 0x0001_0196,
            _ => 0,
        }
    }

    /// The server's reply frame to a request frame `f` of `node` giving `value`.
    fn reply(node: u8, f: &Frame, value: u32) -> Frame {
        let resp = match cia301::decode_sdo_request(f.payload()).unwrap() {
            SdoRequest::Upload { index, sub } => SdoResponse::upload(index, sub, value, 4),
            SdoRequest::Download { index, sub, .. } | SdoRequest::Abort { index, sub, .. } => {
                SdoResponse::DownloadAck { index, sub }
            }
        };
        cia301::encode_sdo_response(NodeId::new(node).unwrap(), &resp)
    }

    fn node_of(f: &Frame) -> u8 {
        (f.standard_id().unwrap() - 0x600) as u8
    }

    #[test]
    fn every_device_walks_its_steps_and_the_drive_parameters_are_kept() {
        let mut b = bring_up(&[1, 2]);
        let nmt = b.nmt(NmtCommand::EnterPreOperational);
        assert_eq!(nmt.frames().len(), 3, "two drives and the encoder");
        let mut now = 0;
        let mut out = Outbox::default();
        let mut sent = 0;
        for _ in 0..20 {
            if b.poll(now, &mut out).unwrap() {
                break;
            }
            for f in out.frames() {
                let n = node_of(f);
                let slot = if n == 10 { ENCODER } else { usize::from(n - 1) };
                b.on_sdo_frame(n, &reply(n, f, answer(b.step(slot))));
                sent += 1;
            }
            out = Outbox::default();
            now += 1_000_000;
        }
        assert_eq!(sent, 2 * (DRIVE_STEPS.len() - 1) + 1);
        assert_eq!((b.step(0), b.step(1), b.step(ENCODER)), (Step::Done, Step::Done, Step::Done));
        let p = b.params(0).unwrap();
        assert_eq!((p.rated_torque_mnm, p.encoder_increments, p.encoder_revolutions), (2000, 4096, 1));
        assert!((p.rad_per_count - std::f64::consts::TAU / (4096.0 * 2.0)).abs() < 1e-15);
        assert_eq!(b.heartbeat_consumers_off(now).frames().len(), 2, "drives only");
    }

    #[test]
    fn a_wrong_reply_names_the_node_and_what_it_said() {
        let mut b = bring_up(&[3]);
        let mut out = Outbox::default();
        assert!(!b.poll(0, &mut out).unwrap());
        let drive = out.frames().iter().find(|f| node_of(f) == 3).unwrap();
        b.on_sdo_frame(3, &reply(3, drive, 0x0002_0191));
        let e = b.poll(1, &mut Outbox::default()).unwrap_err();
        assert_eq!(e, DeviceError { node: 3, failure: Failure::NotCia402 { device_type: 0x0002_0191 } });
        assert_eq!(e.to_string(), "bring-up: node 3: device type 0x00020191 is not a CiA 402 drive");
    }

    #[test]
    fn an_abort_or_a_silent_device_fails_its_step() {
        let mut b = bring_up(&[1]);
        let mut out = Outbox::default();
        b.poll(0, &mut out).unwrap();
        let abort = SdoResponse::Abort { index: od::DEVICE_TYPE, sub: 0, code: SdoAbortCode(0x0602_0000) };
        b.on_sdo_frame(1, &cia301::encode_sdo_response(node(1), &abort));
        let e = b.poll(1, &mut Outbox::default()).unwrap_err();
        assert!(matches!(e.failure, Failure::Sdo(SdoError::Aborted { .. })), "{e:?}");

        let mut b = bring_up(&[1]);
        b.poll(0, &mut Outbox::default()).unwrap();
        let e = b.poll(SDO_TIMEOUT_NS + 1, &mut Outbox::default()).unwrap_err();
        assert_eq!(e.failure, Failure::Sdo(SdoError::Timeout { index: od::DEVICE_TYPE, sub: 0 }));
    }

    #[test]
    fn progress_and_fault_text_read_as_before() {
        let b = bring_up(&[1, 2]);
        let mut states = [State402::NotReadyToSwitchOn; MAX_DRIVES];
        states[1] = State402::SwitchOnDisabled;
        assert_eq!(
            b.progress(states, false).to_string(),
            "node 1: DeviceType, not_ready_to_switch_on; node 2: DeviceType, switch_on_disabled; encoder node 10: no TPDO"
        );
        assert_eq!(Failure::InFault { emcy_code: None }.to_string(), "drive is in Fault; clear it before starting");
    }
}
