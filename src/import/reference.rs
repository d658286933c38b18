//! The reference layout: per trajectory a folder with `images/%05d.jpg`, the camera poses and
//! an optional `gripper_state.json`, imported as one MCAP log `OUT/<folder>.mcap`. The poses
//! are the reference's own `raw_labels.json` where the folder has one (what its trainer reads),
//! else a camera trajectory: `camera_trajectory.csv` from ORB-SLAM3/UMI, or COLMAP's
//! `sparse/0/images.txt`.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use nalgebra::Isometry3;

use super::{ImportError, ImportOptions, ImportSummary, LogBuilder, image_files, stamp_at_rate};
use crate::codecs::gripper::read_gripper_states;
use crate::geometry::raw_labels;
use crate::geometry::trajectory::{self, TrajectoryFormat, frame_index_from_name};

/// The reference's pose file (`data/generate_slam_labels.py` writes it, `SlamDataset` reads it).
pub const RAW_LABELS: &str = "raw_labels.json";
const ORBSLAM_CSV: &str = "camera_trajectory.csv";
const COLMAP_IMAGES: &str = "sparse/0/images.txt";

/// How far apart `raw_labels.json` and `camera_trajectory.csv` may put one image's camera
/// (translation in the poses' units, rotation in radians) and still hold the same pose: both
/// written from one pose (as `tools/mcap_to_reference.py` does) differ by about 1e-16, a csv
/// of float32 values by about 1e-7; a pose edited in one file moves by far more.
pub const POSE_FILES_TOLERANCE: f64 = 1e-6;

/// One image's pose, and its time where the files give one.
struct Posed {
    stamp_nanos: Option<u64>,
    world_from_camera: Isometry3<f64>,
}

/// A folder's poses by frame number, where they came from, and why an image without one is
/// dropped.
struct Poses {
    by_frame: BTreeMap<u64, Posed>,
    from: String,
    missing: &'static str,
}

/// One image file of `images/`: its frame number (from its name) and its name.
struct ImageFile {
    frame: u64,
    name: String,
    path: PathBuf,
}

/// Where the trajectory of a folder without `raw_labels.json` is, and in which format.
fn trajectory_file(dir: &Path) -> Result<(PathBuf, TrajectoryFormat), ImportError> {
    let csv = dir.join(ORBSLAM_CSV);
    if csv.is_file() {
        return Ok((csv, TrajectoryFormat::OrbSlamCsv));
    }
    let colmap = dir.join(COLMAP_IMAGES);
    if colmap.is_file() {
        return Ok((colmap, TrajectoryFormat::Colmap));
    }
    Err(ImportError::Missing {
        dir: dir.to_path_buf(),
        expected: format!(
            "{RAW_LABELS} (the reference's poses), {ORBSLAM_CSV} (ORB-SLAM3/UMI) or {COLMAP_IMAGES} (COLMAP)"
        ),
    })
}

/// The valid poses of a trajectory file by frame index.
fn trajectory_poses(
    path: &Path,
    format: TrajectoryFormat,
) -> Result<BTreeMap<u64, Posed>, ImportError> {
    Ok(trajectory::read(path, format)?
        .poses
        .into_iter()
        .filter_map(|p| {
            Some((
                p.frame_index?,
                Posed {
                    stamp_nanos: p.stamp_nanos,
                    world_from_camera: p.world_from_camera,
                },
            ))
        })
        .collect())
}

/// The folder's poses. `raw_labels.json` wins where present: it is what the reference trains
/// on, and it is written from the csv, not the other way round. It has no times, so a
/// `camera_trajectory.csv` beside it stamps the frames, once the two are seen to hold the
/// same poses for the same images (else the folder is refused: which one is right cannot be
/// told). COLMAP's `images.txt` beside it is not read: its poses are of another scale.
fn folder_poses(dir: &Path, images: &[ImageFile]) -> Result<Poses, ImportError> {
    let labels_path = dir.join(RAW_LABELS);
    if !labels_path.is_file() {
        let (path, format) = trajectory_file(dir)?;
        return Ok(Poses {
            by_frame: trajectory_poses(&path, format)?,
            from: path
                .strip_prefix(dir)
                .unwrap_or(&path)
                .display()
                .to_string(),
            missing: "no valid pose for the frame",
        });
    }
    let labels = raw_labels::read(&labels_path)?;
    // The reference opens `images/KEY` for every key: a key without its image is a broken
    // folder, not a frame to drop.
    if let Some(key) = labels
        .keys()
        .find(|k| !images.iter().any(|i| &i.name == *k))
    {
        return Err(ImportError::LabelWithoutImage {
            path: labels_path,
            key: key.clone(),
        });
    }
    let mut by_frame: BTreeMap<u64, Posed> = images
        .iter()
        .filter_map(|i| {
            let world_from_camera = *labels.get(&i.name)?;
            Some((
                i.frame,
                Posed {
                    stamp_nanos: None,
                    world_from_camera,
                },
            ))
        })
        .collect();
    let csv = dir.join(ORBSLAM_CSV);
    if !csv.is_file() {
        return Ok(Poses {
            by_frame,
            from: RAW_LABELS.to_owned(),
            missing: "no pose in raw_labels.json",
        });
    }
    let rows = trajectory_poses(&csv, TrajectoryFormat::OrbSlamCsv)?;
    let disagreements: Vec<(String, String)> = images
        .iter()
        .filter_map(|i| {
            disagreement(by_frame.get(&i.frame), rows.get(&i.frame)).map(|d| (i.name.clone(), d))
        })
        .collect();
    if let Some((image, detail)) = disagreements.first() {
        return Err(ImportError::PoseFilesDisagree {
            labels: labels_path,
            trajectory: csv,
            image: image.clone(),
            detail: detail.clone(),
            count: disagreements.len(),
        });
    }
    for (frame, posed) in &mut by_frame {
        posed.stamp_nanos = rows.get(frame).and_then(|r| r.stamp_nanos);
    }
    Ok(Poses {
        by_frame,
        from: format!("{RAW_LABELS}, stamped from {ORBSLAM_CSV}"),
        missing: "no pose in raw_labels.json or camera_trajectory.csv",
    })
}

/// How one image's pose in `raw_labels.json` and in `camera_trajectory.csv` differ, if they do.
fn disagreement(label: Option<&Posed>, row: Option<&Posed>) -> Option<String> {
    match (label, row) {
        (None, None) => None,
        (Some(_), None) => Some(format!(
            "{RAW_LABELS} has its pose, {ORBSLAM_CSV} none (no row, or a lost one)"
        )),
        (None, Some(_)) => Some(format!("{ORBSLAM_CSV} has its pose, {RAW_LABELS} none")),
        (Some(l), Some(r)) => {
            let (a, b) = (&l.world_from_camera, &r.world_from_camera);
            let apart = (a.translation.vector - b.translation.vector).norm();
            let turned = a.rotation.angle_to(&b.rotation);
            (apart > POSE_FILES_TOLERANCE || turned > POSE_FILES_TOLERANCE).then(|| {
                let (p, q) = (a.translation.vector, b.translation.vector);
                format!(
                    "the camera is at ({}, {}, {}) in {RAW_LABELS} and ({}, {}, {}) in {ORBSLAM_CSV}, {apart:.3e} apart and turned {turned:.3e} rad (at most {POSE_FILES_TOLERANCE:e} each)",
                    p.x, p.y, p.z, q.x, q.y, q.z
                )
            })
        }
    }
}

/// Imports one trajectory folder to `out_dir/<folder name>.mcap`. A demonstration that fails
/// the quality gates (too many lost frames, too few valid ones) is not written. Images whose
/// frame has no pose (lost by the SLAM, absent from COLMAP's model or from `raw_labels.json`,
/// as the reference's black-listed frames are) are dropped and counted; each written image is
/// stamped with its pose's time (or `frame / rate_hz` where the files give none, as COLMAP's
/// and `raw_labels.json` do) and carries the gripper state of its frame.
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
    let mut images = Vec::new();
    for path in image_files(&images_dir)? {
        let name = path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        let frame = frame_index_from_name(&name)
            .ok_or_else(|| ImportError::ImageName { path: path.clone() })?;
        images.push(ImageFile { frame, name, path });
    }
    images.sort_by_key(|i| i.frame);
    let poses = folder_poses(dir, &images)?;
    let gripper_path = dir.join("gripper_state.json");
    let gripper = if gripper_path.is_file() {
        read_gripper_states(&gripper_path)?
    } else {
        BTreeMap::new()
    };

    let name = dir.file_name().map_or_else(
        || "trajectory".to_owned(),
        |n| n.to_string_lossy().into_owned(),
    );
    let valid = images
        .iter()
        .filter(|i| poses.by_frame.contains_key(&i.frame))
        .count() as u64;
    let lost = images.len() as u64 - valid;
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
    // Poses without times (raw_labels.json alone, COLMAP) are stamped at the stated rate;
    // with none stated the folder is refused before anything is written.
    let needs_rate = poses.by_frame.values().any(|p| p.stamp_nanos.is_none());
    let rate_hz = match (needs_rate, options.rate_hz) {
        (false, _) => None,
        (true, Some(rate_hz)) => Some(rate_hz),
        (true, None) => {
            return Err(ImportError::RateNeeded {
                dir: dir.to_path_buf(),
                poses_from: poses.from,
            });
        }
    };
    let out = out_dir.join(format!("{name}.mcap"));
    let mut log = LogBuilder::create(&out, options)?;
    let mut dropped = 0;
    for image in &images {
        let Some(pose) = poses.by_frame.get(&image.frame) else {
            dropped += 1;
            continue;
        };
        // needs_rate above saw every pose, so a pose without a time has a rate here.
        let stamp = pose
            .stamp_nanos
            .or_else(|| rate_hz.map(|r| stamp_at_rate(image.frame, r)))
            .ok_or_else(|| ImportError::RateNeeded {
                dir: dir.to_path_buf(),
                poses_from: poses.from.clone(),
            })?;
        log.image(&image.path, stamp)?;
        log.pose(stamp, &pose.world_from_camera)?;
        if let Some(state) = gripper.get(&image.frame) {
            // read_gripper_states accepts only 0, 1, -1 and -2.
            log.gripper(stamp, image.frame, *state as i8)?;
        }
    }
    if dropped == images.len() as u64 {
        return Err(ImportError::NothingToWrite {
            dir: dir.to_path_buf(),
        });
    }
    let mut summary = log.commit(dropped, poses.missing)?;
    summary.gates = Some(options.gates);
    summary.poses_from = Some(match rate_hz {
        Some(rate_hz) => format!("{}, stamped at {rate_hz} Hz (--rate-hz)", poses.from),
        None => poses.from,
    });
    Ok(summary)
}
