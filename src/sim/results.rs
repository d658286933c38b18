//! The learning-loop experiment's results: per replicate, one row per (demonstrations,
//! method) policy with its closed-loop evaluation; pooled over replicates; and paired
//! comparisons of every two methods on the same evaluation seeds (`paired`). Written as
//! markdown tables, JSON and a bar chart PNG that shows every replicate.

use std::path::Path;

use image::{Rgb, RgbImage};
use serde::{Deserialize, Serialize};

use super::paired::{self, PairCounts};
use super::replicate_stats::{self, Difference, MeanDifference, Wilcoxon};
use super::robot::wilson_95;
use crate::raster;

/// One evaluation episode, as the results need it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeOutcome {
    pub seed: u64,
    pub success: bool,
    /// The puck's distance to the target when the episode ended (m).
    pub final_distance_m: f64,
    /// The smallest distance the judge saw during the episode (m): the judge at radius r
    /// counts a success exactly when this is below r (`robot::EpisodeReport`).
    pub min_distance_m: f64,
    /// How far the puck ended from its start (m).
    pub puck_moved_m: f64,
}

/// The radii success is reported at (m); the headline is the judge at 2 cm
/// (`SUCCESS_RADIUS_M`, the paper's protocol).
pub const RADII_M: [f64; 3] = [0.01, 0.02, 0.03];

/// Successes at one radius under both rules, over the same episodes.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AtRadius {
    pub radius_m: f64,
    /// The judge's rule: the puck came within the radius at some step (the episode would have
    /// been stopped there as a success).
    pub judged: u64,
    /// The stricter rule: the episode ran its frames without the judge, and the puck ended
    /// within the radius (at rest: the push dynamics are quasi-static, the puck moves only
    /// while pushed).
    pub at_end: u64,
}

/// Counts at every radius of [`RADII_M`].
pub fn at_radii(outcomes: &[EpisodeOutcome]) -> Vec<AtRadius> {
    RADII_M
        .iter()
        .map(|&radius_m| AtRadius {
            radius_m,
            judged: outcomes
                .iter()
                .filter(|o| o.min_distance_m < radius_m)
                .count() as u64,
            at_end: outcomes
                .iter()
                .filter(|o| o.final_distance_m < radius_m)
                .count() as u64,
        })
        .collect()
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
    /// `bc`, `bc-aug`, `dmd-warp`, `dmd-render`, `dmd-depth`, or a floor.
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
    /// Successes at 1, 2 and 3 cm, by the judge's rule and at the episode's end.
    pub at_radii: Vec<AtRadius>,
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
            at_radii: at_radii(&outcomes),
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
    /// Successes at 1, 2 and 3 cm over the pooled episodes, both rules.
    pub at_radii: Vec<AtRadius>,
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

/// Two methods at one demonstration count with the replicate as the unit: one paired
/// difference per replicate (each replicate trained one policy per arm), their mean with
/// Student's 95% interval, and the exact Wilcoxon signed-rank test over them (the primary
/// test; `comparisons` keeps the pooled McNemar test over episodes as a secondary line).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ReplicateComparison {
    pub demos: usize,
    pub first: String,
    pub second: String,
    /// The replicates that had both policies, in order.
    pub replicates: Vec<usize>,
    /// Per replicate: first's success rate minus second's on their shared seeds (points).
    pub differences_points: Vec<f64>,
    #[serde(flatten)]
    pub mean: MeanDifference,
    pub wilcoxon: Wilcoxon,
    /// The pooled exact McNemar p over the episodes of all replicates (secondary: it treats
    /// episodes as independent, and they share one policy per replicate).
    pub pooled_mcnemar_p: f64,
}

/// Everything the report shows, computed from the rows.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    pub pooled: Vec<PooledRow>,
    pub comparisons: Vec<Comparison>,
    /// Per demo count and pair of methods, in the comparisons' order.
    pub by_replicate: Vec<ReplicateComparison>,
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
    let mut by_replicate = Vec::new();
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
                let pair = compare(rows, demos, first, second);
                by_replicate.push(over_replicates(&pair));
                comparisons.extend(pair);
            }
        }
    }
    Summary {
        pooled,
        comparisons,
        by_replicate,
    }
}

/// The replicate-as-unit statistics of one pair's comparisons (per replicate, then the pooled
/// one, as [`compare`] gives them).
fn over_replicates(pair: &[Comparison]) -> ReplicateComparison {
    let (per, pooled) = pair.split_at(pair.len() - 1);
    let pooled = &pooled[0];
    let differences: Vec<Difference> = per
        .iter()
        .map(|c| Difference {
            numerator: c.counts.first_only as i64 - c.counts.second_only as i64,
            episodes: c.counts.episodes(),
        })
        .collect();
    let points: Vec<f64> = differences.iter().map(|d| d.points()).collect();
    ReplicateComparison {
        demos: pooled.demos,
        first: pooled.first.clone(),
        second: pooled.second.clone(),
        replicates: per.iter().filter_map(|c| c.replicate).collect(),
        mean: replicate_stats::mean_difference(&points),
        differences_points: points,
        wilcoxon: replicate_stats::wilcoxon_signed_rank(&differences),
        pooled_mcnemar_p: pooled.p_value,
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
        at_radii: all.at_radii,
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
        "dmd-depth" => "DMD (depth)",
        "constant-push" => "constant push (floor)",
        "random" => "random (floor)",
        other => other,
    }
}

/// How a method is named in the chart's legend (its font has capitals, digits and a few
/// signs only).
fn chart_label(method: &str) -> String {
    match method {
        "constant-push" => "CONSTANT".to_owned(),
        "random" => "RANDOM".to_owned(),
        other => method_label(other).to_uppercase(),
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

/// Success by radius and rule, pooled: the judge's (the episode would stop at the first
/// step within the radius) and at the end (no judge: within the radius when the episode's
/// frames ran out).
pub fn radii_markdown(pooled: &[PooledRow]) -> String {
    let mut out = String::from("| demos | method |");
    for rule in ["judge", "at end"] {
        for r in RADII_M {
            out.push_str(&format!(" {rule}, {:.0} cm |", 100.0 * r));
        }
    }
    out.push('\n');
    out.push_str(&"|---".repeat(2 + 2 * RADII_M.len()));
    out.push_str("|\n");
    for row in pooled {
        out.push_str(&format!(
            "| {} | {} |",
            row.demos,
            method_label(&row.method)
        ));
        let n = row.episodes.max(1) as f64;
        for judged in [true, false] {
            for a in &row.at_radii {
                let k = if judged { a.judged } else { a.at_end };
                out.push_str(&format!(" {:.0}% ({k}) |", 100.0 * k as f64 / n));
            }
        }
        out.push('\n');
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

/// The primary table: per demo count and pair, every replicate's paired difference, their
/// mean with its 95% t-interval, the exact Wilcoxon p over replicates, and the pooled McNemar
/// p over episodes as the secondary figure.
pub fn by_replicate_markdown(rows: &[ReplicateComparison]) -> String {
    let mut out = String::from(
        "| demos | first vs second | per replicate (points) | mean | 95% t-interval | W+ (n nonzero) | p (exact Wilcoxon, replicates) | p (pooled McNemar, episodes) |\n|---|---|---|---|---|---|---|---|\n",
    );
    for c in rows {
        let per: Vec<String> = c
            .differences_points
            .iter()
            .map(|d| format!("{d:+.0}"))
            .collect();
        let interval = c.mean.mean_95_points.map_or_else(
            || "-".to_owned(),
            |[lo, hi]| format!("{lo:+.1} to {hi:+.1}"),
        );
        out.push_str(&format!(
            "| {} | {} vs {} | {} | {:+.1} | {} | {} ({}) | {} | {} |\n",
            c.demos,
            method_label(&c.first),
            method_label(&c.second),
            per.join(", "),
            c.mean.mean_points,
            interval,
            c.wilcoxon.w_plus,
            c.wilcoxon.nonzero,
            p_text(c.wilcoxon.p_value),
            p_text(c.pooled_mcnemar_p),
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
const METHOD_COLOURS: [(&str, [u8; 3]); 7] = [
    ("bc", [120, 120, 120]),
    ("bc-aug", [170, 170, 170]),
    ("dmd-warp", [52, 114, 196]),
    ("dmd-render", [222, 124, 38]),
    ("dmd-depth", [40, 160, 170]),
    ("constant-push", [96, 160, 96]),
    ("random", [170, 110, 170]),
];
const WIDTH: u32 = 760;
/// The bars' panel; the differences' panel is below it.
const HEIGHT: u32 = 420;
const DIFF_HEIGHT: u32 = 320;
/// The mean and t-interval of a pair's differences.
const MEAN: [u8; 3] = [200, 30, 30];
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
/// mark) above the paired differences over replicates (one column per demo count and pair,
/// each replicate's difference a dot, the mean and its 95% t-interval in red), and writes the
/// PNG through the output commit cycle (complete or absent).
pub fn write_chart(summary: &Summary, path: &Path) -> Result<(), ChartError> {
    let png = crate::codecs::image_data::encode_rgb_png(&chart(summary))?;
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

/// A panel's value axis: a gridline and label at each tick (value, row), the zero line in ink,
/// and the axis itself down the left edge.
fn value_axis(
    img: &mut RgbImage,
    (x0, x1): (i64, i64),
    (y_top, y_bottom): (i64, i64),
    ticks: &[(i32, i64)],
) {
    for &(value, y) in ticks {
        let colour = if value == 0 { INK } else { GRID };
        raster::fill_rect(img, (x0, y), (x1, y + 1), colour);
        let label = value.to_string();
        let lx = x0 - 8 - raster::text_width(&label, 2);
        raster::text(img, (lx, y - 7), &label, 2, INK);
    }
    raster::fill_rect(img, (x0, y_top), (x0 + 1, y_bottom), INK);
}

/// The chart as an image (see [`write_chart`]).
pub fn chart(summary: &Summary) -> RgbImage {
    let mut img = RgbImage::from_pixel(WIDTH, HEIGHT + DIFF_HEIGHT, Rgb([255, 255, 255]));
    bars(&mut img, &summary.pooled);
    differences(&mut img, &summary.by_replicate, i64::from(HEIGHT));
    img
}

/// A method in two capitals the chart's font has, for the differences' column labels.
pub fn method_code(method: &str) -> String {
    match method {
        "bc" => "BC".to_owned(),
        "bc-aug" => "BA".to_owned(),
        "dmd-warp" => "DW".to_owned(),
        "dmd-render" => "DR".to_owned(),
        "dmd-depth" => "DD".to_owned(),
        "constant-push" => "CP".to_owned(),
        "random" => "RA".to_owned(),
        other => other.to_uppercase(),
    }
}

/// The lower panel from `top` down: a column per pair, -100 to +100 points.
fn differences(img: &mut RgbImage, pairs: &[ReplicateComparison], top: i64) {
    let (x0, x1) = (LEFT, i64::from(WIDTH) - RIGHT);
    let (y_top, y_bottom) = (top + 40, top + i64::from(DIFF_HEIGHT) - 60);
    let y_of = |points: f64| {
        let f = (points.clamp(-100.0, 100.0) + 100.0) / 200.0;
        y_bottom - ((y_bottom - y_top) as f64 * f) as i64
    };
    let ticks = [-100, -50, 0, 50, 100].map(|pct| (pct, y_of(f64::from(pct))));
    value_axis(img, (x0, x1), (y_top, y_bottom), &ticks);
    raster::text(
        img,
        (x0, top + 12),
        "A MINUS B (POINTS): DOT = REPLICATE. RED = MEAN AND 95% T INTERVAL",
        1,
        INK,
    );
    let width = (x1 - x0) / pairs.len().max(1) as i64;
    for (k, c) in pairs.iter().enumerate() {
        let cx = x0 + k as i64 * width + width / 2;
        // First arm, second arm, demo count, one above the other: narrow columns stay apart.
        let lines = [
            method_code(&c.first),
            method_code(&c.second),
            c.demos.to_string(),
        ];
        for (i, line) in lines.iter().enumerate() {
            let y = y_bottom + 8 + 10 * i as i64;
            raster::text(img, (cx - raster::text_width(line, 1) / 2, y), line, 1, INK);
        }
        if let Some([lo, hi]) = c.mean.mean_95_points {
            raster::fill_rect(img, (cx - 1, y_of(hi)), (cx + 1, y_of(lo) + 1), MEAN);
        }
        let my = y_of(c.mean.mean_points);
        raster::fill_rect(
            img,
            (cx - width / 3, my - 1),
            (cx + width / 3, my + 1),
            MEAN,
        );
        // Replicates spread across the column, so equal differences stay apart.
        let n = c.differences_points.len().max(1) as i64;
        let spread = (width * 2 / 3).max(8);
        for (i, d) in c.differences_points.iter().enumerate() {
            let mx = cx - spread / 2 + spread * (2 * i as i64 + 1) / (2 * n);
            let y = y_of(*d);
            raster::fill_rect(img, (mx - 2, y - 2), (mx + 3, y + 3), MARK);
        }
    }
    raster::text(
        img,
        (x0, top + i64::from(DIFF_HEIGHT) - 16),
        "COLUMN = A MINUS B AT N DEMOS. BA = BC AU. DW DR = DMD WARP RENDER. CP RA = CONSTANT RANDOM",
        1,
        INK,
    );
}

/// The upper panel: pooled success rates as bars.
fn bars(img: &mut RgbImage, pooled: &[PooledRow]) {
    let (x0, x1) = (LEFT, i64::from(WIDTH) - RIGHT);
    let (y_top, y_bottom) = (TOP, i64::from(HEIGHT) - BOTTOM);
    let y_of = |rate: f64| y_bottom - ((y_bottom - y_top) as f64 * rate.clamp(0.0, 1.0)) as i64;
    let ticks = [0, 25, 50, 75, 100].map(|pct| (pct, y_of(f64::from(pct) / 100.0)));
    value_axis(img, (x0, x1), (y_top, y_bottom), &ticks);
    raster::text(
        img,
        (x0, 14),
        "SUCCESS RATE % (95% INTERVAL), DOTS = REPLICATES",
        2,
        INK,
    );

    let mut groups: Vec<usize> = pooled.iter().map(|r| r.demos).collect();
    groups.sort_unstable();
    groups.dedup();
    let group_width = (x1 - x0) / groups.len().max(1) as i64;
    let bar = (group_width / (METHOD_COLOURS.len() as i64 + 1)).min(60);
    for (g, demos) in groups.iter().enumerate() {
        let gx = x0 + g as i64 * group_width;
        let label = format!("{demos} DEMOS");
        let lx = gx + (group_width - raster::text_width(&label, 2)) / 2;
        raster::text(img, (lx, y_bottom + 10), &label, 2, INK);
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
            raster::fill_rect(img, (bx + 2, top), (bx + bar - 2, y_bottom), *colour);
            let [lo, hi] = row.success_rate_95;
            let cx = bx + bar / 2;
            raster::fill_rect(img, (cx, y_of(hi)), (cx + 2, y_of(lo) + 1), INK);
            raster::fill_rect(img, (cx - 6, y_of(hi)), (cx + 8, y_of(hi) + 2), INK);
            raster::fill_rect(img, (cx - 6, y_of(lo) - 1), (cx + 8, y_of(lo) + 1), INK);
            // Replicates side by side across the bar, so equal rates stay apart.
            let n = row.replicate_rates.len().max(1) as i64;
            for (i, rate) in row.replicate_rates.iter().enumerate() {
                let mx = bx + 4 + (bar - 12) * (2 * i as i64 + 1) / (2 * n);
                let my = y_of(*rate);
                raster::fill_rect(img, (mx, my - 2), (mx + 5, my + 3), MARK);
            }
            let pct = format!("{:.0}", 100.0 * row.success_rate);
            let px = bx + (bar - raster::text_width(&pct, 1)) / 2;
            raster::text(img, (px, y_of(hi) - 10), &pct, 1, INK);
        }
    }
    // Legend, bottom line.
    let mut lx = x0;
    for (method, colour) in METHOD_COLOURS {
        raster::fill_rect(
            img,
            (lx, i64::from(HEIGHT) - 22),
            (lx + 14, i64::from(HEIGHT) - 8),
            colour,
        );
        let label = chart_label(method);
        raster::text(img, (lx + 20, i64::from(HEIGHT) - 18), &label, 1, INK);
        lx += 34 + raster::text_width(&label, 1);
    }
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
                min_distance_m: if success { 0.01 } else { 0.05 },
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
    fn success_at_each_radius_comes_from_the_least_and_the_final_distance() {
        let o = |seed, min_distance_m, final_distance_m| EpisodeOutcome {
            seed,
            success: min_distance_m < crate::sim::SUCCESS_RADIUS_M,
            final_distance_m,
            min_distance_m,
            puck_moved_m: 0.05,
        };
        // Judged: reached 0.5, 1.5, 2.5 cm and never closer than 4 cm; at the end: 0.5 cm
        // (stayed), 2.5 cm (pushed through), 5 cm, 4 cm.
        let outcomes = vec![
            o(1, 0.005, 0.005),
            o(2, 0.015, 0.025),
            o(3, 0.025, 0.05),
            o(4, 0.04, 0.04),
        ];
        let r = ResultRow::new(1, 8, "bc", String::new(), 0, outcomes);
        let got: Vec<(u64, u64)> = r.at_radii.iter().map(|a| (a.judged, a.at_end)).collect();
        assert_eq!(got, vec![(1, 1), (2, 1), (3, 2)]);
        assert_eq!(r.successes, 2, "the headline is the judge at 2 cm");
        let md = radii_markdown(&summarise(&[r]).pooled);
        assert!(
            md.contains("| 8 | BC | 25% (1) | 50% (2) | 75% (3) | 25% (1) | 25% (1) | 50% (2) |"),
            "{md}"
        );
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
        // With the replicate as the unit: -50 and -75 points, mean -62.5, sd 25 / sqrt 2,
        // se 12.5, t(0.975, 1) = 12.706; Wilcoxon W+ = 0 of n = 2: p = 2 * 1/4.
        assert_eq!(s.by_replicate.len(), 1);
        let r = &s.by_replicate[0];
        assert_eq!(r.replicates, vec![1, 2]);
        assert_eq!(r.differences_points, vec![-50.0, -75.0]);
        assert_eq!(r.mean.mean_points, -62.5);
        let [lo, hi] = r.mean.mean_95_points.unwrap();
        assert!((lo - (-62.5 - 12.706_204_736 * 12.5)).abs() < 1e-6, "{lo}");
        assert!((hi - (-62.5 + 12.706_204_736 * 12.5)).abs() < 1e-6, "{hi}");
        assert_eq!((r.wilcoxon.w_plus, r.wilcoxon.p_value), (0.0, 0.5));
        assert_eq!(r.pooled_mcnemar_p, pooled.p_value);
        let primary = by_replicate_markdown(&s.by_replicate);
        assert!(
            primary.contains("| 8 | BC vs DMD (warp) | -50, -75 | -62.5 | -221.3 to +96.3 | 0 (2) | 0.5000 | 0.0625 |"),
            "{primary}"
        );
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
        let img = chart(&s);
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
        // The differences' panel: three pairs, the render pair over two replicates has an
        // interval, the others a mean only (one replicate each).
        assert_eq!(s.by_replicate.len(), 3);
        let below = |c: [u8; 3]| {
            img.enumerate_pixels()
                .filter(|(_, y, p)| *y >= HEIGHT && p.0 == c)
                .count()
        };
        assert!(below(MEAN) > 0, "means drawn");
        // 3 replicate differences (one replicate has all three arms) as 5x5 dots.
        assert_eq!(below(MARK), 3 * 25);
    }

    #[test]
    fn differences_are_drawn_where_their_points_are() {
        let t = true;
        let f = false;
        // One pair, +100 points in both replicates: two dots at the panel's top.
        let rows = [
            row(1, 8, "dmd-warp", &[t, t]),
            row(1, 8, "bc", &[f, f]),
            row(2, 8, "dmd-warp", &[t, t]),
            row(2, 8, "bc", &[f, f]),
        ];
        let s = summarise(&rows);
        assert_eq!(s.by_replicate[0].differences_points, vec![100.0, 100.0]);
        let img = chart(&s);
        let top = i64::from(HEIGHT) + 40;
        let rows_with_marks: Vec<u32> = img
            .enumerate_pixels()
            .filter(|(_, y, p)| *y >= HEIGHT && p.0 == MARK && (i64::from(*y) - top).abs() <= 2)
            .map(|(x, _, _)| x)
            .collect();
        assert_eq!(rows_with_marks.len(), 2 * 25);
    }
}
