"""Power of the experiment's primary test (the exact two-sided Wilcoxon signed-rank test over
replicates, zeros dropped, tied midranks) by Monte Carlo, for docs/experiment/README.md,
"Power". Per-replicate paired differences are drawn from N(delta, sd^2), sd the policy-to-policy
spread (from the committed run's 25-point spread at 100 episodes, less its binomial part) plus
the binomial noise of E shared episodes, rounded to the 100/E-point grid an E-episode rate has.
Pure Python, no dependencies:

    python3 tools/experiment_power.py
"""

import math
import random


def wilcoxon_p(differences):
    """Two-sided exact p, as src/sim/replicate_stats.rs computes it (doubled midranks, DP)."""
    x = sorted((v for v in differences if v != 0), key=abs)
    n = len(x)
    if n == 0:
        return 1.0
    ranks = [0] * n
    i = 0
    while i < n:
        j = i
        while j + 1 < n and abs(x[j + 1]) == abs(x[i]):
            j += 1
        for k in range(i, j + 1):
            ranks[k] = i + j + 2
        i = j + 1
    w = sum(r for v, r in zip(x, ranks) if v > 0)
    total = sum(ranks)
    counts = [0] * (total + 1)
    counts[0] = 1
    for r in ranks:
        for s in range(total - r, -1, -1):
            if counts[s]:
                counts[s + r] += counts[s]
    return min(1.0, 2 * min(sum(counts[: w + 1]), sum(counts[w:])) / 2**n)


SD_AT_100 = 25.0  # points: sd of +24, +39, -10 (the committed run, 8 demos)
DISCORDANT = 0.42  # share of discordant episodes in that cell (127 of 300)
DELTA = 18.0  # points to detect
ALPHA = 0.01


def binomial_variance(episodes):
    """Variance (points^2) of a paired difference over `episodes` shared episodes."""
    d = DELTA / 100
    return (DISCORDANT - d * d) / episodes * 1e4


POLICY_VARIANCE = SD_AT_100**2 - binomial_variance(100)


def power(replicates, episodes, draws=4000, rng=random.Random(1)):
    sd = math.sqrt(POLICY_VARIANCE + binomial_variance(episodes))
    step = 100 / episodes
    hits = 0
    for _ in range(draws):
        d = [round(rng.gauss(DELTA, sd) / step) * step for _ in range(replicates)]
        hits += wilcoxon_p(d) < ALPHA
    return hits / draws


if __name__ == "__main__":
    print(f"policy-to-policy sd {math.sqrt(POLICY_VARIANCE):.1f} points")
    for r, e in [(10, 50), (15, 50), (20, 50), (20, 100), (25, 50), (30, 50), (30, 25), (35, 50)]:
        sd = math.sqrt(POLICY_VARIANCE + binomial_variance(e))
        print(f"{r} replicates x {e} episodes (sd {sd:.1f}): power {power(r, e):.2f}")
