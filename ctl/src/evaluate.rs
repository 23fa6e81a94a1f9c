//! `tandemctl evaluate`: random positionings over the API, the error on the output encoder.
//! The trials and the statistics are `tandem_proto::evaluate`'s, as `tandem-calibrate`'s.

use std::io::IsTerminal;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use serde_json::json;
use tandem_proto::evaluate::{self as bench, Outcome, Positioning, Report, ReportStats, SETTLE_BAND_COUNTS, Trial};
use tandem_proto::status::Status;
use tandem_proto::{ApiError, Client};

use crate::{EvaluateArgs, Failure, POLL_INTERVAL, TARGET_MATCH_RAD, counts_per_rev, fault_text, print_pretty};

/// Longest wait for a move to the start angle to finish its profile.
const PROFILE_TIMEOUT: Duration = Duration::from_secs(30);

/// Why a positioning did not finish.
enum Stop {
    Interrupted,
    Failed(Failure),
}

impl From<ApiError> for Stop {
    fn from(e: ApiError) -> Self {
        Self::Failed(e.into())
    }
}

struct Axis {
    min_rad: f64,
    max_rad: f64,
    count_rad: f64,
    mode: String,
}

pub(crate) fn run(client: &mut Client, json_out: bool, a: &EvaluateArgs) -> Result<(), Failure> {
    let quit = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register(sig, Arc::clone(&quit)).map_err(|e| Failure::io(format!("signal {sig}: {e}")))?;
    }
    let config = client.get_config()?;
    let cpr = counts_per_rev(&config);
    let status = client.get_status()?;
    let axis = Axis {
        min_rad: config.axis.position_min_rad,
        max_rad: config.axis.position_max_rad,
        count_rad: std::f64::consts::TAU / cpr,
        mode: status.mode.clone(),
    };
    let (lo, hi) = a.range;
    let (need_lo, need_hi) = (lo - a.approach_deg, hi + a.approach_deg);
    let (min_deg, max_deg) = (axis.min_rad.to_degrees(), axis.max_rad.to_degrees());
    if !(need_lo >= min_deg && need_hi <= max_deg) {
        return Err(Failure {
            exit: 2,
            message: format!(
                "--range {lo}:{hi} with --approach-deg {} needs the axis from {need_lo} to {need_hi} deg; \
                 its limits are {min_deg} to {max_deg} deg",
                a.approach_deg
            ),
        });
    }
    if !status.accepts_moves {
        return Err(Failure::refused(format!(
            "the axis is {} and takes no moves (tandemctl enable, or tandemctl reset after a fault)",
            status.axis_state
        )));
    }
    let trials = bench::random_trials(a.targets as usize, a.seed, lo, hi, a.approach_deg);
    let tty = std::io::stderr().is_terminal();
    let t0 = Instant::now();
    let mut done: Vec<Outcome> = Vec::with_capacity(trials.len());
    let mut stop = None;
    for (k, t) in trials.iter().enumerate() {
        match position(client, t, a, &axis, &quit) {
            Ok(o) => {
                done.push(o);
                let per = t0.elapsed().as_secs_f64() / done.len() as f64;
                let left = per * (trials.len() - done.len()) as f64;
                let from = if t.start_rad < t.target_rad { "below" } else { "above" };
                let line = format!(
                    "[{}/{}] {:.3} deg from {from}: error {:+.4} deg ({:+.1} counts), {} {:.3} s after the profile; {} left",
                    k + 1,
                    trials.len(),
                    t.target_rad.to_degrees(),
                    o.error_rad.to_degrees(),
                    o.error_rad / axis.count_rad,
                    if o.settled { "settled" } else { "NOT settled" },
                    o.settle_s,
                    duration_text(left)
                );
                if tty {
                    eprint!("\r{line}    ");
                } else {
                    eprintln!("{line}");
                }
            }
            Err(s) => {
                stop = Some(s);
                break;
            }
        }
    }
    if tty {
        eprintln!();
    }
    let interrupted = matches!(stop, Some(Stop::Interrupted));
    if interrupted {
        // Stop the axis where it is; the result is reported either way.
        let stopped = client.call("stop", json!({}));
        eprintln!(
            "interrupted after {} of {} positionings{}",
            done.len(),
            trials.len(),
            if stopped.is_ok() { "; the axis was stopped" } else { "; the stop was refused" }
        );
    }
    report(json_out, a, &axis, &done, trials.len(), t0.elapsed().as_secs_f64())?;
    match stop {
        None => Ok(()),
        Some(Stop::Interrupted) => Err(Failure {
            exit: 130,
            message: format!("evaluation interrupted ({} of {} positionings)", done.len(), trials.len()),
        }),
        Some(Stop::Failed(f)) => Err(f),
    }
}

fn duration_text(s: f64) -> String {
    if s >= 3600.0 {
        format!("{:.0} h {:.0} min", (s / 3600.0).floor(), (s % 3600.0) / 60.0)
    } else if s >= 60.0 {
        format!("{:.0} min {:.0} s", (s / 60.0).floor(), s % 60.0)
    } else {
        format!("{s:.0} s")
    }
}

/// Sleep one poll interval; Interrupted on Ctrl-C.
fn tick(quit: &AtomicBool) -> Result<(), Stop> {
    if quit.load(Ordering::Relaxed) {
        return Err(Stop::Interrupted);
    }
    std::thread::sleep(POLL_INTERVAL);
    if quit.load(Ordering::Relaxed) { Err(Stop::Interrupted) } else { Ok(()) }
}

/// The axis still takes moves; otherwise why not, as a failure.
fn check_axis(status: &Status, what: &str) -> Result<(), Stop> {
    if status.accepts_moves {
        return Ok(());
    }
    Err(Stop::Failed(Failure::refused(format!(
        "axis is {} (last fault: {}) during {what}; output at {:.4} deg",
        status.axis_state,
        fault_text(status),
        status.output_position_rad.to_degrees()
    ))))
}

/// One positioning: to the start angle, hold, to the target, wait, read the output encoder.
fn position(client: &mut Client, t: &Trial, a: &EvaluateArgs, axis: &Axis, quit: &AtomicBool) -> Result<Outcome, Stop> {
    let what = format!("the move to {:.3} deg", t.start_rad.to_degrees());
    let start = client.move_to(t.start_rad)?;
    let deadline = Instant::now() + PROFILE_TIMEOUT;
    loop {
        let st = client.get_status()?;
        check_axis(&st, &what)?;
        // The profile is done when the setpoint sits on the target the daemon accepted.
        if (st.target_position_rad - start).abs() <= TARGET_MATCH_RAD
            && (st.setpoint_rad - start).abs() <= TARGET_MATCH_RAD
        {
            break;
        }
        if Instant::now() >= deadline {
            return Err(Stop::Failed(Failure::timeout(format!(
                "{what} did not finish in {} s",
                PROFILE_TIMEOUT.as_secs()
            ))));
        }
        tick(quit)?;
    }
    // Hold and settle times are the axis's own (the status' `t_ns`, on the daemon's clock):
    // on the embedded emulator's simulated clock a loaded machine slows the axis down, and
    // a window in wall time would then measure less motion.
    let axis_s = |st: &Status| st.t_ns as f64 * 1e-9;
    let hold_from = axis_s(&client.get_status()?);
    while axis_s(&client.get_status()?) - hold_from < a.hold_s.as_secs_f64() {
        tick(quit)?;
    }
    let what = format!("the move to {:.3} deg", t.target_rad.to_degrees());
    let target = client.move_to(t.target_rad)?;
    let mut t_cmd: Option<f64> = None;
    let mut arrival_s: Option<f64> = None;
    let mut trace: Vec<(f64, f64)> = Vec::new();
    loop {
        let st = client.get_status()?;
        check_axis(&st, &what)?;
        let now = axis_s(&st);
        let elapsed = now - *t_cmd.get_or_insert(now);
        // The profile has ended when the setpoint is the target.
        if arrival_s.is_none() && st.setpoint_rad == st.target_position_rad {
            arrival_s = Some(elapsed);
        }
        trace.push((elapsed, st.output_position_rad));
        if elapsed >= a.settle_s.as_secs_f64() {
            break;
        }
        tick(quit)?;
    }
    let last = trace.last().map_or(f64::NAN, |p| p.1);
    let band = SETTLE_BAND_COUNTS * axis.count_rad;
    // From the end of the profile until the output stayed within the band around the target.
    let (settle_s, settled) = match arrival_s {
        Some(a) => bench::settle_time(&trace, a, target, band),
        None => (trace.last().map_or(0.0, |p| p.0), false),
    };
    Ok(Outcome { trial: Trial { start_rad: start, target_rad: target }, error_rad: last - target, settle_s, settled })
}

fn report(
    json_out: bool,
    a: &EvaluateArgs,
    axis: &Axis,
    done: &[Outcome],
    total: usize,
    wall_s: f64,
) -> Result<(), Failure> {
    let s = bench::stats(done);
    let count_deg = axis.count_rad.to_degrees();
    if json_out {
        let report = Report {
            measured_on: "output_encoder".into(),
            mode: axis.mode.clone(),
            targets: total,
            complete: done.len() == total,
            seed: a.seed,
            range_deg: [a.range.0, a.range.1],
            approach_deg: a.approach_deg,
            settle_window_s: a.settle_s.as_secs_f64(),
            count_deg,
            wall_s,
            stats: ReportStats::new(&s, count_deg),
            positionings: done.iter().map(|o| Positioning::new(o, axis.count_rad)).collect(),
        };
        // Through a Value, so the keys come out sorted as they always have.
        print_pretty(&serde_json::to_value(&report).unwrap_or(serde_json::Value::Null));
        return Ok(());
    }
    println!(
        "{} of {total} positionings in mode {}, targets {}..{} deg (seed {}), approached from {} deg below/above, \
         error read {:.1} s after each move ({:.0} s in all)",
        s.n,
        axis.mode,
        a.range.0,
        a.range.1,
        a.seed,
        a.approach_deg,
        a.settle_s.as_secs_f64(),
        wall_s
    );
    println!(
        "error on the output encoder (tandemd cannot know the true output; one count is {count_deg:.5} deg, \
         and each reading carries up to half a count of quantisation)"
    );
    if s.n > 0 {
        println!(
            "mean {:+.5} deg  variance {:.3e} deg^2  sd {:.5} deg ({:.2} counts)  max {:.5} deg  \
             settle after the profile p50 {:.3} s p95 {:.3} s max {:.3} s, {} not settled",
            s.mean_deg,
            s.var_deg2,
            s.sd_deg,
            s.sd_deg / count_deg,
            s.max_abs_deg,
            s.settle_p50_s,
            s.settle_p95_s,
            s.settle_max_s,
            s.unsettled
        );
        print!("{}", bench::histogram_text(done, 21, bench::histogram_range_deg(&s, count_deg)));
    }
    Ok(())
}
