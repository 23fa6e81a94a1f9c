//! The seating (daemon/src/cycle/seat.rs) sans-IO against the emulator's mechanics alone
//! (`tandem_sim::plant::Plant`, no bus, no drive model): each of the twenty family plants, the
//! seating torques and hold loop tandemd would use on it, the readings the plant's encoders give.
//! With the hold loop the output stays (gravity up to 25 % of a drive's limit); without it, the
//! plant that gravity pulls hardest past its friction falls while its gears cross.

use tandem_daemon::config::Config;
use tandem_daemon::cycle::seat::{self, Hold, Seat, Step};
use tandem_daemon::telemetry::MAX_DRIVES;
use tandem_sim::family;
use tandem_sim::plant::Plant;

const PERIOD_NS: u64 = 1_000_000;

/// How far the output strayed from where it started while seating, and the seated backlash
/// minus each gap (rad).
fn seat_on(seed: u64, with_hold: bool) -> (f64, Vec<f64>) {
    let text = family::draw(seed);
    let cfg = Config::from_toml("family", &text).unwrap_or_else(|e| panic!("{e}"));
    let pc = tandem_sim::config::plant_from_file_text(&text).unwrap_or_else(|e| panic!("{e:?}"));
    let mut plant = Plant::new(pc.params.clone(), pc.seed);
    let n = plant.actuator_count();
    let p = cfg.control;
    let mut half = [0.0; MAX_DRIVES];
    for (h, l) in half.iter_mut().zip(&p.torque_limit_nm).take(n) {
        *h = 0.5 * l;
    }
    let mut active = [false; MAX_DRIVES];
    active[..n].fill(true);
    let Some(t) = seat::torques(&p.eps_rad, &active, p.kp_nm_per_rad, &half) else {
        panic!("seed {seed}: eps of one sign only")
    };
    // As the runner: as much hold as keeps every drive within its limit.
    let pair = 0.5 * t.iter().map(|t| t.abs()).sum::<f64>();
    let room = (0..n).map(|i| p.torque_limit_nm[i] / t[i].abs() - 1.0).fold(f64::INFINITY, f64::min);
    let hold = if with_hold { Hold::from_law(&p, pair * room) } else { Hold::OFF };
    let cpr = f64::from(pc.params.output.encoder_counts_per_rev);
    let output = |pl: &Plant| pl.output_encoder_counts() as f64 * std::f64::consts::TAU / cpr;
    let readings = |pl: &Plant| {
        let mut r = [0.0; MAX_DRIVES];
        for (i, r) in r.iter_mut().enumerate().take(n) {
            *r = pl.actuator_encoder_counts(i) as f64 * pc.params.actuators[i].encoder_resolution_rad;
        }
        r
    };
    let y0 = plant.output_position_rad();
    let mut s = Seat::default();
    s.start(0, t, PERIOD_NS, hold, output(&plant));
    let mut strayed = 0.0f64;
    let mut now = 0;
    let seated = loop {
        match s.step(now, &readings(&plant), output(&plant)) {
            Step::Torque(tq) => {
                for (i, tq) in tq.iter().enumerate().take(n) {
                    plant.set_torque(i, *tq);
                }
            }
            Step::Done(d) => break d,
        }
        plant.advance(PERIOD_NS as f64 * 1e-9);
        strayed = strayed.max((plant.output_position_rad() - y0).abs());
        now += PERIOD_NS;
        assert!(now < 2_000 * PERIOD_NS, "seed {seed}: seating ends");
    };
    let b_err = (0..n).map(|i| seated.backlash_rad[i] - pc.params.actuators[i].backlash_rad).collect();
    (strayed, b_err)
}

#[test]
fn with_the_hold_the_output_stays_on_every_family_plant() {
    let mut worst = (0.0f64, 0);
    for seed in 1..=20u64 {
        let (strayed, b_err) = seat_on(seed, true);
        let b: Vec<String> = b_err.iter().map(|e| format!("{:+.3}", e.to_degrees())).collect();
        eprintln!("seed {seed:2}: output strayed {:.3} deg, seated b - gap {} deg", strayed.to_degrees(), b.join(" "));
        if strayed > worst.0 {
            worst = (strayed, seed);
        }
        // Every gear crossed (a gear left in its gap reads no backlash, or a fraction of it).
        for (i, e) in b_err.iter().enumerate() {
            let gap = family::truth(seed).drives[i].backlash_deg.to_radians();
            assert!(*e > -0.5 * gap, "seed {seed} drive {i}: seated {:.3} deg short of its gap", -e.to_degrees());
        }
    }
    // A fifth of the following-error limit (5 deg) the bring-up runs under.
    assert!(worst.0 < 1f64.to_radians(), "seed {}: the output strayed {:.3} deg", worst.1, worst.0.to_degrees());
}

#[test]
fn without_the_hold_gravity_pulls_plant_12_down_while_its_gears_cross() {
    let (off, _) = seat_on(12, false);
    let (on, _) = seat_on(12, true);
    eprintln!("seed 12: strayed {:.3} deg without the hold, {:.3} deg with it", off.to_degrees(), on.to_degrees());
    assert!(off > 2f64.to_radians(), "without the hold: {:.3} deg", off.to_degrees());
    assert!(on < 0.5f64.to_radians(), "with the hold: {:.3} deg", on.to_degrees());
}
