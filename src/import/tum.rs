//! A plain image folder with a TUM trajectory (`timestamp tx ty tz qx qy qz qw`), imported
//! as one MCAP log: every pose of the trajectory at its own time, every image inside the
//! trajectory's time span at the time its name gives.

use std::path::Path;

use super::{ImportError, ImportOptions, ImportSummary, LogBuilder, image_files, stamp_at_rate};
use crate::geometry::trajectory::{self, TrajectoryFormat};

/// The stamp an image's name gives: a time in seconds (`1305031102.175304.png`, the TUM
/// benchmark's naming), else a frame number (`00012.jpg`) at `rate_hz` (none without one:
/// `dmdflow import tum` always passes its `--rate-hz`).
fn image_stamp(path: &Path, rate_hz: Option<f64>) -> Option<u64> {
    let stem = path.file_stem()?.to_str()?;
    if stem.contains('.') {
        let secs: f64 = stem.parse().ok()?;
        return (secs >= 0.0 && secs.is_finite()).then(|| (secs * 1e9).round() as u64);
    }
    let frame = crate::geometry::trajectory::frame_index_from_name(stem)?;
    Some(stamp_at_rate(frame, rate_hz?))
}

pub fn import(
    images: &Path,
    trajectory_path: &Path,
    out: &Path,
    options: &ImportOptions,
) -> Result<ImportSummary, ImportError> {
    let trajectory = trajectory::read(trajectory_path, TrajectoryFormat::Tum)?;
    let mut poses: Vec<(u64, _)> = trajectory
        .poses
        .iter()
        .filter_map(|p| Some((p.stamp_nanos?, p.world_from_camera)))
        .collect();
    poses.sort_by_key(|(t, _)| *t);
    let (Some(first), Some(last)) = (poses.first().map(|p| p.0), poses.last().map(|p| p.0)) else {
        return Err(ImportError::Missing {
            dir: trajectory_path.to_path_buf(),
            expected: "pose in the trajectory".into(),
        });
    };
    let mut frames = Vec::new();
    for path in image_files(images)? {
        let stamp = image_stamp(&path, options.rate_hz)
            .ok_or_else(|| ImportError::ImageName { path: path.clone() })?;
        frames.push((stamp, path));
    }
    frames.sort();
    let total = frames.len();
    // Images the trajectory does not cover would have no pose to interpolate.
    frames.retain(|(t, _)| (first..=last).contains(t));
    let dropped = (total - frames.len()) as u64;
    if frames.is_empty() {
        return Err(ImportError::NothingToWrite {
            dir: images.to_path_buf(),
        });
    }
    let mut log = LogBuilder::create(out, options)?;
    // In time order, poses before the image of the same stamp, so a reader sees each image
    // after the poses that bracket it.
    let mut next_pose = 0;
    for (stamp, path) in &frames {
        while let Some((t, pose)) = poses.get(next_pose)
            && t <= stamp
        {
            log.pose(*t, pose)?;
            next_pose += 1;
        }
        log.image(path, *stamp)?;
    }
    for (t, pose) in &poses[next_pose..] {
        log.pose(*t, pose)?;
    }
    log.commit(dropped, "outside the trajectory's time span")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn image_names_give_seconds_or_frame_numbers() {
        // The same nanoseconds the trajectory parser makes of the same text, so an image and
        // a pose written at one time meet exactly.
        let t = trajectory::parse("1305031102.175304 0 0 0 0 0 0 1\n", TrajectoryFormat::Tum)
            .unwrap()
            .poses[0]
            .stamp_nanos;
        assert_eq!(
            image_stamp(Path::new("rgb/1305031102.175304.png"), Some(10.0)),
            t
        );
        assert_eq!(
            image_stamp(Path::new("00012.jpg"), Some(10.0)),
            Some(1_200_000_000)
        );
        assert_eq!(image_stamp(Path::new("frame.jpg"), Some(10.0)), None);
        assert_eq!(image_stamp(Path::new("00012.jpg"), None), None);
    }
}
