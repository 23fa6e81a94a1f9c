//! Where the VM's one CPU went during a run: `/proc/stat` (idle, softirq) and each thread's
//! user + system time (`/proc/PID/task/TID/stat`), between two samples.

use std::time::Instant;

/// One reading.
#[derive(Debug, Clone)]
pub struct Sample {
    at: Instant,
    /// All CPU time so far (user..steal), idle and softirq, in clock ticks.
    total: u64,
    idle: u64,
    softirq: u64,
    /// `process/thread` name and its ticks so far.
    tasks: Vec<(String, u64)>,
}

fn proc_stat() -> Option<(u64, u64, u64)> {
    let text = std::fs::read_to_string("/proc/stat").ok()?;
    let line = text.lines().find(|l| l.starts_with("cpu "))?;
    let v: Vec<u64> = line.split_whitespace().skip(1).filter_map(|x| x.parse().ok()).collect();
    // user nice system idle iowait irq softirq steal
    let total = v.iter().take(8).sum();
    Some((total, *v.get(3)? + v.get(4).copied().unwrap_or(0), *v.get(6)?))
}

/// Name and user + system ticks of one `stat` file.
fn task(stat: &str) -> Option<(String, u64)> {
    let open = stat.find('(')?;
    let close = stat.rfind(')')?;
    let comm = stat.get(open + 1..close)?.to_string();
    let rest: Vec<&str> = stat.get(close + 1..)?.split_whitespace().collect();
    // After the name: state ppid pgrp session tty tpgid flags minflt cminflt majflt cmajflt utime stime
    let utime: u64 = rest.get(11)?.parse().ok()?;
    let stime: u64 = rest.get(12)?.parse().ok()?;
    Some((comm, utime + stime))
}

/// Reads the CPU counters and every thread of `pids` (label, pid).
pub fn sample(pids: &[(&str, u32)]) -> Sample {
    let (total, idle, softirq) = proc_stat().unwrap_or((0, 0, 0));
    let mut tasks: Vec<(String, u64)> = Vec::new();
    for (label, pid) in pids {
        let Ok(dir) = std::fs::read_dir(format!("/proc/{pid}/task")) else { continue };
        for t in dir.flatten() {
            let Some((comm, ticks)) = std::fs::read_to_string(t.path().join("stat")).ok().and_then(|s| task(&s)) else {
                continue;
            };
            let key = if comm == *label { comm } else { format!("{label}/{comm}") };
            match tasks.iter_mut().find(|(k, _)| *k == key) {
                Some(e) => e.1 += ticks,
                None => tasks.push((key, ticks)),
            }
        }
    }
    Sample { at: Instant::now(), total, idle, softirq, tasks }
}

/// The shares of the CPU between two samples, largest first.
pub fn usage(a: &Sample, b: &Sample) -> String {
    let dt = b.total.saturating_sub(a.total);
    if dt == 0 {
        return "no CPU time counted".into();
    }
    let pct = |x: u64| 100.0 * x as f64 / dt as f64;
    let mut shares: Vec<(String, u64)> = b
        .tasks
        .iter()
        .map(|(k, v)| (k.clone(), v.saturating_sub(a.tasks.iter().find(|(ka, _)| ka == k).map_or(0, |x| x.1))))
        .collect();
    shares.sort_by_key(|x| std::cmp::Reverse(x.1));
    let listed: Vec<String> =
        shares.iter().filter(|(_, v)| pct(*v) >= 0.5).map(|(k, v)| format!("{k} {:.0} %", pct(*v))).collect();
    format!(
        "CPU over {:.1} s: idle {:.0} %, softirq {:.0} %, {}",
        b.at.duration_since(a.at).as_secs_f64(),
        pct(b.idle.saturating_sub(a.idle)),
        pct(b.softirq.saturating_sub(a.softirq)),
        if listed.is_empty() { "no thread of the run above 0.5 %".into() } else { listed.join(", ") }
    )
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)]
    use super::*;

    #[test]
    fn a_stat_line_with_spaces_in_the_name_parses() {
        let line = "123 (tandem control) S 1 123 123 0 -1 4194560 10 0 0 0 250 50 0 0 -51 0 5 0 100 0 0";
        assert_eq!(task(line), Some(("tandem control".into(), 300)));
    }

    #[test]
    fn usage_is_shares_of_the_time_between_samples() {
        let at = Instant::now();
        let a = Sample { at, total: 1000, idle: 500, softirq: 10, tasks: vec![("tandem-sim".into(), 100)] };
        let b = Sample {
            at,
            total: 1200,
            idle: 520,
            softirq: 30,
            tasks: vec![("tandem-sim".into(), 180), ("tandemd/tandem-control".into(), 60)],
        };
        let u = usage(&a, &b);
        assert!(u.contains("idle 10 %") && u.contains("softirq 10 %"), "{u}");
        assert!(u.contains("tandem-sim 40 %, tandemd/tandem-control 30 %"), "{u}");
    }
}
