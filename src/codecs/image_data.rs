//! Compressed image data (JPEG, PNG) to tightly packed RGB8 pixels, strictly: a truncated or
//! corrupt image is an error, never a picture padded with grey. Sizes are bounded before any
//! pixel buffer is allocated, so a header that claims 65535 x 65535 pixels costs nothing.
//! And the one encoder back (every JPEG and PNG dmdflow writes: shards, logs, datasets, the
//! simulator's camera).

use zune_core::bytestream::ZCursor;
use zune_core::colorspace::ColorSpace;
use zune_core::options::DecoderOptions;

use crate::frame::ImageFormat;

/// The largest image side decoded: beyond it a header is taken for damage, not a camera.
pub const MAX_DECODED_SIDE: u32 = 16_384;

/// Why image data did not decode.
#[derive(Debug, thiserror::Error)]
pub enum ImageDataError {
    #[error("{0}")]
    Jpeg(String),
    #[error("{0}")]
    Png(String),
    #[error("the header claims {width} x {height} pixels, above the {MAX_DECODED_SIDE} px limit")]
    TooLarge { width: u64, height: u64 },
}

/// Decoded pixels: `width * height * 3` bytes, row-major RGB8.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Rgb8 {
    pub width: u32,
    pub height: u32,
    pub pixels: Vec<u8>,
}

/// Decodes JPEG or PNG data to RGB8; grey and RGBA images are converted.
pub fn decode_rgb8(data: &[u8], format: ImageFormat) -> Result<Rgb8, ImageDataError> {
    match format {
        ImageFormat::Jpeg => decode_jpeg(data),
        ImageFormat::Png => decode_png(data),
    }
}

/// An RGB image (a preview sheet, a plot, a chart) as PNG: the one PNG encoder, as
/// [`encode`] is for frames.
pub fn encode_rgb_png(image: &image::RgbImage) -> Result<Vec<u8>, image::ImageError> {
    encode(
        image.as_raw(),
        image.width(),
        image.height(),
        ImageFormat::Png,
        0,
        false,
    )
}

/// The inverse of decoding, for sinks: tightly packed RGB8 (or, with `grey`, 8-bit grey)
/// pixels to JPEG at `jpeg_quality`, or to PNG.
pub fn encode(
    pixels: &[u8],
    width: u32,
    height: u32,
    format: ImageFormat,
    jpeg_quality: u8,
    grey: bool,
) -> Result<Vec<u8>, image::ImageError> {
    use image::ImageEncoder;
    let colour = if grey {
        image::ExtendedColorType::L8
    } else {
        image::ExtendedColorType::Rgb8
    };
    let mut data = Vec::new();
    let mut cursor = std::io::Cursor::new(&mut data);
    match format {
        ImageFormat::Jpeg => {
            image::codecs::jpeg::JpegEncoder::new_with_quality(&mut cursor, jpeg_quality)
                .write_image(pixels, width, height, colour)?
        }
        ImageFormat::Png => image::codecs::png::PngEncoder::new(&mut cursor)
            .write_image(pixels, width, height, colour)?,
    }
    Ok(data)
}

fn decode_jpeg(data: &[u8]) -> Result<Rgb8, ImageDataError> {
    // Strict mode turns what a lenient decoder would paper over (data that ends before the
    // last scan line, a marker inside the entropy-coded data, a Huffman code that does not
    // exist) into errors.
    let side = MAX_DECODED_SIDE as usize;
    let options = DecoderOptions::default()
        .set_strict_mode(true)
        .set_max_width(side)
        .set_max_height(side)
        .jpeg_set_out_colorspace(ColorSpace::RGB);
    let mut decoder = zune_jpeg::JpegDecoder::new_with_options(ZCursor::new(data), options);
    decoder
        .decode_headers()
        .map_err(|e| ImageDataError::Jpeg(e.to_string()))?;
    let (width, height) = decoder
        .dimensions()
        .ok_or_else(|| ImageDataError::Jpeg("no frame header".into()))?;
    let pixels = decoder
        .decode()
        .map_err(|e| ImageDataError::Jpeg(e.to_string()))?;
    // The entropy-coded data may stop short of EOI yet fill every MCU (a file cut just before
    // its end marker): a complete JPEG ends with EOI, possibly followed by padding.
    if !ends_with_eoi(data) {
        return Err(ImageDataError::Jpeg(
            "the data ends before the end-of-image marker (truncated)".into(),
        ));
    }
    finish(width as u64, height as u64, pixels)
}

/// True when the last marker of the data is EOI (`FF D9`), ignoring trailing zero padding.
fn ends_with_eoi(data: &[u8]) -> bool {
    let end = data.iter().rposition(|&b| b != 0).map_or(0, |i| i + 1);
    data[..end].ends_with(&[0xFF, 0xD9])
}

/// A PNG decoded as it is stored, refusing sides above [`MAX_DECODED_SIDE`] before any
/// pixel is allocated.
fn decode_png_bounded(data: &[u8]) -> Result<image::DynamicImage, ImageDataError> {
    let mut reader =
        image::ImageReader::with_format(std::io::Cursor::new(data), image::ImageFormat::Png);
    let mut limits = image::Limits::default();
    limits.max_image_width = Some(MAX_DECODED_SIDE);
    limits.max_image_height = Some(MAX_DECODED_SIDE);
    reader.limits(limits);
    reader
        .decode()
        .map_err(|e| ImageDataError::Png(e.to_string()))
}

fn decode_png(data: &[u8]) -> Result<Rgb8, ImageDataError> {
    let decoded = decode_png_bounded(data)?.into_rgb8();
    let (width, height) = decoded.dimensions();
    finish(u64::from(width), u64::from(height), decoded.into_raw())
}

/// A 16-bit grey image (a depth PNG): `width * height` values, row-major.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Grey16 {
    pub width: u32,
    pub height: u32,
    pub values: Vec<u16>,
}

/// Decodes a 16-bit greyscale PNG (as ROS's `compressed_depth_image_transport` and depth
/// cameras write depth), strictly and size-bounded like colour. Any other colour type or bit
/// depth is an error: converting 8-bit or colour data to depth would invent units.
pub fn decode_grey16_png(data: &[u8]) -> Result<Grey16, ImageDataError> {
    match decode_png_bounded(data)? {
        image::DynamicImage::ImageLuma16(grey) => Ok(Grey16 {
            width: grey.width(),
            height: grey.height(),
            values: grey.into_raw(),
        }),
        other => Err(ImageDataError::Png(format!(
            "a depth PNG must be 16-bit greyscale, found {:?}",
            other.color()
        ))),
    }
}

fn finish(width: u64, height: u64, pixels: Vec<u8>) -> Result<Rgb8, ImageDataError> {
    let limit = u64::from(MAX_DECODED_SIDE);
    if width == 0 || height == 0 || width > limit || height > limit {
        return Err(ImageDataError::TooLarge { width, height });
    }
    let expected = (width * height * 3) as usize;
    if pixels.len() != expected {
        return Err(ImageDataError::Jpeg(format!(
            "decoded {} bytes for {width} x {height} RGB8, expected {expected}",
            pixels.len()
        )));
    }
    Ok(Rgb8 {
        width: width as u32,
        height: height as u32,
        pixels,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn gradient(width: u32, height: u32) -> Vec<u8> {
        (0..height)
            .flat_map(|v| (0..width).flat_map(move |u| [(u * 7) as u8, (v * 5) as u8, 90]))
            .collect()
    }

    fn encode(pixels: &[u8], width: u32, height: u32, format: ImageFormat) -> Vec<u8> {
        super::encode(pixels, width, height, format, 90, false).unwrap()
    }

    fn jpeg(width: u32, height: u32) -> Vec<u8> {
        encode(&gradient(width, height), width, height, ImageFormat::Jpeg)
    }

    #[test]
    fn a_whole_jpeg_and_png_decode_to_their_size() {
        let j = decode_rgb8(&jpeg(40, 24), ImageFormat::Jpeg).unwrap();
        assert_eq!((j.width, j.height, j.pixels.len()), (40, 24, 40 * 24 * 3));
        let png = encode(&gradient(9, 5), 9, 5, ImageFormat::Png);
        let p = decode_rgb8(&png, ImageFormat::Png).unwrap();
        assert_eq!(p.pixels, gradient(9, 5), "PNG is lossless");
    }

    #[test]
    fn a_jpeg_cut_anywhere_is_an_error() {
        let data = jpeg(64, 48);
        for cut in [
            data.len() / 2,
            data.len() - 40,
            data.len() - 2,
            data.len() - 1,
        ] {
            let err = decode_rgb8(&data[..cut], ImageFormat::Jpeg).unwrap_err();
            assert!(
                matches!(err, ImageDataError::Jpeg(_)),
                "cut at {cut}: {err}"
            );
        }
    }

    #[test]
    fn a_png_cut_in_half_is_an_error() {
        let png = encode(&gradient(32, 32), 32, 32, ImageFormat::Png);
        let err = decode_rgb8(&png[..png.len() / 2], ImageFormat::Png).unwrap_err();
        assert!(matches!(err, ImageDataError::Png(_)), "{err}");
    }

    #[test]
    fn a_header_claiming_a_huge_image_is_refused_before_allocating() {
        // Rewrite the frame header's height and width (SOF0: FF C0, len, precision, h, w).
        let mut data = jpeg(16, 16);
        let sof = data.windows(2).position(|w| w == [0xFF, 0xC0]).unwrap();
        data[sof + 5..sof + 9].copy_from_slice(&[0xFF, 0xFF, 0xFF, 0xFF]);
        assert!(decode_rgb8(&data, ImageFormat::Jpeg).is_err());
    }

    #[test]
    fn trailing_zero_padding_after_eoi_is_accepted() {
        let mut data = jpeg(16, 16);
        data.extend_from_slice(&[0, 0, 0, 0]);
        assert!(decode_rgb8(&data, ImageFormat::Jpeg).is_ok());
    }
}
