//! Fuzz over the socket: random bytes, mutated requests, huge lines and clients that connect
//! and vanish, against `tandemd` on the embedded emulator. The daemon must not crash, the axis
//! must stay on target, and no more TPDOs may miss their cycle than in a quiet run as long.
//!
//! Mutations that happen to form a valid command that would move the axis are filtered out
//! with the daemon's own parser (`handle_request`), so "stays on target" is a fair check.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod api_common;

use std::io::{Read, Write};
use std::os::unix::net::UnixStream;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use api_common::{COUNT_RAD, Daemon, wait_in_position, wait_state};
use tandem_daemon::api::{Action, ApiLimits, ConfigView, RequestContext, handle_request};
use tandem_daemon::config::service::Access;
use tandem_daemon::telemetry::{AxisState, Command, StatusSnapshot};

/// Requests sent in all (the issue asks for 100,000).
const REQUESTS: u64 = 100_000;
const THREADS: u64 = 4;
/// Connections opened and dropped at once, some mid-line.
const VANISHING: u64 = 2_000;

struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        self.0
    }
    fn below(&mut self, n: u64) -> u64 {
        self.next() % n
    }
}

const TEMPLATES: &[&str] = &[
    r#"{"id":1,"cmd":"status"}"#,
    r#"{"id":"x","cmd":"version"}"#,
    r#"{"cmd":"config","format":"toml"}"#,
    r#"{"cmd":"config"}"#,
    r#"{"id":2,"cmd":"move","position":30,"unit":"deg"}"#,
    r#"{"id":3,"cmd":"move","position":0.5235987755982988,"unit":"rad","velocity":1.0}"#,
    r#"{"id":4,"cmd":"move","position":500,"unit":"deg"}"#,
    r#"{"cmd":"stop"}"#,
    r#"{"cmd":"quick_stop"}"#,
    r#"{"cmd":"subscribe","rate_hz":1000,"events":true}"#,
    r#"{"cmd":"unsubscribe"}"#,
    r#"{"cmd":"set_mode","mode":"preload_bias"}"#,
    r#"{"cmd":"fault_reset"}"#,
    r#"{"cmd":"enable"}"#,
    r#"[1,2,3]"#,
    r#"{"cmd":null,"id":{"a":[1,{"b":null}]}}"#,
];

/// Whether the daemon, at rest on `target_rad`, would do anything to the axis for this line.
fn moves_the_axis(line: &[u8], target_rad: f64) -> bool {
    let Ok(text) = std::str::from_utf8(line) else { return false };
    let status = StatusSnapshot {
        axis_state: AxisState::Enabled,
        mode: Default::default(),
        active_drives: 0b11,
        n_drives: 2,
        ..Default::default()
    };
    let limits = ApiLimits {
        position_min_rad: (-5f64).to_radians(),
        position_max_rad: 95f64.to_radians(),
        velocity_limit_rad_s: 180f64.to_radians(),
        accel_limit_rad_s2: 1800f64.to_radians(),
    };
    let config = ConfigView::default();
    let ctx = RequestContext {
        status: &status,
        limits: &limits,
        access: Access::Command,
        max_rate_hz: 1000.0,
        config: &config,
        axis_name: None,
    };
    match handle_request(text, &ctx).1 {
        Action::Command(Command::Move { target_rad: t, .. }) => t.to_bits() != target_rad.to_bits(),
        Action::Command(Command::Stop | Command::QuickStop) => false,
        Action::Command(_) => true,
        _ => false,
    }
}

fn fuzz_line(rng: &mut Rng, target_rad: f64) -> Vec<u8> {
    loop {
        let mut line: Vec<u8> = match rng.below(10) {
            0 => (0..rng.below(200)).map(|_| rng.next() as u8).filter(|b| *b != b'\n').collect(),
            1 if rng.below(50) == 0 => vec![b'{'; 70_000 + rng.below(30_000) as usize],
            _ => {
                let mut t = TEMPLATES[rng.below(TEMPLATES.len() as u64) as usize].as_bytes().to_vec();
                for _ in 0..rng.below(4) {
                    let i = rng.below(t.len() as u64 + 1) as usize;
                    match rng.below(3) {
                        0 if i < t.len() => t[i] = rng.next() as u8,
                        1 if i < t.len() => {
                            t.remove(i);
                        }
                        _ => t.insert(i, b"{}[]\":,0123456789.-eE \\"[rng.below(20) as usize]),
                    }
                }
                t.retain(|b| *b != b'\n');
                t
            }
        };
        if !moves_the_axis(&line, target_rad) {
            line.push(b'\n');
            return line;
        }
    }
}

fn missed(d: &Daemon) -> u64 {
    d.client().status().unwrap()["missed_frames_total"].as_u64().unwrap()
}

#[test]
fn fuzzed_requests_do_not_disturb_the_axis() {
    // SCHED_FIFO for the control thread when permitted (as root here); a warning otherwise.
    let d = Daemon::start("api-fuzz", "[realtime]\npriority = 50\n");
    let mut c = d.client();
    wait_state(&mut c, "enabled");
    let target = 30f64.to_radians();
    c.move_to(target).unwrap();
    wait_in_position(&mut c, target);
    std::thread::sleep(Duration::from_millis(300));

    let sent = Arc::new(AtomicU64::new(0));
    let answered = Arc::new(AtomicU64::new(0));
    let done = Arc::new(AtomicBool::new(false));
    let worst_counts = Arc::new(AtomicU64::new(0));
    let missed0 = missed(&d);
    let t0 = Instant::now();

    // A watcher: the axis stays on target all through.
    let watcher = {
        let (done, worst) = (Arc::clone(&done), Arc::clone(&worst_counts));
        // Admitted before the fuzz starts, so it is never refused as one client too many.
        let mut c = d.client();
        c.status().unwrap();
        std::thread::spawn(move || {
            while !done.load(Ordering::Relaxed) {
                let s = c.status().unwrap();
                assert_eq!(s["target_position_rad"].as_f64().unwrap(), target, "the target changed: {s}");
                assert_eq!(s["axis_state"], "enabled", "{s}");
                let err = ((s["output_position_rad"].as_f64().unwrap() - target) / COUNT_RAD).abs().round() as u64;
                worst.fetch_max(err, Ordering::Relaxed);
                std::thread::sleep(Duration::from_millis(20));
            }
        })
    };
    let workers: Vec<_> = (0..THREADS)
        .map(|k| {
            let (socket, sent, answered) = (d.socket.clone(), Arc::clone(&sent), Arc::clone(&answered));
            std::thread::spawn(move || {
                let mut rng = Rng(0x9E37_79B9_7F4A_7C15 ^ (k + 1));
                let per_thread = REQUESTS / THREADS;
                let mut n = 0;
                while n < per_thread {
                    let batch = (50 + rng.below(450)).min(per_thread - n);
                    let mut buf = Vec::new();
                    for _ in 0..batch {
                        buf.extend(fuzz_line(&mut rng, target));
                    }
                    // Some connections vanish before sending all of it.
                    let cut = if rng.below(10) == 0 { rng.below(buf.len() as u64) as usize } else { buf.len() };
                    // One connection gets the batch, half-closes and reads everything back. A
                    // connection refused as one client too many (the vanishing ones hold slots
                    // until the server has seen them go, as long as a loaded machine makes it)
                    // sends the same batch again.
                    let t_batch = Instant::now();
                    let replies = loop {
                        let mut s = UnixStream::connect(&socket).unwrap();
                        s.set_read_timeout(Some(Duration::from_secs(60))).unwrap();
                        let mut reader = s.try_clone().unwrap();
                        let drain = std::thread::spawn(move || {
                            let mut sink = Vec::new();
                            let _ = reader.read_to_end(&mut sink);
                            sink
                        });
                        let _ = s.write_all(&buf[..cut]);
                        let _ = s.shutdown(std::net::Shutdown::Write);
                        if cut < buf.len() {
                            let _ = s.shutdown(std::net::Shutdown::Both);
                        }
                        let got = drain.join().unwrap();
                        let lines = got.iter().filter(|b| **b == b'\n').count() as u64;
                        if lines == 1 && String::from_utf8_lossy(&got).contains("\"busy\"") {
                            assert!(t_batch.elapsed() < Duration::from_secs(60), "refused as busy for 60 s");
                            std::thread::sleep(Duration::from_millis(10));
                            continue;
                        }
                        break lines;
                    };
                    answered.fetch_add(replies, Ordering::Relaxed);
                    n += batch;
                    sent.fetch_add(batch, Ordering::Relaxed);
                }
            })
        })
        .collect();
    // Clients that connect and vanish, some mid-line.
    for i in 0..VANISHING {
        if let Ok(mut s) = UnixStream::connect(&d.socket)
            && i % 2 == 0
        {
            let _ = s.write_all(br#"{"cmd":"move","posit"#);
        }
    }
    for w in workers {
        w.join().unwrap();
    }
    let fuzz_time = t0.elapsed();
    let fuzz_missed = missed(&d) - missed0;
    done.store(true, Ordering::Relaxed);
    watcher.join().unwrap();

    // A quiet run as long.
    let quiet0 = missed(&d);
    std::thread::sleep(fuzz_time);
    let quiet_missed = missed(&d) - quiet0;

    let s = c.status().unwrap();
    let err_counts = (s["output_position_rad"].as_f64().unwrap() - target) / COUNT_RAD;
    let total = sent.load(Ordering::Relaxed);
    eprintln!(
        "fuzz: {total} requests ({} replies) on {THREADS} threads + {VANISHING} vanishing clients in {:.1} s; \
         missed frames {fuzz_missed} fuzzed vs {quiet_missed} quiet; worst error {} counts, final {err_counts:+.1}",
        answered.load(Ordering::Relaxed),
        fuzz_time.as_secs_f64(),
        worst_counts.load(Ordering::Relaxed)
    );
    assert_eq!(total, REQUESTS);
    // Most lines get a reply; the rest were blank or cut off by a vanishing sender (a batch
    // refused as busy is sent again).
    assert!(answered.load(Ordering::Relaxed) > REQUESTS / 2, "too few replies");
    // The embedded emulator answers on the control thread: nothing is missed, loaded or not.
    assert_eq!((fuzz_missed, quiet_missed), (0, 0), "missed frames: {fuzz_missed} fuzzed vs {quiet_missed} quiet");
    assert!(err_counts.abs() <= 3.0, "off target by {err_counts} counts");
    assert!(worst_counts.load(Ordering::Relaxed) <= 3, "left the target during the fuzz");
    assert!(c.version().is_ok());
    d.stop();
}
