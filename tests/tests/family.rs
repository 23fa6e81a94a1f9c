//! The seeded plant family (`tandem_sim::family`, issue 14 item 4) as tandemd meets it: each of
//! the twenty plants the results table uses parses with tandemd's config parser, brings up on
//! the embedded emulator in stepped time, and makes a short move each way in `preload_bias`
//! with config/sim.toml's untuned gains, without a fault, but for the plants of
//! [`KNOWN_BRING_UP_FAULTS`], which must still fail as that list says (so that the list goes
//! when the daemon learns to bring them up).

use tandem_daemon::config::Config;
use tandem_daemon::cycle::clock::StepClock;
use tandem_daemon::embedded;
use tandem_sim::family;

/// The moves, from the plant's initial 10°: up 10°, then back down 8° (both directions, so
/// both friction levels of every body are crossed).
const MOVES_DEG: [f64; 2] = [20.0, 12.0];
/// Cycles (1 ms) for each move: the profile takes about 0.15 s, the rest is settling.
const CYCLES_PER_MOVE: u64 = 1500;
/// How close the output must end to each target: the move went there, 5 % of the 10° move
/// (not a precision figure: the gains are untuned, and issue 14 measured sd of 3-5 counts
/// on such plants; the test prints each error in counts).
const ARRIVED_DEG: f64 = 0.5;

/// Plants tandemd cannot bring up today, with why, and the start of the error each gives.
///
/// None. Seed 12 (2 drives, gravity 2.13 Nm, output stiction 0.57 Nm downwards) was here
/// until the seating held the output (daemon/src/cycle/seat.rs, `Hold`): with the drives'
/// torques summing to zero, nothing but the output's friction held gravity while the actuators
/// crossed their gaps, and the output sagged from 10° to about 3°, past the 5° following error
/// limit (`bring-up: bring-up timed out: ramp-in ended in faulted (fault Some((10,
/// FollowingError)))`).
const KNOWN_BRING_UP_FAULTS: &[(u64, &str)] = &[];

/// What one plant did: `Err` says where it stopped.
fn bring_up_and_move(seed: u64) -> Result<Vec<f64>, String> {
    let text = family::draw(seed);
    let cfg = Config::from_toml(&format!("family seed {seed}"), &text).map_err(|e| format!("config: {e}"))?;
    let mut r = embedded::runner(&cfg, StepClock::new(), None).map_err(|e| format!("runner: {e}"))?;
    if let Err(e) = r.bring_up() {
        return Err(format!("bring-up: {e} (fault {:?})", r.last_fault()));
    }
    let mut errors_deg = Vec::new();
    for target_deg in MOVES_DEG {
        if !r.set_target(target_deg.to_radians()) {
            return Err(format!("move to {target_deg} deg refused: {:?} {:?}", r.axis_state(), r.last_fault()));
        }
        for _ in 0..CYCLES_PER_MOVE {
            r.run_cycle();
        }
        if let Some(fault) = r.last_fault() {
            return Err(format!("fault {fault:?} moving to {target_deg} deg ({:?})", r.axis_state()));
        }
        let y = r.sim().emulator().plant().output_position_rad().to_degrees();
        errors_deg.push(y - target_deg);
    }
    Ok(errors_deg)
}

#[test]
fn the_twenty_family_plants_parse_bring_up_and_move_without_a_fault() {
    let mut failures = Vec::new();
    for seed in 1..=20u64 {
        let t = family::truth(seed);
        let gaps: Vec<String> = t.drives.iter().map(|d| format!("{:.2}", d.backlash_deg)).collect();
        let what = format!(
            "{} drives, gaps {} deg, stiffness x{}, inertia x{}, gravity {} Nm",
            t.drives.len(),
            gaps.join("/"),
            t.mesh_stiffness_factor,
            t.output_inertia_factor,
            t.gravity_nm
        );
        let outcome = bring_up_and_move(seed);
        if let Some((_, expected)) = KNOWN_BRING_UP_FAULTS.iter().find(|(s, _)| *s == seed) {
            match &outcome {
                Err(e) if e.starts_with(expected) => eprintln!("seed {seed:2}: known: {e} ({what})"),
                _ => failures.push(format!(
                    "seed {seed}: listed in KNOWN_BRING_UP_FAULTS as {expected:?} but gave {outcome:?}: update the list"
                )),
            }
            continue;
        }
        match outcome {
            Ok(errors_deg) => {
                let counts: Vec<String> =
                    errors_deg.iter().map(|e| format!("{:+.1}", e / (360.0 / 131_072.0))).collect();
                eprintln!("seed {seed:2}: ok, errors {} counts ({what})", counts.join(" "));
                if errors_deg.iter().any(|e| e.abs() > ARRIVED_DEG) {
                    failures.push(format!("seed {seed}: ended {errors_deg:?} deg off its targets ({what})"));
                }
            }
            Err(e) => {
                eprintln!("seed {seed:2}: {e} ({what})");
                failures.push(format!("seed {seed}: {e} ({what})"));
            }
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

#[test]
fn the_truth_json_is_the_truth() {
    for seed in 1..=20u64 {
        let t = family::truth(seed);
        let back: family::Truth =
            serde_json::from_str(&t.to_json()).unwrap_or_else(|e| panic!("seed {seed}: {e}\n{}", t.to_json()));
        assert_eq!(back, t, "seed {seed}");
    }
}

#[test]
fn the_truth_is_what_tandemd_emulates() {
    for seed in [1u64, 7, 20] {
        let t = family::truth(seed);
        let cfg = Config::from_toml("family", &family::draw(seed)).unwrap_or_else(|e| panic!("{e}"));
        let plant = embedded::plant_for(&cfg).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(cfg.axis.drives.len(), t.drives.len());
        for ((axis, a), d) in cfg.axis.drives.iter().zip(&plant.params.actuators).zip(&t.drives) {
            assert_eq!(axis.eps_rad, d.eps_deg.to_radians(), "seed {seed} node {}", d.node_id);
            assert_eq!(a.backlash_rad, d.backlash_deg.to_radians());
            assert_eq!(
                (a.stiction_nm.pos, a.stiction_nm.neg),
                (d.friction.stiction_pos_nm, d.friction.stiction_neg_nm)
            );
        }
        assert_eq!(plant.params.output.gravity_nm, t.gravity_nm);
    }
}
