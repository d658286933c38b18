//! Statistics with the replicate as the unit: one trained policy per arm per replicate, so
//! the paired difference of two arms' success rates is one number per replicate, and a test
//! of "the arms differ" is a test over those numbers, not over their pooled episodes. This
//! module owns the exact Wilcoxon signed-rank test (the primary test) and Student's t
//! interval of the mean difference (and its p-value, a cross-check), computed from integers
//! where it can (ranks compare exact fractions, the exact null distribution counts sign
//! vectors) so that a p-value does not depend on how a difference rounds.

use serde::{Deserialize, Serialize};

/// One replicate's paired difference as an exact fraction: `numerator / episodes` is the
/// first arm's success rate minus the second's (successes of the first alone minus those of
/// the second alone, over the shared episodes).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Difference {
    pub numerator: i64,
    pub episodes: u64,
}

impl Difference {
    pub fn points(self) -> f64 {
        100.0 * self.numerator as f64 / self.episodes.max(1) as f64
    }

    /// |a| against |b| without rounding: |a.n| * b.e against |b.n| * a.e.
    fn cmp_abs(self, other: Difference) -> std::cmp::Ordering {
        let left = i128::from(self.numerator.unsigned_abs()) * i128::from(other.episodes);
        let right = i128::from(other.numerator.unsigned_abs()) * i128::from(self.episodes);
        left.cmp(&right)
    }
}

/// The exact Wilcoxon signed-rank test of a set of paired differences.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Wilcoxon {
    /// Differences that are not zero: the test's n (zeros are dropped, Wilcoxon's rule).
    pub nonzero: usize,
    /// The sum of the ranks of the positive differences (ties take their mean rank).
    pub w_plus: f64,
    /// Two-sided: twice the smaller tail of the exact distribution of W+ over the 2^n sign
    /// vectors (given the tied ranks), at most 1; 1 when no difference is nonzero.
    pub p_value: f64,
    /// The smallest two-sided p these n can give at all (2 / 2^n without ties).
    pub min_attainable_p: f64,
}

/// The exact two-sided Wilcoxon signed-rank test. Zeros are dropped before ranking (Wilcoxon's
/// original rule, scipy's `zero_method="wilcox"`); equal absolute differences share their
/// mean rank (midranks), and the null distribution is the exact one of those tied ranks: each
/// of the 2^n sign vectors equally likely. Half-integer midranks are doubled to integers and
/// the distribution is counted by dynamic programming over the rank sums, so n of a few
/// hundred is instant.
pub fn wilcoxon_signed_rank(differences: &[Difference]) -> Wilcoxon {
    let mut nonzero: Vec<Difference> = differences
        .iter()
        .copied()
        .filter(|d| d.numerator != 0)
        .collect();
    nonzero.sort_by(|a, b| a.cmp_abs(*b));
    let n = nonzero.len();
    // Doubled midranks: a run of equal |d| at 0-based positions i..j has rank (i + j + 2) / 2,
    // doubled i + j + 2, an integer.
    let mut doubled = vec![0u64; n];
    let mut i = 0;
    while i < n {
        let mut j = i;
        while j + 1 < n && nonzero[j + 1].cmp_abs(nonzero[i]).is_eq() {
            j += 1;
        }
        for rank in &mut doubled[i..=j] {
            *rank = (i + j + 2) as u64;
        }
        i = j + 1;
    }
    let w_plus_doubled: u64 = nonzero
        .iter()
        .zip(&doubled)
        .filter(|(d, _)| d.numerator > 0)
        .map(|(_, r)| r)
        .sum();
    let w_plus = w_plus_doubled as f64 / 2.0;
    if n == 0 {
        return Wilcoxon {
            nonzero: 0,
            w_plus: 0.0,
            p_value: 1.0,
            min_attainable_p: 1.0,
        };
    }
    let counts = sign_sum_counts(&doubled);
    let total: f64 = counts.iter().sum();
    let w = w_plus_doubled as usize;
    let lower: f64 = counts[..=w].iter().sum();
    let upper: f64 = counts[w..].iter().sum();
    let p_value = (2.0 * lower.min(upper) / total).min(1.0);
    // The most extreme outcome: every sign the same (W+ = 0), whose tail is counts[0].
    let min_attainable_p = (2.0 * counts[0] / total).min(1.0);
    Wilcoxon {
        nonzero: n,
        w_plus,
        p_value,
        min_attainable_p,
    }
}

/// `counts[s]`: how many of the 2^n sign vectors give the doubled positive rank sum s.
/// Counts are f64: exact up to 2^53 sign vectors, and in the tails' ratio the rounding
/// beyond that is far below any p-value's printed digits.
fn sign_sum_counts(doubled_ranks: &[u64]) -> Vec<f64> {
    let max: usize = doubled_ranks.iter().sum::<u64>() as usize;
    let mut counts = vec![0.0f64; max + 1];
    counts[0] = 1.0;
    let mut reach = 0usize;
    for &r in doubled_ranks {
        let r = r as usize;
        for s in (0..=reach).rev() {
            let c = counts[s];
            if c != 0.0 {
                counts[s + r] += c;
            }
        }
        reach += r;
    }
    counts
}

/// The mean of the differences with Student's t interval and test.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MeanDifference {
    pub replicates: usize,
    /// In success-rate points.
    pub mean_points: f64,
    /// The sample standard deviation over replicates (points); None below 2 replicates.
    pub sd_points: Option<f64>,
    /// mean +- t(0.975, n - 1) sd / sqrt(n); None below 2 replicates.
    pub mean_95_points: Option<[f64; 2]>,
    /// The two-sided paired t-test's p-value (a cross-check of the Wilcoxon p, which does not
    /// assume normal differences); None below 2 replicates or with no spread.
    pub t_p_value: Option<f64>,
}

/// Mean, 95% t-interval and t-test of per-replicate differences (points).
pub fn mean_difference(points: &[f64]) -> MeanDifference {
    let n = points.len();
    let mean = points.iter().sum::<f64>() / n.max(1) as f64;
    if n < 2 {
        return MeanDifference {
            replicates: n,
            mean_points: mean,
            sd_points: None,
            mean_95_points: None,
            t_p_value: None,
        };
    }
    let var = points.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1) as f64;
    let sd = var.sqrt();
    let se = sd / (n as f64).sqrt();
    let df = (n - 1) as u64;
    let half = t_quantile_975(df) * se;
    let t_p_value = (se > 0.0).then(|| 1.0 - t_central_probability(mean.abs() / se, df));
    MeanDifference {
        replicates: n,
        mean_points: mean,
        sd_points: Some(sd),
        mean_95_points: Some([mean - half, mean + half]),
        t_p_value,
    }
}

/// P(|T| <= t) for Student's t with `df` (>= 1) degrees of freedom: the finite series of
/// Abramowitz and Stegun 26.7.3 (odd df) and 26.7.4 (even df) in theta = atan(t / sqrt(df)),
/// with cos^2 theta = df / (df + t^2) and sin theta = t / sqrt(df + t^2). Even df needs only
/// basic operations; odd df also `atan`.
pub fn t_central_probability(t: f64, df: u64) -> f64 {
    debug_assert!(df >= 1);
    let t = t.abs();
    let nu = df as f64;
    let cos2 = nu / (nu + t * t);
    let sin = t / (nu + t * t).sqrt();
    if df.is_multiple_of(2) {
        // sin theta * (1 + 1/2 cos^2 + (1 3)/(2 4) cos^4 + ... up to cos^(df - 2)).
        let (mut term, mut sum) = (1.0, 1.0);
        for k in 1..df / 2 {
            term *= cos2 * (2 * k - 1) as f64 / (2 * k) as f64;
            sum += term;
        }
        (sin * sum).min(1.0)
    } else {
        let theta = (t / nu.sqrt()).atan();
        // 2/pi (theta + sin theta cos theta (1 + 2/3 cos^2 + (2 4)/(3 5) cos^4 + ... up to
        // cos^(df - 3))), for df > 1.
        let mut series = 0.0;
        if df > 1 {
            let cos = cos2.sqrt();
            let (mut term, mut sum) = (1.0, 1.0);
            for k in 1..(df - 1) / 2 {
                term *= cos2 * (2 * k) as f64 / (2 * k + 1) as f64;
                sum += term;
            }
            series = sin * cos * sum;
        }
        (2.0 / std::f64::consts::PI * (theta + series)).min(1.0)
    }
}

/// Student's t quantile at 0.975 (the half-width factor of a 95% interval) for `df` >= 1:
/// the t with P(|T| <= t) = 0.95, by bisection on [`t_central_probability`] to the last bit.
pub fn t_quantile_975(df: u64) -> f64 {
    let (mut lo, mut hi) = (0.0f64, 1.0e3);
    // 200 halvings of [0, 1000] are far past f64's resolution; the loop stops earlier when
    // the midpoint no longer moves.
    for _ in 0..200 {
        let mid = 0.5 * (lo + hi);
        if mid <= lo || mid >= hi {
            break;
        }
        if t_central_probability(mid, df) < 0.95 {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    hi
}

#[cfg(test)]
mod tests {
    use super::*;

    fn d(numerator: i64, episodes: u64) -> Difference {
        Difference {
            numerator,
            episodes,
        }
    }

    /// The two-sided exact p by brute force over all 2^n sign vectors, ranking by f64
    /// midranks: another way to the same number.
    fn brute_force_p(values: &[f64]) -> f64 {
        let x: Vec<f64> = values.iter().copied().filter(|v| *v != 0.0).collect();
        let n = x.len();
        let ranks: Vec<f64> = x
            .iter()
            .map(|v| {
                let below = x.iter().filter(|w| w.abs() < v.abs()).count() as f64;
                let equal = x.iter().filter(|w| w.abs() == v.abs()).count() as f64;
                below + (equal + 1.0) / 2.0
            })
            .collect();
        let w: f64 = x
            .iter()
            .zip(&ranks)
            .filter(|(v, _)| **v > 0.0)
            .map(|(_, r)| r)
            .sum();
        let (mut le, mut ge) = (0u64, 0u64);
        for signs in 0u64..1 << n {
            let s: f64 = (0..n)
                .filter(|i| signs >> i & 1 == 1)
                .map(|i| ranks[i])
                .sum();
            le += u64::from(s <= w);
            ge += u64::from(s >= w);
        }
        (2.0 * le.min(ge) as f64 / (1u64 << n) as f64).min(1.0)
    }

    #[test]
    fn wilcoxon_matches_table_values_without_ties() {
        // n = 10, W+ = 8: P(W+ <= 8) = 25/1024 (the 25 subsets of 1..10 summing to at most
        // 8), two-sided 0.048828125; the tables' critical value at 0.05 two-sided is T = 8.
        let mut x: Vec<Difference> = (1..=10).map(|k| d(-k, 100)).collect();
        x[7] = d(8, 100);
        let w = wilcoxon_signed_rank(&x);
        assert_eq!((w.nonzero, w.w_plus), (10, 8.0));
        assert_eq!(w.p_value, 50.0 / 1024.0);
        // T = 9 is past it: 2 * 33/1024 (33 subsets sum to at most 9).
        x[7] = d(-8, 100);
        x[8] = d(9, 100);
        let w = wilcoxon_signed_rank(&x);
        assert_eq!(w.w_plus, 9.0);
        assert_eq!(w.p_value, 66.0 / 1024.0);
        // All one sign: the smallest p n can give, 2 / 2^n.
        let same: Vec<Difference> = (1..=6).map(|k| d(k, 50)).collect();
        let w = wilcoxon_signed_rank(&same);
        assert_eq!(
            (w.w_plus, w.p_value, w.min_attainable_p),
            (21.0, 2.0 / 64.0, 2.0 / 64.0)
        );
        // n = 20, the tables' two-sided 0.01 critical value is T = 37 (P(W+ <= 37) < 0.005,
        // P(W+ <= 38) > 0.005); 0.05: T = 52.
        let twenty = |t: i64| -> f64 {
            // Positive ranks making up t from the top: a set of distinct ranks summing to t.
            let mut rest = t;
            let mut signs = [-1i64; 20];
            for k in (1..=20i64).rev() {
                if k <= rest {
                    signs[(k - 1) as usize] = 1;
                    rest -= k;
                }
            }
            let x: Vec<Difference> = (1..=20).map(|k| d(signs[k - 1] * k as i64, 50)).collect();
            let w = wilcoxon_signed_rank(&x);
            assert_eq!(w.w_plus, t as f64);
            w.p_value
        };
        assert!(
            twenty(37) < 0.01 && twenty(38) > 0.01,
            "{} {}",
            twenty(37),
            twenty(38)
        );
        assert!(
            twenty(52) < 0.05 && twenty(53) > 0.05,
            "{} {}",
            twenty(52),
            twenty(53)
        );
    }

    #[test]
    fn wilcoxon_drops_zeros_and_gives_ties_their_mean_rank() {
        // |d| = 2, 2, 4 (ranks 1.5, 1.5, 3), zeros dropped, W+ = 1.5 + 3.
        let x = [d(0, 10), d(2, 10), d(-2, 10), d(4, 10), d(0, 10)];
        let w = wilcoxon_signed_rank(&x);
        assert_eq!((w.nonzero, w.w_plus), (3, 4.5));
        // Sign sums of {1.5, 1.5, 3}: 0, 1.5, 1.5, 3, 3, 4.5, 4.5, 6: P(>= 4.5) = 3/8.
        assert_eq!(w.p_value, 0.75);
        assert_eq!(w.p_value, brute_force_p(&[0.0, 2.0, -2.0, 4.0, 0.0]));
        // Equal fractions over other episode counts tie: 10/50 = 20/100.
        let x = [d(10, 50), d(-20, 100), d(30, 100)];
        assert_eq!(wilcoxon_signed_rank(&x).w_plus, 1.5 + 3.0);
        // The replicates of issue #37: +24, +39, -10 points: W+ = 2 + 3, p = 2 * 2/8.
        let w = wilcoxon_signed_rank(&[d(24, 100), d(39, 100), d(-10, 100)]);
        assert_eq!((w.w_plus, w.p_value), (5.0, 0.5));
        assert_eq!(wilcoxon_signed_rank(&[d(0, 3)]).p_value, 1.0);
    }

    #[test]
    fn wilcoxon_with_many_ties_agrees_with_brute_force() {
        let values = [
            3, -1, 4, 1, -5, 9, 2, -6, 5, 3, 5, -8, 9, 7, 0, 3, -2, 3, 8, 4,
        ];
        let x: Vec<Difference> = values.iter().map(|&v| d(v, 25)).collect();
        let f: Vec<f64> = values.iter().map(|&v| v as f64).collect();
        let p = wilcoxon_signed_rank(&x).p_value;
        let brute = brute_force_p(&f);
        assert!((p - brute).abs() < 1e-15, "{p} against {brute}");
    }

    #[test]
    fn t_quantiles_match_the_tables() {
        for (df, table) in [
            (1, 12.706_204_736),
            (2, 4.302_652_730),
            (3, 3.182_446_305),
            (4, 2.776_445_105),
            (9, 2.262_157_163),
            (19, 2.093_024_054),
            (29, 2.045_229_642),
            (100, 1.983_971_519),
        ] {
            let t = t_quantile_975(df);
            assert!((t - table).abs() < 1e-8, "df {df}: {t} against {table}");
        }
    }

    #[test]
    fn the_mean_difference_of_issue_37s_replicates_has_its_t_interval_and_p() {
        // +24, +39, -10: mean 17.667, sd 25.106 (by hand: deviations 6.333, 21.333, -27.667,
        // squares 40.11 + 455.11 + 765.44 = 1260.67, / 2 = 630.33),
        // se 14.495, t = 1.2188 on 2 df: P(|T| <= t) = t / sqrt(2 + t^2) = 0.6528, p = 0.347.
        let m = mean_difference(&[24.0, 39.0, -10.0]);
        assert!((m.mean_points - 17.666_666_7).abs() < 1e-6);
        assert!((m.sd_points.unwrap() - 630.333_333_3f64.sqrt()).abs() < 1e-9);
        let p = m.t_p_value.unwrap();
        assert!((p - 0.3472).abs() < 1e-4, "{p}");
        let [lo, hi] = m.mean_95_points.unwrap();
        let half = 4.302_652_730 * 630.333_333_3f64.sqrt() / 3f64.sqrt();
        assert!((lo - (17.666_666_7 - half)).abs() < 1e-6, "{lo}");
        assert!((hi - (17.666_666_7 + half)).abs() < 1e-6, "{hi}");
        let one = mean_difference(&[5.0]);
        assert_eq!((one.mean_points, one.mean_95_points), (5.0, None));
        assert_eq!(mean_difference(&[3.0, 3.0]).t_p_value, None, "no spread");
    }
}
