//! Paired comparisons of two policies evaluated on the same episodes (the same seeds): the
//! exact McNemar test within a replicate, and its stratified pooling over replicates. Only
//! basic IEEE operations, so a p-value is the same bytes on every machine.

use serde::{Deserialize, Serialize};

/// The four counts of two policies' outcomes on the same episodes.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct PairCounts {
    pub both: u64,
    /// The first policy succeeded and the second failed.
    pub first_only: u64,
    /// The second succeeded and the first failed.
    pub second_only: u64,
    pub neither: u64,
}

impl PairCounts {
    /// Counts from the two policies' outcomes, episode by episode (same seeds, same order).
    pub fn of(first: &[bool], second: &[bool]) -> PairCounts {
        let mut c = PairCounts::default();
        for (&a, &b) in first.iter().zip(second) {
            match (a, b) {
                (true, true) => c.both += 1,
                (true, false) => c.first_only += 1,
                (false, true) => c.second_only += 1,
                (false, false) => c.neither += 1,
            }
        }
        c
    }

    pub fn episodes(&self) -> u64 {
        self.both + self.first_only + self.second_only + self.neither
    }

    /// First's success rate minus second's.
    pub fn difference(&self) -> f64 {
        let n = self.episodes().max(1) as f64;
        (self.first_only as f64 - self.second_only as f64) / n
    }

    /// The exact McNemar test: two-sided p-value of the discordant pairs' split under "either
    /// policy is as likely to be the one that succeeds" (a binomial with p = 1/2).
    pub fn mcnemar_exact_p(&self) -> f64 {
        binomial_two_sided_half(self.first_only, self.second_only)
    }

    /// The sum of strata (replicates): pooled counts whose exact McNemar p-value is the
    /// stratified test of [`pooled`].
    pub fn add(&self, other: &PairCounts) -> PairCounts {
        PairCounts {
            both: self.both + other.both,
            first_only: self.first_only + other.first_only,
            second_only: self.second_only + other.second_only,
            neither: self.neither + other.neither,
        }
    }
}

/// Pools replicates for the stratified test: the exact conditional (Mantel-Haenszel type)
/// test for matched pairs. Each evaluation seed is its own stratum, so concordant pairs carry
/// no information and the test conditions on the discordant ones; summing them over
/// replicates and taking the exact McNemar p-value of the sums is that test, which also
/// never lets a replicate's different difficulty masquerade as a difference between policies.
pub fn pooled(strata: &[PairCounts]) -> PairCounts {
    strata
        .iter()
        .fold(PairCounts::default(), |sum, s| sum.add(s))
}

/// Two-sided exact binomial p-value (p = 1/2) of `b` against `c`: twice the smaller tail,
/// at most 1.
pub fn binomial_two_sided_half(b: u64, c: u64) -> f64 {
    let n = b + c;
    if n == 0 {
        return 1.0;
    }
    let m = b.min(c);
    // Terms C(n, k) by recurrence, rescaled before they overflow; the tail and the total
    // (2^n) are rescaled alike, so their ratio is exact up to rounding.
    const RESCALE: f64 = 1e250;
    let (mut term, mut tail, mut total) = (1.0f64, 1.0f64, 1.0f64);
    for k in 1..=n {
        term *= (n - k + 1) as f64 / k as f64;
        total += term;
        if k <= m {
            tail += term;
        }
        if term > RESCALE {
            term /= RESCALE;
            total /= RESCALE;
            tail /= RESCALE;
        }
    }
    (2.0 * tail / total).min(1.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exact_p_values_match_the_binomial_by_hand() {
        // 0 of 5 discordant pairs for the second: 2 * (1/2)^5.
        assert!((binomial_two_sided_half(5, 0) - 0.0625).abs() < 1e-15);
        // 1 vs 6: 2 * (1 + 7) / 128.
        assert!((binomial_two_sided_half(1, 6) - 0.125).abs() < 1e-15);
        assert_eq!(binomial_two_sided_half(3, 3), 1.0);
        assert_eq!(binomial_two_sided_half(0, 0), 1.0);
        // Symmetric in its arguments.
        assert_eq!(binomial_two_sided_half(2, 9), binomial_two_sided_half(9, 2));
        // 10 vs 0: 2 / 1024.
        assert!((binomial_two_sided_half(10, 0) - 2.0 / 1024.0).abs() < 1e-15);
    }

    #[test]
    fn large_counts_neither_overflow_nor_lose_the_tail() {
        let p = binomial_two_sided_half(700, 700);
        assert_eq!(p, 1.0);
        // 550 vs 450 of 1000: z = 3.16, two-sided normal p about 0.0016.
        let p = binomial_two_sided_half(550, 450);
        assert!((0.001..0.003).contains(&p), "{p}");
        let p = binomial_two_sided_half(1500, 500);
        assert!(p.is_finite() && (0.0..1e-50).contains(&p), "{p}");
    }

    #[test]
    fn counts_pair_outcomes_episode_by_episode_and_pool_by_summing() {
        let a = [true, true, false, false, true];
        let b = [true, false, true, false, false];
        let c = PairCounts::of(&a, &b);
        assert_eq!(
            c,
            PairCounts {
                both: 1,
                first_only: 2,
                second_only: 1,
                neither: 1
            }
        );
        assert!((c.difference() - 0.2).abs() < 1e-12);
        let p = pooled(&[c, c]);
        assert_eq!((p.first_only, p.second_only, p.episodes()), (4, 2, 10));
    }
}
