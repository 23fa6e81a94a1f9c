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

use crate::candump::{self, WireFrame, show};
use crate::compare::{self, AxisIds, Ending};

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

/// The checks, in order, and whether they passed.
#[derive(Debug, Default)]
pub struct Checks {
    pub passed: usize,
    pub failed: usize,
    blocked: Option<String>,
}

impl Checks {
    /// Runs one check (or fails it at once if an earlier essential step failed) and prints it.
    fn check(&mut self, name: &str, f: impl FnOnce() -> Result<String, String>) -> bool {
        let r = match &self.blocked {
            Some(why) => Err(format!("not run: {why}")),
            None => f(),
        };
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
    fn essential(&mut self, name: &str, f: impl FnOnce() -> Result<String, String>) -> bool {
        let ok = self.check(name, f);
        if !ok && self.blocked.is_none() {
            self.blocked = Some(format!("{name} failed"));
        }
        ok
    }

    fn unblock(&mut self) {
        self.blocked = None;
    }
}

/// One run: the environment, the config text, the checks to add to.
type RunFn = fn(&Env, &str, &mut Checks);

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
    let runs: [(&str, RunFn); 6] = [
        ("term", run_term),
        ("to_bus", run_to_bus),
        ("fault", run_fault),
        ("kill", run_kill),
        ("mode_single", |e, t, c| run_mode(e, t, c, "single")),
        ("mode_preload", |e, t, c| run_mode(e, t, c, "preload")),
    ];
    if let Some(bad) = only.iter().find(|o| !runs.iter().any(|(n, _)| n == o)) {
        let names: Vec<&str> = runs.iter().map(|(n, _)| *n).collect();
        c.check("runs", || Err(format!("unknown run {bad:?}; the runs are {}", names.join(", "))));
        return c;
    }
    for (name, f) in runs {
        if only.is_empty() || only.iter().any(|o| o == name) {
            let t0 = Instant::now();
            f(env, &text, &mut c);
            c.unblock();
            eprintln!("vcan: run {name} took {:.1} s", t0.elapsed().as_secs_f64());
        }
    }
    c
}

/// One run's processes and files.
struct Run {
    dir: PathBuf,
    cfg: Config,
    cfg_path: PathBuf,
    ids: AxisIds,
    iface: String,
    bin_dir: PathBuf,
    socket: PathBuf,
    record: PathBuf,
    candump_log: PathBuf,
    candump: Option<Child>,
    sim: Option<Child>,
    daemon: Option<Child>,
}

fn spawn(cmd: &mut Command, log: &Path) -> Result<Child, String> {
    let out = File::create(log).map_err(|e| format!("{}: {e}", log.display()))?;
    let err = out.try_clone().map_err(|e| e.to_string())?;
    cmd.stdin(Stdio::null()).stdout(out).stderr(err).spawn().map_err(|e| format!("cannot start {cmd:?}: {e}"))
}

fn signal(child: &Child, sig: Signal) -> Result<(), String> {
    let pid = i32::try_from(child.id()).map_err(|_| "pid out of range".to_string())?;
    kill(Pid::from_raw(pid), sig).map_err(|e| format!("kill {sig}: {e}"))
}

fn wait_exit(child: &mut Child, timeout: Duration) -> Result<ExitStatus, String> {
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
const CONTROL_PRIORITY: u32 = 50;
const SIM_PRIORITY: u32 = 40;

fn realtime_priority(tid: u32, prio: u32) -> Result<(), String> {
    let st = Command::new("chrt")
        .args(["-f", "-p", &prio.to_string(), &tid.to_string()])
        .stdout(Stdio::null())
        .status()
        .map_err(|e| format!("cannot run chrt: {e}"))?;
    if st.success() { Ok(()) } else { Err(format!("chrt -f -p {prio} {tid}: {st}")) }
}

/// The thread of `pid` named `name` (its tid), once it exists.
fn wait_thread(pid: u32, name: &str) -> Result<u32, String> {
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_secs(2) {
        if let Ok(tasks) = std::fs::read_dir(format!("/proc/{pid}/task")) {
            for t in tasks.flatten() {
                let comm = std::fs::read_to_string(t.path().join("comm")).unwrap_or_default();
                if comm.trim() == name
                    && let Some(tid) = t.file_name().to_str().and_then(|s| s.parse().ok())
                {
                    return Ok(tid);
                }
            }
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    Err(format!("tandemd has no {name} thread after 2 s"))
}

fn realtime_ns() -> u64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| u64::try_from(d.as_nanos()).unwrap_or(u64::MAX))
}

fn tail(path: &Path, lines: usize) -> String {
    let text = std::fs::read_to_string(path).unwrap_or_default();
    let v: Vec<&str> = text.lines().collect();
    v[v.len().saturating_sub(lines)..].join(" | ")
}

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
            ids: AxisIds::from_config(&cfg),
            cfg,
            cfg_path,
            iface,
            bin_dir: env.bin_dir.clone(),
            socket,
            record: dir.join("recording.mcap"),
            candump_log: dir.join("candump.log"),
            dir,
            candump: None,
            sim: None,
            daemon: None,
        };
        // Every frame, and every error class (`#FFFFFFFF`), with kernel timestamps.
        let mut cd = Command::new("candump");
        // A 32 MiB receive buffer: on the VM's one slow CPU candump runs behind the real-time
        // processes and catches up later; -d reports any frame it lost anyway.
        cd.args(["-L", "-d", "-r", "33554432"]).arg(format!("{},0:0,#FFFFFFFF", run.iface));
        let log = File::create(&run.candump_log).map_err(|e| e.to_string())?;
        let err = File::create(run.dir.join("candump.err")).map_err(|e| e.to_string())?;
        run.candump = Some(
            cd.stdin(Stdio::null())
                .stdout(log)
                .stderr(err)
                .spawn()
                .map_err(|e| format!("cannot start candump: {e}"))?,
        );
        std::thread::sleep(Duration::from_millis(300));
        let mut sim = Command::new(run.bin("tandem-sim"));
        sim.arg("--iface").arg(&run.iface).arg("--config").arg(&run.cfg_path);
        let sim = spawn(&mut sim, &run.dir.join("tandem-sim.log"))?;
        realtime_priority(sim.id(), SIM_PRIORITY)?;
        run.sim = Some(sim);
        std::thread::sleep(Duration::from_millis(300));
        let mut d = Command::new(run.bin("tandemd"));
        d.env("NO_COLOR", "1").arg("--config").arg(&run.cfg_path).arg("--record").arg(&run.record);
        let daemon = spawn(&mut d, &run.dir.join("tandemd.log"))?;
        let pid = daemon.id();
        run.daemon = Some(daemon);
        let tid = wait_thread(pid, "tandem-control")?;
        realtime_priority(tid, CONTROL_PRIORITY)?;
        Ok(run)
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

    fn cansend(&self, frame: &str) -> Result<(), String> {
        let st = Command::new("cansend")
            .arg(&self.iface)
            .arg(frame)
            .status()
            .map_err(|e| format!("cannot run cansend: {e}"))?;
        if st.success() { Ok(()) } else { Err(format!("cansend {frame}: {st}")) }
    }

    /// Signal tandemd and wait for it to exit.
    fn stop_daemon(&mut self, sig: Signal) -> Result<ExitStatus, String> {
        let d = self.daemon.as_mut().ok_or("tandemd is not running")?;
        signal(d, sig)?;
        let r = wait_exit(d, Duration::from_secs(15));
        self.daemon = None;
        r
    }

    /// Stops tandem-sim and candump (after the last frames have been written) and reads the log.
    fn finish_wire(&mut self) -> Result<Vec<WireFrame>, String> {
        std::thread::sleep(Duration::from_millis(100));
        if let Some(mut s) = self.sim.take() {
            let _ = signal(&s, Signal::SIGTERM);
            let _ = wait_exit(&mut s, Duration::from_secs(5));
        }
        std::thread::sleep(Duration::from_millis(100));
        if let Some(mut c) = self.candump.take() {
            let _ = signal(&c, Signal::SIGTERM);
            wait_exit(&mut c, Duration::from_secs(5)).map_err(|e| format!("candump {e}"))?;
        }
        let text = std::fs::read_to_string(&self.candump_log).map_err(|e| e.to_string())?;
        let wire = candump::parse(&text)?;
        if wire.is_empty() {
            return Err(format!("candump logged nothing: {}", tail(&self.dir.join("candump.err"), 3)));
        }
        Ok(wire)
    }

    /// After a failure: the daemon's and the emulator's last log lines and the bus timing.
    fn dump(&mut self) {
        if let Some(mut d) = self.daemon.take() {
            let _ = signal(&d, Signal::SIGTERM);
            let _ = wait_exit(&mut d, Duration::from_secs(10));
        }
        for log in ["tandemd.log", "tandem-sim.log"] {
            for line in tail(&self.dir.join(log), 8).split(" | ") {
                println!("vcan-log: {log}: {line}");
            }
        }
        if let Ok(w) = self.finish_wire() {
            println!("vcan-log: {}", sync_latency(&self.ids, &w));
        }
    }

    fn cross_check(&self, wire: &[WireFrame], rec: &Recording, ending: Ending) -> Result<String, String> {
        let r = compare::compare(&self.ids, wire, &rec.frames, ending);
        if r.ok() { Ok(r.line()) } else { Err(format!("{}; {}", r.line(), r.problems.join("; "))) }
    }
}

impl Drop for Run {
    fn drop(&mut self) {
        for c in [self.daemon.as_mut(), self.sim.as_mut(), self.candump.as_mut()].into_iter().flatten() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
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
    if !c.essential("term/bringup", || run.bring_up()) {
        run.dump();
    }
    // Frames for nodes the axis does not have, and an error frame of the controller class with
    // RX warning (a bus-off class frame would stop the axis, as it should).
    let injected = ["185#0102030405060708", "7FF#AA55", "20000004#0004000000000000"];
    c.essential("term/inject", || {
        for f in injected {
            run.cansend(f)?;
        }
        Ok(format!("cansend {}", injected.join(", ")))
    });
    c.check("term/move_30deg", || run.move_to(30.0, VM_BIAS_TOL, 10));
    c.check("term/move_12.5deg", || run.move_to(12.5, VM_BIAS_TOL, 10));
    c.essential("term/sigterm", || {
        let st = run.stop_daemon(Signal::SIGTERM)?;
        if st.success() {
            Ok(format!("tandemd exit 0; {}", tail(&run.dir.join("tandemd.log"), 1)))
        } else {
            Err(format!("tandemd {st}: {}", tail(&run.dir.join("tandemd.log"), 3)))
        }
    });
    let mut wire = Vec::new();
    let mut rec = Recording::default();
    c.essential("term/recording_finished", || {
        wire = run.finish_wire()?;
        rec = read_recording(&run.record)?;
        if !rec.events.iter().any(|e| e["kind"] == "drives_disabled") {
            return Err("no drives_disabled event".into());
        }
        Ok(format!("{} frames, {} cycles, {} events", rec.frames.len(), rec.cycles.len(), rec.events.len()))
    });
    c.check("term/drives_disabled", || drives_disabled(&run.cfg, &wire, &rec));
    c.check("term/crosscheck", || run.cross_check(&wire, &rec, Ending::Finished));
    c.check("term/kernel_filters", || {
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
    c.check("term/error_frames", || {
        let is_err = |f: &tandem_drivers::Frame| f.is_error();
        let on_wire = wire.iter().filter(|w| is_err(&w.frame)).count();
        let recorded: Vec<_> = rec.frames.iter().filter(|f| is_err(&f.frame)).collect();
        if on_wire != 1 || recorded.len() != 1 || recorded[0].direction != Direction::Rx {
            return Err(format!("{on_wire} error frames on the wire, {} in the recording", recorded.len()));
        }
        Ok(format!(
            "the injected {} reached the daemon's socket (error mask) and was recorded as rx; \
             vcan cannot raise error frames or bus-off by itself",
            show(&recorded[0].frame)
        ))
    });
    c.check("term/rx_timestamps", || {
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
    let log = dir.join("candump.log");
    let mut played = String::new();
    c.essential("to_bus/play", || {
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).map_err(|e| e.to_string())?;
        let out = File::create(&log).map_err(|e| e.to_string())?;
        let mut cd = Command::new("candump")
            .args(["-L", "-d", "-r", "33554432", iface])
            .stdin(Stdio::null())
            .stdout(out)
            .stderr(Stdio::null())
            .spawn()
            .map_err(|e| format!("cannot start candump: {e}"))?;
        std::thread::sleep(Duration::from_millis(300));
        // At the daemon's priority, as a bench would play a log back.
        let r = Command::new("chrt")
            .args(["-f", &CONTROL_PRIORITY.to_string()])
            .arg(env.bin_dir.join("tandem-replay"))
            .arg(&record)
            .args(["--quiet", "--to-bus", iface])
            .stdin(Stdio::null())
            .output()
            .map_err(|e| format!("cannot run tandem-replay: {e}"));
        std::thread::sleep(Duration::from_millis(200));
        let _ = signal(&cd, Signal::SIGTERM);
        let _ = wait_exit(&mut cd, Duration::from_secs(5));
        let r = r?;
        played = String::from_utf8_lossy(&r.stderr).trim().to_string();
        if !r.status.success() {
            return Err(format!("tandem-replay {}: {played}", r.status));
        }
        Ok(played.clone())
    });
    c.check("to_bus/wire", || {
        let wire = candump::parse(&std::fs::read_to_string(&log).map_err(|e| e.to_string())?)?;
        let want: Vec<_> = rec.frames.iter().filter(|f| !f.frame.is_error()).collect();
        if wire.len() != want.len() {
            return Err(format!("{} frames on the wire, {} recorded", wire.len(), want.len()));
        }
        if let Some(i) = (0..want.len()).find(|&i| wire[i].frame != want[i].frame) {
            return Err(format!("frame {i}: {} on the wire, {} recorded", show(&wire[i].frame), show(&want[i].frame)));
        }
        let (w0, r0) = (wire[0].t_ns, want[0].t_ns);
        let mut err: Vec<u64> = wire
            .iter()
            .zip(&want)
            .map(|(w, r)| (w.t_ns.saturating_sub(w0) as i64 - r.t_ns.saturating_sub(r0) as i64).unsigned_abs())
            .collect();
        let span_wire = wire[wire.len() - 1].t_ns.saturating_sub(w0) as f64;
        let span_rec = want[want.len() - 1].t_ns.saturating_sub(r0) as f64;
        err.sort_unstable();
        let q = |p: f64| err[((err.len() - 1) as f64 * p).round() as usize];
        let line = format!(
            "{} frames, same ids and data in the same order; offset error p50 {} us, p99 {} us, max {} us; \
             span {:.3} s on the wire for {:.3} s recorded",
            wire.len(),
            q(0.5) / 1000,
            q(0.99) / 1000,
            q(1.0) / 1000,
            span_wire * 1e-9,
            span_rec * 1e-9
        );
        let span_ok = span_rec > 0.0 && (span_wire / span_rec - 1.0).abs() <= TO_BUS_SPAN_TOLERANCE;
        if q(0.5) > TO_BUS_MEDIAN_LIMIT_NS || !span_ok {
            return Err(format!("timing not kept: {line}"));
        }
        Ok(line)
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
    c.essential("fault/bringup", || run.bring_up());
    c.essential("fault/stop_all", || {
        // tandem-sim has no run-time fault injection yet: kill it, the drives go silent.
        let mut sim = run.sim.take().ok_or("tandem-sim is not running")?;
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
    c.essential("fault/sigterm", || {
        let st = run.stop_daemon(Signal::SIGTERM)?;
        if st.success() { Ok("tandemd exit 0".into()) } else { Err(format!("tandemd {st}")) }
    });
    let mut wire = Vec::new();
    let mut rec = Recording::default();
    c.essential("fault/recording_finished", || {
        wire = run.finish_wire()?;
        rec = read_recording(&run.record)?;
        Ok(format!("{} frames, {} cycles, {} events", rec.frames.len(), rec.cycles.len(), rec.events.len()))
    });
    c.check("fault/torque_off_after_fault", || {
        let t_fault = rec
            .events
            .iter()
            .find(|e| e["kind"] == "fault")
            .and_then(|e| e["t_ns"].as_u64())
            .ok_or("no fault event in the recording")?;
        let nodes = drive_nodes(&run.cfg);
        let after: Vec<_> = rec
            .frames
            .iter()
            .filter(|f| f.direction == Direction::Tx && f.t_ns > t_fault)
            .filter(|f| nodes.iter().any(|&n| f.frame.raw_id() == 0x200 + n))
            .collect();
        let cw_off = Controlword::DISABLE_VOLTAGE.0.to_le_bytes();
        let bad = after.iter().filter(|f| f.frame.payload() != [cw_off[0], cw_off[1], 0, 0]).count();
        if after.is_empty() || bad > 0 {
            return Err(format!(
                "{bad} of {} RPDOs after the fault are not Disable voltage with 0 torque",
                after.len()
            ));
        }
        Ok(format!("all {} RPDOs after the fault: Disable voltage, torque 0", after.len()))
    });
    c.check("fault/crosscheck", || run.cross_check(&wire, &rec, Ending::Finished));
}

/// Reads one object from a drive by expedited SDO upload on our own socket.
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
    c.essential("kill/bringup", || run.bring_up());
    // Long enough for several recording chunks to close before the kill.
    c.check("kill/move_30deg", || run.move_to(30.0, VM_BIAS_TOL, 10));
    c.essential("kill/sigkill", || {
        let st = run.stop_daemon(Signal::SIGKILL)?;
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
    let mut wire = Vec::new();
    c.essential("kill/wire", || {
        let all = run.finish_wire()?;
        // The probe's own SDO frames are not the daemon's.
        wire = all.into_iter().filter(|w| w.t_ns < probe_start_ns).collect();
        Ok(format!("{} frames before the SDO probe", wire.len()))
    });
    c.check("kill/emcy_heartbeat_timeout", || {
        let timeout_ms = u64::from(run.cfg.supervision.drive_heartbeat_timeout_ms);
        let hb_id = 0x700 + u32::from(run.cfg.daemon.node_id);
        let last_daemon = wire.iter().rposition(|w| run.ids.is_tx(&w.frame)).ok_or("no daemon frame on the wire")?;
        let t_last = wire[last_daemon].t_ns;
        let t_hb = last_on_wire(&wire[..=last_daemon], hb_id).ok_or("no daemon heartbeat on the wire")?.t_ns;
        let mut out = Vec::new();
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
    c.check("kill/crosscheck", || {
        let (rec, stop) = recording::read_truncated(&run.record).map_err(|e| e.to_string())?;
        let line = run.cross_check(&wire, &rec, Ending::Killed)?;
        let why = stop.map_or("whole".to_string(), |e| format!("cut: {e}"));
        Ok(format!("{line}; recording {why}"))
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
    c.essential(&format!("{name}/bringup"), || {
        let s = run.bring_up()?;
        let st = run.status()?;
        if st["mode"] != mode {
            return Err(format!("status mode is {}", st["mode"]));
        }
        Ok(s)
    });
    c.check(&format!("{name}/move_30deg"), || run.move_to(30.0, tol, 10));
    c.essential(&format!("{name}/sigterm"), || {
        let st = run.stop_daemon(Signal::SIGTERM)?;
        if st.success() { Ok("tandemd exit 0".into()) } else { Err(format!("tandemd {st}")) }
    });
    c.check(&format!("{name}/crosscheck"), || {
        let wire = run.finish_wire()?;
        let rec = read_recording(&run.record)?;
        run.cross_check(&wire, &rec, Ending::Finished)
    });
}
