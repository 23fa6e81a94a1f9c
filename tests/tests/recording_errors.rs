//! A full disk never stops control. The recording goes to a small tmpfs that a filler file has
//! all but filled (root only: CI runs as root; elsewhere the test says it skipped). The control
//! thread runs the embedded emulator on the real-time clock at 1 kHz while the disk fills: the
//! recorder fails with ENOSPC, the status shows it, the control thread keeps cycling with every
//! TPDO arriving; then the filler is deleted and the recorder resumes in a new segment that
//! starts with the failure and resume events and is a valid MCAP file.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::{Path, PathBuf};
use std::process::Command as Process;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use tandem_daemon::cycle::clock::RealClock;
use tandem_daemon::embedded;
use tandem_daemon::recording::{self, RecorderConfig, segment_path};
use tandem_daemon::telemetry::{AxisState, Command, StatusSnapshot};
use tandem_tests::config_with_mode;

const ENOSPC: i32 = nix::errno::Errno::ENOSPC as i32;

struct Mount(PathBuf);

impl Drop for Mount {
    fn drop(&mut self) {
        let _ = Process::new("umount").arg(&self.0).status();
        let _ = std::fs::remove_dir(&self.0);
    }
}

fn free_bytes(dir: &Path) -> u64 {
    let s = nix::sys::statvfs::statvfs(dir).unwrap();
    s.blocks_available() * s.fragment_size()
}

fn wait_for(what: &str, status: &mut triple_buffer::Output<StatusSnapshot>, f: impl Fn(&StatusSnapshot) -> bool) {
    let t0 = Instant::now();
    loop {
        let s = *status.read();
        if f(&s) {
            return;
        }
        assert!(t0.elapsed() < Duration::from_secs(30), "{what}: never; last status {s:?}");
        std::thread::sleep(Duration::from_millis(5));
    }
}

#[test]
fn a_full_disk_is_a_status_flag_and_an_event_and_control_goes_on() {
    if !nix::unistd::geteuid().is_root() {
        tandem_tests::skip_or_fail(
            "a_full_disk_is_a_status_flag_and_an_event_and_control_goes_on",
            "needs root to mount a tmpfs",
        );
        return;
    }
    let dir = std::env::temp_dir().join(format!("tandem-full-disk-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let ok = Process::new("mount").args(["-t", "tmpfs", "-o", "size=1m", "tmpfs"]).arg(&dir).status().unwrap();
    assert!(ok.success(), "mount -t tmpfs failed as root");
    let mount = Mount(dir.clone());

    // Leave about 160 KiB: the recorder fills it in well under a second.
    let filler = dir.join("filler");
    let fill = free_bytes(&dir).saturating_sub(160 * 1024);
    std::fs::write(&filler, vec![0x55u8; fill as usize]).unwrap();

    // A test of the recorder on real time: the host's stalls are counted (asserted below), but
    // must not end the run; that a long stall stops the axis is tests/tests/stall.rs's case.
    let cfg = {
        let text = tandem_daemon::config::EMBEDDED_SIM_TOML
            .replace("[supervision]\n", "[supervision]\nstall_limit_ms = 5000\n");
        tandem_daemon::config::Config::from_toml("config/sim.toml", &text).unwrap()
    };
    let base = dir.join("run.mcap");
    let rc = RecorderConfig {
        chunk_size_bytes: 32 * 1024,
        retry: Duration::from_millis(50),
        resume_free_bytes: 256 * 1024,
        ..RecorderConfig::new(&base)
    };
    let (sink, rec) = recording::start(rc, &[("config_toml", &cfg.text), ("clock", "monotonic")]).unwrap();
    let (status_in, mut status) = triple_buffer::triple_buffer(&StatusSnapshot::default());
    let (mut cmd_tx, cmd_rx) = rtrb::RingBuffer::<Command>::new(16);
    let stop = Arc::new(AtomicBool::new(false));
    let control = {
        let stop = Arc::clone(&stop);
        std::thread::Builder::new()
            .name("tandem-control".into())
            .spawn(move || {
                // As tandemd does with realtime.priority: the other work on this machine (builds,
                // other tests) must not be what makes a cycle late.
                use thread_priority::{
                    RealtimeThreadSchedulePolicy, ThreadPriority, ThreadPriorityValue, ThreadSchedulePolicy,
                    set_thread_priority_and_policy, thread_native_id,
                };
                set_thread_priority_and_policy(
                    thread_native_id(),
                    ThreadPriority::Crossplatform(ThreadPriorityValue::try_from(50u8).unwrap()),
                    ThreadSchedulePolicy::Realtime(RealtimeThreadSchedulePolicy::Fifo),
                )
                .expect("SCHED_FIFO as root");
                let mut r = embedded::runner(&cfg, RealClock, Some(5))
                    .unwrap()
                    .with_recorder(sink)
                    .with_status(status_in)
                    .with_commands(cmd_rx);
                r.bring_up().unwrap();
                r.run(&stop);
                r.timing()
            })
            .unwrap()
    };
    wait_for("enabled", &mut status, |s| s.axis_state == AxisState::Enabled);
    cmd_tx.push(Command::move_to(20f64.to_radians())).unwrap();

    // The disk fills up.
    wait_for("recording failed", &mut status, |s| !s.recording.ok);
    let at_fail = *status.read();
    assert_eq!(at_fail.recording.last_errno, ENOSPC, "{:?}", at_fail.recording);
    assert_eq!(at_fail.recording.failures, 1);
    // Control goes on while the recorder cannot write: moves, every deadline, every TPDO.
    cmd_tx.push(Command::move_to(5f64.to_radians())).unwrap();
    std::thread::sleep(Duration::from_millis(800));
    let during = *status.read();
    assert!(!during.recording.ok, "still failed: nothing was freed");
    assert!(during.recording.lost > 0);
    let cycles = during.cycle - at_fail.cycle;
    let skipped = during.timing.skipped_deadlines - at_fail.timing.skipped_deadlines;
    let deadlines = (during.timing.next_deadline_ns - at_fail.timing.next_deadline_ns) / 1_000_000;
    eprintln!(
        "during the outage: {cycles} cycles and {skipped} skipped deadlines over {deadlines} deadlines, overruns {} -> {}, wake-up late max {} us, {} records lost",
        at_fail.timing.overruns,
        during.timing.overruns,
        during.timing.wake_late_max_ns / 1000,
        during.recording.lost
    );
    // "Missed cycles" as the summary counts them: cycles in which a TPDO did not arrive. The
    // embedded emulator answers on the control thread, so none is missed at any speed.
    assert_eq!(during.missed_frames_total, 0, "no missed cycle: every TPDO came in its window");
    // Every deadline of the outage either ran or is counted as skipped, at any load. How many
    // were skipped depends on the host (a loaded VM stalls for milliseconds), not on the disk:
    // the control thread never waits on the recorder, so its records are dropped and counted
    // (below) rather than slowing a cycle down.
    assert_eq!(cycles + skipped, deadlines, "{cycles} cycles + {skipped} skipped != {deadlines} deadlines");
    assert!(matches!(during.axis_state, AxisState::Enabled), "{:?}", during.axis_state);

    // Space again: recording resumes in a new segment.
    std::fs::remove_file(&filler).unwrap();
    wait_for("recording resumed", &mut status, |s| s.recording.ok);
    let resumed_at = *status.read();
    assert_eq!(resumed_at.recording.files, 2);
    cmd_tx.push(Command::move_to(15f64.to_radians())).unwrap();
    std::thread::sleep(Duration::from_millis(500));
    stop.store(true, Ordering::Relaxed);
    let timing = control.join().unwrap();
    let stats = rec.finish().unwrap();
    eprintln!("recorder: {stats:?}; control timing {timing:?}");
    assert_eq!((stats.failures, stats.files), (1, 2));
    // A full ring (a recorder starved by a loaded host) drops records; each one is counted, in
    // the recorder's figures as in the status.
    assert_eq!(stats.dropped, status.read().recorder_dropped, "every dropped record counted");

    // The first file holds what reached the disk, up to its last complete chunk.
    let (first, cut) = recording::read_truncated(&base).unwrap();
    assert!(cut.is_some(), "the first file was cut by the full disk");
    assert!(!first.cycles.is_empty());
    // The resumed one is whole, and says what happened first.
    let second = segment_path(&base, 1, false);
    let resumed = recording::read(&second).unwrap();
    assert_eq!(resumed.metadata["segment"], "1");
    assert!(resumed.metadata.contains_key("config_toml"));
    assert_eq!(resumed.events[0]["kind"], "recording_failed");
    assert_eq!(resumed.events[0]["value"], f64::from(ENOSPC));
    assert_eq!(resumed.events[1]["kind"], "recording_resumed");
    let lost = resumed.events[1]["value"].as_f64().unwrap() as u64;
    assert_eq!(lost, stats.lost);
    // After resuming nothing more is lost: every cycle is there, but any the ring dropped.
    let numbers: Vec<u64> = resumed.cycles.iter().map(|c| c["cycle"].as_u64().unwrap()).collect();
    assert!(!numbers.is_empty());
    let gaps: u64 = numbers.windows(2).map(|w| w[1] - w[0] - 1).sum();
    assert!(gaps <= stats.dropped, "{gaps} cycles missing from the resumed segment, {} dropped", stats.dropped);
    assert!(resumed.events.iter().any(|e| e["kind"] == "drives_disabled"), "the shutdown is in it");
    // What the files hold: written and not lost; the first file's unfinished chunk is gone.
    let n = |r: &recording::Recording| r.messages.len() as u64;
    assert!(n(&first) + n(&resumed) <= stats.messages);
    drop(mount);
}

/// Sends the bus refuses are in `/can/send_errors` with the frame and the reason, and replay
/// refuses the same sends, so a run with a full transmit queue and one with bus-off verify.
#[test]
fn refused_sends_are_recorded_and_replayed() {
    use tandem_daemon::cycle::clock::StepClock;
    use tandem_daemon::replay;
    use tandem_sim::faults::{Fault, FaultKind};

    for (kind, reason) in [(FaultKind::FillTxQueue, "tx_queue_full"), (FaultKind::BusOff, "bus_off")] {
        let path = std::env::temp_dir().join(format!("tandem-refused-{}-{reason}.mcap", std::process::id()));
        let cfg = config_with_mode(tandem_daemon::telemetry::Mode::PreloadBias);
        let (mut sink, rec) = recording::start(RecorderConfig::new(&path), &[("config_toml", &cfg.text)]).unwrap();
        sink.set_lossless(true);
        let mut r = embedded::runner(&cfg, StepClock::new(), Some(3)).unwrap().with_recorder(sink);
        r.bring_up().unwrap();
        assert!(r.set_target(12f64.to_radians()));
        for _ in 0..300 {
            r.run_cycle();
        }
        r.sim_mut().inject(Fault::bus(kind));
        for _ in 0..200 {
            r.run_cycle();
        }
        r.stop_and_disable();
        r.shutdown();
        drop(r);
        let stats = rec.finish().unwrap();
        assert!(stats.send_errors > 0, "{reason}: {stats:?}");

        let file = recording::read(&path).unwrap();
        let refused: Vec<serde_json::Value> = file
            .messages
            .iter()
            .filter(|m| m.topic == "/can/send_errors")
            .map(|m| serde_json::from_slice(&m.data).unwrap())
            .collect();
        assert_eq!(refused.len() as u64, stats.send_errors);
        assert!(refused.iter().all(|m| m["reason"] == reason), "{reason}: {:?}", refused[0]);
        assert!(refused.iter().any(|m| m["id"] == 0x80), "{reason}: the SYNC is among them");
        let report = replay::verify(&file, None, &mut |_, _| {}).unwrap();
        eprintln!("{reason}: {} refused sends; {report}", refused.len());
        assert!(report.passed(), "{reason}: {report}");
        std::fs::remove_file(&path).ok();
    }
}
