//! What a recording is made of: the topics, the JSON schemas of their messages, the order of
//! the channels in every file and the names of the Metadata records. Both the writing side and
//! the reading side ([`super::reader`]) use these; this part depends on nothing else.

/// Topic of the CAN frame channel.
pub const TOPIC_FRAMES: &str = "/can/frames";
/// Topic of the control cycle channel.
pub const TOPIC_CYCLE: &str = "/control/cycle";
/// Topic of the event channel.
pub const TOPIC_EVENTS: &str = "/events";
/// Topic of the command channel.
pub const TOPIC_COMMANDS: &str = "/commands";
/// Topic of the channel of frames the bus refused.
pub const TOPIC_SEND_ERRORS: &str = "/can/send_errors";
/// Topic of the API request log: who asked for what, and the answer.
pub const TOPIC_API: &str = "/api/requests";
/// Name of the MCAP Metadata record holding the run's metadata pairs.
pub const METADATA_NAME: &str = "tandem";

/// Metadata key every segment carries since the emulator's default profile became
/// `out_of_box`: what a `[plant]` without `profile` in its `config_toml` means. A recording
/// without it is older, and its plant's devices were the `convenient` ones
/// (`replay::recorded_config_text`).
pub const PROFILE_DEFAULT_KEY: &str = "plant_profile_default";

/// Name of the MCAP Metadata record the recorder writes last, with its counts.
pub const STATS_METADATA_NAME: &str = "tandem_stats";

/// Name of the MCAP Metadata records of the devices' identities: one per device each time its
/// bring-up has read it (again after a re-configuration), and the latest of each again at the
/// start of every later segment. Keys in [`device_keys`].
pub const DEVICE_METADATA_NAME: &str = "tandem.device";

/// The keys of a [`DEVICE_METADATA_NAME`] record. The numbers other than `index`, `node_id`
/// and `t_ns` are hex (`0x00544E44`); a key is missing when the device has no such object.
pub mod device_keys {
    /// `drive` or `encoder`.
    pub const ROLE: &str = "role";
    /// The drive's index in the configuration, from 0 (drives only).
    pub const INDEX: &str = "index";
    pub const NODE_ID: &str = "node_id";
    /// Daemon clock when bring-up had read it, ns.
    pub const T_NS: &str = "t_ns";
    /// 0x1000.
    pub const DEVICE_TYPE: &str = "device_type";
    /// 0x1018:1.
    pub const VENDOR_ID: &str = "vendor_id";
    /// 0x1018:2.
    pub const PRODUCT_CODE: &str = "product_code";
    /// 0x1018:4.
    pub const SERIAL_NUMBER: &str = "serial_number";
    /// 0x1008, as text.
    pub const DEVICE_NAME: &str = "device_name";
}

const SCHEMA_FRAME: &str = r#"{
  "title": "tandem.CanFrame",
  "description": "One classic CAN frame sent (tx) or received (rx) by tandemd.",
  "type": "object",
  "properties": {
    "t_ns": {"type": "integer", "minimum": 0, "description": "Daemon clock when the frame was sent or taken off the bus, ns"},
    "direction": {"type": "string", "enum": ["tx", "rx"]},
    "id": {"type": "integer", "minimum": 0, "maximum": 536870911, "description": "Identifier without the EFF/RTR/ERR flag bits"},
    "extended": {"type": "boolean", "description": "29-bit identifier"},
    "rtr": {"type": "boolean", "description": "Remote frame"},
    "error": {"type": "boolean", "description": "Error frame"},
    "len": {"type": "integer", "minimum": 0, "maximum": 255, "description": "Data length code (0..=8 on a valid frame)"},
    "data": {"type": "string", "pattern": "^([0-9A-F]{2}){0,8}$", "description": "Payload bytes, upper-case hex"},
    "kernel_ts_ns": {"type": ["integer", "null"], "minimum": 0, "description": "Kernel receive timestamp (CLOCK_REALTIME), ns, where SocketCAN gave one"}
  },
  "required": ["t_ns", "direction", "id", "extended", "rtr", "error", "len", "data", "kernel_ts_ns"]
}"#;

const SCHEMA_CYCLE: &str = r#"{
  "title": "tandem.Cycle",
  "description": "One control cycle of tandemd. Non-finite numbers are written as null.",
  "type": "object",
  "properties": {
    "cycle": {"type": "integer", "minimum": 0, "description": "Cycle counter"},
    "t_ns": {"type": "integer", "minimum": 0, "description": "Daemon clock at the cycle's deadline, ns"},
    "wake_late_ns": {"type": "integer", "minimum": 0, "description": "How late the thread woke after the deadline, ns"},
    "compute_ns": {"type": "integer", "minimum": 0, "description": "Wake-up to last RPDO sent, ns"},
    "mode": {"type": "string", "enum": ["single", "preload", "preload_bias"]},
    "target_rad": {"type": ["number", "null"], "description": "Commanded final target y*, rad"},
    "setpoint_rad": {"type": ["number", "null"], "description": "Profiled setpoint this cycle, rad"},
    "output_rad": {"type": ["number", "null"], "description": "Output encoder position, rad"},
    "delta_rad": {"type": ["number", "null"], "description": "Preload offset delta, rad"},
    "missed_frames": {"type": "integer", "minimum": 0, "description": "TPDOs that did not arrive in this cycle's window"},
    "late_frames": {"type": "integer", "minimum": 0, "description": "TPDOs of the previous cycle that came after its window, taken before this cycle's SYNC (each was counted in that cycle's missed_frames); absent when 0"},
    "skipped_deadlines": {"type": "integer", "minimum": 0, "description": "Deadlines after this one that had passed too when the control thread woke for it: never run, the drives saw no SYNC or RPDO for them (the next cycle's t_ns is that many periods further on); absent when 0"},
    "axis_state": {"type": "string", "enum": ["starting", "enabling", "enabled", "degraded", "holding", "faulted", "disabling", "shutting_down", "disabled"]},
    "torque_difference_nm": {"type": ["number", "null"], "description": "Largest minus smallest actual torque of the active members, N m"},
    "backlash_crossings": {"type": "integer", "minimum": 0, "description": "Torque sign changes of members since start"},
    "preload_torque_nm": {"type": ["number", "null"], "description": "Torque the members spend against each other, N m"},
    "preload_loss_w": {"type": ["number", "null"], "description": "Copper loss of the preload torque, W"},
    "preload_energy_j": {"type": ["number", "null"], "description": "Integral of the preload loss since start, J"},
    "ramping": {"type": "boolean", "description": "A ramp's torque slew limit was on this cycle"},
    "drives": {
      "type": "array",
      "maxItems": 8,
      "description": "One entry per drive, in configuration order",
      "items": {
        "type": "object",
        "properties": {
          "position_rad": {"type": ["number", "null"], "description": "Output-referred actuator position, rad"},
          "reference_rad": {"type": ["number", "null"], "description": "Reference given to this actuator's loop, rad"},
          "eps_rad": {"type": ["number", "null"], "description": "Calibration offset eps_i, rad"},
          "torque_cmd_nm": {"type": ["number", "null"], "description": "Torque commanded this cycle, output-referred, N m"},
          "torque_actual_nm": {"type": ["number", "null"], "description": "Torque the drive reported, output-referred, N m"},
          "state": {"type": "string", "enum": ["not_ready_to_switch_on", "switch_on_disabled", "ready_to_switch_on", "switched_on", "operation_enabled", "quick_stop_active", "fault_reaction_active", "fault"]},
          "fresh": {"type": "boolean", "description": "The drive's TPDO arrived in this cycle's window"}
        },
        "required": ["position_rad", "reference_rad", "eps_rad", "torque_cmd_nm", "torque_actual_nm", "state", "fresh"]
      }
    }
  },
  "required": ["cycle", "t_ns", "wake_late_ns", "compute_ns", "mode", "target_rad", "setpoint_rad", "output_rad", "delta_rad", "missed_frames", "axis_state", "torque_difference_nm", "backlash_crossings", "preload_torque_nm", "preload_loss_w", "preload_energy_j", "ramping", "drives"]
}"#;

const SCHEMA_EVENT: &str = r#"{
  "title": "tandem.Event",
  "description": "Something notable that happened to the axis.",
  "type": "object",
  "properties": {
    "t_ns": {"type": "integer", "minimum": 0, "description": "Daemon clock, ns"},
    "kind": {"type": "string", "enum": ["drives_enabled", "drives_disabled", "move_accepted", "fault", "emcy", "torque_difference", "fault_reset", "mode_changed", "params_changed", "bus_error_frame", "late_frames", "rx_dropped", "seated", "recording_failed", "recording_resumed"]},
    "node_id": {"type": ["integer", "null"], "minimum": 0, "maximum": 255, "description": "Node concerned"},
    "code": {"type": ["string", "null"], "enum": ["tpdo_timeout", "encoder_timeout", "drive_fault", "unexpected_state", "bus_off", "tx_queue_full", "following_error", "heartbeat_timeout", "encoder_mismatch", "control_stalled", "overspeed", "law_not_finite", "rebooted", "not_operational", "configuration_failed", "robot_stop", null]},
    "emcy_code": {"type": ["integer", "null"], "minimum": 0, "maximum": 65535, "description": "EMCY error code"},
    "emcy_register": {"type": ["integer", "null"], "minimum": 0, "maximum": 255, "description": "EMCY error register (0x1001)"},
    "policy": {"type": ["string", "null"], "enum": ["stop_all", "degrade", "hold", null], "description": "What the axis did about a fault"},
    "value": {"type": ["number", "null"], "description": "Torque difference (N m), error-frame class, frames dropped so far (rx_dropped), backlash in degrees (seated), errno (recording_failed) or records lost (recording_resumed), where the kind has one"},
    "target_rad": {"type": ["number", "null"], "description": "Accepted move target, rad"},
    "message": {"type": "string", "description": "One line for people"}
  },
  "required": ["t_ns", "kind", "node_id", "code", "emcy_code", "emcy_register", "policy", "value", "target_rad", "message"]
}"#;

pub(super) const SCHEMA_COMMAND: &str = r#"{
  "title": "tandem.Command",
  "description": "A command the control thread took (from the API, a reload, or its own shutdown), whether it changed anything or not.",
  "type": "object",
  "properties": {
    "t_ns": {"type": "integer", "minimum": 0, "description": "Daemon clock when the control thread took the command, ns"},
    "command": {"type": "string", "enum": ["move", "move_at", "stop", "quick_stop", "enable", "disable", "fault_reset", "set_mode", "set_params"]},
    "target_rad": {"type": ["number", "null"], "description": "move: target, rad"},
    "velocity_limit_rad_s": {"type": ["number", "null"], "description": "move: velocity limit, rad/s (0 or less = the axis default)"},
    "accel_limit_rad_s2": {"type": ["number", "null"], "description": "move: acceleration limit, rad/s^2 (0 or less = the axis default)"},
    "start_ns": {"type": ["integer", "null"], "minimum": 0, "description": "move_at (a coordinated move's share): the first deadline it runs at, daemon clock, ns; null for other commands (absent in recordings before it)"},
    "mode": {"type": ["string", "null"], "enum": ["single", "preload", "preload_bias", null], "description": "set_mode: the mode asked for"},
    "params": {"type": ["object", "null"], "description": "set_params: the control law's gains and limits (every field of ControlParams), in_position_rad, following_error_limit_rad, torque_difference_limit_nm"}
  },
  "required": ["t_ns", "command", "target_rad", "velocity_limit_rad_s", "accel_limit_rad_s2", "mode", "params"]
}"#;

const SCHEMA_API: &str = r#"{
  "title": "tandem.ApiRequest",
  "description": "A request a client sent over tandemd's socket that commands the axis or was refused, with the client's credentials and the reply. Status queries are not logged.",
  "type": "object",
  "properties": {
    "t_ns": {"type": "integer", "minimum": 0, "description": "CLOCK_MONOTONIC when the request was answered (the daemon clock)"},
    "conn": {"type": "integer", "minimum": 1, "description": "Connection number, counted from 1 since the daemon started"},
    "uid": {"type": "integer", "minimum": 0, "description": "Peer uid (SO_PEERCRED)"},
    "gid": {"type": "integer", "minimum": 0, "description": "Peer primary gid"},
    "pid": {"type": ["integer", "null"], "description": "Peer process id, where the kernel gave one"},
    "request": {"type": "string", "description": "The request line as received (cut at 1024 bytes)"},
    "reply": {"type": "string", "description": "ok, or the error code of the reply"},
    "message": {"type": ["string", "null"], "description": "The error message of a refused request"}
  },
  "required": ["t_ns", "conn", "uid", "gid", "pid", "request", "reply", "message"]
}"#;

const SCHEMA_SEND_ERROR: &str = r#"{
  "title": "tandem.SendError",
  "description": "A frame tandemd tried to send and the bus refused; it is not in /can/frames.",
  "type": "object",
  "properties": {
    "t_ns": {"type": "integer", "minimum": 0, "description": "Daemon clock when the send was tried, ns"},
    "reason": {"type": "string", "enum": ["tx_queue_full", "bus_off", "other"], "description": "tx_queue_full: ENOBUFS; bus_off: bus-off or interface down"},
    "id": {"type": "integer", "minimum": 0, "maximum": 536870911, "description": "Identifier without the EFF/RTR/ERR flag bits"},
    "extended": {"type": "boolean"},
    "rtr": {"type": "boolean"},
    "error": {"type": "boolean"},
    "len": {"type": "integer", "minimum": 0, "maximum": 255},
    "data": {"type": "string", "pattern": "^([0-9A-F]{2}){0,8}$", "description": "Payload bytes, upper-case hex"}
  },
  "required": ["t_ns", "reason", "id", "extended", "rtr", "error", "len", "data"]
}"#;

/// The channels, in the order they are added to each file.
pub(crate) const CHANNELS: [(&str, &str, &str); N_CHANNELS] = [
    (TOPIC_FRAMES, "tandem.CanFrame", SCHEMA_FRAME),
    (TOPIC_CYCLE, "tandem.Cycle", SCHEMA_CYCLE),
    (TOPIC_EVENTS, "tandem.Event", SCHEMA_EVENT),
    (TOPIC_COMMANDS, "tandem.Command", SCHEMA_COMMAND),
    (TOPIC_SEND_ERRORS, "tandem.SendError", SCHEMA_SEND_ERROR),
    (TOPIC_API, "tandem.ApiRequest", SCHEMA_API),
];

pub(crate) const N_CHANNELS: usize = 6;

/// Index of a channel in [`CHANNELS`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum ChannelIndex {
    Frames = 0,
    Cycle = 1,
    Events = 2,
    Commands = 3,
    SendErrors = 4,
    Api = 5,
}

/// Kind of a channel: which records it holds and which schema it has.
impl ChannelIndex {
    /// Every kind, in [`CHANNELS`] order.
    pub(crate) const ALL: [ChannelIndex; N_CHANNELS] = [
        ChannelIndex::Frames,
        ChannelIndex::Cycle,
        ChannelIndex::Events,
        ChannelIndex::Commands,
        ChannelIndex::SendErrors,
        ChannelIndex::Api,
    ];

    /// The schema name and JSON schema of this kind's channels.
    pub(crate) fn schema(self) -> (&'static str, &'static str) {
        let (_, name, schema) = CHANNELS[self as usize];
        (name, schema)
    }

    /// The one-axis topic of this kind (`/can/frames`, ...), which a robot file's topic of the
    /// same kind ends with.
    pub(crate) fn one_axis_topic(self) -> &'static str {
        CHANNELS[self as usize].0
    }
}

/// One channel of a file: its topic and kind.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) struct ChannelSpec {
    pub(crate) topic: String,
    pub(crate) kind: ChannelIndex,
}

/// The six channels of a one-axis file, in their order.
pub(crate) fn one_axis_channels() -> Vec<ChannelSpec> {
    ChannelIndex::ALL.iter().map(|&kind| ChannelSpec { topic: kind.one_axis_topic().to_owned(), kind }).collect()
}

// ---- robot files: several axes on several buses (docs/recording.md, "Robot recordings")

/// Metadata keys of a robot recording's `tandem` record, besides `version`, `clock`,
/// `config_source` and `segment`. Its presence ([`robot_keys::LAYOUT`] = `robot`) tells a robot
/// file from a one-axis one; a robot file has no `config_toml`.
pub mod robot_keys {
    /// `robot`.
    pub const LAYOUT: &str = "layout";
    /// The robot file's text, verbatim.
    pub const ROBOT_TOML: &str = "robot_toml";
    /// `[robot] on_fault`: `stop_all` or `own_axis`.
    pub const ON_FAULT: &str = "robot_on_fault";
    /// The buses' names, in config order, comma-separated.
    pub const BUSES: &str = "buses";
    /// The axes' names, in config order, comma-separated.
    pub const AXES: &str = "axes";

    /// `bus.<name>.interface`: the bus's SocketCAN interface; absent for an embedded bus.
    pub fn bus_interface(bus: &str) -> String {
        format!("bus.{bus}.interface")
    }
    /// `axis.<name>.bus`: the name of the bus the axis is on.
    pub fn axis_bus(axis: &str) -> String {
        format!("axis.{axis}.bus")
    }
    /// `axis.<name>.config_toml`: the axis's effective one-axis config, verbatim.
    pub fn axis_config(axis: &str) -> String {
        format!("axis.{axis}.config_toml")
    }
}

/// The `tandem.device` key naming the axis a device belongs to (robot files only).
pub const DEVICE_AXIS_KEY: &str = "axis";

/// A robot file's topic of `kind` for bus or axis `owner`: `/<owner>` and the one-axis topic
/// (`/sim0/can/frames`, `/wrist/control/cycle`, `/wrist/events`, `/wrist/commands`,
/// `/wrist/can/send_errors`). The API log stays `/api/requests`; the recorder's own events
/// (write failures) are on `/events`.
pub fn robot_topic(owner: &str, kind_topic: &str) -> String {
    format!("/{owner}{kind_topic}")
}

/// Bus `bus`'s frame topic in a robot file.
pub fn bus_frames_topic(bus: &str) -> String {
    robot_topic(bus, TOPIC_FRAMES)
}

/// A robot file's channels: per bus its frames, per axis its cycles, events, commands and
/// refused sends, then the recorder's `/events` and `/api/requests`. Refused if two topics
/// would be the same (an axis and a bus may share a name; their topics differ).
pub(crate) fn robot_channels(buses: &[&str], axes: &[&str]) -> Result<Vec<ChannelSpec>, String> {
    let mut out: Vec<ChannelSpec> = Vec::new();
    for b in buses {
        out.push(ChannelSpec { topic: bus_frames_topic(b), kind: ChannelIndex::Frames });
    }
    for a in axes {
        for kind in [ChannelIndex::Cycle, ChannelIndex::Events, ChannelIndex::Commands, ChannelIndex::SendErrors] {
            out.push(ChannelSpec { topic: robot_topic(a, kind.one_axis_topic()), kind });
        }
    }
    out.push(ChannelSpec { topic: TOPIC_EVENTS.to_owned(), kind: ChannelIndex::Events });
    out.push(ChannelSpec { topic: TOPIC_API.to_owned(), kind: ChannelIndex::Api });
    let mut seen = std::collections::BTreeSet::new();
    for c in &out {
        if !seen.insert(c.topic.as_str()) {
            return Err(format!("two channels would both be {}", c.topic));
        }
    }
    Ok(out)
}

/// The channels a file with these `tandem` metadata pairs has: a robot file's
/// ([`robot_channels`]), else the one-axis six.
pub(crate) fn channels_of(metadata: &std::collections::BTreeMap<String, String>) -> Vec<ChannelSpec> {
    if metadata.get(robot_keys::LAYOUT).map(String::as_str) != Some("robot") {
        return one_axis_channels();
    }
    let list = |k: &str| -> Vec<String> {
        metadata.get(k).map(|v| v.split(',').filter(|s| !s.is_empty()).map(str::to_owned).collect()).unwrap_or_default()
    };
    let (buses, axes) = (list(robot_keys::BUSES), list(robot_keys::AXES));
    let b: Vec<&str> = buses.iter().map(String::as_str).collect();
    let a: Vec<&str> = axes.iter().map(String::as_str).collect();
    robot_channels(&b, &a).unwrap_or_else(|_| one_axis_channels())
}

#[cfg(test)]
// The workspace warns on unwrap/expect; a failing unwrap is how a test fails.
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    #[test]
    fn channel_indexes_name_their_channels() {
        let all = [
            (ChannelIndex::Frames, TOPIC_FRAMES),
            (ChannelIndex::Cycle, TOPIC_CYCLE),
            (ChannelIndex::Events, TOPIC_EVENTS),
            (ChannelIndex::Commands, TOPIC_COMMANDS),
            (ChannelIndex::SendErrors, TOPIC_SEND_ERRORS),
            (ChannelIndex::Api, TOPIC_API),
        ];
        assert_eq!(all.len(), N_CHANNELS);
        for (ch, topic) in all {
            assert_eq!(CHANNELS[ch as usize].0, topic);
            let schema: serde_json::Value = serde_json::from_str(CHANNELS[ch as usize].2).unwrap();
            assert_eq!(schema["title"], CHANNELS[ch as usize].1);
        }
    }
}
