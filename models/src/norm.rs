//! Per-dimension normalisation statistics (z-score), stored beside a policy so execution maps
//! model outputs back to robot units exactly as training mapped them in.

use serde::{Deserialize, Serialize};

/// Mean and standard deviation per dimension.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Normalizer {
    pub mean: Vec<f64>,
    pub std: Vec<f64>,
}

impl Normalizer {
    /// Statistics of `rows` (each of the same width). Dimensions that never vary get std 1, so
    /// they normalise to 0 instead of dividing by zero.
    pub fn fit<'a>(rows: impl IntoIterator<Item = &'a [f64]>) -> Result<Self, String> {
        let mut n = 0usize;
        let mut sum: Vec<f64> = Vec::new();
        let mut sq: Vec<f64> = Vec::new();
        for row in rows {
            if sum.is_empty() {
                sum = vec![0.0; row.len()];
                sq = vec![0.0; row.len()];
            }
            if row.len() != sum.len() {
                return Err(format!(
                    "row {n} has {} values, the first had {}",
                    row.len(),
                    sum.len()
                ));
            }
            if let Some(i) = row.iter().position(|x| !x.is_finite()) {
                return Err(format!("row {n} value {i} is not finite ({})", row[i]));
            }
            for (i, x) in row.iter().enumerate() {
                sum[i] += x;
                sq[i] += x * x;
            }
            n += 1;
        }
        if n == 0 {
            return Err("no rows to fit normalisation statistics on".into());
        }
        let mean: Vec<f64> = sum.iter().map(|s| s / n as f64).collect();
        let std = sq
            .iter()
            .zip(&mean)
            .map(|(q, m)| {
                let var = (q / n as f64 - m * m).max(0.0);
                if var.sqrt() < 1e-6 { 1.0 } else { var.sqrt() }
            })
            .collect();
        Ok(Self { mean, std })
    }

    /// Raises every standard deviation to at least `min_std`. A dimension that barely varies in
    /// the data (a wrist joint the demonstrations never turn: std 1e-4 rad) would otherwise turn
    /// a deviation of a hundredth of a radian at execution into a 100-sigma input.
    pub fn with_min_std(mut self, min_std: f64) -> Self {
        for s in &mut self.std {
            *s = s.max(min_std);
        }
        self
    }

    pub fn dim(&self) -> usize {
        self.mean.len()
    }

    /// `(x - mean) / std`, element-wise, into f32 (model input).
    pub fn normalize(&self, x: &[f64]) -> Vec<f32> {
        x.iter()
            .zip(&self.mean)
            .zip(&self.std)
            .map(|((x, m), s)| ((x - m) / s) as f32)
            .collect()
    }

    /// `y * std + mean`, element-wise (model output back to robot units).
    pub fn denormalize(&self, y: &[f32]) -> Vec<f64> {
        y.iter()
            .zip(&self.mean)
            .zip(&self.std)
            .map(|((y, m), s)| f64::from(*y) * s + m)
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_constant_dimensions() {
        let rows = [
            vec![1.0, 5.0, 2.0],
            vec![3.0, 5.0, 4.0],
            vec![5.0, 5.0, 9.0],
        ];
        let n = Normalizer::fit(rows.iter().map(Vec::as_slice)).unwrap();
        assert_eq!(n.std[1], 1.0);
        let z = n.normalize(&rows[0]);
        assert!((z[0] + 1.2247).abs() < 1e-3);
        assert_eq!(z[1], 0.0);
        let back = n.denormalize(&z);
        for (a, b) in back.iter().zip(&rows[0]) {
            assert!((a - b).abs() < 1e-5);
        }
        assert!(
            Normalizer::fit([[1.0, f64::NAN].as_slice()])
                .unwrap_err()
                .contains("value 1")
        );
        assert!(
            Normalizer::fit([[1.0].as_slice(), [1.0, 2.0].as_slice()])
                .unwrap_err()
                .contains("row 1")
        );
    }
}
