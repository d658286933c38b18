//! Rectifying fisheye images to a pinhole view (the reference rectifies its GoPro frames to
//! 360x360 at 69 degrees before anything else sees them): the pinhole camera, and the map
//! from each of its pixels to where it samples the fisheye image (`geometry::fisheye`).
//! Pixel coordinates follow `schemas/conventions.md`.

use crate::frame::{IntegerCentred, Intrinsics};
use crate::geometry::fisheye::KannalaBrandt;

/// The pinhole camera a fisheye view is rectified to, the reference's: `width x height`
/// pixels with the given horizontal and vertical fields of view, the same optical axis as the
/// fisheye (no rotation), and the principal point the reference gives OpenCV,
/// `(width / 2, height / 2)` with pixel centres at integers (`FisheyeRectConverter`,
/// `data/generate_slam_labels.py:79-90`). That is half a pixel right of and below the image's
/// centre; taken here as the reference wrote it, so our rectified pixels are the reference's.
pub fn rectified_pinhole(width: u32, height: u32, fov_deg: [f64; 2]) -> Intrinsics {
    let focal = |side: u32, fov: f64| f64::from(side) / 2.0 / (fov.to_radians() / 2.0).tan();
    Intrinsics::from_integer_centred(IntegerCentred {
        fx: focal(width, fov_deg[0]),
        fy: focal(height, fov_deg[1]),
        cx: f64::from(width) / 2.0,
        cy: f64::from(height) / 2.0,
        width,
        height,
    })
}

/// Where each pixel of a rectified view samples its fisheye image: computed once per
/// fisheye image size, applied to every frame.
#[derive(Debug, Clone)]
pub struct RectifyMap {
    pub src_width: u32,
    pub src_height: u32,
    pub out: Intrinsics,
    /// Per output pixel, the fisheye sample position (pixel centres at integers), or none
    /// where the ray lands outside the fisheye image.
    samples: Vec<Option<[f64; 2]>>,
}

impl RectifyMap {
    pub fn new(fisheye: &KannalaBrandt, src_width: u32, src_height: u32, out: Intrinsics) -> Self {
        let (sw, sh) = (f64::from(src_width), f64::from(src_height));
        let mut samples = Vec::with_capacity(out.width as usize * out.height as usize);
        for j in 0..out.height {
            for i in 0..out.width {
                let ray = out.ray(f64::from(i) + 0.5, f64::from(j) + 0.5);
                let sample = fisheye.project(&ray).and_then(|[u, v]| {
                    // To sample space, where pixel centres are integers.
                    let (su, sv) = (u - 0.5, v - 0.5);
                    (su >= 0.0 && sv >= 0.0 && su <= sw - 1.0 && sv <= sh - 1.0).then_some([su, sv])
                });
                samples.push(sample);
            }
        }
        RectifyMap {
            src_width,
            src_height,
            out,
            samples,
        }
    }

    /// Rectifies one RGB8 fisheye image of the map's source size (bilinear sampling; pixels
    /// with no source are black).
    pub fn apply(&self, src: &[u8]) -> Vec<u8> {
        let sw = self.src_width as usize;
        let sh = self.src_height as usize;
        let mut rgb = vec![0u8; self.samples.len() * 3];
        for (o, sample) in self.samples.iter().enumerate() {
            let Some([su, sv]) = *sample else {
                continue;
            };
            let (u0, v0) = (su.floor() as usize, sv.floor() as usize);
            let (u1, v1) = ((u0 + 1).min(sw - 1), (v0 + 1).min(sh - 1));
            let (fu, fv) = (su - u0 as f64, sv - v0 as f64);
            let at = |u: usize, v: usize, c: usize| f64::from(src[(v * sw + u) * 3 + c]);
            for c in 0..3 {
                let top = at(u0, v0, c) * (1.0 - fu) + at(u1, v0, c) * fu;
                let bottom = at(u0, v1, c) * (1.0 - fu) + at(u1, v1, c) * fu;
                rgb[o * 3 + c] = (top * (1.0 - fv) + bottom * fv).round().clamp(0.0, 255.0) as u8;
            }
        }
        rgb
    }

    /// Output pixels with a fisheye source.
    pub fn valid_count(&self) -> usize {
        self.samples.iter().filter(|s| s.is_some()).count()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_reference_rectified_camera_has_its_focal_length() {
        // 360 x 360 at 69 degrees: f = 180 / tan(34.5 deg) = 261.9 px, as the reference,
        // and its principal point (180, 180) with OpenCV's pixel centres: (180.5, 180.5) here.
        let k = rectified_pinhole(360, 360, [69.0, 69.0]);
        assert!((k.fx - 261.901).abs() < 1e-3, "{}", k.fx);
        assert_eq!((k.cx, k.cy), (180.5, 180.5));
        let opencv = k.to_integer_centred();
        assert_eq!((opencv.cx, opencv.cy), (180.0, 180.0));
    }
}
