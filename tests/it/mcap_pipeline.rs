//! MCAP in and out through whole graphs: the convert graph on recorder logs checked against
//! the recorder's own scene, determinism, ROS 2 and JSON-encoded inputs, and the errors a
//! user sees for logs the engine cannot read.

use crate::support;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use dmdflow::codecs::{self, CompressedImageMsg, Message, MessageKind, PoseMsg};
use dmdflow::geometry::isometry_from_xyz_quat_xyzw;
use dmdflow::graph::{self, Override};
use dmdflow::mcapio::{LogReader, ReadOptions};
use dmdflow::operator::Outcome;
use dmdflow::runtime::{RunOptions, run};
use dmdflow::sim::record::{self, RecordOptions};
use dmdflow::sim::{ExpertOptions, Intrinsics, render};

fn convert_graph() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("graphs/convert.toml")
}

fn record_log(dir: &Path, seed: u64) -> PathBuf {
    let out = dir.join(format!("demo{seed}.mcap"));
    let options = RecordOptions {
        out: out.clone(),
        seed,
        width: 320,
        height: 240,
        jpeg_quality: 95,
        play_steps: None,
        expert: ExpertOptions::default(),
        scene: Default::default(),
        depth: false,
    };
    record::record(&options).unwrap();
    out
}

fn convert(input: &Path, output: &Path) {
    let overrides = [
        Override::parse(&format!("log.paths=[\"{}\"]", input.display())).unwrap(),
        Override::parse(&format!("out.path={}", output.display())).unwrap(),
    ];
    let g = graph::load(&convert_graph(), &overrides).unwrap_or_else(|r| panic!("{r}"));
    let report = run(&g, RunOptions::default()).unwrap();
    assert_eq!(report.outcome, Outcome::Complete, "{:?}", report.failure);
    assert!(!report.lost_data(), "{}", report.render_table());
}

struct Frame {
    stamp_nanos: u64,
    rgb: image::RgbImage,
    pose: nalgebra::Isometry3<f64>,
}

/// Reads the converted log: images with their poses, and the calibration.
fn read_converted(path: &Path) -> (Vec<Frame>, Intrinsics) {
    let mut images = BTreeMap::new();
    let mut poses = BTreeMap::new();
    let mut k = None;
    for m in LogReader::open(path, &ReadOptions::default()).unwrap() {
        let m = m.unwrap();
        match m.message.unwrap() {
            Message::CompressedImage(c) => {
                images.insert(
                    c.stamp_nanos,
                    image::load_from_memory(&c.data).unwrap().into_rgb8(),
                );
            }
            Message::Pose(p) => {
                poses.insert(
                    p.stamp_nanos,
                    isometry_from_xyz_quat_xyzw(p.translation, p.rotation_xyzw).unwrap(),
                );
            }
            Message::Calibration(c) => {
                // mcap-sink writes Foxglove's convention, pixel centres at integers.
                k = Some(Intrinsics::from_integer_centred(c.integer_centred()));
            }
            other => panic!("unexpected {:?}", other.kind()),
        }
    }
    let frames = images
        .into_iter()
        .map(|(stamp_nanos, rgb)| Frame {
            stamp_nanos,
            rgb,
            pose: poses[&stamp_nanos],
        })
        .collect();
    (frames, k.unwrap())
}

fn puck_track(path: &Path) -> BTreeMap<u64, [f64; 2]> {
    let options = ReadOptions {
        topics: vec![record::PUCK_TOPIC.into()],
        ..ReadOptions::default()
    };
    LogReader::open(path, &options)
        .unwrap()
        .map(|m| match m.unwrap().message.unwrap() {
            Message::Pose(p) => (p.stamp_nanos, [p.translation[0], p.translation[1]]),
            other => panic!("unexpected {:?}", other.kind()),
        })
        .collect()
}

fn mean_abs_error(a: &[u8], b: &[u8]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| f64::from(x.abs_diff(*y)))
        .sum::<f64>()
        / a.len() as f64
}

#[test]
fn converted_frames_match_the_recorder_scene_rendered_at_their_pose_and_intrinsics() {
    let dir = tempfile::tempdir().unwrap();
    let input = record_log(dir.path(), 3);
    let output = dir.path().join("converted.mcap");
    convert(&input, &output);

    let (frames, k) = read_converted(&output);
    let recorded = puck_track(&input);
    assert_eq!(
        frames.len(),
        recorded.len(),
        "every recorded frame comes through"
    );
    // 320x240 centre-cropped to 240x240 (40 px off each side) and resized to 256x256.
    let s = 256.0 / 240.0;
    assert_eq!((k.width, k.height), (256, 256));
    assert!(
        (k.fx - 260.0 * s).abs() < 1e-9 && (k.cx - (160.0 - 40.0) * s).abs() < 1e-9,
        "{k:?}"
    );

    let mut scene = record::scene_of(&input)
        .unwrap()
        .expect("the recorder stores its scene");
    let mut errors = Vec::new();
    let mut shifted = Vec::new();
    for frame in frames.iter().step_by(10) {
        scene.puck.center_xy = recorded[&frame.stamp_nanos];
        let truth = render(&scene, &frame.pose, &k);
        errors.push(mean_abs_error(frame.rgb.as_raw(), &truth));
        // The same check with the principal point left uncorrected for the crop must fail,
        // or this test could not tell right intrinsics from wrong ones.
        let wrong = Intrinsics { cx: 160.0 * s, ..k };
        shifted.push(mean_abs_error(
            frame.rgb.as_raw(),
            &render(&scene, &frame.pose, &wrong),
        ));
    }
    let worst = errors.iter().cloned().fold(0.0, f64::max);
    let best_wrong = shifted.iter().cloned().fold(f64::MAX, f64::min);
    assert!(
        worst < 8.0,
        "converted frames differ from the ground-truth render: {errors:?}"
    );
    assert!(
        best_wrong > 2.0 * worst,
        "a 40 px principal point error must show: {shifted:?} vs {errors:?}"
    );
}

#[test]
fn the_same_input_converts_to_the_same_bytes() {
    let dir = tempfile::tempdir().unwrap();
    let input = record_log(dir.path(), 1);
    let (a, b) = (dir.path().join("a.mcap"), dir.path().join("b.mcap"));
    convert(&input, &a);
    convert(&input, &b);
    assert_eq!(std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap());
}

#[test]
fn the_shipped_fixture_is_the_recorder_output_for_its_seed() {
    // fixtures/README.md says how the fixture was made; this keeps that true.
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("push_demo.mcap");
    let options = RecordOptions {
        out: out.clone(),
        seed: 0,
        width: 320,
        height: 240,
        jpeg_quality: 90,
        play_steps: None,
        expert: ExpertOptions::default(),
        scene: Default::default(),
        depth: false,
    };
    record::record(&options).unwrap();
    let fixture = Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/push_demo.mcap");
    assert!(
        std::fs::read(&fixture).unwrap() == std::fs::read(&out).unwrap(),
        "fixtures/push_demo.mcap is stale: remake it as fixtures/README.md says"
    );
}

/// Writes an MCAP with the `mcap` crate directly, in a given schema and message encoding.
fn write_foreign(
    path: &Path,
    schema_name: &str,
    schema_encoding: &str,
    message_encoding: &str,
    schema: Vec<u8>,
    messages: &[(u64, Vec<u8>)],
) {
    let mut w = mcap::Writer::new(std::io::BufWriter::new(
        std::fs::File::create(path).unwrap(),
    ))
    .unwrap();
    let schema_id = w.add_schema(schema_name, schema_encoding, &schema).unwrap();
    let channel = w
        .add_channel(schema_id, "/cam", message_encoding, &BTreeMap::new())
        .unwrap();
    for (i, (t, data)) in messages.iter().enumerate() {
        let header = mcap::records::MessageHeader {
            channel_id: channel,
            sequence: i as u32,
            log_time: *t,
            publish_time: *t,
        };
        w.write_to_known_channel(&header, data).unwrap();
    }
    w.finish().unwrap();
}

fn jpeg(shade: u8) -> Vec<u8> {
    let img = image::RgbImage::from_pixel(8, 6, image::Rgb([shade, 10, 200]));
    let mut out = Vec::new();
    img.write_to(
        &mut std::io::Cursor::new(&mut out),
        image::ImageFormat::Jpeg,
    )
    .unwrap();
    out
}

fn frame_log_graph(dir: &Path, log: &Path) -> PathBuf {
    let g = dir.join("g.toml");
    std::fs::write(
        &g,
        format!(
            "[nodes.log]\nop = \"mcap-source\"\npaths = [\"{}\"]\n\
             [nodes.dec]\nop = \"decode\"\ninputs.compressed = \"log.images\"\n\
             [nodes.frames]\nop = \"frame-log\"\npath = \"frames.jsonl\"\ninputs.frames = \"dec.image\"\n",
            log.display()
        ),
    )
    .unwrap();
    g
}

#[test]
fn ros2_cdr_and_foxglove_json_images_decode_through_the_engine() {
    let dir = tempfile::tempdir().unwrap();
    let image = |t: u64, shade| {
        Message::CompressedImage(CompressedImageMsg {
            stamp_nanos: t,
            frame_id: "cam".into(),
            format: "jpeg".into(),
            data: jpeg(shade),
        })
    };
    type Case<'a> = (
        &'a str,
        &'a str,
        &'a str,
        fn(&Message) -> Vec<u8>,
        (&'a str, Vec<u8>),
    );
    let cases: [Case; 3] = [
        (
            "ros2msg",
            "cdr",
            "sensor_msgs/msg/CompressedImage",
            |m| codecs::ros2_cdr::encode(m).unwrap(),
            codecs::ros2_cdr::schema(MessageKind::CompressedImage),
        ),
        (
            "ros2msg",
            "cdr",
            "sensor_msgs/CompressedImage",
            |m| codecs::ros2_cdr::encode(m).unwrap(),
            codecs::ros2_cdr::schema(MessageKind::CompressedImage),
        ),
        (
            "jsonschema",
            "json",
            "foxglove.CompressedImage",
            |m| codecs::foxglove_json::encode(m).unwrap(),
            codecs::foxglove_json::schema(MessageKind::CompressedImage),
        ),
    ];
    for (schema_encoding, message_encoding, name, encode, (_, schema)) in cases {
        let log = dir.path().join(format!("{}.mcap", name.replace('/', "_")));
        let messages: Vec<(u64, Vec<u8>)> = (0..4u64)
            .map(|i| (i * 100, encode(&image(i * 100, i as u8 * 50))))
            .collect();
        write_foreign(
            &log,
            name,
            schema_encoding,
            message_encoding,
            schema,
            &messages,
        );
        let g = graph::load(&frame_log_graph(dir.path(), &log), &[])
            .unwrap_or_else(|r| panic!("{name}: {r}"));
        let report = run(&g, RunOptions::default()).unwrap();
        assert_eq!(
            report.outcome,
            Outcome::Complete,
            "{name}: {:?}",
            report.failure
        );
        let lines = std::fs::read_to_string(dir.path().join("frames.jsonl")).unwrap();
        assert_eq!(lines.lines().count(), 4, "{name}");
        assert!(lines.contains("\"stamp_nanos\":300"), "{name}: {lines}");
        assert!(lines.contains("\"width\":8"), "{name}: {lines}");
    }
}

#[test]
fn an_unsupported_schema_fails_check_naming_topic_schema_and_what_is_supported() {
    let dir = tempfile::tempdir().unwrap();
    let talker =
        support::real_data().join("rosbag2/rosbag2_py_test_resources_mcap_talker_talker.mcap");
    let g = frame_log_graph(dir.path(), &talker);
    let report = graph::load(&g, &[]).unwrap_err();
    let message = &report.problems[0].message;
    assert_eq!(report.problems[0].code, "param-invalid");
    assert!(message.contains("talker.mcap: topic /parameter_events: schema `rcl_interfaces/msg/ParameterEvent` (ros2msg/cdr) is not supported"), "{message}");
    assert!(
        message.contains("sensor_msgs/msg/CompressedImage"),
        "lists what is supported: {message}"
    );
}

#[test]
fn a_requested_topic_missing_from_the_log_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let fixture = Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/push_demo.mcap");
    let g = frame_log_graph(dir.path(), &fixture);
    let report = graph::load(
        &g,
        &[Override::parse("log.topics=[\"/camera/imag\"]").unwrap()],
    )
    .unwrap_err();
    let message = &report.problems[0].message;
    assert!(
        message.contains(
            "topic /camera/imag not found; the file has topics: /camera/calibration, /camera/image"
        ),
        "{message}"
    );
}

#[test]
fn a_corrupt_frame_mid_log_fails_the_run_and_leaves_no_output_file() {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("bad.mcap");
    let mut w = dmdflow::mcapio::LogWriter::create(&log).unwrap();
    for i in 0..6u64 {
        let data = if i == 4 {
            b"garbage".to_vec()
        } else {
            jpeg(i as u8)
        };
        let msg = Message::CompressedImage(CompressedImageMsg {
            stamp_nanos: i,
            frame_id: "cam".into(),
            format: "jpeg".into(),
            data,
        });
        w.write("/cam", &msg, i, i).unwrap();
        w.write(
            "/pose",
            &Message::Pose(PoseMsg {
                stamp_nanos: i,
                frame_id: "world".into(),
                translation: [0.0; 3],
                rotation_xyzw: [0.0, 0.0, 0.0, 1.0],
            }),
            i,
            i,
        )
        .unwrap();
    }
    w.commit().unwrap();
    let out = dir.path().join("out.mcap");
    let text = format!(
        "[nodes.log]\nop = \"mcap-source\"\npaths = [\"{}\"]\n\
         [nodes.dec]\nop = \"decode\"\ninputs.compressed = \"log.images\"\n\
         [nodes.out]\nop = \"mcap-sink\"\npath = \"{}\"\ninputs.images = \"dec.image\"\ninputs.poses = \"log.poses\"\n",
        log.display(),
        out.display()
    );
    std::fs::write(dir.path().join("g.toml"), text).unwrap();
    let result = Command::new(env!("CARGO_BIN_EXE_dmdflow"))
        .args(["run", dir.path().join("g.toml").to_str().unwrap()])
        .output()
        .unwrap();
    assert_eq!(result.status.code(), Some(1));
    let stderr = String::from_utf8_lossy(&result.stderr);
    assert!(stderr.contains("node `dec` (decode) failed"), "{stderr}");
    assert!(stderr.contains("frame 4 (topic /cam"), "{stderr}");
    assert!(!out.exists() && !dir.path().join("out.mcap.partial").exists());
}

#[test]
fn inspect_shows_topics_and_whether_they_decode() {
    let fixture = Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/push_demo.mcap");
    let out = Command::new(env!("CARGO_BIN_EXE_dmdflow"))
        .args(["inspect", fixture.to_str().unwrap(), "--json"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(0));
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let image = report["channels"]
        .as_array()
        .unwrap()
        .iter()
        .find(|c| c["topic"] == "/camera/image")
        .unwrap();
    assert_eq!(image["schema_name"], "foxglove.CompressedImage");
    assert_eq!(image["decodable"], true);
    assert_eq!(image["message_count"], 147);
}

/// The `/camera/image` JPEGs of a log, in order.
fn camera_jpegs(log: &Path) -> Vec<Vec<u8>> {
    let options = ReadOptions {
        topics: vec!["/camera/image".to_owned()],
        ..ReadOptions::default()
    };
    LogReader::open(log, &options)
        .unwrap_or_else(|e| panic!("{e}"))
        .filter_map(|m| match m.unwrap().message.unwrap() {
            Message::CompressedImage(i) => Some(i.data),
            _ => None,
        })
        .collect()
}

#[test]
fn a_recording_keeps_the_cameras_bytes_where_no_pixel_changed_and_encodes_where_one_did() {
    let dir = tempfile::tempdir().unwrap();
    let fixture = Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/push_demo.mcap");
    let record = |name: &str, decode: &str| {
        let out = dir.path().join(format!("{name}.mcap"));
        let text = format!(
            "[graph]\nname = \"keep\"\n\
             [nodes.log]\nop = \"mcap-source\"\npaths = [\"{}\"]\ntopics = [\"/camera/image\", \"/camera/pose\", \"/camera/calibration\"]\nend_nanos = 2000000000\n\
             [nodes.dec]\nop = \"decode\"\n{decode}inputs.compressed = \"log.images\"\n\
             [nodes.join]\nop = \"pose-join\"\ninputs.images = \"dec.image\"\ninputs.poses = \"log.poses\"\ninputs.calibration = \"log.calibration\"\n\
             [nodes.out]\nop = \"mcap-sink\"\npath = \"{}\"\nimage_encoding = \"camera\"\ninputs.posed = \"join.posed\"\n",
            fixture.display(),
            out.display()
        );
        let g = graph::validate("k.toml", &text, &dir.path().join("k.toml"), &[])
            .unwrap_or_else(|r| panic!("{r}"));
        let report = run(&g, RunOptions::default()).unwrap();
        assert_eq!(report.outcome, Outcome::Complete, "{:?}", report.failure);
        camera_jpegs(&out)
    };
    let recorded = camera_jpegs(&fixture);
    // Decoded for the pose join, nothing changed: the camera's very bytes, frame for frame.
    let kept = record("kept", "");
    // The frames stamped before end_nanos (2 s at 10 Hz).
    assert_eq!(kept.len(), 20);
    for (k, jpeg) in kept.iter().enumerate() {
        assert!(
            jpeg == &recorded[k],
            "frame {k}: the recorded bytes differ from the camera's"
        );
    }
    // Resized: the bytes no longer describe the pixels, so they are encoded anew.
    let resized = record("resized", "resize = [160, 120]\n");
    assert_eq!(resized.len(), kept.len());
    for (k, jpeg) in resized.iter().enumerate() {
        let image = image::load_from_memory(jpeg).unwrap();
        assert_eq!((image.width(), image.height()), (160, 120), "frame {k}");
    }
}

#[test]
fn the_shipped_rgbd_sim_fixture_is_the_recorder_output_for_its_settings() {
    // fixtures/README.md says how it was made; this keeps that true.
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("push3d_depth_demo.mcap");
    let options = RecordOptions {
        out: out.clone(),
        seed: 0,
        width: 160,
        height: 120,
        jpeg_quality: 90,
        play_steps: Some(20),
        expert: ExpertOptions::default(),
        scene: dmdflow::sim::SceneKind::Push3d,
        depth: true,
    };
    record::record(&options).unwrap();
    let fixture = Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/push3d_depth_demo.mcap");
    assert!(
        std::fs::read(&fixture).unwrap() == std::fs::read(&out).unwrap(),
        "fixtures/push3d_depth_demo.mcap is stale: remake it as fixtures/README.md says"
    );
}
