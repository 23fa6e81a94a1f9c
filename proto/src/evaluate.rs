//! The pure parts of an evaluation (`tandemctl evaluate`, `tandem-calibrate evaluate`): the
//! random trials (same seed, same trials), the error statistics and the text histogram, and
//! the JSON report `tandemctl evaluate --json` prints (read back by
//! `tandem-calibrate plot-evaluation`). No I/O here.

use serde::{Deserialize, Serialize};

/// One positioning to evaluate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Trial {
    pub start_rad: f64,
    pub target_rad: f64,
}

/// What one positioning gave.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Outcome {
    pub trial: Trial,
    /// Output minus target at the end of the window.
    pub error_rad: f64,
    /// Time from the end of the motion profile (the setpoint reached the target) until the
    /// output encoder stayed within 3 counts of the target ([`settle_time`]); when it never
    /// did, the time from the profile's end to the end of the window.
    pub settle_s: f64,
    /// The output was within 3 counts of the target from `settle_s` to the end of the window.
    pub settled: bool,
}

/// The band around the target within which the output counts as settled, in output-encoder
/// counts.
pub const SETTLE_BAND_COUNTS: f64 = 3.0;

/// Settling of one positioning from its trace of `(time_s, output_rad)` samples: the time from
/// `arrival_s` (the end of the motion profile) until the output stayed within `band_rad` of
/// `target_rad` to the end of the trace, and whether it did. Samples before `arrival_s` do not
/// count; an output already inside the band at the arrival, and staying there, settles in 0.
/// One that is still outside at the last sample has not settled: its time is the whole span from
/// the arrival to the end.
pub fn settle_time(trace: &[(f64, f64)], arrival_s: f64, target_rad: f64, band_rad: f64) -> (f64, bool) {
    let end = trace.last().map_or(arrival_s, |p| p.0);
    match trace.iter().rposition(|p| p.0 >= arrival_s && (p.1 - target_rad).abs() > band_rad) {
        None => (0.0, !trace.is_empty()),
        Some(i) => match trace.get(i + 1) {
            Some(next) => ((next.0 - arrival_s).max(0.0), true),
            None => ((end - arrival_s).max(0.0), false),
        },
    }
}

/// SplitMix64, the generator of `tandem_drivers::rng` (a test keeps the two alike; this crate
/// may not depend on the drivers).
#[derive(Debug, Clone)]
struct SplitMix64(u64);

impl SplitMix64 {
    fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in [0, 1).
    fn next_f64(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }
}

/// `n` random targets in [lo, hi] deg, approached alternately from `approach_deg` below and above.
pub fn random_trials(n: usize, seed: u64, lo_deg: f64, hi_deg: f64, approach_deg: f64) -> Vec<Trial> {
    let mut rng = SplitMix64(seed);
    (0..n)
        .map(|k| {
            let target = lo_deg + (hi_deg - lo_deg) * rng.next_f64();
            let start = if k % 2 == 0 { target - approach_deg } else { target + approach_deg };
            Trial { start_rad: start.to_radians(), target_rad: target.to_radians() }
        })
        .collect()
}

/// Error statistics, deg.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Stats {
    pub n: usize,
    pub mean_deg: f64,
    pub var_deg2: f64,
    pub sd_deg: f64,
    pub max_abs_deg: f64,
    pub settle_mean_s: f64,
    pub settle_max_s: f64,
    /// Median and 95th percentile of the settle times (nearest rank).
    pub settle_p50_s: f64,
    pub settle_p95_s: f64,
    /// Positionings that had not settled when their window ended.
    pub unsettled: usize,
}

/// The `q` quantile (0..=1) of `xs` by nearest rank; NaN for none.
pub fn quantile(xs: &[f64], q: f64) -> f64 {
    if xs.is_empty() {
        return f64::NAN;
    }
    let mut v = xs.to_vec();
    v.sort_by(f64::total_cmp);
    let rank = (q.clamp(0.0, 1.0) * v.len() as f64).ceil().max(1.0) as usize;
    v[rank.min(v.len()) - 1]
}

pub fn stats(outcomes: &[Outcome]) -> Stats {
    let n = outcomes.len();
    if n == 0 {
        return Stats::default();
    }
    let e: Vec<f64> = outcomes.iter().map(|o| o.error_rad.to_degrees()).collect();
    let mean = e.iter().sum::<f64>() / n as f64;
    let var = if n > 1 { e.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n as f64 - 1.0) } else { 0.0 };
    let settle: Vec<f64> = outcomes.iter().map(|o| o.settle_s).collect();
    Stats {
        n,
        mean_deg: mean,
        var_deg2: var,
        sd_deg: var.sqrt(),
        max_abs_deg: e.iter().fold(0.0f64, |m, x| m.max(x.abs())),
        settle_mean_s: outcomes.iter().map(|o| o.settle_s).sum::<f64>() / n as f64,
        settle_max_s: outcomes.iter().fold(0.0f64, |m, o| m.max(o.settle_s)),
        settle_p50_s: quantile(&settle, 0.5),
        settle_p95_s: quantile(&settle, 0.95),
        unsettled: outcomes.iter().filter(|o| !o.settled).count(),
    }
}

/// A text histogram of the errors (deg), `bins` bars over [-range, range].
pub fn histogram_text(outcomes: &[Outcome], bins: usize, range_deg: f64) -> String {
    let bins = bins.max(1);
    let mut count = vec![0usize; bins];
    let mut outside = 0usize;
    for o in outcomes {
        let e = o.error_rad.to_degrees();
        let k = ((e + range_deg) / (2.0 * range_deg) * bins as f64).floor();
        if k >= 0.0 && (k as usize) < bins {
            count[k as usize] += 1;
        } else {
            outside += 1;
        }
    }
    let top = count.iter().copied().max().unwrap_or(0).max(1);
    let mut s = String::new();
    for (k, c) in count.iter().enumerate() {
        let lo = -range_deg + 2.0 * range_deg * k as f64 / bins as f64;
        let bar = "#".repeat((c * 50).div_ceil(top).min(50));
        s.push_str(&format!("{:+9.4} .. {:+9.4} deg |{bar:<50}| {c}\n", lo, lo + 2.0 * range_deg / bins as f64));
    }
    if outside > 0 {
        s.push_str(&format!("outside +/-{range_deg} deg: {outside}\n"));
    }
    s
}

/// The histogram's half-width for a set of errors: a little over the largest, at least 5 counts.
pub fn histogram_range_deg(s: &Stats, count_deg: f64) -> f64 {
    (s.max_abs_deg * 1.05).max(count_deg * 5.0)
}

/// `tandemctl evaluate --json`: the settings, the statistics and every positioning.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Report {
    /// Always `output_encoder`: the daemon cannot know the true output.
    pub measured_on: String,
    pub mode: String,
    pub targets: usize,
    pub complete: bool,
    pub seed: u64,
    pub range_deg: [f64; 2],
    pub approach_deg: f64,
    pub settle_window_s: f64,
    /// One output-encoder count, deg.
    pub count_deg: f64,
    pub wall_s: f64,
    pub stats: ReportStats,
    pub positionings: Vec<Positioning>,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReportStats {
    pub n: usize,
    pub mean_deg: f64,
    pub var_deg2: f64,
    pub sd_deg: f64,
    pub sd_counts: f64,
    pub max_abs_deg: f64,
    pub settle_mean_s: f64,
    pub settle_max_s: f64,
    /// Absent in reports written before settling was measured from the profile's end.
    #[serde(default)]
    pub settle_p50_s: f64,
    #[serde(default)]
    pub settle_p95_s: f64,
    #[serde(default)]
    pub unsettled: usize,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Positioning {
    pub start_deg: f64,
    pub target_deg: f64,
    pub error_deg: f64,
    pub error_counts: f64,
    pub settle_s: f64,
    /// Absent in reports written before settling was measured from the profile's end.
    #[serde(default = "yes")]
    pub settled: bool,
}

fn yes() -> bool {
    true
}

impl Positioning {
    pub fn new(o: &Outcome, count_rad: f64) -> Self {
        Self {
            start_deg: o.trial.start_rad.to_degrees(),
            target_deg: o.trial.target_rad.to_degrees(),
            error_deg: o.error_rad.to_degrees(),
            error_counts: o.error_rad / count_rad,
            settle_s: o.settle_s,
            settled: o.settled,
        }
    }

    /// Back to an outcome (radians).
    pub fn outcome(&self) -> Outcome {
        Outcome {
            trial: Trial { start_rad: self.start_deg.to_radians(), target_rad: self.target_deg.to_radians() },
            error_rad: self.error_deg.to_radians(),
            settle_s: self.settle_s,
            settled: self.settled,
        }
    }
}

impl ReportStats {
    pub fn new(s: &Stats, count_deg: f64) -> Self {
        Self {
            n: s.n,
            mean_deg: s.mean_deg,
            var_deg2: s.var_deg2,
            sd_deg: s.sd_deg,
            sd_counts: s.sd_deg / count_deg,
            max_abs_deg: s.max_abs_deg,
            settle_mean_s: s.settle_mean_s,
            settle_max_s: s.settle_max_s,
            settle_p50_s: s.settle_p50_s,
            settle_p95_s: s.settle_p95_s,
            unsettled: s.unsettled,
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn the_generator_is_the_drivers_one() {
        for seed in [0, 7, u64::MAX] {
            let mut a = SplitMix64(seed);
            let mut b = tandem_drivers::rng::SplitMix64::new(seed);
            for _ in 0..100 {
                assert_eq!(a.next_u64(), b.next_u64());
            }
        }
    }

    #[test]
    fn same_seed_same_trials_alternating_sides() {
        let a = random_trials(10, 7, 5.0, 90.0, 3.0);
        assert_eq!(a, random_trials(10, 7, 5.0, 90.0, 3.0));
        assert_ne!(a, random_trials(10, 8, 5.0, 90.0, 3.0));
        for (k, t) in a.iter().enumerate() {
            let target = t.target_rad.to_degrees();
            assert!((5.0..=90.0).contains(&target));
            let side = t.start_rad.to_degrees() - target;
            assert!((side - if k % 2 == 0 { -3.0 } else { 3.0 }).abs() < 1e-9);
        }
    }

    #[test]
    fn settling_counts_from_the_arrival_to_the_last_sample_outside_the_band() {
        let trace = |ys: &[f64]| ys.iter().enumerate().map(|(k, y)| (k as f64 * 0.1, *y)).collect::<Vec<_>>();
        // Outside before the arrival (0.2 s) does not count; inside from 0.3 s on.
        assert_eq!(settle_time(&trace(&[5.0, 5.0, 5.0, 0.5, 0.0]), 0.2, 0.0, 1.0), (0.1 * 3.0 - 0.2, true));
        // Inside at the arrival and after: 0.
        assert_eq!(settle_time(&trace(&[5.0, 0.0, 0.0]), 0.1, 0.0, 1.0), (0.0, true));
        // Back out after entering: the last exit counts.
        let (t, ok) = settle_time(&trace(&[0.0, 0.0, 2.0, 0.0, 0.0]), 0.0, 0.0, 1.0);
        assert!(ok && (t - 0.3).abs() < 1e-12, "{t}");
        // Still outside at the end: not settled, the whole span.
        let (t, ok) = settle_time(&trace(&[0.0, 2.0, 2.0]), 0.1, 0.0, 1.0);
        assert!(!ok && (t - 0.1).abs() < 1e-12, "{t}");
        // A band around the target, not around the final reading: a static error of 2 counts
        // with a band of 1 never settles.
        assert!(!settle_time(&trace(&[2.0, 2.0, 2.0]), 0.0, 0.0, 1.0).1);
    }

    #[test]
    fn quantiles_by_nearest_rank() {
        let xs: Vec<f64> = (1..=100).map(f64::from).collect();
        assert_eq!(quantile(&xs, 0.5), 50.0);
        assert_eq!(quantile(&xs, 0.95), 95.0);
        assert_eq!(quantile(&xs, 1.0), 100.0);
        assert_eq!(quantile(&[3.0], 0.95), 3.0);
        assert!(quantile(&[], 0.5).is_nan());
    }

    #[test]
    fn stats_and_histogram() {
        let o = |e_deg: f64, settle_s: f64| Outcome {
            trial: Trial { start_rad: 0.0, target_rad: 0.0 },
            error_rad: e_deg.to_radians(),
            settle_s,
            settled: settle_s < 3.0,
        };
        let set = [o(1.0, 1.0), o(-1.0, 3.0), o(3.0, 2.0)];
        let s = stats(&set);
        assert_eq!(s.n, 3);
        assert!((s.mean_deg - 1.0).abs() < 1e-12);
        assert!((s.var_deg2 - 4.0).abs() < 1e-12);
        assert!((s.max_abs_deg - 3.0).abs() < 1e-12);
        assert_eq!((s.settle_mean_s, s.settle_max_s), (2.0, 3.0));
        assert_eq!((s.settle_p50_s, s.settle_p95_s, s.unsettled), (2.0, 3.0, 1));
        assert_eq!(stats(&[]), Stats::default());
        let h = histogram_text(&set, 4, 2.0);
        assert_eq!(h.lines().count(), 5, "{h}");
        assert!(h.ends_with("outside +/-2 deg: 1\n"), "{h}");
        let p = Positioning::new(&set[2], 1f64.to_radians());
        assert!((p.outcome().error_rad - set[2].error_rad).abs() < 1e-15);
    }
}
