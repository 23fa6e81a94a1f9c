//! A starved recorder drops records while the axis runs (counted), but never the end of the
//! run: once every drive has zero torque, the shutdown waits for room in the ring, so the
//! disable and `drives_disabled` are in the recording. The vcan tier's loaded VM lost them.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use tandem_daemon::cycle::clock::StepClock;
use tandem_daemon::embedded;
use tandem_daemon::recording;
use tandem_daemon::telemetry::{EventKind, Mode, Record};
use tandem_tests::config_with_mode;

#[test]
fn the_end_of_a_shutdown_is_recorded_even_when_the_ring_is_full() {
    let cfg = config_with_mode(Mode::PreloadBias);
    // A ring of 64 drained by a reader far slower than the control thread: most records of
    // the run are dropped.
    let (sink, mut records) = recording::memory_sink(64);
    let done = Arc::new(AtomicBool::new(false));
    let reader = {
        let done = Arc::clone(&done);
        std::thread::spawn(move || {
            let mut got = Vec::new();
            loop {
                match records.pop() {
                    Ok(r) => got.push(r),
                    Err(_) if done.load(Ordering::Acquire) => return got,
                    Err(_) => std::thread::sleep(Duration::from_millis(1)),
                }
            }
        })
    };
    let mut r = embedded::runner(&cfg, StepClock::new(), Some(1)).unwrap().with_recorder(sink);
    r.bring_up().unwrap();
    assert!(r.set_target(20f64.to_radians()));
    for _ in 0..2000 {
        r.run_cycle();
    }
    r.stop_and_disable();
    r.shutdown();
    let sink = r.take_recorder().unwrap();
    let dropped = sink.dropped();
    drop(r);
    done.store(true, Ordering::Release);
    let got = reader.join().unwrap();
    eprintln!("{} records kept, {dropped} dropped", got.len());
    assert!(dropped > 1000, "the ring was full while the axis ran: {dropped} dropped");
    let last_event = got.iter().rev().find_map(|r| if let Record::Event(e) = r { Some(e.kind) } else { None });
    assert!(matches!(last_event, Some(EventKind::DrivesDisabled)), "last event {last_event:?}");
    // The last RPDO of each drive in the recording is Disable voltage with zero torque.
    for node in [1u32, 2] {
        let last = got
            .iter()
            .rev()
            .find_map(|r| match r {
                Record::Frame(f) if f.frame.id == 0x200 + node => Some(f.frame),
                _ => None,
            })
            .unwrap();
        assert_eq!(last.payload(), &[0, 0, 0, 0], "node {node}");
    }
}
