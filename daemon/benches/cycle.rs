//! Cost of one control cycle: the control-law step for 2, 4 and 8 drives, and a whole cycle
//! (SYNC, emulator, TPDOs, law, RPDOs, record, status) on the in-memory bus.
//!
//!     cargo bench -p tandem-daemon --bench cycle

use std::hint::black_box;

use criterion::{Criterion, criterion_group, criterion_main};
use tandem_daemon::config::Config;
use tandem_daemon::control::{Assist, ControlParams, Controller, Inputs};
use tandem_daemon::cycle::clock::StepClock;
use tandem_daemon::embedded;
use tandem_daemon::telemetry::{MAX_DRIVES, Mode};

fn params(n: usize) -> ControlParams {
    let mut eps = [0.0; MAX_DRIVES];
    for (i, e) in eps.iter_mut().enumerate().take(n) {
        *e = if i % 2 == 0 { 1f64.to_radians() } else { -1f64.to_radians() };
    }
    ControlParams {
        mode: Mode::PreloadBias,
        n_drives: n,
        kp_nm_per_rad: 150.0,
        kd_nms_per_rad: 1.5,
        ki_single_nm_per_rad_s: 500.0,
        velocity_filter_hz: 200.0,
        eps_rad: eps,
        alpha_per_s: 10.0,
        delta_limit_rad: 1f64.to_radians(),
        delta_kp: 4.0,
        delta_kd_s: 0.02,
        torque_limit_nm: [10.0; MAX_DRIVES],
        velocity_limit_rad_s: 3.0,
        accel_limit_rad_s2: 30.0,
        position_min_rad: -1.0,
        position_max_rad: 2.0,
        assist: Assist::default(),
    }
}

fn law(c: &mut Criterion) {
    for n in [2usize, 4, 8] {
        let mut ctl = Controller::new(params(n), 0.2);
        ctl.set_target(0.5);
        let mut k = 0u64;
        c.bench_function(&format!("control_law_step/{n}_drives"), |b| {
            b.iter(|| {
                k += 1;
                let x = 0.2 + (k % 1000) as f64 * 1e-4;
                let mut inputs = Inputs {
                    output_rad: x,
                    output_fresh: true,
                    actuator_fresh: [true; MAX_DRIVES],
                    ..Inputs::default()
                };
                for a in inputs.actuator_rad.iter_mut().take(n) {
                    *a = x;
                }
                black_box(ctl.step(black_box(&inputs), 1e-3))
            })
        });
    }
}

fn whole_cycle(c: &mut Criterion) {
    let cfg = match Config::embedded() {
        Ok(c) => c,
        Err(e) => panic!("{e}"),
    };
    let mut r = match embedded::runner(&cfg, StepClock::new(), Some(1)) {
        Ok(r) => r,
        Err(e) => panic!("{e}"),
    };
    if let Err(e) = r.bring_up() {
        panic!("{e}");
    }
    let mut k = 0u64;
    c.bench_function("whole_cycle/2_drives_embedded_emulator", |b| {
        b.iter(|| {
            k += 1;
            if k.is_multiple_of(3000) {
                let t = if (k / 3000).is_multiple_of(2) { 30.0f64 } else { 40.0 };
                r.set_target(t.to_radians());
            }
            r.run_cycle();
        })
    });
}

criterion_group!(benches, law, whole_cycle);
criterion_main!(benches);
