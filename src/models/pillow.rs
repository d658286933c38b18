//! Pillow's `Image.resize` with its default filter (bicubic, a = -0.5) on RGB8, integer for
//! integer: the reference resizes its sampler's input so (`crop_like_dataset`), and a grey
//! level off there moves every later step of the sampler.
//!
//! Pillow (`libImaging/Resample.c`): the filter's support widens by the scale when shrinking
//! (antialiasing); per output pixel the weights are normalised, then rounded to 22-bit fixed
//! point; the horizontal pass runs first and its result is rounded and clipped to 8 bits, then
//! the vertical pass. A pass whose size does not change is skipped.

/// Fixed-point bits of the weights for 8-bit images (Pillow's `PRECISION_BITS`).
const PRECISION_BITS: u32 = 32 - 8 - 2;
/// The bicubic filter's support in input pixels at scale 1.
const SUPPORT: f64 = 2.0;

fn bicubic(x: f64) -> f64 {
    const A: f64 = -0.5;
    let x = x.abs();
    if x < 1.0 {
        ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0
    } else if x < 2.0 {
        (((x - 5.0) * x + 8.0) * x - 4.0) * A
    } else {
        0.0
    }
}

/// For every output pixel of one axis: the first input pixel it reads and its weights.
struct Taps {
    first: Vec<usize>,
    weights: Vec<Vec<i32>>,
}

fn taps(in_size: usize, out_size: usize) -> Taps {
    let scale = in_size as f64 / out_size as f64;
    let filter_scale = scale.max(1.0);
    let support = SUPPORT * filter_scale;
    let mut first = Vec::with_capacity(out_size);
    let mut weights = Vec::with_capacity(out_size);
    for xx in 0..out_size {
        let center = (xx as f64 + 0.5) * scale;
        // `(int)` in C truncates toward zero, as `as` does.
        let min = ((center - support + 0.5) as i64).max(0) as usize;
        let max = ((center + support + 0.5) as i64).min(in_size as i64) as usize;
        let raw: Vec<f64> = (min..max)
            .map(|x| bicubic((x as f64 - center + 0.5) / filter_scale))
            .collect();
        let total: f64 = raw.iter().sum();
        let fixed = raw
            .iter()
            .map(|w| {
                let w = if total == 0.0 { *w } else { w / total };
                let scaled = w * f64::from(1u32 << PRECISION_BITS);
                if w < 0.0 {
                    (scaled - 0.5) as i32
                } else {
                    (scaled + 0.5) as i32
                }
            })
            .collect();
        first.push(min);
        weights.push(fixed);
    }
    Taps { first, weights }
}

fn clip8(sum: i64) -> u8 {
    (sum >> PRECISION_BITS).clamp(0, 255) as u8
}

/// One pass along x (`along_x`) or y of `width` x `height` RGB8 pixels.
fn pass(pixels: &[u8], width: usize, height: usize, to: usize, along_x: bool) -> Vec<u8> {
    let taps = taps(if along_x { width } else { height }, to);
    let (out_w, out_h) = if along_x { (to, height) } else { (width, to) };
    let mut out = vec![0u8; out_w * out_h * 3];
    for y in 0..out_h {
        for x in 0..out_w {
            let (i, fixed) = if along_x { (x, y) } else { (y, x) };
            let first = taps.first[i];
            for c in 0..3 {
                let mut sum: i64 = 1 << (PRECISION_BITS - 1);
                for (k, w) in taps.weights[i].iter().enumerate() {
                    let (sx, sy) = if along_x {
                        (first + k, fixed)
                    } else {
                        (fixed, first + k)
                    };
                    sum += i64::from(pixels[(sy * width + sx) * 3 + c]) * i64::from(*w);
                }
                out[(y * out_w + x) * 3 + c] = clip8(sum);
            }
        }
    }
    out
}

/// `Image.resize((to_w, to_h))` of `width` x `height` RGB8 pixels, as Pillow computes it.
pub fn resize_bicubic(
    pixels: &[u8],
    width: usize,
    height: usize,
    to_w: usize,
    to_h: usize,
) -> Vec<u8> {
    let mut out = pixels.to_vec();
    if to_w != width {
        out = pass(&out, width, height, to_w, true);
    }
    if to_h != height {
        out = pass(&out, to_w, height, to_h, false);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn weights_of_every_output_pixel_sum_to_one_in_fixed_point() {
        for (from, to) in [(240, 360), (480, 360), (360, 256), (7, 3)] {
            for w in taps(from, to).weights {
                let sum: i32 = w.iter().sum();
                assert!(
                    (sum - (1 << PRECISION_BITS)).abs() <= w.len() as i32,
                    "{from}->{to}"
                );
            }
        }
    }

    #[test]
    fn a_flat_image_stays_flat_and_the_same_size_is_untouched() {
        let flat = vec![77u8; 30 * 20 * 3];
        assert!(
            resize_bicubic(&flat, 30, 20, 13, 41)
                .iter()
                .all(|&v| v == 77)
        );
        let ramp: Vec<u8> = (0..30 * 20 * 3).map(|i| (i % 251) as u8).collect();
        assert_eq!(resize_bicubic(&ramp, 30, 20, 30, 20), ramp);
    }
}
