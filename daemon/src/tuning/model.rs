//! What identification found out about an axis: the plant model the tuning works from.
//!
//! Everything is output-referred and SI, like the law's parameters. Every figure is an
//! [`Estimate`]: a value and its standard uncertainty (1 sd, from the scatter of the repeated
//! experiments that gave it), so a tuning can stay on the safe side of what is not known well
//! and a person can see how far to trust the file. Identification fills it from experiments on
//! the bus only (torques commanded, encoder readings), never from an emulator's parameters.

use serde::{Deserialize, Serialize};

/// One identified figure and its standard uncertainty (1 sd).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Estimate {
    pub value: f64,
    pub sd: f64,
}

impl Estimate {
    pub fn new(value: f64, sd: f64) -> Self {
        Self { value, sd }
    }

    /// Mean and sample standard deviation of the mean of `xs` (sd 0 for one sample, NaN for none).
    pub fn of_samples(xs: &[f64]) -> Self {
        let n = xs.len();
        if n == 0 {
            return Self::new(f64::NAN, f64::NAN);
        }
        let mean = xs.iter().sum::<f64>() / n as f64;
        if n == 1 {
            return Self::new(mean, 0.0);
        }
        let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n as f64 - 1.0);
        Self::new(mean, (var / n as f64).sqrt())
    }

    /// The value moved `k` uncertainties up (a cautious upper bound).
    pub fn upper(&self, k: f64) -> f64 {
        self.value + k * self.sd
    }

    /// The value moved `k` uncertainties down (a cautious lower bound).
    pub fn lower(&self, k: f64) -> f64 {
        self.value - k * self.sd
    }
}

/// Friction of one body by direction of motion: `pos` for positive velocity (and breakaway
/// toward positive), `neg` for negative, both as positive magnitudes.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Friction {
    /// Coulomb (kinetic) friction, Nm.
    pub coulomb_pos_nm: Estimate,
    pub coulomb_neg_nm: Estimate,
    /// Breakaway (static) friction, Nm; at least the Coulomb level.
    pub stiction_pos_nm: Estimate,
    pub stiction_neg_nm: Estimate,
    /// Viscous friction, Nm per rad/s.
    pub viscous_nms_per_rad: Estimate,
}

/// One actuator (a drive with its gear) and its mesh with the output, output-referred.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActuatorModel {
    pub inertia_kgm2: Estimate,
    pub friction: Friction,
    /// Total gap of its mesh.
    pub backlash_rad: Estimate,
    /// Stiffness of the mesh in contact.
    pub mesh_stiffness_nm_per_rad: Estimate,
    /// Width of its encoder's dead zone (the reading holds until the shaft moves this far back).
    pub encoder_dead_zone_rad: Estimate,
}

/// The output gear.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OutputModel {
    pub inertia_kgm2: Estimate,
    pub friction: Friction,
    /// Gravity torque at output angle 0, acting as `-gravity_nm * cos(angle)` (0 on a
    /// horizontal axis); the sign says which way it pulls.
    pub gravity_nm: Estimate,
}

/// The identified axis: one [`ActuatorModel`] per configured drive, in config order, and the
/// output.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlantModel {
    pub actuators: Vec<ActuatorModel>,
    pub output: OutputModel,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn estimate_of_samples_is_the_mean_and_its_standard_error() {
        let e = Estimate::of_samples(&[1.0, 2.0, 3.0, 4.0]);
        assert_eq!(e.value, 2.5);
        // sample sd sqrt(5/3), over sqrt(4)
        assert!((e.sd - (5.0f64 / 3.0).sqrt() / 2.0).abs() < 1e-12);
        assert_eq!(Estimate::of_samples(&[7.0]), Estimate::new(7.0, 0.0));
        assert!(Estimate::of_samples(&[]).value.is_nan());
    }

    #[test]
    fn a_model_goes_through_toml_unchanged() {
        let mut m = PlantModel::default();
        m.actuators.push(ActuatorModel { backlash_rad: Estimate::new(0.0175, 0.0002), ..Default::default() });
        m.output.gravity_nm = Estimate::new(1.5, 0.05);
        let text = toml::to_string(&m).unwrap();
        let back: PlantModel = toml::from_str(&text).unwrap();
        assert_eq!(back, m);
    }
}
