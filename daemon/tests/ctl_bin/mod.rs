//! Where these tests find `tandemctl`, which its own crate (ctl/) builds: next to `tandemd` in
//! the same target directory. `cargo test --workspace` builds it before any test runs; run alone
//! (`cargo test -p tandem-daemon --test NAME`), `cargo build -p tandem-ctl` first. A missing
//! binary, or one older than the ctl or proto sources, fails the test saying so: an old
//! tandemctl is never tested in place of the current one.

use std::path::{Path, PathBuf};
use std::time::SystemTime;

fn newest(dir: &Path, newest_so_far: &mut SystemTime) {
    for entry in std::fs::read_dir(dir).into_iter().flatten().flatten() {
        let path = entry.path();
        if path.is_dir() {
            newest(&path, newest_so_far);
        } else if let Ok(t) = entry.metadata().and_then(|m| m.modified()) {
            *newest_so_far = (*newest_so_far).max(t);
        }
    }
}

/// The `tandemctl` binary to run.
pub fn tandemctl() -> PathBuf {
    let bin = Path::new(env!("CARGO_BIN_EXE_tandemd")).with_file_name("tandemctl");
    let hint = "run `cargo build -p tandem-ctl` (cargo test --workspace builds it)";
    let built = std::fs::metadata(&bin)
        .and_then(|m| m.modified())
        .unwrap_or_else(|e| panic!("{} is not built ({e}): {hint}", bin.display()));
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).parent().expect("the workspace root");
    let mut sources = SystemTime::UNIX_EPOCH;
    for dir in ["ctl", "proto"] {
        newest(&root.join(dir).join("src"), &mut sources);
        if let Ok(t) = std::fs::metadata(root.join(dir).join("Cargo.toml")).and_then(|m| m.modified()) {
            sources = sources.max(t);
        }
    }
    assert!(built >= sources, "{} is older than the ctl/ or proto/ sources: {hint}", bin.display());
    bin
}
