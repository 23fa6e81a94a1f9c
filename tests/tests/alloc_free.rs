//! The control thread never allocates once running: a counting global allocator watches
//! 100,000 steady-state cycles on the embedded emulator, with moves, mode changes, a fault, a
//! reset, recording and status publishing all active; and the daemon's calibration path (a job
//! stepped between cycles, cancelled or run to the end, tables installed) neither allocates nor
//! frees there; nor does a SocketCAN error (an errno) met on every send and receive.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

use tandem_daemon::config::Config;
use tandem_daemon::cycle::clock::StepClock;
use tandem_daemon::embedded;
use tandem_daemon::recording::{self, RecorderConfig};
use tandem_daemon::telemetry::{AxisState, Command, Mode, StatusSnapshot};
use tandem_drivers::MemBus;
use tandem_sim::faults::{Fault, FaultKind};

struct Counting;

// Counted per thread: the tests run in parallel, and one test's allocations (the_counter_counts
// makes one on purpose) must not show up in another's count.
thread_local! {
    static ARMED: Cell<bool> = const { Cell::new(false) };
    static ALLOCS: Cell<u64> = const { Cell::new(0) };
    static FREES: Cell<u64> = const { Cell::new(0) };
}

fn bump(counter: &'static std::thread::LocalKey<Cell<u64>>) {
    if ARMED.with(Cell::get) {
        counter.with(|c| c.set(c.get() + 1));
    }
}

// SAFETY: forwards every call to the system allocator unchanged; it only counts.
#[allow(unsafe_code)]
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        bump(&ALLOCS);
        // SAFETY: same contract as the caller's.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        bump(&FREES);
        // SAFETY: same contract as the caller's.
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        bump(&ALLOCS);
        // SAFETY: same contract as the caller's.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

/// Allocations and frees on this thread while `f` runs.
fn armed_both<T>(f: impl FnOnce() -> T) -> (T, u64, u64) {
    let (a0, f0) = (ALLOCS.with(Cell::get), FREES.with(Cell::get));
    ARMED.with(|a| a.set(true));
    let out = f();
    ARMED.with(|a| a.set(false));
    (out, ALLOCS.with(Cell::get) - a0, FREES.with(Cell::get) - f0)
}

fn armed<T>(f: impl FnOnce() -> T) -> (T, u64) {
    let before = ALLOCS.with(Cell::get);
    ARMED.with(|a| a.set(true));
    let out = f();
    ARMED.with(|a| a.set(false));
    (out, ALLOCS.with(Cell::get) - before)
}

#[test]
fn the_counter_counts() {
    let (v, a) = armed(|| vec![1u8; 64]);
    assert_eq!(v.len(), 64);
    assert_eq!(a, 1);
}

#[test]
fn no_allocation_in_100k_cycles_with_moves_modes_a_fault_and_a_reset() {
    // Every model-based part of the law on (control::Assist), as `tuning::gains::tune` sets them.
    let text =
        tandem_daemon::config::EMBEDDED_SIM_TOML.replace("policy = \"stop_all\"", "policy = \"degrade\"").replace(
            "[control]\n",
            "[control]\nfriction_ff_pos_nm = 0.75\nfriction_ff_neg_nm = 0.75\nviscous_ff_nms_per_rad = 0.15\n\
         inertia_ff_kgm2 = 0.028\ngravity_ff_nm = 0.1\nintegral_band_counts = 1.0\nbreakaway_give_back = 0.17\n\
         breakaway_ramp_nm_per_s = 9.0\n",
        );
    let cfg = Config::from_toml("config/sim.toml", &text).unwrap();
    assert!(!cfg.control.assist.is_off());
    let plant = embedded::plant_for(&cfg).unwrap();
    let bus = MemBus::new();
    let path = std::env::temp_dir().join(format!("tandem-alloc-{}.mcap", std::process::id()));
    let (sink, rec) = recording::start(RecorderConfig::new(&path), &[]).unwrap();
    let (st_in, mut st_out) = triple_buffer::triple_buffer(&StatusSnapshot::default());
    let (mut tx, rx) = rtrb::RingBuffer::new(64);
    let mut r = embedded::runner_on(&cfg, StepClock::new(), &plant, &bus)
        .unwrap()
        .with_recorder(sink)
        .with_status(st_in)
        .with_commands(rx);
    r.bring_up().unwrap();
    // Warm-up outside the count: first move and its settling.
    tx.push(Command::move_to(30f64.to_radians())).unwrap();
    for _ in 0..2000 {
        r.run_cycle();
    }
    let mut total = 0;
    let mut n = 0u64;
    let targets = [20.0f64, 60.0, 35.0, 80.0, 10.0];
    for (k, t) in targets.iter().enumerate() {
        tx.push(Command::move_to(t.to_radians())).unwrap();
        if k == 2 {
            tx.push(Command::SetMode(Mode::Preload)).unwrap();
        }
        if k == 3 {
            tx.push(Command::SetMode(Mode::PreloadBias)).unwrap();
        }
        let ((), a) = armed(|| {
            for _ in 0..10_000 {
                r.run_cycle();
            }
        });
        total += a;
        n += 10_000;
    }
    // A fault (degrade), then a reset and more moves.
    let ((), a) = armed(|| r.sim_mut().inject(Fault::node(2, FaultKind::Drop { fraction: 1.0 })));
    total += a;
    let ((), a) = armed(|| {
        for _ in 0..10_000 {
            r.run_cycle();
        }
    });
    total += a;
    n += 10_000;
    assert_eq!(r.axis_state(), AxisState::Degraded);
    r.sim_mut().clear_faults();
    tx.push(Command::FaultReset).unwrap();
    let ((), a) = armed(|| {
        for _ in 0..10_000 {
            r.run_cycle();
        }
    });
    total += a;
    n += 10_000;
    assert_eq!(r.axis_state(), AxisState::Enabled, "reset worked");
    for t in [45.0f64, 15.0] {
        tx.push(Command::move_to(t.to_radians())).unwrap();
        let ((), a) = armed(|| {
            for _ in 0..15_000 {
                r.run_cycle();
            }
        });
        total += a;
        n += 15_000;
    }
    let _ = st_out.read();
    assert!(n >= 100_000);
    assert_eq!(total, 0, "{total} allocations in {n} control cycles");
    r.shutdown();
    drop(r);
    rec.finish().unwrap();
    std::fs::remove_file(&path).ok();
}

#[test]
fn the_calibration_path_neither_allocates_nor_frees_on_the_control_thread() {
    use tandem_daemon::calibration::service::{self, Spec};
    use tandem_daemon::calibration::{file::FitParams, job::EpsSearch, job::JobParams, mlp::MlpParams};
    use tandem_proto::request::Tune;

    let dir = std::env::temp_dir().join(format!("tandem-alloc-cal-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let cfg = Config::embedded().unwrap();
    let plant = embedded::plant_for(&cfg).unwrap();
    let bus = MemBus::new();
    let (st_in, mut st_out) = triple_buffer::triple_buffer(&StatusSnapshot::default());
    let (mut tx, rx) = rtrb::RingBuffer::new(64);
    let mut r = embedded::runner_on(&cfg, StepClock::new(), &plant, &bus).unwrap().with_status(st_in).with_commands(rx);
    r.bring_up().unwrap();
    let (cal, mut control, worker) = service::start(&cfg, None).unwrap();
    tx.push(Command::move_to(20f64.to_radians())).unwrap();
    for _ in 0..1500 {
        control.before_cycle(&mut r);
        r.run_cycle();
    }
    let spec = |out: &str, repeats: usize, eps: EpsSearch| Spec {
        params: JobParams { grid_rad: JobParams::grid_deg(10.0, 40.0, 10.0), eps, repeats, ..JobParams::modest() },
        fit: FitParams { mlp: MlpParams { iterations: 500, ..MlpParams::default() }, ..FitParams::default() },
        out: Some(dir.join(out)),
        tune: Tune::No,
        eps_given: true,
        tune_repeats: 2,
    };
    let (mut allocs, mut frees, mut cycles) = (0, 0, 0u64);
    // Run cycles in counted chunks of 1000 until the service reports `want` (the status is
    // read between chunks, outside the count: it builds JSON).
    let mut run_until = |r: &mut _, control: &mut service::ControlSide, want: &dyn Fn(&serde_json::Value) -> bool| {
        for _ in 0..400 {
            let ((), a, f) = armed_both(|| {
                for _ in 0..1000 {
                    control.before_cycle(r);
                    tandem_daemon::cycle::runner::Runner::run_cycle(r);
                }
            });
            allocs += a;
            frees += f;
            cycles += 1000;
            // The worker fits and writes in real time while the stepped loop runs ahead.
            std::thread::sleep(std::time::Duration::from_millis(2));
            if want(&serde_json::Value::Object(cal.status())) {
                return;
            }
        }
        panic!("the calibration service never reached the state wanted: {:?}", cal.status());
    };
    // 1. A job cancelled midway: the mode is switched to preload, the job stepped, cancelled,
    //    the mode restored.
    let one = EpsSearch::Candidates(vec![0.75f64.to_radians()]);
    cal.start(spec("never.toml", 6, one), st_out.read()).unwrap();
    run_until(&mut r, &mut control, &|s| s["positionings_done"].as_u64() >= Some(3));
    cal.cancel().unwrap();
    run_until(&mut r, &mut control, &|s| s["state"] == "cancelled");
    assert_eq!(cal.status()["in_force"]["origin"], "none");
    // 2. A job to the end, with the golden-section search: fitted and written by the worker,
    //    its table installed here and the previous one (none) handed back.
    let golden = EpsSearch::Golden { lo_rad: 0.3f64.to_radians(), hi_rad: 1.5f64.to_radians(), evaluations: 3 };
    cal.start(spec("cal.toml", 2, golden), st_out.read()).unwrap();
    run_until(&mut r, &mut control, &|s| s["in_force"]["job"] == 2);
    // 3. A file loaded over it: the job's table is handed back to be freed elsewhere.
    cal.load(&dir.join("cal.toml"), Some("mlp")).unwrap();
    run_until(&mut r, &mut control, &|s| s["in_force"]["origin"] == "load");
    // 4. A tuning alone: the identification experiments run on the control thread (their
    //    storage allocated by the API thread), the worker estimates, tunes and writes, the
    //    tuning-only table comes in with its gains.
    let tune_only = Spec { tune: Tune::Only, ..spec("tuned.toml", 2, EpsSearch::Candidates(vec![1f64.to_radians()])) };
    cal.start(tune_only, st_out.read()).unwrap();
    run_until(&mut r, &mut control, &|s| s["in_force"]["job"] == 3 || s["state"] == "failed");
    assert_eq!(cal.status()["state"], "done", "{:?}", cal.status());
    assert_eq!(r.axis_state(), AxisState::Enabled);
    assert_eq!(r.controller().mode(), Mode::PreloadBias, "the configured mode is back");
    assert!(r.calibration().is_some());
    let file = tandem_daemon::calibration::file::CalibrationFile::read(&dir.join("cal.toml")).unwrap();
    assert_eq!((file.search.method.as_str(), file.search.positionings), ("golden", 24));
    eprintln!("calibration path: {allocs} allocations, {frees} frees in {cycles} control cycles");
    assert_eq!((allocs, frees), (0, 0), "{allocs} allocations and {frees} frees in {cycles} control cycles");
    drop(worker);
    r.shutdown();
    std::fs::remove_dir_all(&dir).ok();
}

/// `Table::offsets` runs on the control thread at each accepted move; with delta per approach
/// direction it evaluates one more spline, still without allocating.
#[test]
fn direction_aware_table_offsets_do_not_allocate() {
    use tandem_daemon::calibration::spline::Spline;
    use tandem_daemon::calibration::{Directional, Model, Table};
    let x: Vec<f64> = (0..18).map(|i| (5.0 + 5.0 * f64::from(i)).to_radians()).collect();
    let fit = |f: &dyn Fn(f64) -> f64| Spline::fit(&x, &x.iter().map(|v| f(*v)).collect::<Vec<_>>(), 8).unwrap().0;
    let mut pattern = [0.0; tandem_daemon::telemetry::MAX_DRIVES];
    pattern[..2].copy_from_slice(&[1.0, -1.0]);
    let table = Table::new(2, pattern, x[0], x[17], Model::Spline { eps: fit(&|_| 0.013), delta: fit(&|v| 1e-3 * v) })
        .with_directional(Some(Directional {
            from_below: fit(&|v| 1e-3 * v - 7e-4),
            from_above: fit(&|v| 1e-3 * v + 7e-4),
        }));
    let (sum, allocs) = armed(|| {
        let mut sum = 0.0;
        for k in 0..10_000 {
            let t = (5.0 + 85.0 * f64::from(k) / 9999.0).to_radians();
            let from = if k % 2 == 0 { t - 0.05 } else { t + 0.05 };
            sum += table.offsets(t, from).map_or(0.0, |o| o.delta_rad + o.eps_rad[0]);
        }
        sum
    });
    assert!(sum.is_finite() && sum != 0.0);
    assert_eq!(allocs, 0, "Table::offsets allocated {allocs} times");
}

/// The commands the recorder now records, every one of them, and sends the bus refuses (each a
/// `/can/send_errors` record): no allocation on the control thread either.
#[test]
fn no_allocation_recording_every_command_and_refused_sends() {
    use tandem_daemon::telemetry::LiveParams;
    let cfg = Config::from_toml("config/sim.toml", tandem_daemon::config::EMBEDDED_SIM_TOML).unwrap();
    let plant = embedded::plant_for(&cfg).unwrap();
    let bus = MemBus::new();
    let path = std::env::temp_dir().join(format!("tandem-alloc-cmds-{}.mcap", std::process::id()));
    let (mut sink, rec) = recording::start(RecorderConfig::new(&path), &[]).unwrap();
    // Stepped: wait for the recorder rather than drop, so the count below is exact.
    sink.set_lossless(true);
    let (st_in, _st_out) = triple_buffer::triple_buffer(&StatusSnapshot::default());
    let (mut tx, rx) = rtrb::RingBuffer::new(64);
    let mut r = embedded::runner_on(&cfg, StepClock::new(), &plant, &bus)
        .unwrap()
        .with_recorder(sink)
        .with_status(st_in)
        .with_commands(rx);
    r.bring_up().unwrap();
    tx.push(Command::move_to(30f64.to_radians())).unwrap();
    for _ in 0..2000 {
        r.run_cycle();
    }
    let live = LiveParams {
        control: cfg.control,
        in_position_rad: cfg.axis.in_position_counts as f64 * cfg.output_count_rad(),
        following_error_limit_rad: cfg.supervision.following_error_limit_rad,
        torque_difference_limit_nm: cfg.supervision.torque_difference_limit_nm,
    };
    let script = [
        Command::Move { target_rad: 50f64.to_radians(), velocity_limit_rad_s: 0.5, accel_limit_rad_s2: 0.0 },
        Command::Stop,
        Command::move_to(20f64.to_radians()),
        Command::QuickStop,
        Command::SetParams(live),
        Command::Disable,
        Command::Enable,
        Command::SetMode(Mode::Single),
        Command::FaultReset,
        Command::SetMode(Mode::PreloadBias),
        Command::move_to(25f64.to_radians()),
    ];
    let mut total = 0;
    for c in script {
        tx.push(c).unwrap();
        let ((), a) = armed(|| {
            for _ in 0..1500 {
                r.run_cycle();
            }
        });
        total += a;
    }
    assert_eq!(r.axis_state(), AxisState::Enabled);
    // A full transmit queue: refused sends, then the fault they cause.
    let ((), a) = armed(|| {
        r.sim_mut().inject(Fault::bus(FaultKind::FillTxQueue));
        for _ in 0..500 {
            r.run_cycle();
        }
    });
    total += a;
    assert_eq!(total, 0, "{total} allocations");
    r.sim_mut().clear_faults();
    r.shutdown();
    drop(r);
    let stats = rec.finish().unwrap();
    assert_eq!((stats.commands, stats.dropped), (12, 0), "every command recorded: {stats:?}");
    assert!(stats.send_errors > 0, "{stats:?}");
    std::fs::remove_file(&path).ok();
}

#[test]
fn no_allocation_on_the_timed_bus_with_moves_and_frames_waiting_for_the_wire() {
    // 2 drives at 800 us on a 1 Mbit/s bus: 84 % of the frame budget, so frames queue behind
    // each other and behind the heartbeats; the bit-rate model's queues must not grow.
    let text = tandem_daemon::config::EMBEDDED_SIM_TOML
        .replace("period_us = 1000", "period_us = 800")
        .replace("receive_window_us = 600", "receive_window_us = 610");
    let cfg = Config::from_toml("config/sim.toml", &text).unwrap();
    let plant = embedded::plant_for(&cfg).unwrap();
    let bus = MemBus::new().with_bit_rate(1_000_000);
    let (st_in, mut st_out) = triple_buffer::triple_buffer(&StatusSnapshot::default());
    let mut r = embedded::runner_on(&cfg, tandem_daemon::cycle::clock::BusClock::new(&bus), &plant, &bus)
        .unwrap()
        .with_status(st_in);
    r.bring_up().unwrap();
    r.set_target(30f64.to_radians());
    for _ in 0..2000 {
        r.run_cycle();
    }
    let mut total = 0;
    for t in [40.0f64, 20.0, 35.0, 25.0, 30.0] {
        r.set_target(t.to_radians());
        let ((), a) = armed(|| {
            for _ in 0..4_000 {
                r.run_cycle();
            }
        });
        total += a;
    }
    assert_eq!(r.axis_state(), AxisState::Enabled);
    assert_eq!(st_out.read().missed_frames_total, 0);
    assert_eq!(total, 0, "{total} allocations in 20,000 cycles on the timed bus");
}

#[test]
fn no_allocation_taking_late_tpdos_and_raising_the_late_event() {
    // The receive window closes at 380 us, before the encoder's TPDO ends (420 us): it is late
    // in every cycle, taken before the next SYNC, and after 50 cycles the `late_frames` event is
    // recorded, all inside the armed section.
    let text = tandem_daemon::config::EMBEDDED_SIM_TOML.replace("receive_window_us = 600", "receive_window_us = 380");
    let cfg = Config::from_toml("config/sim.toml", &text).unwrap();
    let plant = embedded::plant_for(&cfg).unwrap();
    let bus = MemBus::new().with_bit_rate(1_000_000);
    let path = std::env::temp_dir().join(format!("tandem-alloc-late-{}.mcap", std::process::id()));
    let (mut sink, rec) = recording::start(RecorderConfig::new(&path), &[]).unwrap();
    sink.set_lossless(true);
    let (st_in, mut st_out) = triple_buffer::triple_buffer(&StatusSnapshot::default());
    let mut r = embedded::runner_on(&cfg, tandem_daemon::cycle::clock::BusClock::new(&bus), &plant, &bus)
        .unwrap()
        .with_recorder(sink)
        .with_status(st_in);
    r.bring_up().unwrap();
    r.set_target(30f64.to_radians());
    let ((), a) = armed(|| {
        for _ in 0..3_000 {
            r.run_cycle();
        }
    });
    assert_eq!(r.axis_state(), AxisState::Enabled);
    let s = st_out.read();
    assert!(s.late_frames_total >= 3_000, "{} late frames", s.late_frames_total);
    r.shutdown();
    drop(r);
    rec.finish().unwrap();
    let file = tandem_daemon::recording::read(&path).unwrap();
    std::fs::remove_file(&path).ok();
    assert_eq!(file.events.iter().filter(|e| e["kind"] == "late_frames").count(), 1);
    assert_eq!(a, 0, "{a} allocations in 3,000 cycles with late TPDOs");
}

/// A bus whose sends and receives fail, while `failing` is set, exactly as a SocketCAN socket
/// whose interface broke fails (EIO, through the backend's own errno mapping); otherwise the
/// in-memory bus.
struct BrokenSocket {
    inner: tandem_drivers::MemEndpoint,
    failing: std::rc::Rc<Cell<bool>>,
}

/// EIO, as the kernel gives it.
const EIO: i32 = 5;

fn eio(frame: Option<tandem_drivers::Frame>) -> tandem_drivers::BusError {
    tandem_drivers::socketcan_bus::error_from_errno(tandem_drivers::IfName::new("can0"), EIO, frame)
}

impl tandem_drivers::CanBus for BrokenSocket {
    fn send(&mut self, frame: &tandem_drivers::Frame) -> Result<(), tandem_drivers::BusError> {
        if self.failing.get() {
            return Err(eio(Some(*frame)));
        }
        self.inner.send(frame)
    }
    fn recv(&mut self, deadline_ns: u64) -> Result<Option<tandem_drivers::Received>, tandem_drivers::BusError> {
        if self.failing.get() {
            return Err(eio(None));
        }
        self.inner.recv(deadline_ns)
    }
}

#[test]
fn no_allocation_when_every_send_and_receive_fails_with_an_errno() {
    let cfg = Config::from_toml("config/sim.toml", tandem_daemon::config::EMBEDDED_SIM_TOML).unwrap();
    let plant = embedded::plant_for(&cfg).unwrap();
    let bus = MemBus::new();
    let path = std::env::temp_dir().join(format!("tandem-alloc-eio-{}.mcap", std::process::id()));
    let (mut sink, rec) = recording::start(RecorderConfig::new(&path), &[]).unwrap();
    sink.set_lossless(true);
    let (st_in, _st_out) = triple_buffer::triple_buffer(&StatusSnapshot::default());
    let failing = std::rc::Rc::new(Cell::new(false));
    let socket = BrokenSocket { inner: bus.endpoint(), failing: failing.clone() };
    let sim = embedded::sim_on(&plant, &bus).unwrap();
    let mut r = tandem_daemon::cycle::Runner::new(&cfg, socket, StepClock::new(), sim)
        .unwrap()
        .with_recorder(sink)
        .with_status(st_in);
    r.bring_up().unwrap();
    r.set_target(20f64.to_radians());
    for _ in 0..500 {
        r.run_cycle();
    }
    assert_eq!(r.axis_state(), AxisState::Enabled);
    // Every send refused (recorded as a send error), every receive an error: the TPDOs stay
    // away until the axis faults on them, all inside the armed section.
    let ((), a) = armed(|| {
        failing.set(true);
        for _ in 0..200 {
            r.run_cycle();
        }
    });
    assert_eq!(r.axis_state(), AxisState::Faulted, "{:?}", r.last_fault());
    assert_eq!(a, 0, "{a} allocations with every send and receive failing");
    // The words come only where the error is displayed, here off the control thread.
    let text = eio(None).to_string();
    assert!(text.starts_with("CAN I/O error on 'can0': ") && text.ends_with("(errno 5)"), "{text}");
    failing.set(false);
    r.shutdown();
    drop(r);
    let stats = rec.finish().unwrap();
    assert!(stats.send_errors >= 200, "{stats:?}");
    std::fs::remove_file(&path).ok();
}

/// The whole bring-up of an out_of_box axis (NMT reset, boot-up, identity with its segmented
/// 0x1008, 0x1017, every PDO written, the factor group, CST, NMT start, CiA 402, ramp-in) and
/// a fault_reset's re-configuration run on the control thread without allocating, with the
/// identities they read handed to the recorder and published in the status. (The emulator
/// answers in the same thread; it allocates neither.)
#[test]
fn no_allocation_in_an_out_of_box_bring_up_and_its_reconfiguration() {
    // config/sim.toml's devices are out_of_box (the emulator's default).
    let text = tandem_daemon::config::EMBEDDED_SIM_TOML.to_string();
    let cfg = Config::from_toml("config/sim.toml", &text).unwrap();
    let plant = embedded::plant_for(&cfg).unwrap();
    let bus = MemBus::new();
    let path = std::env::temp_dir().join(format!("tandem-alloc-oob-{}.mcap", std::process::id()));
    let (mut sink, rec) = recording::start(RecorderConfig::new(&path), &[]).unwrap();
    sink.set_lossless(true);
    let (st_in, mut st_out) = triple_buffer::triple_buffer(&StatusSnapshot::default());
    let mut r =
        embedded::runner_on(&cfg, StepClock::new(), &plant, &bus).unwrap().with_recorder(sink).with_status(st_in);
    let (result, n) = armed(|| r.bring_up());
    result.unwrap();
    assert_eq!(n, 0, "allocations in the bring-up");
    // A lost drive stops the axis; fault_reset from there configures every member again.
    r.sim_mut()
        .inject(Fault { target: tandem_sim::faults::FaultTarget::Node(1), kind: FaultKind::Drop { fraction: 1.0 } });
    for _ in 0..100 {
        r.run_cycle();
    }
    assert_eq!(r.axis_state(), AxisState::Faulted);
    r.sim_mut().clear_faults();
    let (enabled, n) = armed(|| {
        r.command(Command::FaultReset);
        for _ in 0..3000 {
            r.run_cycle();
            if r.axis_state() == AxisState::Enabled {
                return true;
            }
        }
        false
    });
    assert!(enabled, "{:?} {:?}", r.axis_state(), r.last_configuration_error());
    assert_eq!(n, 0, "allocations in the re-configuration after fault_reset");
    assert!(st_out.read().drives[0].identity.is_some_and(|i| i.serial_number.is_some()));
    r.shutdown();
    drop(r);
    rec.finish().unwrap();
    let file = tandem_daemon::recording::read(&path).unwrap();
    std::fs::remove_file(&path).ok();
    assert_eq!(file.devices.len(), 2 * (cfg.axis.drives.len() + 1), "read at bring-up and again after the reset");
}

/// Identification's experiments run on the control thread: a gap shuttle and an axis breakaway
/// stepped by the runner, their traces in storage allocated before, and the recorded sweep (the
/// law moving, a watcher recording) allocate nothing; nor does the bumpless hand-back.
#[test]
fn identification_experiments_do_not_allocate() {
    use tandem_daemon::calibration::identify::{AxisPush, GapShuttle};
    use tandem_daemon::cycle::experiment::{Observation, Watch};
    let cfg = Config::embedded().unwrap();
    let plant = embedded::plant_for(&cfg).unwrap();
    let bus = MemBus::new();
    let mut r = embedded::runner_on(&cfg, StepClock::new(), &plant, &bus).unwrap();
    r.bring_up().unwrap();
    r.command(Command::SetMode(Mode::Preload));
    for _ in 0..800 {
        r.run_cycle();
    }
    let eps = r.controller().params().eps_rad;
    let count = r.actuator_count_rad(0).unwrap();
    let mut shuttle = GapShuttle::new(0, eps[0].signum(), count, 10.0, 4f64.to_radians(), 20_000);
    let mut push = AxisPush::new(1.0, 2, 10.0, 5_000);
    let mut seen = Vec::with_capacity(10_000);
    let ((), allocs, frees) = armed_both(|| {
        while !shuttle.done() {
            r.run_cycle_with(&mut shuttle);
        }
        for _ in 0..300 {
            r.run_cycle();
        }
        while !push.done() {
            r.run_cycle_with(&mut push);
        }
        for _ in 0..300 {
            r.run_cycle();
        }
        r.set_target(40f64.to_radians());
        let mut w = Watch(|o: &Observation| {
            if seen.len() < seen.capacity() {
                seen.push(o.output_rad);
            }
        });
        for _ in 0..3000 {
            r.run_cycle_with(&mut w);
        }
    });
    assert_eq!(r.axis_state(), AxisState::Enabled, "{:?}", r.last_fault());
    assert!(shuttle.flights.iter().filter(|f| f.ok).count() >= 6, "{:?}", shuttle.flights);
    assert!(push.moved.is_some());
    assert!(!seen.is_empty());
    assert_eq!((allocs, frees), (0, 0));
}

/// Several axes on one bus in one thread (`cycle::group`), as tandemd runs config/sim-robot.toml:
/// both buses, each group recording its frames and each axis its records, statuses published,
/// commands through rings, coordinated moves (`move_at`), a fault that stops one axis and the
/// robot's stop of every other: no allocation on either bus's control thread.
#[test]
fn no_allocation_with_several_axes_on_two_buses_coordinated_moves_and_a_robot_stop() {
    use tandem_daemon::config::RobotConfig;
    use tandem_daemon::cycle::group::{BusGroup, RobotStops};
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/sim-robot.toml");
    let robot = RobotConfig::from_path(&path).unwrap();
    let master = tandem_drivers::units::NodeId::new(robot.daemon().node_id).unwrap();
    let stops = RobotStops::new();
    let mut recorders = Vec::new();
    let mut buses = Vec::new();
    let mut rings = Vec::new();
    let mut outputs = Vec::new();
    for b in 0..robot.buses.len() {
        let axes: Vec<usize> = robot.axes_on(b).collect();
        let bus = MemBus::new();
        let file = std::env::temp_dir().join(format!("tandem-alloc-robot-{}-bus{b}.mcap", std::process::id()));
        let (mut sink, rec) = recording::start(RecorderConfig::new(&file), &[]).unwrap();
        sink.set_lossless(true);
        recorders.push((rec, file));
        let mut g = BusGroup::new(bus.endpoint(), StepClock::new(), axes.len(), master, robot.daemon().heartbeat_ms)
            .with_robot(robot.robot, stops.clone())
            .with_bus_recorder(sink);
        for &i in &axes {
            let cfg = &robot.axes[i].config;
            let file = std::env::temp_dir().join(format!("tandem-alloc-robot-{}-axis{i}.mcap", std::process::id()));
            let (mut sink, rec) = recording::start(RecorderConfig::new(&file), &[]).unwrap();
            sink.set_lossless(true);
            recorders.push((rec, file));
            let (st_in, st_out) = triple_buffer::triple_buffer(&StatusSnapshot::default());
            outputs.push(st_out);
            let (tx, rx) = rtrb::RingBuffer::new(64);
            rings.push((b, g.axes().len(), tx));
            g.add_axis(&cfg.axis_nodes(), |port, clock| {
                Ok(embedded::group_runner(cfg, port, clock, &bus)?
                    .with_recorder(sink)
                    .with_status(st_in)
                    .with_commands(rx))
            })
            .unwrap();
        }
        g.bring_up().unwrap();
        buses.push(g);
    }
    let run = |buses: &mut Vec<BusGroup<_, _, _>>, cycles: u32| {
        for _ in 0..cycles {
            for g in buses.iter_mut() {
                g.run_cycle();
            }
        }
    };
    // Warm-up outside the count: a first move of every axis.
    for (_, _, tx) in &mut rings {
        tx.push(Command::move_to(5f64.to_radians())).unwrap();
    }
    run(&mut buses, 3000);
    let mut total = 0;
    let mut n = 0u64;
    for (k, target) in [20.0f64, 40.0, 10.0, 30.0].iter().enumerate() {
        let start_ns = buses[0].now_ns() + 20_000_000;
        for (j, (_, _, tx)) in rings.iter_mut().enumerate() {
            let t = target + j as f64;
            let cmd = Command::MoveAt {
                target_rad: t.to_radians(),
                velocity_limit_rad_s: 1.0 + 0.1 * k as f64,
                accel_limit_rad_s2: 10.0,
                start_ns,
            };
            tx.push(cmd).unwrap();
        }
        let ((), a) = armed(|| run(&mut buses, 4000));
        total += a;
        n += 4000;
    }
    for g in &buses {
        for r in g.axes() {
            assert_eq!(r.axis_state(), AxisState::Enabled);
        }
    }
    // A fault on the gripper (bus 1): it stops, and the robot stops every other axis.
    let Some(gripper) = robot.axis_index("gripper") else { panic!() };
    let (gb, gj, _) = rings[gripper];
    let node = robot.axes[gripper].config.axis.drives[0].node_id;
    let ((), a) = armed(|| {
        buses[gb].axis_mut(gj).sim_mut().inject(Fault::node(node, FaultKind::Drop { fraction: 1.0 }));
        run(&mut buses, 2000);
    });
    total += a;
    n += 2000;
    for g in &buses {
        for r in g.axes() {
            assert_eq!(r.axis_state(), AxisState::Faulted);
        }
    }
    for o in &mut outputs {
        let _ = o.read();
    }
    assert_eq!(total, 0, "{total} allocations in {n} cycles of two buses, four axes");
    for g in &mut buses {
        g.shutdown();
    }
    drop(buses);
    for (rec, file) in recorders {
        let stats = rec.finish().unwrap();
        assert_eq!(stats.dropped, 0, "{stats:?}");
        std::fs::remove_file(&file).ok();
    }
}
