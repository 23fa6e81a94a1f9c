//! The connection's streams: the sampler that fans telemetry and events out to subscribers,
//! the watchdog gate, and the bounded line reader. None of it waits on the control thread.

use std::cell::RefCell;
use std::io;
use std::rc::Rc;
use std::time::Duration;

use serde_json::Value;
use tokio::io::{AsyncBufRead, AsyncBufReadExt};

use super::server::Shared;
use super::views::events_between;
use crate::telemetry::{DeviceIdentity, MAX_DRIVES, StatusSnapshot};

/// Samples every axis's latest snapshot once per cycle (at most once per ms) while anyone
/// subscribes, and fans telemetry and events out to the subscribers' queues without waiting.
/// With several axes, each message names its axis; a subscription to every axis gets one
/// telemetry message per axis at its rate, paced by the first axis's time.
pub(super) async fn sampler(shared: Rc<RefCell<Shared>>, wake: Rc<tokio::sync::Notify>) {
    let period_ns = shared.borrow().settings.period_ns.max(1_000_000);
    let mut interval = tokio::time::interval(Duration::from_nanos(period_ns));
    interval.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let n = shared.borrow().axes.len();
    let mut prev: Vec<Option<StatusSnapshot>> = vec![None; n];
    loop {
        if shared.borrow().subscribers.is_empty() {
            prev.iter_mut().for_each(|p| *p = None);
            wake.notified().await;
            continue;
        }
        interval.tick().await;
        let mut guard = shared.borrow_mut();
        let s = &mut *guard;
        let several = s.several();
        let nows: Vec<StatusSnapshot> = s.axes.iter_mut().map(|a| *a.status.read()).collect();
        // Which axes moved on since the last sample (an axis whose cycle did not has nothing new).
        let moved: Vec<Option<StatusSnapshot>> = prev
            .iter_mut()
            .zip(&nows)
            .map(|(p, now)| p.replace(*now).filter(|before| before.cycle != now.cycle))
            .collect();
        let half_cycle = s.settings.period_ns / 2;
        // Whose telemetry is due: paced by its axis's time (every axis: the first's).
        let due: Vec<bool> = s
            .subscribers
            .iter_mut()
            .map(|sub| {
                let pace = sub.axis.unwrap_or(0);
                let Some(p) = sub.period_ns else { return false };
                if moved[pace].is_none() || nows[pace].t_ns + half_cycle < sub.next_due_ns {
                    return false;
                }
                // At most one early message after a stall; the long-run rate stays the one asked.
                sub.next_due_ns = (sub.next_due_ns + p).max(nows[pace].t_ns + p / 2);
                true
            })
            .collect();
        for (i, a) in s.axes.iter().enumerate() {
            let (Some(before), now) = (moved[i], &nows[i]) else { continue };
            // `"axis":"name",` before the payload, with several axes.
            let tag = if several { format!("\"axis\":{},", Value::String(a.name.clone())) } else { String::new() };
            let events: Vec<String> = events_between(&before, now).iter().map(Value::to_string).collect();
            let mut status_text: Option<String> = None;
            for (sub, due) in s.subscribers.iter_mut().zip(&due) {
                if sub.axis.is_some_and(|x| x != i) {
                    continue;
                }
                if sub.events {
                    for e in &events {
                        let line =
                            format!("{{\"id\":{},\"dropped\":{},{tag}\"event\":{e}}}\n", sub.id_json, sub.dropped);
                        if sub.out.try_send(line).is_err() {
                            sub.dropped += 1;
                        }
                    }
                }
                if *due {
                    let text = status_text.get_or_insert_with(|| {
                        let mut st = super::views::status(now);
                        st.axis = several.then(|| a.name.clone());
                        serde_json::to_string(&st).unwrap_or_default()
                    });
                    let line =
                        format!("{{\"id\":{},\"dropped\":{},{tag}\"telemetry\":{text}}}\n", sub.id_json, sub.dropped);
                    if sub.out.try_send(line).is_err() {
                        sub.dropped += 1;
                    }
                }
            }
        }
    }
}

/// How often the API thread looks for identities to log.
const IDENTITY_POLL: Duration = Duration::from_millis(50);

/// The devices' identities for the log: each one once the status carries it (bring-up has read
/// it), and again only when it changes (a re-configuration found another device there). The
/// control thread publishes them as plain data; the lines are made here, on the API thread.
#[derive(Debug, Default)]
pub struct IdentityLog {
    /// Per device slot: the drives in configuration order, the encoder last.
    logged: [Option<DeviceIdentity>; MAX_DRIVES + 1],
}

impl IdentityLog {
    /// The identities in `s` not logged yet as they are now, drives first.
    pub fn news(&mut self, s: &StatusSnapshot) -> Vec<DeviceIdentity> {
        let n = usize::from(s.n_drives).min(MAX_DRIVES);
        let mut slots = [None; MAX_DRIVES + 1];
        for (slot, d) in slots.iter_mut().zip(&s.drives[..n]) {
            *slot = d.identity;
        }
        slots[MAX_DRIVES] = s.encoder_identity;
        let mut out = Vec::new();
        for (logged, now) in self.logged.iter_mut().zip(slots) {
            if let Some(id) = now
                && *logged != Some(id)
            {
                *logged = Some(id);
                out.push(id);
            }
        }
        out
    }
}

/// One line per device whose identity the latest status brought (see [`IdentityLog`]).
pub(super) fn log_identities(shared: &RefCell<Shared>) {
    let news: Vec<(String, Vec<DeviceIdentity>)> = {
        let mut guard = shared.borrow_mut();
        let s = &mut *guard;
        let several = s.several();
        s.axes
            .iter_mut()
            .zip(&mut s.identity_logs)
            .map(|(a, log)| {
                let now = *a.status.read();
                (if several { format!("axis {}: ", a.name) } else { String::new() }, log.news(&now))
            })
            .collect()
    };
    for (axis, ids) in news {
        for id in ids {
            tracing::info!("identity: {axis}{id}");
        }
    }
}

pub(super) async fn identity_task(shared: Rc<RefCell<Shared>>) {
    let mut ticker = tokio::time::interval(IDENTITY_POLL);
    ticker.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    loop {
        ticker.tick().await;
        log_identities(&shared);
    }
}

/// Decides each watchdog ping: only when the control cycle counter moved since the last one.
#[derive(Debug, Default)]
pub struct WatchdogGate {
    last_cycle: Option<u64>,
    stalled: bool,
}

impl WatchdogGate {
    /// `true` when a ping should go out for this reading of the cycle counter.
    pub fn check(&mut self, cycle: u64) -> bool {
        let moved = self.last_cycle.is_some_and(|last| cycle > last);
        self.last_cycle = Some(cycle);
        moved
    }
}

pub(super) async fn watchdog_task(shared: Rc<RefCell<Shared>>, interval: Duration) {
    let mut gate = WatchdogGate::default();
    let mut ticker = tokio::time::interval(interval);
    ticker.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        ticker.tick().await;
        // Every control thread must cycle: the slowest axis's counter gates the ping.
        let cycle = shared.borrow_mut().axes.iter_mut().map(|a| a.status.read().cycle).min().unwrap_or(0);
        if gate.check(cycle) {
            if gate.stalled {
                tracing::info!("control thread cycling again at cycle {cycle}; watchdog pings resume");
                gate.stalled = false;
            }
            if let Err(e) = sd_notify::notify(&[sd_notify::NotifyState::Watchdog]) {
                tracing::warn!("cannot send the watchdog ping: {e}");
            }
        } else if cycle > 0 && !gate.stalled {
            tracing::error!("control thread stalled at cycle {cycle}; withholding the watchdog ping");
            gate.stalled = true;
        }
    }
}

pub(super) enum ReadLine {
    Line(Vec<u8>),
    /// The line passed the limit; the rest of it will be skipped before the next line.
    TooLarge,
    /// End of stream. A partial last line without a newline is dropped, not executed: the
    /// client went away mid-request.
    Eof,
}

/// Reads newline-terminated lines with a length bound, never buffering more than the bound.
pub(super) struct LineReader<R> {
    inner: R,
    max: usize,
    buf: Vec<u8>,
    discarding: bool,
}

impl<R: AsyncBufRead + Unpin> LineReader<R> {
    pub(super) fn new(inner: R, max: usize) -> Self {
        Self { inner, max, buf: Vec::new(), discarding: false }
    }

    pub(super) async fn next_line(&mut self) -> io::Result<ReadLine> {
        loop {
            let available = self.inner.fill_buf().await?;
            if available.is_empty() {
                self.buf.clear();
                return Ok(ReadLine::Eof);
            }
            let newline = available.iter().position(|&b| b == b'\n');
            let take = newline.unwrap_or(available.len());
            if self.discarding {
                self.inner.consume(newline.map_or(take, |i| i + 1));
                if newline.is_some() {
                    self.discarding = false;
                }
                continue;
            }
            if self.buf.len() + take > self.max {
                self.buf.clear();
                self.discarding = true;
                // Leave the bytes to the discarding branch, which also finds the newline.
                return Ok(ReadLine::TooLarge);
            }
            self.buf.extend_from_slice(&available[..take]);
            match newline {
                Some(i) => {
                    self.inner.consume(i + 1);
                    if self.buf.last() == Some(&b'\r') {
                        self.buf.pop();
                    }
                    return Ok(ReadLine::Line(std::mem::take(&mut self.buf)));
                }
                None => self.inner.consume(take),
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_identity_is_logged_once_and_again_when_it_changes() {
        use crate::telemetry::{DeviceName, DeviceRole};
        let drive = DeviceIdentity {
            role: DeviceRole::Drive(1),
            node_id: 2,
            device_type: 0x0002_0192,
            vendor_id: None,
            product_code: None,
            serial_number: None,
            name: DeviceName::new(b""),
        };
        let mut s = StatusSnapshot { n_drives: 2, ..StatusSnapshot::default() };
        let mut log = IdentityLog::default();
        assert!(log.news(&s).is_empty(), "nothing read yet");
        s.drives[1].identity = Some(drive);
        assert_eq!(log.news(&s), [drive]);
        assert!(log.news(&s).is_empty(), "logged once");
        let encoder = DeviceIdentity { role: DeviceRole::Encoder, node_id: 10, device_type: 0x0001_0196, ..drive };
        s.encoder_identity = Some(encoder);
        let other = DeviceIdentity { serial_number: Some(7), ..drive };
        s.drives[1].identity = Some(other);
        assert_eq!(log.news(&s), [other, encoder], "a changed one again, drives first");
    }

    #[test]
    fn watchdog_pings_only_when_the_cycle_moves() {
        let mut g = WatchdogGate::default();
        assert!(!g.check(10), "no ping before a second reading");
        assert!(g.check(11));
        assert!(!g.check(11), "stuck counter: no ping");
        assert!(g.check(500));
    }
}
