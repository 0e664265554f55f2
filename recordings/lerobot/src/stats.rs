//! Feature statistics as LeRobot keeps them (`meta/stats.json`, `stats/<feature>/<stat>`):
//! min, max, mean, std (population), count and the 1, 10, 50, 90 and 99 % quantiles (linear
//! interpolation between order statistics, numpy's default), per dimension. Images per
//! channel on 0-1, from every frame's exact 256-bin histogram (LeRobot samples frames; a
//! histogram makes all of them cheap and the quantiles exact).

use serde_json::{Value, json};

/// The quantiles LeRobot stores, with their keys.
const QUANTILES: [(&str, f64); 5] = [
    ("q01", 0.01),
    ("q10", 0.10),
    ("q50", 0.50),
    ("q90", 0.90),
    ("q99", 0.99),
];

/// One feature's statistics, one value per dimension (per channel for images).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Stats {
    /// An image feature: shaped (3, 1, 1) in JSON and parquet.
    pub image: bool,
    /// Frames (for images: frames of that camera).
    pub count: u64,
    pub min: Vec<f64>,
    pub max: Vec<f64>,
    pub mean: Vec<f64>,
    pub std: Vec<f64>,
    /// Per [`QUANTILES`] entry, per dimension.
    pub quantiles: Vec<Vec<f64>>,
}

impl Stats {
    /// The stat keys in LeRobot's order.
    pub const KEYS: [&'static str; 10] = [
        "min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99",
    ];

    /// Statistics of `rows` (each `dim` values).
    pub fn of_vectors(rows: &[Vec<f64>], dim: usize) -> Self {
        let n = rows.len();
        let mut s = Stats {
            count: n as u64,
            ..Stats::default()
        };
        for d in 0..dim {
            let mut column: Vec<f64> = rows.iter().map(|r| r[d]).collect();
            column.sort_by(f64::total_cmp);
            let mean = column.iter().sum::<f64>() / n.max(1) as f64;
            let var = column.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n.max(1) as f64;
            s.min.push(column.first().copied().unwrap_or(0.0));
            s.max.push(column.last().copied().unwrap_or(0.0));
            s.mean.push(mean);
            s.std.push(var.sqrt());
            s.quantiles.resize(QUANTILES.len(), Vec::new());
            for (q, (_, p)) in QUANTILES.iter().enumerate() {
                s.quantiles[q].push(quantile_sorted(&column, *p));
            }
        }
        s
    }

    /// Statistics of the pixels counted in `h`, per channel, on 0-1.
    pub fn of_histogram(h: &ChannelHistogram) -> Self {
        let mut s = Stats {
            image: true,
            count: h.frames,
            ..Stats::default()
        };
        s.quantiles.resize(QUANTILES.len(), Vec::new());
        for counts in &h.counts {
            let n: u64 = counts.iter().sum();
            let value = |bin: usize| bin as f64 / 255.0;
            let first = counts.iter().position(|c| *c > 0).unwrap_or(0);
            let last = counts.iter().rposition(|c| *c > 0).unwrap_or(0);
            let sum: f64 = counts
                .iter()
                .enumerate()
                .map(|(b, c)| value(b) * *c as f64)
                .sum();
            let mean = sum / n.max(1) as f64;
            let var: f64 = counts
                .iter()
                .enumerate()
                .map(|(b, c)| (value(b) - mean).powi(2) * *c as f64)
                .sum::<f64>()
                / n.max(1) as f64;
            s.min.push(value(first));
            s.max.push(value(last));
            s.mean.push(mean);
            s.std.push(var.sqrt());
            for (q, (_, p)) in QUANTILES.iter().enumerate() {
                s.quantiles[q].push(quantile_histogram(counts, n, *p) / 255.0);
            }
        }
        s
    }

    /// The values of `stat` (one of [`Stats::KEYS`] but `count`), per dimension.
    pub fn values(&self, stat: &str) -> Vec<f64> {
        match stat {
            "min" => self.min.clone(),
            "max" => self.max.clone(),
            "mean" => self.mean.clone(),
            "std" => self.std.clone(),
            "count" => vec![self.count as f64],
            q => QUANTILES
                .iter()
                .position(|(k, _)| *k == q)
                .map(|i| self.quantiles[i].clone())
                .unwrap_or_default(),
        }
    }

    /// `{min: [...], ..., count: [n]}`; images' values as `[[[r]], [[g]], [[b]]]`.
    pub fn to_json(&self) -> Value {
        let mut map = serde_json::Map::new();
        for key in Self::KEYS {
            let value = if key == "count" {
                json!([self.count])
            } else if self.image {
                Value::Array(self.values(key).into_iter().map(|v| json!([[v]])).collect())
            } else {
                json!(self.values(key))
            };
            map.insert(key.to_owned(), value);
        }
        Value::Object(map)
    }
}

/// numpy's default (`linear`) quantile of sorted values.
fn quantile_sorted(sorted: &[f64], p: f64) -> f64 {
    match sorted.len() {
        0 => 0.0,
        n => {
            let pos = p * (n - 1) as f64;
            let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
            sorted[lo] + (sorted[hi] - sorted[lo]) * (pos - lo as f64)
        }
    }
}

/// The same over the values a histogram counts (bin index = value).
fn quantile_histogram(counts: &[u64; 256], n: u64, p: f64) -> f64 {
    if n == 0 {
        return 0.0;
    }
    let pos = p * (n - 1) as f64;
    let (lo, hi) = (pos.floor() as u64, pos.ceil() as u64);
    // The value of the k-th (0-based) order statistic.
    let kth = |k: u64| {
        let mut seen = 0;
        for (bin, c) in counts.iter().enumerate() {
            seen += c;
            if seen > k {
                return bin as f64;
            }
        }
        255.0
    };
    let (a, b) = (kth(lo), kth(hi));
    a + (b - a) * (pos - lo as f64)
}

/// Per-channel pixel counts of RGB frames.
#[derive(Clone, Debug, PartialEq)]
pub struct ChannelHistogram {
    pub counts: [[u64; 256]; 3],
    pub frames: u64,
}

impl Default for ChannelHistogram {
    fn default() -> Self {
        Self {
            counts: [[0; 256]; 3],
            frames: 0,
        }
    }
}

impl ChannelHistogram {
    /// Counts one row-major RGB frame.
    pub fn add_frame(&mut self, rgb: &[u8]) {
        for px in rgb.chunks_exact(3) {
            for (counts, v) in self.counts.iter_mut().zip(px) {
                counts[*v as usize] += 1;
            }
        }
        self.frames += 1;
    }

    pub fn add(&mut self, other: &ChannelHistogram) {
        for (mine, theirs) in self.counts.iter_mut().zip(&other.counts) {
            for (m, t) in mine.iter_mut().zip(theirs) {
                *m += t;
            }
        }
        self.frames += other.frames;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn vector_stats_match_numpy() {
        // np.quantile([1, 2, 3, 4, 10], [.01, .1, .5, .9, .99]) = 1.04, 1.4, 3, 7.6, 9.76;
        // np.std = 3.1623 (population).
        let s = Stats::of_vectors(&[1.0, 2.0, 3.0, 4.0, 10.0].map(|v| vec![v, -v]), 2);
        assert_eq!(s.count, 5);
        assert_eq!((s.min[0], s.max[0], s.mean[0]), (1.0, 10.0, 4.0));
        assert_eq!((s.min[1], s.max[1]), (-10.0, -1.0));
        assert!((s.std[0] - 10f64.sqrt()).abs() < 1e-12);
        for (q, expected) in s.quantiles.iter().zip([1.04, 1.4, 3.0, 7.6, 9.76]) {
            assert!((q[0] - expected).abs() < 1e-12, "{q:?} vs {expected}");
        }
    }

    #[test]
    fn histogram_stats_equal_the_stats_of_the_pixels() {
        // Two 2x2 frames; the same values as plain vectors must give the same statistics.
        let frames: [[u8; 12]; 2] = [
            [0, 10, 255, 20, 30, 40, 50, 60, 70, 80, 90, 100],
            [1, 2, 3, 4, 5, 6, 7, 8, 9, 250, 251, 252],
        ];
        let mut h = ChannelHistogram::default();
        let mut rows = Vec::new();
        for f in &frames {
            h.add_frame(f);
            rows.extend(
                f.chunks_exact(3)
                    .map(|p| p.iter().map(|v| f64::from(*v) / 255.0).collect()),
            );
        }
        let from_hist = Stats::of_histogram(&h);
        let direct = Stats::of_vectors(&rows, 3);
        assert_eq!(from_hist.count, 2);
        for key in [
            "min", "max", "mean", "std", "q01", "q10", "q50", "q90", "q99",
        ] {
            for (a, b) in from_hist.values(key).iter().zip(direct.values(key)) {
                assert!((a - b).abs() < 1e-12, "{key}: {a} vs {b}");
            }
        }
        assert_eq!(from_hist.to_json()["mean"].as_array().unwrap().len(), 3);
        assert!(from_hist.to_json()["mean"][0][0][0].is_f64());
    }
}
