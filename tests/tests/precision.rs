//! Precision on the default plant, in process, stepped: 100 seeded random targets in
//! [5°, 90°], each approached alternately from below and above. The error is the true output
//! angle minus the target, after the move and a settling time.

use tandem_daemon::telemetry::Mode;
use tandem_sim::plant::SplitMix64;
use tandem_tests::{COUNT_RAD, config_with_mode, run, stepped_runner, true_output_rad};

struct Stats {
    sd_counts: f64,
    max_counts: f64,
    mean_counts: f64,
}

fn errors(mode: Mode) -> Stats {
    let cfg = config_with_mode(mode);
    let mut r = stepped_runner(&cfg, 42);
    let mut rng = SplitMix64::new(2026);
    let mut errs = Vec::new();
    for k in 0..100 {
        let target = (5.0 + 85.0 * rng.next_f64()).to_radians();
        let approach = if k % 2 == 0 { -3.0f64 } else { 3.0 }.to_radians();
        assert!(r.set_target(target + approach));
        run(&mut r, 1000);
        assert!(r.set_target(target), "fault {:?} state {:?}", r.last_fault(), r.axis_state());
        run(&mut r, 2000);
        errs.push((true_output_rad(&r) - target) / COUNT_RAD);
    }
    assert_eq!(r.last_fault(), None, "no fault during the run");
    let n = errs.len() as f64;
    let mean = errs.iter().sum::<f64>() / n;
    let sd = (errs.iter().map(|e| (e - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt();
    let max = errs.iter().fold(0.0f64, |m, e| m.max(e.abs()));
    eprintln!(
        "{:13} mean {mean:8.2} sd {sd:8.2} max {max:8.2} counts (sd {:.4} deg)",
        mode.name(),
        (sd * COUNT_RAD).to_degrees()
    );
    Stats { sd_counts: sd, max_counts: max, mean_counts: mean }
}

#[test]
fn preload_bias_is_within_two_counts_and_far_better_than_single() {
    let single = errors(Mode::Single);
    let preload = errors(Mode::Preload);
    let bias = errors(Mode::PreloadBias);
    assert!(bias.sd_counts <= 2.0, "preload_bias sd {} counts > 2", bias.sd_counts);
    assert!(bias.max_counts <= 5.0, "preload_bias max {} counts > 5", bias.max_counts);
    assert!(
        single.sd_counts >= 10.0 * bias.sd_counts,
        "single sd {} < 10 x preload_bias sd {}",
        single.sd_counts,
        bias.sd_counts
    );
    assert!(
        preload.sd_counts < single.sd_counts && preload.sd_counts > bias.sd_counts,
        "preload sd {} lies between",
        preload.sd_counts
    );
    let _ = (single.mean_counts, preload.mean_counts, bias.mean_counts);
}
