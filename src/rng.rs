//! Seeded, platform-independent pseudo-random numbers (SplitMix64) and the few libm-free math
//! helpers the simulator needs.
//!
//! Everything the simulator draws comes from here so that a seed reproduces the same bytes on
//! every machine. Only integer arithmetic, IEEE basic operations, `sqrt` (correctly rounded by
//! IEEE 754) and `cos` are used; the logarithm Box-Muller needs and the `atan2` the expert
//! needs are computed locally ([`det_ln`], [`det_atan2`]) rather than through the platform's
//! libm, whose last-bit results differ between implementations.

/// SplitMix64 generator (Steele, Lea and Flood 2014): tiny state, passes BigCrush, and it is
/// trivially reproducible because it is only wrapping adds, xors, shifts and multiplies.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SplitMix64 {
    state: u64,
}

/// The golden-ratio increment SplitMix64 adds per draw.
const GOLDEN_GAMMA: u64 = 0x9E37_79B9_7F4A_7C15;

/// The SplitMix64 output mix; also used on its own as a stateless hash by the texture.
pub fn mix64(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

impl SplitMix64 {
    pub fn new(seed: u64) -> Self {
        Self { state: seed }
    }

    /// A generator for a named sub-stream, so that adding draws to one consumer (say the table
    /// texture) does not shift the numbers another consumer (the object placement) sees.
    pub fn derive(seed: u64, stream: u64) -> Self {
        Self::new(mix64(seed ^ mix64(stream.wrapping_add(GOLDEN_GAMMA))))
    }

    pub fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(GOLDEN_GAMMA);
        mix64(self.state)
    }

    /// Uniform in [0, 1): the top 53 bits scaled exactly, so no rounding can produce 1.0.
    pub fn next_f64(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// Uniform in [lo, hi) (or exactly `lo` when `lo == hi`).
    pub fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.next_f64()
    }

    /// Standard normal via Box-Muller (cosine branch only; one normal per two uniforms keeps
    /// the generator stateless beyond its counter).
    pub fn normal(&mut self) -> f64 {
        // 1 - u is in (0, 1], so the logarithm is finite.
        let u1 = 1.0 - self.next_f64();
        let u2 = self.next_f64();
        (-2.0 * det_ln(u1)).sqrt() * (std::f64::consts::TAU * u2).cos()
    }
}

/// Natural logarithm of a positive finite `x` from basic IEEE operations only, so the result is
/// bit-identical everywhere. Accurate to a few ulp, which is plenty for sampling.
pub fn det_ln(x: f64) -> f64 {
    debug_assert!(x > 0.0 && x.is_finite());
    // Split x = m * 2^e with m in [1, 2) straight from the bits (x is normal here: the smallest
    // value Box-Muller passes is 2^-53).
    let bits = x.to_bits();
    let mut e = ((bits >> 52) & 0x7ff) as i64 - 1023;
    let mut m = f64::from_bits((bits & 0x000f_ffff_ffff_ffff) | 0x3ff0_0000_0000_0000);
    // Centre m on 1 so the atanh series below converges in a handful of terms.
    if m > std::f64::consts::SQRT_2 {
        m *= 0.5;
        e += 1;
    }
    // ln m = 2 atanh(s), s = (m - 1) / (m + 1), |s| <= 0.172.
    let s = (m - 1.0) / (m + 1.0);
    let s2 = s * s;
    let mut term = s;
    let mut sum = 0.0;
    let mut k = 1.0;
    for _ in 0..12 {
        sum += term / k;
        term *= s2;
        k += 2.0;
    }
    2.0 * sum + e as f64 * std::f64::consts::LN_2
}

/// `atan2(y, x)` in [-pi, pi] from basic IEEE operations and `sqrt` only (bit-identical
/// everywhere, unlike libm's `atan2`); within a few ulp of the std result. `(0, 0)` gives 0.
pub fn det_atan2(y: f64, x: f64) -> f64 {
    use std::f64::consts::{FRAC_PI_2, FRAC_PI_4, PI};
    let (ax, ay) = (x.abs(), y.abs());
    let (lo, hi) = if ax < ay { (ax, ay) } else { (ay, ax) };
    if hi == 0.0 {
        return 0.0;
    }
    // atan of r in [0, 1]: shift by pi/4 above tan(pi/8), then halve the angle once more so
    // the odd Taylor series runs on |t| <= 0.2 and converges in a dozen terms.
    let mut r = lo / hi;
    let mut base = 0.0;
    if r > 0.414_213_562_373_095_1 {
        r = (r - 1.0) / (r + 1.0);
        base = FRAC_PI_4;
    }
    let t = r / (1.0 + (1.0 + r * r).sqrt());
    let t2 = t * t;
    let mut term = t;
    let mut sum = 0.0;
    let mut k = 1.0;
    for i in 0..12 {
        let v = term / k;
        sum += if i % 2 == 0 { v } else { -v };
        term *= t2;
        k += 2.0;
    }
    let mut a = base + 2.0 * sum;
    if ay > ax {
        a = FRAC_PI_2 - a;
    }
    if x < 0.0 {
        a = PI - a;
    }
    if y < 0.0 { -a } else { a }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_seed_same_stream_different_seed_different_stream() {
        let a: Vec<u64> = {
            let mut r = SplitMix64::new(42);
            (0..8).map(|_| r.next_u64()).collect()
        };
        let b: Vec<u64> = {
            let mut r = SplitMix64::new(42);
            (0..8).map(|_| r.next_u64()).collect()
        };
        let c: Vec<u64> = {
            let mut r = SplitMix64::new(43);
            (0..8).map(|_| r.next_u64()).collect()
        };
        assert_eq!(a, b);
        assert_ne!(a, c);
    }

    #[test]
    fn known_splitmix_value() {
        // Reference value of SplitMix64 seeded with 0 (first output), pins the algorithm.
        let mut r = SplitMix64::new(0);
        assert_eq!(r.next_u64(), 0xE220_A839_7B1D_CDAF);
    }

    #[test]
    fn uniform_range_and_mean() {
        let mut r = SplitMix64::new(7);
        let n = 20_000;
        let mut sum = 0.0;
        for _ in 0..n {
            let x = r.uniform(-2.0, 3.0);
            assert!((-2.0..3.0).contains(&x));
            sum += x;
        }
        assert!((sum / n as f64 - 0.5).abs() < 0.05);
    }

    #[test]
    fn normal_moments() {
        let mut r = SplitMix64::new(11);
        let n = 40_000;
        let xs: Vec<f64> = (0..n).map(|_| r.normal()).collect();
        let mean = xs.iter().sum::<f64>() / n as f64;
        let var = xs.iter().map(|x| (x - mean) * (x - mean)).sum::<f64>() / n as f64;
        assert!(mean.abs() < 0.03, "mean {mean}");
        assert!((var - 1.0).abs() < 0.03, "var {var}");
    }

    #[test]
    fn det_atan2_matches_std() {
        let mut r = SplitMix64::new(3);
        for _ in 0..2000 {
            let y = r.uniform(-2.0, 2.0);
            let x = r.uniform(-2.0, 2.0);
            assert!((det_atan2(y, x) - y.atan2(x)).abs() < 1e-14, "({y}, {x})");
        }
        for &(y, x) in &[
            (0.0, 1.0),
            (1.0, 0.0),
            (0.0, -1.0),
            (-1.0, 0.0),
            (1.0, 1.0),
            (-3.0, -3.0),
        ] {
            assert!(
                (det_atan2(y, x) - f64::atan2(y, x)).abs() < 1e-15,
                "({y}, {x})"
            );
        }
        assert_eq!(det_atan2(0.0, 0.0), 0.0);
    }

    #[test]
    fn det_ln_matches_std() {
        for &x in &[
            1e-16,
            2.0f64.powi(-53),
            0.1,
            0.5,
            0.999,
            1.0,
            1.5,
            2.0,
            10.0,
            1e10,
        ] {
            let a = det_ln(x);
            let b = x.ln();
            assert!((a - b).abs() <= 1e-14 * b.abs().max(1.0), "{x}: {a} vs {b}");
        }
    }
}
