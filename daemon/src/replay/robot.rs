//! Robot recordings (several axes on several buses, one file; docs/recording.md, "Robot
//! recordings"): their layout read back from the metadata ([`RobotFile`]), a one-axis view of
//! each axis and each bus for the summary ([`RobotFile::axis_part`], [`RobotFile::bus_part`]),
//! [`verify_robot`] and the candump export naming each frame's interface
//! ([`export_robot_candump`]).
//!
//! Verify re-runs every bus's group (`cycle::group`) through the same runners on
//! [`ReplayBus`]es, one thread for all of them in lockstep: each period the bus whose clock is
//! behind runs first, ties in bus order (as a stepped robot test steps them), and every group
//! shares one `RobotStops`, so a robot stop another bus caused replays too. Each stream (a
//! bus's frames; an axis's cycles, events, commands, refused sends) is compared message by
//! message with the file's: the recorder drains the sinks in its own order, so only the order
//! within a stream is the run's.

use std::collections::BTreeMap;
use std::io::{self, Write};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use tandem_drivers::Frame;
use tandem_drivers::cia301::{self, CobKind};

use super::bus::{ReplayBus, ReplayClock};
use super::summary::cut_short;
use super::verify::{
    Divergence, Exactness, ReplayError, VerifyReport, decode_send_error, first_difference, is_recorder_event,
    normalized, plan,
};
use crate::config::{Config, RobotPolicy};
use crate::cycle::group::{BusGroup, RobotStops};
use crate::cycle::runner::{NoSim, Runner};
use crate::recording::encode::Encoder;
use crate::recording::reader::decode_frame;
use crate::recording::schema::{ChannelIndex, bus_frames_topic, robot_keys, robot_topic};
use crate::recording::{
    self, RawMessage, RecordedFrame, Recording, TOPIC_COMMANDS, TOPIC_CYCLE, TOPIC_EVENTS, TOPIC_FRAMES,
    TOPIC_SEND_ERRORS,
};
use crate::telemetry::{Command, Direction, Record, SendError};

/// One bus of a robot recording.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RobotBus {
    pub name: String,
    /// Its SocketCAN interface; `None` for the embedded emulator.
    pub interface: Option<String>,
}

impl RobotBus {
    /// The interface a candump line names: the SocketCAN one, or the bus's name.
    pub fn iface(&self) -> &str {
        self.interface.as_deref().unwrap_or(&self.name)
    }
}

/// One axis of a robot recording.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RobotAxis {
    pub name: String,
    /// Index of its bus in [`RobotFile::buses`].
    pub bus: usize,
    /// Its one-axis config, as it ran.
    pub config_toml: String,
}

/// A robot recording's layout, from its `tandem` metadata.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RobotFile {
    pub buses: Vec<RobotBus>,
    pub axes: Vec<RobotAxis>,
    /// `[robot] on_fault`: `stop_all` or `own_axis`.
    pub on_fault: String,
}

/// The robot layout of `rec`: `None` for a one-axis recording, an error for a robot one whose
/// metadata is incomplete.
pub fn robot_file(rec: &Recording) -> Option<Result<RobotFile, String>> {
    let m = &rec.metadata;
    if m.get(robot_keys::LAYOUT).map(String::as_str) != Some("robot") {
        return None;
    }
    Some((|| {
        let list = |k: &str| -> Vec<String> {
            m.get(k).map(|v| v.split(',').filter(|s| !s.is_empty()).map(str::to_owned).collect()).unwrap_or_default()
        };
        let buses: Vec<RobotBus> = list(robot_keys::BUSES)
            .into_iter()
            .map(|name| RobotBus { interface: m.get(&robot_keys::bus_interface(&name)).cloned(), name })
            .collect();
        let mut axes = Vec::new();
        for name in list(robot_keys::AXES) {
            let bus_name = m
                .get(&robot_keys::axis_bus(&name))
                .ok_or_else(|| format!("axis {name}: no {}", robot_keys::axis_bus(&name)))?;
            let bus = buses
                .iter()
                .position(|b| &b.name == bus_name)
                .ok_or_else(|| format!("axis {name}: its bus {bus_name} is not among the buses"))?;
            let config_toml = m
                .get(&robot_keys::axis_config(&name))
                .ok_or_else(|| format!("axis {name}: no {}", robot_keys::axis_config(&name)))?
                .clone();
            axes.push(RobotAxis { name, bus, config_toml });
        }
        if axes.is_empty() {
            return Err("a robot recording without axes".to_string());
        }
        let on_fault = m.get(robot_keys::ON_FAULT).cloned().unwrap_or_else(|| "stop_all".into());
        Ok(RobotFile { buses, axes, on_fault })
    })())
}

/// The node a frame is from or for (`None`: SYNC, NMT, error and other frames).
fn node_of(f: &Frame) -> Option<u8> {
    if f.is_error() {
        return None;
    }
    match cia301::classify(f.standard_id()?) {
        CobKind::Tpdo { node, .. }
        | CobKind::Rpdo { node, .. }
        | CobKind::Emcy(node)
        | CobKind::SdoTx(node)
        | CobKind::SdoRx(node)
        | CobKind::Heartbeat(node) => Some(node),
        _ => None,
    }
}

impl RobotFile {
    /// Axes on bus `b`, in config order.
    pub fn axes_on(&self, b: usize) -> impl Iterator<Item = usize> + '_ {
        self.axes.iter().enumerate().filter(move |(_, a)| a.bus == b).map(|(i, _)| i)
    }

    /// The one-axis kind a topic of this file is, and whose it is (`Ok(bus)` / `Err(axis)`).
    fn owner_of(&self, topic: &str) -> Option<(ChannelIndex, Result<usize, usize>)> {
        if let Some(b) = self.buses.iter().position(|b| bus_frames_topic(&b.name) == topic) {
            return Some((ChannelIndex::Frames, Ok(b)));
        }
        for (a, axis) in self.axes.iter().enumerate() {
            for kind in [ChannelIndex::Cycle, ChannelIndex::Events, ChannelIndex::Commands, ChannelIndex::SendErrors] {
                if robot_topic(&axis.name, kind.one_axis_topic()) == topic {
                    return Some((kind, Err(a)));
                }
            }
        }
        None
    }

    /// A one-axis view of bus `b`: its frames on `/can/frames`, the config of its first axis
    /// (for the bit rate and period), the file's counts.
    pub fn bus_part(&self, rec: &Recording, b: usize) -> Recording {
        let topic = bus_frames_topic(&self.buses[b].name);
        let first = self.axes_on(b).next().unwrap_or(0);
        self.part(rec, |m| (m.topic == topic).then_some(TOPIC_FRAMES), first, None)
    }

    /// A one-axis view of axis `a`: its cycles, events, commands and refused sends on the
    /// one-axis topics, the frames of its bus from and to its own devices, its config and its
    /// devices.
    pub fn axis_part(&self, rec: &Recording, a: usize) -> Recording {
        let axis = &self.axes[a];
        let nodes: Vec<u8> =
            Config::from_toml("recording", &axis.config_toml).map(|c| c.axis_nodes()).unwrap_or_default();
        let frames = bus_frames_topic(&self.buses[axis.bus].name);
        let own: Vec<(String, &'static str)> =
            [ChannelIndex::Cycle, ChannelIndex::Events, ChannelIndex::Commands, ChannelIndex::SendErrors]
                .into_iter()
                .map(|k| (robot_topic(&axis.name, k.one_axis_topic()), k.one_axis_topic()))
                .collect();
        self.part(
            rec,
            |m| {
                if m.topic == frames {
                    let mine =
                        decode_frame(&m.data).ok().and_then(|f| node_of(&f.frame)).is_some_and(|n| nodes.contains(&n));
                    return mine.then_some(TOPIC_FRAMES);
                }
                own.iter().find(|(t, _)| *t == m.topic).map(|(_, k)| *k)
            },
            a,
            Some(&axis.name),
        )
    }

    fn part(
        &self,
        rec: &Recording,
        keep: impl Fn(&RawMessage) -> Option<&'static str>,
        config_axis: usize,
        devices_of: Option<&str>,
    ) -> Recording {
        let mut out = Recording { stats: rec.stats.clone(), ..Recording::default() };
        out.metadata = rec.metadata.clone();
        if let Some(axis) = self.axes.get(config_axis) {
            out.metadata.insert("config_toml".into(), axis.config_toml.clone());
        }
        for m in &rec.messages {
            let Some(topic) = keep(m) else { continue };
            match topic {
                TOPIC_FRAMES => match decode_frame(&m.data) {
                    Ok(f) => out.frames.push(f),
                    Err(_) => continue,
                },
                TOPIC_CYCLE => match serde_json::from_slice(&m.data) {
                    Ok(v) => out.cycles.push(v),
                    Err(_) => continue,
                },
                TOPIC_EVENTS => match serde_json::from_slice(&m.data) {
                    Ok(v) => out.events.push(v),
                    Err(_) => continue,
                },
                _ => {}
            }
            out.channels.insert(topic.to_owned());
            out.messages.push(RawMessage { topic: topic.to_owned(), ..m.clone() });
        }
        for t in [TOPIC_FRAMES, TOPIC_CYCLE, TOPIC_EVENTS, TOPIC_COMMANDS, TOPIC_SEND_ERRORS] {
            out.channels.insert(t.to_owned());
        }
        out.devices = match devices_of {
            Some(name) => rec.devices.iter().filter(|d| d.axis.as_deref() == Some(name)).cloned().collect(),
            None => Vec::new(),
        };
        out
    }
}

/// Writes every frame of every bus as a candump log line naming its bus's interface (the
/// SocketCAN one, or the bus's name for an embedded bus), in time order (a bus's own frames in
/// their recorded order). Returns the number of lines.
pub fn export_robot_candump(rec: &Recording, file: &RobotFile, out: &mut dyn Write) -> io::Result<u64> {
    let mut all: Vec<(u64, usize, usize, RecordedFrame)> = Vec::new();
    for (b, _) in file.buses.iter().enumerate() {
        let topic = bus_frames_topic(&file.buses[b].name);
        for (k, m) in rec.messages.iter().filter(|m| m.topic == topic).enumerate() {
            if let Ok(f) = decode_frame(&m.data) {
                all.push((f.t_ns, b, k, f));
            }
        }
    }
    all.sort_by_key(|&(t, b, k, _)| (t, b, k));
    for (_, b, _, f) in &all {
        writeln!(out, "{}", super::candump_line(f, file.buses[*b].iface()))?;
    }
    Ok(all.len() as u64)
}

/// A replayed stream: (log time, message bytes).
type Stream = Vec<(u64, Vec<u8>)>;

/// Re-run every bus of a robot recording and compare each stream with the file's.
pub fn verify_robot(rec: &Recording, progress: &mut dyn FnMut(usize, usize)) -> Result<VerifyReport, ReplayError> {
    let started = Instant::now();
    let file = match robot_file(rec) {
        Some(Ok(f)) => f,
        Some(Err(e)) => return Err(ReplayError::Config(e)),
        None => return Err(ReplayError::Config("not a robot recording".into())),
    };
    if rec.messages.is_empty() {
        return Err(ReplayError::Empty);
    }
    let mut cfgs = Vec::with_capacity(file.axes.len());
    for a in &file.axes {
        cfgs.push(
            Config::from_toml(&format!("recording axis.{}.config_toml", a.name), &a.config_toml)
                .map_err(|e| ReplayError::Config(e.0))?,
        );
    }
    let policy = if file.on_fault == "own_axis" { RobotPolicy::OwnAxis } else { RobotPolicy::StopAll };
    let parts: Vec<Recording> = (0..file.axes.len()).map(|a| file.axis_part(rec, a)).collect();
    let stepped = parts.iter().flat_map(|p| &p.cycles).all(|c| c["compute_ns"].as_u64() == Some(0));
    let exactness = if stepped { Exactness::Bytes } else { Exactness::Fields };
    let mut notes = Vec::new();
    if rec.stats.get("dropped").is_some_and(|d| d != "0") {
        notes.push(format!(
            "the recorder dropped {} records: the streams have holes",
            rec.stats.get("dropped").map_or("?", String::as_str)
        ));
    }
    let daemon = &cfgs[0].daemon;
    let period_ns = daemon.period_ns;
    let master_hb = 0x700 + u32::from(daemon.node_id);
    let master = tandem_drivers::units::NodeId::new(daemon.node_id)
        .map_err(|_| ReplayError::Config(format!("bad daemon.node_id {}", daemon.node_id)))?;
    let heartbeat_ms = daemon.heartbeat_ms;
    let plans: Vec<_> = parts.iter().map(|p| plan(p, &mut notes)).collect();
    // Which of each axis's commands were taken between cycles (the group's stop, a test's
    // direct command): recorded before the deadline of the cycle they precede, they go back
    // the same way, not through the ring the next cycle reads.
    let direct: Vec<BTreeMap<u64, Vec<bool>>> = parts.iter().map(direct_commands).collect();

    // Each bus: its frames, in the order its group recorded them.
    let bus_frames: Vec<Vec<RecordedFrame>> = (0..file.buses.len())
        .map(|b| {
            let topic = bus_frames_topic(&file.buses[b].name);
            rec.messages.iter().filter(|m| m.topic == topic).filter_map(|m| decode_frame(&m.data).ok()).collect()
        })
        .collect();
    let slack = if stepped { 0 } else { period_ns.saturating_sub(1) };
    let stop = Arc::new(AtomicBool::new(false));
    let mut buses = Vec::with_capacity(file.buses.len());
    for (b, frames) in bus_frames.iter().enumerate() {
        let on: Vec<usize> = file.axes_on(b).collect();
        // The sends each axis's bus refused, in time order.
        let mut refused: Vec<(u64, Frame, SendError)> = on
            .iter()
            .flat_map(|&a| parts[a].messages.iter().filter(|m| m.topic == TOPIC_SEND_ERRORS))
            .filter_map(|m| decode_send_error(&m.data))
            .collect();
        refused.sort_by_key(|r| r.0);
        // A received frame is handed back once as many frames were sent as before it (refused
        // sends counted as the run tried them: those before its time).
        let skip = exactness == Exactness::Fields;
        let mut gate = Vec::new();
        let mut sent = 0u64;
        for f in frames {
            match f.direction {
                Direction::Rx => {
                    let refused_before =
                        refused.iter().filter(|r| r.0 < f.t_ns && !(skip && r.1.id == master_hb)).count();
                    gate.push(sent + refused_before as u64);
                }
                Direction::Tx if skip && f.frame.id == master_hb => {}
                Direction::Tx => sent += 1,
            }
        }
        let rx: Vec<RecordedFrame> = frames.iter().filter(|f| f.direction == Direction::Rx).copied().collect();
        // Where this bus's clock started: its first frame, moved back onto its first axis's grid.
        let first = frames.first().map_or(0, |f| f.t_ns);
        let start = match on.first().and_then(|&a| parts[a].cycles.first()).and_then(|c| c["t_ns"].as_u64()) {
            Some(c) if c >= first && period_ns > 0 => c - (c - first).div_ceil(period_ns) * period_ns,
            _ => first,
        };
        let clock = ReplayClock::new(start);
        let mut bus = ReplayBus::new(rx, &clock, slack, Arc::clone(&stop))
            .with_refused_sends(refused)
            .with_send_order(gate, skip.then_some(master_hb));
        if stepped {
            bus = bus.in_time_too();
        }
        // The run shut down when this bus has frames after its last cycle's period.
        let last_t =
            on.iter().filter_map(|&a| parts[a].cycles.last().and_then(|c| c["t_ns"].as_u64())).max().unwrap_or(0);
        let shutdown = !cut_short(rec) && frames.last().is_some_and(|f| f.t_ns >= last_t + period_ns);
        buses.push((bus, clock, on, shutdown));
    }
    if rec.messages.iter().any(|m| m.topic.ends_with("/events") && m.data.windows(12).any(|w| w == b"\"rx_dropped\"")) {
        notes.push("the run's receive queue dropped frames (rx_dropped): not reproduced by the robot replay".into());
    }

    // The sinks: one per bus, one per axis, all lossless (drained below).
    let mut bus_sinks = Vec::new();
    let mut bus_consumers = Vec::new();
    for _ in &file.buses {
        let (mut s, c) = recording::memory_sink(8192);
        s.set_lossless(true);
        bus_sinks.push(Some(s));
        bus_consumers.push(c);
    }
    let mut axis_sinks = Vec::new();
    let mut axis_consumers = Vec::new();
    let mut axis_cmds = Vec::new();
    for _ in &file.axes {
        let (mut s, c) = recording::memory_sink(4096);
        s.set_lossless(true);
        let (tx, rx) = rtrb::RingBuffer::<Command>::new(256);
        axis_sinks.push(Some((s, rx)));
        axis_consumers.push(c);
        axis_cmds.push(Some(tx));
    }

    let thread = {
        let stop = Arc::clone(&stop);
        let plans = plans.clone();
        let direct = direct.clone();
        std::thread::Builder::new()
            .name("tandem-replay".into())
            .spawn(move || -> Result<(), String> {
                let stops = RobotStops::new();
                let mut groups = Vec::with_capacity(buses.len());
                let mut cmds: Vec<Vec<(usize, rtrb::Producer<Command>)>> = Vec::new();
                let mut shutdowns = Vec::new();
                for (b, (bus, clock, on, shutdown)) in buses.into_iter().enumerate() {
                    let sink = bus_sinks[b].take().ok_or("bus sink taken twice")?;
                    let mut g = BusGroup::new(bus, clock, on.len(), master, heartbeat_ms)
                        .with_bus_recorder(sink)
                        .with_robot(policy, stops.clone());
                    let mut here = Vec::new();
                    for &a in &on {
                        let (sink, rx) = axis_sinks[a].take().ok_or("axis sink taken twice")?;
                        let cfg = &cfgs[a];
                        g.add_axis(&cfg.axis_nodes(), |port, clk| {
                            Ok(Runner::new(cfg, port, clk, NoSim)?.with_recorder(sink).with_commands(rx))
                        })
                        .map_err(|e| e.to_string())?;
                        here.push((a, axis_cmds[a].take().ok_or("command ring taken twice")?));
                    }
                    groups.push(g);
                    cmds.push(here);
                    shutdowns.push(shutdown);
                }
                // Bring-up, bus by bus (no axis can stop another before it runs).
                let mut up = vec![true; groups.len()];
                for (b, g) in groups.iter_mut().enumerate() {
                    if g.bring_up().is_err() {
                        up[b] = false;
                        if !stop.load(Ordering::Relaxed) {
                            g.shutdown();
                        }
                    }
                }
                let done = |b: usize,
                            g: &BusGroup<ReplayBus, ReplayClock, NoSim>,
                            cmds: &[(usize, rtrb::Producer<Command>)]| {
                    !up[b]
                        || cmds
                            .iter()
                            .zip(g.axes())
                            .all(|((a, _), r)| plans[*a].last_cycle.is_none_or(|l| r.cycle() > l))
                };
                // The cycles: the bus behind runs first, ties in bus order.
                while !stop.load(Ordering::Relaxed) {
                    let next = (0..groups.len())
                        .filter(|&b| !done(b, &groups[b], &cmds[b]))
                        .min_by_key(|&b| (groups[b].now_ns(), b));
                    let Some(b) = next else { break };
                    for (j, (a, tx)) in cmds[b].iter_mut().enumerate() {
                        let cycle = groups[b].axes()[j].cycle();
                        if let Some(list) = plans[*a].commands.get(&cycle) {
                            let how = direct[*a].get(&cycle);
                            for (k, &c) in list.iter().enumerate() {
                                if how.and_then(|h| h.get(k)).copied().unwrap_or(false) {
                                    groups[b].axis_mut(j).apply_command(c);
                                } else {
                                    // 256 slots, emptied every cycle.
                                    let _ = tx.push(c);
                                }
                            }
                        }
                    }
                    groups[b].run_cycle();
                }
                for (b, g) in groups.iter_mut().enumerate() {
                    if !up[b] {
                        continue;
                    }
                    // Commands taken after the last cycle: the shutdown came right after them.
                    for (j, (a, _)) in cmds[b].iter().enumerate() {
                        let from = g.axes()[j].cycle();
                        let later: Vec<Command> =
                            plans[*a].commands.range(from..).flat_map(|(_, c)| c.iter().copied()).collect();
                        for c in later {
                            g.axis_mut(j).apply_command(c);
                        }
                    }
                    if shutdowns[b] && !stop.load(Ordering::Relaxed) {
                        g.shutdown();
                    }
                }
                Ok(())
            })
            .map_err(ReplayError::Spawn)?
    };

    // Drain every sink into its stream.
    let mut replayed: BTreeMap<String, Stream> = BTreeMap::new();
    let mut enc = Encoder::default();
    let mut buf = Vec::with_capacity(4096);
    let mut idle = 0u32;
    let mut count = 0usize;
    loop {
        let mut got = false;
        let sources = bus_consumers.iter_mut().map(|c| (true, c)).chain(axis_consumers.iter_mut().map(|c| (false, c)));
        let mut all_done = true;
        for (k, (is_bus, c)) in sources.enumerate() {
            while let Ok(r) = c.pop() {
                got = true;
                let Ok(Some((kind, t_ns))) = enc.encode(&r, &mut buf) else { continue };
                if exactness == Exactness::Fields
                    && let Record::Frame(f) = &r
                    && f.direction == Direction::Tx
                    && f.frame.id == master_hb
                {
                    continue;
                }
                let topic = if is_bus {
                    bus_frames_topic(&file.buses[k].name)
                } else {
                    let a = &file.axes[k - file.buses.len()];
                    match kind {
                        ChannelIndex::Frames => bus_frames_topic(&file.buses[a.bus].name),
                        _ => robot_topic(&a.name, kind.one_axis_topic()),
                    }
                };
                replayed.entry(topic).or_default().push((t_ns, buf.clone()));
                count += 1;
                if count.is_multiple_of(65_536) {
                    progress(count, rec.messages.len());
                }
            }
            if !(c.is_abandoned() && c.is_empty()) {
                all_done = false;
            }
        }
        if all_done {
            break;
        }
        if got {
            idle = 0;
        } else {
            idle += 1;
            if idle > 64 {
                std::thread::sleep(Duration::from_micros(50));
            } else {
                std::thread::yield_now();
            }
        }
    }
    thread.join().map_err(|_| ReplayError::Panicked)?.map_err(ReplayError::Runner)?;

    // The recorded streams, what takes part in the comparison.
    let mut recorded: BTreeMap<String, Vec<(usize, &RawMessage)>> = BTreeMap::new();
    for (i, m) in rec.messages.iter().enumerate() {
        let Some((kind, _)) = file.owner_of(&m.topic) else { continue };
        if is_recorder_event(kind.one_axis_topic(), &m.data) {
            continue;
        }
        if exactness == Exactness::Fields
            && kind == ChannelIndex::Frames
            && decode_frame(&m.data).is_ok_and(|f| f.direction == Direction::Tx && f.frame.id == master_hb)
        {
            continue;
        }
        recorded.entry(m.topic.clone()).or_default().push((i, m));
    }
    let cycle_of = |i: usize| -> Option<u64> { cycle_of_message(rec, &file, &parts, i) };
    let total: usize = recorded.values().map(Vec::len).sum();
    let replayed_n: usize = replayed.values().map(Vec::len).sum();
    let mut matched = 0usize;
    let mut divergences: Vec<(u64, Divergence)> = Vec::new();
    let mut ended_early = false;
    let topics: std::collections::BTreeSet<&String> = recorded.keys().chain(replayed.keys()).collect();
    for topic in topics {
        let kind = file.owner_of(topic).map_or(ChannelIndex::Events, |(k, _)| k);
        let kt = kind.one_axis_topic();
        let rec_s = recorded.get(topic).map_or(&[][..], Vec::as_slice);
        let rep_s = replayed.get(topic).map_or(&[][..], Vec::as_slice);
        let mut diverged = false;
        for (k, (i, m)) in rec_s.iter().enumerate() {
            let Some((t, data)) = rep_s.get(k) else {
                divergences.push((
                    m.log_time,
                    Divergence {
                        message: *i,
                        cycle: cycle_of(*i),
                        topic: topic.clone(),
                        field: "message".into(),
                        recorded: String::from_utf8_lossy(&m.data).into_owned(),
                        replayed: "(the replay ended)".into(),
                    },
                ));
                diverged = true;
                break;
            };
            let same = match exactness {
                Exactness::Bytes => m.data == *data && m.log_time == *t,
                Exactness::Fields => normalized(kt, &m.data, exactness).ok() == normalized(kt, data, exactness).ok(),
            };
            if same {
                matched += 1;
                continue;
            }
            let (field, a, b) = match (normalized(kt, &m.data, exactness), normalized(kt, data, exactness)) {
                (Ok(a), Ok(b)) => first_difference("", &a, &b)
                    .unwrap_or_else(|| ("log_time".into(), m.log_time.to_string(), t.to_string())),
                _ => ("message".into(), String::from_utf8_lossy(&m.data).into(), String::from_utf8_lossy(data).into()),
            };
            divergences.push((
                m.log_time,
                Divergence { message: *i, cycle: cycle_of(*i), topic: topic.clone(), field, recorded: a, replayed: b },
            ));
            diverged = true;
            break;
        }
        if !diverged && rep_s.len() > rec_s.len() {
            if cut_short(rec) {
                ended_early = true;
            } else {
                let (t, data) = &rep_s[rec_s.len()];
                divergences.push((
                    *t,
                    Divergence {
                        message: rec.messages.len(),
                        cycle: None,
                        topic: topic.clone(),
                        field: "message".into(),
                        recorded: "(end of recording)".into(),
                        replayed: String::from_utf8_lossy(data).into_owned(),
                    },
                ));
            }
        }
    }
    // The first divergence in time: what went wrong first.
    divergences.sort_by_key(|(t, d)| (*t, d.message));
    let cycle_divergence = divergences.iter().find(|(_, d)| d.topic.ends_with(TOPIC_CYCLE)).map(|(_, d)| d.clone());
    let divergence = divergences.into_iter().next().map(|(_, d)| d);
    // A bus's frame: say whose device it is from or for.
    if let Some(d) = &divergence
        && let Some((ChannelIndex::Frames, Ok(b))) = file.owner_of(&d.topic)
        && let Some(node) =
            rec.messages.get(d.message).and_then(|m| decode_frame(&m.data).ok()).and_then(|f| node_of(&f.frame))
        && let Some(a) = file.axes_on(b).find(|&a| {
            Config::from_toml("recording", &file.axes[a].config_toml).is_ok_and(|c| c.axis_nodes().contains(&node))
        })
    {
        notes.push(format!("the first differing frame is from or for node {node}, of axis {}", file.axes[a].name));
    }
    progress(total, total);
    let recorded_ns = rec.messages.iter().map(|m| m.log_time).max().unwrap_or(0)
        - rec.messages.iter().map(|m| m.log_time).min().unwrap_or(0);
    let cycles = parts.iter().map(|p| p.cycles.len()).max().unwrap_or(0) as u64;
    Ok(VerifyReport {
        exactness,
        matched,
        recorded: total,
        replayed: replayed_n,
        cycles,
        divergence,
        cycle_divergence,
        recording_ended: ended_early,
        recorded_ns,
        elapsed: started.elapsed(),
        notes,
    })
}

/// For each cycle, whether each command [`plan`] puts before it was taken outside a cycle:
/// its time is before that cycle's deadline (a command from the ring is taken in the cycle, at
/// or after its deadline). Same order as the plan's commands of that cycle.
fn direct_commands(part: &Recording) -> BTreeMap<u64, Vec<bool>> {
    let deadline: BTreeMap<u64, u64> =
        part.cycles.iter().filter_map(|c| Some((c["cycle"].as_u64()?, c["t_ns"].as_u64()?))).collect();
    let mut out: BTreeMap<u64, Vec<bool>> = BTreeMap::new();
    let mut last: Option<u64> = None;
    for m in &part.messages {
        match m.topic.as_str() {
            TOPIC_CYCLE => {
                last = serde_json::from_slice::<serde_json::Value>(&m.data)
                    .ok()
                    .and_then(|v| v["cycle"].as_u64())
                    .or(last);
            }
            TOPIC_COMMANDS => {
                let next = last.map_or(0, |c| c + 1);
                let direct = deadline.get(&next).is_some_and(|&d| m.log_time < d);
                out.entry(next).or_default().push(direct);
            }
            _ => {}
        }
    }
    out
}

/// The cycle message `i` of a robot file belongs to: for an axis's messages the cycle whose
/// record follows them in its stream (the last one after its last record, none before its
/// first); for a bus's frames the cycle of its first axis whose period holds the frame's time.
fn cycle_of_message(rec: &Recording, file: &RobotFile, parts: &[Recording], i: usize) -> Option<u64> {
    let m = rec.messages.get(i)?;
    let (kind, owner) = file.owner_of(&m.topic)?;
    match owner {
        Ok(b) => {
            let a = file.axes_on(b).next()?;
            let t = decode_frame(&m.data).map_or(m.log_time, |f| f.t_ns);
            parts[a]
                .cycles
                .iter()
                .filter_map(|c| Some((c["t_ns"].as_u64()?, c["cycle"].as_u64()?)))
                .take_while(|&(ct, _)| ct <= t)
                .last()
                .map(|(_, c)| c)
        }
        Err(a) => {
            let name = &file.axes[a].name;
            let cycle_topic = robot_topic(name, TOPIC_CYCLE);
            if kind == ChannelIndex::Cycle {
                return serde_json::from_slice::<serde_json::Value>(&m.data).ok()?["cycle"].as_u64();
            }
            // The next cycle record of this axis after it, else its last one.
            let next = rec.messages[i..].iter().find(|n| n.topic == cycle_topic);
            let last = || rec.messages[..i].iter().rev().find(|n| n.topic == cycle_topic);
            next.or_else(last)
                .and_then(|c| serde_json::from_slice::<serde_json::Value>(&c.data).ok())
                .and_then(|v| v["cycle"].as_u64())
        }
    }
}
