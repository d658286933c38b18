//! Feature statistics as LeRobot's `meta/stats.json` and per-episode `stats/*` columns carry
//! them (min, max, mean, std, count, q01, q10, q50, q90, q99), computed exactly rather than
//! sampled: numeric features from every value (quantiles by linear interpolation between
//! order statistics, numpy's default), image and video features from per-channel pixel
//! histograms of every frame, scaled to [0, 1]. Histograms add up, so a merge of datasets
//! keeps image statistics exact; numeric values are re-read from the merged frames.

use serde_json::{Map, Value, json};

use super::layout::QUANTILES;

/// Statistics of one dimension.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Summary {
    pub min: f64,
    pub max: f64,
    pub mean: f64,
    pub std: f64,
    pub quantiles: [f64; 5],
}

/// Statistics of a set of values (any order); None when there are none.
pub fn summarize(values: &[f64]) -> Option<Summary> {
    if values.is_empty() {
        return None;
    }
    let mut sorted = values.to_vec();
    sorted.sort_by(f64::total_cmp);
    let n = sorted.len() as f64;
    let mean = sorted.iter().sum::<f64>() / n;
    let var = sorted.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / n;
    let quantile = |q: f64| {
        let pos = q * (sorted.len() - 1) as f64;
        let lo = pos.floor() as usize;
        let hi = (lo + 1).min(sorted.len() - 1);
        sorted[lo] + (sorted[hi] - sorted[lo]) * (pos - lo as f64)
    };
    Some(Summary {
        min: sorted[0],
        max: sorted[sorted.len() - 1],
        mean,
        std: var.sqrt(),
        quantiles: QUANTILES.map(|(q, _)| quantile(q)),
    })
}

/// Per-channel counts of 8-bit values: the exact, mergeable statistics of RGB pixels.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PixelHistogram {
    pub channels: [Vec<u64>; 3],
    /// Frames counted (LeRobot's `count` for images).
    pub frames: u64,
}

impl Default for PixelHistogram {
    fn default() -> Self {
        PixelHistogram {
            channels: [vec![0; 256], vec![0; 256], vec![0; 256]],
            frames: 0,
        }
    }
}

impl PixelHistogram {
    /// Counts one RGB8 frame, tightly packed.
    pub fn add_rgb(&mut self, rgb: &[u8]) {
        let [r, g, b] = &mut self.channels;
        for px in rgb.chunks_exact(3) {
            r[px[0] as usize] += 1;
            g[px[1] as usize] += 1;
            b[px[2] as usize] += 1;
        }
        self.frames += 1;
    }

    pub fn add(&mut self, other: &PixelHistogram) {
        for (mine, theirs) in self.channels.iter_mut().zip(&other.channels) {
            for (m, t) in mine.iter_mut().zip(theirs) {
                *m += t;
            }
        }
        self.frames += other.frames;
    }

    /// Per channel, in [0, 1]; None for an empty histogram.
    pub fn summaries(&self) -> Option<[Summary; 3]> {
        let mut out = [None; 3];
        for (c, counts) in self.channels.iter().enumerate() {
            out[c] = histogram_summary(counts);
        }
        Some([out[0]?, out[1]?, out[2]?])
    }

    pub fn to_json(&self) -> Value {
        json!({"frames": self.frames, "channels": self.channels})
    }

    pub fn from_json(value: &Value) -> Option<PixelHistogram> {
        let frames = value.get("frames")?.as_u64()?;
        let channels = value.get("channels")?.as_array()?;
        let mut h = PixelHistogram {
            frames,
            ..PixelHistogram::default()
        };
        if channels.len() != 3 {
            return None;
        }
        for (c, counts) in channels.iter().enumerate() {
            let counts = counts.as_array()?;
            if counts.len() != 256 {
                return None;
            }
            for (v, n) in counts.iter().enumerate() {
                h.channels[c][v] = n.as_u64()?;
            }
        }
        Some(h)
    }
}

/// The statistics of the values a histogram counts, divided by 255.
fn histogram_summary(counts: &[u64]) -> Option<Summary> {
    let total: u64 = counts.iter().sum();
    if total == 0 {
        return None;
    }
    let n = total as f64;
    let mean = counts
        .iter()
        .enumerate()
        .map(|(v, &c)| v as f64 * c as f64)
        .sum::<f64>()
        / n;
    let var = counts
        .iter()
        .enumerate()
        .map(|(v, &c)| (v as f64 - mean).powi(2) * c as f64)
        .sum::<f64>()
        / n;
    // The k-th smallest value (from 0): the first value whose cumulative count exceeds k.
    let order = |k: u64| {
        let mut seen = 0;
        for (v, &c) in counts.iter().enumerate() {
            seen += c;
            if seen > k {
                return v as f64;
            }
        }
        255.0
    };
    let quantile = |q: f64| {
        let pos = q * (total - 1) as f64;
        let lo = pos.floor() as u64;
        let hi = (lo + 1).min(total - 1);
        let (a, b) = (order(lo), order(hi));
        a + (b - a) * (pos - lo as f64)
    };
    let min = counts.iter().position(|&c| c > 0)? as f64;
    let max = counts.iter().rposition(|&c| c > 0)? as f64;
    Some(Summary {
        min: min / 255.0,
        max: max / 255.0,
        mean: mean / 255.0,
        std: var.sqrt() / 255.0,
        quantiles: QUANTILES.map(|(q, _)| quantile(q) / 255.0),
    })
}

/// Statistics of one feature in LeRobot's shape: a list per stat for vectors, `(3, 1, 1)`
/// nested lists for images, `count` a one-element list.
#[derive(Debug, Clone, PartialEq)]
pub enum FeatureStats {
    Vector { dims: Vec<Summary>, count: u64 },
    Image { channels: [Summary; 3], count: u64 },
}

/// The stat keys in the order they are written.
pub const STAT_KEYS: [&str; 10] = [
    "min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99",
];

impl FeatureStats {
    /// Statistics of a vector feature: `values` holds `width` values per frame.
    pub fn of_vectors(values: &[f64], width: usize) -> Option<FeatureStats> {
        if width == 0 || values.is_empty() {
            return None;
        }
        let frames = values.len() / width;
        let mut dims = Vec::with_capacity(width);
        let mut column = Vec::with_capacity(frames);
        for d in 0..width {
            column.clear();
            column.extend(values.iter().skip(d).step_by(width));
            dims.push(summarize(&column)?);
        }
        Some(FeatureStats::Vector {
            dims,
            count: frames as u64,
        })
    }

    pub fn of_pixels(histogram: &PixelHistogram) -> Option<FeatureStats> {
        Some(FeatureStats::Image {
            channels: histogram.summaries()?,
            count: histogram.frames,
        })
    }

    /// One stat: the values per dimension (or channel).
    pub fn stat(&self, key: &str) -> Vec<f64> {
        let pick = |s: &Summary| match key {
            "min" => s.min,
            "max" => s.max,
            "mean" => s.mean,
            "std" => s.std,
            other => QUANTILES
                .iter()
                .position(|(_, k)| *k == other)
                .map_or(f64::NAN, |i| s.quantiles[i]),
        };
        match self {
            FeatureStats::Vector { dims, .. } => dims.iter().map(pick).collect(),
            FeatureStats::Image { channels, .. } => channels.iter().map(pick).collect(),
        }
    }

    pub fn count(&self) -> u64 {
        match self {
            FeatureStats::Vector { count, .. } | FeatureStats::Image { count, .. } => *count,
        }
    }

    pub fn is_image(&self) -> bool {
        matches!(self, FeatureStats::Image { .. })
    }

    pub fn to_json(&self) -> Value {
        let mut map = Map::new();
        for key in STAT_KEYS {
            let value = if key == "count" {
                json!([self.count()])
            } else if self.is_image() {
                Value::Array(self.stat(key).into_iter().map(|v| json!([[v]])).collect())
            } else {
                json!(self.stat(key))
            };
            map.insert(key.into(), value);
        }
        Value::Object(map)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles_interpolate_between_order_statistics_like_numpy() {
        // numpy: np.quantile([1, 2, 3, 4], [0.01, 0.1, 0.5, 0.9, 0.99]) = 1.03, 1.3, 2.5, 3.7, 3.97
        let s = summarize(&[4.0, 1.0, 3.0, 2.0]).unwrap();
        let expected = [1.03, 1.3, 2.5, 3.7, 3.97];
        for (got, want) in s.quantiles.iter().zip(expected) {
            assert!((got - want).abs() < 1e-12, "{got} vs {want}");
        }
        assert_eq!((s.min, s.max, s.mean), (1.0, 4.0, 2.5));
        assert!((s.std - 1.25f64.sqrt()).abs() < 1e-12);
    }

    #[test]
    fn one_value_has_zero_spread_and_itself_as_every_quantile() {
        let s = summarize(&[0.5]).unwrap();
        assert_eq!(s.std, 0.0);
        assert!(s.quantiles.iter().all(|&q| q == 0.5));
    }

    #[test]
    fn histogram_stats_equal_the_stats_of_the_pixels() {
        let rgb: Vec<u8> = (0..300u32).map(|i| (i * 37 % 256) as u8).collect();
        let mut h = PixelHistogram::default();
        h.add_rgb(&rgb[..150]);
        h.add_rgb(&rgb[150..]);
        let from_histogram = h.summaries().unwrap();
        for (c, got) in from_histogram.iter().enumerate() {
            let values: Vec<f64> = rgb
                .iter()
                .skip(c)
                .step_by(3)
                .map(|&v| f64::from(v) / 255.0)
                .collect();
            let direct = summarize(&values).unwrap();
            assert!((got.mean - direct.mean).abs() < 1e-12);
            assert!((got.std - direct.std).abs() < 1e-12);
            for (a, b) in got.quantiles.iter().zip(direct.quantiles) {
                assert!((a - b).abs() < 1e-12, "{a} vs {b}");
            }
        }
        assert_eq!(h.frames, 2);
        assert_eq!(PixelHistogram::from_json(&h.to_json()), Some(h));
    }

    #[test]
    fn image_stats_have_lerobots_3_1_1_shape() {
        let mut h = PixelHistogram::default();
        h.add_rgb(&[0, 128, 255]);
        let json = FeatureStats::of_pixels(&h).unwrap().to_json();
        assert_eq!(json["max"], json!([[[0.0]], [[128.0 / 255.0]], [[1.0]]]));
        assert_eq!(json["count"], json!([1]));
    }
}
