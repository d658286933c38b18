//! The loss curves as a PNG: training loss per step (thin) and per epoch, validation loss per
//! epoch, on a shared linear axis with its range written at the left. Drawn with `raster`
//! over the `image` crate already in the tree: a plotting library would add a font stack for
//! a picture this simple.

use image::{Rgb, RgbImage};

use crate::raster;

const WIDTH: u32 = 640;
const HEIGHT: u32 = 360;
const MARGIN_LEFT: u32 = 60;
const MARGIN: u32 = 16;
const BACKGROUND: Rgb<u8> = Rgb([255, 255, 255]);
const AXIS: [u8; 3] = [60, 60, 60];
const GRID: [u8; 3] = [225, 225, 225];
const STEP_COLOUR: [u8; 3] = [170, 200, 235];
const TRAIN_COLOUR: [u8; 3] = [30, 90, 200];
const VALIDATION_COLOUR: [u8; 3] = [220, 80, 30];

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
        raster::thin_line(&mut img, (plot.x0, y), (plot.x1, y), GRID);
        raster::text(&mut img, (4, y as i64 - 3), &format!("{v:.3}"), 1, AXIS);
    }
    raster::thin_line(&mut img, (plot.x0, plot.y0), (plot.x1, plot.y0), AXIS);
    raster::thin_line(&mut img, (plot.x0, plot.y0), (plot.x0, plot.y1), AXIS);
    let label = format!("{steps} steps");
    let label_x = plot.x1 as i64 - raster::text_width(&label, 1);
    raster::text(&mut img, (label_x, plot.y0 as i64 + 5), &label, 1, AXIS);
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
    crate::codecs::image_data::encode_rgb_png(&img)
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

fn polyline(img: &mut RgbImage, area: &Area, points: &[(f64, f64)], colour: [u8; 3]) {
    let finite: Vec<(f64, f64)> = points
        .iter()
        .filter(|p| p.1.is_finite())
        .map(|&(s, v)| (area.x(s), area.y(v)))
        .collect();
    for pair in finite.windows(2) {
        raster::thin_line(img, pair[0], pair[1], colour);
    }
    // A single point has no segment to draw.
    if let [(x, y)] = finite.as_slice() {
        let (x, y) = (x.round() as i64, y.round() as i64);
        raster::fill_rect(img, (x - 2, y - 2), (x + 3, y + 3), colour);
    }
}

fn legend(img: &mut RgbImage, x: i64, y: i64, label: &str, colour: [u8; 3]) {
    raster::fill_rect(img, (x, y), (x + 16, y + 5), colour);
    raster::text(img, (x + 20, y - 1), label, 1, AXIS);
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
        let count = |c: [u8; 3]| img.pixels().filter(|p| p.0 == c).count();
        assert!(count(TRAIN_COLOUR) > 100, "train curve drawn");
        assert!(count(VALIDATION_COLOUR) > 100, "validation curve drawn");
        assert!(count(STEP_COLOUR) > 50, "per-step curve drawn");
    }
}
