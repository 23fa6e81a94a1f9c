//! The out_of_box devices keep the emulator's hot path allocation-free: once configured, SYNCs,
//! mapped RPDOs and TPDOs, heartbeats and SDO transfers (expedited, segmented and refused)
//! allocate nothing, because the embedded emulator runs on the daemon's control thread.
//! Counted per thread by a global allocator, as tests/tests/alloc_free.rs does for the daemon.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

use tandem_drivers::Frame;
use tandem_drivers::cia301::{self, NmtCommand, SdoRequest, cob, od};
use tandem_drivers::cia402::{self, DriveRpdo};
use tandem_drivers::pdo::{self, PdoConfig, PdoKind};
use tandem_drivers::sdo::{SdoEvent, SdoSession};
use tandem_drivers::units::{NodeId, PerMille};
use tandem_sim::config::plant_from_file_text;
use tandem_sim::emulator::Emulator;

struct Counting;

thread_local! {
    static ARMED: Cell<bool> = const { Cell::new(false) };
    static ALLOCS: Cell<u64> = const { Cell::new(0) };
}

// SAFETY: forwards every call to the system allocator unchanged; it only counts.
#[allow(unsafe_code)]
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if ARMED.with(Cell::get) {
            ALLOCS.with(|c| c.set(c.get() + 1));
        }
        // SAFETY: same contract as the caller's.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: same contract as the caller's.
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if ARMED.with(Cell::get) {
            ALLOCS.with(|c| c.set(c.get() + 1));
        }
        // SAFETY: same contract as the caller's.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

/// Frames the emulator sent in one call, in a fixed array.
struct Sink {
    frames: [Frame; 64],
    n: usize,
}

impl Sink {
    fn new() -> Self {
        Self { frames: [Frame::default(); 64], n: 0 }
    }
    fn take(&mut self, emu: &mut Emulator, f: &Frame) -> &[Frame] {
        self.n = 0;
        let Self { frames, n } = self;
        emu.on_frame(f, &mut |r| {
            if let Some(slot) = frames.get_mut(*n) {
                *slot = r;
                *n += 1;
            }
        });
        &self.frames[..self.n]
    }
}

/// One SDO transfer to its end; true when it completed.
fn transfer(emu: &mut Emulator, sink: &mut Sink, s: &mut SdoSession, first: Frame) -> bool {
    let mut next = first;
    loop {
        sink.take(emu, &next);
        // A copy on the stack, so the sink can take the next answers.
        let (answers, count) = (sink.frames, sink.n);
        let mut sent = false;
        for r in &answers[..count] {
            match s.on_frame(r, 0) {
                Some(SdoEvent::Send(f)) => {
                    next = f;
                    sent = true;
                }
                Some(SdoEvent::Done(_)) => return true,
                Some(SdoEvent::Failed { .. }) => return false,
                None => {}
            }
        }
        if !sent {
            return false;
        }
    }
}

fn write(emu: &mut Emulator, sink: &mut Sink, n: NodeId, r: &SdoRequest) -> bool {
    let SdoRequest::Download { index, sub, data, len } = *r else { panic!("{r:?}") };
    let mut s = SdoSession::new(n);
    let f = s.start_download(index, sub, &data[..usize::from(len)], 0, 1).unwrap();
    transfer(emu, sink, &mut s, f)
}

#[test]
fn a_configured_out_of_box_plant_runs_without_allocating() {
    let text = include_str!("../../config/sim.toml")
        .replace("[plant]\nseed = 1\n", "[plant]\nprofile = \"out_of_box\"\nseed = 1\n")
        .replace("heartbeat_ms = 100\n\n[plant.actuator]", "\n[plant.actuator]");
    let cfg = plant_from_file_text(&text).map_err(|e| e.message).unwrap();
    let mut emu = Emulator::new(&cfg).unwrap();
    let mut sink = Sink::new();
    let nodes = [NodeId::new(1).unwrap(), NodeId::new(2).unwrap()];
    emu.advance_to(0, &mut |_| {});
    for &n in &nodes {
        assert!(write(&mut emu, &mut sink, n, &SdoRequest::download_u16(od::HEARTBEAT_PRODUCER, 0, 20)));
        for cfg in [
            PdoConfig {
                kind: PdoKind::Rpdo,
                n: 1,
                cob_id: u32::from(cob::RPDO1 + u16::from(n.get())),
                transmission_type: 1,
                mapping: pdo::tandem::DRIVE_RPDO1,
            },
            PdoConfig {
                kind: PdoKind::Tpdo,
                n: 1,
                cob_id: od::PDO_COB_ID_NO_RTR | u32::from(cob::TPDO1 + u16::from(n.get())),
                transmission_type: 1,
                mapping: pdo::tandem::DRIVE_TPDO1,
            },
        ] {
            for step in pdo::plan_configure(&cfg).unwrap().steps() {
                assert!(write(&mut emu, &mut sink, n, step), "{step:?}");
            }
        }
        assert!(write(&mut emu, &mut sink, n, &SdoRequest::download_i8(od::MODES_OF_OPERATION, 0, cia402::MODE_CST)));
    }
    sink.take(&mut emu, &cia301::encode_nmt(NmtCommand::Start, None));

    let sync = cia301::encode_sync(None);
    let mut tpdos = 0u64;
    let mut run = |emu: &mut Emulator, sink: &mut Sink, cycles: u64, t0: u64| {
        for k in 0..cycles {
            let t = t0 + k * 1_000_000;
            emu.advance_to(t, &mut |_| {});
            tpdos += sink.take(emu, &sync).iter().filter(|f| f.raw_id() == 0x181).count() as u64;
            let cw = if k < 3 {
                0x0006
            } else if k < 6 {
                0x0007
            } else {
                0x000F
            };
            let torque = PerMille(((k % 200) as i16 - 100) * 3);
            for &n in &nodes {
                sink.take(emu, &DriveRpdo { controlword: cw, target_torque: torque }.encode(n));
            }
            if k % 10 == 0 {
                let mut s = SdoSession::new(nodes[0]);
                let f = s.start_upload(0x1008, 0, 0, 1).unwrap();
                assert!(transfer(emu, sink, &mut s, f), "segmented upload");
                let f = s.start_upload(od::POSITION_ACTUAL, 0, 0, 1).unwrap();
                assert!(transfer(emu, sink, &mut s, f));
                let f = s.start_download(0x1A00, 1, &0x6064_0020u32.to_le_bytes(), 0, 1).unwrap();
                assert!(!transfer(emu, sink, &mut s, f), "refused while valid");
            }
        }
    };
    // Warm up, then count.
    run(&mut emu, &mut sink, 50, 1_000_000);
    ARMED.with(|a| a.set(true));
    let before = ALLOCS.with(Cell::get);
    run(&mut emu, &mut sink, 2000, 51_000_000);
    let allocs = ALLOCS.with(Cell::get) - before;
    ARMED.with(|a| a.set(false));
    assert_eq!(allocs, 0, "allocations on the hot path");
    assert_eq!(tpdos, 2050);
    assert_eq!(emu.drive_state(0), Some(cia402::State402::OperationEnabled));
    assert!(emu.plant().output_velocity_rad_s() != 0.0 || emu.applied_torque_nm(0) != 0.0);
}

#[test]
fn the_counter_counts() {
    ARMED.with(|a| a.set(true));
    let before = ALLOCS.with(Cell::get);
    let v = std::hint::black_box(vec![1u8; 64]);
    let allocs = ALLOCS.with(Cell::get) - before;
    ARMED.with(|a| a.set(false));
    assert_eq!((v.len(), allocs), (64, 1));
}
