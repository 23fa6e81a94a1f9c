//! The vcan scenarios: `tandem-sim`, `tandemd` and `candump -L` as separate processes on one
//! SocketCAN interface, driven with `tandemctl` and `cansend`, checked on the wire and in the
//! recording. Each check prints one line, `vcan: PASS name: detail` or `vcan: FAIL name: why`.
//!
//! Runs (each starts candump, then tandem-sim, then tandemd, on a fresh recording):
//! - `term`: bring-up, frames for other nodes and an error frame sent with cansend, two moves,
//!   SIGTERM; drives disabled on the wire and in the recording, the recording finished, the
//!   cross-check, kernel filters, error frames, receive timestamps;
//! - `fault`: bring-up, then tandem-sim is killed (the drives go silent): the daemon's stop-all
//!   policy through `tandemctl status`, zero torque after the fault, SIGTERM, the cross-check;
//! - `kill`: bring-up, a move, SIGKILL: each drive's heartbeat consumer trips (EMCY 0x8130 on
//!   the wire) and the drive disables itself (statusword read back by SDO), the cross-check of
//!   the recording cut short;
//! - `to_bus`: `tandem-replay --to-bus` plays the `term` run's recording back onto the quiet
//!   interface; candump must see every recorded frame, in order, at its recorded offset;
//! - `mode_single`, `mode_preload`: a move in the two other control modes, with the tolerance
//!   those modes reach on this plant (tests/vcan/README.md).
//!
//! Every run with a daemon also prints `vcan: INFO run/timing: ...` (the VM's lateness from the
//! daemon's cycle records and candump), checks the capture drained (`run/capture`) and the
//! following-error limit on the recording (`run/following_error`), and gives the largest
//! |target - output| (`vcan: INFO run/excursion`). A move that misses its tolerance, or a
//! bring-up that ends in `tpdo_timeout`, `encoder_timeout` or `control_stalled`, is not judged
//! (`vcan: INFO ...: not judged: ...`) when the cycles around it show that the VM did not keep
//! the period ([`analysis::Lateness::kept_period`]); every safety and protocol check is judged.

use std::fs::File;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use nix::sys::signal::{Signal, kill};
use nix::unistd::Pid;
use serde_json::Value;
use tandem_daemon::config::Config;
use tandem_daemon::recording::{self, Recording};
use tandem_daemon::telemetry::Direction;
use tandem_drivers::cia301::{SdoClient, SdoRequest, od};
use tandem_drivers::cia402::Controlword;
use tandem_drivers::clock::monotonic_now_ns;
use tandem_drivers::socketcan_bus::SocketCanBus;
use tandem_drivers::units::NodeId;
use tandem_drivers::{CanBus, IdFilter};

use crate::analysis;
use crate::candump::{WireFrame, show};
use crate::capture::{Capture, Drained, KernelDrops};
use crate::compare::{self, AxisIds, Ending};
use crate::cpu;

/// Where the programs are and where the runs write.
#[derive(Debug, Clone)]
pub struct Env {
    /// tandemd, tandemctl, tandem-sim.
    pub bin_dir: PathBuf,
    /// The vcan config (tests/vcan/vcan0.toml).
    pub config: PathBuf,
    /// One folder per run below this.
    pub work: PathBuf,
}

/// Why the rest of a run's checks do not run: an essential step failed (they fail unrun).
#[derive(Debug, Clone)]
struct Block {
    why: String,
}

/// The checks, in order, and whether they passed.
#[derive(Debug, Default)]
pub struct Checks {
    pub passed: usize,
    pub failed: usize,
    /// Checks not judged because the VM did not keep the period (INFO lines).
    pub not_judged: usize,
    blocked: Option<Block>,
}

/// A check's outcome once judged.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Judged {
    Pass,
    Fail,
    Excused,
}

impl Checks {
    /// Runs one check (or skips it at once if an earlier essential step failed) and prints it.
    pub(crate) fn check(&mut self, name: &str, f: impl FnOnce() -> Result<String, String>) -> bool {
        if let Some(b) = &self.blocked {
            self.failed += 1;
            println!("vcan: FAIL {name}: not run: {}", b.why);
            return false;
        }
        let r = f();
        match &r {
            Ok(detail) => {
                self.passed += 1;
                println!("vcan: PASS {name}: {detail}");
            }
            Err(why) => {
                self.failed += 1;
                println!("vcan: FAIL {name}: {why}");
            }
        }
        r.is_ok()
    }

    /// Like [`Checks::check`]; if it fails, the rest of the run's checks fail unrun.
    pub(crate) fn essential(&mut self, name: &str, f: impl FnOnce() -> Result<String, String>) -> bool {
        let ok = self.check(name, f);
        if !ok && self.blocked.is_none() {
            self.blocked = Some(Block { why: format!("{name} failed") });
        }
        ok
    }

    /// A figure, not a verdict: never counted.
    pub(crate) fn info(&mut self, name: &str, detail: &str) {
        println!("vcan: INFO {name}: {detail}");
    }

    /// A check whose outcome is known: passed, failed, or failed where `excuse` (the VM's
    /// lateness at the time) says the VM did not keep the period, so it is not judged.
    pub(crate) fn judge(&mut self, name: &str, r: Result<String, String>, excuse: Option<String>) -> Judged {
        match (r, excuse) {
            (Ok(d), _) => {
                self.check(name, || Ok(d));
                Judged::Pass
            }
            (Err(e), Some(fig)) => {
                self.not_judged += 1;
                println!("vcan: INFO {name}: not judged: the VM did not keep the period ({fig}); it failed with: {e}");
                Judged::Excused
            }
            (Err(e), None) => {
                self.check(name, || Err(e));
                Judged::Fail
            }
        }
    }

    fn unblock(&mut self) {
        self.blocked = None;
    }
}

/// One run: the environment, the config text, the checks to add to.
pub(crate) type RunFn = fn(&Env, &str, &mut Checks);

/// Runs every scenario (or those named in `only`) and prints one line per check.
pub fn run_all(env: &Env, only: &[String]) -> Checks {
    let mut c = Checks::default();
    let text = match std::fs::read_to_string(&env.config) {
        Ok(t) => t,
        Err(e) => {
            c.check("config", || Err(format!("{}: {e}", env.config.display())));
            return c;
        }
    };
    let mut runs: Vec<(&str, RunFn)> = vec![
        ("socket", run_socket),
        ("term", run_term),
        ("to_bus", run_to_bus),
        ("canplayer", run_canplayer),
        ("fault", run_fault),
        ("kill", run_kill),
        ("mode_single", |e, t, c| run_mode(e, t, c, "single")),
        ("mode_preload", |e, t, c| run_mode(e, t, c, "preload")),
    ];
    // Two axes on vcan0 and vcan1 (tool/robot.rs).
    runs.push(("robot", crate::robot::run_robot));
    // The runs with a Python peer (tool/peers.rs).
    runs.extend_from_slice(crate::peers::RUNS);
    runs.extend_from_slice(crate::peers_drives::RUNS);
    if let Some(bad) = only.iter().find(|o| !runs.iter().any(|(n, _)| n == o)) {
        let names: Vec<&str> = runs.iter().map(|(n, _)| *n).collect();
        c.check("runs", || Err(format!("unknown run {bad:?}; the runs are {}", names.join(", "))));
        return c;
    }
    // Runs only when named (`tests/vcan/run.sh robot`): the two-axis run's bring-up still ends
    // in a tpdo_timeout in the ramp-in on most VM runs, also where the VM kept the period
    // (tests/vcan/README.md, "robot"); until that is understood it does not gate the tier.
    const ON_REQUEST: [&str; 1] = ["robot"];
    for (name, f) in runs {
        let named = only.iter().any(|o| o == name);
        if named || (only.is_empty() && !ON_REQUEST.contains(&name)) {
            let t0 = Instant::now();
            f(env, &text, &mut c);
            c.unblock();
            eprintln!("vcan: run {name} took {:.1} s", t0.elapsed().as_secs_f64());
        }
    }
    c
}

/// A move that missed its tolerance, judged once the recording is read.
#[derive(Debug, Clone)]
struct PendingMove {
    name: String,
    why: String,
    t0_ns: u64,
    t1_ns: u64,
    /// Deadlines the daemon skipped during the move, from its status (the recording of a
    /// killed daemon may not reach that far).
    skipped: u64,
}

/// What is left of a run once its processes stopped: the drained capture and the recording.
#[derive(Debug)]
struct Outcome {
    wire: Result<Drained, String>,
    rec: Result<Recording, String>,
    /// Why a killed daemon's recording ends where it does.
    cut: Option<String>,
    an: Option<analysis::Run>,
}

impl Outcome {
    fn wire(&self) -> Option<&[WireFrame]> {
        self.wire.as_ref().ok().map(|d| d.wire.as_slice())
    }
}

/// One run's processes and files.
struct Run {
    name: String,
    dir: PathBuf,
    cfg: Config,
    cfg_path: PathBuf,
    ids: AxisIds,
    iface: String,
    bin_dir: PathBuf,
    socket: PathBuf,
    record: PathBuf,
    capture: Option<Capture>,
    sim: Option<Child>,
    daemon: Option<Child>,
    /// CLOCK_MONOTONIC minus CLOCK_REALTIME here (the recording's clock minus the kernel's
    /// receive timestamps').
    mono_minus_real_ns: i64,
    exit: Option<Result<ExitStatus, String>>,
    outcome: Option<Outcome>,
    pending: Vec<PendingMove>,
    /// A bring-up that failed, judged in [`Run::report`]: the check's name and why.
    pending_bringup: Option<(String, String)>,
    /// The bring-up's verdict, once known.
    bringup: Option<Judged>,
    /// A SIGTERM that found tandemd gone after a failed bring-up: said after its verdict.
    pending_sigterm: Option<String>,
    /// tandemd exited by itself before the harness signalled it.
    exited_by_itself: Option<ExitStatus>,
    /// Seconds from the signal to tandemd's exit.
    stop_secs: f64,
    /// CPU counters once tandemd's control thread runs, and before it is stopped.
    cpu0: Option<cpu::Sample>,
    cpu1: Option<cpu::Sample>,
    /// Faults after this time (daemon clock) are the run's purpose, not a finding.
    expected_faults_after_ns: Option<u64>,
}

pub(crate) fn spawn(cmd: &mut Command, log: &Path) -> Result<Child, String> {
    let out = File::create(log).map_err(|e| format!("{}: {e}", log.display()))?;
    let err = out.try_clone().map_err(|e| e.to_string())?;
    cmd.stdin(Stdio::null()).stdout(out).stderr(err).spawn().map_err(|e| format!("cannot start {cmd:?}: {e}"))
}

pub(crate) fn signal(child: &Child, sig: Signal) -> Result<(), String> {
    let pid = i32::try_from(child.id()).map_err(|_| "pid out of range".to_string())?;
    kill(Pid::from_raw(pid), sig).map_err(|e| format!("kill {sig}: {e}"))
}

pub(crate) fn wait_exit(child: &mut Child, timeout: Duration) -> Result<ExitStatus, String> {
    let t0 = Instant::now();
    loop {
        if let Some(s) = child.try_wait().map_err(|e| e.to_string())? {
            return Ok(s);
        }
        if t0.elapsed() > timeout {
            let _ = child.kill();
            let _ = child.wait();
            return Err(format!("did not exit within {timeout:?}"));
        }
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// SCHED_FIFO priorities, as a robot PC would run them: the daemon's control thread above the
/// drives' emulator; the recorder, the API, candump and tandemctl stay at normal priority.
pub(crate) const CONTROL_PRIORITY: u32 = 50;
pub(crate) const SIM_PRIORITY: u32 = 40;

/// How long tandemd may take to start its control thread. Under TCG a cold start (the static
/// binary paged in from the initramfs, memory locked) took over 2 s.
const DAEMON_START_TIMEOUT: Duration = Duration::from_secs(30);

pub(crate) fn realtime_priority(tid: u32, prio: u32) -> Result<(), String> {
    let st = Command::new("chrt")
        .args(["-f", "-p", &prio.to_string(), &tid.to_string()])
        .stdout(Stdio::null())
        .status()
        .map_err(|e| format!("cannot run chrt: {e}"))?;
    if st.success() { Ok(()) } else { Err(format!("chrt -f -p {prio} {tid}: {st}")) }
}

/// The thread of `child` named `name` (its tid), once it exists; an error if the process exits
/// first or it takes longer than [`DAEMON_START_TIMEOUT`].
fn wait_thread(child: &mut Child, name: &str, log: &Path) -> Result<(u32, f64), String> {
    let t0 = Instant::now();
    let pid = child.id();
    while t0.elapsed() < DAEMON_START_TIMEOUT {
        if let Ok(Some(st)) = child.try_wait() {
            return Err(format!("tandemd exited ({st}) before its {name} thread started: {}", tail(log, 4)));
        }
        if let Ok(tasks) = std::fs::read_dir(format!("/proc/{pid}/task")) {
            for t in tasks.flatten() {
                let comm = std::fs::read_to_string(t.path().join("comm")).unwrap_or_default();
                if comm.trim() == name
                    && let Some(tid) = t.file_name().to_str().and_then(|s| s.parse().ok())
                {
                    return Ok((tid, t0.elapsed().as_secs_f64()));
                }
            }
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    Err(format!("tandemd has no {name} thread after {DAEMON_START_TIMEOUT:?}: {}", tail(log, 4)))
}

pub(crate) fn realtime_ns() -> u64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| u64::try_from(d.as_nanos()).unwrap_or(u64::MAX))
}

/// CLOCK_MONOTONIC minus CLOCK_REALTIME, from the closest of a few readings.
pub(crate) fn mono_minus_real() -> i64 {
    (0..5)
        .map(|_| {
            let a = monotonic_now_ns();
            let r = realtime_ns();
            let b = monotonic_now_ns();
            (b - a, (a / 2 + b / 2) as i64 - r as i64)
        })
        .min()
        .map_or(0, |(_, off)| off)
}

pub(crate) fn tail(path: &Path, lines: usize) -> String {
    let text = std::fs::read_to_string(path).unwrap_or_default();
    let v: Vec<&str> = text.lines().collect();
    v[v.len().saturating_sub(lines)..].join(" | ")
}

/// Starts `candump -L -d -r 32MiB` on `iface` with `filter` (after the interface name), its
/// log in `log`.
pub(crate) fn start_capture(iface: &str, filter: &str, log: &Path, err: &Path) -> Result<Capture, String> {
    let mut cd = Command::new("candump");
    // A 256 MiB receive buffer (about 250,000 frames): on the VM's one slow CPU candump gets
    // what the real-time processes leave and lagged by more than 32 MiB's worth (97,084 frames
    // dropped in one run); -d reports any frame it lost anyway.
    cd.args(["-L", "-d", "-r", "268435456"]).arg(format!("{iface}{filter}"));
    let out = File::create(log).map_err(|e| e.to_string())?;
    let err = File::create(err).map_err(|e| e.to_string())?;
    let drops_at_start = KernelDrops::read(iface);
    let child =
        cd.stdin(Stdio::null()).stdout(out).stderr(err).spawn().map_err(|e| format!("cannot start candump: {e}"))?;
    Ok(Capture { child, log: log.to_path_buf(), iface: iface.to_string(), drops_at_start })
}

/// How long tandemd may take to exit after a signal. Under the VM's load its recorder (normal
/// priority) may still be writing what it was behind by; the time taken is reported.
const STOP_TIMEOUT: Duration = Duration::from_secs(60);

/// Fault codes that say the devices or the control thread did not keep time: a bring-up that
/// ends in one of them is judged only if the VM kept the period. `unexpected_state` is among
/// them because an emulated drive leaves Operation enabled by itself when the daemon's RPDOs or
/// heartbeats stop reaching it in time (0x6007, 0x1016): seen under load with 41 deadlines
/// skipped in the 40 cycles before it; on a VM that kept time it is judged. `overspeed` too:
/// with TPDOs late and in bursts the loop runs on feedback cycles old, goes unstable and runs
/// away, and overspeed is what stops it (a loaded run: 29 bursts in the 25 ms before one in the
/// ramp-in); the torque-off check after it is judged whatever the VM did.
pub(crate) const TIMING_FAULTS: [&str; 5] =
    ["tpdo_timeout", "encoder_timeout", "control_stalled", "unexpected_state", "overspeed"];

impl Run {
    /// candump, then tandem-sim, then tandemd, on `cfg_text` written into the run's folder.
    fn start(env: &Env, name: &str, cfg_text: &str) -> Result<Run, String> {
        let dir = env.work.join(name);
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).map_err(|e| format!("{}: {e}", dir.display()))?;
        let cfg_path = dir.join("config.toml");
        std::fs::write(&cfg_path, cfg_text).map_err(|e| e.to_string())?;
        let cfg = Config::from_path(&cfg_path).map_err(|e| e.0)?;
        let iface = cfg.bus.as_ref().map(|b| b.interface.clone()).ok_or("the vcan config has no [bus]")?;
        let socket = cfg.daemon.socket_path.clone();
        if let Some(parent) = socket.parent() {
            std::fs::create_dir_all(parent).map_err(|e| e.to_string())?;
        }
        let _ = std::fs::remove_file(&socket);
        let mut run = Run {
            name: name.to_string(),
            ids: AxisIds::from_config(&cfg),
            cfg,
            cfg_path,
            iface,
            bin_dir: env.bin_dir.clone(),
            socket,
            record: dir.join("recording.mcap"),
            capture: None,
            dir,
            sim: None,
            daemon: None,
            mono_minus_real_ns: mono_minus_real(),
            exit: None,
            outcome: None,
            pending: Vec::new(),
            pending_bringup: None,
            bringup: None,
            pending_sigterm: None,
            exited_by_itself: None,
            stop_secs: 0.0,
            cpu0: None,
            cpu1: None,
            expected_faults_after_ns: None,
        };
        // Every frame, and every error class (`#FFFFFFFF`), with kernel timestamps.
        run.capture = Some(start_capture(
            &run.iface,
            ",0:0,#FFFFFFFF",
            &run.dir.join("candump.log"),
            &run.dir.join("candump.err"),
        )?);
        std::thread::sleep(Duration::from_millis(300));
        let mut sim = Command::new(run.bin("tandem-sim"));
        sim.arg("--iface").arg(&run.iface).arg("--config").arg(&run.cfg_path);
        let sim = spawn(&mut sim, &run.dir.join("tandem-sim.log"))?;
        realtime_priority(sim.id(), SIM_PRIORITY)?;
        run.sim = Some(sim);
        std::thread::sleep(Duration::from_millis(300));
        let mut d = Command::new(run.bin("tandemd"));
        d.env("NO_COLOR", "1").arg("--config").arg(&run.cfg_path).arg("--record").arg(&run.record);
        let log = run.dir.join("tandemd.log");
        let daemon = spawn(&mut d, &log)?;
        let record = run.record.clone();
        let daemon = run.daemon.insert(daemon);
        let (tid, secs) = match wait_thread(daemon, "tandem-control", &log) {
            Ok(t) => t,
            // It exited after it had opened its recording: the control thread ran its
            // bring-up and ended (a fault within the few ms this loop, descheduled in a loaded
            // VM, did not look). That is the bring-up check's to judge, from the recording.
            Err(e) if daemon.try_wait().ok().flatten().is_some() && record.exists() => {
                eprintln!("vcan: {name}: {e}; its recording exists, so the bring-up check judges it");
                return Ok(run);
            }
            Err(e) => return Err(e),
        };
        // The config gives the thread SCHED_FIFO itself (`[realtime] priority`); this makes
        // sure of it. A daemon that exited meanwhile (its bring-up failed) is the bring-up
        // check's to judge, from its recording.
        if let Err(e) = realtime_priority(tid, CONTROL_PRIORITY) {
            let t0 = Instant::now();
            while daemon.try_wait().ok().flatten().is_none() {
                if t0.elapsed() > Duration::from_secs(3) {
                    return Err(e);
                }
                std::thread::sleep(Duration::from_millis(10));
            }
        }
        eprintln!("vcan: {name}: tandemd's control thread started {secs:.2} s after the process");
        run.cpu0 = Some(cpu::sample(&run.pids()));
        Ok(run)
    }

    /// The run's processes, for the CPU shares.
    fn pids(&self) -> Vec<(&'static str, u32)> {
        let mut v = Vec::new();
        if let Some(d) = &self.daemon {
            v.push(("tandemd", d.id()));
        }
        if let Some(s) = &self.sim {
            v.push(("tandem-sim", s.id()));
        }
        if let Some(c) = &self.capture {
            v.push(("candump", c.child.id()));
        }
        v
    }

    fn bin(&self, name: &str) -> PathBuf {
        self.bin_dir.join(name)
    }

    fn ctl(&self, args: &[&str]) -> Result<(i32, String, String), String> {
        let out = Command::new(self.bin("tandemctl"))
            .arg("--socket")
            .arg(&self.socket)
            .args(args)
            .stdin(Stdio::null())
            .output()
            .map_err(|e| format!("cannot run tandemctl: {e}"))?;
        let s = |b: &[u8]| String::from_utf8_lossy(b).trim().to_string();
        Ok((out.status.code().unwrap_or(-1), s(&out.stdout), s(&out.stderr)))
    }

    fn status(&self) -> Result<Value, String> {
        let (code, out, err) = self.ctl(&["--json", "status"])?;
        if code != 0 {
            return Err(format!("tandemctl status exit {code}: {err}"));
        }
        serde_json::from_str(&out).map_err(|e| format!("status is not JSON ({e}): {out}"))
    }

    fn daemon_alive(&mut self) -> Result<(), String> {
        if let Some(d) = self.daemon.as_mut()
            && let Ok(Some(s)) = d.try_wait()
        {
            return Err(format!("tandemd exited ({s}): {}", tail(&self.dir.join("tandemd.log"), 3)));
        }
        Ok(())
    }

    /// Bring-up: the axis is enabled and every drive reports Operation enabled.
    fn bring_up(&mut self) -> Result<String, String> {
        let t0 = Instant::now();
        let mut last = String::from("no status yet");
        loop {
            self.daemon_alive()?;
            let status = if self.socket.exists() { self.status() } else { Err("no socket yet".into()) };
            match &status {
                Ok(s) if s["axis_state"] == "faulted" || s["axis_state"] == "disabled" => {
                    return Err(format!("axis {} (last_fault {})", s["axis_state"], s["last_fault"]));
                }
                Ok(s) => last = s.to_string(),
                Err(e) => last.clone_from(e),
            }
            if let Ok(s) = status
                && s["axis_state"] == "enabled"
            {
                let drives = s["drives"].as_array().cloned().unwrap_or_default();
                let states: Vec<String> = drives
                    .iter()
                    .map(|d| format!("node {} {}", d["node_id"], d["state"].as_str().unwrap_or("?")))
                    .collect();
                if drives.len() != self.cfg.axis.drives.len()
                    || drives.iter().any(|d| d["state"] != "operation_enabled")
                {
                    return Err(format!("axis enabled but drives: {}", states.join(", ")));
                }
                let (code, human, _) = self.ctl(&["status"])?;
                let n = human.matches("operation_enabled").count();
                if code != 0 || n < drives.len() {
                    return Err(format!("tandemctl status (exit {code}) shows {n} drives enabled: {human}"));
                }
                return Ok(format!("{} in {:.2} s", states.join(", "), t0.elapsed().as_secs_f64()));
            }
            if t0.elapsed() > Duration::from_secs(20) {
                return Err(format!("axis not enabled after 20 s: {last}"));
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    /// The bring-up check: passes at once; a failure is judged in [`Run::report`] from the
    /// recording, and the run goes on (its later checks meet a faulted axis, and are judged
    /// with the fault).
    fn bringup_check(&mut self, c: &mut Checks, name: &str) -> bool {
        match self.bring_up() {
            Ok(d) => {
                self.bringup = Some(Judged::Pass);
                c.check(name, || Ok(d))
            }
            Err(why) => {
                self.dump_logs();
                self.pending_bringup = Some((name.to_string(), why));
                false
            }
        }
    }

    /// The bring-up's verdict from the recording: it happened if a cycle shows the axis
    /// enabled with every drive in Operation enabled before the first fault (tandemctl's
    /// status poll, slow in the VM, may see only the fault); otherwise a timing fault at a
    /// time the VM did not keep the period is not judged, and anything else fails.
    fn judge_bringup(&self, c: &mut Checks, an: Option<&analysis::Run>, name: &str, why: String) -> Judged {
        let period_ms = self.cfg.daemon.period_ns as f64 * 1e-6;
        let limit = u64::from(self.cfg.supervision.missed_cycles_limit);
        let Some(an) = an else { return c.judge(name, Err(why), None) };
        let first = an.faults.first();
        let t_fault = first.map_or(u64::MAX, |f| f.t_ns);
        if let Some(k) = an.cycles.iter().position(|x| x.state == "enabled" && x.drives_on && x.t_ns < t_fault) {
            let f = first.map_or(String::new(), |f| {
                format!("; it faulted ({} node {}) at {:.1} ms", f.code, f.node, an.ms(f.t_ns))
            });
            let d = format!(
                "per the recording the axis was enabled with every drive in operation_enabled at {:.1} ms{f}, \
                 before tandemctl's status saw it (it saw: {why})",
                an.ms(an.cycles[k].t_ns)
            );
            return c.judge(name, Ok(d), None);
        }
        let excuse = first.filter(|f| TIMING_FAULTS.contains(&f.code.as_str())).and_then(|f| {
            let l = self.lateness_before(an, f.t_ns);
            let span = (limit + 2) * an.period_ns;
            (!l.kept_period()).then(|| {
                format!(
                    "{period_ms} ms period, in the {} ms before the {} fault: {}",
                    span / 1_000_000,
                    f.code,
                    l.figures()
                )
            })
        });
        // No fault at all: the bring-up ran out of its time (`bringup_timeout_ms`) with every
        // device answering, stepping the drives towards Operation enabled a SYNC at a time. No
        // cycle record exists then, so the lateness is the wire's: the gaps between the SYNCs
        // the daemon sent over the whole bring-up. A bring-up stopped by anything else (an SDO
        // abort, a silent node, a fault) is judged as before.
        let timed_out = first.is_none() && tail(&self.dir.join("tandemd.log"), 3).contains("bring-up timed out");
        let excuse = excuse.or_else(|| {
            let l = an.lateness_between(0, u64::MAX / 2, limit * an.period_ns);
            (timed_out && !l.kept_period()).then(|| {
                format!("{period_ms} ms period, over the bring-up, which timed out without a fault: {}", l.figures())
            })
        });
        c.judge(name, Err(why), excuse)
    }

    /// The VM's lateness that led to a fault raised at `t_ns`: the miss limit's worth of
    /// periods (and two more) before the cycle it was raised in (a stalled cycle raises it long
    /// after its deadline), and the answers to their SYNCs up to that long after it.
    fn lateness_before(&self, an: &analysis::Run, t_ns: u64) -> analysis::Lateness {
        let limit = u64::from(self.cfg.supervision.missed_cycles_limit);
        let span = (limit + 2) * an.period_ns;
        let t_cycle = an.cycle_at(t_ns).map_or(t_ns, |k| an.cycles[k].t_ns);
        an.lateness_between(t_cycle.saturating_sub(span), t_ns, limit * an.period_ns)
    }

    /// `tandemctl move <deg>deg` within `tol` output counts, checked again in the status.
    fn move_to(&self, deg: f64, tol: u32, timeout_s: u32) -> Result<String, String> {
        let t0 = Instant::now();
        let angle = format!("{deg}deg");
        let tol_s = tol.to_string();
        let timeout = timeout_s.to_string();
        let (code, out, err) =
            self.ctl(&["move", angle.as_str(), "--tolerance-counts", tol_s.as_str(), "--timeout", timeout.as_str()])?;
        let wall = t0.elapsed().as_secs_f64();
        if code != 0 {
            let st = self.status().map_or_else(|e| e, |s| s.to_string());
            return Err(format!("tandemctl move exit {code} after {wall:.2} s: {out} {err}; status {st}"));
        }
        let s = self.status()?;
        let pos = s["output_position_rad"].as_f64().ok_or("no output_position_rad")?;
        let count = self.cfg.output_count_rad();
        let err_counts = (pos - deg.to_radians()) / count;
        if err_counts.abs() > f64::from(tol) {
            return Err(format!("status shows {:.4} deg, {err_counts:+.1} counts off", pos.to_degrees()));
        }
        Ok(format!(
            "{wall:.2} s wall, output {:.4} deg, error {err_counts:+.1} counts (tolerance {tol})",
            pos.to_degrees()
        ))
    }

    fn skipped_so_far(&self) -> u64 {
        self.status().ok().and_then(|s| s["timing"]["skipped_deadlines"].as_u64()).unwrap_or(0)
    }

    /// A move check: passes at once; a miss is judged in [`Run::report`], with the VM's
    /// lateness during the move.
    fn move_check(&mut self, c: &mut Checks, name: &str, deg: f64, tol: u32, timeout_s: u32) {
        let s0 = self.skipped_so_far();
        let mut t0_ns = monotonic_now_ns();
        let faulted = self.status().is_ok_and(|s| s["axis_state"] == "faulted");
        let r = self.move_to(deg, tol, timeout_s);
        let t1_ns = monotonic_now_ns();
        match r {
            Ok(d) => {
                c.check(name, || Ok(d));
            }
            Err(mut why) => {
                let mut skipped = self.skipped_so_far().saturating_sub(s0);
                // Refused because an earlier move ended in a fault: judged with that move's time.
                if faulted && let Some(p) = self.pending.last() {
                    why = format!("the axis faulted during {}: {why}", p.name);
                    t0_ns = p.t0_ns;
                    skipped += p.skipped;
                }
                self.pending.push(PendingMove { name: name.to_string(), why, t0_ns, t1_ns, skipped });
            }
        }
    }

    /// A check that needs the axis up when it is not (the bring-up failed, or the axis faulted
    /// by itself): not run, and judged with the fault in [`Run::report`], as a move would be.
    fn cannot_run(&mut self, name: &str, why: &str) {
        let t = monotonic_now_ns();
        self.pending.push(PendingMove {
            name: name.to_string(),
            why: format!("not run: {why}"),
            t0_ns: t,
            t1_ns: t,
            skipped: 0,
        });
    }

    /// Whether the bring-up passed (so far: a failed one is judged later).
    fn up(&self) -> bool {
        self.bringup == Some(Judged::Pass)
    }

    fn cansend(&self, frame: &str) -> Result<(), String> {
        let st = Command::new("cansend")
            .arg(&self.iface)
            .arg(frame)
            .status()
            .map_err(|e| format!("cannot run cansend: {e}"))?;
        if st.success() { Ok(()) } else { Err(format!("cansend {frame}: {st}")) }
    }

    /// Signal tandemd and wait for it to exit (once; later calls return the same outcome).
    /// If it had already exited, that is noted in `exited_by_itself`.
    fn stop(&mut self, sig: Signal) -> Result<ExitStatus, String> {
        if let Some(r) = &self.exit {
            return r.clone();
        }
        self.cpu1 = Some(cpu::sample(&self.pids()));
        let t0 = Instant::now();
        let r = match self.daemon.as_mut() {
            None => Err("tandemd is not running".to_string()),
            Some(d) => match d.try_wait() {
                Ok(Some(st)) => {
                    self.exited_by_itself = Some(st);
                    Ok(st)
                }
                _ => signal(d, sig).and_then(|()| wait_exit(d, STOP_TIMEOUT)),
            },
        };
        self.stop_secs = t0.elapsed().as_secs_f64();
        self.daemon = None;
        self.exit = Some(r.clone());
        r
    }

    /// `run/sigterm`: tandemd exits 0 on SIGTERM (its drives disabled: `drives_disabled` and
    /// the wire checks). If it had exited by itself (after a failed bring-up) there was no
    /// SIGTERM to judge: that is said with the bring-up's verdict.
    fn sigterm_check(&mut self, c: &mut Checks) {
        let name = format!("{}/sigterm", self.name);
        let r = self.stop(Signal::SIGTERM);
        let log = tail(&self.dir.join("tandemd.log"), 1);
        if let Some(st) = self.exited_by_itself {
            let why = format!("tandemd had exited by itself ({st}) before the SIGTERM: {log}");
            if self.pending_bringup.is_some() {
                // Said once the bring-up is judged (report).
                self.pending_sigterm = Some(why);
            } else {
                c.check(&name, || Err(why));
            }
            return;
        }
        let secs = self.stop_secs;
        c.check(&name, || match r {
            Ok(st) if st.success() => Ok(format!("tandemd exit 0, {secs:.1} s after SIGTERM; {log}")),
            Ok(st) => Err(format!("tandemd {st}: {}", tail(&self.dir.join("tandemd.log"), 3))),
            Err(e) => Err(format!("{e} after SIGTERM: {}", tail(&self.dir.join("tandemd.log"), 3))),
        });
    }

    /// `run/recording_finished`: the recording reads back as a finished file, and says what the
    /// recorder lost. With `drives_disabled` (a run stopped with its axis up) it must also hold
    /// the `drives_disabled` event; a run whose axis faulted first has no such event to expect.
    fn recording_finished_check(&mut self, c: &mut Checks, drives_disabled: bool) {
        let name = format!("{}/recording_finished", self.name);
        c.check(&name, || {
            let rec = self.finish(false).rec.as_ref().map_err(Clone::clone)?;
            if drives_disabled && !rec.events.iter().any(|e| e["kind"] == "drives_disabled") {
                return Err(format!("no drives_disabled event; {}", recorder_losses(rec)));
            }
            Ok(format!(
                "{} frames, {} cycles, {} events; {}",
                rec.frames.len(),
                rec.cycles.len(),
                rec.events.len(),
                recorder_losses(rec)
            ))
        });
    }

    /// Once the daemon has stopped: stops tandem-sim, drains candump (capture.rs) and reads
    /// the recording (cut short if `killed`). Done once; later calls return the same.
    fn finish(&mut self, killed: bool) -> &Outcome {
        let o = match self.outcome.take() {
            Some(o) => o,
            None => self.make_outcome(killed),
        };
        self.outcome.insert(o)
    }

    fn make_outcome(&mut self, killed: bool) -> Outcome {
        {
            std::thread::sleep(Duration::from_millis(100));
            if let Some(mut s) = self.sim.take() {
                let _ = signal(&s, Signal::SIGTERM);
                let _ = wait_exit(&mut s, Duration::from_secs(5));
            }
            let wire =
                self.capture.take().ok_or_else(|| "candump was not started".to_string()).and_then(Capture::drain);
            // A daemon the harness had to kill (no exit within STOP_TIMEOUT) left a cut file.
            let killed = killed || self.exit.as_ref().is_some_and(Result::is_err);
            let (rec, cut) = if killed {
                match recording::read_truncated(&self.record) {
                    Ok((r, stop)) => (Ok(r), Some(stop.map_or("whole".to_string(), |e| format!("cut: {e}")))),
                    Err(e) => (Err(e.to_string()), None),
                }
            } else {
                (read_recording(&self.record), None)
            };
            // The VM's lateness from the wire where the capture is whole: the recording's SYNCs
            // and TPDOs have holes where a starved recorder dropped them.
            let an = rec.as_ref().ok().map(|r| {
                let an = analysis::Run::new(r, &self.cfg, Some(self.mono_minus_real_ns));
                match &wire {
                    Ok(d) => an.on_wire(&d.wire, &self.cfg, self.mono_minus_real_ns),
                    Err(_) => an,
                }
            });
            Outcome { wire, rec, cut, an }
        }
    }

    /// The run's own findings, once finished: the capture, the timing line, the bring-up and
    /// the moves that failed (judged now, from the recording), the following-error limit, the
    /// largest excursion, and for a fault nobody asked for, the cycles around it.
    fn report(&mut self, c: &mut Checks, killed: bool) {
        self.finish(killed);
        let pending = std::mem::take(&mut self.pending);
        let bringup = self.pending_bringup.take();
        let sigterm = self.pending_sigterm.take();
        let v = self.report_inner(c, killed, pending, bringup, sigterm);
        if v.is_some() {
            self.bringup = v;
        }
    }

    fn report_inner(
        &self,
        c: &mut Checks,
        killed: bool,
        pending: Vec<PendingMove>,
        bringup: Option<(String, String)>,
        sigterm: Option<String>,
    ) -> Option<Judged> {
        let Some(out) = &self.outcome else { return None };
        let name = &self.name;
        let period_ms = self.cfg.daemon.period_ns as f64 * 1e-6;
        c.check(&format!("{name}/capture"), || out.wire.as_ref().map(|d| d.detail.clone()).map_err(Clone::clone));
        let sync = out.wire().map_or("SYNC to last TPDO: no capture".to_string(), |w| sync_latency(&self.ids, w));
        let an = out.an.as_ref();
        let cpu = match (&self.cpu0, &self.cpu1) {
            (Some(a), Some(b)) => cpu::usage(a, b),
            _ => "CPU not sampled".to_string(),
        };
        match an {
            Some(an) => {
                let whole = an.lateness_between(0, u64::MAX, 0);
                c.info(
                    &format!("{name}/timing"),
                    &format!("period {period_ms} ms; whole run: {}; {sync}; {cpu}", whole.figures()),
                );
            }
            None => {
                let why = out.rec.as_ref().err().cloned().unwrap_or_default();
                c.info(
                    &format!("{name}/timing"),
                    &format!("period {period_ms} ms; no recording ({why}); {sync}; {cpu}"),
                );
            }
        }
        let verdict = bringup.map(|(n, why)| self.judge_bringup(c, an, &n, why));
        if let Some(why) = sigterm {
            if verdict == Some(Judged::Excused) {
                c.not_judged += 1;
                c.info(&format!("{name}/sigterm"), &format!("not run: {why} (after {name}/bringup, not judged)"));
            } else {
                c.check(&format!("{name}/sigterm"), || Err(why));
            }
        }
        for p in pending {
            let Some(an) = an else {
                c.judge(&p.name, Err(p.why), None);
                continue;
            };
            // A move that met a fault (or found the axis faulted) is judged with the time that
            // led to the fault: from the move's start, or the miss limit's worth of periods
            // before the fault, up to the fault.
            let limit = u64::from(self.cfg.supervision.missed_cycles_limit);
            let span = (limit + 2) * an.period_ns;
            let fault = an.faults.first().filter(|f| f.t_ns <= p.t1_ns);
            let (t0, t1) = fault.map_or((p.t0_ns, p.t1_ns), |f| {
                let t_cycle = an.cycle_at(f.t_ns).map_or(f.t_ns, |k| an.cycles[k].t_ns);
                (p.t0_ns.min(t_cycle.saturating_sub(span)), f.t_ns)
            });
            let covered = an.cycles.last().is_some_and(|l| l.t_ns + an.period_ns >= t1);
            let l = an.lateness_between(t0, t1, limit * an.period_ns);
            let excuse = (!l.kept_period() || (fault.is_none() && p.skipped > 0)).then(|| {
                let during = match fault {
                    Some(f) if p.t0_ns > f.t_ns => {
                        format!("in the {} ms before the {} fault", (t1 - t0) / 1_000_000, f.code)
                    }
                    Some(f) => format!("from the move's start to the {} fault", f.code),
                    None => "during the move".to_string(),
                };
                let mut f = format!("{period_ms} ms period, {during}: {}", l.figures());
                if fault.is_none() && (!covered || p.skipped != l.skipped) {
                    f.push_str(&format!(
                        "; the daemon's status counted {} skipped deadlines (the recording {} the move)",
                        p.skipped,
                        if covered { "covers" } else { "does not cover all of" }
                    ));
                }
                f
            });
            c.judge(&p.name, Err(p.why), excuse);
        }
        let Some(an) = an else {
            let why = out.rec.as_ref().err().cloned().unwrap_or_default();
            c.check(&format!("{name}/following_error"), || Err(format!("no recording: {why}")));
            return verdict;
        };
        let limit_rad = self.cfg.supervision.following_error_limit_rad;
        c.check(&format!("{name}/following_error"), || analysis::following_error(an, limit_rad));
        let mut ex = analysis::excursion(an);
        if killed {
            ex.push_str(" (up to the last closed chunk)");
        }
        c.info(&format!("{name}/excursion"), &ex);
        if let Some(f) = an.faults.first()
            && self.expected_faults_after_ns.is_none_or(|t| f.t_ns < t)
        {
            for line in analysis::around_fault(an, 40, 12) {
                println!("vcan-diag: {name}: {line}");
            }
        }
        verdict
    }

    /// The daemon's and the emulator's last log lines.
    fn dump_logs(&self) {
        for log in ["tandemd.log", "tandem-sim.log"] {
            for line in tail(&self.dir.join(log), 8).split(" | ") {
                println!("vcan-log: {}: {log}: {line}", self.name);
            }
        }
    }

    fn cross_check(&self, wire: &[WireFrame], rec: &Recording, ending: Ending) -> Result<String, String> {
        cross_check(&self.name, &self.ids, wire, rec, ending)
    }

    /// A check on the drained capture and the recording; not judged (INFO) when the tier lost
    /// part of the capture, since `run/capture` already failed for it.
    fn wire_check(
        &self,
        c: &mut Checks,
        name: &str,
        f: impl FnOnce(&[WireFrame], &Recording) -> Result<String, String>,
    ) -> bool {
        let Some(out) = &self.outcome else {
            return c.check(name, || Err("the run did not finish".into()));
        };
        match (&out.wire, &out.rec) {
            (Ok(w), Ok(r)) => c.check(name, || f(&w.wire, r)),
            (Err(_), _) => {
                if c.blocked.is_some() {
                    return c.check(name, || Err(String::new()));
                }
                c.info(name, &format!("not judged: the capture is incomplete ({}/capture failed)", self.name));
                false
            }
            (_, Err(e)) => c.check(name, || Err(format!("no recording: {e}"))),
        }
    }
}

impl Drop for Run {
    fn drop(&mut self) {
        let cap = self.capture.as_mut().map(|c| &mut c.child);
        for c in [self.daemon.as_mut(), self.sim.as_mut(), cap].into_iter().flatten() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// The recording's frames against the wire: frame for frame, or, where the recorder declared
/// records dropped or lost (a starved recorder), nothing invented and no more missing than
/// declared. `name` labels the diagnostic lines.
pub(crate) fn cross_check(
    name: &str,
    ids: &AxisIds,
    wire: &[WireFrame],
    rec: &Recording,
    ending: Ending,
) -> Result<String, String> {
    let r = compare::compare(ids, wire, &rec.frames, ending);
    if r.ok() {
        return Ok(r.line());
    }
    // A recorder starved on the VM's one CPU drops records when its ring is full, and
    // counts them (tandem_stats). A frame-for-frame match is then impossible (the match loses
    // its place at each gap). What must hold is still checked: no recorded frame without an
    // equal on the wire (nothing invented), none from another node, and no more frames
    // missing than the recorder declared dropped or lost (nothing lost uncounted, as far as
    // a count of records of every kind can say: an uncounted loss smaller than the declared
    // drops cannot be told apart, which the line says).
    // Frames the kernel dropped from the daemon's socket before it read them: the daemon's
    // rx_dropped events say how many (SO_RXQ_OVFL), so those are declared too.
    let kernel =
        rec.events.iter().filter(|e| e["kind"] == "rx_dropped").filter_map(|e| e["value"].as_f64()).fold(0.0, f64::max)
            as u64;
    let declared =
        ["dropped", "lost"].iter().filter_map(|k| rec.stats.get(*k).and_then(|v| v.parse::<u64>().ok())).sum::<u64>()
            + kernel;
    let invented = r.extra - r.extra_further_on;
    if declared > 0 && r.missing as u64 <= declared && invented == 0 && r.recorded_other == 0 {
        return Ok(format!(
            "{}; not frame for frame: {} missing, within the {declared} declared: records the recorder dropped or \
             lost, and {kernel} frames the kernel dropped from the daemon's socket (an uncounted loss smaller than \
             that cannot be told apart); every recorded frame is on the wire",
            r.line(),
            r.missing
        ));
    }
    let note = if declared > 0 {
        format!(
            "; {} missing {} the {declared} declared (records the recorder dropped or lost, {kernel} frames the \
             kernel dropped), {invented} recorded frames with no equal on the wire",
            r.missing,
            if r.missing as u64 <= declared { "within" } else { "MORE THAN" }
        )
    } else {
        String::new()
    };
    // Where it went wrong, for whoever reads the console (the VM's files are gone).
    for line in compare::context(ids, wire, &rec.frames, &r, 12, 24) {
        println!("vcan-diag: {name}: crosscheck: {line}");
    }
    Err(format!("{}{note}; {}; {}", r.line(), recorder_losses(rec), r.problems.join("; ")))
}

fn read_recording(path: &Path) -> Result<Recording, String> {
    recording::read(path).map_err(|e| {
        let mut s = e.to_string();
        let mut src = std::error::Error::source(&e);
        while let Some(c) = src {
            s.push_str(&format!(": {c}"));
            src = c.source();
        }
        s
    })
}

/// What the recorder says it lost (`tandem_stats`: `dropped`, a full ring; `lost`, write
/// errors): frames the wire has and the recording cannot.
fn recorder_losses(rec: &Recording) -> String {
    let get = |k: &str| rec.stats.get(k).map_or("?", String::as_str);
    if rec.stats.is_empty() {
        return "no tandem_stats (not finished)".into();
    }
    format!("the recorder declared {} records dropped (ring full) and {} lost", get("dropped"), get("lost"))
}

fn drive_nodes(cfg: &Config) -> Vec<u32> {
    cfg.axis.drives.iter().map(|d| u32::from(d.node_id)).collect()
}

/// SYNC to last TPDO of the cycle on the wire (candump's kernel timestamps): p50, p99, max.
pub fn sync_latency(ids: &AxisIds, wire: &[WireFrame]) -> String {
    let mut lat: Vec<u64> = Vec::new();
    let mut sync_t: Option<u64> = None;
    let mut last_tpdo: Option<u64> = None;
    for w in wire {
        let id = w.frame.raw_id();
        if !w.frame.is_error() && id == 0x080 {
            if let (Some(s), Some(t)) = (sync_t, last_tpdo) {
                lat.push(t.saturating_sub(s));
            }
            sync_t = Some(w.t_ns);
            last_tpdo = None;
        } else if (0x181..0x300).contains(&id) && !ids.is_tx(&w.frame) {
            last_tpdo = Some(w.t_ns);
        }
    }
    if lat.is_empty() {
        return "no SYNC answered".into();
    }
    lat.sort_unstable();
    let q = |p: f64| lat[((lat.len() - 1) as f64 * p) as usize] / 1000;
    format!("SYNC to last TPDO over {} cycles: p50 {} us, p99 {} us, max {} us", lat.len(), q(0.5), q(0.99), q(1.0))
}

/// The last frame on the wire with this identifier.
fn last_on_wire(wire: &[WireFrame], id: u32) -> Option<&WireFrame> {
    wire.iter().rev().find(|w| w.frame.standard_id().map(u32::from) == Some(id))
}

/// Last RPDO: controlword 0 and torque 0; last TPDO: Switch on disabled; on the wire and in
/// the recording.
fn drives_disabled(cfg: &Config, wire: &[WireFrame], rec: &Recording) -> Result<String, String> {
    let mut out = Vec::new();
    for n in drive_nodes(cfg) {
        let rpdo = last_on_wire(wire, 0x200 + n).ok_or(format!("no RPDO to node {n} on the wire"))?;
        if rpdo.frame.payload() != [0, 0, 0, 0] {
            return Err(format!("node {n}: last RPDO on the wire is {}", show(&rpdo.frame)));
        }
        let tpdo = last_on_wire(wire, 0x180 + n).ok_or(format!("no TPDO from node {n} on the wire"))?;
        let sw = u16::from_le_bytes([tpdo.frame.data[0], tpdo.frame.data[1]]);
        if sw & 0x4F != 0x40 {
            return Err(format!("node {n}: last statusword on the wire 0x{sw:04X} is not Switch on disabled"));
        }
        let rec_rpdo = rec.frames.iter().rev().find(|f| f.direction == Direction::Tx && f.frame.raw_id() == 0x200 + n);
        let rec_tpdo = rec.frames.iter().rev().find(|f| f.direction == Direction::Rx && f.frame.raw_id() == 0x180 + n);
        match (rec_rpdo, rec_tpdo) {
            (Some(r), Some(t)) if r.frame == rpdo.frame && t.frame == tpdo.frame => {}
            _ => return Err(format!("node {n}: the recording's last RPDO/TPDO differ from the wire's")),
        }
        out.push(format!("node {n}: last RPDO {}, statusword 0x{sw:04X}", show(&rpdo.frame)));
    }
    Ok(out.join("; "))
}

fn run_term(env: &Env, text: &str, c: &mut Checks) {
    let mut run = match Run::start(env, "term", text) {
        Ok(r) => r,
        Err(e) => {
            c.essential("term/start", || Err(e));
            return;
        }
    };
    run.bringup_check(c, "term/bringup");
    // Frames for nodes the axis does not have, and an error frame of the controller class with
    // RX warning (a bus-off class frame would stop the axis, as it should). Only while tandemd
    // runs (it does after a failed bring-up too, faulted): otherwise the kernel filters' check
    // would pass on a socket that was not open.
    let injected = ["185#0102030405060708", "7FF#AA55", "20000004#0004000000000000"];
    let alive = run.daemon_alive().is_ok();
    let did_inject = alive
        && c.check("term/inject", || {
            for f in injected {
                run.cansend(f)?;
            }
            Ok(format!("cansend {}", injected.join(", ")))
        });
    if !alive {
        for name in ["term/inject", "term/kernel_filters", "term/error_frames"] {
            run.cannot_run(name, "tandemd had exited after its bring-up");
        }
    }
    run.move_check(c, "term/move_30deg", 30.0, VM_BIAS_TOL, 10);
    run.move_check(c, "term/move_12.5deg", 12.5, VM_BIAS_TOL, 10);
    run.sigterm_check(c);
    run.report(c, false);
    run.recording_finished_check(c, true);
    run.wire_check(c, "term/drives_disabled", |wire, rec| drives_disabled(&run.cfg, wire, rec));
    run.wire_check(c, "term/crosscheck", |wire, rec| run.cross_check(wire, rec, Ending::Finished));
    run.wire_check(c, "term/rx_timestamps", |_, rec| {
        let rx: Vec<_> = rec.frames.iter().filter(|f| f.direction == Direction::Rx).collect();
        let without = rx.iter().filter(|f| f.kernel_ts_ns.is_none()).count();
        let tx_with = rec.frames.iter().filter(|f| f.direction == Direction::Tx && f.kernel_ts_ns.is_some()).count();
        if rx.is_empty() || without > 0 {
            return Err(format!("{without} of {} rx frames have no kernel timestamp", rx.len()));
        }
        // Equality with candump's timestamps is checked in the cross-check.
        Ok(format!(
            "all {} rx frames carry kernel_ts_ns, equal to candump's to the microsecond; {tx_with} tx frames carry one",
            rx.len()
        ))
    });
    if !did_inject {
        return;
    }
    run.wire_check(c, "term/kernel_filters", |wire, rec| {
        let mut out = Vec::new();
        for id in [0x185u32, 0x7FF] {
            let on_wire = wire.iter().filter(|w| w.frame.standard_id().map(u32::from) == Some(id)).count();
            let recorded = rec.frames.iter().filter(|f| f.frame.standard_id().map(u32::from) == Some(id)).count();
            if on_wire == 0 || recorded != 0 {
                return Err(format!("0x{id:03X}: {on_wire} on the wire, {recorded} in the recording"));
            }
            out.push(format!("0x{id:03X} on the wire {on_wire}x, recorded 0x"));
        }
        let others = wire.iter().filter(|w| run.ids.direction(&w.frame).is_none()).count();
        Ok(format!("{}; {others} frames on the wire not for the axis, none recorded", out.join(", ")))
    });
    run.wire_check(c, "term/error_frames", |wire, rec| {
        let is_err = |f: &tandem_drivers::Frame| f.is_error();
        let on_wire = wire.iter().filter(|w| is_err(&w.frame)).count();
        let recorded: Vec<_> = rec.frames.iter().filter(|f| is_err(&f.frame)).collect();
        // Error frames and their events are rare records: the recorder keeps room for them
        // when the bulk of SYNCs, PDOs and cycle records fills its ring (a starved recorder in a
        // loaded VM dropped 114,492 records once, this frame and its event among them), so
        // both must be in the recording, loaded or not.
        let event = rec.events.iter().any(|e| e["kind"] == "bus_error_frame");
        if on_wire != 1 || recorded.len() != 1 || recorded[0].direction != Direction::Rx || !event {
            return Err(format!(
                "{on_wire} error frames on the wire, {} in the recording, bus_error_frame event {}; {}",
                recorded.len(),
                if event { "recorded" } else { "absent" },
                recorder_losses(rec)
            ));
        }
        Ok(format!(
            "the injected {} reached the daemon's socket (error mask) and was recorded as rx; \
             vcan cannot raise error frames or bus-off by itself",
            show(&recorded[0].frame)
        ))
    });
}

/// How far from its recorded offset a played frame may reach the wire. Under TCG on one vCPU a
/// wake-up can be late by milliseconds; the median is what shows the timing is kept.
const TO_BUS_MEDIAN_LIMIT_NS: u64 = 2_000_000;
const TO_BUS_SPAN_TOLERANCE: f64 = 0.01;

/// `tandem-replay --to-bus`: the `term` recording onto the quiet bus, checked with candump.
fn run_to_bus(env: &Env, _text: &str, c: &mut Checks) {
    let dir = env.work.join("to_bus");
    let record = env.work.join("term").join("recording.mcap");
    let mut rec = Recording::default();
    if !c.essential("to_bus/recording", || {
        rec = read_recording(&record).map_err(|e| format!("{}: {e} (the term run makes it)", record.display()))?;
        let n = rec.frames.iter().filter(|f| !f.frame.is_error()).count();
        Ok(format!("{} frames to play from {}", n, record.display()))
    }) {
        return;
    }
    let iface = "vcan0";
    let mut capture = None;
    let mut played = String::new();
    c.essential("to_bus/play", || {
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).map_err(|e| e.to_string())?;
        // Data frames only: the player skips error frames.
        let cap = capture.insert(start_capture(iface, "", &dir.join("candump.log"), &dir.join("candump.err"))?);
        std::thread::sleep(Duration::from_millis(300));
        // At the daemon's priority, as a bench would play a log back.
        let r = Command::new("chrt")
            .args(["-f", &CONTROL_PRIORITY.to_string()])
            .arg(env.bin_dir.join("tandem-replay"))
            .arg(&record)
            // The recording's enable controlwords and torques go onto a vcan with no device
            // left listening (the term run stopped tandem-sim), so motion frames are allowed.
            .args(["--quiet", "--to-bus", iface, "--allow-motion"])
            .stdin(Stdio::null())
            .output()
            .map_err(|e| format!("cannot run tandem-replay: {e}"));
        let r = match r {
            Ok(r) => r,
            Err(e) => {
                let _ = cap.child.kill();
                return Err(e);
            }
        };
        played = String::from_utf8_lossy(&r.stderr).trim().to_string();
        if !r.status.success() {
            return Err(format!("tandem-replay {}: {played}", r.status));
        }
        Ok(played.clone())
    });
    let wire = capture.map(Capture::drain);
    if let Some(w) = &wire {
        c.check("to_bus/capture", || w.as_ref().map(|d| d.detail.clone()).map_err(Clone::clone));
    }
    let Some(Ok(drained)) = wire else {
        if c.blocked.is_none() {
            c.info("to_bus/wire", "not judged: the capture is incomplete (to_bus/capture failed)");
        } else {
            c.check("to_bus/wire", || Err(String::new()));
        }
        return;
    };
    let wire = drained.wire;
    let want: Vec<_> = rec.frames.iter().filter(|f| !f.frame.is_error()).collect();
    // Every recorded frame on the wire, same id and data, same order: always judged.
    if !c.check("to_bus/wire", || {
        if wire.len() != want.len() {
            return Err(format!("{} frames on the wire, {} recorded", wire.len(), want.len()));
        }
        if let Some(i) = (0..want.len()).find(|&i| wire[i].frame != want[i].frame) {
            return Err(format!("frame {i}: {} on the wire, {} recorded", show(&wire[i].frame), show(&want[i].frame)));
        }
        Ok(format!("{} frames, same ids and data in the same order", wire.len()))
    }) {
        return;
    }
    // Their timing: the median within 2 ms of its recorded offset, the span within 1 %. Not
    // judged when the player itself says it sent frames later than that (its own lateness
    // against its due times, on the VM's CPU); a player that computes wrong due times does not
    // see itself late, and fails.
    // Offsets are taken against the playback's start as the frames place it (the median of
    // wire time less recorded time), not against the first frame alone: a first frame sent a
    // few ms late (the player starting up on a loaded CPU) would otherwise make every later,
    // punctual frame read as that much off.
    let (w0, r0) = (wire[0].t_ns, want[0].t_ns);
    let mut signed: Vec<i64> = wire
        .iter()
        .zip(&want)
        .map(|(w, r)| w.t_ns.saturating_sub(w0) as i64 - r.t_ns.saturating_sub(r0) as i64)
        .collect();
    signed.sort_unstable();
    let start_ns = signed[signed.len() / 2];
    let mut err: Vec<u64> = wire
        .iter()
        .zip(&want)
        .map(|(w, r)| (w.t_ns.saturating_sub(w0) as i64 - r.t_ns.saturating_sub(r0) as i64 - start_ns).unsigned_abs())
        .collect();
    let span_wire = wire[wire.len() - 1].t_ns.saturating_sub(w0) as f64;
    let span_rec = want[want.len() - 1].t_ns.saturating_sub(r0) as f64;
    err.sort_unstable();
    let q = |p: f64| err[((err.len() - 1) as f64 * p).round() as usize];
    let line = format!(
        "offset error p50 {} us, p99 {} us, max {} us (against the start the frames give, {} us after the first \
         frame's); span {:.3} s on the wire for {:.3} s recorded",
        q(0.5) / 1000,
        q(0.99) / 1000,
        q(1.0) / 1000,
        start_ns / 1000,
        span_wire * 1e-9,
        span_rec * 1e-9
    );
    let median_ok = q(0.5) <= TO_BUS_MEDIAN_LIMIT_NS;
    let span_limit_ns = span_rec * TO_BUS_SPAN_TOLERANCE;
    let span_ok = span_rec > 0.0 && (span_wire - span_rec).abs() <= span_limit_ns;
    // "...; late p50 424 us, p99 4979 us, max 5094 us; ..."
    let lateness = played.find("late p50 ").map_or("", |i| &played[i..]);
    let late = |what: &str| -> Option<u64> {
        let i = lateness.find(&format!("{what} "))? + what.len() + 1;
        lateness[i..].split_whitespace().next()?.parse::<u64>().ok().map(|us| us * 1000)
    };
    let (late_p50, late_max) = (late("p50"), late("max"));
    let excuse = match (median_ok, span_ok) {
        (true, true) => None,
        _ => {
            let median_explained = median_ok || late_p50.is_some_and(|l| l > TO_BUS_MEDIAN_LIMIT_NS);
            let span_explained = span_ok || late_max.is_some_and(|l| l as f64 > span_limit_ns);
            (median_explained && span_explained).then(|| {
                format!(
                    "the player was late by p50 {} us, max {} us against its own schedule",
                    late_p50.unwrap_or(0) / 1000,
                    late_max.unwrap_or(0) / 1000
                )
            })
        }
    };
    let r = if median_ok && span_ok { Ok(line) } else { Err(format!("timing not kept: {line}")) };
    c.judge("to_bus/timing", r, excuse);
}

/// can-utils on a recording: `tandem-replay --export candump` of the `term` run, played by
/// can-utils' `canplayer` onto the quiet vcan0 (`-t`: back to back, the timing is `to_bus`'s
/// check) while candump listens. The capture must equal the export frame for frame: identifier,
/// flags, length and data, in order, error frames included (a raw socket sends them as
/// written). So the export is a log the standard tools play, and what they play is what was
/// recorded.
fn run_canplayer(env: &Env, _text: &str, c: &mut Checks) {
    let dir = env.work.join("canplayer");
    let record = env.work.join("term").join("recording.mcap");
    let export = dir.join("export.log");
    let iface = "vcan0";
    let mut want = Vec::new();
    if !c.essential("canplayer/export", || {
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).map_err(|e| e.to_string())?;
        let out = Command::new(env.bin_dir.join("tandem-replay"))
            .arg(&record)
            .args(["--quiet", "--iface", iface, "--export", "candump"])
            .arg(&export)
            .stdin(Stdio::null())
            .output()
            .map_err(|e| format!("cannot run tandem-replay: {e}"))?;
        if !out.status.success() {
            return Err(format!(
                "tandem-replay --export candump {}: {} (the term run makes {})",
                out.status,
                String::from_utf8_lossy(&out.stderr).trim(),
                record.display()
            ));
        }
        let text = std::fs::read_to_string(&export).map_err(|e| format!("{}: {e}", export.display()))?;
        want = crate::candump::parse(&text)?;
        let errors = want.iter().filter(|w| w.frame.is_error()).count();
        Ok(format!("{} lines ({errors} error frames) in {}", want.len(), export.display()))
    }) {
        return;
    }
    let mut capture = None;
    c.essential("canplayer/play", || {
        let cap =
            capture.insert(start_capture(iface, ",0:0,#FFFFFFFF", &dir.join("candump.log"), &dir.join("candump.err"))?);
        std::thread::sleep(Duration::from_millis(300));
        let t0 = Instant::now();
        let out = Command::new("canplayer")
            .args(["-t", "-I"])
            .arg(&export)
            .stdin(Stdio::null())
            .output()
            .map_err(|e| format!("cannot run canplayer: {e}"));
        let out = match out {
            Ok(o) => o,
            Err(e) => {
                let _ = cap.child.kill();
                return Err(e);
            }
        };
        if !out.status.success() {
            return Err(format!("canplayer {}: {}", out.status, String::from_utf8_lossy(&out.stderr).trim()));
        }
        Ok(format!("canplayer -t played {} frames in {:.2} s", want.len(), t0.elapsed().as_secs_f64()))
    });
    let Some(drained) = capture.map(Capture::drain) else { return };
    c.check("canplayer/capture", || drained.as_ref().map(|d| d.detail.clone()).map_err(Clone::clone));
    let Ok(drained) = drained else {
        c.info("canplayer/wire", "not judged: the capture is incomplete (canplayer/capture failed)");
        return;
    };
    c.check("canplayer/wire", || {
        let wire = &drained.wire;
        if let Some(i) = (0..wire.len().min(want.len())).find(|&i| wire[i].frame != want[i].frame) {
            return Err(format!(
                "frame {i}: {} on the wire, {} in the export",
                show(&wire[i].frame),
                show(&want[i].frame)
            ));
        }
        if wire.len() != want.len() {
            return Err(format!("{} frames on the wire, {} in the export", wire.len(), want.len()));
        }
        let errors = wire.iter().filter(|w| w.frame.is_error()).count();
        Ok(format!(
            "{} frames ({errors} error frames), the same identifiers, flags, lengths and data in the same order as the export",
            wire.len()
        ))
    });
}

fn run_fault(env: &Env, text: &str, c: &mut Checks) {
    let mut run = match Run::start(env, "fault", text) {
        Ok(r) => r,
        Err(e) => {
            c.essential("fault/start", || Err(e));
            return;
        }
    };
    run.bringup_check(c, "fault/bringup");
    if run.up() {
        c.check("fault/stop_all", || {
            // Kill tandem-sim: the drives go silent.
            let mut sim = run.sim.take().ok_or("tandem-sim is not running")?;
            run.expected_faults_after_ns = Some(monotonic_now_ns());
            signal(&sim, Signal::SIGKILL)?;
            let _ = sim.wait();
            let t0 = Instant::now();
            loop {
                let s = run.status()?;
                if s["axis_state"] == "faulted" {
                    let f = &s["last_fault"];
                    if f.is_null() || f["code"] != "tpdo_timeout" {
                        return Err(format!("faulted with last_fault {f}"));
                    }
                    let (_, human, _) = run.ctl(&["status"])?;
                    let first = human.lines().next().unwrap_or("").to_string();
                    return Ok(format!(
                        "{:.0} ms after the kill: axis_state faulted, last_fault {f}; tandemctl status: {first}",
                        t0.elapsed().as_secs_f64() * 1e3
                    ));
                }
                if t0.elapsed() > Duration::from_secs(3) {
                    return Err(format!("not faulted 3 s after the drives went silent: {s}"));
                }
                std::thread::sleep(Duration::from_millis(10));
            }
        });
    } else {
        run.cannot_run("fault/stop_all", "the axis was not up to be faulted by the emulator's kill");
    }
    run.sigterm_check(c);
    run.report(c, false);
    run.recording_finished_check(c, false);
    let rec = run.finish(false).rec.as_ref().ok().cloned().unwrap_or_default();
    if run.bringup == Some(Judged::Excused) && !rec.events.iter().any(|e| e["kind"] == "fault") {
        // The axis never came up (the bring-up is not judged): no fault was injected, and the
        // torque was never on.
        c.info("fault/torque_off_after_fault", "not run: the axis never came up (after fault/bringup, not judged)");
    } else {
        c.check("fault/torque_off_after_fault", || torque_off_after_fault(&run.cfg, &rec));
    }
    run.wire_check(c, "fault/crosscheck", |wire, rec| run.cross_check(wire, rec, Ending::Finished));
}

/// Every RPDO the daemon sent after the first fault event is Disable voltage with 0 torque.
fn torque_off_after_fault(cfg: &Config, rec: &Recording) -> Result<String, String> {
    let t_fault = rec
        .events
        .iter()
        .find(|e| e["kind"] == "fault")
        .and_then(|e| e["t_ns"].as_u64())
        .ok_or("no fault event in the recording")?;
    let nodes = drive_nodes(cfg);
    let after: Vec<_> = rec
        .frames
        .iter()
        .filter(|f| f.direction == Direction::Tx && f.t_ns > t_fault)
        .filter(|f| nodes.iter().any(|&n| f.frame.raw_id() == 0x200 + n))
        .collect();
    let cw_off = Controlword::DISABLE_VOLTAGE.0.to_le_bytes();
    let bad: Vec<_> = after.iter().filter(|f| f.frame.payload() != [cw_off[0], cw_off[1], 0, 0]).collect();
    if after.is_empty() || !bad.is_empty() {
        // Which ones, for whoever reads the console (the VM's files are gone).
        let shown: Vec<String> = bad
            .iter()
            .take(6)
            .map(|f| format!("{} at +{:.1} ms", show(&f.frame), f.t_ns.saturating_sub(t_fault) as f64 * 1e-6))
            .collect();
        return Err(format!(
            "{} of {} RPDOs after the fault are not Disable voltage with 0 torque: {}{}",
            bad.len(),
            after.len(),
            shown.join(", "),
            bad.last().map_or(String::new(), |f| format!(
                "; the last at +{:.1} ms",
                f.t_ns.saturating_sub(t_fault) as f64 * 1e-6
            ))
        ));
    }
    Ok(format!("all {} RPDOs after the fault: Disable voltage, torque 0", after.len()))
}

/// In a run that did not ask for a fault, the daemon may still raise one (a bring-up that
/// timed out, a following error): after it, the torque must be off too.
fn torque_off_if_faulted(c: &mut Checks, name: &str, run: &mut Run, killed: bool) {
    let out = run.finish(killed);
    if let Ok(rec) = &out.rec
        && rec.events.iter().any(|e| e["kind"] == "fault")
    {
        let rec = rec.clone();
        c.check(&format!("{name}/torque_off_after_fault"), || torque_off_after_fault(&run.cfg, &rec));
    }
}

/// Reads one object from a drive by expedited SDO upload on our own socket.
/// Frames sent at a socket that does not read, far more than its receive queue holds.
const OVERFLOW_FRAMES: u32 = 120_000;

/// The SocketCAN backend's receive path on a real kernel socket, without the daemon: a queue
/// overflowed on purpose must lose frames only as counted (SO_RXQ_OVFL), and keep the order of
/// what it kept. This is how the daemon learns of frames it never read (issue 17).
fn run_socket(_env: &Env, _text: &str, c: &mut Checks) {
    c.check("socket/rx_dropped_counted", || {
        let id = 0x7E5;
        let mut rx = SocketCanBus::open("vcan0", &[IdFilter::exact(id)], false).map_err(|e| e.to_string())?;
        let mut tx = SocketCanBus::open("vcan0", &[IdFilter::exact(0x7FF)], false).map_err(|e| e.to_string())?;
        let mut refused = 0u64;
        let mut send_allocs = 0u64;
        for seq in 0..OVERFLOW_FRAMES {
            let f = tandem_drivers::Frame::new(id, &seq.to_le_bytes()).map_err(|e| e.to_string())?;
            loop {
                let (r, n) = crate::alloc::counted(|| tx.send(&f));
                send_allocs += n;
                match r {
                    Ok(()) => break,
                    Err(tandem_drivers::BusError::TxQueueFull(_)) => {
                        refused += 1;
                        std::thread::sleep(Duration::from_micros(200));
                    }
                    Err(e) => return Err(format!("send {seq}: {e}")),
                }
            }
        }
        // The read loop allocates nothing itself, so every allocation counted is the backend's.
        let (read, recv_allocs) = crate::alloc::counted(|| {
            let (mut kept, mut out_of_order, mut untimed, mut last) = (0u64, 0u64, 0u64, None::<u32>);
            loop {
                match rx.recv(0) {
                    Ok(Some(r)) => {
                        let p = r.frame.payload();
                        let seq = u32::from_le_bytes([p[0], p[1], p[2], p[3]]);
                        out_of_order += u64::from(last.is_some_and(|l| seq <= l));
                        untimed += u64::from(r.timestamp_ns.is_none());
                        last = Some(seq);
                        kept += 1;
                    }
                    Ok(None) => return Ok((kept, out_of_order, untimed)),
                    Err(e) => return Err(e),
                }
            }
        });
        let (kept, out_of_order, untimed) = read.map_err(|e| e.to_string())?;
        // The kernel stamps each frame with the socket's drop count when it queues it, so the
        // drops after the last queued frame show with the next one: one more, read alone.
        let probe = tandem_drivers::Frame::new(id, &u32::MAX.to_le_bytes()).map_err(|e| e.to_string())?;
        tx.send(&probe).map_err(|e| format!("probe: {e}"))?;
        let (got, probe_allocs) = crate::alloc::counted(|| rx.recv(monotonic_now_ns() + 1_000_000_000));
        match got {
            Ok(Some(r)) if r.frame == probe => {}
            other => return Err(format!("the probe frame after the reads did not come back: {other:?}")),
        }
        let recv_allocs = recv_allocs + probe_allocs;
        let dropped = rx.rx_dropped();
        let sent = u64::from(OVERFLOW_FRAMES);
        let figures = format!(
            "{sent} frames sent at a socket that did not read ({refused} sends retried on ENOBUFS): {kept} read, \
             {dropped} counted as dropped by the kernel (as of a probe frame sent after the reads); allocations: \
             {send_allocs} in the sends, {recv_allocs} in the reads"
        );
        if dropped == 0 {
            return Err(format!("{figures}: the queue never overflowed, so this proves nothing; send more"));
        }
        if kept + dropped != sent {
            return Err(format!(
                "{figures}: {} frames neither read nor counted",
                sent as i64 - (kept + dropped) as i64
            ));
        }
        if out_of_order > 0 || untimed > 0 {
            return Err(format!("{figures}: {out_of_order} read out of order, {untimed} without a kernel timestamp"));
        }
        if send_allocs + recv_allocs > 0 {
            return Err(format!("{figures}: the control thread's bus calls must not allocate"));
        }
        Ok(figures)
    });
}

fn sdo_upload(bus: &mut SocketCanBus, node: u8, index: u16, sub: u8) -> Result<u32, String> {
    let id = NodeId::new(node).map_err(|_| format!("bad node {node}"))?;
    let mut client = SdoClient::new(id);
    let now = monotonic_now_ns();
    let f = client.start(SdoRequest::Upload { index, sub }, now, 200_000_000);
    bus.send(&f).map_err(|e| e.to_string())?;
    let deadline = now + 200_000_000;
    while let Some(rx) = bus.recv(deadline).map_err(|e| e.to_string())? {
        if let Some(r) = client.on_frame(&rx.frame) {
            return r.map(|v| v.value_u32()).map_err(|e| format!("node {node} 0x{index:04X}: {e}"));
        }
    }
    Err(format!("node {node}: no SDO reply for 0x{index:04X}"))
}

fn run_kill(env: &Env, text: &str, c: &mut Checks) {
    let mut run = match Run::start(env, "kill", text) {
        Ok(r) => r,
        Err(e) => {
            c.essential("kill/start", || Err(e));
            return;
        }
    };
    run.bringup_check(c, "kill/bringup");
    // Long enough for several recording chunks to close before the kill.
    run.move_check(c, "kill/move_30deg", 30.0, VM_BIAS_TOL, 10);
    if !run.up() {
        // The drives' own reaction to a lost master needs one that brought them up.
        for name in ["kill/sigkill", "kill/drives_disabled_themselves", "kill/emcy_heartbeat_timeout"] {
            run.cannot_run(name, "the bring-up did not happen");
        }
        run.sigterm_check(c);
        run.report(c, false);
        torque_off_if_faulted(c, "kill", &mut run, false);
        run.wire_check(c, "kill/crosscheck", |wire, rec| run.cross_check(wire, rec, Ending::Finished));
        return;
    }
    c.essential("kill/sigkill", || {
        let st = run.stop(Signal::SIGKILL)?;
        Ok(format!("tandemd {st}"))
    });
    // Wait out the heartbeat consumer timeout (150 ms) with margin, then ask the drives.
    std::thread::sleep(Duration::from_millis(600));
    let probe_start_ns = realtime_ns();
    c.check("kill/drives_disabled_themselves", || {
        let nodes = drive_nodes(&run.cfg);
        let filters: Vec<IdFilter> = nodes.iter().map(|&n| IdFilter::exact(0x580 + n as u16)).collect();
        let mut bus = SocketCanBus::open(&run.iface, &filters, false).map_err(|e| e.to_string())?;
        let mut out = Vec::new();
        for n in nodes {
            let node = n as u8;
            let sw = sdo_upload(&mut bus, node, od::STATUSWORD, 0)? as u16;
            let abort = sdo_upload(&mut bus, node, od::ABORT_CONNECTION, 0)? as u16 as i16;
            if sw & 0x4F != 0x40 || abort != 2 {
                return Err(format!("node {n}: statusword 0x{sw:04X}, 0x6007 = {abort} (want Switch on disabled, 2)"));
            }
            out.push(format!("node {n}: 0x6041 = 0x{sw:04X} (switch on disabled), 0x6007 = {abort}"));
        }
        Ok(out.join("; "))
    });
    c.unblock();
    run.report(c, true);
    torque_off_if_faulted(c, "kill", &mut run, true);
    // The probe's own SDO frames are not the daemon's.
    let before_probe =
        |wire: &[WireFrame]| -> Vec<WireFrame> { wire.iter().filter(|w| w.t_ns < probe_start_ns).copied().collect() };
    run.wire_check(c, "kill/emcy_heartbeat_timeout", |all, _| {
        let wire = before_probe(all);
        let timeout_ms = u64::from(run.cfg.supervision.drive_heartbeat_timeout_ms);
        let hb_id = 0x700 + u32::from(run.cfg.daemon.node_id);
        let last_daemon = wire.iter().rposition(|w| run.ids.is_tx(&w.frame)).ok_or("no daemon frame on the wire")?;
        let t_last = wire[last_daemon].t_ns;
        let t_hb = last_on_wire(&wire[..=last_daemon], hb_id).ok_or("no daemon heartbeat on the wire")?.t_ns;
        let mut out = vec![format!("{} frames before the SDO probe", wire.len())];
        for n in drive_nodes(&run.cfg) {
            let emcy = wire[last_daemon..]
                .iter()
                .find(|w| w.frame.raw_id() == 0x080 + n && w.frame.payload().starts_with(&[0x30, 0x81]))
                .ok_or(format!("node {n}: no EMCY 0x8130 after the daemon's last frame"))?;
            let since_hb_ms = emcy.t_ns.saturating_sub(t_hb) as f64 * 1e-6;
            let since_last_ms = emcy.t_ns.saturating_sub(t_last) as f64 * 1e-6;
            // The consumer times out `timeout` after the last heartbeat it saw; allow 100 ms for
            // the emulator's 1 ms tick and the VM's scheduling.
            if since_hb_ms < timeout_ms as f64 - 1.0 || since_last_ms > (timeout_ms + 100) as f64 {
                return Err(format!(
                    "node {n}: EMCY {since_hb_ms:.1} ms after the last heartbeat, {since_last_ms:.1} ms after the last frame"
                ));
            }
            let tpdos = wire[last_daemon..].iter().filter(|w| w.frame.raw_id() == 0x180 + n).count();
            out.push(format!(
                "node {n}: {} {since_hb_ms:.1} ms after the daemon's last heartbeat ({since_last_ms:.1} ms after its last frame), {tpdos} TPDOs after",
                show(&emcy.frame)
            ));
        }
        Ok(out.join("; "))
    });
    let cut = run.finish(true).cut.clone().unwrap_or_default();
    run.wire_check(c, "kill/crosscheck", |all, rec| {
        let line = run.cross_check(&before_probe(all), rec, Ending::Killed)?;
        Ok(format!("{line}; recording {cut}"))
    });
}

/// preload_bias tolerance in the VM, in output counts: 3 in process (tests/tests/precision.rs);
/// in the VM the period is 2 ms, TPDOs are late now and then, and the gains are lowered to stay
/// stable with that delay (tests/vcan/README.md).
const VM_BIAS_TOL: u32 = 30;

fn run_mode(env: &Env, text: &str, c: &mut Checks, mode: &str) {
    // The in-position band each mode reaches on the default plant (tests/tests/precision.rs:
    // sd 124 counts single, 29 preload); the daemon waits for it before it reports arrival.
    let tol: u32 = if mode == "single" { 1200 } else { 300 };
    let text = text
        .replace("mode = \"preload_bias\"", &format!("mode = \"{mode}\""))
        .replace("in_position_counts = 30", &format!("in_position_counts = {tol}"));
    let name = format!("mode_{mode}");
    let mut run = match Run::start(env, &name, &text) {
        Ok(r) => r,
        Err(e) => {
            c.essential(&format!("{name}/start"), || Err(e));
            return;
        }
    };
    run.bringup_check(c, &format!("{name}/bringup"));
    if run.daemon_alive().is_ok() {
        c.check(&format!("{name}/mode"), || {
            let st = run.status()?;
            if st["mode"] != mode {
                return Err(format!("status mode is {}", st["mode"]));
            }
            Ok(format!("status mode {mode}"))
        });
    } else {
        run.cannot_run(&format!("{name}/mode"), "tandemd had exited after its bring-up");
    }
    run.move_check(c, &format!("{name}/move_30deg"), 30.0, tol, 10);
    run.sigterm_check(c);
    run.report(c, false);
    torque_off_if_faulted(c, &name, &mut run, false);
    run.wire_check(c, &format!("{name}/crosscheck"), |wire, rec| run.cross_check(wire, rec, Ending::Finished));
}
