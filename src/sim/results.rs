//! The learning-loop experiment's results: per replicate, one row per (demonstrations,
//! method) policy with its closed-loop evaluation; pooled over replicates; and paired
//! comparisons of every two methods on the same evaluation seeds (`paired`). Written as
//! markdown tables, JSON and a bar chart PNG that shows every replicate.

use std::path::Path;

use image::{Rgb, RgbImage};
use serde::{Deserialize, Serialize};

use super::paired::{self, PairCounts};
use super::robot::wilson_95;
use crate::raster;

/// One evaluation episode, as the results need it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeOutcome {
    pub seed: u64,
    pub success: bool,
    /// The puck's distance to the target when the episode ended (m).
    pub final_distance_m: f64,
    /// How far the puck ended from its start (m).
    pub puck_moved_m: f64,
}

/// A puck that moved less than this (m) was never touched: the contact model moves it by at
/// least a substep's worth when the fingertip reaches it.
pub const UNTOUCHED_M: f64 = 1e-4;

/// One evaluated policy of one replicate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ResultRow {
    /// 1-based replicate.
    pub replicate: usize,
    /// Demonstrations the policy was trained from.
    pub demos: usize,
    /// `bc`, `bc-aug`, `dmd-warp` or `dmd-render`.
    pub method: String,
    pub episodes: u64,
    pub successes: u64,
    pub success_rate: f64,
    /// Wilson score interval at 95%.
    pub success_rate_95: [f64; 2],
    /// Mean final puck-to-target distance of the failed episodes (m); None without failures.
    pub failures_mean_final_distance_m: Option<f64>,
    /// Failed episodes in which the puck never moved.
    pub failures_untouched: u64,
    pub frames: u64,
    /// The policy, relative to the experiment's folder.
    pub policy: String,
    /// Per episode, in seed order: what the paired comparisons are computed from.
    pub outcomes: Vec<EpisodeOutcome>,
}

impl ResultRow {
    /// The row of a policy's episodes (any order; kept in seed order).
    pub fn new(
        replicate: usize,
        demos: usize,
        method: &str,
        policy: String,
        frames: u64,
        mut outcomes: Vec<EpisodeOutcome>,
    ) -> ResultRow {
        outcomes.sort_by_key(|o| o.seed);
        let episodes = outcomes.len() as u64;
        let successes = outcomes.iter().filter(|o| o.success).count() as u64;
        let failures: Vec<&EpisodeOutcome> = outcomes.iter().filter(|o| !o.success).collect();
        let failures_mean_final_distance_m = (!failures.is_empty()).then(|| {
            failures.iter().map(|o| o.final_distance_m).sum::<f64>() / failures.len() as f64
        });
        ResultRow {
            replicate,
            demos,
            method: method.to_owned(),
            episodes,
            successes,
            success_rate: successes as f64 / episodes.max(1) as f64,
            success_rate_95: wilson_95(successes, episodes),
            failures_mean_final_distance_m,
            failures_untouched: failures
                .iter()
                .filter(|o| o.puck_moved_m < UNTOUCHED_M)
                .count() as u64,
            frames,
            policy,
            outcomes,
        }
    }
}

/// One (demonstrations, method) cell pooled over replicates.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PooledRow {
    pub demos: usize,
    pub method: String,
    pub replicates: usize,
    pub episodes: u64,
    pub successes: u64,
    pub success_rate: f64,
    /// Wilson interval of the pooled episodes (replicates' policies differ, so this is the
    /// interval of the mean over these trained policies, not of the method in general).
    pub success_rate_95: [f64; 2],
    /// Per replicate, in replicate order.
    pub replicate_rates: Vec<f64>,
    pub failures_mean_final_distance_m: Option<f64>,
    pub failures_untouched: u64,
}

/// Two methods at one demonstration count, paired on their evaluation seeds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Comparison {
    pub demos: usize,
    /// The replicate, or None for the pooled test.
    pub replicate: Option<usize>,
    pub first: String,
    pub second: String,
    pub counts: PairCounts,
    /// First's success rate minus second's, in [-1, 1].
    pub difference: f64,
    /// Exact McNemar (per replicate); pooled: exact McNemar on the discordant pairs summed
    /// over replicates (`paired::pooled`).
    pub p_value: f64,
}

/// Everything the report shows, computed from the rows.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    pub pooled: Vec<PooledRow>,
    pub comparisons: Vec<Comparison>,
}

/// The cells in the rows' order of first appearance: (demos, method).
fn cells(rows: &[ResultRow]) -> Vec<(usize, String)> {
    let mut out: Vec<(usize, String)> = Vec::new();
    for r in rows {
        if !out.iter().any(|(d, m)| *d == r.demos && *m == r.method) {
            out.push((r.demos, r.method.clone()));
        }
    }
    out
}

/// Pools the rows and pairs every two methods at each count (in the rows' method order),
/// per replicate and pooled. Episodes pair by seed; a seed one policy lacks is left out of
/// that pair.
pub fn summarise(rows: &[ResultRow]) -> Summary {
    let cells = cells(rows);
    let pooled = cells
        .iter()
        .map(|(demos, method)| pool(rows, *demos, method))
        .collect();
    let mut comparisons = Vec::new();
    let mut counts: Vec<usize> = cells.iter().map(|(d, _)| *d).collect();
    counts.dedup();
    for &demos in &counts {
        let methods: Vec<&String> = cells
            .iter()
            .filter(|(d, _)| *d == demos)
            .map(|(_, m)| m)
            .collect();
        for (i, first) in methods.iter().enumerate() {
            for second in &methods[i + 1..] {
                comparisons.extend(compare(rows, demos, first, second));
            }
        }
    }
    Summary {
        pooled,
        comparisons,
    }
}

fn pool(rows: &[ResultRow], demos: usize, method: &str) -> PooledRow {
    let mine: Vec<&ResultRow> = rows
        .iter()
        .filter(|r| r.demos == demos && r.method == method)
        .collect();
    let outcomes: Vec<EpisodeOutcome> = mine.iter().flat_map(|r| r.outcomes.clone()).collect();
    let all = ResultRow::new(0, demos, method, String::new(), 0, outcomes);
    PooledRow {
        demos,
        method: method.to_owned(),
        replicates: mine.len(),
        episodes: all.episodes,
        successes: all.successes,
        success_rate: all.success_rate,
        success_rate_95: all.success_rate_95,
        replicate_rates: mine.iter().map(|r| r.success_rate).collect(),
        failures_mean_final_distance_m: all.failures_mean_final_distance_m,
        failures_untouched: all.failures_untouched,
    }
}

/// Per-replicate comparisons of `first` and `second` at `demos`, then the pooled one.
fn compare(rows: &[ResultRow], demos: usize, first: &str, second: &str) -> Vec<Comparison> {
    let find = |replicate: usize, method: &str| {
        rows.iter()
            .find(|r| r.replicate == replicate && r.demos == demos && r.method == method)
    };
    let mut replicates: Vec<usize> = rows.iter().map(|r| r.replicate).collect();
    replicates.sort_unstable();
    replicates.dedup();
    let mut out = Vec::new();
    let mut strata = Vec::new();
    for replicate in replicates {
        let (Some(a), Some(b)) = (find(replicate, first), find(replicate, second)) else {
            continue;
        };
        let (mut x, mut y) = (Vec::new(), Vec::new());
        for o in &a.outcomes {
            if let Some(p) = b.outcomes.iter().find(|p| p.seed == o.seed) {
                x.push(o.success);
                y.push(p.success);
            }
        }
        let counts = PairCounts::of(&x, &y);
        strata.push(counts);
        out.push(comparison(demos, Some(replicate), first, second, counts));
    }
    let pooled = paired::pooled(&strata);
    out.push(comparison(demos, None, first, second, pooled));
    out
}

fn comparison(
    demos: usize,
    replicate: Option<usize>,
    first: &str,
    second: &str,
    counts: PairCounts,
) -> Comparison {
    Comparison {
        demos,
        replicate,
        first: first.to_owned(),
        second: second.to_owned(),
        counts,
        difference: counts.difference(),
        p_value: counts.mcnemar_exact_p(),
    }
}

/// How a method is shown in the table and the chart.
pub fn method_label(method: &str) -> &str {
    match method {
        "bc" => "BC",
        "bc-aug" => "BC + aug",
        "dmd-warp" => "DMD (warp)",
        "dmd-render" => "DMD (render)",
        other => other,
    }
}

fn distance(d: Option<f64>) -> String {
    d.map_or_else(|| "-".to_owned(), |d| format!("{d:.3}"))
}

/// The per-replicate table, one row per policy in the given order.
pub fn markdown(rows: &[ResultRow]) -> String {
    let mut out = String::from(
        "| replicate | demos | method | success rate | 95% interval | failures: mean final distance (m) | failures that never touched the puck |\n|---|---|---|---|---|---|---|\n",
    );
    for r in rows {
        out.push_str(&format!(
            "| {} | {} | {} | {:.0}% ({}/{}) | {:.0}-{:.0}% | {} | {} of {} |\n",
            r.replicate,
            r.demos,
            method_label(&r.method),
            100.0 * r.success_rate,
            r.successes,
            r.episodes,
            100.0 * r.success_rate_95[0],
            100.0 * r.success_rate_95[1],
            distance(r.failures_mean_final_distance_m),
            r.failures_untouched,
            r.episodes - r.successes,
        ));
    }
    out
}

/// The pooled table.
pub fn pooled_markdown(pooled: &[PooledRow]) -> String {
    let mut out = String::from(
        "| demos | method | success rate, pooled | 95% interval | per replicate | failures: mean final distance (m) | failures that never touched the puck |\n|---|---|---|---|---|---|---|\n",
    );
    for r in pooled {
        let per: Vec<String> = r
            .replicate_rates
            .iter()
            .map(|x| format!("{:.0}%", 100.0 * x))
            .collect();
        out.push_str(&format!(
            "| {} | {} | {:.0}% ({}/{}) | {:.0}-{:.0}% | {} | {} | {} of {} |\n",
            r.demos,
            method_label(&r.method),
            100.0 * r.success_rate,
            r.successes,
            r.episodes,
            100.0 * r.success_rate_95[0],
            100.0 * r.success_rate_95[1],
            per.join(", "),
            distance(r.failures_mean_final_distance_m),
            r.failures_untouched,
            r.episodes - r.successes,
        ));
    }
    out
}

/// The paired comparisons' table.
pub fn comparisons_markdown(comparisons: &[Comparison]) -> String {
    let mut out = String::from(
        "| demos | replicate | first vs second | difference | first only / second only / both / neither | p (exact McNemar) |\n|---|---|---|---|---|---|\n",
    );
    for c in comparisons {
        let k = c.counts;
        out.push_str(&format!(
            "| {} | {} | {} vs {} | {:+.0} points | {} / {} / {} / {} | {} |\n",
            c.demos,
            c.replicate
                .map_or_else(|| "pooled".to_owned(), |r| r.to_string()),
            method_label(&c.first),
            method_label(&c.second),
            100.0 * c.difference,
            k.first_only,
            k.second_only,
            k.both,
            k.neither,
            p_text(c.p_value),
        ));
    }
    out
}

/// A p-value as a reader wants it: three significant digits, or a bound when tiny.
pub fn p_text(p: f64) -> String {
    if p < 1e-4 {
        "< 0.0001".to_owned()
    } else {
        format!("{p:.4}")
    }
}

/// Bar colours per method, in the chart's order.
const METHOD_COLOURS: [(&str, [u8; 3]); 4] = [
    ("bc", [120, 120, 120]),
    ("bc-aug", [170, 170, 170]),
    ("dmd-warp", [52, 114, 196]),
    ("dmd-render", [222, 124, 38]),
];
const WIDTH: u32 = 760;
const HEIGHT: u32 = 420;
const LEFT: i64 = 70;
const RIGHT: i64 = 20;
const TOP: i64 = 50;
const BOTTOM: i64 = 60;
const INK: [u8; 3] = [30, 30, 30];
const GRID: [u8; 3] = [225, 225, 225];
/// The replicates' marks: a small black dot (square) per replicate's rate on its bar.
const MARK: [u8; 3] = [0, 0, 0];

/// Draws the pooled success rates as grouped bars (one group per demonstration count, one
/// bar per method, the pooled 95% interval as a whisker, each replicate's rate as a square
/// mark) and writes the PNG through the output commit cycle (complete or absent).
pub fn write_chart(pooled: &[PooledRow], path: &Path) -> Result<(), ChartError> {
    let png = crate::codecs::image_data::encode_rgb_png(&chart(pooled))?;
    crate::output::write_atomic(path, &png)?;
    Ok(())
}

/// Why the results chart was not written.
#[derive(Debug, thiserror::Error)]
pub enum ChartError {
    #[error("encoding the chart as PNG: {0}")]
    Encode(#[from] image::ImageError),
    #[error(transparent)]
    Write(#[from] crate::output::OutputError),
}

/// The chart as an image (see [`write_chart`]).
pub fn chart(pooled: &[PooledRow]) -> RgbImage {
    let mut img = RgbImage::from_pixel(WIDTH, HEIGHT, Rgb([255, 255, 255]));
    let (x0, x1) = (LEFT, i64::from(WIDTH) - RIGHT);
    let (y_top, y_bottom) = (TOP, i64::from(HEIGHT) - BOTTOM);
    let y_of = |rate: f64| y_bottom - ((y_bottom - y_top) as f64 * rate.clamp(0.0, 1.0)) as i64;
    for pct in [0, 25, 50, 75, 100] {
        let y = y_of(f64::from(pct) / 100.0);
        let colour = if pct == 0 { INK } else { GRID };
        raster::fill_rect(&mut img, (x0, y), (x1, y + 1), colour);
        let label = pct.to_string();
        let lx = x0 - 8 - raster::text_width(&label, 2);
        raster::text(&mut img, (lx, y - 7), &label, 2, INK);
    }
    raster::fill_rect(&mut img, (x0, y_top), (x0 + 1, y_bottom), INK);
    raster::text(
        &mut img,
        (x0, 14),
        "SUCCESS RATE % (95% INTERVAL), DOTS = REPLICATES",
        2,
        INK,
    );

    let mut groups: Vec<usize> = pooled.iter().map(|r| r.demos).collect();
    groups.sort_unstable();
    groups.dedup();
    let group_width = (x1 - x0) / groups.len().max(1) as i64;
    let bar = (group_width / 5).min(60);
    for (g, demos) in groups.iter().enumerate() {
        let gx = x0 + g as i64 * group_width;
        let label = format!("{demos} DEMOS");
        let lx = gx + (group_width - raster::text_width(&label, 2)) / 2;
        raster::text(&mut img, (lx, y_bottom + 10), &label, 2, INK);
        let start = gx + (group_width - bar * METHOD_COLOURS.len() as i64) / 2;
        for (m, (method, colour)) in METHOD_COLOURS.iter().enumerate() {
            let Some(row) = pooled
                .iter()
                .find(|r| r.demos == *demos && r.method == *method)
            else {
                continue;
            };
            let bx = start + m as i64 * bar;
            let top = y_of(row.success_rate);
            raster::fill_rect(&mut img, (bx + 2, top), (bx + bar - 2, y_bottom), *colour);
            let [lo, hi] = row.success_rate_95;
            let cx = bx + bar / 2;
            raster::fill_rect(&mut img, (cx, y_of(hi)), (cx + 2, y_of(lo) + 1), INK);
            raster::fill_rect(&mut img, (cx - 6, y_of(hi)), (cx + 8, y_of(hi) + 2), INK);
            raster::fill_rect(
                &mut img,
                (cx - 6, y_of(lo) - 1),
                (cx + 8, y_of(lo) + 1),
                INK,
            );
            // Replicates side by side across the bar, so equal rates stay apart.
            let n = row.replicate_rates.len().max(1) as i64;
            for (i, rate) in row.replicate_rates.iter().enumerate() {
                let mx = bx + 4 + (bar - 12) * (2 * i as i64 + 1) / (2 * n);
                let my = y_of(*rate);
                raster::fill_rect(&mut img, (mx, my - 2), (mx + 5, my + 3), MARK);
            }
            let pct = format!("{:.0}", 100.0 * row.success_rate);
            let px = bx + (bar - raster::text_width(&pct, 1)) / 2;
            raster::text(&mut img, (px, y_of(hi) - 10), &pct, 1, INK);
        }
    }
    // Legend, bottom line.
    let mut lx = x0;
    for (method, colour) in METHOD_COLOURS {
        raster::fill_rect(
            &mut img,
            (lx, i64::from(HEIGHT) - 22),
            (lx + 14, i64::from(HEIGHT) - 8),
            colour,
        );
        let label = method_label(method).to_uppercase();
        raster::text(&mut img, (lx + 20, i64::from(HEIGHT) - 22), &label, 2, INK);
        lx += 40 + raster::text_width(&label, 2);
    }
    img
}

#[cfg(test)]
mod tests {
    use super::*;

    fn outcomes(successes: &[bool], first_seed: u64) -> Vec<EpisodeOutcome> {
        successes
            .iter()
            .enumerate()
            .map(|(i, &success)| EpisodeOutcome {
                seed: first_seed + i as u64,
                success,
                final_distance_m: if success { 0.01 } else { 0.1 + i as f64 * 0.01 },
                puck_moved_m: if success || i % 2 == 0 { 0.05 } else { 0.0 },
            })
            .collect()
    }

    fn row(replicate: usize, demos: usize, method: &str, successes: &[bool]) -> ResultRow {
        let seed = 1000 * replicate as u64;
        ResultRow::new(
            replicate,
            demos,
            method,
            format!("p/{method}"),
            10,
            outcomes(successes, seed),
        )
    }

    #[test]
    fn a_row_reports_failures_apart_and_counts_the_untouched() {
        let r = row(1, 8, "bc", &[true, false, false, true, false]);
        assert_eq!((r.episodes, r.successes), (5, 2));
        // Failures at i = 1, 2, 4: distances 0.11, 0.12, 0.14; untouched: i = 1 only.
        let d = r.failures_mean_final_distance_m.unwrap();
        assert!((d - 0.123_333).abs() < 1e-5, "{d}");
        assert_eq!(r.failures_untouched, 1);
        let md = markdown(&[r]);
        assert!(md.contains("| 1 | 8 | BC | 40% (2/5) | "), "{md}");
        assert!(md.contains("| 0.123 | 1 of 3 |"), "{md}");
    }

    #[test]
    fn comparisons_pair_by_seed_per_replicate_and_pool_the_discordant_pairs() {
        let t = true;
        let f = false;
        let rows = [
            row(1, 8, "bc", &[f, f, t, f]),
            row(1, 8, "dmd-warp", &[t, t, t, f]),
            row(2, 8, "bc", &[f, t, f, f]),
            row(2, 8, "dmd-warp", &[t, t, t, t]),
        ];
        let s = summarise(&rows);
        assert_eq!(s.pooled.len(), 2);
        assert_eq!(s.pooled[1].replicate_rates, vec![0.75, 1.0]);
        assert_eq!(s.comparisons.len(), 3, "two replicates and the pooled test");
        let pooled = s.comparisons.last().unwrap();
        assert_eq!(pooled.replicate, None);
        assert_eq!(
            (pooled.counts.first_only, pooled.counts.second_only),
            (0, 5)
        );
        assert!((pooled.p_value - 2.0 / 32.0).abs() < 1e-12);
        assert!((pooled.difference + 5.0 / 8.0).abs() < 1e-12);
        let table = comparisons_markdown(&s.comparisons);
        assert!(
            table.contains("| 8 | pooled | BC vs DMD (warp) | ")
                && table.contains(" points | 0 / 5 / 2 / 1 | 0.0625 |"),
            "{table}"
        );
    }

    #[test]
    fn chart_bars_follow_the_pooled_rates_and_mark_every_replicate() {
        let all = |n: usize, k: usize| -> Vec<bool> { (0..n).map(|i| i < k).collect() };
        let rows = [
            row(1, 8, "bc", &all(10, 0)),
            row(1, 8, "dmd-warp", &all(10, 10)),
            row(1, 8, "dmd-render", &all(10, 5)),
            row(2, 8, "dmd-render", &all(10, 5)),
        ];
        let s = summarise(&rows);
        let img = chart(&s.pooled);
        let colour_count = |c: [u8; 3]| img.pixels().filter(|p| p.0 == c).count();
        // A 0% bar draws nothing but the legend swatch; a full bar is about twice a half one
        // (less the replicates' marks drawn over them).
        assert_eq!(colour_count(METHOD_COLOURS[0].1), 14 * 14);
        let full = colour_count(METHOD_COLOURS[2].1) - 14 * 14;
        let half = colour_count(METHOD_COLOURS[3].1) - 14 * 14;
        let ratio = full as f64 / half as f64;
        assert!((1.7..2.3).contains(&ratio), "full {full} half {half}");
        // 1 + 1 + 2 replicate marks of 5x5 (the 0% one is half below the axis: clipped or
        // drawn over the axis, so count at least the three others').
        assert!(colour_count(MARK) >= 3 * 25, "{}", colour_count(MARK));
    }
}
