//! The learning-loop experiment's results: one row per (demonstrations, method) policy with
//! its closed-loop evaluation, written as a markdown table, JSON and a bar chart PNG (drawn with `raster`).

use std::path::Path;

use image::{Rgb, RgbImage};
use serde::{Deserialize, Serialize};

use crate::raster;

/// One evaluated policy.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ResultRow {
    /// Demonstrations the policy was trained from.
    pub demos: usize,
    /// `bc`, `dmd-warp` or `dmd-render`.
    pub method: String,
    pub episodes: u64,
    pub successes: u64,
    pub success_rate: f64,
    /// Wilson score interval at 95%.
    pub success_rate_95: [f64; 2],
    pub mean_final_distance_m: f64,
    pub deadline_misses: u64,
    pub frames: u64,
    /// The policy, relative to the experiment's folder.
    pub policy: String,
}

/// How a method is shown in the table and the chart.
pub fn method_label(method: &str) -> &str {
    match method {
        "bc" => "BC",
        "dmd-warp" => "DMD (warp)",
        "dmd-render" => "DMD (render)",
        other => other,
    }
}

/// The results as a markdown table, one row per policy in the given order.
pub fn markdown(rows: &[ResultRow]) -> String {
    let mut out = String::from(
        "| demos | method | success rate | 95% interval | episodes | mean final distance (m) | deadline misses |\n|---|---|---|---|---|---|---|\n",
    );
    for r in rows {
        out.push_str(&format!(
            "| {} | {} | {:.0}% ({}/{}) | {:.0}-{:.0}% | {} | {:.3} | {} |\n",
            r.demos,
            method_label(&r.method),
            100.0 * r.success_rate,
            r.successes,
            r.episodes,
            100.0 * r.success_rate_95[0],
            100.0 * r.success_rate_95[1],
            r.episodes,
            r.mean_final_distance_m,
            r.deadline_misses
        ));
    }
    out
}

/// Bar colours per method, in the chart's order.
const METHOD_COLOURS: [(&str, [u8; 3]); 3] = [
    ("bc", [120, 120, 120]),
    ("dmd-warp", [52, 114, 196]),
    ("dmd-render", [222, 124, 38]),
];
const WIDTH: u32 = 720;
const HEIGHT: u32 = 420;
const LEFT: i64 = 70;
const RIGHT: i64 = 20;
const TOP: i64 = 50;
const BOTTOM: i64 = 60;
const INK: [u8; 3] = [30, 30, 30];
const GRID: [u8; 3] = [225, 225, 225];

/// Draws the success rates as grouped bars (one group per demonstration count, one bar per
/// method, the 95% interval as a whisker) and writes the PNG.
pub fn write_chart(rows: &[ResultRow], path: &Path) -> Result<(), image::ImageError> {
    chart(rows).save(path)
}

/// The chart as an image (see [`write_chart`]).
pub fn chart(rows: &[ResultRow]) -> RgbImage {
    let mut img = RgbImage::from_pixel(WIDTH, HEIGHT, Rgb([255, 255, 255]));
    let (x0, x1) = (LEFT, i64::from(WIDTH) - RIGHT);
    let (y_top, y_bottom) = (TOP, i64::from(HEIGHT) - BOTTOM);
    let y_of = |rate: f64| y_bottom - ((y_bottom - y_top) as f64 * rate.clamp(0.0, 1.0)) as i64;
    for pct in [0, 25, 50, 75, 100] {
        let y = y_of(f64::from(pct) / 100.0);
        raster::fill_rect(
            &mut img,
            (x0, y),
            (x1, y + 1),
            if pct == 0 { INK } else { GRID },
        );
        let label = pct.to_string();
        raster::text(
            &mut img,
            (x0 - 8 - raster::text_width(&label, 2), y - 7),
            &label,
            2,
            INK,
        );
    }
    raster::fill_rect(&mut img, (x0, y_top), (x0 + 1, y_bottom), INK);
    raster::text(&mut img, (x0, 14), "SUCCESS RATE % (95% INTERVAL)", 2, INK);

    let mut groups: Vec<usize> = rows.iter().map(|r| r.demos).collect();
    groups.sort_unstable();
    groups.dedup();
    let group_width = (x1 - x0) / groups.len().max(1) as i64;
    let bar = (group_width / 4).min(60);
    for (g, demos) in groups.iter().enumerate() {
        let gx = x0 + g as i64 * group_width;
        let label = format!("{demos} DEMOS");
        let lx = gx + (group_width - raster::text_width(&label, 2)) / 2;
        raster::text(&mut img, (lx, y_bottom + 10), &label, 2, INK);
        let start = gx + (group_width - bar * METHOD_COLOURS.len() as i64) / 2;
        for (m, (method, colour)) in METHOD_COLOURS.iter().enumerate() {
            let Some(row) = rows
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
            let pct = format!("{:.0}", 100.0 * row.success_rate);
            let px = bx + (bar - raster::text_width(&pct, 1)) / 2;
            raster::text(&mut img, (px, top - 10), &pct, 1, INK);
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

    fn row(demos: usize, method: &str, successes: u64) -> ResultRow {
        let episodes = 30;
        ResultRow {
            demos,
            method: method.into(),
            episodes,
            successes,
            success_rate: successes as f64 / episodes as f64,
            success_rate_95: crate::sim::robot::wilson_95(successes, episodes),
            mean_final_distance_m: 0.05,
            deadline_misses: 0,
            frames: 900,
            policy: format!("policies/{demos}-{method}/policy.onnx"),
        }
    }

    #[test]
    fn table_has_a_row_per_policy_with_interval() {
        let rows = [row(8, "bc", 6), row(8, "dmd-warp", 24)];
        let md = markdown(&rows);
        assert_eq!(md.lines().count(), 4);
        assert!(md.contains("| 8 | BC | 20% (6/30) | "), "{md}");
        assert!(md.contains("| 8 | DMD (warp) | 80% (24/30) | "), "{md}");
    }

    #[test]
    fn chart_bar_heights_follow_the_rates() {
        let rows = [
            row(8, "bc", 0),
            row(8, "dmd-warp", 30),
            row(8, "dmd-render", 15),
        ];
        let img = chart(&rows);
        let colour_count = |c: [u8; 3]| img.pixels().filter(|p| p.0 == c).count();
        // A 0% bar draws nothing; a full bar is about twice a half one.
        assert_eq!(
            colour_count(METHOD_COLOURS[0].1),
            14 * 14,
            "only the legend swatch"
        );
        let full = colour_count(METHOD_COLOURS[1].1) - 14 * 14;
        let half = colour_count(METHOD_COLOURS[2].1) - 14 * 14;
        let ratio = full as f64 / half as f64;
        assert!((1.8..2.2).contains(&ratio), "full {full} half {half}");
    }
}
