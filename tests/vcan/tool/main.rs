//! `tandem-vcan`: the vcan tier's scenarios and cross-check (see tests/vcan/README.md).
//!
//! ```text
//! tandem-vcan scenarios --bin-dir DIR --config tests/vcan/vcan0.toml [--work /tmp/vcan] [RUN...]
//! tandem-vcan compare --candump candump.log --recording rec.mcap --config vcan0.toml [--killed]
//! tandem-vcan analyse --recording rec.mcap [--config vcan0.toml]
//! ```
//!
//! `analyse` prints what the tier reads from a recording: the VM's lateness, the
//! following-error check, the largest excursion and the cycles around the first fault.
//!
//! `scenarios` needs a live SocketCAN interface (the config's `[bus] interface`), `candump` and
//! `cansend` on PATH, and tandemd, tandemctl and tandem-sim in `--bin-dir`. It prints one
//! `vcan: PASS|FAIL run/check: ...` line per check, `vcan: INFO run/...: ...` lines with figures
//! and checks not judged (never counted), and ends with `vcan: N passed, M failed`; the exit
//! status is 0 only if every check passed.

mod alloc;
mod analysis;
mod candump;
mod capture;
mod compare;
mod cpu;
mod peers;
mod peers_drives;
mod robot;
mod scenarios;

use std::path::PathBuf;
use std::process::ExitCode;

const USAGE: &str = "usage: tandem-vcan scenarios --bin-dir DIR --config FILE [--work DIR] [RUN...]\n       \
                     tandem-vcan compare --candump FILE --recording FILE --config FILE [--killed]\n       \
                     tandem-vcan analyse --recording FILE [--config FILE]";

fn main() -> ExitCode {
    let args: Vec<String> = std::env::args().skip(1).collect();
    match run(&args) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("tandem-vcan: {e}\n{USAGE}");
            ExitCode::from(2)
        }
    }
}

/// `--key value` options and the remaining words.
struct Opts {
    pairs: Vec<(String, String)>,
    flags: Vec<String>,
    words: Vec<String>,
}

fn opts(args: &[String], valued: &[&str]) -> Result<Opts, String> {
    let mut o = Opts { pairs: Vec::new(), flags: Vec::new(), words: Vec::new() };
    let mut it = args.iter();
    while let Some(a) = it.next() {
        if valued.contains(&a.as_str()) {
            let v = it.next().ok_or(format!("{a} needs a value"))?;
            o.pairs.push((a.clone(), v.clone()));
        } else if a.starts_with("--") {
            o.flags.push(a.clone());
        } else {
            o.words.push(a.clone());
        }
    }
    Ok(o)
}

impl Opts {
    fn get(&self, key: &str) -> Option<PathBuf> {
        self.pairs.iter().find(|(k, _)| k == key).map(|(_, v)| PathBuf::from(v))
    }
    fn need(&self, key: &str) -> Result<PathBuf, String> {
        self.get(key).ok_or(format!("{key} is required"))
    }
}

fn run(args: &[String]) -> Result<ExitCode, String> {
    let (cmd, rest) = args.split_first().ok_or("no command")?;
    match cmd.as_str() {
        "scenarios" => {
            let o = opts(rest, &["--bin-dir", "--config", "--work"])?;
            if let Some(f) = o.flags.first() {
                return Err(format!("unknown option {f}"));
            }
            let env = scenarios::Env {
                bin_dir: o.need("--bin-dir")?,
                config: o.need("--config")?,
                work: o.get("--work").unwrap_or_else(|| PathBuf::from("/tmp/vcan")),
            };
            let c = scenarios::run_all(&env, &o.words);
            if c.not_judged > 0 {
                println!(
                    "vcan: INFO verdict: {} checks not judged because the VM did not keep the period (see their lines)",
                    c.not_judged
                );
            }
            println!("vcan: {} passed, {} failed", c.passed, c.failed);
            Ok(if c.failed == 0 && c.passed > 0 { ExitCode::SUCCESS } else { ExitCode::FAILURE })
        }
        "compare" => {
            let o = opts(rest, &["--candump", "--recording", "--config"])?;
            let killed = o.flags.iter().any(|f| f == "--killed");
            let cfg = tandem_daemon::config::Config::from_path(&o.need("--config")?).map_err(|e| e.0)?;
            let log = o.need("--candump")?;
            let text = std::fs::read_to_string(&log).map_err(|e| format!("{}: {e}", log.display()))?;
            // The tier's end marker is its own, not the bus's.
            let wire: Vec<_> = candump::parse(&text)?.into_iter().filter(|w| !capture::is_marker(&w.frame)).collect();
            let path = o.need("--recording")?;
            let (rec, stop) = tandem_daemon::recording::read_truncated(&path).map_err(|e| e.to_string())?;
            if let (Some(e), false) = (&stop, killed) {
                return Err(format!("{}: {e} (pass --killed for a recording cut short)", path.display()));
            }
            let ending = if killed { compare::Ending::Killed } else { compare::Ending::Finished };
            let r = compare::compare(&compare::AxisIds::from_config(&cfg), &wire, &rec.frames, ending);
            println!("{}", r.line());
            for p in &r.problems {
                println!("  {p}");
            }
            Ok(if r.ok() { ExitCode::SUCCESS } else { ExitCode::FAILURE })
        }
        "analyse" => {
            let o = opts(rest, &["--recording", "--config"])?;
            let path = o.need("--recording")?;
            let (rec, stop) = tandem_daemon::recording::read_truncated(&path).map_err(|e| e.to_string())?;
            let cfg = match o.get("--config") {
                Some(p) => tandem_daemon::config::Config::from_path(&p),
                None => tandem_daemon::config::Config::from_toml(
                    "the recording's config_toml",
                    rec.metadata.get("config_toml").map_or("", String::as_str),
                ),
            }
            .map_err(|e| e.0)?;
            let an = analysis::Run::new(&rec, &cfg, None);
            if let Some(e) = stop {
                println!("recording cut short: {e}");
            }
            println!("timing: {}", an.lateness_between(0, u64::MAX, 0).figures());
            let fe = analysis::following_error(&an, cfg.supervision.following_error_limit_rad);
            println!("following_error: {}", fe.as_ref().map_or_else(|e| format!("FAIL {e}"), |d| format!("ok {d}")));
            println!("excursion: {}", analysis::excursion(&an));
            for line in analysis::around_fault(&an, 40, 12) {
                println!("{line}");
            }
            Ok(if fe.is_ok() { ExitCode::SUCCESS } else { ExitCode::FAILURE })
        }
        other => Err(format!("unknown command {other:?}")),
    }
}
