//! The recorder's logs read back as rendered, and pose-join's interpolation against the
//! recorder's ground truth.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use dmdflow::codecs::{CompressedImageMsg, Message, PoseMsg};
use dmdflow::geometry::{isometry_from_xyz_quat_xyzw, pose_distance};
use dmdflow::graph;
use dmdflow::mcapio::{LogReader, LogWriter, ReadOptions};
use dmdflow::operator::Outcome;
use dmdflow::runtime::{RunOptions, run};
use dmdflow::sim::record::{self, RecordOptions};
use dmdflow::sim::{ExpertOptions, encode_jpeg, render};

fn options(out: PathBuf, seed: u64) -> RecordOptions {
    RecordOptions {
        out,
        seed,
        width: 320,
        height: 240,
        jpeg_quality: 95,
        play_steps: None,
        expert: ExpertOptions::default(),
        scene: Default::default(),
        depth: false,
    }
}

#[test]
fn recorded_poses_and_images_read_back_as_rendered() {
    let dir = tempfile::tempdir().unwrap();
    let opts = options(dir.path().join("demo.mcap"), 5);
    record::record(&opts).unwrap();
    let (scene, demo) = record::episode(&opts).unwrap();
    let k = record::intrinsics(320, 240);

    let mut images = Vec::new();
    let mut poses = Vec::new();
    for m in LogReader::open(
        &opts.out,
        &ReadOptions {
            topics: vec![record::IMAGE_TOPIC.into(), record::POSE_TOPIC.into()],
            ..Default::default()
        },
    )
    .unwrap()
    {
        match m.unwrap().message.unwrap() {
            Message::CompressedImage(c) => images.push(c),
            Message::Pose(p) => poses.push(p),
            other => panic!("{:?}", other.kind()),
        }
    }
    assert_eq!(images.len(), demo.frames.len());
    assert_eq!(poses.len(), demo.frames.len());
    let mut world = scene.clone();
    for ((frame, image), pose) in demo.frames.iter().zip(&images).zip(&poses) {
        let read = isometry_from_xyz_quat_xyzw(pose.translation, pose.rotation_xyzw).unwrap();
        assert_eq!(pose.stamp_nanos, frame.stamp_nanos);
        // Poses are stored as f64: exactly what the expert commanded.
        assert_eq!(
            read.translation.vector,
            frame.world_from_camera.translation.vector
        );
        assert!(read.rotation.angle_to(&frame.world_from_camera.rotation) < 1e-12);
        world.puck.center_xy = frame.puck_xy;
        let rgb = render(&world, &frame.world_from_camera, &k);
        // Images are the JPEG of the render, byte for byte.
        assert_eq!(image.data, encode_jpeg(&rgb, 320, 240, 95).unwrap());
    }
}

/// Interpolation tolerance at the recorder's 10 Hz and 1 cm steps with every other pose
/// removed. Along straight stretches of the path the interpolated pose is within a millimetre
/// of the truth (the median bound); where the expert turns a corner (approach, descend, push),
/// linear interpolation cuts the corner by up to about 0.7 of a step (the worst-case bound).
const MEDIAN_TOLERANCE_M: f64 = 0.001;
const WORST_TOLERANCE_M: f64 = 0.0075;
const WORST_TOLERANCE_RAD: f64 = 0.01;

#[test]
#[allow(
    clippy::too_many_lines,
    reason = "one end-to-end scenario, read top to bottom"
)]
fn interpolated_poses_match_ground_truth_within_tolerance() {
    let dir = tempfile::tempdir().unwrap();
    let opts = options(dir.path().join("unused.mcap"), 2);
    let (scene, demo) = record::episode(&opts).unwrap();
    let k = record::intrinsics(320, 240);
    // A log with every image but only the even frames' poses.
    let log = dir.path().join("sparse.mcap");
    let mut w = LogWriter::create(&log).unwrap();
    let mut world = scene.clone();
    for (i, frame) in demo.frames.iter().enumerate() {
        let t = frame.stamp_nanos;
        world.puck.center_xy = frame.puck_xy;
        let jpeg =
            encode_jpeg(&render(&world, &frame.world_from_camera, &k), 320, 240, 80).unwrap();
        w.write(
            "/cam",
            &Message::CompressedImage(CompressedImageMsg {
                stamp_nanos: t,
                frame_id: "camera".into(),
                format: "jpeg".into(),
                data: jpeg,
            }),
            t,
            t,
        )
        .unwrap();
        if i % 2 == 0 {
            let p = frame.world_from_camera;
            let q = p.rotation.coords;
            let v = p.translation.vector;
            w.write(
                "/pose",
                &Message::Pose(PoseMsg {
                    stamp_nanos: t,
                    frame_id: "world".into(),
                    translation: [v.x, v.y, v.z],
                    rotation_xyzw: [q.x, q.y, q.z, q.w],
                }),
                t,
                t,
            )
            .unwrap();
        }
    }
    w.commit().unwrap();
    let out = dir.path().join("joined.mcap");
    let text = format!(
        "[nodes.log]\nop = \"mcap-source\"\npaths = [\"{}\"]\n\
         [nodes.dec]\nop = \"decode\"\ninputs.compressed = \"log.images\"\n\
         [nodes.join]\nop = \"pose-join\"\nmax_gap_secs = 0.25\nintrinsics = {{ fx = 260.0, fy = 260.0, cx = 159.5, cy = 119.5 }}\ninputs.images = \"dec.image\"\ninputs.poses = \"log.poses\"\n\
         [nodes.out]\nop = \"mcap-sink\"\npath = \"{}\"\ninputs.posed = \"join.posed\"\n",
        log.display(),
        out.display()
    );
    let g = graph::validate("t.toml", &text, Path::new("t.toml"), &[])
        .unwrap_or_else(|r| panic!("{r}"));
    let report = run(&g, RunOptions::default()).unwrap();
    assert_eq!(report.outcome, Outcome::Complete, "{:?}", report.failure);
    // The last frame has no pose after it when the frame count is even.
    let expected_frames = if demo.frames.len() % 2 == 0 {
        demo.frames.len() - 1
    } else {
        demo.frames.len()
    };
    let mut joined = BTreeMap::new();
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
            joined.insert(
                p.stamp_nanos,
                isometry_from_xyz_quat_xyzw(p.translation, p.rotation_xyzw).unwrap(),
            );
        }
    }
    assert_eq!(joined.len(), expected_frames);
    let mut worst = (0.0f64, 0.0f64);
    let mut translation_errors = Vec::new();
    for (i, frame) in demo.frames.iter().enumerate().filter(|(i, _)| i % 2 == 1) {
        let Some(pose) = joined.get(&frame.stamp_nanos) else {
            assert_eq!(i, demo.frames.len() - 1);
            continue;
        };
        let (dt, dr) = pose_distance(pose, &frame.world_from_camera);
        worst = (worst.0.max(dt), worst.1.max(dr));
        translation_errors.push(dt);
    }
    translation_errors.sort_by(f64::total_cmp);
    let median = translation_errors[translation_errors.len() / 2];
    println!(
        "interpolation error: median {median:.5} m, worst {:.5} m, {:.5} rad",
        worst.0, worst.1
    );
    assert!(median < MEDIAN_TOLERANCE_M, "median {median}");
    assert!(
        worst.0 < WORST_TOLERANCE_M && worst.1 < WORST_TOLERANCE_RAD,
        "{worst:?}"
    );
}
