//! The calibration file: TOML, degrees at this edge (a person reads it), radians inside.
//!
//! It holds what was measured (one row per grid point), both fits (spline and MLP) with their
//! residuals, which of them the daemon uses, the config it was measured on (source name and an
//! FNV-1a hash of its text), the date and the search settings. [`CalibrationFile::table`]
//! validates it and builds the [`Table`] the control thread evaluates.
//!
//! Format 2 adds, optionally, delta per approach direction (`delta_below_deg` / `delta_above_deg`
//! at each point and their spline coefficients), measured by running the job once from below
//! and once from above ([`CalibrationFile::build_directional`]). Format 1 files still load.
//!
//! Format 3 adds, optionally, `[tuning]` (issue 14): the model identification found
//! ([`crate::tuning::model::PlantModel`], every figure with its uncertainty) and the eps and
//! `[control]` gains chosen from it. A file may hold only that (`model = "tuning"`, written by
//! `tandemctl calibrate --tune-only` / `tandem-calibrate tune`): its table is the tuned eps,
//! constant over the range, with no delta feed-forward. Loading a file puts its gains in force
//! over the config's `[control]` ([`apply_tuning`]): at startup in the config itself, live
//! through the same parameter command a SIGHUP reload sends.

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use super::job::{JobParams, PointResult};
use super::mlp::{Mlp, MlpParams};
use super::spline::Spline;
use super::{Model, Table};
use crate::config::Config;
use crate::telemetry::MAX_DRIVES;

/// Format version written.
pub const FORMAT: u32 = 3;
/// Format versions read (1: no per-direction delta; 2: no tuning).
pub const FORMATS_READ: [u32; 3] = [1, 2, 3];
/// `model` of a file that holds only a tuning: the table is the tuned eps, constant.
pub const TUNING_ONLY_MODEL: &str = "tuning";

/// Largest eps magnitude a file (a table or a tuning) may give anywhere, deg: a sanity bound.
/// A drive that carries the preload of two others on a 3 deg backlash needs about 9 deg, and the
/// calibration tries up to 1.4 times the tuned eps.
pub const MAX_EPS_DEG: f64 = 15.0;
/// Largest delta feed-forward a file may give anywhere in its range, deg.
pub const MAX_DELTA_DEG: f64 = 2.0;

/// How the points were measured.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct SearchRecord {
    /// "candidates" (the paper's least-variance pick) or "golden" (golden section on the spread).
    pub method: String,
    pub repeats: usize,
    /// Approach directions, cycled over the repeats: "below" or "above".
    pub approaches: Vec<String>,
    pub approach_distance_deg: f64,
    #[serde(default)]
    pub candidates_deg: Vec<f64>,
    #[serde(default)]
    pub golden_range_deg: Vec<f64>,
    #[serde(default)]
    pub golden_evaluations: usize,
    /// Positionings done and wall time taken.
    pub positionings: u64,
    pub wall_s: f64,
    /// Measured once from each direction, with delta per direction (format 2).
    #[serde(default)]
    pub per_direction: bool,
}

/// One grid point.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PointRecord {
    pub target_deg: f64,
    /// The chosen eps magnitude.
    pub eps_deg: f64,
    /// target - mean at that eps.
    pub delta_deg: f64,
    /// Spread (standard deviation) of the settled output at that eps (with per-direction
    /// delta: pooled within each direction).
    pub sd_deg: f64,
    /// target - mean of the moves that arrived from below / from above (format 2).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub delta_below_deg: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub delta_above_deg: Option<f64>,
}

/// The spline fit.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SplineRecord {
    /// Breakpoints requested (ends included).
    pub n_knots: usize,
    /// Full clamped knot vector.
    pub knots_deg: Vec<f64>,
    pub eps_coef_deg: Vec<f64>,
    pub delta_coef_deg: Vec<f64>,
    pub residual_rms_eps_deg: f64,
    pub residual_rms_delta_deg: f64,
    pub residual_max_eps_deg: f64,
    pub residual_max_delta_deg: f64,
    /// delta per approach direction on the same knots (format 2).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub delta_below_coef_deg: Option<Vec<f64>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub delta_above_coef_deg: Option<Vec<f64>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub residual_rms_delta_below_deg: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub residual_rms_delta_above_deg: Option<f64>,
}

/// The MLP fit (input in degrees, outputs in degrees).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MlpRecord {
    pub hidden: usize,
    pub iterations: usize,
    pub learning_rate: f64,
    pub x_lo_deg: f64,
    pub x_hi_deg: f64,
    pub w1: Vec<f64>,
    pub b1: Vec<f64>,
    pub w2: Vec<f64>,
    pub b2: Vec<f64>,
    pub y_mean_deg: Vec<f64>,
    pub y_scale_deg: Vec<f64>,
    pub residual_rms_eps_deg: f64,
    pub residual_rms_delta_deg: f64,
    pub residual_max_eps_deg: f64,
    pub residual_max_delta_deg: f64,
}

/// What identification found and the tuning chose (format 3).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TuningRecord {
    /// How long the identification experiments took on the axis (its own clock), s.
    pub experiment_s: f64,
    /// Wall time of identification and tuning, s.
    pub wall_s: f64,
    /// eps per drive, in config order, deg.
    pub eps_deg: Vec<f64>,
    /// Why the tuning chose what it chose, one line each.
    #[serde(default)]
    pub notes: Vec<String>,
    /// `[control]` keys and values (the config's units) that replace the config's.
    pub control: BTreeMap<String, f64>,
    /// `[axis]` keys (the motion-profile limits one drive can follow), the same way; absent
    /// when the config's are kept.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub axis: BTreeMap<String, f64>,
    /// The identified plant.
    pub model: crate::tuning::model::PlantModel,
}

/// A calibration file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CalibrationFile {
    pub format: u32,
    /// The axis it was measured on (`axis.name`).
    pub axis: String,
    /// UTC date and time of the measurement, RFC 3339.
    pub created: String,
    /// The config it was measured on: its source and the FNV-1a 64 hash of its text.
    pub config_source: String,
    pub config_hash: String,
    pub n_drives: usize,
    /// eps per drive relative to eps(y*) (largest magnitude 1).
    pub eps_pattern: Vec<f64>,
    /// Calibrated range [min, max], deg; outside it the configured eps and no feed-forward apply.
    pub range_deg: Vec<f64>,
    /// The fit the daemon uses: "spline" or "mlp".
    pub model: String,
    pub search: SearchRecord,
    pub points: Vec<PointRecord>,
    pub spline: Option<SplineRecord>,
    pub mlp: Option<MlpRecord>,
    /// Identification and tuning (format 3).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tuning: Option<TuningRecord>,
}

/// FNV-1a, 64 bit, as 16 hex digits.
pub fn fnv1a_hex(text: &str) -> String {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in text.bytes() {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    format!("fnv1a64:{h:016x}")
}

/// `t` as RFC 3339 UTC to the second, e.g. `2026-12-14T20:42:15Z` (what `created` and the
/// service's `since` hold). A clock set before 1970 gives the epoch.
pub fn rfc3339(t: std::time::SystemTime) -> String {
    humantime::format_rfc3339_seconds(t.max(std::time::UNIX_EPOCH)).to_string()
}

/// Now as RFC 3339 UTC, see [`rfc3339`].
pub fn now_rfc3339() -> String {
    rfc3339(std::time::SystemTime::now())
}

/// Fit settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FitParams {
    /// Spline breakpoints (ends included); clamped to what the points allow.
    pub n_knots: usize,
    pub mlp: MlpParams,
    /// Which fit the file tells the daemon to use.
    pub use_mlp: bool,
}

impl Default for FitParams {
    fn default() -> Self {
        Self { n_knots: 60, mlp: MlpParams::default(), use_mlp: false }
    }
}

/// The most breakpoints `n_points` points can carry: a cubic B-spline with k breakpoints has
/// k + 2 coefficients, so `n_points - 2` breakpoints interpolate the points exactly.
pub fn max_knots(n_points: usize) -> usize {
    n_points.saturating_sub(2).max(2)
}

impl CalibrationFile {
    /// Fit both models to the job's results and describe the run.
    pub fn build(
        cfg: &Config,
        job: &JobParams,
        results: &[PointResult],
        fit: &FitParams,
        positionings: u64,
        wall_s: f64,
    ) -> Result<Self, String> {
        if results.len() < 4 {
            return Err(format!("a fit needs at least 4 grid points, got {}", results.len()));
        }
        let x: Vec<f64> = results.iter().map(|r| r.target_rad.to_degrees()).collect();
        let eps: Vec<f64> = results.iter().map(|r| r.eps_rad.to_degrees()).collect();
        let delta: Vec<f64> = results.iter().map(|r| r.delta_rad.to_degrees()).collect();
        let n_knots = fit.n_knots.clamp(2, max_knots(x.len()));
        let (se, re) = Spline::fit(&x, &eps, n_knots)?;
        let (sd, rd) = Spline::fit(&x, &delta, n_knots)?;
        let (net, rn) = Mlp::train(&x, &eps, &delta, &fit.mlp)?;
        let n = cfg.axis.drives.len();
        let mut pattern = [0.0; MAX_DRIVES];
        for (p, d) in pattern.iter_mut().zip(&cfg.axis.drives) {
            *p = d.eps_rad;
        }
        let pattern = super::normalise(pattern, n);
        let (method, candidates_deg, golden_range_deg, golden_evaluations) = match &job.eps {
            super::job::EpsSearch::Candidates(c) => {
                ("candidates", c.iter().map(|v| v.to_degrees()).collect(), Vec::new(), 0)
            }
            super::job::EpsSearch::Golden { lo_rad, hi_rad, evaluations } => {
                ("golden", Vec::new(), vec![lo_rad.to_degrees(), hi_rad.to_degrees()], *evaluations)
            }
        };
        Ok(Self {
            format: FORMAT,
            axis: cfg.axis.name.clone(),
            created: now_rfc3339(),
            config_source: cfg.source.clone(),
            config_hash: fnv1a_hex(&cfg.text),
            n_drives: n,
            eps_pattern: pattern[..n].to_vec(),
            range_deg: vec![x[0], x[x.len() - 1]],
            model: if fit.use_mlp { "mlp" } else { "spline" }.into(),
            search: SearchRecord {
                method: method.into(),
                repeats: job.repeats,
                approaches: job.approaches.iter().map(|a| a.name().to_string()).collect(),
                approach_distance_deg: job.approach_distance_rad.to_degrees(),
                candidates_deg,
                golden_range_deg,
                golden_evaluations,
                positionings,
                wall_s,
                per_direction: false,
            },
            points: results
                .iter()
                .map(|r| PointRecord {
                    target_deg: r.target_rad.to_degrees(),
                    eps_deg: r.eps_rad.to_degrees(),
                    delta_deg: r.delta_rad.to_degrees(),
                    sd_deg: r.sd_rad.to_degrees(),
                    delta_below_deg: None,
                    delta_above_deg: None,
                })
                .collect(),
            spline: Some(SplineRecord {
                n_knots,
                knots_deg: se.knots().to_vec(),
                eps_coef_deg: se.coef().to_vec(),
                delta_coef_deg: sd.coef().to_vec(),
                residual_rms_eps_deg: re.rms,
                residual_rms_delta_deg: rd.rms,
                residual_max_eps_deg: re.max_abs,
                residual_max_delta_deg: rd.max_abs,
                delta_below_coef_deg: None,
                delta_above_coef_deg: None,
                residual_rms_delta_below_deg: None,
                residual_rms_delta_above_deg: None,
            }),
            mlp: Some(MlpRecord {
                hidden: fit.mlp.hidden,
                iterations: fit.mlp.iterations,
                learning_rate: fit.mlp.learning_rate,
                x_lo_deg: net.x_lo,
                x_hi_deg: net.x_hi,
                w1: net.w1,
                b1: net.b1,
                w2: net.w2,
                b2: net.b2.to_vec(),
                y_mean_deg: net.y_mean.to_vec(),
                y_scale_deg: net.y_scale.to_vec(),
                residual_rms_eps_deg: rn.rms[0],
                residual_rms_delta_deg: rn.rms[1],
                residual_max_eps_deg: rn.max_abs[0],
                residual_max_delta_deg: rn.max_abs[1],
            }),
            tuning: None,
        })
    }

    /// A file that holds only a tuning: the table is its eps, constant over the axis' range,
    /// with no delta feed-forward (the law's integral does the rest).
    pub fn tuning_only(cfg: &Config, tuning: TuningRecord) -> Result<Self, String> {
        let n = cfg.axis.drives.len();
        if tuning.eps_deg.len() != n {
            return Err(format!("the tuning gives {} eps for {n} drives", tuning.eps_deg.len()));
        }
        let mut pattern = [0.0; MAX_DRIVES];
        for (p, e) in pattern.iter_mut().zip(&tuning.eps_deg) {
            *p = e.to_radians();
        }
        let pattern = super::normalise(pattern, n);
        let (lo, hi) = (cfg.axis.position_min_rad.to_degrees(), cfg.axis.position_max_rad.to_degrees());
        let f = Self {
            format: FORMAT,
            axis: cfg.axis.name.clone(),
            created: now_rfc3339(),
            config_source: cfg.source.clone(),
            config_hash: fnv1a_hex(&cfg.text),
            n_drives: n,
            eps_pattern: pattern[..n].to_vec(),
            range_deg: vec![lo, hi],
            model: TUNING_ONLY_MODEL.into(),
            search: SearchRecord { method: "none".into(), ..SearchRecord::default() },
            points: Vec::new(),
            spline: None,
            mlp: None,
            tuning: Some(tuning),
        };
        f.table(None)?;
        Ok(f)
    }

    /// This file with `tuning` added (a calibration measured with the tuned gains).
    pub fn with_tuning(self, tuning: Option<TuningRecord>) -> Self {
        Self { tuning, ..self }
    }

    /// Fit from two runs of the job on the same grid and eps candidates, one with every
    /// positioning from below and one from above. At each point the eps of least pooled
    /// within-direction spread is kept (what is left once delta follows the direction); delta
    /// is the mean of the two directions' and, per direction, target - that direction's mean.
    pub fn build_directional(
        cfg: &Config,
        job: &JobParams,
        from_below: &[PointResult],
        from_above: &[PointResult],
        fit: &FitParams,
        positionings: u64,
        wall_s: f64,
    ) -> Result<Self, String> {
        let (combined, per_dir) = combine_directions(from_below, from_above)?;
        let job =
            JobParams { approaches: vec![super::job::Approach::Below, super::job::Approach::Above], ..job.clone() };
        let mut f = Self::build(cfg, &job, &combined, fit, positionings, wall_s)?;
        f.search.per_direction = true;
        for (p, (b, a)) in f.points.iter_mut().zip(&per_dir) {
            p.delta_below_deg = Some(b.to_degrees());
            p.delta_above_deg = Some(a.to_degrees());
        }
        let x: Vec<f64> = f.points.iter().map(|p| p.target_deg).collect();
        let below: Vec<f64> = per_dir.iter().map(|(b, _)| b.to_degrees()).collect();
        let above: Vec<f64> = per_dir.iter().map(|(_, a)| a.to_degrees()).collect();
        if let Some(s) = f.spline.as_mut() {
            let (sb, rb) = Spline::fit(&x, &below, s.n_knots)?;
            let (sa, ra) = Spline::fit(&x, &above, s.n_knots)?;
            s.delta_below_coef_deg = Some(sb.coef().to_vec());
            s.delta_above_coef_deg = Some(sa.coef().to_vec());
            s.residual_rms_delta_below_deg = Some(rb.rms);
            s.residual_rms_delta_above_deg = Some(ra.rms);
        }
        Ok(f)
    }

    pub fn to_toml(&self) -> Result<String, String> {
        let body = toml::to_string(self).map_err(|e| format!("cannot write the calibration file: {e}"))?;
        Ok(format!("# tandem calibration file (written by tandem-calibrate); angles in degrees.\n{body}"))
    }

    pub fn from_toml(text: &str) -> Result<Self, String> {
        toml::from_str(text).map_err(|e| e.message().to_string())
    }

    /// Write to `path`.
    pub fn save(&self, path: &Path) -> Result<(), String> {
        std::fs::write(path, self.to_toml()?).map_err(|e| format!("{}: {e}", path.display()))
    }

    /// Read `path` (not yet validated against an axis).
    pub fn read(path: &Path) -> Result<Self, String> {
        let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
        Self::from_toml(&text).map_err(|e| format!("{}: {e}", path.display()))
    }

    /// Check the file against an axis: name, number of drives, range within the position limits.
    pub fn check_axis(&self, axis: &str, n_drives: usize, min_deg: f64, max_deg: f64) -> Result<(), String> {
        if self.axis != axis {
            return Err(format!("measured on axis \"{}\", not on axis \"{axis}\"", self.axis));
        }
        if self.n_drives != n_drives {
            return Err(format!("measured with {} drives, the axis has {n_drives}", self.n_drives));
        }
        if let [lo, hi] = self.range_deg[..]
            && (lo < min_deg || hi > max_deg)
        {
            return Err(format!("range [{lo}, {hi}] deg leaves the axis limits [{min_deg}, {max_deg}] deg"));
        }
        Ok(())
    }

    /// Validate and build the table, with the file's own model choice or `model` ("spline"/"mlp").
    pub fn table(&self, model: Option<&str>) -> Result<Table, String> {
        if !FORMATS_READ.contains(&self.format) {
            return Err(format!("format {} is not supported (expected one of {FORMATS_READ:?})", self.format));
        }
        if self.format < 2 && self.points.iter().any(|p| p.delta_below_deg.is_some() || p.delta_above_deg.is_some()) {
            return Err(format!("format {} has no per-direction delta, but the points give one", self.format));
        }
        if let Some(t) = &self.tuning {
            if self.format < 3 {
                return Err(format!("format {} has no [tuning], but the file gives one", self.format));
            }
            check_tuning(t, self.n_drives)?;
        }
        let n = self.n_drives;
        if !(2..=MAX_DRIVES).contains(&n) || self.eps_pattern.len() != n {
            return Err(format!(
                "n_drives {} with {} eps_pattern values: need 2..={MAX_DRIVES} drives and one value each",
                n,
                self.eps_pattern.len()
            ));
        }
        let mut pattern = [0.0; MAX_DRIVES];
        pattern[..n].copy_from_slice(&self.eps_pattern);
        if !(pattern.iter().any(|p| *p > 0.0) && pattern.iter().any(|p| *p < 0.0))
            || pattern.iter().any(|p| !p.is_finite())
        {
            return Err("eps_pattern needs finite values of both signs".into());
        }
        let [lo, hi] = self.range_deg[..] else {
            return Err(format!("range_deg needs 2 values, got {}", self.range_deg.len()));
        };
        if !(lo.is_finite() && hi.is_finite() && lo < hi) {
            return Err(format!("range_deg [{lo}, {hi}] is not an increasing pair"));
        }
        if !super::strictly_increasing(self.points.iter().map(|p| p.target_deg)) {
            return Err("points: target_deg must be strictly increasing (the grid is not monotone)".into());
        }
        for p in &self.points {
            if !(p.target_deg >= lo && p.target_deg <= hi) {
                return Err(format!("points: target {} deg is outside range_deg [{lo}, {hi}]", p.target_deg));
            }
            for d in [p.delta_below_deg, p.delta_above_deg].into_iter().flatten() {
                if !allowed(p.eps_deg, d) {
                    return Err(format!(
                        "points: at {} deg the per-direction delta {d} deg is out of range (|delta| <= {MAX_DELTA_DEG})",
                        p.target_deg
                    ));
                }
            }
            if !allowed(p.eps_deg, p.delta_deg) {
                return Err(format!(
                    "points: at {} deg eps {} / delta {} deg is out of range (0 < eps <= {MAX_EPS_DEG}, |delta| <= {MAX_DELTA_DEG})",
                    p.target_deg, p.eps_deg, p.delta_deg
                ));
            }
        }
        let which = model.unwrap_or(&self.model);
        let r = f64::to_radians;
        let mut directional = None;
        let m = match which {
            "spline" => {
                let s = self.spline.as_ref().ok_or("model is \"spline\" but the file has no [spline]")?;
                let knots: Vec<f64> = s.knots_deg.iter().map(|k| r(*k)).collect();
                let eps = Spline::from_parts(knots.clone(), s.eps_coef_deg.iter().map(|c| r(*c)).collect())
                    .map_err(|e| format!("spline (eps): {e}"))?;
                let delta = Spline::from_parts(knots, s.delta_coef_deg.iter().map(|c| r(*c)).collect())
                    .map_err(|e| format!("spline (delta): {e}"))?;
                let (a, b) = eps.range();
                if a > r(lo) + 1e-12 || b < r(hi) - 1e-12 {
                    return Err("spline knots do not cover range_deg".into());
                }
                directional = match (&s.delta_below_coef_deg, &s.delta_above_coef_deg) {
                    (None, None) => None,
                    (Some(below), Some(above)) => {
                        if self.format < 2 {
                            return Err(format!(
                                "format {} has no per-direction delta, but [spline] gives one",
                                self.format
                            ));
                        }
                        let part = |c: &[f64], what: &str| {
                            Spline::from_parts(eps.knots().to_vec(), c.iter().map(|v| r(*v)).collect())
                                .map_err(|e| format!("spline ({what}): {e}"))
                        };
                        Some(super::Directional {
                            from_below: part(below, "delta_below")?,
                            from_above: part(above, "delta_above")?,
                        })
                    }
                    _ => return Err("spline: delta_below_coef_deg and delta_above_coef_deg come together".into()),
                };
                Model::Spline { eps, delta }
            }
            "mlp" => {
                let s = self.mlp.as_ref().ok_or("model is \"mlp\" but the file has no [mlp]")?;
                let two = |v: &[f64], what: &str| -> Result<[f64; 2], String> {
                    match v {
                        [a, b] => Ok([*a, *b]),
                        _ => Err(format!("mlp.{what} needs 2 values, got {}", v.len())),
                    }
                };
                // The network works in degrees; convert its input and outputs at the edges.
                let y_mean = two(&s.y_mean_deg, "y_mean_deg")?;
                let y_scale = two(&s.y_scale_deg, "y_scale_deg")?;
                let net = Mlp {
                    x_lo: r(s.x_lo_deg),
                    x_hi: r(s.x_hi_deg),
                    w1: s.w1.clone(),
                    b1: s.b1.clone(),
                    w2: s.w2.clone(),
                    b2: two(&s.b2, "b2")?,
                    y_mean: [r(y_mean[0]), r(y_mean[1])],
                    y_scale: [r(y_scale[0]), r(y_scale[1])],
                };
                net.validate()?;
                Model::Mlp(net)
            }
            TUNING_ONLY_MODEL => {
                let t = self.tuning.as_ref().ok_or("model is \"tuning\" but the file has no [tuning]")?;
                let eps = t.eps_deg.iter().fold(0.0f64, |m, e| m.max(e.abs()));
                Model::Constant { eps_rad: r(eps), delta_rad: 0.0 }
            }
            other => return Err(format!("model \"{other}\" is not one of spline, mlp, {TUNING_ONLY_MODEL}")),
        };
        let table = Table::new(n, pattern, r(lo), r(hi), m).with_directional(directional);
        if which == TUNING_ONLY_MODEL {
            // The tuning's eps were checked above (check_tuning); nothing is fitted.
            return Ok(table);
        }
        // The fit must stay in range everywhere, not only at the points (per-direction deltas
        // too: from below is y - 1, from above y + 1).
        let steps = 2000;
        for i in 0..=steps {
            let y = r(lo + (hi - lo) * i as f64 / steps as f64);
            let (e, d) = table.eval(y).ok_or("the model gives no value")?;
            let worst = [table.delta_for(y, y - 1.0, d), table.delta_for(y, y + 1.0, d)]
                .into_iter()
                .fold(d, |w, v| if v.abs() > w.abs() || v.is_nan() { v } else { w });
            let (e, d) = (e.to_degrees(), worst.to_degrees());
            if !allowed(e, d) {
                return Err(format!(
                    "the {which} fit gives eps {e:.4} / delta {d:.4} deg at {:.3} deg (allowed: 0 < eps <= {MAX_EPS_DEG}, |delta| <= {MAX_DELTA_DEG})",
                    y.to_degrees()
                ));
            }
        }
        Ok(table)
    }
}

/// A tuning's own checks: one eps per drive, finite, of both signs and at most
/// [`MAX_EPS_DEG`]; finite gains.
fn check_tuning(t: &TuningRecord, n_drives: usize) -> Result<(), String> {
    if t.eps_deg.len() != n_drives {
        return Err(format!("tuning.eps_deg has {} values for {n_drives} drives", t.eps_deg.len()));
    }
    if t.eps_deg.iter().any(|e| !e.is_finite() || e.abs() > MAX_EPS_DEG)
        || !(t.eps_deg.iter().any(|e| *e > 0.0) && t.eps_deg.iter().any(|e| *e < 0.0))
    {
        return Err(format!(
            "tuning.eps_deg {:?} needs finite values of both signs, at most {MAX_EPS_DEG} deg",
            t.eps_deg
        ));
    }
    if let Some((k, v)) = t.control.iter().find(|(_, v)| !v.is_finite()) {
        return Err(format!("tuning.control.{k} = {v} is not a finite number"));
    }
    if let Some((k, v)) = t.axis.iter().find(|(k, v)| !v.is_finite() || k.as_str() != "accel_limit_deg_s2") {
        return Err(format!("tuning.axis.{k} = {v}: only a finite accel_limit_deg_s2 is tuned"));
    }
    Ok(())
}

/// `cfg` with a tuning in force: its `[control]` keys replace the config's and its eps replace
/// each drive's `eps_deg`. The text is edited and parsed again, so the result is checked like
/// any config (an unknown key or a value out of range is refused in one line) and a recording
/// made with it carries the gains that ran.
pub fn apply_tuning(cfg: &Config, t: &TuningRecord) -> Result<Config, String> {
    check_tuning(t, cfg.axis.drives.len())?;
    let tuned = crate::tuning::gains::Tuned {
        control: t.control.clone(),
        axis: t.axis.clone(),
        eps_deg: t.eps_deg.clone(),
        notes: Vec::new(),
    };
    crate::tuning::gains::apply(cfg, &tuned).map_err(|e| format!("the tuning does not fit the config: {e}"))
}

/// The config with the tuning of the calibration file it names in force (itself when the file
/// has none, or it names none). Checked like [`load_configured`]; the error is one line.
pub fn tuned_configured(cfg: &Config) -> Result<Config, String> {
    let Some(c) = &cfg.calibration_file else { return Ok(cfg.clone()) };
    let f = CalibrationFile::read(&c.path).map_err(|e| format!("{}: axis.calibration_file: {e}", cfg.source))?;
    match &f.tuning {
        None => Ok(cfg.clone()),
        Some(t) => apply_tuning(cfg, t)
            .map_err(|e| format!("{}: axis.calibration_file: {}: {e}", cfg.source, c.path.display())),
    }
}

/// delta from below and from above at one point, rad.
pub type DirectionalDelta = (f64, f64);

/// Pair the results of a run from below with one from above (same grid, same eps candidates):
/// per point the eps of least pooled spread sqrt((sd_b^2 + sd_a^2) / 2), ties to the smaller eps,
/// delta = target - the mean of the two means; and per point (delta from below, from above), rad.
pub fn combine_directions(
    from_below: &[PointResult],
    from_above: &[PointResult],
) -> Result<(Vec<PointResult>, Vec<DirectionalDelta>), String> {
    if from_below.len() != from_above.len() {
        return Err(format!("{} points from below but {} from above", from_below.len(), from_above.len()));
    }
    let mut combined = Vec::with_capacity(from_below.len());
    let mut per_dir = Vec::with_capacity(from_below.len());
    for (b, a) in from_below.iter().zip(from_above) {
        if b.target_rad != a.target_rad {
            return Err(format!(
                "the two directions measured different grids ({} and {} deg)",
                b.target_rad.to_degrees(),
                a.target_rad.to_degrees()
            ));
        }
        let mut best: Option<(f64, f64, f64, f64)> = None; // (pooled sd, eps, mean below, mean above)
        for tb in &b.trials {
            let Some(ta) = a.trials.iter().find(|ta| (ta.eps_rad - tb.eps_rad).abs() <= 1e-12) else { continue };
            let pooled = (0.5 * (tb.sd_rad.powi(2) + ta.sd_rad.powi(2))).sqrt();
            let better = match best {
                None => true,
                Some((s, e, _, _)) => pooled < s || (pooled == s && tb.eps_rad < e),
            };
            if better {
                best = Some((pooled, tb.eps_rad, tb.mean_rad, ta.mean_rad));
            }
        }
        let Some((sd, eps, mb, ma)) = best else {
            return Err(format!(
                "at {} deg no eps was tried from both directions: per-direction calibration needs the same eps candidates both ways (not golden section)",
                b.target_rad.to_degrees()
            ));
        };
        let t = b.target_rad;
        combined.push(PointResult {
            target_rad: t,
            eps_rad: eps,
            delta_rad: t - 0.5 * (mb + ma),
            sd_rad: sd,
            trials: Vec::new(),
        });
        per_dir.push((t - mb, t - ma));
    }
    Ok((combined, per_dir))
}

/// eps in (0, MAX_EPS_DEG] and |delta| <= MAX_DELTA_DEG (false for NaN).
fn allowed(eps_deg: f64, delta_deg: f64) -> bool {
    eps_deg > 0.0 && eps_deg <= MAX_EPS_DEG && delta_deg.abs() <= MAX_DELTA_DEG
}

/// Read `path`, validate it against the axis (name, number of drives, range within the limits
/// in degrees) and build the table. The error is one line and names the file.
pub fn load_for_axis(path: &Path, axis: &str, n_drives: usize, min_deg: f64, max_deg: f64) -> Result<Table, String> {
    let f = CalibrationFile::read(path).map_err(|e| format!("axis.calibration_file: {e}"))?;
    f.check_axis(axis, n_drives, min_deg, max_deg)
        .and_then(|()| f.table(None))
        .map_err(|e| format!("axis.calibration_file: {}: {e}", path.display()))
}

/// The table `axis.calibration_file` names, loaded at startup (the config only carries the
/// path): `None` when the config names none. The error is one line, `<config>: axis.calibration_file: ...`,
/// as a refused config is.
pub fn load_configured(cfg: &Config) -> Result<Option<Table>, String> {
    let Some(c) = &cfg.calibration_file else { return Ok(None) };
    load_for_axis(&c.path, &cfg.axis.name, cfg.axis.drives.len(), c.position_min_deg, c.position_max_deg)
        .map(Some)
        .map_err(|e| format!("{}: {e}", cfg.source))
}

/// Load a calibration file for a config already built (the API's "load a new table"). On an
/// error the caller keeps the table in force.
pub fn load_for_config(path: &Path, cfg: &Config, model: Option<&str>) -> Result<Table, String> {
    let f = CalibrationFile::read(path)?;
    let a = &cfg.axis;
    f.check_axis(&a.name, a.drives.len(), a.position_min_rad.to_degrees(), a.position_max_rad.to_degrees())
        .and_then(|()| f.table(model))
        .map_err(|e| format!("{}: {e}", path.display()))
}

#[cfg(test)]
mod tests {
    use std::time::{Duration, UNIX_EPOCH};

    use super::rfc3339;

    #[test]
    fn rfc3339_is_utc_to_the_second() {
        // The format the hand-written converter gave, kept by humantime.
        assert_eq!(rfc3339(UNIX_EPOCH), "1970-01-01T00:00:00Z");
        assert_eq!(rfc3339(UNIX_EPOCH + Duration::from_millis(1_797_280_935_900)), "2026-12-14T20:42:15Z");
        assert_eq!(rfc3339(UNIX_EPOCH + Duration::from_secs(951_782_400)), "2000-02-29T00:00:00Z");
        assert_eq!(rfc3339(UNIX_EPOCH - Duration::from_secs(5)), "1970-01-01T00:00:00Z");
        let now = super::now_rfc3339();
        assert_eq!((now.len(), &now[4..5], &now[10..11], &now[19..]), (20, "-", "T", "Z"), "{now}");
    }
}
