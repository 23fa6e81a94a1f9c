//! `[recording]`: segment rotation and retention of the recording (docs/recording.md), parsed
//! and validated like the rest of the config. Depends on nothing in the daemon but the config's
//! error helper.

use serde::Deserialize;
use tandem_drivers::config_text::SpannedError;

use super::err;

/// `[recording]`: how the recording in `daemon.recording_dir` is split into segments and how
/// many of them are kept (docs/recording.md). Integers; 0 turns a limit off.
#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct RawRecording {
    rotate_bytes: Option<toml::Spanned<i64>>,
    rotate_s: Option<toml::Spanned<i64>>,
    keep_files: Option<toml::Spanned<i64>>,
    keep_bytes: Option<toml::Spanned<i64>>,
    retry_ms: Option<toml::Spanned<i64>>,
}

/// `[recording]`, validated. `None` = no limit.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RecordingConfig {
    /// A new segment once the current one holds this many bytes.
    pub rotate_bytes: Option<u64>,
    /// A new segment once the current one spans this long.
    pub rotate_s: Option<u64>,
    /// Segments of this run's recording kept, the current one included.
    pub keep_files: Option<u64>,
    /// Bytes of this run's recording kept.
    pub keep_bytes: Option<u64>,
    /// How often to try again after a write error.
    pub retry_ms: u64,
}

impl RecordingConfig {
    pub const DEFAULT_ROTATE_BYTES: u64 = 256 * 1024 * 1024;
    pub const DEFAULT_ROTATE_S: u64 = 3600;
    pub const DEFAULT_KEEP_BYTES: u64 = 4 * 1024 * 1024 * 1024;
    pub const DEFAULT_RETRY_MS: u64 = 1000;
}

impl Default for RecordingConfig {
    /// 256 MiB or one hour per segment, at most 4 GiB of this run's segments, a retry every
    /// second after a write error.
    fn default() -> Self {
        Self {
            rotate_bytes: Some(Self::DEFAULT_ROTATE_BYTES),
            rotate_s: Some(Self::DEFAULT_ROTATE_S),
            keep_files: None,
            keep_bytes: Some(Self::DEFAULT_KEEP_BYTES),
            retry_ms: Self::DEFAULT_RETRY_MS,
        }
    }
}

impl RawRecording {
    pub(super) fn validate(&self) -> Result<RecordingConfig, SpannedError> {
        const MIN_SEGMENT_BYTES: i64 = 64 * 1024;
        /// 0 (off) or a value in `range`; absent = `default`.
        fn limit(
            key: &str,
            v: &Option<toml::Spanned<i64>>,
            range: std::ops::RangeInclusive<i64>,
            default: Option<u64>,
        ) -> Result<Option<u64>, SpannedError> {
            let Some(v) = v else { return Ok(default) };
            match *v.get_ref() {
                0 => Ok(None),
                x if range.contains(&x) => Ok(Some(x as u64)),
                x => Err(err(
                    format!("{key} must be 0 (off) or in {}..={}, got {x}", range.start(), range.end()),
                    Some(v.span()),
                )),
            }
        }
        let d = RecordingConfig::default();
        let rotate_bytes =
            limit("recording.rotate_bytes", &self.rotate_bytes, MIN_SEGMENT_BYTES..=1 << 40, d.rotate_bytes)?;
        let rotate_s = limit("recording.rotate_s", &self.rotate_s, 1..=7 * 86_400, d.rotate_s)?;
        let keep_files = limit("recording.keep_files", &self.keep_files, 1..=1_000_000, d.keep_files)?;
        let keep_bytes = limit("recording.keep_bytes", &self.keep_bytes, MIN_SEGMENT_BYTES..=1 << 50, d.keep_bytes)?;
        let retry_ms = match &self.retry_ms {
            None => d.retry_ms,
            Some(v) => match *v.get_ref() {
                x @ 10..=600_000 => x as u64,
                x => return Err(err(format!("recording.retry_ms must be in 10..=600000, got {x}"), Some(v.span()))),
            },
        };
        let rotates = rotate_bytes.is_some() || rotate_s.is_some();
        // A default retention limit goes with the default rotation; one written down needs one.
        let keep_files = keep_files.filter(|_| rotates || self.keep_files.is_some());
        let keep_bytes = keep_bytes.filter(|_| rotates || self.keep_bytes.is_some());
        for (key, set, raw) in [
            ("recording.keep_files", keep_files.is_some(), &self.keep_files),
            ("recording.keep_bytes", keep_bytes.is_some(), &self.keep_bytes),
        ] {
            if set && !rotates {
                return Err(err(
                    format!("{key} needs rotation: set recording.rotate_bytes or recording.rotate_s, or {key} = 0"),
                    raw.as_ref().map(toml::Spanned::span),
                ));
            }
        }
        if let (Some(keep), Some(seg)) = (keep_bytes, rotate_bytes)
            && keep < seg
        {
            return Err(err(
                format!(
                    "recording.keep_bytes ({keep}) must be at least recording.rotate_bytes ({seg}), or 0 (no limit)"
                ),
                self.keep_bytes.as_ref().or(self.rotate_bytes.as_ref()).map(toml::Spanned::span),
            ));
        }
        Ok(RecordingConfig { rotate_bytes, rotate_s, keep_files, keep_bytes, retry_ms })
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn rec(text: &str) -> Result<RecordingConfig, SpannedError> {
        toml::from_str::<RawRecording>(text).map_err(|e| SpannedError::new(e.to_string(), None))?.validate()
    }

    #[test]
    fn defaults_and_limits() {
        assert_eq!(rec("").unwrap(), RecordingConfig::default());
        let off = rec("rotate_bytes = 0\nrotate_s = 0").unwrap();
        // No rotation: the default retention goes with it.
        assert_eq!((off.rotate_bytes, off.rotate_s, off.keep_files, off.keep_bytes), (None, None, None, None));
        assert!(rec("rotate_bytes = 0\nrotate_s = 0\nkeep_files = 3").unwrap_err().message.contains("needs rotation"));
        assert!(
            rec("rotate_bytes = 1000").unwrap_err().message.contains("recording.rotate_bytes must be 0 (off) or in")
        );
        assert!(
            rec("rotate_bytes = 1048576\nkeep_bytes = 65536")
                .unwrap_err()
                .message
                .contains("at least recording.rotate_bytes")
        );
        assert!(rec("retry_ms = 5").unwrap_err().message.contains("recording.retry_ms must be in 10..=600000"));
    }
}
