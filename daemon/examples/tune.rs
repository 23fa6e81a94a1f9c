//! Scratch: control law against the plant directly (no bus), to tune gains.
use tandem_daemon::control::*;
use tandem_daemon::telemetry::*;
use tandem_sim::plant::*;

fn deg(d: f64) -> f64 { d.to_radians() }

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let kp: f64 = args.get(1).map_or(150.0, |s| s.parse().unwrap());
    let kd: f64 = args.get(2).map_or(1.5, |s| s.parse().unwrap());
    let alpha: f64 = args.get(3).map_or(10.0, |s| s.parse().unwrap());
    let eps_deg: f64 = args.get(4).map_or(1.0, |s| s.parse().unwrap());
    let stiction_ratio: f64 = args.get(5).map_or(1.2, |s| s.parse().unwrap());
    let settle: f64 = args.get(6).map_or(2.0, |s| s.parse().unwrap());
    let dkp: f64 = args.get(7).map_or(0.0, |s| s.parse().unwrap());
    let dkd: f64 = args.get(8).map_or(0.0, |s| s.parse().unwrap());
    let ki: f64 = args.get(9).map_or(500.0, |s| s.parse().unwrap());
    let vf: f64 = args.get(10).map_or(80.0, |s| s.parse().unwrap());
    let n = 2;
    let act = ActuatorParams {
        inertia_kgm2: 0.004, coulomb_nm: 0.5, stiction_nm: 0.5 * stiction_ratio, viscous_nms_per_rad: 0.05,
        torque_limit_nm: 10.0, backlash_rad: deg(1.0), mesh_stiffness_nm_per_rad: 3000.0,
        mesh_damping_nms_per_rad: 1.0, encoder_resolution_rad: deg(0.05), encoder_dead_zone_rad: deg(0.1),
    };
    let params = PlantParams {
        actuators: vec![act; n],
        output: OutputParams { inertia_kgm2: 0.02, coulomb_nm: 0.5, stiction_nm: 0.5 * stiction_ratio, viscous_nms_per_rad: 0.05, gravity_nm: 0.0, encoder_counts_per_rev: 1 << 17 },
        substep_s: 1e-4, friction_ripple: 0.1, initial_position_rad: deg(10.0),
    };
    let count = 2.0 * std::f64::consts::PI / f64::from(1u32 << 17);
    for mode in [Mode::Single, Mode::Preload, Mode::PreloadBias] {
        let mut eps = [0.0; MAX_DRIVES];
        eps[0] = deg(eps_deg); eps[1] = -deg(eps_deg);
        let cp = ControlParams {
            mode, n_drives: n, kp_nm_per_rad: kp, kd_nms_per_rad: kd, ki_single_nm_per_rad_s: ki,
            velocity_filter_hz: vf, eps_rad: eps, alpha_per_s: alpha, delta_limit_rad: deg(1.0), delta_kp: dkp, delta_kd_s: dkd,
            torque_limit_nm: [10.0; MAX_DRIVES], velocity_limit_rad_s: deg(180.0), accel_limit_rad_s2: deg(1800.0),
            position_min_rad: deg(-10.0), position_max_rad: deg(100.0),
        };
        let mut plant = Plant::new(params.clone(), 42);
        let mut ctl = Controller::new(cp, deg(10.0));
        let mut rng = SplitMix64::new(7);
        let dt = 1e-3;
        let mut pending = [0.0; MAX_DRIVES];
        let mut delayed = [0.0; MAX_DRIVES];
        let mut errs = vec![];
        let run = |plant: &mut Plant, ctl: &mut Controller, pending: &mut [f64; MAX_DRIVES], delayed: &mut [f64; MAX_DRIVES], secs: f64| {
            for _ in 0..(secs / dt) as usize {
                for i in 0..n { plant.set_torque(i, delayed[i]); }
                *delayed = *pending;
                plant.advance(dt);
                let mut inp = Inputs::default();
                for i in 0..n { inp.actuator_rad[i] = plant.actuator_encoder_counts(i) as f64 * deg(0.05); }
                inp.output_rad = (plant.output_encoder_counts() as f64 + 0.5) * count;
                let out = ctl.step(&inp, dt);
                *pending = out.torque_nm;
            }
        };
        for k in 0..100 {
            let t = deg(5.0 + 85.0 * rng.next_f64());
            let pre = if k % 2 == 0 { t - deg(3.0) } else { t + deg(3.0) };
            ctl.set_target(pre);
            run(&mut plant, &mut ctl, &mut pending, &mut delayed, 1.0);
            ctl.set_target(t);
            run(&mut plant, &mut ctl, &mut pending, &mut delayed, settle);
            errs.push((plant.output_position_rad() - t) / count);
        }
        let mean = errs.iter().sum::<f64>() / errs.len() as f64;
        let sd = (errs.iter().map(|e| (e - mean).powi(2)).sum::<f64>() / (errs.len() - 1) as f64).sqrt();
        let rms = (errs.iter().map(|e| e * e).sum::<f64>() / errs.len() as f64).sqrt();
        let max = errs.iter().fold(0.0f64, |m, e| m.max(e.abs()));
        println!("{:13} mean {:8.2} sd {:8.2} rms {:8.2} max {:8.2} counts  (sd {:.4} deg)", mode.name(), mean, sd, rms, max, sd * count.to_degrees());
    }
}
