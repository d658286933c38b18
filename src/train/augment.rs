//! Standard image augmentation for training (the baselines' recipe the paper compares
//! against: colour jitter and small random shifts), drawn afresh for every sample of every
//! step from the training seed, so a run is reproducible and independent of the thread count.

use crate::rng::{SplitMix64, mix64};

/// Largest brightness, contrast and saturation change, each a factor in [1 - j, 1 + j].
pub const JITTER: f64 = 0.2;
/// Largest shift, as a share of the input side (4 px at 64 px, DrQ's 4 px at 84).
pub const SHIFT_SHARE: f64 = 1.0 / 16.0;
/// The RNG stream of augmentation draws, apart from the weights' and the shuffles'.
const STREAM: u64 = 0x4155_4700;

/// The largest shift in pixels for an input side.
pub fn max_shift_px(side: usize) -> i64 {
    (side as f64 * SHIFT_SHARE).round() as i64
}

/// The generator for the sample at `position` of the batch of optimiser step `step`.
pub fn sample_rng(seed: u64, step: u64, position: usize) -> SplitMix64 {
    SplitMix64::derive(seed, STREAM ^ mix64(step) ^ mix64(position as u64 ^ 0x5350))
}

/// An augmented copy of `pixels` (`side` x `side` RGB8): shifted by up to
/// [`max_shift_px`] in x and y (edges replicated, so no border carries the shift), then
/// brightness, contrast and saturation each scaled by a factor in [1 - JITTER, 1 + JITTER].
pub fn augmented(pixels: &[u8], side: usize, rng: &mut SplitMix64) -> Vec<u8> {
    let s = max_shift_px(side);
    let draw_shift = |rng: &mut SplitMix64| (rng.next_u64() % (2 * s as u64 + 1)) as i64 - s;
    let dx = draw_shift(rng);
    let dy = draw_shift(rng);
    let brightness = rng.uniform(1.0 - JITTER, 1.0 + JITTER) as f32;
    let contrast = rng.uniform(1.0 - JITTER, 1.0 + JITTER) as f32;
    let saturation = rng.uniform(1.0 - JITTER, 1.0 + JITTER) as f32;
    let last = side as i64 - 1;
    let mut out = vec![0f32; pixels.len()];
    for y in 0..side {
        let sy = (y as i64 + dy).clamp(0, last) as usize;
        for x in 0..side {
            let sx = (x as i64 + dx).clamp(0, last) as usize;
            let (i, j) = (3 * (y * side + x), 3 * (sy * side + sx));
            for c in 0..3 {
                out[i + c] = f32::from(pixels[j + c]) * brightness;
            }
        }
    }
    let grey = |p: &[f32]| 0.299 * p[0] + 0.587 * p[1] + 0.114 * p[2];
    let mean = out.chunks_exact(3).map(grey).sum::<f32>() / (side * side).max(1) as f32;
    for p in out.chunks_exact_mut(3) {
        for v in p.iter_mut() {
            *v = mean + (*v - mean) * contrast;
        }
        let g = grey(p);
        for v in p.iter_mut() {
            *v = g + (*v - g) * saturation;
        }
    }
    out.iter()
        .map(|v| v.round().clamp(0.0, 255.0) as u8)
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn gradient(side: usize) -> Vec<u8> {
        (0..side * side)
            .flat_map(|i| {
                let (x, y) = (i % side, i / side);
                [(x * 4) as u8, (y * 4) as u8, 128]
            })
            .collect()
    }

    #[test]
    fn the_same_seed_step_and_position_give_the_same_image_and_others_differ() {
        let image = gradient(64);
        let a = augmented(&image, 64, &mut sample_rng(7, 3, 1));
        assert_eq!(a, augmented(&image, 64, &mut sample_rng(7, 3, 1)));
        assert_eq!(a.len(), image.len());
        for (seed, step, position) in [(8, 3, 1), (7, 4, 1), (7, 3, 2)] {
            assert_ne!(
                a,
                augmented(&image, 64, &mut sample_rng(seed, step, position))
            );
        }
    }

    #[test]
    fn shifts_stay_within_bounds_and_replicate_edges() {
        // A picture with one bright column: after any shift the column lies within 4 px of
        // where it was, and no black border appears.
        let side = 64;
        let mut image = vec![100u8; side * side * 3];
        for y in 0..side {
            let i = 3 * (y * side + 32);
            image[i..i + 3].copy_from_slice(&[250, 250, 250]);
        }
        for step in 0..50 {
            let out = augmented(&image, side, &mut sample_rng(1, step, 0));
            let row: Vec<u8> = (0..side).map(|x| out[3 * (10 * side + x)]).collect();
            let brightest = (0..side).max_by_key(|&x| row[x]).unwrap();
            assert!(
                (brightest as i64 - 32).abs() <= max_shift_px(side),
                "{brightest}"
            );
            let darkest = *row.iter().min().unwrap();
            assert!(darkest > 50, "no empty border: {row:?}");
        }
    }
}
