//! What the daemon's own recording says about a run: how well the VM kept the period (the
//! cycle records' lateness), whether the following-error limit held while the axis was enabled,
//! and where the output went furthest from its target.
//!
//! The cycle fields are those of `tandem.Cycle` (docs/recording.md): `t_ns` (the deadline),
//! `wake_late_ns`, `compute_ns`, `missed_frames`, `late_frames` and `skipped_deadlines` (both
//! absent when 0), `setpoint_rad`, `output_rad`, `target_rad`, `axis_state`, `drives[]`.

use serde_json::Value;
use tandem_daemon::config::Config;
use tandem_daemon::recording::Recording;
use tandem_daemon::telemetry::Direction;

use crate::candump::WireFrame;

/// One cycle record, the fields this module reads.
#[derive(Debug, Clone, Default)]
pub struct Cycle {
    pub t_ns: u64,
    pub wake_late_ns: u64,
    pub compute_ns: u64,
    pub missed: u64,
    pub late: u64,
    pub skipped: u64,
    pub state: String,
    pub target_rad: f64,
    pub setpoint_rad: f64,
    pub output_rad: f64,
    /// Output-referred position of each drive, rad.
    pub drive_rad: Vec<f64>,
    pub drive_fresh: Vec<bool>,
    pub drive_torque_nm: Vec<f64>,
    /// The torque each drive reported applying (its TPDO), output-referred.
    pub drive_actual_nm: Vec<f64>,
    /// Every drive reported Operation enabled.
    pub drives_on: bool,
}

fn num(v: &Value, key: &str) -> f64 {
    v[key].as_f64().unwrap_or(f64::NAN)
}

fn int(v: &Value, key: &str) -> u64 {
    v.get(key).and_then(Value::as_u64).unwrap_or(0)
}

impl Cycle {
    fn from_json(v: &Value) -> Self {
        let drives = v["drives"].as_array().cloned().unwrap_or_default();
        Self {
            t_ns: int(v, "t_ns"),
            wake_late_ns: int(v, "wake_late_ns"),
            compute_ns: int(v, "compute_ns"),
            missed: int(v, "missed_frames"),
            late: int(v, "late_frames"),
            skipped: int(v, "skipped_deadlines"),
            state: v["axis_state"].as_str().unwrap_or("?").to_string(),
            target_rad: num(v, "target_rad"),
            setpoint_rad: num(v, "setpoint_rad"),
            output_rad: num(v, "output_rad"),
            drive_rad: drives.iter().map(|d| num(d, "position_rad")).collect(),
            drive_fresh: drives.iter().map(|d| d["fresh"].as_bool().unwrap_or(false)).collect(),
            drive_torque_nm: drives.iter().map(|d| num(d, "torque_cmd_nm")).collect(),
            drive_actual_nm: drives.iter().map(|d| num(d, "torque_actual_nm")).collect(),
            drives_on: !drives.is_empty() && drives.iter().all(|d| d["state"] == "operation_enabled"),
        }
    }

    /// The output encoder's TPDO missed this cycle's window (`missed_frames` counts the
    /// drives' and the encoder's).
    pub fn encoder_missed(&self) -> bool {
        let drives = self.drive_fresh.iter().filter(|f| !**f).count() as u64;
        self.missed > drives
    }
}

/// A TPDO as the kernel saw it arrive (its receive timestamp, on the daemon's clock).
#[derive(Debug, Clone, Copy)]
pub struct Answer {
    pub arrival_ns: u64,
    /// Since the last SYNC the daemon sent before it.
    pub response_ns: u64,
    /// Within a quarter period of the same device's previous TPDO: the device answered two
    /// SYNCs at once, so it had fallen behind (its emulator was not running in time).
    pub burst: bool,
}

/// A fault event: when, which code, which node.
#[derive(Debug, Clone)]
pub struct Fault {
    pub t_ns: u64,
    pub code: String,
    pub node: u64,
    pub message: String,
}

/// The cycles and faults of one recording.
#[derive(Debug, Clone, Default)]
pub struct Run {
    pub cycles: Vec<Cycle>,
    pub faults: Vec<Fault>,
    /// `t_ns` of each `drives_enabled` event.
    pub enabled_at: Vec<u64>,
    pub period_ns: u64,
    pub window_ns: u64,
    /// Every TPDO the daemon received, by its kernel arrival time on the daemon's clock.
    pub answers: Vec<Answer>,
    /// When the daemon sent each SYNC (daemon clock).
    pub syncs: Vec<u64>,
    /// `syncs` and `answers` are the wire's ([`Run::on_wire`]), not the recording's.
    pub lateness_from_wire: bool,
}

impl Run {
    /// `mono_minus_real_ns`: CLOCK_MONOTONIC minus CLOCK_REALTIME on the machine that ran the
    /// daemon (kernel timestamps are CLOCK_REALTIME, the records' `t_ns` CLOCK_MONOTONIC);
    /// `None` estimates it from the recording (the smallest gap between a frame's arrival and
    /// its handling, a few microseconds late).
    pub fn new(rec: &Recording, cfg: &Config, mono_minus_real_ns: Option<i64>) -> Self {
        let faults = rec
            .events
            .iter()
            .filter(|e| e["kind"] == "fault")
            .map(|e| Fault {
                t_ns: int(e, "t_ns"),
                code: e["code"].as_str().unwrap_or("?").to_string(),
                node: int(e, "node_id"),
                message: e["message"].as_str().unwrap_or("").to_string(),
            })
            .collect();
        let enabled_at = rec.events.iter().filter(|e| e["kind"] == "drives_enabled").map(|e| int(e, "t_ns")).collect();
        Self {
            cycles: rec.cycles.iter().map(Cycle::from_json).collect(),
            faults,
            enabled_at,
            period_ns: cfg.daemon.period_ns,
            window_ns: cfg.supervision.receive_window_ns,
            answers: answers(rec, cfg, mono_minus_real_ns),
            syncs: syncs(rec),
            lateness_from_wire: false,
        }
    }

    /// The SYNCs and the TPDO answers as the wire had them (a complete candump capture, whose
    /// kernel timestamps are CLOCK_REALTIME) in place of the recording's: a starved recorder
    /// drops SYNCs, PDOs and cycle records first, and the gaps it leaves must not read as the
    /// VM's lateness, nor hide it. `mono_minus_real_ns` puts the wire on the daemon's clock.
    pub fn on_wire(mut self, wire: &[WireFrame], cfg: &Config, mono_minus_real_ns: i64) -> Self {
        let mono = |w: &WireFrame| u64::try_from(w.t_ns as i64 + mono_minus_real_ns).ok();
        let data = |w: &&WireFrame| !w.frame.is_error() && !w.frame.is_remote();
        self.syncs = wire
            .iter()
            .filter(data)
            .filter(|w| w.frame.standard_id() == Some(0x080) && w.frame.len == 0)
            .filter_map(mono)
            .collect();
        let tpdo = tpdo_ids(cfg);
        let arrivals = wire.iter().filter(data).filter_map(|w| {
            let id = u32::from(w.frame.standard_id()?);
            tpdo.contains(&id).then_some((id, mono(w)?))
        });
        self.answers = answers_to(arrivals, &self.syncs, cfg.daemon.period_ns);
        self.lateness_from_wire = true;
        self
    }

    /// TPDOs arriving in `[t0, t1]` that came more than the receive window after the SYNC
    /// before them, and those that came in a burst: the devices answered late, whatever the
    /// daemon did.
    pub fn late_answers(&self, t0: u64, t1: u64) -> (usize, usize) {
        let a = self.answers.partition_point(|x| x.arrival_ns < t0);
        let b = self.answers.partition_point(|x| x.arrival_ns <= t1);
        let w = &self.answers[a..b.max(a)];
        (w.iter().filter(|x| x.response_ns > self.window_ns).count(), w.iter().filter(|x| x.burst).count())
    }

    /// Index of the cycle an event at `t_ns` happened in: the last one that had woken by then
    /// (events are stamped when raised, after the cycle's wake-up and SYNC; a cycle that woke
    /// late can raise one after the next deadline, but before the next cycle woke).
    pub fn cycle_at(&self, t_ns: u64) -> Option<usize> {
        let n = self.cycles.partition_point(|c| c.t_ns + c.wake_late_ns <= t_ns);
        n.checked_sub(1)
    }

    /// Whether a fault was raised in cycle `k`.
    pub fn fault_in(&self, k: usize) -> Option<&Fault> {
        self.faults.iter().find(|f| self.cycle_at(f.t_ns) == Some(k))
    }

    /// Indices of the cycles whose deadline lies in `[t0, t1]`.
    pub fn between(&self, t0: u64, t1: u64) -> std::ops::Range<usize> {
        let a = self.cycles.partition_point(|c| c.t_ns < t0);
        let b = self.cycles.partition_point(|c| c.t_ns <= t1);
        a..b.max(a)
    }

    /// The lateness over `[t0, t1]` (daemon clock): the cycles whose deadline lies in it, the
    /// gaps between the SYNCs sent in it (bring-up cycles have no cycle record), and the TPDOs
    /// that arrived in it or up to a period and `extra_ns` later (answers to its SYNCs may
    /// come that late).
    pub fn lateness_between(&self, t0: u64, t1: u64, extra_ns: u64) -> Lateness {
        let mut l = Lateness::of(&self.cycles[self.between(t0, t1)], self.period_ns, self.window_ns);
        (l.late_answers, l.burst_answers) = self.late_answers(t0, t1.saturating_add(self.period_ns + extra_ns));
        let a = self.syncs.partition_point(|&s| s < t0);
        let b = self.syncs.partition_point(|&s| s <= t1);
        for w in self.syncs[a..b.max(a)].windows(2) {
            let gap = w[1] - w[0];
            l.sync_gap_max_ns = l.sync_gap_max_ns.max(gap);
            if gap > self.period_ns * 3 / 2 {
                l.sync_gaps += 1;
            }
        }
        l
    }

    /// ms from the run's first cycle.
    pub fn ms(&self, t_ns: u64) -> f64 {
        let t0 = self.cycles.first().map_or(t_ns, |c| c.t_ns);
        (t_ns as f64 - t0 as f64) * 1e-6
    }
}

/// See [`Run::syncs`].
fn syncs(rec: &Recording) -> Vec<u64> {
    rec.frames
        .iter()
        .filter(|f| f.direction == Direction::Tx && f.frame.standard_id() == Some(0x080) && f.frame.len == 0)
        .map(|f| f.t_ns)
        .collect()
}

/// See [`Run::answers`].
fn answers(rec: &Recording, cfg: &Config, mono_minus_real_ns: Option<i64>) -> Vec<Answer> {
    let tpdo = tpdo_ids(cfg);
    let rx: Vec<(u32, u64, u64)> = rec
        .frames
        .iter()
        .filter(|f| f.direction == Direction::Rx)
        .filter_map(|f| {
            let id = u32::from(f.frame.standard_id()?);
            tpdo.contains(&id).then_some((id, f.t_ns, f.kernel_ts_ns?))
        })
        .collect();
    let off = mono_minus_real_ns.or_else(|| rx.iter().map(|(_, t, k)| *t as i64 - *k as i64).min()).unwrap_or(0);
    let arrivals = rx.iter().filter_map(|&(id, _, k)| Some((id, u64::try_from(k as i64 + off).ok()?)));
    answers_to(arrivals, &syncs(rec), cfg.daemon.period_ns)
}

/// The TPDO identifiers of the axis's devices.
fn tpdo_ids(cfg: &Config) -> Vec<u32> {
    let mut tpdo: Vec<u32> = cfg.axis.drives.iter().map(|d| 0x180 + u32::from(d.node_id)).collect();
    tpdo.push(0x280 + u32::from(cfg.axis.output_encoder.node_id));
    tpdo
}

/// TPDO arrivals (identifier, time on the daemon's clock, in order) as answers to the SYNCs
/// before them.
fn answers_to(arrivals: impl Iterator<Item = (u32, u64)>, syncs: &[u64], period: u64) -> Vec<Answer> {
    let mut last: Vec<(u32, u64)> = Vec::new();
    let mut out: Vec<Answer> = arrivals
        .filter_map(|(id, arrival)| {
            let i = syncs.partition_point(|&s| s <= arrival).checked_sub(1)?;
            let prev = last.iter_mut().find(|(n, _)| *n == id);
            let burst = prev.as_ref().is_some_and(|(_, t)| arrival.saturating_sub(*t) < period / 4);
            match prev {
                Some(p) => p.1 = arrival,
                None => last.push((id, arrival)),
            }
            Some(Answer { arrival_ns: arrival, response_ns: arrival - syncs[i], burst })
        })
        .collect();
    out.sort_unstable_by_key(|a| a.arrival_ns);
    out
}

fn quantile(sorted: &[u64], p: f64) -> u64 {
    if sorted.is_empty() {
        return 0;
    }
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

/// How late the control thread and the devices were over some cycles, from the daemon's own
/// cycle records.
#[derive(Debug, Clone, Default)]
pub struct Lateness {
    pub cycles: usize,
    pub wake_p50_ns: u64,
    pub wake_p99_ns: u64,
    pub wake_max_ns: u64,
    pub compute_p99_ns: u64,
    pub compute_max_ns: u64,
    /// Cycles with a TPDO missing from their window.
    pub missed_cycles: usize,
    /// Cycles that took a TPDO of the previous cycle that came after its window.
    pub late_cycles: usize,
    /// Sum of `skipped_deadlines`: deadlines the thread never ran.
    pub skipped: u64,
    /// Cycles that woke so late that their receive window ran past the next deadline.
    pub overrun_wakes: usize,
    /// Longest run of consecutive cycles with a TPDO missing.
    pub missed_run: usize,
    /// TPDOs that reached the kernel more than the receive window after their SYNC.
    pub late_answers: usize,
    /// TPDOs that came in a burst with the same device's previous one ([`Answer::burst`]).
    pub burst_answers: usize,
    /// Gaps of more than 1.5 periods between consecutive SYNCs (skipped deadlines, in bring-up
    /// too), and the longest gap.
    pub sync_gaps: usize,
    pub sync_gap_max_ns: u64,
}

impl Lateness {
    pub fn of(cycles: &[Cycle], period_ns: u64, window_ns: u64) -> Self {
        let mut wake: Vec<u64> = cycles.iter().map(|c| c.wake_late_ns).collect();
        let mut compute: Vec<u64> = cycles.iter().map(|c| c.compute_ns).collect();
        wake.sort_unstable();
        compute.sort_unstable();
        let slack = period_ns.saturating_sub(window_ns);
        let (mut run, mut longest) = (0usize, 0usize);
        for c in cycles {
            run = if c.missed > 0 { run + 1 } else { 0 };
            longest = longest.max(run);
        }
        Self {
            cycles: cycles.len(),
            wake_p50_ns: quantile(&wake, 0.5),
            wake_p99_ns: quantile(&wake, 0.99),
            wake_max_ns: wake.last().copied().unwrap_or(0),
            compute_p99_ns: quantile(&compute, 0.99),
            compute_max_ns: compute.last().copied().unwrap_or(0),
            missed_cycles: cycles.iter().filter(|c| c.missed > 0).count(),
            late_cycles: cycles.iter().filter(|c| c.late > 0).count(),
            skipped: cycles.iter().map(|c| c.skipped).sum(),
            overrun_wakes: cycles.iter().filter(|c| c.wake_late_ns > slack).count(),
            missed_run: longest,
            late_answers: 0,
            burst_answers: 0,
            sync_gaps: 0,
            sync_gap_max_ns: 0,
        }
    }

    /// Whether the VM kept the period over these cycles: no deadline skipped (nor a gap of
    /// more than 1.5 periods between two SYNCs), no wake-up so late that the receive window
    /// ran into the next deadline, and no device answering a SYNC later than the receive
    /// window or answering two at once (on the kernel's timestamps). A TPDO the daemon missed
    /// although it arrived in time, or one that never came, is not the VM's lateness.
    pub fn kept_period(&self) -> bool {
        self.skipped == 0
            && self.sync_gaps == 0
            && self.overrun_wakes == 0
            && self.late_answers == 0
            && self.burst_answers == 0
    }

    /// The figures, for a line.
    pub fn figures(&self) -> String {
        let ms = |ns: u64| ns as f64 * 1e-6;
        format!(
            "{} cycles: {} skipped deadlines ({} gaps over 1.5 periods between SYNCs, longest {:.1} ms), {} wake-ups \
             past the window's slack, wake_late p50 {:.2} ms p99 {:.2} ms max {:.2} ms, compute p99 {:.2} ms max {:.2} ms, \
             {} cycles missed a TPDO (longest run {}), {} took a late one, {} TPDOs answered later than the window and {} in a burst",
            self.cycles,
            self.skipped,
            self.sync_gaps,
            ms(self.sync_gap_max_ns),
            self.overrun_wakes,
            ms(self.wake_p50_ns),
            ms(self.wake_p99_ns),
            ms(self.wake_max_ns),
            ms(self.compute_p99_ns),
            ms(self.compute_max_ns),
            self.missed_cycles,
            self.missed_run,
            self.late_cycles,
            self.late_answers,
            self.burst_answers
        )
    }
}

/// Axis states in which the daemon supervises the following error (`Runner::running`).
fn supervised_state(c: &Cycle) -> bool {
    matches!(c.state.as_str(), "enabled" | "degraded" | "holding" | "disabling")
}

/// The following-error limit on the recording, as the daemon applies it: in every supervised
/// cycle k it compares the profile's position from the cycle before (record k-1's
/// `setpoint_rad`) with the output read in cycle k (record k's `output_rad`); above the limit
/// the axis must fault in that very cycle. Returns the detail, or why it failed.
pub fn following_error(run: &Run, limit_rad: f64) -> Result<String, String> {
    let c = &run.cycles;
    let mut live = false;
    let mut checked = 0usize;
    let mut worst: Option<(f64, usize)> = None;
    let mut over = Vec::new();
    let mut bad = Vec::new();
    for k in 0..c.len() {
        if k > 0 && live && (supervised_state(&c[k - 1]) || c[k - 1].state == "enabling") {
            let e = (c[k - 1].setpoint_rad - c[k].output_rad).abs();
            checked += 1;
            if worst.is_none_or(|(w, _)| e > w) {
                worst = Some((e, k));
            }
            if e > limit_rad {
                over.push(k);
                if run.fault_in(k).is_none() {
                    bad.push(k);
                }
            }
        }
        // Supervision starts in the cycle after drives_enabled (raised in this cycle, or in
        // the bring-up before the first one), ends with a fault or disable.
        if run.enabled_at.iter().any(|&t| run.cycle_at(t) == Some(k) || (k == 0 && run.cycle_at(t).is_none())) {
            live = true;
        }
        if matches!(c[k].state.as_str(), "faulted" | "disabled" | "shutting_down" | "starting") {
            live = false;
        }
    }
    let deg = f64::to_degrees;
    let (w, wk) = worst.unwrap_or((0.0, 0));
    if let Some(&k) = bad.first() {
        let e = (c[k - 1].setpoint_rad - c[k].output_rad).abs();
        return Err(format!(
            "{} supervised cycles over the {:.1} deg limit without a fault in that cycle; the first at {:.1} ms: \
             setpoint {:.2} deg, output {:.2} deg, error {:.2} deg, axis {}",
            bad.len(),
            deg(limit_rad),
            run.ms(c[k].t_ns),
            deg(c[k - 1].setpoint_rad),
            deg(c[k].output_rad),
            deg(e),
            c[k].state
        ));
    }
    if checked == 0 {
        if run.enabled_at.is_empty() {
            return Ok("the drives were never enabled: no cycle to supervise".into());
        }
        // Enabled, then a fault in the first cycle or the one after, with no cycle record
        // after that: the axis stopped before a setpoint could be compared with an output (a
        // stalled VM gives control_stalled in the very first cycle).
        let first = run.cycle_at(run.enabled_at[0]).unwrap_or(0);
        if let Some(f) = (first..c.len().min(first + 2)).find_map(|k| run.fault_in(k))
            && c.len() <= first + 2
        {
            return Ok(format!(
                "the axis faulted ({} at {:.1} ms) in its first cycle after drives_enabled: no supervised cycle to \
                 compare",
                f.code,
                run.ms(f.t_ns)
            ));
        }
        return Err(format!(
            "drives_enabled at {:.1} ms but no supervised cycle after it in the recording ({} cycles)",
            run.ms(run.enabled_at[0]),
            c.len()
        ));
    }
    let mut s = format!(
        "{checked} supervised cycles, largest |setpoint - output| {:.3} deg at {:.1} ms (limit {:.1} deg)",
        deg(w),
        run.ms(c[wk].t_ns),
        deg(limit_rad)
    );
    if let Some(&k) = over.first() {
        let f = run.fault_in(k).map_or("?", |f| f.code.as_str());
        s.push_str(&format!("; over it only in the cycle that raised {f}"));
    }
    Ok(s)
}

/// Where the output went furthest from its target over the whole run (after any fault too),
/// relative to the first fault, and what the cycles around it show.
pub fn excursion(run: &Run) -> String {
    let c = &run.cycles;
    let Some((k, e)) = c
        .iter()
        .enumerate()
        .filter(|(_, x)| x.target_rad.is_finite() && x.output_rad.is_finite())
        .map(|(i, x)| (i, (x.target_rad - x.output_rad).abs()))
        .max_by(|a, b| a.1.total_cmp(&b.1))
    else {
        return "no cycle with a target and an output".into();
    };
    let deg = f64::to_degrees;
    let x = &c[k];
    let mut s = format!(
        "largest |target - output| {:.2} deg at {:.1} ms (target {:.2} deg, output {:.2} deg, axis {})",
        deg(e),
        run.ms(x.t_ns),
        deg(x.target_rad),
        deg(x.output_rad),
        x.state
    );
    if let Some(f) = run.faults.first()
        && let Some(kf) = run.cycle_at(f.t_ns)
    {
        let after = &c[kf..];
        let (lo, hi) = after
            .iter()
            .map(|x| x.output_rad)
            .filter(|v| v.is_finite())
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| (lo.min(v), hi.max(v)));
        let last = after.last().map_or(f64::NAN, |x| x.output_rad);
        let settle = after
            .iter()
            .rposition(|x| (x.output_rad - last).abs() > 0.5f64.to_radians())
            .map_or(0.0, |i| run.ms(after[i].t_ns) - run.ms(after[0].t_ns));
        s.push_str(&format!(
            "; from the fault cycle on (torque off) the output went from {:.2} deg to {:.2} deg (between {:.2} and {:.2}), \
             last more than 0.5 deg from its end value {:.0} ms after the fault",
            deg(c[kf].output_rad),
            deg(last),
            deg(lo),
            deg(hi),
            settle
        ));
    }
    if let Some(f) = run.faults.first() {
        let dt = (x.t_ns as f64 - f.t_ns as f64) * 1e-6;
        s.push_str(&format!(
            "; {:.1} ms {} the first fault ({} node {} at {:.1} ms)",
            dt.abs(),
            if dt < 0.0 { "before" } else { "after" },
            f.code,
            f.node,
            run.ms(f.t_ns)
        ));
    }
    s
}

/// A few lines around the first fault: lateness before it, the encoder's and the drives'
/// readings, and every cycle of the last `before` and the next `after`.
pub fn around_fault(run: &Run, before: usize, after: usize) -> Vec<String> {
    let Some(f) = run.faults.first() else { return Vec::new() };
    let Some(k) = run.cycle_at(f.t_ns) else {
        // In the bring-up: no cycle records yet, only the frames.
        let span = 40 * run.period_ns;
        let mut out = vec![format!(
            "fault {} node {} before the first cycle record ({}); the {} ms before it: {}",
            f.code,
            f.node,
            f.message,
            span / 1_000_000,
            run.lateness_between(f.t_ns.saturating_sub(span), f.t_ns, 0).figures()
        )];
        out.extend(syncs_before(run, f.t_ns, 40));
        return out;
    };
    let c = &run.cycles;
    let deg = f64::to_degrees;
    let mut out = Vec::new();
    let from = k.saturating_sub(before);
    let to = (k + after + 1).min(c.len());
    out.push(format!(
        "fault {} node {} at {:.1} ms (cycle {k} of {}): {}; the {} cycles before it: {}",
        f.code,
        f.node,
        run.ms(f.t_ns),
        c.len(),
        f.message,
        k - from,
        run.lateness_between(c[from].t_ns, f.t_ns, 0).figures()
    ));
    // Largest step of the output between consecutive cycles (a wrap of the single-turn
    // encoder reads as a jump near one turn), and how long it stood still.
    let mut jump = (0.0f64, 0usize);
    let mut stale_run = (0usize, 0usize, 0usize);
    for i in 1..=k.min(c.len() - 1) {
        let d = (c[i].output_rad - c[i - 1].output_rad).abs();
        if d > jump.0 {
            jump = (d, i);
        }
        if c[i].output_rad == c[i - 1].output_rad && c[i].encoder_missed() {
            stale_run.0 += 1;
            if stale_run.0 > stale_run.1 {
                stale_run.1 = stale_run.0;
                stale_run.2 = i;
            }
        } else {
            stale_run.0 = 0;
        }
    }
    let gaps = (from.max(1)..to).map(|i| c[i].t_ns.saturating_sub(c[i - 1].t_ns)).max().unwrap_or(0);
    out.push(format!(
        "up to the fault: largest output step {:.3} deg between cycles (at {:.1} ms), longest run of stale encoder \
         readings {} cycles (ending {:.1} ms), largest gap between deadlines around the fault {:.1} ms",
        deg(jump.0),
        run.ms(c[jump.1].t_ns),
        stale_run.1,
        run.ms(c[stale_run.2].t_ns),
        gaps as f64 * 1e-6
    ));
    for (i, x) in c.iter().enumerate().take(to).skip(from) {
        let drives: Vec<String> = x
            .drive_rad
            .iter()
            .zip(&x.drive_fresh)
            .zip(x.drive_torque_nm.iter().zip(&x.drive_actual_nm))
            .map(|((p, f), (t, a))| format!("{:.2}{} {:+.2}/{:+.2}Nm", deg(*p), if *f { "" } else { "*" }, t, a))
            .collect();
        out.push(format!(
            "{}{:>5} {:9.1} ms {:<9} sp {:8.2} out {:8.2}{} drives [{}] miss {} late {} skip {} wake {:.2} compute {:.2}",
            if i == k { ">" } else { " " },
            i,
            run.ms(x.t_ns),
            x.state,
            deg(x.setpoint_rad),
            deg(x.output_rad),
            if x.encoder_missed() { "*" } else { " " },
            drives.join(", "),
            x.missed,
            x.late,
            x.skipped,
            x.wake_late_ns as f64 * 1e-6,
            x.compute_ns as f64 * 1e-6
        ));
    }
    out
}

/// The last `n` SYNCs before `t_ns`: when (ms before `t_ns`), the gap since the SYNC before,
/// and the response times of the TPDOs that came after it (before the next SYNC).
fn syncs_before(run: &Run, t_ns: u64, n: usize) -> Vec<String> {
    let end = run.syncs.partition_point(|&s| s <= t_ns);
    let start = end.saturating_sub(n);
    let ms = |ns: u64| ns as f64 * 1e-6;
    (start..end)
        .map(|i| {
            let s = run.syncs[i];
            let next = run.syncs.get(i + 1).copied().unwrap_or(u64::MAX);
            let gap = i.checked_sub(1).map_or(0, |j| s - run.syncs[j]);
            let resp: Vec<String> = run
                .answers
                .iter()
                .filter(|a| a.arrival_ns >= s && a.arrival_ns < next)
                .map(|a| format!("{:.2}{}", ms(a.response_ns), if a.burst { "b" } else { "" }))
                .collect();
            format!("SYNC -{:.1} ms (gap {:.2} ms): TPDOs after {} ms", ms(t_ns - s), ms(gap), resp.join(" "))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)]
    use super::*;

    fn cyc(k: u64, state: &str, sp: f64, out: f64) -> Cycle {
        Cycle {
            t_ns: k * 2_000_000,
            state: state.into(),
            target_rad: 1.0,
            setpoint_rad: sp,
            output_rad: out,
            drive_fresh: vec![true, true],
            ..Cycle::default()
        }
    }

    fn run(cycles: Vec<Cycle>, faults: &[(u64, &str)]) -> Run {
        Run {
            cycles,
            faults: faults
                .iter()
                .map(|&(t, c)| Fault { t_ns: t, code: c.into(), node: 10, message: String::new() })
                .collect(),
            enabled_at: vec![1_000],
            period_ns: 2_000_000,
            window_ns: 1_500_000,
            answers: Vec::new(),
            syncs: Vec::new(),
            lateness_from_wire: false,
        }
    }

    #[test]
    fn the_wire_gives_the_syncs_and_answers_when_the_recording_lost_them() {
        use crate::candump::WireFrame;
        let cfg = tandem_daemon::config::Config::from_toml("config/sim.toml", tandem_daemon::config::EMBEDDED_SIM_TOML)
            .unwrap();
        let period = cfg.daemon.period_ns;
        let real0 = 1_700_000_000_000_000_000u64;
        let off = -1_699_999_000_000_000_000i64;
        let f = |id: u16, len: usize| tandem_drivers::Frame::new(id, &[0u8; 8][..len]).unwrap();
        let node = u16::from(cfg.axis.drives[0].node_id);
        // SYNCs at 0, 1, 2 and 5 periods (one gap of 3), each answered by the first drive a
        // tenth of a period later.
        let mut wire = Vec::new();
        for k in [0u64, 1, 2, 5] {
            wire.push(WireFrame { t_ns: real0 + k * period, frame: f(0x080, 0) });
            wire.push(WireFrame { t_ns: real0 + k * period + period / 10, frame: f(0x180 + node, 8) });
        }
        // A recording that kept none of them.
        let mut an = run(vec![cyc(0, "enabled", 0.0, 0.0)], &[]);
        an.period_ns = period;
        let an = an.on_wire(&wire, &cfg, off);
        let mono0 = (real0 as i64 + off) as u64;
        assert!(an.lateness_from_wire);
        assert_eq!(an.syncs, [0, 1, 2, 5].map(|k| mono0 + k * period));
        assert_eq!(an.answers.len(), 4);
        assert!(an.answers.iter().all(|a| a.response_ns == period / 10 && !a.burst));
        let l = an.lateness_between(mono0, mono0 + 6 * period, 0);
        assert_eq!((l.sync_gaps, l.sync_gap_max_ns), (1, 3 * period));
        assert!(!l.kept_period());
    }

    #[test]
    fn a_fault_in_the_first_cycle_after_enabling_leaves_nothing_to_supervise_and_passes() {
        // Enabled at 1000 ns (before cycle 0's record), faulted in cycle 0: no cycle pair.
        let an = run(vec![cyc(0, "faulted", 0.0, 0.0)], &[(1_500, "control_stalled")]);
        let r = following_error(&an, 0.5);
        assert!(r.as_ref().is_ok_and(|d| d.contains("control_stalled")), "{r:?}");
        // The same without the fault: records are missing, which is not a pass.
        let an = run(vec![cyc(0, "enabled", 0.0, 0.0)], &[]);
        assert!(following_error(&an, 0.5).is_err());
    }

    #[test]
    fn the_following_error_must_fault_in_the_first_cycle_over_the_limit() {
        let mut c = vec![cyc(0, "enabling", 0.0, 0.0), cyc(1, "enabled", 0.1, 0.0), cyc(2, "enabled", 0.2, 0.1)];
        c.push(cyc(3, "faulted", 0.3, 0.8));
        c.push(cyc(4, "faulted", 0.3, 2.0));
        // Over the 0.5 rad limit in cycle 3 (0.2 vs 0.8), faulted there: passes, even though
        // the output coasts further after the torque went off.
        assert!(following_error(&run(c.clone(), &[(6_500_000, "following_error")]), 0.5).is_ok());
        // No fault in that cycle: fails.
        assert!(following_error(&run(c.clone(), &[(8_500_000, "following_error")]), 0.5).is_err());
        // Over the limit for a cycle while still enabled: fails.
        c[3].state = "enabled".into();
        assert!(following_error(&run(c, &[(8_500_000, "following_error")]), 0.5).is_err());
    }

    #[test]
    fn the_setpoint_compared_is_the_one_before_the_cycle() {
        // Record 2's own setpoint is 0.6 from its output, the one the daemon compared 0.4.
        let c = vec![cyc(0, "enabling", 0.0, 0.0), cyc(1, "enabled", 0.4, 0.0), cyc(2, "enabled", 1.4, 0.4 + 0.4)];
        assert!(following_error(&run(c, &[]), 0.5).is_ok());
    }

    #[test]
    fn lateness_counts_skips_misses_and_late_wakes() {
        let mut c: Vec<Cycle> = (0..10).map(|k| cyc(k, "enabled", 0.0, 0.0)).collect();
        assert!(Lateness::of(&c, 2_000_000, 1_500_000).kept_period());
        c[3].skipped = 2;
        c[4].missed = 1;
        c[5].missed = 1;
        c[6].wake_late_ns = 600_000;
        let l = Lateness::of(&c, 2_000_000, 1_500_000);
        assert_eq!((l.skipped, l.missed_cycles, l.missed_run, l.overrun_wakes), (2, 2, 2, 1));
        assert!(!l.kept_period());
    }
}
