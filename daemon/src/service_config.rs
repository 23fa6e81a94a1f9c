//! The `[api]` and `[realtime]` sections of the config: who may use the socket, and how the
//! control thread is scheduled. Parsed strictly like the rest (see `config.rs`).

use serde::Deserialize;
use tandem_drivers::config_text::SpannedError;

/// `[api]`.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawApi {}

/// `[realtime]`.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawRealtime {}

/// `[api]`, validated.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ApiConfig {}

/// `[realtime]`, validated.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RealtimeConfig {}

impl RawApi {
    pub fn validate(&self) -> Result<ApiConfig, SpannedError> {
        Ok(ApiConfig {})
    }
}

impl RawRealtime {
    pub fn validate(&self) -> Result<RealtimeConfig, SpannedError> {
        Ok(RealtimeConfig {})
    }
}
