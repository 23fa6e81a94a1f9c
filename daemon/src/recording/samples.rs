//! Test material shared by the parts' tests: a deterministic mix of records and temp files.
//! Depends only on the record types of telemetry.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use tandem_drivers::Frame;
use tandem_drivers::cia402::State402;
use tandem_drivers::frame::{EFF_FLAG, EFF_MASK, RTR_FLAG};

use crate::telemetry::{
    AxisState, CycleRecord, Direction, DriveCycle, Event, EventKind, FaultCode, FrameRecord, Health, MAX_DRIVES, Mode,
    Policy, Record,
};

/// A path in the system temp folder unique to this process and call, for tests.
pub(crate) fn temp_path(tag: &str) -> PathBuf {
    static NEXT: AtomicU64 = AtomicU64::new(0);
    let n = NEXT.fetch_add(1, Ordering::Relaxed);
    std::env::temp_dir().join(format!("tandem-recorder-test-{}-{n}-{tag}.mcap", std::process::id()))
}

/// Removes a test file; a file already gone is fine.
pub(crate) fn remove_quietly(path: &std::path::Path) {
    let _ = std::fs::remove_file(path);
}

/// A deterministic mix of frames (most), cycles and events of every kind.
pub(crate) fn sample_records(n: usize) -> Vec<Record> {
    let mut x: u64 = 0x2545_F491_4F6C_DD1D;
    let mut next = move || {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        x
    };
    let states = [State402::OperationEnabled, State402::SwitchOnDisabled, State402::Fault];
    let faults = [
        FaultCode::TpdoTimeout,
        FaultCode::EncoderTimeout,
        FaultCode::DriveFault { emcy_code: 0x2310 },
        FaultCode::UnexpectedState,
        FaultCode::BusOff,
        FaultCode::TxQueueFull,
        FaultCode::FollowingError,
        FaultCode::ControlStalled,
        FaultCode::LawNotFinite,
    ];
    (0..n)
        .map(|i| {
            let t_ns = 1_000_000 + i as u64 * 250_000;
            let r = next();
            match i % 10 {
                0..=6 => {
                    let len = (r % 9) as usize;
                    let bytes = (r >> 8).to_le_bytes();
                    let id = match r % 4 {
                        0 => EFF_FLAG | ((r >> 16) as u32 & EFF_MASK),
                        1 => RTR_FLAG | 0x601,
                        _ => 0x180 + (r % 4) as u32,
                    };
                    let mut frame = Frame::from_raw(id, &bytes[..len]).unwrap_or_default();
                    if frame.is_remote() {
                        frame.data = [0; 8];
                    }
                    Record::Frame(FrameRecord {
                        t_ns,
                        direction: if r % 3 == 0 { Direction::Tx } else { Direction::Rx },
                        frame,
                        kernel_ts_ns: (r % 5 != 0).then_some(r >> 3),
                    })
                }
                7 | 8 => {
                    let n_drives = (1 + r % MAX_DRIVES as u64) as u8;
                    let mut drives = [DriveCycle::default(); MAX_DRIVES];
                    for (k, d) in drives.iter_mut().enumerate() {
                        *d = DriveCycle {
                            position_rad: (r % 1000) as f64 * 1e-3 + k as f64,
                            reference_rad: 0.5 + k as f64 * 0.1,
                            eps_rad: -1e-4 * k as f64,
                            torque_cmd_nm: 1.25,
                            torque_actual_nm: -0.75,
                            state: states[(r as usize + k) % states.len()],
                            fresh: (r >> k) & 1 == 1,
                        };
                    }
                    Record::Cycle(CycleRecord {
                        cycle: i as u64,
                        t_ns,
                        wake_late_ns: r % 20_000,
                        compute_ns: r % 50_000,
                        mode: [Mode::Single, Mode::Preload, Mode::PreloadBias][i % 3],
                        target_rad: 1.5,
                        setpoint_rad: 1.0 / 3.0,
                        output_rad: if i % 90 == 7 { f64::NAN } else { 0.25 },
                        delta_rad: 0.001,
                        n_drives,
                        drives,
                        missed_frames: (r % 3) as u32,
                        late_frames: (r % 2) as u32,
                        skipped_deadlines: ((r >> 3) % 3) as u32,
                        axis_state: AxisState::Enabled,
                        health: Health { backlash_crossings: r % 7, preload_torque_nm: 1.5, ..Health::default() },
                        ramping: r % 2 == 0,
                    })
                }
                _ => {
                    let kind = match (i / 10) % 4 {
                        0 => EventKind::DrivesEnabled,
                        1 => EventKind::MoveAccepted { target_rad: -0.5 },
                        2 => EventKind::Fault {
                            node_id: (1 + r % 4) as u8,
                            code: faults[(i / 40) % faults.len()],
                            policy: Policy::Degrade,
                        },
                        _ => EventKind::DrivesDisabled,
                    };
                    Record::Event(Event { t_ns, kind })
                }
            }
        })
        .collect()
}

pub(crate) fn all_files(dir: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir).unwrap().map(|e| e.unwrap().path()).collect();
    v.sort();
    v
}

pub(crate) fn cycles_then_frames(n_cycles: u64) -> Vec<Record> {
    let mut out = Vec::new();
    for k in 0..n_cycles {
        let t_ns = k * 1_000_000;
        for id in [0x080u32, 0x181, 0x182, 0x28A, 0x201, 0x202] {
            let frame = Frame::from_raw(id, &(k ^ u64::from(id)).to_le_bytes()[..4]).unwrap();
            out.push(Record::Frame(FrameRecord { t_ns, direction: Direction::Rx, frame, kernel_ts_ns: None }));
        }
        out.push(Record::Cycle(CycleRecord { cycle: k, t_ns, n_drives: 2, ..CycleRecord::default() }));
    }
    out
}
