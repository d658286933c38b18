//! Camera trajectory files written beside image folders: ORB-SLAM3/UMI
//! `camera_trajectory.csv`, COLMAP `images.txt` and TUM text trajectories, read into
//! `world_from_camera` poses (see `schemas/conventions.md` for each file's convention).

use std::path::{Path, PathBuf};

use nalgebra::Isometry3;
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use super::isometry_from_xyz_quat_xyzw;

/// Which file format a trajectory is in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "kebab-case")]
pub enum TrajectoryFormat {
    /// ORB-SLAM3 / UMI `camera_trajectory.csv`: world_from_camera per frame index, metric.
    OrbSlamCsv,
    /// COLMAP `images.txt`: camera_from_world per image name, unknown scale.
    Colmap,
    /// TUM `timestamp tx ty tz qx qy qz qw`: world_from_camera per time in seconds.
    Tum,
}

impl TrajectoryFormat {
    /// Guesses the format from the file name (`*.csv`, `images.txt`, anything else TUM).
    pub fn from_path(path: &Path) -> TrajectoryFormat {
        let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("");
        if name.ends_with(".csv") {
            TrajectoryFormat::OrbSlamCsv
        } else if name == "images.txt" {
            TrajectoryFormat::Colmap
        } else {
            TrajectoryFormat::Tum
        }
    }
}

/// One pose of a trajectory.
#[derive(Debug, Clone, PartialEq)]
pub struct TrajectoryPose {
    /// The frame index (ORB-SLAM3 `frame_idx`; COLMAP: the number in the image name).
    pub frame_index: Option<u64>,
    /// Time in nanoseconds where the file gives one.
    pub stamp_nanos: Option<u64>,
    pub world_from_camera: Isometry3<f64>,
}

/// A read trajectory: valid poses, and how many rows were marked lost.
#[derive(Debug, Clone, Default)]
pub struct Trajectory {
    pub poses: Vec<TrajectoryPose>,
    pub lost: u64,
}

#[derive(Debug, thiserror::Error)]
pub enum TrajectoryError {
    #[error("cannot read trajectory {}: {source}", path.display())]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{}:{line}: {message}", path.display())]
    Parse {
        path: PathBuf,
        line: usize,
        message: String,
    },
    /// A file keyed by image name (`raw_labels.json`) with a bad entry.
    #[error("{}: key `{key}`: {message}", path.display())]
    Entry {
        path: PathBuf,
        key: String,
        message: String,
    },
}

pub fn read(path: &Path, format: TrajectoryFormat) -> Result<Trajectory, TrajectoryError> {
    let text = std::fs::read_to_string(path).map_err(|source| TrajectoryError::Read {
        path: path.to_path_buf(),
        source,
    })?;
    parse(&text, format).map_err(|(line, message)| TrajectoryError::Parse {
        path: path.to_path_buf(),
        line,
        message,
    })
}

/// Parses trajectory text; errors are (1-based line, message).
pub fn parse(text: &str, format: TrajectoryFormat) -> Result<Trajectory, (usize, String)> {
    match format {
        TrajectoryFormat::OrbSlamCsv => parse_orbslam_csv(text),
        TrajectoryFormat::Colmap => parse_colmap(text),
        TrajectoryFormat::Tum => parse_tum(text),
    }
}

fn numbers(fields: &[&str], line: usize, names: &[&str]) -> Result<Vec<f64>, (usize, String)> {
    fields
        .iter()
        .zip(names)
        .map(|(f, name)| {
            f.trim().parse::<f64>().map_err(|_| {
                (
                    line,
                    format!("`{name}`: expected a number, found `{}`", f.trim()),
                )
            })
        })
        .collect()
}

fn pose(t: [f64; 3], q_xyzw: [f64; 4], line: usize) -> Result<Isometry3<f64>, (usize, String)> {
    isometry_from_xyz_quat_xyzw(t, q_xyzw).ok_or_else(|| {
        (
            line,
            "pose is not finite or its quaternion is zero".to_owned(),
        )
    })
}

fn seconds_to_nanos(secs: f64, line: usize) -> Result<u64, (usize, String)> {
    // Up to the year 2540: beyond that a "timestamp" is surely not seconds since the epoch.
    if (0.0..1.8e10).contains(&secs) {
        Ok((secs * 1e9).round() as u64)
    } else {
        Err((
            line,
            format!("timestamp {secs} is not a time in seconds since the epoch"),
        ))
    }
}

const ORBSLAM_COLUMNS: [&str; 12] = [
    "frame_idx",
    "timestamp",
    "state",
    "is_lost",
    "is_keyframe",
    "x",
    "y",
    "z",
    "q_x",
    "q_y",
    "q_z",
    "q_w",
];

fn parse_orbslam_csv(text: &str) -> Result<Trajectory, (usize, String)> {
    let mut lines = text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty());
    let Some((_, header)) = lines.next() else {
        return Ok(Trajectory::default());
    };
    let columns: Vec<&str> = header.split(',').map(str::trim).collect();
    let mut index = [0usize; 12];
    for (slot, name) in index.iter_mut().zip(ORBSLAM_COLUMNS) {
        *slot = columns.iter().position(|c| *c == name).ok_or_else(|| {
            (
                1,
                format!(
                    "missing column `{name}`; expected {}",
                    ORBSLAM_COLUMNS.join(",")
                ),
            )
        })?;
    }
    let mut trajectory = Trajectory::default();
    for (i, row) in lines {
        let line = i + 1;
        let fields: Vec<&str> = row.split(',').collect();
        if fields.len() != columns.len() {
            return Err((
                line,
                format!("expected {} fields, found {}", columns.len(), fields.len()),
            ));
        }
        let picked: Vec<&str> = index.iter().map(|&c| fields[c]).collect();
        let is_lost = picked[3].trim();
        if matches!(is_lost, "true" | "True" | "1") {
            trajectory.lost += 1;
            continue;
        }
        if !matches!(is_lost, "false" | "False" | "0") {
            return Err((
                line,
                format!("`is_lost`: expected true or false, found `{is_lost}`"),
            ));
        }
        let frame_index = picked[0].trim().parse::<u64>().map_err(|_| {
            (
                line,
                format!(
                    "`frame_idx`: expected a frame number, found `{}`",
                    picked[0].trim()
                ),
            )
        })?;
        let n = numbers(
            &[
                picked[1], picked[5], picked[6], picked[7], picked[8], picked[9], picked[10],
                picked[11],
            ],
            line,
            &["timestamp", "x", "y", "z", "q_x", "q_y", "q_z", "q_w"],
        )?;
        trajectory.poses.push(TrajectoryPose {
            frame_index: Some(frame_index),
            stamp_nanos: Some(seconds_to_nanos(n[0], line)?),
            world_from_camera: pose([n[1], n[2], n[3]], [n[4], n[5], n[6], n[7]], line)?,
        });
    }
    Ok(trajectory)
}

/// The frame number in an image name: `images/00012.jpg` gives 12.
pub fn frame_index_from_name(name: &str) -> Option<u64> {
    let stem = Path::new(name).file_stem()?.to_str()?;
    let digits: String = stem
        .chars()
        .rev()
        .take_while(|c| c.is_ascii_digit())
        .collect::<Vec<_>>()
        .into_iter()
        .rev()
        .collect();
    digits.parse().ok()
}

fn parse_colmap(text: &str) -> Result<Trajectory, (usize, String)> {
    let mut trajectory = Trajectory::default();
    // Image lines and 2D-point lines alternate; a points line may be empty, so count lines
    // after the comments rather than skipping blanks.
    let mut expect_points = false;
    for (i, row) in text.lines().enumerate() {
        let line = i + 1;
        if row.starts_with('#') {
            continue;
        }
        if expect_points {
            expect_points = false;
            continue;
        }
        if row.trim().is_empty() {
            continue;
        }
        let fields: Vec<&str> = row.split_whitespace().collect();
        if fields.len() < 10 {
            return Err((
                line,
                format!(
                    "expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME, found {} fields",
                    fields.len()
                ),
            ));
        }
        let n = numbers(
            &fields[1..8],
            line,
            &["QW", "QX", "QY", "QZ", "TX", "TY", "TZ"],
        )?;
        let camera_from_world = pose([n[4], n[5], n[6]], [n[1], n[2], n[3], n[0]], line)?;
        let name = fields[9..].join(" ");
        trajectory.poses.push(TrajectoryPose {
            frame_index: Some(
                frame_index_from_name(&name)
                    .ok_or_else(|| (line, format!("image name `{name}` has no frame number")))?,
            ),
            stamp_nanos: None,
            world_from_camera: camera_from_world.inverse(),
        });
        expect_points = true;
    }
    trajectory.poses.sort_by_key(|p| p.frame_index);
    Ok(trajectory)
}

fn parse_tum(text: &str) -> Result<Trajectory, (usize, String)> {
    let mut trajectory = Trajectory::default();
    for (i, row) in text.lines().enumerate() {
        let line = i + 1;
        let row = row.trim();
        if row.is_empty() || row.starts_with('#') {
            continue;
        }
        let fields: Vec<&str> = row.split_whitespace().collect();
        if fields.len() != 8 {
            return Err((
                line,
                format!(
                    "expected `timestamp tx ty tz qx qy qz qw`, found {} fields",
                    fields.len()
                ),
            ));
        }
        let n = numbers(
            &fields,
            line,
            &["timestamp", "tx", "ty", "tz", "qx", "qy", "qz", "qw"],
        )?;
        trajectory.poses.push(TrajectoryPose {
            frame_index: None,
            stamp_nanos: Some(seconds_to_nanos(n[0], line)?),
            world_from_camera: pose([n[1], n[2], n[3]], [n[4], n[5], n[6], n[7]], line)?,
        });
    }
    trajectory.poses.sort_by_key(|p| p.stamp_nanos);
    Ok(trajectory)
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;
    use nalgebra::{Point3, UnitQuaternion, Vector3};

    #[test]
    fn orbslam_rows_are_world_from_camera_and_lost_rows_are_counted() {
        let text = "frame_idx,timestamp,state,is_lost,is_keyframe,x,y,z,q_x,q_y,q_z,q_w\n\
                    0,0.0,2,false,true,1.0,2.0,3.0,0.0,0.0,0.0,1.0\n\
                    1,0.0333,2,true,false,0,0,0,0,0,0,1\n\
                    2,0.0667,2,false,false,1.5,2.0,3.0,0.0,0.0,0.7071068,0.7071068\n";
        let t = parse(text, TrajectoryFormat::OrbSlamCsv).unwrap();
        assert_eq!(t.lost, 1);
        assert_eq!(t.poses.len(), 2);
        assert_eq!(t.poses[1].frame_index, Some(2));
        assert_eq!(t.poses[1].stamp_nanos, Some(66_700_000));
        // The camera centre is the translation: world_from_camera maps the origin there.
        let centre = t.poses[1].world_from_camera * Point3::origin();
        assert_relative_eq!(centre, Point3::new(1.5, 2.0, 3.0), epsilon = 1e-12);
    }

    #[test]
    fn colmap_lines_are_camera_from_world_and_get_inverted() {
        // A camera at world (0, 0, -2) looking along +z with no rotation: camera_from_world
        // translates by +2 in z.
        let text = "# Image list with two lines of data per image:\n\
                    #   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n\
                    1 1 0 0 0 0 0 2 1 images/00007.jpg\n\
                    \n\
                    2 1 0 0 0 0 0 3 1 images/00003.jpg\n\
                    100.0 200.0 -1\n";
        let t = parse(text, TrajectoryFormat::Colmap).unwrap();
        assert_eq!(
            t.poses.iter().map(|p| p.frame_index).collect::<Vec<_>>(),
            vec![Some(3), Some(7)]
        );
        let centre = t.poses[1].world_from_camera * Point3::origin();
        assert_relative_eq!(centre, Point3::new(0.0, 0.0, -2.0), epsilon = 1e-12);
    }

    #[test]
    fn colmap_rotation_is_inverted_too() {
        let q = UnitQuaternion::from_axis_angle(&Vector3::y_axis(), 0.5);
        let text = format!(
            "1 {} {} {} {} 0.1 0.2 0.3 1 00001.png\n\n",
            q.w, q.i, q.j, q.k
        );
        let t = parse(&text, TrajectoryFormat::Colmap).unwrap();
        let camera_from_world =
            Isometry3::from_parts(nalgebra::Translation3::new(0.1, 0.2, 0.3), q);
        assert_relative_eq!(
            t.poses[0].world_from_camera.to_homogeneous(),
            camera_from_world.inverse().to_homogeneous(),
            epsilon = 1e-12
        );
    }

    #[test]
    fn tum_is_time_ordered_world_from_camera() {
        let text = "# timestamp tx ty tz qx qy qz qw\n2.0 1 1 1 0 0 0 1\n1.0 0 0 0 0 0 0 1\n";
        let t = parse(text, TrajectoryFormat::Tum).unwrap();
        assert_eq!(t.poses[0].stamp_nanos, Some(1_000_000_000));
        assert_relative_eq!(
            t.poses[1].world_from_camera.translation.vector,
            Vector3::new(1.0, 1.0, 1.0)
        );
    }

    #[test]
    fn malformed_rows_name_the_line_and_field() {
        let err = parse("1.0 0 0 zero 0 0 0 1\n", TrajectoryFormat::Tum).unwrap_err();
        assert_eq!(err, (1, "`tz`: expected a number, found `zero`".to_owned()));
        let err = parse("frame_idx,timestamp\n", TrajectoryFormat::OrbSlamCsv).unwrap_err();
        assert_eq!(err.0, 1);
        assert!(err.1.starts_with("missing column `state`"), "{}", err.1);
        let err = parse("1 0 0 0 0 0 0 0 1 a.jpg\n", TrajectoryFormat::Colmap).unwrap_err();
        assert_eq!(
            err,
            (1, "pose is not finite or its quaternion is zero".to_owned())
        );
    }

    #[test]
    fn frame_numbers_come_from_image_names() {
        assert_eq!(frame_index_from_name("images/00012.jpg"), Some(12));
        assert_eq!(frame_index_from_name("frame_3.png"), Some(3));
        assert_eq!(frame_index_from_name("left.png"), None);
    }
}
