//! Records to message bytes: the JSON of the frame, cycle, event, command, refused-send and API
//! messages, in a fixed field order so the bytes are a pure function of the records. The frame
//! message is written by hand (the recorder bench shows it twice as fast as serde); the rest go
//! through serde. `/commands` messages also deserialize, for replay. Depends on [`super::schema`]
//! (the channel of each message) and the record types of telemetry.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::io;

use serde::{Deserialize, Serialize};
use tandem_drivers::Frame;
use tandem_drivers::frame::{EFF_MASK, ERR_FLAG, RTR_FLAG};

use super::schema::{ChannelIndex, device_keys};
use super::sink::ApiRecord;
use crate::control::{Assist, ControlParams};
use crate::telemetry::{
    Command, CommandRecord, CycleRecord, DriveCycle, Event, EventKind, FaultCode, FrameRecord, IdentityRecord,
    LiveParams, MAX_DRIVES, Mode, Record,
};

#[derive(Serialize)]
struct ApiMsg<'a> {
    t_ns: u64,
    conn: u64,
    uid: u32,
    gid: u32,
    pid: Option<i32>,
    request: &'a str,
    reply: &'a str,
    message: Option<&'a str>,
}

impl<'a> From<&'a ApiRecord> for ApiMsg<'a> {
    fn from(a: &'a ApiRecord) -> Self {
        Self {
            t_ns: a.t_ns,
            conn: a.conn,
            uid: a.uid,
            gid: a.gid,
            pid: a.pid,
            request: &a.request,
            reply: &a.reply,
            message: a.message.as_deref(),
        }
    }
}

/// Writes the `/api/requests` message of `a` into `out` (appended).
pub(super) fn encode_api(a: &ApiRecord, out: &mut Vec<u8>) -> serde_json::Result<()> {
    serde_json::to_writer(out, &ApiMsg::from(a))
}

/// The pairs of the `tandem.device` Metadata record of `r` (docs/recording.md): numbers in
/// hex as CANopen tools show them, and no key for an object the device does not have.
pub(crate) fn identity_metadata(r: &IdentityRecord) -> BTreeMap<String, String> {
    let id = &r.identity;
    let mut m = BTreeMap::new();
    let mut put = |k: &str, v: String| {
        m.insert(k.to_owned(), v);
    };
    put(device_keys::ROLE, id.role.name().to_owned());
    if let Some(i) = id.role.index() {
        put(device_keys::INDEX, i.to_string());
    }
    put(device_keys::NODE_ID, id.node_id.to_string());
    put(device_keys::T_NS, r.t_ns.to_string());
    put(device_keys::DEVICE_TYPE, format!("0x{:08X}", id.device_type));
    for (k, v) in [
        (device_keys::VENDOR_ID, id.vendor_id),
        (device_keys::PRODUCT_CODE, id.product_code),
        (device_keys::SERIAL_NUMBER, id.serial_number),
    ] {
        if let Some(v) = v {
            put(k, format!("0x{v:08X}"));
        }
    }
    if let Some(name) = id.name.text() {
        put(device_keys::DEVICE_NAME, name);
    }
    m
}

/// Turns records into message bytes, reusing its buffers.
#[derive(Debug, Default)]
pub(crate) struct Encoder {
    hex: String,
    text: String,
}

/// Appends `v` in decimal.
fn push_u64(out: &mut Vec<u8>, mut v: u64) {
    let mut buf = [0u8; 20];
    let mut i = buf.len();
    loop {
        i -= 1;
        buf[i] = b'0' + (v % 10) as u8;
        v /= 10;
        if v == 0 {
            break;
        }
    }
    out.extend_from_slice(&buf[i..]);
}

#[derive(Serialize)]
#[cfg(test)]
struct FrameMsg<'a> {
    t_ns: u64,
    direction: &'static str,
    id: u32,
    extended: bool,
    rtr: bool,
    error: bool,
    len: u8,
    data: &'a str,
    kernel_ts_ns: Option<u64>,
}

#[derive(Serialize)]
struct CycleMsg<'a> {
    cycle: u64,
    t_ns: u64,
    wake_late_ns: u64,
    compute_ns: u64,
    mode: &'static str,
    target_rad: f64,
    setpoint_rad: f64,
    output_rad: f64,
    delta_rad: f64,
    missed_frames: u32,
    /// Left out when 0, so that runs without late frames (every stepped run) are written as
    /// before and older recordings still verify byte for byte.
    #[serde(skip_serializing_if = "is_zero")]
    late_frames: u32,
    /// Left out when 0, for the same reason.
    #[serde(skip_serializing_if = "is_zero")]
    skipped_deadlines: u32,
    axis_state: &'static str,
    torque_difference_nm: f64,
    backlash_crossings: u64,
    preload_torque_nm: f64,
    preload_loss_w: f64,
    preload_energy_j: f64,
    ramping: bool,
    drives: &'a [DriveMsg],
}

#[derive(Serialize, Clone, Copy)]
struct DriveMsg {
    position_rad: f64,
    reference_rad: f64,
    eps_rad: f64,
    torque_cmd_nm: f64,
    torque_actual_nm: f64,
    state: &'static str,
    fresh: bool,
}

impl From<DriveCycle> for DriveMsg {
    fn from(d: DriveCycle) -> Self {
        Self {
            position_rad: d.position_rad,
            reference_rad: d.reference_rad,
            eps_rad: d.eps_rad,
            torque_cmd_nm: d.torque_cmd_nm,
            torque_actual_nm: d.torque_actual_nm,
            state: d.state.name(),
            fresh: d.fresh,
        }
    }
}

#[derive(Serialize)]
struct SendErrorMsg<'a> {
    t_ns: u64,
    reason: &'static str,
    id: u32,
    extended: bool,
    rtr: bool,
    error: bool,
    len: u8,
    data: &'a str,
}

/// A `/commands` message; read back by replay, so it also deserializes.
#[derive(Debug, Serialize, Deserialize, PartialEq)]
pub(crate) struct CommandMsg {
    pub t_ns: u64,
    pub command: String,
    pub target_rad: Option<f64>,
    pub velocity_limit_rad_s: Option<f64>,
    pub accel_limit_rad_s2: Option<f64>,
    /// move_at: the deadline it starts at, ns (null for other commands; absent in recordings
    /// made before it existed).
    #[serde(default)]
    pub start_ns: Option<u64>,
    pub mode: Option<Mode>,
    pub params: Option<ParamsMsg>,
}

/// [`LiveParams`], field for field.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq)]
pub(crate) struct ParamsMsg {
    mode: Mode,
    n_drives: usize,
    kp_nm_per_rad: f64,
    kd_nms_per_rad: f64,
    ki_single_nm_per_rad_s: f64,
    velocity_filter_hz: f64,
    eps_rad: [f64; MAX_DRIVES],
    alpha_per_s: f64,
    delta_limit_rad: f64,
    delta_kp: f64,
    delta_kd_s: f64,
    torque_limit_nm: [f64; MAX_DRIVES],
    velocity_limit_rad_s: f64,
    accel_limit_rad_s2: f64,
    position_min_rad: f64,
    position_max_rad: f64,
    in_position_rad: f64,
    following_error_limit_rad: f64,
    torque_difference_limit_nm: f64,
    /// Absent when every part is off (records from before it existed read as off).
    #[serde(default, skip_serializing_if = "Assist::is_off")]
    assist: Assist,
}

impl From<LiveParams> for ParamsMsg {
    fn from(lp: LiveParams) -> Self {
        let c = lp.control;
        Self {
            mode: c.mode,
            n_drives: c.n_drives,
            kp_nm_per_rad: c.kp_nm_per_rad,
            kd_nms_per_rad: c.kd_nms_per_rad,
            ki_single_nm_per_rad_s: c.ki_single_nm_per_rad_s,
            velocity_filter_hz: c.velocity_filter_hz,
            eps_rad: c.eps_rad,
            alpha_per_s: c.alpha_per_s,
            delta_limit_rad: c.delta_limit_rad,
            delta_kp: c.delta_kp,
            delta_kd_s: c.delta_kd_s,
            torque_limit_nm: c.torque_limit_nm,
            velocity_limit_rad_s: c.velocity_limit_rad_s,
            accel_limit_rad_s2: c.accel_limit_rad_s2,
            position_min_rad: c.position_min_rad,
            position_max_rad: c.position_max_rad,
            in_position_rad: lp.in_position_rad,
            following_error_limit_rad: lp.following_error_limit_rad,
            torque_difference_limit_nm: lp.torque_difference_limit_nm,
            assist: c.assist,
        }
    }
}

impl From<ParamsMsg> for LiveParams {
    fn from(p: ParamsMsg) -> Self {
        Self {
            control: ControlParams {
                mode: p.mode,
                n_drives: p.n_drives,
                kp_nm_per_rad: p.kp_nm_per_rad,
                kd_nms_per_rad: p.kd_nms_per_rad,
                ki_single_nm_per_rad_s: p.ki_single_nm_per_rad_s,
                velocity_filter_hz: p.velocity_filter_hz,
                eps_rad: p.eps_rad,
                alpha_per_s: p.alpha_per_s,
                delta_limit_rad: p.delta_limit_rad,
                delta_kp: p.delta_kp,
                delta_kd_s: p.delta_kd_s,
                torque_limit_nm: p.torque_limit_nm,
                velocity_limit_rad_s: p.velocity_limit_rad_s,
                accel_limit_rad_s2: p.accel_limit_rad_s2,
                position_min_rad: p.position_min_rad,
                position_max_rad: p.position_max_rad,
                assist: p.assist,
            },
            in_position_rad: p.in_position_rad,
            following_error_limit_rad: p.following_error_limit_rad,
            torque_difference_limit_nm: p.torque_difference_limit_nm,
        }
    }
}

impl CommandMsg {
    fn from_record(c: &CommandRecord) -> Self {
        let mut m = Self {
            t_ns: c.t_ns,
            command: String::new(),
            target_rad: None,
            velocity_limit_rad_s: None,
            accel_limit_rad_s2: None,
            start_ns: None,
            mode: None,
            params: None,
        };
        let name = match c.command {
            Command::Move { target_rad, velocity_limit_rad_s, accel_limit_rad_s2 } => {
                m.target_rad = Some(target_rad);
                m.velocity_limit_rad_s = Some(velocity_limit_rad_s);
                m.accel_limit_rad_s2 = Some(accel_limit_rad_s2);
                "move"
            }
            Command::MoveAt { target_rad, velocity_limit_rad_s, accel_limit_rad_s2, start_ns } => {
                m.target_rad = Some(target_rad);
                m.velocity_limit_rad_s = Some(velocity_limit_rad_s);
                m.accel_limit_rad_s2 = Some(accel_limit_rad_s2);
                m.start_ns = Some(start_ns);
                "move_at"
            }
            Command::Stop => "stop",
            Command::QuickStop => "quick_stop",
            Command::Enable => "enable",
            Command::Disable => "disable",
            Command::FaultReset => "fault_reset",
            Command::SetMode(mode) => {
                m.mode = Some(mode);
                "set_mode"
            }
            Command::SetParams(lp) => {
                m.params = Some(lp.into());
                "set_params"
            }
        };
        m.command.push_str(name);
        m
    }

    /// The command this message records (`None`: a name or a field this build does not know).
    pub(crate) fn command(&self) -> Option<Command> {
        Some(match self.command.as_str() {
            "move" => Command::Move {
                target_rad: self.target_rad?,
                velocity_limit_rad_s: self.velocity_limit_rad_s.unwrap_or(0.0),
                accel_limit_rad_s2: self.accel_limit_rad_s2.unwrap_or(0.0),
            },
            "move_at" => Command::MoveAt {
                target_rad: self.target_rad?,
                velocity_limit_rad_s: self.velocity_limit_rad_s.unwrap_or(0.0),
                accel_limit_rad_s2: self.accel_limit_rad_s2.unwrap_or(0.0),
                start_ns: self.start_ns?,
            },
            "stop" => Command::Stop,
            "quick_stop" => Command::QuickStop,
            "enable" => Command::Enable,
            "disable" => Command::Disable,
            "fault_reset" => Command::FaultReset,
            "set_mode" => Command::SetMode(self.mode?),
            "set_params" => Command::SetParams(self.params?.into()),
            _ => return None,
        })
    }
}

#[derive(Serialize)]
struct EventMsg<'a> {
    t_ns: u64,
    kind: &'static str,
    node_id: Option<u8>,
    code: Option<&'static str>,
    emcy_code: Option<u16>,
    emcy_register: Option<u8>,
    policy: Option<&'static str>,
    value: Option<f64>,
    target_rad: Option<f64>,
    message: &'a str,
}

impl Encoder {
    /// Writes `record`'s message into `out` (cleared first): its channel and log time, or
    /// `None` for a record that is no message (an identity: a Metadata record, see
    /// [`identity_metadata`]).
    pub(crate) fn encode(
        &mut self,
        record: &Record,
        out: &mut Vec<u8>,
    ) -> Result<Option<(ChannelIndex, u64)>, serde_json::Error> {
        out.clear();
        Ok(Some(match record {
            Record::Frame(f) => {
                self.encode_frame(f, out)?;
                (ChannelIndex::Frames, f.t_ns)
            }
            Record::Cycle(c) => {
                encode_cycle(c, out)?;
                (ChannelIndex::Cycle, c.t_ns)
            }
            Record::Event(e) => {
                self.encode_event(e, out)?;
                (ChannelIndex::Events, e.t_ns)
            }
            Record::Command(c) => {
                serde_json::to_writer(out, &CommandMsg::from_record(c))?;
                (ChannelIndex::Commands, c.t_ns)
            }
            Record::SendFailed(f) => {
                self.hex_of(&f.frame);
                let fr = &f.frame;
                let msg = SendErrorMsg {
                    t_ns: f.t_ns,
                    reason: f.error.name(),
                    id: fr.id & EFF_MASK,
                    extended: fr.is_extended(),
                    rtr: fr.id & RTR_FLAG != 0,
                    error: fr.id & ERR_FLAG != 0,
                    len: fr.len,
                    data: &self.hex,
                };
                serde_json::to_writer(out, &msg)?;
                (ChannelIndex::SendErrors, f.t_ns)
            }
            Record::Identity(_) => return Ok(None),
        }))
    }

    fn hex_of(&mut self, frame: &Frame) {
        const HEX: &[u8; 16] = b"0123456789ABCDEF";
        self.hex.clear();
        for &b in frame.payload() {
            self.hex.push(char::from(HEX[usize::from(b >> 4)]));
            self.hex.push(char::from(HEX[usize::from(b & 0x0F)]));
        }
    }

    /// The frame message, written by hand: it is most of the messages, and this is about
    /// twice as fast as serde for its nine fixed fields. The bytes are exactly serde's for
    /// [`FrameMsg`] (unit-tested), so files and replay comparisons do not change.
    fn encode_frame(&mut self, f: &FrameRecord, out: &mut Vec<u8>) -> serde_json::Result<()> {
        let frame: &Frame = &f.frame;
        self.hex_of(frame);
        let flag = |b: bool| if b { &b"true"[..] } else { &b"false"[..] };
        out.extend_from_slice(b"{\"t_ns\":");
        push_u64(out, f.t_ns);
        out.extend_from_slice(b",\"direction\":\"");
        out.extend_from_slice(f.direction.name().as_bytes());
        out.extend_from_slice(b"\",\"id\":");
        push_u64(out, u64::from(frame.id & EFF_MASK));
        out.extend_from_slice(b",\"extended\":");
        out.extend_from_slice(flag(frame.is_extended()));
        out.extend_from_slice(b",\"rtr\":");
        out.extend_from_slice(flag(frame.id & RTR_FLAG != 0));
        out.extend_from_slice(b",\"error\":");
        out.extend_from_slice(flag(frame.id & ERR_FLAG != 0));
        out.extend_from_slice(b",\"len\":");
        push_u64(out, u64::from(frame.len));
        out.extend_from_slice(b",\"data\":\"");
        out.extend_from_slice(self.hex.as_bytes());
        out.extend_from_slice(b"\",\"kernel_ts_ns\":");
        match f.kernel_ts_ns {
            Some(t) => push_u64(out, t),
            None => out.extend_from_slice(b"null"),
        }
        out.push(b'}');
        Ok(())
    }

    /// The frame message through serde: what [`Encoder::encode_frame`] must equal.
    #[cfg(test)]
    fn encode_frame_serde(&mut self, f: &FrameRecord, out: &mut Vec<u8>) -> serde_json::Result<()> {
        let frame: &Frame = &f.frame;
        self.hex_of(frame);
        let msg = FrameMsg {
            t_ns: f.t_ns,
            direction: f.direction.name(),
            // All identifier bits without the three flags, so any Frame value round-trips.
            id: frame.id & EFF_MASK,
            extended: frame.is_extended(),
            rtr: frame.id & RTR_FLAG != 0,
            error: frame.id & ERR_FLAG != 0,
            len: frame.len,
            data: &self.hex,
            kernel_ts_ns: f.kernel_ts_ns,
        };
        serde_json::to_writer(out, &msg)
    }

    fn encode_event(&mut self, e: &Event, out: &mut Vec<u8>) -> serde_json::Result<()> {
        self.text.clear();
        let mut emcy: Option<(u16, Option<u8>)> = None;
        let mut policy = None;
        let mut value = None;
        let (kind, node_id, code, target_rad) = match e.kind {
            EventKind::DrivesEnabled => {
                self.text.push_str("all drives in operation enabled");
                ("drives_enabled", None, None, None)
            }
            EventKind::DrivesDisabled => {
                self.text.push_str("drives disabled");
                ("drives_disabled", None, None, None)
            }
            EventKind::MoveAccepted { target_rad } => {
                // Writing to a String cannot fail.
                let _ = write!(self.text, "move to {target_rad:.6} rad accepted");
                ("move_accepted", None, None, Some(target_rad))
            }
            EventKind::Fault { node_id, code, policy: p } => {
                let _ = write!(self.text, "fault on node {node_id}: {}", fault_text(code));
                if let FaultCode::DriveFault { emcy_code } = code {
                    let _ = write!(
                        self.text,
                        " (EMCY 0x{emcy_code:04X}: {})",
                        tandem_drivers::cia301::emcy_code_text(emcy_code)
                    );
                    emcy = Some((emcy_code, None));
                }
                let _ = write!(self.text, "; policy {}", p.name());
                policy = Some(p.name());
                ("fault", Some(node_id), Some(code), None)
            }
            EventKind::Emcy { node_id, code, register } => {
                let _ = write!(
                    self.text,
                    "EMCY from node {node_id}: 0x{code:04X} ({}), error register 0x{register:02X}",
                    tandem_drivers::cia301::emcy_code_text(code)
                );
                emcy = Some((code, Some(register)));
                ("emcy", Some(node_id), None, None)
            }
            EventKind::TorqueDifference { torque_nm } => {
                let _ = write!(self.text, "torque difference between members {torque_nm:.3} N m is over its limit");
                value = Some(torque_nm);
                ("torque_difference", None, None, None)
            }
            EventKind::FaultReset => {
                self.text.push_str("fault reset requested; re-enabling through the CiA 402 sequence");
                ("fault_reset", None, None, None)
            }
            EventKind::ModeChanged { mode } => {
                let _ = write!(self.text, "mode is now {}", mode.name());
                ("mode_changed", None, None, None)
            }
            EventKind::ParamsChanged => {
                self.text.push_str("new gains and limits applied (reload)");
                ("params_changed", None, None, None)
            }
            EventKind::BusErrorFrame { class } => {
                let _ = write!(self.text, "CAN error frame, class 0x{class:03X}");
                value = Some(f64::from(class));
                ("bus_error_frame", None, None, None)
            }
            EventKind::LateFrames { node_id, cycles } => {
                let _ = write!(
                    self.text,
                    "TPDO from node {node_id} came after the receive window {cycles} cycles in a row; \
                     the control law runs on samples a cycle old (widen receive_window_us or lower the rate)"
                );
                value = Some(f64::from(cycles));
                ("late_frames", Some(node_id), None, None)
            }
            EventKind::RxDropped { total } => {
                let _ = write!(
                    self.text,
                    "the kernel dropped received frames before the control thread read them \
                     (its socket queue was full); {total} since the socket opened"
                );
                value = Some(total as f64);
                ("rx_dropped", None, None, None)
            }
            EventKind::Seated { node_id, backlash_rad } => {
                let _ = write!(
                    self.text,
                    "drive {node_id} referenced to the output encoder across its backlash of {:.3} deg",
                    backlash_rad.to_degrees()
                );
                value = Some(backlash_rad.to_degrees());
                ("seated", Some(node_id), None, None)
            }
            EventKind::RecordingFailed { errno } => {
                if errno == 0 {
                    self.text.push_str("recording failed (not an OS error); records were lost from here");
                } else {
                    let _ = write!(
                        self.text,
                        "recording failed: {}; records were lost from here",
                        io::Error::from_raw_os_error(errno)
                    );
                }
                value = Some(f64::from(errno));
                ("recording_failed", None, None, None)
            }
            EventKind::RecordingResumed { lost } => {
                let _ = write!(self.text, "recording resumed; {lost} records were lost");
                value = Some(lost as f64);
                ("recording_resumed", None, None, None)
            }
        };
        let emcy_code = emcy.map(|(c, _)| c);
        let emcy_register = emcy.and_then(|(_, r)| r);
        let msg = EventMsg {
            t_ns: e.t_ns,
            kind,
            node_id,
            code: code.map(FaultCode::name),
            emcy_code,
            emcy_register,
            policy,
            value,
            target_rad,
            message: &self.text,
        };
        serde_json::to_writer(out, &msg)
    }
}

fn is_zero(n: &u32) -> bool {
    *n == 0
}

fn encode_cycle(c: &CycleRecord, out: &mut Vec<u8>) -> serde_json::Result<()> {
    let drives = c.drives.map(DriveMsg::from);
    let n = usize::from(c.n_drives).min(drives.len());
    let msg = CycleMsg {
        cycle: c.cycle,
        t_ns: c.t_ns,
        wake_late_ns: c.wake_late_ns,
        compute_ns: c.compute_ns,
        mode: c.mode.name(),
        target_rad: c.target_rad,
        setpoint_rad: c.setpoint_rad,
        output_rad: c.output_rad,
        delta_rad: c.delta_rad,
        missed_frames: c.missed_frames,
        late_frames: c.late_frames,
        skipped_deadlines: c.skipped_deadlines,
        axis_state: c.axis_state.name(),
        torque_difference_nm: c.health.torque_difference_nm,
        backlash_crossings: c.health.backlash_crossings,
        preload_torque_nm: c.health.preload_torque_nm,
        preload_loss_w: c.health.preload_loss_w,
        preload_energy_j: c.health.preload_energy_j,
        ramping: c.ramping,
        drives: &drives[..n],
    };
    serde_json::to_writer(out, &msg)
}

fn fault_text(code: FaultCode) -> &'static str {
    match code {
        FaultCode::TpdoTimeout => "drive TPDO missing for too many cycles",
        FaultCode::EncoderTimeout => "output encoder TPDO missing for too many cycles",
        FaultCode::DriveFault { .. } => "drive reported Fault",
        FaultCode::UnexpectedState => "drive left operation enabled without being told to",
        FaultCode::BusOff => "CAN bus-off or interface down",
        FaultCode::TxQueueFull => "CAN transmit queue full",
        FaultCode::FollowingError => "following error above its limit",
        FaultCode::HeartbeatTimeout => "heartbeat not received within its timeout",
        FaultCode::EncoderMismatch => "output encoder disagrees with every actuator",
        FaultCode::ControlStalled => "control thread skipped too many deadlines in a row",
        FaultCode::Overspeed => "output faster than the overspeed limit",
        FaultCode::LawNotFinite => "control law gave a torque that is not a finite number",
        FaultCode::Rebooted => "member rebooted during the run (boot-up message)",
        FaultCode::NotOperational => "member's heartbeat left NMT operational during the run",
        FaultCode::ConfigurationFailed => "re-configuring the members after fault_reset failed",
        FaultCode::RobotStop => "another axis of the robot was stopped by a fault (robot policy stop_all)",
    }
}

#[cfg(test)]
// The workspace warns on unwrap/expect; a failing unwrap is how a test fails.
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use crate::recording::samples::sample_records;
    use crate::recording::schema::{CHANNELS, SCHEMA_COMMAND};
    use crate::telemetry::Direction;
    use tandem_drivers::frame::EFF_FLAG;

    #[test]
    fn the_hand_written_frame_message_is_byte_for_byte_serdes() {
        let mut rng = tandem_drivers::rng::SplitMix64::new(99);
        let mut enc = Encoder::default();
        let (mut a, mut b) = (Vec::new(), Vec::new());
        for k in 0..20_000u64 {
            let r = rng.next_u64();
            let flags = [0, EFF_FLAG, RTR_FLAG, ERR_FLAG, EFF_FLAG | RTR_FLAG][(r % 5) as usize];
            let id = if flags & EFF_FLAG != 0 { (r >> 8) as u32 & EFF_MASK } else { (r >> 8) as u32 & 0x7FF };
            let len = ((r >> 40) % 9) as u8;
            let frame = Frame { id: id | flags, len, data: ((r >> 3) ^ k).to_le_bytes() };
            let t_ns = match k % 4 {
                0 => 0,
                1 => u64::MAX,
                _ => rng.next_u64() >> (k % 60),
            };
            let f = FrameRecord {
                t_ns,
                direction: if k % 2 == 0 { Direction::Tx } else { Direction::Rx },
                frame,
                kernel_ts_ns: (k % 3 != 0).then(|| rng.next_u64() >> 1),
            };
            a.clear();
            b.clear();
            enc.encode_frame(&f, &mut a).unwrap();
            enc.encode_frame_serde(&f, &mut b).unwrap();
            assert_eq!(String::from_utf8_lossy(&a), String::from_utf8_lossy(&b));
        }
    }

    #[test]
    fn schemas_are_json_schemas_of_the_messages() {
        let mut enc = Encoder::default();
        let mut buf = Vec::new();
        let mut seen = [false; 3];
        for r in sample_records(100) {
            let (ch, _) = enc.encode(&r, &mut buf).unwrap().unwrap();
            let i = ch as usize;
            let msg: serde_json::Value = serde_json::from_slice(&buf).unwrap();
            let schema: serde_json::Value = serde_json::from_str(CHANNELS[i].2).unwrap();
            assert_eq!(schema["title"], CHANNELS[i].1);
            let props = schema["properties"].as_object().unwrap();
            let keys: Vec<&String> = msg.as_object().unwrap().keys().collect();
            let required: Vec<&str> =
                schema["required"].as_array().unwrap().iter().map(|v| v.as_str().unwrap()).collect();
            // Every property is required but the cycle's `late_frames`, written only when not 0.
            let optional: &[&str] = if ch == ChannelIndex::Cycle { &["late_frames", "skipped_deadlines"] } else { &[] };
            assert_eq!(required.len() + optional.len(), props.len());
            let mut want: Vec<&String> =
                props.keys().filter(|k| !optional.contains(&k.as_str()) || msg.get(k.as_str()).is_some()).collect();
            let mut got = keys.clone();
            want.sort();
            got.sort();
            assert_eq!(got, want, "{}", CHANNELS[i].0);
            if ch == ChannelIndex::Cycle
                && let Some(d) = msg["drives"].as_array().unwrap().first()
            {
                let item = props["drives"]["items"]["properties"].as_object().unwrap();
                let mut want: Vec<&String> = item.keys().collect();
                let mut got: Vec<&String> = d.as_object().unwrap().keys().collect();
                want.sort();
                got.sort();
                assert_eq!(got, want);
            }
            seen[i] = true;
        }
        assert_eq!(seen, [true; 3]);
    }

    #[test]
    fn frame_json_matches_the_documented_layout() {
        let mut enc = Encoder::default();
        let mut buf = Vec::new();
        let frame = Frame::new(0x181, &[0x01, 0xAB, 0x00]).unwrap();
        let r = Record::Frame(FrameRecord { t_ns: 42, direction: Direction::Rx, frame, kernel_ts_ns: None });
        enc.encode(&r, &mut buf).unwrap();
        assert_eq!(
            std::str::from_utf8(&buf).unwrap(),
            r#"{"t_ns":42,"direction":"rx","id":385,"extended":false,"rtr":false,"error":false,"len":3,"data":"01AB00","kernel_ts_ns":null}"#
        );
    }

    #[test]
    fn commands_and_refused_sends_have_their_channels() {
        use crate::telemetry::{CommandRecord, SendError, SendFailure};
        let params = LiveParams {
            control: ControlParams {
                mode: Mode::Preload,
                n_drives: 2,
                kp_nm_per_rad: 150.0,
                kd_nms_per_rad: 1.0 / 3.0,
                ki_single_nm_per_rad_s: 0.0,
                velocity_filter_hz: 200.0,
                eps_rad: [1e-3, -1e-3, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
                alpha_per_s: 2.5,
                delta_limit_rad: 0.01,
                delta_kp: 0.1,
                delta_kd_s: 0.01,
                torque_limit_nm: [5.0; MAX_DRIVES],
                velocity_limit_rad_s: 3.0,
                accel_limit_rad_s2: 30.0,
                position_min_rad: -1.0,
                position_max_rad: 1.0,
                assist: Assist::default(),
            },
            in_position_rad: 1e-4,
            following_error_limit_rad: 0.2,
            torque_difference_limit_nm: 4.0,
        };
        let commands = [
            Command::Move { target_rad: 0.1 + 0.2, velocity_limit_rad_s: 1.5, accel_limit_rad_s2: 0.0 },
            Command::MoveAt {
                target_rad: 0.5,
                velocity_limit_rad_s: 1.25,
                accel_limit_rad_s2: 9.5,
                start_ns: 1_234_567_890,
            },
            Command::Stop,
            Command::QuickStop,
            Command::Enable,
            Command::Disable,
            Command::FaultReset,
            Command::SetMode(Mode::Single),
            Command::SetParams(params),
        ];
        let mut enc = Encoder::default();
        let mut buf = Vec::new();
        let schema: serde_json::Value = serde_json::from_str(SCHEMA_COMMAND).unwrap();
        for (k, &command) in commands.iter().enumerate() {
            let (ch, t) =
                enc.encode(&Record::Command(CommandRecord { t_ns: k as u64, command }), &mut buf).unwrap().unwrap();
            assert_eq!((ch, t), (ChannelIndex::Commands, k as u64));
            let msg: CommandMsg = serde_json::from_slice(&buf).unwrap();
            assert_eq!(msg.command(), Some(command), "{}", String::from_utf8_lossy(&buf));
            let v: serde_json::Value = serde_json::from_slice(&buf).unwrap();
            let mut got: Vec<&String> = v.as_object().unwrap().keys().collect();
            let mut want: Vec<&String> = schema["properties"].as_object().unwrap().keys().collect();
            got.sort();
            want.sort();
            assert_eq!(got, want);
        }
        let frame = Frame::new(0x201, &[0x0F, 0x00, 0x10, 0x00]).unwrap();
        let r = Record::SendFailed(SendFailure { t_ns: 9, frame, error: SendError::TxQueueFull });
        assert_eq!(enc.encode(&r, &mut buf).unwrap(), Some((ChannelIndex::SendErrors, 9)));
        assert_eq!(
            std::str::from_utf8(&buf).unwrap(),
            r#"{"t_ns":9,"reason":"tx_queue_full","id":513,"extended":false,"rtr":false,"error":false,"len":4,"data":"0F001000"}"#
        );
    }
}
