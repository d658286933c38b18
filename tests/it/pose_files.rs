//! pose-join from trajectory files beside an image folder (ORB-SLAM3/UMI csv, COLMAP
//! images.txt, TUM), checked against the poses the files were written from.

use std::collections::BTreeMap;
use std::fmt::Write;
use std::path::Path;

use dmdflow::codecs::Message;
use dmdflow::geometry::{isometry_from_xyz_quat_xyzw, pose_distance};
use dmdflow::graph;
use dmdflow::mcapio::{LogReader, ReadOptions};
use dmdflow::operator::Outcome;
use dmdflow::runtime::{RunOptions, run};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};

fn truth(i: usize) -> Isometry3<f64> {
    let f = i as f64;
    Isometry3::from_parts(
        Translation3::new(0.01 * f, -0.02 * f, 0.3),
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 0.05 * f)
            * UnitQuaternion::from_axis_angle(&Vector3::x_axis(), 3.0),
    )
}

const FRAMES: usize = 6;
const LOST: usize = 2;

fn image_folder(dir: &Path) {
    std::fs::create_dir_all(dir.join("images")).unwrap();
    for i in 0..FRAMES {
        let img = image::RgbImage::from_pixel(16, 12, image::Rgb([i as u8 * 20, 0, 0]));
        img.save(dir.join(format!("images/{i:05}.jpg"))).unwrap();
    }
}

fn orbslam_csv() -> String {
    let mut s = "frame_idx,timestamp,state,is_lost,is_keyframe,x,y,z,q_x,q_y,q_z,q_w\n".to_owned();
    for i in 0..FRAMES {
        let p = truth(i);
        let (t, q) = (p.translation.vector, p.rotation.coords);
        let lost = i == LOST;
        writeln!(
            s,
            "{i},{},2,{lost},false,{},{},{},{},{},{},{}",
            i as f64 / 30.0,
            t.x,
            t.y,
            t.z,
            q.x,
            q.y,
            q.z,
            q.w
        )
        .unwrap();
    }
    s
}

fn colmap_images_txt() -> String {
    let mut s = "# Image list with two lines of data per image:\n".to_owned();
    for i in (0..FRAMES).rev().filter(|&i| i != LOST) {
        let camera_from_world = truth(i).inverse();
        let (t, q) = (
            camera_from_world.translation.vector,
            camera_from_world.rotation.coords,
        );
        writeln!(
            s,
            "{} {} {} {} {} {} {} {} 1 images/{i:05}.jpg\n",
            i + 1,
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
    s
}

fn tum() -> String {
    let mut s = "# timestamp tx ty tz qx qy qz qw\n".to_owned();
    for i in (0..FRAMES).filter(|&i| i != LOST) {
        let p = truth(i);
        let (t, q) = (p.translation.vector, p.rotation.coords);
        // Images are stamped i / 30 s by image-files at its default rate.
        writeln!(
            s,
            "{} {} {} {} {} {} {} {}",
            i as f64 / 30.0,
            t.x,
            t.y,
            t.z,
            q.x,
            q.y,
            q.z,
            q.w
        )
        .unwrap();
    }
    s
}

fn joined_poses(dir: &Path, trajectory: &str) -> (BTreeMap<u64, Isometry3<f64>>, u64) {
    let out = dir.join(format!("{trajectory}.mcap"));
    let text = format!(
        "[nodes.files]\nop = \"image-files\"\ndir = \"images\"\n\
         [nodes.dec]\nop = \"decode\"\ninputs.compressed = \"files.images\"\n\
         [nodes.join]\nop = \"pose-join\"\ntrajectory = \"{trajectory}\"\nmax_gap_secs = 0.1\nintrinsics = {{ fx = 20.0, fy = 20.0, cx = 8.0, cy = 6.0 }}\ninputs.images = \"dec.image\"\n\
         [nodes.out]\nop = \"mcap-sink\"\npath = \"{}\"\ninputs.posed = \"join.posed\"\n",
        out.display()
    );
    let g = graph::validate("t.toml", &text, &dir.join("t.toml"), &[])
        .unwrap_or_else(|r| panic!("{r}"));
    let report = run(&g, RunOptions::default()).unwrap();
    assert_eq!(
        report.outcome,
        Outcome::Complete,
        "{trajectory}: {:?}",
        report.failure
    );
    let mut poses = BTreeMap::new();
    for m in LogReader::open(
        &out,
        &ReadOptions {
            topics: vec!["/camera/pose".into()],
            ..Default::default()
        },
    )
    .unwrap()
    {
        if let Message::Pose(p) = m.unwrap().message.unwrap() {
            poses.insert(
                p.stamp_nanos,
                isometry_from_xyz_quat_xyzw(p.translation, p.rotation_xyzw).unwrap(),
            );
        }
    }
    (poses, report.skipped_total())
}

#[test]
fn each_trajectory_format_gives_the_poses_it_was_written_from() {
    let dir = tempfile::tempdir().unwrap();
    image_folder(dir.path());
    std::fs::write(dir.path().join("camera_trajectory.csv"), orbslam_csv()).unwrap();
    std::fs::create_dir_all(dir.path().join("sparse/0")).unwrap();
    std::fs::write(dir.path().join("sparse/0/images.txt"), colmap_images_txt()).unwrap();
    std::fs::write(dir.path().join("trajectory.tum"), tum()).unwrap();
    let period = 1_000_000_000u64 / 30;
    for file in ["camera_trajectory.csv", "sparse/0/images.txt"] {
        let (poses, skipped) = joined_poses(dir.path(), file);
        assert_eq!(skipped, 1, "{file}: the lost frame is dropped and counted");
        assert_eq!(poses.len(), FRAMES - 1, "{file}");
        for i in (0..FRAMES).filter(|&i| i != LOST) {
            let (dt, dr) = pose_distance(&poses[&(i as u64 * period)], &truth(i));
            assert!(dt < 1e-9 && dr < 1e-9, "{file} frame {i}: {dt} m, {dr} rad");
        }
    }
    // TUM is matched by time: the missing frame 2 is interpolated between frames 1 and 3,
    // which are 67 ms apart, within the 100 ms gap allowed.
    let (poses, skipped) = joined_poses(dir.path(), "trajectory.tum");
    assert_eq!((poses.len(), skipped), (FRAMES, 0));
    for i in (0..FRAMES).filter(|&i| i != LOST) {
        let (dt, dr) = pose_distance(&poses[&(i as u64 * period)], &truth(i));
        assert!(dt < 1e-6 && dr < 1e-6, "tum frame {i}: {dt} m, {dr} rad");
    }
    let (dt, dr) = pose_distance(
        &poses[&(LOST as u64 * period)],
        &dmdflow::geometry::interpolate(&truth(1), &truth(3), 0.5),
    );
    assert!(
        dt < 1e-6 && dr < 1e-6,
        "interpolated frame: {dt} m, {dr} rad"
    );
}

#[test]
fn a_missing_or_malformed_trajectory_fails_check_with_file_and_line() {
    let dir = tempfile::tempdir().unwrap();
    image_folder(dir.path());
    std::fs::write(
        dir.path().join("bad.tum"),
        "0.0 1 2 3 0 0 0 1\n0.1 1 2 x 0 0 0 1\n",
    )
    .unwrap();
    let text = "[nodes.files]\nop = \"image-files\"\ndir = \"images\"\n\
                [nodes.dec]\nop = \"decode\"\ninputs.compressed = \"files.images\"\n\
                [nodes.join]\nop = \"pose-join\"\ntrajectory = \"bad.tum\"\nintrinsics = { fx = 1.0, fy = 1.0, cx = 0.0, cy = 0.0 }\ninputs.images = \"dec.image\"\n\
                [nodes.sink]\nop = \"discard\"\ninputs.frames = \"join.posed\"\n";
    let report = graph::validate("t.toml", text, &dir.path().join("t.toml"), &[]).unwrap_err();
    let message = &report.problems[0].message;
    assert!(
        message.contains("bad.tum:2: `tz`: expected a number, found `x`"),
        "{message}"
    );
    let missing = text.replace("bad.tum", "none.tum");
    let report = graph::validate("t.toml", &missing, &dir.path().join("t.toml"), &[]).unwrap_err();
    assert!(
        report.problems[0]
            .message
            .contains("cannot read trajectory"),
        "{}",
        report.problems[0].message
    );
}

#[test]
fn gripper_states_beside_the_images_reach_the_frames_and_moving_frames_stay() {
    let dir = tempfile::tempdir().unwrap();
    image_folder(dir.path());
    std::fs::write(dir.path().join("trajectory.tum"), tum()).unwrap();
    std::fs::write(dir.path().join("gripper_state.json"), "[0, 0, 0, -1, 1, 1]").unwrap();
    let text = "[nodes.files]\nop = \"image-files\"\ndir = \"images\"\n\
                [nodes.dec]\nop = \"decode\"\ninputs.compressed = \"files.images\"\n\
                [nodes.join]\nop = \"pose-join\"\ntrajectory = \"trajectory.tum\"\ngripper_states = \"gripper_state.json\"\nintrinsics = { fx = 20.0, fy = 20.0, cx = 8.0, cy = 6.0 }\ninputs.images = \"dec.image\"\n\
                [nodes.log]\nop = \"frame-log\"\npath = \"posed.jsonl\"\ninputs.frames = \"join.posed\"\n";
    let g = graph::validate("t.toml", text, &dir.path().join("t.toml"), &[])
        .unwrap_or_else(|r| panic!("{r}"));
    let report = run(&g, RunOptions::default()).unwrap();
    assert_eq!(report.outcome, Outcome::Complete);
    assert!(!report.lost_data());
    let lines: Vec<serde_json::Value> = std::fs::read_to_string(dir.path().join("posed.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let got: Vec<(u64, f64)> = lines
        .iter()
        .map(|l| {
            (
                l["sequence"].as_u64().unwrap(),
                l["gripper"].as_f64().unwrap(),
            )
        })
        .collect();
    // The moving-gripper frame stays in the trajectory (the reference only synthesizes no
    // views of it: perturb-sample's filter).
    assert_eq!(
        got,
        vec![(0, 0.0), (1, 0.0), (2, 0.0), (3, -1.0), (4, 1.0), (5, 1.0)]
    );
    let bad = text.replace("gripper_state.json", "bad.json");
    std::fs::write(dir.path().join("bad.json"), "[0, 3]").unwrap();
    let report = graph::validate("t.toml", &bad, &dir.path().join("t.toml"), &[]).unwrap_err();
    assert!(
        report.problems[0]
            .message
            .contains("bad.json: entry 1: expected 0, 1, -1 or -2, found 3"),
        "{}",
        report.problems[0].message
    );
}
