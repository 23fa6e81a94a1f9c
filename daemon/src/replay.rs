//! Replay of recordings: what happened (a summary), whether the control law still decides the
//! same (verify), and the recording in other formats (candump, CSV).
//!
//! # Verify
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
use std::io::{self, Write};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use serde_json::Value;
use tandem_drivers::cia301::{self, CobKind};
use tandem_drivers::frame::{EFF_MASK, ERR_FLAG};
use tandem_drivers::{BusError, CanBus, Frame, Received};
use thiserror::Error;

use crate::clock::Clock;
use crate::config::Config;
use crate::recorder::{
    self, CommandMsg, Encoder, TOPIC_COMMANDS, TOPIC_CYCLE, TOPIC_EVENTS, TOPIC_FRAMES, TOPIC_SEND_ERRORS,
};
use crate::recording::{self, RawMessage, RecordedFrame, Recording};
use crate::runner::{NoSim, Runner};
use crate::telemetry::{Command, Direction, EventKind, Mode, Record, SendError};

/// Default bit rate for bus-load figures when the recording's config names none.
pub const DEFAULT_BITRATE: u32 = 1_000_000;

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

// ---------------------------------------------------------------------------------------------
// Summary

/// Percentiles of one timing figure, ns.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Percentiles {
    pub p50: u64,
    pub p90: u64,
    pub p99: u64,
    pub p999: u64,
    pub max: u64,
}

impl Percentiles {
    /// Nearest-rank percentiles of `v` (sorted here).
    pub fn of(v: &mut [u64]) -> Self {
        if v.is_empty() {
            return Self::default();
        }
        v.sort_unstable();
        let at = |q: f64| v[((q * v.len() as f64).ceil() as usize).clamp(1, v.len()) - 1];
        Self { p50: at(0.5), p90: at(0.9), p99: at(0.99), p999: at(0.999), max: v[v.len() - 1] }
    }
}

/// Frames of one identifier and direction.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct IdCount {
    /// Identifier with its EFF/RTR/ERR flags.
    pub id: u32,
    pub direction: Direction,
    pub frames: u64,
    /// Bits on the wire, unstuffed and worst-case stuffed.
    pub bits: u64,
    pub bits_worst: u64,
}

/// Tracking of one move: from a change of target to the next.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MoveStats {
    pub target_rad: f64,
    /// Daemon clock at the move's first cycle, ns.
    pub start_ns: u64,
    /// First cycle of the move.
    pub first_cycle: u64,
    /// Cycles of the move.
    pub cycles: u64,
    /// From the move's first cycle to the profile's end, s (`None`: it never ended).
    pub profile_s: Option<f64>,
    /// Cycles after the profile ended (the ones the error figures are about).
    pub settled_cycles: u64,
    /// Error = output - target over the settled cycles, rad.
    pub mean_rad: f64,
    pub sd_rad: f64,
    pub max_abs_rad: f64,
}

/// One event, as the summary lists it.
#[derive(Debug, Clone, PartialEq)]
pub struct EventLine {
    pub t_ns: u64,
    pub kind: String,
    pub message: String,
}

/// What a recording holds, for a person.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Summary {
    pub first_ns: u64,
    pub last_ns: u64,
    pub messages: u64,
    pub frames_tx: u64,
    pub frames_rx: u64,
    pub per_id: Vec<IdCount>,
    pub bitrate: u32,
    /// Bus load over the whole recording, unstuffed and worst-case stuffed (1.0 = saturated).
    pub bus_load: f64,
    pub bus_load_worst: f64,
    /// Highest bus load over one 100 ms window, worst-case stuffed.
    pub peak_bus_load_worst: f64,
    pub cycles: u64,
    /// Cycles in which at least one TPDO did not arrive.
    pub missed_cycles: u64,
    pub missed_frames: u64,
    /// Deadlines skipped because the thread overran (gaps in the cycle times).
    pub skipped_deadlines: u64,
    pub period_ns: u64,
    /// Every cycle's `compute_ns` is 0: the virtual clock of tests, no timing was measured.
    pub stepped: bool,
    pub wake_late_ns: Percentiles,
    pub compute_ns: Percentiles,
    pub events_by_kind: BTreeMap<String, u64>,
    /// Faults, EMCYs, resets and mode changes, in order.
    pub notable_events: Vec<EventLine>,
    pub moves: Vec<MoveStats>,
    /// One output-encoder count, rad (from the config), for figures in counts.
    pub count_rad: Option<f64>,
    /// Records the recorder dropped (`None`: the file was not finished, so no count was written).
    pub dropped: Option<u64>,
    /// Records lost while the recorder could not write (I/O error), where the file says.
    pub lost: Option<u64>,
    pub truncated: bool,
}

/// The file was cut short: no final counts, or rewritten by `recover` from a cut file.
fn cut_short(rec: &Recording) -> bool {
    rec.stats.is_empty() || rec.stats.get("recovered").is_some_and(|r| r == "true")
}

/// How many notable events the summary keeps.
const MAX_EVENT_LINES: usize = 200;

fn num(v: &Value) -> Option<f64> {
    v.as_f64()
}

fn bits_of(f: &Frame, worst: bool) -> u64 {
    u64::from(f.bit_length(worst))
}

/// Summarise `rec`. `bitrate` overrides the config's bus bit rate (default 1 Mbit/s).
/// `progress(done, total)` is called now and then over the messages.
pub fn summarize(rec: &Recording, bitrate: Option<u32>, progress: &mut dyn FnMut(usize, usize)) -> Summary {
    let cfg = rec.metadata.get("config_toml").and_then(|t| Config::from_toml("recording config_toml", t).ok());
    let bitrate = bitrate
        .or_else(|| cfg.as_ref().and_then(|c| c.bus.as_ref().map(|b| b.bitrate)))
        .unwrap_or(DEFAULT_BITRATE)
        .max(1);
    let mut s = Summary {
        bitrate,
        period_ns: cfg.as_ref().map_or(1_000_000, |c| c.daemon.period_ns),
        count_rad: cfg.as_ref().map(|c| c.output_count_rad()),
        dropped: rec.stats.get("dropped").and_then(|d| d.parse().ok()),
        lost: rec.stats.get("lost").and_then(|d| d.parse().ok()),
        truncated: cut_short(rec),
        messages: rec.messages.len() as u64,
        ..Summary::default()
    };
    s.first_ns = rec.messages.iter().map(|m| m.log_time).min().unwrap_or(0);
    s.last_ns = rec.messages.iter().map(|m| m.log_time).max().unwrap_or(0);
    let total = rec.messages.len();

    // Frames: per id, bus load, 100 ms windows.
    let mut per_id: BTreeMap<(u32, bool), IdCount> = BTreeMap::new();
    const WINDOW_NS: u64 = 100_000_000;
    let mut window_start = s.first_ns;
    let mut window_bits = 0u64;
    let mut peak_bits = 0u64;
    let mut bits = 0u64;
    let mut bits_worst = 0u64;
    for (i, f) in rec.frames.iter().enumerate() {
        if i.is_multiple_of(65_536) {
            progress(i, total);
        }
        let tx = f.direction == Direction::Tx;
        if tx {
            s.frames_tx += 1;
        } else {
            s.frames_rx += 1;
        }
        let (b, w) = (bits_of(&f.frame, false), bits_of(&f.frame, true));
        bits += b;
        bits_worst += w;
        let e = per_id.entry((f.frame.id, tx)).or_insert(IdCount {
            id: f.frame.id,
            direction: f.direction,
            frames: 0,
            bits: 0,
            bits_worst: 0,
        });
        e.frames += 1;
        e.bits += b;
        e.bits_worst += w;
        while f.t_ns >= window_start + WINDOW_NS {
            peak_bits = peak_bits.max(window_bits);
            window_bits = 0;
            window_start += WINDOW_NS;
        }
        window_bits += w;
    }
    peak_bits = peak_bits.max(window_bits);
    s.per_id = per_id.into_values().collect();
    let duration_s = (s.last_ns - s.first_ns) as f64 * 1e-9;
    if duration_s > 0.0 {
        s.bus_load = bits as f64 / (duration_s * f64::from(bitrate));
        s.bus_load_worst = bits_worst as f64 / (duration_s * f64::from(bitrate));
    }
    let window_s = (WINDOW_NS as f64 * 1e-9).min(duration_s.max(1e-9));
    s.peak_bus_load_worst = peak_bits as f64 / (window_s * f64::from(bitrate));

    // Cycles: counts, timing, moves.
    let mut wake = Vec::with_capacity(rec.cycles.len());
    let mut compute = Vec::with_capacity(rec.cycles.len());
    let mut last_t: Option<u64> = None;
    let mut cur: Option<MoveAcc> = None;
    for c in &rec.cycles {
        s.cycles += 1;
        let missed = c["missed_frames"].as_u64().unwrap_or(0);
        s.missed_frames += missed;
        if missed > 0 {
            s.missed_cycles += 1;
        }
        wake.push(c["wake_late_ns"].as_u64().unwrap_or(0));
        compute.push(c["compute_ns"].as_u64().unwrap_or(0));
        let t = c["t_ns"].as_u64().unwrap_or(0);
        if let Some(lt) = last_t
            && s.period_ns > 0
            && t > lt + s.period_ns
        {
            s.skipped_deadlines += (t - lt) / s.period_ns - 1;
        }
        last_t = Some(t);
        let cycle = c["cycle"].as_u64().unwrap_or(0);
        let target = num(&c["target_rad"]);
        let same = match (&cur, target) {
            (Some(m), Some(tg)) => m.target_rad.to_bits() == tg.to_bits(),
            (None, None) => true,
            _ => false,
        };
        if !same {
            if let Some(m) = cur.take() {
                s.moves.push(m.finish());
            }
            if let Some(tg) = target {
                cur = Some(MoveAcc::new(tg, t, cycle));
            }
        }
        if let Some(m) = cur.as_mut() {
            m.add(c, t);
        }
    }
    if let Some(m) = cur.take() {
        s.moves.push(m.finish());
    }
    s.stepped = !compute.is_empty() && compute.iter().all(|&c| c == 0);
    s.wake_late_ns = Percentiles::of(&mut wake);
    s.compute_ns = Percentiles::of(&mut compute);

    for e in &rec.events {
        let kind = e["kind"].as_str().unwrap_or("?").to_owned();
        *s.events_by_kind.entry(kind.clone()).or_insert(0) += 1;
        let notable = !matches!(kind.as_str(), "move_accepted" | "drives_enabled" | "drives_disabled");
        if notable && s.notable_events.len() < MAX_EVENT_LINES {
            s.notable_events.push(EventLine {
                t_ns: e["t_ns"].as_u64().unwrap_or(0),
                kind,
                message: e["message"].as_str().unwrap_or("").to_owned(),
            });
        }
    }
    progress(total, total);
    s
}

/// Accumulates one move.
struct MoveAcc {
    target_rad: f64,
    start_ns: u64,
    first_cycle: u64,
    cycles: u64,
    done_ns: Option<u64>,
    n: u64,
    sum: f64,
    sum_sq: f64,
    max_abs: f64,
}

impl MoveAcc {
    fn new(target_rad: f64, start_ns: u64, first_cycle: u64) -> Self {
        Self { target_rad, start_ns, first_cycle, cycles: 0, done_ns: None, n: 0, sum: 0.0, sum_sq: 0.0, max_abs: 0.0 }
    }

    fn add(&mut self, c: &Value, t: u64) {
        self.cycles += 1;
        let setpoint = num(&c["setpoint_rad"]);
        if self.done_ns.is_none() && setpoint.is_some_and(|sp| sp == self.target_rad) {
            self.done_ns = Some(t);
        }
        if self.done_ns.is_some()
            && let Some(y) = num(&c["output_rad"])
        {
            let e = y - self.target_rad;
            self.n += 1;
            self.sum += e;
            self.sum_sq += e * e;
            self.max_abs = self.max_abs.max(e.abs());
        }
    }

    fn finish(self) -> MoveStats {
        let n = self.n.max(1) as f64;
        let mean = self.sum / n;
        let var = (self.sum_sq / n - mean * mean).max(0.0);
        MoveStats {
            target_rad: self.target_rad,
            start_ns: self.start_ns,
            first_cycle: self.first_cycle,
            cycles: self.cycles,
            profile_s: self.done_ns.map(|d| (d - self.start_ns) as f64 * 1e-9),
            settled_cycles: self.n,
            mean_rad: if self.n == 0 { f64::NAN } else { mean },
            sd_rad: if self.n == 0 { f64::NAN } else { var.sqrt() },
            max_abs_rad: if self.n == 0 { f64::NAN } else { self.max_abs },
        }
    }
}

/// A name for a COB-ID, for people.
pub fn cob_name(id: u32) -> String {
    if id & ERR_FLAG != 0 {
        return "error frame".into();
    }
    if id & tandem_drivers::frame::EFF_FLAG != 0 {
        return "extended".into();
    }
    let Ok(std) = u16::try_from(id & tandem_drivers::frame::SFF_MASK) else { return String::new() };
    match cia301::classify(std) {
        CobKind::Nmt => "NMT".into(),
        CobKind::Sync => "SYNC".into(),
        CobKind::Emcy(n) => format!("EMCY node {n}"),
        CobKind::Tpdo { n, node } => format!("TPDO{n} node {node}"),
        CobKind::Rpdo { n, node } => format!("RPDO{n} node {node}"),
        CobKind::SdoTx(n) => format!("SDO reply node {n}"),
        CobKind::SdoRx(n) => format!("SDO request node {n}"),
        CobKind::Heartbeat(n) => format!("heartbeat node {n}"),
        CobKind::Other => "other".into(),
    }
}

fn fmt_id(id: u32) -> String {
    if id & (tandem_drivers::frame::EFF_FLAG | ERR_FLAG) != 0 {
        format!("{:08X}", id & EFF_MASK)
    } else {
        format!("{:03X}", id & tandem_drivers::frame::SFF_MASK)
    }
}

fn us(ns: u64) -> String {
    format!("{:.1}", ns as f64 * 1e-3)
}

impl fmt::Display for Summary {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let dur = (self.last_ns - self.first_ns) as f64 * 1e-9;
        writeln!(
            f,
            "duration      {dur:.3} s ({:.3} .. {:.3} s daemon clock){}",
            self.first_ns as f64 * 1e-9,
            self.last_ns as f64 * 1e-9,
            if self.truncated { ", file not finished (cut short?)" } else { "" }
        )?;
        let dropped = self.dropped.map_or("unknown".to_string(), |d| d.to_string());
        writeln!(
            f,
            "messages      {} ({} frames: {} tx, {} rx; {} cycles; {} events); recorder dropped {dropped}{}",
            self.messages,
            self.frames_tx + self.frames_rx,
            self.frames_tx,
            self.frames_rx,
            self.cycles,
            self.events_by_kind.values().sum::<u64>(),
            match self.lost {
                Some(n) if n > 0 => format!(", lost {n} to write errors"),
                _ => String::new(),
            }
        )?;
        writeln!(
            f,
            "bus load      {:.1} % (worst-case stuffing {:.1} %, peak 100 ms {:.1} %) at {} kbit/s",
            100.0 * self.bus_load,
            100.0 * self.bus_load_worst,
            100.0 * self.peak_bus_load_worst,
            self.bitrate / 1000
        )?;
        writeln!(f, "frames per id")?;
        for c in &self.per_id {
            let rate = if dur > 0.0 { c.frames as f64 / dur } else { 0.0 };
            writeln!(
                f,
                "  {:>8} {} {:<18} {:>9} frames {:>9.1}/s {:>5.1} %",
                fmt_id(c.id),
                c.direction.name(),
                cob_name(c.id),
                c.frames,
                rate,
                if dur > 0.0 { 100.0 * c.bits as f64 / (dur * f64::from(self.bitrate)) } else { 0.0 }
            )?;
        }
        writeln!(
            f,
            "cycles        {} at {} us; {} with a missing TPDO ({} TPDOs missed); {} deadlines skipped",
            self.cycles,
            us(self.period_ns),
            self.missed_cycles,
            self.missed_frames,
            self.skipped_deadlines
        )?;
        if self.stepped {
            writeln!(f, "loop timing   not measured (stepped clock)")?;
        } else {
            for (name, p) in [("wake_late_ns", self.wake_late_ns), ("compute_ns", self.compute_ns)] {
                writeln!(
                    f,
                    "{name:<13} p50 {} us, p90 {} us, p99 {} us, p99.9 {} us, max {} us",
                    us(p.p50),
                    us(p.p90),
                    us(p.p99),
                    us(p.p999),
                    us(p.max)
                )?;
            }
        }
        let kinds: Vec<String> = self.events_by_kind.iter().map(|(k, n)| format!("{k} {n}")).collect();
        writeln!(f, "events        {}", if kinds.is_empty() { "none".into() } else { kinds.join(", ") })?;
        for e in &self.notable_events {
            writeln!(f, "  {:>10.3} s  {:<16} {}", e.t_ns as f64 * 1e-9, e.kind, e.message)?;
        }
        writeln!(f, "moves         {} (error = output - target once the profile is done)", self.moves.len())?;
        let unit = self.count_rad.map_or("urad", |_| "counts");
        let scale = |x: f64| self.count_rad.map_or(x * 1e6, |c| x / c);
        writeln!(
            f,
            "  {:>3} {:>10} {:>11} {:>8} {:>9} {:>10} {:>10} {:>10}  ({unit})",
            "#", "start s", "target deg", "cycles", "profile s", "mean", "sd", "max |e|"
        )?;
        for (i, m) in self.moves.iter().enumerate() {
            writeln!(
                f,
                "  {:>3} {:>10.3} {:>11.4} {:>8} {:>9} {:>10.2} {:>10.2} {:>10.2}",
                i + 1,
                m.start_ns as f64 * 1e-9,
                m.target_rad.to_degrees(),
                m.cycles,
                m.profile_s.map_or("never".into(), |p| format!("{p:.3}")),
                scale(m.mean_rad),
                scale(m.sd_rad),
                scale(m.max_abs_rad)
            )?;
        }
        Ok(())
    }
}

// ---------------------------------------------------------------------------------------------
// Verify

/// A clock that starts where the recording started and jumps to each deadline, and that the
/// [`ReplayBus`] reads to know which recorded frames have "arrived".
#[derive(Debug, Clone)]
pub struct ReplayClock {
    now_ns: Arc<AtomicU64>,
    /// Run cycles that woke late in the recording: cycle number -> deadlines it skipped, and
    /// the period, so the replay wakes as late (its deadlines, and what depends on them such
    /// as the output's speed, then follow the run's).
    skips: std::collections::HashMap<u64, u64>,
    period_ns: u64,
    pending_skip: u64,
}

impl ReplayClock {
    pub fn new(start_ns: u64) -> Self {
        Self { now_ns: Arc::new(AtomicU64::new(start_ns)), skips: Default::default(), period_ns: 0, pending_skip: 0 }
    }

    /// Wake `skipped_deadlines` periods late in the cycles whose record says so.
    pub fn with_skips(mut self, rec: &Recording, period_ns: u64) -> Self {
        self.period_ns = period_ns;
        self.skips = rec
            .cycles
            .iter()
            .filter_map(|c| Some((c["cycle"].as_u64()?, c.get("skipped_deadlines")?.as_u64()?)))
            .filter(|(_, k)| *k > 0)
            .collect();
        self
    }
}

impl Clock for ReplayClock {
    fn now_ns(&self) -> u64 {
        self.now_ns.load(Ordering::Relaxed)
    }
    fn wait_until(&mut self, t_ns: u64) {
        let late = std::mem::take(&mut self.pending_skip) * self.period_ns;
        self.now_ns.fetch_max(t_ns + late, Ordering::Relaxed);
    }
    fn entering_cycle(&mut self, cycle: u64) {
        self.pending_skip = self.skips.get(&cycle).copied().unwrap_or(0);
    }
    fn is_stepped(&self) -> bool {
        true
    }
}

/// A bus that plays back recorded received frames. `recv` hands out the next recorded rx frame
/// once the clock has reached the time it was handled (plus `slack_ns`: a period less 1 ns for
/// real-time recordings, whose frames were handled some time after the cycle's deadline).
/// `send` accepts everything: what was sent is compared in the record stream.
#[derive(Debug)]
pub struct ReplayBus {
    rx: Vec<RecordedFrame>,
    next: usize,
    /// Sends the recorded run's bus refused, in order: (time, frame, why).
    refused: Vec<(u64, Frame, SendError)>,
    next_refused: usize,
    /// For real-time recordings: rx frame `i` is handed out once this many frames have been
    /// sent (the ones the run had sent before it handled that frame), whatever the time.
    gate: Option<Vec<u64>>,
    /// With `gate`: a frame must also be due by time (stepped recordings).
    gate_and_time: bool,
    /// Frames sent so far (refused ones included), without the daemon's heartbeat (`skip_id`).
    sent: u64,
    skip_id: Option<u32>,
    now_ns: Arc<AtomicU64>,
    slack_ns: u64,
    stop: Arc<AtomicBool>,
}

impl ReplayBus {
    pub fn new(rx: Vec<RecordedFrame>, clock: &ReplayClock, slack_ns: u64, stop: Arc<AtomicBool>) -> Self {
        Self {
            rx,
            next: 0,
            refused: Vec::new(),
            next_refused: 0,
            gate: None,
            gate_and_time: false,
            sent: 0,
            skip_id: None,
            now_ns: Arc::clone(&clock.now_ns),
            slack_ns,
            stop,
        }
    }

    /// Refuse these sends as the recorded run's bus did: the next refused frame, once the
    /// clock has reached its time (less the slack), is answered with its error again.
    pub fn with_refused_sends(mut self, refused: Vec<(u64, Frame, SendError)>) -> Self {
        self.refused = refused;
        self
    }

    /// Hand out received frames in the order the run handled them relative to what it sent,
    /// instead of by time: `gate[i]` frames (not counting `skip_id`, the daemon's heartbeat,
    /// whose phase follows when the thread woke) must have been sent before rx frame `i`. A
    /// real-time run handles a frame after a late wake-up in the cycle it woke in, which the
    /// cycle grid of the replay cannot tell.
    pub fn with_send_order(mut self, gate: Vec<u64>, skip_id: Option<u32>) -> Self {
        self.gate = Some(gate);
        self.skip_id = skip_id;
        self
    }

    /// With [`ReplayBus::with_send_order`]: hand a frame out only once it is due by time too.
    /// A stepped run takes the frames that came after the last window before it sends the
    /// SYNC, and this cycle's TPDOs after, at the same time stamp: only the order of sends and
    /// receives tells them apart.
    pub fn in_time_too(mut self) -> Self {
        self.gate_and_time = true;
        self
    }

    /// Recorded frames not handed out yet.
    pub fn remaining(&self) -> usize {
        self.rx.len() - self.next
    }
}

impl CanBus for ReplayBus {
    fn send(&mut self, frame: &Frame) -> Result<(), BusError> {
        let now = self.now_ns.load(Ordering::Relaxed);
        match self.refused.get(self.next_refused) {
            Some(&(t_ns, f, why)) if f == *frame && t_ns <= now.saturating_add(self.slack_ns) => {
                self.next_refused += 1;
                if self.skip_id != Some(frame.id) {
                    self.sent += 1;
                }
                Err(match why {
                    SendError::TxQueueFull => BusError::TxQueueFull(f),
                    SendError::BusOff => BusError::BusOff,
                    SendError::Other => BusError::Io { iface: "replay".into(), errno: 0 },
                })
            }
            _ => {
                if self.skip_id != Some(frame.id) {
                    self.sent += 1;
                }
                Ok(())
            }
        }
    }

    fn recv(&mut self, _deadline_ns: u64) -> Result<Option<Received>, BusError> {
        if self.stop.load(Ordering::Relaxed) {
            return Ok(None);
        }
        let now = self.now_ns.load(Ordering::Relaxed);
        let in_time = |f: &RecordedFrame| f.t_ns <= now.saturating_add(self.slack_ns);
        let due = |i: usize, f: &RecordedFrame| match &self.gate {
            Some(g) => g.get(i).is_some_and(|&n| n <= self.sent) && (!self.gate_and_time || in_time(f)),
            None => in_time(f),
        };
        match self.rx.get(self.next) {
            Some(f) if due(self.next, f) => {
                self.next += 1;
                Ok(Some(Received { frame: f.frame, timestamp_ns: f.kernel_ts_ns }))
            }
            _ => Ok(None),
        }
    }
}

/// Where replay found the recording and the re-run apart.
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
struct Plan {
    /// Commands to queue before the cycle of the key.
    commands: BTreeMap<u64, Vec<Command>>,
    /// The last cycle number recorded.
    last_cycle: Option<u64>,
    /// Frames follow the last cycle record: the run shut down.
    shutdown: bool,
}

fn mode_from_message(msg: &str) -> Option<Mode> {
    let name = msg.strip_prefix("mode is now ")?;
    [Mode::Single, Mode::Preload, Mode::PreloadBias].into_iter().find(|m| m.name() == name)
}

fn plan(rec: &Recording, notes: &mut Vec<String>) -> Plan {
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
fn normalized(topic: &str, data: &[u8], exactness: Exactness) -> Result<Value, String> {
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
fn first_difference(path: &str, a: &Value, b: &Value) -> Option<(String, String, String)> {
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
fn is_recorder_event(topic: &str, data: &[u8]) -> bool {
    #[derive(serde::Deserialize)]
    struct Kind<'a> {
        kind: &'a str,
    }
    topic == TOPIC_EVENTS && serde_json::from_slice::<Kind<'_>>(data).is_ok_and(|k| EventKind::from_recorder(k.kind))
}

/// A `/can/send_errors` message back as (time, frame, why).
fn decode_send_error(data: &[u8]) -> Option<(u64, Frame, SendError)> {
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
    let f = recording::decode_frame(v.to_string().as_bytes()).ok()?;
    Some((f.t_ns, f.frame, why))
}

fn is_master_heartbeat(topic: &str, data: &[u8], master_hb: u32) -> bool {
    topic == TOPIC_FRAMES
        && recording::decode_frame(data).is_ok_and(|f| f.direction == Direction::Tx && f.frame.id == master_hb)
}

fn topic_name(ch: recorder::ChannelIndex) -> &'static str {
    match ch {
        recorder::ChannelIndex::Frames => TOPIC_FRAMES,
        recorder::ChannelIndex::Cycle => TOPIC_CYCLE,
        recorder::ChannelIndex::Events => TOPIC_EVENTS,
        recorder::ChannelIndex::Commands => TOPIC_COMMANDS,
        recorder::ChannelIndex::SendErrors => TOPIC_SEND_ERRORS,
        recorder::ChannelIndex::Api => recorder::TOPIC_API,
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
        None => rec.metadata.get("config_toml").cloned().ok_or(ReplayError::NoConfig)?,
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
        .filter(|(_, m)| m.topic != recorder::TOPIC_API)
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
                    && recording::decode_frame(&m.data).is_ok_and(|f| {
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
    let mut bus = ReplayBus::new(rx, &clock, slack, Arc::clone(&stop)).with_refused_sends(refused);
    // Received frames go back in the order the run handled them relative to its sends (and, for
    // a stepped recording, not before their time).
    // A refused send counts as a send on both sides: the run tried it at that point.
    let mut gate = Vec::new();
    let mut sent = 0u64;
    for m in &rec.messages {
        if m.topic == TOPIC_FRAMES
            && let Ok(f) = recording::decode_frame(&m.data)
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
    let (mut sink, mut consumer) = recorder::memory_sink(4096);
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
        let Ok((ch, t_ns)) = enc.encode(&record, &mut buf) else { continue };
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

// ---------------------------------------------------------------------------------------------
// Exports

/// Writes every frame as a candump log line, `(secs.micros) IFACE ID#DATA`, which can-utils'
/// `canplayer` plays back. Times are the daemon clock. 11-bit ids have 3 hex digits, 29-bit ids
/// and error frames 8 (error frames with the CAN_ERR_FLAG bit), remote frames `ID#R` and their
/// length. Returns the number of lines.
pub fn export_candump(rec: &Recording, iface: &str, out: &mut dyn Write) -> io::Result<u64> {
    let mut n = 0;
    for f in &rec.frames {
        writeln!(out, "{}", candump_line(f, iface))?;
        n += 1;
    }
    Ok(n)
}

/// One candump log line (without the newline).
pub fn candump_line(f: &RecordedFrame, iface: &str) -> String {
    let mut s = format!("({}.{:06}) {iface} ", f.t_ns / 1_000_000_000, (f.t_ns % 1_000_000_000) / 1000);
    let fr = &f.frame;
    if fr.is_error() {
        s.push_str(&format!("{:08X}#", ERR_FLAG | (fr.id & EFF_MASK)));
    } else {
        s.push_str(&fmt_id(fr.id));
        s.push('#');
    }
    if fr.is_remote() {
        s.push('R');
        if fr.len > 0 {
            s.push_str(&fr.len.min(8).to_string());
        }
    } else {
        for b in fr.payload() {
            s.push_str(&format!("{b:02X}"));
        }
    }
    s
}

fn csv_num(v: &Value) -> String {
    match v {
        Value::Null => String::new(),
        Value::String(s) => s.clone(),
        other => other.to_string(),
    }
}

const DRIVE_FIELDS: [&str; 7] =
    ["position_rad", "reference_rad", "eps_rad", "torque_cmd_nm", "torque_actual_nm", "state", "fresh"];
const CYCLE_FIELDS: [&str; 17] = [
    "cycle",
    "t_ns",
    "wake_late_ns",
    "compute_ns",
    "mode",
    "axis_state",
    "target_rad",
    "setpoint_rad",
    "output_rad",
    "delta_rad",
    "missed_frames",
    "torque_difference_nm",
    "backlash_crossings",
    "preload_torque_nm",
    "preload_loss_w",
    "preload_energy_j",
    "ramping",
];

/// Writes one CSV row per cycle record: the cycle fields, then `d0_position_rad`.. per drive.
/// Numbers are written as recorded (exact), a non-finite number as an empty cell. Returns rows.
pub fn export_csv(rec: &Recording, out: &mut dyn Write) -> io::Result<u64> {
    let n_drives = rec.cycles.iter().map(|c| c["drives"].as_array().map_or(0, Vec::len)).max().unwrap_or(0);
    let mut header: Vec<String> = CYCLE_FIELDS.iter().map(|s| (*s).to_owned()).collect();
    for i in 0..n_drives {
        header.extend(DRIVE_FIELDS.iter().map(|f| format!("d{i}_{f}")));
    }
    writeln!(out, "{}", header.join(","))?;
    let mut rows = 0;
    let mut line = String::new();
    for c in &rec.cycles {
        line.clear();
        for (k, f) in CYCLE_FIELDS.iter().enumerate() {
            if k > 0 {
                line.push(',');
            }
            line.push_str(&csv_num(&c[*f]));
        }
        for i in 0..n_drives {
            for f in DRIVE_FIELDS {
                line.push(',');
                line.push_str(&csv_num(&c["drives"][i][f]));
            }
        }
        writeln!(out, "{line}")?;
        rows += 1;
    }
    Ok(rows)
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_are_nearest_rank() {
        let mut v: Vec<u64> = (1..=1000).collect();
        let p = Percentiles::of(&mut v);
        assert_eq!((p.p50, p.p90, p.p99, p.p999, p.max), (500, 900, 990, 999, 1000));
        assert_eq!(Percentiles::of(&mut []), Percentiles::default());
    }

    #[test]
    fn candump_lines_have_six_fractional_digits() {
        let f = RecordedFrame {
            t_ns: 12_000_345_678,
            direction: Direction::Tx,
            frame: Frame::new(0x123, &[0xDE, 0xAD, 0xBE, 0xEF]).unwrap(),
            kernel_ts_ns: None,
        };
        assert_eq!(candump_line(&f, "can0"), "(12.000345) can0 123#DEADBEEF");
        let sync = RecordedFrame { frame: Frame::new(0x80, &[]).unwrap(), ..f };
        assert_eq!(candump_line(&sync, "vcan0"), "(12.000345) vcan0 080#");
        let ext =
            RecordedFrame { frame: Frame::from_raw(tandem_drivers::frame::EFF_FLAG | 0x1234567, &[1]).unwrap(), ..f };
        assert_eq!(candump_line(&ext, "can0"), "(12.000345) can0 01234567#01");
    }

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
