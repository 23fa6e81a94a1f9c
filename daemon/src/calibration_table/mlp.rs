//! The paper's comparison (section 6): a 3-layer perceptron (1 input, one tanh hidden layer,
//! 2 linear outputs: eps and delta) trained by plain batch back-propagation with momentum.
//! Inputs and outputs are normalised; evaluation is allocation-free.

use super::Rng;

/// Training settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MlpParams {
    pub hidden: usize,
    /// Back-propagation iterations (full batch). The paper: "almost finished after 35000".
    pub iterations: usize,
    pub learning_rate: f64,
    pub momentum: f64,
    pub seed: u64,
}

impl Default for MlpParams {
    fn default() -> Self {
        Self { hidden: 12, iterations: 35_000, learning_rate: 0.05, momentum: 0.9, seed: 1 }
    }
}

/// A trained network.
#[derive(Debug, Clone, PartialEq)]
pub struct Mlp {
    /// Input range mapped to [-1, 1].
    pub x_lo: f64,
    pub x_hi: f64,
    /// Hidden layer: weight and bias per unit.
    pub w1: Vec<f64>,
    pub b1: Vec<f64>,
    /// Output layer: `w2[k * hidden + j]` from hidden unit j to output k.
    pub w2: Vec<f64>,
    pub b2: [f64; 2],
    /// Output de-normalisation: y_k = mean_k + scale_k * o_k.
    pub y_mean: [f64; 2],
    pub y_scale: [f64; 2],
}

/// Training error, in output units.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MlpResiduals {
    pub rms: [f64; 2],
    pub max_abs: [f64; 2],
}

impl Mlp {
    /// Check the shapes and values (as loaded from a file).
    pub fn validate(&self) -> Result<(), String> {
        let h = self.w1.len();
        if h == 0 || self.b1.len() != h || self.w2.len() != 2 * h {
            return Err(format!(
                "mlp: hidden layer sizes disagree (w1 {}, b1 {}, w2 {} = 2 x hidden expected)",
                self.w1.len(),
                self.b1.len(),
                self.w2.len()
            ));
        }
        let all =
            self.w1.iter().chain(&self.b1).chain(&self.w2).chain(&self.b2).chain(&self.y_mean).chain(&self.y_scale);
        if all.copied().chain([self.x_lo, self.x_hi]).any(|v| !v.is_finite()) {
            return Err("mlp: weights and scales must be finite".into());
        }
        if !super::strictly_increasing([self.x_lo, self.x_hi]) {
            return Err("mlp: x_lo must be below x_hi".into());
        }
        Ok(())
    }

    fn input(&self, x: f64) -> f64 {
        2.0 * (x - self.x_lo) / (self.x_hi - self.x_lo) - 1.0
    }

    /// Normalised outputs at normalised input `u`.
    fn forward(&self, u: f64) -> [f64; 2] {
        let h = self.w1.len();
        let mut o = self.b2;
        for j in 0..h {
            let a = (self.w1[j] * u + self.b1[j]).tanh();
            o[0] += self.w2[j] * a;
            o[1] += self.w2[h + j] * a;
        }
        o
    }

    /// (eps, delta) at `x`. No allocation.
    pub fn eval(&self, x: f64) -> (f64, f64) {
        let o = self.forward(self.input(x));
        (self.y_mean[0] + self.y_scale[0] * o[0], self.y_mean[1] + self.y_scale[1] * o[1])
    }

    /// Train on samples `(x, eps, delta)`.
    pub fn train(x: &[f64], eps: &[f64], delta: &[f64], p: &MlpParams) -> Result<(Self, MlpResiduals), String> {
        let m = x.len();
        if m < 2 || eps.len() != m || delta.len() != m {
            return Err("mlp: need at least 2 samples of x, eps and delta of equal length".into());
        }
        if p.hidden == 0 || p.iterations == 0 {
            return Err("mlp: hidden units and iterations must be positive".into());
        }
        let x_lo = x.iter().copied().fold(f64::INFINITY, f64::min);
        let x_hi = x.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        if !super::strictly_increasing([x_lo, x_hi]) {
            return Err("mlp: samples must span a non-empty range".into());
        }
        let ys = [eps, delta];
        let mut y_mean = [0.0; 2];
        let mut y_scale = [1.0; 2];
        for k in 0..2 {
            let mean = ys[k].iter().sum::<f64>() / m as f64;
            let sd = (ys[k].iter().map(|v| (v - mean).powi(2)).sum::<f64>() / m as f64).sqrt();
            y_mean[k] = mean;
            y_scale[k] = if sd > 1e-15 { sd } else { 1.0 };
        }
        let h = p.hidden;
        let mut rng = Rng::new(p.seed);
        let mut uni = |s: f64| s * (2.0 * rng.next_f64() - 1.0);
        // Hidden units spread over the input range: slopes around 2, centres uniform.
        let mut w1 = Vec::with_capacity(h);
        for _ in 0..h {
            let w = 1.0 + uni(2.0).abs();
            w1.push(if uni(1.0) < 0.0 { -w } else { w });
        }
        let b1: Vec<f64> = w1.iter().map(|w| -w * uni(1.0)).collect();
        let w2: Vec<f64> = (0..2 * h).map(|_| uni(1.0 / (h as f64).sqrt())).collect();
        let mut net = Self { x_lo, x_hi, w1, b1, w2, b2: [0.0; 2], y_mean, y_scale };
        let u: Vec<f64> = x.iter().map(|v| net.input(*v)).collect();
        let t: Vec<[f64; 2]> =
            (0..m).map(|i| [(eps[i] - y_mean[0]) / y_scale[0], (delta[i] - y_mean[1]) / y_scale[1]]).collect();
        let n_par = 4 * h + 2;
        let mut vel = vec![0.0; n_par];
        let mut grad = vec![0.0; n_par];
        let mut act = vec![0.0; h];
        for _ in 0..p.iterations {
            grad.iter_mut().for_each(|g| *g = 0.0);
            for i in 0..m {
                let mut o = net.b2;
                for (j, a) in act.iter_mut().enumerate() {
                    *a = (net.w1[j] * u[i] + net.b1[j]).tanh();
                    o[0] += net.w2[j] * *a;
                    o[1] += net.w2[h + j] * *a;
                }
                let e = [o[0] - t[i][0], o[1] - t[i][1]];
                for j in 0..h {
                    // Output layer.
                    grad[2 * h + j] += e[0] * act[j];
                    grad[3 * h + j] += e[1] * act[j];
                    // Back through tanh.
                    let back = (e[0] * net.w2[j] + e[1] * net.w2[h + j]) * (1.0 - act[j] * act[j]);
                    grad[j] += back * u[i];
                    grad[h + j] += back;
                }
                grad[4 * h] += e[0];
                grad[4 * h + 1] += e[1];
            }
            let scale = p.learning_rate / m as f64;
            for (v, g) in vel.iter_mut().zip(&grad) {
                *v = p.momentum * *v - scale * g;
            }
            for j in 0..h {
                net.w1[j] += vel[j];
                net.b1[j] += vel[h + j];
                net.w2[j] += vel[2 * h + j];
                net.w2[h + j] += vel[3 * h + j];
            }
            net.b2[0] += vel[4 * h];
            net.b2[1] += vel[4 * h + 1];
        }
        let mut sq = [0.0; 2];
        let mut max_abs = [0.0f64; 2];
        for i in 0..m {
            let (e, d) = net.eval(x[i]);
            let r = [e - eps[i], d - delta[i]];
            for k in 0..2 {
                sq[k] += r[k] * r[k];
                max_abs[k] = max_abs[k].max(r[k].abs());
            }
        }
        if net.w1.iter().chain(&net.w2).any(|v| !v.is_finite()) {
            return Err("mlp: training diverged (lower the learning rate)".into());
        }
        Ok((net, MlpResiduals { rms: [(sq[0] / m as f64).sqrt(), (sq[1] / m as f64).sqrt()], max_abs }))
    }
}
