//! Verify: whether the control law still decides what it decided in a recording.
//!
//! A recording holds every frame the daemon sent and received, in the order it handled them, and
//! a record of every control cycle. [`verify`] builds a fresh [`Runner`] from the recording's
//! `config_toml` on a [`ReplayBus`] and a [`ReplayClock`], with no co-simulation, and drives it
//! through the same calls a run makes (bring-up, the control cycles, shutdown). The bus hands back
//! the recorded received frames at the time they were taken off the bus; the clock starts where the
//! recording started. The commands that reached the control thread (`/commands`; in older files
//! the `move_accepted`, `mode_changed` and `fault_reset` events) are put back before the cycle
//! they were taken in, and the sends the bus refused (`/can/send_errors`) are refused again. What the
//! runner records is encoded by the recorder's own encoder and compared, message by message, with
//! the file: every transmitted frame, every cycle record and every event.
//!
//! * A stepped recording (virtual clock: every `compute_ns` is 0) must come out byte for byte
//!   identical, times included.
//! * A real-time recording cannot: its timestamps come from CLOCK_MONOTONIC. There the replay
//!   runs on the recording's cycle grid, each received frame is handed back once the runner has
//!   sent what the run had sent before handling it, and messages are compared without their time fields (`t_ns`,
//!   `wake_late_ns`, `compute_ns`, the log time) and without the daemon's own heartbeat frames,
//!   whose phase depends on when the thread woke. Frames, cycle fields and events must agree.
//!
//! The first message that differs is reported with its cycle and its first differing field, and
//! so is the first differing cycle record (usually a frame differs first: the RPDOs go out before
//! the cycle's record is written).

use std::collections::BTreeMap;
use std::fmt;
use std::io;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use serde_json::Value;
use tandem_drivers::Frame;
use thiserror::Error;

use super::bus::{ReplayBus, ReplayClock};
use super::summary::cut_short;
use crate::config::Config;
use crate::cycle::runner::{NoSim, Runner};
use crate::recording::encode::{CommandMsg, Encoder};
use crate::recording::reader::decode_frame;
use crate::recording::schema::ChannelIndex;
use crate::recording::{
    self, RawMessage, RecordedFrame, Recording, TOPIC_API, TOPIC_COMMANDS, TOPIC_CYCLE, TOPIC_EVENTS, TOPIC_FRAMES,
    TOPIC_SEND_ERRORS,
};
use crate::telemetry::{Command, Direction, EventKind, Mode, Record, SendError};

/// Why a replay could not be done.
#[derive(Debug, Error)]
pub enum ReplayError {
    #[error("the recording has no config_toml metadata; pass the config it ran with (--config FILE)")]
    NoConfig,
    #[error("the recording's config does not load: {0}")]
    Config(String),
    #[error("the replayed runner could not start: {0}")]
    Runner(String),
    #[error("cannot start the replay thread")]
    Spawn(#[source] io::Error),
    #[error("the replay thread panicked")]
    Panicked,
    #[error("the recording has no messages")]
    Empty,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Divergence {
    /// Index of the message in the recording (all topics, file order).
    pub message: usize,
    /// The cycle the message belongs to (frames and events before a cycle's record belong to
    /// it); `None` during bring-up, before the first cycle.
    pub cycle: Option<u64>,
    pub topic: String,
    /// Path of the first differing field (`drives[1].torque_cmd_nm`), or `message` when one side
    /// has no message there.
    pub field: String,
    pub recorded: String,
    pub replayed: String,
}

impl fmt::Display for Divergence {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let cycle = self.cycle.map_or("bring-up".to_string(), |c| format!("cycle {c}"));
        write!(
            f,
            "{cycle}, message {} on {}: {}: recorded {}, replayed {}",
            self.message, self.topic, self.field, self.recorded, self.replayed
        )
    }
}

/// Comparison rules.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Exactness {
    /// Stepped recording: bytes and times identical.
    Bytes,
    /// Real-time recording: fields without times, the daemon's heartbeat left out.
    Fields,
}

/// What [`verify`] found.
#[derive(Debug, Clone, PartialEq)]
pub struct VerifyReport {
    pub exactness: Exactness,
    /// Messages compared and found equal.
    pub matched: usize,
    /// Messages in the recording (the ones compared; heartbeats left out under `Fields`).
    pub recorded: usize,
    pub replayed: usize,
    pub cycles: u64,
    /// The first message that differs.
    pub divergence: Option<Divergence>,
    /// The first cycle record that differs, while the streams stayed aligned.
    pub cycle_divergence: Option<Divergence>,
    /// The recording ended before the replay did (a file cut short): compared up to its end.
    pub recording_ended: bool,
    /// Recorded time span and wall-clock time of the replay.
    pub recorded_ns: u64,
    pub elapsed: Duration,
    /// Things the replay could not reproduce and that may explain a divergence.
    pub notes: Vec<String>,
}

impl VerifyReport {
    pub fn passed(&self) -> bool {
        self.divergence.is_none()
    }

    /// Recorded time over replay time.
    pub fn speed(&self) -> f64 {
        self.recorded_ns as f64 * 1e-9 / self.elapsed.as_secs_f64().max(1e-9)
    }
}

impl fmt::Display for VerifyReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let how = match self.exactness {
            Exactness::Bytes => "byte for byte (stepped or simulated-clock recording)",
            Exactness::Fields => "field by field without times (real-time recording)",
        };
        match &self.divergence {
            None => writeln!(
                f,
                "verify: OK, {} of {} messages identical {how}, {} cycles{}",
                self.matched,
                self.recorded,
                self.cycles,
                if self.recording_ended { "; the recording ends early, compared up to its end" } else { "" }
            )?,
            Some(d) => {
                writeln!(f, "verify: DIVERGED after {} identical messages, compared {how}", self.matched)?;
                writeln!(f, "  first difference: {d}")?;
                if let Some(c) = &self.cycle_divergence
                    && c != d
                {
                    writeln!(f, "  first differing cycle record: {c}")?;
                }
            }
        }
        for n in &self.notes {
            writeln!(f, "  note: {n}")?;
        }
        write!(
            f,
            "  replayed {:.3} s of recording in {:.3} s ({:.0}x real time)",
            self.recorded_ns as f64 * 1e-9,
            self.elapsed.as_secs_f64(),
            self.speed()
        )
    }
}

/// The calls the replay makes, taken from the recording.
#[derive(Debug, Clone, Default)]
pub(super) struct Plan {
    /// Commands to queue before the cycle of the key.
    pub(super) commands: BTreeMap<u64, Vec<Command>>,
    /// The last cycle number recorded.
    pub(super) last_cycle: Option<u64>,
    /// Frames follow the last cycle record: the run shut down.
    shutdown: bool,
}

fn mode_from_message(msg: &str) -> Option<Mode> {
    let name = msg.strip_prefix("mode is now ")?;
    [Mode::Single, Mode::Preload, Mode::PreloadBias].into_iter().find(|m| m.name() == name)
}

pub(super) fn plan(rec: &Recording, notes: &mut Vec<String>) -> Plan {
    let mut p = Plan::default();
    // Newer recordings hold every command; older ones only the events some commands caused.
    let recorded_commands = rec.channels.contains(TOPIC_COMMANDS);
    let mut last: Option<u64> = None;
    let mut ev = 0usize;
    let mut after_last_cycle = false;
    for m in &rec.messages {
        match m.topic.as_str() {
            TOPIC_CYCLE => {
                // The cycle number is in the JSON; parse only this field.
                last = serde_json::from_slice::<CycleNo>(&m.data).ok().map(|c| c.cycle).or(last);
                p.last_cycle = last;
                after_last_cycle = false;
            }
            // Refused sends count too: on a bus-off the shutdown's frames are all refused.
            TOPIC_FRAMES | TOPIC_SEND_ERRORS => after_last_cycle = true,
            TOPIC_COMMANDS => {
                let next = last.map_or(0, |c| c + 1);
                match serde_json::from_slice::<CommandMsg>(&m.data).ok().and_then(|c| c.command()) {
                    Some(cmd) => p.commands.entry(next).or_default().push(cmd),
                    None => notes.push(format!(
                        "command message {} is not one this build knows: {}",
                        m.sequence,
                        String::from_utf8_lossy(&m.data)
                    )),
                }
            }
            TOPIC_EVENTS if recorded_commands => {}
            TOPIC_EVENTS => {
                let Some(e) = rec.events.get(ev) else { continue };
                ev += 1;
                let next = last.map_or(0, |c| c + 1);
                let cmd = match e["kind"].as_str() {
                    Some("move_accepted") => e["target_rad"].as_f64().map(Command::move_to),
                    Some("fault_reset") => Some(Command::FaultReset),
                    Some("mode_changed") => e["message"].as_str().and_then(mode_from_message).map(Command::SetMode),
                    _ => None,
                };
                if let Some(cmd) = cmd {
                    if last.is_none() {
                        notes.push(format!("a {} came before the first cycle; it is replayed at the first", e["kind"]));
                    }
                    p.commands.entry(next).or_default().push(cmd);
                }
            }
            _ => {}
        }
    }
    if cut_short(rec) {
        // The end is missing: run one cycle more than recorded (the frames after the last cycle
        // record belong to it) and compare until the recording runs out.
        p.shutdown = false;
        p.last_cycle = p.last_cycle.map(|c| c + u64::from(after_last_cycle));
    } else {
        p.shutdown = after_last_cycle;
    }
    p
}

#[derive(serde::Deserialize)]
struct CycleNo {
    cycle: u64,
}

/// The time the runner was created at: the recording's first frame, moved back onto the cycle
/// grid (cycle records carry their deadline; bring-up ticks are on the same grid).
fn start_time(rec: &Recording, period_ns: u64) -> u64 {
    let first = rec.frames.first().map_or(0, |f| f.t_ns);
    let Some(c) = rec.cycles.first().and_then(|c| c["t_ns"].as_u64()) else { return first };
    if c < first || period_ns == 0 {
        return first;
    }
    let k = (c - first).div_ceil(period_ns);
    c - k * period_ns
}

/// A message made comparable: the bytes, or (for `Fields`) the JSON without its times.
pub(super) fn normalized(topic: &str, data: &[u8], exactness: Exactness) -> Result<Value, String> {
    let mut v: Value = serde_json::from_slice(data).map_err(|e| format!("not JSON: {e}"))?;
    if exactness == Exactness::Fields
        && let Some(o) = v.as_object_mut()
    {
        // Timing: the host's, not the law's. A replay runs on its own clock and cannot stall
        // where the run did (docs/recording.md, "What verify cannot reproduce").
        for k in ["t_ns", "wake_late_ns", "compute_ns", "kernel_ts_ns", "skipped_deadlines"] {
            o.remove(k);
        }
        if topic == TOPIC_EVENTS {
            o.remove("message");
        }
    }
    Ok(v)
}

/// Path and values of the first difference between two JSON values.
pub(super) fn first_difference(path: &str, a: &Value, b: &Value) -> Option<(String, String, String)> {
    match (a, b) {
        (Value::Object(x), Value::Object(y)) => {
            for (k, va) in x {
                let p = if path.is_empty() { k.clone() } else { format!("{path}.{k}") };
                match y.get(k) {
                    Some(vb) => {
                        if let Some(d) = first_difference(&p, va, vb) {
                            return Some(d);
                        }
                    }
                    None => return Some((p, va.to_string(), "(absent)".into())),
                }
            }
            y.keys().find(|k| !x.contains_key(*k)).map(|k| (format!("{path}.{k}"), "(absent)".into(), y[k].to_string()))
        }
        (Value::Array(x), Value::Array(y)) => {
            for (i, (va, vb)) in x.iter().zip(y).enumerate() {
                if let Some(d) = first_difference(&format!("{path}[{i}]"), va, vb) {
                    return Some(d);
                }
            }
            (x.len() != y.len()).then(|| (format!("{path}.len"), x.len().to_string(), y.len().to_string()))
        }
        _ => (a != b).then(|| (path.to_string(), a.to_string(), b.to_string())),
    }
}

/// One message that takes part in the comparison.
struct Item<'a> {
    index: usize,
    topic: &'a str,
    log_time: u64,
    data: &'a [u8],
}

/// An event the recorder wrote about itself (a write failure, resuming): not the control law's.
pub(super) fn is_recorder_event(topic: &str, data: &[u8]) -> bool {
    #[derive(serde::Deserialize)]
    struct Kind<'a> {
        kind: &'a str,
    }
    topic == TOPIC_EVENTS && serde_json::from_slice::<Kind<'_>>(data).is_ok_and(|k| EventKind::from_recorder(k.kind))
}

/// A `/can/send_errors` message back as (time, frame, why).
pub(super) fn decode_send_error(data: &[u8]) -> Option<(u64, Frame, SendError)> {
    #[derive(serde::Deserialize)]
    struct Msg<'a> {
        reason: &'a str,
    }
    let why = match serde_json::from_slice::<Msg<'_>>(data).ok()?.reason {
        "tx_queue_full" => SendError::TxQueueFull,
        "bus_off" => SendError::BusOff,
        _ => SendError::Other,
    };
    // The frame fields are the /can/frames ones, without direction and kernel time.
    let mut v: Value = serde_json::from_slice(data).ok()?;
    let o = v.as_object_mut()?;
    o.remove("reason");
    o.insert("direction".into(), Value::from("tx"));
    o.insert("kernel_ts_ns".into(), Value::Null);
    let f = decode_frame(v.to_string().as_bytes()).ok()?;
    Some((f.t_ns, f.frame, why))
}

fn is_master_heartbeat(topic: &str, data: &[u8], master_hb: u32) -> bool {
    topic == TOPIC_FRAMES && decode_frame(data).is_ok_and(|f| f.direction == Direction::Tx && f.frame.id == master_hb)
}

pub(super) fn topic_name(ch: ChannelIndex) -> &'static str {
    match ch {
        ChannelIndex::Frames => TOPIC_FRAMES,
        ChannelIndex::Cycle => TOPIC_CYCLE,
        ChannelIndex::Events => TOPIC_EVENTS,
        ChannelIndex::Commands => TOPIC_COMMANDS,
        ChannelIndex::SendErrors => TOPIC_SEND_ERRORS,
        ChannelIndex::Api => TOPIC_API,
    }
}

/// Re-run the control law on `rec` and compare what it records with the file. `config_text`
/// replaces the recording's `config_toml` (to check what a changed gain would have done).
/// `progress(done, total)` is called now and then with recorded messages compared.
pub fn verify(
    rec: &Recording,
    config_text: Option<&str>,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<VerifyReport, ReplayError> {
    let started = Instant::now();
    let text = match config_text {
        Some(t) => t.to_owned(),
        None => super::recorded_config_text(rec).ok_or(ReplayError::NoConfig)?,
    };
    let cfg = Config::from_toml("recording config_toml", &text).map_err(|e| ReplayError::Config(e.0))?;
    if rec.messages.is_empty() {
        return Err(ReplayError::Empty);
    }
    let stepped = rec.cycles.iter().all(|c| c["compute_ns"].as_u64() == Some(0));
    let exactness = if stepped { Exactness::Bytes } else { Exactness::Fields };
    let mut notes = Vec::new();
    if rec.stats.get("dropped").is_some_and(|d| d != "0") {
        notes.push(format!(
            "the recorder dropped {} records: the stream has holes",
            rec.stats.get("dropped").map_or("?", String::as_str)
        ));
    }
    let plan = plan(rec, &mut notes);
    let master_hb = 0x700 + u32::from(cfg.daemon.node_id);

    // What takes part in the comparison.
    let recorded: Vec<Item<'_>> = rec
        .messages
        .iter()
        .enumerate()
        .filter(|(_, m)| exactness == Exactness::Bytes || !is_master_heartbeat(&m.topic, &m.data, master_hb))
        .filter(|(_, m)| !is_recorder_event(&m.topic, &m.data))
        // Who asked for what is the API thread's log; the control law does not make it.
        .filter(|(_, m)| m.topic != TOPIC_API)
        .map(|(index, m): (usize, &RawMessage)| Item { index, topic: &m.topic, log_time: m.log_time, data: &m.data })
        .collect();
    // The cycle each recorded message belongs to.
    let mut cycle_of = vec![None; rec.messages.len()];
    {
        let mut next: Option<u64> = None;
        let mut cycles = rec.cycles.iter();
        for (i, m) in rec.messages.iter().enumerate().rev() {
            if m.topic == TOPIC_CYCLE {
                next = cycles.next_back().and_then(|c| c["cycle"].as_u64());
            }
            cycle_of[i] = next;
        }
        // Messages after the last cycle record (shutdown) belong to no cycle record; say the last.
        let last = plan.last_cycle;
        for (i, m) in rec.messages.iter().enumerate().rev() {
            if m.topic == TOPIC_CYCLE {
                break;
            }
            cycle_of[i] = last;
        }
        // Before the first cycle record: bring-up, unless a cycle record follows within ramp-in.
        let first_cycle = rec.messages.iter().position(|m| m.topic == TOPIC_CYCLE);
        let first_sync_cycle = first_cycle.and_then(|fc| {
            rec.messages[..fc].iter().rposition(|m| {
                m.topic == TOPIC_FRAMES
                    && decode_frame(&m.data).is_ok_and(|f| {
                        f.direction == Direction::Tx && f.frame.id == u32::from(tandem_drivers::cia301::cob::SYNC)
                    })
            })
        });
        let bring_up_end = first_sync_cycle.unwrap_or(rec.messages.len());
        for c in cycle_of.iter_mut().take(bring_up_end) {
            *c = None;
        }
    }

    let rx: Vec<RecordedFrame> = rec.frames.iter().filter(|f| f.direction == Direction::Rx).copied().collect();
    let clock = ReplayClock::new(start_time(rec, cfg.daemon.period_ns)).with_skips(rec, cfg.daemon.period_ns);
    let stop = Arc::new(AtomicBool::new(false));
    let slack = if stepped { 0 } else { cfg.daemon.period_ns.saturating_sub(1) };
    let refused: Vec<(u64, Frame, SendError)> = rec
        .messages
        .iter()
        .filter(|m| m.topic == TOPIC_SEND_ERRORS)
        .filter_map(|m| decode_send_error(&m.data))
        .collect();
    let drops: Vec<(u64, u64)> = rec
        .events
        .iter()
        .filter(|e| e["kind"] == "rx_dropped")
        .filter_map(|e| Some((e["t_ns"].as_u64()?, e["value"].as_f64()? as u64)))
        .collect();
    let mut bus =
        ReplayBus::new(rx, &clock, slack, Arc::clone(&stop)).with_refused_sends(refused).with_rx_dropped(drops);
    // Received frames go back in the order the run handled them relative to its sends (and, for
    // a stepped recording, not before their time).
    // A refused send counts as a send on both sides: the run tried it at that point.
    let mut gate = Vec::new();
    let mut sent = 0u64;
    for m in &rec.messages {
        if m.topic == TOPIC_FRAMES
            && let Ok(f) = decode_frame(&m.data)
        {
            match f.direction {
                Direction::Rx => gate.push(sent),
                Direction::Tx if f.frame.id != master_hb => sent += 1,
                Direction::Tx => {}
            }
        } else if m.topic == TOPIC_SEND_ERRORS
            && let Some((_, f, _)) = decode_send_error(&m.data)
            && f.id != master_hb
        {
            sent += 1;
        }
    }
    bus = bus.with_send_order(gate, Some(master_hb));
    if exactness == Exactness::Bytes {
        bus = bus.in_time_too();
    }
    let recorded_commands = rec.channels.contains(TOPIC_COMMANDS);
    let recorded_send_errors = rec.channels.contains(TOPIC_SEND_ERRORS);
    let (mut sink, mut consumer) = recording::memory_sink(4096);
    sink.set_lossless(true);
    let (mut cmd_tx, cmd_rx) = rtrb::RingBuffer::<Command>::new(256);

    let thread = {
        let stop = Arc::clone(&stop);
        let plan = plan.clone();
        std::thread::Builder::new()
            .name("tandem-replay".into())
            .spawn(move || -> Result<u64, String> {
                let mut r = Runner::new(&cfg, bus, clock, NoSim)
                    .map_err(|e| e.to_string())?
                    .with_recorder(sink)
                    .with_commands(cmd_rx);
                if r.bring_up().is_err() {
                    if !stop.load(Ordering::Relaxed) {
                        r.shutdown();
                    }
                    return Ok(r.cycle());
                }
                let Some(last) = plan.last_cycle else { return Ok(r.cycle()) };
                while r.cycle() <= last && !stop.load(Ordering::Relaxed) {
                    if let Some(cmds) = plan.commands.get(&r.cycle()) {
                        for &c in cmds {
                            // 256 slots and each cycle empties the ring: only a recording with
                            // more than 256 commands in one cycle could lose one here.
                            let _ = cmd_tx.push(c);
                        }
                    }
                    r.run_cycle();
                }
                // Commands the run took after its last cycle (a disable that found the axis
                // already off): the run's shutdown came right after them.
                for (_, cmds) in plan.commands.range(r.cycle()..) {
                    for &c in cmds {
                        r.apply_command(c);
                    }
                }
                if plan.shutdown && !stop.load(Ordering::Relaxed) {
                    r.shutdown();
                }
                Ok(r.cycle())
            })
            .map_err(ReplayError::Spawn)?
    };

    let mut enc = Encoder::default();
    let mut buf = Vec::with_capacity(4096);
    let mut pos = 0usize; // next recorded item
    let mut matched = 0usize;
    let mut replayed = 0usize;
    let mut divergence: Option<Divergence> = None;
    let mut cycle_divergence: Option<Divergence> = None;
    let mut aligned = true;
    let mut recording_ended = false;
    let total = recorded.len();
    let mut idle_spins = 0u32;
    let diverge = |it: &Item<'_>, rep: &[u8], cycle_of: &[Option<u64>]| -> Divergence {
        let a = normalized(it.topic, it.data, exactness);
        let b = normalized(it.topic, rep, exactness);
        let (field, recorded, replayed) = match (a, b) {
            (Ok(a), Ok(b)) => first_difference("", &a, &b)
                .unwrap_or_else(|| ("log_time".into(), it.log_time.to_string(), "(differs)".into())),
            _ => ("message".into(), String::from_utf8_lossy(it.data).into(), String::from_utf8_lossy(rep).into()),
        };
        Divergence {
            message: it.index,
            cycle: cycle_of[it.index],
            topic: it.topic.to_owned(),
            field,
            recorded,
            replayed,
        }
    };
    loop {
        let record: Record = match consumer.pop() {
            Ok(r) => r,
            Err(_) => {
                if consumer.is_abandoned() && consumer.is_empty() {
                    break;
                }
                idle_spins += 1;
                if idle_spins > 64 {
                    std::thread::sleep(Duration::from_micros(50));
                } else {
                    std::thread::yield_now();
                }
                continue;
            }
        };
        idle_spins = 0;
        if divergence.is_some() && (cycle_divergence.is_some() || !aligned) {
            stop.store(true, Ordering::Relaxed);
            continue; // drain so the runner can finish
        }
        // What an older recording did not record is not compared.
        match record {
            Record::Command(_) if !recorded_commands => continue,
            Record::SendFailed(_) if !recorded_send_errors => continue,
            _ => {}
        }
        // Identities are Metadata records, not messages: nothing to compare.
        let Ok(Some((ch, t_ns))) = enc.encode(&record, &mut buf) else { continue };
        let topic = topic_name(ch);
        if exactness == Exactness::Fields
            && let Record::Frame(f) = &record
            && f.direction == Direction::Tx
            && f.frame.id == master_hb
        {
            continue;
        }
        replayed += 1;
        let Some(it) = recorded.get(pos) else {
            if cut_short(rec) {
                recording_ended = true;
            } else if divergence.is_none() {
                divergence = Some(Divergence {
                    message: rec.messages.len(),
                    cycle: plan.last_cycle,
                    topic: topic.to_owned(),
                    field: "message".into(),
                    recorded: "(end of recording)".into(),
                    replayed: String::from_utf8_lossy(&buf).into_owned(),
                });
            }
            stop.store(true, Ordering::Relaxed);
            continue;
        };
        pos += 1;
        if pos.is_multiple_of(65_536) {
            progress(pos, total);
        }
        let same = if it.topic != topic {
            false
        } else if exactness == Exactness::Bytes {
            it.data == buf.as_slice() && it.log_time == t_ns
        } else {
            normalized(topic, it.data, exactness).ok() == normalized(topic, &buf, exactness).ok()
        };
        if same {
            if divergence.is_none() {
                matched += 1;
            }
            continue;
        }
        if it.topic != topic {
            aligned = false;
            if divergence.is_none() {
                divergence = Some(Divergence {
                    message: it.index,
                    cycle: cycle_of[it.index],
                    topic: it.topic.to_owned(),
                    field: "topic".into(),
                    recorded: format!("{} {}", it.topic, String::from_utf8_lossy(it.data)),
                    replayed: format!("{topic} {}", String::from_utf8_lossy(&buf)),
                });
            }
            continue;
        }
        let d = diverge(it, &buf, &cycle_of);
        if topic == TOPIC_CYCLE && cycle_divergence.is_none() {
            cycle_divergence = Some(d.clone());
        }
        if divergence.is_none() {
            divergence = Some(d);
        }
    }
    let cycles = thread.join().map_err(|_| ReplayError::Panicked)?.map_err(ReplayError::Runner)?;
    if divergence.is_none() && pos < recorded.len() {
        let it = &recorded[pos];
        divergence = Some(Divergence {
            message: it.index,
            cycle: cycle_of[it.index],
            topic: it.topic.to_owned(),
            field: "message".into(),
            recorded: String::from_utf8_lossy(it.data).into_owned(),
            replayed: "(the replay ended)".into(),
        });
        notes.push(if recorded_commands {
            "the replay made fewer messages than recorded: a run that was not brought up by this runner \
                 (a segment that starts in the middle of a run?)"
                .into()
        } else {
            "the replay made fewer messages than recorded: a command this older recording does not show \
                 (stop, quick_stop, enable, disable, a move with its own limits), a failed send, or a run \
                 that was not brought up by this runner"
                .into()
        });
    }
    progress(total, total);
    let recorded_ns = rec.messages.last().map_or(0, |m| m.log_time) - rec.messages.first().map_or(0, |m| m.log_time);
    Ok(VerifyReport {
        exactness,
        matched,
        recorded: total,
        replayed,
        cycles,
        divergence,
        cycle_divergence,
        recording_ended,
        recorded_ns,
        elapsed: started.elapsed(),
        notes,
    })
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    #[test]
    fn first_difference_names_the_field() {
        let a: Value = serde_json::json!({"cycle": 3, "drives": [{"t": 1.0}, {"t": 2.0}]});
        let b: Value = serde_json::json!({"cycle": 3, "drives": [{"t": 1.0}, {"t": 2.5}]});
        assert_eq!(first_difference("", &a, &b), Some(("drives[1].t".into(), "2.0".into(), "2.5".into())));
        assert_eq!(first_difference("", &a, &a), None);
    }

    #[test]
    fn modes_parse_from_their_event_text() {
        assert_eq!(mode_from_message("mode is now preload_bias"), Some(Mode::PreloadBias));
        assert_eq!(mode_from_message("mode is now fast"), None);
    }
}
