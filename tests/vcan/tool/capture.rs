//! The tier's own capture of the wire: `candump -L -d`, drained to the end before it is stopped,
//! and the losses the tier can see (its own, never the product's).
//!
//! candump runs at normal priority; on the VM's one slow CPU the real-time daemon and emulator
//! leave it little time, so it lags seconds behind the bus with the frames queued in its socket
//! (a 32 MiB receive buffer). Stopping it then would lose the end of the capture. So when the
//! devices and the daemon have stopped, the tool sends one end marker (an extended frame no
//! device uses, with a payload unique to this capture) and waits until candump has logged it:
//! the socket's queue is FIFO, so everything before the marker has been written by then. Losses
//! the tier reports as its own:
//! - the marker not logged within [`DRAIN_TIMEOUT`] (candump did not drain);
//! - `DROPCOUNT` lines (`-d`: candump's socket queue overflowed, SO_RXQ_OVFL);
//! - frames the kernel dropped before any socket saw them (`rx_dropped` of the interface, which
//!   counts vcan's loopback backlog overflowing, `netdev_max_backlog`).

use std::fs::File;
use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};
use std::process::Child;
use std::time::{Duration, Instant};

use tandem_drivers::frame::EFF_FLAG;
use tandem_drivers::socketcan_bus::SocketCanBus;
use tandem_drivers::{CanBus, Frame, IdFilter};

use crate::candump::{self, WireFrame, show};

/// The end marker's identifier: extended, so no CANopen device of vcan0.toml uses it, and no
/// kernel filter of the daemon (exact standard ids with the EFF bit in the mask) passes it.
pub const MARKER_ID: u32 = 0x1EAD_0E4D;

/// How long candump may take to log everything queued before the marker.
pub const DRAIN_TIMEOUT: Duration = Duration::from_secs(60);

/// The marker frame of one capture: its payload is the time it was made, so a marker of an
/// earlier capture never matches.
pub fn marker(nonce: u64) -> Frame {
    Frame::from_raw(EFF_FLAG | MARKER_ID, &nonce.to_be_bytes()).unwrap_or_default()
}

/// Whether a wire frame is an end marker (of any capture).
pub fn is_marker(f: &Frame) -> bool {
    f.is_extended() && !f.is_error() && f.raw_id() == MARKER_ID
}

/// The kernel's count of frames dropped on `iface` before a socket got them, and the sum of
/// the per-CPU backlog drops (`/proc/net/softnet_stat`, second column).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct KernelDrops {
    pub rx_dropped: u64,
    pub backlog: u64,
}

impl KernelDrops {
    pub fn read(iface: &str) -> Option<Self> {
        let rx = std::fs::read_to_string(format!("/sys/class/net/{iface}/statistics/rx_dropped")).ok()?;
        let soft = std::fs::read_to_string("/proc/net/softnet_stat").unwrap_or_default();
        let backlog = soft
            .lines()
            .filter_map(|l| l.split_whitespace().nth(1))
            .filter_map(|h| u64::from_str_radix(h, 16).ok())
            .sum();
        Some(Self { rx_dropped: rx.trim().parse().ok()?, backlog })
    }

    fn since(self, start: Self) -> Self {
        Self {
            rx_dropped: self.rx_dropped.saturating_sub(start.rx_dropped),
            backlog: self.backlog.saturating_sub(start.backlog),
        }
    }
}

/// A running candump and what is needed to end it cleanly.
#[derive(Debug)]
pub struct Capture {
    pub child: Child,
    pub log: PathBuf,
    pub iface: String,
    pub drops_at_start: Option<KernelDrops>,
}

/// What the drained capture holds.
#[derive(Debug, Clone)]
pub struct Drained {
    /// Every frame before the marker.
    pub wire: Vec<WireFrame>,
    /// One line about the drain, for the capture check.
    pub detail: String,
}

/// Is `needle` in the file past `*offset`? Reads only what was added since the last call
/// (keeping a few bytes of overlap for a line split across two reads).
fn grep_new(path: &Path, offset: &mut u64, needle: &str) -> bool {
    let Ok(mut f) = File::open(path) else { return false };
    let start = offset.saturating_sub(needle.len() as u64);
    if f.seek(SeekFrom::Start(start)).is_err() {
        return false;
    }
    let mut buf = String::new();
    if f.read_to_string(&mut buf).is_err() {
        return false;
    }
    *offset = start + buf.len() as u64;
    buf.contains(needle)
}

impl Capture {
    /// Sends the marker from the tool's own socket, waits until candump logged it, stops
    /// candump and reads the log. `Err` is the tier's own loss, said as such.
    pub fn drain(mut self) -> Result<Drained, String> {
        // Where the harness used to stop candump: 100 ms after the emulator. What it had
        // logged by then, against what was still queued in its socket.
        std::thread::sleep(Duration::from_millis(100));
        let logged_then = std::fs::read_to_string(&self.log).map_or(0, |t| t.lines().count());
        let t0 = Instant::now();
        let nonce = crate::scenarios::realtime_ns();
        let m = marker(nonce);
        let text = show(&m);
        let sent = SocketCanBus::open(&self.iface, &[IdFilter::exact(0x7FF)], false)
            .and_then(|mut b| b.send(&m))
            .map_err(|e| format!("the tier could not send its end marker {text}: {e}"));
        let mut offset = 0u64;
        let mut seen = false;
        let mut died = None;
        if sent.is_ok() {
            while t0.elapsed() < DRAIN_TIMEOUT {
                if grep_new(&self.log, &mut offset, &text) {
                    seen = true;
                    break;
                }
                if let Ok(Some(st)) = self.child.try_wait() {
                    // One last look: it may have written the marker and then exited.
                    seen = grep_new(&self.log, &mut offset, &text);
                    died = Some(st);
                    break;
                }
                std::thread::sleep(Duration::from_millis(50));
            }
        }
        let waited = t0.elapsed().as_secs_f64();
        let _ = crate::scenarios::signal(&self.child, nix::sys::signal::Signal::SIGTERM);
        let stopped = crate::scenarios::wait_exit(&mut self.child, Duration::from_secs(5));
        let drops = match (self.drops_at_start, KernelDrops::read(&self.iface)) {
            (Some(a), Some(b)) => Some(b.since(a)),
            _ => None,
        };
        let log = std::fs::read_to_string(&self.log).map_err(|e| format!("{}: {e}", self.log.display()))?;
        let dropcount: Vec<&str> = log.lines().filter(|l| l.starts_with("DROPCOUNT")).collect();
        let frames_text: String = log.lines().filter(|l| !l.starts_with("DROPCOUNT")).collect::<Vec<_>>().join("\n");
        let all = candump::parse(&frames_text).map_err(|e| format!("the tier's capture is unreadable: {e}"))?;
        let lines = all.len();
        sent?;
        let tier = "the tier's own loss, not the product's";
        if !seen {
            let how = died.map_or(format!("within {:.0} s", DRAIN_TIMEOUT.as_secs_f64()), |s| {
                format!("before candump exited ({s}) after {waited:.1} s")
            });
            return Err(format!(
                "candump did not drain the capture: its end marker {text} was not in its log {how} \
                 ({lines} frames logged); the wire record is incomplete ({tier})"
            ));
        }
        if let Err(e) = stopped {
            return Err(format!("candump did not stop after the drain: {e} ({tier})"));
        }
        if !dropcount.is_empty() {
            return Err(format!(
                "candump lost frames: {} ({} lines) ({tier})",
                dropcount.last().unwrap_or(&""),
                dropcount.len()
            ));
        }
        if let Some(d) = drops
            && d.rx_dropped > 0
        {
            return Err(format!(
                "the VM's kernel dropped {} frames on {} before any socket saw them (rx_dropped; {} backlog drops), \
                 so neither candump nor the devices got them ({tier})",
                d.rx_dropped, self.iface, d.backlog
            ));
        }
        let end = all.iter().position(|w| is_marker(&w.frame) && w.frame == m).unwrap_or(all.len());
        let after = all.len().saturating_sub(end + 1);
        let earlier = all[..end].iter().filter(|w| is_marker(&w.frame)).count();
        let wire: Vec<WireFrame> = all.into_iter().take(end).filter(|w| !is_marker(&w.frame)).collect();
        let kernel = drops
            .map_or("kernel drop counters unreadable".to_string(), |d| format!("the kernel dropped {}", d.rx_dropped));
        let mut detail = format!(
            "candump drained: its end marker {text} logged {waited:.2} s after it was sent, {} frames before it \
             ({} of them were still queued in its socket 100 ms after the emulator stopped), 0 dropped by candump (-d), \
             {kernel}",
            wire.len(),
            (end + 1).saturating_sub(logged_then)
        );
        if after > 0 || earlier > 0 {
            detail.push_str(&format!("; {after} frames after the marker and {earlier} stray markers left out"));
        }
        Ok(Drained { wire, detail })
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)]
    use super::*;
    use tandem_daemon::config::{Config, EMBEDDED_SIM_TOML};

    #[test]
    fn the_marker_is_for_no_one_and_prints_as_candump_does() {
        let m = marker(0x0102_0304_0506_0708);
        assert!(is_marker(&m));
        assert_eq!(show(&m), "1EAD0E4D#0102030405060708");
        let back = candump::parse_line(&format!("(1.000000) vcan0 {}", show(&m))).unwrap();
        assert_eq!(back.frame, m);
        let cfg = Config::from_toml("sim.toml", EMBEDDED_SIM_TOML).unwrap();
        let ids = crate::compare::AxisIds::from_config(&cfg);
        assert_eq!(ids.direction(&m), None, "the daemon neither sends nor hears the marker");
        assert!(!is_marker(&Frame::new(0x0E4D & 0x7FF, &[]).unwrap()));
    }

    #[test]
    fn new_lines_are_found_across_reads() {
        let dir = std::env::temp_dir().join(format!("tandem-vcan-grep-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("log");
        std::fs::write(&p, "(1.000000) vcan0 080#\n(1.000001) vcan0 1EAD0E").unwrap();
        let mut off = 0;
        assert!(!grep_new(&p, &mut off, "1EAD0E4D#01"));
        std::fs::write(&p, "(1.000000) vcan0 080#\n(1.000001) vcan0 1EAD0E4D#01\n").unwrap();
        assert!(grep_new(&p, &mut off, "1EAD0E4D#01"));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
