//! `tandemctl watch`: a live view redrawn in place, or one JSON line per stream message.
//!
//! Terminal handling is nix's termios (non-canonical, no echo) and three ANSI sequences
//! (home, clear line, hide cursor), kept by hand: a terminal crate's raw mode (crossterm's
//! `enable_raw_mode` is cfmakeraw) also clears ISIG, and `watch` wants Ctrl-C to stay a signal.

use std::collections::VecDeque;
use std::io::{IsTerminal, Write};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use tandem_proto::status::Status;
use tandem_proto::{ApiError, Client, Telemetry};

use crate::{Failure, counts_per_rev, fault_text, rad_to_counts, text, typed};

/// Puts the terminal in non-canonical, no-echo mode for `watch` and restores it on drop.
struct RawTerminal {
    saved: Option<nix::sys::termios::Termios>,
}

impl RawTerminal {
    fn new() -> Self {
        use nix::sys::termios::{LocalFlags, SetArg, tcgetattr, tcsetattr};
        let stdin = std::io::stdin();
        let Ok(saved) = tcgetattr(&stdin) else { return Self { saved: None } };
        let mut raw = saved.clone();
        // Keep ISIG, so Ctrl-C still raises SIGINT, which watch turns into a clean exit.
        raw.local_flags.remove(LocalFlags::ICANON | LocalFlags::ECHO);
        let _ = tcsetattr(&stdin, SetArg::TCSANOW, &raw);
        print!("\x1b[?25l\x1b[2J");
        Self { saved: Some(saved) }
    }
}

impl Drop for RawTerminal {
    fn drop(&mut self) {
        if let Some(saved) = &self.saved {
            let _ = nix::sys::termios::tcsetattr(std::io::stdin(), nix::sys::termios::SetArg::TCSANOW, saved);
        }
        println!("\x1b[?25h");
        let _ = std::io::stdout().flush();
    }
}

/// The axes' names when the daemon runs several and the client names none (a status naming
/// none answers with every axis).
fn every_axis(client: &mut Client) -> Result<Option<Vec<String>>, Failure> {
    if client.axis().is_some() {
        return Ok(None);
    }
    let reply = tandem_proto::check_ok(client.request(&serde_json::json!({"id": 1, "cmd": "status"}))?)?;
    let Some(serde_json::Value::Array(axes)) = reply.get("axes") else { return Ok(None) };
    Ok(Some(axes.iter().map(|a| text(a, "axis").to_owned()).collect()))
}

/// Ctrl-C, SIGTERM and (on a terminal) q end the view.
fn quit_flag(live: bool) -> Result<Arc<AtomicBool>, Failure> {
    let quit = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register(sig, Arc::clone(&quit)).map_err(|e| Failure::io(format!("signal {sig}: {e}")))?;
    }
    if live {
        let q = Arc::clone(&quit);
        // Reads keys until q; the thread ends with the process.
        let _ = std::thread::Builder::new().name("tandemctl-keys".into()).spawn(move || {
            use std::io::Read;
            let mut byte = [0u8; 1];
            while std::io::stdin().read(&mut byte).is_ok_and(|n| n == 1) {
                if byte[0] == b'q' || byte[0] == b'Q' {
                    q.store(true, Ordering::Relaxed);
                    return;
                }
            }
        });
    }
    Ok(quit)
}

/// An event message as one line of the view.
fn event_line(e: &serde_json::Value, axis: Option<&str>) -> String {
    let mut line = format!("{:>9} {}{}", e["cycle"], axis.map_or(String::new(), |a| format!("{a}: ")), text(e, "kind"));
    for (k, v) in e.as_object().into_iter().flatten() {
        if !matches!(k.as_str(), "kind" | "cycle" | "t_ns") {
            line.push_str(&format!(" {k}={v}"));
        }
    }
    line
}

/// `watch` of every axis: one line per axis, and the latest events of all.
fn watch_every_axis(client: &mut Client, json_out: bool, rate_hz: f64, names: Vec<String>) -> Result<(), Failure> {
    let mut cpr = Vec::with_capacity(names.len());
    for name in &names {
        let reply = tandem_proto::check_ok(
            client.request(&serde_json::json!({"id": 1, "cmd": "config", "axis": name, "format": "json"}))?,
        )?;
        let config: tandem_proto::ConfigJson =
            typed(reply.get("config").unwrap_or(&serde_json::Value::Null), "config")?;
        cpr.push(counts_per_rev(&config));
    }
    let reply = client.subscribe(rate_hz, true)?;
    let rate = reply["rate_hz"].as_f64().unwrap_or(rate_hz);
    client.set_timeout(Duration::from_millis(200))?;
    let live = !json_out && std::io::stdout().is_terminal();
    // The terminal first: the key reader must start reading in non-canonical mode.
    let _terminal = live.then(RawTerminal::new);
    let quit = quit_flag(live)?;
    let mut latest: Vec<Option<Status>> = vec![None; names.len()];
    let mut events: VecDeque<String> = VecDeque::new();
    while !quit.load(Ordering::Relaxed) {
        let msg = match client.next_message() {
            Ok(m) => m,
            Err(ApiError::Timeout) => continue,
            Err(e) => return Err(e.into()),
        };
        if !live {
            println!("{msg}");
            continue;
        }
        let axis = msg.get("axis").and_then(serde_json::Value::as_str);
        if let Some(e) = msg.get("event") {
            if events.len() >= 8 {
                events.pop_front();
            }
            events.push_back(event_line(e, axis));
        }
        if msg.get("telemetry").is_some() {
            let m: Telemetry = typed(&msg, "telemetry")?;
            if let Some(i) = names.iter().position(|n| Some(n.as_str()) == m.axis.as_deref()) {
                latest[i] = Some(m.telemetry);
            }
            let mut out = String::new();
            let mut line = |l: String| {
                out.push_str(&l);
                out.push_str("\x1b[K\n");
            };
            line(format!(
                "tandem watch — {} axes · {rate:.0} Hz · {} messages dropped   (q to quit)",
                names.len(),
                m.dropped
            ));
            line(String::new());
            line(format!(
                "{:<12} {:<10} {:<13} {:>11} {:>11} {:>9} {:>4}  {}",
                "axis", "state", "mode", "output deg", "target deg", "err cnt", "pos", "last fault"
            ));
            for (k, name) in names.iter().enumerate() {
                match &latest[k] {
                    Some(s) => line(format!(
                        "{:<12} {:<10} {:<13} {:>11.4} {:>11.4} {:>+9.1} {:>4}  {}",
                        name,
                        s.axis_state,
                        s.mode,
                        s.output_position_rad.to_degrees(),
                        s.target_position_rad.to_degrees(),
                        rad_to_counts(s.output_position_rad - s.target_position_rad, cpr[k]),
                        if s.in_position { "yes" } else { "no" },
                        fault_text(s)
                    )),
                    None => line(format!("{name:<12} (no telemetry yet)")),
                }
            }
            line(String::new());
            line("events".into());
            for i in 0..8 {
                line(events.get(i).cloned().unwrap_or_default());
            }
            print!("\x1b[H{out}");
            let _ = std::io::stdout().flush();
        }
    }
    Ok(())
}

pub(crate) fn cmd_watch(client: &mut Client, json_out: bool, rate_hz: f64) -> Result<(), Failure> {
    if let Some(names) = every_axis(client)? {
        return watch_every_axis(client, json_out, rate_hz, names);
    }
    let live = !json_out && std::io::stdout().is_terminal();
    let config = client.get_config()?;
    let cpr = counts_per_rev(&config);
    let eps: Vec<f64> = config.axis.drives.iter().map(|d| d.eps_rad).collect();
    let reply = client.subscribe(rate_hz, true)?;
    let rate = reply["rate_hz"].as_f64().unwrap_or(rate_hz);
    client.set_timeout(Duration::from_millis(200))?;
    let _terminal = live.then(RawTerminal::new);
    let quit = quit_flag(live)?;
    let mut events: VecDeque<String> = VecDeque::new();
    let mut last: Option<(u64, u64)> = None;
    let mut cycle_hz = f64::NAN;
    while !quit.load(Ordering::Relaxed) {
        let msg = match client.next_message() {
            Ok(m) => m,
            Err(ApiError::Timeout) => {
                // A timeout poisons nothing here: stream lines need no pairing with requests.
                continue;
            }
            Err(e) => return Err(e.into()),
        };
        if !live {
            println!("{msg}");
            continue;
        }
        if let Some(e) = msg.get("event") {
            if events.len() >= 6 {
                events.pop_front();
            }
            events.push_back(event_line(e, None));
        }
        if msg.get("telemetry").is_some() {
            let m: Telemetry = typed(&msg, "telemetry")?;
            let s = &m.telemetry;
            let (cycle, t_ns) = (s.cycle, s.t_ns);
            if let Some((c0, t0)) = last
                && t_ns > t0
            {
                cycle_hz = (cycle - c0.min(cycle)) as f64 * 1e9 / (t_ns - t0) as f64;
            }
            last = Some((cycle, t_ns));
            let dropped = m.dropped;
            print!("\x1b[H{}", watch_screen(s, &eps, cpr, cycle_hz, rate, dropped, &events));
            let _ = std::io::stdout().flush();
        }
    }
    Ok(())
}

/// One screen of `watch`; every line ends by clearing the rest of it.
fn watch_screen(
    s: &Status,
    eps: &[f64],
    cpr: f64,
    cycle_hz: f64,
    rate: f64,
    dropped: u64,
    events: &VecDeque<String>,
) -> String {
    let mut out = String::new();
    let mut line = |l: String| {
        out.push_str(&l);
        out.push_str("\x1b[K\n");
    };
    line(format!("tandem watch — axis {} · mode {} · policy {}   (q to quit)", s.axis_state, s.mode, s.policy));
    line(String::new());
    let (setpoint, delta) = (s.setpoint_rad, s.delta_rad);
    let (target, output) = (s.target_position_rad, s.output_position_rad);
    line(format!(
        "output   {:>11.4} deg     target {:>11.4} deg   error {:>+9.1} counts",
        output.to_degrees(),
        target.to_degrees(),
        rad_to_counts(output - target, cpr)
    ));
    line(format!(
        "setpoint {:>11.4} deg     delta  {:>+11.4} deg   in position {}",
        setpoint.to_degrees(),
        delta.to_degrees(),
        if s.in_position { "yes" } else { "no" }
    ));
    line(String::new());
    line("drive  state                    active  position deg  reference deg   eps deg  torque Nm  emcy".into());
    for (i, d) in s.drives.iter().enumerate() {
        let e = eps.get(i).copied().unwrap_or(0.0);
        line(format!(
            "{:>5}  {:<24} {:<6} {:>12.4} {:>14.4} {:>9.3} {:>10.3}  {:#06x}",
            d.node_id,
            d.state,
            if d.active { "yes" } else { "no" },
            d.position_rad.to_degrees(),
            (setpoint + e + delta).to_degrees(),
            e.to_degrees(),
            d.torque_nm,
            d.last_emcy
        ));
    }
    line(String::new());
    let h = &s.health;
    line(format!(
        "health   torque diff {:>7.3} Nm   preload {:>7.3} Nm   loss {:>7.3} W   energy {:>9.2} J   backlash crossings {}",
        h.torque_difference_nm, h.preload_torque_nm, h.preload_loss_w, h.preload_energy_j, h.backlash_crossings
    ));
    line(format!(
        "timing   cycle {:>10}   {:>7.1} Hz   missed frames {}   unexpected {}   tx full {}   recorder dropped {}",
        s.cycle, cycle_hz, s.missed_frames_total, s.unexpected_frames, s.tx_queue_full, s.recorder_dropped
    ));
    line(format!("view     {rate:.0} Hz, {dropped} messages dropped   last fault: {}", fault_text(s)));
    line(String::new());
    line("events".into());
    for i in 0..6 {
        line(events.get(i).cloned().unwrap_or_default());
    }
    out
}
