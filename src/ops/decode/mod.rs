//! `decode`: compressed images (JPEG, PNG) to RGB8 pixels, raw images in other layouts to
//! RGB8, then an optional centre crop and resize to a model's input size. A truncated or
//! corrupt image is a decode error (`on_error` fails the run or counts a skip), never a frame.
//! Fisheye images are rectified to a pinhole view first, which they carry to `pose-join`.
//! The resize is `frame::pixels::resize_rgb8` (its conventions are written there).

mod rectify;

use std::sync::{Arc, Mutex, PoisonError};

use bytes::Bytes;
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use crate::augment::rectify::RectifyMap;
use crate::codecs::image_data::{ImageDataError, decode_rgb8};
use crate::frame::pixels::{self, ResizeFailed, centred_origin, crop_rgb8, resize_rgb8};
use crate::frame::{Frame, FrameKind, FrameOrigin, Image, ImageFormat, PixelFormat, PixelMap};
use crate::operator::{
    BoxError, Built, NodeContext, OperatorKind, ParamProblem, PerFrame, PerFrameNode, PortSpec,
};
use crate::transport::Emitter;
use rectify::{Rectifier, check_rectify, rectifier};

pub struct Decode;

use crate::frame::pixels::MAX_SIDE;

/// What to do with a frame that does not decode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, Serialize, JsonSchema)]
#[serde(rename_all = "kebab-case")]
pub enum OnError {
    /// Stop the run with an error naming the frame.
    #[default]
    Fail,
    /// Count the frame as skipped (reported; the run exits with code 3) and go on.
    Skip,
}

/// Parameters of `decode`.
#[derive(Debug, Clone, Default, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct DecodeConfig {
    /// Centre crop to [width, height] pixels before resizing; omit for no crop.
    pub crop: Option<[u32; 2]>,
    /// Centre crop to the largest centred square before resizing.
    pub crop_square: bool,
    /// Resize to [width, height] pixels (bilinear); omit to keep the size.
    pub resize: Option<[u32; 2]>,
    pub on_error: OnError,
    /// Rectify fisheye images to a pinhole view (before any crop or resize) with this
    /// Kannala-Brandt / OpenCV fisheye camera, in pixels of the recorded images, as OpenCV
    /// calibrates it (pixel centres at integers).
    pub fisheye: Option<FisheyeParams>,
    /// Or read the fisheye camera from an MCAP log's `/camera/calibration` (usually the log
    /// being read): K and the four coefficients D with distortion model `equidistant`,
    /// `kannala_brandt` or `fisheye` (as `dmdflow import --fisheye` writes it).
    pub fisheye_calibration: Option<std::path::PathBuf>,
    /// Size of the rectified view [width, height] (default the reference's [360, 360]).
    pub rectified_size: Option<[u32; 2]>,
    /// Horizontal and vertical field of view of the rectified view, degrees (default the
    /// reference's [69, 69]).
    pub rectified_fov_deg: Option<[f64; 2]>,
}

/// A fisheye camera as OpenCV's `cv::fisheye` calibrates it: `k = [fx, fy, cx, cy]` in pixels
/// (pixel centres at integers, OpenCV's convention) and `d = [k1, k2, k3, k4]`.
#[derive(Debug, Clone, Copy, Deserialize, Serialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct FisheyeParams {
    pub k: [f64; 4],
    pub d: [f64; 4],
}

/// The reference's rectified GoPro view: 360 x 360 pixels at 69 degrees (f = 261.9 px).
pub const REFERENCE_RECTIFIED_SIZE: [u32; 2] = [360, 360];
pub const REFERENCE_RECTIFIED_FOV_DEG: [f64; 2] = [69.0, 69.0];

impl OperatorKind for Decode {
    type Config = DecodeConfig;
    const NAME: &'static str = "decode";
    const SUMMARY: &'static str =
        "Decodes JPEG/PNG (or converts raw layouts) to RGB8, then centre-crops and resizes.";
    const INPUTS: &'static [PortSpec] = &[
        PortSpec::optional_input(
            "compressed",
            FrameKind::CompressedImage,
            "JPEG or PNG bytes",
        ),
        PortSpec::optional_input(
            "raw",
            FrameKind::Image,
            "raw pixels: rgb8, bgr8, rgba8 or mono8",
        ),
    ];
    const OUTPUTS: &'static [PortSpec] = &[PortSpec::output(
        "image",
        FrameKind::Image,
        "RGB8 pixels, cropped and resized",
    )];

    fn check(config: &Self::Config, ctx: &NodeContext) -> Vec<ParamProblem> {
        let mut problems = Vec::new();
        problems.extend(check_rectify(config, ctx));
        if config.crop.is_some() && config.crop_square {
            problems.push(ParamProblem::new(
                "crop_square",
                "give either crop or crop_square, not both",
            ));
        }
        for (name, size) in [("crop", config.crop), ("resize", config.resize)] {
            if let Some([w, h]) = size
                && !((1..=MAX_SIDE).contains(&w) && (1..=MAX_SIDE).contains(&h))
            {
                problems.push(ParamProblem::new(
                    name,
                    format!("sizes must be 1 to {MAX_SIDE}, found [{w}, {h}]"),
                ));
            }
        }
        problems
    }

    fn build(config: Self::Config, ctx: &NodeContext) -> Result<Built, BoxError> {
        let rectifier = rectifier(&config, ctx)?;
        Ok(Built::PerFrame(PerFrameNode::new(DecodeOperator {
            config,
            rectifier,
            map: Mutex::new(None),
        })))
    }
}

#[derive(Debug, thiserror::Error)]
pub enum DecodeError {
    #[error(transparent)]
    WrongKind(#[from] crate::frame::WrongKind),
    #[error("{} frame {} (topic {}, stamp {} ns) does not decode as {format:?}: {source}", origin.log, origin.sequence, origin.topic, origin.stamp_nanos)]
    Undecodable {
        origin: FrameOrigin,
        format: ImageFormat,
        source: ImageDataError,
    },
    #[error("{} frame {} (topic {}): {size}", origin.log, origin.sequence, origin.topic)]
    WrongSize {
        origin: FrameOrigin,
        size: pixels::WrongSize,
    },
    #[error("fisheye calibration {}: {detail}", path.display())]
    FisheyeCalibration {
        path: std::path::PathBuf,
        detail: String,
    },
    #[error("{} frame {} (topic {}): the {width}x{height} image is not the fisheye calibration's {calib_w}x{calib_h}", origin.log, origin.sequence, origin.topic)]
    FisheyeSize {
        origin: FrameOrigin,
        width: u32,
        height: u32,
        calib_w: u32,
        calib_h: u32,
    },
    #[error("{} frame {} (topic {}): cannot resize to [{to_w}, {to_h}]: {source}", origin.log, origin.sequence, origin.topic)]
    Resize {
        origin: FrameOrigin,
        to_w: u32,
        to_h: u32,
        source: ResizeFailed,
    },
    #[error("{} frame {} (topic {}): crop [{crop_w}, {crop_h}] is larger than the {width}x{height} image", origin.log, origin.sequence, origin.topic)]
    CropTooLarge {
        origin: FrameOrigin,
        crop_w: u32,
        crop_h: u32,
        width: u32,
        height: u32,
    },
}

struct DecodeOperator {
    config: DecodeConfig,
    rectifier: Option<Rectifier>,
    /// The rectification map for the fisheye image size seen so far: a worker takes it out
    /// while it rectifies and puts it back (another worker meanwhile builds its own, the same).
    map: Mutex<Option<RectifyMap>>,
}

/// Converts a raw image to RGB8 (see [`pixels::to_rgb8`]), naming the frame.
fn to_rgb8(image: &Image) -> Result<Bytes, DecodeError> {
    pixels::to_rgb8(image).map_err(|size| DecodeError::WrongSize {
        origin: image.origin.clone(),
        size,
    })
}

impl DecodeOperator {
    /// Crops and resizes; returns the input untouched (no copy) when neither is asked for.
    /// The map says how the output's pixel coordinates relate to the input's.
    fn reshape(
        &self,
        origin: &FrameOrigin,
        width: u32,
        height: u32,
        rgb: Bytes,
    ) -> Result<(u32, u32, Bytes, PixelMap), DecodeError> {
        let crop = match (self.config.crop, self.config.crop_square) {
            (Some([w, h]), _) => Some((w, h)),
            (None, true) => Some((width.min(height), width.min(height))),
            (None, false) => None,
        };
        let resize = self.config.resize.map(|[w, h]| (w, h));
        if crop.is_none_or(|c| c == (width, height)) && resize.is_none_or(|r| r == (width, height))
        {
            return Ok((width, height, rgb, PixelMap::IDENTITY));
        }
        let mut map = PixelMap::IDENTITY;
        // `rgb` has exactly width*height*3 bytes (checked or produced above).
        let (mut bw, mut bh, mut buffer) = (width, height, rgb);
        if let Some((cw, ch)) = crop {
            if cw > width || ch > height {
                return Err(DecodeError::CropTooLarge {
                    origin: origin.clone(),
                    crop_w: cw,
                    crop_h: ch,
                    width,
                    height,
                });
            }
            let (x0, y0) = centred_origin(width, height, cw, ch);
            buffer = Bytes::from(crop_rgb8(&buffer, width, x0, y0, cw, ch));
            (bw, bh) = (cw, ch);
            map = PixelMap {
                offset_x: f64::from(x0),
                offset_y: f64::from(y0),
                scale_x: 1.0,
                scale_y: 1.0,
            };
        }
        if let Some((rw, rh)) = resize
            && (rw, rh) != (bw, bh)
        {
            // Resampling maps pixel edges onto pixel edges: a pure scale about the corner.
            map = map.then(PixelMap {
                offset_x: 0.0,
                offset_y: 0.0,
                scale_x: f64::from(rw) / f64::from(bw),
                scale_y: f64::from(rh) / f64::from(bh),
            });
            let resized =
                resize_rgb8(&buffer, bw, bh, rw, rh).map_err(|source| DecodeError::Resize {
                    origin: origin.clone(),
                    to_w: rw,
                    to_h: rh,
                    source,
                })?;
            (bw, bh, buffer) = (rw, rh, Bytes::from(resized));
        }
        Ok((bw, bh, buffer, map))
    }

    fn decode(&self, frame: &Frame) -> Result<Image, DecodeError> {
        let camera_bytes = match frame {
            Frame::CompressedImage(c) => Some(c.clone()),
            _ => None,
        };
        let (origin, frame_id, width, height, rgb, before) = match frame {
            Frame::CompressedImage(c) => {
                let decoded =
                    decode_rgb8(&c.data, c.format).map_err(|source| DecodeError::Undecodable {
                        origin: c.origin.clone(),
                        format: c.format,
                        source,
                    })?;
                (
                    &c.origin,
                    c.frame_id.clone(),
                    decoded.width,
                    decoded.height,
                    Bytes::from(decoded.pixels),
                    PixelMap::IDENTITY,
                )
            }
            Frame::Image(i) => (
                &i.origin,
                i.frame_id.clone(),
                i.width,
                i.height,
                to_rgb8(i)?,
                i.from_recorded,
            ),
            other => return Err(other.wrong_kind("compressed-image or image").into()),
        };
        let (width, height, rgb, rectified_to) = match self.rectifier {
            Some(r) => {
                let mut map = self
                    .map
                    .lock()
                    .unwrap_or_else(PoisonError::into_inner)
                    .take();
                let rectified = r.rectify(&mut map, origin, width, height, rgb);
                *self.map.lock().unwrap_or_else(PoisonError::into_inner) = map;
                let (w, h, rgb, k) = rectified?;
                (w, h, rgb, Some(k))
            }
            None => (width, height, rgb, None),
        };
        let (width, height, pixels, map) = self.reshape(origin, width, height, rgb)?;
        // The camera's bytes still describe these pixels only where nothing changed them.
        let unchanged = rectified_to.is_none() && map == PixelMap::IDENTITY;
        Ok(Image {
            origin: origin.clone(),
            frame_id,
            width,
            height,
            format: PixelFormat::Rgb8,
            pixels,
            from_recorded: match rectified_to {
                Some(_) => map,
                None => before.then(map),
            },
            rectified_to,
            encoded: camera_bytes.filter(|_| unchanged),
        })
    }
}

/// Per-frame: each frame decodes on its own, so the runtime spreads frames over workers.
impl PerFrame for DecodeOperator {
    type Prepared = ();

    fn process(&self, _port: usize, frame: Frame, out: &mut Emitter) -> Result<(), BoxError> {
        match self.decode(&frame) {
            Ok(image) => out.emit(0, Frame::Image(Arc::new(image)))?,
            Err(e) if self.config.on_error == OnError::Skip => {
                out.skip("undecodable", || e.to_string());
            }
            Err(e) => return Err(e.into()),
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rgb(width: u32, height: u32) -> Image {
        Image {
            origin: FrameOrigin {
                log: "t".into(),
                topic: "t".into(),
                sequence: 0,
                stamp_nanos: 0,
            },
            frame_id: "cam".into(),
            width,
            height,
            format: PixelFormat::Rgb8,
            pixels: Bytes::from(
                (0..width * height * 3)
                    .map(|v| v as u8)
                    .collect::<Vec<u8>>(),
            ),
            from_recorded: PixelMap::IDENTITY,
            rectified_to: None,
            encoded: None,
        }
    }

    #[test]
    fn rgb8_without_crop_or_resize_passes_the_same_memory_through() {
        let op = DecodeOperator {
            config: DecodeConfig::default(),
            rectifier: None,
            map: Mutex::new(None),
        };
        let input = rgb(4, 3);
        let before = input.pixels.as_ptr();
        let out = op.decode(&Frame::Image(Arc::new(input))).unwrap();
        assert_eq!(out.pixels.as_ptr(), before);
    }

    #[test]
    fn centre_crop_takes_the_middle() {
        let op = DecodeOperator {
            config: DecodeConfig {
                crop: Some([2, 1]),
                ..DecodeConfig::default()
            },
            rectifier: None,
            map: Mutex::new(None),
        };
        let input = rgb(4, 3);
        let expected: Vec<u8> = input.pixels[(4 + 1) * 3..(4 + 3) * 3].to_vec();
        let out = op.decode(&Frame::Image(Arc::new(input))).unwrap();
        assert_eq!((out.width, out.height), (2, 1));
        assert_eq!(&out.pixels[..], &expected[..]);
    }

    #[test]
    fn bgr_and_mono_convert_to_rgb() {
        let mut bgr = rgb(1, 1);
        bgr.format = PixelFormat::Bgr8;
        bgr.pixels = Bytes::from_static(&[1, 2, 3]);
        assert_eq!(&to_rgb8(&bgr).unwrap()[..], &[3, 2, 1]);
        let mut mono = rgb(2, 1);
        mono.format = PixelFormat::Mono8;
        mono.pixels = Bytes::from_static(&[7, 9]);
        assert_eq!(&to_rgb8(&mono).unwrap()[..], &[7, 7, 7, 9, 9, 9]);
        mono.pixels = Bytes::from_static(&[7]);
        assert!(matches!(
            to_rgb8(&mono),
            Err(DecodeError::WrongSize {
                size: pixels::WrongSize {
                    expected: 2,
                    found: 1,
                    ..
                },
                ..
            })
        ));
    }
}

#[cfg(test)]
mod resize_tests {
    use super::*;
    use crate::mcapio::testing::{fixture_frames, triangle};
    use image::imageops;

    #[test]
    fn resize_is_within_one_grey_level_of_the_image_crates_triangle_on_the_fixture() {
        let frames = fixture_frames();
        assert!(frames.len() > 50, "{} frames", frames.len());
        // The augmentation's crop and upscale, a change of aspect, and a shrink by 3.3x
        // (where the kernel widens).
        for (crop, (w, h)) in [
            (Some((40, 0, 240, 240)), (256, 256)),
            (None, (256, 256)),
            (None, (96, 72)),
        ] {
            let (mut worst, mut off, mut total) = (0u8, 0usize, 0usize);
            for frame in &frames {
                let source = match crop {
                    Some((x, y, cw, ch)) => imageops::crop_imm(frame, x, y, cw, ch).to_image(),
                    None => frame.clone(),
                };
                let before = triangle(&source, w, h);
                let (sw, sh) = source.dimensions();
                let now = resize_rgb8(source.as_raw(), sw, sh, w, h).unwrap();
                assert_eq!(now.len(), before.len());
                for (a, b) in now.iter().zip(&before) {
                    let d = a.abs_diff(*b);
                    worst = worst.max(d);
                    off += usize::from(d > 0);
                }
                total += now.len();
            }
            assert!(
                worst <= 1,
                "{crop:?} -> {w}x{h}: {worst} grey levels off the Triangle filter"
            );
            // Rounding (fixed point against f32), not a shifted grid: most values agree
            // exactly (about 17% are one level off on the fixture).
            assert!(
                off * 4 < total,
                "{crop:?} -> {w}x{h}: {off} of {total} differ"
            );
        }
    }

    #[test]
    fn crop_then_resize_matches_cropping_first_with_the_image_crate() {
        let frame = &fixture_frames()[10];
        let op = DecodeOperator {
            config: DecodeConfig {
                crop_square: true,
                resize: Some([256, 256]),
                ..DecodeConfig::default()
            },
            rectifier: None,
            map: Mutex::new(None),
        };
        let origin = FrameOrigin {
            log: "t".into(),
            topic: "t".into(),
            sequence: 0,
            stamp_nanos: 0,
        };
        let (w, h, pixels, map) = op
            .reshape(&origin, 320, 240, Bytes::from(frame.as_raw().clone()))
            .unwrap();
        assert_eq!((w, h), (256, 256));
        let square = imageops::crop_imm(frame, 40, 0, 240, 240).to_image();
        let before = triangle(&square, 256, 256);
        assert!(pixels.iter().zip(&before).all(|(a, b)| a.abs_diff(*b) <= 1));
        assert_eq!((map.offset_x, map.offset_y), (40.0, 0.0));
        assert_eq!(map.scale_x, 256.0 / 240.0);
    }
}
