//! The daemon on the in-memory bus's bit-rate model: at 1 kHz nothing the control law sees
//! changes; near the frame budget the frames still fit; below what one cycle's frames need on
//! the wire, TPDOs come after their receive window.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use tandem_daemon::clock::{BusClock, StepClock};
use tandem_daemon::config::{Config, EMBEDDED_SIM_TOML};
use tandem_daemon::embedded;
use tandem_daemon::telemetry::AxisState;
use tandem_drivers::MemBus;
use tandem_drivers::bus::Transmission;
use tandem_drivers::cia301::{self, CobKind};

fn config(period_us: u64, window_us: u64) -> Config {
    let text = EMBEDDED_SIM_TOML
        .replace("period_us = 1000", &format!("period_us = {period_us}"))
        .replace("receive_window_us = 600", &format!("receive_window_us = {window_us}"));
    Config::from_toml("config/sim.toml", &text).unwrap()
}

/// Per cycle, the latest end of a TPDO answering its SYNC after that SYNC was queued, ns.
fn tpdo_done_after_sync_ns(log: &[Transmission]) -> Vec<u64> {
    let kind = |t: &Transmission| t.frame.standard_id().map(cia301::classify);
    let syncs: Vec<u64> = log.iter().filter(|t| kind(t) == Some(CobKind::Sync)).map(|t| t.queued_ns).collect();
    let mut done = vec![0u64; syncs.len()];
    for t in log.iter().filter(|t| matches!(kind(t), Some(CobKind::Tpdo { .. }))) {
        if let Some(k) = syncs.partition_point(|&s| s <= t.queued_ns).checked_sub(1) {
            done[k] = done[k].max(t.end_ns - syncs[k]);
        }
    }
    done
}

#[test]
fn at_1_khz_the_bit_rate_model_changes_nothing_the_control_law_sees() {
    let cfg = config(1000, 600);
    let plant = embedded::plant_for(&cfg).unwrap();
    let plain_bus = MemBus::new();
    let mut plain = embedded::runner_on(&cfg, StepClock::new(), &plant, &plain_bus).unwrap();
    let timed_bus = MemBus::new().with_bit_rate(1_000_000).with_log();
    let mut timed = embedded::runner_on(&cfg, BusClock::new(&timed_bus), &plant, &timed_bus).unwrap();
    plain.bring_up().unwrap();
    timed.bring_up().unwrap();
    assert_eq!(timed.cycle(), plain.cycle(), "bring-up took as many cycles");
    for k in 0..4000u64 {
        if k % 1000 == 0 {
            let t = if (k / 1000) % 2 == 0 { 30f64 } else { 20.0 };
            plain.set_target(t.to_radians());
            timed.set_target(t.to_radians());
        }
        plain.run_cycle();
        timed.run_cycle();
        assert_eq!(
            timed.output_position_rad().to_bits(),
            plain.output_position_rad().to_bits(),
            "cycle {k}: the output encoder reading differs"
        );
        assert_eq!(
            timed.sim().emulator().plant().output_position_rad().to_bits(),
            plain.sim().emulator().plant().output_position_rad().to_bits(),
            "cycle {k}: the plant differs"
        );
    }
    assert_eq!(timed.axis_state(), AxisState::Enabled);
    // And the frames did take time: SYNC 55 us, two 8-byte TPDOs 270, the encoder's 95.
    let done = tpdo_done_after_sync_ns(&timed_bus.take_transmissions());
    let steady = &done[done.len() - 3000..];
    assert_eq!(steady.iter().min(), Some(&420_000));
    assert!(steady.iter().all(|&d| d <= 600_000), "every TPDO inside the 600 us window");
}

#[test]
fn near_the_budget_the_frames_fit_and_below_one_cycles_frames_they_do_not() {
    // 2 drives at 1 Mbit/s: SYNC + 2 TPDOs + the encoder TPDO + 2 RPDOs = 610 bit-times a cycle,
    // and the budget with the daemon's heartbeat 675 (config::bits_per_cycle).
    let run = |period_us: u64| {
        let cfg = config(period_us, period_us - 190);
        let plant = embedded::plant_for(&cfg).unwrap();
        let bus = MemBus::new().with_bit_rate(1_000_000).with_log();
        let mut r = embedded::runner_on(&cfg, BusClock::new(&bus), &plant, &bus).unwrap();
        let up = r.bring_up();
        let _ = bus.take_transmissions();
        if up.is_ok() {
            r.set_target(30f64.to_radians());
            for _ in 0..3000 {
                r.run_cycle();
            }
        }
        let late = tpdo_done_after_sync_ns(&bus.take_transmissions())
            .iter()
            .filter(|&&d| d > (period_us - 190) * 1000)
            .count();
        (up.is_ok() && r.axis_state() == AxisState::Enabled, late)
    };
    assert_eq!(run(760), (true, 0), "760 us (89 % of the budget's rate) fits");
    // Below 610 us the axis either cannot even be brought up or its TPDOs come late.
    let (ok, late) = run(600);
    assert!(!ok || late > 1000, "600 us is less than one cycle's 610 bit-times: {late} late TPDO cycles of 3000");
}
