//! CiA 402 drive profile: statusword, controlword, the power state machine, CST-mode PDOs.
//!
//! Frames tandem uses in cyclic synchronous torque mode (mode 10), little endian:
//!
//! ```text
//! RPDO1 200+id  DLC 4   | controlword 0x6040 u16 | target torque 0x6071 i16 (‰ of 0x6076) |
//! TPDO1 180+id  DLC 8   | statusword 0x6041 u16 | position actual 0x6064 i32 | torque actual 0x6077 i16 |
//! ```
//!
//! Statusword state decoding `(sw & mask) == value`: not ready 4F/00, switch on disabled 4F/40,
//! ready to switch on 6F/21, switched on 6F/23, operation enabled 6F/27, quick stop active 6F/07,
//! fault reaction active 4F/0F, fault 4F/08 (so 0x0237 is operation enabled).
//!
//! Controlword commands: shutdown 0x06, switch on 0x07, enable operation 0x0F, disable
//! operation 0x07, disable voltage 0x00, quick stop 0x02, fault reset = rising edge of bit 7.
//!
//! What a drive does. On start it passes through *not ready to switch on* to *switch on
//! disabled* by itself; the master then walks it 0x06 → *ready to switch on* → 0x07 →
//! *switched on* → 0x0F → *operation enabled*, and only there does the drive apply the target
//! torque. To stop, the master sends 0x06 (torque off at once) or quick stop 0x02 (the drive
//! brakes, then with quick-stop option 2 drops to *switch on disabled*). On an error the drive
//! enters *fault reaction active*, sends an EMCY, removes torque and settles in *fault*; it
//! leaves *fault* only on a 0→1 edge of controlword bit 7, to *switch on disabled*, and must
//! then be enabled again from the start. Loss of the master (heartbeat timeout or NMT leaving
//! operational) triggers the 0x6007 abort-connection reaction ([`AbortConnectionOption`]).

use crate::cia301::{DecodeError, cob, expect_len, take};
use crate::frame::Frame;
use crate::units::{EncoderCounts, NodeId, PerMille};

/// The CiA 402 power state machine states, decoded from the statusword.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum State402 {
    #[default]
    NotReadyToSwitchOn,
    SwitchOnDisabled,
    ReadyToSwitchOn,
    SwitchedOn,
    OperationEnabled,
    QuickStopActive,
    FaultReactionActive,
    Fault,
}

impl State402 {
    /// Stable snake_case name used in status JSON and recordings.
    pub fn name(self) -> &'static str {
        match self {
            Self::NotReadyToSwitchOn => "not_ready_to_switch_on",
            Self::SwitchOnDisabled => "switch_on_disabled",
            Self::ReadyToSwitchOn => "ready_to_switch_on",
            Self::SwitchedOn => "switched_on",
            Self::OperationEnabled => "operation_enabled",
            Self::QuickStopActive => "quick_stop_active",
            Self::FaultReactionActive => "fault_reaction_active",
            Self::Fault => "fault",
        }
    }

    /// True in the two fault states.
    pub fn is_fault(self) -> bool {
        matches!(self, Self::Fault | Self::FaultReactionActive)
    }
}

// ---------------------------------------------------------------------------------------------
// Statusword

/// Statusword 0x6041.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub struct Statusword(pub u16);

impl Statusword {
    pub const READY_TO_SWITCH_ON: u16 = 1 << 0;
    pub const SWITCHED_ON: u16 = 1 << 1;
    pub const OPERATION_ENABLED: u16 = 1 << 2;
    pub const FAULT: u16 = 1 << 3;
    pub const VOLTAGE_ENABLED: u16 = 1 << 4;
    /// Quick stop bit: **0 = quick stop active**.
    pub const QUICK_STOP: u16 = 1 << 5;
    pub const SWITCH_ON_DISABLED: u16 = 1 << 6;
    pub const WARNING: u16 = 1 << 7;
    pub const REMOTE: u16 = 1 << 9;
    pub const TARGET_REACHED: u16 = 1 << 10;
    pub const INTERNAL_LIMIT: u16 = 1 << 11;
    /// CSx modes: the drive follows the command value.
    pub const FOLLOWS_COMMAND: u16 = 1 << 12;

    /// The power state, by the mask table of CiA 402.
    pub fn state(self) -> Result<State402, DecodeError> {
        let sw = self.0;
        Ok(match (sw & 0x4F, sw & 0x6F) {
            (0x00, _) => State402::NotReadyToSwitchOn,
            (0x40, _) => State402::SwitchOnDisabled,
            (0x0F, _) => State402::FaultReactionActive,
            (0x08, _) => State402::Fault,
            (_, 0x21) => State402::ReadyToSwitchOn,
            (_, 0x23) => State402::SwitchedOn,
            (_, 0x27) => State402::OperationEnabled,
            (_, 0x07) => State402::QuickStopActive,
            _ => return Err(DecodeError::InvalidState402(sw)),
        })
    }

    /// A canonical statusword for a state: the state bits, voltage enabled where the power
    /// stage is live, quick stop bit 5 set except in quick stop active, remote bit 9 set.
    pub fn for_state(state: State402) -> Statusword {
        let bits = match state {
            State402::NotReadyToSwitchOn => 0x0000,
            State402::SwitchOnDisabled => 0x0040,
            State402::ReadyToSwitchOn => 0x0031,
            State402::SwitchedOn => 0x0033,
            State402::OperationEnabled => 0x0037,
            State402::QuickStopActive => 0x0017,
            State402::FaultReactionActive => 0x001F,
            State402::Fault => 0x0008,
        };
        Statusword(bits | Self::REMOTE)
    }

    fn bit(self, b: u16) -> bool {
        self.0 & b != 0
    }
    pub fn fault(self) -> bool {
        self.bit(Self::FAULT)
    }
    pub fn warning(self) -> bool {
        self.bit(Self::WARNING)
    }
    pub fn voltage_enabled(self) -> bool {
        self.bit(Self::VOLTAGE_ENABLED)
    }
    /// True when quick stop is *not* active (bit 5 set).
    pub fn quick_stop_released(self) -> bool {
        self.bit(Self::QUICK_STOP)
    }
    pub fn remote(self) -> bool {
        self.bit(Self::REMOTE)
    }
    pub fn target_reached(self) -> bool {
        self.bit(Self::TARGET_REACHED)
    }
    pub fn internal_limit(self) -> bool {
        self.bit(Self::INTERNAL_LIMIT)
    }
    pub fn follows_command(self) -> bool {
        self.bit(Self::FOLLOWS_COMMAND)
    }

    /// This statusword with `bits` set or cleared.
    pub fn with(self, bits: u16, on: bool) -> Statusword {
        Statusword(if on { self.0 | bits } else { self.0 & !bits })
    }
}

// ---------------------------------------------------------------------------------------------
// Controlword

/// Controlword 0x6040.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub struct Controlword(pub u16);

impl Controlword {
    pub const SHUTDOWN: Controlword = Controlword(0x0006);
    pub const SWITCH_ON: Controlword = Controlword(0x0007);
    pub const ENABLE_OPERATION: Controlword = Controlword(0x000F);
    pub const DISABLE_OPERATION: Controlword = Controlword(0x0007);
    pub const DISABLE_VOLTAGE: Controlword = Controlword(0x0000);
    pub const QUICK_STOP: Controlword = Controlword(0x0002);
    pub const FAULT_RESET: Controlword = Controlword(0x0080);

    pub const BIT_FAULT_RESET: u16 = 1 << 7;
    pub const BIT_HALT: u16 = 1 << 8;

    /// The command encoded by the low bits, by the CiA 402 masks. Bit 7 set reads as
    /// [`Command402::FaultReset`] (the edge is the state machine's business). Switch on and
    /// disable operation share their bits; this returns [`Command402::SwitchOn`] and the
    /// state decides which it is.
    pub fn command(self) -> Option<Command402> {
        let cw = self.0;
        if cw & 0x0080 != 0 {
            Some(Command402::FaultReset)
        } else if cw & 0x0082 == 0x0000 {
            Some(Command402::DisableVoltage)
        } else if cw & 0x0086 == 0x0002 {
            Some(Command402::QuickStop)
        } else if cw & 0x0087 == 0x0006 {
            Some(Command402::Shutdown)
        } else if cw & 0x008F == 0x0007 {
            Some(Command402::SwitchOn)
        } else if cw & 0x008F == 0x000F {
            Some(Command402::EnableOperation)
        } else {
            None
        }
    }

    pub fn fault_reset_bit(self) -> bool {
        self.0 & Self::BIT_FAULT_RESET != 0
    }
    pub fn halt(self) -> bool {
        self.0 & Self::BIT_HALT != 0
    }
}

/// Device control commands.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Command402 {
    Shutdown,
    SwitchOn,
    EnableOperation,
    /// Same bits as [`Command402::SwitchOn`]; it means "disable operation" in operation enabled.
    DisableOperation,
    DisableVoltage,
    QuickStop,
    FaultReset,
}

impl Command402 {
    pub fn controlword(self) -> Controlword {
        match self {
            Self::Shutdown => Controlword::SHUTDOWN,
            Self::SwitchOn => Controlword::SWITCH_ON,
            Self::EnableOperation => Controlword::ENABLE_OPERATION,
            Self::DisableOperation => Controlword::DISABLE_OPERATION,
            Self::DisableVoltage => Controlword::DISABLE_VOLTAGE,
            Self::QuickStop => Controlword::QUICK_STOP,
            Self::FaultReset => Controlword::FAULT_RESET,
        }
    }
}

/// The controlword that moves a drive one step toward *operation enabled* (`want_enabled`) or
/// toward torque off (`!want_enabled`: *ready to switch on* from the switched-on states, else
/// *switch on disabled*).
///
/// From *fault* this gives disable voltage: a fault is never reset automatically; use
/// [`fault_reset_sequence`] when the operator asks for it. From *quick stop active* it gives
/// disable voltage too (transition 12), after which enabling starts over.
pub fn next_controlword(state: State402, want_enabled: bool) -> Controlword {
    use State402::*;
    match (state, want_enabled) {
        (SwitchOnDisabled, true) => Controlword::SHUTDOWN,
        (ReadyToSwitchOn, true) => Controlword::SWITCH_ON,
        (SwitchedOn | OperationEnabled, true) => Controlword::ENABLE_OPERATION,
        (ReadyToSwitchOn | SwitchedOn | OperationEnabled, false) => Controlword::SHUTDOWN,
        (NotReadyToSwitchOn | SwitchOnDisabled | QuickStopActive | FaultReactionActive | Fault, _) => {
            Controlword::DISABLE_VOLTAGE
        }
    }
}

/// The two controlwords, sent on consecutive cycles, that make the 0→1 edge of bit 7 which
/// resets a fault.
pub fn fault_reset_sequence() -> [Controlword; 2] {
    [Controlword::DISABLE_VOLTAGE, Controlword::FAULT_RESET]
}

// ---------------------------------------------------------------------------------------------
// Modes and options

pub const MODE_NONE: i8 = 0;
pub const MODE_PP: i8 = 1;
pub const MODE_VL: i8 = 2;
pub const MODE_PV: i8 = 3;
pub const MODE_TQ: i8 = 4;
pub const MODE_HOMING: i8 = 6;
pub const MODE_IP: i8 = 7;
pub const MODE_CSP: i8 = 8;
pub const MODE_CSV: i8 = 9;
pub const MODE_CST: i8 = 10;

/// 0x6502 supported drive modes bits.
pub const SUPPORTED_MODES_PP: u32 = 0x001;
pub const SUPPORTED_MODES_VL: u32 = 0x002;
pub const SUPPORTED_MODES_PV: u32 = 0x004;
pub const SUPPORTED_MODES_TQ: u32 = 0x008;
pub const SUPPORTED_MODES_HOMING: u32 = 0x020;
pub const SUPPORTED_MODES_IP: u32 = 0x040;
pub const SUPPORTED_MODES_CSP: u32 = 0x080;
pub const SUPPORTED_MODES_CSV: u32 = 0x100;
pub const SUPPORTED_MODES_CST: u32 = 0x200;

/// 0x6007 abort connection option code: what the drive does when it loses the master.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum AbortConnectionOption {
    NoAction,
    /// Raise a fault (runs the 0x605E fault reaction).
    FaultSignal,
    DisableVoltage,
    QuickStop,
    /// Negative values.
    Manufacturer(i16),
    /// Values above 3 are reserved.
    Reserved(i16),
}

impl AbortConnectionOption {
    pub fn from_raw(v: i16) -> Self {
        match v {
            0 => Self::NoAction,
            1 => Self::FaultSignal,
            2 => Self::DisableVoltage,
            3 => Self::QuickStop,
            v if v < 0 => Self::Manufacturer(v),
            v => Self::Reserved(v),
        }
    }

    pub fn raw(self) -> i16 {
        match self {
            Self::NoAction => 0,
            Self::FaultSignal => 1,
            Self::DisableVoltage => 2,
            Self::QuickStop => 3,
            Self::Manufacturer(v) | Self::Reserved(v) => v,
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Device-side state machine

/// The drive's side of the power state machine, as the emulator runs it.
///
/// Quick stop follows option code 2: the drive brakes in *quick stop active* and [`tick`]
/// (called when braking is done, or every cycle) takes it on to *switch on disabled*.
///
/// [`tick`]: DriveStateMachine::tick
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DriveStateMachine {
    state: State402,
    /// Bit 7 of the last controlword, for the fault-reset edge.
    last_reset_bit: bool,
}

impl Default for DriveStateMachine {
    fn default() -> Self {
        Self::new()
    }
}

impl DriveStateMachine {
    /// A drive just powered up: transitions 0 and 1 have happened, so *switch on disabled*.
    pub fn new() -> Self {
        Self { state: State402::SwitchOnDisabled, last_reset_bit: false }
    }

    pub fn state(&self) -> State402 {
        self.state
    }

    pub fn statusword(&self) -> Statusword {
        Statusword::for_state(self.state)
    }

    /// Only *operation enabled* applies torque.
    pub fn torque_enabled(&self) -> bool {
        self.state == State402::OperationEnabled
    }

    /// Apply a received controlword (transitions 2..12 and 15).
    pub fn on_controlword(&mut self, cw: u16) {
        use State402::*;
        let reset_bit = cw & Controlword::BIT_FAULT_RESET != 0;
        let edge = reset_bit && !self.last_reset_bit;
        self.last_reset_bit = reset_bit;

        // Outside Fault, bit 7 carries no command; read the rest of the word.
        let cmd = Controlword(cw & !Controlword::BIT_FAULT_RESET).command();
        self.state = match (self.state, cmd) {
            (Fault, _) if edge => SwitchOnDisabled, // 15
            (Fault | FaultReactionActive | NotReadyToSwitchOn, _) => self.state,
            (SwitchOnDisabled, Some(Command402::Shutdown)) => ReadyToSwitchOn, // 2
            (ReadyToSwitchOn, Some(Command402::SwitchOn)) => SwitchedOn,       // 3
            (ReadyToSwitchOn, Some(Command402::EnableOperation)) => OperationEnabled, // 3 + 4
            (SwitchedOn, Some(Command402::EnableOperation)) => OperationEnabled, // 4
            (OperationEnabled, Some(Command402::SwitchOn | Command402::DisableOperation)) => SwitchedOn, // 5
            (SwitchedOn | OperationEnabled, Some(Command402::Shutdown)) => ReadyToSwitchOn, // 6, 8
            (ReadyToSwitchOn | SwitchedOn, Some(Command402::DisableVoltage | Command402::QuickStop)) => {
                SwitchOnDisabled // 7, 10
            }
            (OperationEnabled, Some(Command402::DisableVoltage)) => SwitchOnDisabled, // 9
            (OperationEnabled, Some(Command402::QuickStop)) => QuickStopActive,       // 11
            (QuickStopActive, Some(Command402::DisableVoltage)) => SwitchOnDisabled,  // 12
            (s, _) => s,
        };
    }

    /// An error was detected (transition 13): *fault reaction active*, unless already faulted.
    pub fn raise_fault(&mut self) {
        if !self.state.is_fault() {
            self.state = State402::FaultReactionActive;
        }
    }

    /// Finish the timed transitions: fault reaction done → *fault* (14); quick stop ramp done
    /// → *switch on disabled* (quick stop option 2).
    pub fn tick(&mut self) {
        self.state = match self.state {
            State402::FaultReactionActive => State402::Fault,
            State402::QuickStopActive => State402::SwitchOnDisabled,
            s => s,
        };
    }

    /// The 0x6007 "disable voltage" reaction: as if the master sent disable voltage.
    pub fn disable_voltage(&mut self) {
        use State402::*;
        if matches!(self.state, ReadyToSwitchOn | SwitchedOn | OperationEnabled | QuickStopActive) {
            self.state = SwitchOnDisabled;
        }
    }

    /// The 0x6007 "quick stop" reaction: as if the master sent quick stop.
    pub fn quick_stop(&mut self) {
        use State402::*;
        self.state = match self.state {
            OperationEnabled => QuickStopActive,
            ReadyToSwitchOn | SwitchedOn => SwitchOnDisabled,
            s => s,
        };
    }

    /// Apply an abort-connection option (0x6007) after losing the master.
    pub fn abort_connection(&mut self, option: AbortConnectionOption) {
        match option {
            AbortConnectionOption::FaultSignal => self.raise_fault(),
            AbortConnectionOption::DisableVoltage => self.disable_voltage(),
            AbortConnectionOption::QuickStop => self.quick_stop(),
            AbortConnectionOption::NoAction
            | AbortConnectionOption::Manufacturer(_)
            | AbortConnectionOption::Reserved(_) => {}
        }
    }
}

// ---------------------------------------------------------------------------------------------
// CST PDOs

/// RPDO1 in CST mode: master → drive, 0x200+id, 4 bytes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub struct DriveRpdo {
    pub controlword: u16,
    pub target_torque: PerMille,
}

impl DriveRpdo {
    pub fn encode(&self, node: NodeId) -> Frame {
        let [c0, c1] = self.controlword.to_le_bytes();
        let [t0, t1] = self.target_torque.0.to_le_bytes();
        Frame::with_data(cob::RPDO1 + node.cob(), [c0, c1, t0, t1])
    }

    pub fn decode(payload: &[u8]) -> Result<DriveRpdo, DecodeError> {
        expect_len(payload, "drive RPDO1", "4", |n| n == 4)?;
        Ok(DriveRpdo {
            controlword: u16::from_le_bytes(take::<2>(payload, 0)),
            target_torque: PerMille(i16::from_le_bytes(take::<2>(payload, 2))),
        })
    }
}

/// TPDO1 in CST mode: drive → master, 0x180+id, 8 bytes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub struct DriveTpdo {
    pub statusword: u16,
    pub position: EncoderCounts,
    pub torque: PerMille,
}

impl DriveTpdo {
    pub fn encode(&self, node: NodeId) -> Frame {
        let [s0, s1] = self.statusword.to_le_bytes();
        let [p0, p1, p2, p3] = self.position.0.to_le_bytes();
        let [t0, t1] = self.torque.0.to_le_bytes();
        Frame::with_data(cob::TPDO1 + node.cob(), [s0, s1, p0, p1, p2, p3, t0, t1])
    }

    pub fn decode(payload: &[u8]) -> Result<DriveTpdo, DecodeError> {
        expect_len(payload, "drive TPDO1", "8", |n| n == 8)?;
        Ok(DriveTpdo {
            statusword: u16::from_le_bytes(take::<2>(payload, 0)),
            position: EncoderCounts(i32::from_le_bytes(take::<4>(payload, 2))),
            torque: PerMille(i16::from_le_bytes(take::<2>(payload, 6))),
        })
    }

    pub fn status(&self) -> Statusword {
        Statusword(self.statusword)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const ALL: [State402; 8] = [
        State402::NotReadyToSwitchOn,
        State402::SwitchOnDisabled,
        State402::ReadyToSwitchOn,
        State402::SwitchedOn,
        State402::OperationEnabled,
        State402::QuickStopActive,
        State402::FaultReactionActive,
        State402::Fault,
    ];

    #[test]
    fn statusword_0237_is_operation_enabled() {
        assert_eq!(Statusword(0x0237).state(), Ok(State402::OperationEnabled));
        assert_eq!(Statusword::for_state(State402::OperationEnabled), Statusword(0x0237));
        assert_eq!(Statusword(0x0250).state(), Ok(State402::SwitchOnDisabled));
        assert_eq!(Statusword(0x0221).state(), Ok(State402::ReadyToSwitchOn));
        assert_eq!(Statusword(0x0233).state(), Ok(State402::SwitchedOn));
        assert_eq!(Statusword(0x0217).state(), Ok(State402::QuickStopActive));
        assert_eq!(Statusword(0x0008).state(), Ok(State402::Fault));
        assert_eq!(Statusword(0x001F).state(), Ok(State402::FaultReactionActive));
        assert_eq!(Statusword(0x0000).state(), Ok(State402::NotReadyToSwitchOn));
        assert_eq!(Statusword(0x0001).state(), Err(DecodeError::InvalidState402(1)));
        for s in ALL {
            assert_eq!(Statusword::for_state(s).state(), Ok(s), "{}", s.name());
            assert!(Statusword::for_state(s).remote());
        }
        let sw = Statusword(0x0237 | Statusword::WARNING | Statusword::TARGET_REACHED);
        assert!(sw.warning() && sw.target_reached() && sw.voltage_enabled() && !sw.fault());
        assert!(!sw.internal_limit() && sw.quick_stop_released());
        assert!(Statusword(0x0008).fault());
    }

    #[test]
    fn controlword_commands() {
        assert_eq!(Controlword(0x0006).command(), Some(Command402::Shutdown));
        assert_eq!(Controlword(0x000E).command(), Some(Command402::Shutdown));
        assert_eq!(Controlword(0x0007).command(), Some(Command402::SwitchOn));
        assert_eq!(Controlword(0x000F).command(), Some(Command402::EnableOperation));
        assert_eq!(Controlword(0x0000).command(), Some(Command402::DisableVoltage));
        assert_eq!(Controlword(0x000D).command(), Some(Command402::DisableVoltage));
        assert_eq!(Controlword(0x0002).command(), Some(Command402::QuickStop));
        assert_eq!(Controlword(0x000B).command(), Some(Command402::QuickStop));
        assert_eq!(Controlword(0x0080).command(), Some(Command402::FaultReset));
        assert_eq!(Controlword(0x008F).command(), Some(Command402::FaultReset));
        assert_eq!(Command402::DisableOperation.controlword(), Controlword::SWITCH_ON);
    }

    #[test]
    fn master_walks_the_drive_to_enabled_and_back() {
        let mut d = DriveStateMachine::new();
        assert_eq!(d.state(), State402::SwitchOnDisabled);
        let mut steps = Vec::new();
        for _ in 0..5 {
            let cw = next_controlword(d.statusword().state().unwrap(), true);
            d.on_controlword(cw.0);
            steps.push(cw.0);
        }
        assert_eq!(steps, [0x06, 0x07, 0x0F, 0x0F, 0x0F]);
        assert!(d.torque_enabled());
        d.on_controlword(next_controlword(d.state(), false).0);
        assert_eq!(d.state(), State402::ReadyToSwitchOn);
        assert!(!d.torque_enabled());
        assert_eq!(next_controlword(State402::Fault, true), Controlword::DISABLE_VOLTAGE);
        assert_eq!(next_controlword(State402::QuickStopActive, true), Controlword::DISABLE_VOLTAGE);
        assert_eq!(next_controlword(State402::SwitchOnDisabled, false), Controlword::DISABLE_VOLTAGE);
    }

    #[test]
    fn drive_transitions() {
        let enabled = || {
            let mut d = DriveStateMachine::new();
            d.on_controlword(0x06);
            d.on_controlword(0x0F); // 3 + 4
            assert_eq!(d.state(), State402::OperationEnabled);
            d
        };
        let mut d = enabled();
        d.on_controlword(0x07);
        assert_eq!(d.state(), State402::SwitchedOn, "5");
        d.on_controlword(0x00);
        assert_eq!(d.state(), State402::SwitchOnDisabled, "10");

        let mut d = enabled();
        d.on_controlword(0x00);
        assert_eq!(d.state(), State402::SwitchOnDisabled, "9");

        let mut d = enabled();
        d.on_controlword(0x02);
        assert_eq!(d.state(), State402::QuickStopActive, "11");
        d.on_controlword(0x0F);
        assert_eq!(d.state(), State402::QuickStopActive, "no transition 16 with option 2");
        d.on_controlword(0x00);
        assert_eq!(d.state(), State402::SwitchOnDisabled, "12");

        let mut d = enabled();
        d.quick_stop();
        assert_eq!(d.state(), State402::QuickStopActive);
        d.tick();
        assert_eq!(d.state(), State402::SwitchOnDisabled);

        let mut d = enabled();
        d.abort_connection(AbortConnectionOption::from_raw(2));
        assert_eq!(d.state(), State402::SwitchOnDisabled);
        let mut d = enabled();
        d.abort_connection(AbortConnectionOption::from_raw(0));
        assert_eq!(d.state(), State402::OperationEnabled);
        assert_eq!(AbortConnectionOption::from_raw(-5), AbortConnectionOption::Manufacturer(-5));
        assert_eq!(AbortConnectionOption::from_raw(7).raw(), 7);
    }

    #[test]
    fn fault_needs_a_rising_edge() {
        let mut d = DriveStateMachine::new();
        d.on_controlword(0x80); // bit 7 high before the fault
        d.raise_fault();
        assert_eq!(d.state(), State402::FaultReactionActive);
        d.on_controlword(0x80);
        assert_eq!(d.state(), State402::FaultReactionActive, "no reset while reacting");
        d.tick();
        assert_eq!(d.state(), State402::Fault);
        d.on_controlword(0x80);
        assert_eq!(d.state(), State402::Fault, "held bit 7 is no edge");
        d.on_controlword(0x0F);
        assert_eq!(d.state(), State402::Fault);
        for cw in fault_reset_sequence() {
            d.on_controlword(cw.0);
        }
        assert_eq!(d.state(), State402::SwitchOnDisabled);
        d.raise_fault();
        d.tick();
        d.abort_connection(AbortConnectionOption::FaultSignal);
        assert_eq!(d.state(), State402::Fault);
    }

    #[test]
    fn pdo_bytes() {
        let n = NodeId::new(1).unwrap();
        let r = DriveRpdo { controlword: 0x000F, target_torque: PerMille(-123) };
        let f = r.encode(n);
        assert_eq!(format!("{f:?}"), "201#0F0085FF");
        assert_eq!(DriveRpdo::decode(f.payload()), Ok(r));
        assert!(DriveRpdo::decode(&[0; 8]).is_err());

        let t = DriveTpdo { statusword: 0x0237, position: EncoderCounts(-2), torque: PerMille(500) };
        let f = t.encode(n);
        assert_eq!(format!("{f:?}"), "181#3702FEFFFFFFF401");
        assert_eq!(DriveTpdo::decode(f.payload()), Ok(t));
        assert_eq!(t.status().state(), Ok(State402::OperationEnabled));
        assert!(matches!(DriveTpdo::decode(&[0; 4]), Err(DecodeError::Length { got: 4, .. })));
    }
}
