//! Depth images as the engine carries them (`schemas/conventions.md`, "Depth"): z-depth along
//! the optical axis in metres as `f32`, `0.0` where the sensor has no reading; and the three
//! things done to one on its way to a colour frame: registration to the colour camera (lift,
//! transform, project, nearest surface wins), nearest-neighbour resampling through the colour
//! image's crop and resize (never averaging across an edge), and the plausibility figures
//! that tell a depth image from a blank or mis-scaled one.

use std::sync::Arc;

use nalgebra::{Isometry3, Point3};

use super::{FrameOrigin, Intrinsics, PixelMap};

/// A depth image: `width * height` z-depths in metres, row-major, 0 = no reading.
#[derive(Debug, Clone)]
pub struct DepthImage {
    pub origin: FrameOrigin,
    /// The depth camera's coordinate frame name, as recorded.
    pub frame_id: Arc<str>,
    pub width: u32,
    pub height: u32,
    /// Shared, so a depth image passed through unchanged is never copied.
    pub metres: Arc<[f32]>,
    /// How this image's pixel coordinates relate to the recorded image's: as recorded, the
    /// identity in the depth camera's own pixels; once registered, in the recorded colour
    /// camera's pixels; once joined to a colour frame, that frame's `from_recorded`.
    pub from_recorded: PixelMap,
}

/// Depth that cannot be brought onto a colour frame's pixels.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DepthMapError {
    #[error(
        "the depth image is {width}x{height} but the colour image's pixels map to recorded pixels up to ({needed_x:.1}, {needed_y:.1}): a depth image of another size needs its own calibration to be registered"
    )]
    Outside {
        width: u32,
        height: u32,
        needed_x: f64,
        needed_y: f64,
    },
    #[error(
        "the depth calibration is for {calib_w}x{calib_h} images, the depth image is {width}x{height}"
    )]
    CalibrationSize {
        width: u32,
        height: u32,
        calib_w: u32,
        calib_h: u32,
    },
    #[error("the depth image was resampled already ({0:?}); only recorded depth is resampled")]
    Resampled(PixelMap),
    #[error("the depth image of {width}x{height} holds {found} values")]
    Length {
        width: u32,
        height: u32,
        found: usize,
    },
}

impl DepthImage {
    fn check_length(&self) -> Result<(), DepthMapError> {
        let expected = self.width as usize * self.height as usize;
        if self.metres.len() != expected {
            return Err(DepthMapError::Length {
                width: self.width,
                height: self.height,
                found: self.metres.len(),
            });
        }
        Ok(())
    }

    /// This depth, in the recorded pixels `from_recorded` maps from, resampled onto an image
    /// of `width x height` whose pixels relate to those recorded pixels by `map`: each output
    /// pixel takes the depth of the recorded pixel under its centre (nearest neighbour: a
    /// value that was measured, never a blend of the two sides of an edge). The same map and
    /// size as this image's pass it through without copying.
    pub fn resampled(
        &self,
        map: PixelMap,
        width: u32,
        height: u32,
    ) -> Result<DepthImage, DepthMapError> {
        self.check_length()?;
        if self.from_recorded != PixelMap::IDENTITY {
            // Only depth in recorded pixels is resampled (pose-join registers, then maps once).
            return Err(DepthMapError::Resampled(self.from_recorded));
        }
        if map == PixelMap::IDENTITY && (width, height) == (self.width, self.height) {
            return Ok(self.clone());
        }
        // Output pixel centre u + 0.5 lies at recorded x = (u + 0.5) / scale + offset.
        let source_index = |i: u32, scale: f64, offset: f64| -> f64 {
            ((f64::from(i) + 0.5) / scale + offset).floor()
        };
        let last_x = source_index(width.saturating_sub(1), map.scale_x, map.offset_x);
        let last_y = source_index(height.saturating_sub(1), map.scale_y, map.offset_y);
        let first_x = source_index(0, map.scale_x, map.offset_x);
        let first_y = source_index(0, map.scale_y, map.offset_y);
        let fits = |first: f64, last: f64, side: u32| first >= 0.0 && last < f64::from(side);
        if !(fits(first_x, last_x, self.width) && fits(first_y, last_y, self.height)) {
            return Err(DepthMapError::Outside {
                width: self.width,
                height: self.height,
                needed_x: last_x + 1.0,
                needed_y: last_y + 1.0,
            });
        }
        // Checked above: every index lies in [0, side).
        let columns: Vec<usize> = (0..width)
            .map(|i| source_index(i, map.scale_x, map.offset_x) as usize)
            .collect();
        let source_width = self.width as usize;
        let mut metres = Vec::with_capacity(width as usize * height as usize);
        for j in 0..height {
            let row = source_index(j, map.scale_y, map.offset_y) as usize * source_width;
            metres.extend(
                columns
                    .iter()
                    .map(|&c| self.metres.get(row + c).copied().unwrap_or(0.0)),
            );
        }
        Ok(DepthImage {
            origin: self.origin.clone(),
            frame_id: self.frame_id.clone(),
            width,
            height,
            metres: metres.into(),
            from_recorded: map,
        })
    }

    /// This depth (recorded by the camera `depth_k`) as the colour camera `colour_k` would
    /// see it, at `colour_k`'s size: every reading is lifted to its 3D point (through the
    /// pixel's centre), moved by `colour_from_depth` and projected; where several land on one
    /// pixel the nearest wins (a z-buffer); pixels no reading reaches are 0 (no reading).
    pub fn registered(
        &self,
        depth_k: &Intrinsics,
        colour_k: &Intrinsics,
        colour_from_depth: &Isometry3<f64>,
    ) -> Result<DepthImage, DepthMapError> {
        self.check_length()?;
        if (depth_k.width, depth_k.height) != (self.width, self.height) {
            return Err(DepthMapError::CalibrationSize {
                width: self.width,
                height: self.height,
                calib_w: depth_k.width,
                calib_h: depth_k.height,
            });
        }
        let (w, h) = (colour_k.width as usize, colour_k.height as usize);
        let mut metres = vec![0.0f32; w * h];
        for (index, &z) in self.metres.iter().enumerate() {
            if z <= 0.0 {
                continue;
            }
            let (i, j) = (index % self.width as usize, index / self.width as usize);
            let ray = depth_k.ray(i as f64 + 0.5, j as f64 + 0.5);
            let p = colour_from_depth * Point3::from(ray * f64::from(z));
            let Some([u, v]) = colour_k.project(&p) else {
                continue;
            };
            if !(u >= 0.0 && v >= 0.0 && u < w as f64 && v < h as f64) {
                continue;
            }
            let z_colour = p.z as f32;
            if let Some(slot) = metres.get_mut(v as usize * w + u as usize)
                && (*slot == 0.0 || z_colour < *slot)
            {
                *slot = z_colour;
            }
        }
        Ok(DepthImage {
            origin: self.origin.clone(),
            frame_id: self.frame_id.clone(),
            width: colour_k.width,
            height: colour_k.height,
            metres: metres.into(),
            from_recorded: PixelMap::IDENTITY,
        })
    }

    /// How many pixels hold a reading, and their median depth (the lower median; None
    /// without readings).
    pub fn readings(&self) -> DepthReadings {
        let mut valid: Vec<f32> = self.metres.iter().copied().filter(|z| *z > 0.0).collect();
        let count = valid.len();
        let median_m = (count > 0).then(|| {
            let middle = (count - 1) / 2;
            let (_, m, _) = valid.select_nth_unstable_by(middle, f32::total_cmp);
            *m
        });
        DepthReadings {
            count,
            total: self.metres.len(),
            median_m,
        }
    }
}

/// What a depth image holds: readings out of pixels, and the median reading.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DepthReadings {
    pub count: usize,
    pub total: usize,
    pub median_m: Option<f32>,
}

#[cfg(test)]
mod tests {
    use super::*;

    fn depth(width: u32, height: u32, metres: Vec<f32>) -> DepthImage {
        DepthImage {
            origin: FrameOrigin {
                log: "t.mcap".into(),
                topic: "/depth".into(),
                sequence: 0,
                stamp_nanos: 0,
            },
            frame_id: "depth".into(),
            width,
            height,
            metres: metres.into(),
            from_recorded: PixelMap::IDENTITY,
        }
    }

    #[test]
    fn an_unchanged_size_passes_the_same_values_through() {
        let d = depth(2, 2, vec![1.0, 2.0, 3.0, 4.0]);
        let same = d.resampled(PixelMap::IDENTITY, 2, 2).unwrap();
        assert!(Arc::ptr_eq(&same.metres, &d.metres));
    }

    #[test]
    fn resizing_takes_the_nearest_reading_and_never_blends_an_edge() {
        // A step edge: 1 m on the left half, 3 m on the right.
        let d = depth(4, 1, vec![1.0, 1.0, 3.0, 3.0]);
        let up = PixelMap {
            scale_x: 2.0,
            ..PixelMap::IDENTITY
        };
        let r = d.resampled(up, 8, 1).unwrap();
        assert_eq!(&r.metres[..], &[1.0, 1.0, 1.0, 1.0, 3.0, 3.0, 3.0, 3.0]);
        assert_eq!(r.from_recorded, up);
        // Shrinking 4 -> 3 samples recorded pixels 0, 2, 3: no 2 m anywhere.
        let down = PixelMap {
            scale_x: 0.75,
            ..PixelMap::IDENTITY
        };
        let r = d.resampled(down, 3, 1).unwrap();
        assert_eq!(&r.metres[..], &[1.0, 3.0, 3.0]);
    }

    #[test]
    fn a_crop_then_resize_follows_the_colour_images_map() {
        // 4x2 ramp, crop the centre 2x2 (offset 1), then double it.
        let d = depth(4, 2, vec![0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8]);
        let map = PixelMap {
            offset_x: 1.0,
            offset_y: 0.0,
            scale_x: 1.0,
            scale_y: 1.0,
        }
        .then(PixelMap {
            offset_x: 0.0,
            offset_y: 0.0,
            scale_x: 2.0,
            scale_y: 2.0,
        });
        let r = d.resampled(map, 4, 4).unwrap();
        assert_eq!(
            &r.metres[..],
            &[
                0.2, 0.2, 0.3, 0.3, 0.2, 0.2, 0.3, 0.3, 0.6, 0.6, 0.7, 0.7, 0.6, 0.6, 0.7, 0.7
            ]
        );
    }

    #[test]
    fn a_map_reaching_outside_the_depth_is_an_error() {
        let d = depth(2, 2, vec![1.0; 4]);
        let e = d.resampled(PixelMap::IDENTITY, 3, 2).unwrap_err();
        assert!(matches!(e, DepthMapError::Outside { width: 2, .. }), "{e}");
        let short = depth(2, 2, vec![1.0; 3]);
        assert!(matches!(
            short.resampled(PixelMap::IDENTITY, 2, 2),
            Err(DepthMapError::Length { found: 3, .. })
        ));
    }

    #[test]
    fn registration_moves_readings_into_the_colour_camera_and_keeps_the_nearest() {
        // A depth camera of half the colour camera's resolution, at the same place: each
        // reading lands on the colour pixel under its centre; the others stay 0.
        let colour = Intrinsics {
            fx: 8.0,
            fy: 8.0,
            cx: 4.0,
            cy: 4.0,
            width: 8,
            height: 8,
        };
        let depth_k = Intrinsics {
            fx: 4.0,
            fy: 4.0,
            cx: 2.0,
            cy: 2.0,
            width: 4,
            height: 4,
        };
        let mut values = vec![0.0f32; 16];
        values[5] = 2.0; // depth pixel (1, 1): centre (1.5, 1.5) -> colour (3, 3)
        let d = depth(4, 4, values);
        let r = d
            .registered(&depth_k, &colour, &Isometry3::identity())
            .unwrap();
        assert_eq!((r.width, r.height), (8, 8));
        let at = |i: usize, j: usize| r.metres[j * 8 + i];
        assert_eq!(at(3, 3), 2.0);
        assert_eq!(r.readings().count, 1);
        // Shifted 0.5 m along the optical axis: the point is 0.5 m further from the colour
        // camera, and two readings on one pixel leave the nearer.
        let behind = Isometry3::translation(0.0, 0.0, 0.5);
        let mut values = vec![0.0f32; 16];
        values[5] = 2.0;
        let r = depth(4, 4, values)
            .registered(&depth_k, &colour, &behind)
            .unwrap();
        let landed: Vec<f32> = r.metres.iter().copied().filter(|z| *z > 0.0).collect();
        assert_eq!(landed, vec![2.5]);
        let mut pair = depth(2, 1, vec![3.0, 1.0]);
        let wide = Intrinsics {
            fx: 1.0,
            fy: 1.0,
            cx: 1.0,
            cy: 0.5,
            width: 2,
            height: 1,
        };
        pair.metres = vec![3.0f32, 1.0].into();
        let one = Intrinsics {
            fx: 0.01,
            fy: 0.01,
            cx: 0.5,
            cy: 0.5,
            width: 1,
            height: 1,
        };
        let r = pair
            .registered(&wide, &one, &Isometry3::identity())
            .unwrap();
        assert_eq!(&r.metres[..], &[1.0], "the nearer surface wins");
        let e = pair
            .registered(&colour, &one, &Isometry3::identity())
            .unwrap_err();
        assert!(matches!(e, DepthMapError::CalibrationSize { .. }), "{e}");
    }

    #[test]
    fn readings_count_and_take_the_lower_median() {
        let d = depth(5, 1, vec![0.0, 4.0, 1.0, 0.0, 2.0]);
        assert_eq!(
            d.readings(),
            DepthReadings {
                count: 3,
                total: 5,
                median_m: Some(2.0)
            }
        );
        assert_eq!(depth(2, 1, vec![0.0, 0.0]).readings().median_m, None);
    }
}
