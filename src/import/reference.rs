//! The reference layout: per trajectory a folder with `images/%05d.jpg`, a camera trajectory
//! (`camera_trajectory.csv` from ORB-SLAM3/UMI, or COLMAP's `sparse/0/images.txt`) and an
//! optional `gripper_state.json`, imported as one MCAP log `OUT/<folder>.mcap`.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use super::{ImportError, ImportOptions, ImportSummary, LogBuilder, image_files, stamp_at_rate};
use crate::codecs::gripper::read_gripper_states;
use crate::geometry::trajectory::{self, TrajectoryFormat, frame_index_from_name};

/// Where the trajectory of a reference folder is, and in which format.
fn trajectory_file(dir: &Path) -> Result<(PathBuf, TrajectoryFormat), ImportError> {
    let csv = dir.join("camera_trajectory.csv");
    if csv.is_file() {
        return Ok((csv, TrajectoryFormat::OrbSlamCsv));
    }
    let colmap = dir.join("sparse/0/images.txt");
    if colmap.is_file() {
        return Ok((colmap, TrajectoryFormat::Colmap));
    }
    Err(ImportError::Missing {
        dir: dir.to_path_buf(),
        expected: "camera_trajectory.csv (ORB-SLAM3/UMI) or sparse/0/images.txt (COLMAP)".into(),
    })
}

/// Imports one trajectory folder to `out_dir/<folder name>.mcap`. A demonstration that fails
/// the quality gates (too many lost frames, too few valid ones) is not written. Images whose
/// frame has no valid pose (lost by the SLAM, or absent from COLMAP's model) are dropped and
/// counted;
/// each written image is stamped with its pose's time (or `frame / rate_hz` where the
/// trajectory has none, as COLMAP's) and carries the gripper state of its frame.
pub fn import(
    dir: &Path,
    out_dir: &Path,
    options: &ImportOptions,
) -> Result<ImportSummary, ImportError> {
    let images_dir = dir.join("images");
    if !images_dir.is_dir() {
        return Err(ImportError::Missing {
            dir: dir.to_path_buf(),
            expected: "images/ folder (images/%05d.jpg)".into(),
        });
    }
    let (trajectory_path, format) = trajectory_file(dir)?;
    let trajectory = trajectory::read(&trajectory_path, format)?;
    let poses: BTreeMap<u64, _> = trajectory
        .poses
        .iter()
        .filter_map(|p| Some((p.frame_index?, p)))
        .collect();
    let gripper_path = dir.join("gripper_state.json");
    let gripper = if gripper_path.is_file() {
        read_gripper_states(&gripper_path)?
    } else {
        BTreeMap::new()
    };

    let mut frames = Vec::new();
    for path in image_files(&images_dir)? {
        let name = path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        let frame = frame_index_from_name(&name)
            .ok_or_else(|| ImportError::ImageName { path: path.clone() })?;
        frames.push((frame, path));
    }
    frames.sort();
    let name = dir.file_name().map_or_else(
        || "trajectory".to_owned(),
        |n| n.to_string_lossy().into_owned(),
    );
    let valid = frames.iter().filter(|(f, _)| poses.contains_key(f)).count() as u64;
    let lost = frames.len() as u64 - valid;
    if valid > 0
        && let Some(why) = options.gates.verdict(valid, lost)
    {
        return Err(ImportError::Rejected {
            dir: dir.to_path_buf(),
            valid,
            lost,
            why,
        });
    }
    let out = out_dir.join(format!("{name}.mcap"));
    let mut log = LogBuilder::create(&out, options)?;
    let mut dropped = 0;
    for (frame, path) in &frames {
        let Some(pose) = poses.get(frame) else {
            dropped += 1;
            continue;
        };
        let stamp = pose
            .stamp_nanos
            .unwrap_or_else(|| stamp_at_rate(*frame, options.rate_hz));
        log.image(path, stamp)?;
        log.pose(stamp, &pose.world_from_camera)?;
        if let Some(state) = gripper.get(frame) {
            // read_gripper_states accepts only 0, 1, -1 and -2.
            log.gripper(stamp, *frame, *state as i8)?;
        }
    }
    if dropped == frames.len() as u64 {
        return Err(ImportError::NothingToWrite {
            dir: dir.to_path_buf(),
        });
    }
    let mut summary = log.commit(dropped, "no valid pose for the frame")?;
    summary.gates = Some(options.gates);
    Ok(summary)
}
