//! A non-finite number on the control thread stops the axis safely instead of panicking it.
//!
//! `f64::clamp` panics when a bound is NaN (or min > max). Before this test one NaN gain reached
//! through `set_params` panicked the control thread: a NaN `delta_limit_rad` in the law's own
//! clamp at once, a NaN `kp` one disable later, in the runner's slew limit (the NaN torque was
//! kept as the last command and became the limit's bounds). Now a non-finite torque from the law
//! is the `law_not_finite` fault, under every policy: torque 0 and Disable voltage from that
//! cycle on (issue 16, item 7).

#![allow(clippy::unwrap_used, clippy::expect_used)]

use tandem_daemon::config::Config;
use tandem_daemon::telemetry::{AxisState, Command, FaultCode, LiveParams, Mode, Policy};
use tandem_drivers::cia402::State402;
use tandem_tests::{SimRunner, config_with_mode, run, stepped_runner};

fn live(cfg: &Config) -> LiveParams {
    LiveParams {
        control: cfg.control,
        in_position_rad: cfg.axis.in_position_counts as f64 * cfg.output_count_rad(),
        following_error_limit_rad: cfg.supervision.following_error_limit_rad,
        torque_difference_limit_nm: cfg.supervision.torque_difference_limit_nm,
    }
}

fn config(policy: Policy) -> Config {
    let text = config_with_mode(Mode::PreloadBias)
        .text
        .replace("policy = \"stop_all\"", &format!("policy = \"{}\"", policy.name()));
    Config::from_toml("config/sim.toml", &text).unwrap()
}

/// Enabled and at rest on a target, preload on.
fn holding(cfg: &Config) -> SimRunner {
    let mut r = stepped_runner(cfg, 3);
    assert!(r.set_target(10f64.to_radians()));
    run(&mut r, 1500);
    assert_eq!(r.axis_state(), AxisState::Enabled);
    assert_ne!(r.sim().emulator().applied_torque_nm(0), 0.0, "preload is on");
    r
}

/// The axis is faulted with `law_not_finite`, every drive has its torque off and is out of
/// Operation enabled, and disabling, resetting and re-enabling do not panic either.
fn assert_safe(r: &mut SimRunner) {
    assert_eq!(r.axis_state(), AxisState::Faulted);
    assert_eq!(r.last_fault(), Some((0, FaultCode::LawNotFinite)));
    run(r, 50);
    for i in 0..2 {
        assert_eq!(r.sim().emulator().applied_torque_nm(i), 0.0, "drive {i} torque off");
        assert_ne!(r.sim().emulator().drive_state(i), Some(State402::OperationEnabled), "drive {i} disabled");
    }
    r.command(Command::Disable);
    run(r, 200);
    r.command(Command::FaultReset);
    run(r, 2000);
    r.command(Command::Disable);
    run(r, 2000);
    r.command(Command::QuickStop);
    run(r, 50);
    for i in 0..2 {
        assert_eq!(r.sim().emulator().applied_torque_nm(i), 0.0, "drive {i} torque off after a reset");
    }
}

#[test]
fn a_nan_gain_faults_the_axis_with_torque_off_under_every_policy() {
    for policy in [Policy::StopAll, Policy::Degrade, Policy::Hold] {
        let cfg = config(policy);
        let mut r = holding(&cfg);
        let mut p = live(&cfg);
        p.control.kp_nm_per_rad = f64::NAN;
        r.command(Command::SetParams(p));
        run(&mut r, 1);
        assert_safe(&mut r);
    }
}

#[test]
fn a_nan_delta_limit_faults_the_axis_instead_of_panicking_in_clamp() {
    let cfg = config(Policy::Degrade);
    let mut r = holding(&cfg);
    let mut p = live(&cfg);
    p.control.delta_limit_rad = f64::NAN;
    r.command(Command::SetParams(p));
    run(&mut r, 1);
    assert_safe(&mut r);
}

#[test]
fn nan_position_limits_do_not_panic_a_quick_stop() {
    let cfg = config(Policy::Hold);
    let mut r = holding(&cfg);
    let mut p = live(&cfg);
    p.control.position_min_rad = f64::NAN;
    p.control.position_max_rad = f64::NAN;
    r.command(Command::SetParams(p));
    r.command(Command::QuickStop);
    run(&mut r, 1);
    assert_safe(&mut r);
}
