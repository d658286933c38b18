//! The loss curves as a PNG: training loss per step (thin) and per epoch, validation loss per
//! epoch, on a shared linear axis with its range written at the left. Drawn directly with the
//! `image` crate already in the tree: a plotting library would add a font stack for a
//! picture this simple.

use image::{Rgb, RgbImage};

const WIDTH: u32 = 640;
const HEIGHT: u32 = 360;
const MARGIN_LEFT: u32 = 60;
const MARGIN: u32 = 16;
const BACKGROUND: Rgb<u8> = Rgb([255, 255, 255]);
const AXIS: Rgb<u8> = Rgb([60, 60, 60]);
const GRID: Rgb<u8> = Rgb([225, 225, 225]);
const STEP_COLOUR: Rgb<u8> = Rgb([170, 200, 235]);
const TRAIN_COLOUR: Rgb<u8> = Rgb([30, 90, 200]);
const VALIDATION_COLOUR: Rgb<u8> = Rgb([220, 80, 30]);

/// The curves to draw; x is the step count (epoch points sit at the step they ended on).
pub struct Curves<'a> {
    pub step_loss: &'a [f64],
    /// `(step, loss)` at each epoch's end.
    pub train: &'a [(u64, f64)],
    pub validation: &'a [(u64, f64)],
}

/// Renders the curves and writes them as PNG bytes.
pub fn loss_png(curves: &Curves<'_>) -> Result<Vec<u8>, image::ImageError> {
    let mut img = RgbImage::from_pixel(WIDTH, HEIGHT, BACKGROUND);
    let values = curves
        .step_loss
        .iter()
        .copied()
        .chain(curves.train.iter().map(|p| p.1))
        .chain(curves.validation.iter().map(|p| p.1))
        .filter(|v| v.is_finite());
    let (lo, hi) = values.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
        (lo.min(v), hi.max(v))
    });
    let (lo, hi) = if lo.is_finite() && hi > lo {
        (0.0_f64.min(lo), hi)
    } else {
        (0.0, 1.0)
    };
    let steps = (curves.step_loss.len() as u64)
        .max(curves.train.last().map_or(0, |p| p.0))
        .max(curves.validation.last().map_or(0, |p| p.0))
        .max(1);
    let plot = Area {
        x0: MARGIN_LEFT as f64,
        x1: (WIDTH - MARGIN) as f64,
        y0: (HEIGHT - MARGIN - 12) as f64,
        y1: MARGIN as f64 + 12.0,
        steps: steps as f64,
        lo,
        hi,
    };
    for i in 0..=4 {
        let v = lo + (hi - lo) * f64::from(i) / 4.0;
        let y = plot.y(v);
        line(&mut img, (plot.x0, y), (plot.x1, y), GRID);
        text(&mut img, 4, y as i64 - 3, &format!("{v:.3}"), AXIS);
    }
    line(&mut img, (plot.x0, plot.y0), (plot.x1, plot.y0), AXIS);
    line(&mut img, (plot.x0, plot.y0), (plot.x0, plot.y1), AXIS);
    text(
        &mut img,
        plot.x1 as i64 - 60,
        plot.y0 as i64 + 5,
        &format!("{steps} steps"),
        AXIS,
    );
    let step_points: Vec<(f64, f64)> = curves
        .step_loss
        .iter()
        .enumerate()
        .map(|(i, v)| ((i + 1) as f64, *v))
        .collect();
    polyline(&mut img, &plot, &step_points, STEP_COLOUR);
    let epoch = |p: &[(u64, f64)]| p.iter().map(|(s, v)| (*s as f64, *v)).collect::<Vec<_>>();
    polyline(&mut img, &plot, &epoch(curves.train), TRAIN_COLOUR);
    polyline(
        &mut img,
        &plot,
        &epoch(curves.validation),
        VALIDATION_COLOUR,
    );
    legend(
        &mut img,
        (MARGIN_LEFT + 10) as i64,
        MARGIN as i64,
        "train loss",
        TRAIN_COLOUR,
    );
    legend(
        &mut img,
        (MARGIN_LEFT + 130) as i64,
        MARGIN as i64,
        "val loss",
        VALIDATION_COLOUR,
    );
    let mut png = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)?;
    Ok(png)
}

struct Area {
    x0: f64,
    x1: f64,
    y0: f64,
    y1: f64,
    steps: f64,
    lo: f64,
    hi: f64,
}

impl Area {
    fn x(&self, step: f64) -> f64 {
        self.x0 + (self.x1 - self.x0) * (step / self.steps)
    }

    fn y(&self, v: f64) -> f64 {
        self.y0 + (self.y1 - self.y0) * ((v - self.lo) / (self.hi - self.lo))
    }
}

fn polyline(img: &mut RgbImage, area: &Area, points: &[(f64, f64)], colour: Rgb<u8>) {
    let finite: Vec<(f64, f64)> = points
        .iter()
        .filter(|p| p.1.is_finite())
        .map(|&(s, v)| (area.x(s), area.y(v)))
        .collect();
    for pair in finite.windows(2) {
        line(img, pair[0], pair[1], colour);
    }
    // A single point has no segment to draw.
    if let [only] = finite.as_slice() {
        dot(img, *only, colour);
    }
}

fn put(img: &mut RgbImage, x: i64, y: i64, colour: Rgb<u8>) {
    if x >= 0 && y >= 0 && x < i64::from(img.width()) && y < i64::from(img.height()) {
        img.put_pixel(x as u32, y as u32, colour);
    }
}

fn line(img: &mut RgbImage, a: (f64, f64), b: (f64, f64), colour: Rgb<u8>) {
    let n = ((b.0 - a.0).abs().max((b.1 - a.1).abs()).ceil() as i64).max(1);
    for i in 0..=n {
        let t = i as f64 / n as f64;
        put(
            img,
            (a.0 + (b.0 - a.0) * t).round() as i64,
            (a.1 + (b.1 - a.1) * t).round() as i64,
            colour,
        );
    }
}

fn dot(img: &mut RgbImage, (x, y): (f64, f64), colour: Rgb<u8>) {
    for dy in -2..=2 {
        for dx in -2..=2 {
            put(img, x.round() as i64 + dx, y.round() as i64 + dy, colour);
        }
    }
}

fn legend(img: &mut RgbImage, x: i64, y: i64, label: &str, colour: Rgb<u8>) {
    for dy in 0..5 {
        for dx in 0..16 {
            put(img, x + dx, y + dy, colour);
        }
    }
    text(img, x + 20, y, label, AXIS);
}

/// A 3x5 pixel font for the few characters the plot writes.
fn glyph(c: char) -> Option<[u8; 5]> {
    Some(match c {
        '0' => [0b111, 0b101, 0b101, 0b101, 0b111],
        '1' => [0b010, 0b110, 0b010, 0b010, 0b111],
        '2' => [0b111, 0b001, 0b111, 0b100, 0b111],
        '3' => [0b111, 0b001, 0b111, 0b001, 0b111],
        '4' => [0b101, 0b101, 0b111, 0b001, 0b001],
        '5' => [0b111, 0b100, 0b111, 0b001, 0b111],
        '6' => [0b111, 0b100, 0b111, 0b101, 0b111],
        '7' => [0b111, 0b001, 0b010, 0b010, 0b010],
        '8' => [0b111, 0b101, 0b111, 0b101, 0b111],
        '9' => [0b111, 0b101, 0b111, 0b001, 0b111],
        '.' => [0b000, 0b000, 0b000, 0b000, 0b010],
        '-' => [0b000, 0b000, 0b111, 0b000, 0b000],
        'a' => [0b000, 0b111, 0b011, 0b101, 0b111],
        'e' => [0b111, 0b101, 0b111, 0b100, 0b111],
        'i' => [0b010, 0b000, 0b010, 0b010, 0b010],
        'l' => [0b110, 0b010, 0b010, 0b010, 0b111],
        'n' => [0b000, 0b110, 0b101, 0b101, 0b101],
        'o' => [0b000, 0b111, 0b101, 0b101, 0b111],
        'p' => [0b111, 0b101, 0b111, 0b100, 0b100],
        'r' => [0b000, 0b111, 0b100, 0b100, 0b100],
        's' => [0b011, 0b100, 0b010, 0b001, 0b110],
        't' => [0b010, 0b111, 0b010, 0b010, 0b011],
        'v' => [0b000, 0b101, 0b101, 0b101, 0b010],
        ' ' => [0; 5],
        _ => return None,
    })
}

/// Writes `s` at twice the font's size; characters the font lacks are left blank.
fn text(img: &mut RgbImage, x: i64, y: i64, s: &str, colour: Rgb<u8>) {
    for (i, c) in s.chars().enumerate() {
        let Some(rows) = glyph(c) else { continue };
        let cx = x + i as i64 * 8;
        for (row, bits) in rows.iter().enumerate() {
            for col in 0..3 {
                if bits & (0b100 >> col) != 0 {
                    for (dx, dy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                        put(img, cx + col * 2 + dx, y + row as i64 * 2 + dy, colour);
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn curves_are_drawn_in_their_colours() {
        let steps: Vec<f64> = (0..50).map(|i| 1.0 / f64::from(i + 1)).collect();
        let png = loss_png(&Curves {
            step_loss: &steps,
            train: &[(25, 0.2), (50, 0.05)],
            validation: &[(25, 0.3), (50, 0.1)],
        })
        .unwrap();
        let img = image::load_from_memory(&png).unwrap().to_rgb8();
        assert_eq!(img.dimensions(), (WIDTH, HEIGHT));
        let count = |c: Rgb<u8>| img.pixels().filter(|p| **p == c).count();
        assert!(count(TRAIN_COLOUR) > 100, "train curve drawn");
        assert!(count(VALIDATION_COLOUR) > 100, "validation curve drawn");
        assert!(count(STEP_COLOUR) > 50, "per-step curve drawn");
    }
}
