//! The vcan tier inside `cargo test`: runs `tests/vcan/run.sh` (scenarios on the host's vcan,
//! or in a qemu VM where the host kernel has no CAN) and asserts every scenario passed.
//!
//! The harness prints one `vcan: PASS|FAIL run/check: ...` line per check and a last line
//! `vcan: N passed, M failed`; this test echoes those lines (to stderr, uncaptured) and fails on any FAIL, on a missing
//! verdict or on a non-zero exit. It never skips in CI (`CI=true`); elsewhere
//! `TANDEM_VCAN=skip` skips it, loudly.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::io::Write;
use std::path::Path;
use std::process::Command;
use std::time::Instant;

#[test]
fn vcan_tier() {
    if std::env::var("TANDEM_VCAN").is_ok_and(|v| v == "skip") {
        return tandem_tests::skip_or_fail("vcan_tier", "TANDEM_VCAN=skip: this tier did not run");
    }
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("vcan/run.sh");
    let t0 = Instant::now();
    let out = Command::new("bash").arg(&script).output().expect("cannot run tests/vcan/run.sh");
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    let lines: Vec<&str> = stdout.lines().filter(|l| l.starts_with("vcan")).collect();
    // Straight to stderr, past libtest's capture: CI's log shows every check even on success.
    let mut shown = lines.join("\n");
    shown.push_str(&format!("\nvcan tier: {:.0} s\n", t0.elapsed().as_secs_f64()));
    let _ = std::io::stderr().write_all(shown.as_bytes());
    let failed: Vec<&&str> = lines.iter().filter(|l| l.starts_with("vcan: FAIL")).collect();
    let verdict = lines.iter().rev().find(|l| {
        let w: Vec<&str> = l.split_whitespace().collect();
        w.len() == 5 && w[0] == "vcan:" && w[2] == "passed," && w[4] == "failed"
    });
    let tail: Vec<&str> = stderr.lines().rev().take(30).collect::<Vec<_>>().into_iter().rev().collect();
    let context = format!("harness stderr (last lines):\n{}", tail.join("\n"));
    let Some(verdict) = verdict else {
        panic!("the vcan harness printed no verdict (exit {:?})\n{context}", out.status.code());
    };
    assert!(
        failed.is_empty(),
        "{verdict}; failed:\n{}\n{context}",
        failed.iter().map(|l| **l).collect::<Vec<_>>().join("\n")
    );
    assert!(out.status.success(), "{verdict} but the harness exited {:?}\n{context}", out.status.code());
    assert!(!verdict.starts_with("vcan: 0 passed"), "{verdict}: nothing ran\n{context}");
}
