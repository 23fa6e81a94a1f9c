//! Health: the cycle's counters (frames missed, late and unexpected, refused sends, loop
//! timing), the axis's mechanical health figures (torque difference, preload torque and its
//! copper loss, backlash crossings) and the status snapshot the runner publishes through a
//! triple buffer. Plain numbers in fixed-size fields; nothing here allocates, blocks or
//! touches the bus, and it depends on nothing but the telemetry types.

use crate::telemetry::{EventKind, Health, LatenessHistogram, MAX_DRIVES, StatusSnapshot, TimingSnapshot};

/// What the cycle counts.
#[derive(Debug, Clone, Default)]
pub struct Counters {
    pub missed_total: u64,
    /// TPDOs that came after their cycle's window (taken at the start of the next cycle).
    pub late_total: u64,
    pub late_this_cycle: u32,
    /// Frames that matched no device of the axis.
    pub unexpected_frames: u64,
    pub tx_errors: u64,
    pub tx_full_total: u64,
    /// Frames the bus dropped from the daemon's full receive queue (SO_RXQ_OVFL), as of the
    /// last frame read.
    pub rx_dropped: u64,
    /// Receives that failed with an error other than bus-off (the cycle carried on).
    pub rx_errors: u64,
    /// Loop timing, last and worst (`next_deadline_ns` is the schedule's, filled in on read).
    pub timing: TimingSnapshot,
    /// Wake-up lateness of every cycle (real-time clock only).
    pub lateness: LatenessHistogram,
}

impl Counters {
    /// A wake-up skipped `skipped` deadlines.
    pub fn woke(&mut self, skipped: u64) {
        if skipped > 0 {
            self.timing.overruns += 1;
            self.timing.skipped_deadlines += skipped;
        }
    }

    /// The cycle's measured times (real-time clocks only).
    pub fn measured(&mut self, wake_late_ns: u64, compute_ns: u64) {
        let t = &mut self.timing;
        t.wake_late_ns = wake_late_ns;
        t.wake_late_max_ns = t.wake_late_max_ns.max(wake_late_ns);
        t.compute_ns = compute_ns;
        t.compute_max_ns = t.compute_max_ns.max(compute_ns);
        self.lateness.add(wake_late_ns);
    }

    /// The timing, with the next deadline from the schedule.
    pub fn timing(&self, next_deadline_ns: u64) -> TimingSnapshot {
        TimingSnapshot { next_deadline_ns, ..self.timing }
    }
}

/// The axis's mechanical health, from the drives' actual torques.
#[derive(Debug, Clone)]
pub struct HealthMonitor {
    health: Health,
    /// R / (gear * kt)^2: copper loss per output torque squared, W/(N m)^2.
    loss_coeff: [f64; MAX_DRIVES],
    torque_limit_nm: [f64; MAX_DRIVES],
    /// A torque difference above this raises one `torque_difference` event (until it falls
    /// below 80 % of it).
    pub torque_difference_limit_nm: f64,
    crossing_sign: [i8; MAX_DRIVES],
    torque_alarm: bool,
}

impl HealthMonitor {
    pub fn new(loss_coeff: [f64; MAX_DRIVES], torque_limit_nm: [f64; MAX_DRIVES], limit_nm: f64) -> Self {
        Self {
            health: Health::default(),
            loss_coeff,
            torque_limit_nm,
            torque_difference_limit_nm: limit_nm,
            crossing_sign: [0; MAX_DRIVES],
            torque_alarm: false,
        }
    }

    pub fn health(&self) -> Health {
        self.health
    }

    /// One cycle of `dt_s` with the actual torques of the drives carrying the axis (`None`
    /// for the others). Returns the event to record when the torque difference crosses its
    /// limit.
    pub fn update(&mut self, torques_nm: &[Option<f64>; MAX_DRIVES], dt_s: f64) -> Option<EventKind> {
        let mut min = f64::INFINITY;
        let mut max = f64::NEG_INFINITY;
        let mut sum = 0.0;
        let mut sum_abs = 0.0;
        let mut coeff = 0.0;
        let mut members = 0;
        for (i, t) in torques_nm.iter().enumerate() {
            let Some(t) = *t else { continue };
            min = min.min(t);
            max = max.max(t);
            sum += t;
            sum_abs += t.abs();
            coeff += self.loss_coeff[i];
            members += 1;
            let threshold = 0.02 * self.torque_limit_nm[i];
            let sign = if t > threshold {
                1
            } else if t < -threshold {
                -1
            } else {
                0
            };
            if sign != 0 {
                if self.crossing_sign[i] != 0 && sign != self.crossing_sign[i] {
                    self.health.backlash_crossings += 1;
                }
                self.crossing_sign[i] = sign;
            }
        }
        let h = &mut self.health;
        if members == 0 {
            h.torque_difference_nm = 0.0;
            h.preload_torque_nm = 0.0;
            h.preload_loss_w = 0.0;
            return None;
        }
        let diff = max - min;
        let preload = 0.5 * (sum_abs - f64::abs(sum));
        h.torque_difference_nm = diff;
        h.preload_torque_nm = preload;
        // Each member carries the preload torque against the others.
        h.preload_loss_w = coeff * preload * preload;
        h.preload_energy_j += h.preload_loss_w * dt_s;
        let limit = self.torque_difference_limit_nm;
        if diff > limit && !self.torque_alarm {
            self.torque_alarm = true;
            return Some(EventKind::TorqueDifference { torque_nm: diff });
        } else if diff < 0.8 * limit {
            self.torque_alarm = false;
        }
        None
    }
}

/// Where the status goes (the API's side of a triple buffer), if anywhere.
#[derive(Default)]
pub struct Publisher {
    status: Option<triple_buffer::Input<StatusSnapshot>>,
}

impl std::fmt::Debug for Publisher {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Publisher").field("connected", &self.status.is_some()).finish()
    }
}

impl Publisher {
    pub fn new(status: triple_buffer::Input<StatusSnapshot>) -> Self {
        Self { status: Some(status) }
    }

    /// Someone reads the status (else the snapshot need not be built).
    pub fn connected(&self) -> bool {
        self.status.is_some()
    }

    pub fn write(&mut self, s: StatusSnapshot) {
        if let Some(st) = self.status.as_mut() {
            st.write(s);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pad<T: Copy + Default>(v: &[T]) -> [T; MAX_DRIVES] {
        let mut a = [T::default(); MAX_DRIVES];
        a[..v.len()].copy_from_slice(v);
        a
    }

    fn monitor() -> HealthMonitor {
        HealthMonitor::new(pad(&[0.5, 0.5]), pad(&[10.0, 10.0]), 4.0)
    }

    #[test]
    fn preload_difference_loss_and_the_alarm_once() {
        let mut m = monitor();
        // +3 and -2 N m: 2 N m of preload, 5 N m apart.
        let e = m.update(&pad(&[Some(3.0), Some(-2.0)]), 0.001);
        assert_eq!(e, Some(EventKind::TorqueDifference { torque_nm: 5.0 }));
        let h = m.health();
        assert_eq!((h.torque_difference_nm, h.preload_torque_nm), (5.0, 2.0));
        assert!((h.preload_loss_w - 1.0 * 4.0).abs() < 1e-12);
        assert!((h.preload_energy_j - 0.004).abs() < 1e-12);
        assert_eq!(m.update(&pad(&[Some(3.0), Some(-2.0)]), 0.001), None, "once a streak");
        assert_eq!(m.update(&pad(&[Some(1.0), Some(-1.0)]), 0.001), None);
        assert!(m.update(&pad(&[Some(3.0), Some(-2.0)]), 0.001).is_some(), "re-armed below 80 %");
    }

    #[test]
    fn a_torque_changing_sign_is_a_backlash_crossing_and_no_members_no_figures() {
        let mut m = monitor();
        for t in [1.0, 0.1, -1.0, -2.0, 1.0] {
            m.update(&pad(&[Some(t)]), 0.001);
        }
        assert_eq!(m.health().backlash_crossings, 2, "the dead band (2 % of the limit) is no crossing");
        m.update(&[None; MAX_DRIVES], 0.001);
        assert_eq!(m.health().preload_torque_nm, 0.0);
    }

    #[test]
    fn counters_count_overruns_and_keep_the_worst_times() {
        let mut c = Counters::default();
        c.woke(0);
        c.woke(3);
        c.measured(50, 10);
        c.measured(20, 30);
        let t = c.timing(1234);
        assert_eq!((t.overruns, t.skipped_deadlines, t.next_deadline_ns), (1, 3, 1234));
        assert_eq!((t.wake_late_ns, t.wake_late_max_ns, t.compute_ns, t.compute_max_ns), (20, 50, 30, 30));
        assert_eq!(c.lateness.count(), 2);
    }
}
