//! The `[recording]` keys: defaults that work, and every refusal one line naming the file, the
//! line and column of the value, and the key.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use tandem_daemon::config::{Config, EMBEDDED_SIM_TOML, RecordingConfig};

const FILE: &str = "bad.toml";

fn with_recording(section: &str) -> String {
    format!("{EMBEDDED_SIM_TOML}\n[recording]\n{section}\n")
}

/// 1-based line and column of the first `marker` after the `[recording]` header.
fn position(text: &str, marker: &str) -> (usize, usize) {
    let from = text.rfind("[recording]").unwrap();
    let at = from + text[from..].find(marker).unwrap();
    let before = &text[..at];
    (before.matches('\n').count() + 1, before.rfind('\n').map_or(at, |p| at - p - 1) + 1)
}

fn refusal(text: &str) -> String {
    match Config::from_toml(FILE, text) {
        Ok(_) => panic!("accepted:\n{}", &text[text.rfind("[recording]").unwrap()..]),
        Err(e) => e.to_string(),
    }
}

#[test]
fn defaults_rotate_and_keep_a_bounded_set() {
    let cfg = Config::from_toml(FILE, EMBEDDED_SIM_TOML).unwrap();
    assert_eq!(cfg.recording, RecordingConfig::default());
    assert_eq!(cfg.recording.rotate_bytes, Some(256 * 1024 * 1024));
    assert_eq!(cfg.recording.rotate_s, Some(3600));
    assert_eq!(cfg.recording.keep_files, None);
    assert_eq!(cfg.recording.keep_bytes, Some(4 * 1024 * 1024 * 1024));
    assert_eq!(cfg.recording.retry_ms, 1000);
}

#[test]
fn keys_are_read_and_zero_turns_a_limit_off() {
    let text = with_recording("rotate_bytes = 1048576\nrotate_s = 0\nkeep_files = 10\nkeep_bytes = 0\nretry_ms = 250");
    let r = Config::from_toml(FILE, &text).unwrap().recording;
    assert_eq!(
        r,
        RecordingConfig {
            rotate_bytes: Some(1 << 20),
            rotate_s: None,
            keep_files: Some(10),
            keep_bytes: None,
            retry_ms: 250
        }
    );
    // No rotation at all: the default retention limit goes with it.
    let r = Config::from_toml(FILE, &with_recording("rotate_bytes = 0\nrotate_s = 0")).unwrap().recording;
    assert_eq!((r.rotate_bytes, r.rotate_s, r.keep_bytes, r.keep_files), (None, None, None, None));
}

#[test]
fn bad_values_are_refused_on_one_line_with_their_position() {
    for (section, marker, key, says) in [
        ("rotate_bytes = 1000", "1000", "recording.rotate_bytes", "0 (off) or in 65536.."),
        ("rotate_s = -5", "-5", "recording.rotate_s", "0 (off) or in 1..=604800"),
        ("keep_files = 2000000", "2000000", "recording.keep_files", "0 (off) or in 1..=1000000"),
        ("keep_bytes = 10", "10", "recording.keep_bytes", "0 (off) or in 65536.."),
        ("retry_ms = 5", "5", "recording.retry_ms", "in 10..=600000"),
        ("retry_ms = 0", "0", "recording.retry_ms", "in 10..=600000"),
        (
            "rotate_bytes = 1048576\nkeep_bytes = 65536",
            "65536",
            "recording.keep_bytes",
            "at least recording.rotate_bytes",
        ),
        ("rotate_bytes = 0\nrotate_s = 0\nkeep_files = 3", "3", "recording.keep_files", "needs rotation"),
    ] {
        let text = with_recording(section);
        let msg = refusal(&text);
        eprintln!("refusal: {msg}");
        let (line, col) = position(&text, &format!("= {marker}"));
        let prefix = format!("{FILE}:{line}:{}: ", col + 2);
        assert!(!msg.contains('\n'), "not one line: {msg:?}");
        assert!(msg.starts_with(&prefix), "{section:?}: expected {prefix:?}: {msg}");
        assert!(msg.contains(key) && msg.contains(says), "{section:?}: {msg}");
    }
    // A wrong type and an unknown key are refused with their names too.
    for (section, key) in [("rotate_s = \"1h\"", "rotate_s"), ("rotate_every = 5", "rotate_every")] {
        let msg = refusal(&with_recording(section));
        eprintln!("refusal: {msg}");
        assert!(!msg.contains('\n') && msg.starts_with(&format!("{FILE}:")) && msg.contains(key), "{msg}");
    }
}
