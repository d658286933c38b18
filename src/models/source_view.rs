//! How a source view becomes the 256x256 image the encoder takes: the reference's
//! `crop_like_dataset` (its sampler, `sample-imgs-multi.py`), or dmdflow's centre square and
//! bilinear resize (what `decode`'s `crop_square` and `resize` do). A 256x256 view passes
//! unchanged either way.

use std::borrow::Cow;

use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use super::pillow;
use crate::frame::PixelMap;
use crate::frame::pixels::{centred_origin, crop_rgb8, resize_rgb8};

/// The side of the model's input.
/// Image side the view-synthesis models take: every source view is made this size.
pub const IMAGE_SIZE: usize = 256;
const SIDE: usize = IMAGE_SIZE;
/// The reference brings every view to this height before its square crop.
const REFERENCE_HEIGHT: usize = 360;

/// How a view that is not 256x256 is brought to the model's input.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, Serialize, JsonSchema)]
#[serde(rename_all = "kebab-case")]
pub enum SourceResize {
    /// The reference's `crop_like_dataset`: Pillow bicubic to a height of 360, the middle 360
    /// columns, Pillow bicubic to 256x256 (its quirks kept: a view 360 wide is not cropped, so
    /// a view 360 wide but not 360 high is squeezed; a view narrower than 360 after the first
    /// resize is cut as numpy's slicing cuts it).
    #[default]
    ReferenceBicubic,
    /// The centre square of the view (its shorter side), bilinear to 256x256.
    CentreBilinear,
}

/// The model's input made from one view.
#[derive(Debug)]
pub struct SourceView<'a> {
    /// 256x256 RGB8.
    pub rgb: Cow<'a, [u8]>,
    /// Source pixels the input spans vertically, so `focal_y = fy / span_height` (the
    /// reference's `focal_y` is `fy` over the image height it was given).
    pub span_height: u32,
}

/// Why a view cannot become the model's input.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum SourceViewError {
    #[error("{width}x{height} RGB8 needs {expected} bytes, found {found}")]
    Bytes {
        width: u32,
        height: u32,
        found: usize,
        expected: usize,
    },
    #[error(
        "the reference's crop of a {width}x{height} view is empty (columns {start}..{stop} of {resized_width})"
    )]
    EmptyCrop {
        width: u32,
        height: u32,
        resized_width: usize,
        start: usize,
        stop: usize,
    },
    #[error("cannot resize a {width}x{height} view to {SIDE}x{SIDE}: {detail}")]
    Resize {
        width: u32,
        height: u32,
        detail: String,
    },
}

/// numpy's `a[start:stop]` bounds on an axis of `len`: negative ends count from the end, both
/// clamped to the axis.
fn python_slice(start: i64, stop: i64, len: usize) -> (usize, usize) {
    let len = len as i64;
    let clamp = |v: i64| (if v < 0 { v + len } else { v }).clamp(0, len) as usize;
    let (s, e) = (clamp(start), clamp(stop));
    (s, e.max(s))
}

/// The reference's crop in the columns of its first resize: the width after the resize to
/// height 360 and the kept columns `start..stop` of it.
struct ReferenceColumns {
    tall_width: usize,
    start: usize,
    stop: usize,
}

/// `crop_like_dataset`'s geometry for a `w` x `h` view, its quirks kept.
fn reference_columns(w: usize, h: usize) -> ReferenceColumns {
    let tall_width = if h == REFERENCE_HEIGHT {
        w
    } else {
        // Python's `round`: halves to even.
        (w as f64 * (REFERENCE_HEIGHT as f64 / h as f64)).round_ties_even() as usize
    };
    // It tests the width it was given, not the width after the resize.
    let (start, stop) = if w == REFERENCE_HEIGHT {
        (0, tall_width)
    } else {
        // `(width - 360) // 2` floors, also below zero.
        let left = (tall_width as i64 - REFERENCE_HEIGHT as i64).div_euclid(2);
        python_slice(left, left + REFERENCE_HEIGHT as i64, tall_width)
    };
    ReferenceColumns {
        tall_width,
        start,
        stop,
    }
}

impl SourceResize {
    /// Where the model's 256x256 input lies in a `width` x `height` view's pixels, so a
    /// synthesized view can say how its pixels relate to the recorded image's. Resizes map
    /// pixel corners to corners (`u_new = u_old * new / old`), as Pillow's and `decode`'s do.
    pub fn model_pixels(self, width: u32, height: u32) -> PixelMap {
        let (w, h) = (width as usize, height as usize);
        let side = SIDE as f64;
        if (w, h) == (SIDE, SIDE) || w == 0 || h == 0 {
            return PixelMap::IDENTITY;
        }
        match self {
            SourceResize::ReferenceBicubic => {
                let c = reference_columns(w, h);
                let crop_width = (c.stop - c.start).max(1) as f64;
                let tall = PixelMap {
                    scale_x: c.tall_width as f64 / w as f64,
                    scale_y: REFERENCE_HEIGHT as f64 / h as f64,
                    ..PixelMap::IDENTITY
                };
                let crop = PixelMap {
                    offset_x: c.start as f64,
                    ..PixelMap::IDENTITY
                };
                let to_model = PixelMap {
                    scale_x: side / crop_width,
                    scale_y: side / REFERENCE_HEIGHT as f64,
                    ..PixelMap::IDENTITY
                };
                tall.then(crop).then(to_model)
            }
            SourceResize::CentreBilinear => {
                let square = width.min(height);
                let (x0, y0) = centred_origin(width, height, square, square);
                PixelMap {
                    offset_x: f64::from(x0),
                    offset_y: f64::from(y0),
                    scale_x: side / f64::from(square),
                    scale_y: side / f64::from(square),
                }
            }
        }
    }

    /// The model's input from `width` x `height` RGB8 pixels.
    pub fn apply<'a>(
        self,
        rgb: &'a [u8],
        width: u32,
        height: u32,
    ) -> Result<SourceView<'a>, SourceViewError> {
        let (w, h) = (width as usize, height as usize);
        if rgb.len() != w * h * 3 {
            return Err(SourceViewError::Bytes {
                width,
                height,
                found: rgb.len(),
                expected: w * h * 3,
            });
        }
        if (w, h) == (SIDE, SIDE) {
            return Ok(SourceView {
                rgb: Cow::Borrowed(rgb),
                span_height: height,
            });
        }
        match self {
            SourceResize::ReferenceBicubic => reference_crop(rgb, width, height),
            SourceResize::CentreBilinear => {
                let side = width.min(height);
                let (x0, y0) = centred_origin(width, height, side, side);
                let square = crop_rgb8(rgb, width, x0, y0, side, side);
                let resized =
                    resize_rgb8(&square, side, side, SIDE as u32, SIDE as u32).map_err(|e| {
                        SourceViewError::Resize {
                            width,
                            height,
                            detail: e.to_string(),
                        }
                    })?;
                Ok(SourceView {
                    rgb: Cow::Owned(resized),
                    span_height: side,
                })
            }
        }
    }
}

/// `crop_like_dataset`, step for step.
fn reference_crop(rgb: &[u8], width: u32, height: u32) -> Result<SourceView<'_>, SourceViewError> {
    let (w, h) = (width as usize, height as usize);
    let ReferenceColumns {
        tall_width: tall_w,
        start,
        stop,
    } = reference_columns(w, h);
    let tall = if h == REFERENCE_HEIGHT {
        Cow::Borrowed(rgb)
    } else {
        Cow::Owned(pillow::resize_bicubic(rgb, w, h, tall_w, REFERENCE_HEIGHT))
    };
    let (cropped, crop_w) = if w == REFERENCE_HEIGHT {
        (tall, tall_w)
    } else {
        if start == stop {
            return Err(SourceViewError::EmptyCrop {
                width,
                height,
                resized_width: tall_w,
                start,
                stop,
            });
        }
        let block = crop_rgb8(
            &tall,
            tall_w as u32,
            start as u32,
            0,
            (stop - start) as u32,
            REFERENCE_HEIGHT as u32,
        );
        (Cow::Owned(block), stop - start)
    };
    let rgb = pillow::resize_bicubic(&cropped, crop_w, REFERENCE_HEIGHT, SIDE, SIDE);
    Ok(SourceView {
        rgb: Cow::Owned(rgb),
        span_height: height,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ramp(w: usize, h: usize) -> Vec<u8> {
        (0..w * h * 3).map(|i| ((i / 3) % w) as u8).collect()
    }

    /// The centroid (in continuous pixel coordinates) of the pixels brighter than 128.
    fn bright_centroid(rgb: &[u8], w: usize) -> [f64; 2] {
        let (mut su, mut sv, mut n) = (0.0, 0.0, 0.0);
        for (i, px) in rgb.chunks_exact(3).enumerate() {
            if px[0] > 128 {
                su += (i % w) as f64 + 0.5;
                sv += (i / w) as f64 + 0.5;
                n += 1.0;
            }
        }
        [su / n, sv / n]
    }

    #[test]
    fn the_model_pixels_map_says_where_a_source_feature_lands_in_the_models_input() {
        // A bright 8x8 block on black, placed off centre, in views of several shapes.
        for (w, h, bu, bv) in [
            (320, 240, 190, 90),
            (640, 360, 330, 200),
            (360, 200, 150, 60),
        ] {
            let mut rgb = vec![0u8; w * h * 3];
            for v in bv..bv + 8 {
                for u in bu..bu + 8 {
                    rgb[(v * w + u) * 3..][..3].copy_from_slice(&[255, 255, 255]);
                }
            }
            let centre = [bu as f64 + 4.0, bv as f64 + 4.0];
            for resize in [SourceResize::ReferenceBicubic, SourceResize::CentreBilinear] {
                let view = resize.apply(&rgb, w as u32, h as u32).unwrap();
                let map = resize.model_pixels(w as u32, h as u32);
                let expected = [
                    (centre[0] - map.offset_x) * map.scale_x,
                    (centre[1] - map.offset_y) * map.scale_y,
                ];
                let found = bright_centroid(&view.rgb, SIDE);
                assert!(
                    (found[0] - expected[0]).abs() < 0.5 && (found[1] - expected[1]).abs() < 0.5,
                    "{resize:?} {w}x{h}: block at {found:?} in the model's input, the map says {expected:?}"
                );
            }
        }
        assert_eq!(
            SourceResize::ReferenceBicubic.model_pixels(256, 256),
            PixelMap::IDENTITY
        );
    }

    #[test]
    fn a_256_square_view_passes_unchanged_either_way() {
        let rgb = ramp(256, 256);
        for resize in [SourceResize::ReferenceBicubic, SourceResize::CentreBilinear] {
            let view = resize.apply(&rgb, 256, 256).unwrap();
            assert!(matches!(view.rgb, Cow::Borrowed(_)));
            assert_eq!(view.span_height, 256);
        }
    }

    #[test]
    fn every_view_becomes_256_square_and_spans_the_height_it_keeps() {
        for (w, h) in [(320, 240), (640, 360), (360, 200), (240, 320)] {
            let rgb = ramp(w, h);
            let (w, h) = (w as u32, h as u32);
            let reference = SourceResize::ReferenceBicubic.apply(&rgb, w, h).unwrap();
            assert_eq!(
                (reference.rgb.len(), reference.span_height),
                (SIDE * SIDE * 3, h)
            );
            let centre = SourceResize::CentreBilinear.apply(&rgb, w, h).unwrap();
            assert_eq!(
                (centre.rgb.len(), centre.span_height),
                (SIDE * SIDE * 3, w.min(h))
            );
        }
        let e = SourceResize::ReferenceBicubic
            .apply(&[0u8; 5], 2, 2)
            .unwrap_err()
            .to_string();
        assert_eq!(e, "2x2 RGB8 needs 12 bytes, found 5");
    }

    #[test]
    fn numpy_slicing_counts_negative_ends_from_the_end() {
        assert_eq!(python_slice(60, 420, 480), (60, 420));
        // A view 270 wide after the resize: [-45:315] keeps its last 45 columns.
        assert_eq!(python_slice(-45, 315, 270), (225, 270));
        assert_eq!(python_slice(-400, -390, 270), (0, 0));
    }
}
