//! Least-squares cubic splines (paper section 6): a clamped cubic B-spline on evenly spaced
//! knots, fitted by the normal equations (Cholesky, nalgebra) with a tiny ridge, or an SVD
//! when the normal matrix is singular. Evaluation is allocation-free.

use nalgebra::{DMatrix, DVector};

const DEGREE: usize = 3;

/// A cubic B-spline: clamped knot vector and coefficients.
#[derive(Debug, Clone, PartialEq)]
pub struct Spline {
    /// Full knot vector: the first and last knot repeated 4 times.
    knots: Vec<f64>,
    coef: Vec<f64>,
}

/// What a fit left over.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Residuals {
    pub rms: f64,
    pub max_abs: f64,
}

impl Spline {
    /// A spline from a full clamped knot vector and its coefficients (as stored in a file).
    pub fn from_parts(knots: Vec<f64>, coef: Vec<f64>) -> Result<Self, String> {
        if knots.len() < 2 * (DEGREE + 1) {
            return Err(format!("a cubic spline needs at least 8 knots, got {}", knots.len()));
        }
        if coef.len() + DEGREE + 1 != knots.len() {
            return Err(format!("{} knots need {} coefficients, got {}", knots.len(), knots.len() - 4, coef.len()));
        }
        if knots.iter().chain(&coef).any(|v| !v.is_finite()) {
            return Err("spline knots and coefficients must be finite".into());
        }
        if knots.windows(2).any(|w| w[1] < w[0]) {
            return Err("spline knots must be non-decreasing".into());
        }
        let (a, b) = (knots[0], knots[knots.len() - 1]);
        if a >= b
            || knots[..=DEGREE].iter().any(|k| *k != a)
            || knots[knots.len() - DEGREE - 1..].iter().any(|k| *k != b)
        {
            return Err("spline knots must be clamped (first and last repeated 4 times) over a non-empty range".into());
        }
        if knots[DEGREE..knots.len() - DEGREE].windows(2).any(|w| w[1] <= w[0]) {
            return Err("spline interior knots must be strictly increasing".into());
        }
        Ok(Self { knots, coef })
    }

    /// Clamped knot vector with `n_knots` evenly spaced breakpoints over [lo, hi] (ends included).
    pub fn uniform_knots(lo: f64, hi: f64, n_knots: usize) -> Vec<f64> {
        let n = n_knots.max(2);
        let mut k = vec![lo; DEGREE];
        for i in 0..n {
            k.push(if i + 1 == n { hi } else { lo + (hi - lo) * i as f64 / (n - 1) as f64 });
        }
        k.extend(std::iter::repeat_n(hi, DEGREE));
        k
    }

    /// Least-squares fit of `y(x)` with `n_knots` breakpoints over [min x, max x].
    pub fn fit(x: &[f64], y: &[f64], n_knots: usize) -> Result<(Self, Residuals), String> {
        if x.len() != y.len() || x.is_empty() {
            return Err("spline fit: x and y must have the same, non-zero length".into());
        }
        let lo = x.iter().copied().fold(f64::INFINITY, f64::min);
        let hi = x.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        if !super::strictly_increasing([lo, hi]) {
            return Err("spline fit: the points must span a non-empty range".into());
        }
        let knots = Self::uniform_knots(lo, hi, n_knots);
        let nb = knots.len() - DEGREE - 1;
        if x.len() < nb {
            return Err(format!(
                "spline fit: {} knots need at least {nb} points, got {} (use fewer knots)",
                n_knots,
                x.len()
            ));
        }
        let mut a = DMatrix::<f64>::zeros(x.len(), nb);
        for (r, &xi) in x.iter().enumerate() {
            let (span, n) = basis(&knots, xi);
            for (j, v) in n.iter().enumerate() {
                a[(r, span - DEGREE + j)] = *v;
            }
        }
        let b = DVector::from_column_slice(y);
        let at = a.transpose();
        let mut normal = &at * &a;
        let ridge = 1e-12 * normal.trace() / nb as f64;
        for i in 0..nb {
            normal[(i, i)] += ridge;
        }
        let rhs = &at * &b;
        let c = match normal.clone().cholesky() {
            Some(ch) => ch.solve(&rhs),
            None => normal.svd(true, true).solve(&rhs, 1e-14).map_err(|e| format!("spline fit: {e}"))?,
        };
        let s = Self { knots, coef: c.iter().copied().collect() };
        let mut sq = 0.0;
        let mut max_abs = 0.0f64;
        for (&xi, &yi) in x.iter().zip(y) {
            let e = s.eval(xi) - yi;
            sq += e * e;
            max_abs = max_abs.max(e.abs());
        }
        Ok((s, Residuals { rms: (sq / x.len() as f64).sqrt(), max_abs }))
    }

    pub fn knots(&self) -> &[f64] {
        &self.knots
    }

    pub fn coef(&self) -> &[f64] {
        &self.coef
    }

    /// The range the spline is defined on.
    pub fn range(&self) -> (f64, f64) {
        (self.knots[0], self.knots[self.knots.len() - 1])
    }

    /// Value at `x` (clamped to the range). No allocation.
    pub fn eval(&self, x: f64) -> f64 {
        let (span, n) = basis(&self.knots, x);
        let mut v = 0.0;
        for (j, nj) in n.iter().enumerate() {
            v += self.coef[span - DEGREE + j] * nj;
        }
        v
    }
}

/// The knot span of `x` and the 4 non-zero cubic basis functions there (Cox-de Boor,
/// "The NURBS Book" A2.2). `x` is clamped to the knot range.
fn basis(knots: &[f64], x: f64) -> (usize, [f64; DEGREE + 1]) {
    let nb = knots.len() - DEGREE - 1;
    let (a, b) = (knots[DEGREE], knots[nb]);
    let x = if x.is_nan() { a } else { x.clamp(a, b) };
    // Largest span i in DEGREE..nb with knots[i] <= x.
    let i = (knots.partition_point(|k| *k <= x).saturating_sub(1)).clamp(DEGREE, nb - 1);
    let mut n = [0.0; DEGREE + 1];
    let mut left = [0.0; DEGREE + 1];
    let mut right = [0.0; DEGREE + 1];
    n[0] = 1.0;
    for j in 1..=DEGREE {
        left[j] = x - knots[i + 1 - j];
        right[j] = knots[i + j] - x;
        let mut saved = 0.0;
        for r in 0..j {
            let den = right[r + 1] + left[j - r];
            let temp = if den != 0.0 { n[r] / den } else { 0.0 };
            n[r] = saved + right[r + 1] * temp;
            saved = left[j - r] * temp;
        }
        n[j] = saved;
    }
    (i, n)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn basis_is_a_partition_of_unity() {
        let k = Spline::uniform_knots(0.0, 1.0, 5);
        for i in 0..=100 {
            let (_, n) = basis(&k, i as f64 / 100.0);
            assert!((n.iter().sum::<f64>() - 1.0).abs() < 1e-12);
        }
    }
}
