//! The learning-loop experiment's results: one row per (demonstrations, method) policy with
//! its closed-loop evaluation, written as a markdown table, JSON and a bar chart PNG.

use std::path::Path;

use image::{Rgb, RgbImage};
use serde::{Deserialize, Serialize};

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
        fill(
            &mut img,
            x0,
            y,
            x1,
            y + 1,
            if pct == 0 { INK } else { GRID },
        );
        let label = pct.to_string();
        text(
            &mut img,
            x0 - 8 - text_width(&label, 2),
            y - 7,
            &label,
            2,
            INK,
        );
    }
    fill(&mut img, x0, y_top, x0 + 1, y_bottom, INK);
    text(&mut img, x0, 14, "SUCCESS RATE % (95% INTERVAL)", 2, INK);

    let mut groups: Vec<usize> = rows.iter().map(|r| r.demos).collect();
    groups.sort_unstable();
    groups.dedup();
    let group_width = (x1 - x0) / groups.len().max(1) as i64;
    let bar = (group_width / 4).min(60);
    for (g, demos) in groups.iter().enumerate() {
        let gx = x0 + g as i64 * group_width;
        let label = format!("{demos} DEMOS");
        let lx = gx + (group_width - text_width(&label, 2)) / 2;
        text(&mut img, lx, y_bottom + 10, &label, 2, INK);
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
            fill(&mut img, bx + 2, top, bx + bar - 2, y_bottom, *colour);
            let [lo, hi] = row.success_rate_95;
            let cx = bx + bar / 2;
            fill(&mut img, cx, y_of(hi), cx + 2, y_of(lo) + 1, INK);
            fill(&mut img, cx - 6, y_of(hi), cx + 8, y_of(hi) + 2, INK);
            fill(&mut img, cx - 6, y_of(lo) - 1, cx + 8, y_of(lo) + 1, INK);
            let pct = format!("{:.0}", 100.0 * row.success_rate);
            let px = bx + (bar - text_width(&pct, 1)) / 2;
            text(&mut img, px, top - 10, &pct, 1, INK);
        }
    }
    // Legend, bottom line.
    let mut lx = x0;
    for (method, colour) in METHOD_COLOURS {
        fill(
            &mut img,
            lx,
            i64::from(HEIGHT) - 22,
            lx + 14,
            i64::from(HEIGHT) - 8,
            colour,
        );
        let label = method_label(method).to_uppercase();
        text(&mut img, lx + 20, i64::from(HEIGHT) - 22, &label, 2, INK);
        lx += 40 + text_width(&label, 2);
    }
    img
}

/// Fills the rectangle [x0, x1) x [y0, y1), clipped to the image.
fn fill(img: &mut RgbImage, x0: i64, y0: i64, x1: i64, y1: i64, colour: [u8; 3]) {
    let (w, h) = (i64::from(img.width()), i64::from(img.height()));
    for y in y0.max(0)..y1.min(h) {
        for x in x0.max(0)..x1.min(w) {
            img.put_pixel(x as u32, y as u32, Rgb(colour));
        }
    }
}

/// Width in pixels of `s` drawn at `scale`.
fn text_width(s: &str, scale: i64) -> i64 {
    s.chars().count() as i64 * 6 * scale
}

/// Draws `s` with the 5x7 font, top-left at (x, y); characters it lacks are left blank.
fn text(img: &mut RgbImage, x: i64, y: i64, s: &str, scale: i64, colour: [u8; 3]) {
    for (i, c) in s.chars().enumerate() {
        let Some(rows) = glyph(c) else { continue };
        let cx = x + i as i64 * 6 * scale;
        for (r, bits) in rows.iter().enumerate() {
            for col in 0..5 {
                if bits & (0b10000 >> col) != 0 {
                    let px = cx + col * scale;
                    let py = y + r as i64 * scale;
                    fill(img, px, py, px + scale, py + scale, colour);
                }
            }
        }
    }
}

/// Rows (5 bits, most significant on the left) of the characters the chart writes.
fn glyph(c: char) -> Option<[u8; 7]> {
    Some(match c {
        '0' => [14, 17, 19, 21, 25, 17, 14],
        '1' => [4, 12, 4, 4, 4, 4, 14],
        '2' => [14, 17, 1, 2, 4, 8, 31],
        '3' => [31, 2, 4, 2, 1, 17, 14],
        '4' => [2, 6, 10, 18, 31, 2, 2],
        '5' => [31, 16, 30, 1, 1, 17, 14],
        '6' => [6, 8, 16, 30, 17, 17, 14],
        '7' => [31, 1, 2, 4, 8, 8, 8],
        '8' => [14, 17, 17, 14, 17, 17, 14],
        '9' => [14, 17, 17, 15, 1, 2, 12],
        '%' => [24, 25, 2, 4, 8, 19, 3],
        '(' => [2, 4, 8, 8, 8, 4, 2],
        ')' => [8, 4, 2, 2, 2, 4, 8],
        '.' => [0, 0, 0, 0, 0, 12, 12],
        '-' => [0, 0, 0, 31, 0, 0, 0],
        '=' => [0, 0, 31, 0, 31, 0, 0],
        'A' => [14, 17, 17, 31, 17, 17, 17],
        'B' => [30, 17, 17, 30, 17, 17, 30],
        'C' => [14, 17, 16, 16, 16, 17, 14],
        'D' => [28, 18, 17, 17, 17, 18, 28],
        'E' => [31, 16, 16, 30, 16, 16, 31],
        'I' => [14, 4, 4, 4, 4, 4, 14],
        'L' => [16, 16, 16, 16, 16, 16, 31],
        'M' => [17, 27, 21, 21, 17, 17, 17],
        'N' => [17, 17, 25, 21, 19, 17, 17],
        'O' => [14, 17, 17, 17, 17, 17, 14],
        'P' => [30, 17, 17, 30, 16, 16, 16],
        'R' => [30, 17, 17, 30, 20, 18, 17],
        'S' => [15, 16, 16, 14, 1, 1, 30],
        'T' => [31, 4, 4, 4, 4, 4, 4],
        'U' => [17, 17, 17, 17, 17, 17, 14],
        'V' => [17, 17, 17, 17, 17, 10, 4],
        'W' => [17, 17, 17, 21, 21, 21, 10],
        _ => return None,
    })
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
