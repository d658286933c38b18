//! Turns a recorder log (`dmdflow sim record`) into a reference-layout trajectory folder:
//! `images/%05d.jpg` (the log's JPEG bytes as they are), `camera_trajectory.csv` in the
//! ORB-SLAM3/UMI columns or COLMAP's `sparse/0/images.txt`, `gripper_state.json`, and on
//! request the reference's `raw_labels.json`, so the importer can be checked against the poses
//! and images it came from.

use std::collections::BTreeSet;
use std::fmt::Write as _;
use std::path::Path;

use dmdflow::codecs::Message;
use dmdflow::mcapio::{LogReader, ReadOptions};
use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};

/// One frame of the recorder log.
pub struct LogFrame {
    pub stamp_nanos: u64,
    pub jpeg: Vec<u8>,
    pub world_from_camera: Isometry3<f64>,
}

/// Images and poses of a recorder log, paired by stamp, in order.
pub fn log_frames(log: &Path) -> Vec<LogFrame> {
    let options = ReadOptions {
        topics: vec!["/camera/image".into(), "/camera/pose".into()],
        ..ReadOptions::default()
    };
    let reader = LogReader::open(log, &options).expect("open the recorder log");
    let mut images = Vec::new();
    let mut poses = Vec::new();
    for m in reader {
        match m.expect("read").message.expect("decode") {
            Message::CompressedImage(i) => images.push((i.stamp_nanos, i.data)),
            Message::Pose(p) => {
                let [x, y, z, w] = p.rotation_xyzw;
                let q = UnitQuaternion::new_unchecked(Quaternion::new(w, x, y, z));
                let t = Translation3::new(p.translation[0], p.translation[1], p.translation[2]);
                poses.push((p.stamp_nanos, Isometry3::from_parts(t, q)));
            }
            _ => {}
        }
    }
    assert_eq!(images.len(), poses.len());
    images
        .into_iter()
        .zip(poses)
        .map(|((stamp_nanos, jpeg), (pose_stamp, world_from_camera))| {
            assert_eq!(stamp_nanos, pose_stamp);
            LogFrame {
                stamp_nanos,
                jpeg,
                world_from_camera,
            }
        })
        .collect()
}

/// Which trajectory file the folder gets.
#[derive(Clone, Copy, PartialEq, Eq, Debug)]
pub enum Layout {
    OrbSlamCsv,
    Colmap,
}

/// The gripper state the folder gives frame `k` of `n`: open, closing at the middle, then
/// closed.
pub fn gripper_state(k: usize, n: usize) -> i8 {
    match k.cmp(&(n / 2)) {
        std::cmp::Ordering::Less => 0,
        std::cmp::Ordering::Equal => -1,
        std::cmp::Ordering::Greater => 1,
    }
}

/// Writes the folder; frames in `lost` are marked lost (csv) or left out of the model
/// (COLMAP). Floats are written with Rust's shortest round-trip form, so they read back
/// exactly.
pub fn write(frames: &[LogFrame], dir: &Path, layout: Layout, lost: &BTreeSet<usize>) {
    let images = dir.join("images");
    std::fs::create_dir_all(&images).unwrap();
    for (k, f) in frames.iter().enumerate() {
        std::fs::write(images.join(format!("{k:05}.jpg")), &f.jpeg).unwrap();
    }
    match layout {
        Layout::OrbSlamCsv => {
            let mut csv = String::from(
                "frame_idx,timestamp,state,is_lost,is_keyframe,x,y,z,q_x,q_y,q_z,q_w\n",
            );
            for (k, f) in frames.iter().enumerate() {
                let secs = f.stamp_nanos as f64 / 1e9;
                if lost.contains(&k) {
                    writeln!(csv, "{k},{secs},1,true,false,0,0,0,0,0,0,1").unwrap();
                    continue;
                }
                let t = f.world_from_camera.translation.vector;
                let q = f.world_from_camera.rotation.coords;
                writeln!(
                    csv,
                    "{k},{secs},2,false,false,{},{},{},{},{},{},{}",
                    t.x, t.y, t.z, q.x, q.y, q.z, q.w
                )
                .unwrap();
            }
            std::fs::write(dir.join("camera_trajectory.csv"), csv).unwrap();
        }
        Layout::Colmap => {
            let sparse = dir.join("sparse/0");
            std::fs::create_dir_all(&sparse).unwrap();
            let mut text = String::from(
                "# Image list with two lines of data per image:\n#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n#   POINTS2D[] as (X, Y, POINT3D_ID)\n",
            );
            for (k, f) in frames.iter().enumerate() {
                if lost.contains(&k) {
                    continue;
                }
                let camera_from_world = f.world_from_camera.inverse();
                let t = camera_from_world.translation.vector;
                let q = camera_from_world.rotation.coords;
                writeln!(
                    text,
                    "{} {} {} {} {} {} {} {} 1 {k:05}.jpg\n",
                    k + 1,
                    q.w,
                    q.x,
                    q.y,
                    q.z,
                    t.x,
                    t.y,
                    t.z
                )
                .unwrap();
            }
            std::fs::write(sparse.join("images.txt"), text).unwrap();
        }
    }
    let states: Vec<i8> = (0..frames.len())
        .map(|k| gripper_state(k, frames.len()))
        .collect();
    std::fs::write(
        dir.join("gripper_state.json"),
        serde_json::to_string(&states).unwrap(),
    )
    .unwrap();
}

/// Writes `raw_labels.json` beside the images: every frame's `world_from_camera` row by row,
/// keyed by image name, less the frames in `lost` (as the reference leaves out black-listed
/// frames). `serde_json` writes each float in its shortest round-trip form.
pub fn write_raw_labels(frames: &[LogFrame], dir: &Path, lost: &BTreeSet<usize>) {
    let labels: serde_json::Map<String, serde_json::Value> = frames
        .iter()
        .enumerate()
        .filter(|(k, _)| !lost.contains(k))
        .map(|(k, f)| {
            let m = f.world_from_camera.to_homogeneous();
            let rows: Vec<Vec<f64>> = (0..4)
                .map(|r| (0..4).map(|c| m[(r, c)]).collect())
                .collect();
            (format!("{k:05}.jpg"), serde_json::json!(rows))
        })
        .collect();
    std::fs::write(
        dir.join("raw_labels.json"),
        serde_json::to_string_pretty(&labels).unwrap(),
    )
    .unwrap();
}
