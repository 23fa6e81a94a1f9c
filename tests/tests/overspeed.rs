//! A loop gone unstable runs away at full torque faster than any profile moves. The vcan tier's
//! VM showed it (issue 17: feedback several cycles late, the output 30-150 deg off target before
//! any fault, because the following-error check only sees the position once it is already far
//! off, and then the torque-free axis coasts on). Here the loop is made to run away on stepped
//! time by a position gain of the wrong sign (what an actuator encoder mounted the wrong way
//! round does: positive feedback at full torque), and the `overspeed` supervision must stop the axis long before the following-error limit is
//! reached. Without it (a limit too high to trip), the same run ends in `following_error` only
//! after the output is far off.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use tandem_daemon::config::Config;
use tandem_daemon::cycle::clock::StepClock;
use tandem_daemon::embedded;
use tandem_daemon::telemetry::{AxisState, Command, FaultCode, LiveParams};

fn config(extra_supervision: &str) -> Config {
    let text = tandem_daemon::config::EMBEDDED_SIM_TOML
        .replace("following_error_limit_deg = 5.0", "following_error_limit_deg = 30.0")
        .replace("[supervision]\n", &format!("[supervision]\n{extra_supervision}\n"));
    Config::from_toml("config/sim.toml", &text).unwrap()
}

/// Holds at 20 deg, then the position gain goes to `kp` (damping off): returns the largest |setpoint - true
/// output| while enabled (deg), the fault, and after how many cycles it came.
fn unstable(cfg: &Config, kp: f64) -> (f64, Option<FaultCode>, u64) {
    let mut r = embedded::runner(cfg, StepClock::new(), Some(3)).unwrap();
    r.bring_up().unwrap();
    assert!(r.set_target(20f64.to_radians()));
    for _ in 0..1500 {
        r.run_cycle();
    }
    assert_eq!(r.axis_state(), AxisState::Enabled);
    let mut control = cfg.control;
    control.kp_nm_per_rad = kp;
    control.kd_nms_per_rad = 0.0;
    r.command(Command::SetParams(LiveParams {
        control,
        in_position_rad: f64::from(cfg.axis.in_position_counts) * cfg.output_count_rad(),
        following_error_limit_rad: cfg.supervision.following_error_limit_rad,
        torque_difference_limit_nm: cfg.supervision.torque_difference_limit_nm,
    }));
    let mut worst: f64 = 0.0;
    for k in 0..20_000 {
        r.run_cycle();
        if r.axis_state() != AxisState::Enabled {
            return (worst, r.last_fault().map(|f| f.1), k);
        }
        let truth = r.sim().emulator().plant().output_position_rad();
        worst = worst.max((r.controller().profile().position_rad - truth).abs().to_degrees());
    }
    (worst, r.last_fault().map(|f| f.1), 20_000)
}

#[test]
fn a_runaway_is_stopped_by_overspeed_long_before_the_following_limit() {
    let cfg = config("");
    assert!((cfg.supervision.overspeed_limit_rad_s - 2.0 * cfg.axis.velocity_limit_rad_s).abs() < 1e-12);
    let (worst, fault, at) = unstable(&cfg, -150.0);
    eprintln!("kp -150, overspeed at 360 deg/s: {fault:?} after {at} cycles, worst error {worst:.2} deg while enabled");
    assert_eq!(fault, Some(FaultCode::Overspeed), "worst {worst:.2} deg");
    assert!(worst < 10.0, "{worst:.2} deg off before the fault (following-error limit 30)");

    // The same runaway with the overspeed limit out of the way: only the following error
    // catches it, 30 deg off.
    let (late_worst, late_fault, late_at) = unstable(&config("overspeed_limit_deg_s = 1000000"), -150.0);
    eprintln!("without overspeed: {late_fault:?} after {late_at} cycles, worst error {late_worst:.2} deg");
    assert_eq!(late_fault, Some(FaultCode::FollowingError));
    assert!(late_worst > worst, "{late_worst:.2} vs {worst:.2}");
}

#[test]
fn normal_moves_at_the_velocity_limit_never_trip_overspeed() {
    let cfg = config("");
    let mut r = embedded::runner(&cfg, StepClock::new(), Some(5)).unwrap();
    r.bring_up().unwrap();
    for target in [90.0, -4.0, 45.0, 44.0, 0.0] {
        assert!(r.set_target(f64::to_radians(target)));
        for _ in 0..3000 {
            r.run_cycle();
        }
        assert_eq!(r.axis_state(), AxisState::Enabled, "move to {target} deg: {:?}", r.last_fault());
    }
}

#[test]
fn the_overspeed_limit_must_be_above_the_velocity_limit() {
    for bad in ["overspeed_limit_deg_s = 180", "overspeed_limit_deg_s = 0", "overspeed_limit_deg_s = nan"] {
        let text =
            tandem_daemon::config::EMBEDDED_SIM_TOML.replace("[supervision]\n", &format!("[supervision]\n{bad}\n"));
        let e = Config::from_toml("config/sim.toml", &text).unwrap_err().to_string();
        assert!(e.contains("supervision.overspeed_limit_deg_s") && !e.contains('\n'), "{bad}: {e}");
    }
    assert!(
        (config("overspeed_limit_deg_s = 400").supervision.overspeed_limit_rad_s - 400f64.to_radians()).abs() < 1e-12
    );
}
