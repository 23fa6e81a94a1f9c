//! A test that cannot check what it is for says so, and under `CI=true` it fails instead: CI
//! installs everything the tests need (`.ci/run`), so a skip there means a broken machine, not
//! a pass. The tests that can skip, and what they need, are listed in tests/README.md.
//!
//! The one source of the helper: `tandem_tests::skip_or_fail` is this module, and the daemon's
//! own integration tests (which cannot depend on tandem-tests: it depends on tandem-daemon)
//! compile this same file through `daemon/tests/skip/mod.rs`. Depends on std alone.

use std::io::Write;

/// Skip the calling test (which then returns): one line, `SKIPPED: <test>: <why>`, written
/// straight to stderr, past libtest's capture, so that it shows in a passing run too and
/// `scripts/check` counts it. With `CI` set to `true` (or `1`) it panics with the same line.
#[track_caller]
pub fn skip_or_fail(test: &str, why: &str) {
    let line = format!("SKIPPED: {test}: {why}");
    if std::env::var("CI").is_ok_and(|v| v == "true" || v == "1") {
        panic!("{line} -- CI=true: a skip is a failure");
    }
    let _ = std::io::stderr().write_all(format!("{line}\n").as_bytes());
}
