//! Probe (ignored): what seating measures and how far the output moves, per config and seed.
//! `cargo test -p tandem-tests --test seat_probe -- --ignored --nocapture`

#![allow(clippy::expect_used)] // a measurement probe: a failed step is a failed probe

use tandem_daemon::config::Config;
use tandem_daemon::cycle::clock::StepClock;
use tandem_daemon::embedded;
use tandem_daemon::recording::{self, RecorderConfig};

struct Probe {
    /// Per drive: seated backlash minus the plant's gap, deg.
    b_err_deg: Vec<f64>,
    /// Per drive: referenced position minus true actuator position after bring-up + 300 ms, deg.
    ref_err_deg: Vec<f64>,
    /// Largest |y - y0| until the seated events, deg.
    sag_seat_deg: f64,
    /// Largest |y - y0| over the whole bring-up, deg.
    sag_all_deg: f64,
    outcome: String,
}

fn probe(name: &str, text: &str, seed: Option<u64>) -> Probe {
    let cfg = Config::from_toml(name, text).expect("config");
    let path = std::env::temp_dir().join(format!("tandem-seat-probe-{}.mcap", std::process::id()));
    let (mut sink, rec) = recording::start(RecorderConfig::new(&path), &[]).expect("recorder");
    sink.set_lossless(true);
    let mut r = embedded::runner(&cfg, StepClock::new(), seed).expect("runner").with_recorder(sink);
    let gaps: Vec<f64> =
        r.sim().emulator().plant().params().actuators.iter().map(|a| a.backlash_rad.to_degrees()).collect();
    let outcome = match r.bring_up() {
        Ok(()) => "ok".to_string(),
        Err(e) => format!("{e}"),
    };
    for _ in 0..300 {
        r.run_cycle();
    }
    let n = gaps.len();
    let truex: Vec<f64> = (0..n).map(|i| r.sim().emulator().plant().actuator_position_rad(i)).collect();
    r.shutdown();
    drop(r);
    rec.finish().expect("finish");
    let rec = recording::read(&path).expect("read");
    let _ = std::fs::remove_file(&path);
    let seated: Vec<(u64, f64, u64)> = rec
        .events
        .iter()
        .filter(|e| e["kind"] == "seated")
        .map(|e| {
            (
                e["node_id"].as_u64().unwrap_or(0),
                e["value"].as_f64().unwrap_or(f64::NAN),
                e["t_ns"].as_u64().unwrap_or(0),
            )
        })
        .collect();
    let t_seated = seated.first().map_or(u64::MAX, |s| s.2);
    let enabled_t = rec.events.iter().find(|e| e["kind"] == "drives_enabled").and_then(|e| e["t_ns"].as_u64());
    let mut y0 = None;
    let (mut sag_seat, mut sag_all) = (0.0f64, 0.0f64);
    let mut last = None;
    for c in &rec.cycles {
        let t = c["t_ns"].as_u64().unwrap_or(0);
        let y = c["output_rad"].as_f64().unwrap_or(0.0).to_degrees();
        if enabled_t.is_some_and(|e| t >= e) {
            let y0 = *y0.get_or_insert(y);
            if t <= t_seated {
                sag_seat = sag_seat.max((y - y0).abs());
            }
            if c["axis_state"] == "enabling" {
                sag_all = sag_all.max((y - y0).abs());
            }
        }
        last = Some(c);
    }
    let last = last.expect("cycles");
    let drives = last["drives"].as_array().expect("drives");
    let ref_err_deg = (0..n)
        .map(|i| drives[i]["position_rad"].as_f64().unwrap_or(f64::NAN).to_degrees() - truex[i].to_degrees())
        .collect();
    let mut b_err_deg = vec![f64::NAN; n];
    for (node, b, _) in &seated {
        let i = cfg.axis.drives.iter().position(|d| u64::from(d.node_id) == *node).expect("node");
        b_err_deg[i] = b - gaps[i];
    }
    Probe { b_err_deg, ref_err_deg, sag_seat_deg: sag_seat, sag_all_deg: sag_all, outcome }
}

fn fmt(v: &[f64]) -> String {
    v.iter().map(|x| format!("{x:+.3}")).collect::<Vec<_>>().join(" ")
}

fn stats(name: &str, all: &[f64]) {
    let n = all.len() as f64;
    let mean = all.iter().sum::<f64>() / n;
    let rms = (all.iter().map(|x| x * x).sum::<f64>() / n).sqrt();
    let max = all.iter().fold(0.0f64, |m, x| m.max(x.abs()));
    eprintln!("  {name}: mean {mean:+.4} rms {rms:.4} max|.| {max:.4} deg (n {})", all.len());
}

#[test]
#[ignore]
fn committed_configs() {
    let root = concat!(env!("CARGO_MANIFEST_DIR"), "/..");
    for file in ["config/sim.toml", "config/sim-plant-b.toml", "config/sim-3drives.toml"] {
        let text = std::fs::read_to_string(format!("{root}/{file}")).expect("config");
        let (mut b, mut re, mut sag) = (Vec::new(), Vec::new(), Vec::new());
        for seed in 1..=12u64 {
            let p = probe(file, &text, Some(seed));
            eprintln!(
                "{file} seed {seed:2}: {} b-gap {} ref {} sag seat {:.4} all {:.4}",
                p.outcome,
                fmt(&p.b_err_deg),
                fmt(&p.ref_err_deg),
                p.sag_seat_deg,
                p.sag_all_deg
            );
            b.extend(p.b_err_deg);
            re.extend(p.ref_err_deg);
            sag.push(p.sag_all_deg);
        }
        eprintln!("{file}:");
        stats("seated b - gap", &b);
        stats("reference error", &re);
        stats("sag (bring-up)", &sag);
    }
}

#[test]
#[ignore]
fn family() {
    let (mut b, mut re) = (Vec::new(), Vec::new());
    for seed in 1..=20u64 {
        let text = tandem_sim::family::draw(seed);
        let t = tandem_sim::family::truth(seed);
        let p = probe("family", &text, None);
        eprintln!(
            "family {seed:2} (n {}, g {:.2}, k x{}): {} b-gap {} ref {} sag seat {:.4} all {:.4}",
            t.drives.len(),
            t.gravity_nm,
            t.mesh_stiffness_factor,
            p.outcome,
            fmt(&p.b_err_deg),
            fmt(&p.ref_err_deg),
            p.sag_seat_deg,
            p.sag_all_deg
        );
        b.extend(p.b_err_deg.iter().filter(|x| x.is_finite()));
        re.extend(p.ref_err_deg);
    }
    stats("seated b - gap", &b);
    stats("reference error", &re);
}

/// Dump one bring-up's cycles: SEAT_PROBE_FILE (config path) or SEAT_PROBE_FAMILY (seed), SEAT_PROBE_SEED.
#[test]
#[ignore]
fn dump() {
    let root = concat!(env!("CARGO_MANIFEST_DIR"), "/..");
    let text = match std::env::var("SEAT_PROBE_FAMILY") {
        Ok(s) => tandem_sim::family::draw(s.parse().expect("seed")),
        Err(_) => {
            let file = std::env::var("SEAT_PROBE_FILE").unwrap_or_else(|_| "config/sim.toml".into());
            std::fs::read_to_string(format!("{root}/{file}")).expect("config")
        }
    };
    let seed = std::env::var("SEAT_PROBE_SEED").ok().map(|s| s.parse().expect("seed"));
    let cfg = Config::from_toml("dump", &text).expect("config");
    let path = std::env::temp_dir().join(format!("tandem-seat-dump-{}.mcap", std::process::id()));
    let (mut sink, rec) = recording::start(RecorderConfig::new(&path), &[]).expect("recorder");
    sink.set_lossless(true);
    let mut r = embedded::runner(&cfg, StepClock::new(), seed).expect("runner").with_recorder(sink);
    let res = r.bring_up();
    eprintln!("{res:?}");
    r.shutdown();
    drop(r);
    rec.finish().expect("finish");
    let rec = recording::read(&path).expect("read");
    let _ = std::fs::remove_file(&path);
    for e in &rec.events {
        eprintln!("event {e}");
    }
    for c in &rec.cycles {
        if c["axis_state"] != "enabling" {
            continue;
        }
        let d = c["drives"].as_array().expect("drives");
        let tq: Vec<String> = d.iter().map(|d| format!("{:+.3}", d["torque_cmd_nm"].as_f64().unwrap_or(0.0))).collect();
        let pos: Vec<String> =
            d.iter().map(|d| format!("{:+.4}", d["position_rad"].as_f64().unwrap_or(0.0).to_degrees())).collect();
        eprintln!(
            "{} y {:.4} tq {} pos {}",
            c["cycle"],
            c["output_rad"].as_f64().unwrap_or(0.0).to_degrees(),
            tq.join(" "),
            pos.join(" ")
        );
    }
}
