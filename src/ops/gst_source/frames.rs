//! What `gst-source` makes of a GStreamer sample, kept free of GStreamer so it is tested
//! alone: which caps the graph takes (and the frame kind each becomes), raw rows repacked
//! from GStreamer's 4-byte-aligned stride, and a pipeline-clock time put on the wall clock.

use crate::frame::{ImageFormat, PixelFormat};

/// The caps an appsink with none of its own is given, so negotiation picks one the graph
/// takes: JPEG or PNG as they come, or raw pixels in a layout `decode` reads in place.
pub const ACCEPTED_CAPS: &str =
    "image/jpeg; image/png; video/x-raw, format=(string){ RGB, BGR, RGBA, GRAY8 }";

/// What the caps of a sample say its bytes are.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SampleKind {
    Compressed(ImageFormat),
    Raw {
        format: PixelFormat,
        width: u32,
        height: u32,
    },
}

/// Caps the graph cannot take, in words for the error.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("caps `{caps}`: expected {ACCEPTED_CAPS}")]
pub struct UnsupportedCaps {
    pub caps: String,
}

/// The kind of a sample from the name of its caps' first structure (`image/jpeg`), its
/// `format` field and its size (raw only). `caps` is the whole caps as text, for the error.
pub fn sample_kind(
    media: &str,
    format: Option<&str>,
    size: Option<(i32, i32)>,
    caps: &str,
) -> Result<SampleKind, UnsupportedCaps> {
    let unsupported = || UnsupportedCaps {
        caps: caps.to_owned(),
    };
    match media {
        "image/jpeg" => Ok(SampleKind::Compressed(ImageFormat::Jpeg)),
        "image/png" => Ok(SampleKind::Compressed(ImageFormat::Png)),
        "video/x-raw" => {
            let format = match format {
                Some("RGB") => PixelFormat::Rgb8,
                Some("BGR") => PixelFormat::Bgr8,
                Some("RGBA") => PixelFormat::Rgba8,
                Some("GRAY8") => PixelFormat::Mono8,
                _ => return Err(unsupported()),
            };
            let (width, height) = size.ok_or_else(unsupported)?;
            let side = |v: i32| u32::try_from(v).ok().filter(|&v| v > 0);
            match (side(width), side(height)) {
                (Some(width), Some(height)) => Ok(SampleKind::Raw {
                    format,
                    width,
                    height,
                }),
                _ => Err(unsupported()),
            }
        }
        _ => Err(unsupported()),
    }
}

/// The row stride GStreamer gives raw video with no video meta: each row padded to a
/// multiple of 4 bytes (`GST_ROUND_UP_4`), for every format the graph takes.
pub fn default_stride(format: PixelFormat, width: u32) -> usize {
    (width as usize * format.bytes_per_pixel()).div_ceil(4) * 4
}

/// A raw buffer whose size matches neither the tight nor the padded layout.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error(
    "{width}x{height} {format:?} needs {tight} bytes (or {padded} with rows padded to 4 bytes), found {found}"
)]
pub struct RawSizeMismatch {
    pub width: u32,
    pub height: u32,
    pub format: PixelFormat,
    pub tight: usize,
    pub padded: usize,
    pub found: usize,
}

/// How a raw buffer's rows lie: tightly packed (used in place) or padded (repacked).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RawLayout {
    Tight,
    Padded { stride: usize },
}

/// The layout of a raw buffer of `found` bytes.
pub fn raw_layout(
    format: PixelFormat,
    width: u32,
    height: u32,
    found: usize,
) -> Result<RawLayout, RawSizeMismatch> {
    let row = width as usize * format.bytes_per_pixel();
    let stride = default_stride(format, width);
    let tight = row * height as usize;
    let padded = stride * height as usize;
    if found == tight {
        Ok(RawLayout::Tight)
    } else if found == padded {
        Ok(RawLayout::Padded { stride })
    } else {
        Err(RawSizeMismatch {
            width,
            height,
            format,
            tight,
            padded,
            found,
        })
    }
}

/// Rows of `row` bytes taken out of `data` laid at `stride` bytes apart.
pub fn repack(data: &[u8], row: usize, stride: usize) -> Vec<u8> {
    data.chunks(stride)
        .flat_map(|r| &r[..row.min(r.len())])
        .copied()
        .collect()
}

/// How far the wall clock is ahead of the pipeline clock, from one reading of the pipeline
/// clock bracketed by two of the wall clock; None when the bracket is too wide to trust (the
/// thread was preempted between the readings).
pub fn clock_offset(
    wall_before_nanos: u64,
    clock_nanos: u64,
    wall_after_nanos: u64,
) -> Option<i128> {
    let bracket = wall_after_nanos.checked_sub(wall_before_nanos)?;
    if bracket > MAX_BRACKET_NANOS {
        return None;
    }
    let wall = i128::from(wall_before_nanos) + i128::from(bracket / 2);
    Some(wall - i128::from(clock_nanos))
}

/// The widest bracket of an offset reading that is kept: 0.2 ms, far below a frame period.
pub const MAX_BRACKET_NANOS: u64 = 200_000;

/// A time on the pipeline clock put on the wall clock: the clocks tick at the same rate, so
/// the offset between them carries.
pub fn wall_from_clock(clock_time_nanos: u64, offset_nanos: i128) -> u64 {
    // A capture before 1970 cannot happen with a sane clock; 0 says the clocks are broken.
    u64::try_from(i128::from(clock_time_nanos) + offset_nanos).unwrap_or(0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn caps_give_the_frame_kinds_shm_source_gives() {
        assert_eq!(
            sample_kind("image/jpeg", None, None, "image/jpeg"),
            Ok(SampleKind::Compressed(ImageFormat::Jpeg))
        );
        assert_eq!(
            sample_kind("video/x-raw", Some("RGB"), Some((320, 240)), "x"),
            Ok(SampleKind::Raw {
                format: PixelFormat::Rgb8,
                width: 320,
                height: 240
            })
        );
        assert_eq!(
            sample_kind("video/x-raw", Some("GRAY8"), Some((4, 2)), "x").map(|k| matches!(
                k,
                SampleKind::Raw {
                    format: PixelFormat::Mono8,
                    ..
                }
            )),
            Ok(true)
        );
    }

    #[test]
    fn caps_the_graph_cannot_take_say_what_it_expects() {
        let caps = "video/x-raw, format=(string)I420, width=(int)320, height=(int)240";
        let e = sample_kind("video/x-raw", Some("I420"), Some((320, 240)), caps).unwrap_err();
        let text = e.to_string();
        assert!(text.contains("I420"), "{text}");
        assert!(
            text.contains("image/jpeg") && text.contains("RGB"),
            "{text}"
        );
        assert!(sample_kind("audio/x-raw", None, None, "audio/x-raw").is_err());
        assert!(sample_kind("video/x-raw", Some("RGB"), Some((0, 240)), "x").is_err());
        assert!(sample_kind("video/x-raw", Some("RGB"), None, "x").is_err());
    }

    #[test]
    fn padded_rows_are_recognised_and_repacked() {
        // 2x2 RGB: rows of 6 bytes padded to 8.
        assert_eq!(default_stride(PixelFormat::Rgb8, 2), 8);
        assert_eq!(default_stride(PixelFormat::Rgba8, 3), 12);
        assert_eq!(
            raw_layout(PixelFormat::Rgb8, 2, 2, 12),
            Ok(RawLayout::Tight)
        );
        assert_eq!(
            raw_layout(PixelFormat::Rgb8, 2, 2, 16),
            Ok(RawLayout::Padded { stride: 8 })
        );
        let e = raw_layout(PixelFormat::Rgb8, 2, 2, 15).unwrap_err();
        assert_eq!((e.tight, e.padded, e.found), (12, 16, 15));
        let padded = [1, 2, 3, 4, 5, 6, 0, 0, 7, 8, 9, 10, 11, 12, 0, 0];
        assert_eq!(repack(&padded, 6, 8), (1..=12).collect::<Vec<u8>>());
    }

    #[test]
    fn clock_times_carry_the_offset_between_the_clocks() {
        let wall = 1_700_000_000_000_000_000;
        let offset = clock_offset(wall, 10_005_000_000, wall + 2_000).unwrap();
        assert_eq!(offset, i128::from(wall) + 1_000 - 10_005_000_000);
        // Captured 5 ms before the reading on the pipeline clock: 5 ms before it on the wall.
        assert_eq!(
            wall_from_clock(10_000_000_000, offset),
            wall + 1_000 - 5_000_000
        );
        assert_eq!(wall_from_clock(0, -5), 0);
        // A reading the thread was preempted in is not trusted; nor one the wall went back in.
        assert_eq!(clock_offset(wall, 7, wall + MAX_BRACKET_NANOS + 1), None);
        assert_eq!(clock_offset(wall, 7, wall - 1), None);
    }
}
