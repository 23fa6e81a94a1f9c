//! The calibration table: eps(y*) and a delta feed-forward delta(y*) per target, as the control
//! thread evaluates them ([`Table::offsets`], no allocation), and the two fits of the paper that
//! represent them ([`spline`]: least-squares cubic spline, [`mlp`]: 3-layer perceptron).
//!
//! It sits below the runner, which holds the table in force: it depends only on the control
//! law's types, never on the runner, the config or the calibration job ([`crate::calibration`]
//! measures, stores and serves tables).
//!
//! A table stores one eps magnitude per target; drive `i` gets `eps(y*) * pattern[i]`, where the
//! pattern is the configured `eps_deg` of each drive divided by the largest of them, so a table
//! works unchanged for 2 or 3 drives. It may also hold delta per approach direction
//! ([`Directional`]); [`Table::offsets`] takes the position the move starts from for that.

use crate::control::MAX_DRIVES;

pub mod mlp;
pub mod spline;

/// Offsets for one target.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Offsets {
    /// Preload offset per drive, rad.
    pub eps_rad: [f64; MAX_DRIVES],
    /// Delta feed-forward, rad.
    pub delta_rad: f64,
}

/// How a table computes eps and delta from the target.
#[derive(Debug, Clone, PartialEq, Default)]
pub enum Model {
    /// No offsets anywhere (the default table).
    #[default]
    Empty,
    /// The same eps magnitude and delta at every target (used by the calibration job to try
    /// one eps candidate).
    Constant { eps_rad: f64, delta_rad: f64 },
    /// Least-squares cubic splines of eps and delta.
    Spline { eps: spline::Spline, delta: spline::Spline },
    /// A 3-layer perceptron with two outputs (eps, delta).
    Mlp(mlp::Mlp),
}

/// delta(y*) per approach direction.
#[derive(Debug, Clone, PartialEq)]
pub struct Directional {
    /// For moves that arrive from below (target above the start).
    pub from_below: spline::Spline,
    /// For moves that arrive from above (target below the start).
    pub from_above: spline::Spline,
}

/// A calibration table, as loaded from a calibration file.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Table {
    n_drives: usize,
    /// Sign and relative size of eps per drive (largest magnitude 1).
    pattern: [f64; MAX_DRIVES],
    min_rad: f64,
    max_rad: f64,
    model: Model,
    /// delta per approach direction, used instead of the model's delta when the move has one.
    directional: Option<Directional>,
}

impl Table {
    /// A table from its parts. `pattern` is normalised so its largest magnitude is 1.
    pub fn new(n_drives: usize, pattern: [f64; MAX_DRIVES], min_rad: f64, max_rad: f64, model: Model) -> Self {
        Self {
            n_drives: n_drives.min(MAX_DRIVES),
            pattern: normalise(pattern, n_drives),
            min_rad,
            max_rad,
            model,
            directional: None,
        }
    }

    /// This table with delta per approach direction.
    pub fn with_directional(self, directional: Option<Directional>) -> Self {
        Self { directional, ..self }
    }

    pub fn directional(&self) -> Option<&Directional> {
        self.directional.as_ref()
    }

    /// The same offsets at every target.
    pub fn constant(n_drives: usize, pattern: [f64; MAX_DRIVES], eps_rad: f64, delta_rad: f64) -> Self {
        Self::new(n_drives, pattern, f64::NEG_INFINITY, f64::INFINITY, Model::Constant { eps_rad, delta_rad })
    }

    pub fn model(&self) -> &Model {
        &self.model
    }

    pub fn n_drives(&self) -> usize {
        self.n_drives
    }

    pub fn pattern(&self) -> &[f64; MAX_DRIVES] {
        &self.pattern
    }

    /// The calibrated range, rad.
    pub fn range_rad(&self) -> (f64, f64) {
        (self.min_rad, self.max_rad)
    }

    /// eps magnitude and delta at `target_rad`, without the range check.
    pub fn eval(&self, target_rad: f64) -> Option<(f64, f64)> {
        match &self.model {
            Model::Empty => None,
            Model::Constant { eps_rad, delta_rad } => Some((*eps_rad, *delta_rad)),
            Model::Spline { eps, delta } => Some((eps.eval(target_rad), delta.eval(target_rad))),
            Model::Mlp(m) => Some(m.eval(target_rad)),
        }
    }

    /// delta at `target_rad` for a move that starts at `from_rad`: the directional delta when
    /// the table has one and the move has a direction, else the model's.
    pub fn delta_for(&self, target_rad: f64, from_rad: f64, model_delta: f64) -> f64 {
        match &self.directional {
            Some(d) if target_rad > from_rad => d.from_below.eval(target_rad),
            Some(d) if target_rad < from_rad => d.from_above.eval(target_rad),
            _ => model_delta,
        }
    }

    /// The offsets for a move to `target_rad` that starts at `from_rad` (the output position
    /// when the move is accepted; it gives the approach direction), or None outside the
    /// calibrated range. Must not allocate: it runs on the control thread (the spline
    /// evaluation is a binary search and a fixed-size de Boor recursion, the MLP a loop over
    /// its weights).
    pub fn offsets(&self, target_rad: f64, from_rad: f64) -> Option<Offsets> {
        if !(target_rad >= self.min_rad && target_rad <= self.max_rad) {
            return None;
        }
        let (eps, delta) = self.eval(target_rad)?;
        let delta = self.delta_for(target_rad, from_rad, delta);
        if !(eps.is_finite() && delta.is_finite()) {
            return None;
        }
        let mut o = Offsets { eps_rad: [0.0; MAX_DRIVES], delta_rad: delta };
        for (e, p) in o.eps_rad.iter_mut().zip(&self.pattern).take(self.n_drives) {
            *e = eps * p;
        }
        Some(o)
    }
}

/// Scale a per-drive eps pattern so its largest magnitude is 1 (unchanged if all zero).
pub fn normalise(mut pattern: [f64; MAX_DRIVES], n_drives: usize) -> [f64; MAX_DRIVES] {
    let n = n_drives.min(MAX_DRIVES);
    for p in pattern.iter_mut().skip(n) {
        *p = 0.0;
    }
    let m = pattern.iter().fold(0.0f64, |m, p| m.max(p.abs()));
    if m > 0.0 && m.is_finite() {
        for p in pattern.iter_mut() {
            *p /= m;
        }
    }
    pattern
}

/// Each value above the one before (false if any is NaN).
pub fn strictly_increasing(v: impl IntoIterator<Item = f64>) -> bool {
    let mut last: Option<f64> = None;
    for x in v {
        if x.is_nan() || last.is_some_and(|l| x.partial_cmp(&l) != Some(std::cmp::Ordering::Greater)) {
            return false;
        }
        last = Some(x);
    }
    true
}

/// The seeded generator for the MLP's initial weights and the benches.
pub use tandem_drivers::rng::SplitMix64 as Rng;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn constant_table_applies_pattern() {
        let mut p = [0.0; MAX_DRIVES];
        p[0] = 2.0;
        p[1] = -2.0;
        let t = Table::constant(2, p, 0.01, 0.002);
        let o = t.offsets(0.3, 0.0).unwrap_or_default();
        assert_eq!(o.eps_rad[0], 0.01);
        assert_eq!(o.eps_rad[1], -0.01);
        assert_eq!(o.delta_rad, 0.002);
        assert_eq!(Table::default().offsets(0.0, 0.1), None);
    }

    #[test]
    fn directional_delta_follows_the_approach() {
        let flat = |v: f64| spline::Spline::from_parts(vec![0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 1.0], vec![v; 4]);
        let (Ok(mean), Ok(below), Ok(above), Ok(eps)) = (flat(0.0), flat(-0.001), flat(0.001), flat(0.01)) else {
            panic!("splines");
        };
        let t = Table::new(2, [1.0, -1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0], 0.0, 1.0, Model::Spline { eps, delta: mean })
            .with_directional(Some(Directional { from_below: below, from_above: above }));
        let d = |from: f64| t.offsets(0.5, from).map(|o| o.delta_rad);
        assert_eq!(d(0.4), Some(-0.001), "from below");
        assert_eq!(d(0.6), Some(0.001), "from above");
        assert_eq!(d(0.5), Some(0.0), "no direction: the mean");
    }
}
