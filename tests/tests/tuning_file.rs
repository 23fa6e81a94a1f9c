//! The tuning in a calibration file (issue 14, format 3): what identification found and the
//! gains and eps chosen from it travel in the file, a file may hold only that, and loading it puts
//! the gains in force: at startup in the config itself, live through the calibration service as
//! the same parameter command a SIGHUP reload sends.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::collections::BTreeMap;

use tandem_daemon::calibration::file::{
    CalibrationFile, TUNING_ONLY_MODEL, TuningRecord, apply_tuning, load_for_config, tuned_configured,
};
use tandem_daemon::calibration::service;
use tandem_daemon::config::Config;
use tandem_daemon::tuning::model::{Estimate, PlantModel};

fn tuning(eps_deg: &[f64], control: &[(&str, f64)]) -> TuningRecord {
    let mut model = PlantModel::default();
    model.output.gravity_nm = Estimate::new(0.0, 0.01);
    TuningRecord {
        experiment_s: 12.5,
        wall_s: 0.8,
        eps_deg: eps_deg.to_vec(),
        notes: vec!["a note".into()],
        control: control.iter().map(|(k, v)| (k.to_string(), *v)).collect::<BTreeMap<_, _>>(),
        axis: BTreeMap::new(),
        model,
    }
}

fn temp(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("tandem-tuning-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

#[test]
fn a_tuning_only_file_round_trips_and_its_table_is_the_tuned_eps() {
    let cfg = Config::embedded().unwrap();
    let t = tuning(&[1.25, -1.25], &[("kp_nm_per_rad", 210.0), ("alpha_per_s", 40.0)]);
    let f = CalibrationFile::tuning_only(&cfg, t.clone()).unwrap();
    assert_eq!((f.format, f.model.as_str()), (3, TUNING_ONLY_MODEL));
    let dir = temp("roundtrip");
    let path = dir.join("tuned.toml");
    f.save(&path).unwrap();
    let back = CalibrationFile::read(&path).unwrap();
    assert_eq!(back, f);
    assert_eq!(back.tuning.as_ref(), Some(&t));
    let table = load_for_config(&path, &cfg, None).unwrap();
    for y in [0.0f64, 10.0, 47.3, 90.0] {
        let (eps, delta) = table.eval(y.to_radians()).unwrap();
        assert!((eps.to_degrees() - 1.25).abs() < 1e-12 && delta == 0.0, "at {y} deg: {eps} {delta}");
    }
}

#[test]
fn apply_tuning_replaces_the_gains_and_eps_and_refuses_what_does_not_fit() {
    let cfg = Config::embedded().unwrap();
    let tuned = apply_tuning(&cfg, &tuning(&[0.8, -0.9], &[("kp_nm_per_rad", 210.0), ("delta_kp", 6.5)])).unwrap();
    assert_eq!(tuned.control.kp_nm_per_rad, 210.0);
    assert_eq!(tuned.control.delta_kp, 6.5);
    assert_eq!(tuned.control.kd_nms_per_rad, cfg.control.kd_nms_per_rad, "keys the tuning leaves stay");
    let eps: Vec<f64> = tuned.axis.drives.iter().map(|d| d.eps_rad.to_degrees()).collect();
    assert!((eps[0] - 0.8).abs() < 1e-12 && (eps[1] + 0.9).abs() < 1e-12, "{eps:?}");
    assert_eq!(tuned.axis.name, cfg.axis.name);

    let e = apply_tuning(&cfg, &tuning(&[1.0, -1.0], &[("kp_typo", 1.0)])).unwrap_err();
    assert!(e.contains("kp_typo") && !e.trim_end().contains('\n'), "an unknown key, in one line: {e}");
    let e = apply_tuning(&cfg, &tuning(&[1.0, -1.0, -1.0], &[])).unwrap_err();
    assert!(e.contains("3 values for 2 drives"), "{e}");
    let e = apply_tuning(&cfg, &tuning(&[1.0, 1.0], &[])).unwrap_err();
    assert!(e.contains("both signs"), "{e}");
    let e = apply_tuning(&cfg, &tuning(&[1.0, -1.0], &[("alpha_per_s", f64::NAN)])).unwrap_err();
    assert!(e.contains("alpha_per_s") && e.contains("finite"), "{e}");
}

#[test]
fn a_format_2_file_with_a_tuning_is_refused() {
    let cfg = Config::embedded().unwrap();
    let mut f = CalibrationFile::tuning_only(&cfg, tuning(&[1.0, -1.0], &[])).unwrap();
    f.format = 2;
    let e = f.table(None).unwrap_err();
    assert!(e.contains("format 2 has no [tuning]"), "{e}");
}

/// The config names a tuned file: the runner starts with the tuned gains and eps, and the config
/// it records (its text) is the tuned one.
#[test]
fn a_configured_tuning_is_in_force_from_the_start() {
    let cfg = Config::embedded().unwrap();
    let dir = temp("startup");
    let path = dir.join("tuned.toml");
    CalibrationFile::tuning_only(&cfg, tuning(&[1.1, -1.1], &[("kd_nms_per_rad", 1.9)])).unwrap().save(&path).unwrap();
    let text =
        format!("{}\n", cfg.text).replace("[axis]\n", &format!("[axis]\ncalibration_file = \"{}\"\n", path.display()));
    let named = Config::from_toml("named", &text).unwrap();
    let tuned = tuned_configured(&named).unwrap();
    assert_eq!(tuned.control.kd_nms_per_rad, 1.9);
    assert!(tuned.text.contains("kd_nms_per_rad = 1.9"), "{}", tuned.text);
    let r = tandem_tests::stepped_runner(&named, 1);
    assert_eq!(r.controller().params().kd_nms_per_rad, 1.9);
    assert!((r.controller().params().eps_rad[0].to_degrees() - 1.1).abs() < 1e-12);
    // Without a tuning the config is itself.
    assert_eq!(tuned_configured(&cfg).unwrap().text, cfg.text);
}

/// `calibration_load` of a tuned file while the axis runs: the control thread installs its
/// table and takes its gains as a parameter command (recorded, so a replay does the same).
#[test]
fn loading_a_tuned_file_puts_its_gains_in_force_live() {
    let cfg = Config::embedded().unwrap();
    let dir = temp("live");
    let path = dir.join("tuned.toml");
    CalibrationFile::tuning_only(&cfg, tuning(&[1.0, -1.0], &[("alpha_per_s", 33.0), ("delta_kp", 5.5)]))
        .unwrap()
        .save(&path)
        .unwrap();
    let mut r = tandem_tests::stepped_runner(&cfg, 1);
    let (svc, mut control, _worker) = service::start(&cfg, None).unwrap();
    assert_eq!(r.controller().params().alpha_per_s, cfg.control.alpha_per_s);
    svc.load(&path, None).unwrap();
    for _ in 0..10 {
        control.before_cycle(&mut r);
        r.run_cycle();
    }
    assert_eq!(r.controller().params().alpha_per_s, 33.0);
    assert_eq!(r.controller().params().delta_kp, 5.5);
    assert!(r.calibration().is_some(), "its table is in force");
}
