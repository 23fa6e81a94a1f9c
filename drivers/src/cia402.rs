//! CiA 402 drive profile: statusword, controlword, the state machine, CST-mode PDOs.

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
}
