//! Pixels: any raw layout to tightly packed RGB8 (`decode`, `lerobot-write`, `mcap-sink`),
//! and the crop and resize of RGB8 pixels, shared by `decode` (a model's input size from a
//! camera image) and the policy's preprocessing (the same in training and inference).
//!
//! The resize is `fast_image_resize`'s SIMD bilinear convolution on the image crate's
//! `Triangle` conventions, which it replaced: pixel edges onto pixel edges (output pixel x
//! samples input (x + 0.5) * w / to_w - 0.5), the kernel widened by the scale when shrinking,
//! rounded to the nearest level. On the fixture it is within one grey level of `Triangle`.

use std::cell::RefCell;

use fast_image_resize as fir;

/// Why the resizer refused a buffer (it does not for a buffer of `width * height * 3` bytes
/// and non-zero sizes).
#[derive(Debug, thiserror::Error)]
pub enum ResizeFailed {
    #[error(transparent)]
    Buffer(#[from] fir::ImageBufferError),
    #[error(transparent)]
    Resize(#[from] fir::ResizeError),
}

/// The largest image side an operator makes (`decode`'s sizes, `test-pattern`): beyond it a
/// typo would allocate gigabytes.
pub const MAX_SIDE: u32 = 8192;

/// An image whose pixel buffer does not hold `width * height` pixels of its layout.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{width}x{height} {format:?} needs {expected} bytes, found {found}")]
pub struct WrongSize {
    pub width: u32,
    pub height: u32,
    pub format: super::PixelFormat,
    pub expected: usize,
    pub found: usize,
}

/// The image's pixels as RGB8, converted from its layout; RGB8 input is returned without
/// copying. A buffer of the wrong size is an error, checked without overflow (the sizes may
/// come from a damaged message).
pub fn to_rgb8(image: &super::Image) -> Result<bytes::Bytes, WrongSize> {
    use super::PixelFormat;
    let expected = (image.width as usize)
        .checked_mul(image.height as usize)
        .and_then(|n| n.checked_mul(image.format.bytes_per_pixel()))
        .unwrap_or(usize::MAX);
    if image.pixels.len() != expected {
        return Err(WrongSize {
            width: image.width,
            height: image.height,
            format: image.format,
            expected,
            found: image.pixels.len(),
        });
    }
    let converted = |pixels: Vec<u8>| bytes::Bytes::from(pixels);
    Ok(match image.format {
        PixelFormat::Rgb8 => image.pixels.clone(),
        PixelFormat::Bgr8 => converted(
            image
                .pixels
                .chunks_exact(3)
                .flat_map(|p| [p[2], p[1], p[0]])
                .collect(),
        ),
        PixelFormat::Rgba8 => converted(
            image
                .pixels
                .chunks_exact(4)
                .flat_map(|p| [p[0], p[1], p[2]])
                .collect(),
        ),
        PixelFormat::Mono8 => converted(image.pixels.iter().flat_map(|&v| [v, v, v]).collect()),
    })
}

thread_local! {
    /// One resizer per thread: it keeps its scratch buffers and the CPU's SIMD level between
    /// frames, and every worker has its own.
    static RESIZER: RefCell<fir::Resizer> = RefCell::new(fir::Resizer::new());
}

/// Bilinear resize of `width` x `height` RGB8 pixels to `to_w` x `to_h`.
pub fn resize_rgb8(
    pixels: &[u8],
    width: u32,
    height: u32,
    to_w: u32,
    to_h: u32,
) -> Result<Vec<u8>, ResizeFailed> {
    let source = fir::images::ImageRef::new(width, height, pixels, fir::PixelType::U8x3)?;
    let mut resized = fir::images::Image::new(to_w, to_h, fir::PixelType::U8x3);
    let options = fir::ResizeOptions::new()
        .resize_alg(fir::ResizeAlg::Convolution(fir::FilterType::Bilinear));
    RESIZER.with(|r| r.borrow_mut().resize(&source, &mut resized, &options))?;
    Ok(resized.into_vec())
}

/// The `cw` x `ch` block at (`x0`, `y0`) of RGB8 pixels `width` wide, copied row by row.
/// The caller has checked that the block lies inside the image.
pub fn crop_rgb8(pixels: &[u8], width: u32, x0: u32, y0: u32, cw: u32, ch: u32) -> Vec<u8> {
    let (stride, row) = (width as usize * 3, cw as usize * 3);
    let mut out = Vec::with_capacity(row * ch as usize);
    for y in y0 as usize..(y0 + ch) as usize {
        let start = y * stride + x0 as usize * 3;
        out.extend_from_slice(&pixels[start..start + row]);
    }
    out
}

/// The corner of a `cw` x `ch` block centred in a `width` x `height` image (rounded towards
/// the top left). The caller has checked that the block fits.
pub fn centred_origin(width: u32, height: u32, cw: u32, ch: u32) -> (u32, u32) {
    ((width - cw) / 2, (height - ch) / 2)
}

#[cfg(test)]
mod tests {
    use super::*;
    use image::imageops;

    fn gradient(width: u32, height: u32) -> image::RgbImage {
        image::RgbImage::from_fn(width, height, |u, v| {
            image::Rgb([(u * 7) as u8, (v * 5) as u8, ((u + v) * 3) as u8])
        })
    }

    #[test]
    fn crop_takes_the_block_the_image_crate_takes_and_centred_origin_centres_it() {
        let frame = &gradient(32, 24);
        let (w, h) = frame.dimensions();
        assert_eq!(centred_origin(w, h, h, h), (4, 0));
        assert_eq!(centred_origin(240, 320, 240, 240), (0, 40));
        assert_eq!(centred_origin(7, 7, 7, 7), (0, 0));
        assert_eq!(centred_origin(7, 6, 4, 3), (1, 1));
        let (x0, y0) = centred_origin(w, h, h, h);
        assert_eq!(
            crop_rgb8(frame.as_raw(), w, x0, y0, h, h),
            imageops::crop_imm(frame, x0, y0, h, h)
                .to_image()
                .into_raw()
        );
        assert_eq!(
            crop_rgb8(frame.as_raw(), w, 5, 7, 11, 3),
            imageops::crop_imm(frame, 5, 7, 11, 3).to_image().into_raw()
        );
    }

    #[test]
    fn a_buffer_of_the_wrong_length_is_an_error_not_a_panic() {
        assert!(resize_rgb8(&[0; 11], 2, 2, 4, 4).is_err());
        assert_eq!(resize_rgb8(&[0; 12], 2, 2, 4, 4).unwrap().len(), 48);
    }
}
