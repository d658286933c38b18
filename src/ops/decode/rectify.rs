//! `decode`'s fisheye rectification: its parameters checked, the fisheye camera from the
//! node's parameters or a log's `/camera/calibration`, and each image rectified to the
//! pinhole view (`augment::rectify`) before any crop or resize. Kept apart from `decode`'s
//! decoding and resizing.

use bytes::Bytes;

use super::{
    DecodeConfig, DecodeError, MAX_SIDE, REFERENCE_RECTIFIED_FOV_DEG, REFERENCE_RECTIFIED_SIZE,
};
use crate::augment::rectify::{RectifyMap, rectified_pinhole};
use crate::codecs::topics::CALIBRATION_TOPIC;
use crate::frame::{FrameOrigin, Intrinsics};
use crate::geometry::fisheye::{FISHEYE_MODELS, KannalaBrandt};
use crate::operator::{NodeContext, ParamProblem};

/// The problems of the rectification parameters, and whether the calibration reads.
pub fn check_rectify(config: &DecodeConfig, ctx: &NodeContext) -> Vec<ParamProblem> {
    let mut problems = Vec::new();
    let rectifying = config.fisheye.is_some() || config.fisheye_calibration.is_some();
    if config.fisheye.is_some() && config.fisheye_calibration.is_some() {
        problems.push(ParamProblem::new(
            "fisheye",
            "give the fisheye camera either as `fisheye` or as `fisheye_calibration`, not both",
        ));
    }
    if !rectifying && (config.rectified_size.is_some() || config.rectified_fov_deg.is_some()) {
        problems.push(ParamProblem::new(
            "rectified_size",
            "rectified_size and rectified_fov_deg need a fisheye camera (`fisheye` or `fisheye_calibration`)",
        ));
    }
    if let Some([w, h]) = config.rectified_size
        && !((1..=MAX_SIDE).contains(&w) && (1..=MAX_SIDE).contains(&h))
    {
        problems.push(ParamProblem::new(
            "rectified_size",
            format!("sizes must be 1 to {MAX_SIDE}, found [{w}, {h}]"),
        ));
    }
    if let Some(fov) = config.rectified_fov_deg
        && !fov.iter().all(|f| *f > 0.0 && *f < 180.0)
    {
        problems.push(ParamProblem::new(
            "rectified_fov_deg",
            format!("fields of view must lie in (0, 180) degrees, found {fov:?}"),
        ));
    }
    if let Some(f) = &config.fisheye
        && !(f.k[0] > 0.0 && f.k[1] > 0.0 && f.k.iter().chain(&f.d).all(|v| v.is_finite()))
    {
        problems.push(ParamProblem::new(
            "fisheye",
            "k = [fx, fy, cx, cy] needs fx, fy > 0 and every value finite",
        ));
    }
    if problems.is_empty()
        && config.fisheye_calibration.is_some()
        && let Err(e) = rectifier(config, ctx)
    {
        problems.push(ParamProblem::new("fisheye_calibration", e.to_string()));
    }
    problems
}

/// What `decode` rectifies with: the fisheye camera and its source size where known.
#[derive(Debug, Clone, Copy)]
pub struct Rectifier {
    fisheye: KannalaBrandt,
    /// The calibration's image size, which every image must have.
    size: Option<(u32, u32)>,
    out: Intrinsics,
}

pub fn rectifier(
    config: &DecodeConfig,
    ctx: &NodeContext,
) -> Result<Option<Rectifier>, DecodeError> {
    let [w, h] = config.rectified_size.unwrap_or(REFERENCE_RECTIFIED_SIZE);
    let out = rectified_pinhole(
        w,
        h,
        config
            .rectified_fov_deg
            .unwrap_or(REFERENCE_RECTIFIED_FOV_DEG),
    );
    if let Some(f) = config.fisheye {
        return Ok(Some(Rectifier {
            // An OpenCV fisheye calibration, pixel centres at integers.
            fisheye: KannalaBrandt::from_integer_centred(f.k, f.d),
            size: None,
            out,
        }));
    }
    let Some(path) = &config.fisheye_calibration else {
        return Ok(None);
    };
    let path = ctx.resolve(path);
    let (fisheye, size) = read_fisheye_calibration(&path)?;
    Ok(Some(Rectifier {
        fisheye,
        size: Some(size),
        out,
    }))
}

/// The first `/camera/calibration` of an MCAP log, as a fisheye camera and its image size.
pub fn read_fisheye_calibration(
    path: &std::path::Path,
) -> Result<(KannalaBrandt, (u32, u32)), DecodeError> {
    use crate::codecs::Message;
    use crate::mcapio::{LogReader, ReadOptions};
    let bad = |detail: String| DecodeError::FisheyeCalibration {
        path: path.to_path_buf(),
        detail,
    };
    let options = ReadOptions {
        topics: vec![CALIBRATION_TOPIC.to_owned()],
        ..ReadOptions::default()
    };
    let reader = LogReader::open(path, &options).map_err(|e| bad(e.to_string()))?;
    for message in reader {
        let message = message.map_err(|e| bad(e.to_string()))?;
        let Ok(Message::Calibration(c)) = message.message else {
            continue;
        };
        if !FISHEYE_MODELS.contains(&c.distortion_model.as_str()) {
            return Err(bad(format!(
                "topic {}: distortion model `{}` is not a fisheye model (expected one of {})",
                CALIBRATION_TOPIC,
                c.distortion_model,
                FISHEYE_MODELS.join(", ")
            )));
        }
        let [k1, k2, k3, k4] = c.d[..] else {
            return Err(bad(format!(
                "topic {}: a fisheye calibration has 4 coefficients D, found {}",
                CALIBRATION_TOPIC,
                c.d.len()
            )));
        };
        let k = c.integer_centred();
        if !(k.fx > 0.0 && k.fy > 0.0) {
            return Err(bad(format!(
                "K has fx = {}, fy = {}: both must be > 0",
                k.fx, k.fy
            )));
        }
        // The message's K puts pixel centres at integers, as ROS, Foxglove and OpenCV do.
        return Ok((
            KannalaBrandt::from_integer_centred([k.fx, k.fy, k.cx, k.cy], [k1, k2, k3, k4]),
            (c.width, c.height),
        ));
    }
    Err(bad(format!("no message on {}", CALIBRATION_TOPIC)))
}

impl Rectifier {
    /// Rectifies one fisheye image to the pinhole view: the new size, pixels and pinhole
    /// camera. `map` keeps the sampling map for the image size last seen.
    pub fn rectify(
        &self,
        map: &mut Option<RectifyMap>,
        origin: &FrameOrigin,
        width: u32,
        height: u32,
        rgb: Bytes,
    ) -> Result<(u32, u32, Bytes, Intrinsics), DecodeError> {
        if let Some((calib_w, calib_h)) = self.size
            && (calib_w, calib_h) != (width, height)
        {
            return Err(DecodeError::FisheyeSize {
                origin: origin.clone(),
                width,
                height,
                calib_w,
                calib_h,
            });
        }
        let kept = match map.take() {
            Some(m) if (m.src_width, m.src_height) == (width, height) => m,
            _ => RectifyMap::new(&self.fisheye, width, height, self.out),
        };
        let out = kept.apply(&rgb);
        *map = Some(kept);
        Ok((self.out.width, self.out.height, Bytes::from(out), self.out))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn params(text: &str) -> Vec<Option<String>> {
        let config: DecodeConfig = toml::from_str(text).unwrap();
        let ctx = crate::operator::test_context("decode", vec!["compressed"]);
        check_rectify(&config, &ctx)
            .into_iter()
            .map(|p| p.param)
            .collect()
    }

    #[test]
    fn a_rectified_size_without_a_fisheye_camera_is_refused() {
        assert_eq!(
            params("rectified_size = [256, 256]\n"),
            [Some("rectified_size".to_owned())]
        );
    }

    #[test]
    fn a_fisheye_camera_needs_positive_focal_lengths_and_fields_of_view_under_180() {
        let bad = "fisheye = { k = [0.0, 300.0, 320.0, 240.0], d = [0.1, 0.0, 0.0, 0.0] }\n\
                   rectified_fov_deg = [190.0, 90.0]\n";
        assert_eq!(
            params(bad),
            [
                Some("rectified_fov_deg".to_owned()),
                Some("fisheye".to_owned())
            ]
        );
        let good = "fisheye = { k = [300.0, 300.0, 320.0, 240.0], d = [0.1, 0.0, 0.0, 0.0] }\n";
        assert!(params(good).is_empty());
    }

    #[test]
    fn the_fisheye_camera_is_given_one_way_only() {
        let both = "fisheye = { k = [300.0, 300.0, 320.0, 240.0], d = [0.1, 0.0, 0.0, 0.0] }\n\
                    fisheye_calibration = \"log.mcap\"\n";
        assert_eq!(params(both), [Some("fisheye".to_owned())]);
    }
}
