//! The cross-check: the wire (`candump -L`) against the daemon's MCAP recording.
//!
//! The wire is split by direction as the daemon sees it:
//! - tx: the identifiers only the daemon sends (NMT 0x000, SYNC 0x080, RPDO1 0x200+n, SDO
//!   requests 0x600+n, its heartbeat 0x700+own id);
//! - rx: what the daemon's kernel filters accept (`tandem_daemon::cycle::cob::receive_filters`, the
//!   list tandemd gives its socket: 0x080/0x180/0x580/0x700 + drive, 0x080/0x280/0x580/0x700 +
//!   encoder) plus error frames (its socket asks for every error class);
//! - everything else is for other nodes: the kernel drops it before the daemon, so it must not
//!   be in the recording.
//!
//! Each recorded frame is matched in order to the next equal wire frame of its direction (same
//! identifier, flags, length and data). Unmatched wire frames are *missing*, except rx frames
//! from before the daemon's first frame or after its last (its socket was not open or no longer
//! read) and, for a killed daemon, frames after the last closed MCAP chunk (*after the cut*).
//! Unmatched recorded frames are *extra*. Matched rx frames must carry a kernel timestamp equal
//! to candump's (the kernel stamps the frame once; candump prints microseconds).

use tandem_daemon::config::Config;
use tandem_daemon::recording::RecordedFrame;
use tandem_daemon::telemetry::Direction;
use tandem_drivers::{Frame, IdFilter};

use crate::candump::{WireFrame, show};

/// How far ahead of the last match a recorded frame is looked for on the wire.
const LOOKAHEAD: usize = 256;

/// The identifiers of one axis, seen from the daemon.
#[derive(Debug, Clone)]
pub struct AxisIds {
    tx: Vec<u32>,
    rx: Vec<IdFilter>,
}

impl AxisIds {
    pub fn from_config(cfg: &Config) -> Self {
        Self { tx: tandem_daemon::cycle::cob::transmit_ids(cfg), rx: tandem_daemon::cycle::cob::receive_filters(cfg) }
    }

    /// Direction of a wire frame for the daemon; `None` = for other nodes (kernel-filtered).
    pub fn direction(&self, f: &Frame) -> Option<Direction> {
        if f.is_error() {
            return Some(Direction::Rx);
        }
        if let Some(id) = f.standard_id()
            && self.tx.contains(&u32::from(id))
        {
            return Some(Direction::Tx);
        }
        self.rx.iter().any(|flt| flt.matches(f)).then_some(Direction::Rx)
    }

    /// True for the frames the daemon sends.
    pub fn is_tx(&self, f: &Frame) -> bool {
        self.direction(f) == Some(Direction::Tx)
    }
}

/// Whether the recording was finished, or cut short by a kill.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Ending {
    Finished,
    Killed,
}

/// The outcome of one comparison.
#[derive(Debug, Default, Clone)]
pub struct Report {
    pub wire: usize,
    pub wire_tx: usize,
    pub wire_rx: usize,
    pub wire_other: usize,
    pub recorded: usize,
    pub recorded_tx: usize,
    pub recorded_rx: usize,
    pub matched: usize,
    pub missing: usize,
    pub extra: usize,
    /// rx frames on the wire before the daemon's first frame or after its last.
    pub outside: usize,
    /// Wire frames after the last recorded one of their direction, for a killed daemon.
    pub after_cut: usize,
    /// rx frames after the last one the daemon read, within [`UNDELIVERED_TAIL_NS`] before its
    /// last frame: enqueued but not yet delivered to its socket when it stopped reading.
    pub undelivered_tail: usize,
    pub rx_without_timestamp: usize,
    pub timestamp_mismatch: usize,
    /// Recorded frames whose identifier the kernel filters should have dropped.
    pub recorded_other: usize,
    /// The first few problems, described.
    pub problems: Vec<String>,
    /// Extra frames with an equal frame on the wire beyond the lookahead (the match lost its
    /// place after a gap in the recording, rather than a frame the wire never had).
    pub extra_further_on: usize,
    /// Wire index of the first unmatched wire frame (missing), if any.
    pub first_missing: Option<usize>,
}

impl Report {
    pub fn ok(&self) -> bool {
        self.missing == 0
            && self.extra == 0
            && self.rx_without_timestamp == 0
            && self.timestamp_mismatch == 0
            && self.recorded_other == 0
            && self.matched > 0
    }

    /// The one-line summary: `N frames on the wire, M in the recording, 0 missing, 0 extra`.
    pub fn line(&self) -> String {
        let mut s = format!(
            "{} frames on the wire, {} in the recording, {} missing, {} extra \
             (wire: {} from the daemon, {} for it, {} for other nodes; {} outside the daemon's lifetime",
            self.wire,
            self.recorded,
            self.missing,
            self.extra,
            self.wire_tx,
            self.wire_rx,
            self.wire_other,
            self.outside
        );
        if self.after_cut > 0 {
            s.push_str(&format!(", {} after the last closed chunk", self.after_cut));
        }
        if self.undelivered_tail > 0 {
            s.push_str(&format!(
                ", {} rx after the last one it read and within {} ms of its last frame (not yet delivered to its socket \
                 when it stopped reading)",
                self.undelivered_tail,
                UNDELIVERED_TAIL_NS / 1_000_000
            ));
        }
        if self.extra_further_on > 0 {
            s.push_str(&format!(
                "; {} of the extra have an equal frame further on the wire, past the {LOOKAHEAD}-frame lookahead",
                self.extra_further_on
            ));
        }
        s.push_str(&format!(
            "; recording: {} tx, {} rx, {} with a timestamp differing from candump's)",
            self.recorded_tx, self.recorded_rx, self.timestamp_mismatch
        ));
        s
    }
}

/// How long before the daemon's last frame an rx frame on the wire may be one its socket never
/// got before the daemon stopped reading. candump's time stamp is taken when the kernel queues
/// a frame for the network stack (netdev_tstamp_prequeue); the stack's softirq then delivers it
/// to every socket, and in a loaded VM the real-time processes starve that softirq for tens of
/// ms. At the end of a run, frames queued before the daemon's last read then reach its socket
/// after it: seen as 3 heartbeats 35 ms before the daemon's last SYNC in a loaded run. The
/// backlog is FIFO, so every rx frame before one the daemon did read must be in the recording;
/// only the tail after its last read is excused, and only this close to its end.
pub const UNDELIVERED_TAIL_NS: u64 = 300_000_000;

/// Compares `wire` (already cut at the end of the scenario) with the recorded frames.
pub fn compare(ids: &AxisIds, wire: &[WireFrame], recorded: &[RecordedFrame], ending: Ending) -> Report {
    let mut r = Report { wire: wire.len(), recorded: recorded.len(), ..Report::default() };
    let problem = |r: &mut Report, p: String| {
        if r.problems.len() < 8 {
            r.problems.push(p);
        }
    };
    // Wire positions per direction.
    let mut wire_dir: [Vec<usize>; 2] = [Vec::new(), Vec::new()];
    for (i, w) in wire.iter().enumerate() {
        match ids.direction(&w.frame) {
            Some(Direction::Tx) => wire_dir[0].push(i),
            Some(Direction::Rx) => wire_dir[1].push(i),
            None => r.wire_other += 1,
        }
    }
    r.wire_tx = wire_dir[0].len();
    r.wire_rx = wire_dir[1].len();
    let first_tx = wire_dir[0].first().copied().unwrap_or(usize::MAX);
    let last_tx = wire_dir[0].last().copied().unwrap_or(0);

    for (k, dir) in [Direction::Tx, Direction::Rx].into_iter().enumerate() {
        let rec: Vec<&RecordedFrame> = recorded.iter().filter(|f| f.direction == dir).collect();
        match dir {
            Direction::Tx => r.recorded_tx = rec.len(),
            Direction::Rx => r.recorded_rx = rec.len(),
        }
        let positions = &wire_dir[k];
        let mut matched = vec![false; positions.len()];
        let mut cursor = 0usize;
        let mut last_match: Option<usize> = None;
        for f in &rec {
            if ids.direction(&f.frame).is_none_or(|d| d != dir) {
                r.recorded_other += 1;
            }
            // The first rx frame may come after any number of frames the daemon never saw.
            let window = if last_match.is_none() { positions.len() } else { LOOKAHEAD };
            let end = (cursor + window).min(positions.len());
            // Identical frames repeat (heartbeats): where the recording has the kernel's
            // timestamp, prefer the wire frame that carries the same one.
            let same_time =
                |j: usize| f.kernel_ts_ns.is_some_and(|ts| (ts / 1000).abs_diff(wire[positions[j]].t_ns / 1000) <= 1);
            let found = (cursor..end)
                .find(|&j| wire[positions[j]].frame == f.frame && same_time(j))
                .or_else(|| (cursor..end).find(|&j| wire[positions[j]].frame == f.frame));
            match found {
                Some(j) => {
                    matched[j] = true;
                    last_match = Some(j);
                    cursor = j + 1;
                    r.matched += 1;
                    if dir == Direction::Rx {
                        let wire_us = wire[positions[j]].t_ns / 1000;
                        match f.kernel_ts_ns {
                            None => r.rx_without_timestamp += 1,
                            Some(ts) if (ts / 1000).abs_diff(wire_us) > 1 => {
                                r.timestamp_mismatch += 1;
                                let p = format!(
                                    "rx {}: kernel timestamp {} us, candump {} us",
                                    show(&f.frame),
                                    ts / 1000,
                                    wire_us
                                );
                                problem(&mut r, p);
                            }
                            Some(_) => {}
                        }
                    }
                }
                None => {
                    r.extra += 1;
                    let near = positions.get(cursor).map_or("nothing".to_string(), |&p| show(&wire[p].frame));
                    // Beyond the lookahead, the same frame may still be on the wire: the match
                    // lost its place (the recording skipped more than LOOKAHEAD frames, e.g.
                    // records its recorder dropped). Said, not counted differently.
                    let further = (end..positions.len()).find(|&j| wire[positions[j]].frame == f.frame);
                    if further.is_some() {
                        r.extra_further_on += 1;
                    }
                    let where_else = further.map_or("; nowhere on the wire after the last match".to_string(), |j| {
                        format!(
                            "; an equal frame is on the wire {} frames of its direction further on, line {}",
                            j - cursor,
                            positions[j] + 1
                        )
                    });
                    let p = format!(
                        "{} {} is in the recording but not on the wire (next on the wire: {near}{where_else})",
                        dir.name(),
                        show(&f.frame)
                    );
                    problem(&mut r, p);
                }
            }
        }
        let last_tx_ns = wire.get(last_tx).map_or(0, |w| w.t_ns);
        for (j, &pos) in positions.iter().enumerate() {
            if matched[j] {
                continue;
            }
            let rx = dir == Direction::Rx;
            if rx && pos < first_tx {
                r.outside += 1;
            } else if ending == Ending::Killed && last_match.is_none_or(|m| j > m) {
                r.after_cut += 1;
            } else if rx && ending == Ending::Finished && pos > last_tx {
                r.outside += 1;
            } else if rx
                && ending == Ending::Finished
                && last_match.is_some_and(|m| j > m)
                && last_tx_ns.saturating_sub(wire[pos].t_ns) <= UNDELIVERED_TAIL_NS
            {
                r.undelivered_tail += 1;
            } else {
                r.missing += 1;
                r.first_missing = Some(r.first_missing.map_or(pos, |m| m.min(pos)));
                let p = format!(
                    "{} {} (wire line {}) is on the wire but not in the recording",
                    dir.name(),
                    show(&wire[pos].frame),
                    pos + 1
                );
                problem(&mut r, p);
            }
        }
    }
    r
}

/// The wire around the first missing frame, one line per frame: its line number, time from
/// the first frame, direction for the daemon and the frame; and the recording's frames of the
/// same stretch of time (by kernel timestamp for rx, send time for tx is on another clock).
pub fn context(
    ids: &AxisIds,
    wire: &[WireFrame],
    recorded: &[RecordedFrame],
    r: &Report,
    before: usize,
    after: usize,
) -> Vec<String> {
    let Some(m) = r.first_missing else { return Vec::new() };
    let t0 = wire.first().map_or(0, |w| w.t_ns);
    let from = m.saturating_sub(before);
    let to = (m + after).min(wire.len());
    let mut out = vec![format!(
        "the wire around the first missing frame (line {}); the recording has {} rx frames with a kernel timestamp in that span",
        m + 1,
        recorded
            .iter()
            .filter(|f| f.kernel_ts_ns.is_some_and(|k| k >= wire[from].t_ns && k <= wire[to - 1].t_ns))
            .count()
    )];
    for (i, w) in wire.iter().enumerate().take(to).skip(from) {
        let dir = ids.direction(&w.frame).map_or("other", |d| d.name());
        out.push(format!(
            "{}{:>7} {:10.3} ms {:<5} {}",
            if i == m { ">" } else { " " },
            i + 1,
            (w.t_ns - t0) as f64 * 1e-6,
            dir,
            show(&w.frame)
        ));
    }
    out
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)]
    use super::*;
    use tandem_daemon::config::EMBEDDED_SIM_TOML;

    fn ids() -> AxisIds {
        AxisIds::from_config(&Config::from_toml("sim.toml", EMBEDDED_SIM_TOML).unwrap())
    }

    fn w(t_us: u64, id: u16, data: &[u8]) -> WireFrame {
        WireFrame { t_ns: t_us * 1000, frame: Frame::new(id, data).unwrap() }
    }

    fn rec(w: &WireFrame, dir: Direction) -> RecordedFrame {
        let kernel_ts_ns = (dir == Direction::Rx).then_some(w.t_ns + 123);
        RecordedFrame { t_ns: 0, direction: dir, frame: w.frame, kernel_ts_ns }
    }

    fn wire() -> Vec<WireFrame> {
        vec![
            w(1, 0x701, &[0]),
            w(2, 0x000, &[0x80, 1]),
            w(3, 0x080, &[]),
            w(4, 0x185, &[1]),
            w(5, 0x181, &[0x27, 0, 1, 2, 3, 4, 5, 6]),
            w(6, 0x201, &[0x0F, 0, 1, 0]),
            w(7, 0x77F, &[5]),
            w(8, 0x702, &[5]),
        ]
    }

    fn full(wire: &[WireFrame]) -> Vec<RecordedFrame> {
        let ids = ids();
        wire.iter()
            .filter_map(|f| ids.direction(&f.frame).map(|d| rec(f, d)))
            .filter(|r| r.frame.raw_id() != 0x701 && r.frame.raw_id() != 0x702)
            .collect()
    }

    #[test]
    fn a_faithful_recording_passes() {
        let wire = wire();
        let r = compare(&ids(), &wire, &full(&wire), Ending::Finished);
        assert!(r.ok(), "{r:?}");
        assert_eq!((r.wire, r.wire_other, r.outside, r.matched), (8, 1, 2, 5));
    }

    #[test]
    fn a_changed_byte_is_one_missing_and_one_extra() {
        let wire = wire();
        let mut recorded = full(&wire);
        recorded[2].frame.data[1] ^= 0xFF;
        let r = compare(&ids(), &wire, &recorded, Ending::Finished);
        assert!(!r.ok());
        assert_eq!((r.missing, r.extra), (1, 1), "{r:?}");
    }

    #[test]
    fn a_frame_for_another_node_in_the_recording_fails() {
        let wire = wire();
        let mut recorded = full(&wire);
        recorded.push(rec(&wire[3], Direction::Rx));
        let r = compare(&ids(), &wire, &recorded, Ending::Finished);
        assert_eq!((r.extra, r.recorded_other), (1, 1), "{r:?}");
    }

    #[test]
    fn only_rx_after_the_last_read_and_close_to_the_end_is_an_undelivered_tail() {
        let ids = ids();
        let ms = 1000;
        // SYNC, TPDO (read), a heartbeat 35 ms before the daemon's last SYNC: not read.
        let wire = vec![
            w(0, 0x080, &[]),
            w(1, 0x181, &[0x27, 0, 1, 2, 3, 4, 5, 6]),
            w(10 * ms, 0x701, &[5]),
            w(45 * ms, 0x080, &[]),
        ];
        let recorded = vec![rec(&wire[0], Direction::Tx), rec(&wire[1], Direction::Rx), rec(&wire[3], Direction::Tx)];
        let r = compare(&ids, &wire, &recorded, Ending::Finished);
        assert!(r.ok() && r.undelivered_tail == 1, "{r:?}");
        assert!(r.line().contains("1 rx after the last one it read"), "{}", r.line());
        // The same heartbeat 400 ms before the end: the daemon stopped reading too early.
        let mut late = wire.clone();
        late[3].t_ns = 410 * ms * 1000;
        let recorded = vec![rec(&late[0], Direction::Tx), rec(&late[1], Direction::Rx), rec(&late[3], Direction::Tx)];
        let r = compare(&ids, &late, &recorded, Ending::Finished);
        assert_eq!((r.missing, r.undelivered_tail), (1, 0), "{r:?}");
        // A heartbeat before a frame the daemon did read is never excused.
        let mid =
            vec![w(0, 0x080, &[]), w(1, 0x701, &[5]), w(2, 0x181, &[0x27, 0, 1, 2, 3, 4, 5, 6]), w(3, 0x080, &[])];
        let recorded = vec![rec(&mid[0], Direction::Tx), rec(&mid[2], Direction::Rx), rec(&mid[3], Direction::Tx)];
        let r = compare(&ids, &mid, &recorded, Ending::Finished);
        assert_eq!((r.missing, r.undelivered_tail), (1, 0), "{r:?}");
    }

    #[test]
    fn a_killed_daemon_may_lose_the_tail_but_not_the_middle() {
        let wire = wire();
        let recorded = full(&wire);
        let r = compare(&ids(), &wire, &recorded[..2], Ending::Killed);
        assert!(r.ok(), "{r:?}");
        assert_eq!((r.after_cut, r.outside), (4, 1));
        let mut gap = recorded.clone();
        gap.remove(1);
        assert!(!compare(&ids(), &wire, &gap, Ending::Killed).ok());
    }

    #[test]
    fn an_extra_frame_past_the_lookahead_is_told_apart_from_one_the_wire_never_had() {
        // 300 SYNCs, then an SDO request; the recording lost all but the first SYNC.
        let mut wire: Vec<WireFrame> = (0..300).map(|k| w(k, 0x080, &[])).collect();
        wire.push(w(400, 0x601, &[0x23, 0x16, 0x10, 1, 0, 0, 0, 0]));
        let recorded = vec![rec(&wire[0], Direction::Tx), rec(&wire[300], Direction::Tx)];
        let r = compare(&ids(), &wire, &recorded, Ending::Finished);
        assert_eq!((r.extra, r.extra_further_on, r.missing), (1, 1, 300), "{r:?}");
        assert!(!r.ok());
        let mut never = recorded.clone();
        never[1].frame.data[4] = 9;
        let r = compare(&ids(), &wire, &never, Ending::Finished);
        assert_eq!((r.extra, r.extra_further_on), (1, 0), "{r:?}");
    }

    #[test]
    fn timestamps_must_agree() {
        let wire = wire();
        let mut recorded = full(&wire);
        let rx = recorded.iter_mut().find(|f| f.direction == Direction::Rx).unwrap();
        rx.kernel_ts_ns = Some(rx.kernel_ts_ns.unwrap() + 5000);
        assert_eq!(compare(&ids(), &wire, &recorded, Ending::Finished).timestamp_mismatch, 1);
        let rx = recorded.iter_mut().find(|f| f.direction == Direction::Rx).unwrap();
        rx.kernel_ts_ns = None;
        assert_eq!(compare(&ids(), &wire, &recorded, Ending::Finished).rx_without_timestamp, 1);
    }
}
