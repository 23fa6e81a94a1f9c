//! The tandemd socket API, typed once: what `tandemd` answers and `tandemctl` reads.
//!
//! Newline-delimited JSON over a Unix stream socket, described in `docs/api.md` (tested against
//! these types by `tests/api_doc.rs`). The daemon's server (`tandem_daemon::api`) and every
//! client use the same serde types, so a field is spelt in one place.
//!
//! Must not depend on anything but serde, serde_json and thiserror: `tandemctl` is built from
//! this crate without the daemon, tokio, mcap or plotters.

pub mod client;
pub mod config_view;
pub mod evaluate;
pub mod reply;
pub mod request;
pub mod status;

pub use client::{ApiError, CLIENT_TIMEOUT, Client, check_ok};
pub use config_view::ConfigJson;
pub use reply::{ErrorBody, ErrorReply, error_reply, ok_reply};
pub use request::{CalibrateRequest, EpsRequest, Request, Unit};
pub use status::{Event, EventKind, EventMessage, Status, StreamMessage, Telemetry};

/// Socket path of the embedded default config, and `tandemctl`'s default.
pub const DEFAULT_SOCKET_PATH: &str = "/tmp/tandem/tandemd.sock";
/// Wire protocol version, reported by `version`. Bump it when a reply field changes meaning or
/// disappears; adding fields or commands does not bump it.
pub const PROTOCOL_VERSION: u32 = 1;
/// Longest request line accepted, newline excluded.
pub const MAX_LINE_BYTES: usize = 64 * 1024;
/// Output-encoder resolution a client assumes when the config does not say (2^17 counts).
pub const OUTPUT_COUNTS_PER_REV: f64 = 131_072.0;
/// The fastest telemetry the API can send: its timer ticks at 1 ms at best.
pub const MAX_TELEMETRY_HZ: f64 = 1000.0;

/// Error codes, a stable contract (see `docs/api.md`).
pub mod code {
    pub const BAD_JSON: &str = "bad_json";
    pub const BAD_REQUEST: &str = "bad_request";
    pub const UNKNOWN_CMD: &str = "unknown_cmd";
    pub const OUT_OF_RANGE: &str = "out_of_range";
    pub const NOT_ENABLED: &str = "not_enabled";
    pub const BAD_STATE: &str = "bad_state";
    pub const FORBIDDEN: &str = "forbidden";
    pub const BUSY: &str = "busy";
    pub const TOO_LARGE: &str = "too_large";
    /// A calibration file was refused (unreadable, another axis, values out of range...).
    pub const BAD_FILE: &str = "bad_file";
    /// Every code, for documentation tests.
    pub const ALL: &[&str] = &[
        BAD_JSON,
        BAD_REQUEST,
        UNKNOWN_CMD,
        OUT_OF_RANGE,
        NOT_ENABLED,
        BAD_STATE,
        FORBIDDEN,
        BUSY,
        TOO_LARGE,
        BAD_FILE,
    ];
}

/// Every command, with whether it needs command access. [`Request`] has one variant per name.
pub const COMMANDS: &[(&str, bool)] = &[
    ("move", true),
    ("stop", true),
    ("quick_stop", true),
    ("enable", true),
    ("disable", true),
    ("fault_reset", true),
    ("set_mode", true),
    ("status", false),
    ("subscribe", false),
    ("unsubscribe", false),
    ("config", false),
    ("version", false),
    ("calibrate", true),
    ("calibration_status", false),
    ("calibration_cancel", true),
    ("calibration_load", true),
    ("move_together", true),
];

/// Whether `cmd` commands the axis (needs command access); `None` for an unknown name.
pub fn needs_command(cmd: &str) -> Option<bool> {
    COMMANDS.iter().find(|(name, _)| *name == cmd).map(|&(_, needs)| needs)
}

/// Parses an angle with a unit into radians: `30deg`, `30 deg`, `30°`, `-5.5deg`, `0.52rad`.
pub fn parse_angle(s: &str) -> Result<f64, String> {
    let t = s.trim();
    let (number, to_rad): (&str, fn(f64) -> f64) = if let Some(n) = t.strip_suffix("deg") {
        (n, f64::to_radians)
    } else if let Some(n) = t.strip_suffix('°') {
        (n, f64::to_radians)
    } else if let Some(n) = t.strip_suffix("rad") {
        (n, |x| x)
    } else if t.parse::<f64>().is_ok() {
        return Err("give a unit: 30deg or 0.52rad".into());
    } else {
        return Err(format!("cannot read angle {t:?}: expected a number and a unit, like 30deg or 0.52rad"));
    };
    let number = number.trim_end();
    // f64::from_str also takes "inf" and "NaN"; an angle must be finite.
    match number.parse::<f64>() {
        Ok(v) if v.is_finite() => Ok(to_rad(v)),
        _ => Err(format!("cannot read angle {t:?}: expected a number and a unit, like 30deg or 0.52rad")),
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn parse_angle_units() {
        let close = |a: f64, b: f64| (a - b).abs() < 1e-12;
        assert!(close(parse_angle("30deg").unwrap(), 30f64.to_radians()));
        assert!(close(parse_angle("30 deg").unwrap(), 30f64.to_radians()));
        assert!(close(parse_angle("30°").unwrap(), 30f64.to_radians()));
        assert!(close(parse_angle(" -5.5deg ").unwrap(), (-5.5f64).to_radians()));
        assert!(close(parse_angle("0.52rad").unwrap(), 0.52));
        assert!(close(parse_angle("1e-3 rad").unwrap(), 0.001));
        assert_eq!(parse_angle("30").unwrap_err(), "give a unit: 30deg or 0.52rad");
        for bad in ["", "deg", "abc", "30 grad", "infdeg", "NaN rad", "3 0deg"] {
            assert!(parse_angle(bad).is_err(), "{bad:?}");
        }
    }

    #[test]
    fn commands_and_needs_command() {
        assert_eq!(needs_command("move"), Some(true));
        assert_eq!(needs_command("status"), Some(false));
        assert_eq!(needs_command("launch"), None);
    }
}
