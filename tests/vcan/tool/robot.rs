//! The `robot` run: tandemd with a robot config of two axes on two SocketCAN interfaces,
//! `vcan0` and `vcan1` (one bus thread each), a `tandem-sim` and a `candump` on each, driven with
//! `tandemctl`: every axis enabled, a coordinated move, a move of one axis, `stop` of every axis,
//! SIGTERM. Then, on each interface, the recording's frames of that bus against candump's
//! capture (0 missing, 0 extra), and every drive's last RPDO Disable voltage with zero torque.
//!
//! The axes are tests/vcan/vcan0.toml's axis, one on each interface (the same node ids: node
//! ids are unique per bus).

use std::path::PathBuf;
use std::process::{Child, Command};
use std::time::{Duration, Instant};

use nix::sys::signal::Signal;
use serde_json::Value;
use tandem_daemon::config::RobotConfig;
use tandem_daemon::recording;
use tandem_daemon::replay::robot_file;

use crate::analysis;
use crate::candump::WireFrame;
use crate::capture::Capture;
use crate::compare::{AxisIds, Ending};
use crate::scenarios::{
    CONTROL_PRIORITY, Checks, Env, SIM_PRIORITY, TIMING_FAULTS, cross_check, mono_minus_real, realtime_priority,
    signal, spawn, start_capture, wait_exit,
};

/// The interfaces of the run (tests/vcan/init makes both).
const IFACES: [&str; 2] = ["vcan0", "vcan1"];
const AXES: [&str; 2] = ["left", "right"];

/// vcan0.toml as a robot: its `[daemon]`, `[supervision]` and `[realtime]` shared, its axis
/// (with its `[control]` and `[plant]`) once on each interface.
fn robot_text(vcan0: &str) -> Result<String, String> {
    let t: toml::Table = vcan0.parse().map_err(|e| format!("vcan0.toml: {e}"))?;
    let get = |k: &str| t.get(k).cloned().ok_or_else(|| format!("vcan0.toml has no [{k}]"));
    let mut out = toml::Table::new();
    for k in ["daemon", "supervision", "realtime"] {
        out.insert(k.into(), get(k)?);
    }
    // vcan0.toml's period (2 ms) and gains as they are: the gains are for that period, and at
    // 4 ms the same gains ran the left axis away (overspeed in the coordinated move, with the VM
    // keeping the period: wake-up p99 0.16 ms). A VM too loaded for two axes at 2 ms is judged
    // as the one-axis runs judge theirs (not judged where it did not keep the period).
    let bitrate = get("bus")?.get("bitrate").cloned().unwrap_or(toml::Value::Integer(1_000_000));
    let mut buses = Vec::new();
    let mut axes = Vec::new();
    for (iface, name) in IFACES.iter().zip(AXES) {
        let mut b = toml::Table::new();
        b.insert("name".into(), toml::Value::String((*iface).into()));
        b.insert("interface".into(), toml::Value::String((*iface).into()));
        b.insert("bitrate".into(), bitrate.clone());
        buses.push(toml::Value::Table(b));
        let toml::Value::Table(mut a) = get("axis")? else { return Err("[axis] is not a table".into()) };
        a.insert("name".into(), toml::Value::String(name.into()));
        a.insert("bus".into(), toml::Value::String((*iface).into()));
        a.insert("control".into(), get("control")?);
        a.insert("plant".into(), get("plant")?);
        axes.push(toml::Value::Table(a));
    }
    out.insert("buses".into(), toml::Value::Array(buses));
    out.insert("axes".into(), toml::Value::Array(axes));
    toml::to_string(&out).map_err(|e| e.to_string())
}

/// One interface's drained capture, or why there is none.
type Captured = Result<Vec<WireFrame>, String>;

struct Robot {
    dir: PathBuf,
    bin_dir: PathBuf,
    robot: RobotConfig,
    socket: PathBuf,
    record: PathBuf,
    captures: Vec<Option<Capture>>,
    sims: Vec<Child>,
    daemon: Option<Child>,
    /// CLOCK_MONOTONIC minus CLOCK_REALTIME (the recording's clock minus candump's).
    mono_minus_real_ns: i64,
}

impl Robot {
    fn start(env: &Env, vcan0: &str) -> Result<Robot, String> {
        let dir = env.work.join("robot");
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).map_err(|e| format!("{}: {e}", dir.display()))?;
        let text = robot_text(vcan0)?;
        let cfg_path = dir.join("robot.toml");
        std::fs::write(&cfg_path, &text).map_err(|e| e.to_string())?;
        let robot = RobotConfig::from_path(&cfg_path).map_err(|e| e.0)?;
        let socket = robot.daemon().socket_path.clone();
        if let Some(parent) = socket.parent() {
            std::fs::create_dir_all(parent).map_err(|e| e.to_string())?;
        }
        let _ = std::fs::remove_file(&socket);
        let mut run = Robot {
            record: dir.join("recording.mcap"),
            dir,
            bin_dir: env.bin_dir.clone(),
            robot,
            socket,
            captures: Vec::new(),
            sims: Vec::new(),
            daemon: None,
            mono_minus_real_ns: mono_minus_real(),
        };
        for iface in IFACES {
            let log = run.dir.join(format!("candump-{iface}.log"));
            let err = run.dir.join(format!("candump-{iface}.err"));
            run.captures.push(Some(start_capture(iface, ",0:0,#FFFFFFFF", &log, &err)?));
        }
        std::thread::sleep(Duration::from_millis(300));
        // Each axis's plant on its interface: its one-axis config (its [bus] and [plant]).
        for (a, iface) in run.robot.axes.iter().zip(IFACES) {
            let path = run.dir.join(format!("axis-{}.toml", a.name));
            std::fs::write(&path, &a.config.text).map_err(|e| e.to_string())?;
            let mut sim = Command::new(run.bin_dir.join("tandem-sim"));
            sim.arg("--iface").arg(iface).arg("--config").arg(&path);
            let sim = spawn(&mut sim, &run.dir.join(format!("tandem-sim-{iface}.log")))?;
            realtime_priority(sim.id(), SIM_PRIORITY)?;
            run.sims.push(sim);
        }
        std::thread::sleep(Duration::from_millis(300));
        let mut d = Command::new(run.bin_dir.join("tandemd"));
        d.env("NO_COLOR", "1").arg("--config").arg(&cfg_path).arg("--record").arg(&run.record);
        run.daemon = Some(spawn(&mut d, &run.dir.join("tandemd.log"))?);
        Ok(run)
    }

    fn ctl(&self, args: &[&str]) -> Result<(i32, String, String), String> {
        let out = Command::new(self.bin_dir.join("tandemctl"))
            .arg("--socket")
            .arg(&self.socket)
            .args(args)
            .output()
            .map_err(|e| format!("cannot run tandemctl: {e}"))?;
        let text = |b: &[u8]| String::from_utf8_lossy(b).trim().to_string();
        Ok((out.status.code().unwrap_or(-1), text(&out.stdout), text(&out.stderr)))
    }

    /// Every axis's status.
    fn statuses(&self) -> Result<Vec<Value>, String> {
        let (code, out, err) = self.ctl(&["--json", "status"])?;
        if code != 0 {
            return Err(err);
        }
        match serde_json::from_str::<Value>(&out).map_err(|e| format!("{e}: {out}"))? {
            Value::Array(a) => Ok(a),
            // A daemon running one axis answers with its status alone.
            one @ Value::Object(_) => Ok(vec![one]),
            other => Err(format!("not a status: {other}")),
        }
    }

    /// Both axes enabled, with each bus thread at SCHED_FIFO.
    fn bring_up(&mut self) -> Result<String, String> {
        let t0 = Instant::now();
        loop {
            if let Some(d) = self.daemon.as_mut()
                && let Ok(Some(s)) = d.try_wait()
            {
                return Err(format!(
                    "tandemd exited ({s}): {}",
                    crate::scenarios::tail(&self.dir.join("tandemd.log"), 6)
                ));
            }
            if let Ok(all) = self.statuses()
                && all.len() == AXES.len()
                && all.iter().all(|s| s["axis_state"] == "enabled")
            {
                break;
            }
            if t0.elapsed() > Duration::from_secs(60) {
                return Err(format!("not every axis enabled after 60 s: {:?}", self.statuses()));
            }
            std::thread::sleep(Duration::from_millis(100));
        }
        // The bus threads at the control priority, as the config asks.
        let pid = self.daemon.as_ref().map_or(0, Child::id);
        let mut threads = Vec::new();
        for iface in IFACES {
            let want = format!("tandem-bus-{iface}");
            let task = std::fs::read_dir(format!("/proc/{pid}/task")).map_err(|e| e.to_string())?;
            let tid = task
                .filter_map(Result::ok)
                .find(|t| {
                    std::fs::read_to_string(t.path().join("comm"))
                        .is_ok_and(|c| c.trim() == &want[..want.len().min(15)])
                })
                .and_then(|t| t.file_name().to_str().and_then(|s| s.parse::<u32>().ok()))
                .ok_or_else(|| format!("no thread {want} in tandemd"))?;
            realtime_priority(tid, CONTROL_PRIORITY)?;
            threads.push(format!("{want} (tid {tid})"));
        }
        Ok(format!("both axes enabled in {:.1} s; {}", t0.elapsed().as_secs_f64(), threads.join(", ")))
    }

    /// SIGTERM, then every process ended and both captures drained.
    fn finish(&mut self) -> (Result<String, String>, Vec<Captured>) {
        let stopped = match self.daemon.as_mut() {
            Some(d) => match d.try_wait() {
                // It ended by itself: a bring-up that failed (judged as such).
                Ok(Some(s)) => Err(format!("tandemd had exited by itself ({s}) before SIGTERM")),
                _ => signal(d, Signal::SIGTERM).and_then(|()| wait_exit(d, Duration::from_secs(60))).and_then(|s| {
                    if s.success() {
                        Ok(format!("tandemd exited {s} on SIGTERM"))
                    } else {
                        Err(format!("tandemd exited {s}"))
                    }
                }),
            },
            None => Err("tandemd was not started".into()),
        };
        std::thread::sleep(Duration::from_millis(100));
        for s in &mut self.sims {
            let _ = signal(s, Signal::SIGTERM);
            let _ = wait_exit(s, Duration::from_secs(5));
        }
        let wires = self
            .captures
            .iter_mut()
            .map(|c| c.take().ok_or_else(|| "candump was not started".to_string()).and_then(Capture::drain))
            .map(|d| d.map(|d| d.wire))
            .collect();
        (stopped, wires)
    }
}

impl Robot {
    /// The processes' last lines and each axis's faults in the recording, for whoever reads the
    /// console (the VM's files are gone).
    fn dump_logs(&self) {
        if let Ok(rec) = recording::read(&self.record)
            && let Some(Ok(file)) = robot_file(&rec)
        {
            for (a, axis) in file.axes.iter().enumerate() {
                let part = file.axis_part(&rec, a);
                for e in part.events.iter().filter(|e| e["kind"] != "identity") {
                    println!("vcan-log: robot: axis {}: event {e}", axis.name);
                }
            }
        }
        for log in
            ["tandemd.log", "tandem-sim-vcan0.log", "tandem-sim-vcan1.log", "candump-vcan0.err", "candump-vcan1.err"]
        {
            for line in crate::scenarios::tail(&self.dir.join(log), 10).split(" | ") {
                println!("vcan-log: robot: {log}: {line}");
            }
        }
    }
}

impl Drop for Robot {
    fn drop(&mut self) {
        let caps = self.captures.iter_mut().flatten().map(|c| &mut c.child);
        for c in self.daemon.iter_mut().chain(self.sims.iter_mut()).chain(caps) {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// Each axis's timing over the run (its part of the recording, as one axis's), and the first
/// fault of the robot's own (not a `robot_stop`) with whether the VM kept the period before it.
fn timing(
    run: &Robot,
    rec: &recording::Recording,
    c: &mut Checks,
    kept: &mut Option<String>,
) -> Option<(String, bool)> {
    let file = robot_file(rec)?.ok()?;
    let mut first: Option<(u64, String, bool)> = None;
    for (a, axis) in file.axes.iter().enumerate() {
        let part = file.axis_part(rec, a);
        let cfg = &run.robot.axes.iter().find(|x| x.name == axis.name)?.config;
        let an = analysis::Run::new(&part, cfg, Some(run.mono_minus_real_ns));
        let whole = an.lateness_between(0, u64::MAX / 2, 0);
        c.info(&format!("robot/timing_{}", axis.name), &format!("whole run: {}", whole.figures()));
        if !whole.kept_period() && kept.is_none() {
            *kept = Some(format!("axis {}'s whole run: {}", axis.name, whole.figures()));
        }
        if let Some(f) = an.faults.iter().find(|f| f.code != "robot_stop")
            && first.as_ref().is_none_or(|(t, _, _)| f.t_ns < *t)
        {
            let limit = u64::from(cfg.supervision.missed_cycles_limit);
            let span = (limit + 2) * an.period_ns;
            let l = an.lateness_between(f.t_ns.saturating_sub(span), f.t_ns, limit * an.period_ns);
            let what = format!(
                "axis {} faulted ({} node {}) at {:.1} ms; in the {} ms before: {}",
                axis.name,
                f.code,
                f.node,
                an.ms(f.t_ns),
                span / 1_000_000,
                l.figures()
            );
            first = Some((f.t_ns, what, TIMING_FAULTS.contains(&f.code.as_str()) && !l.kept_period()));
        }
    }
    first.map(|(_, what, excused)| (what, excused))
}

pub fn run_robot(env: &Env, text: &str, c: &mut Checks) {
    let mut run = match Robot::start(env, text) {
        Ok(r) => r,
        Err(e) => {
            c.essential("robot/start", || Err(e));
            return;
        }
    };
    let up = run.bring_up();
    let mut results: Vec<(&str, Result<String, String>)> = Vec::new();
    if up.is_ok() {
        results.push((
            "robot/status",
            (|| {
                let all = run.statuses()?;
                let names: Vec<&str> = all.iter().map(|s| s["axis"].as_str().unwrap_or("?")).collect();
                if names != AXES {
                    return Err(format!("axes {names:?}"));
                }
                Ok(format!("tandemctl status lists {}", names.join(", ")))
            })(),
        ));
        results.push((
            "robot/move_together",
            (|| {
                let (code, out, err) = run.ctl(&["move", "left=30deg", "right=20deg", "--timeout", "30"])?;
                if code != 0 {
                    return Err(format!("{out} {err}"));
                }
                Ok(out.replace('\n', "; "))
            })(),
        ));
        results.push((
            "robot/move_one",
            (|| {
                let (code, out, err) = run.ctl(&["--axis", "right", "move", "12.5deg", "--timeout", "30"])?;
                let all = run.statuses()?;
                let left = all.first().and_then(|s| s["target_position_rad"].as_f64()).unwrap_or(f64::NAN);
                if code != 0 || (left - 30f64.to_radians()).abs() > 1e-9 {
                    return Err(format!("{out} {err}; left's target {:.4} deg", left.to_degrees()));
                }
                Ok(format!("{out}; left held its target"))
            })(),
        ));
        results.push((
            "robot/stop",
            (|| {
                let (code, out, err) = run.ctl(&["stop"])?;
                if code != 0 {
                    return Err(err);
                }
                Ok(format!("tandemctl stop (no axis): {out}"))
            })(),
        ));
    }
    let (stopped, wires) = run.finish();
    let rec = recording::read(&run.record).map_err(|e| e.to_string());
    // A fault the VM's timing explains (as the one-axis runs judge it): the checks it broke are
    // not judged; the safety checks below are, whatever happened.
    let mut not_kept = None;
    let fault = rec.as_ref().ok().and_then(|r| timing(&run, r, c, &mut not_kept));
    let excuse = fault
        .as_ref()
        .filter(|(_, excused)| *excused)
        .map(|(what, _)| format!("the VM did not keep the period: {what}"));
    // A move that missed without a fault is judged as the one-axis runs judge theirs: not
    // where the VM did not keep the period (here, over the run of either axis).
    let move_excuse = excuse.clone().or_else(|| {
        fault.is_none().then(|| not_kept.map(|w| format!("the VM did not keep the period: {w}"))).flatten()
    });
    let bringup = up.map_err(|e| match &fault {
        Some((what, _)) => format!("{e}; {what}"),
        None => e,
    });
    c.judge("robot/bringup", bringup, excuse.clone());
    for (name, r) in results {
        let r = r.map_err(|e| match &fault {
            Some((what, _)) => format!("{e}; {what}"),
            None => e,
        });
        c.judge(name, r, move_excuse.clone());
    }
    c.judge("robot/sigterm", stopped, excuse.clone());
    let file = rec
        .as_ref()
        .map_err(String::clone)
        .and_then(|r| robot_file(r).ok_or_else(|| "the recording is not a robot's".to_string()).and_then(|f| f));
    for (b, iface) in IFACES.iter().enumerate() {
        let name = format!("robot/crosscheck_{iface}");
        c.check(&name, || {
            let rec = rec.as_ref().map_err(String::clone)?;
            let file = file.as_ref().map_err(String::clone)?;
            let wire = wires.get(b).ok_or("no capture")?.as_ref().map_err(String::clone)?;
            let bus = file.buses.iter().position(|x| x.iface() == *iface).ok_or_else(|| format!("no bus {iface}"))?;
            let part = file.bus_part(rec, bus);
            let axis = run.robot.axes.iter().find(|a| run.robot.buses[a.bus].name == *iface).ok_or("no axis")?;
            let ids = AxisIds::from_config(&axis.config);
            cross_check(&format!("robot/{iface}"), &ids, wire, &part, Ending::Finished)
        });
        let name = format!("robot/drives_disabled_{iface}");
        c.check(&name, || {
            let wire = wires.get(b).ok_or("no capture")?.as_ref().map_err(String::clone)?;
            let axis = run.robot.axes.iter().find(|a| run.robot.buses[a.bus].name == *iface).ok_or("no axis")?;
            let mut out = Vec::new();
            for d in &axis.config.axis.drives {
                let id = 0x200 + u32::from(d.node_id);
                let last =
                    wire.iter().rev().find(|w| w.frame.raw_id() == id).ok_or_else(|| format!("no RPDO 0x{id:03X}"))?;
                if last.frame.payload() != [0, 0, 0, 0] {
                    return Err(format!("node {}: last RPDO {:02X?}", d.node_id, last.frame.payload()));
                }
                out.push(format!("node {}: last RPDO controlword 0, torque 0", d.node_id));
            }
            Ok(out.join("; "))
        });
    }
    if c.failed > 0 {
        run.dump_logs();
    }
}
