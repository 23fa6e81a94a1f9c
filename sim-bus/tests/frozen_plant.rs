//! The mechanics of the committed plants are frozen: a scripted torque run on each config's
//! plant hashes every position, velocity and output-encoder reading of 3 s (3000 steps of
//! 1 ms, stick and slip both ways), and the hashes are those the plant gave before it learned
//! per-mesh overrides and direction-dependent friction (commit 7059959). A change to the
//! integration, the friction or the config conversion that moves any of these plants by one
//! bit fails here.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use tandem_sim::config::plant_from_file_text;
use tandem_sim::plant::Plant;

fn trajectory_hash(config: &str) -> u64 {
    let path = format!("{}/../config/{config}", env!("CARGO_MANIFEST_DIR"));
    let text = std::fs::read_to_string(&path).unwrap();
    let cfg = plant_from_file_text(&text).unwrap_or_else(|e| panic!("{path}: {}", e.message));
    let mut p = Plant::new(cfg.params, 9);
    let mut h: u64 = 0;
    for k in 0..3000u64 {
        for i in 0..p.actuator_count() {
            // Each drive its own wave, with a square offset that reverses every 0.35 s.
            let square = if k % 700 < 350 { 1.5 } else { -1.5 };
            p.set_torque(i, ((k as f64) * 0.013 + i as f64).sin() * 6.0 + square);
        }
        p.advance(0.001);
        let actuators =
            (0..p.actuator_count()).flat_map(|i| [p.actuator_position_rad(i), p.actuator_velocity_rad_s(i)]);
        for v in [p.output_position_rad(), p.output_velocity_rad_s()].into_iter().chain(actuators) {
            h = h.rotate_left(7) ^ v.to_bits();
        }
        h ^= p.output_encoder_counts() as u64;
    }
    h
}

#[test]
fn the_committed_plants_move_bit_for_bit_as_before() {
    for (config, expected) in [
        ("sim.toml", 0x64da_98dc_69ef_1d39u64),
        ("sim-plant-b.toml", 0xcbe7_180e_a1b8_3802),
        ("sim-3drives.toml", 0xc107_4fec_05a1_81bc),
        ("sim-faults.toml", 0x64da_98dc_69ef_1d39),
    ] {
        assert_eq!(trajectory_hash(config), expected, "{config}: the plant's trajectory changed");
    }
}
