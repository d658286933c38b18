//! Depth as real logs carry it, to the engine's metres (`schemas/conventions.md`, "Depth"):
//! raw `16UC1` (or `mono16`) words times a scale (RealSense: millimetres, 0.001 m per unit),
//! raw `32FC1` metres (ZED), either byte order and rows padded to `step`; and 16-bit grey PNG
//! in a compressed image, plain or behind the 12-byte header ROS's
//! `compressed_depth_image_transport` writes (`format` "16UC1; compressedDepth png"). NaN,
//! infinities and negative values become 0, no reading.

use super::image_data::{ImageDataError, decode_grey16_png};

/// Depth values of one image in metres, row-major, 0 = no reading.
#[derive(Debug, Clone, PartialEq)]
pub struct DepthPixels {
    pub width: u32,
    pub height: u32,
    pub metres: Vec<f32>,
}

/// Why a message did not give depth.
#[derive(Debug, thiserror::Error)]
pub enum DepthDecodeError {
    #[error(
        "depth encoding `{0}` is not one of 16UC1, mono16 (units times depth_scale) or 32FC1 (metres)"
    )]
    Encoding(String),
    #[error("depth image of {width}x{height} has no pixels")]
    NoPixels { width: u32, height: u32 },
    #[error(
        "{width}x{height} {encoding} depth needs rows of {row} bytes, found step {step} and {found} bytes"
    )]
    Length {
        width: u32,
        height: u32,
        encoding: String,
        row: usize,
        step: usize,
        found: usize,
    },
    #[error("depth PNG: {0}")]
    Png(#[from] ImageDataError),
    #[error(
        "compressed depth format `{0}` is not PNG (16UC1 depth as 16-bit grey PNG, optionally as compressed_depth_image_transport writes it)"
    )]
    Format(String),
    #[error(
        "compressed depth format `{0}`: compressed_depth_image_transport's 32FC1 (quantised inverse depth) is not supported; record 16UC1 or raw 32FC1"
    )]
    QuantisedInverse(String),
    #[error(
        "compressed depth format `{format}` needs a 12-byte compressedDepth header before the PNG, found {found} bytes"
    )]
    Header { format: String, found: usize },
}

/// Metres from a raw depth word; what is not a finite positive depth is no reading.
fn reading(metres: f32) -> f32 {
    if metres.is_finite() && metres > 0.0 {
        metres
    } else {
        0.0
    }
}

/// 16-bit units in metres: the product in f64, rounded once to f32 (1500 mm is 1.5 m, where
/// an f32 product would give 1.5000001).
fn scaled(units: u16, scale: f64) -> f32 {
    reading((f64::from(units) * scale) as f32)
}

/// Raw depth (`sensor_msgs/Image`, `foxglove.RawImage`) to metres. `scale` is the metres per
/// unit of 16-bit encodings; 32FC1 is metres already and takes no scale.
pub fn raw_depth_metres(
    width: u32,
    height: u32,
    encoding: &str,
    is_bigendian: bool,
    step: u32,
    data: &[u8],
    scale: f64,
) -> Result<DepthPixels, DepthDecodeError> {
    let word = match encoding {
        "16UC1" | "mono16" => 2,
        "32FC1" => 4,
        other => return Err(DepthDecodeError::Encoding(other.to_owned())),
    };
    if width == 0 || height == 0 {
        return Err(DepthDecodeError::NoPixels { width, height });
    }
    let row = width as usize * word;
    let step = step as usize;
    if step < row || data.len() < step.saturating_mul(height as usize) {
        return Err(DepthDecodeError::Length {
            width,
            height,
            encoding: encoding.to_owned(),
            row,
            step,
            found: data.len(),
        });
    }
    let mut metres = Vec::with_capacity(width as usize * height as usize);
    // Checked above: `height` rows of `step >= row` bytes are there.
    for r in data.chunks(step).take(height as usize) {
        let r = r.get(..row).unwrap_or_default();
        if word == 2 {
            metres.extend(r.chunks_exact(2).map(|b| {
                let b = [b[0], b[1]];
                let units = if is_bigendian {
                    u16::from_be_bytes(b)
                } else {
                    u16::from_le_bytes(b)
                };
                scaled(units, scale)
            }));
        } else {
            metres.extend(r.chunks_exact(4).map(|b| {
                let b = [b[0], b[1], b[2], b[3]];
                reading(if is_bigendian {
                    f32::from_be_bytes(b)
                } else {
                    f32::from_le_bytes(b)
                })
            }));
        }
    }
    Ok(DepthPixels {
        width,
        height,
        metres,
    })
}

/// The compressedDepth header ROS's `compressed_depth_image_transport` puts before its PNG: a
/// 4-byte format enum and two 4-byte floats of quantisation parameters.
const COMPRESSED_DEPTH_HEADER: usize = 12;

/// A compressed depth image (`sensor_msgs/CompressedImage`, `foxglove.CompressedImage`) to
/// metres: 16-bit grey PNG of units times `scale`.
pub fn compressed_depth_metres(
    format: &str,
    data: &[u8],
    scale: f64,
) -> Result<DepthPixels, DepthDecodeError> {
    let lower = format.to_ascii_lowercase();
    if !lower.contains("png") {
        return Err(DepthDecodeError::Format(format.to_owned()));
    }
    let png = if lower.contains("compresseddepth") {
        if lower.contains("32fc1") {
            return Err(DepthDecodeError::QuantisedInverse(format.to_owned()));
        }
        data.get(COMPRESSED_DEPTH_HEADER..)
            .ok_or_else(|| DepthDecodeError::Header {
                format: format.to_owned(),
                found: data.len(),
            })?
    } else {
        data
    };
    let grey = decode_grey16_png(png)?;
    Ok(DepthPixels {
        width: grey.width,
        height: grey.height,
        metres: grey
            .values
            .iter()
            .map(|&units| scaled(units, scale))
            .collect(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn millimetres_in_either_byte_order_and_padded_rows_become_metres() {
        // 2x2: 1000 mm, 0 (no reading), 65535 mm, 250 mm; rows padded from 4 to 6 bytes.
        let le = [
            0xE8, 0x03, 0, 0, 0xAA, 0xAA, 0xFF, 0xFF, 0xFA, 0x00, 0xAA, 0xAA,
        ];
        let d = raw_depth_metres(2, 2, "16UC1", false, 6, &le, 0.001).unwrap();
        assert_eq!(d.metres, vec![1.0, 0.0, 65.535, 0.25]);
        let be = [0x03, 0xE8, 0, 0, 0xFF, 0xFF, 0x00, 0xFA];
        let d = raw_depth_metres(2, 2, "mono16", true, 4, &be, 0.001).unwrap();
        assert_eq!(d.metres, vec![1.0, 0.0, 65.535, 0.25]);
    }

    #[test]
    fn float_metres_keep_their_value_and_nan_and_inf_are_no_reading() {
        let values = [1.25f32, f32::NAN, f32::INFINITY, -2.0];
        let le: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        let d = raw_depth_metres(4, 1, "32FC1", false, 16, &le, 0.001).unwrap();
        assert_eq!(d.metres, vec![1.25, 0.0, 0.0, 0.0], "32FC1 takes no scale");
        let be: Vec<u8> = values.iter().flat_map(|v| v.to_be_bytes()).collect();
        let d = raw_depth_metres(2, 2, "32FC1", true, 8, &be, 1.0).unwrap();
        assert_eq!(d.metres, vec![1.25, 0.0, 0.0, 0.0]);
    }

    #[test]
    fn other_encodings_and_short_data_are_errors_naming_them() {
        let e = raw_depth_metres(1, 1, "rgb8", false, 3, &[0; 3], 0.001).unwrap_err();
        assert!(e.to_string().contains("`rgb8`"), "{e}");
        let e = raw_depth_metres(2, 2, "16UC1", false, 4, &[0; 7], 0.001).unwrap_err();
        assert!(
            e.to_string()
                .contains("needs rows of 4 bytes, found step 4 and 7 bytes"),
            "{e}"
        );
        assert!(raw_depth_metres(2, 2, "16UC1", false, 3, &[0; 12], 0.001).is_err());
        assert!(raw_depth_metres(0, 2, "16UC1", false, 0, &[], 0.001).is_err());
        assert!(raw_depth_metres(2, 2, "16UC1", false, u32::MAX, &[0; 8], 0.001).is_err());
    }

    fn png16(width: u32, height: u32, values: &[u16]) -> Vec<u8> {
        use image::ImageEncoder;
        // The image crate takes 16-bit samples in native byte order (and writes PNG's big-endian).
        let bytes: Vec<u8> = values.iter().flat_map(|v| v.to_ne_bytes()).collect();
        let mut out = Vec::new();
        image::codecs::png::PngEncoder::new(&mut out)
            .write_image(&bytes, width, height, image::ExtendedColorType::L16)
            .unwrap();
        out
    }

    #[test]
    fn a_16_bit_png_is_depth_with_or_without_the_compressed_depth_header() {
        let png = png16(3, 1, &[0, 1500, 65535]);
        let d = compressed_depth_metres("png", &png, 0.001).unwrap();
        assert_eq!((d.width, d.height), (3, 1));
        assert_eq!(d.metres, vec![0.0, 1.5, 65.535]);
        let mut wrapped = vec![0u8; 12];
        wrapped.extend_from_slice(&png);
        let d = compressed_depth_metres("16UC1; compressedDepth png", &wrapped, 0.001).unwrap();
        assert_eq!(d.metres, vec![0.0, 1.5, 65.535]);
        let e = compressed_depth_metres("32FC1; compressedDepth png", &wrapped, 0.001).unwrap_err();
        assert!(matches!(e, DepthDecodeError::QuantisedInverse(_)), "{e}");
        let e = compressed_depth_metres("jpeg", &png, 0.001).unwrap_err();
        assert!(matches!(e, DepthDecodeError::Format(_)), "{e}");
        // 8-bit grey is not depth.
        let grey8 = super::super::image_data::encode(
            &[1, 2],
            2,
            1,
            crate::frame::ImageFormat::Png,
            0,
            true,
        )
        .unwrap();
        let e = compressed_depth_metres("png", &grey8, 0.001).unwrap_err();
        assert!(e.to_string().contains("16-bit greyscale"), "{e}");
        let e = compressed_depth_metres("png", &png[..png.len() / 2], 0.001).unwrap_err();
        assert!(matches!(e, DepthDecodeError::Png(_)), "{e}");
    }
}
